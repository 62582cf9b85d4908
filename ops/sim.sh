#!/usr/bin/env bash
# The embedded run (every model in one process): `isp-hil sim` with its summary.
# Sets itself up on a fresh machine; arguments go to `isp-hil sim`.
set -euo pipefail
# shellcheck source=ops/bootstrap.sh
source "$(dirname "${BASH_SOURCE[0]}")/bootstrap.sh"
exec isp-hil sim "$@"
