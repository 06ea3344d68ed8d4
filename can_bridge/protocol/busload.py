"""Worst-case bus load of a protocol at its cycle times.

Frame length (classic CAN data frame, worst-case bit stuffing), after Davis,
Burns, Bril and Lukkien, "Controller Area Network (CAN) schedulability analysis:
refuted, revisited and revised", Real-Time Systems 35(3), 2007, eq. (1)::

    C(n) = g + 8 n + 13 + floor((g + 8 n - 1) / 4)      [bits]

``n`` is the number of data bytes. ``g`` is the number of bits, besides the
data, that are subject to bit stuffing, SOF through the end of the CRC
sequence: for a 29-bit (extended) frame SOF 1 + base ID 11 + SRR 1 + IDE 1 +
extension ID 18 + RTR 1 + r1 1 + r0 1 + DLC 4 + CRC 15 = 54 (34 for an 11-bit
frame). 13 bits are never stuffed: CRC delimiter 1, ACK slot 1, ACK delimiter 1,
end of frame 7 and the 3-bit intermission that must separate frames. A stuff
bit follows five equal bits and itself starts the next run, so at most one in
every four bits after the first is a stuff bit: ``floor((g + 8 n - 1) / 4)``.
An 8-byte extended frame thus takes at most 160 bit times (64 + 67 + 29).

CAN FD frames (ISO 11898-1:2015) have two phases. At the nominal bitrate: the
arbitration field and the control bits up to BRS (extended: SOF 1, base ID 11, SRR 1,
IDE 1, ID extension 18, RRS 1, FDF 1, res 1, BRS 1 = 36 bits; 11-bit: 17), and the
unstuffed tail ACK slot 1, ACK delimiter 1, EOF 7 and intermission 3 = 12 bits. At the
data bitrate (when BRS is set): ESI 1, DLC 4, the data, the stuff count 4 (3-bit Gray
count + parity), the CRC (17 bits for up to 16 data bytes, 21 beyond) and the CRC
delimiter. SOF through the end of the data field is dynamically stuffed, worst case one
stuff bit in every four bits after the first, as above; the stuff count and CRC carry
fixed stuff bits instead, one before the stuff count and one after every fourth bit,
``ceil((4 + crc) / 4)``. The dynamic stuff bits are split between the phases in
proportion: ``floor((a - 1) / 4)`` fall in the arbitration phase of ``a`` bits, the rest
in the data phase. A 64-byte extended frame with BRS thus takes 56 nominal + 680 data
bit times, 192 µs at 1 Mbit/s / 5 Mbit/s.
"""

from __future__ import annotations

from dataclasses import dataclass

from can_bridge.protocol.codec import Protocol

#: Bits subject to stuffing besides the data field, SOF..CRC sequence (Davis et al. ``g``).
STUFFED_HEADER_BITS = {True: 54, False: 34}
#: CRC delimiter, ACK slot, ACK delimiter, 7 EOF, 3 intermission: never stuffed.
UNSTUFFED_TAIL_BITS = 13

#: CAN FD, nominal phase, dynamically stuffed: SOF..BRS (extended / 11-bit identifier).
FD_ARBITRATION_BITS = {True: 36, False: 17}
#: CAN FD, nominal phase, unstuffed: ACK slot, ACK delimiter, 7 EOF, 3 intermission.
FD_TAIL_BITS = 12
#: CAN FD data lengths (DLC codes 0..15).
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def fd_crc_bits(dlc: int) -> int:
    """CRC length of a CAN FD frame: CRC-17 up to 16 data bytes, CRC-21 beyond."""
    return 17 if dlc <= 16 else 21


