"""Batched sends (``quatd.wire.mmsg.BatchSender``, ``sendmmsg``) against the unbatched path:
the same bytes on the wire (CAN frames decoded by cantools against the DBC, the block's
values as the oracle), a refused datagram reported where a ``sendto`` loop would have
raised, and the CAN sink's counters the same as with a ``sendto`` per frame."""

from __future__ import annotations

import errno
import os
import select
import socket
import struct
import tomllib
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from can.interfaces.udp_multicast.utils import unpack_message

from quatd.stream.block import Block
from quatd.stream.config import validate
from quatd.wire import mmsg

pytestmark = pytest.mark.skipif(not mmsg.BatchSender.available, reason="no sendmmsg here")

CONFIG = Path(__file__).resolve().parent.parent / "config"


def _drain(sock: socket.socket, timeout: float = 0.5, size: int = 65536) -> list[bytes]:
    out = []
    while select.select([sock], [], [], timeout)[0]:
        out.append(sock.recv(size))
        timeout = 0.05
    return out


def _datagrams(n: int, size: int) -> list[bytearray]:
    rng = np.random.default_rng(n * 1000 + size)
    return [bytearray(rng.integers(0, 256, size, dtype=np.uint8).tobytes()) for _ in range(n)]


@pytest.mark.parametrize("connected", [True, False])
def test_batch_sends_what_sendto_sends_in_order(connected):
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        dest = rx.getsockname()
        if connected:
            tx.connect(dest)
        data = _datagrams(12, 77)
        sender = mmsg.BatchSender(tx, data, None if connected else dest)
        assert sender.send_all(0, 12) == (12, [])
        assert _drain(rx) == [bytes(d) for d in data]
        data[3][:4] = b"abcd"  # the buffers are sent as they are at the call
        assert sender.send(2, 3) == (3, 0)
        assert _drain(rx) == [bytes(d) for d in data[2:5]]
        for d in data[2:5]:
            tx.sendto(d, dest)
        assert _drain(rx) == [bytes(d) for d in data[2:5]]
    finally:
        rx.close()
        tx.close()


def test_ipv6_destination():
    if not socket.has_ipv6:
        pytest.skip("no IPv6")
    rx = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
    try:
        rx.bind(("::1", 0))
    except OSError:
        rx.close()
        pytest.skip("no IPv6 loopback")
    tx = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
    try:
        data = _datagrams(3, 20)
        sender = mmsg.BatchSender(tx, data, rx.getsockname())
        assert sender.send_all(0, 3) == (3, [])
        assert _drain(rx) == [bytes(d) for d in data]
    finally:
        rx.close()
        tx.close()


def test_a_full_queue_is_refused_per_datagram_as_sendto_refuses_it():
    """A Unix datagram pair nobody reads takes a bounded queue: the batch sends what a
    non-blocking ``sendto`` loop sends, reports EAGAIN once per datagram it refused, and
    loses nothing silently (sent + refused = asked)."""
    def loop(tx: socket.socket, data: list[bytearray]) -> int:
        sent = 0
        for d in data:
            try:
                tx.send(d, socket.MSG_DONTWAIT)
                sent += 1
            except BlockingIOError:
                pass
        return sent

    n = 200
    data = _datagrams(n, 300)
    a_tx, a_rx = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    b_tx, b_rx = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        sent, errs = mmsg.BatchSender(a_tx, data).send_all(0, n)
        want = loop(b_tx, data)
        assert 0 < sent == want < n
        assert errs == [errno.EAGAIN] * (n - sent)
        got_a, got_b = _drain(a_rx, 0.05), _drain(b_rx, 0.05)
        assert got_a == got_b == [bytes(d) for d in data[:sent]]
    finally:
        for s in (a_tx, a_rx, b_tx, b_rx):
            s.close()


def test_a_closed_socket_is_an_error_not_a_hang():
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender = mmsg.BatchSender(tx, _datagrams(4, 10), ("127.0.0.1", 9))
    tx.close()
    sent, errs = sender.send_all(0, 4)
    assert sent == 0 and errs == [errno.EBADF] * 4


def test_readonly_buffers_are_refused():
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        with pytest.raises(ValueError):
            mmsg.BatchSender(tx, [b"fixed?"], ("127.0.0.1", 9))
    finally:
        tx.close()


# -- the CAN sink: batched against a sendto per frame --------------------------------------


def _can_sink(port: int, group: str):
    from quatd.drivers.can.sink import CanSink

    data = tomllib.loads((CONFIG / "can_fd.toml").read_text())
    bus = {"interface": "udp_multicast", "channel": group, "port": port, "fd": True}
    for sec in data["source"] + data["sink"]:
        sec["bus"] = dict(bus)
    cfg, opts = validate(data, base_dir=CONFIG)
    return cfg, CanSink(opts[("sink", 0)], cfg.table)


def _raw_listener(group: str, port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind(("", port))
    s.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                 socket.inet_aton(group) + struct.pack("@I", socket.INADDR_ANY))
    return s


