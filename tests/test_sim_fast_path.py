"""The embedded run's fast path (no faults, no recording) against the frame path."""

import numpy as np
import pytest

from bus_schemas.mavlink_ins import InsDecoder, InsEncoder
from isp_hil.runtime.faults import load_fault_plan
from isp_hil.runtime.scenario import load_scenario
from isp_hil.sim import _through_mavlink, run
from services.sensors import ins as ins_model
from services.sensors.ins import InsModel
from services.vessel.kernels import motion_rows_uniform
from services.vessel.model import VesselModel


@pytest.mark.parametrize("preset", ["hardware", "paper"])
def test_ins_fast_path_gives_exactly_what_the_mavlink_wire_gives(preset):
    scenario = load_scenario(preset=preset)
    rows = motion_rows_uniform(
        VesselModel(scenario.vessel, np.random.default_rng(1)), (0.5 * np.arange(4001)) * 1e-3
    )
    ins = InsModel(scenario.ins, np.random.default_rng(2))
    ins.extra_gyro_bias = np.array([1e-4, -2e-5, 3e-6])
    encoder, decoder = InsEncoder(), InsDecoder()
    out = np.empty(ins_model.OUT_COLUMNS)
    for row in rows[::2]:
        ins.measure_row(row, out)
        wired = decoder.feed(encoder.encode(ins_model.sample_from_row(row[0], out)))[-1]
        assert _through_mavlink(out)
        fast = ins_model.sample_from_row(round(row[0] * 1e6) / 1e6, out)
        assert fast.t == wired.t
        for name in ("q", "gyro", "accel", "position", "velocity"):
            np.testing.assert_array_equal(getattr(fast, name), getattr(wired, name))


def test_fast_path_drops_what_the_decoder_drops():
    row = np.zeros(ins_model.OUT_COLUMNS)
    row[0] = 1.0
    assert _through_mavlink(row.copy())
    row[0] = 1.01  # a quaternion norm off by 1 %
    assert not _through_mavlink(row.copy())
    row[0], row[5] = 1.0, np.nan
    assert not _through_mavlink(row.copy())


@pytest.mark.parametrize("kind", ["stc", "stc-hosmo"])
def test_fast_path_run_equals_the_frame_by_frame_run(tmp_path, kind):
    """A fault that never fires sends the run down the frame path (TPDO, RPDO and
    MAVLink bytes encoded, offered to the injectors, decoded): bit for bit the same."""
    path = tmp_path / "late.toml"
    path.write_text('[[fault]]\nkind = "can_drop"\nstart_s = 1000.0\nend_s = 1001.0\n')
    scenario = load_scenario(overrides={"duration_s": 0.3, "controller": {"kind": kind}})
    fast = run(scenario, progress=False).series
    frames = run(scenario, progress=False, faults=load_fault_plan(path)).series
    for name, values in fast.items():
        np.testing.assert_array_equal(values, frames[name], err_msg=name)


@pytest.mark.parametrize("kind", ["stc", "stc-hosmo", "ppi", "ctpid"])
def test_compiled_loop_equals_the_step_by_step_fast_path(kind):
    """1.2 s: across blocks of the compiled loop, a vessel chunk and an encoder noise
    block, bit for bit the same as one step a Python iteration."""
    scenario = load_scenario(overrides={"duration_s": 1.2, "controller": {"kind": kind}})
    fused = run(scenario, progress=False).series
    stepwise = run(scenario, progress=False, fused=False).series
    assert np.isfinite(fused["rpy_err_meas"][-1]).all()  # the law was on to the end
    for name, values in fused.items():
        np.testing.assert_array_equal(values, stepwise[name], err_msg=name)


def test_compiled_loop_restarts_a_diverged_law_as_the_supervisor_does():
    """Observer gains that blow the law's state up: the steps of its non-finite
    torques get zero torque and no law output, the law starts afresh, as step by step."""
    gains = {"k1": 1e300, "k2": 1e300, "k3": 1e300}
    scenario = load_scenario(
        overrides={"duration_s": 0.2, "controller": {"kind": "stc-hosmo", "stc": gains}}
    )
    fused = run(scenario, progress=False).series
    stepwise = run(scenario, progress=False, fused=False).series
    faulted = np.isnan(fused["rpy_err_meas"][1:, 0])  # step 0: the law is on at once
    assert faulted.any() and not faulted.all()
    assert (fused["tau_cmd"][1:][faulted] == 0.0).all()
    for name, values in fused.items():
        np.testing.assert_array_equal(values, stepwise[name], err_msg=name)
