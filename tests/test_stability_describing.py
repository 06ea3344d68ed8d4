"""The describing-function analysis of the valve's nonlinearities (controller/describing.py)
against the linear loop and against the lockstep co-simulation."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from bench.stability import SETS, check
from controller.describing import (
    Rod,
    ValveChain,
    chain_response,
    describing_function,
    harmonic_balance,
    valve_velocity_gains,
)
from controller.stability import LoopParameters, analyse, law_z
from hilcan.cli import main
from hilcan.errors import ConfigError

T = 1.0 / 300.0


def chain(**kw: float) -> ValveChain:
    values = dict(
        kp_v_per_m=100.0,
        kv_v_s_per_m=15.0,
        us_extend_v=1.0,
        us_retract_v=-1.3,
        u_limit_v=5.0,
        spool_lag_s=0.02,
        overlap_pos_v=1.0,
        overlap_neg_v=1.3,
        velocity_gain_m_per_s_per_v=0.0455,
        dt_s=T,
    )
    return ValveChain(**(values | kw))


def test_the_linear_chain_has_the_describing_function_of_its_transfer_function() -> None:
    # no u_s, overlap or saturation: N_w is G · lag · PD, sampled (a mean over each period)
    c = chain().linear()
    w = 2 * math.pi * 20.0
    n_w, _, bias = describing_function(c, np.array([1e-3, 1e-2]), w)
    z = np.exp(1j * w * T)
    alpha = math.exp(-T / 0.02)
    pd = 100.0 + 15.0 * (1 - 1 / z) / T
    # mean over a period of the spool, x_{k+1} = α x_k + (1 − α) u_k, inside each period
    x_over_u = (1 - alpha) / (z - alpha)
    decay = (1.0 - alpha) * 0.02 / T  # ∫₀^T e^{−σ/τ} dσ / T = (1 − α) τ/T
    mean = (1 - decay) + decay * x_over_u  # the mean of u + (x_k − u) e^{−σ/τ}
    expected = 0.0455 * pd * mean
    assert n_w == pytest.approx(np.full(2, expected), rel=0.03)
    assert np.all(np.abs(bias) < 1e-3 * np.array([1e-3, 1e-2]))  # no asymmetry, no bias


def test_small_fast_errors_leave_the_spool_inside_its_overlap() -> None:
    # the deadband compensation alternating with the error averages out in the spool lag
    n_w, _, _ = describing_function(chain(), np.array([1e-5, 1e-4]), math.pi / T)
    assert np.all(np.abs(n_w) == 0.0)
    n_lin, _, _ = describing_function(chain().linear(), np.array([1e-5]), math.pi / T)
    assert abs(n_lin[0]) > 0.5  # the linear valve passes it: what the linear loop sees


def test_a_constant_error_moves_the_rod_at_the_valve_gain() -> None:
    e = np.full(400, 2e-3)  # u = K_p e + u_s = 1.2 V, 0.2 V beyond the overlap
    w, v = chain_response(chain(), e)
    assert w[-1] == pytest.approx(0.0455 * 0.2, rel=1e-6)
    assert v[-1] == pytest.approx(w[-1], rel=1e-6)


def test_the_orifices_give_the_identified_valve_gain() -> None:
    # eq 35's a = 4.55 1/s at K_p = 100 V/m is G = 0.0455 m/s per V: the plant's orifices
    # at 200 bar give it extending (the FMU reproduces eq 35), a little less retracting
    area_a = math.pi / 4 * 0.08**2
    area_b = area_a - math.pi / 4 * 0.045**2
    g_ext, g_ret = valve_velocity_gains(area_a, area_b, 2e7, 4.4e-4, 3.5e6, 5.0, 1.0, 1.3)
    assert g_ext == pytest.approx(4.55 / 100.0, rel=0.02)
    assert 0.8 * g_ext < g_ret < g_ext


def test_the_friction_describing_function_falls_with_the_velocity() -> None:
    rod = Rod(1.8e7, 30.0, 800.0, 0.005, 4000.0)
    c = rod.friction_damping(np.array([1e-5, 0.05, 0.5]))
    assert c[0] == pytest.approx(4000.0 + 800.0 / 0.005, rel=1e-3)  # the slope at rest
    assert c[1] == pytest.approx(4000.0 + 4 * 800.0 / (math.pi * 0.05), rel=0.05)  # Coulomb
    assert c[0] > c[1] > c[2]


@pytest.mark.parametrize(("k_e", "stable"), [(2.5e6, True), (3.9e6, False)])
def test_the_linear_harmonic_balance_is_the_linear_verdict(k_e: float, stable: bool) -> None:
    # rigid oil column, linear valve: 1 + Λ = 0 is the sampled loop's characteristic
    # equation on the unit circle, so the crossover gain passes 1 where eq 10 changes verdict
    p = LoopParameters(388.9, 1.61e4, 1e5, 0.22, 4.55, k_e, 300.0, T, valve_lag_s=0.02)
    hb = harmonic_balance(chain().linear(), law_z(p), k_e, 300.0, amplitude_m=np.array([1e-3]))
    assert analyse(p).stable is stable
    assert bool(hb.crossover_gain[0] < 1.0) is stable
    assert abs(hb.crossover_gain[0] - 1.0) > 0.1
    assert 2 * math.pi * 35 < hb.crossover_rad_s[0] < 2 * math.pi * 50  # the 40 Hz crossing


def test_invalid_chain_parameters_are_listed() -> None:
    with pytest.raises(ConfigError) as info:
        chain(spool_lag_s=0.0, dt_s=-1.0, kp_v_per_m=math.nan)
    assert len(info.value.problems) == 3


def test_analyze_stability_prints_the_extended_verdict(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    ps = next(s for s in SETS if s.name == "md-130")
    path = tmp_path / "md-130.toml"
    path.write_text(ps.scenario_text(5.0))
    assert main(["analyze", "stability", str(path)]) == 0
    out = capsys.readouterr().out
    assert "verdict: STABLE" in out  # the linear eq 10
    assert "limit cycle predicted: ~" in out  # and what the valve makes of it
    assert "orbits of the sampled loop (the verdicts above disagree" in out
    assert "extended verdict: OSCILLATES" in out
    assert main(["analyze", "stability", str(path), "--json"]) == 0
    df = json.loads(capsys.readouterr().out)["describing_function"]
    assert df["verdict"] == "limit cycle"
    assert df["limit_cycle"]["stable"] is True
    assert 10.0 < df["limit_cycle"]["Hz"] < 30.0
    assert df["final_verdict"] == "oscillates"
    assert 10.0 < df["orbits"]["force_Hz"] < 30.0  # the sampled loop's, too


# ---- against the co-simulation ------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "analysis", "linear", "extended"),
    [
        ("paper", "stable", "stable", "stable"),
        ("stiff-3.1e6", "limit cycle", "stable", "oscillates"),  # r ≈ 1.03: at the boundary
        ("md-130", "limit cycle", "stable", "oscillates"),
        ("light-1.0", "stable", "unstable", "stable"),  # the 150 Hz mode inside the overlap
        # the relaxation the harmonic balance misses, the sampled loop's orbits find
        ("light-1.5-1e6", "stable", "unstable", "oscillates"),
    ],
)
def test_the_extended_verdict_agrees_with_the_lockstep_cosimulation(
    tmp_path: Path, name: str, analysis: str, linear: str, extended: str
) -> None:
    ps = next(s for s in SETS if s.name == name)
    row = check(ps, tmp_path)
    assert row["analysis"] == analysis, row  # the harmonic balance
    assert row["linear"] == linear, row  # where eq 10 alone is right and where it is not
    assert row["third stage"] == ((analysis == "stable") != (linear == "stable")), row
    assert row["extended"] == extended, row
    settles = extended == "stable"
    assert row["co-simulation"] == ("settles" if settles else "oscillates"), row
    assert row["agree"], row
    assert row["orbits agree"], row
    ratio = row["force ptp ratio late/early"]
    assert ratio < 0.05 if settles else ratio > 0.5  # clear of the classifier's 0.3
    if math.isfinite(row["cycle Hz"]):  # the predicted frequency is the co-simulation's
        assert row["cycle Hz"] == pytest.approx(row["co-sim Hz"], rel=0.2)


@pytest.mark.parametrize("name", ["light-1.5-1e6", "light-1.0", "light-1.7", "paper"])
def test_the_orbits_of_the_sampled_loop_decide_where_the_two_verdicts_disagree(
    tmp_path: Path, name: str
) -> None:
    # light-1.0, light-1.7 and light-1.5-1e6: eq 10 unstable (a pole at z = -2.1, -1.4,
    # -6.3), the harmonic balance stable; the reduced model run from its rest settles for
    # the first two and, for the third, holds the relaxation of the co-simulation: a slow
    # swing of the force (< 2 Hz) under saturated chatter of the command (> 40 Hz)
    from hilcan.commands.analyze import loop_parameters, nonlinear
    from hilcan.scenario import load_scenario

    ps = next(s for s in SETS if s.name == name)
    path = tmp_path / f"{name}.toml"
    path.write_text(ps.scenario_text(5.0))
    scenario = load_scenario(path)
    p = loop_parameters(scenario)
    result = nonlinear(scenario, p, analyse(p).stable)
    assert result.verdict == "stable"  # the harmonic balance
    if name == "paper":  # the two verdicts agree: no third stage
        assert result.orbits is None
        assert result.final_verdict == "stable"
        return
    o = result.orbits
    assert o is not None
    if name == "light-1.5-1e6":
        assert result.final_verdict == "oscillates"
        assert o.decay.min() > 0.3  # from every start
        assert o.force_hz < 2.0 < 40.0 < o.command_hz
        assert o.saturated > 0.5
        assert o.late_force_ptp_n.max() > 3000.0
    else:
        assert result.final_verdict == "stable"
        assert o.decay.max() < 0.02  # clear of ORBIT_DECAY, 0.1


# ---- the backhoe's per-cylinder harmonic balance (eq 30) ------------------------------------


def test_one_cylinder_of_the_per_cylinder_balance_is_the_stick_cylinders() -> None:
    # md-130 (a 18 Hz limit cycle) as a one-cylinder eq 30 loop with the hydraulic model: the
    # loop broken at the valve, the friction at the rod's own velocity amplitude, against the
    # stick cylinder's harmonic balance with its Rod (a second implementation). The load pins
    # read the oil's force, the stick's the rope's: alike when the rod has (almost) no mass.
    from controller.describing import SealFriction, task_harmonic_balance_per_cylinder
    from controller.stability import TaskLoopParameters

    one = lambda v: np.array([[v]])  # noqa: E731
    k_e, k_h, mass = 1e6, 1.8e7, 1e-3
    stick = LoopParameters(130.0, 3000.0, 1e5, 0.22, 4.55, k_e, 300.0, T, valve_lag_s=0.02)
    task = TaskLoopParameters(
        *(one(v) for v in (1.0, 1.0, 0.0, 130.0, 3000.0, 1e5, mass, 300.0, k_e)),
        np.array([0.22]),
        np.array([4.55]),
        np.array([100.0]),
        np.array([15.0]),
        0.02,
        T,
        hydraulic_stiffness_n_per_m=np.array([k_h]),
        cylinder_damping_n_s_per_m=np.array([4000.0 + 800.0 / 0.005]),
    )
    amp = np.geomspace(1e-4, 3e-2, 14)
    w = 2 * math.pi * np.geomspace(5.0, 140.0, 40)
    rod = Rod(k_h, mass, 800.0, 0.005, 4000.0)
    ref = harmonic_balance(chain(), law_z(stick), k_e, 300.0, rod, amp, w)
    friction = SealFriction(np.array([800.0]), np.array([4000.0]), 0.005)
    got = task_harmonic_balance_per_cylinder(chain(), task, friction, amp, w)
    big = amp > 2e-3  # (at the onset, ~1 mm, r is steep in A: the friction's V differs)
    assert got.crossover_gain[big] == pytest.approx(ref.crossover_gain[big], rel=0.05)
    (c_ref,) = [c for c in ref.limit_cycles if c.stable]
    (c_got,) = [c for c in got.limit_cycles if c.stable]
    assert c_got.hz == pytest.approx(c_ref.hz, rel=0.05)
    assert c_got.amplitude_m == pytest.approx(c_ref.amplitude_m, rel=0.1)
    assert c_got.force_amplitude_n == pytest.approx(c_ref.force_amplitude_n, rel=0.1)


def test_the_seal_friction_per_cylinder_is_the_rods() -> None:
    from controller.describing import SealFriction

    friction = SealFriction(np.array([1100.0, 800.0]), np.array([5600.0, 4000.0]), 0.005)
    v = np.array([[1e-6, 0.02], [0.05, 0.3]])
    c = friction.damping(v)
    for i, (f_c, c_v) in enumerate(((1100.0, 5600.0), (800.0, 4000.0))):
        rod = Rod(1e7, 1.0, f_c, 0.005, c_v)
        assert c[:, i] == pytest.approx(rod.friction_damping(v[:, i]), rel=1e-3)
    assert c[0, 0] == pytest.approx(5600.0 + 1100.0 / 0.005, rel=1e-3)  # at rest


def test_the_missed_relaxation_is_the_chain_driven_by_content_near_the_nyquist_frequency(
    tmp_path: Path,
) -> None:
    # light-1.5-1e6 (docs/stability.md, the harmonic balance's miss): the chain, fed the
    # co-simulated errors, is the controller's command and the rod's mean velocity; the
    # rod extends against an error that says retract only with the error's content above
    # 90 Hz, which no describing function of a sinusoid (and its bias) carries
    from bench.stability import DURATION_S
    from can_bridge.bus import BusConfig
    from can_bridge.trace import INTERNALS_TOPIC, TraceReader
    from controller.describing import analyse_nonlinear
    from hilcan import launcher
    from hilcan.commands.analyze import _plant_defaults, loop_parameters
    from hilcan.scenario import load_scenario

    ps = next(s for s in SETS if s.name == "light-1.5-1e6")
    path = tmp_path / "light.toml"
    path.write_text(ps.scenario_text(DURATION_S))
    scenario = load_scenario(path)
    trace = tmp_path / "light.mcap"
    launcher.run(
        scenario, BusConfig(interface="virtual"), trace, show_progress=False, say=lambda *a: None
    )
    reader = TraceReader(trace)
    t, l_d = reader.series(INTERNALS_TOPIC, "l_d_m")
    _, l = reader.series(INTERNALS_TOPIC, "l_m")
    _, u = reader.series(INTERNALS_TOPIC, "u_v")
    p = loop_parameters(scenario)
    plant = _plant_defaults("stick_cylinder") | {
        k: float(v) for k, v in scenario.plant_parameters.items()
    }
    c = analyse_nonlinear(p, plant, law_z(p)).chain
    e = l_d - l
    de = np.diff(e, prepend=e[:1]) / c.dt_s
    u_chain = np.clip(
        c.kp_v_per_m * e + c.kv_v_s_per_m * de + np.where(e >= 0.0, c.us_extend_v, c.us_retract_v),
        -c.u_limit_v,
        c.u_limit_v,
    )
    assert np.allclose(u_chain[1:], u[1:], atol=1e-6)
    w, _ = chain_response(c, e)
    rate = np.diff(l, append=l[-1]) / c.dt_s
    against = 0
    for start in np.arange(1.0, DURATION_S - 0.2, 0.25):
        s = (t >= start) & (t < start + 0.25)
        assert w[s].mean() == pytest.approx(rate[s].mean(), abs=2.5e-3)  # m/s
        if e[s].mean() > -0.04 or rate[s].mean() < 5e-3:
            continue
        against += 1  # extending at > 5 mm/s with the error's mean below −40 mm
        es = e[s]
        spectrum = np.fft.rfft(es - es.mean())
        hz = np.fft.rfftfreq(len(es), c.dt_s)

        def flow(keep: np.ndarray, es: np.ndarray = es, spectrum: np.ndarray = spectrum) -> float:
            wave = es.mean() + np.fft.irfft(np.where(keep, spectrum, 0.0), len(es))
            return float(chain_response(c, np.tile(wave, 3))[0][len(es) :].mean())

        assert flow(hz < 90.0) < 0.0 < flow(hz >= 0.0)  # restoring without, driving with
    assert against >= 2


def test_the_continued_fixed_points_find_the_backhoes_lightly_damped_oscillation(
    tmp_path: Path,
) -> None:
    # far-bd1500-kn4e6 (a lightly damped target reaching out on stiff ground): from the
    # uniform start alone the relative amplitudes fall, at 0.5-1.5 mm, onto a fixed point
    # with two valves inside their overlap (a dead locus), and the balance called it stable
    # (r max 0.45); continued from the neighbouring amplitudes they keep the three valves
    # open, r passes 1 there, and the co-simulation does not settle either
    from bench.stability import BACKHOE_SETS, check_backhoe

    row = check_backhoe(next(s for s in BACKHOE_SETS if s.name == "far-bd1500-kn4e6"), tmp_path)
    assert row["analysis"] == "limit cycle", row
    assert row["r max"] > 1.2, row
    assert row["linear"] == "unstable", row
    assert row["co-simulation"] == "oscillates", row
    assert row["agree"], row
