"""The two-link arm's control program (Lanzon and Richards): nominal model,
references, scenario checks, and the §5 and §6.2 scenarios over CAN in lockstep."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from cosim_checks import run_lockstep

from can_bridge.trace import TraceReader
from can_bridge.trace.plots import save_png
from controller.arm_trajectory import CircleSpec, LanzonS5Spec
from controller.plants.two_link_arm import ArmModel, TaskFrame, run_metrics
from controller.sliding_mode import AdaptiveSlidingMode, SlidingModeParams
from hilcan import launcher
from hilcan.errors import ConfigError
from hilcan.figures import draw
from hilcan.scenario import load_scenario

#: The arm's URDF: the plant's own, which the shipped scenarios name as the nominal model.
URDF = Path(__file__).parent.parent / "plant_fmu" / "two_link_arm" / "two_link_arm.urdf"


def test_lumped_model_is_point_masses_at_the_link_ends() -> None:
    """Ĥ from the URDF with the masses moved: the textbook point-mass inertia (§6.2)."""
    model = ArmModel(URDF, lumped=True)
    m1, m2 = model.masses
    l1, l2 = 0.3, 0.27  # §6.1's link lengths
    assert (m1, m2) == pytest.approx((0.484, 0.260))
    rng = np.random.default_rng(3)
    for q in rng.uniform(-2.5, 2.5, size=(20, 2)):
        c2 = math.cos(q[1])
        h11 = m1 * l1**2 + m2 * (l1**2 + l2**2 + 2 * l1 * l2 * c2)
        h12 = m2 * (l2**2 + l1 * l2 * c2)
        expected = np.array([[h11, h12], [h12, m2 * l2**2]])
        np.testing.assert_allclose(model.inertia(q), expected, atol=1e-12)
    # the plant's distributed masses differ from it: the paper's model uncertainty
    q = np.array([0.3, 1.2])
    assert np.abs(ArmModel(URDF, lumped=False).inertia(q) - model.inertia(q)).max() > 1e-3


def test_kinematics_place_the_tip_in_the_compliance_frame() -> None:
    """The default start (q = −0.88, 1.91) puts the tip 7 cm outside the wall x = 0.4 m."""
    x, xd, jac, _ = ArmModel(URDF).kinematics(np.array([-0.88, 1.91]), np.zeros(2), TaskFrame())
    assert x == pytest.approx([-0.07, 0.0], abs=2e-3)
    assert xd == pytest.approx([0.0, 0.0])
    assert abs(np.linalg.det(jac)) > 1e-3


@pytest.mark.parametrize("spec", [LanzonS5Spec(), CircleSpec()], ids=["lanzon_s5", "circle"])
def test_references_are_twice_differentiable(spec: LanzonS5Spec | CircleSpec) -> None:
    """ẋ_r and ẍ_r are the derivatives of x_r (finite differences), with no jumps."""
    dt = 1e-4
    t = np.arange(0.0, 12.0, dt)
    x, xd, xdd = spec.sample(t)
    np.testing.assert_allclose(np.gradient(x, dt, axis=0)[1:-1], xd[1:-1], atol=2e-3)
    np.testing.assert_allclose(np.gradient(xd, dt, axis=0)[1:-1], xdd[1:-1], atol=0.2)
    assert np.abs(np.diff(xd, axis=0)).max() < 0.01  # continuous velocity


def test_s5_reference_crosses_the_surface_at_the_given_speed() -> None:
    spec = LanzonS5Spec()
    t = np.arange(0.0, 12.0, 1e-5)
    x, xd, _ = spec.sample(t)
    for axis in (0, 1):
        crossings = np.flatnonzero(np.diff(np.sign(x[:, axis])) != 0)
        assert len(crossings) == 2  # in, then out
        speeds = np.abs(xd[crossings, axis])
        assert speeds == pytest.approx([1.0, 1.0], abs=1e-3)


def test_circle_has_its_diameter_on_the_surface() -> None:
    t = np.arange(0.0, 9.0, 1e-3)
    x, _, _ = CircleSpec(radius_m=0.07).sample(t)
    np.testing.assert_allclose(np.hypot(x[:, 0], x[:, 1]), 0.07, atol=1e-12)
    assert x[0] == pytest.approx([-0.07, 0.0])
    assert x[:, 0].max() == pytest.approx(0.07, abs=1e-4)  # half the circle is inside


def test_arm_scenario_problems_name_file_and_line(tmp_path: Path) -> None:
    text = load_scenario("arm_circle").source_text
    bad = text.replace("rho_1_s = 20.0", "rho_1_s = 90.0").replace(
        "radius_m = 0.07", "radius_m = 0.07\nradius = 3.0"
    )
    path = tmp_path / "bad.toml"
    path.write_text(bad)
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    lines = bad.splitlines()
    problems = "\n".join(err.value.problems)
    rho_line = next(n for n, s in enumerate(lines, 1) if s.startswith("rho_1_s"))
    radius_line = next(n for n, s in enumerate(lines, 1) if s.startswith("radius ="))
    assert f"{path}:{rho_line}: [controller] rho_1_s: must be below 2λ" in problems
    assert f"{path}:{radius_line}: [trajectory] radius: unknown key" in problems


def _run(name: str | Path, tmp_path: Path) -> tuple[Path, dict[str, object]]:
    trace = run_lockstep(name, tmp_path)
    return trace, run_metrics(TraceReader(trace))


@pytest.fixture(scope="module")
def s5_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, object]]:
    return _run("arm_s5_corner", tmp_path_factory.mktemp("s5"))


@pytest.fixture(scope="module")
def circle_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, object]]:
    return _run("arm_circle", tmp_path_factory.mktemp("circle"))


def test_s5_free_motion_tracking_within_half_a_millimetre(s5_run) -> None:
    """§5 over CAN in lockstep: tracking error ≤ 5e-4 m in free motion (paper: ~1e-4 m)."""
    _, m = s5_run
    for n in (1, 2):
        assert m[f"axis {n} free-motion tracking max |x-x_r| mm"] <= 0.5


def test_s5_force_settles_to_the_desired_force_within_two_percent(s5_run) -> None:
    _, m = s5_run
    for n in (1, 2):
        (contact,) = m[f"axis {n} contacts"]  # each axis enters its surface once
        assert contact["settled max |F-F_d|/|F_d| %"] <= 2.0


def test_s5_stiffness_estimate_ends_within_ten_percent(s5_run) -> None:
    """k̂ starts at half the FMU's k = 1e4 N/m and ends within 10 % of it."""
    _, m = s5_run
    assert abs(m["k_hat end error %"]) <= 10.0


