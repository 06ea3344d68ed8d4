"""Describing-function analysis of the valve's nonlinearities in the contact loop.

The linear loop of eq 10 (:mod:`controller.stability`) takes the position-controlled cylinder
as linear: the PD of eq 33 around the valve, whose main-spool overlap the deadband
compensation ``u_s`` of eq 34 is taken to cancel. In the co-simulation it does not, at the
frequencies where the contact loop can go unstable: ``u_s`` is a relay (+1.0 V / −1.3 V,
switched by the sign of the tracking error) *before* the spool's lag, the overlap a dead
zone (no flow while the spool is within −1.3 V … +1.0 V) *after* it, and the command
saturates at ±5 V. A fast, small tracking error leaves the spool inside the overlap (no
flow at all: a dead zone for small fast signals), a large one saturates the command (the
loop's gain falls with amplitude). Neither can be seen by a linear criterion.

This module applies harmonic balance (the describing function) to that chain, sampled as it
runs. Its input is the sequence of tracking errors ``e_k = l_d − l`` at the control instants;
the chain (:class:`ValveChain`, :func:`chain_response`) is the PD with its backward
difference, ``u_s``, the saturation, the held command, the spool's first-order lag (solved
exactly between samples), the overlap and the velocity gain ``G`` beyond it. Its outputs
are the rod's mean velocity over each period ``w_k = (l_{k+1} − l_k)/T`` and its velocity
at the sample instants ``v_k`` (the environment's damping force). For ``e_k = b +
A cos(ω k T)`` the describing functions are the ratios of the outputs' fundamentals to
``A`` (:func:`describing_function`); the bias ``b`` is the one at which the rod's mean
velocity is zero, as the loop's integrator (the rod's position) demands of any periodic
solution.

The rest of the loop is linear: the flow's displacement ``x_v = T w/(z − 1)`` moves the rod
through the oil column, the piston's mass and the seal friction (:class:`Rod`, the friction by
its own describing function at the rod's velocity amplitude), ``l = R(jω) x_v``; the load pin
reads ``f = K_e l + B_e l̇`` (eq 8, ``M_e = M_R = 0``), the law returns ``l_d = −P̂⁻¹(z) H(z)
f`` (eq 38) and ``e = l_d − l``. A periodic solution of amplitude ``A`` at ``ω`` exists where

    1 + Λ(A, ω) = 0,   Λ = (1 + P̂⁻¹ H (K_e + jω B_e)) R(jω) T N_w/(z − 1),  z = e^{jωT}

(:func:`harmonic_balance`). For each amplitude the loop's "gain at its phase crossover"
``r(A)`` (the largest ``−Λ`` where ``Λ`` is real and negative) says whether an oscillation of
that size grows (``r > 1``) or decays; a limit cycle sits where ``r`` passes 1, and is
stable (sustained) where ``r`` falls through 1 as ``A`` grows (Loeb's criterion). With the
valve made linear (no ``u_s``, overlap or saturation) and the oil rigid (``R = 1``),
``1 + Λ = 0`` is the sampled loop's characteristic equation on the unit circle (tested: ``r``
passes 1 where :func:`controller.stability.analyse` changes verdict).

The verdict (:func:`verdict`): a stable limit cycle at ``(A*, f*)`` → "limit cycle"; else
``r > 1`` at the largest amplitudes the valve can reach (the saturation does not bound the
oscillation: it grows until contact is lost) → "unstable"; else "stable" (a disturbance of
any size up to the largest analysed decays, or grows only beyond an unstable limit cycle
that is reported).

Where the linear verdict and the harmonic balance disagree, a third stage checks them on the
same reduced model in the time domain (:func:`sampled_orbits`): the sampled loop with every
nonlinearity kept as it is (the chain, the oil column, the piston's mass, the seal's tanh
friction and the unilateral rope, :func:`sampled_loop`) run from its rest with the rod
displaced, both ways and by three amplitudes; the orbits that do not decay are the loop's
sustained oscillations, whatever their waveform (a relaxation driven by saturated chatter,
which no sinusoid balances, among them).

Several cylinders in task space (eq 30): :func:`task_harmonic_balance_per_cylinder` breaks
the multivariable loop at the valves, gives each cylinder's chain its own amplitude (the
eigenvector of the critical characteristic locus, iterated to a fixed point, and continued from
the neighbouring amplitudes' fixed points: the map has more than one) and each seal's
friction its describing function at its own cylinder's velocity amplitude
(:class:`SealFriction`); :func:`task_harmonic_balance` is the cruder form with one amplitude
on every cylinder and the friction linearised at rest.

Pure functions, SI: m, m/s, V, s, rad/s.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray
from scipy import signal

from hilcan.errors import ConfigError

if TYPE_CHECKING:
    from controller.stability import LoopParameters, TaskLoopParameters

__all__ = [
    "HarmonicBalance",
    "LimitCycle",
    "NonlinearResult",
    "OrbitCheck",
    "Rod",
    "SampledRun",
    "SealFriction",
    "ValveChain",
    "analyse_nonlinear",
    "chain_response",
    "describing_function",
    "harmonic_balance",
    "oil_stiffness",
    "relative_describing_function",
    "rest_stretch",
    "sampled_loop",
    "sampled_orbits",
    "task_harmonic_balance",
    "task_harmonic_balance_per_cylinder",
    "valve_velocity_gains",
    "verdict",
]


@dataclass(frozen=True)
class ValveChain:
    """The sampled chain from the tracking error to the rod's velocity (SI).

    Attributes
    ----------
    kp_v_per_m, kv_v_s_per_m : float
        PD gains of eq 33, V/m and V·s/m.
    us_extend_v, us_retract_v : float
        Deadband compensation ``u_s`` of eq 34 for ``e >= 0`` and ``e < 0``, V.
    u_limit_v : float
        Saturation of the command, V.
    spool_lag_s : float
        The spool's time constant ``τ_v``, s.
    overlap_pos_v, overlap_neg_v : float
        The main spool's overlap: no flow for ``−overlap_neg_v < x_s < overlap_pos_v``, V.
    velocity_gain_m_per_s_per_v : float
        Rod velocity per volt of spool beyond the overlap, extending, m/(s·V).
    retract_gain_m_per_s_per_v : float or None
        The same retracting (None: as extending).
    dt_s : float
        Control period ``T``, s.
    substeps : int
        Points per period at which the spool is evaluated (midpoint rule).
    """

    kp_v_per_m: float
    kv_v_s_per_m: float
    us_extend_v: float
    us_retract_v: float
    u_limit_v: float
    spool_lag_s: float
    overlap_pos_v: float
    overlap_neg_v: float
    velocity_gain_m_per_s_per_v: float
    dt_s: float
    retract_gain_m_per_s_per_v: float | None = None
    substeps: int = 4

    def __post_init__(self) -> None:
        values = {k: v for k, v in vars(self).items() if k != "substeps"}
        values["retract_gain_m_per_s_per_v"] = self.retract_gain
        problems = [f"{k} must be finite" for k, v in values.items() if not math.isfinite(v)]
        for k in (
            "spool_lag_s",
            "dt_s",
            "u_limit_v",
            "velocity_gain_m_per_s_per_v",
            "retract_gain_m_per_s_per_v",
        ):
            if math.isfinite(values[k]) and not values[k] > 0.0:
                problems.append(f"{k} must be > 0, got {values[k]!r}")
        for k in ("kp_v_per_m", "kv_v_s_per_m", "overlap_pos_v", "overlap_neg_v"):
            if math.isfinite(values[k]) and not values[k] >= 0.0:
                problems.append(f"{k} must be >= 0, got {values[k]!r}")
        if self.substeps < 1:
            problems.append("substeps must be >= 1")
        if problems:
            raise ConfigError("invalid valve chain", problems)

    @property
    def retract_gain(self) -> float:
        """Rod velocity per volt of spool beyond the overlap, retracting, m/(s·V)."""
        if self.retract_gain_m_per_s_per_v is None:
            return self.velocity_gain_m_per_s_per_v
        return self.retract_gain_m_per_s_per_v

    def linear(self) -> ValveChain:
        """The same chain with the valve made linear: no ``u_s``, overlap or saturation."""
        from dataclasses import replace

        return replace(
            self,
            us_extend_v=0.0,
            us_retract_v=0.0,
            u_limit_v=1e12,
            overlap_pos_v=0.0,
            overlap_neg_v=0.0,
            retract_gain_m_per_s_per_v=None,
        )


def chain_response(
    chain: ValveChain, e_m: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The chain driven by the tracking errors ``e_k`` (along the last axis).

    Parameters
    ----------
    chain : ValveChain
        The chain.
    e_m : numpy.ndarray
        Tracking errors ``l_d − l`` at the control instants, m; shape ``(..., K)``.

    Returns
    -------
    w, v : numpy.ndarray
        The rod's mean velocity over each period and its velocity at each sample instant
        (before the new command acts), m/s, the shape of ``e_m``. The spool starts at rest
        at the first command.
    """
    c = chain
    e = np.asarray(e_m, dtype=float)
    T, tau = c.dt_s, c.spool_lag_s
    de = np.diff(e, axis=-1, prepend=e[..., :1]) / T  # backward difference, 0 at first
    u = c.kp_v_per_m * e + c.kv_v_s_per_m * de + np.where(e >= 0.0, c.us_extend_v, c.us_retract_v)
    u = np.clip(u, -c.u_limit_v, c.u_limit_v)  # eq 33, saturated
    alpha = math.exp(-T / tau)
    # x_{k+1} = α x_k + (1 − α) u_k, x_0 = u_0 (the spool at rest at the first command)
    x = signal.lfilter([0.0, 1.0 - alpha], [1.0, -alpha], u, axis=-1)
    x = x + u[..., :1] * alpha ** np.arange(e.shape[-1])
    sigma = (np.arange(c.substeps) + 0.5) / c.substeps * T
    decay = np.exp(-sigma / tau)
    x_in = u[..., None] + (x - u)[..., None] * decay  # the spool within each period

    g_pos, g_neg = c.velocity_gain_m_per_s_per_v, c.retract_gain

    def flow(xs: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.where(
            xs > c.overlap_pos_v,
            g_pos * (xs - c.overlap_pos_v),
            np.where(xs < -c.overlap_neg_v, g_neg * (xs + c.overlap_neg_v), 0.0),
        )

    return flow(x_in).mean(axis=-1), flow(x)


def _samples(omega_rad_s: float, dt_s: float) -> tuple[int, int]:
    """A transient to discard and a window of (close to) whole periods, in samples."""
    skip = 60
    if omega_rad_s * dt_s >= math.pi * (1.0 - 1e-9):
        return skip, 128
    period = 2.0 * math.pi / (omega_rad_s * dt_s)
    periods = max(6, math.ceil(300.0 / period))
    return skip, max(2, round(periods * period))


def describing_function(
    chain: ValveChain,
    amplitude_m: NDArray[np.float64],
    omega_rad_s: float,
    iterations: int = 4,
    biases: int = 9,
) -> tuple[NDArray[np.complex128], NDArray[np.complex128], NDArray[np.float64]]:
    """The describing functions of the chain for ``e_k = b + A cos(ω k T)``.

    The bias ``b`` (per amplitude) is the one at which the rod's mean velocity is zero (the
    loop's integrator demands it of a periodic solution): a grid of ``biases`` values over
    ``|b| <= 1.05 A``, refined ``iterations`` times around the sign change; where the mean is
    zero over a range of biases (the spool stays within its overlap), the middle of it.

    Parameters
    ----------
    chain : ValveChain
        The chain.
    amplitude_m : numpy.ndarray
        Amplitudes ``A`` of the tracking error, m (> 0).
    omega_rad_s : float
        Angular frequency, rad/s, up to the Nyquist frequency ``π/T``.
    iterations, biases : int, optional
        Refinements of the bias and values per refinement.

    Returns
    -------
    n_w, n_v : numpy.ndarray of complex
        Fundamentals of ``w`` and ``v`` over ``A`` (m/s per m), one per amplitude.
    bias : numpy.ndarray
        The bias ``b`` found, m.
    """
    amp = np.atleast_1d(np.asarray(amplitude_m, dtype=float))
    T = chain.dt_s
    skip, window = _samples(omega_rad_s, T)
    k = np.arange(skip + window)
    wave = np.cos(omega_rad_s * k * T)
    lo = -1.05 * amp - 1e-9
    hi = 1.05 * amp + 1e-9
    for _ in range(iterations):
        grid = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, biases)[None, :]
        e = grid[..., None] + amp[:, None, None] * wave
        w, _ = chain_response(chain, e)
        mean = w[..., skip:].mean(axis=-1)
        scale = chain.velocity_gain_m_per_s_per_v * 1e-9
        neg, pos = mean < -scale, mean > scale
        # the last bias with mean < 0 and the first with mean > 0 bracket the zero (or range)
        i_lo = np.where(neg.any(axis=1), biases - 1 - np.argmax(neg[:, ::-1], axis=1), 0)
        i_hi = np.where(pos.any(axis=1), np.argmax(pos, axis=1), biases - 1)
        rows = np.arange(len(amp))
        lo, hi = grid[rows, i_lo], grid[rows, np.maximum(i_hi, i_lo)]
    bias = 0.5 * (lo + hi)
    e = bias[:, None] + amp[:, None] * wave
    w, v = chain_response(chain, e)
    phasor = np.exp(-1j * omega_rad_s * k[skip:] * T)
    factor = 1.0 if omega_rad_s * T >= math.pi * (1.0 - 1e-9) else 2.0
    e1 = factor * ((e[:, skip:] - bias[:, None]) * phasor).mean(axis=-1)
    w1 = factor * (w[:, skip:] * phasor).mean(axis=-1)
    v1 = factor * (v[:, skip:] * phasor).mean(axis=-1)
    return w1 / e1, v1 / e1, bias


