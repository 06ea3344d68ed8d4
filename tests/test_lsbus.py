"""The FMI-LS-BUS network FMU (can_bridge/lsbus_fmu.py, plant_fmu/lsbus/) and its host
(can_bridge/lsbus.py): ``fmpy validate`` accepts it, FMPy's FMI 3 API drives its clocks
and binaries, its ECUs do what the bridge's Python ECUs do (E2E, timeout, safe state, the
bus notifications of the standard), and a lockstep run gives the trace ``hilcan run`` gives.
"""

from __future__ import annotations

import dataclasses
import shutil
import struct
import subprocess
import sys
import threading
import time
import xml.etree.ElementTree as ET
import zipfile
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest
from test_cosim import netns_prefix

from can_bridge.bus import BusConfig
from can_bridge.lsbus import (
    OP_CAN_TRANSMIT,
    OP_CONFIGURATION,
    OP_FORMAT_ERROR,
    LsBusNode,
    arbitration_lost,
    bus_error,
    can_transmit,
    confirm,
    find_terminal,
    operations,
)
from can_bridge.lsbus_fmu import export_lsbus_fmu
from can_bridge.protocol import load_protocol
from can_bridge.rt import tick_ns
from can_bridge.runner import run_bridge
from can_bridge.scenario import with_bus_timing
from can_bridge.trace import FRAMES_TOPIC, TRUTH_TOPIC, TraceReader
from can_bridge.wire import WIRE_TOPIC as WIRE
from controller.runner import run_controller
from hilcan import launcher
from hilcan.errors import ConfigError, FmuError
from hilcan.scenario import load_scenario

#: Plant time of the lockstep comparison, s: past the first pulse edge of ``pulsed`` (1.5 s).
COMPARE_S = 2.0
DT_S = 1 / 300


