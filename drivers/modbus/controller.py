"""The simulated controller as a Modbus server (TCP or RTU): for tests and the bench.

It serves one register map holding two rings: the *input* ring, which it fills with the
simulator's body-frame readings and attitude (what a real controller would publish), and the
*output* ring, which quatd (in client mode) writes its corrected samples into.  Both use the
layout of ``quatd.drivers.modbus.slots``.

    python -m quatd.drivers.modbus.controller --port 5020 --rate 1024 --sensors 4 --seconds 20 \\
        [--epoch UNIX_TIME] [--server pymodbus|quatd] [--block N]

With ``--epoch`` the sample counter follows wall-clock time since that instant, so a
restarted controller continues where time says it should be (the samples it missed while
down are a gap for quatd to detect).  ``--block N`` publishes N samples at a time, when the
last is due (a controller's block); ``--server quatd`` serves with ``server.py`` instead of
pymodbus.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time

import numpy as np
from quatd.drivers.modbus import registers as mr
from quatd.drivers.modbus.config import ModbusConfig, RegisterMap
from quatd.drivers.modbus.io import ServerIO
from quatd.drivers.modbus.server import RegisterServer
from quatd.drivers.modbus.slots import (
    NO_SAMPLE,
    Counter,
    decode_out,
    map_size,
    slot_registers,
    slot_values,
)

INPUT = RegisterMap(counter_address=0, data_address=2, slots=64)
OUTPUT = RegisterMap(counter_address=4000, data_address=4002, slots=64)


class FastIO:
    """``server.RegisterServer`` with ``ServerIO``'s calls: the controller's own reads and
    writes go to the image directly, under the server's lock."""

    def __init__(self, size: int, host: str, port: int) -> None:
        self.server = RegisterServer(size, host, port)
        self.port = self.server.port

    def open(self) -> None:
        self.server.start()

    def read(self, table: str, address: int, count: int) -> np.ndarray:
        with self.server.lock:
            return self.server.regs[address:address + count].copy()

    def write(self, address: int, regs: np.ndarray) -> bool:
        with self.server.lock:
            self.server.regs[address:address + len(regs)] = regs
        return True

    def close(self) -> None:
        self.server.close()


