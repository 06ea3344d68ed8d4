"""Signed sensor sets and freshness across sessions (issue 12, item 7).

The SecOC-style profile signs each sensor set with one authenticator frame
(``StickSensorsAuth``) whose MAC covers the set's frames; the controller acts on a
set only when it verifies. Freshness values carry a session number that each node
keeps in ``[security] state_dir``, so frames recorded in one session are refused
in the next. Checked frame by frame here, then on lockstep co-simulations with a
rogue node forging sensor sets, in one process and across processes.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import can
import pytest
from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC

from can_bridge.protocol import RxResult, RxStatus, frame_bits_worst_case, load_protocol
from can_bridge.protocol.codec import Sender
from can_bridge.protocol.frames import from_can_message, to_can_message
from can_bridge.protocol.secoc import (
    SESSION_LOOKAHEAD,
    CommandKey,
    SecuredProtocol,
    SecuritySpec,
    SessionStore,
    secured_layout,
    signed_sets,
)
from can_bridge.runner import run_bridge
from can_bridge.trace import EVENTS_TOPIC, FRAMES_TOPIC, INTERNALS_TOPIC, TraceReader
from controller.runner import run_controller
from hilcan.errors import ConfigError, ProtocolError
from hilcan.scenario import load_scenario, with_overrides

ROOT = Path(__file__).parent.parent
PLAIN = load_protocol("stick_cylinder")
KEY = bytes.fromhex("000102030405060708090a0b0c0d0e0f")
SET = ("StickSensors", "StickPressures")
AUTH = "StickSensorsAuth"
COMMAND = {"Mode": "ACTIVE", "CycleEcho": 7, "SpoolCommand": 1.25}
FORGED_M = 0.9  # an extension the pulsed runs never reach (they stay near 0.47 m)
FORGE_EVERY = 4  # cycles


def secured(state: Path | None = None, key: bytes = KEY) -> SecuredProtocol:
    return SecuredProtocol(
        PLAIN, CommandKey(key, source="test"), freshness_window=300, state_dir=state
    )


class Machine:
    """The sending side of one session: the sensor ECU's set and the controller's command."""

    def __init__(self, proto: SecuredProtocol) -> None:
        self.sensors = [proto.sender(m) for m in SET]
        self.auth = proto.set_sender(AUTH)
        self.command = proto.sender("ValveCommand")

    def sensor_set(self, k: int, extension_m: float = 0.47) -> list[tuple[int, bytes]]:
        s, p = self.sensors
        frames = [
            s.encode({"SensorStatus": 3, "Cycle": k % 256, "Extension": extension_m,
                      "LoadPinForce": 100.0 + k}),
            p.encode({"SensorStatus": 3, "Cycle": k % 256, "PressureA": 1e6, "PressureB": 2e6}),
        ]  # fmt: skip
        return [
            *frames,
            self.auth.encode(k % 256, {m: d for m, (_, d) in zip(SET, frames, strict=False)}),
        ]

    def commands(self, n: int) -> list[tuple[int, bytes]]:
        return [self.command.encode({**COMMAND, "CycleEcho": k % 256}) for k in range(n)]


def receivers(proto: SecuredProtocol):
    return proto.receivers([*SET, AUTH, "ValveCommand"])


# ---- the set authenticator frame --------------------------------------------------------------


def test_the_set_authenticator_macs_the_whole_set_its_cycle_and_the_full_freshness() -> None:
    proto = secured()
    machine = Machine(proto)
    for k in range(3):
        frames = machine.sensor_set(k)
    (_, s), (_, p), (arb_id, auth) = frames
    spec = proto.message(AUTH)
    assert arb_id == spec.arbitration_id
    assert len(auth) == 8
    assert spec.sender == "SENSOR_ECU"
    # independently: CMAC(data ID ‖ StickSensors ‖ StickPressures ‖ bytes 1..2 ‖ FV 2), 5 bytes
    cmac = CMAC(algorithms.AES(KEY))
    cmac.update(spec.data_id.to_bytes(2, "big") + s + p + auth[1:3] + (2).to_bytes(8, "big"))
    assert auth[3:] == cmac.finalize()[:5]
    assert auth[1] & 0x0F == 2
    assert auth[2] == 2
    assert signed_sets(proto, SET) == (AUTH,)
    assert signed_sets(PLAIN, SET) == ()


def test_a_set_with_one_frame_forged_replayed_or_missing_is_refused() -> None:
    proto = secured()
    machine, rx = Machine(proto), receivers(proto)
    for k in range(4):
        assert all(rx.check(*f).ok for f in machine.sensor_set(k))
    # a rogue with the DBC: the next StickSensors with the next E2E counter, its own value
    (s_id, _s), (p_id, p), auth = machine.sensor_set(4)
    counter = rx["StickSensors"]._last_counter + 1
    _, forged = Sender(proto.message("StickSensors"), counter % 15).encode(
        {"SensorStatus": 3, "Cycle": 4, "Extension": FORGED_M, "LoadPinForce": 0.0}
    )
    assert rx.check(s_id, forged).ok  # plain E2E cannot tell it from the genuine frame
    assert rx.check(p_id, p).ok
    result = rx.check(*auth)
    assert result.status is RxStatus.AUTH_FAILED
    assert "forged, replayed" in result.detail
    # a sensor frame of an earlier cycle played back in its place fails the same way
    rx2 = receivers(secured())
    machine2 = Machine(secured())
    old = [machine2.sensor_set(k) for k in range(16)]
    for k in range(15):
        assert all(rx2.check(*f).ok for f in old[k])
    rx2.check(*old[0][0])  # StickSensors of cycle 0: its counter fits again 15 frames on
    (_, _), p15, a15 = old[15]
    rx2.check(*p15)
    assert rx2.check(*a15).status is RxStatus.AUTH_FAILED
    # a set whose StickPressures never arrived
    rx3, machine3 = receivers(secured()), Machine(secured())
    s0, _, a0 = machine3.sensor_set(0)
    rx3.check(*s0)
    result = rx3.check(*a0)
    assert result.status is RxStatus.AUTH_FAILED
    assert "incomplete: no StickPressures" in result.detail


def test_a_corrupted_authenticator_is_a_crc_failure_and_a_set_needs_all_its_frames() -> None:
    proto = secured()
    machine, rx = Machine(proto), receivers(proto)
    *_, (arb_id, auth) = machine.sensor_set(0)
    for byte in range(8):
        bad = bytearray(auth)
        bad[byte] ^= 0x10
        assert rx[AUTH].check(arb_id, bytes(bad)).status is RxStatus.WRONG_CRC
    with pytest.raises(ProtocolError, match="no StickPressures frame"):
        machine.auth.encode(1, {"StickSensors": bytes(8)})


# ---- sessions ------------------------------------------------------------------------------


def test_each_sender_takes_a_new_session_and_keeps_it_in_the_state_dir(tmp_path: Path) -> None:
    state = tmp_path / "state"
    first = secured(state).sender("ValveCommand")
    second = secured(state).sender("ValveCommand")
    assert (first.freshness >> 32, second.freshness >> 32) == (1, 2)
    assert first.freshness & 0xFFFF_FFFF == 0
    assert second.counter == (2 << 32) % 15
    assert (state / "stick_cylinder.ValveCommand.tx").read_text() == "2\n"
    assert secured(state).set_sender(AUTH).freshness == 1 << 32  # its own counter
    assert secured().sender("ValveCommand").freshness == 0  # no state dir: session 0
    (state / "stick_cylinder.ValveCommand.tx").write_text("many\n")
    with pytest.raises(ConfigError, match=r"ValveCommand.tx: 'many' is not a session number"):
        secured(state).sender("ValveCommand")


def test_frames_recorded_in_session_1_are_refused_in_session_2(tmp_path: Path) -> None:
    """Both nodes restart between the sessions (a new run), with their state dir kept."""
    state = tmp_path / "state"
    session1 = Machine(secured(state))
    rx1 = receivers(secured(state))
    recorded = [f for k in range(40) for f in session1.sensor_set(k)] + session1.commands(40)
    assert all(rx1.check(*f).ok for f in recorded)
    assert (state / f"stick_cylinder.{AUTH}.rx").read_text() == "1\n"

    session2 = Machine(secured(state))  # both ends restarted
    rx2 = receivers(secured(state))
    # replayed from the start of session 1: in session 0 these would fit the window
    replayed = [rx2.check(*f) for f in recorded]
    by_message = {r.message: r.status for r in replayed if r.message in (AUTH, "ValveCommand")}
    assert by_message == {AUTH: RxStatus.AUTH_FAILED, "ValveCommand": RxStatus.AUTH_FAILED}
    assert sum(r.ok for r in replayed if r.message in (AUTH, "ValveCommand")) == 0
    # the genuine session 2 is accepted: every command, every set once the plain E2E
    # counters (which the replayed sensor frames moved) are back in step
    sets = [[rx2.check(*f).ok for f in session2.sensor_set(k)] for k in range(40)]
    assert all(all(s) for s in sets[1:]), sets[:3]
    assert all(rx2.check(*f).ok for f in session2.commands(40))
    rx2b = receivers(secured(state))
    session3 = Machine(secured(state))
    assert all(rx2b.check(*f).ok for k in range(20) for f in session3.sensor_set(k))
    assert all(rx2b.check(*f).ok for f in session3.commands(20))
    assert rx2b[AUTH].session == 3


def test_without_a_state_dir_the_replay_across_sessions_is_accepted() -> None:
    """What the session counter is for: the same replay without it gets through."""
    recorded = Machine(secured()).commands(40)
    rx = receivers(secured())
    assert all(rx.check(*f).ok for f in recorded)


def test_a_sender_restarted_alone_is_accepted_a_receiver_restarted_alone_waits(
    tmp_path: Path,
) -> None:
    state = tmp_path / "state"
    rx = receivers(secured(state))
    machine = Machine(secured(state))
    assert all(rx.check(*f).ok for f in machine.commands(100))
    # the controller restarts: new session, its frames accepted by the valve that kept running
    # (its first frame re-syncs the E2E counter, as after any sender restart)
    restarted = Machine(secured(state))
    results = [rx.check(*f).status for f in restarted.commands(100)]
    assert results[0] is RxStatus.WRONG_SEQUENCE
    assert set(results[1:]) == {RxStatus.OK}
    assert rx["ValveCommand"].session == 2
    # a sender restarted more often than the lookahead without a frame heard: locked out
    for _ in range(SESSION_LOOKAHEAD):
        secured(state).sender("ValveCommand")
    late = Machine(secured(state)).commands(3)
    assert [rx.check(*f).status for f in late] == [RxStatus.AUTH_FAILED] * 3
    # the receiver restarts alone: the session it last accepted is over for it (fail-safe)
    same = receivers(secured(state))
    assert same.check(*restarted.commands(1)[0]).status is RxStatus.AUTH_FAILED


def test_session_store_read_and_write(tmp_path: Path) -> None:
    store = SessionStore(tmp_path / "a" / "b", "stick_cylinder")
    assert store.read("ValveCommand", "rx") == 0
    store.write("ValveCommand", "rx", 7)
    assert store.read("ValveCommand", "rx") == 7
    assert store.next_tx("ValveCommand") == 1
    assert sorted(p.name for p in store.folder.iterdir()) == [
        "stick_cylinder.ValveCommand.rx",
        "stick_cylinder.ValveCommand.tx",
    ]


def test_scenario_state_dir_is_resolved_against_the_scenario(tmp_path: Path) -> None:
    (tmp_path / "valve.key").write_bytes(KEY)
    (tmp_path / "valve.key").chmod(0o600)
    path = write_scenario(tmp_path, security=True)
    assert load_scenario(path).security.state_dir == str(tmp_path / "state")
    (tmp_path / "file").write_text("")
    path.write_text(path.read_text().replace('state_dir = "state"', 'state_dir = "file"'))
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    assert any("state_dir" in p and "not a folder" in p for p in err.value.problems)


# ---- a rogue node forging sensor sets, on a lockstep co-simulation -----------------------------

ROGUE = (
    'rogue = [{ kind = "masquerade", message = "StickSensors", counter = "next", start_s = 0.5, '
    f"signals = {{ Extension = {FORGED_M} }} }}, "
    '{ kind = "masquerade", message = "StickPressures", counter = "next", start_s = 0.5 }]'
)


def write_scenario(folder: Path, *, security: bool) -> Path:
    text = (ROOT / "hilcan/scenarios/pulsed.toml").read_text()
    if security:
        text += textwrap.dedent(
            """
            [security]
            command_key_file = "valve.key"
            state_dir = "state"
            """
        )
    path = folder / ("secured.toml" if security else "plain.toml")
    path.write_text(text)
    return path


def hilcan_run(
    folder: Path, scenario: Path, out: str, *extra: str, prefix: tuple[str, ...] = ()
) -> TraceReader:
    cmd = [
        *prefix, sys.executable, "-m", "hilcan", "run", "--scenario", str(scenario),
        "--duration", "1.5", "--no-progress", "--out", out, *extra,
    ]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=folder)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return TraceReader(folder / out)


def forged_sets_acted_on(trace: TraceReader) -> tuple[int, int]:
    """(cycles whose law ran on the forged extension, cycles the law ran)."""
    l_m = [r["l_m"] for _, _, r in trace.messages([INTERNALS_TOPIC]) if "l_m" in r]
    return sum(abs(x - FORGED_M) < 1e-5 for x in l_m), len(l_m)


def controller_drops(trace: TraceReader) -> dict[str, int]:
    return json.loads(trace.metadata()["controller_summary"]["json"])["frames_dropped"]


def rogue_run(tmp_path: Path, security: bool, prefix: tuple[str, ...] = ()) -> TraceReader:
    (tmp_path / "valve.key").write_bytes(KEY)
    (tmp_path / "valve.key").chmod(0o600)
    scenario = write_scenario(tmp_path, security=security)
    extra = ("--interface", "udp_multicast") if prefix else ()
    return hilcan_run(tmp_path, scenario, "r.mcap", *extra, "--fault", ROGUE, prefix=prefix)


def run_with_sensor_forger(tmp_path: Path, profile_on: bool) -> tuple[TraceReader, int]:
    """Bridge, controller and a forger on one virtual bus, lockstep. As soon as it hears
    the last frame of every FORGE_EVERY-th genuine set, the forger sends the next cycle's
    set itself: next
    E2E counters, next Cycle, valid CRCs, the sensor ECU's source address, an extension of
    FORGED_M; with the profile on, also the set's authenticator, under a key of its own."""
    scenario = with_overrides(load_scenario("pulsed"), duration_s=1.5)
    if profile_on:
        key = tmp_path / "valve.key"
        key.write_bytes(KEY)
        key.chmod(0o600)
        spec = SecuritySpec(command_key_file=str(key), state_dir=str(tmp_path / "state"))
        scenario = dataclasses.replace(scenario, security=spec)
    channel = f"secoc-sensors-{os.getpid()}-{profile_on}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
    layout = secured_layout(PLAIN) if profile_on else PLAIN
    forger_auth = secured(key=b"rogue has no key").set_sender(AUTH)
    ready, stop = threading.Event(), threading.Event()
    sent = [0]
    nodes = []

    def on_ready(node: object) -> None:
        nodes.append(node)
        ready.set()

    def controller() -> None:
        run_controller(
            scenario, buses[1], tmp_path / "c.mcap", max_cycles=scenario.n_ticks,
            sensor_timeout_s=1.0, on_ready=on_ready,
        )  # fmt: skip

    def forger() -> None:
        last: dict[str, RxResult] = {}
        while not stop.is_set():
            msg = buses[2].recv(timeout=0.05)
            frame = from_can_message(msg) if msg is not None else None
            result = layout.decode(*frame) if frame is not None else None
            if result is None or not result.ok or result.message not in SET:
                continue
            last[result.message] = result
            if result.message != SET[-1] or len(last) < len(SET):
                continue
            if int(result.signals["Cycle"]) % FORGE_EVERY:
                continue  # between attacks the controller's E2E state settles again
            cycle = (int(result.signals["Cycle"]) + 1) % 256
            forged = {}
            for name, genuine in last.items():
                spec = PLAIN.message(name)
                values = {k: genuine.signals[k] for k in spec.payload_signals}
                values["Cycle"] = cycle
                if name == "StickSensors":
                    values["Extension"] = FORGED_M
                _, forged[name] = Sender(spec, (int(genuine.counter) + 1) % 15).encode(values)
                buses[2].send(to_can_message(spec.arbitration_id, forged[name]))
            if profile_on:
                buses[2].send(to_can_message(*forger_auth.encode(cycle, forged)))
            sent[0] += 1

    threads = [threading.Thread(target=controller), threading.Thread(target=forger)]
    threads[0].start()
    assert ready.wait(10)
    threads[1].start()
    try:
        run_bridge(scenario, buses[0], tmp_path / "b.mcap", lockstep_wait_s=1.0)
    finally:
        stop.set()
        nodes[0].stop()  # a cycle whose set was lost is one the controller never counts
        for t in threads:
            t.join(10)
        for b in buses:
            b.shutdown()
    return TraceReader(tmp_path / "c.mcap"), sent[0]


