"""Plots of hilcan traces as matplotlib figures: any signals, and the pieces presets use.

The presets that redraw a paper's figures belong to each plant's control program
(``PRESETS`` of ``controller/plants/<plant>.py``), built from :func:`new_figure` and
:func:`numeric`; a scenario names its own (``presets = [...]``). matplotlib is imported only
when a plot is made; figures are made without pyplot and render through Agg (PNG
files, no display needed).

Every line drawn is exactly a trace series (no resampling), so a test can compare a
figure's ``Line2D`` data with :meth:`TraceReader.series`.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hilcan.errors import HilcanError, TraceError

from .reader import TraceReader
from .writer import DECODED_PREFIX

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

# Units from field-name suffixes (hilcan's names carry their SI unit: l_m, force_n, p_A_Pa).
_UNIT_SUFFIXES: tuple[tuple[str, str], ...] = (
    ("_m_s", "m/s"),
    ("_m3_s", "m³/s"),
    ("_m3", "m³"),
    ("_Ns_m", "N·s/m"),
    ("_n_s_per_m", "N·s/m"),
    ("_N_m", "N/m"),
    ("_n_per_m", "N/m"),
    ("_Pa", "Pa"),
    ("_N", "N"),
    ("_n", "N"),
    ("_m", "m"),
    ("_s", "s"),
    ("_V", "V"),
    ("_v", "V"),
    ("_rad", "rad"),
    ("_kg", "kg"),
)


class PlotError(HilcanError, ValueError):
    """A plot cannot be made: unknown preset, bad signal spec, or matplotlib missing."""


@dataclass(frozen=True)
class Signal:
    """One ``TOPIC:FIELD`` of a trace, e.g. ``/plant/truth:extension_m``."""

    topic: str
    field: str

    @classmethod
    def parse(cls, spec: str) -> Signal:
        """Parse ``TOPIC:FIELD``.

        Raises
        ------
        PlotError
            No colon, or an empty topic or field.
        """
        topic, sep, field = spec.rpartition(":")
        if not sep or not topic or not field:
            raise PlotError(
                f"signal {spec!r}: write TOPIC:FIELD, e.g. /plant/truth:extension_m "
                "(`hilcan trace info RUN.mcap` lists topics and fields)"
            )
        return cls(topic, field)

    def __str__(self) -> str:
        return f"{self.topic}:{self.field}"


def unit_of(reader: TraceReader, signal: Signal) -> str:
    """The unit of a signal: from the attached DBC for decoded signals, else from the
    field name's suffix (``_m``, ``_N``, ``_Pa``, ...); empty when unknown."""
    if signal.topic.startswith(DECODED_PREFIX):
        unit = _dbc_units(reader).get((signal.topic[len(DECODED_PREFIX) :], signal.field))
        if unit is not None:
            return unit
    for suffix, unit in _UNIT_SUFFIXES:
        if signal.field.endswith(suffix):
            return unit
    return ""


def label(reader: TraceReader, signal: Signal) -> str:
    """Axis label ``field (unit)``."""
    unit = unit_of(reader, signal)
    return f"{signal.field} ({unit})" if unit else signal.field


def plot_signals(reader: TraceReader, signals: Sequence[Signal], title: str = "") -> Figure:
    """Each signal against time; signals with the same unit share one axes.

    Raises
    ------
    TraceError
        A topic or field is not in the trace (the message lists what is).
    """
    if not signals:
        raise PlotError("no signals to plot: give --signal TOPIC:FIELD or --preset NAME")
    groups: dict[str, list[Signal]] = {}
    for s in signals:
        groups.setdefault(unit_of(reader, s), []).append(s)
    fig, axes = new_figure(len(groups))
    for ax, (unit, members) in zip(axes, groups.items(), strict=True):
        for s in members:
            t, v = numeric(reader, s)
            ax.plot(t, v, label=str(s))
        ax.set_ylabel(label(reader, members[0]) if len(members) == 1 else unit or "value")
        ax.legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(title or reader.path.name)
    return fig


def save_png(fig: Figure, path: str | Path, dpi: int = 120) -> Path:
    """Write ``fig`` as a PNG (through matplotlib's Agg renderer)."""
    out = Path(path)
    try:
        fig.savefig(out, dpi=dpi, format="png")
    except OSError as exc:
        raise TraceError(f"{out}: cannot write the plot: {exc.strerror or exc}") from exc
    return out


# -- internals ---------------------------------------------------------------------------


def new_figure(rows: int, sharex: bool = True) -> tuple[Figure, list[Axes]]:
    """A new figure (no pyplot: no global state, no display; PNGs render through Agg)."""
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise PlotError("plots need matplotlib: `pip install matplotlib`") from exc
    fig = Figure(figsize=(8.0, 3.2 * rows + 0.6), layout="constrained")
    axes = fig.subplots(rows, 1, sharex=sharex and rows > 1, squeeze=False)[:, 0]
    for ax in axes:
        ax.grid(True, alpha=0.3)
    return fig, list(axes)


def numeric(reader: TraceReader, signal: Signal) -> tuple[np.ndarray, np.ndarray]:
    t, v = reader.series(signal.topic, signal.field)
    if v.dtype.kind not in "fiub":
        raise PlotError(f"{reader.path}: {signal} is not numeric (values like {v[:1].tolist()})")
    return t, v.astype(float)


def _dbc_units(reader: TraceReader) -> dict[tuple[str, str], str]:
    """(message, signal) -> unit of every DBC attached to the trace."""
    units: dict[tuple[str, str], str] = {}
    for name, attachment in reader.attachments().items():
        if not name.lower().split("#")[0].endswith(".dbc"):
            continue
        try:
            import cantools

            db = cantools.database.load(
                io.StringIO(attachment.data.decode()), database_format="dbc"
            )
        except Exception:  # a DBC other tools wrote; units are only a nicety
            continue
        for message in db.messages:
            for sig in message.signals:
                units[(message.name, sig.name)] = sig.unit or ""
    return units
