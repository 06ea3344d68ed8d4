"""Assemble and run the bridge node from a scenario: the FMU, the protocol, the
checked mapping, the bus and the trace. Used by ``python -m can_bridge``
(``hilcan bridge``) and by the launcher's embedded mode."""

from __future__ import annotations

import logging
from collections.abc import Callable
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Literal

import can

from can_bridge.bus import BusConfig
from can_bridge.busfaults import silences
from can_bridge.machines import machine_dir
from can_bridge.mapping import Mapping, load_mapping
from can_bridge.node import Bridge, BridgeStats
from can_bridge.pacedbus import PacedBus
from can_bridge.protocol import Protocol, load_protocol
from can_bridge.protocol.secoc import secure_protocol
from can_bridge.scenario import Scenario
from can_bridge.skeleton import LateClock, NodeIO
from can_bridge.timedbus import TimedBus, WireLog, bitrates, fit_problem, run_traffic, timed_bus
from can_bridge.trace import TraceWriter
from can_bridge.trace.view3d import VIEW_FILE, View3D, load_view, record_view, view_every
from can_bridge.wire import Wire
from hilcan import __version__
from hilcan.errors import ConfigError, FmuError
from plant_fmu import fmu_path, load_plant
from plant_fmu.runtime import PlantInstance, fmu_variables

log = logging.getLogger(__name__)


def prepare(scenario: Scenario, fmu: str | Path | None = None) -> tuple[Path, Protocol, Mapping]:
    """Everything checkable before a bus is opened: FMU, DBC, mapping (the shipped plant's,
    its protocol variant's (``[run] protocol``), or the user's machine folder's)."""
    machine = scenario.machine
    if machine is not None:
        fmu_file = Path(fmu) if fmu else machine.fmu
        protocol = secure_protocol(load_protocol(machine.protocol), scenario.security)
        mapping = load_mapping(machine.mapping, protocol, fmu_file)
        for warning in mapping.warnings:
            log.warning("%s", warning)
        machine_view(scenario, fmu_file)  # checked before a bus is opened too
        return fmu_file, protocol, mapping
    fmu_file = Path(fmu) if fmu else fmu_path(scenario.run.plant)
    protocol = secure_protocol(load_protocol(scenario.protocol_source), scenario.security)
    mapping = load_mapping(scenario.run.plant, protocol, fmu_file, scenario.run.protocol)
    machine_view(scenario, fmu_file)
    return fmu_file, protocol, mapping


