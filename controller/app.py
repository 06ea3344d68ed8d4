"""What the controller node needs from a machine's control program.

The node (:mod:`controller.node`) does the CAN side for every machine: it
collects one cycle's sensor messages, checks them (E2E, source address,
validity flags), answers with one command echoing the cycle, falls to neutral
on missing or invalid data and reports its state. A :class:`ControlApp` is the
machine-specific rest: which messages it reads and writes, and one pure
``step`` from a complete, valid sensor set to the command's signal values.

Each plant's control program is a module ``controller/plants/<plant>.py``, found
by name (nothing lists them): :class:`ControlPlant` says what it provides — the
schema and checks of the scenario's ``[controller]`` and ``[trajectory]``
sections, the ``make_app(scenario)`` factory, the run's figures of merit and its
plot presets. :func:`plant_module` finds it by the scenario's plant.
"""

from __future__ import annotations

import importlib
import importlib.util
import pkgutil
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from hilcan.errors import ConfigError

if TYPE_CHECKING:
    from can_bridge.scenario import Scenario
    from can_bridge.sections import RunSection
    from can_bridge.tomlcheck import Checker
    from can_bridge.trace import TraceReader
    from controller.trajectory import Trajectory

#: The package holding one control-program module per plant.
PLANTS_PACKAGE = "controller.plants"
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")

#: Internals values: numbers, flags or short names, as recorded in the trace.
Internal = float | int | bool | str


@dataclass
class AppOutput:
    """The result of one control step.

    Attributes
    ----------
    command : dict of str to float, or None
        Command signal values by DBC signal name (``Mode`` and ``CycleEcho``
        are the node's); ``None`` asks for a neutral command.
    ok : bool
        ``False`` when the law could not act on the data (a fault).
    internals : dict
        Law internals for the trace's internals topic.
    """

    command: dict[str, float] | None
    ok: bool = True
    internals: dict[str, Internal] = field(default_factory=dict)


class ControlApp(Protocol):
    """A machine's control program as the controller node drives it.

    An app whose command does not fit one frame (six joint torques in classic 8-byte
    frames) may also have ``command_messages``, a tuple of message names: its command set.
    The node then sends every one of them each cycle, each with ``Mode`` and ``CycleEcho``
    and its share of the step's command signals (a signal belongs to the message that
    carries it); ``command_message`` is the set's first.
    """

    #: Sensor messages that make one cycle's complete set, all carrying the same ``Cycle``.
    sensor_messages: tuple[str, ...]
    #: The command message (with ``Mode``, ``CycleEcho`` and the app's signals).
    command_message: str
    #: The controller's own status message (``State``, ``FaultReason``, ``Mode``).
    status_message: str
    #: The actuator ECU's status message, decoded and recorded, not acted on.
    actuator_status_message: str

    @property
    def mode(self) -> str:
        """The ``Mode`` choice name the status message reports now."""
        ...

    def step(self, tick: int, sensors: Mapping[str, Mapping[str, float]]) -> AppOutput:
        """One control update at controller tick ``tick`` on a complete, valid set.

        ``sensors`` maps each of :attr:`sensor_messages` to its decoded signals.
        """
        ...


class ControlPlant(Protocol):
    """What a plant's module ``controller/plants/<plant>.py`` provides (module attributes).

    The scenario loader hands it its own sections to parse and check; every
    problem goes to the :class:`~can_bridge.tomlcheck.Checker` with its key, so a
    scenario's problems are all reported at once, before a bus opens.
    """

    #: Sensor messages that make one cycle's complete set.
    SENSOR_MESSAGES: tuple[str, ...]
    #: Plot presets: name -> list of panels (see :mod:`can_bridge.trace.plots`).
    PRESETS: Mapping[str, Any]

    def parse_controller(self, checker: Checker, raw: dict[str, Any], dt_s: float | None) -> Any:
        """``[controller]`` checked into the app's configuration, or None on a problem."""
        ...

    def parse_trajectory(self, checker: Checker, raw: dict[str, Any], dt_s: float | None) -> Any:
        """``[trajectory]`` checked into a trajectory spec, or None on a problem."""
        ...

    def with_period(self, controller: Any, dt_s: float) -> Any:
        """The configuration at another control period (``--rate``)."""
        ...

    def controller_to_dict(self, controller: Any) -> dict[str, Any]:
        """The configuration as JSON-ready data (for the trace's metadata)."""
        ...

    def make_trajectory(self, spec: Any, dt_s: float, n_ticks: int) -> Trajectory:
        """The nominal trajectory of ``spec`` on the tick grid."""
        ...

    def make_app(self, scenario: Scenario) -> ControlApp:
        """The control program, built from the scenario's own sections only."""
        ...

    def default_presets(self, scenario_name: str) -> tuple[str, ...]:
        """The plot presets that show what a scenario of this name is about."""
        ...

    def run_metrics(self, reader: TraceReader) -> dict[str, object]:
        """The figures of merit of a recorded run, for its summary."""
        ...


