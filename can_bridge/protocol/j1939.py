"""J1939 29-bit identifier arithmetic (SAE J1939-21 §5.2).

An identifier is ``priority << 26 | PGN << 8 | SA`` for PDU2 parameter groups
(PDU format >= 240, which includes the proprietary-B range 0xFF00..0xFFFF). For
PDU1 groups (PDU format < 240) the low byte of the PGN field is the destination
address, not part of the PGN.
"""

from __future__ import annotations

from dataclasses import dataclass

#: Largest 29-bit identifier.
MAX_EXTENDED_ID = 0x1FFF_FFFF
#: PDU formats at or above this value are PDU2 (broadcast; PS is a group extension).
PDU2_THRESHOLD = 240


@dataclass(frozen=True, slots=True)
class J1939Id:
    """A decomposed J1939 identifier.

    Attributes
    ----------
    priority : int
        0 (highest) .. 7.
    pgn : int
        Parameter group number, 18 bits (EDP, DP, PF and, for PDU2, PS).
    source_address : int
        Sender's address, 0..255.
    destination_address : int | None
        PDU1 destination address, ``None`` for PDU2 (broadcast) groups.
    """

    priority: int
    pgn: int
    source_address: int
    destination_address: int | None = None


def split_id(arbitration_id: int) -> J1939Id:
    """Split a 29-bit identifier into priority, PGN and addresses.

    Parameters
    ----------
    arbitration_id : int
        The 29-bit CAN identifier (bits above 28 are ignored).

    Returns
    -------
    J1939Id
        The decomposed identifier.
    """
    arbitration_id &= MAX_EXTENDED_ID
    priority = arbitration_id >> 26
    pdu_format = (arbitration_id >> 16) & 0xFF
    pdu_specific = (arbitration_id >> 8) & 0xFF
    data_pages = (arbitration_id >> 24) & 0x3
    source_address = arbitration_id & 0xFF
    if pdu_format >= PDU2_THRESHOLD:
        pgn = (data_pages << 16) | (pdu_format << 8) | pdu_specific
        return J1939Id(priority, pgn, source_address)
    pgn = (data_pages << 16) | (pdu_format << 8)
    return J1939Id(priority, pgn, source_address, destination_address=pdu_specific)


def make_id(priority: int, pgn: int, source_address: int, destination_address: int = 0xFF) -> int:
    """Build a 29-bit identifier.

    Parameters
    ----------
    priority : int
        0..7.
    pgn : int
        18-bit parameter group number.
    source_address : int
        0..255.
    destination_address : int
        Used only for PDU1 groups (PDU format < 240); 0xFF is the global address.

    Returns
    -------
    int
        The arbitration ID.

    Raises
    ------
    ValueError
        If a field is out of range.
    """
    if not 0 <= priority <= 7:
        raise ValueError(f"J1939 priority {priority} outside 0..7")
    if not 0 <= pgn <= 0x3FFFF:
        raise ValueError(f"J1939 PGN {pgn:#x} outside 0..0x3FFFF")
    if not 0 <= source_address <= 0xFF:
        raise ValueError(f"J1939 source address {source_address} outside 0..255")
    if ((pgn >> 8) & 0xFF) < PDU2_THRESHOLD:
        if not 0 <= destination_address <= 0xFF:
            raise ValueError(f"J1939 destination address {destination_address} outside 0..255")
        pgn = (pgn & 0x3FF00) | destination_address
    return (priority << 26) | (pgn << 8) | source_address
