"""The ISP plant against values and derivations that do not come from Pinocchio."""

import numpy as np
import pytest

from isp_hil.core import quaternion as quat
from isp_hil.core.base_motion import BaseMotion
from services.controller.nominal import P01, P12, P23, camera_kinematics
from services.plant import chain
from services.plant.model import (
    FrictionConfig,
    IspDynamics,
    Plant,
    camera_jacobian,
    friction_torque,
)

# Table 1: centres of mass, masses, inertias about the centre of mass.
COM = [
    np.array([0.006, 0.023, 0.326]),
    np.array([-0.094, 0.006, 0.059]),
    np.array([0.336, 0.006, -0.023]),
]
MASS = [18.9, 21.0, 26.5]
INERTIA = [np.diag([2.42, 0.58, 1.93]), np.diag([1.12, 0.92, 0.88]), np.diag([0.54, 0.93, 0.86])]


def level_base(a=None, w=None, dw=None):
    zero = np.zeros(3)
    return BaseMotion(
        0.0,
        np.eye(3),
        zero,
        zero,
        zero if a is None else a,
        zero if w is None else w,
        zero if dw is None else dw,
    )


def body_poses(q):
    """Rotation and origin of bodies 1..3 in the base frame, by hand."""
    R1 = quat.rot_z(q[0])
    R2 = R1 @ quat.rot_y(q[1])
    R3 = R2 @ quat.rot_x(q[2])
    o1 = P01
    o2 = o1 + R1 @ P12
    o3 = o2 + R2 @ P23
    return [(R1, o1), (R2, o2), (R3, o3)]


def kinetic_energy(q, dq, eps=1e-6):
    """Sum of the bodies' kinetic energies, velocities by central differences."""
    energy = 0.0
    plus, minus = body_poses(q + eps * dq), body_poses(q - eps * dq)
    for i, ((Rp, op), (Rm, om), (R, _)) in enumerate(zip(plus, minus, body_poses(q), strict=True)):
        v_com = ((op + Rp @ COM[i]) - (om + Rm @ COM[i])) / (2 * eps)
        w = quat.vee(R.T @ (Rp - Rm) / (2 * eps))  # body-frame angular velocity
        energy += 0.5 * MASS[i] * v_com @ v_com + 0.5 * w @ INERTIA[i] @ w
    return energy


def potential_energy(q, g=9.81):
    return sum(MASS[i] * g * (o + R @ COM[i])[2] for i, (R, o) in enumerate(body_poses(q)))


def central_gradient(f, q, eps=1e-6):
    """The gradient of f at q, by central differences."""
    return [(f(q + eps * e) - f(q - eps * e)) / (2 * eps) for e in np.eye(3)]


def test_mass_matrix_at_zero_matches_checked_values():
    M, _ = IspDynamics().terms(np.zeros(3), np.zeros(3), level_base())
    expected = [
        [4.04613, -0.003777, 0.049979],
        [-0.003777, 2.300861, -0.013038],
        [0.049979, -0.013038, 0.554973],
    ]
    np.testing.assert_allclose(M, expected, atol=2e-6)


def test_gravity_torque_at_zero_matches_checked_values():
    _, tau = IspDynamics().terms(np.zeros(3), np.zeros(3), level_base())
    np.testing.assert_allclose(tau, [0.0, -1.95219, 1.55979], atol=1e-5)


@pytest.mark.parametrize("seed", range(5))
def test_mass_matrix_equals_hand_derived_kinetic_energy(seed):
    rng = np.random.default_rng(seed)
    q, dq = rng.uniform(-1.2, 1.2, 3), rng.uniform(-2, 2, 3)
    M, _ = IspDynamics().terms(q, dq, level_base())
    assert 0.5 * dq @ M @ dq == pytest.approx(kinetic_energy(q, dq), rel=1e-7)


@pytest.mark.parametrize("seed", range(5))
def test_gravity_torque_is_gradient_of_potential_energy(seed):
    q = np.random.default_rng(seed).uniform(-1.2, 1.2, 3)
    _, tau = IspDynamics().terms(q, np.zeros(3), level_base())
    np.testing.assert_allclose(tau, central_gradient(potential_energy, q), atol=1e-6)


def test_free_motion_conserves_energy_with_rk4():
    plant = Plant(np.array([0.3, 0.4, -0.5]), FrictionConfig(), enable_friction=False)
    plant.state.dq = np.array([1.0, -0.5, 2.0])
    base = level_base()

    def energy():
        s = plant.state
        return kinetic_energy(s.q, s.dq) + potential_energy(s.q)

    e0 = energy()
    for _ in range(2000):
        plant.step(1e-3, np.zeros(3), base, base, base)
    assert energy() == pytest.approx(e0, rel=1e-6)


