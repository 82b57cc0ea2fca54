"""The in-process way: any Rattlesnake acquisition backend, its accelerometer rows made
world-frame by quatd before Rattlesnake sees the frame.

``wrap(Backend, config)`` returns a subclass of the backend (NI-DAQmx, LAN-XI, the virtual
hardware, the rocking table, ...) whose ``read`` / ``read_remaining`` pass each frame
(channels × samples, engineering units) through ``Correction.apply``:

1. the attitude is taken from the frame's own attitude channels (``[attitude]``), mapped to
   (roll, pitch, yaw) radians by quatd's ``[table] angle_permutation``, ``angle_signs`` and
   ``angle_units``;
2. the named accelerometer rows become (N, K, 3) body-frame vectors (a ``-`` direction
   negated back), rotated to the world frame by ``quatd.correct`` (order, mounts, and
   ``gravity`` off world z); with ``write = "lever"`` by ``quatd.rigid_body`` instead: each
   sensor moved to the reference point (its lever-arm terms removed), ω from the attitude
   track with the history carried from frame to frame (the first sample of a frame uses the
   last two of the one before), reset when the hardware starts;
3. the rows are written back (the direction's sign kept), and, when configured, the status
   channel receives each sample's ``quatd.Status`` word (NaN input, an inconsistent sensor);
   flagged samples are counted (``Correction.flagged``) and logged, throttled.

The arrays are made once per frame size; a frame costs one ``correct`` (or one rigid-body
fit) call over its N samples.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import quatd
from quatd.rotation import rigid as qrigid
from quatd.rotation.conventions import parse_order

from quatd_rattlesnake.config import WayConfig, find_rows

log = logging.getLogger("quatd_rattlesnake")


class Correction:
    """Makes the named rows of Rattlesnake frames world-frame (the module doc)."""

    def __init__(self, config: WayConfig, channels: list[Any],
                 record: str | None = None) -> None:
        t = config.table
        self.record_path = record
        self.rec: dict[str, list[np.ndarray]] = {"status": [], "rows": []}
        self.config = config
        self.k = t.sensors
        refs = [r for s in config.sensors for r in s]
        rows = find_rows(refs, channels)
        self.rows = np.array([r for r, _ in rows], dtype=np.int64).reshape(self.k, 3)
        self.signs = np.array([s for _, s in rows]).reshape(self.k, 3)
        if config.attitude is None:
            raise ValueError("the in-process way needs [attitude] channels")
        att = find_rows(list(config.attitude), channels)
        self.att_rows = np.array([r for r, _ in att], dtype=np.int64)
        self.att_signs = np.array([s for _, s in att])
        perm = np.asarray(t.angle_permutation)
        self.perm, self.psigns = perm, np.asarray(t.angle_signs, dtype=float)
        self.scale = math.pi / 180.0 if t.angle_units == "deg" else 1.0
        self.status_row = (find_rows([config.status], channels)[0][0]
                           if config.status is not None else None)
        self.order = t.order
        self.signs_order = parse_order(t.order)
        self.mount = t.mount_quaternions()
        self.gravity = float(t.gravity)
        self.units = t.units
        self.lever = config.write == "lever"
        self.positions = (np.asarray(t.position, dtype=float)
                          - np.asarray(config.rigid.reference, dtype=float)
                          if t.position else None)
        self.dt = 1.0 / float(t.sample_rate_hz)
        self.limit = (qrigid.default_limit(t.units) if config.rigid.residual_limit is None
                      else float(config.rigid.residual_limit))
        if self.lever:
            # the geometry's pseudo-inverse and leave-one-out fits, made once (as the
            # daemon's stage makes them)
            self.geo = qrigid.make_geometry(self.positions, t.units)
            self.mm = qrigid.mount_matrices(self.mount, self.k)
            self.held = np.zeros(self.k, dtype=np.int64)
            self.flags = np.zeros(self.k, dtype=np.int64)
            self.y = np.empty(3 * self.k)
            self.x = np.empty(6)
        self.flagged = 0
        self.frames = 0
        self._log_at = 1
        self.state = np.zeros(qrigid.STATE_SIZE)
        self._n = -1

    def reset(self) -> None:
        """Forget the ω history (the hardware (re)started: the motion starts anew)."""
        self.state[:] = 0.0

    def _alloc(self, n: int) -> None:
        self._n = n
        self.vec = np.empty((n, self.k, 3))
        self.angles = np.empty((n, 3))
        self.status = np.zeros(n, dtype=np.uint16)
        self.world = np.empty((n, self.k, 3))
        self.q = np.empty((n, 4))
        self.omega = np.empty((n, 3))
        self.gap = np.zeros(n, dtype=np.bool_)
        self.dof = np.empty((n, 6))
        self.omega_w = np.empty((n, 3))
        self.residual = np.empty((n, self.k))
        self.inconsistent = np.zeros(n, dtype=np.uint64)

    def apply(self, frame: np.ndarray) -> np.ndarray:
        """``frame`` (channels × N) with its accelerometer rows world-frame, in place."""
        n = frame.shape[-1]
        if n == 0:
            return frame
        if n != self._n:
            self._alloc(n)
        # (roll, pitch, yaw): column j of what was received is the j-th attitude channel
        received = (frame[self.att_rows] * self.att_signs[:, None]).T * self.scale
        self.angles[:] = received[:, self.perm] * self.psigns
        self.vec[:] = (frame[self.rows.reshape(-1)] * self.signs.reshape(-1, 1)).T.reshape(
            n, self.k, 3)
        self.status[:] = 0
        if self.lever:
            self._lever(n)
        else:
            quatd.correct(self.vec, self.angles, order=self.order, out=self.world,
                          mount=self.mount, status=self.status)
            if self.gravity:
                self.world[:, :, 2] -= self.gravity
        frame[self.rows.reshape(-1)] = (self.world.reshape(n, -1).T
                                        * self.signs.reshape(-1, 1))
        if self.status_row is not None:
            frame[self.status_row] = self.status
        if self.record_path:
            self.rec["status"].append(self.status.copy())
            self.rec["rows"].append(frame[self.rows.reshape(-1)].T.copy())
        self.frames += 1
        bad = int(np.count_nonzero(self.status))
        if bad:
            self.flagged += bad
            if self.flagged >= self._log_at:
                self._log_at *= 2
                bits = int(np.bitwise_or.reduce(self.status))
                names = [b.name for b in quatd.Status if bits & int(b)]
                log.warning("quatd: %d flagged samples so far (this frame %d: %s)",
                            self.flagged, bad, ", ".join(names))
        return frame

    def save(self) -> None:
        """What was delivered (status, the rows written), to ``record`` (npz), if set."""
        if not self.record_path:
            return
        out = {k: np.concatenate(v) if v else np.zeros(0) for k, v in self.rec.items()}
        tmp = self.record_path + ".tmp.npz"
        np.savez(tmp, **out)
        Path(tmp).replace(self.record_path)

    def _lever(self, n: int) -> None:
        # quatd.rigid_body's steps, its geometry made once and the ω history and the
        # flagged sensors' hold carried from frame to frame
        valid = np.isfinite(self.angles).all(axis=1)
        qrigid.attitude_quats(self.angles, *self.signs_order, self.q, n)
        qrigid.body_rates(self.q, valid, self.gap, self.dt, self.state, self.omega)
        g = self.geo
        qrigid.rigid_rows(self.q, self.vec, self.mm, self.omega, g.positions, g.pinv, g.loo,
                          g.loo_ok, 1.0 / g.scale, self.gravity, self.limit, 0, self.held,
                          self.dof, self.omega_w, self.world, self.residual,
                          self.inconsistent, self.y, self.x, self.flags)
        bad_in = ~np.isfinite(self.world).all(axis=(1, 2))
        self.status[bad_in] |= np.uint16(quatd.Status.INVALID_INPUT)
        self.status[self.inconsistent != 0] |= np.uint16(quatd.Status.SENSOR_INCONSISTENT)


def wrap(backend: type, config: WayConfig, record: str | None = None) -> type:
    """A subclass of the Rattlesnake acquisition ``backend`` that corrects every frame
    (``record``: an npz of what was delivered, written at every stop)."""

    class QuatdCorrected(backend):  # type: ignore[misc,valid-type]
        quatd_config = config

        def set_up_data_acquisition_parameters_and_channels(self, test_data: Any,
                                                            channel_data: list) -> None:
            super().set_up_data_acquisition_parameters_and_channels(test_data, channel_data)
            self.quatd = Correction(self.quatd_config, list(channel_data), record)

        def start(self) -> None:
            super().start()
            self.quatd.reset()

        def read(self) -> np.ndarray:
            return self.quatd.apply(np.asarray(super().read(), dtype=float))

        def read_remaining(self) -> np.ndarray:
            return self.quatd.apply(np.asarray(super().read_remaining(), dtype=float))

        def stop(self) -> None:
            super().stop()
            self.quatd.save()

        def close(self) -> None:
            super().close()
            self.quatd.save()

    QuatdCorrected.__name__ = f"QuatdCorrected{backend.__name__}"
    QuatdCorrected.__qualname__ = QuatdCorrected.__name__
    return QuatdCorrected
