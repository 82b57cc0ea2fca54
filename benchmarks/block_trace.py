"""Where one block's time goes on the daemon's path: µs per part, CAN FD or UDP, paced.

The bench's controller (``quatd bench hil``'s peer, this process, pinned to one CPU)
streams at real-time pace to a traced pipeline in a child process (pinned to the other
CPU) that runs as ``quatd run`` does (its configuration is the bench's, the loop a
``Pipeline.step`` loop beside a signal pipe).  In the child every part of the path is
wrapped in a timer before the pipeline is built: the waits (``select``, the batch
``recvmmsg``), the receive and send calls, the decoders, the join, the stages, the
encoders, the compiled block pass, and the Python between them (the self time of the
loop, the source's and sink's methods).  Each part's time is its *self* time (the parts
it calls are their own parts), summed over the work of one published block; the figures
are medians over the blocks of the run (the first second left out).  A wrapper costs
itself ~0.2–0.4 µs a call, measured at start and said as ``tracer``; it is taken out of
``between`` (where it lands).

    python benchmarks/block_trace.py --transport can --block 8 [--rigid-body] \\
        [--seconds 10] [--json PATH]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import signal
import socket
import sys
import time
import tomllib
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

#: parts that wait for input: not work, left out of the block's total
WAITS = ("wait: select", "wait+recv: recvmmsg", "wait+recv: compiled")


class Tracer:
    """Self-time accounting of wrapped callables, per published block.  A wrapper's own
    cost lands in its caller's self time: each part's figure has ``made`` (wrapped calls
    it made) times the calibrated cost taken out."""

    def __init__(self) -> None:
        self.stack: list[list] = []
        self.acc: dict[str, int] = defaultdict(int)
        self.made: dict[str, int] = defaultdict(int)
        self.blocks: list[tuple[int, dict[str, int], dict[str, int]]] = []
        self.keep = False

    def wrap(self, fn: Any, label: str) -> Any:
        stack, acc, made, clock = self.stack, self.acc, self.made, time.perf_counter_ns

        def timed(*args: Any, **kw: Any) -> Any:
            if stack:
                made[stack[-1][0]] += 1
            t0 = clock()
            stack.append([label, 0])
            try:
                return fn(*args, **kw)
            finally:
                dt = clock() - t0
                _, child = stack.pop()
                acc[label] += dt - child
                if stack:
                    stack[-1][1] += dt

        timed.__wrapped__ = fn  # type: ignore[attr-defined]
        return timed

    def patch(self, owner: Any, name: str, label: str) -> bool:
        fn = vars(owner).get(name) if isinstance(owner, type) else getattr(owner, name, None)
        if fn is None:
            return False
        setattr(owner, name, self.wrap(fn, label))
        return True

    def block_done(self) -> None:
        """Called at the end of each published block: its parts are what was summed."""
        if self.keep:
            self.blocks.append((time.monotonic_ns(), dict(self.acc), dict(self.made)))
        self.acc.clear()
        self.made.clear()


def calibrate(tr: Tracer) -> float:
    """ns a wrapped call costs beyond the call itself."""
    def f() -> None:
        return None

    w = Tracer().wrap(f, "x")
    best = []
    for _ in range(5):
        t0 = time.perf_counter_ns()
        for _ in range(20000):
            w()
        t1 = time.perf_counter_ns()
        for _ in range(20000):
            f()
        t2 = time.perf_counter_ns()
        best.append(((t1 - t0) - (t2 - t1)) / 20000)
    return float(min(best))


class _Sock:
    """A socket whose ``recv_into`` / ``send`` are timed (``socket.socket`` takes no
    attributes)."""

    def __init__(self, sock: socket.socket, tr: Tracer) -> None:
        self._sock = sock
        self.recv_into = tr.wrap(sock.recv_into, "recv: syscall")
        self.send = tr.wrap(sock.send, "send: syscall")

    def __getattr__(self, name: str) -> Any:
        return getattr(self._sock, name)


class _Epoll:
    """The pipeline's epoll with ``poll`` timed (a ``select.epoll`` takes no attributes)."""

    def __init__(self, ep: Any, tr: Tracer) -> None:
        self._ep = ep
        self.poll = tr.wrap(ep.poll, "wait: select")

    def __getattr__(self, name: str) -> Any:
        return getattr(self._ep, name)


