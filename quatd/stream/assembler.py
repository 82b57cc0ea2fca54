"""Assemblers: join accelerometer and attitude readings into samples and write them into blocks.

Two joins (``[assembler] join``):

``seq``  Frames carry a sample sequence number.  A sample is written as soon as all K
         sensors and its attitude have arrived, in sequence order.  Readings may arrive
         late or reordered by up to ``reorder_window`` samples; after that an incomplete
         sample is resolved: no accelerometer reading at all is a *gap* (counted, the next
         sample gets ``GAP_BEFORE``); missing sensors become NaN (``MISSING_SENSOR``); a
         missing attitude is replaced by the last one (``HELD``) while it is younger than
         ``stale_timeout_s``, else ``STALE`` and ``stale_policy`` applies.  A counter that
         jumps out of the window is a candidate, never followed on one reading: forward
         when the next number follows it, backward (a restart) once it has counted on for
         ``restart_confirm_s`` of receive time with nothing of the old count in between.
         So a late duplicate, a corrupted counter or garbage is dropped and counted
         (``unconfirmed``), never published again.

``time`` Frames carry timestamps (same clock for both streams).  Each accelerometer sample's
         attitude is slerp-interpolated between the attitude readings around it
         (``INTERPOLATED``, the article's slerp), extrapolated from the last two for at most
         ``extrapolate_limit_s`` (``EXTRAPOLATED``), held within ``stale_timeout_s``
         (``HELD``), and past that ``STALE`` with ``stale_policy``.  A sample may wait up to
         ``max_wait_s`` for a later attitude reading so it can be interpolated.  A clock
         that restarted is followed by the seq join's rule for restarts.

Stale policies: ``hold`` keeps using the last attitude (flagged ``STALE``); ``passthrough``
publishes the uncorrected body-frame values (``STALE|PASSTHROUGH``); ``drop`` publishes
nothing for the sample (counted in ``dropped``; the next published sample has
``GAP_BEFORE``).  With no attitude ever received, ``hold`` falls back to ``passthrough``.

Range checks (``accel_limit``, ``angle_limit_deg``) happen in the kernel, with the NaN / Inf
checks: such a sample is flagged ``INVALID_INPUT`` and its outputs are NaN.  (The time join
turns attitude into quaternions on arrival, so there an angle beyond the limit becomes a NaN
quaternion, with the same result.)

Nothing here allocates per sample: rings and blocks are preallocated.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable

import numba as nb
import numpy as np
from numba.core import types as nbt

from quatd.rotation import kernel
from quatd.rotation.conventions import parse_order
from quatd.stream.block import Block
from quatd.stream.config import AssemblerConfig, TableConfig
from quatd.stream.metrics import Counters
from quatd.stream.status import Status

_NAN = float("nan")
_STALE = int(Status.STALE)
_HELD = int(Status.HELD)
_GAP = int(Status.GAP_BEFORE)
_PASS = int(Status.PASSTHROUGH)
_MISSING = int(Status.MISSING_SENSOR)
_INTERP = int(Status.INTERPOLATED)
_EXTRAP = int(Status.EXTRAPOLATED)


def slerp(q0: tuple, q1: tuple, u: float) -> tuple[float, float, float, float]:
    """Spherical linear interpolation of unit quaternions (article: slerp(q1, q2, t)).

    ``sin((1-u)θ)/sin θ · q0 + sin(uθ)/sin θ · q1`` with ``cos θ = q0·q1`` along the shorter
    arc (``q1`` is negated when ``q0·q1 < 0``, the same rotation).  ``u`` outside [0, 1]
    extrapolates along the same geodesic.  θ is computed as ``2·atan2(|q0-q1|, |q0+q1|)``,
    accurate for nearly equal quaternions, where the formula tends to linear interpolation.
    """
    a0, b0, c0, d0 = q0
    a1, b1, c1, d1 = q1
    if a0 * a1 + b0 * b1 + c0 * c1 + d0 * d1 < 0.0:
        a1, b1, c1, d1 = -a1, -b1, -c1, -d1
    diff = math.sqrt((a0 - a1) ** 2 + (b0 - b1) ** 2 + (c0 - c1) ** 2 + (d0 - d1) ** 2)
    summ = math.sqrt((a0 + a1) ** 2 + (b0 + b1) ** 2 + (c0 + c1) ** 2 + (d0 + d1) ** 2)
    theta = 2.0 * math.atan2(diff, summ)  # angle between the 4-vectors
    s = math.sin(theta)
    if s < 1e-12:
        w0, w1 = 1.0 - u, u
    else:
        w0, w1 = math.sin((1.0 - u) * theta) / s, math.sin(u * theta) / s
    a, b, c, d = w0 * a0 + w1 * a1, w0 * b0 + w1 * b1, w0 * c0 + w1 * c1, w0 * d0 + w1 * d1
    n = math.sqrt(a * a + b * b + c * c + d * d)
    return a / n, b / n, c / n, d / n


class SeqUnwrapper:
    """Turns a wrapping ``bits``-wide counter into a monotonically increasing int.

    A step backwards of less than half the range is taken as reordering (a smaller
    unwrapped value); anything else as forward progress across the wrap.
    """

    def __init__(self, bits: int) -> None:
        self.mod = 1 << bits
        self.last: int | None = None
        self.base = 0

    def __call__(self, raw: int) -> int:
        raw %= self.mod
        if self.last is None:
            self.last = raw
            return raw
        delta = (raw - self.last) % self.mod
        if delta >= self.mod // 2:  # behind the newest: reordered or late
            return self.base + self.last - (self.mod - delta)
        if raw < self.last:
            self.base += self.mod
        self.last = raw
        return self.base + raw


class _Base:
    """Shared state: the target block, unit conversion, limits and counters."""

    def __init__(self, table: TableConfig, cfg: AssemblerConfig, block: Block,
                 on_full: Callable[[], None], counters: Counters) -> None:
        self.table = table
        self.cfg = cfg
        self.block = block
        #: the block's seq, t and recv_ns as memoryviews (the block is never reallocated)
        self._row_views = (memoryview(block.seq), memoryview(block.t),
                           memoryview(block.recv_ns))
        self.on_full = on_full
        self.c = counters
        self.k = table.sensors
        self.full_mask = (1 << self.k) - 1
        self.scale = table.angle_scale
        self.angle_limit = math.radians(cfg.angle_limit_deg)
        self.signs = parse_order(table.order)

    def _angles_rad(self, r: float, p: float, y: float) -> tuple[float, float, float]:
        s = self.scale
        return r * s, p * s, y * s

    def wanted(self) -> int:
        """Samples still missing from the current block (see ``Readings.wanted``)."""
        b = self.block
        return b.size - b.n

    def in_order(self) -> tuple[int, Block] | None:
        """None: this join takes no sample written by its source (see ``Readings.in_order``)."""
        return None

    def _commit(self) -> None:
        b = self.block
        b.n += 1
        self.c.samples_out += 1
        if b.n >= b.size:
            self.on_full()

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
            sigs.append(nbt.void(src(nbt.int64, 1), src(nbt.float64, 1), src(acc_in, 3),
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
    checked here (compiled code does not check indices): ``ValueError`` if they disagree."""
    if (accel.shape[1] != b_accel.shape[1] or accel.shape[2] != 3 or angles.shape[1] != 3
            or min(seq.shape[0], t.shape[0], accel.shape[0], angles.shape[0]) < src + count
            or b_seq.shape[0] < dst + count or b_accel.shape[0] < dst + count
            or b_angles.shape[0] < dst + count or b_t.shape[0] < dst + count
            or b_recv.shape[0] < dst + count or src < 0 or dst < 0):
        raise ValueError("copy_rows: the rows or shapes do not fit the block")
    for i in range(count):
        s, d = src + i, dst + i
        b_seq[d] = seq[s]
        b_t[d] = t[s]
        b_recv[d] = recv_ns
        for m in range(accel.shape[1]):
            for a in range(3):
                b_accel[d, m, a] = accel[s, m, a]
        for a in range(3):
            b_angles[d, a] = angles[s, a] * scale


