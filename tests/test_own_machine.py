"""The worked example of docs/own-machine.md: a user's own plant and own law.

The test builds ``dc_motor.fmu`` from the sources in docs/own-machine (a copy in a temporary
folder, as a user would run ``build.py``), checks it is a clean FMI 2.0 Co-Simulation FMU, and
runs ``scenario.toml`` (the FMU, ``dc_motor.dbc`` and ``mapping.toml`` as ``[run] machine``,
``my_law.py`` as ``[run] app``) in one process and across two. The oracles come from the
motor's own parameters, read from the trace: the closed loop of the PI law on the linear
motor model (its response and settling time), the setpoint as the steady state (the
integrator), and the open-loop coast-down pole once the drive ECU falls to 0 V.
"""

from __future__ import annotations

import ctypes
import dataclasses
import itertools
import json
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import can
import fmpy
import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu
from scipy import signal
from test_cosim import netns_prefix

from can_bridge.bus import BusConfig
from can_bridge.protocol import load_protocol
from can_bridge.runner import run_bridge
from can_bridge.trace import EVENTS_TOPIC, FRAMES_TOPIC, INTERNALS_TOPIC, TRUTH_TOPIC, TraceReader
from hilcan import launcher
from hilcan.errors import ConfigError
from hilcan.scenario import load_scenario

ROOT = Path(__file__).parent.parent
EXAMPLE = ROOT / "docs" / "own-machine"
FMI_HEADER = ROOT / "plant_fmu" / "fmi" / "include" / "fmi2Functions.h"


