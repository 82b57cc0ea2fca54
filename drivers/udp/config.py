"""Configuration of the ``udp`` source and sink (every key: ``README.md`` beside this file)."""

from __future__ import annotations

import ipaddress
import re
import socket
from typing import Annotated, Literal

from pydantic import AfterValidator, Field, model_validator

from quatd.stream.config import Strict
from quatd.wire.netaddr import parse_address


def _check_address(v: str) -> str:
    parse_address(v)
    return v


#: an address string validated by ``quatd.wire.netaddr.parse_address``
AddressStr = Annotated[str, AfterValidator(_check_address)]
#: the largest socket buffer the kernel takes (an int; it doubles it)
MAX_BUFFER = (1 << 31) - 1


class UdpSinkConfig(Strict):
    address: AddressStr
    #: "world": corrected vectors; "body": the raw readings (e.g. to feed another quatd)
    publish: Literal["world", "body"] = "world"
    #: add the per-sample attitude (needed by a receiving ``udp`` source)
    include_angles: bool = False
    #: channels a stage adds, each carried as a field of its own (``quatd.wire.schema``)
    channels: list[str] = Field(default_factory=list)
    sndbuf: int = Field(1 << 20, ge=4096, le=MAX_BUFFER)
    multicast_ttl: int = Field(1, ge=0, le=255)
    multicast_loop: bool = True
    #: seconds between reconnection attempts to an absent Unix listener
    retry_s: float = Field(1.0, gt=0, le=3600)


class UdpSourceConfig(Strict):
    address: AddressStr
    rcvbuf: int = Field(4 << 20, ge=4096, le=MAX_BUFFER)
    #: multicast interface address (IPv4) or name (IPv6)
    interface: str | None = None
    #: datagrams handled per read call at most (keeps the loop responsive)
    burst: int = Field(64, ge=1, le=4096)
    #: the sending table's id: blocks of any other are dropped (default: the id of the
    #: first block received, logged)
    table: str | None = Field(None, min_length=1)

    @model_validator(mode="after")
    def _interface(self) -> UdpSourceConfig:
        if self.interface is None:
            return self
        a = parse_address(self.address)
        if not a.multicast:
            raise ValueError("interface: only a multicast address is joined on an interface")
        if a.family == socket.AF_INET:
            try:
                ipaddress.IPv4Address(self.interface)
            except ValueError:
                raise ValueError(f"interface: {self.interface!r} is not an IPv4 address (an "
                                 "IPv4 group is joined on an interface's address)") from None
        elif not re.fullmatch(r"[A-Za-z0-9_.:@-]{1,15}", self.interface):
            raise ValueError(f"interface: {self.interface!r} is not an interface name")
        return self
