"""The Modbus hot path compiled: fields ↔ registers, and Modbus TCP requests and replies.

Every poll and every block used to be some forty NumPy calls (a gather, a byte swap and a
scaling per type group, the sink's row filling, the framing's ``struct`` calls), each ~1 µs
of dispatch for a few dozen values.  Here each is one Numba call over a descriptor table
made once, with no allocation and no Python per register or per value.  The oracles are
pymodbus (its register conversions for every type and order, its server for the framing)
and pyModbusTCP's server (``tests/test_modbus_fields.py``).

Registers are numbers (bits 15..8 the first byte on the wire).  A field's value is its
words most significant first (``reverse``: the wire has the least significant word first,
CDAB / DCBA), each word's bytes exchanged when ``swap`` (BA, BADC, DCBA).  Physical value =
raw · scale + offset; encoding rounds half to even and saturates integers at their range
(NaN encodes as 0), counting both, as ``drivers.can.codec`` does for CAN signals; a sink
flags such a sample ``SATURATED`` in the status it writes (``flag_unrepresentable``).

Operations (``OP_DTYPE``) name flat indices into one register array (``at``: where a read's
registers go or a write's come from; ``wat`` the write half of function 23).
"""

from __future__ import annotations

import numba as nb
import numpy as np

I16, U16, I32, U32, I64, U64, F32, F64, BIT = range(9)
KINDS = {"int16": I16, "uint16": U16, "int32": I32, "uint32": U32, "int64": I64,
         "uint64": U64, "float32": F32, "float64": F64}

FIELD_DTYPE = np.dtype([("kind", np.int64), ("words", np.int64), ("swap", np.int64),
                        ("reverse", np.int64), ("start", np.int64), ("col", np.int64),
                        ("scale", np.float64), ("offset", np.float64), ("lo", np.float64),
                        ("hi", np.float64)])

READ, WRITE, COILS, READ_WRITE, READ_BITS = range(5)
#: function codes of the operations (reads: 3 holding, 4 input, 2 discrete inputs, 1 coils)
FC_WRITE, FC_COILS, FC_READ_WRITE = 16, 15, 23
OP_DTYPE = np.dtype([("kind", np.int64), ("fc", np.int64), ("unit", np.int64),
                     ("address", np.int64), ("count", np.int64), ("at", np.int64),
                     ("waddress", np.int64), ("wcount", np.int64), ("wat", np.int64)])

#: ``parse`` results, and the fault kinds it leaves in ``state[2]`` / ``state[6]``
DONE, NEED, DROP = 0, 1, 2
F_MBAP, F_TID, F_FC, F_EXCEPTION, F_SHORT, F_ACK, F_TRAILING = range(1, 8)
#: ``state``: [0] position, [1] next operation, [2..5] a fault that drops the connection
#: (kind, operation, a, b), [6..9] the first fault that does not (kind, operation, a, b)
STATE = 10


@nb.njit(cache=True, nogil=True, inline="always")
def _swap16(r):
    return ((r & np.uint64(0xFF)) << np.uint64(8)) | (r >> np.uint64(8))


