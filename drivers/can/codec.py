"""DBC frame layouts compiled once into Numba decoders and encoders (cantools is the oracle).

cantools decodes a frame in microseconds per signal through Python objects; on the hot path
every frame is instead handled by one Numba call over a table of signal descriptors,
compiled from the cantools database at start-up:

* ``kind``: 0 unsigned int, 1 signed int, 2 IEEE float32, 3 IEEE float64;
* ``order``: 0 Intel (little-endian), 1 Motorola (big-endian);
* ``pos``: the signal's least significant bit, numbered in the frame read as one integer —
  little-endian for Intel, big-endian for Motorola (so both are contiguous bit ranges);
* ``length`` in bits, ``scale`` and ``offset`` (physical = raw · scale + offset);
* ``row`` and ``col``: where the physical value goes in the caller's value matrix.

Semantics follow cantools exactly: scaling applies to float signals too, encoding rounds
half to even (Python's ``round``), and values beyond an integer signal's raw range saturate
(cantools would raise; a corrector must not), counted by the encoder.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

KIND_UINT, KIND_INT, KIND_F32, KIND_F64 = 0, 1, 2, 3
INTEL, MOTOROLA = 0, 1

SIG_DTYPE = np.dtype([("kind", np.int64), ("order", np.int64), ("pos", np.int64),
                      ("length", np.int64), ("scale", np.float64), ("offset", np.float64),
                      ("row", np.int64), ("col", np.int64), ("lo", np.float64),
                      ("hi", np.float64)])


def raw_range(kind: int, length: int) -> tuple[float, float]:
    """Smallest and largest raw integer as floats that convert back exactly (64-bit safe)."""
    if kind == KIND_INT:
        lo, hi = -(2 ** (length - 1)), 2 ** (length - 1) - 1
    elif kind == KIND_UINT:
        lo, hi = 0, 2 ** length - 1
    else:
        return -np.inf, np.inf
    fhi = float(hi)
    while int(fhi) > hi:  # 2**63 - 1 and 2**64 - 1 round up as floats
        fhi = float(np.nextafter(fhi, 0.0))
    return float(lo), fhi


@dataclass(frozen=True)
class SignalRef:
    """One DBC signal and where its value belongs (row, col)."""

    name: str
    row: int
    col: int


def compile_signals(message, refs: list[SignalRef]) -> np.ndarray:
    """Descriptor table (structured array) for ``refs`` of a cantools ``Message``."""
    table = np.zeros(len(refs), dtype=SIG_DTYPE)
    length_bytes = message.length
    for n, ref in enumerate(refs):
        sig = message.get_signal_by_name(ref.name)
        if sig.is_float:
            if sig.length not in (32, 64):
                raise ValueError(f"{message.name}.{sig.name}: float signals must be 32 or 64 "
                                 f"bits, not {sig.length}")
            kind = KIND_F32 if sig.length == 32 else KIND_F64
        else:
            kind = KIND_INT if sig.is_signed else KIND_UINT
        if sig.length < 1 or sig.length > 64:
            raise ValueError(f"{message.name}.{sig.name}: length {sig.length} not in 1..64")
        if sig.byte_order == "little_endian":
            order, pos = INTEL, sig.start
        else:  # DBC start bit = MSB, sawtooth numbering (byte * 8 + bit, bit 0 = LSB)
            msb = (length_bytes - 1 - sig.start // 8) * 8 + sig.start % 8
            order, pos = MOTOROLA, msb - sig.length + 1
        if pos < 0 or pos + sig.length > 8 * length_bytes:
            raise ValueError(f"{message.name}.{sig.name}: does not fit in "
                             f"{length_bytes} bytes")
        table[n] = (kind, order, pos, sig.length, float(sig.scale), float(sig.offset),
                    ref.row, ref.col, *raw_range(kind, sig.length))
    return table


@nb.njit(cache=True, inline="always")
def _byte_base(i, nbytes, order):
    """Bit number (in the frame-as-integer numbering) of byte ``i``'s least significant bit."""
    return 8 * i if order == INTEL else 8 * (nbytes - 1 - i)