class SeqAssembler(_Base):
    """Join by sequence counter (see the module docstring)."""

    def __init__(self, table: TableConfig, cfg: AssemblerConfig, block: Block,
                 on_full: Callable[[], None], counters: Counters) -> None:
        super().__init__(table, cfg, block, on_full, counters)
        self.window = cfg.reorder_window
        size = 16
        while size < 2 * self.window + 2:
            size *= 2
        self.ring = size
        self.rmask = size - 1
        # per-slot scalars are Python lists: an element access costs a third of a NumPy one
        self.tag = [-1] * size
        self.mask = [0] * size
        self.done = [False] * size
        self.has_att = [False] * size
        self.t = [0.0] * size
        self.recv = [0] * size
        self.acc = np.full((size, self.k, 3), np.nan)
        self.att = np.zeros((size, 3))
        self.next_seq: int | None = None
        self.max_seq = -1
        self.pending_gap = False
        self.held: tuple[float, float, float] | None = None  # radians
        self.held_t = 0.0
        #: a counter jump not yet confirmed: (first seq, latest seq, receive ns of the
        #: first, backward) (see ``_jump_confirmed``)
        self._jump: tuple[int, int, int, bool] | None = None
        self._confirm_ns = int(cfg.restart_confirm_s * 1e9)

    # -- intake ---------------------------------------------------------------------------

    def _slot(self, seq: int | None, recv_ns: int = 0) -> int:
        """Ring index for ``seq``, claiming the slot; -1 if the reading is to be ignored."""
        if seq is None:
            self.c.late += 1  # a seq join cannot place a frame without a counter
            return -1
        if self.next_seq is None:
            self.next_seq = seq
            self.max_seq = seq - 1
        elif seq < self.next_seq:
            idx = seq & self.rmask
            if self.tag[idx] == seq and self.done[idx]:  # already published: a duplicate
                self.c.duplicates += 1
                return -1
            if self.next_seq - seq <= self.ring:
                self.c.late += 1
                return -1
            if not self._jump_confirmed(seq, recv_ns, backward=True):
                return -1
            self.flush()  # the counter restarted: deliver what the old count left pending
            self.c.resyncs += 1
            self._clear_ring()  # no slot of the old count may be taken for the new one
            self.next_seq = seq
            self.max_seq = seq - 1
            self.pending_gap = True
        elif seq >= self.next_seq + self.ring:
            if not self._jump_confirmed(seq, recv_ns, backward=False):
                return -1
            self._drain(force_until=self.max_seq)  # resolve what is pending, then jump
            if seq >= self.next_seq + self.ring:
                missing = seq - self.next_seq
                self.c.gaps += missing
                self.c.gap_events += 1
                self.pending_gap = True
                self.next_seq = seq
                self.max_seq = max(self.max_seq, seq - 1)
        elif self._jump is not None:
            self._jump = None  # the count goes on: the jump was a stray reading
        idx = seq & self.rmask
        if self.tag[idx] != seq:
            self.tag[idx] = seq
            self.mask[idx] = 0
            self.has_att[idx] = False
            self.done[idx] = False
            self.acc[idx] = np.nan
        if seq < self.max_seq:
            self.c.reordered += 1
        elif seq > self.max_seq:
            self.max_seq = seq
        return idx

    def _jump_confirmed(self, seq: int, recv_ns: int, backward: bool) -> bool:
        """Whether a counter that left the window (``seq`` beyond ``ring`` samples of the
        next expected one) is to be followed; False: the reading is dropped and counted.

        A jump is followed only once the new count proves itself: forward, when the next
        number follows it; backward (a restart), when it has counted on consecutively for
        ``restart_confirm_s`` of receive time with nothing of the old count in between.  A
        late duplicate (however many samples it holds, they arrive at once), a corrupted
        counter or garbage never passes; the first ``restart_confirm_s`` after a real restart
        are the price (counted in ``unconfirmed``, the first sample followed has
        ``GAP_BEFORE``).
        """
        now = recv_ns or time.monotonic_ns()
        jump = self._jump
        if jump is not None and jump[3] == backward and jump[1] <= seq <= jump[1] + 1:
            first, _, since, _ = jump
            self._jump = (first, seq, since, backward)
            if seq > first and (not backward or now - since >= self._confirm_ns):
                self._jump = None
                return True
        else:  # a new candidate (replacing any other: that one did not go on)
            self._jump = (seq, seq, now, backward)
        self.c.unconfirmed += 1
        return False

    def _clear_ring(self) -> None:
        for i in range(self.ring):
            self.tag[i] = -1
            self.done[i] = False

    def accel(self, seq: int | None, t: float, sensor: int, x: float, y: float, z: float,
              recv_ns: int = 0) -> None:
        idx = self._slot(seq, recv_ns)
        if idx < 0:
            return
        bit = 1 << sensor
        if self.mask[idx] & bit:
            self.c.duplicates += 1
            return
        if self.mask[idx] == 0:
            self.c.samples_in += 1
        a = self.acc[idx, sensor]
        a[0] = x
        a[1] = y
        a[2] = z
        self.mask[idx] |= bit
        self.t[idx] = t
        self.recv[idx] = recv_ns or time.monotonic_ns()
        self._drain()

    def accel_all(self, seq: int | None, t: float, values: np.ndarray, recv_ns: int = 0) -> None:
        """All K sensors of one sample in one reading (a duplicate frame counts once)."""
        idx = self._slot(seq, recv_ns)
        if idx < 0:
            return
        if self.mask[idx]:
            if self.mask[idx] == self.full_mask:
                self.c.duplicates += 1
                return
            for m in range(self.k):  # some sensors came separately: take the others
                if not self.mask[idx] & (1 << m):
                    v = values[m]
                    self.accel(seq, t, m, float(v[0]), float(v[1]), float(v[2]), recv_ns)
            return
        self.c.samples_in += 1
        self.acc[idx] = values
        self.mask[idx] = self.full_mask
        self.t[idx] = t
        self.recv[idx] = recv_ns or time.monotonic_ns()
        self._drain()

    def attitude(self, seq: int | None, t: float, roll: float, pitch: float, yaw: float,
                 recv_ns: int = 0) -> None:
        idx = self._slot(seq, recv_ns)
        if idx < 0:
            return
        if self.has_att[idx]:
            self.c.duplicates += 1
            return
        r, p, y = self._angles_rad(roll, pitch, yaw)
        at = self.att[idx]
        at[0] = r
        at[1] = p
        at[2] = y
        self.has_att[idx] = True
        if self.mask[idx] == 0:
            self.t[idx] = t
        rn = recv_ns or time.monotonic_ns()
        if rn > self.recv[idx]:
            self.recv[idx] = rn
        self._drain()

    def sample(self, seq: int | None, t: float, values: np.ndarray, roll: float, pitch: float,
               yaw: float, recv_ns: int = 0) -> None:
        """One complete sample from one frame; the next in sequence goes straight to the block."""
        if seq is None or seq != self.next_seq or self.max_seq != seq - 1:
            super().sample(seq, t, values, roll, pitch, yaw, recv_ns)
            return
        b = self.block
        r = b.n
        b.accel[r] = values
        sc = self.scale
        b.angles[r] = (roll * sc, pitch * sc, yaw * sc)
        self.commit_in_order(seq, t, recv_ns or time.monotonic_ns())

    def in_order(self) -> tuple[int, Block] | None:
        """(seq, block) while the next sample in sequence, with nothing pending, would go
        straight into ``block`` row ``block.n`` (see ``Readings.in_order``)."""
        s = self.next_seq
        return (s, self.block) if s is not None and self.max_seq == s - 1 else None

    def commit_in_order(self, seq: int, t: float, recv_ns: int) -> None:
        """Sample ``seq`` (the one ``in_order`` named) is in block row ``block.n``: its
        accelerations and angles (radians) are written; record it, publish a full block."""
        b = self.block
        r = b.n
        seq_row, t_row, recv_row = self._row_views
        seq_row[r] = seq  # through memoryviews: half the cost of NumPy's scalar setitem
        t_row[r] = t
        recv_row[r] = recv_ns
        if self.pending_gap:
            b.status[r] = _GAP
            self.pending_gap = False
        b.n = r + 1
        if b.n < b.size:
            self._record_in_order(seq, t, b.angles[r].tolist())
            return
        try:  # the block's last sample: publish first, book-keeping after (off the latency;
            # publishing leaves the block's rows as they are: sinks only read them, and
            # ``Block.reset`` clears the fill count and status bits)
            self.on_full()
        finally:
            self._record_in_order(seq, t, b.angles[r].tolist())

    def _record_in_order(self, seq: int, t: float, held: list[float]) -> None:
        """The assembler's state after in-order sample ``seq`` went into the block."""
        self.held = (held[0], held[1], held[2])
        self.held_t = t
        self.next_seq = seq + 1
        self.max_seq = seq
        idx = seq & self.rmask  # published: a repeat of it is a duplicate, not late
        self.tag[idx] = seq
        self.done[idx] = True
        c = self.c
        c.samples_in += 1
        c.samples_out += 1

    def samples(self, seq: np.ndarray, t: np.ndarray, accel: np.ndarray, angles: np.ndarray,
                recv_ns: int = 0) -> None:
        """Bulk intake.  Contiguous, in-order, complete samples with nothing pending are
        copied straight into blocks (vectorised); anything else goes sample by sample."""
        n = len(t)
        if n == 0:
            return
        numbers = seq.tolist()  # Python ints: cheaper than NumPy for a block's few checks
        s0 = numbers[0]
        contiguous = (self.next_seq is None or (s0 == self.next_seq
                                                and self.max_seq == s0 - 1))
        if not contiguous or numbers != list(range(s0, s0 + n)):
            super().samples(seq, t, accel, angles, recv_ns)
            return
        rn = recv_ns or time.monotonic_ns()
        b = self.block
        done = 0
        while done < n:
            r = b.n
            take = min(n - done, b.size - r)
            try:
                copy_rows(seq, t, accel, angles, self.scale, rn, done, take, b.seq, b.t,
                          b.recv_ns, b.accel, b.angles, r)
            except TypeError:  # a plugin's arrays of other types: NumPy does the same
                sl, to = slice(done, done + take), slice(r, r + take)
                b.seq[to], b.t[to], b.recv_ns[to], b.accel[to] = seq[sl], t[sl], rn, accel[sl]
                np.multiply(angles[sl], self.scale, out=b.angles[to])
            if self.pending_gap:
                b.status[r] |= _GAP
                self.pending_gap = False
            b.n = r + take
            done += take
            self.c.samples_in += take
            self.c.samples_out += take
            if b.n >= b.size:
                self.on_full()
        last = angles[n - 1]
        self.held = (float(last[0]) * self.scale, float(last[1]) * self.scale,
                     float(last[2]) * self.scale)
        self.held_t = float(t[n - 1])
        self.next_seq = s0 + n
        self.max_seq = s0 + n - 1
        tag, done, mask = self.tag, self.done, self.rmask
        for s in range(max(s0, s0 + n - self.ring), s0 + n):  # published (see above)
            tag[s & mask] = s
            done[s & mask] = True

    # -- output ---------------------------------------------------------------------------

    def _drain(self, force_until: int | None = None) -> None:
        """Write every sample that is complete, or whose wait is over, in sequence order."""
        full = self.full_mask
        while self.next_seq is not None and self.next_seq <= self.max_seq:
            s = self.next_seq
            idx = s & self.rmask
            present = self.tag[idx] == s
            if present and self.mask[idx] == full and self.has_att[idx]:
                self._emit(idx, s, 0)
            elif (force_until is not None and s <= force_until) or (
                    self.max_seq - s >= self.window):
                self._resolve(idx, s, present)
            else:
                break
            self.next_seq = s + 1

    def flush(self) -> None:
        """Resolve every pending sample now (idle timeout, end of stream, shutdown)."""
        if self.next_seq is not None:
            self._drain(force_until=self.max_seq)

    def _resolve(self, idx: int, s: int, present: bool) -> None:
        if not present or self.mask[idx] == 0:  # nothing from the accelerometers: a gap
            if present and self.has_att[idx]:
                self._hold_from(idx)
            if not self.pending_gap:
                self.c.gap_events += 1
            self.c.gaps += 1
            self.pending_gap = True
            if present:
                self.done[idx] = True
            return
        status = 0
        if self.mask[idx] != self.full_mask:
            status |= _MISSING
            self.c.missing_sensor += 1
        if self.has_att[idx]:
            self._emit(idx, s, status)
            return
        if self.held is not None and self.t[idx] - self.held_t <= self.cfg.stale_timeout_s:
            self.c.held += 1
            self._emit(idx, s, status | _HELD, self.held)
            return
        self.c.stale += 1
        policy = self.cfg.stale_policy
        if policy == "drop":
            self.c.dropped += 1
            self.pending_gap = True
            self.done[idx] = True
            return
        if policy == "hold" and self.held is not None:
            self._emit(idx, s, status | _STALE, self.held)
            return
        self.c.passthrough += 1
        self._emit(idx, s, status | _STALE | _PASS, (0.0, 0.0, 0.0))

    def _hold_from(self, idx: int) -> None:
        a = self.att[idx]
        self.held = (float(a[0]), float(a[1]), float(a[2]))
        self.held_t = float(self.t[idx])

    def _emit(self, idx: int, s: int, status: int,
              att: tuple[float, float, float] | None = None) -> None:
        b = self.block
        r = b.n
        b.seq[r] = s
        b.t[r] = self.t[idx]
        b.recv_ns[r] = self.recv[idx]
        b.accel[r] = self.acc[idx]
        if att is None:
            b.angles[r] = self.att[idx]
            self._hold_from(idx)
        else:
            ang = b.angles[r]
            ang[0] = att[0]
            ang[1] = att[1]
            ang[2] = att[2]
        if self.pending_gap:
            status |= _GAP
            self.pending_gap = False
        b.status[r] = status
        self.done[idx] = True
        self._commit()


