"""``quatd replay``: a recording through the daemon again gives what the daemon published,
bit for bit; a python-can log of a controller speaking the shipped classic DBC, written by
``can.Logger``, replays through the configured CAN source to the simulator's truth."""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

import can
import numpy as np
import pytest
import tomli_w
import xarray as xr
from quatd.drivers.can.config import CanConfig
from quatd.drivers.can.sender import CanReadingsSender
from quatd.drivers.sim.source import SimSource

from quatd.cli import main
from quatd.stream.config import TableConfig, validate
from quatd.stream.pipeline import Pipeline
from quatd.stream.status import Status
from tests.helpers import run_config


def _config(tmp: Path, data: dict) -> Path:
    data = {**data, "daemon": {"control_socket": str(tmp / "q.ctl")}}
    path = tmp / "q.toml"
    path.write_text(tomli_w.dumps(data))
    return path


@pytest.mark.process
def test_a_recording_replays_to_what_was_published_bit_for_bit(tmp_path: Path) -> None:
    data = {"table": {"sensors": 4, "block_size": 64, "sample_rate_hz": 4096.0,
                      "angle_units": "rad", "mount": [{"euler_deg": [0, 0, 90 * m]}
                                                      for m in range(4)]},
            "source": [{"driver": "sim", "realtime": False, "duration_s": 3.0,
                        "nan_prob": 0.001}],
            "sink": [{"driver": "memory"},
                     {"driver": "record", "path": str(tmp_path / "live.zarr")}]}
    _, live = run_config(data)
    assert (live["status"] & Status.INVALID_INPUT).any()
    config = _config(tmp_path, {**data, "sink": [{"driver": "memory"}]})
    assert main(["replay", str(tmp_path / "live.zarr"), "--config", str(config), "--speed",
                 "0", "--record", str(tmp_path / "again.zarr")]) == 0
    again = xr.open_zarr(tmp_path / "again.zarr")
    assert np.array_equal(again["seq"].values, live["seq"])
    assert np.array_equal(again["world"].values, live["world"], equal_nan=True)
    assert np.array_equal(again["status"].values, live["status"])
    # at 3x the recorded pace: 3 s of samples arrive over 1 s (their receive times), no
    # sooner (a paced source releases a sample when it is due) and not at 1x
    short = tmp_path / "short.zarr"
    assert main(["replay", str(tmp_path / "again.zarr"), "--config", str(config), "--speed",
                 "3", "--record", str(short)]) == 0
    paced = xr.open_zarr(short)
    assert paced.sizes["time"] == len(live["seq"])
    recv = paced["recv_ns"].values
    span = (recv[-1] - recv[0]) / 1e9
    assert 0.95 < span < 2.5, span


class _LoggedBus:
    """What a controller's frames look like to ``python -m can.logger``: each sent frame
    goes to ``can.Logger`` with the time it would have left at the sample rate."""

    def __init__(self, logger: can.Listener) -> None:
        self.logger = logger
        self.now = 0.0

    def send(self, msg: can.Message) -> None:
        self.logger(can.Message(timestamp=self.now, arbitration_id=msg.arbitration_id,
                                is_extended_id=msg.is_extended_id, is_fd=msg.is_fd,
                                data=bytes(msg.data), channel="can0", is_rx=True))


def _classic(tmp: Path) -> tuple[dict, Path]:
    examples = resources.files("quatd.examples")
    data = tomllib.loads((examples / "can_classic.toml").read_text())
    dbc = str(Path(str(examples)) / "table_classic.dbc")
    for sec in (*data["source"], *data["sink"]):
        sec["dbc"] = dbc
    data["sink"] = [*data["sink"], {"driver": "memory"}]
    return data, _config(tmp, data)


