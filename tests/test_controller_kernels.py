"""The controller's compiled kernels against Pinocchio, exact kinematics and the
behaviour the services rely on."""

import math

import numpy as np
import pinocchio as pin
import pytest

from isp_hil.core import quaternion as quat
from isp_hil.core.base_motion import BaseMotion
from isp_hil.core.ins_sample import InsSample
from isp_hil.runtime.scenario import Scenario
from services.controller import kernels as K
from services.controller.config import ControllerConfig
from services.controller.controllers import make_controller
from services.controller.nominal import NominalModel, chain_parameters
from services.controller.supervisor import ControlSupervisor
from services.plant.model import IspDynamics, build_model, camera_jacobian
from services.plant.truth import TrueErrors, initial_joints
from services.sensors.ins import GRAVITY


def random_rotation(rng):
    return quat.to_matrix(quat.normalize(rng.normal(size=4)))


@pytest.mark.parametrize("scale", [0.5, 1.0, 1.5])
def test_mass_matrix_kernel_is_pinocchio_crba(scale):
    rng = np.random.default_rng(11)
    model = build_model(scale, free_flyer=False)
    data = model.createData()
    body = chain_parameters(scale)
    for _ in range(20):
        q = rng.uniform(-math.pi, math.pi, 3)
        M_pin = quat.symmetric_from_upper(pin.crba(model, data, q))
        np.testing.assert_allclose(K.mass_matrix(q, body), M_pin, rtol=0, atol=1e-12)


def test_mass_matrix_at_zero_is_the_checked_value():
    M = K.mass_matrix(np.zeros(3), chain_parameters(1.0))
    expected = [
        [4.04613, -0.003777, 0.049979],
        [-0.003777, 2.300861, -0.013038],
        [0.049979, -0.013038, 0.554973],
    ]
    np.testing.assert_allclose(M, expected, atol=1e-6)


def test_disturbance_torque_kernel_is_pinocchio_rnea_on_the_moving_base():
    """tau_d of eq. (20) with a free-flyer root in Pinocchio, gravity included."""
    rng = np.random.default_rng(12)
    for scale in (0.5, 1.0):
        dyn = IspDynamics(scale)
        body = chain_parameters(scale)
        for _ in range(20):
            q, dq = rng.uniform(-math.pi, math.pi, 3), rng.uniform(-2, 2, 3)
            base = BaseMotion(
                0.0,
                random_rotation(rng),
                rng.normal(size=3) * 10,
                rng.normal(size=3),
                rng.normal(size=3) * 3,
                rng.normal(size=3),
                rng.normal(size=3),
            )
            _, tau_d = dyn.terms(q, dq, base)
            got = K.disturbance_torque(q, dq, body, base.R, base.a, base.w, base.dw)
            np.testing.assert_allclose(got, tau_d, rtol=0, atol=1e-10)


def test_nominal_gravity_torque_on_a_level_base_is_the_checked_value():
    nominal = NominalModel(0.0, 0.0)
    z = np.zeros(3)
    level = BaseMotion(0.0, np.eye(3), z, z, z, z, z)
    np.testing.assert_allclose(
        nominal.disturbance_torque(z, z, level), [0.0, -1.95219, 1.55979], atol=1e-5
    )


def test_ideal_axes_jacobian_is_the_plants():
    rng = np.random.default_rng(13)
    for _ in range(10):
        q = rng.uniform(-1.5, 1.5, 3)
        np.testing.assert_allclose(
            K.camera_jacobian(q, K.IDEAL_AXES), camera_jacobian(q), atol=1e-15
        )


def test_base_estimator_propagates_the_gyro_exactly_between_ins_samples():
    """Constant body rate, exact INS samples at 200 Hz: the estimate at 1 kHz is the
    true attitude, whatever the filter's time constant."""
    w = np.array([0.1, -0.05, 0.2])
    q0 = quat.normalize(np.array([0.9, 0.1, -0.2, 0.3]))
    for tau in (0.0, 1.0):
        cfg = np.zeros(K.CFG_SIZE)
        cfg[K.CFG_TAU_ATT] = tau
        state = np.zeros(K.ST_SIZE)
        ins = np.zeros(K.INS_SIZE)
        for k in range(100):
            t = k * 1e-3
            if k % 5 == 0:
                ins[K.INS_T] = t
                ins[K.INS_Q : K.INS_Q + 4] = quat.multiply(q0, quat.from_rotvec(w * t))
                ins[K.INS_GYRO : K.INS_GYRO + 3] = w
                ins[K.INS_ACCEL : K.INS_ACCEL + 3] = [0.0, 0.0, 9.81]
            R0, _, _, a0, w0 = K._estimate_base(t, ins, cfg, state)
            state[K.ST_STARTED] = 1.0
            exact = quat.to_matrix(quat.multiply(q0, quat.from_rotvec(w * t)))
            np.testing.assert_allclose(R0, exact, atol=1e-12)
            np.testing.assert_allclose(w0, w)
            np.testing.assert_allclose(a0, R0 @ [0.0, 0.0, 9.81] + GRAVITY, atol=1e-12)


