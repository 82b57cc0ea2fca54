"""The ``modbus`` source: samples polled from a register map (a ``fields`` map, or the
``ring`` / ``latest`` preset), continuously: the next poll as soon as the last returned,
at most ``poll_hz`` (default ``DEFAULT_POLL_HZ``) a second."""

from __future__ import annotations

import logging
import time
from collections import deque

import numpy as np
from quatd.drivers.modbus import kernel
from quatd.drivers.modbus.codec import CounterCodec, FieldCodec, RegisterImage
from quatd.drivers.modbus.config import ModbusConfig, map_endpoint
from quatd.drivers.modbus.explain import (
    explain_section,
    section_problems,
    shared_line_problems,
)
from quatd.drivers.modbus.io import ServerIO, make_io
from quatd.drivers.modbus.link import Batch
from quatd.drivers.modbus.maps import section_map
from quatd.drivers.modbus.plan import Planner, Request

from quatd.stream.config import TableConfig
from quatd.stream.plugins import Readings, Source
from quatd.stream.support import SeqUnwrapper

log = logging.getLogger("quatd.modbus")

#: polls a second at most unless ``poll_hz`` says otherwise: a poll every 0.5 ms waits a
#: quarter of a millisecond on average for a new sample
DEFAULT_POLL_HZ = 2000.0


