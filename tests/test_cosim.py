"""The co-simulation over CAN: equivalence with direct calls, determinism, the
paper's steady state (eq 12), safe state, bad frames, separate processes."""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import can
import numpy as np
import pytest
from cosim_checks import pulse_ratio, safe_state_after_kill
from fmpy import read_model_description

from can_bridge.bus import BusConfig
from can_bridge.protocol import load_protocol
from can_bridge.protocol.frames import to_can_message
from can_bridge.runner import run_bridge
from can_bridge.trace import EVENTS_TOPIC, INTERNALS_TOPIC, TRUTH_TOPIC, TraceReader
from controller.design import steady_state_ratio
from controller.plants.stick_cylinder import make_law
from controller.runner import run_controller
from hilcan import launcher
from hilcan.scenario import load_scenario, with_overrides
from hilcan.summary import summarise
from plant_fmu import fmu_path
from plant_fmu.runtime import PlantInstance

ROOT = Path(__file__).parent.parent


def run_embedded(scenario, tmp_path: Path, name: str = "run") -> Path:
    out = tmp_path / f"{name}.mcap"
    launcher.run(
        scenario, BusConfig(interface="virtual"), out, show_progress=False, say=lambda *a: None
    )
    return out


def short(name: str, duration_s: float) -> object:
    return with_overrides(load_scenario(name), duration_s=duration_s)


# ---- equivalence with the direct-call loop --------------------------------------


def direct_loop(scenario, quantize: bool) -> dict[str, np.ndarray]:
    """The same closed loop with plain function calls: no CAN, no processes.
    With ``quantize``, values pass through the DBC's encode/decode (cantools),
    exactly where the bus would quantize them."""
    proto = load_protocol("stick_cylinder")
    sensors = proto.message("StickSensors").db_message
    command = proto.message("ValveCommand").db_message

    def q(msg, values: dict[str, float]) -> dict[str, float]:
        if not quantize:
            return values
        full = {s.name: 0 for s in msg.signals} | values
        return msg.decode(msg.encode(full, strict=True), decode_choices=False)

    law = make_law(scenario)
    traj = scenario.make_trajectory()
    outputs = ["extension_m", "load_pin_force_N"]
    n = scenario.n_ticks
    ls, us = np.empty(n), np.empty(n)
    with PlantInstance(
        fmu_path("stick_cylinder"), scenario.dt_s, ["u_V"], outputs, dict(scenario.plant_parameters)
    ) as plant:
        for k in range(n):
            l_m, f_n = plant.outputs()
            meas = q(sensors, {"Extension": l_m, "LoadPinForce": f_n})
            out = law.update(traj.value_m(k), float(meas["Extension"]), float(meas["LoadPinForce"]))
            u = float(q(command, {"SpoolCommand": out.u_v})["SpoolCommand"])
            ls[k], us[k] = l_m, u
            plant.set_inputs([u])
            plant.step()
    return {"l": ls, "u": us}


def test_cosim_equals_direct_calls_within_dbc_quantization(tmp_path: Path) -> None:
    scenario = short("pulsed", 4.0)
    trace = TraceReader(run_embedded(scenario, tmp_path))
    _, l_bus = trace.series(TRUTH_TOPIC, "extension_m")
    _, _u_bus = trace.series(INTERNALS_TOPIC, "u_v")
    l_bus = l_bus[: scenario.n_ticks]
    # 1. the bus adds nothing but the DBC's quantization: with it applied in the
    #    direct loop the two agree to rounding
    exact = direct_loop(scenario, quantize=True)
    np.testing.assert_allclose(l_bus, exact["l"], rtol=0, atol=1e-12)
    # 2. against the unquantized loop, the difference stays within the bound the
    #    quantization implies: a sensor LSB of 1e-6 m and 0.25 N, amplified by
    #    the law's derivative terms (1 + tau/dt) and (K_p + K_v/dt), is a
    #    command error of at most ~0.5 V for one sample; the position loop
    #    rejects a command error e_u with a position error of e_u / K_p.
    free = direct_loop(scenario, quantize=False)
    dt = scenario.dt_s
    imp, pos = scenario.controller.impedance, scenario.controller.position
    lsb_l, lsb_f, lsb_u = 1e-6, 0.25, 1e-3
    e_ld = (1 + imp.tau_s / dt) * (0.5 * lsb_l + 0.5 * lsb_f / imp.k_d_n_per_m)
    e_u = (pos.kp_v_per_m + pos.kv_v_s_per_m / dt) * (e_ld + 0.5 * lsb_l) + 0.5 * lsb_u
    bound_m = e_u / pos.kp_v_per_m
    diff = np.max(np.abs(l_bus - free["l"]))
    assert diff <= bound_m, (diff, bound_m)
    assert diff > 0.0  # quantization is really there


