"""Per-field Modbus maps: a PLC's own map served by an independent implementation
(pyModbusTCP's server), the presets putting the same registers on the wire as before, the
codec against pymodbus for every type and order, request planning, the RTU capacity against
hand-worked cases from the serial line specification, the framing against pymodbus' server,
and map errors named by key."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest
from pymodbus.client import ModbusTcpClient
from quatd.drivers.modbus.codec import FieldCodec, RegisterImage
from quatd.drivers.modbus.fields import FieldSpec
from quatd.drivers.modbus.link import Fault, PymodbusLink, TcpLink
from quatd.drivers.modbus.plan import Planner, Request, SerialLine, merge
from quatd.drivers.modbus.server import RegisterServer

from quatd.stream.config import ConfigError, validate
from quatd.stream.pipeline import Pipeline
from tests.conftest import scipy_apply

DT = ModbusTcpClient.DATATYPE
PY_TYPES = {"int16": DT.INT16, "uint16": DT.UINT16, "int32": DT.INT32, "uint32": DT.UINT32,
            "int64": DT.INT64, "uint64": DT.UINT64, "float32": DT.FLOAT32,
            "float64": DT.FLOAT64}


def _swap(regs: list[int]) -> list[int]:
    return [((r >> 8) | (r << 8)) & 0xFFFF for r in regs]


def _pymodbus_regs(value, typ: str, order: str) -> list[int]:
    """The oracle: pymodbus' big-endian (AB / ABCD) or word-swapped (CDAB) registers; the
    byte-swapped orders are those with each register's bytes exchanged."""
    words = "little" if order in ("CDAB", "DCBA") else "big"
    regs = ModbusTcpClient.convert_to_registers(value, PY_TYPES[typ], word_order=words)
    return _swap(regs) if order in ("BA", "BADC", "DCBA") else list(regs)


CASES = [(t, o) for t in ("int16", "uint16") for o in ("AB", "BA")] + [
    (t, o) for t in ("int32", "uint32", "int64", "uint64", "float32", "float64")
    for o in ("ABCD", "CDAB", "BADC", "DCBA")]


@pytest.mark.parametrize(("typ", "order"), CASES)
def test_the_field_codec_equals_pymodbus(typ, order):
    rng = np.random.default_rng(7)
    info = np.iinfo(typ) if typ[0] in "iu" else None
    if info is not None:
        raw = rng.integers(max(info.min, -2**52), min(info.max, 2**52), size=(3, 4))
        values = [int(v) for v in raw.reshape(-1)]
    else:
        values = [float(np.float32(v)) if typ == "float32" else float(v)
                  for v in rng.normal(0, 1e3, 12)]
    w = FieldSpec(quantity="q", address=0, type=typ).words
    fields = [FieldSpec(quantity=f"q{i}", address=5 + i * w, type=typ, order=order)
              for i in range(4)]
    image = RegisterImage([("holding", -1)])
    codec = FieldCodec(fields, 3, 4 * w + 3, image, 3)
    expect = [r for v in values for r in _pymodbus_regs(v, typ, order)]
    vals = np.array(values, dtype=np.float64).reshape(3, 4)
    assert codec.encode(vals, 0, 3, image) == 0
    got = np.concatenate([image.span("holding", -1, 5 + s * (4 * w + 3), 4 * w)
                          for s in range(3)])
    assert got.tolist() == expect
    back = np.zeros((3, 4))
    codec.decode(image, 0, 3, back)
    np.testing.assert_array_equal(back, vals)


def test_integers_saturate_and_nan_is_counted():
    image = RegisterImage([("holding", -1)])
    f = [FieldSpec(quantity="a", address=0, type="int16", scale=0.001)]
    codec = FieldCodec(f, 1, 0, image, 4)
    bad = codec.encode(np.array([[1.0], [100.0], [np.nan], [-40.0]]), 0, 1, image)
    assert bad == 0 and image.flat[0] == 1000
    for v, reg in ((100.0, 32767), (np.nan, 0), (-40.0, 32768)):
        assert codec.encode(np.array([[v]]), 0, 1, image) == 1 and image.flat[0] == reg


def test_requests_merge_within_the_limits_and_the_fill():
    spans = [("holding", -1, 10, 2), ("holding", -1, 12, 2), ("holding", -1, 20, 1),
             ("input", -1, 13, 1), ("holding", 3, 14, 1)]
    assert merge(spans, 125, 0) == (Request("holding", -1, 10, 4), Request(
        "holding", -1, 20, 1), Request("holding", 3, 14, 1), Request("input", -1, 13, 1))
    assert merge(spans, 125, 6)[0] == Request("holding", -1, 10, 11)
    assert merge(spans, 3, 6)[0] == Request("holding", -1, 10, 2)  # a field is never split
    big = [("holding", -1, a, 2) for a in range(0, 400, 2)]
    assert [r.count for r in merge(big, 125, 0)] == [124, 124, 124, 28]
    bits = [("discrete", -1, a, 1) for a in range(2500)]  # 2000 bits a read (FC 2)
    assert [r.count for r in merge(bits, 125, 0)] == [2000, 500]


# --- the RTU line: hand-worked cases of the Modbus serial line specification ------------

def test_the_serial_line_timing_by_hand():
    # 9600 baud 8E1: 11 bits a character = 1.1458 ms; t3.5 = 3.5 characters = 4.0104 ms.
    # A read of 10 registers: request 8 bytes, reply 5 + 20 = 25 → 33 characters
    # = 37.8125 ms, plus two silences = 45.833 ms.
    line = SerialLine(9600, "E", 1)
    assert line.char_s == pytest.approx(11 / 9600)
    assert line.silence_s == pytest.approx(3.5 * 11 / 9600)
    assert line.read_s(10) == pytest.approx(33 * 11 / 9600 + 7 * 11 / 9600)
    # 19200 8N2 is still character-timed (11 bits); 38400 8N1 (10 bits) uses the fixed
    # 1.75 ms: a write of 4 registers is 9 + 8 + 8 = 25 characters = 6.510 ms + 3.5 ms.
    assert SerialLine(19200, "N", 2).silence_s == pytest.approx(3.5 * 11 / 19200)
    assert SerialLine(38400, "N", 1).write_s(4) == pytest.approx(25 * 10 / 38400 + 3.5e-3)
    # the case: 115200 8E1, a 125-register read = 263 characters + 2 × 1.75 ms
    assert SerialLine(115200, "E", 1).read_s(125) == pytest.approx(
        263 * 11 / 115200 + 3.5e-3)
    assert SerialLine(115200, "E", 1, turnaround_s=0.002).read_s(1) == pytest.approx(
        15 * 11 / 115200 + 3.5e-3 + 0.002)
    # bits (§6.1, 6.2): reading 13 discrete inputs at 9600 8E1 is an 8-byte request and a
    # 5 + 2-byte reply (13 bits in 2 bytes) = 15 characters, plus two t3.5
    assert line.bits_s(13) == pytest.approx(15 * 11 / 9600 + 7 * 11 / 9600)
    assert line.requests_s((Request("discrete", -1, 0, 13), Request("holding", -1, 0, 10)),
                           False) == pytest.approx(line.bits_s(13) + line.read_s(10))


