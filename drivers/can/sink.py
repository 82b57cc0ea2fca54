"""The ``can`` sink: blocks encoded into DBC-defined frames and sent, never blocking.

An output frame's signals carry world vectors (``world.0.x``), the counter (``seq``), the
status bits (``status``), the sample time (``timestamp``) and any element of a channel a
stage adds (``dof.rx``).  A block's frames of one message are encoded in one compiled call;
on udp_multicast they are sent as python-can's packed datagrams straight from the encoder's
buffer (``drivers.can.mcast``), all of a block's frames in one ``sendmmsg`` where the system
has it (``quatd.wire.mmsg.BatchSender``: what a ``sendto`` per frame would send and count).
"""

from __future__ import annotations

import errno
import logging
import os

import can
import numpy as np
from quatd.drivers.can import codec as cc
from quatd.drivers.can import mcast as can_mcast
from quatd.drivers.can.bus import BusHandle
from quatd.drivers.can.config import CanConfig, bus_endpoint
from quatd.drivers.can.layout import (
    FrameEncoder,
    Layout,
    columns,
    compile_layouts,
    layout_problems,
)

from quatd.rotation import compiled
from quatd.stream.block import Block
from quatd.stream.config import TableConfig
from quatd.stream.plugins import Sink
from quatd.stream.status import Status
from quatd.wire import mmsg

log = logging.getLogger("quatd.can")

_Tx = tuple[Layout, can_mcast.FastWriter | None, list[memoryview] | None, list[memoryview],
            list[can.Message]]