class ControlProgram:
    """A base for a user's own control program (``[run] app = "my_law:Program"``).

    It provides every :class:`ControlPlant` function but :meth:`make_app`, with what a
    program without a schema needs: ``[controller]`` and ``[trajectory]`` are handed over
    as plain tables (``scenario.controller``, ``scenario.trajectory``: dicts), no plot
    presets, no run figures. Override what your program checks or reports.
    """

    SENSOR_MESSAGES: tuple[str, ...] = ()
    PRESETS: Mapping[str, Any] = {}

    def parse_controller(self, checker: Checker, raw: dict[str, Any], dt_s: float | None) -> Any:
        """``[controller]`` as it is (a dict)."""
        return dict(raw)

    def parse_trajectory(self, checker: Checker, raw: dict[str, Any], dt_s: float | None) -> Any:
        """``[trajectory]`` as it is (a dict)."""
        return dict(raw)

    def with_period(self, controller: Any, dt_s: float) -> Any:
        """The configuration does not depend on the period."""
        return controller

    def controller_to_dict(self, controller: Any) -> dict[str, Any]:
        """The configuration as JSON-ready data."""
        return dict(controller) if isinstance(controller, Mapping) else {"value": str(controller)}

    def make_trajectory(self, spec: Any, dt_s: float, n_ticks: int) -> Any:
        """No trajectory object: the app reads ``scenario.trajectory`` itself."""
        return None

    def make_app(self, scenario: Scenario) -> ControlApp:
        """The control program's app; a subclass must say."""
        raise NotImplementedError(f"{type(self).__name__}.make_app")

    def default_presets(self, scenario_name: str) -> tuple[str, ...]:
        """None."""
        return ()

    def run_metrics(self, reader: TraceReader) -> dict[str, object]:
        """None."""
        return {}


#: What a control program must provide (the rest :class:`ControlProgram` can give).
_REQUIRED_FUNCTIONS = (
    "parse_controller",
    "parse_trajectory",
    "with_period",
    "controller_to_dict",
    "make_trajectory",
    "make_app",
)


def load_program(spec: str, folder: Path | None = None) -> Any:
    """A user's control program named ``module`` or ``module:attribute``.

    ``module`` is a file ``<folder>/<module>.py`` (next to the scenario) or
    ``./<module>.py`` when there is one, else an importable module; ``attribute`` names an
    object or a class (instantiated) with the functions of :class:`ControlPlant` (subclass
    :class:`ControlProgram` to get the defaults). Without ``attribute`` the module itself
    is the program.

    Raises
    ------
    ConfigError
        The module cannot be imported, has no such attribute, or lacks a function.
    """
    module_name, _, attribute = spec.partition(":")
    if not module_name or not all(part.isidentifier() for part in module_name.split(".")):
        raise ConfigError(f"app {spec!r}: must be 'module' or 'module:attribute'")
    files = [d / f"{module_name.replace('.', '/')}.py" for d in (folder, Path.cwd()) if d]
    local = next((f for f in files if f.is_file()), None)
    try:
        if local is not None:
            name = f"hilcan_app_{abs(hash(str(local.resolve())))}_{module_name.replace('.', '_')}"
            module = sys.modules.get(name)
            if module is None:
                loader_spec = importlib.util.spec_from_file_location(name, local)
                assert loader_spec is not None
                assert loader_spec.loader is not None
                module = importlib.util.module_from_spec(loader_spec)
                sys.modules[name] = module
                loader_spec.loader.exec_module(module)
        else:
            module = importlib.import_module(module_name)
    except (ImportError, SyntaxError) as exc:
        where = f" (nor a file {' or '.join(map(str, files))})" if local is None else ""
        raise ConfigError(f"app {spec!r}: cannot import {module_name!r}{where}: {exc}") from exc
    program: Any = module
    if attribute:
        try:
            program = getattr(module, attribute)
        except AttributeError:
            raise ConfigError(f"app {spec!r}: {module_name} has no {attribute!r}") from None
        if isinstance(program, type):
            program = program()
    missing = [f for f in _REQUIRED_FUNCTIONS if not callable(getattr(program, f, None))]
    if missing:
        raise ConfigError(
            f"app {spec!r}: lacks {', '.join(missing)} (subclass controller.app.ControlProgram "
            "for the defaults)"
        )
    return program


