"""The rigid-body stage: the time-dependent input transformation, per sample, on the block path.

Enabled by ``[rigid_body] enabled = true`` (with every sensor's ``[table] position``), it
runs right after the corrector and adds the channels ``dof`` (x, y, z, rx, ry, rz),
``omega``, ``lever``, ``residual`` (those ``[rigid_body] channels`` names) and
``inconsistent`` (a bitmask of the sensors that disagree with the others), all in the
world frame; the math, its conventions and what it can and cannot tell apart are in
``quatd.rotation.rigid``.  A sample with a sensor flagged gets ``SENSOR_INCONSISTENT``.

Counted (``quatd status``, Prometheus): ``inconsistent`` (samples with a sensor flagged),
``sensor_K_inconsistent`` per sensor.  One compiled call per block, nothing allocated.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from quatd.rotation import compiled, rigid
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
        self.limit = (rigid.default_limit(table.units) if options.residual_limit is None
                      else options.residual_limit)
        self.hold = round(options.hold_s * table.sample_rate_hz)
        self.state = np.zeros(rigid.STATE_SIZE)
        self.held = np.zeros(k, dtype=np.int64)
        self.totals = np.zeros(k, dtype=np.int64)
        self.q = np.zeros((size, 4))
        self.valid = np.zeros(size, dtype=np.bool_)
        self.gap = np.zeros(size, dtype=np.bool_)
        self.omega_b = np.zeros((size, 3))
        self.y = np.zeros(3 * k)
        self.x = np.zeros(6)
        #: outputs of the channels not published (computed all the same)
        self.spare = {"dof": np.zeros((size, 6)), "omega": np.zeros((size, 3)),
                      "lever": np.zeros((size, k, 3)), "residual": np.zeros((size, k))}
        self._calls: list[tuple[Block, tuple, Callable[..., int]] | None] = []

    def _args(self, block: Block) -> tuple:
        ch = block.channels
        out = {name: ch.get(name, self.spare[name]) for name in self.spare}
        g = self.geo
        e, gx, gy, gz = self.signs
        return (block.quat if block.use_quat else block.angles, block.use_quat, block.accel,
                block.status, block.n, e, gx, gy, gz, _NO_ATTITUDE, int(Status.GAP_BEFORE),
                int(Status.SENSOR_INCONSISTENT), self.dt, self.state, self.q, self.valid,
                self.gap, self.omega_b, self.mount, g.positions, g.pinv, g.loo, g.loo_ok,
                1.0 / g.scale, float(self.table.gravity), float(self.limit), self.hold,
                self.held, out["dof"], out["omega"], out["lever"], out["residual"],
                ch["inconsistent"], self.y, self.x, self.totals)

    def warm(self, block: Block) -> None:
        """Bind the block's arrays and load the compiled call for their types."""
        args = self._args(block)
        fn = compiled.bind(rigid.rigid_block, *args)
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
        flagged = fn(*args[:4], block.n, *args[5:])
        if flagged:
            c = self.counters
            c["inconsistent"] = c.get("inconsistent", 0) + flagged
            for m, total in enumerate(self.totals.tolist()):
                if total:
                    c[f"sensor_{m}_inconsistent"] = total