def _write_log(path: Path, data: dict, seconds: float, foreign: bool) -> dict:
    table = TableConfig.model_validate(data["table"])
    src = data["source"][0]
    options = CanConfig.model_validate({k: v for k, v in src.items() if k != "driver"})
    sim = SimSource(SimSource.Config(realtime=False, duration_s=seconds), table)
    n = int(seconds * table.sample_rate_hz)
    seq = np.arange(n)
    truth = sim.truth(seq)
    with can.Logger(str(path)) as logger:
        bus = _LoggedBus(logger)
        sender = CanReadingsSender(options, table, bus=bus)
        for s in range(n):
            bus.now = 1_700_000_000.0 + s / table.sample_rate_hz
            if foreign and s % 50 == 0:  # another ECU on the bus
                bus.send(can.Message(arbitration_id=0x7A0, data=b"\x01\x02"))
            a = truth["angles"][s] * (1.0 / table.angle_scale)
            sender.sample(s, s / table.sample_rate_hz, truth["body"][s], *map(float, a))
    return truth


@pytest.mark.process
@pytest.mark.parametrize("suffix", [".blf", ".log"])
def test_a_can_log_replays_to_the_simulators_truth(tmp_path: Path, multicast_on_loopback,
                                                    suffix: str, capsys) -> None:
    data, config = _classic(tmp_path)
    log = tmp_path / f"controller{suffix}"
    truth = _write_log(log, data, 2.0, foreign=True)
    out = tmp_path / "replayed.zarr"
    assert main(["replay", str(log), "--config", str(config), "--record", str(out),
                 "--speed", "2"]) == 0
    ds = xr.open_zarr(out)
    seq = ds["seq"].values
    assert np.array_equal(seq, np.arange(len(truth["angles"]))), "every sample, in order"
    assert not ds["status"].values.any()
    # the DBC's int16 scaling: 0.1 mg of acceleration, 0.1 mrad of angle
    err = np.abs(ds["world"].values - truth["world"][seq])
    assert err.max() < 3e-4, err.max()
    # offline correction of the replay's recording: the same bits again
    assert main(["correct", str(out), "-o", str(tmp_path / "off.zarr"), "--no-progress"]) == 0
    off = xr.open_zarr(tmp_path / "off.zarr")
    assert np.array_equal(off["world"].values, ds["world"].values, equal_nan=True)


@pytest.mark.process
def test_a_can_log_of_only_foreign_frames_is_refused_naming_them(tmp_path: Path,
                                                                 multicast_on_loopback,
                                                                 capfd) -> None:
    _, config = _classic(tmp_path)
    log = tmp_path / "other.blf"
    with can.Logger(str(log)) as logger:
        for i in range(20):
            logger(can.Message(timestamp=1.0 + i * 0.001, arbitration_id=0x7A0,
                               data=b"\x00" * 8))
    assert main(["replay", str(log), "--config", str(config), "--speed", "0"]) == 2
    err = capfd.readouterr().err
    assert "other.blf: no data frame of the configured input layouts" in err, err
    assert "0x7A0" in err


