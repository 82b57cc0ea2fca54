"""Commissioning: the table's angle map, finding the controller's convention and the sensors'
mountings from data (``quatd.identify_convention``, ``quatd.rotation.mounting``).

Oracles: scipy's ``Rotation`` for every candidate's rotation and for the mountings'
quaternions, and the simulator's truth, built with matrices in the convention it was told to
send (``drivers/sim``), for what the doctor must find.
"""

from __future__ import annotations

import itertools
import math
import time
from pathlib import Path

import numpy as np
import pytest
from quatd.drivers.sim.source import SimSource
from scipy.spatial.transform import Rotation

import quatd
from quatd.rotation import identify as ident
from quatd.rotation import mounting
from quatd.rotation.rigid import mount_matrices
from quatd.stream.config import TableConfig
from tests.helpers import run_sim

ROOT = Path(__file__).resolve().parent.parent
POSITIONS = [[0.5, 0.5, 0.0], [-0.5, 0.5, 0.0], [-0.5, -0.5, 0.0], [0.5, -0.5, 0.3]]
ORDERS = ("xyz", "xzy", "yxz", "yzx", "zxy", "zyx")
SIGNS = list(itertools.product((1, -1), repeat=3))


# -- the table's angle map ------------------------------------------------------------------

@pytest.mark.parametrize("join", ["seq", "time"])
def test_a_controller_sending_other_columns_and_signs_is_corrected_exactly_once_mapped(
        join: str) -> None:
    table = {"order": "zxy", "angle_units": "deg", "angle_permutation": [2, 0, 1],
             "angle_signs": [-1, 1, -1], "gravity": 1.0}
    sim = {"gravity": 1.0, "controller_permutation": [2, 0, 1],
           "controller_signs": [-1, 1, -1]}
    assembler = {}
    if join == "time":
        sim |= {"attitude_rate_hz": 1024.0, "frames": "split"}
        assembler = {"join": "time"}
    _, out, truth = run_sim(table=table, sim=sim, assembler=assembler)
    assert len(out["seq"]) > 900
    joined = int(quatd.Status.INTERPOLATED | quatd.Status.EXTRAPOLATED)  # the time join's
    good = (out["status"].astype(np.int64) & ~joined) == 0
    assert good.mean() > 0.95
    # the published angles are (roll, pitch, yaw), not the columns as received
    if join == "seq":
        np.testing.assert_allclose(out["angles"][good], truth["angles"][good], atol=1e-12)
    if join == "seq":
        np.testing.assert_allclose(out["world"][good], truth["motion"][good], atol=1e-9)
    else:  # the time join extrapolates its attitude a fraction of a sample: the same
        # motion sent in the plain convention to a plain table is corrected the same
        plain = {k: v for k, v in sim.items() if not k.startswith("controller")}
        _, ref, _ = run_sim(table={"order": "zxy", "angle_units": "deg", "gravity": 1.0},
                            sim=plain, assembler=assembler)
        np.testing.assert_allclose(out["world"], ref["world"], atol=1e-12)
        np.testing.assert_allclose(out["world"][good], truth["motion"][good], atol=5e-3)


def test_without_the_map_the_same_controller_is_corrected_wrongly() -> None:
    """The check above can fail: the same stream with the identity map is far off."""
    sim = {"gravity": 1.0, "controller_permutation": [2, 0, 1],
           "controller_signs": [-1, 1, -1]}
    _, out, truth = run_sim(table={"gravity": 1.0}, sim=sim)
    assert np.max(np.abs(out["world"] - truth["motion"])) > 0.05


def test_received_angles_undo_the_map_exactly() -> None:
    t = TableConfig(angle_permutation=(1, 2, 0), angle_signs=(1, -1, -1))
    rpy = np.random.default_rng(0).normal(size=(50, 3))
    raw = t.received_angles(rpy)
    a = rpy.copy()
    quatd.rotation.kernel.map_angles(raw, len(raw), *t.angle_map)
    assert np.array_equal(raw, a)


@pytest.mark.parametrize("bad", [{"angle_permutation": [0, 0, 1]}, {"angle_signs": [1, 0, 1]},
                                 {"angle_permutation": [0, 1]}])
def test_a_bad_angle_map_is_refused_naming_the_key(bad: dict) -> None:
    from quatd.stream.config import ConfigError, validate

    with pytest.raises(ConfigError) as e:
        validate({"table": bad, "source": [{"driver": "sim"}], "sink": [{"driver": "memory"}]})
    assert f"table.{next(iter(bad))}" in str(e.value)


