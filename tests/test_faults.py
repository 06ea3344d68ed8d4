"""Fault injection on the receive path (issue 8): the FaultyBus itself on python-can
virtual buses, the scenario's ``[faults]`` rules, and embedded co-simulations in
which the valve ECU and the controller must fall to neutral and recover."""

from __future__ import annotations

import collections
import dataclasses
import itertools
import random
import sys
import textwrap
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from can_bridge.bus import BusConfig
from can_bridge.busfaults import FaultyBus, RxFaults
from can_bridge.protocol import load_protocol
from can_bridge.trace import EVENTS_TOPIC, TRUTH_TOPIC, TraceReader
from hilcan import launcher
from hilcan.errors import ConfigError
from hilcan.scenario import Scenario, load_scenario, with_overrides

_channels = itertools.count()
PROTO = load_protocol("stick_cylinder")
COMMAND_ID = PROTO.message("ValveCommand").arbitration_id
SENSOR_IDS = {PROTO.message(m).arbitration_id for m in ("StickSensors", "StickPressures")}


# ---- the FaultyBus on virtual buses ----------------------------------------------------


class Rig:
    """A sender and a FaultyBus receiver on one virtual channel, with a settable clock."""

    def __init__(self, spec: RxFaults, seed: int = 0, ids: set[int] | None = None) -> None:
        channel = f"faults-{next(_channels)}"
        self.tx = can.Bus(interface="virtual", channel=channel)
        self.t_s = 0.0
        self.faults: list[tuple[str, dict[str, Any]]] = []
        self.rx = FaultyBus(
            can.Bus(interface="virtual", channel=channel),
            spec,
            seed,
            lambda kind, detail: self.faults.append((kind, detail)),
            clock=lambda: self.t_s,
            ids=ids,
        )

    def send(self, n: int, arb_id: int = 0x100, start: int = 0) -> None:
        for i in range(start, start + n):
            self.tx.send(can.Message(arbitration_id=arb_id, data=i.to_bytes(4, "big")))

    def drain(self, timeout: float = 0.02) -> list[tuple[int, int]]:
        """(ID, sequence number) of everything receivable now."""
        out = []
        while (msg := self.rx.recv(timeout)) is not None:
            out.append((msg.arbitration_id, int.from_bytes(msg.data, "big")))
        return out

    def close(self) -> None:
        self.tx.shutdown()
        self.rx.shutdown()


@pytest.fixture
def rigs():
    made: list[Rig] = []

    def make(spec: RxFaults, seed: int = 0, ids: set[int] | None = None) -> Rig:
        made.append(Rig(spec, seed, ids))
        return made[-1]

    yield make
    for rig in made:
        rig.close()


def test_drops_are_deterministic_for_a_seed(rigs) -> None:
    def received(seed: int) -> list[int]:
        rig = rigs(RxFaults(drop_p=0.3), seed)
        rig.send(300)
        return [n for _, n in rig.drain()]

    a, b, c = received(7), received(7), received(8)
    assert a == b
    assert a != c
    assert 150 < len(a) < 270


def test_drop_rate_is_p_over_many_frames(rigs) -> None:
    rig = rigs(RxFaults(drop_p=0.2), seed=1)
    rig.send(3000)
    got = rig.drain()
    lost = 1.0 - len(got) / 3000
    assert lost == pytest.approx(0.2, abs=0.03)  # binomial sd 0.007
    assert [n for _, n in got] == sorted(n for _, n in got)  # order kept
    assert len(rig.faults) == 3000 - len(got)
    assert {k for k, _ in rig.faults} == {"drop"}


def test_bursts_drop_n_of_every_m_frames(rigs) -> None:
    rig = rigs(RxFaults(burst_n=2, burst_every=5))
    rig.send(20)
    assert [n for _, n in rig.drain()] == [n for n in range(20) if n % 5 >= 2]
    assert [d["index"] for k, d in rig.faults] == [0, 1] * 4


