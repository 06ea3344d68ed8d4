"""Scenarios: what one ``hilcan run --scenario FILE`` co-simulates, read from TOML.

A scenario names the plant and its parameter start values, the control law and
its gains, the nominal trajectory ``l₀(t)``, optional faults and the bridge's
valve-ECU timeout. :func:`load_scenario` reads a file (or a shipped scenario
by name, from ``hilcan/scenarios/``) and checks all of it before anything
runs: every problem is collected and reported at once in one
:class:`~hilcan.errors.ConfigError`, each as ``FILE:LINE: [section] key: what
is wrong``. Unknown sections and keys are errors (a misspelt key would
otherwise be silently ignored), numbers must be finite and in range, and
``[plant]`` keys are checked against the plant's declaration
(``plant_fmu/<plant>/plant.toml``).

File layout (every key but ``[trajectory] kind`` and the trajectory's levels
has a default)::

    name = "pulsed"                  # optional, defaults to the file stem
    description = "..."
    [run]
    plant = "stick_cylinder"         # one of plant_fmu.PLANTS
    duration_s = 12.0                # > 0, a whole number of ticks
    rate_hz = 300.0                  # control and bus rate, > 0
    mode = "lockstep"                # lockstep | realtime
    protocol = "classic"             # optional: a protocol variant of the plant's machine
    [plant]                          # FMU parameter start values by FMI name
    rope_contact_m = 0.45
    [controller]
    mode = "impedance"               # position | impedance
    m_d_kg = 388.9                   # ImpedanceParams and PositionLoopParams fields
    [trajectory]
    kind = "pulse"                   # constant | pulse | sine | noise | ramp
    base_m = 0.47                    # the fields of controller.trajectory.PulseSpec ...
    [faults]
    kill_controller_at_s = 3.0       # optional: stop the controller at that time
    bridge_rx = { drop_p = 1.0, ids = ["ValveCommand"], start_s = 1.0, stop_s = 1.5 }
    controller_rx = [{ bitflip_p = 0.1 }]  # a table, or an array of tables (rules in order)
    rogue = [{ kind = "masquerade", start_s = 1.0, stop_s = 1.5 }]  # the rogue node, silence
    [bridge]
    command_timeout_s = 0.05         # commands missing this long -> valve neutral
    [security]                       # optional: the authenticated command profile (SecOC)
    command_key_file = "valve.key"   # 128-bit key, relative to this file (or command_key_env)
    freshness_window = 300           # frames a command may be ahead of the last accepted one

The receive-path fault rules of ``[faults] bridge_rx`` and ``controller_rx``
(keys, defaults, what each fault does) are documented in :mod:`can_bridge.busfaults`;
each rule is checked here like any other key: ``drop_p`` etc. in 0..1,
``burst_every > burst_n``, ``start_s < stop_s`` and before the end of the run,
``ids`` DBC message names of the plant's protocol or 29-bit identifiers.
The ``[faults] rogue`` entries (a rogue node on the bus: insert, masquerade,
replay, flood; and a node that goes silent) are described by
:class:`can_bridge.busfaults.RogueSpec`; each entry's keys are checked for its
``kind``. :func:`with_faults` adds ``[faults]`` keys given on the command line.

This module is the bridge's reading of a scenario: it checks ``[plant]`` against the
plant's declaration and ``[bridge]``, and with :mod:`can_bridge.sections` and
:mod:`can_bridge.faultspec` every section both nodes read. ``[controller]`` and
``[trajectory]`` are the control program's: :func:`load_scenario` hands them to the
``read_program`` it is given (the composition root, :mod:`hilcan.scenario`, gives the
plant's control program), and without one keeps them as plain tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from can_bridge.faultspec import FaultSpec, check_faults
from can_bridge.machines import Machine
from can_bridge.protocol.secoc import SecuritySpec, check_security
from can_bridge.sections import (
    DEFAULT_SCENARIO,
    SCENARIO_DIR,
    RunDerived,
    RunMode,
    RunSpec,
    add_scenario_arguments,
    check_top,
    list_scenarios,
    raise_problems,
    read_run,
    read_toml,
    scenario_path,
    with_faults,
    with_overrides,
)
from can_bridge.timedbus import BusTiming, parse_bus_timing
from can_bridge.tomlcheck import Checker, Key, gt0, type_problem
from hilcan.errors import BuildError, ConfigError, FmuError
from plant_fmu import PLANTS, load_plant
from plant_fmu.runtime import fmu_variables

__all__ = [
    "DEFAULT_SCENARIO",
    "SCENARIO_DIR",
    "BridgeSpec",
    "FaultSpec",
    "ReadProgram",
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

#: What reads a scenario's ``[controller]`` and ``[trajectory]``:
#: ``read_program(checker, data, run, presets)`` returns ``(program, controller,
#: trajectory)``, every problem gone to ``checker`` (see :func:`controller.app.read_program`).
ReadProgram = Callable[..., tuple[Any, Any, Any]]


@dataclass(frozen=True)
class BridgeSpec:
    """``[bridge]``: the bridge node's stand-in for the valve ECU.

    Attributes
    ----------
    command_timeout_s : float
        When no command has arrived for this long, the spools go to neutral, s
        (longer than one tick).
    """

    command_timeout_s: float = 0.05


@dataclass(frozen=True)
class Scenario(RunDerived):
    """A checked scenario.

    Attributes
    ----------
    name : str
        Name (the file stem unless the file says otherwise).
    description : str
        Free text.
    path : Path
        File it was read from.
    source_text : str
        The file's text, to attach to the trace.
    run : RunSpec
        Plant, duration, rate, mode.
    plant_parameters : Mapping[str, float | int | bool]
        FMU parameter start values that differ from ``plant.toml``'s, by FMI
        variable name (read-only).
    controller : object
        The control program's configuration, as the plant's module
        (``controller/plants/<plant>.py``) parsed ``[controller]``.
    trajectory : object
        The nominal trajectory's spec, as the plant's module parsed ``[trajectory]``.
    faults : FaultSpec
        Faults to inject.
    bridge : BridgeSpec
        Bridge settings.
    security : SecuritySpec
        The authenticated command profile (off by default).
    fault_args : tuple of str
        ``[faults]`` lines added on the command line (:func:`with_faults`), passed on
        to node processes.
    presets : tuple of str
        The plot presets of the plant that show what this scenario is about
        (``hilcan run --plot``, ``hilcan trace plot`` with no option).
    program : object or None
        The control program that read ``[controller]`` and ``[trajectory]`` (the
        plant's ``controller/plants/<plant>.py`` or ``[run] app``); None when they were
        kept as plain tables (the bridge's own reading).
    """

    name: str
    description: str
    path: Path
    source_text: str = field(repr=False)
    run: RunSpec
    plant_parameters: Mapping[str, float | int | bool]
    controller: Any
    trajectory: Any
    faults: FaultSpec
    bridge: BridgeSpec
    security: SecuritySpec = field(default_factory=SecuritySpec)
    fault_args: tuple[str, ...] = ()
    presets: tuple[str, ...] = ()
    program: Any = field(default=None, repr=False)
    #: ``[bus]``: the wire model in lockstep (off by default, see :mod:`can_bridge.timedbus`).
    bus: BusTiming = field(default_factory=BusTiming)

    def make_trajectory(self) -> Any:
        """The nominal trajectory at this scenario's tick period and duration.

        Returns
        -------
        Trajectory
            The reference by tick, as the plant's module makes it.

        Raises
        ------
        ConfigError
            The scenario was read without its control program.
        """
        if self.program is None:
            raise ConfigError(f"scenario {self.name!r} was read without its control program")
        return self.program.make_trajectory(self.trajectory, self.dt_s, self.n_ticks)

    def to_dict(self) -> dict[str, Any]:
        """Everything the scenario sets, defaults included, as JSON-ready data.

        Returns
        -------
        dict
            ``name``, ``description``, ``path`` and one entry per section
            (``run`` also gives ``dt_s`` and ``n_ticks``); enums as their values.
        """
        if self.program is None:  # read without its control program: the tables as they are
            controller = dict(self.controller)
        else:
            controller = self.program.controller_to_dict(self.controller)
        if isinstance(self.trajectory, Mapping):  # a user's program: [trajectory] as it is
            trajectory = dict(self.trajectory)
        else:
            trajectory = {"kind": self.trajectory.kind, **dataclasses.asdict(self.trajectory)}
        return {
            "name": self.name,
            "description": self.description,
            "presets": list(self.presets),
            "path": str(self.path),
            "run": {
                "plant": self.run.plant,
                "duration_s": self.run.duration_s,
                "rate_hz": self.run.rate_hz,
                "mode": self.run.mode.value,
                "app": self.run.app,
                "machine": None if self.run.machine is None else str(self.run.machine),
                "protocol": self.run.protocol,
                "dt_s": self.dt_s,
                "n_ticks": self.n_ticks,
            },
            "plant": dict(self.plant_parameters),
            "controller": controller,
            "trajectory": trajectory,
            "faults": dataclasses.asdict(self.faults),
            "bridge": dataclasses.asdict(self.bridge),
            "security": dataclasses.asdict(self.security),
            "bus": dataclasses.asdict(self.bus),
        }

    def to_metadata(self) -> dict[str, str]:
        """:meth:`to_dict` flattened to strings, for an MCAP Metadata record.

        Returns
        -------
        dict of str to str
            Keys ``"section.key"`` (``"name"`` etc. at the top); strings as
            they are, other values as JSON.
        """
        out: dict[str, str] = {}
        for key, value in self.to_dict().items():
            items = value.items() if isinstance(value, dict) else [(None, value)]
            for sub, v in items:
                name = key if sub is None else f"{key}.{sub}"
                out[name] = v if isinstance(v, str) else json.dumps(v)
        return out


_BRIDGE_KEYS: dict[str, Key] = {"command_timeout_s": Key(float, BridgeSpec.command_timeout_s, gt0)}


def _check_plant_parameters(
    checker: Checker, raw: dict[str, Any], plant_name: str | None, machine: Machine | None
) -> dict[str, float | int | bool]:
    """``[plant]``: each key must be a parameter of the plant, of its type, within min/max
    (as the plant's ``plant.toml`` declares, or the user's FMU's model description)."""
    if plant_name is None and machine is None:  # the plant is wrong: already listed
        return {}
    try:
        if machine is not None:
            variables = fmu_variables(machine.fmu)
            where = str(machine.fmu)
            plant_name = machine.name
        else:
            assert plant_name is not None
            variables = load_plant(plant_name).variables
            where = f"plant_fmu/{plant_name}/plant.toml"
    except (BuildError, FmuError, ConfigError) as exc:
        checker.add("run", "machine" if machine else "plant", f"cannot read the plant: {exc}")
        return {}
    declared = {v.name: v for v in variables}
    parameters = [v.name for v in variables if v.causality == "parameter"]
    out: dict[str, float | int | bool] = {}
    for key, value in raw.items():
        var = declared.get(key)
        if var is None:
            close = difflib.get_close_matches(key, parameters, n=2)
            hint = f"; did you mean {' or '.join(map(repr, close))}?" if close else ""
            checker.add(
                "plant", key, f"unknown FMU parameter of {plant_name!r} (see {where}){hint}"
            )
            continue
        if var.causality != "parameter":
            checker.add(
                "plant",
                key,
                f"is an {var.causality} of {plant_name!r}, not a parameter: it cannot be set here",
            )
            continue
        want = {"Real": float, "Integer": int, "Boolean": bool}.get(var.type)
        if want is None:
            checker.add("plant", key, f"is a {var.type} parameter: hilcan sets only numbers")
            continue
        problem = type_problem(value, want)
        if problem is None and want is not bool:
            if var.min is not None and value < var.min:
                problem = f"{value!r} is below the minimum {var.min!r} of {where}"
            elif var.max is not None and value > var.max:
                problem = f"{value!r} is above the maximum {var.max!r} of {where}"
        if problem is not None:
            checker.add("plant", key, f"{problem} ({var.type} parameter)")
            continue
        out[key] = float(value) if want is float else value
    return out


def _parse(
    path: Path,
    text: str,
    app: str | None = None,
    machine: str | Path | None = None,
    read_program: ReadProgram | None = None,
) -> Scenario:
    checker, data = read_toml(path, text)
    top = check_top(checker, data)
    run = read_run(checker, data, app, machine, known_plants=PLANTS)
    protocol_source = run.protocol_source
    dt_s = run.dt_s
    plant_parameters = _check_plant_parameters(
        checker, checker.table(data, "plant"), run.values.get("plant"), run.machine
    )
    program = None
    if read_program is not None:  # the control program checks its own sections
        program, controller, trajectory = read_program(checker, data, run, top["presets"])
    else:  # the bridge's reading: the control program's sections as plain tables
        controller = dict(checker.table(data, "controller"))
        trajectory = dict(checker.table(data, "trajectory"))
    faults = check_faults(
        checker, checker.table(data, "faults"), protocol_source, run.values.get("duration_s")
    )
    bridge = checker.keys(checker.table(data, "bridge"), "bridge", _BRIDGE_KEYS)
    security = check_security(
        checker, checker.table(data, "security"), path.parent, run.values.get("plant")
    )

    bus = _check_bus(checker, checker.table(data, "bus"))
    timeout_s = bridge.get("command_timeout_s")
    if timeout_s is not None and dt_s is not None and timeout_s <= dt_s:
        checker.add(
            "bridge",
            "command_timeout_s",
            f"{timeout_s!r} s is not longer than one tick ({dt_s:.6g} s): every command "
            "would time out",
        )

    raise_problems(checker)
    assert dt_s is not None
    assert trajectory is not None
    assert controller is not None
    return Scenario(
        name=top["name"] if top["name"] is not None else path.stem,
        description=top["description"],
        presets=tuple(top["presets"]),
        path=path,
        source_text=text,
        run=run.spec(),
        plant_parameters=MappingProxyType(dict(plant_parameters)),
        controller=controller,
        trajectory=trajectory,
        faults=FaultSpec(**faults),
        bridge=BridgeSpec(**bridge),
        security=security,
        program=program,
        bus=bus,
    )


def _check_bus(checker: Checker, table: dict[str, Any]) -> BusTiming:
    """``[bus]``: the wire model's timing and bitrates (see :mod:`can_bridge.timedbus`)."""
    spec, problems = parse_bus_timing(table)
    for key, what in problems:
        checker.add("bus", key, what)
    return spec


def with_bus_timing(
    scenario: Scenario, timing: str | None = None, bitrate: int | None = None
) -> Scenario:
    """The scenario with its ``[bus]`` timing or bitrate replaced (``--bus-timing``,
    ``--bus-bitrate``).

    Raises
    ------
    ConfigError
        A timing that is not one of ``off``, ``exact``, ``worst``, or a bitrate that is not
        positive.
    """
    table: dict[str, object] = dataclasses.asdict(scenario.bus)
    table = {k: v for k, v in table.items() if v is not None}
    if timing is not None:
        table["timing"] = timing
    if bitrate is not None:
        table["bitrate"] = bitrate
    spec, problems = parse_bus_timing(table)
    if problems:
        raise ConfigError(
            "--bus-timing/--bus-bitrate", [f"[bus] {key}: {what}" for key, what in problems]
        )
    return dataclasses.replace(scenario, bus=spec)


def load_scenario(
    path_or_name: str | Path = DEFAULT_SCENARIO,
    app: str | None = None,
    machine: str | Path | None = None,
    read_program: ReadProgram | None = None,
) -> Scenario:
    """Read and check a scenario; every problem of the file is reported at once.

    Parameters
    ----------
    path_or_name : str or Path, optional
        A file, or the name of a shipped scenario (see :func:`scenario_path`);
        :data:`DEFAULT_SCENARIO` by default.
    app : str, optional
        A control program (``module`` or ``module:attribute``) replacing ``[run] app``.
    machine : str or Path, optional
        A machine folder replacing ``[run] machine``.
    read_program : callable, optional
        What reads ``[controller]`` and ``[trajectory]`` (:data:`ReadProgram`); without
        it they stay plain tables (the bridge's own reading). :func:`hilcan.scenario.load_scenario`
        gives the plant's control program.

    Returns
    -------
    Scenario
        The checked scenario, defaults filled in.

    Raises
    ------
    ConfigError
        The file cannot be read, or has problems; ``problems`` lists each as
        ``FILE:LINE: [section] key: what is wrong`` (a TOML syntax error stops
        the reading, so it comes alone).
    """
    path = scenario_path(path_or_name)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the scenario: {exc}") from exc
    return _parse(path, text, app, machine, read_program)


def scenario_from_text(
    text: str,
    path: Path,
    app: str | None = None,
    machine: str | Path | None = None,
    read_program: ReadProgram | None = None,
) -> Scenario:
    """Check a scenario given as TOML text, exactly as :func:`load_scenario` checks a file.

    Parameters
    ----------
    text : str
        The scenario's TOML (attached to the run's trace as the scenario file).
    path : Path
        The file it stands for: names problems, gives the default name, and is the
        folder that relative names in it (``[run] app``, ``machine``, key files) resolve
        against. It need not exist.
    app, machine, read_program : optional
        As for :func:`load_scenario`.

    Returns
    -------
    Scenario
        The checked scenario.

    Raises
    ------
    ConfigError
        Every problem of the text, as :func:`load_scenario` reports them.
    """
    return _parse(Path(path), text, app, machine, read_program)


def scenario_from_args(
    args: argparse.Namespace,
    mode: str | None = None,
    read_program: ReadProgram | None = None,
) -> Scenario:
    """The scenario the flags of :func:`add_scenario_arguments` designate, overrides applied."""
    scenario = load_scenario(
        args.scenario, getattr(args, "app", None), getattr(args, "machine", None), read_program
    )
    scenario = with_overrides(scenario, mode, args.duration, args.rate)
    return with_faults(scenario, args.fault)
