"""Configuration of the ``modbus`` source and sink (every key: ``README.md`` beside this file)."""

from __future__ import annotations

import ipaddress
from typing import Any, Literal

from pydantic import Field, model_validator
from quatd.drivers.modbus.fields import FieldSpec

from quatd.stream.config import Strict

#: the keys of the ``ring`` / ``latest`` presets (a ``fields`` map names each field instead)
PRESET_KEYS = ("table", "dtype", "word_order", "scale", "offset", "counter_address",
               "data_address")


class RegisterMap(Strict):
    #: ``ring`` / ``latest``: quatd's own slot layout (a preset of fields); ``fields``: the
    #: ``fields`` list, one slot, or a ring of ``slots`` every ``stride`` registers
    layout: Literal["ring", "latest", "fields"] = "ring"
    table: Literal["holding", "input"] = "holding"
    dtype: Literal["int16", "uint16", "int32", "uint32", "float32", "float64"] = "float32"
    word_order: Literal["ABCD", "CDAB", "BADC", "DCBA"] = "ABCD"
    scale: float = 1.0
    offset: float = 0.0
    counter_address: int = Field(0, ge=0, le=65533)
    data_address: int = Field(2, ge=0, le=65535)
    slots: int = Field(64, ge=1, le=4096)
    #: ring source: most samples the writer fills before it advances the counter; the
    #: slots those may overwrite are never trusted (quatd's own sink writes tagged slots)
    write_ahead: int = Field(8, ge=1, le=4095)
    #: ``layout = "fields"``: the map, field by field (``README.md`` beside this file)
    fields: list[FieldSpec] | None = Field(None, min_length=1)
    #: ``layout = "fields"`` with ``slots`` > 1: registers from one slot to the next
    stride: int | None = Field(None, ge=1, le=65535)
    #: one-slot source without a ``writing`` field: the least time (s) the controller
    #: leaves its map untouched after writing a counter before it starts on the next
    #: sample's values (default half the sample period); a sample quatd cannot show it
    #: read within that time of the counter changing is dropped (``slow_reads``)
    quiet_s: float | None = Field(None, gt=0, le=60)

    @model_validator(mode="before")
    @classmethod
    def _one_slot(cls, data: Any) -> Any:
        """A ``fields`` map is one slot unless a ring is asked for."""
        if isinstance(data, dict) and data.get("layout") == "fields" and "slots" not in data:
            data = {**data, "slots": 1}
        return data

    @model_validator(mode="after")
    def _scale(self) -> RegisterMap:
        if self.scale == 0:
            raise ValueError("scale must not be 0")
        if self.layout == "ring" and self.slots < 2:
            raise ValueError("slots: a ring has at least 2 slots")
        if self.layout != "fields":
            for key in ("fields", "stride"):
                if key in self.model_fields_set:
                    raise ValueError(f"{key}: only with layout = \"fields\" (the "
                                     f"{self.layout!r} preset lays out its own slots)")
            return self
        if self.fields is None:
            raise ValueError('fields: layout = "fields" needs its list of fields')
        given = [k for k in PRESET_KEYS if k in self.model_fields_set]
        if given:
            raise ValueError(f"{given[0]}: a key of the ring/latest presets; with layout = "
                             "\"fields\" each field gives its own table, type, order, "
                             "scale, offset and address")
        if self.slots > 1 and self.stride is None:
            raise ValueError(f"stride: a ring of {self.slots} slots needs the registers "
                             "from one slot to the next")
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
    #: polls per second at most; default: continuous (the next poll as soon as the last
    #: returns), bounded at ``DEFAULT_POLL_HZ``
    poll_hz: float | None = Field(None, gt=0)
    #: TCP client: requests in flight at once (sent together, replies matched in order);
    #: 1 is one at a time, which every device handles
    pipeline: int = Field(1, ge=1, le=16)
    #: registers per request at most (devices that cannot serve Modbus' 125 / 123)
    max_registers: int | None = Field(None, ge=1, le=125)
    #: reads: unused registers between two fields read anyway to save a request (writes
    #: never fill: they would overwrite registers the map does not own)
    max_fill: int = Field(0, ge=0, le=124)
    #: RTU: the device's turnaround (request received → reply starts), ms, for the line's
    #: capacity check
    turnaround_ms: float = Field(0.0, ge=0, le=1000)
    #: RTU: run a map the serial line cannot carry at the table's rate anyway
    allow_overload: bool = False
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
