#!/usr/bin/env bash
# Runs as root inside the VM (tests/test_vm_socketcan.py boots it), on a kernel with SocketCAN,
# from the repository root, with the project's venv first on PATH (`python`, `hilcan`).
#
# Each check is one `step NAME COMMAND...` line at the bottom: it prints "=== step NAME", the
# command's output, then "=== ok NAME (S s)" or "=== FAIL NAME (exit N, S s)"; the script goes
# on after a failure and exits 1 if any step failed. The host test makes one pytest result per
# step NAME it finds below, so a new check is one new `step` line (and a function if it needs
# more than one command). Lines "metric NAME=VALUE" are collected and printed by the host.
set -uo pipefail

here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)
probe=(python "$here/can_probe.py")
failed=()

step() {
    local name=$1 start status
    shift
    echo "=== step $name"
    start=$(date +%s.%N)
    "$@"
    status=$?
    local took
    took=$(awk -v a="$start" -v b="$(date +%s.%N)" 'BEGIN { printf "%.2f", b - a }')
    if [ $status -eq 0 ]; then
        echo "=== ok $name ($took s)"
    else
        echo "=== FAIL $name (exit $status, $took s)"
        failed+=("$name")
    fi
}

expect_fail() { # STATUS PATTERN COMMAND...: the command exits STATUS and prints PATTERN
    local want=$1 pattern=$2 out status
    shift 2
    out=$("$@" 2>&1)
    status=$?
    echo "$out"
    [ $status -eq "$want" ] || { echo "expected exit $want, got $status"; return 1; }
    grep -q -- "$pattern" <<<"$out" || { echo "expected output matching: $pattern"; return 1; }
}

setup_is_idempotent() {
    "$repo/vcan_setup/setup_vcan.sh" vcan0 && "$repo/vcan_setup/setup_vcan.sh" -q 1000 vcan0 vcan1
}

check_reports_problems() { # one Python process: each `hilcan` start costs seconds here
    ip link add dev vcan2 type vcan || return 1 # a new interface is down
    python - <<'EOF'
from vcan_setup.check import check

cases = {"vcan9": "vcan9 does not exist", "vcan2": "vcan2: down", "lo": "lo is not a CAN"}
failed = 0
for name, expected in cases.items():
    report = check(name)
    print(report.text())
    if report.usable or expected not in report.text():
        print(f"expected {name} NOT usable, saying {expected!r}")
        failed += 1
raise SystemExit(failed)
EOF
    local status=$?
    ip link del vcan2
    return $status
}

setup_needs_root() {
    ip link del vcan1
    expect_fail 5 "needs root" setpriv --reuid=65534 --regid=65534 --clear-groups \
        "$repo/vcan_setup/setup_vcan.sh" vcan1
}

echo "kernel $(uname -r); python $(command -v python); $(python -c 'import can; print("python-can", can.__version__)')"
step modprobe-vcan modprobe vcan
step setup-vcan "$repo/vcan_setup/setup_vcan.sh" vcan0
step setup-is-idempotent setup_is_idempotent
step setup-needs-root setup_needs_root
step vcan-check hilcan vcan check vcan0
step vcan-check-reports-problems check_reports_problems
step exchange-1000-frames "${probe[@]}" exchange vcan0 --frames 1000
step burst-10000-frames "${probe[@]}" exchange vcan0 --frames 10000
step roundtrip "${probe[@]}" roundtrip vcan0 --count 200
step candump-sees-python-can "${probe[@]}" candump vcan0
step python-can-sees-cansend "${probe[@]}" cansend vcan0

if [ ${#failed[@]} -gt 0 ]; then
    echo "failed steps: ${failed[*]}"
    exit 1
fi
echo "all steps passed"
