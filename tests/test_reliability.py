"""Fault injection against a real ``quatd run`` process (one test per row of RELIABILITY.md).

Every test drives the daemon into a fault, checks the defined behaviour (flag, count, log,
recover) from its published output and its control-socket counters, and checks that it is
still alive and correct afterwards.
"""

from __future__ import annotations

import contextlib
import os
import random
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from quatd.drivers.peer import free_port
from quatd.drivers.sim.source import SimSource

from quatd.client import Subscriber
from quatd.stream.block import Block
from quatd.stream.config import validate
from quatd.stream.status import Status
from quatd.wire.schema import Encoder
from tests.faults import QuatdProcess, sim_config
from tests.helpers import can_fd_config, modbus_controller

#: every test here starts a process (make test-quick leaves them out)
pytestmark = pytest.mark.process

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"


def collect(sub: Subscriber, seconds: float) -> list:
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        m = sub.recv(timeout=0.1)
        if m is not None:
            out.append(m)
    return out


def truth_for(seq: np.ndarray, rate: float, **sim) -> dict:
    cfg, opts = validate({"table": {"sensors": 4, "sample_rate_hz": rate},
                          "source": [{"driver": "sim", "profile": "sine",
                                      "rotation_deg": 15.0, **sim}],
                          "sink": [{"driver": "memory"}]})
    return SimSource(opts[("source", 0)], cfg.table).truth(seq)


def collect_samples(sub: Subscriber, samples: int, timeout: float) -> list:
    """Blocks until they hold ``samples`` samples or ``timeout`` seconds have gone by (a
    fresh interpreter takes seconds to start sending on a busy machine)."""
    out, n, end = [], 0, time.monotonic() + timeout
    while n < samples and time.monotonic() < end:
        m = sub.recv(timeout=0.1)
        if m is not None:
            out.append(m)
            n += len(m.seq)
    return out


