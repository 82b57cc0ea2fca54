"""The ``can`` source: accelerometer and attitude frames from a CAN / CAN FD bus.

Frames are decoded by the layouts compiled from the DBC (``drivers.can.layout``), a read's
frames of one message in one compiled call.  On udp_multicast the frames are read on the
bus's socket in python-can's wire format (``drivers.can.mcast``, ``fast_path``), without the
select and validated ``can.Message`` python-can spends per frame.  The frame that completes
a block, when it is simply the next sample in sequence, is decoded straight into the
block's last row in one compiled call (``cc.decode_sample``); anything else goes through
the assembler.  Sample time: the frame's counter divided by the sample rate
(``time_source = "counter"``), a timestamp signal (``"signal"``), or the interface's receive
timestamp (``"receive"``).

On udp_multicast with ``recvmmsg``, in the in-order case, no Python runs per frame: what one
wake receives is recognised, decoded and sequenced in one compiled call and handed over in
one (``drivers.can.fastpath``); a wake with anything else goes the general path whole.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import can
import numpy as np
from quatd.drivers.can import codec as cc
from quatd.drivers.can import fastpath
from quatd.drivers.can import mcast as can_mcast
from quatd.drivers.can.bus import BusHandle
from quatd.drivers.can.config import CanConfig, bus_endpoint
from quatd.drivers.can.layout import Layout, compile_layouts, layout_problems

from quatd.rotation import compiled
from quatd.stream.block import Block
from quatd.stream.config import TableConfig
from quatd.stream.plugins import Readings, Source
from quatd.stream.support import SeqUnwrapper, throttled
from quatd.wire import mmsg

log = logging.getLogger("quatd.can")


def mmsg_available() -> bool:
    """``recvmmsg`` is there (the compiled path reads the receiver's buffers)."""
    return mmsg.BatchReceiver.available


class CanSource(Source):
    """Decode accelerometer and attitude frames from a CAN / CAN FD bus."""

    Config = CanConfig

    @classmethod
    def endpoint(cls, options: CanConfig) -> str | None:
        return bus_endpoint(options)

    @classmethod
    def check(cls, options: CanConfig, table: TableConfig, channels) -> list[str]:
        return layout_problems(options, table, "in")

    def __init__(self, options: CanConfig, table: TableConfig, channels=None) -> None:
        super().__init__(options, table, channels)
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
        lay0 = self.layouts[0]
        #: the compiled in-order path's state (``drivers.can.fastpath``), for a source that
        #: reads one message of whole samples, one a frame, with counter and attitude, its
        #: time from the counter; None: the general path only
        self._inorder = (fastpath.InOrder(lay0, min(can_mcast.BATCH, options.burst))
                         if options.fast_path and len(self.layouts) == 1 and lay0.whole
                         and lay0.samples == 1 and lay0.attitude and lay0.has_seq
                         and len(lay0.sensors) == self.k and options.time_source == "counter"
                         and mmsg_available() else None)
        self._take_batch: Any = fastpath.take_batch
        self._take_one: Any = fastpath.take_one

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

    def warm(self, block: Block) -> None:
        """Load every compiled call of the read path for ``block``'s types (the pool's
        blocks all have them: the first block must not wait for Numba)."""
        b = block
        for lay in self.layouts:
            # every call below passes these same layout arrays and a block of these types
            self._decode[lay.name] = compiled.bind(cc.decode, lay.payloads, 1, lay.length,
                                                   lay.sigs, self.bits, lay.values)
            self._decode_sample[lay.name] = ds = compiled.bind(
                cc.decode_sample, lay.payloads, lay.length, lay.sigs, self.bits, lay.values,
                self.col_seq, -1.0, 1.0, 0, b.accel, b.angles)
            ds(lay.payloads, lay.length, lay.sigs, self.bits, lay.values, self.col_seq, -1.0,
               1.0, 0, b.accel, b.angles)  # an impossible counter: decodes, writes nothing
        ino = self._inorder
        if ino is not None:
            lay = ino.lay
            # the receiver's buffers have these types (uint8, C order, writable)
            data = np.zeros((1, can_mcast.MAX_DATAGRAM), dtype=np.uint8)
            headers = np.zeros((1, mmsg.HEADER_SIZE), dtype=np.uint8)
            at = mmsg.BatchReceiver.LENGTH_AT
            tmpl = np.zeros(1, dtype=np.uint8)
            args = (data, headers, at, 0, tmpl, tmpl, 0, lay.payloads, lay.length, lay.sigs,
                    self.bits, lay.values, self.col_seq, self.unwrap.mod, 0, 0, self.period,
                    ino.seq, ino.t)
            self._take_batch = tb = compiled.bind(fastpath.take_batch, *args)
            tb(*args)  # no datagrams: loads it, changes nothing
            args1 = (data, headers, at, tmpl, tmpl, 0, lay.payloads, lay.length, lay.sigs,
                     self.bits, lay.values, self.col_seq, -1.0, 1.0, 0, b.accel, b.angles)
            self._take_one = to = compiled.bind(fastpath.take_one, *args1)
            to(*args1)  # a header of length 0 matches no template: writes nothing

    def open(self) -> None:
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
                ino = self._inorder
                if ino is not None and ino.tmpl is not None and timeout <= 0 and (
                        self._fast is not None and self._fast._batch is not None):
                    return self._read_one_fast(into)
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
        ino = self._inorder
        if ino is not None and ino.tmpl is not None and self._fast._batch is not None:
            return self._read_batch_fast(into, frames, gap_s)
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

    def _in_sequence(self, into: Readings) -> tuple[int, Block] | None:
        """``into.in_order()`` when the counter unwrapper would map the next raw counter to
        that sample (it does, in order): the compiled path may write it."""
        direct = into.in_order()
        u = self.unwrap
        if direct is not None and u.last is not None and u.base + u.last + 1 == direct[0]:
            return direct
        return None

    def _read_batch_fast(self, into: Readings, frames: int, gap_s: float) -> int:
        """``read_batch`` on the compiled path (``drivers.can.fastpath``): the datagrams stay
        in the receiver's buffers, one compiled call decodes and sequences them, one call
        hands them over; anything else and the batch goes the general path."""
        rx = self._fast._batch
        try:
            got = rx.recv_raw(min(frames, self.options.burst, rx.capacity), gap_s,
                              control=False)
        except OSError as exc:
            self.handle.failed(can.CanOperationError(f"udp_multicast receive failed: {exc}"))
            return 0
        if not got:
            return 0
        direct = self._in_sequence(into)
        if direct is not None:
            ino, u = self._inorder, self.unwrap
            lay = ino.lay
            if self._take_batch(rx.data, rx.headers, rx.LENGTH_AT, got, ino.tmpl, ino.mask,
                                ino.payload_at, lay.payloads, lay.length, lay.sigs, self.bits,
                                lay.values, self.col_seq, u.mod, u.last, direct[0],
                                self.period, ino.seq, ino.t) == got:
                u((u.last + got) % u.mod)
                c = self.counters
                c["frames"] = c.get("frames", 0) + got
                c["fast_frames"] = c.get("fast_frames", 0) + got
                k, k3 = self.k, 3 * self.k
                rows = lay.values[:got]
                into.samples(ino.seq[:got], ino.t[:got], rows[:, :k3].reshape(got, k, 3),
                             rows[:, k3:k3 + 3], time.monotonic_ns())
                return got
        self.count("fallback_reads")
        self._begin()
        for i in range(got):
            frame = self._fast._parse(*rx.datagram(i))
            if frame is not None:
                self._take(frame)
        self._finish(into)
        return got

    def _read_one_fast(self, into: Readings) -> int:
        """The frame that completes the block, on the compiled path: the next sample in
        sequence is written into the block's last row by one compiled call straight from
        the receiver's buffer; anything else goes the general path."""
        rx = self._fast._batch
        try:
            got = rx.recv_raw(1, 0.0, wait=False, control=False)
        except OSError as exc:
            self.handle.failed(can.CanOperationError(f"udp_multicast receive failed: {exc}"))
            return 0
        if not got:
            return 0
        direct = self._in_sequence(into)
        if direct is not None:
            seq, block = direct
            ino, u = self._inorder, self.unwrap
            lay = ino.lay
            raw = seq % u.mod
            if self._take_one(rx.data, rx.headers, rx.LENGTH_AT, ino.tmpl, ino.mask,
                              ino.payload_at, lay.payloads, lay.length, lay.sigs, self.bits,
                              lay.values, self.col_seq, float(raw), self.angle_scale, block.n,
                              block.accel, block.angles):
                c = self.counters
                c["frames"] = c.get("frames", 0) + 1
                c["fast_frames"] = c.get("fast_frames", 0) + 1
                into.commit_in_order(seq, seq * self.period, time.monotonic_ns())
                u(raw)
                return 1
        self.count("fallback_reads")
        frame = self._fast._parse(*rx.datagram(0))
        lay = None if frame is None else self._classify(frame)
        if lay is not None:
            self._begin()
            self._store(lay, frame)
            self._finish(into)
        return 1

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
        ino = self._inorder
        if ino is not None and ino.tmpl is None and self._fast is not None:
            ino.arm(self._fast._templates)  # a frame of it was parsed: the compiled path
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
            throttled(log, self.counters, "wrong_length", "can: %s frame 0x%X with %d bytes, "
                      "expected %d", lay.name, msg.arbitration_id, len(msg.data), lay.length)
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
