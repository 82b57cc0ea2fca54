"""The daemon way: Rattlesnake's control channels read from a running ``quatd run``.

In this lab the table's own controller or DAQ speaks CAN / Modbus / UDP to quatd, and
quatd's ``udp`` sink publishes the world-frame block stream (``world``, and the rigid-body
stage's ``lever`` when ``write = "lever"``) to the address ``[daemon] listen`` names.
``wrap(Backend, config)`` returns a subclass of a Rattlesnake acquisition backend (the one
that reads the drive feedback and any other channel) whose frames get their accelerometer
rows from that stream:

* frames are assembled by sample number: the first sample quatd publishes after the
  hardware starts is the frame's first (the table's sample counter, ``seq``, and the
  acquisition share the sample clock); each frame takes the next ``N`` samples in order;
* a sample that never comes (a gap in ``seq``; the frame's tail still missing ``late_s``
  after quatd's last datagram) is NaN with ``GAP_BEFORE`` set, a duplicate (or a sample
  that comes after its frame was delivered) is dropped; both are counted
  (``DaemonReader.counters``), never silently;
* each sample's ``quatd.Status`` word goes to the ``status`` channel when configured, and
  flagged samples are counted and logged (throttled);
* no data for ``timeout_s`` while a frame waits raises an error naming the address and the
  sample awaited: Rattlesnake logs it (its log and its error dialog) and stops acquiring,
  rather than hanging.

``record`` (optional, in the integration's file as ``[daemon] record = "x.npz"``) keeps
what was delivered (seq, status, the rows written), written at every stop, for the tests.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import quatd
from quatd.client import Subscriber

from quatd_rattlesnake.config import WayConfig, find_rows

log = logging.getLogger("quatd_rattlesnake")


class DaemonError(RuntimeError):
    """quatd's stream failed a frame (stopped, or never started)."""