@nb.njit(cache=True, nogil=True)
def decode(flat, fields, stride, first, n, bits, out):  # pragma: no cover - compiled
    """Slots ``first .. first + n - 1`` of ``fields`` (repeated every ``stride``
    registers) from ``flat`` into ``out[0 .. n - 1, field.col]`` (physical values).
    ``bits`` is a one-element uint64 scratch."""
    i64 = bits.view(np.int64)
    f64 = bits.view(np.float64)
    u32 = bits.view(np.uint32)
    f32 = u32.view(np.float32)
    for s in range(n):
        base = (first + s) * stride
        for j in range(fields.shape[0]):
            f = fields[j]
            at = f.start + base
            raw = np.uint64(0)
            for k in range(f.words):
                r = np.uint64(flat[at + (f.words - 1 - k if f.reverse else k)])
                if f.swap:
                    r = _swap16(r)
                raw = (raw << np.uint64(16)) | r
            kind = f.kind
            if kind == F32:
                u32[0] = np.uint32(raw)
                v = np.float64(f32[0])
            elif kind == F64:
                bits[0] = raw
                v = f64[0]
            elif kind == I64:
                bits[0] = raw
                v = np.float64(i64[0])
            elif kind == I16:
                v = np.float64(raw) - (65536.0 if raw >= np.uint64(0x8000) else 0.0)
            elif kind == I32:
                v = np.float64(raw) - (4294967296.0 if raw >= np.uint64(0x80000000)
                                       else 0.0)
            elif kind == BIT:
                v = 1.0 if raw != np.uint64(0) else 0.0
            else:
                v = np.float64(raw)
            out[s, f.col] = v * f.scale + f.offset


@nb.njit(cache=True, nogil=True)
def encode(values, first, n, fields, stride, bits, flat):  # pragma: no cover - compiled
    """``values[0 .. n - 1, field.col]`` into slots ``first ..`` of ``flat``; returns how
    many values saturated or were not finite.  A bit (a coil) is 1 for any value but 0,
    NaN included (a flagged sample)."""
    f64 = bits.view(np.float64)
    u32 = bits.view(np.uint32)
    f32 = u32.view(np.float32)
    bad = 0
    for s in range(n):
        base = (first + s) * stride
        for j in range(fields.shape[0]):
            f = fields[j]
            kind = f.kind
            x = values[s, f.col]
            if kind == BIT:
                x = 1.0 if x != 0.0 else 0.0
            if f.scale != 1.0 or f.offset != 0.0:  # (x - 0) / 1 is x
                x = (x - f.offset) / f.scale
            if kind == F32:
                f32[0] = np.float32(x)
                raw = np.uint64(u32[0])
            elif kind == F64:
                f64[0] = x
                raw = bits[0]
            else:
                if not np.isfinite(x):
                    r = 0.0
                    bad += 1
                else:
                    r = np.rint(x)
                    if r < f.lo:
                        r = f.lo
                        bad += 1
                    elif r > f.hi:
                        r = f.hi
                        bad += 1
                if kind in (I16, I32, I64):
                    raw = np.uint64(np.int64(r))  # two's complement, masked to the width
                    if f.words < 4:
                        raw &= (np.uint64(1) << np.uint64(16 * f.words)) - np.uint64(1)
                else:
                    raw = np.uint64(r)
            at = f.start + base
            for k in range(f.words):
                w = (raw >> np.uint64(16 * (f.words - 1 - k))) & np.uint64(0xFFFF)
                if f.swap:
                    w = _swap16(w)
                flat[at + (f.words - 1 - k if f.reverse else k)] = np.uint16(w)
    return bad


@nb.njit(cache=True, nogil=True, inline="always")
def _put(buf, p, v):
    buf[p] = np.uint8((v >> 8) & 0xFF)
    buf[p + 1] = np.uint8(v & 0xFF)


@nb.njit(cache=True, nogil=True, inline="always")
def _get(buf, p):
    return (np.int64(buf[p]) << 8) | np.int64(buf[p + 1])