def test_two_lockstep_runs_give_identical_decoded_signals(tmp_path: Path) -> None:
    scenario = short("sinusoid_contact", 3.0)
    a = TraceReader(run_embedded(scenario, tmp_path, "a"))
    b = TraceReader(run_embedded(scenario, tmp_path, "b"))
    topics = [t for t in a.topics() if t.startswith("/can/decoded/") or t == INTERNALS_TOPIC]
    assert "/can/decoded/StickSensors" in topics
    assert "/can/decoded/ValveCommand" in topics
    for topic in topics:
        ma = [(t, d) for _, t, d in a.messages([topic])]
        mb = [(t, d) for _, t, d in b.messages([topic])]
        assert len(ma) > 10
        assert ma == mb, topic


# ---- the paper's steady state, eq 12 ------------------------------------------------


def test_pulsed_scenario_steady_state_follows_eq12(tmp_path: Path) -> None:
    trace = TraceReader(run_embedded(short("pulsed", 8.0), tmp_path))
    ratio, k_e, k_d = pulse_ratio(trace)
    expected = steady_state_ratio(k_e, k_d)
    assert ratio == pytest.approx(expected, rel=0.03)
    # the run summary states the same figure of merit, and the time in contact (all of it)
    summary = summarise(trace.path)
    assert summary["Fig 8 dl/dl0"] == pytest.approx(ratio, rel=0.02)
    assert summary["Fig 8 K_e = df/dl N/m"] == pytest.approx(k_e, rel=0.03)
    assert summary["eq 12 dl/dl0 = 1/(1 + K_e/K_D)"] == pytest.approx(expected, rel=0.03)
    assert summary["time in contact s"] > 0.95 * 8.0


def test_sinusoid_summary_gives_the_fig7_agreement_and_contact_share(tmp_path: Path) -> None:
    trace = TraceReader(run_embedded(short("sinusoid_contact", 6.0), tmp_path))
    summary = summarise(trace.path)
    assert 20.0 < summary["share of time in contact %"] < 90.0  # the sine leaves the rope
    assert summary["Fig 7 NRMSE of l0-l against H(s)f in contact %"] < 10.0


# ---- safe state -----------------------------------------------------------------------


