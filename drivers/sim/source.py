"""The simulated controller: 6-DOF table motion with ground truth, as a real Source.

Motion (deterministic under ``seed``, a pure function of sample time, so any chunking gives
the same stream):

* world-frame translational acceleration of the table, peak ``accel_amplitude`` (table
  units), and roll / pitch / yaw, peak ``rotation_deg``, from one of the profiles
  ``sine`` (each DOF its own frequency), ``sweep`` (logarithmic swept sine, repeating every
  ``period_s``), ``random`` (band-limited: a sum of sines in ``[f_low_hz, f_high_hz]``,
  soft-limited so the peak is never exceeded) or ``seismic`` (the random motion under a
  rise / strong-motion / decay envelope, one event every ``period_s``);
* sensor k's world-frame truth is the table's acceleration scaled by ``1 + s·k``, s =
  ``sensitivity_spread`` (so a sensor mix-up is visible) plus ``gravity`` along world +z
  (a DC-coupled sensor at rest measures +1 g up; ``gravity = 0`` is an AC-coupled one);
  or, with ``rigid = true``, each sensor is a point of a rigid table at its
  ``[table] position`` r_k and reads ``a_O + α × r_k + ω × (ω × r_k)`` (plus gravity),
  with ω from the angles' analytic rates (ω_b = (R_b R_c)ᵀ e_a θ̇_a + R_cᵀ e_b θ̇_b + e_c θ̇_c
  for order "abc") and α its derivative (a 4th-order central difference of that analytic
  ω, step 10 µs); the truth then has ``dof``, ``omega`` and ``lever`` too;
* body-frame readings are computed from the truth with *rotation matrices* built from the
  elementary rotations (article Eq. 1; not quaternions, so the simulator is independent of
  the kernel it checks): ``body_k = M_kᵀ · Rᵀ · world_k`` with ``R = R_a R_b R_c`` for
  order ``"abc"`` and ``M_k`` the sensor's mounting rotation (``sensor_mount``, or the
  table's);
* the angles are sent in the controller's convention (``controller_*``, default the
  table's): R is the product of ``controller_order`` of the physical (roll, pitch, yaw), its
  transpose for a controller sending world → body angles (``controller_inverse``: order
  reversed, angles negated), and column p[i] carries s[i]·angle i in its units.

Delivery options reproduce what real links do: noise, dropped / duplicated / reordered
frames, attitude at its own rate (time join) or delayed by whole samples, the attitude
stream stopping, NaN bursts, and accelerometer and attitude in one frame, two frames, or one
frame per sensor.  Every injected fault is recorded (``self.injected``) for the tests.
"""

from __future__ import annotations

import heapq
import math
import time
from typing import Literal

import numpy as np
from pydantic import Field, field_validator, model_validator
from quatd.drivers.sim.motion import Motion, elementary, quaternion_matrix, table_matrices

from quatd.stream.config import Mount, Strict, TableConfig, as_tuple
from quatd.stream.plugins import Readings, Source

#: samples whose readings are computed in one go, ahead of their delivery (``_ahead``)
AHEAD = 128


