"""A small Modbus TCP server over one register image, for the simulated controller.

The bench's controller writes its samples and reads quatd's results thousands of times a
second; through pymodbus' asyncio server each of those is a coroutine handed across threads
(~360 µs) and each request it serves ~150–280 µs of Python, so the controller, not quatd,
set the bench's latency and losses.  Here the controller touches the NumPy image directly
under a lock, and one thread serves FC 3 / 4 (read holding / input: one image answers
both), 6 and 16 (write), 23 (write then read), 1 / 2 (read coils / discrete inputs), 5
and 15 (write coils) from it with ``selectors``; anything else gets exception 1, an
address outside the image exception 2.  quatd's client is tested against pymodbus' and
pyModbusTCP's servers as well; this one is only the bench's and the tests' controller.
"""

from __future__ import annotations

import selectors
import socket
import struct
import threading

import numpy as np


class RegisterServer:
    """Serve ``size`` registers on ``host:port`` (0: any free port) from ``regs``.

    One image answers holding and input reads alike, unless ``split``: then input registers
    (FC 4) are ``inputs``, a second image, as a PLC keeps them.  Coils and discrete inputs
    are their own, one entry (0 or 1) a bit.  ``flat`` holds them all: holding, (input,)
    coils, discrete inputs, ``size`` each.
    """

    def __init__(self, size: int, host: str = "127.0.0.1", port: int = 0,
                 split: bool = False) -> None:
        rows = 4 if split else 3
        self.flat = np.zeros(rows * size, dtype=np.uint16)
        self.regs = self.flat[:size]
        self.inputs = self.flat[size:2 * size] if split else self.regs
        self.coils = self.flat[(rows - 2) * size:(rows - 1) * size]
        self.discrete = self.flat[(rows - 1) * size:]
        #: held while a request is served and while the owner reads or writes ``regs``
        self.lock = threading.Lock()
        self.listener = socket.create_server((host, port))
        self.listener.setblocking(False)
        self.port = self.listener.getsockname()[1]
        self.sel = selectors.DefaultSelector()
        self.sel.register(self.listener, selectors.EVENT_READ)
        self.wake_r, self.wake_w = socket.socketpair()
        self.sel.register(self.wake_r, selectors.EVENT_READ)
        self.bufs: dict[socket.socket, bytearray] = {}
        self.stopping = False
        self.thread = threading.Thread(target=self._serve, name="modbus-registers",
                                       daemon=True)

    def start(self) -> None:
        self.thread.start()

    def _serve(self) -> None:
        while not self.stopping:
            for key, _ in self.sel.select(1.0):
                s = key.fileobj
                if s is self.listener:
                    self._accept()
                elif s is self.wake_r:
                    return
                else:
                    self._receive(s)  # type: ignore[arg-type]

    def _accept(self) -> None:
        try:
            conn, _ = self.listener.accept()
        except OSError:
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.setblocking(True)  # replies are small: a blocking send never waits long
        self.bufs[conn] = bytearray()
        self.sel.register(conn, selectors.EVENT_READ)

    def _drop(self, conn: socket.socket) -> None:
        self.sel.unregister(conn)
        self.bufs.pop(conn, None)
        conn.close()

    def _receive(self, conn: socket.socket) -> None:
        try:
            data = conn.recv(65536)
        except OSError:
            data = b""
        if not data:
            self._drop(conn)
            return
        buf = self.bufs[conn]
        buf += data
        out = bytearray()
        while len(buf) >= 7:
            tid, proto, length, unit = struct.unpack_from(">HHHB", buf, 0)
            if proto != 0 or not 2 <= length <= 254:
                self._drop(conn)
                return
            if len(buf) < 6 + length:
                break
            pdu = bytes(buf[7:6 + length])
            del buf[:6 + length]
            reply = self._answer(pdu)
            out += struct.pack(">HHHB", tid, 0, len(reply) + 1, unit) + reply
        if out:
            try:
                conn.sendall(out)
            except OSError:
                self._drop(conn)

    def _answer(self, pdu: bytes) -> bytes:
        fc = pdu[0]
        n = len(self.regs)
        with self.lock:
            if fc in (3, 4) and len(pdu) == 5:
                a, q = struct.unpack_from(">HH", pdu, 1)
                if not 1 <= q <= 125:
                    return bytes((fc | 0x80, 3))
                if a + q > n:
                    return bytes((fc | 0x80, 2))
                src = self.inputs if fc == 4 else self.regs
                return bytes((fc, 2 * q)) + src[a:a + q].astype(">u2").tobytes()
            if fc in (1, 2) and len(pdu) == 5:
                a, q = struct.unpack_from(">HH", pdu, 1)
                if not 1 <= q <= 2000:
                    return bytes((fc | 0x80, 3))
                if a + q > n:
                    return bytes((fc | 0x80, 2))
                bits = (self.coils if fc == 1 else self.discrete)[a:a + q] != 0
                packed = np.packbits(bits, bitorder="little").tobytes()
                return bytes((fc, len(packed))) + packed
            if fc == 5 and len(pdu) == 5:
                a, v = struct.unpack_from(">HH", pdu, 1)
                if v not in (0, 0xFF00):
                    return bytes((fc | 0x80, 3))
                if a >= n:
                    return bytes((fc | 0x80, 2))
                self.coils[a] = v != 0
                return pdu
            if fc == 15 and len(pdu) >= 6:
                a, q, nb = struct.unpack_from(">HHB", pdu, 1)
                if not 1 <= q <= 1968 or nb != (q + 7) // 8 or len(pdu) != 6 + nb:
                    return bytes((fc | 0x80, 3))
                if a + q > n:
                    return bytes((fc | 0x80, 2))
                bits = np.unpackbits(np.frombuffer(pdu, dtype=np.uint8, offset=6),
                                     bitorder="little")[:q]
                self.coils[a:a + q] = bits
                return pdu[:5]
            if fc == 6 and len(pdu) == 5:
                a, v = struct.unpack_from(">HH", pdu, 1)
                if a >= n:
                    return bytes((fc | 0x80, 2))
                self.regs[a] = v
                return pdu
            if fc == 16 and len(pdu) >= 6:
                a, q, nb = struct.unpack_from(">HHB", pdu, 1)
                if not 1 <= q <= 123 or nb != 2 * q or len(pdu) != 6 + nb:
                    return bytes((fc | 0x80, 3))
                if a + q > n:
                    return bytes((fc | 0x80, 2))
                self.regs[a:a + q] = np.frombuffer(pdu, dtype=">u2", count=q, offset=6)
                return pdu[:5]
            if fc == 23 and len(pdu) >= 10:  # the write first, then the read
                ra, rq, wa, wq, nb = struct.unpack_from(">HHHHB", pdu, 1)
                if (not 1 <= rq <= 125 or not 1 <= wq <= 121 or nb != 2 * wq
                        or len(pdu) != 10 + nb):
                    return bytes((fc | 0x80, 3))
                if ra + rq > n or wa + wq > n:
                    return bytes((fc | 0x80, 2))
                self.regs[wa:wa + wq] = np.frombuffer(pdu, dtype=">u2", count=wq, offset=10)
                return bytes((fc, 2 * rq)) + self.regs[ra:ra + rq].astype(">u2").tobytes()
        return bytes((fc | 0x80, 1))

    def close(self) -> None:
        self.stopping = True
        self.wake_w.send(b"x")
        if self.thread.is_alive():
            self.thread.join(5)
        for conn in list(self.bufs):
            self._drop(conn)
        self.sel.close()
        self.listener.close()
        self.wake_r.close()
        self.wake_w.close()