def instrument(tr: Tracer) -> None:
    """Wrap every part of the path that exists in this checkout (before or after the
    compiled path: what is absent is skipped)."""
    from quatd.rotation import compiled
    from quatd.stream import pipeline as pl
    from quatd.stream import pool as pool_mod
    from quatd.stream.corrector import Corrector
    from quatd.stream.joins import seq_join
    from quatd.stream.rigid import RigidBodyStage
    from quatd.wire import mmsg

    labels = {"decode": "decode: compiled", "decode_sample": "decode: compiled",
              "copy_rows": "join: compiled", "correct_block": "corrector: compiled",
              "rigid_block_packed": "rigid: compiled",
              "stage_and_encode": "encode: compiled", "gather": "encode: compiled",
              "write_block": "encode: compiled", "read_body_block": "decode: compiled",
              "take_batch": "recv→rows: compiled", "take_one": "recv→rows: compiled",
              "read_block_into": "recv→rows: compiled"}
    real_bind = compiled.bind

    def bind(fn: Any, *args: Any) -> Any:
        entry = real_bind(fn, *args)
        name = getattr(fn, "__name__", "")
        label = labels.get(name, getattr(fn, "trace_label", None) or f"compiled: {name}")
        return tr.wrap(entry, label)

    compiled.bind = bind
    if getattr(mmsg, "_RECVMMSG", None) is not None:
        mmsg._RECVMMSG = tr.wrap(mmsg._RECVMMSG, "wait+recv: recvmmsg")
    for name, label in (("_SENDMMSG", "send: sendmmsg"),):
        if getattr(mmsg, name, None) is not None:
            setattr(mmsg, name, tr.wrap(getattr(mmsg, name), label))
    if hasattr(seq_join, "copy_rows"):
        seq_join.copy_rows = tr.wrap(seq_join.copy_rows, "join: compiled")
    for name in ("step", "_batch_read", "_sync_sources"):
        tr.patch(pl.Pipeline, name, "loop: python")
    for name in ("publish", "_publish_fast", "_publish_general"):
        tr.patch(pl.Pipeline, name, "publish: python")
    for name in ("drain", "_release", "full"):
        tr.patch(pool_mod.BlockPool, name, "publish: python")
    from quatd.stream import wakeup

    for name in ("batch_frames", "sleep_s", "sleeping", "published"):
        tr.patch(wakeup.WakeUps, name, "loop: python")
    for name in ("samples", "sample", "commit_in_order", "in_order", "_record_in_order",
                 "wanted", "ready", "accel_all", "attitude", "accel", "_drain", "_emit",
                 "commit_rows_in_order"):
        tr.patch(seq_join.SeqAssembler, name, "join: python")
    for name in ("process", "__call__"):
        tr.patch(Corrector, name, "corrector: python")
    tr.patch(RigidBodyStage, "process", "rigid: python")
    try:
        from quatd.stream import fastpath
    except ImportError:
        fastpath = None
    if fastpath is not None:
        for cls in [getattr(fastpath, n) for n in dir(fastpath)
                    if isinstance(getattr(fastpath, n), type)]:
            if cls.__module__ != fastpath.__name__:
                continue
            for name, fn in list(vars(cls).items()):
                if callable(fn) and not name.startswith("__"):
                    tr.patch(cls, name, "fast path: python")
    _instrument_can(tr)
    _instrument_udp(tr)


