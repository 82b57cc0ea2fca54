"""The article's math against scipy (the oracle), the worked example, and every bad argument."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.spatial.transform import Rotation

import quatd
from quatd.rotation import kernel
from tests.conftest import ORDERS6, scipy_apply, scipy_rotation

DEG = np.pi / 180.0


# --- the article's worked example ------------------------------------------------------


def test_worked_example_body():
    """1 g on body +z at 10° roll and pitch (article): (0.1736, -0.1710, 0.9698) under body."""
    w = quatd.correct(np.array([[0.0, 0.0, 1.0]]), np.array([[10 * DEG, 10 * DEG, 0.0]]))
    np.testing.assert_allclose(w[0], [0.17364818, -0.17101007, 0.96984631], atol=1e-8)
    assert round(w[0, 0], 4) == 0.1736 and round(w[0, 1], 4) == -0.1710
    assert round(w[0, 2], 4) == 0.9698


def test_worked_example_world():
    w = quatd.correct(np.array([[0.0, 0.0, 1.0]]), np.array([[10 * DEG, 10 * DEG, 0.0]]),
                      order="world")
    np.testing.assert_allclose(w[0], [0.17101007, -0.17364818, 0.96984631], atol=1e-8)


def test_eq9_and_eq11_literally():
    """euler_to_quaternion equals the article's printed Eq. 9 (body) and Eq. 11 (world)."""
    rng = np.random.default_rng(1)
    a, b, g = rng.uniform(-np.pi, np.pi, size=(3, 50))
    ca, sa, cb, sb, cg, sg = (np.cos(a / 2), np.sin(a / 2), np.cos(b / 2), np.sin(b / 2),
                              np.cos(g / 2), np.sin(g / 2))
    eq9 = np.stack([ca * cb * cg - sa * sb * sg, ca * sb * sg + sa * cb * cg,
                    ca * sb * cg - sa * cb * sg, ca * cb * sg + sa * sb * cg], axis=1)
    eq11 = np.stack([cg * cb * ca + sg * sb * sa, cg * cb * sa - sg * sb * ca,
                     cg * sb * ca + sg * cb * sa, -cg * sb * sa + sg * cb * ca], axis=1)
    ang = np.stack([a, b, g], axis=1)
    np.testing.assert_allclose(quatd.euler_to_quaternion(ang, "body"), eq9, atol=1e-15)
    np.testing.assert_allclose(quatd.euler_to_quaternion(ang, "world"), eq11, atol=1e-15)


def test_body_and_world_are_the_documented_scipy_sequences():
    ang = np.array([[0.3, -0.2, 1.1]])
    v = np.array([[0.2, -0.5, 0.9]])
    body = Rotation.from_euler("XYZ", ang).apply(v)
    world = Rotation.from_euler("ZYX", ang[:, ::-1]).apply(v)
    np.testing.assert_allclose(quatd.correct(v, ang, "body"), body, atol=1e-15)
    np.testing.assert_allclose(quatd.correct(v, ang, "world"), world, atol=1e-15)


# --- property tests against scipy ------------------------------------------------------

angles_strategy = st.integers(1, 40).flatmap(
    lambda n: hnp.arrays(np.float64, (n, 3),
                         elements=st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False))
)


@settings(max_examples=60, deadline=None)
@given(ang=angles_strategy, order=st.sampled_from([*ORDERS6, "body", "world"]),
       inverse=st.booleans(), k=st.integers(1, 5), seed=st.integers(0, 2**32 - 1))
def test_matches_scipy_float64(ang, order, inverse, k, seed):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(ang.shape[0], k, 3))
    v /= np.linalg.norm(v, axis=2, keepdims=True)
    got = quatd.correct(v, ang, order=order, inverse=inverse)
    ref = scipy_apply(order, ang, v, inverse=inverse)
    assert got.dtype == np.float64
    assert np.max(np.abs(got - ref)) <= 1e-12


@settings(max_examples=40, deadline=None)
@given(ang=angles_strategy, order=st.sampled_from(ORDERS6), inverse=st.booleans(),
       seed=st.integers(0, 2**32 - 1), angle32=st.booleans())
