"""The two-link arm's control program: partial feedback linearisation (eq 5)
around the adaptive sliding-mode law (:mod:`controller.sliding_mode`), on the
``two_link_arm`` protocol.

The nominal model is the paper's *lumped* one (§5, §6.2): each link's mass a
point at its far end, no inertia about it. It is built with pinocchio's Python
bindings from the URDF its ``[controller] nominal_urdf`` names (the shipped
scenarios name the plant's own, `plant_fmu/two_link_arm/two_link_arm.urdf`;
against a real arm, name the arm's): the geometry (joint placements, the
``end_effector`` frame) and the link masses come from that file, only the mass
distribution is replaced. So the plant (distributed masses, joint friction,
torque limits, strain-gauge dynamics) and the controller differ exactly as the
paper's model uncertainty does: Ĥ ≠ H, ĥ ≠ h, Ĵ = J (the kinematics are known).

Per sample (eq 4, 5):

    x = ᶜR₀ (p(q) − o),  ẋ = J q̇,  J = ᶜR₀ J₀
    u = sliding-mode law (x, ẋ, F; x_r, ẋ_r, ẍ_r)
    τ = Ĥ J⁻¹ (u − J̇ q̇) + ĥ − Jᵀ F
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from can_bridge.tomlcheck import REQUIRED, Checker, Key, check_kind_table, resolve_file, schema_of
from can_bridge.trace.plots import Signal, new_figure, numeric
from can_bridge.trace.writer import INTERNALS_TOPIC, TRUTH_TOPIC
from controller.app import AppOutput
from controller.arm_trajectory import ARM_KINDS, ArmTrajectory, make_arm_trajectory
from controller.sliding_mode import AdaptiveSlidingMode, SlidingModeParams

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from can_bridge.scenario import Scenario
    from can_bridge.trace import TraceReader

__all__ = [
    "SENSOR_MESSAGES",
    "ArmApp",
    "ArmControllerSpec",
    "ArmModel",
    "TaskFrame",
    "make_app",
]

SENSOR_MESSAGES = ("ArmAngles", "ArmSpeeds", "ArmForces")


@dataclass(frozen=True)
class TaskFrame:
    """The compliance frame in the base frame (the plant's ``surface_*`` parameters).

    Attributes
    ----------
    origin_m : tuple of float
        A point of surface 1 (and of surface 2, at the corner), base frame, m.
    angle_rad : float
        Angle from the base x axis to compliance axis x₁ (into the environment).
    """

    origin_m: tuple[float, float] = (0.4, 0.0)
    angle_rad: float = 0.0

    @cached_property
    def rotation(self) -> NDArray[np.float64]:
        """ᶜR₀: base-frame vectors to compliance-frame ones."""
        c, s = math.cos(self.angle_rad), math.sin(self.angle_rad)
        return np.array([[c, s], [-s, c]])


class ArmModel:
    """Kinematics and dynamics of the arm with pinocchio, from the URDF.

    Parameters
    ----------
    lumped:
        ``True``: the paper's nominal model (point masses at the link ends);
        ``False``: the URDF as it is (the plant's model).
    tilt_rad:
        The arm plane's tilt from horizontal about the base x axis (gravity).
    urdf:
        The arm's description (joints, ``end_effector`` frame, link masses).
    """

    def __init__(self, urdf: Path, *, lumped: bool = True, tilt_rad: float = 0.0) -> None:
        model = pin.buildModelFromUrdf(str(urdf))
        self.ee = model.getFrameId("end_effector")
        if lumped:
            # link 1's mass at the elbow, link 2's at the end effector, no inertia about them
            shoulder, elbow = model.getJointId("shoulder"), model.getJointId("elbow")
            tip = model.frames[self.ee].placement.translation  # in the elbow joint's frame
            ends = {shoulder: model.jointPlacements[elbow].translation, elbow: tip}
            for j, end in ends.items():
                model.inertias[j] = pin.Inertia(
                    model.inertias[j].mass, np.array(end, dtype=float), np.zeros((3, 3))
                )
        g = 9.81  # pinocchio's default, as the plant's
        model.gravity.linear = np.array([0.0, -g * math.sin(tilt_rad), -g * math.cos(tilt_rad)])
        self.model = model
        self.data = model.createData()
        self.masses = tuple(float(model.inertias[j].mass) for j in (1, 2))

    def kinematics(
        self, q: NDArray, qd: NDArray, frame: TaskFrame
    ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """x, ẋ, J and J̇q̇ in the compliance frame at (q, q̇)."""
        m, d = self.model, self.data
        pin.forwardKinematics(m, d, q, qd, np.zeros(2))
        pin.updateFramePlacements(m, d)
        rot = frame.rotation
        p = d.oMf[self.ee].translation[:2]
        j0 = pin.computeFrameJacobian(m, d, q, self.ee, pin.LOCAL_WORLD_ALIGNED)[:2]
        drift = pin.getFrameClassicalAcceleration(m, d, self.ee, pin.LOCAL_WORLD_ALIGNED)
        jac = rot @ j0
        x = rot @ (p - np.asarray(frame.origin_m))
        return x, jac @ qd, jac, rot @ drift.linear[:2]

    def inertia(self, q: NDArray) -> NDArray:
        """H(q), the joint-space inertia matrix."""
        h = pin.crba(self.model, self.data, q)
        return np.triu(h) + np.triu(h, 1).T

    def bias(self, q: NDArray, qd: NDArray) -> NDArray:
        """h(q, q̇): Coriolis, centrifugal and gravity torques."""
        return pin.nonLinearEffects(self.model, self.data, q, qd)


# --------------------------------------------------------------------------- the app


class ArmApp:
    """Joint angles, speeds and contact forces in; joint torques out."""

    sensor_messages = SENSOR_MESSAGES
    command_message = "TorqueCommand"
    status_message = "ControllerStatus"
    actuator_status_message = "MotorStatus"

    def __init__(
        self,
        law: AdaptiveSlidingMode,
        trajectory: ArmTrajectory,
        model: ArmModel,
        frame: TaskFrame,
    ) -> None:
        self.law = law
        self.trajectory = trajectory
        self.model = model
        self.frame = frame
        self._force_mode = False

    @property
    def mode(self) -> str:
        return "FORCE" if self._force_mode else "TRACKING"

    def step(self, tick: int, sensors: Mapping[str, Mapping[str, float]]) -> AppOutput:
        q = np.array([sensors["ArmAngles"]["Q1"], sensors["ArmAngles"]["Q2"]], dtype=float)
        qd = np.array([sensors["ArmSpeeds"]["Qd1"], sensors["ArmSpeeds"]["Qd2"]], dtype=float)
        force = np.array(
            [sensors["ArmForces"]["Force1"], sensors["ArmForces"]["Force2"]], dtype=float
        )
        force = np.where(self.law.env, force, 0.0)
        x, xd, jac, drift = self.model.kinematics(q, qd, self.frame)
        x_r, xd_r, xdd_r = self.trajectory.at(tick)
        out = self.law.update(x, xd, force, x_r, xd_r, xdd_r)
        ok = abs(np.linalg.det(jac)) > 1e-6
        tau = np.full(2, math.nan)
        if ok:  # eq 5 (Ĵ = J): τ = Ĥ J⁻¹ (u − J̇q̇) + ĥ − Jᵀ F
            qdd = np.linalg.solve(jac, out.u - drift)
            tau = self.model.inertia(q) @ qdd + self.model.bias(q, qd) - jac.T @ force
        self._force_mode = bool(out.force_control.any())
        internals: dict[str, float | int | bool | str] = {"k_hat_n_m": out.k_hat}
        for i in range(2):
            n = i + 1
            internals |= {
                f"x_r_{n}_m": float(x_r[i]),
                f"x_{n}_m": float(x[i]),
                f"xd_{n}_m_s": float(xd[i]),
                f"x_d_{n}_m": float(out.x_d[i]),
                f"force_{n}_n": float(force[i]),
                f"u_{n}_m_s2": float(out.u[i]),
                f"s_{n}": float(out.s[i]),
                f"boundary_{n}": float(out.boundary[i]),
                f"kp_{n}": float(out.kp[i]),
                f"gate_{n}": float(out.gate[i]),
                f"force_control_{n}": bool(out.force_control[i]),
                f"tau_{n}_n_m": float(tau[i]),
            }
        internals["adapting"] = out.adapting
        return AppOutput(
            command={"Torque1": float(tau[0]), "Torque2": float(tau[1])} if ok else None,
            ok=ok,
            internals=internals,
        )


@dataclass(frozen=True)
class ArmControllerSpec:
    """``[controller]``: the law's parameters and what the controller knows of the task.

    Attributes
    ----------
    law : SlidingModeParams
        The adaptive sliding-mode law (eq 49–57); its keys are its fields but ``dt_s``.
    nominal_urdf : Path
        The URDF of the nominal model (geometry and link masses; made lumped).
    surface_x_m, surface_y_m : float
        A point of surface 1 (and of surface 2, at the corner), base frame, m.
    surface_angle_rad : float
        Angle from the base x axis to compliance axis x₁ (into the environment).
    two_surfaces : bool
        Whether axis 2 also meets a surface (the §5 corner).
    tilt_rad : float
        The arm plane's tilt from horizontal about the base x axis (gravity).
    """

    law: SlidingModeParams
    nominal_urdf: Path
    surface_x_m: float = 0.4
    surface_y_m: float = 0.0
    surface_angle_rad: float = 0.0
    two_surfaces: bool = False
    tilt_rad: float = 0.0

    @property
    def frame(self) -> TaskFrame:
        """The compliance frame in the base frame."""
        return TaskFrame((self.surface_x_m, self.surface_y_m), self.surface_angle_rad)


_TASK_KEYS: dict[str, Key] = {
    "nominal_urdf": Key(str, REQUIRED),
    **schema_of(ArmControllerSpec, exclude=("law", "nominal_urdf")),
}


def parse_controller(
    checker: Checker, raw: dict[str, Any], dt_s: float | None
) -> ArmControllerSpec | None:
    """``[controller]``: the fields of :class:`SlidingModeParams` but ``dt_s``, and the task's.

    ``nominal_urdf`` is a file relative to the scenario's folder, or ``package:path`` inside
    an installed package (see :func:`~can_bridge.tomlcheck.resolve_file`); it must exist.
    """
    law_schema = schema_of(SlidingModeParams, exclude=("dt_s",))
    schema = {**law_schema, **_TASK_KEYS}
    values = checker.keys(raw, "controller", schema)
    if set(values) != set(schema) or dt_s is None:
        return None
    law = SlidingModeParams(dt_s=dt_s, **{k: values[k] for k in law_schema})
    for key, what in law.problems():
        checker.add("controller", key, what)
    urdf = resolve_file(values["nominal_urdf"], checker.path.parent)
    if not urdf.is_file():
        checker.add("controller", "nominal_urdf", f"no such file: {urdf}")
        return None
    task = {k: values[k] for k in _TASK_KEYS if k != "nominal_urdf"}
    return ArmControllerSpec(law=law, nominal_urdf=urdf.resolve(), **task)


def parse_trajectory(checker: Checker, raw: dict[str, Any], dt_s: float | None) -> Any:
    """``[trajectory]``: ``kind`` selects the spec of :data:`ARM_KINDS`."""
    spec = check_kind_table(checker, "trajectory", raw, ARM_KINDS)
    if spec is not None:
        for key, what in spec.problems():
            checker.add("trajectory", key, what)
    return spec


def with_period(controller: ArmControllerSpec, dt_s: float) -> ArmControllerSpec:
    """The configuration at control period ``dt_s``."""
    return dataclasses.replace(controller, law=dataclasses.replace(controller.law, dt_s=dt_s))


def controller_to_dict(controller: ArmControllerSpec) -> dict[str, Any]:
    """``[controller]`` as its keys (``dt_s`` is the run's, not a key)."""
    law = dataclasses.asdict(controller.law)
    law.pop("dt_s")
    task = {f.name: getattr(controller, f.name) for f in dataclasses.fields(controller)}
    task.pop("law")
    task["nominal_urdf"] = str(controller.nominal_urdf)
    return {**law, **task}


def make_trajectory(spec: Any, dt_s: float, n_ticks: int) -> ArmTrajectory:
    """The task-space reference by tick."""
    return make_arm_trajectory(spec, dt_s, n_ticks)


def make_app(scenario: Scenario) -> ArmApp:
    """The arm's control program for ``scenario``.

    Everything it knows of the machine and the task comes from ``[controller]``:
    where the surfaces are (as the paper's controller knows, §4.1), the arm's
    tilt and its nominal URDF — never from the simulated plant.
    """
    spec = scenario.controller
    assert isinstance(spec, ArmControllerSpec)
    law = AdaptiveSlidingMode(spec.law, environment=[True, spec.two_surfaces])
    trajectory = make_trajectory(scenario.trajectory, scenario.dt_s, scenario.n_ticks)
    model = ArmModel(spec.nominal_urdf, lumped=True, tilt_rad=spec.tilt_rad)
    return ArmApp(law, trajectory, model, spec.frame)


# --------------------------------------------------------------------------- run figures

#: A contact phase's force counts as settled this long after contact begins, s.
SETTLE_S = 0.5


def run_metrics(reader: TraceReader) -> dict[str, object]:
    """The §5/§6.2 figures of a recorded arm run, from its trace.

    Per axis with contact: the free-motion tracking error (samples in pure
    trajectory tracking: gate off and α̂ = 0, out of contact), and per contact
    phase the force overshoot at impact and the largest deviation from F_d once
    settled (``SETTLE_S`` after contact begins, while force control is on);
    the final k̂ against the plant's k.
    """
    from can_bridge.trace import INTERNALS_TOPIC, TRUTH_TOPIC

    t_truth, _ = reader.series(TRUTH_TOPIC, "x_1_m")
    t_int, k_hat = reader.series(INTERNALS_TOPIC, "k_hat_n_m")
    common, i_truth, i_int = np.intersect1d(t_truth, t_int, return_indices=True)
    if not len(common):
        return {}
    dt = float(np.median(np.diff(common))) if len(common) > 1 else math.nan  # s
    f_d = float(json_value(reader, "scenario", "controller.f_d_n", -3.0))
    out: dict[str, object] = {}
    axes = {}
    free = np.ones(len(common), dtype=bool)  # the whole arm in pure trajectory tracking
    for n in (1, 2):
        x = reader.series(TRUTH_TOPIC, f"x_{n}_m")[1][i_truth]
        force = reader.series(TRUTH_TOPIC, f"F_{n}_N")[1][i_truth]
        x_r = reader.series(INTERNALS_TOPIC, f"x_r_{n}_m")[1][i_int]
        x_d = reader.series(INTERNALS_TOPIC, f"x_d_{n}_m")[1][i_int]
        gate = reader.series(INTERNALS_TOPIC, f"gate_{n}")[1][i_int]
        on = reader.series(INTERNALS_TOPIC, f"force_control_{n}")[1][i_int] > 0.5
        axes[n] = (x, force, x_r, on)
        free &= (gate < 1e-6) & (np.abs(x_d - x_r) < 1e-6) & (force == 0.0)
    for n, (x, force, x_r, on) in axes.items():
        if free.any():
            out[f"axis {n} free-motion tracking max |x-x_r| mm"] = round(
                1e3 * float(np.max(np.abs(x - x_r)[free])), 4
            )
        if not on.any():
            continue  # no environment on this axis, or never in force control
        contact = x >= 0.0
        edges = np.flatnonzero(np.diff(np.r_[0, contact.astype(int), 0]))
        phases = []
        for start, stop in zip(edges[::2], edges[1::2], strict=True):
            if (stop - start) * dt < 2 * SETTLE_S:
                continue
            seg = force[start:stop]
            settled = (np.arange(stop - start) * dt >= SETTLE_S) & on[start:stop]
            phase = {
                "t_s": round(float(start * dt), 3),
                "impact overshoot %": round(100 * (float(seg.min()) - f_d) / f_d, 2),
            }
            if settled.any():
                dev = np.abs(seg[settled] - f_d) / abs(f_d)
                phase["settled max |F-F_d|/|F_d| %"] = round(100 * float(dev.max()), 3)
                phase["settled rms |F-F_d|/|F_d| %"] = round(
                    100 * float(np.sqrt(np.mean(dev**2))), 3
                )
                phase["settled mean |F|-|F_d| %"] = round(
                    100 * (abs(float(np.mean(seg[settled]))) - abs(f_d)) / abs(f_d), 3
                )
            phases.append(phase)
        if phases:
            out[f"axis {n} contacts"] = phases
    k = float(json_value(reader, "plant_parameters", "k_env_N_m", math.nan))
    out["k_hat end N/m"] = round(float(k_hat[-1]), 1)
    out["k_hat end error %"] = round(100 * (float(k_hat[-1]) - k) / k, 2)
    return out


def json_value(reader: TraceReader, record: str, key: str, default: float) -> float:
    """A number from a metadata record (stored as JSON or repr text)."""
    try:
        return float(reader.metadata()[record][key])
    except (KeyError, ValueError):
        return default


# --------------------------------------------------------------------------- figures


def _arm_portrait(reader: TraceReader, title: str) -> Figure:
    """Two-link arm: the x₁-x₂ portrait of x_r and x (top), the contact forces (bottom)."""
    fig, (top, bottom) = new_figure(2, sharex=False)
    _, xr1 = numeric(reader, Signal(INTERNALS_TOPIC, "x_r_1_m"))
    _, xr2 = numeric(reader, Signal(INTERNALS_TOPIC, "x_r_2_m"))
    _, x1 = numeric(reader, Signal(TRUTH_TOPIC, "x_1_m"))
    _, x2 = numeric(reader, Signal(TRUTH_TOPIC, "x_2_m"))
    top.plot(1e3 * xr1, 1e3 * xr2, "--", label="reference $x_r$")
    top.plot(1e3 * x1, 1e3 * x2, label="end effector $x$")
    top.axvline(0.0, color="k", lw=0.8)
    top.set(xlabel="$x_1$ (mm)", ylabel="$x_2$ (mm)", title=title, aspect="equal")
    top.legend(loc="best")
    for n in (1, 2):
        t, f = numeric(reader, Signal(TRUTH_TOPIC, f"F_{n}_N"))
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


#: The figures of Lanzon and Richards this plant's runs redraw (``hilcan trace plot --preset``).
PRESETS: dict[str, Callable[[TraceReader], Figure]] = {
    "lanzon_fig7": lanzon_fig7,
    "lanzon_fig24": lanzon_fig24,
}
