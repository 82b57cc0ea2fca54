"""The live convention check's process (``quatd.stream.health``): ``python -m
quatd.stream.health_worker FD``.

Reads, on the ``SOCK_SEQPACKET`` socket ``FD``, a JSON header (the table, the options, and
the verdict the daemon holds: a restarted worker starts from it) then messages of decimated
rows (K·3 readings, then roll, pitch, yaw radians, float64; a row of NaN where too few of
the table's samples were valid); keeps the last ``window_s`` of them; every ``interval_s``
of rows runs ``quatd.identify_convention`` on them and answers: the verdict (one byte,
``1``: suspect), whether this window decided (one byte, ``ANSWER_CODES``), then JSON.  The
configured convention, once the corrector has mapped the columns, is the table's ``order``
on (roll, pitch, yaw) radians as they are.

Only a decisive check moves the verdict: a failing one (the configured convention is told
apart from the best) towards raising it, a passing one (the configured convention is the
best and told apart from every other) towards clearing it.  A window that cannot decide
(filling, still, too much invalid input, no check applies, or the configured convention is
among several the window cannot tell apart) leaves the verdict as it is, and is said so.
It ends when the daemon closes the socket; SIGTERM / SIGINT are the daemon's to act on.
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
from quatd.stream.support import helper_logging

#: the per-sensor mountings are found on every this many checks
SENSORS_EVERY = 4
#: a window with more of its averages invalid than this gives no verdict (the rest are
#: bridged over time, so the attitude track holds)
INVALID_MAX = 0.02
#: the answer's second byte: the window decided (``d``), is filling (``f``), the table is
#: still (``s``), or the window cannot decide (``x``: invalid input, no check applies, or
#: the configured convention not told apart from others)
ANSWER_CODES = {"ok": b"d", "suspect": b"d", "filling": b"f", "still": b"s",
                "invalid": b"x", "no-check": b"x", "undecided": b"x"}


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
        #: the daemon's verdict when this worker started (a restart keeps it)
        self.suspect = bool(head.get("suspect", False))
        self.checks = self.failed = self.undecided = 0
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
                "checks": self.checks, "fails": self.failed, "undecided": self.undecided,
                **more}

    def _no_verdict(self, state: str, why: str, **more: object) -> dict:
        """A window that cannot decide: the verdict stays as it was, and says so."""
        kept = "set" if self.suspect else "clear"
        return self._answer(state, f"no verdict: {why}; CONVENTION_SUSPECT stays {kept}",
                            **more)

    def check(self) -> dict:
        if self.filled < self.window:
            return self._no_verdict("filling", f"{self.filled / self.rate:.1f} s of "
                                    f"{self.window / self.rate:.1f} s of the window so far")
        data = self.ring.copy()  # bridged below: the ring keeps what was received
        bad = ~np.isfinite(data).all(axis=1)
        if bad.mean() > INVALID_MAX:
            return self._no_verdict("invalid", f"{bad.mean():.1%} of the window's averages "
                                    f"are invalid input (at most {INVALID_MAX:.0%})")
        if bad.any():  # a few bad rows: bridged over time, so the attitude track holds
            x = np.arange(len(data))
            for j in range(data.shape[1]):
                data[bad, j] = np.interp(x[bad], x[~bad], data[~bad, j])
        vectors = data[:, :3 * self.k].reshape(-1, self.k, 3)
        angles = data[:, 3 * self.k:]
        motion = float(np.max(np.abs(angles - np.median(angles, axis=0))))
        if motion < self.min_motion:
            return self._no_verdict("still", f"the table turned {math.degrees(motion):.2f}° "
                                    "(below min_motion_deg)")
        try:
            res = ident.identify_convention(vectors, angles, self.rate, self.positions,
                                            units=self.units, mount=self.mount)
        except ValueError as exc:
            return self._no_verdict("no-check", str(exc))
        self.checks += 1
        # the mountings every SENSORS_EVERY checks, with the configured convention, whatever
        # the verdict (a sensor turned on the table can itself keep the window undecided):
        # a bolt does not turn by itself often
        if self.checks % SENSORS_EVERY == 1:
            self.sensor_state = self.sensors(vectors, angles)
        mine = next(c for c in res.ranking if c.spelling == self.configured.spelling)
        agree = any(c.spelling == mine.spelling for c in res.tied)
        if agree and len(res.tied) > 1:  # not told apart from the others: not a pass
            self.undecided += 1
            return self._no_verdict(
                "undecided", f"{' + '.join(res.checks)} check: the configured "
                f"{mine.spelling} is among {len(res.tied)} conventions the window cannot "
                "tell apart", misfit=mine.score, convention_health=1.0 / mine.score,
                separation=mine.separation, best=res.best.spelling, **self.sensor_state)
        if agree:
            self.passes, self.fails = self.passes + 1, 0
            if self.suspect and self.passes >= self.clear_after:
                self.suspect = False
            reason = (f"{' + '.join(res.checks)} check: the configured {mine.spelling} "
                      "explains the data best")
        else:
            self.failed += 1
            self.fails, self.passes = self.fails + 1, 0
            if self.fails >= self.raise_after:
                self.suspect = True
            reason = (f"{' + '.join(res.checks)} check: the configured {mine.spelling} "
                      f"misfits {mine.score:.3g} times {res.best.spelling} "
                      f"({mine.separation:.1f} standard errors)")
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
    helper_logging()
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
                # the verdict and whether this window decided first (the daemon reads only
                # them on its block path)
                sock.send((b"1" if answer["suspect"] else b"0") + ANSWER_CODES[answer["state"]]
                          + json.dumps(answer).encode(), socket.MSG_DONTWAIT)
            except BlockingIOError:
                continue
            except OSError:  # the daemon has gone
                return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
