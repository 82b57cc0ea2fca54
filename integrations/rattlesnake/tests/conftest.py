"""Shared fixtures: the rocking table's channel table, frames of the plant with its truth."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")


@pytest.fixture(scope="session")
def channels():
    from quatd_rattlesnake.headless import Channels

    return Channels().table()


def plant_frames(seconds: float = 8.0, rate: int = 256, frame: int = 128, seed: int = 3,
                 level: float = 0.6, noise_g: float = 0.0, rock: float = 0.8):
    """Random virtual drives through the plant, frame by frame, as Rattlesnake's channels,
    plus ``rock`` volts of 2 Hz sine on the X and Y drives (the table rocks several
    degrees): (frames (channels × samples) list, truth list, sensors list)."""
    from quatd_rattlesnake.hardware import PlantConfig, channel_signal
    from quatd_rattlesnake.headless import Channels
    from quatd_rattlesnake.plant import RockingTable

    cfg = PlantConfig(noise_g=noise_g)
    table = RockingTable(cfg.table_spec(), rate)
    chans = Channels().table()
    rows, d = [], 0
    for ch in chans:
        fb = ch.feedback_device is not None
        rows.append(channel_signal(ch, d if fb else None))
        d += fb
    from scipy import signal

    rng = np.random.default_rng(seed)
    tmat = np.linalg.pinv(Channels.drive_transformation())
    frames, truths, sens = [], [], []
    n = int(seconds * rate / frame) * frame
    t = np.arange(n) / rate
    # random drives in the controller's band (a MIMO random drive is band-limited), and
    # the rocking
    b, a = signal.butter(4, 20.0 / (rate / 2))
    v = signal.lfilter(b, a, rng.normal(0.0, level, (n, 3)), axis=0)
    v[:, 0] += rock * np.sin(2 * np.pi * 2.0 * t)
    v[:, 1] += rock * np.cos(2 * np.pi * 2.0 * t)
    for i in range(n // frame):
        u = v[i * frame:(i + 1) * frame] @ tmat.T
        truth, s = table.step(u)
        out = np.zeros((len(rows), frame))
        for i, (kind, idx, axis, sign) in enumerate(rows):
            if kind == "accel":
                out[i] = sign * s[:, idx, axis]
            elif kind == "attitude":
                out[i] = sign * np.degrees(truth.angles[:, axis])
            elif kind == "drive":
                out[i] = u[:, idx]
        frames.append(out)
        truths.append(truth)
        sens.append(s)
    return frames, truths, sens