class ModbusController:
    """Server-side register map plus the controller's writes and reads of it."""

    def __init__(self, sensors: int, rate: float, transport: str = "tcp",
                 host: str = "127.0.0.1", port: int = 0, serial_port: str | None = None,
                 baudrate: int = 115200, inputs: RegisterMap = INPUT,
                 outputs: RegisterMap = OUTPUT, server: str = "pymodbus") -> None:
        self.k = sensors
        self.rate = rate
        self.inp, self.out = inputs, outputs
        size = max(map_size(inputs, sensors, "in"), map_size(outputs, sensors, "out"))
        cfg = ModbusConfig(mode="server", transport=transport, host=host, port=port,
                           serial_port=serial_port, baudrate=baudrate)
        self.counters: dict[str, int] = {}
        if server == "quatd" and transport == "tcp":
            self.io: ServerIO | FastIO = FastIO(size, host, port)
        else:
            self.io = ServerIO(cfg, size, self.counters, "simulated controller")
        self.written = 0
        self.read_upto = 0
        #: output slots whose tag was not the sample expected there (a late write landed)
        self.stale_slots = 0

    def open(self) -> None:
        self.io.open()

    @property
    def port(self) -> int:
        return self.io.port

    def push(self, seq: np.ndarray, body: np.ndarray, angles: np.ndarray) -> None:
        """Write samples (consecutive ``seq``) into the input ring, then the counter."""
        r = self.inp
        vps = slot_values(self.k, "in")
        per = vps * mr.words(r.dtype)
        rows = np.hstack([body.reshape(len(seq), -1), angles])
        regs, _ = mr.encode(rows, r.dtype, r.word_order, r.scale, r.offset)
        done = 0
        while done < len(seq):  # contiguous slot runs, one write each
            slot = int(seq[done]) % r.slots
            take = min(len(seq) - done, r.slots - slot)
            self.io.write(r.data_address + slot * per, regs[done * per:(done + take) * per])
            done += take
        self.written = int(seq[-1]) + 1
        self.io.write(r.counter_address, Counter(r).encode(self.written))

    def pull(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """New samples in the output ring since the last pull: seq, status, world (n, K, 3).

        Like any ring reader, samples overwritten before they could be read are skipped
        (they show up as loss), and NO_SAMPLE slots and slots whose tag is not the sample
        expected there (counted in ``stale_slots``) are not returned.
        """
        r = self.out
        per = slot_registers(r, self.k, "out")
        c = Counter(r).decode(self.io.read("holding", r.counter_address, 2))
        first = max(self.read_upto, c - r.slots)
        seq = np.arange(first, c)
        raw = np.empty((len(seq), per), dtype=np.uint16)
        done = 0
        while done < len(seq):  # contiguous slot runs, one read each
            slot = int(seq[done]) % r.slots
            take = min(len(seq) - done, r.slots - slot)
            raw[done:done + take] = self.io.read("holding", r.data_address + slot * per,
                                                 take * per).reshape(take, per)
            done += take
        tag, status, world = decode_out(r, raw, self.k)
        # slots the writer may have reused while we were reading them are not trusted
        c2 = Counter(r).decode(self.io.read("holding", r.counter_address, 2))
        keep = seq >= c2 - r.slots + 1
        # a slot quatd wrote for a sample that never reached it is not a sample
        keep &= status != NO_SAMPLE
        # a slot still holding another sample (a late write) is not this sample
        stale = keep & (tag != (seq & 0xFFFF))
        self.stale_slots += int(np.count_nonzero(stale))
        keep &= ~stale
        self.read_upto = c
        return seq[keep], status[keep], world[keep]

    def close(self) -> None:
        self.io.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="quatd.drivers.modbus.controller",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=None,
                    help="default 5020, or the --config source's port")
    ap.add_argument("--rate", type=float, default=1024.0)
    ap.add_argument("--sensors", type=int, default=4)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--epoch", type=float, default=None)
    ap.add_argument("--server", choices=["pymodbus", "quatd"], default="pymodbus",
                    help="pymodbus' server, or the bench's own (server.py: much faster)")
    ap.add_argument("--config", default=None,
                    help="serve this configuration's Modbus maps (its source's map filled, "
                         "its sink's read): a PLC of any map (plc.py); rate, sensors and "
                         "angle units from its [table]")
    ap.add_argument("--block", type=int, default=0,
                    help="publish samples this many at a time, when the last is due (a "
                         "controller's block); default: whatever is due every 2 ms")
    args = ap.parse_args(argv)
    from quatd.drivers.sim.source import SimSource

    from quatd.stream.config import ConfigError, load_config, validate

    plc = None
    if args.config is not None:
        from quatd.drivers.modbus.plc import MapController, maps_of

        try:
            pcfg, popts = load_config(args.config)
        except ConfigError as exc:
            raise SystemExit(str(exc)) from None
        args.sensors, args.rate = pcfg.table.sensors, pcfg.table.sample_rate_hz
        src, snk = maps_of(pcfg, popts)
        plc = MapController(pcfg.table, src, snk, host=args.host,
                            port=src.port if args.port is None else args.port)
    cfg, opts = validate({"table": {"sensors": args.sensors, "sample_rate_hz": args.rate},
                          "source": [{"driver": "sim", "profile": "sine",
                                      "rotation_deg": 15.0}],
                          "sink": [{"driver": "memory"}]})
    sim = SimSource(opts[("source", 0)], cfg.table)
    ctl = plc or ModbusController(args.sensors, args.rate, host=args.host,
                                  port=5020 if args.port is None else args.port,
                                  server=args.server)
    ctl.open()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    epoch = args.epoch if args.epoch is not None else time.time()
    print("ready", flush=True)
    end = time.time() + args.seconds
    try:
        while time.time() < end:
            due = int((time.time() - epoch) * args.rate)
            if args.block:
                due -= due % args.block
            if due > ctl.written:
                seq = np.arange(max(ctl.written, due - ctl.inp.slots), due)
                tr = sim.truth(seq)
                ctl.push(seq, tr["body"], tr["angles"])
            time.sleep(0.0002 if args.block else 0.002)
    finally:
        ctl.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
