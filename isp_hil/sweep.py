"""Monte Carlo and parameter sweeps of the embedded run, on Dask's distributed scheduler.

A plan (TOML) crosses controllers, seeds, a grid of scenario values, seeded
Monte Carlo draws and fault plans; every combination is one embedded run
(``isp_hil.sim.run``, the code of ``isp-hil sim``), a task on a Dask cluster: a
local one with a worker process per core, or a running one (``--scheduler``).
Each finished run is a row of ``results.parquet``, written as it arrives::

    base = "scenario.toml"            # optional, relative to the plan
    duration_s = 20
    controllers = ["stc", "stc-hosmo", "ppi", "ctpid"]
    seeds = [1, 2, 3]                 # or a count: seeds = 10  (1..10)
    [grid]                            # every combination
    "vessel.sea.hs_m" = [1.0, 3.0, 5.0]
    [monte_carlo]                     # draws on top of the grid, the same for every
    draws = 20                        # grid point, controller, seed and fault plan
    seed = 0                          # optional: the draws' seed (default 0)
    "controller.misalignment_deg" = { uniform = [0.0, 10.0] }
    "ins.gyro_noise_dps" = { normal = [0.001, 0.0003], min = 0.0 }
    [faults]
    plans = ["none", "faults/tpdo-drop-5pct.toml"]
    [success]                         # optional: the criterion (these are the defaults)
    settle_s = 10.0                   # the error window starts here
    max_rpy_err_deg = 0.03

Distributions: ``uniform = [lo, hi]``, ``loguniform = [lo, hi]``, ``normal =
[mean, sd]`` (optionally truncated by ``min``/``max``, redrawn until inside),
``choice = [v, ...]``. Draw ``j`` of key ``k`` comes from its own stream
(the plan's seed, ``k``, ``j``): adding a key or more draws leaves the others as
they were. Everything is checked before anything runs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import os
import signal
import socket
import sys
import threading
import time
import typing
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from isp_hil.runtime.faults import FaultPlan, load_fault_plan
from isp_hil.runtime.scenario import ConfigError, Scenario, load_scenario, to_dict
from isp_hil.runtime.tomlfile import read_toml
from services.controller.config import KINDS

RESULTS = "results.parquet"
PLAN_KEYS = {
    "base",
    "duration_s",
    "controllers",
    "seeds",
    "grid",
    "monte_carlo",
    "faults",
    "success",
}
DISTRIBUTIONS = ("uniform", "loguniform", "normal", "choice")
#: Axes of their own in a plan, not grid keys.
OWN_AXES = {"controller.kind": "controllers = [...]", "seed": "seeds = [...] or seeds = N"}
#: Run metrics as ``isp-hil sim --json`` prints them that are per axis [roll, pitch, yaw].
LIST_METRICS = ("rpy_err_max_deg", "rpy_err_rms_deg", "torque_rms_nm")
SCALAR_METRICS = (
    "duration_s",
    "sosm_time_s",
    "sliding_accuracy",
    "sliding_accuracy_measured",
    "hosmo_conv_time_s",
    "saturated_fraction",
    "real_time_factor",
    "startup_s",
)
#: Columns that differ between two sweeps of one plan (timing and placement).
NONDETERMINISTIC = ("wall_s", "real_time_factor", "startup_s", "host", "worker")


class PlanError(ValueError):
    """A sweep plan that cannot be run."""


@dataclass(frozen=True)
class Success:
    settle_s: float = 10.0
    max_rpy_err_deg: float = 0.03


@dataclass(frozen=True)
class Distribution:
    kind: str
    args: tuple
    low: float | None = None
    high: float | None = None

    def draw(self, rng: np.random.Generator):
        if self.kind == "choice":
            return self.args[int(rng.integers(len(self.args)))]
        if self.kind == "uniform":
            return float(rng.uniform(*self.args))
        if self.kind == "loguniform":
            return float(np.exp(rng.uniform(np.log(self.args[0]), np.log(self.args[1]))))
        for _ in range(10_000):  # normal, truncated to [low, high] by redrawing
            x = float(rng.normal(*self.args))
            if (self.low is None or x >= self.low) and (self.high is None or x <= self.high):
                return x
        raise PlanError(f"normal {self.args} almost never falls in [{self.low}, {self.high}]")


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: everything a worker needs, and the columns that name it."""

    index: int  # its place in the plan: the table's row order
    run_id: str  # a hash of the full scenario and fault plan
    scenario: dict  # isp_hil.runtime.scenario.to_dict form
    controller: str
    seed: int
    faults_name: str  # "none" or the plan's path as the sweep plan gives it
    faults: FaultPlan | None
    faults_toml: str | None  # the fault plan's file, as it was read
    draw: int | None
    params: dict  # swept key -> value


