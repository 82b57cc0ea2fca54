"""Every assembler path: sequence join, time join with slerp, gaps, duplicates, reordering,
stale attitude under each policy, NaN and out-of-range input."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

from quatd.rotation.slerp import slerp
from quatd.stream.block import Block
from quatd.stream.config import AssemblerConfig, TableConfig
from quatd.stream.joins import SeqAssembler, TimeAssembler
from quatd.stream.metrics import Counters
from quatd.stream.pool import BlockPool
from quatd.stream.status import Status
from quatd.stream.support import SeqUnwrapper
from tests.conftest import scipy_apply
from tests.helpers import run_sim, sim_pipeline

S = Status
SINE = {"profile": "sine", "rotation_deg": 15.0}


# --- sequence join through the simulator ------------------------------------------------


def test_reordered_frames_are_put_back_in_order():
    p, out, truth = run_sim(sim={**SINE, "reorder_prob": 0.2, "frames": "split", "seed": 3})
    assert len(p.sources[0].injected["reorder"]) > 50
    np.testing.assert_array_equal(out["seq"], np.arange(1024))
    assert np.all(out["status"] == 0)
    assert np.max(np.abs(out["world"] - truth["world"])) <= 1e-9
    assert p.counters.reordered > 0


def test_duplicates_are_counted_and_dropped():
    p, out, truth = run_sim(sim={**SINE, "dup_prob": 0.1, "frames": "split"})
    dups = p.sources[0].injected["dup"]
    assert len(dups) > 30
    np.testing.assert_array_equal(out["seq"], np.arange(1024))
    assert p.counters.duplicates + p.counters.late == len(dups)
    assert np.max(np.abs(out["world"] - truth["world"])) <= 1e-9


def test_gaps_are_counted_and_flagged():
    p, out, truth = run_sim(sim={**SINE, "drop_prob": 0.05, "frames": "split", "seed": 5})
    dropped = sorted(p.sources[0].injected["drop"])
    assert len(dropped) > 20
    expected = np.setdiff1d(np.arange(1024), dropped)
    np.testing.assert_array_equal(out["seq"], expected)
    assert p.counters.gaps == len(dropped)
    runs = np.split(np.asarray(dropped), np.flatnonzero(np.diff(dropped) != 1) + 1)
    assert p.counters.gap_events == len(runs)
    after = {int(r[-1]) + 1 for r in runs} - {1024}
    flagged = set(out["seq"][(out["status"] & S.GAP_BEFORE) != 0].tolist())
    assert flagged == after
    assert np.max(np.abs(out["world"] - truth["world"])) <= 1e-9


def test_delayed_attitude_within_window_is_joined_exactly():
    _p, out, truth = run_sim(sim={**SINE, "attitude_delay_samples": 3, "frames": "split"},
                            assembler={"reorder_window": 4})
    np.testing.assert_array_equal(out["seq"], np.arange(1024))
    assert np.all(out["status"] == 0)
    assert np.max(np.abs(out["world"] - truth["world"])) <= 1e-9


def test_missing_attitude_is_held_from_previous_sample():
    p, out, truth = run_sim(sim={**SINE, "attitude_drop_prob": 0.05, "frames": "split"})
    lost = set(p.sources[0].injected["attitude_drop"])
    held = set(out["seq"][(out["status"] & S.HELD) != 0].tolist())
    assert held == lost and len(lost) > 20
    ok = (out["status"] & S.HELD) == 0
    assert np.max(np.abs(out["world"][ok] - truth["world"][ok])) <= 1e-9
    # a held attitude is one sample old: close, not exact
    err = np.max(np.abs(out["world"][~ok] - truth["world"][~ok]))
    assert 0 < err < 0.01


@pytest.mark.parametrize("policy", ["hold", "passthrough", "drop"])
def test_stale_attitude_policies(policy):
    p, out, truth = run_sim(sim={**SINE, "attitude_stop_s": 0.5, "frames": "split"},
                            assembler={"stale_policy": policy, "stale_timeout_s": 0.05})
    t = out["seq"] / 1024.0
    fresh = t < 0.5
    assert np.all(out["status"][fresh] == 0)
    assert np.max(np.abs(out["world"][fresh] - truth["world"][fresh])) <= 1e-9
    held = (t >= 0.5) & (t - (511 / 1024) <= 0.05)
    assert np.all(out["status"][held] == S.HELD)
    late = t - (511 / 1024) > 0.05
    stale_n = int(np.sum(np.arange(1024) / 1024.0 - 511 / 1024 > 0.05))
    assert p.counters.stale == stale_n
    if policy == "drop":
        assert not np.any(late) and p.counters.dropped == stale_n
        return
    assert np.sum(late) == stale_n
    if policy == "hold":
        assert np.all(out["status"][late] == S.STALE)
        ref = scipy_apply("body", np.tile(truth["angles"][511], (stale_n, 1)),
                          out["accel"][late])
        np.testing.assert_allclose(out["world"][late], ref, atol=1e-9)
    else:
        assert np.all(out["status"][late] == S.STALE | S.PASSTHROUGH)
        np.testing.assert_array_equal(out["world"][late], out["accel"][late])
        assert p.counters.passthrough == stale_n


def test_nan_bursts_flag_only_their_samples():
    p, out, truth = run_sim(sim={**SINE, "nan_prob": 0.01, "nan_burst": 3, "seed": 9})
    bad = sorted(set(p.sources[0].injected["nan"]))
    assert len(bad) > 5
    flagged = out["seq"][(out["status"] & S.INVALID_INPUT) != 0]
    np.testing.assert_array_equal(flagged, bad)
    assert p.counters.invalid == len(bad)
    good = (out["status"] & S.INVALID_INPUT) == 0
    assert np.max(np.abs(out["world"][good] - truth["world"][good])) <= 1e-9
    assert np.all(np.isnan(out["world"][~good]).any(axis=(1, 2)))


# --- the assembler API directly ---------------------------------------------------------


def _seq_asm(k=2, window=2, **cfg):
    table = TableConfig(sensors=k, block_size=8)
    block = Block(8, k)
    emitted = []

    def publish(b):
        emitted.append((b.seq[:b.n].copy(), b.status[:b.n].copy(), b.accel[:b.n].copy(),
                        b.angles[:b.n].copy()))

    c = Counters()
    pool = BlockPool([block], publish)  # one block: a full one is published at once
    return SeqAssembler(table, AssemblerConfig(reorder_window=window, **cfg), pool,
                        c), block, c, emitted


def test_missing_sensor_is_nan_and_flagged():
    a, b, c, _ = _seq_asm()
    a.accel(0, 0.0, 0, 1, 2, 3)
    a.attitude(0, 0.0, 0, 0, 0)
    for s in range(1, 4):
        a.accel_all(s, s / 1e3, np.ones((2, 3)))
        a.attitude(s, s / 1e3, 0, 0, 0)
    assert b.n == 4  # sample 0 resolved once the window passed; 1..3 were complete
    assert b.status[0] == S.MISSING_SENSOR and np.all(np.isnan(b.accel[0, 1]))
    assert c.missing_sensor == 1


def test_out_of_range_values_become_invalid():
    """Limits are applied with the NaN checks in the kernel, on every intake path."""
    from tests.helpers import sim_pipeline

    p = sim_pipeline(table={"sensors": 2},
                     assembler={"accel_limit": 10.0, "angle_limit_deg": 90.0})
    a = p.assembler
    a.accel_all(0, 0.0, np.array([[0, 0, 11.0], [0, 0, 1.0]]))  # sensor 0 beyond 10
    a.attitude(0, 0.0, 0, 0, 0)
    a.sample(1, 0.001, np.ones((2, 3)), 0, 2.0, 0)  # 2 rad > 90°
    a.sample(2, 0.002, np.ones((2, 3)), 0, 0.1, 0)  # fine
    bulk = np.zeros((3, 2, 3))
    bulk[1, 1, 0] = -1e6
    a.samples(np.arange(3, 6), np.arange(3, 6) / 1e3, bulk, np.zeros((3, 3)))
    p.flush()
    out = p.sinks[0].arrays()
    np.testing.assert_array_equal(out["seq"], np.arange(6))
    bad = (out["status"] & S.INVALID_INPUT) != 0
    np.testing.assert_array_equal(np.flatnonzero(bad), [0, 1, 4])
    assert p.counters.invalid == 3
    assert np.all(np.isnan(out["world"][0, 0])) and np.all(np.isfinite(out["world"][0, 1]))
    assert np.all(np.isnan(out["world"][1]))
    assert np.all(np.isnan(out["world"][4, 1])) and np.all(np.isfinite(out["world"][4, 0]))


def _published(b, emitted) -> np.ndarray:
    return np.concatenate([e[0] for e in emitted] + [b.seq[:b.n]])


def _feed(a, seqs, t0_ns: int, step_ns: int, value=None) -> None:
    """One complete sample per counter value, received ``step_ns`` apart from ``t0_ns``."""
    for i, s in enumerate(seqs):
        rn = t0_ns + i * step_ns
        a.accel_all(s, s / 1e3, np.full((2, 3), float(s) if value is None else value), rn)
        a.attitude(s, s / 1e3, 0, 0, 0, rn)


MS = 1_000_000  # ns


def test_counter_restart_resynchronises_once_the_new_count_goes_on():
    """A controller rebooted: after a silence its counter starts again at 0 and counts on.
    The first ``restart_confirm_s`` (20 ms) of the new count are dropped and counted, then
    it is followed; nothing of the old count is published again."""
    a, b, c, emitted = _seq_asm(window=1)
    _feed(a, range(40), 0, MS)
    _feed(a, range(30), 2000 * MS, MS)  # 2 s later, one sample per ms
    a.flush()
    np.testing.assert_array_equal(_published(b, emitted), [*range(40), *range(20, 30)])
    assert c.resyncs == 1 and c.unconfirmed == 2 * 20  # accel + attitude readings of 0..19
    first_new = 40  # the first sample of the new count
    statuses = np.concatenate([e[1] for e in emitted] + [b.status[:b.n]])
    assert statuses[first_new] == S.GAP_BEFORE
    assert c.samples_out <= c.samples_in


def test_a_late_duplicate_block_is_never_published_again():
    """Issue 24, finding 1: samples 0..31, then 0..7 again (a network duplicate, 24 samples
    late, all in one datagram): counted, dropped, nothing republished; the stream goes on."""
    a, b, c, emitted = _seq_asm(window=4)
    rn = 0
    for first in range(0, 32, 8):
        seq = np.arange(first, first + 8)
        a.samples(seq, seq / 1e3, np.ones((8, 2, 3)), np.zeros((8, 3)), rn)
        rn += 2 * MS
    dup = np.arange(8)
    a.samples(dup, dup / 1e3, np.full((8, 2, 3), 7.0), np.zeros((8, 3)), rn)
    for _ in range(5):  # the same duplicate again and again, over 50 ms
        rn += 10 * MS
        a.samples(dup, dup / 1e3, np.full((8, 2, 3), 7.0), np.zeros((8, 3)), rn)
    seq = np.arange(32, 40)
    a.samples(seq, seq / 1e3, np.ones((8, 2, 3)), np.zeros((8, 3)), rn + MS)
    a.flush()
    np.testing.assert_array_equal(_published(b, emitted), np.arange(40))
    assert c.resyncs == 0 and c.unconfirmed == 6 * 8 * 2
    assert not any(np.any(e[2] == 7.0) for e in emitted)
    assert c.samples_out == c.samples_in == 40


def test_a_corrupted_counter_is_dropped_not_followed():
    """One row's counter corrupted, far behind or far ahead: that reading is dropped and
    counted, the sample is a gap, the count goes on."""
    for bad in (3, 10**12):
        a, b, c, emitted = _seq_asm(window=2)
        seqs = [*range(40), bad, *range(41, 60)]
        _feed(a, seqs, 0, MS)
        a.flush()
        np.testing.assert_array_equal(_published(b, emitted), [*range(40), *range(41, 60)])
        assert c.unconfirmed == 2 and c.resyncs == 0 and c.gaps == 1


def test_garbage_counters_never_publish_more_than_came_in():
    rng = np.random.default_rng(7)
    a, b, c, emitted = _seq_asm(window=3)
    _feed(a, rng.integers(0, 2**40, 3000).tolist(), 0, 10_000)
    a.flush()
    out = _published(b, emitted)
    assert c.samples_out <= c.samples_in
    assert len(np.unique(out)) == len(out)


def test_far_jump_ahead_is_one_gap():
    """A far jump ahead (a link outage the controller counted through) is followed once the
    next number follows it; the jump's first sample, held back until then, is published."""
    a, b, c, _emitted = _seq_asm(window=1)
    for s in [0, 1, 1_000_000, 1_000_001, 1_000_002]:
        a.accel_all(s, s / 1e3, np.full((2, 3), float(s)))
        a.attitude(s, s / 1e3, 0, 0, 0)
    a.flush()
    assert c.gaps == 1_000_000 - 2 and c.gap_events == 1 and c.unconfirmed == 0
    assert b.n == 5 and b.status[2] == S.GAP_BEFORE and not b.status[3:5].any()
    np.testing.assert_array_equal(b.seq[:5], [0, 1, 1_000_000, 1_000_001, 1_000_002])
    np.testing.assert_array_equal(b.accel[:5, 0, 0], b.seq[:5])  # each its own readings