def test_killing_the_controller_puts_spools_to_neutral_embedded(tmp_path: Path) -> None:
    scenario = short("pulsed", 3.0)
    scenario = dataclasses.replace(
        scenario, faults=dataclasses.replace(scenario.faults, kill_controller_at_s=1.0)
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
    assert result.bridge["cycles"] == scenario.n_ticks  # the bridge survived
    safe_state_after_kill(TraceReader(out), 1.0, scenario.bridge.command_timeout_s)


# ---- bad frames ------------------------------------------------------------------------


def test_bad_frames_are_dropped_and_counted_and_nobody_crashes(tmp_path: Path) -> None:
    scenario = short("pulsed", 2.0)
    channel = f"bad-frames-{os.getpid()}"
    proto = load_protocol("stick_cylinder")
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
    results: dict[str, object] = {}
    ready = threading.Event()

    def controller() -> None:
        results["c"] = run_controller(
            scenario,
            buses[1],
            tmp_path / "c.mcap",
            max_cycles=scenario.n_ticks,
            sensor_timeout_s=1.0,
            on_ready=lambda n: ready.set(),
        )

    def rogue() -> None:
        """Frames for both nodes' receive paths, every reason once, repeatedly; all sent
        at the start (the buses queue them), so how many are read does not depend on how
        fast the lockstep run is (CI once saw a run end after two of five spaced rounds)."""
        cmd, sens = proto.sender("ValveCommand"), proto.sender("StickPressures")
        for _ in range(5):
            arb, data = cmd.encode({"Mode": "ACTIVE", "CycleEcho": 0, "SpoolCommand": 5.0})
            bad = bytes([data[0] ^ 0x01]) + data[1:]
            frames = [
                (arb, bad),  # wrong CRC
                (arb, data),
                (arb, data),  # a valid-looking frame, then the same counter again
                (arb & ~0xFF | 0x33, data),  # foreign source address
                (0x18FEF100 | 0x33, bytes(8)),  # an ID the protocol does not know
                (arb, data[:3]),  # short DLC
            ]
            arb2, data2 = sens.encode(
                {"SensorStatus": 3, "Cycle": 1, "PressureA": 1e6, "PressureB": 1e6}
            )
            frames += [(arb2, bytes([data2[0] ^ 0x80]) + data2[1:]), (arb2, data2[:2])]
            for a, d in frames:
                buses[2].send(to_can_message(a, d))

    ct = threading.Thread(target=controller)
    ct.start()
    ready.wait(10)
    rt = threading.Thread(target=rogue)
    rt.start()
    stats = run_bridge(scenario, buses[0], tmp_path / "b.mcap", lockstep_wait_s=1.0)
    rt.join()
    ct.join(10)
    for b in buses:
        b.shutdown()
    drops = stats.drops
    assert stats.cycles == scenario.n_ticks
    for reason in ("wrong_crc", "wrong_source", "unknown_id", "short_dlc"):
        assert drops[reason] >= 5, (reason, drops)
    assert drops["repeated"] + drops["wrong_sequence"] >= 5, drops
    cdrops = results["c"].drops
    assert cdrops["wrong_crc"] >= 5, cdrops
    assert cdrops["short_dlc"] >= 5, cdrops
    # the rogue's valid-looking command never moved the valve: it echoes cycle 0
    assert stats.safe_state_entries == 0


# ---- separate processes on a cross-process bus -------------------------------------


def netns_prefix() -> list[str]:
    """Run inside a private network namespace with multicast on loopback (DESIGN)."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.fail("unshare and ip (util-linux, iproute2) are needed; .ci/run installs them")
    return [
        "unshare",
        "-rn",
        "sh",
        "-c",
        'ip link set lo up multicast on && ip route add 224.0.0.0/4 dev lo && exec "$@"',
        "netns",
    ]


def hilcan_run(args: list[str], tmp_path: Path) -> subprocess.CompletedProcess[str]:
    cmd = [
        *netns_prefix(),
        sys.executable,
        "-m",
        "hilcan",
        "run",
        "--interface",
        "udp_multicast",
        "--no-progress",
        *args,
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)


@pytest.mark.slow
def test_two_processes_over_udp_multicast_pass_the_pulsed_check(tmp_path: Path) -> None:
    out = tmp_path / "pulsed.mcap"
    proc = hilcan_run(["--scenario", "pulsed", "--duration", "8", "--out", str(out)], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "udp_multicast" in proc.stdout
    trace = TraceReader(out)
    nodes = {d["node"] for _, _, d in trace.messages(["/can/frames"])}
    assert nodes == {"bridge", "controller"}
    ratio, k_e, k_d = pulse_ratio(trace)
    assert ratio == pytest.approx(steady_state_ratio(k_e, k_d), rel=0.03)


@pytest.mark.slow
def test_killing_the_controller_process_two_processes(tmp_path: Path) -> None:
    text = (ROOT / "hilcan/scenarios/pulsed.toml").read_text()
    text = text.replace("duration_s = 12.0", "duration_s = 3.0")
    scen = tmp_path / "kill.toml"
    scen.write_text(text + "\n[faults]\nkill_controller_at_s = 1.0\n")
    out = tmp_path / "kill.mcap"
    proc = hilcan_run(
        ["--scenario", str(scen), "--out", str(out), "--lockstep-wait", "0.3"], tmp_path
    )
    assert proc.returncode == 0, proc.stderr
    trace = TraceReader(out)  # merged from the bridge's and the killed controller's files
    safe_state_after_kill(trace, 1.0, 0.05)
    t, _ = trace.series(TRUTH_TOPIC, "extension_m")
    assert t[-1] == pytest.approx(3.0 - 1 / 300, abs=1e-9)  # the bridge ran to the end


# ---- realtime mode ------------------------------------------------------------------


def test_realtime_mode_measures_lateness_and_latency(tmp_path: Path) -> None:
    scenario = with_overrides(load_scenario("pulsed"), mode="realtime", duration_s=1.0)
    out = tmp_path / "rt.mcap"
    result = launcher.run(
        scenario, BusConfig(interface="virtual"), out, show_progress=False, say=lambda *a: None
    )
    b = result.bridge
    assert b["cycles"] == 300
    # every cycle: answered in time, missed, or skipped (started over a period late)
    assert b["commands_accepted"] + b["commands_late"] + b["cycles_skipped"] == 300
    assert b["lateness_p50_s"] >= 0.0
    assert b["latency_p50_s"] > 0.0
    assert result.wall_s >= 0.99  # paced by the wall clock
    misses = [
        d for _, _, d in TraceReader(out).messages([EVENTS_TOPIC]) if d["kind"] == "deadline_miss"
    ]
    assert len(misses) == b["commands_late"]


# ---- the command line ---------------------------------------------------------------


def cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "hilcan", *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=cwd,
    )


def test_hilcan_run_embedded_default_says_so_and_summarises(tmp_path: Path) -> None:
    proc = cli("run", "--duration", "1", "--no-progress", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    # a notice: stderr, so that stdout is the summary
    assert "in one process in one thread on the in-process lockstep bus" in proc.stderr
    for word in ("cycles: 300", "deadline misses", "peak contact force", "time in contact"):
        assert word in proc.stdout
    traces = list((tmp_path / "runs").glob("pulsed-*.mcap"))
    assert len(traces) == 1
    meta = TraceReader(traces[0]).metadata()
    assert (
        meta["bridge"]["fmu_guid"] == read_model_description(str(fmu_path("stick_cylinder"))).guid
    )
    assert {"stick_cylinder.dbc", "pulsed.toml"} <= set(TraceReader(traces[0]).attachments())


def test_malformed_scenario_is_one_error_naming_file_line_and_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('[run]\nplant = "stick_cylinder"\nduration_s = "long"\n')
    proc = cli("run", "--scenario", str(bad), cwd=tmp_path)
    assert proc.returncode == 1
    assert f"{bad}:3" in proc.stderr
    assert "duration_s" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_version() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "hilcan", "--version"], capture_output=True, text=True, check=True
    )
    assert proc.stdout.startswith("hilcan ")
