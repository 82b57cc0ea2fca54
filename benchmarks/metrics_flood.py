"""The Prometheus endpoint under a flood: a daemon's block time while a client scrapes it
1 000 times a second, against the same daemon left alone, rounds alternating.

The daemon runs the simulator at 4096 Hz in blocks of 8, pinned to one CPU; this process
(the client) is pinned to the other.  The figure is the daemon's own block-time histogram
(stages and sinks, from its control socket) over each round; the ratio is flood ÷ idle per
round pair, and the median is reported.

    python benchmarks/metrics_flood.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import _results
import numpy as np

CONFIG = """
[table]
id = "flood"
sensors = 4
sample_rate_hz = 4096
block_size = 8

[daemon]
control_socket = "{ctl}"
prometheus_port = 0
cpu_affinity = [{cpu}]

[[source]]
driver = "sim"
duration_s = 0

[[sink]]
driver = "udp"
address = "127.0.0.1:{sink}"
"""


def query(path: str) -> dict:
    with socket.socket(socket.AF_UNIX) as s:
        s.settimeout(5)
        s.connect(path)
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    return json.loads(data)


def scrape(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=1.0) as s:
            s.sendall(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n")
            got = b""
            while chunk := s.recv(65536):
                got += chunk
        return got.startswith(b"HTTP/1.1 200")
    except OSError:
        return False


def flood(port: int, rate: float, stop: threading.Event, out: dict) -> None:
    """``rate`` scrapes a second, paced, until ``stop``."""
    n = ok = 0
    t0 = time.perf_counter()
    while not stop.is_set():
        due = t0 + n / rate
        delay = due - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        ok += scrape(port)
        n += 1
    out["requests"], out["ok"] = n, ok
    out["rate"] = n / (time.perf_counter() - t0)


def one_round(tmp: Path, seconds: float, rate: float | None, cpus: tuple[int, int]) -> dict:
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    ctl = tmp / "ctl.sock"
    cfg = tmp / "q.toml"
    cfg.write_text(CONFIG.format(ctl=ctl, cpu=cpus[1], sink=sink.getsockname()[1]))
    proc = subprocess.Popen([sys.executable, "-m", "quatd.cli", "run", "--config", str(cfg)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end and not ctl.exists():
            time.sleep(0.1)
        time.sleep(1.0)  # past start-up
        port = query(str(ctl))["metrics"]["port"]
        before = query(str(ctl))["block_time_us"]["count"]
        stop, out = threading.Event(), {}
        t = None
        if rate:
            t = threading.Thread(target=flood, args=(port, rate, stop, out))
            t.start()
        time.sleep(seconds)
        stop.set()
        if t is not None:
            t.join(10)
        snap = query(str(ctl))
    finally:
        proc.terminate()
        proc.wait(10)
        sink.close()
    return {"flood": bool(rate), "block_time_us": snap["block_time_us"],
            "blocks": snap["block_time_us"]["count"] - before, "client": out,
            "metrics": snap.get("metrics", {})}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--rate", type=float, default=1000.0, help="scrapes per second")
    ap.add_argument("--json", type=Path, default=Path("benchmarks/results/metrics_flood.json"))
    args = ap.parse_args(argv)
    seconds, rounds = (3.0, 1) if args.quick else (10.0, 3)
    cpus = sorted(os.sched_getaffinity(0))
    pins = (cpus[0], cpus[-1])
    os.sched_setaffinity(0, {pins[0]})
    res = []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(rounds):
            for rate in (None, args.rate):
                res.append(one_round(Path(tmp), seconds, rate, pins))
    idle = [r for r in res if not r["flood"]]
    hot = [r for r in res if r["flood"]]
    ratios = [h["block_time_us"]["p99"] / i["block_time_us"]["p99"]
              for i, h in zip(idle, hot, strict=True)]
    result = {"benchmark": "metrics_flood", "quick": args.quick, "seconds": seconds,
              "rounds": rounds, "rate": args.rate, "rounds_detail": res,
              "block_p99_ratio_median": float(np.median(ratios))}
    print(f"block time with a {args.rate:g}/s metrics flood vs idle, {rounds} × {seconds:g} s")
    for i, h in zip(idle, hot, strict=True):
        print(f"  idle p50 {i['block_time_us']['p50']:.1f} p99 {i['block_time_us']['p99']:.1f} "
              f"µs   flood p50 {h['block_time_us']['p50']:.1f} p99 "
              f"{h['block_time_us']['p99']:.1f} µs   scrapes {h['client'].get('ok', 0)} ok "
              f"of {h['client'].get('requests', 0)} ({h['client'].get('rate', 0):.0f}/s)")
    print(f"  p99 flood ÷ idle, median: {result['block_p99_ratio_median']:.2f}")
    return _results.write(args.json, result)


if __name__ == "__main__":
    main()
