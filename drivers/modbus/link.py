"""The two ways quatd talks Modbus as a client, behind one small interface.

``TcpLink`` frames Modbus TCP itself on a plain socket (TCP_NODELAY): a request is one
``send`` of a buffer made once, a reply is parsed straight into the caller's register
array.  pymodbus' client costs ~100–200 µs of Python per request (its framer, transaction
manager and per-register lists), more than the loopback round trip, which is what limits
a continuously polled map; ``benchmarks/modbus_framing.py`` measures both in one run, and
the tests check this framing against pymodbus' and pyModbusTCP's servers.

``PymodbusLink`` is pymodbus for RTU (serial framing, CRC, inter-frame silences are
pymodbus' business, well off the hot path at serial speeds).

Both raise ``Fault`` for a reply that is not the answer (an exception response, a short or
malformed reply, a transaction id that is not the request's) and ``OSError`` (including
``TimeoutError``) when the transport fails; ``Fault.drop`` says whether the connection's
framing can still be trusted.
"""

from __future__ import annotations

import socket
import struct
from typing import Any

import numpy as np

FC_READ = {"holding": 3, "input": 4}
FC_WRITE, FC_COILS = 16, 15
EXCEPTIONS = {1: "illegal function", 2: "illegal data address", 3: "illegal data value",
              4: "server device failure", 5: "acknowledge", 6: "server device busy",
              10: "gateway path unavailable", 11: "gateway target failed to respond"}


class Fault(Exception):
    """A reply that is not the answer; ``kind`` names the counter it goes to."""

    def __init__(self, kind: str, message: str, drop: bool = False) -> None:
        super().__init__(message)
        self.kind = kind
        #: the stream may be out of step (a reply may still come): reconnect
        self.drop = drop


class TcpLink:
    """Modbus TCP (MBAP + function 3, 4, 16, 15) on a plain blocking socket with a timeout.

    ``run(ops)`` performs several requests in order with up to ``depth`` in flight (sent
    together, the replies matched by transaction id in order): a Modbus TCP server answers
    a connection's requests one after the other, so reads pipelined after each other see
    the registers as they were served in that order.  Depth 1 (the default) is one request
    at a time: many devices mishandle more.
    """

    def __init__(self, host: str, port: int, timeout: float, depth: int = 1,
                 unit: int = 1) -> None:
        self.host, self.port, self.timeout = host, port, timeout
        self.depth = depth
        #: the unit id of requests that give -1
        self.unit = unit
        self.sock: socket.socket | None = None
        self.tid = 0
        self.req = bytearray(depth * (7 + 6 + 2 * 123))
        #: replies as received: a ``recv`` may bring several, or part of one
        self.rsp = bytearray(depth * (7 + 2 + 2 * 125) + 512)
        self.view = memoryview(self.rsp)
        self.pos = self.end = 0
        self.sent: list[tuple[int, int, tuple]] = []

    def connect(self) -> bool:
        self.close()
        try:
            s = socket.create_connection((self.host, self.port), timeout=self.timeout)
        except OSError:
            return False
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock = s
        return True

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def _have(self, n: int) -> None:
        """Receive until ``rsp[pos:pos + n]`` is in (usually one ``recv``: a whole reply,
        or several replies of a batch)."""
        assert self.sock is not None
        while self.end - self.pos < n:
            if self.end == len(self.rsp):
                raise Fault("short_responses", "more reply bytes than the batch asked for",
                            drop=True)
            k = self.sock.recv_into(self.view[self.end:])
            if k == 0:
                raise ConnectionResetError("the server closed the connection")
            self.end += k

    def _frame(self, at: int, op: tuple) -> int:
        """Write ``op``'s request into ``req`` at ``at``; returns its length."""
        self.tid = (self.tid + 1) & 0xFFFF
        if op[0] == "read":
            _, table, unit, address, count, _ = op
            struct.pack_into(">HHHBBHH", self.req, at, self.tid, 0, 6,
                             self.unit if unit < 0 else unit, FC_READ[table], address, count)
            n = 12
        elif op[0] == "coils":  # function 15: the bits packed, the first in bit 0
            _, unit, address, bits = op
            k = len(bits)
            packed = np.packbits(bits != 0, bitorder="little").tobytes()
            struct.pack_into(">HHHBBHHB", self.req, at, self.tid, 0, 7 + len(packed),
                             self.unit if unit < 0 else unit, FC_COILS, address, k,
                             len(packed))
            self.req[at + 13:at + 13 + len(packed)] = packed
            n = 13 + len(packed)
        else:
            _, unit, address, regs = op
            k = len(regs)
            struct.pack_into(">HHHBBHHB", self.req, at, self.tid, 0, 7 + 2 * k,
                             self.unit if unit < 0 else unit, FC_WRITE, address, k, 2 * k)
            np.frombuffer(self.req, dtype=">u2", count=k, offset=at + 13)[:] = regs
            n = 13 + 2 * k
        fc = FC_READ[op[1]] if op[0] == "read" else FC_COILS if op[0] == "coils" else FC_WRITE
        self.sent.append((self.tid, fc, op))
        return n

    def _reply(self, tid: int, fc: int, op: tuple) -> None:
        """Take in the reply to ``op`` (transaction ``tid``), the next one in ``rsp``."""
        self._have(7)
        p = self.pos
        rtid, proto, length, _ = struct.unpack_from(">HHHB", self.rsp, p)
        if proto != 0 or not 2 < length <= 254:
            raise Fault("short_responses", f"malformed MBAP header (protocol {proto}, "
                        f"length {length})", drop=True)
        self._have(6 + length)
        self.pos = p + 6 + length
        if rtid != tid:
            raise Fault("tid_mismatches", f"reply to transaction {rtid}, expected {tid}",
                        drop=True)
        rfc, n = self.rsp[p + 7], length - 1
        if rfc == fc | 0x80:
            code = self.rsp[p + 8]
            raise Fault("exceptions", f"exception response {code} "
                        f"({EXCEPTIONS.get(code, 'unknown')})")
        if rfc != fc:
            raise Fault("short_responses", f"reply of function {rfc} to function {fc}",
                        drop=True)
        if op[0] == "read":
            count, out = op[4], op[5]
            if n < 2 or self.rsp[p + 8] != 2 * count or n != 2 + 2 * count:
                raise Fault("short_responses", f"{(n - 2) // 2 if n >= 2 else 0} "
                            f"registers, asked for {count}")
            out[:count] = np.frombuffer(self.rsp, dtype=">u2", count=count, offset=p + 9)
        else:
            a, q = struct.unpack_from(">HH", self.rsp, p + 8) if n >= 5 else (-1, -1)
            if (a, q) != (op[2], len(op[3])):
                raise Fault("short_responses", f"write acknowledged {q} registers at {a}, "
                            f"sent {len(op[3])} at {op[2]}")

    def run(self, ops: list[tuple]) -> None:
        """``("read", table, unit, address, count, out)``, ``("write", unit, address,
        regs)`` and ``("coils", unit, address, bits)`` in order, ``depth`` at a time.  The
        first failure is raised once every reply in flight is in (a connection whose
        replies are out of step is left to be dropped)."""
        if self.sock is None:
            raise ConnectionError("not connected")
        for g in range(0, len(ops), self.depth):
            at = 0
            self.sent.clear()
            for op in ops[g:g + self.depth]:
                at += self._frame(at, op)
            self.sock.sendall(memoryview(self.req)[:at])
            self.pos = self.end = 0
            first: Fault | None = None
            for tid, fc, op in self.sent:
                try:
                    self._reply(tid, fc, op)
                except Fault as exc:
                    if exc.drop:
                        raise
                    first = first or exc
            if self.end != self.pos:  # bytes no request asked for: the stream is out of step
                raise Fault("short_responses", f"{self.end - self.pos} bytes after the last "
                            "reply", drop=True)
            if first is not None:
                raise first

    def read(self, table: str, unit: int, address: int, count: int,
             out: np.ndarray) -> None:
        self.run([("read", table, unit, address, count, out)])

    def write(self, unit: int, address: int, regs: np.ndarray) -> None:
        self.run([("write", unit, address, regs)])


