"""The helper processes beside the block path, through a real ``quatd run`` / ``quatd
record`` (issue 31, findings 4, 6 and 8): the live convention check's worker and the record
writer.

* The convention check decides on a wrong convention with 1 % of the samples invalid, a
  kill of its worker does not clear the bit, windows that cannot decide neither, and "no
  verdict" is visible (``quatd status``, Prometheus, the log).
* Every sample published is recorded or counted as not recorded, when the writer is killed
  and when the disk is full (one clear line), and ``quatd record`` then exits 3 saying so.
* A helper is restarted from a thread of its own, never from the block path: every new
  helper is the child of that thread, and the block path's time with a helper killed
  every second stays what it is without.

The oracles are the daemon's published datagrams (``quatd.client``), the recording as
xarray reads it, and the kernel's own account of processes (``/proc``).
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from quatd.client import Subscriber
from quatd.stream.status import Status
from tests.faults import ROOT, QuatdProcess, helpers, sim_config

pytestmark = pytest.mark.process

WORKER = "quatd.stream.health_worker"
WRITER = "quatd.drivers.record.writer"
SUSPECT = int(Status.CONVENTION_SUSPECT)


# -- helpers ------------------------------------------------------------------------------

def wait_helper(pid: int, module: str, other_than: set[int] = frozenset(),
                timeout: float = 60.0) -> tuple[int, int]:
    """A child of ``pid`` running ``module`` that is not one of ``other_than``."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        new = {c: t for c, t in helpers(pid, module).items() if c not in other_than}
        if new:
            return next(iter(new.items()))
        time.sleep(0.05)
    raise AssertionError(f"no new {module} under pid {pid} in {timeout} s")


class Received(threading.Thread):
    """Every block the daemon publishes to ``sub``: its samples' seq and status."""

    def __init__(self, sub: Subscriber) -> None:
        super().__init__(daemon=True)
        self.sub = sub
        self.seq: list[np.ndarray] = []
        self.status: list[np.ndarray] = []
        self.halt = threading.Event()

    def run(self) -> None:
        while not self.halt.is_set():
            try:
                m = self.sub.recv(timeout=0.2)
            except (OSError, ValueError):  # the subscriber closed under us (a test failed)
                return
            if m is not None:
                self.seq.append(m.seq.copy())
                self.status.append(m.status.copy())

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        n = len(self.seq)  # the lists only grow; a consistent prefix
        return np.concatenate(self.seq[:n]), np.concatenate(self.status[:n])

    def first_flagged(self, timeout: float = 10.0) -> int:
        """The seq of the first sample published with CONVENTION_SUSPECT."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.seq:
                seq, status = self.arrays()
                flagged = np.flatnonzero(status & SUSPECT)
                if flagged.size:
                    return int(seq[flagged[0]])
            time.sleep(0.05)
        raise AssertionError("no sample was published with CONVENTION_SUSPECT")

    def stop(self) -> tuple[np.ndarray, np.ndarray]:
        self.halt.set()
        self.join(5)
        return self.arrays()


def check_of(snap: dict) -> dict:
    return next(s for s in snap["stages"] if s["driver"] == "ConventionCheck")


CHECKED = """
[table]
id = "helpers"
sensors = 4
sample_rate_hz = 1024
block_size = 16
gravity = 1.0

[daemon]
prometheus_port = 0

# nice = 0: the worker competes as the daemon does (the suite runs beside other tests on a
# machine busy beyond its cores, where a niced worker decides late)
[convention_check]
enabled = true
nice = 0
{check}

# the controller sends roll with the other sign than the table is configured for
[[source]]
driver = "sim"
duration_s = 0
realtime = true
rotation_deg = 8.0
rotation_f_high_hz = 2.0
accel_amplitude = 0.2
gravity = 1.0
noise = 0.01
controller_signs = [-1, 1, 1]
{sim}

