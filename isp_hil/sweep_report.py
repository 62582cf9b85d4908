"""What a sweep's table says: ``summary.md``, PNG plots and the worst run, re-run.

Everything here reads ``results.parquet`` only (its rows and the plan facts in
its metadata), so ``isp-hil sweep --report DIR`` gives the same files again.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import tomli_w

from isp_hil.sweep import NONDETERMINISTIC, RESULTS, read_table

WORST = "worst"
#: Parameters whose success rate gets a plot of its own when they are swept.
SUCCESS_AXES = ("controller.parametric_error_pct", "vessel.sea.hs_m")
MC_BINS = 4  # drawn values are grouped in this many quantile bins


def load(out: Path) -> tuple[list[dict], dict]:
    table = read_table(out / RESULTS)
    meta = json.loads(table.schema.metadata[b"isp_hil_sweep"])
    return table.to_pylist(), meta


def _fmt(x) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if isinstance(x, float):
        return f"{x:.4g}"
    return str(x)


def _stats(rows: list[dict]) -> dict:
    errs = np.array([r["err_max_deg"] for r in rows if r["err_max_deg"] is not None])
    judged = [r["success"] for r in rows if r["success"] is not None]
    return {
        "runs": len(rows),
        "failed": sum(r["error"] is not None for r in rows),
        "median": float(np.median(errs)) if errs.size else None,
        "p95": float(np.percentile(errs, 95)) if errs.size else None,
        "worst": float(errs.max()) if errs.size else None,
        "success": sum(judged) / len(judged) if judged else None,
    }


def _groups(rows: list[dict], key: str, drawn: bool) -> list[tuple[str, list[dict]]]:
    """The rows by value of one swept key: its values, or quantile bins of drawn numbers."""
    values = [r[key] for r in rows]
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    if drawn and numeric and len(set(values)) > MC_BINS:
        edges = np.quantile(values, np.linspace(0, 1, MC_BINS + 1))
        idx = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, MC_BINS - 1)
        labels = [
            f"[{edges[i]:.3g}, {edges[i + 1]:.3g}{']' if i == MC_BINS - 1 else ')'}"
            for i in range(MC_BINS)
        ]
        return [
            (labels[i], [r for r, j in zip(rows, idx, strict=True) if j == i])
            for i in range(MC_BINS)
        ]
    order = sorted(set(values), key=lambda v: (str(type(v)), v))
    return [(_fmt(v), [r for r in rows if r[key] == v]) for v in order]


def axes_of(meta: dict) -> list[tuple[str, bool]]:
    """(column, drawn) of every axis a summary is broken down by."""
    axes = [(k, k in meta["drawn"]) for k in meta["params"]]
    if len(meta["fault_plans"]) > 1:
        axes.append(("faults", False))
    return axes


def worst_row(rows: list[dict]) -> dict | None:
    judged = [r for r in rows if r["error"] is None and r["err_max_deg"] is not None]
    return max(judged, key=lambda r: (r["err_max_deg"], -r["index"])) if judged else None


def summary_stats(rows: list[dict], meta: dict) -> dict:
    """Per controller: runs, failed, median, p95 and worst error, success rate."""
    return {c: _stats([r for r in rows if r["controller"] == c]) for c in meta["controllers"]}


def write_summary(rows: list[dict], meta: dict, out: Path, worst_note: str) -> Path:
    s = meta["success"]
    crit = f"max RPY error <= {s['max_rpy_err_deg']:g} deg for t >= {s['settle_s']:g} s"
    lines = [
        "# Sweep summary",
        "",
        f"{len(rows)} of {meta['runs_planned']} planned runs in `{RESULTS}`,"
        f" {sum(r['error'] is not None for r in rows)} failed."
        f" Error: the largest |roll|, |pitch| or |yaw| error (deg) for t >= {s['settle_s']:g} s"
        f" (`err_max_deg`, the max of `rpy_err_max_deg` with the default window)."
        f" Success: {crit}; `-` where no run has that window (runs shorter than"
        f" {s['settle_s']:g} s).",
        "",
        "## Per controller",
        "",
    ]
    head = "| runs | failed | median (deg) | p95 (deg) | worst (deg) | success |"
    lines += [f"| controller {head}", "| --- " * 7 + "|"]
    for c, st in summary_stats(rows, meta).items():
        lines.append(f"| {c} " + _stat_cells(st))
    for key, drawn in axes_of(meta):
        lines += ["", f"## Against `{key}`" + (" (drawn, quantile bins)" if drawn else ""), ""]
        lines += [f"| {key} | controller {head}", "| --- " * 8 + "|"]
        for label, group in _groups(rows, key, drawn):
            for c in meta["controllers"]:
                st = _stats([r for r in group if r["controller"] == c])
                lines.append(f"| {label} | {c} " + _stat_cells(st))
    lines += ["", "## Worst run", "", worst_note]
    failed = [r for r in rows if r["error"] is not None]
    if failed:
        lines += ["", "## Failed runs", ""]
        lines += [
            f"- `{r['run_id']}` ({r['controller']}, seed {r['seed']}): {r['error']}"
            for r in failed[:50]
        ]
        if len(failed) > 50:
            lines.append(f"- ... and {len(failed) - 50} more (the `error` column)")
    path = out / "summary.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _stat_cells(st: dict) -> str:
    rate = "-" if st["success"] is None else f"{100 * st['success']:.0f} %"
    cells = [st["runs"], st["failed"], st["median"], st["p95"], st["worst"]]
    return "| " + " | ".join(_fmt(x) for x in cells) + f" | {rate} |"


def save_sweep_plots(rows: list[dict], meta: dict, out: Path) -> list[Path]:
    """Max RPY error against each swept parameter, a box per controller; the success
    rate against parametric error and sea state when they are swept."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    controllers = meta["controllers"]
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    s = meta["success"]
    written = []
    ok = [r for r in rows if r["error"] is None]
    for key, drawn in axes_of(meta):
        groups = _groups(ok, key, drawn)
        data = {
            (g, c): [r["err_max_deg"] for r in group if r["controller"] == c and r["err_max_deg"]]
            for g, group in groups
            for c in controllers
        }
        if not any(data.values()):
            continue
        fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(groups) * len(controllers)), 4.5))
        width = 0.8 / len(controllers)
        for ci, c in enumerate(controllers):
            pos = [gi + (ci - (len(controllers) - 1) / 2) * width for gi in range(len(groups))]
            present = [
                (p, data[(g, c)]) for p, (g, _) in zip(pos, groups, strict=True) if data[(g, c)]
            ]
            if not present:
                continue
            box = ax.boxplot(
                [v for _, v in present],
                positions=[p for p, _ in present],
                widths=width * 0.9,
                patch_artist=True,
                manage_ticks=False,
                medianprops={"color": "k"},
            )
            for patch in box["boxes"]:
                patch.set_facecolor(colors[ci % len(colors)])
                patch.set_alpha(0.6)
            ax.plot([], [], "s", color=colors[ci % len(colors)], label=c)
        ax.axhline(s["max_rpy_err_deg"], color="k", ls=":", lw=0.8, label="success limit")
        ax.set_xticks(range(len(groups)), [g for g, _ in groups])
        ax.set_yscale("log")
        ax.set_xlabel(key)
        ax.set_ylabel(f"max RPY error, t >= {s['settle_s']:g} s (deg)")
        ax.set_title(f"max RPY error against {key}")
        ax.legend(fontsize=8)
        written.append(_finish(fig, out / f"rpy_err_vs_{key}.png", plt))
    for key in SUCCESS_AXES:
        if key not in meta["params"]:
            continue
        groups = _groups(ok, key, key in meta["drawn"])
        fig, ax = plt.subplots(figsize=(6.5, 4.5))
        plotted = False
        for ci, c in enumerate(controllers):
            rates = [_stats([r for r in g if r["controller"] == c])["success"] for _, g in groups]
            if all(x is None for x in rates):
                continue
            y = [np.nan if x is None else 100 * x for x in rates]
            ax.plot(range(len(groups)), y, "o-", color=colors[ci % len(colors)], label=c)
            plotted = True
        if not plotted:
            plt.close(fig)
            continue
        ax.set_xticks(range(len(groups)), [g for g, _ in groups])
        ax.set_ylim(-5, 105)
        ax.set_xlabel(key)
        ax.set_ylabel("success rate (%)")
        ax.set_title(f"success ({s['max_rpy_err_deg']:g} deg, t >= {s['settle_s']:g} s)")
        ax.legend(fontsize=8)
        written.append(_finish(fig, out / f"success_vs_{key}.png", plt))
    return written


