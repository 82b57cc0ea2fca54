"""Shared test helpers.  scipy is the independent oracle for every rotation."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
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


@pytest.fixture(scope="session")
def multicast_on_loopback():
    """Route 239.0.0.0/8 to lo for the test (CAN over udp_multicast must stay on this host),
    and remove it if we added it."""
    route = ["239.0.0.0/8", "dev", "lo", "src", "127.0.0.1"]
    have = subprocess.run(["ip", "route", "get", "239.74.163.9"], capture_output=True,
                          text=True)
    added = False
    if " dev lo " not in have.stdout:
        r = subprocess.run(["ip", "route", "add", *route], capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"cannot route multicast to loopback: {r.stderr.strip()}")
        added = True
    yield
    if added:
        subprocess.run(["ip", "route", "del", *route], capture_output=True)
