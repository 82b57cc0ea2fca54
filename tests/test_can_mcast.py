"""The udp_multicast fast path (quatd.drivers.can.mcast) against python-can itself: what python-can
sends it reads identically, what it sends python-can reads identically, and its packed
image is byte for byte python-can's ``pack_message``."""

from __future__ import annotations

import os
import select
import socket
import time

import can
import numpy as np
import pytest
from can.interfaces.udp_multicast.utils import pack_message
from hypothesis import given, settings
from hypothesis import strategies as st
from quatd.drivers.can import mcast as can_mcast

from quatd.wire import mmsg

GROUP = "239.74.163.11"


def _bus(port: int, fd: bool = True) -> can.BusABC:
    return can.Bus(interface="udp_multicast", channel=GROUP, port=port, fd=fd)


def _port() -> int:
    return 43000 + os.getpid() % 1000


frames = st.builds(
    lambda ext, fd, fid, data: can.Message(
        arbitration_id=fid & (0x1FFFFFFF if ext else 0x7FF), is_extended_id=ext, is_fd=fd,
        bitrate_switch=fd, data=data[:64 if fd else 8]),
    st.booleans(), st.booleans(), st.integers(0, 0x1FFFFFFF),
    st.binary(min_size=1, max_size=64))


@settings(max_examples=200, deadline=None)
@given(frames, st.binary(min_size=64, max_size=64))
def test_packed_image_is_python_cans_pack_message(msg, other):
    w = can_mcast.FastWriter(socket.socket(socket.AF_INET, socket.SOCK_DGRAM), ("", 0), msg)
    payload = other[:len(msg.data)]
    want = pack_message(can.Message(arbitration_id=msg.arbitration_id,
                                    is_extended_id=msg.is_extended_id, is_fd=msg.is_fd,
                                    bitrate_switch=msg.bitrate_switch, data=payload))
    assert bytes(w.packed(payload)) == want
    w.sock.close()


@settings(max_examples=100, deadline=None)
@given(frames, st.integers(1, 9), st.data())
def test_datagram_images_are_python_cans_pack_message(msg, n, data):
    """Payload rows written through the strided view give, datagram by datagram, exactly
    python-can's packing of the frame with that payload."""
    images = can_mcast.datagram_images(msg, n)
    payloads = [data.draw(st.binary(min_size=len(msg.data), max_size=len(msg.data)))
                for _ in range(n)]
    for f, p in enumerate(payloads):
        images.payloads[f, :] = np.frombuffer(p, np.uint8)
    for f, p in enumerate(payloads):
        want = pack_message(can.Message(arbitration_id=msg.arbitration_id,
                                        is_extended_id=msg.is_extended_id, is_fd=msg.is_fd,
                                        bitrate_switch=msg.bitrate_switch, data=p))
        assert bytes(images.datagrams[f]) == want


def _recv_all(recv, n: int, timeout: float = 5.0) -> list:
    out: list = []
    end = time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        m = recv(0.2)
        if m is not None:
            out.append(m)
    return out


def test_reads_what_python_can_sends_and_python_can_reads_what_it_sends(
        multicast_on_loopback):
    port = _port()
    a, b = _bus(port), _bus(port)
    try:
        fast_b = can_mcast.reader(b)
        assert fast_b is not None, "python-can's udp_multicast internals moved: fast path off"
        sent = [can.Message(arbitration_id=i * 97 % 0x7FF, is_extended_id=False, is_fd=True,
                            bitrate_switch=True, data=os.urandom(64)) for i in range(20)]
        sent += [can.Message(arbitration_id=0x1ABCDE0 + i, is_extended_id=True, is_fd=False,
                             data=os.urandom(8)) for i in range(5)]
        sent.append(can.Message(is_error_frame=True, arbitration_id=0, data=b""))
        for m in sent:
            a.send(m)
        time.sleep(0.3)
        read_at = time.time()
        got = _recv_all(fast_b.recv, len(sent))
        assert [(f.arbitration_id, f.is_extended_id, f.is_error_frame, f.data) for f in got] \
            == [(m.arbitration_id, m.is_extended_id, m.is_error_frame, bytes(m.data))
                for m in sent]
        # the kernel's receive time, not the time of reading
        assert all(read_at - 5 < f.timestamp < read_at - 0.25 for f in got)
        _recv_all(a.recv, len(sent), timeout=1)  # a's own copies

        # the other way: the fast writer sends, python-can receives
        writers = {}
        for m in sent[:-1]:
            w = writers.get(m.arbitration_id) or can_mcast.writer(a, m)
            assert w is not None
            w.send(m.data)
        got = _recv_all(b.recv, len(sent) - 1)
        assert [(m.arbitration_id, m.is_extended_id, m.is_fd, bytes(m.data)) for m in got] \
            == [(m.arbitration_id, m.is_extended_id, m.is_fd, bytes(m.data))
                for m in sent[:-1]]
    finally:
        a.shutdown()
        b.shutdown()


