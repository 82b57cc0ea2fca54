"""A first start after an install: cold, warm, and cold after ``quatd compile``.

For each configuration, with a Numba cache of its own (``NUMBA_CACHE_DIR`` in a temporary
folder, so nothing the machine has cached helps):

* **cold**: ``quatd run`` on the empty cache: seconds from the process's start to its
  compile line ("compiling quatd's kernels for …") and to ``READY=1`` (its sd_notify
  datagram, read from a notification socket of this script's own, as systemd reads it);
* **warm**: ``quatd run`` again on the cache the cold start filled;
* **compiled**: a fresh empty cache, ``quatd compile --config F`` (timed), then ``quatd
  run``: the first start of a service whose install ran ``quatd compile``.

The peer is the warm start: after ``quatd compile`` the first start should take as long.
Each run is stopped by SIGTERM once ready.  The machine may be shared: the load average is
reported beside the figures.

    python benchmarks/first_start.py [--config config/sim.toml ...] [--json PATH]
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import _results

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ("config/sim.toml", "config/can_fd.toml", "config/modbus_plc.toml")
COMPILING = "compiling quatd's kernels for"


def start(args: list[str], cache: Path, tmp: Path, timeout: float = 300.0) -> dict:
    """Run ``quatd ARGS`` with ``cache``; return the seconds to its compile line and to
    READY=1 (``run``) or to its exit (``compile``), and its output."""
    notify = tmp / f"notify-{time.monotonic_ns()}"
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind(str(notify))
    ns.settimeout(0.1)
    env = {k: v for k, v in os.environ.items() if k != "WATCHDOG_USEC"}
    env |= {"NUMBA_CACHE_DIR": str(cache), "NOTIFY_SOCKET": str(notify)}
    lines: list[tuple[float, str]] = []
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "quatd.cli", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def read() -> None:
        for line in proc.stdout:
            lines.append((time.monotonic() - t0, line.rstrip()))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    out: dict = {"ready_s": None, "exit_s": None}
    try:
        end = t0 + timeout
        while time.monotonic() < end:
            if args[0] == "compile" and proc.poll() is not None:
                out["exit_s"] = time.monotonic() - t0
                out["rc"] = proc.returncode
                break
            if args[0] == "run" and proc.poll() is not None:
                out["rc"] = proc.returncode
                break
            try:
                msg = ns.recv(4096).decode()
            except TimeoutError:
                continue
            if "READY=1" in msg:
                out["ready_s"] = time.monotonic() - t0
                break
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        reader.join(5)
        ns.close()
        notify.unlink(missing_ok=True)
    said = next((t for t, ln in lines if COMPILING in ln), None)
    out["compile_line_s"] = said
    out["output"] = [ln for _, ln in lines][-8:]
    return out


def measure(config: str, tmp: Path) -> dict:
    cache = tmp / f"cache-{Path(config).stem}"
    cold = start(["run", "--config", config], cache, tmp)
    warm = start(["run", "--config", config], cache, tmp)
    fresh = tmp / f"fresh-{Path(config).stem}"
    compiled = start(["compile", "--config", config], fresh, tmp)
    after = start(["run", "--config", config], fresh, tmp)
    return {"config": config, "cold": cold, "warm": warm, "compile": compiled,
            "after_compile": after}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", action="append", help="configurations (default: three)")
    ap.add_argument("--json", type=Path, default=_results.DIR / "first_start.json")
    args = ap.parse_args(argv)
    configs = args.config or list(CONFIGS)
    res: dict = {"load_before": os.getloadavg(), "runs": []}
    with tempfile.TemporaryDirectory(prefix="quatd-first-") as d:
        for cfg in configs:
            r = measure(cfg, Path(d))
            res["runs"].append(r)

            def f(x: float | None) -> str:
                return "-" if x is None else f"{x:.2f}"

            print(f"{cfg}: cold: compile line {f(r['cold']['compile_line_s'])} s, "
                  f"ready {f(r['cold']['ready_s'])} s; warm ready {f(r['warm']['ready_s'])} s;"
                  f" quatd compile {f(r['compile']['exit_s'])} s, then ready "
                  f"{f(r['after_compile']['ready_s'])} s (compile line "
                  f"{f(r['after_compile']['compile_line_s'])})", flush=True)
            for k in ("cold", "warm", "after_compile"):
                if r[k]["ready_s"] is None:
                    print(f"  {k} never ready:", *r[k]["output"], sep="\n    ")
    res["load_after"] = os.getloadavg()
    print(f"load average before {res['load_before'][0]:.2f}, "
          f"after {res['load_after'][0]:.2f}")
    return _results.write(args.json, res)


if __name__ == "__main__":
    main()
