"""Machine protocol codec: a DBC file, cantools, and AUTOSAR E2E Profiles 1 and 4.

The DBC is the single source of truth for identifiers, signals, scaling, ranges,
cycle times and E2E data IDs. This module loads and validates it, and turns
physical signal values into ``(arbitration_id, data)`` pairs and back. It knows
nothing of buses (see :mod:`can_bridge.protocol.frames` for python-can).

E2E protection is, by default, AUTOSAR E2E Profile 1 as implemented by the ``autosar-e2e``
package (:mod:`e2e.p01`): CRC-8 SAE J1850 (polynomial 0x1D) in byte 0, a 4-bit
alive counter 0..14 in the low nibble of byte 1, and the message's 16-bit data ID
folded into the CRC (``E2E_P01_DATAID_BOTH``: low byte, then high byte). The
counter sequence is checked the way Profile 1's ``E2E_P01Check`` does it (see
:class:`Receiver`).

Every message must carry, in the DBC:

- ``CRC`` (start bit 0, 8 bits) and ``Counter`` (start bit 8, 4 bits), Intel
  byte order, unsigned: where Profile 1 puts them (Profile 4: its header, below);
- ``E2EDataID`` (message attribute, 0..65535, distinct per message);
- ``GenMsgCycleTime`` (ms, the standard attribute tools read) and
  ``HilcanCycleTimeUs`` (exact period in µs, the one hilcan schedules and
  computes bus load with);
- a 29-bit identifier whose source address equals the sender node's
  ``NmStationAddress``.

The bus bitrate is the database attribute ``Baudrate`` (cantools exposes it as
``Database.buses[0].baudrate``). A CAN FD protocol declares its messages
``VFrameFormat = ExtendedCAN_FD`` (cantools' ``Message.is_fd``), each with more than 8
data bytes (a DLC code's length: 12, 16, 20, 24, 32, 48 or 64; a message of 8 bytes or
fewer travels as a classic frame, which an FD bus carries too), and the data-phase
bitrate as the database attribute ``BaudRateCANFD`` (``Baudrate`` is then the nominal,
arbitration-phase one). Profile 1 would protect FD frames too, over all their bytes, but
its CRC-8 does not cover the length, and over a codeword longer than 255 bits it no longer
detects every 2-bit error: the shipped FD plant has Profile 4 (below; its README says why).

A message may name another profile in the message attribute ``E2EProfile``: 4 is
AUTOSAR E2E Profile 4 (:mod:`e2e.p04`), a 12-byte big-endian header at byte 0 —
``Length`` (16 bits, ``7|16@0+``), ``Counter`` (16, ``23|16@0+``), ``DataID`` (32,
``39|32@0+``, the 16-bit data ID zero-extended) and ``CRC`` (CRC-32P4, ``71|32@0+``) —
whose CRC covers the frame's length. The CAN FD plant uses it (its README says why).

cantools is the reference codec. On the hot path, a message whose layout was
compiled at install time (:mod:`can_bridge.protocol.compiled`) is encoded and
checked by generated C in one call per frame; whenever that code is not certain
to agree (a value out of range, a frame failing a check), the cantools path
answers, so results, errors and their messages are the reference's.
"""

from __future__ import annotations

import collections
import enum
import math
import os
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any, NamedTuple

import cantools
import e2e.p01
import e2e.p04
from cantools.database.can import Database, Message
from cantools.database.errors import DecodeError, EncodeError

from can_bridge.machines import machines, protocol_file
from can_bridge.protocol import compiled as _compiled
from can_bridge.protocol.compiled import CompiledCodec
from can_bridge.protocol.j1939 import MAX_EXTENDED_ID, split_id
from hilcan.errors import ConfigError, ProtocolError

#: The plant whose protocol is used when none is named.
DEFAULT_PROTOCOL = "stick_cylinder"

#: Signal carrying the E2E Profile 1 CRC (byte 0).
CRC_SIGNAL = "CRC"
#: Signal carrying the E2E Profile 1 alive counter (low nibble of byte 1).
COUNTER_SIGNAL = "Counter"
#: Message attribute with the 16-bit E2E data ID.
E2E_DATA_ID_ATTRIBUTE = "E2EDataID"
#: Message attribute with the exact cycle time in microseconds.
CYCLE_TIME_US_ATTRIBUTE = "HilcanCycleTimeUs"
#: Node attribute with the node's J1939 source address (Vector J1939 convention).
NODE_ADDRESS_ATTRIBUTE = "NmStationAddress"

#: Profile 1 counts 0..14 and wraps; 15 is not a valid counter value.
P01_COUNTER_MODULUS = 15
#: Largest value Profile 1's MaxDeltaCounter may take.
P01_MAX_DELTA_COUNTER = 14
#: Data ID inclusion mode: both bytes of the 16-bit data ID enter the CRC.
P01_DATA_ID_MODE = e2e.p01.E2E_P01_DATAID_BOTH

#: Message attribute naming the message's E2E profile (1 when absent).
E2E_PROFILE_ATTRIBUTE = "E2EProfile"
#: Profile 4's header fields besides CRC and Counter (written by the E2E layer).
LENGTH_SIGNAL = "Length"
DATA_ID_SIGNAL = "DataID"


def _p01_protect(frame: bytearray, data_id: int, length: int) -> None:
    e2e.p01.e2e_p01_protect(
        frame, data_id, data_id_mode=P01_DATA_ID_MODE, length=length, increment_counter=False
    )


def _p01_check(frame: bytes, data_id: int, length: int) -> bool:
    return e2e.p01.e2e_p01_check(
        bytearray(frame), data_id, data_id_mode=P01_DATA_ID_MODE, length=length
    )


def _p04_protect(frame: bytearray, data_id: int, length: int) -> None:
    e2e.p04.e2e_p04_protect(frame, data_id, length=length, increment_counter=False)


def _p04_check(frame: bytes, data_id: int, length: int) -> bool:
    return e2e.p04.e2e_p04_check(frame, data_id, length=length)