def test_frames_without_counter_in_seq_join_are_counted():
    a, b, c, _ = _seq_asm()
    a.accel(None, 0.0, 0, 1, 2, 3)
    assert c.late == 1 and b.n == 0


@settings(max_examples=50, deadline=None)
@given(st.lists(st.integers(0, 3), min_size=1, max_size=300), st.sampled_from([4, 8, 16]))
def test_seq_unwrapper(steps, bits):
    u = SeqUnwrapper(bits)
    true = 0
    out = [u(true)]
    for d in steps:
        true += d
        out.append(u(true % (1 << bits)))
    assert out[-1] == true
    assert all(b >= a for a, b in itertools.pairwise(out))


# --- time join ------------------------------------------------------------------------


def _time_asm(rate=1000.0, **cfg):
    """A time join into one block longer than any test's stream (never published)."""
    table = TableConfig(sensors=1, block_size=256, sample_rate_hz=rate)
    block = Block(256, 1, use_quat=True)
    c = Counters()
    return TimeAssembler(table, AssemblerConfig(join="time", **cfg),
                         BlockPool([block], lambda b: None), c), block, c


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31))
def test_slerp_matches_scipy(seed):
    r = Rotation.random(2, random_state=seed)
    q = r.as_quat(scalar_first=True)
    if seed % 3 == 0:  # nearly identical rotations
        q[1] = (r[0] * Rotation.from_rotvec([1e-9, 2e-9, 0])).as_quat(scalar_first=True)
    if seed % 2:
        q[1] = -q[1]  # same rotation, opposite hemisphere
    u = np.linspace(0, 1, 7)
    ref = Slerp([0, 1], Rotation.from_quat(q, scalar_first=True))(u).as_quat(scalar_first=True)
    got = np.array([slerp(tuple(q[0]), tuple(q[1]), x) for x in u])
    sign = np.sign(np.sum(got * ref, axis=1))[:, None]
    np.testing.assert_allclose(got, sign * ref, atol=1e-12)