@nb.njit(cache=True, inline="always")
def _window(nbytes, order, pos, length):
    """First and last byte index a signal touches."""
    top = pos + length - 1
    if order == INTEL:
        return pos // 8, top // 8
    return nbytes - 1 - top // 8, nbytes - 1 - pos // 8


@nb.njit(cache=True, inline="always")
def _span(i, nbytes, order, pos, length):
    """For byte ``i`` of a signal's window: its LSB bit number, the lowest signal bit in it
    and the mask of the signal's bits there (shifted down to bit 0)."""
    base = _byte_base(i, nbytes, order)
    lo = max(pos, base)
    width = min(pos + length - 1, base + 7) - lo + 1
    return base, lo, (np.uint64(1) << np.uint64(width)) - np.uint64(1)


@nb.njit(cache=True)
def _extract(payload, nbytes, order, pos, length):  # pragma: no cover - compiled
    """The raw bits of one signal as uint64."""
    raw = np.uint64(0)
    if (pos | length) & 7 == 0:  # byte-aligned whole bytes: fold them directly
        nb_ = length >> 3
        if order == INTEL:
            first = pos >> 3
            for i in range(nb_ - 1, -1, -1):
                raw = (raw << np.uint64(8)) | np.uint64(payload[first + i])
        else:
            first = nbytes - 1 - ((pos + length - 1) >> 3)
            for i in range(nb_):
                raw = (raw << np.uint64(8)) | np.uint64(payload[first + i])
        return raw
    first, last = _window(nbytes, order, pos, length)
    for i in range(first, last + 1):
        base, lo, m = _span(i, nbytes, order, pos, length)
        raw |= ((np.uint64(payload[i]) >> np.uint64(lo - base)) & m) << np.uint64(lo - pos)
    return raw


@nb.njit(cache=True)
def _insert(payload, nbytes, order, pos, length, raw):  # pragma: no cover - compiled
    if (pos | length) & 7 == 0:  # byte-aligned whole bytes (payload zeroed): store them
        nb_ = length >> 3
        if order == INTEL:
            first = pos >> 3
            for i in range(nb_):
                payload[first + i] = np.uint8((raw >> np.uint64(8 * i)) & np.uint64(0xFF))
        else:
            first = nbytes - 1 - ((pos + length - 1) >> 3)
            for i in range(nb_):
                payload[first + i] = np.uint8(
                    (raw >> np.uint64(8 * (nb_ - 1 - i))) & np.uint64(0xFF))
        return
    first, last = _window(nbytes, order, pos, length)
    for i in range(first, last + 1):
        base, lo, m = _span(i, nbytes, order, pos, length)
        chunk = (raw >> np.uint64(lo - pos)) & m
        keep = np.uint64(payload[i]) & ~(m << np.uint64(lo - base)) & np.uint64(0xFF)
        payload[i] = np.uint8(keep | (chunk << np.uint64(lo - base)))


@nb.njit(cache=True, inline="always")
def _aligned_intel(pos, length):
    """The signal is whole bytes at a byte boundary, little-endian: stored as plain bytes."""
    return (pos | length) & 7 == 0


@nb.njit(cache=True, nogil=True)
def decode(payloads, nframes, nbytes, sigs, bits, out):  # pragma: no cover - compiled
    """Decode ``nframes`` frames (rows of ``payloads``, uint8) of one message in one call.

    Signal ``s`` of frame ``f`` goes to ``out[f · M + s.row, s.col]`` where M is the number
    of samples packed per frame (``out.shape[0] // payloads.shape[0]``).  ``bits`` is a
    uint64 scratch array of 1 element (its views reinterpret float bits).  A signal with
    scale 1 and offset 0 is taken as it is (cantools' identity conversion: -0.0 stays -0.0).
    """
    f64 = bits.view(np.float64)
    u32 = bits.view(np.uint32)
    f32 = u32.view(np.float32)
    per = out.shape[0] // payloads.shape[0]
    for f in range(nframes):
        payload = payloads[f]
        for n in range(sigs.shape[0]):
            s = sigs[n]
            if s.order == INTEL and _aligned_intel(s.pos, s.length):
                first = s.pos >> 3
                raw = np.uint64(0)
                for i in range((s.length >> 3) - 1, -1, -1):
                    raw = (raw << np.uint64(8)) | np.uint64(payload[first + i])
            else:
                raw = _extract(payload, nbytes, s.order, s.pos, s.length)
            if s.kind == KIND_UINT:
                v = np.float64(raw)
            elif s.kind == KIND_INT:
                if s.length < 64 and (raw >> np.uint64(s.length - 1)) & np.uint64(1):
                    v = np.float64(np.int64(raw) - (np.int64(1) << np.int64(s.length)))
                else:
                    v = np.float64(np.int64(raw))
            elif s.kind == KIND_F32:
                u32[0] = np.uint32(raw)  # same-width store and load: no forwarding stall
                v = np.float64(f32[0])
            else:
                bits[0] = raw
                v = f64[0]
            if s.scale != 1.0 or s.offset != 0.0:
                v = v * s.scale + s.offset
            out[f * per + s.row, s.col] = v


