"""Reading a body-frame block datagram (``quatd.wire.schema``) in one compiled pass.

The UDP source's hot path.  ``wire.decode`` unpacks the whole msgpack map into Python
objects, checks it and views its arrays: ~30 µs a datagram on this machine after the loop
has slept, most of the UDP source's cost.  ``read_body_block`` walks the same bytes in Numba,
checks what ``wire.decode`` and the UDP source check, and copies the per-sample fields
into preallocated staging arrays (a few hundred bytes for a block).

It accepts only a datagram it can prove ``wire.decode`` accepts with the same values: a
msgpack map with string keys and no duplicate of a known key, scalar, string or binary
values, ASCII strings, schema version 1, ``frame = "body"``, the angles present, ``k`` the
table's sensors, ``table``, ``units`` and ``rate`` the ones expected (byte for byte: a rate
sent as float64, ``expect``), every array field of exactly its length and ``data`` the last
bytes.
Anything else returns a non-zero code and the caller hands the datagram to ``wire.decode``,
which raises the ``WireError`` that names the problem (or, for a valid message this reader
does not handle — a nested value, a non-ASCII table id — decodes it).  ``tests/test_udp.py``
checks it against msgpack itself on valid, reordered, extended and corrupted datagrams.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from quatd.rotation import compiled

#: ``read_body_block`` results
OK = 0
NOT_HANDLED = 1  # not proven valid here: ask ``wire.decode``
TOO_LONG = 2  # valid as far as read, but more samples than the staging arrays hold

# known keys, by id
(_V, _N, _K, _DTYPE, _FRAME, _SEQ, _T, _STATUS, _ANGLES, _DATA, _TABLE, _UNITS, _RATE,
 _OTHER) = range(14)
#: info slots written by ``read_body_block``
INFO_N, INFO_ITEMSIZE = 0, 1
INFO_SIZE = 5 + 3 * 14  # with the work space


@nb.njit(cache=True, inline="always")
def _be(buf, p, nbytes):
    """Unsigned big-endian integer of ``nbytes`` bytes at ``p``."""
    x = np.uint64(0)
    for i in range(nbytes):
        x = (x << np.uint64(8)) | np.uint64(buf[p + i])
    return x


@nb.njit(cache=True, inline="always")
def _is(buf, p, ln, word):
    """The ``ln`` bytes at ``p`` spell ``word`` (a tuple of byte values)."""
    if ln != len(word):
        return False
    for i in range(ln):  # noqa: SIM110 - all() of a generator does not compile in Numba
        if buf[p + i] != word[i]:
            return False
    return True


@nb.njit(cache=True, inline="always")
def _key_id(buf, p, ln):  # pragma: no cover - compiled
    if _is(buf, p, ln, (118,)):  # v
        return _V
    if _is(buf, p, ln, (110,)):  # n
        return _N
    if _is(buf, p, ln, (107,)):  # k
        return _K
    if _is(buf, p, ln, (116,)):  # t
        return _T
    if _is(buf, p, ln, (115, 101, 113)):  # seq
        return _SEQ
    if _is(buf, p, ln, (100, 97, 116, 97)):  # data
        return _DATA
    if _is(buf, p, ln, (100, 116, 121, 112, 101)):  # dtype
        return _DTYPE
    if _is(buf, p, ln, (102, 114, 97, 109, 101)):  # frame
        return _FRAME
    if _is(buf, p, ln, (115, 116, 97, 116, 117, 115)):  # status
        return _STATUS
    if _is(buf, p, ln, (97, 110, 103, 108, 101, 115)):  # angles
        return _ANGLES
    if _is(buf, p, ln, (116, 97, 98, 108, 101)):  # table
        return _TABLE
    if _is(buf, p, ln, (117, 110, 105, 116, 115)):  # units
        return _UNITS
    if _is(buf, p, ln, (114, 97, 116, 101)):  # rate
        return _RATE
    return _OTHER


@nb.njit(cache=True, inline="always")
def _value(buf, p, size, out):  # pragma: no cover - compiled
    """Parse the msgpack value at ``p``: ``out`` = (kind, a, b) with kind 1 int (a = value),
    2 str (a = start, b = length; ASCII only), 3 bin (start, length), 4 other scalar
    (nil, bool, an unsigned beyond int64; a float: a = start of its bytes, b = 4 or 8).
    Returns the position after it, or -1 for anything this reader does not handle (nested
    containers, ext, non-ASCII strings, truncation)."""
    if p >= size:
        return -1
    c = buf[p]
    p += 1
    if c <= 0x7F:
        out[0], out[1] = 1, c
        return p
    if c >= 0xE0:
        out[0], out[1] = 1, np.int64(c) - 256
        return p
    start, ln, kind = 0, 0, 0
    if 0xA0 <= c <= 0xBF:
        start, ln, kind = p, c & 0x1F, 2
    elif c == 0xD9 or c == 0xC4:
        if p + 1 > size:
            return -1
        start, ln, kind = p + 1, buf[p], 2 if c == 0xD9 else 3
    elif c == 0xDA or c == 0xC5:
        if p + 2 > size:
            return -1
        start, ln, kind = p + 2, np.int64(_be(buf, p, 2)), 2 if c == 0xDA else 3
    elif c == 0xDB or c == 0xC6:
        if p + 4 > size:
            return -1
        start, ln, kind = p + 4, np.int64(_be(buf, p, 4)), 2 if c == 0xDB else 3
    elif c == 0xC0 or c == 0xC2 or c == 0xC3:
        out[0], out[2] = 4, 0
        return p
    elif c == 0xCA or c == 0xCB:
        w = 4 if c == 0xCA else 8
        if p + w > size:
            return -1
        out[0], out[1], out[2] = 4, p, w
        return p + w
    elif 0xCC <= c <= 0xD3:  # uint8 .. uint64, int8 .. int64
        signed = c >= 0xD0
        w = 1 << (c - (0xD0 if signed else 0xCC))
        if p + w > size:
            return -1
        x = _be(buf, p, w)
        bits = 8 * w
        if not signed and x > np.uint64(0x7FFFFFFFFFFFFFFF):
            out[0], out[2] = 4, 0  # beyond int64: no count or version, skipped
        elif signed and bits < 64 and x >> np.uint64(bits - 1):
            out[0], out[1] = 1, np.int64(x) - (np.int64(1) << bits)  # negative
        else:
            out[0], out[1] = 1, np.int64(x)  # (int64: the same bits)
        return p + w
    else:  # maps, arrays, ext, 0xC1
        return -1
    if start + ln > size:
        return -1
    if kind == 2:
        for i in range(start, start + ln):
            if buf[i] >= 0x80:
                return -1
    out[0], out[1], out[2] = kind, start, ln
    return start + ln


@nb.njit(cache=True, inline="always")
def _copy(buf, start, dst):  # pragma: no cover - compiled
    for i in range(dst.shape[0]):
        dst[i] = buf[start + i]


@nb.njit(cache=True, nogil=True)
def read_body_block(buf, size, sensors, seq, t, angles, data4, data8, info, table,
                    table_len, units, rate):  # pragma: no cover - compiled
    """Read the block datagram ``buf[:size]`` (uint8) into the staging arrays, as bytes:
    ``seq`` (int64 ×C), ``t`` (float64 ×C), ``angles`` (float64 ×3C), ``data4`` / ``data8``
    (float32 / float64 × C·K·3), each viewed as uint8.  ``info`` (int64 × ``INFO_SIZE``) is
    also the work space (nothing is allocated).  ``table[:table_len]``, ``units`` and
    ``rate`` (the float64's 8 big-endian bytes) are what the datagram must say (``table_len``
    -1: not known yet, nothing is handled).  On ``OK``, ``info[INFO_N]`` is the sample
    count and ``info[INFO_ITEMSIZE]`` the data's item size (4: in ``data4``)."""
    p = 0
    if size < 1 or size > buf.shape[0]:  # compiled code does not check indices: nor past it
        return NOT_HANDLED
    c = buf[0]
    if 0x80 <= c <= 0x8F:
        entries, p = c & 0x0F, 1
    elif c == 0xDE and size >= 3:
        entries, p = np.int64(_be(buf, 1, 2)), 3
    elif c == 0xDF and size >= 5:
        entries, p = np.int64(_be(buf, 1, 4)), 5
    else:
        return NOT_HANDLED
    val = info[2:5]  # (kind, a, b) of the value just read
    seen = info[5:19]  # per key id: the kind of its value, 0 while not seen
    a = info[19:33]
    b = info[33:47]
    seen[:] = 0
    for _ in range(entries):
        q = _value(buf, p, size, val)
        if q < 0 or val[0] != 2:  # keys must be strings (msgpack's strict_map_key)
            return NOT_HANDLED
        key = _key_id(buf, val[1], val[2])
        p = _value(buf, q, size, val)
        if p < 0:
            return NOT_HANDLED
        if key == _OTHER:
            continue
        if seen[key]:
            return NOT_HANDLED  # msgpack keeps the last: leave duplicates to it
        seen[key] = val[0]
        a[key], b[key] = val[1], val[2]
    if p != size:
        return NOT_HANDLED  # trailing bytes
    for key in (_V, _N, _K):
        if seen[key] != 1:
            return NOT_HANDLED
    for key in (_SEQ, _T, _STATUS, _ANGLES, _DATA):
        if seen[key] != 3:
            return NOT_HANDLED
    if seen[_DTYPE] != 2 or seen[_FRAME] != 2 or b[_DTYPE] != 3:
        return NOT_HANDLED
    d = a[_DTYPE]
    if not (buf[d] == 60 and buf[d + 1] == 102 and (buf[d + 2] == 52 or buf[d + 2] == 56)):
        return NOT_HANDLED  # "<f4" / "<f8"
    item = 4 if buf[d + 2] == 52 else 8
    if not _is(buf, a[_FRAME], b[_FRAME], (98, 111, 100, 121)):  # "body"
        return NOT_HANDLED
    if (table_len < 0 or seen[_TABLE] != 2 or seen[_UNITS] != 2 or seen[_RATE] != 4
            or b[_TABLE] != table_len or b[_UNITS] != units.shape[0] or b[_RATE] != 8):
        return NOT_HANDLED  # another table's, other units or rate: wire.decode says which
    for i in range(table_len):
        if buf[a[_TABLE] + i] != table[i]:
            return NOT_HANDLED
    for i in range(units.shape[0]):
        if buf[a[_UNITS] + i] != units[i]:
            return NOT_HANDLED
    for i in range(8):
        if buf[a[_RATE] + i] != rate[i]:
            return NOT_HANDLED
    n, k = a[_N], a[_K]
    if a[_V] != 1 or n < 0 or k != sensors:
        return NOT_HANDLED
    if (b[_SEQ] != 8 * n or b[_T] != 8 * n or b[_STATUS] != 2 * n or b[_ANGLES] != 24 * n
            or b[_DATA] != 3 * k * item * n or a[_DATA] + b[_DATA] != size):
        return NOT_HANDLED
    if 8 * n > seq.shape[0]:
        return TOO_LONG
    _copy(buf, a[_SEQ], seq[:8 * n])
    _copy(buf, a[_T], t[:8 * n])
    _copy(buf, a[_ANGLES], angles[:24 * n])
    _copy(buf, a[_DATA], (data4 if item == 4 else data8)[:b[_DATA]])
    info[INFO_N] = n
    info[INFO_ITEMSIZE] = item
    return OK


