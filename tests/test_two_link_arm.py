"""The two-link arm FMU (Lanzon & Richards): its model is the URDF's, as pinocchio's Python
bindings read it; physics checks; the stiff-contact sub-step scheme."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from hilcan.errors import FmuError
from plant_fmu import fmu_path, load_plant
from plant_fmu.reference import read_reference, reference_path, simulate
from plant_fmu.runtime import PlantInstance

HERE = Path(__file__).parent
URDF = HERE.parent / "plant_fmu" / "two_link_arm" / "two_link_arm.urdf"
FMU = fmu_path("two_link_arm")
DT = 0.004  # 250 Hz, section 6.1
INPUTS = ["tau_1_N_m", "tau_2_N_m"]
STATE = ["q_1_rad", "q_2_rad", "qd_1_rad_s", "qd_2_rad_s"]
NO_FRICTION = {"viscous_1_N_m_s_rad": 0.0, "viscous_2_N_m_s_rad": 0.0}
NO_FRICTION |= {"coulomb_1_N_m": 0.0, "coulomb_2_N_m": 0.0}
FAR = {"surface_x_m": 10.0}  # the surface out of reach
NO_STOPS = {"stop_stiffness_N_m_rad": 0.0, "stop_damping_N_m_s_rad": 0.0}  # joints turn freely


@pytest.fixture
def model() -> pin.Model:
    return pin.buildModelFromUrdf(str(URDF))


def link_lengths(model: pin.Model) -> tuple[float, float]:
    """Shoulder-elbow and elbow-tip distances, read from the URDF by pinocchio."""
    l1 = float(np.linalg.norm(model.jointPlacements[2].translation))
    l2 = float(np.linalg.norm(model.frames[model.getFrameId("end_effector")].placement.translation))
    return l1, l2


def ik(model: pin.Model, x: float, y: float) -> np.ndarray:
    """Elbow-positive inverse kinematics of the planar 2R arm."""
    l1, l2 = link_lengths(model)
    q2 = math.acos((x * x + y * y - l1 * l1 - l2 * l2) / (2 * l1 * l2))
    q1 = math.atan2(y, x) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
    return np.array([q1, q2])


def jacobian_xy(model: pin.Model, data: pin.Data, q: np.ndarray) -> np.ndarray:
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    fid = model.getFrameId("end_effector")
    return pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)[:2]


def init_params(q: np.ndarray, v: np.ndarray) -> dict[str, float]:
    return {
        "q_1_init_rad": q[0],
        "q_2_init_rad": q[1],
        "qd_1_init_rad_s": v[0],
        "qd_2_init_rad_s": v[1],
    }


def run(
    params: dict, tau: tuple[float, float], duration_s: float, outputs: list[str], step_s=DT
) -> np.ndarray:
    n = round(duration_s / step_s)
    y = np.empty((n + 1, len(outputs)))
    with PlantInstance(FMU, step_s, INPUTS, outputs, params) as p:
        p.set_inputs(list(tau))
        y[0] = p.outputs()
        for k in range(n):
            p.step()
            y[k + 1] = p.outputs()
    return y


# ---- the model is the URDF's ------------------------------------------------


def test_urdf_reproduces_the_paper_arm(model: pin.Model) -> None:
    """Section 6.1: link 1 is 300 mm and 484 g, link 2 is 270 mm and 260 g."""
    l1, l2 = link_lengths(model)
    assert (l1, l2) == pytest.approx((0.300, 0.270), abs=1e-12)
    assert [model.inertias[j].mass for j in (1, 2)] == pytest.approx([0.484, 0.260], abs=1e-12)
    # distributed: the centres of mass are not at the link ends (section 6.2)
    assert 0.3 * l1 < model.inertias[1].lever[0] < 0.9 * l1
    assert 0.3 * l2 < model.inertias[2].lever[0] < 0.9 * l2


def test_plant_defaults_are_the_urdf_limits_and_friction(model: pin.Model) -> None:
    start = {v.name: v.start for v in load_plant("two_link_arm").variables}
    for i in (1, 2):
        assert start[f"tau_max_{i}_N_m"] == pytest.approx(model.upperEffortLimit[i - 1])
        assert start[f"viscous_{i}_N_m_s_rad"] == pytest.approx(model.damping[i - 1])
        assert start[f"coulomb_{i}_N_m"] == pytest.approx(model.upperDryFrictionLimit[i - 1])
        lo, hi = model.lowerPositionLimit[i - 1], model.upperPositionLimit[i - 1]
        assert lo < start[f"q_{i}_init_rad"] < hi


@pytest.mark.parametrize("tilt", [0.0, math.pi / 2, 0.7])
def test_forward_dynamics_equal_python_pinocchio_aba(model: pin.Model, tilt: float) -> None:
    """FMU joint accelerations = pinocchio.aba on the same URDF within 1e-9, at random
    states, friction on, no contact."""
    data = model.createData()
    model.gravity.linear = np.array([0.0, -9.81 * math.sin(tilt), -9.81 * math.cos(tilt)])
    rng = np.random.default_rng(6)
    for _ in range(8):
        q = rng.uniform(model.lowerPositionLimit, model.upperPositionLimit) * 0.95
        v = rng.uniform(-4.0, 4.0, 2)
        tau = rng.uniform(-1.0, 1.0, 2)
        params = init_params(q, v) | FAR | {"tilt_rad": tilt}
        out = ["qdd_1_rad_s2", "qdd_2_rad_s2", "tau_friction_1_N_m", "tau_friction_2_N_m"]
        with PlantInstance(FMU, DT, INPUTS, out, params | _start_torques(tau)) as p:
            qdd1, qdd2, f1, f2 = p.outputs()
        eps = 0.01
        friction = model.upperDryFrictionLimit * np.tanh(v / eps) + model.damping * v
        assert [f1, f2] == pytest.approx(friction, rel=1e-12, abs=1e-15)
        expected = pin.aba(model, data, q, v, tau - friction)
        np.testing.assert_allclose([qdd1, qdd2], expected, rtol=1e-9, atol=1e-9)


def _start_torques(tau: np.ndarray) -> dict[str, float]:
    """Inputs are set through their start values so the initial outputs see them."""
    return {"tau_1_N_m": float(tau[0]), "tau_2_N_m": float(tau[1])}


def test_contact_force_enters_through_the_jacobian_transpose(model: pin.Model) -> None:
    data = model.createData()
    q = ik(model, 0.402, 0.03)  # 2 mm inside the surface x_1 >= 0 at x = 0.40 m
    v = np.array([0.4, -0.3])
    params = init_params(q, v) | NO_FRICTION | {"k_env_N_m": 2e4, "b_env_N_s_m": 3.0}
    out = ["qdd_1_rad_s2", "qdd_2_rad_s2", "F_1_N", "x_1_m", "xd_1_m_s", "ee_x_m", "ee_y_m"]
    with PlantInstance(FMU, DT, INPUTS, out, params) as p:
        qdd1, qdd2, f1, x1, xd1, ex, ey = p.outputs()
    jac = jacobian_xy(model, data, q)
    assert (ex, ey) == pytest.approx((0.402, 0.03), abs=1e-12)
    assert x1 == pytest.approx(0.002, abs=1e-12)
    assert xd1 == pytest.approx((jac @ v)[0], rel=1e-12)
    assert f1 == pytest.approx(-2e4 * x1 - 3.0 * xd1, rel=1e-12)
    expected = pin.aba(model, data, q, v, jac.T @ np.array([f1, 0.0]))
    np.testing.assert_allclose([qdd1, qdd2], expected, rtol=1e-9, atol=1e-9)


# ---- physics ------------------------------------------------------------------


def test_free_swing_conserves_energy_with_friction_off(model: pin.Model) -> None:
    data = model.createData()
    q0 = np.array([0.2, 1.0])
    params = init_params(q0, np.array([3.0, -5.0])) | NO_FRICTION | FAR | NO_STOPS
    y = run(params, (0.0, 0.0), 3.0, STATE)
    energy = np.array([pin.computeKineticEnergy(model, data, r[:2], r[2:]) for r in y])
    assert np.ptp(y[:, 1]) > 1.0  # it swung
    assert np.max(np.abs(energy / energy[0] - 1.0)) < 2e-3


def test_friction_dissipates_energy(model: pin.Model) -> None:
    data = model.createData()
    params = init_params(np.array([0.2, 1.0]), np.array([3.0, -5.0])) | FAR | NO_STOPS
    y = run(params, (0.0, 0.0), 3.0, STATE)
    energy = np.array([pin.computeKineticEnergy(model, data, r[:2], r[2:]) for r in y])
    assert np.all(np.diff(energy) <= 1e-9 * energy[0])
    assert energy[-1] < 0.5 * energy[0]


def test_horizontal_arm_feels_no_gravity_and_vertical_arm_holds_with_gravity_torque(
    model: pin.Model,
) -> None:
    """The paper's arm slides on a table (horizontal: the default); tilted vertical, it
    stands still only under pinocchio's gravity torque."""
    q0 = np.array([0.4, 0.9])
    y = run(init_params(q0, np.zeros(2)) | FAR, (0.0, 0.0), 1.0, STATE)
    np.testing.assert_allclose(y[-1], [*q0, 0, 0], atol=1e-12)
    vertical = {"tilt_rad": math.pi / 2}
    y = run(init_params(q0, np.zeros(2)) | FAR | vertical, (0.0, 0.0), 0.3, STATE)
    assert y[-1, 0] < q0[0] - 0.05  # falls
    model.gravity.linear = np.array([0.0, -9.81, 0.0])
    g = pin.computeGeneralizedGravity(model, model.createData(), q0)
    y = run(init_params(q0, np.zeros(2)) | FAR | vertical | NO_FRICTION, tuple(g), 1.0, STATE)
    np.testing.assert_allclose(y[-1], [*q0, 0, 0], atol=1e-9)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_motor_torque_saturates_at_the_limits(sign: float) -> None:
    out = ["tau_motor_1_N_m", "tau_motor_2_N_m"]
    y = run(FAR, (sign * 10.0, sign * 0.5), DT, out)
    assert y[-1] == pytest.approx([sign * 3.0, sign * 0.5])
    y = run(FAR | {"tau_max_2_N_m": 0.2}, (sign * 1.0, sign * 0.5), DT, out)
    assert y[-1] == pytest.approx([sign * 1.0, sign * 0.2])