class DaemonReader:
    """Takes world-frame samples from quatd's block stream, frame by frame, by seq."""

    def __init__(self, config: WayConfig, channels: list[Any],
                 record: str | None = None) -> None:
        self.config = config
        self.k = config.table.sensors
        refs = [r for s in config.sensors for r in s]
        rows = find_rows(refs, channels)
        self.rows = np.array([r for r, _ in rows], dtype=np.int64)
        self.signs = np.array([s for _, s in rows])
        self.status_row = (find_rows([config.status], channels)[0][0]
                           if config.status is not None else None)
        self.channel = "lever" if config.write == "lever" else "world"
        self.sub = Subscriber(config.listen, timeout=config.timeout_s)
        self.next_seq: int | None = None
        self.buf_seq = np.zeros(0, dtype=np.int64)
        self.buf_val = np.zeros((0, self.k, 3))
        self.buf_st = np.zeros(0, dtype=np.uint16)
        self.counters = {"received": 0, "delivered": 0, "lost": 0, "duplicated": 0,
                         "flagged": 0, "blocks_missed": 0, "frames": 0}
        self._log_at = 1
        self.record_path = record
        self.rec: dict[str, list[np.ndarray]] = {"seq": [], "status": [], "rows": []}

    def start(self) -> None:
        """A new run: what is queued is from before it (dropped); the next sample quatd
        publishes starts the first frame."""
        while self.sub.recv(timeout=0) is not None:
            pass
        self.next_seq = None
        self.buf_seq = self.buf_seq[:0]
        self.buf_val = self.buf_val[:0]
        self.buf_st = self.buf_st[:0]

    def _take(self, timeout: float) -> bool:
        msg = self.sub.recv(timeout=max(0.0, timeout))
        if msg is None:
            return False
        if self.channel == "lever":
            vals = msg.channels.get("lever")
            if vals is None:
                raise DaemonError(f"quatd's stream at {self.config.listen} carries no 'lever' "
                                  "channel: give its udp sink channels = [\"lever\"] (and "
                                  "[rigid_body] enabled), or write = \"world\"")
        else:
            vals = msg.data
        self.counters["received"] += msg.n
        self.counters["blocks_missed"] += msg.missed_before
        self.buf_seq = np.concatenate((self.buf_seq, np.asarray(msg.seq, dtype=np.int64)))
        self.buf_val = np.concatenate((self.buf_val, np.asarray(vals, dtype=float)))
        self.buf_st = np.concatenate((self.buf_st, np.asarray(msg.status, dtype=np.uint16)))
        return True

    def frame(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The next ``n`` samples by seq: (seq (n,), values (n, K, 3), status (n,)).

        Waits for the frame's last sample; once some of the frame has come, samples still
        missing ``late_s`` after the last datagram are lost; none at all within
        ``timeout_s`` is an error."""
        start = last = time.monotonic()
        cfg = self.config
        while True:
            if self.next_seq is None and self.buf_seq.size:
                self.next_seq = int(self.buf_seq[0])
            some = False
            if self.next_seq is not None:
                old = self.buf_seq < self.next_seq   # delivered already: duplicates, late
                if old.any():
                    self.counters["duplicated"] += int(old.sum())
                    keep = ~old
                    self.buf_seq, self.buf_val, self.buf_st = (
                        self.buf_seq[keep], self.buf_val[keep], self.buf_st[keep])
                end = self.next_seq + n
                if self.buf_seq.size and self.buf_seq.max() >= end - 1:
                    break
                some = bool(np.any(self.buf_seq < end))
            now = time.monotonic()
            if some and now - last > cfg.late_s:
                break
            if not some and now - start > cfg.timeout_s:
                awaited = "its first sample" if self.next_seq is None else (
                    f"samples {self.next_seq}..{self.next_seq + n - 1}")
                raise DaemonError(
                    f"quatd-rattlesnake: no data from quatd at {cfg.listen} for "
                    f"{cfg.timeout_s:g} s while waiting for {awaited}: is `quatd run` "
                    "running, and does its udp sink send there?")
            wait = (cfg.late_s - (now - last)) if some else (cfg.timeout_s - (now - start))
            if self._take(min(wait, 0.1)):
                last = time.monotonic()
        seq = np.arange(self.next_seq, end, dtype=np.int64)
        vals = np.full((n, self.k, 3), np.nan)
        st = np.zeros(n, dtype=np.uint16)
        inframe = self.buf_seq < end
        idx = self.buf_seq[inframe] - self.next_seq
        uniq, first = np.unique(idx, return_index=True)
        self.counters["duplicated"] += int(idx.size - uniq.size)
        vals[uniq] = self.buf_val[inframe][first]
        st[uniq] = self.buf_st[inframe][first]
        missing = np.setdiff1d(np.arange(n), uniq)
        if missing.size:
            self.counters["lost"] += int(missing.size)
            st[missing] |= np.uint16(quatd.Status.GAP_BEFORE)
        keep = ~inframe
        self.buf_seq, self.buf_val, self.buf_st = (self.buf_seq[keep], self.buf_val[keep],
                                                   self.buf_st[keep])
        self.next_seq = end
        self.counters["delivered"] += n - int(missing.size)
        self.counters["frames"] += 1
        bad = int(np.count_nonzero(st))
        if bad:
            self.counters["flagged"] += bad
            if self.counters["flagged"] >= self._log_at:
                self._log_at *= 2
                bits = int(np.bitwise_or.reduce(st))
                log.warning("quatd: %d flagged samples so far (%s); %d lost, %d duplicated",
                            self.counters["flagged"],
                            ", ".join(b.name for b in quatd.Status if bits & int(b)),
                            self.counters["lost"], self.counters["duplicated"])
        return seq, vals, st

    def apply(self, frame: np.ndarray) -> np.ndarray:
        """``frame`` (channels × N) with its accelerometer rows from quatd, in place."""
        n = frame.shape[-1]
        if n == 0:
            return frame
        seq, vals, st = self.frame(n)
        frame[self.rows] = vals.reshape(n, -1).T * self.signs[:, None]
        if self.status_row is not None:
            frame[self.status_row] = st
        if self.record_path:
            self.rec["seq"].append(seq)
            self.rec["status"].append(st)
            self.rec["rows"].append(frame[self.rows].T.copy())
        return frame

    def save(self) -> None:
        if not self.record_path:
            return
        out = {k: np.concatenate(v) if v else np.zeros(0) for k, v in self.rec.items()}
        tmp = self.record_path + ".tmp.npz"
        np.savez(tmp, **out)
        Path(tmp).replace(self.record_path)
        Path(self.record_path).with_suffix(".json").write_text(json.dumps(self.counters))

    def close(self) -> None:
        self.save()
        self.sub.close()


def wrap(backend: type, config: WayConfig, record: str | None = None) -> type:
    """A subclass of the Rattlesnake acquisition ``backend`` whose accelerometer rows come
    from ``quatd run`` (the module doc)."""

    class QuatdDaemon(backend):  # type: ignore[misc,valid-type]
        quatd_config = config

        def set_up_data_acquisition_parameters_and_channels(self, test_data: Any,
                                                            channel_data: list) -> None:
            super().set_up_data_acquisition_parameters_and_channels(test_data, channel_data)
            self.quatd = DaemonReader(self.quatd_config, list(channel_data), record)

        def start(self) -> None:
            self.quatd.start()
            super().start()

        def read(self) -> np.ndarray:
            return self.quatd.apply(np.asarray(super().read(), dtype=float))

        def read_remaining(self) -> np.ndarray:
            return np.asarray(super().read_remaining(), dtype=float)

        def stop(self) -> None:
            super().stop()
            self.quatd.save()

        def close(self) -> None:
            super().close()
            self.quatd.close()

    QuatdDaemon.__name__ = f"QuatdDaemon{backend.__name__}"
    QuatdDaemon.__qualname__ = QuatdDaemon.__name__
    return QuatdDaemon