@nb.njit(cache=True, nogil=True)
def read_block_into(buf, size, sensors, info, table, table_len, units, rate, seq, t, angles,
                    data4, data8, to_units, scale, next_seq, row, b_seq, b_t, b_recv, b_accel,
                    b_angles, recv_ns, held):  # pragma: no cover - compiled
    """``read_body_block``, then, when its samples are the next in sequence (``next_seq``
    on), all with finite times, and fit the block from ``row``, written into the block's
    rows as ``copy_rows`` writes them (accelerations as they are in the block's dtype,
    angles times ``to_units`` (unless 1) then ``scale``), and ``held`` set to the last
    sample's angles in radians.  Returns the samples written; 0 when the datagram was read
    but is not that case (the staged arrays hold it, angles already times ``to_units``:
    the general path takes them), -1 when it was not read (``wire.decode``)."""
    # the staging arrays' bytes, viewed here: each array argument costs its unboxing
    if read_body_block(buf, size, sensors, seq.view(np.uint8), t.view(np.uint8),
                       angles.reshape(-1).view(np.uint8), data4.reshape(-1).view(np.uint8),
                       data8.reshape(-1).view(np.uint8), info, table, table_len, units,
                       rate) != OK:
        return -1
    n = info[INFO_N]
    if to_units != 1.0:
        for i in range(n):
            for a in range(3):
                angles[i, a] = angles[i, a] * to_units
    if n < 1 or row < 0 or row + n > b_seq.shape[0] or b_accel.shape[1] != sensors:
        return 0
    for i in range(n):
        if seq[i] != next_seq + i or not np.isfinite(t[i]):
            return 0
    four = info[INFO_ITEMSIZE] == 4
    for i in range(n):
        d = row + i
        b_seq[d] = seq[i]
        b_t[d] = t[i]
        b_recv[d] = recv_ns
        if four:
            for m in range(sensors):
                for a in range(3):
                    b_accel[d, m, a] = data4[i, m, a]
        else:
            for m in range(sensors):
                for a in range(3):
                    b_accel[d, m, a] = data8[i, m, a]
        for a in range(3):
            b_angles[d, a] = angles[i, a] * scale
    for a in range(3):
        held[a] = angles[n - 1, a] * scale
    return n


