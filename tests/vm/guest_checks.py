"""Checks the VM guest script runs on what hilcan did over the guest's real vcan0.

``python tests/vm/guest_checks.py VERB ...`` exits 0 when the check holds and prints
why not otherwise. The oracles are those of the host tests (tests/cosim_checks.py).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # tests/, for cosim_checks

from cosim_checks import pulse_ratio, safe_state_after_kill

from can_bridge.protocol import load_protocol
from can_bridge.trace import EVENTS_TOPIC, INTERNALS_TOPIC, TRUTH_TOPIC, TraceReader
from controller.design import steady_state_ratio

CANDUMP_LINE = re.compile(r"^\(\S+\)\s+(\S+)\s+([0-9A-Fa-f]+)#([0-9A-Fa-f]*)\s*$")


def check(condition: bool, what: str) -> None:
    print(("ok: " if condition else "FAILED: ") + what)
    if not condition:
        raise SystemExit(1)


def pulsed(trace_path: str, candump_path: str) -> None:
    """Two processes over vcan0: eq 12 within 3 %, no cycle lost, and candump saw the
    DBC's frames with valid payloads (E2E checked by our decoder)."""
    trace = TraceReader(trace_path)
    ratio, k_e, k_d = pulse_ratio(trace)
    expected = steady_state_ratio(k_e, k_d)
    check(abs(ratio / expected - 1) < 0.03, f"dl/dl0 = {ratio:.4f}, eq 12 gives {expected:.4f}")
    nodes = {d["node"] for _, _, d in trace.messages(["/can/frames"])}
    check(nodes == {"bridge", "controller"}, f"frames from both processes: {sorted(nodes)}")
    import json

    bridge = json.loads(trace.metadata()["bridge_summary"]["json"])
    controller = json.loads(trace.metadata()["controller_summary"]["json"])
    cycles = bridge["cycles"]
    check(
        bridge["commands_accepted"] == cycles and bridge["commands_late"] == 0,
        f"every one of {cycles} cycles answered in lockstep: {bridge['commands_accepted']}",
    )
    check(controller["lost_cycles"] == 0, f"controller lost no cycle: {controller['lost_cycles']}")
    check(not bridge["frames_dropped"], f"bridge dropped nothing: {bridge['frames_dropped']}")
    check(not controller["frames_dropped"], f"controller dropped none: {controller}")
    proto = load_protocol("stick_cylinder")
    seen: dict[str, int] = {}
    bad = 0
    for line in Path(candump_path).read_text().splitlines():
        m = CANDUMP_LINE.match(line)
        if not m:
            continue
        arb_id, data = int(m.group(2), 16), bytes.fromhex(m.group(3))
        result = proto.decode(arb_id, data)
        if result.ok:
            seen[result.message] = seen.get(result.message, 0) + 1
        else:
            bad += 1
            print(f"  candump frame {m.group(2)}#{m.group(3)}: {result.status} {result.detail}")
    print(f"candump: {seen}")
    check(bad == 0, f"every frame candump saw decodes and passes E2E ({bad} did not)")
    for name in ("StickSensors", "StickPressures", "ValveCommand"):
        check(seen.get(name, 0) == cycles, f"candump saw {name} once per cycle ({cycles})")
    check(seen.get("ValveStatus", 0) > 0 and seen.get("ControllerStatus", 0) > 0, "status frames")


