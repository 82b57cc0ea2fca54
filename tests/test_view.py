"""``quatd view``: the page in a real browser (headless Chromium driven by Playwright) shows
what ``quatd.client`` receives from the same daemon, charts it across the panel on a time
axis of seconds before now, flags a stale attitude, keeps up, starts its charts again when
the daemon starts a new run, and stays reachable under idle connections; the feed's
bookkeeping of restarts, late datagrams and time going back; bad starts exit with a clear
message.

Every test has its own ports (ephemeral: the view's, the sinks' picked free together), its
own multicast group (from the sinks' port and this process), its own control socket and
folder (``tmp_path``): safe beside any other test.  Waits are on what is waited for (the
daemon's READY, the page's rows and draws, a socket's answer), never on a sleep.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import resource
import select
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import pytest

from quatd.client import Subscriber
from quatd.view import server as view_server
from quatd.view.feed import LATE_LIMIT, Feed
from tests.faults import ROOT, QuatdProcess

CHROMIUM = "/usr/bin/chromium"
#: the first browser test's screenshot (issue 23), replaced whole (a test beside it may be
#: reading it); and, when QUATD_VIEW_SCREENSHOT names a file, there too (the README's:
#: QUATD_VIEW_SCREENSHOT=docs/view.png pytest tests/test_view.py -k charts_what)
SCREENSHOT = ROOT / "benchmarks" / "results" / "view.png"
RATE = 1024
BROWSER_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update",
                "--disable-sync"]
#: the trace must span this much of its canvas once the page holds a whole window
EXTENT = 0.90


def _ports(n: int) -> list[int]:
    """``n`` distinct udp ports free now (all held until all are picked)."""
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _group(port: int) -> str:
    """A multicast group of this test's own: from its port and this process."""
    return f"239.{78 + os.getpid() % 100}.{port >> 8}.{port & 255}"


def _config(ports: list[int], sensors: int = 2, body: bool = True, rigid: bool = False,
            stop_s: float | None = None, angles: bool = True) -> str:
    group = _group(ports[0])
    rigid_table = rigid_section = rigid_sim = channels = ""
    if rigid:
        rigid_table = ("position = [[0.75, 0.75, -0.5], [-0.75, 0.75, -0.5], "
                       "[0.0, -0.75, -0.5]]\n")
        rigid_section = ('[rigid_body]\nenabled = true\nresidual_limit = 0.05\n'
                         'channels = ["dof", "residual"]\n')
        rigid_sim = "rigid = true\n"
        channels = 'channels = ["dof", "residual"]\n'
    text = f"""
[table]
id = "view-{ports[0]}"
sensors = {sensors}
sample_rate_hz = {RATE}
block_size = 16
order = "body"
{rigid_table}
{rigid_section}
[[source]]
driver = "sim"
profile = "sine"
rotation_deg = 10.0
duration_s = 0
realtime = true
{rigid_sim}{"" if stop_s is None else f"attitude_stop_s = {stop_s}"}

[[sink]]
driver = "udp"
address = "{group}:{ports[0]}"
include_angles = {"true" if angles else "false"}
{channels}"""
    if body:
        text += f'\n[[sink]]\ndriver = "udp"\naddress = "{group}:{ports[1]}"\npublish = "body"\n'
    return text


def _view(config: Path, listen: str = "127.0.0.1:0", seconds: float = 180.0,
          nofile: int | None = None) -> tuple[subprocess.Popen, str]:
    env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}

    def limits() -> None:
        if nofile is not None:
            resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile))

    proc = subprocess.Popen([sys.executable, "-m", "quatd.cli", "view", "--config",
                             str(config), "--listen", listen, "--seconds", str(seconds)],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=limits)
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


@contextlib.contextmanager
def _viewing(config: Path, **kw):
    view, url = _view(config, **kw)
    try:
        yield view, url
    finally:
        if view.poll() is None:
            view.terminate()
        _, err = view.communicate(timeout=20)
        assert view.returncode == 0, err
        assert "Traceback" not in err, err


@contextlib.contextmanager
def _browser():
    from playwright.sync_api import sync_playwright

    assert Path(CHROMIUM).exists(), "the browser test needs Debian's chromium (.ci/run)"
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True,
                                     args=BROWSER_ARGS)
        try:
            yield browser
        finally:
            browser.close()


