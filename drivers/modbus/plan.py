"""Request planning: a map's fields merged into the fewest reads or writes, and what those
requests cost on an RTU line.

Fields of one table and unit are merged into one request while the request stays within the
register limit (125 read, 123 write, or the device's ``max_registers``) and, for reads, the
unused registers between two fields are at most ``max_fill`` (read anyway: one request is
cheaper than two).  Writes never fill: they would overwrite registers the map does not own.
A field is never split between requests.

Bits (coils, discrete inputs) merge the same way within 2000 a read (FC 1/2) and 1968 a
write (FC 15), the limits of the application protocol (V1.1b3, §6.1, 6.2, 6.11).

RTU timing follows the Modbus serial line specification (V1.02, §2.5.1.1): a character is
1 start + 8 data + 1 parity (if any) + the stop bits; frames are separated by 3.5
character times, fixed at 1.75 ms above 19200 baud.  A read (FC 3/4) of n registers is an
8-byte request and a 5 + 2n-byte reply; a read of n bits (FC 1/2) an 8-byte request and
a 5 + ⌈n/8⌉-byte reply; a write (FC 16) a 9 + 2n-byte request and an 8-byte reply, of n
coils (FC 15) 9 + ⌈n/8⌉ and 8; each transaction adds two silences and the device's
turnaround.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

from quatd.drivers.modbus.fields import BIT_TABLES, FieldMap

MAX_READ, MAX_WRITE = 125, 123
MAX_READ_BITS, MAX_WRITE_BITS = 2000, 1968


class Request(NamedTuple):
    """One read or write: ``count`` registers (or bits) of ``table`` from ``address``
    (unit -1: the section's ``device_id``).  A tuple: batches are looked up by their
    requests every poll and block, and a tuple hashes without Python."""

    table: str
    unit: int
    address: int
    count: int


def merge(spans: list[tuple[str, int, int, int]], limit: int, fill: int,
          bit_limit: int = MAX_READ_BITS) -> tuple[Request, ...]:
    """Requests covering ``spans`` (table, unit, address, registers or bits)."""
    out: list[Request] = []
    cur: list | None = None
    for table, unit, address, n in sorted(spans):
        lim = bit_limit if table in BIT_TABLES else limit
        if (cur is not None and cur[0] == table and cur[1] == unit
                and address - (cur[2] + cur[3]) <= fill
                and address + n - cur[2] <= lim):
            cur[3] = max(cur[3], address + n - cur[2])
            continue
        if cur is not None:
            out.append(Request(*cur))
        cur = [table, unit, address, n]
    if cur is not None:
        out.append(Request(*cur))
    return tuple(out)


class Planner:
    """The requests of a map's counter and of runs of its slots, planned once each."""

    def __init__(self, fm: FieldMap, direction: str, max_registers: int | None = None,
                 max_fill: int = 0) -> None:
        self.fm = fm
        write = direction == "out"
        self.limit = min(max_registers or 125, MAX_WRITE if write else MAX_READ)
        self.bit_limit = MAX_WRITE_BITS if write else MAX_READ_BITS
        self.fill = 0 if write else max_fill
        self.run = lru_cache(maxsize=4096)(self._run)
        c = fm.counter
        self._counter = () if c is None else (
            Request(c.table, -1 if c.unit is None else c.unit, c.address, c.words),)

    def counter(self) -> tuple[Request, ...]:
        """The counter's request (none for a map without one), made once."""
        return self._counter

    def latest(self) -> tuple[Request, ...]:
        """A one-slot source's reads once its counter (read alone, first) shows a new
        sample: the fields, then what checks them.  With a ``writing`` field the fields
        (without the counter and ``writing``), then the counter and ``writing`` alone, last
        (read after every field: the proof needs that); without, the fields with the
        counter merged in where it neighbours them, its request last (a catch, not the
        proof: that is the counter read first and the time, ``ModbusSource``)."""
        fm = self.fm
        if fm.writing is None:
            reqs = self.run(0, 1, True)
            c = self._counter[0]
            return tuple(sorted(reqs, key=lambda r: (r.table, r.unit) == c[:2] and (
                r.address <= c.address < r.address + r.count)))
        fields = merge(list(fm.spans(0)), self.limit, self.fill, self.bit_limit)
        checks = merge([(f.table, -1 if f.unit is None else f.unit, f.address, f.words)
                        for f in fm.checks()], self.limit, 0, self.bit_limit)
        return fields + checks

    def _run(self, first: int, n: int, with_counter: bool = False) -> tuple[Request, ...]:
        """Requests for slots ``first .. first + n - 1`` (consecutive, no wrap), with the
        counter among them when ``with_counter`` (merged where it neighbours them)."""
        spans = [s for slot in range(first, first + n) for s in self.fm.spans(slot)]
        if with_counter:
            spans += [(r.table, r.unit, r.address, r.count) for r in self.counter()]
        return merge(spans, self.limit, self.fill, self.bit_limit)


@dataclass(frozen=True)
class SerialLine:
    """An RTU line's timing: ``baudrate``, ``parity`` N/E/O, ``stopbits``, the device's
    ``turnaround_s``."""

    baudrate: int
    parity: str = "E"
    stopbits: int = 1
    turnaround_s: float = 0.0

    @property
    def char_s(self) -> float:
        return (1 + 8 + (self.parity != "N") + self.stopbits) / self.baudrate

    @property
    def silence_s(self) -> float:
        """t3.5: between frames."""
        return 1.75e-3 if self.baudrate > 19200 else 3.5 * self.char_s

    def read_s(self, registers: int) -> float:
        return ((8 + 5 + 2 * registers) * self.char_s + 2 * self.silence_s
                + self.turnaround_s)

    def write_s(self, registers: int) -> float:
        return ((9 + 2 * registers + 8) * self.char_s + 2 * self.silence_s
                + self.turnaround_s)

    def coils_s(self, coils: int) -> float:
        """FC 15: a 9 + ⌈n/8⌉-byte request, an 8-byte reply."""
        return ((9 + (coils + 7) // 8 + 8) * self.char_s + 2 * self.silence_s
                + self.turnaround_s)

    def bits_s(self, bits: int) -> float:
        """FC 1 / 2: an 8-byte request, a 5 + ⌈n/8⌉-byte reply."""
        return ((8 + 5 + (bits + 7) // 8) * self.char_s + 2 * self.silence_s
                + self.turnaround_s)

    def requests_s(self, reqs: tuple[Request, ...], write: bool) -> float:
        return sum((self.coils_s if write else self.bits_s)(r.count)
                   if r.table in BIT_TABLES else
                   (self.write_s if write else self.read_s)(r.count) for r in reqs)


def request_bytes(r: Request, write: bool) -> int:
    """A request's PDU bytes (function code onwards)."""
    if not write:
        return 5
    return 6 + ((r.count + 7) // 8 if r.table in BIT_TABLES else 2 * r.count)


def reply_bytes(r: Request, write: bool) -> int:
    """Its reply's PDU bytes."""
    if write:
        return 5
    return 2 + ((r.count + 7) // 8 if r.table in BIT_TABLES else 2 * r.count)


def samples_per_poll(fm: FieldMap, direction: str, block: int) -> int:
    """Samples one poll (source) or one block's write (sink) moves at best: a ring source
    reads every slot it may trust, a sink writes its block, a one-slot map one sample."""
    if fm.slots == 1:
        return 1
    if direction == "in":
        return fm.slots - fm.write_ahead
    return min(block, fm.slots)


def cycle(planner: Planner, direction: str, block: int) -> tuple[int, tuple[Request, ...]]:
    """(samples, requests) of one best-case poll or block write, counter included."""
    fm = planner.fm
    n = samples_per_poll(fm, direction, block)
    if fm.slots == 1:
        if direction == "in":  # the counter first, alone; then the fields and their check
            return n, planner.counter() + planner.latest()
        return n, planner.run(0, 1, True)
    reqs = planner.run(0, n)
    return n, (reqs + planner.counter()) if direction == "out" else (
        planner.counter() + reqs)


def rtu_capacity(line: SerialLine, planner: Planner, direction: str,
                 block: int) -> float:
    """Samples per second the line carries for this map at best (one master, nothing else
    on the line)."""
    n, reqs = cycle(planner, direction, block)
    return n / line.requests_s(reqs, direction == "out")
