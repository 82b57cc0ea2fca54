"""The ``modbus`` source: samples polled from a ring or latest-value register map."""

from __future__ import annotations

import logging
import time

import numpy as np
from quatd.drivers.modbus import registers as mr
from quatd.drivers.modbus.config import ModbusConfig, map_endpoint
from quatd.drivers.modbus.io import ServerIO, make_io
from quatd.drivers.modbus.slots import MAX_READ, Counter, map_problems, slot_values

from quatd.stream.config import TableConfig
from quatd.stream.plugins import Readings, Source
from quatd.stream.support import SeqUnwrapper

log = logging.getLogger("quatd.modbus")


class ModbusSource(Source):
    """Poll accelerometer and attitude values from a register map (see module doc)."""

    Config = ModbusConfig

    @classmethod
    def endpoint(cls, options: ModbusConfig) -> str | None:
        return map_endpoint(options)

    @classmethod
    def check(cls, options: ModbusConfig, table: TableConfig, channels) -> list[str]:
        regs = options.registers
        if regs.layout == "ring" and regs.write_ahead >= regs.slots:
            return [f"registers.write_ahead: must be below slots ({regs.slots}) so some "
                    f"slot is always safe to read, got {regs.write_ahead}"]
        return map_problems(regs, table.sensors, "in")

    def __init__(self, options: ModbusConfig, table: TableConfig, channels=None) -> None:
        super().__init__(options, table, channels)
        self.k = table.sensors
        self.regs = options.registers
        self.vps = slot_values(self.k, "in")
        self.words = mr.words(self.regs.dtype)
        self.rate = table.sample_rate_hz
        ring = self.regs.layout == "ring"
        hz = options.poll_hz or (self.rate / max(1, self.regs.slots // 4) if ring
                                 else self.rate)
        self.interval = 1.0 / hz
        self.next_poll = 0.0
        self.io = make_io(options, self.k, "in", self.counters, f"modbus source "
                          f"{options.host}:{options.port}" if options.transport == "tcp"
                          else f"modbus source {options.serial_port}")
        self.counter = Counter(self.regs)
        self.unwrap = SeqUnwrapper(32)
        self.next: int | None = None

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
        self.next_poll = max(self.next_poll + self.interval, now)
        self.count("polls")
        if self.regs.layout == "ring":
            return self._poll_ring(into)
        return self._poll_latest(into)

    def _read_counter(self) -> int | None:
        raw = self.io.read(self.regs.table, self.regs.counter_address, 2)
        if raw is None:
            return None
        c = self.counter.decode(raw)
        u = self.unwrap(c)  # the 32-bit counter wraps after 12 days at 4096 Hz
        if self.next is not None and u < self.next - self.regs.slots:
            self.count("restarts")  # the controller's counter went back: start again
            log.warning("modbus: sample counter went back from %d to %d (restart)",
                        self.next, u)
            self.unwrap = SeqUnwrapper(32)
            u = self.unwrap(c)
            self.next = u
        return u

    def _poll_ring(self, into: Readings) -> int:
        r = self.regs
        c = self._read_counter()
        if c is None:
            return 0
        if self.next is None:
            self.next = c  # start with what is written from now on
            return 0
        new = c - self.next
        if new <= 0:
            return 0
        # the writer may be filling samples c .. c + W - 1 (W = write_ahead) before it
        # advances the counter: their slots, those of samples up to c + W - 1 - slots, are
        # not to be trusted
        w = r.write_ahead
        if new > r.slots - w:  # overwritten (or being overwritten) before we read them
            self.count("missed_slots", new - (r.slots - w))
            self.next = c - (r.slots - w)
            new = r.slots - w
        values = self._read_slots(self.next, new)
        if values is None:
            return 0
        # were any of the slots just read rewritten meanwhile?  (the writer may have gone
        # round the ring during a slow read: such samples are lost, never published wrong)
        c2 = self._read_counter()
        if c2 is None:
            return 0
        if c2 + w - 1 - r.slots >= self.next:
            lost = min(new, c2 + w - 1 - r.slots - self.next + 1)
            self.count("missed_slots", lost)
            values = values[lost:]
            self.next += lost
            new -= lost
            if new <= 0:
                self.next = c
                return 0
        seq = np.arange(self.next, self.next + new)
        k3 = 3 * self.k
        into.samples(seq, seq / self.rate, values[:, :k3].reshape(new, self.k, 3),
                     values[:, k3:k3 + 3])
        self.next = c
        self.count("samples", new)
        return new

    def _read_slots(self, first: int, n: int) -> np.ndarray | None:
        """``n`` samples from slot ``first % slots`` on, in requests of whole samples."""
        r = self.regs
        per = self.vps * self.words
        out = np.empty((n, self.vps))
        per_req = max(1, MAX_READ // per)
        done = 0
        while done < n:
            slot = (first + done) % r.slots
            take = min(n - done, r.slots - slot, per_req)
            raw = self.io.read(r.table, r.data_address + slot * per, take * per)
            if raw is None:
                return None
            out[done:done + take] = mr.decode(raw, r.dtype, r.word_order, r.scale,
                                              r.offset).reshape(take, self.vps)
            done += take
        return out

    def _poll_latest(self, into: Readings) -> int:
        r = self.regs
        c = self._read_counter()
        if c is None or (self.next is not None and c < self.next):
            return 0
        raw = self.io.read(r.table, r.data_address, self.vps * self.words)
        if raw is None:
            return 0
        v = mr.decode(raw, r.dtype, r.word_order, r.scale, r.offset)
        k3 = 3 * self.k
        into.sample(c, c / self.rate, v[:k3].reshape(self.k, 3), v[k3], v[k3 + 1], v[k3 + 2])
        self.next = c + 1
        self.count("samples")
        return 1

    def close(self) -> None:
        self.io.close()
