"""The CAN source's compiled path: what one wake receives, decoded and sequenced in one call.

On udp_multicast with ``recvmmsg`` (``quatd.wire.mmsg``) the datagrams a wake receives stay
in the receiver's buffers, and one compiled call per wake does what the general path does
in Python per frame: recognise each datagram as the input message's python-can frame (its
bytes outside the timestamp and the payload equal to a layout learned from a frame the
general path parsed, ``mcast._Template``), copy its payload, decode the batch
(``codec.decode``) and check that the counters continue the sequence.  Then one call hands
the batch to the assembler (``Readings.samples``), or, for the frame that completes a
block, the sample is written straight into the block's row (``codec.decode_sample``,
``Readings.commit_in_order``): no Python per frame.

It covers the in-order case of one whole-sample input message with its counter and the
time from the counter.  Anything else in a wake's datagrams — another id, an error frame,
another layout of the datagram, a counter out of sequence, a gap — and the wake's
datagrams all go the general path instead (``CanSource``'s ``_take`` / ``_finish``),
counted as ``fallback_reads``: never a different result, only a slower one.
``fast_frames`` counts what this path took.  Tested against the general path
(``tests/test_can_fastpath.py``): the same blocks, bit for bit.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from quatd.drivers.can import codec as cc
from quatd.drivers.can.layout import Layout


@nb.njit(cache=True, nogil=True)
def _matches(data, headers, length_at, i, tmpl, mask):  # pragma: no cover - compiled
    """Datagram ``i`` (length in its header) has the template's length and its bytes
    wherever ``mask`` is set."""
    h = headers[i]
    length = (np.uint32(h[length_at]) | (np.uint32(h[length_at + 1]) << np.uint32(8))
              | (np.uint32(h[length_at + 2]) << np.uint32(16))
              | (np.uint32(h[length_at + 3]) << np.uint32(24)))
    n = tmpl.shape[0]
    if length != n:
        return False
    d = data[i]
    for j in range(n):  # noqa: SIM110 - compiled: a plain loop
        if mask[j] and d[j] != tmpl[j]:
            return False
    return True


@nb.njit(cache=True, nogil=True)
def take_batch(data, headers, length_at, n, tmpl, mask, payload_at, payloads, nbytes, sigs,
               bits, values, seq_col, mod, last_raw, first_seq, period, seq_out,
               t_out):  # pragma: no cover - compiled
    """Datagrams ``0 .. n-1`` of a ``recvmmsg`` batch (rows of ``data``) as ``n`` samples:
    each must match the template, its payload (``nbytes`` from ``payload_at``) is copied to
    ``payloads`` and the batch decoded into ``values``; their raw counters must continue
    from ``last_raw`` (mod ``mod``).  Then ``seq_out[i] = first_seq + i`` and ``t_out[i] =
    seq_out[i] · period``.  Returns ``n``, or -1 (nothing usable: the general path) if any
    datagram does not match or a counter is out of sequence."""
    if n > payloads.shape[0] or n > values.shape[0] or n > seq_out.shape[0]:
        return -1
    for i in range(n):
        if not _matches(data, headers, length_at, i, tmpl, mask):
            return -1
        d = data[i]
        p = payloads[i]
        for j in range(nbytes):
            p[j] = d[payload_at + j]
    cc.decode(payloads, n, nbytes, sigs, bits, values)
    for i in range(n):
        want = (last_raw + 1 + i) % mod
        if values[i, seq_col] != np.float64(want):
            return -1
        s = first_seq + i
        seq_out[i] = s
        t_out[i] = s * period
    return n


@nb.njit(cache=True, nogil=True)
def take_one(data, headers, length_at, tmpl, mask, payload_at, payloads, nbytes, sigs, bits,
             values, seq_col, expect, scale, row, accel, angles):  # pragma: no cover
    """Datagram 0 of a batch as the next sample in sequence, written into block row
    ``row`` (``codec.decode_sample``: raw counter ``expect``, angles times ``scale``).
    True when written; False (nothing written) when it does not match the template or its
    counter is another."""
    if not _matches(data, headers, length_at, 0, tmpl, mask):
        return False
    d = data[0]
    p = payloads[0]
    for j in range(nbytes):
        p[j] = d[payload_at + j]
    return cc.decode_sample(payloads, nbytes, sigs, bits, values, seq_col, expect, scale, row,
                            accel, angles)


class InOrder:
    """The compiled path's state for one input layout on one receiver: the datagram
    template (None until a frame of the layout was parsed by the general path)."""

    def __init__(self, lay: Layout, capacity: int) -> None:
        self.lay = lay
        self.tmpl: np.ndarray | None = None
        self.mask: np.ndarray | None = None
        self.payload_at = 0
        self.seq = np.zeros(capacity, dtype=np.int64)
        self.t = np.zeros(capacity)

    def arm(self, templates: dict) -> bool:
        """Take the layout of a datagram of this message the reader learned (``mcast``'s
        ``_templates``); True once armed."""
        if self.tmpl is not None:
            return True
        lay = self.lay
        for ts in templates.values():
            for t in ts:
                if (t.fid == lay.frame_id and t.ext == lay.extended and not t.err
                        and t.payload_end - t.payload_at >= lay.length):
                    size = len(t.head) + 8 + len(t.middle) + (t.payload_end - t.payload_at) + (
                        len(t.tail))
                    tmpl = np.zeros(size, dtype=np.uint8)
                    mask = np.ones(size, dtype=np.uint8)
                    tmpl[:t.ts_at] = np.frombuffer(t.head, np.uint8)
                    tmpl[t.ts_end:t.payload_at] = np.frombuffer(t.middle, np.uint8)
                    tmpl[t.payload_end:] = np.frombuffer(t.tail, np.uint8)
                    mask[t.ts_at:t.ts_end] = 0
                    mask[t.payload_at:t.payload_end] = 0
                    self.tmpl, self.mask, self.payload_at = tmpl, mask, t.payload_at
                    return True
        return False
