"""The rigid-body transformation against an oracle built without quatd: scipy ``Rotation``
for the attitude, ω and α from the analytic trajectory (Euler rates through scipy's
elementary rotations, α by a 4th-order central difference of that analytic ω with a step of
10 µs), and the readings of each sensor from the rigid-body identity."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import quatd
from quatd.rotation.rigid import G0, make_geometry

RATE = 4096.0
RING = 0.6 * np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], dtype=float)
SQUARE = 0.75 * np.array([[1, 1, 0], [-1, 1, 0], [-1, -1, 0], [1, -1, 0]], dtype=float)


class Trajectory:
    """Seismic-like motion: each angle and each translation a band-limited sum of sines
    (rotations 0.3–3 Hz, peak 12°; translation 0.5–20 Hz, peak 0.5 g) under a smooth
    sin² envelope over ``seconds``.  Everything analytic in t."""

    def __init__(self, seconds: float, seed: int = 1) -> None:
        rng = np.random.default_rng(seed)
        self.T = seconds
        self.fr = rng.uniform(0.3, 3.0, (3, 12))
        self.pr = rng.uniform(0, 2 * np.pi, (3, 12))
        self.ft = rng.uniform(0.5, 20.0, (3, 24))
        self.pt = rng.uniform(0, 2 * np.pi, (3, 24))
        t = np.arange(int(seconds * RATE)) / RATE
        self.kr = np.radians(12.0) / np.abs(self._sines(t, self.fr, self.pr)[0]).max(axis=1)
        self.kt = 0.5 / np.abs(self._sines(t, self.ft, self.pt)[0]).max(axis=1)

    def _env(self, t):
        s = np.sin(np.pi * t / self.T)
        return s * s, 2 * s * np.cos(np.pi * t / self.T) * np.pi / self.T

    def _sines(self, t, f, p):
        """Envelope × Σ sin, and its time derivative, (3, n) each."""
        arg = 2 * np.pi * f[:, :, None] * t[None, None, :] + p[:, :, None]
        y = np.sin(arg).sum(axis=1)
        dy = (2 * np.pi * f[:, :, None] * np.cos(arg)).sum(axis=1)
        e, de = self._env(t)
        return e * y, de * y + e * dy

    def angles(self, t):
        a, da = self._sines(t, self.fr, self.pr)
        return (self.kr[:, None] * a).T, (self.kr[:, None] * da).T  # (n, 3) rad, rad/s

    def accel(self, t):
        """World-frame acceleration of the reference point, g (gravity not included)."""
        a, _ = self._sines(t, self.ft, self.pt)
        return (self.kt[:, None] * a).T

    def omega_body(self, t):
        """ω_b for R = Rx(α)·Ry(β)·Rz(γ) (order "body" = scipy "XYZ"):
        ω_b = Rzᵀ Ryᵀ e_x α̇ + Rzᵀ e_y β̇ + e_z γ̇."""
        ang, rates = self.angles(t)
        ry = Rotation.from_euler("y", ang[:, 1:2])
        rz = Rotation.from_euler("z", ang[:, 2:3])
        ex, ey, ez = np.eye(3)
        return ((rz.inv() * ry.inv()).apply(ex * rates[:, :1]) + rz.inv().apply(
            ey * rates[:, 1:2]) + ez * rates[:, 2:3])

    def alpha_body(self, t, h: float = 1e-5):
        w = self.omega_body
        return (-w(t + 2 * h) + 8 * w(t + h) - 8 * w(t - h) + w(t - 2 * h)) / (12 * h)


def truth(tr: Trajectory, positions: np.ndarray, seconds: float) -> dict:
    t = np.arange(int(seconds * RATE)) / RATE
    ang, _ = tr.angles(t)
    rot = Rotation.from_euler("XYZ", ang)
    w, al = tr.omega_body(t), tr.alpha_body(t)
    spec = tr.accel(t) + np.array([0.0, 0.0, 1.0])  # specific force at O, world, g
    lev = (np.cross(al[:, None, :], positions[None]) + np.cross(
        w[:, None, :], np.cross(w[:, None, :], positions[None]))) / G0  # (n, K, 3) g
    body = rot.inv().apply(spec)[:, None, :] + lev
    return {"angles": ang, "body": body, "spec": spec, "alpha_w": rot.apply(al),
            "omega_w": rot.apply(w), "lever_mag": np.linalg.norm(lev, axis=2)}


@pytest.mark.parametrize(("name", "positions"), [("ring 0.6 m", RING), ("square 1.5 m", SQUARE)])
def test_dof_lever_and_residuals_against_scipy(name, positions):
    seconds = 4.0
    tr = Trajectory(seconds)
    tt = truth(tr, positions, seconds)
    r = quatd.rigid_body(tt["body"], tt["angles"], positions, order="body", rate_hz=RATE,
                         gravity=1.0, units="g")
    skip = 3  # the first samples have no history for ω (their ω is from the samples after)
    removes = tt["lever_mag"][skip:].max()  # the tangential + centripetal terms, g
    lin = np.abs(r.dof[skip:, :3] - (tt["spec"][skip:] - [0, 0, 1])).max()
    ang = np.abs(r.dof[skip:, 3:] - tt["alpha_w"][skip:]).max()
    peak_alpha = np.abs(tt["alpha_w"]).max()
    lev = np.abs(r.lever[skip:] - r.dof[skip:, None, :3]).max()
    print(f"{name}: removes up to {removes:.3f} g; dof linear error {lin:.2e} g "
          f"({lin / removes:.1e} of it), angular {ang:.2e} rad/s² ({ang / peak_alpha:.1e} of "
          f"the peak {peak_alpha:.1f}), lever vs dof {lev:.2e} g, residual max "
          f"{np.nanmax(r.residual[skip:]):.2e} g, omega error "
          f"{np.abs(r.omega[skip:] - tt['omega_w'][skip:]).max():.2e} rad/s")
    assert removes > 0.05  # the terms are not small: the test is not vacuous
    assert lin <= 1e-3 * removes
    assert ang <= 0.01 * peak_alpha
    assert lev <= 1e-3 * removes
    assert np.nanmax(r.residual[skip:]) <= 1e-4
    assert not r.inconsistent.any()
    # each sensor's world value (quatd's world channel) is off the reference point by the
    # very terms dof removes
    rot = Rotation.from_euler("XYZ", tt["angles"])
    world = np.stack([rot.apply(tt["body"][:, m]) for m in range(4)], axis=1)
    off = np.linalg.norm(world - tt["spec"][:, None], axis=2)
    np.testing.assert_allclose(off, tt["lever_mag"], atol=1e-9)


def test_m_per_s2_and_measured_omega_give_the_same_motion():
    seconds = 1.0
    tr = Trajectory(seconds, seed=4)
    tt = truth(tr, SQUARE, seconds)
    t = np.arange(int(seconds * RATE)) / RATE
    g = quatd.rigid_body(tt["body"], tt["angles"], SQUARE, rate_hz=RATE, units="g")
    m = quatd.rigid_body(tt["body"] * G0, tt["angles"], SQUARE, omega=tr.omega_body(t),
                         units="m/s^2")
    np.testing.assert_allclose(m.dof[3:, :3] / G0, g.dof[3:, :3], atol=1e-6)
    np.testing.assert_allclose(m.dof[:, 3:], tt["alpha_w"], rtol=0, atol=1e-6 * G0)


def _faulty(fault: str, body: np.ndarray, bad: int) -> np.ndarray:
    body = body.copy()
    if fault == "x polarity":
        body[:, bad, 0] *= -1
    elif fault == "mount 90° about z":
        body[:, bad, :2] = np.stack([-body[:, bad, 1], body[:, bad, 0]], axis=1)
    elif fault == "y stuck at 0":
        body[:, bad, 1] = 0.0
    else:
        body[:, bad, 2] = 0.0
    return body


@pytest.mark.parametrize("positions", [RING, SQUARE], ids=["ring", "square"])
@pytest.mark.parametrize("fault", ["x polarity", "mount 90° about z", "y stuck at 0"])
def test_one_bad_sensor_and_only_it_is_flagged(fault, positions):
    """Flagged within one block (8 samples) of the fault first showing (the motion starts
    from rest: a flipped axis reading zero is no fault yet) and on every sample after,
    nothing else flagged ever: a found sensor stays flagged (``hold_samples``) through the
    instants its error passes through zero."""
    tt = truth(Trajectory(2.0, seed=2), positions, 2.0)
    bad = 2
    body = _faulty(fault, tt["body"], bad)
    r = quatd.rigid_body(body, tt["angles"], positions, rate_hz=RATE, units="g",
                         residual_limit=0.01, hold_samples=4096)
    shows = np.flatnonzero(np.linalg.norm(body[:, bad] - tt["body"][:, bad], axis=1) > 0.02)
    onset = int(shows[0])
    assert onset < 0.5 * RATE  # the fault shows early in the run: the test is not vacuous
    assert np.isin(r.inconsistent, [0, 1 << bad]).all()  # never another sensor
    np.testing.assert_array_equal(r.inconsistent[onset + 8:], 1 << bad)


def test_a_z_fault_of_a_planar_array_is_detected_but_not_placed():
    """Coplanar sensors' z equations (u_z, α_x, α_y from K z readings) have K − 3
    redundancies: with four, one, so any single z error looks the same.  Detected: every
    sensor flagged; never a wrong single sensor."""
    tt = truth(Trajectory(2.0, seed=2), SQUARE, 2.0)
    r = quatd.rigid_body(_faulty("z stuck at 0", tt["body"], 2), tt["angles"], SQUARE,
                         rate_hz=RATE, units="g", residual_limit=0.01, hold_samples=4096)
    flagged = r.inconsistent[8:]
    assert (flagged != 0).mean() > 0.95
    assert not np.isin(flagged, [1, 2, 8]).any()  # never one of the good sensors alone


def test_a_missing_sensor_is_fitted_without_and_geometry_is_checked():
    tr = Trajectory(1.0, seed=3)
    tt = truth(tr, RING, 1.0)
    body = tt["body"].copy()
    body[100:110, 1] = np.nan
    r = quatd.rigid_body(body, tt["angles"], RING, rate_hz=RATE, units="g", gravity=1.0)
    rows = slice(100, 110)
    assert np.isnan(r.residual[rows, 1]).all() and np.isnan(r.lever[rows, 1]).all()
    np.testing.assert_allclose(r.dof[rows, :3], tt["spec"][rows] - [0, 0, 1], atol=1e-5)
    with pytest.raises(ValueError, match="one line"):
        make_geometry(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]))
    with pytest.raises(ValueError, match="at least three"):
        make_geometry(RING[:2])
    assert make_geometry(RING).condition > 1.0


# --- the stage in a pipeline, against the simulator's rigid-body truth -----------------------

SQUARE_CFG = SQUARE.tolist()


def _rigid_pipeline(order: str = "body", block: int = 8, **rigid):
    from quatd.stream.config import validate
    from quatd.stream.pipeline import Pipeline

    cfg, opts = validate({
        "table": {"sensors": 4, "block_size": block, "sample_rate_hz": RATE,
                  "position": SQUARE_CFG, "gravity": 1.0, "order": order},
        "rigid_body": {"enabled": True, "hold_s": 0.5, **rigid},
        "source": [{"driver": "sim", "realtime": False, "duration_s": 2.0, "rigid": True,
                    "rotation_f_high_hz": 2.0, "rotation_deg": 12.0, "gravity": 1.0}],
        "sink": [{"driver": "memory"}]})
    p = Pipeline.from_config(cfg, opts)
    p.open()
    return p


@pytest.mark.parametrize("order", ["body", "world", "zxy"])
def test_the_stage_matches_the_simulators_rigid_truth(order):
    p = _rigid_pipeline(order)
    p.run(max_seconds=60)
    p.close()
    out = p.sinks[0].arrays()
    tr = p.sources[0].truth(out["seq"])
    s = slice(3, None)
    ref = tr["dof"][s, :3] - [0, 0, 1.0]
    removes = np.abs(tr["world"][s] - tr["dof"][s, None, :3]).max()
    assert removes > 0.05 and len(out["seq"]) == 2 * RATE
    assert np.abs(out["dof"][s, :3] - ref).max() <= 1e-3 * removes
    assert np.abs(out["dof"][s, 3:] - tr["dof"][s, 3:]).max() <= 0.01 * np.abs(
        tr["dof"][:, 3:]).max()
    assert np.abs(out["omega"][s] - tr["omega"][s]).max() <= 1e-3 * np.abs(tr["omega"]).max()
    assert np.abs(out["lever"][s] - ref[:, None]).max() <= 1e-3 * removes
    assert np.nanmax(out["residual"][s]) <= 1e-4
    assert not (out["status"] & quatd.Status.SENSOR_INCONSISTENT).any()


def _push(p, seq: np.ndarray, body: np.ndarray, angles: np.ndarray) -> dict:
    """Readings into ``p`` as a source pushes them, 64 samples at a time; the memory sink's
    arrays after the last block."""
    for i in range(0, len(seq), 64):
        p.assembler.samples(seq[i:i + 64], seq[i:i + 64] / RATE, body[i:i + 64],
                            angles[i:i + 64])
        p.pool.drain()
    p.flush()
    return p.sinks[0].arrays()


def test_the_stage_flags_a_bad_sensor_within_one_block_and_counts_it():
    """Readings pushed as a source would, sensor 1's x polarity flipped from sample 2000:
    from the block after, every sample has SENSOR_INCONSISTENT and names sensor 1 alone."""
    p = _rigid_pipeline()
    src = p.sources[0]
    seq = np.arange(int(2 * RATE))
    tr = src.truth(seq)
    body = tr["body"].copy()
    body[2000:, 1, 0] *= -1
    out = _push(p, seq, body, tr["angles"])
    flagged = (out["status"] & quatd.Status.SENSOR_INCONSISTENT) != 0
    assert not flagged[:2000].any()
    assert flagged[2008:].all() and np.all(out["inconsistent"][2008:] == 1 << 1)
    c = p.stages[1].counters
    assert c["inconsistent"] == flagged.sum() == c["sensor_1_inconsistent"]
    assert set(c) == {"inconsistent", "sensor_1_inconsistent"}


@pytest.mark.process
def test_check_config_refuses_a_geometry_without_six_dof_and_notes_its_condition(tmp_path):
    import subprocess
    import sys

    def check(position, **rb):
        f = tmp_path / "c.toml"
        rbl = "".join(f"{k} = {v!r}\n".replace("'", '"') for k, v in rb.items())
        f.write_text(f"[table]\nsensors = {len(position)}\nposition = {position}\n"
                     f"[rigid_body]\nenabled = true\n{rbl}[[source]]\ndriver = \"sim\"\n"
                     "[[sink]]\ndriver = \"memory\"\n")
        return subprocess.run([sys.executable, "-m", "quatd.cli", "check-config", str(f)],
                              capture_output=True, text=True, timeout=60)

    r = check([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    assert r.returncode == 2 and "rigid_body: the sensors lie on one line" in r.stdout
    r = check([[0.0, 0, 0], [1.0, 0, 0]])
    assert r.returncode == 2 and "at least three" in r.stdout
    r = check(SQUARE_CFG)
    assert r.returncode == 0, r.stdout
    assert "rigid_body: 4 sensors, the geometry's condition number" in r.stdout


def test_the_block_passes_agree_with_the_scalar_rows():
    """The stage's vectorised passes (``rigid_kernel``) against the library's scalar rows on
    the same readings: clean blocks, a reading missing mid-block, then a sensor's polarity
    flipped (the passes hand over from that row on, and every block after while it is
    held).  Same flags; values to a few roundings."""
    p = _rigid_pipeline(block=64)
    src = p.sources[0]
    seq = np.arange(4096)
    tr = src.truth(seq)
    body = tr["body"].copy()
    body[1000, 2, 1] = np.nan
    body[3000:, 1, 0] *= -1
    out = _push(p, seq, body, tr["angles"])
    stage = p.stages[1]
    whole, finished = stage.scalar_blocks
    # the first block (no history), the blocks from the flip on: the rest on the passes
    assert whole == 1 + (4096 - 3008) // 64 and finished == 2
    ref = quatd.rigid_body(body, tr["angles"], SQUARE, rate_hz=RATE, gravity=1.0, units="g",
                           hold_samples=stage.hold)
    np.testing.assert_array_equal(out["inconsistent"], ref.inconsistent)
    for name in ("dof", "omega", "lever", "residual"):
        np.testing.assert_allclose(out[name], getattr(ref, name), rtol=1e-12, atol=1e-12,
                                   err_msg=name)
    assert np.isnan(out["residual"][1000, 2]) and np.isfinite(out["dof"][1000]).all()


def test_the_passes_take_the_attitude_as_quaternions_too():
    """The time join hands the stage quaternions (slerped) instead of angles: the same
    motion as scipy quaternions gives the same outputs as the angles do."""
    from quatd.rotation import rigid_kernel
    from quatd.rotation.conventions import parse_order
    from quatd.rotation.rigid import mount_matrices

    tr = Trajectory(0.5, seed=7)
    tt = truth(tr, SQUARE, 0.5)
    n, k = 64, 4
    geo = make_geometry(SQUARE, "g")
    quats = Rotation.from_euler("XYZ", tt["angles"]).as_quat()[:, [3, 0, 1, 2]]
    got = {}
    for use_quat, att in ((False, tt["angles"]), (True, quats)):
        plan = rigid_kernel.make_plan(geo, mount_matrices(None, k), parse_order("body"),
                                      1 / RATE, 1.0, 0.02, 0, 0, 0, 256, use_quat)
        work, iwork = rigid_kernel.make_work(k, n)
        outs = [np.zeros((len(att), 6)), np.zeros((len(att), 3)), np.zeros((len(att), k, 3)),
                np.zeros((len(att), k))]
        inc = np.zeros(len(att), dtype=np.uint64)
        for i in range(0, len(att) - n + 1, n):
            s = slice(i, i + n)
            rigid_kernel.rigid_block_packed(
                np.ascontiguousarray(att[s]), np.ascontiguousarray(tt["body"][s]),
                np.zeros(n, dtype=np.uint16), n, plan, work, iwork, *(o[s] for o in outs),
                inc[s])
        assert iwork[2 * k + rigid_kernel.SCALAR_BLOCKS] == 1  # the first block only
        got[use_quat] = outs
    for a, b in zip(got[False], got[True], strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    assert np.abs(got[True][0][3:, :3] - (tt["spec"][3:] - [0, 0, 1])).max() < 1e-6


# --- what the sensors' noise does (issue 31: the geometry's limit, the residual's) ----------


def test_the_noise_figures_against_scipy_and_monte_carlo():
    """``gain`` is each output's rms per unit of sensor noise and ``residual_need`` the
    limit a healthy sensor passes once in 1/p samples: checked by pushing Gaussian noise
    through the fit itself (``quatd.rigid_body``, no motion), and the χ²₃ quantile against
    scipy's."""
    from scipy.stats import chi2

    from quatd.rotation import rigid

    for p in (1e-3, 1e-6, 1e-12):
        assert rigid._chi3_isf(p) == pytest.approx(chi2(3).isf(p), rel=1e-9)
    rng = np.random.default_rng(11)
    n, sigma = 200_000, 0.004
    for pos in (RING, SQUARE, np.array([[0, 0, 0], [1, 0, 0], [2, 0.15, 0.0]])):
        geo = make_geometry(pos, "g")
        noise = rng.normal(0.0, sigma, (n, len(pos), 3))
        r = quatd.rigid_body(noise, np.zeros((n, 3)), pos, rate_hz=RATE, units="g",
                             residual_limit=1e9)
        rms = np.sqrt(np.mean(r.dof ** 2, axis=0))
        np.testing.assert_allclose(rms, geo.gain * sigma, rtol=0.02)
        # the residual's tail: at p = 1e-3 the limit the bound gives is passed at most that
        # often by any sensor, and not far less by the worst (the bound is its own block's)
        lim = math.sqrt(rigid._chi3_isf(1e-3)) * sigma * math.sqrt(geo.weight)
        worst = (r.residual > lim).mean(axis=0).max()
        print(f"{len(pos)} sensors: weight {geo.weight:.3f}, worst sensor passes the "
              f"1e-3 limit on {worst:.2e} of samples")
        assert 0.05e-3 < worst < 1.2e-3, worst  # a bound, not far from the worst


