"""The ``record`` sink: every published block, every channel, into a Zarr recording.

The block path only copies a block's rows into a preallocated message and hands it to a
Unix ``SOCK_SEQPACKET`` socket without blocking; a writer *process*
(``quatd.drivers.record.writer``) appends the rows to the store a chunk at a time.  The
socket's send buffer is the bounded queue: when the writer falls behind and it is full, the
block is dropped and counted (``dropped``), never waited for.  A process rather than a
thread because a thread would hold the daemon's GIL for Zarr's Python work (tens of ms per
chunk), stalling the block path behind it; the process shares nothing with it but the
socket.

The writer outlives nothing: it ignores SIGTERM / SIGINT (systemd signals the whole
service) and ends when the daemon closes the socket (its shutdown, or its death), after
writing what it holds and consolidating the metadata.  If it dies (a full disk), the sink
counts ``writer_exits``, drops blocks meanwhile, and starts a new one that appends to the
same store, after ``restart_s``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import subprocess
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
from quatd.stream.support import spawn_helper, throttled

log = logging.getLogger("quatd.record")

#: the most bytes one message carries (a block is split into messages of whole rows)
MESSAGE_BYTES = 1 << 16
#: message header: the number of rows that follow (int64)
HEADER = 8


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
        #: seconds before a writer that died is started again
        restart_s: float = Field(1.0, gt=0, le=3600)
        #: seconds the writer may take to write what it holds when the daemon stops
        close_timeout_s: float = Field(30.0, gt=0, le=3600)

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
        #: a restarted writer's socket until it answers ``ok`` (never waited for)
        self.starting: socket.socket | None = None
        self.proc: subprocess.Popen | None = None
        self.if_exists = options.if_exists
        self._restart_at = 0.0
        for key in ("blocks", "samples", "dropped", "writer_exits", "start_errors"):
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
        self._spawn()
        ours, self.starting = self.starting, None
        ours.settimeout(max(10.0, self.options.close_timeout_s))
        try:
            reply = ours.recv(1 << 16).decode() or "the writer exited"
        except OSError as exc:
            reply = f"no answer from the writer ({exc})"
        self._answered(ours, reply)
        log.info("recording to %s (%d rows per chunk)", self.options.path,
                 self.options.chunk)

    def _answered(self, ours: socket.socket, reply: str, reap: bool = True) -> None:
        """The writer's answer: take its socket, or raise with its reason (``reap``: wait
        for it to exit, at start-up; a restart leaves that to the next attempt, which
        looks whether it has)."""
        if reply != "ok":
            ours.close()
            if reap:
                self._reap()
            raise RuntimeError(f"record {self.options.path}: {reply}")
        ours.setblocking(False)
        self.sock = ours
        # the store exists now: a restarted writer appends to it, whatever if_exists said
        self.if_exists = "append"

    def _spawn(self) -> None:
        """Start a writer and send it the header; its socket waits in ``starting`` (the
        answer is read by ``open`` or, after a restart, by the block path when it comes)."""
        head = {"path": self.options.path, "chunk": self.options.chunk,
                "if_exists": self.if_exists, "sensors": self.table.sensors,
                "rows": self.rows_per_message,
                "specs": [[s.name, s.dtype, [list(d) for d in s.labels], s.doc]
                          for s in self.specs], "attrs": self.attrs}
        self.proc, ours = spawn_helper("quatd.drivers.record.writer", head, self.queue_bytes)
        self.starting = ours

    def _reap(self) -> None:
        if self.proc is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=self.options.close_timeout_s)
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            self.proc = None

    def _lost_writer(self, why: str) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        code = self.proc.poll() if self.proc is not None else None
        if code is not None:
            self.proc = None
        throttled(log, self.counters, "writer_exits", "record %s: the writer stopped (%s, "
                  "exit %s); restarting in %g s", self.options.path, why, code,
                  self.options.restart_s)
        self._restart_at = time.monotonic() + self.options.restart_s

    # -- the block path -------------------------------------------------------------------

    def _restart(self) -> None:
        """No writer: look for the answer of one starting, or start one when it is time.
        Never waits (the block that called is dropped and counted meanwhile)."""
        if self.starting is not None:
            try:
                reply = self.starting.recv(1 << 16).decode() or "the writer exited"
            except BlockingIOError:
                return  # still importing: the next block looks again
            except OSError as exc:
                reply = str(exc)
            ours, self.starting = self.starting, None
            try:
                self._answered(ours, reply, reap=False)
            except RuntimeError as exc:
                throttled(log, self.counters, "start_errors", "%s", exc)
                self._restart_at = time.monotonic() + self.options.restart_s
            return
        if time.monotonic() < self._restart_at:
            return
        self._restart_at = time.monotonic() + self.options.restart_s
        if self.proc is not None and self.proc.poll() is None:
            return  # the old writer is still finishing
        self.proc = None
        try:
            self._spawn()
        except Exception as exc:
            throttled(log, self.counters, "start_errors", "record %s: %s",
                      self.options.path, exc)

    def send(self, block: Block) -> None:
        n = block.n
        if self.sock is None:
            self.count("dropped", n)
            self._restart()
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
            self.sock.send(self.message)
        except BlockingIOError:  # the writer is behind: drop, never wait
            self.count("dropped", m)
            return True
        except OSError as exc:
            self.count("dropped", left)
            self._lost_writer(exc.strerror or str(exc))
            return False
        self.counters["samples"] += m
        return True

    def close(self) -> None:
        if self.starting is not None:
            self.starting.close()  # a writer that never answered: its EOF
            self.starting = None
        if self.sock is not None:
            with contextlib.suppress(OSError):
                self.sock.shutdown(socket.SHUT_WR)  # the writer's EOF: write, consolidate
            self.sock.setblocking(True)
            self.sock.settimeout(self.options.close_timeout_s)
            with contextlib.suppress(OSError):
                self.sock.recv(16)  # it answers (or closes) when the store is complete
            self.sock.close()
            self.sock = None
        self._reap()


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
