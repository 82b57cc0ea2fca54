"""The wake-up policy (``daemon.coalesce_wakeups``): how often the loop wakes while a block fills.

Nothing can be published before a block is full.  A source that can (``Source.read_batch``:
CAN over udp_multicast, with ``recvmmsg``) is asked to read all but the block's last frame
in one call that waits in the kernel (no Python-level wake per frame; the wait ends at
``BATCH_GAP_PERIODS`` periods of silence) and the last frame is met in ``select``: two
wakes per block, and no timed sleep that could overrun an early frame.  Otherwise, while a
block fills from paced input (the previous block's readings arrived spread over its
duration, as from a controller sending each sample as it is taken) the loop sleeps until a
margin (``COALESCE_MARGIN`` periods, at least ``COALESCE_MARGIN_MIN_S``) before the block's
last sample is due, reads what arrived meanwhile in one go, and waits in ``select`` for the
rest.  A block's latency is set by the arrival of its last reading, which is still met in
``select``; the wake-ups per block drop from one per frame to two or three.

The price is latency: the block's last frame is handled by a process that has been idle
for most of the block instead of one sample period, its code and data colder in the caches
(BENCHMARKS.md has the figures).  Input in bursts (a whole block at once) is never slept
on: its blocks are not paced.  A block whose last reading was already waiting when a sleep
ended (the sleep overshot) turns coalescing off for the next block, which re-anchors the
schedule on a reading met in ``select``.
"""

from __future__ import annotations

import time

from quatd.stream.block import Block

#: sample periods before a block's last sample is due at which a coalescing sleep ends
#: (covers the sleep's overshoot; at 4096 Hz one period is 244 µs)
COALESCE_MARGIN = 2.0
COALESCE_MARGIN_MIN_S = 400e-6
#: shortest coalescing sleep worth a system call, s
COALESCE_MIN_S = 300e-6
#: a batch read (``Source.read_batch``) ends after this many sample periods without a
#: frame (at least ``BATCH_GAP_MIN_S``)
BATCH_GAP_PERIODS = 3.0
BATCH_GAP_MIN_S = 1e-3
#: the longest a batch read may keep the loop from its other descriptors (the control
#: socket): frames × gap
BATCH_MAX_S = 0.1
#: most frames per batch read: handling a batch must end before the next frame is due,
#: or the block's last frame would wait for it (a long block takes several batches)
BATCH_FRAMES = 8


class WakeUps:
    """The policy's state for one pipeline (see the module doc)."""

    def __init__(self, rate_hz: float, coalesce: bool) -> None:
        self.coalesce = coalesce
        self.period_ns = 1e9 / rate_hz
        self.margin_ns = max(COALESCE_MARGIN * self.period_ns, COALESCE_MARGIN_MIN_S * 1e9)
        self.batch_gap_s = max(BATCH_GAP_PERIODS / rate_hz, BATCH_GAP_MIN_S)
        #: the previous block's readings arrived spread over its duration
        self.paced = False
        self.last_end_ns = 0  # arrival (read) of the previous block's last reading
        self.slept = False  # this step began with a coalescing sleep
        self.block_slept = False  # a coalescing sleep happened while this block filled

    def batch_frames(self, wanted: int) -> int:
        """Frames a batch read should wait for now (0: none), the block wanting ``wanted``
        more samples: all but its last, and never so many that the wait could keep the
        loop from its other descriptors too long."""
        if not self.coalesce:
            return 0
        want = min(wanted - 1, BATCH_FRAMES)
        return want if want >= 2 and want * self.batch_gap_s <= BATCH_MAX_S else 0

    def sleep_s(self, block: Block) -> float:
        """How long to sleep before waiting for input (0: wait now), ``block`` filling."""
        if not (self.coalesce and self.paced):
            return 0.0
        last = int(block.recv_ns[block.n - 1]) if block.n else self.last_end_ns
        due = last + (block.size - block.n) * self.period_ns  # the block's last reading
        hold = (due - self.margin_ns - time.monotonic_ns()) * 1e-9
        return hold if hold >= COALESCE_MIN_S else 0.0

    def sleeping(self, hold: float) -> None:
        """The loop is about to sleep ``hold`` s (0: it waits in ``select`` at once)."""
        self.slept = hold > 0
        if hold > 0:
            self.block_slept = True

    def published(self, block: Block) -> None:
        """``block`` was handed on: was its input paced?  It was when its last reading was
        met in ``select`` and its readings came spread over the block (when none was slept
        on, so their read times are their arrival times)."""
        recv = block.rows[2]  # recv_ns as a memoryview: Python ints, no NumPy scalars
        last_in = recv[block.n - 1]
        if self.slept:
            self.paced = False
        elif not self.block_slept:
            self.paced = last_in - recv[0] >= (0.5 * (block.n - 1) * self.period_ns) > 0
        self.block_slept = False
        self.last_end_ns = last_in
