"""The time-dependent input transformation: a rigid table's 6-DOF motion from K triaxials.

A point at body-frame position ``r`` (metres, from the reference point O) of a rigid table
accelerates at ``a_O + α × r + ω × (ω × r)``; this is a vector identity, so it holds in the
body (table) frame with the body-frame angular velocity ω_b, angular acceleration α_b and
the constant ``r``.  An accelerometer reads specific force, so sensor k reads, in the table
frame (after its mounting rotation), with ``s`` = 1 for m/s² and 9.80665 for g::

    f_k = u + (α_b × r_k + ω_b × (ω_b × r_k)) / s + e_k,      u = Rᵀ (a_O − g)

``g`` being gravity, (0, 0, −1 g) in the world frame (so a sensor at rest reads +1 g up) and
``R`` the attitude (body → world, the corrector's rotation).  With ω_b known the equations
are linear in ``x = (u, α_b)``: ``y = F − c(ω_b) = G x + e`` with ``G_k = [I₃, −[r_k]× / s]``
(``α × r = −[r]× α``).  G depends only on the geometry, so its pseudo-inverse ``P`` is made
once and each sample costs one (6 × 3K) product.  Three sensors not on one line give rank 6;
coplanar sensors are fine (α_x, α_y come through their z components).  The residual ``e_k``
is what the rigid-body model does not explain: a flipped polarity, a wrong mount or
position, a dead channel, or a table that is not rigid.

ω_b comes from the attitude track: ``w(a, b) = 2·log(q_a* ⊗ q_b) / Δt`` is the body rate at
the midpoint of two samples, and ``ω_b(n) = 1.5·w(n−1, n) − 0.5·w(n−2, n−1)`` extrapolates
the two latest midpoints to sample n itself: causal, no delay, error O(Δt²) (a backward
difference alone would lag half a sample: ~1e-3 rad/s at 12° and 1 Hz, 4096 Hz).  After a
gap (``GAP_BEFORE``) the history restarts, from the samples after it in the same block.  Or
the caller gives ω_b measured (rate gyros).

Outputs, per sample, in the world frame (``R``):

* ``dof`` (6): x, y, z: the reference point's specific force ``R u`` less ``gravity`` on z
  (as the ``world`` channel), table units; rx, ry, rz: ``R α_b``, rad/s²;
* ``omega`` (3): ``R ω_b``, rad/s;
* ``lever`` (K, 3): sensor k's reading moved to the reference point,
  ``R (f_k − (α_b × r_k + ω_b × (ω_b × r_k)) / s)`` less gravity: ``dof[:3]`` plus its own
  residual, rotated;
* ``residual`` (K): ``|e_k|``, table units;
* ``inconsistent``: a bitmask of the sensors found inconsistent.  One bad sensor spreads
  into every residual of a least-squares fit, so when any residual is beyond the limit
  each sensor is left out in turn: if leaving out one makes the others consistent (and
  leaving out any other leaves at least twice its misfit), that one alone is flagged, and
  it stays flagged until it has been consistent for
  ``hold`` samples (a flipped axis passing through zero is still the same bad sensor).
  When no single sensor explains it, the sensors already flagged stay so, or, if none is,
  every sensor beyond the limit is flagged for that sample.  What cannot be isolated in
  principle: a fault in the z axis of a planar array (coplanar sensors' z equations have
  one redundancy in all: any one sensor's z error looks the same), which is detected, every
  sensor flagged, but not placed.

A sample with one sensor missing (NaN) is fitted without it (its outputs NaN); with more
missing, or its attitude invalid, every output is NaN.

What the sensors' noise does (independent, rms σ per axis, table units): each output's rms
is its row's norm of P times σ (``Geometry.gain``).  Rank 6 is not enough: three sensors
1 mm off one line over 2 m have rank 6, and rx's gain is 24 000 rad/s² per g, 24 rad/s² of
noise at 1 mg.  ``angular_noise_problem`` refuses a geometry whose rx, ry or rz would carry
more than ``ANGULAR_NOISE_SHARE`` (2 %) of the table's peak angular acceleration as rms
noise (a long run reaches ~5× the rms: a tenth of the motion).  A healthy sensor's residual
is its noise through its 3 × 3 block of (I − G P), so |e|² ≤ weight · σ² · χ²₃;
``residual_need`` is the limit it passes once in 10¹² samples (7.7 σ √weight), and the
stage's default limit is the larger of 0.02 g and that (``stage_limit``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from quatd.rotation.kernel import euler_quat, rotation_matrix

#: standard gravity, m/s² (the lever-arm terms are in m/s²; a table in g divides by it)
G0 = 9.80665
#: the ω history across blocks: the latest quaternion, the latest midpoint rate, a count
STATE_SIZE = 8


@dataclass(frozen=True)
class Geometry:
    """The sensors' positions (K, 3) metres from the reference point, and what the fit
    needs of them: ``pinv`` (6, 3K), per sensor left out ``loo`` (K, 6, 3K; zero columns
    for that sensor) with ``loo_ok`` where the others still give rank 6, and the condition
    number of G.

    What the sensors' noise does to the outputs (independent noise of rms σ on every axis
    of every sensor, in the table's units): ``gain`` (6) is each output's rms per unit of σ,
    the norm of its row of P (x, y, z: table units per table unit; rx, ry, rz: rad/s² per
    table unit, so a gain of 24 000 rad/s² per g is 24 rad/s² of noise at 1 mg);
    ``weight`` is the most a healthy sensor's residual can hold of its own noise: the
    largest eigenvalue of its 3 × 3 block of (I − G P), over the fit of all sensors and
    each fit with one left out (≤ 1; ``residual_need``)."""

    positions: np.ndarray
    scale: float
    pinv: np.ndarray
    loo: np.ndarray
    loo_ok: np.ndarray
    condition: float
    gain: np.ndarray
    weight: float


def design(positions: np.ndarray, scale: float) -> np.ndarray:
    """G (3K × 6): rows ``[I₃, −[r_k]× / scale]`` per sensor."""
    k = positions.shape[0]
    g = np.zeros((3 * k, 6))
    for m, (x, y, z) in enumerate(positions):
        g[3 * m:3 * m + 3, :3] = np.eye(3)
        g[3 * m:3 * m + 3, 3:] = -np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]]) / scale
    return g


def geometry_problem(positions: np.ndarray) -> str | None:
    """Why ``positions`` cannot give all six degrees of freedom, or None."""
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        return f"positions: expected (K, 3) metres, got shape {p.shape}"
    if not np.isfinite(p).all():
        return "positions: every coordinate must be finite"
    if p.shape[0] < 3:
        return f"{p.shape[0]} sensor(s): at least three, not on one line, give all six DOF"
    if np.linalg.matrix_rank(p - p[0], tol=1e-9) < 2:
        return "the sensors lie on one line: rotation about it cannot be seen"
    return None


def make_geometry(positions: np.ndarray, units: str = "m/s^2") -> Geometry:
    """The fit's matrices for sensors at ``positions`` (K, 3) metres; ``ValueError`` saying
    why a geometry cannot give the six DOF."""
    p = np.ascontiguousarray(positions, dtype=np.float64)
    why = geometry_problem(p)
    if why is not None:
        raise ValueError(why)
    scale = G0 if units == "g" else 1.0
    g = design(p, scale)
    k = p.shape[0]
    loo = np.zeros((k, 6, 3 * k))
    ok = np.zeros(k, dtype=np.bool_)
    for m in range(k):
        keep = [i for i in range(k) if i != m]
        if k - 1 >= 3 and geometry_problem(p[keep]) is None:
            cols = np.r_[tuple(slice(3 * i, 3 * i + 3) for i in keep)]
            loo[m][:, cols] = np.linalg.pinv(g[cols])
            ok[m] = True
    s = np.linalg.svd(g, compute_uv=False)
    pinv = np.linalg.pinv(g)
    weight = 0.0
    for m, fit in [(-1, pinv), *((m, loo[m]) for m in range(k) if ok[m])]:
        rest = np.eye(3 * k) - g @ fit  # the residual's map of the noise
        for j in range(k):
            if j != m:
                block = rest[3 * j:3 * j + 3, 3 * j:3 * j + 3]
                weight = max(weight, float(np.linalg.eigvalsh((block + block.T) / 2).max()))
    return Geometry(p, scale, pinv, loo, ok, float(s[0] / s[-1]),
                    np.linalg.norm(pinv, axis=1), min(weight, 1.0))


# -- what the sensors' noise does: the geometry's limit and the residual's ----------------------

#: the sensors' noise assumed where ``[rigid_body] noise`` is not given: 1 mg rms per axis
DEFAULT_NOISE_G = 0.001
#: the table's peak angular acceleration assumed where ``max_angular_accel`` is not given,
#: rad/s² (12° of rotation at 1 Hz is 8.3 rad/s²)
DEFAULT_MAX_ANGULAR = 10.0
#: the angular outputs' noise (rms) may be at most this share of the table's peak angular
#: acceleration: a long run reaches about 5× the rms (a Gaussian passes 5σ once in 1.7
#: million samples, every 7 minutes at 4096 Hz), so this keeps the worst error of rx, ry,
#: rz within a tenth of the motion they measure; beyond it they are noise, not motion
ANGULAR_NOISE_SHARE = 0.02
#: the peak a long run reaches, in rms (see above)
PEAK_RMS = 5.0
#: the chance, per sensor and sample, that a healthy sensor's residual passes the limit
#: ``residual_need`` gives (once in 10¹² samples: four sensors at 4096 Hz, once in 2 years)
FALSE_FLAG = 1e-12
FALSE_FLAG_SAID = "10^12"
_ANGULAR = ("rx", "ry", "rz")


def noise_of(noise: float | None, units: str) -> float:
    """The sensors' rms noise per axis in ``units``: ``noise`` as given, else 1 mg."""
    if noise is not None:
        return float(noise)
    return DEFAULT_NOISE_G * (1.0 if units == "g" else G0)


