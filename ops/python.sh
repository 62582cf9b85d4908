#!/usr/bin/env bash
# Print the Python that ops/bootstrap.sh makes the project's virtual environment
# with: $ISP_HIL_PYTHON if set; else the distribution's /usr/bin/python3 when it is
# 3.10 or newer and can make a virtual environment; else python3 on the PATH.
#
# Why the distribution's first: Debian's interpreter is built with profile-guided
# and link-time optimization and links libpython statically, where a default
# source build (pyenv's, say) does neither. The project's per-cycle Python runs
# 15-25 % faster on it, and every service is Python (bench/README.md, 2026-12-24).
set -euo pipefail
if [[ -n "${ISP_HIL_PYTHON:-}" ]]; then
    echo "$ISP_HIL_PYTHON"
    exit 0
fi
system=/usr/bin/python3
if [[ -x "$system" ]] &&
    "$system" -c 'import sys, venv, ensurepip; sys.exit(sys.version_info < (3, 10))' 2>/dev/null; then
    echo "$system"
else
    command -v python3
fi
