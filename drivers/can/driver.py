"""CAN and CAN FD transport: frame layouts from a DBC file, buses from python-can.

Configuration (a ``[[source]]`` or ``[[sink]]`` with ``driver = "can"``)::

    dbc = "table_fd.dbc"          # relative to the configuration file
    seq_bits = 16                 # width of the sample counter signal (it wraps)
    bus = { interface = "socketcan", channel = "can0", fd = true }   # passed to can.Bus
    [[source.frame]]              # one per DBC message quatd reads (or writes, for a sink)
    message = "ACC_FD"
    seq = "SEQ"                   # the sample counter signal
    samples = 1                   # samples packed per frame: signals then end in _0.._{M-1}
    signals = { S0_X = "accel.0.x", ROLL = "attitude.roll" }   # sink: "world.0.x"
    # sink only: status = "STATUS"  (the sample's quatd.Status bits)

Bus settings go to ``can.Bus`` unchanged, so socketcan, pcan, kvaser, vector, virtual and
udp_multicast all work from configuration alone.  Decoding and encoding never call cantools
on the hot path: each layout is compiled once (``quatd.drivers.can.codec``).  On udp_multicast the
frames themselves are read and written on the bus's socket in python-can's wire format
(``quatd.drivers.can.mcast``, ``fast_path = true`` by default), without the select and validated
``can.Message`` python-can spends per frame; every other interface goes through python-can.
The frame that completes a block, when it is simply the next sample in sequence, is decoded
straight into the block's last row in one compiled call (``cc.decode_sample``); anything
else goes through the assembler.

Robustness: unknown IDs are ignored and counted (``unknown``; IDs of the DBC that are not
inputs, such as our own output echoed back by udp_multicast, go to ``other_dbc``) — with
``kernel_filter`` (the default) on udp_multicast and socketcan they are dropped by the kernel
before Python sees them (``quatd.drivers.can.kernel_filter``), so they cost nothing and are
not counted; a frame
shorter than its message is counted (``wrong_length``) and its samples become a gap; error
frames are counted; a bus error or bus-off closes the bus, which is reopened with capped
exponential backoff (``bus_errors``, ``reopens``), while the pipeline keeps running and flags
stale data.  Sample time: the frame's counter divided by the sample rate (``time_source =
"counter"``), a timestamp signal (``"signal"``), or the interface's receive timestamp —
hardware or kernel where the interface provides one (``"receive"``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import can
import cantools
import numpy as np
from pydantic import Field, ValidationInfo, field_validator
from quatd.drivers.can import codec as cc
from quatd.drivers.can import kernel_filter as can_filter
from quatd.drivers.can import mcast as can_mcast

from quatd.rotation import compiled
from quatd.stream.assembler import SeqUnwrapper
from quatd.stream.block import Block
from quatd.stream.config import Strict, TableConfig
from quatd.stream.plugins import Readings, Sink, Source

log = logging.getLogger("quatd.can")

AXES = "xyz"
ANGLES = ("roll", "pitch", "yaw")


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


# --- layouts ---------------------------------------------------------------------------


@dataclass
class Layout:
    """One DBC message compiled for one direction.

    Value matrix columns: accel k·3 + axis, then roll, pitch, yaw, then seq, timestamp,
    status (``cols``).  Rows are the samples packed in the frame.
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

    @property
    def whole(self) -> bool:
        """Each sample slot carries a whole sample: counter, every sensor and the attitude."""
        # value columns: 3·K accel, 3 angles, seq, timestamp, status
        return self.attitude and self.has_seq and 3 * len(self.sensors) + 6 == (
            self.values.shape[1])


def columns(k: int) -> dict[str, int]:
    cols = {f"accel.{m}.{a}": 3 * m + i for m in range(k) for i, a in enumerate(AXES)}
    cols |= {f"world.{m}.{a}": 3 * m + i for m in range(k) for i, a in enumerate(AXES)}
    cols |= {f"attitude.{n}": 3 * k + i for i, n in enumerate(ANGLES)}
    cols |= {"seq": 3 * k + 3, "timestamp": 3 * k + 4, "status": 3 * k + 5}
    return cols


