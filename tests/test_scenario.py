"""Scenario files (can_bridge.scenario) and nominal trajectories (controller.trajectory)."""

from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path

import numpy as np
import pytest

from controller.laws import ControlMode, ImpedanceParams, PositionLoopParams
from controller.trajectory import (
    ConstantSpec,
    NoiseSpec,
    PulseSpec,
    RampSpec,
    SineSpec,
    make_trajectory,
)
from hilcan.errors import ConfigError
from hilcan.scenario import (
    DEFAULT_SCENARIO,
    SCENARIO_DIR,
    RunMode,
    Scenario,
    list_scenarios,
    load_scenario,
)
from plant_fmu import load_plant

DT_S = 1.0 / 300.0
SHIPPED = (
    "environment_id",
    "faults_command_loss",
    "position_noise",
    "pulsed",
    "pulsed_stiffening",
    "sinusoid_contact",
)
#: The two-link arm's scenarios (checked in tests/test_arm_control.py).
SHIPPED_ARM = ("arm_circle", "arm_s5_corner")
#: The payload arm's scenarios (checked in tests/test_payload_control.py).
SHIPPED_PAYLOAD = (
    "payload_impulse",
    "payload_impulse_classic",  # on the classic CAN fallback (tests/test_payload_classic.py)
    "payload_impulse_conventional",
    "payload_impulse_inner_outer",
    "payload_static_hold",
)
#: The backhoe's scenarios (checked in tests/test_backhoe_control.py).
SHIPPED_BACKHOE = ("backhoe_dig", "backhoe_pulsed")

VALID = """\
name = "t"
[run]
duration_s = 2.0
[controller]
mode = "position"
[trajectory]
kind = "constant"
value_m = 0.3
"""


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def problems_of(path: Path) -> list[str]:
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    return info.value.problems


def one_problem(path: Path, line: int, label: str) -> str:
    """The only problem at ``path:line`` with ``label`` (``[section] key``)."""
    found = [p for p in problems_of(path) if p.startswith(f"{path}:{line}: {label}:")]
    assert len(found) == 1, problems_of(path)
    return found[0]


# --------------------------------------------------------------------------- shipped


def test_the_shipped_scenarios_are_listed() -> None:
    assert tuple(list_scenarios()) == tuple(
        sorted(SHIPPED + SHIPPED_ARM + SHIPPED_PAYLOAD + SHIPPED_BACKHOE)
    )
    assert DEFAULT_SCENARIO in list_scenarios()


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_scenario_loads_and_stays_in_the_stroke(name: str) -> None:
    scenario = load_scenario(name)
    assert isinstance(scenario, Scenario)
    assert scenario.name == name
    assert scenario.path == SCENARIO_DIR / f"{name}.toml"
    assert scenario.source_text == scenario.path.read_text()
    assert scenario.source_text.startswith("# Reproduces Fig")
    assert scenario.dt_s == pytest.approx(1.0 / 300.0)
    assert scenario.n_ticks == round(scenario.run.duration_s * 300.0)
    l0 = scenario.make_trajectory().values_m(np.arange(scenario.n_ticks + 1))
    stroke_m = next(v.start for v in load_plant("stick_cylinder").variables if v.name == "stroke_m")
    assert l0.min() > 0.0
    assert l0.max() < stroke_m
    json.dumps(scenario.to_dict())
    assert all(isinstance(v, str) for v in scenario.to_metadata().values())


def test_shipped_scenarios_match_the_figures() -> None:
    noise = load_scenario("position_noise")
    assert noise.controller.mode is ControlMode.POSITION
    assert noise.plant_parameters["rope_enabled"] is False
    assert noise.run.duration_s == 40.0
    assert isinstance(noise.trajectory, NoiseSpec)
    assert (noise.trajectory.cutoff_hz, noise.trajectory.std_m) == (0.5, 0.025)

    env = load_scenario("environment_id")
    l0 = env.make_trajectory().values_m(np.arange(env.n_ticks + 1))
    assert env.controller.mode is ControlMode.POSITION
    assert np.mean(l0 > 0.45) > 0.9  # in the rope most of the time

    sine = load_scenario("sinusoid_contact")
    l0 = sine.make_trajectory().values_m(np.arange(sine.n_ticks + 1))
    assert sine.controller.mode is ControlMode.IMPEDANCE
    assert np.mean(l0 > 0.45) == pytest.approx(0.5, abs=0.05)  # about half in contact

    pulsed = load_scenario("pulsed")
    assert pulsed.controller.mode is ControlMode.IMPEDANCE
    assert isinstance(pulsed.trajectory, PulseSpec)
    assert pulsed.trajectory.amplitude_m == 0.02  # dl0 of eq 42
    assert pulsed.trajectory.base_m > pulsed.plant_parameters["rope_contact_m"]