def machine_view(scenario: Scenario, fmu_file: Path) -> View3D | None:
    """The machine's 3-D view (its folder's ``view3d.toml``, checked against the plant's
    outputs), or None when it has none. See :mod:`can_bridge.trace.view3d`.

    Raises
    ------
    ConfigError
        Every problem of the view file at once.
    """
    folder = scenario.machine.folder if scenario.machine else machine_dir(scenario.run.plant)
    path = folder / VIEW_FILE
    if not path.is_file():
        return None
    return load_view(path, _variables(scenario, fmu_file, "output"))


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
    open_plant: Callable[..., AbstractContextManager[PlantInstance]] | None = None,
    trace_writer: Literal["thread", "process"] = "process",
    ls_bus_fmu: Path | None = None,
) -> BridgeStats:
    """Run the bridge for the scenario (``n_cycles`` defaults to its duration).

    ``open_plant`` makes the run's plant from :class:`PlantInstance`'s arguments (default
    :class:`PlantInstance` itself: a new instance, freed when the run ends); a sweep passes
    one that resets an instance it keeps between runs. ``trace_writer`` is the trace's
    writer (:class:`TraceWriter`'s ``writer``): ``"thread"`` saves a sweep's run the start
    of a writer process. ``ls_bus_fmu``: host this FMI-LS-BUS network FMU (the machine's
    ECUs inside it, :mod:`can_bridge.lsbus`) instead of running the ECUs here.
    """
    fmu_file, protocol, mapping = prepare(scenario, fmu)
    if ls_bus_fmu is not None:
        return _run_lsbus(
            scenario, bus, trace_path, Path(ls_bus_fmu), protocol, mapping, n_cycles,
            lockstep_wait_s, progress, on_ready, trace_writer,
        )  # fmt: skip
    outputs = _variables(scenario, fmu_file, "output")
    if trace_path is None:  # no ground truth recorded: the FMU is asked for the sensors' only
        sampled = set(mapping.fmu_sensor_outputs)
        outputs = [name for name in outputs if name in sampled]
    clock = LateClock(scenario.dt_s)  # the bridge, once built: the fault clock and time stamps
    _report_fit(scenario, protocol, mapping)
    wire = _BusTiming(scenario, protocol, mapping, clock)
    with NodeIO(  # noqa: SIM117 (the plant instance opens inside the node's I/O, apart)
        bus,
        protocol,
        trace_path,
        node="bridge",
        mode=scenario.run.mode.value,
        rx_rules=scenario.faults.bridge_rx,
        silences=silences(scenario.faults.rogue, "bridge"),
        clock=clock,
        timing=wire if scenario.bus.enabled else None,
        fault_listener=wire.fault,
        trace_writer=trace_writer,
    ) as io:
        with (open_plant or PlantInstance)(
            fmu_file,
            scenario.dt_s,
            mapping.fmu_inputs,
            outputs,
            dict(scenario.plant_parameters),
            instance_name="bridge",
        ) as plant:
            io.metadata(
                "bridge",
                {
                    "hilcan": __version__,
                    "fmu": str(fmu_file),
                    "fmu_guid": plant.guid,
                    "mode": scenario.run.mode.value,
                    "dt_s": repr(scenario.dt_s),
                },
            )
            if io.trace is not None:
                params = {
                    name: repr(plant.get(name))
                    for name in _variables(scenario, fmu_file, "parameter")
                }
                io.metadata("plant_parameters", params)
            io.attach(protocol.path.name, protocol.path.read_bytes(), "text/x-dbc")
            io.attach(mapping.path.name, mapping.path.read_bytes(), "application/toml")
            io.attach(scenario.path.name, scenario.source_text.encode(), "application/toml")
            view = machine_view(scenario, fmu_file)
            if view is not None and io.trace is not None:  # its /tf: merge() makes it
                n = scenario.n_ticks if n_cycles is None else n_cycles
                every = view_every(scenario.run.rate_hz, n)
                record_view(io.trace, view, scenario.dt_s, every)
            bridge = Bridge(
                plant,
                protocol,
                mapping,
                io.bus,
                mode=scenario.run.mode.value,
                dt_s=scenario.dt_s,
                command_timeout_s=scenario.bridge.command_timeout_s,
                lockstep_wait_s=lockstep_wait_s,
                rt_priority=rt_priority,
                trace=io.trace,
            )
            clock.attach(bridge)
            bridge.timed = wire.timed
            if io.trace is not None:
                io.trace.wait_ready()  # its writer's start-up is set-up, not the loop's time
            if on_ready is not None:
                on_ready(bridge)
            try:
                stats = bridge.run(scenario.n_ticks if n_cycles is None else n_cycles, progress)
            except FmuError as exc:  # the trace keeps why it ends here, and when
                if io.trace is not None:
                    detail = {"function": exc.function, "status": exc.status, "message": str(exc)}
                    io.trace.event(bridge.now_ns(), "fmu_error", detail)
                raise
            summary: dict[str, object] = dict(stats.as_dict())
            bus_figures = wire.summary(bridge)
            if bus_figures is not None:
                summary["bus"] = bus_figures
            io.summary("bridge_summary", summary)
            return stats


def _run_lsbus(
    scenario: Scenario,
    bus: can.BusABC | BusConfig,
    trace_path: Path | None,
    fmu: Path,
    protocol: Protocol,
    mapping: Mapping,
    n_cycles: int | None,
    lockstep_wait_s: float,
    progress: Callable[[int, int], None] | None,
    on_ready: Callable[..., None] | None,
    trace_writer: Literal["thread", "process"],
) -> BridgeStats:
    """:func:`run_bridge` with the ECUs inside an FMI-LS-BUS network FMU (lockstep; on the
    wire model when the scenario asks for the bus's timing)."""
    from can_bridge.lsbus import LsBusNode

    if scenario.run.mode.value != "lockstep":
        raise ConfigError("an FMI-LS-BUS network FMU is hosted in lockstep only")
    parameters: dict[str, float] = {
        **dict(scenario.plant_parameters),
        "cycle_period_s": scenario.dt_s,
        "command_timeout_s": scenario.bridge.command_timeout_s,
    }
    clock = LateClock(scenario.dt_s)
    _report_fit(scenario, protocol, mapping)
    wire = _BusTiming(scenario, protocol, mapping, clock)
    with NodeIO(
        bus,
        protocol,
        trace_path,
        node="bridge",
        mode="lockstep",
        rx_rules=scenario.faults.bridge_rx,
        silences=silences(scenario.faults.rogue, "bridge"),
        clock=clock,
        timing=wire if scenario.bus.enabled else None,
        fault_listener=wire.fault,
        trace_writer=trace_writer,
    ) as io:
        node = LsBusNode(
            fmu,
            io.bus,
            protocol,
            mapping.command,
            mapping.status,
            dt_s=scenario.dt_s,
            parameters=parameters,
            trace=io.trace,
            lockstep_wait_s=lockstep_wait_s,
            timed=wire.timed,
        )
        clock.attach(node)
        try:
            io.metadata(
                "bridge",
                {
                    "hilcan": __version__,
                    "fmu": str(fmu),
                    "fmu_guid": node.guid,
                    "mode": "lockstep",
                    "dt_s": repr(scenario.dt_s),
                    "ls_bus": node.terminal.network,
                },
            )
            if io.trace is not None:
                params = {
                    name: repr(node.get(name)) for name in _variables(scenario, fmu, "parameter")
                }
                io.metadata("plant_parameters", params)
            io.attach(protocol.path.name, protocol.path.read_bytes(), "text/x-dbc")
            io.attach(scenario.path.name, scenario.source_text.encode(), "application/toml")
            if on_ready is not None:
                on_ready(node)
            stats = node.run(scenario.n_ticks if n_cycles is None else n_cycles, progress)
            summary: dict[str, object] = dict(stats.as_dict())
            bus_figures = wire.summary(node)  # type: ignore[arg-type]
            if bus_figures is not None:
                summary["bus"] = bus_figures
            io.summary("bridge_summary", summary)
            return stats
        finally:
            node.close()


