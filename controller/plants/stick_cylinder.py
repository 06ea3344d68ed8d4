"""The stick cylinder's control program: the impedance law of Salcudean et al.
(:mod:`controller.laws`) on the ``stick_cylinder`` protocol.

Its scenario sections: ``[controller]`` holds ``mode`` (position | impedance)
and the fields of :class:`~controller.laws.ImpedanceParams` and
:class:`~controller.laws.PositionLoopParams` (but ``dt_s``, the scenario's
tick); ``[trajectory]`` a ``kind`` of :data:`controller.trajectory.KINDS` and its
spec's fields.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from can_bridge.tomlcheck import Checker, Key, check_kind_table, ge0, gt0, le0, one_of
from can_bridge.trace.plots import Signal, new_figure, numeric
from can_bridge.trace.writer import DECODED_PREFIX, INTERNALS_TOPIC, TRUTH_TOPIC
from controller import trajectory as _trajectory
from controller.app import AppOutput
from controller.laws import ControlMode, ImpedanceController, ImpedanceParams, PositionLoopParams
from controller.trajectory import KINDS, Trajectory, TrajectorySpec, trajectory_problems
from hilcan.errors import ConfigError, TraceError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from can_bridge.scenario import Scenario
    from can_bridge.trace import TraceReader

SENSOR_MESSAGES = ("StickSensors", "StickPressures")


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


_IMPEDANCE_DEFAULTS = ImpedanceParams()
_POSITION_DEFAULTS = PositionLoopParams()
_IMPEDANCE_KEYS: dict[str, Key] = {
    "m_d_kg": Key(float, _IMPEDANCE_DEFAULTS.m_d_kg, gt0),
    "b_d_n_s_per_m": Key(float, _IMPEDANCE_DEFAULTS.b_d_n_s_per_m, ge0),
    "k_d_n_per_m": Key(float, _IMPEDANCE_DEFAULTS.k_d_n_per_m, gt0),
    "tau_s": Key(float, _IMPEDANCE_DEFAULTS.tau_s, ge0),
}
_POSITION_KEYS: dict[str, Key] = {
    "kp_v_per_m": Key(float, _POSITION_DEFAULTS.kp_v_per_m, ge0),
    "kv_v_s_per_m": Key(float, _POSITION_DEFAULTS.kv_v_s_per_m, ge0),
    "us_extend_v": Key(float, _POSITION_DEFAULTS.us_extend_v, ge0),
    "us_retract_v": Key(float, _POSITION_DEFAULTS.us_retract_v, le0),
    "u_limit_v": Key(float, _POSITION_DEFAULTS.u_limit_v, gt0),
}
_CONTROLLER_KEYS: dict[str, Key] = {
    "mode": Key(
        str,
        ControllerSpec.mode.value,
        one_of(ControlMode.POSITION.value, ControlMode.IMPEDANCE.value),
    ),
    **_IMPEDANCE_KEYS,
    **_POSITION_KEYS,
}


def parse_controller(
    checker: Checker, raw: dict[str, Any], dt_s: float | None
) -> ControllerSpec | None:
    """``[controller]`` checked into a :class:`ControllerSpec` (None on a problem)."""
    values = checker.keys(raw, "controller", _CONTROLLER_KEYS)
    if set(values) != set(_CONTROLLER_KEYS) or dt_s is None:
        return None
    return ControllerSpec(
        mode=ControlMode(values["mode"]),
        impedance=ImpedanceParams(**{k: values[k] for k in _IMPEDANCE_KEYS}, dt_s=dt_s),
        position=PositionLoopParams(**{k: values[k] for k in _POSITION_KEYS}, dt_s=dt_s),
    )


def parse_trajectory(
    checker: Checker, raw: dict[str, Any], dt_s: float | None
) -> TrajectorySpec | None:
    """``[trajectory]``: ``kind`` selects the spec of :data:`KINDS`; its fields are the keys."""
    spec = check_kind_table(checker, "trajectory", raw, KINDS)
    if spec is not None:
        for key, what in trajectory_problems(spec, dt_s if dt_s is not None else math.inf):
            checker.add("trajectory", key, what)
    return spec


#: The key that sets each trajectory kind's level, and its swing (the one to name when
#: the nominal extension leaves the measured range).
_LEVEL_KEYS = {
    "constant": ("value_m", None),
    "pulse": ("base_m", "amplitude_m"),
    "sine": ("offset_m", "amplitude_m"),
    "noise": ("offset_m", "std_m"),
    "ramp": ("start_m", "end_m"),
}


def check_reference(
    checker: Checker, spec: TrajectorySpec, protocol: Any, dt_s: float, n_ticks: int
) -> None:
    """The nominal extension must stay within what the machine measures: the range of
    ``StickSensors.Extension`` in its DBC (the cylinder's stroke)."""
    try:
        low, high, unit = protocol.message("StickSensors").signal_range("Extension")
    except Exception:  # not this protocol (a user's machine): nothing to check against
        return
    try:
        l0 = make_trajectory(spec, dt_s, n_ticks).values_m(np.arange(n_ticks + 1))
    except ConfigError:  # the spec's own problems are already listed
        return
    outside = np.flatnonzero((l0 < low) | (l0 > high))
    if not len(outside):
        return
    k = int(outside[0])
    level, swing = _LEVEL_KEYS.get(spec.kind, (None, None))
    base = getattr(spec, level, None) if level else None
    key = level if base is not None and not low <= base <= high else (swing or level)
    checker.add(
        "trajectory",
        key,
        f"the nominal extension reaches {l0[k]:.4g} {unit} at t = {k * dt_s:.4g} s, outside "
        f"the range the machine measures, {low:g}..{high:g} {unit} "
        f"(StickSensors.Extension of {protocol.path.name})",
    )


def with_period(controller: ControllerSpec, dt_s: float) -> ControllerSpec:
    """The configuration at control period ``dt_s``."""
    return dataclasses.replace(
        controller,
        impedance=dataclasses.replace(controller.impedance, dt_s=dt_s),
        position=dataclasses.replace(controller.position, dt_s=dt_s),
    )


def controller_to_dict(controller: ControllerSpec) -> dict[str, Any]:
    """``[controller]`` as its keys (``dt_s`` is the run's, not a key)."""
    impedance = dataclasses.asdict(controller.impedance)
    position = dataclasses.asdict(controller.position)
    impedance.pop("dt_s")
    position.pop("dt_s")
    return {"mode": controller.mode.value, **impedance, **position}


def make_trajectory(spec: TrajectorySpec, dt_s: float, n_ticks: int) -> Trajectory:
    """The nominal extension ``l₀`` by tick."""
    return _trajectory.make_trajectory(spec, dt_s, n_ticks)


class StickCylinderApp:
    """Extension and load-pin force in, spool command out (eq 33–41)."""

    sensor_messages = SENSOR_MESSAGES
    command_message = "ValveCommand"
    status_message = "ControllerStatus"
    actuator_status_message = "ValveStatus"

    def __init__(self, law: ImpedanceController, trajectory: Trajectory) -> None:
        self.law = law
        self.trajectory = trajectory

    @property
    def mode(self) -> str:
        return "IMPEDANCE" if self.law.mode is ControlMode.IMPEDANCE else "POSITION"

    def step(self, tick: int, sensors: Mapping[str, Mapping[str, float]]) -> AppOutput:
        l_m = float(sensors["StickSensors"]["Extension"])
        f_n = float(sensors["StickSensors"]["LoadPinForce"])
        l0 = self.trajectory.value_m(tick)
        out = self.law.update(l0, l_m, f_n)
        return AppOutput(
            command={"SpoolCommand": out.u_v} if out.ok else None,
            ok=out.ok,
            internals={
                "l0_m": l0,
                "l_m": l_m,
                "force_n": f_n,
                "l_d_m": out.l_d_m,
                "hf_m": out.hf_m,
                "u_v": out.u_v,
                "mode": out.mode.name,
            },
        )


def make_law(scenario: Scenario) -> ImpedanceController:
    """The impedance law with the scenario's gains."""
    spec = scenario.controller
    return ImpedanceController(spec.impedance, spec.position, mode=spec.mode)


def make_app(scenario: Scenario) -> StickCylinderApp:
    """The stick cylinder's control program for ``scenario``."""
    return StickCylinderApp(make_law(scenario), scenario.make_trajectory())


#: In contact with the rope when the load-pin force exceeds this, N (the rope pulls; the
#: unloaded pin reads friction and noise well below it).
CONTACT_FORCE_N = 50.0


def run_metrics(reader: TraceReader) -> dict[str, object]:
    """The figures of merit of a recorded run: contact, and what the scenario showed.

    Time in contact is computed from the load-pin force (> :data:`CONTACT_FORCE_N`). A
    pulsed run (Fig 8) gives δl/δl₀ at its edges, K_e = δf/δl and the eq 12 prediction
    1/(1 + K_e/K_D); a run in contact gives the Fig 7 agreement of l₀ − l with H(s)f
    (NRMSE over the samples in contact). A run without internals (a recorded machine)
    gives the contact figures only.
    """
    out: dict[str, object] = {}
    topics = reader.topics()
    t, force = reader.series(TRUTH_TOPIC, "load_pin_force_N")
    in_contact = np.abs(force) > CONTACT_FORCE_N
    dt = float(np.median(np.diff(t))) if len(t) > 1 else float("nan")  # series: s
    peak = float(np.max(np.abs(force[in_contact]))) if in_contact.any() else 0.0
    out["peak contact force N"] = round(peak, 1)
    out["time in contact s"] = round(float(in_contact.sum()) * dt, 3)
    out["share of time in contact %"] = round(100.0 * float(in_contact.mean()), 1)
    if not topics.get(INTERNALS_TOPIC):
        return out
    ti, l0 = reader.series(INTERNALS_TOPIC, "l0_m")
    _, l = reader.series(INTERNALS_TOPIC, "l_m")
    _, hf = reader.series(INTERNALS_TOPIC, "hf_m")
    _, f_int = reader.series(INTERNALS_TOPIC, "force_n")
    ok = np.isfinite(l0) & np.isfinite(l) & np.isfinite(hf)
    contact_i = ok & (np.abs(f_int) > CONTACT_FORCE_N)
    if contact_i.sum() > 10:  # Fig 7: l0 - l = H(s) f in contact (eq 38)
        err = (l0 - l - hf)[contact_i]
        spread = float(np.ptp(hf[contact_i]))
        if spread > 0:
            out["Fig 7 NRMSE of l0-l against H(s)f in contact %"] = round(
                100.0 * float(np.sqrt(np.mean(err**2))) / spread, 2
            )
    meta = reader.metadata().get("scenario", {})
    if meta.get("trajectory.kind") == "pulse":
        out |= _pulse_figures(meta, t, force, ti, l0, l)
    return out


def _pulse_figures(
    meta: Mapping[str, str],
    t_s: np.ndarray,
    force_n: np.ndarray,
    ti_s: np.ndarray,
    l0_m: np.ndarray,
    l_m: np.ndarray,
) -> dict[str, object]:
    """Fig 8: the settled steps δl and δf at each edge of l₀, K_e and eq 12."""
    import json

    def number(key: str) -> float:
        return float(json.loads(meta[key]))

    try:
        start, period, duty = (number(f"trajectory.{k}") for k in ("start_s", "period_s", "duty"))
        k_d = number("controller.k_d_n_per_m")
    except (KeyError, ValueError):
        return {}
    edges = sorted(
        e
        for n in range(int((ti_s[-1] - start) // period) + 2)
        for e in (start + n * period, start + (n + duty) * period)
        if ti_s[0] + 0.3 < e < ti_s[-1]
    )
    rows = []
    for a, b in zip([ti_s[0], *edges], [*edges, ti_s[-1] + 1e-9], strict=True):
        window = (ti_s > b - 0.2) & (ti_s < b - 0.01)  # settled: the last 0.2 s of a level
        if window.sum() < 3 or b - a < 0.4:
            return {}
        fw = (t_s > b - 0.2) & (t_s < b - 0.01)
        rows.append((np.mean(l0_m[window]), np.mean(l_m[window]), np.mean(force_n[fw])))
    if len(rows) < 2:
        return {}
    levels = np.array(rows)
    d = np.abs(np.diff(levels, axis=0))
    d = d[d[:, 0] > 1e-4]  # edges where l0 moved
    if not len(d):
        return {}
    dl0, dl, df = (float(np.mean(d[:, k])) for k in range(3))
    k_e = df / dl if dl > 0 else float("nan")
    return {
        "Fig 8 dl0 mm": round(1e3 * dl0, 2),
        "Fig 8 dl mm": round(1e3 * dl, 2),
        "Fig 8 df N": round(df, 1),
        "Fig 8 dl/dl0": round(dl / dl0, 3),
        "Fig 8 K_e = df/dl N/m": round(k_e, -2),
        "eq 12 dl/dl0 = 1/(1 + K_e/K_D)": round(1.0 / (1.0 + k_e / k_d), 3),
    }


# --------------------------------------------------------------------------- figures

#: Sensor topic and fields that stand in for the plant truth in a recorded trace.
SENSOR_TOPIC = f"{DECODED_PREFIX}StickSensors"
_SENSOR_FIELD = {"extension_m": "Extension", "load_pin_force_N": "LoadPinForce"}


def _truth_or_sensor(reader: TraceReader, field: str) -> Signal:
    if reader.topics().get(TRUTH_TOPIC):
        return Signal(TRUTH_TOPIC, field)
    return Signal(SENSOR_TOPIC, _SENSOR_FIELD[field])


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


def fig3(reader: TraceReader) -> Figure:
    """Fig 3, position tracking: desired l_d and measured l against time."""
    fig, (ax,) = new_figure(1)
    for name, text in (("l_d_m", "desired $l_d$"), ("l_m", "measured $l$")):
        t, v = numeric(reader, Signal(INTERNALS_TOPIC, name))
        ax.plot(t, v, label=text)
    ax.set(xlabel="time (s)", ylabel="extension (m)", title="Fig 3: position tracking")
    ax.legend(loc="best")
    return fig


def fig5(reader: TraceReader) -> Figure:
    """Fig 5, environment identification: load-pin force against extension in contact.

    Uses the plant truth and its ``contact`` flag when the trace has them, else (a
    recorded machine) the StickSensors frames with contact where the force exceeds 50 N.
    """
    fig, (ax,) = new_figure(1)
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
    fig, (ax,) = new_figure(1)
    for name, text in (("l0_m", "nominal $l_0$"), ("l_d_m", "desired $l_d$"), ("l_m", "$l$")):
        t, v = numeric(reader, Signal(INTERNALS_TOPIC, name))
        ax.plot(t, v, label=text)
    ax.set(xlabel="time (s)", ylabel="extension (m)", title="Fig 6: impedance control, sinusoid")
    ax.legend(loc="best")
    return fig


def fig7(reader: TraceReader) -> Figure:
    """Fig 7, target impedance check: l0 - l and H(s)f against time (equal in contact)."""
    fig, (ax,) = new_figure(1)
    t, l0 = numeric(reader, Signal(INTERNALS_TOPIC, "l0_m"))
    _, l = numeric(reader, Signal(INTERNALS_TOPIC, "l_m"))
    th, hf = numeric(reader, Signal(INTERNALS_TOPIC, "hf_m"))
    ax.plot(t, l0 - l, label="$l_0 - l$")
    ax.plot(th, hf, "--", label="$H(s) f$")
    ax.set(xlabel="time (s)", ylabel="position modification (m)", title="Fig 7: l0 - l and H(s)f")
    ax.legend(loc="best")
    return fig


def fig8(reader: TraceReader) -> Figure:
    """Fig 8, pulsed trajectory: l0 and l (top) and the load-pin force (bottom)."""
    fig, (top, bottom) = new_figure(2)
    for name, text in (("l0_m", "nominal $l_0$"), ("l_m", "$l$")):
        t, v = numeric(reader, Signal(INTERNALS_TOPIC, name))
        top.plot(t, v, label=text)
    top.set(ylabel="extension (m)", title="Fig 8: pulsed trajectory")
    top.legend(loc="best")
    t, f = numeric(reader, _truth_or_sensor(reader, "load_pin_force_N"))
    bottom.plot(t, f, label="load pin force $f$")
    bottom.set(xlabel="time (s)", ylabel="force (N)")
    bottom.legend(loc="best")
    return fig


#: The figures of Salcudean et al. §5 this plant's runs redraw (``hilcan trace plot --preset``).
PRESETS: dict[str, Callable[[TraceReader], Figure]] = {
    "fig3": fig3,
    "fig5": fig5,
    "fig6": fig6,
    "fig7": fig7,
    "fig8": fig8,
}