def test_the_default_scenario_and_defaults() -> None:
    scenario = load_scenario()
    assert scenario.name == DEFAULT_SCENARIO == "pulsed"
    assert scenario.run.mode is RunMode.LOCKSTEP
    assert scenario.faults.kill_controller_at_s is None
    assert scenario.bridge.command_timeout_s == 0.05
    # the paper's parameters, at the scenario's tick period
    assert scenario.controller.impedance == ImpedanceParams(dt_s=scenario.dt_s)
    assert scenario.controller.position == PositionLoopParams(dt_s=scenario.dt_s)


def test_a_minimal_file_gets_defaults_and_the_file_stem(tmp_path: Path) -> None:
    path = write(tmp_path, '[trajectory]\nkind = "constant"\nvalue_m = 0.3\n', "mine.toml")
    scenario = load_scenario(str(path))
    assert scenario.name == "mine"
    assert scenario.run.plant == "stick_cylinder"
    assert scenario.run.rate_hz == 300.0
    assert scenario.controller.mode is ControlMode.IMPEDANCE
    assert dict(scenario.plant_parameters) == {}


def test_values_are_read(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        VALID
        + "[plant]\nrope_model = 1\nrope_contact_m = 0.4\n"
        + "[faults]\nkill_controller_at_s = 1\n[bridge]\ncommand_timeout_s = 0.1\n",
    )
    scenario = load_scenario(path)
    assert scenario.plant_parameters == {"rope_model": 1, "rope_contact_m": 0.4}
    assert scenario.faults.kill_controller_at_s == 1.0
    assert isinstance(scenario.faults.kill_controller_at_s, float)
    assert scenario.bridge.command_timeout_s == 0.1
    assert scenario.trajectory == ConstantSpec(value_m=0.3)


# --------------------------------------------------------------------------- malformed


def test_an_unknown_name_is_a_config_error() -> None:
    with pytest.raises(
        ConfigError,
        match="shipped scenarios: arm_circle, arm_s5_corner, backhoe_dig, backhoe_pulsed, env",
    ):
        load_scenario("no_such_scenario")


def test_a_missing_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_scenario(tmp_path / "absent.toml")


def test_a_syntax_error_gives_file_line_and_column(tmp_path: Path) -> None:
    path = write(tmp_path, '[run]\nduration_s = 2.0\nmode = "lockstep\n')
    (problem,) = problems_of(path)
    assert problem.startswith(f"{path}:3: TOML syntax error:")
    assert "column" in problem
    assert isinstance(ConfigError("x"), ValueError)


def test_an_unknown_key_names_file_line_and_key(tmp_path: Path) -> None:
    path = write(tmp_path, VALID.replace("duration_s = 2.0", "duraton_s = 2.0"))
    problem = one_problem(path, 3, "[run] duraton_s")
    assert "unknown key" in problem
    assert "did you mean 'duration_s'" in problem


def test_an_unknown_section_is_reported(tmp_path: Path) -> None:
    path = write(tmp_path, VALID + "[trajectroy]\nkind = 'sine'\n")
    assert "unknown section" in one_problem(path, 9, "[trajectroy]")


def test_a_wrong_type_names_file_line_and_key(tmp_path: Path) -> None:
    path = write(tmp_path, VALID.replace("duration_s = 2.0", 'duration_s = "2 s"'))
    assert "must be a number, got a string" in one_problem(path, 3, "[run] duration_s")
    path = write(tmp_path, VALID.replace("duration_s = 2.0", "duration_s = true"))
    assert "got a boolean" in one_problem(path, 3, "[run] duration_s")


def test_an_unknown_fmu_parameter_names_file_line_and_key(tmp_path: Path) -> None:
    path = write(tmp_path, VALID + "[plant]\nrope_contact = 0.45\n")
    problem = one_problem(path, 10, "[plant] rope_contact")
    assert "unknown FMU parameter" in problem
    assert "rope_contact_m" in problem


def test_an_fmu_variable_that_is_not_a_parameter_is_reported(tmp_path: Path) -> None:
    path = write(tmp_path, VALID + "[plant]\nu_V = 1.0\n")
    assert "is an input" in one_problem(path, 10, "[plant] u_V")


def test_fmu_parameter_types_follow_plant_toml(tmp_path: Path) -> None:
    path = write(
        tmp_path,
        VALID + "[plant]\nrope_enabled = 1\nrope_model = 0.5\nstroke_m = 1\n",
    )
    problems = problems_of(path)
    assert len(problems) == 2, problems  # stroke_m = 1 (an integer) is a fine Real
    assert "must be a boolean" in one_problem(path, 10, "[plant] rope_enabled")
    assert "must be an integer" in one_problem(path, 11, "[plant] rope_model")


