"""Which angle convention a controller sends, found from the data (``quatd doctor``).

A convention says how the three received angle columns ``a`` become the rotation that takes
the table's body frame to the world frame:

* ``permutation`` p and ``signs`` s: roll = s[0]·a[p[0]], pitch = s[1]·a[p[1]],
  yaw = s[2]·a[p[2]];
* ``angle_units``: the columns are radians or degrees;
* ``order``: R = R_a(θ_a)·R_b(θ_b)·R_c(θ_c) for order ``"abc"`` (as ``quatd.correct``);
* ``inverse``: the angles describe world → body, so body → world is Rᵀ.

Some of the 6 × 6 × 8 × 2 × 2 = 1152 spellings are the same rotation for every angle
(Rᵀ of order ``"abc"`` is order ``"cba"`` with every angle negated): they are found by
comparing the matrices of every spelling on random probe angles and kept as one
``Candidate`` with all its ``names`` (576 classes).

Two independent checks score a candidate, each where the data carries it:

* **gravity** (DC-coupled sensors): a sensor reads the specific force ``Rᵀ(a_O + g ẑ)`` in
  the table frame.  The candidate predicts the body-frame direction of gravity ``R_cᵀ ẑ``;
  the score is ``mean |f − G·R_cᵀ ẑ|²`` over the sensors.  The table's own acceleration
  adds the same amount to every candidate's score, so only the difference counts, and a
  wrong candidate adds the gravity it leaks, ``G²·|R_tᵀ ẑ − R_cᵀ ẑ|²``.  Blind to a
  rotation about the vertical done last (yaw outermost): those candidates stay ambiguous.
* **rigid body** (sensors at known positions, AC- or DC-coupled): with the candidate's
  attitude track, ω_b = vee(R_cᵀ Ṙ_c) (computed from the angle rates:
  ω_b = (R_b R_c)ᵀ e_a θ̇_a + R_cᵀ e_b θ̇_b + e_c θ̇_c for order abc) and α_b = ω̇_b; each
  sensor's reading less its lever terms ``(α_b × r_k + ω_b × (ω_b × r_k)) / s`` must be the
  same for every sensor (the reference point's motion).  The score is what is left after
  the common part, relative to the sensors' differential signal: 0 for the right attitude,
  ~1 for one that explains nothing.  Uniform fields (gravity, a sensor's AC coupling of
  the common part) cancel.

Both are computed over low-passed data decimated to at least ``WORK_RATE`` (or the record's
own rate below it), gravity's in the band of 99.5 % of the angles' power, the rigid body's
up to where the angles' spectrum meets its noise floor.  The record is cut into batches of
``BATCH_S``, those where the table hardly turns left out (``QUIET``), and a candidate is
**told apart** from the best only if, over the batches, the log of its misfit ratio to the
best's is ``SEPARATION`` standard errors above zero (the larger of a paired t statistic and
a sign test: the motion is the same for both, and a motion whose strength varies only
widens the error, so the test errs towards "ambiguous"), and it misfits ``RELATIVE`` more.
Every candidate not told apart from the best is reported with it and the result is
``ambiguous``, with what differs and what motion would decide it; so a wrong answer is never
given without "ambiguous".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from itertools import permutations, product

import numba as nb
import numpy as np

from quatd.rotation.rigid import mount_matrices

#: the six products of elementary rotations (``quatd.correct``'s ``order``)
ORDERS = ("xyz", "xzy", "yxz", "yzx", "zxy", "zyx")
#: a candidate is told apart from the best beyond this many standard errors ...
SEPARATION = 5.0
#: ... and by at least this fraction of the best's score
RELATIVE = 0.02
#: the working rate's floor (Hz); the paired test's batch length (s) and fewest batches
WORK_RATE = 256.0
BATCH_S = 0.5
MIN_BATCHES = 12
#: batches whose attitude moves less than this share of the most moving one are left out
#: of the test (chosen from the angles alone, so the choice cannot favour a candidate)
QUIET = 0.1
G0 = 9.80665
_ANGLE = ("roll", "pitch", "yaw")


def elementary(axis: int, theta: np.ndarray) -> np.ndarray:
    """Right-handed rotation matrices (..., 3, 3) by ``theta`` radians about ``axis``."""
    c, s = np.cos(theta), np.sin(theta)
    m = np.zeros((*np.shape(theta), 3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m[..., axis, axis] = 1.0
    m[..., i, i] = c
    m[..., j, j] = c
    m[..., i, j] = -s
    m[..., j, i] = s
    return m


def matrices(order: str, rpy: np.ndarray) -> np.ndarray:
    """Body → world matrices (..., 3, 3) of ``rpy`` (..., 3) = (roll, pitch, yaw) radians."""
    axes = ["xyz".index(ch) for ch in order]
    r = elementary(axes[0], rpy[..., axes[0]])
    for ax in axes[1:]:
        r = r @ elementary(ax, rpy[..., ax])
    return r


@dataclass(frozen=True)
class Candidate:
    """One convention class: how received columns ``a`` become the body → world rotation
    (module doc), its ``score`` (lower is better; 1.0 = the best's), its ``separation`` from
    the best (standard errors; 0 for the best) and every spelling of the same rotation."""

    order: str
    permutation: tuple[int, int, int]
    signs: tuple[int, int, int]
    angle_units: str
    inverse: bool
    score: float = math.nan
    separation: float = 0.0
    names: tuple[str, ...] = ()

    @property
    def spelling(self) -> str:
        return spell(self.order, self.permutation, self.signs, self.angle_units, self.inverse)

    def rotation(self, raw: np.ndarray) -> np.ndarray:
        """Body → world matrices (N, 3, 3) for received columns ``raw`` (N, 3)."""
        scale = math.pi / 180.0 if self.angle_units == "deg" else 1.0
        rpy = raw[..., list(self.permutation)] * (np.asarray(self.signs) * scale)
        r = matrices(self.order, rpy)
        return np.swapaxes(r, -1, -2) if self.inverse else r

    def config(self) -> str:
        """The ``[table]`` lines that make quatd use this convention (never ``inverse``:
        the class always has a spelling without it)."""
        p, s = self.permutation, self.signs
        return (f'order = "{self.order}"\nangle_units = "{self.angle_units}"\n'
                f"angle_permutation = [{p[0]}, {p[1]}, {p[2]}]\n"
                f"angle_signs = [{s[0]}, {s[1]}, {s[2]}]")


def spell(order: str, p: tuple[int, ...], s: tuple[int, ...], units: str, inverse: bool) -> str:
    """``"xyz roll=+a0 pitch=-a2 yaw=+a1 deg"`` (``" inverse"`` appended when so)."""
    cols = " ".join(f"{_ANGLE[i]}={'+-'[s[i] < 0]}a{p[i]}" for i in range(3))
    return f"{order} {cols} {units}" + (" inverse" if inverse else "")


def _classes() -> list[Candidate]:
    """Every spelling, grouped by the rotation it gives on random probes; the class is
    named by its plainest spelling (no inverse, identity permutation, fewest minus signs)."""
    rng = np.random.default_rng(7)
    probes = rng.uniform(-0.6, 0.6, (6, 3))
    groups: dict[bytes, list[Candidate]] = {}
    for order, p, s, units, inv in product(ORDERS, permutations(range(3)),
                                           product((1, -1), repeat=3), ("rad", "deg"),
                                           (False, True)):
        c = Candidate(order, p, s, units, inv)
        key = np.round(c.rotation(probes), 9).tobytes()
        groups.setdefault(key, []).append(c)
    out = []
    for members in groups.values():
        members.sort(key=lambda c: (c.inverse, c.permutation != (0, 1, 2),
                                    sum(x < 0 for x in c.signs), ORDERS.index(c.order),
                                    c.permutation, c.signs))
        out.append(replace(members[0], names=tuple(m.spelling for m in members)))
    return out


_CLASSES: list[Candidate] | None = None


def candidates() -> list[Candidate]:
    """The 576 convention classes (made once)."""
    global _CLASSES
    if _CLASSES is None:
        _CLASSES = _classes()
    return _CLASSES


@dataclass
class Identification:
    """What ``identify_convention`` found: ``ranking`` best first, ``confidence`` (the
    relative margin 1 − best/second of the scores, 0 when ambiguous), ``ambiguous`` with its
    ``reason``, ``tied`` (the candidates not told apart from the best, the best first),
    ``checks`` (which of ``"gravity"`` and ``"rigid"`` scored), ``motion_deg`` (the peak
    |angle| of each received column, degrees under the best's units)."""

    ranking: list[Candidate]
    confidence: float
    ambiguous: bool
    reason: str
    tied: list[Candidate] = field(default_factory=list)
    checks: tuple[str, ...] = ()
    motion_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: the paired test's batches: their middle (s from the record's start) and, per
    #: candidate spelling, each batch's misfit relative to the best's
    batch_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    batch_misfit: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def best(self) -> Candidate:
        return self.ranking[0]


def lowpass(x: np.ndarray, rate_hz: float, cutoff_hz: float) -> np.ndarray:
    """Zero-phase FFT low-pass of ``x`` (N, ...) along time; the line from the first to the
    last sample is taken out first and put back, so the circular FFT sees no step."""
    n = x.shape[0]
    ramp = np.linspace(0.0, 1.0, n).reshape((n,) + (1,) * (x.ndim - 1))
    line = x[:1] + (x[-1:] - x[:1]) * ramp
    spec = np.fft.rfft(x - line, axis=0)
    spec[np.fft.rfftfreq(n, 1.0 / rate_hz) > cutoff_hz] = 0.0
    return np.fft.irfft(spec, n, axis=0) + line


def _spectrum(a: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """The angles' power (trend removed, summed over the columns) and its frequencies (Hz)."""
    n = a.shape[0]
    x = a - (a[:1] + (a[-1:] - a[:1]) * np.linspace(0.0, 1.0, n)[:, None])
    return (np.fft.rfftfreq(n, 1.0 / rate_hz),
            (np.abs(np.fft.rfft(x, axis=0)) ** 2).sum(axis=1))


def _signal_edge(f: np.ndarray, p: np.ndarray) -> float:
    """The highest frequency (Hz) where the spectrum ``p`` (smoothed over 1 Hz) stands 10 dB
    above its noise floor (the median of its top third) and within 80 dB of its peak."""
    width = max(1, int(1.0 / max(f[1], 1e-12)))
    sm = np.convolve(p, np.ones(width) / width, mode="same")
    floor = float(np.median(sm[int(len(sm) * 2 / 3):]))
    above = np.flatnonzero(sm > max(10.0 * floor, 1e-8 * float(sm.max())))
    return float(f[above[-1]]) if above.size else 0.0


def _band_edge(f: np.ndarray, p: np.ndarray, share: float = 0.995) -> float:
    """The frequency (Hz) below which ``share`` of the spectrum ``p``'s power lies."""
    c = np.cumsum(p)
    if c[-1] <= 0:
        return 0.0
    return float(f[np.searchsorted(c, share * c[-1])])


def derivative(x: np.ndarray, dt: float) -> np.ndarray:
    """Fourth-order central difference along axis 0; the two samples at each end repeat
    their neighbours' (the callers trim them)."""
    d = np.empty_like(x)
    d[2:-2] = (x[:-4] - 8.0 * x[1:-3] + 8.0 * x[3:-1] - x[4:]) / (12.0 * dt)
    d[:2], d[-2:] = d[2:3], d[-3:-2]
    return d


def body_rates(c: Candidate, raw: np.ndarray, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """ω_b = vee(Rᵀ Ṙ) and α_b = ω̇_b (N, 3) of a candidate's attitude track (rad/s, rad/s²)
    for received columns ``raw`` (N, 3) at ``rate`` Hz: what the scoring kernel computes."""
    r = c.rotation(raw)
    o = np.einsum("nji,njk->nik", r, derivative(r, 1.0 / rate))
    w = 0.5 * np.stack([o[:, 2, 1] - o[:, 1, 2], o[:, 0, 2] - o[:, 2, 0],
                        o[:, 1, 0] - o[:, 0, 1]], axis=-1)
    return w, derivative(w, 1.0 / rate)


@dataclass
class _Prepared:
    """The record at the working rate: vectors (N, K, 3) in the table frame, the raw
    angle columns in each unit's reading (unwrapped: N, 3), the segment index of each
    sample, and what the checks need."""

    rate: float
    vectors: np.ndarray
    slow: np.ndarray
    raw: dict[str, np.ndarray]
    trim: int
    segment: np.ndarray
    batches: int
    moving: np.ndarray
    gravity: float
    positions: np.ndarray | None
    lever_scale: float
    diff_energy: float


def prepare(vectors: np.ndarray, angles: np.ndarray, rate_hz: float,
             positions: np.ndarray | None, units: str, mount: np.ndarray | None) -> _Prepared:
    step = max(1, int(rate_hz // WORK_RATE))
    rate = rate_hz / step
    cutoff = 0.25 * rate
    good = np.isfinite(vectors).all(axis=(1, 2)) & np.isfinite(angles).all(axis=1)
    if good.sum() < 0.9 * len(good):
        raise ValueError(f"{int((~good).sum())} of {len(good)} samples hold NaN or Inf: "
                         "give a record without gaps (a gap breaks the attitude track)")
    v, a = vectors[good], angles[good]
    if mount is not None:
        v = np.einsum("kij,nkj->nki", mount, v)
    trim = max(4, int(0.25 * rate))  # the filter's edges and the derivatives' ends
    sl = slice(trim, None)
    vw = lowpass(v, rate_hz, cutoff)[::step]
    # each check in the attitude's own band.  Gravity: where the angles have 99.5 % of their
    # power (the table's acceleration above it is only noise to it).  Rigid body: up to where
    # the angles' spectrum meets their noise floor (α weighs the spectrum by f⁴, so a weak
    # harmonic still counts, but the quantisation, differentiated twice, must not), the
    # vectors low-passed alike so that α × r is the same on both sides.
    f, power = _spectrum(a, rate_hz)
    band = min(cutoff, max(1.0, 1.25 * _band_edge(f, power)))
    edge = min(cutoff, max(band, _signal_edge(f, power)))
    vg = lowpass(vw, rate, band)[sl][:-trim]
    vw = lowpass(vw, rate, edge)[sl][:-trim]
    raw = {}
    for unit, period in (("rad", 2 * math.pi), ("deg", 360.0)):
        unwrapped = np.unwrap(a, period=period, axis=0)
        raw[unit] = lowpass(unwrapped, rate_hz, edge)[::step]
        raw[unit + "/gravity"] = lowpass(unwrapped, rate_hz, band)[::step]
    n = vw.shape[0]
    batch = max(4, int(BATCH_S * rate))
    if n < MIN_BATCHES * batch:
        raise ValueError(f"record too short: {len(good) / rate_hz:.1f} s; give at least "
                         f"{MIN_BATCHES * BATCH_S + 2 * trim / rate:.0f} s of motion")
    g = float(np.mean(np.linalg.norm(vw.mean(axis=1), axis=-1)))
    pos = None if positions is None else np.asarray(positions, dtype=np.float64)
    diff = 0.0
    if pos is not None:
        diff = float(np.mean(np.sum((vw - vw.mean(axis=1, keepdims=True)) ** 2, axis=-1)))
    batches = n // batch
    seg = np.minimum(np.arange(n) // batch, batches - 1)
    moving = np.ones(batches, dtype=bool)
    for unit in raw:  # motion: the mean square rate of every column, in both readings
        rate_sq = np.sum(np.diff(raw[unit][trim:n + trim], axis=0) ** 2, axis=1)
        m = np.bincount(seg[1:], weights=rate_sq, minlength=batches)
        moving &= m >= QUIET * m.max()
    return _Prepared(rate, vw, vg, raw, trim, seg, batches, moving, g, pos,
                     1.0 / G0 if units == "g" else 1.0, diff)


@nb.njit(cache=True, nogil=True)
def _turn_back(axis, c, s, v0, v1, v2):  # pragma: no cover - compiled
    """R_axis(θ)ᵀ · v for c = cos θ, s = sin θ."""
    if axis == 0:
        return v0, c * v1 + s * v2, c * v2 - s * v1
    if axis == 1:
        return c * v0 - s * v2, v1, c * v2 + s * v0
    return c * v0 + s * v1, c * v1 - s * v0, v2


@nb.njit(cache=True, nogil=True)
def _score_kernel(cs, cs_g, rate_cols, perm, signs, axes, sum_sq, sum_v, vectors,
                  positions, lever_scale, gravity, seg, trim, dt, do_gravity, do_rigid,
                  omega, grav_out, rigid_out, counts):  # pragma: no cover - compiled
    """Per-batch sums of both checks' squared misfits for one candidate (module doc), for
    order ``axes`` = (a, b, c): R = R_a R_b R_c (never inverse: every class has a spelling
    without it).

    ``cs`` / ``cs_g`` (L, 3, 2): the cosines and sines of the received columns in each
    check's band (a sign flips only the sine); ``rate_cols`` (L, 3) their time derivatives
    (rad/s).  Gravity: ``Σ_k |f_k − G·Rᵀẑ|² = sum_sq − 2G·(Rᵀẑ · sum_v) + K·G²``, with
    ``sum_sq`` / ``sum_v`` the readings' Σ_k |f_k|² and Σ_k f_k (L − 2·trim).  Rigid body:
    ω_b = (R_b R_c)ᵀ e_a θ̇_a + R_cᵀ e_b θ̇_b + e_c θ̇_c, α_b its 4th-order difference
    (``omega`` (L, 3) scratch)."""
    n_all = cs.shape[0]
    k = vectors.shape[1]
    a, b, c = axes[0], axes[1], axes[2]
    pa, pb, pc = perm[a], perm[b], perm[c]
    sa, sb, sc = signs[a], signs[b], signs[c]
    if do_rigid:
        for n in range(n_all):
            ra = sa * rate_cols[n, pa]
            v0, v1, v2 = _turn_back(b, cs[n, pb, 0], sb * cs[n, pb, 1], ra if a == 0 else 0.0,
                                    ra if a == 1 else 0.0, ra if a == 2 else 0.0)
            if b == 0:
                v0 += sb * rate_cols[n, pb]
            elif b == 1:
                v1 += sb * rate_cols[n, pb]
            else:
                v2 += sb * rate_cols[n, pb]
            v0, v1, v2 = _turn_back(c, cs[n, pc, 0], sc * cs[n, pc, 1], v0, v1, v2)
            omega[n, 0], omega[n, 1], omega[n, 2] = v0, v1, v2
            omega[n, c] += sc * rate_cols[n, pc]
    grav_out[:] = 0.0
    rigid_out[:] = 0.0
    counts[:] = 0.0
    al = np.empty(3)
    d = np.empty((k, 3))
    mean = np.empty(3)
    h = 1.0 / (12.0 * dt)
    for n in range(trim, n_all - trim):
        i = n - trim
        bt = seg[i]
        counts[bt] += 1.0
        if do_gravity:
            # Rᵀẑ = R_cᵀ R_bᵀ R_aᵀ ẑ: gravity's direction in the table frame
            g0, g1, g2 = _turn_back(a, cs_g[n, pa, 0], sa * cs_g[n, pa, 1], 0.0, 0.0, 1.0)
            g0, g1, g2 = _turn_back(b, cs_g[n, pb, 0], sb * cs_g[n, pb, 1], g0, g1, g2)
            g0, g1, g2 = _turn_back(c, cs_g[n, pc, 0], sc * cs_g[n, pc, 1], g0, g1, g2)
            dot = g0 * sum_v[i, 0] + g1 * sum_v[i, 1] + g2 * sum_v[i, 2]
            grav_out[bt] += (sum_sq[i] - 2.0 * gravity * dot + k * gravity * gravity) / k
        if do_rigid:
            w0, w1, w2 = omega[n, 0], omega[n, 1], omega[n, 2]
            for q in range(3):
                al[q] = (omega[n - 2, q] - 8.0 * omega[n - 1, q] + 8.0 * omega[n + 1, q]
                         - omega[n + 2, q]) * h
            mean[:] = 0.0
            for s in range(k):
                p0, p1, p2 = positions[s, 0], positions[s, 1], positions[s, 2]
                # ω × (ω × p) = ω (ω·p) − p |ω|²
                wp = w0 * p0 + w1 * p1 + w2 * p2
                ww = w0 * w0 + w1 * w1 + w2 * w2
                lx = al[1] * p2 - al[2] * p1 + w0 * wp - p0 * ww
                ly = al[2] * p0 - al[0] * p2 + w1 * wp - p1 * ww
                lz = al[0] * p1 - al[1] * p0 + w2 * wp - p2 * ww
                d[s, 0] = vectors[i, s, 0] - lx * lever_scale
                d[s, 1] = vectors[i, s, 1] - ly * lever_scale
                d[s, 2] = vectors[i, s, 2] - lz * lever_scale
                for q in range(3):
                    mean[q] += d[s, q] / k
            acc = 0.0
            for s in range(k):
                for q in range(3):
                    e = d[s, q] - mean[q]
                    acc += e * e
            rigid_out[bt] += acc / k


class _Scorer:
    """Scores candidates against one prepared record, the kernel's scratch made once."""

    def __init__(self, prep: _Prepared, trim: int, checks: tuple[str, ...]) -> None:
        self.prep, self.trim, self.checks = prep, trim, checks
        n = prep.raw["rad"].shape[0]
        self.omega = np.zeros((n, 3))
        self.grav = np.empty(prep.batches)
        self.rigid = np.empty(prep.batches)
        self.counts = np.empty(prep.batches)
        k = prep.vectors.shape[1]
        self.positions = prep.positions if prep.positions is not None else np.zeros((k, 3))
        self.sum_sq = np.ascontiguousarray(np.sum(prep.slow ** 2, axis=(1, 2)))
        self.sum_v = np.ascontiguousarray(prep.slow.sum(axis=1))
        self.cs, self.rates = {}, {}
        for u, r in prep.raw.items():
            rad = r * (math.pi / 180.0 if u.startswith("deg") else 1.0)
            self.cs[u] = np.ascontiguousarray(np.stack([np.cos(rad), np.sin(rad)], axis=-1))
            self.rates[u] = np.ascontiguousarray(derivative(rad, 1.0 / prep.rate))

    def __call__(self, c: Candidate) -> dict[str, np.ndarray]:
        """Per-batch mean scores of a candidate for each check."""
        p = self.prep
        u = c.angle_units
        _score_kernel(self.cs[u], self.cs[u + "/gravity"], self.rates[u],
                      np.asarray(c.permutation, dtype=np.int64),
                      np.asarray(c.signs, dtype=np.float64),
                      np.asarray(["xyz".index(ch) for ch in c.order], dtype=np.int64),
                      self.sum_sq, self.sum_v, p.vectors, self.positions, p.lever_scale,
                      p.gravity, p.segment, self.trim, 1.0 / p.rate,
                      "gravity" in self.checks, "rigid" in self.checks, self.omega,
                      self.grav, self.rigid, self.counts)
        out = {}
        if "gravity" in self.checks:
            out["gravity"] = self.grav / self.counts
        if "rigid" in self.checks:
            out["rigid"] = self.rigid / self.counts / p.diff_energy
        return out


def _checks(prep: _Prepared, units: str) -> tuple[str, ...]:
    g_expected = 1.0 if units == "g" else G0
    checks = []
    if prep.gravity > 0.5 * g_expected:
        checks.append("gravity")
    if prep.positions is not None and prep.diff_energy > 0:
        checks.append("rigid")
    return tuple(checks)


def identify_convention(vectors: object, angles: object, rate_hz: float,
                        positions: object | None = None, *, units: str = "g",
                        mount: object | None = None) -> Identification:
    """Rank every angle convention by how well it explains a record (module doc).

    Parameters
    ----------
    vectors : (N, K, 3) body-frame accelerations (specific force) as received, in ``units``
    angles : (N, 3) the three attitude columns as received, before any convention
    rate_hz : the sample rate
    positions : (K, 3) metres from the reference point, table frame, optional: enables the
        rigid-body check (needs three sensors not on one line)
    units : ``"g"`` or ``"m/s^2"``, the vectors' units
    mount : (K, 4) scalar-first sensor → table quaternions to apply first, optional

    Raises ``ValueError`` naming what is wrong when the record cannot be scored at all
    (shapes, too short, too many NaN, neither gravity nor positions).
    """
    from quatd.rotation.conventions import normalize_mount

    v = np.asarray(vectors, dtype=np.float64)
    a = np.asarray(angles, dtype=np.float64)
    if v.ndim != 3 or v.shape[2] != 3:
        raise ValueError(f"vectors: expected shape (N, K, 3), got {v.shape}")
    if a.shape != (v.shape[0], 3):
        raise ValueError(f"angles: expected shape ({v.shape[0]}, 3), got {a.shape}")
    if units not in ("g", "m/s^2"):
        raise ValueError(f"units: expected 'g' or 'm/s^2', got {units!r}")
    if not rate_hz > 0:
        raise ValueError(f"rate_hz: must be positive, got {rate_hz}")
    k = v.shape[1]
    mm = None
    if mount is not None:
        mm = mount_matrices(normalize_mount(mount, k), k)
    pos = None
    if positions is not None and np.size(positions):
        pos = np.asarray(positions, dtype=np.float64)
        if pos.shape != (k, 3):
            raise ValueError(f"positions: expected ({k}, 3), got {pos.shape}")
        spread = pos - pos.mean(axis=0)
        if k < 3 or np.linalg.svd(spread, compute_uv=False)[1] < 1e-3:
            pos = None  # on one line: ω about that line is not seen
    prep = prepare(v, a, float(rate_hz), pos, units, mm)
    checks = _checks(prep, units)
    if not checks:
        raise ValueError("neither check applies: the sensors read no gravity (not DC-coupled) "
                         "and no positions of three sensors off one line are given")
    trim = prep.trim
    if prep.moving.sum() < 3:
        raise ValueError(f"the table moved in {int(prep.moving.sum())} of the record's "
                         f"{BATCH_S:g} s batches: give at least 2 s of motion")
    cands = candidates()
    score = _Scorer(prep, trim, checks)
    per = [score(c) for c in cands]
    moving = prep.moving
    stacks = {name: np.stack([p[name] for p in per])[:, moving] for name in checks}
    first = int(np.argmin(sum(st.mean(axis=1) / st.mean(axis=1).min() for st in
                              stacks.values())))
    # each batch relative to the same batch of the front runner: the motion's strength,
    # which scales a wrong candidate's excess and the noise alike, cancels
    total = sum(st / np.maximum(st[first], 1e-300) for st in stacks.values()) / len(checks)
    mean = total.mean(axis=1)
    order = np.argsort(mean)
    best = int(order[0])
    # the paired test on each batch's log misfit ratio: a wrong candidate's ratio swings
    # with the motion by orders of magnitude, its logarithm does not
    sep = _separation(np.log(np.maximum(total, 1e-300) / np.maximum(total[best], 1e-300)))
    ranking = [replace(cands[i], score=float(mean[i] / mean[best]), separation=float(sep[i]))
               for i in order]
    told = (sep >= SEPARATION) & (mean >= mean[best] * (1.0 + RELATIVE))
    tied = [c for c, i in zip(ranking, order, strict=True) if i == best or not told[i]]
    best_c = ranking[0]
    scale = 180.0 / math.pi if best_c.angle_units == "rad" else 1.0
    motion = tuple(float(np.max(np.abs(a[:, j] - np.median(a[:, j]))) * scale)
                   for j in range(3))
    amb = len(tied) > 1
    reason = _reason(tied, checks, motion) if amb else ""
    second = ranking[1].score if len(ranking) > 1 else math.inf
    conf = 0.0 if amb else float(1.0 - 1.0 / second)
    rel = total / total[best]
    mids = (np.flatnonzero(moving) + 0.5) * (len(prep.segment) / prep.batches) / prep.rate \
        + prep.trim / prep.rate
    return Identification(ranking, conf, amb, reason, tied, checks, motion, mids,
                          {c.spelling: rel[i] for i, c in enumerate(cands)})


def _separation(diff: np.ndarray) -> np.ndarray:
    """How far each candidate's excess over the best (``diff``: per batch, the log of its
    misfit ratio) is from zero, in standard errors: the larger of a paired t statistic over
    the batches and a sign test's z (the share of batches where the candidate is worse)."""
    b = diff.shape[1]
    mean = diff.mean(axis=1)
    sd = diff.std(axis=1, ddof=1) / math.sqrt(b)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(sd > 0, mean / sd, np.where(mean > 0, np.inf, 0.0))
    z = ((diff > 0).sum(axis=1) - 0.5 * b) / (0.5 * math.sqrt(b))
    return np.maximum(t, z)


def _reason(tied: list[Candidate], checks: tuple[str, ...], motion: tuple[float, ...]) -> str:
    """What the tied candidates differ in, and what motion would tell them apart."""
    differ = [label for attr, label in (("order", "the order"),
                                        ("permutation", "which column is which angle"),
                                        ("signs", "the signs"), ("angle_units", "the units"))
              if len({getattr(c, attr) for c in tied}) > 1]
    names = ", ".join(c.spelling for c in tied[:6]) + (" …" if len(tied) > 6 else "")
    hints = []
    small = [f"a{j}" for j in range(3) if motion[j] < 3.0]
    if small:
        hints.append(f"column(s) {', '.join(small)} moved less than 3°: rotate the table "
                     "≥ 3° about each axis")
    if "the order" in differ:
        hints.append("orders differ only when two axes move together: ≥ 3° on two axes at "
                     "once")
    if checks == ("gravity",):
        hints.append("gravity cannot see a rotation about the vertical applied last (yaw "
                     "outermost): give the sensors' [table] position for the rigid-body check")
    return (f"{len(tied)} candidates cannot be told apart (they differ in "
            f"{', '.join(differ) or 'nothing the scores see'}): {names}. " + "; ".join(hints))
