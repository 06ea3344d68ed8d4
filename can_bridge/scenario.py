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
    [bridge]
    command_timeout_s = 0.05         # commands missing this long -> valve neutral

The receive-path fault rules of ``[faults] bridge_rx`` and ``controller_rx``
(keys, defaults, what each fault does) are documented in :mod:`can_bridge.faults`;
each rule is checked here like any other key: ``drop_p`` etc. in 0..1,
``burst_every > burst_n``, ``start_s < stop_s`` and before the end of the run,
``ids`` DBC message names of the plant's protocol or 29-bit identifiers.
"""

from __future__ import annotations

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
from can_bridge.faults import RxFaults
from controller.laws import ControlMode, ImpedanceParams, PositionLoopParams
from controller.trajectory import (
    KINDS,
    Trajectory,
    TrajectorySpec,
    make_trajectory,
    trajectory_problems,
)
from hilcan.errors import BuildError, ConfigError
from plant_fmu import PLANTS, load_plant

__all__ = [
    "DEFAULT_SCENARIO",
    "SCENARIO_DIR",
    "BridgeSpec",
    "ControllerSpec",
    "FaultSpec",
    "RunMode",
    "RunSpec",
    "Scenario",
    "list_scenarios",
    "load_scenario",
    "scenario_path",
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
    """

    plant: str = "stick_cylinder"
    duration_s: float = 10.0
    rate_hz: float = 300.0
    mode: RunMode = RunMode.LOCKSTEP

    @property
    def dt_s(self) -> float:
        """Tick period ``1 / rate_hz``, s."""
        return 1.0 / self.rate_hz

    @property
    def n_ticks(self) -> int:
        """Number of ticks of the run; the last tick is ``n_ticks`` (``t = duration_s``)."""
        return round(self.duration_s * self.rate_hz)