def _finish(fig, path: Path, plt) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def rerun_worst(row: dict, out: Path, params: list[str]) -> str:
    """The worst run again with ``isp-hil sim --out`` into out/worst, for its plots (not
    again if it is there already); says how to repeat it and whether its metrics agree
    with its row."""
    folder = out / WORST
    argv = ["isp-hil", "sim", "--scenario", str(folder / "scenario.toml")]
    if row["faults_toml"] is not None:
        argv += ["--faults", str(folder / "faults.toml")]
    argv += ["--out", str(folder), "--json", "--quiet"]
    desc = (
        f"`{row['run_id']}` ({row['controller']}, seed {row['seed']}, faults {row['faults']}"
        + "".join(f", {k} = {_fmt(row[k])}" for k in params)
        + f"): error {_fmt(row['err_max_deg'])} deg."
    )
    marker = folder / "run_id.txt"
    if not (marker.exists() and marker.read_text().strip() == row["run_id"]):
        folder.mkdir(parents=True, exist_ok=True)
        marker.unlink(missing_ok=True)
        # to_dict form: every value set, none None (TOML has no null)
        (folder / "scenario.toml").write_text(tomli_w.dumps(json.loads(row["scenario_json"])))
        if row["faults_toml"] is not None:
            (folder / "faults.toml").write_text(row["faults_toml"])
        proc = subprocess.run(
            [sys.executable, "-m", "isp_hil.cli", *argv[1:]], capture_output=True, text=True
        )
        if proc.returncode != 0:
            return f"{desc} Its re-run failed: {proc.stderr.strip()[-500:]}"
        marker.write_text(row["run_id"] + "\n")
    metrics = json.loads((folder / "metrics.json").read_text())
    differ = [
        k
        for k, v in metrics.items()
        if k in row and k not in NONDETERMINISTIC and row[k] != v and k != "controller"
    ]
    agree = "its metrics agree with its row" if not differ else f"it differs in {', '.join(differ)}"
    plots = ", ".join(f"`{p.name}`" for p in sorted(folder.glob("*.png")))
    return f"{desc} Re-run with `--out` in `{WORST}/` ({plots}): {agree}. Again: `{' '.join(argv)}`"


def report(out: Path, rerun: bool = True) -> list[Path]:
    """summary.md and the plots from out/results.parquet, and the worst run re-run
    (unless ``rerun`` is false)."""
    rows, meta = load(out)
    worst = worst_row(rows)
    if worst is None:
        note = "None: no run has an error window (none finished, or all are too short)."
    elif not rerun:
        err = _fmt(worst["err_max_deg"])
        note = f"`{worst['run_id']}` ({worst['controller']}): error {err} deg; not re-run."
    else:
        note = rerun_worst(worst, out, meta["params"])
    paths = [write_summary(rows, meta, out, note)]
    paths += save_sweep_plots(rows, meta, out)
    return paths
