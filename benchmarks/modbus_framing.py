"""Modbus TCP framing: quatd's ``TcpLink`` against pymodbus' client, the same reads of the
same server in one run, rounds alternating.

The server is the bench's register server (``drivers/modbus/server.py``) in a separate
process, pinned to the other CPU, so each figure is the client's cost plus the loopback
round trip.  Reported per request size: the round trip (µs, median of rounds), the client
process' CPU per request, registers decoded per second (into a uint16 array for quatd;
pymodbus' list of ints), and the ratios pymodbus ÷ quatd; then a ring poll's batch of
four reads, one at a time and pipelined (``pipeline = 4``), against pymodbus'; and the
decoding of a poll's slots into physical values (quatd's compiled field codec against
pymodbus' ``convert_from_registers`` value by value, the same registers, no network).

    python benchmarks/modbus_framing.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import _results
import numpy as np
from pymodbus.client import ModbusTcpClient
from quatd.drivers.modbus.codec import FieldCodec, RegisterImage
from quatd.drivers.modbus.fields import FieldSpec
from quatd.drivers.modbus.link import Batch, TcpLink

SERVE = """
import os, sys, time
from quatd.drivers.modbus.server import RegisterServer
if hasattr(os, "sched_setaffinity") and os.cpu_count() > 1:
    os.sched_setaffinity(0, {1})
