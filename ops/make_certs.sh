#!/usr/bin/env bash
# A run CA and one certificate per service, observer and router, for
# `ops/start_all.sh --secure`: ops/make_certs.sh DIR [--host NAME=ADDR[,ADDR]]...
set -euo pipefail
# shellcheck source=ops/bootstrap.sh
source "$(dirname "${BASH_SOURCE[0]}")/bootstrap.sh"
exec isp-hil certs "$@"