@dataclass
class SweepPlan:
    path: Path | None
    params: dict[str, type]  # swept keys (grid, then Monte Carlo) -> their Python type
    controllers: list[str]
    seeds: list[int]
    grid: dict[str, list]
    draws: int  # 0: no Monte Carlo
    distributions: dict[str, Distribution]
    fault_plans: list[str]
    success: Success
    runs: list[RunSpec] = field(default_factory=list)

    def size_text(self) -> str:
        points = int(np.prod([len(v) for v in self.grid.values()])) if self.grid else 1
        return (
            f"{len(self.runs)} runs = {len(self.controllers)} controllers x {len(self.seeds)} seeds"
            f" x {points} grid points x {max(self.draws, 1)} draws"
            f" x {len(self.fault_plans)} fault plans"
        )


# ---------------------------------------------------------------------------- the plan


def resolve_key(key: str) -> type:
    """The Python type of a scenario's dotted key; PlanError naming the key if there is
    no such value or it cannot be swept."""
    if key in OWN_AXES:
        raise PlanError(f"{key!r} is an axis of its own in a plan: use {OWN_AXES[key]}")
    cls: type = Scenario
    parts = key.split(".")
    for i, part in enumerate(parts):
        names = {f.name for f in dataclasses.fields(cls)}
        if part not in names:
            where = ".".join(parts[:i]) or "the scenario"
            raise PlanError(f"unknown scenario key {key!r}: {where} has no {part!r}")
        hint = typing.get_type_hints(cls)[part]
        last = i == len(parts) - 1
        if dataclasses.is_dataclass(hint):
            if last:
                raise PlanError(f"{key!r} is a section of the scenario, not a value")
            cls = hint
        elif not last:
            raise PlanError(f"unknown scenario key {key!r}: {'.'.join(parts[: i + 1])} is a value")
        elif hint not in (float, int, bool, str):
            raise PlanError(f"{key!r} holds a {hint}: only numbers, booleans and strings sweep")
        else:
            return hint
    raise AssertionError("unreachable")  # pragma: no cover


def _check_value(key: str, hint: type, value, where: str):
    ok = {
        float: isinstance(value, (int, float)) and not isinstance(value, bool),
        int: isinstance(value, int) and not isinstance(value, bool),
        bool: isinstance(value, bool),
        str: isinstance(value, str),
    }[hint]
    if not ok:
        raise PlanError(f"{where} {key!r} must be {hint.__name__} values, got {value!r}")
    return float(value) if hint is float else value


