"""Bus load: the worst-case frame-length formula against a bit-level CAN frame model."""

from __future__ import annotations

import itertools
import random
from pathlib import Path

import pytest

from can_bridge.protocol import bus_load, frame_bits_worst_case, load_protocol
from can_bridge.protocol.busload import (
    FD_LENGTHS,
    fd_frame_bits_unstuffed,
    fd_frame_bits_worst_case,
    frame_bits_unstuffed,
    frame_time_worst_case_s,
    stuff_bits_worst_case,
)
from hilcan.cli import main

PROTO = load_protocol("stick_cylinder")

# --------------------------------------------------------------------------- bit-level model
# ISO 11898-1 classic extended data frame, written from the field list:
# SOF | base ID (11) | SRR | IDE | ID extension (18) | RTR | r1 | r0 | DLC (4) | data | CRC (15)
# are bit-stuffed; CRC delimiter, ACK slot, ACK delimiter, EOF (7) and the intermission (3)
# are not. Dominant = 0, recessive = 1.

UNSTUFFED_TAIL = [1, 0, 1] + [1] * 7 + [1] * 3  # ACK slot driven dominant by a receiver


def bits_of(value: int, width: int) -> list[int]:
    return [(value >> (width - 1 - i)) & 1 for i in range(width)]


def crc15(bits: list[int], crc: int = 0) -> int:
    """CAN CRC-15 (polynomial 0x4599, init 0), bit-serial as the standard describes it."""
    for bit in bits:
        feedback = bit ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= 0x4599
    return crc


def header_bits(arbitration_id: int, dlc: int) -> list[int]:
    ident = bits_of(arbitration_id, 29)
    return [0, *ident[:11], 1, 1, *ident[11:], 0, 0, 0, *bits_of(dlc, 4)]


def stuffed_region(arbitration_id: int, data: bytes) -> list[int]:
    """SOF..CRC sequence before stuffing."""
    bits = header_bits(arbitration_id, len(data))
    for byte in data:
        bits += bits_of(byte, 8)
    return bits + bits_of(crc15(bits), 15)


def stuff(bits: list[int]) -> list[int]:
    """Insert a complementary bit after every 5 equal bits (stuff bits count in runs)."""
    out: list[int] = []
    run = 0
    for bit in bits:
        run = run + 1 if out and out[-1] == bit else 1
        out.append(bit)
        if run == 5:
            out.append(1 - bit)
            run = 1
    return out


def destuff(bits: list[int]) -> list[int]:
    out: list[int] = []
    run, skip = 0, False
    for i, bit in enumerate(bits):
        if skip:
            skip = False
            run = 1
            continue
        run = run + 1 if i and bits[i - 1] == bit else 1
        out.append(bit)
        if run == 5:
            skip = True
    return out


def frame_length(arbitration_id: int, data: bytes) -> int:
    """Bit times of one frame on the wire, intermission included."""
    return len(stuff(stuffed_region(arbitration_id, data))) + len(UNSTUFFED_TAIL)


def stuff_count_from(bits: list[int], last: int | None, run: int) -> tuple[int, int | None, int]:
    n = 0
    for bit in bits:
        if bit == last:
            run += 1
        else:
            last, run = bit, 1
        if run == 5:
            n += 1
            last, run = 1 - bit, 1
    return n, last, run


def constructed_worst_case(dlc: int, tail_bits: int = 10) -> tuple[int, bytes]:
    """ID and data that maximise the stuff bits of a real frame (its CRC included).

    Dynamic programming over the free bits (29 ID bits, 8*dlc data bits) with the
    fixed ones (SOF, SRR, IDE, RTR, r1, r0, DLC) in place, keeping the best prefix
    per stuffing state; then every value of the last ``tail_bits`` free bits is tried
    with the CRC it produces.
    """
    fixed = header_bits(0, dlc)
    free_positions = [1 + i for i in range(11)] + [14 + i for i in range(18)]
    template: list[int | None] = [None if i in free_positions else b for i, b in enumerate(fixed)]
    template += [None] * (8 * dlc)
    tail = min(tail_bits, 29 + 8 * dlc)
    free_seen = 0
    split = len(template)
    for i in range(len(template) - 1, -1, -1):  # prefix ends before the last `tail` free bits
        if template[i] is None:
            free_seen += 1
            if free_seen == tail:
                split = i
                break
    # state (last bit, run length) -> (stuff bits so far, prefix bits)
    states: dict[tuple[int | None, int], tuple[int, list[int]]] = {(None, 0): (0, [])}
    for slot in template[:split]:
        new: dict[tuple[int | None, int], tuple[int, list[int]]] = {}
        for (last, run), (count, prefix) in states.items():
            for bit in (0, 1) if slot is None else (slot,):
                n, new_last, new_run = stuff_count_from([bit], last, run)
                key = (new_last, new_run)
                if key not in new or new[key][0] < count + n:
                    new[key] = (count + n, [*prefix, bit])
        states = new
    best: tuple[int, list[int]] = (-1, [])
    rest = template[split:]
    for (last, run), (count, prefix) in states.items():
        for choice in itertools.product((0, 1), repeat=tail):
            it = iter(choice)
            body = prefix + [next(it) if slot is None else slot for slot in rest]
            crc = bits_of(crc15(body), 15)
            n, _, _ = stuff_count_from(body[split:] + crc, last, run)
            if count + n > best[0]:
                best = (count + n, body)
    body = best[1]
    ident = body[1:12] + body[14:32]
    arbitration_id = int("".join(map(str, ident)), 2)
    data_bits = body[len(fixed) :]
    data = bytes(int("".join(map(str, data_bits[i : i + 8])), 2) for i in range(0, 8 * dlc, 8))
    return arbitration_id, data


