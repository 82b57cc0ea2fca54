"""The bench's Modbus controller: Modbus TCP on 127.0.0.1, the shipped ``modbus_tcp.toml``.

This process serves the controller's register map (input and output rings,
``drivers.modbus.controller``); quatd polls it as a client and writes its results back.
The daemon's configuration is the shipped file read as data, its rings resized to the
bench's block and pointed at this server's port.  The relay's output is the input slot's
registers copied back, so its values are not checked.
"""

from __future__ import annotations

import math
import sys
import time
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from quatd.drivers.modbus.controller import INPUT, OUTPUT, ModbusController
from quatd.drivers.modbus.slots import Counter, map_size
from quatd.drivers.peer import Peer, PeerSettings

#: requests in flight for quatd and the relay alike (``pipeline``)
PIPELINE = 4


class ModbusPeer(Peer):
    """Modbus TCP with the shipped ring maps, resized for the bench's block."""

    def __init__(self, st: PeerSettings, tmp: Path) -> None:
        super().__init__(st, tmp)
        # rings of at least 4 blocks: a reader can then always read a block before the
        # writer comes round (with a ring of one block the oldest slot is never safe)
        # and of 20 ms at least: what a Python reader may stall for at times (a ring of 64
        # slots is 7.8 ms at 8192 Hz)
        slots = max(INPUT.slots, 4 * st.block, math.ceil(0.02 * st.rate))
        self.inp = INPUT.model_copy(update={"slots": slots})
        at = max(OUTPUT.counter_address, map_size(self.inp, st.sensors, "in"))
        self.out = OUTPUT.model_copy(update={"slots": slots, "counter_address": at,
                                             "data_address": at + 2})
        if map_size(self.out, st.sensors, "out") > 65536:
            raise SystemExit(f"bench: Modbus rings of {slots} slots do not fit the map")
        # the bench's own register server: pymodbus' would set the latency (server.py)
        self.ctl = ModbusController(st.sensors, st.rate, inputs=self.inp, outputs=self.out,
                                    server="quatd")
        self.ctl.open()
        data = tomllib.loads((resources.files("quatd.examples") / "modbus_tcp.toml")
                             .read_text())
        src, out = data["source"][0], data["sink"][0]
        for sec in (src, out):
            sec["port"] = self.ctl.port
            sec["registers"]["slots"] = slots
            sec["pipeline"] = PIPELINE  # the bench's server answers requests in flight
        # this controller publishes a block of samples, then its counter
        src["registers"]["write_ahead"] = st.block
        out["registers"] |= {"counter_address": at, "data_address": at + 2}
        self.data = data
        self.pending: list[int] = []
        self.body = np.zeros((st.block, st.sensors, 3))
        self.angles = np.zeros((st.block, 3))

    def sections(self) -> dict[str, Any]:
        return {"source": self.data["source"], "sink": self.data["sink"],
                "table": {"order": self.data["table"]["order"]}}

    def relay_cmd(self) -> list[str]:
        return [sys.executable, "-m", "quatd.drivers.modbus.relay", "--port",
                str(self.ctl.port), "--sensors", str(self.st.sensors), "--rate",
                f"{self.st.rate:g}", "--slots", str(self.inp.slots), "--out-slots",
                str(self.out.slots), "--out-address", str(self.out.counter_address),
                "--pipeline", str(PIPELINE)]

    def reset(self) -> None:
        self.pending.clear()
        self.ctl.read_upto = 0
        self.ctl.written = 0
        for m in (self.inp, self.out):  # counters back to 0 for the new round
            self.ctl.io.write(m.counter_address, Counter(m).encode(0))

    def send(self, s: int, body: np.ndarray, angles: np.ndarray) -> float:
        j = len(self.pending)
        self.body[j] = body
        self.angles[j] = angles
        self.pending.append(s)
        if len(self.pending) < self.st.block:
            return math.nan
        t = time.time()  # a controller publishes a block of samples at a time
        self.ctl.push(np.array(self.pending), self.body, self.angles)
        self.pending.clear()
        return t

    def poll(self, timeout: float, sink: list) -> None:
        time.sleep(max(0.0, min(timeout, 0.0005)))
        seq, _, world = self.ctl.pull()
        t = time.time()
        for i, s in enumerate(seq):
            sink.append((int(s), t, world[i].copy(), None))

    def close(self) -> None:
        self.ctl.close()
