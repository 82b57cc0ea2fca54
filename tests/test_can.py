"""CAN and CAN FD end to end: simulator → CAN frames → quatd → CAN frames, decoded by
cantools (the oracle) and compared with the simulator's truth."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import tomllib
import uuid
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from quatd.drivers.can import kernel_filter as can_filter
from quatd.drivers.can import mcast as can_mcast
from quatd.drivers.can.sender import CanReadingsSender
from quatd.drivers.sim.source import SimSource

from quatd.service.control import query
from quatd.stream.config import validate
from quatd.stream.pipeline import Pipeline
from quatd.wire import mmsg
from quatd.wire.netaddr import set_rcvbuf
from tests.helpers import can_fd_config

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"


def shipped(name: str, bus: dict, **table) -> dict:
    data = tomllib.loads((CONFIG / name).read_text())
    for sec in data["source"] + data["sink"]:
        sec["bus"] = dict(bus)
    data["table"].update(table)
    return data


def world_frames(db, msgs: list[can.Message], k: int) -> dict[int, np.ndarray]:
    """seq → (k, 3) world vectors decoded by cantools from quatd's output frames."""
    out: dict[int, np.ndarray] = {}
    for m in msgs:
        try:
            dm = db.get_message_by_frame_id(m.arbitration_id)
        except KeyError:
            continue
        if dm.name == "WORLD_FD":
            v = dm.decode(m.data)
            out[v["SEQ"]] = np.array([[v[f"W{s}_{a}"] for a in "XYZ"] for s in range(k)])
        elif dm.name.startswith("WORLD_S"):
            v = dm.decode(m.data)
            s = int(dm.name[-1])
            out.setdefault(v["SEQ"], np.full((k, 3), np.nan))[s] = [v["X"], v["Y"], v["Z"]]
    return out


def run_virtual(config: str, samples: int, dbc: str, tol: float, order_kw=None):
    channel = f"quatd-test-{uuid.uuid4().hex[:8]}"
    bus = {"interface": "virtual", "channel": channel}
    data = shipped(config, bus, **(order_kw or {}))
    cfg, opts = validate(data, base_dir=CONFIG)
    p = Pipeline.from_config(cfg, opts)
    p.open()
    listener = can.Bus(interface="virtual", channel=channel)
    sender = CanReadingsSender(opts[("source", 0)], cfg.table,
                               bus=can.Bus(interface="virtual", channel=channel))
    _, sim_opts = validate({"table": cfg.table.model_dump(), "source": [
        {"driver": "sim", "realtime": False, "chunk": 8, "duration_s": samples /
         cfg.table.sample_rate_hz, "profile": "sine", "rotation_deg": 15.0}],
        "sink": [{"driver": "memory"}]})
    sim = SimSource(sim_opts[("source", 0)], cfg.table)
    got: list[can.Message] = []
    deadline = time.monotonic() + 60
    while not sim.finished and time.monotonic() < deadline:
        sim.read(sender, 0.0)
        for _ in range(20):
            if p.step(0.0) == 0:
                break
        while (m := listener.recv(0)) is not None:
            got.append(m)
    while p.counters.samples_out < samples and time.monotonic() < deadline:
        p.step(0.01)
    p.flush()
    while (m := listener.recv(0.05)) is not None:
        got.append(m)
    p.close()
    listener.shutdown()
    sender.close()
    db = cantools.database.load_file(str(CONFIG / dbc))
    w = world_frames(db, got, cfg.table.sensors)
    seqs = np.array(sorted(w))
    truth = sim.truth(seqs)
    return p, seqs, np.stack([w[s] for s in seqs]), truth


def test_can_fd_virtual_end_to_end():
    p, seqs, world, truth = run_virtual("can_fd.toml", 512, "table_fd.dbc", 1e-5)
    np.testing.assert_array_equal(seqs, np.arange(512))
    assert np.max(np.abs(world - truth["world"])) <= 1e-5  # float32 on the wire
    assert np.max(np.abs(truth["body"] - truth["world"])) > 0.05  # uncorrected is wrong
    c = p.sources[0].counters
    assert c["frames"] == 512 and c.get("unknown", 0) == 0
    assert p.sinks[0].counters["frames"] == 512


def test_classic_can_several_frames_per_sample_motorola_attitude():
    p, seqs, world, truth = run_virtual("can_classic.toml", 256, "table_classic.dbc", 2e-4)
    np.testing.assert_array_equal(seqs, np.arange(256))
    # int16 of 0.1 mg in and out, angles in 0.1 mrad: quantisation bounds the error
    assert np.max(np.abs(world - truth["world"])) <= 3e-4
    c = p.sources[0].counters
    assert c["frames"] == 256 * 5


