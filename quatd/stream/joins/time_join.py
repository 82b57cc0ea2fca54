"""The time join: samples by timestamp, attitude by slerp (see ``quatd.stream.joins``)."""

from __future__ import annotations

import math
import time
from collections import deque

import numpy as np

from quatd.rotation import kernel
from quatd.rotation.slerp import slerp
from quatd.stream.config import AssemblerConfig, TableConfig
from quatd.stream.joins.base import (
    EXTRAP,
    GAP,
    HELD,
    INTERP,
    MISSING,
    PASS,
    STALE,
    Join,
)
from quatd.stream.metrics import Counters
from quatd.stream.pool import BlockPool

_NAN = float("nan")


class TimeAssembler(Join):
    """Join by timestamp with slerp of the attitude (see the module docstring)."""

    ATT_KEEP = 64

    def __init__(self, table: TableConfig, cfg: AssemblerConfig, pool: BlockPool,
                 counters: Counters) -> None:
        super().__init__(table, cfg, pool, counters)
        if not self.block.use_quat:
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
        if not -math.inf < t < math.inf:  # no place in time: dropped, counted
            self.c.bad_time += 1
            return False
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
        self.p_status[cur] = GAP if self.pending_gap else 0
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
            self.p_status[cur] |= MISSING
            self.c.missing_sensor += 1
        self.open = False
        self._drain()

    def attitude(self, seq: int | None, t: float, roll: float, pitch: float, yaw: float,
                 recv_ns: int = 0) -> None:
        if not -math.inf < t < math.inf:
            self.c.bad_time += 1
            return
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
        if self.angle_map is not None:  # the corrector maps only blocks of angles
            a, (perm, sg) = (r, p, y), self.angle_map
            r, p, y = sg[0] * a[perm[0]], sg[1] * a[perm[1]], sg[2] * a[perm[2]]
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
                self.p_status[self.head] |= MISSING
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
                status |= INTERP
                self.c.interpolated += 1
            else:  # t beyond the newest attitude
                age = t - t0
                if age <= self.cfg.extrapolate_limit_s and self.prev is not None:
                    tp, qp = self.prev
                    q = slerp(qp, q0, (t - tp) / (t0 - tp))
                    status |= EXTRAP
                    self.c.extrapolated += 1
                elif age <= self.cfg.stale_timeout_s:
                    q = q0
                    status |= HELD
                    self.c.held += 1
        elif att and att[0][0] - t <= self.cfg.extrapolate_limit_s:
            q = att[0][1]  # sample slightly before the first attitude reading
            status |= EXTRAP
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
                status |= STALE
            else:
                self.c.passthrough += 1
                q = (1.0, 0.0, 0.0, 0.0)
                status |= STALE | PASS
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
            status |= GAP
            self.dropped_gap = False
        b.status[r] = status
        self._commit()
