"""Command line.

    quatd run --config FILE        run the service for one table
    quatd compile --config FILE    compile and cache its kernels ahead of the first start
    quatd record --config FILE --out DIR [--seconds S] [--capture LOG.blf]
                                   run it with a record sink added (a Zarr recording)
    quatd replay FILE --config FILE [--speed X] [--record DIR]
                                   run its pipeline on a recording or a CAN log
    quatd view --config FILE [--listen 127.0.0.1:8088]
                                   a live web page of the running daemon's stream
    quatd doctor [RECORDING] --config FILE [--live S] [--png FILE] [--json FILE]
                                   which angle convention and mountings a recorded test
                                   shows, against the configuration's
    quatd check-config FILE [--explain]
                                   exit 0 if valid, else 2 and every problem as key.path: msg
    quatd status [--socket PATH | --config FILE] [--json]
    quatd bench hil --transport {can,modbus,udp} --rate HZ --sensors K --block N
                    --seconds S --rounds R --json PATH [--report PNG]
    quatd demo [--out DIR]         the embedded demonstration (what `make demo` runs)
    quatd correct INPUT... -o OUT [--config FILE] [--map KEY=NAME ...] [--scheduler ADDR]
                                   offline correction of recordings and archives
"""

from __future__ import annotations

import argparse
import json
import sys

from quatd.service import logs


def _run(args: argparse.Namespace) -> int:
    logs.setup(args.log_level)
    # before the imports: some kernels are compiled when their module is imported
    from quatd.service.compiling import CompileWatch
    from quatd.service.notify import Notifier

    notifier = Notifier()
    watch = CompileWatch(args.config, notifier).start()
    from quatd.service.daemon import Daemon

    return Daemon(args.config, notifier=notifier, compile_watch=watch).run()


def _compile(args: argparse.Namespace) -> int:
    logs.setup(args.log_level)
    from quatd.service.compiling import CompileWatch

    watch = CompileWatch(args.config).start()
    from quatd.service.precompile import precompile

    return precompile(args.config, watch)


def _record(args: argparse.Namespace) -> int:
    from quatd.service.recorder import record

    logs.setup(args.log_level)
    return record(args.config, args.out, args.seconds, args.chunk, args.if_exists,
                  args.capture)


def _replay(args: argparse.Namespace) -> int:
    from quatd.service.recorder import replay

    logs.setup(args.log_level)
    return replay(args.file, args.config, args.speed, args.record)


def _doctor(args: argparse.Namespace) -> int:
    try:
        from quatd.service.doctor import doctor
    except ImportError as exc:
        return _missing_extra("doctor", "offline", exc)
    logs.setup(args.log_level)
    return doctor(args.recording, args.config, args.live, args.png, args.json)


def _missing_extra(command: str, extra: str, exc: ImportError) -> int:
    print(f"{command}: needs the {extra} extra (pip install 'quatd[{extra}]'): {exc}",
          file=sys.stderr)
    return 1


def _view(args: argparse.Namespace) -> int:
    try:
        from quatd.view.server import serve
    except ImportError as exc:
        return _missing_extra("view", "view", exc)
    logs.setup(args.log_level)
    return serve(args.config, args.listen, args.seconds)


def _check_config(args: argparse.Namespace) -> int:
    from quatd.stream.config import (
        ConfigError,
        config_notes,
        config_warnings,
        explain_config,
        load_config,
    )

    try:
        cfg, options = load_config(args.file)
    except ConfigError as exc:
        for p in exc.problems:
            print(p)
        print(f"{args.file}: {len(exc.problems)} problem(s)", file=sys.stderr)
        return 2
    for w in config_warnings(cfg):
        print(f"warning: {w}")
    for note in config_notes(cfg):
        print(note)
    if args.explain:
        for line in explain_config(cfg, options):
            print(line)
    print(f"{args.file}: OK")
    return 0


