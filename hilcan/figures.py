"""The figure presets of every plant, and which ones a trace's scenario asks for.

Each plant's control program (``controller/plants/<plant>.py``) owns its presets
(``PRESETS``: name -> function drawing a matplotlib figure from a trace); a
scenario names the ones that show what it is about (``presets = [...]``), and its
trace carries that list in its ``scenario`` metadata. This module looks both up
for ``hilcan run --plot`` and ``hilcan trace plot``.
"""

from __future__ import annotations

import inspect
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from controller.app import control_plants, plant_module
from hilcan.errors import ConfigError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from can_bridge.trace import TraceReader

__all__ = ["all_presets", "draw", "plant_of", "presets_of", "program_of", "scenario_presets"]


def presets_of(plant: str) -> dict[str, Callable[[TraceReader], Figure]]:
    """The presets of one plant's shipped control program."""
    return dict(getattr(plant_module(plant), "PRESETS", {}))


def all_presets() -> dict[str, Callable[[TraceReader], Figure]]:
    """Every plant's presets by name (preset names are unique across plants)."""
    out: dict[str, Callable[[TraceReader], Figure]] = {}
    for plant in control_plants():
        out.update(presets_of(plant))
    return out


def plant_of(reader: TraceReader) -> str | None:
    """The plant a trace's run was of, from its ``scenario`` metadata (None if absent)."""
    plant = reader.metadata().get("scenario", {}).get("run.plant")
    return plant if plant in control_plants() else None


def program_of(reader: TraceReader) -> Any:
    """The control program a trace's run used (the plant's, or the user's ``[run] app`` found
    again next to the run's scenario file), or None if the trace does not say or it is gone."""
    meta = reader.metadata().get("scenario", {})
    try:
        app = json.loads(meta["run.app"]) if "run.app" in meta else None
    except ValueError:
        app = meta.get("run.app")
    plant = meta.get("run.plant")
    if plant is None:
        return None
    folder = Path(meta["path"]).parent if meta.get("path") else None
    try:
        return plant_module(plant, app if isinstance(app, str) else None, folder)
    except ConfigError:
        return None


def scenario_presets(reader: TraceReader) -> tuple[str, ...]:
    """The presets the trace's scenario names (empty if it names none)."""
    raw = reader.metadata().get("scenario", {}).get("presets")
    if raw is None:
        return ()
    try:
        names = json.loads(raw)
    except ValueError:
        return ()
    return tuple(str(n) for n in names) if isinstance(names, list) else ()


def draw(name: str, reader: TraceReader, others: Sequence[TraceReader] = ()) -> Figure:
    """Draw preset ``name`` from the trace, with ``others`` (more runs) on it when the
    preset compares runs (it takes an ``others`` argument).

    Raises
    ------
    ConfigError
        Unknown preset (the message lists the presets of the trace's plant, or all), or
        other runs given to a preset that draws one.
    """
    plant = plant_of(reader)
    program = program_of(reader)
    if program is not None and getattr(program, "PRESETS", None):
        known = dict(program.PRESETS)
    else:
        known = presets_of(plant) if plant is not None else all_presets()
    if name not in known:
        where = f" of plant {plant!r}" if plant is not None else ""
        raise ConfigError(f"unknown preset {name!r}; presets{where}: {', '.join(known)}")
    preset = known[name]
    if not others:
        return preset(reader)
    if "others" not in inspect.signature(preset).parameters:
        raise ConfigError(f"preset {name!r} draws one run; it takes no other runs (--with)")
    return preset(reader, others=others)
