import numpy as np
import pytest

from isp_hil.core import quaternion as quat
from services.vessel.kernels import motion_rows_uniform
from services.vessel.model import VesselConfig, VesselModel, jonswap, motion_rows_from_dof


def model(seed=0, **kw):
    return VesselModel(VesselConfig(**kw), np.random.default_rng(seed))


def test_jonswap_spectrum_has_requested_significant_height_and_peak():
    w = np.linspace(0.05, 6.0, 200000)
    s = jonswap(w, 3.0, 10.0, 3.3, 0.07, 0.09)
    m0 = np.trapezoid(s, w)
    assert 4 * np.sqrt(m0) == pytest.approx(3.0, rel=1e-3)
    assert w[np.argmax(s)] == pytest.approx(2 * np.pi / 10.0, rel=1e-3)


def test_harmonics_one_per_bin_within_band():
    v = model()
    assert v.w.size == 200
    edges = np.linspace(0.2, 2.5, 201)
    assert np.all((v.w >= edges[:-1]) & (v.w <= edges[1:]))


def test_significant_roll_and_pitch_of_the_paper_scale():
    roll, pitch, heave = model().significant_amplitudes()
    assert np.rad2deg(pitch) == pytest.approx(2.6, abs=0.3)
    assert np.rad2deg(roll) == pytest.approx(3.5, abs=0.5)
    assert 0.3 < heave < 1.5


def test_same_seed_same_motion_other_seed_other_motion():
    a, b, c = model(7).evaluate(12.3), model(7).evaluate(12.3), model(8).evaluate(12.3)
    np.testing.assert_array_equal(a.R, b.R)
    assert not np.allclose(a.R, c.R)


def test_pose_twist_and_acceleration_are_consistent():
    v = model(3)
    t, eps = 7.7, 1e-5
    m, mp, mm = v.evaluate(t), v.evaluate(t + eps), v.evaluate(t - eps)
    np.testing.assert_allclose((mp.p - mm.p) / (2 * eps), m.v, atol=1e-7)
    np.testing.assert_allclose((mp.v - mm.v) / (2 * eps), m.a, atol=1e-7)
    w_fd = quat.vee(m.R.T @ (mp.R - mm.R) / (2 * eps))
    np.testing.assert_allclose(w_fd, m.w, atol=1e-8)
    np.testing.assert_allclose((mp.w - mm.w) / (2 * eps), m.dw, atol=1e-7)


def test_chunked_evaluation_equals_pointwise():
    v = model(2)
    times = np.array([0.0, 0.0005, 3.25])
    for m, t in zip(v.evaluate_many(times), times, strict=True):
        np.testing.assert_allclose(m.R, v.evaluate(t).R, atol=1e-14)
        np.testing.assert_allclose(m.a, v.evaluate(t).a, atol=1e-12)


def test_calm_sea_keeps_base_still_at_mount():
    m = model(enabled=False).evaluate(5.0)
    np.testing.assert_allclose(m.R, np.eye(3))
    np.testing.assert_allclose(m.p, [0, 0, 10.0])


def test_bad_config_is_rejected_with_the_key():
    cfg = VesselConfig()
    cfg.sea.hs_m = float("nan")
    with pytest.raises(ValueError, match="sea.hs_m"):
        VesselModel(cfg, np.random.default_rng(0))


def test_motion_rows_kernel_matches_the_per_sample_motion():
    model = VesselModel(VesselConfig(), np.random.default_rng(3))
    times = np.arange(40) * 0.0137
    for t, m in zip(times, model.evaluate_many(times), strict=True):
        ref = model.evaluate(t)
        assert m.t == ref.t
        for name in ("R", "p", "v", "a", "w", "dw"):
            np.testing.assert_allclose(getattr(m, name), getattr(ref, name), rtol=0, atol=1e-12)


def test_uniform_motion_rows_stay_within_1e_12_of_the_exact_sums_over_a_chunk():
    model = VesselModel(VesselConfig(), np.random.default_rng(4))
    times = (123000 + 0.5 * np.arange(2001)) * 1e-3
    np.testing.assert_allclose(
        motion_rows_uniform(model, times), model.motion_rows(times), rtol=0, atol=1e-12
    )
    with pytest.raises(ValueError, match="evenly"):
        motion_rows_uniform(model, np.array([0.0, 0.1, 0.3]))


@pytest.mark.parametrize(
    "times",
    [
        (0 + np.arange(2001)) * 0.5e-3,  # the service's first chunk, (first + j) h / 2
        (7 * 2000 + np.arange(2001)) * 0.5e-3,
        (7200 * 2000 + np.arange(2001)) * 0.5e-3,  # two hours in
        (123 + 0.5 * np.arange(2001)) * 1e-3,  # the embedded run's, (k + j / 2) h
        1234.5 + np.arange(300) * 0.0137,  # a few hundred times
        (3600 * 2000 + np.arange(20001)) * 0.5e-3,  # a long chunk: ten seconds
        np.arange(17) * 0.25,
    ],
    ids=["chunk0", "chunk7", "chunk7200", "embedded", "300", "long", "short"],
)
def test_even_times_by_angle_addition_give_the_direct_sums(times, monkeypatch):
    model = VesselModel(VesselConfig(), np.random.default_rng(5))
    direct = model.dof_direct(times)
    with monkeypatch.context() as m:  # the fast path, not the direct sums
        m.setattr(model, "dof_direct", lambda t: pytest.fail("took the direct sums"))
        fast = model.dof(times)
        rows = model.motion_rows(times)
    # Each DOF row to ~1e-12 of its size: the direct sums themselves are only that
    # good far into a run, from the rounding of w t.
    scale = np.abs(direct).max(axis=2, keepdims=True)
    tol = 1e-13 + 8 * np.finfo(float).eps * model.w.max() * np.abs(times).max()
    assert np.all(np.abs(fast - direct) <= tol * scale)
    np.testing.assert_allclose(
        rows, motion_rows_from_dof(times, direct, model.mount), rtol=0, atol=2 * tol
    )


def test_uneven_or_few_times_take_the_direct_sums():
    model = VesselModel(VesselConfig(), np.random.default_rng(5))
    for times in (np.array([0.0, 0.1, 0.3]), np.sort(np.random.default_rng(1).uniform(0, 9, 500))):
        np.testing.assert_array_equal(model.dof(times), model.dof_direct(times))