def compile_layouts(opts: CanConfig, k: int, direction: str,
                    capacity: int = 1) -> tuple[list[Layout], Any]:
    """Compile every configured frame for batches of up to ``capacity`` frames;
    ``ValueError`` listing each problem found."""
    try:
        db = cantools.database.load_file(str(opts.dbc), strict=True)
    except Exception as exc:
        raise ValueError(f"dbc: cannot load {opts.dbc}: {exc}") from None
    cols = columns(k)
    prefix = "accel" if direction == "in" else "world"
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
        specials = [("seq", fc.seq), ("timestamp", fc.timestamp), ("status", fc.status)]
        if direction == "in" and fc.status:
            problems.append(f"{where}.status: only output frames carry a status signal")
        for j in range(fc.samples):
            suffix = f"_{j}" if fc.samples > 1 else ""
            for sig, target in [*fc.signals.items(), *((s, t) for t, s in specials if s)]:
                if target not in cols or (target.split(".")[0] not in
                                          (prefix, "attitude", "seq", "timestamp", "status")):
                    problems.append(f"{where}.signals.{sig}: unknown target {target!r} "
                                    f"(expected {prefix}.K.x|y|z with K < {k}"
                                    f"{', attitude.roll|pitch|yaw' if direction == 'in' else ''})")
                    continue
                if direction == "out" and target.startswith("attitude"):
                    problems.append(f"{where}.signals.{sig}: output frames carry world "
                                    "vectors, seq and status only")
                    continue
                full = sig + suffix
                if full not in names:
                    problems.append(f"{where}: message {fc.message} has no signal {full!r}")
                    continue
                refs.append(cc.SignalRef(full, j, cols[target]))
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
            sigs=sigs, values=np.zeros((capacity * fc.samples, 3 * k + 6)),
            payloads=np.zeros((capacity, msg.length), dtype=np.uint8), sensors=present,
            attitude=all(f"attitude.{a}" in targets for a in ANGLES),
            has_seq="seq" in targets, has_ts="timestamp" in targets))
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


def layout_problems(options: CanConfig, table: TableConfig, direction: str) -> list[str]:
    """Configuration problems of a CAN source (``"in"``) or sink (``"out"``) section."""
    try:
        compile_layouts(options, table.sensors, direction)
    except ValueError as exc:
        return str(exc).split("; ")
    return []


# --- the bus ---------------------------------------------------------------------------


