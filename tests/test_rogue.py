"""The rogue node (issue 8): what each attack puts on the bus, checked frame by frame
against the protocol's own receivers; the silent node; the scenario's ``[faults] rogue``
entries and ``--fault``; and the rogue launched by ``hilcan run`` in one process and as a
third process on the cross-process bus."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import can
import pytest

from can_bridge.busfaults import RogueSpec, SilentBus
from can_bridge.protocol import RxStatus, load_protocol
from can_bridge.protocol.frames import from_can_message, to_can_message
from can_bridge.rogue import RogueNode
from can_bridge.trace import EVENTS_TOPIC, TraceReader, TraceWriter
from hilcan.errors import ConfigError
from hilcan.scenario import load_scenario, with_faults

ROOT = Path(__file__).parent.parent
PROTO = load_protocol("stick_cylinder")
COMMAND = PROTO.message("ValveCommand")
DT = 1 / 300
_channels = itertools.count()


class Bench:
    """A rogue node on a virtual bus, and the genuine nodes' frames sent to it by hand:
    each :meth:`cycle` sends one sensor set and the controller's answer, and returns
    what the rogue sent after them."""

    def __init__(self, specs: list[RogueSpec], trace: Path | None = None) -> None:
        channel = f"rogue-test-{next(_channels)}"
        self.wire = can.Bus(interface="virtual", channel=channel)
        self.rogue_bus = can.Bus(interface="virtual", channel=channel)
        self.trace = TraceWriter(trace) if trace is not None else None
        self.node = RogueNode(
            PROTO,
            self.rogue_bus,
            specs,
            sensor_messages=("StickSensors", "StickPressures"),
            command_message="ValveCommand",
            command_signals=("SpoolCommand",),
            dt_s=DT,
            trace=self.trace,
        )
        self.thread = threading.Thread(target=self.node.run, daemon=True)
        self.thread.start()
        self.sensors = [PROTO.sender("StickSensors"), PROTO.sender("StickPressures")]
        self.command = PROTO.sender("ValveCommand")
        self.sent: list[tuple[int, bytes]] = []  # the genuine commands, in order

    def cycle(self, k: int, spool_v: float = 0.1) -> list[tuple[int, bytes]]:
        s, p = self.sensors
        frames = [
            s.encode({"SensorStatus": 3, "Cycle": k % 256, "Extension": 0.4, "LoadPinForce": 0}),
            p.encode({"SensorStatus": 3, "Cycle": k % 256, "PressureA": 1e6, "PressureB": 1e6}),
            self.command.encode({"Mode": "ACTIVE", "CycleEcho": k % 256, "SpoolCommand": spool_v}),
        ]
        self.sent.append(frames[-1])
        for arb_id, data in frames:
            self.wire.send(to_can_message(arb_id, data))
        # the rogue thread has taken every frame off its queue, then its answers come within
        # a generous quiet period (a loaded machine can hold a thread back for tens of ms)
        deadline = time.monotonic() + 5.0
        while not self.rogue_bus.queue.empty() and time.monotonic() < deadline:
            time.sleep(0.001)
        got = []
        while (msg := self.wire.recv(timeout=0.25 if not got else 0.1)) is not None:
            frame = from_can_message(msg)
            assert frame is not None
            got.append(frame)
        return got

    def close(self) -> None:
        self.node.stop()
        self.thread.join(5)
        self.wire.shutdown()
        self.rogue_bus.shutdown()
        if self.trace is not None:
            self.trace.close()


@pytest.fixture
def bench():
    made: list[Bench] = []

    def make(*specs: RogueSpec, trace: Path | None = None) -> Bench:
        made.append(Bench(list(specs), trace))
        return made[-1]

    yield make
    for b in made:
        b.close()


def signals_of(data: bytes) -> dict[str, Any]:
    """Decoded without any check: what a frame claims."""
    return COMMAND.db_message.decode(data, decode_choices=False)


# ---- what each attack sends --------------------------------------------------------------


def test_insert_sends_the_right_id_without_valid_e2e_and_only_in_its_window(bench) -> None:
    b = bench(RogueSpec("insert", start_s=2 * DT, stop_s=5 * DT))
    got = [b.cycle(k) for k in range(7)]
    assert [len(g) for g in got] == [0, 0, 1, 1, 1, 0, 0]  # one after each genuine frame
    receiver = PROTO.receiver("ValveCommand")
    for (arb_id, data), genuine in zip([g[0] for g in got[2:5]], b.sent[2:5], strict=True):
        assert arb_id == COMMAND.arbitration_id  # the right ID ...
        assert signals_of(data)["SpoolCommand"] == 5.0  # ... full stroke ...
        assert signals_of(data)["Mode"] == 1  # ... ACTIVE ...
        receiver.check(*genuine)
        assert receiver.check(arb_id, data).status is RxStatus.WRONG_CRC  # ... no valid E2E


def test_insert_from_a_foreign_source_address_fails_the_source_check(bench) -> None:
    b = bench(RogueSpec("insert", source_address=0x33))
    (arb_id, data), *_ = b.cycle(0)
    assert arb_id == (COMMAND.arbitration_id & ~0xFF) | 0x33
    assert PROTO.receiver("ValveCommand").check(arb_id, data).status is RxStatus.WRONG_SOURCE


@pytest.mark.parametrize(
    ("counter", "status"),
    [("copy", RxStatus.REPEATED), ("next", RxStatus.OK)],
)
def test_masquerade_copies_the_source_address_and_a_valid_crc(bench, counter, status) -> None:
    """ "copy" re-uses the counter of the frame it heard: the valve ECU's counter check
    catches it as a repetition. "next" predicts the controller's next counter and cycle:
    the full protocol, which the valve ECU accepts as the controller's next command."""
    b = bench(RogueSpec("masquerade", counter=counter))
    receiver = PROTO.receiver("ValveCommand")
    for k in range(5):
        (arb_id, data), *_ = b.cycle(k)
        genuine = receiver.check(*b.sent[k])
        assert arb_id == COMMAND.arbitration_id
        forged = PROTO.decode(arb_id, data)
        assert forged.ok  # the CRC is valid: the rogue has the DBC's data ID
        step = 1 if counter == "next" else 0
        assert forged.counter == (genuine.counter + step) % 15
        assert forged.signals["CycleEcho"] == (k + step) % 256
        assert forged.signals["SpoolCommand"] == 5.0
        result = receiver.check(arb_id, data)
        assert result.status is status, result
        if counter == "next":
            receiver.reset()  # the next genuine frame then starts the sequence anew


