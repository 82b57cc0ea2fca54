"""DBC messages compiled into frame layouts, and the encoder of output frames.

A ``Layout`` is one DBC message for one direction: where each of its signals' values sits in
a value matrix (one row per sample the frame packs) and the compiled signal table
``drivers.can.codec`` decodes and encodes with.  cantools reads the DBC once, here; it is
never called on the hot path.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import cantools
import numpy as np
from quatd.drivers.can import codec as cc
from quatd.drivers.can.config import CanConfig

from quatd.rotation import compiled
from quatd.stream.block import Block
from quatd.stream.channels import ANGLES, AXES, ChannelSpec, resolve
from quatd.stream.config import TableConfig


@dataclass
class Layout:
    """One DBC message compiled for one direction.

    Value matrix columns: accel (in) or world (out) k·3 + axis, then roll, pitch, yaw, then
    seq, timestamp, status (``columns``), then, for an output frame, every other channel
    element its signals carry (``gathers``).  Rows are the samples packed in the frame.
    """

    name: str
    frame_id: int
    extended: bool
    fd: bool
    length: int
    samples: int
    sigs: np.ndarray
    values: np.ndarray  # (capacity · samples, columns)
    payloads: np.ndarray  # (capacity, length) uint8: frames decoded / encoded in one call
    sensors: list[int] = field(default_factory=list)  # sensors fully present in each slot
    flat: memoryview | None = None  # byte view of ``payloads`` (fast per-frame copy-in)
    attitude: bool = False
    has_seq: bool = False
    has_ts: bool = False
    #: output frames: per channel other than world / seq / status, (name, its elements'
    #: flat indices, their value-matrix columns), gathered from the block (``cc.gather``)
    gathers: list[tuple[str, np.ndarray, np.ndarray]] = field(default_factory=list)

    @property
    def whole(self) -> bool:
        """Each sample slot carries a whole sample: counter, every sensor and the attitude."""
        # value columns: 3·K accel, 3 angles, seq, timestamp, status
        return self.attitude and self.has_seq and 3 * len(self.sensors) + 6 == (
            self.values.shape[1])


def columns(k: int) -> dict[str, int]:
    """Value-matrix column of each fixed target (see ``Layout``)."""
    cols = {f"accel.{m}.{a}": 3 * m + i for m in range(k) for i, a in enumerate(AXES)}
    cols |= {f"world.{m}.{a}": 3 * m + i for m in range(k) for i, a in enumerate(AXES)}
    cols |= {f"attitude.{n}": 3 * k + i for i, n in enumerate(ANGLES)}
    cols |= {"seq": 3 * k + 3, "timestamp": 3 * k + 4, "status": 3 * k + 5}
    return cols


def compile_layouts(opts: CanConfig, k: int, direction: str, capacity: int = 1,
                    channels: Mapping[str, ChannelSpec] | None = None
                    ) -> tuple[list[Layout], Any]:
    """Compile every configured frame for batches of up to ``capacity`` frames;
    ``ValueError`` listing each problem found.  An output frame's signals may carry any
    element of ``channels`` (``dof.rx``), beyond world vectors, seq and status."""
    try:
        db = cantools.database.load_file(str(opts.dbc), strict=True)
    except Exception as exc:  # say what is wrong, not the file's bytes back (cantools does)
        why = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if len(why) > 160:
            why = why[:160] + " …"
        raise ValueError(f"dbc: cannot load {opts.dbc}: {why}") from None
    cols = columns(k)
    prefix = "accel" if direction == "in" else "world"
    base = 3 * k + 6  # the fixed columns; an output frame's other elements follow
    problems: list[str] = []
    layouts: list[Layout] = []
    covered: set[str] = set()
    for n, fc in enumerate(opts.frame):
        where = f"frame.{n}"
        try:
            msg = db.get_message_by_name(fc.message)
        except KeyError:
            problems.append(f"{where}.message: no message {fc.message!r} in {opts.dbc.name}")
            continue
        refs: list[cc.SignalRef] = []
        names = {s.name for s in msg.signals}
        targets: set[str] = set()
        extra: dict[str, int] = {}  # output: channel element -> its column
        specials = [("seq", fc.seq), ("timestamp", fc.timestamp), ("status", fc.status)]
        if direction == "in" and fc.status:
            problems.append(f"{where}.status: only output frames carry a status signal")
        for j in range(fc.samples):
            suffix = f"_{j}" if fc.samples > 1 else ""
            for sig, target in [*fc.signals.items(), *((s, t) for t, s in specials if s)]:
                if direction == "out" and target == "timestamp":
                    target = "t"  # the sample time: the block's channel t
                col = cols.get(target)
                fixed = col is not None and target.split(".")[0] in (
                    prefix, "attitude", "seq", "timestamp", "status")
                if direction == "out" and not (fixed and not target.startswith("attitude")):
                    col = _channel_column(target, channels, k, extra, base)
                    if isinstance(col, str):
                        problems.append(f"{where}.signals.{sig}: {col}")
                        continue
                elif not fixed:
                    problems.append(f"{where}.signals.{sig}: unknown target {target!r} "
                                    f"(expected {prefix}.K.x|y|z with K < {k}"
                                    f"{', attitude.roll|pitch|yaw' if direction == 'in' else ''})")
                    continue
                full = sig + suffix
                if full not in names:
                    problems.append(f"{where}: message {fc.message} has no signal {full!r}")
                    continue
                refs.append(cc.SignalRef(full, j, col))
                targets.add(target)
        try:
            sigs = cc.compile_signals(msg, refs)
        except ValueError as exc:
            problems.append(f"{where}: {exc}")
            continue
        covered |= targets
        present = [m for m in range(k)
                   if all(f"{prefix}.{m}.{a}" in targets for a in AXES)]
        layouts.append(Layout(
            name=msg.name, frame_id=msg.frame_id, extended=msg.is_extended_frame,
            fd=bool(msg.is_fd or msg.length > 8), length=msg.length, samples=fc.samples,
            sigs=sigs, values=np.zeros((capacity * fc.samples, base + len(extra))),
            payloads=np.zeros((capacity, msg.length), dtype=np.uint8), sensors=present,
            attitude=all(f"attitude.{a}" in targets for a in ANGLES),
            has_seq="seq" in targets, has_ts="timestamp" in targets,
            gathers=_gathers(extra, channels)))
    for lay in layouts:
        lay.flat = memoryview(lay.payloads).cast("B")
    if direction == "in":
        missing = [t for t in cols if t.startswith(("accel.", "attitude.")) and t not in covered]
        if missing:
            problems.append(f"frame: no frame carries {', '.join(missing)}")
        if opts.time_source == "signal" and not all(lay.has_ts for lay in layouts):
            problems.append("time_source: 'signal' needs a timestamp signal in every frame")
    if problems:
        raise ValueError("; ".join(problems))
    return layouts, db


def layout_problems(options: CanConfig, table: TableConfig, direction: str,
                    channels: Mapping[str, ChannelSpec] | None = None) -> list[str]:
    """Configuration problems of a CAN source (``"in"``) or sink (``"out"``) section."""
    try:
        layouts, _ = compile_layouts(options, table.sensors, direction, channels=channels)
    except ValueError as exc:
        return str(exc).split("; ")
    bus = options.bus
    if bus.get("interface") != "virtual" and not bus.get("fd", False):
        return [f"bus.fd: message {lay.name} is {lay.length} bytes, a CAN FD frame: the bus "
                "needs fd = true" for lay in layouts if lay.fd]
    return []


def _channel_column(target: str, channels: Mapping[str, ChannelSpec] | None, k: int,
                    extra: dict[str, int], base: int) -> int | str:
    """The value-matrix column of channel element ``target`` in an output frame (a new one
    after ``base`` + those taken), or what is wrong with it."""
    if target.startswith("attitude."):
        return ("output frames carry channels (angles.roll, not attitude.roll: the input "
                "name)")
    if channels is None:
        return f"unknown target {target!r} (expected world.K.x|y|z with K < {k})"
    try:
        resolve(target, channels)
    except KeyError as exc:
        return f"unknown target: {exc.args[0]}"
    return extra.setdefault(target, base + len(extra))


def _gathers(extra: dict[str, int], channels: Mapping[str, ChannelSpec] | None
             ) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``Layout.gathers`` for the output elements ``extra`` (element → column)."""
    by_channel: dict[str, tuple[list[int], list[int]]] = {}
    for target, col in extra.items():
        spec, idx = resolve(target, channels or {})
        src, dst = by_channel.setdefault(spec.name, ([], []))
        src.append(idx)
        dst.append(col)
    return [(name, np.array(src, dtype=np.int64), np.array(dst, dtype=np.int64))
            for name, (src, dst) in by_channel.items()]