class BusHandle:
    """A python-can bus that reopens itself with capped exponential backoff after errors."""

    def __init__(self, settings: dict[str, Any], rcvbuf: int, backoff: tuple[float, float],
                 counters: dict[str, int], name: str,
                 accept_ids: list[int] | None = None, kernel_filter: bool = True) -> None:
        self.settings = dict(settings)
        #: the only ids this bus is read for (None: the bus is only written to)
        self.accept_ids = accept_ids
        self.kernel_filter = kernel_filter
        if (kernel_filter and accept_ids and settings.get("interface") == "socketcan"
                and "can_filters" not in settings):
            self.settings["can_filters"] = [
                {"can_id": i, "can_mask": 0x1FFFFFFF if i > 0x7FF else 0x7FF}
                for i in accept_ids]
        self.rcvbuf = rcvbuf
        self.backoff_min, self.backoff_max = backoff
        self.delay = self.backoff_min
        self.counters = counters
        self.name = name
        self.bus: can.BusABC | None = None
        self.next_try = 0.0
        self.generation = 0

    def open(self) -> None:
        """Open now; raise if the very first open fails (a configuration problem)."""
        self.bus = can.Bus(**self.settings)
        self._configure()

    def _configure(self) -> None:
        self._raise_rcvbuf()
        if self.accept_ids is None:  # only written to: no copy of every frame for it
            can_mcast.leave_group(self.bus)
        sock = can_filter.bus_socket(self.bus)
        if sock is not None and self.kernel_filter:
            try:
                can_filter.attach(sock, self.accept_ids)
            except OSError as exc:
                log.warning("%s: kernel frame filter refused (%s): filtering in Python",
                            self.name, exc)

    def _raise_rcvbuf(self) -> None:
        sock = getattr(self.bus, "socket", None)
        mc = getattr(self.bus, "_multicast", None)
        sock = sock or getattr(mc, "_socket", None)
        if sock is None:
            return
        try:
            from quatd.wire.netaddr import set_rcvbuf

            self.counters["rcvbuf"] = set_rcvbuf(sock, self.rcvbuf)
        except OSError as exc:
            log.warning("%s: could not raise the receive buffer: %s", self.name, exc)

    def get(self) -> can.BusABC | None:
        """The bus, reopening it when its backoff has passed; None while it is down."""
        if self.bus is None and time.monotonic() >= self.next_try:
            try:
                self.bus = can.Bus(**self.settings)
                self._configure()
            except Exception as exc:
                self._schedule(exc)
                return None
            self.counters["reopens"] = self.counters.get("reopens", 0) + 1
            self.generation += 1
            log.info("%s: bus reopened", self.name)
            self.delay = self.backoff_min
        return self.bus

    def failed(self, exc: Exception) -> None:
        """A bus error: count, log, close, and schedule a reopen."""
        self.counters["bus_errors"] = self.counters.get("bus_errors", 0) + 1
        log.warning("%s: bus error (%s); closing, reopen in %.1f s", self.name, exc,
                    self.delay)
        self.close()
        self._schedule(exc)

    def _schedule(self, exc: Exception) -> None:
        self.next_try = time.monotonic() + self.delay
        self.delay = min(self.delay * 2, self.backoff_max)

    def wait_s(self) -> float:
        return max(0.0, self.next_try - time.monotonic())

    def close(self) -> None:
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception as exc:
                log.debug("%s: shutdown: %s", self.name, exc)
            self.bus = None


# --- source ----------------------------------------------------------------------------