# -- candidates --------------------------------------------------------------------------

def test_the_1152_spellings_fall_into_576_classes_each_with_its_inverse() -> None:
    classes = ident.candidates()
    assert len(classes) == 576
    assert sum(len(c.names) for c in classes) == 1152
    by_name = {n: c for c in classes for n in c.names}
    # the article's example: the inverse of order xyz is order zyx with every angle negated
    assert by_name["xyz roll=+a0 pitch=+a1 yaw=+a2 rad inverse"] is \
        by_name["zyx roll=-a0 pitch=-a1 yaw=-a2 rad"]
    assert all(not c.inverse for c in classes), "every class has a spelling without inverse"


@pytest.mark.parametrize("order", ORDERS)
def test_every_candidate_is_the_rotation_scipy_gives_for_its_spelling(order: str) -> None:
    rng = np.random.default_rng(3)
    raw = rng.uniform(-0.5, 0.5, (20, 3))
    for c in ident.candidates():
        if c.order != order:
            continue
        scale = math.pi / 180 if c.angle_units == "deg" else 1.0
        rpy = np.stack([c.signs[i] * raw[:, c.permutation[i]] * scale for i in range(3)], 1)
        # order "abc" = R_a(θa) R_b(θb) R_c(θc): scipy's intrinsic upper-case sequence
        ref = Rotation.from_euler(order.upper(), rpy[:, ["xyz".index(a) for a in order]])
        np.testing.assert_allclose(c.rotation(raw), ref.as_matrix(), atol=1e-12)
        for name in c.names:  # every spelling of the class: the same rotation
            o, *cols, units = name.split()[:5]
            inv = name.endswith("inverse")
            p = tuple(int(x[-1]) for x in cols)
            s = tuple(1 if x.split("=")[1][0] == "+" else -1 for x in cols)
            alt = ident.Candidate(o, p, s, units, inv)
            np.testing.assert_allclose(alt.rotation(raw), c.rotation(raw), atol=1e-12)


def test_the_config_lines_of_a_candidate_configure_its_rotation() -> None:
    import tomllib

    rng = np.random.default_rng(5)
    raw = rng.uniform(-0.3, 0.3, (10, 3))
    v = rng.normal(size=(10, 3))
    for c in ident.candidates()[::37]:
        t = TableConfig(**tomllib.loads(c.config()))
        rpy = raw * t.angle_scale
        a = rpy.copy()
        if t.angle_map is not None:
            quatd.rotation.kernel.map_angles(a, len(a), *t.angle_map)
        got = quatd.correct(v, a, order=t.order)
        np.testing.assert_allclose(got, np.einsum("nij,nj->ni", c.rotation(raw), v),
                                   atol=1e-12)


# -- identification ----------------------------------------------------------------------

def _record(order: str, signs: tuple, units: str, inverse: bool, *, rigid: bool,
            seconds: float = 20.0, rate: float = 512.0, seed: int = 0, **sim: object):
    """A simulated record as received: (body vectors, angle columns, the sim)."""
    table = TableConfig(sensors=4, sample_rate_hz=rate, position=POSITIONS)
    opts = SimSource.Config(profile="seismic", duration_s=seconds, rotation_deg=8.0,
                            rotation_f_high_hz=2.0, accel_amplitude=0.1, seed=seed,
                            gravity=0.0 if rigid else 1.0, rigid=rigid, noise=0.0005,
                            quantize_bits=16, quantize_range=8.0, controller_order=order,
                            controller_signs=signs, controller_angle_units=units,
                            controller_inverse=inverse, **sim)
    src = SimSource(opts, table)
    _, _, body, angles = src.readings(0, int(seconds * rate))
    return body, angles, src


def _judge(res: ident.Identification, truth: str) -> str:
    """"first", "ambiguous" (the truth among the tied) or "wrong"."""
    if res.ambiguous:
        return "ambiguous" if any(truth in c.names for c in res.tied) else "wrong"
    return "first" if truth in res.best.names else "wrong"