@pytest.mark.process
def test_check_config_says_the_noise_the_rigid_stage_assumes(tmp_path):
    """The geometry's angular noise, the residual limit and the noise it holds are noted; a
    noise not given is warned of; a geometry whose angular outputs would be noise is
    refused with the limit and why (``tests/testcases/rigid_geometry_noise`` has the
    issue's)."""
    import subprocess
    import sys

    def check(position, **rb):
        f = tmp_path / "c.toml"
        rbl = "".join(f"{k} = {v!r}\n" for k, v in rb.items())
        f.write_text(f"[table]\nsensors = {len(position)}\nposition = {position}\n"
                     f"[rigid_body]\nenabled = true\n{rbl}[[source]]\ndriver = \"sim\"\n"
                     "[[sink]]\ndriver = \"memory\"\n")
        return subprocess.run([sys.executable, "-m", "quatd.cli", "check-config", str(f)],
                              capture_output=True, text=True, timeout=60)

    r = check(SQUARE_CFG, noise=0.002)
    assert r.returncode == 0 and not [x for x in r.stdout.splitlines() if "warning:" in x]
    assert "at noise 0.002 g rms per axis the angular outputs carry up to" in r.stdout
    r = check(SQUARE_CFG)
    assert r.returncode == 0 and "warning: rigid_body.noise: not given" in r.stdout
    near = [[0.0, 0, 0], [1.0, 0, 0], [2.0, 0.15, 0]]
    assert check(near, noise=0.001).returncode == 0
    r = check(near, noise=0.0015)  # 1.5 mg: rx 0.24 rad/s² rms, above 0.2
    assert r.returncode == 2 and "rx carries 0.24 rad/s² rms" in r.stdout, r.stdout
    r = check(near, noise=0.0015, max_angular_accel=20.0)  # a table that turns faster
    assert r.returncode == 0, r.stdout
