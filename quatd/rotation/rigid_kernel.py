"""The rigid-body fit on the block path: ``quatd.rotation.rigid``'s math in passes over runs.

``rigid.rigid_rows`` takes a block row by row: every row runs the (6 × 3K) product, the K
residuals and the world-frame outputs one scalar at a time, ~5× the arithmetic of the
correction itself.  Here a block is taken as the corrector takes it (``kernel``): the
attitude, ω, the readings less their centripetal terms and the fit's unknowns are laid out
as runs, one per component, back to back in a work array, and each pass is a flat loop over
the rows that LLVM vectorises:

1. the quaternion of each row (the corrector's sines and cosines, ``kernel._sincos_chunk``)
   and its rotation matrix;
2. the midpoint rates between consecutive rows (the small-turn series of ``rigid._rate``,
   which needs no sign fix-up: it is even in the quaternion's sign) and ω_b extrapolated
   from them;
3. per sensor, ``y = A f − ω × (ω × r) / s``;
4. ``x = P y``, one run of x per row of P (6 · 3K multiply-adds per row, all vectorised);
5. per sensor, the residual and the lever-arm channel; then ``dof`` and ``omega``.

What the passes do not take is handed to the scalar rows, so the two agree to rounding
(``tests/test_rigid.py``): a whole block when ω cannot be had from the passes (no two
samples of history yet, a gap, a row without an attitude of its own, a turn of more than
~0.01 rad between samples), or a sensor is still flagged from an earlier block; and, from
the first such row on, a block where a reading is missing or a residual is beyond the limit
(a sensor to isolate).  A healthy table stays on the passes; a block with a sensor flagged
costs the scalar rows' ~5× instead.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from quatd.rotation.kernel import _sincos_chunk, compose, rotation_matrix
from quatd.rotation.rigid import STATE_SIZE, Geometry, rigid_block, rigid_rows, world_row

# The passes are vectorised with FMA contraction only (never ``reassoc``): the two paths
# then differ only by contraction and the fit's grouping of sums, a rounding or two.
_FM = {"contract"}
#: the small-turn series of the midpoint rate is exact to rounding below this z² (turn²/4)
_SERIES_LIMIT = 1e-4

_PLAN_HEADER = 14  # e, gx, gy, gz, dt, 1/s, gravity, limit, hold, skip, gap, flag, quat, K
#: float64 runs of the work array per row of the block: q (4), matrix (9), midpoint rates
#: (3), ω_b (3), x (6), the worst residual (1), the row check (1), the sines' scratch (9);
#: y (3 per sensor) comes on top
_RUNS = 36
#: the rows' quaternions and ω_b, row-major, for the scalar rows: 7 per row
_AOS = 7


def make_plan(geo: Geometry, mount: np.ndarray, signs: tuple[float, float, float, float],
              dt: float, gravity: float, limit: float, hold: int, skip_bits: int,
              gap_bit: int, flag_bit: int, use_quat: bool) -> np.ndarray:
    """Everything ``rigid_block_packed`` reads, in one float64 array (one argument to
    unbox instead of twenty: the block path pays per argument)."""
    k = geo.positions.shape[0]
    head = [*signs, dt, 1.0 / geo.scale, gravity, limit, float(hold), float(skip_bits),
            float(gap_bit), float(flag_bit), float(use_quat), float(k)]
    return np.concatenate([np.asarray(head), geo.positions.ravel(), geo.pinv.ravel(),
                           geo.loo.ravel(), geo.loo_ok.astype(np.float64),
                           mount.ravel()]).astype(np.float64)


def make_work(k: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """``rigid_block_packed``'s float64 and int64 work arrays for blocks of ``size``; the
    int64 one holds, per sensor, the samples it stays flagged for (0:K) and the samples it
    was flagged in (K:2K), then the blocks the scalar rows took whole and those they
    finished (``SCALAR_BLOCKS``), then scratch."""
    return (np.zeros(STATE_SIZE + (_RUNS + 3 * k + _AOS) * size + 3 * k + 6),
            np.zeros(2 * k + 2 + 2 * size, dtype=np.int64))


#: where ``make_work``'s int64 array counts the blocks the scalar rows took (after 2K)
SCALAR_BLOCKS = 0


@nb.njit(cache=True, fastmath=_FM)
def _attitude(att, use_quat, n, e, gx, gy, gz, sc, q, mats):  # pragma: no cover - compiled
    """Pass 1: the rows' quaternions into ``q`` (4, ·) and their matrices into ``mats``
    (9, ·, row-major); returns their sum (not finite when a row's attitude is not)."""
    if use_quat:
        for i in range(n):
            q[0, i] = att[i, 0]
            q[1, i] = att[i, 1]
            q[2, i] = att[i, 2]
            q[3, i] = att[i, 3]
    else:
        _sincos_chunk(att[:n], sc)
        sx, sy, sz = sc[3 * n:4 * n], sc[4 * n:5 * n], sc[5 * n:6 * n]
        cx, cy, cz = sc[6 * n:7 * n], sc[7 * n:8 * n], sc[8 * n:9 * n]
        for i in range(n):
            q[0, i], q[1, i], q[2, i], q[3, i] = compose(sx[i], cx[i], sy[i], cy[i], sz[i],
                                                         cz[i], e, gx, gy, gz)
    total = 0.0
    for i in range(n):
        w, x, y, z = q[0, i], q[1, i], q[2, i], q[3, i]
        total += (w + x) + (y + z)
        (mats[0, i], mats[1, i], mats[2, i], mats[3, i], mats[4, i], mats[5, i], mats[6, i],
         mats[7, i], mats[8, i]) = rotation_matrix(w, x, y, z, False)
    return total


@nb.njit(cache=True, fastmath=_FM)
def _rates(n, dt, state, q, r, w):  # pragma: no cover - compiled
    """Pass 2: midpoint rates ``r`` (3, ·) (row i: between rows i − 1 and i; row 0 from the
    state's quaternion) and ω_b ``w`` (3, ·) = ``1.5 r_i − 0.5 r_{i−1}``.  Returns the
    largest z² met (the series holds below ``_SERIES_LIMIT``); the state is not touched."""
    biggest = 0.0
    two_dt = 2.0 / dt
    for i in range(n):
        if i == 0:
            a0, a1, a2, a3 = state[0], state[1], state[2], state[3]
        else:
            a0, a1, a2, a3 = q[0, i - 1], q[1, i - 1], q[2, i - 1], q[3, i - 1]
        b0, b1, b2, b3 = q[0, i], q[1, i], q[2, i], q[3, i]
        d0 = a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3
        d1 = a0 * b1 - a1 * b0 - a2 * b3 + a3 * b2
        d2 = a0 * b2 + a1 * b3 - a2 * b0 - a3 * b1
        d3 = a0 * b3 - a1 * b2 + a2 * b1 - a3 * b0
        z2 = (d1 * d1 + d2 * d2 + d3 * d3) / (d0 * d0)
        biggest = max(biggest, z2)
        f = two_dt / d0 * (1.0 - z2 * (1.0 / 3.0 - z2 * (0.2 - z2 * (1.0 / 7.0))))
        r[0, i] = d1 * f
        r[1, i] = d2 * f
        r[2, i] = d3 * f
    for i in range(n):
        if i == 0:
            p0, p1, p2 = state[4], state[5], state[6]
        else:
            p0, p1, p2 = r[0, i - 1], r[1, i - 1], r[2, i - 1]
        w[0, i] = 1.5 * r[0, i] - 0.5 * p0
        w[1, i] = 1.5 * r[1, i] - 0.5 * p1
        w[2, i] = 1.5 * r[2, i] - 0.5 * p2
    return biggest


@nb.njit(cache=True, fastmath=_FM)
def _readings(accel, n, m, mount, mounted, px, py, pz, w, y, check):  # pragma: no cover
    """Pass 3 for sensor m at ``p`` = r_m / s: rows 3m .. 3m + 2 of ``y`` =
    ``A f − (ω (ω·p) − p |ω|²)``; adds the three to ``check`` (not finite when a reading
    is not)."""
    if mounted:
        a00, a01, a02 = mount[m, 0, 0], mount[m, 0, 1], mount[m, 0, 2]
        a10, a11, a12 = mount[m, 1, 0], mount[m, 1, 1], mount[m, 1, 2]
        a20, a21, a22 = mount[m, 2, 0], mount[m, 2, 1], mount[m, 2, 2]
    else:
        a00, a01, a02, a10, a11, a12, a20, a21, a22 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
    j = 3 * m
    for i in range(n):
        f0 = np.float64(accel[i, m, 0])
        f1 = np.float64(accel[i, m, 1])
        f2 = np.float64(accel[i, m, 2])
        if mounted:
            f0, f1, f2 = (a00 * f0 + a01 * f1 + a02 * f2, a10 * f0 + a11 * f1 + a12 * f2,
                          a20 * f0 + a21 * f1 + a22 * f2)
        v0, v1, v2 = w[0, i], w[1, i], w[2, i]
        ww = v0 * v0 + v1 * v1 + v2 * v2
        dot = v0 * px + v1 * py + v2 * pz
        a = f0 - (v0 * dot - px * ww)
        b = f1 - (v1 * dot - py * ww)
        c = f2 - (v2 * dot - pz * ww)
        y[j, i] = a
        y[j + 1, i] = b
        y[j + 2, i] = c
        check[i] += (a + b) + c


@nb.njit(cache=True, fastmath=_FM)
def _fit(n, pinv, y, x):  # pragma: no cover - compiled
    """Pass 4: ``x = P y``, x (6, ·), y (3K, ·): a sensor's three columns at a time (a
    third of the loads and stores of one at a time)."""
    for r in range(6):
        xr = x[r]
        for i in range(n):
            xr[i] = 0.0
        for m in range(y.shape[0] // 3):
            p0, p1, p2 = pinv[r, 3 * m], pinv[r, 3 * m + 1], pinv[r, 3 * m + 2]
            ya, yb, yc = y[3 * m], y[3 * m + 1], y[3 * m + 2]
            for i in range(n):
                xr[i] += (p0 * ya[i] + p1 * yb[i]) + p2 * yc[i]


@nb.njit(cache=True, fastmath=_FM)
def _lever(n, m, px, py, pz, gravity, y, x, mats, worst, lever,
           residual):  # pragma: no cover - compiled
    """Pass 5 for sensor m at ``p`` = r_m / s: the residual ``|y − u − α × p|`` and the
    lever-arm channel ``R (y − α × p)`` less gravity; ``worst`` keeps each row's largest."""
    j = 3 * m
    for i in range(n):
        b0, b1, b2 = x[3, i], x[4, i], x[5, i]
        l0 = y[j, i] - (b1 * pz - b2 * py)
        l1 = y[j + 1, i] - (b2 * px - b0 * pz)
        l2 = y[j + 2, i] - (b0 * py - b1 * px)
        e0 = l0 - x[0, i]
        e1 = l1 - x[1, i]
        e2 = l2 - x[2, i]
        e = math.sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        residual[i, m] = e
        worst[i] = max(worst[i], e)
        lever[i, m, 0] = mats[0, i] * l0 + mats[1, i] * l1 + mats[2, i] * l2
        lever[i, m, 1] = mats[3, i] * l0 + mats[4, i] * l1 + mats[5, i] * l2
        lever[i, m, 2] = mats[6, i] * l0 + mats[7, i] * l1 + mats[8, i] * l2 - gravity


@nb.njit(cache=True, fastmath=_FM)
def _world(n, gravity, x, w, mats, dof, omega, inconsistent):  # pragma: no cover - compiled
    """Pass 5, the rest: ``dof`` (R u less gravity, R α) and ``omega`` (R ω_b)."""
    for i in range(n):
        mat = (mats[0, i], mats[1, i], mats[2, i], mats[3, i], mats[4, i], mats[5, i],
               mats[6, i], mats[7, i], mats[8, i])
        world_row(mat, (x[0, i], x[1, i], x[2, i]), (x[3, i], x[4, i], x[5, i]),
                  (w[0, i], w[1, i], w[2, i]), gravity, dof, omega, i)
        inconsistent[i] = 0


@nb.njit(cache=True, nogil=True)
def rigid_block_packed(att, accel, status, n, plan, work, iwork, dof, omega, lever, residual,
                       inconsistent):  # pragma: no cover - compiled
    """The rigid-body stage on a block's first ``n`` rows (the module doc): its constants in
    ``plan`` (``make_plan``), its state and scratch in ``work`` / ``iwork``
    (``make_work``); the attitude ``att`` as angles (N, 3) or, with the plan's quaternion
    flag, quaternions (N, 4).  Returns the rows with a sensor flagged."""
    k = int(plan[13])
    size = accel.shape[0]
    e, gx, gy, gz, dt, inv_s = plan[0], plan[1], plan[2], plan[3], plan[4], plan[5]
    gravity, limit, hold = plan[6], plan[7], np.int64(plan[8])
    skip, gap_bit, flag = np.uint16(plan[9]), np.uint16(plan[10]), np.uint16(plan[11])
    use_quat = plan[12] != 0.0
    o = _PLAN_HEADER
    pos = plan[o:o + 3 * k].reshape((k, 3))
    o += 3 * k
    pinv = plan[o:o + 18 * k].reshape((6, 3 * k))
    o += 18 * k
    loo = plan[o:o + 18 * k * k].reshape((k, 6, 3 * k))
    o += 18 * k * k
    loo_ok = plan[o:o + k] != 0.0
    o += k
    mount = plan[o:o + 9 * k].reshape((k, 3, 3))
    state = work[:STATE_SIZE]
    held = iwork[:k]
    counts = iwork[k:2 * k]
    # the work array: the state, then runs of ``size`` rows (see ``make_work``)
    o = STATE_SIZE
    q = work[o:o + 4 * size].reshape((4, size))
    o += 4 * size
    mats = work[o:o + 9 * size].reshape((9, size))
    o += 9 * size
    r = work[o:o + 3 * size].reshape((3, size))
    o += 3 * size
    wb = work[o:o + 3 * size].reshape((3, size))
    o += 3 * size
    x = work[o:o + 6 * size].reshape((6, size))
    o += 6 * size
    y = work[o:o + 3 * k * size].reshape((3 * k, size))
    o += 3 * k * size
    worst = work[o:o + n]
    check = work[o + size:o + size + n]
    o += 2 * size
    sc = work[o:o + 9 * n]
    o += 9 * size
    aos = work[o:o + _AOS * size]
    o += _AOS * size
    ys, xs = work[o:o + 3 * k], work[o + 3 * k:o + 3 * k + 6]

    total = _attitude(att, use_quat, n, e, gx, gy, gz, sc, q, mats)
    marks = np.uint16(0)
    for i in range(n):
        marks |= status[i]
    scalar = not math.isfinite(total) or (marks & (skip | gap_bit)) != 0 or state[7] < 2.0
    for m in range(k):
        scalar = scalar or held[m] > 0
    if not scalar:
        scalar = _rates(n, dt, state, q, r, wb) >= _SERIES_LIMIT
    if scalar:  # the state is as it was: the scalar rows take the whole block
        iwork[2 * k + SCALAR_BLOCKS] += 1
        half = 4 * size
        return rigid_block(att, use_quat, accel, status, n, e, gx, gy, gz, skip, gap_bit,
                           flag, dt, state, aos[:half].reshape((size, 4)),
                           iwork[2 * k + 2:2 * k + 2 + size],
                           iwork[2 * k + 2 + size:2 * k + 2 + 2 * size],
                           aos[half:half + 3 * size].reshape((size, 3)), mount, pos, pinv,
                           loo, loo_ok, inv_s, gravity, limit, hold, held, dof, omega, lever,
                           residual, inconsistent, ys, xs, counts)
    if n:
        state[0], state[1], state[2], state[3] = q[0, n - 1], q[1, n - 1], q[2, n - 1], q[
            3, n - 1]
        state[4], state[5], state[6] = r[0, n - 1], r[1, n - 1], r[2, n - 1]

    mounted = False
    for m in range(k):
        for a in range(3):
            for b in range(3):
                mounted = mounted or mount[m, a, b] != (1.0 if a == b else 0.0)
    for i in range(n):
        check[i] = 0.0
        worst[i] = 0.0
    for m in range(k):
        _readings(accel, n, m, mount, mounted, pos[m, 0] * inv_s, pos[m, 1] * inv_s,
                  pos[m, 2] * inv_s, wb, y, check)
    _fit(n, pinv, y, x)
    for m in range(k):
        _lever(n, m, pos[m, 0] * inv_s, pos[m, 1] * inv_s, pos[m, 2] * inv_s, gravity, y, x,
               mats, worst, lever, residual)
    _world(n, gravity, x, wb, mats, dof, omega, inconsistent)

    first = n  # the first row the passes cannot finish: a reading missing, a sensor to place
    for i in range(n):
        if not (worst[i] <= limit and math.isfinite(check[i])):
            first = i
            break
    if first == n:
        return 0
    iwork[2 * k + SCALAR_BLOCKS + 1] += 1
    rows = n - first
    qa = aos[:4 * rows].reshape((rows, 4))
    wa = aos[4 * rows:7 * rows].reshape((rows, 3))
    for i in range(rows):
        for a in range(4):
            qa[i, a] = q[a, first + i]
        for a in range(3):
            wa[i, a] = wb[a, first + i]
    flagged = rigid_rows(qa, accel[first:n], mount, wa, pos, pinv, loo, loo_ok, inv_s,
                         gravity, limit, hold, held, dof[first:n], omega[first:n],
                         lever[first:n], residual[first:n], inconsistent[first:n], ys, xs,
                         counts)
    for i in range(first, n):
        if inconsistent[i]:
            status[i] |= flag
    return flagged
