"""Numba kernels: the article's Euler→quaternion construction and Eq. 13 / 15 rotation.

Conventions (see ``quatd.rotation.conventions`` for the full statement):

* angles are rows ``(roll α about x, pitch β about y, yaw γ about z)`` in radians;
* quaternions are scalar-first ``(q1, q2, q3, q4) = (w, x, y, z)``;
* an order ``"abc"`` means ``Q = Q_a(θ_a) · Q_b(θ_b) · Q_c(θ_c)``, each axis with its own
  angle (``xyz`` is the article's Eq. 9, ``zyx`` its Eq. 11); the kernels receive it as four
  signs ``(e, σx, σy, σz)`` derived below, so no order costs a branch.

Everything here is pure: arrays in, arrays out, no allocation, no Python objects.  Arithmetic
is always float64; float32 inputs are widened on load and rounded on store.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

#: Status bit the block kernel ORs into a sample whose input was NaN or Inf.
#: Kept equal to ``quatd.stream.status.Status.INVALID_INPUT`` (asserted in the tests).
INVALID_BIT = np.uint16(1 << 4)
#: Status bit of a sample to publish uncorrected (``quatd.stream.status.Status.PASSTHROUGH``,
#: asserted in the tests); honoured only with the plan's ``PLAN_PASSTHROUGH`` flag.
PASSTHROUGH_BIT = np.uint16(1 << 5)

# --- sincos ------------------------------------------------------------------------------
# Cody–Waite reduction by π/2 (fdlibm's 33-bit splits, so q·P1 and q·P2 are exact for
# |q| < 2**20) followed by fdlibm's minimax kernels on [-π/4, π/4].  Accurate to ~1 ulp, no
# table, no data-dependent branch in the common path.  It must be compiled *without*
# fastmath's ``reassoc``: the rounding trick and the reduction rely on IEEE evaluation order.
_TWO_OVER_PI = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e00
_PIO2_2 = 6.07710050630396597660e-11
_PIO2_3 = 2.02226624871116645580e-21
_SHIFTER = 6755399441055744.0  # 1.5 * 2**52: adding and subtracting it rounds to an integer
_REDUCE_LIMIT = 1.0e6  # beyond this |x| the 3-term reduction loses bits: use libm
#: fastmath flags of the polynomial: FMA contraction only (never ``reassoc``).
_FM = {"contract"}

_S1 = -1.66666666666666324348e-01
_S2 = 8.33333333332248946124e-03
_S3 = -1.98412698298579493134e-04
_S4 = 2.75573137070700676789e-06
_S5 = -2.50507602534068634195e-08
_S6 = 1.58969099521155010221e-10

_C1 = 4.16666666666666019037e-02
_C2 = -1.38888888888741095749e-03
_C3 = 2.48015872894767294178e-05
_C4 = -2.75573143513906633035e-07
_C5 = 2.08757232129817482790e-09
_C6 = -1.13596475577881948265e-11


@nb.njit(cache=True, fastmath=_FM)
def sincos_poly(x: float) -> tuple[float, float]:
    """Branch-free ``(sin x, cos x)`` for finite ``|x| <= 1e6`` radians (float64, ~1 ulp).

    NaN or ±Inf in gives NaN out.  Beyond 1e6 the reduction loses bits: use ``sincos``.
    """
    qf = (x * _TWO_OVER_PI + _SHIFTER) - _SHIFTER
    r = ((x - qf * _PIO2_1) - qf * _PIO2_2) - qf * _PIO2_3
    z = r * r
    s = r + r * z * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
    c = 1.0 - 0.5 * z + z * z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6)))))
    # quadrant qf mod 4 in {0, 1, 2, 3}, kept in floating point: AVX2 has no packed
    # double → int64 conversion, and an integer here would stop the loop vectorising.
    quad = qf - 4.0 * np.floor(qf * 0.25)
    swap = quad == 1.0 or quad == 3.0
    sn = c if swap else s
    cs = s if swap else c
    sn = -sn if quad >= 2.0 else sn
    cs = -cs if (quad == 1.0 or quad == 2.0) else cs
    return sn, cs


@nb.njit(cache=True, inline="always")
def sincos(x: float) -> tuple[float, float]:
    """``(sin x, cos x)`` for any float64 ``x``: the polynomial, or libm beyond 1e6 rad."""
    if abs(x) > _REDUCE_LIMIT:
        return math.sin(x), math.cos(x)
    return sincos_poly(x)


# --- quaternion construction -------------------------------------------------------------
#
# For a permutation (i, j, k) of the axes with parity e (+1 for xyz, yzx, zxy; -1 otherwise)
# the product of three elementary quaternions (article Eq. 7) expands, with
# c_a = cos(θ_a/2) and s_a = sin(θ_a/2), to
#
#     w   = c_i c_j c_k - e s_i s_j s_k
#     v_i = s_i c_j c_k + e c_i s_j s_k
#     v_j = c_i s_j c_k - e s_i c_j s_k
#     v_k = c_i c_j s_k + e s_i s_j c_k
#
# (Eq. 9 for xyz, Eq. 11 for zyx).  Written per axis instead of per position, every order is
# the same four lines with three signs: σ_a = +e when axis a is first or last in the order,
# -e when it is in the middle:
#
#     w = cx cy cz - e  sx sy sz        y = cx sy cz + σy sx cy sz
#     x = sx cy cz + σx cx sy sz        z = cx cy sz + σz sx sy cz
#
# so the kernels take (e, σx, σy, σz) and have no order-dependent branch or index at all.


@nb.njit(cache=True, inline="always")
def compose(sx, cx, sy, cy, sz, cz, e, gx, gy, gz):
    """Scalar-first quaternion from the half-angle sines/cosines and the order's signs."""
    return (
        cx * cy * cz - e * sx * sy * sz,
        sx * cy * cz + gx * cx * sy * sz,
        cx * sy * cz + gy * sx * cy * sz,
        cx * cy * sz + gz * sx * sy * cz,
    )


