"""``hilcan export-fmu --ls-bus``: a shipped machine as an FMI-LS-BUS CAN network FMU."""

from __future__ import annotations

import argparse
from pathlib import Path

from hilcan.errors import ConfigError


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``export-fmu`` and return its parser."""
    parser = subparsers.add_parser(
        "export-fmu",
        help="export a machine (plant + ECUs) as an FMI 3.0 FMI-LS-BUS network FMU",
        description=(
            "Compile a shipped machine - its plant model and its ECUs (sensor broadcast, "
            "valve ECU with E2E checks, timeout and safe state) - into an FMI 3.0 "
            "Co-Simulation FMU with one FMI-LS-BUS CAN bus terminal (Tx_Data/Rx_Data and "
            "their clocks). Needs a C compiler. See docs/ls-bus.md."
        ),
    )
    parser.add_argument(
        "--ls-bus",
        action="store_true",
        required=True,
        help="the FMI-LS-BUS network FMU (the only kind exported so far)",
    )
    parser.add_argument("--plant", default="stick_cylinder", help="the machine to export")
    parser.add_argument("--out", type=Path, default=Path("."), help="folder for the .fmu")
    parser.add_argument(
        "--cycle-period",
        type=float,
        metavar="S",
        help="default of the FMU's cycle_period_s (default: the plant's step)",
    )
    parser.add_argument(
        "--command-timeout",
        type=float,
        default=0.05,
        metavar="S",
        help="default of the valve ECU's command_timeout_s",
    )
    return parser


def run(args: argparse.Namespace) -> int:
    from can_bridge.lsbus_fmu import export_lsbus_fmu
    from plant_fmu import PLANTS

    if args.plant not in PLANTS:
        raise ConfigError(f"unknown plant {args.plant!r}; known plants: {', '.join(PLANTS)}")
    path = export_lsbus_fmu(
        args.plant,
        args.out,
        cycle_period_s=args.cycle_period,
        command_timeout_s=args.command_timeout,
    )
    print(path)
    return 0
