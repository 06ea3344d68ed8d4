"""Tests of the single-cylinder impedance control laws and their design helpers.

The paper's published numbers (Salcudean et al., §5) are the oracles: each
test computes a value with the code and compares it with the paper, never a
constant with itself. Tolerances are the paper's rounding unless said.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal
from hypothesis import given
from hypothesis import strategies as st

from controller.design import (
    closed_loop_eq11,
    impedance_filter_gain,
    impedance_filter_poles,
    impedance_parameters,
    settling_time_s,
    steady_state_ratio,
)
from controller.laws import (
    ControlMode,
    ControlOutput,
    ImpedanceController,
    ImpedanceFilter,
    ImpedanceParams,
    InversePlant,
    PositionLoop,
    PositionLoopParams,
    deadband_compensation_v,
)
from hilcan.errors import ConfigError

DT_S = 1.0 / 300.0  # §5: f_s = 300 Hz

# Published values (§5.2, §5.3), used as inputs or as oracles below.
M_D_PAPER_KG = 388.9
B_D_PAPER_N_S_PER_M = 1.61e4
K_D_N_PER_M = 1.0e5
K_E_N_PER_M = 2.5e5  # eq 37
B_E_N_S_PER_M = 300.0  # eq 37
A_PLANT_PER_S = 4.55  # eq 35


def half_unit(decimals: int) -> float:
    """Half a unit in the last of ``decimals`` published decimals: the paper's rounding."""
    return 0.5 * 10.0 ** (-decimals)


# --------------------------------------------------------------------------- design (§5.3)


class TestDesign:
    def test_eq41_poles_and_gain_from_published_parameters(self) -> None:
        poles = impedance_filter_poles(M_D_PAPER_KG, B_D_PAPER_N_S_PER_M, K_D_N_PER_M)
        assert np.all(np.abs(poles.imag) == 0.0)
        # eq 41: H(s) = 0.0026 / ((s + 33.79)(s + 7.61))
        assert poles.real[0] == pytest.approx(-33.79, abs=half_unit(2))
        assert poles.real[1] == pytest.approx(-7.61, abs=half_unit(2))
        assert impedance_filter_gain(M_D_PAPER_KG) == pytest.approx(0.0026, abs=half_unit(4))

    def test_eq40_design_reproduces_published_parameters(self) -> None:
        m_d, b_d = impedance_parameters(30.0, 0.7, K_D_N_PER_M, K_E_N_PER_M, B_E_N_S_PER_M)
        assert m_d == pytest.approx(388.9, abs=half_unit(1))
        # The paper prints 1.61e4; eq 40 gives 42 * 388.89 - 300 = 1.603e4 (0.42 % lower),
        # which is more than the printed rounding. 0.5 % covers it; see the report.
        assert b_d == pytest.approx(1.61e4, rel=5e-3)

    def test_eq11_round_trip_of_the_design(self) -> None:
        m_d, b_d = impedance_parameters(30.0, 0.7, K_D_N_PER_M, K_E_N_PER_M, B_E_N_S_PER_M)
        omega_n, zeta = closed_loop_eq11(m_d, b_d, K_D_N_PER_M, K_E_N_PER_M, B_E_N_S_PER_M)
        assert omega_n == pytest.approx(30.0, rel=1e-12)
        assert zeta == pytest.approx(0.7, rel=1e-12)

    def test_eq11_with_published_parameters(self) -> None:
        omega_n, zeta = closed_loop_eq11(
            M_D_PAPER_KG, B_D_PAPER_N_S_PER_M, K_D_N_PER_M, K_E_N_PER_M, B_E_N_S_PER_M
        )
        assert omega_n == pytest.approx(30.0, abs=half_unit(0))
        assert zeta == pytest.approx(0.7, abs=half_unit(1))
        assert zeta == pytest.approx(0.7, rel=5e-3)  # the rounded B_D shifts ζ by 0.4 %

    def test_eq11_characteristic_roots_have_the_design_frequency(self) -> None:
        # Independent of closed_loop_eq11: roots of eq 11 by numpy.
        m_d, b_d = impedance_parameters(30.0, 0.7, K_D_N_PER_M, K_E_N_PER_M, B_E_N_S_PER_M)
        roots = np.roots([m_d, B_E_N_S_PER_M + b_d, K_E_N_PER_M + K_D_N_PER_M])
        assert np.abs(roots) == pytest.approx([30.0, 30.0], rel=1e-9)
        assert -roots.real / np.abs(roots) == pytest.approx([0.7, 0.7], rel=1e-9)

    def test_settling_times_of_section_5_3(self) -> None:
        assert settling_time_s(0.7 * 30.0) == pytest.approx(0.24, abs=half_unit(2))
        slowest = -impedance_filter_poles(M_D_PAPER_KG, B_D_PAPER_N_S_PER_M, K_D_N_PER_M)[1].real
        assert settling_time_s(slowest) == pytest.approx(0.66, abs=half_unit(2))

    def test_eq12_ratio_matches_section_5_4(self) -> None:
        # §5.4: with K_e = δf/δl = 1146.1 / 0.0074, eq 12 gives 0.392.
        k_e = 1146.1 / 0.0074
        assert k_e == pytest.approx(1.55e5, abs=half_unit(2) * 1e5)
        assert steady_state_ratio(k_e, K_D_N_PER_M) == pytest.approx(0.392, abs=half_unit(3))

    def test_eq12_limits(self) -> None:
        assert steady_state_ratio(0.0, K_D_N_PER_M) == 1.0
        assert steady_state_ratio(1e12, K_D_N_PER_M) < 1e-6

    @pytest.mark.parametrize(
        ("omega_n", "zeta", "k_e"),
        [(0.0, 0.7, 2.5e5), (30.0, -0.1, 2.5e5), (30.0, 0.7, math.nan), (30.0, 0.01, 2.5e5)],
    )
    def test_unreachable_or_invalid_design_is_a_config_error(
        self, omega_n: float, zeta: float, k_e: float
    ) -> None:
        # (30, 0.01): 2ζω_n M_D = 233 N·s/m < B_e, so B_D would be negative.
        with pytest.raises(ConfigError):
            impedance_parameters(omega_n, zeta, K_D_N_PER_M, k_e, B_E_N_S_PER_M)


