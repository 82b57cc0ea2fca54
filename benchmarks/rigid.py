"""The rigid-body stage's cost per sample (K = 4, blocks of N), beside the correction alone
and a NumPy implementation of the same math, same run, same data.

* ``correct``: the pipeline's corrector on a block (the bound block kernel);
* ``correct + rigid``: the corrector, then the rigid-body stage (``dof``, ``omega``,
  ``lever``, ``residual``, ``inconsistent``) on the same block;
* ``numpy rigid``: the same rigid-body math (quaternions, ω from consecutive quaternions,
  the fit through the pseudo-inverse, residuals, world-frame outputs) vectorised in NumPy
  over the block.

Each is timed over the same blocks, the paths alternating round by round (best round).

    python benchmarks/rigid.py [--quick] [--blocks 8,64,512] [--json PATH]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import _results
import numpy as np

from quatd.rotation.rigid import G0, make_geometry
from quatd.stream.config import validate
from quatd.stream.pipeline import Pipeline

SQUARE = [[0.75, 0.75, 0.0], [-0.75, 0.75, 0.0], [-0.75, -0.75, 0.0], [0.75, -0.75, 0.0]]


def numpy_rigid(angles: np.ndarray, accel: np.ndarray, pinv: np.ndarray, pos: np.ndarray,
                dt: float, prev: np.ndarray) -> tuple[np.ndarray, ...]:
    """The same math in NumPy, order "body" (R = Rx Ry Rz), units g, no mounts."""
    h = 0.5 * angles
    s, c = np.sin(h), np.cos(h)
    sx, sy, sz, cx, cy, cz = s[:, 0], s[:, 1], s[:, 2], c[:, 0], c[:, 1], c[:, 2]
    q = np.stack([cx * cy * cz - sx * sy * sz, sx * cy * cz + cx * sy * sz,
                  cx * sy * cz - sx * cy * sz, cx * cy * sz + sx * sy * cz], axis=1)
    qq = np.concatenate([prev, q])  # the two samples before the block, then the block
    a, b = qq[:-1], qq[1:]
    d = np.stack([(a * b).sum(axis=1),
                  a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0] - a[:, 2] * b[:, 3] + a[:, 3] * b[:, 2],
                  a[:, 0] * b[:, 2] + a[:, 1] * b[:, 3] - a[:, 2] * b[:, 0] - a[:, 3] * b[:, 1],
                  a[:, 0] * b[:, 3] - a[:, 1] * b[:, 2] + a[:, 2] * b[:, 1] - a[:, 3] * b[:, 0]],
                 axis=1)
    v = np.linalg.norm(d[:, 1:], axis=1)
    w = d[:, 1:] * (2 * np.arctan2(v, d[:, 0]) / np.maximum(v, 1e-300) / dt)[:, None]
    om = 1.5 * w[1:] - 0.5 * w[:-1]
    cen = np.cross(om[:, None, :], np.cross(om[:, None, :], pos[None])) / G0
    y = (accel - cen).reshape(len(q), -1)
    x = y @ pinv.T
    fitted = x[:, None, :3] + np.cross(x[:, None, 3:], pos[None]) / G0
    res = np.linalg.norm(accel - cen - fitted, axis=2)
    w0, w1, w2, w3 = q.T
    r = np.stack([1 - 2 * (w2 * w2 + w3 * w3), 2 * (w1 * w2 - w0 * w3), 2 * (w1 * w3 + w0 * w2),
                  2 * (w1 * w2 + w0 * w3), 1 - 2 * (w1 * w1 + w3 * w3), 2 * (w2 * w3 - w0 * w1),
                  2 * (w1 * w3 - w0 * w2), 2 * (w2 * w3 + w0 * w1), 1 - 2 * (w1 * w1 + w2 * w2)],
                 axis=1).reshape(-1, 3, 3)
    dof = np.concatenate([np.einsum("nij,nj->ni", r, x[:, :3]),
                          np.einsum("nij,nj->ni", r, x[:, 3:])], axis=1)
    omega = np.einsum("nij,nj->ni", r, om)
    lever = np.einsum("nij,nkj->nki", r, accel - cen - np.cross(x[:, None, 3:], pos[None]) / G0)
    return dof, omega, lever, res


def measure(n: int, quick: bool) -> dict:
    """One block size: the paths' best ns/sample, each over the same blocks."""
    k = 4
    blocks = max(8, (4096 if quick else 32768) // n)
    rounds = 3 if quick else 7
    cfg, opts = validate({
        "table": {"sensors": k, "block_size": n, "sample_rate_hz": 4096.0, "position": SQUARE},
        "rigid_body": {"enabled": True},
        "source": [{"driver": "sim", "realtime": False, "rigid": True,
                    "rotation_f_high_hz": 2.0, "rotation_deg": 12.0, "gravity": 1.0}],
        "sink": [{"driver": "memory"}]})
    p = Pipeline.from_config(cfg, opts)
    p.open()  # every kernel loaded for the pool's blocks
    corrector, rigid = p.stages[0], p.stages[1]
    tr = p.sources[0].truth(np.arange(n * blocks))
    b = p.blocks[0]
    b.n = n
    geo = make_geometry(np.asarray(SQUARE), "g")
    dt = 1.0 / 4096.0

    def run(fn) -> float:
        t0 = time.perf_counter_ns()
        for i in range(blocks):
            b.accel[:] = tr["body"][i * n:(i + 1) * n]
            b.angles[:] = tr["angles"][i * n:(i + 1) * n]
            b.status[:] = 0
            fn(i)
        return (time.perf_counter_ns() - t0) / (blocks * n)

    def fill(_i: int) -> None:
        pass

    def correct(_i: int) -> None:
        corrector.process(b)

    def both(_i: int) -> None:
        corrector.process(b)
        rigid.process(b)

    prev = np.tile([1.0, 0, 0, 0], (2, 1))

    def numpy_path(i: int) -> None:
        corrector.process(b)
        numpy_rigid(b.angles, b.accel, geo.pinv, geo.positions, dt, prev)

    paths = {"fill": fill, "correct": correct, "correct + rigid": both,
             "correct + numpy rigid": numpy_path}
    best = {name: float("inf") for name in paths}
    for _ in range(rounds):
        for name, fn in paths.items():
            best[name] = min(best[name], run(fn))
    floor = best["fill"]  # copying the data in: not either path's cost
    cost = {name: v - floor for name, v in best.items() if name != "fill"}
    rigid_ns = cost["correct + rigid"] - cost["correct"]
    numpy_ns = cost["correct + numpy rigid"] - cost["correct"]
    whole, finished = rigid.scalar_blocks
    return {"block_size": n, "sensors": k, "blocks": blocks, "rounds": rounds,
            "ns_per_sample": cost, "rigid_ns_per_sample": rigid_ns,
            "numpy_rigid_ns_per_sample": numpy_ns,
            "with_rigid_over_correct": cost["correct + rigid"] / cost["correct"],
            "numpy_over_quatd_rigid": numpy_ns / rigid_ns,
            # each round starts over at block 0, so one block per round has no ω history
            "rigid_blocks": rounds * blocks, "scalar_blocks_whole": whole,
            "scalar_blocks_finished": finished}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--blocks", default=None,
                    help="block sizes, comma-separated (default 8,64,512; quick 64)")
    ap.add_argument("--json", type=Path, default=Path("benchmarks/results/rigid.json"))
    args = ap.parse_args(argv)
    sizes = [int(v) for v in (args.blocks or ("64" if args.quick else "8,64,512")).split(",")]
    runs = [measure(n, args.quick) for n in sizes]
    for r in runs:
        print(f"rigid-body stage, K = {r['sensors']}, N = {r['block_size']}, {r['blocks']} "
              f"blocks, best of {r['rounds']} (ns/sample)")
        for name, v in r["ns_per_sample"].items():
            print(f"  {name:24} {v:8.1f}")
        print(f"  the rigid stage alone {r['rigid_ns_per_sample']:.1f} ns/sample; NumPy's "
              f"{r['numpy_rigid_ns_per_sample']:.1f}")
        print(f"  correct + rigid ÷ correct: {r['with_rigid_over_correct']:.2f}; "
              f"NumPy ÷ quatd rigid: {r['numpy_over_quatd_rigid']:.1f}; blocks the scalar "
              f"rows took: {r['scalar_blocks_whole']} of {r['rigid_blocks']}")
    return _results.write(args.json, {"benchmark": "rigid", "quick": args.quick,
                                      "runs": runs})


if __name__ == "__main__":
    main()
