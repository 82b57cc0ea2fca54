"""Modbus TCP and RTU: register codec against pymodbus, end to end against the simulator's
truth, interop with an independent implementation (pyModbusTCP), and a server restart."""

from __future__ import annotations

import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymodbus.client import ModbusTcpClient
from quatd.drivers.modbus import registers as mr
from quatd.drivers.modbus.controller import INPUT, OUTPUT, ModbusController
from quatd.drivers.peer import free_port
from quatd.drivers.sim.source import SimSource

from quatd.stream.config import ConfigError, validate
from quatd.stream.pipeline import Pipeline
from quatd.stream.status import Status
from tests.helpers import modbus_controller

ROOT = Path(__file__).resolve().parent.parent
DT = ModbusTcpClient.DATATYPE
PM = {"int16": DT.INT16, "uint16": DT.UINT16, "int32": DT.INT32, "uint32": DT.UINT32,
      "float32": DT.FLOAT32, "float64": DT.FLOAT64}


def _swap_bytes(regs: list[int]) -> list[int]:
    return [((r >> 8) | (r << 8)) & 0xFFFF for r in regs]


def pymodbus_registers(value: float, dtype: str, order: str) -> list[int]:
    """The oracle: pymodbus for word order; BADC / DCBA are its output byte-swapped."""
    word = "little" if order in ("CDAB", "DCBA") else "big"
    v = int(value) if "int" in dtype else value
    regs = ModbusTcpClient.convert_to_registers(v, PM[dtype], word_order=word)
    return _swap_bytes(regs) if order in ("BADC", "DCBA") else regs


value_for = {
    "int16": st.integers(-(2**15), 2**15 - 1), "uint16": st.integers(0, 2**16 - 1),
    "int32": st.integers(-(2**31), 2**31 - 1), "uint32": st.integers(0, 2**32 - 1),
    "float32": st.floats(width=32, allow_nan=False, allow_infinity=False),
    "float64": st.floats(allow_nan=False, allow_infinity=False),
}


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(list(PM)), st.sampled_from(mr.ORDERS), st.data())
def test_register_codec_equals_pymodbus(dtype, order, data):
    values = data.draw(st.lists(value_for[dtype], min_size=1, max_size=20))
    regs = [r for v in values for r in pymodbus_registers(v, dtype, order)]
    got = mr.decode(np.array(regs, dtype=np.uint16), dtype, order)
    np.testing.assert_array_equal(got, np.array(values, dtype=np.float64))
    enc, bad = mr.encode(np.array(values, dtype=np.float64), dtype, order)
    assert enc.tolist() == regs and bad == 0


def test_register_codec_scale_offset_and_saturation():
    regs, bad = mr.encode(np.array([0.5, -3.2768, 10.0, np.nan]), "int16", "ABCD", 1e-4, 0.0)
    assert bad == 2
    back = mr.decode(regs, "int16", "ABCD", 1e-4, 0.0)
    np.testing.assert_allclose(back, [0.5, -3.2768, 3.2767, 0.0], atol=1e-12)


# --- end to end over TCP -----------------------------------------------------------------


def sim_truth(k: int, rate: float, n: int) -> dict:
    cfg, opts = validate({"table": {"sensors": k, "sample_rate_hz": rate},
                          "source": [{"driver": "sim", "profile": "sine",
                                      "rotation_deg": 15.0}], "sink": [{"driver": "memory"}]})
    return SimSource(opts[("source", 0)], cfg.table).truth(np.arange(n))


def regmap(m, **kw) -> dict:
    return {"counter_address": m.counter_address, "data_address": m.data_address,
            "slots": m.slots, **kw}


def fieldmap(m, k: int, direction: str, **kw) -> dict:
    """The ring preset ``m`` written out field by field (``layout = "fields"``)."""
    from quatd.drivers.modbus.maps import preset_fields
    from quatd.drivers.modbus.slots import slot_registers

    fs = [f.model_dump(exclude_none=True) for f in preset_fields(m, k, direction)]
    return {"layout": "fields", "fields": fs, "slots": m.slots,
            "stride": slot_registers(m, k, direction), **kw}


