"""The ``isp-hil sim`` command as users run it."""

import json
import subprocess
import sys


def isp_hil(*args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "isp_hil.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,
        **kw,
    )


def test_json_prints_one_object_with_the_contract_metrics():
    p = isp_hil("sim", "--duration", "0.5", "--json")
    assert p.returncode == 0, p.stderr
    metrics = json.loads(p.stdout)
    for name in (
        "rpy_err_max_deg",
        "rpy_err_rms_deg",
        "sosm_time_s",
        "sliding_accuracy",
        "hosmo_conv_time_s",
        "torque_rms_nm",
        "saturated_fraction",
        "real_time_factor",
    ):
        assert name in metrics
    assert len(metrics["torque_rms_nm"]) == 3


def test_out_writes_time_series_and_plots(tmp_path):
    p = isp_hil(
        "sim", "--controller", "stc-hosmo", "--duration", "0.3", "--out", str(tmp_path), "--quiet"
    )
    assert p.returncode == 0, p.stderr
    for name in (
        "timeseries.npz",
        "metrics.json",
        "rpy_error.png",
        "torques.png",
        "sliding.png",
        "hosmo_error.png",
    ):
        assert (tmp_path / name).stat().st_size > 0
    assert (tmp_path / "rpy_error.png").read_bytes()[:4] == b"\x89PNG"
    assert "RPY error" in p.stdout


def test_compare_runs_all_four_side_by_side():
    p = isp_hil("sim", "--compare", "--duration", "0.2", "--json", "--quiet")
    assert p.returncode == 0, p.stderr
    assert set(json.loads(p.stdout)) == {"stc", "stc-hosmo", "ppi", "ctpid"}


def test_scenario_file_and_bad_values_get_clear_errors(tmp_path):
    good = tmp_path / "calm.toml"
    good.write_text('duration_s = 0.2\n[vessel]\nenabled = false\n[controller]\nkind = "ppi"\n')
    p = isp_hil("sim", "--scenario", str(good), "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["controller"] == "ppi"
    bad = tmp_path / "bad.toml"
    bad.write_text("[vessel.sea]\nhs_meters = 3\n")
    p = isp_hil("sim", "--scenario", str(bad))
    assert p.returncode == 2 and "hs_meters" in p.stderr and "Traceback" not in p.stderr
    bad.write_text('[ins]\nrate_hz = "fast"\n')
    p = isp_hil("sim", "--scenario", str(bad))
    assert p.returncode == 2 and "ins.rate_hz" in p.stderr
    bad.write_text("duration_s = [\n")
    p = isp_hil("sim", "--scenario", str(bad))
    assert p.returncode == 2 and "not valid TOML" in p.stderr
    p = isp_hil("sim", "--scenario", str(tmp_path / "missing.toml"))
    assert p.returncode == 2 and "cannot read" in p.stderr


def test_preset_paper_runs_and_is_saved_with_the_scenario(tmp_path):
    p = isp_hil("sim", "--preset", "paper", "--duration", "0.2", "--quiet", "--out", str(tmp_path))
    assert p.returncode == 0, p.stderr
    saved = json.loads((tmp_path / "scenario.json").read_text())
    assert saved["preset"] == "paper"
    assert saved["drive"]["rpdo_transmission_type"] == 255
    assert saved["ins"]["rate_hz"] == saved["controller"]["rate_hz"] == 1000.0
    p = isp_hil("sim", "--preset", "ideal")
    assert p.returncode == 2 and "--preset" in p.stderr