s = RegisterServer(4000)
s.regs[:] = range(4000)
s.start()
print(s.port, flush=True)
sys.stdin.read()
s.close()
"""


def _round(read, requests: int) -> tuple[float, float]:
    """(wall µs, process CPU µs) per request."""
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(requests):
        read()
    return ((time.perf_counter() - t0) / requests * 1e6,
            (time.process_time() - c0) / requests * 1e6)


def _decoding(typ: str, scale: float, requests: int, rounds: int) -> dict:
    """Slots decoded per second: 8 slots of 15 fields of ``typ`` (ABCD / AB)."""
    dt = ModbusTcpClient.DATATYPE
    words = 2 if typ == "float32" else 1
    fields = [FieldSpec(quantity=f"q{j}", address=words * j, type=typ, scale=scale)
              for j in range(15)]
    image = RegisterImage([("holding", -1)])
    slots, stride = 8, 15 * words
    codec = FieldCodec(fields, slots, stride, image, slots)
    rng = np.random.default_rng(1)
    vals = (rng.normal(0, 1, (slots, 15)) if typ == "float32"
            else rng.integers(-3000, 3000, (slots, 15)) * scale)
    codec.encode(vals, 0, slots, image)
    got = np.zeros((slots, 15))
    regs = image.flat[:slots * stride].tolist()
    kind = dt.FLOAT32 if typ == "float32" else dt.INT16

    def ours() -> None:
        codec.decode(image, 0, slots, got)

    def theirs() -> list[float]:
        return [ModbusTcpClient.convert_from_registers(
            regs[s * stride + words * j:s * stride + words * (j + 1)], kind) * scale
            for s in range(slots) for j in range(15)]

    ours()
    np.testing.assert_allclose(got.reshape(-1), theirs(), rtol=0, atol=1e-12)
    qc = float(np.median([_round(ours, requests)[1] for _ in range(rounds)]))
    pc = float(np.median([_round(theirs, requests // 10)[1] for _ in range(rounds)]))
    return {"type": typ, "slots": slots, "fields": 15, "quatd_cpu_us": qc,
            "pymodbus_cpu_us": pc, "ratio_cpu": pc / qc,
            "quatd_values_per_s": slots * 15 / qc * 1e6,
            "pymodbus_values_per_s": slots * 15 / pc * 1e6}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", type=Path,
                    default=Path("benchmarks/results/modbus_framing.json"))
    args = ap.parse_args(argv)
    if hasattr(os, "sched_setaffinity") and (os.cpu_count() or 1) > 1:
        os.sched_setaffinity(0, {0})
    server = subprocess.Popen([sys.executable, "-c", SERVE], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        port = int(server.stdout.readline())
        link = TcpLink("127.0.0.1", port, 2.0)
        assert link.connect()
        py = ModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0)
        assert py.connect()
        requests, rounds = (300, 3) if args.quick else (3000, 5)
        out = np.zeros(125, dtype=np.uint16)
        runs = []
        for count in (2, 30, 125):
            # a batch made once, as the source and sink make theirs
            batch_n = Batch([("read", "holding", 1, 0, count, out)])
            ours = lambda b=batch_n: link.run(b)  # noqa: E731
            theirs = lambda n=count: py.read_holding_registers(  # noqa: E731
                0, count=n, device_id=1).registers
            ours()
            assert out[:count].tolist() == theirs()  # the same registers either way
            q, p = [], []
            for _ in range(rounds):
                q.append(_round(ours, requests))
                p.append(_round(theirs, requests))
            qw, qc = (float(np.median([x[i] for x in q])) for i in (0, 1))
            pw, pc = (float(np.median([x[i] for x in p])) for i in (0, 1))
            runs.append({"registers": count, "quatd_us": qw, "quatd_cpu_us": qc,
                         "pymodbus_us": pw, "pymodbus_cpu_us": pc,
                         "quatd_registers_per_s": count / qw * 1e6,
                         "pymodbus_registers_per_s": count / pw * 1e6,
                         "ratio_wall": pw / qw, "ratio_cpu": pc / qc})
        # a ring poll's batch: 4 reads of 30 registers, one at a time and pipelined
        deep = TcpLink("127.0.0.1", port, 2.0, 4)
        assert deep.connect()
        image = np.zeros(120, dtype=np.uint16)
        ops = Batch([("read", "holding", 1, 30 * i, 30, image[30 * i:30 * (i + 1)])
                     for i in range(4)])
        b1, b4, bp = [], [], []
        for _ in range(rounds):
            b1.append(_round(lambda: link.run(ops), requests // 4))
            b4.append(_round(lambda: deep.run(ops), requests // 4))
            bp.append(_round(lambda: [py.read_holding_registers(30 * i, count=30, device_id=1)
                                      for i in range(4)], requests // 4))
        batch = {"requests": 4, "registers": 30,
                 "quatd_one_at_a_time_us": float(np.median([x[0] for x in b1])),
                 "quatd_pipelined_us": float(np.median([x[0] for x in b4])),
                 "pymodbus_us": float(np.median([x[0] for x in bp]))}
        deep.close()
        link.close()
        py.close()
    finally:
        server.stdin.close()
        server.wait(10)
    decoding = [_decoding(t, sc, requests, rounds) for t, sc in (("float32", 1.0),
                                                                  ("int16", 0.0005))]
    print(f"Modbus TCP read, {requests} requests × {rounds} rounds, median (µs a request)")
    for r in runs:
        print(f"  {r['registers']:3d} registers: quatd {r['quatd_us']:6.1f} (CPU "
              f"{r['quatd_cpu_us']:5.1f})  pymodbus {r['pymodbus_us']:6.1f} (CPU "
              f"{r['pymodbus_cpu_us']:5.1f})  ×{r['ratio_wall']:.2f} wall, "
              f"×{r['ratio_cpu']:.2f} CPU; {r['quatd_registers_per_s'] / 1e6:.2f} vs "
              f"{r['pymodbus_registers_per_s'] / 1e6:.2f} M registers/s")
    print(f"  a batch of 4 reads of 30 registers: quatd one at a time "
          f"{batch['quatd_one_at_a_time_us']:.0f} µs, pipelined (depth 4) "
          f"{batch['quatd_pipelined_us']:.0f} µs, pymodbus {batch['pymodbus_us']:.0f} µs")
    for d in decoding:
        print(f"  decoding {d['slots']} slots of {d['fields']} {d['type']}: quatd "
              f"{d['quatd_cpu_us']:.1f} µs, pymodbus' convert_from_registers "
              f"{d['pymodbus_cpu_us']:.0f} µs (×{d['ratio_cpu']:.0f}); "
              f"{d['quatd_values_per_s'] / 1e6:.1f} vs "
              f"{d['pymodbus_values_per_s'] / 1e6:.2f} M values/s")
    return _results.write(args.json, {"benchmark": "modbus_framing", "quick": args.quick,
                                      "requests": requests, "rounds": rounds, "runs": runs,
                                      "batch": batch, "decoding": decoding})


if __name__ == "__main__":
    main()