@nb.njit(cache=True)
def euler_quat(roll: float, pitch: float, yaw: float, e: float, gx: float, gy: float,
               gz: float) -> tuple[float, float, float, float]:
    """Scalar-first quaternion of (roll, pitch, yaw) radians for the order's signs.

    Any float64 angle is accepted (libm takes over beyond 1e6 rad of half angle).
    """
    sx, cx = sincos(0.5 * roll)
    sy, cy = sincos(0.5 * pitch)
    sz, cz = sincos(0.5 * yaw)
    return compose(sx, cx, sy, cy, sz, cz, e, gx, gy, gz)


@nb.njit(cache=True, nogil=True)
def quat_from_euler(angles, e, gx, gy, gz, out):  # pragma: no cover - compiled
    """Fill ``out`` (M, 4) with the scalar-first quaternion of each row of ``angles`` (M, 3)."""
    for n in range(angles.shape[0]):
        w, x, y, z = euler_quat(np.float64(angles[n, 0]), np.float64(angles[n, 1]),
                                np.float64(angles[n, 2]), e, gx, gy, gz)
        out[n, 0] = w
        out[n, 1] = x
        out[n, 2] = y
        out[n, 3] = z


@nb.njit(cache=True, inline="always")
def rotation_matrix(q1: float, q2: float, q3: float, q4: float, conjugate: bool):
    """The nine coefficients of the article's Eq. 13 (Eq. 15 has the same form in p1..p4).

    ``q`` must be a unit quaternion: the diagonal uses ``2(q1² + qi²) - 1``, which holds
    only for |q| = 1.  With ``conjugate`` the matrix of ``q*`` (the transpose) is returned.
    Row-major: ``(m00, m01, m02, m10, m11, m12, m20, m21, m22)``.
    """
    if conjugate:
        q2 = -q2
        q3 = -q3
        q4 = -q4
    return (
        2.0 * (q1 * q1 + q2 * q2) - 1.0,
        2.0 * (q2 * q3 - q1 * q4),
        2.0 * (q2 * q4 + q1 * q3),
        2.0 * (q2 * q3 + q1 * q4),
        2.0 * (q1 * q1 + q3 * q3) - 1.0,
        2.0 * (q3 * q4 - q1 * q2),
        2.0 * (q2 * q4 - q1 * q3),
        2.0 * (q3 * q4 + q1 * q2),
        2.0 * (q1 * q1 + q4 * q4) - 1.0,
    )


