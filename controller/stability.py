"""Stability of the single-cylinder impedance loop with its environment (Nyquist, eq 10).

Salcudean et al., "Impedance control of a teleoperated mini excavator", §3.3: with the
position loop ``P`` (eq 1), the plant inverse ``P̂⁻¹`` (eq 36) and the impedance filter
``H`` (eq 39), the loop closed through the environment (eq 2, 8) is stable when
``Q = P P̂⁻¹`` is stable and the polar plot of

    L = Q ((M_e + M_R) s² + B_e s + K_e) / (M_D s² + B_D s + K_D)          (eq 10)

does not encircle −1. Here ``M_e = M_R = 0`` as in §5.2–5.3 (the inertia the load pin
sees is negligible), and the law is eq 38, whose filter is eq 39.

Two forms are analysed:

- **continuous** (:func:`continuous_loop`): eq 10 as the paper writes it;
- **discrete** (:func:`discrete_loop`): what runs at the scenario's rate. The controller
  samples ``l`` and ``f`` at ``t = k T``; it computes ``H`` by backward Euler, ``P̂⁻¹``
  and the position loop's derivative by backward differences (as :mod:`controller.laws`
  does); its command is held over the next period (ZOH), and the continuous part is
  discretised exactly for a held input. The force is sampled before the new command
  acts. This decides stability near the boundary: the sampled loop can be unstable
  where eq 10 in ``s`` is not (a pole at ``z < −1``, half the sampling rate).

The position loop ``P`` has two models (:attr:`LoopParameters.position_model`):

- ``"pd"`` (default): the scenario's PD loop (eq 33, gains ``K_p``, ``K_v``, run at the
  sampling rate) around the valve and cylinder as a velocity source,
  ``l̇ = G x_s``, ``τ_v ẋ_s = u − x_s`` (the spool's first-order lag; the main-valve
  overlap taken as compensated by ``u_s`` of eq 34). The velocity gain ``G`` (m/s per V)
  comes from the identified pole: at low frequency this loop is ``1 − s/(G K_p) + …``
  and eq 35 is ``1 − s/a + …``, hence ``G = a/K_p``.
- ``"eq35"``: ``P(s) = a/(s + a)`` as identified (eq 35), optionally followed by the
  spool lag ``1/(τ_v s + 1)``. The identification used a 0.5 Hz-wide excitation (Fig 3);
  the loops that go unstable here cross over at 5–150 Hz, where the PD's zero at
  ``K_p/K_v`` and the lag shape ``P``: this model misjudges them (docs/stability.md).

Everything here is pure (numbers in, numbers out) and SI: m, N, kg, s, rad/s, V.
The closed-loop poles are computed too (eigenvalues of the closed loop in state space),
as an independent check of the encirclement count (Nyquist: ``Z = N + P``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import signal

from hilcan.errors import ConfigError

__all__ = [
    "POSITION_MODELS",
    "TASK_PLANTS",
    "Loop",
    "LoopParameters",
    "Margins",
    "StabilityResult",
    "TaskLoop",
    "TaskLoopParameters",
    "TaskStabilityResult",
    "analyse",
    "analyse_task",
    "characteristic_loci",
    "closed_loop_poles",
    "continuous_loop",
    "cylinder_space",
    "discrete_loop",
    "frequency_grid",
    "frequency_response",
    "law_z",
    "loci_margins",
    "loop_gain_margin",
    "margins",
    "nyquist_encirclements",
    "oscillation_ratio",
    "task_continuous_response",
    "task_discrete_loop",
    "task_inertia_condition",
    "task_plant",
]

#: The models of the position loop ``P`` (see the module's docstring).
POSITION_MODELS = ("pd", "eq35")


@dataclass(frozen=True)
class LoopParameters:
    """The numbers eq 10 needs, SI.

    Attributes
    ----------
    m_d_kg, b_d_n_s_per_m, k_d_n_per_m : float
        Target inertia ``M_D`` (kg), damping ``B_D`` (N·s/m), stiffness ``K_D`` (N/m), eq 39.
    tau_s : float
        Time constant of ``P̂⁻¹ = 1 + τ s`` (eq 36), s.
    pole_per_s : float
        Identified pole ``a`` of the position loop ``P = a/(s + a)`` (eq 35), 1/s.
    k_e_n_per_m, b_e_n_s_per_m : float
        Environment stiffness ``K_e`` (N/m) and damping ``B_e`` (N·s/m), eq 2 and 37.
    dt_s : float
        Control period ``T``, s (the scenario's tick).
    kp_v_per_m, kv_v_s_per_m : float
        Position-loop gains ``K_p`` (V/m) and ``K_v`` (V·s/m) of eq 33 (``"pd"`` model).
    valve_lag_s : float
        Spool time constant ``τ_v``, s (0: none).
    position_model : str
        One of :data:`POSITION_MODELS`.
    bus_delay_s : float
        Sampled loop, ``"pd"`` model: the time from the sample at ``t_k`` to the valve
        taking the command computed from it (the sensor frames' and the command's queueing
        and wire time on the CAN bus, :mod:`can_bridge.wire`), s; 0: the ideal bus. It
        becomes whole periods of delay plus a fraction of one (modified z-transform of the
        held command).
    us_extend_v, us_retract_v : float
        Deadband compensation ``u_s`` of eq 34 (V), for the describing-function analysis
        (:mod:`controller.describing`); the linear loop takes it as cancelling the overlap.
    u_limit_v : float
        The command's saturation, V (describing-function analysis).
    """

    m_d_kg: float
    b_d_n_s_per_m: float
    k_d_n_per_m: float
    tau_s: float
    pole_per_s: float
    k_e_n_per_m: float
    b_e_n_s_per_m: float
    dt_s: float
    kp_v_per_m: float = 100.0
    kv_v_s_per_m: float = 15.0
    valve_lag_s: float = 0.0
    position_model: str = "pd"
    bus_delay_s: float = 0.0
    us_extend_v: float = 1.0
    us_retract_v: float = -1.3
    u_limit_v: float = 5.0

    def __post_init__(self) -> None:
        numbers = {k: v for k, v in vars(self).items() if k != "position_model"}
        problems = [
            f"{name} must be finite, got {value!r}"
            for name, value in numbers.items()
            if not math.isfinite(value)
        ]
        for name in ("m_d_kg", "k_d_n_per_m", "pole_per_s", "dt_s", "u_limit_v"):
            if not numbers[name] > 0.0:
                problems.append(f"{name} must be > 0, got {numbers[name]!r}")
        for name in (
            "b_d_n_s_per_m",
            "tau_s",
            "k_e_n_per_m",
            "b_e_n_s_per_m",
            "valve_lag_s",
            "bus_delay_s",
        ):
            if not numbers[name] >= 0.0:
                problems.append(f"{name} must be >= 0, got {numbers[name]!r}")
        if self.position_model not in POSITION_MODELS:
            problems.append(
                f"position_model must be one of {', '.join(POSITION_MODELS)}, "
                f"got {self.position_model!r}"
            )
        elif self.position_model == "eq35" and self.bus_delay_s > 0.0:
            problems.append("bus_delay_s needs the pd model (the delay is on the valve command)")
        elif self.position_model == "pd" and not (
            self.kp_v_per_m > 0.0 and self.kv_v_s_per_m >= 0.0
        ):
            problems.append("the pd model needs kp_v_per_m > 0 and kv_v_s_per_m >= 0")
        if problems:
            raise ConfigError("invalid stability analysis input", problems)

    @property
    def velocity_gain_m_per_s_per_v(self) -> float:
        """``G = a/K_p``: the valve's velocity per pilot volt implied by eq 35, m/(s·V)."""
        return self.pole_per_s / self.kp_v_per_m


@dataclass(frozen=True)
class Loop:
    """A loop transfer function ``L = num/den`` (coefficients, highest power first).

    Attributes
    ----------
    num, den : numpy.ndarray
        Polynomials in ``s`` (continuous, ``dt_s`` None) or in ``z`` (discrete).
    dt_s : float or None
        Sample period, s; None for continuous time.
    open_loop_poles : numpy.ndarray
        Poles of ``L`` (rad/s in ``s``, or dimensionless in ``z``).
    closed_loop_poles : numpy.ndarray
        Poles of the loop closed through the environment, eq 9 (same units).
    """

    num: NDArray[np.float64]
    den: NDArray[np.float64]
    dt_s: float | None
    open_loop_poles: NDArray[np.complex128]
    closed_loop_poles: NDArray[np.complex128]

    @property
    def discrete(self) -> bool:
        """True for the sampled loop."""
        return self.dt_s is not None

    def unstable(self, poles: NDArray[np.complex128]) -> int:
        """How many of ``poles`` are unstable (outside the unit circle, or in the right half)."""
        if self.discrete:
            return int(np.sum(np.abs(poles) > 1.0 + 1e-9))
        return int(np.sum(poles.real > 1e-9))


def _position_loop_s(p: LoopParameters) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``P(s)`` as numerator and denominator in ``s``."""
    lag = [p.valve_lag_s, 1.0]
    if p.position_model == "eq35":
        return np.array([p.pole_per_s]), np.polymul([1.0, p.pole_per_s], lag)  # eq 35 · lag
    g = p.velocity_gain_m_per_s_per_v
    pd = np.array([p.kv_v_s_per_m, p.kp_v_per_m])  # eq 33: K_p + K_v s
    num = g * pd  # l = G/(s(τ_v s + 1)) u, u = (K_p + K_v s)(l_d − l)
    return num, np.polyadd(np.polymul([1.0, 0.0], lag), num)


def continuous_loop(p: LoopParameters) -> Loop:
    """Eq 10 in ``s``: ``L = P P̂⁻¹ (B_e s + K_e)/(M_D s² + B_D s + K_D)``.

    Parameters
    ----------
    p : LoopParameters
        The loop; ``dt_s`` is not used (the PD of eq 33 taken continuous).

    Returns
    -------
    Loop
        Numerator and denominator in ``s``, open- and closed-loop poles (rad/s).
    """
    p_num, p_den = _position_loop_s(p)
    q_num = np.polymul(p_num, [p.tau_s, 1.0])  # Q = P P̂⁻¹, P̂⁻¹ = 1 + τ s (eq 36)
    e_num = np.array([p.b_e_n_s_per_m, p.k_e_n_per_m])  # eq 8 with M_e + M_R = 0
    h_den = np.array([p.m_d_kg, p.b_d_n_s_per_m, p.k_d_n_per_m])  # eq 39
    num = np.trim_zeros(np.polymul(q_num, e_num), "f")  # eq 10, numerator
    den = np.polymul(p_den, h_den)  # eq 10, denominator
    if len(num) > len(den):
        raise ConfigError("eq 10 is improper for these parameters")
    closed = np.polyadd(den, num)  # eq 9: 1 + L = 0
    return Loop(
        num=num,
        den=den,
        dt_s=None,
        open_loop_poles=np.roots(den).astype(np.complex128),
        closed_loop_poles=np.roots(closed).astype(np.complex128),
    )


def _controller_z(p: LoopParameters) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``K(z) = P̂⁻¹(z) H(z)`` with ``s → (z − 1)/(T z)`` (backward Euler, as the law runs)."""
    T = p.dt_s
    pinv_num = np.array([1.0 + p.tau_s / T, -p.tau_s / T])  # eq 36: 1 + τ (1 − z⁻¹)/T, × z
    pinv_den = np.array([1.0, 0.0])
    h_num = np.array([T * T, 0.0, 0.0])  # eq 39 with s = (z − 1)/(T z), × T² z²
    h_den = (
        p.m_d_kg * np.array([1.0, -2.0, 1.0])
        + p.b_d_n_s_per_m * T * np.array([1.0, -1.0, 0.0])
        + p.k_d_n_per_m * T * T * np.array([1.0, 0.0, 0.0])
    )
    return np.polymul(pinv_num, h_num), np.polymul(pinv_den, h_den)


def law_z(p: LoopParameters) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The law of eq 38 as it runs, ``K(z) = P̂⁻¹(z) H(z)`` (m/N): numerator, denominator."""
    return _controller_z(p)


def _zoh(a: NDArray, b: NDArray, dt_s: float) -> tuple[NDArray, NDArray]:
    c = np.zeros((1, a.shape[0]))
    ad, bd, *_ = signal.cont2discrete((a, b, c, np.zeros((1, 1))), dt_s, method="zoh")
    return ad, bd


def _force_path_z(p: LoopParameters) -> tuple[NDArray[np.float64], ...]:
    """The sampled path from ``l_d`` to the load-pin force: ``x⁺ = A x + B l_d``, ``f = C x``.

    ``f = K_e l + B_e l̇`` (eq 8 with ``M_e + M_R = 0`` and ``l_e`` constant) at the
    sample instant, before the new command acts.
    """
    if p.position_model == "eq35":
        num, den = _position_loop_s(p)
        a, b, c, _ = signal.tf2ss(num, den)
        c_f = p.k_e_n_per_m * c + p.b_e_n_s_per_m * (c @ a)  # eq 8: K_e l + B_e l̇
        d_f = p.b_e_n_s_per_m * (c @ b)  # l̇ follows l_d at once when P has no lag
        ad, bd = _zoh(a, b, p.dt_s)
        n = ad.shape[0]  # state [x; l_d⁻]: the part of f that follows l_d is a period late
        a_z = np.zeros((n + 1, n + 1))
        a_z[:n, :n] = ad
        return a_z, np.vstack([bd, [[1.0]]]), np.hstack([c_f, d_f])
    # pd: plant state [l, x_s]; l̇ = G x_s; x_s follows u with the spool lag
    g, T = p.velocity_gain_m_per_s_per_v, p.dt_s
    if p.valve_lag_s > 0.0:
        a = np.array([[0.0, g], [0.0, -1.0 / p.valve_lag_s]])
        b = np.array([[0.0], [1.0 / p.valve_lag_s]])
        ad, bd = _delayed_zoh(a, b, T, p.bus_delay_s)
        c_l = np.zeros((1, ad.shape[0]))
        c_v = np.zeros((1, ad.shape[0]))
        c_l[0, 0], c_v[0, 1] = 1.0, g
    else:  # no lag: the spool follows u; the velocity is a held state
        ad, bd = _held_velocity(g, T, p.bus_delay_s)
        c_l = np.zeros((1, ad.shape[0]))
        c_v = np.zeros((1, ad.shape[0]))
        c_l[0, 0], c_v[0, 1] = 1.0, g
    c_f = p.k_e_n_per_m * c_l + p.b_e_n_s_per_m * c_v  # eq 8
    # eq 33 at the sampling rate: u = K_p e + K_v (e − e⁻)/T, e = l_d − l; state [x; e⁻]
    kc = p.kp_v_per_m + p.kv_v_s_per_m / T
    n = ad.shape[0]
    a_z = np.zeros((n + 1, n + 1))
    a_z[:n, :n] = ad - bd @ (kc * c_l)
    a_z[:n, n:] = -bd * (p.kv_v_s_per_m / T)
    a_z[n:, :n] = -c_l
    b_z = np.vstack([bd * kc, [[1.0]]])
    return a_z, b_z, np.hstack([c_f, [[0.0]]])


def _held_velocity(g: float, dt_s: float, delay_s: float) -> tuple[NDArray, NDArray]:
    """No spool lag: ``l̇ = G u`` with ``u`` held and taken ``delay_s`` after its sample.

    State ``[l, u_{k−1}, …, u_{k−m−1}]`` for ``delay_s = m T + δ`` (``0 <= δ < T``); the
    second entry is the command acting at the sample instant. Over one period the rod moves
    ``G (δ u_{k−m−1} + (T − δ) u_{k−m})``; with no delay this is ``G T u_k``, the state
    ``[l, u_{k−1}]``.
    """
    m, frac = divmod(delay_s, dt_s)
    m = int(m)
    if m == 0 and frac <= 0.0:
        return np.array([[1.0, 0.0], [0.0, 0.0]]), np.array([[g * dt_s], [1.0]])
    n = m + 2  # l and the m + 1 commands u_{k-1} .. u_{k-m-1}
    a = np.zeros((n, n))
    b = np.zeros((n, 1))
    a[0, 0] = 1.0
    a[0, n - 1] = g * frac  # u_{k-m-1} acts for δ
    if m == 0:
        b[0, 0] = g * (dt_s - frac)  # u_k acts for the rest of the period
    else:
        a[0, n - 2] = g * (dt_s - frac)  # u_{k-m}
    b[1, 0] = 1.0  # u_{k-1}' = u_k
    for j in range(2, n):
        a[j, j - 1] = 1.0  # shift register
    # the velocity at the sample instant, before the new command acts, is G u_{k-m-1}:
    # move that entry second, where c_v reads it
    order = [0, n - 1, *range(1, n - 1)]
    return a[np.ix_(order, order)], b[order]


def _delayed_zoh(a: NDArray, b: NDArray, dt_s: float, delay_s: float) -> tuple[NDArray, NDArray]:
    """``ẋ = A x + B u`` with ``u`` held and taken ``delay_s = m T + δ`` after its sample:
    state ``[x; u_{k−1}; …; u_{k−m−1}]``, ``x⁺ = e^{AT} x + Γ₁ u_{k−m−1} + Γ₀ u_{k−m}`` with
    ``Γ₀ = ∫₀^{T−δ} e^{Aσ} dσ B`` and ``Γ₁ = e^{A(T−δ)} ∫₀^{δ} e^{Aσ} dσ B``."""
    m, frac = divmod(delay_s, dt_s)
    m = int(m)
    if m == 0 and frac <= 0.0:
        return _zoh(a, b, dt_s)
    nx = a.shape[0]
    ad, _ = _zoh(a, b, dt_s)
    ad_rest, gamma0 = _zoh(a, b, dt_s - frac)
    gamma1 = ad_rest @ _zoh(a, b, frac)[1] if frac > 0.0 else np.zeros_like(gamma0)
    n = nx + m + 1
    big_a = np.zeros((n, n))
    big_b = np.zeros((n, 1))
    big_a[:nx, :nx] = ad
    big_a[:nx, n - 1 : n] = gamma1
    if m == 0:
        big_b[:nx] = gamma0
    else:
        big_a[:nx, n - 2 : n - 1] = gamma0
    big_b[nx, 0] = 1.0
    for j in range(nx + 1, n):
        big_a[j, j - 1] = 1.0
    return big_a, big_b


def discrete_loop(p: LoopParameters) -> Loop:
    """Eq 10 as it runs at ``1/T``: ``L(z) = P̂⁻¹(z) H(z) G_f(z)``, ZOH on the command.

    ``G_f(z)`` is the sampled path from ``l_d`` to the load-pin force ``f`` through the
    position loop and the environment (eq 1, 8); ``P̂⁻¹(z) H(z)`` is the law (eq 38) as
    :class:`controller.laws.ImpedanceController` computes it.

    Parameters
    ----------
    p : LoopParameters
        The loop, with its period ``dt_s``.

    Returns
    -------
    Loop
        Numerator and denominator in ``z``, open- and closed-loop poles (dimensionless).
    """
    a_f, b_f, c_f = _force_path_z(p)
    g_num, g_den = signal.ss2tf(a_f, b_f, c_f, np.zeros((1, 1)))
    g_num = np.atleast_1d(np.squeeze(g_num))
    k_num, k_den = _controller_z(p)
    num = np.polymul(k_num, g_num)
    den = np.polymul(k_den, g_den)
    # closed loop in state space (independent of the polynomial algebra): l_d = −K f
    ak, bk, ck, dk = signal.tf2ss(k_num, k_den)
    n, m = a_f.shape[0], ak.shape[0]
    acl = np.zeros((n + m, n + m))
    acl[:n, :n] = a_f - b_f @ (dk @ c_f)
    acl[:n, n:] = -b_f @ ck
    acl[n:, :n] = bk @ c_f
    acl[n:, n:] = ak
    open_poles = np.concatenate([np.roots(k_den), np.linalg.eigvals(a_f)])
    return Loop(
        num=num,
        den=den,
        dt_s=p.dt_s,
        open_loop_poles=open_poles.astype(np.complex128),
        closed_loop_poles=np.linalg.eigvals(acl).astype(np.complex128),
    )


def closed_loop_poles(p: LoopParameters, discrete: bool = True) -> NDArray[np.complex128]:
    """Poles of the loop closed through the environment (eq 9).

    Parameters
    ----------
    p : LoopParameters
        The loop.
    discrete : bool, optional
        ``z``-plane poles of the sampled loop (default), else ``s``-plane poles of eq 10.

    Returns
    -------
    numpy.ndarray of complex
        The poles (dimensionless in ``z``, rad/s in ``s``).
    """
    return (discrete_loop(p) if discrete else continuous_loop(p)).closed_loop_poles


def frequency_grid(loop: Loop, n: int = 40001) -> NDArray[np.float64]:
    """Angular frequencies for the polar plot, rad/s, from 0 up.

    Geometric from 1e-3 rad/s to the Nyquist frequency ``π/T`` (discrete) or to 1e3
    times the largest pole or zero (continuous), with 0 prepended.

    Parameters
    ----------
    loop : Loop
        The loop.
    n : int, optional
        Number of frequencies.

    Returns
    -------
    numpy.ndarray
        ``n`` angular frequencies, rad/s, increasing.
    """
    if loop.discrete:
        top = math.pi / loop.dt_s
    else:
        roots = np.concatenate([np.roots(loop.num), loop.open_loop_poles, [1.0]])
        top = 1e3 * float(np.max(np.abs(roots)))
    return np.concatenate([[0.0], np.geomspace(1e-3, top, n - 1)])


def frequency_response(loop: Loop, omega_rad_s: NDArray[np.float64]) -> NDArray[np.complex128]:
    """``L(jω)``, or ``L(e^{jωT})`` for the sampled loop.

    Parameters
    ----------
    loop : Loop
        From :func:`continuous_loop` or :func:`discrete_loop`.
    omega_rad_s : numpy.ndarray
        Angular frequencies, rad/s.

    Returns
    -------
    numpy.ndarray of complex
        The loop's value at each frequency, dimensionless.
    """
    w = np.asarray(omega_rad_s, dtype=float)
    x = np.exp(1j * w * loop.dt_s) if loop.discrete else 1j * w
    return np.polyval(loop.num, x) / np.polyval(loop.den, x)


def nyquist_encirclements(loop: Loop, n: int = 40001) -> int:
    """Clockwise encirclements ``N`` of −1 by the full polar plot of ``L``.

    The phase of ``1 + L`` is unwrapped from ω = 0 to the Nyquist frequency (or to far
    above every pole and zero); the coefficients are real, so the plot for negative
    frequencies is the mirror image and the full contour turns twice as much.

    Parameters
    ----------
    loop : Loop
        The loop.
    n : int, optional
        Number of frequencies.

    Returns
    -------
    int
        ``N``; the closed loop has ``Z = N + P`` unstable poles (``P``: unstable poles of ``L``).
    """
    g = 1.0 + frequency_response(loop, frequency_grid(loop, n))
    turn = float(np.unwrap(np.angle(g))[-1] - np.angle(g[0]))
    return -round(turn / math.pi)  # full contour: 2 × turn / 2π, counter-clockwise positive


@dataclass(frozen=True)
class Margins:
    """Gain and phase margins of a loop (the worst crossing of each kind).

    Attributes
    ----------
    gain : float
        Gain margin, the factor on ``L`` that brings the nearest phase crossover to −1,
        dimensionless (inf: the plot never crosses the negative real axis).
    gain_rad_s : float
        Frequency of that phase crossover, rad/s (NaN if none).
    phase_deg : float
        Phase margin, degrees (inf: ``|L|`` never crosses 1).
    phase_rad_s : float
        Frequency of that gain crossover, rad/s (NaN if none).
    """

    gain: float
    gain_rad_s: float
    phase_deg: float
    phase_rad_s: float

    @property
    def gain_db(self) -> float:
        """Gain margin in dB."""
        return 20.0 * math.log10(self.gain) if self.gain > 0 else -math.inf


def margins(loop: Loop, n: int = 40001) -> Margins:
    """Gain and phase margins from the polar plot (crossings located by interpolation).

    Parameters
    ----------
    loop : Loop
        The loop.
    n : int, optional
        Number of frequencies.

    Returns
    -------
    Margins
        The smallest margin of each kind (in dB for gain, in degrees for phase).
    """
    w = frequency_grid(loop, n)
    return _margins_of(loop, w, frequency_response(loop, w))


@dataclass(frozen=True)
class StabilityResult:
    """The Nyquist verdict on one loop.

    Attributes
    ----------
    loop : Loop
        The loop analysed.
    encirclements : int
        Clockwise encirclements ``N`` of −1.
    open_loop_unstable : int
        Unstable poles ``P`` of ``L`` (0 when ``Q`` and ``H`` are stable, §3.3).
    closed_loop_unstable : int
        Unstable closed-loop poles counted directly (the check of ``Z = N + P``).
    margins : Margins
        Gain and phase margins.
    """

    loop: Loop
    encirclements: int
    open_loop_unstable: int
    closed_loop_unstable: int
    margins: Margins

    @property
    def stable(self) -> bool:
        """Nyquist: stable iff ``Z = N + P = 0``."""
        return self.encirclements + self.open_loop_unstable == 0

    @property
    def consistent(self) -> bool:
        """``N + P`` equals the number of unstable closed-loop poles."""
        return self.encirclements + self.open_loop_unstable == self.closed_loop_unstable

    @property
    def dominant_pole(self) -> complex:
        """The closed-loop pole of largest modulus (``z``) or real part (``s``)."""
        poles = self.loop.closed_loop_poles
        key = np.abs(poles) if self.loop.discrete else poles.real
        return complex(poles[int(np.argmax(key))])

    @property
    def dominant_hz(self) -> float:
        """Frequency of :attr:`dominant_pole`, Hz."""
        z = self.dominant_pole
        if self.loop.discrete:
            return abs(math.atan2(z.imag, z.real)) / (2.0 * math.pi * self.loop.dt_s)
        return abs(z.imag) / (2.0 * math.pi)


def analyse(p: LoopParameters, discrete: bool = True) -> StabilityResult:
    """The Nyquist criterion on eq 10 (sampled by default), with margins.

    Parameters
    ----------
    p : LoopParameters
        The loop.
    discrete : bool, optional
        Analyse the loop as it runs at ``1/dt_s`` (default), else eq 10 in ``s``.

    Returns
    -------
    StabilityResult
        Encirclements, unstable poles, margins; ``stable`` is the verdict.

    Examples
    --------
    The paper's design (§5.3) on its rope (eq 37), at 300 Hz:

    >>> p = LoopParameters(388.9, 1.61e4, 1e5, 0.22, 4.55, 2.5e5, 300.0, dt_s=1 / 300)
    >>> analyse(p).stable
    True
    """
    loop = discrete_loop(p) if discrete else continuous_loop(p)
    return StabilityResult(
        loop=loop,
        encirclements=nyquist_encirclements(loop),
        open_loop_unstable=loop.unstable(loop.open_loop_poles),
        closed_loop_unstable=loop.unstable(loop.closed_loop_poles),
        margins=margins(loop),
    )


def oscillation_ratio(
    t_s: NDArray[np.float64],
    x: NDArray[np.float64],
    early: tuple[float, float],
    late: tuple[float, float],
) -> float:
    """Peak-to-peak of ``x`` in the ``late`` window over that in the ``early`` one.

    A run that settles has a ratio near 0; a growing or sustained oscillation (a loop
    that went unstable and hit its saturation or lost contact) 1 or more.

    Parameters
    ----------
    t_s : numpy.ndarray
        Sample times, s.
    x : numpy.ndarray
        The signal (e.g. the load-pin force, N).
    early, late : tuple of float
        Windows ``(start, stop)``, s.

    Returns
    -------
    float
        The ratio, dimensionless (inf if the early window is flat).
    """
    t = np.asarray(t_s, dtype=float)
    v = np.asarray(x, dtype=float)

    def ptp(window: tuple[float, float]) -> float:
        sel = (t >= window[0]) & (t < window[1])
        if sel.sum() < 2:
            raise ConfigError(f"no samples in the window {window} s")
        return float(np.ptp(v[sel]))

    first = ptp(early)
    return ptp(late) / first if first > 0 else math.inf


# --------------------------------------------------------------------------- task space, eq 30
#
# The excavator arm of §4.2: n cylinders in cylinder space, linearised at a pose. The law is
# eq 25, l_d = P̂⁻¹ A₁⁻¹ [A₂ l₀ + J_cᵀ g − f − f_e0], the environment eq 26 in task space,
# and the load-pin forces f = A₃ l + … (eq 19 with eq 26, eq 31). The closed loop is
# [I + Q A₁⁻¹ A₃] l = … (eq 30): stable when Q and A₁⁻¹ are (for A₁⁻¹ the condition
# M_D > J_R⁻ᵀ D J_R⁻¹, checked first) and det[I + Q A₁⁻¹ A₃] does not encircle the origin
# (the multivariable Nyquist criterion). As for one cylinder the sampled loop decides: each
# cylinder's position loop is its PD (eq 33) at the sampling rate around its valve and
# cylinder (task_plant: a flow source into the cylinder's oil spring moving the arm, or a
# velocity source), the velocity gain G_i = a_i/K_p,i from its identified pole; the law's
# A₁⁻¹ by backward Euler and P̂⁻¹ by backward differences (as the arm's control program
# runs them); the command held over the period (ZOH).


def cylinder_space(
    j_r: NDArray[np.float64], j_c: NDArray[np.float64], d: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The arm in cylinder space (eq 19): ``J = J_R J_c`` and ``M_R = J_cᵀ D J_c``.

    The one implementation of eq 19, for the task-space law (its pose's J and M_R)
    and for the analysis (:class:`TaskLoopParameters`).

    Parameters
    ----------
    j_r : (n, n) array
        Arm Jacobian J_R, task velocity per joint rate (m/rad, rad/rad), eq 16.
    j_c : (n, n) array
        Cylinder Jacobian J_c, joint rate per cylinder speed (rad/m), eq 16.
    d : (n, n) array
        Joint-space inertia D(q), kg·m², eq 17.

    Returns
    -------
    j, m_r : numpy.ndarray
        ``J`` (task velocity per cylinder speed) and ``M_R`` (kg).
    """
    return j_r @ j_c, j_c.T @ d @ j_c


#: The cylinders' models of the task-space analysis (see :func:`task_plant`).
TASK_PLANTS = ("hydraulic", "pd")


@dataclass(frozen=True)
class TaskLoopParameters:
    """The numbers eq 30 needs at one pose, SI (``n`` cylinders, ``n`` task coordinates).

    Attributes
    ----------
    j_r : (n, n) array
        Arm Jacobian J_R (task velocity per joint rate; m/rad and rad/rad), eq 16.
    j_c : (n, n) array
        Cylinder Jacobian J_c (joint rate per cylinder speed, rad/m; diagonal), eq 16.
    d : (n, n) array
        Joint-space inertia D(q), kg·m², eq 17.
    m_d, b_d, k_d : (n, n) arrays
        Target impedance of eq 15 (kg, N·s/m, N/m; kg·m², N·m·s/rad, N·m/rad for angles).
    m_e, b_e, k_e : (n, n) arrays
        Environment of eq 26, same units.
    tau_s : (n,) array
        Time constants of P̂⁻¹ = diag(1 + τ_i s), s.
    pole_per_s : (n,) array
        Identified poles a_i of each position loop P_i = a_i/(s + a_i), 1/s.
    kp_v_per_m, kv_v_s_per_m : (n,) arrays
        PD gains of each position loop (eq 33), V/m and V·s/m.
    valve_lag_s : float
        Spool time constant τ_v, s (> 0: the inertia terms of A₃ need an acceleration).
    dt_s : float
        Control period, s.
    plant : str
        The cylinders' model, one of :data:`TASK_PLANTS` (see :func:`task_plant`).
    hydraulic_stiffness_n_per_m : (n,) array
        Each cylinder's oil spring k_h at the pose, N/m (``"hydraulic"``).
    cylinder_damping_n_s_per_m : (n,) array
        Each cylinder's viscous friction, N·s/m (``"hydraulic"``).
    """

    j_r: NDArray[np.float64]
    j_c: NDArray[np.float64]
    d: NDArray[np.float64]
    m_d: NDArray[np.float64]
    b_d: NDArray[np.float64]
    k_d: NDArray[np.float64]
    m_e: NDArray[np.float64]
    b_e: NDArray[np.float64]
    k_e: NDArray[np.float64]
    tau_s: NDArray[np.float64]
    pole_per_s: NDArray[np.float64]
    kp_v_per_m: NDArray[np.float64]
    kv_v_s_per_m: NDArray[np.float64]
    valve_lag_s: float
    dt_s: float
    plant: str = "hydraulic"
    hydraulic_stiffness_n_per_m: NDArray[np.float64] | None = None
    cylinder_damping_n_s_per_m: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        n = np.asarray(self.j_r).shape[0]
        problems = []
        if self.plant not in TASK_PLANTS:
            problems.append(f"plant must be one of {', '.join(TASK_PLANTS)}, got {self.plant!r}")
        elif self.plant == "hydraulic":
            for name in ("hydraulic_stiffness_n_per_m", "cylinder_damping_n_s_per_m"):
                v = getattr(self, name)
                if v is None or np.shape(v) != (n,) or not np.all(np.isfinite(v)):
                    problems.append(f"the hydraulic model needs {name}: {n} finite numbers")
                elif np.any(np.asarray(v) < 0.0) or (name[0] == "h" and np.any(np.asarray(v) <= 0)):
                    problems.append(f"{name} must be > 0 (damping >= 0)")
        for name in ("j_r", "j_c", "d", "m_d", "b_d", "k_d", "m_e", "b_e", "k_e"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (n, n) or not np.all(np.isfinite(v)):
                problems.append(f"{name} must be a finite {n}x{n} matrix, got shape {v.shape}")
        for name in ("tau_s", "pole_per_s", "kp_v_per_m", "kv_v_s_per_m"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (n,) or not np.all(np.isfinite(v)) or np.any(v < 0.0):
                problems.append(f"{name} must be {n} finite numbers >= 0")
        if not problems and (np.any(self.pole_per_s <= 0.0) or np.any(self.kp_v_per_m <= 0.0)):
            problems.append("pole_per_s and kp_v_per_m must be > 0")
        if not (math.isfinite(self.valve_lag_s) and self.valve_lag_s > 0.0):
            problems.append(f"valve_lag_s must be > 0, got {self.valve_lag_s!r}")
        if not (math.isfinite(self.dt_s) and self.dt_s > 0.0):
            problems.append(f"dt_s must be > 0, got {self.dt_s!r}")
        if not problems and abs(np.linalg.det(self.j_r)) < 1e-12:
            problems.append("J_R is singular at this pose")
        if problems:
            raise ConfigError("invalid task-space stability analysis input", problems)

    @property
    def n(self) -> int:
        """Number of cylinders."""
        return int(np.asarray(self.j_r).shape[0])

    @property
    def j(self) -> NDArray[np.float64]:
        """J = J_R J_c (task velocity per cylinder speed), eq 19."""
        return cylinder_space(self.j_r, self.j_c, self.d)[0]

    @property
    def m_r(self) -> NDArray[np.float64]:
        """M_R = J_cᵀ D J_c, the arm's inertia in cylinder space, kg (eq 19)."""
        return cylinder_space(self.j_r, self.j_c, self.d)[1]

    @property
    def a1(self) -> tuple[NDArray[np.float64], ...]:
        """A₁ = (JᵀM_D J − M_R) s² + JᵀB_D J s + JᵀK_D J as (s², s, 1) coefficients (eq 23)."""
        j = self.j
        return (j.T @ self.m_d @ j - self.m_r, j.T @ self.b_d @ j, j.T @ self.k_d @ j)

    @property
    def a3(self) -> tuple[NDArray[np.float64], ...]:
        """A₃ = (JᵀM_e J + M_R) s² + JᵀB_e J s + JᵀK_e J as (s², s, 1) coefficients (eq 31)."""
        j = self.j
        return (j.T @ self.m_e @ j + self.m_r, j.T @ self.b_e @ j, j.T @ self.k_e @ j)

    @property
    def velocity_gain_m_per_s_per_v(self) -> NDArray[np.float64]:
        """G_i = a_i/K_p,i: each valve's velocity per pilot volt implied by its pole, m/(s·V)."""
        return self.pole_per_s / self.kp_v_per_m


def task_inertia_condition(p: TaskLoopParameters) -> NDArray[np.float64]:
    """The eigenvalues of M_D − J_R⁻ᵀ D J_R⁻¹ (§4.2), ascending; all > 0 is the condition.

    When it holds, A₁'s leading coefficient JᵀM_D J − M_R = Jᵀ(M_D − J_R⁻ᵀ D J_R⁻¹)J is
    positive definite, and with B_D, K_D positive definite A₁⁻¹ is stable.

    Parameters
    ----------
    p : TaskLoopParameters
        The loop at a pose.

    Returns
    -------
    numpy.ndarray
        The eigenvalues (kg for the linear coordinates; mixed units for the angle).
    """
    jinv = np.linalg.inv(p.j_r)
    lam = jinv.T @ p.d @ jinv  # the arm's task-space inertia
    diff = p.m_d - lam
    return np.sort(np.linalg.eigvals(0.5 * (diff + diff.T)).real)


@dataclass(frozen=True)
class TaskLoop:
    """The sampled loop of eq 30 in state space, broken at the load-pin forces.

    ``x⁺ = A x + B ψ``, ``f = C x``: ``ψ`` is the force the law is fed (the loop is closed
    by ``ψ = f``), ``f`` the load-pin forces at the sample instants. So ``L(z) = −C(zI −
    A)⁻¹B`` and the characteristic matrix is ``I + L`` (eq 30).

    Attributes
    ----------
    a, b, c : numpy.ndarray
        State-space matrices.
    dt_s : float
        Sample period, s.
    """

    a: NDArray[np.float64]
    b: NDArray[np.float64]
    c: NDArray[np.float64]
    dt_s: float

    @property
    def open_loop_poles(self) -> NDArray[np.complex128]:
        """Eigenvalues of ``A`` (dimensionless, ``z``)."""
        return np.linalg.eigvals(self.a).astype(np.complex128)

    def closed_loop_poles(self, gain: float = 1.0) -> NDArray[np.complex128]:
        """Eigenvalues of ``A + gain · B C``: the loop closed with ``gain`` times the force."""
        return np.linalg.eigvals(self.a + gain * self.b @ self.c).astype(np.complex128)

    def response(self, omega_rad_s: NDArray[np.float64], chunk: int = 2048) -> NDArray:
        """``L(e^{jωT})`` at each frequency, shape ``(len(ω), n, n)``, dimensionless."""
        w = np.asarray(omega_rad_s, dtype=float)
        m = self.a.shape[0]
        out = []
        for start in range(0, len(w), chunk):
            z = np.exp(1j * w[start : start + chunk] * self.dt_s)
            lhs = z[:, None, None] * np.eye(m) - self.a[None]
            x = np.linalg.solve(lhs, np.broadcast_to(self.b, (len(z), *self.b.shape)))
            out.append(-self.c[None] @ x)
        return np.concatenate(out)


def task_plant(p: TaskLoopParameters) -> tuple[NDArray[np.float64], ...]:
    """The sampled cylinders and arm from the commands ``u`` to extensions and load-pin forces.

    ``x⁺ = A x + B u`` (``u`` held over the period), ``l = C_l x``, ``f = C_f x`` at the
    sample instants (deviations from the pose). Two models (:attr:`TaskLoopParameters.plant`):

    - ``"pd"``: each cylinder a velocity source through the spool lag, ``l̇ = G x_s``,
      ``τ_v ẋ_s = u − x_s`` (the stick cylinder's model), and the force ``f = A₃ l`` with
      ``l̈ = G (u − x_s)/τ_v`` (eq 31; the held command is a state). It feeds the arm's
      inertia M_R l̈ straight from the command to the load pins.
    - ``"hydraulic"`` (default): each valve a flow source, ``ẋ_v = G x_s`` (``x_v``: the
      displacement its flow would give, m), into the cylinder's oil spring ``k_h``: the load
      pin reads ``f = k_h (x_v − l) − c l̇``, and the arm with the ground moves by eq 19 and
      eq 26, ``(M_R + JᵀM_e J) l̈ = f − JᵀB_e J l̇ − JᵀK_e J l``. At low frequency it is the
        ``pd`` model; above the hydraulic resonances (a few Hz on an excavator arm) the oil
      spring, not the command, sets the inertial force.
    """
    n, T = p.n, p.dt_s
    g = np.diag(p.velocity_gain_m_per_s_per_v)
    tv = p.valve_lag_s
    z, eye = np.zeros((n, n)), np.eye(n)
    m3, b3, k3 = p.a3
    if p.plant == "pd":
        # state [l, x_s, u⁻]
        a = np.block([[z, g, z], [z, -eye / tv, z], [z, z, z]])
        b = np.vstack([z, eye / tv, z])
        ad, bd = _zoh(a, b, T)
        ad[2 * n :, :], bd[2 * n :, :] = 0.0, eye  # u⁻ is the command held now
        c_l = np.hstack([eye, z, z])
        c_f = np.hstack([k3, b3 @ g - m3 @ g / tv, m3 @ g / tv])  # eq 31
        return ad, bd, c_l, c_f
    # hydraulic: state [x_v, x_s, l, l̇]
    k_h, c = np.diag(p.hydraulic_stiffness_n_per_m), np.diag(p.cylinder_damping_n_s_per_m)
    m_inv = np.linalg.inv(m3)
    a = np.block(
        [
            [z, g, z, z],
            [z, -eye / tv, z, z],
            [z, z, z, eye],
            [m_inv @ k_h, z, -m_inv @ (k_h + k3), -m_inv @ (c + b3)],
        ]
    )
    b = np.vstack([z, eye / tv, z, z])
    ad, bd = _zoh(a, b, T)
    return ad, bd, np.hstack([z, z, eye, z]), np.hstack([k_h, z, -k_h, -c])


def task_discrete_loop(p: TaskLoopParameters) -> TaskLoop:
    """Eq 30 as it runs at ``1/T`` (see the section's comment), in state space.

    State: the sampled plant's (:func:`task_plant`); per cylinder the PD's previous error;
    the law's ``A₁⁻¹`` state ``[y, ẏ]``. At instant k the extensions and forces are sampled,
    the law computes ``y_k`` (backward Euler), ``l_d = P̂⁻¹ y`` (backward difference), the PD
    its command, which is held over the next period.

    Parameters
    ----------
    p : TaskLoopParameters
        The loop at a pose.

    Returns
    -------
    TaskLoop
        ``A``, ``B``, ``C`` of the open loop broken at the forces.
    """
    n, T = p.n, p.dt_s
    m1, b1, k1 = p.a1
    s_inv = np.linalg.inv(m1 / T**2 + b1 / T + k1)
    ad, bd, c_l, c_f = task_plant(p)
    tau, kp, kv = p.tau_s, p.kp_v_per_m, p.kv_v_s_per_m
    m = ad.shape[0]
    PL, E, Y, V = slice(0, m), slice(m, m + n), slice(m + n, m + 2 * n), slice(m + 2 * n, m + 3 * n)
    size = m + 3 * n

    def step(x: NDArray, psi: NDArray) -> NDArray:
        y_prev, v_prev = x[Y], x[V]
        rhs = -psi + m1 @ (y_prev / T**2 + v_prev / T) + b1 @ (y_prev / T)
        y = s_inv @ rhs  # A₁ y = −ψ, backward Euler (eq 25 without l₀, g, f_e0)
        v = (y - y_prev) / T
        l_d = y + tau * v  # P̂⁻¹ = 1 + τ s, backward difference
        e = l_d - c_l @ x[PL]
        u = kp * e + kv * (e - x[E]) / T  # eq 33 at the sampling rate
        out = np.zeros(size)
        out[PL] = ad @ x[PL] + bd @ u
        out[E], out[Y], out[V] = e, y, v
        return out

    eye = np.eye(size)
    a_o = np.column_stack([step(eye[k], np.zeros(n)) for k in range(size)])
    b_o = np.column_stack([step(np.zeros(size), np.eye(n)[k]) for k in range(n)])
    c_o = np.hstack([c_f, np.zeros((n, 3 * n))])
    return TaskLoop(a=a_o, b=b_o, c=c_o, dt_s=T)


def task_continuous_response(
    p: TaskLoopParameters, omega_rad_s: NDArray[np.float64]
) -> NDArray[np.complex128]:
    """``L(jω) = Q A₁⁻¹ A₃`` of eq 30 in ``s`` (no sampling), shape ``(len(ω), n, n)``.

    ``Q = diag(P_i (1 + τ_i s))`` with ``P_i`` the continuous PD loop around the valve,
    ``G_i (K_v s + K_p)/(s(τ_v s + 1) + G_i (K_v s + K_p))``.
    """
    s = 1j * np.asarray(omega_rad_s, dtype=float)
    g = p.velocity_gain_m_per_s_per_v
    pd = g[None, :] * (p.kv_v_s_per_m[None, :] * s[:, None] + p.kp_v_per_m[None, :])
    pos = pd / (s[:, None] * (p.valve_lag_s * s[:, None] + 1.0) + pd)
    q = pos * (1.0 + p.tau_s[None, :] * s[:, None])
    m1, b1, k1 = p.a1
    m3, b3, k3 = p.a3
    ss = s[:, None, None]
    a1 = m1[None] * ss**2 + b1[None] * ss + k1[None]
    a3 = m3[None] * ss**2 + b3[None] * ss + k3[None]
    return q[:, :, None] * np.linalg.solve(a1, a3)


def _track(eigs: NDArray[np.complex128]) -> NDArray[np.complex128]:
    """Eigenvalues per frequency reordered into continuous branches (characteristic loci):
    at each frequency the permutation nearest to the previous frequency's values."""
    import itertools

    out = eigs.copy()
    perms = np.array(list(itertools.permutations(range(eigs.shape[1]))))
    for k in range(1, len(out)):
        cost = np.abs(out[k][perms] - out[k - 1][None, :]).sum(axis=1)
        out[k] = out[k][perms[int(np.argmin(cost))]]
    return out


def characteristic_loci(response: NDArray[np.complex128]) -> NDArray[np.complex128]:
    """The eigenvalues of ``L`` at each frequency, tracked into branches, ``(len(ω), n)``."""
    return _track(np.linalg.eigvals(response))


def loci_margins(
    omega_rad_s: NDArray[np.float64], loci: NDArray[np.complex128], discrete: bool
) -> Margins:
    """Gain and phase margins of the characteristic loci (the worst branch of each kind).

    The gain margin is the factor ``k`` on the whole loop that makes ``det(I + k L)`` vanish
    at a crossing of the negative real axis by a locus; the phase margin the rotation
    ``e^{−jφ}`` of the whole loop that does so where a locus crosses ``|λ| = 1``.
    """
    best = Margins(math.inf, math.nan, math.inf, math.nan)
    for branch in loci.T:
        loop = Loop(
            num=np.array([1.0]),
            den=np.array([1.0]),
            dt_s=1.0 if discrete else None,
            open_loop_poles=np.zeros(0, dtype=complex),
            closed_loop_poles=np.zeros(0, dtype=complex),
        )
        m = _margins_of(loop, omega_rad_s, branch)
        gain = m.gain if abs(math.log(m.gain)) < abs(math.log(best.gain)) else best.gain
        gain_w = m.gain_rad_s if gain is m.gain else best.gain_rad_s
        phase = m.phase_deg if abs(m.phase_deg) < abs(best.phase_deg) else best.phase_deg
        phase_w = m.phase_rad_s if phase is m.phase_deg else best.phase_rad_s
        best = Margins(gain, gain_w, phase, phase_w)
    return best


def _margins_of(loop: Loop, w: NDArray[np.float64], L: NDArray[np.complex128]) -> Margins:
    """:func:`margins` on a given frequency response (``loop`` says whether it is sampled)."""
    gm, gm_w = math.inf, math.nan
    im = L.imag
    for k in np.flatnonzero(np.sign(im[:-1]) != np.sign(im[1:])):
        t = im[k] / (im[k] - im[k + 1]) if im[k] != im[k + 1] else 0.0
        re = L[k].real + t * (L[k + 1].real - L[k].real)
        if re < 0.0 and abs(math.log(-1.0 / re)) < abs(math.log(gm)):
            gm, gm_w = -1.0 / re, w[k] + t * (w[k + 1] - w[k])
    end = L[-1]
    real_end = abs(end.imag) < 1e-9 * max(1.0, abs(end)) and end.real < 0.0
    if loop.discrete and real_end and abs(math.log(-1.0 / end.real)) < abs(math.log(gm)):
        gm, gm_w = -1.0 / end.real, w[-1]  # the sampled loop is real at z = −1
    pm, pm_w = math.inf, math.nan
    mag = np.abs(L) - 1.0
    for k in np.flatnonzero(np.sign(mag[:-1]) != np.sign(mag[1:])):
        t = mag[k] / (mag[k] - mag[k + 1])
        x = L[k] + t * (L[k + 1] - L[k])
        phase = math.degrees(math.atan2(x.imag, x.real))
        margin = (phase + 180.0) if phase <= 0 else (phase - 180.0)
        if abs(margin) < abs(pm):
            pm, pm_w = margin, w[k] + t * (w[k + 1] - w[k])
    return Margins(gain=gm, gain_rad_s=gm_w, phase_deg=pm, phase_rad_s=pm_w)


@dataclass(frozen=True)
class TaskStabilityResult:
    """The multivariable Nyquist verdict on eq 30 at one pose.

    Attributes
    ----------
    condition : numpy.ndarray
        Eigenvalues of M_D − J_R⁻ᵀ D J_R⁻¹ (all > 0: the condition holds).
    omega_rad_s : numpy.ndarray
        The frequencies of the plot, rad/s.
    determinant : numpy.ndarray
        det[I + L] at those frequencies (eq 30).
    loci_omega_rad_s : numpy.ndarray
        The (coarser) frequencies of the loci, rad/s.
    loci : numpy.ndarray
        Characteristic loci (eigenvalues of L), ``(len(loci_omega_rad_s), n)``.
    encirclements : int
        Clockwise encirclements ``N`` of the origin by det[I + L] over the whole contour.
    open_loop_unstable : int
        Unstable poles ``P`` of the open loop (Q, A₁⁻¹).
    closed_loop_unstable : int or None
        Unstable closed-loop poles counted directly (None for the continuous form).
    margins : Margins
        The phase margin of the characteristic loci (:func:`loci_margins`); the gain margin
        of the sampled loop from its closed-loop poles (:func:`loop_gain_margin`), of the
        loci for the continuous form.
    dominant_pole : complex or None
        The closed-loop pole of largest modulus (sampled form).
    dt_s : float or None
        Sample period, s; None for eq 30 in ``s``.
    """

    condition: NDArray[np.float64]
    omega_rad_s: NDArray[np.float64]
    determinant: NDArray[np.complex128]
    loci_omega_rad_s: NDArray[np.float64]
    loci: NDArray[np.complex128]
    encirclements: int
    open_loop_unstable: int
    closed_loop_unstable: int | None
    margins: Margins
    dominant_pole: complex | None
    dt_s: float | None

    @property
    def condition_holds(self) -> bool:
        """M_D > J_R⁻ᵀ D J_R⁻¹ (positive definite difference)."""
        return bool(np.all(self.condition > 0.0))

    @property
    def stable(self) -> bool:
        """Nyquist: stable iff ``Z = N + P = 0``."""
        return self.encirclements + self.open_loop_unstable == 0

    @property
    def consistent(self) -> bool:
        """``N + P`` equals the unstable closed-loop poles (always, for the continuous form)."""
        if self.closed_loop_unstable is None:
            return True
        return self.encirclements + self.open_loop_unstable == self.closed_loop_unstable

    @property
    def dominant_hz(self) -> float:
        """Frequency of :attr:`dominant_pole`, Hz (NaN for the continuous form)."""
        z = self.dominant_pole
        if z is None or self.dt_s is None:
            return math.nan
        return abs(math.atan2(z.imag, z.real)) / (2.0 * math.pi * self.dt_s)


def loop_gain_margin(loop: TaskLoop, iterations: int = 40) -> tuple[float, float]:
    """The factor ``k`` on the whole loop (the forces fed to the law), nearest to 1 in log,
    at which the sampled closed loop ``A + k B C`` changes verdict, and the frequency of the
    pole that crosses the unit circle there, rad/s.

    From eigenvalues, not from a plot: on a stable loop ``k`` is how much more (or less)
    loop gain makes it unstable (the gain margin, ``k > 1`` for the usual loop); on an
    unstable one, the factor that would make it stable (``k < 1``: how far beyond the
    boundary it is). ``(inf, nan)`` when no ``k`` in 1e-3..1e3 does (e.g. A₁⁻¹ unstable).
    """
    stable = lambda k: bool(np.all(np.abs(loop.closed_loop_poles(k)) <= 1.0 + 1e-9))  # noqa: E731
    at_one = stable(1.0)
    best = (math.inf, math.nan)
    for direction in (1.0, -1.0):
        grid = np.geomspace(1.0, 1e3 if direction > 0 else 1e-3, 61)
        change = next((i for i, k in enumerate(grid) if stable(k) != at_one), None)
        if change is None:
            continue
        lo, hi = grid[change - 1], grid[change]
        for _ in range(iterations):
            mid = math.sqrt(lo * hi)
            lo, hi = (mid, hi) if stable(mid) == at_one else (lo, mid)
        if abs(math.log(hi)) < abs(math.log(best[0])):
            poles = loop.closed_loop_poles(hi)
            z = poles[int(np.argmin(np.abs(np.abs(poles) - 1.0)))]
            best = (float(hi), abs(math.atan2(z.imag, z.real)) / loop.dt_s)
    return best


def _det_encirclements(det: NDArray[np.complex128]) -> int:
    turn = float(np.unwrap(np.angle(det))[-1] - np.angle(det[0]))
    return -round(turn / math.pi)


def analyse_task(
    p: TaskLoopParameters, discrete: bool = True, n: int = 20001
) -> TaskStabilityResult:
    """The multivariable Nyquist criterion on eq 30 at a pose (sampled by default).

    First the condition M_D > J_R⁻ᵀ D J_R⁻¹; then the encirclements of the origin by
    det[I + Q A₁⁻¹ A₃] over the unit circle (or the imaginary axis), the open-loop unstable
    poles (nonzero when the condition fails), and for the sampled loop the closed-loop poles
    (the independent count of ``Z = N + P``); margins of the characteristic loci.

    Parameters
    ----------
    p : TaskLoopParameters
        The loop at a pose.
    discrete : bool, optional
        The loop as it runs at ``1/dt_s`` (default), else eq 30 in ``s``.
    n : int, optional
        Number of frequencies.

    Returns
    -------
    TaskStabilityResult
    """
    condition = task_inertia_condition(p)
    if discrete:
        loop = task_discrete_loop(p)
        w = np.concatenate([[0.0], np.geomspace(1e-3, math.pi / p.dt_s, n - 1)])
        resp = loop.response(w)
        open_unstable = int(np.sum(np.abs(loop.open_loop_poles) > 1.0 + 1e-9))
        closed = loop.closed_loop_poles()
        closed_unstable: int | None = int(np.sum(np.abs(closed) > 1.0 + 1e-9))
        dominant: complex | None = complex(closed[int(np.argmax(np.abs(closed)))])
        gain = loop_gain_margin(loop)
    else:
        m1, b1, k1 = p.a1
        roots = np.abs(np.concatenate([p.pole_per_s, [1.0 / p.valve_lag_s, 1.0]]))
        top = 1e3 * float(np.max(roots)) * (1.0 + float(np.max(np.abs(np.diag(b1)))))
        w = np.concatenate([[0.0], np.geomspace(1e-3, top, n - 1)])
        resp = task_continuous_response(p, w)
        # A₁⁻¹: poles of det A₁(s) (Q is stable: the PD loops around the valves are)
        open_unstable = int(np.sum(_a1_poles(m1, b1, k1).real > 1e-9))
        closed_unstable, dominant, gain = None, None, None
    det = np.linalg.det(np.eye(p.n)[None] + resp)
    every = max(1, (len(w) - 1) // 5000)  # the loci on a coarser grid (they need tracking)
    w_loci = w[::every]
    loci = characteristic_loci(resp[::every])
    margins_ = loci_margins(w_loci, loci, discrete)
    if gain is not None:
        margins_ = Margins(gain[0], gain[1], margins_.phase_deg, margins_.phase_rad_s)
    return TaskStabilityResult(
        condition=condition,
        omega_rad_s=w,
        determinant=det,
        loci_omega_rad_s=w_loci,
        loci=loci,
        encirclements=_det_encirclements(det),
        open_loop_unstable=open_unstable,
        closed_loop_unstable=closed_unstable,
        margins=margins_,
        dominant_pole=dominant,
        dt_s=p.dt_s if discrete else None,
    )


def _a1_poles(m1: NDArray, b1: NDArray, k1: NDArray) -> NDArray[np.complex128]:
    """Roots of det(M₁ s² + B₁ s + K₁): eigenvalues of the companion pencil."""
    n = m1.shape[0]
    a = np.block([[np.zeros((n, n)), np.eye(n)], [-k1, -b1]])
    e = np.block([[np.eye(n), np.zeros((n, n))], [np.zeros((n, n)), m1]])
    from scipy.linalg import eigvals

    lam = eigvals(a, e)
    return lam[np.isfinite(lam)].astype(np.complex128)