def test_only_the_selected_ids_inside_the_window_are_hit(rigs) -> None:
    """The window is on the receiver's clock at the time of reception."""
    rig = rigs(RxFaults(drop_p=1.0, start_s=1.0, stop_s=2.0), ids={0x200})
    rig.send(3, 0x200)
    before = rig.drain()
    rig.t_s = 1.0
    rig.send(3, 0x100, start=10)  # not selected
    rig.send(3, 0x200, start=20)  # dropped
    inside = rig.drain()
    rig.t_s = 2.0
    rig.send(3, 0x200, start=30)
    after = rig.drain()
    assert before == [(0x200, n) for n in range(3)]
    assert inside == [(0x100, n) for n in range(10, 13)]
    assert after == [(0x200, n) for n in range(30, 33)]
    assert [(k, d["id"], d["t_s"]) for k, d in rig.faults] == [("drop", 0x200, 1.0)] * 3


def test_delay_holds_frames_until_the_clock_has_advanced(rigs) -> None:
    rig = rigs(RxFaults(delay_s=0.1, stop_s=1.0))
    rig.send(3)
    assert rig.drain() == []  # the clock has not moved: nothing is due
    rig.t_s = 0.05
    assert rig.drain() == []
    rig.t_s = 0.1
    assert rig.drain() == [(0x100, 0), (0x100, 1), (0x100, 2)]
    assert [(k, d["delay_s"]) for k, d in rig.faults] == [("delay", 0.1)] * 3


def test_reorder_swaps_adjacent_frames_and_never_loses_one(rigs) -> None:
    rig = rigs(RxFaults(reorder_p=1.0), ids={0x200})
    rig.send(1, 0x200, start=1)
    rig.send(1, 0x100, start=2)
    assert rig.drain() == [(0x100, 2), (0x200, 1)]
    rig.send(1, 0x200, start=3)  # nothing follows: delivered when the recv times out
    assert rig.drain() == [(0x200, 3)]  # late, not lost
    assert [k for k, _ in rig.faults] == ["reorder", "reorder"]


def test_duplicates_come_twice_in_a_row(rigs) -> None:
    rig = rigs(RxFaults(duplicate_p=1.0))
    rig.send(3)
    assert [n for _, n in rig.drain()] == [0, 0, 1, 1, 2, 2]
    assert [k for k, _ in rig.faults] == ["duplicate"] * 3


def test_bit_flips_invert_the_reported_bits(rigs) -> None:
    rig = rigs(RxFaults(bitflip_p=1.0, bitflip_bits=3), seed=5)
    rig.send(50)
    got = rig.drain()
    assert len(got) == 50
    for (_, value), (kind, detail), sent in zip(got, rig.faults, range(50), strict=True):
        assert kind == "bitflip"
        assert len(detail["bits"]) == 3
        diff = value ^ sent  # the payload is 4 big-endian bytes; bit b of byte i is i*8 + b
        flipped = {8 * (3 - i) + b for i in range(4) for b in range(8) if diff >> (8 * i + b) & 1}
        assert flipped == set(detail["bits"])


def test_bit_flips_reach_every_bit_of_64_byte_fd_frames(rigs) -> None:
    """CAN FD frames of 64 bytes (the most an FD frame carries): the flips land anywhere in
    the 512 data bits, the last byte's included; the frame stays a CAN FD frame with its
    bit-rate switch and its length; the bits flipped are the ones reported."""
    rig = rigs(RxFaults(bitflip_p=1.0, bitflip_bits=4), seed=11)
    sent = [random.Random(k).randbytes(64) for k in range(400)]
    for data in sent:
        rig.tx.send(
            can.Message(arbitration_id=0x18FF8041, is_fd=True, bitrate_switch=True, data=data)
        )
    got = []
    while (msg := rig.rx.recv(0.02)) is not None:
        got.append(msg)
    assert len(got) == len(sent)
    hit: set[int] = set()
    for msg, (kind, detail), data in zip(got, rig.faults, sent, strict=True):
        assert kind == "bitflip"
        assert msg.is_fd
        assert msg.bitrate_switch
        assert len(msg.data) == 64
        diff = {8 * i + b for i in range(64) for b in range(8) if (msg.data[i] ^ data[i]) >> b & 1}
        assert diff == set(detail["bits"])
        assert len(diff) == 4
        hit |= diff
    assert max(hit) >= 8 * 63  # the last byte is reached
    assert len(hit) > 450  # of 512: 1,600 draws cover about 490


# ---- the scenario's [faults] rules ---------------------------------------------------------