# --- the block kernels -------------------------------------------------------------------
#
# A block is processed in chunks of at most C samples (C = scratch capacity) in four passes.
# Each pass is handed the chunk's own views (its rows of the block's arrays), and the scratch
# runs of a chunk of c samples are laid out back to back with stride c, so every pass is a
# flat loop over contiguous memory that LLVM vectorises where it can, and nothing is
# allocated:
#
#   1. half angles, transposed row by row into one run per axis (structure of arrays),
#      noting whether every half angle is within ±0.785 rad (then no reduction is needed)
#      or any is beyond 1e6 rad (then libm redoes those);
#   2. sin and cos of all 3c half angles in one loop (the polynomial above);
#   3. per sample, the quaternion (Eq. 9 / 11 generalised by the order's signs) and the
#      nine coefficients of its Eq. 13 / 15 matrix, again one run per coefficient;
#   4. per sample and sensor, ``out = M · (A_m · v) - g ẑ`` (A_m the mounting matrix), and
#      one flat pass over the chunk's inputs that checks every value against its limit;
#      only a chunk that fails it is revisited sample by sample to flag and blank the bad
#      sensors, so a bad value never reaches another sample or sensor.
#
# The scalars and mounting matrices a kernel needs come in one float64 ``plan`` array
# (``make_plan``): numba's dispatch costs per argument, and a block's budget is small.
# Each pass gets its chunk's own views (start 0), not the block and an offset, and reads
# the coefficient runs through slices (not ``c[k * cap + t]``, whose index LLVM cannot
# prove non-negative): both compile to tighter loops (per-pass figures: BENCHMARKS.md).

#: float64 elements of kernel scratch per sample of a chunk: 3 half angles, 3 sines,
#: 3 cosines and the 9 matrix coefficients.
SCRATCH_PER_SAMPLE = 18
#: samples per chunk the callers size their scratch for (18 · 8 · 256 B = 36 KB: the
#: passes of a chunk stay in the L1 / L2 cache)
CHUNK = 256
#: plan slots: the order's signs (e, σx, σy, σz), then flags and limits
PLAN_E, PLAN_GX, PLAN_GY, PLAN_GZ = 0, 1, 2, 3
PLAN_INVERSE = 4  # 1.0: world → body with the conjugate quaternion
PLAN_MOUNT = 5  # 1.0: 9 coefficients per sensor of its mounting matrix follow the header
PLAN_GRAVITY = 6  # subtracted from the output z component (acceleration units)
PLAN_ACCEL_LIMIT = 7  # a reading beyond ± this is invalid (capped at VALUE_CAP)
PLAN_ANGLE_LIMIT = 8  # an angle beyond ± this (radians) is invalid (capped at VALUE_CAP)
PLAN_PASSTHROUGH = 9  # 1.0: rows with PASSTHROUGH_BIT in their status get the raw input
PLAN_HEADER = 10
#: the largest magnitude any input may have: bounds every output, so checking the inputs
#: alone guarantees a finite result (no accelerometer reads 1e300 of anything)
VALUE_CAP = 1e300
_NO_REDUCTION = 0.785  # |half angle| below π/4: the reduction is the identity


def make_plan(signs: tuple[float, float, float, float], sensors: int,
              mount: np.ndarray | None = None, inverse: bool = False, gravity: float = 0.0,
              accel_limit: float = np.inf, angle_limit: float = np.inf,
              passthrough: bool = False) -> np.ndarray:
    """The ``plan`` array of the block kernels (see ``PLAN_*``).

    ``signs`` are the order's ``(e, σx, σy, σz)`` (``quatd.rotation.conventions.ORDERS``);
    ``mount`` is
    (K, 4) scalar-first unit quaternions (sensor → table axes) or None.  Limits are capped
    at ``VALUE_CAP``; pass ``np.inf`` for "no limit".
    """
    plan = np.zeros(PLAN_HEADER + (9 * sensors if mount is not None else 0))
    plan[:4] = signs
    plan[PLAN_INVERSE] = float(bool(inverse))
    plan[PLAN_GRAVITY] = gravity
    plan[PLAN_ACCEL_LIMIT] = min(float(accel_limit), VALUE_CAP)
    plan[PLAN_ANGLE_LIMIT] = min(float(angle_limit), VALUE_CAP)
    plan[PLAN_PASSTHROUGH] = float(bool(passthrough))
    if mount is not None:
        plan[PLAN_MOUNT] = 1.0
        for m in range(sensors):
            # the inverse applies the mounting rotation last, transposed
            plan[PLAN_HEADER + 9 * m:PLAN_HEADER + 9 * m + 9] = rotation_matrix(
                mount[m, 0], mount[m, 1], mount[m, 2], mount[m, 3], bool(inverse))
    return plan


