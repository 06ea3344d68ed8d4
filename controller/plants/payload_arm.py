"""The payload arm's control program: Aghili's impedance control of a manipulator carrying a
heavy payload, on the ``payload_arm`` CAN FD protocol (or its classic CAN fallback,
``payload_arm_classic``: a scenario's ``[run] protocol = "classic"``; the same signals in
nine sensor frames and a command set of three frames, see :data:`PROTOCOLS`).

Task space is the payload frame {C} (origin at the payload's centre of mass, axes fixed in
the payload): ν = col(v, ω) = J(q) q̇ with J the frame's body Jacobian, so L = 1 in eq (1)
and, with K_d = 0 and x_d ≡ 0, the target impedance (6) needs no orientation
representation (a K_d ≠ 0 acts on the small-angle error log(R_dᵀR), see :func:`pose_error`).

Everything the controller knows comes from its ``[controller]`` section: the arm's nominal
URDF (relative to the scenario; the link named ``payload_link`` is dropped from it: the
arm's model M_m is the manipulator alone), the sensor frame, and the payload's declared
mass, inertia and centre of mass (in the sensor frame). Per sample:

    f_s       the sensor's wrench moved from the sensor frame to {C}
    M_m, h_m  = J⁻ᵀ M'_m J⁻¹,  J⁻ᵀ h'_m − M_m J̇q̇          (Appendix I)
    M_p, h_p  eq (3a), (3b) with L = 1                      (declared payload)
    proposed: u = (M_t − Γ M_p)(ẍ_d − M_d⁻¹(D_d ė + K_d e)) + h_t − Γ (f_s + h_p)   (8a)
              Γ = 1 − M_m M_d⁻¹ (1 − M_p M_d⁻¹)⁻¹                                    (8b)
    conventional: (8a) with M_p ≡ 0 (h_p ≡ 0 too), the sensor tared at the first sample
              (its static weight reading removed): apparent inertia M_d + M_p
    inner/outer loops (14)-(18): ẍ* from the outer loop (14a), M_Δ ẍ* + h_Δ = f_s, the
              estimate f*_ext (16), the inner loop (18) u = M_t ẍ* + h_t − f*_ext
              + M_t (G_d (ẋ* − ẋ) + G_p (x* − x)), ẋ* and x* − x integrated per sample
    τ = Jᵀ u

That is ``form = "printed"``. It needs f_s of the same instant as the acceleration it
cancels; the sampled sensor is one period old, and with the UR10's light wrist (the loop
M_t⁻¹ΓM_p has eigenvalues up to 0.999) the printed proposed law overshoots ~1.9x and the
printed conventional one diverges. The default ``form = "sampled"`` realises each law's closed
loop with f_ext estimated from (2) at the last sample, f̂ = f_s + h_p + M_p ẍ (ẍ from the
differenced encoder speeds of the last period): proposed, (7b) u = M_t(a* + M_d⁻¹f̂) + h_t − f̂
(whose closed loop is (8a)'s); conventional, the closed loop (8) with M_p ≡ 0 gives,
(M_d + M_p)ẍ = M_d a* + f_ext − (h_p − h_p,0); inner/outer, f̂ in place of (16), whose outer
loop (14a) is then the target (13) itself, M_d ẍ* + h_d = f̂ (:func:`sampled_inner_outer`).

A configuration whose M_d makes 1 − M_p M_d⁻¹ singular, (10)–(12), is refused. The run's
summary reports ‖Δ_m‖ of (22) at the initial pose and κ of (24)/(32) for the inner-loop gains
``g_p_1_s2``, ``g_d_1_s`` (the condition is sufficient and, as the paper says, conservative).
"""

from __future__ import annotations

import dataclasses
import math
import xml.etree.ElementTree as ET
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
import pinocchio as pin
import scipy.linalg
from numpy.typing import NDArray

from can_bridge.tomlcheck import REQUIRED, Checker, Key, check_kind_table, gt0, one_of
from can_bridge.trace.plots import Signal, new_figure, numeric
from can_bridge.trace.writer import INTERNALS_TOPIC, TRUTH_TOPIC
from controller.app import AppOutput

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from can_bridge.scenario import Scenario
    from can_bridge.trace import TraceReader

__all__ = [
    "PROTOCOLS",
    "SENSOR_MESSAGES",
    "ArmModel",
    "HoldSpec",
    "PayloadApp",
    "PayloadControllerSpec",
    "conventional_law",
    "impedance_problems",
    "kappa",
    "make_app",
    "proposed_law",
    "target_velocity",
]

SENSOR_MESSAGES = ("ArmJoints", "WristWrench")
#: The messages of each of the plant's protocols (by DBC name): the sensor set and the
#: command set. The classic fallback carries two 20-bit signals per 8-byte frame.
PROTOCOLS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "payload_arm": (SENSOR_MESSAGES, ("TorqueCommand",)),
    "payload_arm_classic": (
        tuple(f"{kind}{pair}" for kind in ("ArmAngles", "ArmSpeeds") for pair in ("12", "34", "56"))
        + tuple(f"WristWrench{n}" for n in (1, 2, 3)),
        tuple(f"TorqueCommand{pair}" for pair in ("12", "34", "56")),
    ),
}
LAWS = ("proposed", "conventional", "inner_outer")
FORMS = ("sampled", "printed")
AXES = ("x", "y", "z")
VELOCITY_NAMES = tuple(f"v_{a}_m_s" for a in AXES) + tuple(f"w_{a}_rad_s" for a in AXES)
WRENCH_NAMES = tuple(f"f_{a}_n" for a in AXES) + tuple(f"m_{a}_n_m" for a in AXES)
#: |1 − λ_i(M_p M_d⁻¹)| below this is treated as the singular case of (10)–(11).
SINGULAR_TOL = 1e-3