def _rtu(rate: float, **extra) -> dict:
    return {"table": {"sensors": 4, "sample_rate_hz": rate, "block_size": 8},
            "source": [{"driver": "modbus", "transport": "rtu",
                        "serial_port": "/dev/ttyUSB9", "parity": "E", **extra}],
            "sink": [{"driver": "memory"}]}


def test_check_config_refuses_what_the_serial_line_cannot_carry():
    with pytest.raises(ConfigError) as ei:
        validate(_rtu(4096.0))
    (msg,) = ei.value.problems
    # 56 samples a poll (64 slots − 8 written ahead) of 30 registers = 1680: 13 reads of
    # 124 (a field is never split) and one of 68, plus the counter (2 registers); each read
    # is 13 + 2n characters of 11 bits at 115200 baud and two 1.75 ms silences
    ch = 11 / 115200
    t = 13 * ((13 + 248) * ch + 3.5e-3) + (13 + 136) * ch + 3.5e-3 + (13 + 4) * ch + 3.5e-3
    assert f"carries at most {56 / t:.0f} samples/s" in msg and "4096 configured" in msg
    assert msg.startswith("source.0: RTU at 115200 baud (8E1)")
    validate(_rtu(140.0))
    validate(_rtu(4096.0, allow_overload=True))


def test_sections_sharing_one_serial_line_are_checked_together():
    """A source and a sink on one RTU port share one line (one master, one request at a
    time): each alone fits at 100 Hz, together they do not."""
    sink = {"driver": "modbus", "transport": "rtu", "serial_port": "/dev/ttyUSB9",
            "parity": "E"}
    data = {**_rtu(100.0), "sink": [sink]}
    with pytest.raises(ConfigError) as ei:
        validate(data)
    (msg,) = ei.value.problems
    # the source's poll as above (56 samples); the sink's block of 8 samples of 26
    # registers (tag, status, 12 float32) is a write of 122 (a field is never split), one
    # of 86 and the counter's of 2: 9 + 2n + 8 characters and two silences each
    ch = 11 / 115200
    src = 13 * ((13 + 248) * ch + 3.5e-3) + (13 + 136) * ch + 3.5e-3 + (13 + 4) * ch + 3.5e-3
    out = sum((17 + 2 * n) * ch + 3.5e-3 for n in (122, 86, 2))
    cap = 1 / (src / 56 + out / 8)
    assert msg.startswith("source.0, sink.0: share the RTU line /dev/ttyUSB9 (115200 baud "
                          f"8E1), which carries at most {cap:.0f} samples/s")
    assert 56 / src > 100 and 8 / out > 100  # each alone would pass
    validate({**_rtu(60.0), "sink": [sink]})
    validate({**_rtu(100.0), "sink": [{**sink, "allow_overload": True}]})
    validate({**_rtu(100.0), "sink": [{**sink, "serial_port": "/dev/ttyUSB8"}]})  # a line each
    with pytest.raises(ConfigError, match="different line settings"):
        validate({**_rtu(60.0), "sink": [{**sink, "baudrate": 230400}]})


# --- the framing against pymodbus' server, and its faults ------------------------------

def test_the_tcp_framing_reads_and_writes_what_pymodbus_serves():
    from quatd.drivers.modbus.controller import ModbusController

    ctl = ModbusController(1, 100.0)  # pymodbus' server
    ctl.open()
    link = TcpLink("127.0.0.1", ctl.port, 1.0)
    try:
        assert link.connect()
        regs = np.arange(1, 124, dtype=np.uint16) * 257
        link.write(1, 100, regs)
        out = np.zeros(125, dtype=np.uint16)
        link.read("holding", 1, 100, 123, out)
        assert out[:123].tolist() == regs.tolist()
        assert ctl.io.read("holding", 100, 123).tolist() == regs.tolist()
        link.read("input", 1, 100, 5, out)  # one block serves both tables there
        assert out[:5].tolist() == regs[:5].tolist()
        with pytest.raises(Fault) as ei:
            link.read("holding", 1, 65530, 20, out)
        assert ei.value.kind == "exceptions" and not ei.value.drop
        link.read("holding", 1, 100, 2, out)  # the connection still works
    finally:
        link.close()
        ctl.close()


