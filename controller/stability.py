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
    "Loop",
    "LoopParameters",
    "Margins",
    "StabilityResult",
    "analyse",
    "closed_loop_poles",
    "continuous_loop",
    "discrete_loop",
    "frequency_grid",
    "frequency_response",
    "margins",
    "nyquist_encirclements",
    "oscillation_ratio",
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

    def __post_init__(self) -> None:
        numbers = {k: v for k, v in vars(self).items() if k != "position_model"}
        problems = [
            f"{name} must be finite, got {value!r}"
            for name, value in numbers.items()
            if not math.isfinite(value)
        ]
        for name in ("m_d_kg", "k_d_n_per_m", "pole_per_s", "dt_s"):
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
    L = frequency_response(loop, w)
    gm, gm_w = math.inf, math.nan
    im = L.imag
    for k in np.flatnonzero(np.sign(im[:-1]) != np.sign(im[1:])):
        t = im[k] / (im[k] - im[k + 1]) if im[k] != im[k + 1] else 0.0
        re = L[k].real + t * (L[k + 1].real - L[k].real)
        if re < 0.0 and abs(math.log(-1.0 / re)) < abs(math.log(gm)):
            gm, gm_w = -1.0 / re, w[k] + t * (w[k + 1] - w[k])
    end = L[-1].real  # the sampled loop is real at the Nyquist frequency (z = −1)
    if loop.discrete and end < 0.0 and abs(math.log(-1.0 / end)) < abs(math.log(gm)):
        gm, gm_w = -1.0 / end, w[-1]
    pm, pm_w = math.inf, math.nan
    mag = np.abs(L) - 1.0
    for k in np.flatnonzero(np.sign(mag[:-1]) != np.sign(mag[1:])):
        t = mag[k] / (mag[k] - mag[k + 1])
        x = L[k] + t * (L[k + 1] - L[k])
        phase = math.degrees(math.atan2(x.imag, x.real))  # (−180, 180]
        margin = (phase + 180.0) if phase <= 0 else (phase - 180.0)
        if abs(margin) < abs(pm):
            pm, pm_w = margin, w[k] + t * (w[k + 1] - w[k])
    return Margins(gain=gm, gain_rad_s=gm_w, phase_deg=pm, phase_rad_s=pm_w)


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
