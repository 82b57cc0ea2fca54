"""Writing a block datagram (``quatd.wire.schema``) in one compiled pass into a reused buffer.

``wire.Encoder`` packs the constant fields once; per block it packs six scalars and five or
six binary fields.  Done with msgpack and ``b"".join`` that took ~12 µs a block on this
machine after the loop had slept.  ``write_block`` copies the pre-packed constant pieces and
the arrays' bytes and packs the scalars the way msgpack-python does (the smallest integer
format, a float as float64, binary fields as bin8 / bin16 / bin32), so the datagram is
byte for byte ``msgpack.packb`` of the documented map (``tests/test_udp.py`` checks it).
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, inline="always")
def _put_be(out, p, x, nbytes):
    """``x`` (uint64) big-endian in ``nbytes`` bytes at ``p``; returns the next position."""
    for i in range(nbytes):
        out[p + i] = np.uint8((x >> np.uint64(8 * (nbytes - 1 - i))) & np.uint64(0xFF))
    return p + nbytes


@nb.njit(cache=True)
def _put_int(out, p, v):  # pragma: no cover - compiled
    """msgpack-python's packing of the integer ``v`` (int64)."""
    if v >= 0:
        if v < 128:
            out[p] = np.uint8(v)
            return p + 1
        if v < 256:
            out[p] = 0xCC
            return _put_be(out, p + 1, np.uint64(v), 1)
        if v < 65536:
            out[p] = 0xCD
            return _put_be(out, p + 1, np.uint64(v), 2)
        if v < 4294967296:
            out[p] = 0xCE
            return _put_be(out, p + 1, np.uint64(v), 4)
        out[p] = 0xCF
        return _put_be(out, p + 1, np.uint64(v), 8)
    if v >= -32:
        out[p] = np.uint8(v + 256)
        return p + 1
    u = np.uint64(v)  # two's complement: the low bytes are the narrower encodings
    if v >= -128:
        out[p] = 0xD0
        return _put_be(out, p + 1, u, 1)
    if v >= -32768:
        out[p] = 0xD1
        return _put_be(out, p + 1, u, 2)
    if v >= -2147483648:
        out[p] = 0xD2
        return _put_be(out, p + 1, u, 4)
    out[p] = 0xD3
    return _put_be(out, p + 1, u, 8)


@nb.njit(cache=True, inline="always")
def _put_bytes(out, p, src, n):
    for i in range(n):
        out[p + i] = src[i]
    return p + n


@nb.njit(cache=True, inline="always")
def _put_piece(out, p, consts, cuts, i):
    """Constant piece ``i``: ``consts[cuts[i]:cuts[i + 1]]``."""
    return _put_bytes(out, p, consts[cuts[i]:], cuts[i + 1] - cuts[i])


@nb.njit(cache=True, nogil=True)
def write_block(out, consts, cuts, index, seq, t, recv_ns, sent_ns, n, fields, rows,
                fbits):  # pragma: no cover - compiled
    """Pack the datagram of a block of ``n`` samples into ``out`` (uint8); returns its size.

    ``consts[cuts[i]:cuts[i+1]]`` are the pre-packed constant pieces, in order: (0) the map
    header, version and table id and the key ``block``; (1) the key ``seq0``; (2) the key
    ``t0``; (3) the rate and the key ``n``; (4) k, frame, order, units, dtype and the key
    ``recv_ns``; (5) the key ``sent_ns``; then one key per binary field.  ``fields`` are
    the binary fields' arrays as uint8 (the block's whole arrays, C order), ``rows`` their
    bytes per sample; ``seq``, ``t``, ``recv_ns`` the block's arrays (for seq0, t0 and the
    last sample's receive time); ``fbits`` a float64 scratch of one element.
    """
    p = _put_piece(out, 0, consts, cuts, 0)
    p = _put_int(out, p, index)
    p = _put_piece(out, p, consts, cuts, 1)
    p = _put_int(out, p, seq[0] if n > 0 else -1)
    p = _put_piece(out, p, consts, cuts, 2)
    fbits[0] = t[0] if n > 0 else 0.0
    out[p] = 0xCB
    p = _put_be(out, p + 1, fbits.view(np.uint64)[0], 8)
    p = _put_piece(out, p, consts, cuts, 3)
    p = _put_int(out, p, n)
    p = _put_piece(out, p, consts, cuts, 4)
    p = _put_int(out, p, recv_ns[n - 1] if n > 0 else 0)
    p = _put_piece(out, p, consts, cuts, 5)
    p = _put_int(out, p, sent_ns)
    for f in range(len(fields)):
        p = _put_piece(out, p, consts, cuts, 6 + f)
        size = n * rows[f]
        if size < 256:
            out[p] = 0xC4
            p = _put_be(out, p + 1, np.uint64(size), 1)
        elif size < 65536:
            out[p] = 0xC5
            p = _put_be(out, p + 1, np.uint64(size), 2)
        else:
            out[p] = 0xC6
            p = _put_be(out, p + 1, np.uint64(size), 4)
        p = _put_bytes(out, p, fields[f], size)
    return p
