"""``quatd doctor``: which angle convention and which mountings a recorded test shows, against
the configuration's (``quatd.rotation.identify``, ``quatd.rotation.mounting``).

A recording holds the accelerations as received (body frame, table units, before the
mounting) and the angles as (roll, pitch, yaw) radians after its own ``angle_permutation`` /
``angle_signs`` and unit conversion: both are undone here, so the doctor sees the columns the
controller sent, in its units.  Another file (``quatd correct``'s formats) holds its columns
as received.

The verdict compares the configuration with the data: ``consistent`` (its convention is the
one found, or among those the record cannot tell apart, and every mounting agrees),
``contradicted`` (the data tells it apart: the lines to use are printed), or
``undetermined`` (the record cannot be scored).  ``quatd doctor`` exits 0, 1, 2 for them.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from quatd.rotation import identify as ident
from quatd.rotation import mounting
from quatd.rotation.conventions import canonical_order
from quatd.rotation.rigid import mount_matrices
from quatd.stream.config import TableConfig

#: ranked candidates shown in the report and the PNG
SHOWN = 8
PLOTTED = 4


@dataclass
class Received:
    """A record as the controller sent it: ``vectors`` (N, K, 3) body frame in ``units``,
    ``angles`` (N, 3) the columns as received in ``angle_units``, ``t`` (N,) seconds."""

    vectors: np.ndarray
    angles: np.ndarray
    t: np.ndarray
    rate_hz: float
    units: str
    angle_units: str
    source: str
    note: str = ""


@dataclass
class Diagnosis:
    """What the doctor found (module doc); ``as_json()`` is the ``--json`` document."""

    identification: ident.Identification | None
    mountings: list[mounting.Mounting]
    configured: ident.Candidate
    configured_rank: int
    verdict: str
    lines: list[str] = field(default_factory=list)
    problem: str = ""

    def as_json(self) -> dict[str, Any]:
        res = self.identification

        def cand(c: ident.Candidate) -> dict[str, Any]:
            return {"order": c.order, "permutation": list(c.permutation),
                    "signs": list(c.signs), "angle_units": c.angle_units,
                    "inverse": c.inverse, "score": c.score, "separation": c.separation,
                    "names": list(c.names)}

        out: dict[str, Any] = {"verdict": self.verdict, "problem": self.problem,
                               "configured": cand(self.configured),
                               "configured_rank": self.configured_rank,
                               "report": self.lines}
        if res is not None:
            out |= {"ranking": [cand(c) for c in res.ranking[:SHOWN]],
                    "tied": [cand(c) for c in res.tied], "ambiguous": res.ambiguous,
                    "reason": res.reason, "confidence": res.confidence,
                    "checks": list(res.checks), "motion_deg": list(res.motion_deg)}
        out["mountings"] = [{"sensor": m.sensor, "quaternion": [float(x) for x in m.quaternion],
                             "words": m.words, "misfit": m.misfit, "span": m.span,
                             "refused": m.refused} for m in self.mountings]
        return out


def read_received(path: str | Path, table: TableConfig) -> Received:
    """The record at ``path`` as the controller sent it (module doc); ``InputError`` /
    ``DatasetError`` name what is wrong with the file."""
    from quatd.offline.correct import DatasetError
    from quatd.offline.formats import open_input

    ds = open_input(path, None, None, None, table.angle_units)
    if ds.attrs.get("attitude") == "quat":
        raise DatasetError(f"{path}: a time-join recording: its attitude is interpolated "
                           "quaternions, not the angles the controller sent; record the "
                           "doctor's test with join = \"seq\" or give the CAN log")
    if "angles" not in ds or "accel" not in ds:
        raise DatasetError(f"{path}: needs accel (time, sensor, axis) and angles (time, angle)")
    vectors = np.asarray(ds["accel"].values, dtype=np.float64)
    angles = np.asarray(ds["angles"].values, dtype=np.float64)
    rate = table.sample_rate_hz
    units, angle_units = table.units, ds["angles"].attrs.get("units", table.angle_units)
    if "table_config" in ds.attrs:
        rec = TableConfig.model_validate_json(ds.attrs["table_config"])
        angles = rec.received_angles(angles) / rec.angle_scale
        rate, units, angle_units = rec.sample_rate_hz, rec.units, rec.angle_units
    t = (np.asarray(ds["t"].values, dtype=np.float64) if "t" in ds
         else np.arange(len(angles)) / rate)
    note = ""
    if "seq" in ds and len(t) > 1:
        # the checks differentiate the attitude track: a gap (lost samples, a restart)
        # would read as a jump, so the longest stretch without one is what is scored
        seq = np.asarray(ds["seq"].values, dtype=np.int64)
        cuts = np.flatnonzero(np.diff(seq) != 1) + 1
        if cuts.size:
            edges = np.concatenate([[0], cuts, [len(seq)]])
            i = int(np.argmax(np.diff(edges)))
            a, b = int(edges[i]), int(edges[i + 1])
            note = (f"{cuts.size} gap(s) in the counter; scored the longest stretch without "
                    f"one: samples {seq[a]}..{seq[b - 1]} ({(b - a) / rate:.1f} s)")
            vectors, angles, t = vectors[a:b], angles[a:b], t[a:b]
    return Received(vectors, angles, t, float(rate), units, angle_units, str(path), note)


def configured_candidate(table: TableConfig) -> ident.Candidate:
    """The configuration's convention as a candidate class (found among the 576)."""
    c = ident.Candidate(canonical_order(table.order), tuple(table.angle_permutation),
                        tuple(table.angle_signs), table.angle_units, False)
    for k in ident.candidates():
        if c.spelling in k.names:
            return k
    raise AssertionError(f"no class for {c.spelling}")  # every spelling has one


