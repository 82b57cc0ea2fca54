"""Configuration of the ``can`` source and sink (every key: ``README.md`` beside this file)."""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Any, Literal

import can
from pydantic import Field, ValidationInfo, field_validator, model_validator

from quatd.stream.config import Strict


class FrameConfig(Strict):
    message: str
    seq: str | None = None
    timestamp: str | None = None
    status: str | None = None
    samples: int = Field(1, ge=1, le=64)
    signals: dict[str, str] = Field(default_factory=dict)


class CanConfig(Strict):
    dbc: Path
    #: passed to ``can.Bus`` unchanged (checked: a known ``interface``; for udp_multicast a
    #: multicast ``channel`` and a ``port``)
    bus: dict[str, Any] = Field(default_factory=lambda: {"interface": "virtual"})
    seq_bits: int = Field(16, ge=1, le=64)
    time_source: Literal["counter", "signal", "receive"] = "counter"
    #: receive buffer for socket-based interfaces (udp_multicast, socketcan), bytes
    rcvbuf: int = Field(8 << 20, ge=4096)
    #: frames handled per read at most
    burst: int = Field(256, ge=1)
    #: drop unwanted ids in the kernel (udp_multicast: a BPF socket filter; socketcan:
    #: CAN_RAW filters).  Such frames are then not counted as ``unknown`` / ``other_dbc``.
    kernel_filter: bool = True
    #: udp_multicast: receive and send on the bus's socket directly, in python-can's wire
    #: format (``quatd.drivers.can.mcast``), instead of ``bus.recv`` / ``bus.send``
    fast_path: bool = True
    #: capped exponential backoff between bus reopen attempts, seconds
    reopen_min_s: float = Field(0.1, gt=0, le=3600)
    reopen_max_s: float = Field(5.0, gt=0, le=3600)
    frame: list[FrameConfig] = Field(min_length=1)

    @field_validator("bus")
    @classmethod
    def _bus(cls, v: dict[str, Any]) -> dict[str, Any]:
        return check_bus(v)

    @model_validator(mode="after")
    def _backoff(self) -> CanConfig:
        if self.reopen_max_s < self.reopen_min_s:
            raise ValueError("reopen_max_s: must not be below reopen_min_s")
        return self

    @field_validator("dbc", mode="before")
    @classmethod
    def _resolve(cls, v: Any, info: ValidationInfo) -> Any:
        if not isinstance(v, str | Path):
            return v  # the type check names it
        if not str(v).strip():
            raise ValueError("give the DBC file's path")
        v = Path(v)
        base = (info.context or {}).get("base_dir")
        p = v if v.is_absolute() or base is None else Path(base) / v
        if not p.is_file():
            raise ValueError(f"DBC file {str(p)!r} not found")
        return p



def check_bus(bus: dict[str, Any]) -> dict[str, Any]:
    """The ``bus`` table, as far as it can be checked without opening it: ``ValueError``
    naming what python-can would refuse (an interface it does not know, a udp_multicast
    group that is not one, a port out of range, settings of the wrong type)."""
    interface = bus.get("interface")
    if not isinstance(interface, str):
        raise ValueError("interface: give python-can's interface (socketcan, pcan, kvaser, "
                         "vector, virtual, udp_multicast, ...)")
    if interface not in can.interfaces.VALID_INTERFACES:
        raise ValueError(f"interface: unknown interface {interface!r} (known: "
                         f"{', '.join(sorted(can.interfaces.VALID_INTERFACES))})")
    for key in ("fd", "receive_own_messages"):
        if key in bus and not isinstance(bus[key], bool):
            raise ValueError(f"{key}: expected true or false, got {bus[key]!r}")
    for key in ("bitrate", "data_bitrate"):
        if key in bus and (not isinstance(bus[key], int) or isinstance(bus[key], bool)
                           or bus[key] <= 0):
            raise ValueError(f"{key}: expected a positive integer, got {bus[key]!r}")
    if interface == "udp_multicast":
        channel = bus.get("channel")
        try:
            group = ipaddress.ip_address(channel)  # type: ignore[arg-type]
        except ValueError:
            group = None
        if group is None or not group.is_multicast:
            raise ValueError(f"channel: udp_multicast needs a multicast group address, got "
                             f"{channel!r}")
        port = bus.get("port", 43113)
        if not isinstance(port, int) or isinstance(port, bool) or not 1 <= port <= 65535:
            raise ValueError(f"port: expected 1..65535, got {port!r}")
    elif "channel" in bus and not isinstance(bus["channel"], str | int):
        raise ValueError(f"channel: expected a name or number, got {bus['channel']!r}")
    return bus


def bus_endpoint(options: CanConfig) -> str:
    """The bus and the messages a section takes or sends (for ``Driver.endpoint``)."""
    b = options.bus
    where = ":".join(str(b.get(k, "")) for k in ("interface", "channel", "port"))
    return f"bus {where}, messages {', '.join(sorted(f.message for f in options.frame))}"