def _get(url: str, timeout: float = 5.0) -> dict:
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return json.loads(r.read())


# what a chart's canvas shows, read from its pixels: the columns where a trace is drawn (a
# saturated colour inside the plot: the grid, the frame and the labels are grey) and where
# the status band under it is red; the plot's corners and the "now" it was drawn for are
# the page's geometry, not its result
CANVAS = """(id) => {
  const c = document.querySelector(`#chart-${id} canvas`);
  const [x0, y0, x1, y1] = c.dataset.plot.split(",").map(Number);
  const [b0, b1] = c.dataset.band.split(",").map(Number);
  const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
  const at = (x, y) => { const i = 4 * (y * c.width + x); return [d[i], d[i + 1], d[i + 2]]; };
  const trace = [], red = [], grey = [];
  for (let x = 0; x < c.width; x++) {
    let t = false, g = 0;
    for (let y = y0 + 2; y < y1 - 1; y++) {
      const [r, gg, b] = at(x, y);
      if (Math.max(r, gg, b) - Math.min(r, gg, b) > 60) t = true;
      else if (r < 245 && Math.max(r, gg, b) - Math.min(r, gg, b) < 8) g++;
    }
    if (t) trace.push(x);
    grey.push(g / (y1 - y0 - 3));
    const [r, gg, b] = at(x, Math.round((b0 + b1) / 2));
    if (r > 180 && gg < 100 && b < 100) red.push(x);
  }
  return { width: c.width, cssWidth: c.getBoundingClientRect().width,
           right: c.getBoundingClientRect().right, plot: [x0, y0, x1, y1],
           now: Number(c.dataset.now), dpr: window.devicePixelRatio,
           first: trace[0], last: trace[trace.length - 1], columns: trace.length,
           red, grey };
}"""

TICKS = """(id) => {
  const c = document.querySelector(`#chart-${id} canvas`).getBoundingClientRect();
  return [...document.querySelectorAll(`#chart-${id} .axis .tick`)].map(t => {
    const b = t.getBoundingClientRect();
    return { text: t.textContent, s: Number(t.dataset.s), left: b.left, right: b.right,
             centre: (b.left + b.right) / 2 - c.left };
  });
}"""


def _wait_drawn(page, timeout_ms: int = 10_000) -> None:
    """Until the page has drawn its charts again after now."""
    n = int(page.evaluate("Number(document.body.dataset.draws || 0)"))
    page.wait_for_function(f"Number(document.body.dataset.draws || 0) > {n}",
                           timeout=timeout_ms)


def _check_charts(page, ids: list[str], window_s: float = 10.0) -> dict:
    """Every chart of ``ids``: the trace spans >= EXTENT of its canvas and reaches the right
    edge (now), the time axis reads -10 s ... -1 s, now under gridlines at its labels."""
    out = {}
    for cid in ids:
        px = page.evaluate(CANVAS, cid)
        x0, _, x1, _ = px["plot"]
        extent = (px["last"] - px["first"] + 1) / px["width"]
        assert extent >= EXTENT, (cid, extent, px["first"], px["last"], px["width"])
        # continuous (a column without trace would be a hole) and ending at now, less the
        # time the latest block took to reach the page
        assert px["columns"] >= 0.98 * (px["last"] - px["first"] + 1), (cid, px["columns"])
        assert px["last"] >= x1 - 0.02 * (x1 - x0), (cid, px["last"], x1)
        ticks = page.evaluate(TICKS, cid)
        assert [t["text"] for t in ticks] == [f"-{s} s" for s in range(10, 0, -1)] + ["now"]
        scale = px["dpr"]
        for t in ticks:
            want = (x0 + (window_s - t["s"]) / window_s * (x1 - x0)) / scale
            assert abs(t["centre"] - want) <= 1.5, (cid, t, want)
            col = round(want * scale)
            assert max(px["grey"][col - 1:col + 2]) >= 0.5, (cid, t["text"], "no gridline")
        for a, b in itertools.pairwise(ticks):
            assert a["right"] <= b["left"], (cid, "labels overlap", a, b)
        out[cid] = px | {"extent": extent}
    return out


