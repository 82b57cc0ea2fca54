"""Configuration of the ``modbus`` source and sink (every key: ``README.md`` beside this file)."""

from __future__ import annotations

import ipaddress
from typing import Literal

from pydantic import Field, model_validator

from quatd.stream.config import Strict


class RegisterMap(Strict):
    layout: Literal["ring", "latest"] = "ring"
    table: Literal["holding", "input"] = "holding"
    dtype: Literal["int16", "uint16", "int32", "uint32", "float32", "float64"] = "float32"
    word_order: Literal["ABCD", "CDAB", "BADC", "DCBA"] = "ABCD"
    scale: float = 1.0
    offset: float = 0.0
    counter_address: int = Field(0, ge=0, le=65533)
    data_address: int = Field(2, ge=0, le=65535)
    slots: int = Field(64, ge=2, le=4096)
    #: ring source: most samples the writer fills before it advances the counter; the
    #: slots those may overwrite are never trusted (quatd's own sink writes tagged slots)
    write_ahead: int = Field(8, ge=1, le=4095)

    @model_validator(mode="after")
    def _scale(self) -> RegisterMap:
        if self.scale == 0:
            raise ValueError("scale must not be 0")
        return self


class ModbusConfig(Strict):
    mode: Literal["client", "server"] = "client"
    transport: Literal["tcp", "rtu"] = "tcp"
    host: str = "127.0.0.1"
    port: int = Field(502, ge=0, le=65535)
    serial_port: str | None = None
    baudrate: int = Field(115200, gt=0)
    parity: Literal["N", "E", "O"] = "N"
    stopbits: Literal[1, 2] = 1
    device_id: int = Field(1, ge=0, le=247)
    timeout_s: float = Field(0.1, gt=0, le=10)
    reconnect_min_s: float = Field(0.1, gt=0, le=3600)
    reconnect_max_s: float = Field(5.0, gt=0, le=3600)
    #: polls per second; default: a ring when a quarter full, ``latest`` at the sample rate
    poll_hz: float | None = Field(None, gt=0)
    registers: RegisterMap = Field(default_factory=RegisterMap)

    @model_validator(mode="after")
    def _serial(self) -> ModbusConfig:
        if self.transport == "rtu" and not self.serial_port:
            raise ValueError("transport 'rtu' needs serial_port")
        if self.transport == "tcp" and self.mode == "server":
            try:
                ipaddress.ip_address(self.host)
            except ValueError:
                raise ValueError(f"host: a server listens on an IP address, not "
                                 f"{self.host!r}") from None
        if self.transport == "tcp" and self.mode == "client" and self.port == 0:
            raise ValueError("port: a client needs the controller's port (0 is for a server: "
                             "any free port)")
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ValueError("reconnect_max_s: must not be below reconnect_min_s")
        return self


#: registers at the start of every sink slot: tag (sample number mod 65536), status


class ModbusSinkConfig(ModbusConfig):
    #: channel elements written in each output slot after the tag and status registers,
    #: in ``registers.dtype`` (default: every world vector, ``world.0.x`` … ``world.K-1.z``;
    #: any channel a stage adds may be named, ``dof.rx``)
    values: list[str] | None = Field(None, min_length=1)


def map_endpoint(options: ModbusConfig) -> str:
    """The connection and the map a section reads or writes (for ``Driver.endpoint``)."""
    where = (f"{options.host}:{options.port}" if options.transport == "tcp"
             else str(options.serial_port))
    r = options.registers
    return (f"{options.mode} {where} unit {options.device_id}, {r.table} registers "
            f"{r.counter_address} and {r.data_address}")
