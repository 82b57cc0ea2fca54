"""Modbus TCP and RTU transport on pymodbus: client mode and server mode, ring and latest.

Register maps (``[source.registers]`` / ``[sink.registers]``)::

    layout = "ring"            # or "latest"
    table = "holding"          # or "input" (read-only: sources only)
    dtype = "float32"          # int16 uint16 int32 uint32 float32 float64
    word_order = "ABCD"        # ABCD CDAB BADC DCBA (see quatd.drivers.modbus.registers)
    scale = 1.0                # physical = raw · scale + offset
    offset = 0.0
    counter_address = 0        # uint32 (same word order): samples written so far
    data_address = 2           # ring: first slot; latest: the values
    slots = 64                 # ring only
    write_ahead = 8            # ring source only: samples the writer may put in the ring
                               # before it advances the counter (a block published at once)

A source slot (or the latest block) holds, in ``dtype``: ``accel 0..K-1 (x, y, z)`` then
``roll, pitch, yaw``.  A sink slot holds two uint16 registers, ``tag`` (the sample number
mod 65536) and ``status`` (the ``quatd.stream.status`` bits; both byte-swapped for BADC/DCBA),
then ``world 0..K-1 (x, y, z)`` in ``dtype``.  Sample n of a ring lives in slot
``n % slots``; the writer fills the slot, then advances the counter.  A controller that
fills several slots (a block) before advancing its counter is rewriting slots that still
look valid, so a source never trusts the ``write_ahead`` oldest slots the counter covers
(set it to the most samples the controller writes per counter update; 8 by default).
An output slot whose
sample never reached quatd (a gap) is written with status ``0xFFFF`` (``NO_SAMPLE``) and
NaN (0 for integer types), never left stale.  A reader accepts slot ``n % slots`` as
sample n only if its tag is ``n % 65536``: a write that lands late (a timed-out request
the server executes after newer ones) then shows as a lost sample, never as wrong data.

Modes: ``client`` (quatd polls the controller's registers and writes results into them) and
``server`` (quatd serves a register map: a controller writes its samples into it, or polls
quatd's results from it).  ``transport = "tcp"`` (host, port) or ``"rtu"`` (serial port).

Polling keeps up with the sample rate: a ring is read when it is a quarter full (or at
``poll_hz``); slots overwritten before they were read are counted (``missed_slots``) and
become a gap the assembler flags.  Reads are at most 125 registers, writes 123.
Connection loss → reconnect with capped exponential backoff, never a busy loop; exception
responses and timeouts are counted and logged with the register address; a short or
malformed response never crashes.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from typing import Any, Literal

import numpy as np
from pydantic import Field, model_validator
from quatd.drivers.modbus import registers as mr

from quatd.stream.assembler import SeqUnwrapper
from quatd.stream.block import Block
from quatd.stream.config import Strict, TableConfig
from quatd.stream.plugins import Readings, Sink, Source

log = logging.getLogger("quatd.modbus")

MAX_READ, MAX_WRITE = 125, 123
#: status written into an output ring slot whose sample never reached quatd
NO_SAMPLE = 0xFFFF


class RegisterMap(Strict):
    layout: Literal["ring", "latest"] = "ring"
    table: Literal["holding", "input"] = "holding"
    dtype: Literal["int16", "uint16", "int32", "uint32", "float32", "float64"] = "float32"
    word_order: Literal["ABCD", "CDAB", "BADC", "DCBA"] = "ABCD"
    scale: float = 1.0
    offset: float = 0.0
    counter_address: int = Field(0, ge=0, le=65533)
    data_address: int = Field(2, ge=0, le=65535)
    slots: int = Field(64, ge=2, le=4096)
    #: ring source: most samples the writer fills before it advances the counter; the
    #: slots those may overwrite are never trusted (quatd's own sink writes tagged slots)
    write_ahead: int = Field(8, ge=1, le=4095)

    @model_validator(mode="after")
    def _scale(self) -> RegisterMap:
        if self.scale == 0:
            raise ValueError("scale must not be 0")
        return self


class ModbusConfig(Strict):
    mode: Literal["client", "server"] = "client"
    transport: Literal["tcp", "rtu"] = "tcp"
    host: str = "127.0.0.1"
    port: int = Field(502, ge=0, le=65535)
    serial_port: str | None = None
    baudrate: int = Field(115200, gt=0)
    parity: Literal["N", "E", "O"] = "N"
    stopbits: Literal[1, 2] = 1
    device_id: int = Field(1, ge=0, le=247)
    timeout_s: float = Field(0.1, gt=0, le=10)
    reconnect_min_s: float = Field(0.1, gt=0)
    reconnect_max_s: float = Field(5.0, gt=0)
    #: polls per second; default: a ring when a quarter full, ``latest`` at the sample rate
    poll_hz: float | None = Field(None, gt=0)
    registers: RegisterMap = Field(default_factory=RegisterMap)

    @model_validator(mode="after")
    def _serial(self) -> ModbusConfig:
        if self.transport == "rtu" and not self.serial_port:
            raise ValueError("transport 'rtu' needs serial_port")
        return self


#: registers at the start of every sink slot: tag (sample number mod 65536), status
OUT_HEADER = 2


def slot_values(k: int, direction: str) -> int:
    """Values in ``dtype`` per slot: accel + attitude (``"in"``) or world (``"out"``)."""
    return 3 * k + 3 if direction == "in" else 3 * k


def slot_registers(regs: RegisterMap, k: int, direction: str) -> int:
    """Registers per slot (a sink slot starts with the ``OUT_HEADER`` registers)."""
    header = OUT_HEADER if direction == "out" else 0
    return header + slot_values(k, direction) * mr.words(regs.dtype)


def encode_out(regs: RegisterMap, seq: np.ndarray, status: np.ndarray,
               world: np.ndarray) -> tuple[np.ndarray, int]:
    """Registers of sink slots for samples ``seq`` (n,), ``status`` (n,), ``world`` (n, 3K).

    Returns the registers (n × slot size) and how many values saturated or were NaN.
    """
    n = len(seq)
    tag, _ = mr.encode(np.asarray(seq, dtype=np.float64) % 65536, "uint16", regs.word_order)
    st, _ = mr.encode(status, "uint16", regs.word_order)
    vec, bad = mr.encode(world, regs.dtype, regs.word_order, regs.scale, regs.offset)
    out = np.hstack([tag.reshape(n, 1), st.reshape(n, 1), vec.reshape(n, -1)])
    return out.reshape(-1), bad


def decode_out(regs: RegisterMap, raw: np.ndarray,
               k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sink slots' registers (n × slot size) → tag (n,), status (n,) uint16, world (n, K, 3)."""
    raw = np.asarray(raw, dtype=np.uint16).reshape(-1, slot_registers(regs, k, "out"))
    n = len(raw)
    tag = mr.decode(raw[:, 0], "uint16", regs.word_order).astype(np.uint16)
    status = mr.decode(raw[:, 1], "uint16", regs.word_order).astype(np.uint16)
    world = mr.decode(raw[:, OUT_HEADER:].reshape(-1), regs.dtype, regs.word_order,
                      regs.scale, regs.offset)
    return tag, status, world.reshape(n, k, 3)


