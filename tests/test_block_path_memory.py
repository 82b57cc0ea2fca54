"""Nothing on the block path is kept per block: a CAN FD and a UDP pipeline, on their
compiled in-order paths, streaming thousands of blocks through their real sinks, end with
the memory Python has allocated (``tracemalloc``) where it was after the first blocks."""

from __future__ import annotations

import gc
import socket
import tomllib
import tracemalloc
from pathlib import Path

import can
import numpy as np
import pytest
from quatd.drivers.can.sender import CanReadingsSender

from quatd.stream.block import Block
from quatd.stream.config import validate
from quatd.stream.pipeline import Pipeline
from quatd.wire import mmsg
from quatd.wire.schema import Encoder

CONFIG = Path(__file__).resolve().parent.parent / "config"
#: bytes the traced total may move by over the measured blocks (interned ints, a dict
#: resize, the allocator's own lists): far below one byte a block
SLACK = 16 << 10


def _grown(step, warm: int, blocks: int) -> int:
    for i in range(warm):
        step(i)
    gc.collect()
    tracemalloc.start()
    try:
        for i in range(warm, warm + 50):
            step(i)
        gc.collect()
        before = tracemalloc.get_traced_memory()[0]
        for i in range(warm + 50, warm + 50 + blocks):
            step(i)
        gc.collect()
        return tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()


@pytest.mark.slow
@pytest.mark.skipif(not mmsg.BatchReceiver.available, reason="no recvmmsg")
def test_can_fd_block_path_keeps_nothing(multicast_on_loopback):
    data = tomllib.loads((CONFIG / "can_fd.toml").read_text())
    bus = {"interface": "udp_multicast", "channel": "239.74.163.51", "port": 46311, "fd": True}
    for sec in data["source"] + data["sink"]:
        sec["bus"] = dict(bus)
    cfg, opts = validate(data, base_dir=CONFIG)
    p = Pipeline.from_config(cfg, opts)
    p.open()
    tx = can.Bus(**bus)
    sender = CanReadingsSender(opts[("source", 0)], cfg.table, bus=tx)
    acc = np.full((4, 3), 0.25)
    block = cfg.table.block_size

    def step(i: int) -> None:
        for s in range(i * block, (i + 1) * block):
            sender.sample(s, s / 4096, acc, 0.01, 0.02, 0.03)
        for _ in range(6):
            p.step(0.0)

    # 800 blocks: one Python float (24 bytes) kept a block would be 19 KiB, past SLACK (the
    # sender's python-can frames under tracemalloc make every block cost ~40 ms here)
    try:
        grown = _grown(step, 100, 800)
        assert p.sources[0].counters["fast_frames"] > 750 * block
        assert p.counters.blocks >= 900
    finally:
        p.close()
        tx.shutdown()
    assert grown < SLACK, f"{grown} bytes kept over 800 blocks"


@pytest.mark.slow
def test_udp_block_path_keeps_nothing():
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", 0))
    listener.setblocking(False)
    cfg, opts = validate({"table": {"id": "t", "sensors": 4, "sample_rate_hz": 4096.0,
                                    "block_size": 8, "units": "g"},
                          "source": [{"driver": "udp", "address": "127.0.0.1:0"}],
                          "sink": [{"driver": "udp", "address":
                                    f"127.0.0.1:{listener.getsockname()[1]}"}]})
    p = Pipeline.from_config(cfg, opts)
    p.open()
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    to = p.sources[0].sock.getsockname()
    enc = Encoder("hil", 4096.0, "xyz", "g", 4, "float64", frame="body", with_angles=True)
    b = Block(8, 4)
    b.n = 8
    b.accel[:] = 0.25
    b.angles[:] = 0.01
    buf = bytearray(70000)

    def step(i: int) -> None:
        b.seq[:] = np.arange(8 * i, 8 * i + 8)
        b.t[:] = b.seq / 4096
        tx.sendto(enc.encode_into(b), to)
        for _ in range(3):
            p.step(0.0)
        try:
            while listener.recv_into(buf):
                pass
        except BlockingIOError:
            pass

    try:
        grown = _grown(step, 100, 2000)
        assert p.sources[0].counters["fast_datagrams"] > 1900
        assert p.sinks[0].counters["sent"] >= 2100
    finally:
        p.close()
        tx.close()
        listener.close()
    assert grown < SLACK, f"{grown} bytes kept over 2000 blocks"
