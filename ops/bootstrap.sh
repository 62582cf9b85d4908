#!/usr/bin/env bash
# Create (or refresh) the project's virtual environment in .venv: sourced by the
# other ops scripts so that each works on a fresh machine. Idempotent and quiet
# when nothing changed.
set -euo pipefail
ISP_HIL_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export ISP_HIL_ROOT
VENV="$ISP_HIL_ROOT/.venv"
stamp="$VENV/.isp-hil-installed"
python="$(bash "$ISP_HIL_ROOT/ops/python.sh")"
# A venv made with another Python (before ops/python.sh chose, or another choice) is
# made again with this one.
made_with="$(sed -n 's/^executable = //p' "$VENV/pyvenv.cfg" 2>/dev/null || true)"
if [[ -x "$VENV/bin/python" && "$(readlink -f "$made_with")" != "$(readlink -f "$(command -v "$python")")" ]]; then
    echo "bootstrap: $VENV was made with ${made_with:-another Python}; making it again with $python" >&2
    rm -rf "$VENV"
fi
if [[ ! -x "$VENV/bin/python" ]]; then
    echo "bootstrap: creating $VENV with $python" >&2
    "$python" -m venv "$VENV"
fi
if [[ ! -f "$stamp" || "$ISP_HIL_ROOT/pyproject.toml" -nt "$stamp" ]]; then
    echo "bootstrap: installing isp-hil and its dependencies into $VENV" >&2
    "$VENV/bin/python" -m pip install --quiet --upgrade pip >&2
    "$VENV/bin/python" -m pip install --quiet -e "$ISP_HIL_ROOT[dev]" >&2
    touch "$stamp"
fi
# Byte-compile the project's own modules, as pip does for installed packages: an
# editable install leaves them as sources, and where PYTHONDONTWRITEBYTECODE is set
# every process would compile them again at its start (eight processes a distributed
# run). Only sources newer than their .pyc are compiled, and compileall (which delays
# a run's start) is skipped when no source is newer than its last pass. The costs of
# both: bench/README.md.
compiled="$VENV/.isp-hil-compiled"
sources=("$ISP_HIL_ROOT/isp_hil" "$ISP_HIL_ROOT/services" "$ISP_HIL_ROOT/bus_schemas")
if [[ ! -f "$compiled" || -n "$(find "${sources[@]}" -name '*.py' -newer "$compiled" -print -quit)" ]]; then
    # Stamped as of before the pass: a source edited during it is newer.
    touch "$compiled.new" 2>/dev/null || true
    if "$VENV/bin/python" -m compileall -q "${sources[@]}" >/dev/null; then
        mv "$compiled.new" "$compiled" 2>/dev/null || true
    else
        echo "bootstrap: could not byte-compile the project (read-only?); it runs, compiled at each start" >&2
    fi
fi
export PATH="$VENV/bin:$PATH"