# --------------------------------------------------------------------------- model checks


def test_crc15_model_check_value() -> None:
    # CRC-15/CAN (reveng catalogue): check value of "123456789" is 0x059E.
    bits = [b for byte in b"123456789" for b in bits_of(byte, 8)]
    assert crc15(bits) == 0x059E


def test_stuffing_model_obeys_the_can_rule() -> None:
    rng = random.Random(1)
    for _ in range(500):
        bits = [rng.randint(0, 1) for _ in range(rng.randint(1, 140))]
        wire = stuff(bits)
        assert destuff(wire) == bits
        assert not any(len(set(wire[i : i + 6])) == 1 for i in range(len(wire) - 5))


def test_stuff_term_is_tight_for_unconstrained_bits() -> None:
    for length in range(1, 17):
        worst = max(
            len(stuff(list(bits))) - length for bits in itertools.product((0, 1), repeat=length)
        )
        assert worst == stuff_bits_worst_case(length), length
    # The pattern 00000 1111 0000 1111 ... reaches the bound at the frame's region length.
    for dlc in range(9):
        region = 54 + 8 * dlc
        pattern = [0] * 5 + [(k // 4 + 1) % 2 for k in range(region - 5)]
        assert len(stuff(pattern)) - region == stuff_bits_worst_case(region)
        assert len(stuff(pattern)) + 13 == frame_bits_worst_case(dlc)


# --------------------------------------------------------------------------- formula vs model


def test_formula_bounds_every_random_frame() -> None:
    rng = random.Random(2)
    for _ in range(3000):
        dlc = rng.randint(0, 8)
        arb_id = rng.getrandbits(29)
        data = rng.randbytes(dlc)
        length = frame_length(arb_id, data)
        assert frame_bits_unstuffed(dlc) <= length <= frame_bits_worst_case(dlc)


@pytest.mark.parametrize("dlc", range(9))
def test_formula_is_near_the_constructed_worst_case(dlc: int) -> None:
    arb_id, data = constructed_worst_case(dlc)
    length = frame_length(arb_id, data)
    assert length <= frame_bits_worst_case(dlc)
    # Fixed header bits and the CRC keep real frames a few bits under the bound.
    assert frame_bits_worst_case(dlc) - length <= 4, (dlc, length)


def test_protocol_frames_fit_their_budget() -> None:
    rng = random.Random(3)
    for spec in PROTO.messages:
        budget = frame_bits_worst_case(spec.dlc)
        for _ in range(200):
            data = rng.randbytes(spec.dlc)
            assert frame_length(spec.arbitration_id, data) <= budget


def test_published_frame_lengths() -> None:
    # Davis et al. 2007, section 3: 8 data bytes take at most 135 (11-bit) / 160 (29-bit) bits.
    assert frame_bits_worst_case(8, extended=False) == 135
    assert frame_bits_worst_case(8) == 160
    with pytest.raises(ValueError, match="DLC"):
        frame_bits_worst_case(9)


# --------------------------------------------------------------------------- protocol load


def test_stick_cylinder_load_stays_under_60_percent_at_250k() -> None:
    load = bus_load(PROTO)
    assert load.bitrate == 250_000
    assert load.load <= 0.60
    unstuffed = sum(frame_bits_unstuffed(m.dlc) * 1e6 / m.cycle_time_us for m in PROTO.messages)
    assert load.bits_per_s > unstuffed  # worst case exceeds the no-stuffing floor
    for row, spec in zip(load.messages, PROTO.messages, strict=True):
        assert row.frames_per_s == pytest.approx(1e6 / spec.cycle_time_us)
        assert row.bits_per_s == pytest.approx(row.bits_per_frame * row.frames_per_s)
    assert load.bits_per_s == pytest.approx(sum(r.bits_per_s for r in load.messages))
    assert load.frames_per_s == pytest.approx(3 * 1e6 / 3333 + 2 * 10)


def test_load_scales_with_bitrate() -> None:
    base = bus_load(PROTO, 250_000)
    fast = bus_load(PROTO, 1_000_000)
    assert fast.load == pytest.approx(base.load / 4)
    with pytest.raises(ValueError, match="bitrate"):
        bus_load(PROTO, 0)


# --------------------------------------------------------------------------- command line


def test_cli_prints_table_and_total(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bus-load"]) == 0
    out = capsys.readouterr().out
    for spec in PROTO.messages:
        assert spec.name in out
    total_line = next(line for line in out.splitlines() if line.startswith("total"))
    assert f"{bus_load(PROTO).load * 100:.2f}%" in total_line
    assert "@250k" in out
    assert "@500k" not in out


def test_cli_standard_and_extra_bitrates(capsys: pytest.CaptureFixture[str]) -> None:
    dbc = Path(PROTO.path)
    assert main(["bus-load", "--dbc", str(dbc), "--bitrate", "125k", "--standard-bitrates"]) == 0
    out = capsys.readouterr().out
    header = next(line for line in out.splitlines() if line.startswith("message"))
    assert header.split()[-4:] == ["@125k", "@250k", "@500k", "@1M"]
    total_line = next(line for line in out.splitlines() if line.startswith("total"))
    for rate in (125_000, 250_000, 500_000, 1_000_000):
        assert f"{bus_load(PROTO, rate).load * 100:.2f}%" in total_line


def test_cli_reports_a_bad_dbc(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.dbc"
    bad.write_text('VERSION ""\n\nBU_: A\n\nBO_ 256 M: 8 A\n SG_ S : 0|8@1+ (1,0) [0|1] "" A\n')
    assert main(["bus-load", "--dbc", str(bad)]) == 1
    assert str(bad) in capsys.readouterr().err


# --------------------------------------------------------------------------- CAN FD
# ISO 11898-1:2015 FD extended data frame with bit-rate switch, from the field list:
# nominal: SOF | base ID (11) | SRR | IDE | ID extension (18) | RRS | FDF | res | BRS
# data:    ESI | DLC (4) | data | stuff count (4) | CRC (17/21) | CRC delimiter
# nominal: ACK slot | ACK delimiter | EOF (7) | intermission (3)
# SOF..data are dynamically stuffed; stuff count and CRC carry fixed stuff bits (one before
# the stuff count, one after every fourth bit), whatever their values: their length does not
# depend on the CRC's value.

FD_DLC_CODE = {n: c for c, n in enumerate(FD_LENGTHS)}


def fd_dynamic_bits(arbitration_id: int, data: bytes) -> tuple[list[int], int]:
    """SOF..end of data before stuffing, and how many of them are in the nominal phase."""
    ident = bits_of(arbitration_id, 29)
    nominal = [0, *ident[:11], 1, 1, *ident[11:], 0, 1, 0, 1]  # ..RRS FDF res BRS
    data_phase = [0, *bits_of(FD_DLC_CODE[len(data)], 4)]  # ESI, DLC
    for byte in data:
        data_phase += bits_of(byte, 8)
    return nominal + data_phase, len(nominal)


def fd_frame_length(arbitration_id: int, data: bytes) -> tuple[int, int]:
    """(nominal, data) bit times of one real FD frame, stuffing applied bit by bit."""
    bits, n_nominal = fd_dynamic_bits(arbitration_id, data)
    wire_nominal = wire_data = 0
    last, run = None, 0
    for i, bit in enumerate(bits):
        run = run + 1 if bit == last else 1
        last = bit
        extra = 0
        if run == 5:
            extra, last, run = 1, 1 - bit, 1
        if i < n_nominal:
            wire_nominal += 1 + extra
        else:
            wire_data += 1 + extra
    fixed = 4 + (17 if len(data) <= 16 else 21)
    fixed_stuff = len(range(0, fixed, 4))  # before bits 1, 5, 9, ... of the field
    return wire_nominal + 12, wire_data + fixed + fixed_stuff + 1


def test_fd_formula_bounds_every_random_frame_in_each_phase() -> None:
    rng = random.Random(5)
    for _ in range(3000):
        dlc = rng.choice(FD_LENGTHS)
        arb_id = rng.getrandbits(29)
        data = rng.randbytes(dlc)
        nominal, data_bits = fd_frame_length(arb_id, data)
        lo_n, lo_d = fd_frame_bits_unstuffed(dlc)
        hi_n, hi_d = fd_frame_bits_worst_case(dlc)
        assert lo_n <= nominal <= hi_n
        assert lo_d <= data_bits <= hi_d


@pytest.mark.parametrize("dlc", [0, 8, 12, 16, 20, 24, 32, 48, 64])
def test_fd_formula_is_near_a_stuffing_pattern_frame(dlc: int) -> None:
    """The best frame of one repeated data byte (e.g. 0x0F: a stuff bit every four bits)
    after an identifier of zeros comes within a few bits of the bound in each phase (the
    fixed SRR, IDE, FDF, BRS, ESI bits keep real frames under it)."""
    nominal, data_bits = max(fd_frame_length(0, bytes([b] * dlc)) for b in range(256))
    hi_n, hi_d = fd_frame_bits_worst_case(dlc)
    assert hi_n - 3 <= nominal <= hi_n
    assert hi_d - 2 <= data_bits <= hi_d, (dlc, data_bits, hi_d)


def test_fd_crc_length_and_published_sizes() -> None:
    assert fd_frame_bits_unstuffed(16)[1] == 5 + 128 + 4 + 17 + 6 + 1
    assert fd_frame_bits_unstuffed(20)[1] == 5 + 160 + 4 + 21 + 7 + 1
    assert fd_frame_bits_worst_case(64) == (56, 680)
    with pytest.raises(ValueError, match="DLC"):
        fd_frame_bits_worst_case(10)
    # 192 µs for a 64-byte frame at 1 Mbit/s nominal, 5 Mbit/s data
    t = frame_time_worst_case_s(64, 1_000_000, fd=True, data_bitrate=5_000_000)
    assert t == pytest.approx(56e-6 + 680 / 5e6)


def test_payload_arm_fd_protocol_at_500_hz_stays_under_60_percent() -> None:
    """The issue's case: q, q̇ and the wrist wrench at 500 Hz with the torque command answer
    it. In classic 8-byte frames (12 of them, 160 bits worst case) that is 192 % of 500
    kbit/s; as CAN FD frames with bit-rate switch at 1 / 5 Mbit/s it is well under 60 %."""
    proto = load_protocol("payload_arm")
    assert proto.data_bitrate == 5_000_000
    load = bus_load(proto)
    assert all(m.is_fd for m in load.messages)
    assert load.load <= 0.60
    expected = sum(
        frame_time_worst_case_s(s.dlc, 1_000_000, fd=True, data_bitrate=5_000_000)
        * 1e6
        / s.cycle_time_us
        for s in proto.messages
    )
    assert load.load == pytest.approx(expected)
    assert 12 * frame_bits_worst_case(8) * 500 / 500_000 == pytest.approx(1.92)


def test_payload_arm_classic_fallback_at_250_hz_stays_under_60_percent() -> None:
    """The classic fallback in the same machine folder: the same signals in twelve 8-byte
    frames per cycle (three each for q, q-dot, the wrench and the torque command) at 250 Hz
    on 1 Mbit/s, Profile 1 on every frame; the load is the worst-case classic frame formula
    at each message's cycle time, under 60 %. The FD protocol at twice the rate needs less
    than half of it."""
    classic = load_protocol(
        Path(__file__).parent.parent / "can_bridge/machines/payload_arm/payload_arm_classic.dbc"
    )
    assert classic.data_bitrate is None
    assert classic.bitrate == 1_000_000
    assert all(m.dlc == 8 and m.e2e.number == 1 for m in classic.messages)
    cyclic = [m for m in classic.messages if m.cycle_time_us == 4000]
    assert len(cyclic) == 12
    load = bus_load(classic)
    assert not any(m.is_fd for m in load.messages)
    expected = (
        sum(frame_bits_worst_case(m.dlc) * 1e6 / m.cycle_time_us for m in classic.messages)
        / 1_000_000
    )
    assert load.load == pytest.approx(expected)
    assert 0.45 < load.load <= 0.60
    fd = bus_load(load_protocol("payload_arm"))
    assert fd.load < load.load / 2
    # the FD frames all carry E2E Profile 4: its 12-byte header is in the load above
    assert all(m.e2e.number == 4 for m in load_protocol("payload_arm").messages)


def test_bus_load_command_names_the_fd_data_phase(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bus-load", "--plant", "payload_arm"]) == 0
    out = capsys.readouterr().out
    assert "CAN FD data phase 5000000 bit/s" in out
    assert "ArmJoints" in out
