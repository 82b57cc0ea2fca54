"""Batch datagram receive and send: Linux ``recvmmsg(2)`` / ``sendmmsg(2)`` through ctypes
(Python's socket has neither).

``BatchReceiver.recv(n, gap_s)`` blocks *in the kernel* until ``n`` datagrams have arrived,
or none has for ``gap_s`` seconds (``SO_RCVTIMEO``), and returns them with their ancillary
data in the form ``socket.recvmsg`` gives.  The pipeline uses it to let a block's first
frames arrive without a Python-level wake-up per frame (each one costs more CPU than the
frame's own work), while the frame that completes the block is still met in ``select`` and
handled alone: the block's latency is still set by its last frame (though that frame is
handled somewhat slower than with a wake per frame: ``quatd.stream.wakeup``, BENCHMARKS.md),
and unlike a timed sleep it cannot oversleep a frame that arrives early.

Every buffer is allocated once (``capacity`` datagrams of ``max_datagram`` bytes and
``control`` bytes of ancillary data each); per call only the lengths are reset.  A signal
interrupts the wait (the call returns what it has).  Off Linux, or without ``recvmmsg``
in the C library, ``BatchReceiver.available`` is False and callers use their normal path.

``BatchSender`` sends datagrams that live in fixed buffers (a CAN sink's packed frames, a
relay's block) in one ``sendmmsg`` per run of them: the message headers, their iovecs and
the destination's address are made once, per call only the first message and the count
are chosen.  It never blocks (``MSG_DONTWAIT``) and reports each datagram the kernel
refused, so a caller counts exactly what a ``sendto`` per datagram would have counted.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import socket
import struct


class _IOVec(ctypes.Structure):
    _fields_ = [("base", ctypes.c_void_p), ("len", ctypes.c_size_t)]


class _MsgHdr(ctypes.Structure):
    _fields_ = [("name", ctypes.c_void_p), ("namelen", ctypes.c_uint32),
                ("iov", ctypes.POINTER(_IOVec)), ("iovlen", ctypes.c_size_t),
                ("control", ctypes.c_void_p), ("controllen", ctypes.c_size_t),
                ("flags", ctypes.c_int)]


class _MMsgHdr(ctypes.Structure):
    _fields_ = [("hdr", _MsgHdr), ("len", ctypes.c_uint)]


#: bytes of one ``struct mmsghdr`` (a row of ``BatchReceiver.headers``)
HEADER_SIZE = ctypes.sizeof(_MMsgHdr)

_CMSG_HEADER = struct.Struct("@Nii")  # struct cmsghdr: cmsg_len, cmsg_level, cmsg_type
_ALIGN = ctypes.sizeof(ctypes.c_size_t)


def _libc_recvmmsg():
    if not hasattr(socket, "CMSG_SPACE") or os.uname().sysname != "Linux":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        fn = libc.recvmmsg
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.POINTER(_MMsgHdr), ctypes.c_uint, ctypes.c_int,
                   ctypes.c_void_p]
    fn.restype = ctypes.c_int
    return fn


_RECVMMSG = _libc_recvmmsg()


def _libc_sendmmsg():
    if os.uname().sysname != "Linux":
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        fn = libc.sendmmsg
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int]
    fn.restype = ctypes.c_int
    return fn


_SENDMMSG = _libc_sendmmsg()
_MSG_DONTWAIT = getattr(socket, "MSG_DONTWAIT", 0x40)
_SENDMMSG_MAX = 1024  # UIO_MAXIOV: the kernel sends at most this many per call


def sockaddr(family: int, address: tuple) -> ctypes.Array:
    """``address`` (as ``socket.sendto`` takes it) as the C ``struct sockaddr_in`` /
    ``sockaddr_in6`` a message header names; ``ValueError`` for another family."""
    if family == socket.AF_INET:
        host, port = address[0], address[1]
        raw = struct.pack("=H", socket.AF_INET) + struct.pack("!H", port) + socket.inet_pton(
            socket.AF_INET, socket.gethostbyname(host) if host else "0.0.0.0") + bytes(8)
    elif family == socket.AF_INET6:
        host, port = address[0], address[1]
        flow = address[2] if len(address) > 2 else 0
        scope = address[3] if len(address) > 3 else 0
        raw = (struct.pack("=H", socket.AF_INET6) + struct.pack("!HI", port, flow)
               + socket.inet_pton(socket.AF_INET6, host or "::") + struct.pack("=I", scope))
    else:
        raise ValueError(f"sendmmsg: no address layout for family {family}")
    buf = (ctypes.c_char * len(raw)).from_buffer_copy(raw)
    return buf


class BatchSender:
    """Send fixed datagrams of a non-blocking-sent socket in one ``sendmmsg`` per run.

    ``datagrams`` are buffers that stay where they are (bytearrays, writable memoryviews
    of one, ctypes arrays): their bytes may change between calls, never their place or
    length.  ``destination`` (a ``sendto`` address) is where each goes; None for a
    connected socket.  The sender keeps references to the buffers.
    """

    available = _SENDMMSG is not None

    def __init__(self, sock: socket.socket, datagrams: list, destination: tuple | None = None
                 ) -> None:
        if not self.available:
            raise OSError("sendmmsg is not available on this system")
        self.sock = sock
        n = len(datagrams)
        self.count = n
        self._keep = []  # what the iovecs point into
        self._iov = (_IOVec * max(1, n))()
        self._msgs = (_MMsgHdr * max(1, n))()
        self._name = (sockaddr(sock.family, destination) if destination is not None
                      else None)
        name = ctypes.addressof(self._name) if self._name is not None else None
        for i, d in enumerate(datagrams):
            mv = memoryview(d).cast("B")
            if mv.readonly:
                raise ValueError("sendmmsg: a datagram's buffer must be writable (fixed)")
            arr = (ctypes.c_char * len(mv)).from_buffer(mv)
            self._keep.append(arr)
            self._iov[i].base = ctypes.addressof(arr)
            self._iov[i].len = len(mv)
            h = self._msgs[i].hdr
            h.name = name
            h.namelen = ctypes.sizeof(self._name) if self._name is not None else 0
            h.iov = ctypes.pointer(self._iov[i])
            h.iovlen = 1
        self._base = ctypes.addressof(self._msgs)
        self._size = ctypes.sizeof(_MMsgHdr)

    def send(self, first: int, n: int) -> tuple[int, int]:
        """Send datagrams ``first`` .. ``first + n - 1`` (in order, without blocking) until
        the kernel refuses one: ``(sent, errno)``, ``errno`` 0 when all were sent, else
        the refusal of datagram ``first + sent`` (EAGAIN: the buffer is full), which was
        not sent.  The caller decides whether to go on after it (``send_all``)."""
        got = _SENDMMSG(self.sock.fileno(), self._base + first * self._size,
                        min(n, _SENDMMSG_MAX), _MSG_DONTWAIT)
        if got < 0:
            return 0, ctypes.get_errno() or errno.EIO
        if got == 0 and n > 0:  # never seen: treated as a refusal, so no caller loops on it
            return 0, errno.EAGAIN
        return got, 0

    def send_all(self, first: int, n: int) -> tuple[int, list[int]]:
        """Send datagrams ``first`` .. ``first + n - 1`` as a ``sendto`` loop over them
        would: a refused datagram is skipped (and reported), the rest still tried.  Returns
        ``(sent, errnos)``, one errno per datagram refused (in order)."""
        sent = 0
        errs: list[int] = []
        end = first + n
        i = first
        while i < end:
            got, err = self.send(i, end - i)
            sent += got
            i += got
            if err == errno.EINTR:  # a signal before anything was sent: try it again
                continue
            if err:
                errs.append(err)
                i += 1  # that one was refused: as a sendto loop, go on with the next
        return sent, errs


class BatchReceiver:
    """Receive up to ``capacity`` datagrams of a blocking socket in one system call."""

    available = _RECVMMSG is not None

    def __init__(self, sock: socket.socket, capacity: int, max_datagram: int,
                 control: int = 0) -> None:
        if not self.available:
            raise OSError("recvmmsg is not available on this system")
        self.sock = sock
        self.capacity = capacity
        self.max_datagram = max_datagram
        self.control = control
        self._data = (ctypes.c_char * (capacity * max_datagram))()
        self._anc = (ctypes.c_char * max(1, capacity * control))()
        self._iov = (_IOVec * capacity)()
        self._msgs = (_MMsgHdr * capacity)()
        base = ctypes.addressof(self._data)
        anc = ctypes.addressof(self._anc)
        for i in range(capacity):
            self._iov[i].base = base + i * max_datagram
            self._iov[i].len = max_datagram
            h = self._msgs[i].hdr
            h.iov = ctypes.pointer(self._iov[i])
            h.iovlen = 1
            h.control = anc + i * control if control else None
        self._view = memoryview(self._data).cast("B")
        self._anc_view = memoryview(self._anc).cast("B")
        self._gap: float | None = None
        self._np_data = None
        self._np_headers = None
        #: every header's control length is 0 (``recv_raw(control=False)``)
        self._no_control = False

    def _set_gap(self, gap_s: float) -> None:
        if gap_s != self._gap:  # a zero timeval would mean "wait forever": at least 1 µs
            sec, usec = divmod(max(1, round(gap_s * 1e6)), 1_000_000)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO,
                                 struct.pack("@ll", sec, usec))
            self._gap = gap_s

    def recv_raw(self, n: int, gap_s: float, wait: bool = True, control: bool = True) -> int:
        """Like ``recv``, but the datagrams stay in the receiver's buffers: returns how many
        arrived (0: none, timed out, interrupted).  Datagram ``i`` is then
        ``data[i, :length(i)]`` (``data``, ``headers`` for compiled readers; ``datagram``
        for Python).  ``wait=False``: take what is queued, never block (``MSG_DONTWAIT``).
        ``control=False``: no ancillary data (none is asked for, so the headers need no
        reset per call: no Python per datagram).  ``OSError`` for a failing socket."""
        n = min(n, self.capacity)
        if wait:
            self._set_gap(gap_s)
        msgs = self._msgs
        if control and self.control:
            for i in range(n):  # the kernel wrote back what the last call used
                msgs[i].hdr.controllen = self.control
            self._no_control = False
        elif not self._no_control:
            for i in range(self.capacity):
                msgs[i].hdr.controllen = 0
            self._no_control = True
        got = _RECVMMSG(self.sock.fileno(), msgs, n, 0 if wait else _MSG_DONTWAIT, None)
        if got < 0:
            err = ctypes.get_errno()
            if err in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR):
                return 0
            raise OSError(err, os.strerror(err))
        return got

    @property
    def data(self):
        """(capacity, max_datagram) uint8 array over the datagram buffers (made once)."""
        if self._np_data is None:
            import numpy as np

            self._np_data = np.frombuffer(self._data, dtype=np.uint8).reshape(
                self.capacity, self.max_datagram)
            self._np_headers = np.frombuffer(self._msgs, dtype=np.uint8).reshape(
                self.capacity, ctypes.sizeof(_MMsgHdr))
        return self._np_data

    @property
    def headers(self):
        """(capacity, sizeof(struct mmsghdr)) uint8 array over the message headers: datagram
        ``i``'s length is the native uint32 at ``LENGTH_AT`` of row ``i``."""
        self.data  # noqa: B018 - makes both views
        return self._np_headers

    #: where ``struct mmsghdr``'s ``msg_len`` is in a header row
    LENGTH_AT = _MMsgHdr.len.offset

    def datagram(self, i: int) -> tuple[bytes, list[tuple[int, int, bytes]]]:
        """Datagram ``i`` of the last ``recv_raw`` as ``recv`` gives it."""
        length = self._msgs[i].len
        start = i * self.max_datagram
        data = bytes(self._view[start:start + min(length, self.max_datagram)])
        return data, self._ancillary(i, self._msgs[i].hdr.controllen)

    def recv(self, n: int, gap_s: float) -> list[tuple[bytes, list[tuple[int, int, bytes]]]]:
        """Up to ``n`` datagrams (``n <= capacity``) as ``(data, ancillary)`` pairs.

        Blocks until ``n`` have arrived or none arrived for ``gap_s`` s (then returns the
        ones before; possibly none).  ``OSError`` for a failing socket; an empty list when
        the wait timed out, was interrupted, or the socket is non-blocking and empty.
        """
        got = self.recv_raw(n, gap_s)
        return [self.datagram(i) for i in range(got)]

    def _ancillary(self, i: int, length: int) -> list[tuple[int, int, bytes]]:
        """The control messages of datagram ``i``, as ``socket.recvmsg`` lists them."""
        items = []
        buf = self._anc_view[i * self.control:i * self.control + min(length, self.control)]
        at = 0
        while at + _CMSG_HEADER.size <= len(buf):
            clen, level, kind = _CMSG_HEADER.unpack_from(buf, at)
            if clen < _CMSG_HEADER.size or at + clen > len(buf):
                break
            items.append((level, kind, bytes(buf[at + _CMSG_HEADER.size:at + clen])))
            at += (clen + _ALIGN - 1) // _ALIGN * _ALIGN
        return items
