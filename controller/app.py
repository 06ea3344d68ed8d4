"""What the controller node needs from a machine's control program.

The node (:mod:`controller.node`) does the CAN side for every machine: it
collects one cycle's sensor messages, checks them (E2E, source address,
validity flags), answers with one command echoing the cycle, falls to neutral
on missing or invalid data and reports its state. A :class:`ControlApp` is the
machine-specific rest: which messages it reads and writes, and one pure
``step`` from a complete, valid sensor set to the command's signal values.

Each plant's app lives in ``controller/<plant>.py`` with a ``make_app(scenario)``
factory; :func:`make_app` picks it by the scenario's plant.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from can_bridge.scenario import Scenario

#: Plant name -> module holding its ``make_app(scenario)`` (imported when used).
APPS: dict[str, str] = {
    "stick_cylinder": "controller.stick_cylinder",
    "two_link_arm": "controller.two_link_arm",
}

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


def make_app(scenario: Scenario) -> ControlApp:
    """The control program for the scenario's plant, built from the scenario."""
    module = importlib.import_module(APPS[scenario.run.plant])
    return module.make_app(scenario)


def sensor_messages(plant: str) -> tuple[str, ...]:
    """The sensor messages of a plant's control program."""
    return tuple(importlib.import_module(APPS[plant]).SENSOR_MESSAGES)