@nb.njit(cache=True, fastmath=_FM)
def _sincos_chunk(angles, ws):  # pragma: no cover - compiled
    """Passes 1 and 2 for a chunk of c = ``angles.shape[0]`` samples: ``ws[0:3c]`` half
    angles, ``[3c:6c]`` sines, ``[6c:9c]`` cosines, one run of c per axis (x, y, z)."""
    count = angles.shape[0]
    hx, hy, hz = ws[0:count], ws[count:2 * count], ws[2 * count:3 * count]
    small = True
    big = False
    for t in range(count):  # row by row: LLVM vectorises the three-way de-interleave
        x = 0.5 * np.float64(angles[t, 0])
        y = 0.5 * np.float64(angles[t, 1])
        z = 0.5 * np.float64(angles[t, 2])
        hx[t] = x
        hy[t] = y
        hz[t] = z
        # a NaN may be dropped by max: harmless, the polynomial turns it into NaN anyway
        # and the check pass flags the sample
        m = max(abs(x), max(abs(y), abs(z)))
        small = small & (m <= _NO_REDUCTION)
        big = big | (m > _REDUCE_LIMIT)
    h = ws[0:3 * count]
    sn = ws[3 * count:6 * count]
    cs = ws[6 * count:9 * count]
    if small:  # the common case: sincos_poly with q = 0, bit for bit
        for t in range(3 * count):
            r = h[t]
            z = r * r
            sn[t] = r + r * z * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (
                _S5 + z * _S6)))))
            cs[t] = 1.0 - 0.5 * z + z * z * (_C1 + z * (_C2 + z * (_C3 + z * (
                _C4 + z * (_C5 + z * _C6)))))
    else:
        for t in range(3 * count):
            s, c = sincos_poly(h[t])
            sn[t] = s
            cs[t] = c
    if big:
        for t in range(3 * count):
            if abs(h[t]) > _REDUCE_LIMIT:
                s, c = sincos(h[t])
                sn[t] = s
                cs[t] = c


@nb.njit(cache=True, inline="always")
def _coefficient_runs(count, ws):
    """The nine coefficient runs ``ws[(9 + i)·c:][:c]``, i = 0..8 row-major (separate
    slices: LLVM vectorises the loops that fill them only when each has its own base, and
    indexes them without the negative-index fix-up ``ws[k·c + t]`` would cost)."""
    return (ws[9 * count:10 * count], ws[10 * count:11 * count],
            ws[11 * count:12 * count], ws[12 * count:13 * count],
            ws[13 * count:14 * count], ws[14 * count:15 * count],
            ws[15 * count:16 * count], ws[16 * count:17 * count],
            ws[17 * count:18 * count])


@nb.njit(cache=True, fastmath=_FM)
def _matrices_from_euler(count, ws, plan):  # pragma: no cover - compiled
    """Pass 3 from the sines and cosines of pass 2: coefficients into ``ws[9c:18c]`` (of
    the conjugate quaternion, i.e. the transpose, for the inverse)."""
    e, gx, gy, gz = plan[PLAN_E], plan[PLAN_GX], plan[PLAN_GY], plan[PLAN_GZ]
    conj = -1.0 if plan[PLAN_INVERSE] != 0.0 else 1.0
    sx, sy, sz = ws[3 * count:4 * count], ws[4 * count:5 * count], ws[5 * count:6 * count]
    cx, cy, cz = ws[6 * count:7 * count], ws[7 * count:8 * count], ws[8 * count:9 * count]
    c0, c1, c2, c3, c4, c5, c6, c7, c8 = _coefficient_runs(count, ws)
    for t in range(count):
        w, x, y, z = compose(sx[t], cx[t], sy[t], cy[t], sz[t], cz[t], e, gx, gy, gz)
        x, y, z = conj * x, conj * y, conj * z
        c0[t], c1[t], c2[t], c3[t], c4[t], c5[t], c6[t], c7[t], c8[t] = rotation_matrix(
            w, x, y, z, False)


