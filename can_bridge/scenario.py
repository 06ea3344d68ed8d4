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
(keys, defaults, what each fault does) are documented in :mod:`can_bridge.faults`;
each rule is checked here like any other key: ``drop_p`` etc. in 0..1,
``burst_every > burst_n``, ``start_s < stop_s`` and before the end of the run,
``ids`` DBC message names of the plant's protocol or 29-bit identifiers.
The ``[faults] rogue`` entries (a rogue node on the bus: insert, masquerade,
replay, flood; and a node that goes silent) are described by
:class:`can_bridge.faults.RogueSpec`; each entry's keys are checked for its
``kind``. :func:`with_faults` adds ``[faults]`` keys given on the command line.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import enum
import json
import math
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import hilcan
from can_bridge.faults import COUNTER_POLICIES, ROGUE_KINDS, SILENT_NODES, RogueSpec, RxFaults
from can_bridge.machines import NAME_RE, Machine, load_machine
from can_bridge.timedbus import BusTiming, parse_bus_timing
from can_bridge.tomlcheck import (
    REQUIRED,
    TOML_ERROR_RE,
    Checker,
    Key,
    ge0,
    gt0,
    one_of,
    probability,
    toml_type,
    type_problem,
)
from controller.app import plant_module
from hilcan.errors import BuildError, ConfigError, FmuError
from plant_fmu import PLANTS, load_plant
from plant_fmu.runtime import fmu_variables

__all__ = [
    "DEFAULT_SCENARIO",
    "SCENARIO_DIR",
    "BridgeSpec",
    "FaultSpec",
    "RunMode",
    "RunSpec",
    "Scenario",
    "SecuritySpec",
    "list_scenarios",
    "load_scenario",
    "scenario_from_text",
    "scenario_path",
    "with_bus_timing",
    "with_faults",
]

#: Folder of the shipped scenarios (``hilcan/scenarios/<name>.toml``).
SCENARIO_DIR: Path = Path(hilcan.__file__).parent / "scenarios"

#: The scenario ``hilcan run`` uses without ``--scenario``: Fig 8 of Salcudean et al., the
#: shortest run that exercises contact, the impedance law and its steady-state accuracy.
DEFAULT_SCENARIO: str = "pulsed"


class RunMode(enum.Enum):
    """How the co-simulation advances time."""

    #: Bridge and controller step tick by tick, each waiting for the other: as fast as possible.
    LOCKSTEP = "lockstep"
    #: Ticks are paced by the wall clock at ``rate_hz``.
    REALTIME = "realtime"


@dataclass(frozen=True)
class RunSpec:
    """``[run]``: which plant, how long and how fast.

    Attributes
    ----------
    plant : str
        Plant name, one of ``plant_fmu.PLANTS``.
    duration_s : float
        Duration of the run, s (a whole number of ticks).
    rate_hz : float
        Control and bus rate, Hz; one tick is ``1 / rate_hz``.
    mode : RunMode
        Lockstep or real time.
    app : str or None
        The user's own control program, ``module`` or ``module:attribute`` (see
        :func:`controller.app.load_program`), instead of the plant's shipped one.
    machine : Path or None
        The user's own machine folder (FMU, DBC, mapping: :func:`can_bridge.machines.load_machine`)
        instead of the shipped plant's.
    """

    plant: str = "stick_cylinder"
    duration_s: float = 10.0
    rate_hz: float = 300.0
    mode: RunMode = RunMode.LOCKSTEP
    app: str | None = None
    machine: Path | None = None

    @property
    def dt_s(self) -> float:
        """Tick period ``1 / rate_hz``, s."""
        return 1.0 / self.rate_hz

    @property
    def n_ticks(self) -> int:
        """Number of ticks of the run; the last tick is ``n_ticks`` (``t = duration_s``)."""
        return round(self.duration_s * self.rate_hz)


