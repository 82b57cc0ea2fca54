"""python-can's udp_multicast wire format, read and written on its socket directly.

python-can's ``udp_multicast`` bus carries one msgpack map per datagram (``pack_message`` /
``unpack_message`` in ``can.interfaces.udp_multicast.utils``).  Its ``recv`` costs a
``select`` plus a validated ``can.Message`` per frame and its ``send`` packs a fresh dict,
together about half of quatd's CPU time at 4096 frames/s.  This module keeps python-can for
opening, joining the group and closing the socket, and does the per-frame work itself:

* ``FastReader``: non-blocking ``recvmsg`` (a ``select`` only when the socket is empty),
  ``msgpack.unpackb`` and the four fields quatd uses; ``recv_many`` takes several frames
  in one blocking ``recvmmsg`` (``quatd.wire.mmsg``).  A datagram that is not a CAN frame
  is counted (``malformed``) and skipped; python-can would raise and the bus be reopened.
* ``FastWriter``: the frame is packed once by python-can's own ``pack_message``; per send
  only the payload bytes of that packed image change before ``sendto``.
  ``datagram_images`` goes one step further for a sink that sends a block of frames: N
  packed images back to back, with a (N, length) array view of their payload bytes that
  the frame encoder writes into directly, so sending is one ``sendto`` per frame and no
  copy.

Both are tested against python-can (``tests/test_can_mcast.py``): what one writes the other
reads identically.  ``attach`` returns None when the bus is not udp_multicast or python-can's
internals are not where this module expects them; the caller then uses ``bus.recv`` /
``bus.send``.
"""

from __future__ import annotations

import logging
import select
import socket
import struct
import time
from typing import NamedTuple

import can
import msgpack
import numpy as np
from can.interfaces.udp_multicast.utils import pack_message

from quatd.stream.support import throttled
from quatd.wire import mmsg

log = logging.getLogger("quatd.can")

#: python-can's udp_multicast datagrams are far below this
MAX_DATAGRAM = 4096
#: most datagrams one ``recv_many`` returns
BATCH = 64
#: most datagram layouts a reader remembers (one per frame id and length in use)
MAX_TEMPLATES = 32
_TS_KEY = b"\xa9timestamp\xcb"  # "timestamp": float 64
_DATA_KEY = b"\xa4data\xc4"  # "data": bin 8
_TS = struct.Struct("@ll")  # struct timespec (SO_TIMESTAMPNS) or timeval (SO_TIMESTAMP)
SO_TIMESTAMP, SO_TIMESTAMPNS = 29, 35  # Linux; python-can enables one of them
_IP_MULTICAST_ALL, _IPV6_MULTICAST_ALL = 49, 29  # Linux (in.h, in6.h)


class Frame(NamedTuple):
    """The parts of a received CAN frame quatd uses."""

    arbitration_id: int
    is_extended_id: bool
    is_error_frame: bool
    data: bytes
    #: receive time, s since the epoch (kernel timestamp where the socket has one)
    timestamp: float


def from_message(msg: can.Message) -> Frame:
    """A python-can ``Message`` as a ``Frame`` (the path for every other interface)."""
    return Frame(msg.arbitration_id, msg.is_extended_id, msg.is_error_frame, bytes(msg.data),
                 float(msg.timestamp))


def _multicast(bus: object) -> object | None:
    mc = getattr(bus, "_multicast", None)
    if mc is None or not isinstance(getattr(mc, "_socket", None), socket.socket):
        return None
    return mc


