"""python-can glue for the codec: ``(arbitration_id, data)`` <-> :class:`can.Message`.

The codec itself (:mod:`can_bridge.protocol.codec`) never touches python-can;
this is the one place that knows both.
"""

from __future__ import annotations

import can

from can_bridge.protocol.j1939 import MAX_EXTENDED_ID

#: A sensor message's ``SensorStatus`` with every validity flag set (bits 0 and 1: each
#: sensor message carries two measured signals, one flag each). Sensor ECU and controller
#: both use this one definition.
SENSORS_VALID = 0b0011

#: Data bytes a classic CAN frame carries at most.
CLASSIC_MAX_DLC = 8


def to_can_message(arbitration_id: int, data: bytes, timestamp: float = 0.0) -> can.Message:
    """A 29-bit data frame for ``(arbitration_id, data)`` as returned by ``Sender.encode``.

    Parameters
    ----------
    arbitration_id : int
        29-bit identifier.
    data : bytes
        Payload, 0..8 bytes.
    timestamp : float
        Seconds, as python-can uses it.
    """
    return can.Message(
        arbitration_id=arbitration_id,
        data=data,
        is_extended_id=True,
        timestamp=timestamp,
        check=True,
    )


def from_can_message(message: can.Message) -> tuple[int, bytes] | None:
    """``(arbitration_id, data)`` of a received frame, or ``None`` if it cannot be ours.

    Standard-ID, remote, error and CAN FD frames return ``None`` (the protocol
    uses classic 29-bit data frames only), and so do frames no classic bus can
    carry but a python-can ``Message`` built without checks can (an identifier
    outside 0..0x1FFFFFFF, more than 8 data bytes); the caller counts them.
    """
    if (
        not message.is_extended_id
        or message.is_remote_frame
        or message.is_error_frame
        or message.is_fd
        or not 0 <= message.arbitration_id <= MAX_EXTENDED_ID
        or len(message.data) > CLASSIC_MAX_DLC
    ):
        return None
    return message.arbitration_id, bytes(message.data)
