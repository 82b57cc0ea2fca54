"""The in-process data path, one thread: sources → assembler → blocks → stages → sinks.

The loop (``step``) waits in one ``epoll`` on every source (and the service's own
descriptors), lets each readable source push its readings into the assembler, which
writes whole samples into the pool's current block (``quatd.stream.pool``).  After each
read the loop publishes every block that became full (``publish``): the stages run on it
in order (the corrector first, filling ``world``; then each ``[[stage]]``), then every sink
sends it, then the block goes back to the pool.  Sinks must not block (they drop and
count); an exception from a stage or a sink is counted and logged, never fatal.  Waiting is
done in ``select`` or in the sources' own blocking reads with a timeout, as the wake-up
policy says (``quatd.stream.wakeup``): the loop never spins.
"""

from __future__ import annotations

import contextlib
import logging
import select
import threading
import time
from collections.abc import Callable

import numpy as np
from pydantic import BaseModel

from quatd.rotation.conventions import warmup
from quatd.stream.block import Block
from quatd.stream.channels import ChannelSpec, check_added, table_channels
from quatd.stream.config import Config, provenance
from quatd.stream.corrector import Corrector
from quatd.stream.joins import make_assembler
from quatd.stream.metrics import Counters, Histogram
from quatd.stream.plugins import Sink, Source, Stage, find_driver
from quatd.stream.pool import POOL_BLOCKS, BlockPool
from quatd.stream.support import throttled
from quatd.stream.wakeup import WakeUps

log = logging.getLogger("quatd.pipeline")