@dataclass(frozen=True)
class FaultSpec:
    """``[faults]``: faults to inject, for tests; none by default.

    Attributes
    ----------
    kill_controller_at_s : float or None
        Stop the controller node at this time, s (within the run), or never.
    bridge_rx : tuple of RxFaults
        Fault rules on the bridge's receive path, applied in order.
    controller_rx : tuple of RxFaults
        Fault rules on the controller's receive path, applied in order.
    rogue : tuple of RogueSpec
        The rogue node's attacks and the nodes' silences.
    """

    kill_controller_at_s: float | None = None
    bridge_rx: tuple[RxFaults, ...] = ()
    controller_rx: tuple[RxFaults, ...] = ()
    rogue: tuple[RogueSpec, ...] = ()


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
class SecuritySpec:
    """``[security]``: the authenticated command profile (see :mod:`can_bridge.protocol.secoc`).

    Off unless the scenario names where the key is. The key itself is never in
    the scenario (whose text goes into the trace), only its file or variable.

    Attributes
    ----------
    command_key_file : str or None
        File holding the 128-bit command key (16 raw bytes or 32 hex digits),
        resolved against the scenario's folder.
    command_key_env : str or None
        Environment variable holding the key as 32 hex digits (instead of a file).
    freshness_window : int
        How many frames a command's freshness value may be ahead of the last
        accepted one: the longest command outage the valve ECU recovers from
        (300: 1 s at 300 Hz). Each 15 frames of window is one more MAC a
        receiver tries on a frame that is not authentic.
    """

    command_key_file: str | None = None
    command_key_env: str | None = None
    freshness_window: int = 300

    @property
    def enabled(self) -> bool:
        """``True`` when commands are authenticated."""
        return self.command_key_file is not None or self.command_key_env is not None


@dataclass(frozen=True)
class Scenario:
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
    #: ``[bus]``: the wire model in lockstep (off by default, see :mod:`can_bridge.timedbus`).
    bus: BusTiming = field(default_factory=BusTiming)

    @property
    def dt_s(self) -> float:
        """Tick period, s."""
        return self.run.dt_s

    @property
    def n_ticks(self) -> int:
        """Number of ticks of the run."""
        return self.run.n_ticks

    @property
    def machine(self) -> Machine | None:
        """The user's own machine (``[run] machine``), or None for the shipped plant."""
        return None if self.run.machine is None else load_machine(self.run.machine)

    @property
    def protocol_source(self) -> str:
        """What :func:`~can_bridge.protocol.load_protocol` takes: the plant's name, or the
        user's machine's DBC."""
        machine = self.machine
        return self.run.plant if machine is None else str(machine.protocol)

    @property
    def program(self) -> Any:
        """The control program: the plant's (``controller/plants/<plant>.py``) or ``[run] app``."""
        return plant_module(self.run.plant, self.run.app, self.path.parent)

    def make_trajectory(self) -> Any:
        """The nominal trajectory at this scenario's tick period and duration.

        Returns
        -------
        Trajectory
            The reference by tick, as the plant's module makes it.
        """
        return self.program.make_trajectory(self.trajectory, self.dt_s, self.n_ticks)

    def to_dict(self) -> dict[str, Any]:
        """Everything the scenario sets, defaults included, as JSON-ready data.

        Returns
        -------
        dict
            ``name``, ``description``, ``path`` and one entry per section
            (``run`` also gives ``dt_s`` and ``n_ticks``); enums as their values.
        """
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


# --------------------------------------------------------------------------- finding files


def list_scenarios() -> list[str]:
    """Names of the shipped scenarios.

    Returns
    -------
    list of str
        Stems of ``hilcan/scenarios/*.toml``, sorted.
    """
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def scenario_path(path_or_name: str | Path) -> Path:
    """The file a scenario argument designates.

    Parameters
    ----------
    path_or_name : str or Path
        A ``Path``, a string with a ``/`` or ending in ``.toml`` (a file), or
        the name of a shipped scenario (``"pulsed"``).

    Returns
    -------
    Path
        The file; not checked for existence when given as a path.

    Raises
    ------
    ConfigError
        A name that is not a shipped scenario.
    """
    if isinstance(path_or_name, Path):
        return path_or_name
    text = str(path_or_name)
    if "/" in text or "\\" in text or text.endswith(".toml"):
        return Path(text)
    path = SCENARIO_DIR / f"{text}.toml"
    if not path.is_file():
        raise ConfigError(
            f"unknown scenario {text!r}; shipped scenarios: {', '.join(list_scenarios())} "
            "(or give the path of a .toml file)"
        )
    return path


_RUN_KEYS: dict[str, Key] = {
    "plant": Key(
        str,
        RunSpec.plant,
        lambda v: None if NAME_RE.match(v) else f"{v!r} is not a plant name (letters, digits, _)",
    ),
    "duration_s": Key(float, RunSpec.duration_s, gt0),
    "rate_hz": Key(float, RunSpec.rate_hz, gt0),
    "mode": Key(str, RunSpec.mode.value, one_of(*(m.value for m in RunMode))),
    "app": Key(str, None),
    "machine": Key(str, None),
}

