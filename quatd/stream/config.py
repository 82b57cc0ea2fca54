"""Configuration: one TOML file per table, validated by pydantic, every problem reported at once.

Layout of a file::

    [table]          # what the table is: sensors, rate, order, units, block size, mounting
    [assembler]      # how accelerometer and attitude readings are joined
    [daemon]         # service options (optional)
    [[source]]       # one or more: driver = "sim" | "udp" | ... plus that driver's keys
    [[stage]]        # none or more, after the corrector: driver = ... plus its keys
    [[sink]]         # one or more: driver = "memory" | "udp" | ... plus that driver's keys

Each driver declares its own pydantic model (``Driver.Config``); its keys are validated
against it and reported under ``source.N.key`` / ``stage.N.key`` / ``sink.N.key``.
``load_config`` raises ``ConfigError`` whose ``problems`` are ``"key.path: message"``
strings, all of them.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import re
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from quatd.rotation.conventions import ORDERS
from quatd.stream.block import MAX_BLOCK


class ConfigError(ValueError):
    """Invalid configuration; ``problems`` lists every ``key.path: message``."""

    def __init__(self, problems: list[str], source: str = "configuration") -> None:
        self.problems = problems
        super().__init__(f"{source}: {len(problems)} problem(s):\n  " + "\n  ".join(problems))


class Strict(BaseModel):
    """Base for every section: unknown keys are errors (a typo never passes silently), and
    values are taken as written: ``sensors = "4"`` or ``sensors = true`` is not 4, a float
    must be finite (``nan`` and ``inf`` are refused where a number is meant)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


def as_tuple(v: Any) -> Any:
    """A TOML array (a list) for a tuple field (its items are still checked strictly)."""
    return tuple(v) if isinstance(v, list) else v


class Mount(Strict):
    """A sensor's static orientation on the table (sensor axes → table axes).

    Give either ``quaternion = [w, x, y, z]`` (scalar-first, unit) or
    ``euler_deg = [roll, pitch, yaw]`` with ``order`` (default ``"body"``).
    """

    quaternion: tuple[float, float, float, float] | None = None
    euler_deg: tuple[float, float, float] | None = None
    order: str = "body"

    _arrays = field_validator("quaternion", "euler_deg", mode="before")(as_tuple)

    @model_validator(mode="after")
    def _one_form(self) -> Mount:
        if (self.quaternion is None) == (self.euler_deg is None):
            raise ValueError("give exactly one of 'quaternion' or 'euler_deg'")
        if self.order.lower() not in ORDERS:
            raise ValueError(f"order: unknown order {self.order!r}")
        if self.quaternion is not None:
            norm = math.sqrt(sum(c * c for c in self.quaternion))
            if abs(norm - 1.0) > 1e-6:
                raise ValueError(f"quaternion: must be a unit quaternion (norm is {norm:.6g})")
        return self

    def as_quaternion(self) -> np.ndarray:
        if self.quaternion is not None:
            return np.asarray(self.quaternion, dtype=np.float64)
        from quatd.rotation.conventions import euler_to_quaternion

        return euler_to_quaternion(np.radians(np.asarray(self.euler_deg)), self.order)


#: a coordinate in metres: finite, within 100 m of the reference point
FiniteMetres = Annotated[float, Field(ge=-100.0, le=100.0, allow_inf_nan=False)]