def test_a_datagram_that_is_not_a_frame_is_counted_and_skipped(multicast_on_loopback):
    port = _port() + 1
    bus = _bus(port)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    counters: dict[str, int] = {}
    try:
        rx = can_mcast.reader(bus, counters)
        good = can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02")
        bad = [os.urandom(40), b"", b"\x81\xa4data\xc4\x01\x00",  # random, empty, no id
               pack_message(good).replace(b"\xcd\x01\x23", b"\xa3abc"),  # id is a string
               b"\xc1" * 10]
        for d in bad:
            raw.sendto(d, (GROUP, port))
        raw.sendto(pack_message(good), (GROUP, port))
        got = _recv_all(rx.recv, 1)
        assert [(f.arbitration_id, f.data) for f in got] == [(0x123, b"\x01\x02")]
        assert counters["malformed"] == len(bad)
        assert rx.recv(0.05) is None
    finally:
        raw.close()
        bus.shutdown()


def test_a_bus_that_left_its_group_still_sends_and_is_handed_nothing(multicast_on_loopback):
    """A write-only bus (the CAN sink's) leaves the group: its frames still reach every
    member, and the kernel no longer hands it a copy of each frame on the bus — not even
    with another socket of this host still in the group (Linux's IP_MULTICAST_ALL)."""
    port = _port() + 5
    member, writer = _bus(port), _bus(port)
    try:
        assert can_mcast.leave_group(writer)
        for i in range(3):
            writer.send(can.Message(arbitration_id=0x200 + i, is_extended_id=False,
                                    data=bytes([i])))
            member.send(can.Message(arbitration_id=0x300 + i, is_extended_id=False,
                                    data=bytes([i])))
        got = _recv_all(can_mcast.reader(member).recv, 6)
        assert sorted(f.arbitration_id for f in got) == [0x200, 0x201, 0x202, 0x300, 0x301,
                                                         0x302]
        # loopback delivers to every member within the sender's call: the member has had
        # all six, so anything for the writer is queued by now (a short bounded wait, no more)
        wsock = can_mcast._multicast(writer)._socket
        assert select.select([wsock], [], [], 0.05)[0] == []
        with pytest.raises(BlockingIOError):
            wsock.recv(4096, socket.MSG_DONTWAIT)
    finally:
        member.shutdown()
        writer.shutdown()
    virtual = can.Bus(interface="virtual", channel="quatd-test-leave")
    try:
        assert not can_mcast.leave_group(virtual)  # not udp_multicast: nothing to leave
    finally:
        virtual.shutdown()


def test_classic_bus_refuses_fd_frames_through_python_can():
    """An FD frame on a bus opened without fd is left to python-can, which raises."""
    class Classic:
        protocol = can.CanProtocol.CAN_20

        class _multicast:  # mimics python-can's attribute
            _socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            _send_destination = (GROUP, 1)

    fd_msg = can.Message(arbitration_id=1, is_fd=True, data=bytes(12))
    assert can_mcast.writer(Classic(), fd_msg) is None
    assert can_mcast.writer(Classic(), can.Message(arbitration_id=1, data=bytes(8))) is not None
    Classic._multicast._socket.close()
    assert can_mcast.reader(object()) is None


@pytest.mark.parametrize("data", [b"", b"\x80", b"\x81\xaearbitration_id\xd9"])
def test_parse_never_raises(data):
    rx = can_mcast.FastReader(socket.socket(socket.AF_INET, socket.SOCK_DGRAM), True)
    assert rx._parse(data, []) is None
    rx.sock.close()