def _distribution(key: str, hint: type, spec) -> Distribution:
    where = f"monte_carlo {key!r}"
    if not isinstance(spec, dict):
        raise PlanError(f"{where} must be a table such as {{ uniform = [0.0, 1.0] }}, got {spec!r}")
    kinds = [k for k in spec if k in DISTRIBUTIONS]
    unknown = set(spec) - set(DISTRIBUTIONS) - {"min", "max"}
    if unknown or len(kinds) != 1:
        raise PlanError(
            f"{where}: give exactly one of {', '.join(DISTRIBUTIONS)}"
            + (f" (unknown: {', '.join(sorted(unknown))})" if unknown else "")
        )
    kind, args = kinds[0], spec[kinds[0]]
    if not isinstance(args, list) or not args:
        raise PlanError(f"{where}: {kind} takes a non-empty list, got {args!r}")
    if kind == "choice":
        if set(spec) != {"choice"}:
            raise PlanError(f"{where}: min/max apply to normal only")
        values = [_check_value(key, hint, v, "monte_carlo") for v in args]
        return Distribution(kind, tuple(values))
    if hint is not float:
        raise PlanError(f"{where} is {hint.__name__}: use choice = [...] for it")
    if len(args) != 2 or not all(
        isinstance(a, (int, float)) and not isinstance(a, bool) and np.isfinite(a) for a in args
    ):
        raise PlanError(f"{where}: {kind} takes two finite numbers, got {args!r}")
    a, b = float(args[0]), float(args[1])
    if kind in ("uniform", "loguniform") and not a < b:
        raise PlanError(f"{where}: {kind} needs low < high, got [{a}, {b}]")
    if kind == "loguniform" and a <= 0:
        raise PlanError(f"{where}: loguniform needs low > 0, got {a}")
    if kind == "normal" and not b > 0:
        raise PlanError(f"{where}: normal needs sd > 0, got {b}")
    if kind != "normal" and ("min" in spec or "max" in spec):
        raise PlanError(f"{where}: min/max apply to normal only")
    low, high = spec.get("min"), spec.get("max")
    for name, bound in (("min", low), ("max", high)):
        if bound is not None and (isinstance(bound, bool) or not isinstance(bound, (int, float))):
            raise PlanError(f"{where}: {name} must be a number, got {bound!r}")
    if low is not None and high is not None and not low < high:
        raise PlanError(f"{where}: needs min < max, got {low}, {high}")
    return Distribution(kind, (a, b), low, high)


def _set(data: dict, key: str, value) -> None:
    *sections, last = key.split(".")
    for s in sections:
        data = data[s]
    data[last] = value


def run_id(scenario: dict, faults: FaultPlan | None, draw: int | None = None) -> str:
    """A hash of everything a run depends on, its full scenario and its fault plan, and of
    its draw: two draws of a ``choice`` may give one scenario, and both are samples."""
    return _run_id(scenario, _faults_text(faults), draw)


def _faults_text(faults: FaultPlan | None) -> str:
    return json.dumps(dataclasses.asdict(faults) if faults else None, sort_keys=True)


def _run_id(scenario: dict, faults_text: str, draw: int | None) -> str:
    text = json.dumps(scenario, sort_keys=True) + faults_text + ("" if draw is None else f"#{draw}")
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _copy(data: dict) -> dict:
    """A copy of a scenario dict (tables, lists and scalars), much faster than deepcopy."""
    return {
        k: _copy(v) if isinstance(v, dict) else list(v) if isinstance(v, list) else v
        for k, v in data.items()
    }


def _draw_stream(seed: int, key: str, j: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(key.encode()), j])


