"""The live convention check's cost, and its false-alarm record with the right convention.

A real ``quatd run`` (the simulated controller at 4096 Hz, 4 DC-coupled sensors, block 8,
seismic motion of ±8°, 0.5 mg noise, 16-bit readings; one udp sink), pinned to a core of
its own, runs in alternating rounds without and with ``[convention_check] enabled =
true``.  Per round: the daemon's CPU, the check worker's CPU (on the other core), the block
path's latency p50 / p99 and block time p99 from the control socket.  Then one long run
with the check on, the sensors at known positions (both checks; at 1024 Hz, the rigid
simulator being dear) and the right convention configured: how many checks ran, how many
failed, how often ``CONVENTION_SUSPECT`` was raised (the issue: never in 10 minutes).

    python benchmarks/convention_check.py [--quick] [--seconds 30] [--rounds 2]
                                          [--long 600] [--json PATH]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _results
import numpy as np
from quatd.drivers.peer import free_port

from quatd.bench.process import cpu_seconds, run_daemon
from quatd.service.control import query


def _config(tmp: Path, port: int, cpu: int, check: bool, rigid: bool) -> Path:
    path = tmp / f"check-{int(check)}-{int(rigid)}.toml"
    position = ("position = [[0.5, 0.5, 0.0], [-0.5, 0.5, 0.0], [-0.5, -0.5, 0.0], "
                "[0.5, -0.5, 0.3]]" if rigid else "")
    path.write_text(f"""
[table]
id = "check-bench"
sensors = 4
sample_rate_hz = 4096
block_size = 8
gravity = 1.0
{position}

[daemon]
control_socket = "{tmp}/ctl.sock"
cpu_affinity = [{cpu}]

[convention_check]
enabled = {str(check).lower()}

[[source]]
driver = "sim"
duration_s = 0
realtime = true
rotation_deg = 8.0
rotation_f_high_hz = 2.0
accel_amplitude = 0.2
gravity = 1.0
rigid = {str(rigid).lower()}
noise = 0.0005
quantize_bits = 16
quantize_range = 8.0

[[sink]]
driver = "udp"
address = "127.0.0.1:{port}"
""")
    return path


def _children(pid: int) -> list[int]:
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _round(config: Path, seconds: float) -> dict:
    daemon, ctl = run_daemon(config)
    try:
        time.sleep(1.0)
        pids = [daemon.pid, *_children(daemon.pid)]
        c0 = {p: cpu_seconds(p) for p in pids}
        t0 = time.monotonic()
        time.sleep(seconds)
        wall = time.monotonic() - t0
        cpu = {p: (cpu_seconds(p) - c0[p]) / wall * 100 for p in pids}
        snap = query(ctl)
        stages = [s for s in snap["stages"] if s.get("driver") == "ConventionCheck"]
        return {"check": bool(stages), "daemon_cpu": cpu[daemon.pid],
                "worker_cpu": sum(v for p, v in cpu.items() if p != daemon.pid),
                "latency_us": snap["latency_us"], "block_time_us": snap["block_time_us"],
                "samples_out": snap["counters"]["samples_out"],
                "stage": stages[0] if stages else None}
    finally:
        daemon.terminate()
        try:
            daemon.wait(20)
        except subprocess.TimeoutExpired:
            daemon.kill()


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="15 s rounds, one each, no long run")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--long", type=float, default=600.0, help="the long run's seconds")
    ap.add_argument("--json", type=Path, default=_results.DIR / "convention_check.json")
    args = ap.parse_args(argv)
    if args.quick:
        args.seconds, args.rounds, args.long = 15.0, 1, 0.0
    tmp = Path(tempfile.mkdtemp(prefix="quatd-check-"))
    cpus = sorted(os.sched_getaffinity(0))
    port = free_port()
    # the rounds: DC sensors without positions (the gravity check; a point-mass simulator
    # costs the daemon little, so the block path is not crowded by the source); the long
    # run: sensors at positions (both checks), at 1024 Hz (the rigid simulator computes
    # ω and α of every sample in the daemon)
    configs = {check: _config(tmp, port, cpus[-1], check, False) for check in (False, True)}
    long_config = _config(tmp, port, cpus[-1], True, True)
    long_config.write_text(long_config.read_text().replace("sample_rate_hz = 4096",
                                                           "sample_rate_hz = 1024"))
    if len(cpus) > 1:
        os.sched_setaffinity(0, set(cpus[:-1]))
    rounds = []
    for _ in range(args.rounds):
        for check in (False, True):
            rounds.append(_round(configs[check], args.seconds))
    for r in rounds:
        lat, blk = r["latency_us"], r["block_time_us"]
        extra = (f"  worker CPU {r['worker_cpu']:.1f} %, checks {r['stage']['checks']}, "
                 f"fails {r['stage']['fails']}, dropped {r['stage']['dropped']}"
                 if r["check"] else "")
        print(f"{'check on' if r['check'] else 'check off':<10} daemon CPU "
              f"{r['daemon_cpu']:5.1f} %  p50 {lat['p50']:6.0f} µs  p99 {lat['p99']:6.0f} µs  "
              f"block p99 {blk['p99']:5.1f} µs{extra}")
    res = {"benchmark": "convention_check", "quick": args.quick, "seconds": args.seconds,
           "rounds": rounds,
           "p99_off": [r["latency_us"]["p99"] for r in rounds if not r["check"]],
           "p99_on": [r["latency_us"]["p99"] for r in rounds if r["check"]],
           "worker_cpu_median": float(np.median([r["worker_cpu"] for r in rounds
                                                 if r["check"]]))}
    if args.long:
        r = _round(long_config, args.long)
        st = r["stage"]
        res["long"] = {"seconds": args.long, "checks": st["checks"], "fails": st["fails"],
                       "raised": st["raised"], "suspect_samples": st["suspect_samples"],
                       "samples_out": r["samples_out"], "p99_us": r["latency_us"]["p99"],
                       "worker_cpu": r["worker_cpu"], "state": st["state"]}
        print(f"long run {args.long:g} s, right convention: {st['checks']} checks, "
              f"{st['fails']} failed, raised {st['raised']} times, "
              f"{st['suspect_samples']} samples flagged of {r['samples_out']}")
    return _results.write(args.json, res)


if __name__ == "__main__":
    res = main()
    bad = res.get("long", {}).get("raised", 0) or any(
        r["stage"]["raised"] for r in res["rounds"] if r["check"])
    sys.exit(1 if bad else 0)
