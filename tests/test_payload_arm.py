"""The payload arm FMU (Aghili's 16 kg payload on a UR10): its model is the URDF's, as
pinocchio's Python bindings read it; the wrist sensor's wrench is eq (2); why the paper's
Table I is not used."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from plant_fmu import fmu_path, load_plant
from plant_fmu.reference import read_reference, reference_path, simulate
from plant_fmu.runtime import PlantInstance

HERE = Path(__file__).parent
URDF = HERE.parent / "plant_fmu" / "payload_arm" / "payload_arm.urdf"
FMU = fmu_path("payload_arm")
DT = 0.002  # 500 Hz
TAU = [f"tau_{i}_N_m" for i in range(1, 7)]
WRENCH_IN = [f"f_ext_{a}_N" for a in "xyz"] + [f"m_ext_{a}_N_m" for a in "xyz"]
QDD = [f"qdd_{i}_rad_s2" for i in range(1, 7)]
SENSOR_TRUE = [f"fs_true_{a}_N" for a in "xyz"] + [f"ms_true_{a}_N_m" for a in "xyz"]
SENSOR = [f"fs_{a}_N" for a in "xyz"] + [f"ms_{a}_N_m" for a in "xyz"]
STATE = [f"q_{i}_rad" for i in range(1, 7)] + [f"qd_{i}_rad_s" for i in range(1, 7)]
#: The tool axis horizontal (the plant's default pose).
Q0 = np.array([0.0, -math.pi / 2, math.pi / 2, 0.0, math.pi / 2, 0.0])
G = 9.81
BOX_M = (0.612, 0.397, 0.300)  # the payload box, x y z of its frame (z = tool axis)


@pytest.fixture
def model() -> pin.Model:
    return pin.buildModelFromUrdf(str(URDF))


def init_params(q: np.ndarray, v: np.ndarray) -> dict[str, float]:
    out = {f"q_{i + 1}_init_rad": float(q[i]) for i in range(6)}
    return out | {f"qd_{i + 1}_init_rad_s": float(v[i]) for i in range(6)}


def start_inputs(tau: np.ndarray, wrench: np.ndarray) -> dict[str, float]:
    """Inputs through their start values, so the initial outputs see them."""
    return dict(zip(TAU, map(float, tau), strict=True)) | dict(
        zip(WRENCH_IN, map(float, wrench), strict=True)
    )


def outputs_at(params: dict, names: list[str]) -> np.ndarray:
    with PlantInstance(FMU, DT, [], names, params) as p:
        return np.array(p.outputs())


def payload_frame(model: pin.Model) -> pin.Frame:
    return model.frames[model.getFrameId("payload")]


# ---- the model is the URDF's ---------------------------------------------------------


def test_the_payload_is_the_papers_box(model: pin.Model) -> None:
    """16 kg; a uniform box of 0.612 x 0.397 x 0.300 m has I_p = diag(0.33, 0.62, 0.71)
    (to the paper's two decimals); its centre of mass 0.150 m along the tool axis."""
    inertia = model.frames[model.getFrameId("payload_mount")].inertia
    assert inertia.mass == 16.0
    a, b, c = BOX_M
    box = 16.0 / 12.0 * np.array([b * b + c * c, a * a + c * c, a * a + b * b])
    np.testing.assert_allclose(np.diag(inertia.inertia), box, atol=0.005)
    np.testing.assert_allclose(np.diag(inertia.inertia), [0.33, 0.62, 0.71], atol=1e-12)
    tool = model.frames[model.getFrameId("tool0")].placement
    offset = tool.actInv(payload_frame(model).placement)
    np.testing.assert_allclose(offset.translation, [0.0, 0.0, c / 2], atol=1e-12)
    np.testing.assert_allclose(offset.rotation, np.eye(3), atol=1e-12)


def test_plant_defaults_are_the_urdf_limits_and_friction(model: pin.Model) -> None:
    start = {v.name: v.start for v in load_plant("payload_arm").variables}
    for i in range(6):
        assert start[f"tau_max_{i + 1}_N_m"] == pytest.approx(model.effortLimit[i])
        assert start[f"viscous_{i + 1}_N_m_s_rad"] == pytest.approx(model.damping[i])
        assert start[f"q_{i + 1}_init_rad"] == pytest.approx(Q0[i])


def test_raised_torque_limits_hold_the_payload_where_the_ur10s_would_not(
    model: pin.Model,
) -> None:
    """The static torque of arm and payload at the default pose exceeds the UR10's own elbow
    limit (150 N.m) but not the raised one; over random poses the raised limits hold it."""
    data = model.createData()
    g0 = pin.computeGeneralizedGravity(model, data, Q0)
    assert abs(g0[2]) > 150.0  # the UR10's elbow limit
    assert np.all(np.abs(g0) < model.effortLimit)
    rng = np.random.default_rng(3)
    worst = np.zeros(6)
    for _ in range(300):
        q = rng.uniform(-math.pi, math.pi, 6)
        worst = np.maximum(worst, np.abs(pin.computeGeneralizedGravity(model, data, q)))
    assert np.all(worst < model.effortLimit), (worst, model.effortLimit)


def _pin_fext(model: pin.Model, wrench_c: np.ndarray) -> list[pin.Force]:
    frame = payload_frame(model)
    fext = [pin.Force.Zero() for _ in range(model.njoints)]
    fext[frame.parentJoint] = frame.placement.act(pin.Force(wrench_c))
    return fext


def test_forward_dynamics_equal_python_pinocchio_aba(model: pin.Model) -> None:
    """FMU joint accelerations = pinocchio.aba on the same URDF (payload a fixed body) with
    the viscous friction and the external wrench on the payload, within 1e-9."""
    data = model.createData()
    rng = np.random.default_rng(14)
    for _ in range(6):
        q = rng.uniform(-math.pi, math.pi, 6)
        v = rng.uniform(-1.5, 1.5, 6)
        tau = rng.uniform(-1.0, 1.0, 6) * model.effortLimit * 0.5
        wrench = rng.uniform(-30.0, 30.0, 6)
        params = init_params(q, v) | start_inputs(tau, wrench)
        qdd = outputs_at(params, QDD)
        expected = pin.aba(model, data, q, v, tau - model.damping * v, _pin_fext(model, wrench))
        np.testing.assert_allclose(qdd, expected, rtol=1e-9, atol=1e-9)


def test_sensor_wrench_is_eq_2_at_the_sensor(model: pin.Model) -> None:
    """f_s = f_ext - (I_p (a_C - g_C) + v_C x* I_p v_C), moved to the sensor frame: the
    payload's Newton-Euler equation (eq 2) from pinocchio's accelerations."""
    data = model.createData()
    frame = payload_frame(model)
    inertia = model.frames[model.getFrameId("payload_mount")].inertia
    tool = model.frames[model.getFrameId("tool0")].placement
    s_m_c = tool.actInv(frame.placement)
    rng = np.random.default_rng(2)
    for _ in range(4):
        q, v = rng.uniform(-math.pi, math.pi, 6), rng.uniform(-1.0, 1.0, 6)
        tau, wrench = rng.uniform(-40.0, 40.0, 6), rng.uniform(-20.0, 20.0, 6)
        params = init_params(q, v) | start_inputs(tau, wrench)
        got = outputs_at(params, SENSOR_TRUE)
        a = pin.aba(model, data, q, v, tau - model.damping * v, _pin_fext(model, wrench))
        pin.forwardKinematics(model, data, q, v, a)
        j = frame.parentJoint
        v_c = frame.placement.actInv(data.v[j])
        a_c = frame.placement.actInv(data.a[j])
        g_c = (data.oMi[j] * frame.placement).rotation.T @ model.gravity.linear
        a_gf = pin.Motion(a_c.linear - g_c, a_c.angular)
        on_payload = inertia * a_gf + v_c.cross(inertia * v_c)
        expected = s_m_c.act(pin.Force(wrench) - on_payload).vector
        np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-9)