# --------------------------------------------------------------------------- the law


def payload_inertia(mass_kg: float, inertia_kg_m2: NDArray) -> NDArray:
    """M_p of eq (3a) with L = 1: diag(m_p 1₃, I_p), 6×6."""
    out = np.zeros((6, 6))
    out[:3, :3] = mass_kg * np.eye(3)
    out[3:, 3:] = inertia_kg_m2
    return out


def payload_bias(
    mass_kg: float, inertia_kg_m2: NDArray, nu: NDArray, gravity_c: NDArray
) -> NDArray:
    """h_p of eq (3b) with L = 1, in {C}: col(m_p(ω×v − g_C), ω×I_pω).

    ``gravity_c`` is the gravity acceleration in {C} (m/s²), so −m_p g_C is the weight's
    share of h_p (the paper writes it m_p g Rᵀk with k along gravity's opposite).
    """
    v, w = nu[:3], nu[3:]
    return np.concatenate([mass_kg * (np.cross(w, v) - gravity_c), np.cross(w, inertia_kg_m2 @ w)])


def proposed_law(
    m_m: NDArray,
    h_m: NDArray,
    m_p: NDArray,
    h_p: NDArray,
    m_d: NDArray,
    a_star: NDArray,
    f_s: NDArray,
) -> tuple[NDArray, NDArray]:
    """Eq (8a)-(8b): the task-space input u and Γ.

    ``a_star`` is ẍ_d − M_d⁻¹(D_d ė + K_d e); ``f_s`` the sensor wrench in {C}.
    """
    eye = np.eye(len(h_m))
    m_d_inv = np.linalg.inv(m_d)
    gamma = eye - m_m @ m_d_inv @ np.linalg.inv(eye - m_p @ m_d_inv)  # (8b)
    m_t, h_t = m_m + m_p, h_m + h_p  # (5b), (5c)
    u = (m_t - gamma @ m_p) @ a_star + h_t - gamma @ (f_s + h_p)  # (8a)
    return u, gamma


def conventional_law(
    m_m: NDArray, h_m: NDArray, m_d: NDArray, a_star: NDArray, f_s: NDArray
) -> NDArray:
    """Eq (8a) with M_p ≡ 0 (and so h_p ≡ 0): u = M_m a* + h_m − (1 − M_m M_d⁻¹) f_s."""
    eye = np.eye(len(h_m))
    return m_m @ a_star + h_m - (eye - m_m @ np.linalg.inv(m_d)) @ f_s


def sampled_estimate(f_s: NDArray, h_p: NDArray, m_p: NDArray, xdd_last: NDArray) -> NDArray:
    """f_ext from (2) at the last sample: f_s + h_p + M_p ẍ, with ẍ the payload's
    acceleration over the last sample period (differenced encoder speeds)."""
    return f_s + h_p + m_p @ xdd_last


def sampled_proposed(
    m_t: NDArray, h_t: NDArray, m_d: NDArray, a_star: NDArray, f_hat: NDArray
) -> NDArray:
    """(7b) with the sampled estimate: u = M_t (a* + M_d⁻¹ f̂) + h_t − f̂. With f̂ = f_ext it
    is (8a)-(8b) (they are (7b) with (7a) substituted): M_d (ẍ − a*) = f_ext."""
    return m_t @ (a_star + np.linalg.solve(m_d, f_hat)) + h_t - f_hat


def sampled_conventional(
    m_t: NDArray,
    h_t: NDArray,
    m_p: NDArray,
    m_d: NDArray,
    a_star: NDArray,
    f_hat: NDArray,
    bias: NDArray,
) -> NDArray:
    """The closed loop (8) with M_p ≡ 0 gives, (M_d + M_p) ẍ = M_d a* + f_ext − bias (its
    apparent inertia; ``bias`` is the payload's h_p less its tared value), with the sampled
    estimate: u = M_t ẍ_c + h_t − f̂."""
    xdd = np.linalg.solve(m_d + m_p, m_d @ a_star + f_hat - bias)
    return m_t @ xdd + h_t - f_hat


def external_force_estimate(
    m_p: NDArray, h_p: NDArray, m_d: NDArray, a_star: NDArray, f_s: NDArray
) -> NDArray:
    """Eq (7a) with x_d ≡ 0: f_ext = (1 − M_p M_d⁻¹)⁻¹ (f_s + h_p + M_p a*)."""
    eye = np.eye(len(h_p))
    return np.linalg.solve(eye - m_p @ np.linalg.inv(m_d), f_s + h_p + m_p @ a_star)


