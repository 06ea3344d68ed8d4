"""What every node reads of a scenario file: the file itself, its top keys and ``[run]``.

A scenario (:mod:`can_bridge.scenario` has its layout) is read by each node for its
own sections: the bridge its ``[plant]`` and ``[bridge]``, the controller its
``[controller]`` and ``[trajectory]`` (through the plant's control program), both
``[faults]`` (:mod:`can_bridge.faultspec`) and ``[security]``
(:mod:`can_bridge.protocol.secoc`). The composition root (:mod:`hilcan.scenario`)
reads them all at once. This module holds what they share: finding a scenario by
name, reading the TOML with every problem located (:func:`read_toml`,
:func:`check_top`, :func:`raise_problems`), the ``[run]`` section (:func:`read_run`)
and the command-line overrides (:func:`with_overrides`, :func:`with_faults`,
:func:`add_scenario_arguments`). It imports neither node.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import enum
import math
import tomllib
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar

import hilcan
from can_bridge.faultspec import FaultSpec, add_fault_lines
from can_bridge.machines import NAME_RE, Machine, load_machine, protocol_file, protocol_variants
from can_bridge.tomlcheck import TOML_ERROR_RE, Checker, Key, gt0, one_of
from hilcan.errors import ConfigError

__all__ = [
    "DEFAULT_SCENARIO",
    "RUN_KEYS",
    "SCENARIO_DIR",
    "SECTIONS",
    "TOP_KEYS",
    "RunMode",
    "RunSection",
    "RunSpec",
    "add_scenario_arguments",
    "check_top",
    "list_scenarios",
    "raise_problems",
    "read_run",
    "read_toml",
    "scenario_path",
    "with_faults",
    "with_overrides",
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
    protocol : str or None
        A protocol variant of the shipped plant (``"classic"``: its machine folder's
        ``<plant>_classic.dbc`` and ``mapping_classic.toml``), None for its own protocol.
    """

    plant: str = "stick_cylinder"
    duration_s: float = 10.0
    rate_hz: float = 300.0
    mode: RunMode = RunMode.LOCKSTEP
    app: str | None = None
    machine: Path | None = None
    protocol: str | None = None

    @property
    def dt_s(self) -> float:
        """Tick period ``1 / rate_hz``, s."""
        return 1.0 / self.rate_hz

    @property
    def n_ticks(self) -> int:
        """Number of ticks of the run; the last tick is ``n_ticks`` (``t = duration_s``)."""
        return round(self.duration_s * self.rate_hz)


class RunDerived:
    """What a reading of a scenario derives from its ``[run]``: a mixin of the bridge's
    :class:`~can_bridge.scenario.Scenario` and the controller's
    :class:`~controller.config.ControllerConfig`, each with a ``run`` field."""

    run: RunSpec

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
        """The user's own machine (``[run] machine``), or None for a shipped plant."""
        return None if self.run.machine is None else load_machine(self.run.machine)

    @property
    def protocol_source(self) -> str:
        """What :func:`~can_bridge.protocol.load_protocol` takes: the plant's name, its
        protocol variant's DBC (``[run] protocol``), or the machine folder's DBC."""
        machine = self.machine
        if machine is not None:
            return str(machine.protocol)
        if self.run.protocol is not None:
            return str(protocol_file(self.run.plant, variant=self.run.protocol))
        return self.run.plant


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


RUN_KEYS: dict[str, Key] = {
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
    "protocol": Key(str, None),
}

TOP_KEYS: dict[str, Key] = {
    "name": Key(str, None),
    "description": Key(str, ""),
    "presets": Key(list, ()),
}
SECTIONS = ("run", "plant", "controller", "trajectory", "faults", "bridge", "security", "bus")


def read_toml(path: Path, text: str) -> tuple[Checker, dict[str, Any]]:
    """The scenario's TOML and a :class:`~can_bridge.tomlcheck.Checker` for its problems.

    Raises
    ------
    ConfigError
        A TOML syntax error (it stops the reading, so it comes alone), with its line.
    """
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
    return checker, data


