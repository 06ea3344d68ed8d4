"""The bus as it is on the wire: a discrete-event model of one CAN bus.

Each frame occupies the bus for its bit time at the declared bitrate:

- ``exact``: the frame's own bit stream, built field by field (ISO 11898-1:2015) with its
  CRC, and stuffed as a transmitter stuffs it — a stuff bit of the opposite level after
  every five equal bits, SOF through the end of the CRC sequence (classic CAN) or the end
  of the data field (CAN FD, whose stuff count and CRC carry fixed stuff bits instead);
- ``worst``: the worst-case length of :mod:`can_bridge.protocol.busload` (Davis et al. 2007,
  eq. 1, and its CAN FD form), the bound a schedulability analysis uses.

Both include the 3-bit intermission, so the bus is idle at a frame's ``end_ns``. A CAN FD
frame with bit-rate switch spends SOF..BRS and the ACK..intermission tail at the nominal
bitrate and ESI..CRC delimiter at the data bitrate (the split of
:func:`~can_bridge.protocol.busload.fd_frame_bits_worst_case`).

Arbitration: when the bus goes idle, of the frames ready to send the one with the lowest
identifier wins (a dominant 0 overwrites a recessive 1 bit by bit); the others wait for the
next idle bus. A frame that becomes ready while the bus is idle starts at once. Frames of
equal identifier go in the order they were queued.

Error frames: a frame marked corrupt (a receiver rejects it) is followed at once by an
active error frame — error flag 6 bits (12 when the flags of the other nodes follow, the
``worst`` case), error delimiter 8, intermission 3 — which the bus carries before any
other frame. The corrupt frame is cut after its ACK delimiter (the receiver's CRC check
signals there), so it occupies its bits up to that point.

The model is lazy: frames are queued with the time they become ready (:meth:`Wire.queue`)
and the bus is played forward only as far as the frame asked about (:meth:`Wire.resolve`),
so a frame learnt later with an earlier ready time still takes its place in the
arbitration, as long as the bus has not been played past it. Time is integer nanoseconds.
"""

from __future__ import annotations

import enum
import heapq
import itertools
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

from can_bridge.protocol.busload import (
    FD_LENGTHS,
    fd_crc_bits,
    fd_frame_bits_unstuffed,
    fd_frame_bits_worst_case,
    frame_bits_unstuffed,
    frame_bits_worst_case,
)

#: Classic CAN CRC-15 generator (x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1).
CRC15_POLY = 0x4599
#: Error flag, its superposition by the other nodes (worst case), delimiter, intermission.
ERROR_FLAG_BITS = 6
ERROR_FLAG_ECHO_BITS = 6
ERROR_DELIMITER_BITS = 8
INTERMISSION_BITS = 3
#: Bits of a classic frame after its ACK delimiter (EOF 7 + intermission 3), and of an FD
#: frame's nominal tail (same): cut from a corrupt frame, which an error frame follows.
_AFTER_ACK_DELIMITER = 7 + INTERMISSION_BITS


class Timing(enum.StrEnum):
    """How a frame's length is counted."""

    #: The frame's own stuffed bit stream.
    EXACT = "exact"
    #: Worst-case stuffing (the schedulability bound).
    WORST = "worst"


@dataclass(frozen=True, slots=True)
class FrameBits:
    """A frame's length on the bus, intermission included.

    Attributes
    ----------
    nominal : int
        Bit times at the nominal (arbitration) bitrate.
    data : int
        Bit times at the data bitrate (CAN FD with bit-rate switch; else 0).
    stuff : int
        Of those, the stuff bits (dynamic, plus the fixed ones of a CAN FD CRC field).
    """

    nominal: int
    data: int = 0
    stuff: int = 0

    @property
    def total(self) -> int:
        """``nominal + data``."""
        return self.nominal + self.data


# ---------------------------------------------------------------------------- bit streams


def _bits(value: int, width: int) -> list[int]:
    """``value`` as ``width`` bits, most significant first."""
    return [(value >> (width - 1 - n)) & 1 for n in range(width)]


