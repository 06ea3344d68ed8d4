"""The backhoe's task-space impedance control (controller/plants/backhoe.py, Salcudean et al.
§4) and its multivariable stability analysis (eq 30, controller/stability.py): the law's
pure math against hand-derived and numerical checks, the DC of eq 12, the configuration's
problems, and the analysis against the lockstep co-simulation over CAN."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from can_bridge.tomlcheck import Checker
from controller.plants import backhoe as bh
from controller.stability import (
    LoopParameters,
    TaskLoopParameters,
    analyse,
    analyse_task,
    frequency_response,
    task_discrete_loop,
)

ROOT = Path(__file__).parent.parent
URDF = ROOT / "plant_fmu" / "backhoe" / "backhoe.urdf"
T = 1.0 / 300.0
Q_INIT = np.array([0.5, -1.7, -0.9])  # the plant's digging-ready pose


def spec_from(text: str, path: Path | None = None) -> tuple[Checker, object, object]:
    """[controller] and [trajectory] of a scenario text, parsed by the backhoe's program."""
    path = path or ROOT / "hilcan" / "scenarios" / "x.toml"
    data = tomllib.loads(text)
    checker = Checker(path, text)
    spec = bh.parse_controller(checker, data.get("controller", {}), T)
    traj = bh.parse_trajectory(checker, data.get("trajectory", {}), T)
    return checker, spec, traj


DIG = (ROOT / "hilcan" / "scenarios" / "backhoe_dig.toml").read_text()


@pytest.fixture(scope="module")
def spec() -> bh.BackhoeControllerSpec:
    checker, spec, _ = spec_from(DIG)
    assert not checker.problems
    assert isinstance(spec, bh.BackhoeControllerSpec)
    return spec


@pytest.fixture(scope="module")
def model(spec: bh.BackhoeControllerSpec) -> bh.BackhoeModel:
    return spec.model()


# ---- geometry --------------------------------------------------------------------------------


def test_the_pin_triangle_is_the_law_of_cosines_and_its_derivative() -> None:
    tri = bh.PinTriangle(-1.35, 0.48, -0.39, 0.21, 1.15)
    a, b = np.array([-1.35, 0.48]), np.array([-0.39, 0.21])
    for q in (-2.4, -1.7, -0.8):
        # |a - R b|² = |a|² + |b|² - 2 |a||b| cos(angle between a and R b)
        gamma = math.atan2(b[1], b[0]) + q - math.atan2(a[1], a[0])
        length = math.sqrt(
            a @ a + b @ b - 2 * np.linalg.norm(a) * np.linalg.norm(b) * math.cos(gamma)
        )
        assert tri.length_m(q) == pytest.approx(length, rel=1e-12)
        h = 1e-6
        fd = (tri.length_m(q + h) - tri.length_m(q - h)) / (2 * h)
        assert tri.dl_dq_m_per_rad(q) == pytest.approx(fd, rel=1e-7)
    assert tri.dl_dq_m_per_rad(-1.7) < 0  # extending the stick cylinder curls the stick in