@dataclass(frozen=True, slots=True)
class E2EProfile:
    """One AUTOSAR E2E profile as the codec uses it.

    Attributes
    ----------
    number : int
        AUTOSAR profile number (1 or 4).
    layout : Mapping[str, tuple[int, int, str]]
        Header signal -> (DBC start bit, length in bits, byte order): where the
        profile puts its fields, which the DBC must declare exactly so.
    counter_modulus : int
        The alive counter counts ``0 .. counter_modulus - 1`` and wraps.
    widens : bool
        Profile 1's rule: every check widens the allowed counter gap by one.
        Profile 4's ``MaxDeltaCounter`` is fixed instead.
    protect : Callable[[bytearray, int, int], None]
        Writes the header fields the profile computes (CRC; Profile 4 also Length
        and DataID) into a frame, in place: ``protect(frame, data_id, length)``.
    check : Callable[[bytes, int, int], bool]
        ``True`` when the frame's CRC (and Profile 4's Length and DataID) verify.
    """

    number: int
    layout: Mapping[str, tuple[int, int, str]]
    counter_modulus: int
    widens: bool
    protect: Callable[[bytearray, int, int], None] = field(repr=False)
    check: Callable[[bytes, int, int], bool] = field(repr=False)

    @property
    def reserved(self) -> frozenset[str]:
        """The signals the E2E layer writes (a caller never supplies them)."""
        return frozenset(self.layout)


#: Profile 1: CRC-8 SAE J1850 in byte 0, 4-bit counter 0..14 in byte 1's low nibble.
PROFILE_1 = E2EProfile(
    1,
    MappingProxyType(
        {CRC_SIGNAL: (0, 8, "little_endian"), COUNTER_SIGNAL: (8, 4, "little_endian")}
    ),
    P01_COUNTER_MODULUS,
    True,
    _p01_protect,
    _p01_check,
)
#: Profile 4: a 12-byte big-endian header, Length (16 bits), Counter (16), DataID (32),
#: CRC-32P4 (32); the CRC covers the Length field, so a frame of another length fails.
PROFILE_4 = E2EProfile(
    4,
    MappingProxyType(
        {
            LENGTH_SIGNAL: (7, 16, "big_endian"),
            COUNTER_SIGNAL: (23, 16, "big_endian"),
            DATA_ID_SIGNAL: (39, 32, "big_endian"),
            CRC_SIGNAL: (71, 32, "big_endian"),
        }
    ),
    1 << 16,
    False,
    _p04_protect,
    _p04_check,
)
#: The profiles a DBC can name in ``E2EProfile``.
E2E_PROFILES: Mapping[int, E2EProfile] = MappingProxyType({1: PROFILE_1, 4: PROFILE_4})
#: Database attribute with the CAN FD data-phase bitrate (bit/s).
FD_BITRATE_ATTRIBUTE = "BaudRateCANFD"
#: Data lengths a CAN FD frame can have beyond the classic 8 (DLC codes 9..15).
FD_LENGTHS = (12, 16, 20, 24, 32, 48, 64)
_PLANT_NAME = re.compile(r"^[a-z][a-z0-9_]*$")

SignalValue = int | float | str
"""A physical signal value (float or int), or a value-table name such as ``"ACTIVE"``."""


#: Identifiers whose lookup a protocol (or a receiver set) keeps, at most.
_MATCH_CACHE = 1024


class RxStatus(enum.StrEnum):
    """Outcome of checking one received frame."""

    OK = "ok"
    #: No message of this protocol (or of this receiver) has the frame's PGN.
    UNKNOWN_ID = "unknown_id"
    #: Right PGN, but the source address is not the DBC sender's.
    WRONG_SOURCE = "wrong_source"
    #: Fewer data bytes than the DBC's DLC.
    SHORT_DLC = "short_dlc"
    #: cantools could not decode it strictly (e.g. more bytes than the DBC's DLC).
    DECODE_ERROR = "decode_error"
    #: E2E Profile 1 check failed: CRC mismatch (corruption, a wrong data ID) or counter 15.
    WRONG_CRC = "wrong_crc"
    #: Same alive counter as the last accepted frame.
    REPEATED = "repeated"
    #: Counter jumped further than allowed; the receiver re-syncs on it.
    WRONG_SEQUENCE = "wrong_sequence"
    #: E2E valid, but a signal lies outside its DBC range.
    INVALID_VALUE = "invalid_value"
    #: Authenticated profile only (:mod:`can_bridge.protocol.secoc`): the MAC verifies for no
    #: fresh freshness value (forged, replayed, from a node without the key), or the frame
    #: is not authenticated at all.
    AUTH_FAILED = "auth_failed"


#: A rejected frame's signals: none (shared, read-only).
_NO_SIGNALS: Mapping[str, Any] = MappingProxyType({})

#: ``RxStatus.OK`` as a module constant: an enum member looked up on its class costs
#: about as much as the rest of an accepted frame's bookkeeping.
_OK = RxStatus.OK
_new_result = tuple.__new__


class RxResult(NamedTuple):
    """What a receiver made of one frame (immutable; a named tuple, built for every frame
    received: about a fifth of a frozen dataclass's construction time).

    Attributes
    ----------
    status : RxStatus
        ``OK`` or why the frame was rejected.
    message : str | None
        DBC message name, ``None`` when the PGN is unknown.
    signals : Mapping[str, int | float | str]
        Decoded physical values (CRC and Counter included) when ``status`` is OK,
        empty otherwise, so that a rejected frame's content cannot be used.
    counter : int | None
        The frame's alive counter, when it could be decoded.
    lost : int
        Frames missing before this one according to the counter (Profile 1's
        ``OKSOMELOST``); 0 for the first frame and for stateless decoding.
    detail : str
        One human-readable line on a rejection; empty when OK.
    """

    status: RxStatus
    message: str | None
    signals: Mapping[str, SignalValue] = _NO_SIGNALS
    counter: int | None = None
    lost: int = 0
    detail: str = ""

    @property
    def ok(self) -> bool:
        """``True`` when the frame was accepted."""
        return self.status is _OK


