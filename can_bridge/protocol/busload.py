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
"""

from __future__ import annotations

from dataclasses import dataclass

from can_bridge.protocol.codec import Protocol

#: Bits subject to stuffing besides the data field, SOF..CRC sequence (Davis et al. ``g``).
STUFFED_HEADER_BITS = {True: 54, False: 34}
#: CRC delimiter, ACK slot, ACK delimiter, 7 EOF, 3 intermission: never stuffed.
UNSTUFFED_TAIL_BITS = 13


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
        Fraction of the bitrate, 0..1 (and above when overloaded).
    """

    name: str
    arbitration_id: int
    dlc: int
    period_us: int
    bits_per_frame: int
    frames_per_s: float
    bits_per_s: float
    load: float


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
        Total worst-case fraction of the bitrate.
    """

    bitrate: int
    messages: tuple[MessageLoad, ...]
    frames_per_s: float
    bits_per_s: float
    load: float


def bus_load(protocol: Protocol, bitrate: int | None = None) -> BusLoad:
    """Worst-case load of ``protocol`` with every message at its exact cycle time.

    Parameters
    ----------
    protocol : Protocol
        A loaded protocol (cycle times from ``HilcanCycleTimeUs``).
    bitrate : int | None
        bit/s; default the DBC's declared ``Baudrate``.

    Returns
    -------
    BusLoad
        Per-message and total figures.
    """
    rate = protocol.bitrate if bitrate is None else int(bitrate)
    if rate <= 0:
        raise ValueError(f"bitrate {rate} bit/s must be positive")
    rows = []
    for spec in protocol.messages:
        bits = frame_bits_worst_case(spec.dlc, extended=True)
        frames_per_s = 1e6 / spec.cycle_time_us
        bits_per_s = bits * frames_per_s
        rows.append(
            MessageLoad(
                name=spec.name,
                arbitration_id=spec.arbitration_id,
                dlc=spec.dlc,
                period_us=spec.cycle_time_us,
                bits_per_frame=bits,
                frames_per_s=frames_per_s,
                bits_per_s=bits_per_s,
                load=bits_per_s / rate,
            )
        )
    total_bits = sum(r.bits_per_s for r in rows)
    return BusLoad(
        bitrate=rate,
        messages=tuple(rows),
        frames_per_s=sum(r.frames_per_s for r in rows),
        bits_per_s=total_bits,
        load=total_bits / rate,
    )
