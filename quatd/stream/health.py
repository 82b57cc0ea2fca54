"""The live convention check: ``quatd doctor``'s two checks, run continuously beside the
block path, raising ``CONVENTION_SUSPECT`` while the configured convention does not explain
the data.

Enabled by ``[convention_check] enabled = true``; it runs after the corrector (and the
rigid-body stage), so it sees the angles as the corrector used them: (roll, pitch, yaw)
radians after ``angle_permutation`` / ``angle_signs``.  On the block path it only averages
the block's readings and angles into a preallocated message (one compiled call; ``rate_hz``
rows a second: each the box-car mean of the *valid* samples of its ``step``, a sample being
valid when its status has none of ``_UNUSABLE`` and its values are finite, so a NaN never
poisons an average; a box with fewer than half its samples valid is sent as NaN, which the
worker bridges) and, a few times a second, hands a full message to a Unix
``SOCK_SEQPACKET`` socket without blocking (full: dropped and counted).  The check itself
runs in a process of its own (``quatd.stream.health_worker``), at a low priority off the
daemon's CPU, over the last ``window_s``: it ranks every convention
(``quatd.identify_convention``) and fails when the configured one is told apart from the
best.  It answers after every check; ``raise_after`` failing checks in a row set the bit on
every sample published from then on, ``clear_after`` decisive passing ones clear it
(hysteresis).  A window that cannot decide (filling, a table turning less than
``min_motion_deg``, more than 2 % of the window invalid, the configured convention among
several the window cannot tell apart) keeps the verdict as it is: a still table never
raises it, and a convention shown wrong is not cleared by windows that cannot tell.

The verdict is the daemon's: a worker that dies (killed, out of memory) is started again by
a thread of its own (``quatd.stream.support.Relauncher``: never from the block path, after
1 s, doubling to 30 s while it keeps dying before it answers), and it starts from the
verdict held; meanwhile the bit stays as it was.  While no check decides, ``no_verdict`` is
1, ``state`` and ``reason`` say why, and the log says so once when it starts (a warning
when the cause is the data, not a still table).

Counted (``quatd status``, Prometheus): ``checks``, ``fails``, ``undecided`` (checks that
could not tell the configured convention apart from others), ``raised``, ``suspect`` (1
while raised), ``no_verdict`` (1 while no check decides: filling, still, invalid input, no
check applies, undecided, the worker restarting or silent), ``suspect_samples``, ``misfit``
(the configured convention's misfit over the best's: gravity leakage for DC sensors,
angular-acceleration disagreement for positioned ones, both when both apply),
``convention_health`` (its inverse: 1 when the configured convention explains the window as
well as any, towards 0 as it leaks), ``separation``, ``dropped``, ``worker_exits``, and per
sensor ``sensor_K_misalignment_deg`` (its mounting found from the window with the
configured convention, against its configured one: a sensor turned or flipped on the
table; -1 when the window cannot determine it); in ``quatd status`` also ``state``
(``ok``, ``suspect``, ``filling``, ``still``, ``invalid``, ``no-check``, ``undecided``,
``restarting``, ``silent``), ``reason`` and ``best``.
"""

from __future__ import annotations

import json
import logging
import socket
import time

import numba as nb
import numpy as np

from quatd.rotation.conventions import canonical_order
from quatd.stream.block import Block
from quatd.stream.config import ConventionCheckConfig, TableConfig
from quatd.stream.plugins import Stage
from quatd.stream.status import Status
from quatd.stream.support import Backoff, HelperProcess, Relauncher, spawn_helper, throttled

log = logging.getLogger("quatd.convention")

SUSPECT = int(Status.CONVENTION_SUSPECT)
#: samples whose readings or attitude are not their own: left out of the averages
_UNUSABLE = int(Status.INVALID_INPUT | Status.STALE | Status.HELD | Status.PASSTHROUGH
                | Status.MISSING_SENSOR)
