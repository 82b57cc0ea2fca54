"""The bench's Modbus floor: the controller's input ring polled as quatd polls it, each new
slot's registers copied unchanged into its output ring.

    python -m quatd.drivers.modbus.relay --port 5020 --sensors 4 --rate 1024

Copies the tag and a zero status, then as many registers as quatd's world values, then the
counter.  Prints ``ready`` once connected; exits 0 on SIGTERM.
"""

from __future__ import annotations

import time

from pymodbus.client import ModbusTcpClient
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
                           "help": "output ring: counter register (slots follow it)"}))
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


if __name__ == "__main__":
    raise SystemExit(main())