def _status(args: argparse.Namespace) -> int:
    from quatd.service.control import default_socket_path, query

    path = args.socket
    if path is None:
        if args.config is None:
            print("status: give --socket PATH or --config FILE", file=sys.stderr)
            return 2
        from quatd.stream.config import ConfigError, load_config

        try:
            cfg, _ = load_config(args.config)
        except ConfigError as exc:
            print(exc, file=sys.stderr)
            return 2
        path = cfg.daemon.control_socket or default_socket_path(cfg.table.id)
    try:
        snap = query(path)
    except OSError as exc:
        print(f"status: cannot reach quatd at {path}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(snap, indent=2))
        return 0
    c = snap["counters"]
    lat, blk = snap["latency_us"], snap["block_time_us"]
    print(f"table {snap['table']!r}, up {snap['uptime_s']:.0f} s")
    print(f"  samples  in {c['samples_in']}  out {c['samples_out']}  blocks {c['blocks']}")
    print(f"  problems gaps {c['gaps']}  duplicates {c['duplicates']}  late {c['late']}  "
          f"stale {c['stale']}  invalid {c['invalid']}  dropped {c['dropped']}  "
          f"sink errors {c['sink_errors']}")
    print(f"  latency  p50 {lat['p50']:.0f} µs  p99 {lat['p99']:.0f} µs  "
          f"(block time p99 {blk['p99']:.1f} µs)")
    for kind in ("sources", "stages", "sinks"):
        for i, e in enumerate(snap.get(kind, [])):
            if e.get("driver") == "ConventionCheck":  # the live check: its state, and why
                print(f"  convention {e['state']}: {e['reason']}  (checks {e['checks']}  "
                      f"fails {e['fails']}  raised {e['raised']}  suspect samples "
                      f"{e['suspect_samples']})")
                continue
            items = "  ".join(f"{k} {v}" for k, v in e.items() if k != "driver")
            print(f"  {kind[:-1]} {i} ({e['driver']}): {items}")
    return 0


def _bench_hil(args: argparse.Namespace) -> int:
    from pathlib import Path

    from quatd.bench.hil import Settings, hil
    from quatd.bench.report import print_summary

    st = Settings(transport=args.transport, rate=args.rate, sensors=args.sensors,
                  block=args.block, seconds=args.seconds, rounds=args.rounds,
                  with_relay=not args.no_relay, progress=args.progress, pin=not args.no_pin,
                  wake_per_frame=args.wake_per_frame, rigid=args.rigid_body,
                  replay=args.replay)
    res = hil(st, json_path=Path(args.json) if args.json else None,
              report=Path(args.report) if args.report else None)
    print_summary(res)
    if args.json:
        print(f"wrote {args.json}")
    if res.get("report"):
        print(f"report: {res['report']}")
    return 0 if res["samples_lost"] == 0 else 1


def _demo(args: argparse.Namespace) -> int:
    from pathlib import Path

    from quatd.bench.demo import demo

    return demo(seconds=args.seconds, out=Path(args.out))


def _correct(args: argparse.Namespace) -> int:
    try:
        from quatd.offline.batch import job_from_args, run, summary
        from quatd.offline.formats import InputError
    except ImportError as exc:
        return _missing_extra("correct", "offline", exc)
    cfg = None
    if args.config:
        from quatd.stream.config import ConfigError, load_config

        try:
            cfg, _ = load_config(args.config)
        except ConfigError as exc:
            for p in exc.problems:
                print(f"{args.config}: {p}", file=sys.stderr)
            return 2
    try:
        job = job_from_args(args, cfg)
        results = run(job)
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    lines, rc = summary(results)
    for line in lines:
        print(line, file=sys.stderr if line.startswith("error:") else sys.stdout)
    return rc


def main(argv: list[str] | None = None) -> int:
    from quatd.drivers.peer import peer_names

    ap = argparse.ArgumentParser(prog="quatd", description="quaternion correction daemon")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="run the service for one table")
    p.add_argument("--config", required=True, help="table configuration (TOML)")
    p.add_argument("--log-level", default="INFO",
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    p.set_defaults(fn=_run)

    p = sub.add_parser("compile", help="compile and cache every kernel a configuration's "
                                       "run loads (an install step: the service's first "
                                       "start is then a warm one)")
    p.add_argument("--config", required=True, help="table configuration (TOML)")
    p.add_argument("--log-level", default="INFO",
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    p.set_defaults(fn=_compile)

    p = sub.add_parser("record", help="run the service with a record sink added: every "
                                      "published sample, every channel, into a Zarr store")
    p.add_argument("--config", required=True, help="table configuration (TOML)")
    p.add_argument("--out", required=True, help="the Zarr store (a folder)")
    p.add_argument("--seconds", type=float, help="stop after this long (default: at SIGTERM "
                                                 "or when the sources finish)")
    p.add_argument("--chunk", type=int, help="rows per Zarr chunk (default 16384)")
    p.add_argument("--if-exists", choices=["append", "fail", "replace"],
                   help="what an existing store becomes (default append)")
    p.add_argument("--capture", metavar="FILE",
                   help="also capture every CAN source's bus into this python-can log "
                        "(BLF unless the name ends .log, .asc, .trc, .csv or .mf4)")
    p.add_argument("--log-level", default="INFO",
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    p.set_defaults(fn=_record)

    p = sub.add_parser("replay", help="run a configuration's pipeline on a recorded test "
                                      "(a recording, a file quatd correct reads, or a "
                                      "python-can log through the configured DBC)")
    p.add_argument("file", help=".zarr / .h5 / .csv / .mat, or a CAN log: .blf, .asc, "
                                ".log, .trc, .mf4")
    p.add_argument("--config", required=True, help="table configuration (TOML)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="1: the recorded pace, 2: twice as fast, 0: as fast as possible")
    p.add_argument("--record", metavar="DIR", help="add a record sink into this Zarr store")
    p.add_argument("--log-level", default="INFO",
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    p.set_defaults(fn=_replay)

    p = sub.add_parser("view", help="a live web page of a running daemon's stream (strip "
                                    "charts, status bits, latency)")
    p.add_argument("--config", required=True, help="the running daemon's configuration")
    p.add_argument("--listen", default="127.0.0.1:8088",
                   help="where the page is served (default 127.0.0.1:8088; port 0: any)")
    p.add_argument("--seconds", type=float, help="stop after this long (default: at SIGTERM)")
    p.add_argument("--log-level", default="INFO",
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    p.set_defaults(fn=_view)

    p = sub.add_parser("doctor", help="find the controller's angle convention and each "
                       "sensor's mounting from a recorded test, and judge the configuration "
                       "by them (exit 0 agrees, 1 contradicted, 2 cannot tell)")
    p.add_argument("recording", nargs="?", help="a quatd recording (.zarr), a file quatd "
                   "correct reads, or a python-can log (.blf, .asc, .log, ...)")
    p.add_argument("--config", required=True, help="table configuration (TOML)")
    p.add_argument("--live", type=float, metavar="SECONDS", help="record this long from "
                   "the configured source instead (publishing nothing)")
    p.add_argument("--png", help="write what each candidate would publish here")
    p.add_argument("--json", help="write the diagnosis as JSON here")
    p.add_argument("--log-level", default="INFO",
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    p.set_defaults(fn=_doctor)

    p = sub.add_parser("check-config", help="validate a configuration file")
    p.add_argument("file")
    p.add_argument("--explain", action="store_true",
                   help="say how each section will work (a Modbus map's requests, their "
                        "bus time)")
    p.set_defaults(fn=_check_config)

    p = sub.add_parser("status", help="show a running daemon's counters")
    p.add_argument("--socket", help="control socket path")
    p.add_argument("--config", help="the daemon's configuration (to find its socket)")
    p.add_argument("--json", action="store_true", help="print the raw JSON document")
    p.set_defaults(fn=_status)

    p = sub.add_parser("bench", help="benchmarks")
    bsub = p.add_subparsers(dest="bench", required=True)
    h = bsub.add_parser("hil", help="loopback hardware-in-the-loop bench against a relay")
    h.add_argument("--transport", choices=peer_names(), default="can",
                   help="a transport with a bench peer (entry points quatd.bench_peers)")
    h.add_argument("--rate", type=float, default=4096.0, help="sample rate, Hz")
    h.add_argument("--sensors", type=int, default=4)
    h.add_argument("--block", type=int, default=8)
    h.add_argument("--seconds", type=float, default=20.0, help="per round")
    h.add_argument("--rounds", type=int, default=3)
    h.add_argument("--json", help="write the results here")
    h.add_argument("--report", help="write a PNG report here (needs matplotlib)")
    h.add_argument("--no-relay", action="store_true", help="skip the relay rounds")
    h.add_argument("--progress", action="store_true")
    h.add_argument("--no-pin", action="store_true",
                   help="do not pin the controller and the daemon / relay to separate CPUs")
    h.add_argument("--wake-per-frame", action="store_true",
                   help="run the daemon woken by every frame (coalesce_wakeups = false; a "
                        "CAN source takes one frame per read): lower latency, more CPU")
    h.add_argument("--rigid-body", action="store_true",
                   help="the rigid-body stage on (the sensors on a 1.5 m square 0.5 m below "
                        "the reference point, the motion rigid): its dof checked where the "
                        "transport carries it (udp)")
    h.add_argument("--replay", metavar="FILE",
                   help="drive the controller from a recording (or a file quatd correct "
                        "reads) instead of the simulator: its sensors, rate and length; "
                        "truth is its recorded world when it has one")
    h.set_defaults(fn=_bench_hil)

    p = sub.add_parser("demo", help="simulated controller + daemon over loopback")
    p.add_argument("--seconds", type=float, default=8.0)
    p.add_argument("--out", default="quatd-demo",
                   help="folder for the report (demo.png) and the results (demo.json)")
    p.set_defaults(fn=_demo)

    p = sub.add_parser("correct", help="correct recordings and archives offline (Zarr, "
                                       "HDF5, CSV, .mat) with Dask")
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="files: .zarr (a quatd recording or any store), .h5, .csv, .mat")
    p.add_argument("-o", "--out", required=True,
                   help="the output file (one input, with a .zarr / .h5 / .csv suffix) or a "
                        "folder (one <name>.zarr per input)")
    p.add_argument("--config", help="take the table's order, mounting, gravity, angle "
                                    "units, limits and [offline] map from this file")
    p.add_argument("--map", action="append", metavar="KEY=NAME",
                   help="which column / dataset holds what: accel.0.x=ax0, "
                        "attitude.roll=roll, accel=/data/acc, t=time (repeatable)")
    p.add_argument("--format", choices=["zarr", "hdf5", "csv"], help="output format")
    p.add_argument("--order", help="rotation order: body, world or a permutation of xyz")
    p.add_argument("--angle-units", choices=["rad", "deg"],
                   help="what the files' angles are in, when they do not say")
    p.add_argument("--gravity", type=float, help="subtract from world z (acceleration units)")
    p.add_argument("--chunk", type=int, help="time rows per chunk")
    p.add_argument("--keep", metavar="VARS",
                   help="the input's variables the output carries beside world and status: "
                        "none, all, or a list (accel,angles); default t,seq,recv_ns (the "
                        "inputs stay in their file, named by the source_file attribute)")
    p.add_argument("--threads", type=int, help="threads (per worker with --workers)")
    p.add_argument("--workers", type=int, help="a local Dask cluster of this many processes")
    p.add_argument("--scheduler", help="a Dask distributed scheduler, tcp://HOST:8786")
    p.add_argument("--resume", action="store_true",
                   help="skip inputs already corrected (their .done marker exists)")
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    p.add_argument("--progress", action="store_true", default=None,
                   help="a progress bar (default: when stderr is a terminal)")
    p.add_argument("--no-progress", dest="progress", action="store_false")
    p.set_defaults(fn=_correct)

    args = ap.parse_args(argv)
    return int(args.fn(args))


if __name__ == "__main__":
    sys.exit(main())