def arm(trace_path: str) -> None:
    """The two-link arm (arm_circle) as two processes over vcan0: every cycle answered in
    lockstep, nothing lost or dropped, the law run on every sensor set, no safe state."""
    import json

    trace = TraceReader(trace_path)
    nodes = {d["node"] for _, _, d in trace.messages(["/can/frames"])}
    check(nodes == {"bridge", "controller"}, f"frames from both processes: {sorted(nodes)}")
    meta = trace.metadata()
    check(
        meta["scenario"].get("run.plant") == "two_link_arm",
        "the scenario ran the two-link arm",
    )
    bridge = json.loads(meta["bridge_summary"]["json"])
    controller = json.loads(meta["controller_summary"]["json"])
    cycles = bridge["cycles"]
    check(cycles > 0, f"the bridge ran {cycles} cycles")
    check(
        bridge["commands_accepted"] == cycles and bridge["commands_late"] == 0,
        f"every one of {cycles} cycles answered in lockstep: {bridge['commands_accepted']}",
    )
    check(bridge["safe_state_entries"] == 0, f"no safe state: {bridge['safe_state_entries']}")
    check(controller["lost_cycles"] == 0, f"controller lost no cycle: {controller['lost_cycles']}")
    check(not bridge["frames_dropped"], f"bridge dropped nothing: {bridge['frames_dropped']}")
    check(not controller["frames_dropped"], f"controller dropped none: {controller}")
    internals = sum(1 for _ in trace.messages([INTERNALS_TOPIC]))
    check(internals == cycles, f"the law ran on every sensor set: {internals} of {cycles}")


def kill(trace_path: str) -> None:
    """The controller SIGKILLed at 1 s: spools neutral within 50 ms of plant time."""
    trace = TraceReader(trace_path)
    delay = safe_state_after_kill(trace, 1.0, 0.05)
    check(True, f"safe state {delay * 1e3:.1f} ms after the last command")
    t, _ = trace.series(TRUTH_TOPIC, "extension_m")
    check(t[-1] > 2.9, f"the bridge ran on to the end ({t[-1]:.3f} s)")


def frames() -> None:
    """Print two ValveCommand frames for cansend: one with a bad CRC, one valid (2.0 V)."""
    proto = load_protocol("stick_cylinder")
    values = {"Mode": "ACTIVE", "CycleEcho": 0, "SpoolCommand": 2.0}
    arb, data = proto.sender("ValveCommand").encode(values)
    bad = bytes([data[0] ^ 0x5A]) + data[1:]
    arb, good = proto.sender("ValveCommand").encode(values)
    print(f"{arb:08X}#{bad.hex().upper()} {arb:08X}#{good.hex().upper()}")


def alone(trace_path: str) -> None:
    """The bridge alone in realtime, cansend a bad-CRC then a valid command echoing cycle 0:
    the bad one is dropped and counted; the valid one is decoded but answers a cycle older
    than the newest sensor set, so the valve ECU drops it as stale and never moves the spool
    (a command computed from old data is never applied)."""
    import json

    trace = TraceReader(trace_path)
    events = [d for _, _, d in trace.messages([EVENTS_TOPIC])]
    for e in events:
        if e["kind"] not in ("deadline_miss", "cycles_skipped"):
            print(f"  event {e['kind']}: {e['detail']}")
    drops = [e for e in events if e["kind"] == "frame_dropped"]
    check(any(e["detail"]["reason"] == "wrong_crc" for e in drops), "bad CRC dropped, counted")
    _t_cmd, u = trace.series("/can/decoded/ValveCommand", "SpoolCommand")
    check(len(u) == 1 and abs(u[0] - 2.0) < 1e-9, f"one valid command of 2.0 V decoded: {u}")
    summary = json.loads(trace.metadata()["bridge_summary"]["json"])
    check(summary["stale_commands"] == 1, f"and dropped as stale: {summary['stale_commands']}")
    states = [e["detail"]["state"] for e in events if e["kind"] == "valve_state"]
    check("DEVICE_ACTIVE" not in states, f"the valve never applied it: states {states}")
    _t, spool = trace.series(TRUTH_TOPIC, "spool_position")
    check(float(np.max(np.abs(spool))) < 0.02, f"the spool stayed neutral ({np.max(spool):.4f})")


def controller_alone(original: str, replayed: str) -> None:
    """hilcan-controller against the bridge side of a recorded run played back by
    another process tree: the same commands as in the original run."""
    a = TraceReader(original)
    b = TraceReader(replayed)
    _, u_a = a.series(INTERNALS_TOPIC, "u_v")
    _, u_b = b.series(INTERNALS_TOPIC, "u_v")
    check(len(u_b) == len(u_a), f"the controller ran {len(u_b)} of {len(u_a)} cycles")
    check(bool(np.array_equal(u_a, u_b)), "and computed the same commands, to the bit")
    faults = [d for _, _, d in b.messages([EVENTS_TOPIC]) if d["kind"] == "controller_fault"]
    check(not faults, f"no controller fault: {faults}")