def client_pipeline(k, rate, transport, fields: bool = False, **conn) -> Pipeline:
    common = {"driver": "modbus", "transport": transport, "timeout_s": 0.5, **conn}
    src, out = ((fieldmap(INPUT, k, "in", write_ahead=8), fieldmap(OUTPUT, k, "out"))
                if fields else (regmap(INPUT), regmap(OUTPUT)))
    cfg, opts = validate({"table": {"sensors": k, "sample_rate_hz": rate, "block_size": 8},
                          "source": [{**common, "registers": src}],
                          "sink": [{**common, "registers": out}, {"driver": "memory"}]})
    p = Pipeline.from_config(cfg, opts)
    p.open()
    return p


def stream(ctl: ModbusController, p: Pipeline, tr: dict, n: int, chunk: int = 16):
    deadline = time.monotonic() + 5
    while p.sources[0].next is None and time.monotonic() < deadline:  # first counter read
        p.step(0.01)
    pulled = []
    for s0 in range(0, n, chunk):
        seq = np.arange(s0, min(n, s0 + chunk))
        ctl.push(seq, tr["body"][seq], tr["angles"][seq])
        end = time.monotonic() + 5
        while p.counters.samples_out < seq[-1] + 1 and time.monotonic() < end:
            p.step(0.005)
        pulled.append(ctl.pull())
    return [np.concatenate([x[i] for x in pulled]) for i in range(3)]


def _check_against_truth(seq, status, world, k: int, rate: float, n: int) -> dict:
    """Every sample back, clean, and equal to the simulator's truth (float32 registers)."""
    tr = sim_truth(k, rate, n)
    np.testing.assert_array_equal(seq, np.arange(n))
    assert np.all(status == 0)
    assert np.max(np.abs(world - tr["world"])) <= 1e-5
    return tr


@pytest.mark.parametrize(("server", "pipeline"), [("pymodbus", 1), ("quatd", 4)])
def test_tcp_end_to_end_against_truth(server, pipeline):
    """pymodbus' server one request at a time; the bench's server with requests pipelined
    (a poll then reads the counter and the slots it expects in one batch)."""
    k, rate, n = 4, 1024.0, 512
    ctl = ModbusController(k, rate, server=server)
    ctl.open()
    p = client_pipeline(k, rate, "tcp", port=ctl.port, pipeline=pipeline)
    try:
        seq, status, world = stream(ctl, p, sim_truth(k, rate, n), n)
    finally:
        p.close()
        ctl.close()
    tr = _check_against_truth(seq, status, world, k, rate, n)
    assert np.max(np.abs(tr["body"] - tr["world"])) > 0.05
    assert p.sources[0].counters["samples"] == n


