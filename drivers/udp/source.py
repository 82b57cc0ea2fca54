"""The ``udp`` source: block datagrams of body-frame readings with attitude.

A sender publishes ``frame = "body"`` blocks with ``angles`` (another quatd's ``udp`` sink
with ``publish = "body"``, ``include_angles = true``, or a controller speaking the schema
of ``quatd.wire.schema``).  Each datagram is read into one preallocated buffer and, in the
usual case, straight into staging arrays in one compiled pass (``quatd.wire.reader``);
whatever that pass does not take goes to ``wire.decode``, which names what is wrong.  When
the datagram's samples are the next in sequence (``Readings.in_order``) the same compiled
call writes them into the block's rows (``reader.read_block_into``) and one call records
them (``commit_rows_in_order``): ``fast_datagrams``; a datagram read but not in sequence
goes to the assembler whole (``fallback_reads``).

Receive buffers: Linux's default (``net.core.rmem_default``, ~208 KiB) drops bursts.  The
source and ``quatd.client`` ask for ``rcvbuf`` bytes (4 MiB by default) with
SO_RCVBUFFORCE, which works as root; otherwise the request is capped by
``net.core.rmem_max`` (raise it with ``sysctl -w net.core.rmem_max=8388608``).  The size
granted is logged and reported in the counters as ``rcvbuf``.  A Unix datagram socket
queues at most ``net.unix.max_dgram_qlen`` datagrams (10 by default) whatever its buffer.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import time

import numpy as np
from quatd.drivers.udp.config import UdpSourceConfig

from quatd.stream.config import TableConfig
from quatd.stream.plugins import Readings, Source
from quatd.stream.support import throttled
from quatd.wire import schema as wire
from quatd.wire.netaddr import bind_datagram, parse_address
from quatd.wire.reader import BodyBlockReader

log = logging.getLogger("quatd.udp")


class UdpSource(Source):
    """Read block datagrams of raw body-frame readings with attitude and feed them to the
    assembler."""

    Config = UdpSourceConfig

    @classmethod
    def endpoint(cls, options: UdpSourceConfig) -> str | None:
        a = parse_address(options.address)
        return None if a.port == 0 and a.family != socket.AF_UNIX else str(a)

    def __init__(self, options: UdpSourceConfig, table: TableConfig, channels=None) -> None:
        super().__init__(options, table, channels)
        self.addr = parse_address(options.address)
        self.sock: socket.socket | None = None
        self.to_table_units = 1.0 / table.angle_scale
        #: the receive buffer (one datagram, and one byte more to tell a truncated one)
        self._rx = bytearray(wire.MAX_DATAGRAM + 1)
        self._rx_u8 = np.frombuffer(self._rx, dtype=np.uint8)
        # every sample costs at least 42 bytes of counters, time, status and angles plus
        # 12 bytes per sensor (float32): no datagram holds more samples than this
        self.reader = BodyBlockReader(table.sensors, len(self._rx) // (42 + 12 * table.sensors)
                                      + 1, table.units, table.sample_rate_hz)
        #: the sending table's id (None: the first block received says it)
        self.sender = options.table
        if self.sender is not None:
            self.reader.expect_table(self.sender)
        #: table units → radians, as the assembler scales angles
        self.scale = table.angle_scale
        #: the compiled in-order path is loaded (``warm``)
        self._direct = False

    def warm(self, block) -> None:
        """Load the in-order path's compiled call for ``block``'s types (the pool's)."""
        self.reader.bind_into(self._rx_u8, block)
        self._direct = True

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
        frames = fast = 0
        sock, rx, buf, reader = self.sock, self._rx, self._rx_u8, self.reader
        try:
            for _ in range(self.options.burst):
                try:
                    size = sock.recv_into(rx)
                except (BlockingIOError, InterruptedError):
                    break
                frames += 1
                direct = into.in_order() if self._direct else None
                if direct is not None:  # the usual case: the next samples, in one call
                    n = reader.read_into(buf, size, direct[1], direct[0], self.to_table_units,
                                         self.scale, time.monotonic_ns())
                    if n > 0:
                        into.commit_rows_in_order(n, float(reader.t[n - 1]), reader.held)
                        fast += 1
                    elif n == 0:  # read, not the next in sequence: the assembler sorts it
                        self.count("fallback_reads")
                        seq, t, data, angles = reader.staged()
                        into.samples(seq, t, data, angles)
                    else:
                        self._decode(into, size)
                elif (staged := reader.read(buf, size)) is not None:  # one compiled pass
                    seq, t, data, angles = staged
                    if self.to_table_units != 1.0:
                        np.multiply(angles, self.to_table_units, out=angles)
                    into.samples(seq, t, data, angles)
                else:
                    self._decode(into, size)
                if into.ready():  # a block is full: let the loop publish it first
                    break
        finally:  # counted once per read, after the block's samples are in
            self.count("datagrams", frames)
            if fast:
                self.count("fast_datagrams", fast)
        return frames

    def _decode(self, into: Readings, size: int) -> None:
        """Anything the compiled reader did not take: msgpack, and the error that names
        what is wrong."""
        try:
            msg = wire.decode(bytes(self._rx[:size]))
        except wire.WireError as exc:
            self._bad("malformed", exc)
            return
        h = msg.header
        if h.get("frame") != "body" or msg.angles is None:
            self._bad("wrong_frame", f"frame={h.get('frame')!r}, angles "
                      f"{'present' if msg.angles is not None else 'missing'}")
            return
        if msg.data.shape[1] != self.table.sensors:
            self._bad("wrong_shape", f"{msg.data.shape[1]} sensors, table has "
                      f"{self.table.sensors}")
            return
        t = self.table
        if h.get("units") != t.units:
            self._bad("wrong_units", f"units {h.get('units')!r}, the table's are {t.units!r}")
            return
        rate = h.get("rate")
        if not isinstance(rate, int | float) or abs(rate - t.sample_rate_hz) > (
                1e-6 * t.sample_rate_hz):
            self._bad("wrong_rate", f"rate {rate!r} Hz, the table's is {t.sample_rate_hz:g}")
            return
        sender = h.get("table")
        if self.sender is None and isinstance(sender, str):
            self.sender = sender  # the first block names the table this source takes
            self.reader.expect_table(sender)
            log.info("udp source %s: taking the blocks of table %r (others are dropped)",
                     self.addr, sender)
        if sender != self.sender:
            self._bad("wrong_table", f"table {sender!r}, this source takes {self.sender!r}")
            return
        angles = msg.angles if self.to_table_units == 1.0 else (
            msg.angles * self.to_table_units)
        into.samples(msg.seq, msg.t, msg.data, angles)

    def _bad(self, key: str, why: object) -> None:
        throttled(log, self.counters, key, "udp source %s: %s datagram (%s)", self.addr, key,
                  why)

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
            if self.addr.family == socket.AF_UNIX:
                with contextlib.suppress(OSError):
                    os.unlink(self.addr.path)