BASE = (Path(__file__).parent.parent / "hilcan/scenarios/faults_command_loss.toml").read_text()
BASE = BASE[: BASE.index("[faults]")] + "[bridge]\ncommand_timeout_s = 0.05\n"


def problems(tmp_path: Path, faults: str) -> list[str]:
    path = tmp_path / "f.toml"
    path.write_text(BASE + textwrap.dedent(faults))
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    return [
        p.split(": ", 1)[0].rsplit(":", 1)[1] + " " + p.split(": ", 1)[1]
        for p in info.value.problems
    ]


def test_fault_rules_load_as_tables_or_arrays(tmp_path: Path) -> None:
    path = tmp_path / "f.toml"
    path.write_text(
        BASE
        + "[faults]\ncontroller_rx = [{ bitflip_p = 0.5 }, { delay_s = 0.02, ids = [0x100] }]\n"
        + '[faults.bridge_rx]\ndrop_p = 0.25\nids = ["ValveCommand"]\nstop_s = 2\n'
    )
    faults = load_scenario(path).faults
    assert faults.bridge_rx == (RxFaults(drop_p=0.25, ids=("ValveCommand",), stop_s=2.0),)
    assert faults.controller_rx == (RxFaults(bitflip_p=0.5), RxFaults(delay_s=0.02, ids=(0x100,)))


def test_every_bad_rule_key_is_reported_with_its_line(tmp_path: Path) -> None:
    n = BASE.count("\n")
    found = problems(
        tmp_path,
        """\
        [faults]
        bridge_rx = { drop_p = 1.5, dorp_p = 0.1, ids = ["NoSuchMessage"] }
        controller_rx = [{ start_s = 2.0, stop_s = 1.0 }, 3]
        [faults.x]
        """,
    )
    line = n + 2
    expected = [
        (line, "[faults] bridge_rx.drop_p: must be a probability"),
        (line, "[faults] bridge_rx.dorp_p: unknown key of a bridge_rx rule"),
        (line, "[faults] bridge_rx.ids: 'NoSuchMessage' is not a message"),
        (line + 1, "[faults] controller_rx[0].stop_s: 1.0 s is not after start_s"),
        (line + 1, "[faults] controller_rx[1]: must be a table"),
        (line + 2, "[faults] x: unknown key"),
    ]
    assert len(found) == len(expected), found
    for want_line, want in expected:
        assert any(p.startswith(f"{want_line} {want}") for p in found), (want, found)


def test_a_burst_must_fit_its_period_and_start_within_the_run(tmp_path: Path) -> None:
    n = BASE.count("\n")
    found = problems(
        tmp_path,
        """\
        [faults.bridge_rx]
        burst_n = 3
        burst_every = 3
        start_s = 5.0
        """,
    )
    assert any(
        p.startswith(f"{n + 3} [faults] bridge_rx.burst_every: must be greater") for p in found
    )
    assert any(
        p.startswith(f"{n + 4} [faults] bridge_rx.start_s: 5.0 s is not before") for p in found
    )


# ---- embedded co-simulations ------------------------------------------------------------

WINDOW = (1.0, 1.5)  # s of plant time


def run_with(
    tmp_path: Path, name: str, **faults: tuple[RxFaults, ...]
) -> tuple[Scenario, Any, TraceReader]:
    scenario = load_scenario("faults_command_loss")
    scenario = dataclasses.replace(
        scenario, faults=dataclasses.replace(scenario.faults, **{"bridge_rx": (), **faults})
    )
    scenario = with_overrides(scenario, duration_s=2.5)
    out = tmp_path / f"{name}.mcap"
    result = launcher.run(
        scenario,
        BusConfig(interface="virtual"),
        out,
        show_progress=False,
        lockstep_wait_s=0.2,
        say=lambda *a: None,
    )
    assert result.bridge["cycles"] == scenario.n_ticks  # nobody crashed
    return scenario, result, TraceReader(out)


def events(trace: TraceReader, kind: str) -> list[tuple[float, dict[str, Any]]]:
    """(log time in s, detail) of the ``/events`` of one kind."""
    return [
        (t_ns / 1e9, d["detail"])
        for _, t_ns, d in trace.messages([EVENTS_TOPIC])
        if d["kind"] == kind
    ]


