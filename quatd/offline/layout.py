"""How quatd's channels are laid out as labelled arrays (xarray's vocabulary).

A recording (``quatd record``), the input of ``quatd.offline.correct_dataset`` and the output
of ``quatd correct`` share one layout: every channel is a variable whose first dimension is
``time`` (one row per sample), then one dimension per element label of the channel:

===========  =========================  ===============================================
variable     dims                       meaning (``quatd.stream.channels``)
===========  =========================  ===============================================
``seq``      time                       sample sequence number (-1: none)
``t``        time                       sample time, s, controller clock
``recv_ns``  time                       host CLOCK_MONOTONIC ns of the last reading
``status``   time                       ``quatd.Status`` bits (uint16)
``angles``   time, angle                roll, pitch, yaw; attribute ``units`` rad | deg
``quat``     time, component            w, x, y, z (the time join's attitude)
``accel``    time, sensor, axis         body frame, table units
``world``    time, sensor, axis         world frame, table units
other        time, ``<name>_<i>``       a stage's channel (``dof``: time, dof_0)
===========  =========================  ===============================================

with coordinates ``sensor`` ("0" .. "K-1"), ``axis`` (x, y, z), ``angle`` (roll, pitch,
yaw) and ``component`` (w, x, y, z).  Nothing here imports Zarr or xarray.
"""

from __future__ import annotations

from quatd.stream.channels import ANGLES, AXES, ChannelSpec

#: the labels of a dimension that has a name of its own
NAMED_DIMS = {AXES: "axis", ANGLES: "angle", ("w", "x", "y", "z"): "component"}
#: attributes of a recording that say what it is
FORMAT = "quatd-recording"
#: 2: every chunk of every array is stored (version 1 left out a chunk that was all fill
#: value, such as a status chunk of clean samples)
FORMAT_VERSION = 2


def dims_of(spec: ChannelSpec, sensors: int) -> tuple[str, ...]:
    """The dimension names of channel ``spec`` of a ``sensors``-sensor table:
    ``("time", "sensor", "axis")`` for ``world``, ``("time", "dof_0")`` for a stage's
    6-element ``dof``."""
    dims = ["time"]
    for i, labels in enumerate(spec.labels):
        if labels in NAMED_DIMS:
            dims.append(NAMED_DIMS[labels])
        elif labels == tuple(str(m) for m in range(sensors)):
            dims.append("sensor")
        else:
            dims.append(f"{spec.name}_{i}")
    return tuple(dims)


def coords_of(specs: list[ChannelSpec], sensors: int) -> dict[str, tuple[str, ...]]:
    """Every dimension's labels (the coordinate variables), by dimension name."""
    out: dict[str, tuple[str, ...]] = {}
    for spec in specs:
        for dim, labels in zip(dims_of(spec, sensors)[1:], spec.labels, strict=True):
            out.setdefault(dim, labels)
    return out