@nb.njit(cache=True, nogil=True)
def decode_sample(payloads, nbytes, sigs, bits, values, seq_col, expect, scale, row, accel,
                  angles):  # pragma: no cover - compiled
    """Decode frame 0 of ``payloads`` (a layout carrying one whole sample: value columns
    3K accelerations, roll, pitch, yaw, then the counter at ``seq_col``) and, if its raw
    counter equals ``expect``, write the sample into block row ``row``: ``accel[row]``
    (K, 3) as decoded, ``angles[row]`` times ``scale`` (radians).  True when written; the
    decoded values stay in ``values[0]`` either way."""
    decode(payloads, 1, nbytes, sigs, bits, values)
    v = values[0]
    if v[seq_col] != expect:
        return False
    k = accel.shape[1]
    for m in range(k):
        for a in range(3):
            accel[row, m, a] = v[3 * m + a]
    for a in range(3):
        angles[row, a] = v[3 * k + a] * scale
    return True


@nb.njit(cache=True, nogil=True)
def encode(values, nframes, sigs, nbytes, bits, payloads):  # pragma: no cover - compiled
    """Encode ``nframes`` frames of one message from ``values`` (rows f · M + row, as in
    ``decode``) into the rows of ``payloads`` (uint8, zeroed first).

    Integer signals round half to even and saturate at their raw range (NaN encodes as 0);
    returns the number of values that saturated or were NaN.
    """
    f64 = bits.view(np.float64)
    u32 = bits.view(np.uint32)
    f32 = u32.view(np.float32)
    per = values.shape[0] // payloads.shape[0]
    clipped = 0
    for f in range(nframes):
        payload = payloads[f]
        payload[:] = 0
        for n in range(sigs.shape[0]):
            s = sigs[n]
            x = values[f * per + s.row, s.col]
            if s.scale != 1.0 or s.offset != 0.0:  # (x - 0) / 1 is x: skip the division
                x = (x - s.offset) / s.scale
            if s.kind == KIND_F32:
                f32[0] = np.float32(x)  # same-width store and load: no forwarding stall
                raw = np.uint64(u32[0])
            elif s.kind == KIND_F64:
                f64[0] = x
                raw = bits[0]
            else:
                if not np.isfinite(x):
                    r = 0.0
                    clipped += 1
                else:
                    r = np.rint(x)
                    if r < s.lo:
                        r = s.lo
                        clipped += 1
                    elif r > s.hi:
                        r = s.hi
                        clipped += 1
                # signed: two's complement of the int64, masked to the signal's length below
                raw = np.uint64(r) if s.kind == KIND_UINT else np.uint64(np.int64(r))
                if s.length < 64:
                    raw &= (np.uint64(1) << np.uint64(s.length)) - np.uint64(1)
            if s.order == INTEL and _aligned_intel(s.pos, s.length):
                first = s.pos >> 3
                for i in range(s.length >> 3):
                    payload[first + i] = np.uint8((raw >> np.uint64(8 * i)) & np.uint64(0xFF))
            else:
                _insert(payload, nbytes, s.order, s.pos, s.length, raw)
    return clipped


