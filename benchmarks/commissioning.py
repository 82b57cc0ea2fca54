"""The doctor's validation at the issue's size: every convention the simulator can send,
found or honestly ambiguous, and every axis-aligned mounting recovered.

* **Conventions**: 6 orders × 8 sign patterns × 2 units × 2 directions, seismic-like motion
  of ±8° on all axes, 4 sensors, 60 s at 4096 Hz, 0.5 mg of noise, 16-bit readings (±8 g)
  and angles (±180°), once with DC sensors (gravity, no positions) and once with AC sensors
  at known positions (no gravity).  A case is *first* (the true class ranked first, not
  ambiguous), *ambiguous* (the true class among those tied) or *wrong*.  The signs and
  units change only what the controller sends, so the 12 physical motions (order ×
  direction) are simulated once each and sent in the 16 ways (the sim's ``sent``).
* **Mountings**: sensor 2 bolted with each of the 24 axis-aligned rotations and 5° more,
  found to within what error (DC without positions, AC with them).
* **Cost**: ``identify_convention``'s time per record, beside the peer: the same two
  checks written out in NumPy (scipy's matrices, ω from Rᵀ Ṙ) for one candidate, times 576.

    python benchmarks/commissioning.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import itertools
import math
import time
from pathlib import Path

import _results
import numpy as np
from quatd.drivers.sim.source import SimSource
from scipy.spatial.transform import Rotation

from quatd.rotation import identify as ident
from quatd.rotation import mounting
from quatd.stream.config import TableConfig

POSITIONS = [[0.5, 0.5, 0.0], [-0.5, 0.5, 0.0], [-0.5, -0.5, 0.0], [0.5, -0.5, 0.3]]
ORDERS = ("xyz", "xzy", "yxz", "yzx", "zxy", "zyx")


def sim(order: str, inverse: bool, rigid: bool, seconds: float, rate: float, seed: int = 0,
        **extra: object) -> SimSource:
    table = TableConfig(sensors=4, sample_rate_hz=rate, position=POSITIONS)
    return SimSource(SimSource.Config(
        profile="seismic", duration_s=seconds, period_s=20.0, rotation_deg=8.0,
        rotation_f_high_hz=2.0, accel_amplitude=0.1, seed=seed, gravity=0.0 if rigid else 1.0,
        rigid=rigid, noise=0.0005, quantize_bits=16, quantize_range=8.0,
        controller_order=order, controller_inverse=inverse, **extra), table)


def numpy_checks(c: ident.Candidate, prep, checks: tuple[str, ...]) -> float:
    """The record's checks of one candidate, plainly: the peer's time per candidate."""
    t0 = time.perf_counter()
    inner = slice(prep.trim, -prep.trim)
    scale = math.pi / 180 if c.angle_units == "deg" else 1.0
    for name, raw in (("gravity", prep.raw[c.angle_units + "/gravity"]),
                      ("rigid", prep.raw[c.angle_units])):
        if name not in checks:
            continue
        rpy = np.stack([c.signs[i] * raw[:, c.permutation[i]] * scale for i in range(3)], 1)
        r = Rotation.from_euler(c.order.upper(),
                                rpy[:, ["xyz".index(a) for a in c.order]]).as_matrix()
        if name == "gravity":
            e = prep.slow - prep.gravity * r[inner, 2, None, :]
        else:
            w, al = ident.body_rates(c, raw, prep.rate)
            w, al = w[inner, None, :], al[inner, None, :]
            p = np.asarray(POSITIONS)[None]
            d = prep.vectors - (np.cross(al, p) + np.cross(w, np.cross(w, p))) * prep.lever_scale
            e = d - d.mean(axis=1, keepdims=True)
        np.bincount(prep.segment, np.mean(np.sum(e * e, axis=-1), axis=1))
    return time.perf_counter() - t0


def conventions(rigid: bool, seconds: float, rate: float, orders: tuple[str, ...]) -> dict:
    verdicts = {"first": 0, "ambiguous": 0, "wrong": 0}
    confidence, tied, times, wrong = [], [], [], []
    peer = None
    for order, inverse in itertools.product(orders, (False, True)):
        src = sim(order, inverse, rigid, seconds, rate)
        _, _, body, _ = src.readings(0, int(seconds * rate))
        rpy = src.truth(np.arange(body.shape[0]))["angles"]
        for signs, units in itertools.product(itertools.product((1, -1), repeat=3),
                                              ("rad", "deg")):
            case = SimSource(src.options.model_copy(update={
                "controller_signs": signs, "controller_angle_units": units}), src.table)
            angles = case.sent(rpy)
            t0 = time.perf_counter()
            res = ident.identify_convention(body, angles, rate, POSITIONS if rigid else None)
            times.append(time.perf_counter() - t0)
            truth = ident.spell(order, (0, 1, 2), signs, units, inverse)
            if res.ambiguous:
                v = "ambiguous" if any(truth in c.names for c in res.tied) else "wrong"
            else:
                v = "first" if truth in res.best.names else "wrong"
            verdicts[v] += 1
            if v == "wrong":
                wrong.append(truth)
            tied.append(len(res.tied))
            confidence.append(res.confidence)
            if peer is None:
                prep = ident.prepare(body, angles, rate, np.asarray(POSITIONS) if rigid else
                                     None, "g", None)
                peer = numpy_checks(res.best, prep, res.checks) * len(ident.candidates())
    return {"coupling": "AC, positions" if rigid else "DC, gravity", "cases": sum(
        verdicts.values()), **verdicts, "wrong_cases": wrong,
        "confidence_min_decided": min((c for c in confidence if c > 0), default=0.0),
        "confidence_median": float(np.median(confidence)),
        "tied_median": float(np.median(tied)), "tied_max": int(max(tied)),
        "identify_s_median": float(np.median(times)), "numpy_peer_s": peer,
        "ratio_peer_over_quatd": peer / float(np.median(times))}


def mountings(rigid: bool, seconds: float, rate: float) -> dict:
    extra = Rotation.from_rotvec(np.radians(5.0) * np.array([0.6, -0.48, 0.64])).as_matrix()
    errs, others = [], []
    for i, m in enumerate(mounting.axis_aligned()):
        true_m = m @ extra
        q = mounting.matrix_quaternion(true_m)
        mount = [{"quaternion": [1.0, 0.0, 0.0, 0.0]}] * 4
        mount[2] = {"quaternion": list(q)}
        src = sim("xyz", False, rigid, seconds, rate, seed=i, sensor_mount=mount,
                  sensitivity_spread=0.0)
        _, _, body, angles = src.readings(0, int(seconds * rate))
        found = mounting.find_mountings(body, angles, rate, POSITIONS if rigid else None)
        errs.append(mounting.angle_between(found[2].matrix, true_m))
        others += [mounting.angle_between(found[j].matrix, np.eye(3)) for j in (0, 1, 3)]
    return {"coupling": "AC, positions" if rigid else "DC, gravity", "rotations": 24,
            "error_deg_max": max(errs), "error_deg_median": float(np.median(errs)),
            "others_error_deg_max": max(others)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10 s at 256 Hz, one order (CI smoke)")
    ap.add_argument("--json", type=Path, default=_results.DIR / "commissioning.json")
    args = ap.parse_args()
    seconds, rate = (10.0, 256.0) if args.quick else (60.0, 4096.0)
    orders = ORDERS[:1] if args.quick else ORDERS
    conv = [conventions(rigid, seconds, rate, orders) for rigid in (False, True)]
    mounts = [mountings(rigid, min(seconds, 20.0), rate) for rigid in (False, True)]
    print(f"conventions, {seconds:g} s at {rate:g} Hz:")
    print("| sensors | cases | first | ambiguous (true among the tied) | wrong | tied, median "
          "/ max | confidence of decided, min | identify (median) | NumPy peer | peer / "
          "quatd |")
    for r in conv:
        print(f"| {r['coupling']} | {r['cases']} | {r['first']} | {r['ambiguous']} | "
              f"{r['wrong']} | {r['tied_median']:g} / {r['tied_max']} | "
              f"{r['confidence_min_decided']:.3f} | {r['identify_s_median']:.2f} s | "
              f"{r['numpy_peer_s']:.1f} s | {r['ratio_peer_over_quatd']:.0f}x |")
    print("mountings (sensor 2: each axis-aligned rotation and 5° more):")
    for r in mounts:
        print(f"| {r['coupling']} | {r['rotations']} | max error {r['error_deg_max']:.3f}° | "
              f"median {r['error_deg_median']:.3f}° | the other sensors at most "
              f"{r['others_error_deg_max']:.3f}° |")
    _results.write(args.json, {"benchmark": "commissioning", "quick": args.quick,
                               "seconds": seconds, "rate_hz": rate, "conventions": conv,
                               "mountings": mounts})


if __name__ == "__main__":
    main()