def test_s5_impact_overshoot_is_in_the_run_summary(s5_run, tmp_path) -> None:
    trace, m = s5_run
    png = save_png(
        draw(load_scenario("arm_s5_corner").presets[0], TraceReader(trace)), tmp_path / "a.png"
    )
    assert png.stat().st_size > 10_000
    lines = launcher.summary_lines(
        launcher.RunResult(trace=trace, embedded=True, bus="", wall_s=0.0)
    )
    assert any("impact overshoot %" in line for line in lines)
    for n in (1, 2):
        (contact,) = m[f"axis {n} contacts"]
        # the gate decelerates before impact (§4.1): the paper reports < 0.5 %
        assert contact["impact overshoot %"] < 5.0


def test_circle_follows_the_semicircle_and_regulates_the_force(circle_run, tmp_path) -> None:
    """§6.2 over CAN at 250 Hz: free motion outside, −3 N on the surface within 10 %."""
    trace, m = circle_run
    for n in (1, 2):
        assert m[f"axis {n} free-motion tracking max |x-x_r| mm"] <= 0.5
    contacts = m["axis 1 contacts"]
    assert len(contacts) == 2  # two turns reach the surface in 10 s
    for contact in contacts:
        assert contact["settled max |F-F_d|/|F_d| %"] <= 10.0
        assert contact["impact overshoot %"] <= 10.0
    # it slides: while in contact the tip moves along the surface by most of the diameter
    reader = TraceReader(trace)
    _, x1 = reader.series("/plant/truth", "x_1_m")
    _, x2 = reader.series("/plant/truth", "x_2_m")
    on_surface = x1 >= 0.0
    assert np.ptp(x2[on_surface]) > 0.1
    assert x1[on_surface].max() < 1e-3  # it stays at the surface, never 7 cm inside
    png = save_png(draw(load_scenario("arm_circle").presets[0], reader), tmp_path / "circle.png")
    assert png.stat().st_size > 10_000


