"""UDP / Unix datagram transport: a block publisher (Sink) and a block reader (Source).

One msgpack datagram per block, schema in ``quatd.wire.schema``.  The source reads each datagram
into one preallocated buffer and, in the usual case, straight into staging arrays in one
compiled pass (``quatd.wire.reader``); whatever that pass does not take goes to
``wire.decode``, which names what is wrong.  The sink never blocks: the socket
is non-blocking and a full buffer (EAGAIN), an absent listener (ECONNREFUSED, a missing Unix
socket) or any other send error is counted and the block is dropped for that destination.

Receive buffers: Linux's default (``net.core.rmem_default``, ~208 KiB) drops bursts.  The
source and ``quatd.wire.client`` ask for ``rcvbuf`` bytes (4 MiB by default) with
SO_RCVBUFFORCE, which works as root; otherwise the request is capped by
``net.core.rmem_max`` (raise it with ``sysctl -w net.core.rmem_max=8388608``).  The size
granted is logged and reported in the counters as ``rcvbuf``.  A Unix datagram socket
queues at most ``net.unix.max_dgram_qlen`` datagrams (10 by default) whatever its buffer:
its reader must keep up, or blocks are dropped (``dropped_full``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import time
from typing import Annotated, Literal

import numpy as np
from pydantic import AfterValidator, Field

from quatd.rotation.conventions import canonical_order
from quatd.stream.block import Block
from quatd.stream.config import Strict, TableConfig
from quatd.stream.plugins import Readings, Sink, Source
from quatd.wire import schema as wire
from quatd.wire.netaddr import bind_datagram, parse_address
from quatd.wire.reader import BodyBlockReader

log = logging.getLogger("quatd.udp")


def _check_address(v: str) -> str:
    parse_address(v)
    return v


#: an address string validated by ``quatd.wire.netaddr.parse_address``
AddressStr = Annotated[str, AfterValidator(_check_address)]


class UdpSink(Sink):
    """Publish each block as one datagram to ``address`` (UDP unicast / multicast or Unix)."""

    class Config(Strict):
        address: AddressStr
        #: "world": corrected vectors; "body": the raw readings (e.g. to feed another quatd)
        publish: Literal["world", "body"] = "world"
        #: add the per-sample attitude (needed by a receiving ``udp`` source)
        include_angles: bool = False
        sndbuf: int = Field(1 << 20, ge=4096)
        multicast_ttl: int = Field(1, ge=0, le=255)
        multicast_loop: bool = True
        #: seconds between reconnection attempts to an absent Unix listener
        retry_s: float = Field(1.0, gt=0)

    @classmethod
    def check(cls, options: Config, table: TableConfig) -> list[str]:
        """Configuration problems that need the table too (reported under ``sink.N``)."""
        size = wire.datagram_size(table.block_size, table.sensors, table.dtype,
                                  options.include_angles)
        if size > wire.MAX_DATAGRAM:
            return [f"a block of {table.block_size} samples × {table.sensors} sensors "
                    f"({table.dtype}) needs {size} bytes, more than one datagram "
                    f"({wire.MAX_DATAGRAM}): lower table.block_size"]
        return []

    def __init__(self, options: Config, table: TableConfig) -> None:
        super().__init__(options, table)
        self.addr = parse_address(options.address)
        self.encoder = wire.Encoder(table.id, table.sample_rate_hz, canonical_order(table.order),
                                    table.units, table.sensors, table.dtype,
                                    frame=options.publish, with_angles=options.include_angles)
        self.sock: socket.socket | None = None
        self.connected = False
        self.next_try = 0.0

    def open(self) -> None:
        # load the datagram writer for this table's block types (no block waits for Numba)
        self.encoder.encode_into(Block(1, self.table.sensors, self.table.dtype))
        a = self.addr
        sock = socket.socket(a.family, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.options.sndbuf)
        if a.multicast:
            if a.family == socket.AF_INET:
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL,
                                self.options.multicast_ttl)
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP,
                                int(self.options.multicast_loop))
            else:
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS,
                                self.options.multicast_ttl)
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_LOOP,
                                int(self.options.multicast_loop))
        sock.setblocking(False)
        self.sock = sock
        self._connect()

    def _connect(self) -> None:
        """Connect (so send errors surface); an absent Unix listener is retried later."""
        self.next_try = time.monotonic() + self.options.retry_s
        try:
            self.sock.connect(self.addr.sockaddr)
            self.connected = True
        except OSError as exc:
            self.connected = False
            self.count("no_listener")
            if self.counters["no_listener"] == 1:
                log.warning("udp sink %s: no listener yet (%s); retrying every %.1f s",
                            self.addr, exc.strerror or exc, self.options.retry_s)

    def send(self, block: Block) -> None:
        if self.sock is None:
            raise RuntimeError("udp sink used before open()")
        if not self.connected:
            if time.monotonic() < self.next_try:
                self.count("dropped")
                return
            self._connect()
            if not self.connected:
                self.count("dropped")
                return
        data = self.encoder.encode_into(block)
        try:
            self.sock.send(data)
        except BlockingIOError:
            self.count("dropped_full")
        except ConnectionRefusedError:
            self.count("refused")  # nobody listening (ICMP port unreachable / no reader)
            if self.addr.family == socket.AF_UNIX:
                self.connected = False
        except OSError as exc:
            self.count("errors")
            if self.counters["errors"] == 1:
                log.warning("udp sink %s: send failed: %s", self.addr, exc)
            if self.addr.family == socket.AF_UNIX:
                self.connected = False
        else:
            self.count("sent")
            self.count("bytes", len(data))

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None


class UdpSource(Source):
    """Read block datagrams of raw body-frame readings with attitude (``publish = "body"``,
    ``include_angles = true`` on the sending side) and feed them to the assembler."""

    class Config(Strict):
        address: AddressStr
        rcvbuf: int = Field(4 << 20, ge=4096)
        #: multicast interface address (IPv4) or name (IPv6)
        interface: str | None = None
        #: datagrams handled per read call at most (keeps the loop responsive)
        burst: int = Field(64, ge=1, le=4096)

    def __init__(self, options: Config, table: TableConfig) -> None:
        super().__init__(options, table)
        self.addr = parse_address(options.address)
        self.sock: socket.socket | None = None
        self.to_table_units = 1.0 / table.angle_scale
        #: the receive buffer (one datagram, and one byte more to tell a truncated one)
        self._rx = bytearray(wire.MAX_DATAGRAM + 1)
        self._rx_u8 = np.frombuffer(self._rx, dtype=np.uint8)
        # every sample costs at least 42 bytes of counters, time, status and angles plus
        # 12 bytes per sensor (float32): no datagram holds more samples than this
        self.reader = BodyBlockReader(table.sensors, len(self._rx) // (42 + 12 * table.sensors)
                                      + 1)

    def open(self) -> None:
        self.sock = bind_datagram(self.addr, self.options.rcvbuf, self.options.interface)
        self.counters["rcvbuf"] = self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        log.info("udp source bound to %s (rcvbuf %d bytes)", self.bound,
                 self.counters["rcvbuf"])

    @property
    def bound(self) -> str:
        """The address actually bound (with the ephemeral port filled in)."""
        name = self.sock.getsockname()
        if self.addr.family == socket.AF_UNIX:
            return f"unix:{name}"
        host = f"[{name[0]}]" if self.addr.family == socket.AF_INET6 else name[0]
        return f"{host}:{name[1]}"

    def fileno(self) -> int | None:
        return self.sock.fileno() if self.sock is not None else None

    def read(self, into: Readings, timeout: float) -> int:
        frames = 0
        sock, rx, read = self.sock, self._rx, self.reader.read
        for _ in range(self.options.burst):
            try:
                size = sock.recv_into(rx)
            except (BlockingIOError, InterruptedError):
                break
            frames += 1
            self.count("datagrams")
            staged = read(self._rx_u8, size)  # the usual case, in one compiled pass
            if staged is not None:
                seq, t, data, angles = staged
                if self.to_table_units != 1.0:
                    np.multiply(angles, self.to_table_units, out=angles)
                into.samples(seq, t, data, angles)
                continue
            try:  # anything else: msgpack, and the error that names what is wrong
                msg = wire.decode(bytes(rx[:size]))
            except wire.WireError as exc:
                self._bad("malformed", exc)
                continue
            h = msg.header
            if h.get("frame") != "body" or msg.angles is None:
                self._bad("wrong_frame", f"frame={h.get('frame')!r}, angles "
                          f"{'present' if msg.angles is not None else 'missing'}")
                continue
            if msg.data.shape[1] != self.table.sensors:
                self._bad("wrong_shape", f"{msg.data.shape[1]} sensors, table has "
                          f"{self.table.sensors}")
                continue
            angles = msg.angles if self.to_table_units == 1.0 else (
                msg.angles * self.to_table_units)
            into.samples(msg.seq, msg.t, msg.data, angles)
        return frames

    def _bad(self, key: str, why: object) -> None:
        self.count(key)
        n = self.counters[key]
        if n & (n - 1) == 0:  # 1st, 2nd, 4th ... occurrence
            log.warning("udp source %s: %s datagram (%s), %d so far", self.addr, key, why, n)

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
            if self.addr.family == socket.AF_UNIX:
                with contextlib.suppress(OSError):
                    os.unlink(self.addr.path)