def test_matches_scipy_float32(ang, order, inverse, seed, angle32):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(ang.shape[0], 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v32 = v.astype(np.float32)
    a = ang.astype(np.float32) if angle32 else ang
    got = quatd.correct(v32, a, order=order, inverse=inverse)
    assert got.dtype == np.float32
    ref = scipy_apply(order, a.astype(np.float64), v32.astype(np.float64), inverse=inverse)
    assert np.max(np.abs(got - ref)) <= 2e-6


@settings(max_examples=40, deadline=None)
@given(ang=angles_strategy, order=st.sampled_from(ORDERS6))
def test_quaternions_match_scipy(ang, order):
    q = quatd.euler_to_quaternion(ang, order)
    ref = scipy_rotation(order, ang).as_quat(scalar_first=True)
    sign = np.sign(np.sum(q * ref, axis=1))[:, None]  # q and -q are the same rotation
    np.testing.assert_allclose(q, sign * ref, atol=1e-13)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-14)


@pytest.mark.parametrize("order", ORDERS6)
@pytest.mark.parametrize("pitch", [np.pi / 2, -np.pi / 2])
def test_gimbal_lock(order, pitch):
    rng = np.random.default_rng(3)
    ang = np.column_stack([rng.uniform(-3, 3, 20), np.full(20, pitch), rng.uniform(-3, 3, 20)])
    v = rng.normal(size=(20, 3))
    np.testing.assert_allclose(quatd.correct(v, ang, order), scipy_apply(order, ang, v),
                               atol=1e-12)


def test_huge_angles_use_the_exact_path():
    """Angles beyond the polynomial's reduction range (2e6 rad) still agree with scipy."""
    ang = np.array([[3e6, -7.5e7, 1e9], [1e3, 2.5e6, -3.1e6], [0.1, 0.2, 0.3]])
    v = np.eye(3)
    np.testing.assert_allclose(quatd.correct(v, ang), scipy_apply("body", ang, v), atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(ang=angles_strategy, order=st.sampled_from(ORDERS6), seed=st.integers(0, 2**32 - 1))
def test_norm_preserved_and_inverse_round_trip(ang, order, seed):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(ang.shape[0], 3, 3)) * 10
    w = quatd.correct(v, ang, order)
    np.testing.assert_allclose(np.linalg.norm(w, axis=2), np.linalg.norm(v, axis=2),
                               rtol=1e-13)
    np.testing.assert_allclose(quatd.correct(w, ang, order, inverse=True), v, atol=1e-12)


def test_sincos_polynomial_matches_libm():
    x = np.concatenate([np.linspace(-60, 60, 200001), np.linspace(-5e5, 5e5, 20001)])
    s = np.empty_like(x)
    c = np.empty_like(x)
    for n, xv in enumerate(x[::97]):
        s[n], c[n] = kernel.sincos_poly(xv)
    m = len(x[::97])
    tol = 4e-16 + 2.3e-16 * np.abs(x[::97])  # the reduction's error grows with |x|
    assert np.all(np.abs(s[:m] - np.sin(x[::97])) <= tol)
    assert np.all(np.abs(c[:m] - np.cos(x[::97])) <= tol)


# --- layouts, out= and mounting --------------------------------------------------------


def test_non_contiguous_inputs_and_out():
    rng = np.random.default_rng(5)
    big = rng.normal(size=(40, 6, 7))
    v = big[::2, ::2, 1:4]  # strided view (20, 3, 3)
    ang = np.asfortranarray(rng.uniform(-1, 1, size=(20, 3)))
    out_base = np.zeros((20, 3, 6))
    out = out_base[:, :, ::2]  # non-contiguous out
    res = quatd.correct(v, ang, out=out)
    assert res is out
    np.testing.assert_allclose(out, scipy_apply("body", ang, v), atol=1e-12)
    np.testing.assert_array_equal(out_base[:, :, 1::2], 0.0)


def test_out_is_reused_and_returned():
    v = np.ones((8, 2, 3), dtype=np.float32)
    ang = np.zeros((8, 3))
    out = np.empty_like(v)
    assert quatd.correct(v, ang, out=out) is out
    np.testing.assert_array_equal(out, v)


@settings(max_examples=30, deadline=None)
@given(ang=angles_strategy, order=st.sampled_from(ORDERS6), inverse=st.booleans(),
       seed=st.integers(0, 2**32 - 1))