[[sink]]
driver = "udp"
address = "{address}"
"""


# -- finding 4: the live convention check -------------------------------------------------

def test_a_wrong_convention_with_1_percent_invalid_is_raised_and_a_worker_kill_keeps_it(
        tmp_path: Path) -> None:
    """1 % of the samples invalid (NaN bursts of 3: ``nan_prob`` 0.0034): the averages are
    of the valid samples, so the check still decides and raises CONVENTION_SUSPECT (it
    said "still" and ran no check before).  Then the worker is killed: the new one starts
    from the verdict, and no sample goes out without the bit meanwhile (they went out with
    status 0 for ~11 s before), until it has decided again."""
    with Subscriber("127.0.0.1:0") as sub, QuatdProcess(tmp_path, CHECKED.format(
            check="", sim='profile = "random"\nnan_prob = 0.0034', address=sub.address)) as q:
        got = Received(sub)
        got.start()
        snap = q.wait_for(lambda s: check_of(s)["suspect"] == 1, timeout=120, poll=0.25)
        c, counts = check_of(snap), snap["counters"]
        assert c["suspect"] == 1 and c["raised"] == 1, c
        assert 0.006 < counts["invalid"] / counts["samples_out"] < 0.02, counts
        assert "misfits" in c["reason"] and "roll=-a0" in c["best"], c
        first = got.first_flagged()
        (worker, _), = helpers(q.proc.pid, WORKER).items()
        os.kill(worker, signal.SIGKILL)
        fresh, _ = wait_helper(q.proc.pid, WORKER, {worker})
        # the new worker has filled its window and decided twice since
        checks = c["checks"]
        snap = q.wait_for(lambda s: check_of(s)["worker_exits"] == 1
                          and check_of(s)["checks"] >= checks + 2
                          and check_of(s).get("no_verdict", 0) == 0, timeout=120, poll=0.25)
        c = check_of(snap)
        seq, status = got.stop()
    assert c["worker_exits"] == 1 and c["suspect"] == 1 and c["raised"] == 1, c
    assert c["checks"] >= checks + 2 and c["fails"] >= 2, c
    after = seq >= first
    # the new worker's window (window_s, 10 s at 1024 Hz) came in meanwhile: a run whose
    # restart and two checks were quick receives just over 12 s
    assert after.sum() > 1024 * 10, "a new worker's window was received meanwhile"
    unflagged = seq[after & ((status & SUSPECT) == 0)]
    assert unflagged.size == 0, (f"{unflagged.size} samples published without "
                                 f"CONVENTION_SUSPECT after it was raised, from seq "
                                 f"{unflagged[:1]} (the worker {worker} was killed)")
    assert fresh != worker


def _metrics(snap: dict) -> str:
    url = f"http://127.0.0.1:{snap['metrics']['port']}/metrics"
    with urllib.request.urlopen(url, timeout=5) as r:
        return r.read().decode()


def test_windows_that_cannot_decide_keep_the_verdict_and_say_so(tmp_path: Path) -> None:
    """A still table for 30 s, then a seismic event (strong motion, then its decay): while
    no window can decide, ``no_verdict`` is 1 in ``quatd status`` and Prometheus, the
    state and the reason say why, and the log says it once a whole window has gone by
    without a verdict.  The wrong convention is raised in the strong motion; the decay's
    windows that cannot tell the conventions apart do not clear it (three of them did)."""
    with Subscriber("127.0.0.1:0") as sub, QuatdProcess(tmp_path, CHECKED.format(
            check="window_s = 8.0", sim='profile = "seismic"\nperiod_s = 30.0\nstill_s = 30.0',
            address=sub.address)) as q:
        got = Received(sub)
        got.start()
        snap = q.wait_for(lambda s: check_of(s)["state"] == "still" and "no check has "
                          "decided" in q.log.read_text(), timeout=60, poll=0.25)
        c = check_of(snap)
        assert c["state"] == "still" and c.get("no_verdict") == 1 and c["checks"] == 0, c
        assert c["reason"].startswith("no verdict: the table turned"), c
        assert c["reason"].endswith("CONVENTION_SUSPECT stays clear"), c
        text = _metrics(snap)
        assert re.search(r'quatd_stage_no_verdict\{[^}]*driver="ConventionCheck"\} 1\n', text)
        assert re.search(r'quatd_stage_state\{[^}]*state="still"\} 1\n', text), text
        said = [ln for ln in q.log.read_text().splitlines() if "no check has decided" in ln]
        assert len(said) == 1 and "below min_motion_deg" in said[0], said
        snap = q.wait_for(lambda s: check_of(s)["suspect"] == 1, timeout=90, poll=0.25)
        assert check_of(snap)["suspect"] == 1, check_of(snap)
        first = got.first_flagged()
        undecided = check_of(snap).get("undecided", 0)
        snap = q.wait_for(lambda s: check_of(s).get("undecided", 0) >= undecided + 3
                          or check_of(s)["suspect"] == 0, timeout=90, poll=0.25)
        c = check_of(snap)
        if c["state"] == "undecided":  # while it is (the decay may have ended meanwhile)
            assert c["no_verdict"] == 1 and "cannot tell apart" in c["reason"], c
            assert "CONVENTION_SUSPECT stays set" in c["reason"], c
        seq, status = got.stop()
    assert c.get("undecided", 0) >= undecided + 3 and c["suspect"] == 1, c
    assert c["raised"] == 1, c
    unflagged = seq[(seq >= first) & ((status & SUSPECT) == 0)]
    assert unflagged.size == 0, f"{unflagged.size} samples cleared by undecided windows"


# -- finding 6: the record writer ---------------------------------------------------------

def _record(q: QuatdProcess, out: Path, *args: str) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
    return subprocess.Popen([sys.executable, "-m", "quatd.cli", "record", "--config",
                             str(q.config), "--out", str(out), *args], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _sink(q: QuatdProcess) -> dict:
    return next(s for s in q.status()["sinks"] if s["driver"] == "RecordSink")


def _wait(q: QuatdProcess, predicate, timeout: float = 60.0) -> dict:
    """The record sink's counters once ``predicate`` holds (the last ones either way)."""
    end = time.monotonic() + timeout
    while True:
        try:
            c = _sink(q)
        except OSError:  # not listening yet
            c = None
        if (c is not None and predicate(c)) or time.monotonic() > end:
            return c
        time.sleep(0.05)


