"""Control-loop side: subscribe to quatd's block datagrams and get NumPy arrays.

    from quatd.wire.client import Subscriber

    with Subscriber("127.0.0.1:9100", timeout=0.5) as sub:
        for msg in sub:                 # stops after `timeout` s without data
            msg.data                    # (n, k, 3) world-frame accelerations, read-only view
            msg.status                  # (n,) uint16 quatd.Status bits: check before use!
            msg.missed_before           # blocks lost since the previous message

Arrays are views into the received datagram (no copy); they stay valid as long as the message
is referenced.  Gap detection uses the block sequence number: ``missed_before`` and
``Subscriber.missed`` count lost blocks; a sender restart (block number going back) is
counted in ``restarts``, not as a gap.  Malformed datagrams are counted in ``malformed`` and
skipped.  The schema is documented in ``quatd.wire.schema``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import time
from collections.abc import Iterator

from quatd.wire import schema as wire
from quatd.wire.netaddr import bind_datagram, parse_address

log = logging.getLogger("quatd.wire.client")


class Subscriber:
    """Receive block messages on ``address`` (UDP unicast / multicast, or ``unix:PATH``)."""

    def __init__(self, address: str, timeout: float | None = None, rcvbuf: int = 4 << 20,
                 interface: str | None = None) -> None:
        self.addr = parse_address(address)
        self.timeout = timeout
        self.sock = bind_datagram(self.addr, rcvbuf, interface)
        self.rcvbuf = self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        self.last_block: int | None = None
        self.received = 0
        self.missed = 0
        self.restarts = 0
        self.malformed = 0

    @property
    def address(self) -> str:
        """The bound address, ephemeral port filled in (give this to quatd's udp sink)."""
        name = self.sock.getsockname()
        if self.addr.family == socket.AF_UNIX:
            return f"unix:{name}"
        if self.addr.family == socket.AF_INET6:
            return f"[{name[0]}]:{name[1]}"
        return f"{name[0]}:{name[1]}"

    def recv(self, timeout: float | None = -1.0) -> wire.BlockMessage | None:
        """The next valid block, or None after ``timeout`` s (default: the subscriber's)."""
        wait = self.timeout if timeout == -1.0 else timeout
        deadline = None if wait is None else time.monotonic() + wait
        while True:
            try:
                data = self.sock.recv(wire.MAX_DATAGRAM + 1)
            except BlockingIOError:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return None
                select.select([self.sock], [], [], left)
                continue
            try:
                msg = wire.decode(data)
            except wire.WireError as exc:
                self.malformed += 1
                log.warning("malformed datagram (%s); %d so far", exc, self.malformed)
                continue
            self._track(msg)
            return msg

    def _track(self, msg: wire.BlockMessage) -> None:
        b = msg.block
        if self.last_block is not None:
            if b > self.last_block + 1:
                msg.missed_before = b - self.last_block - 1
                self.missed += msg.missed_before
            elif b <= self.last_block:
                self.restarts += 1
        self.last_block = b
        self.received += 1

    def __iter__(self) -> Iterator[wire.BlockMessage]:
        while (msg := self.recv()) is not None:
            yield msg

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()
        if self.addr.family == socket.AF_UNIX:
            with contextlib.suppress(OSError):
                os.unlink(self.addr.path)

    def __enter__(self) -> Subscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
