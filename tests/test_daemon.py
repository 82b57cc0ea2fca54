"""The service as a real process: sd_notify, watchdog, signals, status, check-config."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from quatd.client import Subscriber
from quatd.service.control import query

#: every test here starts a process (make test-quick leaves them out)
pytestmark = pytest.mark.process

ROOT = Path(__file__).resolve().parent.parent
QUATD = [sys.executable, "-m", "quatd.cli"]


def write_config(tmp: Path, sink_address: str, extra: str = "", rate: float = 1024,
                 block: int = 32, source: str | None = None) -> Path:
    src = source or ('[[source]]\ndriver = "sim"\nprofile = "sine"\nrotation_deg = 15.0\n'
                     'duration_s = 0\nrealtime = true\n')
    text = f"""
[table]
id = "t1"
sensors = 4
sample_rate_hz = {rate}
block_size = {block}

[daemon]
control_socket = "{tmp / 'ctl.sock'}"
{extra}

{src}

[[sink]]
driver = "udp"
address = "{sink_address}"
"""
    p = tmp / "quatd.toml"
    p.write_text(text)
    return p


class NotifySocket:
    """A stand-in for systemd's notification socket."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.1)
        self.messages: list[tuple[float, dict[str, str]]] = []

    def collect(self, until: float) -> None:
        while time.monotonic() < until:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            fields = dict(line.split("=", 1) for line in data.decode().splitlines())
            self.messages.append((time.monotonic(), fields))

    def wait_for(self, key: str, timeout: float) -> dict[str, str]:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for _, m in self.messages:
                if key in m:
                    return m
            self.collect(min(end, time.monotonic() + 0.1))
        raise AssertionError(f"no {key} within {timeout} s; got {self.messages}")

    def close(self) -> None:
        self.sock.close()
        os.unlink(self.path)


def start(config: Path, env: dict | None = None) -> subprocess.Popen:
    e = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "WATCHDOG_USEC")}
    e.update(env or {})
    return subprocess.Popen([*QUATD, "run", "--config", str(config)], cwd=ROOT, env=e,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture
def proc_guard():
    procs: list[subprocess.Popen] = []
    yield procs
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait(5)


def test_notify_ready_status_watchdog_stopping(tmp_path, proc_guard):
    ns = NotifySocket(tmp_path / "notify.sock")
    with Subscriber("127.0.0.1:0") as sub:
        cfg = write_config(tmp_path, sub.address)
        p = start(cfg, {"NOTIFY_SOCKET": ns.path, "WATCHDOG_USEC": "200000"})
        proc_guard.append(p)
        ready = ns.wait_for("READY", timeout=60)
        assert ready["READY"] == "1" and "samples out" in ready.get("STATUS", "")
        ns.collect(time.monotonic() + 1.5)
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=10) == 0
        ns.collect(time.monotonic() + 0.3)
    ns.close()
    kinds = [next(iter(m)) if len(m) == 1 else "READY" for _, m in ns.messages]
    assert kinds[0] == "READY" and kinds[-1] == "STOPPING"
    pings = [t for t, m in ns.messages if m.get("WATCHDOG") == "1"]
    assert len(pings) >= 8
    gaps = np.diff(pings)
    assert 0.05 < float(np.median(gaps)) < 0.2  # half of WATCHDOG_USEC = 0.1 s
    assert any("STATUS" in m and "samples out" in m["STATUS"] for _, m in ns.messages[1:])


def test_sigterm_mid_stream_delivers_every_block_and_exits_fast(tmp_path, proc_guard):
    with Subscriber("127.0.0.1:0") as sub:
        cfg = write_config(tmp_path, sub.address)
        p = start(cfg)
        proc_guard.append(p)
        msgs = []
        first = sub.recv(timeout=60)
        assert first is not None
        msgs.append(first)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            if (m := sub.recv(timeout=0.1)) is not None:
                msgs.append(m)
        t_kill = time.monotonic()
        p.send_signal(signal.SIGTERM)
        while (m := sub.recv(timeout=0.5)) is not None:
            msgs.append(m)
        rc = p.wait(timeout=10)
        took = time.monotonic() - t_kill
        _, err = p.communicate()
    assert rc == 0, err
    assert took < 1.5, f"exit took {took:.2f} s"
    seq = np.concatenate([m.seq for m in msgs])
    np.testing.assert_array_equal(seq, np.arange(len(seq)))  # nothing lost, in order
    assert all(m.missed_before == 0 for m in msgs)
    m = re.search(r"stopped: (\d+) samples in, (\d+) out", err)
    assert m is not None, err
    assert int(m.group(1)) == int(m.group(2)) == len(seq)