def test_mount_composes_like_scipy(ang, order, inverse, seed):
    rng = np.random.default_rng(seed)
    k = 3
    mount_rot = Rotation.random(k, random_state=seed)
    mount = mount_rot.as_quat(scalar_first=True)
    v = rng.normal(size=(ang.shape[0], k, 3))
    got = quatd.correct(v, ang, order, inverse=inverse, mount=mount)
    table = scipy_rotation(order, ang)
    ref = np.stack([(table * mount_rot[m]).apply(v[:, m], inverse=inverse) for m in range(k)],
                   axis=1)
    assert np.max(np.abs(got - ref)) <= 1e-12


def test_inverted_sensor_mount():
    """A sensor mounted upside down (180° about x) reads -z for +z motion; mount fixes it."""
    mount = np.array([[1.0, 0, 0, 0], [0.0, 1.0, 0, 0]])
    v = np.array([[[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]])
    w = quatd.correct(v, np.zeros((1, 3)), mount=mount)
    np.testing.assert_allclose(w, [[[0, 0, 1.0], [0, 0, 1.0]]], atol=1e-15)


# --- invalid input --------------------------------------------------------------------


def test_invalid_bit_is_the_status_bit():
    assert int(kernel.INVALID_BIT) == int(quatd.Status.INVALID_INPUT)
    assert int(kernel.PASSTHROUGH_BIT) == int(quatd.Status.PASSTHROUGH)


def test_passthrough_rows_only_with_the_plan_flag():
    """The corrector's plan publishes PASSTHROUGH rows raw; the public API's never does."""
    rng = np.random.default_rng(3)
    ang = rng.uniform(-1, 1, size=(6, 3))
    v = rng.normal(size=(6, 2, 3))
    v[4, 1, 0] = np.nan
    for flag in (False, True):
        status = np.zeros(6, dtype=np.uint16)
        status[[1, 4]] = quatd.Status.PASSTHROUGH
        plan = kernel.make_plan(quatd.ORDERS["body"], 2, passthrough=flag)
        out = np.empty_like(v)
        kernel.correct_block(ang, v, out, status, 6, plan,
                             np.empty(kernel.SCRATCH_PER_SAMPLE * 4))
        rotated = scipy_apply("body", ang, v)
        raw = v.copy()
        raw[4, 1] = np.nan  # a bad reading blanks its sensor, raw or rotated
        rotated[4, 1] = np.nan
        raw_rows = [1, 4] if flag else []
        for s in range(6):
            want = raw[s] if s in raw_rows else rotated[s]
            np.testing.assert_allclose(out[s], want, atol=1e-12, equal_nan=True)
        assert bool(status[4] & quatd.Status.INVALID_INPUT)
    assert np.all(np.isnan(out[4, 1])) and np.all(np.isfinite(out[4, 0]))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_inf_never_contaminate_other_samples(bad):
    rng = np.random.default_rng(7)
    ang = rng.uniform(-1, 1, size=(10, 3))
    v = rng.normal(size=(10, 4, 3))
    ang[3, 1] = bad  # whole sample 3 invalid
    v[6, 2, 0] = bad  # only sensor 2 of sample 6
    status = np.zeros(10, dtype=np.uint16)
    w = quatd.correct(v, ang, status=status)
    assert np.all(np.isnan(w[3]))
    assert np.all(np.isnan(w[6, 2])) and np.all(np.isfinite(np.delete(w[6], 2, axis=0)))
    assert np.flatnonzero(status).tolist() == [3, 6]
    assert np.all(status[[3, 6]] == quatd.Status.INVALID_INPUT)
    good = np.setdiff1d(np.arange(10), [3, 6])
    np.testing.assert_allclose(w[good], scipy_apply("body", ang[good], v[good]), atol=1e-12)


# --- bad arguments -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"order": "xxy"}, "order"),
        ({"order": 3}, "order"),
        ({"vectors": np.zeros((4, 2))}, "vectors"),
        ({"vectors": np.zeros((4, 2, 2))}, "vectors"),
        ({"vectors": np.zeros(3)}, "vectors"),
        ({"vectors": np.zeros((4, 3), dtype=np.int64)}, "vectors: expected dtype"),
        ({"angles": np.zeros((5, 3))}, "angles"),
        ({"angles": np.zeros((4, 2))}, "angles"),
        ({"angles": np.zeros((4, 3), dtype=np.int32)}, "angles: expected dtype"),
        ({"out": np.zeros((4, 3), dtype=np.float32)}, "out"),
        ({"out": np.zeros((3, 3))}, "out"),
        ({"out": [[0.0] * 3] * 4}, "out"),
        ({"status": np.zeros(4, dtype=np.int32)}, "status"),
        ({"status": np.zeros(5, dtype=np.uint16)}, "status"),
        ({"mount": np.zeros((2, 4))}, "mount"),
        ({"mount": np.array([[2.0, 0, 0, 0]])}, r"mount\[0\]"),
        ({"mount": np.array([[np.nan, 0, 0, 0]])}, "mount"),
    ],
)
def test_bad_arguments_name_the_argument(kwargs, match):
    args = {"vectors": np.zeros((4, 3)), "angles": np.zeros((4, 3))} | kwargs
    with pytest.raises(ValueError, match=match):
        quatd.correct(**args)