def assert_faults_in_window(trace: TraceReader, fault: str, ids: set[int], n_min: int) -> None:
    injected = events(trace, "fault_injected")
    assert len(injected) >= n_min, len(injected)
    for t_s, detail in injected:
        assert detail["fault"] == fault
        assert detail["id"] in ids
        assert WINDOW[0] - 1e-9 <= t_s < WINDOW[1] + 1e-9, t_s
        assert detail["t_s"] == pytest.approx(t_s, abs=1e-9)


def assert_neutral_then_recovered(scenario: Scenario, trace: TraceReader, reason: str) -> None:
    """Safe state within the valve timeout of the window's start, neutral spool while it
    lasts, DEVICE_ACTIVE again within a few ticks of the window's end."""
    timeout_s, dt = scenario.bridge.command_timeout_s, scenario.dt_s
    entered = events(trace, "safe_state_entered")
    assert len(entered) == 1, entered
    t_safe = entered[0][1]["t_s"]
    assert entered[0][1]["reason"] == reason
    assert WINDOW[0] < t_safe <= WINDOW[0] + timeout_s + 1e-9, t_safe
    back = [d for _, d in events(trace, "valve_state") if d["state"] == "DEVICE_ACTIVE"]
    assert back, "the valve never recovered"
    assert back[-1]["previous"] == "FAULT_DISABLED"
    assert WINDOW[1] - 1e-9 <= back[-1]["t_s"] <= WINDOW[1] + 5 * dt, back[-1]
    t, spool = trace.series(TRUTH_TOPIC, "spool_position")
    neutral = (t > t_safe + 0.3) & (t < WINDOW[1])
    assert neutral.any()
    assert np.all(np.abs(spool[neutral]) < 0.02)


def test_lost_commands_put_the_valve_to_neutral_and_valid_ones_bring_it_back(
    tmp_path: Path,
) -> None:
    rule = RxFaults(drop_p=1.0, ids=("ValveCommand",), start_s=WINDOW[0], stop_s=WINDOW[1])
    scenario, _, trace = run_with(tmp_path, "loss", bridge_rx=(rule,))
    # one command per tick of the window, each lost and recorded
    assert_faults_in_window(trace, "drop", {COMMAND_ID}, n_min=150)
    assert_neutral_then_recovered(scenario, trace, "TIMEOUT")


def test_corrupted_commands_fail_the_crc_and_put_the_valve_to_neutral(tmp_path: Path) -> None:
    rule = RxFaults(bitflip_p=1.0, ids=("ValveCommand",), start_s=WINDOW[0], stop_s=WINDOW[1])
    scenario, result, trace = run_with(tmp_path, "bitflip", bridge_rx=(rule,))
    assert_faults_in_window(trace, "bitflip", {COMMAND_ID}, n_min=150)
    # every flipped frame was caught by the E2E check (CRC-8 catches any single-bit error)
    assert result.bridge["frames_dropped"]["wrong_crc"] == len(events(trace, "fault_injected"))
    assert_neutral_then_recovered(scenario, trace, "E2E_CRC")


def test_duplicated_commands_are_rejected_as_repeated_but_do_not_stop_the_valve(
    tmp_path: Path,
) -> None:
    """A duplicate arrives after the valid original, which the valve has already applied:
    the copy fails the E2E counter check (REPEATED) and is dropped, the next cycle's
    original is accepted, so the valve stays DEVICE_ACTIVE. Duplicates alone cannot
    reach the valve's timeout as long as the originals get through."""
    rule = RxFaults(duplicate_p=1.0, ids=("ValveCommand",), start_s=WINDOW[0], stop_s=WINDOW[1])
    _, result, trace = run_with(tmp_path, "dup", bridge_rx=(rule,))
    injected = events(trace, "fault_injected")
    assert_faults_in_window(trace, "duplicate", {COMMAND_ID}, n_min=150)
    assert result.bridge["frames_dropped"]["repeated"] == len(injected)
    assert events(trace, "safe_state_entered") == []
    assert result.bridge["safe_state_entries"] == 0