def test_packed_samples_per_frame(tmp_path):
    """Two samples per FD frame, int16 Intel signals with scale and offset."""
    lines = ['VERSION ""', "", "NS_ :", "", "BS_:", "", "BU_: C Q", "",
             "BO_ 768 PACKED: 48 C"]
    b = 0
    for j in range(2):
        lines.append(f' SG_ SEQ_{j} : {b}|16@1+ (1,0) [0|0] "" Q')
        b += 16
        for a in ("X", "Y", "Z", "R", "P", "W"):
            lines.append(f' SG_ {a}_{j} : {b}|16@1- (0.0001,0.5) [0|0] "" Q')
            b += 16
    lines += ["", "BO_ 769 OUT: 8 Q", ' SG_ SEQ : 0|16@1+ (1,0) [0|0] "" C',
              ' SG_ X : 16|16@1- (0.0001,0) [0|0] "" C', ' SG_ Y : 32|16@1- (0.0001,0) [0|0] "" C',
              ' SG_ Z : 48|16@1- (0.0001,0) [0|0] "" C', ""]
    dbc = tmp_path / "packed.dbc"
    dbc.write_text("\n".join(lines))
    channel = f"quatd-test-{uuid.uuid4().hex[:8]}"
    bus = {"interface": "virtual", "channel": channel}
    frame_in = {"message": "PACKED", "seq": "SEQ", "samples": 2,
                "signals": {"X": "accel.0.x", "Y": "accel.0.y", "Z": "accel.0.z",
                            "R": "attitude.roll", "P": "attitude.pitch", "W": "attitude.yaw"}}
    frame_out = {"message": "OUT", "seq": "SEQ",
                 "signals": {"X": "world.0.x", "Y": "world.0.y", "Z": "world.0.z"}}
    cfg, opts = validate({"table": {"sensors": 1, "block_size": 4, "sample_rate_hz": 1000},
                          "source": [{"driver": "can", "dbc": str(dbc), "bus": bus,
                                      "frame": [frame_in]}],
                          "sink": [{"driver": "can", "dbc": str(dbc), "bus": bus,
                                    "frame": [frame_out]}, {"driver": "memory"}]})
    p = Pipeline.from_config(cfg, opts)
    p.open()
    sender = CanReadingsSender(opts[("source", 0)], cfg.table,
                               bus=can.Bus(interface="virtual", channel=channel))
    rng = np.random.default_rng(4)
    acc = rng.uniform(-1, 1, (64, 1, 3))
    ang = rng.uniform(-0.3, 0.3, (64, 3))
    sender.samples(np.arange(64), np.arange(64) / 1000, acc, ang)
    deadline = time.monotonic() + 20
    while p.counters.samples_out < 64 and time.monotonic() < deadline:
        p.step(0.01)
    p.close()
    sender.close()
    out = p.sinks[1].arrays()
    np.testing.assert_array_equal(out["seq"], np.arange(64))
    q_acc = np.round((acc - 0.5) / 1e-4) * 1e-4 + 0.5  # what the int16 signals carry
    q_ang = np.round((ang - 0.5) / 1e-4) * 1e-4 + 0.5
    from tests.conftest import scipy_apply

    np.testing.assert_allclose(out["world"], scipy_apply("body", q_ang, q_acc), atol=1e-9)
    assert p.sinks[0].counters["frames"] == 64


def test_bad_frames_are_counted_never_fatal():
    channel = f"quatd-test-{uuid.uuid4().hex[:8]}"
    data = shipped("can_fd.toml", {"interface": "virtual", "channel": channel})
    data["sink"] = [{"driver": "memory"}]
    cfg, opts = validate(data, base_dir=CONFIG)
    p = Pipeline.from_config(cfg, opts)
    p.open()
    tx = can.Bus(interface="virtual", channel=channel)
    tx.send(can.Message(arbitration_id=0x7FF, data=b"\x01\x02", is_extended_id=False))
    tx.send(can.Message(arbitration_id=0x100, data=bytes(12), is_fd=True,
                        is_extended_id=False))  # ACC_FD too short
    tx.send(can.Message(arbitration_id=0x200, data=bytes(64), is_fd=True,
                        is_extended_id=False))  # our own output ID
    tx.send(can.Message(is_error_frame=True))
    good = CanReadingsSender(opts[("source", 0)], cfg.table, bus=tx)
    good.sample(0, 0.0, np.zeros((4, 3)), 0.0, 0.0, 0.0)
    deadline = time.monotonic() + 10
    while p.counters.samples_in < 1 and time.monotonic() < deadline:
        p.step(0.01)
    c = dict(p.sources[0].counters)
    p.close()
    tx.shutdown()
    assert c["unknown"] == 1 and c["wrong_length"] == 1 and c["other_dbc"] == 1
    assert c["error_frames"] == 1 and c["frames"] == 1


