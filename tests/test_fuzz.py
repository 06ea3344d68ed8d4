"""Fuzzing with hypothesis: every frame decoder, the E2E Profile 1 check, the J1939 helpers
and both nodes' frame handlers, fed random identifiers (11/29-bit, out of range), remote,
error and CAN FD frames, DLCs 0..8 (classic) and up to 64 (FD), and random payloads.

The decoders are fuzzed for every message of every DBC in ``can_bridge/protocol/``, found
when the tests are collected, so a protocol added later is covered without touching this file.

The counting contract of the receivers: ``Receiver.check`` and ``ReceiverSet.check`` count
every frame they do not accept once in ``drops`` (unknown PGN and foreign source address
included), so ``accepted + sum(drops)`` is the number of frames checked.

The counting contract of both nodes' frame handlers (``Bridge._on_frame``,
``ControllerNode._on_frame``): every received frame is exactly one of

- *accepted*: it passed the node's receiver (source address, length, E2E, ranges); not a drop;
- *not ours*: a 29-bit data frame (classic up to 8 bytes, or CAN FD of 12..64) whose PGN
  is a message of the protocol this node does not consume (the bridge consumes the mapping's
  command message, the controller the sensor messages and ``ValveStatus``; a node's own
  broadcasts echoed back are not ours); not a drop;
- *rejected*: everything else, counted once in ``stats.drops`` under its reason: a standard-ID,
  remote or error frame, an identifier beyond 29 bits, a classic frame of more than 8 data
  bytes, an FD frame of 8 bytes or fewer (hilcan sends those classic) or of a length no DLC
  code gives
  (``not_a_29bit_data_frame``), an unknown PGN (``unknown_id``), or a consumed message
  failing its check (the receiver's reason).
"""

from __future__ import annotations

import collections
import contextlib
import functools
import itertools
import time
from collections.abc import Callable, Iterator

import can
import e2e.p01
import e2e.p04
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from can_bridge.machines import mapping_file
from can_bridge.mapping import load_mapping
from can_bridge.node import Bridge
from can_bridge.protocol import (
    MessageSpec,
    Protocol,
    RxResult,
    RxStatus,
    Sender,
    available_protocols,
    load_protocol,
)
from can_bridge.protocol.busload import FD_LENGTHS
from can_bridge.protocol.codec import (
    P01_COUNTER_MODULUS,
    P01_DATA_ID_MODE,
)
from can_bridge.protocol.frames import from_can_message, to_can_message
from can_bridge.protocol.j1939 import MAX_EXTENDED_ID, PDU2_THRESHOLD, make_id, split_id
from can_bridge.trace import TraceWriter
from controller.app import control_plants, make_app
from controller.node import ControllerNode, Status
from hilcan.errors import HilcanError
from hilcan.scenario import Scenario, list_scenarios, load_scenario
from plant_fmu import fmu_path, load_plant
from plant_fmu.runtime import PlantInstance

#: Examples per property: the whole file stays well under a minute on these machines.
FUZZ = settings(max_examples=100, deadline=None, database=None)
HEAVY = settings(max_examples=60, deadline=None, database=None)

PLANTS = available_protocols()
#: Plants whose bridge can be built: a protocol and a mapping.
BRIDGE_PLANTS = [p for p in PLANTS if mapping_file(p).is_file()]
NOT_A_DATA_FRAME = "not_a_29bit_data_frame"


@functools.cache
def protocol(plant: str) -> Protocol:
    return load_protocol(plant)


def _controller_scenarios() -> dict[str, str]:
    """Plant -> the first shipped scenario of it, for plants with a control program."""
    found: dict[str, str] = {}
    for name in list_scenarios():
        try:
            plant = load_scenario(name).run.plant
        except HilcanError:
            continue  # a broken scenario is test_scenario's business
        if plant in PLANTS and plant in control_plants():
            found.setdefault(plant, name)
    return found


#: Plants whose controller node can be built: a protocol, a control program, a scenario.
CONTROLLER_SCENARIOS = _controller_scenarios()


MESSAGES = [(plant, m.name) for plant in PLANTS for m in protocol(plant).messages]


# --------------------------------------------------------------------------- strategies


def signal_values(spec: MessageSpec) -> st.SearchStrategy[dict[str, int | float | str]]:
    """In-range physical values for every payload signal of ``spec``."""
    parts: dict[str, st.SearchStrategy[int | float | str]] = {}
    for sig in spec.db_message.signals:
        if sig.name in spec.e2e.reserved:
            continue
        lo, hi = float(sig.minimum), float(sig.maximum)
        if sig.scale == 1 and sig.offset == 0:
            numbers: st.SearchStrategy[int | float | str] = st.integers(int(lo), int(hi))
        else:
            numbers = st.floats(lo, hi, allow_nan=False, allow_infinity=False)
        names = [str(v) for v in (sig.choices or {}).values()]
        parts[sig.name] = st.one_of(st.sampled_from(names), numbers) if names else numbers
    return st.fixed_dictionaries(parts)


