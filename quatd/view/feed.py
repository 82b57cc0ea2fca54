"""What the live view shows, gathered off the daemon: its published blocks and its status.

A ``Feed`` subscribes (``quatd.client.Subscriber``, one socket per address, drained by one
thread) to the udp sinks of the daemon's configuration: a ``publish = "world"`` sink gives
the world-frame output (and the attitude when it carries it), a ``publish = "body"`` sink
the body-frame input, and any stage channel a sink carries (``dof``, ``residual``) is kept
too.  Each kind of row is kept by the first sink that delivers it (two sinks carrying the
attitude do not chart it twice).

For the strip charts it keeps the last ``window_s`` seconds decimated to ``points_per_s``:
a row is the first sample of each ``1 / points_per_s`` slot of the samples' own time ``t``
(s, the controller's clock: the same samples of the world and the body sink, whatever the
counters are, even when the source has none); the status band's row is every status bit of
the samples since the previous row OR-ed together, so a flagged sample between two rows is
not lost.  For the numbers: the latest sample as received.

Rows are numbered by the feed (``Trace``: an ``id`` that only grows), so a page asks for
"the rows after the last I have" whatever the daemon's counters do.  A stream that starts
over empties its traces (the ``epoch`` moves and a page drops what it holds):

* a new run of the daemon: the block number goes back while the sender's clock
  (``sent_ns``, its CLOCK_MONOTONIC) goes on (``restarts``);
* the samples' time goes back in a run (a controller that restarted its clock:
  ``counter_back``);
* a datagram sent before the latest one taken (block number and ``sent_ns`` both behind) is
  a late or duplicated one, skipped and counted (``late``), unless ``LATE_LIMIT`` come in a
  row: a sender whose clock is behind (a daemon started on another host) is a new run too.

"Now" for a chart is the latest sample's time plus how long ago its block was read
(``now_t``): when the stream stops, the traces slide away from the right edge.  The
daemon's status (latency, counters, pid) is read from its control socket once a second.
Nothing here can slow the daemon: a viewer that falls behind lets the socket drop
datagrams (the daemon counts none of it; the subscribers count their ``missed`` blocks).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Any

import numpy as np

from quatd.stream.status import Status
from quatd.stream.support import throttled

log = logging.getLogger("quatd.view")

#: seconds between the feed's reads of the sockets
DRAIN_S = 0.02
#: datagrams in a row sent before the latest one taken, after which they are a new sender
LATE_LIMIT = 16


class Trace:
    """A ring of decimated rows of one kind (``world``, ``body``, ``angles``, a stage's
    channel, the status band): each row's sample counter, time (s), values and id."""

    def __init__(self, width: int, size: int) -> None:
        self.width = width
        self.size = size
        self.ids = np.full(size, -1, dtype=np.int64)
        self.seq = np.full(size, -1, dtype=np.int64)
        self.t = np.full(size, np.nan)
        self.values = np.full((size, width), np.nan)
        self.n = 0  # rows written in all: the next row's id (the ring's position is n % size)
        self.epoch = 0  # moves when the ring is emptied for a stream that started over

    def add(self, seq: np.ndarray, t: np.ndarray, values: np.ndarray) -> None:
        m = len(seq)
        if m > self.size:  # more than the ring holds: only the newest fit
            seq, t, values = seq[-self.size:], t[-self.size:], values[-self.size:]
            self.n += m - self.size
            m = self.size
        at = (self.n + np.arange(m)) % self.size
        self.ids[at] = self.n + np.arange(m)
        self.seq[at] = seq
        self.t[at] = t
        self.values[at] = values
        self.n += m

    def reset(self) -> None:
        """Empty the ring (ids go on growing: none is given twice)."""
        self.ids[:] = -1
        self.epoch += 1

    def since(self, epoch: int, after: int) -> dict[str, Any]:
        """The rows after id ``after`` of ``epoch`` (all rows, if the page's epoch is an old
        one), oldest first, JSON-ready; ``last`` is the id to ask after next time."""
        if epoch != self.epoch:
            after = -1
        rows = np.flatnonzero(self.ids > after)
        rows = rows[np.argsort(self.ids[rows], kind="stable")]
        return {"epoch": self.epoch,
                "last": int(self.ids[rows[-1]]) if len(rows) else after,
                "seq": self.seq[rows].tolist(),
                "t": [round(x, 6) for x in self.t[rows].tolist()],
                "values": [_json(r) for r in np.round(self.values[rows], 6)]}


class _Stream:
    """One udp sink's datagrams as the feed follows them."""

    def __init__(self, section: dict[str, Any], sub: Any) -> None:
        self.address = str(section["address"])
        self.world = section.get("publish", "world") == "world"
        self.sub = sub
        self.last_block: int | None = None
        self.last_sent = 0
        self.last_t = -math.inf  # the latest sample's time, s
        self.late_run = 0
        self.slot = -math.inf  # the decimation slot of the latest row taken
        self.flag_acc = 0  # status bits since the latest row (the status band)
        self.latest: Any = None  # the latest block (its arrays view the datagram)
        self.read_at = 0.0  # time.monotonic() when it was taken
        self.owned: list[str] = []  # the traces this stream writes
        self.counts = {"restarts": 0, "counter_back": 0, "late": 0}


