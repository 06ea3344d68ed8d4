"""The one node skeleton (can_bridge/skeleton.py) and the cycle unwrapping it shares."""

from __future__ import annotations

import argparse
from pathlib import Path

import can
import pytest

from can_bridge.bus import BusConfig
from can_bridge.busfaults import RxFaults
from can_bridge.protocol import load_protocol
from can_bridge.protocol.frames import CYCLE_MODULUS, CycleUnwrap, to_can_message
from can_bridge.skeleton import LateClock, NodeIO, SensorCycleClock, node_main
from can_bridge.trace import EVENTS_TOPIC, TraceReader
from controller.config import load_config
from hilcan.errors import ConfigError
from hilcan.scenario import load_scenario

PROTOCOL = load_protocol("stick_cylinder")


def test_a_listener_counts_each_cycle_once_and_unwraps_the_counter() -> None:
    cycles = CycleUnwrap()
    assert cycles.tick is None
    steps = [cycles.update(c) for c in (250, 250, 251, 255, 0, 0, 3)]
    assert steps == [0, 0, 1, 4, 1, 0, 3]
    assert cycles.tick == 250 + 1 + 4 + 1 + 3


def test_a_node_acting_once_per_cycle_takes_a_repeat_for_a_whole_turn() -> None:
    cycles = CycleUnwrap(first_tick=0, repeat_is_wrap=True)
    assert [cycles.update(c) for c in (7, 8, 8, 10)] == [0, 1, CYCLE_MODULUS, 2]
    assert cycles.tick == 1 + CYCLE_MODULUS + 2


def _sensor_frame(cycle: int) -> can.Message:
    arb_id, data = PROTOCOL.sender("StickSensors").encode(
        {"SensorStatus": 3, "Cycle": cycle, "Extension": 0.4, "LoadPinForce": 0.0}
    )
    return to_can_message(arb_id, data)


def test_the_sensor_cycle_clock_reads_plant_time_off_the_wire() -> None:
    clock = SensorCycleClock(PROTOCOL, 0.01, ["StickSensors"])
    assert clock() == 0.0
    for cycle in (5, 6, 6, 7):
        clock.observe(_sensor_frame(cycle))
    clock.observe(can.Message(arbitration_id=1, data=b"", is_extended_id=False))  # not ours
    assert clock.tick == 7
    assert clock() == pytest.approx(0.07)
    assert clock.now_ns() == 70_000_000


def test_node_io_owns_what_it_opens_and_records_the_faults(tmp_path: Path) -> None:
    channel = f"skeleton-{tmp_path.name}"
    peer = can.Bus(interface="virtual", channel=channel)
    clock = LateClock(0.01)
    rules = (RxFaults(drop_p=1.0, seed=1),)
    with NodeIO(
        BusConfig(interface="virtual", channel=channel),
        PROTOCOL,
        tmp_path / "node.mcap",
        node="test",
        mode="lockstep",
        rx_rules=rules,
        clock=clock,
    ) as io:
        assert io.bus is not io.raw_bus  # wrapped
        peer.send(_sensor_frame(1))
        assert io.bus.recv(timeout=1.0) is None  # dropped before the node sees it ...

        class Node:
            tick = 3

            def now_ns(self) -> int:
                return 30_000_000

        clock.attach(Node())
        peer.send(_sensor_frame(2))
        assert io.bus.recv(timeout=1.0) is None
        io.summary("test_summary", {"cycles": 2})
    peer.shutdown()
    assert io.raw_bus._is_shutdown  # owned: shut down with the node
    trace = TraceReader(tmp_path / "node.mcap")
    events = [(t, m["detail"]["fault"]) for _, t, m in trace.messages([EVENTS_TOPIC])]
    # ... and recorded at the node's time, once the node is there to stamp it
    assert events == [(30_000_000, "drop")]
    assert '"cycles": 2' in trace.metadata()["test_summary"]["json"]


def test_node_io_leaves_a_bus_it_was_given_open() -> None:
    bus = can.Bus(interface="virtual", channel="skeleton-given")
    with NodeIO(bus, PROTOCOL, None, node="test") as io:
        assert io.bus is bus
        assert io.trace is None
    assert not bus._is_shutdown
    bus.shutdown()


@pytest.mark.parametrize(
    ("raises", "code", "err"),
    [(ConfigError("bad scenario"), 1, "error: bad scenario"), (KeyboardInterrupt(), 130, "")],
)
def test_node_main_gives_one_error_line_or_130(capsys, raises, code, err) -> None:
    def run(args: argparse.Namespace) -> int:
        raise raises

    assert node_main(argparse.ArgumentParser(), run, []) == code
    assert capsys.readouterr().err.strip() == err


def test_node_main_re_raises_with_debug() -> None:
    def run(args: argparse.Namespace) -> int:
        raise ConfigError("bad scenario")

    with pytest.raises(ConfigError):
        node_main(argparse.ArgumentParser(), run, ["--debug"])


def test_the_controller_reads_its_own_sections_as_the_whole_scenario_does() -> None:
    for name in ("pulsed", "arm_circle", "payload_impulse"):
        whole, own = load_scenario(name), load_config(name)
        assert own.run == whole.run
        assert own.controller == whole.controller
        assert own.trajectory == whole.trajectory
        assert own.faults == whole.faults
        assert own.security == whole.security
        assert own.program is whole.program