def crc15(bits: Iterable[int]) -> int:
    """The classic CAN CRC-15 of an unstuffed bit sequence (SOF through the data field).

    Parameters
    ----------
    bits : iterable of int
        0/1 values, in transmission order.

    Returns
    -------
    int
        The 15-bit CRC sequence (ISO 11898-1, 10.4.2.6: shift register initialised to 0).
    """
    crc = 0
    for bit in bits:
        feedback = bit ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= CRC15_POLY
    return crc


def count_stuff_bits(bits: Iterable[int]) -> int:
    """Stuff bits a transmitter inserts into ``bits``: one of the opposite level after every
    five equal bits, the stuff bit itself starting the next run.

    Parameters
    ----------
    bits : iterable of int
        The unstuffed 0/1 sequence of the stuffed region.

    Returns
    -------
    int
        How many stuff bits.
    """
    count, run, last = 0, 0, -1
    for bit in bits:
        if bit == last:
            run += 1
        else:
            last, run = bit, 1
        if run == 5:
            count += 1
            last, run = 1 - bit, 1  # the stuff bit, of the opposite level
    return count


def _header(arb_id: int, extended: bool, fd: bool, brs: bool) -> list[int]:
    """SOF through the last control bit before the DLC (FD: through ESI), unstuffed."""
    if extended:
        base, ext = (arb_id >> 18) & 0x7FF, arb_id & 0x3FFFF
        # SOF, base ID, SRR (recessive), IDE (recessive), ID extension
        bits = [0, *_bits(base, 11), 1, 1, *_bits(ext, 18)]
        # classic: RTR, r1, r0 (dominant); FD: RRS, FDF (recessive), res, BRS, ESI
        bits += [0, 1, 0, int(brs), 0] if fd else [0, 0, 0]
    else:
        bits = [0, *_bits(arb_id & 0x7FF, 11)]
        # classic: RTR, IDE, r0; FD: RRS, IDE, FDF, res, BRS, ESI
        bits += [0, 0, 1, 0, int(brs), 0] if fd else [0, 0, 0]
    return bits


def _dlc_code(n: int, fd: bool) -> int:
    if not fd:
        if not 0 <= n <= 8:
            raise ValueError(f"{n} data bytes: a classic CAN frame carries 0..8")
        return n
    if n not in FD_LENGTHS:
        raise ValueError(f"{n} data bytes: a CAN FD frame carries one of {FD_LENGTHS}")
    return FD_LENGTHS.index(n)