def _account(said: str, out: Path) -> dict:
    """What ``quatd record`` said at its end, held against the recording itself."""
    published = int(re.search(r"stopped: \d+ samples in, (\d+) out", said).group(1))
    m = re.search(r"(\d+) of (\d+) published samples are not in the recording \((\d+) "
                  r"dropped.*?; (\d+) lost.*?it holds (\d+)", said)
    assert m, said
    missing, of, dropped, lost, holds = map(int, m.groups())
    # the store as any Zarr reader has it: whole (every array cut back to the commit after
    # a writer stopped mid-chunk), and its seq
    ds = xr.open_zarr(out, consolidated=False)
    rows = ds.sizes["time"]
    assert rows == ds.attrs["rows"], (rows, ds.attrs["rows"])
    seq = ds["seq"].values
    assert of == published and missing == dropped + lost, said
    assert rows == holds == published - missing, (rows, said)
    assert np.all(np.diff(seq) > 0) and seq[0] >= 0 and seq[-1] < published
    return {"published": published, "rows": rows, "dropped": dropped, "lost": lost}


def test_a_killed_writer_is_counted_and_quatd_record_exits_3_saying_so(
        tmp_path: Path) -> None:
    """kill -9 of the writer while it holds rows: those rows and the ones queued to it are
    counted ``lost`` (they were in no counter before), the store holds exactly the
    published samples less the ones counted, and ``quatd record`` exits 3 saying how many
    (it exited 0 saying "N samples in, N out")."""
    out = tmp_path / "rec.zarr"
    q = QuatdProcess(tmp_path, sim_config("127.0.0.1:9", rate=2048, block=32))
    proc = _record(q, out, "--chunk", "2048")
    try:
        c = _wait(q, lambda c: c["recorded"] >= 2048 if "recorded" in c else
                  c["samples"] > 4000)
        assert c is not None, proc.stderr.read() if proc.poll() is not None else "no status"
        (writer, _), = helpers(proc.pid, WRITER).items()
        # mid-chunk: the writer holds rows of its next chunk
        held = c.get("recorded", 0)
        _wait(q, lambda c: c["samples"] - c.get("recorded", held) > 1000)
        os.kill(writer, signal.SIGKILL)
        wait_helper(proc.pid, WRITER, {writer})
        c = _wait(q, lambda c: c["writer_exits"] == 1 and c.get("recorded", 0) > held + 2048)
        proc.send_signal(signal.SIGTERM)
        said = proc.communicate(timeout=60)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 3, said
    got = _account(said, out)
    assert got["lost"] > 1000 and got["dropped"] > 0, got
    assert "Traceback" not in said, said