_RX_RULES = ("bridge_rx", "controller_rx")
_FAULT_KEYS: dict[str, Key] = {
    "kill_controller_at_s": Key(float, None, ge0),
    **{name: Key(dict, ()) for name in _RX_RULES},  # checked by _check_rx_rules
    "rogue": Key(list, ()),  # checked by _check_rogue
}
_ROGUE_COMMON = ("kind", "start_s", "stop_s")


def _rate(v: object) -> str | None:
    return type_problem(v, float) or gt0(v)  # type: ignore[arg-type]


def _flood_rate(v: object) -> str | None:
    if v == "max":
        return None
    problem = _rate(v)
    return None if problem is None else f'{problem} (or "max": as fast as the rogue can send)'


#: Keys of a ``[faults] rogue`` entry beyond kind/start_s/stop_s, by kind.
_ROGUE_KIND_KEYS: dict[str, tuple[str, ...]] = {
    "insert": ("rate_hz", "message", "source_address", "signals", "data_id"),
    "masquerade": ("rate_hz", "message", "signals", "counter"),
    "replay": ("rate_hz", "message", "replay_from_s"),
    "flood": ("rate_hz", "id", "dlc"),
    "silence": ("node",),
}
_ROGUE_DEFAULTS = RogueSpec(kind="insert")
_ROGUE_KEYS: dict[str, Key] = {
    "kind": Key(str, REQUIRED, one_of(*ROGUE_KINDS)),
    "start_s": Key(float, _ROGUE_DEFAULTS.start_s, ge0),
    "rate_hz": Key(object, _ROGUE_DEFAULTS.rate_hz, _rate),
    "stop_s": Key(float, _ROGUE_DEFAULTS.stop_s, ge0),
    "message": Key(str, _ROGUE_DEFAULTS.message),
    "source_address": Key(
        int,
        _ROGUE_DEFAULTS.source_address,
        lambda v: None if 0 <= v <= 0xFF else f"must be a J1939 source address 0..255, got {v!r}",
    ),
    "signals": Key(dict, {}),
    "data_id": Key(
        int,
        _ROGUE_DEFAULTS.data_id,
        lambda v: None if 0 <= v <= 0xFFFF else f"must be a 16-bit data ID 0..65535, got {v!r}",
    ),
    "counter": Key(str, _ROGUE_DEFAULTS.counter, one_of(*COUNTER_POLICIES)),
    "replay_from_s": Key(float, _ROGUE_DEFAULTS.replay_from_s, ge0),
    "id": Key(
        int,
        _ROGUE_DEFAULTS.id,
        lambda v: None if 0 <= v <= 0x1FFFFFFF else f"{v:#x} is not a 29-bit identifier",
    ),
    "dlc": Key(
        int,
        _ROGUE_DEFAULTS.dlc,
        lambda v: None if 0 <= v <= 8 else f"must be 0..8 data bytes, got {v!r}",
    ),
    "node": Key(str, _ROGUE_DEFAULTS.node, one_of(*SILENT_NODES)),
}
_RX_DEFAULTS = RxFaults()
_RX_KEYS: dict[str, Key] = {
    "drop_p": Key(float, _RX_DEFAULTS.drop_p, probability),
    "burst_n": Key(int, _RX_DEFAULTS.burst_n, ge0),
    "burst_every": Key(int, _RX_DEFAULTS.burst_every, ge0),
    "delay_s": Key(float, _RX_DEFAULTS.delay_s, ge0),
    "delay_p": Key(float, _RX_DEFAULTS.delay_p, probability),
    "repeat_p": Key(float, _RX_DEFAULTS.repeat_p, probability),
    "duplicate_p": Key(float, _RX_DEFAULTS.duplicate_p, probability),
    "reorder_p": Key(float, _RX_DEFAULTS.reorder_p, probability),
    "bitflip_p": Key(float, _RX_DEFAULTS.bitflip_p, probability),
    "bitflip_bits": Key(int, _RX_DEFAULTS.bitflip_bits, gt0),
    "ids": Key(list, _RX_DEFAULTS.ids),
    "start_s": Key(float, _RX_DEFAULTS.start_s, ge0),
    "stop_s": Key(float, _RX_DEFAULTS.stop_s, ge0),
    "seed": Key(int, _RX_DEFAULTS.seed),
}
_MAX_EXTENDED_ID = 0x1FFFFFFF
_BRIDGE_KEYS: dict[str, Key] = {"command_timeout_s": Key(float, BridgeSpec.command_timeout_s, gt0)}


