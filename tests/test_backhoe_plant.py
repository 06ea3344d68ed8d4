"""The backhoe FMU (boom, stick, bucket of a mini excavator, Salcudean et al. section 4): its
multibody is the URDF's as pinocchio's Python bindings read it; its cylinders drive the joints
through their pin triangles (J_c of eq 16); holding pressures balance gravity; the ground is
eq 26; the shared cylinder component leaves the stick-cylinder plant unchanged; the protocol
fits the bus."""

from __future__ import annotations

import csv
import math
import zipfile
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu

from can_bridge.protocol import bus_load, load_protocol
from hilcan.errors import FmuError
from plant_fmu import fmu_path, load_plant
from plant_fmu.reference import read_reference, reference_path, simulate
from plant_fmu.runtime import PlantInstance

HERE = Path(__file__).parent
URDF = HERE.parent / "plant_fmu" / "backhoe" / "backhoe.urdf"
FMU = fmu_path("backhoe")
DT = 1.0 / 300.0
CYL = ("boom", "stick", "bucket")
JOINTS = ("boom_pivot", "stick_pivot", "bucket_pivot")
U = [f"{c}_u_V" for c in CYL]
Q = [f"{c}_q_rad" for c in CYL]
QD = [f"{c}_qd_rad_s" for c in CYL]
QDD = [f"{c}_qdd_rad_s2" for c in CYL]
TAU = [f"{c}_tau_N_m" for c in CYL]
START = {v.name: v.start for v in load_plant("backhoe").variables}


@pytest.fixture(scope="module")
def model() -> pin.Model:
    return pin.buildModelFromUrdf(str(URDF))


def param(name: str, params: dict[str, float] | None = None) -> float:
    return float((params or {}).get(name, START[name]))


def areas(c: str) -> tuple[float, float]:
    bore, rod = param(f"{c}_bore_diameter_m"), param(f"{c}_rod_diameter_m")
    a = math.pi / 4 * bore**2
    return a, a - math.pi / 4 * rod**2


def pin_length(model: pin.Model, i: int, q: np.ndarray) -> float:
    """Pin-to-pin length of cylinder i at the configuration q, from pinocchio's kinematics:
    the base pin is fixed in the joint's frame at zero angle (its parent's placement times the
    joint placement), the rod pin in the joint's own frame (README, pin triangle geometry)."""
    data = model.createData()
    pin.forwardKinematics(model, data, q)
    c = CYL[i]
    j = model.getJointId(JOINTS[i])
    parent = model.parents[j]
    base_frame = data.oMi[parent] * model.jointPlacements[j]
    base = base_frame.act(np.array([param(f"{c}_base_pin_x_m"), 0.0, param(f"{c}_base_pin_z_m")]))
    rod = data.oMi[j].act(np.array([param(f"{c}_rod_pin_x_m"), 0.0, param(f"{c}_rod_pin_z_m")]))
    return float(np.linalg.norm(base - rod))


