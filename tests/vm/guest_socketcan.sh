#!/usr/bin/env bash
# Runs as root inside the VM (tests/test_vm_socketcan.py boots it), on a kernel with SocketCAN,
# from the repository root, with the project's venv first on PATH (`python`, `hilcan`).
#
# Each check is one `step NAME COMMAND...` line at the bottom: it prints "=== step NAME", the
# command's output, then "=== ok NAME (S s)" or "=== FAIL NAME (exit N, S s)"; the script goes
# on after a failure and exits 1 if any step failed. The host test makes one pytest result per
# step NAME it finds below, so a new check is one new `step` line (and a function if it needs
# more than one command). Lines "metric NAME=VALUE" are collected and printed by the host.
# HILCAN_VM_STEPS="NAME ..." runs only the steps named (the others neither run nor report):
# for developing one step, with the steps it needs (modprobe-vcan setup-vcan ...).
set -uo pipefail

here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)
probe=(python "$here/can_probe.py")
failed=()
only=" ${HILCAN_VM_STEPS:-} "

step() {
    local name=$1 start status
    shift
    [ -z "${HILCAN_VM_STEPS:-}" ] || [[ $only == *" $name "* ]] || return 0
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

checks=(python "$here/guest_checks.py")

cosim_pulsed() { # hilcan run: bridge and controller as two processes on vcan0, candump and
    # hilcan record listening
    cd /tmp || return 1
    local dump rec i status
    hilcan record --interface socketcan --channel vcan0 -o /tmp/rec.mcap >/tmp/rec.out &
    rec=$!
    for i in $(seq 600); do grep -q recording /tmp/rec.out && break; sleep 0.2; done
    candump -L vcan0 >/tmp/candump.log &
    dump=$!
    hilcan run --interface socketcan --channel vcan0 --scenario pulsed --duration 8 \
        --no-progress --out /tmp/pulsed.mcap
    status=$?
    sleep 0.5
    kill "$dump"
    kill -TERM "$rec" && wait "$rec" || { echo "hilcan record did not stop cleanly"; return 1; }
    [ $status -eq 0 ] || return $status
    "${checks[@]}" pulsed /tmp/pulsed.mcap /tmp/candump.log &&
        "${checks[@]}" record /tmp/pulsed.mcap /tmp/rec.mcap
}

controller_alone_canplayer() { # the machine side of the candump log, played by canplayer
    cd /tmp || return 1
    local ctl i
    grep -E ' (0CFF1021|0CFF1121|18FF2122)#' /tmp/candump.log >/tmp/machine.log
    hilcan-controller --scenario pulsed --duration 8 --sensor-timeout 0.3 --idle-exit 3 \
        --interface socketcan --channel vcan0 --trace /tmp/ctl2.mcap --ready >/tmp/ctl2.out &
    ctl=$!
    for i in $(seq 600); do grep -q ready /tmp/ctl2.out && break; sleep 0.2; done
    canplayer -I /tmp/machine.log || { kill "$ctl"; return 1; }
    wait "$ctl" || return 1
    "${checks[@]}" controller-canplayer /tmp/pulsed.mcap /tmp/ctl2.mcap
}

cosim_arm() { # the two-link arm (issue 13): bridge and controller as two processes on vcan0,
    # each reading the scenario itself with the launcher's --duration and --rate
    cd /tmp || return 1
    hilcan run --interface socketcan --channel vcan0 --scenario arm_circle --duration 2 \
        --no-progress --out /tmp/arm.mcap || return 1
    "${checks[@]}" arm /tmp/arm.mcap
}

cosim_kill_controller() { # SIGKILL of the controller process at 1 s: the valve goes neutral
    cd /tmp || return 1
    sed 's/^duration_s = .*/duration_s = 3.0/' "$repo/hilcan/scenarios/pulsed.toml" >/tmp/kill.toml
    printf '\n[faults]\nkill_controller_at_s = 1.0\n' >>/tmp/kill.toml
    hilcan run --interface socketcan --channel vcan0 --scenario /tmp/kill.toml --no-progress \
        --lockstep-wait 0.3 --out /tmp/kill.mcap || return 1
    "${checks[@]}" kill /tmp/kill.mcap
}

bridge_alone_cansend() { # the machine alone, realtime; cansend: a bad CRC, then a valid but stale command
    cd /tmp || return 1
    local frames bad good bridge status
    frames=$("${checks[@]}" frames) || return 1
    read -r bad good <<<"$frames"
    hilcan bridge --interface socketcan --channel vcan0 --mode realtime --duration 6 \
        --trace /tmp/alone.mcap --progress none &
    bridge=$!
    timeout 120 candump -n 1 vcan0,0CFF1021:1FFFFFFF >/dev/null || { kill "$bridge"; return 1; }
    sleep 0.5
    cansend vcan0 "$bad" && sleep 0.3 && cansend vcan0 "$good"
    wait "$bridge"
    status=$?
    [ $status -eq 0 ] || return $status
    "${checks[@]}" alone /tmp/alone.mcap
}

controller_alone_replay() { # hilcan-controller against a recorded machine from another process tree
    cd /tmp || return 1
    local ctl i
    hilcan-controller --scenario pulsed --duration 8 --max-cycles 2400 --sensor-timeout 1 \
        --interface socketcan \
        --channel vcan0 --trace /tmp/ctl.mcap --ready >/tmp/ctl.out &
    ctl=$!
    for i in $(seq 240); do grep -q ready /tmp/ctl.out && break; sleep 0.5; done
    grep -q ready /tmp/ctl.out || { kill "$ctl"; echo "controller never ready"; return 1; }
    hilcan replay /tmp/pulsed.mcap --side bridge --lockstep --interface socketcan \
        --channel vcan0 || { kill "$ctl"; return 1; }
    wait "$ctl" || return 1
    "${checks[@]}" controller-alone /tmp/pulsed.mcap /tmp/ctl.mcap
}

# ---- the raw SocketCAN hot path (can_bridge/rawcan.py), which every socketcan step above and
# below goes through; HILCAN_RAW_SOCKETCAN=0 gives python-can's own bus ----------------------
cosim_raw_lockstep() { # the pulsed scenario in lockstep through the raw bus (the default: the
    # launcher says so) and through python-can's: the same run to the bit
    cd /tmp || return 1
    local out
    out=$(hilcan run -v --interface socketcan --channel vcan0 --scenario pulsed --duration 1.5 \
        --no-progress --out /tmp/raw_lockstep.mcap 2>&1) || { echo "$out"; return 1; }
    grep "opened CAN bus" <<<"$out"
    grep -q "vcan0 (raw socket on the hot path)" <<<"$out" || {
        echo "$out"; echo "hilcan run did not open the raw bus"; return 1
    }
    echo "raw bus: $(grep 'wall time' <<<"$out")"
    out=$(HILCAN_RAW_SOCKETCAN=0 hilcan run -v --interface socketcan --channel vcan0 \
        --scenario pulsed --duration 1.5 --no-progress --out /tmp/pycan_lockstep.mcap 2>&1) ||
        { echo "$out"; return 1; }
    grep "opened CAN bus" <<<"$out"
    echo "python-can's bus: $(grep 'wall time' <<<"$out")"
    "${checks[@]}" same-run /tmp/raw_lockstep.mcap /tmp/pycan_lockstep.mcap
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
# realtime pacing (can_bridge.pacedbus) against the wire model, and the floor of this host
step paced-vcan python "$here/pace_probe.py" vcan0 --bitrate 20000 --bitrate 10000
step cosim-pulsed-two-processes cosim_pulsed
step cosim-arm-two-processes cosim_arm
step cosim-kill-controller cosim_kill_controller
step bridge-alone-cansend bridge_alone_cansend
step controller-alone-replay controller_alone_replay
step controller-alone-canplayer controller_alone_canplayer
step raw-socket-bus python "$here/rawcan_probe.py" which vcan0
step raw-socket-lockstep cosim_raw_lockstep
step raw-socket-ping-pong python "$here/rawcan_probe.py" pingpong vcan0 --count 2000

# ---- CAN FD: the payload arm on vcan0 at MTU 72 (one self-contained block) -------------------
cosim_payload_fd() { # payload_static_hold (short) as two processes on vcan0 made CAN FD (MTU
    # 72); candump beside them must show FD frames (`##`, bit-rate switch flag) of the DBC's
    # lengths, each passing its E2E Profile 4 check, one per cycle; vcan0 goes back to classic
    cd /tmp || return 1
    local dump status
    local -x PYTHONPATH=$repo # this checkout's code, not an installed copy's
    "$repo/vcan_setup/setup_vcan.sh" --fd vcan0 || return 1
    hilcan vcan check --fd vcan0 || { "$repo/vcan_setup/setup_vcan.sh" vcan0; return 1; }
    candump -L vcan0 >/tmp/fd_candump.log &
    dump=$!
    hilcan run --interface socketcan --channel vcan0 --scenario payload_static_hold \
        --duration 0.4 --no-progress --out /tmp/payload_fd.mcap
    status=$?
    sleep 0.5
    kill "$dump"
    "$repo/vcan_setup/setup_vcan.sh" vcan0 || return 1 # classic again (MTU 16)
    [ $status -eq 0 ] || return $status
    python - /tmp/payload_fd.mcap /tmp/fd_candump.log <<'EOF'
import json, re, sys
from pathlib import Path

import numpy as np

from can_bridge.protocol import load_protocol
from can_bridge.protocol.busload import FD_LENGTHS
from can_bridge.trace import TraceReader

# candump -L: "(time) vcan0 ID#DATA" (classic) or "(time) vcan0 ID##FDATA" (CAN FD, F = flags)
line_re = re.compile(r"^\(\S+\)\s+\S+\s+([0-9A-Fa-f]+)(##?)([0-9A-Fa-f]*)\s*$")
proto = load_protocol("payload_arm")
bridge = json.loads(TraceReader(sys.argv[1]).metadata()["bridge_summary"]["json"])
cycles = bridge["cycles"]
seen, fd, brs, bad, lengths, force = {}, 0, 0, 0, set(), []
for line in Path(sys.argv[2]).read_text().splitlines():
    m = line_re.match(line)
    if not m:
        continue
    hexdata = m.group(3)
    if m.group(2) == "##":
        fd += 1
        brs += int(hexdata[0], 16) & 1
        hexdata = hexdata[1:]
    data = bytes.fromhex(hexdata)
    lengths.add(len(data))
    result = proto.decode(int(m.group(1), 16), data)
    if not result.ok:
        bad += 1
        print(f"  {line}: {result.status} {result.detail}")
        continue
    seen[result.message] = seen.get(result.message, 0) + 1
    if result.message == "WristWrench":
        force.append([result.signals[f"Force{a}"] for a in "XYZ"])
total = sum(seen.values()) + bad
print(f"candump: {total} frames, {fd} CAN FD (##), {brs} with BRS, lengths {sorted(lengths)}; {seen}")
print(f"metric payload_fd_cycles={cycles}")
print(f"metric payload_fd_frames={fd}")
problems = []
if not (total and fd == total and brs == total):
    problems.append("every frame CAN FD with bit-rate switch")
if not lengths <= set(FD_LENGTHS):
    problems.append(f"lengths {sorted(lengths)} are FD DLC lengths")
if bad:
    problems.append(f"{bad} frames failed their check")
if not all(m.e2e.number == 4 for m in proto.messages):
    problems.append("every payload_arm message has E2E Profile 4")
for name in ("ArmJoints", "WristWrench", "TorqueCommand"):
    if seen.get(name, 0) != cycles:
        problems.append(f"{name} once per cycle ({seen.get(name, 0)} of {cycles})")
if bridge["commands_accepted"] != cycles or cycles < 150:
    problems.append(f"lockstep: {bridge['commands_accepted']} commands for {cycles} cycles")
weight = 16.0 * 9.81  # the scenario's payload mass times g: what the wrist sensor must read
mean = float(np.mean(np.linalg.norm(force, axis=1))) if force else 0.0
print(f"metric payload_fd_force_n={mean:.3f}")
if abs(mean - weight) > 1.0:
    problems.append(f"|f| mean {mean:.2f} N is not the payload's weight {weight:.2f} N")
for p in problems:
    print(f"FAILED: {p}")
raise SystemExit(1 if problems else 0)
EOF
}
step cosim-payload-fd cosim_payload_fd
# ---- end of the CAN FD block -------------------------------------------------------------------

if [ ${#failed[@]} -gt 0 ]; then
    echo "failed steps: ${failed[*]}"
    exit 1
fi
echo "all steps passed"