class Pipeline:
    """Wire a validated configuration's sources, assembler, stages and sinks together."""

    def __init__(self, cfg: Config, sources: list[Source], sinks: list[Sink],
                 stages: list[Stage] | None = None) -> None:
        t = cfg.table
        self.cfg = cfg
        self.sources = sources
        self.sinks = sinks
        self.counters = Counters()
        self.corrector = Corrector(t, cfg.assembler, self.counters)
        self.stages: list[Stage] = [self.corrector, *(stages or [])]
        added = [spec for st in self.stages[1:] for spec in type(st).channels(st.options, t)]
        problems = check_added(added)
        if problems:
            raise ValueError("; ".join(problems))
        #: every channel of the blocks, by name
        self.channels: dict[str, ChannelSpec] = {
            c.name: c for c in [*table_channels(t.sensors, t.dtype), *added]}
        self.blocks = [Block(t.block_size, t.sensors, t.dtype,
                             use_quat=cfg.assembler.join == "time", extra=added, slot=i)
                       for i in range(POOL_BLOCKS)]
        self.pool = BlockPool(self.blocks, self.publish)
        self.assembler = make_assembler(t, cfg.assembler, self.pool, self.counters)
        self.wake = WakeUps(t.sample_rate_hz, cfg.daemon.coalesce_wakeups)
        #: per-block processing time: every stage plus every sink's send (ns)
        self.block_hist = Histogram()
        #: arrival of a block's last input reading → its hand-over to the sinks done (ns)
        self.latency_hist = Histogram()
        self.published = 0
        self._errors: dict[str, int] = {}  # failures per stage / sink, for throttled logs
        self._last_input = time.monotonic()
        # epoll itself, not ``selectors``: its select() costs a few µs of Python per wake
        # (a key per event, built from a dict) on the path of every block
        self._epoll = select.epoll()
        #: per waited-on descriptor: (a source's read, the assembler) or (a reader's
        #: callback, None)
        self._handlers: dict[int, tuple[Callable[..., object], object]] = {}
        self._source_fd: dict[int, tuple[int | None, int]] = {}
        self._unselectable: list[Source] = []
        #: the only source, when it reads in batches (``Source.read_batch`` overridden)
        self._batcher: Source | None = None

    @classmethod
    def from_config(cls, cfg: Config, options: dict[tuple[str, int], BaseModel]) -> Pipeline:
        """Instantiate every configured driver (``options`` from
        ``quatd.stream.config.validate``)."""
        t = cfg.table
        stages = [find_driver("stage", s.driver)(options[("stage", i)], t)
                  for i, s in enumerate(cfg.stage)]
        if cfg.rigid_body.enabled:  # right after the corrector: it reads the attitude
            from quatd.stream.rigid import RigidBodyStage

            stages.insert(0, RigidBodyStage(cfg.rigid_body, t))
        if cfg.convention_check.enabled:  # it reads the angles as the corrector used them
            from quatd.stream.health import ConventionCheck

            stages.insert(1 if cfg.rigid_body.enabled else 0,
                          ConventionCheck(cfg.convention_check, t))
        added = [spec for st in stages for spec in type(st).channels(st.options, t)]
        channels = {c.name: c for c in [*table_channels(t.sensors, t.dtype), *added]}
        sources = [find_driver("source", s.driver)(options[("source", i)], t, channels)
                   for i, s in enumerate(cfg.source)]
        sinks = [find_driver("sink", s.driver)(options[("sink", i)], t, channels)
                 for i, s in enumerate(cfg.sink)]
        about = provenance(cfg, options)
        for d in [*sources, *stages, *sinks]:
            d.attach(about)
        return cls(cfg, sources, sinks, stages)

    def _section_stages(self) -> list[Stage]:
        """The stages of ``[[stage]]`` sections, in order (not the built-in ones)."""
        from quatd.stream.health import ConventionCheck
        from quatd.stream.rigid import RigidBodyStage

        return [st for st in self.stages[1:]
                if not isinstance(st, RigidBodyStage | ConventionCheck)]

    @property
    def block(self) -> Block:
        """The block being filled."""
        return self.pool.current

    # -- life cycle -----------------------------------------------------------------------

    def warm(self) -> None:
        """Load (compiling where the cache lacks it) every compiled call the run will make,
        for every block of the pool; opens nothing (``quatd compile`` stops here)."""
        warmup()
        for d in [*self.stages, *self.sinks, *self.sources]:
            for b in self.blocks:
                d.warm(b)

    def open(self) -> None:
        """``warm``, then open the stages, the sinks and the sources."""
        self.warm()
        for d in [*self.stages, *self.sinks, *self.sources]:
            try:
                d.open()
            except Exception as exc:  # say which section could not open, in one line
                raise RuntimeError(f"{self.section(d)}: {exc}") from exc

    def section(self, driver: object) -> str:
        """The configuration section of ``driver``: ``source.0 (UdpSource)``."""
        for kind, group in (("source", self.sources), ("stage", self._section_stages()),
                            ("sink", self.sinks)):
            for i, d in enumerate(group):
                if d is driver:
                    return f"{kind}.{i} ({type(d).__name__})"
        return type(driver).__name__

    def close(self) -> None:
        """Deliver what is pending (a possibly short last block), then close everything."""
        self.flush()
        for d in [*self.sources, *self.stages, *self.sinks]:
            _quietly(d.close)
        self._epoll.close()

    def flush(self) -> None:
        """Resolve every pending sample and deliver every block, the partial one too."""
        self.assembler.flush()
        self.pool.flush_current()

    # -- the block path -------------------------------------------------------------------

    def publish(self, b: Block) -> None:
        """Run the stages on a full block, then hand it to every sink (the pool calls it)."""
        t0 = time.perf_counter_ns()
        b.index = self.published
        self.published += 1
        for stage in self.stages:
            try:
                stage.process(b)
            except Exception as exc:  # a stage never takes the pipeline down
                self._failed("stage", stage, b, exc)
                _invalidate(b, type(stage).channels(stage.options, self.cfg.table))
        for sink in self.sinks:
            try:
                sink.send(b)
            except Exception as exc:  # nor does a sink
                self._failed("sink", sink, b, exc)
        self.counters.blocks += 1
        self.block_hist.add(time.perf_counter_ns() - t0)
        last_in = b.rows[2][b.n - 1]  # recv_ns through its memoryview: a Python int
        if last_in:
            self.latency_hist.add(time.monotonic_ns() - last_in)
        self.wake.published(b)

    def _failed(self, kind: str, driver: object, b: Block, exc: Exception) -> None:
        """Count (``stage_errors`` / ``sink_errors``) and log a failure, throttled."""
        c = self.counters
        if kind == "stage":
            c.stage_errors += 1
        else:
            c.sink_errors += 1
        name = type(driver).__name__
        throttled(log, self._errors, f"{kind} {name}", "%s %s failed on block %d: %s", kind,
                  name, b.index, exc)

    # -- the loop -------------------------------------------------------------------------

    def add_reader(self, fd: int, callback: Callable[[], None]) -> None:
        """Also wait on ``fd`` in ``step`` and call ``callback`` when it is readable (the
        callback must not raise: the service's own descriptors handle their errors)."""
        if fd in self._handlers:
            raise KeyError(f"descriptor {fd} is already waited on")
        self._epoll.register(fd, select.EPOLLIN)
        self._handlers[fd] = (callback, None)

    def remove_reader(self, fd: int) -> None:
        """Stop waiting on ``fd`` (before it is closed)."""
        del self._handlers[fd]
        self._epoll.unregister(fd)

    def step(self, timeout: float) -> int:
        """Wait at most ``timeout`` s for input, handle it; returns the source frames read.

        Selectable sources and extra readers are waited on in one ``select``; sources
        without a descriptor (the simulator) are given the wait instead, and the selectable
        ones are then polled without waiting.  Blocks filled by a read are published right
        after it.
        """
        self._sync_sources()
        pool = self.pool
        frames = self._batch_read()
        hold = 0.0 if frames is not None or self._unselectable else (
            self.wake.sleep_s(pool.current))
        frames = frames or 0
        if pool.ready:
            pool.drain()
        self.wake.sleeping(hold)
        if hold:
            time.sleep(min(hold, timeout))
        wait = 0.0 if self._unselectable else timeout
        handlers = self._handlers
        if handlers:
            # no isinstance on an ABC here (it cost ~2 µs on a block's last frame)
            for fd, _ in self._epoll.poll(wait):
                fn, into = handlers.get(fd, _GONE)
                if into is not None:
                    frames += fn(into, 0.0)
                    if pool.ready:
                        pool.drain()
                else:
                    fn()
        if self._unselectable:
            live = [s for s in self._unselectable if not s.finished]
            for s in live:
                frames += s.read(self.assembler, timeout / len(live))
                if pool.ready:
                    pool.drain()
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
        one is then met in ``select``.  None when not used now (``quatd.stream.wakeup``)."""
        src = self._batcher
        if src is None:
            return None
        want = self.wake.batch_frames(self.assembler.wanted())
        if not want:
            return None
        return src.read_batch(self.assembler, want, self.wake.batch_gap_s)

    def _sync_sources(self) -> None:
        """(Re-)register source descriptors: a source may close and reopen its transport
        (a CAN bus after bus-off), getting a new descriptor or none for a while."""
        changed = False
        known = self._source_fd
        for s in self.sources:
            fd = s.fileno()
            key = (fd, s.generation)
            old = known.get(id(s))
            if key == old:
                continue
            changed = True
            if old is not None and old[0] is not None:
                # the kernel forgets a closed descriptor by itself (its number may already
                # be a new socket's): the error is expected
                self._handlers.pop(old[0], None)
                with contextlib.suppress(ValueError, OSError):
                    self._epoll.unregister(old[0])
            if fd is not None:
                self._epoll.register(fd, select.EPOLLIN)
                self._handlers[fd] = (s.read, self.assembler)
            known[id(s)] = key
        if changed:
            self._unselectable = [s for s in self.sources if known[id(s)][0] is None]
            only = self.sources[0] if len(self.sources) == 1 and not self._unselectable else (
                None)
            self._batcher = only if only is not None and (
                type(only).read_batch is not Source.read_batch) else None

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
        """Counters of the pipeline and of every source, stage and sink; block-time and
        latency percentiles."""
        return {
            "counters": self.counters.as_dict(),
            "sources": [dict(s.counters, driver=type(s).__name__) for s in self.sources],
            "stages": [dict(s.counters, driver=type(s).__name__) for s in self.stages[1:]],
            "sinks": [dict(s.counters, driver=type(s).__name__) for s in self.sinks],
            "block_time_us": self.block_hist.summary_us(),
            "latency_us": self.latency_hist.summary_us(),
            #: the latency histogram's non-empty bins, [upper edge µs, count] (the view)
            "latency_bins_us": self.latency_hist.bins_us(),
        }


#: a descriptor epoll reported after its handler was removed (a callback closed it)
_GONE: tuple[Callable[..., object], object] = (lambda: None, None)


def _invalidate(b: Block, specs: list[ChannelSpec]) -> None:
    """A failed stage's channels: NaN (0 for integer ones) for the block's rows."""
    for spec in specs:
        arr = b.channels[spec.name]
        arr[:b.n] = np.nan if arr.dtype.kind == "f" else 0


def _quietly(fn: Callable[[], None]) -> None:
    try:
        fn()
    except Exception as exc:  # closing must go on for the others
        log.warning("close failed: %s", exc)
