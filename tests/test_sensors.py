import numpy as np
import pytest

from isp_hil.core import quaternion as quat
from services.sensors.encoder import EncoderConfig, EncoderModel
from services.sensors.ins import InsConfig, InsModel
from services.vessel.model import VesselConfig, VesselModel


def test_encoder_gives_integer_counts_at_its_resolution():
    enc = EncoderModel(
        EncoderConfig(noise_counts=0, bias_counts=0, velocity_noise_cps=0), np.random.default_rng(0)
    )
    r = enc.read(np.array([0.0, np.pi, -np.pi / 2]), np.array([0.1, 0.0, -0.2]))
    assert r.position_counts.dtype == np.int64
    np.testing.assert_array_equal(r.position_counts, [0, 2**21, -(2**20)])
    q, dq = enc.to_joint(r)
    np.testing.assert_allclose(q, [0.0, np.pi, -np.pi / 2])
    np.testing.assert_allclose(dq, [0.1, 0.0, -0.2], atol=enc.rad_per_count)


def test_encoder_bias_is_bounded_and_noise_has_its_sigma():
    enc = EncoderModel(EncoderConfig(noise_counts=3.0, bias_counts=2.0), np.random.default_rng(1))
    assert np.all(np.abs(enc.bias) <= 2.0)
    reads = np.array([enc.read(np.zeros(3), np.zeros(3)).position_counts for _ in range(5000)])
    assert np.std(reads, axis=0) == pytest.approx([3.0] * 3, rel=0.1)
    np.testing.assert_allclose(np.mean(reads, axis=0), enc.bias, atol=0.2)


def test_encoder_same_seed_same_counts():
    a = EncoderModel(EncoderConfig(), np.random.default_rng(5)).read(np.ones(3), np.ones(3))
    b = EncoderModel(EncoderConfig(), np.random.default_rng(5)).read(np.ones(3), np.ones(3))
    np.testing.assert_array_equal(a.position_counts, b.position_counts)


def test_ins_output_rate_noise_and_frames():
    vessel = VesselModel(VesselConfig(), np.random.default_rng(0))
    ins = InsModel(InsConfig(), np.random.default_rng(1))
    samples, errors = [], []
    for k in range(2000):
        m = vessel.evaluate(k * 1e-3)
        s = ins.sample(m)
        if s is not None:
            samples.append(s)
            err = quat.multiply(quat.conjugate(quat.from_matrix(m.R)), s.q)
            errors.append(2 * err[1:])
    assert len(samples) == 400  # 200 Hz for 2 s
    assert np.std(np.rad2deg(errors), axis=0) == pytest.approx([0.01] * 3, rel=0.2)
    m = vessel.evaluate(samples[-1].t)
    # Specific force of a nearly level vessel points up, about 9.81 m/s^2.
    assert samples[-1].accel[2] == pytest.approx(9.81, abs=0.5)
    np.testing.assert_allclose(samples[-1].position, m.p, atol=0.02)


def test_ins_config_rejects_bad_values():
    with pytest.raises(ValueError, match="rate_hz"):
        InsModel(InsConfig(rate_hz=0), np.random.default_rng(0))
    with pytest.raises(ValueError, match="gyro_noise_dps"):
        InsModel(InsConfig(gyro_noise_dps=float("nan")), np.random.default_rng(0))


def legacy_encoder_read(enc, rng, q, dq):
    """The encoder model as it drew its noise before: one normal call per quantity."""
    c = enc.config
    pos = q / enc.rad_per_count + enc.bias + enc.offset_counts
    pos = pos + rng.normal(0.0, c.noise_counts, len(q))
    vel = dq / enc.rad_per_count + rng.normal(0.0, c.velocity_noise_cps, len(q))
    return np.rint(pos).astype(np.int64), np.rint(vel).astype(np.int64)


@pytest.mark.parametrize("joints", [1, 3])
def test_encoder_draws_are_the_same_stream_as_one_normal_call_per_reading(joints):
    """Drawn in blocks, the noise is bit for bit what per-reading draws give: the
    drive services and the embedded run read the same counts."""
    config = EncoderConfig(noise_counts=0.7, bias_counts=2.0, velocity_noise_cps=1.3)
    enc = EncoderModel(config, np.random.default_rng(9), joints=joints)
    ref_rng = np.random.default_rng(9)
    ref_rng.uniform(-2.0, 2.0, joints)  # the bias, drawn first
    rng = np.random.default_rng(1)
    for k in range(2500):  # more than two blocks
        q, dq = rng.uniform(-3, 3, joints), rng.normal(0, 1, joints)
        if k == 1500:  # a block taken by the embedded run in between
            block = enc.noise_block(7)
            np.testing.assert_array_equal(block, ref_rng.standard_normal((7, 2 * joints)))
        r = enc.read(q, dq)
        pos, vel = legacy_encoder_read(enc, ref_rng, q, dq)
        np.testing.assert_array_equal(r.position_counts, pos)
        np.testing.assert_array_equal(r.velocity_cps, vel)