def _chi3_isf(p: float) -> float:
    """x with P(χ²₃ > x) = p: the survival function erfc(√(x/2)) + √(2x/π)·e^(−x/2),
    inverted by bisection (monotone; no SciPy on the daemon's path)."""
    def sf(x: float) -> float:
        return math.erfc(math.sqrt(x / 2)) + math.sqrt(2 * x / math.pi) * math.exp(-x / 2)

    lo, hi = 0.0, 400.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if sf(mid) > p else (lo, mid)
    return hi


#: the residual limit's multiple of σ·√weight (7.66 for 10⁻¹²)
NEED_SIGMAS = math.sqrt(_chi3_isf(FALSE_FLAG))


def residual_need(geo: Geometry, noise: float) -> float:
    """The residual limit a healthy sensor with ``noise`` (rms per axis, table units) passes
    at most once in ``1 / FALSE_FLAG`` samples: its residual is its noise through its block
    of (I − G P), |e|² ≤ weight · σ² χ²₃ (Gaussian noise)."""
    return NEED_SIGMAS * noise * math.sqrt(geo.weight)


def noise_held(geo: Geometry, limit: float) -> float:
    """The most noise (rms per axis, table units) a residual ``limit`` holds: what
    ``residual_need`` is ``limit`` for."""
    return limit / (NEED_SIGMAS * math.sqrt(max(geo.weight, 1e-300)))


