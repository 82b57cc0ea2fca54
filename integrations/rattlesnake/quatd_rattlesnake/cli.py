"""``quatd-rattlesnake``: Rattlesnake's closed loop through quatd.

    quatd-rattlesnake run --way in-process --out runs/a      # one headless closed-loop run
    quatd-rattlesnake bench --out runs/bench --png fig.png   # the three ways, same plant
    quatd-rattlesnake analyze runs/bench/*                   # the table of finished runs
    quatd-rattlesnake gui --config rattlesnake.toml --rattlesnake-src ~/rattlesnake
    quatd-rattlesnake check --config rattlesnake.toml        # the integration's file

Exit codes: 0 done, 1 the run failed (the reason on stderr and in Rattlesnake.log),
2 a bad configuration or source folder, 3 the watchdog ended a run that overran.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from quatd_rattlesnake import RATTLESNAKE_VERSION, __version__


def _settings(args: argparse.Namespace):
    from quatd_rattlesnake.headless import RandomSettings, TransientSettings

    kind = TransientSettings if args.environment == "transient" else RandomSettings
    s = kind(control_s=args.control_s)
    if args.level is not None:
        s.level_g2hz = (args.level, args.level, args.level)
    if args.control_law:
        s.control_law = args.control_law
        s.control_law_type = args.control_law_type
    if getattr(args, "gain", None) is not None:
        s.control_parameters = str(args.gain)
    if getattr(args, "iterations", None) is not None and hasattr(s, "iterations"):
        s.iterations = args.iterations
    return s


def cmd_run(args: argparse.Namespace) -> int:
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
    from quatd_rattlesnake.closedloop import run_way
    from quatd_rattlesnake.processes import Reaper

    reaper = Reaper(args.timeout)
    try:
        summary = run_way(args.way, Path(args.out), _settings(args))
    except Exception as exc:
        print(f"quatd-rattlesnake run: {exc}", file=sys.stderr)
        reaper.cleanup()
        return 1
    reaper.cleanup()
    print(json.dumps({k: summary[k] for k in ("way", "ok", "elapsed_s",
                                              "rattlesnake_rms_db_error")}))
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from quatd_rattlesnake import analysis

    results = [analysis.analyse(Path(d), args.tail_s) for d in args.runs]
    print(analysis.table(results))
    if args.png:
        analysis.figure(results, Path(args.png))
    if args.json:
        Path(args.json).write_text(json.dumps([analysis.public(r) for r in results],
                                              indent=1))
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    """Each way in a process of its own, one after the other, on the same plant."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()
    folders = []
    for way in args.ways:
        folder = out / way
        cmd = [sys.executable, "-m", "quatd_rattlesnake.cli", "run", "--way", way,
               "--out", str(folder), "--control-s", str(args.control_s),
               "--timeout", str(args.timeout), "--environment", args.environment]
        if args.level is not None:
            cmd += ["--level", str(args.level)]
        t0 = time.monotonic()
        r = subprocess.run(cmd, start_new_session=True, timeout=args.timeout + 30)
        print(f"{way}: exit {r.returncode} in {time.monotonic() - t0:.0f} s", flush=True)
        if r.returncode != 0:
            return 1
        folders.append(str(folder))
    ns = argparse.Namespace(runs=folders, tail_s=args.tail_s, png=args.png,
                            json=args.json or str(out / "bench.json"))
    rc = cmd_analyze(ns)
    print(f"load average at start {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, at end "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return rc


def cmd_gui(args: argparse.Namespace) -> int:
    from quatd_rattlesnake import gui
    from quatd_rattlesnake.config import WayConfigError

    try:
        gui.launch(args.config, args.rattlesnake_src, args.hardware, args.rattlesnake_args,
                   plant=args.plant)
    except (gui.SourceError, WayConfigError, ValueError) as exc:
        print(f"quatd-rattlesnake gui: {exc}", file=sys.stderr)
        return 2
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    from quatd_rattlesnake.config import WayConfig, WayConfigError

    try:
        cfg = WayConfig.load(args.config)
    except WayConfigError as exc:
        for p in exc.problems:
            print(f"{args.config}: {p}", file=sys.stderr)
        return 2
    print(f"{args.config}: OK ({cfg.way}, {cfg.table.sensors} sensors, write {cfg.write}, "
          f"quatd {cfg.quatd_path.name})")
    return 0


def parser() -> argparse.ArgumentParser:
    from quatd_rattlesnake.closedloop import WAYS

    ap = argparse.ArgumentParser(
        prog="quatd-rattlesnake",
        description=f"quatd as the input transformation of Rattlesnake {RATTLESNAKE_VERSION}'s "
                    "MIMO control (GPL-3.0-or-later).")
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--environment", choices=("random", "transient"), default="random",
                       help="Rattlesnake's MIMO random vibration (default) or MIMO transient "
                            "(the reference time history played repeatedly)")
        p.add_argument("--control-s", type=float, default=40.0,
                       help="seconds of control after system identification (default 40)")
        p.add_argument("--level", type=float, default=None,
                       help="reference ASD below the knee, g²/Hz (default 0.03)")
        p.add_argument("--timeout", type=float, default=600.0,
                       help="watchdog: end everything after this many seconds")
        p.add_argument("--tail-s", type=float, default=20.0,
                       help="seconds of control, at its end, that are analysed")

    p = sub.add_parser("run", help="one headless closed-loop run on the rocking table")
    p.add_argument("--way", choices=WAYS, required=True)
    p.add_argument("--out", required=True, help="folder for the run's files")
    p.add_argument("--control-law", default="",
                   help="FILE.py:FUNCTION, a Rattlesnake 3.0.2 control law (default: the "
                        "integration's closed-loop pseudo-inverse)")
    p.add_argument("--control-law-type", type=int, default=0,
                   help="with --control-law: 0 function, 1 generator, 2 class")
    p.add_argument("--gain", type=float, default=None,
                   help="the control law's correction gain (transient default 0.7, "
                        "random 0.5)")
    p.add_argument("--iterations", type=int, default=None,
                   help="transient: starts of control, the loop closing between (4)")
    common(p)
    p.set_defaults(fn=cmd_run)
    p = sub.add_parser("bench", help="the three ways, one after the other, same plant")
    p.add_argument("--out", required=True)
    p.add_argument("--ways", nargs="+", choices=WAYS, default=list(WAYS))
    p.add_argument("--png", default=None)
    p.add_argument("--json", default=None)
    common(p)
    p.set_defaults(fn=cmd_bench)
    p = sub.add_parser("analyze", help="the side-by-side table of finished runs")
    p.add_argument("runs", nargs="+")
    p.add_argument("--png", default=None)
    p.add_argument("--json", default=None)
    p.add_argument("--tail-s", type=float, default=20.0)
    p.set_defaults(fn=cmd_analyze)
    p = sub.add_parser("gui", help="Rattlesnake's GUI from a source checkout, way hooked in")
    p.add_argument("--config", required=True, help="the integration's file (rattlesnake.toml)")
    p.add_argument("--rattlesnake-src", required=True,
                   help="Rattlesnake's source checkout (rattlesnake.py, components/*.ui)")
    p.add_argument("--hardware", default="state-space",
                   help="the backend to wrap: nidaqmx, lanxi, data-physics, exodus, "
                        "state-space (default), sdynpy")
    p.add_argument("--plant", action="store_true",
                   help="the state-space hardware is the rocking table (plant.toml)")
    p.add_argument("rattlesnake_args", nargs="*", help="passed to rattlesnake.py (RANDOM ...)")
    p.set_defaults(fn=cmd_gui)
    p = sub.add_parser("check", help="check the integration's file (and quatd's [table])")
    p.add_argument("--config", required=True)
    p.set_defaults(fn=cmd_check)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    return int(args.fn(args))


if __name__ == "__main__":
    sys.exit(main())
