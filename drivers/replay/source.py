"""The ``replay`` source: a recorded test fed through the pipeline again.

The file is a quatd recording (``quatd record``) or anything ``quatd correct`` reads (Zarr,
HDF5, CSV, ``.mat``, with the same ``map``); its samples (``seq``, ``t``, ``accel``,
``angles``) are pushed into the assembler at the recorded pace (the sample rate, by the
recorded counter, so gaps stay gaps), at ``speed`` times it, or as fast as the pipeline
takes them (``speed = 0``).  Every sample that follows its predecessor goes straight into the
block, angles in radians as recorded (``Readings.in_order``), so a recording replayed
through the same configuration is corrected to what the daemon published, bit for bit; the
others go through the assembler (their angles converted back to the table's units).

A python-can log (BLF, ASC, candump ``.log``, ...) is replayed by ``quatd replay`` onto a
private bus that the configuration's own CAN source reads (``quatd.drivers.can.player``):
its frames are then decoded by the configured DBC layouts, as live.

The file is read a ``read_rows`` slice at a time: a long test does not have to fit in
memory.  Time: the recorded ``t`` (controller clock); the recorded ``recv_ns`` is not
replayed (arrival is now).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from quatd.stream.config import ConfigPath, FileMap, Strict, TableConfig
from quatd.stream.plugins import Readings, Source


class ReplaySource(Source):
    """Push a recorded test's samples into the pipeline, paced or as fast as possible."""

    class Config(Strict):
        #: the recording or file (relative to the configuration file)
        path: ConfigPath
        #: 1.0: the recorded pace; 2.0 twice as fast; 0: as fast as the pipeline goes
        speed: float = Field(1.0, ge=0.0, le=1000.0)
        #: for a file that is not a quatd recording: which column / dataset holds what
        #: (``[offline] map``'s vocabulary)
        map: FileMap = Field(default_factory=dict)
        #: the file's angle units when it does not say (default: the table's)
        angle_units: Literal["rad", "deg"] | None = None
        #: rows read from the file at a time
        read_rows: int = Field(65536, ge=256, le=1 << 24)

    @classmethod
    def endpoint(cls, options: Config) -> str | None:
        return str(Path(options.path).resolve())

    @classmethod
    def check(cls, options: Config, table: TableConfig, channels) -> list[str]:
        if not Path(options.path).exists():
            return [f"path: {options.path}: no such file"]
        from quatd.offline.correct import DatasetError
        from quatd.offline.formats import InputError, open_input

        try:  # what open would find: the format, the names, the sensors the table has
            open_input(options.path, options.map, options.angle_units, table.sensors,
                       table.angle_units)
        except (InputError, DatasetError) as exc:
            return [f"path: {exc}"]
        return []

    def __init__(self, options: Config, table: TableConfig, channels=None) -> None:
        super().__init__(options, table, channels)
        self.rate = table.sample_rate_hz
        #: radians → the table's angle units (what the assembler's ``sample`` takes)
        self.to_table = 1.0 / table.angle_scale
        self.ds: Any = None
        self.rows = 0
        self.next = 0  # the next row of the file to push
        self.buf: dict[str, np.ndarray] = {}
        self.buf_start = 0
        self.t_start: float | None = None
        self.seq0 = 0
        for key in ("samples", "in_order", "joined"):
            self.counters[key] = 0

    def open(self) -> None:
        from quatd.offline.formats import open_input

        o = self.options
        ds = open_input(o.path, o.map, o.angle_units, self.table.sensors,
                        self.table.angle_units)
        if str(ds["accel"].dtype) != self.table.dtype:
            ds["accel"] = ds["accel"].astype(self.table.dtype)
        self.ds = ds
        self.rows = int(ds.sizes["time"])
        first = int(ds["seq"][0]) if "seq" in ds and self.rows else 0
        self.seq0 = max(first, 0)
        self._load(0)

    def _load(self, start: int) -> None:
        """Rows ``start`` .. of the file into memory (seq, t, accel, angles in radians)."""
        from quatd.offline.correct import attitude_of

        stop = min(self.rows, start + self.options.read_rows)
        part = self.ds.isel(time=slice(start, stop))
        # the recorded angles (radians), also of a time-join recording: its samples are
        # joined again here, the interpolated attitude came from frames not recorded
        att, _ = attitude_of(part.drop_vars("quat", errors="ignore").assign_attrs(
            attitude="angles"))
        rows = np.arange(start, stop, dtype=np.int64)
        seq = part["seq"].values.astype(np.int64) if "seq" in part else rows
        self.buf = {
            "seq": seq,
            # when each row is due, in samples of the recorded counter (a row without
            # one: its place after the first)
            "due": np.where(seq >= 0, seq, self.seq0 + rows),
            "t": (part["t"].values.astype(np.float64) if "t" in part
                  else np.arange(start, stop) / self.rate),
            "accel": np.ascontiguousarray(part["accel"].values),
            "angles": np.ascontiguousarray(self._as_received(
                np.asarray(att.values, dtype=np.float64))),
        }
        self.buf_start = start

    def _as_received(self, angles: np.ndarray) -> np.ndarray:
        """A quatd recording holds (roll, pitch, yaw): given back as the columns the
        configuration's ``angle_permutation`` / ``angle_signs`` map onto them again (another
        file holds its columns as received)."""
        if "table_config" in self.ds.attrs:
            return self.table.received_angles(angles)
        return angles

    @property
    def finished(self) -> bool:
        return self.ds is not None and self.next >= self.rows

    def read(self, into: Readings, timeout: float) -> int:
        if self.finished:
            time.sleep(min(timeout, 0.01))
            return 0
        speed = self.options.speed
        stop = self.rows
        if speed > 0:
            now = time.monotonic()
            if self.t_start is None:
                self.t_start = now
            due_seq = self.seq0 + int((now - self.t_start) * self.rate * speed)
            stop = self._rows_due(due_seq)
            if stop <= self.next:
                nxt = int(self.buf["due"][self.next - self.buf_start]) - self.seq0
                wait = nxt / (self.rate * speed) - (now - self.t_start)
                time.sleep(max(0.0, min(timeout, wait)))
                return 0
        return self._push(into, stop)

    def _rows_due(self, due_seq: int) -> int:
        """The first row from ``next`` whose sample is not yet due at ``due_seq``, within
        the rows in memory (the read after them loads the next ones)."""
        if not self.buf_start <= self.next < self.buf_start + len(self.buf["seq"]):
            self._load(self.next)
        later = self.buf["due"][self.next - self.buf_start:] > due_seq
        ahead = int(np.argmax(later)) if later.any() else len(later)
        return self.next + ahead

    def _push(self, into: Readings, stop: int) -> int:
        pushed = 0
        now = time.monotonic_ns()
        while self.next < stop:
            r = self.next
            if not self.buf_start <= r < self.buf_start + len(self.buf["seq"]):
                self._load(r)
            b = self.buf
            i = r - self.buf_start
            seq = int(b["seq"][i])
            t = float(b["t"][i])
            io = into.in_order()
            if io is not None and io[0] == seq:
                block = io[1]
                block.accel[block.n] = b["accel"][i]
                block.angles[block.n] = b["angles"][i]
                into.commit_in_order(seq, t, now)
                self.counters["in_order"] += 1
            else:
                a = b["angles"][i] * self.to_table
                into.sample(seq if seq >= 0 else None, t, b["accel"][i], float(a[0]),
                            float(a[1]), float(a[2]), now)
                self.counters["joined"] += 1
            self.next += 1
            pushed += 1
            if into.ready():
                break
        self.counters["samples"] += pushed
        return pushed