def test_at_rest_with_the_tool_axis_horizontal_the_sensor_reads_the_weight() -> None:
    """Held still (the gravity torques), the sensor reads 16 kg x 9.81 = 156.96 N and
    156.96 N x 0.150 m = 23.54 N.m, within its noise; the truth exactly."""
    model = pin.buildModelFromUrdf(str(URDF))
    tau = pin.computeGeneralizedGravity(model, model.createData(), Q0)
    params = init_params(Q0, np.zeros(6)) | start_inputs(tau, np.zeros(6))
    out = ["tool_axis_z", *SENSOR_TRUE, *SENSOR, *STATE]
    with PlantInstance(FMU, DT, TAU, out, params) as p:
        p.set_inputs(list(tau))
        rows = []
        for _ in range(250):
            p.step()
            rows.append(p.outputs())
    y = np.array(rows)
    assert np.max(np.abs(y[:, 0])) < 1e-9  # the tool axis is horizontal
    true_f, true_m = y[:, 1:4], y[:, 4:7]
    np.testing.assert_allclose(np.linalg.norm(true_f, axis=1), 16.0 * G, rtol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(true_m, axis=1), 16.0 * G * 0.150, rtol=1e-9)
    sensed_f, sensed_m = y[:, 7:10], y[:, 10:13]
    sigma_f, sigma_m = 0.2, 0.02  # the plant's default noise
    assert abs(np.mean(np.linalg.norm(sensed_f, axis=1)) - 156.96) < 4 * sigma_f / math.sqrt(250)
    assert abs(np.mean(np.linalg.norm(sensed_m, axis=1)) - 23.544) < 4 * sigma_m / math.sqrt(250)
    np.testing.assert_allclose(np.std(sensed_f - true_f, axis=0), sigma_f, rtol=0.25)
    np.testing.assert_allclose(y[-1, 13:19], Q0, atol=1e-9)  # it held still