def test_euler_to_quaternion_bad_arguments():
    with pytest.raises(ValueError, match="angles"):
        quatd.euler_to_quaternion(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="order"):
        quatd.euler_to_quaternion(np.zeros((3, 3)), order="up")
    q = quatd.euler_to_quaternion(np.zeros((2, 5, 3), dtype=np.float32))
    assert q.shape == (2, 5, 4) and q.dtype == np.float32


def test_warmup_is_idempotent():
    quatd.warmup()
    quatd.warmup()
    assert len(kernel.correct_block.signatures) >= 4


# --- the chunked kernel ------------------------------------------------------------------


def test_many_chunks_match_scipy():
    """Blocks longer than one kernel chunk (the hypothesis tests stay within one)."""
    rng = np.random.default_rng(11)
    n = 2 * kernel.CHUNK + 17
    ang = rng.uniform(-4.0, 4.0, size=(n, 3))
    v = rng.normal(size=(n, 3, 3))
    for order in ("body", "world", "yxz"):
        for inverse in (False, True):
            got = quatd.correct(v, ang, order=order, inverse=inverse)
            ref = scipy_apply(order, ang, v, inverse=inverse)
            assert np.max(np.abs(got - ref)) <= 1e-12 * np.max(np.abs(v)), (order, inverse)


def test_small_angle_chunks_are_bit_identical_to_the_reduced_path():
    """A chunk whose half angles all lie within ±0.785 rad skips the range reduction; the
    result must equal, bit for bit, what the reducing polynomial gives the same samples
    when one large angle in the chunk forces it."""
    rng = np.random.default_rng(12)
    ang = rng.uniform(-1.56, 1.56, size=(50, 3))  # half angles within ±0.78
    v = rng.normal(size=(50, 4, 3))
    small = quatd.correct(v, ang)
    mixed_ang = ang.copy()
    mixed_ang[20, 2] = 3.0  # yaw beyond π/2: this chunk takes the general path
    mixed = quatd.correct(v, mixed_ang)
    keep = np.arange(50) != 20
    np.testing.assert_array_equal(mixed[keep], small[keep])


@pytest.mark.parametrize("bad", [np.nan, np.inf, 1e301])
def test_a_bad_value_leaves_every_other_sample_bit_identical(bad):
    rng = np.random.default_rng(13)
    n = kernel.CHUNK + 40
    ang = rng.uniform(-0.5, 0.5, size=(n, 3))
    v = rng.normal(size=(n, 4, 3))
    clean = quatd.correct(v, ang)
    v[kernel.CHUNK + 3, 1, 2] = bad
    ang[5, 0] = bad
    status = np.zeros(n, dtype=np.uint16)
    got = quatd.correct(v, ang, status=status)
    assert np.flatnonzero(status).tolist() == [5, kernel.CHUNK + 3]
    assert np.all(np.isnan(got[5])) and np.all(np.isnan(got[kernel.CHUNK + 3, 1]))
    got[5] = clean[5]
    got[kernel.CHUNK + 3, 1] = clean[kernel.CHUNK + 3, 1]
    np.testing.assert_array_equal(got, clean)


def test_values_beyond_the_cap_are_invalid_below_it_rotated():
    """Inputs are bounded by ``kernel.VALUE_CAP`` so a finite input always gives a finite
    output; beyond it a reading is invalid even with no configured limit."""
    ang = np.zeros((2, 3))
    v = np.array([[[1e299, 0.0, 0.0]], [[1e301, 0.0, 0.0]]])
    status = np.zeros(2, dtype=np.uint16)
    got = quatd.correct(v, ang, status=status)
    assert got[0, 0, 0] == 1e299 and np.all(np.isnan(got[1]))
    assert status.tolist() == [0, int(quatd.Status.INVALID_INPUT)]


