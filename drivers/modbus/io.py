"""Register access: a client link (shared per connection, reconnecting with backoff) or
quatd's own register map served by a pymodbus server."""

from __future__ import annotations

import asyncio
import logging
import threading
from typing import Any

import numpy as np
from quatd.drivers.modbus.config import ModbusConfig
from quatd.drivers.modbus.link import (
    Batch,
    Fault,
    PymodbusLink,
    TcpLink,
    batch_of,
    describe,
)

from quatd.stream.support import Backoff, throttled

log = logging.getLogger("quatd.modbus")


class ClientIO:
    """A client link (``link.py``) with reconnect / backoff, counting every failure.

    One per controller connection: a source and a sink that talk to the same controller
    share it (``shared_client``), which an RTU line requires (one master per serial port).
    Failures are counted in the ``counters`` of whoever uses it at the time.
    """

    def __init__(self, cfg: ModbusConfig, counters: dict[str, int], name: str) -> None:
        self.cfg = cfg
        self.counters = counters
        self.name = name
        self.link: Any = None
        self.backoff = Backoff(cfg.reconnect_min_s, cfg.reconnect_max_s)
        self.connected = False
        self.ever_connected = False

    def _make(self) -> Any:
        c = self.cfg
        if c.transport == "tcp":
            return TcpLink(c.host, c.port, c.timeout_s, c.pipeline, c.device_id)
        from pymodbus import FramerType
        from pymodbus.client import ModbusSerialClient

        return PymodbusLink(ModbusSerialClient(
            c.serial_port, framer=FramerType.RTU, baudrate=c.baudrate, parity=c.parity,
            stopbits=c.stopbits, timeout=c.timeout_s, retries=0, reconnect_delay=0),
            c.device_id)

    def _count(self, key: str) -> int:
        self.counters[key] = self.counters.get(key, 0) + 1
        return self.counters[key]

    def ensure(self) -> bool:
        if self.connected:
            return True
        if not self.backoff.ready():
            return False
        if self.link is None:
            self.link = self._make()
        if self.link.connect():
            self.connected = True
            if self.ever_connected:
                self._count("reconnects")
                log.info("%s: reconnected", self.name)
            self.ever_connected = True
            self.backoff.succeeded()
            return True
        self._lost("connect failed")
        return False

    def _lost(self, why: str) -> None:
        key = "disconnects" if self.connected else "connect_failures"
        self.connected = False
        if self.link is not None:
            self.link.close()
        delay = self.backoff.failed()
        throttled(log, self.counters, key, "%s: %s; retrying in %.1f s", self.name, why, delay)

    def wait_s(self) -> float:
        return self.backoff.wait_s()

    def _failed(self, exc: Exception, what: str) -> bool:
        """Count and log a failed request, named (``what``: its table, addresses, place in
        the batch); a transport failure or a reply out of step drops the connection.
        Returns False."""
        if isinstance(exc, Fault):
            throttled(log, self.counters, exc.kind, "%s: %s to %s", self.name, exc, what)
            if exc.drop:
                self._lost("the replies are out of step")
            return False
        if isinstance(exc, TimeoutError):
            self._count("timeouts")
        self._lost(f"{what} failed: {exc}")
        return False

    def run(self, ops: list[tuple] | Batch) -> bool:
        """Reads and writes in order (``TcpLink.run``; pipelined up to ``pipeline``)."""
        if not len(ops):
            return True
        if not self.ensure():
            return False
        try:
            self.link.run(ops)
        except (Fault, OSError) as exc:  # the request that failed, named only now
            i = exc.op if isinstance(exc, Fault) else getattr(self.link, "failed_op", 0)
            return self._failed(exc, describe(batch_of(ops), i))
        return True

    def close(self) -> None:
        if self.link is not None:
            self.link.close()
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

    def run(self, ops: list[tuple] | Batch) -> bool:
        """``ClientIO.run``'s operations on the served map (every unit id is this one;
        coils are refused by check-config in server mode)."""
        for o in batch_of(ops).ops:
            if o[0] == "read":
                _, table, _, address, count, out = o
                out[:count] = self.read(table, address, count)
            else:
                self.write(o[2], o[3])
        return True

    def close(self) -> None:
        if self.server is not None and self.loop.is_running():
            fut = asyncio.run_coroutine_threadsafe(self.server.shutdown(), self.loop)
            try:
                fut.result(5)
            except Exception as exc:
                log.debug("%s: shutdown: %s", self.name, exc)
        if self.thread.is_alive():
            self.thread.join(5)


_CLIENTS: dict[tuple, list] = {}  # connection key → [ClientIO, users]


def _connection(cfg: ModbusConfig) -> tuple:
    if cfg.transport == "tcp":
        return ("tcp", cfg.host, cfg.port)
    return ("rtu", cfg.serial_port)


class ClientUse:
    """One user's handle on a shared ``ClientIO``: failures go to this user's counters and
    log lines."""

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
        self.name = name

    def _mine(self) -> None:
        """The shared client counts and logs as this user from now on."""
        self.io.counters = self.counters
        self.io.name = self.name

    def ensure(self) -> bool:
        self._mine()
        return self.io.ensure()

    def wait_s(self) -> float:
        return self.io.wait_s()

    def run(self, ops: list[tuple] | Batch) -> bool:
        self._mine()
        return self.io.run(ops)

    def close(self) -> None:
        entry = _CLIENTS.get(self.key)
        if entry is None:
            return
        entry[1] -= 1
        if entry[1] <= 0:
            entry[0].close()
            del _CLIENTS[self.key]


def make_io(cfg: ModbusConfig, size: int, counters: dict[str, int],
            name: str) -> ClientUse | ServerIO:
    """The register access of a section whose map ends before register ``size`` (what a
    server serves)."""
    if cfg.mode == "client":
        return ClientUse(cfg, counters, name)
    return ServerIO(cfg, size, counters, name)