def test_out_of_range_values_name_file_line_and_key(tmp_path: Path) -> None:
    path = write(tmp_path, VALID + "[plant]\nrope_contact_m = 20.0\nrope_model = 2\n")
    assert "above the maximum 10.0" in one_problem(path, 10, "[plant] rope_contact_m")
    assert "above the maximum" in one_problem(path, 11, "[plant] rope_model")
    path = write(tmp_path, VALID.replace("duration_s = 2.0", "duration_s = -1.0"))
    assert "must be > 0" in one_problem(path, 3, "[run] duration_s")
    path = write(tmp_path, VALID.replace("duration_s = 2.0", "duration_s = nan"))
    assert "must be finite" in one_problem(path, 3, "[run] duration_s")


def test_every_problem_of_a_file_is_reported_at_once(tmp_path: Path) -> None:
    text = """\
        name = 3
        colour = "red"
        [run]
        plant = "boom_cylinder"
        rate_hz = 300.0
        duration_s = 1.00001
        mode = "fast"

        [controller]
        mode = "impedence"
        k_d_n_per_m = -1.0
        us_retract_v = 1.3

        [trajectory]
        kind = "pulse"
        base_m = 0.47
        period_s = 4.0
        duty = 1.5
        frequency_hz = 0.2

        [faults]
        kill_controller_at_s = "soon"

        [bridge]
        command_timeout_s = 0.001
        """
    path = write(tmp_path, text)
    problems = problems_of(path)
    expected = [
        (1, "name", "must be a string"),
        (2, "colour", "unknown section or key"),
        (4, "[run] plant", "unknown plant 'boom_cylinder'"),
        (6, "[run] duration_s", "whole number of ticks"),
        (7, "[run] mode", "must be one of lockstep, realtime"),
        (10, "[controller] mode", "must be one of position, impedance"),
        (11, "[controller] k_d_n_per_m", "must be > 0"),
        (12, "[controller] us_retract_v", "must be <= 0"),
        (14, "[trajectory] amplitude_m", "missing for kind 'pulse'"),
        (19, "[trajectory] frequency_hz", "unknown key for kind 'pulse'"),
        (22, "[faults] kill_controller_at_s", "must be a number"),
        (25, "[bridge] command_timeout_s", "not longer than one tick"),
    ]
    for line, label, what in expected:
        assert what in one_problem(path, line, label)
    assert len(problems) == len(expected), problems
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    assert str(info.value).startswith(f"{path}: {len(expected)} problems")


def test_trajectory_spec_problems_are_reported_with_their_lines(tmp_path: Path) -> None:
    text = """\
        [trajectory]
        kind = "pulse"
        base_m = 0.47
        amplitude_m = 0.02
        period_s = 1.0
        rise_s = 0.8
        start_s = -1.0
        """
    path = write(tmp_path, text)
    assert "does not fit" in one_problem(path, 6, "[trajectory] rise_s")
    assert "must be >= 0" in one_problem(path, 7, "[trajectory] start_s")
    assert len(problems_of(path)) == 2


def test_trajectory_kind_problems(tmp_path: Path) -> None:
    path = write(tmp_path, "[run]\nduration_s = 1.0\n")
    assert "needs a nominal trajectory" in one_problem(path, 1, "[trajectory]")
    path = write(tmp_path, "[trajectory]\nkind = 'square'\n")
    assert "must be one of constant, pulse, sine, noise, ramp" in one_problem(
        path, 2, "[trajectory] kind"
    )
    path = write(tmp_path, "[trajectory]\nkind = 'noise'\noffset_m = 0.3\nstd_m = 0.01\n")
    path.write_text(path.read_text() + "cutoff_hz = 200.0\nseed = 1.5\n")
    assert "Nyquist" not in " ".join(problems_of(path))  # seed is wrong: not checked further
    assert "must be an integer" in one_problem(path, 6, "[trajectory] seed")
    path.write_text(path.read_text().replace("seed = 1.5", "seed = 1"))
    assert "Nyquist" in one_problem(path, 5, "[trajectory] cutoff_hz")


def test_dotted_keys_and_multiline_strings_keep_their_lines(tmp_path: Path) -> None:
    text = '''\
        description = """
        [run]
        rate_hz = "not a key"
        """
        run.rate_hz = -3.0
        [trajectory]
        kind = "constant"
        value_m = 0.3
        '''
    path = write(tmp_path, text)
    assert "must be > 0" in one_problem(path, 5, "[run] rate_hz")


