"""Numba kernels: the article's Euler→quaternion construction and Eq. 13 / 15 rotation.

Conventions (see ``quatd.rotation`` for the full statement):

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
#: Kept equal to ``quatd.status.Status.INVALID_INPUT`` (asserted in the tests).
INVALID_BIT = np.uint16(1 << 4)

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


#: float64 elements of kernel scratch per sample of a chunk: 3 half-angle sines, 3 cosines.
SCRATCH_PER_SAMPLE = 6


@nb.njit(cache=True, fastmath=_FM)
def _half_sincos(angles, start, count, scratch):  # pragma: no cover - compiled
    """sin and cos of the half angles of ``angles[start:start+count]`` into ``scratch``.

    ``scratch`` (flat, C = len // 6 >= count) receives the sines in ``[0, 3C)`` and the
    cosines in ``[3C, 6C)``, in the (N, 3) order of ``angles``.  The loop runs over a flat,
    contiguous, branch-free sequence so LLVM vectorises it (slice views, not offset
    arithmetic: only those vectorise); angles beyond the polynomial's range are redone with
    libm afterwards.
    """
    cap = scratch.shape[0] // SCRATCH_PER_SAMPLE
    flat = angles.reshape(angles.shape[0] * 3)[3 * start : 3 * (start + count)]
    sins = scratch[: 3 * cap]
    coss = scratch[3 * cap : 6 * cap]
    for t in range(3 * count):
        sn, cs = sincos_poly(0.5 * np.float64(flat[t]))
        sins[t] = sn
        coss[t] = cs
    lim = 2.0 * _REDUCE_LIMIT
    for t in range(3 * count):
        x = np.float64(flat[t])
        if abs(x) > lim:
            sn, cs = sincos(0.5 * x)
            sins[t] = sn
            coss[t] = cs


@nb.njit(cache=True, inline="always")
def qmul(
    a1: float, b1: float, c1: float, d1: float, a2: float, b2: float, c2: float, d2: float
) -> tuple[float, float, float, float]:
    """Hamilton product of two scalar-first quaternions (article Eq. 3)."""
    return (
        a1 * a2 - b1 * b2 - c1 * c2 - d1 * d2,
        a1 * b2 + b1 * a2 + c1 * d2 - d1 * c2,
        a1 * c2 - b1 * d2 + c1 * a2 + d1 * b2,
        a1 * d2 + b1 * c2 - c1 * b2 + d1 * a2,
    )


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


# --- the block kernel --------------------------------------------------------------------


@nb.njit(cache=True, inline="always", fastmath=_FM)
def _rotate_sample(q1, q2, q3, q4, accel, s, mount, inverse, use_mount, gravity, limit, out):
    """Rotate every sensor of sample ``s`` by the unit quaternion ``q``; True if any was bad.

    A sensor with a reading beyond ``±limit`` or an output that is not finite gets NaN on
    all three axes; the other sensors are untouched.
    """
    nan = np.nan
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = rotation_matrix(q1, q2, q3, q4, inverse)
    sample_bad = False
    for m in range(accel.shape[1]):
        if use_mount:
            r1, r2, r3, r4 = qmul(q1, q2, q3, q4, mount[m, 0], mount[m, 1], mount[m, 2],
                                  mount[m, 3])
            m00, m01, m02, m10, m11, m12, m20, m21, m22 = rotation_matrix(
                r1, r2, r3, r4, inverse
            )
        v1 = np.float64(accel[s, m, 0])
        v2 = np.float64(accel[s, m, 1])
        v3 = np.float64(accel[s, m, 2])
        o1 = m00 * v1 + m01 * v2 + m02 * v3
        o2 = m10 * v1 + m11 * v2 + m12 * v3
        o3 = m20 * v1 + m21 * v2 + m22 * v3 - gravity
        in_range = abs(v1) <= limit and abs(v2) <= limit and abs(v3) <= limit
        if in_range and np.isfinite(o1 + o2 + o3):
            out[s, m, 0] = o1
            out[s, m, 1] = o2
            out[s, m, 2] = o3
        else:
            out[s, m, 0] = nan
            out[s, m, 1] = nan
            out[s, m, 2] = nan
            sample_bad = True
    return sample_bad


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def correct_block(
    angles, accel, mount, e, gx, gy, gz, inverse, use_mount, gravity, out, status, n, scratch,
    accel_limit, angle_limit,
):  # pragma: no cover - compiled
    """Rotate ``accel[:n]`` (N, K, 3) with the attitude ``angles[:n]`` (N, 3) into ``out``.

    ``(e, gx, gy, gz)`` are the order's signs (``quatd.rotation.ORDERS``).  Forward
    (``inverse=False``): ``out[s, m] = R(q_s · mount_m) · accel[s, m]`` where ``R(q)`` is
    the article's Eq. 13 / 15 matrix of the unit quaternion ``q_s`` of sample ``s``;
    ``gravity`` is then subtracted from the z component (pass 0.0 to disable; the public API
    always does).  Inverse: ``out = R((q_s · mount_m)*) · accel`` (world → sensor).

    ``mount`` is (K, 4) scalar-first unit quaternions taking sensor axes to table axes; it is
    read only when ``use_mount``.  ``scratch`` is a flat float64 work array of
    ``SCRATCH_PER_SAMPLE · C`` elements, C >= 1: the block is processed in chunks of C
    samples, so nothing is allocated here.

    Input validation: a sensor whose reading is NaN, Inf or beyond ``±accel_limit``, or whose
    sample has an angle that is not finite or beyond ``±angle_limit`` (radians), gets NaN on
    all three axes and ``INVALID_BIT`` is ORed into ``status[s]``; no other sample or sensor
    is affected.  (Pass ``np.inf`` for no limit.)  Returns the number of invalid samples.
    """
    cap = scratch.shape[0] // SCRATCH_PER_SAMPLE
    sins = scratch[: 3 * cap]
    coss = scratch[3 * cap : 6 * cap]
    bad = 0
    start = 0
    while start < n:
        count = min(cap, n - start)
        _half_sincos(angles, start, count, scratch)
        for t in range(count):
            s = start + t
            q1, q2, q3, q4 = compose(sins[3 * t], coss[3 * t], sins[3 * t + 1],
                                     coss[3 * t + 1], sins[3 * t + 2], coss[3 * t + 2],
                                     e, gx, gy, gz)
            if (abs(angles[s, 0]) > angle_limit or abs(angles[s, 1]) > angle_limit
                    or abs(angles[s, 2]) > angle_limit):
                q1 = np.nan  # propagates to every sensor's output, which is then flagged
            if _rotate_sample(q1, q2, q3, q4, accel, s, mount, inverse, use_mount, gravity,
                              accel_limit, out):
                status[s] |= INVALID_BIT
                bad += 1
        start += count
    return bad


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def correct_block_quat(
    quat, accel, mount, inverse, use_mount, gravity, out, status, n, accel_limit
):  # pragma: no cover - compiled
    """``correct_block`` for attitude given as unit quaternions ``quat`` (N, 4), scalar-first.

    Used where the attitude was slerp-interpolated (time join; angle limits were applied
    when the attitude readings arrived).  Same outputs, validation and return value as
    ``correct_block``.
    """
    bad = 0
    for s in range(n):
        if _rotate_sample(quat[s, 0], quat[s, 1], quat[s, 2], quat[s, 3], accel, s, mount,
                          inverse, use_mount, gravity, accel_limit, out):
            status[s] |= INVALID_BIT
            bad += 1
    return bad


@nb.njit(cache=True, nogil=True)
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