def test_the_pose_matches_finite_differences_and_the_potential_energy(
    model: bh.BackhoeModel,
) -> None:
    q = Q_INIT
    pose = model.pose(q)
    h = 1e-6
    j_fd = np.column_stack(
        [(model.task(q + h * e) - model.task(q - h * e)) / (2 * h) for e in np.eye(3)]
    )
    np.testing.assert_allclose(pose.j_r, j_fd, atol=1e-8)
    pe = lambda v: pin.computePotentialEnergy(model.model, model.data, v)  # noqa: E731
    g_fd = np.array([(pe(q + h * e) - pe(q - h * e)) / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(pose.g, g_fd, rtol=1e-7)
    assert pose.x[2] == pytest.approx(float(np.sum(q)))  # φ: the plant's tip_angle_rad
    ext_fd = np.array(
        [
            (model.extensions(q + h * e) - model.extensions(q - h * e))[i] / (2 * h)
            for i, e in enumerate(np.eye(3))
        ]
    )
    np.testing.assert_allclose(np.diag(pose.j_c), 1.0 / ext_fd, rtol=1e-7)
    q2 = model.inverse(pose.x + np.array([0.1, -0.2, 0.05]), q)
    assert q2 is not None
    np.testing.assert_allclose(model.task(q2), pose.x + np.array([0.1, -0.2, 0.05]), atol=1e-9)


# ---- the law (eq 22-25) ----------------------------------------------------------------------


def test_a1_and_a2_are_the_target_in_cylinder_space(
    spec: bh.BackhoeControllerSpec, model: bh.BackhoeModel
) -> None:
    pose = model.pose(Q_INIT)
    imp = spec.impedance
    a1, a2 = bh.cylinder_impedance(pose, imp.m_d, imp.b_d, imp.k_d)
    j = pose.j_r @ pose.j_c
    # hand-derived: A₂ − A₁ = M_R s² (eq 23-24), A₁'s s² term = Jᵀ(M_D − J_R⁻ᵀ D J_R⁻¹) J
    np.testing.assert_allclose(a2.m - a1.m, pose.j_c.T @ pose.d @ pose.j_c, rtol=1e-12)
    np.testing.assert_allclose(a1.m, j.T @ (imp.m_d - pose.task_inertia) @ j, rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(a1.k, a2.k)
    # numerically: A₂(s) δl is JᵀZ(s)J δl, the task impedance of the task displacement J δl
    s = 3.0j
    dl = np.array([1e-3, -2e-3, 5e-4])
    z = imp.m_d * s * s + imp.b_d * s + imp.k_d
    np.testing.assert_allclose(a2.at(s) @ dl, j.T @ (z @ (j @ dl)), rtol=1e-12)


def test_the_desired_extension_at_dc_is_the_task_compliance(
    spec: bh.BackhoeControllerSpec, model: bh.BackhoeModel
) -> None:
    # arm at rest under an external force f_xe: the load pins read f = J_cᵀ g − Jᵀ f_xe (eq 19);
    # eq 25 at steady state gives J (l_d − l₀) = K_D⁻¹ (f_xe − f_xe0)
    pose = model.pose(Q_INIT)
    law = bh.TaskImpedanceLaw(spec.impedance)
    f_xe = np.array([-800.0, 2500.0, 150.0])
    f = pose.gravity_n - pose.j.T @ f_xe
    l0 = pose.l + np.array([0.01, -0.02, 0.005])
    for _ in range(600):  # 2 s: the filter (ω_n = 16-30 rad/s) settles
        out = law.update(pose, l0, np.zeros(3), f)
    np.testing.assert_allclose(
        pose.j @ (out.l_d - l0), np.linalg.solve(spec.impedance.k_d, f_xe), rtol=1e-6
    )
    assert out.condition > 0  # M_D > J_R⁻ᵀ D J_R⁻¹ at this pose


def test_the_law_is_the_target_impedance_in_time(
    spec: bh.BackhoeControllerSpec, model: bh.BackhoeModel
) -> None:
    # a force step: the backward-Euler A₁⁻¹ against the exact response of the matrix ODE
    # M₁ ÿ + B₁ ẏ + K₁ y = r (scipy), within the O(T) of backward Euler
    from scipy.signal import StateSpace, step

    pose = model.pose(Q_INIT)
    a1, _ = bh.cylinder_impedance(pose, spec.impedance.m_d, spec.impedance.b_d, spec.impedance.k_d)
    law = bh.TaskImpedanceLaw(spec.impedance)
    law.update(pose, pose.l, np.zeros(3), pose.gravity_n)  # at rest: y = 0
    r = np.array([0.0, 1000.0, 0.0])
    ys = np.array([law.update(pose, pose.l, np.zeros(3), pose.gravity_n - r).y for _ in range(300)])
    minv = np.linalg.inv(a1.m)
    a = np.block([[np.zeros((3, 3)), np.eye(3)], [-minv @ a1.k, -minv @ a1.b]])
    b = np.vstack([np.zeros((3, 3)), minv]) @ r[:, None]
    t = np.arange(1, 301) * T
    _, exact = step(
        StateSpace(a, b, np.hstack([np.eye(3), np.zeros((3, 3))]), np.zeros((3, 1))), T=t
    )
    np.testing.assert_allclose(ys[-1], np.linalg.solve(a1.k, r), rtol=2e-2)
    assert np.max(np.abs(ys - exact)) < 0.03 * np.max(np.abs(exact))


def test_eq12_dc_on_a_position_source_arm(
    spec: bh.BackhoeControllerSpec, model: bh.BackhoeModel
) -> None:
    # the app on an idealised machine (cylinders P = a/(s+a) held per period, the arm
    # quasi-static, the ground of eq 26): the steady state is eq 12's,
    # x(0) = (K_D + K_e)⁻¹(K_D x₀ + K_e x_e − f_xe0)
    _, _, traj = spec_from(DIG)
    n = 1200
    app = bh.BackhoeApp(spec, model, bh.make_trajectory(traj, T, n))
    k_e = np.diag([1.0e5, 2.5e5, 0.0])
    q, l, entry = Q_INIT.copy(), model.extensions(Q_INIT), None
    for k in range(n + 1):
        pose = model.pose(q)
        if pose.x[1] < 0.0:
            entry = pose.x[0] if entry is None else entry
            f_xe = -k_e @ (pose.x - np.array([entry, 0.0, 0.0]))
        else:
            f_xe, entry = np.zeros(3), None
        f = pose.gravity_n - pose.j.T @ f_xe
        sensors = {}
        for i, c in enumerate(bh.CYLINDERS):
            sensors[f"{c.capitalize()}Joint"] = {"Angle": q[i], "Velocity": 0.0}
            sensors[f"{c.capitalize()}Sensors"] = {"Extension": l[i], "LoadPinForce": f[i]}
            sensors[f"{c.capitalize()}Pressures"] = {"PressureA": 0.0, "PressureB": 0.0}
        out = app.step(k, sensors)
        assert out.ok
        l_d = np.array([out.internals[f"l_d_{c}_m"] for c in bh.CYLINDERS])
        l = l + (1.0 - math.exp(-4.55 * T)) * (l_d - l)
        for _ in range(3):  # the joints of those extensions (Newton, from the last ones)
            dl = np.array([t.dl_dq_m_per_rad(v) for t, v in zip(model.triangles, q, strict=True)])
            q = q - (model.extensions(q) - l) / dl
    x0 = np.array([traj.end_x_m, traj.end_z_m, traj.end_phi_rad])
    predicted = bh.dc_task_position(
        spec.impedance.k_d, k_e, x0, np.array([entry, 0.0, 0.0]), np.zeros(3)
    )
    assert predicted[1] == pytest.approx(-0.05 / 3.5, rel=1e-9)  # K_D z₀/(K_D + K_n)
    np.testing.assert_allclose(pose.x, predicted, atol=5e-4)  # linearisation of the kinematics


# ---- configuration ----------------------------------------------------------------------------


def test_config_problems_name_file_line_and_key(tmp_path: Path) -> None:
    text = DIG.replace(
        'mode = "impedance"',
        'mode = "impedance"\nm_d_z_kg = -1.0\nboom_rod_diameter_m = 0.2\nk_d_x_n_per_mm = 3.0',
    ).replace("duration_s = 2.0", "duration_s = 0.0")
    path = tmp_path / "bad.toml"
    checker, spec, _ = spec_from(text, path)
    problems = [p for _, p in checker.problems]
    lines = text.splitlines()

    def line_of(key: str) -> int:
        return next(i for i, v in enumerate(lines, 1) if v.startswith(key))

    assert f"{path}:{line_of('m_d_z_kg')}: [controller] m_d_z_kg: must be > 0, got -1.0" in problems
    assert any(
        p.startswith(
            f"{path}:{line_of('k_d_x_n_per_mm')}: [controller] k_d_x_n_per_mm: unknown key"
        )
        and "did you mean 'k_d_x_n_per_m'" in p
        for p in problems
    )
    assert any(
        p.startswith(f"{path}:{line_of('duration_s = 0.0')}: [trajectory] duration_s: must be > 0")
        for p in problems
    )
    assert spec is None  # the scenario loader then refuses the file, listing all three
    # the rod thicker than the bore: found once the keys are valid
    checker, _, _ = spec_from(
        DIG.replace('mode = "impedance"', 'mode = "impedance"\nboom_rod_diameter_m = 0.2'), path
    )
    assert any(
        "[controller] boom_rod_diameter_m: 0.2 m must be smaller than boom_bore_diameter_m" in p
        for _, p in checker.problems
    )
    # a URDF without the named joint
    checker, _, _ = spec_from(
        DIG.replace('mode = "impedance"', 'mode = "impedance"\nstick_joint = "elbow"'), path
    )
    assert any(
        "[controller] nominal_urdf:" in p and "no joint 'elbow'" in p for _, p in checker.problems
    )


def test_the_machine_defaults_are_the_plants() -> None:
    # the controller's defaults of the pin triangles and areas (what the machine's drawings
    # give) equal the backhoe plant's parameters: one machine
    plant = tomllib.loads((ROOT / "plant_fmu" / "backhoe" / "plant.toml").read_text())
    start = {v["name"]: v.get("start") for v in plant["variable"]}
    for c, keys in bh.MACHINE_DEFAULTS.items():
        for key, value in keys.items():
            assert start[f"{c}_{key}"] == pytest.approx(value), (c, key)


# ---- stability (eq 30) ------------------------------------------------------------------------


def one_cylinder(k_e: float, m_d: float, b_d: float) -> tuple[LoopParameters, TaskLoopParameters]:
    one = lambda v: np.array([[v]])  # noqa: E731
    stick = LoopParameters(m_d, b_d, 1e5, 0.22, 4.55, k_e, 300.0, dt_s=T, valve_lag_s=0.02)
    task = TaskLoopParameters(
        one(1.0),
        one(1.0),
        one(0.0),
        one(m_d),
        one(b_d),
        one(1e5),
        one(0.0),
        one(300.0),
        one(k_e),
        np.array([0.22]),
        np.array([4.55]),
        np.array([100.0]),
        np.array([15.0]),
        0.02,
        T,
        plant="pd",
    )
    return stick, task


@pytest.mark.parametrize(
    ("k_e", "m_d", "b_d"), [(2.5e5, 388.9, 1.61e4), (3.9e6, 388.9, 1.61e4), (2.5e5, 1.0, 1000.0)]
)
def test_one_cylinder_of_eq30_is_eq10(k_e: float, m_d: float, b_d: float) -> None:
    # J = 1, M_R = 0: det[I + Q A₁⁻¹ A₃] is 1 + L of eq 10; two independent constructions
    stick, task = one_cylinder(k_e, m_d, b_d)
    a, b = analyse(stick), analyse_task(task)
    assert (a.stable, a.encirclements) == (b.stable, b.encirclements)
    assert abs(b.dominant_pole) == pytest.approx(abs(a.dominant_pole), rel=1e-9)
    w = np.array([0.5, 20.0, 400.0])
    np.testing.assert_allclose(
        task_discrete_loop(task).response(w)[:, 0, 0], frequency_response(a.loop, w), rtol=1e-7
    )
    assert b.margins.gain == pytest.approx(a.margins.gain, rel=1e-5)


def backhoe_variants() -> list[TaskLoopParameters]:
    """The backhoe's loop at its digging pose with a few grounds and targets, both models."""
    import dataclasses

    _, spec, traj = spec_from(DIG)
    plant_toml = tomllib.loads((ROOT / "plant_fmu" / "backhoe" / "plant.toml").read_text())
    plant = {
        v["name"]: float(v["start"])
        for v in plant_toml["variable"]
        if v.get("causality") == "parameter"
    }
    from types import SimpleNamespace

    out = []
    for k_n, scale in [(2.5e5, 1.0), (1.2e7, 1.0), (2.5e5, 0.5)]:
        imp = spec.impedance
        s2 = dataclasses.replace(spec, impedance=dataclasses.replace(imp, m_d=imp.m_d * scale))
        scenario = SimpleNamespace(controller=s2, trajectory=traj, path=Path("x.toml"), name="x")
        for model_name in ("hydraulic", "pd"):
            p, _ = bh.loop_parameters(
                scenario, plant | {"ground_K_n_N_m": k_n}, (3.0, -0.02, -2.1), model_name
            )
            out.append(p)
    return out


def test_the_backhoe_encirclements_count_the_unstable_closed_loop_poles() -> None:
    # Z = N + P against the eigenvalues of the sampled closed loop; the set has stable and
    # unstable loops, and the loop lighter than the arm fails the condition with P > 0
    results = [analyse_task(p) for p in backhoe_variants()]
    assert all(r.consistent for r in results), [
        (r.encirclements, r.open_loop_unstable, r.closed_loop_unstable) for r in results
    ]
    assert {r.stable for r in results} == {True, False}
    light = results[4]
    assert not light.condition_holds
    assert light.open_loop_unstable > 0
    assert not light.stable
    assert results[0].condition_holds
    assert results[0].stable


def test_the_gain_margin_is_the_loop_factor_that_reaches_the_boundary() -> None:
    from controller.stability import task_discrete_loop

    p = backhoe_variants()[0]
    result = analyse_task(p)
    gm = result.margins.gain
    assert 1.0 < gm < 10.0
    loop = task_discrete_loop(p)
    for factor, n_unstable in [(0.97, 0), (1.03, 2)]:
        poles = loop.closed_loop_poles(factor * gm)
        assert int(np.sum(np.abs(poles) > 1.0)) == n_unstable, factor


# ---- against the co-simulation (the backhoe FMU over CAN, lockstep) ---------------------------


def test_eq12_dc_against_a_lockstep_run(tmp_path: Path) -> None:
    # the shipped dig: the tip settles where eq 12 in task space puts it
    from cosim_checks import run_lockstep

    from can_bridge.trace import TraceReader

    metrics = bh.run_metrics(TraceReader(run_lockstep("backhoe_dig", tmp_path)))
    assert metrics["eq 12 z(0) predicted mm"] == pytest.approx(-50.0 / 3.5, abs=0.5)
    assert abs(metrics["eq 12 z(0) error mm"]) < DC_TOLERANCE_MM
    assert abs(metrics["eq 12 x(0) error mm"]) < DC_TOLERANCE_MM
    assert metrics["eq 12 f_z(0) co-simulated N"] == pytest.approx(
        metrics["eq 12 f_z(0) predicted N"], rel=0.1
    )


#: How close the co-simulated steady state comes to eq 12's, mm (docs/stability.md).
DC_TOLERANCE_MM = 2.0


def test_analyze_stability_on_the_backhoe(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    from hilcan.cli import main

    png = tmp_path / "nyquist.png"
    assert main(["analyze", "stability", "backhoe_dig", "--png", str(png)]) == 0
    out = capsys.readouterr().out
    assert "condition M_D > J_R^-T D J_R^-1: holds" in out
    assert "verdict: STABLE" in out
    assert "with the valves' nonlinearities (describing function" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["analyze", "stability", "backhoe_dig", "--pose", "2.5,-0.02,-2.1", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["pose"]["x"] == pytest.approx([2.5, -0.02, -2.1])
    assert result["sampled"]["stable"] is True
    assert main(["analyze", "stability", "backhoe_dig", "--pose", "2.5,-0.02"]) == 1
    assert "--pose" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("name", "analysis", "linear"),
    [
        ("far-default", "stable", "stable"),  # the default design reaching out: GM 3.6 dB
        # stiff ground close in: a 58 Hz pair at |z| = 1.08 in the linear eq 30, which the
        # valves' overlap holds (the describing function; the oscillation the step excites
        # dies out within 3 s)
        ("near-kn-1.2e7", "stable", "unstable"),
        ("near-light", "unstable", "unstable"),  # M_D below the arm's inertia: the condition
        # a lightly damped target on stiff ground: with one amplitude on all three cylinders
        # and the friction at rest the describing function predicted a 15 Hz limit cycle;
        # each cylinder at its own amplitude (the critical locus's eigenvector) and its seal
        # friction at its own velocity, the loop settles, as the co-simulation does
        ("near-bd1500-kn4e6", "stable", "unstable"),
    ],
)
def test_the_eq30_verdict_agrees_with_the_lockstep_cosimulation(
    tmp_path: Path, name: str, analysis: str, linear: str
) -> None:
    from bench.stability import BACKHOE_SETS, check_backhoe

    row = check_backhoe(next(s for s in BACKHOE_SETS if s.name == name), tmp_path)
    assert row["analysis"] == analysis, row
    assert row["linear"] == linear, row
    if analysis == "stable":
        assert row["co-simulation"] == "settles", row
        assert row["tip drift mm"] < 1.0  # and where eq 12 puts it
    else:
        assert row["co-simulation"] in ("oscillates", "diverges"), row
    assert (row["condition"] == "holds") is (name != "near-light")
    assert row["agree"], row
