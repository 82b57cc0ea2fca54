"""The fixed-size block: preallocated arrays that carry N samples through the pipeline.

A pipeline allocates its few blocks at start-up (``quatd.stream.pool``) and reuses them for
every block: nothing on the hot path allocates.  A block's arrays are its *channels*
(``quatd.stream.channels``), by name in ``channels`` and, for the table's own, also as
attributes.  Frames and units:

* ``seq`` (N,) int64: sample sequence number (unwrapped; -1 where the source had none);
* ``t`` (N,) float64: sample time in seconds on the controller's clock;
* ``recv_ns`` (N,) int64: host ``time.monotonic_ns()`` when the sample's last reading
  arrived (for latency accounting);
* ``angles`` (N, 3) float64: (roll, pitch, yaw) in radians, used unless ``use_quat``;
* ``quat`` (N, 4) float64: scalar-first unit quaternion of the attitude, used when
  ``use_quat`` (time join: slerp-interpolated attitude);
* ``accel`` (N, K, 3): body-frame accelerations as received (units as configured);
* ``world`` (N, K, 3): the corrected world-frame accelerations;
* ``status`` (N,) uint16: per-sample ``quatd.Status`` bits;
* any channel a stage adds, ``(N, *spec.shape)`` of ``spec.dtype``.

Only the first ``n`` rows are valid (a block flushed at shutdown may be short).  ``index``
is the block's number among those published, set when it is handed to the stages.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from quatd.stream.channels import ChannelSpec
from quatd.stream.status import STATUS_DTYPE

MAX_BLOCK = 4096


class Block:
    """Preallocated storage for ``size`` samples of ``sensors`` triaxial sensors."""

    __slots__ = (
        "accel",
        "angles",
        "channels",
        "index",
        "n",
        "quat",
        "recv_ns",
        "rows",
        "sensors",
        "seq",
        "size",
        "slot",
        "status",
        "t",
        "use_quat",
        "world",
    )

    def __init__(self, size: int, sensors: int, dtype: str | np.dtype = "float64",
                 use_quat: bool = False, extra: Iterable[ChannelSpec] = (),
                 slot: int = 0) -> None:
        if not 1 <= size <= MAX_BLOCK:
            raise ValueError(f"block size: expected 1..{MAX_BLOCK}, got {size}")
        if sensors < 1:
            raise ValueError(f"sensors: expected >= 1, got {sensors}")
        self.size = size
        self.sensors = sensors
        self.use_quat = use_quat
        #: this block's place in its pipeline's pool (drivers keep per-block state by it)
        self.slot = slot
        self.seq = np.full(size, -1, dtype=np.int64)
        self.t = np.zeros(size)
        self.recv_ns = np.zeros(size, dtype=np.int64)
        self.angles = np.zeros((size, 3))
        self.quat = np.zeros((size, 4))
        self.accel = np.zeros((size, sensors, 3), dtype=dtype)
        self.world = np.zeros((size, sensors, 3), dtype=dtype)
        self.status = np.zeros(size, dtype=STATUS_DTYPE)
        self.channels: dict[str, np.ndarray] = {
            "seq": self.seq, "t": self.t, "recv_ns": self.recv_ns, "status": self.status,
            "angles": self.angles, "quat": self.quat, "accel": self.accel,
            "world": self.world}
        for spec in extra:
            self.channels[spec.name] = np.zeros((size, *spec.shape), dtype=spec.dtype)
        #: ``seq``, ``t`` and ``recv_ns`` as memoryviews: a scalar store through one costs
        #: half of NumPy's ``__setitem__`` (the assembler's in-order path)
        self.rows = (memoryview(self.seq), memoryview(self.t), memoryview(self.recv_ns))
        self.n = 0
        self.index = 0

    def reset(self) -> None:
        """Make the block empty for reuse: clear the fill count and status bits."""
        self.n = 0
        self.status[:] = 0
