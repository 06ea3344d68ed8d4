"""``hilcan bridge``: the simulated machine alone on a bus (same as ``python -m can_bridge``)."""

from __future__ import annotations

import argparse

import can_bridge.__main__ as bridge_main


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "bridge",
        help="run the plant FMU as the machine's ECUs on a bus",
        description=bridge_main.__doc__,
    )
    bridge_main.add_arguments(p)
    return p


def run(args: argparse.Namespace) -> int:
    from controller.app import read_program  # the whole scenario is checked, as by `hilcan run`

    return bridge_main.run(args, read_program)
