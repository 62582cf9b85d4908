#!/usr/bin/env bash
# Stop the processes of a run (default: the latest) by the ids start_all recorded.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
run_dir="${1:-$root/runs/latest}"
pids="$run_dir/pids"
[[ -f "$pids" ]] || { echo "stop_all: no $pids" >&2; exit 1; }
while read -r pid name; do
    if kill -0 "$pid" 2>/dev/null; then
        echo "stop_all: stopping $name (pid $pid)" >&2
        kill -TERM -- "-$pid" 2>/dev/null || kill -TERM "$pid" 2>/dev/null || true
    fi
done < "$pids"
sleep 2
while read -r pid name; do
    if kill -0 "$pid" 2>/dev/null; then
        echo "stop_all: killing $name (pid $pid)" >&2
        kill -KILL -- "-$pid" 2>/dev/null || kill -KILL "$pid" 2>/dev/null || true
    fi
done < "$pids"