def identifiers(proto: Protocol) -> st.SearchStrategy[int]:
    """Exact protocol IDs, protocol PGNs with any priority and source address, any 29-bit or
    11-bit ID, and integers outside the 29-bit range."""
    specs = proto.messages
    return st.one_of(
        st.sampled_from([m.arbitration_id for m in specs]),
        st.builds(
            make_id,
            st.integers(0, 7),
            st.sampled_from([m.pgn for m in specs]),
            st.one_of(st.sampled_from([m.source_address for m in specs]), st.integers(0, 255)),
        ),
        st.integers(0, MAX_EXTENDED_ID),
        st.integers(0, 0x7FF),
        st.integers(-(2**31), 2**32),
    )


payloads = st.binary(min_size=0, max_size=8)
#: CAN FD payloads: every length a DLC code gives, and others a bus never delivers.
fd_payloads = st.one_of(
    st.sampled_from(FD_LENGTHS).flatmap(lambda n: st.binary(min_size=n, max_size=n)),
    st.binary(min_size=0, max_size=70),
)


@st.composite
def raw_messages(draw: st.DrawFn, proto: Protocol) -> can.Message:
    """Any frame a bus could hand over: odd flags and out-of-range IDs included."""
    arbitration_id = draw(identifiers(proto))
    remote = draw(st.booleans())
    fd = draw(st.sampled_from([False, False, False, True]))
    data = b"" if remote else draw(fd_payloads if fd else payloads)
    return can.Message(
        arbitration_id=arbitration_id,
        is_extended_id=draw(st.sampled_from([True, True, True, False])),
        is_remote_frame=remote,
        is_error_frame=draw(st.sampled_from([False, False, False, True])),
        is_fd=fd,
        data=data,
        dlc=draw(st.integers(0, 8)) if remote else None,
        check=False,
    )


