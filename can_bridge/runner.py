"""Assemble and run the bridge node from a scenario: the FMU, the protocol, the
checked mapping, the bus and the trace. Used by ``python -m can_bridge``
(``hilcan bridge``) and by the launcher's embedded mode."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import can

from can_bridge.bus import BusConfig
from can_bridge.busfaults import silences
from can_bridge.mapping import Mapping, load_mapping
from can_bridge.node import Bridge, BridgeStats
from can_bridge.protocol import Protocol, load_protocol
from can_bridge.protocol.secoc import secure_protocol
from can_bridge.scenario import Scenario
from can_bridge.skeleton import LateClock, NodeIO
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
    clock = LateClock(scenario.dt_s)  # the bridge, once built: the fault clock and time stamps
    with NodeIO(  # noqa: SIM117 (the plant instance opens inside the node's I/O, apart)
        bus,
        protocol,
        trace_path,
        node="bridge",
        mode=scenario.run.mode.value,
        rx_rules=scenario.faults.bridge_rx,
        silences=silences(scenario.faults.rogue, "bridge"),
        clock=clock,
    ) as io:
        with PlantInstance(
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
            if on_ready is not None:
                on_ready(bridge)
            try:
                stats = bridge.run(scenario.n_ticks if n_cycles is None else n_cycles, progress)
            except FmuError as exc:  # the trace keeps why it ends here, and when
                if io.trace is not None:
                    detail = {"function": exc.function, "status": exc.status, "message": str(exc)}
                    io.trace.event(bridge.now_ns(), "fmu_error", detail)
                raise
            io.summary("bridge_summary", stats.as_dict())
            return stats