class CanSource(Source):
    """Decode accelerometer and attitude frames from a CAN / CAN FD bus."""

    class Config(CanConfig):
        pass

    check = classmethod(lambda cls, options, table: layout_problems(options, table, "in"))

    def __init__(self, options: CanConfig, table: TableConfig) -> None:
        super().__init__(options, table)
        self.layouts, db = compile_layouts(options, table.sensors, "in", options.burst)
        self.by_id = {(lay.frame_id, lay.extended): lay for lay in self.layouts}
        self.fill = {lay.name: 0 for lay in self.layouts}
        self.dbc_ids = {(m.frame_id, m.is_extended_frame) for m in db.messages}
        self.k = table.sensors
        self.col_seq = 3 * self.k + 3
        self.col_ts = 3 * self.k + 4
        self.unwrap = SeqUnwrapper(options.seq_bits)
        self.period = 1.0 / table.sample_rate_hz
        self.bits = np.zeros(1, dtype=np.uint64)
        self.handle = BusHandle(options.bus, options.rcvbuf,
                                (options.reopen_min_s, options.reopen_max_s), self.counters,
                                f"can source {options.bus.get('channel', '')}",
                                accept_ids=[lay.frame_id for lay in self.layouts],
                                kernel_filter=options.kernel_filter)
        self._rx_bus: object = None
        self._rx = self._recv_message
        self._fast: can_mcast.FastReader | None = None
        #: frames taken by the current read: (layout, row in its payloads, receive time)
        self._arrived: list[tuple[Layout, int, float]] = []
        most = options.burst * max(lay.samples for lay in self.layouts)
        #: samples per frame when every input frame carries whole samples (else 0): a read
        #: then stops at the frame that completes the block
        self.whole_per_frame = (self.layouts[0].samples if all(
            lay.whole and lay.samples == self.layouts[0].samples for lay in self.layouts)
            else 0)
        #: the time rule of samples a read writes straight into the block (``_read_one``):
        #: "counter" or "receive"; None (a timestamp signal) leaves it to the assembler
        self.direct_time = None if options.time_source == "signal" else options.time_source
        self.angle_scale = table.angle_scale
        #: per message, ``cc.decode`` / ``cc.decode_sample`` bound to its layout's types at
        #: open (``quatd.rotation.compiled``: no per-call type dispatch)
        self._decode: dict[str, Any] = {}
        self._decode_sample: dict[str, Any] = {}
        self.bulk_seq = np.zeros(most, dtype=np.int64)
        self.bulk_t = np.zeros(most)

    def _receiver(self, bus: can.BusABC) -> Any:
        """``recv(timeout) -> Frame | None`` for ``bus``: the udp_multicast fast path, or
        python-can's ``recv``."""
        if bus is not self._rx_bus:
            fast = can_mcast.reader(bus, self.counters) if self.options.fast_path else None
            self._rx = fast.recv if fast is not None else self._recv_message
            self._fast = fast
            self._rx_bus = bus
        return self._rx

    def _recv_message(self, timeout: float) -> can_mcast.Frame | None:
        msg = self.handle.bus.recv(timeout)
        return None if msg is None else can_mcast.from_message(msg)

    def open(self) -> None:
        """Open the bus and load every compiled call of the read path for this table's
        types (the first block must not wait for Numba to load or compile them)."""
        b = Block(1, self.k, self.table.dtype)  # the types of the pipeline's block
        for lay in self.layouts:
            # every call below passes these same layout arrays and a block of these types
            self._decode[lay.name] = compiled.bind(cc.decode, lay.payloads, 1, lay.length,
                                                   lay.sigs, self.bits, lay.values)
            self._decode_sample[lay.name] = ds = compiled.bind(
                cc.decode_sample, lay.payloads, lay.length, lay.sigs, self.bits, lay.values,
                self.col_seq, -1.0, 1.0, 0, b.accel, b.angles)
            ds(lay.payloads, lay.length, lay.sigs, self.bits, lay.values, self.col_seq, -1.0,
               1.0, 0, b.accel, b.angles)  # an impossible counter: decodes, writes nothing
        self.handle.open()
        self._receiver(self.handle.bus)

    @property
    def generation(self) -> int:  # type: ignore[override]
        return self.handle.generation

    def fileno(self) -> int | None:
        bus = self.handle.bus
        if bus is None:
            return None
        try:
            fd = bus.fileno()
        except (NotImplementedError, AttributeError):
            return None
        return fd if isinstance(fd, int) and fd >= 0 else None

    def read(self, into: Readings, timeout: float) -> int:
        """Drain up to ``burst`` frames (no more than the block still wants when every frame
        carries whole samples), decode them per message in one call each, then push their
        samples in arrival order."""
        bus = self.handle.bus
        if bus is None:
            bus = self.handle.get()  # reopens once its backoff has passed
            if bus is None:
                time.sleep(min(timeout, self.handle.wait_s()))
                return 0
        recv = self._rx if bus is self._rx_bus else self._receiver(bus)
        most = self.options.burst
        if self.whole_per_frame:
            most = min(most, -(-into.wanted() // self.whole_per_frame))
            if most == 1 and self.whole_per_frame == 1:
                return self._read_one(recv, timeout, into)
        self._begin()
        frames = 0
        wait = timeout
        try:
            while frames < most:
                msg = recv(wait)
                if msg is None:
                    break
                wait = 0.0
                frames += 1
                self._take(msg)
        except can.CanError as exc:
            self.handle.failed(exc)
        self._finish(into)
        return frames

    def read_batch(self, into: Readings, frames: int, gap_s: float) -> int | None:
        """Block in the kernel until ``frames`` frames have arrived or none has for
        ``gap_s`` s, then handle them like ``read``; None where this bus cannot (not
        udp_multicast, fast path off, no ``recvmmsg``): the pipeline then waits in
        ``select``.  See ``Source.read_batch``."""
        bus = self.handle.get()
        if bus is None:
            return None
        self._receiver(bus)
        if self._fast is None:
            return None
        try:
            got = self._fast.recv_many(min(frames, self.options.burst), gap_s)
        except can.CanError as exc:
            self.handle.failed(exc)
            return 0
        if got is None:
            return None
        self._begin()
        for msg in got:
            self._take(msg)
        self._finish(into)
        return len(got)

    def _read_one(self, recv: Any, timeout: float, into: Readings) -> int:
        """The frame that completes the block.  The usual case — the next sample in
        sequence — is decoded straight into the block's last row in one compiled call
        (``cc.decode_sample``) and handed over; anything else takes the general path."""
        try:
            msg = recv(timeout)
        except can.CanError as exc:
            self.handle.failed(exc)
            return 0
        if msg is None:
            return 0
        lay = self._classify(msg)
        if lay is None:
            return 1
        direct = into.in_order() if self.direct_time else None
        if direct is not None:
            seq, block = direct
            u = self.unwrap
            mod = u.mod
            L = lay.length
            data = msg.data
            lay.flat[:L] = data if len(data) == L else memoryview(data)[:L]
            # the unwrapper must map this sample's raw counter to seq (it does, in order)
            decode_into = self._decode_sample.get(lay.name, cc.decode_sample)
            if u.last is not None and u.base + u.last + 1 == seq and decode_into(
                    lay.payloads, L, lay.sigs, self.bits, lay.values, self.col_seq,
                    float(seq % mod), self.angle_scale, block.n, block.accel, block.angles):
                into.commit_in_order(seq, seq * self.period if self.direct_time == "counter"
                                     else msg.timestamp, time.monotonic_ns())
                u(seq % mod)
                return 1
        self._begin()
        self._store(lay, msg)
        self._finish(into)
        return 1

    def _begin(self) -> None:
        self._arrived.clear()
        fill = self.fill
        for name in fill:
            fill[name] = 0

    def _take(self, msg: can_mcast.Frame) -> None:
        """Classify one frame and copy its payload into its layout's next row."""
        lay = self._classify(msg)
        if lay is not None:
            self._store(lay, msg)

    def _store(self, lay: Layout, msg: can_mcast.Frame) -> None:
        i = self.fill[lay.name]
        L = lay.length
        data = msg.data
        lay.flat[i * L:(i + 1) * L] = data if len(data) == L else memoryview(data)[:L]
        self.fill[lay.name] = i + 1
        self._arrived.append((lay, i, msg.timestamp))

    def _finish(self, into: Readings) -> None:
        """Decode what ``_take`` collected, one call per message, and push the samples."""
        fill = self.fill
        arrived = self._arrived
        for lay in self.layouts:
            if fill[lay.name]:
                self._decode.get(lay.name, cc.decode)(lay.payloads, fill[lay.name],
                                                      lay.length, lay.sigs, self.bits,
                                                      lay.values)
        rn = time.monotonic_ns()
        if len(arrived) > 1 and fill[arrived[0][0].name] == len(arrived) and (
                arrived[0][0].whole):
            self._push_bulk(arrived, rn, into)  # the usual case: one message, whole samples
        else:
            for lay, i, stamp in arrived:
                self._push(lay, i, stamp, rn, into)

    def _push_bulk(self, arrived: list[tuple[Layout, int, float]], rn: int,
                   into: Readings) -> None:
        """Frames all of one layout that carries whole samples: one ``samples`` call."""
        lay = arrived[0][0]
        n = len(arrived) * lay.samples
        rows = lay.values[:n]
        k, k3 = self.k, 3 * self.k
        seq, t = self.bulk_seq[:n], self.bulk_t[:n]  # preallocated: burst × samples
        unwrap = self.unwrap
        for i, v in enumerate(rows[:, self.col_seq].tolist()):
            seq[i] = unwrap(int(v))
        mode = self.options.time_source
        if mode == "signal":
            t[:] = rows[:, self.col_ts]
        elif mode == "receive":
            for f, (_, _, stamp) in enumerate(arrived):
                t[f * lay.samples:(f + 1) * lay.samples] = stamp
        else:
            np.multiply(seq, self.period, out=t)
        into.samples(seq, t, rows[:, :k3].reshape(n, k, 3), rows[:, k3:k3 + 3], rn)

    def _classify(self, msg: can_mcast.Frame) -> Layout | None:
        """The input layout of ``msg``, or None (counted) for anything quatd cannot use."""
        if msg.is_error_frame:
            self.count("error_frames")
            return None
        key = (msg.arbitration_id, msg.is_extended_id)
        lay = self.by_id.get(key)
        if lay is None:
            self.count("other_dbc" if key in self.dbc_ids else "unknown")
            return None
        if len(msg.data) < lay.length:
            self.count("wrong_length")
            n = self.counters["wrong_length"]
            if n & (n - 1) == 0:
                log.warning("can: %s frame 0x%X with %d bytes, expected %d (%d so far)",
                            lay.name, msg.arbitration_id, len(msg.data), lay.length, n)
            return None
        c = self.counters
        c["frames"] = c.get("frames", 0) + 1
        return lay

    def _push(self, lay: Layout, i: int, stamp: float, rn: int, into: Readings) -> None:
        k, k3 = self.k, 3 * self.k
        ts_mode = self.options.time_source
        for j in range(lay.samples):
            row = lay.values[i * lay.samples + j]
            seq = self.unwrap(int(row[self.col_seq])) if lay.has_seq else None
            if ts_mode == "signal":
                t = float(row[self.col_ts])
            elif ts_mode == "receive" or seq is None:
                t = stamp
            else:
                t = seq * self.period
            if lay.attitude and len(lay.sensors) == k:
                into.sample(seq, t, row[:k3].reshape(k, 3), row[k3], row[k3 + 1],
                            row[k3 + 2], rn)
                continue
            if len(lay.sensors) == k:
                into.accel_all(seq, t, row[:k3].reshape(k, 3), rn)
            else:
                for m in lay.sensors:
                    into.accel(seq, t, m, row[3 * m], row[3 * m + 1], row[3 * m + 2], rn)
            if lay.attitude:
                into.attitude(seq, t, row[k3], row[k3 + 1], row[k3 + 2], rn)

    def close(self) -> None:
        self.handle.close()


# --- sink ------------------------------------------------------------------------------


class FrameEncoder:
    """Encodes rows of values into frames of the output (or, for a controller, input)
    layouts: all frames of one message in one call."""

    def __init__(self, seq_bits: int) -> None:
        self.mod = 1 << seq_bits
        self.bits = np.zeros(1, dtype=np.uint64)
        self.clipped = 0
        #: per message, ``cc.stage_and_encode`` bound by ``prepare`` (``quatd.rotation.compiled``)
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
                     nframes: int) -> None:
        """A block's world vectors (``world``: (N, 3K) view), counters and status →
        ``lay.payloads[:nframes]`` (``cc.stage_and_encode``)."""
        fn = self._stage_encode.get(lay.name) or cc.stage_and_encode
        self.clipped += fn(world, block.seq, block.status, block.n, mod, nframes, lay.values,
                           lay.sigs, lay.length, self.bits, lay.payloads)


#: a CAN sink's output message on its current bus (``CanSink._tx``)
_Tx = tuple[Layout, can_mcast.FastWriter | None, list[memoryview] | None, list[memoryview],
            list[can.Message]]


class CanSink(Sink):
    """Encode corrected blocks into DBC-defined frames and send them (never blocking).

    A frame the bus refuses (full transmit queue) is dropped and counted; after
    ``FAILS_BEFORE_REOPEN`` refusals in a row the bus is treated as failed and reopened.
    """

    FAILS_BEFORE_REOPEN = 32

    class Config(CanConfig):
        pass

    check = classmethod(lambda cls, options, table: layout_problems(options, table, "out"))

    def __init__(self, options: CanConfig, table: TableConfig) -> None:
        super().__init__(options, table)
        self.layouts, _ = compile_layouts(options, table.sensors, "out",
                                          capacity=table.block_size)
        self.k = table.sensors
        self.encoder = FrameEncoder(options.seq_bits)
        self.mod = 1 << options.seq_bits if options.seq_bits < 63 else 0  # counter wrap
        self.send_errors = 0
        # the sink never reads its bus: on udp_multicast it leaves the group (no copy of
        # every frame for it), elsewhere the kernel filter drops what arrives
        self.handle = BusHandle(options.bus, options.rcvbuf,
                                (options.reopen_min_s, options.reopen_max_s), self.counters,
                                f"can sink {options.bus.get('channel', '')}",
                                accept_ids=None, kernel_filter=options.kernel_filter)
        # one reusable Message per frame of a block: only .data changes per send
        self.messages = {
            lay.name: [can.Message(arbitration_id=lay.frame_id, is_extended_id=lay.extended,
                                   is_fd=lay.fd, bitrate_switch=lay.fd,
                                   data=bytes(lay.length))
                       for _ in range(-(-table.block_size // lay.samples))]
            for lay in self.layouts}
        #: per message, python-can's packed datagrams of a block's frames back to back; the
        #: encoder writes their payload bytes in place, so the udp_multicast fast path sends
        #: them as they are (``can_mcast.datagram_images``)
        self.datagrams: dict[str, list[memoryview]] = {}
        for lay in self.layouts:
            try:
                images = can_mcast.datagram_images(self.messages[lay.name][0],
                                                   lay.payloads.shape[0])
            except ValueError as exc:
                log.info("can: packed datagrams off for %s: %s", lay.name, exc)
                continue
            lay.payloads = images.payloads
            self.datagrams[lay.name] = images.datagrams
        #: per message, a memoryview of each frame's payload row (made once: no per-frame
        #: NumPy indexing on the hot path)
        self.views = {lay.name: [memoryview(row) for row in lay.payloads]
                      for lay in self.layouts}
        self._tx_bus: object = None
        #: per output message, for the bus ``_tx_bus``: its layout, the udp_multicast fast
        #: path's writer (None: ``bus.send``), its packed datagrams (None: not packed), its
        #: frames' payload views and its reusable Messages
        self._tx: list[_Tx] = []
        #: the block's world vectors as (N, 3K), a view made once per block buffer
        self._world: np.ndarray | None = None

    def _writers(self, bus: can.BusABC) -> list[_Tx]:
        """``_tx`` for ``bus`` (made again when the bus was reopened)."""
        if bus is not self._tx_bus:
            tx = []
            for lay in self.layouts:
                msgs = self.messages[lay.name]
                fast = can_mcast.writer(bus, msgs[0]) if self.options.fast_path else None
                packed = self.datagrams.get(lay.name) if fast is not None else None
                tx.append((lay, fast, packed, self.views[lay.name], msgs))
            self._tx = tx
            self._tx_bus = bus
        return self._tx

    def open(self) -> None:
        b = Block(1, self.k, self.table.dtype)  # compile for this block's types and payloads
        b.n = 1
        for lay in self.layouts:
            self.encoder.prepare(lay, b, b.world.reshape(1, -1), self.mod)
            self.encoder.encode_block(lay, b, b.world.reshape(1, -1), self.mod, 1)
        self.handle.open()
        self._writers(self.handle.bus)

    def send(self, block: Block) -> None:
        bus = self.handle.bus
        if bus is None:
            bus = self.handle.get()  # reopens once its backoff has passed
        if bus is None:
            self.count("dropped_blocks")
            return
        world = self._world
        if world is None or world.base is not block.world:
            world = self._world = block.world.reshape(block.size, 3 * self.k)
        before = self.encoder.clipped
        n = block.n
        sent = 0
        for lay, fast, packed, views, msgs in self._writers(bus):
            nframes = -(-n // lay.samples)
            self.encoder.encode_block(lay, block, world, self.mod, nframes)
            for f in range(nframes):
                try:
                    if packed is not None:
                        fast.send_datagram(packed[f])
                    elif fast is not None:
                        fast.send(views[f])
                    else:
                        msg = msgs[f]
                        msg.data = views[f].tobytes()
                        bus.send(msg, timeout=0.0)
                except can.CanError as exc:  # a full transmit queue, or the bus is gone
                    self.count("dropped")
                    self.send_errors += 1
                    if self.send_errors >= self.FAILS_BEFORE_REOPEN:
                        self.send_errors = 0
                        self.handle.failed(exc)
                        self.count("frames", sent)
                        return
                else:
                    self.send_errors = 0
                    sent += 1
        self.count("frames", sent)
        if self.encoder.clipped != before:
            self.count("saturated", self.encoder.clipped - before)

    def close(self) -> None:
        self.handle.close()


# --- the simulated controller's side ---------------------------------------------------


class CanReadingsSender:
    """A ``Readings`` target that encodes complete samples into the *input* layouts and sends
    them: what a controller does.  Used by the simulator (``quatd.bench.hil``) and the tests."""

    def __init__(self, options: CanConfig, table: TableConfig,
                 bus: can.BusABC | None = None) -> None:
        self.layouts, _ = compile_layouts(options, table.sensors, "in")
        self.k = table.sensors
        self.encoder = FrameEncoder(options.seq_bits)
        self.bus = bus or can.Bus(**options.bus)
        self.pending = {lay.name: 0 for lay in self.layouts}
        self.sent = 0
        self.messages = {lay.name: can.Message(arbitration_id=lay.frame_id,
                                               is_extended_id=lay.extended, is_fd=lay.fd,
                                               bitrate_switch=lay.fd, data=bytes(lay.length))
                         for lay in self.layouts}
        #: per message, the udp_multicast fast path's writer (None: ``bus.send``)
        self._fast = {name: can_mcast.writer(self.bus, msg)
                      for name, msg in self.messages.items()}
        #: per message, a view of its encoded frame's payload (made once)
        self._payload = {lay.name: memoryview(lay.payloads[0]) for lay in self.layouts}
        #: wall-clock time (``time.time()``) just before the last frame went to the bus:
        #: after its encoding, so a latency measured from it is the transport's and the
        #: receiver's, not this sender's
        self.sent_at = 0.0

    def sample(self, seq: int | None, t: float, values: np.ndarray, roll: float, pitch: float,
               yaw: float, recv_ns: int = 0) -> None:
        k3 = 3 * self.k
        for lay in self.layouts:
            j = self.pending[lay.name]
            row = lay.values[j]
            row[:k3] = values.reshape(k3)
            row[k3:k3 + 3] = (roll, pitch, yaw)
            row[k3 + 3] = (seq or 0) % self.encoder.mod
            row[k3 + 4] = t
            j += 1
            if j == lay.samples:
                self.encoder.encode(lay, 1)
                fast = self._fast[lay.name]
                if fast is not None:
                    datagram = fast.packed(self._payload[lay.name])
                    self.sent_at = time.time()
                    fast.send_datagram(datagram)
                else:
                    msg = self.messages[lay.name]
                    msg.data = self._payload[lay.name].tobytes()
                    self.sent_at = time.time()
                    self.bus.send(msg)
                self.sent += 1
                j = 0
            self.pending[lay.name] = j

    def samples(self, seq: np.ndarray, t: np.ndarray, accel: np.ndarray, angles: np.ndarray,
                recv_ns: int = 0) -> None:
        for r in range(len(t)):
            a = angles[r]
            self.sample(int(seq[r]), float(t[r]), accel[r], float(a[0]), float(a[1]),
                        float(a[2]))

    def accel(self, *args: object, **kw: object) -> None:
        raise NotImplementedError("CanReadingsSender sends complete samples only")

    accel_all = attitude = accel

    def close(self) -> None:
        self.bus.shutdown()