def test_a_drives_one_joint_reading_is_the_models_reading_bit_for_bit():
    """A drive reads its joint with plain floats (read_joint); the embedded run and
    the array form (read) must give it the same counts, offsets and blocks included."""
    config = EncoderConfig(noise_counts=0.7, bias_counts=2.0, velocity_noise_cps=1.3)
    arrays = EncoderModel(config, np.random.default_rng(4), joints=1)
    floats = EncoderModel(config, np.random.default_rng(4), joints=1)
    rng = np.random.default_rng(2)
    for k in range(2100):  # more than two noise blocks
        angle, rate = rng.uniform(-3, 3), rng.normal(0, 1)
        if k == 700:  # an injected encoder offset
            arrays.offset_counts[0] = floats.offset_counts[0] = 12.5
        r = arrays.read(np.array([angle]), np.array([rate]))
        assert floats.read_joint(angle, rate) == (int(r.position_counts[0]), int(r.velocity_cps[0]))
    with pytest.raises(ValueError, match="one joint"):
        EncoderModel(config, np.random.default_rng(4)).read_joint(0.0, 0.0)


def legacy_ins_sample(ins, rng, m):
    """The INS model as it drew its noise before: one normal call per quantity."""
    c = ins.config
    tilt = ins.attitude_bias + rng.normal(0.0, np.deg2rad(c.attitude_noise_deg), 3)
    q = quat.multiply(quat.from_matrix(m.R), quat.from_rotvec(tilt))
    gyro = m.w + ins.gyro_bias + ins.extra_gyro_bias
    gyro = gyro + rng.normal(0.0, np.deg2rad(c.gyro_noise_dps), 3)
    gyro = np.round(gyro / c.gyro_resolution) * c.gyro_resolution
    accel = m.R.T @ (m.a - np.array([0.0, 0.0, -9.81])) + rng.normal(0.0, c.accel_noise, 3)
    position = m.p + rng.normal(0.0, c.position_noise, 3)
    velocity = m.v + rng.normal(0.0, c.velocity_noise, 3)
    return q, gyro, accel, position, velocity


def test_ins_draws_are_the_same_stream_as_one_normal_call_per_quantity():
    vessel = VesselModel(VesselConfig(), np.random.default_rng(0))
    config = InsConfig(gyro_noise_dps=0.01, attitude_bias_deg=[0.1, -0.2, 0.05])
    ins = InsModel(config, np.random.default_rng(4))
    ref_rng = np.random.default_rng(4)
    ref_rng.choice([-1.0, 1.0], size=3)  # the gyro bias signs, drawn first
    for k in range(0, 3000, 5):  # 600 samples, more than two blocks
        m = vessel.evaluate(k * 1e-3)
        ins.extra_gyro_bias = np.array([0.0, 1e-4 * k, 0.0])
        s = ins.sample(m)
        ref = legacy_ins_sample(ins, ref_rng, m)
        for got, want in zip((s.q, s.gyro, s.accel, s.position, s.velocity), ref, strict=True):
            # the same draws; the kernel's R^T (a - g) may round differently in the last bit
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def test_the_drives_python_encoder_and_the_embedded_runs_compiled_one_agree_bit_for_bit():
    """A drive process runs the encoder formula as Python (no compiler there); the
    embedded run's fused loop compiles the same function: the counts must agree,
    halfway cases (round half to even) included."""
    from isp_hil.sim import _counts
    from services.sensors.encoder import counts

    rng = np.random.default_rng(3)
    per_count = 2 * np.pi / 2**22
    for _ in range(5000):
        args = (rng.uniform(-7, 7), rng.normal(0, 2), per_count, 1.25, 0.5, 0.7, 1.3,
                rng.normal(), rng.normal())  # fmt: skip
        assert counts(*args) == _counts(*args)
    for half in (2.5, 3.5, -2.5, 0.5):  # exact halves of a count, no noise
        args = (half * per_count, half * per_count, per_count, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        assert counts(*args) == _counts(*args) == (round(half), round(half))