def check_top(checker: Checker, data: dict[str, Any]) -> dict[str, Any]:
    """Unknown sections and top-level keys are problems; returns the top-level keys
    (``name``, ``description``, ``presets``) with their defaults."""
    path = checker.path
    for key, value in data.items():
        if key not in SECTIONS and key not in TOP_KEYS:
            close = difflib.get_close_matches(key, [*SECTIONS, *TOP_KEYS], n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            label = f"[{key}]" if isinstance(value, dict) else key
            known = ", ".join([*TOP_KEYS, *(f"[{s}]" for s in SECTIONS)])
            line = checker.lines.of(key)
            checker.problems.append(
                (line, f"{path}:{line}: {label}: unknown section or key (known: {known}){hint}")
            )
    return checker.keys({k: v for k, v in data.items() if k in TOP_KEYS}, None, TOP_KEYS)


@dataclass
class RunSection:
    """``[run]`` as read, before the whole file is known to be right.

    Attributes
    ----------
    values : dict
        The keys that passed their checks (a key with a problem is missing).
    machine : Machine or None
        The user's machine folder (``[run] machine``), when it loads.
    dt_s : float or None
        The tick period, s (None when ``rate_hz`` is wrong).
    """

    values: dict[str, Any]
    machine: Machine | None
    dt_s: float | None

    @property
    def protocol_source(self) -> str | None:
        """What :func:`~can_bridge.protocol.load_protocol` takes: the machine's DBC or the
        plant's name (None when the plant is wrong)."""
        if self.machine is not None:
            return str(self.machine.protocol)
        plant, variant = self.values.get("plant"), self.values.get("protocol")
        if plant is not None and variant is not None:
            return str(protocol_file(plant, variant=variant))
        return plant

    def spec(self) -> RunSpec:
        """The checked section (call only once the file has no problems)."""
        run = self.values
        return RunSpec(
            plant=run["plant"],
            duration_s=run["duration_s"],
            rate_hz=run["rate_hz"],
            mode=RunMode(run["mode"]),
            app=run["app"],
            machine=None if self.machine is None else self.machine.folder,
            protocol=run["protocol"],
        )


def read_run(
    checker: Checker,
    data: dict[str, Any],
    app: str | None = None,
    machine: str | Path | None = None,
    known_plants: Collection[str] | None = None,
) -> RunSection:
    """``[run]``, with ``app`` and ``machine`` (command-line flags) replacing the file's.

    ``known_plants``: the plant must be one of these (unless a machine folder is given);
    ``None`` leaves that to the caller.
    """
    path = checker.path
    run = checker.keys(checker.table(data, "run"), "run", RUN_KEYS)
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
    elif (
        known_plants is not None
        and run.get("plant") is not None
        and run["plant"] not in known_plants
    ):
        checker.add(
            "run",
            "plant",
            f"unknown plant {run['plant']!r}; known: {', '.join(known_plants)} (or give [run] "
            "machine, a folder with your FMU, DBC and mapping)",
        )
        run.pop("plant")
    _check_variant(checker, run, own)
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
    return RunSection(run, own, dt_s)


def _check_variant(checker: Checker, run: dict[str, Any], machine: Machine | None) -> None:
    """``[run] protocol``: a protocol variant of the shipped plant (dropped on a problem)."""
    variant = run.get("protocol")
    if variant is None:
        return
    if machine is not None or run.get("machine") is not None:
        checker.add(
            "run",
            "protocol",
            "chooses a variant of a shipped plant's protocol; a machine folder has its own DBC",
        )
        run["protocol"] = None
        return
    plant = run.get("plant")
    if plant is None:  # the plant is wrong: already listed
        return
    known = protocol_variants(plant)
    if variant not in known:
        checker.add(
            "run",
            "protocol",
            f"plant {plant!r} has no protocol variant {variant!r} (its variants: "
            f"{', '.join(known) or 'none'}; a variant is <plant>_<variant>.dbc with "
            "mapping_<variant>.toml in its machine folder)",
        )
        run["protocol"] = None


def raise_problems(checker: Checker) -> None:
    """Raise every problem collected, in line order, as one ConfigError (if any)."""
    if checker.problems:
        n = len(checker.problems)
        problems = [text for _, text in sorted(checker.problems, key=lambda p: p[0])]
        raise ConfigError(f"{checker.path}: {n} problem{'s' if n > 1 else ''}", problems)


# --------------------------------------------------------------------------- overrides


class _Configured(Protocol):
    """What :func:`with_overrides` and :func:`with_faults` need of a scenario (or of a
    node's reading of one)."""

    @property
    def run(self) -> RunSpec: ...
    @property
    def controller(self) -> Any: ...
    @property
    def program(self) -> Any: ...
    @property
    def faults(self) -> FaultSpec: ...
    @property
    def fault_args(self) -> tuple[str, ...]: ...
    @property
    def protocol_source(self) -> str: ...


_S = TypeVar("_S", bound=_Configured)


def with_overrides(
    scenario: _S,
    mode: str | None = None,
    duration_s: float | None = None,
    rate_hz: float | None = None,
) -> _S:
    """The scenario with its ``[run]`` mode, duration or rate replaced (command-line flags).

    A new rate also becomes the period of the control laws (when the scenario has its
    control program).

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
        if scenario.program is not None:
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
    return dataclasses.replace(scenario, run=run, controller=controller)  # type: ignore[type-var]


def with_faults(scenario: _S, lines: list[str] | tuple[str, ...]) -> _S:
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
    merged = add_fault_lines(
        scenario.faults, lines, scenario.protocol_source, scenario.run.duration_s
    )
    return dataclasses.replace(  # type: ignore[type-var]
        scenario, faults=merged, fault_args=(*scenario.fault_args, *lines)
    )


def add_scenario_arguments(
    parser: argparse.ArgumentParser, scenario_help: str = "scenario name or TOML file"
) -> None:
    """The node CLIs' scenario flags: ``--scenario``, ``--trace``, ``--duration``,
    ``--rate``, ``--app``, ``--machine`` and the repeatable ``--fault``."""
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