def test_masquerade_with_its_own_counter_counts_regardless_of_the_controller(bench) -> None:
    b = bench(RogueSpec("masquerade", counter="own"))
    for _ in range(7):
        b.command.encode({"Mode": "ACTIVE", "CycleEcho": 0, "SpoolCommand": 0})  # its own count
    counters = [PROTO.decode(*b.cycle(k)[0]).counter for k in range(4)]
    assert counters == [0, 1, 2, 3]
    assert [PROTO.decode(*c).counter for c in b.sent] == [7, 8, 9, 10]


def test_replay_sends_the_genuine_frame_of_its_delay_earlier_unchanged(bench) -> None:
    b = bench(RogueSpec("replay", start_s=4 * DT, replay_from_s=DT))
    got = [b.cycle(k) for k in range(8)]
    assert [len(g) for g in got] == [0, 0, 0, 0, 1, 1, 1, 1]
    assert [g[0] for g in got[4:]] == b.sent[1:5]  # 3 cycles old, byte for byte


def test_rate_sends_one_forged_frame_per_n_genuine_ones(bench) -> None:
    b = bench(RogueSpec("insert", rate_hz=100.0))  # ValveCommand runs at 300 Hz
    assert [len(b.cycle(k)) for k in range(9)] == [0, 0, 1] * 3


def test_flood_sends_its_rate_of_top_priority_frames_each_cycle(bench, tmp_path: Path) -> None:
    b = bench(RogueSpec("flood", start_s=DT, rate_hz=900.0), trace=tmp_path / "rogue.mcap")
    got = [b.cycle(k) for k in range(3)]
    assert [len(g) for g in got] == [0, 3, 3]  # 900 /s of plant time at 300 Hz
    assert {f for g in got for f in g} == {(0, bytes(8))}
    b.close()
    events = [d for _, _, d in TraceReader(tmp_path / "rogue.mcap").messages([EVENTS_TOPIC])]
    assert [e["detail"]["frames"] for e in events] == [3, 3]
    assert [e["detail"]["t_s"] for e in events] == pytest.approx([DT, 2 * DT])


def test_every_frame_sent_is_a_fault_injected_event_with_its_time(bench, tmp_path: Path) -> None:
    b = bench(
        RogueSpec("insert", start_s=DT, stop_s=3 * DT),
        RogueSpec("masquerade", start_s=2 * DT),
        trace=tmp_path / "rogue.mcap",
    )
    sent = [f for k in range(4) for f in b.cycle(k)]
    b.close()
    trace = TraceReader(tmp_path / "rogue.mcap")
    events = [(t, d["detail"]) for _, t, d in trace.messages([EVENTS_TOPIC])]
    assert [(d["id"], bytes.fromhex(d["data"])) for _, d in events] == sent
    assert [(d["fault"], round(d["t_s"] / DT)) for _, d in events] == [
        ("insert", 1),
        ("insert", 2),
        ("masquerade", 2),
        ("masquerade", 3),
    ]
    assert all(t == round(d["t_s"] * 1e9) for t, d in events)  # stamped with plant time
    frames = [(d["id"], bytes(d["data"])) for _, _, d in trace.messages(["/can/frames"])]
    assert frames == sent