@dataclass(frozen=True)
class LimitCycle:
    """A periodic solution of the harmonic balance.

    Attributes
    ----------
    amplitude_m : float
        Amplitude of the tracking error ``e = l_d − l``, m.
    hz : float
        Frequency, Hz.
    stable : bool
        True for a sustained limit cycle (``r`` falls through 1 as the amplitude grows),
        False for the boundary beyond which disturbances grow.
    force_amplitude_n : float
        Amplitude of the load-pin force's fundamental there, N.
    """

    amplitude_m: float
    hz: float
    stable: bool
    force_amplitude_n: float


@dataclass(frozen=True)
class HarmonicBalance:
    """The harmonic balance over amplitudes.

    Attributes
    ----------
    amplitude_m : numpy.ndarray
        Amplitudes of the tracking error analysed, m.
    omega_rad_s : numpy.ndarray
        Frequencies analysed, rad/s.
    loop : numpy.ndarray of complex
        ``Λ(A, ω)``, shape ``(len(amplitude_m), len(omega_rad_s))``.
    crossover_gain : numpy.ndarray
        ``r(A)``: the largest ``−Λ`` where ``Λ`` crosses the negative real axis (0: none).
    crossover_rad_s : numpy.ndarray
        The frequency of that crossing, rad/s (NaN: none).
    limit_cycles : tuple of LimitCycle
        Where ``r`` passes 1, smallest amplitude first.
    """

    amplitude_m: NDArray[np.float64]
    omega_rad_s: NDArray[np.float64]
    loop: NDArray[np.complex128]
    crossover_gain: NDArray[np.float64]
    crossover_rad_s: NDArray[np.float64]
    limit_cycles: tuple[LimitCycle, ...]