@dataclass(frozen=True, slots=True)
class MessageSpec:
    """One DBC message, with the facts hilcan needs already extracted.

    Attributes
    ----------
    name : str
        DBC message name.
    arbitration_id : int
        29-bit identifier the sender uses.
    priority, pgn, source_address : int
        The identifier's J1939 fields.
    dlc : int
        Data length in bytes.
    cycle_time_us : int
        Exact period in µs (``HilcanCycleTimeUs``).
    cycle_time_ms : int
        ``GenMsgCycleTime`` in ms (rounded; for other tools).
    data_id : int
        16-bit E2E data ID (Profile 4 carries it zero-extended to 32 bits).
    sender : str
        Sending node.
    receivers : tuple[str, ...]
        Nodes receiving any of its signals.
    payload_signals : tuple[str, ...]
        Signals a caller supplies to :meth:`Sender.encode` (all but the E2E header's).
    db_message : cantools.database.can.Message
        The cantools message, the reference codec.
    codec : CompiledCodec | None
        The compiled codec of this layout, ``None`` when the message has none (or
        the protocol was loaded with ``compiled=False``): then every frame goes
        through ``db_message``.
    e2e : E2EProfile
        The message's E2E profile (``E2EProfile`` attribute; Profile 1 by default).
    """

    name: str
    arbitration_id: int
    priority: int
    pgn: int
    source_address: int
    dlc: int
    cycle_time_us: int
    cycle_time_ms: int
    data_id: int
    sender: str
    receivers: tuple[str, ...]
    payload_signals: tuple[str, ...]
    db_message: Message = field(repr=False, compare=False)
    codec: CompiledCodec | None = field(default=None, repr=False, compare=False)
    e2e: E2EProfile = PROFILE_1
    #: signal_range()'s answers (the nodes ask once per signal and cycle)
    _ranges: dict[str, tuple[float, float, str]] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )

    def choices(self, signal: str) -> dict[int, str]:
        """Value table of ``signal`` (``{}`` if it has none)."""
        sig = self.db_message.get_signal_by_name(signal)
        return {int(k): str(v) for k, v in (sig.choices or {}).items()}

    def signal_range(self, signal: str) -> tuple[float, float, str]:
        """``(minimum, maximum, unit)`` of ``signal`` in physical units."""
        known = self._ranges.get(signal)
        if known is None:
            sig = self.db_message.get_signal_by_name(signal)
            known = self._ranges[signal] = (float(sig.minimum), float(sig.maximum), sig.unit or "")
        return known


@dataclass(frozen=True, slots=True)
class FrameMatch:
    """Result of looking a frame's identifier up by PGN.

    Attributes
    ----------
    spec : MessageSpec | None
        The message with that PGN, ``None`` if the protocol has none.
    priority, pgn, source_address : int
        The identifier's J1939 fields.
    """

    spec: MessageSpec | None
    priority: int
    pgn: int
    source_address: int

    @property
    def known(self) -> bool:
        """``True`` if the PGN belongs to this protocol."""
        return self.spec is not None

    @property
    def source_ok(self) -> bool:
        """``True`` if known and sent from the DBC sender's source address."""
        return self.spec is not None and self.spec.source_address == self.source_address


class Protocol:
    """A validated machine protocol: message specs, lookup, senders and receivers.

    Build one with :func:`load_protocol`. Frames are identified by PGN (the
    J1939 parameter group), not by the full identifier: priority is ignored, as
    J1939 receivers do, and a source address other than the DBC sender's is
    reported as :attr:`RxStatus.WRONG_SOURCE` rather than as unknown.
    """

    def __init__(self, database: Database, path: Path, messages: Iterable[MessageSpec]) -> None:
        self.database = database
        self.path = path
        self.name = path.stem
        self.messages: tuple[MessageSpec, ...] = tuple(messages)
        self._by_name = {m.name: m for m in self.messages}
        self._by_pgn = {m.pgn: m for m in self.messages}
        bus = database.buses[0]
        #: Nominal (arbitration-phase) bitrate, bit/s.
        self.bitrate: int = int(bus.baudrate)
        #: Whether any message uses the compiled codec.
        self.compiled: bool = any(m.codec is not None for m in self.messages)
        #: CAN FD data-phase bitrate, bit/s; ``None`` for a classic protocol.
        self.data_bitrate: int | None = _fd_bitrate(database)
        # lookup()'s answers by identifier (a frame is looked up several times on its way)
        self._matches: dict[int, FrameMatch] = {}

    def __repr__(self) -> str:
        return f"Protocol({self.name!r}, {len(self.messages)} messages, {self.bitrate} bit/s)"

    def message(self, name: str) -> MessageSpec:
        """The spec of message ``name``.

        Raises
        ------
        ProtocolError
            If the protocol has no such message.
        """
        try:
            return self._by_name[name]
        except KeyError:
            known = ", ".join(self._by_name)
            raise ProtocolError(
                f"protocol {self.name!r} has no message {name!r} (it has {known})"
            ) from None

    def lookup(self, arbitration_id: int) -> FrameMatch:
        """Find the message for a 29-bit identifier by its PGN (SA and priority masked off)."""
        match = self._matches.get(arbitration_id)
        if match is not None:
            return match
        ident = split_id(arbitration_id)
        spec = self._by_pgn.get(ident.pgn) if 0 <= arbitration_id <= MAX_EXTENDED_ID else None
        match = FrameMatch(spec, ident.priority, ident.pgn, ident.source_address)
        if spec is not None and len(self._matches) < _MATCH_CACHE:  # a flood of unknown
            self._matches[arbitration_id] = match  # identifiers is not kept
        return match

    def sender(self, name: str) -> Sender:
        """A :class:`Sender` for message ``name``."""
        return Sender(self.message(name))

    def receiver(self, name: str, *, max_delta_counter_init: int = 1) -> Receiver:
        """A :class:`Receiver` for message ``name`` (see there for the counter rule)."""
        return Receiver(self.message(name), max_delta_counter_init=max_delta_counter_init)

    def receivers(
        self, names: Iterable[str] | None = None, *, max_delta_counter_init: int = 1
    ) -> ReceiverSet:
        """A :class:`ReceiverSet` for ``names`` (default: every message)."""
        chosen = [m.name for m in self.messages] if names is None else list(names)
        return ReceiverSet(
            self,
            [self.receiver(n, max_delta_counter_init=max_delta_counter_init) for n in chosen],
        )

    def decode(self, arbitration_id: int, data: bytes | bytearray | memoryview) -> RxResult:
        """Decode one frame without counter state (for traces).

        Checks the PGN, source address, length, Profile 1 CRC and ranges, not
        the counter sequence. Never raises.
        """
        match = self.lookup(arbitration_id) if isinstance(arbitration_id, int) else None
        if match is None or match.spec is None:
            return _unknown(arbitration_id)
        if not match.source_ok:
            return _wrong_source(match)
        spec = match.spec
        if spec.codec is not None:
            decoded = spec.codec.check(arbitration_id, data)
            if decoded is not None and decoded[2]:
                return RxResult(_OK, spec.name, MappingProxyType(decoded[0]), decoded[1])
        status, signals, detail = _inspect(spec, data)
        counter = _counter_of(signals)
        if status is not RxStatus.OK:
            return RxResult(status, spec.name, counter=counter, detail=detail)
        status, detail = _check_ranges(spec, signals)
        if status is not RxStatus.OK:
            return RxResult(status, spec.name, counter=counter, detail=detail)
        return RxResult(RxStatus.OK, spec.name, MappingProxyType(signals), counter=counter)