def map_size(regs: RegisterMap, k: int, direction: str) -> int:
    """Registers from address 0 to the end of the map."""
    per = slot_registers(regs, k, direction)
    n = per * (regs.slots if regs.layout == "ring" else 1)
    return max(regs.counter_address + 2, regs.data_address + n)


# --- register access -------------------------------------------------------------------


class ClientIO:
    """pymodbus client with reconnect / backoff, counting every failure.

    One per controller connection: a source and a sink that talk to the same controller
    share it (``shared_client``), which an RTU line requires (one master per serial port).
    Failures are counted in the ``counters`` of whoever uses it at the time.
    """

    def __init__(self, cfg: ModbusConfig, counters: dict[str, int], name: str) -> None:
        self.cfg = cfg
        self.counters = counters
        self.name = name
        self.client: Any = None
        self.delay = cfg.reconnect_min_s
        self.next_try = 0.0
        self.connected = False
        self.ever_connected = False

    def _make(self) -> Any:
        from pymodbus import FramerType
        from pymodbus.client import ModbusSerialClient, ModbusTcpClient

        c = self.cfg
        if c.transport == "tcp":
            return ModbusTcpClient(c.host, port=c.port, timeout=c.timeout_s, retries=0,
                                   reconnect_delay=0)
        return ModbusSerialClient(c.serial_port, framer=FramerType.RTU, baudrate=c.baudrate,
                                  parity=c.parity, stopbits=c.stopbits, timeout=c.timeout_s,
                                  retries=0, reconnect_delay=0)

    def _count(self, key: str) -> int:
        self.counters[key] = self.counters.get(key, 0) + 1
        return self.counters[key]

    def ensure(self) -> bool:
        if self.connected:
            return True
        if time.monotonic() < self.next_try:
            return False
        if self.client is None:
            self.client = self._make()
        if self.client.connect():
            self.connected = True
            if self.ever_connected:
                self._count("reconnects")
                log.info("%s: reconnected", self.name)
            self.ever_connected = True
            self.delay = self.cfg.reconnect_min_s
            return True
        self._lost("connect failed")
        return False

    def _lost(self, why: str) -> None:
        n = self._count("disconnects") if self.connected else self._count("connect_failures")
        if n & (n - 1) == 0:
            log.warning("%s: %s; retrying in %.1f s (%d so far)", self.name, why, self.delay, n)
        self.connected = False
        if self.client is not None:
            self.client.close()
        self.next_try = time.monotonic() + self.delay
        self.delay = min(self.delay * 2, self.cfg.reconnect_max_s)

    def wait_s(self) -> float:
        return max(0.0, self.next_try - time.monotonic())

    def read(self, table: str, address: int, count: int) -> np.ndarray | None:
        if not self.ensure():
            return None
        from pymodbus.exceptions import ModbusException

        out = np.empty(count, dtype=np.uint16)
        done = 0
        fn = (self.client.read_holding_registers if table == "holding"
              else self.client.read_input_registers)
        while done < count:
            n = min(MAX_READ, count - done)
            try:
                rr = fn(address + done, count=n, device_id=self.cfg.device_id)
            except (ModbusException, OSError) as exc:
                self._count("timeouts")
                self._lost(f"read of {n} registers at {address + done} failed: {exc}")
                return None
            if rr.isError():
                k = self._count("exceptions")
                if k & (k - 1) == 0:
                    log.warning("%s: exception response %s reading %d registers at %d "
                                "(%d so far)", self.name, getattr(rr, "exception_code", rr),
                                n, address + done, k)
                return None
            regs = getattr(rr, "registers", None)
            if regs is None or len(regs) != n:
                self._count("short_responses")
                log.warning("%s: %s registers at %d, asked for %d", self.name,
                            "no" if regs is None else len(regs), address + done, n)
                return None
            out[done:done + n] = regs
            done += n
        return out

    def write(self, address: int, regs: np.ndarray) -> bool:
        if not self.ensure():
            return False
        from pymodbus.exceptions import ModbusException

        done = 0
        while done < len(regs):
            n = min(MAX_WRITE, len(regs) - done)
            try:
                rr = self.client.write_registers(address + done,
                                                 [int(x) for x in regs[done:done + n]],
                                                 device_id=self.cfg.device_id)
            except (ModbusException, OSError) as exc:
                self._count("timeouts")
                self._lost(f"write of {n} registers at {address + done} failed: {exc}")
                return False
            if rr.isError():
                k = self._count("exceptions")
                if k & (k - 1) == 0:
                    log.warning("%s: exception response %s writing %d registers at %d",
                                self.name, getattr(rr, "exception_code", rr), n,
                                address + done)
                return False
            done += n
        return True

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        self.connected = False


