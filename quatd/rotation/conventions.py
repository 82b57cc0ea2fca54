"""Public rotation API: Euler angles → quaternions, and body → world correction of vectors.

Conventions (every function here follows them; also in the README)
-------------------------------------------------------------------
* ``angles`` rows are ``(roll α about x, pitch β about y, yaw γ about z)`` in **radians**.
* Quaternions are **scalar-first** ``(q1, q2, q3, q4) = (w, x, y, z)`` as in the article.
  (scipy's ``Rotation.as_quat()`` is scalar-last: convert at that boundary.)
* ``order`` is the product order of the elementary rotations, each axis with its own angle:
  ``"xyz"`` means ``Q = Qx(α)·Qy(β)·Qz(γ)``.  All six permutations are accepted.

  - ``"body"`` = ``"xyz"``: article Eq. 9 + Eq. 13 (yaw, then pitch about the new y, then
    roll about the new x: rotation about body axes).  scipy:
    ``Rotation.from_euler("XYZ", [α, β, γ])``.
  - ``"world"`` = ``"zyx"``: article Eq. 11 + Eq. 15 (roll, pitch, yaw about the fixed world
    axes).  scipy: ``Rotation.from_euler("ZYX", [γ, β, α])``.

* ``correct`` maps body → world: ``w = Q v Q*`` (Eq. 12 / 14) evaluated in the closed form
  of Eq. 13 / 15.  ``inverse=True`` maps world → body with ``Q*``.
* A static per-sensor mounting quaternion ``mount[m]`` (sensor axes → table axes) is applied
  first: ``w = (Q·mount[m]) v (Q·mount[m])*``.
* Units of the vectors pass through unchanged (g or m/s²).

Worked example (article): 1 g along body +z at roll = pitch = 10°, yaw = 0 →
``(0.1736, -0.1710, 0.9698)`` in world axes under ``"body"``; ``(0.1710, -0.1736, 0.9698)``
under ``"world"``.
"""

from __future__ import annotations

import threading
from itertools import permutations

import numpy as np

from quatd.rotation import kernel


def _signs(order: str) -> tuple[float, float, float, float]:
    """Kernel signs ``(e, σx, σy, σz)`` of an order (see ``quatd.rotation.kernel``).

    ``e`` is the permutation's parity (+1 for xyz, yzx, zxy); ``σa = +e`` for the first and
    last axis of the product, ``-e`` for the middle one.
    """
    e = 1.0 if order in ("xyz", "yzx", "zxy") else -1.0
    return (e, *(-e if order[1] == axis else e for axis in "xyz"))


#: order name → the kernel's signs ``(e, σx, σy, σz)``.
ORDERS: dict[str, tuple[float, float, float, float]] = {
    "".join(p): _signs("".join(p)) for p in permutations("xyz")
}
ORDERS["body"] = ORDERS["xyz"]
ORDERS["world"] = ORDERS["zyx"]

_F32, _F64 = np.dtype(np.float32), np.dtype(np.float64)
_FLOATS = (_F32, _F64)


class _ThreadBuffers(threading.local):
    """Per-thread kernel scratch and a throw-away status array for callers that pass none
    (the kernel runs without the GIL: never shared between threads)."""

    def __init__(self) -> None:
        self.scratch = np.empty(kernel.SCRATCH_PER_SAMPLE * kernel.CHUNK)
        self.status = np.zeros(kernel.CHUNK, dtype=np.uint16)

    def status_for(self, n: int) -> np.ndarray:
        if self.status.shape[0] < n:
            self.status = np.zeros(n, dtype=np.uint16)
        return self.status


_tls = _ThreadBuffers()

#: (order, inverse) → the kernel plan without mounting rotation (never written once made;
#: left writeable because numba compiles read-only arrays as another signature)
_PLANS: dict[tuple[str, bool], np.ndarray] = {}