class BodyBlockReader:
    """Staging arrays for ``read_body_block`` and its call, for one table's sensor count,
    units and rate, and the sending table's id once known (``expect_table``).

    ``read(buf, size)`` → ``(seq, t, data, angles)`` views of the staged block, or None when
    the datagram must go to ``wire.decode``.  The views are reused by the next ``read``."""

    def __init__(self, sensors: int, capacity: int, units: str, rate: float) -> None:
        self.sensors = sensors
        self.units = np.frombuffer(units.encode("ascii"), dtype=np.uint8).copy()
        self.rate = np.frombuffer(np.array([rate], dtype=">f8").tobytes(), dtype=np.uint8)
        self.rate = self.rate.copy()
        self.table = np.zeros(256, dtype=np.uint8)
        self.table_len = -1
        self.seq = np.zeros(capacity, dtype=np.int64)
        self.t = np.zeros(capacity)
        self.angles = np.zeros((capacity, 3))
        self.data4 = np.zeros((capacity, sensors, 3), dtype=np.float32)
        self.data8 = np.zeros((capacity, sensors, 3))
        self.info = np.zeros(INFO_SIZE, dtype=np.int64)
        self._bytes = tuple(x.reshape(-1).view(np.uint8) for x in (
            self.seq, self.t, self.angles, self.data4, self.data8))
        # loaded (or compiled) now, for the receive buffer's type: writable uint8
        self._read = compiled.bind(read_body_block, np.zeros(1, dtype=np.uint8), 0,
                                   sensors, *self._bytes, self.info, self.table, 0,
                                   self.units, self.rate)

    def expect_table(self, table_id: str) -> None:
        """Take only blocks of table ``table_id`` (an ASCII id; any other: ``wire.decode``)."""
        raw = table_id.encode("utf-8")
        if len(raw) > len(self.table) or not table_id.isascii():
            self.table_len = -1  # never handled here: the general path takes it
            return
        self.table[:len(raw)] = np.frombuffer(raw, dtype=np.uint8)
        self.table_len = len(raw)

    def bind_into(self, buf: np.ndarray, block) -> None:
        """Load ``read_into`` for ``block``'s types (every block of a pool has them)."""
        #: the last sample's angles, radians, after a ``read_into`` that wrote
        self.held = np.zeros(3)
        args = (buf, 0, self.sensors, self.info, self.table, self.table_len,
                self.units, self.rate, self.seq, self.t, self.angles, self.data4, self.data8,
                1.0, 1.0, 0, 0, block.seq, block.t, block.recv_ns, block.accel, block.angles,
                0, self.held)
        self._into = compiled.bind(read_block_into, *args)
        self._into(*args)  # size 0: not read, nothing written

    def read_into(self, buf: np.ndarray, size: int, block, next_seq: int, to_units: float,
                  scale: float, recv_ns: int) -> int:
        """``read_block_into`` for ``block`` from row ``block.n`` (after ``bind_into``):
        the samples written, 0 (read: ``staged()`` has them) or -1 (not read)."""
        return self._into(buf, size, self.sensors, self.info, self.table,
                          self.table_len, self.units, self.rate, self.seq, self.t,
                          self.angles, self.data4, self.data8, to_units, scale, next_seq,
                          block.n, block.seq, block.t, block.recv_ns, block.accel,
                          block.angles, recv_ns, self.held)

    def staged(self) -> tuple[np.ndarray, ...]:
        """The last datagram read, as ``read`` returns it."""
        n = int(self.info[INFO_N])
        data = self.data4 if self.info[INFO_ITEMSIZE] == 4 else self.data8
        return self.seq[:n], self.t[:n], data[:n], self.angles[:n]

    def read(self, buf: np.ndarray, size: int) -> tuple[np.ndarray, ...] | None:
        """``buf`` must be a writable, C-contiguous uint8 array (the bound type)."""
        if self._read(buf, size, self.sensors, *self._bytes, self.info, self.table,
                      self.table_len, self.units, self.rate) != OK:
            return None
        n = int(self.info[INFO_N])
        data = self.data4 if self.info[INFO_ITEMSIZE] == 4 else self.data8
        return self.seq[:n], self.t[:n], data[:n], self.angles[:n]