def _instrument_can(tr: Tracer) -> None:
    from quatd.drivers.can import layout, mcast
    from quatd.drivers.can import sink as can_sink
    from quatd.drivers.can import source as can_source

    tr.patch(mcast.FastReader, "recv", "recv: python+syscall")
    tr.patch(mcast.FastReader, "recv_many", "recv: python")
    tr.patch(mcast.FastReader, "_parse", "recv: parse (python)")
    tr.patch(mcast.FastWriter, "send_datagram", "send: python+sendto")
    tr.patch(mcast.FastWriter, "send", "send: python+sendto")
    for name in ("send_block", "send_many"):
        tr.patch(mcast.FastWriter, name, "send: python")
    for name in ("read", "read_batch", "_read_one", "_take", "_classify", "_store", "_finish",
                 "_push_bulk", "_push", "_begin", "_receiver", "fileno", "read_fast",
                 "_read_batch_fast", "_read_one_fast", "_in_sequence"):
        tr.patch(can_source.CanSource, name, "source: python")
    from quatd.wire import mmsg

    for name in ("recv_raw", "datagram"):
        tr.patch(mmsg.BatchReceiver, name, "recv: python")
    if hasattr(mmsg, "BatchSender"):  # absent before the batched sends
        tr.patch(mmsg.BatchSender, "send", "send: python")
    for name in ("send", "_writers", "_bind", "_flag", "send_fast", "_send_batch"):
        tr.patch(can_sink.CanSink, name, "sink: python")
    tr.patch(layout.FrameEncoder, "encode_block", "encode: python")


def _instrument_udp(tr: Tracer) -> None:
    from quatd.drivers.udp import sink as udp_sink
    from quatd.drivers.udp import source as udp_source

    from quatd.wire import reader, schema

    for name in ("read", "fileno", "_decode", "read_fast"):
        tr.patch(udp_source.UdpSource, name, "source: python")
    tr.patch(udp_sink.UdpSink, "send", "sink: python")
    tr.patch(udp_sink.UdpSink, "send_fast", "sink: python")
    for name in ("read", "read_into", "staged"):
        tr.patch(reader.BodyBlockReader, name, "decode: python")
    tr.patch(schema.Encoder, "encode_into", "encode: python")

    real_open_src = udp_source.UdpSource.open
    real_open_sink = udp_sink.UdpSink.open

    def open_src(self: Any) -> None:
        real_open_src(self)
        self.sock = _Sock(self.sock, tr)

    def open_sink(self: Any) -> None:
        real_open_sink(self)
        self.sock = _Sock(self.sock, tr)

    udp_source.UdpSource.open = open_src
    udp_sink.UdpSink.open = open_sink


# -- the child: a traced pipeline run as the daemon runs it --------------------------------


def child(config: Path, out: Path) -> int:
    from quatd.stream.config import validate

    data = tomllib.loads(config.read_text())
    tr = Tracer()
    overhead = calibrate(tr)
    instrument(tr)
    from quatd.stream import pipeline as pl

    real_publish = pl.Pipeline.publish

    def publish(self: Any, b: Any) -> None:
        real_publish(self, b)
        tr.block_done()

    pl.Pipeline.publish = publish
    cfg, opts = validate(data, base_dir=config.parent)
    p = pl.Pipeline.from_config(cfg, opts)
    p._epoll = _Epoll(p._epoll, tr)
    p.open()
    stop = []
    r, w = socket.socketpair()
    r.setblocking(False)
    w.setblocking(False)
    signal.set_wakeup_fd(w.fileno(), warn_on_full_buffer=False)
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))

    def drain() -> None:
        try:
            while r.recv(512):
                pass
        except BlockingIOError:
            pass

    p.add_reader(r.fileno(), drain)
    gc.collect()
    gc.freeze()
    notify = os.environ.get("NOTIFY_SOCKET")
    if notify:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        s.sendto(b"READY=1", notify)
        s.close()
    start = time.monotonic_ns()
    while not stop:
        tr.keep = time.monotonic_ns() - start > 1.5e9
        p.step(0.05)
    snap = p.snapshot()
    p.close()
    fast = snap["counters"].get("fast_blocks")
    out.write_text(json.dumps({"overhead_ns": overhead, "blocks": tr.blocks,
                               "counters": snap["counters"], "fast_blocks": fast,
                               "sources": snap["sources"], "sinks": snap["sinks"]}))
    return 0


# -- the parent: the bench's controller ------------------------------------------------


