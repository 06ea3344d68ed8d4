"""The payload arm on its classic CAN fallback (``[run] protocol = "classic"``): 250 Hz on
1 Mbit/s, nine 8-byte sensor frames and a command set of three torque frames per cycle.

Over CAN in lockstep: the impulse test of Aghili's Fig 4 holds as on CAN FD (each pulse's
velocity peak within 5 % of the target model's), every frame on the bus is a classic one of
at most 8 bytes, and the motor ECU applies a cycle's torques only when the whole command set
for that cycle arrived valid: a set with a frame lost (the bridge's receive faults) or one
echoing another cycle is dropped and counted, and the torques the plant gets are held.
"""

from __future__ import annotations

import collections
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

from can_bridge.bus import BusConfig
from can_bridge.machines import mapping_file, protocol_file, protocol_variants
from can_bridge.mapping import load_mapping
from can_bridge.node import Bridge, BridgeStats
from can_bridge.protocol import load_protocol
from can_bridge.protocol.frames import CLASSIC_MAX_DLC, from_can_message, to_can_message
from can_bridge.runner import run_bridge
from can_bridge.scenario import Scenario
from can_bridge.sections import with_faults, with_overrides
from can_bridge.trace import EVENTS_TOPIC, FRAMES_TOPIC, INTERNALS_TOPIC, TRUTH_TOPIC, TraceReader
from controller.plants.payload_arm import PROTOCOLS, VELOCITY_NAMES, pulse_peaks
from controller.runner import run_controller
from hilcan import launcher
from hilcan.errors import ConfigError
from hilcan.scenario import load_scenario
from plant_fmu import fmu_path

SCENARIO = "payload_impulse_classic"
COMMAND_SET = ("TorqueCommand12", "TorqueCommand34", "TorqueCommand56")
#: Drop window of the partial-set run, s of plant time (ten cycles at 250 Hz).
DROP_START_S, DROP_STOP_S = 0.2, 0.24


def _protocol():
    return load_protocol(protocol_file("payload_arm", variant="classic"))


def _run(scenario: Scenario, tmp_path: Path) -> launcher.RunResult:
    config = BusConfig(interface="virtual", channel=f"hilcan-test-{scenario.name}")
    out = tmp_path / f"{scenario.name}.mcap"
    return launcher.run(scenario, config, out, show_progress=False, say=lambda _: None)


@pytest.fixture(scope="module")
def impulse(tmp_path_factory: pytest.TempPathFactory) -> launcher.RunResult:
    return _run(load_scenario(SCENARIO), tmp_path_factory.mktemp("classic"))


def _run_nodes(
    scenario: Scenario, traces: tuple[Path | None, Path | None] = (None, None), wait_s: float = 1.0
) -> tuple[BridgeStats, list[can.Message]]:
    """The bridge and the controller run here, each on its own bus of one virtual channel,
    with a third node that hears every frame: the bridge's statistics and the frames.

    ``traces``: the bridge's and the controller's trace files. ``wait_s``: how long the
    lockstep bridge waits for each command set, also after a cycle that went unanswered
    (its default retry is short: a loaded machine could make a whole set late there)."""
    channel = f"hilcan-classic-{time.monotonic_ns()}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
    bridge_bus, controller_bus, listener = buses
    errors: list[BaseException] = []

    def controller() -> None:
        try:
            run_controller(
                scenario,
                controller_bus,
                traces[1],
                max_cycles=scenario.n_ticks,
                sensor_timeout_s=4 * wait_s,
            )
        except BaseException as exc:  # reported below
            errors.append(exc)

    def ready(bridge: Bridge) -> None:
        bridge.lockstep_retry_s = wait_s

    thread = threading.Thread(target=controller, daemon=True)
    try:
        thread.start()
        stats = run_bridge(scenario, bridge_bus, traces[0], lockstep_wait_s=wait_s, on_ready=ready)
        thread.join(10.0)
        assert not thread.is_alive()
        assert not errors, errors
        out = []
        while (msg := listener.recv(timeout=0.0)) is not None:
            out.append(msg)
        return stats, out
    finally:
        thread.join(5.0)
        for bus in buses:
            bus.shutdown()


