"""A simulated PLC that speaks any map: the source map of a configuration is what it
publishes (the simulator's body-frame readings and attitude), its sink map is where it
expects quatd's results.

    python -m quatd.drivers.modbus.controller --config config/modbus_plc.toml [--port P]

(the controller's ``--config``).  Holding and input registers are two images, as in a PLC.
Publishing follows quatd's reading of a map: a ring slot per sample, then the counter
(samples written so far); a one-slot map holds the newest sample and a counter equal to
its number (and its ``writing`` field, if the map has one, set to that number before the
values).  Each sample is written in one step under the server's lock: a request never sees
half of one.  Reading back follows the sink: a ring's counter is samples written so far, a
one-slot map's newest sample is the counter less one; a slot whose tag is not its sample's
is not taken (a late write), nor one marked missing.
"""

from __future__ import annotations

import math

import numpy as np
from quatd.drivers.modbus.codec import ROW, CounterCodec, FieldCodec, RegisterImage
from quatd.drivers.modbus.config import ModbusConfig, ModbusSinkConfig
from quatd.drivers.modbus.maps import section_map
from quatd.drivers.modbus.server import RegisterServer

from quatd.stream.config import TableConfig

_AXES = {"x": 0, "y": 1, "z": 2}
_ANGLES = {"roll": 0, "pitch": 1, "yaw": 2}


class ServerImage(RegisterImage):
    """A ``RegisterImage`` over a split ``RegisterServer``: every unit id is the one PLC."""

    def __init__(self, server: RegisterServer) -> None:
        self.keys = {}
        self.flat = server.flat
        self.shadow = False

    def base(self, table: str, unit: int, shadow: bool = False) -> int:
        return ROW * ("holding", "input", "coil", "discrete").index(table)


