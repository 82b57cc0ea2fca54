"""The compiled DBC codec equals cantools, bit for bit, for every signal kind."""

from __future__ import annotations

import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from quatd.drivers.can import codec as cc

ORDERS = ["little_endian", "big_endian"]


def sawtooth_start(pos_be: int, length: int, nbytes: int) -> int:
    """DBC (MSB, sawtooth) start bit of a Motorola signal whose LSB is at ``pos_be``."""
    msb = pos_be + length - 1
    byte = nbytes - 1 - msb // 8
    return byte * 8 + msb % 8


@st.composite
def layouts(draw, aligned: bool = False):
    """A message of 8, 32 or 64 bytes holding non-overlapping random signals (whole bytes
    at byte boundaries with ``aligned``: the codec's direct byte path)."""
    nbytes = draw(st.sampled_from([8, 32, 64]))
    used = np.zeros(8 * nbytes, dtype=bool)
    sigs = []
    for n in range(draw(st.integers(1, 8))):
        kind = draw(st.sampled_from(["uint", "int", "f32", "f64"]))
        length = {"f32": 32, "f64": 64}.get(kind) or (
            8 * draw(st.integers(1, 8)) if aligned else draw(st.integers(1, 64)))
        order = draw(st.sampled_from(ORDERS))
        pos = (8 * draw(st.integers(0, nbytes - length // 8)) if aligned
               else draw(st.integers(0, 8 * nbytes - length)))
        bits = np.arange(pos, pos + length)
        if order == "big_endian":  # frame-as-big-endian-integer numbering → byte*8 + bit
            bits = (nbytes - 1 - bits // 8) * 8 + bits % 8
        if used[bits].any():
            continue
        used[bits] = True
        scale = draw(st.sampled_from([1.0, 0.5, 0.001, 1e-4, 3.0]))
        offset = draw(st.sampled_from([0.0, -10.0, 2.5]))
        start = pos if order == "little_endian" else sawtooth_start(pos, length, nbytes)
        sigs.append((f"S{n}", kind, length, order, start, scale, offset))
    return nbytes, sigs


def dbc_text(nbytes: int, sigs: list) -> str:
    lines = ['VERSION ""', "", "NS_ :", "", "BS_:", "", "BU_: CTRL", "",
             f"BO_ 291 MSG: {nbytes} CTRL"]
    vt = []
    for name, kind, length, order, start, scale, offset in sigs:
        bo = "1" if order == "little_endian" else "0"
        sign = "-" if kind in ("int", "f32", "f64") else "+"
        lines.append(f' SG_ {name} : {start}|{length}@{bo}{sign} ({scale!r},{offset!r}) '
                     f'[0|0] "" Vector__XXX')
        if kind in ("f32", "f64"):
            vt.append(f"SIG_VALTYPE_ 291 {name} : {1 if kind == 'f32' else 2};")
    return "\n".join([*lines, "", *vt, ""])


def compiled(nbytes, sigs):
    db = cantools.database.load_string(dbc_text(nbytes, sigs), "dbc", strict=False)
    msg = db.get_message_by_name("MSG")
    refs = [cc.SignalRef(s[0], 0, n) for n, s in enumerate(sigs)]
    return msg, cc.compile_signals(msg, refs)


@settings(max_examples=150, deadline=None)
@given(st.booleans().flatmap(layouts), st.binary(min_size=64, max_size=64))
def test_decode_equals_cantools(layout, payload):
    nbytes, sigs = layout
    msg, table = compiled(nbytes, sigs)
    data = payload[:nbytes]
    ref = msg.decode(data, decode_choices=False, scaling=True)
    out = np.zeros((1, len(sigs)))
    cc.decode(np.frombuffer(data, np.uint8).reshape(1, -1), 1, nbytes, table,
              np.zeros(1, np.uint64), out)
    for n, s in enumerate(sigs):
        want = float(ref[s[0]])
        got = out[0, n]
        if np.isnan(want):
            assert np.isnan(got)
        else:
            assert got == want or abs(got - want) <= 1e-9 * max(1.0, abs(want)), s


@settings(max_examples=40, deadline=None)
@given(layouts(), st.lists(st.binary(min_size=64, max_size=64), min_size=2, max_size=9))
def test_batch_decode_equals_frame_by_frame(layout, payloads):
    """Decoding F frames in one call equals F single-frame decodes (packed rows included)."""
    nbytes, sigs = layout
    _, table = compiled(nbytes, sigs)
    batch = np.frombuffer(b"".join(p[:nbytes] for p in payloads), np.uint8).reshape(
        len(payloads), nbytes)
    bits = np.zeros(1, np.uint64)
    out = np.zeros((len(payloads), len(sigs)))
    cc.decode(batch, len(payloads), nbytes, table, bits, out)
    for f in range(len(payloads)):
        one = np.zeros((1, len(sigs)))
        cc.decode(batch[f:f + 1], 1, nbytes, table, bits, one)
        np.testing.assert_array_equal(one[0], out[f])


@settings(max_examples=150, deadline=None)
@given(st.booleans().flatmap(layouts), st.data())
def test_encode_equals_cantools(layout, data):
    nbytes, sigs = layout
    msg, table = compiled(nbytes, sigs)
    values = {}
    for name, kind, length, _, _, scale, offset in sigs:
        if kind in ("f32", "f64"):
            raw = data.draw(st.floats(-1e6, 1e6, width=32 if kind == "f32" else 64))
        else:
            lo, hi = cc.raw_range(cc.KIND_INT if kind == "int" else cc.KIND_UINT, length)
            raw = data.draw(st.integers(int(lo), int(hi)))
        values[name] = raw * scale + offset
    ref = msg.encode(values, scaling=True, padding=False, strict=False)
    buf = np.zeros((1, nbytes), dtype=np.uint8)
    vals = np.array([[values[s[0]] for s in sigs]])
    clipped = cc.encode(vals, 1, table, nbytes, np.zeros(1, np.uint64), buf)
    assert buf.tobytes() == ref
    assert clipped == 0


def test_motorola_example_by_hand():
    """12-bit signed Motorola at start bit 7 and 10-bit Intel at 20: -5 and 1000."""
    msg, table = compiled(8, [("A", "int", 12, "big_endian", 7, 1.0, 0.0),
                              ("B", "uint", 10, "little_endian", 20, 1.0, 0.0)])
    buf = np.zeros((1, 8), dtype=np.uint8)
    cc.encode(np.array([[-5.0, 1000.0]]), 1, table, 8, np.zeros(1, np.uint64), buf)
    assert buf.tobytes().hex() == "ffb0803e00000000"
    assert msg.decode(buf.tobytes()) == {"A": -5, "B": 1000}


def test_saturation_and_nan_are_counted():
    _, table = compiled(8, [("A", "int", 8, "little_endian", 0, 0.1, 0.0),
                            ("B", "uint", 8, "little_endian", 8, 1.0, 0.0)])
    buf = np.zeros((1, 8), dtype=np.uint8)
    n = cc.encode(np.array([[100.0, np.nan]]), 1, table, 8, np.zeros(1, np.uint64), buf)
    assert n == 2 and buf[0, 0] == 127 and buf[0, 1] == 0


def test_signal_that_does_not_fit_is_refused():
    db = cantools.database.load_string(dbc_text(8, [("A", "uint", 8, "little_endian", 0,
                                                     1.0, 0.0)]), "dbc", strict=False)
    msg = db.get_message_by_name("MSG")
    with pytest.raises(KeyError):
        cc.compile_signals(msg, [cc.SignalRef("NOPE", 0, 0)])


@pytest.mark.parametrize("kind", ["f32", "f64"])
@pytest.mark.parametrize("order", ORDERS)
def test_unscaled_floats_keep_their_sign_of_zero_like_cantools(kind, order):
    """Scale 1 and offset 0 is cantools' identity conversion: -0.0 decodes as -0.0 (scaling
    it, -0.0 · 1 + 0 would give +0.0) and encodes back to the same bytes."""
    length = 32 if kind == "f32" else 64
    start = 0 if order == "little_endian" else sawtooth_start(0, length, 8)
    msg, table = compiled(8, [("A", kind, length, order, start, 1.0, 0.0)])
    data = msg.encode({"A": -0.0}, scaling=True, padding=False, strict=False)
    want = msg.decode(data, decode_choices=False)["A"]
    out = np.zeros((1, 1))
    cc.decode(np.frombuffer(data, np.uint8).reshape(1, -1), 1, 8, table,
              np.zeros(1, np.uint64), out)
    assert out[0, 0] == 0.0 and np.signbit(out[0, 0]) and np.signbit(want)
    buf = np.zeros((1, 8), dtype=np.uint8)
    cc.encode(out, 1, table, 8, np.zeros(1, np.uint64), buf)
    assert buf.tobytes() == data