@nb.njit(cache=True, fastmath=_FM)
def _matrices_from_quat(quat, ws, plan):  # pragma: no cover - compiled
    """Pass 3 for a chunk's attitude given as unit quaternions ``quat`` (c, 4),
    scalar-first."""
    conj = -1.0 if plan[PLAN_INVERSE] != 0.0 else 1.0
    c0, c1, c2, c3, c4, c5, c6, c7, c8 = _coefficient_runs(quat.shape[0], ws)
    for t in range(quat.shape[0]):
        c0[t], c1[t], c2[t], c3[t], c4[t], c5[t], c6[t], c7[t], c8[t] = rotation_matrix(
            quat[t, 0], conj * quat[t, 1], conj * quat[t, 2], conj * quat[t, 3], False)


@nb.njit(cache=True, inline="always")
def _matrix_at(runs, t):
    """Sample ``t``'s nine coefficients (row-major) from ``_coefficient_runs``."""
    c0, c1, c2, c3, c4, c5, c6, c7, c8 = runs
    return c0[t], c1[t], c2[t], c3[t], c4[t], c5[t], c6[t], c7[t], c8[t]


@nb.njit(cache=True, inline="always")
def _nine(a, b):
    """``a[b:b + 9]`` as a 9-tuple (a mounting matrix of the plan, row-major)."""
    return a[b], a[b + 1], a[b + 2], a[b + 3], a[b + 4], a[b + 5], a[b + 6], a[b + 7], a[b + 8]


@nb.njit(cache=True, inline="always", fastmath=_FM)
def _times(m, v):
    """``M · v`` for the row-major 3 × 3 ``M`` given as a 9-tuple, ``v`` a 3-tuple."""
    return (m[0] * v[0] + m[1] * v[1] + m[2] * v[2],
            m[3] * v[0] + m[4] * v[1] + m[5] * v[2],
            m[6] * v[0] + m[7] * v[1] + m[8] * v[2])


@nb.njit(cache=True, fastmath=_FM)
def _rotate_plain(accel, out, ws, grav):  # pragma: no cover - compiled
    """Pass 4 without mounting rotation: ``out = M · v - g ẑ`` for a chunk."""
    runs = _coefficient_runs(accel.shape[0], ws)
    for t in range(accel.shape[0]):
        mt = _matrix_at(runs, t)
        a = accel[t]
        o = out[t]
        for m in range(accel.shape[1]):
            o1, o2, o3 = _times(mt, (np.float64(a[m, 0]), np.float64(a[m, 1]),
                                     np.float64(a[m, 2])))
            o[m, 0] = o1
            o[m, 1] = o2
            o[m, 2] = o3 - grav


@nb.njit(cache=True, fastmath=_FM)
def _rotate_mounted(accel, out, ws, plan):  # pragma: no cover - compiled
    """Pass 4 with the plan's mounting matrices: ``out = M · (A_m · v) - g ẑ``
    (inverse: ``A_mᵀ · (Mᵀ · v) - g ẑ``) for a chunk.  (The mounting matrices are one
    slice taken outside the loops: a slice per sensor inside them cost 5× the pass.)"""
    grav = plan[PLAN_GRAVITY]
    inverse = plan[PLAN_INVERSE] != 0.0
    mounts = plan[PLAN_HEADER:PLAN_HEADER + 9 * accel.shape[1]]
    runs = _coefficient_runs(accel.shape[0], ws)
    for t in range(accel.shape[0]):
        mt = _matrix_at(runs, t)
        a = accel[t]
        o = out[t]
        for m in range(accel.shape[1]):
            v = (np.float64(a[m, 0]), np.float64(a[m, 1]), np.float64(a[m, 2]))
            if inverse:
                o1, o2, o3 = _times(_nine(mounts, 9 * m), _times(mt, v))
            else:
                o1, o2, o3 = _times(mt, _times(_nine(mounts, 9 * m), v))
            o[m, 0] = o1
            o[m, 1] = o2
            o[m, 2] = o3 - grav


@nb.njit(cache=True, fastmath=_FM)
def _rotate_chunk(accel, out, ws, plan):  # pragma: no cover - compiled
    """Pass 4 for a chunk (its rows of ``accel`` and ``out``, coefficients in ``ws``)."""
    if plan[PLAN_MOUNT] == 0.0:
        _rotate_plain(accel, out, ws, plan[PLAN_GRAVITY])
    else:
        _rotate_mounted(accel, out, ws, plan)