def _plan(order: str, inverse: bool, mount: object | None, sensors: int) -> np.ndarray:
    """The kernel plan for a call; ``ValueError`` for a bad order or mount."""
    if mount is not None:
        return kernel.make_plan(parse_order(order), sensors, normalize_mount(mount, sensors),
                                inverse=inverse)
    plan = _PLANS.get((order, inverse)) if type(order) is str else None
    if plan is None:
        plan = _PLANS[(order, inverse)] = kernel.make_plan(parse_order(order), sensors,
                                                           None, inverse=inverse)
    return plan


def parse_order(order: str) -> tuple[float, float, float, float]:
    """Return the kernel's signs ``(e, σx, σy, σz)`` for an order; ``ValueError`` if unknown."""
    try:
        return ORDERS[order.lower()]
    except (KeyError, AttributeError):
        raise ValueError(
            f"order: expected 'body', 'world' or a permutation of 'xyz' "
            f"({', '.join(sorted(k for k in ORDERS if len(k) == 3))}), got {order!r}"
        ) from None


def canonical_order(order: str) -> str:
    """The permutation an order name stands for: ``"body"`` → ``"xyz"``, ``"world"`` → ``"zyx"``."""
    parse_order(order)
    o = order.lower()
    return {"body": "xyz", "world": "zyx"}.get(o, o)


def _float_array(name: str, a: object) -> np.ndarray:
    arr = np.asarray(a)
    if arr.dtype.char not in "fd":
        raise ValueError(f"{name}: expected dtype float32 or float64, got {arr.dtype}")
    return arr


def euler_to_quaternion(angles: object, order: str = "body") -> np.ndarray:
    """Unit quaternions (..., 4), scalar-first, for ``angles`` (..., 3) = (roll, pitch, yaw) rad.

    ``order="body"`` gives the article's Eq. 9 (q1..q4), ``order="world"`` its Eq. 11
    (p1..p4).  The result has the input's float dtype.
    """
    signs = parse_order(order)
    a = _float_array("angles", angles)
    if a.ndim == 0 or a.shape[-1] != 3:
        raise ValueError(f"angles: expected shape (..., 3) (roll, pitch, yaw), got {a.shape}")
    flat = np.ascontiguousarray(a.reshape(-1, 3))
    out = np.empty((flat.shape[0], 4), dtype=a.dtype)
    kernel.quat_from_euler(flat, *signs, out)
    return out.reshape((*a.shape[:-1], 4))


def normalize_mount(mount: object, sensors: int) -> np.ndarray:
    """Validate per-sensor mounting quaternions and return a C-contiguous float64 (K, 4).

    Each row is scalar-first and must be a unit quaternion to within 1e-6 (it is then
    renormalised); a row of another norm is an error, never silently rescaled.
    """
    m = np.asarray(mount, dtype=np.float64)
    if m.ndim == 1:
        m = m.reshape(1, 4) if m.shape == (4,) else m
    if m.shape != (sensors, 4):
        raise ValueError(f"mount: expected shape ({sensors}, 4) (one quaternion per sensor), "
                         f"got {np.shape(mount)}")
    if not np.all(np.isfinite(m)):
        raise ValueError("mount: quaternions must be finite")
    norms = np.linalg.norm(m, axis=1)
    badrows = np.flatnonzero(np.abs(norms - 1.0) > 1e-6)
    if badrows.size:
        r = int(badrows[0])
        raise ValueError(f"mount[{r}]: expected a unit quaternion, norm is {norms[r]:.6g}")
    return np.ascontiguousarray(m / norms[:, None])


