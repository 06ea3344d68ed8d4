"""The stick-cylinder protocol: DBC contract, cantools codec, E2E Profile 1 checks."""

from __future__ import annotations

import random
from pathlib import Path

import can
import e2e.crc
import e2e.p01
import e2e.p04
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from can_bridge.machines import protocol_file
from can_bridge.protocol import (
    RxStatus,
    Sender,
    available_protocols,
    load_protocol,
    validate_dbc,
)
from can_bridge.protocol.codec import Receiver
from can_bridge.protocol.frames import from_can_message, to_can_message
from can_bridge.protocol.j1939 import make_id, split_id
from hilcan.errors import ConfigError, ProtocolError

PROTO = load_protocol("stick_cylinder")
DBC = protocol_file("stick_cylinder")

# The contract of the brief: (name, priority, PGN, SA, DLC, period µs, payload signals).
CONTRACT = [
    ("StickSensors", 3, 0xFF10, 0x21, 8, 3333,
     ("SensorStatus", "Cycle", "Extension", "LoadPinForce")),
    ("StickPressures", 3, 0xFF11, 0x21, 7, 3333,
     ("SensorStatus", "Cycle", "PressureA", "PressureB")),
    ("ValveCommand", 3, 0xFF20, 0x27, 5, 3333, ("Mode", "CycleEcho", "SpoolCommand")),
    ("ValveStatus", 6, 0xFF21, 0x22, 7, 100_000,
     ("State", "FaultReason", "DroppedFrames", "AppliedSpool")),
    ("ControllerStatus", 6, 0xFF30, 0x27, 4, 100_000, ("State", "FaultReason", "Mode")),
]  # fmt: skip


def valid_values(name: str, rng: random.Random) -> dict[str, float | int]:
    """Random in-range physical values for every payload signal of ``name``."""
    spec = PROTO.message(name)
    out: dict[str, float | int] = {}
    for sig_name in spec.payload_signals:
        sig = spec.db_message.get_signal_by_name(sig_name)
        if sig.scale == 1 and sig.offset == 0:
            out[sig_name] = rng.randint(int(sig.minimum), int(sig.maximum))
        else:
            out[sig_name] = rng.uniform(sig.minimum, sig.maximum)
    return out


def frames(name: str, n: int, seed: int = 0) -> list[tuple[int, bytes]]:
    """``n`` consecutive valid frames of ``name`` (counters 0, 1, 2, ...)."""
    rng = random.Random(seed)
    sender = PROTO.sender(name)
    return [sender.encode(valid_values(name, rng)) for _ in range(n)]


# --------------------------------------------------------------------------- DBC contract


def test_registry_lists_the_plant() -> None:
    assert "stick_cylinder" in available_protocols()
    assert load_protocol(DBC).name == "stick_cylinder"


def test_shipped_dbc_validates_clean() -> None:
    assert validate_dbc(DBC) == []


@pytest.mark.parametrize(("name", "prio", "pgn", "sa", "dlc", "period_us", "signals"), CONTRACT)
def test_message_contract(
    name: str, prio: int, pgn: int, sa: int, dlc: int, period_us: int, signals: tuple[str, ...]
) -> None:
    spec = PROTO.message(name)
    assert spec.arbitration_id == (prio << 26) | (pgn << 8) | sa
    assert spec.db_message.is_extended_frame
    assert (spec.priority, spec.pgn, spec.source_address) == (prio, pgn, sa)
    assert spec.dlc == dlc
    assert spec.cycle_time_us == period_us
    assert spec.cycle_time_ms == round(period_us / 1000)
    assert set(spec.payload_signals) == set(signals)
    assert 0 <= spec.data_id <= 0xFFFF


