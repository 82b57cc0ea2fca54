"""Batch datagram receive: Linux ``recvmmsg(2)`` through ctypes (Python's socket has none).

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

    def _set_gap(self, gap_s: float) -> None:
        if gap_s != self._gap:  # a zero timeval would mean "wait forever": at least 1 µs
            sec, usec = divmod(max(1, round(gap_s * 1e6)), 1_000_000)
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO,
                                 struct.pack("@ll", sec, usec))
            self._gap = gap_s

    def recv(self, n: int, gap_s: float) -> list[tuple[bytes, list[tuple[int, int, bytes]]]]:
        """Up to ``n`` datagrams (``n <= capacity``) as ``(data, ancillary)`` pairs.

        Blocks until ``n`` have arrived or none arrived for ``gap_s`` s (then returns the
        ones before; possibly none).  ``OSError`` for a failing socket; an empty list when
        the wait timed out, was interrupted, or the socket is non-blocking and empty.
        """
        n = min(n, self.capacity)
        self._set_gap(gap_s)
        for i in range(n):
            h = self._msgs[i].hdr
            h.controllen = self.control
            h.flags = 0
        got = _RECVMMSG(self.sock.fileno(), self._msgs, n, 0, None)
        if got < 0:
            err = ctypes.get_errno()
            if err in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EINTR):
                return []
            raise OSError(err, os.strerror(err))
        out = []
        for i in range(got):
            length = self._msgs[i].len
            start = i * self.max_datagram
            data = bytes(self._view[start:start + min(length, self.max_datagram)])
            out.append((data, self._ancillary(i, self._msgs[i].hdr.controllen)))
        return out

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