def test_the_compiled_framing_speaks_every_function_pyModbusTCP_serves(plc):
    """Functions 1, 2, 3, 4, 15, 16 and 23 in one pipelined batch (pyModbusTCP answers
    every request of a segment), straight from and into one register image, against the
    server's own data bank; the same operations on separate arrays (a private copy)."""
    from quatd.drivers.modbus.codec import RegisterImage
    from quatd.drivers.modbus.link import Batch

    port, bank = plc
    rng = np.random.default_rng(5)
    hold = [int(v) for v in rng.integers(0, 65536, 40)]
    inp = [int(v) for v in rng.integers(0, 65536, 9)]
    di = [bool(b) for b in rng.integers(0, 2, 13)]
    co = [bool(b) for b in rng.integers(0, 2, 11)]
    bank.set_holding_registers(100, hold)
    bank.set_input_registers(50, inp)
    bank.set_discrete_inputs(20, di)
    bank.set_coils(30, co)
    link = TcpLink("127.0.0.1", port, 1.0, depth=4)
    try:
        assert link.connect()
        img = RegisterImage([("holding", -1), ("input", -1), ("discrete", -1),
                             ("coil", -1)])
        w = (np.arange(7, dtype=np.uint16) * 4099) ^ 0xA5A5
        img.span("holding", -1, 500, 7)[:] = w
        bits = np.array([1, 0, 0, 1, 1, 0, 1, 1, 0, 1], dtype=np.uint16)
        img.span("coil", -1, 60, 10)[:] = bits
        ops = [("read", "holding", -1, 100, 40, img.span("holding", -1, 100, 40)),
               ("read", "input", -1, 50, 9, img.span("input", -1, 50, 9)),
               ("read", "discrete", -1, 20, 13, img.span("discrete", -1, 20, 13)),
               ("read", "coil", -1, 30, 11, img.span("coil", -1, 30, 11)),
               ("write", -1, 500, img.span("holding", -1, 500, 7)),
               ("coils", -1, 60, img.span("coil", -1, 60, 10)),
               ("read_write", -1, 100, 3, img.span("holding", -1, 200, 3), 100,
                img.span("holding", -1, 500, 3))]
        b = Batch(ops)
        assert not b.copy  # every array a view of the image: no copy in or out
        link.run(b)
        assert img.span("holding", -1, 100, 40).tolist() == hold
        assert img.span("input", -1, 50, 9).tolist() == inp
        assert img.span("discrete", -1, 20, 13).tolist() == [int(x) for x in di]
        assert img.span("coil", -1, 30, 11).tolist() == [int(x) for x in co]
        assert bank.get_holding_registers(500, 7) == w.tolist()
        assert bank.get_coils(60, 10) == [bool(x) for x in bits]
        # function 23 writes first, then reads: the registers just written come back
        assert bank.get_holding_registers(100, 3) == w[:3].tolist()
        assert img.span("holding", -1, 200, 3).tolist() == w[:3].tolist()
        # the same on separate arrays goes through a private copy, with the same result
        out = np.zeros(40, dtype=np.uint16)
        regs = np.array([9, 8, 7], dtype=np.uint16)
        rw = np.zeros(2, dtype=np.uint16)
        link.run([("read", "holding", 1, 100, 40, out), ("write", 1, 110, regs),
                  ("read_write", 1, 110, 2, rw, 120, regs[:1])])
        assert out.tolist() == w[:3].tolist() + hold[3:]
        assert bank.get_holding_registers(110, 3) == [9, 8, 7] and rw.tolist() == [9, 8]
        assert bank.get_holding_registers(120, 1) == [9]
        with pytest.raises(Fault) as ei:  # an exception reply in a batch: the rest still in
            link.run([("read", "holding", 1, 65530, 20, out), ("read", "input", 1, 50, 2,
                                                               out)])
        assert ei.value.kind == "exceptions" and not ei.value.drop
        assert out[:2].tolist() == inp[:2]
        # the RTU link's path (pymodbus' client, here over TCP) reads the same
        py = PymodbusLink(ModbusTcpClient("127.0.0.1", port=port, timeout=2, retries=0))
        assert py.connect()
        img2 = RegisterImage(list(img.keys))
        link.run(Batch(ops[:4]))  # the registers as they are now, through quatd's framing
        py.run(Batch([(*op[:5], img2.span(op[1], -1, op[3], op[4])) for op in ops[:4]]))
        for op in ops[:4]:
            assert img2.span(op[1], -1, op[3], op[4]).tolist() == op[5].tolist()
        rw2 = np.zeros(2, dtype=np.uint16)
        py.run([("read_write", 1, 111, 2, rw2, 111, np.array([5], dtype=np.uint16))])
        assert rw2.tolist() == [5, 7] and bank.get_holding_registers(111, 1) == [5]
        py.close()
    finally:
        link.close()


@pytest.mark.parametrize(("op", "text"), [
    (("read", "holding", 1, 0, 126, np.zeros(126, dtype=np.uint16)), "1..125"),
    (("read", "discrete", 1, 0, 2001, np.zeros(2001, dtype=np.uint16)), "1..2000"),
    (("read", "holding", 1, 0, 10, np.zeros(4, dtype=np.uint16)), "into an array of 4"),
    (("write", 1, 0, np.zeros(124, dtype=np.uint16)), "1..123"),
    (("coils", 1, 0, np.zeros(1969, dtype=np.uint16)), "1..1968"),
    (("read_write", 1, 0, 2, np.zeros(2, dtype=np.uint16), 0,
      np.zeros(122, dtype=np.uint16)), "1..121"),
    (("erase", 1, 0), "unknown Modbus operation"),
])
def test_a_batch_refuses_what_the_protocol_or_its_arrays_cannot_hold(op, text):
    """The compiled framing does not check bounds: a batch refuses it beforehand."""
    from quatd.drivers.modbus.link import Batch

    with pytest.raises(ValueError, match=text):
        Batch([op])


def test_replies_arriving_in_pieces_are_put_together():
    """A reply split across segments (a gateway, a slow stack) is waited for and parsed
    whole; bytes past the last reply asked for are a fault that drops the connection."""
    import threading

    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    link = TcpLink("127.0.0.1", port, 2.0, depth=2)
    assert link.connect()
    conn, _ = srv.accept()

    def answer(chunks: list[bytes]) -> None:
        conn.recv(256)
        for c in chunks:
            conn.sendall(c)
            time.sleep(0.02)

    try:
        out = np.zeros(4, dtype=np.uint16)
        r1 = bytes([0, 1, 0, 0, 0, 7, 1, 3, 4, 0x12, 0x34, 0xAB, 0xCD])
        r2 = bytes([0, 2, 0, 0, 0, 5, 1, 4, 2, 0xBE, 0xEF])
        whole = r1 + r2
        t = threading.Thread(target=answer, args=([whole[:3], whole[3:10], whole[10:]],))
        t.start()
        link.run([("read", "holding", 1, 0, 2, out), ("read", "input", 1, 7, 1, out[2:])])
        t.join()
        assert out[:3].tolist() == [0x1234, 0xABCD, 0xBEEF]
        extra = bytes([0, 3, 0, 0, 0, 5, 1, 3, 2, 0, 1]) + b"\x00\x09"
        t = threading.Thread(target=answer, args=([extra],))
        t.start()
        with pytest.raises(Fault) as ei:
            link.run([("read", "holding", 1, 0, 1, out)])
        t.join()
        assert ei.value.drop and "after the last reply" in str(ei.value)
    finally:
        link.close()
        conn.close()
        srv.close()


