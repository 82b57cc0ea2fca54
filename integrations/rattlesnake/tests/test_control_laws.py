"""The control laws the headless runs use, against the plant (scipy): the transient law's
drive reproduces the reference through the rocking table, and its correction reduces the
error; the random law's drive CPSD gives the specification through the model it is given."""

from __future__ import annotations

import numpy as np

from quatd_rattlesnake.headless import Channels, RandomSettings, TransientSettings
from quatd_rattlesnake.plant import G0, RockingTable, TableSpec, matrices


def plant_frf(f: np.ndarray) -> np.ndarray:
    """(lines, 3, 3) world X, Y, Z at O (g) per virtual drive volt, exact (the model's)."""
    spec = TableSpec()
    pm = matrices(spec)
    tp = np.linalg.pinv(Channels.drive_transformation())
    wa = 2 * np.pi * spec.actuator_hz
    out = np.zeros((f.size, 3, 3), dtype=complex)
    for i, fi in enumerate(f):
        w = 2 * np.pi * fi
        act = wa * wa / (wa * wa - w * w + 2j * 0.7 * wa * w)
        hd = np.linalg.solve(pm.K - w * w * pm.M + 1j * w * pm.C, pm.B) @ tp
        out[i] = -w * w * hd[:3] / G0 * act
    return out


def respond(drive: np.ndarray, periods: int = 4) -> np.ndarray:
    """The table's world X, Y, Z over the last period of ``drive`` played repeatedly."""
    t = RockingTable(TableSpec(), 256.0)
    tp = np.linalg.pinv(Channels.drive_transformation())
    u = np.tile(drive, periods).T @ tp.T
    truth, _ = t.step(u)
    return truth.accel[-drive.shape[1]:].T


def test_transient_law_reproduces_the_reference_and_corrects_itself():
    from quatd_rattlesnake.transient_law import closed_loop_transient

    s = TransientSettings()
    ref = s.reference()
    df = s.sample_rate / s.samples_per_frame
    frf = plant_frf(np.arange(s.samples_per_frame // 2 + 1) * df)
    args = (s.sample_rate, ref, df, frf, None, None, None, None, None, 24, 24, 1, "0.7")
    d1 = closed_loop_transient(*args, None, None)
    y1 = respond(d1)
    rms = np.sqrt((ref ** 2).mean(1))
    e1 = np.sqrt(((y1 - ref) ** 2).mean(1)) / rms
    assert e1.max() < 0.08, e1            # the model's lines, interpolated: close already
    d2 = closed_loop_transient(*args, d1, y1)
    e2 = np.sqrt(((respond(d2) - ref) ** 2).mean(1)) / rms
    assert np.all(e2 < 0.7 * e1), (e1, e2)


def test_transient_generator_corrects_only_from_repetitions_played_whole():
    """The law Rattlesnake runs: a repetition found in a stop's ramp down (part of the
    drive, then zeros; or the drive ramped down over its last second) is not used, nor
    the first repetition of a drive (a start's level ramp and start-up); a later one
    played whole is."""
    from quatd_rattlesnake.transient_law import (
        closed_loop_transient,
        closed_loop_transient_generator,
    )

    s = TransientSettings()
    ref = s.reference()
    df = s.sample_rate / s.samples_per_frame
    frf = plant_frf(np.arange(s.samples_per_frame // 2 + 1) * df)
    args = (s.sample_rate, ref, df, frf, None, None, None, None, None, 24, 24, 1, "0.7")
    g = closed_loop_transient_generator()
    next(g)
    d1 = g.send((*args, None, None))
    np.testing.assert_allclose(d1, closed_loop_transient(*args, None, None))
    y1 = respond(d1)
    cut = d1.copy()
    cut[:, cut.shape[1] // 3:] = 0.0          # a third of it, then the stop
    fade = d1 * np.clip((d1.shape[1] - np.arange(d1.shape[1])) / s.sample_rate, 0, 1)
    for partial in (cut, fade):               # the stop's ramp down, from 1 s before the end
        assert g.send((*args, partial, respond(partial))) is d1
    start_up = respond(d1, periods=1)         # the table from rest: its first repetition
    assert np.sqrt(((start_up - y1) ** 2).mean()) > 0.1 * np.sqrt((y1 ** 2).mean())
    assert g.send((*args, d1, start_up)) is d1   # d1's first repetition: not used
    d2 = g.send((*args, d1, y1))              # its second, played whole: corrected
    np.testing.assert_allclose(d2, closed_loop_transient(*args, d1, y1))
    # a later repetition of the same start (d1 still playing after d2 was given): used
    assert g.send((*args, d1, y1)) is not d2


def test_random_law_gives_the_specification_through_its_model():
    from quatd_rattlesnake.control_law import closed_loop_pseudoinverse

    s = RandomSettings()
    spec = s.spectrum()
    frf = plant_frf(s.frequencies())
    g = closed_loop_pseudoinverse()
    next(g)
    drive = g.send((spec, None, None, frf, None, None, None, None, None, 0, 10, "", None,
                    None))
    got = frf @ drive @ np.conj(np.transpose(frf, (0, 2, 1)))
    band = np.real(spec[:, 0, 0]) > 0
    np.testing.assert_allclose(np.real(np.einsum("fii->fi", got))[band],
                               np.real(np.einsum("fii->fi", spec))[band], rtol=1e-6)
    # with the response measured 3 dB high on X, the next target is lowered by 1.5 dB
    last = got.copy()
    last[:, 0, 0] *= 2.0
    for _ in range(11):
        drive = g.send((spec, None, None, frf, None, None, None, None, None, 10, 10, "",
                        last, None))
    got2 = frf @ drive @ np.conj(np.transpose(frf, (0, 2, 1)))
    ratio = np.real(got2[band, 0, 0] / spec[band, 0, 0])
    np.testing.assert_allclose(ratio, 2.0 ** -0.5, rtol=1e-6)