def _reopening_pipeline(bus: dict):
    """The shipped CAN FD source on ``bus`` into a memory sink, reopening after 50 ms."""
    data = shipped("can_fd.toml", bus)
    data["sink"] = [{"driver": "memory"}]
    data["source"][0]["reopen_min_s"] = 0.05
    cfg, opts = validate(data, base_dir=CONFIG)
    p = Pipeline.from_config(cfg, opts)
    p.open()
    return cfg, opts, p


def test_bus_error_reopens_with_backoff(monkeypatch):
    channel = f"quatd-test-{uuid.uuid4().hex[:8]}"
    cfg, opts, p = _reopening_pipeline({"interface": "virtual", "channel": channel})
    src = p.sources[0]

    def boom(timeout=None):
        raise can.CanOperationError("bus-off")

    monkeypatch.setattr(src.handle.bus, "recv", boom)
    p.step(0.01)
    assert src.counters["bus_errors"] == 1 and src.handle.bus is None
    t0 = time.monotonic()
    while src.handle.bus is None and time.monotonic() - t0 < 5:
        p.step(0.02)
    assert src.counters["reopens"] == 1
    tx = can.Bus(interface="virtual", channel=channel)
    CanReadingsSender(opts[("source", 0)], cfg.table, bus=tx).sample(
        0, 0.0, np.zeros((4, 3)), 0.0, 0.0, 0.0)
    deadline = time.monotonic() + 5
    while p.counters.samples_in < 1 and time.monotonic() < deadline:
        p.step(0.01)
    p.close()
    tx.shutdown()
    assert p.counters.samples_in == 1


def test_config_errors_name_the_signal(tmp_path):
    data = shipped("can_fd.toml", {"interface": "virtual", "channel": "x"})
    data["source"][0]["frame"][0]["signals"]["NOPE"] = "accel.0.x"
    data["source"][0]["frame"][0]["signals"]["S0_Y"] = "accel.9.y"
    del data["source"][0]["frame"][0]["signals"]["YAW"]
    data["sink"][0]["frame"][0]["message"] = "MISSING"
    from quatd.stream.config import ConfigError

    with pytest.raises(ConfigError) as ei:
        validate(data, base_dir=CONFIG)
    text = "\n".join(ei.value.problems)
    assert "has no signal 'NOPE'" in text and "accel.9.y" in text
    assert "attitude.yaw" in text and "no message 'MISSING'" in text


# --- two processes over udp_multicast -----------------------------------------------


