"""The block path while its helper processes are killed: restarts never stall it.

A real ``quatd record`` (the simulated controller at 4096 Hz, 4 DC-coupled sensors, block 8,
the live convention check on, one udp sink, the record sink's chunks of 1024 rows), pinned
to a core of its own, runs twice for ``--seconds``: once calm, once with a helper (the
convention check's worker, the record writer, in turn) killed with SIGKILL every second.
Per run, the block path's time (every stage and sink per block: the daemon's own
histogram, ``block_time_us`` on the control socket) at p50 / p99 / p99.9 / max, the
latency, the kills and the restarts the daemon counted, and the load average around it
(the machine may be shared: read the figures against it).  The issue's bound: the max
under 1 ms with a kill a second for 30 s (a fork from the block path cost 8-11.5 ms a
restart).

    python benchmarks/helper_restarts.py [--seconds 30] [--json PATH]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _results
from quatd.drivers.peer import free_port

from quatd.service.control import query

WORKER = "quatd.stream.health_worker"
WRITER = "quatd.drivers.record.writer"


def _config(tmp: Path, port: int, cpu: int | None) -> Path:
    path = tmp / "restarts.toml"
    pin = f"cpu_affinity = [{cpu}]" if cpu is not None else ""
    path.write_text(f"""
[table]
id = "restarts-bench"
sensors = 4
sample_rate_hz = 4096
block_size = 8
gravity = 1.0

[daemon]
control_socket = "{tmp}/ctl.sock"
{pin}

[convention_check]
enabled = true

[[source]]
driver = "sim"
duration_s = 0
realtime = true
rotation_deg = 8.0
rotation_f_high_hz = 2.0
accel_amplitude = 0.2
gravity = 1.0
noise = 0.0005
quantize_bits = 16
quantize_range = 8.0

[[sink]]
driver = "udp"
address = "127.0.0.1:{port}"
""")
    return path


def helpers(pid: int, module: str) -> list[int]:
    """``pid``'s children (from any of its threads) running ``python -m module``."""
    found = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):
            for child in (task / "children").read_text().split():
                if module.encode() in Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0"):
                    found.append(int(child))
    return found


def _run(config: Path, out: Path, seconds: float, kill: bool) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
    proc = subprocess.Popen([sys.executable, "-m", "quatd.cli", "record", "--config",
                             str(config), "--out", str(out), "--chunk", "1024",
                             "--if-exists", "replace"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    ctl = str(config.parent / "ctl.sock")
    try:
        end = time.monotonic() + 120
        while time.monotonic() < end:  # ready, and both helpers at work
            with contextlib.suppress(OSError, StopIteration, KeyError):
                snap = query(ctl)
                sink = next(s for s in snap["sinks"] if s["driver"] == "RecordSink")
                if sink.get("recorded", sink["samples"]) > 4096 and helpers(proc.pid, WORKER):
                    break
            time.sleep(0.2)
        load0 = os.getloadavg()
        kills, turn = 0, 0
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            tick = time.monotonic() + 1.0
            if kill:
                order = (WORKER, WRITER) if turn % 2 == 0 else (WRITER, WORKER)
                for module in order:
                    alive = helpers(proc.pid, module)
                    if alive:
                        with contextlib.suppress(ProcessLookupError):
                            os.kill(alive[0], signal.SIGKILL)
                            kills += 1
                        break
                turn += 1
            time.sleep(max(0.0, tick - time.monotonic()))
        snap = query(ctl)
        check = next(s for s in snap["stages"] if s["driver"] == "ConventionCheck")
        sink = next(s for s in snap["sinks"] if s["driver"] == "RecordSink")
        return {"kills": kills, "worker_exits": check["worker_exits"],
                "writer_exits": sink["writer_exits"], "start_errors": sink.get("start_errors", 0),
                "block_time_us": snap["block_time_us"], "latency_us": snap["latency_us"],
                "blocks": snap["counters"]["blocks"], "load_before": load0,
                "load_after": os.getloadavg()}
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--json", type=Path, default=_results.DIR / "helper_restarts.json")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="quatd-restarts-"))
    cpus = sorted(os.sched_getaffinity(0))
    pinned = cpus[-1] if len(cpus) > 1 else None
    config = _config(tmp, free_port(), pinned)
    if pinned is not None:  # this script and the helpers on the other cores
        os.sched_setaffinity(0, set(cpus[:-1]))
    runs = {}
    for name, kill in (("calm", False), ("kills", True)):
        runs[name] = r = _run(config, tmp / f"{name}.zarr", args.seconds, kill)
        b = r["block_time_us"]
        print(f"{name:<6} block time p50 {b['p50']:6.1f}  p99 {b['p99']:6.1f}  p99.9 "
              f"{b['p999']:6.1f}  max {b['max']:7.1f} µs over {b['count']} blocks; kills "
              f"{r['kills']}, worker exits {r['worker_exits']}, writer exits "
              f"{r['writer_exits']}; load {r['load_before'][0]:.2f} → "
              f"{r['load_after'][0]:.2f}")
    res = {"benchmark": "helper_restarts", "seconds": args.seconds, "pinned_cpu": pinned,
           "runs": runs, "max_us_with_kills": runs["kills"]["block_time_us"]["max"]}
    return _results.write(args.json, res)


if __name__ == "__main__":
    res = main()
    sys.exit(0 if res["max_us_with_kills"] < 1000.0 else 1)