@pytest.mark.skipif(not mmsg.BatchReceiver.available, reason="no recvmmsg")
def test_recv_many_reads_what_python_can_sends_and_counts_what_is_not_a_frame(
        multicast_on_loopback):
    """One blocking recvmmsg: the same frames (and kernel receive times) as one recv each;
    a non-frame inside the batch is counted and skipped; fewer frames than asked end the
    wait after the gap."""
    port = _port() + 2
    a, b = _bus(port), _bus(port)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    counters: dict[str, int] = {}
    try:
        rx = can_mcast.reader(b, counters)
        sent = [can.Message(arbitration_id=0x100 + i, is_extended_id=False, is_fd=True,
                            bitrate_switch=True, data=os.urandom(64)) for i in range(6)]
        for i, m in enumerate(sent):
            a.send(m)
            if i == 2:
                raw.sendto(b"\xc1 not a frame", (GROUP, port))
        time.sleep(0.2)
        read_at = time.time()
        got = rx.recv_many(6 + 1, 0.5)
        assert [(f.arbitration_id, f.data) for f in got] == [
            (m.arbitration_id, bytes(m.data)) for m in sent]
        assert counters["malformed"] == 1
        assert all(read_at - 5 < f.timestamp < read_at - 0.15 for f in got)
        a.send(sent[0])
        t0 = time.monotonic()
        got = rx.recv_many(4, 0.05)  # one frame, then 50 ms of silence
        assert [f.arbitration_id for f in got] == [0x100]
        assert time.monotonic() - t0 < 2.0
        t0 = time.monotonic()
        assert rx.recv_many(4, 0.05) == []
        assert 0.04 < time.monotonic() - t0 < 2.0
    finally:
        raw.close()
        a.shutdown()
        b.shutdown()


@pytest.mark.skipif(not mmsg.BatchReceiver.available, reason="no recvmmsg")
def test_batch_receiver_gives_what_recvmsg_gives():
    """Data and ancillary items as ``socket.recvmsg`` lists them (SO_TIMESTAMPNS here)."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.bind(("127.0.0.1", 0))
        rx.setsockopt(socket.SOL_SOCKET, can_mcast.SO_TIMESTAMPNS, 1)
        dest = rx.getsockname()
        space = socket.CMSG_SPACE(16)
        payloads = [os.urandom(n) for n in (1, 100, 1500, 3)]
        for p in payloads:
            tx.sendto(p, dest)
        want = [rx.recvmsg(4096, space) for _ in range(2)]  # the first two the usual way
        batch = mmsg.BatchReceiver(rx, 8, 4096, space)
        got = batch.recv(8, 0.05)
        assert [d for d, _ in got] == payloads[2:]
        assert [w[0] for w in want] == payloads[:2]
        for (_, anc), (_, wanc, _, _) in zip(got, want, strict=False):
            assert [(lv, k, len(c)) for lv, k, c in anc] == [
                (lv, k, len(c)) for lv, k, c in wanc]
    finally:
        rx.close()
        tx.close()


@settings(max_examples=200, deadline=None)
@given(frames, st.binary(min_size=64, max_size=64), st.integers(0, 0x7FF),
       st.floats(0, 2e9))
def test_known_layouts_parse_like_msgpack(msg, other, fid2, stamp):
    """After one frame of a kind was unpacked, the next ones of that kind are recognised
    by their bytes; every result must equal a full unpack, for the same kind with another
    payload and time, for another id of the same length, and for a corrupted copy."""
    rx = can_mcast.FastReader(socket.socket(socket.AF_INET, socket.SOCK_DGRAM), True)
    payload = other[:len(msg.data)]
    variants = [
        msg,
        can.Message(timestamp=stamp, arbitration_id=msg.arbitration_id,
                    is_extended_id=msg.is_extended_id, is_fd=msg.is_fd,
                    bitrate_switch=msg.bitrate_switch, data=payload),
        can.Message(timestamp=stamp, arbitration_id=fid2, is_extended_id=False,
                    is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch, data=payload),
    ]
    for m in variants:
        got = rx._parse(pack_message(m), [])
        assert (got.arbitration_id, got.is_extended_id, got.is_error_frame, got.data) == (
            m.arbitration_id, m.is_extended_id, m.is_error_frame, bytes(m.data))
    assert rx._templates, "python-can's layout was not learned"
    fresh = can_mcast.FastReader(rx.sock, True)  # knows no layout: always unpacks
    good = pack_message(variants[1])
    for at in (1, len(good) // 2, len(good) - 1):  # key, middle, last byte
        bad = bytearray(good)
        bad[at] ^= 0x5A
        want, got = fresh._parse(bytes(bad), []), rx._parse(bytes(bad), [])
        assert (want is None) == (got is None)
        if want is not None:
            assert want[:4] == got[:4]
    rx.sock.close()
