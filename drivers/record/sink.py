"""The ``record`` sink: every published block, every channel, into a Zarr recording.

The block path only copies a block's rows into a preallocated message and hands it to a
Unix ``SOCK_SEQPACKET`` socket without blocking; a writer *process*
(``quatd.drivers.record.writer``) appends the rows to the store a chunk at a time.  The
socket's send buffer is the bounded queue: when the writer falls behind and it is full, the
block is dropped and counted (``dropped``), never waited for.  A process rather than a
thread because a thread would hold the daemon's GIL for Zarr's Python work (tens of ms per
chunk), stalling the block path behind it; the process shares nothing with it but the
socket.

Every sample handed to the sink is recorded or counted as not recorded: ``dropped`` (a
full queue, or no writer), or ``lost`` (handed to a writer that stopped before it
committed them: the writer acknowledges every chunk it commits, so the rows handed over
and not acknowledged when it dies are what it took with it).  ``recorded`` counts the
acknowledged rows.

The writer outlives nothing: it ignores SIGTERM / SIGINT (systemd signals the whole
service) and ends when the daemon closes the socket (its shutdown, or its death), after
writing what it holds and consolidating the metadata.  If it dies (killed, a full disk:
said in one line), the sink counts ``writer_exits`` and drops blocks meanwhile; a thread of
its own (``quatd.stream.support.Relauncher``, never the block path) starts a new one that
appends to the same store after ``restart_s``, doubling up to ``restart_max_s`` while the
writers keep dying before they commit a chunk.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import select
import socket
import struct
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from quatd.stream.block import Block
from quatd.stream.channels import ChannelSpec
from quatd.stream.config import ConfigPath, Strict, TableConfig
from quatd.stream.plugins import Sink
from quatd.stream.support import (
    Backoff,
    HelperProcess,
    Relauncher,
    queue_granted,
    spawn_helper,
    throttled,
)

log = logging.getLogger("quatd.record")

#: the most bytes one message carries (a block is split into messages of whole rows)
MESSAGE_BYTES = 1 << 16
#: message header: the number of rows that follow (int64)
HEADER = 8
#: seconds a writer may take to answer (its imports, at a low priority, take seconds on a
#: busy machine; the block path never waits for it)
START_S = 60.0
#: the writer's acknowledgements are read every this many blocks (and when it stops)
ACK_EVERY = 32


class RecordSink(Sink):
    """Record every block's rows, every channel, into the Zarr store at ``path``."""

    class Config(Strict):
        #: the Zarr store (a folder; created, parents too; relative to the configuration)
        path: ConfigPath
        #: rows per Zarr chunk (along time): a crash loses at most the chunk being filled
        chunk: int = Field(16384, ge=64, le=1 << 22)
        #: what an existing store at ``path`` becomes: appended to (the same layout only),
        #: refused, or replaced
        if_exists: Literal["append", "fail", "replace"] = "append"
        #: the bounded queue to the writer, seconds of samples at the table's rate
        queue_s: float = Field(2.0, gt=0, le=60)
        #: a full queue: the block is dropped (counted; a real-time source never waits),
        #: or the block path waits for the writer, up to ``close_timeout_s`` (for a source
        #: that is not real time: ``quatd replay --speed 0 --record`` sets it)
        when_full: Literal["drop", "wait"] = "drop"
        #: seconds before a writer that died is started again (doubling, up to
        #: ``restart_max_s``, while the writers die before they commit a chunk)
        restart_s: float = Field(1.0, gt=0, le=3600)
        restart_max_s: float = Field(60.0, gt=0, le=86400)
        #: seconds the writer may take to write what it holds when the daemon stops
        close_timeout_s: float = Field(30.0, gt=0, le=3600)
        #: the writer's niceness (its work yields to the rest of the machine; a source
        #: faster than real time on a busy machine then fills the queue: dropped, counted)
        nice: int = Field(10, ge=0, le=19)

    @classmethod
    def endpoint(cls, options: Config) -> str | None:
        return str(Path(options.path).resolve())

    @classmethod
    def check(cls, options: Config, table: TableConfig, channels) -> list[str]:
        """What would stop the writer at start: a path that cannot become a store."""
        p = Path(options.path)
        if p.exists() and not p.is_dir():
            return [f"path: {p} is a file, a Zarr store is a folder"]
        if (p / "zarr.json").exists() and options.if_exists == "fail":
            return [f"path: {p} holds a recording (if_exists = 'fail')"]
        parent = next((a for a in p.parents if a.exists()), None)
        if not p.exists() and (parent is None or not parent.is_dir()):
            return [f"path: {p} cannot be created: {parent} is not a folder"]
        if not os.access(p if p.exists() else parent, os.W_OK):
            return [f"path: {p if p.exists() else parent} is not writable"]
        return []

    def __init__(self, options: Config, table: TableConfig, channels=None) -> None:
        super().__init__(options, table, channels)
        self.specs = list(self.channels.values())
        row = row_bytes(self.specs)
        self.rows_per_message = max(1, min(table.block_size, (MESSAGE_BYTES - HEADER) // row))
        self.message, self.count_view, self.views = message_layout(self.specs,
                                                                   self.rows_per_message)
        #: per block slot, when a whole block fits one message: (message view, channel)
        #: pairs copied with ``np.copyto`` (no slicing, no object per channel and block)
        self.whole: list[list[tuple[np.ndarray, np.ndarray]] | None] = []
        self.queue_bytes = int(options.queue_s * table.sample_rate_hz * row) + len(
            self.message)
        #: what the recording says of itself beside its data (``attach``)
        self.attrs: dict[str, Any] = {"table_config": table.model_dump_json(),
                                      "rate_hz": table.sample_rate_hz}
        self.sock: socket.socket | None = None
        self.proc: HelperProcess | None = None
        self.helper: Relauncher | None = None
        self.if_exists = options.if_exists
        #: the writer's header, encoded at ``open`` (never on the restart thread: a big
        #: JSON encoding would hold the GIL the block path waits for)
        self._heads: dict[str, bytes] = {}
        #: rows handed to the current writer, and acknowledged by it as committed
        self.sent = 0
        self.acked = 0
        #: the store's committed rows when the current writer opened it; after one
        #: stopped, the rows it should have (``_took`` compares the next one's)
        self.base = 0
        self.expect: int | None = None
        #: what the current writer said of its failure (``E``), if it did
        self.failure = ""
        self.finished = True  # no writer yet: nothing to tidy at close
        self._inbox = bytearray(1 << 16)  # what the writer says is read into it
        self._until_acks = ACK_EVERY
        for key in ("blocks", "samples", "recorded", "dropped", "lost", "writer_exits",
                    "start_errors"):
            self.counters[key] = 0

    def attach(self, provenance: Mapping[str, str]) -> None:
        """The pipeline's configuration, conventions and the sources' maps, kept as the
        recording's attributes."""
        self.attrs.update(provenance)

    def warm(self, block: Block) -> None:
        while len(self.whole) <= block.slot:
            self.whole.append(None)
        if block.size <= self.rows_per_message:
            self.whole[block.slot] = [(view[:block.size], block.channels[name])
                                      for name, view in self.views]

    # -- the writer process ---------------------------------------------------------------

    def open(self) -> None:
        """Start the writer and wait for its answer: a store it cannot open fails here,
        at start-up, naming why."""
        self._heads = {mode: self._head(mode) for mode in {self.if_exists, "append"}}
        self.helper = Relauncher("restart-record", self._start,
                                 Backoff(self.options.restart_s, self.options.restart_max_s),
                                 self._start_failed, reap_s=self.options.close_timeout_s)
        self._took(self.helper.first())
        # the store exists now: a restarted writer appends to it, whatever if_exists said
        self.if_exists = "append"
        log.info("recording to %s (%d rows per chunk)", self.options.path,
                 self.options.chunk)
        granted = queue_granted(self.sock)
        if granted < self.queue_bytes:
            per_s = row_bytes(self.specs) * self.table.sample_rate_hz
            log.warning("record %s: the queue to the writer holds %.2f s of samples, not "
                        "queue_s = %g s: the system caps socket buffers at %d bytes "
                        "(net.core.wmem_max; raise it, or run quatd as root); blocks the "
                        "writer falls behind by more are dropped, counted", self.options.path,
                        granted / per_s, self.options.queue_s, granted)

    def _head(self, if_exists: str) -> bytes:
        return json.dumps({
            "path": self.options.path, "chunk": self.options.chunk, "if_exists": if_exists,
            "sensors": self.table.sensors, "rows": self.rows_per_message,
            "specs": [[s.name, s.dtype, [list(d) for d in s.labels], s.doc]
                      for s in self.specs], "attrs": self.attrs}, default=str).encode()

    def _start(self) -> tuple[HelperProcess, socket.socket, int]:
        """Start a writer and wait for its ``ok`` and the rows the store has committed (at
        ``open``, or on the restart thread); raises with its reason when it cannot open the
        store."""
        proc, ours = spawn_helper("quatd.drivers.record.writer", self._heads[self.if_exists],
                                  self.queue_bytes, self.options.nice)
        ours.settimeout(max(START_S, self.options.close_timeout_s))
        try:
            said = ours.recv(1 << 16)
            reply = said[:2].decode(errors="replace") if said else "the writer exited"
        except OSError as exc:
            said, reply = b"", f"no answer from the writer ({exc})"
        if reply != "ok" or len(said) != 10:
            ours.close()
            proc.reap(self.options.close_timeout_s)
            raise RuntimeError(f"record {self.options.path}: "
                               f"{said.decode(errors='replace') or reply}")
        ours.setblocking(False)
        return proc, ours, struct.unpack("<q", said[2:])[0]

    def _start_failed(self, exc: Exception, delay: float) -> None:
        throttled(log, self.counters, "start_errors", "%s; trying again in %g s", exc, delay)

    def _took(self, got: tuple[HelperProcess, socket.socket, int]) -> None:
        """A writer that answered: from now on, its rows.  The rows its store had committed
        tell what the writer before it committed and never acknowledged (killed between the
        two): counted ``lost`` then, they are ``recorded``."""
        self.proc, self.sock, rows = got
        if self.expect is not None and rows > self.expect:
            late = min(rows - self.expect, self.counters["lost"])
            self.counters["lost"] -= late
            self.counters["recorded"] += late
        self.base = rows
        self.expect = None
        self.sent = self.acked = 0
        self.failure = ""
        self.finished = False

    def _acks(self, sock: socket.socket) -> bool:
        """Read what the writer said (never waits unless ``sock`` has a timeout): its
        commits into ``recorded``, its failure into ``failure``.  False at its end of
        file or once it said ``D`` (done)."""
        inbox = self._inbox
        while True:
            try:  # into a buffer made once: most looks find nothing
                got = sock.recv_into(inbox)
            except (BlockingIOError, TimeoutError):
                return True
            except OSError:
                return False
            if not got:
                return False
            kind = inbox[0]
            if kind == ord("E"):
                self.failure = bytes(inbox[1:got]).decode(errors="replace")
            elif kind in (ord("R"), ord("D")) and got == 9:
                rows = struct.unpack_from("<q", inbox, 1)[0]
                if rows > self.acked:
                    if not self.acked and self.helper is not None:
                        self.helper.succeeded()  # it commits: restarts are quick again
                    self.counters["recorded"] += rows - self.acked
                    self.acked = rows
                if kind == ord("D"):
                    self.finished = True
                    return False

    def _lost_writer(self, why: str) -> None:
        """The writer stopped: what it said is read, the rows it never committed counted
        ``lost``, one line logged, and a new one started (off the block path)."""
        if self.sock is not None:
            self._acks(self.sock)
            self.sock.close()
            self.sock = None
        lost = self.sent - self.acked
        self.counters["lost"] += lost
        self.expect = self.base + self.acked
        delay = self.helper.lost(self.proc)
        self.proc = None
        throttled(log, self.counters, "writer_exits", "record %s: the writer stopped: %s; %d "
                  "samples handed to it were not recorded (%d lost, %d dropped so far); "
                  "restarting in %g s", self.options.path, self.failure or why, lost,
                  self.counters["lost"], self.counters["dropped"], delay,
                  level=logging.ERROR)

    # -- the block path -------------------------------------------------------------------

    def send(self, block: Block) -> None:
        n = block.n
        if self.sock is None:
            got = self.helper.take() if self.helper is not None else None
            if got is None:  # a writer is being started, off the block path
                self.count("dropped", n)
                return
            self._took(got)
        self._until_acks -= 1
        if self._until_acks <= 0:
            self._until_acks = ACK_EVERY
            if not self._acks(self.sock):
                self.count("dropped", n)
                self._lost_writer("it closed its socket")
                return
        whole = self.whole[block.slot] if block.slot < len(self.whole) else None
        if whole is not None and n == block.size:  # the usual block: one message
            self.count_view[0] = n
            for dst, src in whole:
                np.copyto(dst, src)
            self._send(n, n)
            self.counters["blocks"] += 1
            return
        chans = block.channels
        per = self.rows_per_message
        for start in range(0, n, per):
            m = min(per, n - start)
            self.count_view[0] = m
            for name, view in self.views:
                view[:m] = chans[name][start:start + m]
            if not self._send(m, n - start):
                return
        self.counters["blocks"] += 1

    def _send(self, m: int, left: int) -> bool:
        """Send the message of ``m`` rows; False when the writer is gone (the ``left``
        rows of the block not sent are dropped and counted)."""
        try:
            try:
                self.sock.send(self.message)
            except BlockingIOError:  # the writer is behind
                if self.options.when_full != "wait":
                    raise
                self._wait_send()
        except BlockingIOError:  # drop, never wait (or waited in vain)
            self.count("dropped", m)
            return True
        except OSError as exc:
            self.count("dropped", left)
            self._lost_writer(exc.strerror or str(exc))
            return False
        self.counters["samples"] += m
        self.sent += m
        return True

    def _wait_send(self) -> None:
        """``when_full = "wait"``: send the message once the writer has made room (a
        writable socket), for at most ``close_timeout_s``; BlockingIOError after that."""
        end = time.monotonic() + self.options.close_timeout_s
        while (left := end - time.monotonic()) > 0:
            if select.select([], [self.sock], [], left)[1]:
                try:
                    self.sock.send(self.message)
                    return
                except BlockingIOError:
                    # writable is a quarter of the buffer free: room for less than this
                    # message (a tiny queue_s); wait for the writer rather than spin
                    time.sleep(min(left, 1e-3))
        raise BlockingIOError("the writer made no room")

    def close(self) -> None:
        """Let the writer write what it holds and wait for its last acknowledgement
        (``close_timeout_s``); rows it never acknowledged are counted ``lost``."""
        gone = self.helper is not None and self.sock is None  # it died, none started since
        left = self.helper.close(self.options.close_timeout_s) if self.helper else None
        self.helper = None
        if left is not None:
            left = left[:2]
        for got in [(self.proc, self.sock), left]:
            if got is None or got[1] is None:
                continue
            self.proc, self.sock = got
            if got is left:
                self.sent = self.acked = 0
            with contextlib.suppress(OSError):
                self.sock.shutdown(socket.SHUT_WR)  # the writer's EOF: write, consolidate
            self.sock.settimeout(self.options.close_timeout_s)
            self._acks(self.sock)  # until it says D (done), closes, or the timeout
            self.sock.close()
            self.sock = None
            if self.sent > self.acked:
                self.counters["lost"] += self.sent - self.acked
                log.error("record %s: %d samples handed to the writer were not recorded "
                          "(%s)", self.options.path, self.sent - self.acked,
                          self.failure or "it did not confirm them")
            self.sent = self.acked = 0
            if self.proc is not None:
                self.proc.reap(self.options.close_timeout_s)
            self.proc = None
        # the last writer never said it was done and may have stopped mid-append: it died,
        # none started since, or it failed writing what it held at the end (a full disk).
        # A writer killed at the close timeout is not tidied after: close stays bounded
        if not self.finished and (gone or self.failure):
            self._tidy()

    def _tidy(self) -> None:
        """The last writer stopped without finishing (killed mid-append, a full disk, at the
        end or before it with none started since): its store may hold arrays longer than
        its commit, which quatd's readers cut back but other Zarr readers
        (``xarray.open_zarr``) refuse.  A writer opened on the store cuts them back to the
        commit as it opens (and consolidates as it closes); it is given no rows."""
        try:
            proc, sock, rows = self._start()
        except (RuntimeError, OSError) as exc:
            log.error("record %s: its arrays may hold rows past its commit (a writer "
                      "stopped mid-chunk), which quatd's readers leave out: %s",
                      self.options.path, exc)
            return
        with contextlib.suppress(OSError):
            sock.shutdown(socket.SHUT_WR)
            sock.settimeout(self.options.close_timeout_s)
            while sock.recv(64):  # until its D, or its end
                pass
        sock.close()
        proc.reap(self.options.close_timeout_s)
        self.finished = True
        log.info("record %s: the store cut back to its commit (%d rows) after its writer "
                 "stopped", self.options.path, rows)


def row_bytes(specs: list[ChannelSpec]) -> int:
    """Bytes of one sample of every channel in a message."""
    return sum(np.dtype(s.dtype).itemsize * s.width for s in specs)


def message_layout(specs: list[ChannelSpec], rows: int
                   ) -> tuple[bytearray, np.ndarray, list[tuple[str, np.ndarray]]]:
    """A message of ``rows`` rows, as the sink writes it and the writer reads it: the
    buffer, its row count (int64, first), and each channel's ``(rows, *shape)`` view."""
    message = bytearray(HEADER + rows * row_bytes(specs))
    views, off = [], HEADER
    for s in specs:
        views.append((s.name, np.frombuffer(message, dtype=s.dtype, count=rows * s.width,
                                            offset=off).reshape(rows, *s.shape)))
        off += np.dtype(s.dtype).itemsize * s.width * rows
    return message, np.frombuffer(message, dtype=np.int64, count=1), views