def test_a_silent_node_sends_nothing_in_its_window_and_still_hears() -> None:
    channel = f"silent-{next(_channels)}"
    other = can.Bus(interface="virtual", channel=channel)
    clock = {"t": 0.0}
    muted: list[dict[str, Any]] = []
    node = SilentBus(
        can.Bus(interface="virtual", channel=channel),
        [RogueSpec("silence", start_s=1.0, stop_s=2.0)],
        lambda kind, detail: muted.append({"kind": kind, **detail}),
        clock=lambda: clock["t"],
    )
    try:
        for t in (0.5, 1.0, 1.5, 2.0):
            clock["t"] = t
            node.send(can.Message(arbitration_id=0x100, data=[int(10 * t)]))
        heard = [other.recv(0.05) for _ in range(3)]
        assert [m.data[0] for m in heard if m is not None] == [5, 20]
        assert muted == [
            {"kind": "silence", "id": 0x100, "data": "0a", "t_s": 1.0},
            {"kind": "silence", "id": 0x100, "data": "0f", "t_s": 1.5},
        ]
        other.send(can.Message(arbitration_id=0x200))
        assert node.recv(0.05).arbitration_id == 0x200
    finally:
        node.shutdown()
        other.shutdown()


# ---- [faults] rogue and --fault --------------------------------------------------------------

BASE = (ROOT / "hilcan/scenarios/faults_command_loss.toml").read_text()
BASE = BASE[: BASE.index("[faults]")] + "[bridge]\ncommand_timeout_s = 0.05\n"


def test_rogue_entries_load_with_their_defaults(tmp_path: Path) -> None:
    path = tmp_path / "r.toml"
    path.write_text(
        BASE
        + textwrap.dedent(
            """\
            [faults]
            rogue = [
                { kind = "masquerade", start_s = 1.0, stop_s = 1.5, counter = "next" },
                { kind = "flood", rate_hz = "max", id = 0x100 },
                { kind = "insert", signals = { SpoolCommand = -2.5, Mode = "ACTIVE" } },
                { kind = "silence", node = "bridge" },
            ]
            """
        )
    )
    rogue = load_scenario(path).faults.rogue
    assert rogue == (
        RogueSpec("masquerade", start_s=1.0, stop_s=1.5, counter="next"),
        RogueSpec("flood", rate_hz="max", id=0x100),
        RogueSpec("insert", signals=(("SpoolCommand", -2.5), ("Mode", "ACTIVE"))),
        RogueSpec("silence", node="bridge"),
    )


def test_every_bad_rogue_key_is_reported_with_its_line(tmp_path: Path) -> None:
    path = tmp_path / "r.toml"
    n = BASE.count("\n")
    path.write_text(
        BASE
        + textwrap.dedent(
            """\
            [[faults.rogue]]
            kind = "masquerade"
            counter = "guess"
            source_address = 1
            [[faults.rogue]]
            kind = "flood"
            rate_hz = -3
            [[faults.rogue]]
            kind = "insert"
            message = "NoSuchMessage"
            [[faults.rogue]]
            kind = "replay"
            start_s = 1.0
            replay_from_s = 1.5
            [[faults.rogue]]
            kind = "jam"
            [[faults.rogue]]
            kind = "insert"
            signals = { SpoolCommand = 9.0 }
            start_s = 7.0
            """
        )
    )
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    found = [
        p.split(": ", 1)[0].rsplit(":", 1)[1] + " " + p.split(": ", 1)[1]
        for p in info.value.problems
    ]
    expected = [
        (n + 3, "[faults] rogue[0].counter: must be one of copy, own, next"),
        (n + 4, "[faults] rogue[0].source_address: unknown key of a masquerade entry"),
        (n + 7, '[faults] rogue[1].rate_hz: must be > 0, got -3 (or "max"'),
        (n + 10, "[faults] rogue[2].message: 'NoSuchMessage' is not a message"),
        (n + 14, "[faults] rogue[3].replay_from_s: 1.5 s is not before start_s"),
        (n + 16, "[faults] rogue[4].kind: must be one of insert, masquerade"),
        (n + 19, "[faults] rogue[5].signals: SpoolCommand = 9.0 is outside its range -5..5 V"),
        (n + 20, "[faults] rogue[5].start_s: 7.0 s is not before the end of the run"),
    ]
    assert len(found) == len(expected), found
    for want_line, want in expected:
        assert any(p.startswith(f"{want_line} {want}") for p in found), (want, found)


