"""Assemble and run the bridge node from a scenario: the FMU, the protocol, the
checked mapping, the bus and the trace. Used by ``python -m can_bridge``
(``hilcan bridge``) and by the launcher's embedded mode."""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Literal

import can

from can_bridge.bus import BusConfig, close_node_io, open_bus
from can_bridge.faults import mute_tx, silences, wrap_rx
from can_bridge.mapping import Mapping, load_mapping
from can_bridge.node import Bridge, BridgeStats
from can_bridge.protocol import Protocol, load_protocol
from can_bridge.protocol.secoc import secure_protocol
from can_bridge.scenario import Scenario
from can_bridge.trace import TraceWriter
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
    open_plant: Callable[..., AbstractContextManager[PlantInstance]] | None = None,
    trace_writer: Literal["thread", "process"] = "process",
) -> BridgeStats:
    """Run the bridge for the scenario (``n_cycles`` defaults to its duration).

    ``open_plant`` makes the run's plant from :class:`PlantInstance`'s arguments (default
    :class:`PlantInstance` itself: a new instance, freed when the run ends); a sweep passes
    one that resets an instance it keeps between runs. ``trace_writer`` is the trace's
    writer (:class:`TraceWriter`'s ``writer``): ``"thread"`` saves a sweep's run the start
    of a writer process.
    """
    fmu_file, protocol, mapping = prepare(scenario, fmu)
    outputs = _variables(scenario, fmu_file, "output")
    owns_bus = isinstance(bus, BusConfig)
    fd = getattr(protocol, "data_bitrate", None) is not None
    the_bus = open_bus(bus, fd=fd) if isinstance(bus, BusConfig) else bus
    trace = (
        TraceWriter.for_mode(
            trace_path, scenario.run.mode.value, profile="hilcan", writer=trace_writer
        )
        if trace_path
        else None
    )
    nodes: list[Bridge] = []  # the bridge, once built: the fault clock and time stamps

    def on_fault(kind: str, detail: dict[str, object]) -> None:
        log.debug("bridge rx fault %s %s", kind, detail)
        if trace is not None and nodes:
            trace.event(nodes[0].now_ns(), "fault_injected", {"fault": kind, **detail})

    node_bus = wrap_rx(
        the_bus,
        scenario.faults.bridge_rx,
        protocol,
        on_fault,
        clock=lambda: nodes[0].tick * scenario.dt_s if nodes else 0.0,
        close_inner=owns_bus,
    )
    node_bus = mute_tx(  # [faults] rogue silence entries: this node sends nothing
        node_bus,
        silences(scenario.faults.rogue, "bridge"),
        on_fault,
        clock=lambda: nodes[0].tick * scenario.dt_s if nodes else 0.0,
        close_inner=owns_bus or node_bus is not the_bus,
    )
    try:
        with (open_plant or PlantInstance)(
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
                trace.metadata("bridge_summary", {"json": json.dumps(summary)})
            return stats
    finally:
        close_node_io(trace, node_bus, the_bus, owns_bus)