def test_bitrate_data_ids_and_enums() -> None:
    assert PROTO.bitrate == 250_000
    assert PROTO.database.buses[0].baudrate == 250_000
    ids = [m.data_id for m in PROTO.messages]
    assert len(set(ids)) == len(ids)
    assert PROTO.message("ValveCommand").choices("Mode") == {0: "NEUTRAL", 1: "ACTIVE"}
    assert PROTO.message("ValveStatus").choices("State") == {
        0: "NOT_READY",
        1: "DEVICE_ACTIVE",
        2: "FAULT_DISABLED",
    }
    assert PROTO.message("ValveStatus").choices("FaultReason")[5] == "INVALID_VALUE"
    assert PROTO.message("ControllerStatus").choices("Mode") == {0: "POSITION", 1: "IMPEDANCE"}
    assert PROTO.message("StickSensors").signal_range("Extension") == (0.0, 1.0, "m")
    assert PROTO.message("StickSensors").signal_range("LoadPinForce") == (-130000, 130000, "N")
    assert PROTO.message("StickPressures").signal_range("PressureA") == (0.0, 65e6, "Pa")


# --------------------------------------------------------------------------- codec


@pytest.mark.parametrize("name", [c[0] for c in CONTRACT])
def test_round_trip_within_half_lsb(name: str) -> None:
    rng = random.Random(name)
    sender = PROTO.sender(name)
    receiver = PROTO.receiver(name)
    spec = PROTO.message(name)
    for _ in range(200):
        values = valid_values(name, rng)
        arb_id, data = sender.encode(values)
        assert arb_id == spec.arbitration_id
        assert len(data) == spec.dlc
        result = receiver.check(arb_id, data)
        assert result.status is RxStatus.OK, result.detail
        for sig_name, value in values.items():
            half_lsb = spec.db_message.get_signal_by_name(sig_name).scale / 2
            assert abs(result.signals[sig_name] - value) <= half_lsb * (1 + 1e-9), sig_name
        assert PROTO.decode(arb_id, data).signals == result.signals


def test_range_extremes_round_trip() -> None:
    sender = PROTO.sender("StickSensors")
    for ext, force in ((0.0, -130000.0), (1.0, 130000.0)):
        arb_id, data = sender.encode(
            {"SensorStatus": 3, "Cycle": 255, "Extension": ext, "LoadPinForce": force}
        )
        signals = PROTO.decode(arb_id, data).signals
        assert signals["Extension"] == pytest.approx(ext, abs=5e-7)
        assert signals["LoadPinForce"] == force


def test_enum_names_encode() -> None:
    arb_id, data = PROTO.sender("ValveCommand").encode(
        {"Mode": "ACTIVE", "CycleEcho": 9, "SpoolCommand": -4.2}
    )
    signals = PROTO.decode(arb_id, data).signals
    assert signals["Mode"] == 1
    assert signals["SpoolCommand"] == pytest.approx(-4.2, abs=5e-4)


@pytest.mark.parametrize(
    ("signal", "value", "range_text"),
    [
        ("Extension", 1.2, "0..1"),
        ("Extension", -0.001, "0..1"),
        ("LoadPinForce", 130001.0, "-130000..130000"),
        ("Extension", float("nan"), "0..1"),
        ("Extension", float("inf"), "0..1"),
    ],
)
def test_strict_range_error_names_signal_and_range(
    signal: str, value: float, range_text: str
) -> None:
    values = {"SensorStatus": 3, "Cycle": 0, "Extension": 0.5, "LoadPinForce": 0.0}
    values[signal] = value
    sender = PROTO.sender("StickSensors")
    with pytest.raises(ProtocolError, match=signal) as info:
        sender.encode(values)
    assert range_text in str(info.value)
    assert sender.counter == 0  # a refused frame does not use up a counter value


def test_encode_refuses_missing_unknown_and_e2e_signals() -> None:
    sender = PROTO.sender("ValveCommand")
    with pytest.raises(ProtocolError, match="missing SpoolCommand"):
        sender.encode({"Mode": 0, "CycleEcho": 0})
    with pytest.raises(ProtocolError, match="unknown Spool"):
        sender.encode({"Mode": 0, "CycleEcho": 0, "SpoolCommand": 0.0, "Spool": 1})
    with pytest.raises(ProtocolError, match="Counter"):
        sender.encode({"Mode": 0, "CycleEcho": 0, "SpoolCommand": 0.0, "Counter": 3})
    with pytest.raises(ProtocolError, match="Mode"):
        sender.encode({"Mode": "FULL_THROTTLE", "CycleEcho": 0, "SpoolCommand": 0.0})
    with pytest.raises(ProtocolError, match="ValveCommands"):
        PROTO.message("ValveCommands")


