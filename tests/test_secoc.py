"""The authenticated command profile (SecOC-style): AES-CMAC against RFC 4493, the frame
layout, freshness, key handling, and a masquerading node on a lockstep co-simulation."""

from __future__ import annotations

import dataclasses
import os
import threading
from pathlib import Path

import can
import numpy as np
import pytest
from cosim_checks import pulse_ratio
from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC

from can_bridge.bus import BusConfig
from can_bridge.protocol import RxStatus, bus_load, frame_bits_worst_case, load_protocol, secoc
from can_bridge.protocol.frames import from_can_message, to_can_message
from can_bridge.protocol.secoc import (
    CommandKey,
    SecuredProtocol,
    SecuritySpec,
    read_key,
    secured_layout,
)
from can_bridge.runner import run_bridge
from can_bridge.trace import INTERNALS_TOPIC, TRUTH_TOPIC, TraceReader
from controller.design import steady_state_ratio
from controller.runner import run_controller
from hilcan import launcher
from hilcan.errors import ConfigError
from hilcan.scenario import SCENARIO_DIR, load_scenario, with_overrides

PLAIN = load_protocol("stick_cylinder")
KEY = bytes.fromhex("000102030405060708090a0b0c0d0e0f")
WINDOW = 300
COMMAND = {"Mode": "ACTIVE", "CycleEcho": 7, "SpoolCommand": 1.25}


def write_key(path: Path, content: bytes = KEY) -> Path:
    """A key file only its owner may read, as a key file should be."""
    path.write_bytes(content)
    path.chmod(0o600)
    return path


def secured(key: bytes = KEY, window: int = WINDOW) -> SecuredProtocol:
    return SecuredProtocol(PLAIN, CommandKey(key, source="test"), freshness_window=window)


def frames(protocol: SecuredProtocol, n: int, freshness: int = 0) -> list[tuple[int, bytes]]:
    sender = protocol.sender("ValveCommand", freshness=freshness)
    return [
        sender.encode({**COMMAND, "CycleEcho": k % 256, "SpoolCommand": (k % 9 - 4) * 0.5})
        for k in range(n)
    ]


# ---- AES-CMAC: the RFC 4493 vectors (§4), through the code path the frames use -------------

RFC4493_KEY = "2b7e151628aed2a6abf7158809cf4f3c"
RFC4493 = [
    ("", "bb1d6929e95937287fa37d129b756746"),
    ("6bc1bee22e409f96e93d7e117393172a", "070a16b46b4d4144f79bdd9dd04a287c"),
    (
        "6bc1bee22e409f96e93d7e117393172aae2d8a571e03ac9c9eb76fac45af8e5130c81c46a35ce411",
        "dfa66747de9ae63030ca32611497c827",
    ),
    (
        "6bc1bee22e409f96e93d7e117393172aae2d8a571e03ac9c9eb76fac45af8e51"
        "30c81c46a35ce411e5fbc1191a0a52eff69f2445df4f9b17ad2b417be66c3710",
        "51f0bebf7e3b9d92fc49741779363cfe",
    ),
]


@pytest.mark.parametrize(("message", "tag"), RFC4493)
def test_aes_cmac_matches_rfc4493(message: str, tag: str) -> None:
    key = CommandKey(bytes.fromhex(RFC4493_KEY), source="RFC 4493")
    assert key.mac(bytes.fromhex(message)).hex() == tag
    # a second MAC from the same key context is not disturbed by the first
    assert key.mac(bytes.fromhex(message)).hex() == tag


def test_authenticator_is_the_truncated_cmac_over_data_id_payload_and_full_freshness() -> None:
    key = CommandKey(bytes.fromhex(RFC4493_KEY), source="RFC 4493")
    data_id, payload, freshness = "0102", "6bc1bee22e409f96", "0000000000000304"
    expected = key.mac(bytes.fromhex(data_id + payload + freshness))[:3]
    assert key.authenticator(0x0102, bytes.fromhex(payload), 0x0304, 3) == expected


# ---- the frame ------------------------------------------------------------------------------