def test_status_over_the_control_socket(tmp_path, proc_guard):
    with Subscriber("127.0.0.1:0") as sub:
        cfg = write_config(tmp_path, sub.address)
        p = start(cfg)
        proc_guard.append(p)
        assert sub.recv(timeout=60) is not None
        ctl = tmp_path / "ctl.sock"
        assert stat.S_IMODE(ctl.stat().st_mode) == 0o600
        snap = query(str(ctl))  # a block was received, so it was counted and timed
        assert snap["table"] == "t1" and snap["counters"]["samples_out"] > 0
        assert snap["latency_us"]["count"] > 0
        out = subprocess.run([*QUATD, "status", "--config", str(cfg)], cwd=ROOT,
                             capture_output=True, text=True, timeout=30)
        assert out.returncode == 0 and "samples  in" in out.stdout
        js = subprocess.run([*QUATD, "status", "--socket", str(ctl), "--json"], cwd=ROOT,
                            capture_output=True, text=True, timeout=30)
        assert json.loads(js.stdout)["sinks"][0]["driver"] == "UdpSink"
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=10) == 0
    assert not ctl.exists()  # removed on exit
    missing = subprocess.run([*QUATD, "status", "--socket", str(ctl)], cwd=ROOT,
                             capture_output=True, text=True, timeout=30)
    assert missing.returncode == 1 and "cannot reach" in missing.stderr


def test_sighup_revalidates_and_keeps_running(tmp_path, proc_guard):
    with Subscriber("127.0.0.1:0") as sub:
        cfg = write_config(tmp_path, sub.address)
        p = start(cfg)
        proc_guard.append(p)
        assert sub.recv(timeout=60) is not None
        cfg.write_text(cfg.read_text().replace("sensors = 4", "sensors = 0"))
        p.send_signal(signal.SIGHUP)
        time.sleep(0.5)
        assert p.poll() is None and sub.recv(timeout=2) is not None
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=10)
    assert p.returncode == 0
    assert "SIGHUP" in err and "table.sensors" in err and "keeping the running" in err


def test_realtime_options_are_applied_or_refused_in_the_log(tmp_path, proc_guard):
    extra = "cpu_affinity = [0]\nsched_fifo_priority = 1\nmlockall = true\n"
    with Subscriber("127.0.0.1:0") as sub:
        cfg = write_config(tmp_path, sub.address, extra=extra)
        p = start(cfg)
        proc_guard.append(p)
        assert sub.recv(timeout=60) is not None
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=10)
    assert p.returncode == 0
    for what in ("cpu_affinity", "SCHED_FIFO", "mlockall" if "refused" in err else "memory"):
        assert what in err


def test_the_stop_says_which_sink_did_not_deliver_everything(tmp_path):
    """The run's last lines name each sink that was handed samples and did not deliver them
    (its loss counters), not only "N samples out": a record sink's dropped blocks were said
    nowhere at the end of ``quatd run``.  Here one UDP sink has a reader, one has none."""
    reader = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    reader.bind(("127.0.0.1", 0))
    reader.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    try:
        cfg = write_config(tmp_path, f"127.0.0.1:{reader.getsockname()[1]}", source=(
            '[[source]]\ndriver = "sim"\nduration_s = 0.5\nrealtime = true\n'))
        cfg.write_text(cfg.read_text() + '\n[[sink]]\ndriver = "udp"\naddress = "127.0.0.1:9"\n')
        r = subprocess.run([*QUATD, "run", "--config", str(cfg)], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
    finally:
        reader.close()
    assert r.returncode == 0, r.stderr
    said = [ln for ln in r.stderr.splitlines() if "did not deliver everything" in ln]
    assert len(said) == 1, r.stderr
    m = re.search(r"sink 1 \(UdpSink\) did not deliver everything published: refused (\d+)$",
                  said[0])
    assert m and int(m.group(1)) > 0, said


def test_bad_config_exits_2_with_every_problem(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[table]\nsensors = 0\norder = "up"\n[[source]]\ndriver = "sim"\n')
    r = subprocess.run([*QUATD, "run", "--config", str(bad)], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2
    for want in ("table.sensors", "table.order", "sink: Field required"):
        assert want in r.stderr


def test_startup_failure_exits_1(tmp_path):
    cfg = write_config(tmp_path, "127.0.0.1:9", source='[[source]]\ndriver = "udp"\n'
                       'address = "127.0.0.1:1"\n')  # privileged port: bind refused?
    if os.geteuid() == 0:
        # root may bind port 1; occupy a port instead so the bind fails for sure
        holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        holder.bind(("127.0.0.1", 0))
        port = holder.getsockname()[1]
        cfg.write_text(cfg.read_text().replace("127.0.0.1:1", f"127.0.0.1:{port}"))
    r = subprocess.run([*QUATD, "run", "--config", str(cfg)], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 1 and "start-up failed" in r.stderr


# --- check-config --------------------------------------------------------------------

CONFIGS = sorted((ROOT / "config").glob("*.toml"))
CASES = sorted((ROOT / "tests" / "testcases").glob("*/config.toml"))


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_every_shipped_config_is_valid(path):
    r = subprocess.run([*QUATD, "check-config", str(path)], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.parametrize("path", CASES, ids=[p.parent.name for p in CASES])
def test_broken_configs_give_their_expected_errors(path):
    r = subprocess.run([*QUATD, "check-config", str(path)], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    expected = (path.parent / "expected.txt").read_text().splitlines()
    assert r.returncode == 2
    assert r.stdout.splitlines() == expected


def test_check_config_missing_file(tmp_path):
    r = subprocess.run([*QUATD, "check-config", str(tmp_path / "nope.toml")], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "cannot read file" in r.stdout