def test_time_join_interpolates_like_scipy_slerp():
    a, b, c = _time_asm(max_wait_s=0.01)
    rng = np.random.default_rng(2)
    att_t = np.arange(0, 0.07, 0.004)  # 250 Hz attitude
    att = rng.uniform(-0.4, 0.4, (len(att_t), 3))
    acc_t = np.arange(0, 0.064, 0.001)  # 1 kHz accelerometers
    ai = 0
    for ts in acc_t:
        while ai < len(att_t) and att_t[ai] <= ts + 0.004:
            a.attitude(None, att_t[ai], *att[ai])
            ai += 1
        a.accel_all(None, ts, np.array([[0.0, 0.0, 1.0]]))
    a.flush()
    assert b.n == 64
    keys = Rotation.from_euler("XYZ", att)
    ref = Slerp(att_t, keys)(acc_t).as_quat(scalar_first=True)
    sign = np.sign(np.sum(b.quat[:64] * ref, axis=1))[:, None]
    np.testing.assert_allclose(b.quat[:64], sign * ref, atol=1e-12)
    on_key = np.isin(np.round(acc_t, 9), np.round(att_t, 9))
    assert np.all(b.status[:64][on_key] == 0)
    assert np.all(b.status[:64][~on_key] == S.INTERPOLATED)
    assert c.interpolated == np.sum(~on_key)


