"""The bench's UDP floor: every datagram (a block of N samples) sent on unchanged.

    python -m quatd.drivers.udp.relay --listen 127.0.0.1:9200 --to 127.0.0.1:9100

Prints ``ready`` once listening; exits 0 on SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import socket

from quatd.wire.netaddr import parse_address


def _stop(*_: object) -> None:
    raise SystemExit(0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m quatd.drivers.udp.relay",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--listen", required=True)
    ap.add_argument("--to", required=True)
    args = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    src, dst = parse_address(args.listen), parse_address(args.to)
    rx = socket.socket(src.family, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    rx.bind(src.sockaddr)
    tx = socket.socket(dst.family, socket.SOCK_DGRAM)
    tx.connect(dst.sockaddr)
    # into one buffer, as quatd's UDP source reads (a fresh 64 KiB bytes object per
    # datagram would cost the floor more than the relaying)
    buf = bytearray(65536)
    view = memoryview(buf)
    print("ready", flush=True)
    while True:
        size = rx.recv_into(buf)
        with contextlib.suppress(OSError):
            tx.send(view[:size])


if __name__ == "__main__":
    raise SystemExit(main())