class FastReader:
    """Receive frames from a udp_multicast bus's socket (see the module docstring)."""

    def __init__(self, sock: socket.socket, nanoseconds: bool,
                 counters: dict[str, int] | None = None) -> None:
        self.sock = sock
        self.nanoseconds = nanoseconds
        self.anc = socket.CMSG_SPACE(_TS.size)
        #: where ``malformed`` (datagrams that were not a python-can frame) is counted
        self.counters = {} if counters is None else counters
        #: the batch receiver (``recv_many``), made now: not while a block waits
        self._batch = (mmsg.BatchReceiver(sock, BATCH, MAX_DATAGRAM, self.anc)
                       if mmsg.BatchReceiver.available else None)
        #: datagram length → layouts of frames already unpacked (``_Template``)
        self._templates: dict[int, list[_Template]] = {}

    def recv(self, timeout: float) -> Frame | None:
        """The next frame, waiting at most ``timeout`` s; None if there is none.

        Raises ``can.CanOperationError`` if the socket itself fails.
        """
        while True:
            try:
                data, anc, _, _ = self.sock.recvmsg(MAX_DATAGRAM, self.anc,
                                                    socket.MSG_DONTWAIT)
            except BlockingIOError:
                if timeout <= 0:
                    return None
                try:
                    ready, _, _ = select.select([self.sock], [], [], timeout)
                except (OSError, ValueError) as exc:
                    raise can.CanOperationError(f"udp_multicast select failed: {exc}") from exc
                if not ready:
                    return None
                timeout = 0.0
                continue
            except OSError as exc:
                raise can.CanOperationError(f"udp_multicast receive failed: {exc}") from exc
            frame = self._parse(data, anc)
            if frame is not None:
                return frame

    def recv_many(self, n: int, gap_s: float) -> list[Frame] | None:
        """Up to ``n`` frames, blocking in the kernel until ``n`` datagrams have arrived or
        none has for ``gap_s`` s (``quatd.wire.mmsg``); None where ``recvmmsg`` is unavailable.

        Needs the socket in blocking mode (python-can leaves a bus it never sends on so);
        a non-blocking one returns what is queued.  Raises ``can.CanOperationError`` if the
        socket fails.
        """
        if self._batch is None:
            return None
        try:
            got = self._batch.recv(n, gap_s)
        except OSError as exc:
            raise can.CanOperationError(f"udp_multicast receive failed: {exc}") from exc
        frames = []
        for data, anc in got:
            frame = self._parse(data, anc)
            if frame is not None:
                frames.append(frame)
        return frames

    def _parse(self, data: bytes, anc: list) -> Frame | None:
        ts = 0.0
        want = SO_TIMESTAMPNS if self.nanoseconds else SO_TIMESTAMP
        for level, kind, cdata in anc:
            if level == socket.SOL_SOCKET and kind == want and len(cdata) >= _TS.size:
                sec, frac = _TS.unpack_from(cdata)
                ts = sec + frac * (1e-9 if self.nanoseconds else 1e-6)
        ts = ts or time.time()
        for t in self._templates.get(len(data), ()):
            if (data[t.ts_end:t.payload_at] == t.middle and data[:t.ts_at] == t.head
                    and data[t.payload_end:] == t.tail):
                return Frame(t.fid, t.ext, t.err, data[t.payload_at:t.payload_end], ts)
        try:
            d = msgpack.unpackb(data, raw=False)
            fid = d["arbitration_id"]
            ext = d.get("is_extended_id", True)
            err = d.get("is_error_frame", False)
            payload = d.get("data", b"")
            if not (type(fid) is int and 0 <= fid < (1 << 29) and type(ext) is bool
                    and type(err) is bool and type(payload) is bytes):
                raise TypeError("a field has the wrong type or range")
        except Exception as exc:  # msgpack raises many types; none may escape
            throttled(log, self.counters, "malformed", "can: udp_multicast datagram of %d "
                      "bytes is not a CAN frame (%s: %s)", len(data), type(exc).__name__, exc)
            return None
        self._learn(data, fid, ext, err, len(payload))
        return Frame(fid, ext, err, payload, ts)

    def _learn(self, data: bytes, fid: int, ext: bool, err: bool, length: int) -> None:
        """Remember the layout of a datagram that parsed, so the next ones of its kind are
        recognised by comparing bytes (see ``_Template``)."""
        if sum(len(v) for v in self._templates.values()) >= MAX_TEMPLATES:
            return
        ts_at = data.find(_TS_KEY)
        marker = _DATA_KEY + bytes([length]) if length < 256 else b""
        at = data.find(marker) if marker else -1
        if ts_at < 0 or at < 0 or data.find(marker, at + 1) >= 0 or data.find(
                _TS_KEY, ts_at + 1) >= 0:
            return
        ts_at += len(_TS_KEY)
        ts_end = ts_at + 8
        payload_at = at + len(marker)
        if not ts_end <= at:  # python-can packs the timestamp before the data
            return
        t = _Template(fid, ext, err, ts_at, ts_end, payload_at, payload_at + length,
                      data[:ts_at], data[ts_end:payload_at], data[payload_at + length:])
        self._templates.setdefault(len(data), []).append(t)


class _Template(NamedTuple):
    """A parsed datagram's bytes outside its timestamp value and its payload.

    A datagram of the same length whose other bytes are all equal is the same msgpack map
    with another float64 timestamp (never used: the kernel's receive time is) and other
    payload bytes of the same length, so its frame is this one's with that payload; no
    need to unpack it.  Anything else is unpacked (and may become a template itself).
    """

    fid: int
    ext: bool
    err: bool
    ts_at: int
    ts_end: int
    payload_at: int
    payload_end: int
    head: bytes
    middle: bytes
    tail: bytes


def _payload_offset(image: bytes | bytearray, length: int) -> int:
    """Where the payload bytes start in python-can's packed datagram of a frame of
    ``length`` bytes; ``ValueError`` if the datagram is not laid out as expected."""
    marker = b"\xa4data\xc4" + bytes([length])  # "data": bin8 of the payload
    at = image.find(marker)
    if length > 255 or at < 0 or image.find(marker, at + 1) >= 0:
        raise ValueError("python-can's packed frame is not laid out as expected")
    return at + len(marker)