@pytest.fixture
def pty_pair(tmp_path):
    if shutil.which("socat") is None:
        pytest.skip("socat not installed (.ci/run installs it)")
    a, b = tmp_path / "ttyA", tmp_path / "ttyB"
    proc = subprocess.Popen(["socat", f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 10
    while not (a.exists() and b.exists()) and time.monotonic() < deadline:
        time.sleep(0.05)
    yield str(a), str(b)
    proc.terminate()
    proc.wait(5)


@pytest.mark.process
@pytest.mark.parametrize("fields", [False, True], ids=["presets", "fields"])
def test_rtu_end_to_end_over_a_socat_pty_pair(pty_pair, fields):
    """The rings as presets, and the same rings written out field by field (pymodbus frames
    the serial line; quatd's field codec reads and writes the slots)."""
    k, rate, n = 1, 100.0, 96
    a, b = pty_pair
    ctl = ModbusController(k, rate, transport="rtu", serial_port=a, baudrate=115200)
    ctl.open()
    p = client_pipeline(k, rate, "rtu", fields=fields, serial_port=b, baudrate=115200)
    try:
        seq, status, world = stream(ctl, p, sim_truth(k, rate, n), n, chunk=8)
    finally:
        p.close()
        ctl.close()
    _check_against_truth(seq, status, world, k, rate, n)


def test_exception_responses_and_missing_server_are_counted():
    ctl = ModbusController(1, 100.0)
    ctl.open()
    cfg, opts = validate({"table": {"sensors": 1, "sample_rate_hz": 100.0},
                          "source": [{"driver": "modbus", "port": ctl.port, "registers": {
                              "counter_address": 60000, "data_address": 60002}}],
                          "sink": [{"driver": "memory"}]})
    p = Pipeline.from_config(cfg, opts)
    p.open()
    for _ in range(20):
        p.step(0.01)
    c = dict(p.sources[0].counters)
    p.close()
    ctl.close()
    assert c.get("exceptions", 0) >= 1  # ILLEGAL ADDRESS beyond the map
    port = free_port(socket.SOCK_STREAM)  # nothing listens on it
    cfg, opts = validate({"table": {"sensors": 1},
                          "source": [{"driver": "modbus", "port": port,
                                      "reconnect_min_s": 0.05}],
                          "sink": [{"driver": "memory"}]})
    p = Pipeline.from_config(cfg, opts)
    p.open()
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.5:
        p.step(0.02)
    c = dict(p.sources[0].counters)
    p.close()
    assert 2 <= c["connect_failures"] <= 8  # capped exponential backoff: no busy loop


def test_config_errors():
    with pytest.raises(ConfigError) as ei:
        validate({"table": {"block_size": 128},
                  "source": [{"driver": "modbus", "transport": "rtu"}],
                  "sink": [{"driver": "modbus", "registers": {"table": "input", "slots": 8}}]})
    text = "\n".join(ei.value.problems)
    assert "needs serial_port" in text and "cannot write input registers" in text
    assert "sink.0.registers.slots: the ring must hold a whole block" in text
    with pytest.raises(ConfigError) as ei:  # exactly one block: its oldest slot is unsafe
        validate({"table": {"block_size": 64}, "source": [{"driver": "sim"}],
                  "sink": [{"driver": "modbus", "registers": {"slots": 64}}]})
    assert "the ring must hold a whole block and more" in "\n".join(ei.value.problems)


# --- interop with an independent implementation ---------------------------------------


def _py_values(regs: list[int], dtype: str, order: str) -> list[float]:
    """Independent decoding: struct on the byte order, no quatd code."""
    w = {"float32": 2, "float64": 4, "int16": 1, "uint16": 1, "int32": 2, "uint32": 2}[dtype]
    fmt = {"float32": ">f", "float64": ">d", "int16": ">h", "uint16": ">H", "int32": ">i",
           "uint32": ">I"}[dtype]
    out = []
    for i in range(0, len(regs), w):
        group = regs[i:i + w]
        if order in ("CDAB", "DCBA"):
            group = group[::-1]
        if order in ("BADC", "DCBA"):
            group = _swap_bytes(group)
        out.append(struct.unpack(fmt, b"".join(g.to_bytes(2, "big") for g in group))[0])
    return out


def _py_registers(values: list[float], dtype: str, order: str) -> list[int]:
    fmt = {"float32": ">f", "float64": ">d"}[dtype]
    regs = []
    for v in values:
        b = struct.pack(fmt, v)
        group = [int.from_bytes(b[i:i + 2], "big") for i in range(0, len(b), 2)]
        if order in ("BADC", "DCBA"):
            group = _swap_bytes(group)
        if order in ("CDAB", "DCBA"):
            group = group[::-1]
        regs += group
    return regs


@pytest.mark.parametrize("order", mr.ORDERS)
def test_independent_client_reads_what_quatd_serves_and_writes_what_it_reads(order):
    from pyModbusTCP.client import ModbusClient

    k, rate, slots = 2, 1000.0, 32
    regs = {"word_order": order, "dtype": "float32", "slots": slots}
    cfg, opts = validate({"table": {"sensors": k, "sample_rate_hz": rate, "block_size": 8},
                          "source": [{"driver": "modbus", "mode": "server", "port": 0,
                                      "registers": regs}],
                          "sink": [{"driver": "modbus", "mode": "server", "port": 0,
                                    "registers": regs}, {"driver": "memory"}]})
    p = Pipeline.from_config(cfg, opts)
    p.open()
    src_port = p.sources[0].io.port
    out_port = p.sinks[0].io.port
    writer = ModbusClient(host="127.0.0.1", port=src_port, auto_open=True, timeout=2)
    reader = ModbusClient(host="127.0.0.1", port=out_port, auto_open=True, timeout=2)
    tr = sim_truth(k, rate, 24)
    try:
        deadline = time.monotonic() + 5
        while p.sources[0].next is None and time.monotonic() < deadline:
            p.step(0.01)
        vps = 3 * k + 3
        for s in range(24):  # the independent client writes samples into quatd's ring
            vals = [*tr["body"][s].reshape(-1), *tr["angles"][s]]
            assert writer.write_multiple_registers(2 + (s % slots) * vps * 2,
                                                   _py_registers(vals, "float32", order))
            cnt = s + 1
            cnt_regs = [cnt >> 16, cnt & 0xFFFF]
            if order in ("CDAB", "DCBA"):
                cnt_regs = cnt_regs[::-1]
            if order in ("BADC", "DCBA"):
                cnt_regs = _swap_bytes(cnt_regs)
            assert writer.write_multiple_registers(0, cnt_regs)
            if s % 8 == 7:
                end = time.monotonic() + 5
                while p.counters.samples_out < s + 1 and time.monotonic() < end:
                    p.step(0.005)
        mem = p.sinks[1].arrays()
        np.testing.assert_array_equal(mem["seq"], np.arange(24))
        # and reads quatd's output ring back: uint16 tag and status, then world per slot
        oregs = 2 + 3 * k * 2
        for s in range(24):
            raw = reader.read_holding_registers(2 + (s % slots) * oregs, oregs)
            tag, status = _py_values(raw[:2], "uint16", order)
            assert (tag, status) == (s, 0)
            vals = _py_values(raw[2:], "float32", order)
            np.testing.assert_allclose(vals, mem["world"][s].reshape(-1), atol=1e-6)
            np.testing.assert_allclose(vals, tr["world"][s].reshape(-1), atol=1e-5)
    finally:
        writer.close()
        reader.close()
        p.close()


# --- fault: the controller dies and comes back -------------------------------------


@pytest.mark.process
def test_server_killed_and_restarted_mid_stream(tmp_path):
    port = free_port(socket.SOCK_STREAM)
    epoch = time.time() + 1.0

    def start() -> subprocess.Popen:
        return modbus_controller(port, 500, 1, 30, epoch)

    ctl = start()
    cfg, opts = validate({"table": {"sensors": 1, "sample_rate_hz": 500.0, "block_size": 4},
                          "assembler": {"reorder_window": 2},
                          "source": [{"driver": "modbus", "port": port, "timeout_s": 0.2,
                                      "reconnect_min_s": 0.05, "reconnect_max_s": 0.2,
                                      "registers": regmap(INPUT)}],
                          "sink": [{"driver": "memory"}]})
    p = Pipeline.from_config(cfg, opts)
    p.open()
    try:
        def run_for(seconds: float) -> None:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                p.step(0.01)

        run_for(2.0)
        before = p.counters.samples_out
        assert before > 300
        ctl.send_signal(signal.SIGKILL)
        ctl.wait(5)
        run_for(1.0)  # the pipeline keeps running while the controller is gone
        ctl = start()
        run_for(2.0)
    finally:
        ctl.send_signal(signal.SIGTERM)
        ctl.wait(5)
        p.close()
    c = p.sources[0].counters
    assert c.get("disconnects", 0) + c.get("timeouts", 0) >= 1 and c["reconnects"] >= 1
    out = p.sinks[0].arrays()
    assert p.counters.samples_out > before + 300  # resumed
    assert p.counters.gaps >= 200  # about a second at 500 Hz was lost, and counted
    flagged = out["seq"][(out["status"] & Status.GAP_BEFORE) != 0]
    assert len(flagged) >= 1
    assert np.all(np.diff(out["seq"]) > 0)
    tr = sim_truth(1, 500.0, int(out["seq"].max()) + 1)
    assert np.max(np.abs(out["world"] - tr["world"][out["seq"]])) <= 1e-5


def _controller_and_sink():
    """A simulated controller (1 sensor) and a quatd Modbus sink writing its output ring."""
    from quatd.drivers.modbus.sink import ModbusSink

    ctl = ModbusController(1, 100.0)
    ctl.open()
    cfg, opts = validate({"table": {"sensors": 1, "block_size": 8},
                          "source": [{"driver": "sim"}],
                          "sink": [{"driver": "modbus", "port": ctl.port,
                                    "registers": regmap(OUTPUT)}]})
    sink = ModbusSink(opts[("sink", 0)], cfg.table)
    sink.open()
    return ctl, sink


def test_output_ring_never_exposes_stale_slots_after_a_gap():
    """Samples lost between two blocks: their slots are written NO_SAMPLE, so a reader
    trusting the counter never gets an older sample's values (a bug the bench found)."""
    from quatd.stream.block import Block

    ctl, sink = _controller_and_sink()
    b = Block(8, 1)
    try:
        for first in [*range(0, 64, 8), 100]:  # 64 samples, then 36 lost, then 100..107
            b.n = 8
            b.seq[:] = np.arange(first, first + 8)
            b.world[:, 0, :] = b.seq[:, None] + np.array([0.1, 0.2, 0.3])
            sink.send(b)
            if first == 56:  # a full ring: the oldest slot is the next to be rewritten
                seq, _, world = ctl.pull()
                np.testing.assert_array_equal(seq, np.arange(1, 64))
        seq, status, world = ctl.pull()
    finally:
        sink.close()
        ctl.close()
    np.testing.assert_array_equal(seq, np.arange(100, 108))
    assert np.all(status == 0)
    np.testing.assert_allclose(world[:, 0, 0], seq + 0.1, atol=1e-5)


def test_a_late_landing_write_is_a_lost_sample_not_wrong_data():
    """A timed-out write the server executes after newer ones puts an older sample back in
    a slot; the slot's tag no longer matches the sample the counter says is there, so the
    reader drops and counts it instead of publishing the older sample's values."""
    from quatd.drivers.modbus.slots import slot_registers

    from quatd.stream.block import Block

    ctl, sink = _controller_and_sink()
    per = slot_registers(OUTPUT, 1, "out")
    addr = OUTPUT.data_address + 2 * per  # the slot of samples 2, 66, 130, ...
    b = Block(8, 1)
    try:
        for first in range(0, 72, 8):
            if first == 64:
                old = ctl.io.read("holding", addr, per)  # sample 2's write, delayed
                ctl.pull()
            b.n = 8
            b.seq[:] = np.arange(first, first + 8)
            b.world[:, 0, :] = b.seq[:, None] + np.array([0.1, 0.2, 0.3])
            sink.send(b)
        ctl.io.write(addr, old)  # ... lands after sample 66's
        seq, status, world = ctl.pull()
    finally:
        sink.close()
        ctl.close()
    np.testing.assert_array_equal(seq, [64, 65, *range(67, 72)])
    assert ctl.stale_slots == 1
    assert np.all(status == 0)
    np.testing.assert_allclose(world[:, 0, 0], seq + 0.1, atol=1e-5)


def test_a_source_never_reads_slots_a_block_writer_is_filling():
    """A controller that writes a block of samples before advancing its counter is
    rewriting slots that still look valid.  With ``write_ahead`` covering that block the
    source treats them as lost; the samples it returns are always the ones the slots held
    (the bug the overloaded Modbus bench found: slots 64 samples newer than their counter
    said, 0.0124 g off)."""
    from quatd.drivers.modbus.controller import RegisterMap
    from quatd.drivers.modbus.slots import Counter
    from quatd.drivers.modbus.source import ModbusSource

    ring = RegisterMap(counter_address=0, data_address=2, slots=16)
    ctl = ModbusController(1, 100.0, inputs=ring, server="quatd")  # answers batches
    ctl.open()
    got: dict[int, float] = {}

    class Into:
        def samples(self, seq, t, accel, angles, recv_ns=0):
            got.update({int(s): float(accel[i, 0, 0]) for i, s in enumerate(seq)})

    def push(first: int, n: int, counter: bool = True) -> None:
        seq = np.arange(first, first + n)
        body = np.zeros((n, 1, 3))
        body[:, 0, 0] = seq  # each sample's x is its own number
        if counter:
            ctl.push(seq, body, np.zeros((n, 3)))
        else:  # the data of a block whose counter update has not happened yet
            real = ctl.io.write
            ctl.io.write = lambda a, regs: True if a == ring.counter_address else real(a, regs)
            try:
                ctl.push(seq, body, np.zeros((n, 3)))
            finally:
                ctl.io.write = real
            ctl.written = first

    try:
        for write_ahead, expect_missing, ahead in ((4, set(range(16, 20)), 0), (1, {16}, 0),
                                                   (4, set(range(16, 20)), 4)):
            got.clear()
            ctl.io.write(ring.counter_address, Counter(ring).encode(0))
            cfg, opts = validate({"table": {"sensors": 1, "sample_rate_hz": 100.0},
                                  "source": [{"driver": "modbus", "port": ctl.port,
                                              "pipeline": 4 if ahead else 1,
                                              "registers": regmap(ring,
                                                                  write_ahead=write_ahead)}],
                                  "sink": [{"driver": "memory"}]})
            src = ModbusSource(opts[("source", 0)], cfg.table)
            src.open()
            push(0, 16)
            src._poll_ring(Into())  # the first poll only learns where the writer is
            if ahead:  # the pipelined poll: the counter and 4 expected slots in one batch
                src.recent.append(ahead)
            push(16, 16)  # counter 32: samples 16..31 wait, a full ring behind
            push(32, 4, counter=False)  # the writer is filling the slots of 16..19
            src._poll_ring(Into())
            while ahead and src.backlog:  # a batch of 4 at a time, as read() would go on
                src._poll_ring(Into())
            src.close()
            wrong = {s: v for s, v in got.items() if v != s}
            if write_ahead == 4:
                assert wrong == {}, wrong
                assert set(range(16, 32)) - set(got) == expect_missing
            else:  # a source told the writer fills one slot at a time is fooled
                assert set(wrong) == {17, 18, 19}
    finally:
        ctl.close()


def test_a_pipelined_source_that_fell_behind_catches_up_in_one_poll():
    """A pipelined poll reads the counter and the few slots it expects in one batch.  When
    the counter shows more, the rest come in the same poll: a source reading only what it
    expected each poll never caught up with a writer that got ahead of it (the bench at
    4096 Hz sat a whole ring behind, 20 ms late, losing half its samples)."""
    from quatd.drivers.modbus.controller import RegisterMap
    from quatd.drivers.modbus.source import ModbusSource

    ring = RegisterMap(counter_address=0, data_address=2, slots=64)
    ctl = ModbusController(1, 100.0, inputs=ring, server="quatd")
    ctl.open()
    got: list[int] = []

    class Into:
        def samples(self, seq, t, accel, angles, recv_ns=0):
            got.extend(int(s) for s in seq)

    def push(first: int, n: int) -> None:
        ctl.push(np.arange(first, first + n), np.zeros((n, 1, 3)), np.zeros((n, 3)))

    try:
        cfg, opts = validate({"table": {"sensors": 1, "sample_rate_hz": 100.0},
                              "source": [{"driver": "modbus", "port": ctl.port,
                                          "pipeline": 4, "poll_hz": 1e6,
                                          "registers": regmap(ring, write_ahead=1)}],
                              "sink": [{"driver": "memory"}]})
        src = ModbusSource(opts[("source", 0)], cfg.table)
        src.open()
        push(0, 2)
        assert src.read(Into(), 0.0) == 0  # the first poll learns where the writer is
        push(2, 2)
        assert src.read(Into(), 0.0) == 2 and list(src.recent) == [2]
        push(4, 40)  # the writer got 40 ahead; the next poll expects 2
        src.next_poll = 0.0
        assert src.read(Into(), 0.0) == 40
        assert got == list(range(2, 44))
        assert "missed_slots" not in src.counters and not src.backlog
        src.close()
    finally:
        ctl.close()


def test_write_ahead_must_leave_a_safe_slot():
    with pytest.raises(ConfigError, match="write_ahead"):
        validate({"table": {"sensors": 1, "block_size": 4},
                  "source": [{"driver": "modbus", "registers": {"slots": 8,
                                                                "write_ahead": 8}}],
                  "sink": [{"driver": "memory"}]})



_MODBUS_NO_JIT_AFTER_OPEN = """
import sys, time
import numpy as np
from numba.core.dispatcher import Dispatcher
from quatd.drivers.modbus import kernel as mk
from quatd.drivers.modbus.controller import ModbusController
from quatd.rotation import kernel
from quatd.stream.config import validate
from quatd.stream.pipeline import Pipeline
from tests.test_modbus import INPUT, OUTPUT, regmap

def signatures():
    return {f"{m.__name__}.{name}": len(fn.signatures) for m in (kernel, mk)
            for name, fn in vars(m).items() if isinstance(fn, Dispatcher)}

k, rate = 2, 1000.0
ctl = ModbusController(k, rate, server="quatd")
ctl.open()
common = {"driver": "modbus", "port": ctl.port, "timeout_s": 0.5, "pipeline": 4}
cfg, opts = validate({"table": {"sensors": k, "sample_rate_hz": rate, "block_size": 8,
                                "dtype": sys.argv[1]},
                      "source": [{**common, "registers": regmap(INPUT)}],
                      "sink": [{**common, "registers": regmap(OUTPUT)},
                               {"driver": "memory"}]})
p = Pipeline.from_config(cfg, opts)
p.open()
before = signatures()
# the first poll learns where the controller's writer is (what it held before is never
# published): poll once before the controller writes, or every block waits for the next
end = time.monotonic() + 5
while not p.sources[0].counters.get("polls") and time.monotonic() < end:
    p.step(0.005)
for s0 in range(0, 96, 8):
    seq = np.arange(s0, s0 + 8)
    ctl.push(seq, np.full((8, k, 3), 0.1), np.zeros((8, 3)))
    end = time.monotonic() + 5
    while p.counters.samples_out < s0 + 8 and time.monotonic() < end:
        p.step(0.005)
    ctl.pull()
assert p.counters.samples_out == 96, p.counters
p.close()
ctl.close()
print({k: v - before[k] for k, v in signatures().items() if v != before[k]})
"""


@pytest.mark.process
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_no_poll_or_block_waits_for_numba_after_open(dtype):
    """Building the Modbus source and sink loads every compiled call they make (codec,
    framing, slot rows, split) for the table's types: streaming through the pipelined
    ring afterwards loads or compiles nothing.  In a fresh interpreter."""
    out = subprocess.run([sys.executable, "-c", _MODBUS_NO_JIT_AFTER_OPEN, dtype], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "{}", out.stdout
