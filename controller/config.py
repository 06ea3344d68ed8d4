"""The controller's own reading of a scenario: the sections it needs, nothing else.

``hilcan-controller --scenario FILE`` reads ``[run]`` (plant or machine, rate,
mode, app), ``[controller]`` and ``[trajectory]`` (parsed and checked by the
plant's control program, :func:`controller.app.read_program`), ``[security]`` (the
command key) and ``[faults]`` (its ``controller_rx`` rules and silences). It does
not read ``[plant]`` or ``[bridge]``: those are the simulated machine's, and
against the real machine on can0 there is none. Every problem of its sections is
reported at once, with file and line, before its bus opens. :func:`load_config`
reads a file; :func:`config_from_args` the node's command line.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from can_bridge.faultspec import FaultSpec, check_faults
from can_bridge.protocol.secoc import SecuritySpec, check_security
from can_bridge.sections import (
    DEFAULT_SCENARIO,
    RunDerived,
    RunSpec,
    check_top,
    raise_problems,
    read_run,
    read_toml,
    scenario_path,
    with_faults,
    with_overrides,
)
from controller.app import read_program
from hilcan.errors import ConfigError

__all__ = ["ControllerConfig", "config_from_args", "load_config"]


@dataclass(frozen=True)
class ControllerConfig(RunDerived):
    """What the controller node reads of a scenario.

    It has the attributes of a whole scenario
    (:class:`can_bridge.scenario.Scenario`) that a control program's ``make_app`` and
    :func:`controller.runner.run_controller` use, so either serves them.

    Attributes
    ----------
    name : str
        The scenario's name (its file stem unless it says otherwise).
    path : Path
        The file it was read from (relative names in it resolve against its folder).
    run : RunSpec
        Plant or machine, rate, duration, mode, app.
    controller, trajectory : object
        ``[controller]`` and ``[trajectory]`` as the control program parsed them.
    program : object
        The control program (the plant's, or ``[run] app``).
    faults : FaultSpec
        ``[faults]``: the controller applies its ``controller_rx`` rules and silences.
    security : SecuritySpec
        ``[security]``: the command key, when commands are authenticated.
    fault_args : tuple of str
        ``--fault`` lines added on the command line.
    """

    name: str
    path: Path
    run: RunSpec
    controller: Any
    trajectory: Any
    program: Any = field(repr=False)
    faults: FaultSpec = field(default_factory=FaultSpec)
    security: SecuritySpec = field(default_factory=SecuritySpec)
    fault_args: tuple[str, ...] = ()

    def make_trajectory(self) -> Any:
        """The nominal trajectory at this tick period and duration, as the program makes it."""
        return self.program.make_trajectory(self.trajectory, self.dt_s, self.n_ticks)


def load_config(
    path_or_name: str | Path = DEFAULT_SCENARIO,
    app: str | None = None,
    machine: str | Path | None = None,
) -> ControllerConfig:
    """Read and check the controller's sections of a scenario.

    Parameters
    ----------
    path_or_name : str or Path, optional
        A file, or the name of a shipped scenario.
    app : str, optional
        A control program (``module`` or ``module:attribute``) replacing ``[run] app``.
    machine : str or Path, optional
        A machine folder replacing ``[run] machine`` (the controller reads its DBC).

    Returns
    -------
    ControllerConfig
        The checked configuration.

    Raises
    ------
    ConfigError
        Every problem of the controller's sections (and unknown sections), each as
        ``FILE:LINE: [section] key: what is wrong``.
    """
    path = scenario_path(path_or_name)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the scenario: {exc}") from exc
    checker, data = read_toml(path, text)
    top = check_top(checker, data)
    run = read_run(checker, data, app, machine)
    program, controller, trajectory = read_program(checker, data, run, top["presets"])
    faults = check_faults(
        checker, checker.table(data, "faults"), run.protocol_source, run.values.get("duration_s")
    )
    security = check_security(
        checker, checker.table(data, "security"), path.parent, run.values.get("plant")
    )
    raise_problems(checker)
    return ControllerConfig(
        name=top["name"] if top["name"] is not None else path.stem,
        path=path,
        run=run.spec(),
        controller=controller,
        trajectory=trajectory,
        program=program,
        faults=FaultSpec(**faults),
        security=security,
    )


def config_from_args(args: argparse.Namespace, mode: str | None = None) -> ControllerConfig:
    """The configuration the flags of :func:`can_bridge.sections.add_scenario_arguments`
    designate, ``--mode``/``--duration``/``--rate`` and ``--fault`` applied."""
    config = load_config(args.scenario, getattr(args, "app", None), getattr(args, "machine", None))
    config = with_overrides(config, mode, args.duration, args.rate)
    return with_faults(config, args.fault)