@pytest.mark.slow
@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("rigid", [False, True], ids=["dc-gravity", "ac-positions"])
def test_all_192_conventions_are_found_or_honestly_ambiguous(rigid: bool, order: str) -> None:
    """6 orders (one test each, so that they run in parallel) × 8 sign patterns × 2 units × 2
    directions written by the simulator: never a wrong answer without "ambiguous"; with
    positions, always first.  Shorter records than the issue's (20 s at 512 Hz);
    ``benchmarks/commissioning.py`` runs its 60 s at 4096 Hz."""
    results = {"first": 0, "ambiguous": 0, "wrong": 0}
    for inverse in (False, True):
        body, _, src = _record(order, (1, 1, 1), "rad", inverse, rigid=rigid)
        rpy = src.truth(np.arange(body.shape[0]))["angles"]
        for signs, units in itertools.product(SIGNS, ("rad", "deg")):
            # the same motion sent in this case's columns: signs and units change only what
            # is sent (the sim's ``sent``, checked against a sim of the case itself below)
            case = SimSource(src.options.model_copy(update={
                "controller_signs": signs, "controller_angle_units": units}), src.table)
            angles = case.sent(rpy)
            res = quatd.identify_convention(body, angles, 512.0,
                                            POSITIONS if rigid else None)
            truth = ident.spell(order, (0, 1, 2), signs, units, inverse)
            verdict = _judge(res, truth)
            results[verdict] += 1
            assert verdict != "wrong", (truth, res.best.names, res.reason)
            if rigid:
                assert verdict == "first", (truth, res.reason)
                assert res.confidence > 0.5
    assert sum(results.values()) == 192 // len(ORDERS)
    if not rigid:  # gravity tells units, signs of the tilt, which column is which
        assert results["first"] + results["ambiguous"] == 192 // len(ORDERS)


def test_sent_is_what_a_sim_of_that_case_sends() -> None:
    body, angles, src = _record("yzx", (1, -1, 1), "deg", True, rigid=False, seconds=2.0)
    case = SimSource(src.options.model_copy(update={"controller_signs": (1, 1, 1),
                                                    "controller_angle_units": "rad"}),
                     src.table)
    body2, _, _ = _record("yzx", (1, 1, 1), "rad", True, rigid=False, seconds=2.0)
    np.testing.assert_array_equal(body, body2)  # signs and units do not change the physics
    rpy = case.truth(np.arange(len(angles)))["angles"]
    np.testing.assert_array_equal(src.sent(rpy), angles)


def test_a_dc_only_record_that_cannot_see_the_order_says_so_and_what_would() -> None:
    body, angles, _ = _record("xyz", (1, 1, 1), "rad", False, rigid=False)
    res = quatd.identify_convention(body, angles, 512.0)
    assert res.ambiguous and res.confidence == 0.0
    assert "two axes at once" in res.reason
    assert any("xyz roll=+a0 pitch=+a1 yaw=+a2 rad" in c.names for c in res.tied)


def test_roll_only_motion_is_ambiguous_or_right() -> None:
    body, angles, _ = _record("zyx", (1, -1, 1), "deg", True, rigid=True,
                              rotation_axes=(1.0, 0.0, 0.0))
    res = quatd.identify_convention(body, angles, 512.0, POSITIONS)
    verdict = _judge(res, ident.spell("zyx", (0, 1, 2), (1, -1, 1), "deg", True))
    assert verdict in ("first", "ambiguous")
    if verdict == "ambiguous":
        assert "a1, a2 moved less than 3°" in res.reason  # the columns that did not move


def test_bad_input_is_named() -> None:
    v = np.zeros((100, 2, 3))
    with pytest.raises(ValueError, match="angles: expected shape"):
        quatd.identify_convention(v, np.zeros((99, 3)), 100.0)
    with pytest.raises(ValueError, match="too short"):
        quatd.identify_convention(v + np.array([0, 0, 1]), np.zeros((100, 3)), 100.0)
    with pytest.raises(ValueError, match="neither check"):
        quatd.identify_convention(np.zeros((20000, 2, 3)), np.zeros((20000, 3)), 1000.0)
    nan = np.zeros((20000, 2, 3))
    nan[::3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        quatd.identify_convention(nan, np.zeros((20000, 3)), 1000.0)


# -- mountings ---------------------------------------------------------------------------

def test_matrix_quaternion_agrees_with_scipy() -> None:
    rots = Rotation.random(200, random_state=1)
    for r in rots:
        q = mounting.matrix_quaternion(r.as_matrix())
        ref = np.roll(r.as_quat(), 1)  # scipy is scalar-last
        ref = ref if ref[0] >= 0 else -ref
        np.testing.assert_allclose(q, ref, atol=1e-12)
    q = np.roll(rots.as_quat(), 1, axis=1)
    np.testing.assert_allclose(mount_matrices(q, len(q)), rots.as_matrix(), atol=1e-12)


def test_there_are_24_axis_aligned_mountings_and_their_words() -> None:
    mats = mounting.axis_aligned()
    assert len(mats) == 24
    assert len({m.tobytes() for m in mats}) == 24
    assert mounting.describe(np.eye(3)) == "aligned"
    swap = np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])  # x ↔ y, z inverted
    assert mounting.describe(swap) == "x and y swapped, z inverted"
    off = Rotation.from_euler("z", 5, degrees=True).as_matrix() @ swap
    assert mounting.describe(off) == "x and y swapped, z inverted, 5.0° off"


