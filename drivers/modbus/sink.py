"""The ``modbus`` sink: samples written into the controller's register map (client mode) or
into the one quatd serves (server mode), a ``fields`` map or the ``ring`` / ``latest``
preset.  Slot values are written first, the counter last, so a reader that trusts the
counter never sees a half-written sample."""

from __future__ import annotations

import numpy as np
from quatd.drivers.modbus import kernel
from quatd.drivers.modbus.codec import CounterCodec, FieldCodec, RegisterImage
from quatd.drivers.modbus.config import ModbusSinkConfig, map_endpoint
from quatd.drivers.modbus.explain import (
    explain_section,
    section_problems,
    shared_line_problems,
)
from quatd.drivers.modbus.io import ServerIO, make_io
from quatd.drivers.modbus.link import Batch
from quatd.drivers.modbus.maps import section_map
from quatd.drivers.modbus.plan import Planner, Request

from quatd.stream.block import Block
from quatd.stream.channels import resolve
from quatd.stream.config import TableConfig
from quatd.stream.plugins import Sink
from quatd.stream.status import Status

#: the status bit of a sample one of whose values the map's type cannot hold as computed
SATURATED = int(Status.SATURATED)


class ModbusSink(Sink):
    """Write corrected samples into a register map.  A failed write drops the block and
    counts it; a ring slot whose sample never reached quatd is written with status all ones
    (``0xFFFF``) and NaN values (0 for integer types), never left stale.  A sample with a
    value its field's type cannot hold (clipped to an integer range, or not a number in
    an integer, written as 0) is written with ``Status.SATURATED`` in its status, so the
    controller never reads such a value with status 0 (counted: ``saturated`` values
    clipped, ``invalid_written`` values not a number written as 0)."""

    Config = ModbusSinkConfig

    @classmethod
    def endpoint(cls, options: ModbusSinkConfig) -> str | None:
        return map_endpoint(options)

    @classmethod
    def check(cls, options: ModbusSinkConfig, table: TableConfig, channels) -> list[str]:
        problems = []
        for i, ref in enumerate(options.values or []):
            try:
                resolve(ref, channels)
            except KeyError as exc:
                problems.append(f"values.{i}: {exc.args[0]}")
        if options.registers.table == "input" and options.mode == "client" and (
                options.registers.layout != "fields"):
            problems.append("registers.table: a client cannot write input registers: use "
                            "'holding'")
        return problems + section_problems(options, table, "out", channels)

    @classmethod
    def check_together(cls, sections, table: TableConfig) -> list[str]:
        return shared_line_problems(sections, table)

    @classmethod
    def explain(cls, options: ModbusSinkConfig, table: TableConfig, channels) -> list[str]:
        return explain_section(options, table, "out")

    def __init__(self, options: ModbusSinkConfig, table: TableConfig, channels=None) -> None:
        super().__init__(options, table, channels)
        fm = self.fm = section_map(options.registers, table.sensors, "out", options.values)
        self.ring = fm.slots > 1
        self.planner = Planner(fm, "out", options.max_registers)
        self.image = RegisterImage(fm.tables())
        run = fm.slots
        self.codec = FieldCodec(fm.fields, fm.slots, fm.stride, self.image, run)
        self.counter_codec = (CounterCodec(fm.counter, self.image)
                              if fm.counter is not None else None)
        #: the slot's columns: tag, status (-1: none), and per channel its elements' flat
        #: indices
        self.tag_col = self.status_col = -1
        self.tag_span = self.no_sample = 1
        #: coils: (column, status bit mask, or 0 for ``status``: any bit)
        self.bits: list[tuple[int, int]] = []
        picks: dict[str, tuple[list[int], list[int]]] = {}
        for j, f in enumerate(fm.fields):
            if f.table == "coil":
                n = f.quantity.partition(".")[2]
                self.bits.append((j, (1 << int(n)) if n else 0))
            elif f.quantity == "tag":
                self.tag_col, self.tag_span = j, 1 << (16 * f.words)
            elif f.quantity == "status":
                self.status_col, self.no_sample = j, (1 << (16 * f.words)) - 1
            else:
                spec, idx = resolve(f.quantity, self.channels)
                src, dst = picks.setdefault(spec.name, ([], []))
                src.append(idx)
                dst.append(j)
        self.picks = [(name, np.array(src, dtype=np.intp), np.array(dst, dtype=np.intp))
                      for name, (src, dst) in picks.items()]
        #: the channel values' columns (checked against their types, ``_flag``)
        self.value_cols = np.array(sorted(j for _, _, dst in self.picks for j in dst),
                                   dtype=np.intp)
        #: values clipped, values not a number written as 0, since last counted
        self.flag_counts = np.zeros(2, dtype=np.int64)
        self.bit_cols = np.array([c for c, _ in self.bits], dtype=np.intp)
        self.bit_masks = np.array([m for _, m in self.bits], dtype=np.int64)
        #: a ring whose slots carry their sample's tag (readers check it)
        self.tagged = self.ring and self.tag_col >= 0
        self.values = np.zeros((max(run, table.block_size), len(fm.fields)))
        self.slot_index = np.zeros(table.block_size, dtype=np.intp)
        for name, src, dst in self.picks:  # compiled now for each channel's type, not at
            # the first block
            kernel.place(self.values, 0, self.slot_index[:0],
                         np.zeros((1, 1), dtype=self.channels[name].dtype), src[:0], dst[:0])
        self.written = 0
        # one slot: its writes, the counter's request last (merged where it neighbours
        # the values: one request is one atomic update of the server's registers)
        reqs = self.planner.run(0, 1, True)
        c = fm.counter
        self.latest_reqs = tuple(sorted(reqs, key=lambda r: c is not None and (
            r.address <= c.address < r.address + r.count)))
        self.io = make_io(options, fm.end(), self.counters, "modbus sink")
        self.batches: dict[tuple[Request, ...], Batch] = {}

    def open(self) -> None:
        if isinstance(self.io, ServerIO):
            self.io.open()
        else:
            self.io.ensure()

    def _fill(self, rows: np.ndarray, block: Block, sel: slice | np.ndarray,
              index: np.ndarray, first: int, span: int) -> None:
        """``rows[:span]`` for samples ``first ..``: the block's rows ``sel`` at ``index``,
        every other row a missing sample (compiled: ``kernel.fill_slots`` / ``place``)."""
        kernel.fill_slots(rows, span, index, block.status[sel], self.status_col,
                          self.no_sample, self.bit_cols, self.bit_masks, self.tag_col, first,
                          self.tag_span)
        for name, src, dst in self.picks:
            ch = block.channels[name].reshape(block.size, -1)[sel]
            kernel.place(rows, span, index, ch, src, dst)
        if kernel.flag_unrepresentable(rows, index, self.codec.desc, self.value_cols,
                                       self.status_col, self.bit_cols, self.bit_masks,
                                       SATURATED, self.flag_counts):
            clipped, nonfinite = (int(v) for v in self.flag_counts)
            self.flag_counts[:] = 0
            if clipped:
                self.count("saturated", clipped)
            if nonfinite:
                self.count("invalid_written", nonfinite)

    def _write(self, reqs: tuple[Request, ...]) -> bool:
        """Write ``reqs`` from the image, in order (pipelined up to ``pipeline``)."""
        b = self.batches.get(reqs)
        if b is None:  # each batch made once (its image views included)
            if len(self.batches) > 4096:
                self.batches.clear()
            b = self.batches[reqs] = Batch([
                ("coils" if r.table == "coil" else "write", r.unit, r.address,
                 self.image.span(r.table, r.unit, r.address, r.count)) for r in reqs])
        return not len(b) or self.io.run(b)

    def _encode_counter(self, value: int) -> None:
        if self.counter_codec is not None:
            self.counter_codec.encode(value)

    def send(self, block: Block) -> None:
        n = block.n
        fm = self.fm
        last = int(block.seq[n - 1])
        rows = self.values
        if not self.ring:
            idx = self.slot_index[:1]
            idx[0] = 0
            self._fill(rows, block, slice(n - 1, n), idx, last, 1)  # the newest only
            self.codec.encode(rows, 0, 1, self.image)
            self._encode_counter(last + 1)
            # the counter's request after the others are acknowledged: a reader of the
            # newest sample trusts the counter, it has no ring of tags to check
            ok = self._write(self.latest_reqs[:-1]) and self._write(self.latest_reqs[-1:])
        else:
            # the newest samples up to `last`, each in its slot; a sample missing from the
            # block is written as missing so the reader never sees stale data from the
            # first slot not yet written (samples lost between two blocks too)
            first = max(last - fm.slots + 1, self.written)
            span = last - first + 1
            idx = self.slot_index[:n]
            np.subtract(block.seq[:n], first, out=idx)
            sel: slice | np.ndarray = slice(0, n)
            if idx[0] < 0:  # samples older than the ring holds (seq is increasing)
                sel = np.flatnonzero(idx >= 0)
                idx = idx[sel]
            self._fill(rows, block, sel, idx, first, span)
            reqs: tuple[Request, ...] = ()
            done = 0
            wrap = 1 << fm.counter_bits
            while done < span:
                m = first + done
                slot = fm.slot_of(m)
                take = min(span - done, fm.slots - slot, wrap - m % wrap)
                self.codec.encode(rows[done:done + take], slot, take, self.image)
                reqs += self.planner.run(slot, take)
                done += take
            if fm.counter is None:
                ok = self._write(reqs)
            elif self.tagged:
                # every slot carries its sample's tag, and a reader takes a slot only when
                # the tag is the one expected: a slot whose write failed still holds an
                # older tag (a loss, never a wrong value), so the counter may go with them
                self._encode_counter(last + 1)
                ok = self._write(reqs + self.planner.counter())
            else:
                # the counter only once every slot is acknowledged: a reader trusting it
                # must never find a slot whose write failed
                ok = self._write(reqs)
                if ok:
                    self._encode_counter(last + 1)
                    ok = self._write(self.planner.counter())
        if ok:
            self.written = last + 1
            self.count("blocks")
        else:
            self.count("dropped_blocks")

    def close(self) -> None:
        self.io.close()

