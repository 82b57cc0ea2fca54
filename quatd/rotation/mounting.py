"""Each sensor's mounting from data: the static rotation that aligns it with the rest of the
array (``quatd doctor``), as the ``[[table.mount]] quaternion`` the config takes and in words.

A sensor k bolted with rotation M_k (sensor axes → table axes) reads ``M_kᵀ f_k`` where
``f_k`` is the table-frame specific force at its place.  The others, once mounted, predict
``f_k``: their mean when no positions are known (gravity and the table's motion are the same
for every sensor; a sensitivity error of a few % scales, it does not rotate), or, with
positions and an attitude track, the rigid-body motion of the reference point moved to
sensor k (``u + (α_b × r_k + ω_b × (ω_b × r_k)) / s``, u from the others).  M_k is then
the rotation that best maps the readings onto the prediction over the whole record
(Wahba's problem, solved by the SVD of their cross-covariance: Kabsch).  The answer is
refused when the record's signal does not span three directions (the second or third
singular value below ``SPAN`` of the first): a still table shows only gravity, which leaves
the rotation about it free.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import permutations, product

import numpy as np

#: the cross-covariance's smallest singular value must be this fraction of its largest
SPAN = 1e-3
#: a mounting this far (degrees) from the nearest axis-aligned one is said to be "off" in
#: words (its estimate scatters ~0.3° on a 10 s record: smaller is not told)
OFF_DEG = 1.0
_AXES = "xyz"


def matrix_quaternion(m: np.ndarray) -> np.ndarray:
    """The unit scalar-first quaternion (w ≥ 0) of a rotation matrix (Shepperd's method:
    the largest of the four squared components taken first, for precision)."""
    t = np.trace(m)
    d = np.array([t, m[0, 0], m[1, 1], m[2, 2]])
    i = int(np.argmax(d))
    if i == 0:
        s = math.sqrt(1.0 + t) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif i == 1:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif i == 2:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """The angle (degrees) of the rotation ``aᵀ b`` between two rotation matrices."""
    c = (np.trace(a.T @ b) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def axis_aligned() -> list[np.ndarray]:
    """The 24 proper rotations that map axes onto axes (signed permutation matrices, det +1)."""
    out = []
    for p, s in product(permutations(range(3)), product((1, -1), repeat=3)):
        m = np.zeros((3, 3))
        for i in range(3):
            m[p[i], i] = s[i]
        if np.linalg.det(m) > 0:
            out.append(m)
    return out


def describe(m: np.ndarray) -> str:
    """A mounting in words: where each sensor axis points on the table, from the nearest
    axis-aligned rotation, and how far the mounting is from it (``"x and y swapped, z
    inverted, 5.0° off"``; "off" from ``OFF_DEG``)."""
    near = min(axis_aligned(), key=lambda a: angle_between(a, m))
    off = angle_between(near, m)
    if np.allclose(near, np.eye(3)):
        words = "aligned"
    else:
        parts = []
        col = [int(np.argmax(np.abs(near[:, i]))) for i in range(3)]  # sensor i → table col[i]
        sign = [near[col[i], i] for i in range(3)]
        done = set()
        for i in range(3):
            j = col[i]
            if j != i and i not in done and col[j] == i:
                parts.append(f"{_AXES[i]} and {_AXES[j]} swapped")
                done |= {i, j}
        for i in range(3):
            if col[i] != i and i not in done:
                parts.append(f"sensor {_AXES[i]} along table {'-' if sign[i] < 0 else '+'}"
                             f"{_AXES[col[i]]}")
                done.add(i)
        inv = [_AXES[i] for i in range(3) if sign[i] < 0 and (col[i] == i or col[col[i]] == i)]
        if inv:
            parts.append(" and ".join(inv) + " inverted")
        words = ", ".join(parts)
    return words + (f", {off:.1f}° off" if off >= OFF_DEG else "")


@dataclass(frozen=True)
class Mounting:
    """One sensor's mounting found from data: ``matrix`` (sensor → table), ``quaternion``
    (scalar-first, the config's ``[[table.mount]] quaternion``), ``words``, ``misfit`` (rms
    of prediction − mounted reading, table units), ``span`` (smallest / largest singular
    value of the cross-covariance) and ``refused`` with its reason ("" when found)."""

    sensor: int
    matrix: np.ndarray
    quaternion: np.ndarray
    words: str
    misfit: float
    span: float
    refused: str = ""


def kabsch(reading: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, float]:
    """The rotation M minimising Σ |M·reading − target|² (rows (N, 3)), and the ratio of
    the cross-covariance's smallest to largest singular value."""
    h = reading.T @ target  # Σ reading ⊗ target
    u, s, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    m = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return m, float(s[2] / s[0]) if s[0] > 0 else 0.0


def estimate_mounts(vectors: np.ndarray, predict=None, iterations: int = 3,
                    start: np.ndarray | None = None) -> list[Mounting]:
    """Every sensor's mounting relative to the others (module doc).

    ``vectors`` (N, K, 3) readings in each sensor's own axes (low-passed); ``predict(mounted,
    k)`` returns sensor k's predicted table-frame reading (N, 3) from the others' mounted
    readings (default: their mean); ``start`` (K, 3, 3) the first guess (default identity).
    Iterated so that one badly mounted sensor does not spoil the others' prediction: each
    pass predicts with the previous pass's mounts.
    """
    k = vectors.shape[1]
    if k < 2:
        raise ValueError("mountings need at least two sensors (each is found relative to the "
                         "others)")
    mats = np.tile(np.eye(3), (k, 1, 1)) if start is None else np.array(start)
    if predict is None:
        def predict(mounted: np.ndarray, j: int) -> np.ndarray:
            others = [i for i in range(k) if i != j]
            return np.median(mounted[:, others], axis=1) if len(others) > 2 else \
                mounted[:, others].mean(axis=1)
    spans = np.zeros(k)
    for _ in range(iterations):
        mounted = np.einsum("kij,nkj->nki", mats, vectors)
        new = mats.copy()
        for j in range(k):
            new[j], spans[j] = kabsch(vectors[:, j], predict(mounted, j))
        mats = new
    mounted = np.einsum("kij,nkj->nki", mats, vectors)
    out = []
    for j in range(k):
        miss = float(np.sqrt(np.mean(np.sum((mounted[:, j] - predict(mounted, j)) ** 2, -1))))
        refused = ""
        if spans[j] < SPAN:
            refused = (f"sensor {j}: the record moves in fewer than three directions "
                       f"(span {spans[j]:.1e}): the rotation about its signal is free; "
                       "record with the table moving along and about every axis")
        out.append(Mounting(j, mats[j], matrix_quaternion(mats[j]), describe(mats[j]), miss,
                            float(spans[j]), refused))
    return out


def find_mountings(vectors: object, angles: object, rate_hz: float,
                   positions: object | None = None, *, convention: object | None = None,
                   units: str = "g") -> list[Mounting]:
    """Each sensor's mounting (sensor → table) relative to the others, from a record.

    ``vectors`` (N, K, 3) as received, in ``units``; ``angles`` (N, 3) the attitude columns
    as received; ``positions`` (K, 3) metres, optional.  Without positions the others'
    median predicts a sensor; with them the rigid-body motion, for which the attitude's
    convention is needed: ``convention`` a ``quatd.rotation.identify.Candidate`` (default:
    what ``identify_convention`` ranks first).
    """
    from quatd.rotation import identify as ident

    v = np.asarray(vectors, dtype=np.float64)
    a = np.asarray(angles, dtype=np.float64)
    if v.ndim != 3 or v.shape[2] != 3 or a.shape != (v.shape[0], 3):
        raise ValueError(f"vectors (N, K, 3) and angles (N, 3) expected, got {v.shape} and "
                         f"{a.shape}")
    pos = None if positions is None or not np.size(positions) else np.asarray(
        positions, dtype=np.float64)
    prep = ident.prepare(v, a, float(rate_hz), pos, units, None)
    if pos is None:
        return estimate_mounts(prep.vectors)
    if convention is not None:
        return _rigid_mounts(prep, convention, pos)
    # a sensor bolted wrongly raises every candidate's misfit alike, so the attitude the
    # check ranks first is near enough to find it; then once more with it mounted
    found = None
    for _ in range(2):
        start = None if found is None else np.stack([m.quaternion for m in found])
        convention = ident.identify_convention(v, a, rate_hz, pos, units=units,
                                               mount=start).best
        found = _rigid_mounts(prep, convention, pos)
    return found


def _rigid_mounts(prep, convention, pos: np.ndarray) -> list[Mounting]:
    """The mountings with the rigid-body prediction of an attitude convention."""
    from quatd.rotation import identify as ident

    trim = prep.trim
    # the columns as received, in their units (the candidate converts them)
    w, al = ident.body_rates(convention, prep.raw[convention.angle_units], prep.rate)
    w, al = w[trim:-trim], al[trim:-trim]
    p = pos[None]
    k = pos.shape[0]
    lever = (np.cross(al[:, None, :], p)
             + np.cross(w[:, None, :], np.cross(w[:, None, :], p))) * prep.lever_scale

    def predict(mounted: np.ndarray, j: int) -> np.ndarray:
        others = [i for i in range(k) if i != j]
        u = np.median(mounted[:, others] - lever[:, others], axis=1) if len(others) > 2 \
            else (mounted[:, others] - lever[:, others]).mean(axis=1)
        return u + lever[:, j]

    return estimate_mounts(prep.vectors, predict)


def align_to(found: list[Mounting], configured: np.ndarray,
             agree_deg: float = 2.0) -> list[Mounting]:
    """The found mountings (each relative to the others) turned as one into the frame of
    the ``configured`` ones (K, 3, 3): an array bolted as configured and turned as a whole
    is the table's frame, not a mounting error.  The common rotation is the one most
    sensors agree with (each sensor's own proposal, counted by how many others it brings
    within ``agree_deg``), refined over those: one sensor bolted wrongly does not pull the
    others along."""
    from dataclasses import replace

    ok = [m for m in found if not m.refused]
    if not ok:
        return found

    def common(ms: list[Mounting]) -> np.ndarray:
        h = sum(m.matrix @ configured[m.sensor].T for m in ms)  # C = argmax tr(C h)
        u, _, vt = np.linalg.svd(h)
        return vt.T @ np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))]) @ u.T

    def agreeing(c: np.ndarray) -> list[Mounting]:
        return [m for m in ok
                if angle_between(c @ m.matrix, configured[m.sensor]) <= agree_deg]

    proposals = [configured[m.sensor] @ m.matrix.T for m in ok]
    best = max(proposals, key=lambda c: len(agreeing(c)))
    c = common(agreeing(best) or ok)
    out = []
    for m in found:
        mat = c @ m.matrix
        out.append(replace(m, matrix=mat, quaternion=matrix_quaternion(mat),
                           words=describe(mat)))
    return out