def test_time_join_extrapolates_then_holds_then_goes_stale():
    a, b, _c = _time_asm(extrapolate_limit_s=0.002, stale_timeout_s=0.005,
                        stale_policy="passthrough")
    a.attitude(None, 0.000, 0.0, 0.0, 0.0)
    a.attitude(None, 0.001, 0.001, 0.0, 0.0)
    for i in range(10):
        a.accel_all(None, i * 0.001, np.array([[0.0, 0.0, 1.0]]))
    a.flush()
    st_ = b.status[:10]
    assert st_[0] == 0 and st_[1] == 0
    assert np.all(st_[2:4] == S.EXTRAPOLATED)
    assert np.all(st_[4:7] == S.HELD)
    assert np.all(st_[7:10] == S.STALE | S.PASSTHROUGH)
    # extrapolated along the same geodesic: roll keeps growing 0.001 rad per ms
    roll = 2 * np.arctan2(b.quat[3, 1], b.quat[3, 0])
    assert abs(roll - 0.003) < 1e-12


def test_time_backwards_and_gaps():
    a, b, c = _time_asm()
    a.attitude(None, 0.0, 0, 0, 0)
    for ts in [0.0, 0.001, 0.0005, 0.004, 0.005]:
        a.accel_all(None, ts, np.array([[0.0, 0.0, 1.0]]))
    a.flush()
    assert c.time_backwards == 1
    assert c.gaps == 2 and c.gap_events == 1
    assert b.n == 4 and b.status[2] & S.GAP_BEFORE