def test_power_balance_under_torque():
    """d/dt (T + V) = tau . dq: checks the torque input as well."""
    base = level_base()
    plant = Plant(np.array([0.1, 0.2, 0.3]), FrictionConfig(), enable_friction=False)
    tau = np.array([1.0, -2.0, 0.5])
    e0 = kinetic_energy(plant.state.q, plant.state.dq) + potential_energy(plant.state.q)
    work = 0.0
    h = 1e-3
    for _ in range(500):
        dq0 = plant.state.dq.copy()
        plant.step(h, tau, base, base, base)
        work += tau @ (0.5 * (dq0 + plant.state.dq)) * h
    e1 = kinetic_energy(plant.state.q, plant.state.dq) + potential_energy(plant.state.q)
    assert e1 - e0 == pytest.approx(work, rel=1e-4)


def test_vertical_base_acceleration_acts_as_extra_gravity():
    """Equivalence principle: a base accelerating up at a = gravity scaled by (g + a) / g."""
    q = np.array([0.4, 0.3, -0.2])
    dyn = IspDynamics()
    _, tau_g = dyn.terms(q, np.zeros(3), level_base())
    _, tau_a = dyn.terms(q, np.zeros(3), level_base(a=np.array([0.0, 0.0, 2.0])))
    np.testing.assert_allclose(tau_a, tau_g * (9.81 + 2.0) / 9.81, rtol=1e-9, atol=1e-12)


def test_rotating_base_torque_matches_hand_derived_lagrangian():
    """A base spinning at constant rate W about z with q = 0 fixed: the joints must
    hold the centrifugal load, the gradient of -1/2 W^T I_0(q) W (plus gravity)."""
    W = np.array([0.0, 0.0, 0.7])
    q = np.array([0.0, 0.5, 0.3])
    _, tau = IspDynamics().terms(q, np.zeros(3), level_base(w=W))

    def lagrangian_potential(qq):
        # Energy of rigid rotation at W of the whole gimbal, about the base origin.
        e = 0.0
        for i, (R, o) in enumerate(body_poses(qq)):
            c = o + R @ COM[i]
            v = quat.cross(W, c)
            w_body = R.T @ W
            e += 0.5 * MASS[i] * v @ v + 0.5 * w_body @ INERTIA[i] @ w_body
        return potential_energy(qq) - e

    np.testing.assert_allclose(tau, central_gradient(lagrangian_potential, q), atol=1e-6)


def test_uniform_base_velocity_changes_nothing():
    """Galilean invariance: a rotating base that also drifts at constant velocity
    needs the same torques. Fails if the classical acceleration is passed where
    Pinocchio expects the spatial one (the w x v term)."""
    W = np.array([0.1, -0.2, 0.7])
    q, dq = np.array([0.2, 0.5, 0.3]), np.array([0.3, -0.1, 0.2])
    dyn = IspDynamics()
    R = quat.rot_x(0.1) @ quat.rot_y(-0.05)
    still = BaseMotion(0.0, R, np.zeros(3), np.zeros(3), np.zeros(3), W, np.zeros(3))
    drifting = BaseMotion(
        0.0, R, np.array([5.0, 1.0, 0.0]), np.array([3.0, -2.0, 0.5]), np.zeros(3), W, np.zeros(3)
    )
    np.testing.assert_allclose(
        dyn.terms(q, dq, drifting)[1], dyn.terms(q, dq, still)[1], atol=1e-10
    )


def test_camera_kinematics_match_pinocchio_frame_and_jacobians():
    rng = np.random.default_rng(3)
    dyn = IspDynamics()
    for _ in range(5):
        q, dq = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
        R, p = dyn.camera_pose(q, level_base())
        R_0c, p_0c, Jv = camera_kinematics(q)
        np.testing.assert_allclose(R, R_0c, atol=1e-12)
        np.testing.assert_allclose(p, p_0c, atol=1e-12)
        eps = 1e-6
        Rp, pp, _ = camera_kinematics(q + eps * dq)
        Rm, pm, _ = camera_kinematics(q - eps * dq)
        np.testing.assert_allclose(Jv @ dq, (pp - pm) / (2 * eps), atol=1e-8)
        w_fd = quat.vee(R_0c.T @ (Rp - Rm) / (2 * eps))
        np.testing.assert_allclose(camera_jacobian(q) @ dq, w_fd, atol=1e-8)


def test_jacobian_is_singular_at_tilt_ninety_degrees():
    assert abs(np.linalg.det(camera_jacobian(np.array([0.3, np.pi / 2, 0.2])))) < 1e-12
    assert np.linalg.det(camera_jacobian(np.array([0.3, 0.4, 0.2]))) == pytest.approx(-np.cos(0.4))