class Sender:
    """Encodes one message, keeping its E2E alive counter.

    Parameters
    ----------
    spec : MessageSpec
        The message to send.
    counter : int
        Alive counter of the first frame: 0..14 (Profile 1), 0..65535 (Profile 4).
    """

    def __init__(self, spec: MessageSpec, counter: int = 0) -> None:
        modulus = spec.e2e.counter_modulus
        if not 0 <= counter < modulus:
            raise ProtocolError(
                f"Profile {spec.e2e.number} counter {counter} outside 0..{modulus - 1}"
            )
        self.spec = spec
        self._counter = counter

    @property
    def counter(self) -> int:
        """Alive counter the next frame will carry."""
        return self._counter

    def encode(self, signals: Mapping[str, SignalValue]) -> tuple[int, bytes]:
        """Encode one frame and advance the alive counter (wrapping at the profile's modulus).

        Parameters
        ----------
        signals : Mapping[str, int | float | str]
            Physical value (in the DBC unit) of every signal except the E2E
            header's; value-table names are accepted for enumerated signals.

        Returns
        -------
        tuple[int, bytes]
            ``(arbitration_id, data)``; ``data`` has the DBC's DLC.

        Raises
        ------
        ProtocolError
            On a missing, unknown or reserved signal name, or a value outside
            its DBC range or non-finite (the message names signal and range).
        """
        codec = self.spec.codec
        if codec is not None:
            data = codec.encode(signals, self._counter)
            if data is not None:
                self._counter = (self._counter + 1) % self.spec.e2e.counter_modulus
                return self.spec.arbitration_id, data
        return self._encode_reference(signals)

    def _encode_reference(self, signals: Mapping[str, SignalValue]) -> tuple[int, bytes]:
        """:meth:`encode` through cantools and autosar-e2e (what the compiled code matches)."""
        spec = self.spec
        given = set(signals)
        profile = spec.e2e
        reserved = given & profile.reserved
        missing = set(spec.payload_signals) - given
        unknown = given - set(spec.payload_signals) - reserved
        problems: list[str] = []
        if reserved:
            problems.append(f"{', '.join(sorted(reserved))} set by the E2E layer, not the caller")
        if missing:
            problems.append(f"missing {', '.join(sorted(missing))}")
        if unknown:
            problems.append(f"unknown {', '.join(sorted(unknown))}")
        for name in spec.payload_signals:
            if name in signals:
                problem = _value_problem(spec, name, signals[name])
                if problem:
                    problems.append(problem)
        if problems:
            raise ProtocolError(f"cannot encode {spec.name}: {'; '.join(problems)}")
        values: dict[str, SignalValue] = dict(signals)
        values.update(dict.fromkeys(profile.reserved, 0))
        values[COUNTER_SIGNAL] = self._counter
        try:
            payload = bytearray(spec.db_message.encode(values, strict=True))
        except (EncodeError, ValueError, KeyError) as exc:
            raise ProtocolError(f"cannot encode {spec.name}: {exc}") from exc
        profile.protect(payload, spec.data_id, spec.dlc)
        self._counter = (self._counter + 1) % profile.counter_modulus
        return spec.arbitration_id, bytes(payload)