@pytest.fixture(scope="module")
def fmu(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.fail("a C compiler is needed (gcc; .ci/run installs it)")
    return export_lsbus_fmu("stick_cylinder", tmp_path_factory.mktemp("lsbus"))


class Driver:
    """The network FMU under FMPy's FMI 3.0 API, with the importer's side written out."""

    def __init__(self, fmu: Path, *, notifications: bool = False) -> None:
        from fmpy import extract, read_model_description
        from fmpy.fmi3 import FMU3Slave

        md = read_model_description(str(fmu))
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.terminal = find_terminal(fmu)
        self.slave = FMU3Slave(
            guid=md.guid,
            unzipDirectory=extract(str(fmu)),
            modelIdentifier=md.coSimulation.modelIdentifier,
            instanceName="test",
        )
        self.slave.instantiate(eventModeUsed=True)
        self.slave.setBoolean([self.terminal.bus_notifications], [notifications])
        self.slave.setFloat64([self.vr["cycle_period_s"]], [DT_S])
        self.slave.enterInitializationMode(startTime=0.0)
        self.slave.exitInitializationMode()  # Event Mode, with the sensor set of cycle 0
        self.tick = 0

    def tx(self) -> list:
        """Tx_Clock and Tx_Data of this event: the operations sent (none if no tick)."""
        (ticked,) = self.slave.getClock([self.terminal.tx_clock])
        if not ticked:
            return []
        (buffer,) = self.slave.getBinary([self.terminal.tx_data])
        return list(operations(buffer))

    def rx(self, *ops: bytes) -> None:
        self.slave.setClock([self.terminal.rx_clock], [True])
        self.slave.setBinary([self.terminal.rx_data], [b"".join(ops)])

    def step(self) -> bool:
        """Leave the event, step one cycle, enter the next event; eventHandlingNeeded."""
        self.slave.updateDiscreteStates()
        self.slave.enterStepMode()
        needed, _, _, _ = self.slave.doStep(self.tick * DT_S, DT_S)
        self.tick += 1
        self.slave.enterEventMode()
        return needed

    def int(self, name: str) -> int:
        return int(self.slave.getInt32([self.vr[name]])[0])

    def real(self, name: str) -> float:
        return float(self.slave.getFloat64([self.vr[name]])[0])

    def close(self) -> None:
        self.slave.terminate()
        self.slave.freeInstance()


@pytest.fixture
def driver(fmu: Path) -> Iterator[Driver]:
    d = Driver(fmu)
    yield d
    d.close()


def _frames(ops: list) -> list[tuple[int, bytes]]:
    return [(op.arbitration_id, op.data) for op in ops if op.op_code == OP_CAN_TRANSMIT]


def test_fmpy_validate_accepts_it_and_it_carries_one_can_terminal(fmu: Path) -> None:
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(fmu)) == []
    with zipfile.ZipFile(fmu) as z:
        names = set(z.namelist())
        terminals = ET.fromstring(z.read("terminalsAndIcons/terminalsAndIcons.xml"))
        md = ET.fromstring(z.read("modelDescription.xml"))
        manifest = z.read("extra/org.fmi-standard.fmi-ls-bus/fmi-ls-manifest.xml").decode()
    assert md.get("fmiVersion") == "3.0"
    assert {"sources/fmi3LsBusCan.h", "sources/model.c", "sources/hc_e2e.c"} <= names
    assert 'isBusSimulationFMU="false"' in manifest
    (bus,) = terminals.find("Terminals")  # exactly one network
    assert bus.get("terminalKind") == "org.fmi-ls-bus.network-terminal"
    assert bus.get("matchingRule") == "org.fmi-ls-bus.transceiver"
    members = {
        m.get("memberName"): m.get("variableName") for m in bus.findall("TerminalMemberVariable")
    }
    (config,) = bus.findall("Terminal")
    assert config.get("terminalKind") == "org.fmi-ls-bus.network-terminal.configuration"
    assert set(members) == {"Tx_Data", "Tx_Clock", "Rx_Data", "Rx_Clock"}
    by_name = {v.get("name"): v for v in md.find("ModelVariables")}
    for member in ("Tx_Data", "Rx_Data"):
        v = by_name[members[member]]
        assert v.tag == "Binary"
        assert v.get("mimeType") == 'application/org.fmi-standard.fmi-ls-bus.can; version="1.0.0"'
        assert by_name[members[member.replace("Data", "Clock")]].get("valueReference") == v.get(
            "clocks"
        )
    assert by_name[members["Tx_Clock"]].get("intervalVariability") == "triggered"