def _block(k: int, n: int, seed: int) -> Block:
    rng = np.random.default_rng(seed)
    b = Block(8, k)
    b.n = n
    b.seq[:n] = np.arange(100 * seed, 100 * seed + n)
    b.t[:n] = b.seq[:n] / 4096
    b.world[:n] = rng.uniform(-3, 3, (n, k, 3))
    b.status[:n] = rng.integers(0, 4, n)
    return b


@pytest.mark.parametrize("n", [8, 5])
def test_can_sink_batched_sends_the_bytes_a_sendto_per_frame_sends(multicast_on_loopback, n):
    """Full and short blocks: the batched sink's datagrams are byte for byte the unbatched
    sink's, python-can reads them, and cantools decodes the block's values from them."""
    group, port = "239.74.163.31", 45000 + os.getpid() % 900
    _cfg, sink = _can_sink(port, group)
    listener = _raw_listener(group, port)
    sink.open()
    try:
        assert sink._batch is not None  # the batched path is on
        got = {}
        for batched in (True, False):
            sink.batched = batched
            sink._tx_bus = None  # made again for the bus, with or without the batch
            b = _block(4, n, 1)
            sink.send(b)
            assert (sink._batch is not None) == batched
            got[batched] = _drain(listener)
        assert len(got[True]) == n and got[True] == got[False]
        assert sink.counters["frames"] == 2 * n
        assert "dropped" not in sink.counters
        db = cantools.database.load_file(str(CONFIG / "table_fd.dbc"))
        msg = db.get_message_by_name("WORLD_FD")
        b = _block(4, n, 1)
        for i, d in enumerate(got[True]):
            m = unpack_message(d)
            assert m.arbitration_id == msg.frame_id and m.is_fd
            sig = msg.decode(bytes(m.data))
            assert sig["SEQ"] == b.seq[i] % (1 << 16)
            assert sig["STATUS"] == b.status[i]
            for k in range(4):
                np.testing.assert_allclose([sig[f"W{k}_{a}"] for a in "XYZ"], b.world[i, k],
                                           rtol=1e-6)
    finally:
        sink.close()
        listener.close()


class _Refusing:
    """A stand-in for the sink's batch sender: refuses the datagrams ``refuse`` (EAGAIN),
    sends the others, and records what it sent."""

    def __init__(self, count: int, refuse: set[int]) -> None:
        self.count, self.refuse, self.sent = count, refuse, []

    def send(self, first: int, n: int) -> tuple[int, int]:
        i = first
        while i < first + n and i not in self.refuse:
            self.sent.append(i)
            i += 1
        return i - first, (errno.EAGAIN if i < first + n else 0)


@pytest.mark.parametrize("refuse", [set(), {3}, {0, 1, 7}, set(range(8))])
def test_can_sink_counts_refused_frames_as_the_sendto_loop_does(multicast_on_loopback,
                                                                 refuse):
    group, port = "239.74.163.32", 45000 + os.getpid() % 900 + 1
    counts = {}
    for batched in (True, False):
        _cfg, sink = _can_sink(port, group)
        sink.open()
        try:
            if batched:
                fake = _Refusing(8, refuse)
                sink._batch = fake
            else:
                sink.batched = False
                sink._tx_bus = None
                sink._writers(sink.handle.bus)
                fast = sink._tx[0][1]
                frames = iter(range(8))

                def send_datagram(d, fast=fast, frames=frames):
                    if next(frames) in refuse:
                        raise can.CanOperationError("udp_multicast send failed: EAGAIN")
                    fast.sock.sendto(d, fast.destination)

                fast.send_datagram = send_datagram
            sink.send(_block(4, 8, 2))
            counts[batched] = dict(sink.counters), sink.send_errors
            if batched:
                assert fake.sent == [i for i in range(8) if i not in refuse]
        finally:
            sink.close()
    assert counts[True] == counts[False]
    assert counts[True][0].get("frames", 0) == 8 - len(refuse)
    assert counts[True][0].get("dropped", 0) == len(refuse)


def test_can_relay_sends_a_block_in_one_batch(multicast_on_loopback):
    """The relay's batched block: the frames it received, in order, under its out id."""
    from quatd.drivers.can import relay

    group, port = "239.74.163.33", 45000 + os.getpid() % 900 + 2
    bus = can.Bus(interface="udp_multicast", channel=group, port=port, fd=True)
    listener = _raw_listener(group, port)
    try:
        batch = relay._batch(bus, 0x300, 64, 8)
        assert batch is not None
        images, sender = batch
        payloads = [bytes([i]) * 64 for i in range(8)]
        for f, p in enumerate(payloads):
            images.payloads[f] = memoryview(p)
        assert sender.send_all(0, 8) == (8, [])
        got = [unpack_message(d) for d in _drain(listener)]
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x300, p)
                                                                     for p in payloads]
    finally:
        bus.shutdown()
        listener.close()
