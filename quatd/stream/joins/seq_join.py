"""The sequence join: readings placed by their sample counter (see ``quatd.stream.joins``)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from quatd.stream.block import Block
from quatd.stream.config import AssemblerConfig, TableConfig
from quatd.stream.joins.base import GAP, HELD, MISSING, PASS, STALE, Join, copy_rows
from quatd.stream.metrics import Counters
from quatd.stream.pool import BlockPool

#: a finite time lies strictly between these (NaN compares false)
_FINITE_LO, _FINITE_HI = -math.inf, math.inf


class SeqAssembler(Join):
    """Join by sequence counter (see the module docstring)."""

    def __init__(self, table: TableConfig, cfg: AssemblerConfig, pool: BlockPool,
                 counters: Counters) -> None:
        super().__init__(table, cfg, pool, counters)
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
        #: the readings of a forward jump's first sample, kept until the jump is followed
        #: (then placed) or not (then counted in ``unconfirmed``): (method, arguments)
        self._kept: list[tuple[Callable[..., None], tuple]] = []
        self._keep_max = 4 * (self.k + 1)
        #: set by ``_slot`` when it held a reading back as a forward jump's first sample
        self._held_back = False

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
            jump = self._jump
            if not self._jump_confirmed(seq, recv_ns, backward=False):
                self._held_back = self._jump is not None and self._jump[0] == seq
                return -1
            first = jump[0]  # the jump's first sample, held back until now
            self._drain(force_until=self.max_seq)  # resolve what is pending, then jump
            if first >= self.next_seq + self.ring:
                missing = first - self.next_seq
                self.c.gaps += missing
                self.c.gap_events += 1
                self.pending_gap = True
                self.next_seq = first
                self.max_seq = max(self.max_seq, first - 1)
            kept, self._kept = self._kept, []
            for fn, args in kept:  # now in the window: placed as if they had just come
                fn(*args)
        elif self._jump is not None:
            self._abandon()  # the count goes on: the jump was a stray reading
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
            self._abandon()
            self._jump = (seq, seq, now, backward)
        if backward or seq != self._jump[0]:
            self.c.unconfirmed += 1  # a forward jump's first readings are kept (``_keep``)
        return False

    def _keep(self, fn: Callable[..., None], args: tuple) -> None:
        """Keep a reading ``_slot`` held back as a forward jump's first sample."""
        self._held_back = False
        if len(self._kept) >= self._keep_max:
            self.c.unconfirmed += 1
            return
        self._kept.append((fn, args))

    def _abandon(self) -> None:
        """The candidate jump did not go on: its readings are dropped (counted)."""
        self._jump = None
        self.c.unconfirmed += len(self._kept)
        self._kept.clear()

    def _clear_ring(self) -> None:
        for i in range(self.ring):
            self.tag[i] = -1
            self.done[i] = False

    def accel(self, seq: int | None, t: float, sensor: int, x: float, y: float, z: float,
              recv_ns: int = 0) -> None:
        idx = self._slot(seq, recv_ns)
        if idx < 0:
            if self._held_back:
                self._keep(self.accel, (seq, t, sensor, x, y, z,
                                        recv_ns or time.monotonic_ns()))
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
            if self._held_back:  # a copy: a source reuses its arrays
                self._keep(self.accel_all, (seq, t, np.array(values, dtype=np.float64),
                                            recv_ns or time.monotonic_ns()))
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
            if self._held_back:
                self._keep(self.attitude, (seq, t, roll, pitch, yaw,
                                           recv_ns or time.monotonic_ns()))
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
        seq_row, t_row, recv_row = b.rows
        seq_row[r] = seq  # through memoryviews: half the cost of NumPy's scalar setitem
        t_row[r] = t
        recv_row[r] = recv_ns
        if not _FINITE_LO < t < _FINITE_HI:
            self._bad_time(b, r)
        if self.pending_gap:
            b.status[r] = GAP
            self.pending_gap = False
        b.n = r + 1
        if b.n < b.size:
            self._record_in_order(seq, t, b.angles[r].tolist())
            return
        self._full()  # queued for the loop; its rows stay as they are until published
        self._record_in_order(seq, t, b.angles[r].tolist())

    def commit_rows_in_order(self, n: int, t: float, held: np.ndarray) -> None:
        """Samples ``seq .. seq + n - 1`` (``seq`` the one ``in_order`` named), all with
        finite times, are in block rows ``block.n ..`` (written as ``samples`` writes them,
        ``held`` the last one's angles in radians, ``t`` its time): record them as
        ``samples`` does, publish a full block."""
        b = self.block
        s0 = self.next_seq
        r = b.n
        if self.pending_gap:
            b.status[r] |= GAP
            self.pending_gap = False
        b.n = r + n
        c = self.c
        c.samples_in += n
        c.samples_out += n
        if b.n >= b.size:
            self._full()
        self.held = (float(held[0]), float(held[1]), float(held[2]))
        self.held_t = t
        self.next_seq = s0 + n
        self.max_seq = s0 + n - 1
        tag, done, mask = self.tag, self.done, self.rmask
        for s in range(max(s0, s0 + n - self.ring), s0 + n):  # published (see samples)
            tag[s & mask] = s
            done[s & mask] = True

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
                bad = copy_rows(seq, t, accel, angles, self.scale, rn, done, take, b.seq, b.t,
                                b.recv_ns, b.accel, b.angles, r)
            except TypeError:  # a plugin's arrays of other types: NumPy does the same
                sl, to = slice(done, done + take), slice(r, r + take)
                b.seq[to], b.t[to], b.recv_ns[to], b.accel[to] = seq[sl], t[sl], rn, accel[sl]
                np.multiply(angles[sl], self.scale, out=b.angles[to])
                rows = ~np.isfinite(b.t[to])
                b.accel[to][rows] = np.nan
                bad = int(rows.sum())
            self.c.bad_time += bad
            if self.pending_gap:
                b.status[r] |= GAP
                self.pending_gap = False
            b.n = r + take
            done += take
            self.c.samples_in += take
            self.c.samples_out += take
            if b.n >= b.size:
                b = self._full()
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
            status |= MISSING
            self.c.missing_sensor += 1
        if self.has_att[idx]:
            self._emit(idx, s, status)
            return
        if self.held is not None and self.t[idx] - self.held_t <= self.cfg.stale_timeout_s:
            self.c.held += 1
            self._emit(idx, s, status | HELD, self.held)
            return
        self.c.stale += 1
        policy = self.cfg.stale_policy
        if policy == "drop":
            self.c.dropped += 1
            self.pending_gap = True
            self.done[idx] = True
            return
        if policy == "hold" and self.held is not None:
            self._emit(idx, s, status | STALE, self.held)
            return
        self.c.passthrough += 1
        self._emit(idx, s, status | STALE | PASS, (0.0, 0.0, 0.0))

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
        if not _FINITE_LO < self.t[idx] < _FINITE_HI:
            self._bad_time(b, r)
        if att is None:
            b.angles[r] = self.att[idx]
            self._hold_from(idx)
        else:
            ang = b.angles[r]
            ang[0] = att[0]
            ang[1] = att[1]
            ang[2] = att[2]
        if self.pending_gap:
            status |= GAP
            self.pending_gap = False
        b.status[r] = status
        self.done[idx] = True
        self._commit()
