"""Discrete-time control laws of the single-cylinder position-based impedance controller.

Implements §3.2 and §5 of Salcudean et al., "Impedance control of a
teleoperated mini excavator": the PD position loop with deadband compensation
(eq 33–34), the impedance filter ``H(s)`` (eq 39), the approximate plant
inverse ``P̂⁻¹(s)`` (eq 36) and their composition (eq 38).

Everything here is pure: no I/O, no clock, no bus. Each ``update`` is one
control cycle of the fixed period ``dt_s`` given in the parameters (300 Hz by
default, §5), so that time is the integer tick count of the caller
(``t = k * dt_s``). The caller runs read → update → write once per cycle.

Frames and signs
----------------
``l`` is the cylinder extension (m), positive outward; ``f`` is the force the
actuator applies to its load (N), positive when it pushes the rod outward, as
measured by the load pin (Fig. 2). A positive ``f`` therefore makes the
impedance law retract the desired extension (eq 38). ``u`` is the voltage on
the pilot stage (V), positive to extend.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from hilcan.errors import ConfigError

__all__ = [
    "ControlMode",
    "ControlOutput",
    "ImpedanceController",
    "ImpedanceFilter",
    "ImpedanceParams",
    "InversePlant",
    "PositionLoop",
    "PositionLoopParams",
    "deadband_compensation_v",
]

#: Sample period of the paper's digital implementation, s (f_s = 300 Hz, §5).
DT_300HZ_S: float = 1.0 / 300.0


def _finite(a: float, b: float) -> bool:
    return math.isfinite(a) and math.isfinite(b)


def _check(problems: list[str], owner: str) -> None:
    if problems:
        raise ConfigError(f"invalid {owner}", problems)


# --------------------------------------------------------------------------- position loop


@dataclass(frozen=True)
class PositionLoopParams:
    """Parameters of the PD position loop (eq 33–34); defaults are the paper's.

    Attributes
    ----------
    kp_v_per_m : float
        Position-error gain ``K_p``, V/m.
    kv_v_s_per_m : float
        Velocity-error gain ``K_v``, V/(m/s).
    us_extend_v : float
        Deadband compensation ``u_s`` for ``Δl ≥ 0``, V.
    us_retract_v : float
        Deadband compensation ``u_s`` for ``Δl < 0``, V (negative).
    u_limit_v : float
        Saturation of the pilot-stage voltage, ``|u| ≤ u_limit_v``, V.
    dt_s : float
        Sample period, s.
    """

    kp_v_per_m: float = 100.0
    kv_v_s_per_m: float = 15.0
    us_extend_v: float = 1.0
    us_retract_v: float = -1.3
    u_limit_v: float = 5.0
    dt_s: float = DT_300HZ_S

    def __post_init__(self) -> None:
        problems = [
            f"{name} must be finite, got {value!r}"
            for name, value in vars(self).items()
            if not math.isfinite(value)
        ]
        if self.kp_v_per_m < 0.0 or self.kv_v_s_per_m < 0.0:
            problems.append("kp_v_per_m and kv_v_s_per_m must be >= 0")
        if self.u_limit_v <= 0.0:
            problems.append(f"u_limit_v must be > 0, got {self.u_limit_v!r}")
        if self.dt_s <= 0.0:
            problems.append(f"dt_s must be > 0, got {self.dt_s!r}")
        _check(problems, "PositionLoopParams")


def deadband_compensation_v(delta_l_m: float, params: PositionLoopParams) -> float:
    """Main-valve deadband compensation ``u_s(Δl)`` (eq 34).

    Parameters
    ----------
    delta_l_m : float
        Position tracking error ``Δl = l_d - l``, m.
    params : PositionLoopParams
        Gives the two levels of ``u_s``.

    Returns
    -------
    float
        ``us_extend_v`` (+1.0 V) if ``Δl ≥ 0``, else ``us_retract_v`` (−1.3 V).
    """
    return params.us_extend_v if delta_l_m >= 0.0 else params.us_retract_v  # eq 34


class PositionLoop:
    """PD position loop of the stick cylinder with deadband compensation (eq 33–34).

    ``u = sat(K_p Δl + K_v dΔl/dt + u_s(Δl))`` with ``Δl = l_d - l`` and the
    derivative taken as the backward difference ``(Δl_k - Δl_{k-1})/dt``.
    On the first sample after construction or :meth:`reset` the derivative is 0.

    Parameters
    ----------
    params : PositionLoopParams, optional
        Gains, limits and sample period; the paper's values by default.
    """

    def __init__(self, params: PositionLoopParams | None = None) -> None:
        self.params: PositionLoopParams = params if params is not None else PositionLoopParams()
        self._last_error_m: float | None = None

    def reset(self) -> None:
        """Forget the previous error, so that the next derivative is 0."""
        self._last_error_m = None

    def update(self, l_d_m: float, l_m: float) -> float:
        """Run one cycle.

        Parameters
        ----------
        l_d_m : float
            Desired extension ``l_d``, m.
        l_m : float
            Measured extension ``l``, m.

        Returns
        -------
        float
            Pilot-stage voltage ``u``, V, within ``±u_limit_v``. A non-finite
            input gives 0 V (valve neutral) and restarts the derivative.
        """
        p = self.params
        if not _finite(l_d_m, l_m):
            self._last_error_m = None
            return 0.0
        error_m = l_d_m - l_m  # Δl = l_d - l (eq 33)
        if self._last_error_m is None:
            error_rate_m_per_s = 0.0
        else:
            error_rate_m_per_s = (error_m - self._last_error_m) / p.dt_s  # backward Euler d/dt
        self._last_error_m = error_m
        u_v = (
            p.kp_v_per_m * error_m
            + p.kv_v_s_per_m * error_rate_m_per_s
            + deadband_compensation_v(error_m, p)
        )  # eq 33
        return min(max(u_v, -p.u_limit_v), p.u_limit_v)  # −5 V ≤ u ≤ 5 V (eq 33)


# --------------------------------------------------------------------------- filters


class ImpedanceFilter:
    """Impedance filter ``H(s) = 1/(M_D s² + B_D s + K_D)`` (eq 39), backward Euler.

    State ``x = [y, dy/dt]`` (m, m/s) with ``y = H f``; the continuous model
    ``dx/dt = A x + B f`` is discretized by backward Euler,
    ``x_k = (I - dt A)⁻¹ (x_{k-1} + dt B f_k)``.

    Why backward Euler: it maps every stable continuous pole ``p`` to
    ``1/(1 - p dt)``, inside the unit circle for any ``dt``, and keeps the dc
    gain ``1/K_D`` exactly. Forward Euler (``1 + p dt``) is stable only while
    ``|p| dt < 2`` for real poles; with the paper's parameters (poles −33.8 and
    −7.6 rad/s, ``dt`` = 1/300 s) it would be stable too (``|1 + p dt|`` ≥
    0.887), but a lighter target inertia moves the fast pole towards
    ``-B_D/M_D`` and forward Euler diverges once that passes ``2/dt`` = 600 rad/s
    (``M_D`` below about 27 kg with ``B_D`` = 1.61e4 N·s/m). Backward Euler
    has no such limit. The price is a first-order (``O(dt)``) lag: at 300 Hz
    the step response stays within 0.6 % of ``f/K_D`` of the continuous one
    (checked in ``tests/test_laws.py``).

    Parameters
    ----------
    m_d_kg : float
        Target inertia ``M_D``, kg (> 0).
    b_d_n_s_per_m : float
        Target damping ``B_D``, N·s/m (≥ 0).
    k_d_n_per_m : float
        Target stiffness ``K_D``, N/m (> 0).
    dt_s : float
        Sample period, s.
    """

    def __init__(
        self, m_d_kg: float, b_d_n_s_per_m: float, k_d_n_per_m: float, dt_s: float
    ) -> None:
        problems = []
        if not (math.isfinite(m_d_kg) and m_d_kg > 0.0):
            problems.append(f"m_d_kg must be finite and > 0, got {m_d_kg!r}")
        if not (math.isfinite(b_d_n_s_per_m) and b_d_n_s_per_m >= 0.0):
            problems.append(f"b_d_n_s_per_m must be finite and >= 0, got {b_d_n_s_per_m!r}")
        if not (math.isfinite(k_d_n_per_m) and k_d_n_per_m > 0.0):
            problems.append(f"k_d_n_per_m must be finite and > 0, got {k_d_n_per_m!r}")
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            problems.append(f"dt_s must be finite and > 0, got {dt_s!r}")
        _check(problems, "ImpedanceFilter")
        self.m_d_kg = m_d_kg
        self.b_d_n_s_per_m = b_d_n_s_per_m
        self.k_d_n_per_m = k_d_n_per_m
        self.dt_s = dt_s
        # eq 39 in state space: M_D ÿ + B_D ẏ + K_D y = f
        a = np.array([[0.0, 1.0], [-k_d_n_per_m / m_d_kg, -b_d_n_s_per_m / m_d_kg]])
        b = np.array([0.0, 1.0 / m_d_kg])
        # backward Euler: (I - dt A) x_k = x_{k-1} + dt B f_k
        inv = np.linalg.inv(np.eye(2) - dt_s * a)
        self._phi: NDArray[np.float64] = inv
        self._gamma: NDArray[np.float64] = inv @ (dt_s * b)
        # the same products and sums on floats, per cycle (numpy costs µs per 2-vector)
        self._coefficients = (*(float(v) for v in inv.ravel()), *(float(v) for v in self._gamma))
        self._x: tuple[float, float] = (0.0, 0.0)

    @property
    def discrete_poles(self) -> NDArray[np.complex128]:
        """Eigenvalues of the discrete state matrix (each ``1/(1 - p dt)``), dimensionless."""
        return np.linalg.eigvals(self._phi).astype(np.complex128)

    @property
    def output_m(self) -> float:
        """Present output ``y = H f``, m."""
        return float(self._x[0])

    def reset(self, force_n: float = 0.0) -> None:
        """Set the state to the steady state under a constant force.

        Parameters
        ----------
        force_n : float, optional
            Force assumed to have acted forever, N; the output becomes
            ``force_n / K_D`` and its rate 0. Default 0 (at rest, no contact).
        """
        self._x = (force_n / self.k_d_n_per_m, 0.0)  # dc gain of eq 39 is 1/K_D

    def update(self, force_n: float) -> float:
        """Advance one sample with the force measured this cycle.

        Parameters
        ----------
        force_n : float
            Actuator force ``f``, N (finite; the caller screens faults).

        Returns
        -------
        float
            ``H(s) f`` at this sample, m.
        """
        p00, p01, p10, p11, g0, g1 = self._coefficients
        x0, x1 = self._x
        y0 = p00 * x0 + p01 * x1 + g0 * force_n  # x_k = Φ x_{k-1} + Γ f_k
        self._x = (y0, p10 * x0 + p11 * x1 + g1 * force_n)
        return y0


class InversePlant:
    """Approximate inverse of the position loop, ``P̂⁻¹(s) = 1 + τ s`` (eq 36).

    ``y_k = x_k + τ (x_k - x_{k-1})/dt`` (backward Euler difference). The
    derivative is 0 on the first sample after construction or :meth:`reset`.

    Parameters
    ----------
    tau_s : float
        Time constant ``τ``, s (0.22 s = 1/4.55 s⁻¹ for the stick, eq 35–36).
    dt_s : float
        Sample period, s.
    """

    def __init__(self, tau_s: float, dt_s: float) -> None:
        problems = []
        if not (math.isfinite(tau_s) and tau_s >= 0.0):
            problems.append(f"tau_s must be finite and >= 0, got {tau_s!r}")
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            problems.append(f"dt_s must be finite and > 0, got {dt_s!r}")
        _check(problems, "InversePlant")
        self.tau_s = tau_s
        self.dt_s = dt_s
        self._last_m: float | None = None

    def reset(self) -> None:
        """Forget the previous input, so that the next derivative is 0."""
        self._last_m = None

    def update(self, x_m: float) -> float:
        """Advance one sample.

        Parameters
        ----------
        x_m : float
            Input, m (in eq 38, ``l₀ - H f``).

        Returns
        -------
        float
            ``P̂⁻¹ x``, m.
        """
        rate_m_per_s = 0.0 if self._last_m is None else (x_m - self._last_m) / self.dt_s
        self._last_m = x_m
        return x_m + self.tau_s * rate_m_per_s  # eq 36: P̂⁻¹(s) = 1 + τ s


# --------------------------------------------------------------------------- controller


class ControlMode(enum.Enum):
    """What :meth:`ImpedanceController.update` commands."""

    #: ``l_d = l₀``: position control only (the tracking test of Fig. 3).
    POSITION = "position"
    #: ``l_d = P̂⁻¹ [l₀ - H f]`` (eq 38).
    IMPEDANCE = "impedance"
    #: Valve neutral, ``u = 0``: deactivated, or a fault this cycle.
    NEUTRAL = "neutral"


@dataclass(frozen=True)
class ControlOutput:
    """Result of one control cycle.

    Attributes
    ----------
    u_v : float
        Pilot-stage voltage to write, V.
    l_d_m : float
        Desired extension ``l_d`` given to the position loop, m (NaN when neutral).
    hf_m : float
        Filtered force ``H(s) f``, m (NaN when not available this cycle).
        In contact ``l₀ - l`` should match it (Fig. 7).
    mode : ControlMode
        The law that produced ``u_v``; ``NEUTRAL`` means the valve is
        commanded to neutral (deactivated or an input fault).
    """

    u_v: float
    l_d_m: float
    hf_m: float
    mode: ControlMode

    @property
    def ok(self) -> bool:
        """``True`` unless this is a neutral (fault or deactivated) output."""
        return self.mode is not ControlMode.NEUTRAL

    @classmethod
    def neutral(cls, hf_m: float = math.nan) -> ControlOutput:
        """Valve-neutral output (``u = 0`` V), for faults and deactivation.

        Parameters
        ----------
        hf_m : float, optional
            ``H(s) f`` to report, m, if it was computed this cycle.
        """
        return cls(u_v=0.0, l_d_m=math.nan, hf_m=hf_m, mode=ControlMode.NEUTRAL)


@dataclass(frozen=True)
class ImpedanceParams:
    """Parameters of the impedance part of the controller; defaults are the paper's.

    The defaults are the values as published in §5.3 and eq 36 (rounded):
    they reproduce the poles of eq 41. :func:`controller.design.impedance_parameters`
    gives the unrounded design.

    Attributes
    ----------
    m_d_kg : float
        Target inertia ``M_D``, kg.
    b_d_n_s_per_m : float
        Target damping ``B_D``, N·s/m.
    k_d_n_per_m : float
        Target stiffness ``K_D``, N/m.
    tau_s : float
        Time constant of the plant inverse ``P̂⁻¹ = 1 + τ s``, s.
    dt_s : float
        Sample period, s; must equal the position loop's.
    """

    m_d_kg: float = 388.9
    b_d_n_s_per_m: float = 1.61e4
    k_d_n_per_m: float = 1.0e5
    tau_s: float = 0.22
    dt_s: float = DT_300HZ_S


@dataclass
class _ControllerState:
    """Mutable per-run data of :class:`ImpedanceController` (the pinocchio ``data``)."""

    filter: ImpedanceFilter
    inverse: InversePlant
    loop: PositionLoop


class ImpedanceController:
    """Single-cylinder position-based impedance controller (eq 38 then eq 33).

    Each :meth:`update` is one cycle: it takes this cycle's nominal extension
    ``l₀``, measured extension ``l`` and load-pin force ``f`` and returns the
    voltage to write. In ``IMPEDANCE`` mode ``l_d = P̂⁻¹ [l₀ - H f]``; in
    ``POSITION`` mode ``l_d = l₀``. The filters run in every mode so that a
    mode change between cycles is bumpless.

    Expected faults are not exceptions: a non-finite ``l₀`` or ``l`` (or a
    non-finite ``f`` in ``IMPEDANCE`` mode) returns :meth:`ControlOutput.neutral`
    and restarts the derivatives; the impedance filter keeps its state.

    Parameters
    ----------
    impedance : ImpedanceParams, optional
        ``M_D``, ``B_D``, ``K_D``, ``τ``, ``dt``; the paper's values by default.
    position : PositionLoopParams, optional
        Position-loop gains; the paper's values by default.
    mode : ControlMode, optional
        Initial mode, ``IMPEDANCE`` by default.

    Raises
    ------
    hilcan.errors.ConfigError
        If a parameter is out of range or the two sample periods differ.
    """

    def __init__(
        self,
        impedance: ImpedanceParams | None = None,
        position: PositionLoopParams | None = None,
        mode: ControlMode = ControlMode.IMPEDANCE,
    ) -> None:
        self.impedance: ImpedanceParams = impedance if impedance is not None else ImpedanceParams()
        self.position: PositionLoopParams = (
            position if position is not None else PositionLoopParams()
        )
        if not math.isclose(self.impedance.dt_s, self.position.dt_s, rel_tol=1e-12):
            raise ConfigError(
                "sample periods differ",
                [
                    f"impedance dt_s={self.impedance.dt_s!r} s"
                    f" != position dt_s={self.position.dt_s!r} s"
                ],
            )
        imp = self.impedance
        self._state = _ControllerState(
            filter=ImpedanceFilter(imp.m_d_kg, imp.b_d_n_s_per_m, imp.k_d_n_per_m, imp.dt_s),
            inverse=InversePlant(imp.tau_s, imp.dt_s),
            loop=PositionLoop(self.position),
        )
        self.mode: ControlMode = mode

    @property
    def dt_s(self) -> float:
        """Sample period, s: the time one :meth:`update` stands for."""
        return self.impedance.dt_s

    def reset(self, force_n: float = 0.0) -> None:
        """Return to the initial state.

        Parameters
        ----------
        force_n : float, optional
            Force assumed constant before the first cycle, N; starts the
            impedance filter at its steady state ``force_n/K_D`` so that
            starting in contact does not make ``l_d`` jump. Default 0.
        """
        s = self._state
        s.filter.reset(force_n)
        s.inverse.reset()
        s.loop.reset()

    @staticmethod
    def neutral() -> ControlOutput:
        """Valve-neutral output (``u = 0`` V) for the caller to write on a fault."""
        return ControlOutput.neutral()

    def update(self, l0_m: float, l_m: float, force_n: float) -> ControlOutput:
        """Run one control cycle (the *update* of read → update → write).

        Parameters
        ----------
        l0_m : float
            Nominal extension ``l₀`` this cycle, m.
        l_m : float
            Measured extension ``l`` this cycle, m.
        force_n : float
            Actuator force ``f`` measured by the load pin this cycle, N.
            May be NaN in ``POSITION`` mode (no load pin).

        Returns
        -------
        ControlOutput
            Voltage, desired extension, ``H f`` and the mode that produced them.
        """
        s = self._state
        force_ok = math.isfinite(force_n)
        hf_m = s.filter.update(force_n) if force_ok else math.nan  # H(s) f (eq 39)
        if force_ok and _finite(l0_m, l_m):
            l_d_impedance_m = s.inverse.update(l0_m - hf_m)  # eq 38: l_d = P̂⁻¹ [l₀ - H f]
        else:
            s.inverse.reset()
            l_d_impedance_m = math.nan
        if self.mode is ControlMode.IMPEDANCE:
            l_d_m = l_d_impedance_m
        elif self.mode is ControlMode.POSITION:
            l_d_m = l0_m  # position control only (Fig. 3)
        else:
            l_d_m = math.nan
        if not _finite(l_d_m, l_m):
            s.loop.reset()
            return ControlOutput.neutral(hf_m)
        u_v = s.loop.update(l_d_m, l_m)  # eq 33–34
        return ControlOutput(u_v=u_v, l_d_m=l_d_m, hf_m=hf_m, mode=self.mode)
