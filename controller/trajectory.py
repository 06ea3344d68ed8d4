"""Nominal trajectories ``l₀(t)`` of the stick cylinder (the input of eq 38, or ``l_d`` in
position mode).

Everything here is pure: time is the integer tick ``k`` of the caller and
``t = k * dt_s`` is computed afresh for every sample, never accumulated. A
trajectory is evaluated either one tick at a time (:meth:`Trajectory.value_m`,
in the control loop) or vectorised (:meth:`Trajectory.values_m`, for plots and
checks); both give the same numbers because the scalar form evaluates the
vectorised one on a single tick.

The kinds are those of §5 of Salcudean et al.: low-pass-filtered white noise
(Figs 3–5), a sinusoid (Figs 6–7), pulses (Fig 8), plus a constant and a ramp.
Each kind has a frozen ``*Spec`` dataclass; :func:`make_trajectory` turns a
spec into a :class:`Trajectory`. Each spec lists its own problems
(:meth:`~PulseSpec.problems`) so that a scenario file can report them with
their line numbers.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hilcan.errors import ConfigError

__all__ = [
    "KINDS",
    "ConstantSpec",
    "NoiseSpec",
    "PulseSpec",
    "RampSpec",
    "SineSpec",
    "Trajectory",
    "TrajectorySpec",
    "make_trajectory",
    "trajectory_problems",
]


def _finite_problems(spec: object) -> list[tuple[str, str]]:
    return [
        (f.name, f"must be finite, got {getattr(spec, f.name)!r}")
        for f in fields(spec)  # type: ignore[arg-type]
        if isinstance(getattr(spec, f.name), float) and not math.isfinite(getattr(spec, f.name))
    ]


# --------------------------------------------------------------------------- specs


@dataclass(frozen=True)
class ConstantSpec:
    """``l₀(t) = value_m``.

    Attributes
    ----------
    value_m : float
        Extension, m.
    """

    kind: ClassVar[str] = "constant"
    value_m: float

    def problems(self) -> list[tuple[str, str]]:
        """Problems of this spec as ``(key, what is wrong)`` pairs; empty if valid."""
        return _finite_problems(self)


@dataclass(frozen=True)
class PulseSpec:
    """Periodic pulses of height ``amplitude_m`` above ``base_m`` (Fig 8).

    Before ``start_s`` the level is ``base_m``. From ``start_s`` on, each
    period begins with a rising edge; the falling edge begins ``duty *
    period_s`` after the rising one. Each edge is a raised-cosine blend over
    ``rise_s``, ``l = a + (b - a)(1 - cos(π s / rise_s))/2``, so that the
    velocity is continuous: a true step (or the corner of a linear ramp) makes
    the derivative of ``P̂⁻¹ = 1 + τ s`` (eq 36) spike or jump. The peak rate on
    an edge is ``π/2 · amplitude_m / rise_s``.

    Attributes
    ----------
    base_m : float
        Low level, m.
    amplitude_m : float
        Height of a pulse ``δl₀``, m (negative for pulses downwards).
    period_s : float
        Period, s (> 0).
    duty : float
        Fraction of the period from the start of the rising edge to the start
        of the falling edge, in (0, 1).
    rise_s : float
        Duration of each edge, s (≥ 0; 0 gives true steps). Must fit within
        both the high and the low part of the period.
    start_s : float
        Time of the first rising edge, s (≥ 0).
    """

    kind: ClassVar[str] = "pulse"
    base_m: float
    amplitude_m: float
    period_s: float
    duty: float = 0.5
    rise_s: float = 0.2
    start_s: float = 0.0

    def problems(self) -> list[tuple[str, str]]:
        """Problems of this spec as ``(key, what is wrong)`` pairs; empty if valid."""
        out = _finite_problems(self)
        if out:
            return out
        if self.period_s <= 0.0:
            out.append(("period_s", f"must be > 0, got {self.period_s!r}"))
        if not 0.0 < self.duty < 1.0:
            out.append(("duty", f"must be in (0, 1), got {self.duty!r}"))
        if self.rise_s < 0.0:
            out.append(("rise_s", f"must be >= 0, got {self.rise_s!r}"))
        elif self.period_s > 0.0 and 0.0 < self.duty < 1.0:
            room_s = min(self.duty, 1.0 - self.duty) * self.period_s
            if self.rise_s > room_s:
                out.append(
                    (
                        "rise_s",
                        f"{self.rise_s!r} s does not fit in the shorter part of the period "
                        f"({room_s:.6g} s = min(duty, 1 - duty) * period_s)",
                    )
                )
        if self.start_s < 0.0:
            out.append(("start_s", f"must be >= 0, got {self.start_s!r}"))
        return out


@dataclass(frozen=True)
class SineSpec:
    """``l₀(t) = offset_m + amplitude_m · sin(2π frequency_hz · t + phase_rad)`` (Fig 6).

    Attributes
    ----------
    offset_m : float
        Mean extension, m.
    amplitude_m : float
        Amplitude, m (≥ 0).
    frequency_hz : float
        Frequency, Hz (> 0).
    phase_rad : float
        Phase at ``t = 0``, rad.
    """

    kind: ClassVar[str] = "sine"
    offset_m: float
    amplitude_m: float
    frequency_hz: float
    phase_rad: float = 0.0

    def problems(self) -> list[tuple[str, str]]:
        """Problems of this spec as ``(key, what is wrong)`` pairs; empty if valid."""
        out = _finite_problems(self)
        if out:
            return out
        if self.amplitude_m < 0.0:
            out.append(("amplitude_m", f"must be >= 0, got {self.amplitude_m!r}"))
        if self.frequency_hz <= 0.0:
            out.append(("frequency_hz", f"must be > 0, got {self.frequency_hz!r}"))
        return out


@dataclass(frozen=True)
class NoiseSpec:
    """Low-pass-filtered white noise about ``offset_m`` (Figs 3–5).

    Gaussian white noise from ``numpy.random.default_rng(seed)`` goes through
    a 2nd-order Butterworth low-pass at ``cutoff_hz`` (bilinear transform,
    sampled at the control rate), starting from rest, so that ``l₀`` starts at
    ``offset_m`` with zero rate. The sequence is scaled so that its RMS
    deviation from ``offset_m`` over the run equals ``std_m``.

    Attributes
    ----------
    offset_m : float
        Extension about which the noise moves, m.
    std_m : float
        RMS deviation from ``offset_m``, m (≥ 0).
    cutoff_hz : float
        Cut-off (−3 dB) frequency of the low-pass, Hz; below the Nyquist rate.
    seed : int
        Seed of the generator (≥ 0); the same seed gives the same sequence.
    """

    kind: ClassVar[str] = "noise"
    offset_m: float
    std_m: float
    cutoff_hz: float
    seed: int = 0

    def problems(self) -> list[tuple[str, str]]:
        """Problems of this spec as ``(key, what is wrong)`` pairs; empty if valid."""
        out = _finite_problems(self)
        if out:
            return out
        if self.std_m < 0.0:
            out.append(("std_m", f"must be >= 0, got {self.std_m!r}"))
        if self.cutoff_hz <= 0.0:
            out.append(("cutoff_hz", f"must be > 0, got {self.cutoff_hz!r}"))
        if self.seed < 0:
            out.append(("seed", f"must be >= 0, got {self.seed!r}"))
        return out


@dataclass(frozen=True)
class RampSpec:
    """``start_m`` until ``start_s``, then linear to ``end_m`` over ``duration_s``, then held.

    Attributes
    ----------
    start_m : float
        Initial extension, m.
    end_m : float
        Final extension, m.
    duration_s : float
        Duration of the ramp, s (> 0).
    start_s : float
        Time the ramp begins, s (≥ 0).
    """

    kind: ClassVar[str] = "ramp"
    start_m: float
    end_m: float
    duration_s: float
    start_s: float = 0.0

    def problems(self) -> list[tuple[str, str]]:
        """Problems of this spec as ``(key, what is wrong)`` pairs; empty if valid."""
        out = _finite_problems(self)
        if out:
            return out
        if self.duration_s <= 0.0:
            out.append(("duration_s", f"must be > 0, got {self.duration_s!r}"))
        if self.start_s < 0.0:
            out.append(("start_s", f"must be >= 0, got {self.start_s!r}"))
        return out


#: Any trajectory spec.
TrajectorySpec = ConstantSpec | PulseSpec | SineSpec | NoiseSpec | RampSpec

#: The spec class of each kind, by the ``kind`` a scenario file names.
KINDS: dict[str, type[TrajectorySpec]] = {
    cls.kind: cls for cls in (ConstantSpec, PulseSpec, SineSpec, NoiseSpec, RampSpec)
}


# --------------------------------------------------------------------------- trajectories


class Trajectory(abc.ABC):
    """A nominal extension ``l₀`` as a function of the integer tick.

    Parameters
    ----------
    spec : TrajectorySpec
        What to generate.
    dt_s : float
        Tick period, s (``t = tick * dt_s``).
    """

    #: :meth:`value_m` evaluates the vectorised form a block of this many ticks at a time
    #: and answers from it: one numpy call per block instead of one per tick (a 1-element
    #: numpy evaluation costs about 25 µs, most of the control app's step).
    BLOCK_TICKS: ClassVar[int] = 1024

    def __init__(self, spec: TrajectorySpec, dt_s: float) -> None:
        self.spec: TrajectorySpec = spec
        self.dt_s: float = dt_s
        self._block_start: int | None = None
        self._block: list[float] = []

    def _times_s(self, ticks: NDArray[np.int64]) -> NDArray[np.float64]:
        return ticks.astype(np.float64) * self.dt_s  # t = k * dt, never t += dt

    @abc.abstractmethod
    def _values(self, ticks: NDArray[np.int64]) -> NDArray[np.float64]: ...

    def values_m(self, ticks: ArrayLike) -> NDArray[np.float64]:
        """``l₀`` at each tick, vectorised.

        Parameters
        ----------
        ticks : array_like of int
            Tick numbers ``k``.

        Returns
        -------
        numpy.ndarray of float64
            ``l₀(k * dt_s)``, m, same shape as ``ticks``.
        """
        k = np.asarray(ticks)
        if k.dtype.kind not in "iu":
            raise TypeError(f"ticks must be integers, got dtype {k.dtype}")
        return self._values(k.astype(np.int64))

    def value_m(self, tick: int) -> float:
        """``l₀`` at one tick (the vectorised form's number, from its block of
        :data:`BLOCK_TICKS` ticks).

        Parameters
        ----------
        tick : int
            Tick number ``k``.

        Returns
        -------
        float
            ``l₀(k * dt_s)``, m.
        """
        start = tick - tick % self.BLOCK_TICKS
        if start != self._block_start:
            self._block = self.values_m(np.arange(start, start + self.BLOCK_TICKS)).tolist()
            self._block_start = start
        return self._block[tick - start]


class _Constant(Trajectory):
    spec: ConstantSpec

    def _values(self, ticks: NDArray[np.int64]) -> NDArray[np.float64]:
        return np.full(ticks.shape, self.spec.value_m, dtype=np.float64)


class _Pulse(Trajectory):
    spec: PulseSpec

    def _values(self, ticks: NDArray[np.int64]) -> NDArray[np.float64]:
        p = self.spec
        t_s = self._times_s(ticks)
        since_s = t_s - p.start_s
        phase_s = np.mod(since_s, p.period_s)  # time since the last rising edge
        fall_s = p.duty * p.period_s
        if p.rise_s > 0.0:
            up = np.clip(phase_s / p.rise_s, 0.0, 1.0)
            down = np.clip((phase_s - fall_s) / p.rise_s, 0.0, 1.0)
            level = 0.5 * (1.0 - np.cos(np.pi * up)) - 0.5 * (1.0 - np.cos(np.pi * down))
        else:
            level = (phase_s < fall_s).astype(np.float64)
        level = np.where(since_s < 0.0, 0.0, level)
        return p.base_m + p.amplitude_m * level


class _Sine(Trajectory):
    spec: SineSpec

    def _values(self, ticks: NDArray[np.int64]) -> NDArray[np.float64]:
        p = self.spec
        t_s = self._times_s(ticks)
        return p.offset_m + p.amplitude_m * np.sin(2.0 * np.pi * p.frequency_hz * t_s + p.phase_rad)


class _Ramp(Trajectory):
    spec: RampSpec

    def _values(self, ticks: NDArray[np.int64]) -> NDArray[np.float64]:
        p = self.spec
        s = np.clip((self._times_s(ticks) - p.start_s) / p.duration_s, 0.0, 1.0)
        return p.start_m + (p.end_m - p.start_m) * s


def _butterworth2_lowpass(cutoff_hz: float, dt_s: float) -> tuple[NDArray, NDArray]:
    """Coefficients ``(b, a)`` of a 2nd-order Butterworth low-pass, bilinear with prewarping
    (``scipy.signal.butter``: -3 dB at ``cutoff_hz``, Hz, at the sample period ``dt_s``, s)."""
    from scipy.signal import butter  # only the noise kind needs scipy

    b, a = butter(2, cutoff_hz, btype="low", fs=1.0 / dt_s)
    return np.asarray(b, dtype=np.float64), np.asarray(a, dtype=np.float64)


class _Noise(Trajectory):
    spec: NoiseSpec

    def __init__(self, spec: NoiseSpec, dt_s: float, n_ticks: int) -> None:
        super().__init__(spec, dt_s)
        from scipy.signal import lfilter  # only the noise kind needs scipy

        white = np.random.default_rng(spec.seed).standard_normal(n_ticks + 1)
        b, a = _butterworth2_lowpass(spec.cutoff_hz, dt_s)
        shaped = np.asarray(lfilter(b, a, white), dtype=np.float64)  # from rest: starts at 0
        rms = float(np.sqrt(np.mean(shaped * shaped)))
        scale = spec.std_m / rms if rms > 0.0 else 0.0
        self.n_ticks: int = n_ticks
        self._table: NDArray[np.float64] = spec.offset_m + scale * shaped
        self._table.setflags(write=False)

    def _values(self, ticks: NDArray[np.int64]) -> NDArray[np.float64]:
        # ticks 0 … n_ticks are precomputed; before 0 the first value, after n_ticks the last
        return self._table[np.clip(ticks, 0, self.n_ticks)]


def trajectory_problems(spec: TrajectorySpec, dt_s: float) -> list[tuple[str, str]]:
    """Every problem of a spec at a tick period, as ``(key, what is wrong)`` pairs.

    Parameters
    ----------
    spec : TrajectorySpec
        The spec to check.
    dt_s : float
        Tick period, s; checks that a noise cut-off is below the Nyquist frequency.

    Returns
    -------
    list of (str, str)
        The key of the spec each problem concerns and what is wrong; empty if valid.
    """
    out = spec.problems()
    if (
        isinstance(spec, NoiseSpec)
        and not out
        and math.isfinite(dt_s)
        and dt_s > 0.0
        and spec.cutoff_hz >= 0.5 / dt_s
    ):
        out.append(
            (
                "cutoff_hz",
                f"{spec.cutoff_hz!r} Hz is not below the Nyquist frequency {0.5 / dt_s:.6g} Hz",
            )
        )
    return out


def make_trajectory(spec: TrajectorySpec, dt_s: float, n_ticks: int | None = None) -> Trajectory:
    """Build the trajectory a spec describes.

    Parameters
    ----------
    spec : TrajectorySpec
        One of :class:`ConstantSpec`, :class:`PulseSpec`, :class:`SineSpec`,
        :class:`NoiseSpec`, :class:`RampSpec`.
    dt_s : float
        Tick period, s (> 0).
    n_ticks : int, optional
        Last tick of the run (``round(duration_s / dt_s)``). Required for
        ``noise``, whose sequence is precomputed for ticks ``0 … n_ticks`` and
        holds its last value after; ignored by the other kinds.

    Returns
    -------
    Trajectory
        ``value_m(tick)`` and ``values_m(ticks)`` give ``l₀``, m.

    Raises
    ------
    ConfigError
        The spec is invalid, ``dt_s`` is not > 0, a noise cut-off is not below
        the Nyquist frequency, or ``n_ticks`` is missing for ``noise``.
    """
    problems = [f"[trajectory] {key}: {what}" for key, what in trajectory_problems(spec, dt_s)]
    if not (math.isfinite(dt_s) and dt_s > 0.0):
        problems.append(f"dt_s must be finite and > 0, got {dt_s!r}")
    if isinstance(spec, NoiseSpec) and (n_ticks is None or n_ticks < 0):
        problems.append(f"a noise trajectory needs n_ticks >= 0, got {n_ticks!r}")
    if problems:
        raise ConfigError(f"invalid {spec.kind} trajectory", problems)
    if isinstance(spec, ConstantSpec):
        return _Constant(spec, dt_s)
    if isinstance(spec, PulseSpec):
        return _Pulse(spec, dt_s)
    if isinstance(spec, SineSpec):
        return _Sine(spec, dt_s)
    if isinstance(spec, RampSpec):
        return _Ramp(spec, dt_s)
    if isinstance(spec, NoiseSpec):
        assert n_ticks is not None
        return _Noise(spec, dt_s, n_ticks)
    raise TypeError(f"not a trajectory spec: {spec!r}")