def _latest_matches(page, received: dict[int, dict], sensors: int) -> None:
    """The page's latest numbers against the client's, for the sample it shows."""
    shown = page.evaluate(f"""() => {{
        const num = id => Number(document.getElementById(id).textContent);
        const v = [], dof = [];
        for (let k = 0; k < {sensors}; k++) for (const a of ['x', 'y', 'z'])
            v.push(num(`latest-world-${{k}}-${{a}}`));
        for (let j = 0; j < 6; j++) if (document.getElementById(`latest-dof-${{j}}`))
            dof.push(num(`latest-dof-${{j}}`));
        return [num('latest-seq'), v, dof]; }}""")
    seq, values, dof = int(shown[0]), shown[1], shown[2]
    end = time.monotonic() + 2
    while seq not in received and time.monotonic() < end:
        time.sleep(0.02)
    assert seq in received, (seq, sorted(received)[-5:])
    want = received[seq]
    np.testing.assert_allclose(values, want["world"], atol=5e-7, err_msg=str(seq))
    if "dof" in want:
        np.testing.assert_allclose(dof, want["dof"], atol=5e-7, err_msg=str(seq))


class _Client(threading.Thread):
    """The control loop's view of the same stream: each block's latest sample, by seq."""

    def __init__(self, address: str) -> None:
        super().__init__(daemon=True)
        self.sub = Subscriber(address, timeout=0.2)
        self.received: dict[int, dict] = {}
        self.stop = threading.Event()

    def run(self) -> None:
        with self.sub:
            while not self.stop.is_set():
                msg = self.sub.recv()
                if msg is not None:
                    last = {"world": msg.data[-1].reshape(-1).tolist()}
                    if "dof" in msg.channels:
                        last["dof"] = msg.channels["dof"][-1].tolist()
                    self.received[int(msg.seq[-1])] = last

    def __enter__(self) -> _Client:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.join(2.0)


def _open_page(browser, url: str, width: int = 1400) -> tuple[object, list[str]]:
    """A page at ``width`` px that has taken a few pushes and shown their numbers."""
    page = browser.new_page(viewport={"width": width, "height": 900})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    page.wait_for_function("Number(document.body.dataset.updates || 0) > 3 && "
                           "Number(document.body.dataset.shown || 0) > 0", timeout=30_000)
    return page, errors


def _wait_window(page) -> float:
    """Until the page holds 10 s of data (its oldest row at or past the window's left
    edge); the seconds it waited."""
    t0 = time.monotonic()
    page.wait_for_function("""() => { const w = state.traces.world;
        return w && w.t.length && w.t[0] <= w.nowT - 10.0; }""", timeout=30_000)
    return time.monotonic() - t0


