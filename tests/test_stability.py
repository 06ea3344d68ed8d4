"""The Nyquist analysis of eq 10 (controller/stability.py, `hilcan analyze stability`),
checked against its own algebra, the paper's eq 11, the law that runs, and the lockstep
co-simulation over CAN."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from bench.stability import SETS, check
from controller.design import closed_loop_eq11
from controller.laws import ImpedanceFilter, InversePlant
from controller.stability import (
    LoopParameters,
    _controller_z,
    _position_loop_s,
    analyse,
    continuous_loop,
)
from hilcan.cli import main
from hilcan.errors import ConfigError

T = 1.0 / 300.0


def loop(**kw: float | str) -> LoopParameters:
    """The paper's design on its rope (eq 36-41), at 300 Hz, with the spool lag."""
    base = dict(
        m_d_kg=388.9,
        b_d_n_s_per_m=1.61e4,
        k_d_n_per_m=1e5,
        tau_s=0.22,
        pole_per_s=4.55,
        k_e_n_per_m=2.5e5,
        b_e_n_s_per_m=300.0,
        dt_s=T,
        valve_lag_s=0.02,
    )
    return LoopParameters(**(base | kw))


VARIANTS = [
    {},
    {"k_e_n_per_m": 6e6},
    {"k_e_n_per_m": 1e6, "m_d_kg": 60.0, "b_d_n_s_per_m": 3000.0},
    {"m_d_kg": 1.0, "b_d_n_s_per_m": 1000.0},
    {"position_model": "eq35"},
    {"position_model": "eq35", "k_e_n_per_m": 4e6},
    {"position_model": "eq35", "valve_lag_s": 0.0, "m_d_kg": 0.3, "b_d_n_s_per_m": 300.0},
    {"valve_lag_s": 0.0, "k_e_n_per_m": 1.2e6},
]


@pytest.mark.parametrize("kw", VARIANTS)
@pytest.mark.parametrize("discrete", [True, False])
def test_encirclements_count_the_unstable_closed_loop_poles(kw: dict, discrete: bool) -> None:
    # Nyquist Z = N + P, against the eigenvalues of the closed loop in state space (z) or
    # the roots of 1 + L (s): two independent computations
    result = analyse(loop(**kw), discrete=discrete)
    assert result.consistent, (result.encirclements, result.closed_loop_unstable)
    assert result.open_loop_unstable == 0  # Q and H are stable (§3.3)


def test_the_set_has_stable_and_unstable_loops() -> None:
    verdicts = {analyse(loop(**kw)).stable for kw in VARIANTS}
    assert verdicts == {True, False}


def test_a_perfect_inverse_gives_the_poles_of_eq11() -> None:
    # Q = 1 (eq 35 model, tau = 1/a, no lag): 1 + L = 0 is (s + a) times eq 11
    a = 4.55
    p = loop(position_model="eq35", valve_lag_s=0.0, tau_s=1.0 / a)
    poles = np.sort_complex(continuous_loop(p).closed_loop_poles)
    omega_n, zeta = closed_loop_eq11(p.m_d_kg, p.b_d_n_s_per_m, p.k_d_n_per_m, 2.5e5, 300.0)
    eq11 = np.roots([1.0, 2 * zeta * omega_n, omega_n**2])
    expected = np.sort_complex(np.concatenate([eq11, [-a]]))
    np.testing.assert_allclose(poles, expected, rtol=1e-9)


def test_the_pd_model_has_the_identified_pole_at_low_frequency() -> None:
    # P(s) = 1 - s/a + O(s^2) like eq 35: G = a/K_p; with other gains too
    for kp, kv in [(100.0, 15.0), (60.0, 4.0)]:
        p = loop(kp_v_per_m=kp, kv_v_s_per_m=kv)
        num, den = _position_loop_s(p)
        d_p = (np.polyval(np.polyder(num), 0) * np.polyval(den, 0)) - (
            np.polyval(num, 0) * np.polyval(np.polyder(den), 0)
        )
        assert np.polyval(num, 0) / np.polyval(den, 0) == pytest.approx(1.0)  # P(0) = 1, eq 1
        assert -1.0 / (d_p / np.polyval(den, 0) ** 2) == pytest.approx(4.55, rel=1e-12)


def test_the_sampled_controller_is_the_law_that_runs() -> None:
    # K(z) = P^-1(z) H(z) against controller.laws' filter and inverse, fed an impulse of force
    p = loop()
    filt = ImpedanceFilter(p.m_d_kg, p.b_d_n_s_per_m, p.k_d_n_per_m, T)
    inverse = InversePlant(p.tau_s, T)
    inverse.update(0.0)
    n = 200
    law = np.array([inverse.update(filt.update(1.0 if k == 0 else 0.0)) for k in range(n)])
    num, den = _controller_z(p)
    _, (h,) = signal.dimpulse((num, den, T), n=n)
    np.testing.assert_allclose(h[:, 0], law, rtol=1e-9, atol=1e-15)


def test_sampling_faster_approaches_the_continuous_loop() -> None:
    # z = e^{sT}: the slow closed-loop poles of the sampled loop tend to those of eq 10
    p = loop(dt_s=1e-4)
    s_poles = continuous_loop(p).closed_loop_poles
    z_poles = analyse(p).loop.closed_loop_poles
    mapped = np.log(z_poles[np.abs(z_poles) > 1e-6]) / p.dt_s
    for s in s_poles[np.abs(s_poles) < 200]:
        assert np.min(np.abs(mapped - s)) < 0.02 * abs(s), s