class FastWriter:
    """Send frames of one message to a udp_multicast bus's group (see the module docstring)."""

    def __init__(self, sock: socket.socket, destination: tuple, msg: can.Message) -> None:
        self.sock = sock
        self.destination = destination
        self.length = len(msg.data)
        self.image = bytearray(pack_message(msg))
        self.offset = _payload_offset(self.image, self.length)

    def packed(self, payload: bytes | memoryview) -> bytearray:
        """The datagram for ``payload`` (exactly ``length`` bytes); reused between calls."""
        self.image[self.offset:self.offset + self.length] = payload
        return self.image

    def send(self, payload: bytes | memoryview) -> None:
        """Send one frame without blocking; ``can.CanOperationError`` if the socket refuses."""
        self.send_datagram(self.packed(payload))

    def send_datagram(self, datagram: bytes | bytearray | memoryview) -> None:
        """Send an already packed datagram (``datagram_images``) without blocking."""
        try:
            self.sock.sendto(datagram, socket.MSG_DONTWAIT, self.destination)
        except OSError as exc:
            raise can.CanOperationError(f"udp_multicast send failed: {exc}") from exc


class DatagramImages(NamedTuple):
    """``frames`` packed datagrams of one message, back to back in ``buffer``."""

    buffer: bytearray
    #: (frames, length) uint8 view of each datagram's payload bytes (rows not contiguous
    #: with each other: stride = one datagram)
    payloads: np.ndarray
    #: one memoryview per datagram, for ``FastWriter.send_datagram``
    datagrams: list[memoryview]


def datagram_images(msg: can.Message, frames: int) -> DatagramImages:
    """``frames`` copies of python-can's packed datagram of ``msg`` and views into them.

    Writing payload row f then sending ``datagrams[f]`` sends exactly what python-can's
    ``pack_message`` would pack for ``msg`` with that payload (``tests/test_can_mcast.py``).
    ``ValueError`` if python-can's layout is not the expected one.
    """
    image = pack_message(msg)
    length = len(msg.data)
    offset = _payload_offset(image, length)
    size = len(image)
    buffer = bytearray(image * frames)
    whole = np.frombuffer(buffer, dtype=np.uint8)
    payloads = np.lib.stride_tricks.as_strided(whole[offset:], shape=(frames, length),
                                               strides=(size, 1))
    mv = memoryview(buffer)
    return DatagramImages(buffer, payloads, [mv[f * size:(f + 1) * size]
                                             for f in range(frames)])


def reader(bus: object, counters: dict[str, int] | None = None) -> FastReader | None:
    """A ``FastReader`` for ``bus`` if it is a python-can udp_multicast bus, else None."""
    mc = _multicast(bus)
    if mc is None:
        return None
    return FastReader(mc._socket, bool(getattr(mc, "timestamp_nanosecond", False)), counters)


def leave_group(bus: object) -> bool:
    """Drop a udp_multicast bus's membership of its group, for a bus that is only written
    to: sending to the group needs none, and every member is handed a copy of every frame
    on the bus, at the sender's cost (~0.5 µs a frame here, even when a socket filter then
    drops it).  The mirror of python-can's join; False where ``bus`` is not a python-can
    udp_multicast bus or the kernel refuses."""
    mc = _multicast(bus)
    group, version = getattr(mc, "group", None), getattr(mc, "ip_version", None)
    if mc is None or not isinstance(group, str) or version not in (4, 6):
        return False
    sock = mc._socket
    try:
        # Linux still hands a socket bound to the port every group *any* socket joined
        # (IP_MULTICAST_ALL defaults to 1): turn that off first, then leave
        if version == 4:
            sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)
            request = socket.inet_pton(socket.AF_INET, group) + struct.pack(
                "@I", socket.INADDR_ANY)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_DROP_MEMBERSHIP, request)
        else:
            sock.setsockopt(socket.IPPROTO_IPV6, _IPV6_MULTICAST_ALL, 0)
            request = socket.inet_pton(socket.AF_INET6, group) + struct.pack("@I", 0)
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_LEAVE_GROUP, request)
    except OSError as exc:
        log.info("can: udp_multicast bus stays in its group: %s", exc)
        return False
    return True


def writer(bus: object, msg: can.Message) -> FastWriter | None:
    """A ``FastWriter`` of ``msg``'s kind of frame for ``bus``, or None (use ``bus.send``)."""
    mc = _multicast(bus)
    dest = getattr(mc, "_send_destination", None)
    if mc is None or not isinstance(dest, tuple):
        return None
    fd_bus = getattr(bus, "protocol", None) in (can.CanProtocol.CAN_FD,
                                                can.CanProtocol.CAN_FD_NON_ISO)
    if msg.is_fd and not fd_bus:
        return None  # python-can refuses these with an error the caller should see
    try:
        return FastWriter(mc._socket, dest, msg)
    except ValueError as exc:
        log.info("can: udp_multicast fast path off for 0x%X: %s", msg.arbitration_id, exc)
        return None