def build_example(folder: Path) -> Path:
    """Copy docs/own-machine to ``folder`` and build its FMU there, as a user would."""
    shutil.copytree(EXAMPLE, folder, ignore=shutil.ignore_patterns("*.fmu", "__pycache__"))
    done = subprocess.run(
        [sys.executable, str(folder / "build.py")], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    fmu = folder / "dc_motor.fmu"
    assert done.stdout.strip() == str(fmu)
    return folder


@pytest.fixture(scope="module")
def example(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A built copy of the example folder, shared by this module's tests."""
    return build_example(tmp_path_factory.mktemp("own") / "own-machine")


# ---- the FMU -------------------------------------------------------------------------


def test_the_fmu_is_a_clean_fmi2_cosimulation_fmu(example: Path, tmp_path: Path) -> None:
    fmu = example / "dc_motor.fmu"
    assert validate_fmu(str(fmu)) == []  # what `python -m fmpy validate` reports
    md = read_model_description(str(fmu))
    assert md.fmiVersion == "2.0"
    assert md.coSimulation is not None
    assert md.modelExchange is None
    causality = {v.name: v.causality for v in md.modelVariables}
    assert causality["u_V"] == "input"
    assert {n for n, c in causality.items() if c == "output"} == {"speed_rad_s", "current_A"}
    assert {n for n, c in causality.items() if c == "parameter"} == {
        "R_Ohm",
        "L_H",
        "k_t_N_m_per_A",
        "J_kg_m2",
        "b_N_m_s_per_rad",
    }
    with zipfile.ZipFile(fmu) as z:
        names = set(z.namelist())
        z.extractall(tmp_path)
    assert {"sources/dc_motor.c", "sources/fmi2Functions.h"} <= names  # fmpy compile rebuilds
    # every function the standard declares is exported (importers bind them all)
    standard = re.findall(r"FMI2_Export\s+\w+TYPE\s+(fmi2\w+);", FMI_HEADER.read_text())
    assert len(standard) == 44
    lib = ctypes.CDLL(str(tmp_path / "binaries" / "linux64" / "dc_motor.so"))
    missing = [name for name in standard if not hasattr(lib, name)]
    assert missing == []


def test_fmpy_rebuilds_it_from_its_sources_and_it_is_the_motor(
    example: Path, tmp_path: Path
) -> None:
    """``fmpy compile`` (sources inside the FMU), then an open-loop step of the rebuilt FMU:
    the speed reaches ``k_t u / (b R + k_t²)`` with the slow pole of the motor's model."""
    fmu = tmp_path / "dc_motor.fmu"
    shutil.copy(example / "dc_motor.fmu", fmu)
    done = subprocess.run(
        [sys.executable, "-m", "fmpy", "compile", str(fmu)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert validate_fmu(str(fmu)) == []
    u_v = 10.0
    result = fmpy.simulate_fmu(
        str(fmu), stop_time=1.0, output_interval=1e-3, start_values={"u_V": u_v}
    )
    md = read_model_description(str(fmu))
    p = {v.name: float(v.start) for v in md.modelVariables if v.causality == "parameter"}
    r, k_t, b = p["R_Ohm"], p["k_t_N_m_per_A"], p["b_N_m_s_per_rad"]
    motor = Motor(r, p["L_H"], k_t, p["J_kg_m2"], b, 0.0, 0.0, [])
    w_final = k_t * u_v / (b * r + k_t**2)
    assert result["speed_rad_s"][-1] == pytest.approx(w_final, rel=1e-6)
    assert result["current_A"][-1] == pytest.approx(b * w_final / k_t, rel=1e-6)
    # the approach to w_final: the slow eigenvalue of the open loop
    t, w = result["time"], result["speed_rad_s"]
    pole = max(np.linalg.eigvals(motor.open_loop()).real)
    window = (t > 0.02) & (t < 3.0 / -pole)
    slope = np.polyfit(t[window], np.log(w_final - w[window]), 1)[0]
    assert slope == pytest.approx(pole, rel=0.01)


# ---- the oracles from the motor's parameters -------------------------------------------


@dataclasses.dataclass(frozen=True)
class Motor:
    """The run's motor parameters (SI) and PI gains, as its trace records them."""

    R: float
    L: float
    k: float
    J: float
    b: float
    kp: float
    ki: float
    steps: list[list[float]]

    @classmethod
    def of(cls, trace: TraceReader) -> Motor:
        meta = trace.metadata()
        p = {k: float(v) for k, v in meta["plant_parameters"].items()}
        s = meta["scenario"]
        return cls(
            p["R_Ohm"],
            p["L_H"],
            p["k_t_N_m_per_A"],
            p["J_kg_m2"],
            p["b_N_m_s_per_rad"],
            float(json.loads(s["controller.kp_v_s_per_rad"])),
            float(json.loads(s["controller.ki_v_per_rad"])),
            json.loads(s["trajectory.steps"]),
        )

    def open_loop(self) -> np.ndarray:
        """x = (i, w) at u = 0: L di/dt = -R i - k w, J dw/dt = k i - b w."""
        return np.array([[-self.R / self.L, -self.k / self.L], [self.k / self.J, -self.b / self.J]])

    def closed_loop(self) -> np.ndarray:
        """x = (i, w, ∫e) under u = kp e + ki ∫e, e = ref - w (with ref = 0)."""
        a = np.zeros((3, 3))
        a[:2, :2] = self.open_loop()
        a[0, 1] -= self.kp / self.L
        a[0, 2] = self.ki / self.L
        a[2, 1] = -1.0
        return a

    def closed_loop_speed(self, t_s: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """Speed of the continuous closed loop for the reference ``ref`` at ``t_s``."""
        a = self.closed_loop()
        b = np.array([[self.kp / self.L], [0.0], [1.0]])
        c = np.array([[0.0, 1.0, 0.0]])
        _, y, _ = signal.lsim((a, b, c, np.zeros((1, 1))), ref, t_s)
        return np.asarray(y)

    def reference(self, t_s: np.ndarray) -> np.ndarray:
        ref = np.zeros_like(t_s)
        for t_step, speed in sorted(self.steps):
            ref[t_s >= t_step - 1e-9] = speed
        return ref


def settling_time_s(
    t_s: np.ndarray, w: np.ndarray, t0: float, t1: float, before: float, target: float
) -> float:
    """Time after ``t0`` from which ``w`` stays within 2 % of the step to ``target``."""
    window = (t_s >= t0) & (t_s < t1)
    outside = np.nonzero(np.abs(w[window] - target) > 0.02 * abs(target - before))[0]
    assert len(outside) > 0  # it left the band...
    assert outside[-1] + 1 < window.sum()  # ... and came back into it for good
    return float(t_s[window][outside[-1] + 1] - t0)


def check_speed_tracking(trace: TraceReader) -> None:
    """The speed settles to each setpoint, as the PI loop on this motor predicts."""
    motor = Motor.of(trace)
    t, w = trace.series(TRUTH_TOPIC, "speed_rad_s")
    ti, ref_law = trace.series(INTERNALS_TOPIC, "setpoint_rad_s")
    ref = motor.reference(t)
    np.testing.assert_array_equal(ref_law, motor.reference(ti))  # the law read [trajectory]
    predicted = motor.closed_loop_speed(t, ref)
    levels = [0.0, *(speed for _, speed in sorted(motor.steps))]
    edges = [*(t_step for t_step, _ in sorted(motor.steps)), float(t[-1]) + 1e-9]
    # the motor's dominant closed-loop pole bounds the settling; the last 0.1 s of each
    # level is many of its time constants later
    slow = min(abs(np.linalg.eigvals(motor.closed_loop()).real))
    assert min(np.diff(edges)) > 0.1 + 4.0 / slow
    for n, (t0, t1) in enumerate(itertools.pairwise(edges)):
        before, target = levels[n], levels[n + 1]
        settled = (t > t1 - 0.1) & (t < t1)
        # steady state: the integrator leaves no error (within the DBC's quantization)
        assert abs(float(np.mean(w[settled])) - target) < 0.05, (target, np.mean(w[settled]))
        measured = settling_time_s(t, w, t0, t1, before, target)
        expected = settling_time_s(t, predicted, t0, t1, before, target)
        assert measured == pytest.approx(expected, rel=0.1), (target, measured, expected)
    step = max(abs(np.diff(levels)))
    assert float(np.sqrt(np.mean((w - predicted) ** 2))) < 0.01 * step


# ---- the runs -------------------------------------------------------------------------------


def hilcan_run_two_processes(scenario: Path, out: Path, *extra: str) -> dict[str, object]:
    cmd = [
        *netns_prefix(),
        sys.executable,
        "-m",
        "hilcan",
        "run",
        "--scenario",
        str(scenario),
        "--interface",
        "udp_multicast",
        "--no-progress",
        "--json",
        "--out",
        str(out),
        *extra,
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=out.parent)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout)


def test_own_plant_and_law_settle_to_the_setpoint_embedded(example: Path, tmp_path: Path) -> None:
    scenario = load_scenario(example / "scenario.toml")
    assert scenario.machine is not None
    assert scenario.machine.fmu == (example / "dc_motor.fmu").resolve()
    out = tmp_path / "embedded.mcap"
    result = launcher.run(
        scenario, BusConfig(interface="virtual"), out, show_progress=False, say=lambda *a: None
    )
    assert result.embedded
    assert result.bridge["cycles"] == scenario.n_ticks
    assert result.bridge["commands_accepted"] == scenario.n_ticks  # every cycle answered
    assert result.bridge["safe_state_entries"] == 0
    check_speed_tracking(TraceReader(out))


@pytest.mark.slow
def test_own_plant_and_law_settle_to_the_setpoint_two_processes(
    example: Path, tmp_path: Path
) -> None:
    out = tmp_path / "two.mcap"
    summary = hilcan_run_two_processes(example / "scenario.toml", out)
    assert summary["safe-state entries"] == 0
    trace = TraceReader(out)
    nodes = {d["node"] for _, _, d in trace.messages([FRAMES_TOPIC])}
    assert nodes == {"bridge", "controller"}  # two processes, each recorded its frames
    check_speed_tracking(trace)


# ---- a mapping error ---------------------------------------------------------------------------


def test_a_misspelt_fmu_variable_stops_the_run_before_the_first_frame(
    example: Path, tmp_path: Path
) -> None:
    folder = tmp_path / "own-machine"
    shutil.copytree(example, folder)
    mapping = folder / "mapping.toml"
    text = mapping.read_text().replace('Speed = "speed_rad_s"', 'Speed = "speed_rads"')
    mapping.write_text(text)
    line = text.splitlines().index('Speed = "speed_rads"') + 1
    where = f"{mapping.resolve()}:{line}:"
    # on the command line: one clear error naming the file and line, exit 1, no trace
    out = tmp_path / "never.mcap"
    cmd = [sys.executable, "-m", "hilcan", "run", "--scenario", str(folder / "scenario.toml")]
    done = subprocess.run(
        [*cmd, "--out", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert done.returncode == 1
    assert where in done.stderr, done.stderr
    assert "'speed_rads'" in done.stderr
    assert "Traceback" not in done.stderr
    assert not out.exists()
    # in the bridge itself: the error comes before it sends anything on its bus
    scenario = load_scenario(folder / "scenario.toml")
    channel = f"own-machine-mapping-{tmp_path.name}"
    with (
        can.Bus(interface="virtual", channel=channel) as bus,
        can.Bus(interface="virtual", channel=channel) as listener,
    ):
        with pytest.raises(ConfigError) as error:
            run_bridge(scenario, bus, tmp_path / "bridge.mcap")
        assert listener.recv(timeout=0.2) is None
    assert any(p.startswith(where) and "speed_rads" in p for p in error.value.problems)
    assert not (tmp_path / "bridge.mcap").exists()


# ---- the drive ECU's safe state ------------------------------------------------------------------


def check_safe_state(trace: TraceReader, dbc: Path, kill_at_s: float, timeout_s: float) -> None:
    """Commands stop at the kill; the drive ECU falls to 0 V after its timeout, says so on
    the bus, and the motor coasts down with its open-loop pole (R, L, k_t, J, b)."""
    events = [d for _, _, d in trace.messages([EVENTS_TOPIC])]
    entered = [e["detail"] for e in events if e["kind"] == "safe_state_entered"]
    assert len(entered) == 1, entered
    assert entered[0]["reason"] == "TIMEOUT"
    t_safe = float(entered[0]["t_s"])
    t_cmd, _ = trace.series("/can/decoded/DriveCommand", "VoltageCommand")
    last_cmd = float(t_cmd.max())
    # the launcher kills the controller once the bridge reports the kill's cycle: in two
    # processes the bridge reports every 30 cycles (60 ms here), and the report takes a while
    assert kill_at_s - 0.01 <= last_cmd <= kill_at_s + 0.15
    assert 0.0 < t_safe - last_cmd <= timeout_s + 1e-6
    # the drive ECU's own status frames: FAULT_DISABLED and 0 V applied from then on
    protocol = load_protocol(dbc)
    status_id = protocol.message("DriveStatus").arbitration_id
    after = []
    for _, _, frame in trace.messages([FRAMES_TOPIC]):
        t_s = frame["timestamp"]["sec"] + frame["timestamp"]["nsec"] * 1e-9
        if frame["id"] == status_id and frame["node"] == "bridge" and t_s >= t_safe - 1e-9:
            decoded = protocol.decode(frame["id"], bytes(frame["data"]))
            assert decoded.ok
            after.append((int(decoded.signals["State"]), float(decoded.signals["AppliedVoltage"])))
    assert after
    assert all(state == 2 and volts == 0.0 for state, volts in after), after  # FAULT_DISABLED
    # at 0 V the motor is the open loop: the speed decays with its slow eigenvalue
    motor = Motor.of(trace)
    pole = max(np.linalg.eigvals(motor.open_loop()).real)  # the slow one, 1/s (negative)
    t, w = trace.series(TRUTH_TOPIC, "speed_rad_s")
    fast = -min(np.linalg.eigvals(motor.open_loop()).real)
    window = (t > t_safe + 10.0 / fast) & (t < t_safe + 2.0 / -pole)
    assert window.sum() > 20
    assert np.all(w[window] > 0.0)
    slope = np.polyfit(t[window], np.log(w[window]), 1)[0]
    assert slope == pytest.approx(pole, rel=0.02)


KILL_AT_S = 0.7  # once the second step has settled


def test_the_drive_ecu_goes_to_its_safe_state_when_commands_stop_embedded(
    example: Path, tmp_path: Path
) -> None:
    scenario = load_scenario(example / "scenario.toml")
    scenario = dataclasses.replace(
        scenario, faults=dataclasses.replace(scenario.faults, kill_controller_at_s=KILL_AT_S)
    )
    out = tmp_path / "kill.mcap"
    result = launcher.run(
        scenario,
        BusConfig(interface="virtual"),
        out,
        show_progress=False,
        lockstep_wait_s=0.2,
        say=lambda *a: None,
    )
    assert result.bridge["cycles"] == scenario.n_ticks  # the bridge ran on to the end
    dbc = example / "dc_motor.dbc"
    check_safe_state(TraceReader(out), dbc, KILL_AT_S, scenario.bridge.command_timeout_s)


@pytest.mark.slow
def test_the_drive_ecu_goes_to_its_safe_state_when_the_controller_process_dies(
    example: Path, tmp_path: Path
) -> None:
    # the machine from the command line this time (hilcan run --machine: both node
    # processes get it)
    text = re.sub(r"(?m)^machine = .*\n", "", (example / "scenario.toml").read_text())
    scenario = example / f"kill-{tmp_path.name}.toml"  # next to my_law.py
    scenario.write_text(f"{text}\n[faults]\nkill_controller_at_s = {KILL_AT_S}\n")
    with pytest.raises(ConfigError) as error:  # without it, dc_motor is no shipped plant
        load_scenario(scenario)
    assert any("unknown plant 'dc_motor'" in p for p in error.value.problems), error.value
    out = tmp_path / "kill.mcap"
    flags = ["--machine", str(example), "--lockstep-wait", "0.3"]
    summary = hilcan_run_two_processes(scenario, out, *flags)
    assert summary["safe-state entries"] == 1
    timeout_s = load_scenario(scenario, machine=example).bridge.command_timeout_s
    check_safe_state(TraceReader(out), example / "dc_motor.dbc", KILL_AT_S, timeout_s)


# ---- the page ------------------------------------------------------------------------------------


def _blocks(language: str) -> list[str]:
    text = (ROOT / "docs" / "own-machine.md").read_text(encoding="utf-8")
    return re.findall(rf"```{language}\n(.*?)```", text, flags=re.DOTALL)


def test_the_page_shows_the_law_and_the_scenario_as_they_are() -> None:
    assert (EXAMPLE / "my_law.py").read_text(encoding="utf-8") in _blocks("python")
    shown = [tomllib.loads(b) for b in _blocks("toml")]
    files = {
        "run": tomllib.loads((EXAMPLE / "scenario.toml").read_text(encoding="utf-8")),
        "plant": tomllib.loads((EXAMPLE / "mapping.toml").read_text(encoding="utf-8")),
    }
    for block in shown:  # each block is the scenario's or the mapping's, unchanged
        whole = files["run" if "run" in block else "plant"]
        for key, value in block.items():
            assert whole[key] == value, key


def test_the_scenario_gains_are_the_pole_cancelling_design_it_states(example: Path) -> None:
    """ki/kp = 1/tau_m and tau_m/(kp K) = 20 ms, from the FMU's parameters and [plant]."""
    scenario = load_scenario(example / "scenario.toml")
    md = read_model_description(str(example / "dc_motor.fmu"))
    p = {v.name: float(v.start) for v in md.modelVariables if v.causality == "parameter"}
    p |= dict(scenario.plant_parameters)
    r, k_t, j, b = p["R_Ohm"], p["k_t_N_m_per_A"], p["J_kg_m2"], p["b_N_m_s_per_rad"]
    gain = k_t / (b * r + k_t**2)  # rad/s per V
    tau_m = j * r / (b * r + k_t**2)  # s
    kp, ki = scenario.controller["kp_v_s_per_rad"], scenario.controller["ki_v_per_rad"]
    assert ki / kp == pytest.approx(1.0 / tau_m, rel=0.01)
    assert tau_m / (kp * gain) == pytest.approx(0.020, rel=0.01)


def test_the_law_reports_a_missing_gain_with_its_line(example: Path, tmp_path: Path) -> None:
    folder = tmp_path / "own-machine"
    shutil.copytree(example, folder)
    scenario = folder / "scenario.toml"
    text = (
        scenario.read_text()
        .replace("ki_v_per_rad = 2.6\n", "")
        .replace("kp_v_s_per_rad = 0.15", "kp_v_s_per_rad = -0.15")
    )
    scenario.write_text(text)
    line = text.splitlines().index("kp_v_s_per_rad = -0.15") + 1
    with pytest.raises(ConfigError) as error:
        load_scenario(scenario)
    problems = error.value.problems
    assert any(p.startswith(f"{scenario}:{line}: [controller] kp_v_s_per_rad") for p in problems)
    assert any("ki_v_per_rad" in p for p in problems), problems  # both, at once