def test_secured_frame_is_the_plain_frame_then_the_mac_then_the_crc_over_all() -> None:
    proto = secured()
    spec = proto.message("ValveCommand")
    assert (spec.dlc, PLAIN.message("ValveCommand").dlc) == (8, 5)
    assert spec.arbitration_id == PLAIN.message("ValveCommand").arbitration_id
    assert spec.payload_signals == PLAIN.message("ValveCommand").payload_signals
    plain = PLAIN.sender("ValveCommand")
    for freshness, (arb_id, data) in enumerate(frames(proto, 40)):
        signals = proto.decode(arb_id, data).signals  # E2E CRC over all 8 bytes
        values = {k: signals[k] for k in ("Mode", "CycleEcho", "SpoolCommand")}
        _, plain_data = plain.encode(values)
        assert data[1:5] == plain_data[1:5]  # counter (= freshness mod 15), mode, echo, spool
        assert signals["Counter"] == freshness % 15
        cmac = CMAC(algorithms.AES(KEY))  # an independent computation of the MAC
        cmac.update(spec.data_id.to_bytes(2, "big") + data[1:5] + freshness.to_bytes(8, "big"))
        assert data[5:] == cmac.finalize()[:3]


def test_round_trip_across_counter_wraps() -> None:
    proto = secured()
    rx = proto.receiver("ValveCommand")
    sent = frames(proto, 100)
    results = [rx.check(*f) for f in sent]
    assert [r.status for r in results] == [RxStatus.OK] * 100
    assert results[42].signals["SpoolCommand"] == pytest.approx((42 % 9 - 4) * 0.5)
    assert (rx.freshness, rx.accepted, rx.lost) == (99, 100, 0)


def test_the_plain_and_the_secured_profile_do_not_accept_each_other() -> None:
    proto = secured()
    arb_id, data = PLAIN.sender("ValveCommand").encode(COMMAND)
    result = proto.receiver("ValveCommand").check(arb_id, data)
    assert result.status is RxStatus.AUTH_FAILED
    assert "not authenticated" in result.detail
    arb_id, data = proto.sender("ValveCommand").encode(COMMAND)
    assert PLAIN.receiver("ValveCommand").check(arb_id, data).status is RxStatus.DECODE_ERROR


def test_corruption_is_still_a_crc_failure() -> None:
    proto = secured()
    rx = proto.receiver("ValveCommand")
    arb_id, data = proto.sender("ValveCommand").encode(COMMAND)
    for byte in range(1, 8):  # payload and MAC bytes alike
        bad = bytearray(data)
        bad[byte] ^= 0x10
        assert rx.check(arb_id, bytes(bad)).status is RxStatus.WRONG_CRC
    assert rx.check(arb_id, data).ok


# ---- freshness --------------------------------------------------------------------------------


def test_replayed_frames_are_rejected_and_change_nothing() -> None:
    proto = secured()
    rx = proto.receiver("ValveCommand")
    sent = frames(proto, 60)
    for f in sent[:50]:
        assert rx.check(*f).ok
    # 15 frames back the alive counter wraps to the value the next frame would carry:
    # plain E2E's counter check cannot tell this replay from the next frame
    old = sent[49 - 14]
    assert (proto.decode(*old).counter - proto.decode(*sent[49]).counter) % 15 == 1
    for replay in [old, *sent[:49]]:
        result = rx.check(*replay)
        assert result.status is RxStatus.AUTH_FAILED, result
        assert "49" in result.detail  # the last accepted freshness is the reference
    assert rx.check(*sent[49]).status is RxStatus.REPEATED  # the very last frame again
    assert rx.freshness == 49
    for f in sent[50:]:  # the genuine sender goes on undisturbed
        result = rx.check(*f)
        assert result.ok
        assert result.lost == 0


def test_freshness_window_bounds_how_far_ahead_a_frame_is_accepted() -> None:
    window = 40
    for ahead, accepted in ((window, True), (window + 1, False)):
        proto = secured(window=window)
        rx = proto.receiver("ValveCommand", max_delta_counter_init=14)
        sent = frames(proto, 2 + ahead)
        assert rx.check(*sent[0]).ok
        status = rx.check(*sent[ahead]).status  # ahead - 1 frames lost
        assert (status is not RxStatus.AUTH_FAILED) is accepted, (ahead, status)
        assert rx.freshness == (ahead if accepted else 0)


def test_a_session_starts_at_freshness_zero_and_cannot_start_beyond_the_window() -> None:
    proto = secured(window=30)
    late = frames(proto, 40)
    assert proto.receiver("ValveCommand").check(*late[29]).ok  # joined 29 frames late
    assert proto.receiver("ValveCommand").check(*late[30]).status is RxStatus.AUTH_FAILED


