"""The corrector: runs the Numba kernel over a Block, mounting rotation folded in.

Per sample: ``world = R(q · mount_k) · accel`` (article Eq. 13 / 15), then ``gravity`` is
subtracted from world z.  Gravity convention: a DC-coupled accelerometer at rest measures the
specific force, +1 g *up* along world +z; with ``gravity = 1.0`` (in the acceleration units)
the published world z is the table's motion alone.  Rows flagged ``PASSTHROUGH`` get the raw
body-frame input instead (no rotation, no gravity removal).  Readings beyond ``accel_limit``
(table units) and angles beyond ``angle_limit`` (radians) are invalid input, like NaN.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from quatd.rotation import compiled, kernel
from quatd.rotation.conventions import normalize_mount, parse_order
from quatd.stream.block import Block


class Corrector:
    """Correct blocks in place: fills ``block.world`` and ORs status bits."""

    def __init__(self, order: str, sensors: int, block_size: int,
                 mount: np.ndarray | None = None, gravity: float = 0.0,
                 accel_limit: float = np.inf, angle_limit: float = np.inf) -> None:
        self.plan = kernel.make_plan(parse_order(order), sensors,
                                     None if mount is None else normalize_mount(mount, sensors),
                                     gravity=float(gravity), accel_limit=accel_limit,
                                     angle_limit=angle_limit, passthrough=True)
        self.scratch = np.empty(kernel.SCRATCH_PER_SAMPLE * min(block_size, kernel.CHUNK))
        #: the block ``warm`` was given and its kernel, bound to its types
        #: (``quatd.rotation.compiled``)
        self._block: Block | None = None
        self._kernel: Callable[..., int] | None = None

    def __call__(self, block: Block) -> int:
        """Correct ``block.accel[:n]`` into ``block.world``; returns the invalid-sample count."""
        kern = self._kernel if block is self._block else None
        return (kern or _dispatcher(block))(block.quat if block.use_quat else block.angles,
                                            block.accel, block.world, block.status, block.n,
                                            self.plan, self.scratch)

    def warm(self, block: Block) -> None:
        """Load the kernel for this block's types and bind it to them (call before reporting
        ready): later calls with this block skip Numba's per-call type dispatch."""
        n, block.n = block.n, 1
        try:
            self._kernel = compiled.bind(_dispatcher(block),
                                         block.quat if block.use_quat else block.angles,
                                         block.accel, block.world, block.status, block.n,
                                         self.plan, self.scratch)
            self._block = block
            self(block)
        finally:
            block.n = n
            block.status[:] = 0


def _dispatcher(block: Block) -> Callable[..., int]:
    """The block kernel for ``block``'s attitude: quaternions (time join) or angles."""
    return kernel.correct_block_quat if block.use_quat else kernel.correct_block