# ---- stiff contact: the sub-step scheme ----------------------------------------


def _energy(model, data, y, k, tau=(0.0, 0.0)) -> np.ndarray:
    """Kinetic + contact spring + the potential of constant joint torques (-tau . q)."""
    e = []
    for r in y:
        q, v, pen = r[:2], r[2:4], r[4:6]
        e.append(
            pin.computeKineticEnergy(model, data, q, v)
            + 0.5 * k * float(pen @ pen)
            - float(np.dot(tau, q))
        )
    return np.array(e)


@pytest.mark.parametrize("k", [1e4, 1e6, 1e7])
def test_impact_at_one_metre_per_second_is_bounded_and_never_gains_energy(
    model: pin.Model, k: float
) -> None:
    """Section 5 crosses x_r = 0 at 1 m/s. Undamped, frictionless impact: the energy never
    grows, the penetration stays within the energy bound, and the arm bounces back."""
    data = model.createData()
    q = ik(model, 0.39, 0.0)
    jac = jacobian_xy(model, data, q)
    v = np.linalg.solve(jac, [1.0, 0.0])  # 1 m/s along the normal, 10 mm from the surface
    params = init_params(q, v) | NO_FRICTION | {"k_env_N_m": k, "b_env_N_s_m": 0.0}
    out = [*STATE, "penetration_1_m", "penetration_2_m", "xd_1_m_s", "F_1_N"]
    y = run(params, (0.0, 0.0), 0.05, out, step_s=1e-4)
    energy = _energy(model, data, y, k)
    assert np.max(energy) <= energy[0] * (1 + 1e-3)
    pen_max = np.max(y[:, 4])
    assert 0.0 < pen_max <= math.sqrt(2 * energy[0] / k) * 1.01
    assert y[-1, 6] < 0.0  # left the surface again
    assert y[-1, 7] == 0.0
    # The implicit contact spring dissipates O((omega dt)^2) per sub-step: a resolved contact
    # (1e4 N/m, omega dt ~ 0.02) loses a few per cent per impact, a 1e7 N/m one most of it.
    if k == 1e4:
        assert energy[-1] > 0.95 * energy[0]