class ServerIO:
    """quatd's own register map, served by a pymodbus server in a background thread.

    One block of registers answers both holding (FC 3/6/16) and input (FC 4) requests.  The
    service thread reads and writes it through the server's own datastore calls, run on the
    server's event loop (``run_coroutine_threadsafe``): no shared state is touched from two
    threads.
    """

    def __init__(self, cfg: ModbusConfig, size: int, counters: dict[str, int],
                 name: str) -> None:
        from pymodbus.simulator import DataType, SimData, SimDevice

        self.cfg = cfg
        self.counters = counters
        self.name = name
        self.device = SimDevice(id=cfg.device_id, simdata=[
            SimData(0, count=size, values=0, datatype=DataType.REGISTERS)])
        self.loop = asyncio.new_event_loop()
        self.server: Any = None
        self.thread = threading.Thread(target=self._serve, name="modbus-server", daemon=True)
        self.ready = threading.Event()
        self.error: BaseException | None = None

    def _serve(self) -> None:
        asyncio.set_event_loop(self.loop)
        try:
            self.loop.run_until_complete(self._main())
        except BaseException as exc:  # reported to open()
            self.error = exc
            self.ready.set()

    async def _main(self) -> None:
        from pymodbus import FramerType
        from pymodbus.server import ModbusSerialServer, ModbusTcpServer

        c = self.cfg
        if c.transport == "tcp":
            self.server = ModbusTcpServer(self.device, address=(c.host, c.port))
        else:
            self.server = ModbusSerialServer(self.device, framer=FramerType.RTU,
                                             port=c.serial_port, baudrate=c.baudrate,
                                             parity=c.parity, stopbits=c.stopbits)
        await self.server.serve_forever(background=True)  # listening when this returns
        self.ready.set()
        await self.server.serving

    def open(self) -> None:
        self.thread.start()
        if not self.ready.wait(10) or self.error is not None:
            raise OSError(f"{self.name}: server did not start: {self.error}")

    @property
    def port(self) -> int:
        t = self.server.transport if self.server is not None else None
        socks = getattr(t, "sockets", None)  # an asyncio Server for TCP
        return socks[0].getsockname()[1] if socks else self.cfg.port

    def ensure(self) -> bool:
        return True

    def wait_s(self) -> float:
        return 0.0

    def _call(self, coro: Any) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(5)

    def read(self, table: str, address: int, count: int) -> np.ndarray | None:
        fc = 3 if table == "holding" else 4
        vals = self._call(self.server.async_getValues(self.cfg.device_id, fc, address, count))
        return np.asarray(vals, dtype=np.uint16)

    def write(self, address: int, regs: np.ndarray) -> bool:
        self._call(self.server.async_setValues(self.cfg.device_id, 16, address,
                                               [int(x) for x in regs]))
        return True

    def close(self) -> None:
        if self.server is not None and self.loop.is_running():
            fut = asyncio.run_coroutine_threadsafe(self.server.shutdown(), self.loop)
            try:
                fut.result(5)
            except Exception as exc:
                log.debug("%s: shutdown: %s", self.name, exc)
        self.thread.join(5)


