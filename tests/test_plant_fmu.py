"""The stick-cylinder FMU: standard conformance, physics checks, bad input."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave
from fmpy.validation import validate_fmu

from hilcan.errors import BuildError, FmuError
from plant_fmu import PLANTS, fmu_path, load_plant
from plant_fmu.build import find_compiler, model_description
from plant_fmu.reference import read_reference, reference_path, simulate
from plant_fmu.runtime import PlantInstance

DT = 1.0 / 300.0
FMU = fmu_path("stick_cylinder")
SENSORS = ["extension_m", "load_pin_force_N", "p_A_Pa", "p_B_Pa"]


def run_open_loop(
    u_of_t, duration_s: float, step_s: float, outputs: list[str], **params: float
) -> tuple[np.ndarray, np.ndarray]:
    """Drive the FMU with u(t) held over each step; returns times and outputs."""
    n = round(duration_s / step_s)
    t = np.arange(n + 1) * step_s
    y = np.empty((n + 1, len(outputs)))
    with PlantInstance(FMU, step_s, ["u_V", "F_ext_N"], outputs, params) as p:
        y[0] = p.outputs()
        for k in range(n):
            p.set_inputs([u_of_t(t[k]), params.get("_F_ext", 0.0)])
            p.step()
            y[k + 1] = p.outputs()
    return t, y


# ---- FMI conformance ------------------------------------------------------


@pytest.mark.parametrize("name", PLANTS)
def test_fmpy_validate_reports_no_problems(name: str) -> None:
    assert validate_fmu(str(fmu_path(name))) == []


@pytest.mark.parametrize("name", PLANTS)
def test_fmu_ships_its_sources_and_a_linux64_binary(name: str) -> None:
    md = read_model_description(str(fmu_path(name)))
    files = zipfile.ZipFile(fmu_path(name)).namelist()
    assert f"binaries/linux64/{name}.so" in files
    for src in md.buildConfigurations[0].sourceFileSets[0].sourceFiles:
        assert f"sources/{src}" in files
    assert "sources/hc_vars.h" in files


@pytest.mark.parametrize("name", PLANTS)
def test_model_description_matches_the_declaration(name: str) -> None:
    """One source of truth: names, value references, units and defaults in the
    FMU's model description are those of plant.toml, and the README names
    every variable."""
    plant = load_plant(name)
    md = read_model_description(str(fmu_path(name)))
    declared = {(v.name, v.type, v.vr, v.causality, v.unit) for v in plant.variables}
    shipped = {(v.name, v.type, v.valueReference, v.causality, v.unit) for v in md.modelVariables}
    assert shipped == declared
    for v in md.modelVariables:
        d = next(x for x in plant.variables if x.name == v.name)
        if d.causality != "output":
            start = {"true": 1.0, "false": 0.0}.get(v.start, v.start)
            assert float(start) == pytest.approx(d.start)
    readme = (plant.folder / "README.md").read_text()
    assert [v.name for v in plant.variables if f"`{v.name}`" not in readme] == []


def test_fmpy_compile_rebuilds_the_binary_from_shipped_sources(tmp_path: Path) -> None:
    """Strip the binary, rebuild it with `fmpy compile` from sources/, and get
    the same trajectory as the original."""
    if shutil.which("cmake") is None:
        pytest.fail("cmake is needed for fmpy compile; .ci/run installs it")
    stripped = tmp_path / "stick_cylinder.fmu"
    with zipfile.ZipFile(FMU) as zin, zipfile.ZipFile(stripped, "w") as zout:
        for item in zin.infolist():
            if not item.filename.startswith("binaries/"):
                zout.writestr(item, zin.read(item.filename))
    subprocess.run(
        [sys.executable, "-m", "fmpy", "compile", str(stripped)], check=True, capture_output=True
    )
    assert "binaries/linux64/stick_cylinder.so" in zipfile.ZipFile(stripped).namelist()
    inputs = np.array([(0.0, 3.0), (0.5, -2.0)], dtype=[("time", float), ("u_V", float)])
    kw = {"stop_time": 1.0, "output_interval": 0.01, "input": inputs, "output": ["extension_m"]}
    a = simulate_fmu(str(FMU), **kw)
    b = simulate_fmu(str(stripped), **kw)
    assert np.ptp(a["extension_m"]) > 0.01  # it moved
    np.testing.assert_allclose(b["extension_m"], a["extension_m"], rtol=0, atol=1e-9)


def test_several_instances_in_one_process_are_independent() -> None:
    with (
        PlantInstance(FMU, DT, ["u_V"], ["extension_m"], instance_name="a") as a,
        PlantInstance(FMU, DT, ["u_V"], ["extension_m"], {"l_init_m": 0.3}, "b") as b,
    ):
        for _ in range(60):
            a.set_inputs([4.0])
            b.set_inputs([-4.0])
            a.step()
            b.step()
        (la,), (lb,) = a.outputs(), b.outputs()
    assert la > 0.2 + 0.005
    assert lb < 0.3 - 0.005


def test_free_and_reinstantiate_with_a_new_slave() -> None:
    """freeInstance() unloads the library; a new wrapper object works again."""
    results = []
    for _ in range(3):
        with PlantInstance(FMU, DT, ["u_V"], ["extension_m"]) as p:
            for _ in range(30):
                p.set_inputs([3.0])
                p.step()
            results.append(p.outputs()[0])
    assert results[0] > 0.2
    assert results[0] == results[1] == results[2]


def test_reset_returns_to_start_values() -> None:
    md = read_model_description(str(FMU))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    unzip = _extract(FMU)
    slave = FMU2Slave(
        guid=md.guid, unzipDirectory=unzip, modelIdentifier="stick_cylinder", instanceName="r"
    )
    slave.instantiate()
    try:
        for _ in range(2):
            slave.setupExperiment(startTime=0.0)
            slave.enterInitializationMode()
            slave.exitInitializationMode()
            slave.setReal([vr["u_V"]], [4.0])
            for k in range(30):
                slave.doStep(k * DT, DT)
            moved = slave.getReal([vr["extension_m"]])[0]
            slave.reset()
        assert moved > 0.2
    finally:
        slave.freeInstance()
        shutil.rmtree(unzip, ignore_errors=True)


def _extract(fmu: Path) -> str:
    from fmpy import extract

    return extract(str(fmu))


# ---- reference result -----------------------------------------------------


def test_reference_result_regression() -> None:
    header, data = read_reference(reference_path("stick_cylinder"))
    assert data.shape[0] > 1000
    result = simulate("stick_cylinder", header, data, DT)
    for n, name in enumerate(header):
        scale = max(np.max(np.abs(data[:, n])), 1e-12)
        np.testing.assert_allclose(
            result[:, n], data[:, n], rtol=1e-6, atol=1e-6 * scale, err_msg=name
        )
    contact = header.index("contact")
    assert data[:, contact].max() == 1.0  # the program reaches the rope


# ---- physics checks -------------------------------------------------------


def test_integral_of_valve_flow_matches_chamber_volume_change() -> None:
    """Continuity: what the valve delivered into each chamber equals the swept
    volume plus the oil compressed, beta = const: dV_oil = V dp / beta."""
    outs = ["extension_m", "volume_in_A_m3", "volume_in_B_m3", "p_A_Pa", "p_B_Pa"]

    def u(t: float) -> float:
        return 4.0 if t < 0.8 else -3.5 if t < 1.6 else 0.0

    _, y = run_open_loop(u, 2.0, DT, outs, rope_enabled=False)
    p = {v.name: v.start for v in load_plant("stick_cylinder").variables}
    area_a = math.pi / 4 * p["bore_diameter_m"] ** 2
    area_b = area_a - math.pi / 4 * p["rod_diameter_m"] ** 2
    beta, stroke = p["bulk_modulus_Pa"], p["stroke_m"]
    l, vin_a, vin_b, pa, pb = y.T
    vol_a = p["dead_volume_A_m3"] + area_a * l
    vol_b = p["dead_volume_B_m3"] + area_b * (stroke - l)
    # compressed oil: integral of V/beta dp, by the trapezoid rule over the samples
    comp_a = np.concatenate([[0], np.cumsum(0.5 * (vol_a[1:] + vol_a[:-1]) * np.diff(pa))]) / beta
    comp_b = np.concatenate([[0], np.cumsum(0.5 * (vol_b[1:] + vol_b[:-1]) * np.diff(pb))]) / beta
    swept = area_a * (l - l[0])
    assert np.max(np.abs(swept)) > 1e-4  # a real move, of both signs
    np.testing.assert_allclose(vin_a, swept + comp_a, atol=2e-3 * np.max(np.abs(swept)))
    np.testing.assert_allclose(
        vin_b, -area_b * (l - l[0]) + comp_b, atol=2e-3 * np.max(np.abs(swept))
    )


def test_static_load_is_held_by_pressure_difference_times_area() -> None:
    load_n = 20_000.0
    outs = ["velocity_m_s", "p_A_Pa", "p_B_Pa", "friction_force_N", "extension_m"]
    with PlantInstance(FMU, DT, ["u_V", "F_ext_N"], outs, {"rope_enabled": False}) as p:
        for _ in range(600):  # valve closed (u = 0), a steady push of 20 kN
            p.set_inputs([0.0, load_n])
            p.step()
        v, pa, pb, fric, l = p.outputs()
    plant = {v.name: v.start for v in load_plant("stick_cylinder").variables}
    area_a = math.pi / 4 * plant["bore_diameter_m"] ** 2
    area_b = area_a - math.pi / 4 * plant["rod_diameter_m"] ** 2
    assert abs(v) < 1e-4
    assert 0.2 < l < 0.3  # compressed the oil, did not run away
    # f_hyd + F_ext = friction at rest; the trapped oil carries the load
    assert pa * area_a - pb * area_b == pytest.approx(-load_n + fric, abs=1.0)
    assert abs(fric) < plant["friction_coulomb_N"]


def test_valve_closed_rope_engaged_rest_position_follows_spring_law() -> None:
    outs = ["extension_m", "env_force_N", "load_pin_force_N", "velocity_m_s", "contact"]

    def u(t: float) -> float:
        return 4.0 if t < 0.5 else 0.0  # stretch the rope, then close the valve

    params = {"l_init_m": 0.42}
    _, y = run_open_loop(u, 2.5, DT, outs, **params)
    l, f_env, f_pin, v, contact = y[-1]
    plant = {v.name: v.start for v in load_plant("stick_cylinder").variables}
    stretch = l - plant["rope_contact_m"]
    assert contact == 1.0
    assert stretch > 0.01
    assert abs(v) < 1e-5
    # eq 2 at rest: -f_e = K_e (l - l_e); the load pin reads f = -f_e (M_R = 0)
    assert -f_env == pytest.approx(plant["rope_stiffness_N_m"] * stretch, rel=1e-4)
    assert f_pin == pytest.approx(-f_env, rel=1e-9)


def test_stiffening_rope_has_growing_stiffness() -> None:
    """rope_model 1: tangent stiffness rises from the minimum to K_e."""
    forces = []
    for l_init in (0.451, 0.455, 0.48, 0.50):
        with PlantInstance(
            FMU, DT, ["u_V"], ["env_force_N"], {"rope_model": 1, "l_init_m": l_init}
        ) as p:
            forces.append(-p.outputs()[0])
    k_lo = (forces[1] - forces[0]) / 0.004
    k_hi = (forces[3] - forces[2]) / 0.02
    assert 1.55e5 <= k_lo < 1.8e5
    assert k_hi == pytest.approx(2.5e5, rel=1e-6)


def test_communication_step_does_not_change_the_trajectory() -> None:
    """1 ms and 1/300 s steps, the same input held piecewise constant on a grid
    both steps share (every 0.1 s): trajectories agree within 1 um."""
    program = [4.0, 1.5, -3.0, 0.0, 4.5, 4.5, -2.0, 0.0, 0.0, 3.0]

    def u(t: float) -> float:
        return program[min(int(t * 10 + 1e-9), len(program) - 1)]

    outs = ["extension_m", "p_A_Pa"]
    t1, y1 = run_open_loop(u, 1.0, 1e-3, outs)
    t3, y3 = run_open_loop(u, 1.0, DT, outs)
    common = np.arange(0, 11) * 0.1
    i1 = np.rint(common / 1e-3).astype(int)
    i3 = np.rint(common / DT).astype(int)
    np.testing.assert_allclose(t1[i1], t3[i3], atol=1e-12)
    assert np.ptp(y1[:, 0]) > 0.02
    np.testing.assert_allclose(y1[i1, 0], y3[i3, 0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(y1[i1, 1], y3[i3, 1], rtol=0, atol=2e3)  # 2 kPa of 20 MPa


# ---- bad input (through FMPy) -------------------------------------------


def _slave() -> tuple[FMU2Slave, dict[str, int], str]:
    md = read_model_description(str(FMU))
    unzip = _extract(FMU)
    s = FMU2Slave(
        guid=md.guid, unzipDirectory=unzip, modelIdentifier="stick_cylinder", instanceName="bad"
    )
    s.instantiate()
    return s, {v.name: v.valueReference for v in md.modelVariables}, unzip


@pytest.fixture
def slave():
    s, vr, unzip = _slave()
    yield s, vr
    s.freeInstance()
    shutil.rmtree(unzip, ignore_errors=True)


def _initialized(s: FMU2Slave) -> None:
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    s.exitInitializationMode()


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_input_is_an_error_and_the_instance_refuses_to_step(slave, value) -> None:
    s, vr = slave
    _initialized(s)
    with pytest.raises(FMICallException) as exc:
        s.setReal([vr["u_V"]], [value])
    assert exc.value.status == 3  # fmi2Error
    with pytest.raises(FMICallException):
        s.doStep(0.0, DT)


@pytest.mark.parametrize(
    ("name", "value"),
    [("piston_mass_kg", -1.0), ("bore_diameter_m", 0.0), ("bulk_modulus_Pa", -1e9)],
)
def test_parameter_out_of_physical_range_is_an_error(slave, name: str, value: float) -> None:
    s, vr = slave
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    with pytest.raises(FMICallException):
        s.setReal([vr[name]], [value])


def test_inconsistent_parameters_fail_at_initialization_with_reason() -> None:
    with pytest.raises(FmuError) as exc:
        PlantInstance(FMU, DT, ["u_V"], ["extension_m"], {"rod_diameter_m": 0.09})
    assert exc.value.function == "fmi2ExitInitializationMode"
    assert "rod_diameter_m" in str(exc.value)


def test_wrong_state_calls_are_errors(slave) -> None:
    s, vr = slave
    with pytest.raises(FMICallException):
        s.doStep(0.0, DT)  # before initialization
    s.reset()
    _initialized(s)
    with pytest.raises(FMICallException):
        s.setReal([vr["piston_mass_kg"]], [50.0])  # parameter after initialization


def test_wrapper_reports_the_fmu_reason_for_a_bad_input() -> None:
    with PlantInstance(FMU, DT, ["u_V"], ["extension_m"]) as p:
        with pytest.raises(FmuError) as exc:
            p.set_inputs([math.nan])
        assert "u_V" in str(exc.value)
        assert "not finite" in str(exc.value)
        with pytest.raises(FmuError):
            p.step()


def test_missing_or_corrupt_fmu_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FmuError, match="not found"):
        PlantInstance(tmp_path / "nope.fmu", DT, [], [])
    bad = tmp_path / "bad.fmu"
    bad.write_bytes(b"not a zip")
    with pytest.raises(FmuError, match=r"bad\.fmu"):
        PlantInstance(bad, DT, [], [])


# ---- the build --------------------------------------------------------------


def test_plant_list_prints_inputs_outputs_parameters() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "plant_fmu", "list"], capture_output=True, text=True, check=True
    ).stdout
    for word in ("stick_cylinder", "inputs:", "outputs:", "parameters:", "u_V [V]", "p_A_Pa"):
        assert word in out


def test_missing_compiler_is_one_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CC", "/nonexistent/cc")
    with pytest.raises(BuildError, match="no C compiler found"):
        find_compiler(cxx=False)


def test_failed_compile_is_one_clear_error(tmp_path: Path) -> None:
    from plant_fmu.build import compile_cxx_check

    with pytest.raises(BuildError, match=r"compiling check\.cpp failed"):
        compile_cxx_check("int main( {", [], tmp_path)


def test_model_description_lists_outputs_in_model_structure() -> None:
    plant = load_plant("stick_cylinder")
    xml = model_description(plant, plant.guid(), "test")
    n_out = len(plant.by_causality("output"))
    assert xml.count('<Unknown index="') == 2 * n_out