@pytest.mark.parametrize("rigid", [False, True], ids=["dc", "ac-positions"])
def test_each_of_the_24_mountings_with_5_degrees_more_is_recovered_to_half_a_degree(
        rigid: bool) -> None:
    mats = mounting.axis_aligned()
    extra = Rotation.from_rotvec(np.radians(5.0) * np.array([0.6, -0.48, 0.64])).as_matrix()
    worst = 0.0
    for i, m in enumerate(mats):
        true_m = m @ extra
        q = mounting.matrix_quaternion(true_m)
        mount = [{"quaternion": [1.0, 0, 0, 0]}] * 4
        mount = [*mount[:2], {"quaternion": list(q)}, mount[3]]
        # one compact array (every sensor reads the same translation) or a rigid one
        body, angles, _ = _record("xyz", (1, 1, 1), "rad", False, rigid=rigid,
                                  seconds=10.0, seed=i, sensor_mount=mount,
                                  sensitivity_spread=0.0)
        res = quatd.find_mountings(body, angles, 512.0, POSITIONS if rigid else None)
        got = res[2]
        assert not got.refused
        err = mounting.angle_between(got.matrix, true_m)
        worst = max(worst, err)
        assert err <= 0.5, (i, err, got.words)
        for j in (0, 1, 3):
            assert mounting.angle_between(res[j].matrix, np.eye(3)) <= 0.5
    assert worst > 0.0


def test_a_still_table_leaves_a_mounting_undetermined_and_says_so() -> None:
    body = np.tile([0.0, 0.0, 1.0], (5000, 3, 1)) + np.random.default_rng(0).normal(
        0, 1e-4, (5000, 3, 3))
    res = mounting.estimate_mounts(body)
    assert all(m.refused for m in res)
    assert "fewer than three directions" in res[0].refused


# -- quatd doctor ------------------------------------------------------------------------

def _commissioning(tmp: Path) -> Path:
    """config/commissioning.toml with its control socket in ``tmp``."""
    text = (ROOT / "config" / "commissioning.toml").read_text()
    path = tmp / "commissioning.toml"
    path.write_text(f'{text}\n[daemon]\ncontrol_socket = "{tmp / "q.sock"}"\n')
    return path


def _fixed(config: Path, lines: list[str], out: Path, **extra: object) -> Path:
    """``config`` with the ``[table]`` lines the doctor printed (``key = value``)."""
    import tomllib

    import tomli_w

    data = tomllib.loads(config.read_text())
    data["table"] |= tomllib.loads("\n".join(x.strip() for x in lines)) | extra
    out.write_text(tomli_w.dumps(data))
    return out


def _table_lines(report: list[str]) -> list[str]:
    i = next(i for i, x in enumerate(report) if x.endswith("Use in [table]:"))
    return report[i + 1:i + 5]


