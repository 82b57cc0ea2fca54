"""The README's commands, run as documented: the closed loop three ways (in parallel, on
the same plant), the analysis, the check.  Bounded at 3 minutes; every process it starts,
Rattlesnake's children and quatd's included, is ended even when it fails."""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from quatd_rattlesnake.processes import descendants

HERE = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
LIMIT_S = 180.0


def readme_commands(containing: str = "pip install") -> list[list[str]]:
    """The quatd-rattlesnake commands of the README's sh block that holds ``containing``."""
    text = (HERE / "README.md").read_text()
    block = next(b for b in re.findall(r"```sh\n(.*?)```", text, re.S) if containing in b)
    cmds = []
    for line in block.splitlines():
        line = line.split("#")[0].strip()
        if line.startswith("quatd-rattlesnake"):
            argv = shlex.split(line)
            cmds.append([str(BIN / argv[0]), *argv[1:]])
    return cmds


def session_pids(sid: int) -> list[int]:
    out = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if os.getsid(int(p.name)) == sid:
                    out.append(int(p.name))
            except OSError:
                pass
    return out


def run_parallel(cmds: list[list[str]], cwd: Path, t0: float) -> None:
    """Start ``cmds`` at once, each in a session of its own with its watchdog inside the
    bound; each must exit 0 leaving nothing behind; whatever is left is killed."""
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
    procs: list[subprocess.Popen] = []
    try:
        for argv in cmds:
            procs.append(subprocess.Popen([*argv, "--timeout", str(LIMIT_S - 25)],
                                          cwd=cwd, env=env, start_new_session=True,
                                          stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                          text=True))
        outs = []
        for p in procs:
            left = LIMIT_S - 15 - (time.monotonic() - t0)
            outs.append(p.communicate(timeout=max(1.0, left)))
        for p, (out, err) in zip(procs, outs, strict=True):
            assert p.returncode == 0, (p.args, out[-2000:], err[-4000:])
            assert session_pids(p.pid) == [], (p.args, session_pids(p.pid))
    finally:
        for p in procs:
            if p.poll() is None or session_pids(p.pid):
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)
    assert descendants(os.getpid()) == []


