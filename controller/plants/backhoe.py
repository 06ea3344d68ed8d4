"""The backhoe's control program: task-space position-based impedance control (Salcudean et
al. §4) of boom, stick and bucket, on the ``backhoe`` protocol.

Task coordinates are the bucket tip's x and z in the base frame (m) and the bucket angle φ
about the joints' axis (rad), ``x = (x, z, φ)``. The target impedance is eq 15,
``f_xe − f_xe0 = (M_D s² + B_D s + K_D)(x − x₀)`` with diagonal M_D, B_D, K_D. At each sample,
at the measured pose q (joint resolvers) and from the nominal URDF (pinocchio) and the pin
triangles (``[controller]``):

    J_R = ∂x/∂q, D(q), g(q)                       (eq 16–17)
    J_c = diag(dq_i/dl_i), J = J_R J_c, M_R = J_cᵀ D J_c    (eq 16, 19)
    A₁ = (JᵀM_D J − M_R) s² + JᵀB_D J s + JᵀK_D J   (eq 23)
    A₂ = JᵀM_D J s² + JᵀB_D J s + JᵀK_D J           (eq 24)
    l_d = P̂⁻¹ A₁⁻¹ [A₂ l₀ + J_cᵀ g − f − f_e0],  f_e0 = Jᵀ f_xe0   (eq 25)

with l₀ the cylinder extensions of x₀ (inverse kinematics) and f the load-pin forces. As
A₂ = A₁ + M_R s², it runs as ``l_d = P̂⁻¹ [l₀ + y]``, ``A₁ y = M_R l̈₀ + J_cᵀ g − f − f_e0``,
A₁⁻¹ by backward Euler with the coefficients of the present pose, P̂⁻¹ = diag(1 + s/a_i) by
backward differences (a_i: each cylinder's identified position-loop pole, eq 35–36). Each
cylinder's position loop is the stick cylinder's PD with deadband compensation (eq 33–34).

The controller knows only the bus and its ``[controller]`` section: the nominal URDF
(``nominal_urdf``, e.g. ``"plant_fmu:backhoe/backhoe.urdf"``), the pin-triangle geometry and
the cylinder areas are keys there. The run's summary gives the DC check of eq 12 in task
space, x(0) = (K_D + K_e)⁻¹(K_D x₀ + K_e x_e − f_xe0), against the settled co-simulation.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from can_bridge.tomlcheck import (
    REQUIRED,
    Checker,
    Key,
    check_kind_table,
    ge0,
    gt0,
    le0,
    one_of,
    resolve_file,
)
from can_bridge.trace.plots import Signal, new_figure, numeric
from can_bridge.trace.writer import INTERNALS_TOPIC, TRUTH_TOPIC
from controller.app import AppOutput
from controller.laws import ControlMode, InversePlant, PositionLoop, PositionLoopParams

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from can_bridge.scenario import Scenario
    from can_bridge.trace import TraceReader
    from controller.describing import LimitCycle
    from controller.stability import TaskLoopParameters, TaskStabilityResult

__all__ = [
    "CYLINDERS",
    "SENSOR_MESSAGES",
    "TASK",
    "BackhoeApp",
    "BackhoeControllerSpec",
    "BackhoeModel",
    "CylinderImpedance",
    "PinTriangle",
    "Pose",
    "TaskImpedanceLaw",
    "cylinder_impedance",
    "dc_task_position",
    "make_app",
]

#: Cylinders (and their joints), in chain order.
CYLINDERS = ("boom", "stick", "bucket")
#: Task coordinates: bucket tip x, z (base frame, m), bucket angle φ (rad).
TASK = ("x", "z", "phi")
_TASK_UNITS = ("m", "m", "rad")

#: Per cylinder: extension and load pin, chamber pressures, resolver (the §2 sensors).
SENSOR_MESSAGES = tuple(
    f"{c.capitalize()}{m}" for c in CYLINDERS for m in ("Sensors", "Pressures", "Joint")
)
COMMAND_MESSAGE = "ValveCommand"
#: The command's signal of each cylinder's valve section (pilot voltage, V).
SPOOL_SIGNALS = {c: f"{c.capitalize()}Spool" for c in CYLINDERS}
#: Where the law's load-pin forces f come from (``[controller] force_source``).
FORCE_SOURCES = ("load_pin", "pressures")


# --------------------------------------------------------------------------- geometry


@dataclass(frozen=True)
class PinTriangle:
    """A cylinder between two pins on either side of a revolute joint (J_c of eq 16).

    Coordinates (x, z) in the plane of the arm, origin at the joint's pivot: the base pin
    ``a`` is fixed on the parent link (in the joint's frame at zero angle), the rod-end pin
    ``b`` on the link the joint turns (in that link's frame). With ``R(q)`` the rotation by
    the joint angle in the x-z plane (x → (cos q, sin q)), the pin-to-pin length is
    ``L(q) = |a − R(q) b|``, the extension ``l = L − L₀`` and J_c's entry ``dq/dl`` is the
    inverse of ``dL/dq = −(a · R'(q) b)/L`` (the plant's convention, plant_fmu/backhoe/README).

    Attributes
    ----------
    base_x_m, base_z_m : float
        The base pin ``a``, m.
    rod_x_m, rod_z_m : float
        The rod-end pin ``b``, m.
    retracted_m : float
        ``L₀``, the pin-to-pin length at zero extension, m.
    """

    base_x_m: float
    base_z_m: float
    rod_x_m: float
    rod_z_m: float
    retracted_m: float

    def _rb(self, q_rad: float) -> tuple[float, float, float, float]:
        c, s = math.cos(q_rad), math.sin(q_rad)
        bx, bz = self.rod_x_m, self.rod_z_m
        return c * bx - s * bz, s * bx + c * bz, -s * bx - c * bz, c * bx - s * bz

    def length_m(self, q_rad: float) -> float:
        """Pin-to-pin length ``L(q)``, m."""
        rx, rz, _, _ = self._rb(q_rad)
        return math.hypot(self.base_x_m - rx, self.base_z_m - rz)

    def extension_m(self, q_rad: float) -> float:
        """Cylinder extension ``l = L(q) − L₀``, m."""
        return self.length_m(q_rad) - self.retracted_m

    def dl_dq_m_per_rad(self, q_rad: float) -> float:
        """``dL/dq``: the cylinder's moment arm, m/rad (τ = f · dL/dq)."""
        _, _, dx, dz = self._rb(q_rad)
        return -(self.base_x_m * dx + self.base_z_m * dz) / self.length_m(q_rad)


@dataclass(frozen=True)
class Pose:
    """The arm's linearisation at a configuration (eq 16–19), SI.

    Attributes
    ----------
    q : (3,) array
        Joint angles, rad.
    x : (3,) array
        Task coordinates (tip x, z in m; φ in rad).
    j_r : (3, 3) array
        J_R = ∂x/∂q.
    d : (3, 3) array
        D(q), joint-space inertia, kg·m².
    g : (3,) array
        g(q), the joint torques that hold the arm against gravity, N·m.
    l : (3,) array
        Cylinder extensions, m.
    j_c : (3, 3) array
        J_c = diag(dq_i/dl_i), rad/m.
    """

    q: NDArray[np.float64]
    x: NDArray[np.float64]
    j_r: NDArray[np.float64]
    d: NDArray[np.float64]
    g: NDArray[np.float64]
    l: NDArray[np.float64]
    j_c: NDArray[np.float64]

    @property
    def j(self) -> NDArray[np.float64]:
        """J = J_R J_c (eq 19, :func:`controller.stability.cylinder_space`)."""
        from controller.stability import cylinder_space

        return cylinder_space(self.j_r, self.j_c, self.d)[0]

    @property
    def m_r(self) -> NDArray[np.float64]:
        """M_R = J_cᵀ D J_c, kg (eq 19, :func:`controller.stability.cylinder_space`)."""
        from controller.stability import cylinder_space

        return cylinder_space(self.j_r, self.j_c, self.d)[1]

    @property
    def gravity_n(self) -> NDArray[np.float64]:
        """J_cᵀ g: the load-pin forces that hold the arm, N (eq 19 at rest)."""
        return self.j_c.T @ self.g

    @property
    def task_inertia(self) -> NDArray[np.float64]:
        """J_R⁻ᵀ D J_R⁻¹, the arm's inertia in task space (§4.2's condition)."""
        jinv = np.linalg.inv(self.j_r)
        return jinv.T @ self.d @ jinv


class BackhoeModel:
    """The arm (pinocchio, from the nominal URDF) and its three pin triangles.

    The URDF is planar: three revolute joints about parallel axes (±y of the world); the
    task frame is ``tip_frame``. φ is the tip frame's angle about the first joint's axis,
    ``φ = φ(q=0) + Σ σ_i q_i`` (σ_i = ±1: joint i's axis along or against the first's), so
    it never wraps; with every joint about −y (the backhoe's URDF) φ is the sum of the
    joint angles, the plant's ``tip_angle_rad``.

    Parameters
    ----------
    urdf : Path
        The nominal URDF.
    joints : sequence of str
        The boom, stick and bucket joint names.
    tip_frame : str
        The bucket tip's frame.
    triangles : sequence of PinTriangle
        The boom, stick and bucket cylinders' geometry.

    Raises
    ------
    ValueError
        A joint or the frame is missing, or the joints are not about parallel y axes.
    """

    def __init__(
        self,
        urdf: Path,
        joints: tuple[str, ...],
        tip_frame: str,
        triangles: tuple[PinTriangle, ...],
    ) -> None:
        model = pin.buildModelFromUrdf(str(urdf))
        if model.nq != len(joints) or model.nv != len(joints):
            raise ValueError(
                f"{urdf}: {model.nq} joint coordinates, expected {len(joints)} ({joints})"
            )
        for name in joints:
            if not model.existJointName(name):
                raise ValueError(f"{urdf}: no joint {name!r}")
        ids = [model.getJointId(n) for n in joints]
        if ids != list(range(1, len(joints) + 1)):
            raise ValueError(f"{urdf}: joints {joints} are not the chain's in this order")
        if not model.existFrame(tip_frame):
            raise ValueError(f"{urdf}: no frame {tip_frame!r}")
        self.model = model
        self.data = model.createData()
        self.tip = model.getFrameId(tip_frame)
        self.triangles = tuple(triangles)
        q0 = pin.neutral(model)
        pin.forwardKinematics(model, self.data, q0)
        pin.updateFramePlacements(model, self.data)
        axes = []
        for j in ids:
            # the joint's axis in the world at q = 0 (placement rotation times its local axis)
            axis = self.data.oMi[j].rotation @ _joint_axis(model, j)
            if abs(abs(axis[1]) - 1.0) > 1e-9:
                raise ValueError(f"{urdf}: joint {model.names[j]!r} is not about the y axis")
            axes.append(float(np.sign(axis[1])))
        self.axis = axes[0]  # the world y component of the first joint's axis, ±1
        self.sigma = np.array(axes) * self.axis
        r0 = self.data.oMf[self.tip].rotation
        # R_y(θ) = [[c, 0, s], [0, 1, 0], [−s, 0, c]]; about −y the angle is −θ
        self.phi0 = self.axis * math.atan2(r0[0, 2], r0[0, 0])

    def pose(self, q: NDArray[np.float64]) -> Pose:
        """The linearisation at joint angles ``q`` (rad)."""
        m, d = self.model, self.data
        q = np.asarray(q, dtype=float)
        pin.forwardKinematics(m, d, q)
        pin.updateFramePlacements(m, d)
        p = d.oMf[self.tip].translation
        jac = pin.computeFrameJacobian(m, d, q, self.tip, pin.LOCAL_WORLD_ALIGNED)
        j_r = jac[[0, 2, 4], :] * np.array([[1.0], [1.0], [self.axis]])  # ẋ, ż, φ̇
        mass = pin.crba(m, d, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        grav = pin.computeGeneralizedGravity(m, d, q).copy()
        x = np.array([p[0], p[2], self.phi0 + float(self.sigma @ q)])
        dl = np.array([t.dl_dq_m_per_rad(qi) for t, qi in zip(self.triangles, q, strict=True)])
        ext = np.array([t.extension_m(qi) for t, qi in zip(self.triangles, q, strict=True)])
        return Pose(q=q.copy(), x=x, j_r=j_r, d=mass, g=grav, l=ext, j_c=np.diag(1.0 / dl))

    def task(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """Task coordinates of ``q`` (forward kinematics only)."""
        m, d = self.model, self.data
        pin.forwardKinematics(m, d, np.asarray(q, dtype=float))
        p = pin.updateFramePlacement(m, d, self.tip).translation
        return np.array([p[0], p[2], self.phi0 + float(self.sigma @ q)])

    def extensions(self, q: NDArray[np.float64]) -> NDArray[np.float64]:
        """Cylinder extensions of ``q``, m."""
        return np.array([t.extension_m(qi) for t, qi in zip(self.triangles, q, strict=True)])

    def inverse(
        self, x: NDArray[np.float64], q_guess: NDArray[np.float64], tol: float = 1e-10
    ) -> NDArray[np.float64] | None:
        """Joint angles that put the tip at task coordinates ``x`` (Newton from ``q_guess``);
        None when it does not converge (out of reach, or a singular pose)."""
        q = np.asarray(q_guess, dtype=float).copy()
        for _ in range(30):
            err = np.asarray(x, dtype=float) - self.task(q)
            if float(np.max(np.abs(err))) < tol:
                return q
            m, d = self.model, self.data
            jac = pin.computeFrameJacobian(m, d, q, self.tip, pin.LOCAL_WORLD_ALIGNED)[[0, 2, 4]]
            jac[2] *= self.axis
            try:
                q = q + np.linalg.solve(jac, err)
            except np.linalg.LinAlgError:
                return None
        return None


def _joint_axis(model: Any, j: int) -> NDArray[np.float64]:
    """The local axis of revolute joint ``j``."""
    shortname = model.joints[j].shortname()
    if shortname.startswith("JointModelR") and shortname[-1] in "XYZ":
        return np.eye(3)[" XYZ".index(shortname[-1]) - 1]
    if shortname == "JointModelRevoluteUnaligned":
        return np.asarray(model.joints[j].extract().axis, dtype=float)
    raise ValueError(f"joint {model.names[j]!r} is not revolute ({shortname})")


# --------------------------------------------------------------------------- the law


@dataclass(frozen=True)
class CylinderImpedance:
    """A cylinder-space matrix polynomial ``M s² + B s + K`` (eq 23, 24, 31)."""

    m: NDArray[np.float64]
    b: NDArray[np.float64]
    k: NDArray[np.float64]

    def at(self, s: complex) -> NDArray[np.complex128]:
        """The matrix at ``s`` (rad/s)."""
        return self.m * s * s + self.b * s + self.k


def cylinder_impedance(
    pose: Pose, m_d: NDArray, b_d: NDArray, k_d: NDArray
) -> tuple[CylinderImpedance, CylinderImpedance]:
    """A₁ and A₂ of eq 23–24 at ``pose`` for the task-space target (15) M_D, B_D, K_D."""
    j = pose.j
    m2, b2, k2 = j.T @ m_d @ j, j.T @ b_d @ j, j.T @ k_d @ j
    return CylinderImpedance(m2 - pose.m_r, b2, k2), CylinderImpedance(m2, b2, k2)


def dc_task_position(
    k_d: NDArray, k_e: NDArray, x0: NDArray, x_e: NDArray, f_xe0: NDArray
) -> NDArray[np.float64]:
    """Eq 12 in task space: x(0) = (K_D + K_e)⁻¹ (K_D x₀ + K_e x_e − f_xe0)."""
    return np.linalg.solve(k_d + k_e, k_d @ x0 + k_e @ x_e - f_xe0)


@dataclass(frozen=True)
class TaskImpedanceParams:
    """The target impedance (15) and the law's other numbers, SI.

    Attributes
    ----------
    m_d, b_d, k_d : (3, 3) arrays
        Target inertia, damping, stiffness in task coordinates (x, z, φ).
    f_xe0 : (3,) array
        Nominal environment force on the bucket (N, N, N·m).
    pole_per_s : (3,) array
        Each cylinder's identified position-loop pole a_i; P̂⁻¹ = 1 + s/a_i (eq 36).
    dt_s : float
        Control period, s.
    """

    m_d: NDArray[np.float64]
    b_d: NDArray[np.float64]
    k_d: NDArray[np.float64]
    f_xe0: NDArray[np.float64]
    pole_per_s: NDArray[np.float64]
    dt_s: float

    @property
    def tau_s(self) -> NDArray[np.float64]:
        """τ_i = 1/a_i of P̂⁻¹, s."""
        return 1.0 / self.pole_per_s


@dataclass(frozen=True)
class LawOutput:
    """One cycle of :class:`TaskImpedanceLaw` (SI; arrays by cylinder)."""

    l_d: NDArray[np.float64]
    l_imp: NDArray[np.float64]
    y: NDArray[np.float64]
    force_residual: NDArray[np.float64]
    condition: float


class TaskImpedanceLaw:
    """Eq 25 at the present pose: ``l_d = P̂⁻¹ [l₀ + y]``, ``A₁ y = M_R l̈₀ + J_cᵀ g − f − f_e0``.

    A₁⁻¹ is backward Euler, as the single cylinder's filter (eq 39) is, on the state
    ``[y, ẏ]``: ``(M₁/T² + B₁/T + K₁) y_k = r_k + M₁(y_{k−1}/T² + ẏ_{k−1}/T) + B₁ y_{k−1}/T``
    with A₁'s coefficients at this sample's pose. The first sample starts the state at its
    steady state, ``y = K₁⁻¹ r`` (no jump when the arm starts loaded or in contact).

    Parameters
    ----------
    params : TaskImpedanceParams
        The target impedance and P̂.
    """

    def __init__(self, params: TaskImpedanceParams) -> None:
        self.params = params
        self._y: NDArray[np.float64] | None = None
        self._v = np.zeros(3)
        self._inverse = [InversePlant(float(t), params.dt_s) for t in params.tau_s]

    def reset(self) -> None:
        """Forget the state: the next sample starts at steady state."""
        self._y = None
        self._v = np.zeros(3)
        for inv in self._inverse:
            inv.reset()

    def update(self, pose: Pose, l0: NDArray, l0_dd: NDArray, force_n: NDArray) -> LawOutput:
        """One sample.

        Parameters
        ----------
        pose : Pose
            The measured pose.
        l0 : (3,) array
            Nominal extensions l₀ (of x₀), m.
        l0_dd : (3,) array
            Their acceleration l̈₀, m/s².
        force_n : (3,) array
            Load-pin forces f (the actuators' on the arm, positive extending), N.
        """
        p, T = self.params, self.params.dt_s
        a1, _ = cylinder_impedance(pose, p.m_d, p.b_d, p.k_d)
        f_e0 = pose.j.T @ p.f_xe0
        r = pose.m_r @ l0_dd + pose.gravity_n - force_n - f_e0  # eq 22's right side less A₂l₀
        if self._y is None:
            y = np.linalg.solve(a1.k, r)
            v = np.zeros(3)
        else:
            lhs = a1.m / T**2 + a1.b / T + a1.k
            y = np.linalg.solve(lhs, r + a1.m @ (self._y / T**2 + self._v / T) + a1.b @ self._y / T)
            v = (y - self._y) / T
        self._y, self._v = y, v
        l_imp = l0 + y  # A₁⁻¹[A₂ l₀ + …] with A₂ = A₁ + M_R s²
        l_d = np.array(
            [inv.update(float(v_)) for inv, v_ in zip(self._inverse, l_imp, strict=True)]
        )
        condition = float(np.min(np.linalg.eigvalsh(_sym(p.m_d - pose.task_inertia))))
        return LawOutput(l_d=l_d, l_imp=l_imp, y=y, force_residual=r, condition=condition)


def _sym(a: NDArray) -> NDArray:
    return 0.5 * (a + a.T)


# --------------------------------------------------------------------------- trajectories


def _blend(t: NDArray, t0: float, duration: float) -> NDArray:
    """0 before ``t0``, 1 after ``t0 + duration``, a raised cosine between (C¹)."""
    if duration <= 0.0:
        return (t >= t0).astype(float)
    u = np.clip((t - t0) / duration, 0.0, 1.0)
    return 0.5 * (1.0 - np.cos(math.pi * u))


def _finite(spec: object) -> list[tuple[str, str]]:
    return [
        (f.name, f"must be finite, got {getattr(spec, f.name)!r}")
        for f in dataclasses.fields(spec)  # type: ignore[arg-type]
        if isinstance(getattr(spec, f.name), float) and not math.isfinite(getattr(spec, f.name))
    ]


@dataclass(frozen=True)
class LineSpec:
    """A straight line in task space, from the pose at the first sample to an end pose.

    The nominal x₀ holds the first sample's pose until ``start_s``, then moves along the
    straight line to ``(end_x_m, end_z_m, end_phi_rad)`` over ``duration_s`` (a raised-cosine
    profile: no step of velocity at either end) and holds it.

    Attributes
    ----------
    end_x_m, end_z_m : float
        End of the line, tip x and z in the base frame, m.
    end_phi_rad : float
        Bucket angle at the end, rad.
    duration_s : float
        Time along the line, s (> 0).
    start_s : float
        Time the motion begins, s (≥ 0).
    """

    kind: ClassVar[str] = "line"
    end_x_m: float
    end_z_m: float
    end_phi_rad: float
    duration_s: float
    start_s: float = 0.5

    def problems(self) -> list[tuple[str, str]]:
        """``(key, what is wrong)`` pairs; empty if valid."""
        out = _finite(self)
        if not out and self.duration_s <= 0.0:
            out.append(("duration_s", f"must be > 0, got {self.duration_s!r}"))
        if not out and self.start_s < 0.0:
            out.append(("start_s", f"must be >= 0, got {self.start_s!r}"))
        return out

    def profile(self, t: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """``(s_start, s_target, pulse)`` weights by time (see :class:`TaskTrajectory`)."""
        s = _blend(t, self.start_s, self.duration_s)
        return 1.0 - s, s, np.zeros_like(t)

    @property
    def target(self) -> NDArray[np.float64]:
        """The end pose."""
        return np.array([self.end_x_m, self.end_z_m, self.end_phi_rad])

    @property
    def amplitude(self) -> NDArray[np.float64]:
        """No pulses."""
        return np.zeros(3)


@dataclass(frozen=True)
class TaskPulseSpec:
    """Pulses in task space about a base pose (the backhoe's Fig 8).

    From the pose at the first sample x₀ moves to the base pose over ``approach_s``
    (raised cosine), then from ``start_s`` adds pulses of ``amplitude_*`` every
    ``period_s``, high for ``duty`` of it, each edge a raised cosine over ``rise_s``.

    Attributes
    ----------
    base_x_m, base_z_m, base_phi_rad : float
        The base pose (m, m, rad).
    amplitude_x_m, amplitude_z_m, amplitude_phi_rad : float
        The pulse δx₀ (m, m, rad).
    period_s : float
        Period, s (> 0).
    duty : float
        High fraction of the period, in (0, 1).
    rise_s : float
        Edge duration, s (≥ 0; within both parts of the period).
    start_s : float
        First rising edge, s (≥ ``approach_s``).
    approach_s : float
        Time to move from the first sample's pose to the base, s (≥ 0).
    """

    kind: ClassVar[str] = "pulse"
    base_x_m: float
    base_z_m: float
    base_phi_rad: float
    period_s: float
    amplitude_x_m: float = 0.0
    amplitude_z_m: float = 0.0
    amplitude_phi_rad: float = 0.0
    duty: float = 0.5
    rise_s: float = 0.1
    start_s: float = 2.0
    approach_s: float = 1.0

    def problems(self) -> list[tuple[str, str]]:
        """``(key, what is wrong)`` pairs; empty if valid."""
        out = _finite(self)
        if out:
            return out
        if self.period_s <= 0.0:
            out.append(("period_s", f"must be > 0, got {self.period_s!r}"))
        if not 0.0 < self.duty < 1.0:
            out.append(("duty", f"must be in (0, 1), got {self.duty!r}"))
        room = min(self.duty, 1.0 - self.duty) * self.period_s
        if self.rise_s < 0.0 or (self.period_s > 0.0 and self.rise_s > room):
            out.append(("rise_s", f"must be in 0..{room:.6g} s (the shorter part of a period)"))
        if self.approach_s < 0.0:
            out.append(("approach_s", f"must be >= 0, got {self.approach_s!r}"))
        if self.start_s < self.approach_s:
            out.append(("start_s", f"must be >= approach_s ({self.approach_s!r} s)"))
        return out

    def profile(self, t: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """``(s_start, s_target, pulse)`` weights by time (see :class:`TaskTrajectory`)."""
        s = _blend(t, 0.0, self.approach_s)
        n = np.floor((t - self.start_s) / self.period_s)
        phase = t - self.start_s - n * self.period_s
        up = _blend(phase, 0.0, self.rise_s)
        down = _blend(phase, self.duty * self.period_s, self.rise_s)
        pulse = np.where(t >= self.start_s, up - down, 0.0)
        return 1.0 - s, s, pulse

    @property
    def target(self) -> NDArray[np.float64]:
        """The base pose."""
        return np.array([self.base_x_m, self.base_z_m, self.base_phi_rad])

    @property
    def amplitude(self) -> NDArray[np.float64]:
        """δx₀ of a pulse."""
        return np.array([self.amplitude_x_m, self.amplitude_z_m, self.amplitude_phi_rad])


KINDS: dict[str, type] = {LineSpec.kind: LineSpec, TaskPulseSpec.kind: TaskPulseSpec}


class TaskTrajectory:
    """The nominal x₀ by tick, given the pose at the first sample:
    ``x₀ = w_start · x_start + w_target · target + pulse · amplitude`` (``t = k · dt``)."""

    def __init__(self, spec: LineSpec | TaskPulseSpec, dt_s: float, n_ticks: int) -> None:
        self.spec = spec
        self.dt_s = dt_s
        self.n_ticks = n_ticks
        self._w = np.column_stack(spec.profile(np.arange(n_ticks + 2) * dt_s))

    def at(self, tick: int, start: NDArray[np.float64]) -> NDArray[np.float64]:
        """x₀ at ``tick`` (held after the run's end)."""
        w = self._w[min(max(tick, 0), len(self._w) - 1)]
        return w[0] * start + w[1] * self.spec.target + w[2] * self.spec.amplitude


# --------------------------------------------------------------------------- the app


class BackhoeApp:
    """Joint angles and load-pin forces in; the three spool commands out (eq 25, 33)."""

    sensor_messages = SENSOR_MESSAGES
    command_message = COMMAND_MESSAGE
    status_message = "ControllerStatus"
    actuator_status_message = "ValveStatus"

    def __init__(
        self,
        spec: BackhoeControllerSpec,
        model: BackhoeModel,
        trajectory: TaskTrajectory,
    ) -> None:
        self.spec = spec
        self.model = model
        self.trajectory = trajectory
        self.law = TaskImpedanceLaw(spec.impedance)
        self.loops = [PositionLoop(spec.position) for _ in CYLINDERS]
        self._start: NDArray[np.float64] | None = None
        self._q0: dict[int, NDArray[np.float64]] = {}

    @property
    def mode(self) -> str:
        return "IMPEDANCE" if self.spec.mode is ControlMode.IMPEDANCE else "POSITION"

    def _nominal(self, tick: int, q: NDArray) -> NDArray[np.float64] | None:
        """q₀ at ``tick`` (inverse kinematics of x₀, warm-started from the tick before)."""
        if tick not in self._q0:
            guess = self._q0.get(tick - 1, q)
            assert self._start is not None
            sol = self.model.inverse(self.trajectory.at(tick, self._start), guess)
            if sol is None:
                return None
            self._q0[tick] = sol
            self._q0.pop(tick - 3, None)
        return self._q0[tick]

    def step(self, tick: int, sensors: Mapping[str, Mapping[str, float]]) -> AppOutput:
        def read(message: str, signal: str) -> NDArray[np.float64]:
            return np.array(
                [float(sensors[f"{c.capitalize()}{message}"][signal]) for c in CYLINDERS]
            )

        q = read("Joint", "Angle")
        ext = read("Sensors", "Extension")
        if self.spec.force_source == "pressures":
            f = read("Pressures", "PressureA") * self.spec.bore_areas_m2
            f = f - read("Pressures", "PressureB") * self.spec.annulus_areas_m2
        else:
            f = read("Sensors", "LoadPinForce")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(f)) and np.all(np.isfinite(ext))):
            return self._fault()
        pose = self.model.pose(q)
        if self._start is None:
            self._start = pose.x.copy()
            self._q0[tick - 1] = q.copy()
        q0s = [self._nominal(k, q) for k in (tick - 1, tick, tick + 1)]
        if any(v is None or abs(np.linalg.det(pose.j_r)) < 1e-9 for v in q0s):
            return self._fault()
        l0s = [self.model.extensions(v) for v in q0s if v is not None]
        l0, l0_dd = l0s[1], (l0s[2] - 2.0 * l0s[1] + l0s[0]) / self.spec.impedance.dt_s**2
        out = self.law.update(pose, l0, l0_dd, f)
        l_d = out.l_d if self.spec.mode is ControlMode.IMPEDANCE else l0
        u = np.array(
            [
                loop.update(float(a), float(b))
                for loop, a, b in zip(self.loops, l_d, ext, strict=True)
            ]
        )
        x0 = self.trajectory.at(tick, self._start)
        f_xe = np.linalg.solve(pose.j.T, pose.gravity_n - f)  # eq 19 at rest: J⁻ᵀ(J_cᵀg − f)
        internals: dict[str, float | int | bool | str] = {"condition": out.condition}
        for i, name in enumerate(TASK):
            unit = _TASK_UNITS[i]
            internals[f"x0_{name}_{unit}"] = float(x0[i])
            internals[f"x_{name}_{unit}"] = float(pose.x[i])
            internals[f"fxe_{name}_{'n_m' if name == 'phi' else 'n'}"] = float(f_xe[i])
        for i, c in enumerate(CYLINDERS):
            internals |= {
                f"l0_{c}_m": float(l0[i]),
                f"l_{c}_m": float(ext[i]),
                f"l_d_{c}_m": float(l_d[i]),
                f"y_{c}_m": float(out.y[i]),
                f"force_{c}_n": float(f[i]),
                f"gravity_{c}_n": float(pose.gravity_n[i]),
                f"u_{c}_v": float(u[i]),
            }
        return AppOutput(
            command={SPOOL_SIGNALS[c]: float(u[i]) for i, c in enumerate(CYLINDERS)},
            ok=True,
            internals=internals,
        )

    def _fault(self) -> AppOutput:
        for loop in self.loops:
            loop.reset()
        self.law.reset()
        return AppOutput(command=None, ok=False, internals={"condition": math.nan})


# --------------------------------------------------------------------------- configuration

#: The machine's pin triangles and cylinders as its drawings give them: the defaults of the
#: ``[controller]`` keys named ``<cylinder>_<key>`` (the same names and values as the
#: backhoe plant's parameters, plant_fmu/backhoe/README.md; a test holds them equal).
MACHINE_DEFAULTS: dict[str, dict[str, float]] = {
    "boom": {
        "base_pin_x_m": -0.08,
        "base_pin_z_m": -0.44,
        "rod_pin_x_m": 1.43,
        "rod_pin_z_m": -0.14,
        "retracted_length_m": 1.15,
        "bore_diameter_m": 0.095,
        "rod_diameter_m": 0.055,
    },
    "stick": {
        "base_pin_x_m": -1.35,
        "base_pin_z_m": 0.48,
        "rod_pin_x_m": -0.39,
        "rod_pin_z_m": 0.21,
        "retracted_length_m": 1.15,
        "bore_diameter_m": 0.080,
        "rod_diameter_m": 0.045,
    },
    "bucket": {
        "base_pin_x_m": -1.16,
        "base_pin_z_m": 0.22,
        "rod_pin_x_m": -0.18,
        "rod_pin_z_m": 0.32,
        "retracted_length_m": 0.95,
        "bore_diameter_m": 0.070,
        "rod_diameter_m": 0.040,
    },
}

#: Target impedance defaults, per task coordinate (x, z: §5.3's design, ω_n = 30 rad/s and
#: ζ = 0.7 against K_e = 2.5e5 N/m; φ: ω_n ≈ 16 rad/s, ζ = 0.7, free). M_D exceeds the arm's
#: task-space inertia J_R⁻ᵀ D J_R⁻¹ at the digging poses (§4.2; checked at every sample).
TARGET_DEFAULTS: dict[str, float] = {
    "m_d_x_kg": 388.9,
    "m_d_z_kg": 388.9,
    "m_d_phi_kg_m2": 150.0,
    "b_d_x_n_s_per_m": 1.61e4,
    "b_d_z_n_s_per_m": 1.61e4,
    "b_d_phi_n_m_s_per_rad": 3430.0,
    "k_d_x_n_per_m": 1.0e5,
    "k_d_z_n_per_m": 1.0e5,
    "k_d_phi_n_m_per_rad": 4.0e4,
    "f_xe0_x_n": 0.0,
    "f_xe0_z_n": 0.0,
    "f_xe0_phi_n_m": 0.0,
}

#: Each cylinder's position-loop pole a_i (1/s) of P_i = a_i/(s + a_i), P̂⁻¹ = 1 + s/a_i.
#: The stick's is eq 35's (4.55 1/s); the boom's and bucket's valves are sized with their
#: bores so that they move at the stick's speed per volt, hence the same pole with the same
#: gains. ``python -m bench.stability --identify`` fits all three from a position-mode run
#: (controller.identify.first_order_pole, as §5.1 does): boom 4.30, bucket 4.58 1/s; the
#: stick 8.9 1/s from the 7 mm it moves in that run (the valve's overlap dominates such small
#: steps), so the default stays eq 35's (docs/stability.md).
POLE_DEFAULTS: dict[str, float] = {f"pole_{c}_per_s": 4.55 for c in CYLINDERS}


@dataclass(frozen=True)
class BackhoeControllerSpec:
    """``[controller]``: the law, its target impedance, and what the controller knows.

    Attributes
    ----------
    nominal_urdf : Path
        The arm's nominal URDF (``package:path`` or relative to the scenario).
    mode : ControlMode
        ``IMPEDANCE`` (eq 25) or ``POSITION`` (l_d = l₀).
    impedance : TaskImpedanceParams
        M_D, B_D, K_D (``m_d_x_kg`` …), f_xe0 (``f_xe0_x_n`` …), the poles (``pole_boom_per_s`` …).
    position : PositionLoopParams
        The PD of each cylinder (eq 33–34), the same gains for the three.
    joints : tuple of str
        The boom, stick and bucket joints of the URDF (``boom_joint`` …).
    tip_frame : str
        The bucket tip's frame.
    triangles : tuple of PinTriangle
        Each cylinder's pin triangle (``<c>_base_pin_x_m`` …).
    bore_areas_m2, annulus_areas_m2 : (3,) arrays
        Each cylinder's piston and annulus areas (from ``<c>_bore_diameter_m``,
        ``<c>_rod_diameter_m``), m², for ``force_source = "pressures"``.
    force_source : str
        ``load_pin`` (default) or ``pressures`` (f = p_A A_bore − p_B A_annulus).
    """

    nominal_urdf: Path
    mode: ControlMode
    impedance: TaskImpedanceParams
    position: PositionLoopParams
    joints: tuple[str, ...]
    tip_frame: str
    triangles: tuple[PinTriangle, ...]
    bore_areas_m2: NDArray[np.float64]
    annulus_areas_m2: NDArray[np.float64]
    force_source: str = "load_pin"
    values: Mapping[str, Any] = dataclasses.field(default_factory=dict, repr=False)

    def model(self) -> BackhoeModel:
        """The arm's model from the nominal URDF and the pin triangles."""
        return BackhoeModel(self.nominal_urdf, self.joints, self.tip_frame, self.triangles)


_POSITION_DEFAULTS = PositionLoopParams()


def _schema() -> dict[str, Key]:
    out: dict[str, Key] = {
        "mode": Key(str, "impedance", one_of("position", "impedance")),
        "nominal_urdf": Key(str, REQUIRED),
        "tip_frame": Key(str, "bucket_tip"),
        "force_source": Key(str, "load_pin", one_of(*FORCE_SOURCES)),
        **{f"{c}_joint": Key(str, f"{c}_pivot") for c in CYLINDERS},
    }
    for key, value in TARGET_DEFAULTS.items():
        out[key] = Key(float, value, None if key.startswith("f_xe0") else gt0)
    for key, value in POLE_DEFAULTS.items():
        out[key] = Key(float, value, gt0)
    out |= {
        "kp_v_per_m": Key(float, _POSITION_DEFAULTS.kp_v_per_m, gt0),
        "kv_v_s_per_m": Key(float, _POSITION_DEFAULTS.kv_v_s_per_m, ge0),
        "us_extend_v": Key(float, _POSITION_DEFAULTS.us_extend_v, ge0),
        "us_retract_v": Key(float, _POSITION_DEFAULTS.us_retract_v, le0),
        "u_limit_v": Key(float, _POSITION_DEFAULTS.u_limit_v, gt0),
    }
    for c, keys in MACHINE_DEFAULTS.items():
        for key, value in keys.items():
            positive = key.endswith(("length_m", "diameter_m"))
            out[f"{c}_{key}"] = Key(float, value, gt0 if positive else None)
    return out


def _diag(values: Mapping[str, Any], what: str) -> NDArray[np.float64]:
    keys = [k for k in TARGET_DEFAULTS if k.startswith(what)]
    return np.diag([float(values[k]) for k in keys])


def parse_controller(
    checker: Checker, raw: dict[str, Any], dt_s: float | None
) -> BackhoeControllerSpec | None:
    """``[controller]`` checked into a :class:`BackhoeControllerSpec` (None on a problem).

    ``nominal_urdf`` must exist and hold the named joints and frame; each rod must be
    thinner than its bore; each pin triangle must give a positive length at every angle.
    """
    schema = _schema()
    values = checker.keys(raw, "controller", schema)
    if set(values) != set(schema) or dt_s is None:
        return None
    for c in CYLINDERS:
        if values[f"{c}_rod_diameter_m"] >= values[f"{c}_bore_diameter_m"]:
            checker.add(
                "controller",
                f"{c}_rod_diameter_m",
                f"{values[f'{c}_rod_diameter_m']!r} m must be smaller than "
                f"{c}_bore_diameter_m ({values[f'{c}_bore_diameter_m']!r} m)",
            )
    urdf = resolve_file(values["nominal_urdf"], checker.path.parent)
    if not urdf.is_file():
        checker.add("controller", "nominal_urdf", f"no such file: {urdf}")
        return None
    triangles = tuple(
        PinTriangle(
            values[f"{c}_base_pin_x_m"],
            values[f"{c}_base_pin_z_m"],
            values[f"{c}_rod_pin_x_m"],
            values[f"{c}_rod_pin_z_m"],
            values[f"{c}_retracted_length_m"],
        )
        for c in CYLINDERS
    )
    bore = np.array([math.pi / 4 * values[f"{c}_bore_diameter_m"] ** 2 for c in CYLINDERS])
    rod = np.array([math.pi / 4 * values[f"{c}_rod_diameter_m"] ** 2 for c in CYLINDERS])
    spec = BackhoeControllerSpec(
        nominal_urdf=urdf.resolve(),
        mode=ControlMode(values["mode"]),
        impedance=TaskImpedanceParams(
            m_d=_diag(values, "m_d_"),
            b_d=_diag(values, "b_d_"),
            k_d=_diag(values, "k_d_"),
            f_xe0=np.diag(_diag(values, "f_xe0_")).copy(),
            pole_per_s=np.array([values[k] for k in POLE_DEFAULTS]),
            dt_s=dt_s,
        ),
        position=PositionLoopParams(
            kp_v_per_m=values["kp_v_per_m"],
            kv_v_s_per_m=values["kv_v_s_per_m"],
            us_extend_v=values["us_extend_v"],
            us_retract_v=values["us_retract_v"],
            u_limit_v=values["u_limit_v"],
            dt_s=dt_s,
        ),
        joints=tuple(values[f"{c}_joint"] for c in CYLINDERS),
        tip_frame=values["tip_frame"],
        triangles=triangles,
        bore_areas_m2=bore,
        annulus_areas_m2=bore - rod,
        force_source=values["force_source"],
        values=dict(values),
    )
    try:
        spec.model()
    except (ValueError, RuntimeError) as exc:
        checker.add("controller", "nominal_urdf", str(exc))
        return None
    return spec


def parse_trajectory(checker: Checker, raw: dict[str, Any], dt_s: float | None) -> Any:
    """``[trajectory]``: ``kind`` one of :data:`KINDS` (``line``, ``pulse``), in task space."""
    spec = check_kind_table(checker, "trajectory", raw, KINDS)
    if spec is not None:
        for key, what in spec.problems():
            checker.add("trajectory", key, what)
    return spec


def with_period(controller: BackhoeControllerSpec, dt_s: float) -> BackhoeControllerSpec:
    """The configuration at control period ``dt_s``."""
    return dataclasses.replace(
        controller,
        impedance=dataclasses.replace(controller.impedance, dt_s=dt_s),
        position=dataclasses.replace(controller.position, dt_s=dt_s),
    )


def controller_to_dict(controller: BackhoeControllerSpec) -> dict[str, Any]:
    """``[controller]`` as its keys (``nominal_urdf`` resolved)."""
    out = dict(controller.values)
    out["nominal_urdf"] = str(controller.nominal_urdf)
    return out


def make_trajectory(spec: LineSpec | TaskPulseSpec, dt_s: float, n_ticks: int) -> TaskTrajectory:
    """The task-space reference by tick (from the pose at the first sample)."""
    return TaskTrajectory(spec, dt_s, n_ticks)


def make_app(scenario: Scenario) -> BackhoeApp:
    """The backhoe's control program for ``scenario``, from its ``[controller]`` only."""
    spec = scenario.controller
    assert isinstance(spec, BackhoeControllerSpec)
    return BackhoeApp(spec, spec.model(), scenario.make_trajectory())


def default_presets(scenario_name: str) -> tuple[str, ...]:
    """The figures of a backhoe run."""
    return ("backhoe_fig8",) if "pulse" in scenario_name else ("backhoe_dig",)


# --------------------------------------------------------------------------- environment


def ground_matrices(plant: Mapping[str, float]) -> dict[str, NDArray[np.float64]]:
    """The ground of eq 26 in task coordinates from the plant's parameters (the bridge's
    record of a run, or the scenario's analysis): M_e, B_e, K_e = diag(tangential, normal,
    0) (the ground holds no moment), and x_e's normal part, the ground line."""
    if not bool(plant.get("ground_enabled", 1.0)):
        zero = np.zeros((3, 3))
        return {"m_e": zero, "b_e": zero, "k_e": zero, "z_e": np.array(math.nan)}
    out = {}
    for name, (t, n) in {
        "m_e": ("ground_M_t_kg", "ground_M_n_kg"),
        "b_e": ("ground_B_t_Ns_m", "ground_B_n_Ns_m"),
        "k_e": ("ground_K_t_N_m", "ground_K_n_N_m"),
    }.items():
        out[name] = np.diag([float(plant[t]), float(plant[n]), 0.0])
    out["z_e"] = np.array(float(plant["ground_z_m"]))
    return out


# --------------------------------------------------------------------------- run figures


def _number(record: Mapping[str, str], key: str) -> float:
    """A number from a metadata record (JSON or repr text; booleans as 0/1)."""
    raw = record[key]
    try:
        value = json.loads(raw)
    except ValueError:
        value = {"True": True, "False": False}.get(raw, raw)
    return float(value)


def _run_numbers(reader: TraceReader) -> tuple[dict[str, float], dict[str, float]] | None:
    meta = reader.metadata()
    try:
        scen = meta["scenario"]
        controller = {k: _number(scen, f"controller.{k}") for k in TARGET_DEFAULTS}
        plant = {k: _number(meta["plant_parameters"], k) for k in meta["plant_parameters"]}
    except (KeyError, ValueError, TypeError):
        return None
    return controller, plant


def _aligned(reader: TraceReader) -> dict[str, NDArray[np.float64]] | None:
    """Truth (tip, ground force, contact) and internals (x₀) on common instants."""
    t_truth, _ = reader.series(TRUTH_TOPIC, "tip_x_m")
    t_int, _ = reader.series(INTERNALS_TOPIC, "x0_x_m")
    common, i_truth, i_int = np.intersect1d(t_truth, t_int, return_indices=True)
    if len(common) < 10:
        return None
    out = {"t": common}
    for name, field in (
        ("x", "tip_x_m"),
        ("z", "tip_z_m"),
        ("phi", "tip_angle_rad"),
        ("fx", "ground_force_x_N"),
        ("fz", "ground_force_z_N"),
        ("contact", "contact"),
    ):
        out[name] = reader.series(TRUTH_TOPIC, field)[1][i_truth]
    for i, name in enumerate(TASK):
        out[f"x0_{name}"] = reader.series(INTERNALS_TOPIC, f"x0_{name}_{_TASK_UNITS[i]}")[1][i_int]
    return out


def dc_check(
    data: Mapping[str, NDArray],
    controller: Mapping[str, float],
    plant: Mapping[str, float],
    window: NDArray,
) -> dict[str, float]:
    """Eq 12 in task space over the settled samples ``window`` (a mask): predicted and
    co-simulated x(0) and f_xe(0) = K_e (x_e − x(0))."""
    k_d = _diag(controller, "k_d_")
    f_xe0 = np.diag(_diag(controller, "f_xe0_"))
    ground = ground_matrices(plant)
    contact = data["contact"] > 0.5
    # x_e's tangential part: where the tip last entered the ground before the window
    starts = np.flatnonzero(contact & ~np.r_[False, contact[:-1]])
    starts = starts[starts <= np.flatnonzero(window)[0]] if window.any() else starts
    entry = float(data["x"][starts[-1]]) if len(starts) else math.nan
    x_e = np.array([entry, float(ground["z_e"]), 0.0])
    x0 = np.array([float(np.mean(data[f"x0_{n}"][window])) for n in TASK])
    measured = np.array([float(np.mean(data[n][window])) for n in TASK])
    k_e = ground["k_e"]
    predicted = dc_task_position(k_d, k_e, x0, np.nan_to_num(x_e), f_xe0)
    f_pred = k_e @ (np.nan_to_num(x_e) - predicted)
    return {
        "x0": x0,
        "predicted": predicted,
        "measured": measured,
        "force_predicted": f_pred[:2],
        "force_measured": np.array(
            [float(np.mean(data["fx"][window])), float(np.mean(data["fz"][window]))]
        ),
    }


def run_metrics(reader: TraceReader) -> dict[str, object]:
    """The figures of merit of a recorded backhoe run.

    Peak ground force and time in contact; the DC check of eq 12 in task space,
    x(0) = (K_D + K_e)⁻¹(K_D x₀ + K_e x_e − f_xe0), over the last 0.3 s of the run when the
    tip is then in the ground (K_e = diag(K_t, K_n, 0) and the ground line z_e from the
    run's plant parameters, x_e's tangential part where the tip entered); for a pulsed run
    the settled jumps δz₀, δz, δf_z at its edges against eq 12's δz/δz₀ = K_D/(K_D + K_e).
    """
    out: dict[str, object] = {}
    data = _aligned(reader)
    numbers = _run_numbers(reader)
    if data is None or numbers is None:
        return out
    controller, plant = numbers
    t = data["t"]
    contact = data["contact"] > 0.5
    dt = float(np.median(np.diff(t)))
    out["peak ground force z N"] = round(float(np.max(np.abs(data["fz"]))), 1)
    out["peak ground force x N"] = round(float(np.max(np.abs(data["fx"]))), 1)
    out["time in contact s"] = round(float(contact.sum()) * dt, 3)
    window = t > t[-1] - 0.3
    if contact[window].all():
        dc = dc_check(data, controller, plant, window)
        for i, (name, unit, scale) in enumerate((("x", "mm", 1e3), ("z", "mm", 1e3))):
            out[f"eq 12 {name}(0) predicted {unit}"] = round(scale * dc["predicted"][i], 2)
            out[f"eq 12 {name}(0) co-simulated {unit}"] = round(scale * dc["measured"][i], 2)
            out[f"eq 12 {name}(0) error {unit}"] = round(
                scale * (dc["measured"][i] - dc["predicted"][i]), 2
            )
        out["eq 12 phi(0) error mrad"] = round(1e3 * (dc["measured"][2] - dc["predicted"][2]), 2)
        out["eq 12 f_z(0) predicted N"] = round(float(dc["force_predicted"][1]), 1)
        out["eq 12 f_z(0) co-simulated N"] = round(float(dc["force_measured"][1]), 1)
    spec = reader.metadata().get("scenario", {})
    if spec.get("trajectory.kind") == "pulse":
        out |= _pulse_figures(spec, data, controller, plant)
    return out


def _pulse_figures(
    spec: Mapping[str, str],
    data: Mapping[str, NDArray],
    controller: Mapping[str, float],
    plant: Mapping[str, float],
) -> dict[str, object]:
    """Fig 8 of the backhoe: the settled jumps of z₀, z and f_z at each pulse edge."""
    try:
        start, period, duty = (
            _number(spec, f"trajectory.{k}") for k in ("start_s", "period_s", "duty")
        )
    except (KeyError, ValueError):
        return {}
    t = data["t"]
    edges = [
        e
        for n in range(int((t[-1] - start) // period) + 2)
        for e in (start + n * period, start + (n + duty) * period)
        if t[0] + 0.3 < e <= t[-1] + 1e-9
    ]
    levels = []
    for b in [*edges, t[-1] + 1e-9]:
        w = (t > b - 0.2) & (t < b - 0.01)
        if w.sum() < 3 or not (data["contact"][w] > 0.5).all():
            continue
        levels.append([float(np.mean(data[k][w])) for k in ("x0_z", "z", "fz")])
    if len(levels) < 2:
        return {}
    d = np.abs(np.diff(np.array(levels), axis=0))
    d = d[d[:, 0] > 1e-4]
    if not len(d):
        return {}
    dz0, dz, df = (float(np.mean(d[:, k])) for k in range(3))
    k_d, k_e = controller["k_d_z_n_per_m"], float(ground_matrices(plant)["k_e"][1, 1])
    return {
        "Fig 8 dz0 mm": round(1e3 * dz0, 2),
        "Fig 8 dz mm": round(1e3 * dz, 2),
        "Fig 8 df_z N": round(df, 1),
        "Fig 8 dz/dz0": round(dz / dz0, 3),
        "eq 12 dz/dz0 = 1/(1 + K_e/K_D)": round(1.0 / (1.0 + k_e / k_d), 3),
        "Fig 8 K_e = df/dz N/m": round(df / dz, -2) if dz > 0 else math.nan,
    }


# --------------------------------------------------------------------------- figures


def backhoe_dig(reader: TraceReader) -> Figure:
    """A dig: nominal and actual tip height (top), the ground's force (middle), the tip's path
    in the x-z plane against the nominal one (bottom)."""
    fig, (top, middle, bottom) = new_figure(3, sharex=False)
    for sig, text in (
        (Signal(INTERNALS_TOPIC, "x0_z_m"), "nominal $z_0$"),
        (Signal(TRUTH_TOPIC, "tip_z_m"), "tip $z$"),
        (Signal(INTERNALS_TOPIC, "x0_x_m"), "nominal $x_0$"),
        (Signal(TRUTH_TOPIC, "tip_x_m"), "tip $x$"),
    ):
        t, v = numeric(reader, sig)
        top.plot(t, v, label=text)
    top.set(xlabel="time (s)", ylabel="position (m)", title="Backhoe dig: task space")
    top.legend(loc="best", fontsize="small")
    for field, text in (
        ("ground_force_z_N", "$f_{xe,z}$ (normal)"),
        ("ground_force_x_N", "$f_{xe,x}$"),
    ):
        t, v = numeric(reader, Signal(TRUTH_TOPIC, field))
        middle.plot(t, v, label=text)
    middle.set(xlabel="time (s)", ylabel="ground force (N)")
    middle.legend(loc="best", fontsize="small")
    _, x0 = numeric(reader, Signal(INTERNALS_TOPIC, "x0_x_m"))
    _, z0 = numeric(reader, Signal(INTERNALS_TOPIC, "x0_z_m"))
    _, x = numeric(reader, Signal(TRUTH_TOPIC, "tip_x_m"))
    _, z = numeric(reader, Signal(TRUTH_TOPIC, "tip_z_m"))
    bottom.plot(x0, z0, "--", label="nominal")
    bottom.plot(x, z, label="tip")
    bottom.axhline(0.0, color="k", lw=0.8)
    bottom.set(xlabel="x (m)", ylabel="z (m)", aspect="equal")
    bottom.legend(loc="best", fontsize="small")
    return fig


def backhoe_fig8(reader: TraceReader) -> Figure:
    """Fig 8 for the backhoe: z₀ and z (top), the ground's normal force (bottom)."""
    fig, (top, bottom) = new_figure(2)
    for sig, text in (
        (Signal(INTERNALS_TOPIC, "x0_z_m"), "nominal $z_0$"),
        (Signal(TRUTH_TOPIC, "tip_z_m"), "tip $z$"),
    ):
        t, v = numeric(reader, sig)
        top.plot(t, v, label=text)
    top.set(ylabel="tip height (m)", title="Backhoe Fig 8: pulsed trajectory into the ground")
    top.legend(loc="best")
    t, f = numeric(reader, Signal(TRUTH_TOPIC, "ground_force_z_N"))
    bottom.plot(t, f, label="ground force $f_{xe,z}$")
    bottom.set(xlabel="time (s)", ylabel="force (N)")
    bottom.legend(loc="best")
    return fig


def backhoe_cylinders(reader: TraceReader) -> Figure:
    """Each cylinder's l₀, l_d and l (eq 25's modification of the nominal extensions)."""
    fig, axes = new_figure(3)
    for ax, c in zip(axes, CYLINDERS, strict=True):
        for name, text in ((f"l0_{c}_m", "$l_0$"), (f"l_d_{c}_m", "$l_d$"), (f"l_{c}_m", "$l$")):
            t, v = numeric(reader, Signal(INTERNALS_TOPIC, name))
            ax.plot(t, v, label=text)
        ax.set(ylabel=f"{c} (m)")
        ax.legend(loc="best", fontsize="small")
    axes[0].set(title="Cylinder extensions")
    axes[-1].set(xlabel="time (s)")
    return fig


#: The backhoe's figures (``hilcan trace plot --preset``).
PRESETS: dict[str, Callable[[TraceReader], Figure]] = {
    "backhoe_dig": backhoe_dig,
    "backhoe_fig8": backhoe_fig8,
    "backhoe_cylinders": backhoe_cylinders,
}


# --------------------------------------------------------------------------- stability (eq 30)


@dataclass(frozen=True)
class StabilityReport:
    """``hilcan analyze stability`` on a backhoe scenario: what to print, the numbers, the
    figure (no pyplot)."""

    text: str
    data: dict[str, Any]
    figure: Callable[[], Figure]
    stable: bool


def analysis_pose(
    scenario: Scenario, plant: Mapping[str, float], pose: tuple[float, float, float] | None = None
) -> NDArray[np.float64]:
    """The task pose to linearise at: ``pose`` if given, else eq 12's steady state at the
    trajectory's target (the line's end, the pulses' base) in the plant's ground."""
    if pose is not None:
        return np.asarray(pose, dtype=float)
    spec = scenario.controller
    target = scenario.trajectory.target
    ground = ground_matrices(plant)
    z_e = float(ground["z_e"])
    if not math.isfinite(z_e) or target[1] >= z_e:
        return target  # the target is above the ground: no contact there
    x_e = np.array([target[0], z_e, 0.0])  # the tangential anchor taken at the target
    return dc_task_position(spec.impedance.k_d, ground["k_e"], target, x_e, spec.impedance.f_xe0)


def loop_parameters(
    scenario: Scenario,
    plant: Mapping[str, float],
    pose: tuple[float, float, float] | None = None,
    model_name: str = "hydraulic",
) -> tuple[TaskLoopParameters, Pose]:
    """Eq 30's numbers at a pose from a backhoe scenario and the plant's parameters.

    The controller's M_D, B_D, K_D, poles and PD gains (``[controller]``); the ground's
    M_e, B_e, K_e and the spool lag (the plant's parameters, ``plant``); J_R, J_c and D at
    the pose (the nominal URDF and pin triangles), the inverse kinematics started from the
    plant's initial joint angles; for the ``hydraulic`` model of the cylinders
    (:func:`controller.stability.task_plant`) each one's oil spring at the pose
    (:func:`oil_stiffness`) and seal friction linearised at rest (:func:`seal_damping`).
    """
    from controller.stability import TaskLoopParameters

    spec = scenario.controller
    model = spec.model()
    x = analysis_pose(scenario, plant, pose)
    guess = np.array([float(plant.get(f"{c}_q_init_rad", 0.0)) for c in CYLINDERS])
    q = model.inverse(x, guess)
    if q is None:
        from hilcan.errors import ConfigError

        raise ConfigError(f"{scenario.path}: the pose {x.tolist()} is out of the arm's reach")
    at = model.pose(q)
    ground = ground_matrices(plant)
    imp, pos = spec.impedance, spec.position
    params = TaskLoopParameters(
        j_r=at.j_r,
        j_c=at.j_c,
        d=at.d,
        m_d=imp.m_d,
        b_d=imp.b_d,
        k_d=imp.k_d,
        m_e=ground["m_e"],
        b_e=ground["b_e"],
        k_e=ground["k_e"],
        tau_s=imp.tau_s,
        pole_per_s=imp.pole_per_s,
        kp_v_per_m=np.full(3, pos.kp_v_per_m),
        kv_v_s_per_m=np.full(3, pos.kv_v_s_per_m),
        valve_lag_s=float(plant["spool_time_constant_s"]),
        dt_s=imp.dt_s,
        plant=model_name,
        hydraulic_stiffness_n_per_m=oil_stiffness(plant, at.l),
        cylinder_damping_n_s_per_m=seal_damping(plant),
    )
    return params, at


def seal_damping(plant: Mapping[str, float]) -> NDArray[np.float64]:
    """Each cylinder's seal friction linearised at rest, N·s/m: the viscous part plus the
    slope of the smoothed Coulomb part, F_c/v_ε (the plant's friction is
    F_c tanh(v/v_ε) + c_v v): what small oscillations about a settled pose see."""
    eps = float(plant["friction_v_eps_m_s"])
    return np.array(
        [
            float(plant[f"{c}_friction_viscous_Ns_m"])
            + float(plant[f"{c}_friction_coulomb_N"]) / eps
            for c in CYLINDERS
        ]
    )


def oil_stiffness(plant: Mapping[str, float], l_m: NDArray[np.float64]) -> NDArray[np.float64]:
    """Each cylinder's oil spring at extensions ``l_m``, N/m: k_h = β (A_A²/V_A + A_B²/V_B),
    V_A = V_A0 + A_A l, V_B = V_B0 + A_B (stroke − l) (the plant's chambers and hoses)."""
    beta = float(plant["bulk_modulus_Pa"])
    out = []
    for c, l in zip(CYLINDERS, l_m, strict=True):
        a_a = math.pi / 4 * float(plant[f"{c}_bore_diameter_m"]) ** 2
        a_b = a_a - math.pi / 4 * float(plant[f"{c}_rod_diameter_m"]) ** 2
        v_a = float(plant[f"{c}_dead_volume_A_m3"]) + a_a * float(l)
        v_b = float(plant[f"{c}_dead_volume_B_m3"]) + a_b * (
            float(plant[f"{c}_stroke_m"]) - float(l)
        )
        out.append(beta * (a_a**2 / v_a + a_b**2 / v_b))
    return np.array(out)


def _fmt(x: float, unit: str = "", digits: int = 4) -> str:
    return "none (inf)" if math.isinf(x) else f"{x:.{digits}g}{unit}"


def result_dict(result: TaskStabilityResult) -> dict[str, Any]:
    """A verdict as plain numbers."""
    m = result.margins
    z = result.dominant_pole
    return {
        "stable": result.stable,
        "condition_holds": result.condition_holds,
        "condition_eigenvalues": result.condition.tolist(),
        "encirclements_cw": result.encirclements,
        "open_loop_unstable_poles": result.open_loop_unstable,
        "closed_loop_unstable_poles": result.closed_loop_unstable,
        "gain_margin": m.gain,
        "gain_margin_dB": m.gain_db,
        "gain_margin_rad_s": m.gain_rad_s,
        "phase_margin_deg": m.phase_deg,
        "phase_margin_rad_s": m.phase_rad_s,
        "dominant_pole": None if z is None else [z.real, z.imag],
        "dominant_pole_abs": None if z is None else abs(z),
        "dominant_Hz": result.dominant_hz,
    }


def nonlinear_verdict(
    scenario: Scenario,
    plant: Mapping[str, float],
    p: TaskLoopParameters,
    result: TaskStabilityResult,
) -> tuple[str, LimitCycle | None, float]:
    """The extended verdict on eq 30: the valves' nonlinearities by their describing function.

    Each valve's chain (the PD of eq 33 with its deadband compensation u_s of eq 34, the
    saturation, the spool lag and overlap: :class:`controller.describing.ValveChain`, the
    three alike) enters eq 30's loop at its own cylinder's tracking-error amplitude, and each
    seal's friction by its describing function at its cylinder's velocity amplitude
    (:func:`controller.describing.task_harmonic_balance_per_cylinder`: the relative
    amplitudes are the critical locus's eigenvector, iterated to a fixed point and continued
    from the neighbouring amplitudes' fixed points, the one that crosses highest kept). When the
    condition M_D > J_R⁻ᵀ D J_R⁻¹ fails, A₁⁻¹ itself is unstable: "unstable", whatever the
    valves do.

    Returns
    -------
    tuple
        The verdict ("stable", "unstable", "limit cycle"), the limit cycle it refers to (or
        None) and the largest loop gain at a phase crossover.
    """
    from controller.describing import (
        SealFriction,
        ValveChain,
        task_harmonic_balance_per_cylinder,
        verdict,
    )

    if not result.condition_holds:
        return "unstable", None, math.inf
    pos = scenario.controller.position
    overlap = [
        (float(plant[f"{c}_deadband_pos_V"]), float(plant[f"{c}_deadband_neg_V"]))
        for c in CYLINDERS
    ]
    if len(set(overlap)) != 1:
        from hilcan.errors import ConfigError

        raise ConfigError(
            f"{scenario.path}: the describing-function analysis takes the three valves alike; "
            f"their overlaps differ: {overlap}"
        )
    chain = ValveChain(
        kp_v_per_m=pos.kp_v_per_m,
        kv_v_s_per_m=pos.kv_v_s_per_m,
        us_extend_v=pos.us_extend_v,
        us_retract_v=pos.us_retract_v,
        u_limit_v=min(pos.u_limit_v, float(plant["u_sat_V"])),
        spool_lag_s=float(plant["spool_time_constant_s"]),
        overlap_pos_v=overlap[0][0],
        overlap_neg_v=overlap[0][1],
        velocity_gain_m_per_s_per_v=float(p.velocity_gain_m_per_s_per_v[0]),
        dt_s=p.dt_s,
    )
    friction = SealFriction(
        coulomb_n=np.array([float(plant[f"{c}_friction_coulomb_N"]) for c in CYLINDERS]),
        viscous_n_s_per_m=np.array([float(plant[f"{c}_friction_viscous_Ns_m"]) for c in CYLINDERS]),
        v_eps_m_s=float(plant["friction_v_eps_m_s"]),
    )
    hb = task_harmonic_balance_per_cylinder(chain, p, friction)
    v, cycle = verdict(hb)
    return v, cycle, float(hb.crossover_gain.max())


def stability(
    scenario: Scenario, plant: Mapping[str, float], pose: tuple[float, float, float] | None = None
) -> StabilityReport:
    """Eq 30 on a backhoe scenario (``hilcan analyze stability``): the condition
    M_D > J_R⁻ᵀ D J_R⁻¹ first, then the multivariable Nyquist verdict of the sampled loop
    (and of eq 30 in ``s``), margins of the characteristic loci, the plot."""
    from controller.stability import analyse_task

    p, at = loop_parameters(scenario, plant, pose)
    sampled = analyse_task(p)
    continuous = analyse_task(p, discrete=False)
    lines = [
        f"scenario: {scenario.path}",
        f"pose (eq 30 linearised at): tip x = {at.x[0]:.4g} m, z = {at.x[1]:.4g} m, "
        f"phi = {at.x[2]:.4g} rad; q = {np.round(at.q, 4).tolist()} rad",
        f"target (15): M_D = {np.diag(p.m_d).tolist()}, B_D = {np.diag(p.b_d).tolist()}, "
        f"K_D = {np.diag(p.k_d).tolist()} (x, z, phi); poles a = {p.pole_per_s.tolist()} 1/s",
        f"ground (26): K_e = {np.diag(p.k_e).tolist()}, B_e = {np.diag(p.b_e).tolist()}, "
        f"M_e = {np.diag(p.m_e).tolist()}; spool lag {p.valve_lag_s:g} s; sampled at "
        f"{1.0 / p.dt_s:g} Hz (ZOH)",
    ]
    ok = "holds" if sampled.condition_holds else "VIOLATED"
    lines.append(
        f"condition M_D > J_R^-T D J_R^-1: {ok} (eigenvalues of the difference "
        f"{np.round(sampled.condition, 2).tolist()})"
    )
    verdict = "STABLE" if sampled.stable else "UNSTABLE"
    lines.append(
        f"verdict: {verdict} (det[I + Q A1^-1 A3]: N = {sampled.encirclements} clockwise "
        f"encirclements of 0, P = {sampled.open_loop_unstable} unstable open-loop poles, "
        f"Z = N + P = {sampled.encirclements + sampled.open_loop_unstable}; closed-loop poles "
        f"outside the unit circle: {sampled.closed_loop_unstable})"
    )
    m = sampled.margins
    lines.append(
        f"gain margin: {_fmt(m.gain)} ({_fmt(m.gain_db, ' dB', 3)}) at "
        f"{_fmt(m.gain_rad_s, ' rad/s')}; phase margin: {_fmt(m.phase_deg, ' deg', 3)} at "
        f"{_fmt(m.phase_rad_s, ' rad/s')} (characteristic loci)"
    )
    z = sampled.dominant_pole
    assert z is not None
    lines.append(
        f"slowest-decaying closed-loop pole: |z| = {abs(z):.4f} at {sampled.dominant_hz:.3g} Hz"
    )
    c = "stable" if continuous.stable else "unstable"
    lines.append(
        f"eq 30 in s (no sampling): {c}, N = {continuous.encirclements}, "
        f"P = {continuous.open_loop_unstable}"
    )
    extended, cycle, r_max = nonlinear_verdict(scenario, plant, p, sampled)
    if extended == "limit cycle" and cycle is not None:
        text = (
            f"limit cycle predicted: ~{cycle.hz:.0f} Hz, amplitude {1e3 * cycle.amplitude_m:.2g} mm"
        )
    elif extended == "stable" and cycle is not None:
        text = f"stable (disturbances beyond {1e3 * cycle.amplitude_m:.2g} mm would grow)"
    else:
        text = extended
    lines.append(
        "with the valves' nonlinearities (describing function of u_s, saturation, spool lag "
        "and overlap, each cylinder at its own amplitude; seal friction by its describing "
        f"function): {text} (largest loop gain at a phase crossover {r_max:.3g}; > 1 grows)"
    )
    data = {
        "scenario": str(scenario.path),
        "pose": {"x": at.x.tolist(), "q": at.q.tolist()},
        "sampled": result_dict(sampled),
        "continuous": result_dict(continuous),
        "describing_function": {
            "verdict": extended,
            "text": text,
            "largest_crossover_gain": r_max,
            "limit_cycle": None
            if cycle is None
            else {
                "stable": cycle.stable,
                "Hz": cycle.hz,
                "tracking_error_amplitude_m": cycle.amplitude_m,
            },
        },
    }

    def figure() -> Figure:
        return nyquist_figure(
            {f"sampled at {1.0 / p.dt_s:g} Hz": sampled, "eq 30 in s": continuous},
            title=f"{scenario.name}: det[I + Q A1^-1 A3] at x = {np.round(at.x, 3).tolist()}",
        )

    return StabilityReport(text="\n".join(lines), data=data, figure=figure, stable=sampled.stable)


def nyquist_figure(results: Mapping[str, TaskStabilityResult], title: str = "") -> Figure:
    """det[I + L] around the origin (left; solid ω ≥ 0, dashed its mirror) and the
    characteristic loci around −1 (right)."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    fig = Figure(figsize=(11.0, 5.4), layout="constrained")
    det_ax, loci_ax = fig.subplots(1, 2)
    for (label, res), color in zip(results.items(), ("C0", "C1"), strict=False):
        d = res.determinant
        keep = np.abs(d) < 50.0
        verdict = "stable" if res.stable else "UNSTABLE"
        det_ax.plot(
            d.real[keep],
            d.imag[keep],
            ".",
            ms=1,
            color=color,
            label=f"{label}: {verdict}, N = {res.encirclements}",
        )
        det_ax.plot(d.real[keep], -d.imag[keep], ".", ms=0.5, color=color, alpha=0.4)
        for k, branch in enumerate(res.loci.T):
            near = np.abs(branch) < 5.0
            loci_ax.plot(
                branch.real[near],
                branch.imag[near],
                ".",
                ms=1,
                color=color,
                label=label if k == 0 else None,
            )
            loci_ax.plot(branch.real[near], -branch.imag[near], ".", ms=0.5, color=color, alpha=0.4)
    det_ax.plot([0.0], [0.0], "r+", ms=14, mew=2, label="0")
    loci_ax.plot([-1.0], [0.0], "r+", ms=14, mew=2, label="−1")
    loci_ax.add_patch(Circle((0.0, 0.0), 1.0, fill=False, color="0.6", ls=":", lw=0.8))
    for ax, what in ((det_ax, "det[I + L] (eq 30)"), (loci_ax, "characteristic loci of L")):
        ax.set_aspect("equal")
        ax.axhline(0, color="0.7", lw=0.5)
        ax.axvline(0, color="0.7", lw=0.5)
        ax.grid(True, alpha=0.3)
        ax.set(xlabel="Re", ylabel="Im", title=what)
        ax.legend(loc="lower left", fontsize=8)
    loci_ax.set_xlim(-3, 3)
    loci_ax.set_ylim(-3, 3)
    fig.suptitle(title or "Multivariable Nyquist plot of eq 30")
    return fig