def diagnose(rec: Received, table: TableConfig) -> Diagnosis:
    """Identify the convention and the mountings of ``rec`` and judge ``table`` by them."""
    configured = configured_candidate(table)
    positions = np.asarray(table.position, dtype=np.float64) if table.position else None
    try:
        mounts = _aligned(mounting.find_mountings(rec.vectors, rec.angles, rec.rate_hz,
                                                  positions, units=rec.units), table)
        usable = [m for m in mounts if not m.refused]
        mq = (np.stack([m.quaternion for m in mounts]) if len(usable) == len(mounts)
              else table.mount_quaternions())
        res = ident.identify_convention(rec.vectors, rec.angles, rec.rate_hz, positions,
                                        units=rec.units, mount=mq)
    except ValueError as exc:
        d = Diagnosis(None, [], configured, -1, "undetermined", problem=str(exc))
        d.lines = [f"{rec.source}: cannot be scored: {exc}"]
        return d
    names = [c.spelling for c in res.ranking]
    rank = names.index(configured.spelling) + 1
    tied = {c.spelling for c in res.tied}
    convention_ok = configured.spelling == res.best.spelling or configured.spelling in tied
    mounts_ok = _mounts_agree(mounts, table)
    verdict = "consistent" if convention_ok and mounts_ok else "contradicted"
    d = Diagnosis(res, mounts, configured, rank, verdict)
    d.lines = _report(rec, table, d, convention_ok, mounts_ok)
    return d


def _configured_matrices(table: TableConfig) -> np.ndarray:
    return mount_matrices(table.mount_quaternions(), table.sensors)


def _aligned(found: list[mounting.Mounting], table: TableConfig) -> list[mounting.Mounting]:
    return mounting.align_to(found, _configured_matrices(table))


def _mounts_agree(mounts: list[mounting.Mounting], table: TableConfig) -> bool:
    """Every determined mounting within ``OFF_DEG`` of the configured one."""
    conf = _configured_matrices(table)
    return all(m.refused or mounting.angle_between(m.matrix, conf[m.sensor])
               <= mounting.OFF_DEG for m in mounts)