@pytest.fixture(scope="module")
def heard() -> list[can.Message]:
    """Every frame of a short run of the scenario (0.4 s) as a third node on the bus hears it."""
    return _run_nodes(with_overrides(load_scenario(SCENARIO), duration_s=0.4))[1]


def test_the_scenario_chooses_the_classic_variant() -> None:
    scenario = load_scenario(SCENARIO)
    assert scenario.run.protocol == "classic"
    assert scenario.run.rate_hz == 250.0
    assert protocol_variants("payload_arm") == ["classic"]
    assert Path(scenario.protocol_source) == protocol_file("payload_arm", variant="classic")
    assert scenario.to_dict()["run"]["protocol"] == "classic"
    mapping = load_mapping(
        mapping_file("payload_arm", variant="classic"), _protocol(), fmu_path("payload_arm")
    )
    assert mapping.commands == COMMAND_SET
    assert [s.message for s in mapping.sensors] == list(PROTOCOLS["payload_arm_classic"][0])


@pytest.mark.parametrize(
    ("command", "signal", "expected"),
    [
        ('["TorqueCommand12", "TorqueCommand12"]', None, "names a message twice"),
        ("[]", None, "must be a message name or a non-empty list of them"),
        (
            None,
            'Torque7 = "tau_6_N_m"',
            "message TorqueCommand12 / TorqueCommand34 / TorqueCommand56 has no signal 'Torque7'",
        ),
        (
            '["TorqueCommand12", "TorqueCommand34", "MotorStatus"]',
            None,
            "command message MotorStatus has no Mode or CycleEcho signal",
        ),
    ],
)
def test_a_wrong_command_set_is_a_mapping_problem(
    tmp_path: Path, command: str | None, signal: str | None, expected: str
) -> None:
    text = mapping_file("payload_arm", variant="classic").read_text(encoding="utf-8")
    if command is not None:
        text = text.replace(
            'command = ["TorqueCommand12", "TorqueCommand34", "TorqueCommand56"]',
            f"command = {command}",
        )
    if signal is not None:
        text = text.replace("[valve_ecu.signals]\n", f"[valve_ecu.signals]\n{signal}\n")
    path = tmp_path / "mapping_classic.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_mapping(path, _protocol(), fmu_path("payload_arm"))
    assert any(expected in p for p in info.value.problems), info.value.problems


def test_an_unknown_variant_is_refused_with_the_known_ones(tmp_path: Path) -> None:
    source = load_scenario(SCENARIO).path
    text = source.read_text(encoding="utf-8").replace('protocol = "classic"', 'protocol = "fd2"')
    path = source.parent / f".test-{time.monotonic_ns()}.toml"  # nominal_urdf is relative
    path.write_text(text, encoding="utf-8")
    try:
        with pytest.raises(ConfigError) as info:
            load_scenario(path)
    finally:
        path.unlink()
    (problem,) = [p for p in info.value.problems if "[run] protocol" in p]
    assert "no protocol variant 'fd2'" in problem
    assert "its variants: classic" in problem