def test_fmpy_compile_rebuilds_it_from_its_sources(fmu: Path, tmp_path: Path) -> None:
    """The FMU carries its sources and buildDescription.xml: ``fmpy compile`` (CMake) makes
    a binary that sends the very frames the exported one sends."""
    if shutil.which("cmake") is None:
        pytest.fail("cmake is needed (.ci/run installs it)")
    rebuilt = tmp_path / fmu.name
    shutil.copy2(fmu, rebuilt)
    with zipfile.ZipFile(rebuilt) as z:
        original_binary = z.read(f"binaries/x86_64-linux/{fmu.stem}.so")
    proc = subprocess.run(
        [sys.executable, "-m", "fmpy", "compile", str(rebuilt)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    with zipfile.ZipFile(rebuilt) as z:
        assert z.read(f"binaries/x86_64-linux/{fmu.stem}.so") != original_binary  # replaced
    sent = []
    for path in (fmu, rebuilt):
        d = Driver(path)
        try:
            frames = []
            for _ in range(5):
                frames += _frames(d.tx())
                d.step()
            sent.append(frames)
        finally:
            d.close()
    assert len(sent[0]) >= 10
    assert sent[0] == sent[1]


def test_the_sensor_ecu_broadcasts_e2e_protected_frames_each_cycle(driver: Driver) -> None:
    protocol = load_protocol("stick_cylinder")
    first = driver.tx()
    config = [op for op in first if op.op_code == OP_CONFIGURATION]
    assert len(config) == 2  # the bit rate, and retransmission on lost arbitration
    kind, baud = struct.unpack_from("<BI", config[0].raw, 8)
    assert (kind, baud) == (1, protocol.bitrate)
    receivers = {m: protocol.receiver(m) for m in ("StickSensors", "StickPressures")}
    for cycle in range(3):
        frames = _frames(first if cycle == 0 else driver.tx())
        names = [protocol.lookup(i).spec.name for i, _ in frames]
        assert names[:2] == ["StickSensors", "StickPressures"]
        for arb_id, data in frames[:2]:
            result = receivers[protocol.lookup(arb_id).spec.name].check(arb_id, data)
            assert result.ok, result  # CRC, counter sequence, ranges: the controller's check
            assert result.signals["Cycle"] == cycle
        extension = receivers["StickSensors"]
        assert extension.accepted == cycle + 1
        assert driver.step()  # a new sensor set: eventHandlingNeeded


def _command(protocol, sender, echo: int, spool_v: float) -> tuple[int, bytes]:
    return sender.encode({"Mode": "ACTIVE", "CycleEcho": echo, "SpoolCommand": spool_v})


def test_the_valve_ecu_checks_applies_and_times_out_to_neutral(driver: Driver) -> None:
    protocol = load_protocol("stick_cylinder")
    sender = protocol.sender("ValveCommand")
    status = protocol.receiver("ValveStatus")

    def names(signal: str, result) -> str:
        return protocol.message("ValveStatus").choices(signal)[int(result.signals[signal])]

    driver.tx()
    driver.rx(can_transmit(*_command(protocol, sender, 0, 1.25)))
    driver.step()
    assert driver.real("u_V") == 1.25
    assert driver.int("commands_accepted") == 1
    assert driver.int("valve_state") == 1  # DEVICE_ACTIVE
    # a corrupt CRC, a foreign source address and a stale echo: dropped, the valve holds
    arb_id, data = _command(protocol, sender, 1, 2.0)
    bad = bytes([data[0] ^ 0xFF]) + data[1:]
    foreign = (arb_id & ~0xFF) | 0x55
    stale = _command(protocol, sender, 0, 3.0)
    driver.tx()
    driver.rx(can_transmit(arb_id, bad), can_transmit(foreign, data), can_transmit(*stale))
    driver.step()
    assert driver.int("frames_dropped") == 2
    assert driver.int("commands_stale") == 1
    assert driver.int("commands_missing") == 1  # cycle 1 ended with no command applied
    assert driver.real("u_V") == 1.25
    # no valid command for command_timeout_s (50 ms = 15 cycles at 300 Hz): neutral
    states = []
    for _ in range(16):
        for arb, payload in _frames(driver.tx()):
            if protocol.lookup(arb).spec.name == "ValveStatus":
                r = status.check(arb, payload)
                assert r.ok
                states.append((driver.tick, names("State", r), names("FaultReason", r)))
        driver.step()
    assert driver.real("u_V") == 0.0
    assert driver.int("valve_state") == 2  # FAULT_DISABLED
    assert driver.int("safe_state_entries") == 1
    # reported on the bus with the reason of the last command rejected (node.py's rule):
    # the foreign source address; sent at the first event after the step that entered it
    # (the valid command of cycle 0, then 15 cycles without one)
    fault = [(t, r) for t, s, r in states if s == "FAULT_DISABLED"]
    assert fault[0] == (16, "SOURCE_ADDRESS")


def test_bus_notifications_arbitration_lost_and_bus_errors_resend(fmu: Path) -> None:
    d = Driver(fmu, notifications=True)
    try:
        first = _frames(d.tx())
        sensors_id = first[0][0]
        d.rx(arbitration_lost(sensors_id), *(confirm(i) for i, _ in first[1:]))
        d.step()
        again = _frames(d.tx())
        assert [i for i, _ in again].count(sensors_id) == 2  # lost one first, then cycle 1's
        assert again[0] == first[0]  # the very frame (same counter, same CRC)
        d.rx(bus_error(sensors_id, is_sender=True), *(confirm(i) for i, _ in again[1:]))
        d.step()
        third = _frames(d.tx())
        assert third[0] == again[0]
        assert d.int("arbitration_lost") == 1
        assert d.int("bus_errors") == 1
        assert d.int("frames_confirmed") == len(first) - 1 + len(again) - 1
        unknown = b"\x99\x00\x00\x00\x08\x00\x00\x00"  # an operation this FMU does not know
        d.rx(unknown)
        assert d.int("format_errors") == 1
        d.step()  # answered by a Format Error operation that carries it
        (answer,) = [op for op in d.tx() if op.op_code == OP_FORMAT_ERROR]
        assert struct.unpack_from("<H", answer.raw, 8)[0] == len(unknown)
        assert answer.raw[10:] == unknown
    finally:
        d.close()


@pytest.mark.parametrize("event_mode", [False, True])
def test_fmpy_simulate_runs_it_but_carries_no_frames(fmu: Path, event_mode: bool) -> None:
    """What ``fmpy.simulate_fmu`` drives (docs/ls-bus.md): it steps the FMU and, with
    ``use_event_mode``, enters Event Mode when the FMU asks, but it reads no clock and no
    binary: the frames go nowhere, no command comes, the valve stays NOT_READY."""
    import fmpy

    result = fmpy.simulate_fmu(
        str(fmu),
        stop_time=0.5,
        step_size=DT_S,
        output_interval=DT_S,
        use_event_mode=event_mode,
        output=["extension_m", "u_V", "valve_state", "tx_overflow", "frames_confirmed"],
    )
    last = result[-1]
    assert last["time"] == pytest.approx(0.5)
    assert last["valve_state"] == 0  # NOT_READY: no command ever came
    assert np.all(result["u_V"] == 0.0)  # neutral throughout
    assert last["extension_m"] == pytest.approx(0.2, abs=1e-3)  # l_init_m: at rest
    if event_mode:  # each event published the cycle's frames (to nobody): none piled up
        assert last["tx_overflow"] == 0
        assert last["frames_confirmed"] == 2 * 151 + 6  # two sensor frames a cycle + status
    else:  # no event ever: the send queue fills and drops its oldest frames, counted
        assert last["tx_overflow"] > 0
        assert last["frames_confirmed"] == 0


def test_a_bad_parameter_is_one_fmu_error_naming_the_call(fmu: Path) -> None:
    protocol = load_protocol("stick_cylinder")
    bus = can.Bus(interface="virtual", channel=f"lsbus-bad-{time.monotonic_ns()}")
    try:
        with pytest.raises(FmuError, match="fmi3SetFloat64") as caught:
            LsBusNode(fmu, bus, protocol, "ValveCommand", "ValveStatus", dt_s=DT_S,
                      parameters={"stroke_m": -1.0})  # fmt: skip
        assert caught.value.function == "fmi3SetFloat64"
        with pytest.raises(ConfigError, match="no variable 'strok_m'"):
            LsBusNode(fmu, bus, protocol, "ValveCommand", "ValveStatus", dt_s=DT_S,
                      parameters={"strok_m": 1.0})  # fmt: skip
    finally:
        bus.shutdown()


def _short(name: str, duration_s: float):
    scenario = load_scenario(name)
    return dataclasses.replace(
        scenario, run=dataclasses.replace(scenario.run, duration_s=duration_s)
    )


def _run_hosted(scenario, fmu: Path, out: Path) -> tuple[Path, Path, object]:
    """The controller (thread) and the hosted network FMU on one virtual bus."""
    channel = f"lsbus-{time.monotonic_ns()}"
    bridge_bus = can.Bus(interface="virtual", channel=channel)
    controller_bus = can.Bus(interface="virtual", channel=channel)
    ready = threading.Event()
    errors: list[BaseException] = []

    def controller() -> None:
        try:
            run_controller(
                scenario,
                controller_bus,
                out / "controller.mcap",
                max_cycles=scenario.n_ticks,
                idle_exit_s=None,
                sensor_timeout_s=2.0,
                on_ready=lambda _node: ready.set(),
            )
        except BaseException as exc:  # reported below
            errors.append(exc)
            ready.set()

    thread = threading.Thread(target=controller, daemon=True)
    thread.start()
    try:
        assert ready.wait(30.0)
        stats = run_bridge(scenario, bridge_bus, out / "bridge.mcap", ls_bus_fmu=fmu)
        thread.join(30.0)
    finally:
        bridge_bus.shutdown()
        controller_bus.shutdown()
    assert not errors, errors
    return out / "bridge.mcap", out / "controller.mcap", stats


def test_a_hosted_run_gives_the_trace_of_hilcan_run(fmu: Path, tmp_path: Path) -> None:
    scenario = _short("pulsed", COMPARE_S)
    reference = launcher.run(scenario, BusConfig(), tmp_path / "ref.mcap", show_progress=False)
    bridge_path, controller_path, stats = _run_hosted(scenario, fmu, tmp_path)
    n = scenario.n_ticks
    assert stats.cycles == n
    assert stats.commands_accepted == n
    assert stats.commands_late == 0
    ref = TraceReader(reference.trace)
    hosted = {"bridge": TraceReader(bridge_path), "controller": TraceReader(controller_path)}
    # the ideal bus has no wire delay: equal to the bit, at equal plant times
    for node, topic, signal in [
        ("controller", "/can/decoded/StickSensors", "Extension"),
        ("controller", "/can/decoded/StickSensors", "LoadPinForce"),
        ("controller", "/can/decoded/StickPressures", "PressureB"),
        ("controller", "/can/decoded/ValveStatus", "AppliedSpool"),
        ("controller", "/controller/internals", "l0_m"),
        ("bridge", "/can/decoded/ValveCommand", "SpoolCommand"),
        ("bridge", TRUTH_TOPIC, "extension_m"),
        ("bridge", TRUTH_TOPIC, "load_pin_force_N"),
    ]:
        t_ref, v_ref = ref.series(topic, signal)
        t_ls, v_ls = hosted[node].series(topic, signal)
        assert len(t_ref) > 0, (topic, signal)
        assert np.array_equal(t_ref, t_ls), (topic, signal)
        assert np.array_equal(v_ref, v_ls), (topic, signal)
    # the pulse moved the cylinder: the comparison covers a response, not a rest
    _, extension = ref.series(TRUTH_TOPIC, "extension_m")
    assert np.ptp(extension) > 1e-3
    # every frame, both ways, in the same order with the same bytes
    for node in ("bridge", "controller"):
        frames_ref = [
            (d["direction"], d["id"], bytes(d["data"]))
            for _, _, d in ref.messages([FRAMES_TOPIC])
            if d["node"] == node
        ]
        frames_ls = [
            (d["direction"], d["id"], bytes(d["data"]))
            for _, _, d in hosted[node].messages([FRAMES_TOPIC])
        ]
        assert len(frames_ref) > 3 * n
        assert frames_ls == frames_ref, node


def test_on_the_wire_model_a_hosted_run_keeps_the_wire_delays(fmu: Path, tmp_path: Path) -> None:
    """With the bus's timing (``--bus-timing exact``, 250 kbit/s) the host hands the frames
    over at their modelled arrival, mid-step: the plant, the decoded signals and each
    command's latency are those of ``hilcan run --bus-timing``; on the wire only the status
    frame of the valve's first state change goes one cycle later (sent by the FMU at its
    next communication point, not mid-cycle), and the ControllerStatus behind it waits."""
    scenario = with_bus_timing(_short("pulsed", COMPARE_S), "exact", None)
    reference = launcher.run(scenario, BusConfig(), tmp_path / "ref.mcap", show_progress=False)
    bridge_path, controller_path, stats = _run_hosted(scenario, fmu, tmp_path)
    ref = TraceReader(reference.trace)
    hosted = {"bridge": TraceReader(bridge_path), "controller": TraceReader(controller_path)}
    for node, topic, signal in [
        ("controller", "/can/decoded/StickSensors", "Extension"),
        ("controller", "/controller/internals", "l0_m"),
        ("bridge", TRUTH_TOPIC, "extension_m"),
        ("bridge", TRUTH_TOPIC, "load_pin_force_N"),
    ]:
        t_ref, v_ref = ref.series(topic, signal)
        t_ls, v_ls = hosted[node].series(topic, signal)
        assert np.array_equal(t_ref, t_ls), (topic, signal)
        assert np.array_equal(v_ref, v_ls), (topic, signal)
    # the wire delayed each command by its frames' bits: 2 sensor frames + the command
    assert len(stats.latency_s) == scenario.n_ticks
    assert min(stats.latency_s) > 1e-3
    assert stats.as_dict()["latency_max_s"] == reference.bridge["latency_max_s"]
    assert stats.as_dict()["latency_p50_s"] == reference.bridge["latency_p50_s"]
    wire_ref = [(d["message"], d["start_ns"], d["end_ns"]) for _, _, d in ref.messages([WIRE])]
    wire_ls = [
        (d["message"], d["start_ns"], d["end_ns"]) for _, _, d in hosted["bridge"].messages([WIRE])
    ]
    assert len(wire_ref) == len(wire_ls)
    moved = sorted(set(wire_ref) - set(wire_ls))
    assert [m for m, _, _ in moved] == ["ControllerStatus", "ValveStatus"]
    assert all(start < tick_ns(2, DT_S) for _, start, _ in moved)  # the first two cycles only


@pytest.mark.slow
def test_hilcan_bridge_hosts_it_across_two_processes(fmu: Path, tmp_path: Path) -> None:
    """``hilcan bridge --ls-bus-fmu`` and ``hilcan-controller`` as two processes on
    udp_multicast, in a private network namespace."""
    duration = 1.0
    n = round(duration * 300)
    common = ["--scenario", "pulsed", "--duration", repr(duration), "--interface", "udp_multicast"]
    controller = [sys.executable, "-m", "controller", *common, "--trace", "controller.mcap"]
    controller += ["--max-cycles", str(n), "--idle-exit", "5", "--ready", "--mode", "lockstep"]
    bridge = [sys.executable, "-m", "hilcan", "bridge", *common, "--trace", "bridge.mcap"]
    bridge += ["--ls-bus-fmu", str(fmu), "--progress", "none"]
    script = (
        f"{' '.join(controller)} > controller.out 2>&1 & "
        "for i in $(seq 300); do grep -q ready controller.out && break; sleep 0.1; done; "
        f"{' '.join(bridge)} && wait"
    )
    proc = subprocess.run(
        [*netns_prefix(), "sh", "-c", script],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:] + (tmp_path / "controller.out").read_text()
    bridge_trace = TraceReader(tmp_path / "bridge.mcap")
    t, _ = bridge_trace.series(TRUTH_TOPIC, "extension_m")
    assert len(t) == n
    t_cmd, _ = bridge_trace.series("/can/decoded/ValveCommand", "SpoolCommand")
    assert len(t_cmd) >= 0.95 * n  # the controller answered (nearly) every cycle
    controller_trace = TraceReader(tmp_path / "controller.mcap")
    t_s, _ = controller_trace.series("/can/decoded/StickSensors", "Extension")
    assert len(t_s) >= 0.95 * n