def frame_bits_exact(
    arb_id: int, data: bytes, *, extended: bool = True, fd: bool = False, brs: bool = True
) -> FrameBits:
    """The length of one data frame as its bit stream is stuffed.

    Parameters
    ----------
    arb_id : int
        Identifier (29-bit when ``extended``, else 11-bit).
    data : bytes
        Payload: 0..8 bytes, or a CAN FD length.
    extended : bool
        29-bit identifier.
    fd : bool
        CAN FD frame.
    brs : bool
        CAN FD only: bit-rate switch (the data phase at the data bitrate).

    Returns
    -------
    FrameBits
        Nominal and data-phase bit times, intermission included, and the stuff bits.

    Notes
    -----
    Classic CAN: SOF..CRC sequence is stuffed; the CRC-15 is computed over SOF..data
    (unstuffed) and stuffed with it; CRC delimiter, ACK slot and delimiter, 7 EOF and
    3 intermission bits follow unstuffed (13). CAN FD: SOF..data is stuffed dynamically;
    the stuff count (4 bits) and CRC-17/21 carry fixed stuff bits, one before the stuff
    count and one after every fourth bit, whatever their values, so the CRC's value does
    not change the length; the split between the phases is at BRS, as in
    :func:`~can_bridge.protocol.busload.fd_frame_bits_worst_case`.
    """
    payload = bytes(data)
    code = _dlc_code(len(payload), fd)
    header = _header(arb_id, extended, fd, brs)
    body = [*_bits(code, 4), *(b for byte in payload for b in _bits(byte, 8))]
    if not fd:
        region = header + body
        region += _bits(crc15(region), 15)
        stuff = count_stuff_bits(region)
        return FrameBits(nominal=len(region) + stuff + 13, stuff=stuff)
    # CAN FD: the arbitration phase ends with BRS; ESI is the first data-phase bit
    arbitration = header[:-1]
    dynamic = header + body
    stuff_arbitration = count_stuff_bits(arbitration)
    stuff_all = count_stuff_bits(dynamic)
    fixed_field = 4 + fd_crc_bits(len(payload))
    fixed_stuff = -(-fixed_field // 4)
    nominal = len(arbitration) + stuff_arbitration + 12  # ACK, ACK delim, EOF, intermission
    data_phase = (
        (len(dynamic) - len(arbitration))
        + (stuff_all - stuff_arbitration)
        + fixed_field
        + fixed_stuff
        + 1  # CRC delimiter
    )
    if not brs:
        return FrameBits(nominal=nominal + data_phase, stuff=stuff_all + fixed_stuff)
    return FrameBits(nominal=nominal, data=data_phase, stuff=stuff_all + fixed_stuff)


def frame_bits_worst(
    n_bytes: int, *, extended: bool = True, fd: bool = False, brs: bool = True
) -> FrameBits:
    """Worst-case length of a data frame of ``n_bytes`` (the bus-load module's count).

    Parameters
    ----------
    n_bytes : int
        Payload bytes.
    extended, fd, brs : bool
        As for :func:`frame_bits_exact`.

    Returns
    -------
    FrameBits
        Worst-case nominal and data-phase bit times (``stuff`` is the stuff-bit bound).
    """
    if not fd:
        total = frame_bits_worst_case(n_bytes, extended=extended)
        unstuffed = (54 if extended else 34) + 8 * n_bytes + 13
        return FrameBits(nominal=total, stuff=total - unstuffed)
    nominal, data = fd_frame_bits_worst_case(n_bytes, extended=extended)
    fixed = 4 + fd_crc_bits(n_bytes)
    unstuffed = (36 if extended else 17) + 12 + 5 + 8 * n_bytes + fixed + 1
    stuff = nominal + data - unstuffed
    if not brs:
        return FrameBits(nominal=nominal + data, stuff=stuff)
    return FrameBits(nominal=nominal, data=data, stuff=stuff)


def error_frame_bits(timing: Timing | str = Timing.EXACT) -> int:
    """Bit times of an active error frame and the intermission after it.

    Parameters
    ----------
    timing : Timing or str
        ``exact``: the flag of one node (6 bits, every node sees the error at once);
        ``worst``: the other nodes' flags follow it (12).

    Returns
    -------
    int
        Error flag + delimiter (8) + intermission (3): 17 or 23.
    """
    echo = ERROR_FLAG_ECHO_BITS if Timing(timing) is Timing.WORST else 0
    return ERROR_FLAG_BITS + echo + ERROR_DELIMITER_BITS + INTERMISSION_BITS


def _ns(bits: int, bitrate: int) -> int:
    """``bits`` bit times at ``bitrate`` bit/s in integer ns (rounded to nearest)."""
    return (bits * 1_000_000_000 + bitrate // 2) // bitrate


# ---------------------------------------------------------------------------- the bus


@dataclass(slots=True, eq=False)
class WireFrame:
    """One frame on the modelled bus.

    Attributes
    ----------
    arb_id : int
        Identifier.
    data : bytes
        Payload.
    node : str
        The node that sent it.
    ready_ns : int
        When its sender queued it, ns.
    bits : FrameBits
        Its length.
    seq : int
        Queueing order (ties of equal identifier).
    start_ns, end_ns : int
        SOF and idle bus after it (intermission included), once resolved (else -1).
    corrupt : bool
        An error frame follows it (:meth:`Wire.corrupt`).
    backlog : int
        Frames ready and waiting, besides this one, when it won arbitration.
    waits : int
        Frames it reacts to that the bus has not carried yet.
    """

    arb_id: int
    data: bytes
    node: str
    ready_ns: int
    bits: FrameBits
    seq: int
    fd: bool = False
    start_ns: int = -1
    end_ns: int = -1
    corrupt: bool = False
    backlog: int = 0
    waits: int = 0

    @property
    def done(self) -> bool:
        """Resolved: its start and end are known."""
        return self.end_ns >= 0

    @property
    def queue_ns(self) -> int:
        """Time spent waiting for the bus (lost arbitrations, busy bus), ns."""
        return self.start_ns - self.ready_ns

    @property
    def wire_ns(self) -> int:
        """Time on the wire, SOF to idle bus (with an error frame if corrupt), ns."""
        return self.end_ns - self.start_ns


@dataclass
class Wire:
    """One CAN bus at a declared bitrate, played forward lazily.

    Parameters
    ----------
    bitrate : int
        Nominal bitrate, bit/s.
    data_bitrate : int or None
        CAN FD data-phase bitrate, bit/s (``None``: the nominal one).
    timing : Timing or str
        ``exact`` (stuffed bit streams) or ``worst`` (worst-case stuffing).
    extended : bool
        29-bit identifiers (hilcan's protocols are J1939-style, 29-bit).
    on_done : callable, optional
        Called with each frame once it is resolved, in bus order.
    """

    bitrate: int
    data_bitrate: int | None = None
    timing: Timing | str = Timing.EXACT
    extended: bool = True
    on_done: Callable[[WireFrame], None] | None = None
    #: When the bus is next idle (the end of the last frame it carried), ns.
    idle_ns: int = 0
    #: Time the bus was busy (frames and error frames), ns.
    busy_ns: int = 0
    #: frames queued, by ready time; frames ready at the bus's idle time, by identifier;
    #: frames waiting for others to arrive (by the waited-for frame's ``id``)
    _future: list[tuple[int, int, WireFrame]] = field(default_factory=list, repr=False)
    _ready: list[tuple[int, int, WireFrame]] = field(default_factory=list, repr=False)
    _dependents: dict[int, list[WireFrame]] = field(default_factory=dict, repr=False)
    _queued: int = field(default=0, repr=False)
    _seq: itertools.count = field(default_factory=itertools.count, repr=False)

    def __post_init__(self) -> None:
        self.timing = Timing(self.timing)
        if self.bitrate <= 0 or (self.data_bitrate is not None and self.data_bitrate <= 0):
            raise ValueError(f"bitrates {self.bitrate}, {self.data_bitrate} must be positive")

    # ---- lengths

    def bits(self, arb_id: int, data: bytes, *, fd: bool = False) -> FrameBits:
        """A frame's length under this bus's timing."""
        brs = fd and self.data_bitrate is not None
        if self.timing is Timing.EXACT:
            return frame_bits_exact(arb_id, data, extended=self.extended, fd=fd, brs=brs)
        return frame_bits_worst(len(data), extended=self.extended, fd=fd, brs=brs)

    def duration_ns(self, bits: FrameBits) -> int:
        """Bus time of ``bits``, ns."""
        return _ns(bits.nominal, self.bitrate) + _ns(bits.data, self.data_bitrate or self.bitrate)

    # ---- queueing and playing

    def queue(
        self,
        ready_ns: int,
        arb_id: int,
        data: bytes,
        *,
        node: str = "",
        fd: bool = False,
        after: Sequence[WireFrame] = (),
    ) -> WireFrame:
        """Queue a frame that its sender hands to its CAN controller at ``ready_ns``.

        Parameters
        ----------
        ready_ns : int
            When it is ready to send, ns (not before the bus was played to: a frame is
            never queued in the bus's past; it is then ready when the bus is next idle).
        arb_id : int
            Identifier.
        data : bytes
            Payload.
        node : str
            The sender, for the record.
        fd : bool
            CAN FD frame.
        after : sequence of WireFrame
            Frames whose arrival its sender reacts to: it is ready at the latest of their
            ends (and ``ready_ns``), known once the bus has carried them.

        Returns
        -------
        WireFrame
            The frame, unresolved until :meth:`resolve` (or a later frame's) plays past it.
        """
        frame = WireFrame(
            arb_id, bytes(data), node, int(ready_ns), self.bits(arb_id, data, fd=fd), 0, fd
        )
        frame.seq = next(self._seq)
        waiting = [f for f in after if not f.done]
        frame.ready_ns = max([frame.ready_ns, *(f.end_ns for f in after if f.done)])
        frame.waits = len(waiting)
        for dep in waiting:
            self._dependents.setdefault(id(dep), []).append(frame)
        if not waiting:
            heapq.heappush(self._future, (frame.ready_ns, frame.seq, frame))
        self._queued += 1
        return frame

    def corrupt(self, frame: WireFrame) -> None:
        """Mark ``frame`` as rejected by a receiver: it is cut after its ACK delimiter and an
        error frame follows it. A frame already resolved has its end (and the bus's idle
        time) moved on, if the bus carried nothing after it yet."""
        if frame.corrupt:
            return
        frame.corrupt = True
        if frame.done and frame.end_ns == self.idle_ns:
            extra = self._error_ns()
            frame.end_ns += extra
            self.idle_ns += extra
            self.busy_ns += extra

    def _error_ns(self) -> int:
        return _ns(error_frame_bits(self.timing) - _AFTER_ACK_DELIMITER, self.bitrate)

    def resolve(self, frame: WireFrame) -> WireFrame:
        """Play the bus forward until ``frame`` has been carried; returns it."""
        while not frame.done:
            if not (self._future or self._ready):
                raise ValueError("frame was never queued here, or waits on one that was not")
            self._carry_next()
        return frame

    def next_start_ns(self) -> int:
        """When the next frame starts if nothing else is queued (there must be one), ns."""
        return self._next_start_ns()

    def carry_next(self) -> WireFrame:
        """Carry the frame that wins the next arbitration (there must be one); returns it."""
        return self._carry_next()

    def _next_start_ns(self) -> int:
        if self._ready:
            return self.idle_ns
        return max(self.idle_ns, self._future[0][0])

    def play_until(self, t_ns: int) -> None:
        """Carry every frame that starts before ``t_ns``."""
        while (self._future or self._ready) and self._next_start_ns() < t_ns:
            self._carry_next()

    def drain(self) -> None:
        """Carry every queued frame."""
        while self._future or self._ready:
            self._carry_next()

    @property
    def pending(self) -> int:
        """Frames queued and not yet carried."""
        return self._queued

    def _carry_next(self) -> WireFrame:
        start = self._next_start_ns()
        while self._future and self._future[0][0] <= start:
            _, seq, frame = heapq.heappop(self._future)
            heapq.heappush(self._ready, (frame.arb_id, seq, frame))
        # arbitration: the lowest identifier wins, equal identifiers in queueing order
        _, _, winner = heapq.heappop(self._ready)
        winner.start_ns = start
        winner.backlog = len(self._ready)
        length = self.duration_ns(winner.bits)
        if winner.corrupt:
            length += self._error_ns()
        winner.end_ns = start + length
        self.idle_ns = winner.end_ns
        self.busy_ns += length
        self._queued -= 1
        if self.on_done is not None:
            self.on_done(winner)
        for frame in self._dependents.pop(id(winner), ()):  # reactions to it
            frame.ready_ns = max(frame.ready_ns, winner.end_ns)
            frame.waits -= 1
            if frame.waits == 0:
                heapq.heappush(self._future, (frame.ready_ns, frame.seq, frame))
        return winner


# ---------------------------------------------------------------------------- fit check


@dataclass(frozen=True, slots=True)
class Traffic:
    """One periodic message on the bus.

    Attributes
    ----------
    name : str
        DBC message name.
    arb_id : int
        Identifier.
    n_bytes : int
        Payload bytes.
    period_s : float
        How often it is sent, s.
    fd : bool
        CAN FD frame.
    """

    name: str
    arb_id: int
    n_bytes: int
    period_s: float
    fd: bool = False


def worst_case_load(
    traffic: Iterable[Traffic], bitrate: int, data_bitrate: int | None = None
) -> float:
    """Worst-case fraction of the bus time ``traffic`` needs (above 1: it cannot fit).

    Parameters
    ----------
    traffic : iterable of Traffic
        The messages and their periods.
    bitrate, data_bitrate : int
        Nominal and CAN FD data-phase bit/s.

    Returns
    -------
    float
        Sum over the messages of worst-case frame time / period.
    """
    wire = Wire(bitrate, data_bitrate, Timing.WORST)
    return sum(
        wire.duration_ns(wire.bits(t.arb_id, bytes(t.n_bytes), fd=t.fd)) / 1e9 / t.period_s
        for t in traffic
    )


def unstuffed_load(
    traffic: Iterable[Traffic], bitrate: int, data_bitrate: int | None = None
) -> float:
    """Fraction of the bus time ``traffic`` needs without any dynamic stuff bit (the least
    it can need; above 1 it cannot fit whatever its payloads)."""
    wire = Wire(bitrate, data_bitrate, Timing.WORST)
    total = 0.0
    for t in traffic:
        if not t.fd:
            least = FrameBits(frame_bits_unstuffed(t.n_bytes, extended=wire.extended))
        else:
            nominal, data = fd_frame_bits_unstuffed(t.n_bytes, extended=wire.extended)
            least = FrameBits(nominal, data) if data_bitrate else FrameBits(nominal + data)
        total += wire.duration_ns(least) / 1e9 / t.period_s
    return total


def latency_table(frames: Iterable[dict[str, object]]) -> dict[str, dict[str, float]]:
    """Per-message latency of the records of :data:`WIRE_TOPIC`.

    Parameters
    ----------
    frames : iterable of dict
        Records with ``message``, ``queue_s`` and ``wire_s``.

    Returns
    -------
    dict
        ``{message: {"n", "queue_p50_us", "queue_max_us", "wire_p50_us", "latency_p50_us",
        "latency_max_us"}}`` (latency = queueing + wire time, µs).
    """
    rows: dict[str, list[tuple[float, float]]] = {}
    for f in frames:
        rows.setdefault(str(f["message"]), []).append(
            (float(f["queue_s"]), float(f["wire_s"]))  # type: ignore[arg-type]
        )

    def p50(xs: list[float]) -> float:
        s = sorted(xs)
        return s[(len(s) - 1) // 2]

    out = {}
    for name, values in sorted(rows.items()):
        queue = [q for q, _ in values]
        wire = [w for _, w in values]
        total = [q + w for q, w in values]
        out[name] = {
            "n": len(values),
            "queue_p50_us": p50(queue) * 1e6,
            "queue_max_us": max(queue) * 1e6,
            "wire_p50_us": p50(wire) * 1e6,
            "latency_p50_us": p50(total) * 1e6,
            "latency_max_us": max(total) * 1e6,
        }
    return out


#: The trace channel of the wire model: one record per frame carried, at its end (arrival).
WIRE_TOPIC = "/bus/wire"
#: Its fields: the frame, its sender, when it was ready, started and ended (plant ns), its
#: queueing and wire time (s), its bits and stuff bits, the frames waiting behind it when it
#: won arbitration, and whether an error frame followed it.
WIRE_SCHEMA = {
    "message": "string",
    "arbitration_id": "integer",
    "node": "string",
    "ready_ns": "integer",
    "start_ns": "integer",
    "end_ns": "integer",
    "queue_s": "number",
    "wire_s": "number",
    "bits": "integer",
    "stuff_bits": "integer",
    "backlog": "integer",
    "error_frame": "boolean",
}


def wire_record(frame: WireFrame, message: str) -> dict[str, object]:
    """The :data:`WIRE_TOPIC` record of a resolved frame."""
    return {
        "message": message,
        "arbitration_id": frame.arb_id,
        "node": frame.node,
        "ready_ns": frame.ready_ns,
        "start_ns": frame.start_ns,
        "end_ns": frame.end_ns,
        "queue_s": frame.queue_ns / 1e9,
        "wire_s": frame.wire_ns / 1e9,
        "bits": frame.bits.total,
        "stuff_bits": frame.bits.stuff,
        "backlog": frame.backlog,
        "error_frame": frame.corrupt,
    }
