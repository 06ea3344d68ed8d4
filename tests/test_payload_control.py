"""The payload arm's control program (Aghili): the laws (8a)-(8b) and the conventional one
against the closed-loop algebra they come from, the refused configurations (10)-(12), κ of
(24), and the static-hold and impulse scenarios over CAN FD in lockstep."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from cosim_checks import run_lockstep

from can_bridge.trace import INTERNALS_TOPIC, TRUTH_TOPIC, TraceReader
from can_bridge.trace.plots import save_png
from controller.plants.payload_arm import (
    VELOCITY_NAMES,
    ArmModel,
    conventional_law,
    impedance_problems,
    inner_outer_law,
    kappa,
    payload_inertia,
    proposed_law,
    pulse_peaks,
    run_metrics,
    sampled_conventional,
    sampled_estimate,
    sampled_inner_outer,
    sampled_proposed,
    target_velocity,
)
from hilcan import launcher
from hilcan.cli import main
from hilcan.errors import ConfigError
from hilcan.figures import draw
from hilcan.scenario import load_scenario

URDF = Path(__file__).parent.parent / "plant_fmu" / "payload_arm" / "payload_arm.urdf"
M_P = payload_inertia(16.0, np.diag([0.33, 0.62, 0.71]))
M_D = 3.0 * M_P


def _spd(rng: np.random.Generator, n: int = 6) -> np.ndarray:
    a = rng.normal(size=(n, n))
    return a @ a.T + n * np.eye(n)


# ---- the laws against the algebra of section II -----------------------------------------


def _closed_loop(law: str, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """One instant: the arm (4) and payload (2) with the law's u, solved together for the
    acceleration (the law reads f_s, which depends on it)."""
    m_m, h_m, h_p = _spd(rng), rng.normal(size=6), rng.normal(size=6)
    f_ext, a_star = rng.normal(size=6) * 10, rng.normal(size=6)
    # u is affine in f_s: u = u0 + B f_s; with f_s = f_ext - M_p xdd - h_p (2) and
    # M_m xdd + h_m = u + f_s (4): (M_m + (1 + B) M_p) xdd = u0 + (1 + B)(f_ext - h_p) - h_m
    if law == "proposed":
        u0, gamma = proposed_law(m_m, h_m, M_P, h_p, M_D, a_star, np.zeros(6))
        b = -gamma
    else:
        u0 = conventional_law(m_m, h_m, M_D, a_star, np.zeros(6))
        b = -(np.eye(6) - m_m @ np.linalg.inv(M_D))
    one_b = np.eye(6) + b
    xdd = np.linalg.solve(m_m + one_b @ M_P, u0 + one_b @ (f_ext - h_p) - h_m)
    return xdd, a_star, f_ext, h_p


def test_proposed_law_establishes_the_target_impedance() -> None:
    """Theorem 1: with (8a)-(8b), M_d (xdd - a*) = f_ext, whatever M_m, h_m, h_p."""
    rng = np.random.default_rng(8)
    for _ in range(10):
        xdd, a_star, f_ext, _ = _closed_loop("proposed", rng)
        np.testing.assert_allclose(M_D @ (xdd - a_star), f_ext, rtol=1e-9, atol=1e-9)


def test_conventional_law_gives_apparent_inertia_m_d_plus_m_p() -> None:
    """(8) with M_p = 0: M_d (xdd - a*) + M_p xdd = f_ext - h_p (the weight a bias)."""
    rng = np.random.default_rng(9)
    for _ in range(10):
        xdd, a_star, f_ext, h_p = _closed_loop("conventional", rng)
        np.testing.assert_allclose(
            M_D @ (xdd - a_star) + M_P @ xdd, f_ext - h_p, rtol=1e-9, atol=1e-9
        )


def test_proposed_law_with_no_payload_is_the_conventional_one() -> None:
    rng = np.random.default_rng(10)
    m_m, h_m, a, f = _spd(rng), rng.normal(size=6), rng.normal(size=6), rng.normal(size=6)
    u, _ = proposed_law(m_m, h_m, np.zeros((6, 6)), np.zeros(6), M_D, a, f)
    np.testing.assert_allclose(u, conventional_law(m_m, h_m, M_D, a, f), rtol=1e-12)


def test_sampled_forms_have_the_closed_loops_of_the_laws() -> None:
    """With the estimate f_s + h_p + M_p xdd of (2) equal to f_ext (the payload's true
    acceleration), the sampled proposed law gives M_d (xdd - a*) = f_ext on the arm and payload
    (5a), the sampled conventional one (M_d + M_p) xdd = M_d a* + f_ext - bias."""
    rng = np.random.default_rng(11)
    for _ in range(5):
        m_m, h_m, h_p = _spd(rng), rng.normal(size=6), rng.normal(size=6)
        f_ext, a_star, xdd_prev = rng.normal(size=6) * 10, rng.normal(size=6), rng.normal(size=6)
        f_s = f_ext - M_P @ xdd_prev - h_p  # (2) at the last sample
        f_hat = sampled_estimate(f_s, h_p, M_P, xdd_prev)
        np.testing.assert_allclose(f_hat, f_ext, rtol=1e-12, atol=1e-12)
        m_t, h_t = m_m + M_P, h_m + h_p
        u = sampled_proposed(m_t, h_t, M_D, a_star, f_hat)
        xdd = np.linalg.solve(m_t, u + f_ext - h_t)  # (5a)
        np.testing.assert_allclose(M_D @ (xdd - a_star), f_ext, rtol=1e-9, atol=1e-9)
        bias = rng.normal(size=6)
        u = sampled_conventional(m_t, h_t, M_P, M_D, a_star, f_hat, bias)
        xdd = np.linalg.solve(m_t, u + f_ext - h_t)
        np.testing.assert_allclose(
            (M_D + M_P) @ xdd, M_D @ a_star + f_ext - bias, rtol=1e-9, atol=1e-9
        )


def test_inner_outer_loops_give_the_target_impedance_when_the_arm_follows_them() -> None:
    """(14)-(18): the estimate (16) is f_ext exactly when the payload's acceleration is the
    outer loop's ẍ* ((17): the error is -M_p (ẍ* - ẍ)); the inner loop (18) then makes ẍ*
    the arm's acceleration on (5a), and (13) holds: M_d ẍ + h_d = f_ext. The sampled form
    gives the same with f̂ = f_ext. A velocity or position error adds M_t G (ẋ* - ẋ, x* - x)
    to the acceleration, nothing else."""
    rng = np.random.default_rng(12)
    for _ in range(5):
        m_m, h_m, h_p, h_d = _spd(rng), rng.normal(size=6), rng.normal(size=6), rng.normal(size=6)
        f_ext = rng.normal(size=6) * 10
        m_t, h_t = m_m + M_P, h_m + h_p
        xdd_target = np.linalg.solve(M_D, f_ext - h_d)  # (13)
        f_s = f_ext - M_P @ xdd_target - h_p  # (2) with the payload at the target acceleration
        zero = np.zeros(6)
        u, xdd_star, f_star = inner_outer_law(m_t, h_t, M_P, h_p, M_D, h_d, f_s, zero, zero, 9, 3)
        np.testing.assert_allclose(xdd_star, xdd_target, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(f_star, f_ext, rtol=1e-9, atol=1e-9)  # (16), (17)
        xdd = np.linalg.solve(m_t, u + f_ext - h_t)  # (5a)
        np.testing.assert_allclose(M_D @ xdd + h_d, f_ext, rtol=1e-9, atol=1e-9)  # (13)
        u2, xdd2, _ = sampled_inner_outer(m_t, h_t, M_D, h_d, f_ext, zero, zero, 9, 3)
        np.testing.assert_allclose((u2, xdd2), (u, xdd_star), rtol=1e-9, atol=1e-9)
        dv, dx = rng.normal(size=6), rng.normal(size=6)
        u3, _, _ = sampled_inner_outer(m_t, h_t, M_D, h_d, f_ext, dv, dx, 9.0, 3.0)
        np.testing.assert_allclose(
            np.linalg.solve(m_t, u3 - u2), 3.0 * dv + 9.0 * dx, rtol=1e-9, atol=1e-9
        )


@pytest.mark.parametrize(
    ("m_d", "ok"),
    [
        (3.0 * M_P, True),
        (M_P, False),
        (np.diag([16.0] * 3 + [1.0, 2.0, 3.0]), False),
        (0.71 * np.eye(6), False),
        (0.70 * np.eye(6), True),
        (np.diag([20.0] * 3 + [1, 2, 3]), True),
    ],
)
def test_conditions_10_to_12(m_d: np.ndarray, ok: bool) -> None:
    """(11): refused exactly when Delta_d = M_p M_d^-1 has an eigenvalue 1: M_d = M_p, a
    linear m_d of 16 kg, or (12) a scalar M_d = m_d 1 with m_d = 0.71, an eigenvalue of M_p
    (0.70 is not)."""
    problems = impedance_problems(M_P, m_d)
    lam = np.linalg.eigvals(M_P @ np.linalg.inv(m_d))
    assert (not problems) == ok == bool(np.all(np.abs(1 - lam) > 1e-3))
    if not ok:
        assert "(10)" in problems[0]
        assert "(12" in problems[0]


def test_a_scenario_with_m_d_equal_to_m_p_is_refused(tmp_path: Path) -> None:
    text = (Path(launcher.__file__).parent / "scenarios" / "payload_impulse.toml").read_text()
    text = text.replace('"../../plant_fmu/', f'"{URDF.parent.parent}/')
    for key, value in (("m_d_kg", 16.0), ("i_d_xx_kg_m2", 0.33), ("i_d_yy_kg_m2", 0.62)):
        text = "\n".join(
            f"{key} = {value}" if line.startswith(f"{key} =") else line
            for line in text.splitlines()
        )
    text = text.replace("i_d_zz_kg_m2 = 2.13", "i_d_zz_kg_m2 = 0.71")
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_scenario(path)
    assert any("[controller] m_d_kg" in p and "(10)-(11)" in p for p in exc.value.problems)


def test_kappa_solves_the_lyapunov_equation_and_24_is_conservative() -> None:
    """κ(G) = 1 / (2 ‖G‖ λ_max(P)) with P A + Aᵀ P = -1 (30, 32), checked for one axis in
    closed form; ‖Δ_m‖ of the UR10 with the payload at the default pose is far above it."""
    gp, gd = 100.0, 20.0
    # one axis: P from the 2x2 Lyapunov equation written out
    p12 = 1.0 / (2.0 * gp)
    p22 = (1.0 + 2.0 * p12) / (2.0 * gd)
    p11 = gd * p12 + gp * p22
    lam = np.max(np.linalg.eigvalsh(np.array([[p11, p12], [p12, p22]])))
    assert kappa(gp, gd) == pytest.approx(1.0 / (2.0 * math.hypot(gp, gd) * lam), rel=1e-9)
    model = ArmModel(URDF, "payload", "tool0", np.array([0.0, 0.0, 0.15]))
    q0 = np.array([0.0, -math.pi / 2, math.pi / 2, 0.0, math.pi / 2, 0.0])
    m_m = model.task(q0, np.zeros(6))["M_m"]
    assert np.linalg.norm(np.linalg.solve(m_m, M_P), 2) > 100 * kappa(gp, gd)


def test_the_controller_model_is_the_arm_without_its_payload() -> None:
    import pinocchio as pin

    full = pin.buildModelFromUrdf(str(URDF))
    arm = ArmModel(URDF, "payload", "tool0", np.array([0.0, 0.0, 0.15])).model
    mass = sum(i.mass for i in full.inertias) - sum(i.mass for i in arm.inertias)
    assert mass == pytest.approx(16.0, abs=1e-12)


def test_target_velocity_integrates_the_impedance_exactly() -> None:
    """For a constant force the ZOH recursion is the exact solution F T / m (1 - e^{-t/T})."""
    dt, n = 0.002, 500
    force = np.zeros((n, 6))
    force[:, 0] = 10.0
    v = target_velocity(force, dt, M_D, 1.0)
    t = dt * np.arange(n)
    np.testing.assert_allclose(v[:, 0], 10.0 / 48.0 * (1 - np.exp(-t)), rtol=1e-12, atol=1e-15)


# ---- over CAN FD in lockstep ------------------------------------------------------------


def _run(name: str | Path, tmp_path: Path) -> tuple[Path, dict[str, object]]:
    trace = run_lockstep(name, tmp_path)
    return trace, run_metrics(TraceReader(trace))


@pytest.fixture(scope="module")
def hold_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, object]]:
    return _run("payload_static_hold", tmp_path_factory.mktemp("hold"))


@pytest.fixture(scope="module")
def impulse_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, object]]:
    return _run("payload_impulse", tmp_path_factory.mktemp("impulse"))


@pytest.fixture(scope="module")
def conventional_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, object]]:
    return _run("payload_impulse_conventional", tmp_path_factory.mktemp("conv"))


def test_static_hold_reads_the_payload_weight(hold_run: tuple[Path, dict[str, object]]) -> None:
    """The tool axis horizontal, the sensor reads 156.96 N and 23.5 N.m (within its noise),
    from frames that travelled as CAN FD frames (48, 32 and 16 bytes, E2E Profile 4)."""
    trace, metrics = hold_run
    reader = TraceReader(trace)
    _, axis_z = reader.series(TRUTH_TOPIC, "tool_axis_z")
    assert np.max(np.abs(axis_z)) < 0.01
    f = np.column_stack([reader.series(TRUTH_TOPIC, f"fs_{a}_N")[1] for a in "xyz"])
    m = np.column_stack([reader.series(TRUTH_TOPIC, f"ms_{a}_N_m")[1] for a in "xyz"])
    n = len(f)
    sigma_f, sigma_m = 0.2 * math.sqrt(3), 0.02 * math.sqrt(3)  # the plant's noise, 3 axes
    assert abs(np.mean(np.linalg.norm(f, axis=1)) - 16 * 9.81) < 5 * sigma_f / math.sqrt(n) + 0.05
    assert (
        abs(np.mean(np.linalg.norm(m, axis=1)) - 16 * 9.81 * 0.15)
        < 5 * sigma_m / math.sqrt(n) + 0.01
    )
    assert metrics["sensor |f| mean N"] == pytest.approx(156.96, abs=0.2)
    _, speed = reader.series(TRUTH_TOPIC, "v_x_m_s")
    assert np.max(np.abs(speed)) < 0.01  # it held still
    dlcs = {d["dlc"] for _, _, d in reader.messages(["/can/frames"])}
    assert dlcs == {48, 32, 16}


def _peaks(trace: Path) -> list[dict[str, object]]:
    reader = TraceReader(trace)
    meta = reader.metadata()["scenario"]
    m_d = np.diag(
        [float(meta["controller.m_d_kg"])] * 3
        + [float(meta[f"controller.i_d_{a}{a}_kg_m2"]) for a in "xyz"]
    )
    t_truth, _ = reader.series(TRUTH_TOPIC, "f_applied_x_N")
    t_int, _ = reader.series(INTERNALS_TOPIC, "v_x_m_s")
    common, i_truth, i_int = np.intersect1d(t_truth, t_int, return_indices=True)
    force = np.column_stack(
        [reader.series(TRUTH_TOPIC, f"f_applied_{a}_N")[1][i_truth] for a in "xyz"]
        + [reader.series(TRUTH_TOPIC, f"m_applied_{a}_N_m")[1][i_truth] for a in "xyz"]
    )
    nu = np.column_stack([reader.series(INTERNALS_TOPIC, n)[1][i_int] for n in VELOCITY_NAMES])
    return pulse_peaks(common, force, nu, m_d, float(meta["controller.damping_time_s"]))


def test_impulses_follow_the_target_model(impulse_run: tuple[Path, dict[str, object]]) -> None:
    """Aghili Fig 4: each pulse's measured velocity peak within 5 % of the target model's,
    simulated by integrating the target impedance (6) with the applied wrench."""
    trace, metrics = impulse_run
    peaks = _peaks(trace)
    assert [p["axis"] for p in peaks] == ["v_x_m_s", "w_x_rad_s"]
    impulse = 2 * 40.0 * 0.2 / math.pi
    assert peaks[0]["target peak"] == pytest.approx(impulse / 48.0, rel=0.15)  # ~ J / m_d
    for p in peaks:
        assert p["ratio"] == pytest.approx(1.0, abs=0.05), p
    assert metrics["pulses"]


def test_conventional_law_peaks_at_three_quarters(
    conventional_run: tuple[Path, dict[str, object]], tmp_path: Path
) -> None:
    """With (8) and M_p = 0 the apparent inertia is M_d + M_p = 4 M_p: the peak is about
    0.75 of the target model's, and within 5 % of the M_d + M_p model's."""
    trace, _ = conventional_run
    (peak,) = _peaks(trace)
    assert 0.70 < peak["ratio"] < 0.80, peak
    reader = TraceReader(trace)
    t, f = reader.series(TRUTH_TOPIC, "f_applied_x_N")
    force = np.zeros((len(t), 6))
    force[:, 0] = f
    apparent = target_velocity(force, float(np.median(np.diff(t))), M_D + M_P, 1.0)
    assert peak["measured peak"] == pytest.approx(float(np.max(apparent[:, 0])), rel=0.05)


@pytest.fixture(scope="module")
def inner_outer_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, object]]:
    return _run("payload_impulse_inner_outer", tmp_path_factory.mktemp("inner_outer"))


def test_inner_outer_loops_follow_the_target_model(
    inner_outer_run: tuple[Path, dict[str, object]],
) -> None:
    """The experiment's own form, (14)-(18), over CAN FD: each pulse's velocity peak within
    5 % of the target model's, and the force estimate follows the applied wrench (Fig 3)."""
    trace, _ = inner_outer_run
    peaks = _peaks(trace)
    assert [p["axis"] for p in peaks] == ["v_x_m_s", "w_x_rad_s"]
    for p in peaks:
        assert p["ratio"] == pytest.approx(1.0, abs=0.05), p
    reader = TraceReader(trace)
    assert reader.metadata()["scenario"]["controller.law"] == "inner_outer"
    t_truth, applied = reader.series(TRUTH_TOPIC, "f_applied_x_N")
    t_int, est = reader.series(INTERNALS_TOPIC, "fext_f_x_n")
    _, i_truth, i_int = np.intersect1d(t_truth, t_int, return_indices=True)
    error = est[i_int][1:] - applied[i_truth][:-1]  # sample k sees the wrench of step k-1
    assert np.sqrt(np.mean(error**2)) < 0.5