def test_base_estimator_filters_towards_the_ins_attitude():
    """A gyro-propagated estimate that starts 1 deg off converges to the INS
    attitude with the filter's time constant (1 s): ~e^-3 of the error after 3 s."""
    cfg = np.zeros(K.CFG_SIZE)
    cfg[K.CFG_TAU_ATT] = 1.0
    state = np.zeros(K.ST_SIZE)
    ins = np.zeros(K.INS_SIZE)
    ins[K.INS_Q : K.INS_Q + 4] = quat.from_rotvec(np.radians([1.0, 0.0, 0.0]))
    K._estimate_base(0.0, ins, cfg, state)  # starts at the tilted attitude
    state[K.ST_STARTED] = 1.0
    ins[K.INS_Q : K.INS_Q + 4] = [1.0, 0.0, 0.0, 0.0]  # the true, level attitude
    for k in range(1, 601):
        ins[K.INS_T] = k * 5e-3
        R0 = K._estimate_base(k * 5e-3, ins, cfg, state)[0]
    angle = math.degrees(math.acos(min(1.0, (np.trace(R0) - 1) / 2)))
    assert 0.5 * math.exp(-3) < angle < 2 * math.exp(-3)


def ins_at_rest(t=0.0):
    return InsSample(
        t, np.array([1.0, 0, 0, 0]), np.zeros(3), np.array([0, 0, 9.81]), np.zeros(3), np.zeros(3)
    )


def test_hosmo_starts_its_drift_estimate_at_the_nominal_gravity_term():
    """x3 ~ ddq - M^-1 u: at rest on a level base, -M^-1 tau_d (gravity)."""
    law = make_controller(ControllerConfig(kind="stc-hosmo"))
    q = np.array([0.3, -0.2, 0.1])
    law.step(0.0, q, None, ins_at_rest())
    nominal = law.nominal
    z = np.zeros(3)
    level = BaseMotion(0.0, np.eye(3), z, z, z, z, z)
    expected = -np.linalg.solve(nominal.mass_matrix(q), nominal.disturbance_torque(q, z, level))
    # The first step has already integrated x3 by h K3 sgn(e1), with e1 = 0.
    np.testing.assert_allclose(law.state[K.ST_X3 : K.ST_X3 + 3], expected, atol=1e-12)
    assert np.linalg.norm(expected) > 1.0  # gravity: several rad/s^2


def test_outputs_of_successive_steps_are_separate_arrays():
    """The services record a step's output after the next step may have run."""
    law = make_controller(ControllerConfig(kind="stc"))
    ins = ins_at_rest()
    q = np.array([0.3, -0.2, 0.1])
    a = law.step(0.0, q, np.zeros(3), ins)
    tau_a, w_int_a = a.tau.copy(), a.w_int.copy()
    law.step(0.001, q + 0.01, np.ones(3), ins)
    np.testing.assert_array_equal(a.tau, tau_a)
    np.testing.assert_array_equal(a.w_int, w_int_a)


@pytest.mark.parametrize("kind", ["stc", "stc-hosmo", "ppi", "ctpid"])
def test_a_laws_output_vector_is_its_telemetry_record(kind):
    """The services publish a step's output vector as its telemetry values: they must
    be what ``ControllerTelemetry.output_values`` makes of the output's fields (NaN
    where the law has no such quantity, roll, pitch and yaw of the error)."""
    from bus_schemas.messages import ControllerTelemetry

    law = make_controller(ControllerConfig(kind=kind))
    rng = np.random.default_rng(3)
    for k in range(5):
        q, dq = rng.normal(0, 0.2, 3), rng.normal(0, 0.5, 3)
        out = law.step(k * 1e-3, q, None if kind == "stc-hosmo" else dq, ins_at_rest(k * 1e-3))
        want = ControllerTelemetry.output_values(out.tau, out, quat.to_rpy)
        np.testing.assert_array_equal(out.vector, want)  # NaN where NaN
    assert np.isfinite(out.vector[K.OUT_RPY_ERR : K.OUT_RPY_ERR + 3]).all()


def test_joint_hold_pulls_back_to_the_held_angles():
    sup = ControlSupervisor(lambda: make_controller(ControllerConfig(kind="stc")), False)
    q = np.array([0.3, -0.2, 0.1])
    sup.step(0.0, True, q, np.zeros(3), ins_at_rest(), True)
    r = sup.step(0.001, False, q, np.zeros(3), None, True)
    assert r.event == "hold" and r.out is None and sup.holds == 1
    np.testing.assert_allclose(r.tau, 0.0, atol=1e-12)  # at the held angles, at rest
    r = sup.step(0.002, False, q + [0.01, 0.0, 0.0], np.zeros(3), None, True)
    assert r.tau[0] < 0  # pushed back towards the held pan angle
    r = sup.step(0.003, False, q + [0.5, 0.0, 0.0], np.zeros(3), None, True)
    assert np.all(np.abs(r.tau) <= sup.law.limit)


def test_true_errors_vanish_when_the_camera_points_at_the_target():
    """q from the inverse kinematics of the reference: zero error, s_y = e_w only."""
    scenario = Scenario()
    z = np.zeros(3)
    base = BaseMotion(0.0, np.eye(3), np.array([0.0, 0.0, 10.0]), z, z, z, z)
    q = initial_joints(scenario.controller.target, 0.0, base)
    rpy, s_y = TrueErrors(scenario.controller).evaluate(0.0, q, z, base)
    np.testing.assert_allclose(rpy, 0.0, atol=1e-7)  # initial_joints iterates 3 times
    assert np.all(np.isfinite(s_y))
