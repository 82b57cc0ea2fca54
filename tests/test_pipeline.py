"""End to end in one process: simulator → assembler → kernel → memory sink, against truth."""

from __future__ import annotations

import time

import numpy as np
import pytest

from quatd.stream.metrics import Histogram
from quatd.stream.pipeline import Pipeline
from quatd.stream.plugins import Sink
from quatd.stream.status import Status
from tests.helpers import run_sim, sim_pipeline

PROFILES = ["sine", "sweep", "random", "seismic"]


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("order", ["body", "world"])
def test_reproduces_truth_and_uncorrected_is_distorted(profile, order):
    p, out, truth = run_sim(table={"order": order},
                            sim={"profile": profile, "rotation_deg": 15.0, "period_s": 1.0})
    assert len(out["seq"]) == 1024
    np.testing.assert_array_equal(out["seq"], np.arange(1024))
    assert np.all(out["status"] == 0)
    err = np.max(np.abs(out["world"] - truth["world"]))
    assert err <= 1e-9
    distortion = np.max(np.abs(out["accel"] - truth["world"]))
    assert distortion > 1e-2  # uncorrected readings are far from the truth
    c = p.snapshot()["counters"]
    assert c["samples_in"] == c["samples_out"] == 1024 and c["blocks"] == 32


def test_world_order_config_differs_from_body():
    """The order is really applied: body-order data corrected as world order is wrong."""
    _, out, truth = run_sim(table={"order": "world"},
                            sim={"profile": "sine", "rotation_deg": 15.0})
    assert np.max(np.abs(out["world"] - truth["world"])) <= 1e-9
    from quatd import correct
    wrong = correct(out["accel"], truth["angles"], order="body")
    assert np.max(np.abs(wrong - truth["world"])) > 1e-3


def test_mounted_sensors_and_gravity_removal():
    mounts = [{"euler_deg": [180.0, 0.0, 0.0]}, {"euler_deg": [0.0, 0.0, 90.0]},
              {"quaternion": [0.7071067811865476, 0.0, 0.7071067811865476, 0.0]}]
    _, out, truth = run_sim(table={"sensors": 3, "mount": mounts, "gravity": 1.0},
                            sim={"gravity": 1.0, "rotation_deg": 20.0, "profile": "sine"})
    assert np.max(np.abs(out["world"] - truth["motion"])) <= 1e-9
    # the upside-down sensor really reads -z for the 1 g of gravity
    assert np.mean(out["accel"][:, 0, 2]) < -0.8


def test_float32_blocks():
    _, out, truth = run_sim(table={"dtype": "float32"})
    assert out["world"].dtype == np.float32
    assert np.max(np.abs(out["world"] - truth["world"])) <= 1e-5


def test_per_sensor_frames_and_degrees():
    _, out, truth = run_sim(table={"angle_units": "deg"}, sim={"frames": "sensor"})
    assert len(out["seq"]) == 1024
    assert np.max(np.abs(out["world"] - truth["world"])) <= 1e-9


def test_sink_exception_is_counted_not_fatal():
    class Broken(Sink):
        def send(self, block):
            raise OSError("destination vanished")

    p = sim_pipeline()
    p.sinks.append(Broken(None, p.cfg.table))
    p.run(max_seconds=60)
    p.close()
    assert p.counters.sink_errors == p.counters.blocks == 32
    assert len(p.sinks[0].arrays()["seq"]) == 1024


def test_partial_block_delivered_on_close():
    _, out, _ = run_sim(sim={"duration_s": 100 / 1024})
    assert len(out["seq"]) == 100  # 3 full blocks of 32 and one of 4


def test_histogram_percentiles_track_numpy():
    rng = np.random.default_rng(0)
    x = rng.lognormal(mean=9, sigma=1.0, size=20000)
    h = Histogram()
    for v in x:
        h.add(v)
    for p in (50, 99, 99.9):
        ref = np.percentile(x, p)
        assert ref <= h.percentile(p) <= ref * 2 ** (1 / 8) * 1.001
    assert h.summary_us()["count"] == 20000


def test_status_bits_are_distinct():
    vals = [int(b) for b in Status]
    assert len(set(vals)) == len(vals) and all(v & (v - 1) == 0 for v in vals)


# --- wake-up coalescing --------------------------------------------------------------