def test_noise_is_reproducible_from_its_seed() -> None:
    def run(seed: int) -> np.ndarray:
        with PlantInstance(FMU, DT, [], SENSOR, {"noise_seed": seed}) as p:
            rows = []
            for _ in range(20):
                p.step()
                rows.append(p.outputs())
        return np.array(rows)

    a, b, c = run(7), run(7), run(8)
    np.testing.assert_array_equal(a, b)
    assert np.max(np.abs(a - c)) > 0.01


def test_sensor_filter_is_second_order() -> None:
    """A force step on the payload held still: the reading follows the true wrench through
    the declared second-order response (300 Hz, damping 0.7), not at once."""
    model = pin.buildModelFromUrdf(str(URDF))
    tau = pin.computeGeneralizedGravity(model, model.createData(), Q0)
    params = init_params(Q0, np.zeros(6)) | start_inputs(tau, np.zeros(6))
    params |= {"force_noise_N": 0.0, "torque_noise_N_m": 0.0}
    with PlantInstance(FMU, 1e-4, [*TAU, "f_ext_z_N"], ["fs_z_N", "fs_true_z_N"], params) as p:
        before = p.outputs()[0]
        p.set_inputs([*tau, 10.0])
        y = []
        for _ in range(100):
            p.step()
            y.append(p.outputs())
    y = np.array(y)
    gap = (y[:, 1] - y[:, 0]) / (y[0, 1] - before)  # the share of the jump not yet read
    assert abs(y[0, 1] - before) > 1.0  # the truth jumps at once (less than 10 N: it moves)
    assert gap[1] > 0.8  # 0.2 ms after the step
    assert abs(gap[-1]) < 0.1  # 10 ms after it


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_motor_torque_saturates_at_the_limits(sign: float) -> None:
    out = [f"tau_motor_{i}_N_m" for i in range(1, 7)]
    params = start_inputs(sign * np.full(6, 5000.0), np.zeros(6))
    y = outputs_at(params, out)
    start = {v.name: v.start for v in load_plant("payload_arm").variables}
    np.testing.assert_allclose(y, [sign * start[f"tau_max_{i}_N_m"] for i in range(1, 7)])


def test_pulses_are_half_sines_one_axis_at_a_time() -> None:
    params = {"pulse_axes": 0b001001, "pulse_start_s": 0.1, "pulse_spacing_s": 0.5}
    out = ["f_applied_x_N", "m_applied_x_N_m", "f_applied_y_N"]
    with PlantInstance(FMU, DT, [], out, params) as p:
        rows = [p.outputs()]
        for _ in range(500):
            p.step()
            rows.append(p.outputs())
    y = np.array(rows)
    t = DT * np.arange(len(y))
    expect_f = np.where((t >= 0.1) & (t < 0.3), 40.0 * np.sin(np.pi * (t - 0.1) / 0.2), 0.0)
    expect_m = np.where((t >= 0.6) & (t < 0.8), 4.0 * np.sin(np.pi * (t - 0.6) / 0.2), 0.0)
    np.testing.assert_allclose(y[:, 0], expect_f, atol=1e-9)
    np.testing.assert_allclose(y[:, 1], expect_m, atol=1e-9)
    assert np.all(y[:, 2] == 0.0)
    assert np.sum(y[:, 0]) * DT == pytest.approx(2 * 40.0 * 0.2 / np.pi, rel=1e-3)  # 5.093 N s


# ---- the paper's Table I --------------------------------------------------------------