class Receiver:
    """Checks frames of one message: source, length, E2E CRC and counter.

    The counter rule is Profile 1's ``E2E_P01Check``: every check of a frame of
    this message first widens the allowed counter gap ``MaxDeltaCounter`` by one
    (up to 14); a frame with gap 0 is ``REPEATED``; a gap up to the allowance is
    accepted (``OK``; ``lost`` = gap - 1) and resets the allowance to
    ``max_delta_counter_init``; a larger gap is ``WRONG_SEQUENCE`` and the
    receiver re-syncs on that frame's counter, so the next consecutive frame is
    accepted again. Hence, as the AUTOSAR specification puts it, with
    ``max_delta_counter_init = 1`` a receiver that got counter 1 accepts 2 and 3
    next, but not 4 (one lost frame is tolerated); a frame rejected for its CRC
    or length widens the allowance for the next one, so one corrupted frame
    does not also fail the frame after it. ``max_delta_counter_init = 0`` accepts
    only consecutive counters.

    A Profile 4 message follows ``E2E_P04Check`` instead: its allowance is fixed
    at ``MaxDeltaCounter = max_delta_counter_init + 1`` (so the default tolerates
    one lost frame, as Profile 1's does), counted modulo 65536, and rejected
    frames do not widen it.

    The first frame (Profile 1's ``INITIAL``) is accepted and sets the reference.
    Frames with a foreign source address or PGN do not touch the state. This
    class never raises on a frame.

    Parameters
    ----------
    spec : MessageSpec
        The message to receive.
    max_delta_counter_init : int
        Profile 1's ``MaxDeltaCounterInit``, 0..14 (Profile 4: one less than its
        ``MaxDeltaCounter``).

    Attributes
    ----------
    accepted : int
        Frames accepted.
    lost : int
        Frames inferred missing from counter gaps of accepted frames.
    drops : collections.Counter[RxStatus]
        Rejected frames by reason.
    """

    def __init__(self, spec: MessageSpec, *, max_delta_counter_init: int = 1) -> None:
        if not 0 <= max_delta_counter_init <= P01_MAX_DELTA_COUNTER:
            raise ProtocolError(
                f"max_delta_counter_init {max_delta_counter_init} outside 0..14 (Profile 1)"
            )
        self.spec = spec
        self.max_delta_counter_init = max_delta_counter_init
        self.accepted = 0
        self.lost = 0
        self.drops: collections.Counter[RxStatus] = collections.Counter()
        self._last_counter: int | None = None
        #: The allowance after an accepted frame or a re-sync.
        self._delta_init = max_delta_counter_init + (0 if spec.e2e.widens else 1)
        self._max_delta = self._delta_init
        #: A subclass that verifies something between the CRC and the counter (a MAC).
        self._authenticates = type(self)._authenticate is not Receiver._authenticate

    def reset(self) -> None:
        """Forget the counter reference and the statistics."""
        self.accepted = 0
        self.lost = 0
        self.drops.clear()
        self._last_counter = None
        self._max_delta = self._delta_init

    def check(self, arbitration_id: int, data: bytes | bytearray | memoryview) -> RxResult:
        """Check one received frame; never raises.

        Parameters
        ----------
        arbitration_id : int
            29-bit identifier.
        data : bytes-like
            Frame payload.

        Returns
        -------
        RxResult
            ``OK`` with the decoded signals, or the reason for rejection.
        """
        result = self._check(arbitration_id, data)
        if result.status is _OK:
            self.accepted += 1
            if result.lost:
                self.lost += result.lost
        else:
            self.drops[result.status] += 1
        return result

    def _authenticate(self, data: bytes, signals: Mapping[str, SignalValue]) -> RxResult | None:
        """Between the CRC and the counter check: ``None`` lets the frame on.

        Plain E2E has nothing to add here; the authenticated profile's receiver
        (:class:`~can_bridge.protocol.secoc.SecuredReceiver`) verifies its MAC, so
        that a frame without a valid one never touches the counter state.
        """
        return None

    def _check(self, arbitration_id: int, data: bytes | bytearray | memoryview) -> RxResult:
        codec = self.spec.codec
        if codec is not None:
            decoded = codec.check(arbitration_id, data)
            if decoded is not None:
                if self._max_delta < P01_MAX_DELTA_COUNTER and self.spec.e2e.widens:
                    self._max_delta += 1
                signals, counter, in_range = decoded
                return self._sequence(data, signals, counter, in_range)
        return self._check_reference(arbitration_id, data)

    def _check_reference(
        self, arbitration_id: int, data: bytes | bytearray | memoryview
    ) -> RxResult:
        """:meth:`check` through cantools and autosar-e2e (what the compiled code matches)."""
        spec = self.spec
        if not isinstance(arbitration_id, int) or not 0 <= arbitration_id <= MAX_EXTENDED_ID:
            return _unknown(arbitration_id)
        ident = split_id(arbitration_id)
        if ident.pgn != spec.pgn:
            return RxResult(
                RxStatus.UNKNOWN_ID,
                None,
                detail=f"ID {arbitration_id:#010x} (PGN {ident.pgn:#06x}) is not {spec.name}",
            )
        if ident.source_address != spec.source_address:
            return _wrong_source(FrameMatch(spec, ident.priority, ident.pgn, ident.source_address))
        # E2E_P01Check: MaxDeltaCounter grows by one at every check of new data.
        if spec.e2e.widens:
            self._max_delta = min(self._max_delta + 1, P01_MAX_DELTA_COUNTER)
        status, signals, detail = _inspect(spec, data)
        counter = _counter_of(signals)
        if status is not RxStatus.OK:
            return RxResult(status, spec.name, counter=counter, detail=detail)
        assert counter is not None  # _inspect decoded the frame
        return self._sequence(data, signals, counter, None)

    def _sequence(
        self,
        data: bytes | bytearray | memoryview,
        signals: dict[str, SignalValue],
        counter: int,
        in_range: bool | None,
    ) -> RxResult:
        """After the stateless checks: authentication, the counter rule, the ranges
        (``in_range`` already known, or ``None`` to check them here)."""
        spec = self.spec
        if self._authenticates:
            rejected = self._authenticate(data if type(data) is bytes else bytes(data), signals)
            if rejected is not None:
                return rejected
        lost = 0
        if self._last_counter is not None:
            delta = (counter - self._last_counter) % spec.e2e.counter_modulus
            if delta == 0:
                return RxResult(
                    RxStatus.REPEATED, spec.name, counter=counter, detail=f"counter {counter} again"
                )
            if delta > self._max_delta:
                detail = (
                    f"counter {self._last_counter} -> {counter}: gap {delta} > "
                    f"{self._max_delta} allowed; re-synced"
                )
                self._last_counter = counter
                self._max_delta = self._delta_init
                return RxResult(RxStatus.WRONG_SEQUENCE, spec.name, counter=counter, detail=detail)
            lost = delta - 1
        self._last_counter = counter
        self._max_delta = self._delta_init
        if not in_range:
            status, detail = _check_ranges(spec, signals)
            if status is not _OK:
                return RxResult(status, spec.name, counter=counter, detail=detail)
        # (tuple.__new__: the result every accepted frame gets, without NamedTuple's __new__)
        return _new_result(RxResult, (_OK, spec.name, MappingProxyType(signals), counter, lost, ""))