def test_plain_e2e_lets_forged_sensor_sets_drive_the_controller(tmp_path: Path) -> None:
    trace, sent = run_with_sensor_forger(tmp_path, profile_on=False)
    forged, ran = forged_sets_acted_on(trace)
    assert sent >= 100, sent
    assert forged >= 50, (sent, forged, ran)  # the law ran on the forger's data


def test_signed_sensor_sets_stop_the_forger(tmp_path: Path) -> None:
    trace, sent = run_with_sensor_forger(tmp_path, profile_on=True)
    forged, ran = forged_sets_acted_on(trace)
    assert sent >= 100, sent
    assert forged == 0, (sent, forged, ran)
    assert ran >= 150  # the genuine sets between the attacks were acted on
    assert controller_drops(trace).get("auth_failed", 0) >= sent


def test_with_signed_sensors_the_controller_never_acts_on_a_forged_set(tmp_path: Path) -> None:
    trace = rogue_run(tmp_path, security=True)
    forged, ran = forged_sets_acted_on(trace)
    assert forged == 0
    assert ran >= 150
    assert controller_drops(trace).get("auth_failed", 0) >= 100
    events = [e["detail"] for _, _, e in trace.messages([EVENTS_TOPIC])]
    assert any(e.get("message") == AUTH and e.get("reason") == "auth_failed" for e in events)


