"""The integration's configuration: a quatd TOML (the table) plus a channel map.

The integration's own file (TOML) names quatd's configuration and maps Rattlesnake's
channels, by node and direction (``"node:direction"``, as in Rattlesnake's channel table),
onto quatd's sensors::

    quatd = "table.toml"        # quatd's configuration: [table] (order, units, angle
                                # units and map, mounts, positions, gravity), [rigid_body]
    way = "in-process"          # or "daemon" (read the world-frame stream of `quatd run`)
    write = "lever"             # what replaces each accelerometer row: "world" (rotated)
                                # or "lever" (rotated and moved to the reference point:
                                # needs [table] position)
    status = "300:status"       # optional: a channel that receives each sample's status

    [attitude]                  # in-process: the channels that carry the attitude, in the
    channels = ["100:RX+", "100:RY+", "100:RZ+"]   # order quatd's angle map reads them

    [[sensor]]                  # quatd sensor k, in [table] order: its x, y, z channels
    channels = ["1:X+", "1:Y+", "1:Z+"]

    [daemon]                    # the daemon way
    listen = "127.0.0.1:9100"   # where the daemon's udp sink sends (world, and lever)
    timeout_s = 1.0             # no data for this long: a clear error, not a hang
    late_s = 0.25               # a frame's samples still missing this long after quatd's
                                # last datagram are lost (NaN, GAP_BEFORE, counted)

A direction with ``-`` (``"1:X-"``) is a channel that reads the negated axis; the value
written back keeps that meaning.  Every problem is reported at once, by key.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError
from quatd.stream.config import RigidBodyConfig, TableConfig


class WayConfigError(ValueError):
    """A configuration problem; ``problems`` lists each as ``key: message``."""

    def __init__(self, problems: list[str], source: str) -> None:
        self.problems = problems
        super().__init__(f"{source}: " + "; ".join(problems))


@dataclass(frozen=True)
class ChannelRef:
    """A Rattlesnake channel by node and direction; ``sign`` -1 for a ``-`` direction."""

    node: str
    axis: str       # the direction without its sign: "X", "RX", "STATUS", ...
    sign: float

    @classmethod
    def parse(cls, text: str) -> ChannelRef:
        node, sep, direction = str(text).partition(":")
        if not sep or not node.strip() or not direction.strip():
            raise ValueError(f"{text!r}: expected 'node:direction', e.g. '1:X+'")
        d = direction.strip().upper()
        sign = -1.0 if "-" in d else 1.0
        return cls(node.strip(), d.replace("+", "").replace("-", ""), sign)

    def matches(self, channel: Any) -> bool:
        d = str(channel.node_direction).strip().upper().replace("+", "").replace("-", "")
        return str(channel.node_number).strip() == self.node and d == self.axis

    def sign_in(self, channel: Any) -> float:
        """+1 when the channel reads the same direction as named, -1 when the opposite."""
        return self.sign * (-1.0 if "-" in str(channel.node_direction) else 1.0)

    def __str__(self) -> str:
        return f"{self.node}:{self.axis}{'-' if self.sign < 0 else '+'}"


@dataclass
class WayConfig:
    """The integration's file, validated (see the module doc)."""

    path: Path
    table: TableConfig
    rigid: RigidBodyConfig
    quatd_path: Path
    way: str = "in-process"
    write: str = "world"
    sensors: list[tuple[ChannelRef, ChannelRef, ChannelRef]] = field(default_factory=list)
    attitude: tuple[ChannelRef, ChannelRef, ChannelRef] | None = None
    status: ChannelRef | None = None
    listen: str = "127.0.0.1:9100"
    timeout_s: float = 1.0
    late_s: float = 0.25

    @classmethod
    def load(cls, path: str | Path) -> WayConfig:
        p = Path(path).resolve()
        problems: list[str] = []
        try:
            data = tomllib.loads(p.read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise WayConfigError([f"cannot read: {exc}"], str(p)) from None
        known = {"quatd", "way", "write", "status", "attitude", "sensor", "daemon"}
        problems += [f"{k}: unknown key (known: {sorted(known)})" for k in data
                     if k not in known]
        qpath = p.parent / str(data.get("quatd", ""))
        table, rigid = TableConfig(), RigidBodyConfig()
        if "quatd" not in data:
            problems.append("quatd: required (quatd's configuration file, for [table])")
        else:
            try:
                qdata = tomllib.loads(qpath.read_text())
                table = TableConfig.model_validate(qdata.get("table", {}))
                rigid = RigidBodyConfig.model_validate(qdata.get("rigid_body", {}))
            except (OSError, tomllib.TOMLDecodeError) as exc:
                problems.append(f"quatd: cannot read {qpath}: {exc}")
            except ValidationError as exc:
                for e in exc.errors():
                    loc = ".".join(str(x) for x in e["loc"])
                    problems.append(f"quatd: {qpath.name}: {loc}: {e['msg']}")
        way = str(data.get("way", "in-process"))
        if way not in ("in-process", "daemon"):
            problems.append(f"way: expected 'in-process' or 'daemon', got {way!r}")
        write = str(data.get("write", "world"))
        if write not in ("world", "lever"):
            problems.append(f"write: expected 'world' or 'lever', got {write!r}")
        sensors: list[tuple[ChannelRef, ChannelRef, ChannelRef]] = []
        for i, s in enumerate(data.get("sensor", [])):
            refs = _refs(s.get("channels"), 3, f"sensor[{i}].channels", problems)
            if refs:
                sensors.append(refs)  # type: ignore[arg-type]
        if len(sensors) != table.sensors and not any(x.startswith("sensor") for x in problems):
            problems.append(f"sensor: {len(sensors)} [[sensor]] sections for the "
                            f"{table.sensors} sensors of [table]")
        att = None
        if "attitude" in data:
            att = _refs(data["attitude"].get("channels"), 3, "attitude.channels", problems)
        elif way == "in-process":
            problems.append("attitude: required for the in-process way (the channels that "
                            "carry roll, pitch and yaw)")
        status = None
        if "status" in data:
            try:
                status = ChannelRef.parse(data["status"])
            except ValueError as exc:
                problems.append(f"status: {exc}")
        if write == "lever" and not table.position:
            problems.append("write: 'lever' needs every sensor's [table] position")
        d = data.get("daemon", {})
        listen = str(d.get("listen", "127.0.0.1:9100"))
        timeout_s = float(d.get("timeout_s", 1.0))
        late_s = float(d.get("late_s", 0.25))
        if not timeout_s > 0:
            problems.append("daemon.timeout_s: must be > 0")
        if not 0 < late_s <= timeout_s:
            problems.append("daemon.late_s: must be > 0 and at most timeout_s")
        bad = sorted(set(d) - {"listen", "timeout_s", "late_s"})
        if bad:
            problems.append(f"daemon: unknown key(s) {bad}")
        if problems:
            raise WayConfigError(problems, str(p))
        return cls(p, table, rigid, qpath, way, write, sensors,
                   att, status, listen, timeout_s, late_s)  # type: ignore[arg-type]


def _refs(value: Any, n: int, key: str, problems: list[str]) -> tuple[ChannelRef, ...] | None:
    if not isinstance(value, list) or len(value) != n:
        problems.append(f"{key}: expected a list of {n} 'node:direction' strings")
        return None
    try:
        return tuple(ChannelRef.parse(v) for v in value)
    except ValueError as exc:
        problems.append(f"{key}: {exc}")
        return None


def find_rows(refs: list[ChannelRef], channels: list[Any]) -> list[tuple[int, float]]:
    """Each ref's row in Rattlesnake's channel table and its sign; ValueError naming every
    channel the table does not have."""
    out, missing = [], []
    for r in refs:
        rows = [i for i, ch in enumerate(channels) if r.matches(ch)]
        if not rows:
            missing.append(str(r))
        else:
            out.append((rows[0], r.sign_in(channels[rows[0]])))
    if missing:
        raise ValueError(f"Rattlesnake's channel table has no channel {', '.join(missing)} "
                         "(node:direction)")
    return out