def test_forged_frames_with_the_right_e2e_state_never_touch_it() -> None:
    """A node without the key that sends, before every genuine frame, one with the same
    counter, a valid CRC and the controller's source address: all rejected, and the
    genuine frames are neither repeated nor lost."""
    proto = secured()
    forger = secured(key=bytes(16))
    rx = proto.receiver("ValveCommand", max_delta_counter_init=0)
    genuine = frames(proto, 45)
    forged = frames(forger, 45)
    for g, f in zip(genuine, forged, strict=True):
        assert f[0] == g[0]
        assert proto.decode(*f).ok
        assert rx.check(*f).status is RxStatus.AUTH_FAILED
        assert rx.check(*g).ok
    assert (rx.accepted, rx.lost, rx.drops[RxStatus.AUTH_FAILED]) == (45, 0, 45)


def test_reset_keeps_the_freshness() -> None:
    proto = secured()
    rx = proto.receiver("ValveCommand")
    sent = frames(proto, 5)
    for f in sent:
        assert rx.check(*f).ok
    rx.reset()
    assert rx.check(*sent[0]).status is RxStatus.AUTH_FAILED


# ---- keys ------------------------------------------------------------------------------------


def test_keys_from_a_raw_file_a_hex_file_and_a_variable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    raw, text = tmp_path / "raw.key", tmp_path / "hex.key"
    write_key(raw)
    write_key(text, KEY.hex().upper().encode() + b"\n")
    monkeypatch.setenv("HILCAN_TEST_KEY", KEY.hex())
    message = b"hilcan"
    macs = {
        read_key(file=raw).mac(message),
        read_key(file=text).mac(message),
        read_key(env="HILCAN_TEST_KEY").mac(message),
    }
    assert macs == {CommandKey(KEY, source="x").mac(message)}
    key = read_key(file=raw)
    assert KEY.hex() not in repr(key)
    assert str(raw) in repr(key)


@pytest.mark.parametrize(
    ("content", "says"),
    [
        (None, "no such file"),
        (b"", "0 bytes"),
        (bytes(8), "8 bytes; a 128-bit key is 16 raw bytes"),
        (b"00112233445566778899aabbccdd\n", "28 hex digits"),
        (bytes(17), "17 bytes"),
    ],
)
def test_a_bad_key_file_is_one_clear_error_naming_it(
    tmp_path: Path, content: bytes | None, says: str
) -> None:
    path = tmp_path / "valve.key"
    if content is not None:
        write_key(path, content)
    with pytest.raises(ConfigError) as err:
        read_key(file=path)
    assert f"command key file {path}: " in str(err.value)
    assert says in str(err.value)


def test_a_missing_or_bad_key_variable_names_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("HILCAN_NO_SUCH_KEY", raising=False)
    with pytest.raises(ConfigError, match="HILCAN_NO_SUCH_KEY: not set"):
        read_key(env="HILCAN_NO_SUCH_KEY")
    monkeypatch.setenv("HILCAN_SHORT_KEY", "abcd")
    with pytest.raises(ConfigError, match="HILCAN_SHORT_KEY: 4 hex digits"):
        read_key(env="HILCAN_SHORT_KEY")
    monkeypatch.setenv("HILCAN_SHORT_KEY", "not a key")
    with pytest.raises(ConfigError, match="HILCAN_SHORT_KEY: not hex") as err:
        read_key(env="HILCAN_SHORT_KEY")
    assert "not a key" not in str(err.value)


def pulsed_with(tmp_path: Path, security: str) -> Path:
    path = tmp_path / "secured.toml"
    path.write_text((SCENARIO_DIR / "pulsed.toml").read_text() + "\n[security]\n" + security)
    return path