# --------------------------------------------------------------------------- position loop (§5.1)


class TestPositionLoop:
    def test_defaults_are_the_papers(self) -> None:
        p = PositionLoopParams()
        assert (p.kp_v_per_m, p.kv_v_s_per_m) == (100.0, 15.0)
        assert (p.us_extend_v, p.us_retract_v, p.u_limit_v) == (1.0, -1.3, 5.0)
        assert 1.0 / p.dt_s == pytest.approx(300.0)

    def test_zero_error_gives_exactly_the_positive_deadband_term(self) -> None:
        loop = PositionLoop()
        assert loop.update(0.123, 0.123) == 1.0
        assert loop.update(0.123, 0.123) == 1.0

    def test_deadband_term_sign(self) -> None:
        p = PositionLoopParams()
        assert deadband_compensation_v(0.0, p) == 1.0
        assert deadband_compensation_v(1e-9, p) == 1.0
        assert deadband_compensation_v(-1e-9, p) == -1.3

    def test_first_sample_has_no_derivative_then_backward_difference(self) -> None:
        loop = PositionLoop()
        # Δl = +1e-4 m: u = 100 * 1e-4 + 1.0
        assert loop.update(1e-4, 0.0) == pytest.approx(1.01, abs=1e-12)
        # Δl = +2e-4 m, dΔl/dt = 1e-4 / (1/300) = 0.03 m/s: u = 0.02 + 15 * 0.03 + 1.0
        assert loop.update(2e-4, 0.0) == pytest.approx(1.47, abs=1e-12)
        loop.reset()
        assert loop.update(2e-4, 0.0) == pytest.approx(1.02, abs=1e-12)

    def test_negative_error_uses_retract_compensation(self) -> None:
        loop = PositionLoop()
        # Δl = −1e-3 m: u = −0.1 − 1.3
        assert loop.update(0.0, 1e-3) == pytest.approx(-1.4, abs=1e-12)

    def test_saturates_at_plus_minus_5_volts(self) -> None:
        assert PositionLoop().update(1.0, 0.0) == 5.0
        assert PositionLoop().update(0.0, 1.0) == -5.0
        loop = PositionLoop()
        loop.update(0.0, 0.0)
        assert loop.update(0.0, 0.01) == -5.0  # derivative kick alone: −15 * 3 m/s

    def test_non_finite_input_gives_neutral_and_restarts_derivative(self) -> None:
        loop = PositionLoop()
        loop.update(0.0, 0.0)
        assert loop.update(math.nan, 0.0) == 0.0
        assert loop.update(1e-4, 0.0) == pytest.approx(1.01, abs=1e-12)

    @given(
        st.floats(-10.0, 10.0, allow_nan=False),
        st.floats(-10.0, 10.0, allow_nan=False),
        st.floats(-10.0, 10.0, allow_nan=False),
    )
    def test_output_always_within_limits(self, l_d1: float, l_d2: float, l_m: float) -> None:
        loop = PositionLoop()
        for l_d in (l_d1, l_d2):
            assert -5.0 <= loop.update(l_d, l_m) <= 5.0

    def test_invalid_parameters_are_config_errors(self) -> None:
        with pytest.raises(ConfigError):
            PositionLoopParams(dt_s=0.0)
        with pytest.raises(ConfigError):
            PositionLoopParams(u_limit_v=math.inf)


