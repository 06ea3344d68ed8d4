"""Whole scenarios, as ``hilcan run`` and the tools read them (the composition root).

Each node reads its own sections of a scenario file: the bridge
(:mod:`can_bridge.scenario`) ``[plant]`` and ``[bridge]``, the controller
(:mod:`controller.config`) ``[controller]`` and ``[trajectory]`` through the plant's
control program; both ``[run]``, ``[faults]`` and ``[security]``. Here the two
readings are put together: the bridge's reading with the plant's control program
(:func:`controller.app.read_program`) reading its sections, so one pass reports every
problem of the file, with its line, before any bus opens. The rest of the scenario
API is :mod:`can_bridge.scenario`'s, re-exported.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from can_bridge import scenario as _bridge
from can_bridge.scenario import (
    DEFAULT_SCENARIO,
    SCENARIO_DIR,
    BridgeSpec,
    FaultSpec,
    RunMode,
    RunSpec,
    Scenario,
    SecuritySpec,
    add_scenario_arguments,
    list_scenarios,
    scenario_path,
    with_bus_timing,
    with_faults,
    with_overrides,
)
from controller.app import read_program

__all__ = [
    "DEFAULT_SCENARIO",
    "SCENARIO_DIR",
    "BridgeSpec",
    "FaultSpec",
    "RunMode",
    "RunSpec",
    "Scenario",
    "SecuritySpec",
    "add_scenario_arguments",
    "list_scenarios",
    "load_scenario",
    "scenario_from_args",
    "scenario_from_text",
    "scenario_path",
    "with_bus_timing",
    "with_faults",
    "with_overrides",
]


def load_scenario(
    path_or_name: str | Path = DEFAULT_SCENARIO,
    app: str | None = None,
    machine: str | Path | None = None,
) -> Scenario:
    """Read and check a whole scenario, ``[controller]`` and ``[trajectory]`` by its
    control program (see :func:`can_bridge.scenario.load_scenario`).

    Raises
    ------
    ConfigError
        Every problem of the file, each as ``FILE:LINE: [section] key: what is wrong``.
    """
    return _bridge.load_scenario(path_or_name, app, machine, read_program)


def scenario_from_text(
    text: str, path: Path, app: str | None = None, machine: str | Path | None = None
) -> Scenario:
    """Check a whole scenario given as TOML text (see
    :func:`can_bridge.scenario.scenario_from_text`).

    Raises
    ------
    ConfigError
        Every problem of the text.
    """
    return _bridge.scenario_from_text(text, path, app, machine, read_program)


def scenario_from_args(args: argparse.Namespace, mode: str | None = None) -> Scenario:
    """The whole scenario the flags of :func:`add_scenario_arguments` designate, overrides
    applied."""
    return _bridge.scenario_from_args(args, mode, read_program)
