"""ops/start_all.sh as the benchmarks run it (a helper of theirs, not a benchmark)."""

from __future__ import annotations

import subprocess
from pathlib import Path

START_ALL = Path(__file__).resolve().parents[1] / "ops" / "start_all.sh"


def start_all(*args: str, timeout: float) -> subprocess.CompletedProcess[str]:
    """ops/start_all.sh --json with args, its output captured: stdout is the run's
    metrics as JSON when it succeeds."""
    return subprocess.run(
        ["bash", str(START_ALL), "--json", *args], capture_output=True, text=True, timeout=timeout
    )
