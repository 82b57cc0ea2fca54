"""The live view's cost: its server's CPU, and the daemon's block path with and without it.

A real ``quatd run`` (the simulator at 4096 Hz, 4 sensors, block 8: 512 blocks a second on
each of two udp sinks, world + attitude and body, multicast), pinned to a core of its own as
the README says to install it (the view and the browser on the other), runs in alternating
rounds
without and with ``quatd view`` attached and a page open in headless Chromium (Playwright).
The control loop (``python -m quatd.client`` on the world stream) reads in every round: a
multicast group's every reader costs the sender a copy.  Per round: the daemon's CPU and its
block-path latency p50 / p99 (arrival of a block's last
reading → its hand-over to the sinks, from its control socket, which resets with each
fresh daemon), and with the view its server's CPU and the pushes the page took.

    python benchmarks/view.py [--quick] [--seconds 20] [--rounds 2] [--json PATH]
"""

from __future__ import annotations

import argparse
import os
import random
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

CHROMIUM = "/usr/bin/chromium"


def _config(tmp: Path, group: str, port: int, daemon_cpu: int) -> Path:
    path = tmp / "view.toml"
    path.write_text(f"""
[table]
id = "view-bench"
sensors = 4
sample_rate_hz = 4096
block_size = 8

[daemon]
control_socket = "{tmp}/ctl.sock"
cpu_affinity = [{daemon_cpu}]

[[source]]
driver = "sim"
duration_s = 0
realtime = true

[[sink]]
driver = "udp"
address = "{group}:{port}"
include_angles = true

[[sink]]
driver = "udp"
address = "{group}:{port + 1}"
publish = "body"
""")
    return path


def _world(config: Path) -> str:
    import tomllib

    return tomllib.loads(config.read_text())["sink"][0]["address"]


def _round(config: Path, seconds: float, view: bool) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
    daemon, ctl = run_daemon(config)
    out: dict = {"view": view}
    # the control loop, in both rounds: a reader of the world stream (quatd.client)
    loop = subprocess.Popen([sys.executable, "-m", "quatd.client", _world(config)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    procs = [daemon, loop]
    try:
        browser = pw = None
        if view:
            v = subprocess.Popen([sys.executable, "-m", "quatd.cli", "view", "--config",
                                  str(config), "--listen", "127.0.0.1:0"], env=env,
                                 stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            procs.append(v)
            url = v.stdout.readline().split()[-1]
            from playwright.sync_api import sync_playwright

            pw = sync_playwright().start()
            browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=[
                "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-first-run"])
            page = browser.new_page()
            page.goto(url)
            page.wait_for_function("Number(document.body.dataset.updates || 0) > 5")
        time.sleep(1.0)
        c0 = {p.pid: cpu_seconds(p.pid) for p in procs}
        t0 = time.monotonic()
        time.sleep(seconds)
        wall = time.monotonic() - t0
        cpu = {p.pid: (cpu_seconds(p.pid) - c0[p.pid]) / wall * 100 for p in procs}
        snap = query(ctl)
        out["daemon_cpu"] = cpu[daemon.pid]
        out["latency_us"] = snap["latency_us"]
        out["block_time_us"] = snap["block_time_us"]
        if view:
            out["view_cpu"] = cpu[procs[2].pid]
            doc = page.evaluate("fetch('/api/latest').then(r => r.json())")
            out["view_missed_blocks"] = doc["missed"]
            out["view_server"] = doc["server"]
            out["page_updates"] = int(page.evaluate("document.body.dataset.updates"))
            browser.close()
            pw.stop()
    finally:
        for p in reversed(procs):
            p.terminate()
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="4 s rounds, one each (CI)")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--json", type=Path, default=_results.DIR / "view.json")
    args = ap.parse_args(argv)
    if args.quick:
        args.seconds, args.rounds = 4.0, 1
    tmp = Path(tempfile.mkdtemp(prefix="quatd-view-"))
    group = f"239.78.{random.randint(1, 250)}.{random.randint(1, 250)}"
    # as the README says to install it: the daemon on a core of its own, the rest (this
    # controller-less bench's browser and the view) on the other
    cpus = sorted(os.sched_getaffinity(0))
    config = _config(tmp, group, free_port(), cpus[-1])
    if len(cpus) > 1:
        os.sched_setaffinity(0, set(cpus[:-1]))
    rounds = []
    for _ in range(args.rounds):
        rounds.append(_round(config, args.seconds, view=False))
        rounds.append(_round(config, args.seconds, view=True))
    for r in rounds:
        lat = r["latency_us"]
        extra = (f"  view CPU {r['view_cpu']:.1f} %, missed {r['view_missed_blocks']}, "
                 f"skipped {r['view_server']['skipped']}, page updates {r['page_updates']}"
                 if r["view"] else "")
        print(f"{'with view' if r['view'] else 'without':<10} daemon CPU "
              f"{r['daemon_cpu']:5.1f} %  p50 {lat['p50']:6.0f} µs  p99 {lat['p99']:6.0f} µs"
              f"{extra}")
    with_v = [r for r in rounds if r["view"]]
    res = {"benchmark": "view", "quick": args.quick, "seconds": args.seconds,
           "rounds": rounds,
           "view_cpu_median": float(np.median([r["view_cpu"] for r in with_v])),
           "p99_without": [r["latency_us"]["p99"] for r in rounds if not r["view"]],
           "p99_with": [r["latency_us"]["p99"] for r in with_v]}
    print(f"view CPU median {res['view_cpu_median']:.1f} % of a core")
    return _results.write(args.json, res)


if __name__ == "__main__":
    res = main()
    sys.exit(0 if all(r["view_missed_blocks"] == 0 for r in res["rounds"] if r["view"])
             else 1)