def _window(v: int) -> str | None:
    from can_bridge.protocol.secoc import MAX_FRESHNESS_WINDOW

    if 1 <= v <= MAX_FRESHNESS_WINDOW:
        return None
    return f"must be 1..{MAX_FRESHNESS_WINDOW} frames, got {v!r}"


_SECURITY_KEYS: dict[str, Key] = {
    "command_key_file": Key(str, None),
    "command_key_env": Key(str, None),
    "freshness_window": Key(int, SecuritySpec.freshness_window, _window),
}
_TOP_KEYS: dict[str, Key] = {
    "name": Key(str, None),
    "description": Key(str, ""),
    "presets": Key(list, ()),
}
_SECTIONS = ("run", "plant", "controller", "trajectory", "faults", "bridge", "security", "bus")


def _check_reference(
    checker: Checker,
    check: Callable[..., None],
    trajectory: Any,
    protocol_source: str | None,
    dt_s: float,
    run: dict[str, Any],
) -> None:
    """The control program checks its reference against the machine's protocol."""
    from can_bridge.protocol import load_protocol
    from hilcan.errors import HilcanError

    if protocol_source is None or "duration_s" not in run:
        return
    try:
        protocol = load_protocol(protocol_source)
    except HilcanError:
        return  # a broken protocol is reported where the run opens it
    check(checker, trajectory, protocol, dt_s, round(run["duration_s"] / dt_s))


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


def _check_security(
    checker: Checker, raw: dict[str, Any], folder: Path, plant_name: str | None
) -> SecuritySpec:
    """``[security]``: one key source that yields a 128-bit key, for a plant with a layout."""
    values = checker.keys(raw, "security", _SECURITY_KEYS)
    if not raw:
        return SecuritySpec()
    from can_bridge.protocol.secoc import key_problem, overlay_path, secured_plants

    file, env = values.get("command_key_file"), values.get("command_key_env")
    if file is not None and env is not None:
        checker.add(
            "security", "command_key_env", "give command_key_file or command_key_env, not both"
        )
        return SecuritySpec()
    if file is None and env is None:
        if "command_key_file" not in raw and "command_key_env" not in raw:
            checker.add(
                "security",
                None,
                "needs command_key_file (a key file) or command_key_env (a variable holding "
                "the key); the key itself never goes into a scenario",
            )
        return SecuritySpec()
    if file is not None:
        file = str(folder / Path(file).expanduser())
    problem = key_problem(file=file, env=env)
    if problem is not None:
        checker.add(
            "security", "command_key_file" if file is not None else "command_key_env", problem
        )
    if plant_name is not None and not overlay_path(plant_name).is_file():
        checker.add(
            "security",
            None,
            f"plant {plant_name!r} has no authenticated command layout "
            f"({overlay_path(plant_name)}); plants with one: {', '.join(secured_plants())}",
        )
    return SecuritySpec(file, env, values.get("freshness_window", SecuritySpec.freshness_window))


def _message_names(plant_name: str | None) -> set[str] | None:
    """Names of the messages of the plant's protocol, or None if it cannot be read."""
    from can_bridge.protocol import load_protocol  # the DBC is read only when ids name messages
    from hilcan.errors import HilcanError

    if plant_name is None:
        return None
    try:
        return {m.name for m in load_protocol(plant_name).messages}
    except HilcanError:
        return None


def _check_window(
    checker: Checker, label: str, values: dict[str, Any], duration_s: float | None
) -> None:
    """A fault's ``start_s``/``stop_s``: stop after start, start before the end of the run."""
    start_s, stop_s = values.get("start_s"), values.get("stop_s")
    if start_s is not None and stop_s is not None and stop_s <= start_s:
        checker.add(
            "faults", f"{label}.stop_s", f"{stop_s!r} s is not after start_s = {start_s!r} s"
        )
    if start_s is not None and duration_s is not None and start_s >= duration_s:
        checker.add(
            "faults",
            f"{label}.start_s",
            f"{start_s!r} s is not before the end of the run ({duration_s!r} s)",
        )