def test_inner_loop_holds_the_target_against_friction_the_model_lacks(tmp_path: Path) -> None:
    """What the inner loop is for (section III: robustness to the arm's dynamics): with the
    joints' viscous friction left out of the controller's model, the proposed law's moment
    pulse falls short of the target model, and the inner/outer loops, whose feedback G acts on
    the error to the integrated target, come closer to it."""
    base = Path(launcher.__file__).parent / "scenarios" / "payload_impulse_inner_outer.toml"
    urdf = URDF.as_posix()
    ratios = {}
    for law in ("proposed", "inner_outer"):
        text = base.read_text().replace('law = "inner_outer"', f'law = "{law}"')
        text = text.replace(
            "joint_viscous_n_m_s_rad = [2.0, 2.0, 1.0, 0.5, 0.5, 0.5]",
            "joint_viscous_n_m_s_rad = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]",
        )
        text = text.replace('"../../plant_fmu/payload_arm/payload_arm.urdf"', f'"{urdf}"')
        text = text.replace("pulse_axes = 9", "pulse_axes = 8").replace(
            "pulse_start_s = 0.3", "pulse_start_s = 0.1"
        )
        text = text.replace("duration_s = 3.5", "duration_s = 1.6")
        text = text.replace('name = "payload_impulse_inner_outer"', f'name = "unmodelled_{law}"')
        path = tmp_path / f"{law}.toml"
        path.write_text(text)
        (peak,) = _peaks(run_lockstep(path, tmp_path))
        ratios[law] = peak["ratio"]
    assert ratios["proposed"] < 0.9, ratios
    assert abs(1.0 - ratios["inner_outer"]) < 0.5 * abs(1.0 - ratios["proposed"]), ratios