def summarise(raw: dict) -> dict:
    blocks = raw["blocks"]
    over = raw["overhead_ns"]
    labels = sorted({k for _, parts, _ in blocks for k in parts})
    per: dict[str, list[float]] = {k: [] for k in labels}
    totals, tracer = [], []
    for _, parts, made in blocks:
        tracer.append(sum(made.values()) * over / 1e3)
        work = 0.0
        for k in labels:
            v = max(0.0, (parts.get(k, 0) - made.get(k, 0) * over) / 1e3)
            per[k].append(v)
            if k not in WAITS:
                work += v
        totals.append(work)
    med = {k: float(np.median(v)) for k, v in per.items()}
    mean = {k: float(np.mean(v)) for k, v in per.items()}
    return {"blocks": len(blocks), "median_us": med, "mean_us": mean,
            "work_median_us": float(np.median(totals)) if totals else float("nan"),
            "work_mean_us": float(np.mean(totals)) if totals else float("nan"),
            "tracer_us": float(np.median(tracer)) if tracer else float("nan"),
            "counters": raw.get("counters", {}), "sources": raw.get("sources", []),
            "sinks": raw.get("sinks", [])}


def main(argv: list[str] | None = None) -> dict | int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--transport", choices=["can", "udp"], default="can")
    ap.add_argument("--block", type=int, default=8)
    ap.add_argument("--rate", type=float, default=4096.0)
    ap.add_argument("--sensors", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rigid-body", action="store_true")
    ap.add_argument("--wake-per-frame", action="store_true")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if args.child:
        return child(args.child, args.out)
    import shutil
    import tempfile

    from quatd.bench import hil

    st = hil.Settings(transport=args.transport, rate=args.rate, sensors=args.sensors,
                      block=args.block, seconds=args.seconds, rounds=1, with_relay=False,
                      rigid=args.rigid_body, wake_per_frame=args.wake_per_frame)
    tmp = Path(tempfile.mkdtemp(prefix="quatd-trace-"))
    out = tmp / "trace.json"
    try:
        peer, config = hil.open_peer(st, tmp)
        hil.daemon_cmd = lambda c: [sys.executable, str(Path(__file__).resolve()),
                                    "--child", str(c), "--out", str(out)]
        try:
            n = int(st.seconds * st.rate)
            from quatd.drivers.sim.source import SimSource

            from quatd.stream.config import validate

            cfg, opts = validate({"table": {"sensors": st.sensors, "sample_rate_hz": st.rate,
                                            **({"position": hil.positions(st.sensors)}
                                               if st.rigid else {})},
                                  "source": [{"driver": "sim", "profile": "seismic",
                                              "rotation_deg": 12.0,
                                              "period_s": max(st.seconds, 4.0),
                                              **({"rigid": True, "rotation_f_high_hz": 2.0}
                                                 if st.rigid else {})}],
                                  "sink": [{"driver": "memory"}]})
            truth = SimSource(opts[("source", 0)], cfg.table).truth(np.arange(n))
            res = hil.run_round("quatd", st, peer, config, truth)
        finally:
            peer.close()
        raw = json.loads(out.read_text())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    summary = summarise(raw)
    summary.update({"transport": st.transport, "block": st.block, "rigid_body": st.rigid,
                    "latency_p50_us": float(np.percentile(res.latency_us, 50)),
                    "latency_p99_us": float(np.percentile(res.latency_us, 99)),
                    "cpu_percent": res.cpu_percent, "lost": res.sent - res.received,
                    "load": os.getloadavg()[0]})
    print(f"{st.transport} block {st.block}{' rigid' if st.rigid else ''}: "
          f"{summary['blocks']} blocks traced, lost {summary['lost']}, latency p50 "
          f"{summary['latency_p50_us']:.0f} µs, CPU {res.cpu_percent:.1f} %, load "
          f"{summary['load']:.2f}")
    print(f"{'part':28} {'median µs':>10} {'mean µs':>9}")
    for k in sorted(summary["median_us"], key=lambda k: -summary["mean_us"][k]):
        print(f"{k:28} {summary['median_us'][k]:10.2f} {summary['mean_us'][k]:9.2f}")
    print(f"{'work (all but waits)':28} {summary['work_median_us']:10.2f} "
          f"{summary['work_mean_us']:9.2f}")
    print(f"{'tracer (taken out)':28} {summary['tracer_us']:10.2f}")
    for s in summary["sources"]:
        print("source counters:", {k: v for k, v in s.items() if k != "driver"})
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    r = main()
    raise SystemExit(r if isinstance(r, int) else 0)