def test_time_join_follows_a_restarted_clock_not_a_late_sample():
    """Time join: a sample behind the last is dropped (``time_backwards``); a controller
    whose clock restarted (t back to 0, counting on) is followed after 20 ms of receive
    time, with the attitude readings of the new clock, and ``GAP_BEFORE``."""
    a, b, c = _time_asm()
    for i in range(40):  # the old clock, up to t = 0.039
        a.sample(None, i / 1e3, np.array([[0.0, 0.0, 1.0]]), 0.0, 0.0, 0.0, i * MS)
    a.sample(None, 0.005, np.array([[9.0, 9.0, 9.0]]), 0.0, 0.0, 0.0, 40 * MS)  # late
    assert c.time_backwards == 1 and c.resyncs == 0
    for i in range(30):  # restarted 1 s later: t = 0, 1 ms, ...; rolled by 0.1 rad
        a.sample(None, i / 1e3, np.array([[0.0, 0.0, 1.0]]), 0.1, 0.0, 0.0,
                 (1000 + i) * MS)
    a.flush()
    assert c.resyncs == 1 and c.time_backwards == 1 + 20
    np.testing.assert_allclose(b.t[:b.n], [*(np.arange(40) / 1e3), *(np.arange(20, 30) / 1e3)])
    assert b.status[40] == S.GAP_BEFORE and not b.status[41:b.n].any()
    assert not b.status[:40].any()
    rolled = Rotation.from_euler("XYZ", [0.1, 0, 0]).as_quat(scalar_first=True)
    np.testing.assert_allclose(b.quat[40:b.n], np.tile(rolled, (10, 1)), atol=1e-12)


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 80), st.integers(0, 30)), max_size=200),
       st.integers(1, 4))
def test_no_sample_is_published_twice_whatever_the_counters(events, window):
    """Any counters at any receive times: between two counted resyncs every published
    number is new and increasing, and no more samples go out than came in."""
    a, b, c, emitted = _seq_asm(window=window)
    rn = 0
    for s, dt_ms in events:
        rn += dt_ms * MS
        a.accel_all(s, s / 1e3, np.ones((2, 3)), rn)
        a.attitude(s, s / 1e3, 0, 0, 0, rn)
    a.flush()
    out = _published(b, emitted)
    assert c.samples_out <= c.samples_in
    assert np.sum(np.diff(out) <= 0) <= c.resyncs


@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(st.integers(0, 12), min_size=1, max_size=9), min_size=1,
                max_size=6))
def test_bulk_intake_equals_one_sample_at_a_time(batches):
    """``samples`` (bulk: consecutive runs are copied straight into blocks) publishes exactly
    what the same samples given one by one publish: for runs that are consecutive, permuted
    with matching ends, repeated or with gaps."""
    outs = []
    for bulk in (True, False):
        a, b, c, emitted = _seq_asm(window=2)
        for seqs in batches:
            seq = np.array(seqs, dtype=np.int64)
            t = seq / 1e3
            accel = np.repeat(seq[:, None, None] * 1.0, 2, axis=1).repeat(3, axis=2)
            angles = np.stack([seq * 0.01, seq * 0.0, seq * 0.0], axis=1)
            if bulk:
                a.samples(seq, t, accel, angles)
            else:
                for r in range(len(seq)):
                    a.sample(int(seq[r]), float(t[r]), accel[r], *angles[r].tolist())
        a.flush()
        partial = (b.seq[:b.n].copy(), b.status[:b.n].copy(), b.accel[:b.n].copy(),
                   b.angles[:b.n].copy())
        outs.append(([*emitted, partial], c.as_dict()))
    (fast, fc), (slow, sc) = outs
    assert fc == sc
    assert len(fast) == len(slow)
    for x, y in zip(fast, slow, strict=True):
        for u, v in zip(x, y, strict=True):
            np.testing.assert_array_equal(u, v)


