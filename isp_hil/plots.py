"""PNG plots of a run, like the paper's Figures 1 to 3."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def save_plots(series: dict, kind: str, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    t = series["t"]
    written = []

    def finish(fig, name):
        fig.tight_layout()
        path = out / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)

    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    rpy = np.rad2deg(series["rpy_err"])
    for i, name in enumerate(("roll", "pitch", "yaw")):
        axes[0].plot(t, rpy[:, i], label=name, lw=0.8)
        axes[1].plot(t, rpy[:, i], label=name, lw=0.8)
    axes[0].set_ylabel("RPY error (deg)")
    axes[0].set_title(f"{kind}: camera orientation error (truth)")
    axes[0].legend(loc="upper right")
    axes[1].set_ylim(-0.05, 0.05)
    axes[1].axhline(0.03, color="k", ls=":", lw=0.8)
    axes[1].axhline(-0.03, color="k", ls=":", lw=0.8)
    axes[1].set_ylabel("zoom (deg)")
    axes[1].set_xlabel("t (s)")
    finish(fig, "rpy_error.png")

    fig, ax = plt.subplots(figsize=(9, 4))
    for i in range(3):
        ax.plot(t, series["tau"][:, i], label=f"joint {i + 1}", lw=0.6)
    ax.set_ylabel("applied torque (N m)")
    ax.set_xlabel("t (s)")
    ax.set_title(f"{kind}: joint torques")
    ax.legend(loc="upper right")
    finish(fig, "torques.png")

    if not np.all(np.isnan(series["s_x"])):
        fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
        for i in range(3):
            axes[0].semilogy(t, np.abs(series["s_x"][:, i]), lw=0.5, label=f"|s_x{i + 1}|")
            axes[1].semilogy(t, np.abs(series["s_y"][:, i]), lw=0.5, label=f"|s_y{i + 1}|")
        axes[0].set_title(f"{kind}: sliding variables (from the true state)")
        for ax in axes:
            ax.axhline(1e-3, color="k", ls=":", lw=0.8)
            ax.legend(loc="upper right")
        axes[1].set_xlabel("t (s)")
        finish(fig, "sliding.png")

    if not np.all(np.isnan(series["dq_err"])):
        fig, ax = plt.subplots(figsize=(9, 4))
        for i in range(3):
            ax.semilogy(t, np.abs(series["dq_err"][:, i]), lw=0.5, label=f"|e_x2,{i + 1}|")
        ax.axhline(1e-3, color="k", ls=":", lw=0.8)
        ax.set_ylabel("rad/s")
        ax.set_xlabel("t (s)")
        ax.set_title(f"{kind}: HOSMO joint-rate estimation error")
        ax.legend(loc="upper right")
        finish(fig, "hosmo_error.png")
    return written