def dl_dq(model: pin.Model, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """dL_i/dq_i by a central finite difference of the pin geometry."""
    out = np.empty(3)
    for i in range(3):
        dq = np.zeros(3)
        dq[i] = h
        out[i] = (pin_length(model, i, q + dq) - pin_length(model, i, q - dq)) / (2 * h)
    return out


def init_params(q: np.ndarray, v: np.ndarray | None = None) -> dict[str, float]:
    out = {f"{c}_q_init_rad": float(q[i]) for i, c in enumerate(CYL)}
    if v is not None:
        out |= {f"{c}_qd_init_rad_s": float(v[i]) for i, c in enumerate(CYL)}
    return out


def random_pose(rng: np.random.Generator, model: pin.Model) -> np.ndarray:
    """A configuration inside every cylinder's stroke (the URDF limits, 0.05 rad inside)."""
    return rng.uniform(model.lowerPositionLimit + 0.05, model.upperPositionLimit - 0.05)


# ---- the FMU is standard ---------------------------------------------------------------


def test_fmpy_validate_reports_no_problems() -> None:
    assert validate_fmu(str(FMU)) == []


def test_the_shared_cylinder_source_ships_in_both_hydraulic_fmus() -> None:
    """One component, not copies: both FMUs list hc_cylinder.c among their sources and ship the
    same bytes; the stick cylinder's own model no longer holds the hydraulics."""
    shipped = []
    for name in ("stick_cylinder", "backhoe"):
        md = read_model_description(str(fmu_path(name)))
        assert "hc_cylinder.c" in md.buildConfigurations[0].sourceFileSets[0].sourceFiles
        with zipfile.ZipFile(fmu_path(name)) as z:
            shipped.append((z.read("sources/hc_cylinder.c"), z.read("sources/hc_cylinder.h")))
    assert shipped[0] == shipped[1]
    stick_model = (load_plant("stick_cylinder").folder / "model.c").read_text()
    assert "sqrt(" not in stick_model  # the orifice equation
    assert "tanh(" not in stick_model  # the seal friction


def test_the_stick_cylinder_is_unchanged_by_the_shared_component() -> None:
    """reference.csv was written (10 significant digits) by the stick cylinder's own hydraulics,
    before they became the shared component; replayed now, every value prints the same."""
    path = reference_path("stick_cylinder")
    header, data = read_reference(path)
    result = simulate("stick_cylinder", header, data, DT)
    with path.open(newline="") as f:
        rows = list(csv.reader(f))[1:]
    differ = [
        (k, header[n], rows[k][n], f"{result[k, n]:.10g}")
        for k in range(len(rows))
        for n in range(len(header))
        if f"{result[k, n]:.10g}" != rows[k][n]
    ]
    assert differ == []


# ---- the multibody is the URDF's ---------------------------------------------------------


def test_forward_dynamics_equal_python_pinocchio_aba(model: pin.Model) -> None:
    """At random states (ground off), the FMU's joint accelerations are pinocchio.aba on the
    same URDF with the cylinders' joint torques, within 1e-9, and rnea gives those torques back;
    also along a motion with the valves open."""
    data = model.createData()
    rng = np.random.default_rng(15)
    worst = 0.0
    for _ in range(6):
        q, v = random_pose(rng, model), rng.uniform(-0.3, 0.3, 3)
        with PlantInstance(
            FMU, DT, U, [*Q, *QD, *QDD, *TAU], init_params(q, v) | {"ground_enabled": False}
        ) as p:
            for k in range(40):
                y = np.array(p.outputs())
                qk, vk, qdd, tau = y[0:3], y[3:6], y[6:9], y[9:12]
                if k == 0:
                    np.testing.assert_array_equal(qk, q)
                expected = pin.aba(model, data, qk, vk, tau)
                worst = max(worst, float(np.max(np.abs(qdd - expected))))
                np.testing.assert_allclose(qdd, expected, rtol=1e-9, atol=1e-9)
                np.testing.assert_allclose(
                    pin.rnea(model, data, qk, vk, qdd), tau, rtol=1e-9, atol=1e-6
                )
                p.set_inputs(list(rng.uniform(-4.0, 4.0, 3)))
                p.step()
    assert worst < 1e-9


def test_tip_outputs_are_the_bucket_tip_frame_of_the_urdf(model: pin.Model) -> None:
    data = model.createData()
    rng = np.random.default_rng(3)
    tip = model.getFrameId("bucket_tip")
    for _ in range(4):
        q, v = random_pose(rng, model), rng.uniform(-0.3, 0.3, 3)
        names = ["tip_x_m", "tip_z_m", "tip_angle_rad", "tip_xd_m_s", "tip_zd_m_s"]
        with PlantInstance(FMU, DT, [], names, init_params(q, v)) as p:
            x, z, angle, xd, zd = p.outputs()
        pin.framesForwardKinematics(model, data, q)
        pos = data.oMf[tip].translation
        J = pin.computeFrameJacobian(model, data, q, tip, pin.LOCAL_WORLD_ALIGNED)
        np.testing.assert_allclose([x, z], pos[[0, 2]], atol=1e-12)
        np.testing.assert_allclose([xd, zd], (J @ v)[[0, 2]], atol=1e-12)
        rot = data.oMf[tip].rotation  # x of the bucket line: (cos angle, 0, sin angle)
        np.testing.assert_allclose(rot[[0, 2], 0], [math.cos(angle), math.sin(angle)], atol=1e-12)


# ---- pin triangles (J_c of eq 16) ----------------------------------------------------------


def test_j_c_is_the_inverse_of_the_pin_geometrys_finite_difference(model: pin.Model) -> None:
    """J_c = dq/dl: its inverse is dL/dq of the pin geometry, by a central difference of pin
    positions computed with pinocchio; the extension is L - L0 and its rate dL/dq * qdot."""
    rng = np.random.default_rng(7)
    names = [f"{c}_{s}" for s in ("J_c_rad_m", "extension_m", "velocity_m_s") for c in CYL]
    for _ in range(8):
        q, v = random_pose(rng, model), rng.uniform(-0.3, 0.3, 3)
        with PlantInstance(FMU, DT, [], names, init_params(q, v)) as p:
            y = np.array(p.outputs())
        jc, ext, vel = y[0:3], y[3:6], y[6:9]
        fd = dl_dq(model, q)
        np.testing.assert_allclose(1.0 / jc, fd, rtol=1e-7, atol=1e-9)
        lengths = [pin_length(model, i, q) for i in range(3)]
        l0 = [param(f"{c}_retracted_length_m") for c in CYL]
        np.testing.assert_allclose(ext, np.array(lengths) - l0, atol=1e-12)
        np.testing.assert_allclose(vel, fd * v, rtol=1e-7, atol=1e-9)
    # extending the boom cylinder raises the boom; the stick and bucket ones curl in
    assert 1.0 / jc[0] > 0
    assert 1.0 / jc[1] < 0
    assert 1.0 / jc[2] < 0


def test_the_urdf_joint_limits_are_the_range_of_the_strokes(model: pin.Model) -> None:
    """Each cylinder's stroke, through its pin triangle, spans its joint's URDF limits (rounded
    outwards by at most 0.015 rad)."""
    for i, c in enumerate(CYL):
        q = np.array([START[f"{n}_q_init_rad"] for n in CYL])
        lo, hi = model.lowerPositionLimit[i], model.upperPositionLimit[i]
        grid = np.linspace(lo - 0.02, hi + 0.02, 2001)
        ext = []
        for qi in grid:
            q[i] = qi
            ext.append(pin_length(model, i, q) - param(f"{c}_retracted_length_m"))
        inside = grid[(np.array(ext) >= 0.0) & (np.array(ext) <= param(f"{c}_stroke_m"))]
        assert lo <= inside.min() <= lo + 0.015, c
        assert hi - 0.015 <= inside.max() <= hi, c


def test_a_pose_outside_the_stroke_fails_at_initialization_with_reason() -> None:
    with pytest.raises(FmuError) as exc:
        PlantInstance(FMU, DT, U, Q, {"stick_q_init_rad": -0.3})
    assert exc.value.function == "fmi2ExitInitializationMode"
    assert "stick_q_init_rad" in str(exc.value)
    with pytest.raises(FmuError, match="bucket_rod_diameter_m"):
        PlantInstance(FMU, DT, U, Q, {"bucket_rod_diameter_m": 0.08})


# ---- statics: holding pressures balance gravity ----------------------------------------------


def hydraulic_forces(y: np.ndarray) -> np.ndarray:
    """p_A A_bore - p_B A_rod per cylinder, from the pressure outputs (A then B)."""
    return np.array([y[i] * areas(c)[0] - y[3 + i] * areas(c)[1] for i, c in enumerate(CYL)])


def test_held_pressures_balance_gravity_after_a_move(model: pin.Model) -> None:
    """Move all three cylinders, close the valves and let the backhoe settle: the chamber
    pressures then hold it, p_A A_bore - p_B A_rod = (J_c^T g(q))_i, g from pinocchio's rnea
    and J_c from the pin geometry (eq 19 at rest, above the ground)."""
    data = model.createData()
    pressures = [f"{c}_p_A_Pa" for c in CYL] + [f"{c}_p_B_Pa" for c in CYL]
    with PlantInstance(FMU, DT, U, [*Q, *QD, *pressures], {"ground_enabled": False}) as p:
        start = np.array(p.outputs())
        p.set_inputs([3.0, -3.0, 3.0])
        for _ in range(round(0.6 / DT)):
            p.step()
        p.set_inputs([0.0, 0.0, 0.0])
        for _ in range(round(4.0 / DT)):
            p.step()
        y = np.array(p.outputs())
    q, qd = y[0:3], y[3:6]
    assert np.max(np.abs(q - start[0:3])) > 0.05  # it moved
    assert np.max(np.abs(qd)) < 1e-3  # and settled
    g = pin.rnea(model, data, q, np.zeros(3), np.zeros(3))
    f_hold = g / dl_dq(model, q)
    np.testing.assert_allclose(hydraulic_forces(y[6:12]), f_hold, rtol=0.01, atol=50.0)


def test_the_initial_pose_is_held_with_closed_valves(model: pin.Model) -> None:
    data = model.createData()
    pressures = [f"{c}_p_A_Pa" for c in CYL] + [f"{c}_p_B_Pa" for c in CYL]
    q0 = np.array([0.2, -1.2, -0.5])
    params = init_params(q0) | {"ground_enabled": False}  # this pose has the tip below z = 0
    with PlantInstance(FMU, DT, U, [*Q, *pressures], params) as p:
        y0 = np.array(p.outputs())
        for _ in range(round(1.0 / DT)):
            p.step()
        y = np.array(p.outputs())
    np.testing.assert_allclose(y[0:3], q0, atol=1e-9)
    g = pin.rnea(model, data, q0, np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(hydraulic_forces(y0[3:9]), g / dl_dq(model, q0), rtol=1e-6)
    assert min(y0[3:9]) >= START["p_init_min_Pa"] - 1e-6


# ---- the ground (eq 26) ------------------------------------------------------------------------


def test_ground_force_is_eq_26_and_enters_as_j_transpose(model: pin.Model) -> None:
    """With the tip 2 cm below the ground line at rest, f_z = K_e d, f_x = 0; the joint
    accelerations are those of the multibody under tau + J_R^T f_xe (eq 16); with a ground mass
    M_e, (M + J^T M_e J) qdd = tau - g + J^T f_kb."""
    data = model.createData()
    q = np.array([START[f"{c}_q_init_rad"] for c in CYL])
    tip = model.getFrameId("bucket_tip")
    pin.framesForwardKinematics(model, data, q)
    z_tip = data.oMf[tip].translation[2]
    names = [*QDD, *TAU, "ground_force_x_N", "ground_force_z_N", "ground_penetration_m"]
    base = {"ground_z_m": z_tip + 0.02}
    with PlantInstance(FMU, DT, [], [*names, "contact"], base) as p:
        y = np.array(p.outputs())
    qdd, tau, fx, fz, depth, contact = y[0:3], y[3:6], y[6], y[7], y[8], y[9]
    assert contact == 1.0
    assert depth == pytest.approx(0.02, abs=1e-12)
    assert fz == pytest.approx(START["ground_K_n_N_m"] * 0.02, rel=1e-12)
    assert fx == 0.0
    J = pin.computeFrameJacobian(model, data, q, tip, pin.LOCAL_WORLD_ALIGNED)[[0, 2]]
    f = np.array([fx, fz])
    expected = pin.aba(model, data, q, np.zeros(3), tau + J.T @ f)
    np.testing.assert_allclose(qdd, expected, rtol=1e-9, atol=1e-9)

    m_e = np.diag([40.0, 120.0])
    masses = {"ground_M_t_kg": m_e[0, 0], "ground_M_n_kg": m_e[1, 1]}
    with PlantInstance(FMU, DT, [], names, base | masses) as p:
        y = np.array(p.outputs())
    qdd, tau, f = y[0:3], y[3:6], y[6:8]
    M = pin.crba(model, data, q)
    M = np.triu(M) + np.triu(M, 1).T
    g = pin.rnea(model, data, q, np.zeros(3), np.zeros(3))
    f_kb = np.array([0.0, START["ground_K_n_N_m"] * 0.02])
    np.testing.assert_allclose((M + J.T @ m_e @ J) @ qdd, tau - g + J.T @ f_kb, rtol=1e-9)
    np.testing.assert_allclose(f, f_kb - m_e @ (J @ qdd), rtol=1e-9)


def test_digging_in_the_ground_pushes_back() -> None:
    """Lowering the boom into the ground: the tip stops a few cm deep (K_e 2.5e5 N/m against the
    backhoe's weight and the boom cylinder), the ground pushes up and, along the line, resists the
    tip's sliding from where it entered."""
    with PlantInstance(
        FMU,
        DT,
        U,
        ["tip_x_m", "tip_z_m", "ground_force_x_N", "ground_force_z_N", "contact"],
        {"ground_z_m": 0.2},
    ) as p:
        p.set_inputs([-4.0, 0.0, 0.0])
        contacts, zs, fz = [], [], []
        for _ in range(round(3.0 / DT)):
            p.step()
            _, z, _, f, c = p.outputs()
            contacts.append(c)
            zs.append(z)
            fz.append(f)
    assert contacts[0] == 0.0
    assert contacts[-1] == 1.0
    assert 0.2 - 0.5 < min(zs) < 0.2 - 0.005
    assert fz[-1] > 1000.0
    assert max(fz) == pytest.approx(
        START["ground_K_n_N_m"] * (0.2 - zs[int(np.argmax(fz))]), rel=0.1
    )


# ---- reference result and protocol -------------------------------------------------------------


def test_reference_result_regression() -> None:
    header, data = read_reference(reference_path("backhoe"))
    assert data.shape[0] > 500
    result = simulate("backhoe", header, data, DT)
    for n, name in enumerate(header):
        scale = max(np.max(np.abs(data[:, n])), 1e-12)
        np.testing.assert_allclose(
            result[:, n], data[:, n], rtol=1e-6, atol=1e-6 * scale, err_msg=name
        )
    assert data[:, header.index("contact")].max() == 1.0  # the program reaches the ground


def test_the_protocol_fits_one_megabit_with_room() -> None:
    """Worst-case bus load at 300 Hz, classic CAN at 1 Mbit/s: at most 60 %."""
    load = bus_load(load_protocol("backhoe"))
    assert load.bitrate == 1_000_000
    assert load.load <= 0.60
    assert {m.period_us for m in load.messages if m.name.endswith(("Sensors", "Joint"))} == {3333}