@nb.njit(cache=True, fastmath=_FM)
def _within(values, limit):  # pragma: no cover - compiled
    """True if every element of the flat ``values`` is within ``±limit`` (NaN is not)."""
    bad = 0
    for i in range(values.shape[0]):  # a count vectorises into fewer operations than `and`
        bad += not (abs(values[i]) <= limit)
    return bad == 0


@nb.njit(cache=True, fastmath=_FM)
def _flag_chunk(attitude, accel, out, status, att_limit, acc_limit):  # pragma: no cover
    """Blank (NaN) and flag the sensors of a chunk that failed the flat check: a sensor
    with a reading beyond ``acc_limit``, or every sensor of a sample whose attitude row
    has a value beyond ``att_limit``.  Returns the number of samples flagged."""
    bad = 0
    for s in range(accel.shape[0]):
        att_bad = False
        for j in range(attitude.shape[1]):
            att_bad = att_bad or not abs(attitude[s, j]) <= att_limit
        flagged = False
        for m in range(accel.shape[1]):
            if (att_bad or not (abs(accel[s, m, 0]) <= acc_limit
                                and abs(accel[s, m, 1]) <= acc_limit
                                and abs(accel[s, m, 2]) <= acc_limit)):
                out[s, m, 0] = np.nan
                out[s, m, 1] = np.nan
                out[s, m, 2] = np.nan
                flagged = True
        if flagged:
            status[s] |= INVALID_BIT
            bad += 1
    return bad


@nb.njit(cache=True, fastmath=_FM)
def _check_chunk(attitude, accel, out, status, att_limit, acc_limit):  # pragma: no cover
    """The flat check of pass 4 over a chunk's rows, then ``_flag_chunk`` only if it
    failed."""
    ok = _within(attitude.reshape(attitude.size), att_limit)
    ok = ok & _within(accel.reshape(accel.size), acc_limit)
    if ok:
        return 0
    return _flag_chunk(attitude, accel, out, status, att_limit, acc_limit)


@nb.njit(cache=True)
def passthrough_rows(status, bit, accel, out, n):  # pragma: no cover - compiled
    """Copy ``accel`` to ``out`` for the rows of ``status[:n]`` that have ``bit`` set.

    NaN or Inf in a copied row is replaced by NaN and ``INVALID_BIT`` is set, as in the
    rotation kernels.  Returns the number of rows copied.
    """
    copied = 0
    for s in range(n):
        if status[s] & bit:
            copied += 1
            for m in range(accel.shape[1]):
                v1 = np.float64(accel[s, m, 0])
                v2 = np.float64(accel[s, m, 1])
                v3 = np.float64(accel[s, m, 2])
                if np.isfinite(v1 + v2 + v3):
                    out[s, m, 0] = v1
                    out[s, m, 1] = v2
                    out[s, m, 2] = v3
                else:
                    out[s, m, 0] = np.nan
                    out[s, m, 1] = np.nan
                    out[s, m, 2] = np.nan
                    status[s] |= INVALID_BIT
    return copied