def test_fig4_draws_both_laws_on_one_plot(
    impulse_run: tuple[Path, dict[str, object]],
    conventional_run: tuple[Path, dict[str, object]],
    tmp_path: Path,
) -> None:
    """The issue's "show both on one plot": the proposed law's Fig 4 with the conventional
    run's measured velocity drawn on it (``hilcan trace plot --preset aghili_fig4 --with``)."""
    alone = draw("aghili_fig4", TraceReader(impulse_run[0]))
    both = draw("aghili_fig4", TraceReader(impulse_run[0]), [TraceReader(conventional_run[0])])
    labels = [line.get_label() for ax in both.axes for line in ax.get_lines()]
    assert "measured v_x_m_s (conventional)" in labels
    assert len(labels) == sum(len(ax.get_lines()) for ax in alone.axes) + 1
    with pytest.raises(ConfigError, match="draws one run"):
        draw("payload_wrench", TraceReader(impulse_run[0]), [TraceReader(conventional_run[0])])
    out = tmp_path / "fig4.png"
    cli = ["trace", "plot", str(impulse_run[0]), "--preset", "aghili_fig4"]
    assert main([*cli, "--with", str(conventional_run[0]), "-o", str(out)]) == 0
    assert out.stat().st_size > 10_000


def test_presets_draw(impulse_run: tuple[Path, dict[str, object]], tmp_path: Path) -> None:
    trace, _ = impulse_run
    reader = TraceReader(trace)
    for name in ("aghili_fig4", "aghili_fig3", "payload_wrench"):
        path = save_png(draw(name, reader), tmp_path / f"{name}.png")
        assert path.stat().st_size > 10_000


def test_the_external_force_estimate_follows_the_applied_wrench(
    impulse_run: tuple[Path, dict[str, object]],
) -> None:
    """Aghili Fig 3: the controller's estimate of f_ext (from the sensor through (2)) against
    the wrench the plant applied over the step the sample closes, within the sensor noise."""
    reader = TraceReader(impulse_run[0])
    for truth, estimate, tol in (
        ("f_applied_x_N", "fext_f_x_n", 1.0),
        ("m_applied_x_N_m", "fext_m_x_n_m", 0.1),
    ):
        t_truth, applied = reader.series(TRUTH_TOPIC, truth)
        t_int, est = reader.series(INTERNALS_TOPIC, estimate)
        _, i_truth, i_int = np.intersect1d(t_truth, t_int, return_indices=True)
        applied, est = applied[i_truth], est[i_int]
        error = est[1:] - applied[:-1]  # sample k sees the wrench of step k-1
        assert np.sqrt(np.mean(error**2)) < tol / 2, truth
        assert np.max(np.abs(error)) < 2 * tol, truth
        assert np.max(est) == pytest.approx(np.max(applied), rel=0.05)
