"""The ``modbus`` sink: samples written into the controller's register map (client mode) or
into the one quatd serves (server mode)."""

from __future__ import annotations

import numpy as np
from quatd.drivers.modbus.config import ModbusSinkConfig, map_endpoint
from quatd.drivers.modbus.io import ServerIO, make_io
from quatd.drivers.modbus.slots import (
    MAX_WRITE,
    NO_SAMPLE,
    Counter,
    encode_out,
    map_problems,
    slot_registers,
)

from quatd.stream.block import Block
from quatd.stream.channels import resolve
from quatd.stream.config import TableConfig
from quatd.stream.plugins import Sink


class ModbusSink(Sink):
    """Write corrected samples into a register map: the controller's (client mode) or the
    one quatd serves (server mode).  A failed write drops the block and counts it."""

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
        if options.registers.table == "input" and options.mode == "client":
            problems.append("registers.table: a client cannot write input registers: use "
                            "'holding'")
        # a reader never trusts the oldest slot (the writer may be rewriting it), so a ring
        # of exactly one block would lose one sample of every block
        if options.registers.layout == "ring" and options.registers.slots <= table.block_size:
            problems.append(f"registers.slots: the ring must hold a whole block and more "
                            f"(> {table.block_size} slots; 4 blocks leave the reader time)")
        values = len(options.values) if options.values else None
        return problems + map_problems(options.registers, table.sensors, "out", values)

    def __init__(self, options: ModbusSinkConfig, table: TableConfig, channels=None) -> None:
        super().__init__(options, table, channels)
        self.k = table.sensors
        self.regs = options.registers
        #: the values of a slot: per channel, its elements' flat indices and their places
        refs = options.values or self.channels["world"].elements()
        picks: dict[str, tuple[list[int], list[int]]] = {}
        for j, ref in enumerate(refs):
            spec, idx = resolve(ref, self.channels)
            src, dst = picks.setdefault(spec.name, ([], []))
            src.append(idx)
            dst.append(j)
        self.picks = [(name, np.array(src), np.array(dst)) for name, (src, dst) in picks.items()]
        self.nvalues = len(refs)
        self.per = slot_registers(self.regs, self.k, "out", self.nvalues)
        self.io = make_io(options, self.k, "out", self.counters, "modbus sink", self.nvalues)
        self.counter = Counter(self.regs)
        self.status = np.zeros(self.regs.slots, dtype=np.uint16)
        self.world = np.zeros((self.regs.slots, self.nvalues))
        self.values = np.zeros((table.block_size, self.nvalues))
        self.written = 0

    def open(self) -> None:
        if isinstance(self.io, ServerIO):
            self.io.open()
        else:
            self.io.ensure()

    def _values(self, block: Block) -> np.ndarray:
        """The block's slot values (size, V): its picked channel elements."""
        vals = self.values
        for name, src, dst in self.picks:
            vals[:block.n, dst] = block.channels[name].reshape(block.size, -1)[:block.n, src]
        return vals

    def send(self, block: Block) -> None:
        n = block.n
        r = self.regs
        per = self.per
        last = int(block.seq[n - 1])
        values = self._values(block)
        if r.layout == "latest":
            regs, bad = encode_out(r, block.seq[n - 1:n], block.status[n - 1:n],
                                   values[n - 1:n])
            ok = self.io.write(r.data_address, regs) and self.io.write(
                r.counter_address, self.counter.encode(last + 1))
        else:
            # the newest samples up to `last`, each in slot seq % slots; a sample missing
            # from the block is written as NO_SAMPLE so the reader never sees stale data
            # from the first slot not yet written (samples lost between two blocks too)
            first = max(last - r.slots + 1, self.written)
            span = last - first + 1
            status, world = self.status[:span], self.world[:span]
            status[:] = NO_SAMPLE
            world[:] = np.nan
            idx = block.seq[:n] - first
            keep = idx >= 0
            status[idx[keep]] = block.status[:n][keep]
            world[idx[keep]] = values[:n][keep]
            regs, bad = encode_out(r, np.arange(first, last + 1), status, world)
            ok = True
            done = 0
            per_req = max(1, MAX_WRITE // per)
            while ok and done < span:
                slot = (first + done) % r.slots
                take = min(span - done, r.slots - slot, per_req)
                ok = self.io.write(r.data_address + slot * per,
                                   regs[done * per:(done + take) * per])
                done += take
            ok = ok and self.io.write(r.counter_address, self.counter.encode(last + 1))
        if bad:
            self.count("saturated", bad)
        if ok:
            self.written = last + 1
            self.count("blocks")
        else:
            self.count("dropped_blocks")

    def close(self) -> None:
        self.io.close()