def angular_noise(geo: Geometry, noise: float) -> np.ndarray:
    """rx, ry, rz's rms noise (rad/s²) at the sensors' ``noise`` (rms per axis, table units)."""
    return geo.gain[3:] * noise


def angular_noise_problem(geo: Geometry, noise: float, max_angular: float,
                          units: str, stated: bool = True) -> str | None:
    """Why the geometry's angular outputs would be noise rather than motion, or None: their
    rms at the sensors' ``noise`` above ``ANGULAR_NOISE_SHARE`` of the table's peak angular
    acceleration ``max_angular`` (rad/s²)."""
    sigma = angular_noise(geo, noise)
    worst = int(np.argmax(sigma))
    limit = ANGULAR_NOISE_SHARE * max_angular
    if sigma[worst] <= limit:
        return None
    name = _ANGULAR[worst]
    said = "" if stated else " (assumed: noise not given)"
    peak = PEAK_RMS * sigma[worst]
    return (f"the sensors' geometry makes the angular outputs noise: at noise = {noise:g} "
            f"{units} rms per axis{said}, {name} carries {sigma[worst]:.3g} rad/s² rms (the "
            f"fit's gain {geo.gain[3 + worst]:.3g} rad/s² per {units}; condition number "
            f"{geo.condition:.3g}), above {ANGULAR_NOISE_SHARE:.0%} of max_angular_accel = "
            f"{max_angular:g} rad/s² ({limit:.3g} rad/s²): a run reaches ~{PEAK_RMS:g}x the "
            f"rms, {peak:.3g} rad/s², {peak / max_angular:.0%} of the table's motion. Spread "
            "the sensors (nearly on one line, or too close together: the gain must fall "
            f"{sigma[worst] / limit:.3g}x), or give the sensors' "
            "[rigid_body] noise and the table's max_angular_accel if they are smaller / larger")


