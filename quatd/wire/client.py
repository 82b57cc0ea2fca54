"""Control-loop side: subscribe to quatd's block datagrams and get NumPy arrays.

    from quatd.client import Subscriber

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

From a shell, ``python -m quatd.client ADDRESS`` prints a line per second: blocks and
samples received, the status bits seen, blocks missed, and the latest world sample.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import select
import socket
import sys
import time
from collections.abc import Iterator

from quatd.stream.status import Status
from quatd.stream.support import throttled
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
        self.counts: dict[str, int] = {}

    @property
    def malformed(self) -> int:
        """Datagrams that were not block messages (skipped)."""
        return self.counts.get("malformed", 0)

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
                throttled(log, self.counts, "malformed", "malformed datagram (%s)", exc)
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


class Watch:
    """What ``python -m quatd.client`` prints: one line per interval of received blocks."""

    def __init__(self) -> None:
        self.blocks = self.samples = self.missed = 0
        self.bits = {b: 0 for b in Status}
        self.ok = 0
        self.last: wire.BlockMessage | None = None

    def add(self, msg: wire.BlockMessage) -> None:
        self.blocks += 1
        self.samples += msg.n
        self.missed += msg.missed_before
        st = msg.status
        self.ok += int((st == 0).sum())
        for b in self.bits:
            self.bits[b] += int(((st & int(b)) != 0).sum())
        self.last = msg

    def line(self, seconds: float) -> str:
        if self.last is None:
            return "no data"
        m = self.last
        flagged = ", ".join(f"{b.name} {n}" for b, n in self.bits.items() if n)
        w = m.data[-1, 0] if m.n else None
        vec = "" if w is None else (f"  latest seq {int(m.seq[-1])} {m.header.get('frame')}"
                                    f"[0] = ({w[0]:+.4f}, {w[1]:+.4f}, {w[2]:+.4f}) "
                                    f"{m.header.get('units', '')}")
        dof = m.channels.get("dof") if m.n else None
        if dof is not None:  # the rigid-body stage's 6-DOF channel, when the sink carries it
            vec += "  dof = (" + ", ".join(f"{v:+.4f}" for v in dof[-1]) + ")"
        return (f"{self.blocks} blocks  {self.samples / seconds:.0f} samples/s  "
                f"status ok {self.ok}{', ' + flagged if flagged else ''}  "
                f"missed {self.missed} blocks{vec}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m quatd.client",
                                 description="Watch a quatd udp sink's blocks: a line a second.")
    ap.add_argument("address", help="where the udp sink sends: 127.0.0.1:9100, unix:PATH, ...")
    ap.add_argument("--seconds", type=float, default=None,
                    help="stop after this long (default: until interrupted)")
    ap.add_argument("--interval", type=float, default=1.0, help="seconds per line")
    args = ap.parse_args(argv)
    try:
        sub = Subscriber(args.address)
    except (OSError, ValueError) as exc:
        print(f"quatd.client: cannot listen on {args.address}: {exc}", file=sys.stderr)
        return 1
    end = None if args.seconds is None else time.monotonic() + args.seconds
    print(f"listening on {sub.address}", flush=True)
    try:
        with sub:
            while end is None or time.monotonic() < end:
                watch = Watch()
                t0 = time.monotonic()
                stop = t0 + args.interval if end is None else min(t0 + args.interval, end)
                while (left := stop - time.monotonic()) > 0:
                    msg = sub.recv(timeout=left)
                    if msg is not None:
                        watch.add(msg)
                print(f"{time.strftime('%H:%M:%S')}  {watch.line(time.monotonic() - t0)}",
                      flush=True)
    except KeyboardInterrupt:
        pass
    return 0