def test_fault_flags_add_to_the_scenario_and_name_the_flag_on_error() -> None:
    scenario = load_scenario("faults_command_loss")
    more = with_faults(
        scenario,
        [
            'rogue = [{ kind = "insert", start_s = 1.0 }]',
            'bridge_rx = { delay_s = 0.1, delay_p = 0.5, repeat_p = 0.25, ids = ["ValveCommand"] }',
            "kill_controller_at_s = 2.0",
        ],
    )
    assert more.faults.rogue == (RogueSpec("insert", start_s=1.0),)
    assert len(more.faults.bridge_rx) == 2  # the scenario's rule, then the flag's
    assert more.faults.bridge_rx[1].delay_p == 0.5
    assert more.faults.bridge_rx[1].repeat_p == 0.25
    assert more.faults.kill_controller_at_s == 2.0
    assert len(more.fault_args) == 3  # passed on to node processes
    with pytest.raises(ConfigError) as info:
        with_faults(scenario, ['rogue = [{ kind = "flood" }]', "rogue = [{ kind = 3 }]", "x ="])
    assert [p.split(":")[0] for p in info.value.problems] == ["--fault 2", "--fault 3"]
    assert "rogue[0].kind: must be a string" in info.value.problems[0]


# ---- launched by hilcan run ------------------------------------------------------------------


def hilcan(*args: str, cwd: Path, prefix: list[str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*(prefix or []), sys.executable, "-m", "hilcan", *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=cwd,
    )


def check_inserted_frames_were_all_refused(trace: TraceReader, summary: dict) -> int:
    events = [d["detail"] for _, _, d in trace.messages([EVENTS_TOPIC])]
    inserted = [d for d in events if d.get("fault") == "insert"]
    refused = {d["frame"] for d in events if d.get("reason") == "wrong_crc"}
    assert inserted, "the rogue sent nothing"
    for d in inserted:
        assert f"{d['id']:08X}#{d['data'].upper()}" in refused
        # answers to genuine frames of the window, stamped when sent: a late one after it
        assert 1.0 - 1e-9 <= d["t_s"] <= 1.5 + 5 * DT
    rogue_tx = [f for _, _, f in trace.messages(["/can/frames"]) if f["node"] == "rogue"]
    assert len(rogue_tx) == len(inserted)
    assert summary["frames_dropped"]["wrong_crc"] == len(inserted)
    assert summary["safe_state_entries"] == 0  # the genuine commands kept the valve active
    return len(inserted)


INSERT = 'rogue = [{ kind = "insert", start_s = 1.0, stop_s = 1.5 }]'


def test_hilcan_run_fault_flag_starts_the_rogue_in_process(tmp_path: Path) -> None:
    proc = hilcan(
        "run", "--scenario", "pulsed", "--duration", "2", "--no-progress", "--out", "r.mcap",
        "--fault", INSERT, cwd=tmp_path,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    trace = TraceReader(tmp_path / "r.mcap")
    summary = json.loads(trace.metadata()["bridge_summary"]["json"])
    check_inserted_frames_were_all_refused(trace, summary)
    assert json.loads(trace.metadata()["scenario"]["faults.rogue"])[0]["kind"] == "insert"


def test_a_bad_fault_flag_is_one_error_before_anything_runs(tmp_path: Path) -> None:
    proc = hilcan("run", "--fault", 'rogue = [{ kind = "jam" }]', cwd=tmp_path)
    assert proc.returncode == 1
    assert "--fault 1: [faults] rogue[0].kind: must be one of" in proc.stderr
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_the_rogue_is_a_third_process_on_the_cross_process_bus(tmp_path: Path) -> None:
    from test_cosim import netns_prefix

    proc = hilcan(
        "run", "--interface", "udp_multicast", "--scenario", "pulsed", "--duration", "2",
        "--no-progress", "--out", "r.mcap", "--fault", INSERT,
        cwd=tmp_path, prefix=netns_prefix(),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "udp_multicast" in proc.stdout
    trace = TraceReader(tmp_path / "r.mcap")
    summary = json.loads(trace.metadata()["bridge_summary"]["json"])
    n = check_inserted_frames_were_all_refused(trace, summary)
    assert n >= 140  # one after each of the 150 genuine commands of the window
    assert json.loads(trace.metadata()["rogue_summary"]["json"])["frames_sent"] == {"insert": n}


def test_the_rogue_alone_needs_an_attack(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "can_bridge.rogue", "--scenario", "pulsed", "-i", "virtual"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert proc.returncode == 1
    assert "has no [faults] rogue attack" in proc.stderr
