"""Smoke runs of the loopback HIL bench for every transport, and of the demo."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from quatd.bench.hil import Settings, hil

#: every test here starts a process (make test-quick leaves them out)
pytestmark = pytest.mark.process


@pytest.mark.parametrize(("transport", "rate", "tol", "wake_per_frame"),
                         [("udp", 2048, 1e-9, False), ("can", 2048, 1e-5, False),
                          ("can", 2048, 1e-5, True), ("modbus", 1024, 1e-5, False)])
def test_hil_smoke(transport, rate, tol, wake_per_frame, tmp_path):
    st = Settings(transport=transport, rate=rate, sensors=4, block=8, seconds=1.5, rounds=1,
                  wake_per_frame=wake_per_frame)
    res = hil(st, json_path=tmp_path / "r.json")
    assert res["wake_per_frame"] is wake_per_frame
    assert res["samples_sent"] == int(1.5 * rate)
    assert res["samples_lost"] == 0
    assert res["max_error"] <= tol
    assert res["max_distortion"] > 0.05  # uncorrected, the readings are plainly wrong
    assert res["latency_us"]["p50"] > 0 and res["relay_latency_us"]["p50"] > 0
    assert res["cpu_percent"] > 0
    saved = json.loads((tmp_path / "r.json").read_text())
    for key in ("transport", "sample_rate_hz", "block_size", "sensors", "seconds", "rounds",
                "samples_sent", "samples_received", "samples_lost", "latency_us",
                "relay_latency_us", "latency_ratio_p50", "latency_ratio_p99", "max_error",
                "max_distortion", "cpu_percent", "relay_cpu_percent", "per_round"):
        assert key in saved
    assert set(saved["latency_us"]) == {"p50", "p99", "p999", "max"}


def test_demo_runs_and_writes_its_report(tmp_path):
    r = subprocess.run([sys.executable, "-m", "quatd.cli", "demo", "--seconds", "2", "--out",
                        str(tmp_path / "out")], cwd=tmp_path, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "every sample corrected" in r.stdout and "lost 0" in r.stdout
    assert (tmp_path / "out" / "demo.png").stat().st_size > 10_000
    res = json.loads((tmp_path / "out" / "demo.json").read_text())
    assert res["samples_lost"] == 0 and res["rigid_body"] is True
    assert res["dof_max_error"] <= 1e-4  # the demo's dof is checked: a number, and small
    assert "dof      max error" in r.stdout


@pytest.mark.parametrize(("transport", "carries_dof"), [("udp", True), ("can", False)])
def test_hil_with_the_rigid_body_stage(transport, carries_dof, tmp_path):
    """The stage on the daemon's block path over a real transport: the world values stay
    exact; where the transport carries ``dof`` back it matches the simulator's rigid truth
    (its angular part to 1 % of the peak; the linear to 1e-4 g)."""
    st = Settings(transport=transport, rate=2048, sensors=4, block=8, seconds=1.5, rounds=1,
                  with_relay=False, rigid=True)
    res = hil(st, json_path=tmp_path / "r.json")
    assert res["samples_lost"] == 0 and res["rigid_body"] is True
    assert res["max_error"] <= (1e-9 if transport == "udp" else 1e-5)
    assert res["peak_angular_acceleration"] > 1.0  # the motion turns: α is not nothing
    if carries_dof:
        assert res["dof_max_error"] <= 1e-4
        assert res["dof_angular_max_error"] <= 0.01 * res["peak_angular_acceleration"]
    else:
        assert res["dof_max_error"] != res["dof_max_error"]  # NaN: not carried, not faked
