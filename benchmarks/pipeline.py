"""In-process pipeline throughput (K = 4, N = 64) against the kernel alone, same run.

Readings are generated once by the simulator (its cost is not measured), then pushed into
the pipeline's assembler the way a source would, through:

* ``bulk``: whole runs of complete in-order samples (``Readings.samples``), the path of a
  source that decodes several samples per frame;
* ``frame``: one complete sample per frame (``Readings.sample``), the path of a CAN FD
  source with one frame per sample;
* ``split``: one accelerometer reading (all K sensors) and one attitude reading per sample
  (``accel_all`` + ``attitude``), joined through the reorder ring.

The pipeline corrects every block and hands it to a sink that does nothing, so the figure
is quatd's own work.  The kernel alone runs ``correct_block`` over the same samples in blocks
of N.  Overhead ratio = pipeline time ÷ kernel time.

    python benchmarks/pipeline.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import _results
import numpy as np

from quatd.rotation import kernel
from quatd.rotation.conventions import ORDERS
from quatd.stream.config import validate
from quatd.stream.pipeline import Pipeline
from quatd.stream.plugins import Sink


class NullSink(Sink):
    def send(self, block) -> None:
        pass


def make(n_block: int, k: int) -> Pipeline:
    cfg, _opts = validate({
        "table": {"sensors": k, "block_size": n_block},
        "source": [{"driver": "sim", "realtime": False, "profile": "random"}],
        "sink": [{"driver": "memory"}],
    })
    p = Pipeline(cfg, [], [NullSink(None, cfg.table)])
    p.open()
    return p


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", type=Path, default=Path("benchmarks/results/pipeline.json"))
    args = ap.parse_args(argv)
    n_block, k = 64, 4
    total = 16_384 if args.quick else 262_144
    rounds = 2 if args.quick else 5

    cfg, opts = validate({"table": {"sensors": k}, "source": [{"driver": "sim"}],
                          "sink": [{"driver": "memory"}]})
    from quatd.drivers.sim.source import SimSource

    sim = SimSource(opts[("source", 0)], cfg.table)
    seq = np.arange(total)
    tr = sim.truth(seq)
    body, ang, t = tr["body"], tr["angles"], seq / cfg.table.sample_rate_hz

    def run_bulk() -> float:
        p = make(n_block, k)
        t0 = time.perf_counter()
        for s in range(0, total, 256):
            p.assembler.samples(seq[s:s + 256], t[s:s + 256], body[s:s + 256],
                                ang[s:s + 256])
        dt = time.perf_counter() - t0
        assert p.counters.samples_out == total
        return dt

    rows = [(s, float(t[s]), body[s], *map(float, ang[s])) for s in range(total)]

    def run_frame() -> float:
        p = make(n_block, k)
        sample = p.assembler.sample
        t0 = time.perf_counter()
        for s, ts, v, r, pi, y in rows:
            sample(s, ts, v, r, pi, y)
        dt = time.perf_counter() - t0
        assert p.counters.samples_out == total
        return dt

    def run_split() -> float:
        p = make(n_block, k)
        a = p.assembler
        t0 = time.perf_counter()
        for s, ts, v, r, pi, y in rows:
            a.accel_all(s, ts, v)
            a.attitude(s, ts, r, pi, y)
        dt = time.perf_counter() - t0
        assert p.counters.samples_out == total
        return dt

    def run_kernel() -> float:
        out = np.empty((n_block, k, 3))
        status = np.zeros(n_block, dtype=np.uint16)
        scratch = np.empty(kernel.SCRATCH_PER_SAMPLE * min(n_block, kernel.CHUNK))
        plan = kernel.make_plan(ORDERS["body"], k)
        blocks_a = [np.ascontiguousarray(ang[s:s + n_block]) for s in range(0, total, n_block)]
        blocks_v = [np.ascontiguousarray(body[s:s + n_block]) for s in range(0, total, n_block)]
        t0 = time.perf_counter()
        for a_, v_ in zip(blocks_a, blocks_v, strict=True):
            kernel.correct_block(a_, v_, out, status, n_block, plan, scratch)
        return time.perf_counter() - t0

    run_kernel()
    runs = {"kernel": run_kernel, "bulk": run_bulk, "frame": run_frame, "split": run_split}
    best: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(rounds):  # alternate the paths round by round
        for name, fn in runs.items():
            best[name].append(fn())
    res = {name: {"samples_per_s": total / min(v), "ns_per_sample": min(v) / total * 1e9}
           for name, v in best.items()}
    kern = min(best["kernel"])
    for name in ("bulk", "frame", "split"):
        res[name]["overhead_ratio"] = min(best[name]) / kern
    print(f"pipeline throughput, K = {k}, N = {n_block}, {total} samples, best of {rounds}")
    print(f"{'path':8} {'samples/s':>12} {'ns/sample':>10} {'÷ kernel':>9}")
    for name, r in res.items():
        print(f"{name:8} {r['samples_per_s']:12.0f} {r['ns_per_sample']:10.1f} "
              f"{r.get('overhead_ratio', 1.0):9.1f}")
    result = {"benchmark": "pipeline", "quick": args.quick, "block_size": n_block,
              "sensors": k, "samples": total, "results": res}
    return _results.write(args.json, result)


if __name__ == "__main__":
    main()