def test_impulses_follow_the_target_model_on_classic_can(impulse: launcher.RunResult) -> None:
    """Aghili Fig 4 at 250 Hz on classic CAN: each pulse's measured velocity peak within 5 %
    of the target model's (6), simulated from the plant's applied wrench, as on CAN FD at
    500 Hz (tests/test_payload_control.py)."""
    result = impulse
    reader = TraceReader(result.trace)
    meta = reader.metadata()["scenario"]
    assert meta["run.protocol"] == "classic"
    m_d = np.diag(
        [float(meta["controller.m_d_kg"])] * 3
        + [float(meta[f"controller.i_d_{a}{a}_kg_m2"]) for a in "xyz"]
    )
    t_truth, _ = reader.series(TRUTH_TOPIC, "f_applied_x_N")
    t_int, _ = reader.series(INTERNALS_TOPIC, "v_x_m_s")
    common, i_truth, i_int = np.intersect1d(t_truth, t_int, return_indices=True)
    assert len(common) == 875  # every cycle's law ran: 3.5 s at 250 Hz
    force = np.column_stack(
        [reader.series(TRUTH_TOPIC, f"f_applied_{a}_N")[1][i_truth] for a in "xyz"]
        + [reader.series(TRUTH_TOPIC, f"m_applied_{a}_N_m")[1][i_truth] for a in "xyz"]
    )
    nu = np.column_stack([reader.series(INTERNALS_TOPIC, n)[1][i_int] for n in VELOCITY_NAMES])
    peaks = pulse_peaks(common, force, nu, m_d, float(meta["controller.damping_time_s"]))
    assert [p["axis"] for p in peaks] == ["v_x_m_s", "w_x_rad_s"]
    for p in peaks:
        assert p["ratio"] == pytest.approx(1.0, abs=0.05), p
    assert result.bridge["commands_accepted"] == 875
    assert result.bridge["partial_command_sets"] == 0


def test_every_frame_is_a_classic_frame_of_at_most_8_bytes(
    impulse: launcher.RunResult, heard: list[can.Message]
) -> None:
    """What went over the bus (a third node listening): classic frames only, none over 8
    bytes, of the classic DBC's messages; per cycle nine sensor frames and the three frames
    of the command set, which echo the same cycle."""
    proto = _protocol()
    assert proto.data_bitrate is None
    assert proto.bitrate == 1_000_000
    assert heard
    assert not any(m.is_fd or m.bitrate_switch for m in heard)
    assert max(len(m.data) for m in heard) <= CLASSIC_MAX_DLC
    names: collections.Counter[str] = collections.Counter()
    echoes: dict[int, collections.Counter[str]] = collections.defaultdict(collections.Counter)
    for msg in heard:
        frame = from_can_message(msg)
        assert frame is not None
        decoded = proto.decode(*frame)
        assert decoded.ok, decoded.detail
        names[decoded.message] += 1
        if decoded.message in COMMAND_SET:
            echoes[int(decoded.signals["CycleEcho"])][decoded.message] += 1
    for name in (*PROTOCOLS["payload_arm_classic"][0], *COMMAND_SET):
        assert names[name] == 100, (name, names[name])  # 0.4 s at 250 Hz
    # each cycle value (mod 256) answered by whole sets: as many of each of the three frames
    assert all(len(set(c.values())) == 1 and len(c) == 3 for c in echoes.values())
    # the trace's own record agrees: no frame longer than 8 bytes
    reader = TraceReader(impulse.trace)
    assert {d["dlc"] for _, _, d in reader.messages([FRAMES_TOPIC])} == {8}


@pytest.fixture(scope="module")
def dropped(tmp_path_factory: pytest.TempPathFactory) -> tuple[BridgeStats, Path, Path]:
    """The classic impulse scenario, short, with every TorqueCommand34 lost on the bridge's
    receive path for ten cycles: the bridge's statistics and the two nodes' traces."""
    scenario = with_overrides(load_scenario(SCENARIO), duration_s=0.6)
    rule = (
        f'bridge_rx = {{ drop_p = 1.0, ids = ["TorqueCommand34"], start_s = {DROP_START_S}, '
        f"stop_s = {DROP_STOP_S}, seed = 3 }}"
    )
    scenario = with_faults(scenario, [rule])
    folder = tmp_path_factory.mktemp("drop")
    traces = (folder / "bridge.mcap", folder / "controller.mcap")
    stats, _ = _run_nodes(scenario, traces, wait_s=0.5)
    return stats, *traces


