import numpy as np
import pytest

from isp_hil import quaternion as quat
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