_CLIENTS: dict[tuple, list] = {}  # connection key → [ClientIO, users]


def _connection(cfg: ModbusConfig) -> tuple:
    if cfg.transport == "tcp":
        return ("tcp", cfg.host, cfg.port)
    return ("rtu", cfg.serial_port)


class ClientUse:
    """One user's handle on a shared ``ClientIO``: failures go to this user's counters."""

    def __init__(self, cfg: ModbusConfig, counters: dict[str, int], name: str) -> None:
        key = _connection(cfg)
        entry = _CLIENTS.get(key)
        if entry is None:
            entry = _CLIENTS[key] = [ClientIO(cfg, counters, name), 0]
        elif entry[0].cfg.device_id != cfg.device_id or entry[0].cfg.timeout_s != cfg.timeout_s:
            log.info("%s: sharing the connection to %s", name, key)
        entry[1] += 1
        self.key = key
        self.io: ClientIO = entry[0]
        self.counters = counters

    def ensure(self) -> bool:
        self.io.counters = self.counters
        return self.io.ensure()

    def wait_s(self) -> float:
        return self.io.wait_s()

    def read(self, table: str, address: int, count: int) -> np.ndarray | None:
        self.io.counters = self.counters
        return self.io.read(table, address, count)

    def write(self, address: int, regs: np.ndarray) -> bool:
        self.io.counters = self.counters
        return self.io.write(address, regs)

    def close(self) -> None:
        entry = _CLIENTS.get(self.key)
        if entry is None:
            return
        entry[1] -= 1
        if entry[1] <= 0:
            entry[0].close()
            del _CLIENTS[self.key]