class MapController:
    """Serve ``source``'s map filled with samples and read ``sink``'s map back."""

    def __init__(self, table: TableConfig, source: ModbusConfig, sink: ModbusSinkConfig,
                 host: str = "127.0.0.1", port: int = 0) -> None:
        self.k = table.sensors
        self.rate = table.sample_rate_hz
        #: the attitude as the table's angle units say (the simulator's is in rad)
        self.angle_scale = 180.0 / math.pi if table.angle_units == "deg" else 1.0
        self.inp = section_map(source.registers, self.k, "in")
        self.out = section_map(sink.registers, self.k, "out", sink.values)
        self.server = RegisterServer(ROW, host, port, split=True)
        self.image = ServerImage(self.server)
        self.written = 0
        self.read_upto = 0
        #: output slots whose tag was not the sample expected there
        self.stale_slots = 0
        run = max(self.inp.slots, 1)
        self.enc = FieldCodec(self.inp.fields, self.inp.slots, self.inp.stride, self.image,
                              run)
        self.rows = np.zeros((run, len(self.inp.fields)))
        self.in_counter = CounterCodec(self.inp.counter, self.image)
        #: a one-slot map's ``writing`` field: the sample being written, set before its values
        self.in_writing = (CounterCodec(self.inp.writing, self.image)
                           if self.inp.writing is not None else None)
        self.dec = FieldCodec(self.out.fields, self.out.slots, self.out.stride, self.image,
                              self.out.slots)
        self.out_rows = np.zeros((self.out.slots, len(self.out.fields)))
        self.out_counter = (CounterCodec(self.out.counter, self.image)
                            if self.out.counter is not None else None)
        q = {f.quantity: j for j, f in enumerate(self.out.fields)}
        self.tag_col, self.status_col = q.get("tag"), q.get("status")
        self.tag_span = (1 << (16 * self.out.fields[self.tag_col].words)
                         if self.tag_col is not None else 0)
        self.world_cols = [q.get(f"world.{k}.{a}") for k in range(self.k) for a in "xyz"]

    @property
    def port(self) -> int:
        return self.server.port

    def open(self) -> None:
        self.server.start()

    def _source_rows(self, seq: np.ndarray, body: np.ndarray, angles: np.ndarray) -> None:
        for j, f in enumerate(self.inp.fields):
            parts = f.quantity.split(".")
            if parts[0] == "accel":
                self.rows[:len(seq), j] = body[:, int(parts[1]), _AXES[parts[2]]]
            elif parts[0] == "attitude":
                self.rows[:len(seq), j] = angles[:, _ANGLES[parts[1]]] * self.angle_scale
            elif parts[0] == "fault":  # the simulated sensors are healthy
                self.rows[:len(seq), j] = 0.0
            else:  # timestamp
                self.rows[:len(seq), j] = seq / self.rate

    def push(self, seq: np.ndarray, body: np.ndarray, angles: np.ndarray) -> None:
        """Publish consecutive samples ``seq`` (body (n, K, 3) in the table's units, angles
        (n, 3) rad), then the counter."""
        fm = self.inp
        if not len(seq):
            return
        if fm.slots == 1:  # the newest sample only
            seq, body, angles = seq[-1:], body[-1:], angles[-1:]
        else:  # what the ring still holds
            seq, body, angles = seq[-fm.slots:], body[-fm.slots:], angles[-fm.slots:]
        self._source_rows(seq, body, angles)
        with self.server.lock:
            if self.in_writing is not None:
                self.in_writing.encode(int(seq[-1]))
            done = 0
            while done < len(seq):
                slot = fm.slot_of(int(seq[done]))
                take = min(len(seq) - done, fm.slots - slot)
                self.enc.encode(self.rows[done:done + take], slot, take, self.image)
                done += take
            last = int(seq[-1])
            self.in_counter.encode(last if fm.slots == 1 else last + 1)
        self.written = last + 1

    def pull(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """New samples in the sink's map since the last pull: seq, status, world (n, K, 3)
        (NaN where the map carries no world element)."""
        fm = self.out
        with self.server.lock:
            c = self.out_counter.decode() if self.out_counter is not None else 0
            if fm.slots == 1:
                seq = np.arange(max(self.read_upto, c - 1), c)
            else:
                seq = np.arange(max(self.read_upto, c - fm.slots + 1), c)
            for i, s in enumerate(seq):  # slot by slot: a few per pull
                slot = fm.slot_of(int(s))
                self.dec.decode(self.image, slot, 1, self.out_rows[i:i + 1])
        rows = self.out_rows[:len(seq)]
        keep = np.ones(len(seq), dtype=bool)
        if self.status_col is not None:
            keep &= rows[:, self.status_col] != (1 << (16 * fm.fields[
                self.status_col].words)) - 1
        if self.tag_col is not None:
            stale = keep & (rows[:, self.tag_col] != seq % self.tag_span)
            self.stale_slots += int(np.count_nonzero(stale))
            keep &= ~stale
        status = (rows[:, self.status_col].astype(np.uint16) if self.status_col is not None
                  else np.zeros(len(seq), dtype=np.uint16))
        world = np.full((len(seq), self.k * 3), np.nan)
        for i, col in enumerate(self.world_cols):
            if col is not None:
                world[:, i] = rows[:, col]
        self.read_upto = int(c)
        return seq[keep], status[keep], world[keep].reshape(-1, self.k, 3)

    def close(self) -> None:
        self.server.close()


def maps_of(cfg, options: dict) -> tuple[ModbusConfig, ModbusSinkConfig]:
    """The first Modbus source and sink sections of a validated configuration."""
    src = next((options[("source", i)] for i, s in enumerate(cfg.source)
                if s.driver == "modbus"), None)
    snk = next((options[("sink", i)] for i, s in enumerate(cfg.sink)
                if s.driver == "modbus"), None)
    if src is None or snk is None:
        raise SystemExit("controller --config: the file needs a modbus source and sink")
    return src, snk

