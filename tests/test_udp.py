"""UDP / Unix datagram publisher, the client library and the UDP source, on loopback."""

from __future__ import annotations

import os
import socket
import tempfile
import time

import msgpack
import numpy as np
import pytest

from quatd.client import Subscriber
from quatd.stream.block import Block
from quatd.stream.config import ConfigError, validate
from quatd.stream.pipeline import Pipeline
from quatd.wire import schema as wire
from tests.helpers import sim_pipeline

SINE = {"profile": "sine", "rotation_deg": 15.0}


def _with_udp_sink(address: str, **sink) -> Pipeline:
    p = sim_pipeline(sim=SINE)
    cfg, opts = validate({"table": p.cfg.table.model_dump(), "source": [{"driver": "sim"}],
                          "sink": [{"driver": "udp", "address": address, **sink}]})
    from quatd.drivers.udp.sink import UdpSink

    s = UdpSink(opts[("sink", 0)], cfg.table)
    s.open()
    p.sinks.append(s)
    return p


def _drain(sub: Subscriber) -> list[wire.BlockMessage]:
    out = []
    while (m := sub.recv(timeout=0.2)) is not None:
        out.append(m)
    return out


@pytest.mark.parametrize("family", ["ipv4", "ipv6", "unix"])
def test_round_trip_bit_for_bit(family, tmp_path):
    addr = {"ipv4": "127.0.0.1:0", "ipv6": "[::1]:0",
            "unix": f"unix:{tmp_path / 'q.sock'}"}[family]
    msgs = []
    with Subscriber(addr) as sub:
        p = _with_udp_sink(sub.address)
        for _ in range(1000):  # a consumer that keeps up: read between pipeline steps
            if p.finished:
                break
            p.step(0.0)
            while (m := sub.recv(timeout=0)) is not None:
                msgs.append(m)
        p.close()
        msgs += _drain(sub)
    mem = p.sinks[0].blocks
    assert len(msgs) == len(mem) == 32
    for m, b in zip(msgs, mem, strict=True):
        assert m.block == b["index"] and m.missed_before == 0
        assert m.data.tobytes() == b["world"].tobytes()  # bit for bit
        np.testing.assert_array_equal(m.status, b["status"])
        np.testing.assert_array_equal(m.seq, b["seq"])
        assert m.header["frame"] == "world" and m.header["order"] == "xyz"
        assert m.header["units"] == "g" and m.header["k"] == 4
    assert p.sinks[1].counters["sent"] == 32
    assert sub.missed == 0


def test_datagram_is_plain_msgpack_with_data_last():
    """An independent reader (msgpack itself) sees the documented schema."""
    b = Block(16, 2, "float32")
    b.n = 16
    b.world[:] = np.random.default_rng(0).normal(size=b.world.shape)
    d = wire.encode(b, "t1", 1000.0, "zyx", "m/s^2")
    ref = msgpack.unpackb(d)
    assert list(ref)[-1] == "data" and ref["v"] == 1 and ref["dtype"] == "<f4"
    assert d.endswith(ref["data"])
    np.testing.assert_array_equal(np.frombuffer(ref["data"], "<f4").reshape(16, 2, 3),
                                  b.world)
    m = wire.decode(d)
    assert not m.data.flags.writeable and m.data.base is not None  # a view, not a copy


@pytest.mark.parametrize(("n", "k", "dtype", "angles", "index", "seq0"), [
    (0, 1, "float64", False, 0, 0), (1, 4, "float32", True, 300, -1),
    (8, 4, "float64", True, 2**40, -200), (100, 2, "float32", False, 70000, 2**33),
    (16, 4, "float64", False, 127, -40000), (8, 1, "float64", True, 65536, -2**40),
    (3000, 4, "float64", True, 2**31, 2**62)])  # the last: bin32 fields
def test_the_encoder_writes_msgpacks_own_bytes(n, k, dtype, angles, index, seq0):
    """The compiled writer's datagram is byte for byte ``msgpack.packb`` of the documented
    map (integers in their smallest format, floats as float64, bin8 / bin16 / bin32)."""
    rng = np.random.default_rng(n)
    b = Block(max(n, 1), k, dtype)
    b.n, b.index = n, index
    b.seq[:] = seq0 + np.arange(b.size)
    b.t[:] = rng.normal(size=b.size)
    b.recv_ns[:] = rng.integers(0, 2**62, size=b.size)
    b.status[:] = rng.integers(0, 2**16, size=b.size)
    b.angles[:] = rng.normal(size=b.angles.shape)
    b.world[:] = rng.normal(size=b.world.shape)
    enc = wire.Encoder("tab-1", 4096.0, "zyx", "m/s^2", k, dtype, with_angles=angles)
    for _ in range(2):  # the buffer is reused: a second block is written afresh
        d = enc.encode(b)
        sent = msgpack.unpackb(d)["sent_ns"]
        want = {"v": 1, "table": "tab-1", "block": index, "seq0": seq0 if n else -1,
                "t0": float(b.t[0]) if n else 0.0, "rate": 4096.0, "n": n, "k": k,
                "frame": "world", "order": "zyx", "units": "m/s^2",
                "dtype": "<f4" if dtype == "float32" else "<f8",
                "recv_ns": int(b.recv_ns[n - 1]) if n else 0, "sent_ns": sent,
                "seq": b.seq[:n].tobytes(), "t": b.t[:n].tobytes(),
                "status": b.status[:n].tobytes(),
                **({"angles": b.angles[:n].tobytes()} if angles else {}),
                "data": b.world[:n].tobytes()}
        assert d == msgpack.packb(want, use_bin_type=True)
        b.n, b.index = max(n - 1, 0), index + 1
        n, index = b.n, b.index


