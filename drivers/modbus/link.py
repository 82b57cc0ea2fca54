"""The two ways quatd talks Modbus as a client, behind one small interface.

``TcpLink`` frames Modbus TCP itself on a plain socket (TCP_NODELAY): a ``Batch`` of
requests, made once, is framed by compiled code into one ``send``, and its replies are
parsed straight into the batch's register image (``kernel.frame`` / ``kernel.parse``).
pymodbus' client spends 50–90 µs of CPU a request (its framer, transaction manager and
per-register lists) against ~31 µs here, system calls included
(``benchmarks/modbus_framing.py`` measures both in one run; BENCHMARKS.md); the tests
check this framing against pymodbus' and pyModbusTCP's servers.

``PymodbusLink`` is pymodbus for RTU (serial framing, CRC, inter-frame silences are
pymodbus' business, well off the hot path at serial speeds).

Both raise ``Fault`` for a reply that is not the answer (an exception response, a short or
malformed reply, a transaction id that is not the request's) and ``OSError`` (including
``TimeoutError``) when the transport fails; ``Fault.drop`` says whether the connection's
framing can still be trusted.
"""

from __future__ import annotations

import socket
from typing import Any

import numpy as np
from quatd.drivers.modbus import kernel
from quatd.drivers.modbus.fields import BIT_TABLES

FC_READ = {"holding": 3, "input": 4, "discrete": 2, "coil": 1}
FC_WRITE, FC_COILS, FC_READ_WRITE = kernel.FC_WRITE, kernel.FC_COILS, kernel.FC_READ_WRITE
EXCEPTIONS = {1: "illegal function", 2: "illegal data address", 3: "illegal data value",
              4: "server device failure", 5: "acknowledge", 6: "server device busy",
              10: "gateway path unavailable", 11: "gateway target failed to respond"}
#: the largest request and reply of one operation (function 23: 11 + 2·121; a read reply
#: 9 + 2·125)
MAX_REQUEST, MAX_REPLY = 6 + 11 + 2 * 121, 9 + 2 * 125


class Fault(Exception):
    """A reply that is not the answer; ``kind`` names the counter it goes to."""

    def __init__(self, kind: str, message: str, drop: bool = False, op: int = 0) -> None:
        super().__init__(message)
        self.kind = kind
        #: the stream may be out of step (a reply may still come): reconnect
        self.drop = drop
        #: the operation of the batch the reply answered (its index)
        self.op = op


def _flat_of(arrays: list[np.ndarray]) -> np.ndarray | None:
    """The one uint16 array every one of ``arrays`` is a contiguous view of, if any."""
    base = None
    for a in arrays:
        b = a.base if a.base is not None else a
        if (not isinstance(b, np.ndarray) or a.dtype != np.uint16
                or not a.flags.c_contiguous or a.ndim != 1 or b.dtype != np.uint16
                or b.ndim != 1 or not b.flags.c_contiguous
                or (base is not None and b is not base)):
            return None
        base = b
    return base


#: the most one request may carry (application protocol V1.1b3, §6): registers read,
#: bits read, registers written, coils written, function 23's read and write
LIMITS = {"read": 125, "bits": 2000, "write": 123, "coils": 1968, "read_write": (125, 121)}


def _check_op(op: tuple) -> None:
    """Refuse what the compiled framing must not be given (it does not check bounds)."""
    kind = op[0]
    if kind not in LIMITS or kind == "bits":
        raise ValueError(f"unknown Modbus operation {kind!r}")
    if kind == "read":
        count, out = op[4], op[5]
        most = LIMITS["bits" if op[1] in BIT_TABLES else "read"]
        arrays = [(count, out)]
    elif kind == "read_write":
        count, out, regs = op[3], op[4], op[6]
        most = LIMITS["read_write"][0]
        if not 1 <= len(regs) <= LIMITS["read_write"][1]:
            raise ValueError(f"function 23 writes 1..121 registers, not {len(regs)}")
        arrays = [(count, out)]
    else:
        count, most, arrays = len(op[3]), LIMITS[kind], []
    if not 1 <= count <= most:
        raise ValueError(f"a {kind} of {count}: 1..{most} a request")
    for n, a in arrays:
        if len(a) < n:
            raise ValueError(f"a {kind} of {n} into an array of {len(a)}")


