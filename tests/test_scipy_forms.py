"""The controller's discretisations and splines come from scipy; these tests hold that the
library forms give what the hand-written formulas they replaced gave (each old formula is
written out here, once, as the oracle), within 1e-12 relative, on several inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg

from controller import arm_trajectory
from controller.arm_trajectory import CircleSpec, LanzonS5Spec, _quintic
from controller.sliding_mode import _zoh
from controller.trajectory import _butterworth2_lowpass

RTOL = 1e-12


def _close(new: np.ndarray, old: np.ndarray) -> None:
    """Equal within RTOL relative to the largest magnitude (values cross zero)."""
    new, old = np.asarray(new, dtype=float), np.asarray(old, dtype=float)
    scale = max(float(np.max(np.abs(old))), np.finfo(float).tiny)
    np.testing.assert_allclose(new, old, rtol=RTOL, atol=RTOL * scale)


# ---- the formulas replaced ---------------------------------------------------------


def _old_zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    n = a.shape[0]
    block = np.zeros((n + 1, n + 1))
    block[:n, :n], block[:n, n] = a, b
    e = scipy.linalg.expm(block * dt)
    return e[:n, :n], e[:n, n]


def _old_quintic(t, t0, t1, a, b):
    h = t1 - t0
    x0, v0, a0 = a
    x1, v1, a1 = b
    c0, c1, c2 = x0, v0 * h, a0 * h * h / 2.0
    d = x1 - c0 - c1 - c2
    e = v1 * h - c1 - 2.0 * c2
    f = a1 * h * h - 2.0 * c2
    c3 = 10.0 * d - 4.0 * e + f / 2.0
    c4 = -15.0 * d + 7.0 * e - f
    c5 = 6.0 * d - 3.0 * e + f / 2.0
    s = (t - t0) / h
    x = c0 + s * (c1 + s * (c2 + s * (c3 + s * (c4 + s * c5))))
    v = (c1 + s * (2 * c2 + s * (3 * c3 + s * (4 * c4 + s * 5 * c5)))) / h
    acc = (2 * c2 + s * (6 * c3 + s * (12 * c4 + s * 20 * c5))) / (h * h)
    return x, v, acc


def _old_circle(spec: CircleSpec, t: np.ndarray):
    w = 2.0 * math.pi / spec.period_s
    ts = spec.spin_up_s
    s = np.clip(t / ts, 0.0, 1.0)
    smooth = s**3 * (10 - 15 * s + 6 * s * s)
    smooth_rate = 30 * s**2 * (1 - s) ** 2 / ts
    integral = ts * s**4 * (2.5 - 3 * s + s * s)
    theta = np.where(t < ts, w * integral, w * (ts * 0.5 + (t - ts)))
    rate = w * smooth
    acc = w * np.where(t < ts, smooth_rate, 0.0)
    r = spec.radius_m
    c, sn = np.cos(theta), np.sin(theta)
    x = np.stack([-r * c, r * sn], axis=1)
    v = np.stack([r * sn * rate, r * c * rate], axis=1)
    a = np.stack([r * (c * rate**2 + sn * acc), r * (-sn * rate**2 + c * acc)], axis=1)
    return x, v, a


def _old_butterworth2(cutoff_hz: float, dt_s: float):
    w = (2.0 / dt_s) * math.tan(math.pi * cutoff_hz * dt_s)
    c = 2.0 / dt_s
    a0 = c * c + math.sqrt(2.0) * w * c + w * w
    b = np.array([w * w, 2.0 * w * w, w * w]) / a0
    a = np.array(
        [1.0, (2.0 * w * w - 2.0 * c * c) / a0, (c * c - math.sqrt(2.0) * w * c + w * w) / a0]
    )
    return b, a


# ---- the comparisons -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("wn", "xi", "gain", "dt"),
    [
        (20.0, 1.0, 1.0, 1 / 250),  # the sliding mode's α filter (λ = 20 rad/s)
        (30.0, 0.7, 900.0, 1 / 250),  # the gate filter shape
        (5.0, 0.05, 25.0, 1e-3),  # lightly damped
        (200.0, 2.0, 1.0, 1 / 50),  # overdamped, fast against dt
    ],
)
def test_zoh_matches_the_block_exponential(wn: float, xi: float, gain: float, dt: float) -> None:
    a = np.array([[0.0, 1.0], [-(wn**2), -2.0 * xi * wn]])
    b = np.array([0.0, gain])
    ad, bd = _zoh(a, b, dt)
    old_ad, old_bd = _old_zoh(a, b, dt)
    assert ad.shape == (2, 2)
    assert bd.shape == (2,)
    _close(ad, old_ad)
    _close(bd, old_bd)


def test_zoh_on_a_random_third_order_system() -> None:
    rng = np.random.default_rng(7)
    for _ in range(5):
        a = rng.normal(size=(3, 3)) * 10.0
        b = rng.normal(size=3)
        dt = float(rng.uniform(1e-4, 1e-2))
        ad, bd = _zoh(a, b, dt)
        old_ad, old_bd = _old_zoh(a, b, dt)
        _close(ad, old_ad)
        _close(bd, old_bd)


def test_quintic_matches_the_closed_form() -> None:
    rng = np.random.default_rng(11)
    for _ in range(20):
        t0 = float(rng.uniform(-1.0, 5.0))
        t1 = t0 + float(rng.uniform(0.05, 2.0))
        a = tuple(rng.normal(size=3) * (0.1, 1.0, 10.0))
        b = tuple(rng.normal(size=3) * (0.1, 1.0, 10.0))
        t = np.linspace(t0, t1, 101)[:-1]
        for new, old in zip(_quintic(t0, t1, a, b)(t), _old_quintic(t, t0, t1, a, b), strict=True):
            _close(new, old)


@pytest.mark.parametrize(
    "spec",
    [CircleSpec(), CircleSpec(radius_m=0.03, period_s=2.0, spin_up_s=0.4)],
)
def test_circle_matches_the_closed_form(spec: CircleSpec) -> None:
    t = np.arange(-10, 2001) * 4e-3  # before the start, the spin-up and well past it
    for new, old in zip(spec.sample(t), _old_circle(spec, t), strict=True):
        _close(new, old)


def test_lanzon_reference_matches_the_closed_form_splines(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The whole §5 reference, against the same pieces built with the old spline formula."""
    spec = LanzonS5Spec()
    t = np.arange(0, 2501) * 4e-3  # 10 s: both axes' whole profiles
    new = spec.sample(t)

    def old_spline(t0, t1, a, b):
        return lambda tt: _old_quintic(tt, t0, t1, a, b)

    monkeypatch.setattr(arm_trajectory, "_quintic", old_spline)
    old = spec.sample(t)
    for n, o in zip(new, old, strict=True):
        _close(n, o)


@pytest.mark.parametrize(("cutoff_hz", "dt_s"), [(2.0, 1 / 300), (0.5, 1e-3), (40.0, 1 / 250)])
def test_butterworth_matches_the_bilinear_formula(cutoff_hz: float, dt_s: float) -> None:
    b, a = _butterworth2_lowpass(cutoff_hz, dt_s)
    old_b, old_a = _old_butterworth2(cutoff_hz, dt_s)
    _close(b, old_b)
    _close(a, old_a)