#: seconds of decimated rows per message to the worker
MESSAGE_S = 0.125
#: seconds before a worker that died is started again, doubling up to ``RESTART_MAX_S``
#: while it keeps dying before it answers
RESTART_S = 1.0
RESTART_MAX_S = 30.0
#: the answer's second byte when the window decided (``health_worker.ANSWER_CODES``)
DECIDED = b"d"
#: the codes of a window that gave no verdict and how the log says it when no check has
#: decided for a whole window: still (info), cannot decide (warning); filling is not said
_SAID = {b"s": logging.INFO, b"x": logging.WARNING}


@nb.njit(cache=True, nogil=True)
def decimate(accel, angles, status, start, n, step, sums, state, message, flag, unusable,
             least):
    """Box-car means of the valid rows of each ``step`` rows (K·3 readings then 3 angles)
    into ``message`` rows, from row ``start`` of the block's ``n``: a row is valid when its
    status has none of ``unusable`` and its readings and angles are finite; a box with
    fewer than ``least`` valid rows gives a row of NaN.  ORs ``flag`` into the rows'
    status.  ``state`` = [rows in this box, message rows filled, valid rows in this box].
    Stops when the message is full, returning the row to go on from (the caller sends it,
    then calls again from there: the next message's rows never overwrite it); 0 when
    every row is taken."""  # pragma: no cover - compiled
    k = accel.shape[1]
    width = 3 * k + 3
    for r in range(start, n):
        if flag:
            status[r] |= flag
        ok = (status[r] & unusable) == 0
        if ok:
            for m in range(k):
                for c in range(3):
                    if not np.isfinite(accel[r, m, c]):
                        ok = False
            for c in range(3):
                if not np.isfinite(angles[r, c]):
                    ok = False
        if ok:
            for m in range(k):
                for c in range(3):
                    sums[3 * m + c] += accel[r, m, c]
            for c in range(3):
                sums[3 * k + c] += angles[r, c]
            state[2] += 1
        state[0] += 1
        if state[0] == step:
            row = state[1]
            valid = state[2]
            for j in range(width):
                message[row, j] = sums[j] / valid if valid >= least else np.nan
                sums[j] = 0.0
            state[0] = 0
            state[2] = 0
            state[1] += 1
            if state[1] == message.shape[0]:
                state[1] = 0
                return r + 1
    return 0


