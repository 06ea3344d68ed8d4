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
import pkgutil
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import ModuleType
from typing import TYPE_CHECKING, Any, Protocol

from hilcan.errors import ConfigError

if TYPE_CHECKING:
    from can_bridge.scenario import Scenario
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
    """A machine's control program as the controller node drives it."""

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


def control_plants() -> list[str]:
    """Plants with a control program: the modules of ``controller/plants/``."""
    package = importlib.import_module(PLANTS_PACKAGE)
    return sorted(m.name for m in pkgutil.iter_modules(package.__path__) if not m.ispkg)


def plant_module(plant: str) -> ModuleType:
    """The control-program module of ``plant`` (``controller/plants/<plant>.py``).

    Raises
    ------
    ConfigError
        If there is none.
    """
    if not _NAME_RE.match(plant) or plant not in control_plants():
        raise ConfigError(
            f"plant {plant!r} has no control program (controller/plants/{plant}.py); "
            f"known: {', '.join(control_plants())}"
        )
    return importlib.import_module(f"{PLANTS_PACKAGE}.{plant}")


def make_app(scenario: Scenario) -> ControlApp:
    """The control program for the scenario's plant, built from the scenario."""
    return plant_module(scenario.run.plant).make_app(scenario)


def sensor_messages(plant: str) -> tuple[str, ...]:
    """The sensor messages of a plant's control program."""
    return tuple(plant_module(plant).SENSOR_MESSAGES)
