"""Kernel benchmark: quatd.correct against scipy, plain NumPy and the memory-copy floor.

All peers run in the same process, on the same data, in the same run:

* ``quatd``: the public ``quatd.correct`` (Numba, Eq. 9 + 13);
* ``scipy``: ``Rotation.from_euler("XYZ", angles).apply(v)`` per sensor (the oracle);
* ``numpy``: Eq. 9 + 13 written as whole-array NumPy expressions;
* ``copy``: one ``np.copyto`` of a buffer as large as the inputs plus the output, filled with
  real values (the floor).

Then per-call latency for blocks of N = 1, 8, 64, 256, 1024 samples (K = 4, float64) through
the public API and through the block kernel as the pipeline calls it (bound to its block's
types, ``quatd.rotation.compiled``).

The process is pinned to one CPU (the second one, where the HIL bench pins the daemon, as a
real installation pins it with ``daemon.cpu_affinity``; ``--cpu -1``: not pinned).  Slow
calls (0.8 µs over the p50 at N = 64) come in bursts about once a millisecond on our test VM:
1.5–5.6 % of calls unpinned against 0.35–1.6 % pinned, in four runs each, and around 1 %
decides the p99.

    python benchmarks/kernel.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import _results
import numpy as np
from scipy.spatial.transform import Rotation

import quatd
from quatd.rotation import compiled, kernel


def numpy_correct(v: np.ndarray, ang: np.ndarray) -> np.ndarray:
    """Eq. 9 + Eq. 13 in plain NumPy (body order), v (N, K, 3)."""
    h = 0.5 * ang
    c, s = np.cos(h), np.sin(h)
    ca, cb, cg = c[:, 0], c[:, 1], c[:, 2]
    sa, sb, sg = s[:, 0], s[:, 1], s[:, 2]
    q1 = ca * cb * cg - sa * sb * sg
    q2 = ca * sb * sg + sa * cb * cg
    q3 = ca * sb * cg - sa * cb * sg
    q4 = ca * cb * sg + sa * sb * cg
    m = np.empty((ang.shape[0], 3, 3))
    m[:, 0, 0] = 2 * (q1 * q1 + q2 * q2) - 1
    m[:, 0, 1] = 2 * (q2 * q3 - q1 * q4)
    m[:, 0, 2] = 2 * (q2 * q4 + q1 * q3)
    m[:, 1, 0] = 2 * (q2 * q3 + q1 * q4)
    m[:, 1, 1] = 2 * (q1 * q1 + q3 * q3) - 1
    m[:, 1, 2] = 2 * (q3 * q4 - q1 * q2)
    m[:, 2, 0] = 2 * (q2 * q4 - q1 * q3)
    m[:, 2, 1] = 2 * (q3 * q4 + q1 * q2)
    m[:, 2, 2] = 2 * (q1 * q1 + q4 * q4) - 1
    return np.einsum("nij,nkj->nki", m, v)


def scipy_correct(v: np.ndarray, ang: np.ndarray) -> np.ndarray:
    r = Rotation.from_euler("XYZ", ang)
    return np.stack([r.apply(v[:, m]) for m in range(v.shape[1])], axis=1)


def best_of(fn, repeats: int) -> float:
    """Best wall time of ``repeats`` calls, seconds (the least-disturbed run)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def throughput(n: int, k: int, dtype: type, repeats: int) -> dict:
    rng = np.random.default_rng(0)
    ang = rng.uniform(-0.35, 0.35, size=(n, 3)).astype(dtype)
    v = rng.normal(size=(n, k, 3)).astype(dtype)
    out = np.empty_like(v)
    # The floor's source holds the inputs and an output's worth of real values: an
    # untouched np.empty buffer is mapped to the kernel's zero page, so copying it reads one
    # cached page and measured 7.3 instead of 18.4 ns per sample here (N = 1e6, K = 4, f64).
    src = np.concatenate([ang.ravel(), v.ravel(), v.ravel()])
    dst = np.empty_like(src)
    quatd.correct(v, ang, out=out)
    t_quatd = best_of(lambda: quatd.correct(v, ang, out=out), repeats)
    t_copy = best_of(lambda: np.copyto(dst, src), repeats)
    t_numpy = best_of(lambda: numpy_correct(v, ang), max(1, repeats // 2))
    t_scipy = best_of(lambda: scipy_correct(v, ang), max(1, repeats // 3))
    err = float(np.max(np.abs(out.astype(np.float64) - scipy_correct(v, ang))))
    ns = {name: t / n * 1e9 for name, t in
          [("quatd", t_quatd), ("scipy", t_scipy), ("numpy", t_numpy), ("copy", t_copy)]}
    return {
        "n": n, "k": k, "dtype": np.dtype(dtype).name, "ns_per_sample": ns,
        "scipy_over_quatd": t_scipy / t_quatd, "numpy_over_quatd": t_numpy / t_quatd,
        "quatd_over_copy": t_quatd / t_copy, "max_abs_error_vs_scipy": err,
    }


def latency(n: int, k: int, calls: int) -> dict:
    rng = np.random.default_rng(1)
    ang = rng.uniform(-0.35, 0.35, size=(n, 3))
    v = rng.normal(size=(n, k, 3))
    out = np.empty_like(v)
    status = np.zeros(n, dtype=np.uint16)
    scratch = np.empty(kernel.SCRATCH_PER_SAMPLE * min(n, kernel.CHUNK))
    plan = kernel.make_plan(quatd.ORDERS["body"], k)

    correct = quatd.correct
    # what the pipeline's corrector calls: the kernel bound to its block's types
    bound = compiled.bind(kernel.correct_block, ang, v, out, status, n, plan, scratch)
    clock = time.perf_counter_ns
    ts = {name: np.empty(calls) for name in ("api", "block_kernel")}
    correct(v, ang, out=out)
    bound(ang, v, out, status, n, plan, scratch)
    # each call timed on its own line (no wrapper function between the clock and the call:
    # one Python call frame is ~0.05 µs, 2 % of a 64-sample block)
    api, blk = ts["api"], ts["block_kernel"]
    for c in range(calls):
        t0 = clock()
        correct(v, ang, out=out)
        api[c] = clock() - t0
    for c in range(calls):
        t0 = clock()
        bound(ang, v, out, status, n, plan, scratch)
        blk[c] = clock() - t0
    res = {}
    for name, t in ts.items():
        p50, p99, p999 = np.percentile(t, [50, 99, 99.9]) / 1e3
        res[name] = {"p50_us": p50, "p99_us": p99, "p999_us": p999}
    return {"n": n, "k": k, **res}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, for a CI smoke run")
    ap.add_argument("--json", type=Path, default=Path("benchmarks/results/kernel.json"))
    ap.add_argument("--cpu", type=int, default=None,
                    help="CPU to pin to (default: the second allowed one; -1: do not pin)")
    args = ap.parse_args(argv)
    allowed = sorted(os.sched_getaffinity(0))
    cpu = args.cpu if args.cpu is not None else allowed[min(1, len(allowed) - 1)]
    if cpu >= 0:
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError as exc:  # a sandbox that refuses it: measure unpinned, and say so
            print(f"cannot pin to CPU {cpu} ({exc}): not pinned")
            cpu = -1
    n = 20_000 if args.quick else 1_000_000
    repeats = 3 if args.quick else 7
    calls = 2_000 if args.quick else 50_000
    quatd.warmup()

    rows = [throughput(n, k, dt, repeats) for dt in (np.float64, np.float32) for k in (1, 4)]
    lat = [latency(b, 4, calls) for b in (1, 8, 64, 256, 1024)]

    print(f"pinned to CPU {cpu}" if cpu >= 0 else "not pinned")
    print(f"throughput, N = {n}: ns per sample (best of {repeats})")
    print(f"{'dtype':8} {'K':>2} {'quatd':>8} {'scipy':>9} {'numpy':>8} {'copy':>7}"
          f" {'scipy/q':>8} {'numpy/q':>8} {'q/copy':>7} {'max err':>9}")
    for r in rows:
        ns = r["ns_per_sample"]
        print(f"{r['dtype']:8} {r['k']:>2} {ns['quatd']:8.1f} {ns['scipy']:9.1f} "
              f"{ns['numpy']:8.1f} {ns['copy']:7.1f} {r['scipy_over_quatd']:8.1f} "
              f"{r['numpy_over_quatd']:8.1f} {r['quatd_over_copy']:7.2f} "
              f"{r['max_abs_error_vs_scipy']:9.1e}")
    print(f"\nper-call latency, K = 4, float64, {calls} calls (µs)")
    print(f"{'N':>5} {'api p50':>8} {'p99':>7} {'p99.9':>7} {'kernel p50':>11} {'p99':>7}"
          f" {'p99.9':>7}")
    for r in lat:
        a, b = r["api"], r["block_kernel"]
        print(f"{r['n']:>5} {a['p50_us']:8.2f} {a['p99_us']:7.2f} {a['p999_us']:7.2f} "
              f"{b['p50_us']:11.2f} {b['p99_us']:7.2f} {b['p999_us']:7.2f}")
    result = {
        "benchmark": "kernel", "quick": args.quick,
        "machine": {"cpu": platform.processor() or platform.machine(),
                    "python": platform.python_version(), "numpy": np.__version__},
        "pinned_cpu": cpu if cpu >= 0 else None,
        "throughput": rows, "latency": lat,
    }
    return _results.write(args.json, result)


if __name__ == "__main__":
    main()