def test_a_reply_to_another_transaction_drops_the_connection():
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    link = TcpLink("127.0.0.1", port, 1.0)
    assert link.connect()
    conn, _ = srv.accept()
    try:
        out = np.zeros(2, dtype=np.uint16)
        conn.sendall(bytes([0, 99, 0, 0, 0, 7, 1, 3, 4, 0, 1, 0, 2]))  # tid 99, unasked
        with pytest.raises(Fault) as ei:
            link.read("holding", 1, 0, 2, out)
        assert ei.value.kind == "tid_mismatches" and ei.value.drop
        conn.recv(64)
        conn.sendall(bytes([0, 2, 0, 0, 0, 5, 1, 3, 2, 0, 1]))  # one register of two
        with pytest.raises(Fault) as ei:
            link.read("holding", 1, 0, 2, out)
        assert ei.value.kind == "short_responses"
    finally:
        link.close()
        conn.close()
        srv.close()


def test_the_bench_server_answers_as_pymodbus_does():
    srv = RegisterServer(1000)
    srv.start()
    c = ModbusTcpClient("127.0.0.1", port=srv.port, timeout=2, retries=0)
    try:
        assert c.connect()
        assert not c.write_registers(10, [1, 2, 65535], device_id=1).isError()
        assert c.read_holding_registers(10, count=3, device_id=1).registers == [1, 2, 65535]
        assert c.read_input_registers(11, count=1, device_id=1).registers == [2]
        assert srv.regs[10:13].tolist() == [1, 2, 65535]
        rr = c.read_holding_registers(990, count=20, device_id=1)
        assert rr.isError() and rr.exception_code == 2
        rr = c.readwrite_registers(read_address=10, read_count=4, write_address=11,
                                   values=[7, 8], device_id=1)  # the write goes first
        assert rr.registers == [1, 7, 8, 0] and srv.regs[11:13].tolist() == [7, 8]
        bits = [True, False, True, True, False, False, False, True, True, False, True]
        assert not c.write_coils(3, bits, device_id=1).isError()
        assert c.read_coils(3, count=11, device_id=1).bits[:11] == bits
        assert not c.write_coil(20, True, device_id=1).isError() and srv.coils[20] == 1
        srv.discrete[5:9] = [1, 0, 0, 1]
        assert c.read_discrete_inputs(5, count=4, device_id=1).bits[:4] == [
            True, False, False, True]
        assert c.read_discrete_inputs(998, count=4, device_id=1).exception_code == 2
    finally:
        c.close()
        srv.close()


# --- a PLC's own map, served by pyModbusTCP ---------------------------------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def plc():
    """pyModbusTCP's server (an independent implementation) on a free loopback port:
    (port, its data bank)."""
    from pyModbusTCP.server import ModbusServer

    port = _free_port()
    srv = ModbusServer(host="127.0.0.1", port=port, no_block=True)
    srv.start()
    yield port, srv.data_bank
    srv.stop()


K = 4
#: the PLC: accelerations int16 of 0.5 mg in *input* registers 200..211, angles int16 of
#: 0.01° at 300..302, a 16-bit counter at 10; results as int32 (CDAB) of 1 µg at 1000..,
#: status at 1100, a 16-bit tag at 1101, a 16-bit counter at 1102
PLC_SOURCE = [{"quantity": "counter", "address": 10, "type": "uint16"}] + [
    {"quantity": f"accel.{k}.{a}", "table": "input", "address": 200 + 3 * k + i,
     "type": "int16", "scale": 0.0005} for k in range(K) for i, a in enumerate("xyz")] + [
    {"quantity": f"attitude.{a}", "address": 300 + i, "type": "int16", "scale": 0.01}
    for i, a in enumerate(("roll", "pitch", "yaw"))]
PLC_SINK = [{"quantity": f"world.{k}.{a}", "address": 1000 + 2 * (3 * k + i),
             "type": "int32", "order": "CDAB", "scale": 1e-6}
            for k in range(K) for i, a in enumerate("xyz")] + [
    {"quantity": "status", "address": 1100, "type": "uint16"},
    {"quantity": "tag", "address": 1101, "type": "uint16"},
    {"quantity": "counter", "address": 1102, "type": "uint16"}]


#: what the test's PLC promises (``registers.quiet_s``): after writing a counter it leaves
#: its map alone this long (the test writes its next sample no sooner), so quatd may take
#: this long, from its last read of the old counter, to read a new sample
QUIET_S = 0.05


def _plc_config(port: int) -> dict:
    conn = {"driver": "modbus", "port": port, "timeout_s": 1.0}
    return {"table": {"sensors": K, "sample_rate_hz": 100.0, "block_size": 1,
                      "angle_units": "deg"},
            "assembler": {"join": "seq"},
            "source": [{**conn, "poll_hz": 500.0,
                        "registers": {"layout": "fields", "fields": PLC_SOURCE,
                                      "quiet_s": QUIET_S}}],
            "sink": [{**conn, "registers": {"layout": "fields", "fields": PLC_SINK}},
                     {"driver": "memory"}]}


def _watch(p: Pipeline, seconds: float = 0.2) -> None:
    """Step ``p`` until its one-slot source has read the counter the PLC holds now, and
    on for ``seconds``: that sample (present at connect, of no known age) is never
    published."""
    src = p.sources[0]
    deadline = time.monotonic() + 5
    while src.seen is None and time.monotonic() < deadline:
        p.step(0.01)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        p.step(0.01)
    assert src.seen is not None and p.counters.samples_out == 0


def _as_a_plc(p: Pipeline, last_counter_t: float, write) -> float:
    """``write()`` one sample (its values, then its counter) as the PLC keeps its promise:
    ``QUIET_S`` after its last counter at the earliest, and just after a poll of quatd's
    read the old counter (the read that dates the change); returns when it wrote."""
    src = p.sources[0]
    while time.monotonic() < last_counter_t + QUIET_S:
        p.step(0.002)
    polls = src.counters.get("polls", 0)
    deadline = time.monotonic() + 5
    while src.counters.get("polls", 0) == polls and time.monotonic() < deadline:
        p.step(0.002)
    write()
    return time.monotonic()