# --------------------------------------------------------------------------- filters (eq 36, 39)


def step_error_of_filter(fs_hz: float, force_n: float = 1000.0, duration_s: float = 3.0) -> float:
    """Largest gap between the discrete and continuous step responses of H(s), in m."""
    dt_s = 1.0 / fs_hz
    n = round(duration_s * fs_hz)
    h = ImpedanceFilter(M_D_PAPER_KG, B_D_PAPER_N_S_PER_M, K_D_N_PER_M, dt_s)
    # Sample 0 is the state before the step; update k gives the output at t = k * dt.
    discrete = np.array([0.0] + [h.update(force_n) for _ in range(n)])
    t_s = np.arange(n + 1) * dt_s
    system = ([1.0], [M_D_PAPER_KG, B_D_PAPER_N_S_PER_M, K_D_N_PER_M])  # eq 39
    _, continuous, _ = scipy.signal.lsim(system, np.full(n + 1, force_n), t_s)
    return float(np.max(np.abs(discrete - continuous)))


class TestImpedanceFilter:
    def test_step_response_matches_continuous_within_1_percent_at_300_hz(self) -> None:
        force_n = 1000.0
        final_m = force_n / K_D_N_PER_M
        # Backward Euler at 300 Hz: observed 0.54 % of f/K_D; tolerance 1 %.
        assert step_error_of_filter(300.0, force_n) < 0.01 * final_m

    def test_discretization_error_is_first_order(self) -> None:
        ratio = step_error_of_filter(300.0) / step_error_of_filter(600.0)
        assert ratio == pytest.approx(2.0, rel=0.05)

    def test_steady_state_is_force_over_k_d(self) -> None:
        h = ImpedanceFilter(M_D_PAPER_KG, B_D_PAPER_N_S_PER_M, K_D_N_PER_M, DT_S)
        for _ in range(round(10.0 / DT_S)):  # 10 s ≫ the 0.66 s settling time of eq 41
            y_m = h.update(-2500.0)
        assert y_m == pytest.approx(-2500.0 / K_D_N_PER_M, rel=1e-9)

    def test_discrete_poles_are_backward_euler_images_of_eq41(self) -> None:
        h = ImpedanceFilter(M_D_PAPER_KG, B_D_PAPER_N_S_PER_M, K_D_N_PER_M, DT_S)
        continuous = impedance_filter_poles(M_D_PAPER_KG, B_D_PAPER_N_S_PER_M, K_D_N_PER_M)
        expected = np.sort(1.0 / (1.0 - continuous.real * DT_S))
        assert np.sort(h.discrete_poles.real) == pytest.approx(expected, rel=1e-12)
        assert np.all(np.abs(h.discrete_poles) < 1.0)

    def test_stays_stable_where_forward_euler_would_diverge(self) -> None:
        m_d_kg = 10.0  # fast pole near −B_D/M_D = −1610 rad/s, beyond 2/dt = 600 rad/s
        poles = impedance_filter_poles(m_d_kg, B_D_PAPER_N_S_PER_M, K_D_N_PER_M)
        assert np.max(np.abs(1.0 + poles * DT_S)) > 1.0  # forward Euler would be unstable
        h = ImpedanceFilter(m_d_kg, B_D_PAPER_N_S_PER_M, K_D_N_PER_M, DT_S)
        outputs = np.array([h.update(1000.0) for _ in range(round(10.0 / DT_S))])
        assert np.all(np.isfinite(outputs))
        assert np.max(np.abs(outputs)) <= 1.0001 * 1000.0 / K_D_N_PER_M
        assert outputs[-1] == pytest.approx(1000.0 / K_D_N_PER_M, rel=1e-9)

    def test_reset_to_a_force_starts_at_its_steady_state(self) -> None:
        h = ImpedanceFilter(M_D_PAPER_KG, B_D_PAPER_N_S_PER_M, K_D_N_PER_M, DT_S)
        h.reset(force_n=3000.0)
        assert h.update(3000.0) == pytest.approx(3000.0 / K_D_N_PER_M, rel=1e-12)

    def test_invalid_parameters_are_config_errors(self) -> None:
        with pytest.raises(ConfigError) as err:
            ImpedanceFilter(0.0, -1.0, 1e5, DT_S)
        assert len(err.value.problems) == 2