def fd_frame_bits_worst_case(dlc: int, *, extended: bool = True) -> tuple[int, int]:
    """Worst-case length of a CAN FD data frame, intermission included.

    Parameters
    ----------
    dlc : int
        Data bytes: 0..8, 12, 16, 20, 24, 32, 48 or 64.
    extended : bool
        29-bit identifier (default) or 11-bit.

    Returns
    -------
    tuple[int, int]
        ``(nominal, data)``: bit times at the nominal bitrate and at the data bitrate (with
        bit-rate switch), worst-case dynamic stuffing (see the module docstring).
    """
    if dlc not in FD_LENGTHS:
        raise ValueError(f"DLC {dlc}: a CAN FD frame carries one of {FD_LENGTHS} bytes")
    arbitration = FD_ARBITRATION_BITS[extended]
    dynamic_data = 5 + 8 * dlc  # ESI, DLC, data
    stuff_total = stuff_bits_worst_case(arbitration + dynamic_data)
    stuff_nominal = stuff_bits_worst_case(arbitration)
    fixed_field = 4 + fd_crc_bits(dlc)  # stuff count + CRC
    fixed_stuff = -(-fixed_field // 4)
    nominal = arbitration + stuff_nominal + FD_TAIL_BITS
    data = dynamic_data + (stuff_total - stuff_nominal) + fixed_field + fixed_stuff + 1
    return nominal, data


def fd_frame_bits_unstuffed(dlc: int, *, extended: bool = True) -> tuple[int, int]:
    """``(nominal, data)`` bit times of a CAN FD frame without dynamic stuff bits (the
    fixed stuff bits of the CRC field are always there)."""
    if dlc not in FD_LENGTHS:
        raise ValueError(f"DLC {dlc}: a CAN FD frame carries one of {FD_LENGTHS} bytes")
    fixed_field = 4 + fd_crc_bits(dlc)
    return (
        FD_ARBITRATION_BITS[extended] + FD_TAIL_BITS,
        5 + 8 * dlc + fixed_field + -(-fixed_field // 4) + 1,
    )


def frame_time_worst_case_s(
    dlc: int, bitrate: int, *, fd: bool = False, data_bitrate: int | None = None
) -> float:
    """Worst-case time a 29-bit data frame occupies the bus, in seconds.

    Parameters
    ----------
    dlc : int
        Data bytes.
    bitrate : int
        Nominal bitrate, bit/s.
    fd : bool
        CAN FD frame (with bit-rate switch when ``data_bitrate`` is given).
    data_bitrate : int | None
        CAN FD data-phase bitrate, bit/s; ``None``: no bit-rate switch.
    """
    if not fd:
        return frame_bits_worst_case(dlc) / bitrate
    nominal, data = fd_frame_bits_worst_case(dlc)
    return nominal / bitrate + data / (data_bitrate or bitrate)


def stuff_bits_worst_case(stuffed_region_bits: int) -> int:
    """Most stuff bits a region of ``stuffed_region_bits`` bits can need."""
    return max(stuffed_region_bits - 1, 0) // 4


def frame_bits_worst_case(dlc: int, *, extended: bool = True) -> int:
    """Worst-case length in bit times of a classic CAN data frame, intermission included.

    Parameters
    ----------
    dlc : int
        Data bytes, 0..8.
    extended : bool
        29-bit identifier (default) or 11-bit.

    Returns
    -------
    int
        Bit times on the bus, worst-case stuffing (Davis et al. 2007, eq. 1).
    """
    if not 0 <= dlc <= 8:
        raise ValueError(f"DLC {dlc} outside 0..8 (classic CAN)")
    stuffed = STUFFED_HEADER_BITS[extended] + 8 * dlc
    return stuffed + UNSTUFFED_TAIL_BITS + stuff_bits_worst_case(stuffed)


def frame_bits_unstuffed(dlc: int, *, extended: bool = True) -> int:
    """Length in bit times without any stuff bit (the best case), intermission included."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"DLC {dlc} outside 0..8 (classic CAN)")
    return STUFFED_HEADER_BITS[extended] + 8 * dlc + UNSTUFFED_TAIL_BITS


@dataclass(frozen=True, slots=True)
class MessageLoad:
    """Bus usage of one periodic message.

    Attributes
    ----------
    name : str
        DBC message name.
    arbitration_id : int
        Its identifier.
    dlc : int
        Data bytes.
    period_us : int
        Exact cycle time in µs.
    bits_per_frame : int
        Worst-case frame length in bit times.
    frames_per_s : float
        ``1e6 / period_us``.
    bits_per_s : float
        ``bits_per_frame * frames_per_s``.
    load : float
        Fraction of the bus time, 0..1 (and above when overloaded).
    is_fd : bool
        CAN FD frame with bit-rate switch; ``bits_per_frame`` is then nominal + data.
    data_bits_per_frame : int
        Of ``bits_per_frame``, the bit times at the data bitrate (0 for classic frames).
    """

    name: str
    arbitration_id: int
    dlc: int
    period_us: int
    bits_per_frame: int
    frames_per_s: float
    bits_per_s: float
    load: float
    is_fd: bool = False
    data_bits_per_frame: int = 0


@dataclass(frozen=True, slots=True)
class BusLoad:
    """Bus usage of a whole protocol at one bitrate.

    Attributes
    ----------
    bitrate : int
        bit/s.
    messages : tuple[MessageLoad, ...]
        Per message, in DBC order.
    frames_per_s, bits_per_s : float
        Totals.
    load : float
        Total worst-case fraction of the bus time.
    data_bitrate : int | None
        CAN FD data-phase bit/s (``None`` for a classic protocol).
    """

    bitrate: int
    messages: tuple[MessageLoad, ...]
    frames_per_s: float
    bits_per_s: float
    load: float
    data_bitrate: int | None = None


def bus_load(protocol: Protocol, bitrate: int | None = None) -> BusLoad:
    """Worst-case load of ``protocol`` with every message at its exact cycle time.

    Parameters
    ----------
    protocol : Protocol
        A loaded protocol (cycle times from ``HilcanCycleTimeUs``; CAN FD messages at the
        protocol's data bitrate in their data phase).
    bitrate : int | None
        Nominal bit/s; default the DBC's declared ``Baudrate``.

    Returns
    -------
    BusLoad
        Per-message and total figures.
    """
    rate = protocol.bitrate if bitrate is None else int(bitrate)
    if rate <= 0:
        raise ValueError(f"bitrate {rate} bit/s must be positive")
    data_rate = getattr(protocol, "data_bitrate", None)
    rows = []
    for spec in protocol.messages:
        fd = bool(spec.db_message.is_fd)
        if fd:
            nominal, data = fd_frame_bits_worst_case(spec.dlc, extended=True)
        else:
            nominal, data = frame_bits_worst_case(spec.dlc, extended=True), 0
        frames_per_s = 1e6 / spec.cycle_time_us
        seconds = frame_time_worst_case_s(spec.dlc, rate, fd=fd, data_bitrate=data_rate)
        rows.append(
            MessageLoad(
                name=spec.name,
                arbitration_id=spec.arbitration_id,
                dlc=spec.dlc,
                period_us=spec.cycle_time_us,
                bits_per_frame=nominal + data,
                frames_per_s=frames_per_s,
                bits_per_s=(nominal + data) * frames_per_s,
                load=seconds * frames_per_s,
                is_fd=fd,
                data_bits_per_frame=data,
            )
        )
    return BusLoad(
        bitrate=rate,
        messages=tuple(rows),
        frames_per_s=sum(r.frames_per_s for r in rows),
        bits_per_s=sum(r.bits_per_s for r in rows),
        load=sum(r.load for r in rows),
        data_bitrate=data_rate if any(r.is_fd for r in rows) else None,
    )