def test_force_term_as_printed_chatters_at_250_hz(circle_run, tmp_path) -> None:
    """Why the force term's boundary layer is widened to the sampled gain β
    (controller/sliding_mode.py): with eq 53's gain of one inside it, the 250 Hz loop
    chatters at the Nyquist rate and the first contact's force leaves the 10 % band
    that the shipped law keeps, with a smooth u."""
    text = load_scenario("arm_circle").source_text
    text = text.replace('name = "arm_circle"', 'name = "arm_circle_printed"')
    text = text.replace("duration_s = 10.0", "duration_s = 4.0")
    text = text.replace("adapt_after_s = 0.2", "adapt_after_s = 0.2\nsampled_force_gain = false")
    path = tmp_path / "printed.toml"
    path.write_text(text)
    trace, m = _run(path, tmp_path)
    (printed,) = m["axis 1 contacts"]
    shipped = circle_run[1]["axis 1 contacts"][0]
    assert printed["settled max |F-F_d|/|F_d| %"] > 10.0
    assert printed["settled rms |F-F_d|/|F_d| %"] > 2 * shipped["settled rms |F-F_d|/|F_d| %"]
    # the chatter: u's sample-to-sample alternation in force control, m/s²
    assert _nyquist_u(trace) > 1.0
    assert _nyquist_u(circle_run[0]) < 0.1


def _push_into_a_spring(sampled: bool, dt: float = 0.004) -> tuple[float, float]:
    """The law alone on one axis: ẍ = 1.3u (the plant's g_ii above the nominal one) against
    a surface of k = 1e4 N/m, the reference 2 cm into it; k̂ = 5e3 held. Returns the peak
    |F − F_d|/|F_d| and the median of u's sample-to-sample alternation over the last second."""
    params = SlidingModeParams(
        dt_s=dt, lambda_rad_s=20.0, gamma=1e-12, sampled_force_gain=sampled, u_m_s2=0.7
    )
    law = AdaptiveSlidingMode(params, environment=[True])
    x, v, w = -0.02, 0.0, math.pi / 2
    us, fs = [], []
    for n in range(int(4.0 / dt)):
        t = min(n * dt, 2.0)  # a half-cosine from −2 cm to +2 cm, then held
        ref = ([-0.02 + 0.02 * (1 - math.cos(w * t))], [0.02 * w * math.sin(w * t)])
        acc = [0.02 * w * w * math.cos(w * t) if n * dt < 2.0 else 0.0]
        force = -1e4 * x if x >= 0.0 else 0.0
        u = float(law.update([x], [v], [force], *ref, acc).u[0])
        a = 1.3 * u
        x, v = x + v * dt + 0.5 * a * dt * dt, v + a * dt
        us.append(u)
        fs.append(force)
    last_second = int(3.0 / dt)
    error = float(np.abs(np.array(fs)[last_second:] + 3.0).max() / 3.0)
    return error, _alternation(np.array(us[last_second:]))


def test_sampled_force_gain_settles_where_the_printed_one_chatters() -> None:
    """The same departure on the law alone, with no bus and no arm: at 250 Hz the
    sampled β settles F on F_d with a smooth u; eq 53's gain of one does not."""
    error, alternation = _push_into_a_spring(sampled=True)
    assert error < 1e-3
    assert alternation < 1e-3
    error, alternation = _push_into_a_spring(sampled=False)
    assert error > 0.05
    assert alternation > 1.0
    # sampled fast enough (k̂·dt = 1 at 5 kHz), the printed law settles too
    assert _push_into_a_spring(sampled=False, dt=2e-4)[0] < 1e-3


def _alternation(u: np.ndarray) -> float:
    """Median of |u_n − (u_(n−1) + u_(n+1))/2|: u's sample-to-sample chatter, m/s²."""
    return float(np.median(np.abs(u[1:-1] - 0.5 * (u[:-2] + u[2:]))))


def _nyquist_u(trace: Path) -> float:
    """u's alternation on axis 1 in force control, m/s²."""
    reader = TraceReader(trace)
    _, u = reader.series("/controller/internals", "u_1_m_s2")
    _, on = reader.series("/controller/internals", "force_control_1")
    return _alternation(u[on > 0.5])