@pytest.mark.process
def test_record_with_a_capture_then_replay_the_capture_bit_for_bit(
        tmp_path: Path, multicast_on_loopback) -> None:
    """The round trip: a live CAN run recorded (Zarr) and captured (BLF, python-can's
    Logger in its own process), the capture replayed through the same configuration: the
    replay publishes what the live run did, bit for bit."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from quatd.drivers.peer import free_port

    from quatd.service.control import query
    from tests.faults import ROOT

    data, _ = _classic(tmp_path)
    group, port = "239.74.163.77", free_port()
    for sec in (*data["source"], *data["sink"]):
        sec["bus"] = {"interface": "udp_multicast", "channel": group, "port": port,
                      "fd": False}
    data["sink"] = [s for s in data["sink"] if s["driver"] != "memory"]
    config = _config(tmp_path, data)
    live, cap = tmp_path / "live.zarr", tmp_path / "live.blf"
    env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
    proc = subprocess.Popen([sys.executable, "-m", "quatd.cli", "record", "--config",
                             str(config), "--out", str(live), "--capture", str(cap)],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end:
            try:
                query(str(tmp_path / "q.ctl"))
                break
            except OSError:
                time.sleep(0.1)
        table = TableConfig.model_validate(data["table"])
        options = CanConfig.model_validate({k: v for k, v in data["source"][0].items()
                                            if k != "driver"})
        sim = SimSource(SimSource.Config(realtime=False, duration_s=2.0), table)
        n = 2048
        truth = sim.truth(np.arange(n))
        with can.Bus(**data["source"][0]["bus"]) as bus:
            sender = CanReadingsSender(options, table, bus=bus)
            t0 = time.monotonic()
            for s in range(n):
                while time.monotonic() < t0 + s / 1024.0:
                    time.sleep(0.0002)
                a = truth["angles"][s] * (1.0 / table.angle_scale)
                sender.sample(s, s / 1024.0, truth["body"][s], *map(float, a))
        end = time.monotonic() + 30  # every sample taken in before the daemon is stopped
        while (query(str(tmp_path / "q.ctl"))["counters"]["samples_out"] < n
               and time.monotonic() < end):
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGTERM)
        err = proc.communicate(timeout=60)[1]
    assert proc.returncode == 0, err
    rec = xr.open_zarr(live)
    assert rec.sizes["time"] == n and np.array_equal(rec["seq"].values, np.arange(n)), err
    import json

    dbc = json.loads(rec.attrs["dbc"])  # the recording carries the map it was decoded by
    assert set(dbc) == {"source.0", "sink.0"} and "BO_ 272 ACC_S0" in dbc["source.0"]
    again = tmp_path / "again.zarr"
    assert main(["replay", str(cap), "--config", str(config), "--record", str(again),
                 "--speed", "2"]) == 0
    rep = xr.open_zarr(again)
    assert np.array_equal(rep["seq"].values, rec["seq"].values)
    assert np.array_equal(rep["world"].values, rec["world"].values, equal_nan=True)
    assert np.array_equal(rep["status"].values, rec["status"].values)
    assert np.array_equal(rep["accel"].values, rec["accel"].values, equal_nan=True)


@pytest.mark.process
def test_the_bench_driven_by_a_recording_compares_with_its_world(tmp_path: Path) -> None:
    """``quatd bench hil --replay``: the bench's controller sends a recording's samples
    (here a world-order, mounted, gravity-removed table) and the daemon, run with the
    recording's own table, gives back its recorded world."""
    import json

    data = {"table": {"sensors": 2, "block_size": 16, "sample_rate_hz": 1024.0,
                      "order": "world", "gravity": 1.0,
                      "mount": [{"euler_deg": [0, 0, 30]}, {"quaternion": [1, 0, 0, 0]}]},
            "source": [{"driver": "sim", "realtime": False, "duration_s": 1.5,
                        "gravity": 1.0}],
            "sink": [{"driver": "record", "path": str(tmp_path / "rec.zarr")}]}
    cfg, opts = validate(data)
    p = Pipeline.from_config(cfg, opts)
    p.open()
    p.run(max_seconds=60)
    p.close()
    out = tmp_path / "hil.json"
    assert main(["bench", "hil", "--transport", "udp", "--replay", str(tmp_path / "rec.zarr"),
                 "--rounds", "1", "--no-relay", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["sensors"] == 2 and res["sample_rate_hz"] == 1024.0
    assert res["samples_sent"] == 1536 and res["samples_lost"] == 0
    assert res["max_error"] < 1e-12, res["max_error"]  # float64 datagrams: the same numbers


def test_check_config_refuses_a_replay_file_it_cannot_read(tmp_path: Path) -> None:
    from quatd.stream.config import ConfigError

    (tmp_path / "notes.txt").write_text("x")
    for path, said in ((tmp_path / "none.zarr", "no such file"),
                       (tmp_path / "notes.txt", "unknown format '.txt'")):
        with pytest.raises(ConfigError) as err:
            validate({"source": [{"driver": "replay", "path": str(path)}],
                      "sink": [{"driver": "memory"}]})
        assert any(p.startswith("source.0.path: ") and said in p
                   for p in err.value.problems), err.value.problems