def flip(data: bytes, *bits: int) -> bytes:
    out = bytearray(data)
    for bit in bits:
        out[bit // 8] ^= 1 << (bit % 8)
    return bytes(out)


@st.composite
def frame_scripts(
    draw: st.DrawFn, proto: Protocol, valid_for: tuple[str, ...]
) -> list[tuple[str, object]]:
    """A sequence of steps: a raw frame, a valid frame of a consumed message (values drawn
    here, encoded in order by the test's senders), or such a frame with one bit flipped."""
    specs = [proto.message(n) for n in valid_for]
    step = st.one_of(
        st.tuples(st.just("raw"), raw_messages(proto)),
        st.integers(0, len(specs) - 1).flatmap(
            lambda i: st.tuples(
                st.just("valid"), st.tuples(st.just(specs[i].name), signal_values(specs[i]))
            )
        ),
        st.integers(0, len(specs) - 1).flatmap(
            lambda i: st.tuples(
                st.just("flip"),
                st.tuples(
                    st.just(specs[i].name),
                    signal_values(specs[i]),
                    st.integers(0, 8 * specs[i].dlc - 1),
                ),
            )
        ),
    )
    return draw(st.lists(step, min_size=1, max_size=25))


# --------------------------------------------------------------------------- oracles


def crc8_j1850(data: bytes) -> int:
    """CRC-8, polynomial 0x1D, register starting at 0, no final XOR, written here from the
    definition. Profile 1's chained ``Crc_CalculateCRC8`` calls (start value 0xFF, final
    XOR 0xFF, undone by the next call and once more at the end) reduce to exactly this."""
    register = 0
    for byte in data:
        register ^= byte
        for _ in range(8):
            register = ((register << 1) ^ 0x1D) & 0xFF if register & 0x80 else register << 1
    return register


def p01_crc(data: bytes, data_id: int) -> int:
    """The Profile 1 CRC of a frame: data ID low byte, high byte, then every byte but the
    CRC byte 0 (``E2E_P01_DATAID_BOTH``)."""
    return crc8_j1850(bytes([data_id & 0xFF, data_id >> 8]) + data[1:])


def crc32_p4(data: bytes) -> int:
    """CRC-32P4 (AUTOSAR ``Crc_CalculateCRC32P4``): polynomial 0xF4ACFB13, reflected in and
    out (0xC8DF352F bit-reversed), register starting at 0xFFFFFFFF, final XOR 0xFFFFFFFF,
    written here from the definition (check value of ``b"123456789"``: 0x1697D06A)."""
    register = 0xFFFFFFFF
    for byte in data:
        register ^= byte
        for _ in range(8):
            register = (register >> 1) ^ 0xC8DF352F if register & 1 else register >> 1
    return register ^ 0xFFFFFFFF


def p04_crc(data: bytes) -> int:
    """The Profile 4 CRC of a frame: bytes 0..7 (Length, Counter, DataID), then every byte
    after the CRC field 8..11; so the Length field is covered."""
    return crc32_p4(data[:8] + data[12:])


def e2e_oracle_ok(spec: MessageSpec, data: bytes) -> bool:
    """An encoded frame's E2E header, checked against the oracles above."""
    if spec.e2e.number == 1:
        return data[0] == p01_crc(data, spec.data_id)
    return (
        int.from_bytes(data[0:2], "big") == spec.dlc
        and int.from_bytes(data[4:8], "big") == spec.data_id
        and int.from_bytes(data[8:12], "big") == p04_crc(data)
    )


def data_frame_29bit(msg: can.Message) -> bool:
    """A 29-bit data frame hilcan's protocols can send: classic of 0..8 bytes, or CAN FD of
    a DLC code's length beyond 8."""
    n = len(msg.data)
    return (
        msg.is_extended_id
        and not msg.is_remote_frame
        and not msg.is_error_frame
        and 0 <= msg.arbitration_id <= MAX_EXTENDED_ID
        and ((n > 8 and n in FD_LENGTHS) if msg.is_fd else n <= 8)
    )


def spec_by_pgn(proto: Protocol, arbitration_id: int) -> MessageSpec | None:
    pgn = split_id(arbitration_id).pgn
    return next((m for m in proto.messages if m.pgn == pgn), None)


# --------------------------------------------------------------------------- decoders


@pytest.mark.parametrize(("plant", "name"), MESSAGES)
@FUZZ
@given(data=st.data())
def test_receiver_never_raises_and_counts_every_rejection(
    plant: str, name: str, data: st.DataObject
) -> None:
    proto = protocol(plant)
    spec = proto.message(name)
    receiver = proto.receiver(name)
    sender = proto.sender(name)
    frames = data.draw(
        st.lists(
            st.one_of(
                st.tuples(identifiers(proto), payloads),
                signal_values(spec).map(sender.encode),
                st.tuples(st.just(spec.arbitration_id), st.binary(min_size=0, max_size=16)),
            ),
            min_size=1,
            max_size=30,
        )
    )
    for arb_id, payload in frames:
        result = receiver.check(arb_id, payload)
        if result.ok:
            assert result.message == name
            assert set(result.signals) == {s.name for s in spec.db_message.signals}
        else:
            assert not result.signals  # a rejected frame's content is never handed out
            assert result.detail
    assert receiver.accepted + sum(receiver.drops.values()) == len(frames)


@pytest.mark.parametrize("plant", PLANTS)
@FUZZ
@given(data=st.data())
def test_receiver_set_and_stateless_decode_never_raise(plant: str, data: st.DataObject) -> None:
    proto = protocol(plant)
    receivers = proto.receivers()
    frames = data.draw(st.lists(st.tuples(identifiers(proto), payloads), min_size=1, max_size=30))
    for arb_id, payload in frames:
        result = receivers.check(arb_id, payload)
        stateless = proto.decode(arb_id, payload)
        assert (result.message is None) == (result.status is RxStatus.UNKNOWN_ID)
        assert stateless.status in set(RxStatus)
        if result.ok:
            assert stateless.ok  # the counter rule only ever rejects more
        # with no counter history, a receiver judges a frame as the stateless decode does
        fresh = proto.receiver(stateless.message) if stateless.message else None
        if fresh is not None:
            assert fresh.check(arb_id, payload).status is stateless.status
    accepted = sum(r.accepted for r in receivers.by_name.values())
    assert accepted + sum(receivers.drops.values()) == len(frames)


@pytest.mark.parametrize(("plant", "name"), MESSAGES)
@FUZZ
@given(data=st.data())
def test_valid_frames_are_accepted_in_sequence_and_decode_to_what_was_sent(
    plant: str, name: str, data: st.DataObject
) -> None:
    proto = protocol(plant)
    spec = proto.message(name)
    start = data.draw(st.integers(0, spec.e2e.counter_modulus - 1))
    sender = Sender(spec, counter=start)  # any starting point of the counter's cycle
    receiver = proto.receiver(name, max_delta_counter_init=0)
    values = data.draw(st.lists(signal_values(spec), min_size=1, max_size=2 * P01_COUNTER_MODULUS))
    for sent in values:
        arb_id, payload = sender.encode(sent)
        assert arb_id == spec.arbitration_id
        assert len(payload) == spec.dlc
        assert e2e_oracle_ok(spec, payload)  # the independent CRC oracle
        result = receiver.check(arb_id, payload)
        assert result.ok, result.detail
        assert proto.decode(arb_id, payload).ok
        for sig_name, value in sent.items():
            sig = spec.db_message.get_signal_by_name(sig_name)
            if isinstance(value, str):
                value = {v: k for k, v in spec.choices(sig_name).items()}[value]
            assert abs(float(result.signals[sig_name]) - value) <= abs(sig.scale) / 2 * (1 + 1e-9)
    assert receiver.accepted == len(values)
    assert receiver.lost == 0


@pytest.mark.parametrize(("plant", "name"), MESSAGES)
@FUZZ
@given(data=st.data())
def test_every_one_and_two_bit_payload_error_is_rejected(
    plant: str, name: str, data: st.DataObject
) -> None:
    """CRC-8 with the primitive polynomial 0x1D (period 255) detects every 1-bit error, and
    every 2-bit error but those whose distance in the codeword (16 data-ID bits, then the
    frame from byte 1, then the CRC byte 0) is a multiple of 255: none in a codeword shorter
    than 256 bits (classic frames, CAN FD frames up to 24 bytes). Profile 4's CRC-32P4 detects
    every error of up to 5 bits in frames of these lengths (Hamming distance 6), so there
    every 2-bit error, and sampled 3..5-bit ones, are rejected. A rejected frame leaves the
    counter state alone: the intact frame is accepted right after."""
    proto = protocol(plant)
    spec = proto.message(name)
    arb_id, good = proto.sender(name).encode(data.draw(signal_values(spec)))
    nbits = 8 * spec.dlc
    receiver = proto.receiver(name)
    for bit in range(nbits):
        result = receiver.check(arb_id, flip(good, bit))
        assert result.status is RxStatus.WRONG_CRC, (bit, result)
    pairs = data.draw(
        st.lists(st.tuples(st.integers(0, nbits - 1), st.integers(0, nbits - 1)), max_size=40)
    )
    for a, b in pairs:
        if spec.e2e.number == 1:
            distance = abs(codeword_position(a, spec.dlc) - codeword_position(b, spec.dlc))
            if a == b or not distance % 255:
                continue
        elif a == b:
            continue
        assert receiver.check(arb_id, flip(good, a, b)).status is RxStatus.WRONG_CRC
    if spec.e2e.number == 4:
        many = data.draw(
            st.lists(st.sets(st.integers(0, nbits - 1), min_size=3, max_size=5), max_size=40)
        )
        for bits in many:
            assert receiver.check(arb_id, flip(good, *bits)).status is RxStatus.WRONG_CRC, bits
    assert receiver.check(arb_id, good).ok
    assert receiver.drops[RxStatus.WRONG_CRC] == sum(receiver.drops.values())


def codeword_position(bit: int, dlc: int) -> int:
    """Where frame bit ``bit`` (``flip``'s numbering: byte ``bit // 8``, bit ``bit % 8``
    from the least significant) enters Profile 1's CRC, most significant bit first: the data
    ID's 16 bits, bytes 1..dlc-1, then the CRC byte 0 as the remainder."""
    byte, b = divmod(bit, 8)
    return 16 + 8 * ((byte - 1) if byte else (dlc - 1)) + (7 - b)


#: Profile 4 messages whose Profile 1 codeword (16 data-ID bits + the frame) exceeds 255 bits.
FD_PROFILE4_MESSAGES = [
    (p, n)
    for p, n in MESSAGES
    if protocol(p).message(n).e2e.number == 4 and 16 + 8 * protocol(p).message(n).dlc > 256
]


@pytest.mark.parametrize(("plant", "name"), FD_PROFILE4_MESSAGES)
def test_profile1_misses_two_bit_errors_255_apart_in_long_fd_frames_profile4_does_not(
    plant: str, name: str
) -> None:
    """Why the CAN FD plant has Profile 4 (its README): protected by Profile 1, a frame of its
    length whose codeword exceeds 255 bits lets two flipped bits 255 codeword positions apart
    through the CRC-8; the same two bits flipped in the plant's Profile 4 frame are caught."""
    proto = protocol(plant)
    spec = proto.message(name)
    values = {s: 0.0 for s in spec.payload_signals}
    values |= {s: 0 for s in spec.payload_signals if spec.choices(s)}
    arb_id, good = proto.sender(name).encode(values)
    as_p01 = bytearray(good)
    as_p01[1] &= 0xF0  # a valid Profile 1 counter
    e2e.p01.e2e_p01_protect(
        as_p01, spec.data_id, data_id_mode=P01_DATA_ID_MODE, length=spec.dlc,
        increment_counter=False,
    )  # fmt: skip
    nbits = 8 * spec.dlc
    a, b = max(  # the blind pair reaching furthest into the data
        ((x, y) for x in range(nbits) for y in range(nbits)
         if codeword_position(y, spec.dlc) - codeword_position(x, spec.dlc) == 255),
        key=lambda pair: min(pair),
    )  # fmt: skip
    corrupted = flip(bytes(as_p01), a, b)
    assert e2e.p01.e2e_p01_check(
        bytearray(corrupted), spec.data_id, data_id_mode=P01_DATA_ID_MODE, length=spec.dlc
    )
    assert not e2e.p01.e2e_p01_check(
        bytearray(flip(bytes(as_p01), a)), spec.data_id, data_id_mode=P01_DATA_ID_MODE,
        length=spec.dlc,
    )  # fmt: skip
    assert proto.decode(arb_id, flip(good, a, b)).status is RxStatus.WRONG_CRC
    assert proto.decode(arb_id, good).ok


@FUZZ
@given(
    payload=st.binary(min_size=13, max_size=64),
    counter=st.integers(0, 0xFFFF),
    data_id=st.integers(0, 0xFFFF),
    bit=st.integers(0, 8 * 64 - 1),
)
def test_e2e_profile4_check_matches_an_independent_crc32p4(
    payload: bytes, counter: int, data_id: int, bit: int
) -> None:
    """autosar-e2e's Profile 4, as the codec calls it, against the CRC-32P4 written above: it
    writes Length, DataID and CRC big-endian, a flipped bit anywhere fails the check, a frame
    one byte short or long fails it (the Length is in the CRC), and a random frame passes
    exactly when its header is the oracle's."""
    length = len(payload)
    frame = bytearray(payload)
    frame[2:4] = counter.to_bytes(2, "big")
    e2e.p04.e2e_p04_protect(frame, data_id, length=length, increment_counter=False)
    assert int.from_bytes(frame[0:2], "big") == length
    assert int.from_bytes(frame[2:4], "big") == counter
    assert int.from_bytes(frame[4:8], "big") == data_id
    assert int.from_bytes(frame[8:12], "big") == p04_crc(bytes(frame))
    assert e2e.p04.e2e_p04_check(bytes(frame), data_id, length=length)
    assert not e2e.p04.e2e_p04_check(flip(bytes(frame), bit % (8 * length)), data_id, length=length)
    assert not e2e.p04.e2e_p04_check(bytes(frame[:-1]), data_id)
    assert not e2e.p04.e2e_p04_check(bytes(frame) + b"\0", data_id)
    random_ok = (
        int.from_bytes(payload[0:2], "big") == length
        and int.from_bytes(payload[4:8], "big") == data_id
        and int.from_bytes(payload[8:12], "big") == p04_crc(payload)
    )
    assert e2e.p04.e2e_p04_check(payload, data_id, length=length) == random_ok


@pytest.mark.parametrize(("plant", "name"), MESSAGES)
@FUZZ
@given(data=st.data())
def test_identifier_bit_errors_are_rejected_except_priority(
    plant: str, name: str, data: st.DataObject
) -> None:
    """A flipped PGN or source-address bit never yields an accepted frame (of this or any
    other message: the data ID in the CRC differs). A flipped priority bit (26..28) is
    accepted: J1939 receivers ignore the priority, and the CRC covers the data ID, not the
    identifier."""
    proto = protocol(plant)
    spec = proto.message(name)
    arb_id, good = proto.sender(name).encode(data.draw(signal_values(spec)))
    for bit in range(29):
        result = proto.decode(arb_id ^ (1 << bit), good)
        if bit >= 26:
            assert result.ok
            assert result.message == name
        else:
            assert not result.ok, (bit, result)


@FUZZ
@given(
    payload=st.binary(min_size=2, max_size=8),
    counter=st.integers(0, P01_COUNTER_MODULUS - 1),
    data_id=st.integers(0, 0xFFFF),
    bit=st.integers(0, 63),
)
def test_e2e_profile1_check_matches_an_independent_crc8(
    payload: bytes, counter: int, data_id: int, bit: int
) -> None:
    """autosar-e2e's Profile 1, as the codec calls it, against the CRC written above; a
    random frame passes exactly when its byte 0 is the oracle's CRC and its counter is not 15."""
    length = len(payload)
    frame = bytearray(payload)
    frame[1] = (frame[1] & 0xF0) | counter
    e2e.p01.e2e_p01_protect(
        frame, data_id, data_id_mode=P01_DATA_ID_MODE, length=length, increment_counter=False
    )
    assert frame[0] == p01_crc(bytes(frame), data_id)

    def check(x: bytes) -> bool:
        return e2e.p01.e2e_p01_check(
            bytearray(x), data_id, data_id_mode=P01_DATA_ID_MODE, length=length
        )

    assert check(bytes(frame))
    assert not check(flip(bytes(frame), bit % (8 * length)))
    random_ok = payload[0] == p01_crc(payload, data_id) and (payload[1] & 0x0F) != 0x0F
    assert check(payload) == random_ok


# --------------------------------------------------------------------------- frames, J1939


@FUZZ
@given(msg=raw_messages(protocol(PLANTS[0])))
def test_from_can_message_takes_only_29bit_data_frames(msg: can.Message) -> None:
    frame = from_can_message(msg)
    if not data_frame_29bit(msg):
        assert frame is None
        return
    assert frame == (msg.arbitration_id, bytes(msg.data))
    assert type(frame[1]) is bytes


@FUZZ
@given(
    arb_id=st.integers(0, MAX_EXTENDED_ID),
    data=st.one_of(
        payloads,
        st.sampled_from(FD_LENGTHS[9:]).flatmap(lambda n: st.binary(min_size=n, max_size=n)),
    ),
)
def test_to_and_from_can_message_round_trip(arb_id: int, data: bytes) -> None:
    """Up to 8 bytes a classic frame, beyond a CAN FD frame with bit-rate switch."""
    msg = to_can_message(arb_id, data)
    assert msg.is_fd == msg.bitrate_switch == (len(data) > 8)
    assert from_can_message(msg) == (arb_id, data)


@settings(max_examples=500, deadline=None, database=None)
@given(arb_id=st.integers(-(2**40), 2**40))
def test_j1939_split_never_raises_and_make_id_inverts_it(arb_id: int) -> None:
    ident = split_id(arb_id)
    masked = arb_id & MAX_EXTENDED_ID
    assert 0 <= ident.priority <= 7
    assert 0 <= ident.pgn <= 0x3FFFF
    assert 0 <= ident.source_address <= 0xFF
    pdu1 = (ident.pgn >> 8) & 0xFF < PDU2_THRESHOLD
    assert (ident.destination_address is not None) == pdu1
    dest = ident.destination_address if pdu1 else 0xFF
    assert make_id(ident.priority, ident.pgn, ident.source_address, dest) == masked


@settings(max_examples=500, deadline=None, database=None)
@given(
    priority=st.integers(-2, 9),
    pgn=st.integers(-2, 0x40001),
    sa=st.integers(-2, 257),
    da=st.integers(-2, 257),
)
def test_j1939_make_id_raises_only_value_error_and_split_recovers_fields(
    priority: int, pgn: int, sa: int, da: int
) -> None:
    try:
        arb_id = make_id(priority, pgn, sa, da)
    except ValueError:
        pdu1 = (pgn >> 8) & 0xFF < PDU2_THRESHOLD
        assert not (
            0 <= priority <= 7
            and 0 <= pgn <= 0x3FFFF
            and 0 <= sa <= 0xFF
            and (not pdu1 or 0 <= da <= 0xFF)
        )
        return
    assert 0 <= arb_id <= MAX_EXTENDED_ID
    ident = split_id(arb_id)
    assert (ident.priority, ident.source_address) == (priority, sa)
    if (pgn >> 8) & 0xFF >= PDU2_THRESHOLD:
        assert ident.pgn == pgn
        assert ident.destination_address is None
    else:
        assert ident.pgn == pgn & 0x3FF00
        assert ident.destination_address == da


# --------------------------------------------------------------------------- the nodes


@pytest.fixture(scope="module")
def trace(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Callable[[str], TraceWriter]]:
    """Both nodes record what they receive, so the recorder is fuzzed with them: one trace
    per plant, as a run has (two plants' messages of one name have different signals)."""
    folder = tmp_path_factory.mktemp("fuzz")
    with contextlib.ExitStack() as stack:
        writers: dict[str, TraceWriter] = {}

        def of(plant: str) -> TraceWriter:
            if plant not in writers:
                writer = TraceWriter(folder / f"{plant}.mcap", flush_interval_s=0)
                writers[plant] = stack.enter_context(writer)
            return writers[plant]

        yield of


@pytest.fixture(scope="module")
def plants() -> Iterator[dict[str, PlantInstance]]:
    """One FMU instance per plant with a bridge; a frame handler never steps it."""
    with contextlib.ExitStack() as stack:
        opened = {}
        for plant in BRIDGE_PLANTS:
            mapping = load_mapping(plant, protocol(plant), fmu_path(plant))
            outputs = [v.name for v in load_plant(plant).by_causality("output")]
            instance = PlantInstance(fmu_path(plant), 0.01, mapping.fmu_inputs, outputs, {})
            opened[plant] = stack.enter_context(instance)
        yield opened


@pytest.fixture(scope="module")
def controller_bus() -> Iterator[can.BusABC]:
    """Where fuzzed controllers send their answers: a channel nobody listens on."""
    bus = can.Bus(interface="virtual", channel=f"fuzz-{time.monotonic_ns()}")
    yield bus
    bus.shutdown()


def make_bridge(plant: str, instance: PlantInstance, trace: TraceWriter | None) -> Bridge:
    proto = protocol(plant)
    mapping = load_mapping(plant, proto, fmu_path(plant))
    bus = can.Bus(interface="virtual", channel=f"fuzz-bridge-{time.monotonic_ns()}")
    bus.shutdown()  # the frame handler never sends; a closed bus would say so loudly
    return Bridge(instance, proto, mapping, bus, dt_s=0.01, trace=trace)


@functools.cache
def controller_scenario(plant: str) -> Scenario:
    return load_scenario(CONTROLLER_SCENARIOS[plant])


def make_controller(plant: str, bus: can.BusABC, trace: TraceWriter | None) -> ControllerNode:
    scenario = controller_scenario(plant)
    return ControllerNode(protocol(plant), bus, make_app(scenario), dt_s=scenario.dt_s, trace=trace)


def consumed_by(node: ControllerNode) -> tuple[str, ...]:
    return (*node.app.sensor_messages, node.app.actuator_status_message)


def run_script(
    script: list[tuple[str, object]], proto: Protocol
) -> Iterator[tuple[can.Message, str | None, str | None]]:
    """Turn a drawn script into frames; valid ones from one sender per message, in order.
    Yields each frame, for a valid one its message name, and for one from a sender (valid
    or flipped) its message name."""
    senders: dict[str, Sender] = {}
    for kind, arg in script:
        if kind == "raw":
            assert isinstance(arg, can.Message)
            yield arg, None, None
            continue
        name, values, *bit = arg  # type: ignore[misc]
        sender = senders.setdefault(name, proto.sender(name))
        arb_id, payload = sender.encode(values)
        if bit:
            payload = flip(payload, bit[0])
        yield to_can_message(arb_id, payload), None if bit else name, name


def in_order_accepted(spec: MessageSpec, missed: int) -> bool:
    """Whether a valid frame, after ``missed`` frames of its sender the receiver did not
    take, must be accepted. Profile 1 widens the allowed counter gap at every check, so
    always; Profile 4's allowance is fixed (``MaxDeltaCounter`` 2 with the default
    ``max_delta_counter_init`` 1): after two or more lost in a row it re-syncs instead
    (``WRONG_SEQUENCE``) and takes the next one."""
    return spec.e2e.widens or missed <= 1


def track_missed(missed: collections.Counter[str], sent: str | None, result: RxResult) -> None:
    """Frames of each sender since the receiver last took one (accepted or re-synced on)."""
    if sent is not None:
        took = result.ok or result.status is RxStatus.WRONG_SEQUENCE
        missed[sent] = 0 if took else missed[sent] + 1


@pytest.mark.parametrize("plant", BRIDGE_PLANTS)
@HEAVY
@given(data=st.data())
def test_bridge_frame_handler_counts_every_rejected_frame_once(
    plant: str,
    data: st.DataObject,
    plants: dict[str, PlantInstance],
    trace: Callable[[str], TraceWriter],
) -> None:
    proto = protocol(plant)
    bridge = make_bridge(plant, plants[plant], trace(plant))
    command = bridge.mapping.command
    shadow = proto.receiver(command)  # the same checks with the same history: accepted?
    script = data.draw(frame_scripts(proto, (command,)))
    missed: collections.Counter[str] = collections.Counter()
    for tick, (msg, valid_name, sent) in enumerate(run_script(script, proto)):
        before = sum(bridge.stats.drops.values())
        got = bridge._on_frame(msg, tick)
        delta = sum(bridge.stats.drops.values()) - before
        spec = spec_by_pgn(proto, msg.arbitration_id) if data_frame_29bit(msg) else None
        if not data_frame_29bit(msg):
            assert (got, delta) == (None, 1)
            assert bridge.stats.drops[NOT_A_DATA_FRAME]
        elif spec is None:
            assert (got, delta) == (None, 1)
        elif spec.name != command:
            assert (got, delta) == (None, 0)  # not ours
        else:
            result = shadow.check(msg.arbitration_id, bytes(msg.data))
            ok = result.ok
            assert (got is not None, delta) == (ok, 0 if ok else 1)
            if valid_name is not None and in_order_accepted(spec, missed[valid_name]):
                assert ok  # a valid frame sent in order is accepted
            track_missed(missed, sent, result)
            if got is not None:
                name, values, _, echo = got
                assert name == command
                assert set(values) == {sig for sig, _ in bridge.mapping.command_signals}
                assert 0 <= echo <= 255


@pytest.mark.parametrize("plant", sorted(CONTROLLER_SCENARIOS))
@HEAVY
@given(data=st.data())
def test_controller_frame_handler_counts_every_rejected_frame_once(
    plant: str,
    data: st.DataObject,
    controller_bus: can.BusABC,
    trace: Callable[[str], TraceWriter],
) -> None:
    proto = protocol(plant)
    node = make_controller(plant, controller_bus, trace(plant))
    consumed = consumed_by(node)
    shadow = proto.receivers(list(consumed))
    script = data.draw(frame_scripts(proto, consumed))
    missed: collections.Counter[str] = collections.Counter()
    for msg, valid_name, sent in run_script(script, proto):
        before = sum(node.stats.drops.values())
        node._on_frame(msg)  # accepted sensor sets run the control program and answer
        delta = sum(node.stats.drops.values()) - before
        spec = spec_by_pgn(proto, msg.arbitration_id) if data_frame_29bit(msg) else None
        if not data_frame_29bit(msg):
            assert delta == 1
            assert node.stats.drops[NOT_A_DATA_FRAME]
        elif spec is None:
            assert delta == 1
        elif spec.name not in consumed:
            assert delta == 0  # not ours, or our own frame echoed back
        else:
            result = shadow.check(msg.arbitration_id, bytes(msg.data))
            ok = result.ok
            assert delta == (0 if ok else 1)
            if valid_name is not None and in_order_accepted(spec, missed[valid_name]):
                assert ok
            track_missed(missed, sent, result)


def mid_range(spec: MessageSpec) -> dict[str, float]:
    out = {}
    for name in spec.payload_signals:
        lo, hi, _ = spec.signal_range(name)
        out[name] = float(round((lo + hi) / 2))
    return out


@pytest.mark.parametrize("plant", sorted(CONTROLLER_SCENARIOS))
def test_controller_answers_a_valid_set_and_neutral_after_one_bit_flip(plant: str) -> None:
    """End to end through the handler: a complete valid sensor set is answered with an ACTIVE
    command echoing its cycle; the same with one flipped bit in one sensor frame is answered
    with NEUTRAL (sensor data invalid), and the flip is counted once."""
    proto = protocol(plant)
    channel = f"fuzz-answer-{time.monotonic_ns()}"
    with (
        can.Bus(interface="virtual", channel=channel) as node_bus,
        can.Bus(interface="virtual", channel=channel) as listener,
    ):
        node = make_controller(plant, node_bus, None)
        app = node.app
        senders = {m: proto.sender(m) for m in app.sensor_messages}
        command_rx = proto.receiver(app.command_message)
        modes = {v: k for k, v in command_rx.spec.choices("Mode").items()}
        for cycle, corrupt in itertools.product(range(3), (False, True)):
            cycle = 2 * cycle + corrupt
            for n, name in enumerate(app.sensor_messages):
                values = mid_range(proto.message(name)) | {"SensorStatus": 0b11, "Cycle": cycle}
                arb_id, payload = senders[name].encode(values)
                if corrupt and n == 0:
                    payload = flip(payload, 8 * len(payload) - 1)
                node._on_frame(to_can_message(arb_id, payload))
            answer = listener.recv(timeout=1.0)
            while answer is not None and answer.arbitration_id != command_rx.spec.arbitration_id:
                answer = listener.recv(timeout=1.0)  # status frames in between
            assert answer is not None
            result = command_rx.check(answer.arbitration_id, bytes(answer.data))
            assert result.ok
            assert result.signals["CycleEcho"] == cycle
            if corrupt:
                assert result.signals["Mode"] == modes["NEUTRAL"]
                assert node.status is Status.FAULT
            else:  # the program decides whether it can act on the data; stick_cylinder can
                active = node.status is Status.OK
                assert active or plant != "stick_cylinder"
                assert result.signals["Mode"] == modes["ACTIVE" if active else "NEUTRAL"]
        assert dict(node.stats.drops) == {RxStatus.WRONG_CRC.value: 3}


def test_a_late_sibling_after_a_corrupt_frame_is_not_answered_twice() -> None:
    """A corrupt sensor frame ends its cycle with a neutral answer; the valid sibling
    arriving after it, and a second corrupt frame, must not answer that cycle again (each
    repeat used to advance the controller's clock by 256 ticks)."""
    proto = protocol("stick_cylinder")
    with can.Bus(interface="virtual", channel=f"late-{time.monotonic_ns()}") as bus:
        node = make_controller("stick_cylinder", bus, None)
        sensors, pressures = proto.sender("StickSensors"), proto.sender("StickPressures")
        good = {"SensorStatus": 3, "Cycle": 7, "Extension": 0.4, "LoadPinForce": 0.0}
        node._on_frame(to_can_message(*sensors.encode(good)))
        arb_id, data = pressures.encode(
            {"SensorStatus": 3, "Cycle": 7, "PressureA": 1e6, "PressureB": 1e6}
        )
        node._on_frame(to_can_message(arb_id, flip(data, 30)))  # corrupt: cycle 7 answered
        assert (node.stats.cycles, node.tick) == (1, 0)
        node._on_frame(to_can_message(arb_id, data))  # the valid sibling, late
        node._on_frame(to_can_message(arb_id, flip(data, 31)))  # another corrupt one
        assert (node.stats.cycles, node.tick) == (1, 0)
        good["Cycle"] = 8
        node._on_frame(to_can_message(*sensors.encode(good)))
        node._on_frame(
            to_can_message(
                *pressures.encode(
                    {"SensorStatus": 3, "Cycle": 8, "PressureA": 1e6, "PressureB": 1e6}
                )
            )
        )
        assert (node.stats.cycles, node.tick) == (2, 1)