def test_a_plc_map_quatds_old_shape_cannot_express(plc):
    port, bank = plc
    cfg, opts = validate(_plc_config(port))
    p = Pipeline.from_config(cfg, opts)
    rng = np.random.default_rng(3)
    n, start = 12, 65530  # the 16-bit counter wraps on the way
    raw_acc = rng.integers(-4000, 4000, size=(n, K, 3))  # ±2 g in 0.5 mg
    raw_ang = rng.integers(-1500, 1500, size=(n, 3))  # ±15° in 0.01°
    try:
        bank.set_holding_registers(10, [start])  # registers never written: all 0
        p.open()
        _watch(p)  # what the PLC holds at connect (counter start) is never published
        seen = []
        wrote = 0.0
        for i in range(n):
            def write(i=i):
                bank.set_input_registers(200, [int(v) & 0xFFFF
                                               for v in raw_acc[i].reshape(-1)])
                bank.set_holding_registers(300, [int(v) & 0xFFFF for v in raw_ang[i]])
                bank.set_holding_registers(10, [(start + i + 1) & 0xFFFF])

            wrote = _as_a_plc(p, wrote, write)
            end = time.monotonic() + 5
            while p.counters.samples_out < i + 1 and time.monotonic() < end:
                p.step(0.005)
            out = bank.get_holding_registers(1000, 24)
            status, tag, counter = bank.get_holding_registers(1100, 3)
            # the test's own decode: int32 from (low word, high word)
            vals = [((out[j + 1] << 16) | out[j]) for j in range(0, 24, 2)]
            vals = [v - (1 << 32) if v >= 1 << 31 else v for v in vals]
            seen.append((np.array(vals) * 1e-6, status, tag, counter))
        acc = raw_acc * 0.0005
        ang = np.deg2rad(raw_ang * 0.01)
        world = scipy_apply("body", ang, acc)
        mem = p.sinks[1].arrays()
        # a one-slot map numbers its sample by the counter: start + 1 .. start + n, unwrapped;
        # the sample held at connect (start) is not among them
        np.testing.assert_array_equal(mem["seq"], start + 1 + np.arange(n))
        assert np.all(mem["status"] == 0)
        np.testing.assert_allclose(mem["world"], world, atol=1e-12)
        for i, (vals, status, tag, counter) in enumerate(seen):
            np.testing.assert_allclose(vals.reshape(K, 3), world[i], atol=1e-6)
            assert status == 0
            assert tag == (start + 1 + i) & 0xFFFF and counter == (start + 2 + i) & 0xFFFF
        assert p.sources[0].counters.get("restarts", 0) == 0
    finally:
        p.close()


def test_the_controllers_fault_bits_flag_the_samples_they_mark(plc):
    """The PLC's own word that a reading is bad, as discrete inputs (function 2) and a
    coil (function 1): sensor 1's fault bit makes its outputs NaN and the sample
    INVALID_INPUT; the whole-sample fault does it to every sensor; the other samples are
    exact against scipy.  Counted as ``controller_faults``."""
    from quatd import Status

    port, bank = plc
    data = _plc_config(port)
    data["source"][0]["registers"]["fields"] = [
        *PLC_SOURCE, {"quantity": "fault.1", "table": "discrete", "address": 40},
        {"quantity": "fault", "table": "coil", "address": 7}]
    data["sink"] = [{"driver": "memory"}]
    cfg, opts = validate(data)
    p = Pipeline.from_config(cfg, opts)
    rng = np.random.default_rng(4)
    n = 6
    raw_acc = rng.integers(-4000, 4000, size=(n, K, 3))
    raw_ang = rng.integers(-1500, 1500, size=(n, 3))
    marks = [(False, False), (True, False), (False, False), (False, True), (True, True),
             (False, False)]
    try:
        bank.set_holding_registers(10, [0])
        p.open()
        _watch(p)
        wrote = 0.0
        for i in range(n):
            def write(i=i):
                bank.set_input_registers(200, [int(v) & 0xFFFF
                                               for v in raw_acc[i].reshape(-1)])
                bank.set_holding_registers(300, [int(v) & 0xFFFF for v in raw_ang[i]])
                bank.set_discrete_inputs(40, [marks[i][0]])
                bank.set_coils(7, [marks[i][1]])
                bank.set_holding_registers(10, [i + 1])

            wrote = _as_a_plc(p, wrote, write)
            end = time.monotonic() + 5
            while p.counters.samples_out < i + 1 and time.monotonic() < end:
                p.step(0.005)
        mem = p.sinks[0].arrays()
        world = scipy_apply("body", np.deg2rad(raw_ang * 0.01), raw_acc * 0.0005)
        np.testing.assert_array_equal(mem["seq"], 1 + np.arange(n))
        for i, (one, whole) in enumerate(marks):
            got, st = mem["world"][i], int(mem["status"][i])
            bad = set(range(K)) if whole else {1} if one else set()
            assert bool(st & Status.INVALID_INPUT) == bool(bad), (i, st)
            for k in range(K):
                if k in bad:
                    assert np.all(np.isnan(got[k])), (i, k)
                else:
                    np.testing.assert_allclose(got[k], world[i, k], atol=1e-12)
        assert p.sources[0].counters["controller_faults"] == 3
    finally:
        p.close()


@pytest.mark.parametrize(("field", "text"), [
    ({"quantity": "accel.0.x", "table": "discrete", "address": 40},
     "a source reads a bit (discrete) only as 'fault'"),
    ({"quantity": "fault.7", "table": "discrete", "address": 40}, "sensor 7 of a 4-sensor"),
])
def test_bits_a_source_may_read(field, text):
    data = _plc_config(502)
    data["source"][0]["registers"]["fields"] = [*PLC_SOURCE, field]
    with pytest.raises(ConfigError) as ei:
        validate(data)
    assert text in "\n".join(ei.value.problems)


