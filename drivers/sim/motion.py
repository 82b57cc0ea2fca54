"""The simulator's ground truth: table motion as a pure function of time, and the matrices
that turn world-frame truth into body-frame readings.

Built on rotation *matrices* from the elementary rotations (article Eq. 1), never on
quaternions, so the truth is independent of the kernel it checks.
"""

from __future__ import annotations

import math

import numpy as np

_BASE_FREQS = np.array([1.1, 1.7, 2.3, 0.7, 0.9, 1.3])  # Hz: x, y, z, roll, pitch, yaw


def elementary(axis: int, theta: np.ndarray) -> np.ndarray:
    """Right-handed rotation matrices (n, 3, 3) about ``axis`` (0 = x, 1 = y, 2 = z)."""
    c, s = np.cos(theta), np.sin(theta)
    m = np.zeros((len(theta), 3, 3))
    a, b = [(1, 2), (2, 0), (0, 1)][axis]
    m[:, axis, axis] = 1.0
    m[:, a, a] = c
    m[:, b, b] = c
    m[:, a, b] = -s
    m[:, b, a] = s
    return m


def table_matrices(order: str, angles: np.ndarray) -> np.ndarray:
    """``R = R_a(θ_a) R_b(θ_b) R_c(θ_c)`` for order ``"abc"``; angles (n, 3) roll/pitch/yaw."""
    o = {"body": "xyz", "world": "zyx"}.get(order, order)
    axes = ["xyz".index(ch) for ch in o]
    r = elementary(axes[0], angles[:, axes[0]])
    for ax in axes[1:]:
        r = r @ elementary(ax, angles[:, ax])
    return r


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit scalar-first quaternion (textbook form)."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _smooth(s: np.ndarray) -> np.ndarray:
    """The quintic smoothstep 6s⁵ − 15s⁴ + 10s³: 0 → 1 on [0, 1], first and second
    derivatives zero at both ends."""
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def _smooth_rate(s: np.ndarray) -> np.ndarray:
    """d/ds of ``_smooth``: 30 s² (1 − s)²."""
    return 30.0 * s * s * (1.0 - s) * (1.0 - s)


class Motion:
    """Six normalised DOF signals in [-1, 1] as a function of time (seconds), and their
    time derivatives (``rate``), both analytic."""

    COMPONENTS = 24

    def __init__(self, profile: str, seed: int, f_low: float, f_high: float,
                 period: float, rotation_f_high: float | None = None) -> None:
        rng = np.random.default_rng(seed)
        self.profile = profile
        self.period = period
        self.f_low, self.f_high = f_low, f_high
        self.phase = rng.uniform(0, 2 * np.pi, 6)
        self.freqs = rng.uniform(f_low, f_high, (6, self.COMPONENTS))
        self.phases = rng.uniform(0, 2 * np.pi, (6, self.COMPONENTS))
        self.base = _BASE_FREQS.copy()
        if rotation_f_high is not None:  # the rotations in a narrower band, same draws
            squeeze = (rotation_f_high - f_low) / (f_high - f_low)
            self.freqs[3:] = f_low + (self.freqs[3:] - f_low) * squeeze
            self.base[3:] = np.minimum(self.base[3:], rotation_f_high)

    def _sum(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The random profile's Σ sin / √C and its derivative, (6, n) each."""
        w = 2 * np.pi * self.freqs[:, :, None]
        arg = w * t[None, None, :] + self.phases[:, :, None]
        c = math.sqrt(self.COMPONENTS)
        return np.sin(arg).sum(axis=1) / c, (w * np.cos(arg)).sum(axis=1) / c

    def _envelope(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The seismic envelope (rise over the first 10 % of the period, strong motion to
        40 %, decay to zero at its end) and its derivative.  Rise and decay are quintic
        smoothsteps, so the envelope is twice continuously differentiable, across the
        period's wrap too: the rigid-body truth's angular acceleration has no spike."""
        p = self.period
        tau = np.mod(t, p) / p
        rise = np.clip(tau / 0.1, 0.0, 1.0)
        fall = np.clip((tau - 0.4) / 0.6, 0.0, 1.0)
        env = np.where(tau < 0.1, _smooth(rise), 1.0 - _smooth(fall))
        denv = np.where(tau < 0.1, _smooth_rate(rise) / 0.1, -_smooth_rate(fall) / 0.6) / p
        return env, denv

    def both(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(6, n) values and (6, n) time derivatives (per second)."""
        if self.profile == "sine":
            w = 2 * np.pi * self.base[:, None]
            arg = w * t[None, :] + self.phase[:, None]
            return np.sin(arg), w * np.cos(arg)
        if self.profile == "sweep":
            k = self.f_high / self.f_low
            tau = np.mod(t, self.period)
            ph = 2 * np.pi * self.f_low * self.period / math.log(k) * (
                k ** (tau / self.period) - 1.0)
            dph = 2 * np.pi * self.f_low * k ** (tau / self.period)
            arg = ph[None, :] + self.phase[:, None]
            return np.sin(arg), np.cos(arg) * dph[None, :]
        y, dy = self._sum(t)
        x = np.tanh(y)  # soft limit: |x| < 1 always
        dx = (1.0 - x * x) * dy
        if self.profile == "seismic":
            env, denv = self._envelope(t)
            return x * env[None, :], dx * env[None, :] + x * denv[None, :]
        return x, dx

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """(6, n): x, y, z translation then roll, pitch, yaw, each in [-1, 1]."""
        return self.both(t)[0]

    def rate(self, t: np.ndarray) -> np.ndarray:
        """(6, n): the time derivative of ``self(t)``, per second."""
        return self.both(t)[1]
