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
FC_WRITE = 16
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
    """Modbus TCP (MBAP + function 3, 4, 16) on a plain blocking socket with a timeout."""

    def __init__(self, host: str, port: int, timeout: float) -> None:
        self.host, self.port, self.timeout = host, port, timeout
        self.sock: socket.socket | None = None
        self.tid = 0
        self.req = bytearray(7 + 6 + 2 * 123)
        self.rsp = bytearray(7 + 2 + 2 * 125 + 8)
        self.view = memoryview(self.rsp)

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

    def _recv(self, got: int, n: int) -> None:
        """Receive into ``rsp[got:n]``."""
        assert self.sock is not None
        while got < n:
            k = self.sock.recv_into(self.view[got:n], n - got)
            if k == 0:
                raise ConnectionResetError("the server closed the connection")
            got += k

    def _exchange(self, unit: int, fc: int, pdu_len: int) -> int:
        """Send the request in ``req`` (its PDU ``pdu_len`` bytes from offset 7); receive
        the reply into ``rsp``; returns the reply's PDU length (from offset 7)."""
        if self.sock is None:
            raise ConnectionError("not connected")
        self.tid = (self.tid + 1) & 0xFFFF
        struct.pack_into(">HHHB", self.req, 0, self.tid, 0, pdu_len + 1, unit)
        self.sock.sendall(memoryview(self.req)[:7 + pdu_len])
        self._recv(0, 7)
        tid, proto, length, _ = struct.unpack_from(">HHHB", self.rsp, 0)
        if proto != 0 or not 2 < length <= len(self.rsp) - 6:
            raise Fault("short_responses", f"malformed MBAP header (protocol {proto}, "
                        f"length {length})", drop=True)
        self._recv(7, 7 + length - 1)  # the PDU after the unit id
        if tid != self.tid:
            raise Fault("tid_mismatches", f"reply to transaction {tid}, expected "
                        f"{self.tid}", drop=True)
        rfc = self.rsp[7]
        if rfc == fc | 0x80:
            code = self.rsp[8]
            raise Fault("exceptions", f"exception response {code} "
                        f"({EXCEPTIONS.get(code, 'unknown')})")
        if rfc != fc:
            raise Fault("short_responses", f"reply of function {rfc} to function {fc}",
                        drop=True)
        return length - 1

    def read(self, table: str, unit: int, address: int, count: int,
             out: np.ndarray) -> None:
        fc = FC_READ[table]
        struct.pack_into(">BHH", self.req, 7, fc, address, count)
        n = self._exchange(unit, fc, 5)
        if n < 2 or self.rsp[8] != 2 * count or n != 2 + 2 * count:
            raise Fault("short_responses", f"{(n - 2) // 2 if n >= 2 else 0} registers, "
                        f"asked for {count}")
        out[:count] = np.frombuffer(self.rsp, dtype=">u2", count=count, offset=9)

    def write(self, unit: int, address: int, regs: np.ndarray) -> None:
        n = len(regs)
        struct.pack_into(">BHHB", self.req, 7, FC_WRITE, address, n, 2 * n)
        np.frombuffer(self.req, dtype=">u2", count=n, offset=13)[:] = regs
        m = self._exchange(unit, FC_WRITE, 6 + 2 * n)
        a, q = struct.unpack_from(">HH", self.rsp, 8) if m >= 5 else (-1, -1)
        if (a, q) != (address, n):
            raise Fault("short_responses", f"write acknowledged {q} registers at {a}, sent "
                        f"{n} at {address}")


class PymodbusLink:
    """pymodbus' serial client (RTU), behind the same interface."""

    def __init__(self, client: Any) -> None:
        self.client = client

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
        rr = self._call(lambda: fn(address, count=count, device_id=unit))
        regs = getattr(rr, "registers", None)
        if regs is None or len(regs) != count:
            raise Fault("short_responses", f"{'no' if regs is None else len(regs)} "
                        f"registers, asked for {count}")
        out[:count] = regs

    def write(self, unit: int, address: int, regs: np.ndarray) -> None:
        values = [int(x) for x in regs]
        self._call(lambda: self.client.write_registers(address, values, device_id=unit))
