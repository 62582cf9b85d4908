"""``isp-hil sweep``: plans, the table, resume, Ctrl-C, failures, determinism (1 against
2 workers), a killed worker, and a worker in another network namespace."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import psutil
import pyarrow.parquet as pq
import pytest
import tomli_w

from isp_hil.runtime.scenario import load_scenario, to_dict
from isp_hil.sweep import NONDETERMINISTIC, PlanError, load_plan, parse_plan, read_rows, run_sweep

SIM_METRICS = (
    "duration_s",
    "rpy_err_max_deg",
    "rpy_err_rms_deg",
    "sosm_time_s",
    "sliding_accuracy",
    "sliding_accuracy_measured",
    "hosmo_conv_time_s",
    "torque_rms_nm",
    "saturated_fraction",
    "real_time_factor",
)
# 3 s runs have no t >= 10 s window: the error is judged from 2 s on, and the sliding
# surface is made faster (K_c = 5) so that STC has converged by then.
BASE = "[controller.stc]\nk_c = 5.0\n"
PLAN = """
base = "scenario.toml"
duration_s = 3
controllers = ["stc", "ppi"]
seeds = [1, 2]
[grid]
"vessel.sea.hs_m" = [3.0, 6.0]
[success]
settle_s = 2.0
"""


SWEEP = [sys.executable, "-m", "isp_hil.cli", "sweep"]


def sweep_cli(*args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*SWEEP, *args],
        capture_output=True,
        text=True,
        timeout=600,
        **kwargs,
    )


def sweep_on_scheduler(plan: Path, out: Path, address: str) -> list[str]:
    """The command of a quiet sweep of plan into out on the Dask scheduler at address."""
    return [*SWEEP, str(plan), "--out", str(out), "--scheduler", address, "--quiet"]


def rows_of(out: Path) -> list[dict]:
    return read_rows(out / "results.parquet")  # read while the sweep may replace it


def comparable(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in NONDETERMINISTIC} for r in rows]


def write_plan(folder: Path, plan: str = PLAN) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "scenario.toml").write_text(BASE)
    (folder / "plan.toml").write_text(plan)
    return folder / "plan.toml"


@pytest.fixture(scope="module")
def two_workers(tmp_path_factory):
    """The small sweep on a local cluster of 2 workers, through the command."""
    folder = tmp_path_factory.mktemp("sweep")
    plan = write_plan(folder)
    proc = sweep_cli(str(plan), "--out", str(folder / "out"), "--workers", "2", "--json")
    assert proc.returncode == 0, proc.stderr
    return folder, json.loads(proc.stdout), proc.stderr


# ------------------------------------------------------------------------------- plans


def test_plan_size_order_and_draws():
    data = {
        "duration_s": 1,
        "controllers": ["stc", "ppi", "ctpid"],
        "seeds": 2,
        "grid": {"vessel.sea.hs_m": [1.0, 3.0], "controller.parametric_error_pct": [-50.0, 0.0]},
        "monte_carlo": {
            "draws": 3,
            "controller.misalignment_deg": {"uniform": [0.0, 10.0]},
            "ins.gyro_noise_dps": {"normal": [0.001, 0.0003], "min": 0.0},
        },
    }
    plan = parse_plan(data)
    assert len(plan.runs) == 3 * 2 * 4 * 3
    assert plan.size_text().startswith(
        "72 runs = 3 controllers x 2 seeds x 4 grid points x 3 draws"
    )
    assert len({r.run_id for r in plan.runs}) == 72
    assert {r.seed for r in plan.runs} == {1, 2}
    # The same draws for every controller, seed and grid point: comparisons are paired.
    by_draw = {}
    for r in plan.runs:
        drawn = (r.params["controller.misalignment_deg"], r.params["ins.gyro_noise_dps"])
        by_draw.setdefault(r.draw, set()).add(drawn)
        assert r.scenario["controller"]["misalignment_deg"] == drawn[0]
        assert r.scenario["controller"]["kind"] == r.controller
        assert 0.0 <= drawn[0] <= 10.0 and drawn[1] >= 0.0
    assert all(len(v) == 1 for v in by_draw.values()) and len(by_draw) == 3
    # The same plan gives the same runs; another drawn key leaves these draws alone.
    again = parse_plan(json.loads(json.dumps(data)))
    assert [r.run_id for r in again.runs] == [r.run_id for r in plan.runs]
    data["monte_carlo"]["encoder.noise_counts"] = {"choice": [0, 1]}
    more = parse_plan(data)
    assert [r.params["controller.misalignment_deg"] for r in more.runs] == [
        r.params["controller.misalignment_deg"] for r in plan.runs
    ]


@pytest.mark.parametrize(
    ("data", "named"),
    [
        ({"grid": {"vessel.sea.hs": [1.0]}}, "vessel.sea.hs"),
        ({"grid": {"vessel.sea": [1.0]}}, "vessel.sea"),
        ({"grid": {"vessel.sea.hs_m": []}}, "vessel.sea.hs_m"),
        ({"grid": {"vessel.sea.hs_m": [1.0, 1.0]}}, "vessel.sea.hs_m"),
        ({"grid": {"vessel.sea.hs_m": ["big"]}}, "vessel.sea.hs_m"),
        ({"grid": {"vessel.sea.hs_m": [-1.0]}}, "hs_m"),
        ({"grid": {"controller.kind": ["stc"]}}, "controllers"),
        ({"grid": {"seed": [1]}}, "seeds"),
        ({"monte_carlo": {"draws": 2, "ins.gyro_noise_dps": {"gauss": [0, 1]}}}, "ins.gyro"),
        ({"monte_carlo": {"draws": 2, "ins.gyro_noise_dps": {"uniform": [1.0]}}}, "ins.gyro"),
        ({"monte_carlo": {"draws": 2, "ins.gyro_noise_dps": {"normal": [0, -1]}}}, "ins.gyro"),
        ({"monte_carlo": {"draws": 0, "ins.gyro_noise_dps": {"normal": [0, 1]}}}, "draws"),
        ({"monte_carlo": {"ins.gyro_noise_dps": {"normal": [0, 1]}}}, "draws"),
        ({"monte_carlo": {"draws": 2, "controller.kind": {"choice": ["stc"]}}}, "controllers"),
        ({"controllers": []}, "controllers"),
        ({"controllers": ["pid"]}, "pid"),
        ({"seeds": []}, "seeds"),
        ({"faults": {"plans": []}}, "faults"),
        ({"faults": {"plans": ["no-such-plan.toml"]}}, "no-such-plan.toml"),
        ({"sweeps": 3}, "sweeps"),
    ],
)
def test_plan_refused_before_anything_runs(data, named):
    with pytest.raises(PlanError, match=named.replace(".", r"\.")):
        parse_plan(data)


def test_plan_refuses_two_fault_plans_alike(tmp_path):
    for name in ("a.toml", "b.toml"):
        (tmp_path / name).write_text('[[fault]]\nkind = "can_drop"\nfraction = 0.1\n')
    (tmp_path / "plan.toml").write_text('[faults]\nplans = ["a.toml", "b.toml"]\n')
    with pytest.raises(PlanError, match="fault plans alike"):
        load_plan(tmp_path / "plan.toml")


def test_scenario_toml_round_trip():
    scenario = load_scenario(None)
    scenario.ins.gyro_noise_dps = 1e-05
    path = Path(os.environ.get("TMPDIR", "/tmp")) / f"sweep-round-trip-{os.getpid()}.toml"
    try:
        path.write_text(tomli_w.dumps(to_dict(scenario)))
        assert to_dict(load_scenario(path)) == to_dict(scenario)
    finally:
        path.unlink(missing_ok=True)


# ---------------------------------------------------------------------- a local cluster


def test_table_rows_and_columns(two_workers):
    folder, summary, stderr = two_workers
    rows = rows_of(folder / "out")
    assert stderr.startswith("sweep: 8 runs = 2 controllers x 2 seeds x 2 grid points")
    assert summary["runs"] == 8 and summary["ran"] == 8 and summary["failed"] == 0
    assert [r["index"] for r in rows] == list(range(8))
    assert len({r["run_id"] for r in rows}) == 8
    assert {(r["controller"], r["seed"], r["vessel.sea.hs_m"]) for r in rows} == {
        (c, s, h) for c in ("stc", "ppi") for s in (1, 2) for h in (3.0, 6.0)
    }
    for r in rows:
        assert r["error"] is None and r["faults"] == "none" and r["draw"] is None
        assert all(k in r for k in SIM_METRICS)
        assert r["rpy_err_max_deg"] is None  # no t >= 10 s in a 3 s run
        assert len(r["torque_rms_nm"]) == 3 and r["err_max_deg"] > 0
        assert r["success"] == (r["err_max_deg"] <= 0.03)
        assert r["wall_s"] > 0 and r["host"] and r["worker"].startswith("tcp://127.0.0.1:")
    assert len({r["worker"] for r in rows}) == 2  # both workers ran some


def test_stc_median_error_below_ppi(two_workers):
    _, summary, _ = two_workers
    stc, ppi = summary["controllers"]["stc"], summary["controllers"]["ppi"]
    assert stc["runs"] == ppi["runs"] == 4
    assert stc["median"] < ppi["median"], summary


def test_rows_equal_isp_hil_sim_json_one_by_one(two_workers):
    folder, _, _ = two_workers
    rows = rows_of(folder / "out")

    def sim(row):
        path = folder / f"run-{row['run_id']}.toml"
        path.write_text(tomli_w.dumps(json.loads(row["scenario_json"])))
        proc = subprocess.run(
            [sys.executable, "-m", "isp_hil.cli", "sim", "--scenario", str(path), "--json"],
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout)

    with ThreadPoolExecutor(2) as pool:
        for row, metrics in zip(rows, pool.map(sim, rows), strict=True):
            assert metrics["controller"] == row["controller"]
            for key, value in metrics.items():
                if key != "controller" and key not in NONDETERMINISTIC:
                    assert row[key] == value, (row["run_id"], key)


def test_summary_plots_worst_run_and_report(two_workers):
    folder, _, _ = two_workers
    out = folder / "out"
    summary = (out / "summary.md").read_text()
    assert "| stc | 4 | 0 |" in summary and "| ppi | 4 | 0 |" in summary
    assert "## Against `vessel.sea.hs_m`" in summary
    for name in ("rpy_err_vs_vessel.sea.hs_m.png", "success_vs_vessel.sea.hs_m.png"):
        assert (out / name).stat().st_size > 10_000
    rows = rows_of(out)
    worst = max(rows, key=lambda r: r["err_max_deg"])
    assert (out / "worst" / "run_id.txt").read_text().strip() == worst["run_id"]
    assert "its metrics agree with its row" in summary
    for name in ("rpy_error.png", "torques.png", "metrics.json", "scenario.toml"):
        assert (out / "worst" / name).exists()
    if worst["controller"] == "stc":
        assert (out / "worst" / "sliding.png").exists()
    # --report makes them again from the table alone (the worst run is not re-run).
    for p in [out / "summary.md", *out.glob("*.png")]:
        p.unlink()
    marker = (out / "worst" / "run_id.txt").stat().st_mtime_ns
    proc = sweep_cli("--report", str(out))
    assert proc.returncode == 0, proc.stderr
    assert (out / "summary.md").read_text() == summary
    assert (out / "rpy_err_vs_vessel.sea.hs_m.png").exists()
    assert (out / "worst" / "run_id.txt").stat().st_mtime_ns == marker


def test_one_worker_interrupted_then_resumed_equals_two_workers(two_workers, tmp_path):
    """Ctrl-C keeps what finished, --resume runs the rest, and 1 worker gives the table
    2 workers gave."""
    folder, _, _ = two_workers
    plan, out = folder / "plan.toml", tmp_path / "out"
    cmd = [*SWEEP, str(plan), "--out", str(out)]
    # In a session of its own, so that Ctrl-C can reach the whole group, as in a terminal.
    proc = subprocess.Popen(
        [*cmd, "--workers", "1", "--quiet"],
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    children: set[int] = set()
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            children |= {c.pid for c in psutil.Process(proc.pid).children(recursive=True)}
            if (out / "results.parquet").exists() and len(rows_of(out)) >= 2:
                break
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, stderr
    assert "interrupted: --resume to finish" in stderr
    partial = rows_of(out)
    assert 2 <= len(partial) < 8 and all(r["error"] is None for r in partial)
    workers = []
    for pid in children:
        with contextlib.suppress(psutil.NoSuchProcess):
            workers.append(psutil.Process(pid))
    _, alive = psutil.wait_procs(workers, timeout=20)
    assert children and not alive, "workers left running"
    refused = sweep_cli(str(plan), "--out", str(out), "--workers", "1")
    assert refused.returncode == 2 and "--resume" in refused.stderr
    resumed = sweep_cli(str(plan), "--out", str(out), "--workers", "1", "--resume", "--json")
    assert resumed.returncode == 0, resumed.stderr
    assert json.loads(resumed.stdout)["done_before"] == len(partial)
    one, two = rows_of(out), rows_of(folder / "out")
    assert (
        pq.read_schema(out / "results.parquet").names
        == pq.read_schema(folder / "out" / "results.parquet").names
    )
    assert comparable(one) == comparable(two)
    assert {
        r["run_id"]: r["wall_s"] for r in one if r["run_id"] in {p["run_id"] for p in partial}
    } == {
        p["run_id"]: p["wall_s"] for p in partial
    }  # the runs done before were kept, not run again


def test_failing_runs_are_rows_and_the_sweep_goes_on(tmp_path):
    data = {
        "duration_s": 0.3,
        "controllers": ["ppi"],
        # A drawn value is checked where the run runs: a negative wave height fails.
        "monte_carlo": {"draws": 4, "seed": 3, "vessel.sea.hs_m": {"choice": [-1.0, 2.0]}},
    }
    plan = parse_plan(data)
    bad = [r.index for r in plan.runs if r.params["vessel.sea.hs_m"] < 0]
    assert 0 < len(bad) < 4
    outcome = run_sweep(plan, tmp_path, workers=1, quiet=True)
    assert outcome.ran == 4 and outcome.failed == len(bad)
    rows = rows_of(tmp_path)
    assert len(rows) == 4
    for r in rows:
        if r["index"] in bad:
            assert "ConfigError" in r["error"] and "hs_m" in r["error"]
            assert r["torque_rms_nm"] is None
        else:
            assert r["error"] is None and len(r["torque_rms_nm"]) == 3
    # --resume tries the failed runs again and keeps the others.
    again = run_sweep(plan, tmp_path, workers=1, resume=True, quiet=True)
    assert again.skipped == 4 - len(bad) and again.ran == len(bad)


def test_a_killed_worker_loses_only_its_run(two_workers, tmp_path):
    from distributed import Client, LocalCluster

    folder, _, _ = two_workers
    plan = write_plan(tmp_path, PLAN.replace("[3.0, 6.0]", "[3.0]"))
    cluster = LocalCluster(
        n_workers=2, threads_per_worker=1, host="127.0.0.1", dashboard_address=None
    )
    client = Client(cluster)
    try:
        proc = subprocess.Popen(
            sweep_on_scheduler(plan, tmp_path / "out", cluster.scheduler_address),
            stderr=subprocess.PIPE,
            text=True,
        )
        killed = None
        deadline = time.monotonic() + 300
        while killed is None and time.monotonic() < deadline:
            busy = {w: keys for w, keys in client.processing().items() if keys}
            if busy:
                address, keys = next(iter(busy.items()))
                pid = client.run(os.getpid, workers=[address])[address]
                os.kill(pid, signal.SIGKILL)
                killed = keys[0]
            time.sleep(0.1)
        _, stderr = proc.communicate(timeout=600)
        assert proc.returncode == 0, stderr
    finally:
        client.close()
        cluster.close()
    assert killed is not None
    rows = rows_of(tmp_path / "out")
    assert len(rows) == 4 and all(r["error"] is None for r in rows)
    assert any(killed.endswith(r["run_id"]) for r in rows)
    expected = [r for r in rows_of(folder / "out") if r["vessel.sea.hs_m"] == 3.0]
    by_id = {r["run_id"]: r for r in comparable(expected)}
    for r in comparable(rows):
        assert by_id[r["run_id"]] == {**r, "index": by_id[r["run_id"]]["index"]}


# --------------------------------------------------------------------------- two hosts


@pytest.mark.netns
def test_sweep_across_two_hosts(two_hosts, tmp_path):
    """A Dask scheduler (and the sweep) in one namespace, the only worker in the other."""
    (ns_a, ns_b), (addr_a, addr_b) = two_hosts
    plan = write_plan(
        tmp_path, PLAN.replace("seeds = [1, 2]", "seeds = [1]").replace("[3.0, 6.0]", "[3.0]")
    )
    bindir = Path(sys.executable).parent
    scheduler_address = f"tcp://{addr_a}:8786"
    procs = []
    try:
        procs.append(
            subprocess.Popen(
                [
                    "ip",
                    "netns",
                    "exec",
                    ns_a,
                    str(bindir / "dask"),
                    "scheduler",
                    "--host",
                    addr_a,
                    "--port",
                    "8786",
                    "--no-dashboard",
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                start_new_session=True,
            )
        )
        procs.append(
            subprocess.Popen(
                [
                    "ip",
                    "netns",
                    "exec",
                    ns_b,
                    str(bindir / "dask"),
                    "worker",
                    scheduler_address,
                    "--host",
                    addr_b,
                    "--nthreads",
                    "1",
                    "--nworkers",
                    "1",
                    "--no-dashboard",
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
                start_new_session=True,
            )
        )
        proc = subprocess.run(
            [
                "ip",
                "netns",
                "exec",
                ns_a,
                *sweep_on_scheduler(plan, tmp_path / "out", scheduler_address),
                "--json",
            ],
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert proc.returncode == 0, proc.stderr
    finally:
        for p in procs:  # each in its own session: its group holds its worker processes
            os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
    rows = rows_of(tmp_path / "out")
    assert len(rows) == 2 and all(r["error"] is None for r in rows)
    assert all(r["worker"].startswith(f"tcp://{addr_b}:") for r in rows)
    assert {r["controller"] for r in rows} == {"stc", "ppi"}