class FrameEncoder:
    """Encodes rows of values into frames of the output (or, for a controller, input)
    layouts: all frames of one message in one call."""

    def __init__(self, seq_bits: int) -> None:
        self.mod = 1 << seq_bits
        self.bits = np.zeros(1, dtype=np.uint64)
        self.clipped = 0
        #: per message, ``cc.stage_and_encode`` bound by ``prepare``
        #: (``quatd.rotation.compiled``)
        self._stage_encode: dict[str, Any] = {}

    def encode(self, lay: Layout, nframes: int) -> None:
        """``lay.values`` rows → ``lay.payloads[:nframes]``."""
        self.clipped += cc.encode(lay.values, nframes, lay.sigs, lay.length, self.bits,
                                  lay.payloads)

    def prepare(self, lay: Layout, block: Block, world: np.ndarray, mod: int) -> None:
        """Load ``cc.stage_and_encode`` for ``lay`` and blocks of ``block``'s types: every
        later ``encode_block`` of ``lay`` must pass a block and world view of these types."""
        self._stage_encode[lay.name] = compiled.bind(
            cc.stage_and_encode, world, block.seq, block.status, block.n, mod, 1,
            lay.values, lay.sigs, lay.length, self.bits, lay.payloads)

    def encode_block(self, lay: Layout, block: Block, world: np.ndarray, mod: int,
                     nframes: int, gathers: list[tuple[Any, np.ndarray, np.ndarray, np.ndarray]]
                     ) -> None:
        """A block's world vectors (``world``: (N, 3K) view), counters and status, and the
        layout's other channel elements (``gathers``: per channel, the bound ``cc.gather``,
        the channel as (N, width), its elements and their columns) →
        ``lay.payloads[:nframes]``.  Without other channels, one ``cc.stage_and_encode``."""
        if not gathers:
            fn = self._stage_encode.get(lay.name) or cc.stage_and_encode
            self.clipped += fn(world, block.seq, block.status, block.n, mod, nframes,
                               lay.values, lay.sigs, lay.length, self.bits, lay.payloads)
            return
        rows = nframes * (lay.values.shape[0] // lay.payloads.shape[0])
        cc.stage_block(world, block.seq, block.status, block.n, mod, rows, lay.values)
        for fn, src, cols, dst in gathers:
            fn(src, cols, dst, block.n, rows, lay.values)
        self.encode(lay, nframes)
