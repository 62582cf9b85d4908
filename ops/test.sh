#!/usr/bin/env bash
# The test command: every test on this host, then the vcan tests in a VM whose
# kernel has SocketCAN (ops/vcan_vm.sh). Sets itself up on a fresh machine.
set -euo pipefail
# shellcheck source=ops/bootstrap.sh
source "$(dirname "${BASH_SOURCE[0]}")/bootstrap.sh"
cd "$ISP_HIL_ROOT"
ruff check .
lint-imports  # imports point down the layers only (pyproject.toml, README)
# Compile the numeric kernels into numba's cache once, before the services of many
# tests start at the same time and each would compile them (a fresh machine).
echo "compiling numeric kernels (cached after the first run)..." >&2
isp-hil sim --compare --duration 0.05 --quiet --json >/dev/null
python -m pytest "$@"
if [[ "${ISP_HIL_SKIP_VM:-0}" != 1 ]]; then
    bash ops/vcan_vm.sh
fi