def inner_outer_law(
    m_t: NDArray,
    h_t: NDArray,
    m_p: NDArray,
    h_p: NDArray,
    m_d: NDArray,
    h_d: NDArray,
    f_s: NDArray,
    velocity_error: NDArray,
    position_error: NDArray,
    g_p_1_s2: float,
    g_d_1_s: float,
) -> tuple[NDArray, NDArray, NDArray]:
    """The inner/outer-loop form (13)-(18): the input u, the outer loop's acceleration ẍ*
    and the external force estimate f*_ext.

    Outer loop, (14a): M_Δ ẍ* + h_Δ = f_s with M_Δ = M_d − M_p, h_Δ = h_d − h_p (the
    target (13) less the payload's dynamics (2)). The estimate (16): f*_ext =
    (1 + M_p M_Δ⁻¹) f_s + h_p − M_p M_Δ⁻¹ h_Δ. Inner loop, (18): u = M_t ẍ* + h_t − f*_ext
    + M_t (G_d (ẋ* − ẋ) + G_p (x* − x)), with ``velocity_error`` ẋ* − ẋ and
    ``position_error`` x* − x (the caller integrates ẍ* by (14b)).
    """
    m_delta = m_d - m_p
    h_delta = h_d - h_p
    xdd_star = np.linalg.solve(m_delta, f_s - h_delta)  # (14a)
    m_p_m_delta_inv = m_p @ np.linalg.inv(m_delta)
    f_ext = f_s + m_p_m_delta_inv @ f_s + h_p - m_p_m_delta_inv @ h_delta  # (16)
    return inner_loop(m_t, h_t, xdd_star, f_ext, velocity_error, position_error, g_p_1_s2, g_d_1_s)


def sampled_inner_outer(
    m_t: NDArray,
    h_t: NDArray,
    m_d: NDArray,
    h_d: NDArray,
    f_hat: NDArray,
    velocity_error: NDArray,
    position_error: NDArray,
    g_p_1_s2: float,
    g_d_1_s: float,
) -> tuple[NDArray, NDArray, NDArray]:
    """The inner/outer loops with the sampled estimate f̂ = f_s + h_p + M_p ẍ (see
    :func:`sampled_estimate`) in place of (16): the outer loop is the target (13) itself,
    M_d ẍ* + h_d = f̂ (what (14a) gives once f̂ replaces f_s + h_p + M_p ẍ*), and the inner
    loop is (18) with f̂. Returns u, ẍ*, f̂."""
    xdd_star = np.linalg.solve(m_d, f_hat - h_d)  # (13)
    return inner_loop(m_t, h_t, xdd_star, f_hat, velocity_error, position_error, g_p_1_s2, g_d_1_s)


def inner_loop(
    m_t: NDArray,
    h_t: NDArray,
    xdd_star: NDArray,
    f_ext: NDArray,
    velocity_error: NDArray,
    position_error: NDArray,
    g_p_1_s2: float,
    g_d_1_s: float,
) -> tuple[NDArray, NDArray, NDArray]:
    """(18): u = M_t ẍ* + h_t − f_ext + M_t (G_d (ẋ* − ẋ) + G_p (x* − x)). Returns u, ẍ*,
    f_ext."""
    feedback = g_d_1_s * velocity_error + g_p_1_s2 * position_error
    u = m_t @ xdd_star + h_t - f_ext + m_t @ feedback  # (18)
    return u, xdd_star, f_ext


def impedance_problems(m_p: NDArray, m_d: NDArray) -> list[str]:
    """Why ``m_d`` violates (10)-(12) for the payload ``m_p`` (empty when it does not)."""
    if not np.all(np.isfinite(m_d)) or abs(np.linalg.det(m_d)) < 1e-12:
        return ["M_d must be invertible"]
    delta_d = m_p @ np.linalg.inv(m_d)  # (9)
    lam = np.linalg.eigvals(delta_d)
    bad = [complex(x) for x in lam if abs(1.0 - x) < SINGULAR_TOL]
    if not bad:
        return []
    eig_p = np.linalg.eigvalsh(m_p)
    return [
        "violates (10)-(11): det(1 - M_p M_d^-1) = "
        f"{float(np.real(np.prod(1.0 - lam))):.3g}, eigenvalue(s) "
        f"{', '.join(f'{x.real:.4g}' for x in bad)} of Delta_d = M_p M_d^-1 equal 1 "
        f"(12: the desired inertia must not equal an eigenvalue of M_p, "
        f"{', '.join(f'{x:.4g}' for x in eig_p)})"
    ]


def kappa(g_p_1_s2: float, g_d_1_s: float, n: int = 6) -> float:
    """κ(G) of (32): 1 / (2 ‖G‖ λ_max(P)), P A + Aᵀ P = −1, A = [[0, 1], [−G_p, −G_d]],
    for the scalar gains G_p = g_p 1, G_d = g_d 1 (n axes)."""
    eye = np.eye(n)
    a = np.block([[np.zeros((n, n)), eye], [-g_p_1_s2 * eye, -g_d_1_s * eye]])
    p = scipy.linalg.solve_continuous_lyapunov(a.T, -np.eye(2 * n))  # (30)
    g = np.hstack([g_p_1_s2 * eye, g_d_1_s * eye])
    return 1.0 / (2.0 * np.linalg.norm(g, 2) * float(np.max(np.linalg.eigvalsh(p))))


def target_velocity(
    force: NDArray, dt_s: float, m_d: NDArray, damping_time_s: float, nu0: NDArray | None = None
) -> NDArray:
    """The target impedance (6) with K_d = 0, D_d = M_d / T, driven by a wrench held over
    each step (zero-order hold, as the plant applies it), integrated exactly per step:
    ν_{k+1} = e^{-dt/T} ν_k + (1 − e^{-dt/T}) T M_d⁻¹ f_k.

    Parameters
    ----------
    force : (n, 6) array
        f_ext at each step, N and N·m.
    dt_s : float
        Step, s.
    m_d : (6, 6) array
        Desired inertia.
    damping_time_s : float
        T = M_d / D_d, s.
    nu0 : array, optional
        ν at the first step (default 0).
    """
    decay = math.exp(-dt_s / damping_time_s)
    gain = (1.0 - decay) * damping_time_s * np.linalg.inv(m_d)
    out = np.zeros((len(force), 6))
    if nu0 is not None:
        out[0] = nu0
    for k in range(len(force) - 1):
        out[k + 1] = decay * out[k] + gain @ force[k]
    return out