@pytest.mark.process
def test_the_page_charts_what_the_client_receives(tmp_path: Path, multicast_on_loopback
                                                   ) -> None:
    """World, body and attitude charted across the panel (1 400 and 1 024 px wide) on a
    time axis of seconds before now, the status band red from where the attitude stopped,
    the numbers the client's, ~30 pushes a second; the README's screenshot."""
    ports = _ports(2)
    stop_s, sensors = 8.0, 2
    with QuatdProcess(tmp_path, _config(ports, sensors, stop_s=stop_s)) as q, \
            _Client(f"{_group(ports[0])}:{ports[0]}") as client, \
            _viewing(q.config) as (_, url), _browser() as browser:
        page, errors = _open_page(browser, url)
        for _ in range(5):  # the latest numbers on the page against the client's
            _latest_matches(page, client.received, sensors)
            page.wait_for_function(f"state.updates > {page.evaluate('state.updates')}")
        # the pushes a second from here (the page's first second, its first whole document
        # and its code's warming up, aside) to a whole window held
        n0, t0 = int(page.evaluate("state.updates")), time.monotonic()
        _wait_window(page)
        rate = (int(page.evaluate("state.updates")) - n0) / (time.monotonic() - t0)
        _wait_drawn(page)
        ids = [f"{kind}-{k}" for k in range(sensors) for kind in ("world", "body")]
        charts = _check_charts(page, [*ids, "angles"])
        # the attitude stops at stop_s: the band is red from there on (from the left edge
        # when the view came later), not before
        px = charts["world-0"]
        x0, _, x1, _ = px["plot"]
        left = px["now"] - 10.0
        start = x0 + (max(stop_s, left) - left) / 10.0 * (x1 - x0)
        assert px["red"], "no flagged sample in the band"
        assert abs(px["red"][0] - start) <= 0.25 / 10.0 * (x1 - x0), (px["red"][0], start)
        assert len(px["red"]) >= 0.95 * (px["red"][-1] - px["red"][0] + 1)
        assert px["red"][-1] >= x1 - 0.02 * (x1 - x0)
        assert int(page.text_content("#count-STALE")) > 0
        assert "STALE" in page.text_content("#flags-now")
        assert "STALE" in page.text_content("#latest-status")
        # keeping up: pushes all along, each asked for by the page (at most two on their
        # way), never more than the server's 30 a second, and what it shows is the newest
        # the control loop has.  The rate itself (25-29 a second on a quiet 2-core host,
        # 12 when the machine runs four times what its cores hold) is measured by
        # benchmarks/view.py, not bounded here
        assert 5 <= rate <= 32, rate
        doc, before, after, shown = page.evaluate("""() => { const before = state.updates;
            return fetch('/api/latest').then(r => r.json()).then(doc => [doc, before,
                state.updates, Number(document.getElementById('latest-seq').textContent)]);
            }""")
        # the page took, when the server answered, between `before` and `after` pushes
        pushed = doc["server"]["pushed"]
        assert pushed >= before and pushed - after <= view_server.IN_FLIGHT, (
            doc["server"], before, after)
        assert max(client.received) - shown <= 0.5 * RATE, (max(client.received), shown)
        assert doc["server"]["pages"] == 1
        assert doc["missed"] == 0 and doc["samples"] > 9 * RATE
        assert doc["control"]["latency_bins_us"], doc["control"]
        assert float(page.text_content("#latency-p99").split()[0]) > 0
        # readable at 1024 px: nothing wider than the window, the charts redrawn across
        # their new width
        page.set_viewport_size({"width": 1024, "height": 900})
        _wait_drawn(page)
        _wait_drawn(page)
        assert page.evaluate("document.documentElement.scrollWidth") <= 1024
        narrow = _check_charts(page, [*ids, "angles"])
        assert all(c["right"] <= 1024 for c in narrow.values())
        assert narrow["world-0"]["cssWidth"] < charts["world-0"]["cssWidth"]
        assert not errors, errors
        shot = tmp_path / "view.png"
        page.screenshot(path=str(shot), full_page=True)
    assert shot.stat().st_size > 20_000
    also = os.environ.get("QUATD_VIEW_SCREENSHOT")
    for dest in [SCREENSHOT, *([ROOT / also] if also else [])]:
        dest.parent.mkdir(parents=True, exist_ok=True)
        part = dest.with_name(f".{dest.name}.{os.getpid()}")
        part.write_bytes(shot.read_bytes())
        part.replace(dest)


@pytest.mark.process
def test_the_stage_channels_are_charted(tmp_path: Path, multicast_on_loopback) -> None:
    """The rigid-body stage's dof (translation and rotation apart) and residual charted
    across the panel with the numbers the client gets; the attitude, which no sink
    carries, says why it is not charted."""
    ports = _ports(1)
    sensors = 3
    with QuatdProcess(tmp_path, _config(ports, sensors, body=False, rigid=True,
                                        angles=False)) as q, \
            _Client(f"{_group(ports[0])}:{ports[0]}") as client, \
            _viewing(q.config) as (_, url), _browser() as browser:
        page, errors = _open_page(browser, url, width=1024)
        _latest_matches(page, client.received, sensors)
        _wait_window(page)
        _wait_drawn(page)
        _check_charts(page, [f"world-{k}" for k in range(sensors)]
                      + ["dof-0", "dof-3", "residual-0"])
        assert page.text_content("#chart-dof-0 .legend") == "xyz"
        assert page.text_content("#chart-dof-3 .legend") == "rxryrz"
        assert page.text_content("#chart-residual-0 .legend") == "012"
        assert "rad/s" in page.text_content("#chart-dof-3 .title")
        assert "include_angles = true" in page.text_content("#chart-angles .why")
        assert not page.query_selector("#chart-angles canvas")
        _latest_matches(page, client.received, sensors)
        assert not errors, errors