#: Aghili, Table I (link parameters of the unnamed arm): m, Ixx, Iyy, Izz, cx, cy, cz.
TABLE_I = {
    1: (27.31, 0.31, 0.38, 0.30, -0.140, -0.044, 0.170),
    2: (21.00, 0.35, 3.30, -0.490, -4.90, 0.000, 0.125),
    3: (10.00, 0.17, 2.60, 2.50, -0.401, 0.000, 0.030),
    4: (4.33, 0.035, 0.05, 0.02, -0.166, 0.079, 0.171),
    5: (4.02, 0.026, 0.04, 0.02, -0.162, -0.009, 0.204),
    6: (1.59, 0.01, 0.01, 0.003, 0.000, 0.000, 0.220),
}


def physical_problems(row: tuple[float, ...]) -> list[str]:
    """Why a row is not the inertia of a rigid body: positive principal moments obeying the
    triangle inequality, and a centre of mass within reach of a link (2 m)."""
    m, ixx, iyy, izz, *c = row
    out = []
    moments = (ixx, iyy, izz)
    if m <= 0.0 or min(moments) <= 0.0:
        out.append("non-positive moment")
    for k in range(3):
        if moments[k] > moments[(k + 1) % 3] + moments[(k + 2) % 3]:
            out.append("triangle inequality")
    if math.hypot(*c) > 2.0:
        out.append("centre of mass out of reach")
    return out


def test_table_i_link_2_is_not_a_physical_inertia_the_others_are() -> None:
    """The README's reason for not using Table I: link 2 has I_zz = -0.490 < 0, I_yy = 3.30 >
    I_xx + I_zz, c_x = -4.90 m; every other row is a possible rigid body. pinocchio agrees
    (it refuses link 2's inertia: "The 3d inertia should be positive")."""
    found = {n: physical_problems(row) for n, row in TABLE_I.items()}
    assert set(found[2]) == {
        "non-positive moment",
        "triangle inequality",
        "centre of mass out of reach",
    }
    assert all(not found[n] for n in (1, 3, 4, 5, 6)), found
    # a mass distribution's second moment about its centre, tr(I)/2 - I, is positive
    # semi-definite; link 2's is not, and pinocchio refuses its pseudo-inertia
    for n, (m, ixx, iyy, izz, *c) in TABLE_I.items():
        inertia = np.diag([ixx, iyy, izz])
        second_moment = 0.5 * np.trace(inertia) * np.eye(3) - inertia
        assert (np.min(np.linalg.eigvalsh(second_moment)) < 0.0) == (n == 2)
        if n == 2:
            with pytest.raises(RuntimeError, match="positive"):
                pin.Inertia(m, np.array(c), inertia)
        else:
            body = pin.Inertia(m, np.array(c), inertia)
            assert np.min(np.linalg.eigvalsh(pin.PseudoInertia.FromInertia(body).toMatrix())) > 0


# ---- reference result ------------------------------------------------------------------


def test_reference_result_regression() -> None:
    header, data = read_reference(reference_path("payload_arm"))
    assert data.shape[0] > 200
    result = simulate("payload_arm", header, data, DT)
    for n, name in enumerate(header):
        scale = max(np.max(np.abs(data[:, n])), 1e-12)
        np.testing.assert_allclose(
            result[:, n], data[:, n], rtol=1e-6, atol=1e-6 * scale, err_msg=name
        )


def test_pose_outputs_are_the_payload_frame_of_the_urdf(model: pin.Model) -> None:
    data = model.createData()
    rng = np.random.default_rng(5)
    for _ in range(3):
        q = rng.uniform(-math.pi, math.pi, 6)
        y = outputs_at(init_params(q, np.zeros(6)), ["p_x_m", "p_y_m", "p_z_m", *AXIS])
        pin.framesForwardKinematics(model, data, q)
        pose = data.oMf[model.getFrameId("payload")]
        np.testing.assert_allclose(y[:3], pose.translation, atol=1e-12)
        np.testing.assert_allclose(y[3:], pose.rotation[:, 2], atol=1e-12)


AXIS = ["tool_axis_x", "tool_axis_y", "tool_axis_z"]


def test_the_sensor_starts_settled_at_the_held_weight_whatever_the_start_torques() -> None:
    """Before the drives take over (torques 0: the arm would fall) the reading starts at the
    wrench of the arm held at rest, the weight; the truth is the falling arm's."""
    params = init_params(Q0, np.zeros(6)) | {"force_noise_N": 0.0, "torque_noise_N_m": 0.0}
    y = outputs_at(params, [*SENSOR, *SENSOR_TRUE])
    assert np.linalg.norm(y[:3]) == pytest.approx(16.0 * G, rel=1e-9)
    assert np.linalg.norm(y[3:6]) == pytest.approx(16.0 * G * 0.150, rel=1e-9)
    assert np.linalg.norm(y[6:9]) < 0.5 * 16.0 * G  # falling, the payload weighs less
