"""Task-space reference trajectories ``x_r(t)`` of the two-link arm, in the
compliance frame (x₁ ≥ 0 is inside surface 1, x₂ ≥ 0 inside surface 2).

- ``lanzon_s5``: the §5 simulation's reference, on each axis: a sine outside
  the environment, a spline crossing ``x_r = 0`` at ``crossing_speed_m_s``
  (1 m/s in the paper), a sine inside, and a spline back out; axis 2 runs the
  same profile ``axis2_delay_s`` later (the paper's phase shift, Fig 9).
- ``circle``: the §6.2 experiment's reference, a circle of radius ``radius_m``
  whose diameter lies on surface 1 (centre at x₁ = 0), started at its point
  furthest outside and spun up smoothly to ``period_s`` per turn.

Both are twice differentiable (the synthesis assumes it, §5): the splines are
quintics matching position, velocity and acceleration at both ends. Time is
the caller's integer tick, ``t = k·dt``; every sample is computed afresh.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import BPoly

Piece = Callable[[NDArray], tuple[NDArray, ...]]

__all__ = ["ARM_KINDS", "ArmTrajectory", "CircleSpec", "LanzonS5Spec", "make_arm_trajectory"]


def _quintic(t0: float, t1: float, a: tuple, b: tuple) -> Piece:
    """The quintic from state ``a = (x, ẋ, ẍ)`` at ``t0`` to state ``b`` at ``t1``.

    Returns the function of t giving x, ẋ, ẍ (scipy's Bernstein form,
    ``BPoly.from_derivatives``: two ends with three derivatives each make a quintic).
    """
    x = BPoly.from_derivatives([t0, t1], [list(a), list(b)])
    v, acc = x.derivative(1), x.derivative(2)
    return lambda tt: (x(tt), v(tt), acc(tt))


def _problems(spec: object) -> list[tuple[str, str]]:
    out = []
    for f in fields(spec):  # type: ignore[arg-type]
        value = getattr(spec, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            out.append((f.name, f"must be finite, got {value!r}"))
    return out


@dataclass(frozen=True)
class LanzonS5Spec:
    """The §5 reference on each axis (times from that axis's own start).

    From rest at the start position a quintic of ``settle_s`` joins the outside
    sine ``outside_m + outside_amp_m·sin(2πt/T_out)``; after ``outside_cycles``
    periods a quintic accelerates into the environment and crosses x_r = 0 at
    ``crossing_speed_m_s`` (with zero acceleration), a second one joins the
    inside sine ``inside_m + inside_amp_m·sin(2πt/T_in)``; after
    ``inside_cycles + ½`` periods (moving outwards) the same two splines in
    reverse leave the environment, crossing x_r = 0 at the same speed, and
    come to rest at ``outside_m``. Each spline's duration is its distance over
    the mean of its end speeds, so it runs monotonically.

    Attributes
    ----------
    start_m, start2_m : float
        Axis 1's and axis 2's start, at rest (the arm's initial x₁, x₂), m.
    settle_s : float
        Duration of the first quintic, s.
    outside_m, outside_amp_m, outside_period_s : float
        The outside sine (must stay below x = 0).
    outside_cycles : int
        Its number of periods.
    crossing_speed_m_s : float
        |ẋ_r| where the reference crosses the surface (1 m/s in the paper).
    inside_m, inside_amp_m, inside_period_s : float
        The inside sine (must stay above x = 0).
    inside_cycles : int
        Its number of whole periods (plus a half, to leave moving outwards).
    axis2_delay_s : float
        Axis 2 runs the same profile this much later (holding ``start2_m`` before).
    """

    kind: ClassVar[str] = "lanzon_s5"
    start_m: float = -0.07
    start2_m: float = -0.05
    settle_s: float = 0.6
    outside_m: float = -0.05
    outside_amp_m: float = 0.02
    outside_period_s: float = 1.0
    outside_cycles: int = 1
    crossing_speed_m_s: float = 1.0
    inside_m: float = 0.03
    inside_amp_m: float = 0.01
    inside_period_s: float = 1.0
    inside_cycles: int = 2
    axis2_delay_s: float = 4.0

    def problems(self) -> list[tuple[str, str]]:
        """Problems of this spec as ``(key, what is wrong)`` pairs; empty if valid."""
        out = _problems(self)
        if self.outside_m + abs(self.outside_amp_m) >= 0.0:
            out.append(("outside_m", "the outside sine must stay below x = 0"))
        if self.inside_m - abs(self.inside_amp_m) <= 0.0:
            out.append(("inside_m", "the inside sine must stay above x = 0"))
        for name in ("settle_s", "outside_period_s", "inside_period_s", "crossing_speed_m_s"):
            if getattr(self, name) <= 0.0:
                out.append((name, f"must be > 0, got {getattr(self, name)!r}"))
        for name in ("outside_cycles", "inside_cycles"):
            if getattr(self, name) < 0:
                out.append((name, f"must be >= 0, got {getattr(self, name)!r}"))
        if self.axis2_delay_s < 0.0:
            out.append(("axis2_delay_s", f"must be >= 0, got {self.axis2_delay_s!r}"))
        return out

    def axis(self, t: NDArray, start: float) -> tuple[NDArray, NDArray, NDArray]:
        """x_r, ẋ_r, ẍ_r of one axis at times t (from that axis's start)."""
        w_out = 2.0 * math.pi / self.outside_period_s
        w_in = 2.0 * math.pi / self.inside_period_s
        a_out, a_in, v_c = self.outside_amp_m, self.inside_amp_m, self.crossing_speed_m_s

        def sine(c: float, a: float, w: float, t0: float) -> Piece:
            def f(tt: NDArray) -> tuple[NDArray, ...]:
                ph = w * (tt - t0)
                return c + a * np.sin(ph), a * w * np.cos(ph), -a * w * w * np.sin(ph)

            return f

        spline = _quintic

        pieces: list[tuple[float, float, Piece]] = []
        t0 = 0.0

        def add(duration: float, fn_of_t0: Callable[[float, float], Piece]) -> None:
            nonlocal t0
            pieces.append((t0, t0 + duration, fn_of_t0(t0, t0 + duration)))
            t0 += duration

        on_out = (self.outside_m, a_out * w_out, 0.0)
        on_in = (self.inside_m, a_in * w_in, 0.0)
        off_in = (self.inside_m, -a_in * w_in, 0.0)
        cross_in, cross_out = (0.0, v_c, 0.0), (0.0, -v_c, 0.0)
        rest = (self.outside_m, 0.0, 0.0)
        add(self.settle_s, lambda a, b: spline(a, b, (start, 0.0, 0.0), on_out))
        add(
            self.outside_cycles * self.outside_period_s,
            lambda a, b: sine(*on_out[:1], a_out, w_out, a),
        )
        add(2 * -self.outside_m / (on_out[1] + v_c), lambda a, b: spline(a, b, on_out, cross_in))
        add(2 * self.inside_m / (v_c + on_in[1]), lambda a, b: spline(a, b, cross_in, on_in))
        add(
            (self.inside_cycles + 0.5) * self.inside_period_s,
            lambda a, b: sine(self.inside_m, a_in, w_in, a),
        )
        add(2 * self.inside_m / (a_in * w_in + v_c), lambda a, b: spline(a, b, off_in, cross_out))
        add(2 * -self.outside_m / v_c, lambda a, b: spline(a, b, cross_out, rest))
        x, v, acc = (
            np.full_like(t, self.outside_m, dtype=float),
            np.zeros_like(t),
            np.zeros_like(t),
        )
        for lo, hi, fn in pieces:
            m = (t >= lo) & (t < hi)
            if m.any():
                x[m], v[m], acc[m] = fn(t[m])
        return x, v, acc

    def sample(self, t: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """(x_r, ẋ_r, ẍ_r), each of shape (len(t), 2)."""
        x1 = self.axis(t, self.start_m)
        x2 = self.axis(np.maximum(t - self.axis2_delay_s, 0.0), self.start2_m)
        return tuple(np.stack([a, b], axis=1) for a, b in zip(x1, x2, strict=True))


@dataclass(frozen=True)
class CircleSpec:
    """The §6.2 reference: a circle with its diameter on surface 1.

    ``x_r = (−R cos θ, R sin θ)``, starting at (−R, 0) at rest; θ̇ rises
    smoothly (a quintic in θ̇) from 0 to 2π/``period_s`` over ``spin_up_s``.

    Attributes
    ----------
    radius_m : float
        R (7 cm in the paper).
    period_s : float
        Time of one turn once spun up.
    spin_up_s : float
        Duration of the smooth start.
    """

    kind: ClassVar[str] = "circle"
    radius_m: float = 0.07
    period_s: float = 4.0
    spin_up_s: float = 1.0

    def problems(self) -> list[tuple[str, str]]:
        """Problems of this spec as ``(key, what is wrong)`` pairs; empty if valid."""
        out = _problems(self)
        for name in ("radius_m", "period_s", "spin_up_s"):
            if getattr(self, name) <= 0.0:
                out.append((name, f"must be > 0, got {getattr(self, name)!r}"))
        return out

    def sample(self, t: NDArray) -> tuple[NDArray, NDArray, NDArray]:
        """(x_r, ẋ_r, ẍ_r), each of shape (len(t), 2)."""
        w = 2.0 * math.pi / self.period_s
        ts = self.spin_up_s
        # θ̇: the quintic from rest to w over [0, ts] (zero θ̈ and θ⃛ at both ends), then w;
        # θ is its integral from 0 (ts·w/2 at ts, by symmetry)
        spin = BPoly.from_derivatives([0.0, ts], [[0.0, 0.0, 0.0], [w, 0.0, 0.0]])
        during = np.clip(t, 0.0, ts)
        theta = np.where(t < ts, spin.antiderivative()(during), w * (ts * 0.5 + (t - ts)))
        rate = np.where(t < ts, spin(during), w)
        acc = np.where(t < ts, spin.derivative()(during), 0.0)
        r = self.radius_m
        c, sn = np.cos(theta), np.sin(theta)
        x = np.stack([-r * c, r * sn], axis=1)
        v = np.stack([r * sn * rate, r * c * rate], axis=1)
        a = np.stack([r * (c * rate**2 + sn * acc), r * (-sn * rate**2 + c * acc)], axis=1)
        return x, v, a


ARM_KINDS: dict[str, type] = {LanzonS5Spec.kind: LanzonS5Spec, CircleSpec.kind: CircleSpec}


class ArmTrajectory:
    """A reference sampled on the tick grid: ``x_r, ẋ_r, ẍ_r`` by tick."""

    def __init__(self, spec: LanzonS5Spec | CircleSpec, dt_s: float, n_ticks: int) -> None:
        self.spec = spec
        self.dt_s = dt_s
        t = np.arange(n_ticks + 1) * dt_s
        self.x, self.xd, self.xdd = spec.sample(t)

    def at(self, tick: int) -> tuple[NDArray, NDArray, NDArray]:
        """The reference at ``tick`` (held at the last sample past the end)."""
        k = min(max(tick, 0), len(self.x) - 1)
        return self.x[k], self.xd[k], self.xdd[k]


def make_arm_trajectory(
    spec: LanzonS5Spec | CircleSpec, dt_s: float, n_ticks: int
) -> ArmTrajectory:
    """Sample ``spec`` on ticks 0..n_ticks."""
    return ArmTrajectory(spec, dt_s, n_ticks)
