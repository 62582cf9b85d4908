#!/usr/bin/env bash
# ops/vcan_vm.sh [PYTEST_ARGS...]
#
# Run the tests marked `vcan` on a real SocketCAN vcan0 inside a VM, for hosts
# whose kernel has no CAN (see shared/design.md, "vcan on machines whose kernel
# has no CAN"). virtme-ng boots Debian's kernel under QEMU (TCG, no KVM: a KVM
# guest hung at boot here) on the host's own root file system, read-only with a
# throw-away overlay, and with no network device (-net none). Inside: lo up,
# modprobe vcan, vcan0 up, then `python -m pytest -m vcan PYTEST_ARGS...` with
# the repo's venv python. Reports (junit xml, log, exit code) come back out
# through a --rwdir results folder. Exits with pytest's exit code; non-zero if
# the VM did not boot, pytest did not run, no test ran (pytest 5) or no vcan test
# passed.
#
# Installs what it lacks (idempotent, fast when present): Debian packages
# qemu-system-x86, linux-image-amd64, busybox-static (virtme-ng needs a static
# busybox for its initramfs; it replaces Debian's `busybox`, which it provides)
# and PyPI's virtme-ng into <repo>/.venv.
#
# Environment:
#   VCAN_VM_TIMEOUT  overall limit in seconds, boot included (default 1800: a
#                    margin over what a run took in the emulated guest, most of it
#                    the closed loop, whose services start slowly there; the
#                    times: bench/README.md)
#   VCAN_VM_MEMORY   guest memory (default 6G: the closed loop runs eleven Python
#                    processes, each loading numba's kernels, near what 2G holds;
#                    the kernel's OOM-killer lines, if any, go to oom.log)
#   VCAN_VM_CPUS     guest CPUs (default 2)
#   VCAN_VM_KERNEL   kernel image to boot (default: newest /boot/vmlinuz-* with vcan.ko)
#   VCAN_VM_RESULTS  results folder (default: a new /tmp/vcan_vm.XXXXXX); kept afterwards
#   VCAN_VM_COLLECT  'marked' (default): pass pytest only the tests/ files that use
#                    the vcan marker (imports are slow in the VM); 'all': whole suite
set -euo pipefail

START=$SECONDS
log() { printf '[vcan_vm +%ss] %s\n' "$((SECONDS - START))" "$*" >&2; }
die() {
    log "ERROR: $*"
    exit 2
}

SCRIPT_DIR=$(cd -- "$(dirname -- "${BASH_SOURCE[0]}")" && pwd -P)
REPO=$(cd -- "$SCRIPT_DIR/.." && pwd -P)
TIMEOUT=${VCAN_VM_TIMEOUT:-1800}
MEMORY=${VCAN_VM_MEMORY:-6G}
CPUS=${VCAN_VM_CPUS:-2}
[[ $TIMEOUT =~ ^[0-9]+$ ]] || die "VCAN_VM_TIMEOUT must be a whole number of seconds, not '$TIMEOUT'"

# --- pieces from Debian -------------------------------------------------------
as_root() {
    if [[ $EUID -eq 0 ]]; then
        "$@"
    elif command -v sudo >/dev/null; then
        sudo "$@"
    else
        die "need root to run: $*"
    fi
}

pkg_installed() {
    [[ $(dpkg-query -W -f='${Status}' "$1" 2>/dev/null || true) == "install ok installed" ]]
}

missing=()
for pkg in qemu-system-x86 linux-image-amd64 busybox-static iproute2 kmod procps; do
    pkg_installed "$pkg" || missing+=("$pkg")
