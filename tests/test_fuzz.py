"""Bounded fuzzing of every decoder and of the assembler: whatever arrives, the only outcome
is a counted, typed rejection — never an exception escaping, never unflagged output."""

from __future__ import annotations

import contextlib

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from quatd.drivers.can import codec as cc
from quatd.drivers.modbus import registers as mr

from quatd.stream.block import Block
from quatd.stream.config import ConfigError, validate
from quatd.stream.status import Status
from quatd.wire import schema as wire
from quatd.wire.reader import BodyBlockReader
from tests.helpers import sim_pipeline
from tests.test_can_codec import compiled
from tests.test_wire_reader import fast, oracle, same

FUZZ = settings(max_examples=300, deadline=None,
                suppress_health_check=[HealthCheck.too_slow])


def _valid_datagram() -> bytes:
    b = Block(4, 2)
    b.n = 4
    return wire.encode(b, "t1", 4096.0, "xyz", "g", frame="body", with_angles=True)


_READER = BodyBlockReader(2, 64, "g", 4096.0)
_READER.expect_table("t1")  # what ``oracle`` takes


def _compiled_reader_agrees(datagram: bytes) -> None:
    """The UDP source's compiled reader takes nothing msgpack refuses, and reads what it
    takes as msgpack does (``tests/test_wire_reader.py``)."""
    got = fast(_READER, datagram)
    if got is not None:
        want = oracle(datagram, sensors=2)
        assert want is not None and same(got, want)


@FUZZ
@given(st.binary(max_size=600))
def test_wire_decode_random_bytes(data):
    _compiled_reader_agrees(data)
    try:
        m = wire.decode(data)
    except wire.WireError:
        return
    assert m.data.shape[2] == 3  # anything accepted is a well-formed block


@FUZZ
@given(st.data())
def test_wire_decode_mutated_datagrams(data):
    d = bytearray(_valid_datagram())
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(d) - 1))
        d[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(d)))
    _compiled_reader_agrees(bytes(d[:cut]))
    try:
        m = wire.decode(bytes(d[:cut]))
    except wire.WireError:
        return
    assert m.seq.shape == (m.n,) and m.data.shape == (m.n, m.header["k"], 3)


@FUZZ
@given(st.dictionaries(st.sampled_from(["v", "n", "k", "dtype", "seq", "t", "status",
                                        "data", "angles", "frame"]),
                       st.one_of(st.integers(-5, 70000), st.binary(max_size=64),
                                 st.text(max_size=5), st.none(), st.floats())))
def test_wire_decode_hostile_maps(fields):
    """Only WireError may come out (any other exception fails the test)."""
    datagram = msgpack.packb(fields, use_bin_type=True)
    _compiled_reader_agrees(datagram)
    with contextlib.suppress(wire.WireError):
        wire.decode(datagram)


@FUZZ
@given(st.lists(st.integers(0, 65535), max_size=40),
       st.sampled_from(list(mr.DTYPES)), st.sampled_from(mr.ORDERS))
def test_modbus_register_decode_never_fails_on_whole_values(regs, dtype, order):
    w = mr.words(dtype)
    regs = regs[: len(regs) // w * w]
    out = mr.decode(np.array(regs, dtype=np.uint16), dtype, order, 0.5, 1.0)
    assert out.shape == (len(regs) // w,)


_MSGPACK_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats()
    | st.text(max_size=8) | st.binary(max_size=70),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(
        st.sampled_from(["arbitration_id", "is_extended_id", "is_error_frame", "data",
                         "timestamp", "x"]), inner, max_size=6), max_leaves=12)


@FUZZ
@given(st.one_of(st.binary(max_size=300), _MSGPACK_VALUES.map(msgpack.packb)))
def test_udp_multicast_datagram_parser(data):
    """Random bytes and hostile msgpack maps: a Frame with well-typed fields, or a count."""
    import socket

    from quatd.drivers.can.mcast import FastReader

    counters: dict[str, int] = {}
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        f = FastReader(sock, True, counters)._parse(data, [])
    if f is None:
        assert counters == {"malformed": 1}
    else:
        assert type(f.arbitration_id) is int and 0 <= f.arbitration_id < 1 << 29
        assert type(f.data) is bytes and type(f.is_error_frame) is bool


@FUZZ
@given(st.binary(min_size=64, max_size=64))
def test_can_decoder_random_payloads(payload):
    _, table = compiled(64, [("A", "f32", 32, "little_endian", 0, 1.0, 0.0),
                             ("B", "int", 13, "big_endian", 60, 0.1, -2.0),
                             ("C", "uint", 64, "little_endian", 256, 1.0, 0.0)])
    out = np.zeros((1, 3))
    cc.decode(np.frombuffer(payload, np.uint8).reshape(1, 64), 1, 64, table,
              np.zeros(1, np.uint64), out)  # any bit pattern decodes; NaN is the kernel's job


@FUZZ
@given(st.recursive(st.one_of(st.integers(), st.text(max_size=8), st.floats(),
                              st.booleans()),
                    lambda c: st.lists(c, max_size=3) | st.dictionaries(
                        st.sampled_from(["table", "sensors", "order", "driver", "source",
                                         "sink", "assembler", "block_size", "x"]), c,
                        max_size=4), max_leaves=12))
def test_config_validation_only_raises_config_error(data):
    try:
        validate(data if isinstance(data, dict) else {"table": data})
    except ConfigError as exc:
        assert exc.problems and all(isinstance(p, str) for p in exc.problems)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(["acc", "att", "both"]), st.integers(0, 60),
                          st.one_of(st.floats(-2, 2), st.sampled_from([np.nan, np.inf, -np.inf]))),
                max_size=120))
def test_assembler_random_arrival_sequences(events):
    """Any arrival order, duplicates, gaps, NaN: output seq strictly increasing except at a
    counted resynchronisation (a counter restart), and every non-finite output flagged."""
    p = sim_pipeline(table={"sensors": 2, "block_size": 4}, assembler={"reorder_window": 3})
    a = p.assembler
    for kind, s, v in events:
        if kind in ("acc", "both"):
            a.accel_all(s, s / 1024, np.full((2, 3), v))
        if kind in ("att", "both"):
            a.attitude(s, s / 1024, v * 0.1, 0.0, 0.0)
    p.flush()
    out = p.sinks[0].arrays()
    steps = np.diff(out["seq"])
    assert np.sum(steps <= 0) <= p.counters.resyncs  # a resync starts a new numbering
    bad = ~np.isfinite(out["world"]).all(axis=(1, 2))
    flags = Status.INVALID_INPUT | Status.MISSING_SENSOR
    assert np.all(out["status"][bad] & flags)
