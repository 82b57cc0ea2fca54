"""sd_notify without libsystemd: READY / STATUS / WATCHDOG / STOPPING datagrams.

A no-op when ``NOTIFY_SOCKET`` is unset (not started by systemd).  Sends are non-blocking:
systemd's queue holds a handful of datagrams; a full queue drops the message and counts it
(``dropped``) rather than stalling the service.  Abstract socket names (``@...``) work.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    def __init__(self, address: str | None = None) -> None:
        addr = address if address is not None else os.environ.get("NOTIFY_SOCKET", "")
        self.sent = 0
        self.dropped = 0
        self.sock: socket.socket | None = None
        if not addr:
            self.addr = ""
            return
        self.addr = "\0" + addr[1:] if addr.startswith("@") else addr
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self.sock.setblocking(False)

    @property
    def enabled(self) -> bool:
        return self.sock is not None

    def notify(self, **fields: object) -> bool:
        """Send ``KEY=value`` lines (keys upper-cased); True if sent, False if dropped / off."""
        if self.sock is None:
            return False
        msg = "\n".join(f"{k.upper()}={v}" for k, v in fields.items()).encode()
        try:
            self.sock.sendto(msg, self.addr)
        except OSError:  # queue full (EAGAIN), systemd gone (ECONNREFUSED, ENOENT)
            self.dropped += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify(ready=1, **({"status": status} if status else {}))

    def status(self, text: str) -> bool:
        return self.notify(status=text)

    def watchdog(self) -> bool:
        return self.notify(watchdog=1)

    def stopping(self) -> bool:
        return self.notify(stopping=1)

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


def watchdog_interval() -> float | None:
    """Seconds between WATCHDOG=1 pings (half of ``WATCHDOG_USEC``), or None if not asked.

    Honours ``WATCHDOG_PID``: a watchdog meant for another process is ignored.
    """
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec or (pid and pid.isdigit() and int(pid) != os.getpid()):
        return None
    try:
        value = int(usec)
    except ValueError:
        return None
    return value / 2e6 if value > 0 else None