def test_a_partial_command_set_is_dropped_counted_and_never_applied(
    dropped: tuple[BridgeStats, Path, Path],
) -> None:
    """Each cycle whose TorqueCommand34 was lost (or failed E2E): a partial set, counted and
    recorded, and none of its torques applied, not even those of the two frames that did
    arrive valid: every joint's motor torque over that step is the previous cycle's (the
    ECU holds)."""
    stats, bridge_trace, controller_trace = dropped
    reader = TraceReader(bridge_trace)
    events = [d for _, _, d in reader.messages([EVENTS_TOPIC])]
    lost = [e for e in events if e.get("kind") == "fault_injected"]
    partial = [e["detail"] for e in events if e.get("kind") == "command_set_partial"]
    assert len(lost) >= 9  # the window's cycles
    # the first TorqueCommand34 after the window fails Profile 1's counter check (a gap of
    # 11 > 2: the receiver re-syncs on it), so its cycle's set is partial too
    (resync,) = [e for e in events if e.get("kind") == "frame_dropped"]
    assert resync["detail"]["message"] == "TorqueCommand34"
    assert resync["detail"]["reason"] == "wrong_sequence"
    assert stats.partial_command_sets == len(lost) + 1 == len(partial)
    assert stats.commands_accepted + len(partial) == 150  # 0.6 s at 250 Hz
    assert stats.commands_late == len(partial)
    assert stats.stale_commands == 0
    assert {tuple(e["missing"]) for e in partial} == {("TorqueCommand34",)}
    assert {tuple(e["arrived"]) for e in partial} == {("TorqueCommand12", "TorqueCommand56")}
    assert stats.safe_state_entries == 0  # 40 ms < the 50 ms timeout: held
    cycles = sorted(int(e["cycle"]) for e in partial)
    assert cycles == list(range(cycles[0], cycles[0] + len(cycles)))
    assert cycles[0] == round(DROP_START_S * 250)
    t, _ = reader.series(TRUTH_TOPIC, "tau_motor_1_N_m")
    tau = np.column_stack(
        [reader.series(TRUTH_TOPIC, f"tau_motor_{i}_N_m")[1] for i in range(1, 7)]
    )
    ticks = np.round(t * 250).astype(int)
    row = {k: n for n, k in enumerate(ticks)}
    # truth at tick k+1 shows the torque applied over the step from k: held at a partial set
    for k in cycles:
        np.testing.assert_array_equal(tau[row[k + 1]], tau[row[cycles[0]]])
    # the controller asked for other torques in those cycles (its law kept running)
    t_int, tau1_cmd = TraceReader(controller_trace).series(INTERNALS_TOPIC, "tau_1_n_m")
    asked = {round(x * 250): v for x, v in zip(t_int, tau1_cmd, strict=True)}
    assert any(abs(asked[k] - tau[row[cycles[0]], 0]) > 1e-3 for k in cycles)
    # and the first whole set after the window is applied again
    after = cycles[-1] + 1
    assert not np.array_equal(tau[row[after + 1]], tau[row[cycles[0]]])


# ---- the motor ECU's set rule, frame by frame ----------------------------------------------


class _RecordingPlant:
    """A stand-in FMU: constant outputs; it records the inputs the bridge applies per step."""

    def __init__(self, output_names: list[str]) -> None:
        self.output_names = output_names
        self.applied: list[list[float]] = []
        self._inputs: list[float] = []

    def outputs(self) -> list[float]:
        return [0.0] * len(self.output_names)

    def set_inputs(self, values: list[float]) -> None:
        self._inputs = list(values)

    def step(self) -> None:
        self.applied.append(self._inputs)


def _torques(base: float) -> dict[str, float]:
    return {f"Torque{i}": base + i for i in range(1, 7)}


