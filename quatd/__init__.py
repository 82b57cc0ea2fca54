"""quatd: real-time quaternion correction of shake-table accelerometers (body → world).

Public API::

    quatd.euler_to_quaternion(angles, order="body")      # (..., 4) scalar-first
    quatd.correct(vectors, angles, order="body", inverse=False, out=None, mount=None)
    quatd.warmup()                                        # compile every kernel signature
    quatd.Status                                          # per-sample status bits

Angles are (roll, pitch, yaw) in radians; see ``quatd.rotation.conventions`` for the conventions.
"""

from quatd.rotation.conventions import ORDERS, correct, euler_to_quaternion, parse_order, warmup
from quatd.stream.status import Status

__all__ = ["ORDERS", "Status", "correct", "euler_to_quaternion", "parse_order", "warmup"]
__version__ = "0.1.0"