def test_lost_sensor_frames_fault_the_controller_which_recovers(tmp_path: Path) -> None:
    rule = RxFaults(
        drop_p=1.0, ids=("StickSensors", "StickPressures"), start_s=WINDOW[0], stop_s=WINDOW[1]
    )
    scenario, result, trace = run_with(tmp_path, "sensors", controller_rx=(rule,))
    assert_faults_in_window(trace, "drop", SENSOR_IDS, n_min=2 * 150)
    faults = events(trace, "controller_fault")
    assert [d["reason"] for _, d in faults] == ["SENSOR_TIMEOUT"]
    assert WINDOW[0] - scenario.dt_s <= faults[0][0] < WINDOW[1]
    recovered = events(trace, "controller_recovered")
    assert len(recovered) == 1
    assert WINDOW[1] - 1e-9 <= recovered[0][0] <= WINDOW[1] + 5 * scenario.dt_s
    assert result.controller["neutral_commands"] > 0
    # its neutral commands echo a past cycle: the valve times out and comes back too
    assert_neutral_then_recovered(scenario, trace, "TIMEOUT")


# ---- repetition and partial delay on the FaultyBus (added with the rogue node) -------------


def test_repeat_replaces_each_frame_by_the_last_one_before_the_window(rigs) -> None:
    """A sender stuck repeating itself: every frame in the window is the last one that
    passed before it, ID by ID; outside the window frames pass unchanged."""
    rig = rigs(RxFaults(repeat_p=1.0, start_s=1.0, stop_s=2.0))
    rig.send(2, 0x100)
    rig.send(1, 0x200, start=50)
    before = rig.drain()
    rig.t_s = 1.0
    rig.send(3, 0x100, start=10)
    rig.send(2, 0x200, start=60)
    inside = rig.drain()
    rig.t_s = 2.0
    rig.send(1, 0x100, start=20)
    after = rig.drain()
    assert before == [(0x100, 0), (0x100, 1), (0x200, 50)]
    assert inside == [(0x100, 1)] * 3 + [(0x200, 50)] * 2
    assert after == [(0x100, 20)]
    assert [(k, d["id"], d["data"]) for k, d in rig.faults] == [
        ("repeat", 0x100, "00000001")
    ] * 3 + [("repeat", 0x200, "00000032")] * 2


def test_a_partial_delay_delivers_held_frames_after_newer_ones(rigs) -> None:
    """With delay_p < 1 only some frames are held: they arrive after frames sent later
    (a wrong sequence), none is lost, and one seed gives the same choice every time."""

    def run(seed: int) -> tuple[list[int], list[int], int]:
        rig = rigs(RxFaults(delay_s=0.1, delay_p=0.3, seed=seed))
        rig.send(20)
        prompt = [n for _, n in rig.drain()]
        rig.t_s = 0.1
        late = [n for _, n in rig.drain()]
        return prompt, late, len(rig.faults)

    prompt, late, n_faults = run(4)
    assert run(4) == (prompt, late, n_faults)
    assert sorted(prompt + late) == list(range(20))  # late, never lost
    assert 0 < len(late) < 20
    assert n_faults == len(late)
    assert min(late) < max(prompt)  # a held frame comes after a newer one
    assert late == sorted(late)  # held frames keep their order among themselves


# ---- SIGKILL of either node in a two-process run -----------------------------------------

BRIDGE_SAS, CONTROLLER_SAS = {0x21, 0x22}, {0x27}


