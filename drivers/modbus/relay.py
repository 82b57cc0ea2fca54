"""The bench's Modbus floor: the controller's input ring polled as quatd polls it (the same
framing, continuously at most ``DEFAULT_POLL_HZ`` a second; pipelined, the counter and the
slots expected in one batch, the output slots and counter in another), each new slot's
registers copied unchanged into its output ring.

    python -m quatd.drivers.modbus.relay --port 5020 --sensors 4 --rate 1024

Copies the tag and a zero status, then as many registers as quatd's world values, then the
counter.  Prints ``ready`` once connected; exits 0 on SIGTERM.
"""

from __future__ import annotations

import time

import numpy as np
from quatd.drivers.modbus.link import TcpLink
from quatd.drivers.modbus.source import DEFAULT_POLL_HZ
from quatd.drivers.peer import relay_args


def main(argv: list[str] | None = None) -> int:
    args = relay_args(
        "quatd.drivers.modbus.relay", __doc__, argv,
        ("--port", {"type": int, "required": True}),
        ("--sensors", {"type": int, "required": True}),
        ("--rate", {"type": float, "required": True}),
        ("--slots", {"type": int, "default": 64, "help": "input ring slots"}),
        ("--out-slots", {"type": int, "default": 64, "help": "output ring slots"}),
        ("--out-address", {"type": int, "default": 4000,
                           "help": "output ring: counter register (slots follow it)"}),
        ("--pipeline", {"type": int, "default": 1, "help": "requests in flight"}))
    vin, vals = (3 * args.sensors + 3) * 2, 3 * args.sensors * 2  # float32 registers
    vout = 2 + vals  # tag, status, world
    c = TcpLink("127.0.0.1", args.port, 1.0, args.pipeline)
    if not c.connect():
        raise SystemExit("relay: cannot connect")
    print("ready", flush=True)
    cnt = np.zeros(2, dtype=np.uint16)
    regs = np.zeros(args.slots * vin, dtype=np.uint16)
    out = np.zeros(args.out_slots * vout, dtype=np.uint16)
    c.read("holding", 1, 0, 2, cnt)
    nxt = (int(cnt[0]) << 16) | int(cnt[1])
    interval = 1.0 / DEFAULT_POLL_HZ  # polled as quatd's source polls

    def slot_reads(first: int, n: int, at: int = 0) -> list[tuple]:
        """Reads of samples first .. first + n - 1 into regs from row ``at``, whole slots."""
        out_ops = []
        while n > 0:
            slot = first % args.slots
            take = min(n, args.slots - slot, 125 // vin)
            out_ops.append(("read", "holding", 1, 2 + slot * vin, take * vin,
                            regs[at * vin:(at + take) * vin]))
            first, n, at = first + take, n - take, at + take
        return out_ops

    burst = 0  # as quatd pipelined: the counter and the slots expected, in one batch
    while True:
        time.sleep(interval)
        ahead = burst if args.pipeline > 1 else 0
        c.run([("read", "holding", 1, 0, 2, cnt), *slot_reads(nxt, ahead)])
        top = (int(cnt[0]) << 16) | int(cnt[1])
        if top < nxt:  # the controller's counter went back (a new round): follow it
            nxt = top
        if top - nxt > args.slots - 1:
            nxt = top - args.slots + 1
            ahead = 0
        if nxt >= top:
            continue
        at = min(ahead, top - nxt)
        if top - nxt > at:  # more than expected: the rest
            c.run(slot_reads(nxt + at, top - nxt - at, at))
        at = top - nxt
        burst = at
        writes, i = [], 0
        while i < at:  # runs of whole slots that do not wrap in the output ring
            oslot = (nxt + i) % args.out_slots
            run = min(at - i, args.out_slots - oslot, 123 // vout)
            o = out[i * vout:(i + run) * vout].reshape(run, vout)
            o[:, 0] = (nxt + i + np.arange(run)) & 0xFFFF
            o[:, 1] = 0
            o[:, 2:] = regs[i * vin:(i + run) * vin].reshape(run, vin)[:, :vals]
            writes.append(("write", 1, args.out_address + 2 + oslot * vout, o.reshape(-1)))
            i += run
        nxt = top
        ocnt = np.array([top >> 16, top & 0xFFFF], dtype=np.uint16)
        c.run([*writes, ("write", 1, args.out_address, ocnt)])  # tagged slots: one batch

if __name__ == "__main__":
    raise SystemExit(main())