def test_a_plan_with_too_few_mounting_matrices_is_refused():
    """The kernel reads one mounting matrix per sensor: never past the plan's end."""
    plan = kernel.make_plan(quatd.ORDERS["body"], 1, np.array([[1.0, 0.0, 0.0, 0.0]]))
    v = np.zeros((2, 3, 3))
    with pytest.raises(ValueError, match="mounting"):
        kernel.correct_block(np.zeros((2, 3)), v, np.empty_like(v),
                             np.zeros(2, dtype=np.uint16), 2, plan,
                             np.empty(kernel.SCRATCH_PER_SAMPLE * 4))


def test_bound_block_kernel_equals_the_dispatcher():
    """``quatd.rotation.compiled.bind`` returns the very compiled code the dispatcher runs: the same
    outputs, status bits and count for a block with a NaN; a plain function is returned as
    it is."""
    from quatd.rotation import compiled

    rng = np.random.default_rng(3)
    ang = rng.uniform(-3, 3, (16, 3))
    acc = rng.normal(size=(16, 4, 3))
    acc[5, 2, 1] = np.nan
    plan = kernel.make_plan(quatd.ORDERS["world"], 4)
    scratch = np.empty(kernel.SCRATCH_PER_SAMPLE * 16)
    outs = []
    for fn in (kernel.correct_block,
               compiled.bind(kernel.correct_block, ang, acc, acc, np.zeros(16, np.uint16), 16,
                             plan, scratch)):
        out, st = np.empty_like(acc), np.zeros(16, np.uint16)
        outs.append((fn(ang, acc, out, st, 16, plan, scratch), out, st))
    assert outs[0][0] == outs[1][0] == 1
    np.testing.assert_array_equal(outs[0][1], outs[1][1])
    np.testing.assert_array_equal(outs[0][2], outs[1][2])
    assert compiled.bind(len, [1]) is len


def test_the_public_api_releases_the_gil_and_the_pipeline_kernel_keeps_it():
    """``quatd.correct`` runs with the GIL released (a caller's other threads go on while a
    large array is rotated); the block kernel the pipeline calls keeps it (releasing and
    retaking it costs ~0.15 µs per block).  Measured: the longest pause of a Python loop in
    this thread while another thread makes one long call."""
    import sys
    import threading
    import time

    rng = np.random.default_rng(5)
    n = 1_500_000
    ang = rng.uniform(-0.3, 0.3, size=(n, 3))
    v = rng.normal(size=(n, 1, 3))
    out = np.empty_like(v)
    status = np.zeros(n, dtype=np.uint16)
    plan = kernel.make_plan(quatd.ORDERS["body"], 1)
    scratch = np.empty(kernel.SCRATCH_PER_SAMPLE * kernel.CHUNK)
    quatd.correct(v[:1], ang[:1])
    kernel.correct_block(ang, v, out, status, 1, plan, scratch)

    def longest_pause(call) -> tuple[float, float]:
        """(longest gap between two iterations of a loop here, the call's duration), s."""
        took = []

        def run() -> None:
            t0 = time.perf_counter()
            call()
            took.append(time.perf_counter() - t0)

        worker = threading.Thread(target=run)
        last = time.perf_counter()
        gap = 0.0
        worker.start()
        deadline = last + 30.0
        while worker.is_alive() and last < deadline:
            now = time.perf_counter()
            gap, last = max(gap, now - last), now
        worker.join(timeout=30.0)
        return gap, took[0]

    interval = sys.getswitchinterval()
    sys.setswitchinterval(0.001)  # the worker's wait for the GIL before its call: ~1 ms
    try:
        gap, took = longest_pause(lambda: quatd.correct(v, ang, out=out))
        assert gap < 0.5 * took, (gap, took)
        # the kernel's own time, alone: the worker's call also waits for the CPU and the
        # GIL before the kernel starts, which a machine busy beyond its cores lengthens
        alone = []
        for _ in range(3):
            t0 = time.perf_counter()
            kernel.correct_block(ang, v, out, status, n, plan, scratch)
            alone.append(time.perf_counter() - t0)
        gap, took = longest_pause(
            lambda: kernel.correct_block(ang, v, out, status, n, plan, scratch))
        assert gap >= 0.8 * min(alone), (gap, took, alone)
    finally:
        sys.setswitchinterval(interval)
