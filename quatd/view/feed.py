"""What the live view shows, gathered off the daemon: its published blocks and its status.

A ``Feed`` subscribes (``quatd.client.Subscriber``, one thread per address) to the udp sinks of
the daemon's configuration: a ``publish = "world"`` sink gives the world-frame output (and
the attitude when it carries it), a ``publish = "body"`` sink the body-frame input, and any
stage channel a sink carries (``dof``, ``residual``) is kept too.  For the strip charts it
keeps the last ``window_s`` seconds decimated to ``points_per_s`` (every D-th sample by its
counter: what a screen shows, not what the daemon computed); for the numbers, the latest
sample as received.  The daemon's status (latency, counters) is read from its control
socket once a second.  Nothing here can slow the daemon: a viewer that falls behind lets
the socket drop datagrams (the daemon counts none of it; the subscribers count their
``missed`` blocks).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from quatd.stream.status import Status

#: seconds between the feed's reads of the sockets
DRAIN_S = 0.02


@dataclass
class Trace:
    """A ring of decimated samples of one kind (``world``, ``body``, ``angles``, ``dof``)."""

    width: int
    size: int

    def __post_init__(self) -> None:
        self.seq = np.full(self.size, -1, dtype=np.int64)
        self.values = np.full((self.size, self.width), np.nan)
        self.n = 0  # rows written in all (the ring's position is n % size)

    def add(self, seq: np.ndarray, values: np.ndarray) -> None:
        at = (self.n + np.arange(len(seq))) % self.size
        self.seq[at] = seq
        self.values[at] = values
        self.n += len(seq)

    def since(self, after: int) -> tuple[list[int], list[list[float | None]]]:
        """The rows with a counter above ``after``, oldest first (JSON-ready)."""
        rows = np.flatnonzero(self.seq > after)
        rows = rows[np.argsort(self.seq[rows], kind="stable")]
        vals = np.round(self.values[rows], 6)
        return self.seq[rows].tolist(), [_json(r) for r in vals]


class Feed:
    """Subscribers to the daemon's udp sinks, decimated traces and the latest sample."""

    def __init__(self, sinks: list[dict[str, Any]], rate_hz: float, sensors: int,
                 control_socket: str, window_s: float = 10.0, points_per_s: int = 100
                 ) -> None:
        from quatd.client import Subscriber

        self.rate = rate_hz
        self.k = sensors
        self.control_socket = control_socket
        self.every = max(1, round(rate_hz / points_per_s))
        size = int(window_s * rate_hz / self.every) + 1
        self.traces = {"world": Trace(3 * sensors, size), "body": Trace(3 * sensors, size),
                       "angles": Trace(3, size)}
        self.flags = Trace(1, size)
        #: the latest block of the world sink(s) and of the body sink(s)
        self.latest_world: Any = None
        self.latest_body: Any = None
        self.status_counts = {b.name: 0 for b in Status if b.name}
        self.samples = 0
        self.blocks = 0
        self.control: dict[str, Any] = {}
        self.control_error = ""
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.subs = []
        try:
            for sec in sinks:
                self.subs.append((sec, Subscriber(sec["address"], timeout=0.2)))
        except OSError:
            self.close()
            raise
        self.threads = [threading.Thread(target=self._receive, daemon=True, name="view-feed"),
                        threading.Thread(target=self._poll_control, daemon=True,
                                         name="view-control")]

    def start(self) -> Feed:
        for t in self.threads:
            t.start()
        return self

    def close(self) -> None:
        self.stop.set()
        for t in getattr(self, "threads", []):
            if t.is_alive():
                t.join(2.0)
        for _, sub in self.subs:
            sub.close()

    @property
    def missed(self) -> int:
        return sum(sub.missed for _, sub in self.subs)

    def _receive(self) -> None:
        """Every ``DRAIN_S``, take what each subscriber's socket holds: a screen needs no
        more, and one wake-up for many datagrams costs a fraction of one each (the
        sockets' buffers hold seconds of them)."""
        subs = [(sec.get("publish", "world") == "world", sub) for sec, sub in self.subs]
        while not self.stop.wait(DRAIN_S):
            for world, sub in subs:
                while (msg := sub.recv(0.0)) is not None:
                    self._take(msg, world)

    def _take(self, msg: Any, world: bool) -> None:
        """One block: counted, kept as the latest (its arrays are views of the datagram:
        nothing is copied or converted until a page asks), and, when one of its samples
        falls on the decimation grid, added to the traces."""
        seq = msg.seq
        n = len(seq)
        if not n:
            return
        first, last, every = int(seq[0]), int(seq[-1]), self.every
        on_grid = -(-first // every) * every <= last  # cheap: no array work off the grid
        with self.lock:
            if world:
                self.latest_world = msg
                self.samples += n
                self.blocks += 1
                st = msg.status
                if st.any():  # most blocks are clean: one test, no per-bit counting
                    for b in Status:
                        if b.name:
                            self.status_counts[b.name] += int(np.count_nonzero(st & b))
            else:
                self.latest_body = msg
            if not on_grid:
                return
            pick = np.flatnonzero(np.asarray(seq) % every == 0)
            at = np.asarray(seq)[pick]
            self.traces["world" if world else "body"].add(
                at, np.asarray(msg.data, dtype=np.float64).reshape(n, -1)[pick])
            if msg.angles is not None:
                self.traces["angles"].add(at, np.asarray(msg.angles)[pick])
            for name, arr in msg.channels.items():
                a = np.asarray(arr, dtype=np.float64).reshape(n, -1)
                if name not in self.traces:
                    self.traces[name] = Trace(a.shape[1], self.traces["world"].size)
                self.traces[name].add(at, a[pick])
            if world:
                self.flags.add(at, np.asarray(msg.status)[pick, None].astype(np.float64))

    def _latest(self) -> dict[str, Any]:
        """The world sink's latest sample (seq, t, status, attitude, channels) and the body
        sink's beside it, with its own counter (JSON-ready)."""
        out: dict[str, Any] = {}
        w, b = self.latest_world, self.latest_body
        if w is not None:
            n = len(w.seq)
            out.update(seq=int(w.seq[-1]), t=float(w.t[-1]), status=int(w.status[-1]),
                       world=_json(np.asarray(w.data[-1], dtype=np.float64).reshape(-1)))
            if w.angles is not None:
                out["angles"] = _json(np.asarray(w.angles[-1], dtype=np.float64))
            for name, arr in w.channels.items():
                out[name] = _json(np.asarray(arr, dtype=np.float64).reshape(n, -1)[-1])
        if b is not None:
            out.update(body_seq=int(b.seq[-1]),
                       body=_json(np.asarray(b.data[-1], dtype=np.float64).reshape(-1)))
        return out

    def _poll_control(self) -> None:
        from quatd.service.control import query

        while not self.stop.wait(0 if not self.control else 1.0):
            try:
                snap = query(self.control_socket, timeout=1.0)
            except (OSError, ValueError) as exc:
                self.control_error = f"{self.control_socket}: {exc}"
                continue
            with self.lock:
                self.control = {"latency_us": snap.get("latency_us", {}),
                                "latency_bins_us": snap.get("latency_bins_us", []),
                                "block_time_us": snap.get("block_time_us", {}),
                                "counters": snap.get("counters", {}),
                                "uptime_s": snap.get("uptime_s", 0.0)}
                self.control_error = ""

    def update(self, after: dict[str, int]) -> dict[str, Any]:
        """What a page shows next: every trace's rows after the counters in ``after`` (the
        page's last ones), the latest sample, the status counts, the daemon's status."""
        with self.lock:
            traces = {name: dict(zip(("seq", "values"), tr.since(after.get(name, -1)),
                                     strict=True))
                      for name, tr in self.traces.items()}
            flags = self.flags.since(after.get("flags", -1))
            return {"traces": traces, "flags": {"seq": flags[0],
                                                "values": [int(v[0] or 0) for v in flags[1]]},
                    "latest": self._latest(),
                    "status_counts": dict(self.status_counts),
                    "samples": self.samples, "blocks": self.blocks, "missed": self.missed,
                    "control": dict(self.control), "control_error": self.control_error}


def _json(row: np.ndarray) -> list[float | None]:
    return [x if math.isfinite(x) else None for x in row.tolist()]