def test_the_ring_preset_puts_the_old_registers_on_the_wire():
    """The ``ring`` preset expanded into fields writes what the slot layout of slots.py
    writes (that layout is what existing controllers read)."""
    from quatd.drivers.modbus.config import RegisterMap
    from quatd.drivers.modbus.maps import section_map
    from quatd.drivers.modbus.slots import encode_out, slot_registers

    for order in ("ABCD", "CDAB", "BADC", "DCBA"):
        for dtype in ("float32", "int16", "float64"):
            regs = RegisterMap(dtype=dtype, word_order=order, scale=0.5, slots=8,
                               counter_address=0, data_address=2)
            fm = section_map(regs, 2, "out")
            image = RegisterImage(fm.tables())
            codec = FieldCodec(fm.fields, fm.slots, fm.stride, image, 8)
            seq = np.arange(3, 8)
            status = np.array([0, 1, 2, 0, 65535])
            world = np.arange(30.0).reshape(5, 6)
            rows = np.column_stack([seq, status, world])
            codec.encode(rows, 3, 5, image)
            per = slot_registers(regs, 2, "out")
            old, _ = encode_out(regs, seq, status, world)
            assert image.span("holding", -1, 2 + 3 * per, 5 * per).tolist() == old.tolist()


@pytest.mark.parametrize(("fields", "key", "text"), [
    ([{"quantity": "counter", "address": 0, "type": "uint16"},
      {"quantity": "accel.0.x", "address": 0, "type": "int16"}], "fields.1",
     "overlaps fields.0"),
    ([{"quantity": "counter", "address": 65535, "type": "uint32"}], "fields.0",
     "past register 65535"),
    ([{"quantity": "counter", "address": 0, "type": "int16", "order": "ABCD"}], "fields.0",
     "int16 is 1 register"),
    ([{"quantity": "counter", "address": 0, "type": "float32"}], "fields.0",
     "an unsigned integer"),
    ([{"quantity": "accel.0.x", "address": 5}], "fields", "needs a field of quantity"),
    ([{"quantity": "counter", "address": 0, "type": "uint16"},
      {"quantity": "accel.7.x", "address": 5}], "fields.1", "sensor 7 of a 1-sensor"),
])
def test_map_errors_name_the_field(fields, key, text):
    data = {"table": {"sensors": 1, "sample_rate_hz": 100.0},
            "source": [{"driver": "modbus", "registers": {"layout": "fields",
                                                          "fields": fields}}],
            "sink": [{"driver": "memory"}]}
    with pytest.raises(ConfigError) as ei:
        validate(data)
    joined = "\n".join(ei.value.problems)
    assert f"source.0.registers.{key}" in joined and text in joined, joined


def test_a_sink_cannot_write_input_registers_or_unknown_channels():
    data = _plc_config(502)
    data["sink"][0]["registers"]["fields"] = [
        {"quantity": "world.0.x", "table": "input", "address": 0},
        {"quantity": "dof.rx", "address": 4}]
    with pytest.raises(ConfigError) as ei:
        validate(data)
    joined = "\n".join(ei.value.problems)
    assert "sink.0.registers.fields.0: table: a sink writes holding registers" in joined
    assert "sink.0.registers.fields.1: quantity:" in joined and "dof" in joined


def test_explain_prints_the_plan(capsys):
    from quatd.cli import main

    root = __import__("pathlib").Path(__file__).resolve().parent.parent
    assert main(["check-config", "--explain", str(root / "config/modbus_plc.toml")]) == 0
    out = capsys.readouterr().out
    assert ("source.0 (modbus): 19 fields a slot, 1 slot; a poll of 1 sample: 5 reads, 18 "
            "registers and 4 bits") in out, out
    # the counter first, alone; then the fields, whatever their tables and addresses; then
    # the counter and the sample being written ('writing'), after every field
    reads = [line.strip() for line in out.splitlines() if line.startswith("  read ")]
    assert reads[0] == "read holding 10..10 (1)" and reads[-1] == "read holding 10..11 (2)"
    assert sorted(reads[1:-1]) == ["read discrete 0..3 (4)", "read holding 300..302 (3)",
                                   "read input 200..211 (12)"], out
    assert "write holding 1100..1102 (3)" in out


def test_planner_runs_are_planned_once():
    fm_fields = [FieldSpec(quantity="counter", address=0, type="uint32")] + [
        FieldSpec(quantity=f"q{i}", address=2 + 2 * i) for i in range(3)]
    from quatd.drivers.modbus.fields import build_map

    fm = build_map(fm_fields, slots=8, stride=6)
    pl = Planner(fm, "in")
    assert pl.run(0, 8) is pl.run(0, 8)
    assert pl.run(0, 8) == (Request("holding", -1, 2, 48),)
    assert pl.run(0, 1, True) == (Request("holding", -1, 0, 8),)


@pytest.mark.parametrize(("typ", "order"), [(t, o) for t, o in CASES if t[0] == "u"])
def test_the_counter_codec_equals_the_field_codec(typ, order):
    from quatd.drivers.modbus.codec import CounterCodec

    f = FieldSpec(quantity="counter", address=3, type=typ, order=order)
    image = RegisterImage([("holding", -1)])
    fast, ref = CounterCodec(f, image), FieldCodec([f], 1, 0, image, 1)
    out = np.zeros((1, 1))
    for v in (0, 1, 0x1234, (1 << (16 * f.words)) - 1, 0x0102030405060708 % (
            1 << (16 * f.words))):
        fast.encode(v)
        ref.decode(image, 0, 1, out)
        assert int(out[0, 0]) == v or v > 2**53  # float64 holds the counter exactly
        assert fast.decode() == v
        assert image.flat[3:3 + f.words].tolist() == _pymodbus_regs(v, typ, order)