# --------------------------------------------------------------------------- the model


def _arm_xml(urdf: Path, payload_link: str) -> str:
    """The URDF without ``payload_link`` and the joints that hold it."""
    root = ET.parse(urdf).getroot()
    links = [el for el in root.findall("link") if el.get("name") == payload_link]
    if not links:
        raise ValueError(f"{urdf}: no link {payload_link!r}")
    for el in links:
        root.remove(el)
    for j in root.findall("joint"):
        child = j.find("child")
        if child is not None and child.get("link") == payload_link:
            root.remove(j)
    return ET.tostring(root, encoding="unicode")


class ArmModel:
    """The manipulator alone (pinocchio, from the nominal URDF) and the payload frame {C}.

    Parameters
    ----------
    urdf : Path
        The nominal URDF.
    payload_link : str
        Its link that is the payload (dropped: the controller's payload is declared).
    sensor_frame : str
        The wrist sensor's frame (a frame of the URDF).
    com_m : array
        The payload's centre of mass in the sensor frame, m ({C} has the sensor's axes).
    """

    def __init__(
        self,
        urdf: Path,
        payload_link: str,
        sensor_frame: str,
        com_m: NDArray,
        viscous_n_m_s_rad: NDArray | None = None,
    ) -> None:
        model = pin.buildModelFromXML(_arm_xml(urdf, payload_link))
        self.viscous = np.zeros(model.nv) if viscous_n_m_s_rad is None else viscous_n_m_s_rad
        if not model.existFrame(sensor_frame):
            raise ValueError(f"{urdf}: no frame {sensor_frame!r}")
        sensor = model.frames[model.getFrameId(sensor_frame)]
        self.c_in_sensor = pin.SE3(np.eye(3), np.asarray(com_m, dtype=float))
        placement = sensor.placement * self.c_in_sensor
        self.frame = model.addFrame(
            pin.Frame("payload_com", sensor.parentJoint, placement, pin.FrameType.OP_FRAME)
        )
        self.model = model
        self.data = model.createData()
        self.nv = model.nv

    def task(self, q: NDArray, qd: NDArray) -> dict[str, NDArray]:
        """At (q, q̇): J, J̇q̇, ν, M_m, h_m, the pose of {C} and gravity in {C}."""
        m, d = self.model, self.data
        pin.forwardKinematics(m, d, q, qd, np.zeros(self.nv))
        pin.updateFramePlacements(m, d)
        jac = pin.computeFrameJacobian(m, d, q, self.frame, pin.LOCAL)
        drift = pin.getFrameAcceleration(m, d, self.frame, pin.LOCAL).vector  # J̇q̇
        mass = pin.crba(m, d, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        bias = pin.nonLinearEffects(m, d, q, qd) + self.viscous * qd  # h'_m with friction
        jinv = np.linalg.inv(jac)
        m_m = jinv.T @ mass @ jinv  # Appendix I
        h_m = jinv.T @ bias - m_m @ drift
        pose = d.oMf[self.frame]
        return {
            "J": jac,
            "nu": jac @ qd,
            "M_m": m_m,
            "h_m": h_m,
            "R": pose.rotation.copy(),
            "p": pose.translation.copy(),
            "g_c": pose.rotation.T @ m.gravity.linear,
        }

    def sensor_to_c(self, wrench_s: NDArray) -> NDArray:
        """The sensor's wrench (at the sensor origin, sensor axes) at {C}."""
        return self.c_in_sensor.actInv(pin.Force(np.asarray(wrench_s, dtype=float))).vector


def pose_error(r: NDArray, p: NDArray, r_d: NDArray, p_d: NDArray) -> NDArray:
    """e in {C}: col(Rᵀ(p − p_d), log(R_dᵀ R)) (small-angle orientation error)."""
    return np.concatenate([r.T @ (p - p_d), pin.log3(r_d.T @ r)])


# --------------------------------------------------------------------------- the app


class PayloadApp:
    """Joint angles and speeds and the wrist wrench in; joint torques out.

    ``protocol`` names the protocol (a key of :data:`PROTOCOLS`) whose messages it reads
    and writes; the signals are the same in each.
    """

    status_message = "ControllerStatus"
    actuator_status_message = "MotorStatus"

    def __init__(
        self,
        spec: PayloadControllerSpec,
        model: ArmModel,
        dt_s: float,
        protocol: str = "payload_arm",
    ) -> None:
        self.sensor_messages, self.command_messages = PROTOCOLS[protocol]
        self.command_message = self.command_messages[0]
        self.spec = spec
        self.model = model
        self.m_p = payload_inertia(spec.payload_mass_kg, spec.inertia)
        self.m_d = spec.m_d
        self.d_d = self.m_d / spec.damping_time_s
        self.k_d = self.m_d * spec.k_d_1_s2
        self.kappa = kappa(spec.g_p_1_s2, spec.g_d_1_s)
        self._dt_s = dt_s
        self._nu_last: NDArray | None = None
        self._h_p0: NDArray | None = None
        self._pose_d: tuple[NDArray, NDArray] | None = None
        self._tare: NDArray | None = None
        self._delta_m0: float | None = None
        # the inner/outer loop's state: ẋ* of (14b), and x* − x integrated from ẋ* − ẋ
        self._nu_star: NDArray | None = None
        self._position_error = np.zeros(6)

    @property
    def mode(self) -> str:
        return self.spec.law.upper()

    def step(self, tick: int, sensors: Mapping[str, Mapping[str, float]]) -> AppOutput:
        s: dict[str, float] = {}  # every message's signals (the names are unique per set)
        for part in sensors.values():
            s.update(part)
        w = s
        q = np.array([s[f"Q{i}"] for i in range(1, 7)], dtype=float)
        qd = np.array([s[f"Qd{i}"] for i in range(1, 7)], dtype=float)
        wrench_s = np.array(
            [w[f"Force{a}"] for a in "XYZ"] + [w[f"Torque{a}"] for a in "XYZ"], dtype=float
        )
        try:
            t = self.model.task(q, qd)
        except np.linalg.LinAlgError:  # a singular Jacobian: J⁻¹ in M_m does not exist
            t = None
        if t is None or abs(np.linalg.det(t["J"])) < 1e-6:
            nan = np.full(6, math.nan)
            return AppOutput(
                command=None, ok=False, internals=self._internals(math.nan, nan, nan, nan, nan)
            )
        f_s = self.model.sensor_to_c(wrench_s)
        if self._pose_d is None:
            self._pose_d = (t["R"], t["p"])
            self._tare = f_s.copy()
            self._delta_m0 = float(np.linalg.norm(np.linalg.solve(t["M_m"], self.m_p), 2))
        nu = t["nu"]
        e = pose_error(t["R"], t["p"], *self._pose_d)
        a_star = -np.linalg.solve(self.m_d, self.d_d @ nu + self.k_d @ e)  # ẍ_d = 0, ẋ_d = 0
        spec = self.spec
        h_p = payload_bias(spec.payload_mass_kg, spec.inertia, nu, t["g_c"])
        if self._h_p0 is None:
            self._h_p0 = h_p.copy()
        xdd_last = np.zeros(6) if self._nu_last is None else (nu - self._nu_last) / self._dt_s
        self._nu_last = nu
        m_t, h_t = t["M_m"] + self.m_p, t["h_m"] + h_p  # (5b), (5c)
        if spec.law == "inner_outer":
            if self._nu_star is None:
                self._nu_star = nu.copy()
            h_d = self.d_d @ nu + self.k_d @ e  # (13) with x_d ≡ 0
            errors = (self._nu_star - nu, self._position_error, spec.g_p_1_s2, spec.g_d_1_s)
            if spec.form == "printed":
                u, xdd_star, f_ext = inner_outer_law(
                    m_t, h_t, self.m_p, h_p, self.m_d, h_d, f_s, *errors
                )
            else:
                f_hat = sampled_estimate(f_s, h_p, self.m_p, xdd_last)
                u, xdd_star, f_ext = sampled_inner_outer(m_t, h_t, self.m_d, h_d, f_hat, *errors)
            self._position_error = self._position_error + self._dt_s * (self._nu_star - nu)
            self._nu_star = self._nu_star + self._dt_s * xdd_star  # (14b), forward Euler
        elif spec.form == "printed" and spec.law == "proposed":
            u, _ = proposed_law(t["M_m"], t["h_m"], self.m_p, h_p, self.m_d, a_star, f_s)
            f_ext = external_force_estimate(self.m_p, h_p, self.m_d, a_star, f_s)  # (7a)
        elif spec.form == "printed":
            assert self._tare is not None
            u = conventional_law(t["M_m"], t["h_m"], self.m_d, a_star, f_s - self._tare)
            f_ext = external_force_estimate(self.m_p, h_p, self.m_d, a_star, f_s)  # (7a)
        else:
            f_ext = sampled_estimate(f_s, h_p, self.m_p, xdd_last)
            if spec.law == "proposed":
                u = sampled_proposed(m_t, h_t, self.m_d, a_star, f_ext)
            else:
                bias = h_p - self._h_p0
                u = sampled_conventional(m_t, h_t, self.m_p, self.m_d, a_star, f_ext, bias)
        tau = t["J"].T @ u
        delta_m = float(np.linalg.norm(np.linalg.solve(t["M_m"], self.m_p), 2))
        internals = self._internals(delta_m, nu, f_s, f_ext, tau)
        if not np.all(np.isfinite(tau)):
            return AppOutput(command=None, ok=False, internals=internals)
        return AppOutput(
            command={f"Torque{i + 1}": float(tau[i]) for i in range(6)},
            ok=True,
            internals=internals,
        )

    def _internals(
        self, delta_m: float, nu: NDArray, f_s: NDArray, f_ext: NDArray, tau: NDArray
    ) -> dict[str, float | int | bool | str]:
        """The same fields every cycle (the trace's schema), NaN where there is no value."""
        out: dict[str, float | int | bool | str] = {
            "law": self.spec.law,
            "delta_m_norm": delta_m,
            "delta_m_norm_initial": float(self._delta_m0 or math.nan),
            "kappa": self.kappa,
        }
        for n, name in enumerate(VELOCITY_NAMES):
            out[name] = float(nu[n])
        for n, name in enumerate(WRENCH_NAMES):
            out[f"fs_{name}"] = float(f_s[n])
            out[f"fext_{name}"] = float(f_ext[n])
        for i in range(6):
            out[f"tau_{i + 1}_n_m"] = float(tau[i])
        return out


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class PayloadControllerSpec:
    """``[controller]``: the law, its target impedance and what the controller knows.

    Attributes
    ----------
    nominal_urdf : Path
        The arm's nominal URDF (relative to the scenario).
    law : str
        ``proposed`` (8a)-(8b), ``conventional`` ((8) with M_p ≡ 0) or ``inner_outer``
        (the inner/outer loops (14)-(18)).
    form : str
        ``sampled`` (default): the law's closed loop with f_ext estimated from (2) at the
        last sample (the payload's acceleration from differenced encoder speeds), see
        :func:`sampled_proposed`; ``printed``: (8a) or (8) as printed, fed the sensor
        reading, one sample old (on this arm the proposed law then overshoots the target
        by ~1.9x and the conventional one diverges: the README says why).
    payload_link : str
        The URDF link that is the payload, dropped from the arm's model.
    sensor_frame : str
        The wrist force/torque sensor's frame in the URDF.
    payload_mass_kg : float
        Declared payload mass m_p.
    payload_ixx_kg_m2, payload_iyy_kg_m2, payload_izz_kg_m2 : float
        Declared principal inertia I_p about the centre of mass, axes of {C}.
    payload_com_x_m, payload_com_y_m, payload_com_z_m : float
        Declared centre of mass in the sensor frame.
    m_d_kg : float
        Desired linear inertia (M_d's upper block, m_d 1₃).
    i_d_xx_kg_m2, i_d_yy_kg_m2, i_d_zz_kg_m2 : float
        Desired rotational inertia (diagonal).
    damping_time_s : float
        T with D_d = M_d / T.
    k_d_1_s2 : float
        K_d = k M_d (0: the paper's experiment).
    g_p_1_s2, g_d_1_s : float
        Inner-loop gains G_p = g_p 1, G_d = g_d 1: κ of (24) (reported for every law) and
        the inner loop (18) of ``inner_outer``.
    joint_viscous_n_m_s_rad : tuple of 6 float
        The arm's joint viscous friction as the controller knows it (part of h'_m), N·m·s/rad.
    """

    nominal_urdf: Path
    law: str = "proposed"
    form: str = "sampled"
    payload_link: str = "payload"
    sensor_frame: str = "tool0"
    payload_mass_kg: float = 16.0
    payload_ixx_kg_m2: float = 0.33
    payload_iyy_kg_m2: float = 0.62
    payload_izz_kg_m2: float = 0.71
    payload_com_x_m: float = 0.0
    payload_com_y_m: float = 0.0
    payload_com_z_m: float = 0.15
    m_d_kg: float = 48.0
    i_d_xx_kg_m2: float = 0.99
    i_d_yy_kg_m2: float = 1.86
    i_d_zz_kg_m2: float = 2.13
    damping_time_s: float = 1.0
    k_d_1_s2: float = 0.0
    g_p_1_s2: float = 100.0
    g_d_1_s: float = 20.0
    joint_viscous_n_m_s_rad: tuple[float, ...] = (0.0,) * 6

    @property
    def inertia(self) -> NDArray:
        """I_p, 3×3."""
        return np.diag([self.payload_ixx_kg_m2, self.payload_iyy_kg_m2, self.payload_izz_kg_m2])

    @property
    def com_m(self) -> NDArray:
        """The payload's centre of mass in the sensor frame."""
        return np.array([self.payload_com_x_m, self.payload_com_y_m, self.payload_com_z_m])

    @property
    def m_d(self) -> NDArray:
        """M_d, 6×6 diagonal."""
        return np.diag(
            [self.m_d_kg] * 3 + [self.i_d_xx_kg_m2, self.i_d_yy_kg_m2, self.i_d_zz_kg_m2]
        )

    @property
    def m_p(self) -> NDArray:
        """The declared M_p."""
        return payload_inertia(self.payload_mass_kg, self.inertia)


def _schema() -> dict[str, Key]:
    out: dict[str, Key] = {"nominal_urdf": Key(str, REQUIRED)}
    for f in dataclasses.fields(PayloadControllerSpec):
        if f.name == "nominal_urdf":
            continue
        if f.name == "joint_viscous_n_m_s_rad":
            out[f.name] = Key(list, list(f.default), _six_non_negative)
            continue
        if f.type in ("str", str):
            check = {"law": one_of(*LAWS), "form": one_of(*FORMS)}.get(f.name)
            out[f.name] = Key(str, f.default, check)
        else:
            positive = f.name.startswith(("payload_mass", "payload_i", "m_d", "i_d", "damping"))
            out[f.name] = Key(float, f.default, gt0 if positive or f.name[:2] == "g_" else None)
    return out


def _six_non_negative(v: list[Any]) -> str | None:
    ok = len(v) == 6 and all(
        isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) and x >= 0
        for x in v
    )
    return None if ok else f"must be 6 numbers >= 0 (one per joint), got {v!r}"