def make_io(cfg: ModbusConfig, k: int, direction: str, counters: dict[str, int],
            name: str) -> ClientUse | ServerIO:
    if cfg.mode == "client":
        return ClientUse(cfg, counters, name)
    return ServerIO(cfg, map_size(cfg.registers, k, direction), counters, name)


# --- ring / latest ---------------------------------------------------------------------


class Counter:
    """The uint32 sample counter of a map, read and written in its word order."""

    def __init__(self, regs: RegisterMap) -> None:
        self.regs = regs

    def decode(self, raw: np.ndarray) -> int:
        return int(mr.decode(raw, "uint32", self.regs.word_order)[0])

    def encode(self, value: int) -> np.ndarray:
        return mr.encode(np.array([value % (1 << 32)], dtype=np.float64), "uint32",
                         self.regs.word_order)[0]


class ModbusSource(Source):
    """Poll accelerometer and attitude values from a register map (see module doc)."""

    class Config(ModbusConfig):
        pass

    @classmethod
    def check(cls, options: ModbusConfig, table: TableConfig) -> list[str]:
        regs = options.registers
        if regs.layout == "ring" and regs.write_ahead >= regs.slots:
            return [f"registers.write_ahead: must be below slots ({regs.slots}) so some "
                    f"slot is always safe to read, got {regs.write_ahead}"]
        return []

    def __init__(self, options: ModbusConfig, table: TableConfig) -> None:
        super().__init__(options, table)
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


class ModbusSink(Sink):
    """Write corrected samples into a register map: the controller's (client mode) or the
    one quatd serves (server mode).  A failed write drops the block and counts it."""

    class Config(ModbusConfig):
        pass

    @classmethod
    def check(cls, options: ModbusConfig, table: TableConfig) -> list[str]:
        problems = []
        if options.registers.table == "input" and options.mode == "client":
            problems.append("registers.table: a client cannot write input registers: use "
                            "'holding'")
        # a reader never trusts the oldest slot (the writer may be rewriting it), so a ring
        # of exactly one block would lose one sample of every block
        if options.registers.layout == "ring" and options.registers.slots <= table.block_size:
            problems.append(f"registers.slots: the ring must hold a whole block and more "
                            f"(> {table.block_size} slots; 4 blocks leave the reader time)")
        return problems

    def __init__(self, options: ModbusConfig, table: TableConfig) -> None:
        super().__init__(options, table)
        self.k = table.sensors
        self.regs = options.registers
        self.per = slot_registers(self.regs, self.k, "out")
        self.io = make_io(options, self.k, "out", self.counters, "modbus sink")
        self.counter = Counter(self.regs)
        self.status = np.zeros(self.regs.slots, dtype=np.uint16)
        self.world = np.zeros((self.regs.slots, 3 * self.k))
        self.written = 0

    def open(self) -> None:
        if isinstance(self.io, ServerIO):
            self.io.open()
        else:
            self.io.ensure()

    def send(self, block: Block) -> None:
        n = block.n
        r = self.regs
        per = self.per
        last = int(block.seq[n - 1])
        if r.layout == "latest":
            regs, bad = encode_out(r, block.seq[n - 1:n], block.status[n - 1:n],
                                   block.world[n - 1:n].reshape(1, -1))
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
            world[idx[keep]] = block.world[:n][keep].reshape(-1, 3 * self.k)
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
