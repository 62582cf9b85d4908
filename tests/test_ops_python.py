"""ops/python.sh: the Python that ops/bootstrap.sh makes the virtual environment with,
the distribution's optimized interpreter when it can make one, an explicit choice
over it; and the environment the tests run in is made with the interpreter it names."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "ops" / "python.sh"
SYSTEM = Path("/usr/bin/python3")


def chosen(**env: str) -> str:
    proc = subprocess.run(
        ["bash", str(SCRIPT)],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "ISP_HIL_PYTHON": "", **env},
    )
    return proc.stdout.strip()


def can_make_a_venv(python: Path) -> bool:
    check = "import sys, venv, ensurepip; sys.exit(sys.version_info < (3, 10))"
    return subprocess.run([str(python), "-c", check], capture_output=True).returncode == 0


def test_an_explicit_python_comes_first():
    assert chosen(ISP_HIL_PYTHON="/opt/python/bin/python3.12") == "/opt/python/bin/python3.12"


def test_the_distributions_python_when_it_can_make_a_venv():
    if not SYSTEM.exists() or not can_make_a_venv(SYSTEM):
        pytest.skip("no /usr/bin/python3 that makes virtual environments here")
    assert chosen() == str(SYSTEM)


def test_the_tests_run_on_the_python_the_script_names():
    """The virtual environment bootstrap made (this one, when the tests run from it)
    has the chosen interpreter as its base."""
    if sys.prefix == sys.base_prefix:
        pytest.skip("not run from a virtual environment")
    cfg = Path(sys.prefix, "pyvenv.cfg").read_text()
    executable = next(
        line.split("=", 1)[1].strip() for line in cfg.splitlines() if line.startswith("executable")
    )
    assert Path(executable).resolve() == Path(chosen()).resolve()