def _check_rx_rules(
    checker: Checker,
    name: str,
    raw: object,
    plant_name: str | None,
    duration_s: float | None,
) -> tuple[RxFaults, ...]:
    """``[faults] bridge_rx`` / ``controller_rx``: a table or an array of tables of rules."""
    if isinstance(raw, dict):
        tables, labels = [raw], [name]
    elif isinstance(raw, list):
        tables, labels = raw, [f"{name}[{n}]" for n in range(len(raw))]
    else:
        checker.add("faults", name, f"must be a table or an array of tables, got {toml_type(raw)}")
        return ()
    rules: list[RxFaults] = []
    for table, label in zip(tables, labels, strict=True):
        if not isinstance(table, dict):
            checker.add("faults", label, f"must be a table, got {toml_type(table)}")
            continue
        before = len(checker.problems)
        values = checker.keys(
            table, "faults", _RX_KEYS, what=f" of a {name} rule", prefix=f"{label}."
        )
        ids = values.get("ids")
        if ids is not None:
            known = _message_names(plant_name) if any(isinstance(i, str) for i in ids) else set()
            for item in ids:
                if isinstance(item, str):
                    if known is not None and item not in known:
                        checker.add(
                            "faults",
                            f"{label}.ids",
                            f"{item!r} is not a message of the {plant_name!r} protocol "
                            f"(it has {', '.join(sorted(known))})",
                        )
                elif isinstance(item, bool) or not isinstance(item, int):
                    checker.add(
                        "faults",
                        f"{label}.ids",
                        f"must hold message names or integer IDs, got {toml_type(item)} {item!r}",
                    )
                elif not 0 <= item <= _MAX_EXTENDED_ID:
                    checker.add("faults", f"{label}.ids", f"{item:#x} is not a 29-bit identifier")
            values["ids"] = tuple(ids)
        burst_n, burst_every = values.get("burst_n", 0), values.get("burst_every", 0)
        if burst_n > 0 and burst_every <= burst_n:
            checker.add(
                "faults",
                f"{label}.burst_every",
                f"must be greater than burst_n = {burst_n} (a burst of {burst_n} frames "
                f"every burst_every frames), got {burst_every!r}",
            )
        _check_window(checker, label, values, duration_s)
        if len(checker.problems) == before:
            rules.append(RxFaults(**values))
    return tuple(rules)


def _protocol_message(plant_name: str | None, name: str | None) -> Any:
    """The spec of message ``name`` (default: the plant's command message), or None."""
    from can_bridge.mapping import mapping_path  # read only when a rogue entry needs it
    from can_bridge.protocol import load_protocol
    from hilcan.errors import HilcanError

    if plant_name is None:
        return None
    try:
        protocol = load_protocol(plant_name)
        if name is None:
            mapping = tomllib.loads(mapping_path(plant_name).read_text(encoding="utf-8"))
            name = mapping["valve_ecu"]["command"]
        return protocol.message(str(name))
    except (HilcanError, OSError, KeyError, tomllib.TOMLDecodeError):
        return None


def _check_rogue(
    checker: Checker, raw: object, plant_name: str | None, duration_s: float | None
) -> tuple[RogueSpec, ...]:
    """``[faults] rogue``: an array of tables, each checked for the keys of its kind."""
    if isinstance(raw, dict):
        raw = [raw]
    if not isinstance(raw, list):
        checker.add("faults", "rogue", f"must be an array of tables, got {toml_type(raw)}")
        return ()
    entries: list[RogueSpec] = []
    for n, table in enumerate(raw):
        label = f"rogue[{n}]"
        if not isinstance(table, dict):
            checker.add("faults", label, f"must be a table, got {toml_type(table)}")
            continue
        kind = table.get("kind")
        if kind is None:
            checker.add("faults", f"{label}.kind", f"missing: one of {', '.join(ROGUE_KINDS)}")
            continue
        problem = type_problem(kind, str) or one_of(*ROGUE_KINDS)(kind)
        if problem is not None:
            checker.add("faults", f"{label}.kind", problem)
            continue
        before = len(checker.problems)
        schema = {k: _ROGUE_KEYS[k] for k in (*_ROGUE_COMMON, *_ROGUE_KIND_KEYS[kind])}
        if kind == "flood":
            schema["rate_hz"] = Key(object, None, _flood_rate)
        article = "an" if kind[0] in "aeiou" else "a"
        values = checker.keys(
            table, "faults", schema, what=f" of {article} {kind} entry", prefix=f"{label}."
        )
        if isinstance(values.get("rate_hz"), int | float):
            values["rate_hz"] = float(values["rate_hz"])
        _check_window(checker, label, values, duration_s)
        replay_from, start_s = values.get("replay_from_s"), values.get("start_s")
        if kind == "replay" and None not in (replay_from, start_s) and replay_from >= start_s:
            checker.add(
                "faults",
                f"{label}.replay_from_s",
                f"{replay_from!r} s is not before start_s = {start_s!r} s: the frames "
                "replayed are start_s - replay_from_s old",
            )
        if "message" in schema and plant_name is not None:
            spec = _protocol_message(plant_name, values.get("message"))
            if spec is None and values.get("message") is not None:
                known = _message_names(plant_name) or set()
                checker.add(
                    "faults",
                    f"{label}.message",
                    f"{values['message']!r} is not a message of the {plant_name!r} protocol "
                    f"(it has {', '.join(sorted(known))})",
                )
            for sig, value in dict(values.get("signals", {})).items():
                problem = _signal_problem(spec, sig, value)
                if problem is not None:
                    checker.add("faults", f"{label}.signals", problem)
        values["signals"] = tuple(dict(values.get("signals", {})).items())
        if len(checker.problems) == before:
            entries.append(RogueSpec(**values))
    return tuple(entries)