def _paced_udp_run(coalesce: bool, pattern: str, n: int = 256, rate: float = 1024.0):
    """Send ``n`` one-sample datagrams (``pattern`` "paced" at ``rate`` from a thread, or
    "burst": a block's 8 at once, then the loop steps until they are out) to an in-process
    UDP-source pipeline; returns (steps that had input or slept, output seq, the pipeline's
    latency histogram, the steps that slept (burst: after a block the loop read at once),
    burst: the blocks the loop read at once)."""
    import socket
    import threading

    from quatd.stream.block import Block
    from quatd.stream.config import validate
    from quatd.wire import schema as wire

    cfg, opts = validate({"table": {"sensors": 1, "block_size": 8, "sample_rate_hz": rate},
                          "daemon": {"coalesce_wakeups": coalesce},
                          "source": [{"driver": "udp", "address": "127.0.0.1:0"}],
                          "sink": [{"driver": "memory"}]})
    p = Pipeline.from_config(cfg, opts)
    p.open()
    host, port = p.sources[0].bound.rsplit(":", 1)
    enc = wire.Encoder("t", rate, "xyz", "g", 1, "float64", frame="body", with_angles=True)

    b = Block(1, 1)
    b.n = 1
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def datagram(s: int) -> bytes:
        b.seq[0] = s
        b.accel[0, 0] = (0.0, 0.0, 1.0)
        return enc.encode(b)

    def send() -> None:
        t0 = time.perf_counter()
        for s in range(n):
            while (wait := t0 + s / rate - time.perf_counter()) > 0:
                time.sleep(wait)
            tx.sendto(datagram(s), (host, int(port)))

    wakes = slept = read_at_once = 0
    deadline = time.monotonic() + 20
    if pattern == "burst":
        # a block's 8 sent by this thread before the loop steps.  The policy judges a block
        # by when the loop read its readings: one it read at once (within half a block, as
        # timed here) must not be slept after; the loop preempted for half a block while
        # reading (a machine busy beyond its cores) makes a burst look paced, and a sleep
        # after it is the policy's rule, not counted
        half_ns = 0.5 * 7 * 1e9 / rate
        at_once = True  # the block before was read at once (none before the first)
        for first in range(0, n, 8):
            for s in range(first, first + 8):
                tx.sendto(datagram(s), (host, int(port)))
            t0 = time.monotonic_ns()
            while p.counters.samples_out < first + 8 and time.monotonic() < deadline:
                wakes += p.step(0.05) > 0 or p.wake.slept
                slept += p.wake.slept and at_once
            at_once = time.monotonic_ns() - t0 < half_ns
            read_at_once += at_once
    else:
        th = threading.Thread(target=send)
        th.start()
        while p.counters.samples_out < n and time.monotonic() < deadline:
            wakes += p.step(0.05) > 0 or p.wake.slept
            slept += p.wake.slept
        th.join()
    tx.close()
    p.close()
    return wakes, p.sinks[0].arrays()["seq"], p.latency_hist, slept, read_at_once


def test_coalescing_wakes_about_twice_per_block_and_loses_nothing():
    wakes_on, seq_on, *_ = _paced_udp_run(True, "paced")
    wakes_off, seq_off, *_ = _paced_udp_run(False, "paced")
    np.testing.assert_array_equal(seq_on, np.arange(256))
    np.testing.assert_array_equal(seq_off, np.arange(256))
    blocks = 256 // 8
    # paced: a wake per datagram without coalescing (6-8 a block on a quiet machine, a few
    # coinciding; at least 2 when a machine busy beyond its cores bunches the sender's)
    assert wakes_off >= 2 * blocks, (wakes_on, wakes_off)
    assert wakes_on <= 4 * blocks, (wakes_on, wakes_off)


def test_coalescing_never_sleeps_on_bursts():
    """A block's readings arriving together are not paced: no sleep, one wake per block."""
    wakes, seq, _, slept, at_once = _paced_udp_run(True, "burst")
    np.testing.assert_array_equal(seq, np.arange(256))
    assert slept == 0
    assert at_once >= 256 // 8 // 2, at_once  # the claim was tried on most blocks
    assert wakes <= 2 * (256 // 8), wakes


def test_coalesce_schedule_rules(monkeypatch):
    from quatd.stream.block import Block
    from quatd.stream.wakeup import WakeUps

    w = WakeUps(1000.0, coalesce=True)
    b = Block(8, 4)
    period = 1_000_000  # ns at 1 kHz
    now = 10**15
    monkeypatch.setattr(time, "monotonic_ns", lambda: now)  # a clock that stands still

    def complete(spread_ns: int, slept: bool = False) -> None:
        b.n = 8
        b.recv_ns[:8] = now - spread_ns + np.arange(8) * (spread_ns // 7)
        w.slept = slept
        w.published(b)
        b.reset()

    complete(7 * period)  # paced
    hold = w.sleep_s(b)  # next block's last reading is due in 8 ms
    assert hold == pytest.approx(8e-3 - 2e-3)  # wake the margin (2 periods) earlier
    complete(0)  # a burst: not paced
    assert w.sleep_s(b) == 0.0
    complete(7 * period)
    complete(7 * period, slept=True)  # the last reading was already there after a sleep
    assert w.sleep_s(b) == 0.0
    assert WakeUps(1000.0, coalesce=False).sleep_s(b) == 0.0


@pytest.mark.parametrize("sim", [{"realtime": True, "duration_s": 0.6},
                                 {"realtime": False, "chunk": 7, "duration_s": 0.6},
                                 {"realtime": False, "chunk": 300, "duration_s": 0.6}],
                         ids=["real-time", "chunk-7", "chunk-300"])
def test_the_simulator_delivers_its_truth_however_it_is_read(sim):
    """The simulator computes its readings ``AHEAD`` samples at a time and delivers them
    in whatever pieces the reads ask for: what arrives is its truth (computed here for the
    whole run at once), every sample once and in order, across the pieces' edges."""
    from quatd.drivers.sim.source import AHEAD

    _, out, truth = run_sim(table={"sample_rate_hz": 1024.0},
                            sim={"profile": "random", "rotation_deg": 10.0, **sim})
    n = round(0.6 * 1024)
    assert n > 4 * AHEAD // 2 and len(out["seq"]) == n
    np.testing.assert_array_equal(out["seq"], np.arange(n))
    np.testing.assert_allclose(out["accel"], truth["body"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out["angles"], truth["angles"], rtol=0, atol=1e-12)