@dataclass(frozen=True)
class ControllerSpec:
    """``[controller]``: the law and its parameters (``dt_s`` of both is ``1 / rate_hz``).

    Attributes
    ----------
    mode : ControlMode
        ``POSITION`` (``l_d = l₀``) or ``IMPEDANCE`` (eq 38).
    impedance : ImpedanceParams
        ``M_D``, ``B_D``, ``K_D`` (eq 39–41) and ``τ`` of ``P̂⁻¹`` (eq 36).
    position : PositionLoopParams
        Gains, deadband compensation and saturation of the position loop (eq 33–34).
    """

    mode: ControlMode = ControlMode.IMPEDANCE
    impedance: ImpedanceParams = field(default_factory=ImpedanceParams)
    position: PositionLoopParams = field(default_factory=PositionLoopParams)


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
    """

    kill_controller_at_s: float | None = None
    bridge_rx: tuple[RxFaults, ...] = ()
    controller_rx: tuple[RxFaults, ...] = ()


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
    controller : ControllerSpec
        Control law and parameters.
    trajectory : TrajectorySpec
        Nominal extension ``l₀(t)``.
    faults : FaultSpec
        Faults to inject.
    bridge : BridgeSpec
        Bridge settings.
    """

    name: str
    description: str
    path: Path
    source_text: str = field(repr=False)
    run: RunSpec
    plant_parameters: Mapping[str, float | int | bool]
    controller: ControllerSpec
    trajectory: TrajectorySpec
    faults: FaultSpec
    bridge: BridgeSpec

    @property
    def dt_s(self) -> float:
        """Tick period, s."""
        return self.run.dt_s

    @property
    def n_ticks(self) -> int:
        """Number of ticks of the run."""
        return self.run.n_ticks

    def make_trajectory(self) -> Trajectory:
        """The nominal trajectory at this scenario's tick period and duration.

        Returns
        -------
        Trajectory
            ``l₀`` by tick, m.
        """
        return make_trajectory(self.trajectory, self.dt_s, self.n_ticks)

    def to_dict(self) -> dict[str, Any]:
        """Everything the scenario sets, defaults included, as JSON-ready data.

        Returns
        -------
        dict
            ``name``, ``description``, ``path`` and one entry per section
            (``run`` also gives ``dt_s`` and ``n_ticks``); enums as their values.
        """
        impedance = dataclasses.asdict(self.controller.impedance)
        position = dataclasses.asdict(self.controller.position)
        impedance.pop("dt_s")
        position.pop("dt_s")
        return {
            "name": self.name,
            "description": self.description,
            "path": str(self.path),
            "run": {
                "plant": self.run.plant,
                "duration_s": self.run.duration_s,
                "rate_hz": self.run.rate_hz,
                "mode": self.run.mode.value,
                "dt_s": self.dt_s,
                "n_ticks": self.n_ticks,
            },
            "plant": dict(self.plant_parameters),
            "controller": {"mode": self.controller.mode.value, **impedance, **position},
            "trajectory": {"kind": self.trajectory.kind, **dataclasses.asdict(self.trajectory)},
            "faults": dataclasses.asdict(self.faults),
            "bridge": dataclasses.asdict(self.bridge),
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


# --------------------------------------------------------------------------- line numbers

_BARE_OR_QUOTED = r"""(?:[A-Za-z0-9_-]+|"[^"]*"|'[^']*')"""
_DOTTED = rf"{_BARE_OR_QUOTED}(?:\s*\.\s*{_BARE_OR_QUOTED})*"
_HEADER_RE = re.compile(rf"^\s*\[\[?\s*({_DOTTED})\s*\]")
_KEY_RE = re.compile(rf"^\s*({_DOTTED})\s*=")
_PART_RE = re.compile(_BARE_OR_QUOTED)
_TOML_ERROR_RE = re.compile(r"\(at line (\d+), column (\d+)\)")


def _key_parts(dotted: str) -> tuple[str, ...]:
    return tuple(p.strip("\"'") for p in _PART_RE.findall(dotted))


class _Lines:
    """Line of each table header and key in a TOML text (tomllib gives no positions)."""

    def __init__(self, text: str) -> None:
        self._lines: dict[tuple[str, ...], int] = {}
        table: tuple[str, ...] = ()
        in_multiline: str | None = None
        for number, line in enumerate(text.splitlines(), start=1):
            if in_multiline is None:
                header = _HEADER_RE.match(line)
                key = None if header else _KEY_RE.match(line)
                if header:
                    table = _key_parts(header.group(1))
                    self._lines.setdefault(table, number)
                elif key:
                    self._lines.setdefault((*table, *_key_parts(key.group(1))), number)
            for quote in ('"""', "'''"):
                if in_multiline in (None, quote) and line.count(quote) % 2 == 1:
                    in_multiline = quote if in_multiline is None else None
        self.last: int = max(1, len(text.splitlines()))

    def of(self, *path: str) -> int:
        """Line of ``path`` (section, key), else of its section, else 1."""
        for n in range(len(path), 0, -1):
            if path[:n] in self._lines:
                return self._lines[path[:n]]
        return 1


# --------------------------------------------------------------------------- checking


_TOML_TYPE = {
    str: "a string",
    int: "an integer",
    float: "a float",
    bool: "a boolean",
    list: "an array",
    dict: "a table",
}


def _toml_type(value: object) -> str:
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return "an array"
    return _TOML_TYPE.get(type(value), type(value).__name__)


def _type_problem(value: object, want: type) -> str | None:
    """Why ``value`` (from tomllib) is not a ``want`` (float accepts integers), or None."""
    if want is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            return f"must be a number, got {_toml_type(value)} {value!r}"
        if not math.isfinite(value):
            return f"must be finite, got {value!r}"
        return None
    if want is int and isinstance(value, bool):
        return f"must be an integer, got a boolean {value!r}"
    if not isinstance(value, want):
        return f"must be {_TOML_TYPE[want]}, got {_toml_type(value)} {value!r}"
    return None


Check = Callable[[Any], str | None]


def _gt0(v: float) -> str | None:
    return None if v > 0.0 else f"must be > 0, got {v!r}"


def _ge0(v: float) -> str | None:
    return None if v >= 0.0 else f"must be >= 0, got {v!r}"


def _le0(v: float) -> str | None:
    return None if v <= 0.0 else f"must be <= 0, got {v!r}"


def _probability(v: float) -> str | None:
    return None if 0.0 <= v <= 1.0 else f"must be a probability in 0..1, got {v!r}"


def _one_of(*choices: str) -> Check:
    def check(v: str) -> str | None:
        return None if v in choices else f"must be one of {', '.join(choices)}; got {v!r}"

    return check


@dataclass(frozen=True)
class _Key:
    """One key of a section: its type, default (``_REQUIRED`` if none) and range check."""

    type: type
    default: Any
    check: Check | None = None


_REQUIRED = object()

_RUN_KEYS: dict[str, _Key] = {
    "plant": _Key(
        str,
        RunSpec.plant,
        lambda v: None if v in PLANTS else f"unknown plant {v!r}; known: {', '.join(PLANTS)}",
    ),
    "duration_s": _Key(float, RunSpec.duration_s, _gt0),
    "rate_hz": _Key(float, RunSpec.rate_hz, _gt0),
    "mode": _Key(str, RunSpec.mode.value, _one_of(*(m.value for m in RunMode))),
}

_IMPEDANCE_DEFAULTS = ImpedanceParams()
_POSITION_DEFAULTS = PositionLoopParams()
_IMPEDANCE_KEYS: dict[str, _Key] = {
    "m_d_kg": _Key(float, _IMPEDANCE_DEFAULTS.m_d_kg, _gt0),
    "b_d_n_s_per_m": _Key(float, _IMPEDANCE_DEFAULTS.b_d_n_s_per_m, _ge0),
    "k_d_n_per_m": _Key(float, _IMPEDANCE_DEFAULTS.k_d_n_per_m, _gt0),
    "tau_s": _Key(float, _IMPEDANCE_DEFAULTS.tau_s, _ge0),
}
_POSITION_KEYS: dict[str, _Key] = {
    "kp_v_per_m": _Key(float, _POSITION_DEFAULTS.kp_v_per_m, _ge0),
    "kv_v_s_per_m": _Key(float, _POSITION_DEFAULTS.kv_v_s_per_m, _ge0),
    "us_extend_v": _Key(float, _POSITION_DEFAULTS.us_extend_v, _ge0),
    "us_retract_v": _Key(float, _POSITION_DEFAULTS.us_retract_v, _le0),
    "u_limit_v": _Key(float, _POSITION_DEFAULTS.u_limit_v, _gt0),
}
_CONTROLLER_KEYS: dict[str, _Key] = {
    "mode": _Key(
        str,
        ControllerSpec.mode.value,
        _one_of(ControlMode.POSITION.value, ControlMode.IMPEDANCE.value),
    ),
    **_IMPEDANCE_KEYS,
    **_POSITION_KEYS,
}
_RX_RULES = ("bridge_rx", "controller_rx")
_FAULT_KEYS: dict[str, _Key] = {
    "kill_controller_at_s": _Key(float, None, _ge0),
    **{name: _Key(dict, ()) for name in _RX_RULES},  # checked by _check_rx_rules
}
_RX_DEFAULTS = RxFaults()
_RX_KEYS: dict[str, _Key] = {
    "drop_p": _Key(float, _RX_DEFAULTS.drop_p, _probability),
    "burst_n": _Key(int, _RX_DEFAULTS.burst_n, _ge0),
    "burst_every": _Key(int, _RX_DEFAULTS.burst_every, _ge0),
    "delay_s": _Key(float, _RX_DEFAULTS.delay_s, _ge0),
    "duplicate_p": _Key(float, _RX_DEFAULTS.duplicate_p, _probability),
    "reorder_p": _Key(float, _RX_DEFAULTS.reorder_p, _probability),
    "bitflip_p": _Key(float, _RX_DEFAULTS.bitflip_p, _probability),
    "bitflip_bits": _Key(int, _RX_DEFAULTS.bitflip_bits, _gt0),
    "ids": _Key(list, _RX_DEFAULTS.ids),
    "start_s": _Key(float, _RX_DEFAULTS.start_s, _ge0),
    "stop_s": _Key(float, _RX_DEFAULTS.stop_s, _ge0),
    "seed": _Key(int, _RX_DEFAULTS.seed),
}
_MAX_EXTENDED_ID = 0x1FFFFFFF
_BRIDGE_KEYS: dict[str, _Key] = {
    "command_timeout_s": _Key(float, BridgeSpec.command_timeout_s, _gt0)
}
_TOP_KEYS: dict[str, _Key] = {"name": _Key(str, None), "description": _Key(str, "")}
_SECTIONS = ("run", "plant", "controller", "trajectory", "faults", "bridge")


class _Checker:
    """Collects the problems of one scenario file, each with its line."""

    def __init__(self, path: Path, text: str) -> None:
        self.path = path
        self.lines = _Lines(text)
        self.problems: list[tuple[int, str]] = []  # (line, problem)

    def add(self, section: str | None, key: str | None, what: str, line: int | None = None) -> None:
        # a key may be a dotted path into a sub-table, e.g. "bridge_rx[1].drop_p"
        parts = () if key is None else tuple(re.sub(r"\[\d+\]", "", key).split("."))
        where = self.lines.of(*(p for p in (section, *parts) if p is not None))
        if section is None:
            label = key or ""
        else:
            label = f"[{section}]" if key is None else f"[{section}] {key}"
        self.problems.append((line or where, f"{self.path}:{line or where}: {label}: {what}"))

    def table(self, data: dict[str, Any], section: str | None) -> dict[str, Any]:
        """``data[section]`` if it is a table (or absent: empty); a problem otherwise."""
        if section is None:
            return data
        raw = data.get(section, {})
        if not isinstance(raw, dict):
            self.add(None, section, f"must be a table [{section}], got {_toml_type(raw)}")
            return {}
        return raw

    def keys(
        self,
        raw: dict[str, Any],
        section: str | None,
        schema: Mapping[str, _Key],
        ignore: tuple[str, ...] = (),
        what: str = "",
        prefix: str = "",
    ) -> dict[str, Any]:
        """Check ``raw`` against ``schema``; return the valid values, defaults filled in.

        A key with a problem is left out of the result, so that cross-checks
        that need it can see that it is not available.
        """
        out: dict[str, Any] = {}
        for key, value in raw.items():
            if key in ignore:
                continue
            spec = schema.get(key)
            if spec is None:
                close = difflib.get_close_matches(key, list(schema), n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                known = ", ".join(schema) or "none"
                self.add(section, prefix + key, f"unknown key{what} (known: {known}){hint}")
                continue
            problem = _type_problem(value, spec.type)
            if problem is None and spec.check is not None:
                problem = spec.check(value)
            if problem is not None:
                self.add(section, prefix + key, problem)
                continue
            out[key] = float(value) if spec.type is float else value
        for key, spec in schema.items():
            if key in out or key in raw:
                continue
            if spec.default is _REQUIRED:
                self.add(section, prefix + key, f"missing{what}: this key is required")
            else:
                out[key] = spec.default
        return out


def _check_plant_parameters(
    checker: _Checker, raw: dict[str, Any], plant_name: str | None
) -> dict[str, float | int | bool]:
    """``[plant]``: each key must be a parameter of the plant, of its type, within min/max."""
    if plant_name is None:  # the plant itself is wrong: that problem is already listed
        return {}
    try:
        plant = load_plant(plant_name)
    except BuildError as exc:
        checker.add("run", "plant", f"cannot read the plant declaration: {exc}")
        return {}
    declared = {v.name: v for v in plant.variables}
    parameters = [v.name for v in plant.variables if v.causality == "parameter"]
    where = f"plant_fmu/{plant_name}/plant.toml"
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
        want = {"Real": float, "Integer": int, "Boolean": bool}[var.type]
        problem = _type_problem(value, want)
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


def _check_trajectory(
    checker: _Checker, raw: dict[str, Any] | None, dt_s: float | None
) -> TrajectorySpec | None:
    """``[trajectory]``: ``kind`` selects the spec class; its fields are the keys."""
    if raw is None:
        checker.add("trajectory", None, "missing: every scenario needs a nominal trajectory")
        return None
    kind = raw.get("kind")
    if kind is None:
        checker.add("trajectory", "kind", f"missing: must be one of {', '.join(KINDS)}")
        return None
    problem = _type_problem(kind, str) or _one_of(*KINDS)(kind)
    if problem is not None:
        checker.add("trajectory", "kind", problem)
        return None
    cls = KINDS[kind]
    schema = {
        f.name: _Key(
            {"float": float, "int": int}[str(f.type)],
            _REQUIRED if f.default is dataclasses.MISSING else f.default,
        )
        for f in dataclasses.fields(cls)
    }
    values = checker.keys(raw, "trajectory", schema, ignore=("kind",), what=f" for kind {kind!r}")
    if set(values) != set(schema):
        return None
    spec = cls(**values)
    for key, what in trajectory_problems(spec, dt_s if dt_s is not None else math.inf):
        checker.add("trajectory", key, what)
    return spec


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


def _check_rx_rules(
    checker: _Checker,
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
        checker.add("faults", name, f"must be a table or an array of tables, got {_toml_type(raw)}")
        return ()
    rules: list[RxFaults] = []
    for table, label in zip(tables, labels, strict=True):
        if not isinstance(table, dict):
            checker.add("faults", label, f"must be a table, got {_toml_type(table)}")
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
                        f"must hold message names or integer IDs, got {_toml_type(item)} {item!r}",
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
        if len(checker.problems) == before:
            rules.append(RxFaults(**values))
    return tuple(rules)


def _parse(path: Path, text: str) -> Scenario:
    checker = _Checker(path, text)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        found = _TOML_ERROR_RE.search(str(exc))
        line = int(found.group(1)) if found else checker.lines.last
        message = _TOML_ERROR_RE.sub("", str(exc)).strip()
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
        checker, checker.table(data, "plant"), run.get("plant")
    )
    controller = checker.keys(checker.table(data, "controller"), "controller", _CONTROLLER_KEYS)
    trajectory = _check_trajectory(
        checker, checker.table(data, "trajectory") if "trajectory" in data else None, dt_s
    )
    raw_faults = checker.table(data, "faults")
    faults = checker.keys(raw_faults, "faults", _FAULT_KEYS, ignore=_RX_RULES)
    for name in _RX_RULES:
        faults[name] = _check_rx_rules(
            checker, name, raw_faults.get(name, []), run.get("plant"), run.get("duration_s")
        )
    bridge = checker.keys(checker.table(data, "bridge"), "bridge", _BRIDGE_KEYS)

    kill_s = faults.get("kill_controller_at_s")
    if kill_s is not None and "duration_s" in run and kill_s >= run["duration_s"]:
        checker.add(
            "faults",
            "kill_controller_at_s",
            f"{kill_s!r} s is not before the end of the run ({run['duration_s']!r} s)",
        )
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
    return Scenario(
        name=top["name"] if top["name"] is not None else path.stem,
        description=top["description"],
        path=path,
        source_text=text,
        run=RunSpec(
            plant=run["plant"],
            duration_s=run["duration_s"],
            rate_hz=run["rate_hz"],
            mode=RunMode(run["mode"]),
        ),
        plant_parameters=MappingProxyType(dict(plant_parameters)),
        controller=ControllerSpec(
            mode=ControlMode(controller["mode"]),
            impedance=ImpedanceParams(**{k: controller[k] for k in _IMPEDANCE_KEYS}, dt_s=dt_s),
            position=PositionLoopParams(**{k: controller[k] for k in _POSITION_KEYS}, dt_s=dt_s),
        ),
        trajectory=trajectory,
        faults=FaultSpec(**faults),
        bridge=BridgeSpec(**bridge),
    )


def load_scenario(path_or_name: str | Path = DEFAULT_SCENARIO) -> Scenario:
    """Read and check a scenario; every problem of the file is reported at once.

    Parameters
    ----------
    path_or_name : str or Path, optional
        A file, or the name of a shipped scenario (see :func:`scenario_path`);
        :data:`DEFAULT_SCENARIO` by default.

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
    return _parse(path, text)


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
        controller = dataclasses.replace(
            controller,
            impedance=dataclasses.replace(controller.impedance, dt_s=1.0 / rate_hz),
            position=dataclasses.replace(controller.position, dt_s=1.0 / rate_hz),
        )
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