class PymodbusLink:
    """pymodbus' serial client (RTU), behind the same interface."""

    def __init__(self, client: Any, unit: int = 1) -> None:
        self.client = client
        #: the unit id of requests that give -1
        self.unit = unit

    def connect(self) -> bool:
        return bool(self.client.connect())

    def close(self) -> None:
        self.client.close()

    def _call(self, call: Any) -> Any:
        from pymodbus.exceptions import ModbusException

        try:
            rr = call()
        except ModbusException as exc:
            raise OSError(str(exc)) from exc
        if rr.isError():
            code = getattr(rr, "exception_code", None)
            raise Fault("exceptions", f"exception response {code} "
                        f"({EXCEPTIONS.get(code, 'unknown')})")
        return rr

    def read(self, table: str, unit: int, address: int, count: int,
             out: np.ndarray) -> None:
        fn = (self.client.read_holding_registers if table == "holding"
              else self.client.read_input_registers)
        u = self.unit if unit < 0 else unit
        rr = self._call(lambda: fn(address, count=count, device_id=u))
        regs = getattr(rr, "registers", None)
        if regs is None or len(regs) != count:
            raise Fault("short_responses", f"{'no' if regs is None else len(regs)} "
                        f"registers, asked for {count}")
        out[:count] = regs

    def write(self, unit: int, address: int, regs: np.ndarray) -> None:
        values = [int(x) for x in regs]
        u = self.unit if unit < 0 else unit
        self._call(lambda: self.client.write_registers(address, values, device_id=u))

    def write_coils(self, unit: int, address: int, bits: np.ndarray) -> None:
        values = [bool(b) for b in bits]
        u = self.unit if unit < 0 else unit
        self._call(lambda: self.client.write_coils(address, values, device_id=u))

    def run(self, ops: list[tuple]) -> None:
        """One request at a time (a serial line has one in flight by nature)."""
        for op in ops:
            if op[0] == "read":
                self.read(*op[1:])
            elif op[0] == "coils":
                self.write_coils(*op[1:])
            else:
                self.write(*op[1:])
