"""Plots of hilcan traces as matplotlib figures: any signals, and the paper's figures.

The presets redraw Figs 3 and 5–8 of Salcudean et al. (§5) from one run; each names the
scenario that reproduces it in :data:`PRESET_FOR_SCENARIO`. matplotlib is imported only
when a plot is made; figures are made without pyplot and render through Agg (PNG
files, no display needed).

Every line drawn is exactly a trace series (no resampling), so a test can compare a
figure's ``Line2D`` data with :meth:`TraceReader.series`.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from hilcan.errors import HilcanError, TraceError

from .reader import TraceReader
from .writer import DECODED_PREFIX, INTERNALS_TOPIC, TRUTH_TOPIC

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

#: The preset that redraws each shipped scenario's figure (``hilcan run --plot``).
PRESET_FOR_SCENARIO: dict[str, str] = {
    "position_noise": "fig3",
    "environment_id": "fig5",
    "sinusoid_contact": "fig6",
    "pulsed": "fig8",
    "arm_s5_corner": "lanzon_fig7",
    "arm_circle": "lanzon_fig24",
}

#: Sensor topic and fields that stand in for the plant truth in a recorded trace.
SENSOR_TOPIC = f"{DECODED_PREFIX}StickSensors"
_SENSOR_FIELD = {"extension_m": "Extension", "load_pin_force_N": "LoadPinForce"}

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
    fig, axes = _figure(len(groups))
    for ax, (unit, members) in zip(axes, groups.items(), strict=True):
        for s in members:
            t, v = _numeric(reader, s)
            ax.plot(t, v, label=str(s))
        ax.set_ylabel(label(reader, members[0]) if len(members) == 1 else unit or "value")
        ax.legend(loc="best", fontsize="small")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(title or reader.path.name)
    return fig


# -- presets -----------------------------------------------------------------------------


def fig3(reader: TraceReader) -> Figure:
    """Fig 3, position tracking: desired l_d and measured l against time."""
    fig, (ax,) = _figure(1)
    for name, text in (("l_d_m", "desired $l_d$"), ("l_m", "measured $l$")):
        t, v = _numeric(reader, Signal(INTERNALS_TOPIC, name))
        ax.plot(t, v, label=text)
    ax.set(xlabel="time (s)", ylabel="extension (m)", title="Fig 3: position tracking")
    ax.legend(loc="best")
    return fig


def fig5(reader: TraceReader) -> Figure:
    """Fig 5, environment identification: load-pin force against extension in contact.

    Uses the plant truth and its ``contact`` flag when the trace has them, else (a
    recorded machine) the StickSensors frames with contact where the force exceeds 50 N.
    """
    fig, (ax,) = _figure(1)
    l, f, mask, source = contact_data(reader)
    ax.plot(l[mask], f[mask], ".", markersize=2, label=f"in contact ({source})")
    ax.set(
        xlabel="extension l (m)",
        ylabel="load pin force f (N)",
        title="Fig 5: force against extension in contact",
    )
    ax.legend(loc="best")
    return fig


def fig6(reader: TraceReader) -> Figure:
    """Fig 6, impedance control with a sinusoid: l0, l_d and l against time."""
    fig, (ax,) = _figure(1)
    for name, text in (("l0_m", "nominal $l_0$"), ("l_d_m", "desired $l_d$"), ("l_m", "$l$")):
        t, v = _numeric(reader, Signal(INTERNALS_TOPIC, name))
        ax.plot(t, v, label=text)
    ax.set(xlabel="time (s)", ylabel="extension (m)", title="Fig 6: impedance control, sinusoid")
    ax.legend(loc="best")
    return fig


def fig7(reader: TraceReader) -> Figure:
    """Fig 7, target impedance check: l0 - l and H(s)f against time (equal in contact)."""
    fig, (ax,) = _figure(1)
    t, l0 = _numeric(reader, Signal(INTERNALS_TOPIC, "l0_m"))
    _, l = _numeric(reader, Signal(INTERNALS_TOPIC, "l_m"))
    th, hf = _numeric(reader, Signal(INTERNALS_TOPIC, "hf_m"))
    ax.plot(t, l0 - l, label="$l_0 - l$")
    ax.plot(th, hf, "--", label="$H(s) f$")
    ax.set(xlabel="time (s)", ylabel="position modification (m)", title="Fig 7: l0 - l and H(s)f")
    ax.legend(loc="best")
    return fig


def fig8(reader: TraceReader) -> Figure:
    """Fig 8, pulsed trajectory: l0 and l (top) and the load-pin force (bottom)."""
    fig, (top, bottom) = _figure(2)
    for name, text in (("l0_m", "nominal $l_0$"), ("l_m", "$l$")):
        t, v = _numeric(reader, Signal(INTERNALS_TOPIC, name))
        top.plot(t, v, label=text)
    top.set(ylabel="extension (m)", title="Fig 8: pulsed trajectory")
    top.legend(loc="best")
    t, f = _numeric(reader, _truth_or_sensor(reader, "load_pin_force_N"))
    bottom.plot(t, f, label="load pin force $f$")
    bottom.set(xlabel="time (s)", ylabel="force (N)")
    bottom.legend(loc="best")
    return fig


def _arm_portrait(reader: TraceReader, title: str) -> Figure:
    """Two-link arm: the x₁-x₂ portrait of x_r and x (top), the contact forces (bottom)."""
    fig, (top, bottom) = _figure(2, sharex=False)
    _, xr1 = _numeric(reader, Signal(INTERNALS_TOPIC, "x_r_1_m"))
    _, xr2 = _numeric(reader, Signal(INTERNALS_TOPIC, "x_r_2_m"))
    _, x1 = _numeric(reader, Signal(TRUTH_TOPIC, "x_1_m"))
    _, x2 = _numeric(reader, Signal(TRUTH_TOPIC, "x_2_m"))
    top.plot(1e3 * xr1, 1e3 * xr2, "--", label="reference $x_r$")
    top.plot(1e3 * x1, 1e3 * x2, label="end effector $x$")
    top.axvline(0.0, color="k", lw=0.8)
    top.set(xlabel="$x_1$ (mm)", ylabel="$x_2$ (mm)", title=title, aspect="equal")
    top.legend(loc="best")
    for n in (1, 2):
        t, f = _numeric(reader, Signal(TRUTH_TOPIC, f"F_{n}_N"))
        if np.any(f != 0.0):
            bottom.plot(t, f, label=f"contact force $F_{n}$")
    bottom.set(xlabel="time (s)", ylabel="force (N)")
    bottom.legend(loc="best")
    return fig


def lanzon_fig7(reader: TraceReader) -> Figure:
    """Lanzon and Richards Fig 7 and 15: trajectory portrait in the corner and reaction forces."""
    return _arm_portrait(reader, "Lanzon & Richards Fig 7/15: corner, portrait and forces")


def lanzon_fig24(reader: TraceReader) -> Figure:
    """Lanzon and Richards Fig 24 and 27: end-effector motion in the x₁-x₂ plane, reaction force."""
    return _arm_portrait(reader, "Lanzon & Richards Fig 24/27: circle, motion and force")


#: Preset name to the function drawing it.
PRESETS: dict[str, Callable[[TraceReader], Figure]] = {
    "fig3": fig3,
    "fig5": fig5,
    "fig6": fig6,
    "fig7": fig7,
    "fig8": fig8,
    "lanzon_fig7": lanzon_fig7,
    "lanzon_fig24": lanzon_fig24,
}


def preset(name: str, reader: TraceReader) -> Figure:
    """Draw preset ``name``.

    Raises
    ------
    PlotError
        Unknown preset (the message lists the presets).
    """
    try:
        draw = PRESETS[name]
    except KeyError:
        raise PlotError(f"unknown preset {name!r}; presets: {', '.join(PRESETS)}") from None
    return draw(reader)


def save_png(fig: Figure, path: str | Path, dpi: int = 120) -> Path:
    """Write ``fig`` as a PNG (through matplotlib's Agg renderer)."""
    out = Path(path)
    try:
        fig.savefig(out, dpi=dpi, format="png")
    except OSError as exc:
        raise TraceError(f"{out}: cannot write the plot: {exc.strerror or exc}") from exc
    return out


def contact_data(
    reader: TraceReader, min_force_n: float = 50.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """Extension, force and a contact mask, from the plant truth or else the sensor frames.

    Returns
    -------
    l_m, f_n, contact, source
        ``source`` names where the data came from (a topic).
    """
    topics = reader.topics()
    if topics.get(TRUTH_TOPIC):
        _, l = reader.series(TRUTH_TOPIC, "extension_m")
        _, f = reader.series(TRUTH_TOPIC, "load_pin_force_N")
        _, c = reader.series(TRUTH_TOPIC, "contact")
        return l, f, c > 0.5, TRUTH_TOPIC
    if topics.get(SENSOR_TOPIC):
        _, l = reader.series(SENSOR_TOPIC, "Extension")
        _, f = reader.series(SENSOR_TOPIC, "LoadPinForce")
        return l, f, f > min_force_n, SENSOR_TOPIC
    raise TraceError(
        f"{reader.path}: neither {TRUTH_TOPIC} nor {SENSOR_TOPIC} in the trace; "
        f"topics: {sorted(topics)}"
    )


# -- internals ---------------------------------------------------------------------------


def _figure(rows: int, sharex: bool = True) -> tuple[Figure, list[Axes]]:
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


def _numeric(reader: TraceReader, signal: Signal) -> tuple[np.ndarray, np.ndarray]:
    t, v = reader.series(signal.topic, signal.field)
    if v.dtype.kind not in "fiub":
        raise PlotError(f"{reader.path}: {signal} is not numeric (values like {v[:1].tolist()})")
    return t, v.astype(float)


def _truth_or_sensor(reader: TraceReader, field: str) -> Signal:
    if reader.topics().get(TRUTH_TOPIC):
        return Signal(TRUTH_TOPIC, field)
    return Signal(SENSOR_TOPIC, _SENSOR_FIELD[field])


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