def _tmpfs(folder: Path, size: str):
    folder.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a {size} tmpfs for a full disk: {r.stderr.strip()}")


def test_a_full_disk_is_one_clear_line_counted_and_not_restarted_in_a_tight_loop(
        tmp_path: Path) -> None:
    """A 3 MB disk fills in seconds: the writer says so in one line (no traceback), every
    sample not recorded is counted, the writers that follow are started after delays that
    double (1, 2, 4 s ... : not every second), and ``quatd record`` exits 3."""
    disk = tmp_path / "disk"
    _tmpfs(disk, "3m")
    try:
        out = disk / "rec.zarr"
        q = QuatdProcess(tmp_path, sim_config("127.0.0.1:9", rate=4096, block=32))
        proc = _record(q, out, "--chunk", "2048")
        try:
            first = _wait(q, lambda c: c["writer_exits"] >= 1, timeout=90)
            assert first is not None and first["writer_exits"] >= 1, first
            t0 = time.monotonic()
            time.sleep(20.0)  # what the next 20 s bring: 1 + 2 + 4 + 8 s of delays at most
            later = _sink(q)
            proc.send_signal(signal.SIGTERM)
            said = proc.communicate(timeout=90)[1]
            waited = time.monotonic() - t0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        assert proc.returncode == 3, said
        lines = said.splitlines()
        assert all(ln.startswith("<") for ln in lines), said  # quatd's log lines, nothing raw
        full = [ln for ln in lines if "No space left" in ln]
        assert full and all("the disk is full" in ln for ln in full), said
        assert len(full) <= 6, full  # throttled: on the 1st, 2nd, 4th ... failure
        attempts = (later["writer_exits"] + later["start_errors"]
                    - first["writer_exits"] - first["start_errors"])
        assert attempts <= int(np.log2(waited + 1)) + 1, (attempts, later)
        got = _account(said, out)
        assert got["lost"] + got["dropped"] > 0 and got["rows"] > 0, got
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)
        if os.path.ismount(disk):
            subprocess.run(["umount", "-l", str(disk)], capture_output=True)


# -- finding 8: restarts never on the block path --------------------------------------------

FAST = """
[table]
id = "{name}"
sensors = 4
sample_rate_hz = 1024
block_size = 8
gravity = 1.0

[convention_check]
enabled = true

[[source]]
driver = "sim"
duration_s = 0
realtime = true
rotation_deg = 8.0
rotation_f_high_hz = 2.0
accel_amplitude = 0.2
gravity = 1.0
noise = 0.0005

[[sink]]
driver = "udp"
address = "127.0.0.1:9"
"""


