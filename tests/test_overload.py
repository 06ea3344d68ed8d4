"""The overload policy, checked on the decoded trace of realtime runs that cannot hold
their rate: the valve never applies a command that answers an older cycle than the
newest sensor set the bridge sent before applying it, each applied command arrived
within one period of that set, sustained overload is the safe state, and the summary
names the rate the machine could hold. One process (virtual bus) and two processes
(udp_multicast inside a private network namespace)."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import can
import pytest

from can_bridge.bus import BusConfig
from can_bridge.node import VALVE_TOPIC
from can_bridge.protocol import load_protocol
from can_bridge.protocol.frames import to_can_message
from can_bridge.runner import run_bridge
from can_bridge.trace import FRAMES_TOPIC, TraceReader
from controller.app import make_app
from controller.node import ControllerNode
from hilcan import launcher
from hilcan.scenario import load_scenario, with_overrides
from hilcan.summary import latency_breakdown

OVERLOAD_HZ = 5000.0
COULD_HOLD = re.compile(
    r"cannot hold (\d+) Hz here: cycle cost p99 (\d+) µs .*could hold about ([\d.]+) Hz"
)


@dataclass
class Applied:
    t_ns: int  # when the valve applied it (bridge trace time)
    cycle: int  # the cycle it answered (the bridge's tick)


def check_trace(path: Path) -> dict[str, int]:
    """Assert the overload invariants on the decoded trace; return what was counted."""
    reader = TraceReader(path)
    meta = reader.metadata()
    dt_s = float(meta["bridge"]["dt_s"])
    dt_ns = round(dt_s * 1e9)
    protocol = load_protocol(meta["scenario"].get("run.plant", "stick_cylinder"))
    bridge = json.loads(meta["bridge_summary"]["json"])
    timeout_s = float(meta["scenario"].get("bridge.command_timeout_s", 0.05))
    timeout_ticks = max(1, math.ceil(timeout_s / dt_s - 1e-9))  # the valve's, in whole ticks

    # the bridge's own frames, in its trace time, decoded with the DBC
    sent: list[tuple[int, int]] = []  # (t, Cycle) of each sensor frame the bridge sent
    commands: list[tuple[int, int]] = []  # (t, CycleEcho) of each valid command it read
    for _, t, m in reader.messages([FRAMES_TOPIC]):
        if m["node"] != "bridge":
            continue
        result = protocol.decode(m["id"], bytes(m["data"]))
        if not result.ok:
            continue
        if m["direction"] == "tx" and "Cycle" in result.signals:
            sent.append((t, int(result.signals["Cycle"])))
        elif m["direction"] == "rx" and "CycleEcho" in result.signals:
            commands.append((t, int(result.signals["CycleEcho"])))
    valve = [(t, d) for _, t, d in reader.messages([VALVE_TOPIC])]
    assert sent, "no sensor frames sent by the bridge in the trace"
    assert valve, "no valve records in the trace"
    applied = [Applied(t, d["applied_cycle"]) for t, d in valve if d["applied_cycle"] >= 0]

    stale_read = 0
    for t_cmd, echo in commands:  # commands that did not answer the newest set sent
        newest = [c for t, c in sent if t <= t_cmd]
        if newest and newest[-1] != echo:
            stale_read += 1
    for a in applied:
        before = [(t, c) for t, c in sent if t <= a.t_ns]
        # the newest sensor set sent before the command was applied is the one it answers
        assert before[-1][1] == a.cycle % 256, (a, before[-3:])
        t_sent = min(t for t, c in before if c == a.cycle % 256 and t >= before[-1][0] - dt_ns)
        answers = [t for t, e in commands if e == a.cycle % 256 and t_sent <= t <= a.t_ns]
        assert answers, f"applied {a} with no command frame answering it"
        latency_ns = answers[0] - t_sent
        assert 0 < latency_ns <= dt_ns, (a, latency_ns, dt_ns)  # within one period

    # sustained overload: no current command for the timeout is the safe state (or the
    # valve never left NOT_READY: neutral), however many stale commands keep arriving
    last_applied: int | None = None
    for _, d in valve:
        if d["applied_cycle"] >= 0:
            last_applied = d["applied_cycle"]
            assert d["state"] == "DEVICE_ACTIVE", d
        elif last_applied is None:
            assert d["state"] == "NOT_READY", d
        elif d["cycle"] - last_applied >= timeout_ticks:
            assert d["state"] == "FAULT_DISABLED", (d, last_applied)
    assert bridge["commands_accepted"] == len(applied)
    return {"applied": len(applied), "stale_read": stale_read, "valve_records": len(valve)}


def realtime(rate_hz: float, duration_s: float = 1.5) -> object:
    return with_overrides(
        load_scenario("pulsed"), mode="realtime", duration_s=duration_s, rate_hz=rate_hz
    )


def embedded_run(scenario: object, out: Path) -> list[str]:
    result = launcher.run(
        scenario, BusConfig(interface="virtual"), out, show_progress=False, say=lambda *a: None
    )
    return launcher.summary_lines(result)


def could_hold(lines: list[str], rate_hz: float) -> float:
    text = "\n".join(lines)
    found = COULD_HOLD.search(text)
    assert found, text
    assert int(found.group(1)) == round(rate_hz)
    assert int(found.group(2)) > 1e6 / rate_hz  # a cost that does not fit the period
    return float(found.group(3))


def test_overloaded_embedded_run_applies_no_stale_command(tmp_path: Path) -> None:
    out = tmp_path / "over.mcap"
    lines = embedded_run(realtime(OVERLOAD_HZ), out)
    counts = check_trace(out)
    bridge = json.loads(TraceReader(out).metadata()["bridge_summary"]["json"])
    # commands did arrive, answering sets already overtaken: the old valve applied them
    assert counts["stale_read"] > 0, counts
    assert bridge["stale_commands"] > 0, bridge
    assert bridge["cycles_skipped"] > 0  # the bridge skipped cycles rather than run them late
    controller = json.loads(TraceReader(out).metadata()["controller_summary"]["json"])
    assert controller["sets_skipped"] > 0  # ... and the controller acted on the newest set
    # a node that never queues: the lateness of the cycles run stays bounded (a backlog
    # grows it to the run's length)
    assert bridge["lateness_p50_s"] < 0.1
    hold_hz = could_hold(lines, OVERLOAD_HZ)
    assert 0 < hold_hz < OVERLOAD_HZ

    # at the rate it says it could hold, commands are applied, under the same invariants
    rate = min(max(hold_hz, 50.0), 1000.0)
    out2 = tmp_path / "held.mcap"
    embedded_run(realtime(rate, 1.0), out2)
    applied = check_trace(out2)["applied"]
    assert applied > 0

    # the per-cycle timeline: every applied command is joined with the controller cycle
    # that answered it, and each segment of its latency runs forward in time
    breakdown = latency_breakdown(TraceReader(out2))
    assert breakdown["total"]["n"] == applied
    assert all(v["p50_us"] >= 0 for v in breakdown.values()), breakdown
    assert breakdown["total"]["p99_us"] < 1e6 / rate
    info = subprocess.run(
        [sys.executable, "-m", "hilcan", "trace", "info", str(out2)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert f"command latency, {applied} applied commands" in info.stdout, info.stdout
    assert "controller decode + law" in info.stdout


def test_overloaded_two_process_run_applies_no_stale_command(tmp_path: Path) -> None:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.fail("unshare and ip (util-linux, iproute2) are needed; .ci/run installs them")
    out = tmp_path / "over2.mcap"
    script = (
        "ip link set lo up multicast on && ip route add 224.0.0.0/4 dev lo && "
        f'exec "{sys.executable}" -m hilcan run --interface udp_multicast --no-progress '
        f"--mode realtime --rate {OVERLOAD_HZ:g} --duration 1.5 --out {out}"
    )
    proc = subprocess.run(
        ["unshare", "-rn", "sh", "-c", script],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "udp_multicast" in proc.stdout
    nodes = {m["node"] for _, _, m in TraceReader(out).messages([FRAMES_TOPIC])}
    assert nodes == {"bridge", "controller"}
    counts = check_trace(out)
    bridge = json.loads(TraceReader(out).metadata()["bridge_summary"]["json"])
    assert counts["stale_read"] > 0, counts
    assert bridge["stale_commands"] > 0, bridge
    assert 0 < could_hold(proc.stdout.splitlines(), OVERLOAD_HZ) < OVERLOAD_HZ


def test_stale_commands_that_keep_arriving_end_in_the_safe_state(tmp_path: Path) -> None:
    """A controller that answers each sensor set with a valid command echoing an older
    cycle (as a node that fell behind and queued would): the valve takes none of them,
    and the timeout puts it in its safe state however many keep arriving."""
    scenario = realtime(200.0, 1.0)
    proto = load_protocol("stick_cylinder")
    channel = f"stale-{os.getpid()}"
    bridge_bus = can.Bus(interface="virtual", channel=channel)
    ctl_bus = can.Bus(interface="virtual", channel=channel)
    sensors = proto.message("StickSensors").arbitration_id
    current_for = 40  # sets answered in time, then every answer is two cycles old
    done = threading.Event()

    def stale_controller() -> None:
        sender = proto.sender("ValveCommand")
        seen = 0
        while not done.is_set():
            msg = ctl_bus.recv(timeout=0.05)
            if msg is None or msg.arbitration_id != sensors:
                continue
            cycle = int(proto.decode(msg.arbitration_id, bytes(msg.data)).signals["Cycle"])
            seen += 1
            echo = cycle if seen <= current_for else (cycle - 2) % 256
            arb, data = sender.encode({"Mode": "ACTIVE", "CycleEcho": echo, "SpoolCommand": 1.0})
            ctl_bus.send(to_can_message(arb, data))

    thread = threading.Thread(target=stale_controller, daemon=True)
    thread.start()
    out = tmp_path / "stale.mcap"
    try:
        stats = run_bridge(scenario, bridge_bus, out)
    finally:
        done.set()
        thread.join(5)
        bridge_bus.shutdown()
        ctl_bus.shutdown()
    valve = [d for _, _, d in TraceReader(out).messages([VALVE_TOPIC])]
    # one sensor set per cycle run: the answers to the sets from record `current_for` on
    # are stale
    after = valve[current_for:]
    assert not [d for d in after if d["applied_cycle"] >= 0], after[:3]
    assert sum(d["stale"] for d in after) > 0.5 * len(after)  # they kept arriving
    timeout_ticks = round(scenario.bridge.command_timeout_s * 200.0)
    late = [d for d in after if d["cycle"] >= after[0]["cycle"] + timeout_ticks + 1]
    assert late
    assert {d["state"] for d in late} == {"FAULT_DISABLED"}
    if any(d["applied_cycle"] >= 0 for d in valve[:current_for]):
        assert stats.safe_state_entries >= 1  # entered (and held: above)
    assert stats.stale_commands > 0


def test_a_controller_behind_acts_once_on_the_newest_set() -> None:
    """Three complete sensor sets already waiting when the realtime controller reads:
    it drains them without blocking, checks every frame, answers only the newest and
    counts the two it skipped; a lockstep controller answers each in turn."""
    scenario = realtime(300.0, 1.0)
    proto = load_protocol("stick_cylinder")
    for realtime_mode, answers in ((True, [2]), (False, [0, 1, 2])):
        channel = f"behind-{os.getpid()}-{realtime_mode}"
        machine = can.Bus(interface="virtual", channel=channel)
        ctl_bus = can.Bus(interface="virtual", channel=channel)
        senders = [proto.sender(m) for m in ("StickSensors", "StickPressures")]
        for cycle in range(3):
            for sender, extra in zip(
                senders,
                (
                    {"Extension": 0.45, "LoadPinForce": 0.0},
                    {"PressureA": 1e6, "PressureB": 1e6},
                ),
                strict=True,
            ):
                arb, data = sender.encode({"SensorStatus": 3, "Cycle": cycle, **extra})
                machine.send(to_can_message(arb, data))
        node = ControllerNode(
            proto,
            ctl_bus,
            make_app(scenario),
            dt_s=scenario.dt_s,
            max_cycles=len(answers),
            realtime=realtime_mode,
        )
        stats = node.run()
        echoes = []
        while (msg := machine.recv(timeout=0.2)) is not None:
            result = proto.decode(msg.arbitration_id, bytes(msg.data))
            if result.ok and "CycleEcho" in result.signals:
                echoes.append(int(result.signals["CycleEcho"]))
        machine.shutdown()
        ctl_bus.shutdown()
        assert echoes == answers, (realtime_mode, echoes)
        assert stats.sets_skipped == (2 if realtime_mode else 0)
        assert not stats.drops  # every frame checked and accepted: E2E counters in step
        if realtime_mode:
            assert len(stats.cost.samples_ns) == 1


class _PollingBus(can.BusABC):
    """A bus that can poll (``spin_s``, as RawUdpMulticastBus) and records each receive's
    poll window and timeout; nothing ever arrives."""

    def __init__(self) -> None:
        super().__init__(channel="polling")
        self.spin_s = 0.0
        self.calls: list[tuple[float, float | None]] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        pass

    def recv(self, timeout: float | None = None) -> can.Message | None:  # type: ignore[override]
        self.calls.append((self.spin_s, timeout))
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), False


def test_a_realtime_controller_polls_for_its_next_set_from_just_before_it_is_due() -> None:
    """Sleeps until SET_SPIN_BEFORE_S before the set is due (the last set's arrival + a
    period), then polls until SET_SPIN_AFTER_S after it; with no set due (none yet, or
    overdue) it waits as on any bus, without polling."""
    from controller import node as cnode

    scenario = realtime(300.0, 1.0)
    bus = _PollingBus()
    node = ControllerNode(
        load_protocol("stick_cylinder"), bus, make_app(scenario), dt_s=scenario.dt_s,
        realtime=True,
    )  # fmt: skip
    node._act(0, None, rx_ns=time.monotonic_ns())  # a set read now: the next in one period
    window = cnode.SET_SPIN_BEFORE_S + cnode.SET_SPIN_AFTER_S
    bus.calls.clear()
    assert node._recv_set(0.05) is None
    (spin0, asleep), (spin1, timeout) = bus.calls
    assert spin0 == 0.0
    assert asleep is not None
    assert scenario.dt_s - cnode.SET_SPIN_BEFORE_S - 0.002 < asleep <= scenario.dt_s
    assert 0.0 < spin1 <= window
    assert timeout == 0.05
    for due in (0, time.monotonic_ns() - 1_000_000):  # unknown, overdue
        node._next_set_ns = due
        bus.calls.clear()
        node._recv_set(0.05)
        assert bus.calls == [(0.0, 0.05)]
    bus.shutdown()
