"""Machine protocols: DBC files, the cantools + E2E Profile 1 codec, bus load.

One ``<plant>.dbc`` per machine in this folder is the single source of truth
for frame layouts; :func:`load_protocol` loads and validates it. The install
generates a compiled codec from the same DBC files (:mod:`.cgen`,
:mod:`.compiled`), which senders and receivers use on the hot path.

>>> from can_bridge.protocol import load_protocol
>>> proto = load_protocol("stick_cylinder")
>>> arb_id, data = proto.sender("ValveCommand").encode(
...     {"Mode": "ACTIVE", "CycleEcho": 7, "SpoolCommand": 1.25})
>>> proto.receiver("ValveCommand").check(arb_id, data).signals["SpoolCommand"]
1.25
"""

from can_bridge.protocol.busload import BusLoad, MessageLoad, bus_load, frame_bits_worst_case
from can_bridge.protocol.codec import (
    DEFAULT_PROTOCOL,
    FrameMatch,
    MessageSpec,
    Protocol,
    Receiver,
    ReceiverSet,
    RxResult,
    RxStatus,
    Sender,
    available_protocols,
    load_protocol,
    validate_dbc,
)

__all__ = [
    "DEFAULT_PROTOCOL",
    "BusLoad",
    "FrameMatch",
    "MessageLoad",
    "MessageSpec",
    "Protocol",
    "Receiver",
    "ReceiverSet",
    "RxResult",
    "RxStatus",
    "Sender",
    "available_protocols",
    "bus_load",
    "frame_bits_worst_case",
    "load_protocol",
    "validate_dbc",
]