@pytest.mark.slow
def test_signed_sensors_and_sessions_across_processes(tmp_path: Path) -> None:
    """Bridge, controller and rogue as three processes on udp_multicast in a private
    namespace; then two more runs with the same state dir, the third with the first
    session's frames replayed onto the bus by a fourth process."""
    from test_cosim import netns_prefix

    prefix = tuple(netns_prefix())
    layout = secured_layout(PLAIN)
    trace = rogue_run(tmp_path, security=True, prefix=prefix)
    forged, ran = forged_sets_acted_on(trace)
    assert forged == 0
    assert ran >= 150
    # Across processes the rogue's frames race the genuine ones: how many sets it spoils
    # depends on the scheduling (CI once counted 98 of the ~300 in its window, under load);
    # every one it spoils fails its MAC, and none is acted on (above).
    assert controller_drops(trace).get("auth_failed", 0) >= 50
    state = tmp_path / "state"
    assert (state / f"stick_cylinder.{AUTH}.rx").read_text() == "1\n"

    # session 2, clean; its frames are recorded and replayed into session 3
    scenario = write_scenario(tmp_path, security=True)
    run2 = hilcan_run(tmp_path, scenario, "s2.mcap", "--interface", "udp_multicast", prefix=prefix)
    secured_ids = {layout.message(m).arbitration_id for m in (AUTH, "ValveCommand")}
    recorded = [  # the frames the freshness protects (a replayed plain one fails the set MAC)
        (d["id"], bytes(d["data"]).hex())
        for _, _, d in run2.messages([FRAMES_TOPIC])
        if d["direction"] == "tx" and d["id"] in secured_ids
    ]
    assert controller_drops(run2).get("auth_failed", 0) == 0
    frames_file = tmp_path / "s2.json"
    frames_file.write_text(json.dumps(recorded))
    replayer = tmp_path / "replay.py"
    replayer.write_text(REPLAYER)
    # session 3, with the replayer started beside it in the same namespace
    inner = (
        f"{sys.executable} {replayer} {frames_file} & R=$!; "
        f"{sys.executable} -m hilcan run --scenario {scenario} --duration 3 --no-progress "
        "--out s3.mcap --interface udp_multicast; rc=$?; kill $R; wait; exit $rc"
    )
    proc = subprocess.run(
        [*prefix, "sh", "-c", inner], capture_output=True, text=True, timeout=600, cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    run3 = TraceReader(tmp_path / "s3.mcap")
    # every replayed frame that reached a node was refused for its MAC and freshness
    replayed = {f"{arb_id:08X}#{data.upper()}" for arb_id, data in recorded}
    dropped = [
        e["detail"]
        for _, _, e in run3.messages([EVENTS_TOPIC])
        if e["kind"] == "frame_dropped" and e["detail"].get("frame") in replayed
    ]
    assert {d["reason"] for d in dropped} == {"auth_failed"}
    by_message = collections.Counter(d["message"] for d in dropped)
    # how many replays land inside the run follows the machine's load and the loop's speed
    # (a lockstep run of 1.5 s lasted a fraction of a second of wall time: a loaded CI
    # machine gave 76 and 32, later 29 and 8 at 100 replays/s): that some reached each
    # node, and all were refused, is the property; 500 replays/s over 3 s make it robust
    assert by_message[AUTH] >= 10, by_message  # at the controller
    assert by_message["ValveCommand"] >= 10, by_message  # at the valve ECU
    assert (state / f"stick_cylinder.{AUTH}.rx").read_text() == "3\n"
    assert (state / "stick_cylinder.ValveCommand.rx").read_text() == "3\n"


REPLAYER = """\
\"\"\"Play recorded frames back onto the bus, paced, until killed (at most 120 s).\"\"\"
import json, sys, time
import can
frames = json.load(open(sys.argv[1]))
bus = can.Bus(interface="udp_multicast", channel="239.74.163.2", fd=False)
t0 = time.monotonic()
while time.monotonic() - t0 < 120:
    for arb_id, data in frames:
        bus.send(can.Message(arbitration_id=arb_id, data=bytes.fromhex(data), is_extended_id=True))
        time.sleep(0.002)
"""


def test_bus_load_secoc_shows_the_set_frame_and_the_extra_bits(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from hilcan.cli import main

    assert main(["bus-load", "--secoc"]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line.split() for line in out.splitlines() if line.strip()}
    assert rows[AUTH][1:3] == ["0x0cff1221", "8"]
    hz = 1e6 / PLAIN.message("ValveCommand").cycle_time_us
    extra = (frame_bits_worst_case(8) - frame_bits_worst_case(5) + frame_bits_worst_case(8)) * hz
    assert f"+{extra:.0f} bit/s over the plain protocol's" in out


def test_the_codec_bench_reports_each_authenticated_frame(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from bench.codec import codec_costs, print_report

    codec = codec_costs(20, 2)
    assert set(codec["secoc"]) == {"stick_cylinder:ValveCommand", f"stick_cylinder:{AUTH}"}
    for row in codec["secoc"].values():
        assert 0 < row["encode_mac_us"] < 1e4
        assert 0 < row["check_verify_us"] < 1e4
    print_report(codec, None)
    out = capsys.readouterr().out
    assert "SecOC-style profile" in out
    assert f"stick_cylinder:{AUTH}" in out