def _crossings(
    w: NDArray[np.float64], lam: NDArray[np.complex128]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per row of ``lam`` (over ``w``): the largest −Λ at a crossing of the negative real
    axis (interpolated; the last point counts when Λ is real there, z = −1) and its ω."""
    gain = np.zeros(lam.shape[0])
    where = np.full(lam.shape[0], math.nan)
    for i, row in enumerate(lam):
        im = row.imag
        for k in np.flatnonzero(np.sign(im[:-1]) != np.sign(im[1:])):
            t = im[k] / (im[k] - im[k + 1]) if im[k] != im[k + 1] else 0.0
            re = row[k].real + t * (row[k + 1].real - row[k].real)
            if re < 0.0 and -re > gain[i]:
                gain[i], where[i] = -re, w[k] + t * (w[k + 1] - w[k])
        end = row[-1]
        if abs(end.imag) <= 1e-6 * max(abs(end), 1e-30) and -end.real > gain[i]:
            gain[i], where[i] = -end.real, w[-1]
    return gain, where


@dataclass(frozen=True)
class Rod:
    """The rod between the valve's flow and the environment (SI).

    The valve's flow displaces ``x_v`` (m of rod travel); the oil in the two chambers is a
    spring ``k_h`` between it and the rod, which carries its mass ``m``, the seal friction
    ``F_c tanh(v/v_ε) + c_v v`` and the environment: ``m l̈ = k_h (x_v − l) − F_fric −
    K_e l − B_e l̇``. The friction enters by its describing function at the rod's velocity
    amplitude (:meth:`friction_damping`).

    Attributes
    ----------
    oil_stiffness_n_per_m : float
        ``k_h = β (A_A²/V_A + A_B²/V_B)`` at the operating point, N/m.
    mass_kg : float
        Moving mass on the cylinder's side of the load pin, kg.
    friction_coulomb_n, friction_v_eps_m_s, friction_viscous_n_s_per_m : float
        The seal friction's ``F_c`` (N), ``v_ε`` (m/s) and ``c_v`` (N·s/m).
    """

    oil_stiffness_n_per_m: float
    mass_kg: float
    friction_coulomb_n: float
    friction_v_eps_m_s: float
    friction_viscous_n_s_per_m: float

    def friction_damping(self, velocity_amplitude_m_s: NDArray[np.float64]) -> NDArray:
        """The friction's describing function for ``v = V sin θ``: ``c_v + (1/πV) ∫₀^{2π}
        F_c tanh(V sin θ/v_ε) sin θ dθ``, N·s/m (``c_v + F_c/v_ε`` as ``V → 0``)."""
        v = np.maximum(np.atleast_1d(np.asarray(velocity_amplitude_m_s, dtype=float)), 1e-12)
        theta = (np.arange(256) + 0.5) * (2.0 * math.pi / 256)
        s = np.sin(theta)
        f = self.friction_coulomb_n * np.tanh(v[..., None] * s / self.friction_v_eps_m_s)
        return self.friction_viscous_n_s_per_m + (f * s).mean(axis=-1) * 2.0 / v

    def response(
        self, omega_rad_s: NDArray, k_e_n_per_m: float, b_e_n_s_per_m: float, damping: NDArray
    ) -> NDArray[np.complex128]:
        """``l/x_v = k_h/(m s² + (c + B_e) s + k_h + K_e)`` at ``s = jω`` (``c``: ``damping``)."""
        s = 1j * np.asarray(omega_rad_s, dtype=float)
        k_h = self.oil_stiffness_n_per_m
        return k_h / (self.mass_kg * s**2 + (damping + b_e_n_s_per_m) * s + k_h + k_e_n_per_m)


def harmonic_balance(
    chain: ValveChain,
    controller_z: tuple[NDArray[np.float64], NDArray[np.float64]],
    k_e_n_per_m: float,
    b_e_n_s_per_m: float,
    rod: Rod | None = None,
    amplitude_m: NDArray[np.float64] | None = None,
    omega_rad_s: NDArray[np.float64] | None = None,
) -> HarmonicBalance:
    """``Λ(A, ω)`` of the contact loop over amplitudes and frequencies, and its limit cycles.

    ``Λ = (1 + K(z)(K_e + jω B_e)) R(jω) T N_w/(z − 1)``: the chain's mean velocity
    ``N_w e`` integrated over the periods is the flow's displacement ``x_v``, the rod
    (:class:`Rod`; ``R = 1`` without one: a rigid oil column) moves ``l = R x_v``, the
    load pin reads ``f = K_e l + B_e l̇`` (eq 8), the law returns ``l_d = −K(z) f`` and
    ``e = l_d − l``: ``(1 + Λ) e = 0``.

    Parameters
    ----------
    chain : ValveChain
        The valve chain.
    controller_z : tuple of numpy.ndarray
        Numerator and denominator in ``z`` of the law ``K(z) = P̂⁻¹(z) H(z)`` (eq 38), m/N.
    k_e_n_per_m, b_e_n_s_per_m : float
        The environment, N/m and N·s/m (eq 8).
    rod : Rod, optional
        The oil column, mass and friction between the valve and the environment.
    amplitude_m : numpy.ndarray, optional
        Tracking-error amplitudes, m (default 24 from 10 µm to 30 mm).
    omega_rad_s : numpy.ndarray, optional
        Frequencies, rad/s (default 1 Hz to the Nyquist frequency, 66 values).

    Returns
    -------
    HarmonicBalance
    """
    T = chain.dt_s
    amp = np.geomspace(1e-5, 3e-2, 24) if amplitude_m is None else np.asarray(amplitude_m)
    if omega_rad_s is None:
        omega_rad_s = np.concatenate(
            [
                np.geomspace(2.0 * math.pi, 0.96 * math.pi / T, 60),
                np.linspace(0.97, 1.0, 6) * math.pi / T,
            ]
        )
    w = np.asarray(omega_rad_s, dtype=float)
    n_w = np.zeros((len(amp), len(w)), dtype=complex)
    for j, om in enumerate(w):
        n_w[:, j], _, _ = describing_function(chain, amp, float(om))
    z = np.exp(1j * w * T)
    k_num, k_den = controller_z
    kz = np.polyval(k_num, z) / np.polyval(k_den, z)
    x_v = T * n_w / (z - 1.0)  # flow displacement per unit e
    if rod is None:
        r = np.ones_like(x_v)
    else:
        k_h = rod.oil_stiffness_n_per_m
        speed = np.abs(n_w) * amp[:, None] * k_h / (k_h + k_e_n_per_m)
        c = rod.friction_damping(speed)
        r = rod.response(w[None, :], k_e_n_per_m, b_e_n_s_per_m, c)
    l_per_e = r * x_v
    f_per_e = (k_e_n_per_m + 1j * w * b_e_n_s_per_m) * l_per_e
    lam = l_per_e + kz * f_per_e
    gain, where = _crossings(w, lam)
    cycles = _limit_cycles(
        amp, gain, where, lambda i, om: float(abs(f_per_e[i, np.argmin(np.abs(w - om))]))
    )
    return HarmonicBalance(
        amplitude_m=amp,
        omega_rad_s=w,
        loop=lam,
        crossover_gain=gain,
        crossover_rad_s=where,
        limit_cycles=tuple(cycles),
    )


def verdict(hb: HarmonicBalance) -> tuple[str, LimitCycle | None]:
    """The extended verdict: ``"limit cycle"``, ``"unstable"`` or ``"stable"``.

    A stable limit cycle (the smallest) → ``"limit cycle"`` with it; else ``r > 1`` at the
    largest amplitude analysed (growth the saturation does not bound) → ``"unstable"``; else
    ``"stable"``, with the unstable limit cycle beyond which disturbances would grow, if any.

    Parameters
    ----------
    hb : HarmonicBalance

    Returns
    -------
    tuple
        The verdict and the limit cycle it refers to (or None).
    """
    sustained = [c for c in hb.limit_cycles if c.stable]
    if sustained:
        return "limit cycle", sustained[0]
    if hb.crossover_gain[-1] > 1.0:
        return "unstable", None
    boundary = [c for c in hb.limit_cycles if not c.stable]
    return "stable", boundary[0] if boundary else None


def oil_stiffness(
    bulk_modulus_pa: float,
    area_a_m2: float,
    area_b_m2: float,
    volume_a_m3: float,
    volume_b_m3: float,
) -> float:
    """The two chambers' oil spring on the rod, ``β (A_A²/V_A + A_B²/V_B)``, N/m."""
    return bulk_modulus_pa * (area_a_m2**2 / volume_a_m3 + area_b_m2**2 / volume_b_m3)


def valve_velocity_gains(
    area_a_m2: float,
    area_b_m2: float,
    supply_pa: float,
    rated_flow_m3_s: float,
    rated_dp_pa: float,
    u_sat_v: float,
    overlap_pos_v: float,
    overlap_neg_v: float,
    load_n: float = 0.0,
) -> tuple[float, float]:
    """The rod's steady velocity per volt of spool beyond the overlap, from the orifices.

    Both metering edges open together (four-way valve, orifice flow ``q = o q_n √(Δp/Δp_n)``,
    opening ``o`` growing linearly from the overlap to full at ``u_sat_v``), tank at 0, the
    rod pushing ``load_n`` against the environment: extending, ``A_A v = o k √(p_s − p_A)``,
    ``A_B v = o k √p_B`` and ``p_A A_A − p_B A_B = F`` give ``v = o k √((A_A p_s − F)/(A_A³ +
    A_B³))``; retracting, ``v = o k √((A_B p_s + F)/(A_A³ + A_B³))`` (``k = q_n/√Δp_n``).

    Returns
    -------
    tuple of float
        Extending and retracting gains, m/(s·V).
    """
    k = rated_flow_m3_s / math.sqrt(rated_dp_pa)
    cube = area_a_m2**3 + area_b_m2**3
    extend = k * math.sqrt(max(area_a_m2 * supply_pa - load_n, 0.0) / cube)
    retract = k * math.sqrt(max(area_b_m2 * supply_pa + load_n, 0.0) / cube)
    return extend / (u_sat_v - overlap_pos_v), retract / (u_sat_v - overlap_neg_v)


@dataclass(frozen=True)
class NonlinearResult:
    """The describing-function verdict on the stick cylinder's contact loop.

    Attributes
    ----------
    verdict : str
        ``"stable"``, ``"unstable"`` or ``"limit cycle"`` (:func:`verdict`).
    cycle : LimitCycle or None
        The sustained limit cycle (``"limit cycle"``), or the unstable one beyond which
        disturbances grow (``"stable"``), if any.
    balance : HarmonicBalance
        The harmonic balance behind it.
    chain : ValveChain
    rod : Rod
    orbits : OrbitCheck or None
        The third stage, run where the linear verdict and the harmonic balance disagree
        (:func:`sampled_orbits`); None where they agree.
    """

    verdict: str
    cycle: LimitCycle | None
    balance: HarmonicBalance
    chain: ValveChain
    rod: Rod
    orbits: OrbitCheck | None = None

    @property
    def final_verdict(self) -> str:
        """``"stable"`` or not: the orbits' where they were checked, else :attr:`verdict`
        (``"oscillates"``: a sustained orbit of the sampled loop)."""
        if self.orbits is None:
            return self.verdict
        return "stable" if self.orbits.settles else "oscillates"

    @property
    def text(self) -> str:
        """One line: the verdict with the limit cycle's frequency and amplitudes."""
        c = self.cycle
        if self.verdict == "limit cycle" and c is not None:
            return (
                f"limit cycle predicted: ~{c.hz:.0f} Hz, amplitude {1e3 * c.amplitude_m:.1g} mm "
                f"of l_d - l, {c.force_amplitude_n:.0f} N of force"
            )
        if self.verdict == "stable" and c is not None:
            return (
                f"stable (disturbances beyond {1e3 * c.amplitude_m:.2g} mm of l_d - l at "
                f"~{c.hz:.0f} Hz would grow)"
            )
        return self.verdict


def analyse_nonlinear(
    p: LoopParameters,
    plant: Mapping[str, float],
    controller_z: tuple[NDArray, NDArray],
    linear_stable: bool | None = None,
    rest_l0_m: float | None = None,
) -> NonlinearResult:
    """The describing-function analysis of the stick cylinder's loop (see the module).

    Parameters
    ----------
    p : controller.stability.LoopParameters
        The linear loop (gains, environment, rate).
    plant : mapping
        The plant's parameters (``hc_cylinder`` names: bore, rod, dead volumes, bulk modulus,
        supply, valve rating, overlap, saturation, friction, piston mass, rope contact).
    controller_z : tuple of numpy.ndarray
        The law ``K(z) = P̂⁻¹(z) H(z)`` (:func:`controller.stability.law_z`).
    linear_stable : bool, optional
        The linear verdict (:func:`controller.stability.analyse`): where the harmonic
        balance disagrees with it, the orbits of the sampled loop are checked
        (:func:`sampled_orbits`) and decide.
    rest_l0_m : float, optional
        The nominal extension ``l₀`` the loop rests at, m (default the rope's contact): the
        rest stretches the rope by ``(l₀ − contact)/(1 + K_e/K_D)`` (eq 12), ≥ 0.

    Returns
    -------
    NonlinearResult
    """
    a_a = 0.25 * math.pi * plant["bore_diameter_m"] ** 2
    a_b = a_a - 0.25 * math.pi * plant["rod_diameter_m"] ** 2
    l_m = plant["rope_contact_m"]  # the contact: where the loop rests
    k_h = oil_stiffness(
        plant["bulk_modulus_Pa"],
        a_a,
        a_b,
        plant["dead_volume_A_m3"] + a_a * l_m,
        plant["dead_volume_B_m3"] + a_b * (plant["stroke_m"] - l_m),
    )
    rod = Rod(
        oil_stiffness_n_per_m=k_h,
        mass_kg=plant["piston_mass_kg"] + plant.get("load_mass_kg", 0.0),
        friction_coulomb_n=plant["friction_coulomb_N"],
        friction_v_eps_m_s=plant["friction_v_eps_m_s"],
        friction_viscous_n_s_per_m=plant["friction_viscous_Ns_m"],
    )
    g_ext, g_ret = valve_velocity_gains(
        a_a,
        a_b,
        plant["p_supply_Pa"] - plant.get("p_tank_Pa", 0.0),
        plant["valve_rated_flow_m3_s"],
        plant["valve_rated_dp_Pa"],
        plant["u_sat_V"],
        plant["deadband_pos_V"],
        plant["deadband_neg_V"],
    )
    chain = ValveChain(
        kp_v_per_m=p.kp_v_per_m,
        kv_v_s_per_m=p.kv_v_s_per_m,
        us_extend_v=p.us_extend_v,
        us_retract_v=p.us_retract_v,
        u_limit_v=min(p.u_limit_v, plant["u_sat_V"]),
        spool_lag_s=plant["spool_time_constant_s"],
        overlap_pos_v=plant["deadband_pos_V"],
        overlap_neg_v=plant["deadband_neg_V"],
        velocity_gain_m_per_s_per_v=g_ext,
        retract_gain_m_per_s_per_v=g_ret,
        dt_s=p.dt_s,
    )
    hb = harmonic_balance(chain, controller_z, p.k_e_n_per_m, p.b_e_n_s_per_m, rod=rod)
    v, cycle = verdict(hb)
    orbits = None
    if linear_stable is not None and linear_stable != (v == "stable"):
        stretch = rest_stretch(p, l_m, l_m if rest_l0_m is None else rest_l0_m)
        orbits = sampled_orbits(chain, rod, controller_z, p.k_e_n_per_m, p.b_e_n_s_per_m, stretch)
    return NonlinearResult(verdict=v, cycle=cycle, balance=hb, chain=chain, rod=rod, orbits=orbits)


def rest_stretch(p: LoopParameters, contact_m: float, l0_m: float) -> float:
    """The rope's stretch at the loop's rest for a nominal extension ``l0_m``, m: eq 12's
    ``(l₀ − contact)/(1 + K_e/K_D)``, 0 where ``l₀`` leaves the rope slack."""
    return max(l0_m - contact_m, 0.0) / (1.0 + p.k_e_n_per_m / p.k_d_n_per_m)


#: The fraction of its first half second's force peak-to-peak below which an orbit of
#: :func:`sampled_orbits` counts as having returned to rest over its last half second.
ORBIT_DECAY = 0.1


@dataclass(frozen=True)
class SampledRun:
    """Runs of the sampled nonlinear loop (:func:`sampled_loop`), one column per start.

    Attributes
    ----------
    t_s : numpy.ndarray
        The control instants ``kT``, s.
    force_n, error_m, command_v : numpy.ndarray
        At each instant (rows) and per start (columns): the load-pin force (the rope's), the
        tracking error ``l_d − l`` and the command ``u`` sent, N, m, V.
    """

    t_s: NDArray[np.float64]
    force_n: NDArray[np.float64]
    error_m: NDArray[np.float64]
    command_v: NDArray[np.float64]


def sampled_loop(
    chain: ValveChain,
    rod: Rod,
    controller_z: tuple[NDArray[np.float64], NDArray[np.float64]],
    k_e_n_per_m: float,
    b_e_n_s_per_m: float,
    rest_stretch_m: float,
    displacement_m: NDArray[np.float64],
    duration_s: float,
    substeps: int = 16,
) -> SampledRun:
    """The stick cylinder's contact loop as it runs, on the analysis's reduced model.

    At each instant ``kT`` the rope's force ``f`` and the rod's ``l`` are sampled; the law
    returns ``l_d − l_rest = −K(z)(f − f_0)`` (``K = P̂⁻¹H``, eq 38, as the controller runs
    it); the chain's PD with its backward difference, ``u_s``, the saturation give the
    command, held over the period; within it the spool follows its lag exactly, the flow
    beyond the overlap (:class:`ValveChain`'s gains) displaces ``x_v``, and the rod
    (:class:`Rod`: the oil column ``k_h``, the mass, the friction ``F_c tanh(v/v_ε) +
    c_v v`` itself, not its describing function) meets the rope, which pulls back only while
    taut: ``f = max(K_e s + B_e l̇, 0)`` for a stretch ``s > 0``, else 0. The rod's motion is
    integrated by ``substeps`` linearly implicit Euler steps per period (the friction at rest
    is stiff: ``m/(F_c/v_ε)`` ≈ 0.2 ms).

    Parameters
    ----------
    chain, rod : ValveChain, Rod
        As :func:`harmonic_balance` takes them.
    controller_z : tuple of numpy.ndarray
        The law ``K(z)``, m/N (:func:`controller.stability.law_z`).
    k_e_n_per_m, b_e_n_s_per_m : float
        The rope, N/m and N·s/m.
    rest_stretch_m : float
        The rope's stretch at the loop's rest, m (the rest force is ``K_e`` times it).
    displacement_m : numpy.ndarray
        The starts: the rod displaced by these from its rest (the oil column as at rest, the
        controller and the spool at rest), m, one run each.
    duration_s : float
        The horizon, s.
    substeps : int, optional
        Integration steps per period.

    Returns
    -------
    SampledRun
    """
    c = chain
    T, h = c.dt_s, c.dt_s / substeps
    num, den = (np.asarray(a, dtype=float) for a in controller_z)
    num, den = np.r_[np.zeros(len(den) - len(num)), num] / den[0], den / den[0]
    state = np.zeros((len(displacement_m), len(den) - 1))  # K(z), transposed direct form II
    y = np.asarray(displacement_m, dtype=float).copy()  # rod from its rest, m
    x_v = y.copy()  # flow displacement: the oil column as at rest
    v = np.zeros_like(y)
    e_last = np.zeros_like(y)
    x_s = np.full_like(y, np.clip(c.us_extend_v, -c.u_limit_v, c.u_limit_v))  # at e = 0
    f_0 = k_e_n_per_m * rest_stretch_m
    m, k_h = rod.mass_kg, rod.oil_stiffness_n_per_m
    f_c, v_eps = rod.friction_coulomb_n, rod.friction_v_eps_m_s
    c_v = rod.friction_viscous_n_s_per_m
    lag_full, lag_half = math.exp(-h / c.spool_lag_s), math.exp(-0.5 * h / c.spool_lag_s)
    n = round(duration_s / T)
    out = np.zeros((3, n, len(y)))

    def rope(y: NDArray, v: NDArray) -> tuple[NDArray, NDArray]:
        """The rope's pull and whether it acts (taut and pulling)."""
        pull = np.where(y + rest_stretch_m > 0.0, k_e_n_per_m * (y + rest_stretch_m), 0.0)
        pull = np.where(pull > 0.0, pull + b_e_n_s_per_m * v, 0.0)
        return np.maximum(pull, 0.0), pull > 0.0

    for k in range(n):
        f, _ = rope(y, v)
        df = f - f_0
        kf = num[0] * df + state[:, 0]
        for i in range(state.shape[1] - 1):
            state[:, i] = num[i + 1] * df - den[i + 1] * kf + state[:, i + 1]
        state[:, -1] = num[-1] * df - den[-1] * kf
        e = -kf - y  # l_d − l, both from the rest (eq 38)
        u = c.kp_v_per_m * e + c.kv_v_s_per_m * (e - e_last) / T  # eq 33, backward difference
        u = np.clip(
            u + np.where(e >= 0.0, c.us_extend_v, c.us_retract_v), -c.u_limit_v, c.u_limit_v
        )
        e_last = e
        out[:, k] = f, e, u
        for _ in range(substeps):
            mid = u + (x_s - u) * lag_half
            x_s = u + (x_s - u) * lag_full
            x_v = x_v + h * np.where(
                mid > c.overlap_pos_v,
                c.velocity_gain_m_per_s_per_v * (mid - c.overlap_pos_v),
                np.where(mid < -c.overlap_neg_v, c.retract_gain * (mid + c.overlap_neg_v), 0.0),
            )
            pull, taut = rope(y, v)
            th = np.tanh(v / v_eps)
            force = k_h * (x_v - y) + f_0 - f_c * th - c_v * v - pull
            d_y = -k_h - np.where(taut, k_e_n_per_m, 0.0)
            d_v = -f_c / v_eps * (1.0 - th * th) - c_v - np.where(taut, b_e_n_s_per_m, 0.0)
            v = v + (h / m) * (force + d_y * h * v) / (1.0 - (h / m) * (d_y * h + d_v))
            y = y + h * v
    return SampledRun(np.arange(n) * T, *out)


@dataclass(frozen=True)
class OrbitCheck:
    """The sampled loop's orbits from its rest displaced (:func:`sampled_orbits`).

    Attributes
    ----------
    displacement_m : numpy.ndarray
        The starts, m.
    decay : numpy.ndarray
        Per start, the force's peak-to-peak over the last half second over that of the
        first.
    late_force_ptp_n : numpy.ndarray
        Per start, the force's peak-to-peak over the last half second, N.
    horizon_s : float
    force_hz, command_hz : float
        Of the orbit that decays least, the strongest frequency of the force and of the
        command over the horizon's second half, Hz.
    saturated, slack : float
        Of that orbit over the second half, the fraction of periods whose command is
        saturated and in which the rope is slack.
    """

    displacement_m: NDArray[np.float64]
    decay: NDArray[np.float64]
    late_force_ptp_n: NDArray[np.float64]
    horizon_s: float
    force_hz: float
    command_hz: float
    saturated: float
    slack: float

    @property
    def settles(self) -> bool:
        """Every orbit returns to rest (its decay below :data:`ORBIT_DECAY`)."""
        return bool(np.all(self.decay < ORBIT_DECAY))

    @property
    def text(self) -> str:
        """One line: the verdict with the sustained orbit's character."""
        mm = ", ".join(f"{1e3 * d:+.3g}" for d in self.displacement_m)
        if self.settles:
            return (
                f"settles from every start (rod displaced {mm} mm; in {self.horizon_s:g} s the "
                f"force's peak-to-peak falls to {float(self.decay.max()):.2g} of its first "
                "half second's or less)"
            )
        held = int(np.sum(self.decay >= ORBIT_DECAY))
        return (
            f"sustained oscillation from {held} of {len(self.decay)} starts (rod displaced "
            f"{mm} mm): force {float(self.late_force_ptp_n.max()):.0f} N peak-to-peak at "
            f"~{self.force_hz:.2g} Hz, command at ~{self.command_hz:.0f} Hz, saturated in "
            f"{100 * self.saturated:.0f} % of the periods, rope slack in {100 * self.slack:.0f} %"
        )


def _strongest_hz(x: NDArray[np.float64], dt_s: float) -> float:
    """The strongest frequency of ``x`` (Hann window, mean removed, zero-padded eightfold:
    the peak of a window that holds few slow cycles interpolated), Hz."""
    n = 8 * len(x)
    spectrum = np.abs(np.fft.rfft((x - x.mean()) * np.hanning(len(x)), n))
    return float(np.fft.rfftfreq(n, dt_s)[np.argmax(spectrum)])


def sampled_orbits(
    chain: ValveChain,
    rod: Rod,
    controller_z: tuple[NDArray[np.float64], NDArray[np.float64]],
    k_e_n_per_m: float,
    b_e_n_s_per_m: float,
    rest_stretch_m: float,
    displacement_m: NDArray[np.float64] | None = None,
    horizon_s: float = 3.0,
) -> OrbitCheck:
    """Whether the sampled nonlinear loop returns to rest when its rod is displaced.

    A bounded-horizon check of the orbits of :func:`sampled_loop`: from each start the
    force's peak-to-peak over the horizon's last half second against that over its first;
    every one below :data:`ORBIT_DECAY` → the loop settles, else the orbit that does not
    decay is a sustained oscillation of the reduced model, of whatever waveform.

    Parameters
    ----------
    chain, rod, controller_z, k_e_n_per_m, b_e_n_s_per_m, rest_stretch_m
        As :func:`sampled_loop`.
    displacement_m : numpy.ndarray, optional
        The starts, m (default ±0.3, ±3, ±30 mm: the amplitudes of the harmonic balance).
    horizon_s : float, optional
        The horizon, s.

    Returns
    -------
    OrbitCheck
    """
    amp = np.array([3e-4, 3e-3, 3e-2])
    starts = np.r_[amp, -amp] if displacement_m is None else np.asarray(displacement_m)
    run = sampled_loop(
        chain, rod, controller_z, k_e_n_per_m, b_e_n_s_per_m, rest_stretch_m, starts, horizon_s
    )
    t = run.t_s
    early, late = t < 0.5, t >= horizon_s - 0.5
    first = np.ptp(run.force_n[early], axis=0)
    last = np.ptp(run.force_n[late], axis=0)
    decay = last / np.maximum(first, 1e-12)
    worst = int(np.argmax(decay))
    half = t >= 0.5 * horizon_s
    return OrbitCheck(
        displacement_m=starts,
        decay=decay,
        late_force_ptp_n=last,
        horizon_s=horizon_s,
        force_hz=_strongest_hz(run.force_n[half, worst], chain.dt_s),
        command_hz=_strongest_hz(run.command_v[half, worst], chain.dt_s),
        saturated=float(np.mean(np.abs(run.command_v[half, worst]) >= chain.u_limit_v)),
        slack=float(np.mean(run.force_n[half, worst] <= 0.0)),
    )


def relative_describing_function(
    chain: ValveChain, amplitude_m: NDArray[np.float64], omega_rad_s: NDArray[np.float64]
) -> NDArray[np.complex128]:
    """``n(A, ω) = N_w/N_w,lin``: the chain's describing function over that of the same chain
    made linear (:meth:`ValveChain.linear`), shape ``(len(A), len(ω))``, dimensionless.

    The factor by which the valve's nonlinearities scale a linear loop that takes the valve
    as linear (1: no effect; 0: the spool stays within its overlap).
    """
    amp = np.asarray(amplitude_m, dtype=float)
    w = np.asarray(omega_rad_s, dtype=float)
    out = np.zeros((len(amp), len(w)), dtype=complex)
    lin = chain.linear()
    for j, om in enumerate(w):
        n, _, _ = describing_function(chain, amp, float(om))
        n_lin, _, _ = describing_function(lin, amp[:1], float(om))
        out[:, j] = n / n_lin[0]
    return out


def task_harmonic_balance(
    chain: ValveChain,
    omega_rad_s: NDArray[np.float64],
    loci: NDArray[np.complex128],
    amplitude_m: NDArray[np.float64] | None = None,
    grid_rad_s: NDArray[np.float64] | None = None,
) -> HarmonicBalance:
    """The harmonic balance of a multivariable loop whose valves are all ``chain``.

    Each cylinder's valve enters the linear loop ``L(ω)`` (eq 30, broken at the forces,
    :func:`controller.stability.analyse_task`) through its chain; with the same tracking-error
    amplitude ``A`` on every cylinder (the describing functions then scale ``L`` by the one
    factor ``n(A, ω)``, :func:`relative_describing_function`), the characteristic loci of the
    loop with the valves' nonlinearities are ``n λ_k``. ``Λ`` here is the locus that comes
    nearest to −1 at each frequency; the rest is :func:`harmonic_balance`'s.

    Parameters
    ----------
    chain : ValveChain
        Every cylinder's valve chain (all alike).
    omega_rad_s, loci : numpy.ndarray
        The linear loop's characteristic loci ``λ_k(ω)``, shape ``(len(ω), n)``.
    amplitude_m : numpy.ndarray, optional
        Tracking-error amplitudes, m (default 20 from 10 µm to 30 mm).
    grid_rad_s : numpy.ndarray, optional
        The frequencies at which ``n`` is computed (interpolated between; default 50 from
        1 Hz to the Nyquist frequency).

    Returns
    -------
    HarmonicBalance
        ``force_amplitude_n`` of its cycles is NaN (not computed for the loop broken at the
        forces).
    """
    T = chain.dt_s
    amp = np.geomspace(1e-5, 3e-2, 20) if amplitude_m is None else np.asarray(amplitude_m)
    grid = np.geomspace(2.0 * math.pi, math.pi / T, 50) if grid_rad_s is None else grid_rad_s
    n_grid = relative_describing_function(chain, amp, grid)
    w = np.asarray(omega_rad_s, dtype=float)
    keep = (w >= grid[0]) & (w <= grid[-1])
    w = w[keep]
    lam_k = np.asarray(loci)[keep]
    lw, lg = np.log(w), np.log(grid)
    n = np.array([np.interp(lw, lg, row.real) + 1j * np.interp(lw, lg, row.imag) for row in n_grid])
    gain = np.zeros(len(amp))
    where = np.full(len(amp), math.nan)
    rows = []
    for k in range(lam_k.shape[1]):
        lam = n * lam_k[None, :, k]
        g, om = _crossings(w, lam)
        better = g > gain
        gain, where = np.where(better, g, gain), np.where(better, om, where)
        rows.append(lam)
    return HarmonicBalance(
        amplitude_m=amp,
        omega_rad_s=w,
        loop=_nearest_locus(rows),
        crossover_gain=gain,
        crossover_rad_s=where,
        limit_cycles=_limit_cycles(amp, gain, where, lambda i, om: math.nan),
    )


def _limit_cycles(
    amp: np.ndarray,
    gain: np.ndarray,
    where: np.ndarray,
    force_per_m: Callable[[int, float], float],
) -> tuple[LimitCycle, ...]:
    """The limit cycles where the crossover gain passes 1 between two amplitudes: the
    amplitude interpolated on a log scale, the frequency and the force per metre of
    amplitude (``force_per_m(i, ω)``) at the nearer amplitude ``i``; stable when the
    gain falls through 1."""
    cycles = []
    for i in range(len(amp) - 1):
        g0, g1 = gain[i] - 1.0, gain[i + 1] - 1.0
        if g0 == 0.0 or np.sign(g0) == np.sign(g1):
            continue
        t = g0 / (g0 - g1)
        a_star = float(math.exp(math.log(amp[i]) + t * (math.log(amp[i + 1]) - math.log(amp[i]))))
        i_near = i if t < 0.5 else i + 1
        om = float(where[i_near])
        cycles.append(
            LimitCycle(
                amplitude_m=a_star,
                hz=om / (2.0 * math.pi),
                stable=bool(g1 < g0),
                force_amplitude_n=force_per_m(i_near, om) * a_star,
            )
        )
    return tuple(cycles)


def _nearest_locus(rows: list[np.ndarray]) -> np.ndarray:
    """Per (amplitude, ω), the characteristic locus nearest to −1 (rows: one per locus)."""
    stacked = np.stack(rows)
    nearest = np.argmin(np.abs(stacked + 1.0), axis=0)
    return np.take_along_axis(stacked, nearest[None], axis=0)[0]


@dataclass(frozen=True)
class SealFriction:
    """Each cylinder's seal friction ``F_c,i tanh(v/v_ε) + c_v,i v`` (SI).

    Attributes
    ----------
    coulomb_n : (n,) array
        Coulomb parts ``F_c,i``, N.
    viscous_n_s_per_m : (n,) array
        Viscous parts ``c_v,i``, N·s/m.
    v_eps_m_s : float
        The smoothing velocity ``v_ε``, m/s.
    """

    coulomb_n: NDArray[np.float64]
    viscous_n_s_per_m: NDArray[np.float64]
    v_eps_m_s: float

    def damping(self, velocity_amplitude_m_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """Each cylinder's friction by its describing function at its own velocity amplitude
        (the last axis: the cylinders), N·s/m (:meth:`Rod.friction_damping`, per cylinder)."""
        v = np.maximum(np.asarray(velocity_amplitude_m_s, dtype=float), 1e-12)
        theta = (np.arange(64) + 0.5) * (2.0 * math.pi / 64)
        s = np.sin(theta)
        f = np.tanh(v[..., None] * s / self.v_eps_m_s)
        coulomb = np.asarray(self.coulomb_n, dtype=float)
        return np.asarray(self.viscous_n_s_per_m) + coulomb * (f * s).mean(axis=-1) * 2.0 / v


def _interp_log(
    grid_m: NDArray[np.float64], values: NDArray[np.complex128], amplitude_m: NDArray
) -> NDArray[np.complex128]:
    """``values[a, j]`` (over amplitudes ``grid_m`` per frequency j) at ``amplitude_m[..., j,
    i]``, linear in log amplitude, clamped to the grid's ends."""
    lg = np.log(grid_m)
    x = np.clip(np.log(np.maximum(amplitude_m, 1e-300)), lg[0], lg[-1])
    i0 = np.clip(np.searchsorted(lg, x) - 1, 0, len(lg) - 2)
    t = (x - lg[i0]) / (lg[i0 + 1] - lg[i0])
    j = np.arange(values.shape[1])[:, None]
    j = np.broadcast_to(j, x.shape)
    return values[i0, j] * (1.0 - t) + values[i0 + 1, j] * t


def task_harmonic_balance_per_cylinder(
    chain: ValveChain,
    p: TaskLoopParameters,
    friction: SealFriction,
    amplitude_m: NDArray[np.float64] | None = None,
    omega_rad_s: NDArray[np.float64] | None = None,
    iterations: int = 6,
    continuation: int = 2,
) -> HarmonicBalance:
    """The harmonic balance of eq 30's loop with each cylinder at its own amplitude.

    The loop is broken at the valves: from the tracking errors ``e = l_d − l`` (one per
    cylinder) each valve's chain gives its mean flow, ``x_v = T N_i(A_i, ω) e_i/(z − 1)``
    (``N_i = n(A_i, ω) G_i N_lin``: the chain's describing function at cylinder i's own
    amplitude ``A_i``, :func:`relative_describing_function`, times the cylinder's velocity
    gain); the flow compresses each cylinder's oil spring ``k_h,i`` and moves the arm with the
    ground (eq 19, eq 26): ``Z(jω) l = K_h x_v``, ``Z = (M_R + JᵀM_e J) s² + (C + JᵀB_e J) s +
    K_h + JᵀK_e J``, ``C = diag(c_i(V_i))`` each seal's friction by its describing function at
    its cylinder's velocity amplitude ``V_i = ω |l_i|`` (:meth:`SealFriction.damping`); the
    load pins read ``f = K_h (x_v − l) − C l̇``; the law returns ``l_d = −P̂⁻¹ A₁(z)⁻¹ f``
    (backward Euler, as it runs). So ``e = −Λ e``,

        Λ(A, ω) = (P̂⁻¹ A₁⁻¹ F + R) T diag(N_i)/(z − 1),  R = Z⁻¹K_h,  F = K_h (I − R) − jω C R

    and a periodic solution is an eigenvector ``e`` of Λ with eigenvalue −1. For each
    amplitude ``A`` (of the largest ``|e_i|``) and frequency, each characteristic locus is
    iterated to its fixed point: its eigenvector gives the relative amplitudes ``A_i/A``,
    which set the describing functions and the friction, which give the next Λ. ``r(A)`` is
    then the largest ``−λ`` where a locus crosses the negative real axis (as
    :func:`harmonic_balance`). With ``iterations=0`` (every ``A_i`` equal, the friction at
    rest) this is :func:`task_harmonic_balance`'s loop in its mixed sampled/continuous form.

    Parameters
    ----------
    chain : ValveChain
        Every cylinder's valve chain (alike but for the velocity gain ``G_i``, taken from
        ``p``: the relative describing function does not depend on it).
    p : controller.stability.TaskLoopParameters
        The loop at a pose (``hydraulic`` model: its oil springs).
    friction : SealFriction
        The seals' friction.
    amplitude_m : numpy.ndarray, optional
        Amplitudes of the largest tracking error, m (default 20 from 10 µm to 30 mm).
    omega_rad_s : numpy.ndarray, optional
        Frequencies, rad/s (default 56 from 1 Hz to the Nyquist frequency).
    iterations : int, optional
        Fixed-point iterations of the relative amplitudes.
    continuation : int, optional
        Further searches of each locus's fixed point, each amplitude started from the best
        one found at the next larger, then the next smaller amplitude, alternately.

    Returns
    -------
    HarmonicBalance
        ``loop`` is the locus nearest to −1 per point; ``force_amplitude_n`` of its cycles
        is the largest load-pin force amplitude there, N.
    """
    T = chain.dt_s
    amp = np.geomspace(1e-5, 3e-2, 20) if amplitude_m is None else np.asarray(amplitude_m)
    if omega_rad_s is None:
        omega_rad_s = np.geomspace(2.0 * math.pi, math.pi / T, 56)
    w = np.asarray(omega_rad_s, dtype=float)
    n = p.n
    # the chain's relative describing function on a grid reaching below the smallest A (a
    # cylinder that hardly moves in the mode), clamped there
    grid = np.geomspace(0.1 * amp[0], amp[-1], len(amp) + 2)
    n_rel = relative_describing_function(chain, grid, w)  # (len(grid), len(ω))
    lin = chain.linear()
    n_lin = (
        np.array([describing_function(lin, np.array([1e-3]), float(om))[0][0] for om in w])
        / chain.velocity_gain_m_per_s_per_v
    )
    g = np.asarray(p.velocity_gain_m_per_s_per_v, dtype=float)
    z = np.exp(1j * w * T)
    s = 1j * w
    sb = (1.0 - 1.0 / z) / T  # backward Euler, as the law runs
    m1, b1, k1 = p.a1
    m3, b3, k3 = p.a3
    k_h = np.diag(p.hydraulic_stiffness_n_per_m)
    a1 = m1[None] * sb[:, None, None] ** 2 + b1[None] * sb[:, None, None] + k1[None]
    law = (1.0 + np.asarray(p.tau_s)[None, :, None] * sb[:, None, None]) * np.linalg.inv(a1)
    eye = np.eye(n)
    zs = m3[None] * s[:, None, None] ** 2 + b3[None] * s[:, None, None] + (k_h + k3)[None]
    integ = (T / (z - 1.0))[:, None, None]

    def loop(rel: NDArray, scale: NDArray, c: NDArray) -> tuple[NDArray, tuple[NDArray, NDArray]]:
        """Λ (len(A), len(ω), n, n) and the force per e, for per-cylinder amplitudes
        ``scale[:, None, None] * |rel|`` (rel: (len(A), len(ω), n)), dampings ``c``."""
        a_i = scale[:, None, None] * np.abs(rel)
        nn = _interp_log(grid, n_rel, a_i) * (n_lin[None, :, None] * g[None, None, :])
        x_v = integ[None] * (nn[..., None, :] * eye)  # x_v per e, diagonal
        # velocity amplitude per cylinder: l = R x_v e, with friction from the last guess
        zc = zs[None] + (s[None, :, None, None] * c[..., :, None] * eye)
        r_mat = np.linalg.solve(zc, np.broadcast_to(k_h, zc.shape))
        f_mat = (
            k_h[None, None] @ (eye - r_mat)
            - s[None, :, None, None] * (c[..., :, None] * eye) @ r_mat
        )
        g_x = law[None] @ f_mat + r_mat
        lam = g_x @ x_v
        return lam, (r_mat @ x_v, f_mat @ x_v)

    # start: every cylinder alike, the friction at rest
    shape = (len(amp), len(w), n)
    rel = np.ones(shape, dtype=complex)
    rest = np.broadcast_to(friction.damping(np.zeros(n)), shape)
    first = loop(rel, amp, rest)
    first_eig = np.linalg.eig(first[0])
    loci = first_eig[0].copy()
    # track the loci over frequency per amplitude (the permutation nearest the previous)
    perms = np.array(list(itertools.permutations(range(n))))
    for i in range(len(amp)):
        for k in range(1, len(w)):
            cost = np.abs(loci[i, k][perms] - loci[i, k - 1][None, :]).sum(axis=1)
            loci[i, k] = loci[i, k][perms[int(np.argmin(cost))]]
    gain = np.zeros(len(amp))
    where = np.full(len(amp), math.nan)
    force = np.zeros(len(amp))
    rows = []

    def settle(
        lam_q: NDArray, rel: NDArray | None, l_per: NDArray | None
    ) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """One locus iterated to its fixed point, from the uniform start (``rel`` None) or
        from the relative amplitudes ``rel`` (with ``l_per``, the rod's motion per e there):
        its value, relative amplitudes, and force and rod motion per e."""
        if rel is None:
            rel, damping_now = np.ones(shape, dtype=complex), rest
        else:
            l_amp = np.abs(np.einsum("awij,awj->awi", l_per, rel)) * amp[:, None, None]
            damping_now = friction.damping(w[None, :, None] * l_amp)
        uniform = l_per is None
        for it in range(iterations + 1):
            lam, (l_per, f_per) = first if it == 0 and uniform else loop(rel, amp, damping_now)
            e_new, v_new = first_eig if it == 0 and uniform else np.linalg.eig(lam)
            pick = np.argmin(np.abs(e_new - lam_q[..., None]), axis=-1)
            lam_q = np.take_along_axis(e_new, pick[..., None], axis=-1)[..., 0]
            vec_q = np.take_along_axis(v_new, pick[..., None, None], axis=-1)[..., 0]
            if it == iterations:
                break
            rel = vec_q / np.max(np.abs(vec_q), axis=-1, keepdims=True)
            l_amp = np.abs(np.einsum("awij,awj->awi", l_per, rel)) * amp[:, None, None]
            damping_now = friction.damping(w[None, :, None] * l_amp)
        return lam_q, rel, f_per, l_per

    rows_a = np.arange(len(amp))
    down = np.r_[np.arange(1, len(amp)), len(amp) - 1]  # seed A_i from A_{i+1}
    up = np.r_[0, np.arange(len(amp) - 1)]  # and from A_{i-1}
    for q in range(n):
        # the uniform start, then continuation: each amplitude seeded from its neighbour's
        # fixed point (the best so far), which finds the solutions the uniform start misses
        found = [settle(loci[..., q], None, None)]
        for k in range(continuation if iterations else 0):
            best = np.argmax(np.stack([_crossings(w, f[0])[0] for f in found]), axis=0)
            seed = [np.stack(part)[best, rows_a] for part in zip(*found, strict=True)]
            shift = down if k % 2 == 0 else up
            found.append(settle(seed[0][shift], seed[1][shift], seed[3][shift]))
        best = np.argmax(np.stack([_crossings(w, f[0])[0] for f in found]), axis=0)
        lam_q, rel, f_per, _ = (np.stack(part)[best, rows_a] for part in zip(*found, strict=True))
        f_unit = np.abs(np.einsum("awij,awj->awi", f_per, rel)).max(axis=-1)  # N per m of A
        gq, om = _crossings(w, lam_q)
        better = gq > gain
        idx = np.array([np.argmin(np.abs(w - o)) if math.isfinite(o) else 0 for o in om])
        force = np.where(better, f_unit[np.arange(len(amp)), idx], force)
        gain, where = np.where(better, gq, gain), np.where(better, om, where)
        rows.append(lam_q)
    return HarmonicBalance(
        amplitude_m=amp,
        omega_rad_s=w,
        loop=_nearest_locus(rows),
        crossover_gain=gain,
        crossover_rad_s=where,
        limit_cycles=_limit_cycles(amp, gain, where, lambda i, om: float(force[i])),
    )
