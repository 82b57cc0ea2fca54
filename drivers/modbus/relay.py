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
from quatd.drivers.modbus.link import Batch, TcpLink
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
    # one register array (counter, input slots, output slots, output counter), so each
    # batch is framed straight from and into it, made once per shape as quatd's are
    mem = np.zeros(2 + args.slots * vin + args.out_slots * vout + 2, dtype=np.uint16)
    cnt, regs = mem[:2], mem[2:2 + args.slots * vin]
    out = mem[2 + args.slots * vin:-2]
    ocnt = mem[-2:]
    c.read("holding", 1, 0, 2, cnt)
    nxt = (int(cnt[0]) << 16) | int(cnt[1])
    interval = 1.0 / DEFAULT_POLL_HZ  # polled as quatd's source polls
    batches: dict[tuple, Batch] = {}
    out_batches: dict[tuple, tuple[Batch, list]] = {}
    steps = np.arange(max(args.slots, args.out_slots), dtype=np.int64)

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

    def reads(first: int, n: int, at: int, counter: bool) -> Batch:
        key = ("r", first % args.slots, n, at, counter)
        if key not in batches:
            batches[key] = Batch([("read", "holding", 1, 0, 2, cnt)] * counter
                                 + slot_reads(first, n, at))
        return batches[key]

    burst = 0  # as quatd pipelined: the counter and the slots expected, in one batch
    while True:
        time.sleep(interval)
        ahead = burst if args.pipeline > 1 else 0
        c.run(reads(nxt, ahead, 0, True))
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
            c.run(reads(nxt + at, top - nxt - at, at, False))
        at = top - nxt
        burst = at
        key = ("w", nxt % args.out_slots, at)
        if key not in out_batches:
            runs, i = [], 0
            while i < at:  # runs of whole slots that do not wrap in the output ring
                oslot = (nxt + i) % args.out_slots
                run = min(at - i, args.out_slots - oslot, 123 // vout)
                runs.append((i, run, out[oslot * vout:(oslot + run) * vout]))
                i += run
            out_batches[key] = (Batch([*(("write", 1, args.out_address + 2 + (
                (nxt + i) % args.out_slots) * vout, o) for i, _, o in runs),
                ("write", 1, args.out_address, ocnt)]), runs)
        writes, runs = out_batches[key]
        for i, run, o in runs:
            rows = o.reshape(run, vout)  # tag, zero status, the input slots' world values
            rows[:, 0] = (nxt + i + steps[:run]) & 0xFFFF
            rows[:, 1] = 0
            rows[:, 2:] = regs[i * vin:(i + run) * vin].reshape(run, vin)[:, :vals]
        nxt = top
        ocnt[0], ocnt[1] = top >> 16, top & 0xFFFF
        c.run(writes)  # tagged slots and the counter: one batch


if __name__ == "__main__":
    raise SystemExit(main())