def _offset(a: np.ndarray, flat: np.ndarray) -> int:
    return (a.__array_interface__["data"][0] - flat.__array_interface__["data"][0]) // 2


class Batch:
    """Operations made once into the compiled framing's descriptors (``kernel.OP_DTYPE``).

    ``ops``: ``("read", table, unit, address, count, out)`` (table ``holding``, ``input``,
    ``discrete`` or ``coil``: a bit a register), ``("write", unit, address, regs)``,
    ``("coils", unit, address, bits)`` and ``("read_write", unit, address, count, out,
    write_address, regs)`` (function 23: the write done first, then the read of holding
    registers).  When every array is a view of one register array (a ``RegisterImage``'s),
    requests and replies go straight from and into it; otherwise through a private copy.
    """

    def __init__(self, ops: list[tuple]) -> None:
        self.ops = list(ops)
        for op in self.ops:
            _check_op(op)
        arrays = [a for op in self.ops for a in _arrays(op)]
        flat = _flat_of(arrays)
        self.copy = flat is None
        if self.copy:  # separate arrays: a private register array, copied in and out
            flat = np.zeros(max(1, sum(len(a) for a in arrays)), dtype=np.uint16)
        self.flat = flat
        self.desc = np.zeros(len(self.ops), dtype=kernel.OP_DTYPE)
        self.parts: list[tuple[np.ndarray, int, bool]] = []  # (array, at, is a read)
        at = 0

        def place(a: np.ndarray, read: bool) -> int:
            nonlocal at
            if not self.copy:
                return _offset(a, flat)
            self.parts.append((a, at, read))
            at += len(a)
            return at - len(a)

        for d, op in zip(self.desc, self.ops, strict=True):
            kind = op[0]
            d["unit"] = op[2] if kind == "read" else op[1]  # -1: the link's
            if kind == "read":
                _, table, _, address, count, out = op
                d["kind"] = kernel.READ_BITS if table in BIT_TABLES else kernel.READ
                d["fc"], d["address"], d["count"] = FC_READ[table], address, count
                d["at"] = place(out[:count], True)
            elif kind in ("write", "coils"):
                _, _, address, regs = op
                d["kind"] = kernel.WRITE if kind == "write" else kernel.COILS
                d["fc"] = FC_WRITE if kind == "write" else FC_COILS
                d["address"], d["count"] = address, len(regs)
                d["at"] = place(regs, False)
            else:  # read_write
                _, _, address, count, out, waddress, regs = op
                d["kind"], d["fc"], d["address"], d["count"] = (kernel.READ_WRITE,
                                                                FC_READ_WRITE, address, count)
                d["waddress"], d["wcount"] = waddress, len(regs)
                d["wat"] = place(regs, False)
                d["at"] = place(out[:count], True)

    def __len__(self) -> int:
        return len(self.ops)

    def put(self) -> None:
        """A private copy: the writes' registers in."""
        for a, at, read in self.parts:
            if not read:
                self.flat[at:at + len(a)] = a

    def get(self) -> None:
        """A private copy: the reads' registers out."""
        for a, at, read in self.parts:
            if read:
                a[:] = self.flat[at:at + len(a)]


def _arrays(op: tuple) -> list[np.ndarray]:
    if op[0] == "read":
        return [op[5][:op[4]]]
    if op[0] == "read_write":
        return [op[6], op[4][:op[3]]]
    return [op[3]]


def batch_of(ops: list[tuple] | Batch) -> Batch:
    return ops if isinstance(ops, Batch) else Batch(ops)


