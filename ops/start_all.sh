#!/usr/bin/env bash
# Start every ISP-HIL service (one host, or many with --hosts), run a scenario,
# print the metrics, stop everything; exit 0 only on success. Sets itself up on
# a fresh machine. `ops/start_all.sh --help` lists the flags.
set -euo pipefail
# shellcheck source=ops/bootstrap.sh
source "$(dirname "${BASH_SOURCE[0]}")/bootstrap.sh"
exec python -m isp_hil.launcher "$@"