done
if ((${#missing[@]})); then
    log "installing Debian packages: ${missing[*]}"
    as_root apt-get update -q
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -q "${missing[@]}"
fi

# --- python and virtme-ng -----------------------------------------------------
if [[ -x $REPO/.venv/bin/python ]]; then
    PY_CMD=$REPO/.venv/bin/python
else
    PY_CMD=$(command -v python3) || die "no $REPO/.venv/bin/python and no python3"
fi
# An absolute interpreter path (not a pyenv shim) that also works in the guest.
PY=$(cd / && "$PY_CMD" -c 'import sys; print(sys.executable)')
PY_BIN=$(dirname -- "$PY_CMD")

VNG=$PY_BIN/vng
if [[ ! -x $VNG ]]; then
    if [[ -x $REPO/.venv/bin/python ]] || ! command -v vng >/dev/null; then
        log "installing virtme-ng with $PY_CMD -m pip"
        "$PY_CMD" -m pip install -q 'virtme-ng>=1.42'
    else
        VNG=$(command -v vng)
    fi
fi
[[ -x $VNG ]] || die "vng not found at $VNG after installing virtme-ng"
# vng runs its helper virtme-run through the shell: it must be on PATH.
PATH=$(dirname -- "$VNG"):$PATH

"$PY" -c 'import can, pytest' 2>/dev/null ||
    die "$PY cannot import can and pytest: install the project, e.g. $PY -m pip install -e '${REPO}[dev]'"

# --- kernel -------------------------------------------------------------------
KERNEL=${VCAN_VM_KERNEL:-}
if [[ -z $KERNEL ]]; then
    while IFS= read -r image; do
        ver=${image#/boot/vmlinuz-}
        if compgen -G "/lib/modules/$ver/kernel/drivers/net/can/vcan.ko*" >/dev/null; then
            KERNEL=$image
        fi
    done < <(find /boot -maxdepth 1 -name 'vmlinuz-*' | sort -V)
fi
[[ -n $KERNEL && -r $KERNEL ]] || die "no readable /boot/vmlinuz-* whose modules have vcan.ko"

# --- results folder and the script the guest runs ------------------------------
if [[ -n ${VCAN_VM_RESULTS:-} ]]; then
    RES=$VCAN_VM_RESULTS
    mkdir -p -- "$RES"
    RES=$(cd -- "$RES" && pwd -P)
    rm -f -- "$RES"/{pytest.rc,pytest.log,junit.xml,guest_start_epoch,guest.failed}
else
    RES=$(mktemp -d /tmp/vcan_vm.XXXXXX)
fi

# Collect only the test files that use the vcan marker: in the emulated VM every
# imported module costs seconds. VCAN_VM_COLLECT=all collects the whole suite.
TEST_FILES=()
if [[ ${VCAN_VM_COLLECT:-marked} != all && -d $REPO/tests ]]; then
    while IFS= read -r f; do
        TEST_FILES+=("${f#"$REPO"/}")
    done < <(grep -rlE --include='test_*.py' --include='*_test.py' 'mark\.vcan\b' "$REPO/tests" | sort)
fi

# numba caches kernels per CPU model, and the emulated guest's differs from the
# host's: compiling there would take minutes per process. Build them here for a
# generic x86-64 target (kept in .venv between runs), in a cache folder the guest
# can write, as numba requires (the repo is read-only there): a copy in $RES.
GENERIC_CACHE=$REPO/.venv/numba-cache-generic
log "compiling numeric kernels for a generic CPU into $GENERIC_CACHE (fast once cached)"
(cd "$REPO" && NUMBA_CPU_NAME=generic NUMBA_CACHE_DIR=$GENERIC_CACHE "$PY" -m isp_hil.cli sim \
    --compare --duration 0.05 --quiet --json >/dev/null) || die "cannot compile the numeric kernels"
# ... and those the services call (the vessel's, the drives' and the INS's), by a short run.
(cd "$REPO" && NUMBA_CPU_NAME=generic NUMBA_CACHE_DIR=$GENERIC_CACHE "$PY" -m isp_hil.launcher \
    --duration 0.05 --json --run-dir "$RES/warm-up-run" >/dev/null 2>"$RES/warm-up-run.log") ||
    die "the warm-up run failed: see $RES/warm-up-run.log"
rm -rf -- "$RES/numba-cache"
cp -a -- "$GENERIC_CACHE" "$RES/numba-cache"

HOST_START_EPOCH=$(date +%s)
{
    printf '#!/bin/bash\n'
    printf 'RES=%q\nREPO=%q\nPY=%q\nHOST_START_EPOCH=%q\n' "$RES" "$REPO" "$PY" "$HOST_START_EPOCH"
    printf 'PYTEST_ARGS=('
    if ((${#TEST_FILES[@]})); then printf '%q ' "${TEST_FILES[@]}"; fi
    if (($#)); then printf '%q ' "$@"; fi
    printf ')\n'
    cat <<'GUEST'
set -u
export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
export PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
export NUMBA_CPU_NAME=generic NUMBA_CACHE_DIR=$RES/numba-cache # compiled on the host
glog() { printf '[vcan_vm guest +%ss] %s\n' "$(($(date +%s) - HOST_START_EPOCH))" "$*"; }
fail() { glog "ERROR: $*"; printf '%s\n' "$*" >"$RES/guest.failed"; exit 3; }
date +%s >"$RES/guest_start_epoch"
glog "booted: kernel $(uname -r), uptime $(cut -d' ' -f1 /proc/uptime) s"
ip link set lo up || fail "cannot bring lo up"
modprobe vcan || fail "modprobe vcan failed"
ip link add dev vcan0 type vcan || fail "cannot add vcan0"
ip link set vcan0 up || fail "cannot bring vcan0 up"
ip -o link
links=$(ls /sys/class/net | sort | tr '\n' ' ')
[ "$links" = "lo vcan0 " ] || fail "expected only lo and vcan0 in the VM, found: $links"
cd "$REPO" || fail "cannot cd to $REPO"
glog "tests start (guest uptime $(cut -d' ' -f1 /proc/uptime) s): $PY -m pytest -m vcan ${PYTEST_ARGS[*]}"
vmstat -S M 10 >"$RES/vmstat.log" 2>&1 &
"$PY" -m pytest -m vcan -v -ra -p no:cacheprovider --junitxml="$RES/junit.xml" \
    "${PYTEST_ARGS[@]}" 2>&1 | tee "$RES/pytest.log"
rc=${PIPESTATUS[0]}
echo "$rc" >"$RES/pytest.rc"
# A process the OOM killer ends leaves no word in its own log: the kernel's is kept.
dmesg | grep -iE 'out of memory|oom-kill|killed process' >"$RES/oom.log" || true
sync
glog "pytest exit code $rc (guest uptime $(cut -d' ' -f1 /proc/uptime) s)"
exit "$rc"
GUEST
} >"$RES/guest.sh"
chmod +x "$RES/guest.sh"

# --- boot ---------------------------------------------------------------------
VM_PID=    # the vng we started; setsid makes it the leader of its own process group
VM_REAPED= # set once waited for: then its PID may be reused, only its group is used
kill_vm() {
    [[ -n $VM_PID ]] || return 0
    local pid child sig alive kids=() queue=()
    [[ -n $VM_REAPED ]] || queue=("$VM_PID")
    # Every descendant of that vng (vng -> sh -> virtme-run -> qemu), by PID.
    while ((${#queue[@]})); do
        pid=${queue[0]}
        queue=("${queue[@]:1}")
        kids+=("$pid")
        while IFS= read -r child; do
            [[ -n $child ]] && queue+=("$child")
        done < <(ps -o pid= --ppid "$pid" 2>/dev/null | tr -d ' ' || true)
    done
    for sig in TERM KILL; do
        for pid in "${kids[@]}"; do kill -s "$sig" "$pid" 2>/dev/null || true; done
        # Also its process group, which holds only what it started (even if orphaned).
        kill -s "$sig" -- "-$VM_PID" 2>/dev/null || true
        for _ in 1 2 3 4 5; do
            # Still running (zombies, which wait reaps, do not count)?
            alive=$(ps -e -o pid=,pgid=,stat= | awk -v g="$VM_PID" -v k=" ${kids[*]} " \
                '$3 !~ /^Z/ && ($2 == g || index(k, " " $1 " ")) { n++ } END { print n + 0 }')
            ((alive)) || break 2
            sleep 1
        done
        if [[ $sig == TERM ]]; then log "VM did not stop on SIGTERM: sending SIGKILL"; fi
    done
    [[ -n $VM_REAPED ]] || wait "$VM_PID" 2>/dev/null || true
    VM_PID=
}
trap kill_vm EXIT
trap 'log "interrupted"; exit 130' INT
trap 'log "terminated"; exit 143' TERM

VNG_ARGS=(
    --run "$KERNEL" --disable-kvm --force-9p
    --memory "$MEMORY" --cpus "$CPUS"
    --cwd "$REPO" --rwdir "$RES"
    --exec "bash $(printf '%q' "$RES/guest.sh")"
)
log "repo $REPO, python $PY, results $RES"
log "boot start: $VNG ${VNG_ARGS[*]} (timeout ${TIMEOUT} s)"
# The VM's output goes through a pipe and cat: QEMU reopens /proc/self/fd/1 and 2
# (with O_TRUNC, at its own offset, on a regular file that clobbers the log) and
# sets O_NONBLOCK on them, which must not reach our own stdout and stderr.
exec {VM_OUT}> >(exec cat)
CAT_PID=$!
# setsid: own session and process group, no controlling terminal. stdin from
# /dev/null: QEMU's stdio chardev needs a valid fd 0 (CI runs with it closed).
setsid "$VNG" "${VNG_ARGS[@]}" </dev/null >&"$VM_OUT" 2>&1 &
VM_PID=$!
exec {VM_OUT}>&-

timed_out=0
next_beat=60
vng_rc=0
while kill -0 "$VM_PID" 2>/dev/null; do
    elapsed=$((SECONDS - START))
    if ((elapsed >= TIMEOUT)); then
        log "TIMEOUT after ${elapsed} s: stopping the VM"
        timed_out=1
        break
    fi
    if ((elapsed >= next_beat)); then
        log "VM still running (${elapsed} s of ${TIMEOUT} s)"
        next_beat=$((next_beat + 60))
    fi
    sleep 1
done
if ((!timed_out)); then
    wait "$VM_PID" || vng_rc=$?
    VM_REAPED=1
fi
kill_vm # no-op unless something it started is still there
wait "$CAT_PID" 2>/dev/null || true # all VM output is out before the verdict
END_EPOCH=$(date +%s)

# --- verdict ------------------------------------------------------------------
total=$((END_EPOCH - HOST_START_EPOCH))
timing="total ${total} s"
if [[ -s $RES/guest_start_epoch ]]; then
    boot=$(($(<"$RES/guest_start_epoch") - HOST_START_EPOCH))
    timing="boot ${boot} s, tests+shutdown $((END_EPOCH - HOST_START_EPOCH - boot)) s, $timing"
fi

if ((timed_out)); then
    log "FAIL: timed out after ${TIMEOUT} s ($timing); results in $RES"
    exit 124
fi
if [[ ! -s $RES/guest_start_epoch ]]; then
    log "FAIL: the VM did not boot or never ran the guest script (vng exit $vng_rc, $timing); see the VM output above"
    exit 3
fi
if [[ -s $RES/guest.failed ]]; then
    log "FAIL: VM setup failed: $(<"$RES/guest.failed") ($timing)"
    exit 3
fi
if [[ ! -s $RES/pytest.rc ]]; then
    log "FAIL: pytest did not run to completion in the VM (vng exit $vng_rc, $timing); see the VM output above"
    exit 3
fi
rc=$(<"$RES/pytest.rc")
[[ $rc =~ ^[0-9]+$ ]] || die "bad exit code '$rc' in $RES/pytest.rc"

if ((rc == 5)); then
    log "FAIL: no test ran in the VM (pytest exit 5) ($timing)"
    exit 5
fi
if ((rc == 0)) && [[ -s $RES/junit.xml ]]; then
    counts=$("$PY" - "$RES/junit.xml" <<'PY'
import sys
import xml.etree.ElementTree as ET

root = ET.parse(sys.argv[1]).getroot()
suites = [root] if root.tag == "testsuite" else root.findall("testsuite")
n = {k: sum(int(s.get(k, 0)) for s in suites) for k in ("tests", "failures", "errors", "skipped")}
print(n["tests"] - n["failures"] - n["errors"] - n["skipped"], n["skipped"])
PY
    )
    read -r passed skipped <<<"$counts"
    if ((passed == 0)); then
        log "FAIL: no vcan test passed in the VM ($skipped skipped: is vcan0 really there?) ($timing)"
        exit 6
    fi
    log "PASS: $passed vcan test(s) passed, $skipped skipped in the VM ($timing); results in $RES"
else
    log "pytest exit code $rc in the VM ($timing); results in $RES"
fi
exit "$rc"