@pytest.mark.process
def test_the_doctor_finds_what_the_controller_sends_and_the_fixed_config_agrees(
        tmp_path: Path) -> None:
    import json

    from quatd.cli import main
    from tests.helpers import run_config

    config = _commissioning(tmp_path)
    report, png = tmp_path / "d.json", tmp_path / "d.png"
    # the configured source, 30 s of it (the sim runs faster than real time), recorded by
    # the doctor itself with a queue deep enough never to drop
    assert main(["doctor", "--live", "60", "--config", str(config), "--json", str(report),
                 "--png", str(png)]) == 1
    doc = json.loads(report.read_text())
    assert doc["verdict"] == "contradicted" and not doc["ambiguous"]
    best = doc["ranking"][0]
    # what config/commissioning.toml's simulated controller sends
    assert (best["order"], best["permutation"], best["signs"], best["angle_units"]) == (
        "zxy", [1, 0, 2], [-1, 1, 1], "deg")
    assert doc["confidence"] > 0.9 and doc["configured_rank"] > 100
    assert png.stat().st_size > 20_000
    # the lines it printed make the configuration agree, and correct to the truth
    fixed = _fixed(config, _table_lines(doc["report"]), tmp_path / "fixed.toml")
    assert main(["doctor", "--live", "60", "--config", str(fixed)]) == 0
    import tomllib

    data = tomllib.loads(fixed.read_text())
    data["sink"] = [{"driver": "memory"}]
    data["source"][0]["duration_s"] = 3.0
    p, out = run_config(data)
    truth = p.sources[0].truth(out["seq"])
    assert not out["status"].any()
    err = out["world"] - truth["motion"]  # 0.5 mg of noise, 16-bit readings
    assert np.sqrt(np.mean(err ** 2)) < 1e-3 and np.abs(err).max() < 5e-3


@pytest.mark.process
def test_the_doctor_reads_a_can_log_through_the_configured_layouts(
        tmp_path: Path, multicast_on_loopback) -> None:
    """A python-can log of a controller that sends roll with the wrong sign: found through
    the configuration's own DBC, nothing published (the sinks are left out)."""
    import tomllib

    import can
    import tomli_w
    from quatd.drivers.can.config import CanConfig
    from quatd.drivers.can.sender import CanReadingsSender

    from quatd.cli import main
    from tests.test_replay import _classic, _LoggedBus

    data, config = _classic(tmp_path)
    table = TableConfig.model_validate(data["table"])
    sim = SimSource(SimSource.Config(realtime=False, duration_s=20.0, gravity=1.0,
                                     rotation_deg=8.0, rotation_f_high_hz=2.0,
                                     accel_amplitude=0.1, controller_signs=(-1, 1, 1)), table)
    options = CanConfig.model_validate({k: v for k, v in data["source"][0].items()
                                        if k != "driver"})
    log = tmp_path / "controller.blf"
    _, t, body, angles = sim.readings(0, int(20.0 * table.sample_rate_hz))
    with can.Logger(str(log)) as logger:
        bus = _LoggedBus(logger)
        sender = CanReadingsSender(options, table, bus=bus)
        for s in range(len(t)):
            bus.now = 1_700_000_000.0 + t[s]
            sender.sample(s, t[s], body[s], *map(float, angles[s] / table.angle_scale))
    data["table"]["gravity"] = 1.0
    config.write_text(tomli_w.dumps(data))
    report = tmp_path / "d.json"
    rc = main(["doctor", str(log), "--config", str(config), "--json", str(report)])
    import json

    doc = json.loads(report.read_text())
    assert rc == 1 and doc["verdict"] == "contradicted", doc["report"]
    # DC sensors only: the order and yaw's sign may stay open, roll's sign may not
    for c in doc["tied"] or doc["ranking"][:1]:
        assert c["signs"][0] == -1 and c["permutation"][:2] == [0, 1]
    assert any(n == "zyx roll=-a0 pitch=+a1 yaw=+a2 rad"
               for c in (doc["tied"] or doc["ranking"][:1]) for n in c["names"])
    assert tomllib.loads(config.read_text()) == data  # the file is left as it was


@pytest.mark.process
def test_the_doctor_live_records_the_configured_source_and_publishes_nothing(
        tmp_path: Path) -> None:
    import socket
    import tomllib

    import tomli_w

    from quatd.cli import main

    data = tomllib.loads(_commissioning(tmp_path).read_text())
    control_loop = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    control_loop.bind(("127.0.0.1", 0))
    control_loop.setblocking(False)
    try:
        data["sink"] = [{"driver": "udp",
                         "address": f"127.0.0.1:{control_loop.getsockname()[1]}"}]
        config = tmp_path / "c.toml"
        config.write_text(tomli_w.dumps(data))
        assert main(["doctor", "--live", "60", "--config", str(config)]) == 1
        with pytest.raises(BlockingIOError):  # the configured sink never ran
            control_loop.recv(65536)
        # the same sink does publish when the configuration runs (the check can fail)
        # (with the doctor's deep queue: the sim runs faster than real time, and a writer
        # on a busy machine would drop, counted, making record exit 3)
        from quatd.service import doctor, recorder

        assert recorder.record(str(config), str(tmp_path / "r.zarr"), seconds=60,
                               queue_s=doctor.QUEUE_S) == 0
        assert control_loop.recv(65536)
    finally:
        control_loop.close()