def joined(msgs: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (np.concatenate([m.seq for m in msgs]), np.concatenate([m.status for m in msgs]),
            np.concatenate([m.data for m in msgs]))


def test_nan_and_inf_input_is_flagged_never_leaked(tmp_path):
    with Subscriber("127.0.0.1:0") as sub, QuatdProcess(
            tmp_path, sim_config(sub.address, nan_prob=0.01, nan_burst=3)) as q:
        msgs = collect(sub, 2.5)
        snap = q.status()
    seq, st, data = joined(msgs)
    bad = (st & Status.INVALID_INPUT) != 0
    assert bad.any() and snap["counters"]["invalid"] >= bad.sum()
    assert np.all(np.isfinite(data[~bad]))  # nothing non-finite goes out unflagged
    assert np.all(np.isnan(data[bad]).any(axis=(1, 2)))
    tr = truth_for(seq, 1024)
    assert np.max(np.abs(data[~bad] - tr["world"][~bad])) <= 1e-9


def test_sequence_gaps_duplicates_and_reordering(tmp_path):
    faults = {"drop_prob": 0.02, "dup_prob": 0.02, "reorder_prob": 0.05, "frames": "split",
              "seed": 11}
    with Subscriber("127.0.0.1:0") as sub, QuatdProcess(
            tmp_path, sim_config(sub.address, **faults)) as q:
        msgs = collect(sub, 2.5)
        c = q.status()["counters"]
    seq, st, data = joined(msgs)
    assert np.all(np.diff(seq) > 0)  # in order, no duplicate ever published
    assert c["gaps"] > 0 and c["duplicates"] > 0 and c["reordered"] > 0
    jumps = np.flatnonzero(np.diff(seq) > 1) + 1
    assert np.all(st[jumps] & Status.GAP_BEFORE)
    ok = st == 0
    tr = truth_for(seq, 1024, seed=11)
    assert np.max(np.abs(data[ok] - tr["world"][ok])) <= 1e-9


def test_attitude_stream_stopping_goes_stale(tmp_path):
    cfg = sim_config("127.0.0.1:9", attitude_stop_s=1.0, frames="split",
                     assembler='stale_timeout_s = 0.05\nstale_policy = "passthrough"')
    with Subscriber("127.0.0.1:0") as sub:
        cfg = cfg.replace("127.0.0.1:9", sub.address)
        with QuatdProcess(tmp_path, cfg) as q:
            msgs = collect(sub, 2.5)
            c = q.status()["counters"]
    seq, st, data = joined(msgs)
    t = seq / 1024
    late = t > 1.0 + 0.06
    assert late.any()
    assert np.all(st[late] == Status.STALE | Status.PASSTHROUGH)
    assert np.all(st[t < 1.0] == 0)
    assert c["stale"] >= late.sum() and c["passthrough"] >= late.sum()
    tr = truth_for(seq, 1024)  # passthrough publishes the raw body-frame readings
    np.testing.assert_allclose(data[late], tr["body"][late], atol=1e-12)


def test_can_random_bytes_and_wrong_dlc(tmp_path, multicast_on_loopback):
    import tomllib

    import can
    from quatd.drivers.can.sender import CanReadingsSender

    port = 42500 + os.getpid() % 400
    group = "239.74.163.50"
    text = can_fd_config(group, port)
    cfg, opts = validate(tomllib.loads(text))
    bus = {"interface": "udp_multicast", "channel": group, "port": port, "fd": True}
    rng = random.Random(5)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # datagrams that are no frame
    with QuatdProcess(tmp_path, text) as q:
        tx = can.Bus(**bus)
        sender = CanReadingsSender(opts[("source", 0)], cfg.table, bus=tx)
        tr = truth_for(np.arange(400), 4096)
        for s in range(400):
            a = tr["angles"][s]
            sender.sample(s, s / 4096, tr["body"][s], *map(float, a))
            if s % 8 == 0:
                # (shorter than a frame header they are dropped by the kernel filter)
                raw.sendto(os.urandom(40 + s % 160), (group, port))
            if s % 4 == 0:  # garbage between the good frames
                n = rng.choice([0, 1, 7, 12, 33])
                tx.send(can.Message(arbitration_id=0x100, is_extended_id=False, is_fd=True,
                                    data=bytes(rng.getrandbits(8) for _ in range(n))))
                tx.send(can.Message(arbitration_id=rng.randrange(0x7FF),
                                    is_extended_id=False, data=os.urandom(8)))
            time.sleep(0.0005)
        snap = q.wait_for(lambda s: s["counters"]["samples_out"] >= 400, timeout=10)
        tx.shutdown()
        raw.close()
        assert q.alive()
    src = snap["sources"][0]
    assert src["wrong_length"] == 100 and src["frames"] == 400
    assert src["malformed"] == 50 and "bus_errors" not in src  # counted, bus kept open
    assert snap["counters"]["samples_out"] == 400 and snap["counters"]["gaps"] == 0


class BadModbusServer:
    """Answers every Modbus TCP request with one of: a truncated frame, an exception
    response, garbage, or nothing (then closes)."""

    def __init__(self) -> None:
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(4)
        self.port = self.sock.getsockname()[1]
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        self.sock.settimeout(0.2)
        k = 0
        while not self.stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            conn.settimeout(0.5)
            with conn:
                while not self.stop.is_set():
                    try:
                        req = conn.recv(260)
                    except (TimeoutError, OSError):
                        break
                    if len(req) < 8:
                        break
                    tid, fc = req[:2], req[7]
                    k += 1
                    kind = k % 4
                    if kind == 0:  # truncated: header promises 9 bytes, sends 3
                        conn.sendall(tid + b"\x00\x00\x00\x09\x01" + bytes([fc]) + b"\x04")
                    elif kind == 1:  # exception response: illegal data address
                        conn.sendall(tid + b"\x00\x00\x00\x03\x01" + bytes([fc | 0x80, 2]))
                    elif kind == 2:
                        conn.sendall(os.urandom(11))
                    else:
                        break  # drop the connection

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.sock.close()


def test_modbus_truncated_malformed_and_exception_responses(tmp_path):
    bad = BadModbusServer()
    text = f"""
[table]
sensors = 4
sample_rate_hz = 1024
block_size = 8

[[source]]
driver = "modbus"
port = {bad.port}
timeout_s = 0.1
reconnect_min_s = 0.05
reconnect_max_s = 0.2

[[sink]]
driver = "udp"
address = "127.0.0.1:9"
"""
    try:
        with QuatdProcess(tmp_path, text) as q:
            snap = q.wait_for(lambda s: sum(s["sources"][0].get(k, 0) for k in (
                "exceptions", "timeouts", "short_responses")) >= 6, timeout=20)
            assert q.alive()
            assert q.stop() == 0
    finally:
        bad.close()
    src = snap["sources"][0]
    assert src.get("exceptions", 0) >= 1
    assert src.get("timeouts", 0) + src.get("short_responses", 0) >= 1
    assert "exception response" in q.log.read_text()


def test_controller_disconnects_and_comes_back(tmp_path):
    port = free_port(socket.SOCK_STREAM)
    epoch = time.time() + 2.0

    def controller() -> subprocess.Popen:
        return modbus_controller(port, 512, 4, 60, epoch)

    text = (CONFIG / "modbus_tcp.toml").read_text().replace("port = 5020", f"port = {port}")
    text = text.replace("sample_rate_hz = 1024", "sample_rate_hz = 512")
    text = text.replace("timeout_s = 0.1", "timeout_s = 0.1\nreconnect_min_s = 0.05\n"
                        "reconnect_max_s = 0.2")
    ctl = controller()
    try:
        with Subscriber("127.0.0.1:0") as sub:
            text2 = text.replace('[[sink]]\ndriver = "modbus"',
                                 f'[[sink]]\ndriver = "udp"\naddress = "{sub.address}"\n\n'
                                 '[[sink]]\ndriver = "modbus"')
            with QuatdProcess(tmp_path, text2) as q:
                collect(sub, 2.5)
                ctl.send_signal(signal.SIGKILL)
                ctl.wait(5)
                time.sleep(1.0)
                assert q.alive()
                ctl = controller()
                msgs = collect_samples(sub, 3 * 512, 30.0)  # 3 s of it, once it sends
                snap = q.status()
    finally:
        ctl.kill()
        ctl.wait(5)
    # the source and the Modbus sink share one connection: either may notice the loss
    both = [snap["sources"][0], snap["sinks"][1]]
    assert sum(c.get("reconnects", 0) for c in both) >= 1
    assert sum(c.get("disconnects", 0) + c.get("timeouts", 0) for c in both) >= 1
    assert snap["counters"]["gaps"] >= 256  # the second or more the controller was down
    seq, st, data = joined(msgs)
    assert len(seq) > 500  # resumed
    assert (st & Status.GAP_BEFORE).any()
    ok = st == 0
    tr = truth_for(seq, 512)
    assert np.max(np.abs(data[ok] - tr["world"][ok])) <= 1e-5


def test_sink_destination_vanishes_and_returns(tmp_path):
    path = tmp_path / "out.sock"
    cfg = sim_config(f"unix:{path}").replace('address = "unix:', 'retry_s = 0.2\naddress = '
                                             '"unix:')
    sub = Subscriber(f"unix:{path}")
    with QuatdProcess(tmp_path, cfg) as q:
        assert collect(sub, 1.0)
        sub.close()  # the consumer goes away (its socket file too)
        time.sleep(1.0)
        mid = q.status()
        assert q.alive()
        sub = Subscriber(f"unix:{path}")
        back = collect(sub, 1.5)
        sub.close()
        end = q.status()
    sink = mid["sinks"][0]
    assert sink.get("dropped", 0) + sink.get("refused", 0) + sink.get("errors", 0) > 0
    assert back, "blocks flow again once the consumer is back"
    assert end["counters"]["samples_out"] > mid["counters"]["samples_out"]


def test_slow_consumer_never_slows_the_pipeline(tmp_path):
    """UDP: a consumer that stops reading loses datagrams at its own socket — quatd's sends
    never wait, it keeps real time, and the consumer sees the loss as a block-number gap."""
    with Subscriber("127.0.0.1:0", rcvbuf=4096) as stuck, QuatdProcess(
            tmp_path, sim_config(stuck.address, rate=2048)) as q:
        a = q.status()["counters"]["samples_out"]
        time.sleep(2.0)
        snap = q.status()
        drained = []  # what fitted in its buffer, and what came meanwhile
        while len(drained) < 10_000 and (m := stuck.recv(timeout=0)) is not None:
            drained.append(m)
        late = stuck.recv(timeout=2.0)
    rate = (snap["counters"]["samples_out"] - a) / 2.0
    assert rate > 1500  # keeps real time (2048 Hz) although nobody reads
    assert snap["sinks"][0]["sent"] >= snap["counters"]["blocks"] - 1
    assert late is not None  # still sending
    # the first block after the buffer's carries the gap: read while draining when it came
    # before the buffer was empty (a slow drain on a busy machine), else the late one
    gaps = [m.missed_before for m in [*drained, late]]
    assert max(gaps) > 100, gaps


def test_sigkill_then_restart(tmp_path):
    with Subscriber("127.0.0.1:0") as sub:
        q = QuatdProcess(tmp_path, sim_config(sub.address)).start()
        assert collect(sub, 1.0)
        assert q.kill(signal.SIGKILL) == -signal.SIGKILL
        assert q.ctl.exists()  # a stale control socket is left behind
        q.start()  # the new process replaces it and runs normally
        try:
            msgs = collect(sub, 1.5)
            assert q.status()["counters"]["samples_out"] > 0
        finally:
            assert q.stop() == 0
    assert msgs and msgs[0].missed_before == 0 and msgs[0].block == 0  # a restart, not a gap


def test_timestamp_jumps_backwards_and_forwards(tmp_path):
    port = Subscriber("127.0.0.1:0")
    in_addr = port.address
    port.close()
    with Subscriber("127.0.0.1:0") as sub:
        text = f"""
[table]
sensors = 4
sample_rate_hz = 1000
block_size = 8

[assembler]
join = "time"

[[source]]
driver = "udp"
address = "{in_addr}"

[[sink]]
driver = "udp"
address = "{sub.address}"
"""
        with QuatdProcess(tmp_path, text) as q:
            tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            host, p = in_addr.rsplit(":", 1)
            enc = Encoder("t", 1000.0, "xyz", "g", 4, "float64", frame="body",
                          with_angles=True)
            b = Block(8, 4)
            times = [*range(0, 64), *range(40, 48), *range(64, 80), *range(500, 524)]
            for i in range(0, len(times), 8):  # 8 samples a datagram
                b.n = 8
                b.seq[:] = -1
                b.t[:] = np.array(times[i:i + 8]) / 1000.0
                b.accel[:] = [0.0, 0.0, 1.0]
                b.angles[:] = 0.0
                b.index = i // 8
                tx.sendto(enc.encode(b), (host, int(p)))
                time.sleep(0.01)
            tx.close()
            snap = q.wait_for(lambda s: s["counters"]["samples_out"] >= 100, timeout=10)
            msgs = collect(sub, 0.5)
            assert q.alive()
    c = snap["counters"]
    assert c["time_backwards"] == 8  # the 8 samples that went back in time: dropped
    assert c["gaps"] == 500 - 80 and c["gap_events"] == 1
    seq_t = np.concatenate([m.t for m in msgs])
    st = np.concatenate([m.status for m in msgs])
    assert np.all(np.diff(seq_t) > 0)
    assert st[np.flatnonzero(np.isclose(seq_t, 0.5))[0]] & Status.GAP_BEFORE


def _every_sample_once(msgs: list, sent: list[np.ndarray]) -> None:
    """The published stream is the sent one, each sample exactly once: the old count, then
    (after the restart's unconfirmed start) the tail of the new one, both in order."""
    seq, st, _data = joined(msgs)
    restart = np.flatnonzero(np.diff(seq) <= 0) + 1
    assert len(restart) == 1, f"published numbering restarts {len(restart)} times"
    old, new = seq[:restart[0]], seq[restart[0]:]
    np.testing.assert_array_equal(old, sent[0][sent[0] <= old[-1]])
    assert new[-1] == sent[1][-1] and np.all(np.diff(new) == 1)
    assert len(new) >= len(sent[1]) // 2  # the new count is followed, not dropped
    assert st[restart[0]] & Status.GAP_BEFORE


@contextlib.contextmanager
def _udp_daemon(tmp_path: Path, rate: float):
    """A real daemon taking UDP body-frame blocks on a free loopback port and publishing
    them corrected over UDP: yields (the daemon, its subscriber, a socket to send with, the
    address to send to)."""
    rx = Subscriber("127.0.0.1:0")
    in_addr = rx.address
    rx.close()
    sub = Subscriber("127.0.0.1:0")
    text = f"""
[table]
sensors = 4
sample_rate_hz = {rate}
block_size = 8

[[source]]
driver = "udp"
address = "{in_addr}"

[[sink]]
driver = "udp"
address = "{sub.address}"
"""
    host, p = in_addr.rsplit(":", 1)
    with sub, QuatdProcess(tmp_path, text) as q, socket.socket(socket.AF_INET,
                                                               socket.SOCK_DGRAM) as tx:
        yield q, sub, tx, (host, int(p))


def test_late_duplicate_corrupted_counter_and_restart_over_udp(tmp_path):
    """Issue 24 finding 1 through a real daemon: blocks S..S+31, the first block again
    (a network duplicate, 24 samples late), one row's counter corrupted, then the controller
    reboots (silence, counter back to 0, paced): every sample is published exactly once,
    the restart is followed, and no more samples go out than came in."""
    s0, rate = 5000, 4096.0
    with _udp_daemon(tmp_path, rate) as (q, sub, tx, to):
        enc = Encoder("t", rate, "xyz", "g", 4, "float64", frame="body",
                      with_angles=True)
        b = Block(8, 4)

        def send(seqs: np.ndarray) -> None:
            tr = truth_for(np.abs(seqs) % 100_000, rate)
            b.n = len(seqs)
            b.seq[:b.n], b.t[:b.n] = seqs, seqs / rate
            b.accel[:b.n], b.angles[:b.n] = tr["body"], tr["angles"]
            tx.sendto(enc.encode(b), to)
            b.index += 1

        first = np.arange(s0, s0 + 64)
        for i in range(0, 32, 8):
            send(first[i:i + 8])
            time.sleep(0.002)
        send(first[:8])  # the network duplicate
        corrupted = first[32:40].copy()
        corrupted[3] = 7  # one row's counter corrupted (far behind)
        send(corrupted)
        for i in range(40, 64, 8):
            send(first[i:i + 8])
            time.sleep(0.002)
        time.sleep(0.3)  # the controller reboots
        again = np.arange(0, 400)
        for i in range(0, 400, 8):  # paced: 8 samples every ~2 ms
            send(again[i:i + 8])
            time.sleep(0.002)
        snap = q.wait_for(lambda s: s["counters"]["resyncs"] >= 1, timeout=10)
        msgs = collect(sub, 0.5)
        assert q.alive()
    c = snap["counters"]
    sent_old = np.delete(first, 35)  # sample s0 + 35 never came with its own counter
    _every_sample_once(msgs, [sent_old, again])
    assert c["resyncs"] == 1 and c["duplicates"] == 0
    assert c["unconfirmed"] >= 2 * 8 + 1  # duplicate and corrupted readings, restart's start
    assert c["samples_out"] <= c["samples_in"]
    seq, st, data = joined(msgs)
    ok = st == 0
    tr = truth_for(seq % 100_000, rate)
    assert ok.sum() > 100 and np.max(np.abs(data[ok] - tr["world"][ok])) <= 1e-9


def test_late_can_frame_and_restart_over_can(tmp_path, multicast_on_loopback):
    """The same over CAN FD: frame 0 resent after 40 frames (republished before, with
    GAP_BEFORE), then a reboot (counter back to 0 after a silence)."""
    import tomllib

    import can
    from quatd.drivers.can.sender import CanReadingsSender

    port = free_port()
    group = "239.74.163.51"
    with Subscriber("127.0.0.1:0") as sub:
        text = can_fd_config(group, port).split("[[sink]]")[0] + (
            f'[[sink]]\ndriver = "udp"\naddress = "{sub.address}"\n')
        cfg, opts = validate(tomllib.loads(text))
        bus = {"interface": "udp_multicast", "channel": group, "port": port, "fd": True}
        with QuatdProcess(tmp_path, text) as q:
            tx = can.Bus(**bus)
            sender = CanReadingsSender(opts[("source", 0)], cfg.table, bus=tx)
            tr = truth_for(np.arange(400), 4096)

            def send(s: int) -> None:
                sender.sample(s, s / 4096, tr["body"][s], *map(float, tr["angles"][s]))

            order = [*range(40), 0, *range(40, 200)]
            for s in order:
                send(s)
                time.sleep(0.0003)
            time.sleep(0.3)  # the controller reboots
            for s in range(400):
                send(s)
                time.sleep(0.0003)
            snap = q.wait_for(lambda s: s["counters"]["resyncs"] >= 1, timeout=10)
            msgs = collect(sub, 0.5)
            tx.shutdown()
            assert q.alive()
    c = snap["counters"]
    _every_sample_once(msgs, [np.arange(200), np.arange(400)])
    assert c["resyncs"] == 1 and c["samples_out"] <= c["samples_in"]
    assert c["unconfirmed"] >= 1


_IDLE_CLIENTS = r"""
import resource, socket, sys, time

resource.setrlimit(resource.RLIMIT_NOFILE, (4096, resource.getrlimit(resource.RLIMIT_NOFILE)[1]))
port, n, hold = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
socks, refused = [], 0
for _ in range(n):  # each sends half a request and never finishes it
    s = socket.socket()
    try:
        s.connect(("127.0.0.1", port))
        s.send(b"GET /metr")
        socks.append(s)
    except OSError:
        refused += 1
        s.close()
print(len(socks), refused, flush=True)
time.sleep(hold)
"""


def _metrics_get(port: int) -> tuple[int, str]:
    import http.client

    c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    try:
        c.request("GET", "/metrics")
        r = c.getresponse()
        return r.status, r.read().decode()
    finally:
        c.close()


def test_idle_metrics_clients_never_take_the_daemon_down(tmp_path):
    """Issue 24 finding 2: 2 000 connections that send half a request and wait, against a
    daemon limited to 1 024 open files (accept failed with EMFILE, uncaught, and the
    process ended): it stays up, blocks keep flowing, idle clients are closed, and
    /metrics answers afterwards."""
    import sys

    text = sim_config("127.0.0.1:9", rate=1024).replace(
        "[[source]]", "[daemon]\nprometheus_port = 0\n\n[[source]]", 1)
    with QuatdProcess(tmp_path, text) as q:
        q.kill(signal.SIGTERM)
        q.start(nofile=1024)
        limit = next(ln for ln in Path(f"/proc/{q.proc.pid}/limits").read_text()
                     .splitlines() if ln.startswith("Max open files"))
        assert limit.split()[3] == "1024", limit
        snap = q.status()
        port = snap["metrics"]["port"]
        before = snap["counters"]["samples_out"]
        clients = subprocess.Popen([sys.executable, "-c", _IDLE_CLIENTS, str(port), "2000",
                                    "4"], stdout=subprocess.PIPE, text=True)
        try:
            opened, refused = map(int, clients.stdout.readline().split())
            mid = q.wait_for(lambda s: s["counters"]["samples_out"] > before + 1024, 10)
            assert q.alive()
            clients.wait(20)
        finally:
            clients.kill()
        after = q.wait_for(lambda s: s["metrics"]["open"] == 0, 10)
        code, body = _metrics_get(port)
        assert q.alive()
    m = after["metrics"]
    assert opened + refused == 2000
    assert mid["counters"]["samples_out"] > before + 1024  # blocks kept flowing
    assert m["refused"] + m.get("accept_errors", 0) > 0 and m["timeouts"] > 0
    assert code == 200 and 'quatd_samples_out_total{table="fault"}' in body
    assert "Traceback" not in q.log.read_text()


def test_a_second_daemon_of_the_same_table_refuses_to_start(tmp_path):
    """Issue 24 finding 3: a second ``quatd run`` of a table unlinked the running one's
    control socket as stale, both published, and when the second stopped the first was
    unreachable.  Now it exits 1 naming the running daemon before it opens any transport;
    the first keeps answering, and publishing alone."""
    with Subscriber("127.0.0.1:0") as sub:
        first = QuatdProcess(tmp_path, sim_config(sub.address), name="one").start()
        try:
            second = QuatdProcess(tmp_path, sim_config(sub.address), name="two")
            second.config.write_text(first.config.read_text())  # the same control socket
            with contextlib.suppress(AssertionError):
                second.start(timeout=30)  # it must not become ready
            assert second.proc.wait(30) == 1
            second._logf.close()
            log = second.log.read_text()
            assert f"pid {first.proc.pid}" in log and "table 'fault'" in log, log
            assert first.alive() and first.status()["pid"] == first.proc.pid
            msgs = collect(sub, 1.0)
            seq = np.concatenate([m.seq for m in msgs])
            assert len(seq) > 512 and np.all(np.diff(seq) == 1)  # one publisher, in order
        finally:
            assert first.stop() == 0


def test_a_stale_control_socket_is_replaced_and_a_foreign_folder_refused(tmp_path):
    import os as _os

    from quatd.service.control import ControlServer

    stale = tmp_path / "s.sock"
    s = socket.socket(socket.AF_UNIX)
    s.bind(str(stale))
    s.close()  # bound, never listening: nobody answers
    c = ControlServer(str(stale), dict)
    c.claim()
    assert oct(stale.stat().st_mode & 0o777) == "0o600"
    c.close()
    shared = tmp_path / "shared"
    shared.mkdir()
    _os.chmod(shared, 0o777)  # writable by anyone, no sticky bit
    with pytest.raises(OSError, match="writable by others"):
        ControlServer(str(shared / "x.sock"), dict).claim()


def test_udp_blocks_of_other_units_tables_or_rates_are_dropped_not_relabelled(tmp_path):
    """Issue 24 finding 5: a block in m/s² fed to a g table was published with status 0 and
    labelled g; another table's blocks were mixed in; the rate was ignored.  Each is now
    dropped and counted; the table's own blocks flow on."""
    rate = 4096.0
    with _udp_daemon(tmp_path, rate) as (q, sub, tx, to):
        b = Block(8, 4)
        b.n = 8
        b.accel[:] = 0.5

        def send(first: int, table: str = "ctl", units: str = "g", r: float = rate):
            b.seq[:] = np.arange(first, first + 8)
            b.t[:] = b.seq / rate
            enc = Encoder(table, r, "xyz", units, 4, "float64", frame="body",
                          with_angles=True)
            tx.sendto(enc.encode(b), to)
            time.sleep(0.002)

        send(0)  # the first block: this source takes table "ctl" from now on
        send(8, units="m/s^2")
        send(16, table="other")
        send(24, r=1024.0)
        send(32)
        snap = q.wait_for(lambda s: s["counters"]["samples_out"] >= 16, timeout=10)
        msgs = collect(sub, 0.5)
    src = snap["sources"][0]
    assert (src["wrong_units"], src["wrong_table"], src["wrong_rate"]) == (1, 1, 1)
    seq = np.concatenate([m.seq for m in msgs])
    np.testing.assert_array_equal(seq, [*range(8), *range(32, 40)])
    assert all(m.header["units"] == "g" for m in msgs)