def test_sampling_decides_near_the_boundary() -> None:
    # unstable at 300 Hz, stable at 3 kHz and in s: the half-sampling-rate pole (z < -1)
    p = loop(m_d_kg=1.0, b_d_n_s_per_m=1000.0)
    at_300 = analyse(p)
    assert not at_300.stable
    assert at_300.dominant_pole.real < -1.0
    assert analyse(p, discrete=False).stable
    assert analyse(dataclasses.replace(p, dt_s=1.0 / 3000.0)).stable


def test_the_gain_margin_is_the_factor_that_reaches_the_boundary() -> None:
    # L is proportional to (K_e, B_e): scaling both by the gain margin puts a pole on |z| = 1
    p = loop(k_e_n_per_m=1e6)
    gm = analyse(p).margins.gain
    assert 1.0 < gm < 10.0
    for factor, stable in [(0.97, True), (1.03, False)]:
        q = dataclasses.replace(
            p, k_e_n_per_m=factor * gm * p.k_e_n_per_m, b_e_n_s_per_m=factor * gm * 300.0
        )
        assert analyse(q).stable is stable, factor


def test_invalid_parameters_are_listed() -> None:
    with pytest.raises(ConfigError) as info:
        loop(m_d_kg=0.0, k_e_n_per_m=-1.0, position_model="pid")
    assert len(info.value.problems) == 3


# ---- the command ------------------------------------------------------------------------


def scenario_file(tmp_path: Path, name: str) -> Path:
    ps = next(s for s in SETS if s.name == name)
    path = tmp_path / f"{name}.toml"
    path.write_text(ps.scenario_text(5.0))
    return path


def test_analyze_stability_prints_the_verdict_and_draws_the_nyquist_plot(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    png = tmp_path / "nyquist.png"
    assert main(["analyze", "stability", "pulsed", "--png", str(png)]) == 0
    out = capsys.readouterr().out
    assert "verdict: STABLE" in out
    assert "N = 0 clockwise encirclements" in out
    assert "phase margin" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["analyze", "stability", str(scenario_file(tmp_path, "stiff-6e6")), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["sampled"]["stable"] is False
    assert result["sampled"]["encirclements_cw"] == 2
    assert result["sampled"]["closed_loop_unstable_poles"] == 2
    assert result["sampled"]["gain_margin"] < 1.0
    assert result["sampled"]["parameters"]["k_e_n_per_m"] == 6e6


def test_analyze_stability_at_another_rate(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # --rate: the light target that is unstable at the scenario's 300 Hz is stable at 3 kHz
    path = str(scenario_file(tmp_path, "light-1.0"))
    verdicts = []
    for rate in ([], ["--rate", "3000"]):
        assert main(["analyze", "stability", path, "--json", *rate]) == 0
        result = json.loads(capsys.readouterr().out)["sampled"]
        verdicts.append((result["stable"], result["parameters"]["dt_s"]))
    assert verdicts == [(False, pytest.approx(1 / 300)), (True, pytest.approx(1 / 3000))]


def test_analyze_stability_from_an_identification_trace(tmp_path: Path) -> None:
    # --pole-from: the pole identified from a position-mode run, not the eq 35 constant
    from can_bridge.bus import BusConfig
    from hilcan import launcher
    from hilcan.commands.analyze import _pole_from_trace
    from hilcan.scenario import load_scenario, with_overrides

    trace = tmp_path / "pn.mcap"
    scenario = with_overrides(load_scenario("position_noise"), duration_s=8.0)
    launcher.run(
        scenario, BusConfig(interface="virtual"), trace, show_progress=False, say=lambda *a: None
    )
    a = _pole_from_trace(trace)
    assert a == pytest.approx(4.55, rel=0.15)  # the FMU's position loop reproduces eq 35
    assert main(["analyze", "stability", "pulsed", "--pole-from", str(trace)]) == 0


def test_analyze_stability_refuses_a_scenario_without_the_impedance_loop(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["analyze", "stability", "environment_id"]) == 1
    assert "mode must be impedance" in capsys.readouterr().err


# ---- against the co-simulation ------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "stable", "near"),
    [
        ("stiff-3.9e6", False, True),  # 12 % above the K_e boundary (3.48e6 N/m)
        ("stiff-6e6", False, False),
    ],
)
def test_the_verdict_agrees_with_the_lockstep_cosimulation(
    tmp_path: Path, name: str, stable: bool, near: bool
) -> None:
    # the linear eq 10 beside the co-simulation where it decides (the stable sets and those
    # it misjudges: tests/test_stability_describing.py, with the valve's nonlinearities)
    ps = next(s for s in SETS if s.name == name)
    row = check(ps, tmp_path)
    assert (row["linear"] == "stable") is stable
    if near:
        assert abs(row["gain margin dB"]) < 1.5  # close to the boundary
    assert row["co-simulation"] == ("settles" if stable else "oscillates"), row
    assert row["linear agrees"]
    assert row["agree"]
    ratio = row["force ptp ratio late/early"]
    assert ratio < 0.05 if stable else ratio > 0.5  # clear of the classifier's 0.3
