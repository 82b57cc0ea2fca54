"""Configuration of the ``udp`` source and sink (every key: ``README.md`` beside this file)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import AfterValidator, Field

from quatd.stream.config import Strict
from quatd.wire.netaddr import parse_address


def _check_address(v: str) -> str:
    parse_address(v)
    return v


#: an address string validated by ``quatd.wire.netaddr.parse_address``
AddressStr = Annotated[str, AfterValidator(_check_address)]


class UdpSinkConfig(Strict):
    address: AddressStr
    #: "world": corrected vectors; "body": the raw readings (e.g. to feed another quatd)
    publish: Literal["world", "body"] = "world"
    #: add the per-sample attitude (needed by a receiving ``udp`` source)
    include_angles: bool = False
    #: channels a stage adds, each carried as a field of its own (``quatd.wire.schema``)
    channels: list[str] = Field(default_factory=list)
    sndbuf: int = Field(1 << 20, ge=4096)
    multicast_ttl: int = Field(1, ge=0, le=255)
    multicast_loop: bool = True
    #: seconds between reconnection attempts to an absent Unix listener
    retry_s: float = Field(1.0, gt=0)


class UdpSourceConfig(Strict):
    address: AddressStr
    rcvbuf: int = Field(4 << 20, ge=4096)
    #: multicast interface address (IPv4) or name (IPv6)
    interface: str | None = None
    #: datagrams handled per read call at most (keeps the loop responsive)
    burst: int = Field(64, ge=1, le=4096)
