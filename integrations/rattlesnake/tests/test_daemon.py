"""The daemon way: the plant streams to a real ``quatd run`` over UDP, Rattlesnake's frames
take quatd's world-frame stream by sample number; against the plant's truth."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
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


STOPPED = textwrap.dedent("""
    import multiprocessing as mp, queue, sys, time
    from pathlib import Path
    import numpy as np
    from quatd_rattlesnake import daemon, hardware, hooks
    from quatd_rattlesnake.closedloop import start_quatd, stop_quatd, write_files
    from quatd_rattlesnake.config import WayConfig
    from quatd_rattlesnake.headless import Channels, RandomSettings
    out = Path(sys.argv[1])
    files = write_files("daemon", out, RandomSettings())
    q = start_quatd(files["quatd"], out)
    hooks.install(5, daemon.wrap(hardware.PlantAcquisition, WayConfig.load(files["way"])),
                  hardware.PlantOutput)
    from rattlesnake.components import acquisition_process, ControlTypes
    from rattlesnake.components.utilities import (QueueContainer, VerboseMessageQueue,
                                                  DataAcquisitionParameters,
                                                  GlobalCommands as G)
    log = mp.Queue()
    v = lambda name: VerboseMessageQueue(log, name)
    env = "Random"
    qc = QueueContainer(v("c"), v("a"), v("o"), v("s"), log, mp.Queue(), mp.Queue(),
                        mp.Queue(), {env: v("e")}, {env: mp.Queue()}, {env: mp.Queue()})
    active = mp.Value("i", 0)
    proc = mp.Process(target=acquisition_process,
                      args=(qc, [[ControlTypes.RANDOM, env]], active))
    proc.start()
    chans = Channels().table()
    daq = DataAcquisitionParameters(chans, 256, 128, 128, 5, str(files["plant"]), [env],
                                    np.ones((len(chans), 1), dtype=bool), 1, 1)
    qc.acquisition_command_queue.put("UI", (G.INITIALIZE_DATA_ACQUISITION,
                                            (daq, {env: list(range(len(chans)))})))
    qc.input_output_sync_queue.put((None, True))       # the output says it has started
    qc.acquisition_command_queue.put("UI", (G.RUN_HARDWARE, None))
    frames, error, stopped = 0, None, None
    end = time.monotonic() + 40
    while error is None and time.monotonic() < end:
        try:
            key, data = qc.gui_update_queue.get(timeout=0.2)
        except queue.Empty:
            continue
        if key == "monitor":
            frames += 1
            if frames == 3:            # the daemon stops in the middle of the run
                stop_quatd(q)
                stopped = time.monotonic()
        elif key == "error":
            error = data
    print("FRAMES", frames)
    print("AFTER", f"{time.monotonic() - stopped:.2f}" if stopped and error else "never")
    print("DIALOG", repr(error))
    qc.acquisition_command_queue.put("UI", (G.STOP_HARDWARE, None))
    qc.acquisition_command_queue.put("UI", (G.QUIT, None))
    proc.join(20)
    print("EXIT", proc.exitcode)
    lines = []
    while True:
        try:
            lines.append(log.get(timeout=0.5))
        except queue.Empty:
            break
    Path(out / "Rattlesnake.log").write_text("".join(lines))
""")


def test_a_stopped_daemon_is_an_error_in_rattlesnakes_log(tmp_path):
    """In Rattlesnake's own acquisition process (forked as its GUI forks it): quatd run
    stops mid-run; within timeout_s Rattlesnake logs the reader's error (and sends its
    error dialog), and the process still ends on QUIT: no hang."""
    script = tmp_path / "stopped.py"
    script.write_text(STOPPED)
    p = subprocess.Popen([sys.executable, str(script), str(tmp_path / "run")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True,
                         env={**os.environ, "QT_QPA_PLATFORM": "offscreen"})
    try:
        out, err = p.communicate(timeout=90)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 0, (out, err[-3000:])
    got = dict(x.split(" ", 1) for x in out.splitlines() if x[:1].isupper() and " " in x)
    cfg = WayConfig.load(tmp_path / "run" / "rattlesnake.toml")
    assert int(got["FRAMES"]) >= 3 and got["EXIT"] == "0", out
    # the frame under way when quatd stopped waits at most timeout_s (and one frame)
    assert float(got["AFTER"]) < cfg.timeout_s + 1.5, out
    assert "is `quatd run` running" in got["DIALOG"], out
    log = (tmp_path / "run" / "Rattlesnake.log").read_text()
    said = "DaemonError: quatd-rattlesnake: no data from quatd at 127.0.0.1:"
    assert "ERROR" in log and said in log, log[-3000:]