class TimeAssembler(_Base):
    """Join by timestamp with slerp of the attitude (see the module docstring)."""

    ATT_KEEP = 64

    def __init__(self, table: TableConfig, cfg: AssemblerConfig, block: Block,
                 on_full: Callable[[], None], counters: Counters) -> None:
        super().__init__(table, cfg, block, on_full, counters)
        if not block.use_quat:
            raise ValueError("time join needs a block with use_quat=True")
        self.period = 1.0 / table.sample_rate_hz
        # attitude readings (t, q) in time order; prev = the last one dropped from the left
        self.att: deque[tuple[float, tuple[float, float, float, float]]] = deque()
        self.prev: tuple[float, tuple[float, float, float, float]] | None = None
        cap = 16
        while cap < 4 + 2 * int(cfg.max_wait_s * table.sample_rate_hz):
            cap *= 2
        self.cap = cap
        self.p_t = np.zeros(cap)
        self.p_seq = np.full(cap, -1, dtype=np.int64)
        self.p_recv = np.zeros(cap, dtype=np.int64)
        self.p_acc = np.full((cap, self.k, 3), np.nan)
        self.p_mask = np.zeros(cap, dtype=np.int64)
        self.p_status = np.zeros(cap, dtype=np.int64)
        self.head = 0  # oldest pending
        self.tail = 0  # next free; the open (filling) sample is tail - 1 when ``open``
        self.open = False
        self.last_t: float | None = None
        self.last_seq: int | None = None
        self.pending_gap = False  # a gap was seen in the input before the next sample
        self.dropped_gap = False  # a sample was dropped (stale policy) before the next output
        self.rejected: tuple[int | None, float] | None = None  # the last refused sample
        #: a step back in time not yet confirmed as a restart: (latest t, latest seq,
        #: receive ns of the first); attitude readings of that new clock are kept aside
        self._jump: tuple[float, int | None, int] | None = None
        self._jump_att: deque[tuple[float, tuple[float, float, float, float]]] = deque()
        self._confirm_ns = int(cfg.restart_confirm_s * 1e9)

    # -- intake ---------------------------------------------------------------------------

    def accel(self, seq: int | None, t: float, sensor: int, x: float, y: float, z: float,
              recv_ns: int = 0) -> None:
        if self.open:
            cur = (self.tail - 1) & (self.cap - 1)
            same = (seq == self.p_seq[cur]) if seq is not None else (t == self.p_t[cur])
            if not same:
                self._close()
        if not self.open:
            if (seq, t) == self.rejected:
                return  # another sensor of a sample already refused (and counted once)
            if not self._start(seq, t, recv_ns):
                self.rejected = (seq, t)
                return
        cur = (self.tail - 1) & (self.cap - 1)
        bit = 1 << sensor
        if self.p_mask[cur] & bit:
            self.c.duplicates += 1
            return
        a = self.p_acc[cur, sensor]
        a[0] = x
        a[1] = y
        a[2] = z
        self.p_mask[cur] |= bit
        if self.p_mask[cur] == self.full_mask:
            self._close()

    def _start(self, seq: int | None, t: float, recv_ns: int) -> bool:
        """Open a new pending sample at time ``t``; False if it must be dropped."""
        if self.last_t is not None:
            if t < self.last_t or (seq is not None and self.last_seq is not None
                                   and seq <= self.last_seq):
                if self._restart_confirmed(seq, t, recv_ns):
                    self._resync()
                    return self._start(seq, t, recv_ns)
                if seq is not None and self.last_seq is not None and seq <= self.last_seq:
                    self.c.late += 1
                else:
                    self.c.time_backwards += 1
                return False
            self._jump = None  # the clock goes on: any step back was a stray sample
            if t == self.last_t:
                self.c.duplicates += 1
                return False
            if seq is not None and self.last_seq is not None:
                missing = seq - self.last_seq - 1
            else:
                missing = round((t - self.last_t) / self.period) - 1
            if missing > 0:
                self.c.gaps += missing
                self.c.gap_events += 1
                self.pending_gap = True
        if ((self.tail - self.head) & (self.cap - 1)) == self.cap - 1:  # ring full
            self._drain(force=1)
        cur = self.tail
        self.p_t[cur] = t
        self.p_seq[cur] = -1 if seq is None else seq
        self.p_recv[cur] = recv_ns or time.monotonic_ns()
        self.p_acc[cur] = np.nan
        self.p_mask[cur] = 0
        self.p_status[cur] = _GAP if self.pending_gap else 0
        self.pending_gap = False
        self.tail = (cur + 1) & (self.cap - 1)
        self.open = True
        self.last_t = t
        self.last_seq = seq
        self.c.samples_in += 1
        return True

    def _restart_confirmed(self, seq: int | None, t: float, recv_ns: int) -> bool:
        """Whether a sample behind the last one starts a restarted clock to follow (see
        ``SeqAssembler._jump_confirmed``): its samples must go on, each later than the one
        before (and, with counters, the next number), for ``restart_confirm_s`` of receive
        time with nothing of the old clock in between.  A late or duplicated sample never
        does; the restart's first ``restart_confirm_s`` are counted as ``time_backwards``."""
        now = recv_ns or time.monotonic_ns()
        jump = self._jump
        if jump is not None and t > jump[0] and (seq is None or jump[1] is None
                                                 or seq == jump[1] + 1):
            self._jump = (t, seq, jump[2])
            if now - jump[2] >= self._confirm_ns:
                self._jump = None
                return True
            return False
        self._jump = (t, seq, now)
        return False

    def _resync(self) -> None:
        """Follow a restarted clock: deliver the old one's pending samples, then start over
        with the attitude readings kept aside for the new one."""
        self.flush()
        self.open = False
        self.c.resyncs += 1
        self.last_t = self.last_seq = None
        self.rejected = None
        self.att, self._jump_att = self._jump_att, deque()
        self.prev = None
        self.pending_gap = True

    def _close(self) -> None:
        cur = (self.tail - 1) & (self.cap - 1)
        if self.p_mask[cur] != self.full_mask:
            self.p_status[cur] |= _MISSING
            self.c.missing_sensor += 1
        self.open = False
        self._drain()

    def attitude(self, seq: int | None, t: float, roll: float, pitch: float, yaw: float,
                 recv_ns: int = 0) -> None:
        if self.att and t <= self.att[-1][0]:
            if t == self.att[-1][0]:
                self.c.duplicates += 1
                return
            self.c.late += 1
            # perhaps the first readings of a restarted clock: kept aside (a later reading
            # of the running clock discards them), taken up if the restart is confirmed
            aside = self._jump_att
            if aside and t <= aside[-1][0]:
                aside.clear()
            aside.append((t, self._quat(roll, pitch, yaw)))
            if len(aside) > self.ATT_KEEP:
                aside.popleft()
            return
        if self._jump_att:
            self._jump_att.clear()
        self.att.append((t, self._quat(roll, pitch, yaw)))
        if len(self.att) > self.ATT_KEEP:
            self.prev = self.att.popleft()
        self._drain()

    def _quat(self, roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
        """The attitude reading (table units) as a quaternion; NaN beyond the angle limit
        (the kernel flags every sample that uses it)."""
        r, p, y = self._angles_rad(roll, pitch, yaw)
        lim = self.angle_limit
        if abs(r) > lim or abs(p) > lim or abs(y) > lim:
            r = _NAN
        return kernel.euler_quat(r, p, y, *self.signs)

    # -- output ---------------------------------------------------------------------------

    def _newest_t(self) -> float:
        return self.last_t if self.last_t is not None else -math.inf

    def _drain(self, force: int = 0) -> None:
        """Emit pending samples whose attitude can be resolved (``force``: at least that many)."""
        mask = self.cap - 1
        while self.head != self.tail:
            if self.open and ((self.head + 1) & mask) == self.tail:
                if force <= 0:
                    break  # the open sample is still filling
                self.open = False
                self.p_status[self.head] |= _MISSING
                self.c.missing_sensor += 1
            h = self.head
            t = self.p_t[h]
            # drop attitude readings no longer needed: keep att[0].t <= t < att[1].t
            while len(self.att) >= 2 and self.att[1][0] <= t:
                self.prev = self.att.popleft()
            waited = self._newest_t() - t >= self.cfg.max_wait_s
            have_after = bool(self.att) and self.att[-1][0] >= t
            if not (have_after or waited or force > 0):
                break
            self._resolve(h, t)
            self.head = (h + 1) & mask
            force -= 1

    def flush(self) -> None:
        """Resolve every pending sample now (idle timeout, end of stream, shutdown)."""
        pending = (self.tail - self.head) & (self.cap - 1)
        if pending:
            self._drain(force=pending)

    def _resolve(self, h: int, t: float) -> None:
        status = int(self.p_status[h])
        att = self.att
        q: tuple[float, float, float, float] | None = None
        if att and att[0][0] <= t:
            t0, q0 = att[0]
            if t0 == t:
                q = q0
            elif len(att) >= 2:  # att[0].t < t < att[1].t
                t1, q1 = att[1]
                q = slerp(q0, q1, (t - t0) / (t1 - t0))
                status |= _INTERP
                self.c.interpolated += 1
            else:  # t beyond the newest attitude
                age = t - t0
                if age <= self.cfg.extrapolate_limit_s and self.prev is not None:
                    tp, qp = self.prev
                    q = slerp(qp, q0, (t - tp) / (t0 - tp))
                    status |= _EXTRAP
                    self.c.extrapolated += 1
                elif age <= self.cfg.stale_timeout_s:
                    q = q0
                    status |= _HELD
                    self.c.held += 1
        elif att and att[0][0] - t <= self.cfg.extrapolate_limit_s:
            q = att[0][1]  # sample slightly before the first attitude reading
            status |= _EXTRAP
            self.c.extrapolated += 1
        if q is None:
            self.c.stale += 1
            policy = self.cfg.stale_policy
            newest = att[-1][1] if att else None
            if policy == "drop":
                self.c.dropped += 1
                self.dropped_gap = True
                return
            if policy == "hold" and newest is not None:
                q = newest
                status |= _STALE
            else:
                self.c.passthrough += 1
                q = (1.0, 0.0, 0.0, 0.0)
                status |= _STALE | _PASS
        self._emit(h, q, status)

    def _emit(self, h: int, q: tuple[float, float, float, float], status: int) -> None:
        b = self.block
        r = b.n
        b.seq[r] = self.p_seq[h]
        b.t[r] = self.p_t[h]
        b.recv_ns[r] = self.p_recv[h]
        b.accel[r] = self.p_acc[h]
        bq = b.quat[r]
        bq[0] = q[0]
        bq[1] = q[1]
        bq[2] = q[2]
        bq[3] = q[3]
        if self.dropped_gap:  # a sample dropped by the stale policy just before this one
            status |= _GAP
            self.dropped_gap = False
        b.status[r] = status
        self._commit()


def make_assembler(table: TableConfig, cfg: AssemblerConfig, block: Block,
                   on_full: Callable[[], None], counters: Counters) -> SeqAssembler | TimeAssembler:
    cls = SeqAssembler if cfg.join == "seq" else TimeAssembler
    return cls(table, cfg, block, on_full, counters)