@pytest.fixture(scope="module")
def readme_runs(tmp_path_factory):
    """Both README blocks' runs at once, as documented: MIMO random and MIMO transient,
    three ways each (six headless Rattlesnakes in parallel, each in a session of its own,
    each holding its own real-time plant): the folder they ran in, the two blocks'
    commands and when it started.  Bounded at 3 minutes with the analyses; every process
    is ended even when it fails."""
    t0 = time.monotonic()
    cwd = tmp_path_factory.mktemp("readme")
    rnd = readme_commands("pip install")
    assert [c[1] if len(c) > 1 else "" for c in rnd] == [
        "--help", "run", "run", "run", "analyze", "check"], rnd
    trn = readme_commands("--environment transient")
    assert [c[1] for c in trn] == ["run", "run", "run", "analyze"], trn
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
    r = subprocess.run(rnd[0], cwd=cwd, capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 0 and "gui" in r.stdout and "run" in r.stdout
    # each run's watchdog ends it (and all it started) before the test's bound
    run_parallel(rnd[1:4] + trn[:3], cwd, t0)
    return cwd, rnd, trn, t0


def analyze(argv: list[str], cwd: Path) -> dict[str, dict]:
    """``argv`` (the README's analyze line) with ``--json``: its results by way."""
    res = cwd / f"{len(list(cwd.glob('res*.json')))}-res.json"
    r = subprocess.run([*argv, "--json", str(res)], cwd=cwd, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return {x["way"]: x for x in json.loads(res.read_text())}


def assert_daemon_delivered_every_sample(folder: Path) -> None:
    """The daemon way: every sample the plant read reached Rattlesnake once, in order
    (against the plant's own record of the samples it produced), over more than 60 s."""
    import numpy as np

    counters = json.loads((folder / "delivered.json").read_text())
    assert counters["lost"] == 0 and counters["duplicated"] == 0, counters
    assert counters["received"] == counters["delivered"] == 128 * counters["frames"]
    assert counters["delivered"] >= 60 * 256, counters     # over more than 60 s
    dl, tr = np.load(folder / "delivered.npz"), np.load(folder / "truth.npz")
    assert np.array_equal(dl["seq"], tr["seq"]) and np.isfinite(dl["rows"]).all()


def test_readme_transient_commands_close_the_loop(readme_runs):
    """MIMO transient: through quatd, either way, the world motion follows the reference
    within 5 % RMS; without, Rattlesnake's loop converges on its body-frame channels but
    the world misses the reference by what the rocking predicts (its channels' distance
    from the world motion)."""
    cwd, _, trn, t0 = readme_runs
    got = analyze(trn[3], cwd)
    assert (cwd / "runs" / "transient.png").stat().st_size > 10000
    body = got["body"]
    for way in (got["in-process"], got["daemon"]):
        assert max(way["world_rms_error_pct"]) <= 5.0, way
        assert min(way["rattlesnake_trac"]) > 0.99, way
        assert max(way["channels_vs_truth_pct"]) < 0.1, way
        assert max(way["world_rms_error_pct"]) < min(body["world_rms_error_pct"][:2]), way
    # without quatd: its own loop converged on what it sees (X, Y; Z holds the 1 g) ...
    assert max(body["channels_rms_error_pct"]) <= 5.0, body
    assert min(body["rattlesnake_trac"][:2]) > 0.99, body
    # ... which is off the world by several % (the rocking), and so is the world motion
    for a in (0, 1):
        rocking = body["channels_vs_truth_pct"][a]
        predicted = (rocking ** 2 + body["channels_rms_error_pct"][a] ** 2) ** 0.5
        assert rocking > 3.0, body
        assert body["world_rms_error_pct"][a] > 5.0, body
        assert abs(body["world_rms_error_pct"][a] - predicted) < 0.3 * predicted, body
    assert_daemon_delivered_every_sample(cwd / "runs" / "t-daemon")
    assert time.monotonic() - t0 < LIMIT_S


def test_readme_commands_close_the_loop_three_ways(readme_runs):
    """MIMO random: through quatd its control channels are the world motion and the world
    spectrum meets the reference's band level within 1 dB; without, its channels are off
    the world by the rocking, which autospectral control does not see."""
    cwd, rnd, _, t0 = readme_runs
    got = analyze(rnd[4], cwd)
    assert (cwd / "runs" / "closed-loop.png").stat().st_size > 10000
    r2 = subprocess.run(rnd[5], cwd=cwd, capture_output=True, text=True, timeout=60)
    assert r2.returncode == 0 and "OK" in r2.stdout, r2.stderr
    body, inproc, daemon = got["body"], got["in-process"], got["daemon"]
    for way in (inproc, daemon):
        # Rattlesnake's channels are the world motion, and it reached the reference
        assert max(way["channels_vs_truth_pct"]) < 0.1, way
        assert all(abs(x) <= 1.0 for x in way["world"]["level_db"]), way["world"]
    # without quatd its channels are off the world by the rocking (several %), which
    # the table does: roll or pitch of several degrees
    assert min(body["channels_vs_truth_pct"][:2]) > 2.0, body
    assert max(body["roll_pitch_peak_deg"]) > 3.0, body
    # the daemon way: no sample lost or duplicated between quatd and Rattlesnake
    assert_daemon_delivered_every_sample(cwd / "runs" / "daemon")
    assert time.monotonic() - t0 < LIMIT_S


@pytest.mark.parametrize("args", [["--way", "sideways"]])
def test_run_refuses_an_unknown_way(tmp_path, args):
    r = subprocess.run([str(BIN / "quatd-rattlesnake"), "run", *args, "--out",
                        str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "invalid choice" in r.stderr