@nb.njit(cache=True, inline="always")
def _qmul_conj(a0, a1, a2, a3, b0, b1, b2, b3):
    """``a* ⊗ b`` (scalar-first)."""
    return (a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3,
            a0 * b1 - a1 * b0 - a2 * b3 + a3 * b2,
            a0 * b2 + a1 * b3 - a2 * b0 - a3 * b1,
            a0 * b3 - a1 * b2 + a2 * b1 - a3 * b0)


@nb.njit(cache=True, inline="always")
def _rate(a0, a1, a2, a3, b0, b1, b2, b3, dt):
    """Body angular velocity at the midpoint of unit quaternions ``a``, ``b``, Δt apart:
    ``2·log(a* ⊗ b) / Δt`` along the shorter arc.  For the small turns between samples
    ``atan(z) / z`` is its series (to z⁶: exact to rounding for z² < 1e-4)."""
    d0, d1, d2, d3 = _qmul_conj(a0, a1, a2, a3, b0, b1, b2, b3)
    if d0 < 0.0:
        d0, d1, d2, d3 = -d0, -d1, -d2, -d3
    v2 = d1 * d1 + d2 * d2 + d3 * d3
    if v2 < 1e-4 * d0 * d0:
        z2 = v2 / (d0 * d0)
        f = 2.0 / (d0 * dt) * (1.0 - z2 * (1.0 / 3.0 - z2 * (0.2 - z2 * (1.0 / 7.0))))
    else:
        v = math.sqrt(v2)
        f = 2.0 * math.atan2(v, d0) / (v * dt)
    return d1 * f, d2 * f, d3 * f


@nb.njit(cache=True)
def body_rates(q, valid, gap, dt, state, out):  # pragma: no cover - compiled
    """ω_b (N, 3) of the attitude ``q`` (N, 4) (see the module doc), ``valid`` / ``gap``
    per row; ``state`` (``STATE_SIZE``) carries across blocks the latest quaternion (0:4),
    the latest midpoint rate (4:7) and how many samples of history there are (7).  Rows
    whose ω cannot be had are NaN."""
    n = q.shape[0]
    p0, p1, p2, p3 = state[0], state[1], state[2], state[3]
    m0, m1, m2 = state[4], state[5], state[6]
    h = int(state[7])
    for i in range(n):
        if gap[i] or not valid[i]:
            h = 0
        if not valid[i]:
            out[i, 0] = out[i, 1] = out[i, 2] = np.nan
            continue
        c0, c1, c2, c3 = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
        if h >= 1:
            r0, r1, r2 = _rate(p0, p1, p2, p3, c0, c1, c2, c3, dt)  # midpoint i - ½
            if h >= 2:  # the two latest midpoints, extrapolated to i
                out[i, 0] = 1.5 * r0 - 0.5 * m0
                out[i, 1] = 1.5 * r1 - 0.5 * m1
                out[i, 2] = 1.5 * r2 - 0.5 * m2
            elif i + 1 < n and valid[i + 1] and not gap[i + 1]:  # around i: central
                s0, s1, s2 = _rate(c0, c1, c2, c3, q[i + 1, 0], q[i + 1, 1], q[i + 1, 2],
                                   q[i + 1, 3], dt)
                out[i, 0] = 0.5 * (r0 + s0)
                out[i, 1] = 0.5 * (r1 + s1)
                out[i, 2] = 0.5 * (r2 + s2)
            else:
                out[i, 0], out[i, 1], out[i, 2] = r0, r1, r2
            m0, m1, m2 = r0, r1, r2
        else:  # the first after a gap: from the samples after it, extrapolated back
            j = i + 1
            if j < n and valid[j] and not gap[j]:
                s0, s1, s2 = _rate(c0, c1, c2, c3, q[j, 0], q[j, 1], q[j, 2], q[j, 3], dt)
                if j + 1 < n and valid[j + 1] and not gap[j + 1]:
                    t0, t1, t2 = _rate(q[j, 0], q[j, 1], q[j, 2], q[j, 3], q[j + 1, 0],
                                       q[j + 1, 1], q[j + 1, 2], q[j + 1, 3], dt)
                    out[i, 0] = 1.5 * s0 - 0.5 * t0
                    out[i, 1] = 1.5 * s1 - 0.5 * t1
                    out[i, 2] = 1.5 * s2 - 0.5 * t2
                else:
                    out[i, 0], out[i, 1], out[i, 2] = s0, s1, s2
            else:
                out[i, 0] = out[i, 1] = out[i, 2] = np.nan
        p0, p1, p2, p3 = c0, c1, c2, c3
        h = min(h + 1, 2)
    state[0], state[1], state[2], state[3] = p0, p1, p2, p3
    state[4], state[5], state[6] = m0, m1, m2
    state[7] = h