class TestInversePlant:
    def test_ramp_is_offset_by_tau_times_slope(self) -> None:
        slope_m_per_s = 0.05
        inv = InversePlant(0.22, DT_S)
        outputs = [inv.update(0.1 + slope_m_per_s * k * DT_S) for k in range(100)]
        inputs = [0.1 + slope_m_per_s * k * DT_S for k in range(100)]
        assert outputs[0] == inputs[0]  # first sample: derivative 0
        offsets = np.array(outputs[1:]) - np.array(inputs[1:])
        assert offsets == pytest.approx(np.full(99, 0.22 * slope_m_per_s), rel=1e-9)

    def test_constant_passes_unchanged(self) -> None:
        inv = InversePlant(0.22, DT_S)
        assert [inv.update(0.3) for _ in range(5)] == [0.3] * 5

    def test_cancels_the_identified_plant_at_low_frequency(self) -> None:
        # Q = P P̂⁻¹ with P = 4.55/(s + 4.55) (eq 35) and τ = 0.22 s (eq 36): |Q(jω)| ≈ 1.
        omega = np.logspace(-1, 1.5, 20)
        q = A_PLANT_PER_S / (1j * omega + A_PLANT_PER_S) * (1.0 + 0.22j * omega)
        assert np.abs(q) == pytest.approx(np.ones_like(omega), rel=0.01)


# --------------------------------------------------------------------------- controller (eq 38)


