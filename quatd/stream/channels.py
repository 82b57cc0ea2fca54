"""Named per-sample channels: what a block carries and what sinks publish, by name.

Every block holds its samples' arrays as channels, each ``(N, *shape)`` with a dtype and a
label for every element of a sample, so a sink can address one element by a dotted name:
``world.0.x`` (sensor 0, world x), ``angles.roll``, ``status``, and, when a stage adds
them, ``dof.rx`` or ``residual.2``.

The table's channels (``table_channels``), whatever the pipeline:

==========  ===========  ============  ==================================================
name        per sample   dtype         meaning
==========  ===========  ============  ==================================================
``seq``     ()           int64         sample sequence number (-1: the source had none)
``t``       ()           float64       sample time, s, controller clock
``recv_ns`` ()           int64         host CLOCK_MONOTONIC ns when the sample's last
                                       reading arrived
``status``  ()           uint16        ``quatd.Status`` bits
``angles``  (3,)         float64       roll, pitch, yaw, rad (``[table] order``)
``quat``    (4,)         float64       w, x, y, z: the attitude (time join only)
``accel``   (K, 3)       table dtype   body-frame readings as received (table units)
``world``   (K, 3)       table dtype   the corrected world-frame accelerations
==========  ===========  ============  ==================================================

A stage declares the channels it adds (``Stage.channels``); their names may not be those
above nor a key of the block datagram (``quatd.wire.schema``), where a UDP sink may carry
them as fields of their own.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from quatd.stream.status import STATUS_DTYPE

AXES = ("x", "y", "z")
ANGLES = ("roll", "pitch", "yaw")
#: names no stage channel may take: the table's channels and the block datagram's keys
RESERVED = frozenset({"seq", "t", "recv_ns", "status", "angles", "quat", "accel", "world",
                      "v", "table", "block", "seq0", "t0", "rate", "n", "k", "frame",
                      "order", "units", "dtype", "sent_ns", "data", "channels"})


@dataclass(frozen=True)
class ChannelSpec:
    """One channel: ``name``, element ``dtype`` and, per dimension of a sample, the labels
    of its elements (``(("0", "1"), AXES)`` is a (2, 3) sample addressed ``name.1.z``)."""

    name: str
    dtype: str
    labels: tuple[tuple[str, ...], ...] = ()
    #: units and frame, for the reader of a datagram or a recording
    doc: str = ""

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(dim) for dim in self.labels)

    @property
    def width(self) -> int:
        """Elements per sample."""
        return int(np.prod(self.shape, dtype=np.int64))

    def elements(self) -> list[str]:
        """Every element's dotted name, in C order (``world.0.x``, ``world.0.y``, ...)."""
        names = [self.name]
        for dim in self.labels:
            names = [f"{n}.{label}" for n in names for label in dim]
        return names

    def index(self, ref: str) -> int:
        """Flat index of element ``ref`` (``name`` alone for a scalar channel);
        ``KeyError`` naming the valid forms."""
        try:
            return self.elements().index(ref)
        except ValueError:
            form = ".".join([self.name, *("|".join(d) for d in self.labels)])
            raise KeyError(f"{ref!r} is not an element of channel {self.name!r} "
                           f"(expected {form})") from None


def sensors(k: int) -> tuple[str, ...]:
    return tuple(str(m) for m in range(k))


def table_channels(k: int, dtype: str) -> list[ChannelSpec]:
    """The channels of every block of a ``k``-sensor table (see the module doc)."""
    vec = (sensors(k), AXES)
    return [
        ChannelSpec("seq", "int64", doc="sample sequence number"),
        ChannelSpec("t", "float64", doc="sample time, s, controller clock"),
        ChannelSpec("recv_ns", "int64", doc="host CLOCK_MONOTONIC ns of the last reading"),
        ChannelSpec("status", STATUS_DTYPE.name, doc="quatd.Status bits"),
        ChannelSpec("angles", "float64", (ANGLES,), doc="roll, pitch, yaw, rad"),
        ChannelSpec("quat", "float64", (("w", "x", "y", "z"),), doc="attitude (time join)"),
        ChannelSpec("accel", dtype, vec, doc="body frame, table units"),
        ChannelSpec("world", dtype, vec, doc="world frame, table units"),
    ]


def check_added(specs: Iterable[ChannelSpec]) -> list[str]:
    """Problems with the channels stages add: reserved or repeated names."""
    problems, seen = [], set()
    for s in specs:
        if s.name in RESERVED:
            problems.append(f"channel {s.name!r}: the name is reserved (table channels and "
                            "block datagram keys)")
        elif s.name in seen:
            problems.append(f"channel {s.name!r}: added by two stages")
        elif not s.name.isidentifier():
            problems.append(f"channel {s.name!r}: a name must be an identifier")
        seen.add(s.name)
    return problems


def resolve(ref: str, channels: Mapping[str, ChannelSpec]) -> tuple[ChannelSpec, int]:
    """``(spec, flat index)`` of element ``ref`` (``world.0.x``); ``KeyError`` saying what is
    wrong (an unknown channel lists the known ones)."""
    name = ref.split(".", 1)[0]
    spec = channels.get(name)
    if spec is None:
        raise KeyError(f"{ref!r}: no channel {name!r} (channels: {', '.join(channels)})")
    return spec, spec.index(ref)