@pytest.mark.slow
@pytest.mark.parametrize("victim", ["controller", "bridge"])
def test_sigkill_leaves_the_other_node_safe_and_no_frame_lost(tmp_path: Path, victim) -> None:
    """Bridge and controller as two processes on the cross-process bus, with `hilcan
    record` listening as an independent witness; one node is killed with SIGKILL one
    second of plant time in. The survivor reaches its safe state, the killed node's
    trace is finished by its writer process (or recovered by the merge), and every frame
    the recorder saw on the bus — before the kill and after — is in the merged trace,
    because the survivor recorded it (as tx, or as rx of the killed node's frames). The
    killed node's own file loses only what it wrote after its last flush (the writer
    flushes every 50 ms): measured, and bounded."""
    from test_swap import in_netns

    from can_bridge.trace import FRAMES_TOPIC, merge

    py = sys.executable
    killed, survivor = ("$ctl", "$br") if victim == "controller" else ("$br", "$ctl")
    proc = in_netns(
        f"""
        BUS="--interface udp_multicast"
        {py} -m hilcan record $BUS -o rec.mcap > rec.out &
        rec=$!
        for i in $(seq 300); do grep -q recording rec.out && break; sleep 0.1; done
        {py} -m controller $BUS --scenario pulsed --duration 3 --trace controller.mcap \\
            --sensor-timeout 0.3 --idle-exit 1.5 --max-cycles 900 --ready > ctl.out &
        ctl=$!
        for i in $(seq 300); do grep -q ready ctl.out && break; sleep 0.1; done
        {py} -m can_bridge $BUS --scenario pulsed --duration 3 --trace bridge.mcap \\
            --lockstep-wait 0.3 --progress machine > br.out &
        br=$!
        for i in $(seq 1500); do grep -q "^progress 300 " br.out && break; sleep 0.02; done
        kill -KILL {killed}
        wait {killed} || true
        wait {survivor}
        sleep 0.5
        kill -TERM $rec
        wait $rec
        """,
        tmp_path,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = merge([tmp_path / "bridge.mcap", tmp_path / "controller.mcap"], tmp_path / "m.mcap")
    names = [i.path.stem for i in report.recovered]
    # the killed node's trace writer runs in a process of its own, which sees its input end
    # and finishes the file; were it killed too, the file would be truncated and the merge
    # would recover it. Either way the file is readable:
    assert names in ([], [victim])
    merged, recorded = TraceReader(tmp_path / "m.mcap"), TraceReader(tmp_path / "rec.mcap")

    def key(f: dict[str, Any]) -> tuple[int, bytes]:
        return f["id"], bytes(f["data"])

    on_bus = [(t, key(f)) for _, t, f in recorded.messages([FRAMES_TOPIC])]
    frames = [f for _, _, f in merged.messages([FRAMES_TOPIC])]
    by_survivor = collections.Counter(key(f) for f in frames if f["node"] != victim)
    missing = collections.Counter(k for _, k in on_bus) - by_survivor
    assert len(on_bus) > 600
    assert not missing, f"{sum(missing.values())} frames on the bus not in the trace"

    # the killed node's own file: what it lost is its last moments before the kill
    own_sas = CONTROLLER_SAS if victim == "controller" else BRIDGE_SAS
    kept = collections.Counter(
        key(f) for f in frames if f["node"] == victim and f["direction"] == "tx"
    )
    sent = [(t, k) for t, k in on_bus if k[0] & 0xFF in own_sas]
    last_kept = max(t for t, k in sent if kept[k] > 0)
    tail_s = (sent[-1][0] - last_kept) / 1e9
    lost = sum(1 for t, _ in sent if t > last_kept)
    assert 0.0 <= tail_s <= 0.5, (tail_s, lost)  # 50 ms flush interval, a loaded machine
    print(f"{victim}'s own trace lost its last {tail_s * 1e3:.0f} ms ({lost} frames sent)")

    events = [d for _, _, d in merged.messages([EVENTS_TOPIC])]
    if victim == "controller":  # the valve ECU: neutral within its timeout, and stays so
        t_cmd, _ = merged.series("/can/decoded/ValveCommand", "SpoolCommand")
        entered = [e["detail"] for e in events if e["kind"] == "safe_state_entered"]
        assert [e["reason"] for e in entered] == ["TIMEOUT"]
        assert 0 < entered[0]["t_s"] - t_cmd.max() <= 0.05 + 1e-6
        t, spool = merged.series(TRUTH_TOPIC, "spool_position")
        assert np.all(np.abs(spool[t > entered[0]["t_s"] + 0.3]) < 0.02)
    else:  # the controller: a sensor-timeout fault and neutral commands, heard on the bus
        faults = [e["detail"] for e in events if e["kind"] == "controller_fault"]
        assert faults[-1]["reason"] == "SENSOR_TIMEOUT"
        last_sensor = max(t for t, k in on_bus if k[0] & 0xFF in BRIDGE_SAS)
        command = load_protocol("stick_cylinder").message("ValveCommand")
        after = [  # once its 0.3 s sensor timeout has passed (wall time, +50 ms)
            command.db_message.decode(k[1], decode_choices=False)
            for t, k in on_bus
            if t > last_sensor + 0.35e9 and k[0] == command.arbitration_id
        ]
        assert len(after) > 10
        assert all(c["Mode"] == 0 for c in after)  # NEUTRAL, nothing else