def test_friction_is_stribeck_coulomb_viscous():
    c = FrictionConfig()
    assert friction_torque(np.array([c.breakaway_velocity * np.sqrt(2) / np.sqrt(2)]), c)[0] > 0
    peak_v = np.linspace(0.001, 1.0, 100000)
    peak = friction_torque(peak_v, c)
    assert peak.max() == pytest.approx(c.breakaway_nm, abs=0.01)
    assert friction_torque(np.array([5.0]), c)[0] == pytest.approx(0.3 + 0.05 * 5.0, rel=1e-6)
    np.testing.assert_allclose(friction_torque(-peak_v, c), -peak)
    assert friction_torque(np.array([0.0]), c)[0] == 0.0


def test_torque_saturates_at_motor_limit():
    plant = Plant(np.zeros(3), FrictionConfig())
    np.testing.assert_array_equal(plant.saturate(np.array([20.0, -20.0, 3.0])), [12.2, -12.2, 3.0])


def test_bad_inputs_are_rejected():
    plant = Plant(np.zeros(3), FrictionConfig())
    base = level_base()
    with pytest.raises(ValueError, match="non-finite"):
        plant.step(1e-3, np.array([np.nan, 0.0, 0.0]), base, base, base)
    with pytest.raises(ValueError, match="friction"):
        Plant(np.zeros(3), FrictionConfig(coulomb_nm=-1.0))


def random_base(rng):
    """A base in any attitude, moving and accelerating every way."""
    R = quat.to_matrix(quat.normalize(rng.normal(size=4)))
    return BaseMotion(
        0.0,
        R,
        rng.normal(size=3),
        rng.normal(size=3),
        rng.normal(0.0, 3.0, 3),
        rng.normal(size=3),
        rng.normal(size=3),
    )


def test_kernel_dynamics_match_pinocchio_at_random_states_and_base_motions():
    """The compiled RNEA/CRBA against Pinocchio's rnea/crba: M_qq, tau_d, ddq."""
    rng = np.random.default_rng(11)
    plant = Plant(np.zeros(3), FrictionConfig())
    dyn = IspDynamics()
    row = np.empty(chain.BASE_COLUMNS)
    friction = plant.friction_params
    for _ in range(50):
        q, dq, tau = rng.uniform(-3, 3, 3), rng.normal(0, 2, 3), rng.normal(0, 5, 3)
        base = random_base(rng)
        plant.base_input(base, row)
        M_ref, tau_d_ref = dyn.terms(q, dq, base)
        np.testing.assert_allclose(chain.mass_matrix(plant.body, q), M_ref, rtol=0, atol=1e-10)
        np.testing.assert_allclose(
            chain.bias_torque(plant.body, q, dq, row), tau_d_ref, rtol=0, atol=1e-10
        )
        tau_net = tau - friction_torque(dq, plant.friction)
        np.testing.assert_allclose(
            chain.joint_acceleration(plant.body, friction, True, q, dq, row, tau),
            dyn.accel(q, dq, base, tau_net),
            rtol=0,
            atol=1e-10,
        )
        np.testing.assert_allclose(
            chain.friction_torque(dq, friction), friction_torque(dq, plant.friction), atol=1e-14
        )


def test_plant_step_is_rk4_of_the_pinocchio_dynamics_under_zero_order_hold():
    rng = np.random.default_rng(12)
    c = FrictionConfig()
    dyn = IspDynamics()

    def f(q, dq, base, tau):
        return dyn.accel(q, dq, base, tau - friction_torque(dq, c))

    for _ in range(10):
        q, dq = rng.uniform(-2, 2, 3), rng.normal(0, 1, 3)
        b0, bm, b1 = random_base(rng), random_base(rng), random_base(rng)
        tau_cmd = rng.normal(0, 10, 3)
        plant = Plant(q, c)
        plant.state.dq = dq.copy()
        h = 1e-3
        tau = np.clip(tau_cmd, -12.2, 12.2)
        a1 = f(q, dq, b0, tau)
        q2, dq2 = q + 0.5 * h * dq, dq + 0.5 * h * a1
        a2 = f(q2, dq2, bm, tau)
        q3, dq3 = q + 0.5 * h * dq2, dq + 0.5 * h * a2
        a3 = f(q3, dq3, bm, tau)
        q4, dq4 = q + h * dq3, dq + h * a3
        a4 = f(q4, dq4, b1, tau)
        s = plant.step(h, tau_cmd, b0, bm, b1)
        assert s.t == h
        np.testing.assert_allclose(s.q, q + h / 6 * (dq + 2 * dq2 + 2 * dq3 + dq4), atol=1e-12)
        np.testing.assert_allclose(s.dq, dq + h / 6 * (a1 + 2 * a2 + 2 * a3 + a4), atol=1e-10)
        truth = plant.truth(b1)
        np.testing.assert_allclose(truth.ddq, a1, atol=1e-10)
        np.testing.assert_array_equal(truth.tau_applied, tau)