class Feed:
    """Subscribers to the daemon's udp sinks, decimated traces and the latest sample."""

    def __init__(self, sinks: list[dict[str, Any]], rate_hz: float, sensors: int,
                 control_socket: str, window_s: float = 10.0, points_per_s: int = 100
                 ) -> None:
        from quatd.client import Subscriber

        self.rate = rate_hz
        self.k = sensors
        self.control_socket = control_socket
        self.points_per_s = float(points_per_s)
        #: about one sample in this many is charted
        self.every = max(1, round(rate_hz / points_per_s))
        # a slot a row, the slots of one window and a few more (a slot's first sample may
        # land right at its start)
        self.size = int(window_s * min(points_per_s, rate_hz)) + 8
        self.traces: dict[str, Trace] = {}
        self.flags = Trace(1, self.size)
        self.owner: dict[str, _Stream] = {}
        self.status_counts = {b.name: 0 for b in Status if b.name}
        self.samples = 0
        self.blocks = 0
        self.last_restart = 0.0  # time.time() of the latest stream that started over
        self.control: dict[str, Any] = {}
        self.control_error = ""
        self.errors: dict[str, int] = {}
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.streams: list[_Stream] = []
        try:
            for sec in sinks:
                self.streams.append(_Stream(sec, Subscriber(sec["address"], timeout=0.2)))
        except OSError:
            self.close()
            raise
        # world sinks first: the world rows, the status band and the shared kinds are theirs
        self.streams.sort(key=lambda s: not s.world)
        for st in self.streams:
            kind = "world" if st.world else "body"
            if kind not in self.traces:
                self._own(kind, st, 3 * sensors)
                if st.world:
                    st.owned.append("flags")
        self.threads = [threading.Thread(target=self._receive, daemon=True, name="view-feed"),
                        threading.Thread(target=self._poll_control, daemon=True,
                                         name="view-control")]

    def _own(self, name: str, st: _Stream, width: int) -> Trace:
        tr = self.traces[name] = Trace(width, self.size)
        self.owner[name] = st
        st.owned.append(name)
        return tr

    def start(self) -> Feed:
        for t in self.threads:
            t.start()
        return self

    def close(self) -> None:
        self.stop.set()
        for t in getattr(self, "threads", []):
            if t.is_alive():
                t.join(2.0)
        for st in self.streams:
            st.sub.close()

    @property
    def missed(self) -> int:
        return sum(st.sub.missed for st in self.streams)

    def _receive(self) -> None:
        """Every ``DRAIN_S``, take what each subscriber's socket holds: a screen needs no
        more, and one wake-up for many datagrams costs a fraction of one each (the
        sockets' buffers hold seconds of them)."""
        while not self.stop.wait(DRAIN_S):
            for st in self.streams:
                while (msg := st.sub.recv(0.0)) is not None:
                    try:
                        self._take(msg, st)
                    except Exception as exc:  # a datagram unlike any seen must not end the view
                        throttled(log, self.errors, "errors", "udp sink %s: a block the view "
                                  "could not take (%s: %s), skipped", st.address,
                                  type(exc).__name__, exc)

    def _start_over(self, st: _Stream, why: str) -> None:
        """``st`` started over (``why``: a ``_Stream.counts`` key): its traces are emptied."""
        st.counts[why] += 1
        for name in st.owned:
            (self.flags if name == "flags" else self.traces[name]).reset()
        st.slot = -math.inf
        st.flag_acc = 0
        st.last_t = -math.inf
        self.last_restart = time.time()
        log.info("udp sink %s: %s; its charts start again", st.address,
                 "a new run of the daemon (block number back)" if why == "restarts"
                 else "the samples' time went back")

    def _take(self, msg: Any, st: _Stream) -> None:
        """One block: checked against the stream's last one (late, or a new run), counted,
        kept as the latest (its arrays are views of the datagram: nothing is copied or
        converted until a page asks) and, where its samples open new decimation slots,
        added to the traces."""
        n = len(msg.seq)
        if not n:
            return
        head = msg.header
        block, sent = int(head.get("block", 0)), int(head.get("sent_ns", 0))
        t = msg.t
        with self.lock:
            if st.last_block is not None and block <= st.last_block:
                if sent <= st.last_sent and st.late_run < LATE_LIMIT:
                    st.late_run += 1  # sent before the latest one taken: late or doubled
                    st.counts["late"] += 1
                    return
                self._start_over(st, "restarts")
            elif float(t[0]) < st.last_t:
                self._start_over(st, "counter_back")
            st.late_run = 0
            st.last_block, st.last_sent = block, sent
            t_last = float(t[-1])
            timed = math.isfinite(t_last)
            if timed:
                st.last_t = t_last
            st.latest = msg
            st.read_at = time.monotonic()
            world = self.owner.get("world") is st
            if world:
                self.samples += n
                self.blocks += 1
                status = msg.status
                if status.any():  # most blocks are clean: one test, no per-bit counting
                    for b in Status:
                        if b.name:
                            self.status_counts[b.name] += int(np.count_nonzero(status & b))
            # cheap: no array work for a block that opens no new slot
            if timed and not math.floor(t_last * self.points_per_s) > st.slot:
                if world and msg.status.any():
                    st.flag_acc |= int(np.bitwise_or.reduce(msg.status))
                return
            self._decimate(msg, st, world)

    def _decimate(self, msg: Any, st: _Stream, world: bool) -> None:
        n = len(msg.seq)
        tt = np.asarray(msg.t, dtype=np.float64)
        slots = np.floor(tt * self.points_per_s)
        slots[~np.isfinite(slots)] = -math.inf
        before = np.maximum.accumulate(np.concatenate(([st.slot], slots[:-1])))
        pick = np.flatnonzero(slots > before)
        if not len(pick):
            return
        st.slot = float(slots[pick[-1]])
        seq, at = np.asarray(msg.seq)[pick], tt[pick]
        kind = "world" if st.world else "body"
        if self.owner.get(kind) is st:
            self.traces[kind].add(seq, at,
                                  np.asarray(msg.data, dtype=np.float64).reshape(n, -1)[pick])
        extra = dict(msg.channels)
        if msg.angles is not None:
            extra["angles"] = msg.angles
        for name, arr in extra.items():
            a = np.asarray(arr).reshape(n, -1)
            tr = self.traces.get(name)
            if tr is None:
                tr = self._own(name, st, a.shape[1])
            if self.owner[name] is st:
                tr.add(seq, at, a[pick].astype(np.float64))
        if world:
            # each row: the bits of the samples since the previous row, up to its own
            status = np.asarray(msg.status)
            flags = np.bitwise_or.reduceat(status[:pick[-1] + 1],
                                           np.concatenate(([0], pick[:-1] + 1)))
            flags = flags.astype(np.int64)
            flags[0] |= st.flag_acc
            tail = status[pick[-1] + 1:]
            st.flag_acc = int(np.bitwise_or.reduce(tail)) if len(tail) else 0
            self.flags.add(seq, at, flags[:, None].astype(np.float64))

    def _latest(self) -> dict[str, Any]:
        """The world sink's latest sample (seq, t, status, attitude, channels) and the body
        sink's beside it, with its own counter (JSON-ready)."""
        out: dict[str, Any] = {}
        w = self.owner["world"].latest if "world" in self.owner else None
        b = self.owner["body"].latest if "body" in self.owner else None
        if w is not None:
            n = len(w.seq)
            out.update(seq=int(w.seq[-1]), t=_json(np.asarray(w.t[-1:], dtype=np.float64))[0],
                       status=int(w.status[-1]),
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

        first = True
        while not self.stop.wait(0.0 if first else 1.0):  # at once, then once a second
            first = False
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
                                "uptime_s": snap.get("uptime_s", 0.0),
                                "pid": snap.get("pid")}
                self.control_error = ""

    def update(self, after: dict[str, tuple[int, int]] | None) -> dict[str, Any]:
        """What a page shows next: every trace's rows after the ``(epoch, id)`` in ``after``
        (the last the page has: none for a kind it lacks; ``None``: no rows at all), with
        the time of "now" on that trace's clock; the latest sample, the status counts, how
        the streams went, the daemon's status."""
        with self.lock:
            now = time.monotonic()
            traces = {}
            for name, tr in [*self.traces.items(), ("flags", self.flags)]:
                epoch, last = (tr.epoch, tr.n) if after is None else after.get(name, (-1, -1))
                doc = tr.since(epoch, last)
                st = self.owner[name] if name != "flags" else self.owner.get("world")
                live = st is not None and st.latest is not None
                doc["now_t"] = st.last_t + (now - st.read_at) if live else None
                doc["age_s"] = round(now - st.read_at, 3) if live else None
                traces[name] = doc
            flags = traces.pop("flags")
            flags["values"] = [int(v[0] or 0) for v in flags["values"]]
            counts = {key: sum(st.counts[key] for st in self.streams)
                      for key in ("restarts", "counter_back", "late")}
            return {"traces": traces, "flags": flags,
                    "latest": self._latest(),
                    "status_counts": dict(self.status_counts),
                    "samples": self.samples, "blocks": self.blocks, "missed": self.missed,
                    "streams": dict(counts, last_restart=self.last_restart,
                                    errors=self.errors.get("errors", 0)),
                    "control": dict(self.control), "control_error": self.control_error}


def _json(row: np.ndarray) -> list[float | None]:
    return [x if math.isfinite(x) else None for x in row.tolist()]