def control_plants() -> list[str]:
    """Plants with a control program: the modules of ``controller/plants/``."""
    package = importlib.import_module(PLANTS_PACKAGE)
    return sorted(m.name for m in pkgutil.iter_modules(package.__path__) if not m.ispkg)


def plant_module(plant: str, app: str | None = None, folder: Path | None = None) -> Any:
    """The control program of ``plant``: the user's ``app`` if given (see
    :func:`load_program`; ``folder`` is the scenario's), else ``controller/plants/<plant>.py``.

    Raises
    ------
    ConfigError
        If there is none.
    """
    if app is not None:
        return load_program(app, folder)
    if not _NAME_RE.match(plant) or plant not in control_plants():
        raise ConfigError(
            f"plant {plant!r} has no control program (controller/plants/{plant}.py); "
            f"known: {', '.join(control_plants())}"
        )
    return importlib.import_module(f"{PLANTS_PACKAGE}.{plant}")


def read_program(
    checker: Checker, data: Mapping[str, Any], run: RunSection, presets: Any = ()
) -> tuple[Any, Any, Any]:
    """A scenario's ``[controller]`` and ``[trajectory]``, read by its control program.

    The program (:func:`plant_module` of ``[run]``'s plant and app) parses and checks its
    own sections, its reference against the machine's protocol when it can
    (``check_reference``), and the scenario's ``presets`` against its own. An unknown
    plant or app is already a problem; its sections are then checked as the default
    plant's, so that a file's other mistakes are still all reported at once.

    Parameters
    ----------
    checker : Checker
        Where every problem goes, with its line.
    data : mapping
        The scenario's TOML.
    run : RunSection
        Its ``[run]`` as read (:func:`can_bridge.sections.read_run`).
    presets : sequence of str
        The scenario's ``presets``.

    Returns
    -------
    tuple
        ``(program, controller, trajectory)``; controller and trajectory are None
        where they have a problem.
    """
    from can_bridge.sections import RunSpec

    values = run.values
    dt_s = run.dt_s
    plant = values.get("plant", RunSpec.plant)
    try:
        module = plant_module(plant, values.get("app"), checker.path.parent)
    except ConfigError as exc:
        checker.add("run", "app" if values.get("app") else "plant", str(exc))
        module = plant_module(RunSpec.plant)
    controller = module.parse_controller(checker, checker.table(data, "controller"), dt_s)
    trajectory = None
    if "trajectory" in data:
        trajectory = module.parse_trajectory(checker, checker.table(data, "trajectory"), dt_s)
    else:
        checker.add("trajectory", None, "missing: every scenario needs a nominal trajectory")
    check_reference = getattr(module, "check_reference", None)
    protocol_source = run.protocol_source
    if (
        trajectory is not None
        and check_reference is not None
        and dt_s is not None
        and protocol_source is not None
        and "duration_s" in values
    ):
        from can_bridge.protocol import load_protocol
        from hilcan.errors import HilcanError

        try:
            protocol = load_protocol(protocol_source)
        except HilcanError:
            protocol = None  # a broken protocol is reported where the run opens it
        if protocol is not None:
            check_reference(checker, trajectory, protocol, dt_s, round(values["duration_s"] / dt_s))
    known = getattr(module, "PRESETS", {})
    for name in presets:
        if name not in known:
            checker.add(
                None,
                "presets",
                f"{name!r} is not a preset of plant {plant!r} (its presets: "
                f"{', '.join(known) or 'none'})",
            )
    return module, controller, trajectory


def make_app(scenario: Scenario) -> ControlApp:
    """The control program for the scenario's plant, built from the scenario."""
    return scenario.program.make_app(scenario)


def sensor_messages(plant: str) -> tuple[str, ...]:
    """The sensor messages of a plant's control program."""
    return tuple(plant_module(plant).SENSOR_MESSAGES)
