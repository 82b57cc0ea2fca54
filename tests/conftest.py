"""Shared test helpers.  scipy is the independent oracle for every rotation."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

ORDERS6 = ["xyz", "xzy", "yxz", "yzx", "zxy", "zyx"]
_ALIAS = {"body": "xyz", "world": "zyx"}


def scipy_rotation(order: str, angles: np.ndarray) -> Rotation:
    """scipy Rotation for quatd's ``order`` and (roll, pitch, yaw) rows.

    quatd's ``"abc"`` is the product ``Q_a·Q_b·Q_c`` with each axis taking its own angle,
    which is scipy's *intrinsic* sequence ``"ABC"`` with the angles reordered to match.
    """
    o = _ALIAS.get(order, order)
    idx = ["xyz".index(c) for c in o]
    return Rotation.from_euler(o.upper(), np.asarray(angles, dtype=np.float64)[..., idx])


def scipy_apply(order: str, angles: np.ndarray, vectors: np.ndarray,
                inverse: bool = False) -> np.ndarray:
    """Reference body → world (or world → body) for (N, 3) or (N, K, 3) vectors."""
    r = scipy_rotation(order, angles)
    v = np.asarray(vectors, dtype=np.float64)
    if v.ndim == 2:
        return r.apply(v, inverse=inverse)
    return np.stack([r.apply(v[:, m], inverse=inverse) for m in range(v.shape[1])], axis=1)