def test_pipelined_requests_equal_one_at_a_time_and_a_failure_keeps_the_stream_in_step(plc):
    """Against pyModbusTCP's server, which answers every request of a segment (pymodbus
    3.16's answers only the first: why ``pipeline`` defaults to 1)."""
    port, _ = plc
    one, four = TcpLink("127.0.0.1", port, 1.0), TcpLink("127.0.0.1", port, 1.0, 4)
    try:
        assert one.connect() and four.connect()
        regs = [np.arange(k, k + 60, dtype=np.uint16) for k in range(0, 600, 60)]
        four.run([("write", -1, 200 + 60 * i, r) for i, r in enumerate(regs)])
        outs = [np.zeros(60, dtype=np.uint16) for _ in regs]
        four.run([("read", "holding", -1, 200 + 60 * i, 60, o) for i, o in enumerate(outs)])
        for i, o in enumerate(outs):
            back = np.zeros(60, dtype=np.uint16)
            one.read("holding", 1, 200 + 60 * i, 60, back)
            assert o.tolist() == back.tolist() == regs[i].tolist()
        bad = np.zeros(20, dtype=np.uint16)
        with pytest.raises(Fault) as ei:  # the second of three fails: all three answered
            four.run([("read", "holding", -1, 200, 10, bad),
                      ("read", "holding", -1, 65530, 20, bad),
                      ("read", "holding", -1, 260, 10, bad)])
        assert ei.value.kind == "exceptions" and not ei.value.drop
        four.read("holding", -1, 320, 10, bad)  # the next reply is this request's
        assert bad[:10].tolist() == regs[2][:10].tolist()
    finally:
        one.close()
        four.close()


def test_the_simulated_plc_speaks_the_shipped_plc_map():
    """``controller --config config/modbus_plc.toml`` in-process: its map filled from the
    simulator, quatd's pipeline from the same file, the results read back from the PLC's
    map equal scipy's rotation of what the PLC published (int16 inputs, int32 outputs)."""
    import tomllib

    from quatd.drivers.modbus.plc import MapController, maps_of
    from quatd.drivers.sim.source import SimSource

    root = __import__("pathlib").Path(__file__).resolve().parent.parent
    data = tomllib.loads((root / "config/modbus_plc.toml").read_text())
    cfg, opts = validate(data)
    src, snk = maps_of(cfg, opts)
    plc = MapController(cfg.table, src, snk, port=0)
    plc.open()
    for sec in (*data["source"], *data["sink"]):
        sec["port"] = plc.port
    cfg, opts = validate(data)
    p = Pipeline.from_config(cfg, opts)
    sim_cfg, sim_opts = validate({"table": {"sensors": K, "sample_rate_hz": 200.0},
                                  "source": [{"driver": "sim", "profile": "sine",
                                              "rotation_deg": 12.0}],
                                  "sink": [{"driver": "memory"}]})
    truth = SimSource(sim_opts[("source", 0)], sim_cfg.table).truth(np.arange(64))
    got: list = []
    try:
        p.open()
        _watch(p, 0.0)
        for s in range(1, 64):
            plc.push(np.array([s]), truth["body"][s:s + 1], truth["angles"][s:s + 1])
            end = time.monotonic() + 5
            while time.monotonic() < end:
                p.step(0.005)
                seq, status, world = plc.pull()
                if len(seq):
                    got += [(int(q), int(st), w) for q, st, w in zip(seq, status, world,
                                                                     strict=True)]
                    break
    finally:
        p.close()
        plc.close()
    # block_size 4, one output slot: the PLC sees each block's newest sample
    assert len(got) >= 12 and all(st == 0 for _, st, _ in got)
    body_q = np.round(truth["body"] / 0.0005) * 0.0005
    deg_q = np.round(np.rad2deg(truth["angles"]) / 0.01) * 0.01
    expect = scipy_apply("body", np.deg2rad(deg_q), body_q)
    for s, _, w in got:
        np.testing.assert_allclose(w, expect[s], atol=1e-6)
    assert plc.stale_slots == 0


def test_a_server_mode_one_slot_map_publishes_nothing_before_a_controller_writes():
    """quatd serving a ``latest`` map: what it holds at start-up (counter 0, registers
    never written) is never published; a sample an independent client (pyModbusTCP)
    writes, values then counter, is, equal to scipy's rotation of what it wrote."""
    from pyModbusTCP.client import ModbusClient

    cfg, opts = validate({"table": {"sensors": 1, "sample_rate_hz": 100.0, "block_size": 1},
                          "source": [{"driver": "modbus", "mode": "server", "port": 0,
                                      "registers": {"layout": "latest",
                                                    "quiet_s": QUIET_S}}],
                          "sink": [{"driver": "memory"}]})
    p = Pipeline.from_config(cfg, opts)
    p.open()
    writer = ModbusClient(host="127.0.0.1", port=p.sources[0].io.port, auto_open=True,
                          timeout=2)
    acc, ang = np.array([0.3, -0.2, 0.9]), np.array([0.05, -0.1, 0.2])
    try:
        _watch(p, 0.3)  # start-up: counter 0, every value 0 (world (0, 0, 0)): not published
        regs = [r for v in (*acc, *ang) for r in _pymodbus_regs(float(v), "float32", "ABCD")]

        def write() -> None:
            assert writer.write_multiple_registers(2, regs)
            assert writer.write_multiple_registers(0, [0, 5])  # the counter: sample 5

        _as_a_plc(p, 0.0, write)
        end = time.monotonic() + 5
        while p.counters.samples_out < 1 and time.monotonic() < end:
            p.step(0.005)
        mem = p.sinks[0].arrays()
    finally:
        writer.close()
        p.close()
    np.testing.assert_array_equal(mem["seq"], [5])
    want = scipy_apply("body", np.float32(ang)[None], np.float32(acc)[None, None])
    np.testing.assert_allclose(mem["world"], want, atol=1e-12)
    assert mem["status"].tolist() == [0]


def test_a_server_mode_map_cannot_use_one_register_in_both_tables():
    fields = [{"quantity": "counter", "address": 0, "type": "uint16"},
              *[{"quantity": f"accel.0.{a}", "table": "input", "address": 2 * i}
                for i, a in enumerate("xyz")],
              *[{"quantity": f"attitude.{a}", "address": 10 + 2 * i}
                for i, a in enumerate(("roll", "pitch", "yaw"))]]
    data = {"table": {"sensors": 1, "sample_rate_hz": 100.0},
            "source": [{"driver": "modbus", "mode": "server", "port": 0,
                        "registers": {"layout": "fields", "fields": fields}}],
            "sink": [{"driver": "memory"}]}
    with pytest.raises(ConfigError) as ei:
        validate(data)
    assert "register 0 is both a holding and an input register" in "\n".join(
        ei.value.problems)
    data["source"][0]["mode"] = "client"  # a controller may well keep both tables apart
    data["source"][0]["port"] = 502
    validate(data)