def parse_plan(data: dict, path: Path | None = None) -> SweepPlan:
    """A plan from its TOML tables; PlanError (the key named) for anything wrong."""
    here = path.parent if path is not None else Path.cwd()
    unknown = set(data) - PLAN_KEYS
    if unknown:
        raise PlanError(f"unknown plan key(s): {', '.join(sorted(unknown))}")
    try:
        base = load_scenario(here / data["base"] if "base" in data else None)
    except ConfigError as exc:
        raise PlanError(f"base: {exc}") from exc
    if "duration_s" in data:
        d = data["duration_s"]
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not 0 < d < 1e6:
            raise PlanError(f"duration_s must be a positive number of seconds, got {d!r}")
        base.duration_s = float(d)

    controllers = data.get("controllers", [base.controller.kind])
    if not isinstance(controllers, list) or not controllers:
        raise PlanError("controllers must be a non-empty list")
    for c in controllers:
        if c not in KINDS:
            raise PlanError(f"controllers: {c!r} is none of {', '.join(KINDS)}")
    _no_repeats("controllers", controllers)

    seeds = data.get("seeds", [base.seed])
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        if seeds < 1:
            raise PlanError(f"seeds = {seeds}: a count must be >= 1")
        seeds = list(range(1, seeds + 1))
    if not isinstance(seeds, list) or not seeds:
        raise PlanError("seeds must be a non-empty list of integers or a count")
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise PlanError(f"seeds: {s!r} is not a non-negative integer")
    _no_repeats("seeds", seeds)

    params: dict[str, type] = {}
    grid_table = data.get("grid", {})
    if not isinstance(grid_table, dict):
        raise PlanError("grid must be a table of key = [values]")
    grid = {}
    for key, values in grid_table.items():
        hint = resolve_key(key)
        if not isinstance(values, list) or not values:
            raise PlanError(f"grid {key!r} must be a non-empty list of values, got {values!r}")
        grid[key] = [_check_value(key, hint, v, "grid") for v in values]
        _no_repeats(f"grid {key!r}", grid[key])
        params[key] = hint

    mc = dict(data.get("monte_carlo", {}))
    if not isinstance(data.get("monte_carlo", {}), dict):
        raise PlanError("monte_carlo must be a table")
    draws = mc.pop("draws", None)
    mc_seed = mc.pop("seed", 0)
    if isinstance(mc_seed, bool) or not isinstance(mc_seed, int) or mc_seed < 0:
        raise PlanError(f"monte_carlo seed must be a non-negative integer, got {mc_seed!r}")
    distributions = {}
    for key, spec in mc.items():
        hint = resolve_key(key)
        if key in grid:
            raise PlanError(f"{key!r} is both on the grid and drawn: choose one")
        distributions[key] = _distribution(key, hint, spec)
        params[key] = hint
    if distributions and draws is None:
        raise PlanError("monte_carlo needs draws = N")
    if draws is not None and (isinstance(draws, bool) or not isinstance(draws, int) or draws < 1):
        raise PlanError(f"monte_carlo draws must be an integer >= 1, got {draws!r}")
    if draws and not distributions:
        raise PlanError("monte_carlo has draws but no key to draw")
    draws = draws or 0

    faults_table = data.get("faults", {"plans": ["none"]})
    if not isinstance(faults_table, dict) or set(faults_table) - {"plans"}:
        raise PlanError("faults must be a table with plans = [...] only")
    names = faults_table.get("plans", ["none"])
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise PlanError('faults plans must be a non-empty list of paths or "none"')
    _no_repeats("faults plans", names)
    fault_plans, fault_texts = {}, {}
    for name in names:
        try:
            fault_plans[name] = None if name == "none" else load_fault_plan(here / name)
        except ConfigError as exc:
            raise PlanError(f"faults plans {name!r}: {exc}") from exc
        fault_texts[name] = None if name == "none" else (here / name).read_text()
    fault_hash_texts = {name: _faults_text(p) for name, p in fault_plans.items()}

    success_table = data.get("success", {})
    if not isinstance(success_table, dict) or set(success_table) - {"settle_s", "max_rpy_err_deg"}:
        raise PlanError("success takes settle_s and max_rpy_err_deg only")
    for k, v in success_table.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0:
            raise PlanError(f"success {k} must be a number >= 0, got {v!r}")
    success = Success(**{k: float(v) for k, v in success_table.items()})

    plan = SweepPlan(path, params, controllers, seeds, grid, draws, distributions, names, success)
    drawn = [
        {k: d.draw(_draw_stream(mc_seed, k, j)) for k, d in distributions.items()}
        for j in range(draws)
    ]
    base_dict = to_dict(base)
    seen: dict[str, int] = {}
    for point in itertools.product(*grid.values()):
        point_values = dict(zip(grid, point, strict=True))
        point_dict = _copy(base_dict)
        for k, v in point_values.items():
            _set(point_dict, k, v)
        _validate_point(point_dict, point_values, controllers)
        for j, draw_values in enumerate(drawn or [{}]):
            for name in names:
                for seed in seeds:
                    for controller in controllers:
                        scenario = _copy(point_dict)
                        for k, v in draw_values.items():
                            _set(scenario, k, v)
                        scenario["seed"] = seed
                        scenario["controller"]["kind"] = controller
                        rid = _run_id(scenario, fault_hash_texts[name], j if draws else None)
                        if rid in seen:  # repeated axis values are refused above
                            raise PlanError(
                                f"runs {seen[rid]} and {len(plan.runs)} are the same run:"
                                " are two fault plans alike?"
                            )
                        seen[rid] = len(plan.runs)
                        plan.runs.append(
                            RunSpec(
                                len(plan.runs),
                                rid,
                                scenario,
                                controller,
                                seed,
                                name,
                                fault_plans[name],
                                fault_texts[name],
                                j if draws else None,
                                {**point_values, **draw_values},
                            )
                        )
    return plan


