"""Assemble and run the bridge node from a scenario: the FMU, the protocol, the
checked mapping, the bus and the trace. Used by ``python -m can_bridge``
(``hilcan bridge``) and by the launcher's embedded mode."""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path

import can

from can_bridge.bus import BusConfig, close_node_io, open_bus
from can_bridge.faults import mute_tx, silences, wrap_rx
from can_bridge.mapping import Mapping, load_mapping
from can_bridge.node import Bridge, BridgeStats
from can_bridge.pacedbus import PacedBus
from can_bridge.protocol import Protocol, load_protocol
from can_bridge.protocol.secoc import secure_protocol
from can_bridge.scenario import Scenario
from can_bridge.timedbus import TimedBus, WireLog, bitrates, fit_problem, run_traffic, timed_bus
from can_bridge.trace import TraceWriter
from can_bridge.wire import Wire
from hilcan import __version__
from hilcan.errors import FmuError
from plant_fmu import fmu_path, load_plant
from plant_fmu.runtime import PlantInstance, fmu_variables

log = logging.getLogger(__name__)


def prepare(scenario: Scenario, fmu: str | Path | None = None) -> tuple[Path, Protocol, Mapping]:
    """Everything checkable before a bus is opened: FMU, DBC, mapping (the shipped plant's,
    or the user's machine folder's)."""
    machine = scenario.machine
    if machine is not None:
        fmu_file = Path(fmu) if fmu else machine.fmu
        protocol = secure_protocol(load_protocol(machine.protocol), scenario.security)
        mapping = load_mapping(machine.mapping, protocol, fmu_file)
        for warning in mapping.warnings:
            log.warning("%s", warning)
        return fmu_file, protocol, mapping
    fmu_file = Path(fmu) if fmu else fmu_path(scenario.run.plant)
    protocol = secure_protocol(load_protocol(scenario.run.plant), scenario.security)
    mapping = load_mapping(scenario.run.plant, protocol, fmu_file)
    return fmu_file, protocol, mapping


def _variables(scenario: Scenario, fmu_file: Path, causality: str) -> list[str]:
    """The plant's variables of one causality: from ``plant.toml``, or the user's FMU."""
    if scenario.machine is None:
        return [v.name for v in load_plant(scenario.run.plant).by_causality(causality)]
    kinds = ("Real", "Boolean") if causality == "output" else ("Real",)
    return [v.name for v in fmu_variables(fmu_file) if v.causality == causality and v.type in kinds]


def run_bridge(
    scenario: Scenario,
    bus: can.BusABC | BusConfig,
    trace_path: Path | None,
    *,
    fmu: str | Path | None = None,
    n_cycles: int | None = None,
    lockstep_wait_s: float = 1.0,
    progress: Callable[[int, int], None] | None = None,
    on_ready: Callable[[Bridge], None] | None = None,
    rt_priority: int | None = None,
) -> BridgeStats:
    """Run the bridge for the scenario (``n_cycles`` defaults to its duration)."""
    fmu_file, protocol, mapping = prepare(scenario, fmu)
    outputs = _variables(scenario, fmu_file, "output")
    owns_bus = isinstance(bus, BusConfig)
    fd = getattr(protocol, "data_bitrate", None) is not None
    the_bus = open_bus(bus, fd=fd) if isinstance(bus, BusConfig) else bus
    trace = (
        TraceWriter.for_mode(trace_path, scenario.run.mode.value, profile="hilcan")
        if trace_path
        else None
    )
    nodes: list[Bridge] = []  # the bridge, once built: the fault clock and time stamps

    def on_fault(kind: str, detail: dict[str, object]) -> None:
        log.debug("bridge rx fault %s %s", kind, detail)
        if timed is not None:  # a lost or corrupt frame: an error frame on the wire
            timed.fault(kind, int(detail["id"]))  # type: ignore[call-overload]
        if trace is not None and nodes:
            trace.event(nodes[0].now_ns(), "fault_injected", {"fault": kind, **detail})

    _report_fit(scenario, protocol, mapping)
    timed, wire_log = _timed_bus(scenario, the_bus, protocol, mapping, nodes, trace)
    paced, paced_log = _paced_bus(scenario, the_bus, protocol, owns_bus)
    inner = timed or paced or the_bus
    node_bus = wrap_rx(
        inner,
        scenario.faults.bridge_rx,
        protocol,
        on_fault,
        clock=lambda: nodes[0].tick * scenario.dt_s if nodes else 0.0,
        close_inner=owns_bus or inner is not the_bus,
    )
    node_bus = mute_tx(  # [faults] rogue silence entries: this node sends nothing
        node_bus,
        silences(scenario.faults.rogue, "bridge"),
        on_fault,
        clock=lambda: nodes[0].tick * scenario.dt_s if nodes else 0.0,
        close_inner=owns_bus or node_bus is not the_bus,
    )
    try:
        with PlantInstance(
            fmu_file,
            scenario.dt_s,
            mapping.fmu_inputs,
            outputs,
            dict(scenario.plant_parameters),
            instance_name="bridge",
        ) as plant:
            if trace is not None:
                trace.metadata(
                    "bridge",
                    {
                        "hilcan": __version__,
                        "fmu": str(fmu_file),
                        "fmu_guid": plant.guid,
                        "mode": scenario.run.mode.value,
                        "dt_s": repr(scenario.dt_s),
                    },
                )
                params = {
                    name: repr(plant.get(name))
                    for name in _variables(scenario, fmu_file, "parameter")
                }
                trace.metadata("plant_parameters", params)
                trace.attach(protocol.path.name, protocol.path.read_bytes(), "text/x-dbc")
                trace.attach(mapping.path.name, mapping.path.read_bytes(), "application/toml")
                trace.attach(scenario.path.name, scenario.source_text.encode(), "application/toml")
            bridge = Bridge(
                plant,
                protocol,
                mapping,
                node_bus,
                mode=scenario.run.mode.value,
                dt_s=scenario.dt_s,
                command_timeout_s=scenario.bridge.command_timeout_s,
                lockstep_wait_s=lockstep_wait_s,
                rt_priority=rt_priority,
                trace=trace,
            )
            bridge.timed = timed
            nodes.append(bridge)
            if on_ready is not None:
                on_ready(bridge)
            try:
                stats = bridge.run(scenario.n_ticks if n_cycles is None else n_cycles, progress)
            except FmuError as exc:  # the trace keeps why it ends here, and when
                if trace is not None:
                    detail = {"function": exc.function, "status": exc.status, "message": str(exc)}
                    trace.event(bridge.now_ns(), "fmu_error", detail)
                raise
            if trace is not None:
                summary = {**stats.as_dict(), "trace_dropped": trace.dropped}
                if timed is not None and wire_log is not None:
                    summary["bus"] = _finish_wire(timed, wire_log, bridge)
                if paced is not None and paced_log is not None:
                    summary["bus"] = _paced_summary(paced, paced_log, bridge)
                trace.metadata("bridge_summary", {"json": json.dumps(summary)})
            return stats
    finally:
        close_node_io(trace, node_bus, the_bus, owns_bus)