# ---- the wire model (lockstep with the bus's timing) ---------------------------------


class _BusTiming:
    """The bridge's bus on the wire model when the scenario asks for the bus's timing:
    in lockstep in plant time (:mod:`can_bridge.timedbus`), in realtime paced on the wall
    clock (:mod:`can_bridge.pacedbus`); its figures for the run summary."""

    def __init__(
        self, scenario: Scenario, protocol: Protocol, mapping: Mapping, clock: LateClock
    ) -> None:
        self.scenario, self.protocol, self.mapping, self.clock = scenario, protocol, mapping, clock
        self.timed: TimedBus | None = None
        self.paced: PacedBus | None = None
        self.log: WireLog | None = None

    def __call__(self, bus: can.BusABC, trace: TraceWriter | None, owns_bus: bool) -> can.BusABC:
        """The bus the fault wrappers wrap (``bus`` shut down with it when owned)."""
        if self.scenario.run.mode.value == "lockstep":
            self.timed, self.log = timed_bus(
                bus,
                self.scenario.bus,
                self.protocol,
                [s.message for s in self.mapping.sensors],
                self.mapping.command,
                lambda: self.clock.now_ns() or 0,
                trace,
            )
            self.timed.close_inner = owns_bus
            return self.timed
        self.paced, self.log = _paced_bus(self.scenario, bus, self.protocol, owns_bus)
        return self.paced

    def fault(self, kind: str, detail: dict[str, object]) -> None:
        """A receive fault: a lost or corrupt frame is followed by an error frame."""
        if self.timed is not None and "id" in detail:
            self.timed.fault(kind, int(detail["id"]))  # type: ignore[call-overload]

    def summary(self, bridge: Bridge) -> dict[str, object] | None:
        """The run's bus figures, or None without the bus's timing."""
        if self.timed is not None and self.log is not None:
            return _finish_wire(self.timed, self.log, bridge)
        if self.paced is not None and self.log is not None:
            return _paced_summary(self.paced, self.log, bridge)
        return None


def _report_fit(scenario: Scenario, protocol: Protocol, mapping: Mapping) -> None:
    """Before a run with the bus's timing: warn when its frames cannot fit the bitrate at
    its rate (from the DBC and the rates, worst-case stuffing)."""
    if not scenario.bus.enabled:
        return
    loop = {s.message for s in mapping.sensors} | set(mapping.commands)
    traffic = run_traffic(
        protocol,
        scenario.dt_s,
        [s.message for s in mapping.sensors],
        mapping.command,
        {  # the rest of the command set every tick; the status messages (and any other)
            # at their DBC cycle times
            **{name: scenario.dt_s for name in mapping.commands[1:]},
            **{m.name: m.cycle_time_us / 1e6 for m in protocol.messages if m.name not in loop},
        },
    )
    nominal, data = bitrates(scenario.bus, protocol)
    problem = fit_problem(traffic, nominal, data, scenario.run.rate_hz)
    if problem is not None:
        log.warning("%s", problem)


def _paced_bus(
    scenario: Scenario, bus: can.BusABC, protocol: Protocol, owns_bus: bool
) -> tuple[PacedBus, WireLog]:
    """Realtime with the bus's timing: the bridge's frames, both ways, released at the
    times the wire model gives on the wall clock (see :mod:`can_bridge.pacedbus`)."""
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
