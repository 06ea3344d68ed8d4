"""Calibration of the stick-cylinder FMU to the paper (§5.1, eq 35): the
paper's inner position loop closed around the FMU identifies as
P(s) = a/(s+a) with a within 10 % of 4.55 1/s."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from controller.identify import first_order_pole
from controller.laws import PositionLoop, PositionLoopParams
from plant_fmu import fmu_path
from plant_fmu.runtime import PlantInstance

DT = 1.0 / 300.0
A_PAPER = 4.55  # eq 35: the oracle the simulation is checked against


def low_pass_white_noise(n: int, seed: int, cutoff_hz: float, std_m: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    b, a = signal.butter(2, cutoff_hz, fs=1.0 / DT)
    x = signal.lfilter(b, a, rng.standard_normal(n))
    return 0.30 + std_m * x / np.std(x)


def track(l_d: np.ndarray) -> np.ndarray:
    """The §5.1 loop (eq 33–34, Euler at 300 Hz, ±5 V) around the FMU, rope off."""
    loop = PositionLoop(PositionLoopParams(dt_s=DT))
    params = {"rope_enabled": False, "l_init_m": float(l_d[0])}
    l = np.empty_like(l_d)
    with PlantInstance(fmu_path("stick_cylinder"), DT, ["u_V"], ["extension_m"], params) as p:
        for k, ref in enumerate(l_d):
            (l[k],) = p.outputs()
            p.set_inputs([loop.update(ref, l[k])])
            p.step()
    return l


@pytest.mark.parametrize("seed", [1, 2])
def test_position_loop_identifies_as_eq35(seed: int) -> None:
    l_d = low_pass_white_noise(round(40.0 / DT), seed, cutoff_hz=0.5, std_m=0.025)
    l = track(l_d)
    a = first_order_pole(l_d, l, DT)
    assert a == pytest.approx(A_PAPER, rel=0.10)
    # and the first-order model predicts the response (Fig 4): simulate P(s) on l_d
    alpha = 1.0 - np.exp(-a * DT)
    model = signal.lfilter([0.0, alpha], [1.0, alpha - 1.0], l_d, zi=[(1 - alpha) * l[0]])[0]
    fit = 1.0 - np.linalg.norm(l - model) / np.linalg.norm(l - l.mean())
    assert fit > 0.8


def test_identification_recovers_a_known_pole() -> None:
    """The estimator itself, on the exact discrete first-order lag."""
    a_true = 3.0
    l_d = low_pass_white_noise(6000, 3, cutoff_hz=0.5, std_m=0.02)
    alpha = 1.0 - np.exp(-a_true * DT)
    l = signal.lfilter([0.0, alpha], [1.0, alpha - 1.0], l_d)
    assert first_order_pole(l_d, l, DT) == pytest.approx(a_true, rel=1e-9)


def step_response_pole(step_m: float) -> float:
    """The pole the simulation itself shows: fit l = l_0 + step (1 - e^{-a t}) to the
    response of the same loop to a step of l_d (least squares, scipy)."""
    from scipy.optimize import curve_fit

    n0, n = 30, round(3.0 / DT)
    l_d = np.full(n, 0.30)
    l_d[n0:] += step_m
    l = track(l_d)
    t = (np.arange(n) - n0) * DT
    after = t >= 0

    def model(t_s: np.ndarray, a: float) -> np.ndarray:
        return 0.30 + step_m * (1.0 - np.exp(-a * t_s))

    (a,), _ = curve_fit(model, t[after], l[after], p0=[4.0])
    return float(a)


def test_identified_pole_predicts_the_simulated_step_response() -> None:
    """The pole the simulation itself shows in a step response, against the one §5.1's
    least squares finds on a tracking run. The §5.1 loop is not exactly first order: with
    the valve's velocity gain G (m/s per V) it is G (K_v s + K_p) / ((1 + G K_v) s + G K_p),
    a lag whose low-frequency pole G K_p is what the tracking fit sees (a = G K_p), and
    whose step response settles with the pole G K_p / (1 + G K_v). So the identified a
    must predict the step-response pole a / (1 + a K_v / K_p)."""
    params = PositionLoopParams(dt_s=DT)
    l_d = low_pass_white_noise(round(40.0 / DT), 1, cutoff_hz=0.5, std_m=0.025)
    a_ls = first_order_pole(l_d, track(l_d), DT)
    predicted = a_ls / (1.0 + a_ls * params.kv_v_s_per_m / params.kp_v_per_m)
    a_step = float(np.mean([step_response_pole(s) for s in (0.01, -0.01)]))
    assert a_step == pytest.approx(predicted, rel=0.10)
    assert a_step < 0.8 * a_ls  # the two really differ: the K_v zero is there


@pytest.mark.parametrize("step_m", [0.01, -0.01])
def test_identification_on_a_step_run_recovers_its_step_response_pole(step_m: float) -> None:
    """The least squares of `hilcan identify position` on a simulated step-tracking run
    recovers the pole the simulation's own step response shows (a curve fit of
    l_0 + step (1 - e^{-a t}) to the same response)."""
    n0, n = 30, round(3.0 / DT)
    l_d = np.full(n, 0.30)
    l_d[n0:] += step_m
    a_ls = first_order_pole(l_d, track(l_d), DT)
    assert a_ls == pytest.approx(step_response_pole(step_m), rel=0.10)