class ConventionCheck(Stage):
    """See the module doc."""

    Config = ConventionCheckConfig

    def __init__(self, options: ConventionCheckConfig, table: TableConfig,
                 channels: object = None) -> None:
        super().__init__(options, table)
        k = table.sensors
        self.step = max(1, round(table.sample_rate_hz / options.rate_hz))
        #: the fewest valid samples an average is made of (half its box)
        self.least = max(1, (self.step + 1) // 2)
        self.rate = table.sample_rate_hz / self.step
        self.message = np.zeros((max(8, round(self.rate * MESSAGE_S)), 3 * k + 3))
        self.sums = np.zeros(3 * k + 3)
        #: the queue to the worker holds a whole window of messages (each with the
        #: kernel's per-packet cost), so a worker still starting (its imports take seconds
        #: on a busy machine) finds the rows sent meanwhile instead of a gap
        self.queue_bytes = int(options.window_s / MESSAGE_S + 1) * (self.message.nbytes + 1024)
        self.state = np.zeros(3, dtype=np.int64)
        self.flag = 0
        self.sock: socket.socket | None = None
        self.proc: HelperProcess | None = None
        self.helper: Relauncher | None = None
        self._inbox = bytearray(1 << 16)  # the worker's answers are read into it
        self._inview = memoryview(self._inbox)
        #: when the last answer came, and whether this worker has answered yet
        self._answer_at = 0.0
        self._answered = False
        #: silent: no answer for this long (s) while a worker runs (its start-up, imports
        #: and first check included, takes a few seconds on a busy machine)
        self.silent_s = max(10.0, 4 * options.interval_s)
        #: no check has decided since (monotonic s; 0: one did), said in the log once it
        #: has lasted ``blind_s``
        self._blind_at = 0.0
        self._blind_said = False
        self.blind_s = options.window_s
        #: the counts of the workers before this one (a restarted worker counts from 0)
        self._base = {"checks": 0, "fails": 0, "undecided": 0}
        self.head = {
            "sensors": k, "rate_hz": self.rate, "units": table.units,
            "order": canonical_order(table.order),
            "positions": [list(p) for p in table.position],
            "mount": (None if table.mount_quaternions() is None
                      else table.mount_quaternions().tolist()),
            "rows": self.message.shape[0], **options.model_dump()}
        for key in ("checks", "fails", "undecided", "raised", "suspect", "suspect_samples",
                    "dropped", "worker_exits", "start_errors"):
            self.counters[key] = 0
        self.counters |= {"no_verdict": 1, "misfit": 0.0, "convention_health": 1.0,
                          "separation": 0.0, "state": "filling", "reason": "", "best": ""}

    def warm(self, block: Block) -> None:
        n, block.n = block.n, 0
        try:
            decimate(block.accel, block.angles, block.status, 0, 0, self.step, self.sums,
                     self.state, self.message, 0, _UNUSABLE, self.least)
        finally:
            block.n = n

    def open(self) -> None:
        self.helper = Relauncher("restart-check", self._spawn,
                                 Backoff(RESTART_S, RESTART_MAX_S), self._start_failed)
        self.proc, self.sock = self.helper.first()
        self._answered = False
        self._answer_at = time.monotonic()

    def _spawn(self) -> tuple[HelperProcess, socket.socket]:
        """A worker, told the verdict held (the restart thread's, or ``open``'s)."""
        return spawn_helper("quatd.stream.health_worker",
                            {**self.head, "suspect": bool(self.flag)}, self.queue_bytes,
                            self.options.nice)

    def _start_failed(self, exc: Exception, delay: float) -> None:
        throttled(log, self._counters, "start_errors", "convention check: cannot start the "
                  "worker (%s); trying again in %g s", exc, delay)

    def process(self, block: Block) -> None:
        n = block.n
        flag = self.flag  # the verdict of the block's start, for all of it (an answer
        if flag:  # read at a message sent mid-block applies from the next block)
            self._counters["suspect_samples"] += n
        r = 0
        while True:  # a message filled within the block: sent before the next one is made
            r = decimate(block.accel, block.angles, block.status, r, n, self.step, self.sums,
                         self.state, self.message, flag, _UNUSABLE, self.least)
            if not r:
                return
            self._send()

    def _send(self) -> None:
        """A full message to the worker, and its answers since the last one."""
        if self.sock is None:
            got = self.helper.take() if self.helper is not None else None
            if got is None:  # restarting (off the block path): this message is lost
                self._counters["dropped"] += 1
                return
            self.proc, self.sock = got
            self._answered = False
            self._answer_at = time.monotonic()
        try:
            self.sock.send(self.message.data)
        except BlockingIOError:
            self._counters["dropped"] += 1
        except OSError as exc:
            self._lost(exc.strerror or str(exc))
            return
        while self.sock is not None:
            try:  # into a buffer made once: most sends find no answer waiting
                got = self.sock.recv_into(self._inbox)
            except BlockingIOError:
                break
            except OSError as exc:
                self._lost(exc.strerror or str(exc))
                break
            if not got:
                self._lost("it closed its socket")
                break
            self._answer(bytes(self._inview[:got]))

    def _answer(self, said: bytes) -> None:
        """An answer: its first byte is the verdict (``1``: suspect), its second whether
        the window decided, read here; the JSON after them is parsed when the counters are
        read (``quatd status``), not on the block path, except when the verdict or the
        reason there is no verdict changes (logged, with the reason)."""
        now = said[:1] == b"1"
        code = said[1:2]
        was = bool(self.flag)
        self.flag = SUSPECT if now else 0
        self._said = said
        self._answer_at = time.monotonic()
        c = self._counters
        c["suspect"] = int(now)
        c["no_verdict"] = int(code != DECIDED)
        if not self._answered:
            self._answered = True
            self.helper.succeeded()  # it works: a later restart comes after the least delay
        blind_long = bool(self._blind_at) and not self._blind_said and (
            self._answer_at - self._blind_at >= self.blind_s)
        if code == DECIDED:
            self._blind_at = 0.0
        elif code in _SAID and not self._blind_at:
            self._blind_at = self._answer_at
        back = code == DECIDED and self._blind_said
        if now == was and not back and not blind_long:
            return  # the usual answer: nothing parsed, nothing said
        reason = json.loads(said[2:]).get("reason", "")
        if now != was:
            if now:
                c["raised"] += 1
                log.warning("convention check: CONVENTION_SUSPECT raised: %s", reason)
            else:
                log.info("convention check: cleared (%s)", reason)
        elif back:
            log.info("convention check: deciding again (%s)", reason)
        if back:
            self._blind_said = False
        elif blind_long and code != DECIDED:
            # no verdict for a whole window: said once, until a check decides again
            self._blind_said = True
            log.log(_SAID.get(code, logging.INFO), "convention check: no check has decided "
                    "for %.0f s: %s", self._answer_at - self._blind_at, reason)

    @property
    def counters(self) -> dict:
        """The counters, with the worker's latest answer parsed in (see ``_answer``)."""
        said, self._said = self._said, b""
        c = self._counters
        if said:
            self._take(json.loads(said[2:]))
        if self.sock is not None and time.monotonic() - self._answer_at > self.silent_s:
            c["no_verdict"] = 1
            c["state"] = "silent"
            c["reason"] = (f"no verdict: no answer from the worker for "
                           f"{time.monotonic() - self._answer_at:.0f} s; CONVENTION_SUSPECT "
                           f"stays {'set' if self.flag else 'clear'}")
        return c

    @counters.setter
    def counters(self, value: dict) -> None:
        self._counters = value
        self._said = b""

    def _take(self, a: dict) -> None:
        """A worker's answer into the counters (its counts on top of earlier workers')."""
        c = self._counters
        c.update({k: a[k] for k in ("misfit", "convention_health", "separation", "state",
                                    "reason", "best") if k in a})
        c.update({k: self._base[k] + a.get(k, 0) for k in self._base})
        c.update({k: v for k, v in a.items() if k.startswith("sensor_")})

    def _lost(self, why: str) -> None:
        """The worker is gone: the restart thread starts another; the verdict stays."""
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        said, self._said = self._said, b""
        if said:  # its last counts, before they are gone with it
            self._take(json.loads(said[2:]))
        c = self._counters
        self._base = {k: c[k] for k in self._base}
        delay = self.helper.lost(self.proc)
        self.proc = None
        kept = "set" if self.flag else "clear"
        c["no_verdict"] = 1
        c["state"] = "restarting"
        c["reason"] = (f"no verdict: the worker stopped ({why}); restarting in {delay:g} s; "
                       f"CONVENTION_SUSPECT stays {kept}")
        if not self._blind_at:
            self._blind_at = time.monotonic()
        throttled(log, c, "worker_exits", "convention check: the worker stopped (%s); "
                  "restarting in %g s, CONVENTION_SUSPECT stays %s", why, delay, kept)

    def close(self) -> None:
        left = self.helper.close() if self.helper is not None else None
        self.helper = None
        for proc, sock in ([(self.proc, self.sock)] + ([left] if left else [])):
            if sock is not None:
                sock.close()  # the worker's end of file: it exits
            if proc is not None:
                proc.reap(5.0)
        self.proc = self.sock = None