class SimSource(Source):
    """Simulated controller streaming body-frame readings and attitude (see module doc)."""

    class Config(Strict):
        profile: Literal["sine", "sweep", "random", "seismic"] = "seismic"
        seed: int = Field(0, ge=0, le=2**63 - 1)
        #: seconds of sample time to produce; 0 = endless
        duration_s: float = Field(10.0, ge=0)
        #: pace at the table's sample rate (False: as fast as the pipeline reads)
        realtime: bool = True
        #: samples generated per read when not real-time
        chunk: int = Field(256, ge=1, le=65536)
        accel_amplitude: float = Field(0.5, gt=0)
        rotation_deg: float = Field(10.0, ge=0, le=45)
        #: the table holds still this long first (seconds of sample time; then the
        #: profile starts from its time 0: with ``seismic`` it rises from rest smoothly)
        still_s: float = Field(0.0, ge=0.0)
        #: each angle's share of ``rotation_deg`` (roll, pitch, yaw): [1, 0, 0] rolls only
        rotation_axes: tuple[float, float, float] = (1.0, 1.0, 1.0)
        f_low_hz: float = Field(0.5, gt=0)
        f_high_hz: float = Field(20.0, gt=0)
        period_s: float = Field(20.0, gt=0)
        gravity: float = Field(0.0, ge=0)
        noise: float = Field(0.0, ge=0)
        frames: Literal["sample", "split", "sensor"] = "sample"
        with_seq: bool = True
        drop_prob: float = Field(0.0, ge=0, le=0.5)
        attitude_drop_prob: float = Field(0.0, ge=0, le=0.5)
        dup_prob: float = Field(0.0, ge=0, le=0.5)
        reorder_prob: float = Field(0.0, ge=0, le=0.5)
        nan_prob: float = Field(0.0, ge=0, le=0.1)
        nan_burst: int = Field(3, ge=1, le=10000)
        #: attitude at its own rate (needs ``join = "time"``); None = with each sample
        attitude_rate_hz: float | None = Field(None, gt=0)
        attitude_delay_samples: int = Field(0, ge=0, le=1000)
        #: the attitude stream stops after this many seconds of sample time
        attitude_stop_s: float | None = Field(None, ge=0)
        #: sensor k's share of the table's translation is 1 + spread·k (a mix-up shows)
        sensitivity_spread: float = Field(0.1, ge=0.0, le=1.0)
        #: the sensors are points of a rigid table at ``[table] position`` (module doc)
        rigid: bool = False
        #: the rotations' highest frequency (default ``f_high_hz``): a table rotating at
        #: 20 Hz by 12° would spin its sensors 1 m out at hundreds of g
        rotation_f_high_hz: float | None = Field(None, gt=0)
        #: the convention the simulated controller *sends* its angles in (module doc);
        #: None: the table's ``order`` / ``angle_units`` (the controller quatd expects)
        controller_order: str | None = None
        controller_permutation: tuple[int, int, int] | None = None
        controller_signs: tuple[int, int, int] | None = None
        controller_angle_units: Literal["rad", "deg"] | None = None
        controller_inverse: bool = False
        #: how the sensors are really bolted (sensor → table); empty: the table's ``mount``
        sensor_mount: list[Mount] = Field(default_factory=list)
        #: readings and angles quantised to this many bits (0: not quantised); the
        #: readings over ±``quantize_range`` table units, the angles over ±180°
        quantize_bits: int = Field(0, ge=0, le=32)
        quantize_range: float = Field(4.0, gt=0)

        _tuples = field_validator("controller_permutation", "controller_signs",
                                  "rotation_axes", mode="before")(as_tuple)

        @model_validator(mode="after")
        def _band(self):
            if self.f_high_hz <= self.f_low_hz:
                raise ValueError("f_high_hz must be above f_low_hz")
            if self.controller_permutation is not None and sorted(
                    self.controller_permutation) != [0, 1, 2]:
                raise ValueError("controller_permutation: a permutation of [0, 1, 2]")
            if self.controller_signs is not None and any(
                    s not in (1, -1) for s in self.controller_signs):
                raise ValueError("controller_signs: each 1 or -1")
            if self.controller_order is not None and self.controller_order.lower() not in (
                    "body", "world", "xyz", "xzy", "yxz", "yzx", "zxy", "zyx"):
                raise ValueError(f"controller_order: unknown order {self.controller_order!r}")
            return self

    @classmethod
    def check(cls, options: Config, table: TableConfig, channels) -> list[str]:
        if options.sensor_mount and len(options.sensor_mount) != table.sensors:
            return [f"sensor_mount: expected {table.sensors} entries (one per sensor)"]
        if options.rigid and len(table.position) != table.sensors:
            return ["rigid: needs every sensor's [table] position"]
        if options.rigid and options.profile == "sweep":
            # the sweep starts over every period_s: a jump in the attitude, so no α there
            return ["rigid: the sweep restarts every period_s (a jump in the attitude, an "
                    "infinite angular acceleration); use seismic, random or sine"]
        if options.rotation_f_high_hz is not None and not (
                options.f_low_hz < options.rotation_f_high_hz <= options.f_high_hz):
            return ["rotation_f_high_hz: must lie in (f_low_hz, f_high_hz]"]
        return []

    def __init__(self, options: Config, table: TableConfig, channels=None) -> None:
        super().__init__(options, table, channels)
        o = options
        self.rate = table.sample_rate_hz
        self.k = table.sensors
        self.motion = Motion(o.profile, o.seed, o.f_low_hz, o.f_high_hz, o.period_s,
                             o.rotation_f_high_hz)
        self.positions = (np.asarray(table.position, dtype=np.float64) if o.rigid
                          else np.zeros((self.k, 3)))
        #: the lever-arm terms are in m/s²: a table in g divides them by standard gravity
        self.lever_scale = 1.0 / 9.80665 if table.units == "g" else 1.0
        mq = (np.stack([m.as_quaternion() for m in o.sensor_mount]) if o.sensor_mount
              else table.mount_quaternions())
        named = (o.controller_order or table.order).lower()
        order = {"body": "xyz", "world": "zyx"}.get(named, named)
        #: the body → world rotation is R_a R_b R_c for order "abc"; a controller sending
        #: world → body angles means (R_a R_b R_c)ᵀ = R_c(−θc) R_b(−θb) R_a(−θa): the
        #: reversed order with the angles negated
        self.order = order[::-1] if o.controller_inverse else order
        self.direction = -1.0 if o.controller_inverse else 1.0
        #: peak roll, pitch, yaw (rad)
        self.amplitude = math.radians(o.rotation_deg) * np.asarray(o.rotation_axes)
        self.perm = np.asarray(o.controller_permutation or table.angle_permutation)
        self.col_signs = np.asarray(o.controller_signs or table.angle_signs, dtype=np.float64)
        self.mount_m = (np.stack([quaternion_matrix(q) for q in mq]) if mq is not None
                        else np.tile(np.eye(3), (self.k, 1, 1)))
        self.scale_k = 1.0 + o.sensitivity_spread * np.arange(self.k)
        self.rng = np.random.default_rng(o.seed + 1)
        self.total = round(o.duration_s * self.rate) if o.duration_s > 0 else None
        self.next = 0
        self.t_start: float | None = None
        self.heap: list = []
        self.counter = 0
        self.next_att = 0  # attitude-rate stream index
        self.nan_left = 0
        #: (first, end, readings) of the samples computed ahead (``_ahead``)
        self._cache: tuple[int, int, tuple[np.ndarray, ...]] | None = None
        self.injected: dict[str, list[int]] = {k: [] for k in
                                               ("drop", "attitude_drop", "dup", "reorder",
                                                "nan")}
        units = o.controller_angle_units or table.angle_units
        self.angle_out = 180.0 / math.pi if units == "deg" else 1.0
        self.faulty = any((o.drop_prob, o.attitude_drop_prob, o.dup_prob,
                           o.reorder_prob, o.nan_prob, o.attitude_rate_hz,
                           o.attitude_delay_samples, o.attitude_stop_s is not None,
                           o.frames != "sample", not o.with_seq))

    # -- ground truth ---------------------------------------------------------------------

    def truth(self, seq: np.ndarray) -> dict[str, np.ndarray]:
        """Ground truth for sample indices ``seq``: world (with gravity), motion, angles, body.

        ``world`` (n, K, 3) is what a perfect corrector publishes without gravity removal,
        ``motion`` the same with gravity removed; ``angles`` (n, 3) in radians; ``body``
        (n, K, 3) the noiseless body-frame readings.
        """
        t = np.asarray(seq, dtype=np.float64) / self.rate
        x = self._motion(t)
        acc = self.options.accel_amplitude * x[:3].T  # (n, 3)
        ang = self.amplitude * x[3:].T
        r = table_matrices(self.order, self.direction * ang)
        out: dict[str, np.ndarray] = {"angles": ang}
        if self.options.rigid:
            w_b = self.body_rate(t)
            h = 1e-5
            a_b = (-self.body_rate(t + 2 * h) + 8 * self.body_rate(t + h)
                   - 8 * self.body_rate(t - h) + self.body_rate(t - 2 * h)) / (12 * h)
            p = self.positions
            lever_b = (np.cross(a_b[:, None, :], p[None]) + np.cross(
                w_b[:, None, :], np.cross(w_b[:, None, :], p[None]))) * self.lever_scale
            motion = acc[:, None, :] + np.einsum("nij,nkj->nki", r, lever_b)
            ref = acc.copy()
            ref[:, 2] += self.options.gravity
            out |= {"dof": np.concatenate([ref, np.einsum("nij,nj->ni", r, a_b)], axis=1),
                    "omega": np.einsum("nij,nj->ni", r, w_b),
                    "lever": np.repeat(ref[:, None, :], self.k, axis=1)}
        else:
            motion = acc[:, None, :] * self.scale_k[None, :, None]
        world = motion.copy()
        world[:, :, 2] += self.options.gravity
        # body_k = M_kᵀ Rᵀ world_k
        table_frame = np.einsum("nji,nkj->nki", r, world)
        body = np.einsum("kji,nkj->nki", self.mount_m, table_frame)
        return out | {"world": world, "motion": motion, "body": body}

    def _motion_both(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The motion and its rate at sample times ``t``: still until ``still_s``, then the
        profile from its own time 0 (a seismic event rises from rest, smoothly)."""
        still = self.options.still_s
        if not still:
            return self.motion.both(t)
        x, dx = self.motion.both(t - still)
        moving = (t >= still)[None, :]
        return x * moving, dx * moving

    def _motion(self, t: np.ndarray) -> np.ndarray:
        return self._motion_both(t)[0]

    def sent(self, rpy: np.ndarray) -> np.ndarray:
        """The angle columns the controller sends for (roll, pitch, yaw) rows in radians:
        column p[i] carries s[i]·angle i (so roll = s[0]·a[p[0]] ...), in its units,
        quantised when asked."""
        a = np.empty_like(rpy)
        a[:, self.perm] = rpy * self.col_signs
        a *= self.angle_out
        if self.options.quantize_bits:
            a = _quantize(a, math.pi * self.angle_out, self.options.quantize_bits)
        return a

    def body_rate(self, t: np.ndarray) -> np.ndarray:
        """ω_b (n, 3) rad/s of the attitude at times ``t``, from the angles' analytic
        rates (module doc)."""
        amp = self.amplitude * self.direction
        x, dx = self._motion_both(t)
        ang, rates = amp * x[3:].T, amp * dx[3:].T
        a, b, c = ("xyz".index(ch) for ch in self.order)
        rb, rc = elementary(b, ang[:, b]), elementary(c, ang[:, c])
        e = np.eye(3)
        first = np.einsum("nji,j->ni", rb @ rc, e[a]) * rates[:, a:a + 1]
        second = np.einsum("nji,j->ni", rc, e[b]) * rates[:, b:b + 1]
        return first + second + e[c] * rates[:, c:c + 1]

    # -- Source ---------------------------------------------------------------------------

    @property
    def finished(self) -> bool:
        return self.total is not None and self.next >= self.total and not self.heap

    def read(self, into: Readings, timeout: float) -> int:
        o = self.options
        if self.finished:
            time.sleep(min(timeout, 0.01))
            return 0
        if o.realtime:
            now = time.monotonic()
            if self.t_start is None:
                self.t_start = now
            due = int((now - self.t_start) * self.rate) + 1 - self.next
            if due <= 0:
                wait = (self.next / self.rate) - (now - self.t_start)
                time.sleep(max(0.0, min(timeout, wait)))
                return 0
            count = due
        else:
            count = o.chunk
        if self.total is not None:
            count = min(count, self.total - self.next)
        return self._emit(into, self.next, self.next + count)

    def readings(self, s0: int, s1: int) -> tuple[np.ndarray, ...]:
        """Samples ``s0 .. s1 - 1`` as the controller sends them, before any delivery
        fault: ``seq``, ``t`` (s), body-frame readings (n, K, 3) with noise and quantisation,
        and the angle columns (n, 3) in the controller's convention (``sent``)."""
        o = self.options
        seq = np.arange(s0, s1)
        tr = self.truth(seq)
        body = tr["body"]
        if o.noise:
            body = body + self.rng.normal(0.0, o.noise, body.shape)
        if o.quantize_bits:
            body = _quantize(body, o.quantize_range, o.quantize_bits)
        return seq, seq / self.rate, body, self.sent(tr["angles"])

    def _ahead(self, s0: int, s1: int) -> tuple[np.ndarray, ...]:
        """``readings(s0, s1)``, computed ``AHEAD`` samples at a time: the motion is a pure
        function of time, and a real-time read takes one or two samples, whose truth costs
        as many NumPy calls as a hundred's (one sample per read kept 76 % of a core busy
        at 4096 Hz, 89 % with ``rigid`` at 1024 Hz)."""
        c = self._cache
        if c is None or s0 < c[0] or s1 > c[1]:
            end = max(s1, s0 + AHEAD)
            if self.total is not None:
                end = max(s1, min(end, self.total))
            c = self._cache = (s0, end, self.readings(s0, end))
        i, j = s0 - c[0], s1 - c[0]
        return tuple(x[i:j] for x in c[2])

    def _emit(self, into: Readings, s0: int, s1: int) -> int:
        o = self.options
        seq, t, body, angles = self._ahead(s0, s1)
        self.next = s1
        if not self.faulty:
            into.samples(seq, t, body, angles)
            return len(seq)
        n = len(seq)
        rng = self.rng
        body = body.copy()
        for r in range(n):  # NaN bursts
            if self.nan_left == 0 and rng.random() < o.nan_prob:
                self.nan_left = o.nan_burst
            if self.nan_left:
                body[r, int(rng.integers(self.k)), int(rng.integers(3))] = np.nan
                self.injected["nan"].append(int(seq[r]))
                self.nan_left -= 1
        d = o.attitude_delay_samples
        for r in range(n):
            s = int(seq[r])
            key = float(s)
            if rng.random() < o.reorder_prob:
                key += 1.5  # delivered after the next sample
                self.injected["reorder"].append(s)
            if rng.random() < o.drop_prob:
                self.injected["drop"].append(s)
            else:
                self._push(key, ("accel", s, t[r], body[r]))
                if rng.random() < o.dup_prob:
                    self.injected["dup"].append(s)
                    self._push(key + 0.25, ("accel", s, t[r], body[r]))
            if o.attitude_rate_hz is None:
                stopped = o.attitude_stop_s is not None and t[r] >= o.attitude_stop_s
                if not stopped:
                    if rng.random() < o.attitude_drop_prob:
                        self.injected["attitude_drop"].append(s)
                    else:
                        self._push(key + d + 0.5, ("att", s, t[r], angles[r]))
        if o.attitude_rate_hz is not None:
            self._attitude_stream(t[0], t[-1] + 1.0 / self.rate, d)
        frames = 0
        horizon = float(s1)
        final = self.total is not None and s1 >= self.total
        while self.heap and (final or self.heap[0][0] < horizon):
            _, _, ev = heapq.heappop(self.heap)
            frames += self._deliver(into, ev)
        return frames

    def _attitude_stream(self, t_from: float, t_to: float, delay: int) -> None:
        """Attitude readings at their own rate for sample times in [t_from, t_to)."""
        o = self.options
        rate = o.attitude_rate_hz
        while True:
            ta = self.next_att / rate
            if ta >= t_to:
                break
            self.next_att += 1
            if ta < t_from or (o.attitude_stop_s is not None and ta >= o.attitude_stop_s):
                continue
            if self.rng.random() < o.attitude_drop_prob:
                self.injected["attitude_drop"].append(self.next_att - 1)
                continue
            x = self._motion(np.array([ta]))
            ang = self.sent(self.amplitude * x[3:, 0][None])[0]
            self._push(ta * self.rate + delay + 0.5, ("att", None, ta, ang))

    def _push(self, key: float, ev: tuple) -> None:
        self.counter += 1
        heapq.heappush(self.heap, (key, self.counter, ev))

    def _deliver(self, into: Readings, ev: tuple) -> int:
        kind, s, t, payload = ev
        seq = s if self.options.with_seq else None
        if kind == "att":
            into.attitude(seq, float(t), float(payload[0]), float(payload[1]),
                          float(payload[2]))
            return 1
        if self.options.frames == "sensor":
            for m in range(self.k):
                v = payload[m]
                into.accel(seq, float(t), m, float(v[0]), float(v[1]), float(v[2]))
            return self.k
        into.accel_all(seq, float(t), payload)
        return 1


def _quantize(x: np.ndarray, full_scale: float, bits: int) -> np.ndarray:
    """``x`` rounded to the steps of a ``bits``-bit converter over ±``full_scale``, clipped."""
    lsb = 2.0 * full_scale / (1 << bits)
    top = full_scale - lsb
    return np.clip(np.round(x / lsb) * lsb, -full_scale, top)