class ReceiverSet:
    """Routes frames to the :class:`Receiver` of their PGN; never raises on a frame.

    Attributes
    ----------
    unknown : int
        Frames whose PGN has no receiver here.
    """

    def __init__(self, protocol: Protocol, receivers: Iterable[Receiver]) -> None:
        self.protocol = protocol
        self.by_name: dict[str, Receiver] = {}
        self._by_pgn: dict[int, Receiver] = {}
        self._by_id: dict[int, Receiver] = {}  # the receiver of each identifier seen
        for r in receivers:
            self.by_name[r.spec.name] = r
            self._by_pgn[r.spec.pgn] = r
        self.unknown = 0

    def __getitem__(self, name: str) -> Receiver:
        return self.by_name[name]

    def check(self, arbitration_id: int, data: bytes | bytearray | memoryview) -> RxResult:
        """Check one frame with the receiver of its PGN (``UNKNOWN_ID`` if none)."""
        receiver = None
        if isinstance(arbitration_id, int):
            receiver = self._by_id.get(arbitration_id)
        if receiver is None and isinstance(arbitration_id, int):
            if 0 <= arbitration_id <= MAX_EXTENDED_ID:
                receiver = self._by_pgn.get(split_id(arbitration_id).pgn)
            if receiver is not None and len(self._by_id) < _MATCH_CACHE:
                self._by_id[arbitration_id] = receiver
        if receiver is None:
            self.unknown += 1
            return _unknown(arbitration_id)
        return receiver.check(arbitration_id, data)

    @property
    def drops(self) -> collections.Counter[RxStatus]:
        """Rejections by reason over all receivers, unknown IDs included."""
        total: collections.Counter[RxStatus] = collections.Counter()
        for r in self.by_name.values():
            total.update(r.drops)
        if self.unknown:
            total[RxStatus.UNKNOWN_ID] += self.unknown
        return total


# --------------------------------------------------------------------------- receive helpers


def _unknown(arbitration_id: object) -> RxResult:
    shown = f"{arbitration_id:#010x}" if isinstance(arbitration_id, int) else repr(arbitration_id)
    return RxResult(RxStatus.UNKNOWN_ID, None, detail=f"ID {shown} is not in the protocol")


def _wrong_source(match: FrameMatch) -> RxResult:
    assert match.spec is not None
    return RxResult(
        RxStatus.WRONG_SOURCE,
        match.spec.name,
        detail=f"{match.spec.name} from SA {match.source_address:#04x}, "
        f"expected {match.spec.source_address:#04x}",
    )


def _counter_of(signals: Mapping[str, SignalValue]) -> int | None:
    value = signals.get(COUNTER_SIGNAL)
    return int(value) if isinstance(value, int | float) else None


def _inspect(
    spec: MessageSpec, data: bytes | bytearray | memoryview
) -> tuple[RxStatus, dict[str, SignalValue], str]:
    """Length, strict cantools decode and the E2E profile's check of one frame."""
    if not isinstance(data, bytes | bytearray | memoryview):
        return RxStatus.DECODE_ERROR, {}, f"data is {type(data).__name__}, not bytes"
    try:
        raw = bytes(data)
    except (TypeError, ValueError) as exc:
        return RxStatus.DECODE_ERROR, {}, f"data is not bytes-like: {exc}"
    if len(raw) < spec.dlc:
        return RxStatus.SHORT_DLC, {}, f"{len(raw)} data bytes, the DBC says {spec.dlc}"
    try:
        signals = spec.db_message.decode(
            raw, decode_choices=False, allow_truncated=False, allow_excess=False
        )
    except (DecodeError, ValueError) as exc:
        return RxStatus.DECODE_ERROR, {}, f"{len(raw)} bytes: {exc}"
    assert isinstance(signals, dict)
    if not spec.e2e.check(raw, spec.data_id, spec.dlc):
        counter = _counter_of(signals)
        if spec.e2e.number == 1 and counter is not None and counter >= P01_COUNTER_MODULUS:
            # Profile 1 counts 0..14; autosar-e2e's check refuses 15 whatever the CRC.
            return RxStatus.WRONG_CRC, signals, f"counter {counter} is invalid in Profile 1"
        if spec.e2e.number == 4 and signals.get(LENGTH_SIGNAL) != spec.dlc:
            length = signals.get(LENGTH_SIGNAL)
            return RxStatus.WRONG_CRC, signals, f"E2E Length {length}, the DBC says {spec.dlc}"
        if spec.e2e.number == 4 and signals.get(DATA_ID_SIGNAL) != spec.data_id:
            data_id = signals.get(DATA_ID_SIGNAL)
            return RxStatus.WRONG_CRC, signals, f"E2E DataID {data_id}, not {spec.data_id}"
        return RxStatus.WRONG_CRC, signals, f"CRC {signals.get(CRC_SIGNAL)} does not match"
    return RxStatus.OK, signals, ""


def _check_ranges(spec: MessageSpec, signals: Mapping[str, SignalValue]) -> tuple[RxStatus, str]:
    bad = []
    for sig in spec.db_message.signals:
        value = signals.get(sig.name)
        if not isinstance(value, int | float) or sig.minimum is None or sig.maximum is None:
            continue
        half_lsb = abs(sig.scale) / 2
        if not (sig.minimum - half_lsb <= value <= sig.maximum + half_lsb):
            bad.append(f"{sig.name}={value:g} outside {sig.minimum:g}..{sig.maximum:g}")
    if bad:
        return RxStatus.INVALID_VALUE, "; ".join(bad)
    return RxStatus.OK, ""


