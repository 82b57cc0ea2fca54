"""Configuration of the ``can`` source and sink (every key: ``README.md`` beside this file)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationInfo, field_validator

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
    reopen_min_s: float = Field(0.1, gt=0)
    reopen_max_s: float = Field(5.0, gt=0)
    frame: list[FrameConfig] = Field(min_length=1)

    @field_validator("dbc")
    @classmethod
    def _resolve(cls, v: Path, info: ValidationInfo) -> Path:
        base = (info.context or {}).get("base_dir")
        p = v if v.is_absolute() or base is None else Path(base) / v
        if not p.is_file():
            raise ValueError(f"DBC file {str(p)!r} not found")
        return p

