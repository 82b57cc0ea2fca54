"""The daemon way: the plant streams to a real ``quatd run`` over UDP, Rattlesnake's frames
take quatd's world-frame stream by sample number; against the plant's truth."""

from __future__ import annotations

import time

import numpy as np
import pytest
import quatd
from conftest import plant_frames

from quatd_rattlesnake.closedloop import start_quatd, stop_quatd, write_files
from quatd_rattlesnake.config import WayConfig
from quatd_rattlesnake.daemon import DaemonError, DaemonReader
from quatd_rattlesnake.hardware import PlantConfig, Streamer
from quatd_rattlesnake.headless import RandomSettings


@pytest.fixture
def daemon(tmp_path):
    files = write_files("daemon", tmp_path, RandomSettings())
    cfg = WayConfig.load(files["way"])
    stream = PlantConfig.load(files["plant"]).stream
    p = start_quatd(files["quatd"], tmp_path)
    try:
        yield p, cfg, stream
    finally:
        stop_quatd(p)


def test_frames_by_sample_number_match_the_truth(daemon, channels):
    _p, cfg, stream = daemon
    frames, truths, sens = plant_frames(seconds=12.0)
    reader = DaemonReader(cfg, channels)
    out = Streamer(stream, "rocking-table", 256, 4, 64)
    reader.start()
    got, seq0 = [], 1000
    for f, tr, s in zip(frames, truths, sens, strict=True):
        out.send(seq0, s, tr.angles)
        seq0 += s.shape[0]
        got.append(reader.apply(f.copy()))
    reader.close()
    out.close()
    c = reader.counters
    assert c["lost"] == 0 and c["duplicated"] == 0 and c["flagged"] == 0, c
    assert c["delivered"] == sum(f.shape[1] for f in frames)
    world = np.concatenate([g[:12].T.reshape(-1, 4, 3) for g in got])
    truth = np.concatenate([t.accel for t in truths])
    plain = np.abs(np.concatenate(sens) - [0, 0, 1] - truth[:, None]).max()
    err = np.abs(world[1:] - truth[1:, None]).max()
    assert plain > 0.05 and err < 2e-3 * plain, (err, plain)
    assert not np.concatenate([g[15] for g in got]).any()   # status 0 throughout


def test_a_flagged_sample_is_visible_and_counted(daemon, channels):
    _p, cfg, stream = daemon
    frames, truths, sens = plant_frames(seconds=1.0)
    reader = DaemonReader(cfg, channels)
    out = Streamer(stream, "rocking-table", 256, 4, 64)
    reader.start()
    s = sens[0].copy()
    s[7, 2, 0] = np.nan                      # sensor 2's x at sample 7 reads NaN
    out.send(0, s, truths[0].angles)
    f = reader.apply(frames[0].copy())
    assert int(f[15, 7]) != 0 and np.count_nonzero(f[15]) >= 1
    assert reader.counters["flagged"] == np.count_nonzero(f[15])
    assert np.isnan(f[6, 7])                 # that sensor's row is not a number ...
    assert np.isfinite(f[0:6, 7]).all()      # ... the others are
    reader.close()
    out.close()


def test_a_stopped_daemon_is_a_clear_error_not_a_hang(daemon, channels):
    p, cfg, stream = daemon
    frames, truths, sens = plant_frames(seconds=1.0)
    reader = DaemonReader(cfg, channels)
    out = Streamer(stream, "rocking-table", 256, 4, 64)
    reader.start()
    out.send(0, sens[0], truths[0].angles)
    reader.apply(frames[0].copy())
    stop_quatd(p)
    out.send(128, sens[1], truths[1].angles)
    t0 = time.monotonic()
    with pytest.raises(DaemonError, match=r"no data from quatd at 127\.0\.0\.1:\d+ .* "
                                          r"samples 128\.\.255: is `quatd run` running"):
        reader.apply(frames[1].copy())
    assert time.monotonic() - t0 < cfg.timeout_s + 1.0
    reader.close()
    out.close()


def test_lost_samples_are_nan_flagged_and_counted(daemon, channels):
    """A block that never reaches quatd: its samples are NaN with GAP_BEFORE, counted lost,
    and the frames after it stay in step (by sample number)."""
    _p, cfg, stream = daemon
    frames, truths, sens = plant_frames(seconds=4.0)
    reader = DaemonReader(cfg, channels)
    out = Streamer(stream, "rocking-table", 256, 4, 64)
    reader.start()
    got = []
    for i, (f, tr, s) in enumerate(zip(frames, truths, sens, strict=True)):
        if i == 3:   # the frame's second block (samples 448..511) is lost on the way
            out.send(i * 128, s[:64], tr.angles[:64])
            out.index += 1
        else:
            out.send(i * 128, s, tr.angles)
        got.append(reader.apply(f.copy()))
    lost = got[3][:, 64:]
    assert np.isnan(lost[:12]).all()
    assert (lost[15].astype(int) & int(quatd.Status.GAP_BEFORE)).all()
    assert reader.counters["lost"] == 64
    truth = np.concatenate([t.accel for t in truths[4:]])
    world = np.concatenate([g[:12].T.reshape(-1, 4, 3) for g in got[4:]])
    plain = np.abs(np.concatenate(sens[4:]) - [0, 0, 1] - truth[:, None]).max()
    assert np.abs(world[1:] - truth[1:, None]).max() < 2e-3 * plain
    reader.close()
    out.close()
