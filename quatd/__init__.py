"""quatd: real-time quaternion correction of shake-table accelerometers (body → world).

Public API::

    quatd.euler_to_quaternion(angles, order="body")      # (..., 4) scalar-first
    quatd.correct(vectors, angles, order="body", inverse=False, out=None, mount=None)
    quatd.rigid_body(vectors, angles, positions, order="body", rate_hz=4096.0)
                                                          # dof, omega, lever, residual
    quatd.identify_convention(vectors, angles, rate_hz, positions=None)
                                                          # which convention a controller sends
    quatd.find_mountings(vectors, angles, rate_hz, positions=None)
                                                          # each sensor's mounting, from data
    quatd.warmup()                                        # compile every kernel signature
    quatd.Status                                          # per-sample status bits

Angles are (roll, pitch, yaw) in radians; see ``quatd.rotation.conventions`` for the conventions.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

#: each public name and the module it comes from, imported on first use: ``quatd run`` and
#: the other commands start without loading every kernel module (and Numba) up front
_PUBLIC = {
    "ORDERS": "quatd.rotation.conventions", "correct": "quatd.rotation.conventions",
    "euler_to_quaternion": "quatd.rotation.conventions",
    "parse_order": "quatd.rotation.conventions", "warmup": "quatd.rotation.conventions",
    "identify_convention": "quatd.rotation.identify",
    "find_mountings": "quatd.rotation.mounting",
    "RigidBody": "quatd.rotation.rigid", "rigid_body": "quatd.rotation.rigid",
    "Status": "quatd.stream.status",
}

if TYPE_CHECKING:
    from quatd.rotation.conventions import (
        ORDERS,
        correct,
        euler_to_quaternion,
        parse_order,
        warmup,
    )
    from quatd.rotation.identify import identify_convention
    from quatd.rotation.mounting import find_mountings
    from quatd.rotation.rigid import RigidBody, rigid_body
    from quatd.stream.status import Status

__all__ = ["ORDERS", "RigidBody", "Status", "correct", "euler_to_quaternion",
           "find_mountings", "identify_convention", "parse_order", "rigid_body", "warmup"]
__version__ = "0.1.0"


def __getattr__(name: str) -> object:
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module 'quatd' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # looked up once
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
