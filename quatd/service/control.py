"""The local control socket (``quatd status``).

Control socket: a Unix stream socket, mode 0600 (only the service's user, and root, may
connect).  The protocol has no request: on connect the daemon writes one JSON document (its
counters and latency percentiles) and closes.  Nothing a client does can stall the service
loop: the reply is written without blocking and dropped if it does not fit.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import stat
from collections.abc import Callable
from pathlib import Path

log = logging.getLogger("quatd.service.control")


def default_socket_path(table_id: str) -> str:
    """``$RUNTIME_DIRECTORY/<id>.sock`` under systemd, else ``/run/quatd`` for root, else
    ``$XDG_RUNTIME_DIR/quatd`` or ``/tmp/quatd-<uid>``."""
    base = os.environ.get("RUNTIME_DIRECTORY", "").split(":")[0]
    if not base:
        if os.geteuid() == 0:
            base = "/run/quatd"
        elif os.environ.get("XDG_RUNTIME_DIR"):
            base = os.path.join(os.environ["XDG_RUNTIME_DIR"], "quatd")
        else:
            base = f"/tmp/quatd-{os.geteuid()}"
    return os.path.join(base, f"{table_id}.sock")


class ControlServer:
    def __init__(self, path: str, snapshot: Callable[[], dict]) -> None:
        self.path = path
        self.snapshot = snapshot
        self.sock: socket.socket | None = None
        self.served = 0
        self.dropped = 0

    def open(self) -> None:
        p = Path(self.path)
        p.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        if p.exists() or p.is_symlink():
            if not stat.S_ISSOCK(p.lstat().st_mode):
                raise OSError(f"control socket path {p} exists and is not a socket")
            p.unlink()  # a stale socket from a previous run
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        old = os.umask(0o177)
        try:
            sock.bind(self.path)
        finally:
            os.umask(old)
        os.chmod(self.path, 0o600)
        sock.listen(8)
        sock.setblocking(False)
        self.sock = sock

    def fileno(self) -> int:
        return self.sock.fileno()

    def handle(self) -> None:
        """Answer every pending connection with one JSON document (never blocks)."""
        while True:
            try:
                conn, _ = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            with conn:
                conn.setblocking(False)
                data = (json.dumps(self.snapshot()) + "\n").encode()
                try:
                    sent = conn.send(data)
                except OSError:
                    sent = -1
                if sent == len(data):
                    self.served += 1
                else:
                    self.dropped += 1

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
            with contextlib.suppress(OSError):
                os.unlink(self.path)


def query(path: str, timeout: float = 2.0) -> dict:
    """Read a running daemon's status document from its control socket."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout)
        s.connect(path)
        chunks = []
        while chunk := s.recv(65536):
            chunks.append(chunk)
    return json.loads(b"".join(chunks))