@pytest.mark.parametrize("k", [1e4, 1e7])
def test_push_into_a_corner_comes_to_rest_at_force_over_stiffness(
    model: pin.Model, k: float
) -> None:
    """Both surfaces of section 5; constant torques push the end effector from rest into the
    corner. It stays bounded, its energy does not grow, and it rests with each contact force
    F_i = -k x_i, the statics J^T F = -tau of pinocchio, read by the gauges."""
    data = model.createData()
    q0 = ik(model, 0.392, -0.006)
    f_des = np.array([-2.0, -1.5])
    tau = -jacobian_xy(model, data, ik(model, 0.4, 0.0)).T @ f_des
    params = init_params(q0, np.zeros(2)) | {"k_env_N_m": k, "surface_2_enabled": True}
    out = [*STATE, "penetration_1_m", "penetration_2_m", "x_1_m", "x_2_m"]
    out += ["F_1_N", "F_2_N", "F_1_gauge_N", "F_2_gauge_N", "contact_1", "contact_2"]
    y = run(params, tuple(tau), 3.0, out)
    energy = _energy(model, data, y, k, tau)
    assert np.all(np.diff(energy) <= 1e-6 * np.max(np.abs(energy)))
    assert np.max(y[:, 4:6]) < 5e-3
    q, v = y[-1, :2], y[-1, 2:4]
    x, f, gauge = y[-1, 6:8], y[-1, 8:10], y[-1, 10:12]
    assert np.max(np.abs(v)) < 1e-6
    assert y[-1, 12] == 1.0
    assert y[-1, 13] == 1.0
    np.testing.assert_allclose(f, -k * x, rtol=1e-6)
    np.testing.assert_allclose(f, -np.linalg.solve(jacobian_xy(model, data, q).T, tau), rtol=1e-4)
    np.testing.assert_allclose(gauge, f, rtol=1e-3)
    np.testing.assert_allclose(f, f_des, rtol=0.02)  # rests where it was aimed


