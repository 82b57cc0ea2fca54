"""What a bench run reports: pooled percentiles, the summary lines, the PNG report."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from quatd.bench.hil import RoundResult, Settings


def pooled(arrays: list[np.ndarray]) -> dict:
    """p50 / p99 / p99.9 / max of ``arrays`` concatenated (NaN for none)."""
    v = np.concatenate(arrays) if arrays else np.zeros(0)
    if not len(v):
        return {"p50": math.nan, "p99": math.nan, "p999": math.nan, "max": math.nan}
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "p999": float(np.percentile(v, 99.9)), "max": float(v.max())}


def received(got: list) -> int:
    """Distinct samples among ``(seq, time, world)`` receipts."""
    return len({g[0] for g in got})


def printer(st: Settings, truth: dict):
    """A progress line for the rounds, ``show(i, elapsed, got)``."""
    def show(i: int, elapsed: float, got: list) -> None:
        err = 0.0
        for seq, _, w, _ in got[-256:]:
            if w is not None and seq < len(truth["world"]):
                err = max(err, float(np.max(np.abs(w - truth["world"][seq]))))
        print(f"\r  {elapsed:5.1f} s  {i:7d} samples sent  {received(got):7d} corrected  "
              f"{i / max(elapsed, 1e-9):6.0f} /s  max error {err:.1e}", end="", flush=True)

    return show


def write_report(path: Path, st: Settings, rounds: list[RoundResult], truth: dict) -> str:
    """PNG: truth vs distorted vs corrected on world x of sensor 0; latency histograms."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return "matplotlib not installed (pip install 'quatd[report]'): no report"
    q = next((r for r in rounds if r.kind == "quatd" and r.world), None)
    rigid = "dof" in truth
    fig, axes = plt.subplots(3 if rigid else 2, 1, figsize=(10, 10 if rigid else 7))
    ax1, ax2 = axes[0], axes[-1]
    n = len(truth["world"])
    t = np.arange(n) / st.rate
    ax1.plot(t, truth["body"][:, 0, 0], color="tab:red", lw=0.8, label="uncorrected (body x)")
    ax1.plot(t, truth["world"][:, 0, 0], color="black", lw=1.6, label="truth (world x)")
    if q is not None:
        seqs = np.array(sorted(q.world))
        ax1.plot(seqs / st.rate, [q.world[s][0, 0] for s in seqs], color="tab:green",
                 lw=0.8, ls="--", label="quatd (world x)")
    ax1.set_xlabel("time (s)")
    ax1.set_ylabel(f"acceleration ({'g'})")
    ax1.set_title(f"sensor 0, world x: {st.transport}, {st.rate:g} Hz, block {st.block}")
    ax1.legend(loc="upper right", fontsize=8)
    if rigid:  # the reference point: its truth, the naive average of the sensors, dof
        ax = axes[1]
        ax.plot(t, truth["dof"][:, 0], color="black", lw=1.6, label="truth (reference x)")
        ax.plot(t, truth["world"][:, :, 0].mean(axis=1), color="tab:orange", lw=0.8,
                label="average of the sensors' world x")
        if q is not None and q.dof:
            seqs = np.array(sorted(q.dof))
            ax.plot(seqs / st.rate, [q.dof[s][0] for s in seqs], color="tab:green", lw=0.8,
                    ls="--", label="quatd dof x")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("acceleration (g)")
        ax.set_title("the reference point: a rigid table's translation, lever arms removed")
        ax.legend(loc="upper right", fontsize=8)
    bins = np.geomspace(10, 1e5, 80)
    for kind, color in (("quatd", "tab:blue"), ("relay", "tab:gray")):
        lat = [r.latency_us for r in rounds if r.kind == kind]
        if lat:
            ax2.hist(np.concatenate(lat), bins=bins, alpha=0.6, color=color, label=kind)
    ax2.set_xscale("log")
    ax2.set_xlabel("block latency, last sample sent → last corrected frame received (µs)")
    ax2.set_ylabel("blocks")
    ax2.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def print_summary(res: dict) -> None:
    lat, rl = res["latency_us"], res["relay_latency_us"]
    print(f"transport {res['transport']}: {res['sample_rate_hz']:g} Hz, K = {res['sensors']}, "
          f"block {res['block_size']}, {res['rounds']} round(s) of {res['seconds']:g} s")
    print(f"  samples  sent {res['samples_sent']}  received {res['samples_received']}  "
          f"lost {res['samples_lost']}")
    print(f"  accuracy max error {res['max_error']:.2e}  (uncorrected distortion "
          f"{res['max_distortion']:.3f})")
    if res.get("rigid_body"):
        d = res.get("dof_max_error", math.nan)
        a, peak = res.get("dof_angular_max_error", math.nan), res["peak_angular_acceleration"]
        print(f"  dof      max error {d:.2e} (x, y, z), {a:.2e} rad/s² ({a / peak:.1e} of the "
              f"peak {peak:.0f} rad/s²)" if np.isfinite(d) else
              "  dof      computed by the rigid-body stage, not carried by this transport")
    print(f"  latency  quatd p50 {lat['p50']:.0f} µs  p99 {lat['p99']:.0f} µs   "
          f"relay p50 {rl['p50']:.0f} µs  p99 {rl['p99']:.0f} µs   ratio p50 "
          f"{res['latency_ratio_p50']:.2f}  p99 {res['latency_ratio_p99']:.2f}")
    print(f"  cpu      quatd {res['cpu_percent']:.1f} %  relay {res['relay_cpu_percent']:.1f} %")
    late = res.get("controller_late_us", {})
    if late.get("p99", 0.0) > 1000.0:  # it sent in bursts: what queued is the bench's
        print(f"  note     the controller sent up to {late['max'] / 1e3:.1f} ms late (p99 "
              f"{late['p99'] / 1e3:.1f} ms): latency then includes its catching up")
