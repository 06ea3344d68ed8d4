"""python-can glue for the codec: ``(arbitration_id, data)`` <-> :class:`can.Message`.

The codec itself (:mod:`can_bridge.protocol.codec`) never touches python-can;
this is the one place that knows both.
"""

from __future__ import annotations

from collections.abc import Callable

import can

from can_bridge.protocol.j1939 import MAX_EXTENDED_ID

#: A sensor message's ``SensorStatus`` with every validity flag set (bits 0 and 1: each
#: sensor message carries two measured signals, one flag each). Sensor ECU and controller
#: both use this one definition.
SENSORS_VALID = 0b0011

#: The sensor messages' ``Cycle`` (and the commands' ``CycleEcho``) count modulo this.
CYCLE_MODULUS = 256


class CycleUnwrap:
    """The sensors' ``Cycle`` (mod :data:`CYCLE_MODULUS`) unwrapped into a tick count.

    The one place a node turns the cycle counter it hears back into time: the
    controller's tick, the plant time the rogue node and the fault windows read.

    Parameters
    ----------
    first_tick : int or None
        The tick of the first cycle seen: this value, or (None) the cycle's own value.
    repeat_is_wrap : bool
        Whether a cycle equal to the last one is a whole turn of the counter later
        (a node that acts once per cycle), or the same cycle again (a listener that
        hears every sensor message of it).

    Attributes
    ----------
    tick : int or None
        The tick of the newest cycle seen (None before the first).
    last : int or None
        The newest cycle value seen.
    """

    __slots__ = ("first_tick", "last", "repeat_is_wrap", "tick")

    def __init__(self, first_tick: int | None = None, *, repeat_is_wrap: bool = False) -> None:
        self.first_tick = first_tick
        self.repeat_is_wrap = repeat_is_wrap
        self.tick: int | None = None
        self.last: int | None = None

    def update(self, cycle: int) -> int:
        """Take the cycle value ``cycle``; returns by how many ticks it moved time on
        (0 for the same cycle again, or for the first one)."""
        last = self.last
        self.last = cycle
        if last is None or self.tick is None:
            self.tick = cycle if self.first_tick is None else self.first_tick
            return 0
        step = (cycle - last) % CYCLE_MODULUS
        if step == 0 and self.repeat_is_wrap:
            step = CYCLE_MODULUS
        self.tick += step
        return step


#: Data bytes a classic CAN frame carries at most.
CLASSIC_MAX_DLC = 8
#: Data bytes a CAN FD frame carries at most.
FD_MAX_DLC = 64
#: The lengths a CAN FD frame can have (DLC codes 0..15).
FD_LENGTHS = frozenset((*range(CLASSIC_MAX_DLC + 1), 12, 16, 20, 24, 32, 48, 64))


class Frame:
    """A 29-bit data frame as a node sends it, for a bus of ours that carries it as it is.

    It has the attributes of a :class:`can.Message` that a receiving node, a fault wrapper
    or a trace reads (``arbitration_id``, ``data``, ``is_extended_id``, ``is_fd`` …), and
    not python-can's construction with its checks. Only buses of ours make these: from a
    node's encoder (``send_frame(arbitration_id, data)``, see :func:`frame_sender`; every
    other bus gets a :class:`can.Message` from :func:`to_can_message`), or from a received
    frame already checked to be a 29-bit data frame of a length :func:`to_can_message`
    takes (:mod:`can_bridge.rawudp`). :func:`from_can_message` takes it back without the
    checks.
    """

    __slots__ = ("arbitration_id", "bitrate_switch", "data", "is_fd", "timestamp")

    is_extended_id = True
    is_remote_frame = False
    is_error_frame = False
    error_state_indicator = False
    is_rx = True
    channel = None

    def __init__(self, arbitration_id: int, data: bytes, timestamp: float = 0.0) -> None:
        self.arbitration_id = arbitration_id
        self.data = data
        self.is_fd = self.bitrate_switch = len(data) > CLASSIC_MAX_DLC
        self.timestamp = timestamp

    @property
    def dlc(self) -> int:
        """The data length in bytes (python-can's ``dlc``, CAN FD included)."""
        return len(self.data)

    def __repr__(self) -> str:
        return f"Frame({self.arbitration_id:#010x}, {self.data.hex()})"


def frame_sender(bus: can.BusABC) -> Callable[[int, bytes], None]:
    """How a node puts ``(arbitration_id, data)`` on ``bus``: the bus's own
    ``send_frame`` where it has one (a bus of ours that takes a :class:`Frame`), else
    ``bus.send`` of :func:`to_can_message`'s message."""
    send_frame = getattr(bus, "send_frame", None)
    if send_frame is not None:
        return send_frame  # type: ignore[no-any-return]
    send = bus.send

    def send_message(arbitration_id: int, data: bytes) -> None:
        send(to_can_message(arbitration_id, data))

    return send_message


def to_can_message(arbitration_id: int, data: bytes, timestamp: float = 0.0) -> can.Message:
    """A 29-bit data frame for ``(arbitration_id, data)`` as returned by ``Sender.encode``.

    A payload of more than 8 bytes (a CAN FD message of the DBC) goes as a CAN FD frame with
    bit-rate switch; 8 bytes or fewer as a classic frame, which a CAN FD bus carries as well.
    The DBC check (:mod:`can_bridge.protocol.codec`) makes every FD message longer than 8
    bytes, so the frame format follows from the DBC's DLC alone.

    Parameters
    ----------
    arbitration_id : int
        29-bit identifier.
    data : bytes
        Payload: 0..8 bytes (classic), or 12, 16, 20, 24, 32, 48 or 64 (CAN FD).
    timestamp : float
        Seconds, as python-can uses it.
    """
    fd = len(data) > CLASSIC_MAX_DLC
    return can.Message(
        arbitration_id=arbitration_id,
        data=data,
        is_extended_id=True,
        is_fd=fd,
        bitrate_switch=fd,
        timestamp=timestamp,
        check=True,
    )


def from_can_message(message: can.Message) -> tuple[int, bytes] | None:
    """``(arbitration_id, data)`` of a received frame, or ``None`` if it cannot be ours.

    Standard-ID, remote and error frames return ``None``, and so do frames no bus can
    carry but a python-can ``Message`` built without checks can (an identifier outside
    0..0x1FFFFFFF, a classic frame of more than 8 data bytes, an FD frame of a length no
    DLC code gives or of more than 64 bytes), and CAN FD frames of 8 bytes or fewer (the
    protocols send those as classic frames, see :func:`to_can_message`); the caller counts
    them.
    """
    if type(message) is Frame:  # built from a node's encoder (see Frame)
        return message.arbitration_id, message.data
    n = len(message.data)
    if (
        not message.is_extended_id
        or message.is_remote_frame
        or message.is_error_frame
        or not 0 <= message.arbitration_id <= MAX_EXTENDED_ID
        or (message.is_fd and (n <= CLASSIC_MAX_DLC or n not in FD_LENGTHS))
        or (not message.is_fd and n > CLASSIC_MAX_DLC)
    ):
        return None
    return message.arbitration_id, bytes(message.data)
