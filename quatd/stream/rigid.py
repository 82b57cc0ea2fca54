"""The rigid-body stage: the time-dependent input transformation, per sample, on the block path.

Enabled by ``[rigid_body] enabled = true`` (with every sensor's ``[table] position``), it
runs right after the corrector and adds the channels ``dof`` (x, y, z, rx, ry, rz),
``omega``, ``lever``, ``residual`` (those ``[rigid_body] channels`` names) and
``inconsistent`` (a bitmask of the sensors that disagree with the others), all in the
world frame; the math, its conventions and what it can and cannot tell apart are in
``quatd.rotation.rigid``, its block path in ``quatd.rotation.rigid_kernel``.  A sample
with a sensor flagged gets ``SENSOR_INCONSISTENT``.  Its residual limit is
``[rigid_body] residual_limit``, else 0.02 g or, for sensors noisier than it holds, what
their ``[rigid_body] noise`` needs (``quatd.rotation.rigid.stage_limit``); check-config
refuses a geometry whose angular outputs that noise would drown.

Counted (``quatd status``, Prometheus): ``inconsistent`` (samples with a sensor flagged),
``sensor_K_inconsistent`` per sensor.  One compiled call per block, nothing allocated.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from quatd.rotation import compiled, rigid, rigid_kernel
from quatd.rotation.conventions import normalize_mount, parse_order
from quatd.stream.block import Block
from quatd.stream.channels import AXES, ChannelSpec, sensors
from quatd.stream.config import RigidBodyConfig, TableConfig
from quatd.stream.plugins import Stage
from quatd.stream.status import Status

#: rows without an attitude of their own: ω cannot be had from them
_SKIP = int(Status.PASSTHROUGH | Status.STALE | Status.HELD | Status.INVALID_INPUT)
_NO_ATTITUDE = int(Status.PASSTHROUGH | Status.STALE | Status.HELD)


class RigidBodyStage(Stage):
    """See the module doc."""

    Config = RigidBodyConfig

    @classmethod
    def channels(cls, options: RigidBodyConfig, table: TableConfig) -> list[ChannelSpec]:
        k = sensors(table.sensors)
        units = table.units
        every = {
            "dof": ChannelSpec("dof", "float64", (("x", "y", "z", "rx", "ry", "rz"),),
                               f"reference point, world frame: x, y, z {units}; rx, ry, rz "
                               "rad/s^2"),
            "omega": ChannelSpec("omega", "float64", (AXES,), "world frame, rad/s"),
            "lever": ChannelSpec("lever", "float64", (k, AXES),
                                 f"each sensor moved to the reference point, world, {units}"),
            "residual": ChannelSpec("residual", "float64", (k,),
                                    f"|e_k| of the rigid-body fit, {units}"),
        }
        return [*(every[name] for name in options.channels),
                ChannelSpec("inconsistent", "uint64", (), "bitmask: sensor k flagged")]

    def __init__(self, options: RigidBodyConfig, table: TableConfig,
                 channels: object = None) -> None:
        super().__init__(options, table)
        k, size = table.sensors, table.block_size
        pos = np.asarray(table.position, dtype=np.float64) - np.asarray(options.reference)
        self.geo = rigid.make_geometry(pos, table.units)
        mount = table.mount_quaternions()
        self.mount = rigid.mount_matrices(
            None if mount is None else normalize_mount(mount, k), k)
        self.signs = parse_order(table.order)
        self.dt = 1.0 / table.sample_rate_hz
        # the residual limit: as configured, else 0.02 g or what the sensors' noise needs
        self.limit = rigid.stage_limit(self.geo, table.units, options.residual_limit,
                                          options.noise)
        self.hold = round(options.hold_s * table.sample_rate_hz)
        self.plans = {use_quat: rigid_kernel.make_plan(
            self.geo, self.mount, self.signs, self.dt, float(table.gravity),
            float(self.limit), self.hold, _NO_ATTITUDE, int(Status.GAP_BEFORE),
            int(Status.SENSOR_INCONSISTENT), use_quat) for use_quat in (False, True)}
        self.work, self.iwork = rigid_kernel.make_work(k, size)
        #: outputs of the channels not published (computed all the same)
        self.spare = {"dof": np.zeros((size, 6)), "omega": np.zeros((size, 3)),
                      "lever": np.zeros((size, k, 3)), "residual": np.zeros((size, k))}
        self._calls: list[tuple[Block, tuple, Callable[..., int]] | None] = []

    @property
    def totals(self) -> np.ndarray:
        """Samples each sensor has been flagged in (a view of the work array)."""
        k = self.table.sensors
        return self.iwork[k:2 * k]

    @property
    def scalar_blocks(self) -> tuple[int, int]:
        """Blocks the scalar rows took whole, and blocks they finished from a row on
        (``quatd.rotation.rigid_kernel``): the rest ran on the vectorised passes alone."""
        o = 2 * self.table.sensors + rigid_kernel.SCALAR_BLOCKS
        return int(self.iwork[o]), int(self.iwork[o + 1])

    def _args(self, block: Block) -> tuple:
        ch = block.channels
        out = {name: ch.get(name, self.spare[name]) for name in self.spare}
        return (block.quat if block.use_quat else block.angles, block.accel, block.status,
                block.n, self.plans[block.use_quat], self.work, self.iwork, out["dof"],
                out["omega"], out["lever"], out["residual"], ch["inconsistent"])

    def warm(self, block: Block) -> None:
        """Bind the block's arrays and load the compiled call for their types."""
        args = self._args(block)
        fn = compiled.bind(rigid_kernel.rigid_block_packed, *args)
        while len(self._calls) <= block.slot:
            self._calls.append(None)
        self._calls[block.slot] = (block, args, fn)

    def process(self, block: Block) -> None:
        calls, slot = self._calls, block.slot
        entry = calls[slot] if slot < len(calls) else None
        if entry is None or entry[0] is not block:
            self.warm(block)
            entry = calls[slot]
        _, args, fn = entry
        flagged = fn(*args[:3], block.n, *args[4:])
        if flagged:
            c = self.counters
            c["inconsistent"] = c.get("inconsistent", 0) + flagged
            for m, total in enumerate(self.totals.tolist()):
                if total:
                    c[f"sensor_{m}_inconsistent"] = total
