"""The bench's floor: a bare relay over the same transport, with the same grouping.

It collects a block of N input frames and sends them back unchanged — no decoding, no
correction — so quatd's latency divided by the relay's isolates quatd's own work.

    python -m quatd.bench.relay can --channel 239.74.163.20 --port 43200 --block 8 \\
        --in-id 0x100 --out-id 0x300
    python -m quatd.bench.relay udp --listen 127.0.0.1:9200 --to 127.0.0.1:9100
    python -m quatd.bench.relay modbus --port 5020 --sensors 4 --rate 1024

Prints ``ready`` on stdout once listening; exits 0 on SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import socket
import sys


def _stop(*_: object) -> None:
    raise SystemExit(0)


def relay_can(args: argparse.Namespace) -> None:
    """udp_multicast through the same socket-level path quatd's CAN driver uses
    (``quatd.drivers.can.mcast``), so the floor is not python-can's per-frame overhead."""
    import can

    from quatd.drivers.can import kernel_filter as can_filter
    from quatd.drivers.can import mcast as can_mcast

    bus = can.Bus(interface="udp_multicast", channel=args.channel, port=args.port, fd=True)
    # the same kernel filter quatd's CAN source uses: only the input id reaches Python
    can_filter.attach(can_filter.bus_socket(bus), [args.in_id])
    rx = can_mcast.reader(bus)
    writers: dict[int, can_mcast.FastWriter] = {}  # by payload length
    held: list[bytes] = []
    print("ready", flush=True)
    try:
        while True:
            frame = rx.recv(1.0)
            if frame is None or frame.arbitration_id != args.in_id:
                continue
            held.append(frame.data)
            if len(held) == args.block:
                for data in held:
                    w = writers.get(len(data))
                    if w is None:
                        w = writers[len(data)] = can_mcast.writer(bus, can.Message(
                            arbitration_id=args.out_id, is_extended_id=False, is_fd=True,
                            bitrate_switch=True, data=data))
                    w.send(data)
                held.clear()
    finally:
        bus.shutdown()


def relay_udp(args: argparse.Namespace) -> None:
    from quatd.wire.netaddr import parse_address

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
        size = rx.recv_into(buf)  # a datagram is already a block of N samples
        with contextlib.suppress(OSError):
            tx.send(view[:size])


def relay_modbus(args: argparse.Namespace) -> None:
    """Poll the controller's input ring as quatd does and copy each new slot's registers,
    unchanged, into its output ring (the tag and a zero status, then as many registers as
    quatd's world values), then the counter."""
    import time

    from pymodbus.client import ModbusTcpClient

    vin, vals = (3 * args.sensors + 3) * 2, 3 * args.sensors * 2  # float32 registers
    vout = 2 + vals  # tag, status, world
    c = ModbusTcpClient("127.0.0.1", port=args.port, timeout=1, retries=0)
    if not c.connect():
        raise SystemExit("relay: cannot connect")
    print("ready", flush=True)
    cnt = c.read_holding_registers(0, count=2, device_id=1).registers
    nxt = (cnt[0] << 16) | cnt[1]
    interval = max(1, args.slots // 4) / args.rate
    while True:
        time.sleep(interval)
        cnt = c.read_holding_registers(0, count=2, device_id=1).registers
        top = (cnt[0] << 16) | cnt[1]
        nxt = max(nxt, top - args.slots + 1)
        while nxt < top:
            slot = nxt % args.slots
            take = min(top - nxt, args.slots - slot, 125 // vin)
            regs = c.read_holding_registers(2 + slot * vin, count=take * vin,
                                            device_id=1).registers
            i = 0
            while i < take:  # runs of whole slots that do not wrap in the output ring
                oslot = (nxt + i) % args.out_slots
                run = min(take - i, args.out_slots - oslot, 123 // vout)
                out = [r for j in range(i, i + run)
                       for r in ((nxt + j) & 0xFFFF, 0, *regs[j * vin:j * vin + vals])]
                c.write_registers(args.out_address + 2 + oslot * vout, out, device_id=1)
                i += run
            nxt += take
        c.write_registers(args.out_address, [top >> 16, top & 0xFFFF], device_id=1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="quatd.bench.relay", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="transport", required=True)
    c = sub.add_parser("can")
    c.add_argument("--channel", required=True)
    c.add_argument("--port", type=int, required=True)
    c.add_argument("--block", type=int, required=True)
    c.add_argument("--in-id", type=lambda x: int(x, 0), required=True)
    c.add_argument("--out-id", type=lambda x: int(x, 0), required=True)
    m = sub.add_parser("modbus")
    m.add_argument("--port", type=int, required=True)
    m.add_argument("--sensors", type=int, required=True)
    m.add_argument("--rate", type=float, required=True)
    m.add_argument("--slots", type=int, default=64, help="input ring slots")
    m.add_argument("--out-slots", type=int, default=64, help="output ring slots")
    m.add_argument("--out-address", type=int, default=4000,
                   help="output ring: counter register (slots follow it)")
    u = sub.add_parser("udp")
    u.add_argument("--listen", required=True)
    u.add_argument("--to", required=True)
    args = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    {"can": relay_can, "udp": relay_udp, "modbus": relay_modbus}[args.transport](args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