class ModbusSource(Source):
    """Poll accelerometer and attitude values from a register map (see module doc)."""

    Config = ModbusConfig

    @classmethod
    def endpoint(cls, options: ModbusConfig) -> str | None:
        return map_endpoint(options)

    @classmethod
    def check(cls, options: ModbusConfig, table: TableConfig, channels) -> list[str]:
        return section_problems(options, table, "in")

    @classmethod
    def check_together(cls, sections, table: TableConfig) -> list[str]:
        return shared_line_problems(sections, table)

    @classmethod
    def explain(cls, options: ModbusConfig, table: TableConfig, channels) -> list[str]:
        return explain_section(options, table, "in")

    def __init__(self, options: ModbusConfig, table: TableConfig, channels=None) -> None:
        super().__init__(options, table, channels)
        self.k = table.sensors
        self.rate = float(table.sample_rate_hz)
        fm = self.fm = section_map(options.registers, self.k, "in")
        assert fm.counter is not None  # section_problems refuses a map without one
        self.ring = fm.slots > 1
        self.interval = 1.0 / (options.poll_hz or DEFAULT_POLL_HZ)
        self.next_poll = 0.0
        # a one-slot map holds for less: the poll just before its next change is what
        # dates that change (``_poll_latest``), so it must come before the change
        self.hold_per_sample = (0.75 if fm.slots > 1 else 0.5) / self.rate
        self.hold_max = max(1, (fm.slots - fm.write_ahead) // 4) if self.ring else 1
        self.recent: deque[int] = deque(maxlen=8)
        self.planner = Planner(fm, "in", options.max_registers, options.max_fill)
        #: pipelined: a poll reads the counter and the slots it expects in one batch (the
        #: counter into a shadow row of the image, as the batch reads it again after the
        #: slots)
        self.speculate = self.ring and options.transport == "tcp" and options.pipeline > 1
        self.image = RegisterImage(fm.tables(), shadow=self.speculate)
        run = fm.slots - fm.write_ahead if self.ring else 1
        self.codec = FieldCodec(fm.fields, fm.slots, fm.stride, self.image, run)
        self.counter_codec = CounterCodec(fm.counter, self.image)
        q = {f.quantity: j for j, f in enumerate(fm.fields)}
        self.accel_cols = np.array([q[f"accel.{k}.{a}"] for k in range(self.k)
                                    for a in "xyz"], dtype=np.intp)
        self.angle_cols = np.array([q[f"attitude.{a}"] for a in ("roll", "pitch", "yaw")],
                                   dtype=np.intp)
        self.time_col = q.get("timestamp", -1)
        #: the controller's fault bits: their columns, and the sensor each is for (-1: all)
        faults = [(j, -1 if f.quantity == "fault" else int(f.quantity[6:]))
                  for j, f in enumerate(fm.fields) if f.quantity.startswith("fault")]
        self.fault_cols = np.array([j for j, _ in faults], dtype=np.intp)
        self.fault_sensor = np.array([k for _, k in faults], dtype=np.intp)
        self.values = np.zeros((run, len(fm.fields)))
        self.accel = np.zeros((run, 3 * self.k))
        self.angles = np.zeros((run, 3))
        self.seq = np.zeros(run, dtype=np.int64)
        self.t = np.zeros(run)
        #: a one-slot map: after its counter (read alone) shows a new sample, the fields
        #: and their check (``Planner.latest``; ``_poll_latest`` says why)
        self.latest_reqs = self.planner.latest() if not self.ring else ()
        self.writing_codec = (CounterCodec(fm.writing, self.image)
                              if fm.writing is not None else None)
        #: a one-slot map without ``writing``: the longest a poll may take from the last
        #: read of the old counter to its last reply (the controller's quiet time)
        self.quiet = options.registers.quiet_s or 0.5 / self.rate
        #: a one-slot map with ``writing``: a poll longer than half the counter's wrap
        #: could meet an equal counter of another lap (16 bits at 4096 Hz: 8 s)
        self.lap_s = 0.5 * (1 << fm.counter_bits) / self.rate
        #: a one-slot map: the last counter read (unwrapped; None before the first) and
        #: when the read that returned it was sent (monotonic s)
        self.seen: int | None = None
        self.seen_at = 0.0
        where = (f"{options.host}:{options.port}" if options.transport == "tcp"
                 else str(options.serial_port))
        self.io = make_io(options, fm.end(), self.counters, f"modbus source {where}")
        self.unwrap = SeqUnwrapper(fm.counter_bits)
        self.next: int | None = None
        self.batches: dict[tuple[tuple[Request, ...], bool], Batch] = {}
        if self.speculate:
            self.shadow_codec = CounterCodec(fm.counter, self.image, shadow=True)
            self.shadow_ops = [("read", r.table, r.unit, r.address, r.count,
                                self.image.span(r.table, r.unit, r.address, r.count, True))
                               for r in self.planner.counter()]
        self.backlog = False

    def open(self) -> None:
        if isinstance(self.io, ServerIO):
            self.io.open()
        else:
            self.io.ensure()  # a controller not up yet is retried, not fatal

    def read(self, into: Readings, timeout: float) -> int:
        now = time.monotonic()
        wait = max(self.next_poll - now, self.io.wait_s() if not self.io.ensure() else 0.0)
        if wait > 0:
            time.sleep(min(timeout, wait))
            return 0
        self.next_poll = now + self.interval
        self.count("polls")
        self.backlog = False
        got = self._poll_ring(into) if self.ring else self._poll_latest(into)
        if got and not self.backlog:
            # the controller writes at the table's rate, B samples at a time (the fewest a
            # recent poll found: more means this reader was late): the next B are not due
            # for B / rate, and polling resumes at 3/4 of that, so the wait saves empty
            # polls, not latency (and the ring is at most a quarter full meanwhile)
            self.recent.append(got)
            hold = min(min(self.recent), self.hold_max) * self.hold_per_sample
            self.next_poll = max(self.next_poll, now + hold)
        return got

    def _fetch(self, reqs: tuple[Request, ...], shadow: bool = False) -> bool:
        """Read ``reqs`` into the image, in order (pipelined up to ``pipeline``), after the
        counter into the shadow image when ``shadow``."""
        b = self.batches.get((reqs, shadow))
        if b is None:  # each batch made once (its image views included)
            if len(self.batches) > 4096:
                self.batches.clear()
            b = self.batches[(reqs, shadow)] = Batch((self.shadow_ops if shadow else []) + [
                ("read", r.table, r.unit, r.address, r.count,
                 self.image.span(r.table, r.unit, r.address, r.count)) for r in reqs])
        return self.io.run(b)

    def _counter(self, codec: CounterCodec | None = None) -> int:
        """The counter in the image (or in ``codec``'s), unwrapped; a counter that went back
        is a restart."""
        c = (codec or self.counter_codec).decode()
        u = self.unwrap(c)  # a 32-bit counter wraps after 12 days at 4096 Hz, 16-bit in 16 s
        if self.next is not None and u < self.next - self.fm.slots:
            self.count("restarts")  # the controller's counter went back: start again
            log.warning("modbus: sample counter went back from %d to %d (restart)",
                        self.next, u)
            self.unwrap = SeqUnwrapper(self.fm.counter_bits)
            u = self.unwrap(c)
            self.next = u
        return u

    def _read_counter(self) -> int | None:
        return self._counter() if self._fetch(self.planner.counter()) else None

    def _poll_ring(self, into: Readings) -> int:
        if self.speculate and self.recent and self.next is not None:
            return self._poll_ahead(into, min(self.recent))
        c = self._read_counter()
        if c is None:
            return 0
        if self.next is None:
            self.next = c  # start with what is written from now on
            return 0
        return self._read_new(into, c)

    def _read_new(self, into: Readings, c: int) -> int:
        """The samples up to counter ``c`` not taken yet: their slots, then the counter
        again, in that order (one batch when pipelined)."""
        fm = self.fm
        new = c - self.next
        if new <= 0:
            return 0
        # the writer may be filling samples c .. c + W - 1 (W = write_ahead) before it
        # advances the counter: their slots, those of samples up to c + W - 1 - slots, are
        # not to be trusted
        w = fm.write_ahead
        if new > fm.slots - w:  # overwritten (or being overwritten) before we read them
            self.count("missed_slots", new - (fm.slots - w))
            self.next = c - (fm.slots - w)
            new = fm.slots - w
        runs = self._runs(self.next, new)
        if not self._fetch(self._slot_reqs(runs) + self.planner.counter()):
            return 0
        return self._take(into, runs, new, self._counter())

    def _poll_ahead(self, into: Readings, ahead: int) -> int:
        """One batch: the counter (into the shadow image), the ``ahead`` slots after the last
        sample taken, the counter again.  The server answers them in order, so the samples
        the first counter covers were whole before their slots were read; the second says
        whether any was overwritten meanwhile.  Saves a round trip a block when pipelined.
        When the first counter shows more than ``ahead`` new samples, the rest are read at
        once (a second batch): a reader taking only ``ahead`` a poll would never catch up
        with a writer that got ahead of it."""
        runs = self._runs(self.next, ahead)
        if not self._fetch(self._slot_reqs(runs) + self.planner.counter(), shadow=True):
            return 0
        c1 = self._counter(self.shadow_codec)
        behind = c1 - self.next
        if behind > self.fm.slots - self.fm.write_ahead:  # the writer went round meanwhile
            return self._read_new(into, c1)  # counted there, from what is safe
        new = min(behind, ahead)
        if new <= 0:
            return 0
        got = self._take(into, runs, new, self._counter())
        if behind > ahead:
            got += self._read_new(into, c1)
        return got

    def _slot_reqs(self, runs: list[tuple[int, int, int]]) -> tuple[Request, ...]:
        return tuple(r for slot, take, _ in runs for r in self.planner.run(slot, take))

    def _take(self, into: Readings, runs: list[tuple[int, int, int]], new: int,
              c2: int) -> int:
        """Decode the ``runs`` just read and publish their first ``new`` samples, but those
        the writer may have overwritten meanwhile (the counter ``c2`` read after them: it
        may have filled up to c2 + W − 1; lost, never published wrong)."""
        fm = self.fm
        self.backlog = c2 > self.next + new  # more were written meanwhile: poll again now
        for slot, take, done in runs:
            if done < new:
                self.codec.decode(self.image, slot, min(take, new - done),
                                  self.values[done:done + take])
        skip = 0
        if c2 + fm.write_ahead - 1 - fm.slots >= self.next:
            skip = min(new, c2 + fm.write_ahead - 1 - fm.slots - self.next + 1)
            self.count("missed_slots", skip)
            if skip >= new:
                self.next += new
                return 0
        return self._publish(into, skip, new, self.next)

    def _runs(self, first: int, n: int) -> list[tuple[int, int, int]]:
        """(slot, samples, row) of the runs of consecutive slots holding samples ``first ..
        first + n - 1`` (a run ends at the ring's end, or where a narrow counter wraps)."""
        fm = self.fm
        span = 1 << fm.counter_bits
        out, done = [], 0
        while done < n:
            m = first + done
            slot = fm.slot_of(m)
            take = min(n - done, fm.slots - slot, span - m % span)
            out.append((slot, take, done))
            done += take
        return out

    def _publish(self, into: Readings, skip: int, n: int, first: int) -> int:
        """Rows ``skip .. n - 1`` of ``values`` as samples ``first + skip ..``."""
        m = n - skip
        seq, t, accel, angles = self.seq[:m], self.t[:m], self.accel[:m], self.angles[:m]
        faulty = kernel.split(self.values, skip, n, self.accel_cols, self.angle_cols,
                              self.time_col, self.fault_cols, self.fault_sensor, first,
                              self.rate, seq, t, accel, angles)
        if faulty:  # published as NaN: the corrected samples are flagged INVALID_INPUT
            self.count("controller_faults", faulty)
        into.samples(seq, t, accel.reshape(m, self.k, 3), angles)
        self.next = first + n
        self.count("samples", m)
        return m

    def _poll_latest(self, into: Readings) -> int:
        """A one-slot map: the counter alone; when it shows a new sample, the fields and
        their check (``Planner.latest``).

        The controller writes a sample's values, then its counter.  The counter is read
        first: the values of the sample it shows were all written before it, so every
        field read after it holds that sample's value, unless the controller has since
        started on the next sample (a one-slot map is overwritten in place).  Two ways to
        rule that out:

        * a ``writing`` field (the sample being written, set before the values), read last:
          equal to the counter, the controller had not started on the next sample when
          the last field was read (it only grows), so none of the fields is of another
          sample, whatever the timing (but a poll of half a counter lap or more: the same
          number could be another lap's);
        * without it, time: the counter changed after the previous poll's read of it was
          sent (that read still showed the old value), and the controller leaves its map
          alone for ``quiet`` after writing a counter; a poll whose last reply came
          within ``quiet`` of that send read nothing of the next sample.  A later one is
          dropped (``slow_reads``): lost, never published wrong.

        The counter, read again with the fields, catches a controller that broke its
        promise (``torn_reads``).  Only a counter seen to change is taken: the sample held
        at connect (or after a restart) has no known age, and nothing dates it."""
        t0 = time.monotonic()  # before the counter's request is sent
        if not self._fetch(self.planner.counter()):
            return 0
        raw = self.counter_codec.decode()
        c = self._counter()
        last, since = self.seen, self.seen_at
        self.seen, self.seen_at = c, t0
        if last is None or c <= last:
            return 0  # the first value, the same one, or a counter that went back
        if self.writing_codec is None and time.monotonic() - since > self.quiet:
            self.count("slow_reads")  # too late already: the next one may be under way
            return 0
        t1 = time.monotonic()
        if not self._fetch(self.latest_reqs):
            return 0
        if self.counter_codec.decode() != raw or (
                self.writing_codec is not None and self.writing_codec.decode() != raw):
            self.count("torn_reads")  # the controller was writing while we read
            return 0
        start, limit = (since, self.quiet) if self.writing_codec is None else (t0, self.lap_s)
        if time.monotonic() - start > limit:
            self.count("slow_reads")
            return 0
        if self.writing_codec is None:
            self.seen_at = t1  # the counter read again after t1 still showed c
        self.codec.decode(self.image, 0, 1, self.values)
        return self._publish(into, 0, 1, c)

    def close(self) -> None:
        self.io.close()