def test_a_kill_time_after_the_run_is_reported(tmp_path: Path) -> None:
    path = write(tmp_path, VALID + "[faults]\nkill_controller_at_s = 2.0\n")
    assert "not before the end" in one_problem(path, 10, "[faults] kill_controller_at_s")


# --------------------------------------------------------------------------- trajectories


def all_kinds() -> list[tuple[object, int | None]]:
    return [
        (ConstantSpec(0.3), None),
        (PulseSpec(0.47, 0.02, 4.0, 0.5, 0.2, 1.5), None),
        (PulseSpec(0.47, 0.02, 4.0, 0.3, 0.0, 0.0), None),
        (SineSpec(0.45, 0.04, 0.2, 0.3), None),
        (NoiseSpec(0.3, 0.025, 0.5, 7), 3000),
        (RampSpec(0.2, 0.4, 2.0, 1.0), None),
    ]


@pytest.mark.parametrize(("spec", "n_ticks"), all_kinds())
def test_tick_by_tick_equals_vectorised(spec: object, n_ticks: int | None) -> None:
    trajectory = make_trajectory(spec, DT_S, n_ticks)  # type: ignore[arg-type]
    ticks = np.arange(-5, 3300)
    vectorised = trajectory.values_m(ticks)
    one_by_one = np.array([trajectory.value_m(int(k)) for k in ticks])
    if isinstance(spec, NoiseSpec):
        np.testing.assert_array_equal(one_by_one, vectorised)  # a table: bit for bit
    else:
        np.testing.assert_allclose(one_by_one, vectorised, rtol=0.0, atol=1e-15)
    assert isinstance(trajectory.value_m(10), float)
    assert trajectory.values_m(ticks.reshape(-1, 5)).shape == (ticks.size // 5, 5)


def test_pulse_levels_and_edges() -> None:
    spec = PulseSpec(base_m=0.47, amplitude_m=0.02, period_s=4.0, duty=0.5, rise_s=0.2, start_s=1.5)
    p = make_trajectory(spec, DT_S)

    def at(t_s: float) -> float:
        return p.value_m(round(t_s * 300.0))

    assert at(0.0) == at(1.5) == 0.47  # base before and at the first rising edge
    assert at(1.6) == pytest.approx(0.48, abs=1e-12)  # half-way up the edge
    assert at(1.7) == pytest.approx(0.49, abs=1e-12)  # top once the edge is over
    assert at(3.0) == pytest.approx(0.49, abs=1e-12)
    assert at(3.6) == pytest.approx(0.48, abs=1e-12)  # half-way down (falls at 1.5 + 2 s)
    assert at(3.7) == pytest.approx(0.47, abs=1e-12)
    assert at(5.0) == pytest.approx(0.47, abs=1e-12)
    assert at(6.5) == pytest.approx(0.49, abs=1e-12)  # periodic
    values = p.values_m(np.arange(0, 3601))
    assert values.min() == pytest.approx(0.47)
    assert values.max() == pytest.approx(0.49)
    # raised-cosine edges: the rate is continuous and peaks at pi/2 A/rise_s
    rate = np.diff(values) / DT_S
    assert np.abs(rate).max() == pytest.approx(math.pi / 2 * 0.02 / 0.2, rel=1e-3)
    assert np.abs(np.diff(rate)).max() * DT_S < 0.01  # no jump in rate anywhere


def test_pulse_without_ramps_steps() -> None:
    p = make_trajectory(PulseSpec(0.0, 1.0, period_s=1.0, duty=0.25, rise_s=0.0), 0.01)
    np.testing.assert_array_equal(p.values_m(np.arange(0, 101, 5)), [1.0] * 5 + [0.0] * 15 + [1.0])


def test_sine_values() -> None:
    s = make_trajectory(SineSpec(offset_m=0.45, amplitude_m=0.04, frequency_hz=0.2), DT_S)
    ticks = np.arange(0, 6001, 7)
    expected = 0.45 + 0.04 * np.sin(2 * np.pi * 0.2 * ticks / 300.0)
    np.testing.assert_allclose(s.values_m(ticks), expected, atol=1e-14)
    assert s.value_m(375) == pytest.approx(0.49)  # t = 1.25 s: a quarter period
    assert s.value_m(1125) == pytest.approx(0.41)  # t = 3.75 s


def test_ramp_values() -> None:
    r = make_trajectory(RampSpec(start_m=0.2, end_m=0.4, duration_s=2.0, start_s=1.0), 0.5)
    np.testing.assert_allclose(r.values_m(np.arange(8)), [0.2, 0.2, 0.2, 0.25, 0.3, 0.35, 0.4, 0.4])


def test_time_is_tick_times_dt_not_accumulated() -> None:
    s = make_trajectory(SineSpec(0.0, 1.0, 1.0 / 3.0), DT_S)
    tick = 10**9  # 3_333_333.33 s, 1_111_111.11 periods
    assert s.value_m(tick) == pytest.approx(math.sin(2 * math.pi / 3.0 * tick * DT_S), abs=1e-6)


def test_noise_is_deterministic_and_has_its_std() -> None:
    spec = NoiseSpec(offset_m=0.30, std_m=0.025, cutoff_hz=0.5, seed=1)
    ticks = np.arange(12001)
    a = make_trajectory(spec, DT_S, 12000).values_m(ticks)
    b = make_trajectory(spec, DT_S, 12000).values_m(ticks)
    c = make_trajectory(NoiseSpec(0.30, 0.025, 0.5, seed=2), DT_S, 12000).values_m(ticks)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert math.sqrt(np.mean((a - 0.30) ** 2)) == pytest.approx(0.025, rel=1e-12)
    assert np.std(a) == pytest.approx(0.025, rel=0.25)
    assert a[0] == pytest.approx(0.30, abs=1e-4)  # starts from rest at the offset


def test_noise_is_low_pass() -> None:
    n = 2**16
    v = make_trajectory(NoiseSpec(0.0, 1.0, cutoff_hz=5.0, seed=3), 0.01, n - 1)
    x = v.values_m(np.arange(n))
    power = np.abs(np.fft.rfft(x)) ** 2
    f_hz = np.fft.rfftfreq(n, 0.01)
    below = power[(f_hz > 0.5) & (f_hz < 2.0)].mean()
    at_10x = power[(f_hz > 40.0) & (f_hz < 49.0)].mean()
    assert at_10x < below * 1e-3  # 2nd order: -40 dB/decade, and more near Nyquist


def test_noise_holds_its_last_value_after_the_run() -> None:
    noise = make_trajectory(NoiseSpec(0.3, 0.01, 0.5, 4), DT_S, 600)
    assert noise.value_m(601) == noise.value_m(600) == noise.value_m(10**6)
    assert noise.value_m(-3) == noise.value_m(0)


def test_invalid_trajectories_raise_config_error() -> None:
    with pytest.raises(ConfigError, match="n_ticks"):
        make_trajectory(NoiseSpec(0.3, 0.01, 0.5), DT_S)
    with pytest.raises(ConfigError) as info:
        make_trajectory(PulseSpec(0.4, 0.02, period_s=-1.0, duty=2.0), 0.0)
    assert len(info.value.problems) == 3
    with pytest.raises(ConfigError, match="Nyquist"):
        make_trajectory(NoiseSpec(0.3, 0.01, 150.0), DT_S, 10)
    with pytest.raises(TypeError, match="integers"):
        make_trajectory(ConstantSpec(0.3), DT_S).values_m(np.array([0.5]))


@pytest.mark.parametrize(
    ("trajectory", "line", "key"),
    [
        ('kind = "pulse"\nbase_m = 0.47\namplitude_m = 5.0\nperiod_s = 4.0', 7, "amplitude_m"),
        ('kind = "constant"\nvalue_m = -0.1', 6, "value_m"),
        ('kind = "sine"\noffset_m = 1.2\namplitude_m = 0.01\nfrequency_hz = 0.5', 6, "offset_m"),
    ],
)
def test_a_trajectory_outside_the_measured_range_names_the_key_and_range(
    tmp_path: Path, trajectory: str, line: int, key: str
) -> None:
    text = '[run]\nplant = "stick_cylinder"\nduration_s = 3.0\n[trajectory]\n' + trajectory
    path = tmp_path / "s.toml"
    path.write_text(text)
    problem = one_problem(path, line, f"[trajectory] {key}")
    # the range is the DBC's: the extension the sensor ECU can report
    from can_bridge.protocol import load_protocol

    low, high, unit = (
        load_protocol("stick_cylinder").message("StickSensors").signal_range("Extension")
    )
    assert f"{low:g}..{high:g} {unit}" in problem
    assert "outside the range the machine measures" in problem


def test_a_trajectory_inside_the_range_is_accepted(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text(
        '[run]\nplant = "stick_cylinder"\nduration_s = 3.0\n[trajectory]\n'
        'kind = "pulse"\nbase_m = 0.47\namplitude_m = 0.02\nperiod_s = 4.0\n'
    )
    assert load_scenario(path).trajectory.amplitude_m == 0.02
