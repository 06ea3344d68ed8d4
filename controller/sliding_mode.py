"""Adaptive sliding-mode compliant motion control in task space (Lanzon and
Richards, §4, eq 49–57), for the "new plant" ẍ = G(X)u + f(X) + M(X)F of eq 8.

Pure code: no bus, no clock. One :meth:`AdaptiveSlidingMode.update` per sample
takes the end effector's position, velocity and the measured contact force in
the compliance frame and the reference ``x_r, ẋ_r, ẍ_r``, and returns the new
input ``u`` (an acceleration, m/s²) that eq 5 turns into joint torques
(the two-link arm's control program). Axis ``i`` of every array is compliance axis
``x_{i+1}``; an environment occupies ``x_i ≥ 0`` on the axes marked in
``environment``.

Per axis i (eq 49–57, with θ̂ = 1/k̂ and Ω = λ²F_d):

- (56) ``s = x̃̇ + 2λx̃ + λ²∫x̃ − x̃̇(0) − 2λx̃(0)`` with ``x̃ = x − x_d``,
  ``x_d = x_r − α̂`` (50);
- (49) ``u = ẍ_d − 2λx̃̇ − λ²x̃ − (V⁻¹λΦ) sat(s/Φ)``;
- (51) ``Φ̇ + V^(−1+sgnΦ) λΦ = V^sgnΦ (V−1)|ẍ_d − 2λx̃̇ − λ²x̃| + V^(1+sgnΦ)[η + U + C + W|F|]``;
- (52) ``φ̇ + k̂φ = η + U + C + W|F| + (V−1)|u|``;
- (53) ``α̈ + 2λα̇ + λ²α̂ = [θ̂Ω + θ̂̇Ω̄ + (ẍ_r + 2λẋ_r + λ²x_r) − (V⁻¹λΦ) sat(s/Φ)
  − (k̂φ) sat(−k̂p/(k̂φ))] · L_μ^{ξ,ωn}(x_r, ẋ_r)``;
- (54) ``Ω̄̇ + ρΩ̄ = Ω``, 0 < ρ < 2λ; (55) ``θ̂̇ = −γ Ω̄ F̃`` — both only in contact
  and in force control; one θ̂ for all axes (the sum of their terms);
- (57) ``−k̂p = F̃̇ + 2λF̃ + λ²∫F̃ − F̃̇(0) − 2λF̃(0)``, ``F̃ = F − F_d``;

with ``C_i = Σ_{j≠i} V_ij|u_j| + W_ij|F_j|`` (the previous sample's ``u``: eq 13's
C depends on the u being computed) and the gate ``L_μ = 1`` when
``ẋ_r + μx_r ≥ 0`` (Fig 6) on an axis with an environment, filtered by
``ωn²/(ℓ² + 2ξωnℓ + ωn²)``.

The three rules after eq 35:

1. no windup: ``∫F̃`` is held while the axis is not in force control (L_μ = 0);
2. reset: entering force control sets ``∫F̃ = 0`` and the offsets so that −k̂p = 0;
3. the fictitious environment: out of contact (x_i < 0) in force control, the
   force fed back is the one of an environment of stiffness k̂ extended above
   the surface, ``F = −k̂x_i`` (continuous with the real one, −kx_i, at x_i = 0).

The rate of F̃ is taken as ``−k̂ẋ_i`` (§4.1: ``Ḟ = −kẋ``) from the measured
velocity rather than differentiating the strain gauges' reading.

Where this departs from the paper: **what drives the adaptation.** Eq 55
integrates ``−γ Ω̄ F̃``. Its justification (eq 44) takes the force term of eq 53
to cancel only the model's uncertainty, but that term integrates F̃ (eq 57) and
so also cancels the effect of θ̃ = θ̂ − θ: in contact F̃ → 0 whatever k̂ is and
eq 55 learns nothing (measured on the §5 scenario: k̂ drifts from 5.0e3 to
4.7e3, away from k = 1e4; with the force term switched off, the same eq 55
reaches k). In steady contact the force term settles at ``θ̃Ω`` (the α̂
equation's balance), so the default drives eq 55 with it: ``θ̂̇ = −γ Ω̄ (k̂φ)
sat(−k̂p/(k̂φ))`` — a bounded, slowly varying signal with the sign of F̃'s, in
the spirit of adaptive sliding control (the sliding variable in the adaptation
law, Slotine and Li 1991 §8.5). ``adaptation = "force_error"`` gives eq 55 as
printed. Adaptation also waits ``adapt_after_s`` after contact begins: the
approach transient, shaped by the fictitious environment of stiffness k̂, is
not evidence about k.

Discretisation: the linear filters (Φ, φ, Ω̄, α̂, the gate filter) are
integrated exactly over a sample with their input held (zero-order hold), so
the stiff φ (rate k̂, ~1e4 1/s against a 4 ms sample) stays stable; the
integrals ∫x̃ and ∫F̃ by the rectangle rule.

The second departure, also a matter of sampling: **the force term's gain inside
its boundary layer.** Inside the layer the force term is −k̂p itself, which
passes through ẍ_d into u with gain one; its F̃̇ = −k̂ẋ part is a velocity
feedback of gain k̂ (and 2λF̃ = −2λk x̃ a position feedback of gain 2λk). In
continuous time that only adds a fast pole near −k̂ to the designed double pole
at −λ; sampled at 250 Hz, with k̂·dt ≈ 20, each sample overshoots by a factor
k̂·dt − 1 and the loop chatters at the Nyquist rate between the layer's edges
±k̂φ (u alternating by ~3 m/s² every 4 ms; measured on the §6.2 scenario:
the settled force 12–13 % off F_d at its peaks, the impact overshoot 14–15 %).
So the layer is widened until the gain inside it is the sampled equivalent of
the continuous one: ``sat(β(−k̂p)/(k̂φ))`` with ``β = (1 − e^{−k̂dt})/(k̂dt)``
makes the sampled velocity loop decay by ``e^{−k̂dt}`` per sample, as the
continuous one does, instead of by ``1 − k̂dt``; divided further by V_ii
(the plant turns u into up to V_ii·u, eq 8) it does not overshoot for any plant
gain the bounds allow: ``β = (1 − e^{−k̂dt})/(V_ii k̂dt)``. The authority k̂φ
is unchanged, the slow dynamics (−k̂p → 0: eq 57's F̃ dynamics) are unchanged,
and β → 1/V_ii as dt → 0 (0.15–0.3 at the §5 scenario's 2 kHz, 0.04 at
250 Hz). This is Slotine and Li's rule that the bandwidth inside a boundary
layer must respect the sampling rate (1991, ch. 7). Measured on §6.2: the
settled force within 5.4 % of F_d, the impact overshoot under 0.6 %, and u
smooth (``sampled_force_gain = False`` gives eq 53 as printed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.signal
from numpy.typing import ArrayLike, NDArray

__all__ = ["ADAPTATION_EVIDENCE", "AdaptiveSlidingMode", "SlidingModeOutput", "SlidingModeParams"]

#: What drives θ̂ in eq 55 (see the module notes): the bounded force term of eq 53
#: (``"sliding"``, the default) or the paper's force error F̃ (``"force_error"``).
ADAPTATION_EVIDENCE = ("sliding", "force_error")


@dataclass(frozen=True)
class SlidingModeParams:
    """Design parameters and uncertainty bounds (§4.1).

    Attributes
    ----------
    dt_s : float
        Sample period, s.
    lambda_rad_s : float
        λ, the desired control bandwidth, 1/s.
    eta_m_s2 : float
        η > 0 of the reaching condition, m/s².
    v_diag : float
        V_ii ≥ 1: ``V⁻¹ ≤ g_ii ≤ V`` (eq 8's G against its nominal I).
    v_off : float
        V_ij, i ≠ j: ``|g_ij| ≤ V_ij``.
    u_m_s2 : float
        U_i: ``|f_i| ≤ U_i``, m/s².
    w_diag, w_off : float
        W_ii, W_ij: ``|m_ij| ≤ W_ij``, 1/kg.
    f_d_n : float
        Desired contact force F_d (< 0: pushing), N.
    mu_1_s : float
        μ of the gate ``ẋ_r + μx_r ≥ 0``, 1/s.
    gate_xi, gate_wn_rad_s : float
        ξ and ωn of the gate's second-order low-pass.
    rho_1_s : float
        ρ of eq 54, ``0 < ρ < 2λ``.
    gamma : float
        γ > 0, adaptation gain of eq 55.
    k_hat0_n_m : float
        Initial stiffness estimate k̂(0), N/m.
    k_hat_min_n_m, k_hat_max_n_m : float
        k̂ is kept in this range (a projection; θ̂ must stay positive).
    adapt_after_s : float
        Adaptation starts this long after contact begins (in force control):
        the approach's transient, which the fictitious environment of stiffness
        k̂ shapes, is not evidence about k.
    adaptation : str
        What multiplies Ω̄ in eq 55: ``"sliding"`` — the force term
        ``(k̂φ) sat(−k̂p/(k̂φ))`` of eq 53; ``"force_error"`` — F̃, as printed.
    sampled_force_gain : bool
        Widen the force term's boundary layer so that its gain inside is
        ``β = (1 − e^{−k̂dt})/(V_ii k̂dt)``, the sampled equivalent of the
        continuous one for the largest plant gain the bounds allow (see the
        module notes); ``False`` gives eq 53 as printed.
    """

    dt_s: float = 0.004
    lambda_rad_s: float = 30.0
    eta_m_s2: float = 0.05
    v_diag: float = 1.3
    v_off: float = 0.25
    u_m_s2: float = 1.0
    w_diag: float = 0.0
    w_off: float = 0.0
    f_d_n: float = -3.0
    mu_1_s: float = 8.0
    gate_xi: float = 1.0
    gate_wn_rad_s: float = 40.0
    rho_1_s: float = 30.0
    gamma: float = 2e-8
    k_hat0_n_m: float = 5e3
    k_hat_min_n_m: float = 1e2
    k_hat_max_n_m: float = 1e8
    adapt_after_s: float = 0.2
    adaptation: str = "sliding"
    sampled_force_gain: bool = True

    def problems(self) -> list[tuple[str, str]]:
        """Problems of these parameters as ``(field, what is wrong)``; empty if valid."""
        out: list[tuple[str, str]] = []
        positive = ("dt_s", "lambda_rad_s", "eta_m_s2", "mu_1_s", "gate_xi", "gate_wn_rad_s")
        for name in (*positive, "rho_1_s", "gamma", "k_hat0_n_m", "k_hat_min_n_m"):
            if not getattr(self, name) > 0.0:
                out.append((name, f"must be > 0, got {getattr(self, name)!r}"))
        for name in ("v_off", "u_m_s2", "w_diag", "w_off"):
            if not getattr(self, name) >= 0.0:
                out.append((name, f"must be >= 0, got {getattr(self, name)!r}"))
        if not self.v_diag >= 1.0:
            out.append(("v_diag", f"must be >= 1 (V⁻¹ ≤ g_ii ≤ V), got {self.v_diag!r}"))
        if not self.f_d_n < 0.0:
            out.append(("f_d_n", f"must be < 0 (pushing into the surface), got {self.f_d_n!r}"))
        if self.rho_1_s >= 2.0 * self.lambda_rad_s:
            out.append(("rho_1_s", f"must be below 2λ = {2 * self.lambda_rad_s!r} (eq 41)"))
        if self.adaptation not in ADAPTATION_EVIDENCE:
            out.append(
                (
                    "adaptation",
                    f"must be one of {', '.join(ADAPTATION_EVIDENCE)}, got {self.adaptation!r}",
                )
            )
        if not self.adapt_after_s >= 0.0:
            out.append(("adapt_after_s", f"must be >= 0, got {self.adapt_after_s!r}"))
        if not self.k_hat_min_n_m <= self.k_hat0_n_m <= self.k_hat_max_n_m:
            out.append(("k_hat0_n_m", "must lie within k_hat_min_n_m..k_hat_max_n_m"))
        return out


@dataclass(frozen=True)
class SlidingModeOutput:
    """One sample's result; arrays are per compliance axis."""

    u: NDArray[np.float64]  # eq 49, m/s²
    x_d: NDArray[np.float64]  # eq 50, m
    s: NDArray[np.float64]  # eq 56
    boundary: NDArray[np.float64]  # Φ, eq 51
    kp: NDArray[np.float64]  # −k̂p, eq 57
    k_phi: NDArray[np.float64]  # k̂φ, eq 52
    gate: NDArray[np.float64]  # L_μ^{ξ,ωn}, filtered
    force_control: NDArray[np.bool_]  # L_μ = 1
    k_hat: float  # N/m
    adapting: bool


def _sat(y: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.clip(y, -1.0, 1.0)


def _zoh(a: NDArray[np.float64], b: NDArray[np.float64], dt: float) -> tuple[NDArray, NDArray]:
    """Exact discretisation of ẋ = Ax + Bu with u held over dt."""
    n = a.shape[0]
    ad, bd, *_ = scipy.signal.cont2discrete(
        (a, b.reshape(n, 1), np.zeros((1, n)), np.zeros((1, 1))), dt, method="zoh"
    )
    return ad, bd[:, 0]


def _first_order(rate: NDArray[np.float64] | float, dt: float) -> NDArray[np.float64]:
    """``(e^{−r dt}, (1 − e^{−r dt}) / r)`` for ẏ + r y = input, held input."""
    r = np.asarray(rate, dtype=float)
    decay = np.exp(-r * dt)
    return np.stack([decay, -np.expm1(-r * dt) / r])


class AdaptiveSlidingMode:
    """The controller of eq 49–57 on ``n`` compliance axes.

    Parameters
    ----------
    params:
        Design parameters and uncertainty bounds.
    environment:
        Per axis: an environment occupies ``x_i ≥ 0`` (force control possible).
    """

    def __init__(self, params: SlidingModeParams, environment: ArrayLike) -> None:
        self.p = params
        self.env = np.asarray(environment, dtype=bool)
        n = self.n = len(self.env)
        lam, dt = params.lambda_rad_s, params.dt_s
        self._alpha_ad, self._alpha_bd = _zoh(
            np.array([[0.0, 1.0], [-(lam**2), -2.0 * lam]]), np.array([0.0, 1.0]), dt
        )
        wn, xi = params.gate_wn_rad_s, params.gate_xi
        self._gate_ad, self._gate_bd = _zoh(
            np.array([[0.0, 1.0], [-(wn**2), -2.0 * xi * wn]]), np.array([0.0, wn**2]), dt
        )
        self._phi_big = _first_order(lam, dt)
        self._omega_bar_f = _first_order(params.rho_1_s, dt)
        v = np.full((n, n), params.v_off)
        w = np.full((n, n), params.w_off)
        np.fill_diagonal(v, 0.0)
        np.fill_diagonal(w, 0.0)
        self._v_cross, self._w_cross = v, w
        self.theta_hat = 1.0 / params.k_hat0_n_m
        self.alpha = np.zeros((n, 2))  # α̂, α̇ per axis
        self.gate_state = np.zeros((n, 2))  # filtered gate and its rate
        self.int_x = np.zeros(n)
        self.int_f = np.zeros(n)
        self.s_offset = np.zeros(n)
        self.p_offset = np.zeros(n)
        self.boundary = np.zeros(n)  # Φ
        self.phi = np.zeros(n)  # φ
        self.omega_bar = np.zeros(n)
        self.u_prev = np.zeros(n)
        self.force_control = np.zeros(n, dtype=bool)
        self.contact_time = np.zeros(n)  # time in contact and in force control, s
        self._started = False

    def force_gain(self, k_hat: float) -> float:
        """β, the force term's gain inside its boundary layer (1 as printed)."""
        if not self.p.sampled_force_gain:
            return 1.0
        k_dt = k_hat * self.p.dt_s
        return -math.expm1(-k_dt) / (self.p.v_diag * k_dt)

    @property
    def k_hat(self) -> float:
        """The stiffness estimate k̂ = 1/θ̂, N/m."""
        return 1.0 / self.theta_hat

    def update(
        self,
        x: ArrayLike,
        xd: ArrayLike,
        force: ArrayLike,
        x_r: ArrayLike,
        xd_r: ArrayLike,
        xdd_r: ArrayLike,
    ) -> SlidingModeOutput:
        """One sample: measured ``x``, ``ẋ``, ``F`` and the reference → ``u``.

        Parameters
        ----------
        x, xd:
            End-effector position (m) and velocity (m/s) in the compliance frame.
        force:
            Measured contact force along each axis, N (≤ 0 when pushed).
        x_r, xd_r, xdd_r:
            Reference position, velocity and acceleration.
        """
        p = self.p
        lam, dt = p.lambda_rad_s, p.dt_s
        x, xd, force = (np.asarray(a, dtype=float) for a in (x, xd, force))
        x_r, xd_r, xdd_r = (np.asarray(a, dtype=float) for a in (x_r, xd_r, xdd_r))
        k_hat = self.k_hat

        # gate L_μ (Fig 6) and its low-pass; force control = the unfiltered gate
        gate = self.env & (xd_r + p.mu_1_s * x_r >= 0.0)
        entering = gate & ~self.force_control
        self.force_control = gate
        gate_f = self.gate_state[:, 0].copy()

        # force feedback: real in contact, the fictitious environment above it (rule 3)
        contact = self.env & (x >= 0.0)
        f_fb = np.where(contact, force, -k_hat * x)
        f_err = f_fb - p.f_d_n
        f_err_rate = -k_hat * xd
        if entering.any():  # rule 2: reset so that −k̂p = 0
            self.int_f[entering] = 0.0
            self.p_offset[entering] = (f_err_rate + 2.0 * lam * f_err)[entering]
        kp = f_err_rate + 2.0 * lam * f_err + lam**2 * self.int_f - self.p_offset
        kp = np.where(self.env, kp, 0.0)

        # tracking errors and the sliding surface (eq 50, 56)
        alpha, alpha_rate = self.alpha[:, 0], self.alpha[:, 1]
        x_des, xd_des = x_r - alpha, xd_r - alpha_rate
        x_err, xd_err = x - x_des, xd - xd_des
        if not self._started:
            self.s_offset = xd_err + 2.0 * lam * x_err
        s = xd_err + 2.0 * lam * x_err + lam**2 * self.int_x - self.s_offset

        # coupling bound C_i and the boundary layers' right-hand sides (eq 51, 52)
        abs_f = np.abs(force)
        coupling = self._v_cross @ np.abs(self.u_prev) + self._w_cross @ abs_f
        base = p.eta_m_s2 + p.u_m_s2 + coupling + p.w_diag * abs_f
        if not self._started:  # start each boundary layer at its steady value
            self.boundary = p.v_diag**2 * base / lam
            self.phi = (base + (p.v_diag - 1.0) * np.abs(self.u_prev)) / k_hat
            self._started = True
        big_phi = np.maximum(self.boundary, 1e-12)
        k_phi = np.maximum(k_hat * self.phi, 1e-12)
        tracking_term = (lam * big_phi / p.v_diag) * _sat(s / big_phi)
        force_term = k_phi * _sat(self.force_gain(k_hat) * kp / k_phi)

        # adaptation (eq 54, 55): only in contact and in force control
        self.contact_time = np.where(contact & gate, self.contact_time + dt, 0.0)
        adapt = contact & gate & (self.contact_time > p.adapt_after_s)
        omega = lam**2 * p.f_d_n
        evidence = force_term if p.adaptation == "sliding" else f_err
        theta_rate = -p.gamma * float(np.sum(self.omega_bar[adapt] * evidence[adapt]))

        # α̂ (eq 53), gated; its acceleration enters ẍ_d
        rhs = (
            self.theta_hat * omega
            + theta_rate * self.omega_bar
            + (xdd_r + 2.0 * lam * xd_r + lam**2 * x_r)
            - tracking_term
            - force_term
        ) * gate_f
        alpha_acc = rhs - 2.0 * lam * alpha_rate - lam**2 * alpha
        xdd_des = xdd_r - alpha_acc
        nominal = xdd_des - 2.0 * lam * xd_err - lam**2 * x_err
        u = nominal - tracking_term  # eq 49

        # integrate the states over the sample
        phi_decay, phi_gain = self._phi_big
        rhs_big = p.v_diag * (p.v_diag - 1.0) * np.abs(nominal) + p.v_diag**2 * base
        self.boundary = phi_decay * self.boundary + phi_gain * rhs_big
        decay, gain = _first_order(k_hat, dt)
        self.phi = decay * self.phi + gain * (base + (p.v_diag - 1.0) * np.abs(u))
        for i in range(self.n):
            self.alpha[i] = self._alpha_ad @ self.alpha[i] + self._alpha_bd * rhs[i]
            self.gate_state[i] = self._gate_ad @ self.gate_state[i] + self._gate_bd * float(gate[i])
        self.int_x += x_err * dt
        self.int_f = np.where(gate, self.int_f + f_err * dt, self.int_f)  # rule 1
        if adapt.any():
            od, og = self._omega_bar_f
            self.omega_bar = np.where(adapt, od * self.omega_bar + og * omega, self.omega_bar)
            theta = self.theta_hat + theta_rate * dt
            lo, hi = 1.0 / p.k_hat_max_n_m, 1.0 / p.k_hat_min_n_m
            self.theta_hat = min(max(theta, lo), hi) if math.isfinite(theta) else self.theta_hat
        self.u_prev = u
        return SlidingModeOutput(
            u=u,
            x_d=x_des,
            s=s,
            boundary=big_phi,
            kp=kp,
            k_phi=k_phi,
            gate=gate_f,
            force_control=gate.copy(),
            k_hat=k_hat,
            adapting=bool(adapt.any()),
        )