@pytest.mark.process
def test_the_doctor_says_what_is_wrong_with_its_input(tmp_path: Path, capsys) -> None:
    from quatd.cli import main

    config = _commissioning(tmp_path)
    assert main(["doctor", str(tmp_path / "none.zarr"), "--config", str(config)]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["doctor", "--config", str(config)]) == 2
    short = tmp_path / "short.zarr"
    import tomllib

    import tomli_w

    data = tomllib.loads(config.read_text())
    data["source"][0]["duration_s"] = 1.0
    data["daemon"] = {"control_socket": str(tmp_path / "q.sock")}
    (tmp_path / "s.toml").write_text(tomli_w.dumps(data))
    assert main(["record", "--config", str(tmp_path / "s.toml"), "--out", str(short),
                 "--seconds", "30"]) == 0
    assert main(["doctor", str(short), "--config", str(config)]) == 2
    assert "record too short" in capsys.readouterr().out


def test_the_scoring_kernel_is_the_checks_written_out_in_numpy() -> None:
    """Both checks of the module doc computed plainly (scipy's matrices, ω from Rᵀ Ṙ)
    against the compiled kernel's per-batch scores (which builds ω from the angle rates)."""
    body, angles, _ = _record("yzx", (1, -1, 1), "deg", False, rigid=True, seconds=10.0)
    body = body + np.array([0.0, 0.0, 1.0])  # and gravity, for the gravity check
    prep = ident.prepare(body, angles, 512.0, np.asarray(POSITIONS), "g", None)
    score = ident._Scorer(prep, prep.trim, ("gravity", "rigid"))
    inner = slice(prep.trim, -prep.trim)
    truth = next(c for c in ident.candidates()
                 if ident.spell("yzx", (0, 1, 2), (1, -1, 1), "deg", False) in c.names)
    for c in [truth, *ident.candidates()[::41]]:
        got = score(c)
        scale = math.pi / 180 if c.angle_units == "deg" else 1.0
        for name, raw in (("gravity", prep.raw[c.angle_units + "/gravity"]),
                          ("rigid", prep.raw[c.angle_units])):
            rpy = np.stack([c.signs[i] * raw[:, c.permutation[i]] * scale for i in range(3)], 1)
            r = Rotation.from_euler(c.order.upper(),
                                    rpy[:, ["xyz".index(a) for a in c.order]]).as_matrix()
            if name == "gravity":
                e = prep.slow - prep.gravity * r[inner, 2, None, :]
            else:
                w, al = ident.body_rates(c, raw, prep.rate)
                w, al = w[inner, None, :], al[inner, None, :]
                p = np.asarray(POSITIONS)[None]
                lever = (np.cross(al, p) + np.cross(w, np.cross(w, p))) * prep.lever_scale
                d = prep.vectors - lever
                e = d - d.mean(axis=1, keepdims=True)
            per = np.mean(np.sum(e * e, axis=-1), axis=1)
            ref = np.bincount(prep.segment, per) / np.bincount(prep.segment)
            if name == "rigid":
                ref = ref / prep.diff_energy
            # ω from the angle rates and from Rᵀ Ṙ differ by their differencing errors,
            # which grow with the rotation rate: a wild candidate's (a unit misread) most
            near = ref < 1.0
            np.testing.assert_allclose(got[name][near], ref[near], rtol=1e-3, atol=1e-12)
            np.testing.assert_allclose(got[name], ref, rtol=0.05)


# -- the live convention check -----------------------------------------------------------