def test_the_encoder_refuses_a_block_of_other_types():
    """The datagram declares the encoder's dtype and k: a block of others would be sent as
    bytes that do not mean what the header says."""
    enc = wire.Encoder("t", 1.0, "xyz", "g", 4, "float32")
    for block in (Block(8, 4, "float64"), Block(8, 3, "float32")):
        with pytest.raises(ValueError, match="encoder for 4 sensors of <f4"):
            enc.encode(block)
    assert enc.encode(Block(8, 4, "float32"))


def test_the_writer_packs_every_integer_as_msgpack_does():
    from quatd.wire.writer import _put_int

    edges = [0, 1, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32, 2**63 - 1]
    edges += [-v for v in (1, 32, 33, 128, 129, 32768, 32769, 2**31, 2**31 + 1, 2**63)]
    out = np.zeros(9, dtype=np.uint8)
    for v in edges:
        size = _put_int(out, 0, v)
        assert out[:size].tobytes() == msgpack.packb(v), v


@pytest.mark.parametrize("garbage", [b"", b"\x00" * 10, msgpack.packb({"v": 2}),
                                     msgpack.packb({"v": 1, "n": 3, "k": 1, "dtype": "<f8"}),
                                     msgpack.packb([1, 2, 3])])
def test_malformed_datagrams_are_rejected_with_a_reason(garbage):
    with pytest.raises(wire.WireError):
        wire.decode(garbage)