def _state_fault(st: np.ndarray, at: int, batch: Batch) -> Fault:
    """The fault ``kernel.parse`` left in ``st[at:at + 4]``, as the counter and message."""
    kind, i, a, b = (int(x) for x in st[at:at + 4])
    op = batch.desc[i]
    if kind == kernel.F_MBAP:
        return Fault("short_responses", f"malformed MBAP header (protocol {a}, length {b})",
                     drop=True, op=i)
    if kind == kernel.F_TID:
        return Fault("tid_mismatches", f"reply to transaction {a}, expected {b}", drop=True,
                     op=i)
    if kind == kernel.F_FC:
        return Fault("short_responses", f"reply of function {a} to function {b}", drop=True,
                     op=i)
    if kind == kernel.F_TRAILING:
        return Fault("short_responses", f"{a} bytes after the last reply", drop=True, op=i)
    if kind == kernel.F_EXCEPTION:
        return Fault("exceptions", f"exception response {a} "
                     f"({EXCEPTIONS.get(a, 'unknown')})", op=i)
    if kind == kernel.F_SHORT:
        return Fault("short_responses", f"{a} registers, asked for {b}", op=i)
    return Fault("short_responses", f"write acknowledged {b} registers at {a}, sent "
                 f"{op['count']} at {op['address']}", op=i)


#: what a read of each function code reads
READS = {3: "holding registers", 4: "input registers", 2: "discrete inputs", 1: "coils"}


def describe(batch: Batch, i: int) -> str:
    """Operation ``i`` of ``batch`` in words: ``a read of input registers 200..211``, with
    its place in the batch when there are several (``request 4 of 5``) and its unit id when
    it is not the section's."""
    d = batch.desc[min(max(i, 0), len(batch) - 1)]
    a, n = int(d["address"]), int(d["count"])
    kind = int(d["kind"])
    if kind in (kernel.READ, kernel.READ_BITS):
        what = f"a read of {READS.get(int(d['fc']), 'registers')} {a}..{a + n - 1}"
    elif kind == kernel.WRITE:
        what = f"a write of holding registers {a}..{a + n - 1}"
    elif kind == kernel.COILS:
        what = f"a write of coils {a}..{a + n - 1}"
    else:
        w, m = int(d["waddress"]), int(d["wcount"])
        what = (f"a read of holding registers {a}..{a + n - 1} writing {w}..{w + m - 1} "
                "(function 23)")
    extra = [f"unit {int(d['unit'])}"] if int(d["unit"]) >= 0 else []
    if len(batch) > 1:
        extra.append(f"request {i + 1} of {len(batch)}")
    return what + (f" ({', '.join(extra)})" if extra else "")