def _direct_k_hat(adaptation: str, duration_s: float, folder: Path) -> tuple[float, float]:
    """k̂ after a direct-call run (no CAN) of the §5 scenario's first contact, and k."""
    from controller.app import make_app
    from plant_fmu import fmu_path
    from plant_fmu.runtime import PlantInstance

    text = load_scenario("arm_s5_corner").source_text
    text = text.replace("duration_s = 9.5", f"duration_s = {duration_s}")
    text = text.replace("adapt_after_s = 0.2", f'adapt_after_s = 0.2\nadaptation = "{adaptation}"')
    path = folder / f"{adaptation}.toml"
    path.write_text(text)
    scenario = load_scenario(path)
    app = make_app(scenario)
    outs = ["q_1_rad", "q_2_rad", "qd_1_rad_s", "qd_2_rad_s", "F_1_gauge_N", "F_2_gauge_N"]
    with PlantInstance(
        fmu_path("two_link_arm"),
        scenario.dt_s,
        ["tau_1_N_m", "tau_2_N_m"],
        outs,
        dict(scenario.plant_parameters),
    ) as plant:
        for tick in range(scenario.n_ticks):
            q1, q2, qd1, qd2, f1, f2 = plant.outputs()
            out = app.step(
                tick,
                {
                    "ArmAngles": {"Q1": q1, "Q2": q2},
                    "ArmSpeeds": {"Qd1": qd1, "Qd2": qd2},
                    "ArmForces": {"Force1": f1, "Force2": f2},
                },
            )
            assert out.command is not None
            plant.set_inputs([max(-3.2, min(3.2, out.command[s])) for s in ("Torque1", "Torque2")])
            plant.step()
    return app.law.k_hat, float(scenario.plant_parameters["k_env_N_m"])


def test_eq55_as_printed_does_not_learn_k_and_the_sliding_evidence_does(tmp_path: Path) -> None:
    """Why the default adaptation departs from eq 55 (controller/sliding_mode.py):
    over the first contact, F̃ as evidence leaves k̂ within 10 % of its start
    (5e3) while the force term's evidence brings it most of the way to k."""
    k_hat_printed, k = _direct_k_hat("force_error", 4.5, tmp_path)
    k_hat_sliding, _ = _direct_k_hat("sliding", 4.5, tmp_path)
    assert abs(k_hat_printed - 5e3) / 5e3 < 0.1
    assert abs(k_hat_sliding - k) / k < 0.15


def _ik(p: np.ndarray, l1: float = 0.3, l2: float = 0.27) -> np.ndarray:
    """Elbow-positive inverse kinematics of the planar arm (the scenarios' branch)."""
    c2 = (p @ p - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    q2 = math.acos(max(-1.0, min(1.0, c2)))
    return np.array(
        [math.atan2(p[1], p[0]) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2)), q2]
    )


def test_uncertainty_of_the_lumped_model_over_the_task_region() -> None:
    """The numbers the arm's README states for eq 8's G and f, computed from the two
    models over the scenarios' region (10 cm around the surface, |ẋ| ≤ 1 m/s):
    1.3 ≤ g_ii ≤ 2.0, |g_ij| ≤ 0.4; |f| ≤ 0.47 m/s² from the rigid-body mismatch,
    ≤ 2.4 m/s² with the joint friction the nominal model leaves out."""
    plant, nominal, frame = (
        ArmModel(URDF, lumped=False),
        ArmModel(URDF, lumped=True),
        TaskFrame((0.4, 0.05)),
    )
    rng = np.random.default_rng(1)
    g_diag, g_off, f_rigid, f_all = [], [], [], []
    coulomb, viscous = np.array([0.03, 0.015]), np.array([0.02, 0.01])  # the URDF's
    for _ in range(400):
        q = _ik(np.array(frame.origin_m) + rng.uniform([-0.1, -0.1], [0.02, 0.08]))
        _, _, jac, _ = plant.kinematics(q, np.zeros(2), frame)
        v = rng.normal(size=2)
        qd = np.linalg.solve(jac, v / np.linalg.norm(v) * rng.uniform(0.0, 1.0))
        _, _, jac, drift = plant.kinematics(q, qd, frame)
        h, h_hat = plant.inertia(q), nominal.inertia(q)
        g = jac @ np.linalg.solve(h, h_hat) @ np.linalg.inv(jac)  # eq 7
        g_diag += [g[0, 0], g[1, 1]]
        g_off += [abs(g[0, 1]), abs(g[1, 0])]
        a = np.linalg.solve(jac, drift)
        f = jac @ np.linalg.solve(h, (h - h_hat) @ a + nominal.bias(q, qd) - plant.bias(q, qd))
        friction = coulomb * np.tanh(qd / 0.01) + viscous * qd
        f_rigid.append(np.abs(f).max())
        f_all.append(np.abs(f - jac @ np.linalg.solve(h, friction)).max())
    assert min(g_diag) > 1.25
    assert max(g_diag) < 2.05
    assert 0.3 < max(g_off) < 0.42
    assert 0.3 < max(f_rigid) < 0.5
    assert 1.5 < max(f_all) < 2.5
    # the scenarios' V_ii = 1.35 is therefore not a worst-case bound (README: why)
    assert load_scenario("arm_circle").controller.law.v_diag < max(g_diag)
