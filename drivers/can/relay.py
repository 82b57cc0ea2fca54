"""The bench's CAN floor: a block of N input frames collected, then sent back unchanged.

    python -m quatd.drivers.can.relay --channel 239.74.163.20 --port 43200 --block 8 \\
        --in-id 0x100 --out-id 0x300

CAN FD over python-can's udp_multicast, read and written through the same socket-level path
quatd's CAN driver uses (``drivers.can.mcast``) and the same kernel filter, so the floor is
not python-can's per-frame overhead; a block's frames go out in one ``sendmmsg`` as the
daemon's sink sends them (``quatd.wire.mmsg.BatchSender``), so the floor is the same batched
send.  Prints ``ready`` once listening; exits 0 on SIGTERM.
"""

from __future__ import annotations

import can
from quatd.drivers.can import kernel_filter as can_filter
from quatd.drivers.can import mcast as can_mcast
from quatd.drivers.peer import relay_args

from quatd.wire import mmsg


def main(argv: list[str] | None = None) -> int:
    hexint = {"type": lambda x: int(x, 0), "required": True}
    args = relay_args("quatd.drivers.can.relay", __doc__, argv,
                      ("--channel", {"required": True}),
                      ("--port", {"type": int, "required": True}),
                      ("--block", {"type": int, "required": True}),
                      ("--in-id", hexint), ("--out-id", hexint))
    bus = can.Bus(interface="udp_multicast", channel=args.channel, port=args.port, fd=True)
    can_filter.attach(can_filter.bus_socket(bus), [args.in_id])
    rx = can_mcast.reader(bus)
    writers: dict[int, can_mcast.FastWriter] = {}  # by payload length
    #: by payload length: a block of packed datagrams, their payload rows and the sender
    batches: dict[int, tuple[can_mcast.DatagramImages, mmsg.BatchSender] | None] = {}
    held: list[bytes] = []
    print("ready", flush=True)
    try:
        while True:
            frame = rx.recv(1.0)
            if frame is None or frame.arbitration_id != args.in_id:
                continue
            held.append(frame.data)
            if len(held) == args.block:
                length = len(held[0])
                if length not in batches:
                    batches[length] = _batch(bus, args.out_id, length, args.block)
                batch = batches[length]
                if batch is not None and all(len(d) == length for d in held):
                    images, sender = batch
                    for f, data in enumerate(held):
                        images.payloads[f] = memoryview(data)
                    sender.send_all(0, args.block)  # refused frames show up as lost
                    held.clear()
                    continue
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


def _batch(bus: can.BusABC, out_id: int, length: int, block: int
           ) -> tuple[can_mcast.DatagramImages, mmsg.BatchSender] | None:
    """``block`` packed datagrams of ``out_id`` frames of ``length`` bytes and their
    ``sendmmsg`` sender, or None (no sendmmsg, or not python-can's layout): a send per
    frame."""
    msg = can.Message(arbitration_id=out_id, is_extended_id=False, is_fd=True,
                      bitrate_switch=True, data=bytes(length))
    w = can_mcast.writer(bus, msg)
    if w is None or not mmsg.BatchSender.available:
        return None
    try:
        images = can_mcast.datagram_images(msg, block)
        return images, mmsg.BatchSender(w.sock, images.datagrams, w.destination)
    except (OSError, ValueError):
        return None


if __name__ == "__main__":
    raise SystemExit(main())
