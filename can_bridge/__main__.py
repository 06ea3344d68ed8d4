"""``python -m can_bridge`` / ``hilcan bridge``: the simulated machine alone on a bus.

Runs the plant FMU as the machine's sensor and valve ECUs, so any controller
(ours, or a third-party one driven by cansend/candump) can be tested against it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from can_bridge.bus import (
    add_bus_arguments,
    config_from_args,
    default_config,
    stop_on_sigterm,
)
from can_bridge.progress import Progress
from can_bridge.rt import add_rt_priority_argument
from can_bridge.runner import prepare, run_bridge
from can_bridge.scenario import (
    ReadProgram,
    add_scenario_arguments,
    scenario_from_args,
    with_bus_timing,
)
from can_bridge.skeleton import node_main
from can_bridge.timedbus import add_bus_timing_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_scenario_arguments(parser)
    parser.add_argument(
        "--fmu", type=Path, help="plant FMU (default: the scenario plant's built FMU)"
    )
    add_rt_priority_argument(parser, "the bridge")
    parser.add_argument(
        "--mode", choices=["lockstep", "realtime"], help="override the scenario's mode"
    )
    parser.add_argument(
        "--lockstep-wait",
        type=float,
        default=1.0,
        metavar="S",
        help="lockstep: wall-clock wait for each command before stepping on (s)",
    )
    parser.add_argument(
        "--progress",
        choices=["auto", "machine", "none"],
        default="auto",
        help="machine: 'progress DONE TOTAL' lines on stdout (for launchers)",
    )
    parser.add_argument(
        "--ls-bus-fmu",
        type=Path,
        metavar="PATH",
        help="host this FMI-LS-BUS CAN network FMU (its own ECUs) instead of the plant FMU "
        "(lockstep; `hilcan export-fmu --ls-bus` makes one)",
    )
    add_bus_timing_arguments(parser)
    add_bus_arguments(parser)


def run(args: argparse.Namespace, read_program: ReadProgram | None = None) -> int:
    """Run the bridge the flags of :func:`add_arguments` ask for; returns the exit code.

    ``read_program`` reads the scenario's ``[controller]`` and ``[trajectory]`` too
    (``hilcan bridge`` checks the whole file); without it the bridge reads its own
    sections only.
    """
    scenario = scenario_from_args(args, args.mode, read_program)
    scenario = with_bus_timing(scenario, args.bus_timing, args.bus_bitrate)
    prepare(scenario, args.fmu)  # every mapping/DBC/FMU problem before a bus is opened
    bus = config_from_args(args)
    if not bus.kwargs():
        bus = default_config()
    if args.progress == "machine":

        def progress(done: int, total: int) -> None:
            if done % 30 == 0 or done == total:
                print(f"progress {done} {total}", flush=True)
    elif args.progress == "auto":
        progress = Progress("bridge", scenario.dt_s)
    else:
        progress = None
    on_ready = stop_on_sigterm(say_ready=args.progress == "machine")
    try:
        stats = run_bridge(
            scenario,
            bus,
            args.trace,
            fmu=args.fmu,
            lockstep_wait_s=args.lockstep_wait,
            progress=progress,
            on_ready=on_ready,
            rt_priority=getattr(args, "rt_priority", None),
            ls_bus_fmu=args.ls_bus_fmu,
        )
    except KeyboardInterrupt:  # `hilcan bridge` calls run() itself
        return 130
    s = stats.as_dict()
    if args.progress == "machine":
        print(f"summary {json.dumps(s)}", flush=True)
    print(
        f"bridge: {s['cycles']} cycles, {s['commands_late']} late/missing commands, "
        f"{sum(s['frames_dropped'].values())} frames dropped, "
        f"{s['safe_state_entries']} safe-state entries",
        file=sys.stderr,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m can_bridge``: the bridge alone on a bus."""
    parser = argparse.ArgumentParser(prog="python -m can_bridge", description=__doc__)
    add_arguments(parser)
    return node_main(parser, run, argv)


if __name__ == "__main__":
    sys.exit(main())