def _live(order: str, seconds: float, still_s: float, sim: dict | None = None,
          until=None, **check: object):
    """A real-time sim whose controller uses order xyz, corrected with ``order``, the
    convention check on: the pipeline's published arrays and the check's counters.
    ``until``: stop as soon as it holds for the check's counters (within ``seconds``)."""
    from quatd.stream.config import validate
    from quatd.stream.pipeline import Pipeline

    data = {"table": {"sensors": 4, "block_size": 32, "sample_rate_hz": 1024.0,
                      "order": order, "gravity": 1.0, "position": POSITIONS},
            # nice 0: the worker competes as the pipeline does (the suite runs beside
            # other tests on a machine busy beyond its cores, where a niced one decides late)
            "convention_check": {"enabled": True, "nice": 0, **check},
            "source": [{"driver": "sim", "realtime": True, "duration_s": seconds,
                        "rotation_deg": 8.0, "rotation_f_high_hz": 2.0,
                        "accel_amplitude": 0.2, "gravity": 1.0, "rigid": True,
                        "noise": 0.0005, "quantize_bits": 16, "quantize_range": 8.0,
                        "period_s": 10.0, "controller_order": "xyz", "still_s": still_s,
                        **(sim or {})}],
            "sink": [{"driver": "memory"}]}
    cfg, opts = validate(data)
    p = Pipeline.from_config(cfg, opts)
    p.open()
    try:
        if until is None:
            p.run(max_seconds=seconds + 30)
        else:
            end = time.monotonic() + seconds
            while not p.finished and time.monotonic() < end and not until(
                    p.stages[1].counters):
                p.step(0.05)
            p.flush()
    finally:
        p.close()
    out = p.sinks[0].arrays()
    return p, out, p.stages[1].counters


@pytest.mark.process
def test_a_wrong_order_raises_convention_suspect_within_5_s_of_motion_and_says_why() -> None:
    p, out, c = _live("zyx", 24.0, 12.0)
    truth = p.sources[0].truth(out["seq"])
    t = out["seq"] / 1024.0
    moving = t[np.argmax(np.degrees(np.abs(truth["angles"])).max(axis=1) > 1.0)]
    flagged = (out["status"] & quatd.Status.CONVENTION_SUSPECT) > 0
    assert flagged.any() and not flagged[t < moving].any(), "never while the table is still"
    raised = t[np.argmax(flagged)]
    assert raised - moving <= 5.0, (moving, raised)
    assert flagged[t > raised + 1.0].all(), "held once raised (hysteresis)"
    assert c["raised"] == 1 and c["suspect"] == 1 and c["state"] == "suspect"
    assert c["convention_health"] < 0.5 and c["misfit"] > 2.0
    assert "the configured zyx" in c["reason"] and "xyz" in c["best"], c["reason"]
    assert c["suspect_samples"] == int(flagged.sum())
    # the rest of the status word is the corrector's as ever: nothing else is set
    assert not (out["status"] & ~np.uint16(quatd.Status.CONVENTION_SUSPECT)).any()


@pytest.mark.process
def test_the_right_order_never_raises_it_and_a_still_table_gives_no_verdict() -> None:
    """40 s here; ``benchmarks/convention_check.py`` runs the issue's 10 minutes."""
    _, out, c = _live("xyz", 40.0, 5.0)
    assert not (out["status"] & quatd.Status.CONVENTION_SUSPECT).any()
    assert c["raised"] == 0 and c["fails"] == 0 and c["checks"] > 40, c
    assert c["convention_health"] > 0.5, c
    _, out, c = _live("zyx", 15.0, 30.0)  # still throughout: never a verdict
    assert c["checks"] == 0 and c["state"] == "still" and c["raised"] == 0, c
    assert not (out["status"] & quatd.Status.CONVENTION_SUSPECT).any()


@pytest.mark.process
def test_the_live_check_says_which_sensor_is_bolted_otherwise_than_configured() -> None:
    turned = [{"euler_deg": [0.0, 0.0, 0.0]}] * 4
    turned[2] = {"euler_deg": [0.0, 0.0, 90.0]}  # sensor 2 turned a quarter about z
    # until every sensor's mounting is found (every 4th check finds them; the first check
    # comes a window after the worker started, later on a machine busy beyond its cores)
    _, _, c = _live("xyz", 90.0, 0.0, sim={"sensor_mount": turned}, until=lambda c: all(
        c.get(f"sensor_{k}_misalignment_deg", -1.0) >= 0 for k in range(4)))
    assert c["checks"] > 0, c
    assert abs(c["sensor_2_misalignment_deg"] - 90.0) < 1.0, c
    assert all(c[f"sensor_{k}_misalignment_deg"] < 1.0 for k in (0, 1, 3)), c


