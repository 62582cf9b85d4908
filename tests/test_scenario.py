"""Scenario presets and the drives' RPDO transmission type."""

import numpy as np
import pytest

from isp_hil.runtime.scenario import (
    ConfigError,
    Scenario,
    load_scenario,
    scenario_from_dict,
    to_dict,
)
from services.sensors.encoder import EncoderModel
from services.sensors.ins import InsModel
from services.vessel.model import VesselModel


def test_default_is_the_hardware_preset_with_synchronous_pdos():
    s = load_scenario()
    assert s.preset == "hardware"
    assert s.drive.rpdo_transmission_type == 1
    assert s.controller.actuation_delay_steps == 1
    assert s.encoder.noise_counts > 0 and s.ins.gyro_noise_dps > 0
    assert s.ins.rate_hz == 200.0
    # A Scenario built in code is the hardware preset too.
    plain = Scenario()
    plain.validate()
    assert to_dict(plain) == to_dict(s)


def test_paper_preset_has_ideal_sensors_at_the_control_rate_and_torque_on_reception():
    s = load_scenario(preset="paper")
    assert s.preset == "paper"
    assert s.drive.rpdo_transmission_type == 255
    assert s.controller.actuation_delay_steps == 0
    assert s.ins.rate_hz == s.controller.rate_hz
    # What the controller gets is the truth, to the encoder's 2.3e-8 rad.
    rng = np.random.default_rng(3)
    enc = EncoderModel(s.encoder, rng)
    q, dq = np.array([0.3, -1.2, 2.9]), np.array([0.05, -0.7, 1.5])
    got_q, got_dq = enc.to_joint(enc.read(q, dq))
    assert np.max(np.abs(got_q - q)) <= enc.rad_per_count / 2 < 1e-7
    assert np.max(np.abs(got_dq - dq)) <= enc.rad_per_count / 2
    ins = InsModel(s.ins, rng)
    motion = VesselModel(s.vessel, np.random.default_rng(4)).evaluate_many(np.array([0.0]))[0]
    sample = ins.sample(motion)
    np.testing.assert_allclose(sample.gyro, motion.w, atol=1e-15)
    np.testing.assert_allclose(sample.position, motion.p, atol=1e-15)


def test_file_values_apply_on_top_of_its_preset(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(
        'preset = "paper"\n[controller]\nrate_hz = 500.0\n[encoder]\nnoise_counts = 0.25\n'
    )
    s = load_scenario(path)
    assert s.preset == "paper" and s.ins.rate_hz == 500.0  # follows the file's control rate
    assert s.encoder.noise_counts == 0.25 and s.encoder.bias_counts == 0.0
    # The argument wins over the file's key; the file's own values still apply.
    s = load_scenario(path, preset="hardware")
    assert s.preset == "hardware" and s.ins.rate_hz == 200.0 and s.encoder.noise_counts == 0.25
    # Overrides (the command line) apply on top of the file, the INS rate follows them.
    s = load_scenario(path, overrides={"controller": {"rate_hz": 250.0}})
    assert s.controller.rate_hz == 250.0 and s.ins.rate_hz == 250.0
    s = scenario_from_dict({"ins": {"rate_hz": 100.0}}, preset="paper")
    assert s.ins.rate_hz == 100.0  # an explicit INS rate is kept


def test_transmission_type_sets_the_actuation_delay():
    s = scenario_from_dict({"drive": {"rpdo_transmission_type": 255}})
    assert s.controller.actuation_delay_steps == 0
    s.drive.rpdo_transmission_type = 1
    s.validate()
    assert s.controller.actuation_delay_steps == 1


@pytest.mark.parametrize(
    "data, words",
    [
        ({"preset": "ideal"}, ["preset", "ideal"]),
        ({"preset": 3}, ["preset"]),
        ({"drive": {"rpdo_transmission_type": 250}}, ["drive.rpdo_transmission_type", "250"]),
        ({"drive": {"rpdo_transmission_type": "sync"}}, ["drive.rpdo_transmission_type"]),
        ({"controller": {"actuation_delay_steps": 1}}, ["drive.rpdo_transmission_type"]),
        ({"controller": {"rate_hz": "fast"}}, ["controller.rate_hz"]),
    ],
)
def test_bad_presets_and_transmission_types_are_refused_by_name(data, words):
    with pytest.raises(ConfigError) as info:
        scenario_from_dict(data)
    for word in words:
        assert word in str(info.value)


@pytest.mark.parametrize("transmission_type, delay", [(1, 1), (255, 0)])
def test_embedded_run_applies_torque_as_the_drives_transmission_type_says(transmission_type, delay):
    from isp_hil.sim import run

    s = scenario_from_dict(
        {"duration_s": 0.1, "drive": {"rpdo_transmission_type": transmission_type}}
    )
    series = run(s, progress=False).series
    tau, tau_cmd = series["tau"], series["tau_cmd"]
    assert np.any(tau_cmd != 0)
    np.testing.assert_array_equal(tau[delay:], tau_cmd[: len(tau_cmd) - delay])
    assert np.all(tau[:delay] == 0)