def _no_repeats(where: str, values: list) -> None:
    repeated = sorted({repr(v) for v in values if values.count(v) > 1})
    if repeated:
        raise PlanError(f"{where} repeats {', '.join(repeated)}")


def _validate_point(point_dict: dict, values: dict, controllers: list[str]) -> None:
    """Every grid point must make a valid scenario (drawn values are checked per run)."""
    from isp_hil.runtime.scenario import scenario_from_dict

    for controller in controllers:
        d = _copy(point_dict)
        d["controller"]["kind"] = controller
        try:
            scenario_from_dict(d)
        except ConfigError as exc:
            at = ", ".join(f"{k} = {v!r}" for k, v in values.items()) or "the base scenario"
            raise PlanError(f"grid point {at}: {exc}") from exc


def load_plan(path: str | Path) -> SweepPlan:
    path = Path(path)
    return parse_plan(read_toml(path, "plan", PlanError), path)


# ----------------------------------------------------------------------- one run (worker)


def settled_error_deg(series: dict, settle_s: float) -> float | None:
    """Max over the three axes of |RPY error| (deg) for t >= settle_s; None without
    such samples (a run shorter than settle_s)."""
    window = series["t"] >= settle_s
    if not window.any():
        return None
    return float(np.rad2deg(np.max(np.abs(series["rpy_err"][window]))))


def execute_run(spec: RunSpec, success: Success) -> dict:
    """One run on a worker: the run's columns, or its error. Never raises, so a run that
    fails is a row and the sweep goes on."""
    from isp_hil.runtime.scenario import scenario_from_dict
    from isp_hil.sim import run

    wall0 = time.perf_counter()
    row: dict = {"host": socket.gethostname(), "worker": _worker_address(), "error": None}
    try:
        scenario = scenario_from_dict(_copy(spec.scenario))
        result = run(scenario, progress=False, faults=spec.faults or FaultPlan())
        row.update(flat_metrics(result.metrics))
        err = settled_error_deg(result.series, success.settle_s)
        row["err_max_deg"] = err
        row["success"] = None if err is None else err <= success.max_rpy_err_deg
    except Exception as exc:  # a failed run is a row with its error
        row["error"] = f"{type(exc).__name__}: {exc}"
    row["wall_s"] = time.perf_counter() - wall0
    return row


def flat_metrics(metrics: dict) -> dict:
    """The metrics of ``isp-hil sim --json`` as columns: per-axis lists stay lists,
    counters (``faults_injected``) become ``faults_injected.KIND``."""
    out = {}
    for key, value in metrics.items():
        if key == "controller":
            continue
        if isinstance(value, dict):
            out.update({f"{key}.{k}": v for k, v in value.items()})
        else:
            out[key] = value
    return out


def _worker_address() -> str | None:
    try:
        from distributed import get_worker

        return get_worker().address
    except ValueError:  # not on a Dask worker
        return None


# ------------------------------------------------------------------------- the table


def spec_columns(spec: RunSpec) -> dict:
    return {
        "index": spec.index,
        "run_id": spec.run_id,
        "controller": spec.controller,
        "seed": spec.seed,
        "faults": spec.faults_name,
        "draw": spec.draw,
        **spec.params,
        "scenario_json": json.dumps(spec.scenario, sort_keys=True),
        "faults_toml": spec.faults_toml,
    }


