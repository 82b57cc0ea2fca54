"""What both joins share: intake of whole samples, the block they fill, and the compiled
row copy of the bulk path (see ``quatd.stream.joins``)."""

from __future__ import annotations

import math
import time

import numba as nb
import numpy as np
from numba.core import types as nbt

from quatd.rotation.conventions import parse_order
from quatd.stream.block import Block
from quatd.stream.config import AssemblerConfig, TableConfig
from quatd.stream.metrics import Counters
from quatd.stream.pool import BlockPool
from quatd.stream.status import Status

#: the status bits the joins set, as ints (a flag enum's ``|`` costs a call on this path)
STALE = int(Status.STALE)
HELD = int(Status.HELD)
GAP = int(Status.GAP_BEFORE)
PASS = int(Status.PASSTHROUGH)
MISSING = int(Status.MISSING_SENSOR)
INTERP = int(Status.INTERPOLATED)
EXTRAP = int(Status.EXTRAPOLATED)


class Join:
    """Shared state of both joins: the pool's current block, unit conversion, limits and
    counters.  A full block goes to ``pool.full``, which hands back the next to fill."""

    def __init__(self, table: TableConfig, cfg: AssemblerConfig, pool: BlockPool,
                 counters: Counters) -> None:
        self.table = table
        self.cfg = cfg
        self.pool = pool
        self.block = pool.current
        self.c = counters
        self.k = table.sensors
        self.full_mask = (1 << self.k) - 1
        self.scale = table.angle_scale
        self.angle_limit = math.radians(cfg.angle_limit_deg)
        self.signs = parse_order(table.order)
        m = table.angle_map
        self.angle_map = None if m is None else (tuple(int(i) for i in m[0]),
                                                 tuple(float(x) for x in m[1]))

    def _angles_rad(self, r: float, p: float, y: float) -> tuple[float, float, float]:
        s = self.scale
        return r * s, p * s, y * s

    def wanted(self) -> int:
        """Samples still missing from the current block (see ``Readings.wanted``)."""
        b = self.block
        return b.size - b.n

    def ready(self) -> bool:
        """A full block waits for the loop (see ``Readings.ready``)."""
        return bool(self.pool.ready)

    def in_order(self) -> tuple[int, Block] | None:
        """None: this join takes no sample written by its source (see ``Readings.in_order``)."""
        return None

    def _bad_time(self, b: Block, r: int) -> None:
        """Row ``r``'s time is NaN or infinite: its accelerations become NaN, so the kernel
        publishes it ``INVALID_INPUT`` with NaN outputs (never a sample with a wrong time and
        status 0)."""
        b.accel[r] = np.nan
        self.c.bad_time += 1

    def _commit(self) -> None:
        b = self.block
        b.n += 1
        self.c.samples_out += 1
        if b.n >= b.size:
            self.block = self.pool.full(b)

    def _full(self) -> Block:
        """The current block is full: queue it; returns the next one (now current)."""
        self.block = b = self.pool.full(self.block)
        return b

    def samples(self, seq: np.ndarray, t: np.ndarray, accel: np.ndarray, angles: np.ndarray,
                recv_ns: int = 0) -> None:
        """Complete samples (all sensors and attitude) in bulk; see ``Readings.samples``."""
        rn = recv_ns or time.monotonic_ns()
        for r in range(len(t)):
            s = None if seq is None or seq[r] < 0 else int(seq[r])  # -1: "no counter"
            a = angles[r]  # attitude first: a time join can then use it for this sample
            self.attitude(s, float(t[r]), float(a[0]), float(a[1]), float(a[2]), rn)
            self.accel_all(s, float(t[r]), accel[r], rn)

    def sample(self, seq: int | None, t: float, values: np.ndarray, roll: float, pitch: float,
               yaw: float, recv_ns: int = 0) -> None:
        """One complete sample (all K sensors and the attitude) from one frame."""
        rn = recv_ns or time.monotonic_ns()
        self.attitude(seq, t, roll, pitch, yaw, rn)  # first, for the time join's sake
        self.accel_all(seq, t, values, rn)

    def accel_all(self, seq: int | None, t: float, values: np.ndarray, recv_ns: int = 0) -> None:
        rn = recv_ns or time.monotonic_ns()
        for m in range(self.k):
            v = values[m]
            self.accel(seq, t, m, float(v[0]), float(v[1]), float(v[2]), rn)


def _copy_rows_signatures() -> list:
    """Every signature ``copy_rows`` is called with, compiled (or loaded from the cache) at
    import: inputs of any layout, read-only or not (views of a datagram's bytes, of a
    frame layout's values), float32 or float64 readings into a float32 or float64 block."""
    def src(dt: nbt.Type, nd: int) -> nbt.Array:
        return nbt.Array(dt, nd, "A", readonly=True)

    sigs = []
    for acc_in in (nbt.float32, nbt.float64):
        for acc_out in (nbt.float32, nbt.float64):
            sigs.append(nbt.int64(src(nbt.int64, 1), src(nbt.float64, 1), src(acc_in, 3),
                                 src(nbt.float64, 2), nbt.float64, nbt.int64, nbt.int64,
                                 nbt.int64, nbt.int64[::1], nbt.float64[::1], nbt.int64[::1],
                                 acc_out[:, :, ::1], nbt.float64[:, ::1], nbt.int64))
    return sigs


@nb.njit(_copy_rows_signatures(), cache=True, nogil=True)
def copy_rows(seq, t, accel, angles, scale, recv_ns, src, count, b_seq, b_t, b_recv,
              b_accel, b_angles, dst):  # pragma: no cover - compiled
    """Rows ``src:src + count`` of complete samples into block rows ``dst:dst + count``:
    counters, times, ``recv_ns``, accelerations as they are (converted to the block's
    dtype) and angles times ``scale`` (table units → radians).  One compiled call instead
    of five NumPy slice assignments (~2 µs each after the loop has slept).  Shapes are
    checked here (compiled code does not check indices): ``ValueError`` if they disagree.
    A row whose time is not finite gets NaN accelerations (the kernel then flags it
    ``INVALID_INPUT``); returns how many rows had one."""
    if (accel.shape[1] != b_accel.shape[1] or accel.shape[2] != 3 or angles.shape[1] != 3
            or min(seq.shape[0], t.shape[0], accel.shape[0], angles.shape[0]) < src + count
            or b_seq.shape[0] < dst + count or b_accel.shape[0] < dst + count
            or b_angles.shape[0] < dst + count or b_t.shape[0] < dst + count
            or b_recv.shape[0] < dst + count or src < 0 or dst < 0):
        raise ValueError("copy_rows: the rows or shapes do not fit the block")
    bad = 0
    for i in range(count):
        s, d = src + i, dst + i
        b_seq[d] = seq[s]
        b_t[d] = t[s]
        b_recv[d] = recv_ns
        ok = np.isfinite(t[s])
        bad += not ok
        for m in range(accel.shape[1]):
            for a in range(3):
                b_accel[d, m, a] = accel[s, m, a] if ok else np.nan
        for a in range(3):
            b_angles[d, a] = angles[s, a] * scale
    return bad
