"""The rocking table's truth, checked against derivations of its own (scipy only)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from quatd_rattlesnake.plant import G0, RockingTable, TableSpec, matrices, sensors


def test_modes_are_the_designed_ones():
    pm = matrices(TableSpec())
    f = pm.freqs_hz
    # rocking (roll, pitch) at 2.0 Hz about the ring's centre, bounce, yaw, horizontal
    assert abs(f[0] - 2.0) < 0.05 and abs(f[1] - 2.0) < 0.05
    rock = pm.shapes[:, 0] / np.abs(pm.shapes[:, 0]).max()
    assert np.abs(rock[3:5]).max() == 1.0 and np.abs(rock[:3]).max() < 0.05


def test_at_rest_every_sensor_reads_one_g_up():
    t = RockingTable(TableSpec(), 256.0)
    truth, s = t.step(np.zeros((64, 8)))
    np.testing.assert_allclose(s, np.broadcast_to([0.0, 0.0, 1.0], s.shape), atol=1e-12)
    np.testing.assert_allclose(truth.accel, 0.0, atol=1e-12)


def _drive(n, rate, seed=1):
    rng = np.random.default_rng(seed)
    # smooth drives (a few Hz) so finite differences of the outputs are accurate
    from scipy import signal

    b, a = signal.butter(4, 8.0 / (rate / 2))
    return signal.lfilter(b, a, rng.normal(0, 2.0, (n, 8)), axis=0)


def test_truth_is_consistent_with_its_own_trajectory():
    """a_O is the second derivative of O's position, ω_b is vec(Rᵀ Ṙ) of scipy's rotation,
    α_b its derivative: each by central differences of the recorded trajectory."""
    rate = 1024.0
    t = RockingTable(TableSpec(), rate)
    u = _drive(4096, rate)
    truth, _ = t.step(u)
    assert np.degrees(np.abs(truth.angles[:, :2]).max()) > 2.0  # it does rock
    dt = 1 / rate
    rot = Rotation.from_euler("XYZ", truth.angles)
    # ω_b from the rotation: Rᵀ(t) R(t+dt) ≈ exp([ω_b dt]×), central
    rel = (rot[:-2].inv() * rot[2:]).as_rotvec() / (2 * dt)
    np.testing.assert_allclose(truth.omega_b[1:-1], rel, atol=2e-3 * np.abs(rel).max())
    alpha_fd = (truth.omega_b[2:] - truth.omega_b[:-2]) / (2 * dt)
    np.testing.assert_allclose(truth.alpha_b[1:-1], alpha_fd,
                               atol=5e-3 * np.abs(alpha_fd).max())
    # the sensors: rotate each reading back to the world and remove its lever arm by hand
    pos = TableSpec().positions
    s = sensors(truth, pos)
    k = 2
    lever = (np.cross(truth.alpha_b, pos[k]) + np.cross(truth.omega_b,
                                                       np.cross(truth.omega_b, pos[k]))) / G0
    world = rot.apply(s[:, k] - lever) - [0.0, 0.0, 1.0]
    np.testing.assert_allclose(world, truth.accel, atol=1e-9)


def test_frames_join_without_a_seam():
    """Stepping in frames is stepping in one go (the state carried exactly)."""
    u = _drive(1024, 256.0, seed=4)
    a = RockingTable(TableSpec(), 256.0)
    whole, _ = a.step(u)
    b = RockingTable(TableSpec(), 256.0)
    parts = [b.step(u[i:i + 128])[0] for i in range(0, 1024, 128)]
    np.testing.assert_allclose(np.concatenate([p.accel for p in parts]), whole.accel,
                               rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.concatenate([p.angles for p in parts]), whole.angles,
                               rtol=1e-9, atol=1e-15)
