import numpy as np
import pytest

from isp_hil.core import quaternion as quat
from isp_hil.runtime.scenario import Scenario
from isp_hil.sim import run
from services.controller.config import ControllerConfig
from services.controller.kernels import psi
from services.controller.reference import (
    TargetConfig,
    desired_orientation,
    reference_at,
    target_state,
)

P_C = np.array([0.6, -0.2, 10.4])


def test_target_path_of_eq_56_and_its_derivatives():
    c = TargetConfig()
    p, v, a = target_state(0.0, c)
    np.testing.assert_allclose(p, [0.0, 150.0, 0.0])
    eps = 1e-4
    pp, vp, _ = target_state(3.0 + eps, c)
    pm, vm, _ = target_state(3.0 - eps, c)
    _, v3, a3 = target_state(3.0, c)
    np.testing.assert_allclose((pp - pm) / (2 * eps), v3, atol=1e-7)
    np.testing.assert_allclose((vp - vm) / (2 * eps), a3, atol=1e-7)


def test_pointing_and_zero_roll_conditions():
    ref = reference_at(4.0, TargetConfig(), P_C, np.zeros(3), np.zeros(3))
    p_t, _, _ = target_state(4.0, TargetConfig())
    los = (p_t - P_C) / np.linalg.norm(p_t - P_C)
    R = quat.to_matrix(ref.q)
    np.testing.assert_allclose(R[:, 0], los, atol=1e-12)  # camera x on the line of sight
    assert abs(R[2, 1]) < 1e-12  # camera y horizontal: zero roll
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


def test_reference_rates_are_derivatives_of_the_orientation():
    """Eqs. (24)-(25), by finite differences of the desired orientation."""
    c = TargetConfig()
    v_c, a_c = np.array([0.3, -0.2, 0.1]), np.array([0.05, 0.02, -0.1])

    def ref(t):
        p_c = P_C + v_c * t + 0.5 * a_c * t * t
        return reference_at(t, c, p_c, v_c + a_c * t, a_c)

    t, eps = 5.0, 1e-5
    r, rp, rm = ref(t), ref(t + eps), ref(t - eps)
    w_fd = quat.vee(r.R.T @ (rp.R - rm.R) / (2 * eps))
    np.testing.assert_allclose(r.w, w_fd, atol=1e-8)
    np.testing.assert_allclose(r.dw, (rp.w - rm.w) / (2 * eps), atol=1e-7)


def test_psi_is_the_derivative_of_the_error_vector():
    """Eq. (39) as corrected: d/dt Im(e) = 1/2 (eta I - S(eps)) e_w, e = r_c* o r_cd."""
    rng = np.random.default_rng(4)
    r_c = quat.normalize(rng.normal(size=4))
    r_d = quat.normalize(rng.normal(size=4))
    w_c, w_d = rng.normal(size=3), rng.normal(size=3)  # body rates in their own frames
    eps = 1e-6

    def err(dt):
        rc = quat.multiply(r_c, quat.from_rotvec(w_c * dt))
        rd = quat.multiply(r_d, quat.from_rotvec(w_d * dt))
        return quat.multiply(quat.conjugate(rc), rd)

    e = err(0.0)
    e_w = quat.to_matrix(e) @ w_d - w_c
    fd = (err(eps)[1:] - err(-eps)[1:]) / (2 * eps)
    np.testing.assert_allclose(psi(e, e_w), fd, atol=1e-8)


def test_desired_orientation_handles_any_line_of_sight_direction():
    for d in ([1.0, 0.0, -0.1], [0.0, -1.0, 0.2], [-1.0, 0.3, 0.0]):
        r = desired_orientation(np.array(d) * 100, np.zeros(3), np.zeros(3))
        assert np.linalg.norm(r.q) == pytest.approx(1.0)


def short(kind, **kw):
    s = Scenario(duration_s=kw.pop("duration", 3.0))
    s.controller.kind = kind
    for k, v in kw.items():
        setattr(s.controller, k, v)
    return run(s, progress=False)


def test_stc_reaches_second_order_sliding_within_two_seconds():
    r = short("stc")
    assert r.metrics["sosm_time_s"] is not None and r.metrics["sosm_time_s"] <= 2.0
    rpy = np.rad2deg(np.abs(r.series["rpy_err"]))
    assert rpy[-1].max() < rpy[0].max()  # converging from the 5 deg offset


def test_hosmo_converges_within_one_and_a_half_seconds():
    r = short("stc-hosmo")
    assert r.metrics["hosmo_conv_time_s"] is not None
    assert r.metrics["hosmo_conv_time_s"] <= 1.5
    # x3 starts at the nominal gravity term: no start-up sag (it was 5 s with x3 = 0).
    assert r.metrics["sosm_time_s"] is not None and r.metrics["sosm_time_s"] <= 2.0


@pytest.mark.parametrize("kind", ["ppi", "ctpid"])
def test_baselines_are_stable_and_track(kind):
    r = short(kind, duration=4.0)
    rpy = np.rad2deg(np.abs(r.series["rpy_err"]))
    assert np.all(np.isfinite(rpy))
    assert rpy[-500:].max() < 1.0
    assert r.metrics["sosm_time_s"] is None and r.metrics["hosmo_conv_time_s"] is None


def test_same_seed_same_run():
    a, b = short("stc", duration=0.5), short("stc", duration=0.5)
    np.testing.assert_array_equal(a.series["tau"], b.series["tau"])


def test_controller_config_rejects_bad_values():
    for field, value in (("kind", "pid"), ("rate_hz", 0.0), ("torque_limit_nm", float("nan"))):
        cfg = ControllerConfig()
        setattr(cfg, field, value)
        with pytest.raises(ValueError, match=field):
            cfg.validate()


def test_a_non_finite_torque_never_leaves_the_supervisor():
    from isp_hil.core.ins_sample import InsSample
    from services.controller.stc import ControlOutput
    from services.controller.supervisor import ControlSupervisor

    class DivergedLaw:
        h = 1e-3
        made = 0

        def __init__(self):
            DivergedLaw.made += 1

        def step(self, t, q, dq, ins):
            return ControlOutput(tau=np.array([0.1, np.nan, np.inf]))

    sup = ControlSupervisor(DivergedLaw, observer=False)
    ins = InsSample(0.0, np.array([1.0, 0, 0, 0]), *np.zeros((4, 3)))
    result = sup.step(0.0, True, np.zeros(3), np.zeros(3), ins)
    assert result.event == "law_fault" and np.array_equal(result.tau, np.zeros(3))
    assert sup.law_faults == 1 and DivergedLaw.made == 2  # restarted afresh