@nb.njit(cache=True, inline="always")
def _fit(pmat, y, x):  # pragma: no cover - compiled
    for r in range(6):
        acc = 0.0
        for c in range(y.shape[0]):
            acc += pmat[r, c] * y[c]
        x[r] = acc


@nb.njit(cache=True, inline="always")
def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@nb.njit(cache=True, inline="always")
def world_row(m, u, b, w, gravity, dof, omega, i):  # pragma: no cover - compiled
    """Row ``i`` of ``dof`` (R u less gravity on z, R α) and ``omega`` (R ω_b): ``m`` the
    rotation matrix's 9 elements row by row, ``u``, ``b`` (α), ``w`` (ω_b) 3-tuples."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    dof[i, 0] = m00 * u[0] + m01 * u[1] + m02 * u[2]
    dof[i, 1] = m10 * u[0] + m11 * u[1] + m12 * u[2]
    dof[i, 2] = m20 * u[0] + m21 * u[1] + m22 * u[2] - gravity
    dof[i, 3] = m00 * b[0] + m01 * b[1] + m02 * b[2]
    dof[i, 4] = m10 * b[0] + m11 * b[1] + m12 * b[2]
    dof[i, 5] = m20 * b[0] + m21 * b[1] + m22 * b[2]
    omega[i, 0] = m00 * w[0] + m01 * w[1] + m02 * w[2]
    omega[i, 1] = m10 * w[0] + m11 * w[1] + m12 * w[2]
    omega[i, 2] = m20 * w[0] + m21 * w[1] + m22 * w[2]


@nb.njit(cache=True, inline="always")
def _misfit(y, x, pos, inv_s, j):  # pragma: no cover - compiled
    """``|y_j − G_j x|``: sensor j's part of the fit's error."""
    ax, ay, az = _cross(x[3], x[4], x[5], pos[j, 0], pos[j, 1], pos[j, 2])
    e0 = y[3 * j] - x[0] - ax * inv_s
    e1 = y[3 * j + 1] - x[1] - ay * inv_s
    e2 = y[3 * j + 2] - x[2] - az * inv_s
    return math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)


@nb.njit(cache=True, nogil=True)
def rigid_rows(q, accel, mount, omega_b, pos, pinv, loo, loo_ok, inv_s, gravity, limit,
               hold, held, dof, omega, lever, residual, inconsistent, y, x,
               counts):  # pragma: no cover - compiled
    """The fit and its outputs for every row of ``q`` (N, 4) body → world, ``accel``
    (N, K, 3) readings, ``mount`` (K, 3, 3) sensor → table, ``omega_b`` (N, 3) rad/s;
    scratch ``y`` (3K), ``x`` (6); ``held`` (K, int64) the samples each sensor stays flagged
    for (carried across blocks; ``hold`` when isolated); ``counts`` (K) adds the samples
    each sensor was flagged in.  Returns the number of samples with a sensor flagged."""
    n, k = accel.shape[0], accel.shape[1]
    mounted = False
    for m in range(k):
        for a in range(3):
            for b in range(3):
                mounted = mounted or mount[m, a, b] != (1.0 if a == b else 0.0)
    flagged = 0
    for i in range(n):
        w0, w1, w2 = omega_b[i, 0], omega_b[i, 1], omega_b[i, 2]
        ww = w0 * w0 + w1 * w1 + w2 * w2
        missing = 0
        gone = -1
        for m in range(k):  # table-frame readings less the centripetal terms
            f0 = np.float64(accel[i, m, 0])
            f1 = np.float64(accel[i, m, 1])
            f2 = np.float64(accel[i, m, 2])
            if mounted:
                f0, f1, f2 = (mount[m, 0, 0] * f0 + mount[m, 0, 1] * f1 + mount[m, 0, 2] * f2,
                              mount[m, 1, 0] * f0 + mount[m, 1, 1] * f1 + mount[m, 1, 2] * f2,
                              mount[m, 2, 0] * f0 + mount[m, 2, 1] * f1 + mount[m, 2, 2] * f2)
            # ω × (ω × r) / s = ω (ω·r') − r' |ω|², r' = r / s
            p0, p1, p2 = pos[m, 0] * inv_s, pos[m, 1] * inv_s, pos[m, 2] * inv_s
            dot = w0 * p0 + w1 * p1 + w2 * p2
            y0 = f0 - (w0 * dot - p0 * ww)
            y1 = f1 - (w1 * dot - p1 * ww)
            y2 = f2 - (w2 * dot - p2 * ww)
            if (y0 + y1 + y2) - (y0 + y1 + y2) != 0.0:  # NaN or Inf somewhere in it
                missing += 1
                gone = m
                y0 = y1 = y2 = 0.0  # its columns are not used
            y[3 * m], y[3 * m + 1], y[3 * m + 2] = y0, y1, y2
        q0, q1, q2, q3 = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
        usable = (math.isfinite(w0) and math.isfinite(q0) and math.isfinite(q1)
                  and math.isfinite(q2) and math.isfinite(q3)
                  and (missing == 0 or (missing == 1 and loo_ok[gone])))
        if not usable:
            for c in range(6):
                dof[i, c] = np.nan
            for a in range(3):
                omega[i, a] = np.nan
            for m in range(k):
                residual[i, m] = np.nan
                for a in range(3):
                    lever[i, m, a] = np.nan
            inconsistent[i] = 0
            continue
        _fit(pinv if missing == 0 else loo[gone], y, x)
        worst = 0.0
        for m in range(k):
            e = np.nan if m == gone else _misfit(y, x, pos, inv_s, m)
            residual[i, m] = e
            if m != gone and e > worst:
                worst = e
        mask = np.uint64(0)
        if worst > limit:
            culprit = -1
            best = second = np.inf
            for m in range(k):  # the one whose leaving out makes the others consistent
                if m == gone or not loo_ok[m] or missing:
                    continue
                _fit(loo[m], y, x)
                rest = 0.0
                for j in range(k):
                    if j != m:
                        rest = max(rest, _misfit(y, x, pos, inv_s, j))
                if rest < best:
                    best, second, culprit = rest, best, m
                elif rest < second:
                    second = rest
            if not (best <= limit and best < 0.5 * second):
                culprit = -1  # nobody, or not one more than another: not placed
            if culprit >= 0:
                held[culprit] = hold
            else:
                known = False
                for m in range(k):
                    known = known or held[m] > 0
                if not known:  # nobody to blame: every sensor beyond the limit, this sample
                    for m in range(k):
                        if residual[i, m] > limit:
                            mask |= np.uint64(1) << np.uint64(m)
            _fit(pinv if missing == 0 else loo[gone], y, x)  # the fit the outputs use
        for m in range(k):
            if held[m] > 0:
                mask |= np.uint64(1) << np.uint64(m)
                held[m] -= 1
        if mask:
            flagged += 1
            for m in range(k):
                if mask & (np.uint64(1) << np.uint64(m)):
                    counts[m] += 1
        inconsistent[i] = mask
        mat = rotation_matrix(q0, q1, q2, q3, False)
        m00, m01, m02, m10, m11, m12, m20, m21, m22 = mat
        b0, b1, b2 = x[3], x[4], x[5]
        world_row(mat, (x[0], x[1], x[2]), (b0, b1, b2), (w0, w1, w2), gravity, dof, omega, i)
        for m in range(k):
            if m == gone:
                for a in range(3):
                    lever[i, m, a] = np.nan
                continue
            t0, t1, t2 = _cross(b0, b1, b2, pos[m, 0], pos[m, 1], pos[m, 2])
            p0 = y[3 * m] - t0 * inv_s
            p1 = y[3 * m + 1] - t1 * inv_s
            p2 = y[3 * m + 2] - t2 * inv_s
            lever[i, m, 0] = m00 * p0 + m01 * p1 + m02 * p2
            lever[i, m, 1] = m10 * p0 + m11 * p1 + m12 * p2
            lever[i, m, 2] = m20 * p0 + m21 * p1 + m22 * p2 - gravity
    return flagged


@nb.njit(cache=True, nogil=True)
def attitude_quats(angles, e, gx, gy, gz, out, n):  # pragma: no cover - compiled
    """``out[:n]`` the scalar-first quaternions of ``angles[:n]`` (radians) for the order's
    signs (the corrector's rotation, body → world)."""
    for i in range(n):
        w, x, y, z = euler_quat(angles[i, 0], angles[i, 1], angles[i, 2], e, gx, gy, gz)
        out[i, 0] = w
        out[i, 1] = x
        out[i, 2] = y
        out[i, 3] = z


def mount_matrices(mount: np.ndarray | None, k: int) -> np.ndarray:
    """(K, 3, 3) sensor → table rotations of (K, 4) scalar-first unit quaternions (identity
    for None)."""
    out = np.tile(np.eye(3), (k, 1, 1))
    if mount is not None:
        for m in range(k):
            out[m] = np.array(rotation_matrix(*map(float, mount[m]), False)).reshape(3, 3)
    return out


def default_limit(units: str) -> float:
    """The residual beyond which a sensor is inconsistent: 0.02 g, in ``units``."""
    return 0.02 if units == "g" else 0.02 * G0


def stage_limit(geo: Geometry, units: str, limit: float | None,
                   noise: float | None) -> float:
    """The limit the stage uses: ``limit`` when given, else 0.02 g or, for noisier sensors,
    ``residual_need`` at their ``noise`` (so a healthy sensor is not flagged)."""
    if limit is not None:
        return float(limit)
    return max(default_limit(units), residual_need(geo, noise_of(noise, units)))


@dataclass
class RigidBody:
    """What ``rigid_body`` returns (the module doc defines each)."""

    dof: np.ndarray  #: (N, 6): x, y, z (table units), rx, ry, rz (rad/s²), world frame
    omega: np.ndarray  #: (N, 3) rad/s, world frame
    lever: np.ndarray  #: (N, K, 3) table units, world frame
    residual: np.ndarray  #: (N, K) table units
    inconsistent: np.ndarray  #: (N,) uint64: bit k for sensor k beyond the limit


def rigid_body(vectors: object, angles: object, positions: object, order: str = "body",
               rate_hz: float | None = None, omega: object | None = None,
               gravity: float = 0.0, units: str = "m/s^2", mount: object | None = None,
               residual_limit: float | None = None, hold_samples: int = 0,
               noise: float | None = None) -> RigidBody:
    """The table's 6-DOF motion from K triaxials at known positions (the module doc).

    Parameters
    ----------
    vectors : (N, K, 3) body-frame readings (specific force), in ``units``
    angles : (N, 3) (roll, pitch, yaw) radians, the conventions of ``quatd.correct``
    positions : (K, 3) metres, each sensor from the reference point, table (body) frame
    order : as ``quatd.correct``
    rate_hz : the sample rate (ω from the attitude track); not needed with ``omega``
    omega : (N, 3) measured body-frame angular velocity, rad/s, optional
    gravity : subtracted from the z of ``dof`` and ``lever`` (as ``[table] gravity``)
    units : ``"m/s^2"`` or ``"g"`` (then the lever-arm terms are divided by 9.80665)
    mount : (K, 4) scalar-first sensor → table quaternions, optional
    residual_limit : beyond it a sensor is inconsistent (default 0.02 g, or more for
        sensors noisier than it holds: ``stage_limit``)
    hold_samples : a sensor found inconsistent stays flagged this many samples after
    noise : the sensors' noise, rms per axis, in ``units`` (default 1 mg), for the default
        residual limit (as ``[rigid_body] noise``)
    """
    from quatd.rotation.conventions import normalize_mount, parse_order

    if units not in ("m/s^2", "g"):
        raise ValueError(f"units: expected 'm/s^2' or 'g', got {units!r}")
    v = np.asarray(vectors, dtype=np.float64)
    a = np.asarray(angles, dtype=np.float64)
    if v.ndim != 3 or v.shape[2] != 3:
        raise ValueError(f"vectors: expected shape (N, K, 3), got {v.shape}")
    n, k = v.shape[0], v.shape[1]
    if a.shape != (n, 3):
        raise ValueError(f"angles: expected shape ({n}, 3) to match vectors, got {a.shape}")
    geo = make_geometry(np.asarray(positions, dtype=np.float64).reshape(-1, 3)
                        if np.size(positions) else np.zeros((0, 3)), units)
    if geo.positions.shape[0] != k:
        raise ValueError(f"positions: expected ({k}, 3) (one per sensor), got "
                         f"{geo.positions.shape}")
    signs = parse_order(order)
    q = np.empty((n, 4))
    attitude_quats(np.ascontiguousarray(a), *signs, q, n)
    if omega is None:
        if rate_hz is None or not rate_hz > 0:
            raise ValueError("rate_hz: give the sample rate (or omega, measured)")
        wb = np.empty((n, 3))
        body_rates(q, np.isfinite(q).all(axis=1), np.zeros(n, dtype=np.bool_),
                   1.0 / float(rate_hz), np.zeros(STATE_SIZE), wb)
    else:
        wb = np.ascontiguousarray(omega, dtype=np.float64)
        if wb.shape != (n, 3):
            raise ValueError(f"omega: expected shape ({n}, 3), got {wb.shape}")
    mm = mount_matrices(None if mount is None else normalize_mount(mount, k), k)
    limit = stage_limit(geo, units, residual_limit, noise)
    res = RigidBody(np.empty((n, 6)), np.empty((n, 3)), np.empty((n, k, 3)), np.empty((n, k)),
                    np.zeros(n, dtype=np.uint64))
    rigid_rows(q, np.ascontiguousarray(v), mm, wb, geo.positions, geo.pinv, geo.loo,
               geo.loo_ok, 1.0 / geo.scale, float(gravity), limit, int(hold_samples),
               np.zeros(k, dtype=np.int64), res.dof, res.omega, res.lever, res.residual,
               res.inconsistent, np.empty(3 * k), np.empty(6), np.zeros(k, dtype=np.int64))
    return res


@nb.njit(cache=True, nogil=True)
def rigid_block(att, use_quat, accel, status, n, e, gx, gy, gz, skip_bits, gap_bit, flag_bit,
                dt, state, q, valid, gap, omega_b, mount, pos, pinv, loo, loo_ok, inv_s,
                gravity, limit, hold, held, dof, omega, lever, residual, inconsistent, y, x,
                counts):  # pragma: no cover - compiled
    """A block's first ``n`` rows (the pipeline's stage, in one call): the attitude ``att``
    as angles (N, 3) or, with ``use_quat``, quaternions (N, 4); rows whose status has any
    of ``skip_bits`` (no attitude of their own) restart ω and get NaN; ``gap_bit`` restarts
    ω; ``flag_bit`` is ORed into the status of a row with a sensor flagged.  Scratch:
    ``q`` (N, 4), ``valid`` / ``gap`` (N,) bool, ``omega_b`` (N, 3).  Returns the rows
    flagged."""
    for i in range(n):
        if use_quat:
            for a in range(4):
                q[i, a] = att[i, a]
        else:
            w_, x_, y_, z_ = euler_quat(att[i, 0], att[i, 1], att[i, 2], e, gx, gy, gz)
            q[i, 0], q[i, 1], q[i, 2], q[i, 3] = w_, x_, y_, z_
        st = status[i]
        valid[i] = (st & skip_bits) == 0 and math.isfinite(q[i, 0]) and math.isfinite(
            q[i, 1]) and math.isfinite(q[i, 2]) and math.isfinite(q[i, 3])
        gap[i] = (st & gap_bit) != 0
    body_rates(q[:n], valid[:n], gap[:n], dt, state, omega_b[:n])
    flagged = rigid_rows(q[:n], accel[:n], mount, omega_b[:n], pos, pinv, loo, loo_ok, inv_s,
                         gravity, limit, hold, held, dof[:n], omega[:n], lever[:n],
                         residual[:n], inconsistent[:n], y, x, counts)
    for i in range(n):
        if inconsistent[i]:
            status[i] |= flag_bit
    return flagged
