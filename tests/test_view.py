"""``quatd view``: the page in a real browser (headless Chromium driven by Playwright) shows
what ``quatd.client`` receives from the same daemon, flags a stale attitude, and keeps up;
bad starts exit with a clear message."""

from __future__ import annotations

import os
import random
import select
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from quatd.drivers.peer import free_port

from quatd.client import Subscriber
from tests.faults import ROOT, QuatdProcess

CHROMIUM = "/usr/bin/chromium"
SCREENSHOT = ROOT / "benchmarks" / "results" / "view.png"


def _config(group: str, port: int, extra: str = "") -> str:
    return f"""
[table]
id = "view-{port}"
sensors = 2
sample_rate_hz = 1024
block_size = 16
order = "body"

[[source]]
driver = "sim"
profile = "sine"
rotation_deg = 10.0
duration_s = 0
realtime = true
attitude_stop_s = 4.0
{extra}

[[sink]]
driver = "udp"
address = "{group}:{port}"
include_angles = true

[[sink]]
driver = "udp"
address = "{group}:{port + 1}"
publish = "body"
"""


def _view(config: Path, listen: str = "127.0.0.1:0", seconds: float = 180.0
          ) -> tuple[subprocess.Popen, str]:
    env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
    proc = subprocess.Popen([sys.executable, "-m", "quatd.cli", "view", "--config",
                             str(config), "--listen", listen, "--seconds", str(seconds)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    end = time.monotonic() + 60
    while time.monotonic() < end:
        r, _, _ = select.select([proc.stdout], [], [], 1.0)
        if r:
            line = proc.stdout.readline()
            if line.startswith("view on "):
                return proc, line.split()[-1]
        if proc.poll() is not None:
            raise AssertionError(f"quatd view exited {proc.returncode}: {proc.stderr.read()}")
    proc.kill()
    raise AssertionError("quatd view did not start in 60 s")


@pytest.fixture
def streaming(tmp_path: Path, multicast_on_loopback):
    group = f"239.77.{random.randint(1, 250)}.{random.randint(1, 250)}"
    port = free_port()
    with QuatdProcess(tmp_path, _config(group, port)) as q:
        yield q, group, port


def test_the_page_shows_what_the_client_receives(streaming) -> None:
    from playwright.sync_api import sync_playwright

    assert Path(CHROMIUM).exists(), "the browser test needs Debian's chromium (.ci/run)"
    q, group, port = streaming
    received: dict[int, list[float]] = {}
    stop = threading.Event()

    def listen() -> None:  # the control loop's view of the same stream
        with Subscriber(f"{group}:{port}", timeout=0.2) as sub:
            while not stop.is_set():
                msg = sub.recv()
                if msg is not None:
                    received[int(msg.seq[-1])] = msg.data[-1].reshape(-1).tolist()

    t = threading.Thread(target=listen, daemon=True)
    t.start()
    view, url = _view(q.config)
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=[
                "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update",
                "--disable-sync"])
            page = browser.new_page(viewport={"width": 1200, "height": 1500})
            page.goto(url)
            page.wait_for_function("Number(document.body.dataset.updates || 0) > 10",
                                   timeout=30_000)
            # the latest numbers on the page against the client's, block by block
            checked = 0
            for _ in range(5):
                shown = page.evaluate("""() => {
                    const seq = Number(document.getElementById('latest-seq').textContent);
                    const v = [];
                    for (let k = 0; k < 2; k++) for (const a of ['x', 'y', 'z'])
                        v.push(Number(document.getElementById(`latest-world-${k}-${a}`)
                                      .textContent));
                    return [seq, v]; }""")
                seq, values = int(shown[0]), shown[1]
                end = time.monotonic() + 2
                while seq not in received and time.monotonic() < end:
                    time.sleep(0.02)
                assert seq in received, (seq, sorted(received)[-5:])
                for got, want in zip(values, received[seq], strict=True):
                    assert abs(got - want) <= 5e-7, (seq, values, received[seq])
                checked += 1
                time.sleep(0.3)
            assert checked == 5
            # the attitude stops 4 s in: the samples published meanwhile are flagged
            page.wait_for_function(
                "Number(document.getElementById('count-STALE').textContent) > 0",
                timeout=20_000)
            assert "STALE" in page.text_content("#flags-now")
            assert "STALE" in page.text_content("#latest-status")
            time.sleep(2.0)  # a few seconds of flagged samples beside the clean ones
            SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(SCREENSHOT), full_page=True)
            # keeping up for a minute: ~30 pushes a second reach the page and at most one
            # waits in the server (a push is made only when the last one has gone)
            n0 = int(page.evaluate("document.body.dataset.updates"))
            doc0 = page.evaluate("fetch('/api/latest').then(r => r.json())")
            time.sleep(60.0)
            n1 = int(page.evaluate("document.body.dataset.updates"))
            doc = page.evaluate("fetch('/api/latest').then(r => r.json())")
            assert 60 * 20 <= n1 - n0 <= 60 * 35, n1 - n0
            assert doc["server"]["skipped"] - doc0["server"]["skipped"] <= 60, doc["server"]
            assert doc["server"]["pages"] == 1
            assert doc["missed"] == 0 and doc["samples"] > 60_000
            assert doc["control"]["latency_bins_us"], doc["control"]
            assert float(page.text_content("#latency-p99").split()[0]) > 0
            browser.close()
    finally:
        stop.set()
        view.terminate()
        view.communicate(timeout=20)
    assert view.returncode == 0
    assert SCREENSHOT.stat().st_size > 20_000


def test_bad_starts_say_what_is_wrong(tmp_path: Path) -> None:
    group, port = "239.77.9.9", free_port()
    cfg = tmp_path / "down.toml"
    cfg.write_text(_config(group, port) + f'\n[daemon]\ncontrol_socket = "{tmp_path}/x.sock"\n')
    run = [sys.executable, "-m", "quatd.cli", "view", "--config"]
    r = subprocess.run([*run, str(cfg)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "quatd is not running for table" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    nosink = tmp_path / "nosink.toml"
    nosink.write_text('[[source]]\ndriver = "sim"\n[[sink]]\ndriver = "memory"\n')
    r = subprocess.run([*run, str(nosink)], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "has no udp sink" in r.stderr, r.stderr


def test_a_port_in_use_is_said(streaming) -> None:
    q, _, _ = streaming
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        listen = f"127.0.0.1:{taken.getsockname()[1]}"
        r = subprocess.run([sys.executable, "-m", "quatd.cli", "view", "--config",
                            str(q.config), "--listen", listen], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and f"--listen {listen}: " in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