def parse_controller(
    checker: Checker, raw: dict[str, Any], dt_s: float | None
) -> PayloadControllerSpec | None:
    """``[controller]``: the fields of :class:`PayloadControllerSpec`.

    ``nominal_urdf`` is resolved against the scenario's folder and must exist; M_d must
    satisfy (10)-(12) for the declared payload.
    """
    schema = _schema()
    values = checker.keys(raw, "controller", schema)
    if set(values) != set(schema) or dt_s is None:
        return None
    urdf = checker.path.parent / Path(values["nominal_urdf"]).expanduser()
    if not urdf.is_file():
        checker.add("controller", "nominal_urdf", f"no such file: {urdf}")
        return None
    values["joint_viscous_n_m_s_rad"] = tuple(float(x) for x in values["joint_viscous_n_m_s_rad"])
    spec = PayloadControllerSpec(**{**values, "nominal_urdf": urdf.resolve()})
    for problem in impedance_problems(spec.m_p, spec.m_d):
        checker.add("controller", "m_d_kg", problem)
    try:
        ArmModel(spec.nominal_urdf, spec.payload_link, spec.sensor_frame, spec.com_m)
    except (ValueError, OSError, ET.ParseError) as exc:
        checker.add("controller", "nominal_urdf", str(exc))
    return spec


