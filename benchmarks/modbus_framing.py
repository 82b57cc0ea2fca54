"""Modbus TCP framing: quatd's ``TcpLink`` against pymodbus' client, the same reads of the
same server in one run, rounds alternating.

The server is the bench's register server (``drivers/modbus/server.py``) in a separate
process, pinned to the other CPU, so each figure is the client's cost plus the loopback
round trip.  Reported per request size: the round trip (µs, median of rounds), the client
process' CPU per request, registers decoded per second (into a uint16 array for quatd;
pymodbus' list of ints), and the ratios pymodbus ÷ quatd; then a ring poll's batch of
four reads, one at a time and pipelined (``pipeline = 4``), against pymodbus'.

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
from quatd.drivers.modbus.link import TcpLink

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
            ours = lambda n=count: link.read("holding", 1, 0, n, out)  # noqa: E731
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
        outs = [np.zeros(30, dtype=np.uint16) for _ in range(4)]
        ops = [("read", "holding", 1, 30 * i, 30, o) for i, o in enumerate(outs)]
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
    return _results.write(args.json, {"benchmark": "modbus_framing", "quick": args.quick,
                                      "requests": requests, "rounds": rounds, "runs": runs,
                                      "batch": batch})


if __name__ == "__main__":
    main()