def test_communication_step_does_not_change_the_trajectory() -> None:
    """Sub-steps of 1e-4 s either way: 1 ms and 4 ms steps agree at the shared instants."""
    params = {"k_env_N_m": 1e6, "q_1_init_rad": -0.9, "qd_1_init_rad_s": 2.0}
    y1 = run(params, (0.5, 0.2), 0.4, STATE, step_s=0.001)
    y4 = run(params, (0.5, 0.2), 0.4, STATE, step_s=0.004)
    np.testing.assert_allclose(y1[::4], y4, rtol=0, atol=1e-10)


def test_initial_angle_outside_the_urdf_limits_fails_with_reason() -> None:
    with pytest.raises(FmuError) as exc:
        PlantInstance(FMU, DT, INPUTS, ["q_1_rad"], {"q_2_init_rad": 3.0})
    assert exc.value.function == "fmi2ExitInitializationMode"
    assert "q_2_init_rad" in str(exc.value)


# ---- reference result ----------------------------------------------------------


def test_reference_result_regression() -> None:
    header, data = read_reference(reference_path("two_link_arm"))
    assert data.shape[0] > 500
    result = simulate("two_link_arm", header, data, DT)
    for n, name in enumerate(header):
        scale = max(np.max(np.abs(data[:, n])), 1e-12)
        np.testing.assert_allclose(
            result[:, n], data[:, n], rtol=1e-6, atol=1e-6 * scale, err_msg=name
        )
    assert data[:, header.index("contact_1")].max() == 1.0  # the program reaches the surface