@pytest.mark.process
def test_can_fd_between_processes_over_udp_multicast(tmp_path, multicast_on_loopback):
    port = 42000 + os.getpid() % 1000
    group = "239.74.163.9"
    text = can_fd_config(group, port)
    text = text.replace("[assembler]", f'[daemon]\ncontrol_socket = "{tmp_path}/c.sock"\n\n'
                        "[assembler]")
    cfg_path = tmp_path / "can.toml"
    cfg_path.write_text(text)
    cfg, opts = validate(tomllib.loads(text))
    bus = {"interface": "udp_multicast", "channel": group, "port": port, "fd": True}
    listener = can.Bus(**bus)
    # the listener also gets every input frame and drains only every 64 samples: with the
    # default receive buffer (~200 datagrams) a late drain here loses frames quatd sent
    set_rcvbuf(can_filter.bus_socket(listener), 16 << 20)
    sender = CanReadingsSender(opts[("source", 0)], cfg.table, bus=can.Bus(**bus))
    proc = subprocess.Popen([sys.executable, "-m", "quatd.cli", "run", "--config",
                             str(cfg_path)], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        # wait until quatd answers: send sample 0 until a WORLD frame comes back
        _, sim_opts = validate({"table": cfg.table.model_dump(), "source": [
            {"driver": "sim", "profile": "sine", "rotation_deg": 15.0}],
            "sink": [{"driver": "memory"}]})
        sim = SimSource(sim_opts[("source", 0)], cfg.table)
        n = 2048
        tr = sim.truth(np.arange(n))
        got: dict[int, np.ndarray] = {}
        db = cantools.database.load_file(str(CONFIG / "table_fd.dbc"))
        deadline = time.monotonic() + 60
        while proc.poll() is None and time.monotonic() < deadline:  # starting (JIT, bus)
            try:  # its control socket answers once the loop runs
                query(str(tmp_path / "c.sock"), timeout=1.0)
                break
            except OSError:
                time.sleep(0.1)
        assert proc.poll() is None and time.monotonic() < deadline
        t0 = time.perf_counter()
        for s in range(n):  # real time at 4096 Hz, in blocks of 8
            if s % 8 == 0:
                while time.perf_counter() - t0 < s / 4096:
                    time.sleep(0.0005)
            a = tr["angles"][s]
            sender.sample(s, s / 4096, tr["body"][s], float(a[0]), float(a[1]), float(a[2]))
            if s % 64 == 63:
                got |= world_frames(db, _drain_bus(listener), 4)
        end = time.monotonic() + 5
        while len(got) < n and time.monotonic() < end:
            got |= world_frames(db, _drain_bus(listener, 0.05), 4)
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
        listener.shutdown()
        sender.close()
    assert proc.returncode == 0, err
    seqs = np.array(sorted(got))
    np.testing.assert_array_equal(seqs, np.arange(n))
    world = np.stack([got[s] for s in seqs])
    assert np.max(np.abs(world - tr["world"])) <= 1e-5


def _drain_bus(bus: can.BusABC, first_timeout: float = 0.0) -> list[can.Message]:
    out = []
    m = bus.recv(first_timeout)
    while m is not None:
        out.append(m)
        m = bus.recv(0)
    return out


def test_fast_path_socket_failure_reopens_the_bus(multicast_on_loopback):
    """On udp_multicast the socket-level reader is used; a failing socket is a bus error:
    counted, the bus closed and reopened with backoff, and frames flow again."""
    port = 44000 + os.getpid() % 900
    bus = {"interface": "udp_multicast", "channel": "239.74.163.13", "port": port, "fd": True}
    cfg, opts, p = _reopening_pipeline(bus)
    src = p.sources[0]
    tx = can.Bus(**bus)
    sender = CanReadingsSender(opts[("source", 0)], cfg.table, bus=tx)
    try:
        sender.sample(0, 0.0, np.zeros((4, 3)), 0.0, 0.0, 0.0)
        deadline = time.monotonic() + 5
        while p.counters.samples_in < 1 and time.monotonic() < deadline:
            p.step(0.01)
        assert isinstance(src._rx.__self__, can_mcast.FastReader)  # the fast path is on
        src._rx.__self__.sock.close()  # the socket fails under the reader
        p.step(0.01)
        assert src.counters["bus_errors"] == 1 and src.handle.bus is None
        deadline = time.monotonic() + 5
        while src.handle.bus is None and time.monotonic() < deadline:
            p.step(0.02)
        assert src.counters["reopens"] == 1
        sender.sample(1, 1 / 4096, np.zeros((4, 3)), 0.0, 0.0, 0.0)
        deadline = time.monotonic() + 5
        while p.counters.samples_in < 2 and time.monotonic() < deadline:
            p.step(0.01)
        assert p.counters.samples_in == 2
    finally:
        p.close()
        tx.shutdown()


def test_fast_path_send_failures_are_counted_and_reopen_the_bus(multicast_on_loopback):
    from quatd.drivers.can.sink import CanSink

    from quatd.stream.block import Block

    port = 44000 + os.getpid() % 900 + 1
    bus = {"interface": "udp_multicast", "channel": "239.74.163.14", "port": port, "fd": True}
    data = shipped("can_fd.toml", bus)
    data["sink"][0]["reopen_min_s"] = 0.05
    cfg, opts = validate(data, base_dir=CONFIG)
    sink = CanSink(opts[("sink", 0)], cfg.table)
    sink.open()
    listener = can.Bus(**bus)
    b = Block(8, 4)
    b.n = 8
    try:
        sink.send(b)
        assert sink.counters["frames"] == 8
        writer = sink._tx[0][1]
        assert writer is not None  # the fast path is on
        writer.sock.close()
        for _ in range(4):  # 32 refused frames in a row: the bus is treated as failed
            sink.send(b)
        assert sink.counters["dropped"] == 32 and sink.counters["bus_errors"] == 1
        assert sink.handle.bus is None
        sink.send(b)  # while it is down: the block is dropped and counted
        assert sink.counters["dropped_blocks"] == 1
        while listener.recv(0) is not None:  # forget the first block's frames
            pass
        while sink.handle.wait_s() > 0:  # the reopen is due at a known time (50 ms)
            time.sleep(sink.handle.wait_s())
        sink.send(b)  # reopened after the backoff
        assert sink.counters["reopens"] == 1 and sink.counters["frames"] == 16
        got = [m for m in iter(lambda: listener.recv(1.0), None) if m.arbitration_id ==
               sink.layouts[0].frame_id][:8]
        assert len(got) == 8
    finally:
        sink.close()
        listener.shutdown()


def _source_holding_five_samples(**source_opts):
    """The shipped CAN FD source on a fresh virtual bus on which samples 0..4 (every value
    of sample s equal to s) are waiting; returns (cfg, source, the sender's bus)."""
    from quatd.drivers.can.source import CanSource

    channel = f"quatd-test-{uuid.uuid4().hex[:8]}"
    data = shipped("can_fd.toml", {"interface": "virtual", "channel": channel})
    data["source"][0].update(source_opts)
    cfg, opts = validate(data, base_dir=CONFIG)
    src = CanSource(opts[("source", 0)], cfg.table)
    src.open()
    tx = can.Bus(interface="virtual", channel=channel)
    sender = CanReadingsSender(opts[("source", 0)], cfg.table, bus=tx)
    for s in range(5):
        sender.sample(s, 0.0, np.full((4, 3), float(s)), 0.0, 0.0, 0.0)
    return cfg, src, tx


@pytest.mark.parametrize("time_source", ["counter", "receive"])
def test_frames_read_together_keep_their_sample_times(time_source):
    """Several whole-sample frames in one read go to the assembler in one call; each
    sample keeps its own counter and time (counter / rate, or its frame's receive time)."""
    cfg, src, tx = _source_holding_five_samples(time_source=time_source)
    got: list = []

    class Into:  # records what the source hands over
        def samples(self, seq, t, accel, angles, recv_ns=0):
            got.append((seq.copy(), t.copy(), accel[:, 0, 0].copy()))

        def wanted(self):
            return 64

    try:
        assert src.read(Into(), 1.0) == 5  # the virtual bus holds all five: one read
    finally:
        src.close()
        tx.shutdown()
    (seq, t, x), = got
    np.testing.assert_array_equal(seq, np.arange(5))
    assert src.whole_per_frame == 1
    np.testing.assert_array_equal(x, np.arange(5.0))
    if time_source == "counter":
        np.testing.assert_allclose(t, np.arange(5) / cfg.table.sample_rate_hz)
    else:  # the virtual bus stamps each frame when it is sent
        assert np.all(np.diff(t) >= 0) and abs(t[0] - time.time()) < 60


def test_a_read_stops_at_the_frame_that_completes_the_block():
    """With whole-sample frames a read takes no more frames than the block still wants, so
    the block is published before the socket is asked for more; the rest come next read."""
    _, src, tx = _source_holding_five_samples()
    got: list[int] = []

    class Into:
        def samples(self, seq, t, accel, angles, recv_ns=0):
            got.extend(int(s) for s in seq)

        def sample(self, seq, t, values, roll, pitch, yaw, recv_ns=0):
            got.append(seq)

        def wanted(self):
            return 3

    try:
        assert src.read(Into(), 1.0) == 3
        assert src.read(Into(), 1.0) == 2
    finally:
        src.close()
        tx.shutdown()
    assert got == [0, 1, 2, 3, 4]


def _multicast_pipeline(group: str, port: int, daemon: dict, **table):
    """The shipped CAN FD source on udp_multicast ``group:port`` into a memory sink, opened;
    returns (pipeline, a bus to send on, a sender of input frames on it)."""
    bus = {"interface": "udp_multicast", "channel": group, "port": port, "fd": True}
    data = shipped("can_fd.toml", bus, **table)
    data["sink"] = [{"driver": "memory"}]
    data["daemon"] = daemon
    cfg, opts = validate(data, base_dir=CONFIG)
    p = Pipeline.from_config(cfg, opts)
    p.open()
    tx = can.Bus(**bus)
    return p, tx, CanReadingsSender(opts[("source", 0)], cfg.table, bus=tx)


def _paced_can_run(coalesce: bool, port: int, n: int = 256, rate: float = 1024.0):
    """Send ``n`` CAN FD samples paced at ``rate`` over udp_multicast to an in-process
    pipeline; returns (steps that handled frames, output seq)."""
    import threading

    p, tx, sender = _multicast_pipeline("239.74.163.15", port, {"coalesce_wakeups": coalesce},
                                        sample_rate_hz=rate)

    def send() -> None:
        t0 = time.perf_counter()
        for s in range(n):
            while (wait := t0 + s / rate - time.perf_counter()) > 0:
                time.sleep(wait)
            sender.sample(s, s / rate, np.zeros((4, 3)), 0.0, 0.0, 0.0)

    th = threading.Thread(target=send)
    wakes = 0
    try:
        th.start()
        deadline = time.monotonic() + 20
        while p.counters.samples_out < n and time.monotonic() < deadline:
            wakes += p.step(0.05) > 0
        th.join()
    finally:
        p.close()
        tx.shutdown()
    return wakes, p.sinks[0].arrays()["seq"]


@pytest.mark.skipif(not mmsg.BatchReceiver.available,
                    reason="no recvmmsg")
@pytest.mark.process
def test_batch_reads_take_a_block_in_two_wakes_and_lose_nothing(multicast_on_loopback):
    """With coalescing, all but a block's last frame arrive in one kernel wait
    (``read_batch``) and the last one in the same step's ``select``: one step per block
    instead of one per frame (the sleep-based coalescing that is used without batch reads
    takes about 3)."""
    port = 44950 + os.getpid() % 40
    wakes_on, seq_on = _paced_can_run(True, port)
    wakes_off, seq_off = _paced_can_run(False, port + 50)
    np.testing.assert_array_equal(seq_on, np.arange(256))
    np.testing.assert_array_equal(seq_off, np.arange(256))
    blocks = 256 // 8
    # the frames were paced: without coalescing the loop woke for most of them (6-8 a
    # block on a quiet machine; at least twice a block when a machine busy beyond its cores
    # bunches the sending thread's frames)
    assert wakes_off >= 2 * blocks, (wakes_on, wakes_off)
    assert wakes_on <= 1.5 * blocks, (wakes_on, wakes_off)


def test_a_stream_stopping_mid_block_ends_the_batch_read_and_the_block_is_flushed(
        multicast_on_loopback):
    """The batch read waits in the kernel only until 3 periods (>= 1 ms) pass without a
    frame: a controller that stops mid-block leaves the loop free, and the partial block is
    delivered after ``idle_flush_s`` as without batching."""
    port = 44900 + os.getpid() % 40
    p, tx, sender = _multicast_pipeline("239.74.163.16", port, {"idle_flush_s": 0.1})
    try:
        for s in range(5):
            sender.sample(s, s / 4096, np.zeros((4, 3)), 0.0, 0.0, 0.0)
        t0 = time.monotonic()
        steps = []
        while p.counters.blocks < 1 and time.monotonic() - t0 < 5:  # delivered, not held
            s0 = time.monotonic()
            p.step(0.02)
            steps.append(time.monotonic() - s0)
        took = time.monotonic() - t0
    finally:
        p.close()
        tx.shutdown()
    np.testing.assert_array_equal(p.sinks[0].arrays()["seq"], np.arange(5))
    assert 0.1 <= took < 1.0
    assert max(steps) < 0.5  # no step held the loop much beyond its own timeout


def _frame_script(seed: int, n: int = 400) -> list[tuple]:
    """A stream as a controller on a bad day sends it: mostly the next sample in sequence,
    with gaps, duplicates, swapped pairs, NaN readings, short frames, unknown ids and a
    counter restart, across the 16-bit counter's wrap."""
    rng = np.random.default_rng(seed)
    script, s = [], 65_536 - 150
    while len(script) < n:
        r = rng.random()
        values = rng.normal(size=(4, 3))
        angles = rng.uniform(-0.4, 0.4, 3)
        if r < 0.05:
            s += int(rng.integers(1, 4))  # a gap
        elif r < 0.10 and script:
            script.append(script[-1])  # a duplicate
            continue
        elif r < 0.15:  # two samples swapped
            script.append(("sample", s + 1, rng.normal(size=(4, 3)), angles))
            script.append(("sample", s, values, angles))
            s += 2
            continue
        elif r < 0.20:
            values[rng.integers(4), rng.integers(3)] = np.nan
        elif r < 0.23:
            script.append(("short", s))
            s += 1
            continue
        elif r < 0.25:
            script.append(("unknown", s))
            continue
        if len(script) == 4 * n // 5:
            s -= 5000  # the controller restarted its counter
        script.append(("sample", s, values, angles))
        s += 1
    return script


@pytest.mark.parametrize(("seed", "block"), [(1, 4), (2, 4), (3, 1)])
def test_writing_in_order_samples_straight_into_the_block_changes_nothing(seed, block,
                                                                          monkeypatch):
    """The frame that completes a block is decoded straight into it when it is the next in
    sequence (``cc.decode_sample``); for any stream the published blocks (every value, time
    and status bit) and every counter equal those of the general path, frame for frame."""
    from quatd.drivers.can import codec as cc

    written = []
    real = cc.decode_sample

    def spy(*args):
        ok = real(*args)
        written.append(ok)
        return ok

    monkeypatch.setattr(cc, "decode_sample", spy)
    script = _frame_script(seed)
    runs = []
    for direct in (True, False):
        channel = f"quatd-test-{uuid.uuid4().hex[:8]}"
        data = shipped("can_fd.toml", {"interface": "virtual", "channel": channel},
                       block_size=block)
        data["sink"] = [{"driver": "memory"}]
        # the script's restart is sent at once: confirmed by its second sample
        data.setdefault("assembler", {})["restart_confirm_s"] = 1e-9
        cfg, opts = validate(data, base_dir=CONFIG)
        p = Pipeline.from_config(cfg, opts)
        p.open()
        src = p.sources[0]
        if not direct:
            src.direct_time = None
        tx = can.Bus(interface="virtual", channel=channel)
        sender = CanReadingsSender(opts[("source", 0)], cfg.table, bus=tx)
        lay = sender.layouts[0]
        try:
            for ev in script:
                if ev[0] == "sample":
                    _, s, values, angles = ev
                    sender.sample(s, 0.0, values, *angles)
                else:
                    tx.send(can.Message(arbitration_id=lay.frame_id if ev[0] == "short"
                                        else 0x7FE, is_extended_id=False, is_fd=True,
                                        data=bytes(12)))
                p.step(0.0)
        finally:
            p.close()
            tx.shutdown()
        runs.append((p.sinks[0].arrays(), p.counters.as_dict(), dict(src.counters)))
    (fast, fast_counts, fast_src), (slow, slow_counts, slow_src) = runs
    for key in ("seq", "t", "world", "accel", "status"):
        np.testing.assert_array_equal(fast[key], slow[key], err_msg=key)
    assert fast_counts == slow_counts and fast_src == slow_src
    assert len(fast["seq"]) > 300 and fast_counts["gaps"] and fast_counts["duplicates"]
    assert fast_counts["invalid"] and fast_src["wrong_length"] and fast_src["unknown"]
    assert sum(written) > 20 and not all(written)  # the direct path ran, and declined


def test_bound_kernels_are_only_called_with_the_types_they_were_bound_to(monkeypatch):
    """``quatd.rotation.compiled.bind`` skips Numba's type dispatch, and the entry point it returns
    does not refuse an array of the wrong dimensions or layout.  Run CAN in → quatd → CAN
    out through a bad-day stream with a ``bind`` that checks every call's argument types
    against the bound signature: the CAN source, sink and corrector must never pass others."""
    from quatd.rotation import compiled

    real_bind = compiled.bind
    calls: dict[str, int] = {}
    wrong: list[str] = []  # recorded, not raised: the pipeline counts a sink's exceptions

    def checking_bind(fn, *args):
        entry = real_bind(fn, *args)
        bound = compiled.signature(args)
        name = getattr(fn, "__name__", repr(fn))

        def checked(*call_args):
            got = compiled.signature(call_args)
            if got != bound:
                wrong.append(f"{name}: bound to {bound}, called with {got}")
            calls[name] = calls.get(name, 0) + 1
            return entry(*call_args)
        return checked

    monkeypatch.setattr(compiled, "bind", checking_bind)
    channel = f"quatd-test-{uuid.uuid4().hex[:8]}"
    cfg, opts = validate(shipped("can_fd.toml", {"interface": "virtual", "channel": channel},
                                 block_size=4), base_dir=CONFIG)
    p = Pipeline.from_config(cfg, opts)
    p.open()
    tx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    sender = CanReadingsSender(opts[("source", 0)], cfg.table, bus=tx)
    lay = sender.layouts[0]
    try:
        for ev in _frame_script(4):
            if ev[0] == "sample":
                sender.sample(ev[1], 0.0, ev[2], *ev[3])
            else:
                tx.send(can.Message(arbitration_id=lay.frame_id if ev[0] == "short" else 0x7FE,
                                    is_extended_id=False, is_fd=True, data=bytes(12)))
            p.step(0.0)
    finally:
        p.close()
        tx.shutdown()
    assert not wrong, wrong[:3]
    assert p.counters.blocks > 50 and p.sinks[0].counters["frames"] > 200
    assert p.counters.sink_errors == 0
    for name in ("decode", "decode_sample", "stage_and_encode", "correct_block"):
        assert calls.get(name, 0) > 20, (name, calls)


def test_decode_sample_writes_the_row_only_for_the_expected_counter():
    """``cc.decode_sample`` decodes like ``cc.decode`` and writes accelerations and scaled
    angles into the block row only when the frame carries the expected counter."""
    from quatd.drivers.can import codec as cc
    from quatd.drivers.can.layout import compile_layouts

    from quatd.stream.block import Block

    channel = f"quatd-test-{uuid.uuid4().hex[:8]}"
    _, opts = validate(shipped("can_fd.toml", {"interface": "virtual", "channel": channel}),
                         base_dir=CONFIG)
    lay = compile_layouts(opts[("source", 0)], 4, "in")[0][0]
    rng = np.random.default_rng(5)
    lay.values[0, :15] = rng.normal(size=15)
    lay.values[0, 15] = 77  # the counter
    bits = np.zeros(1, np.uint64)
    cc.encode(lay.values, 1, lay.sigs, lay.length, bits, lay.payloads)
    want = np.zeros_like(lay.values)
    cc.decode(lay.payloads, 1, lay.length, lay.sigs, bits, want)
    b = Block(4, 4, "float32")
    assert not cc.decode_sample(lay.payloads, lay.length, lay.sigs, bits, lay.values, 15,
                                78.0, 2.0, 2, b.accel, b.angles)
    assert not b.accel.any() and not b.angles.any()
    np.testing.assert_array_equal(lay.values[0], want[0])
    assert cc.decode_sample(lay.payloads, lay.length, lay.sigs, bits, lay.values, 15, 77.0,
                            2.0, 2, b.accel, b.angles)
    np.testing.assert_array_equal(b.accel[2], want[0, :12].reshape(4, 3).astype(np.float32))
    np.testing.assert_array_equal(b.angles[2], want[0, 12:15] * 2.0)
    assert not b.accel[[0, 1, 3]].any() and not b.angles[[0, 1, 3]].any()


_NO_JIT_AFTER_OPEN = """
import sys, uuid
import can, numpy as np
from numba.core.dispatcher import Dispatcher
from quatd.drivers.can import codec as can_codec
from quatd.drivers.can.sender import CanReadingsSender
from quatd.rotation import kernel
from quatd.stream.config import validate
from quatd.stream.pipeline import Pipeline
from tests.test_can import CONFIG, shipped

def signatures():
    return {f"{m.__name__}.{name}": len(fn.signatures) for m in (kernel, can_codec)
            for name, fn in vars(m).items() if isinstance(fn, Dispatcher)}

channel = f"quatd-test-{uuid.uuid4().hex[:8]}"
data = shipped("can_fd.toml", {"interface": "virtual", "channel": channel}, block_size=4,
               dtype=sys.argv[1])
cfg, opts = validate(data, base_dir=CONFIG)
p = Pipeline.from_config(cfg, opts)
p.open()
tx = can.Bus(interface="virtual", channel=channel)
sender = CanReadingsSender(opts[("source", 0)], cfg.table, bus=tx)
sender.encoder.encode(sender.layouts[0], 1)  # the test's controller encodes: not quatd
before = signatures()
for s in [*range(9), 8, *range(11, 20)]:  # a duplicate of 8, then 9 and 10 missing
    sender.sample(s, 0.0, np.full((4, 3), 0.1), 0.1, 0.0, 0.0)
    p.step(0.0)
p.close()
tx.shutdown()
c = p.counters
assert c.blocks >= 4 and c.duplicates >= 1 and c.gaps == 2, c
late = {k: v - before[k] for k, v in signatures().items() if v != before[k]}
print(late)
"""


@pytest.mark.process
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_no_sample_waits_for_numba_after_open(dtype):
    """Opening the pipeline loads every compiled call the CAN data path makes for its types
    (the direct path, the general path, correction and encoding): streaming afterwards —
    in order, with a duplicate and a gap — loads or compiles nothing (the first block once
    waited 8 ms for ``decode_sample`` to load from the cache).  In a fresh interpreter, so
    that no other test has loaded them first."""
    out = subprocess.run([sys.executable, "-c", _NO_JIT_AFTER_OPEN, dtype], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "{}", out.stdout
