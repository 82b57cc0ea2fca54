"""The ``udp`` sink: each block as one datagram (``quatd.wire.schema``), never blocking.

The socket is non-blocking: a full buffer (EAGAIN), an absent listener (ECONNREFUSED, a
missing Unix socket) or any other send error is counted and the block is dropped for that
destination; an absent Unix listener is looked for again every ``retry_s``.
"""

from __future__ import annotations

import logging
import socket

from quatd.drivers.udp.config import UdpSinkConfig

from quatd.rotation.conventions import canonical_order
from quatd.stream.block import Block
from quatd.stream.config import TableConfig
from quatd.stream.plugins import Sink
from quatd.stream.support import Backoff, throttled
from quatd.wire import schema as wire
from quatd.wire.netaddr import parse_address

log = logging.getLogger("quatd.udp")


class UdpSink(Sink):
    """Publish each block as one datagram to ``address`` (UDP unicast / multicast or Unix)."""

    Config = UdpSinkConfig

    @classmethod
    def endpoint(cls, options: UdpSinkConfig) -> str | None:
        return f"{parse_address(options.address)} {options.publish}"

    @classmethod
    def check(cls, options: UdpSinkConfig, table: TableConfig, channels) -> list[str]:
        problems = []
        for i, name in enumerate(options.channels):
            if name not in channels:
                problems.append(f"channels.{i}: no channel {name!r} (channels: "
                                f"{', '.join(channels)})")
            elif name in ("seq", "t", "status", "angles", "accel", "world"):
                problems.append(f"channels.{i}: {name!r} is always in the datagram")
        if problems:
            return problems
        size = wire.datagram_size(table.block_size, table.sensors, table.dtype,
                                  options.include_angles,
                                  [channels[name] for name in options.channels])
        if size > wire.MAX_DATAGRAM:
            return [f"a block of {table.block_size} samples × {table.sensors} sensors "
                    f"({table.dtype}) needs {size} bytes, more than one datagram "
                    f"({wire.MAX_DATAGRAM}): lower table.block_size"]
        return []

    def __init__(self, options: UdpSinkConfig, table: TableConfig, channels=None) -> None:
        super().__init__(options, table, channels)
        self.addr = parse_address(options.address)
        self.encoder = wire.Encoder(table.id, table.sample_rate_hz, canonical_order(table.order),
                                    table.units, table.sensors, table.dtype,
                                    frame=options.publish, with_angles=options.include_angles,
                                    channels=[self.channels[c] for c in options.channels])
        self.sock: socket.socket | None = None
        self.connected = False
        self.retry = Backoff(options.retry_s, options.retry_s)

    def warm(self, block: Block) -> None:
        self.encoder.encode_into(block)  # binds the datagram writer to this block

    def open(self) -> None:
        a, o = self.addr, self.options
        sock = socket.socket(a.family, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, o.sndbuf)
        if a.multicast:
            if a.family == socket.AF_INET:
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, o.multicast_ttl)
                sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP,
                                int(o.multicast_loop))
            else:
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS,
                                o.multicast_ttl)
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_LOOP,
                                int(o.multicast_loop))
        sock.setblocking(False)
        self.sock = sock
        self._connect()

    def _connect(self) -> None:
        """Connect (so send errors surface); an absent Unix listener is retried later."""
        try:
            self.sock.connect(self.addr.sockaddr)
            self.connected = True
            self.retry.succeeded()
        except OSError as exc:
            self.connected = False
            self.retry.failed()
            throttled(log, self.counters, "no_listener", "udp sink %s: no listener (%s); "
                      "retrying every %.1f s", self.addr, exc.strerror or exc,
                      self.options.retry_s)

    def send(self, block: Block) -> None:
        if self.sock is None:
            raise RuntimeError("udp sink used before open()")
        if not self.connected:
            if self.retry.ready():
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
            throttled(log, self.counters, "errors", "udp sink %s: send failed: %s",
                      self.addr, exc)
            if self.addr.family == socket.AF_UNIX:
                self.connected = False
        else:
            self.count("sent")
            self.count("bytes", len(data))

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