class TestImpedanceController:
    def test_position_mode_tracks_l0(self) -> None:
        ctl = ImpedanceController(mode=ControlMode.POSITION)
        rng = np.random.default_rng(1)
        for l0_m, force_n in zip(rng.uniform(0, 0.5, 50), rng.uniform(-5e3, 5e3, 50), strict=True):
            out = ctl.update(float(l0_m), 0.2, float(force_n))
            assert out.l_d_m == l0_m
            assert out.mode is ControlMode.POSITION
            assert out.ok

    def test_position_mode_does_not_need_a_force(self) -> None:
        ctl = ImpedanceController(mode=ControlMode.POSITION)
        out = ctl.update(0.1, 0.1, math.nan)
        assert out.ok
        assert out.u_v == 1.0
        assert math.isnan(out.hf_m)

    def test_constant_force_settles_to_l0_minus_f_over_k_d(self) -> None:
        ctl = ImpedanceController()
        l0_m, force_n = 0.25, 4000.0
        for _ in range(round(10.0 / ctl.dt_s)):
            out = ctl.update(l0_m, 0.2, force_n)
        assert out.hf_m == pytest.approx(force_n / K_D_N_PER_M, rel=1e-9)
        assert out.l_d_m == pytest.approx(l0_m - force_n / K_D_N_PER_M, rel=1e-9)
        assert out.mode is ControlMode.IMPEDANCE

    def test_no_force_gives_l_d_equal_l0_after_first_sample(self) -> None:
        ctl = ImpedanceController()
        assert ctl.update(0.25, 0.25, 0.0).l_d_m == 0.25
        assert ctl.update(0.25, 0.25, 0.0).u_v == 1.0

    def test_mode_switch_is_bumpless(self) -> None:
        ctl = ImpedanceController(mode=ControlMode.POSITION)
        for _ in range(round(5.0 / ctl.dt_s)):
            ctl.update(0.25, 0.2, 1000.0)
        ctl.mode = ControlMode.IMPEDANCE
        out = ctl.update(0.25, 0.2, 1000.0)
        assert out.l_d_m == pytest.approx(0.25 - 1000.0 / K_D_N_PER_M, rel=1e-9)

    @pytest.mark.parametrize(
        ("l0_m", "l_m", "force_n"),
        [(math.nan, 0.1, 0.0), (0.1, math.inf, 0.0), (0.1, 0.1, math.nan)],
    )
    def test_faulty_input_gives_neutral_without_raising(
        self, l0_m: float, l_m: float, force_n: float
    ) -> None:
        ctl = ImpedanceController()
        ctl.update(0.1, 0.1, 0.0)
        out = ctl.update(l0_m, l_m, force_n)
        assert out.u_v == 0.0
        assert out.mode is ControlMode.NEUTRAL
        assert not out.ok
        # The next good cycle restarts the derivatives instead of differencing across the gap.
        assert ctl.update(0.1, 0.1, 0.0).u_v == 1.0

    def test_neutral_mode_and_neutral_output(self) -> None:
        ctl = ImpedanceController(mode=ControlMode.NEUTRAL)
        out = ctl.update(0.3, 0.1, 0.0)
        assert (out.u_v, out.mode) == (0.0, ControlMode.NEUTRAL)
        assert ImpedanceController.neutral().u_v == 0.0
        assert ControlOutput.neutral().mode is ControlMode.NEUTRAL

    def test_reset_in_contact_avoids_a_jump(self) -> None:
        ctl = ImpedanceController()
        ctl.reset(force_n=2000.0)
        out = ctl.update(0.3, 0.28, 2000.0)
        assert out.l_d_m == pytest.approx(0.3 - 2000.0 / K_D_N_PER_M, rel=1e-12)

    def test_mismatched_periods_are_a_config_error(self) -> None:
        with pytest.raises(ConfigError):
            ImpedanceController(ImpedanceParams(dt_s=1e-3), PositionLoopParams())


# --------------------------------------------------------------------------- closed loop (§5.4)