@dataclass(frozen=True)
class HoldSpec:
    """``[trajectory] kind = "hold"``: x_d is the payload's pose at the first sample,
    ẋ_d = ẍ_d = 0 (the paper's experiment)."""

    kind: ClassVar[str] = "hold"

    def problems(self) -> list[tuple[str, str]]:
        return []


KINDS: dict[str, type] = {HoldSpec.kind: HoldSpec}


def parse_trajectory(checker: Checker, raw: dict[str, Any], dt_s: float | None) -> Any:
    """``[trajectory]``: ``kind = "hold"``."""
    return check_kind_table(checker, "trajectory", raw, KINDS)


def with_period(controller: PayloadControllerSpec, dt_s: float) -> PayloadControllerSpec:
    """The configuration does not depend on the period."""
    return controller


def controller_to_dict(controller: PayloadControllerSpec) -> dict[str, Any]:
    """``[controller]`` as its keys."""
    out = dataclasses.asdict(controller)
    out["nominal_urdf"] = str(controller.nominal_urdf)
    return out


def make_trajectory(spec: Any, dt_s: float, n_ticks: int) -> HoldSpec:
    """The hold reference needs no table by tick."""
    return spec


def make_app(scenario: Scenario) -> PayloadApp:
    """The payload arm's control program for ``scenario``, from its ``[controller]`` only."""
    spec = scenario.controller
    assert isinstance(spec, PayloadControllerSpec)
    viscous = np.array(spec.joint_viscous_n_m_s_rad)
    model = ArmModel(spec.nominal_urdf, spec.payload_link, spec.sensor_frame, spec.com_m, viscous)
    protocol = Path(scenario.protocol_source).stem  # the plant's DBC or its variant's
    return PayloadApp(
        spec, model, scenario.dt_s, protocol if protocol in PROTOCOLS else "payload_arm"
    )


