"""Design of the impedance parameters of the single-cylinder controller.

Closed-form relations from Salcudean et al., "Impedance control of a
teleoperated mini excavator" (§3.3, §3.4, §5.3), kept apart from the
discrete-time laws in :mod:`controller.laws` so that a design can be checked
without running anything.

Symbols follow the paper; every quantity is SI:

========  ======================================  ==========
symbol    meaning                                 unit
========  ======================================  ==========
``M_D``   target inertia                          kg
``B_D``   target damping                          N·s/m
``K_D``   target stiffness                        N/m
``M_e``   environment inertia                     kg
``B_e``   environment damping                     N·s/m
``K_e``   environment stiffness                   N/m
``omega_n``  closed-loop natural frequency        rad/s
``zeta``  closed-loop damping ratio               1
========  ======================================  ==========

All relations assume ``Q = P P̂⁻¹ = 1`` (a perfect inverse of the position
loop) and a negligible load mass ``M_R = 0``, as in §5.3.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from hilcan.errors import ConfigError

__all__ = [
    "closed_loop_eq11",
    "impedance_filter_gain",
    "impedance_filter_poles",
    "impedance_parameters",
    "settling_time_s",
    "steady_state_ratio",
]


def _require_positive(**values: float) -> None:
    problems = [
        f"{name} must be finite and > 0, got {value!r}"
        for name, value in values.items()
        if not (math.isfinite(value) and value > 0.0)
    ]
    if problems:
        raise ConfigError("invalid impedance design input", problems)


def _require_non_negative(**values: float) -> None:
    problems = [
        f"{name} must be finite and >= 0, got {value!r}"
        for name, value in values.items()
        if not (math.isfinite(value) and value >= 0.0)
    ]
    if problems:
        raise ConfigError("invalid impedance design input", problems)


def impedance_parameters(
    omega_n: float,
    zeta: float,
    K_D: float,
    K_e: float,
    B_e: float,
    *,
    M_e: float = 0.0,
) -> tuple[float, float]:
    """Target inertia and damping that place the contact poles of eq 11.

    Solves the characteristic equation of the closed loop in contact
    (eq 11), ``(M_e + M_D) s² + (B_e + B_D) s + (K_e + K_D) = 0``, for the
    ``M_D`` and ``B_D`` that give it the natural frequency ``omega_n`` and
    damping ratio ``zeta`` (eq 40 with ``M_e = 0``).

    Parameters
    ----------
    omega_n : float
        Desired closed-loop natural frequency in contact, rad/s.
    zeta : float
        Desired closed-loop damping ratio, dimensionless.
    K_D : float
        Target stiffness, N/m (chosen for the compliance wanted, §5.3 (1)).
    K_e : float
        Environment stiffness estimate, N/m.
    B_e : float
        Environment damping estimate, N·s/m.
    M_e : float, optional
        Environment inertia, kg; 0 in the paper (§5.2).

    Returns
    -------
    M_D : float
        Target inertia, kg.
    B_D : float
        Target damping, N·s/m.

    Raises
    ------
    hilcan.errors.ConfigError
        If an input is not finite or out of range, or if the requested poles
        need a non-positive ``M_D`` or a negative ``B_D``.

    Examples
    --------
    >>> M_D, B_D = impedance_parameters(30.0, 0.7, 1e5, 2.5e5, 300.0)
    >>> round(M_D, 1), round(B_D, -2)
    (388.9, 16000.0)
    """
    _require_positive(omega_n=omega_n, zeta=zeta, K_D=K_D)
    _require_non_negative(K_e=K_e, B_e=B_e, M_e=M_e)
    M_D = (K_e + K_D) / omega_n**2 - M_e  # eq 40, first line: (K_D + K_e)/M_D = ω_n²
    B_D = 2.0 * zeta * omega_n * (M_e + M_D) - B_e  # eq 40, second line: (B_D + B_e)/M_D = 2ζω_n
    problems = []
    if M_D <= 0.0:
        problems.append(f"omega_n={omega_n} rad/s needs M_D={M_D:.6g} kg, which is not > 0")
    if B_D < 0.0:
        problems.append(f"zeta={zeta} needs B_D={B_D:.6g} N·s/m, which is negative")
    if problems:
        raise ConfigError("requested contact poles are not reachable", problems)
    return M_D, B_D


def impedance_filter_poles(M_D: float, B_D: float, K_D: float) -> NDArray[np.complex128]:
    """Poles of the impedance filter ``H(s) = 1/(M_D s² + B_D s + K_D)`` (eq 39).

    Parameters
    ----------
    M_D : float
        Target inertia, kg.
    B_D : float
        Target damping, N·s/m.
    K_D : float
        Target stiffness, N/m.

    Returns
    -------
    numpy.ndarray of complex
        The two poles in rad/s, fastest (most negative real part) first, as in
        the factored form of eq 41.
    """
    _require_positive(M_D=M_D, K_D=K_D)
    _require_non_negative(B_D=B_D)
    poles = np.roots([M_D, B_D, K_D]).astype(np.complex128)  # roots of the eq 39 denominator
    return poles[np.argsort(poles.real)]


def impedance_filter_gain(M_D: float) -> float:
    """Zero-pole-gain gain of the impedance filter (the numerator of eq 41).

    ``H(s) = k / ((s - p₁)(s - p₂))`` with ``k = 1/M_D``.

    Parameters
    ----------
    M_D : float
        Target inertia, kg.

    Returns
    -------
    float
        The gain ``k``, 1/kg (that is, m/(N·s²)).
    """
    _require_positive(M_D=M_D)
    return 1.0 / M_D  # eq 41: H(s) = (1/M_D) / ((s - p₁)(s - p₂))


def closed_loop_eq11(
    M_D: float,
    B_D: float,
    K_D: float,
    K_e: float,
    B_e: float,
    *,
    M_e: float = 0.0,
) -> tuple[float, float]:
    """Natural frequency and damping ratio of the contact loop (eq 11).

    Parameters
    ----------
    M_D, B_D, K_D : float
        Target inertia (kg), damping (N·s/m) and stiffness (N/m).
    K_e, B_e : float
        Environment stiffness (N/m) and damping (N·s/m).
    M_e : float, optional
        Environment inertia, kg; 0 in the paper.

    Returns
    -------
    omega_n : float
        Natural frequency, rad/s.
    zeta : float
        Damping ratio, dimensionless.
    """
    _require_positive(M_D=M_D, K_D=K_D)
    _require_non_negative(B_D=B_D, K_e=K_e, B_e=B_e, M_e=M_e)
    mass = M_e + M_D  # eq 11: (M_e + M_D) s² + (B_e + B_D) s + (K_e + K_D) = 0
    omega_n = math.sqrt((K_e + K_D) / mass)
    zeta = (B_e + B_D) / (2.0 * omega_n * mass)
    return omega_n, zeta


def steady_state_ratio(K_e: float, K_D: float) -> float:
    """Steady-state jump in extension per jump in nominal extension, in contact.

    ``δl/δl₀ = 1/(1 + K_e/K_D)`` (eq 12 with ``l_e`` and ``f_e0`` constant).

    Parameters
    ----------
    K_e : float
        Environment stiffness, N/m.
    K_D : float
        Target stiffness, N/m.

    Returns
    -------
    float
        The ratio, dimensionless, in (0, 1].
    """
    _require_positive(K_D=K_D)
    _require_non_negative(K_e=K_e)
    return 1.0 / (1.0 + K_e / K_D)  # eq 12


def settling_time_s(sigma_per_s: float) -> float:
    """Five-time-constant settling time used in §5.3, ``5/σ``.

    Parameters
    ----------
    sigma_per_s : float
        Decay rate of the slowest mode, 1/s: ``ζ ω_n`` for the contact loop,
        or minus the slowest real pole of ``H(s)``.

    Returns
    -------
    float
        Settling time, s.
    """
    _require_positive(sigma_per_s=sigma_per_s)
    return 5.0 / sigma_per_s  # §5.3 (2) and (3): t_s = 5/(ζ ω_n), 5/7.61