@pytest.mark.process
def test_a_new_run_of_the_daemon_starts_the_charts_again(tmp_path: Path,
                                                          multicast_on_loopback) -> None:
    """A page open across a restart drops the old run's rows and charts the new run; one
    opened after it shows the new run's samples as the newest."""
    ports = _ports(1)
    newest = "() => { const w = state.traces.world; return w ? Math.max(...w.seq) : -1; }"
    with QuatdProcess(tmp_path, _config(ports, sensors=1, body=False)) as q, \
            _viewing(q.config) as (_, url), _browser() as browser:
        before, _ = _open_page(browser, url, width=1024)
        # 4 s of the first run on the page
        before.wait_for_function("Number(document.getElementById('latest-seq').textContent)"
                                 f" >= {4 * RATE}", timeout=30_000)
        assert q.stop() == 0
        old = int(before.evaluate(newest))
        assert old >= 4 * RATE
        q.start()
        # the page open across the restart charts the new run within 3 s: every row it
        # holds is the new run's, and they come
        before.wait_for_function(f"""() => {{ const w = state.traces.world;
            return w && w.seq.length > 20 && Math.max(...w.seq) < {old}; }}""",
                                 timeout=3_000)
        after, _ = _open_page(browser, url, width=1024)  # a page opened after it
        latest = int(after.text_content("#latest-seq"))
        assert int(after.evaluate(newest)) < old
        assert latest - int(after.evaluate(newest)) < 0.2 * RATE
        # drawn: the trace covers the new run only, not the old run's seconds
        _wait_drawn(before)
        px = before.evaluate(CANVAS, "world-0")
        x0, _, x1, _ = px["plot"]
        run_s = int(before.text_content("#latest-seq")) / RATE
        assert (px["last"] - px["first"]) / (x1 - x0) <= (run_s + 0.5) / 10.0, (px, run_s)
        before.wait_for_function("document.getElementById('state').textContent"
                                 ".includes('started over 1 time')", timeout=2_000)
        doc = _get(url + "api/latest")
        assert doc["streams"]["restarts"] == 1 and doc["streams"]["late"] == 0, doc["streams"]


def _half_sent(host: str, port: int, n: int) -> list[socket.socket]:
    socks = []
    for _ in range(n):
        s = socket.create_connection((host, port), timeout=5.0)
        s.sendall(b"GET /api/latest HTTP/1.1\r\nHost: quatd\r\n")  # never the blank line
        socks.append(s)
    return socks


def _kept_alive(host: str, port: int) -> tuple[socket.socket, bytes]:
    """A connection that made one whole request and stays open (HTTP/1.1 keep-alive)."""
    s = socket.create_connection((host, port), timeout=5.0)
    s.sendall(b"GET /favicon.ico HTTP/1.1\r\nHost: quatd\r\n\r\n")
    try:
        return s, s.recv(4096)
    except ConnectionResetError:
        return s, b""


def _all_closed(socks: list[socket.socket], within: float) -> list[socket.socket]:
    """Those of ``socks`` the other end has not closed ``within`` s from now (each must
    have nothing more to say)."""
    poll = select.poll()  # select() cannot watch descriptors past 1 023
    open_ = {s.fileno(): s for s in socks}
    for fd in open_:
        poll.register(fd, select.POLLIN)
    end = time.monotonic() + within
    while open_ and time.monotonic() < end:
        for fd, _ in poll.poll(200):
            with contextlib.suppress(ConnectionResetError):
                assert open_[fd].recv(4096) == b"", "an answer where none was due"
            poll.unregister(fd)
            del open_[fd]
    return list(open_.values())