@nb.njit(cache=True, fastmath=_FM)
def correct_block(angles, accel, out, status, n, plan, scratch):  # pragma: no cover - compiled
    """Rotate ``accel[:n]`` (N, K, 3) with the attitude ``angles[:n]`` (N, 3) into ``out``.

    Forward (``plan[PLAN_INVERSE] == 0``): ``out[s, m] = R(q_s · mount_m) · accel[s, m]``,
    with ``R(q)`` the article's Eq. 13 / 15 matrix of the unit quaternion ``q_s`` of
    sample ``s`` (computed as ``R(q_s) · R(mount_m)``); then ``plan[PLAN_GRAVITY]`` is
    subtracted from the z component (the public API passes 0).  Inverse:
    ``out = R((q_s · mount_m)*) · accel`` (world → sensor).  ``plan`` is ``make_plan``'s.

    All arrays C-contiguous; ``scratch`` is a flat float64 work array of
    ``SCRATCH_PER_SAMPLE · C`` elements, C >= 1: the block is processed in chunks of C
    samples, so nothing is allocated here.

    Input validation: a sensor whose reading is NaN, Inf or beyond the accel limit, or whose
    sample has an angle that is not finite or beyond the angle limit (radians), gets NaN on
    all three axes and ``INVALID_BIT`` is ORed into ``status[s]``; no other sample or sensor
    is affected.  With the plan's ``PLAN_PASSTHROUGH`` flag, rows whose status has
    ``PASSTHROUGH_BIT`` get the raw input instead (``passthrough_rows``).  Returns the
    number of invalid samples.
    """
    if plan[PLAN_MOUNT] != 0.0 and plan.shape[0] < PLAN_HEADER + 9 * accel.shape[1]:
        raise ValueError("plan: fewer mounting matrices than sensors")
    cap = scratch.shape[0] // SCRATCH_PER_SAMPLE
    acc_limit = plan[PLAN_ACCEL_LIMIT]
    ang_limit = plan[PLAN_ANGLE_LIMIT]
    bad = 0
    for start in range(0, n, cap):
        stop = min(n, start + cap)
        ang = angles[start:stop]
        acc = accel[start:stop]
        res = out[start:stop]
        _sincos_chunk(ang, scratch)
        _matrices_from_euler(stop - start, scratch, plan)
        _rotate_chunk(acc, res, scratch, plan)
        bad += _check_chunk(ang, acc, res, status[start:stop], ang_limit, acc_limit)
    if plan[PLAN_PASSTHROUGH] != 0.0:
        passthrough_rows(status, PASSTHROUGH_BIT, accel, out, n)
    return bad


@nb.njit(cache=True, nogil=True)
def correct_block_released(angles, accel, out, status, n, plan,
                           scratch):  # pragma: no cover - compiled
    """``correct_block`` with the GIL released, for the public API (``quatd.correct``),
    whose arrays may be large and whose callers may run it from several threads.

    The pipeline calls ``correct_block`` itself: releasing and retaking the GIL costs
    ~0.15 µs per call here (5 % of a 64-sample block), and a block's corrector has
    nothing to run alongside it.
    """
    return correct_block(angles, accel, out, status, n, plan, scratch)


@nb.njit(cache=True, fastmath=_FM)
def correct_block_quat(quat, accel, out, status, n, plan, scratch):  # pragma: no cover
    """``correct_block`` for attitude given as unit quaternions ``quat`` (N, 4), scalar-first.

    Used where the attitude was slerp-interpolated (time join; angle limits were applied
    when the attitude readings arrived, so only non-finite quaternions are invalid here).
    Same outputs, validation and return value as ``correct_block``.
    """
    if plan[PLAN_MOUNT] != 0.0 and plan.shape[0] < PLAN_HEADER + 9 * accel.shape[1]:
        raise ValueError("plan: fewer mounting matrices than sensors")
    cap = scratch.shape[0] // SCRATCH_PER_SAMPLE
    acc_limit = plan[PLAN_ACCEL_LIMIT]
    bad = 0
    for start in range(0, n, cap):
        stop = min(n, start + cap)
        att = quat[start:stop]
        acc = accel[start:stop]
        res = out[start:stop]
        _matrices_from_quat(att, scratch, plan)
        _rotate_chunk(acc, res, scratch, plan)
        bad += _check_chunk(att, acc, res, status[start:stop], VALUE_CAP, acc_limit)
    if plan[PLAN_PASSTHROUGH] != 0.0:
        passthrough_rows(status, PASSTHROUGH_BIT, accel, out, n)
    return bad


@nb.njit(cache=True, nogil=True)
def correct_block_quat_released(quat, accel, out, status, n, plan,
                                scratch):  # pragma: no cover - compiled
    """``correct_block_quat`` with the GIL released (offline correction's threads)."""
    return correct_block_quat(quat, accel, out, status, n, plan, scratch)


@nb.njit(cache=True, nogil=True)
def map_angles(angles, n, perm, signs):  # pragma: no cover - compiled
    """Rows ``angles[:n]`` from received columns ``a`` to (roll, pitch, yaw) in place:
    angle i = signs[i]·a[perm[i]] (``[table] angle_permutation`` / ``angle_signs``)."""
    for r in range(n):
        a0, a1, a2 = angles[r, 0], angles[r, 1], angles[r, 2]
        for i in range(3):
            p = perm[i]
            angles[r, i] = signs[i] * (a0 if p == 0 else (a1 if p == 1 else a2))