def correct(
    vectors: object,
    angles: object,
    order: str = "body",
    inverse: bool = False,
    out: np.ndarray | None = None,
    mount: object | None = None,
    status: np.ndarray | None = None,
) -> np.ndarray:
    """Rotate ``vectors`` from the table's body frame into the world frame (Eq. 13 / 15).

    Parameters
    ----------
    vectors : (N, 3) or (N, K, 3) float32 or float64, any memory layout
        Accelerations of K sensors in body axes (world axes with ``inverse=True``).
    angles : (N, 3) float32 or float64
        (roll, pitch, yaw) in radians per sample.
    order : str
        ``"body"`` (Eq. 9 + 13), ``"world"`` (Eq. 11 + 15) or a permutation of ``"xyz"``.
    inverse : bool
        Map world → body with ``Q*`` instead.
    out : array like ``vectors`` (same shape and dtype), optional
        Filled and returned, so callers can reuse a preallocated array.
    mount : (K, 4) scalar-first unit quaternions, optional
        Static per-sensor mounting rotation (sensor → table axes), composed in the same pass.
    status : (N,) uint16, optional
        ``quatd.Status.INVALID_INPUT`` is ORed into the rows whose input held NaN or Inf;
        those rows' outputs are NaN (only the affected sensor when only its reading is bad).

    Returns the corrected vectors with the dtype of ``vectors``.
    """
    inverse = inverse is True or bool(inverse)
    plan = _PLANS.get((order, inverse)) if type(order) is str else None
    if plan is None:  # also checks the order before anything else
        plan = _plan(order, inverse, None, 1)
    v = vectors if type(vectors) is np.ndarray else np.asarray(vectors)
    a = angles if type(angles) is np.ndarray else np.asarray(angles)
    vd = v.dtype
    if vd is not _F64 and vd is not _F32 and vd.char not in "fd":  # identity: the fast test
        raise ValueError(f"vectors: expected dtype float32 or float64, got {vd}")
    ad = a.dtype
    if ad is not _F64 and ad is not _F32 and ad.char not in "fd":
        raise ValueError(f"angles: expected dtype float32 or float64, got {ad}")
    shape = v.shape
    nd = len(shape)
    if not (nd in (2, 3) and shape[-1] == 3):
        raise ValueError(f"vectors: expected shape (N, 3) or (N, K, 3), got {shape}")
    n = shape[0]
    if a.shape != (n, 3):
        raise ValueError(f"angles: expected shape ({n}, 3) to match vectors, got {a.shape}")
    if mount is not None:
        plan = _plan(order, inverse, mount, 1 if nd == 2 else shape[1])
    if out is None:
        res = np.empty(shape, dtype=vd)
    elif type(out) is not np.ndarray or out.shape != shape or (
            out.dtype is not vd and out.dtype != vd):
        raise ValueError(
            f"out: expected an ndarray of shape {shape} and dtype {vd}, got "
            f"{getattr(out, 'shape', type(out).__name__)} {getattr(out, 'dtype', '')}"
        )
    else:
        res = out
    buffers = _tls
    if status is None:
        st = buffers.status
        if st.shape[0] < n:
            st = buffers.status_for(n)
    elif (type(status) is not np.ndarray or status.shape != (n,)
          or status.dtype != np.uint16 or not status.flags.c_contiguous):
        raise ValueError(f"status: expected a contiguous uint16 array of shape ({n},)")
    else:
        st = status
    contiguous = res.flags.c_contiguous
    target = res if contiguous else np.empty(shape, dtype=vd)
    if not a.flags.c_contiguous:
        a = np.ascontiguousarray(a)
    if nd == 2:
        v, target = v.reshape(n, 1, 3), target.reshape(n, 1, 3)
    if not v.flags.c_contiguous:
        v = np.ascontiguousarray(v)
    kernel.correct_block_released(a, v, target, st, n, plan, buffers.scratch)
    if not contiguous:
        np.copyto(res, target)
    return res


def warmup() -> None:
    """Compile every kernel signature quatd uses, so no sample ever waits for the JIT.

    Covers angles float32/float64 × vectors float32/float64 (C-contiguous), the status
    array, and ``euler_to_quaternion`` for both float dtypes.  Idempotent and cheap after the
    first call of a process (the on-disk cache makes the first call ~0.2 s).
    """
    st = np.zeros(1, dtype=np.uint16)
    plan = kernel.make_plan(ORDERS["body"], 1)
    for adt in _FLOATS:
        a = np.zeros((1, 3), dtype=adt)
        kernel.quat_from_euler(a, *ORDERS["body"], np.empty((1, 4), dtype=adt))
        for vdt in _FLOATS:
            v = np.zeros((1, 1, 3), dtype=vdt)
            for kern in (kernel.correct_block, kernel.correct_block_released):
                kern(a, v, np.empty_like(v), st, 1, plan, _tls.scratch)