def default_presets(scenario_name: str) -> tuple[str, ...]:
    """The figures of a payload run."""
    return ("aghili_fig4",) if "impulse" in scenario_name else ("payload_wrench",)


# --------------------------------------------------------------------------- run figures


def _spec_of(reader: TraceReader) -> PayloadControllerSpec | None:
    meta = reader.metadata().get("scenario", {})
    try:
        values = {
            f.name: float(meta[f"controller.{f.name}"])
            for f in dataclasses.fields(PayloadControllerSpec)
            if f.type in ("float", float)
        }
    except (KeyError, ValueError):
        return None
    return PayloadControllerSpec(nominal_urdf=Path(), law=meta.get("controller.law", ""), **values)


def _aligned(reader: TraceReader) -> dict[str, NDArray] | None:
    """Truth's applied wrench and the controller's measured ν on common instants."""
    t_truth, _ = reader.series(TRUTH_TOPIC, "f_applied_x_N")
    t_int, _ = reader.series(INTERNALS_TOPIC, "v_x_m_s")
    common, i_truth, i_int = np.intersect1d(t_truth, t_int, return_indices=True)
    if len(common) < 3:
        return None
    force = np.column_stack(
        [reader.series(TRUTH_TOPIC, f"f_applied_{a}_N")[1][i_truth] for a in AXES]
        + [reader.series(TRUTH_TOPIC, f"m_applied_{a}_N_m")[1][i_truth] for a in AXES]
    )
    nu = np.column_stack([reader.series(INTERNALS_TOPIC, n)[1][i_int] for n in VELOCITY_NAMES])
    return {"t": common, "force": force, "nu": nu}


def pulse_peaks(
    t: NDArray, force: NDArray, nu: NDArray, m_d: NDArray, damping_time_s: float
) -> list[dict[str, object]]:
    """Per pulsed axis: the measured velocity's peak against the target model's."""
    dt = float(np.median(np.diff(t)))
    target = target_velocity(force, dt, m_d, damping_time_s, nu[0])
    out = []
    for k in range(6):
        if not np.any(force[:, k] != 0.0):
            continue
        start = int(np.flatnonzero(force[:, k] != 0.0)[0])
        window = slice(start, min(len(t), start + round(1.5 * damping_time_s / dt)))
        i_t = start + int(np.argmax(np.abs(target[window, k])))
        i_m = start + int(np.argmax(np.abs(nu[window, k])))
        out.append(
            {
                "axis": VELOCITY_NAMES[k],
                "t_s": round(float(t[start]), 3),
                "target peak": float(target[i_t, k]),
                "measured peak": float(nu[i_m, k]),
                "ratio": float(nu[i_m, k] / target[i_t, k]),
            }
        )
    return out


