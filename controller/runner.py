"""Assemble and run the controller node from a scenario (law, trajectory,
protocol, bus, trace). Used by ``hilcan-controller`` and the launcher."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import can

from can_bridge.bus import BusConfig, close_node_io, open_bus
from can_bridge.faults import mute_tx, silences, wrap_rx
from can_bridge.protocol import Protocol, load_protocol
from can_bridge.protocol.frames import from_can_message
from can_bridge.protocol.secoc import secure_protocol
from can_bridge.rt import tick_ns
from can_bridge.scenario import Scenario
from can_bridge.trace import TraceWriter
from controller.app import make_app
from controller.node import ControllerNode, ControllerStats
from hilcan import __version__

__all__ = ["SensorCycleClock", "run_controller"]


class SensorCycleClock:
    """Plant time read from the sensor frames on the wire, before any injected fault.

    The ``Cycle`` of each valid sensor frame (mod 256) is unwrapped into a tick
    counted from the first one seen. It is the controller side's clock for
    fault windows and ``fault_injected`` time stamps: the controller's own tick
    stops while its sensor frames are lost, this one does not.
    """

    def __init__(self, protocol: Protocol, dt_s: float, sensor_messages: tuple[str, ...]) -> None:
        self.protocol = protocol
        self.dt_s = dt_s
        self.sensor_messages = sensor_messages
        self.tick = 0
        self._last_cycle: int | None = None

    def observe(self, msg: can.Message) -> None:
        """Advance on a valid sensor frame of a new cycle."""
        frame = from_can_message(msg)
        if frame is None:
            return
        result = self.protocol.decode(*frame)
        if not result.ok or result.message not in self.sensor_messages:
            return
        cycle = int(result.signals["Cycle"])
        if self._last_cycle is None:
            self.tick = cycle
        else:
            self.tick += (cycle - self._last_cycle) % 256
        self._last_cycle = cycle

    def __call__(self) -> float:
        """The time of the newest sensor cycle, s."""
        return self.tick * self.dt_s


def run_controller(
    scenario: Scenario,
    bus: can.BusABC | BusConfig,
    trace_path: Path | None,
    *,
    max_cycles: int | None = None,
    sensor_timeout_s: float = 0.05,
    idle_exit_s: float | None = None,
    on_ready: Callable[[ControllerNode], None] | None = None,
    rt_priority: int | None = None,
    trace_writer: Literal["thread", "process"] = "process",
) -> ControllerStats:
    """Serve the loop until ``max_cycles`` cycles, a stop, or ``idle_exit_s`` of silence.

    A realtime scenario runs the node's overload policy and real-time hygiene
    (``rt_priority``: the SCHED_FIFO priority to ask for, ``None`` for none).
    ``trace_writer`` is the trace's writer (:class:`TraceWriter`'s ``writer``).
    """
    protocol = secure_protocol(load_protocol(scenario.protocol_source), scenario.security)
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
    app = make_app(scenario)
    clock = SensorCycleClock(protocol, scenario.dt_s, app.sensor_messages)

    def on_fault(kind: str, detail: dict[str, object]) -> None:
        if trace is not None:
            t_ns = tick_ns(clock.tick, scenario.dt_s)
            trace.event(t_ns, "fault_injected", {"fault": kind, **detail})

    node_bus = wrap_rx(
        the_bus,
        scenario.faults.controller_rx,
        protocol,
        on_fault,
        clock=clock,
        close_inner=owns_bus,
        observe=clock.observe,
    )
    node_bus = mute_tx(  # [faults] rogue silence entries: this node sends nothing
        node_bus,
        silences(scenario.faults.rogue, "controller"),
        on_fault,
        clock=clock,
        close_inner=owns_bus or node_bus is not the_bus,
        observe=clock.observe if node_bus is the_bus else None,  # else wrap_rx observes
    )
    try:
        if trace is not None:
            trace.metadata("controller", {"hilcan": __version__, "scenario": scenario.name})
        node = ControllerNode(
            protocol,
            node_bus,
            app,
            dt_s=scenario.dt_s,
            sensor_timeout_s=sensor_timeout_s,
            max_cycles=max_cycles,
            trace=trace,
            idle_exit_s=idle_exit_s,
            realtime=scenario.run.mode.value == "realtime",
            rt_priority=rt_priority,
        )
        if on_ready is not None:
            on_ready(node)
        stats = node.run()
        if trace is not None:
            summary = {**stats.as_dict(), "trace_dropped": trace.dropped}
            trace.metadata("controller_summary", {"json": json.dumps(summary)})
        return stats
    finally:
        close_node_io(trace, node_bus, the_bus, owns_bus)