def _value_problem(spec: MessageSpec, name: str, value: Any) -> str | None:
    sig = spec.db_message.get_signal_by_name(name)
    unit = f" {sig.unit}" if sig.unit else ""
    if isinstance(value, str):
        if value not in (sig.choices or {}).values():
            names = ", ".join(str(v) for v in (sig.choices or {}).values()) or "none"
            return f"{name}={value!r} is not in its value table ({names})"
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        return f"{name}={value!r} is not a number"
    if not math.isfinite(value):
        return f"{name}={value} is not finite (range {sig.minimum:g}..{sig.maximum:g}{unit})"
    if not sig.minimum <= value <= sig.maximum:
        return f"{name}={value:g}{unit} outside its range {sig.minimum:g}..{sig.maximum:g}{unit}"
    return None


# --------------------------------------------------------------------------- loading


def available_protocols() -> list[str]:
    """Plant names with a protocol: the machines of :mod:`can_bridge.machines`."""
    return machines()


def protocol_path(name_or_path: str | os.PathLike[str]) -> Path:
    """Resolve a plant name (``"stick_cylinder"``) or a DBC path to a file path.

    Raises
    ------
    ConfigError
        If a plant name has no DBC.
    """
    text = os.fspath(name_or_path)
    if _PLANT_NAME.match(text):
        path = protocol_file(text)
        if not path.is_file():
            raise ConfigError(
                f"no protocol for plant {text!r}; known: {', '.join(available_protocols())}"
            )
        return path
    return Path(text)


def load_protocol(name_or_path: str | os.PathLike[str], *, compiled: bool = True) -> Protocol:
    """Load and validate the protocol of a plant (by name) or a DBC file (by path).

    Parameters
    ----------
    name_or_path : str or path
        Plant name or DBC file.
    compiled : bool
        Use the compiled codec for the messages that have one (default); ``False``
        gives the cantools reference codec for every message.

    Raises
    ------
    ConfigError
        Listing every problem found, each naming the file (and line where known).
    """
    path = protocol_path(name_or_path)
    database, specs, problems = _load_and_validate(path)
    if problems or database is None:
        raise ConfigError(f"invalid protocol DBC {path}", problems)
    if compiled:
        specs = [replace(s, codec=compiled_codec_of(s)) for s in specs]
    return Protocol(database, path, specs)


def compiled_codec_of(spec: MessageSpec) -> CompiledCodec | None:
    """The compiled codec of ``spec``'s layout, ``None`` if it has none (or is not built)."""
    return _compiled.codec_for(spec.db_message)


def validate_dbc(path: str | os.PathLike[str]) -> list[str]:
    """Every problem of a DBC file as a protocol, as ``"file:line: text"`` lines.

    Returns
    -------
    list[str]
        Empty if the file is a valid protocol.
    """
    return _load_and_validate(Path(path))[2]


def _load_and_validate(path: Path) -> tuple[Database | None, list[MessageSpec], list[str]]:
    try:
        text = path.read_text(encoding="cp1252")
    except OSError as exc:
        return None, [], [f"{path}: cannot read: {exc.strerror or exc}"]
    except UnicodeDecodeError as exc:  # cp1252 leaves 5 byte values undefined: binary data
        line = exc.object.count(b"\n", 0, exc.start) + 1
        return None, [], [f"{path}:{line}: not a DBC text file (byte {exc.object[exc.start]:#04x})"]
    if not text.strip():
        return None, [], [f"{path}: empty file, not a DBC"]
    try:
        database = cantools.database.load_string(text, database_format="dbc", strict=False)
    except (cantools.database.UnsupportedDatabaseFormatError, ValueError) as exc:
        syntax = getattr(exc, "e_dbc", None)  # textparser.ParseError: line and column
        if getattr(syntax, "line", None):
            lines = text.splitlines()
            snippet = lines[syntax.line - 1].strip()[:80] if syntax.line <= len(lines) else ""
            problem = f"{path}:{syntax.line}: DBC syntax error at column {syntax.column}: "
            return None, [], [problem + repr(snippet)]
        detail = str(exc).replace("\n", " ")
        return None, [], [f"{path}: not a DBC cantools can parse: {detail}"]
    assert isinstance(database, Database)
    lines = _message_lines(text)
    problems: list[str] = []
    specs: list[MessageSpec] = []

    def where(message: Message | None = None) -> str:
        if message is None:
            return f"{path}"
        dbc_id = message.frame_id | (0x8000_0000 if message.is_extended_frame else 0)
        line = lines.get(dbc_id)
        return f"{path}:{line}: {message.name}" if line else f"{path}: {message.name}"

    if not database.buses or not database.buses[0].baudrate:
        problems.append(f"{where()}: no bus bitrate (database attribute Baudrate)")
    if not database.messages:
        problems.append(f"{where()}: no messages")
    if any(m.is_fd for m in database.messages) and _fd_bitrate(database) is None:
        problems.append(
            f"{where()}: CAN FD messages but no data bitrate "
            f"(database attribute {FD_BITRATE_ATTRIBUTE})"
        )
    node_address = {}
    for node in database.nodes:
        attr = node.dbc.attributes.get(NODE_ADDRESS_ATTRIBUTE) if node.dbc else None
        if attr is not None:
            node_address[node.name] = int(attr.value)

    data_ids: dict[int, str] = {}
    pgns: dict[int, str] = {}
    for message in database.messages:
        here = where(message)
        found = _message_problems(message, node_address)
        problems.extend(f"{here}: {p}" for p in found)
        if found:
            continue
        spec = _spec_of(message)
        if spec.data_id in data_ids:
            problems.append(
                f"{here}: E2EDataID {spec.data_id:#06x} also used by {data_ids[spec.data_id]}"
            )
        data_ids.setdefault(spec.data_id, spec.name)
        if spec.pgn in pgns:
            problems.append(f"{here}: PGN {spec.pgn:#06x} also used by {pgns[spec.pgn]}")
        pgns.setdefault(spec.pgn, spec.name)
        specs.append(spec)
    return database, specs, problems


def _message_lines(text: str) -> dict[int, int]:
    """DBC frame ID -> line number of its ``BO_`` line."""
    out = {}
    for number, line in enumerate(text.splitlines(), start=1):
        m = re.match(r"\s*BO_\s+(\d+)\s", line)
        if m:
            out.setdefault(int(m.group(1)), number)
    return out