def test_status_bits_as_coils_of_the_plc(plc):
    """``status.3`` (GAP_BEFORE) and ``status`` (any bit) written as coils 5 and 6 with
    function 15, read back through pyModbusTCP's data bank: set only for the sample after
    the counter skipped one."""
    port, bank = plc
    data = _plc_config(port)
    data["sink"][0]["registers"]["fields"] = [
        *PLC_SINK, {"quantity": "status.3", "table": "coil", "address": 5},
        {"quantity": "status", "table": "coil", "address": 6}]
    cfg, opts = validate(data)
    p = Pipeline.from_config(cfg, opts)
    try:
        bank.set_holding_registers(10, [100])
        bank.set_coils(5, [True, True])  # stale: quatd must write both
        p.open()
        _watch(p)
        seen = []
        wrote = 0.0
        for count in (101, 102, 104, 105):  # 103 never comes: 104 follows a gap
            def write(count=count):
                bank.set_input_registers(200, [count] * 12)
                bank.set_holding_registers(10, [count])

            wrote = _as_a_plc(p, wrote, write)
            end = time.monotonic() + 5
            while (bank.get_holding_registers(1101, 1) or [0])[0] != count and (
                    time.monotonic() < end):
                p.step(0.005)
            seen.append((count, bank.get_holding_registers(1100, 1)[0],
                         tuple(bank.get_coils(5, 2))))
    finally:
        p.close()
    gap = 1 << 3
    assert [(c, st & gap, coils) for c, st, coils in seen] == [
        (101, 0, (False, False)), (102, 0, (False, False)), (104, gap, (True, True)),
        (105, 0, (False, False))], seen


def test_a_value_that_does_not_fit_sets_saturated_in_the_status_and_its_coils(plc):
    """A sink of int16 world values (0.5 mg: ±16.38 g) with a status register and the
    coils ``status.10`` (SATURATED) and ``status`` (any bit): the sample with 20 g is
    written clipped, with SATURATED in the register and both coils set, read back from
    pyModbusTCP's data bank; the next, in range, clears them.  The block itself keeps
    its status (other sinks see what the pipeline published)."""
    from quatd.drivers.modbus.sink import ModbusSink

    from quatd.stream.block import Block
    from quatd.stream.status import Status

    port, bank = plc
    fields = [{"quantity": f"world.0.{a}", "address": 20 + i, "type": "int16",
               "scale": 0.0005} for i, a in enumerate("xyz")] + [
        {"quantity": "status", "address": 30, "type": "uint16"},
        {"quantity": "counter", "address": 31, "type": "uint16"},
        {"quantity": "status.10", "table": "coil", "address": 3},
        {"quantity": "status", "table": "coil", "address": 4}]
    cfg, opts = validate({"table": {"sensors": 1, "sample_rate_hz": 100.0, "block_size": 1},
                          "source": [{"driver": "sim"}],
                          "sink": [{"driver": "modbus", "port": port, "registers": {
                              "layout": "fields", "fields": fields}}]})
    sink = ModbusSink(opts[("sink", 0)], cfg.table)
    sink.open()
    b = Block(1, 1)
    seen = []
    try:
        for seq, x in ((7, 20.0), (8, 1.0)):
            b.n, b.seq[0], b.status[0] = 1, seq, 0
            b.world[0, 0] = (x, -0.25, 0.5)
            sink.send(b)
            seen.append((bank.get_holding_registers(20, 3), bank.get_holding_registers(30, 2),
                         bank.get_coils(3, 2), int(b.status[0])))
    finally:
        sink.close()
    sat = int(Status.SATURATED)
    assert seen[0] == ([32767, (-500) & 0xFFFF, 1000], [sat, 8], [True, True], 0), seen[0]
    assert seen[1] == ([2000, (-500) & 0xFFFF, 1000], [0, 9], [False, False], 0), seen[1]
    assert sink.counters["saturated"] == 1 and "invalid_written" not in sink.counters


def test_coils_are_for_sinks_and_status_bits():
    data = _plc_config(502)
    data["sink"][0]["registers"]["fields"] = [
        *PLC_SINK, {"quantity": "world.0.x", "table": "coil", "address": 5},
        {"quantity": "status.3", "table": "discrete", "address": 6}]
    with pytest.raises(ConfigError) as ei:
        validate(data)
    text = "\n".join(ei.value.problems)
    assert "registers.fields.15: table: a coil carries a sink's status bit" in text
    assert "registers.fields.16: table: discrete inputs are read-only" in text


def test_a_block_reaching_back_before_what_was_written_writes_only_the_new_samples():
    """A block whose first samples the ring already holds (sent again): only the samples
    after them are written; the slots of the earlier ones keep what they hold."""
    from quatd.drivers.modbus.controller import OUTPUT, ModbusController
    from quatd.drivers.modbus.sink import ModbusSink

    from quatd.stream.block import Block

    ctl = ModbusController(1, 100.0, server="quatd")
    ctl.open()
    cfg, opts = validate({"table": {"sensors": 1, "sample_rate_hz": 100.0, "block_size": 8},
                          "source": [{"driver": "sim"}],
                          "sink": [{"driver": "modbus", "port": ctl.port,
                                    "registers": {"counter_address": OUTPUT.counter_address,
                                                  "data_address": OUTPUT.data_address,
                                                  "slots": OUTPUT.slots}}]})
    sink = ModbusSink(opts[("sink", 0)], cfg.table)
    sink.open()
    b = Block(8, 1)
    try:
        for first, value in ((0, 1.0), (4, 2.0)):  # 0..7, then 4..11 (4..7 again)
            b.n = 8
            b.seq[:] = np.arange(first, first + 8)
            b.world[:] = value
            b.status[:] = 0
            sink.send(b)
        seq, status, world = ctl.pull()
    finally:
        sink.close()
        ctl.close()
    assert sink.counters["blocks"] == 2
    np.testing.assert_array_equal(seq, np.arange(12))
    np.testing.assert_array_equal(world[:, 0, 0], [1.0] * 8 + [2.0] * 4)
    assert np.all(status == 0)
