"""The in-process data path: sources → assembler → block → corrector → sinks.

One thread, one preallocated block.  Sources push readings into the assembler, which
writes samples into the block; a full block is corrected in place and handed to every sink,
then reused.  Sinks must not block (they drop and count); an exception from a sink is
counted and logged, never fatal.  Waiting is done in ``select`` or in the sources' own
blocking reads with a timeout: the loop never spins.

Wake-up coalescing (``daemon.coalesce_wakeups``): nothing can be published before a block
is full.  A source that can (``Source.read_batch``: CAN over udp_multicast, with
``recvmmsg``) is asked to read all but the block's last frame in one call that waits in
the kernel (no Python-level wake per frame; the wait ends at ``BATCH_GAP_PERIODS`` periods
of silence) and the last frame is met in ``select``: two wakes per block, and no timed
sleep that could overrun an early frame.  Otherwise, while a block fills from paced input
(the previous block's readings arrived spread over its duration, as from a controller
sending each sample as it is taken) the loop sleeps until a margin (``COALESCE_MARGIN``
periods, at least ``COALESCE_MARGIN_MIN_S``) before the block's last sample is due, reads
what arrived meanwhile in one go, and waits in ``select`` for the rest.  A block's latency
is set by the arrival of its last reading, which is still met in ``select``; the wake-ups
per block drop from one per frame to about three.  The cost, measured on our 2 GHz test VM
(CAN, 4096 Hz, block 8, HIL quick runs): coalescing, 15–16 % of a core and p50 112–113 µs;
a wake per frame (``daemon.coalesce_wakeups = false`` and the CAN source's ``burst = 1``,
so every frame takes the one-frame path), 23.5–24 % and 102–103 µs.  The last frame is
handled by a process that has been idle ~1.7 ms instead of one period, and whose code and
data have gone colder in the caches since they last ran.
Input in bursts (a whole block at once) is never slept on: its blocks are not paced.  A
block whose last reading was already waiting when a sleep ended (the sleep overshot) turns
coalescing off for the next block, which re-anchors the schedule on a reading met in
``select``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import selectors
import threading
import time
from collections.abc import Callable

from pydantic import BaseModel

from quatd.rotation.conventions import warmup
from quatd.stream.assembler import make_assembler
from quatd.stream.block import Block
from quatd.stream.config import Config
from quatd.stream.corrector import Corrector
from quatd.stream.metrics import Counters, Histogram
from quatd.stream.plugins import Sink, Source, find_driver

log = logging.getLogger("quatd.stream.pipeline")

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


class Pipeline:
    """Wire a validated configuration's sources, assembler, corrector and sinks together."""

    def __init__(self, cfg: Config, sources: list[Source], sinks: list[Sink]) -> None:
        t = cfg.table
        self.cfg = cfg
        self.sources = sources
        self.sinks = sinks
        self.counters = Counters()
        self.block = Block(t.block_size, t.sensors, t.dtype,
                           use_quat=cfg.assembler.join == "time")
        a = cfg.assembler
        self.corrector = Corrector(t.order, t.sensors, t.block_size, t.mount_quaternions(),
                                   t.gravity, a.accel_limit, math.radians(a.angle_limit_deg))
        self.assembler = make_assembler(t, cfg.assembler, self.block, self.process,
                                        self.counters)
        #: per-block processing time: correction plus every sink's send (ns)
        self.block_hist = Histogram()
        #: arrival of a block's last input reading → its hand-over to the sinks done (ns)
        self.latency_hist = Histogram()
        self._sink_error_logged: dict[int, int] = {}
        self._last_input = time.monotonic()
        self._selector = selectors.DefaultSelector()
        self._source_fd: dict[int, tuple[int | None, int]] = {}
        self._unselectable: list[Source] = []
        self._period_ns = 1e9 / t.sample_rate_hz
        #: the previous block's readings arrived spread over its duration
        self._paced = False
        self._coalesce = cfg.daemon.coalesce_wakeups
        self._margin_ns = max(COALESCE_MARGIN * self._period_ns, COALESCE_MARGIN_MIN_S * 1e9)
        self._last_end_ns = 0  # arrival (read) of the previous block's last reading
        self._slept = False  # this step began with a coalescing sleep
        self._block_slept = False  # a coalescing sleep happened while this block filled
        self._batch_gap_s = max(BATCH_GAP_PERIODS / t.sample_rate_hz, BATCH_GAP_MIN_S)

    @classmethod
    def from_config(cls, cfg: Config, options: dict[tuple[str, int], BaseModel]) -> Pipeline:
        """Instantiate every configured driver (``options`` from
        ``quatd.stream.config.validate``)."""
        sources = [find_driver("source", s.driver)(options[("source", i)], cfg.table)
                   for i, s in enumerate(cfg.source)]
        sinks = [find_driver("sink", s.driver)(options[("sink", i)], cfg.table)
                 for i, s in enumerate(cfg.sink)]
        return cls(cfg, sources, sinks)

    # -- life cycle -----------------------------------------------------------------------

    def open(self) -> None:
        """Open sinks then sources, and compile every kernel the run will use."""
        warmup()
        self.corrector.warm(self.block)
        for s in self.sinks:
            s.open()
        for s in self.sources:
            s.open()

    def close(self) -> None:
        """Deliver what is pending (a possibly short last block), then close everything."""
        self.flush()
        for s in self.sources:
            _quietly(s.close)
        for s in self.sinks:
            _quietly(s.close)
        self._selector.close()

    def flush(self) -> None:
        """Resolve every pending sample and deliver the partial block, if any."""
        self.assembler.flush()
        self.process()

    # -- the block path -------------------------------------------------------------------

    def process(self) -> None:
        """Correct the current block and hand it to the sinks (called when it is full)."""
        b = self.block
        if b.n == 0:
            return
        t0 = time.perf_counter_ns()
        self.counters.invalid += self.corrector(b)
        for i, sink in enumerate(self.sinks):
            try:
                sink.send(b)
            except Exception as exc:  # a sink never takes the pipeline down
                self.counters.sink_errors += 1
                n = self._sink_error_logged.get(i, 0)
                if n == 0 or (n & (n - 1)) == 0:  # 1st, 2nd, 4th, 8th ... occurrence
                    log.warning("sink %d (%s) failed on block %d: %s (%d so far)", i,
                                type(sink).__name__, b.index, exc, n + 1)
                self._sink_error_logged[i] = n + 1
        self.counters.blocks += 1
        self.block_hist.add(time.perf_counter_ns() - t0)
        last_in = int(b.recv_ns[b.n - 1])
        if last_in:
            self.latency_hist.add(time.monotonic_ns() - last_in)
        # paced: the last reading was met in select, and the readings came spread over the
        # block (when none was slept on, so their read times are their arrival times)
        if self._slept:
            self._paced = False
        elif not self._block_slept:
            self._paced = last_in - int(b.recv_ns[0]) >= 0.5 * (b.n - 1) * self._period_ns > 0
        self._block_slept = False
        self._last_end_ns = last_in
        b.reset()

    def coalesce_sleep_s(self) -> float:
        """How long to sleep before waiting for input (0: wait now); see the module doc."""
        b = self.block
        if not (self._coalesce and self._paced) or self._unselectable:
            return 0.0
        last = int(b.recv_ns[b.n - 1]) if b.n else self._last_end_ns
        due = last + (b.size - b.n) * self._period_ns  # the block's last reading
        hold = (due - self._margin_ns - time.monotonic_ns()) * 1e-9
        return hold if hold >= COALESCE_MIN_S else 0.0

    # -- the loop -------------------------------------------------------------------------

    def add_reader(self, fd: int, callback: Callable[[], None]) -> None:
        """Also wait on ``fd`` in ``step`` and call ``callback`` when it is readable."""
        self._selector.register(fd, selectors.EVENT_READ, (callback, None))

    def step(self, timeout: float) -> int:
        """Wait at most ``timeout`` s for input, handle it; returns the source frames read.

        Selectable sources and extra readers are waited on in one ``select``; sources
        without a descriptor (the simulator) are given the wait instead, and the selectable
        ones are then polled without waiting.
        """
        self._sync_sources()
        frames = self._batch_read()
        hold = 0.0 if frames is not None else self.coalesce_sleep_s()
        frames = frames or 0
        self._slept = hold > 0
        if hold:
            self._block_slept = True
            time.sleep(min(hold, timeout))
        wait = 0.0 if self._unselectable else timeout
        if self._selector.get_map():
            # each key's data: (a source's read, the assembler) or (a reader's callback,
            # None); no isinstance on an ABC here: with it, select -> read took 5.0 µs (now 3.0)
            for key, _ in self._selector.select(wait):
                fn, into = key.data
                if into is not None:
                    frames += fn(into, 0.0)
                else:
                    fn()
        live = [s for s in self._unselectable if not s.finished]
        for s in live:
            frames += s.read(self.assembler, timeout / len(live))
        now = time.monotonic()
        if frames:
            self._last_input = now
        elif now - self._last_input >= self.cfg.daemon.idle_flush_s:
            self.flush()
            self._last_input = now
        return frames

    def _batch_read(self) -> int | None:
        """Coalescing by batch read: while a block fills from the only source, let all but
        its last frame arrive in one blocking kernel call (``Source.read_batch``); the last
        one is then met in ``select``.  None when not used now (see the module doc)."""
        if not self._coalesce or len(self.sources) != 1 or self._unselectable:
            return None
        want = min(self.assembler.wanted() - 1, BATCH_FRAMES)
        if want < 2 or want * self._batch_gap_s > BATCH_MAX_S:
            return None
        return self.sources[0].read_batch(self.assembler, want, self._batch_gap_s)

    def _sync_sources(self) -> None:
        """(Re-)register source descriptors: a source may close and reopen its transport
        (a CAN bus after bus-off), getting a new descriptor or none for a while."""
        unselectable = []
        for s in self.sources:
            fd = s.fileno()
            key = (fd, s.generation)
            old = self._source_fd.get(id(s), (None, 0))
            if key != old:
                if old[0] is not None:
                    with contextlib.suppress(KeyError, ValueError, OSError):
                        self._selector.unregister(old[0])
                if fd is not None:
                    self._selector.register(fd, selectors.EVENT_READ,
                                            (s.read, self.assembler))
                self._source_fd[id(s)] = key
            if fd is None:
                unselectable.append(s)
        self._unselectable = unselectable

    @property
    def finished(self) -> bool:
        """True when every source is finite and done."""
        return all(s.finished for s in self.sources)

    def run(self, stop: threading.Event | None = None, max_seconds: float | None = None,
            poll_s: float = 0.05) -> None:
        """Run until ``stop`` is set, every source is finished, or ``max_seconds`` pass."""
        end = None if max_seconds is None else time.monotonic() + max_seconds
        while not (stop is not None and stop.is_set()) and not self.finished:
            if end is not None and time.monotonic() >= end:
                break
            self.step(poll_s)
        self.flush()

    def snapshot(self) -> dict:
        """Counters of the pipeline, every source and sink, and block-time percentiles."""
        return {
            "counters": self.counters.as_dict(),
            "sources": [dict(s.counters, driver=type(s).__name__) for s in self.sources],
            "sinks": [dict(s.counters, driver=type(s).__name__) for s in self.sinks],
            "block_time_us": self.block_hist.summary_us(),
            "latency_us": self.latency_hist.summary_us(),
        }


def _quietly(fn: Callable[[], None]) -> None:
    try:
        fn()
    except Exception as exc:  # closing must go on for the others
        log.warning("close failed: %s", exc)
