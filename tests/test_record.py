"""The record sink and ``quatd record``: what the daemon published, every channel, in a Zarr
store that xarray opens, and that ``quatd correct`` turns back into the same output bit
for bit.  The oracle for "what was published" is the memory sink of the same pipeline."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from quatd.cli import main
from quatd.stream.config import validate
from quatd.stream.pipeline import Pipeline
from quatd.stream.status import Status
from tests.faults import ROOT, QuatdProcess, ended, helpers, sim_config
from tests.helpers import run_config


def _pipeline(tmp: Path, join: str = "seq", sim_keys: dict | None = None,
              **record: object) -> Pipeline:
    sim = {"driver": "sim", "realtime": False, "duration_s": 2.0, "nan_prob": 0.002,
           "drop_prob": 0.001, **(sim_keys or {})}
    if join == "time":
        sim.update(attitude_rate_hz=500.0, frames="split")
    data = {"table": {"sensors": 3, "block_size": 48, "sample_rate_hz": 2048.0,
                      "gravity": 1.0, "mount": [{"euler_deg": [0, 0, 90]}, {"euler_deg": [0, 0, 0]},
                                {"euler_deg": [180, 0, 0]}]},
            "assembler": {"join": join, "accel_limit": 50.0},
            "source": [sim],
            "sink": [{"driver": "memory"},
                     {"driver": "record", "path": str(tmp / "rec.zarr"), "chunk": 1000,
                      **record}]}
    cfg, opts = validate(data)
    p = Pipeline.from_config(cfg, opts)
    p.open()
    return p


@pytest.mark.process
@pytest.mark.parametrize("join", ["seq", "time"])
def test_the_recording_is_what_was_published_and_corrects_to_it_bit_for_bit(
        tmp_path: Path, join: str) -> None:
    p = _pipeline(tmp_path, join)
    p.run(max_seconds=60)
    p.close()
    live = p.sinks[0].arrays()
    rec = p.sinks[1]
    assert rec.counters["dropped"] == 0 and rec.counters["samples"] == len(live["seq"]) > 3000
    assert rec.counters["recorded"] == rec.counters["samples"] and rec.counters["lost"] == 0
    ds = xr.open_zarr(tmp_path / "rec.zarr")
    assert ds["world"].dims == ("time", "sensor", "axis")
    assert list(ds["axis"].values) == ["x", "y", "z"] and ds["angles"].attrs["units"] == "rad"
    for name, arr in live.items():
        assert np.array_equal(ds[name].values, arr, equal_nan=True), name
    assert ds.attrs["format"] == "quatd-recording"
    assert ds.attrs["attitude"] == ("quat" if join == "time" else "angles")
    flagged = live["status"] & (Status.INVALID_INPUT | Status.GAP_BEFORE)
    assert flagged.any(), "the run should hold invalid and gap rows"
    # offline, from the recording alone (its table and assembler attributes)
    assert main(["correct", str(tmp_path / "rec.zarr"), "-o", str(tmp_path / "off.zarr"),
                 "--no-progress"]) == 0
    off = xr.open_zarr(tmp_path / "off.zarr")
    assert np.array_equal(off["world"].values, live["world"], equal_nan=True)
    assert np.array_equal(off["status"].values, live["status"])


@pytest.mark.process
def test_a_full_queue_drops_and_counts_and_never_blocks(tmp_path: Path) -> None:
    p = _pipeline(tmp_path, queue_s=0.05)
    rec = p.sinks[1]
    os.kill(rec.proc.pid, signal.SIGSTOP)  # a writer that does not read
    try:
        t0 = time.perf_counter()
        p.run(max_seconds=60)
        ran = time.perf_counter() - t0
        assert rec.counters["dropped"] > 0
        total = len(p.sinks[0].arrays()["seq"])
        assert rec.counters["samples"] + rec.counters["dropped"] == total
    finally:
        os.kill(rec.proc.pid, signal.SIGCONT)
    p.close()
    assert ran < 10.0
    ds = xr.open_zarr(tmp_path / "rec.zarr")
    assert ds.sizes["time"] == rec.counters["samples"] == rec.counters["recorded"]
    assert rec.counters["lost"] == 0
    seq = ds["seq"].values
    assert np.all(np.diff(seq) > 0), "a dropped block leaves a gap, never a repeat"


@pytest.mark.process
def test_the_queue_holds_what_queue_s_says_or_the_start_says_it_cannot(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """``queue_s = 60`` asks for more socket buffer than ``net.core.wmem_max`` gives: as root
    the buffer is forced to it (a ``hasattr(socket, "SO_SNDBUFFORCE")`` test never forced
    it: the 60 s queue stayed at the system's cap, and a 30 s run at 2048 Hz dropped up to 1 856
    samples on a busy machine, said nowhere at the run's end); without the right, the start
    says how many seconds the queue holds.  Then a writer that reads nothing for a whole
    run (stopped) loses nothing the queue holds."""
    from quatd.stream.support import queue_granted

    wmem_max = int(Path("/proc/sys/net/core/wmem_max").read_text())
    with caplog.at_level("WARNING", logger="quatd.record"):
        p = _pipeline(tmp_path, sim_keys={"duration_s": 3.0}, queue_s=60.0)
    rec = p.sinks[1]
    if rec.queue_bytes <= wmem_max:
        p.close()
        pytest.skip(f"net.core.wmem_max ({wmem_max}) holds the queue asked: nothing to force")
    granted = queue_granted(rec.sock)
    said = [r.getMessage() for r in caplog.records if "queue to the writer" in r.getMessage()]
    if os.geteuid() != 0:  # no CAP_NET_ADMIN: capped, and said
        assert granted < rec.queue_bytes
        assert len(said) == 1 and "not queue_s = 60 s" in said[0], said
        assert "net.core.wmem_max" in said[0], said
        p.close()
        return
    assert granted >= rec.queue_bytes and not said, (granted, rec.queue_bytes, said)
    os.kill(rec.proc.pid, signal.SIGSTOP)  # 3 s of rows, none read until the run ended
    try:
        p.run(max_seconds=60)
    finally:
        os.kill(rec.proc.pid, signal.SIGCONT)
    p.close()
    total = len(p.sinks[0].arrays()["seq"])
    assert rec.counters["dropped"] == 0 and rec.counters["lost"] == 0, rec.counters
    assert rec.counters["recorded"] == total == xr.open_zarr(tmp_path / "rec.zarr").sizes["time"]


@pytest.mark.process
def test_a_source_not_in_real_time_waits_for_the_writer_when_told(tmp_path: Path) -> None:
    """``when_full = "wait"`` (what ``quatd replay --speed 0 --record`` sets): the same
    stopped writer and tiny queue as above, resumed after 1 s; the block path waits for it
    and every sample is recorded, none dropped (a replay on a busy machine dropped 1 472 of
    8 192 with the real-time default)."""
    import threading

    p = _pipeline(tmp_path, queue_s=0.05, when_full="wait")
    rec = p.sinks[1]
    os.kill(rec.proc.pid, signal.SIGSTOP)
    resume = threading.Timer(1.0, os.kill, (rec.proc.pid, signal.SIGCONT))
    resume.start()
    try:
        t0 = time.perf_counter()
        p.run(max_seconds=60)
        ran = time.perf_counter() - t0
    finally:
        resume.cancel()
        os.kill(rec.proc.pid, signal.SIGCONT)
    p.close()
    total = len(p.sinks[0].arrays()["seq"])
    assert ran >= 0.9, ran  # it waited for the stopped writer
    assert rec.counters["dropped"] == 0 and rec.counters["lost"] == 0, rec.counters
    assert rec.counters["samples"] == rec.counters["recorded"] == total > 3000
    ds = xr.open_zarr(tmp_path / "rec.zarr")
    assert np.array_equal(ds["seq"].values, p.sinks[0].arrays()["seq"])


@pytest.mark.process
def test_a_writer_that_dies_is_restarted_and_appends(tmp_path: Path) -> None:
    p = _pipeline(tmp_path, sim_keys={"realtime": True, "duration_s": 1.5}, restart_s=0.01)
    rec = p.sinks[1]
    end = time.monotonic() + 0.4
    while time.monotonic() < end:
        p.step(0.05)
    first = rec.proc.pid
    os.kill(first, signal.SIGKILL)
    rec.proc.wait(10)
    for _ in range(3):  # blocks while it is gone: dropped, counted
        p.step(0.05)
    p.run(max_seconds=60)
    p.close()
    c = rec.counters
    assert c["writer_exits"] == 1 and c["dropped"] > 0
    ds = xr.open_zarr(tmp_path / "rec.zarr")
    seq = ds["seq"].values
    assert np.all(np.diff(seq) > 0)
    # every published sample recorded or counted: handed over and committed (recorded),
    # handed to the killed writer and never committed (lost: its unfinished chunk and
    # what was queued to it), or never handed over (dropped)
    assert ds.sizes["time"] == c["recorded"]
    assert c["samples"] == c["recorded"] + c["lost"]
    assert len(p.sinks[0].arrays()["seq"]) == c["samples"] + c["dropped"]
    assert 0 <= c["lost"] <= 1000 + rec.rows_per_message * 8  # a chunk and the socket's


@pytest.mark.process
def test_a_writer_that_cannot_finish_at_close_is_counted_not_waited_for(
        tmp_path: Path) -> None:
    """A writer that does not finish (stopped) when the daemon closes: waited for
    ``close_timeout_s``, then killed; the rows it never acknowledged are counted ``lost``
    and said, the store holds exactly the ``recorded`` ones."""
    p = _pipeline(tmp_path, close_timeout_s=1.0)
    p.run(max_seconds=60)
    rec = p.sinks[1]
    total = len(p.sinks[0].arrays()["seq"])
    _idle_after(rec.proc.pid, tmp_path / "rec.zarr", total // 1000 * 1000)
    os.kill(rec.proc.pid, signal.SIGSTOP)
    t0 = time.perf_counter()
    p.close()
    assert time.perf_counter() - t0 < 10.0
    c = rec.counters
    assert c["samples"] == total and c["dropped"] == 0
    assert c["lost"] > 0 and c["recorded"] + c["lost"] == total, c
    assert c["recorded"] % 1000 == 0  # whole chunks: the last, partial one never written
    ds = xr.open_zarr(tmp_path / "rec.zarr", consolidated=False)
    assert ds.sizes["time"] == c["recorded"]


def _idle_after(pid: int, path: Path, rows: int) -> None:
    """Wait until the writer ``pid`` has committed ``rows`` to ``path`` and waits in its
    socket's ``recv`` again (its acknowledgement sent)."""
    import zarr

    end = time.monotonic() + 60
    while time.monotonic() < end:
        with contextlib.suppress(Exception):
            done = zarr.open_group(path, mode="r").attrs.get("rows", 0) >= rows
            call = Path(f"/proc/{pid}/syscall").read_text().split()[0]
            if done and call in ("45", "47"):  # recvfrom, recvmsg (x86-64)
                return
        time.sleep(0.02)
    raise AssertionError(f"the writer did not commit {rows} rows and wait")


@pytest.mark.process
def test_a_store_of_another_layout_is_refused_by_name(tmp_path: Path) -> None:
    p = _pipeline(tmp_path)
    p.close()
    data = {"table": {"sensors": 2}, "source": [{"driver": "sim", "realtime": False}],
            "sink": [{"driver": "record", "path": str(tmp_path / "rec.zarr")}]}
    cfg, opts = validate(data)
    q = Pipeline.from_config(cfg, opts)
    with pytest.raises(RuntimeError, match=r"rec.zarr: .*(accel|sensors)"):
        q.open()
    q.close()
    data["sink"][0]["if_exists"] = "fail"  # refused before anything opens
    from quatd.stream.config import ConfigError

    with pytest.raises(ConfigError, match="holds a recording"):
        validate(data)


@pytest.mark.process
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_quatd_record_stopped_by_a_signal_keeps_every_sample(tmp_path: Path, sig: int) -> None:
    """``quatd record`` is stopped while running: SIGTERM to the whole group (as systemd
    stops a service: the writer ignores it) or SIGKILL of the daemon alone (a crash: the
    writer sees its socket close).  Either way the
    recording holds every sample the sink handed over, in order, all channels equal
    length."""
    out = tmp_path / "live.zarr"
    q = QuatdProcess(tmp_path, sim_config("127.0.0.1:9", rate=2048, block=32))
    env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
    proc = subprocess.Popen([sys.executable, "-m", "quatd.cli", "record", "--config",
                             str(q.config), "--out", str(out), "--chunk", "512"],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)
    try:
        end = time.monotonic() + 60
        while not (out / "zarr.json").exists() and time.monotonic() < end:
            time.sleep(0.1)
        snap = q.wait_for(lambda s: s["sinks"][1]["samples"] > 4000, timeout=60)
        sent = snap["sinks"][1]["samples"]
        writers = set(helpers(proc.pid, "quatd.drivers.record.writer"))
        assert writers, "no record writer under the daemon"
        if sig == signal.SIGTERM:
            os.killpg(proc.pid, sig)  # the whole group, as systemd stops a service
        else:
            proc.kill()  # the daemon alone dies
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    # the writer, after a SIGKILL of the daemon, writes what its socket still holds and
    # exits alone (at niceness 10 on a machine busy beyond its cores: tens of seconds)
    end = time.monotonic() + 120
    while not all(ended(w) for w in writers) and time.monotonic() < end:
        time.sleep(0.1)
    assert all(ended(w) for w in writers), "the writer never ended"
    ds = xr.open_zarr(out, consolidated=False)
    seq = ds["seq"].values
    assert ds.sizes["time"] >= sent > 4000
    assert np.array_equal(seq, np.arange(len(seq)))
    assert {ds[v].shape[0] for v in ds.data_vars} == {len(seq)}


@pytest.mark.process
def test_the_rigid_body_channels_are_recorded_and_made_again_offline_bit_for_bit(
        tmp_path: Path) -> None:
    """A rigid-body run (noisy sensors against a tight residual limit: some samples
    flagged and held; NaN readings skipped by the fit), recorded with blocks of 64;
    ``quatd correct`` on the recording runs the stage over chunks of 1000 rows, its state
    carried from chunk to chunk: the same dof, omega, lever, residual, inconsistent and
    status, bit for bit."""
    data = {"table": {"sensors": 4, "block_size": 64, "sample_rate_hz": 2048.0,
                      "gravity": 1.0, "position": [[0.75, 0.75, -0.5], [-0.75, 0.75, -0.5],
                                                   [-0.75, -0.75, -0.5],
                                                   [0.75, -0.75, -0.5]]},
            "rigid_body": {"enabled": True, "residual_limit": 0.0025, "hold_s": 0.01,
                           "channels": ["dof", "omega", "lever", "residual"]},
            "source": [{"driver": "sim", "realtime": False, "duration_s": 2.0,
                        "rigid": True, "gravity": 1.0, "rotation_f_high_hz": 2.0,
                        "nan_prob": 0.001, "noise": 0.001}],
            "sink": [{"driver": "memory"},
                     {"driver": "record", "path": str(tmp_path / "rec.zarr"),
                      "chunk": 1000}]}
    _, live = run_config(data)
    assert (live["status"] & Status.INVALID_INPUT).any()
    flagged = (live["status"] & Status.SENSOR_INCONSISTENT) != 0
    assert 0 < flagged.sum() < len(flagged) / 2, flagged.sum()
    assert main(["correct", str(tmp_path / "rec.zarr"), "-o", str(tmp_path / "off.zarr"),
                 "--chunk", "1000", "--no-progress"]) == 0
    off = xr.open_zarr(tmp_path / "off.zarr")
    assert off["dof"].dims == ("time", "dof_0") and list(off["dof_0"].values) == [
        "x", "y", "z", "rx", "ry", "rz"]
    for name in ("world", "status", "dof", "omega", "lever", "residual", "inconsistent"):
        assert np.array_equal(off[name].values, live[name], equal_nan=True), name


def test_check_config_refuses_a_store_the_writer_could_not_open(tmp_path: Path) -> None:
    from quatd.stream.config import ConfigError

    (tmp_path / "file").write_text("x")
    (tmp_path / "old.zarr").mkdir()
    (tmp_path / "old.zarr" / "zarr.json").write_text("{}")
    cases = {str(tmp_path / "file"): "is a file, a Zarr store is a folder",
             str(tmp_path / "file" / "r.zarr"): "cannot be created",
             str(tmp_path / "old.zarr"): "holds a recording (if_exists = 'fail')"}
    for path, said in cases.items():
        data = {"source": [{"driver": "sim"}],
                "sink": [{"driver": "record", "path": path, "if_exists": "fail"}]}
        with pytest.raises(ConfigError) as err:
            validate(data)
        assert any(p.startswith("sink.0.path: ") and said in p for p in err.value.problems), (
            err.value.problems)
