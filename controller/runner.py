"""Assemble and run the controller node from its configuration (law, trajectory,
protocol, bus, trace). Used by ``hilcan-controller`` and the launcher.

It takes a whole scenario (:class:`can_bridge.scenario.Scenario`, the launcher's
embedded runs) or the controller's own reading of one
(:class:`controller.config.ControllerConfig`): it uses their common attributes only.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

import can

from can_bridge.bus import BusConfig
from can_bridge.busfaults import silences
from can_bridge.protocol import load_protocol
from can_bridge.protocol.secoc import secure_protocol
from can_bridge.skeleton import NodeIO, SensorCycleClock
from controller.app import make_app
from controller.node import ControllerNode, ControllerStats
from hilcan import __version__

__all__ = ["SensorCycleClock", "controller_session", "run_controller"]


@contextmanager
def controller_session(
    scenario: Any,
    bus: can.BusABC | BusConfig,
    trace_path: Path | None,
    *,
    max_cycles: int | None = None,
    sensor_timeout_s: float = 0.05,
    idle_exit_s: float | None = None,
    rt_priority: int | None = None,
    trace_writer: Literal["thread", "process"] = "process",
    wait_for_writer: bool = True,
) -> Iterator[ControllerNode]:
    """The controller node on its bus and trace, for one run: yields the node (run it with
    :meth:`~ControllerNode.run`, or serve it from the bridge's thread with
    :meth:`~ControllerNode.serve`), then records its summary and closes it all.

    ``scenario`` is a :class:`~controller.config.ControllerConfig` or a whole
    scenario. A realtime scenario runs the node's overload policy and real-time
    hygiene (``rt_priority``: the SCHED_FIFO priority to ask for, ``None`` for none).
    ``trace_writer`` is the trace's writer (:class:`TraceWriter`'s ``writer``).
    ``wait_for_writer=False``: the node is yielded without waiting for its trace's writer
    process to start; the caller waits (``node.trace.wait_ready()``) before the loop, e.g.
    once the bridge is set up beside it, so that the two writers start together.
    """
    protocol = secure_protocol(load_protocol(scenario.protocol_source), scenario.security)
    app = make_app(scenario)
    clock = SensorCycleClock(protocol, scenario.dt_s, app.sensor_messages)
    with NodeIO(
        bus,
        protocol,
        trace_path,
        node="controller",
        mode=scenario.run.mode.value,
        rx_rules=scenario.faults.controller_rx,
        silences=silences(scenario.faults.rogue, "controller"),
        clock=clock,
        trace_writer=trace_writer,
    ) as io:
        io.metadata("controller", {"hilcan": __version__, "scenario": scenario.name})
        node = ControllerNode(
            protocol,
            io.bus,
            app,
            dt_s=scenario.dt_s,
            sensor_timeout_s=sensor_timeout_s,
            max_cycles=max_cycles,
            trace=io.trace,
            idle_exit_s=idle_exit_s,
            realtime=scenario.run.mode.value == "realtime",
            rt_priority=rt_priority,
        )
        if io.trace is not None and wait_for_writer:
            io.trace.wait_ready()  # its writer's start-up is set-up, not the loop's time
        yield node
        node.finish()
        io.summary("controller_summary", node.stats.as_dict())


def run_controller(
    scenario: Any,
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
    """Serve the loop until ``max_cycles`` cycles, a stop, or ``idle_exit_s`` of silence
    (the arguments as :func:`controller_session`'s; ``on_ready`` is called with the node
    before it runs)."""
    with controller_session(
        scenario,
        bus,
        trace_path,
        max_cycles=max_cycles,
        sensor_timeout_s=sensor_timeout_s,
        idle_exit_s=idle_exit_s,
        rt_priority=rt_priority,
        trace_writer=trace_writer,
    ) as node:
        if on_ready is not None:
            on_ready(node)
        return node.run()