class CanSink(Sink):
    """Encode corrected blocks into DBC-defined frames and send them (never blocking).

    A frame the bus refuses (full transmit queue) is dropped and counted; after
    ``FAILS_BEFORE_REOPEN`` refusals in a row the bus is treated as failed and reopened.

    A sample with a value an integer signal cannot hold (clipped to its raw range, or not
    a number, written as 0), in any of its frames, is sent with ``Status.SATURATED`` in
    its status signals: the controller never reads a clipped value with status 0.  Every
    frame of a block is encoded before any is sent, so a status frame sent before the
    frame that clipped still says so.  Counted: ``saturated`` values clipped,
    ``invalid_written`` values not a number written as 0.
    """

    FAILS_BEFORE_REOPEN = 32

    Config = CanConfig

    @classmethod
    def endpoint(cls, options: CanConfig) -> str | None:
        return bus_endpoint(options)

    @classmethod
    def check(cls, options: CanConfig, table: TableConfig, channels) -> list[str]:
        return layout_problems(options, table, "out", channels)

    def __init__(self, options: CanConfig, table: TableConfig, channels=None) -> None:
        super().__init__(options, table, channels)
        self.layouts, _ = compile_layouts(options, table.sensors, "out",
                                          capacity=table.block_size, channels=self.channels)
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
        #: the status column of the value matrices, and the layouts carrying it
        self.status_col = columns(self.k)["status"]
        self.with_status = [bool((lay.sigs["col"] == self.status_col).any())
                            for lay in self.layouts]
        #: per block sample: a value of it did not fit (``cc.unrepresentable``)
        self.sat = np.zeros(table.block_size, dtype=np.uint8)
        #: values clipped, values not a number written as 0 (since last counted)
        self.flag_counts = np.zeros(2, dtype=np.int64)
        self._tx_bus: object = None
        #: per output message, for the bus ``_tx_bus``: its layout, the udp_multicast fast
        #: path's writer (None: ``bus.send``), its packed datagrams (None: not packed), its
        #: frames' payload views and its reusable Messages
        self._tx: list[_Tx] = []
        #: send a block's packed frames in one ``sendmmsg`` (udp_multicast, fast path, every
        #: layout packed); False: a ``sendto`` per frame (the reference the batch is tested
        #: against)
        self.batched = mmsg.BatchSender.available
        #: for the bus ``_tx_bus``: the batch sender over every layout's packed datagrams in
        #: send order, and where each layout's first frame is in it (None: no batch)
        self._batch: mmsg.BatchSender | None = None
        self._batch_at: list[int] = []
        #: per block slot: (the block, its world vectors as (N, 3K), per layout the
        #: ``encode_block`` gathers of its other channels), made once per block
        self._views: list[tuple[Block, np.ndarray, list[list]] | None] = []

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
            self._batch, self._batch_at = None, []
            if self.batched and tx and all(t[2] is not None for t in tx) and len(
                    {(id(t[1].sock), t[1].destination) for t in tx}) == 1:
                datagrams, at = [], []
                for t in tx:
                    at.append(len(datagrams))
                    datagrams.extend(t[2])
                try:
                    self._batch = mmsg.BatchSender(tx[0][1].sock, datagrams,
                                                   tx[0][1].destination)
                    self._batch_at = at
                except (OSError, ValueError) as exc:
                    log.info("can: batched send off (%s): a sendto per frame", exc)
        return self._tx

    def warm(self, block: Block) -> None:
        """The block's views, and every compiled call of the send path loaded for its
        types (the pool's blocks all have them: no block waits for Numba)."""
        world, gathers = self._bind(block)
        n, block.n = block.n, 1
        try:
            for lay, g in zip(self.layouts, gathers, strict=True):
                self.encoder.prepare(lay, block, world, self.mod)
                self.encoder.encode_block(lay, block, world, self.mod, 1, g)
                cc.unrepresentable(lay.values, 0, lay.samples, lay.sigs, self.status_col, 1,
                                   self.sat, self.flag_counts)
                cc.flag_status(lay.values, 0, self.status_col, 1, self.sat,
                               int(Status.SATURATED))
        finally:
            block.n = n

    def _bind(self, block: Block) -> tuple[np.ndarray, list[list]]:
        """``block``'s world as (N, 3K) and its gathers (see ``_views``)."""
        views = self._views
        entry = views[block.slot] if block.slot < len(views) else None
        if entry is not None and entry[0] is block:
            return entry[1], entry[2]
        gathers = []
        for lay in self.layouts:
            g = []
            for name, cols, dst in lay.gathers:
                src = block.channels[name].reshape(block.size, -1)
                g.append((compiled.bind(cc.gather, src, cols, dst, 1, 1, lay.values), src,
                          cols, dst))
            gathers.append(g)
        world = block.world.reshape(block.size, 3 * self.k)
        while len(views) <= block.slot:
            views.append(None)
        views[block.slot] = (block, world, gathers)
        return world, gathers

    def open(self) -> None:
        self.handle.open()
        self._writers(self.handle.bus)

    def send(self, block: Block) -> None:
        bus = self.handle.bus
        if bus is None:
            bus = self.handle.get()  # reopens once its backoff has passed
        if bus is None:
            self.count("dropped_blocks")
            return
        bound = self._views
        entry = bound[block.slot] if block.slot < len(bound) else None
        world, gathers = (entry[1], entry[2]) if entry is not None and entry[0] is block else (
            self._bind(block))
        before = self.encoder.clipped
        n = block.n
        sent = 0
        writers = self._writers(bus)
        for i, tx in enumerate(writers):  # every frame before any is sent
            lay = tx[0]
            self.encoder.encode_block(lay, block, world, self.mod, -(-n // lay.samples),
                                      gathers[i])
        if self.encoder.clipped != before:  # rare: some value did not fit
            self._flag(n)
        if self._batch is not None:
            self._send_batch(writers, n)
            return
        for lay, fast, packed, views, msgs in writers:
            nframes = -(-n // lay.samples)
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

    def _send_batch(self, writers: list[_Tx], n: int) -> None:
        """The block's packed frames in as few ``sendmmsg`` calls as the kernel takes: one
        for a full block (every layout's frames are contiguous in the batch), one per
        layout for a short one.  Counted as the ``sendto`` loop counts: a refused frame is
        ``dropped`` and the next one tried; ``FAILS_BEFORE_REOPEN`` refusals in a row fail
        the bus."""
        batch, at = self._batch, self._batch_at
        runs = []
        full = True
        for i, tx in enumerate(writers):
            lay = tx[0]
            nframes = -(-n // lay.samples)
            full = full and nframes == len(tx[2])
            runs.append((at[i], nframes))
        if full:
            runs = [(0, batch.count)]
        sent = 0
        for first, count in runs:
            i, end = first, first + count
            while i < end:
                got, err = batch.send(i, end - i)
                if got:
                    sent += got
                    i += got
                    self.send_errors = 0
                if not err:
                    continue
                if err == errno.EINTR:
                    continue  # nothing sent: a signal; try the same frame again
                i += 1  # refused (a full buffer, a failed socket): as sendto, go on
                self.count("dropped")
                self.send_errors += 1
                if self.send_errors >= self.FAILS_BEFORE_REOPEN:
                    self.send_errors = 0
                    self.handle.failed(can.CanOperationError(
                        f"udp_multicast send failed: [Errno {err}] {os.strerror(err)}"))
                    self.count("frames", sent)
                    return
        self.count("frames", sent)

    def _flag(self, n: int) -> None:
        """Some value of this block did not fit its signal: the samples it belongs to get
        ``SATURATED`` in every status signal, their frames encoded again (compiled)."""
        sat = self.sat
        sat[:] = 0
        for lay in self.layouts:
            cc.unrepresentable(lay.values, -(-n // lay.samples), lay.samples, lay.sigs,
                               self.status_col, n, sat, self.flag_counts)
        for lay, has in zip(self.layouts, self.with_status, strict=True):
            if has:
                nframes = -(-n // lay.samples)
                cc.flag_status(lay.values, nframes * lay.samples, self.status_col, n, sat,
                               int(Status.SATURATED))
                self.encoder.encode(lay, nframes)
        clipped, nonfinite = (int(v) for v in self.flag_counts)
        self.flag_counts[:] = 0
        if clipped:
            self.count("saturated", clipped)
        if nonfinite:
            self.count("invalid_written", nonfinite)

    def close(self) -> None:
        self.handle.close()