def _signal_problem(spec: Any, name: str, value: object) -> str | None:
    """Why ``value`` cannot be signal ``name`` of message ``spec``, or None."""
    if spec is None:
        return None
    if name not in spec.payload_signals:
        return (
            f"{name!r} is not a signal {spec.name} lets a sender set "
            f"(it has {', '.join(spec.payload_signals)})"
        )
    if isinstance(value, str):
        choices = spec.choices(name)
        if value not in choices.values():
            return f"{name} = {value!r} is not in its value table ({', '.join(choices.values())})"
        return None
    problem = type_problem(value, float)
    if problem is not None:
        return f"{name} {problem}"
    lo, hi, unit = spec.signal_range(name)
    if not lo <= value <= hi:
        return f"{name} = {value!r} is outside its range {lo:g}..{hi:g} {unit}".rstrip()
    return None


def _check_faults(
    checker: Checker, raw_faults: dict[str, Any], plant_name: str | None, duration_s: float | None
) -> dict[str, Any]:
    """``[faults]``: the section's keys, rules and rogue entries, as FaultSpec fields."""
    faults = checker.keys(raw_faults, "faults", _FAULT_KEYS, ignore=(*_RX_RULES, "rogue"))
    for name in _RX_RULES:
        faults[name] = _check_rx_rules(
            checker, name, raw_faults.get(name, []), plant_name, duration_s
        )
    faults["rogue"] = _check_rogue(checker, raw_faults.get("rogue", []), plant_name, duration_s)
    kill_s = faults.get("kill_controller_at_s")
    if kill_s is not None and duration_s is not None and kill_s >= duration_s:
        checker.add(
            "faults",
            "kill_controller_at_s",
            f"{kill_s!r} s is not before the end of the run ({duration_s!r} s)",
        )
    return faults