#: Per cycle, the frames the scripted controller sends: (message, echoed cycle offset,
#: torque base, Mode). Cycle 1 lacks TorqueCommand34; cycle 2 has it echoing cycle 1;
#: cycle 4 has one frame NEUTRAL.
_SCRIPT: dict[int, list[tuple[str, int, float, str]]] = {
    0: [(m, 0, 10.0, "ACTIVE") for m in COMMAND_SET],
    1: [(m, 0, 20.0, "ACTIVE") for m in COMMAND_SET if m != "TorqueCommand34"],
    2: [
        ("TorqueCommand12", 0, 30.0, "ACTIVE"),
        ("TorqueCommand34", -1, 30.0, "ACTIVE"),
        ("TorqueCommand56", 0, 30.0, "ACTIVE"),
    ],
    3: [(m, 0, 40.0, "ACTIVE") for m in COMMAND_SET],
    4: [(m, 0, 50.0, "NEUTRAL" if m == "TorqueCommand56" else "ACTIVE") for m in COMMAND_SET],
}


@pytest.fixture
def channel() -> str:
    return f"hilcan-classic-set-{time.monotonic_ns()}"


def test_the_motor_ecu_applies_only_whole_sets_of_the_same_cycle(channel: str) -> None:
    proto = _protocol()
    mapping = load_mapping(
        mapping_file("payload_arm", variant="classic"), proto, fmu_path("payload_arm")
    )
    plant = _RecordingPlant(mapping.fmu_sensor_outputs)
    bridge_bus = can.Bus(interface="virtual", channel=channel)
    controller_bus = can.Bus(interface="virtual", channel=channel)
    bridge = Bridge(
        plant,  # type: ignore[arg-type]
        proto,
        mapping,
        bridge_bus,
        dt_s=0.004,
        lockstep_wait_s=0.3,
        lockstep_retry_s=0.3,
    )
    stats: list[object] = []
    worker = threading.Thread(target=lambda: stats.append(bridge.run(len(_SCRIPT))))
    senders = {m: proto.sender(m) for m in COMMAND_SET}
    sensors = set(PROTOCOLS["payload_arm_classic"][0])
    try:
        worker.start()
        for cycle, frames in _SCRIPT.items():
            seen = 0
            while seen < len(sensors):  # the whole sensor set of this cycle
                msg = controller_bus.recv(timeout=5.0)
                assert msg is not None, f"no sensor set for cycle {cycle}"
                decoded = proto.decode(msg.arbitration_id, bytes(msg.data))
                if decoded.message in sensors:
                    assert int(decoded.signals["Cycle"]) == cycle
                    seen += 1
            for name, offset, base, mode in frames:
                values = {"Mode": mode, "CycleEcho": (cycle + offset) % 256}
                values.update(
                    {
                        s: v
                        for s, v in _torques(base).items()
                        if s in proto.message(name).payload_signals
                    }
                )
                controller_bus.send(to_can_message(*senders[name].encode(values)))
        worker.join(timeout=10.0)
        assert not worker.is_alive()
    finally:
        bridge.stop()
        worker.join(timeout=5.0)
        bridge_bus.shutdown()
        controller_bus.shutdown()
    full = [10.0 + i for i in range(1, 7)]
    assert plant.applied[0] == full
    assert plant.applied[1] == full  # partial: 12 and 56 of cycle 1 not applied, held
    assert plant.applied[2] == full  # mixed: 34 echoes cycle 1, the set of 2 is partial
    assert plant.applied[3] == [40.0 + i for i in range(1, 7)]
    assert plant.applied[4] == [0.0] * 6  # one frame NEUTRAL: the whole set neutral
    (run,) = stats
    assert run.partial_command_sets == 2  # type: ignore[attr-defined]
    assert run.stale_commands == 1  # type: ignore[attr-defined]
    assert run.commands_accepted == 3  # type: ignore[attr-defined]
    assert run.commands_late == 2  # type: ignore[attr-defined]
    assert not run.drops  # type: ignore[attr-defined]  # every frame passed E2E
