"""The wire model (can_bridge.wire) against hand-computed frame times and a known
arbitration order, and lockstep runs with the bus's timing (can_bridge.timedbus)."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from can_bridge.bus import BusConfig
from can_bridge.protocol import load_protocol
from can_bridge.timedbus import fit_problem, parse_bus_timing, run_traffic
from can_bridge.trace import TRUTH_TOPIC, TraceReader
from can_bridge.wire import (
    WIRE_TOPIC,
    Wire,
    count_stuff_bits,
    crc15,
    error_frame_bits,
    frame_bits_exact,
    frame_bits_worst,
)
from hilcan import launcher
from hilcan.commands.trace import trace_info
from hilcan.scenario import load_scenario, with_bus_timing, with_faults, with_overrides
from hilcan.summary import summarise

# ---- frame lengths ---------------------------------------------------------------------


def _ascii_bits(text: bytes) -> list[int]:
    return [int(b) for byte in text for b in format(byte, "08b")]


def test_crc15_gives_the_catalogued_check_value() -> None:
    # CRC-15/CAN (poly 0x4599, init 0, no reflection): check value of "123456789" is 0x059E
    # (Greg Cook's catalogue of parametrised CRC algorithms)
    assert crc15(_ascii_bits(b"123456789")) == 0x059E


def test_stuffing_counts_runs_of_five_and_the_stuff_bit_starts_a_run() -> None:
    assert count_stuff_bits([0] * 4) == 0
    assert count_stuff_bits([0] * 5) == 1
    # 0 0 0 0 0 [1] 1 1 1 1 -> the stuff bit and four 1s make a run of five: a second one
    assert count_stuff_bits([0] * 5 + [1] * 4) == 2
    assert count_stuff_bits([0] * 10) == 2  # 00000[1]00000[1]


def test_classic_29bit_8byte_worst_case_at_250k_is_160_bits_640us() -> None:
    # Davis et al. 2007 eq 1: g = 54, n = 8: 54 + 64 + 13 + floor((54 + 64 - 1) / 4) = 160
    bits = frame_bits_worst(8)
    assert bits.total == 160
    assert Wire(250_000, timing="worst").duration_ns(bits) == 640_000


def test_classic_11bit_all_zero_frame_by_hand() -> None:
    # SOF, ID 0x000, RTR, IDE, r0, DLC 0: 19 dominant bits, whose CRC-15 is 0 (the register
    # never leaves 0): 34 zeros in a row, a stuff bit after every five: 6 stuff bits.
    # 34 + 6 + 13 (CRC delimiter, ACK, ACK delimiter, EOF 7, intermission 3) = 53 bits.
    bits = frame_bits_exact(0x000, b"", extended=False)
    assert (bits.total, bits.stuff) == (53, 6)


def test_classic_29bit_8byte_exact_case_by_hand() -> None:
    # StickSensors' identifier 0x0CFF1021 with eight zero bytes, SOF..CRC (118 bits):
    #   SOF 0 | base ID 01100111111 | SRR 1 IDE 1 | ext ID 110001000000100001
    #   | RTR r1 r0 000 | DLC 1000 | 64 x 0 | CRC 110111011100011 (0x6EE3)
    # Runs of five: the 10 ones (base ID bits 6..11, SRR, IDE, ext ID bits 1..2) give 2
    # stuff bits (after 5, and after the next 5 that restart at the stuff bit); the six
    # zeros in the ext ID give 1; then after the DLC's 1, 3 + 64 = 67 zeros give
    # floor(67 / 5) = 13; the CRC has no run of five: 16 stuff bits.
    # 118 + 16 + 13 = 147 bits: 588 µs at 250 kbit/s (the worst case is 160: 640 µs).
    region_crc = 0x6EE3
    bits = frame_bits_exact(0x0CFF1021, bytes(8))
    assert (bits.total, bits.stuff) == (147, 16)
    assert Wire(250_000).duration_ns(bits) == 588_000
    # the CRC in the comment is the one the model computed
    header = "0" + "01100111111" + "11" + "110001000000100001" + "000" + "1000" + "0" * 64
    assert crc15(int(c) for c in header) == region_crc


def test_fd_11bit_empty_frame_with_bit_rate_switch_by_hand() -> None:
    # Nominal phase: SOF + ID 0x000 + RRS + IDE = 14 zeros, FDF 1, res 0, BRS 1 (17 bits):
    # 2 stuff bits (after zeros 5 and 10); + ACK, ACK delimiter, EOF 7, intermission 3 (12):
    # 17 + 2 + 12 = 31. Data phase: ESI 0 + DLC 0000 = 5 zeros: 1 stuff bit; stuff count 4
    # + CRC-17, with 6 fixed stuff bits (one before the stuff count, one after every 4th
    # bit); CRC delimiter 1: 5 + 1 + 21 + 6 + 1 = 34.
    bits = frame_bits_exact(0x000, b"", extended=False, fd=True, brs=True)
    assert (bits.nominal, bits.data, bits.stuff) == (31, 34, 9)
    wire = Wire(500_000, 2_000_000)
    assert wire.duration_ns(bits) == 31 * 2_000 + 34 * 500
    # never longer than the bus-load module's worst case, and the worst case is its count
    worst = frame_bits_worst(0, extended=False, fd=True)
    assert worst.nominal >= bits.nominal
    assert worst.data >= bits.data


@pytest.mark.parametrize("n", [0, 1, 5, 8])
def test_exact_lengths_lie_between_unstuffed_and_worst_case(n: int) -> None:
    for payload in (bytes(n), bytes([0xFF] * n), bytes([0x55] * n), bytes(range(n))):
        exact = frame_bits_exact(0x18FF0000, payload)
        assert 54 + 8 * n + 13 <= exact.total <= frame_bits_worst(n).total


# ---- arbitration ---------------------------------------------------------------------


def test_three_nodes_lowest_identifier_wins_when_the_bus_goes_idle() -> None:
    order: list[str] = []
    wire = Wire(250_000, on_done=lambda f: order.append(f.node))
    # A starts alone at t = 0 with a low-priority frame; while it is on the wire, B, C and
    # A again queue frames; at the idle bus the lowest identifier goes first.
    first = wire.queue(0, 0x18FF0300, bytes(8), node="A:0300")
    b = wire.queue(10_000, 0x18FF0200, bytes(8), node="B:0200")
    c = wire.queue(20_000, 0x18FF0100, bytes(8), node="C:0100")
    a2 = wire.queue(30_000, 0x18FF0050, bytes(8), node="A:0050")
    wire.drain()
    assert order == ["A:0300", "A:0050", "C:0100", "B:0200"]
    assert first.start_ns == 0
    assert first.queue_ns == 0
    assert a2.start_ns == first.end_ns  # no gap: the intermission is in the frame
    assert c.start_ns == a2.end_ns
    assert b.start_ns == c.end_ns
    assert b.backlog == 0
    assert a2.backlog == 2
    # a frame that finds the bus idle starts at once
    late = wire.queue(b.end_ns + 1_000_000, 0x18FFFFFF, b"", node="D")
    assert wire.resolve(late).start_ns == late.ready_ns


def test_a_reaction_is_ready_when_the_frames_it_answers_have_arrived() -> None:
    wire = Wire(125_000)
    s1 = wire.queue(0, 0x0CFF1021, bytes(8), node="sensor")
    s2 = wire.queue(0, 0x0CFF1121, bytes(7), node="sensor")
    cmd = wire.queue(0, 0x0CFF2027, bytes(5), node="controller", after=[s1, s2])
    wire.resolve(cmd)
    assert cmd.ready_ns == s2.end_ns == cmd.start_ns


def test_an_error_frame_takes_its_bits() -> None:
    wire = Wire(250_000)
    bad = wire.queue(0, 0x0CFF2027, bytes(5), node="controller")
    after = wire.queue(0, 0x18FF3027, bytes(4), node="controller")
    wire.corrupt(bad)
    wire.drain()
    # cut after the ACK delimiter (EOF 7 + intermission 3 not sent), then error flag 6,
    # delimiter 8, intermission 3: 7 bit times more than the frame
    assert error_frame_bits() == 17
    assert bad.wire_ns == (bad.bits.total + 7) * 4_000
    assert after.start_ns == bad.end_ns


# ---- scenarios -------------------------------------------------------------------------


def test_bus_section_is_checked() -> None:
    spec, problems = parse_bus_timing({"timing": "exact", "bitrate": 125_000})
    assert spec.enabled
    assert spec.bitrate == 125_000
    assert not problems
    _, problems = parse_bus_timing({"timing": "fast", "bitrate": -1, "baud": 1})
    assert [k for k, _ in problems] == ["timing", "bitrate", "baud"]


def test_a_bus_section_with_mistakes_is_reported_with_its_line(tmp_path: Path) -> None:
    from hilcan.errors import ConfigError
    from hilcan.scenario import scenario_from_text

    text = load_scenario("pulsed").path.read_text() + '\n[bus]\ntiming = "fast"\n'
    with pytest.raises(ConfigError) as err:
        scenario_from_text(text, tmp_path / "bad.toml")
    line = text.splitlines().index('timing = "fast"') + 1
    assert any(
        p.startswith(f"{tmp_path / 'bad.toml'}:{line}: [bus] timing") for p in err.value.problems
    )
    good = text.replace('"fast"', '"worst"') + "bitrate = 125000\n"
    assert scenario_from_text(good, tmp_path / "good.toml").bus.bitrate == 125_000


def test_a_bitrate_too_slow_for_the_rate_is_reported_before_the_run() -> None:
    protocol = load_protocol("stick_cylinder")
    traffic = run_traffic(
        protocol,
        1 / 300,
        ["StickSensors", "StickPressures"],
        "ValveCommand",
        {"ValveStatus": 0.1, "ControllerStatus": 0.1},
    )
    assert fit_problem(traffic, 250_000, None, 300) is None
    # 125 kbit/s: 108 % with worst-case stuffing, below 100 % without stuff bits
    maybe = fit_problem(traffic, 125_000, None, 300)
    assert maybe is not None
    assert "may not carry" in maybe
    problem = fit_problem(traffic, 50_000, None, 300)
    assert problem is not None
    assert "cannot carry" in problem
    assert "250 kbit/s" in problem


def _run(
    tmp_path: Path,
    name: str,
    bitrate: int | None,
    timing: str = "exact",
    s: float = 0.5,
    faults: tuple[str, ...] = (),
) -> Path:
    scenario = with_faults(with_overrides(load_scenario("pulsed"), duration_s=s), faults)
    if bitrate is not None:
        scenario = with_bus_timing(scenario, timing, bitrate)
    config = BusConfig(interface="virtual", channel=f"hilcan-wire-{name}")
    out = tmp_path / f"{name}.mcap"
    return launcher.run(scenario, config, out, show_progress=False, say=lambda _: None).trace


def test_lockstep_with_bus_timing_is_deterministic(tmp_path: Path) -> None:
    a = TraceReader(_run(tmp_path, "a", 125_000))
    b = TraceReader(_run(tmp_path, "b", 125_000))
    # hilcan trace info: per-message latency and the measured load
    info = trace_info(a.path)["bus"]
    assert set(info["latency_us"]) >= {"StickSensors", "StickPressures", "ValveCommand"}
    assert 0.5 < info["load"] < 1.0  # 125 kbit/s: measured (exact) below the worst case
    cmd = info["latency_us"]["ValveCommand"]
    assert cmd["wire_p50_us"] == pytest.approx(cmd["latency_p50_us"] - cmd["queue_p50_us"], abs=9)
    topics = [WIRE_TOPIC, TRUTH_TOPIC, "/can/decoded/ValveCommand", "/can/decoded/StickSensors"]
    for topic in topics:
        ma = [(t, d) for _, t, d in a.messages([topic])]
        mb = [(t, d) for _, t, d in b.messages([topic])]
        assert len(ma) > 100, topic
        assert ma == mb, topic


def test_commands_arrive_after_their_sensor_set_and_the_plant_feels_it(tmp_path: Path) -> None:
    ideal = TraceReader(_run(tmp_path, "ideal", None))
    timed = TraceReader(_run(tmp_path, "timed", 250_000))
    rows = [d for _, _, d in timed.messages([WIRE_TOPIC])]
    sensors = {"StickSensors", "StickPressures"}
    by_cycle: dict[int, list[dict]] = {}
    dt_ns = round(1e9 / 300)
    for d in rows:
        if d["message"] in sensors:
            by_cycle.setdefault(round(d["ready_ns"] / dt_ns), []).append(d)
    commands = [d for d in rows if d["message"] == "ValveCommand"]
    assert len(commands) == 150
    for d in commands:  # ready when its cycle's last sensor frame arrived
        cycle = int(d["ready_ns"] // dt_ns)
        assert d["ready_ns"] == max(s["end_ns"] for s in by_cycle[cycle])
        assert d["end_ns"] - d["start_ns"] == round(d["bits"] * 4_000)  # 250 kbit/s
    # the bridge applied each at its arrival: its latency is the wire's
    summary = summarise(timed.path)
    first = commands[0]["end_ns"] / 1e9
    assert summary["latency max ms"] >= first * 1e3 - 1e-6
    assert "ValveCommand" in summary["bus latency p50/max µs"]
    # and the plant moves differently from the ideal bus (the command comes ~1.5 ms late)
    ti = [d for _, _, d in ideal.messages([TRUTH_TOPIC])]
    tt = [d for _, _, d in timed.messages([TRUTH_TOPIC])]
    assert len(ti) == len(tt)
    assert any(a != b for a, b in zip(ti, tt, strict=True))


def test_frames_the_bridge_rejects_are_followed_by_an_error_frame(tmp_path: Path) -> None:
    fault = 'bridge_rx = { bitflip_p = 1.0, ids = ["ValveCommand"], start_s = 0.1, stop_s = 0.12 }'
    trace = TraceReader(_run(tmp_path, "flip", 250_000, faults=(fault,)))
    rows = [d for _, _, d in trace.messages([WIRE_TOPIC])]
    errored = [d for d in rows if d["error_frame"]]
    assert [d["message"] for d in errored] == ["ValveCommand"] * 6  # 20 ms at 300 Hz
    for d in errored:  # the frame to its ACK delimiter, then 17 bits of error frame
        assert d["wire_s"] == pytest.approx((d["bits"] + 7) * 4e-6)
        later = [r["start_ns"] for r in rows if r["start_ns"] > d["start_ns"]]
        assert min(later) >= d["end_ns"]  # the bus is busy for it: nothing starts before


def test_an_overloaded_bus_is_warned_about_and_its_queue_grows(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING, logger="can_bridge.runner"):
        trace = TraceReader(_run(tmp_path, "slow", 50_000, "worst", 0.3))
    assert any("cannot carry" in r.getMessage() for r in caplog.records)
    pressures = [d for _, _, d in trace.messages([WIRE_TOPIC]) if d["message"] == "StickPressures"]
    queue = [d["queue_s"] for d in pressures]
    assert queue[-1] > 10 * queue[0] > 0  # the backlog grows through the run


# ---- the bus delay in the stability analysis -------------------------------------------


@pytest.mark.parametrize("delay_periods", [0.0, 0.3, 1.0, 1.7])
def test_delayed_hold_matches_a_fine_simulation(delay_periods: float) -> None:
    import numpy as np
    from scipy.linalg import expm

    from controller.stability import _delayed_zoh

    g, tau_v, dt = 0.0455, 0.01, 1 / 300
    a = np.array([[0.0, g], [0.0, -1.0 / tau_v]])
    b = np.array([[0.0], [1.0 / tau_v]])
    delay = delay_periods * dt
    ad, bd = _delayed_zoh(a, b, dt, delay)
    rng = np.random.default_rng(1)
    u = rng.normal(size=40)
    # the discrete model: state [x; u_{k-1}; ...]
    z = np.zeros((ad.shape[0], 1))
    discrete = []
    for k in range(len(u)):
        discrete.append(z[:2, 0].copy())
        z = ad @ z + bd * u[k]
    # a fine simulation of x' = A x + B u(t), u(t) = u_k from k T + delay on (0 before)
    n_sub = 600
    h = dt / n_sub
    step = expm(np.block([[a, b], [np.zeros((1, 3))]]) * h)
    x = np.zeros(2)
    fine = []
    for k in range(len(u)):
        fine.append(x.copy())
        for j in range(n_sub):
            t = k * dt + (j + 0.5) * h
            n_cmd = int(np.floor((t - delay) / dt + 1e-9))
            held = u[n_cmd] if n_cmd >= 0 else 0.0
            xu = step @ np.array([*x, held])
            x = xu[:2]
    assert np.allclose(np.array(discrete), np.array(fine), atol=1e-9 * np.max(np.abs(fine)) + 1e-12)


@pytest.mark.parametrize("delay_periods", [0.0, 0.4, 2.25])
def test_held_velocity_is_the_limit_of_a_fast_spool(delay_periods: float) -> None:
    import numpy as np

    from controller.stability import _delayed_zoh, _held_velocity

    g, dt = 0.0455, 1 / 300
    delay = delay_periods * dt
    fast = 1e-7  # a spool this fast follows its command at once
    a = np.array([[0.0, g], [0.0, -1.0 / fast]])
    b = np.array([[0.0], [1.0 / fast]])
    models = [_held_velocity(g, dt, delay), _delayed_zoh(a, b, dt, delay)]
    u = np.random.default_rng(2).normal(size=30)
    rods = []
    for ad, bd in models:
        z = np.zeros((ad.shape[0], 1))
        rod = []
        for value in u:
            rod.append(z[0, 0])
            z = ad @ z + bd * value
        rods.append(rod)
    assert np.allclose(rods[0], rods[1], rtol=0, atol=1e-7)  # the lag g*tau*du: ~1e-8 m
    assert max(abs(x) for x in rods[0]) > 1e-4  # the rod really moved


def test_bus_delay_in_the_sampled_loop_is_continuous_and_destabilises() -> None:
    import dataclasses

    from controller.stability import analyse
    from hilcan.commands.analyze import loop_parameters

    base = loop_parameters(load_scenario("pulsed"))
    ideal = analyse(base)
    tiny = analyse(dataclasses.replace(base, bus_delay_s=1e-9))
    assert tiny.margins.phase_deg == pytest.approx(ideal.margins.phase_deg, abs=1e-3)
    assert tiny.margins.gain == pytest.approx(ideal.margins.gain, rel=1e-4)
    assert ideal.stable
    late = analyse(dataclasses.replace(base, bus_delay_s=0.03))
    assert not late.stable
    assert late.closed_loop_unstable > 0  # the poles say so too, not only the Nyquist count
    # one period of bus delay costs phase margin
    one = analyse(dataclasses.replace(base, bus_delay_s=base.dt_s))
    assert one.margins.phase_deg < ideal.margins.phase_deg


@pytest.mark.slow
def test_bus_timing_across_two_processes_gives_the_embedded_trace(tmp_path: Path) -> None:
    """The wire model lives in the bridge: two processes over udp_multicast (private
    network namespace) give the same wire records and plant as one process."""
    import subprocess
    import sys

    from test_cosim import netns_prefix

    out = tmp_path / "two.mcap"
    cmd = [
        *netns_prefix(),
        sys.executable,
        "-m",
        "hilcan",
        "run",
        "--scenario",
        "pulsed",
        "--duration",
        "0.5",
        "--bus-timing",
        "--bus-bitrate",
        "125000",
        "--interface",
        "udp_multicast",
        "--no-progress",
        "--out",
        str(out),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "bus latency p50/max µs" in proc.stdout
    two = TraceReader(out)
    nodes = {d["node"] for _, _, d in two.messages(["/can/frames"])}
    assert nodes == {"bridge", "controller"}
    one = TraceReader(_run(tmp_path, "one", 125_000))
    for topic in (WIRE_TOPIC, TRUTH_TOPIC):
        a = [(t, d) for _, t, d in one.messages([topic])]
        b = [(t, d) for _, t, d in two.messages([topic])]
        assert len(a) > 100, topic
        assert a == b, topic


# ---- realtime: frames paced at the model's times (can_bridge.pacedbus) ------------------


def test_paced_bus_releases_frames_in_arbitration_order_at_their_modelled_end() -> None:
    import time

    import can

    from can_bridge.pacedbus import PacedBus

    inner = can.Bus(interface="virtual", channel="hilcan-wire-paced")
    peer = can.Bus(interface="virtual", channel="hilcan-wire-paced")
    carried = []
    paced = PacedBus(inner, Wire(125_000), on_done=carried.append)
    try:
        ids = [0x18FF0300, 0x18FF0200, 0x18FF0100]
        for arb_id in ids:
            paced.send(can.Message(arbitration_id=arb_id, data=bytes(8), is_extended_id=True))
        got = []
        for _ in ids:
            msg = peer.recv(2.0)
            assert msg is not None
            got.append((msg.arbitration_id, time.monotonic_ns() - paced.t0_ns))
        # the first finds the bus idle; then the lowest identifier wins
        assert [i for i, _ in got] == [0x18FF0300, 0x18FF0100, 0x18FF0200]
        for (arb_id, seen_ns), frame in zip(got, carried, strict=True):
            assert frame.arb_id == arb_id
            assert seen_ns >= frame.end_ns  # never before the model says it has arrived
            assert seen_ns <= frame.end_ns + 50_000_000  # late only by the host's scheduling
        assert carried[1].start_ns == carried[0].end_ns  # back to back: the bus was busy
        # and a frame the peer sends reaches the node after its own wire time
        start = time.monotonic_ns()
        peer.send(can.Message(arbitration_id=0x0CFF2027, data=bytes(5), is_extended_id=True))
        msg = paced.recv(2.0)
        assert msg is not None
        assert msg.arbitration_id == 0x0CFF2027
        assert time.monotonic_ns() - start >= Wire(125_000).duration_ns(carried[-1].bits)
        assert carried[-1].arb_id == 0x0CFF2027
        assert time.monotonic_ns() - paced.t0_ns >= carried[-1].end_ns
    finally:
        paced.shutdown()
        inner.shutdown()
        peer.shutdown()


def test_the_vm_pacing_probe_holds_on_the_virtual_bus(capsys: pytest.CaptureFixture[str]) -> None:
    """tests/vm/pace_probe.py (the VM's paced-vcan step) on python-can's virtual bus, whose
    receive timestamps are taken in the send call: its checks hold here too, and it reports
    the model's arbitration order (D, C, then B behind A) and the frames' wire times."""
    from vm.pace_probe import main

    assert main(["hilcan-pace-probe", "--interface", "virtual", "--bitrate", "20000",
                 "--bursts", "12", "--period-ms", "50"]) == 0  # fmt: skip
    out = capsys.readouterr().out
    orders = next(line for line in out.splitlines() if line.startswith("pace20k: "))
    assert "'ADCB'" in orders, orders  # (a stalled host may add others)
    # A (29-bit, 8 bytes) on the idle bus: 142 stuffed bits at 20 kbit/s in every burst
    assert "metric pace20k_A_wire_p50_us=7100" in out
    assert "metric pace20k_wire_mismatches=0" in out


def test_realtime_with_bus_timing_delays_the_sensor_set_by_its_wire_time(tmp_path: Path) -> None:
    from hilcan.summary import latency_breakdown

    scenario = with_overrides(load_scenario("pulsed"), mode="realtime", duration_s=1.0)
    scenario = with_bus_timing(scenario, "exact", 250_000)
    config = BusConfig(interface="virtual", channel="hilcan-wire-rt")
    out = tmp_path / "rt.mcap"
    trace = launcher.run(scenario, config, out, show_progress=False, say=lambda _: None).trace
    segments = latency_breakdown(TraceReader(trace))
    # the set is complete when StickPressures has arrived: at least the two frames' wire
    # time after the send (StickSensors 141..143 + StickPressures 128..131 bits at 4 µs)
    assert segments["sensors to controller"]["p50_us"] >= (141 + 128) * 4.0
    assert segments["command to bridge"]["p50_us"] >= 110 * 4.0  # ValveCommand, 5 bytes
    summary = summarise(trace)
    assert "ValveCommand" in summary["bus latency p50/max µs"]