def simulate_pulse_in_contact(
    k_e_n_per_m: float, b_e_n_s_per_m: float = B_E_N_S_PER_M
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run the impedance controller against the ideal plant of eq 35 and a rope-like environment.

    The plant is the identified position loop ``l = P l_d``, ``P = a/(s + a)``
    (eq 35), discretized exactly for a zero-order hold on ``l_d``. The
    environment (a rope at ``l_e = 0``) pulls back with
    ``f = K_e (l - l_e) + B_e dl/dt`` while ``l > l_e`` (eq 8, ``M_e = M_R = 0``).
    ``l₀`` is a pulse 0.02 → 0.04 → 0.02 m (δl₀ = 0.02 m as in eq 42) with
    0.2 s linear edges, so that the derivative in ``P̂⁻¹`` (eq 36) does not
    kick ``l`` out of contact: an ideal step would add ``τ δl₀/dt`` = 1.3 m to
    ``l_d`` for one sample.

    Returns
    -------
    t_s, l0_m, l_m, hf_m : numpy.ndarray
        Time, nominal and actual extension, filtered force, one row per tick.
    """
    ctl = ImpedanceController()
    dt_s = ctl.dt_s
    phi = math.exp(-A_PLANT_PER_S * dt_s)  # eq 35, ZOH
    l_e_m = 0.0
    n = round(9.0 / dt_s)
    t_s = np.arange(n) * dt_s  # time is an integer tick
    edge_s = 0.2
    rise = np.clip((t_s - 3.0) / edge_s, 0.0, 1.0)
    fall = np.clip((t_s - 6.0) / edge_s, 0.0, 1.0)
    l0_m = 0.02 + 0.02 * (rise - fall)
    l_m = np.zeros(n)
    hf_m = np.zeros(n)
    l_now_m, l_d_prev_m = 0.0, 0.0
    for k in range(n):
        l_rate_m_per_s = A_PLANT_PER_S * (l_d_prev_m - l_now_m)
        in_contact = l_now_m > l_e_m
        force_n = (
            k_e_n_per_m * (l_now_m - l_e_m) + b_e_n_s_per_m * l_rate_m_per_s if in_contact else 0.0
        )
        out = ctl.update(float(l0_m[k]), l_now_m, force_n)  # read → update
        assert out.ok
        l_m[k], hf_m[k] = l_now_m, out.hf_m
        l_now_m = phi * l_now_m + (1.0 - phi) * out.l_d_m  # write → plant step
        l_d_prev_m = out.l_d_m
    return t_s, l0_m, l_m, hf_m


@pytest.mark.parametrize("k_e_n_per_m", [K_E_N_PER_M, 1146.1 / 0.0074])
def test_closed_loop_pulse_steady_state_ratio_matches_eq12(k_e_n_per_m: float) -> None:
    t_s, l0_m, l_m, hf_m = simulate_pulse_in_contact(k_e_n_per_m)

    def settled(t_end_s: float) -> int:
        return int(np.searchsorted(t_s, t_end_s)) - 1  # last tick before an edge of the pulse

    before, high, after = settled(3.0), settled(6.0), len(t_s) - 1
    assert np.all(l_m[1:] > 0.0)  # stayed in contact
    expected = steady_state_ratio(k_e_n_per_m, K_D_N_PER_M)
    for i, j in ((before, high), (high, after)):
        ratio = (l_m[j] - l_m[i]) / (l0_m[j] - l0_m[i])
        assert ratio == pytest.approx(expected, rel=0.03)
    # Fig. 7: in steady contact the position modification equals the filtered force.
    assert l0_m[high] - l_m[high] == pytest.approx(hf_m[high], rel=1e-3)


def test_closed_loop_with_papers_pulse_reads_0_392() -> None:
    # §5.4 reads δl/δl₀ = 0.392 from eq 12 with K_e = 1.55e5 N/m; the simulation must agree.
    t_s, l0_m, l_m, _ = simulate_pulse_in_contact(1.55e5)
    i, j = int(np.searchsorted(t_s, 3.0)) - 1, int(np.searchsorted(t_s, 6.0)) - 1
    assert (l_m[j] - l_m[i]) / (l0_m[j] - l0_m[i]) == pytest.approx(0.392, abs=half_unit(3))