@nb.njit(cache=True, nogil=True)
def unrepresentable(values, nframes, per, sigs, status_col, n, sat,
                    counts):  # pragma: no cover - compiled
    """The samples of a block (value-matrix rows ``f · per + row``, as ``encode`` reads
    them; rows past ``n - 1`` repeat sample ``n - 1``) whose value in an integer signal of
    this layout ``encode`` does not write as it is: beyond the raw range (clipped;
    ``counts[0]``) or not a number (written as 0; ``counts[1]``): ``sat[sample] = 1``.
    The status signals (column ``status_col``) are not values.  Counts samples below
    ``n`` only (the repeats are not samples)."""
    for f in range(nframes):
        for j in range(sigs.shape[0]):
            s = sigs[j]
            if s.col == status_col or s.kind == KIND_F32 or s.kind == KIND_F64:
                continue
            r = f * per + s.row
            x = values[r, s.col]
            if s.scale != 1.0 or s.offset != 0.0:  # as encode computes it
                x = (x - s.offset) / s.scale
            if not np.isfinite(x):
                which = 1
            else:
                q = np.rint(x)
                if s.lo <= q <= s.hi:
                    continue
                which = 0
            sample = min(r, n - 1)
            sat[sample] = 1
            if r < n:
                counts[which] += 1


@nb.njit(cache=True, nogil=True)
def flag_status(values, rows, status_col, n, sat, flag):  # pragma: no cover - compiled
    """OR ``flag`` into the status column of the value-matrix rows ``0 .. rows - 1``
    whose sample (row ``r`` is sample ``min(r, n - 1)``, as ``stage_block`` fills them)
    ``sat`` marks."""
    for r in range(rows):
        if sat[min(r, n - 1)]:
            values[r, status_col] = np.float64(np.int64(values[r, status_col]) | flag)


@nb.njit(cache=True, nogil=True)
def stage_block(world, seq, status, n, mod, rows, values):  # pragma: no cover - compiled
    """Fill the value matrix of an output layout from a block, for ``encode``.

    ``world`` (N, 3K), ``seq`` (N,) int64, ``status`` (N,): columns 0..3K-1 get the world
    vectors, ``3K + 3`` the counter ``seq mod mod``, ``3K + 5`` the status (the layout's
    columns, ``quatd.drivers.can.layout.columns``; ``mod`` 0: no wrap).  Rows
    ``n .. rows-1`` (the unused samples of a short block's last frame) repeat sample ``n - 1``.
    """
    k3 = world.shape[1]
    for r in range(rows):
        s = min(r, n - 1)
        for c in range(k3):
            values[r, c] = world[s, c]
        values[r, k3 + 3] = seq[s] % mod if mod > 0 else seq[s]
        values[r, k3 + 5] = status[s]


@nb.njit(cache=True, nogil=True)
def gather(src, cols, dst, n, rows, values):  # pragma: no cover - compiled
    """``values[r, dst[j]] = src[s, cols[j]]`` for rows ``r < rows`` (``s = min(r, n - 1)``:
    the unused samples of a short block's last frame repeat sample ``n - 1``): one channel's
    elements (``src``, the block's channel as (N, width)) into an output layout's value
    matrix, for channels other than world / seq / status (``stage_block``)."""
    for r in range(rows):
        s = min(r, n - 1)
        for j in range(cols.shape[0]):
            values[r, dst[j]] = src[s, cols[j]]


@nb.njit(cache=True, nogil=True)
def stage_and_encode(world, seq, status, n, mod, nframes, values, sigs, nbytes, bits,
                     payloads):  # pragma: no cover - compiled
    """``stage_block`` then ``encode`` of ``nframes`` frames in one call (the CAN sink's
    per-block work: one dispatch instead of two).  Returns ``encode``'s clipped count."""
    per = values.shape[0] // payloads.shape[0]
    stage_block(world, seq, status, n, mod, nframes * per, values)
    return encode(values, nframes, sigs, nbytes, bits, payloads)


def warm() -> None:
    """Compile decode / encode for the signatures the CAN driver uses."""
    sigs = np.zeros(1, dtype=SIG_DTYPE)
    sigs[0] = (KIND_UINT, INTEL, 0, 8, 1.0, 0.0, 0, 0, 0.0, 255.0)
    bits = np.zeros(1, dtype=np.uint64)
    vals = np.zeros((1, 1))
    buf = np.zeros((1, 8), dtype=np.uint8)
    decode(buf, 1, 8, sigs, bits, vals)
    encode(vals, 1, sigs, 8, bits, buf)
