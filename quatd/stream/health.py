"""The live convention check: ``quatd doctor``'s two checks, run continuously beside the
block path, raising ``CONVENTION_SUSPECT`` while the configured convention does not explain
the data.

Enabled by ``[convention_check] enabled = true``; it runs after the corrector (and the
rigid-body stage), so it sees the angles as the corrector used them: (roll, pitch, yaw)
radians after ``angle_permutation`` / ``angle_signs``.  On the block path it only averages
the block's readings and angles into a preallocated message of box-car means (one compiled
call; ``rate_hz`` of them a second) and, a few times a second, hands a full message to a
Unix ``SOCK_SEQPACKET`` socket without blocking (full: dropped and counted).  The check
itself runs in a process of its own (``quatd.stream.health_worker``), at a low priority off
the daemon's CPU, over the last ``window_s``: it ranks every convention
(``quatd.identify_convention``) and fails when the configured one is told apart from the
best.  It answers after every check; ``raise_after`` failing checks in a row set the bit on
every sample published from then on, ``clear_after`` passing ones clear it (hysteresis); a
window whose rotation peaks below ``min_motion_deg`` gives no verdict (a still table never
raises it).

Counted (``quatd status``, Prometheus): ``checks``, ``fails``, ``raised``, ``suspect`` (1
while raised), ``suspect_samples``, ``misfit`` (the configured convention's misfit over the
best's: gravity leakage for DC sensors, angular-acceleration disagreement for positioned
ones, both when both apply), ``convention_health`` (its inverse: 1 when the configured
convention explains the window as well as any, towards 0 as it leaks), ``separation``,
``dropped``, ``worker_exits``, and per sensor ``sensor_K_misalignment_deg`` (its mounting
found from the window with the configured convention, against its configured one: a sensor
turned or flipped on the table; -1 when the window cannot determine it); in ``quatd
status`` also ``state`` (``ok``, ``suspect``, ``still``, ``filling``, ``no-check``),
``reason`` and ``best``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import socket
import subprocess
import time

import numba as nb
import numpy as np

from quatd.rotation.conventions import canonical_order
from quatd.stream.block import Block
from quatd.stream.config import ConventionCheckConfig, TableConfig
from quatd.stream.plugins import Stage
from quatd.stream.status import Status
from quatd.stream.support import spawn_helper, throttled

log = logging.getLogger("quatd.convention")

SUSPECT = int(Status.CONVENTION_SUSPECT)
#: rows whose readings or attitude are not their own: averaged as NaN (the worker skips)
_UNUSABLE = int(Status.INVALID_INPUT | Status.STALE | Status.HELD | Status.PASSTHROUGH
                | Status.MISSING_SENSOR)
#: seconds of decimated rows per message to the worker
MESSAGE_S = 0.125
#: seconds before a worker that died is started again
RESTART_S = 1.0


@nb.njit(cache=True, nogil=True)
def decimate(accel, angles, status, n, step, sums, state, message, flag, unusable):
    """Box-car means of ``step`` rows (K·3 readings then 3 angles) into ``message`` rows;
    ORs ``flag`` into the rows' status.  ``state`` = [rows summed, message rows filled,
    a bad row in this box]; returns 1 when the message is full (the caller sends it and
    resets ``state[1]``)."""  # pragma: no cover - compiled
    k = accel.shape[1]
    width = 3 * k + 3
    full = 0
    for r in range(n):
        if flag:
            status[r] |= flag
        if status[r] & unusable:
            state[2] = 1
        for m in range(k):
            for c in range(3):
                sums[3 * m + c] += accel[r, m, c]
        for c in range(3):
            sums[3 * k + c] += angles[r, c]
        state[0] += 1
        if state[0] == step:
            row = state[1]
            for j in range(width):
                message[row, j] = np.nan if state[2] else sums[j] / step
                sums[j] = 0.0
            state[0] = 0
            state[2] = 0
            state[1] += 1
            if state[1] == message.shape[0]:
                full = 1
                state[1] = 0
    return full


class ConventionCheck(Stage):
    """See the module doc."""

    Config = ConventionCheckConfig

    def __init__(self, options: ConventionCheckConfig, table: TableConfig,
                 channels: object = None) -> None:
        super().__init__(options, table)
        k = table.sensors
        self.step = max(1, round(table.sample_rate_hz / options.rate_hz))
        self.rate = table.sample_rate_hz / self.step
        self.message = np.zeros((max(8, round(self.rate * MESSAGE_S)), 3 * k + 3))
        self.sums = np.zeros(3 * k + 3)
        self.state = np.zeros(3, dtype=np.int64)
        self.flag = 0
        self.sock: socket.socket | None = None
        self.proc: subprocess.Popen | None = None
        self.lost_at = 0.0
        self.head = {
            "sensors": k, "rate_hz": self.rate, "units": table.units,
            "order": canonical_order(table.order),
            "positions": [list(p) for p in table.position],
            "mount": (None if table.mount_quaternions() is None
                      else table.mount_quaternions().tolist()),
            "rows": self.message.shape[0], **options.model_dump()}
        for key in ("checks", "fails", "raised", "suspect", "suspect_samples", "dropped",
                    "worker_exits"):
            self.counters[key] = 0
        self.counters |= {"misfit": 0.0, "convention_health": 1.0, "separation": 0.0,
                          "state": "filling",
                          "reason": "", "best": ""}

    def warm(self, block: Block) -> None:
        n, block.n = block.n, 0
        try:
            decimate(block.accel, block.angles, block.status, 0, self.step, self.sums,
                     self.state, self.message, 0, _UNUSABLE)
        finally:
            block.n = n

    def open(self) -> None:
        self._spawn()

    def _spawn(self) -> None:
        self.proc, self.sock = spawn_helper("quatd.stream.health_worker", self.head)

    def process(self, block: Block) -> None:
        n = block.n
        if self.flag:
            self._counters["suspect_samples"] += n
        if decimate(block.accel, block.angles, block.status, n, self.step, self.sums,
                    self.state, self.message, self.flag, _UNUSABLE):
            self._send()

    def _send(self) -> None:
        """A full message to the worker, and its answers since the last one."""
        if self.sock is None:
            if time.monotonic() - self.lost_at >= RESTART_S:
                self._restart()
            self._counters["dropped"] += 1
            return
        try:
            self.sock.send(self.message.data)
        except BlockingIOError:
            self._counters["dropped"] += 1
        except OSError as exc:
            self._lost(str(exc))
            return
        while self.sock is not None:
            try:
                said = self.sock.recv(1 << 16)
            except BlockingIOError:
                break
            except OSError as exc:
                self._lost(str(exc))
                break
            if not said:
                self._lost("it closed its socket")
                break
            self._answer(said)

    def _answer(self, said: bytes) -> None:
        """An answer: its first byte is the verdict (``1``: suspect), read here; the JSON
        after it is parsed when the counters are read (``quatd status``), not on the block
        path.  A change of the verdict is logged with its reason."""
        now = said[:1] == b"1"
        was = bool(self.flag)
        self.flag = SUSPECT if now else 0
        self._said = said
        self._counters["suspect"] = int(now)
        if now != was:
            if now:
                self._counters["raised"] += 1
            reason = json.loads(said[1:]).get("reason", "")
            if now:
                log.warning("convention check: CONVENTION_SUSPECT raised: %s", reason)
            else:
                log.info("convention check: cleared (%s)", reason)

    @property
    def counters(self) -> dict:
        """The counters, with the worker's latest answer parsed in (see ``_answer``)."""
        said, self._said = self._said, b""
        if said:
            a = json.loads(said[1:])
            c = self._counters
            c.update({k: a[k] for k in ("checks", "fails", "misfit", "convention_health",
                                        "separation", "state", "reason", "best") if k in a})
            c.update({k: v for k, v in a.items() if k.startswith("sensor_")})
        return self._counters

    @counters.setter
    def counters(self, value: dict) -> None:
        self._counters = value
        self._said = b""

    def _lost(self, why: str) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        if self.proc is not None and self.proc.poll() is not None:
            self.proc = None
        self.lost_at = time.monotonic()
        throttled(log, self._counters, "worker_exits", "convention check: the worker stopped "
                  "(%s); restarting in %g s", why, RESTART_S)

    def _restart(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()  # its socket is gone: nothing of it is worth waiting for
        self._reap()
        try:
            self._spawn()
        except OSError as exc:
            self._lost(f"cannot start: {exc}")

    def _reap(self) -> None:
        if self.proc is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=5)
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            self.proc = None

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        self._reap()
