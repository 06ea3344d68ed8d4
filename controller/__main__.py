"""``hilcan-controller`` / ``python -m controller``: the controller node alone.

Opens its bus only from python-can configuration (``--interface/--channel/
--bitrate``, ``CAN_INTERFACE``/``CAN_CHANNEL``, or a can.conf ``--context``) and
closes the loop with whatever machine answers: the hilcan bridge on vcan0, or
the excavator on can0. Nothing else changes between the two.
"""

from __future__ import annotations

import argparse
import sys

from can_bridge.bus import add_bus_arguments, config_from_args, stop_on_sigterm
from can_bridge.rt import add_rt_priority_argument
from can_bridge.sections import add_scenario_arguments
from can_bridge.skeleton import node_main
from controller.config import config_from_args as controller_config
from controller.runner import run_controller


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The controller node's flags: its configuration, loop and bus."""
    add_scenario_arguments(parser, "scenario name or TOML file: law, parameters and trajectory")
    parser.add_argument(
        "--max-cycles",
        type=int,
        help="stop after this many control cycles (default: run until stopped)",
    )
    parser.add_argument(
        "--sensor-timeout",
        type=float,
        default=0.05,
        metavar="S",
        help="no complete valid sensor set for S seconds: fault, neutral commands",
    )
    parser.add_argument(
        "--idle-exit",
        type=float,
        metavar="S",
        help="exit after S seconds without sensor frames (once a machine has answered)",
    )
    parser.add_argument(
        "--mode",
        choices=["lockstep", "realtime"],
        help="override the scenario's mode (realtime: skip-and-count overload policy)",
    )
    add_rt_priority_argument(parser, "the controller")
    parser.add_argument("--ready", action="store_true", help="print 'ready' once the bus is open")
    add_bus_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run the controller node the flags ask for; returns the exit code."""
    on_ready = stop_on_sigterm(say_ready=args.ready)
    stats = run_controller(
        controller_config(args, args.mode),
        config_from_args(args),
        args.trace,
        max_cycles=args.max_cycles,
        sensor_timeout_s=args.sensor_timeout,
        idle_exit_s=args.idle_exit,
        on_ready=on_ready,
        rt_priority=args.rt_priority,
    )
    s = stats.as_dict()
    print(
        f"controller: {s['cycles']} cycles, {s['fault_entries']} faults, "
        f"{sum(s['frames_dropped'].values())} frames dropped",
        file=sys.stderr,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """``hilcan-controller``: the controller node alone on a bus."""
    parser = argparse.ArgumentParser(prog="hilcan-controller", description=__doc__)
    add_arguments(parser)
    return node_main(parser, run, argv)


if __name__ == "__main__":
    sys.exit(main())
