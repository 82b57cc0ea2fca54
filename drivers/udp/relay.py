"""The bench's UDP floor: every datagram (a block of N samples) sent on unchanged.

    python -m quatd.drivers.udp.relay --listen 127.0.0.1:9200 --to 127.0.0.1:9100

Prints ``ready`` once listening; exits 0 on SIGTERM.
"""

from __future__ import annotations

import contextlib
import socket

from quatd.drivers.peer import relay_args

from quatd.wire.netaddr import parse_address


def main(argv: list[str] | None = None) -> int:
    args = relay_args("quatd.drivers.udp.relay", __doc__, argv,
                      ("--listen", {"required": True}), ("--to", {"required": True}))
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