def test_scenario_security_section(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    write_key(tmp_path / "valve.key")
    scenario = load_scenario(pulsed_with(tmp_path, 'command_key_file = "valve.key"\n'))
    assert scenario.security.enabled
    assert scenario.security.command_key_file == str(tmp_path / "valve.key")  # beside the file
    assert scenario.security.freshness_window == 300
    assert scenario.to_metadata()["security.command_key_file"] == str(tmp_path / "valve.key")
    assert not load_scenario("pulsed").security.enabled
    monkeypatch.setenv("HILCAN_TEST_KEY", KEY.hex())
    env = load_scenario(
        pulsed_with(tmp_path, 'command_key_env = "HILCAN_TEST_KEY"\nfreshness_window = 45\n')
    )
    assert (env.security.command_key_env, env.security.freshness_window) == ("HILCAN_TEST_KEY", 45)


@pytest.mark.parametrize(
    ("section", "says"),
    [
        ('command_key_file = "absent.key"\n', "[security] command_key_file: command key file "),
        ("freshness_window = 10\n", "[security]: needs command_key_file"),
        (
            'command_key_file = "valve.key"\ncommand_key_env = "X"\n',
            "[security] command_key_env: give command_key_file or command_key_env, not both",
        ),
        (
            'command_key_file = "valve.key"\nfreshness_window = 0\n',
            "[security] freshness_window: must be 1..",
        ),
    ],
)
def test_scenario_security_problems_name_file_line_and_key(
    tmp_path: Path, section: str, says: str
) -> None:
    write_key(tmp_path / "valve.key")
    path = pulsed_with(tmp_path, section)
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    problems = err.value.problems
    assert len(problems) == 1, problems
    line = len((SCENARIO_DIR / "pulsed.toml").read_text().splitlines()) + 2
    assert problems[0].startswith(f"{path}:"), problems
    assert int(problems[0].split(":")[1]) >= line
    assert says in problems[0]
    if "absent" in section:
        assert str(tmp_path / "absent.key") in problems[0]


# ---- the layout is checked against the plain protocol -------------------------------------


def test_an_overlay_that_strays_from_the_plain_message_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    text = secoc.overlay_path("stick_cylinder").read_text(encoding="cp1252")
    bad = text.replace("SpoolCommand : 24|16@1- (0.001,0)", "SpoolCommand : 24|16@1- (0.002,0)")
    bad = bad.replace("Authenticator : 40|24@1+", "Authenticator : 48|16@1+")
    bad = bad.replace("[0|16777215]", "[0|65535]")
    assert bad != text
    (tmp_path / "stick_cylinder.dbc").write_text(bad, encoding="cp1252")
    monkeypatch.setattr(secoc, "secoc_file", lambda name: tmp_path / f"{name}.dbc")
    with pytest.raises(ConfigError) as err:
        secured()
    problems = "\n".join(err.value.problems)
    assert "signal SpoolCommand differs from the plain one in scale" in problems
    assert "Authenticator must be 40|24@1+" in problems


def test_a_plant_without_an_overlay_cannot_turn_the_profile_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(secoc, "secoc_file", lambda name: tmp_path / f"{name}.dbc")
    with pytest.raises(ConfigError, match="no authenticated command layout"):
        secured()


# ---- bus load -----------------------------------------------------------------------------


def test_bus_load_cost_is_three_bytes_on_the_command_and_one_frame_per_sensor_set() -> None:
    off, on = bus_load(PLAIN), bus_load(secured_layout(PLAIN))
    rate_hz = 1e6 / PLAIN.message("ValveCommand").cycle_time_us
    extra = (frame_bits_worst_case(8) - frame_bits_worst_case(5)) * rate_hz
    extra += frame_bits_worst_case(8) * 1e6 / PLAIN.message("StickSensors").cycle_time_us
    assert on.bits_per_s - off.bits_per_s == pytest.approx(extra)
    assert [m.name for m in on.messages] == [m.name for m in off.messages] + ["StickSensorsAuth"]


# ---- a masquerading node on a lockstep co-simulation -----------------------------------------

ROGUE_V = -4.321  # a command the controller never gives in these runs


def run_with_rogue(tmp_path: Path, profile_on: bool) -> tuple[object, int, TraceReader, Path]:
    """Bridge, controller and a rogue node on one virtual bus. After each genuine
    command the rogue sends the next one itself: next alive counter, next cycle
    echoed, valid CRC, the controller's source address; with the profile on, the
    authenticated layout and a MAC under a key of its own."""
    scenario = with_overrides(load_scenario("pulsed"), duration_s=2.0)
    key_file = write_key(tmp_path / "valve.key")
    if profile_on:
        spec = SecuritySpec(command_key_file=str(key_file), freshness_window=WINDOW)
        scenario = dataclasses.replace(scenario, security=spec)
    channel = f"secoc-rogue-{os.getpid()}-{profile_on}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
    layout = secured_layout(PLAIN) if profile_on else PLAIN
    forger = secured(key=b"rogue has no key") if profile_on else PLAIN
    ready, stop = threading.Event(), threading.Event()
    sent = [0]
    results: dict[str, object] = {}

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
        seen = 0  # genuine commands so far: the next one's freshness
        while not stop.is_set():
            msg = buses[2].recv(timeout=0.05)
            frame = from_can_message(msg) if msg is not None else None
            if frame is None:
                continue
            result = layout.decode(*frame)
            if result.message != "ValveCommand" or not result.ok:
                continue
            seen += 1
            if profile_on:
                sender = forger.sender("ValveCommand", freshness=seen)
            else:
                sender = type(PLAIN.sender("ValveCommand"))(
                    PLAIN.message("ValveCommand"), (int(result.signals["Counter"]) + 1) % 15
                )
            echo = (int(result.signals["CycleEcho"]) + 1) % 256
            values = {"Mode": "ACTIVE", "CycleEcho": echo, "SpoolCommand": ROGUE_V}
            buses[2].send(to_can_message(*sender.encode(values)))
            sent[0] += 1

    threads = [threading.Thread(target=controller), threading.Thread(target=rogue)]
    threads[0].start()
    assert ready.wait(10)
    threads[1].start()
    try:
        stats = run_bridge(scenario, buses[0], tmp_path / "b.mcap", lockstep_wait_s=1.0)
    finally:
        stop.set()
        for t in threads:
            t.join(10)
        for b in buses:
            b.shutdown()
    return stats, sent[0], TraceReader(tmp_path / "b.mcap"), tmp_path / "c.mcap"


def test_plain_e2e_lets_a_node_that_reproduces_the_protocol_move_the_valve(
    tmp_path: Path,
) -> None:
    stats, sent, bridge, _ = run_with_rogue(tmp_path, profile_on=False)
    _, applied = bridge.series("/can/decoded/ValveCommand", "SpoolCommand")
    assert sent > 100
    assert np.count_nonzero(applied == ROGUE_V) > 0  # what the profile is for
    assert stats.drops["auth_failed"] == 0


def test_with_the_profile_a_masquerading_node_never_moves_the_valve(tmp_path: Path) -> None:
    stats, sent, bridge, controller_trace = run_with_rogue(tmp_path, profile_on=True)
    n = round(2.0 * 300)
    assert stats.cycles == n
    assert sent > n // 2
    # counted and dropped, like E2E failures (less the few the rogue sends answering the
    # last commands, after the bridge's last read: 5 on a loaded CI machine)
    assert stats.drops["auth_failed"] >= sent - 10
    assert stats.commands_accepted == n  # every cycle answered by the genuine controller
    assert stats.safe_state_entries == 0
    assert stats.drops["repeated"] == stats.drops["wrong_sequence"] == 0
    _, applied = bridge.series("/can/decoded/ValveCommand", "SpoolCommand")
    _, u_v = TraceReader(controller_trace).series(INTERNALS_TOPIC, "u_v")
    assert len(applied) == len(u_v) == n
    np.testing.assert_allclose(applied, u_v, rtol=0, atol=0.0005 + 1e-9)  # DBC 1 mV LSB
    assert not np.any(applied == ROGUE_V)


# ---- the paper's steady state with the profile on -----------------------------------------


def test_lockstep_run_with_the_profile_on_gives_the_same_eq12_result(tmp_path: Path) -> None:
    write_key(tmp_path / "valve.key")
    runs = {}
    for name, path in (("off", SCENARIO_DIR / "pulsed.toml"), ("on", None)):
        if path is None:
            path = pulsed_with(tmp_path, 'command_key_file = "valve.key"\n')
        scenario = with_overrides(load_scenario(path), duration_s=6.0)
        out = tmp_path / f"{name}.mcap"
        launcher.run(
            scenario, BusConfig(interface="virtual"), out, show_progress=False, say=lambda *a: None
        )
        runs[name] = out
    on, off = TraceReader(runs["on"]), TraceReader(runs["off"])
    ratio, k_e, k_d = pulse_ratio(on)
    assert ratio == pulse_ratio(off)[0]
    assert ratio == pytest.approx(steady_state_ratio(k_e, k_d), rel=0.03)
    np.testing.assert_array_equal(
        on.series(TRUTH_TOPIC, "extension_m")[1], off.series(TRUTH_TOPIC, "extension_m")[1]
    )
    command_id = PLAIN.message("ValveCommand").arbitration_id
    commands = [d for _, _, d in on.messages(["/can/frames"]) if d["id"] == command_id]
    assert commands
    assert {len(d["data"]) for d in commands} == {8}
    raw = runs["on"].read_bytes()
    assert KEY not in raw
    assert KEY.hex().encode() not in raw


def test_a_key_file_others_may_read_is_used_with_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = write_key(tmp_path / "valve.key")
    path.chmod(0o644)
    with caplog.at_level("WARNING", logger="can_bridge.protocol.secoc"):
        read_key(file=path)
    assert f"command key file {path} is accessible to group or others" in caplog.text