def table_schema(plan: SweepPlan, rows: list[dict]):
    """Column order and types: the run's names, its swept values, the metrics, then
    timing and placement; fixed by the plan and the rows, not by their arrival order."""
    import pyarrow as pa

    arrow = {float: pa.float64(), int: pa.int64(), bool: pa.bool_(), str: pa.string()}
    fields = [
        ("index", pa.int64()),
        ("run_id", pa.string()),
        ("controller", pa.string()),
        ("seed", pa.int64()),
        ("faults", pa.string()),
        ("draw", pa.int64()),
    ]
    fields += [(k, arrow[t]) for k, t in plan.params.items()]
    fields += [(k, pa.list_(pa.float64())) for k in LIST_METRICS]
    fields += [(k, pa.float64()) for k in SCALAR_METRICS]
    known = {name for name, _ in fields} | {"err_max_deg", "success"}
    known |= {"scenario_json", "faults_toml", "wall_s", "host", "worker", "error"}
    extra = sorted({k for r in rows for k in r} - known)  # metrics another version adds
    for k in extra:
        sample = next((r[k] for r in rows if r.get(k) is not None), None)
        if isinstance(sample, bool):
            t = pa.bool_()
        elif isinstance(sample, int):
            t = pa.int64()
        elif isinstance(sample, str):
            t = pa.string()
        elif isinstance(sample, list):
            t = pa.list_(pa.float64())
        else:
            t = pa.float64()
        fields.append((k, t))
    fields += [
        ("err_max_deg", pa.float64()),
        ("success", pa.bool_()),
        ("wall_s", pa.float64()),
        ("host", pa.string()),
        ("worker", pa.string()),
        ("error", pa.string()),
        ("scenario_json", pa.string()),
        ("faults_toml", pa.string()),
    ]
    meta = {
        "isp_hil_sweep": json.dumps(
            {
                "params": list(plan.params),
                "grid": list(plan.grid),
                "drawn": list(plan.distributions),
                "runs_planned": len(plan.runs),
                "controllers": plan.controllers,
                "fault_plans": plan.fault_plans,
                "success": dataclasses.asdict(plan.success),
                "plan": str(plan.path) if plan.path else None,
            }
        )
    }
    return pa.schema(fields, metadata=meta)


def write_table(plan: SweepPlan, rows: dict[str, dict], path: Path) -> None:
    """All rows in plan order, atomically: a reader or a killed sweep never sees half a file."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    ordered = sorted(rows.values(), key=lambda r: r["index"])
    schema = table_schema(plan, ordered)
    table = pa.Table.from_pylist(ordered, schema=schema)
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def read_table(path: Path):
    """The results table, read in one go: pyarrow given a path opens the file more
    than once, and a running sweep may replace it between the opens."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    return pq.read_table(pa.BufferReader(Path(path).read_bytes()))


def read_rows(path: Path) -> list[dict]:
    return read_table(path).to_pylist()


# ------------------------------------------------------------------------- the sweep


@dataclass
class SweepOutcome:
    planned: int
    skipped: int  # done before (--resume)
    ran: int
    failed: int
    interrupted: bool
    out: Path
    workers: int


def _cluster(workers: int | None, scheduler: str | None):
    """A client of the given cluster, or of a new local one bound to loopback."""
    import logging

    from distributed import Client, LocalCluster

    if scheduler:
        return Client(scheduler, timeout="30s"), None
    # The workers ignore SIGINT (inherited): a Ctrl-C in a terminal reaches the whole
    # process group, and only the sweep should stop, then close the cluster itself.
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if main_thread else None
    try:
        cluster = LocalCluster(
            n_workers=workers or _cores(),
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            silence_logs=logging.ERROR,
        )
    finally:
        if main_thread:
            signal.signal(signal.SIGINT, previous)
    return Client(cluster), cluster


