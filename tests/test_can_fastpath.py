"""The CAN source's compiled in-order path (``drivers.can.fastpath``) against the general
path: two pipelines on one udp_multicast bus, one with the compiled path and one without,
are handed the same frames — in order across the 16-bit counter's wrap, a duplicate, a
gap, a reordering, frames in another datagram layout, an unknown id — and publish the same
blocks bit for bit, with the same counters."""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import can
import numpy as np
import pytest
from can.interfaces.udp_multicast.utils import pack_message
from quatd.drivers.can import fastpath
from quatd.drivers.can.sender import CanReadingsSender

from quatd.stream.config import validate
from quatd.stream.pipeline import Pipeline
from quatd.wire import mmsg

CONFIG = Path(__file__).resolve().parent.parent / "config"

pytestmark = pytest.mark.skipif(not mmsg.BatchReceiver.available, reason="no recvmmsg")


def _pipeline(bus: dict, block: int):
    import tomllib

    data = tomllib.loads((CONFIG / "can_fd.toml").read_text())
    for sec in data["source"] + data["sink"]:
        sec["bus"] = dict(bus)
    data["table"]["block_size"] = block
    data["sink"] = [{"driver": "memory"}]
    cfg, opts = validate(data, base_dir=CONFIG)
    p = Pipeline.from_config(cfg, opts)
    return cfg, opts, p


def _settle(p: Pipeline, want: int) -> None:
    """Step until the source has taken ``want`` frames (or 5 s passed), then until quiet."""
    deadline = time.monotonic() + 5
    src = p.sources[0]
    while time.monotonic() < deadline:
        seen = sum(src.counters.get(k, 0) for k in ("frames", "unknown", "other_dbc",
                                                    "wrong_length", "malformed"))
        if seen >= want:
            break
        p.step(0.02)
    for _ in range(3):
        p.step(0.0)


def _events(start: int) -> list:
    """(seq or None, layout kind): None is an unknown id; kind 'other' a frame of the input
    message packed with another flag (another datagram layout)."""
    ev: list = [(s, "std") for s in range(start, start + 40)]
    ev += [(start + 39, "std")]  # a duplicate
    ev += [(s, "std") for s in range(start + 42, start + 60)]  # 40, 41 missing
    ev += [(start + 61, "std"), (start + 60, "std")]  # reordered
    ev += [(s, "std") for s in range(start + 62, start + 70)]
    ev += [(start + 70, "other"), (start + 71, "std"), (None, "std")]
    ev += [(s, "std") for s in range(start + 72, start + 130)]
    return ev


@pytest.mark.parametrize("block", [8, 1, 5])
def test_compiled_path_publishes_what_the_general_path_publishes(multicast_on_loopback,
                                                                 block):
    group, port = "239.74.163.41", 45900 + os.getpid() % 90 + block
    bus = {"interface": "udp_multicast", "channel": group, "port": port, "fd": True}
    cfg, opts, fast = _pipeline(bus, block)
    _, _, general = _pipeline(bus, block)
    general.sources[0]._inorder = None  # the general path only
    assert fast.sources[0]._inorder is not None
    fast.open()
    general.open()
    tx = can.Bus(**bus)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    sender = CanReadingsSender(opts[("source", 0)], cfg.table, bus=tx)
    lay = sender.layouts[0]
    rng = np.random.default_rng(block)
    sent = 0
    try:
        events = _events(65536 - 30)  # across the counter's wrap
        for at in range(0, len(events), 7):
            for seq, kind in events[at:at + 7]:
                if seq is None:
                    raw.sendto(pack_message(can.Message(arbitration_id=0x7A, data=bytes(8),
                                                        is_extended_id=False)), (group, port))
                    continue
                acc = rng.normal(size=(4, 3))
                ang = rng.uniform(-0.3, 0.3, 3)
                if kind == "std":
                    sender.sample(seq, seq / 4096, acc, *ang)
                else:  # the same frame in another layout of the datagram
                    lay.values[0, :12] = acc.ravel()
                    lay.values[0, 12:15] = ang
                    lay.values[0, 15] = seq % 65536
                    sender.encoder.encode(lay, 1)
                    msg = can.Message(arbitration_id=lay.frame_id, is_extended_id=False,
                                      is_fd=True, bitrate_switch=False,
                                      data=bytes(lay.payloads[0]))
                    raw.sendto(pack_message(msg), (group, port))
                sent += 1
            for p in (fast, general):
                _settle(p, sent)
        for p in (fast, general):
            p.flush()
        a, b = fast.sinks[0].arrays(), general.sinks[0].arrays()
        assert len(a["seq"]) > 100
        assert a.keys() == b.keys()
        for name in a:
            if name != "recv_ns":  # when each was read: this process's clock
                np.testing.assert_array_equal(a[name], b[name], err_msg=name)
        ca, cb = fast.counters.as_dict(), general.counters.as_dict()
        for c in (ca, cb):
            c.pop("blocks_time", None)
        assert ca == cb
        sa = dict(fast.sources[0].counters)
        sb = dict(general.sources[0].counters)
        assert sa.pop("fast_frames") > 0.5 * sent
        assert sa.pop("fallback_reads") >= 3  # the duplicate, the gap, the other layout
        assert "fast_frames" not in sb
        assert sa == sb
    finally:
        fast.close()
        general.close()
        tx.shutdown()
        raw.close()


def test_template_is_the_general_paths_layout():
    """``InOrder.arm`` takes the reader's learned layout of the message's datagram: a
    datagram matches it exactly when the general path would read it as that message."""
    from quatd.drivers.can import mcast

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        r = mcast.FastReader(sock, True)
        msg = can.Message(arbitration_id=0x100, is_extended_id=False, is_fd=True,
                          bitrate_switch=True, data=bytes(range(64)))
        d = pack_message(msg)
        assert r._parse(d, []) is not None

        class Lay:
            frame_id, extended, length = 0x100, False, 64

        ino = fastpath.InOrder(Lay, 4)
        assert ino.arm(r._templates)
        buf = np.zeros((2, 4096), np.uint8)
        buf[0, :len(d)] = np.frombuffer(d, np.uint8)
        other = pack_message(can.Message(arbitration_id=0x100, is_extended_id=False,
                                         is_fd=True, bitrate_switch=False, data=bytes(64)))
        buf[1, :len(other)] = np.frombuffer(other, np.uint8)
        headers = np.zeros((2, mmsg.HEADER_SIZE), np.uint8)
        at = mmsg.BatchReceiver.LENGTH_AT
        headers[0, at:at + 4] = np.frombuffer(np.uint32(len(d)).tobytes(), np.uint8)
        headers[1, at:at + 4] = np.frombuffer(np.uint32(len(other)).tobytes(), np.uint8)
        assert fastpath._matches(buf, headers, at, 0, ino.tmpl, ino.mask)
        assert not fastpath._matches(buf, headers, at, 1, ino.tmpl, ino.mask)
        assert np.array_equal(buf[0, ino.payload_at:ino.payload_at + 64], np.arange(64))
    finally:
        sock.close()