def test_alive_counter_counts_0_to_14_and_wraps() -> None:
    counters = [PROTO.decode(*f).counter for f in frames("ValveStatus", 32)]
    assert counters == [i % 15 for i in range(32)]


# --------------------------------------------------------------------------- CRC


def crc8_j1850_model(data: bytes, init: int, xor_out: int) -> int:
    """Bitwise CRC-8, polynomial 0x1D, MSB first: written from the definition."""
    reg = init
    for byte in data:
        reg ^= byte
        for _ in range(8):
            reg = ((reg << 1) ^ 0x1D) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
    return reg ^ xor_out


def test_crc8_sae_j1850_check_value() -> None:
    # AUTOSAR SWS CRC Library, CRC8 SAE J1850: check value of "123456789" is 0x4B.
    assert e2e.crc.calculate_crc8(b"123456789") == 0x4B
    assert crc8_j1850_model(b"123456789", init=0xFF, xor_out=0xFF) == 0x4B


@pytest.mark.parametrize("name", [c[0] for c in CONTRACT])
def test_profile1_crc_matches_independent_model(name: str) -> None:
    # Profile 1 (data ID mode BOTH): the J1850 polynomial run from 0x00 without a final XOR
    # over data-ID low byte, data-ID high byte, then every byte after the CRC byte.
    spec = PROTO.message(name)
    for arb_id, data in frames(name, 20):
        assert arb_id == spec.arbitration_id
        folded = bytes([spec.data_id & 0xFF, spec.data_id >> 8]) + data[1:]
        assert data[0] == crc8_j1850_model(folded, init=0x00, xor_out=0x00)


# --------------------------------------------------------------------------- E2E receive