@pytest.mark.parametrize("kind", ["datagram views", "strided float32", "int32 counters"])
def test_bulk_intake_takes_any_array_a_source_hands_it(kind):
    """The bulk intake's compiled row copy takes read-only views of a datagram's bytes and
    strided float32 views; arrays of other types (int32 counters from a plugin) go through
    NumPy instead.  Each publishes exactly the samples given, angles scaled to radians."""
    a, b, c, emitted = _seq_asm(k=2)
    rng = np.random.default_rng(5)
    seq = np.arange(100, 112)
    t = seq / 1e3
    accel = rng.normal(size=(12, 2, 3))
    angles = rng.uniform(-1, 1, size=(12, 3))
    given_accel, given_angles, given_seq = accel, angles, seq
    if kind == "datagram views":
        given_seq, t = (np.frombuffer(x.tobytes(), x.dtype) for x in (seq, t))
        given_accel = np.frombuffer(accel.tobytes()).reshape(12, 2, 3)
        given_angles = np.frombuffer(angles.tobytes()).reshape(12, 3)
        assert not given_accel.flags.writeable
    elif kind == "strided float32":
        wide = np.zeros((12, 2, 6), np.float32)
        wide[:, :, ::2] = accel
        given_accel, accel = wide[:, :, ::2], accel.astype(np.float32).astype(np.float64)
        given_angles = np.hstack([angles, angles])[:, :3]
    else:
        given_seq = seq.astype(np.int32)
    a.samples(given_seq, t, given_accel, given_angles)
    a.flush()
    got_seq = np.concatenate([e[0] for e in emitted] + [b.seq[:b.n]])
    got_acc = np.concatenate([e[2] for e in emitted] + [b.accel[:b.n]])
    got_ang = np.concatenate([e[3] for e in emitted] + [b.angles[:b.n]])
    np.testing.assert_array_equal(got_seq, seq)
    np.testing.assert_array_equal(got_acc, accel)
    np.testing.assert_array_equal(got_ang, angles * TableConfig(sensors=2).angle_scale)
    assert c.samples_out == 12 and c.gaps == 0


def test_bulk_intake_refuses_rows_that_do_not_fit_the_block():
    """Compiled code does not check indices: readings with more sensors than the table's are
    refused with ``ValueError`` (as NumPy's broadcasting refused them), never written past
    the block's rows."""
    a, b, _, _ = _seq_asm(k=2)
    seq = np.arange(4)
    with pytest.raises(ValueError):
        a.samples(seq, seq / 1e3, np.zeros((4, 3, 3)), np.zeros((4, 3)))
    assert b.n == 0


def test_a_sample_whose_time_is_not_finite_is_flagged_never_published_clean():
    """Issue 24 finding 7: rows with time NaN were published with status 0 under the seq
    join.  Every intake path now gives them NaN outputs and INVALID_INPUT (counted
    ``bad_time``); the time join, which needs the time, drops them."""
    p = sim_pipeline(table={"sensors": 2, "block_size": 8})
    a = p.assembler
    a.sample(0, 0.0, np.ones((2, 3)), 0, 0, 0)
    a.sample(1, np.nan, np.ones((2, 3)), 0, 0, 0)  # the in-order path
    t = np.array([2, np.inf, 4, 5]) / 1e3
    a.samples(np.arange(2, 6), t, np.ones((4, 2, 3)), np.zeros((4, 3)))  # the bulk path
    a.accel_all(7, np.nan, np.ones((2, 3)))  # reordered: the general path
    a.attitude(7, np.nan, 0, 0, 0)
    a.accel_all(6, 6e-3, np.ones((2, 3)))
    a.attitude(6, 6e-3, 0, 0, 0)
    p.flush()
    out = p.sinks[0].arrays()
    np.testing.assert_array_equal(out["seq"], np.arange(8))
    bad = (out["status"] & S.INVALID_INPUT) != 0
    np.testing.assert_array_equal(np.flatnonzero(bad), [1, 3, 7])
    assert np.isnan(out["world"][bad]).all() and np.isfinite(out["world"][~bad]).all()
    assert p.counters.bad_time == 3 and p.counters.invalid == 3
    ta, tb, tc = _time_asm()
    ta.attitude(None, np.nan, 0, 0, 0)
    ta.accel_all(None, np.inf, np.array([[0.0, 0.0, 1.0]]))
    ta.flush()
    assert tb.n == 0 and tc.bad_time == 2