def _fd_bitrate(database: Database) -> int | None:
    attr = database.dbc.attributes.get(FD_BITRATE_ATTRIBUTE) if database.dbc else None
    return int(attr.value) if attr is not None and int(attr.value) > 0 else None


def _attribute(message: Message, name: str) -> Any:
    attr = message.dbc.attributes.get(name) if message.dbc else None
    return None if attr is None else attr.value


def _message_problems(message: Message, node_address: Mapping[str, int]) -> list[str]:
    problems = []
    if not message.is_extended_frame:
        problems.append(f"standard 11-bit ID {message.frame_id:#x}; J1939 needs a 29-bit ID")
    if message.is_fd and message.length not in FD_LENGTHS:
        problems.append(
            f"DLC {message.length}: a CAN FD message carries one of "
            f"{', '.join(map(str, FD_LENGTHS))} bytes (8 or fewer: declare it classic)"
        )
    elif not message.is_fd and not 0 < message.length <= 8:
        problems.append(f"DLC {message.length}: classic CAN frames carry 1..8 bytes")
    if message.is_multiplexed():
        problems.append("multiplexed messages are not supported")
    ident = split_id(message.frame_id)
    if not message.senders:
        problems.append("no sender node")
    elif message.senders[0] not in node_address:
        problems.append(f"sender {message.senders[0]} has no {NODE_ADDRESS_ATTRIBUTE}")
    elif node_address[message.senders[0]] != ident.source_address:
        problems.append(
            f"source address {ident.source_address:#04x} in the ID, but sender "
            f"{message.senders[0]} has {NODE_ADDRESS_ATTRIBUTE} "
            f"{node_address[message.senders[0]]:#04x}"
        )
    if not message.cycle_time:
        problems.append("no GenMsgCycleTime")
    cycle_us = _attribute(message, CYCLE_TIME_US_ATTRIBUTE)
    if not isinstance(cycle_us, int) or cycle_us <= 0:
        problems.append(f"no {CYCLE_TIME_US_ATTRIBUTE} attribute (exact period, integer µs > 0)")
    elif message.cycle_time and round(cycle_us / 1000) != message.cycle_time:
        problems.append(
            f"GenMsgCycleTime {message.cycle_time} ms disagrees with "
            f"{CYCLE_TIME_US_ATTRIBUTE} {cycle_us} µs"
        )
    data_id = _attribute(message, E2E_DATA_ID_ATTRIBUTE)
    if not isinstance(data_id, int) or not 0 <= data_id <= 0xFFFF:
        problems.append(f"no {E2E_DATA_ID_ATTRIBUTE} attribute (16-bit E2E data ID, 0..65535)")
    number = _attribute(message, E2E_PROFILE_ATTRIBUTE)
    profile = E2E_PROFILES.get(1 if number is None else number)
    if profile is None:
        known = ", ".join(map(str, E2E_PROFILES))
        problems.append(
            f"{E2E_PROFILE_ATTRIBUTE} {number!r}: not an E2E profile hilcan has ({known})"
        )
    names = {s.name for s in message.signals}
    for name, (start, length, order) in (profile.layout if profile else {}).items():
        where = f"Profile {profile.number}: start bit {start}, {length} bits"
        if name not in names:
            problems.append(f"no E2E signal {name} ({where})")
            continue
        sig = message.get_signal_by_name(name)
        if (
            sig.start != start
            or sig.length != length
            or sig.byte_order != order
            or sig.is_signed
            or sig.scale != 1
            or sig.offset != 0
        ):
            at = f"{start}|{length}@{1 if order == 'little_endian' else 0}+ (1,0)"
            problems.append(
                f"E2E signal {name} must be {at} where Profile {profile.number} puts it"
            )
    if profile is not None and profile.number == 4 and message.length < 12:
        problems.append(f"DLC {message.length}: Profile 4's header alone is 12 bytes")
    for sig in message.signals:
        if sig.minimum is None or sig.maximum is None:
            problems.append(f"signal {sig.name} has no range [min|max] (strict encoding needs one)")
            continue
        lo_raw = 0 if not sig.is_signed else -(1 << (sig.length - 1))
        hi_raw = (1 << sig.length) - 1 if not sig.is_signed else (1 << (sig.length - 1)) - 1
        lo, hi = sorted((lo_raw * sig.scale + sig.offset, hi_raw * sig.scale + sig.offset))
        tol = abs(sig.scale) / 2
        if sig.minimum < lo - tol or sig.maximum > hi + tol or sig.minimum > sig.maximum:
            problems.append(
                f"signal {sig.name} range {sig.minimum:g}..{sig.maximum:g} does not fit "
                f"{sig.length} bits ({lo:g}..{hi:g})"
            )
    try:
        message.refresh(strict=True)  # cantools: signals overlapping or not fitting
    except cantools.database.Error as exc:
        problems.append(str(exc))
    return problems


def e2e_profile_of(message: Message) -> E2EProfile:
    """The E2E profile a (validated) cantools message declares (Profile 1 by default)."""
    number = _attribute(message, E2E_PROFILE_ATTRIBUTE)
    return E2E_PROFILES[1 if number is None else int(number)]


def _spec_of(message: Message) -> MessageSpec:
    ident = split_id(message.frame_id)
    profile = e2e_profile_of(message)
    receivers = sorted({r for s in message.signals for r in s.receivers})
    return MessageSpec(
        name=message.name,
        arbitration_id=message.frame_id,
        priority=ident.priority,
        pgn=ident.pgn,
        source_address=ident.source_address,
        dlc=message.length,
        cycle_time_us=int(_attribute(message, CYCLE_TIME_US_ATTRIBUTE)),
        cycle_time_ms=int(message.cycle_time or 0),
        data_id=int(_attribute(message, E2E_DATA_ID_ATTRIBUTE)),
        e2e=profile,
        sender=message.senders[0],
        receivers=tuple(receivers),
        payload_signals=tuple(s.name for s in message.signals if s.name not in profile.reserved),
        db_message=message,
    )