def _report(rec: Received, table: TableConfig, d: Diagnosis, convention_ok: bool,
            mounts_ok: bool) -> list[str]:
    res = d.identification
    assert res is not None
    n = len(rec.t)
    lines = [f"{rec.source}: {n} samples, {n / rec.rate_hz:.1f} s at {rec.rate_hz:g} Hz, "
             f"{rec.vectors.shape[1]} sensors; checks: {', '.join(res.checks)}; motion of "
             f"the columns a0, a1, a2: " + ", ".join(f"{x:.1f}°" for x in res.motion_deg),
             *([f"note: {rec.note}"] if rec.note else []),
             "", "rank  score     separation  convention (every spelling of the same rotation)"]
    for i, c in enumerate(res.ranking[:SHOWN]):
        mark = "  <- configured" if c.spelling == d.configured.spelling else ""
        also = f"  (= {', '.join(c.names[1:3])})" if len(c.names) > 1 else ""
        lines.append(f"{i + 1:>4}  {c.score:8.3f}  {c.separation:10.1f}  {c.spelling}"
                     f"{also}{mark}")
    if d.configured_rank > SHOWN:
        c = res.ranking[d.configured_rank - 1]
        lines.append(f"{d.configured_rank:>4}  {c.score:8.3f}  {c.separation:10.1f}  "
                     f"{c.spelling}  <- configured")
    lines.append("")
    if res.ambiguous:
        lines.append(f"ambiguous: {res.reason}")
    else:
        lines.append(f"found: {res.best.spelling} (confidence {res.confidence:.3f}: the "
                     f"second best scores {res.ranking[1].score:.3g} times as much)")
    if convention_ok:
        lines.append("the configured convention agrees with the record"
                     + (" (it is among those the record cannot tell apart)"
                        if res.ambiguous else ""))
    else:
        lines.append(f"the configured convention ({d.configured.spelling}) is contradicted: "
                     f"rank {d.configured_rank}, {res.ranking[d.configured_rank - 1].score:.3g}"
                     " times the best's misfit. Use in [table]:")
        lines += ["    " + x for x in res.best.config().splitlines()]
    lines.append("")
    for m in d.mountings:
        if m.refused:
            lines.append(f"sensor {m.sensor}: mounting not determined: {m.refused}")
            continue
        q = ", ".join(f"{x:.6f}" for x in m.quaternion)
        lines.append(f"sensor {m.sensor}: {m.words} (quaternion = [{q}], misfit "
                     f"{m.misfit:.3g} {rec.units})")
    if not mounts_ok:
        lines.append("the configured mountings differ from the record's: use in [table] "
                     "(one per sensor, in order):")
        for m in d.mountings:
            q = ", ".join(f"{x:.6f}" for x in m.quaternion)
            lines += ["    [[table.mount]]", f"    quaternion = [{q}]"]
    lines.append("")
    lines.append(f"verdict: {d.verdict}")
    return lines


def plot(rec: Received, d: Diagnosis, path: str | Path) -> None:
    """A PNG: per candidate (the best few and the configured one), the world-frame signals
    it would publish, low-passed to the attitude's band, and its misfit."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    res = d.identification
    assert res is not None
    shown = list(res.ranking[:PLOTTED])
    if all(c.spelling != d.configured.spelling for c in shown):
        shown.append(d.configured)
    step = max(1, int(rec.rate_hz // 128))
    t = rec.t[::step] - rec.t[0]
    mq = np.stack([m.quaternion for m in d.mountings]) if d.mountings and not any(
        m.refused for m in d.mountings) else None
    v = rec.vectors if mq is None else np.einsum(
        "kij,nkj->nki", mount_matrices(mq, len(mq)), rec.vectors)
    slow = ident.lowpass(v.mean(axis=1), rec.rate_hz, 5.0)[::step]
    raw = ident.lowpass(rec.angles, rec.rate_hz, 5.0)[::step]
    fig, axes = plt.subplots(len(shown), 2, figsize=(12, 2.2 * len(shown)), sharex=True,
                             squeeze=False, gridspec_kw={"width_ratios": [3, 2]})
    for row, c in zip(axes, shown, strict=True):
        ax = row[0]
        w = np.einsum("nij,nj->ni", c.rotation(raw), slow)
        for j, (name, col) in enumerate(zip("xyz", ("tab:red", "tab:green", "tab:blue"),
                                            strict=True)):
            ax.plot(t, w[:, j] - (np.median(w[:, j]) if j == 2 else 0.0), color=col,
                    lw=0.8, label=f"world {name}" + (" − median" if j == 2 else ""))
        tag = " (configured)" if c.spelling == d.configured.spelling else ""
        score = next((k.score for k in res.ranking if k.spelling == c.spelling), math.nan)
        ax.set_title(f"{c.spelling}{tag}: score {score:.3g}", fontsize=9, loc="left")
        ax.set_ylabel(rec.units)
        ax.grid(alpha=0.3)
        ax = row[1]
        ax.semilogy(res.batch_s, res.batch_misfit[c.spelling], ".", ms=3, color="k")
        ax.axhline(1.0, color="tab:gray", lw=0.8)
        ax.set_ylabel("misfit / best's")
        ax.grid(alpha=0.3, which="both")
    axes[0, 0].legend(loc="upper right", fontsize=7, ncol=3)
    axes[0, 1].set_title(f"each {ident.BATCH_S:g} s batch ({' + '.join(res.checks)} check)",
                         fontsize=9, loc="left")
    axes[-1, 0].set_xlabel("s")
    axes[-1, 1].set_xlabel("s")
    fig.suptitle("quatd doctor: what each candidate convention would publish (the mean sensor "
                 "in the world frame, low-passed to 5 Hz: a wrong one leaks gravity in step "
                 "with the attitude) and its misfit", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_json(d: Diagnosis, path: str | Path) -> None:
    Path(path).write_text(json.dumps(d.as_json(), indent=2, default=float) + "\n")