def _cores() -> int:
    """The cores this process may run on (a container or taskset may give fewer)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def run_sweep(
    plan: SweepPlan,
    out: Path,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    quiet: bool = False,
    stream=sys.stderr,
) -> SweepOutcome:
    """Run every run of the plan not yet in ``out/results.parquet``, writing each row as
    it finishes. Ctrl-C (or SIGTERM) cancels what is left and keeps what finished."""
    from distributed import as_completed
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    path = out / RESULTS
    rows: dict[str, dict] = {}
    if path.exists():
        if not resume:
            raise PlanError(f"{path} exists: --resume to go on with it, or another --out")
        rows = {r["run_id"]: r for r in read_rows(path)}
        planned = {s.run_id for s in plan.runs}
        foreign = set(rows) - planned
        if foreign:
            raise PlanError(
                f"{path} holds {len(foreign)} runs that are not in this plan: another --out"
            )
    # Runs that failed are tried again: a lost worker or a fixed bug may have cleared it.
    todo = [s for s in plan.runs if s.run_id not in rows or rows[s.run_id]["error"] is not None]
    skipped = len(plan.runs) - len(todo)
    client, cluster = _cluster(workers, scheduler)
    previous = signal.signal(signal.SIGTERM, _interrupt)
    failed = ran = 0
    interrupted = False
    try:
        n_workers = len(client.scheduler_info()["workers"])
        print(
            f"sweep: {plan.size_text()}; {skipped} done before, {len(todo)} to run"
            f" on {n_workers} workers ({client.scheduler.address})",
            file=stream,
            flush=True,
        )
        bar = tqdm(
            total=len(plan.runs),
            initial=skipped,
            unit="run",
            file=stream,
            disable=quiet,
            mininterval=0.5,
            dynamic_ncols=True,
        )
        bar.set_postfix(failed=0, workers=n_workers)
        last_info = time.monotonic()
        futures = []
        try:
            by_key = {}
            for spec in todo:
                future = client.submit(
                    execute_run, spec, plan.success, key=f"isp-hil-run-{spec.run_id}", pure=False
                )
                by_key[future.key] = spec
                futures.append(future)
            for batch in as_completed(futures).batches():
                for future in batch:
                    spec = by_key[future.key]
                    try:
                        result = future.result()
                    except Exception as exc:  # the task itself failed: its workers died
                        result = {"error": f"{type(exc).__name__}: {exc}"}
                    rows[spec.run_id] = {**spec_columns(spec), **result}
                    ran += 1
                    failed += result["error"] is not None
                    future.release()
                write_table(plan, rows, path)
                if time.monotonic() - last_info > 2.0:
                    n_workers = len(client.scheduler_info()["workers"])
                    last_info = time.monotonic()
                bar.set_postfix(failed=failed, workers=n_workers, refresh=False)
                bar.update(len(batch))
        except KeyboardInterrupt:
            interrupted = True
            client.cancel(futures)
        bar.close()
        if rows or not path.exists():
            write_table(plan, rows, path)
    finally:
        signal.signal(signal.SIGTERM, previous)
        client.close()
        if cluster is not None:
            cluster.close()
    return SweepOutcome(len(plan.runs), skipped, ran, failed, interrupted, out, n_workers)


# ------------------------------------------------------------------------- the command


def main(args) -> int:
    """``isp-hil sweep``: see ``isp_hil.cli.build_parser`` for the options."""
    from isp_hil import sweep_report

    if args.report:
        out = Path(args.report)
        if not (out / RESULTS).exists():
            print(f"isp-hil sweep: no {RESULTS} in {out}", file=sys.stderr)
            return 2
        paths = sweep_report.report(out)
        print(f"isp-hil sweep: wrote {', '.join(p.name for p in paths)} in {out}", file=sys.stderr)
        return 0
    if not args.plan or not args.out:
        print("isp-hil sweep: give PLAN.toml and --out DIR (or --report DIR)", file=sys.stderr)
        return 2
    if args.workers is not None and args.workers < 1:
        print("isp-hil sweep: --workers must be >= 1", file=sys.stderr)
        return 2
    try:
        plan = load_plan(args.plan)
        outcome = run_sweep(
            plan,
            Path(args.out),
            workers=args.workers,
            scheduler=args.scheduler,
            resume=args.resume,
            quiet=args.quiet,
        )
    except PlanError as exc:
        print(f"isp-hil sweep: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # before the first run was sent out: nothing to keep
        print("isp-hil sweep: interrupted", file=sys.stderr)
        return 130
    out = outcome.out
    paths = sweep_report.report(out, rerun=not outcome.interrupted)
    done = outcome.skipped + outcome.ran
    print(
        f"isp-hil sweep: {done} of {outcome.planned} runs in {out / RESULTS}"
        f" ({outcome.failed} failed); {', '.join(p.name for p in paths)}"
        + ("; interrupted: --resume to finish" if outcome.interrupted else ""),
        file=sys.stderr,
    )
    if args.json:
        rows, meta = sweep_report.load(out)
        print(
            json.dumps(
                {
                    "runs": outcome.planned,
                    "size": plan.size_text(),
                    "done_before": outcome.skipped,
                    "ran": outcome.ran,
                    "failed": outcome.failed,
                    "interrupted": outcome.interrupted,
                    "workers": outcome.workers,
                    "results": str(out / RESULTS),
                    "controllers": sweep_report.summary_stats(rows, meta),
                }
            )
        )
    return 130 if outcome.interrupted else 0
