"""Assemble and run the controller node from a scenario (law, trajectory,
protocol, bus, trace). Used by ``hilcan-controller`` and the launcher."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import can

from can_bridge.bus import BusConfig, open_bus
from can_bridge.protocol import load_protocol
from can_bridge.scenario import Scenario
from can_bridge.trace import TraceWriter
from controller.laws import ImpedanceController
from controller.node import ControllerNode, ControllerStats
from hilcan import __version__


def make_law(scenario: Scenario) -> ImpedanceController:
    spec = scenario.controller
    return ImpedanceController(spec.impedance, spec.position, mode=spec.mode)


def run_controller(
    scenario: Scenario,
    bus: can.BusABC | BusConfig,
    trace_path: Path | None,
    *,
    max_cycles: int | None = None,
    sensor_timeout_s: float = 0.05,
    idle_exit_s: float | None = None,
    on_ready: Callable[[ControllerNode], None] | None = None,
) -> ControllerStats:
    """Serve the loop until ``max_cycles`` cycles, a stop, or ``idle_exit_s`` of silence."""
    protocol = load_protocol(scenario.run.plant)
    owns_bus = isinstance(bus, BusConfig)
    the_bus = open_bus(bus) if isinstance(bus, BusConfig) else bus
    trace = TraceWriter(trace_path, profile="hilcan") if trace_path else None
    try:
        if trace is not None:
            trace.metadata("controller", {"hilcan": __version__, "scenario": scenario.name})
        node = ControllerNode(
            protocol,
            the_bus,
            make_law(scenario),
            scenario.make_trajectory(),
            dt_s=scenario.dt_s,
            sensor_timeout_s=sensor_timeout_s,
            max_cycles=max_cycles,
            trace=trace,
            idle_exit_s=idle_exit_s,
        )
        if on_ready is not None:
            on_ready(node)
        stats = node.run()
        if trace is not None:
            trace.metadata("controller_summary", {"json": json.dumps(stats.as_dict())})
        return stats
    finally:
        if trace is not None:
            trace.close()
        if owns_bus:
            the_bus.shutdown()
