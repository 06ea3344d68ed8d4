"""``hilcan run``: launch a co-simulation and get a trace and a summary."""

from __future__ import annotations

import argparse
from pathlib import Path

from can_bridge.bus import add_bus_arguments, config_from_args
from can_bridge.rt import add_rt_priority_argument
from can_bridge.timedbus import add_bus_timing_arguments
from hilcan.scenario import (
    DEFAULT_SCENARIO,
    list_scenarios,
    load_scenario,
    with_bus_timing,
    with_faults,
    with_overrides,
)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "run",
        help="run a co-simulation (bridge + controller) and record an MCAP trace",
        description="Run the plant FMU behind the bridge and the controller on one CAN bus. "
        "With no bus given: SocketCAN vcan0 if it exists, else both nodes in one process on "
        f"python-can's virtual bus. Shipped scenarios: {', '.join(list_scenarios())}.",
    )
    p.add_argument("--scenario", default=DEFAULT_SCENARIO, help="scenario name or TOML file")
    p.add_argument(
        "--app",
        metavar="MODULE[:ATTR]",
        help="your own control program instead of the plant's (see docs/own-machine.md)",
    )
    p.add_argument(
        "--machine",
        metavar="DIR",
        type=Path,
        help="your own machine instead of the plant's: a folder with its FMU, DBC and "
        "mapping.toml (see docs/own-machine.md)",
    )
    p.add_argument("--plant", help="check that the scenario runs this plant")
    p.add_argument("--mode", choices=["lockstep", "realtime"], help="override the scenario's mode")
    p.add_argument("--duration", type=float, help="override the scenario's duration, s")
    p.add_argument("--rate", type=float, help="override the scenario's loop rate, Hz")
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="TOML",
        help="a [faults] key in TOML, added to the scenario's (repeatable), e.g. "
        "'rogue = [{ kind = \"masquerade\", start_s = 1.0, stop_s = 1.5 }]'"
        " (see docs/faults.md)",
    )
    p.add_argument("--out", type=Path, help="trace file (default runs/<scenario>-<time>.mcap)")
    p.add_argument(
        "--lockstep-wait",
        type=float,
        default=1.0,
        metavar="S",
        help="lockstep: wall-clock wait for each command before stepping on, s",
    )
    add_rt_priority_argument(p, "both nodes")
    p.add_argument(
        "--plot",
        action="store_true",
        help="also write the scenario's figure preset (PNG) next to the trace",
    )
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--no-progress", action="store_true", help="do not show progress")
    add_bus_timing_arguments(p)
    add_bus_arguments(p)
    return p


def run(args: argparse.Namespace) -> int:
    from hilcan import launcher
    from hilcan.errors import ConfigError

    scenario = load_scenario(args.scenario, args.app, args.machine)
    scenario = with_overrides(scenario, args.mode, args.duration, args.rate)
    scenario = with_faults(scenario, args.fault)
    scenario = with_bus_timing(scenario, args.bus_timing, args.bus_bitrate)
    if args.plant and args.plant != scenario.run.plant:
        raise ConfigError(
            f"scenario {scenario.name!r} runs plant {scenario.run.plant!r}, not {args.plant!r}"
        )
    result = launcher.run(
        scenario,
        config_from_args(args),
        args.out,
        lockstep_wait_s=args.lockstep_wait,
        show_progress=not args.no_progress,
        rt_priority=args.rt_priority,
    )
    if args.plot:
        from can_bridge.trace import TraceReader
        from can_bridge.trace.plots import save_png
        from hilcan.figures import draw

        reader = TraceReader(result.trace)
        for name in scenario.presets:
            png = result.trace.with_name(f"{result.trace.stem}-{name}.png")
            save_png(draw(name, reader), png)
            launcher.notice(f"plot: {png} ({name})")
    if args.json:
        print(launcher.dump_json(result))
    else:
        print("\n".join(launcher.summary_lines(result)))
    failed = {k: v for k, v in result.returncodes.items() if v not in (0, -9)}
    return 1 if failed else 0
