"""The corrector, the pipeline's first stage: the Numba kernel over a block, mounting folded in.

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
from quatd.stream.config import AssemblerConfig, Strict, TableConfig
from quatd.stream.metrics import Counters
from quatd.stream.plugins import Stage


class Corrector(Stage):
    """Correct blocks in place: fills ``world`` and ORs ``INVALID_INPUT`` into ``status``;
    the invalid samples are counted in the pipeline's ``invalid``."""

    class Config(Strict):
        pass

    def __init__(self, table: TableConfig, assembler: AssemblerConfig,
                 counters: Counters | None = None) -> None:
        super().__init__(self.Config(), table)
        self.plan = correction_plan(table.order, table.sensors, table.mount_quaternions(),
                                    float(table.gravity), assembler.accel_limit,
                                    assembler.angle_limit_deg)
        self.scratch = np.empty(kernel.SCRATCH_PER_SAMPLE * min(table.block_size, kernel.CHUNK))
        #: ``[table] angle_permutation`` / ``angle_signs``: the received columns become
        #: (roll, pitch, yaw) here, in place, once (a time join maps them itself, before
        #: its quaternions)
        self.angle_map = table.angle_map
        self.totals = counters or Counters()
        #: per block slot: the kernel bound to that block's types (``quatd.rotation.compiled``)
        self._kernels: list[Callable[..., int] | None] = []

    def process(self, block: Block) -> None:
        """Correct ``block.accel[:n]`` into ``block.world``; the invalid samples are added
        to the totals (the pipeline's ``invalid``)."""
        kernels, slot = self._kernels, block.slot
        kern = kernels[slot] if slot < len(kernels) else None
        if block.use_quat:
            att = block.quat
        else:
            att = block.angles
            if self.angle_map is not None:
                kernel.map_angles(att, block.n, *self.angle_map)
        self.totals.invalid += (kern or _dispatcher(block))(
            att, block.accel, block.world, block.status, block.n, self.plan, self.scratch)

    def warm(self, block: Block) -> None:
        """Load the kernel for this block's types and bind it to them: later calls with this
        block skip Numba's per-call type dispatch."""
        n, block.n = block.n, 1
        try:
            kern = compiled.bind(_dispatcher(block),
                                 block.quat if block.use_quat else block.angles,
                                 block.accel, block.world, block.status, block.n,
                                 self.plan, self.scratch)
            kern(block.quat if block.use_quat else block.angles, block.accel, block.world,
                 block.status, block.n, self.plan, self.scratch)
            if self.angle_map is not None:
                kernel.map_angles(block.angles, block.n, *self.angle_map)
            while len(self._kernels) <= block.slot:
                self._kernels.append(None)
            self._kernels[block.slot] = kern
        finally:
            block.n = n
            block.status[:] = 0


def correction_plan(order: str, sensors: int, mount: object | None = None,
                    gravity: float = 0.0, accel_limit: float = np.inf,
                    angle_limit_deg: float = np.inf) -> np.ndarray:
    """The block kernel's plan for a table: what the daemon's corrector runs, and what
    offline correction (``quatd.offline``) runs to give the same output bit for bit.

    ``mount`` (K, 4) scalar-first quaternions or None, ``gravity`` and ``accel_limit`` in
    the acceleration units, ``angle_limit_deg`` in degrees; rows flagged ``PASSTHROUGH``
    keep their body-frame input.
    """
    return kernel.make_plan(
        parse_order(order), sensors,
        None if mount is None else normalize_mount(mount, sensors),
        gravity=float(gravity), accel_limit=accel_limit,
        angle_limit=np.radians(angle_limit_deg), passthrough=True)


def _dispatcher(block: Block) -> Callable[..., int]:
    """The block kernel for ``block``'s attitude: quaternions (time join) or angles."""
    return kernel.correct_block_quat if block.use_quat else kernel.correct_block