def test_flipped_bit_is_wrong_crc_and_receiver_recovers() -> None:
    f = frames("StickSensors", 40)
    for bit in range(8 * len(f[1][1])):
        rx = PROTO.receiver("StickSensors")
        assert rx.check(*f[0]).ok
        corrupted = bytearray(f[1][1])
        corrupted[bit // 8] ^= 1 << (bit % 8)
        result = rx.check(f[1][0], bytes(corrupted))
        assert result.status is RxStatus.WRONG_CRC, bit
        assert not result.signals
        # Frame 1 lost to corruption: frame 2 is accepted (allowance widened by the bad check).
        after = rx.check(*f[2])
        assert after.status is RxStatus.OK, (bit, after.detail)
        assert after.lost == 1
        assert rx.drops == {RxStatus.WRONG_CRC: 1}


def test_wrong_data_id_is_wrong_crc() -> None:
    # Same bytes protected with a data ID that differs only in its high byte: the BOTH
    # inclusion mode must catch it (the LOW mode would not).
    spec = PROTO.message("ValveCommand")
    arb_id, data = frames("ValveCommand", 1)[0]
    forged = bytearray(data)
    e2e.p01.e2e_p01_protect(forged, spec.data_id ^ 0x0100, length=spec.dlc, increment_counter=False)
    assert bytes(forged) != data
    assert PROTO.receiver("ValveCommand").check(arb_id, bytes(forged)).status is RxStatus.WRONG_CRC


def test_repeated_counter_then_recovery() -> None:
    f = frames("ValveCommand", 5)
    rx = PROTO.receiver("ValveCommand")
    assert rx.check(*f[0]).ok
    assert rx.check(*f[1]).ok
    assert rx.check(*f[1]).status is RxStatus.REPEATED
    result = rx.check(*f[2])
    assert result.ok
    assert result.lost == 0
    assert rx.drops[RxStatus.REPEATED] == 1
    assert rx.accepted == 3


def test_skipped_counters_wrong_sequence_then_resync() -> None:
    f = frames("StickPressures", 10)
    rx = PROTO.receiver("StickPressures")
    assert rx.check(*f[0]).ok
    assert rx.check(*f[1]).ok
    # MaxDeltaCounterInit = 1: after counter 1, counters 2 and 3 are acceptable, 4 is not.
    jumped = rx.check(*f[4])
    assert jumped.status is RxStatus.WRONG_SEQUENCE
    assert not jumped.signals
    resynced = rx.check(*f[5])
    assert resynced.ok
    assert resynced.lost == 0
    assert rx.drops == {RxStatus.WRONG_SEQUENCE: 1}


def test_one_lost_frame_is_tolerated_by_default_not_with_init_zero() -> None:
    f = frames("StickPressures", 4)
    tolerant = PROTO.receiver("StickPressures")
    strict = PROTO.receiver("StickPressures", max_delta_counter_init=0)
    for rx in (tolerant, strict):
        assert rx.check(*f[0]).ok
        assert rx.check(*f[1]).ok
    lossy = tolerant.check(*f[3])
    assert lossy.ok
    assert lossy.lost == 1
    assert tolerant.lost == 1
    assert strict.check(*f[3]).status is RxStatus.WRONG_SEQUENCE
    with pytest.raises(ProtocolError):
        Receiver(PROTO.message("StickPressures"), max_delta_counter_init=15)


def test_counter_wraps_without_sequence_error() -> None:
    rx = PROTO.receiver("ValveStatus")
    assert all(rx.check(*f).ok for f in frames("ValveStatus", 50))
    assert rx.accepted == 50
    assert rx.lost == 0


def test_foreign_source_address_is_wrong_source_not_unknown() -> None:
    spec = PROTO.message("ValveCommand")
    f = frames("ValveCommand", 3)
    foreign = make_id(spec.priority, spec.pgn, 0x99)
    match = PROTO.lookup(foreign)
    assert match.known
    assert match.spec is spec
    assert not match.source_ok
    rx = PROTO.receiver("ValveCommand")
    assert rx.check(*f[0]).ok
    result = rx.check(foreign, f[1][1])
    assert result.status is RxStatus.WRONG_SOURCE
    assert result.message == "ValveCommand"
    assert "0x99" in result.detail
    assert PROTO.decode(foreign, f[1][1]).status is RxStatus.WRONG_SOURCE
    # The masquerading frame did not touch the counter state.
    assert rx.check(*f[1]).ok
    assert rx.check(*f[2]).lost == 0


def test_priority_is_ignored_by_lookup() -> None:
    spec = PROTO.message("StickSensors")
    arb_id, data = frames("StickSensors", 1)[0]
    other_priority = make_id(7, spec.pgn, spec.source_address)
    assert other_priority != arb_id
    assert PROTO.lookup(other_priority).source_ok
    assert PROTO.decode(other_priority, data).ok


def test_unknown_id_is_reported_unknown() -> None:
    arb_id, data = frames("StickSensors", 1)[0]
    unknown = make_id(3, 0xFF99, 0x21)
    assert not PROTO.lookup(unknown).known
    assert PROTO.decode(unknown, data).status is RxStatus.UNKNOWN_ID
    rxs = PROTO.receivers(["StickSensors", "StickPressures"])
    assert rxs.check(unknown, data).status is RxStatus.UNKNOWN_ID
    # A protocol message without a receiver in the set is unknown to the set too.
    vc_id, vc_data = frames("ValveCommand", 1)[0]
    assert rxs.check(vc_id, vc_data).status is RxStatus.UNKNOWN_ID
    assert PROTO.receiver("StickSensors").check(vc_id, vc_data).status is RxStatus.UNKNOWN_ID
    assert rxs.check(arb_id, data).ok
    assert rxs.unknown == 2
    assert rxs.drops == {RxStatus.UNKNOWN_ID: 2}


def test_short_dlc_then_recovery_and_long_dlc_is_decode_error() -> None:
    f = frames("StickSensors", 4)
    rx = PROTO.receiver("StickSensors")
    assert rx.check(*f[0]).ok
    assert rx.check(f[1][0], f[1][1][:7]).status is RxStatus.SHORT_DLC
    assert rx.check(f[1][0], b"").status is RxStatus.SHORT_DLC
    long = rx.check(f[2][0], f[2][1] + b"\x00")
    assert long.status is RxStatus.DECODE_ERROR
    after = rx.check(*f[3])
    assert after.ok
    assert after.lost == 2
    assert rx.drops == {RxStatus.SHORT_DLC: 2, RxStatus.DECODE_ERROR: 1}


def test_out_of_range_content_is_invalid_value() -> None:
    # A well-protected frame whose Extension (1.048575 m raw maximum) exceeds the DBC 0..1 m.
    spec = PROTO.message("StickSensors")
    payload = bytearray(
        spec.db_message.encode(
            {"CRC": 0, "Counter": 0, "SensorStatus": 3, "Cycle": 0, "Extension": 1.04,
             "LoadPinForce": 0.0},
            strict=False,
        )
    )  # fmt: skip
    e2e.p01.e2e_p01_protect(payload, spec.data_id, length=spec.dlc, increment_counter=False)
    result = PROTO.receiver("StickSensors").check(spec.arbitration_id, bytes(payload))
    assert result.status is RxStatus.INVALID_VALUE
    assert "Extension" in result.detail
    assert not result.signals


def test_counter_15_is_refused() -> None:
    spec = PROTO.message("ControllerStatus")
    payload = bytearray(
        spec.db_message.encode(
            {"CRC": 0, "Counter": 15, "State": 0, "FaultReason": 0, "Mode": 0}, strict=False
        )
    )
    e2e.p01.e2e_p01_protect(payload, spec.data_id, length=spec.dlc, increment_counter=False)
    result = PROTO.receiver("ControllerStatus").check(spec.arbitration_id, bytes(payload))
    assert result.status is RxStatus.WRONG_CRC
    assert "15" in result.detail


@settings(max_examples=400, deadline=None)
@given(
    arb_id=st.one_of(
        st.integers(min_value=-1, max_value=2**32),
        st.sampled_from([m.arbitration_id for m in PROTO.messages]),
        st.builds(
            lambda m, sa: (m.arbitration_id & ~0xFF) | sa,
            st.sampled_from(PROTO.messages),
            st.integers(0, 255),
        ),
    ),
    data=st.binary(max_size=16),
)
def test_random_frames_never_raise(arb_id: int, data: bytes) -> None:
    rxs = PROTO.receivers()
    for result in (rxs.check(arb_id, data), PROTO.decode(arb_id, data)):
        assert isinstance(result.status, RxStatus)
        if result.ok:  # only possible for a frame that passes every check
            match = PROTO.lookup(arb_id)
            assert match.source_ok
            assert match.spec is not None
            assert len(data) == match.spec.dlc


@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_mutated_valid_frames_never_raise(data: st.DataObject) -> None:
    name = data.draw(st.sampled_from([c[0] for c in CONTRACT]))
    rx = PROTO.receiver(name)
    for arb_id, payload in frames(name, 3, seed=data.draw(st.integers(0, 1000))):
        mutated = bytearray(payload)
        for _ in range(data.draw(st.integers(0, 3))):
            mutated[data.draw(st.integers(0, len(mutated) - 1))] = data.draw(st.integers(0, 255))
        result = rx.check(arb_id, bytes(mutated))
        assert isinstance(result.status, RxStatus)
    assert rx.accepted + sum(rx.drops.values()) == 3


def test_non_bytes_data_is_a_decode_error() -> None:
    arb_id = PROTO.message("StickSensors").arbitration_id
    assert PROTO.receiver("StickSensors").check(arb_id, 8).status is RxStatus.DECODE_ERROR  # type: ignore[arg-type]


# --------------------------------------------------------------------------- DBC validation

MALFORMED_DBC = """VERSION ""

NS_ :

BS_:

BU_: A B

BO_ 2365526049 Good: 8 A
 SG_ CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ Counter : 8|4@1+ (1,0) [0|14] "" B
 SG_ X : 16|8@1+ (1,0) [0|255] "" B

BO_ 256 StandardId: 8 A
 SG_ CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ Counter : 8|4@1+ (1,0) [0|14] "" B

BO_ 2365526305 Overlap: 8 A
 SG_ CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ Counter : 8|4@1+ (1,0) [0|14] "" B
 SG_ Y : 16|16@1+ (1,0) [0|65535] "" B
 SG_ Z : 24|16@1+ (1,0) [0|65535] "" B

BO_ 2365526306 NoE2E: 8 A
 SG_ W : 0|16@1+ (1,0) [0|0] "" B

BA_DEF_ BU_  "NmStationAddress" INT 0 253;
BA_DEF_ BO_  "GenMsgCycleTime" INT 0 65535;
BA_DEF_ BO_  "HilcanCycleTimeUs" INT 1 100000000;
BA_DEF_ BO_  "E2EDataID" INT 0 65535;
BA_DEF_DEF_  "NmStationAddress" 254;
BA_DEF_DEF_  "GenMsgCycleTime" 0;
BA_DEF_DEF_  "HilcanCycleTimeUs" 1;
BA_DEF_DEF_  "E2EDataID" 0;
BA_ "NmStationAddress" BU_ A 33;
BA_ "GenMsgCycleTime" BO_ 2365526049 3;
BA_ "HilcanCycleTimeUs" BO_ 2365526049 3333;
"""


def test_malformed_dbc_lists_every_problem_naming_the_file(tmp_path: Path) -> None:
    path = tmp_path / "broken.dbc"
    path.write_text(MALFORMED_DBC)
    with pytest.raises(ConfigError) as info:
        load_protocol(path)
    problems = info.value.problems
    assert str(path) in str(info.value)
    assert all(p.startswith(str(path)) for p in problems)
    text = "\n".join(problems)
    assert "Baudrate" in text
    assert "E2EDataID" in text  # Good has none
    assert "StandardId: standard 11-bit ID" in text
    assert "overlapping" in text
    assert "no E2E signal CRC" in text  # NoE2E
    assert "W has no range" in text
    assert "NoE2E: no GenMsgCycleTime" in text
    assert f"{path}:9: Good" in text  # line of its BO_
    assert len(problems) >= 8
    assert validate_dbc(path) == problems


def test_unparsable_dbc_and_unknown_plant(tmp_path: Path) -> None:
    path = tmp_path / "garbage.dbc"
    path.write_text("BO_ this is not a dbc\n SG_ ??? \n")
    with pytest.raises(ConfigError, match=r"garbage\.dbc"):
        load_protocol(path)
    with pytest.raises(ConfigError, match=r"missing\.dbc"):
        load_protocol(tmp_path / "missing.dbc")
    with pytest.raises(ConfigError, match="stick_cylinder"):
        load_protocol("no_such_plant")


def test_duplicate_data_id_and_sa_mismatch(tmp_path: Path) -> None:
    text = DBC.read_text(encoding="cp1252")
    text = text.replace(
        'BA_ "E2EDataID" BO_ 2365526305 8465;', 'BA_ "E2EDataID" BO_ 2365526305 8464;'
    )
    text = text.replace(
        'BA_ "NmStationAddress" BU_ VALVE_ECU 34;', 'BA_ "NmStationAddress" BU_ VALVE_ECU 35;'
    )
    path = tmp_path / "edited.dbc"
    path.write_text(text, encoding="cp1252")
    problems = validate_dbc(path)
    assert any("StickPressures: E2EDataID 0x2110 also used by StickSensors" in p for p in problems)
    assert any("ValveStatus: source address 0x22" in p for p in problems)
    assert len(problems) == 2


# --------------------------------------------------------------------------- helpers


def test_j1939_id_split_and_make() -> None:
    ident = split_id(0x18FF2122)
    assert (ident.priority, ident.pgn, ident.source_address) == (6, 0xFF21, 0x22)
    assert ident.destination_address is None
    pdu1 = split_id(make_id(3, 0xEF00, 0x27, destination_address=0x22))
    assert (pdu1.pgn, pdu1.destination_address, pdu1.source_address) == (0xEF00, 0x22, 0x27)
    with pytest.raises(ValueError, match="priority"):
        make_id(8, 0xFF10, 0x21)


def test_python_can_message_helpers() -> None:
    arb_id, data = frames("StickSensors", 1)[0]
    msg = to_can_message(arb_id, data, timestamp=1.5)
    assert msg.is_extended_id
    assert msg.dlc == 8
    assert from_can_message(msg) == (arb_id, data)
    standard = can.Message(arbitration_id=0x123, data=data, is_extended_id=False)
    assert from_can_message(standard) is None


# --------------------------------------------------------------------------- E2E Profile 4

FD = load_protocol("payload_arm")


def p04_frame(counter: int, name: str = "TorqueCommand") -> tuple[int, bytes]:
    spec = FD.message(name)
    values: dict[str, float | str] = {s: 0.0 for s in spec.payload_signals}
    if "Mode" in values:
        values["Mode"] = "ACTIVE"
    return Sender(spec, counter).encode(values)


def test_profile4_header_is_length_counter_data_id_and_crc() -> None:
    spec = FD.message("WristWrench")
    assert spec.e2e.number == 4
    assert set(spec.payload_signals).isdisjoint({"Length", "Counter", "DataID", "CRC"})
    arb_id, data = p04_frame(0x1234, "WristWrench")
    assert len(data) == spec.dlc == 32
    assert int.from_bytes(data[0:2], "big") == 32
    assert int.from_bytes(data[2:4], "big") == 0x1234
    assert int.from_bytes(data[4:8], "big") == spec.data_id
    assert e2e.p04.e2e_p04_check(data, spec.data_id, length=32)
    assert FD.decode(arb_id, data).ok
    with pytest.raises(ProtocolError, match=r"Profile 4 counter 65536 outside 0\.\.65535"):
        Sender(spec, 65536)
    with pytest.raises(ProtocolError, match="set by the E2E layer"):
        FD.sender("WristWrench").encode({"Length": 32} | dict.fromkeys(spec.payload_signals, 0))


def test_profile4_length_is_checked_by_the_crc() -> None:
    """A frame whose Length field says another length fails E2E even with a CRC written for
    that length: the check takes the DBC's length, which the CRC covers."""
    spec = FD.message("TorqueCommand")
    arb_id, data = p04_frame(5)
    lying = bytearray(data)
    e2e.p04.e2e_p04_protect(lying, spec.data_id, length=24, increment_counter=False)
    result = FD.receiver("TorqueCommand").check(arb_id, bytes(lying))
    assert result.status is RxStatus.WRONG_CRC
    assert "Length 24, the DBC says 32" in result.detail
    assert FD.receiver("TorqueCommand").check(arb_id, data[:31]).status is RxStatus.SHORT_DLC


def test_profile4_counter_rule_is_e2e_p04check() -> None:
    """16-bit counter, wrapping 65535 -> 0; gap 0 REPEATED; gap up to MaxDeltaCounter = 2 (one
    lost frame) accepted; a larger gap WRONG_SEQUENCE and re-sync. Rejected frames do not
    widen the allowance (Profile 1's would)."""
    rx = FD.receiver("TorqueCommand")
    arb_id = FD.message("TorqueCommand").arbitration_id
    assert rx.check(*p04_frame(65534)).ok
    assert rx.check(*p04_frame(65535)).ok
    assert rx.check(*p04_frame(0)).ok  # wrapped
    assert rx.check(*p04_frame(0)).status is RxStatus.REPEATED
    result = rx.check(*p04_frame(2))
    assert result.ok
    assert result.lost == 1
    corrupt = bytearray(p04_frame(3)[1])
    corrupt[20] ^= 1
    assert rx.check(arb_id, bytes(corrupt)).status is RxStatus.WRONG_CRC
    assert rx.check(arb_id, bytes(corrupt)).status is RxStatus.WRONG_CRC
    assert rx.check(*p04_frame(5)).status is RxStatus.WRONG_SEQUENCE  # gap 3 > 2: re-sync
    assert rx.check(*p04_frame(6)).ok
    strict = FD.receiver("TorqueCommand", max_delta_counter_init=0)
    assert strict.check(*p04_frame(10)).ok
    assert strict.check(*p04_frame(12)).status is RxStatus.WRONG_SEQUENCE


def test_profile4_layout_and_unknown_profiles_are_refused(tmp_path: Path) -> None:
    text = protocol_file("payload_arm").read_text(encoding="cp1252")
    text = text.replace(" SG_ DataID : 39|32@0+", " SG_ DataID : 32|32@1+", 1)
    text = text.replace('BA_ "E2EProfile" BO_ 2566885447 4;', 'BA_ "E2EProfile" BO_ 2566885447 5;')
    path = tmp_path / "edited.dbc"
    path.write_text(text, encoding="cp1252")
    problems = "\n".join(validate_dbc(path))
    assert "ArmJoints: E2E signal DataID must be 39|32@0+ (1,0) where Profile 4 puts it" in problems
    assert "ControllerStatus: E2EProfile 5: not an E2E profile hilcan has (1, 4)" in problems