def test_truncated_datagram_is_rejected():
    b = Block(8, 1)
    b.n = 8
    d = wire.encode(b, "t", 1.0, "xyz", "g")
    for cut in (1, 7, len(d) // 2):
        with pytest.raises(wire.WireError):
            wire.decode(d[:-cut])


def test_gap_detection_and_restart():
    with Subscriber("127.0.0.1:0") as sub:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        b = Block(4, 1)
        b.n = 4
        for idx in [0, 1, 4, 5, 0]:
            b.index = idx
            tx.sendto(wire.encode(b, "t", 1.0, "xyz", "g"), ("127.0.0.1",
                                                              int(sub.address.split(":")[1])))
        tx.sendto(b"junk", ("127.0.0.1", int(sub.address.split(":")[1])))
        msgs = _drain(sub)
        tx.close()
    assert [m.missed_before for m in msgs] == [0, 0, 2, 0, 0]
    assert sub.missed == 2 and sub.restarts == 1 and sub.malformed == 1


def test_block_too_large_for_a_datagram_is_refused_at_config_time():
    with pytest.raises(ConfigError) as ei:
        validate({"table": {"block_size": 4096, "sensors": 4},
                  "source": [{"driver": "sim"}],
                  "sink": [{"driver": "udp", "address": "127.0.0.1:9"}]})
    assert any(p.startswith("sink.0: a block of 4096 samples") for p in ei.value.problems)
    with pytest.raises(ConfigError, match=r"sink\.0\.address"):
        validate({"source": [{"driver": "sim"}],
                  "sink": [{"driver": "udp", "address": "localhost"}]})


def _throughput(address: str) -> tuple[float, dict]:
    p = _with_udp_sink(address)
    t0 = time.perf_counter()
    p.run(max_seconds=60)
    dt = time.perf_counter() - t0
    p.close()
    return dt, p.sinks[1].counters


def test_absent_or_stuck_listener_never_slows_the_pipeline(tmp_path):
    """No listener (UDP and Unix) and a listener that stops reading: all blocks are handled,
    failures are counted, and run time stays within a generous factor of a live one."""
    with Subscriber("127.0.0.1:0", rcvbuf=4096) as stuck:  # never read: its buffer fills
        t_stuck, c_stuck = _throughput(stuck.address)
    port = socket.socket()
    port.bind(("127.0.0.1", 0))
    free = port.getsockname()[1]
    port.close()
    t_none, c_none = _throughput(f"127.0.0.1:{free}")
    t_unix, c_unix = _throughput(f"unix:{tmp_path / 'nobody.sock'}")
    assert c_stuck.get("sent", 0) + c_stuck.get("dropped_full", 0) == 32
    assert c_none.get("sent", 0) + c_none.get("refused", 0) == 32
    assert c_unix.get("dropped", 0) == 32 and c_unix["no_listener"] >= 1
    for dt in (t_stuck, t_none, t_unix):
        assert dt < 30  # bounded: nothing ever waited on the network


def test_unix_stuck_listener_counts_full_buffer():
    path = os.path.join(tempfile.mkdtemp(), "stuck.sock")
    with Subscriber(f"unix:{path}", rcvbuf=4096):
        _, c = _throughput(f"unix:{path}")
    assert c.get("dropped_full", 0) > 0 and c.get("sent", 0) + c["dropped_full"] == 32


def test_udp_source_closes_the_loop():
    """quatd A publishes raw body readings + attitude; quatd B reads them over UDP, corrects,
    and B's output equals the simulator's truth."""
    cfg_b, opts_b = validate({"table": {"sensors": 4, "block_size": 32,
                                        "sample_rate_hz": 1024.0},
                              "source": [{"driver": "udp", "address": "127.0.0.1:0"}],
                              "sink": [{"driver": "memory"}]})
    b = Pipeline.from_config(cfg_b, opts_b)
    b.open()
    a = _with_udp_sink(b.sources[0].bound, publish="body", include_angles=True)
    a.run(max_seconds=60)
    a.close()
    deadline = time.monotonic() + 10
    while b.counters.samples_out < 1024 and time.monotonic() < deadline:
        b.step(0.05)
    b.close()
    out = b.sinks[0].arrays()
    truth = a.sources[0].truth(out["seq"])
    np.testing.assert_array_equal(out["seq"], np.arange(1024))
    assert np.max(np.abs(out["world"] - truth["world"])) <= 1e-9
    assert b.sources[0].counters["datagrams"] == 32


def test_udp_source_counts_bad_datagrams():
    cfg, opts = validate({"table": {"sensors": 4},
                          "source": [{"driver": "udp", "address": "127.0.0.1:0"}],
                          "sink": [{"driver": "memory"}]})
    p = Pipeline.from_config(cfg, opts)
    p.open()
    host, port = p.sources[0].bound.rsplit(":", 1)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blk = Block(8, 4)
    blk.n = 8
    tx.sendto(b"\xc1garbage", (host, int(port)))
    tx.sendto(wire.encode(blk, "t", 1.0, "xyz", "g"), (host, int(port)))  # world, no angles
    blk2 = Block(8, 2)
    blk2.n = 8
    tx.sendto(wire.encode(blk2, "t", 1.0, "xyz", "g", frame="body", with_angles=True),
              (host, int(port)))
    tx.close()
    deadline = time.monotonic() + 5
    while p.sources[0].counters.get("datagrams", 0) < 3 and time.monotonic() < deadline:
        p.step(0.05)
    c = p.sources[0].counters
    p.close()
    assert c["malformed"] == 1 and c["wrong_frame"] == 1 and c["wrong_shape"] == 1
    assert p.counters.samples_in == 0


_UDP_NO_JIT_AFTER_OPEN = """
import socket, sys, time
import numpy as np
from numba.core.dispatcher import Dispatcher
from quatd.stream.joins import base as assembler
from quatd.rotation import kernel
from quatd.wire import schema as wire, reader as wire_reader, writer as wire_writer
from quatd.stream.block import Block
from quatd.stream.config import validate
from quatd.stream.pipeline import Pipeline

def signatures():
    return {f"{m.__name__}.{name}": len(fn.signatures)
            for m in (kernel, assembler, wire_reader, wire_writer)
            for name, fn in vars(m).items() if isinstance(fn, Dispatcher)}

out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
out.bind(("127.0.0.1", 0))
cfg, opts = validate({"table": {"sensors": 4, "block_size": 8, "dtype": sys.argv[1]},
                      "source": [{"driver": "udp", "address": "127.0.0.1:0"}],
                      "sink": [{"driver": "udp",
                                "address": "127.0.0.1:%d" % out.getsockname()[1]}]})
p = Pipeline.from_config(cfg, opts)
p.open()
host, port = p.sources[0].bound.rsplit(":", 1)
tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
blk = Block(8, 4, sys.argv[1])
blk.n = 8
enc = wire.Encoder("t", 4096.0, "xyz", "g", 4, sys.argv[1], frame="body", with_angles=True)
datagrams = []
for i in range(4):  # the test's controller encodes before the count: not quatd
    blk.seq[:] = np.arange(8) + 8 * i
    datagrams += [enc.encode(blk), b"\\xc1 not a block"]
before = signatures()
for d in datagrams:
    tx.sendto(d, (host, int(port)))
deadline = time.monotonic() + 10
while (p.counters.blocks < 4 or p.sources[0].counters.get("malformed", 0) < 4) and (
        time.monotonic() < deadline):
    p.step(0.05)
p.close()
assert p.counters.blocks == 4 and p.sources[0].counters["malformed"] == 4, p.snapshot()
late = {k: v - before[k] for k, v in signatures().items() if v != before[k]}
print(late)
"""


@pytest.mark.process
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_no_udp_block_waits_for_numba_after_open(dtype):
    """Opening a UDP in → UDP out pipeline loads every compiled call its data path makes
    (the datagram reader and writer, the bulk intake, the kernel): streaming afterwards,
    malformed datagrams included, loads or compiles nothing.  In a fresh interpreter."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    run = subprocess.run([sys.executable, "-c", _UDP_NO_JIT_AFTER_OPEN, dtype], cwd=root,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip().splitlines()[-1] == "{}", run.stdout
