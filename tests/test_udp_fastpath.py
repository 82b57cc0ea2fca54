"""The UDP source's compiled in-order path (``reader.read_block_into`` and
``commit_rows_in_order``) against the general path: two pipelines handed the same
datagrams — in order, a duplicate, a gap, reordering, a datagram across a block's end, a
NaN time, another table, garbage — publish the same blocks bit for bit, with the same
counters."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from quatd.stream.block import Block
from quatd.stream.config import validate
from quatd.stream.pipeline import Pipeline
from quatd.wire.schema import Encoder


def _pipeline(block: int, angle_units: str, dtype: str) -> Pipeline:
    cfg, opts = validate({"table": {"id": "t", "sensors": 4, "sample_rate_hz": 4096.0,
                                    "block_size": block, "units": "g",
                                    "angle_units": angle_units, "dtype": dtype},
                          "source": [{"driver": "udp", "address": "127.0.0.1:0"}],
                          "sink": [{"driver": "memory"}]})
    return Pipeline.from_config(cfg, opts)


def _datagrams(block: int, angle_units: str, wire_dtype: str) -> list[bytes]:
    rng = np.random.default_rng(block)
    enc = {tid: Encoder(tid, 4096.0, "xyz", "g", 4, wire_dtype, frame="body",
                        with_angles=True) for tid in ("hil", "other")}

    def dgram(seqs, table="hil", nan_at=None):
        b = Block(len(seqs), 4, wire_dtype)
        b.n = len(seqs)
        b.seq[:] = seqs
        b.t[:] = np.asarray(seqs) / 4096
        if nan_at is not None:
            b.t[nan_at] = np.nan
        b.accel[:] = rng.normal(size=(len(seqs), 4, 3))
        b.angles[:] = rng.uniform(-20 if angle_units == "deg" else -0.3,
                                  20 if angle_units == "deg" else 0.3, (len(seqs), 3))
        return enc[table].encode(b)

    out = []
    s = 100
    for _ in range(6):  # in order, a datagram a block
        out.append(dgram(range(s, s + block)))
        s += block
    out.append(dgram(range(s - block, s)))  # a duplicate
    s += block  # a gap of a block
    out += [dgram(range(s + block, s + 2 * block)), dgram(range(s, s + block))]  # reordered
    s += 2 * block
    out.append(dgram(range(s, s + block + 3)))  # across a block's end
    s += block + 3
    out.append(dgram(range(s, s + block - 3 if block > 3 else s + 1)))
    s += block - 3 if block > 3 else 1
    out.append(dgram(range(s, s + block), nan_at=block // 2))  # a NaN time
    s += block
    out.append(dgram(range(s, s + block), table="other"))
    out.append(b"\xc1garbage")
    for _ in range(4):
        out.append(dgram(range(s, s + block)))
        s += block
    return out


def _settle(p: Pipeline, want: int) -> None:
    deadline = time.monotonic() + 5
    src = p.sources[0]
    while src.counters.get("datagrams", 0) < want and time.monotonic() < deadline:
        p.step(0.02)
    p.step(0.0)


@pytest.mark.parametrize(("block", "angle_units", "dtype", "wire_dtype"),
                         [(8, "deg", "float64", "float64"), (1, "rad", "float32", "float32"),
                          (5, "deg", "float32", "float64")])
def test_compiled_path_publishes_what_the_general_path_publishes(block, angle_units, dtype,
                                                                 wire_dtype):
    fast = _pipeline(block, angle_units, dtype)
    general = _pipeline(block, angle_units, dtype)
    fast.open()
    general.open()
    general.sources[0]._direct = False  # the general path only
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        to = [(p, tuple(p.sources[0].sock.getsockname())) for p in (fast, general)]
        for i, d in enumerate(_datagrams(block, angle_units, wire_dtype)):
            for p, addr in to:
                tx.sendto(d, addr)
                _settle(p, i + 1)
        for p in (fast, general):
            p.flush()
        a, b = fast.sinks[0].arrays(), general.sinks[0].arrays()
        assert len(a["seq"]) > 8 * block
        for name in a:
            if name != "recv_ns":  # when each was read: this process's clock
                np.testing.assert_array_equal(a[name], b[name], err_msg=name)
        assert fast.counters.as_dict() == general.counters.as_dict()
        sa, sb = dict(fast.sources[0].counters), dict(general.sources[0].counters)
        assert sa.pop("fast_datagrams") >= 8
        assert sa.pop("fallback_reads") >= 3  # the duplicate, the reordering, the NaN time
        assert "fast_datagrams" not in sb
        assert sa == sb
    finally:
        fast.close()
        general.close()
        tx.close()