# ---- the wire model (lockstep with the bus's timing) ---------------------------------


def _timed_bus(
    scenario: Scenario,
    bus: can.BusABC,
    protocol: Protocol,
    mapping: Mapping,
    nodes: list[Bridge],
    trace: TraceWriter | None,
) -> tuple[TimedBus | None, WireLog | None]:
    """The bridge's bus on the wire model when the scenario asks for the bus's timing in
    lockstep (see :mod:`can_bridge.timedbus`); ``(None, None)`` otherwise."""
    if not scenario.bus.enabled or scenario.run.mode.value != "lockstep":
        return None, None  # realtime: _paced_bus
    return timed_bus(
        bus,
        scenario.bus,
        protocol,
        [s.message for s in mapping.sensors],
        mapping.command,
        lambda: nodes[0].now_ns() if nodes else 0,
        trace,
    )


def _report_fit(scenario: Scenario, protocol: Protocol, mapping: Mapping) -> None:
    """Before a run with the bus's timing: warn when its frames cannot fit the bitrate at
    its rate (from the DBC and the rates, worst-case stuffing)."""
    if not scenario.bus.enabled:
        return
    traffic = run_traffic(
        protocol,
        scenario.dt_s,
        [s.message for s in mapping.sensors],
        mapping.command,
        {  # the status messages (and any other) at their DBC cycle times
            m.name: m.cycle_time_us / 1e6
            for m in protocol.messages
            if m.name != mapping.command and m.name not in {s.message for s in mapping.sensors}
        },
    )
    nominal, data = bitrates(scenario.bus, protocol)
    problem = fit_problem(traffic, nominal, data, scenario.run.rate_hz)
    if problem is not None:
        log.warning("%s", problem)


def _paced_bus(
    scenario: Scenario, bus: can.BusABC, protocol: Protocol, owns_bus: bool
) -> tuple[PacedBus | None, WireLog | None]:
    """Realtime with the bus's timing: the bridge's frames, both ways, released at the
    times the wire model gives on the wall clock (see :mod:`can_bridge.pacedbus`)."""
    if not scenario.bus.enabled or scenario.run.mode.value != "realtime":
        return None, None
    nominal, data = bitrates(scenario.bus, protocol)
    wire_log = WireLog(protocol, None)  # recorded off the loop: figures for the summary
    paced = PacedBus(
        bus, Wire(nominal, data, scenario.bus.timing), on_done=wire_log, close_inner=owns_bus
    )
    return paced, wire_log


def _paced_summary(paced: PacedBus, wire_log: WireLog, bridge: Bridge) -> dict[str, object]:
    """The realtime run's bus figures, and how late the host released the frames."""
    summary = wire_log.summary(paced.wire, round(bridge.stats.wall_s * 1e9))
    late = sorted(paced.release_late_ns)
    if late:
        summary["release_late_p50_us"] = late[len(late) // 2] / 1e3
        summary["release_late_p99_us"] = late[min(len(late) - 1, round(0.99 * len(late)))] / 1e3
    summary["commands_applied"] = bridge.stats.commands_accepted
    return summary


def _finish_wire(timed: TimedBus, wire_log: WireLog, bridge: Bridge) -> dict[str, object]:
    """Carry what is still queued; the run's bus figures (for its summary)."""
    timed.finish()
    summary = wire_log.summary(timed.wire, bridge.stats.cycles * round(bridge.dt_s * 1e9))
    # commands the valve took in the run (an overloaded bus delivers some only after it)
    summary["commands_applied"] = len(bridge.stats.latency_s)
    return summary