class TableConfig(Strict):
    """The table: its sensors and how their data is to be corrected."""

    #: names the control socket file and labels the metrics: letters, digits, ``_ . -``
    id: str = Field("table", min_length=1, max_length=64)
    sensors: int = Field(4, ge=1, le=64)
    sample_rate_hz: float = Field(4096.0, gt=0, le=1e6)
    order: str = "body"
    units: Literal["g", "m/s^2"] = "g"
    angle_units: Literal["rad", "deg"] = "rad"
    #: which received attitude column is which angle, and its sign: roll =
    #: angle_signs[0]·a[angle_permutation[0]], pitch = angle_signs[1]·a[angle_permutation[1]],
    #: yaw = angle_signs[2]·a[angle_permutation[2]] for the columns ``a`` a source decodes
    #: (``quatd doctor`` finds them); applied once, before the rotation
    angle_permutation: tuple[int, int, int] = (0, 1, 2)
    angle_signs: tuple[int, int, int] = (1, 1, 1)
    block_size: int = Field(64, ge=1, le=MAX_BLOCK)
    dtype: Literal["float32", "float64"] = "float64"
    #: subtracted from world z after correction, in ``units`` (1.0 for DC-coupled sensors in
    #: g): a sensor at rest measures +1 g up.
    gravity: float = Field(0.0, ge=0.0, le=100.0)
    mount: list[Mount] = Field(default_factory=list)
    #: each sensor's position from the table's reference point, metres, body (table) frame:
    #: ``[[x, y, z], ...]``, one per sensor (for stages that need the geometry)
    position: list[tuple[FiniteMetres, FiniteMetres, FiniteMetres]] = Field(
        default_factory=list)

    _angle_map = field_validator("angle_permutation", "angle_signs", mode="before")(as_tuple)

    @field_validator("angle_permutation")
    @classmethod
    def _permutation(cls, v: tuple[int, int, int]) -> tuple[int, int, int]:
        if sorted(v) != [0, 1, 2]:
            raise ValueError(f"expected a permutation of [0, 1, 2], got {list(v)}")
        return v

    @field_validator("angle_signs")
    @classmethod
    def _angle_signs(cls, v: tuple[int, int, int]) -> tuple[int, int, int]:
        if any(x not in (1, -1) for x in v):
            raise ValueError(f"expected each of 1 or -1, got {list(v)}")
        return v

    @property
    def angle_map(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(permutation int64 (3,), signs float64 (3,))``, or None for the identity."""
        if self.angle_permutation == (0, 1, 2) and self.angle_signs == (1, 1, 1):
            return None
        return (np.asarray(self.angle_permutation, dtype=np.int64),
                np.asarray(self.angle_signs, dtype=np.float64))

    def received_angles(self, rpy: np.ndarray) -> np.ndarray:
        """The columns as received (radians) for (roll, pitch, yaw) rows: ``angle_map``
        undone (exact: only a reordering and signs)."""
        m = self.angle_map
        if m is None:
            return rpy
        out = np.empty_like(rpy)
        out[..., m[0]] = rpy * m[1]
        return out

    @field_validator("position", mode="before")
    @classmethod
    def _points(cls, v: Any) -> Any:
        return [as_tuple(p) for p in v] if isinstance(v, list) else v

    @field_validator("id")
    @classmethod
    def _id(cls, v: str) -> str:
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", v):
            raise ValueError(f"{v!r}: use letters, digits, '_', '.' and '-', starting with a "
                             "letter or digit (the id names the control socket's file)")
        return v

    @field_validator("order")
    @classmethod
    def _order(cls, v: str) -> str:
        if v.lower() not in ORDERS:
            raise ValueError(f"expected 'body', 'world' or a permutation of 'xyz', got {v!r}")
        return v.lower()

    @model_validator(mode="after")
    def _per_sensor(self) -> TableConfig:
        for key in ("mount", "position"):
            n = len(getattr(self, key))
            if n and n != self.sensors:
                raise ValueError(f"{key}: expected {self.sensors} entries (one per sensor), "
                                 f"got {n}")
        return self

    def mount_quaternions(self) -> np.ndarray | None:
        """(K, 4) scalar-first mounting quaternions, or None when no sensor is mounted."""
        if not self.mount:
            return None
        return np.stack([m.as_quaternion() for m in self.mount])

    @property
    def angle_scale(self) -> float:
        """Factor that converts incoming attitude values to radians."""
        return math.pi / 180.0 if self.angle_units == "deg" else 1.0


class AssemblerConfig(Strict):
    """How accelerometer and attitude readings are joined into samples."""

    #: "seq": by sequence counter (frames carry one); "time": by timestamp, slerp attitude.
    join: Literal["seq", "time"] = "seq"
    #: samples an incomplete sample may wait for its missing readings (seq join).
    reorder_window: int = Field(4, ge=1, le=1024)
    #: attitude older than this (seconds) is stale and ``stale_policy`` applies.
    stale_timeout_s: float = Field(0.05, gt=0, le=60)
    stale_policy: Literal["hold", "passthrough", "drop"] = "hold"
    #: time join: the attitude may be extrapolated at most this far (seconds).
    extrapolate_limit_s: float = Field(0.0025, ge=0, le=1.0)
    #: time join: a sample may wait this long (seconds of sample time) for a later attitude
    #: so it can be interpolated instead of extrapolated.  0 = never wait.
    max_wait_s: float = Field(0.0, ge=0, le=1.0)
    #: a counter that jumps back beyond the reorder window (a restart) is followed only
    #: after it has counted on, consecutively, for this long (seconds of receive time) with
    #: nothing of the old count in between; until then its readings are dropped (counted
    #: in ``unconfirmed``).  A late duplicate or a corrupted counter never qualifies.
    restart_confirm_s: float = Field(0.02, gt=0, le=10.0)
    #: readings with |acceleration| above this (in table units) are invalid.
    accel_limit: float = Field(1000.0, gt=0)
    #: attitude with |angle| above this (degrees) is invalid.
    angle_limit_deg: float = Field(360.0, gt=0, le=1e6)


#: a key of an offline file mapping (``[offline] map``, ``quatd correct --map``)
MAP_KEY = re.compile(r"accel(\.\d+\.[xyz])?|attitude(\.(roll|pitch|yaw))?|t|seq|status")
MAP_KEYS_SAID = ("expected accel, accel.<k>.<x|y|z>, attitude, attitude.<roll|pitch|yaw>, t, "
                 "seq or status")


def _map_keys(v: dict[str, str]) -> dict[str, str]:
    bad = [k for k in v if not MAP_KEY.fullmatch(k)]
    if bad:
        raise ValueError(f"{bad[0]!r}: {MAP_KEYS_SAID}")
    return v


def _relative_to_config(v: str, info: ValidationInfo) -> str:
    base = (info.context or {}).get("base_dir")
    p = Path(v).expanduser()
    return str(p if p.is_absolute() or not base else Path(base) / p)


#: which column / dataset / variable of a file holds what, in the drivers' vocabulary:
#: ``"accel.0.x" = "ax0"``, ``"attitude.roll" = "roll_deg"``, ``accel = "/data/acc"``,
#: ``t``, ``seq``, ``status`` (``quatd.offline.formats``)
FileMap = Annotated[dict[str, str], AfterValidator(_map_keys)]
#: a path in a driver's section: relative to the configuration file's folder
ConfigPath = Annotated[str, Field(min_length=1), AfterValidator(_relative_to_config)]


class OfflineConfig(Strict):
    """``quatd correct``'s reading of files that are not quatd recordings."""

    map: FileMap = Field(default_factory=dict)


class RigidBodyConfig(Strict):
    """The rigid-body stage (``quatd.stream.rigid``): the table's 6-DOF motion from the
    sensors at their ``[table] position``."""

    enabled: bool = False
    #: the point whose motion ``dof`` is, metres, table frame (positions are measured from
    #: the same origin)
    reference: tuple[FiniteMetres, FiniteMetres, FiniteMetres] = (0.0, 0.0, 0.0)
    #: where ω comes from: the attitude track (consecutive quaternions)
    omega: Literal["attitude"] = "attitude"
    #: beyond this residual (table units) a sensor is inconsistent (default: 0.02 g, or
    #: what ``noise`` needs when more: a healthy sensor passes it once in 10^12 samples)
    residual_limit: float | None = Field(None, gt=0)
    #: the sensors' noise, rms per axis, table units (default: 1 mg, and check-config warns
    #: that it is assumed): the residual limit and the geometry check follow it
    noise: float | None = Field(None, gt=0, le=1000.0)
    #: the table's peak angular acceleration, rad/s²: a geometry whose angular outputs
    #: carry more than 2 % of it as noise (rms, at ``noise``) is refused
    max_angular_accel: float = Field(10.0, gt=0, le=1e6)
    #: a sensor found inconsistent stays flagged until it has been consistent this long
    hold_s: float = Field(1.0, ge=0, le=3600)
    #: the channels published besides ``inconsistent`` (the flagged sensors' bitmask)
    channels: list[Literal["dof", "omega", "lever", "residual"]] = Field(
        default_factory=lambda: ["dof", "omega", "lever", "residual"])

    _point = field_validator("reference", mode="before")(as_tuple)


class ConventionCheckConfig(Strict):
    """The live convention check (``quatd.stream.health``): the doctor's two checks on a
    decimated copy of the stream, in a process of its own, raising ``CONVENTION_SUSPECT``."""

    enabled: bool = False
    #: seconds of the stream each check looks at (at least 8: the paired test's batches)
    window_s: float = Field(10.0, ge=8.0, le=600.0)
    #: seconds between checks
    interval_s: float = Field(0.5, ge=0.2, le=600.0)
    #: the decimated copy's rate, Hz (box-car means of the table's samples)
    rate_hz: float = Field(128.0, ge=32.0, le=4096.0)
    #: below this peak rotation in the window (degrees) the table is still: no verdict
    min_motion_deg: float = Field(1.0, gt=0.0, le=45.0)
    #: consecutive failing checks that raise the bit, passing ones that clear it
    raise_after: int = Field(2, ge=1, le=100)
    clear_after: int = Field(3, ge=1, le=100)
    #: the worker's niceness: its checks yield to the rest of the machine (on a machine
    #: that is busy beyond its cores a niced worker decides late; its verdict is held
    #: meanwhile). 0: it competes as the daemon does
    nice: int = Field(10, ge=0, le=19)


class DaemonConfig(Strict):
    """Service options (see ``quatd.service.daemon``)."""

    control_socket: str | None = Field(None, min_length=1)
    cpu_affinity: list[Annotated[int, Field(ge=0, le=4095)]] = Field(default_factory=list)
    sched_fifo_priority: int = Field(0, ge=0, le=99)
    mlockall: bool = False
    gc_freeze: bool = True
    prometheus_port: int | None = Field(None, ge=0, le=65535)
    #: where the metrics endpoint listens; it has no authentication: anything but a
    #: loopback address makes check-config warn
    prometheus_address: str = "127.0.0.1"
    #: seconds without any reading after which pending samples are flushed.
    idle_flush_s: float = Field(0.1, gt=0, le=60)
    #: when frames arrive paced at the sample rate, sleep while a block fills instead of
    #: waking for every frame, and be back in ``select`` before its last frame is due
    #: (``quatd.stream.wakeup``): a fraction of the wake-ups, for some latency (the trade
    #: is measured in BENCHMARKS.md).  Off: a wake per frame.
    coalesce_wakeups: bool = True


    @field_validator("control_socket")
    @classmethod
    def _path(cls, v: str | None) -> str | None:
        if v is not None and len(v.encode()) > 107:
            raise ValueError(f"{len(v.encode())} bytes: a Unix socket path holds at most 107")
        return v

    @field_validator("prometheus_address")
    @classmethod
    def _ip(cls, v: str) -> str:
        try:
            ipaddress.ip_address(v)
        except ValueError:
            raise ValueError(f"{v!r} is not an IP address") from None
        return v


class DriverSection(BaseModel):
    """A ``[[source]]`` or ``[[sink]]`` table: ``driver`` plus that driver's own keys."""

    model_config = ConfigDict(extra="allow", frozen=True)
    driver: str = Field(min_length=1)

    def options(self) -> dict[str, Any]:
        return dict(self.model_extra or {})


class Config(Strict):
    table: TableConfig = Field(default_factory=TableConfig)
    assembler: AssemblerConfig = Field(default_factory=AssemblerConfig)
    rigid_body: RigidBodyConfig = Field(default_factory=RigidBodyConfig)
    convention_check: ConventionCheckConfig = Field(default_factory=ConventionCheckConfig)
    daemon: DaemonConfig = Field(default_factory=DaemonConfig)
    offline: OfflineConfig = Field(default_factory=OfflineConfig)
    source: list[DriverSection] = Field(min_length=1)
    #: stages after the corrector, in order (``quatd.stream.plugins.Stage``)
    stage: list[DriverSection] = Field(default_factory=list)
    sink: list[DriverSection] = Field(min_length=1)

    @model_validator(mode="after")
    def _convention_check(self) -> Config:
        if self.convention_check.enabled and self.assembler.join == "time":
            raise ValueError("convention_check: needs join = \"seq\" (a time join corrects "
                             "with interpolated quaternions, not the angles received)")
        return self

    @model_validator(mode="after")
    def _geometry(self) -> Config:
        rb = self.rigid_body
        if not rb.enabled:
            return self
        if not self.table.position:
            raise ValueError("rigid_body: give every sensor's [table] position (metres)")
        from quatd.rotation import rigid

        pos = np.asarray(self.table.position) - np.asarray(rb.reference)
        why = rigid.geometry_problem(pos)
        if why is None:  # six DOF: are the angular ones motion, at the sensors' noise?
            units = self.table.units
            why = rigid.angular_noise_problem(
                rigid.make_geometry(pos, units), rigid.noise_of(rb.noise, units),
                rb.max_angular_accel, units, stated=rb.noise is not None)
        if why is not None:
            raise ValueError(f"rigid_body: {why}")
        return self


def _format(err: ValidationError, prefix: str = "") -> list[str]:
    out = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        out.append(f"{prefix}{loc}: {msg}" if loc else f"{prefix.rstrip('.')}: {msg}")
    return out


def _prefixed(prefix: str, problem: str) -> str:
    """``source.0`` + ``frame.1.seq: msg`` → ``source.0.frame.1.seq: msg``; a problem that
    names no key (``a block of ...``) → ``source.0: a block of ...``."""
    head, sep, _ = problem.partition(": ")
    if sep and head and " " not in head:
        return f"{prefix}.{problem}"
    return f"{prefix}: {problem}"


def validate(data: dict[str, Any], source: str = "configuration",
             base_dir: str | Path | None = None) -> tuple[Config, dict]:
    """Validate a parsed configuration; returns it and the per-driver option models.

    The second value maps ``("source" | "stage" | "sink", index)`` to the driver's validated
    ``Config`` instance.  Relative paths in driver sections (a DBC file) are resolved
    against ``base_dir`` (the configuration file's folder).  Raises ``ConfigError`` with
    every problem found.
    """
    from quatd.stream.channels import check_added, table_channels
    from quatd.stream.plugins import find_driver

    problems: list[str] = []
    cfg: Config | None = None
    try:
        cfg = Config.model_validate(data)
    except ValidationError as err:
        problems.extend(_format(err))
    options: dict[tuple[str, int], BaseModel] = {}
    classes: dict[tuple[str, int], type] = {}
    for kind in ("source", "stage", "sink"):
        sections = data.get(kind) if isinstance(data, dict) else None
        if not isinstance(sections, list):
            continue
        for idx, sec in enumerate(sections):
            if not isinstance(sec, dict) or not isinstance(sec.get("driver"), str):
                continue  # already reported by the model above
            try:
                cls = find_driver(kind, sec["driver"])
            except LookupError as exc:
                problems.append(f"{kind}.{idx}.driver: {exc}")
                continue
            body = {k: v for k, v in sec.items() if k != "driver"}
            try:
                options[(kind, idx)] = cls.Config.model_validate(
                    body, context={"base_dir": str(base_dir) if base_dir else None})
            except ValidationError as err:
                problems.extend(_format(err, f"{kind}.{idx}."))
                continue
            classes[(kind, idx)] = cls
    seen: dict[tuple[str, str, str], int] = {}
    for (kind, idx), cls in classes.items():
        if kind == "stage" or (where := cls.endpoint(options[(kind, idx)])) is None:
            continue
        first = seen.setdefault((kind, sec_driver(data, kind, idx), where), idx)
        if first != idx:
            what = "every frame would be taken twice" if kind == "source" else (
                "every block would be sent twice")
            problems.append(f"{kind}.{idx}: {'reads' if kind == 'source' else 'writes'} what "
                            f"{kind}.{first} does ({where}): {what}")
    if cfg is not None:  # checks that need the table and the pipeline's channels
        added = _added_channels(cfg, [(cls, options[key]) for key, cls in classes.items()
                                      if key[0] == "stage"])
        problems.extend(f"stage: {p}" for p in check_added(added))
        channels = {c.name: c for c in [*table_channels(cfg.table.sensors, cfg.table.dtype),
                                        *added]}
        for (kind, idx), cls in classes.items():
            problems.extend(_prefixed(f"{kind}.{idx}", p)
                            for p in cls.check(options[(kind, idx)], cfg.table, channels))
        if not problems:  # each section sound: now what they share (one serial line)
            together: dict[str, list[tuple[type, str, BaseModel]]] = {}
            for (kind, idx), cls in classes.items():
                if kind != "stage":
                    together.setdefault(sec_driver(data, kind, idx), []).append(
                        (cls, f"{kind}.{idx}", options[(kind, idx)]))
            for group in together.values():
                problems.extend(group[0][0].check_together(
                    [(key, opts) for _, key, opts in group], cfg.table))
    if problems or cfg is None:
        raise ConfigError(problems, source)
    return cfg, options


def _added_channels(cfg: Config, stages: list[tuple[type, BaseModel]]) -> list:
    """The channels the rigid-body stage and the configured ``(stage class, options)`` add."""
    from quatd.stream.rigid import RigidBodyStage

    added = [spec for cls, opts in stages for spec in cls.channels(opts, cfg.table)]
    if cfg.rigid_body.enabled:
        added = [*RigidBodyStage.channels(cfg.rigid_body, cfg.table), *added]
    return added


def pipeline_channels(cfg: Config, options: dict) -> dict:
    """Every channel of the pipeline's blocks, by name: the table's, the rigid-body stage's
    and each configured stage's."""
    from quatd.stream.channels import table_channels
    from quatd.stream.plugins import find_driver

    added = _added_channels(cfg, [(find_driver("stage", sec.driver), options[("stage", i)])
                                  for i, sec in enumerate(cfg.stage)])
    return {c.name: c for c in [*table_channels(cfg.table.sensors, cfg.table.dtype),
                                *added]}


def explain_config(cfg: Config, options: dict) -> list[str]:
    """Each driver section's own account of how it will work (``check-config --explain``)."""
    from quatd.stream.plugins import find_driver

    channels = pipeline_channels(cfg, options)
    out = []
    for kind in ("source", "stage", "sink"):
        for i, sec in enumerate(getattr(cfg, kind)):
            lines = find_driver(kind, sec.driver).explain(options[(kind, i)], cfg.table,
                                                          channels)
            out += [f"{kind}.{i} ({sec.driver}): {lines[0]}", *lines[1:]] if lines else []
    return out


def _rigid_figures(cfg: Config) -> tuple[Any, float, float]:
    """The rigid-body stage's geometry, the sensors' noise it assumes and its residual
    limit (table units)."""
    from quatd.rotation import rigid

    rb, units = cfg.rigid_body, cfg.table.units
    geo = rigid.make_geometry(np.asarray(cfg.table.position) - np.asarray(rb.reference),
                              units)
    noise = rigid.noise_of(rb.noise, units)
    return geo, noise, rigid.stage_limit(geo, units, rb.residual_limit, rb.noise)


def config_notes(cfg: Config) -> list[str]:
    """What ``check-config`` reports beside OK: facts of the configuration worth seeing."""
    out = []
    if cfg.rigid_body.enabled:
        from quatd.rotation import rigid

        geo, noise, limit = _rigid_figures(cfg)
        units, top = cfg.table.units, cfg.rigid_body.max_angular_accel
        sigma = float(rigid.angular_noise(geo, noise).max())
        out.append(f"rigid_body: {len(geo.positions)} sensors, the geometry's condition "
                   f"number {geo.condition:.3g}; at noise {noise:g} {units} rms per axis the "
                   f"angular outputs carry up to {sigma:.3g} rad/s² rms ({sigma / top:.2%} of "
                   f"max_angular_accel {top:g} rad/s², at most "
                   f"{rigid.ANGULAR_NOISE_SHARE:.0%}); residual_limit {limit:.3g} {units} "
                   f"holds noise up to {rigid.noise_held(geo, limit):.3g} {units} (a healthy "
                   f"sensor passes it once in {rigid.FALSE_FLAG_SAID} samples)")
    return out


def config_warnings(cfg: Config) -> list[str]:
    """What is valid but deserves a word (``check-config`` prints it, the daemon logs it)."""
    out = []
    rb = cfg.rigid_body
    if rb.enabled:
        from quatd.rotation import rigid

        geo, noise, limit = _rigid_figures(cfg)
        units = cfg.table.units
        held = rigid.noise_held(geo, limit)
        if rb.noise is None:
            out.append(f"rigid_body.noise: not given: the sensors' noise is assumed "
                       f"{noise:g} {units} rms per axis; residual_limit {limit:g} {units} "
                       f"flags a healthy sensor (SENSOR_INCONSISTENT) once in "
                       f"{rigid.FALSE_FLAG_SAID} samples only while its noise is at most "
                       f"{held:.3g} {units}: give the sensors' noise (the limit then "
                       "follows it)")
        elif limit < rigid.residual_need(geo, noise):
            out.append(f"rigid_body.residual_limit: {limit:g} {units} holds noise up to "
                       f"{held:.3g} {units}, not the sensors' {noise:g} {units}: healthy "
                       "sensors will be flagged SENSOR_INCONSISTENT; leave it out (it then "
                       f"follows noise: {rigid.residual_need(geo, noise):.3g} {units}) or "
                       "raise it")
    d = cfg.daemon
    if d.prometheus_port is not None and not ipaddress.ip_address(
            d.prometheus_address).is_loopback:
        out.append(f"daemon.prometheus_address: {d.prometheus_address} is not a loopback "
                   "address, and the metrics endpoint has no authentication: anyone who can "
                   "reach it reads the counters")
    return out


def provenance(cfg: Config, options: dict) -> dict[str, str]:
    """What a recording keeps of the pipeline that made it, each value JSON or text: the
    configuration, the table and assembler sections (what offline correction needs to
    give the same output), the conventions, the quatd version, every section's validated
    options and the text of every DBC file they name."""
    import json

    from quatd import __version__

    sections, dbc = {}, {}
    for (kind, idx), opts in options.items():
        sections[f"{kind}.{idx}"] = {"driver": getattr(cfg, kind)[idx].driver,
                                     **opts.model_dump(mode="json")}
        path = getattr(opts, "dbc", None)  # a CAN section's (a Path once validated)
        if isinstance(path, (str, Path)) and str(path) and Path(path).is_file():
            dbc[f"{kind}.{idx}"] = Path(path).read_text(encoding="utf-8", errors="replace")
    return {
        "quatd_version": __version__,
        "configuration": cfg.model_dump_json(),
        "table_config": cfg.table.model_dump_json(),
        "assembler_config": cfg.assembler.model_dump_json(),
        "attitude": "quat" if cfg.assembler.join == "time" else "angles",
        "conventions": json.dumps({
            "order": cfg.table.order, "angles": "roll, pitch, yaw about x, y, z, rad",
            "angle_permutation": list(cfg.table.angle_permutation),
            "angle_signs": list(cfg.table.angle_signs),
            "quaternions": "scalar-first (w, x, y, z)", "units": cfg.table.units,
            "gravity_removed": cfg.table.gravity, "status": "quatd.Status bits"}),
        "sections": json.dumps(sections, default=str),
        "dbc": json.dumps(dbc),
    }


def sec_driver(data: dict[str, Any], kind: str, idx: int) -> str:
    return str(data[kind][idx]["driver"])


def load_config(path: str | Path,
                amend: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
                ) -> tuple[Config, dict]:
    """Read and validate a TOML file; ``ConfigError`` for a missing file, bad TOML or values.

    ``amend`` changes the parsed file before validation (``quatd record`` adds a record
    sink, ``quatd replay`` replaces the sources)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError([f"cannot read file: {exc.strerror or exc}"], str(p)) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError([f"invalid TOML: {exc}"], str(p)) from None
    if amend is not None:
        data = amend(data)
    return validate(data, str(p), base_dir=p.parent)


def load_config_or_log(path: str | Path, log: logging.Logger,
                       amend: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
                       ) -> tuple[Config, dict] | None:
    """``load_config``, every problem logged as ``path: key.path: message``; None when the
    file has any (the caller exits 2)."""
    try:
        return load_config(path, amend)
    except ConfigError as exc:
        for p in exc.problems:
            log.error("%s: %s", path, p)
        return None