def _parse(
    path: Path, text: str, app: str | None = None, machine: str | Path | None = None
) -> Scenario:
    checker = Checker(path, text)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        found = TOML_ERROR_RE.search(str(exc))
        line = int(found.group(1)) if found else checker.lines.last
        message = TOML_ERROR_RE.sub("", str(exc)).strip()
        column = f" (column {found.group(2)})" if found else ""
        raise ConfigError(
            f"{path}: invalid TOML", [f"{path}:{line}: TOML syntax error: {message}{column}"]
        ) from exc

    for key, value in data.items():
        if key not in _SECTIONS and key not in _TOP_KEYS:
            close = difflib.get_close_matches(key, [*_SECTIONS, *_TOP_KEYS], n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            label = f"[{key}]" if isinstance(value, dict) else key
            known = ", ".join([*_TOP_KEYS, *(f"[{s}]" for s in _SECTIONS)])
            line = checker.lines.of(key)
            checker.problems.append(
                (line, f"{path}:{line}: {label}: unknown section or key (known: {known}){hint}")
            )
    top = checker.keys({k: v for k, v in data.items() if k in _TOP_KEYS}, None, _TOP_KEYS)

    run = checker.keys(checker.table(data, "run"), "run", _RUN_KEYS)
    if app is not None:  # --app: the user's control program instead of the file's
        run["app"] = app
    if machine is not None:  # --machine: the user's machine folder
        run["machine"] = str(Path(machine).resolve())
    own: Machine | None = None
    if run.get("machine") is not None:
        try:
            own = load_machine(path.parent / Path(run["machine"]).expanduser())
        except ConfigError as exc:
            checker.add("run", "machine", "; ".join([str(exc), *exc.problems]))
            run.pop("machine")
    elif run.get("plant") is not None and run["plant"] not in PLANTS:
        checker.add(
            "run",
            "plant",
            f"unknown plant {run['plant']!r}; known: {', '.join(PLANTS)} (or give [run] machine, "
            "a folder with your FMU, DBC and mapping)",
        )
        run.pop("plant")
    protocol_source = str(own.protocol) if own is not None else run.get("plant")
    dt_s: float | None = 1.0 / run["rate_hz"] if "rate_hz" in run else None
    if dt_s is not None and "duration_s" in run:
        ticks = run["duration_s"] * run["rate_hz"]
        if abs(ticks - round(ticks)) > 1e-9 * max(1.0, ticks):
            checker.add(
                "run",
                "duration_s",
                f"{run['duration_s']!r} s is not a whole number of ticks at "
                f"{run['rate_hz']!r} Hz ({ticks:.6g} ticks)",
            )

    plant_parameters = _check_plant_parameters(
        checker, checker.table(data, "plant"), run.get("plant"), own
    )
    # the plant's own control program checks its [controller] and [trajectory] sections
    # (an unknown plant is already a problem; its sections are checked as the default
    # plant's, so that a file's other mistakes are still all reported at once)
    controller = trajectory = None
    plant = run.get("plant", RunSpec.plant)
    if plant is not None:
        try:
            module = plant_module(plant, run.get("app"), path.parent)
        except ConfigError as exc:
            checker.add("run", "app" if run.get("app") else "plant", str(exc))
            module = plant_module(RunSpec.plant)
        controller = module.parse_controller(checker, checker.table(data, "controller"), dt_s)
        if "trajectory" in data:
            trajectory = module.parse_trajectory(checker, checker.table(data, "trajectory"), dt_s)
        else:
            checker.add("trajectory", None, "missing: every scenario needs a nominal trajectory")
        check_reference = getattr(module, "check_reference", None)
        if trajectory is not None and check_reference is not None and dt_s is not None:
            _check_reference(checker, check_reference, trajectory, protocol_source, dt_s, run)
        known = getattr(module, "PRESETS", {})
        for name in top.get("presets", ()):
            if name not in known:
                checker.add(
                    None,
                    "presets",
                    f"{name!r} is not a preset of plant {plant!r} (its presets: "
                    f"{', '.join(known) or 'none'})",
                )
    faults = _check_faults(
        checker, checker.table(data, "faults"), protocol_source, run.get("duration_s")
    )
    bridge = checker.keys(checker.table(data, "bridge"), "bridge", _BRIDGE_KEYS)
    security = _check_security(
        checker, checker.table(data, "security"), path.parent, run.get("plant")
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

    if checker.problems:
        n = len(checker.problems)
        problems = [text for _, text in sorted(checker.problems, key=lambda p: p[0])]
        raise ConfigError(f"{path}: {n} problem{'s' if n > 1 else ''}", problems)
    assert dt_s is not None
    assert trajectory is not None
    assert controller is not None
    return Scenario(
        name=top["name"] if top["name"] is not None else path.stem,
        description=top["description"],
        presets=tuple(top["presets"]),
        path=path,
        source_text=text,
        run=RunSpec(
            plant=run["plant"],
            duration_s=run["duration_s"],
            rate_hz=run["rate_hz"],
            mode=RunMode(run["mode"]),
            app=run["app"],
            machine=None if own is None else own.folder,
        ),
        plant_parameters=MappingProxyType(dict(plant_parameters)),
        controller=controller,
        trajectory=trajectory,
        faults=FaultSpec(**faults),
        bridge=BridgeSpec(**bridge),
        security=security,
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
    return _parse(path, text, app, machine)


def scenario_from_text(
    text: str,
    path: Path,
    app: str | None = None,
    machine: str | Path | None = None,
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
    app, machine : optional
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
    return _parse(Path(path), text, app, machine)


def with_overrides(
    scenario: Scenario,
    mode: str | None = None,
    duration_s: float | None = None,
    rate_hz: float | None = None,
) -> Scenario:
    """The scenario with its ``[run]`` mode, duration or rate replaced (command-line flags).

    A new rate also becomes the period of the control laws.

    Raises
    ------
    ConfigError
        If the rate is not positive, or the duration is not positive or not a
        whole number of ticks.
    """
    run = scenario.run
    controller = scenario.controller
    if rate_hz is not None:
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ConfigError(f"--rate {rate_hz}: must be a positive number of Hz")
        run = dataclasses.replace(run, rate_hz=float(rate_hz))
        controller = scenario.program.with_period(controller, 1.0 / rate_hz)
    if mode is not None:
        run = dataclasses.replace(run, mode=RunMode(mode))
    if duration_s is not None:
        ticks = duration_s * run.rate_hz
        if not (duration_s > 0 and math.isfinite(duration_s)) or abs(ticks - round(ticks)) > 1e-6:
            raise ConfigError(
                f"--duration {duration_s}: must be a positive whole number of ticks "
                f"of 1/{run.rate_hz:g} s"
            )
        run = dataclasses.replace(run, duration_s=float(duration_s))
    return dataclasses.replace(scenario, run=run, controller=controller)


def with_faults(scenario: Scenario, lines: list[str] | tuple[str, ...]) -> Scenario:
    """The scenario with ``[faults]`` keys added from the command line (``--fault``).

    Each line is one key of a ``[faults]`` section in TOML, e.g.
    ``'rogue = [{ kind = "flood", start_s = 1.0, stop_s = 1.2 }]'`` or
    ``'bridge_rx = { drop_p = 0.1 }'``, checked like the scenario file's own keys.
    Rules and rogue entries are appended to the scenario's; ``kill_controller_at_s``
    replaces it.

    Raises
    ------
    ConfigError
        Every problem, as ``--fault N: [faults] key: what is wrong`` (N counts the
        lines from 1).
    """
    merged = scenario.faults
    problems: list[str] = []
    for number, line in enumerate(lines, start=1):
        checker = Checker(Path(f"--fault {number}"), f"[faults]\n{line}")
        try:
            raw = tomllib.loads(line)
        except tomllib.TOMLDecodeError as exc:
            message = TOML_ERROR_RE.sub("", str(exc)).strip()
            problems.append(f"--fault {number}: {line!r} is not a TOML key = value: {message}")
            continue
        faults = _check_faults(checker, raw, scenario.protocol_source, scenario.run.duration_s)
        # "--fault 1:2: [faults] ..." -> "--fault 1: [faults] ...": the line is the flag
        problems += [re.sub(r"^(--fault \d+):\d+:", r"\1:", t) for _, t in checker.problems]
        kill_s = merged.kill_controller_at_s
        if "kill_controller_at_s" in raw:
            kill_s = faults.get("kill_controller_at_s", kill_s)
        merged = FaultSpec(
            kill_controller_at_s=kill_s,
            bridge_rx=merged.bridge_rx + faults["bridge_rx"],
            controller_rx=merged.controller_rx + faults["controller_rx"],
            rogue=merged.rogue + faults["rogue"],
        )
    if problems:
        n = len(problems)
        raise ConfigError(f"--fault: {n} problem{'s' if n > 1 else ''}", problems)
    return dataclasses.replace(scenario, faults=merged, fault_args=(*scenario.fault_args, *lines))


def add_scenario_arguments(
    parser: argparse.ArgumentParser, scenario_help: str = "scenario name or TOML file"
) -> None:
    """The node CLIs' scenario flags: ``--scenario``, ``--trace``, ``--duration``,
    ``--rate``, ``--app`` and the repeatable ``--fault``; :func:`scenario_from_args` reads
    them."""
    parser.add_argument("--scenario", default=DEFAULT_SCENARIO, help=scenario_help)
    parser.add_argument("--trace", type=Path, help="write this node's MCAP trace here")
    parser.add_argument("--duration", type=float, help="override the scenario's duration, s")
    parser.add_argument("--rate", type=float, help="override the scenario's rate, Hz")
    parser.add_argument(
        "--app",
        metavar="MODULE[:ATTR]",
        help="your own control program instead of the plant's (a module, or an object or "
        "class in it, with controller.app.ControlPlant's functions; a MODULE.py next to the "
        "scenario is found there)",
    )
    parser.add_argument(
        "--machine",
        metavar="DIR",
        type=Path,
        help="your own machine instead of the plant's: a folder with its FMU (any FMI 2.0 "
        "co-simulation FMU), its DBC and mapping.toml",
    )
    parser.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="TOML",
        help="a [faults] key in TOML, added to the scenario's (repeatable), e.g. "
        "'rogue = [{ kind = \"masquerade\", start_s = 1.0, stop_s = 1.5 }]'",
    )


def scenario_from_args(args: argparse.Namespace, mode: str | None = None) -> Scenario:
    """The scenario the flags of :func:`add_scenario_arguments` designate, overrides applied."""
    scenario = load_scenario(
        args.scenario, getattr(args, "app", None), getattr(args, "machine", None)
    )
    scenario = with_overrides(scenario, mode, args.duration, args.rate)
    return with_faults(scenario, args.fault)
