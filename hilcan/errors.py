"""The one exception tree of hilcan.

Each class also subclasses the builtin a caller would catch without knowing
hilcan (python-can's ``CanError`` and python-control's ``ControlDimension``
do the same).
"""

from __future__ import annotations


class HilcanError(Exception):
    """Base of every error hilcan raises on purpose."""


class ConfigError(HilcanError, ValueError):
    """A configuration, scenario, mapping or DBC problem found before running.

    ``problems`` lists every problem found, each already naming its file,
    line or key, so that one run reports all of them at once.
    """

    def __init__(self, message: str, problems: list[str] | None = None) -> None:
        self.problems: list[str] = list(problems) if problems else [message]
        super().__init__(message if not problems else "\n".join([message, *self.problems]))


class BuildError(HilcanError, RuntimeError):
    """Building an FMU failed: no compiler, a failed compile, a bad declaration."""


class FmuError(HilcanError):
    """An FMI call failed; carries the FMI function name and the status it returned."""

    def __init__(self, message: str, function: str = "", status: int | None = None) -> None:
        self.function = function
        self.status = status
        super().__init__(message)


class ProtocolError(HilcanError, ValueError):
    """A CAN frame could not be decoded or failed an end-to-end check."""


class BusError(HilcanError, OSError):
    """A CAN bus could not be opened or used."""


class TraceError(HilcanError, ValueError):
    """An MCAP trace could not be written, read, recovered or merged; names the file."""