def test_helpers_are_restarted_off_the_block_path(tmp_path: Path) -> None:
    """Two ``quatd record`` at 1024 Hz, block 8, the convention check on, side by side (the
    same load on both); in one a helper (the worker, the writer, in turn) is killed every
    second for 12 s (at least 12 kills).  Every helper started again is a child of the
    restart thread (a task of the daemon other than its main thread: the block path never
    forks or spawns), and
    the block path's time (stages and sinks per block, the daemon's own measure) is, at
    its 99.9th percentile, what the run without kills has (a fork from the block path cost
    8-11 ms each time: over ~1 700 blocks a run, a dozen such blocks would be its p99.9
    ten times over).  ``benchmarks/helper_restarts.py`` measures the same at 4096 Hz; the
    rate here only sets the CPU the test costs (two 4096 Hz daemons took 110 s of it)."""
    runs = {}
    procs = []
    try:
        for name in ("kills", "calm"):
            (tmp_path / name).mkdir()
            q = QuatdProcess(tmp_path / name, FAST.format(name=name))
            runs[name] = q
            procs.append(_record(q, tmp_path / name / "rec.zarr", "--chunk", "1024"))
        pid = procs[0].pid
        for q in runs.values():
            assert _wait(q, lambda c: c.get("recorded", c["samples"]) > 1024, 120)
        first = {WORKER: helpers(pid, WORKER), WRITER: helpers(pid, WRITER)}
        assert all(len(v) == 1 and set(v.values()) == {pid} for v in first.values()), first
        seen: dict[str, set[int]] = {m: set(v) for m, v in first.items()}
        restarted: list[tuple[int, int]] = []
        names: set[str] = set()
        killed: set[int] = set()
        kills = 0
        start = time.monotonic()
        turn = 0
        # a kill a second (when a helper is up: a restart waits its backoff) for 12 s and
        # until 12 kills, a minute at most
        while (time.monotonic() - start < 12.0 or kills < 12) and (
                time.monotonic() - start < 60.0):
            tick = time.monotonic() + 1.0
            for module in (WORKER, WRITER)[turn % 2:] + (WORKER, WRITER)[:turn % 2]:
                alive = {c: t for c, t in helpers(pid, module).items()}
                for c, t in alive.items():
                    if c not in seen[module]:
                        seen[module].add(c)
                        restarted.append((c, t))
                        with contextlib.suppress(OSError):
                            names.add(Path(f"/proc/{pid}/task/{t}/comm").read_text().strip())
                if alive:
                    victim = next(iter(alive))
                    os.kill(victim, signal.SIGKILL)
                    killed.add(victim)
                    kills += 1
                    break
            turn += 1
            time.sleep(max(0.0, tick - time.monotonic()))
        for module in (WORKER, WRITER):  # the last ones restarted
            c, t = wait_helper(pid, module, killed, timeout=60)
            if c not in seen[module]:
                restarted.append((c, t))
        snaps = {name: q.status() for name, q in runs.items()}
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
                p.communicate()
    assert kills >= 12, kills
    assert len(restarted) >= kills, (len(restarted), kills)
    on_main = [c for c, t in restarted if t == pid]
    assert not on_main, f"{len(on_main)} of {len(restarted)} restarts made by the block path"
    assert names and names <= {"restart-check", "restart-record"}, names
    check = check_of(snaps["kills"])
    sink = next(s for s in snaps["kills"]["sinks"] if s["driver"] == "RecordSink")
    # each kill seen by the daemon: a helper that stopped, or one killed while starting
    noticed = (check["worker_exits"] + check.get("start_errors", 0) + sink["writer_exits"]
               + sink["start_errors"])
    assert noticed == kills, (kills, check, sink)
    blk = {name: s["block_time_us"] for name, s in snaps.items()}
    assert blk["kills"]["p999"] <= 2 * blk["calm"]["p999"] + 200.0, blk