def record(run_path: str, rec_path: str) -> None:
    """hilcan record listened passively and decoded what the bridge sent."""
    run, rec = TraceReader(run_path), TraceReader(rec_path)
    check(bool(rec.metadata().get("record_summary")), "the recording closed cleanly on SIGTERM")
    nodes = {(d["node"], d["direction"]) for _, _, d in rec.messages(["/can/frames"])}
    check(nodes == {("recorder", "rx")}, f"it only listened: {nodes}")
    for message, signal in (("StickSensors", "Extension"), ("StickPressures", "PressureA")):
        _, sent = run.series(f"/can/decoded/{message}", signal)
        _, heard = rec.series(f"/can/decoded/{message}", signal)
        check(
            bool(np.array_equal(heard, sent)), f"recorded {message}.{signal} = sent ({len(sent)})"
        )


def controller_canplayer(original: str, replayed: str) -> None:
    """hilcan-controller against a candump log of the machine side played by canplayer:
    locks on, commands as in the original run, falls to neutral with a fault at the end."""
    a, b = TraceReader(original), TraceReader(replayed)
    _, u_a = a.series(INTERNALS_TOPIC, "u_v")
    _, u_b = b.series(INTERNALS_TOPIC, "u_v")
    check(len(u_b) == len(u_a), f"the controller ran {len(u_b)} of {len(u_a)} cycles")
    check(bool(np.array_equal(u_a, u_b)), "and computed the same commands, to the bit")
    # canplayer keeps the log's timing, and a lockstep log may hold pauses longer than
    # the sensor timeout (the bridge waiting for a slow controller): faults inside the
    # run are the machine's; the last one must be the silence after the last set.
    faults = [
        d["detail"] for _, _, d in b.messages([EVENTS_TOPIC]) if d["kind"] == "controller_fault"
    ]
    last = faults[-1] if faults else {}
    check(
        last.get("reason") == "SENSOR_TIMEOUT" and last.get("tick") == len(u_b) - 1,
        f"a fault once the machine went silent after the last cycle: {faults}",
    )
    import json

    summary = json.loads(b.metadata()["controller_summary"]["json"])
    check(summary["neutral_commands"] > 0, f"neutral commands after: {summary['neutral_commands']}")


def same_run(raw_path: str, pycan_path: str) -> None:
    """The same lockstep run through the raw SocketCAN bus and through python-can's: every
    cycle answered in both, and the plant, the law and the decoded frames equal to the bit."""
    import json

    raw, pycan = TraceReader(raw_path), TraceReader(pycan_path)
    for name, trace in (("raw", raw), ("python-can", pycan)):
        bridge = json.loads(trace.metadata()["bridge_summary"]["json"])
        cycles = bridge["cycles"]
        check(
            bridge["commands_accepted"] == cycles > 0 and bridge["commands_late"] == 0,
            f"{name}: every one of {cycles} cycles answered in lockstep",
        )
    for topic, field in (
        (TRUTH_TOPIC, "extension_m"),
        (TRUTH_TOPIC, "spool_position"),
        (INTERNALS_TOPIC, "u_v"),
        ("/can/decoded/StickSensors", "Extension"),
        ("/can/decoded/ValveCommand", "SpoolCommand"),
    ):
        t_a, a = raw.series(topic, field)
        t_b, b = pycan.series(topic, field)
        check(
            len(a) > 0 and bool(np.array_equal(a, b)) and bool(np.array_equal(t_a, t_b)),
            f"{topic} {field}: {len(a)} values, raw = python-can to the bit",
        )


VERBS = {
    "pulsed": pulsed,
    "kill": kill,
    "arm": arm,
    "frames": frames,
    "alone": alone,
    "controller-alone": controller_alone,
    "record": record,
    "controller-canplayer": controller_canplayer,
    "same-run": same_run,
}

if __name__ == "__main__":
    VERBS[sys.argv[1]](*sys.argv[2:])