@pytest.mark.process
def test_idle_connections_cannot_lock_the_page_out(tmp_path: Path,
                                                    multicast_on_loopback) -> None:
    """1 100 connections that never finish their request (the view at the usual 1 024
    descriptors): the page still answers while they are open, they are closed within the
    read timeout, each counted; connections beyond the cap are refused at once, idle
    kept-alive ones closed."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    need = 2048
    if hard != resource.RLIM_INFINITY and hard < need:
        pytest.skip(f"this test opens {need} sockets (hard limit {hard})")
    ports = _ports(1)
    resource.setrlimit(resource.RLIMIT_NOFILE, (max(soft, need), hard))
    socks: list[socket.socket] = []
    try:
        with QuatdProcess(tmp_path, _config(ports, sensors=1, body=False)) as q, \
                _viewing(q.config, nofile=1024) as (_, url):
            host, port = url.split("/")[2].split(":")
            socks = _half_sent(host, int(port), 1100)
            t0 = time.monotonic()
            doc = _get(url + "api/latest", timeout=2.0)  # reachable while they are open
            assert time.monotonic() - t0 < 2.0
            assert doc["latest"]["seq"] >= 0
            # every one of them closed by the view, within the read timeout of its opening
            # (the last ones) or at once (the oldest, for a newer one)
            left = _all_closed(socks, view_server.READ_TIMEOUT_S + 2.0)
            assert not left, f"{len(left)} of {len(socks)} still open"
            srv = _get(url + "api/latest")["server"]
            assert srv["evicted"] + srv["timeouts"] == len(socks), srv
            assert srv["timeouts"] >= 1 and srv["evicted"] >= 1, srv  # both bounds at work
            for s in socks:
                s.close()
            # idle connections that did make a request, up to the cap; one more is closed
            # at once, unanswered; the others when their keep-alive runs out
            cap = view_server.MAX_CONNECTIONS
            socks = []
            for _ in range(cap):
                s, answer = _kept_alive(host, int(port))
                socks.append(s)
                assert answer.startswith(b"HTTP/1.1 204"), answer
            s, answer = _kept_alive(host, int(port))
            socks.append(s)
            assert answer == b"", answer
            left = _all_closed(socks[:-1], view_server.READ_TIMEOUT_S + 1.0 + 2.0)
            assert not left, f"{len(left)} of {cap} kept-alive ones still open"
            srv = _get(url + "api/latest", timeout=2.0)["server"]
            assert srv["refused"] >= 1 and srv["open"] <= 2, srv
    finally:
        for s in socks:
            s.close()
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


# -- the feed's bookkeeping, fed datagrams made here (msgpack, the schema's own order) -----

def _datagram(block: int, seq: np.ndarray, t: np.ndarray, sent_ns: int,
              status: np.ndarray | None = None) -> bytes:
    n = len(seq)
    status = np.zeros(n, np.uint16) if status is None else status
    return msgpack.packb({
        "v": 1, "table": "feed", "block": block, "seq0": int(seq[0]), "t0": float(t[0]),
        "rate": float(RATE), "n": n, "k": 1, "frame": "world", "order": "xyz", "units": "g",
        "dtype": "<f8", "recv_ns": sent_ns - 1000, "sent_ns": sent_ns,
        "seq": seq.astype("<i8").tobytes(), "t": t.astype("<f8").tobytes(),
        "status": status.astype("<u2").tobytes(),
        "data": np.stack([t, -t, 2 * t], axis=1).astype("<f8").tobytes()},
        use_bin_type=True)


def test_the_feed_follows_new_runs_late_datagrams_and_time_going_back(tmp_path: Path
                                                                       ) -> None:
    path = tmp_path / "feed.sock"
    feed = Feed([{"address": f"unix:{path}", "publish": "world"}], RATE, 1,
                str(tmp_path / "none.sock")).start()
    tx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    clock = [10**12]

    def send(block: int, first: int, n: int = 16, rate: float = RATE, sent: int | None = None,
             status: np.ndarray | None = None, seq: np.ndarray | None = None) -> None:
        clock[0] += 10**7
        s = np.arange(first, first + n) if seq is None else seq
        tx.sendto(_datagram(block, s, np.arange(first, first + n) / rate,
                            clock[0] if sent is None else sent, status), str(path))

    def settle(blocks: int, late: int = 0) -> None:
        end = time.monotonic() + 5
        while time.monotonic() < end:
            s = feed.update(None)
            if s["blocks"] == blocks and s["streams"]["late"] == late:
                return
            time.sleep(0.005)
        raise AssertionError(f"feed: {feed.update(None)['blocks']} blocks, want {blocks}")

    try:
        flagged = np.zeros(16, np.uint16)
        flagged[5] = 1  # between two rows (rows at 0 and 11: slots of 10 ms at 1024 Hz)
        for b in range(64):  # run 1: 1 s
            send(b, 16 * b, status=flagged if b == 0 else None)
        settle(64)
        page = feed.update({})  # a page opened now: every row, oldest first
        w = page["traces"]["world"]
        assert w["seq"][:3] == [0, 11, 21] and len(w["seq"]) == 100, w["seq"][:5]
        np.testing.assert_allclose(np.array(w["values"])[:, 0], np.array(w["t"]))
        assert page["flags"]["seq"][:2] == [0, 11]
        assert page["flags"]["values"][:3] == [0, 1, 0]  # the flag between the rows is kept
        after = {k: (v["epoch"], v["last"]) for k, v in page["traces"].items()}
        # a late datagram (sent before the latest one) is skipped and counted
        send(10, 160, sent=clock[0] - 5 * 10**7)
        settle(64, late=1)
        assert feed.update(after)["traces"]["world"]["seq"] == []
        # a new run: block number and samples back, the sender's clock on
        for b in range(8):
            send(b, 16 * b)
        settle(72, late=1)
        doc = feed.update(after)
        w = doc["traces"]["world"]
        assert w["epoch"] == after["world"][0] + 1 and w["seq"][0] == 0
        assert max(w["seq"]) < 128 and doc["latest"]["seq"] == 127
        assert feed.update({})["traces"]["world"]["seq"][-1] == max(w["seq"])  # a new page
        assert doc["streams"]["restarts"] == 1
        # the samples' time goes back within a run (block numbers go on)
        for b in range(100, 104):
            send(b, 16 * (b - 100))
        settle(76, late=1)
        doc = feed.update({})
        assert doc["streams"]["counter_back"] == 1
        assert doc["traces"]["world"]["seq"][0] == 0 and max(doc["traces"]["world"]["seq"]) < 64
        # a sender whose clock is behind (another host): late at first, then a new run
        for b in range(LATE_LIMIT + 4):
            send(b, 16 * b, sent=10**9 + b * 10**7)
        settle(76 + 4, late=1 + LATE_LIMIT)
        assert feed.update({})["streams"]["restarts"] == 2
        # no counters (seq -1): charted by time all the same
        for b in range(20, 30):
            send(b + 100, 16 * b, seq=np.full(16, -1))
        settle(90, late=1 + LATE_LIMIT)
        t = feed.update({})["traces"]["world"]["t"]
        assert t[-1] >= 29 * 16 / RATE and np.all(np.diff(t) > 0)
        # a block without a time: the numbers shown, no row charted, nothing broken
        clock[0] += 10**7
        tx.sendto(_datagram(200, np.arange(480, 496), np.full(16, np.nan), clock[0]),
                  str(path))
        settle(91, late=1 + LATE_LIMIT)
        doc = feed.update({})
        json.dumps(doc, allow_nan=False)  # what a page's JSON.parse takes
        assert doc["latest"]["seq"] == 495 and doc["traces"]["world"]["t"] == t
        assert doc["streams"]["errors"] == 0
        send(201, 496)
        settle(92, late=1 + LATE_LIMIT)
        assert feed.update({})["traces"]["world"]["seq"][-1] >= 496
    finally:
        tx.close()
        feed.close()


@pytest.mark.process
def test_bad_starts_say_what_is_wrong(tmp_path: Path) -> None:
    ports = _ports(2)
    cfg = tmp_path / "down.toml"
    cfg.write_text(_config(ports) + f'\n[daemon]\ncontrol_socket = "{tmp_path}/x.sock"\n')
    run = [sys.executable, "-m", "quatd.cli", "view", "--config"]
    r = subprocess.run([*run, str(cfg)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "quatd is not running for table" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    nosink = tmp_path / "nosink.toml"
    nosink.write_text('[[source]]\ndriver = "sim"\n[[sink]]\ndriver = "memory"\n')
    r = subprocess.run([*run, str(nosink)], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "has no udp sink" in r.stderr, r.stderr


@pytest.mark.process
def test_a_port_in_use_is_said(tmp_path: Path, multicast_on_loopback) -> None:
    with QuatdProcess(tmp_path, _config(_ports(2))) as q, socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        listen = f"127.0.0.1:{taken.getsockname()[1]}"
        r = subprocess.run([sys.executable, "-m", "quatd.cli", "view", "--config",
                            str(q.config), "--listen", listen], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and f"--listen {listen}: " in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