def run_metrics(reader: TraceReader) -> dict[str, object]:
    """‖Δ_m‖ of (22) at the initial pose, κ of (24), whether (24) holds; per pulse the
    measured velocity peak against the target impedance's (6), simulated from the plant's
    applied wrench; the mean sensor wrench."""
    out: dict[str, object] = {}
    _, delta = reader.series(INTERNALS_TOPIC, "delta_m_norm_initial")
    _, kap = reader.series(INTERNALS_TOPIC, "kappa")
    if len(delta):
        out["|Delta_m| (22) at the initial pose"] = round(float(delta[0]), 4)
        out["kappa (24)"] = round(float(kap[0]), 6)
        out["(24) holds"] = bool(delta[0] <= kap[0])
    _, fz = reader.series(TRUTH_TOPIC, "fs_true_x_N")
    if len(fz):
        forces = np.column_stack(
            [reader.series(TRUTH_TOPIC, f"fs_{a}_N")[1] for a in AXES]
            + [reader.series(TRUTH_TOPIC, f"ms_{a}_N_m")[1] for a in AXES]
        )
        out["sensor |f| mean N"] = round(float(np.mean(np.linalg.norm(forces[:, :3], axis=1))), 3)
        out["sensor |m| mean N.m"] = round(float(np.mean(np.linalg.norm(forces[:, 3:], axis=1))), 3)
    spec = _spec_of(reader)
    data = _aligned(reader)
    if spec is not None and data is not None:
        peaks = pulse_peaks(data["t"], data["force"], data["nu"], spec.m_d, spec.damping_time_s)
        if peaks:
            out["pulses"] = [
                {k: round(v, 4) if isinstance(v, float) else v for k, v in p.items()} for p in peaks
            ]
    return out


# --------------------------------------------------------------------------- figures


def aghili_fig4(reader: TraceReader, others: Sequence[TraceReader] = ()) -> Figure:
    """Aghili Fig 4: the payload's measured velocities against the target model's (6),
    simulated from the applied wrench, and the conventional law's apparent model (M_d + M_p).

    ``others``: more runs of the same pulses (e.g. the conventional law's, or the inner/outer
    loops'), whose measured velocities are drawn beside, labelled by their law.
    """
    fig, (top, bottom) = new_figure(2)
    spec = _spec_of(reader)
    data = _aligned(reader)
    if spec is None or data is None:
        return fig
    for other in others:
        other_spec, other_data = _spec_of(other), _aligned(other)
        if other_spec is None or other_data is None:
            continue
        for k in range(6):
            if np.any(other_data["force"][:, k] != 0.0):
                ax = top if k < 3 else bottom
                label = f"measured {VELOCITY_NAMES[k]} ({other_spec.law})"
                ax.plot(other_data["t"], other_data["nu"][:, k], "-.", label=label)
    t, force, nu = data["t"], data["force"], data["nu"]
    dt = float(np.median(np.diff(t)))
    target = target_velocity(force, dt, spec.m_d, spec.damping_time_s)
    apparent = target_velocity(force, dt, spec.m_d + spec.m_p, spec.damping_time_s)
    for k in range(6):
        ax = top if k < 3 else bottom
        if not np.any(force[:, k] != 0.0) and np.ptp(nu[:, k]) < 1e-3:
            continue
        (line,) = ax.plot(t, nu[:, k], label=f"measured {VELOCITY_NAMES[k]}")
        ax.plot(t, target[:, k], "--", color=line.get_color(), label="target model (6)")
        ax.plot(t, apparent[:, k], ":", color=line.get_color(), label="M_d + M_p (conventional)")
    top.set(ylabel="linear velocity (m/s)", title=f"Aghili Fig 4: impulse responses ({spec.law})")
    bottom.set(xlabel="time (s)", ylabel="angular velocity (rad/s)")
    top.legend(loc="best", fontsize="small")
    bottom.legend(loc="best", fontsize="small")
    return fig


def aghili_fig3(reader: TraceReader) -> Figure:
    """Aghili Fig 3: the external force estimate (7a) against the plant's applied wrench."""
    fig, (top, bottom) = new_figure(2)
    for k, name in enumerate(WRENCH_NAMES):
        ax = top if k < 3 else bottom
        truth = (
            ("f_applied_" if k < 3 else "m_applied_") + AXES[k % 3] + ("_N" if k < 3 else "_N_m")
        )
        t, f = numeric(reader, Signal(TRUTH_TOPIC, truth))
        (line,) = ax.plot(t, f, label=f"applied {truth}")
        t, est = numeric(reader, Signal(INTERNALS_TOPIC, f"fext_{name}"))
        ax.plot(t, est, "--", color=line.get_color(), label=f"estimate (7a) {name}")
    top.set(ylabel="force (N)", title="Aghili Fig 3: external wrench and its estimate")
    bottom.set(xlabel="time (s)", ylabel="moment (N.m)")
    top.legend(loc="best", fontsize="small")
    return fig


def payload_wrench(reader: TraceReader) -> Figure:
    """The wrist sensor's reading (filtered, noisy) against its ground truth."""
    fig, (top, bottom) = new_figure(2)
    for k, a in enumerate(AXES):
        t, f = numeric(reader, Signal(TRUTH_TOPIC, f"fs_{a}_N"))
        (line,) = top.plot(t, f, label=f"sensor f_{a}")
        t, f = numeric(reader, Signal(TRUTH_TOPIC, f"fs_true_{a}_N"))
        top.plot(t, f, "--", color=line.get_color(), label=f"true f_{a}")
        t, m = numeric(reader, Signal(TRUTH_TOPIC, f"ms_{a}_N_m"))
        (line,) = bottom.plot(t, m, label=f"sensor m_{a}")
        del k
    top.set(ylabel="force (N)", title="Wrist force/torque sensor (sensor frame)")
    bottom.set(xlabel="time (s)", ylabel="moment (N.m)")
    top.legend(loc="best", fontsize="small")
    bottom.legend(loc="best", fontsize="small")
    return fig


#: The figures of Aghili this plant's runs redraw (``hilcan trace plot --preset``).
PRESETS: dict[str, Callable[[TraceReader], Figure]] = {
    "aghili_fig3": aghili_fig3,
    "aghili_fig4": aghili_fig4,
    "payload_wrench": payload_wrench,
}