class TcpLink:
    """Modbus TCP (MBAP + functions 1–4, 15, 16, 23) on a plain blocking socket.

    ``run(ops)`` performs a ``Batch`` (or a list of operations, made into one) in order with
    up to ``depth`` in flight (sent together, the replies matched by transaction id in
    order): a Modbus TCP server answers a connection's requests one after the other, so
    reads pipelined after each other see the registers as they were served in that order.
    Depth 1 (the default) is one request at a time: many devices mishandle more.  Requests
    are framed and replies parsed by compiled code (``kernel.frame`` / ``kernel.parse``)
    straight from and into the batch's register array.
    """

    def __init__(self, host: str, port: int, timeout: float, depth: int = 1,
                 unit: int = 1) -> None:
        self.host, self.port, self.timeout = host, port, timeout
        self.depth = depth
        #: the unit id of requests that give -1
        self.unit = unit
        self.sock: socket.socket | None = None
        self.tid = 0
        self.req = np.zeros(depth * MAX_REQUEST, dtype=np.uint8)
        #: replies as received: a ``recv`` may bring several, or part of one
        self.rsp = np.zeros(depth * MAX_REPLY + 512, dtype=np.uint8)
        self.req_view, self.view = memoryview(self.req), memoryview(self.rsp)
        self.state = np.zeros(kernel.STATE, dtype=np.int64)
        #: the operation a transport failure (``OSError``) of ``run`` came in (its index)
        self.failed_op = 0
        kernel.warm()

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

    def run(self, ops: list[tuple] | Batch) -> None:
        """Perform the operations (see ``Batch``) in order, ``depth`` at a time.  The first
        failure is raised once every reply in flight is in (a connection whose replies are
        out of step is left to be dropped)."""
        if self.sock is None:
            raise ConnectionError("not connected")
        b = batch_of(ops)
        if b.copy:
            b.put()
        st = self.state
        for g0 in range(0, len(b), self.depth):
            g1 = min(len(b), g0 + self.depth)
            tid = self.tid
            n = kernel.frame(self.req, b.desc, g0, g1, b.flat, tid, self.unit)
            st[:] = 0
            try:
                self.sock.sendall(self.req_view[:n])
                self.tid = (tid + g1 - g0) & 0xFFFF
                end, code = 0, kernel.NEED
                while code == kernel.NEED:  # receive, then parse what is in (resuming)
                    if end == len(self.rsp):
                        raise Fault("short_responses", "more reply bytes than the batch "
                                    "asked for", drop=True, op=max(int(st[1]), g0))
                    k = self.sock.recv_into(self.view[end:])
                    if k == 0:
                        raise ConnectionResetError("the server closed the connection")
                    end += k
                    code = kernel.parse(self.rsp, end, b.desc, g0, g1, b.flat, tid, st)
            except OSError:
                self.failed_op = max(int(st[1]), g0)  # the first reply not yet in
                raise
            if code == kernel.DROP:
                raise _state_fault(st, 2, b)
            if st[6]:
                raise _state_fault(st, 6, b)
        if b.copy:
            b.get()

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
        #: the operation a transport failure (``OSError``) of ``run`` came in (its index)
        self.failed_op = 0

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
        fn = {"holding": self.client.read_holding_registers,
              "input": self.client.read_input_registers,
              "discrete": self.client.read_discrete_inputs,
              "coil": self.client.read_coils}[table]
        u = self.unit if unit < 0 else unit
        rr = self._call(lambda: fn(address, count=count, device_id=u))
        regs = getattr(rr, "bits" if table in ("discrete", "coil") else "registers", None)
        if regs is None or len(regs) < count or (len(regs) != count and table in (
                "holding", "input")):  # bits come in whole bytes
            raise Fault("short_responses", f"{'no' if regs is None else len(regs)} "
                        f"registers, asked for {count}")
        out[:count] = regs[:count]

    def write(self, unit: int, address: int, regs: np.ndarray) -> None:
        values = [int(x) for x in regs]
        u = self.unit if unit < 0 else unit
        self._call(lambda: self.client.write_registers(address, values, device_id=u))

    def write_coils(self, unit: int, address: int, bits: np.ndarray) -> None:
        values = [bool(b) for b in bits]
        u = self.unit if unit < 0 else unit
        self._call(lambda: self.client.write_coils(address, values, device_id=u))

    def read_write(self, unit: int, address: int, count: int, out: np.ndarray,
                   write_address: int, regs: np.ndarray) -> None:
        values = [int(x) for x in regs]
        u = self.unit if unit < 0 else unit
        rr = self._call(lambda: self.client.readwrite_registers(
            read_address=address, read_count=count, write_address=write_address,
            values=values, device_id=u))
        got = getattr(rr, "registers", None)
        if got is None or len(got) != count:
            raise Fault("short_responses", f"{'no' if got is None else len(got)} "
                        f"registers, asked for {count}")
        out[:count] = got

    def run(self, ops: list[tuple] | Batch) -> None:
        """One request at a time (a serial line has one in flight by nature)."""
        calls = {"read": self.read, "coils": self.write_coils, "write": self.write,
                 "read_write": self.read_write}
        for i, op in enumerate(batch_of(ops).ops):
            self.failed_op = i
            try:
                calls[op[0]](*op[1:])
            except Fault as exc:
                exc.op = i
                raise
