"""The live convention check's process (``quatd.stream.health``): ``python -m
quatd.stream.health_worker FD``.

Reads, on the ``SOCK_SEQPACKET`` socket ``FD``, a JSON header (the table, the options) then
messages of decimated rows (K·3 readings, then roll, pitch, yaw radians, float64); keeps the
last ``window_s`` of them; every ``interval_s`` of rows runs ``quatd.identify_convention``
on them and answers with a JSON verdict.  The configured convention, once the corrector has
mapped the columns, is the table's ``order`` on (roll, pitch, yaw) radians as they are.  It
ends when the daemon closes the socket; SIGTERM / SIGINT are the daemon's to act on.
"""

from __future__ import annotations

import json
import math
import signal
import socket
import sys

import numpy as np

from quatd.rotation import identify as ident
from quatd.rotation import mounting
from quatd.rotation.rigid import mount_matrices

#: the per-sensor mountings are found on every this many checks
SENSORS_EVERY = 4


class Checker:
    """The window, the verdict's hysteresis, and the answer (see the module doc)."""

    def __init__(self, head: dict) -> None:
        self.k = int(head["sensors"])
        self.rate = float(head["rate_hz"])
        self.units = head["units"]
        self.positions = np.asarray(head["positions"], dtype=np.float64) if head[
            "positions"] else None
        self.mount = None if head["mount"] is None else np.asarray(head["mount"])
        self.mount_m = mount_matrices(self.mount, self.k)
        self.window = round(head["window_s"] * self.rate)
        self.interval = max(1, round(head["interval_s"] * self.rate))
        self.min_motion = math.radians(head["min_motion_deg"])
        self.raise_after, self.clear_after = head["raise_after"], head["clear_after"]
        self.ring = np.full((self.window, 3 * self.k + 3), np.nan)
        self.filled = 0
        self.since = 0
        self.fails = self.passes = 0
        self.suspect = False
        self.checks = self.failed = 0
        self.sensor_state: dict[str, float] = {}
        self.configured = next(c for c in ident.candidates() if ident.spell(
            head["order"], (0, 1, 2), (1, 1, 1), "rad", False) in c.names)

    def take(self, rows: np.ndarray) -> dict | None:
        n = len(rows)
        self.ring = np.roll(self.ring, -n, axis=0)
        self.ring[-n:] = rows
        self.filled = min(self.window, self.filled + n)
        self.since += n
        if self.since < self.interval:
            return None
        self.since = 0
        return self.check()

    def _answer(self, state: str, reason: str, **more: object) -> dict:
        return {"state": state, "suspect": self.suspect, "reason": reason,
                "checks": self.checks, "fails": self.failed, **more}

    def check(self) -> dict:
        if self.filled < self.window:
            return self._answer("filling", f"{self.filled / self.rate:.1f} s of "
                                f"{self.window / self.rate:.1f} s")
        data = self.ring
        bad = ~np.isfinite(data).all(axis=1)
        if bad.mean() > 0.02:
            return self._answer("still", f"{bad.mean():.0%} of the window is invalid input")
        if bad.any():  # a few bad rows: bridged over time, so the attitude track holds
            x = np.arange(len(data))
            for j in range(data.shape[1]):
                data[bad, j] = np.interp(x[bad], x[~bad], data[~bad, j])
        vectors = data[:, :3 * self.k].reshape(-1, self.k, 3)
        angles = data[:, 3 * self.k:]
        motion = float(np.max(np.abs(angles - np.median(angles, axis=0))))
        if motion < self.min_motion:
            return self._answer("still", f"the table turned {math.degrees(motion):.2f}° "
                                "(below min_motion_deg): no verdict")
        try:
            res = ident.identify_convention(vectors, angles, self.rate, self.positions,
                                            units=self.units, mount=self.mount)
        except ValueError as exc:
            return self._answer("no-check", str(exc))
        self.checks += 1
        mine = next(c for c in res.ranking if c.spelling == self.configured.spelling)
        agree = any(c.spelling == mine.spelling for c in res.tied)
        if agree:
            self.passes, self.fails = self.passes + 1, 0
            if self.suspect and self.passes >= self.clear_after:
                self.suspect = False
            reason = (f"{' + '.join(res.checks)} check: the configured {mine.spelling} "
                      + ("explains the data best" if mine.spelling == res.best.spelling else
                         f"is among {len(res.tied)} the window cannot tell apart"))
        else:
            self.failed += 1
            self.fails, self.passes = self.fails + 1, 0
            if self.fails >= self.raise_after:
                self.suspect = True
            reason = (f"{' + '.join(res.checks)} check: the configured {mine.spelling} "
                      f"misfits {mine.score:.3g} times {res.best.spelling} "
                      f"({mine.separation:.1f} standard errors)")
        # the mountings every SENSORS_EVERY checks: a bolt does not turn by itself often
        if self.checks % SENSORS_EVERY == 1:
            self.sensor_state = self.sensors(vectors, angles)
        return self._answer("suspect" if self.suspect else "ok", reason, misfit=mine.score,
                            convention_health=1.0 / mine.score,
                            separation=mine.separation, best=res.best.spelling,
                            **self.sensor_state)

    def sensors(self, vectors: np.ndarray, angles: np.ndarray) -> dict[str, float]:
        """Per-sensor consistency: how far (degrees) each sensor's mounting, found from the
        window with the configured convention, is from its configured one."""
        try:
            found = mounting.align_to(mounting.find_mountings(
                vectors, angles, self.rate, self.positions, convention=self.configured,
                units=self.units), self.mount_m)
        except ValueError:
            return {}
        return {f"sensor_{m.sensor}_misalignment_deg": (
            -1.0 if m.refused else mounting.angle_between(m.matrix, self.mount_m[m.sensor]))
            for m in found}


def main(argv: list[str]) -> int:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # the daemon's: it closes our socket
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sock = socket.socket(fileno=int(argv[0]))
    head = json.loads(sock.recv(1 << 16))
    checker = Checker(head)
    width = 3 * checker.k + 3
    while True:
        try:
            msg = sock.recv(1 << 20)
        except OSError:
            return 0
        if not msg:
            return 0
        answer = checker.take(np.frombuffer(msg, dtype=np.float64).reshape(-1, width))
        if answer is not None:
            # the daemon reads a few times a second: when it is full, the next one will do
            try:
                # the verdict first (the daemon reads only it on its block path)
                sock.send((b"1" if answer["suspect"] else b"0") + json.dumps(answer).encode(),
                          socket.MSG_DONTWAIT)
            except BlockingIOError:
                continue
            except OSError:  # the daemon has gone
                return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
