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


def readme_commands() -> list[list[str]]:
    text = (HERE / "README.md").read_text()
    block = re.search(r"```sh\n(.*?)```", text, re.S).group(1)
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


def test_readme_commands_close_the_loop_three_ways(tmp_path):
    t0 = time.monotonic()
    cmds = readme_commands()
    assert [c[1] if len(c) > 1 else "" for c in cmds] == [
        "--help", "run", "run", "run", "analyze", "check"], cmds
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
    r = subprocess.run(cmds[0], cwd=tmp_path, capture_output=True, text=True, timeout=60,
                       env=env)
    assert r.returncode == 0 and "gui" in r.stdout and "run" in r.stdout
    procs: list[subprocess.Popen] = []
    try:
        for argv in cmds[1:4]:
            # each run's watchdog ends it (and all it started) before the test's bound
            procs.append(subprocess.Popen([*argv, "--timeout", str(LIMIT_S - 25)],
                                          cwd=tmp_path, env=env, start_new_session=True,
                                          stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                          text=True))
        outs = []
        for p in procs:
            left = LIMIT_S - 15 - (time.monotonic() - t0)
            outs.append(p.communicate(timeout=max(1.0, left)))
        for p, (out, err) in zip(procs, outs, strict=True):
            assert p.returncode == 0, (p.args, out[-2000:], err[-4000:])
            # the run ended everything it started: nothing is left in its session
            assert session_pids(p.pid) == [], (p.args, session_pids(p.pid))
    finally:
        for p in procs:
            if p.poll() is None or session_pids(p.pid):
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)
    assert descendants(os.getpid()) == []
    res = tmp_path / "res.json"
    r = subprocess.run([*cmds[4], "--json", str(res)], cwd=tmp_path, capture_output=True,
                       text=True, timeout=60, env=env)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "runs" / "closed-loop.png").stat().st_size > 10000
    r2 = subprocess.run(cmds[5], cwd=tmp_path, capture_output=True, text=True, timeout=60,
                        env=env)
    assert r2.returncode == 0 and "OK" in r2.stdout, r2.stderr
    got = {x["way"]: x for x in json.loads(res.read_text())}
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
    counters = json.loads((tmp_path / "runs" / "daemon" / "delivered.json").read_text())
    assert counters["lost"] == 0 and counters["duplicated"] == 0, counters
    assert counters["received"] == counters["delivered"] == 128 * counters["frames"]
    assert counters["delivered"] >= 60 * 256, counters     # over more than 60 s
    assert time.monotonic() - t0 < LIMIT_S


@pytest.mark.parametrize("args", [["--way", "sideways"]])
def test_run_refuses_an_unknown_way(tmp_path, args):
    r = subprocess.run([str(BIN / "quatd-rattlesnake"), "run", *args, "--out",
                        str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "invalid choice" in r.stderr