@nb.njit(cache=True, nogil=True)
def frame(req, ops, g0, g1, flat, tid, unit):  # pragma: no cover - compiled
    """Modbus TCP requests for operations ``g0 .. g1 - 1`` into ``req``, transaction ids
    ``tid + 1 ..`` (mod 2¹⁶), unit id ``unit`` where an operation's is -1; returns the
    bytes written.  Writes take their registers (coils: their bits, 0 or not) from
    ``flat``."""
    p = 0
    for i in range(g0, g1):
        o = ops[i]
        _put(req, p, (tid + 1 + i - g0) & 0xFFFF)
        _put(req, p + 2, 0)
        req[p + 6] = np.uint8(o.unit if o.unit >= 0 else unit)
        req[p + 7] = np.uint8(o.fc)
        _put(req, p + 8, o.address)
        _put(req, p + 10, o.count)
        if o.kind == READ or o.kind == READ_BITS:
            length = 6
        elif o.kind == WRITE:
            req[p + 12] = np.uint8(2 * o.count)
            for k in range(o.count):
                _put(req, p + 13 + 2 * k, np.int64(flat[o.at + k]))
            length = 7 + 2 * o.count
        elif o.kind == COILS:  # packed, the first coil in bit 0
            nb_ = (o.count + 7) // 8
            req[p + 12] = np.uint8(nb_)
            for b in range(nb_):
                req[p + 13 + b] = 0
            for k in range(o.count):
                if flat[o.at + k] != 0:
                    req[p + 13 + k // 8] |= np.uint8(1 << (k % 8))
            length = 7 + nb_
        else:  # function 23: read address, count, write address, count, bytes, values
            _put(req, p + 12, o.waddress)
            _put(req, p + 14, o.wcount)
            req[p + 16] = np.uint8(2 * o.wcount)
            for k in range(o.wcount):
                _put(req, p + 17 + 2 * k, np.int64(flat[o.wat + k]))
            length = 11 + 2 * o.wcount
        _put(req, p + 4, length)
        p += 6 + length
    return p


@nb.njit(cache=True, nogil=True)
def _fault(state, at, kind, op, a, b):
    state[at] = kind
    state[at + 1] = op
    state[at + 2] = a
    state[at + 3] = b


@nb.njit(cache=True, nogil=True)
def parse(rsp, end, ops, g0, g1, flat, tid, state):  # pragma: no cover - compiled
    """Take in the replies to operations ``g0 .. g1 - 1`` (sent by ``frame`` with ``tid``)
    from ``rsp[:end]``, resuming at ``state``'s position: ``NEED`` (receive more and call
    again), ``DROP`` (a reply out of step, the fault in ``state[2:6]``: the connection is
    to be dropped) or ``DONE`` (every reply in; the first refused one, if any, in
    ``state[6:10]``).  Reads land in ``flat`` only from a reply that is the answer."""
    pos = state[0]
    i = max(state[1], g0)
    while i < g1:
        if end - pos < 7:
            state[0] = pos
            state[1] = i
            return NEED
        rtid, proto, length = _get(rsp, pos), _get(rsp, pos + 2), _get(rsp, pos + 4)
        if proto != 0 or not 2 < length <= 254:
            _fault(state, 2, F_MBAP, i, proto, length)
            return DROP
        if end - pos < 6 + length:
            state[0] = pos
            state[1] = i
            return NEED
        expect = (tid + 1 + i - g0) & 0xFFFF
        if rtid != expect:
            _fault(state, 2, F_TID, i, rtid, expect)
            return DROP
        o = ops[i]
        rfc, n = np.int64(rsp[pos + 7]), length - 1
        if rfc == o.fc | 0x80:
            if state[6] == 0:
                _fault(state, 6, F_EXCEPTION, i, np.int64(rsp[pos + 8]), 0)
        elif rfc != o.fc:
            _fault(state, 2, F_FC, i, rfc, o.fc)
            return DROP
        elif o.kind == READ or o.kind == READ_WRITE:
            c = o.count
            if n < 2 or np.int64(rsp[pos + 8]) != 2 * c or n != 2 + 2 * c:
                if state[6] == 0:
                    _fault(state, 6, F_SHORT, i, (n - 2) // 2 if n >= 2 else 0, c)
            else:
                for k in range(c):
                    flat[o.at + k] = np.uint16(_get(rsp, pos + 9 + 2 * k))
        elif o.kind == READ_BITS:  # a bit a register, 0 or 1; packed first in bit 0
            c, nb_ = o.count, (o.count + 7) // 8
            if n < 2 or np.int64(rsp[pos + 8]) != nb_ or n != 2 + nb_:
                if state[6] == 0:
                    _fault(state, 6, F_SHORT, i, 8 * (n - 2) if n >= 2 else 0, c)
            else:
                for k in range(c):
                    flat[o.at + k] = (rsp[pos + 9 + k // 8] >> (k % 8)) & 1
        else:
            a, q = (_get(rsp, pos + 8), _get(rsp, pos + 10)) if n >= 5 else (-1, -1)
            if (a != o.address or q != o.count) and state[6] == 0:
                _fault(state, 6, F_ACK, i, a, q)
        pos += 6 + length
        i += 1
    state[0] = pos
    state[1] = i
    if end != pos:
        _fault(state, 2, F_TRAILING, g1 - 1, end - pos, 0)
        return DROP
    return DONE


@nb.njit(cache=True, nogil=True)
def fill_slots(rows, span, index, status, status_col, no_sample, bit_cols, bit_masks,
               tag_col, first, tag_span):  # pragma: no cover - compiled
    """A sink's rows for samples ``first .. first + span - 1``: the status (``no_sample``
    where no block row lands: ``index`` says where the block's rows go), each status bit
    coil (``bit_masks`` 0: any bit; set for a missing sample) and the tag (sample number
    mod ``tag_span``).  Columns < 0 are absent."""
    for r in range(span):
        if status_col >= 0:
            rows[r, status_col] = no_sample
        for b in range(bit_cols.shape[0]):
            rows[r, bit_cols[b]] = 1.0
        if tag_col >= 0:
            rows[r, tag_col] = (first + r) % tag_span
    for i in range(index.shape[0]):
        r = index[i]
        st = np.int64(status[i])
        if status_col >= 0:
            rows[r, status_col] = st
        for b in range(bit_cols.shape[0]):
            m = bit_masks[b]
            rows[r, bit_cols[b]] = 1.0 if (st & m if m else st) != 0 else 0.0


@nb.njit(cache=True, nogil=True)
def flag_unrepresentable(rows, index, fields, value_cols, status_col, bit_cols, bit_masks,
                         flag, counts):  # pragma: no cover - compiled
    """A sink's block rows (``rows[index[i]]``): the values of fields ``value_cols`` that
    ``encode`` will not write as they are, a finite value beyond an integer type's range
    (clipped; ``counts[0]``, and for float32 beyond its range: ±inf) or a value that is
    not a number in an integer type (written as 0; ``counts[1]``).  A row with either
    gets ``flag`` in its status column and in every status coil whose mask has it (mask
    0: any bit), so the status written with the values says they are not quatd's.
    Returns the rows flagged."""
    rows_hit = 0
    for i in range(index.shape[0]):
        r = index[i]
        hit = False
        for c in range(value_cols.shape[0]):
            f = fields[value_cols[c]]
            kind = f.kind
            if kind in (F64, BIT):
                continue
            x = rows[r, f.col]
            if f.scale != 1.0 or f.offset != 0.0:  # as encode computes it
                x = (x - f.offset) / f.scale
            if not np.isfinite(x):
                if kind != F32:  # float32 keeps NaN: the reader sees it
                    counts[1] += 1
                    hit = True
            elif kind == F32:
                if not np.isfinite(np.float32(x)):
                    counts[0] += 1
                    hit = True
            else:
                q = np.rint(x)
                if q < f.lo or q > f.hi:
                    counts[0] += 1
                    hit = True
        if hit:
            rows_hit += 1
            if status_col >= 0:
                rows[r, status_col] = np.float64(np.int64(rows[r, status_col]) | flag)
            for b in range(bit_cols.shape[0]):
                m = bit_masks[b]
                if m == 0 or (m & flag) != 0:
                    rows[r, bit_cols[b]] = 1.0
    return rows_hit


@nb.njit(cache=True, nogil=True)
def place(rows, span, index, channel, src, dst):  # pragma: no cover - compiled
    """Elements ``src`` of a block's channel (rows as ``index`` says, (n, width)) into
    columns ``dst`` of ``rows``; NaN in every other row up to ``span`` (missing)."""
    for r in range(span):
        for j in range(dst.shape[0]):
            rows[r, dst[j]] = np.nan
    for i in range(index.shape[0]):
        for j in range(dst.shape[0]):
            rows[index[i], dst[j]] = channel[i, src[j]]


@nb.njit(cache=True, nogil=True)
def split(values, skip, n, accel_cols, angle_cols, time_col, fault_cols, fault_sensor,
          first, rate, seq, t, accel, angles):  # pragma: no cover - compiled
    """A source's decoded rows ``skip .. n - 1`` as samples ``first + skip ..``: counter,
    time (the ``time_col`` field, or the counter over ``rate``), accelerations (n, 3K)
    and angles (n, 3).  Where a ``fault_cols`` field is set (not 0) the controller says
    the reading is bad: sensor ``fault_sensor``'s accelerations become NaN (-1: the whole
    sample, angles too).  Returns how many samples a fault touched."""
    faulty = 0
    for r in range(skip, n):
        m = r - skip
        s = first + r
        seq[m] = s
        t[m] = values[r, time_col] if time_col >= 0 else s / rate
        for c in range(accel_cols.shape[0]):
            accel[m, c] = values[r, accel_cols[c]]
        for c in range(3):
            angles[m, c] = values[r, angle_cols[c]]
        hit = False
        for j in range(fault_cols.shape[0]):
            if values[r, fault_cols[j]] != 0.0:
                hit = True
                k = fault_sensor[j]
                if k < 0:
                    accel[m, :] = np.nan
                    angles[m, :] = np.nan
                else:
                    accel[m, 3 * k:3 * k + 3] = np.nan
        faulty += hit
    return faulty

_warm = False


def warm() -> None:
    """Compile (or load from Numba's cache) every kernel for the types the driver passes,
    once per process, so no poll or block waits for the compiler."""
    global _warm
    if _warm:
        return
    flat = np.zeros(8, dtype=np.uint16)
    fields = np.zeros(1, dtype=FIELD_DTYPE)
    fields[0] = (U16, 1, 0, 0, 0, 0, 1.0, 0.0, 0.0, 65535.0)
    bits = np.zeros(1, dtype=np.uint64)
    rows = np.zeros((1, 1))
    decode(flat, fields, 0, 0, 1, bits, rows)
    encode(rows, 0, 1, fields, 0, bits, flat)
    ops = np.zeros(1, dtype=OP_DTYPE)
    ops[0] = (READ, 3, -1, 0, 1, 0, 0, 0, 0)
    req = np.zeros(64, dtype=np.uint8)
    state = np.zeros(STATE, dtype=np.int64)
    frame(req, ops, 0, 1, flat, 0, 1)
    parse(req, 0, ops, 0, 1, flat, 0, state)
    index = np.zeros(1, dtype=np.intp)
    cols = np.zeros(1, dtype=np.intp)
    fill_slots(rows, 1, index, np.zeros(1, dtype=np.uint16), 0, 1, cols,
               np.zeros(1, dtype=np.int64), -1, 0, 1)
    flag_unrepresentable(rows, index, fields, cols[:0], -1, cols, np.zeros(1, dtype=np.int64),
                         1024, np.zeros(2, dtype=np.int64))
    for dt in (np.float64, np.float32):  # a block's channels in either precision
        place(rows, 1, index, np.zeros((1, 1), dtype=dt), cols, cols)
    split(rows, 0, 1, cols, np.zeros(3, dtype=np.intp), -1, cols, cols, 0, 1.0,
          np.zeros(1, dtype=np.int64), np.zeros(1), np.zeros((1, 1)), np.zeros((1, 3)))
    _warm = True