def test_the_live_checks_averages_are_of_the_valid_samples_only() -> None:
    """The block path's box-car (compiled, over blocks that do not align with the boxes or
    the messages) against NumPy: each row the mean of its box's valid samples (status without the
    unusable bits, readings and angles finite: one NaN spoils no average), NaN when fewer
    than half are valid, the flag ORed into every sample's status."""
    from quatd.stream.health import _UNUSABLE, decimate

    rng = np.random.default_rng(7)
    k, step, rows = 2, 8, 12
    n = step * rows * 5
    accel, angles = rng.normal(size=(n, k, 3)), rng.normal(size=(n, 3))
    status = np.zeros(n, dtype=np.uint16)
    accel[rng.choice(n, 30, replace=False), rng.integers(k), rng.integers(3)] = np.nan
    angles[rng.choice(n, 10, replace=False), rng.integers(3)] = np.inf
    status[rng.choice(n, 20, replace=False)] = int(quatd.Status.INVALID_INPUT)
    status[rng.choice(n, 20, replace=False)] |= np.uint16(quatd.Status.GAP_BEFORE)  # usable
    for box in (3, 7):  # these two boxes as planned below, nothing else wrong in them
        rows_of = slice(step * box, step * box + step)
        accel[rows_of], angles[rows_of], status[rows_of] = 1.0 + box, -1.0 - box, 0
    status[step * 3:step * 3 + 5] = int(quatd.Status.HELD)  # a box of 3 valid: NaN
    status[step * 7 + 2:step * 7 + 6] = int(quatd.Status.STALE)  # of 4 valid: kept
    before = status.copy()
    width = 3 * k + 3
    message = np.zeros((rows, width))
    sums, state = np.zeros(width), np.zeros(3, dtype=np.int64)
    sent, r = [], 0
    # blocks across the boxes' and the messages' edges (a block of 40 rows fills one
    # message and starts the next: each is sent whole)
    for size in itertools.cycle((24, 7, 40, 1, 96)):
        m, at = min(size, n - r), 0
        while at := decimate(accel[r:r + m], angles[r:r + m], status[r:r + m], at, m, step,
                             sums, state, message, 512, _UNUSABLE, step // 2):
            sent.append(message.copy())
        r += m
        if r == n:
            break
    got = np.concatenate(sent)
    flat = np.concatenate([accel.reshape(n, -1), angles], axis=1).reshape(-1, step, width)
    valid = ((before & _UNUSABLE) == 0) & np.isfinite(flat.reshape(n, width)).all(axis=1)
    valid = valid.reshape(-1, step)
    count = valid.sum(axis=1)
    want = np.where(valid[..., None], flat, 0.0).sum(axis=1) / np.maximum(count, 1)[:, None]
    want[count < step // 2] = np.nan
    assert 3 in count and 4 in count and (count == step).any()
    np.testing.assert_allclose(got, want, rtol=1e-12, equal_nan=True)
    assert np.isnan(got[3]).all() and np.isfinite(got[7]).all()
    assert np.array_equal(status, before | 512)


def test_the_convention_check_refuses_a_time_join_naming_the_key() -> None:
    from quatd.stream.config import ConfigError, validate

    with pytest.raises(ConfigError, match="convention_check: needs join"):
        validate({"convention_check": {"enabled": True}, "assembler": {"join": "time"},
                  "source": [{"driver": "sim"}], "sink": [{"driver": "memory"}]})


@pytest.mark.process
def test_a_record_with_a_gap_is_scored_on_its_longest_stretch_and_says_so(
        tmp_path: Path, capsys) -> None:
    import tomllib

    import xarray as xr

    from quatd.cli import main
    from tests.helpers import run_config

    config = _commissioning(tmp_path)
    data = tomllib.loads(config.read_text())
    data["sink"] = [{"driver": "memory"},
                    {"driver": "record", "path": str(tmp_path / "r.zarr"), "queue_s": 60.0}]
    run_config(data)
    ds = xr.open_zarr(tmp_path / "r.zarr")
    n = ds.sizes["time"]
    assert n == 30 * 1024
    cut = ds.isel(time=np.r_[0:4000, 4100:n]).load()  # 100 samples lost after the 4000th
    for v in cut.variables.values():
        v.encoding.clear()
    cut.to_zarr(tmp_path / "gap.zarr", mode="w")
    assert main(["doctor", str(tmp_path / "gap.zarr"), "--config", str(config)]) == 1
    out = capsys.readouterr().out
    assert "1 gap(s) in the counter; scored the longest stretch without one: samples " \
           f"4100..{n - 1}" in out, out
    assert "found: zxy roll=-a1 pitch=+a0 yaw=+a2 deg" in out
