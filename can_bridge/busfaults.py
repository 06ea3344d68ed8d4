"""Fault injection on a node's receive path: a python-can bus wrapper.

:class:`FaultyBus` wraps an open bus and changes what its ``recv`` returns;
``send`` and ``shutdown`` pass through, so a node cannot tell it is there. Each
fault is drawn from a random generator seeded per rule, so one seed gives the
same faults for the same frames, and every injected fault is reported through
``on_fault(kind, detail)`` (the runners record it as a ``fault_injected`` event
at the node's current time: plant time in lockstep).

Faults, applied to each received frame in this order (one rule may combine them):

``drop``
    the frame is lost, with probability ``drop_p``;
``burst``
    of every ``burst_every`` selected frames, the first ``burst_n`` are lost;
``repeat``
    with probability ``repeat_p`` the frame is replaced by a copy of the last frame of
    its ID that passed the rule (a sender stuck repeating itself; with ``repeat_p = 1``
    every frame in the window repeats the last one before it). The receiver's E2E
    counter check sees the same counter again;
``bitflip``
    with probability ``bitflip_p``, ``bitflip_bits`` distinct random payload bits are
    inverted (the E2E CRC of the receiver should catch it);
``duplicate``
    with probability ``duplicate_p`` the frame is delivered twice in a row;
``delay``
    with probability ``delay_p`` (default 1) the frame is held and delivered once the
    clock has advanced by ``delay_s`` (held frames keep their order among themselves;
    with ``delay_p < 1`` a held frame arrives after newer frames that were not held:
    a wrong sequence for the receiver's counter check);
``reorder``
    with probability ``reorder_p`` the frame is held and delivered right after
    the next received frame (adjacent frames swapped). If nothing follows before
    a ``recv`` would time out empty, the held frame is delivered then: it is
    late, never lost.

A rule applies only inside its window ``start_s <= t < stop_s`` of the node's
clock, and only to frames whose arbitration ID is selected (default: every
frame). Frames held for a delay or a swap are delivered even after the window.

Scenario schema (``[faults]`` of a scenario file, see :mod:`can_bridge.scenario`)::

    [faults]
    # a table, or an array of tables applied in order (each with its own seed and ids)
    bridge_rx = { drop_p = 1.0, ids = ["ValveCommand"], start_s = 1.0, stop_s = 1.5 }
    controller_rx = [
        { bitflip_p = 0.1, seed = 3 },
        { delay_s = 0.02, ids = ["StickPressures"], start_s = 2.0 },
    ]

Keys of one rule (all optional): ``drop_p``, ``duplicate_p``, ``reorder_p``,
``bitflip_p``, ``repeat_p`` (probabilities, 0..1; default 0), ``bitflip_bits``
(integer >= 1, default 1), ``burst_n`` and ``burst_every`` (integers, default 0 =
off; ``burst_every > burst_n``), ``delay_s`` (s, >= 0; default 0), ``delay_p``
(probability, default 1), ``ids`` (DBC
message names or integer 29-bit arbitration IDs; default all), ``start_s``
(s, default 0), ``stop_s`` (s, default: the end of the run), ``seed``
(integer, default 0).

``bridge_rx`` acts on what the bridge (sensor ECU + valve ECU) receives, whose
clock is its plant tick; ``controller_rx`` on what the controller receives,
whose clock is the plant time of the newest sensor frame on the wire (the
controller's own tick stops while its sensor frames are lost).

Faults from outside the receive path — a rogue node on the bus (insert,
masquerade, replay, flood) and a node that goes silent — are ``[faults] rogue``
entries, described by :class:`RogueSpec`; the rogue node itself is
:mod:`can_bridge.rogue`, a node's silence is :class:`SilentBus` (see
:func:`mute_tx`).
"""

from __future__ import annotations

import collections
import copy
import random
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import can

if TYPE_CHECKING:
    from can_bridge.protocol import Protocol

__all__ = [
    "COUNTER_POLICIES",
    "FAULT_KINDS",
    "ROGUE_KINDS",
    "SILENT_NODES",
    "FaultCallback",
    "FaultyBus",
    "RogueSpec",
    "RxFaults",
    "SilentBus",
    "mute_tx",
    "resolve_ids",
    "silences",
    "wrap_rx",
]

#: Kinds reported to ``on_fault`` by a receive-path rule.
FAULT_KINDS = ("drop", "burst", "repeat", "bitflip", "duplicate", "delay", "reorder")
#: Kinds of ``[faults] rogue`` entries (the rogue node's attacks, and a node's silence).
ROGUE_KINDS = ("insert", "masquerade", "replay", "flood", "silence")
#: How a masquerading rogue sets the E2E alive counter of its forged frames.
COUNTER_POLICIES = ("copy", "own", "next")
#: Nodes that can be made silent.
SILENT_NODES = ("controller", "bridge")

#: ``on_fault(kind, detail)``: kind is one of :data:`FAULT_KINDS`.
FaultCallback = Callable[[str, dict[str, Any]], None]

#: Longest wall-clock wait inside one inner ``recv`` while frames are held for a delay,
#: so a wall-paced clock releases them on time.
_HELD_POLL_S = 0.001


@dataclass(frozen=True)
class RxFaults:
    """One fault rule on a receive path (a table of ``[faults] bridge_rx/controller_rx``).

    Attributes
    ----------
    drop_p : float
        Probability that a selected frame is lost.
    burst_n, burst_every : int
        Of every ``burst_every`` selected frames in the window, the first
        ``burst_n`` are lost; 0 = off.
    delay_s : float
        Delivery delay of every selected frame, s of the node's clock; 0 = off.
    delay_p : float
        Probability that a selected frame is delayed (when ``delay_s > 0``).
    repeat_p : float
        Probability that a selected frame is replaced by a repeat of the last frame
        of its ID that passed the rule.
    duplicate_p : float
        Probability that a selected frame is delivered twice.
    reorder_p : float
        Probability that a selected frame is swapped with the next frame.
    bitflip_p : float
        Probability that a selected frame's payload has bits inverted.
    bitflip_bits : int
        How many distinct bits are inverted in such a frame.
    ids : tuple of str or int, or None
        DBC message names or arbitration IDs selected; ``None``: every frame.
    start_s, stop_s : float, float or None
        Window of the node's clock in which the rule acts, s; ``stop_s = None``: to the end.
    seed : int
        Seed of the rule's random generator.
    """

    drop_p: float = 0.0
    burst_n: int = 0
    burst_every: int = 0
    delay_s: float = 0.0
    delay_p: float = 1.0
    repeat_p: float = 0.0
    duplicate_p: float = 0.0
    reorder_p: float = 0.0
    bitflip_p: float = 0.0
    bitflip_bits: int = 1
    ids: tuple[str | int, ...] | None = None
    start_s: float = 0.0
    stop_s: float | None = None
    seed: int = 0

    def active(self, t_s: float) -> bool:
        """Whether ``t_s`` is inside the window (with a tolerance of 1 ns)."""
        return t_s >= self.start_s - 1e-9 and (self.stop_s is None or t_s < self.stop_s - 1e-9)


class FaultyBus(can.BusABC):
    """A bus whose received frames pass through one :class:`RxFaults` rule.

    Parameters
    ----------
    bus : can.BusABC
        The open bus to wrap.
    spec : RxFaults
        The rule. Its ``ids`` are ignored when ``ids`` is given.
    rng_seed : int
        Seed of the random draws (usually ``spec.seed``).
    on_fault : callable
        ``on_fault(kind, detail)`` for every injected fault; ``detail`` gives
        ``id`` (arbitration ID), ``data`` (the payload as delivered, hex) and
        ``t_s`` (the clock), and per kind ``bits`` (bitflip) or ``delay_s`` (delay).
    clock : callable
        The node's time, s (plant time in lockstep); windows and delays use it.
    ids : collection of int, optional
        Arbitration IDs selected (names already resolved); ``None``: ``spec.ids``
        if they are all integers, else every frame.
    close_inner : bool
        Whether :meth:`shutdown` also shuts the wrapped bus down.
    observe : callable, optional
        Called with every frame the wrapped bus returns, before any fault (a
        clock that reads the time from the frames themselves).
    """

    def __init__(
        self,
        bus: can.BusABC,
        spec: RxFaults,
        rng_seed: int,
        on_fault: FaultCallback,
        *,
        clock: Callable[[], float],
        ids: Collection[int] | None = None,
        close_inner: bool = True,
        observe: Callable[[can.Message], None] | None = None,
    ) -> None:
        self.inner = bus
        self.spec = spec
        self.on_fault = on_fault
        self.clock = clock
        self.close_inner = close_inner
        self.observe = observe
        if ids is None and spec.ids is not None and all(isinstance(i, int) for i in spec.ids):
            ids = [int(i) for i in spec.ids]
        self.ids: frozenset[int] | None = None if ids is None else frozenset(ids)
        self._rng = random.Random(rng_seed)
        # the faults added later (repeat, partial delay) draw from their own generator,
        # so the earlier faults keep their sequence for a given seed
        self._rng_more = random.Random(f"hilcan-faults-{rng_seed}")
        self._last_by_id: dict[int, can.Message] = {}
        self._selected = 0  # selected frames seen inside the window (burst phase)
        self._ready: collections.deque[can.Message] = collections.deque()
        self._delayed: collections.deque[tuple[float, can.Message]] = collections.deque()
        self._swap: can.Message | None = None
        self.channel_info = f"faulty({getattr(bus, 'channel_info', '?')})"
        super().__init__(channel=getattr(bus, "channel", None))

    # ---- the bus interface ----------------------------------------------------------

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send through the wrapped bus, unchanged."""
        self.inner.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame after fault injection, or ``None`` after ``timeout`` s."""
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            msg = self._next_ready()
            if msg is not None:
                return msg
            remaining = None if end is None else max(end - time.monotonic(), 0.0)
            wait = remaining
            if self._delayed:
                wait = _HELD_POLL_S if wait is None else min(wait, _HELD_POLL_S)
            raw = self.inner.recv(timeout=wait)
            if raw is not None:
                self._inject(raw)
                continue
            if end is not None and time.monotonic() >= end:
                if self._swap is not None:  # nothing to swap with: deliver it late
                    msg, self._swap = self._swap, None
                    return msg
                return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True

    def shutdown(self) -> None:
        """Shut down (and the wrapped bus too, if ``close_inner``)."""
        if self.close_inner:
            self.inner.shutdown()
        super().shutdown()

    # ---- injection --------------------------------------------------------------

    def _next_ready(self) -> can.Message | None:
        if self._ready:
            return self._ready.popleft()
        if self._delayed and self.clock() >= self._delayed[0][0] - 1e-9:
            return self._delayed.popleft()[1]
        return None

    def _report(self, kind: str, msg: can.Message, t_s: float, **extra: Any) -> None:
        data = bytes(msg.data).hex()  # the frame as delivered (a bit flip: after the flip)
        self.on_fault(kind, {"id": msg.arbitration_id, "data": data, "t_s": t_s, **extra})

    def _deliver(self, msg: can.Message) -> None:
        """Queue a frame that passed the rule; a frame held for a swap follows it."""
        self._ready.append(msg)
        if self._swap is not None:
            self._ready.append(self._swap)
            self._swap = None

    def _inject(self, msg: can.Message) -> None:
        if self.observe is not None:
            self.observe(msg)
        t_s = self.clock()
        spec = self.spec
        selected = self.ids is None or msg.arbitration_id in self.ids
        if not (selected and spec.active(t_s)):
            if selected and spec.repeat_p > 0.0:
                self._last_by_id[msg.arbitration_id] = msg  # what a stuck sender repeats
            self._deliver(msg)
            return
        rng = self._rng
        index = self._selected
        self._selected += 1
        # One draw per fault and frame, always in this order, so a seed gives the same
        # sequence of faults whatever the probabilities.
        drop = rng.random() < spec.drop_p
        flip = rng.random() < spec.bitflip_p
        duplicate = rng.random() < spec.duplicate_p
        reorder = rng.random() < spec.reorder_p
        repeat = self._rng_more.random() < spec.repeat_p
        delay = spec.delay_s > 0.0 and self._rng_more.random() < spec.delay_p
        if drop:
            self._report("drop", msg, t_s)
            return
        if spec.burst_n > 0 and index % spec.burst_every < spec.burst_n:
            self._report("burst", msg, t_s, index=index % spec.burst_every)
            return
        last = self._last_by_id.get(msg.arbitration_id)
        if repeat and last is not None:
            msg = copy.copy(last)
            self._report("repeat", msg, t_s)
        self._last_by_id[msg.arbitration_id] = msg
        if flip and msg.dlc > 0:
            n_bits = 8 * min(msg.dlc, len(msg.data))
            bits = sorted(rng.sample(range(n_bits), min(spec.bitflip_bits, n_bits)))
            data = bytearray(msg.data)
            for bit in bits:
                data[bit // 8] ^= 1 << (bit % 8)
            msg = copy.copy(msg)
            msg.data = data
            self._report("bitflip", msg, t_s, bits=bits)
        copies = [msg]
        if duplicate:
            copies.append(copy.copy(msg))
            self._report("duplicate", msg, t_s)
        if delay:
            for m in copies:
                self._delayed.append((t_s + spec.delay_s, m))
            self._report("delay", msg, t_s, delay_s=spec.delay_s)
            return
        if reorder and self._swap is None:
            self._swap = copies[0]
            self._report("reorder", msg, t_s)
            for m in copies[1:]:
                self._ready.append(m)
            return
        for m in copies:
            self._deliver(m)


def resolve_ids(spec: RxFaults, protocol: Protocol) -> frozenset[int] | None:
    """The arbitration IDs a rule selects: DBC names become their senders' IDs.

    Parameters
    ----------
    spec : RxFaults
        The rule; its ``ids`` hold message names or integer IDs.
    protocol : Protocol
        The machine protocol the names belong to.

    Returns
    -------
    frozenset of int or None
        ``None`` when the rule selects every frame.
    """
    if spec.ids is None:
        return None
    return frozenset(
        protocol.message(i).arbitration_id if isinstance(i, str) else int(i) for i in spec.ids
    )


def wrap_rx(
    bus: can.BusABC,
    rules: Collection[RxFaults],
    protocol: Protocol,
    on_fault: FaultCallback,
    *,
    clock: Callable[[], float],
    close_inner: bool,
    observe: Callable[[can.Message], None] | None = None,
) -> can.BusABC:
    """``bus`` with one :class:`FaultyBus` per rule, the first rule nearest the wire.

    Returns ``bus`` itself when there are no rules. Each rule draws from its own
    ``seed``. ``close_inner`` says whether shutting the result down also shuts
    ``bus`` down (whether the caller owns it).
    """
    wrapped = bus
    for n, rule in enumerate(rules):
        wrapped = FaultyBus(
            wrapped,
            rule,
            rule.seed,
            on_fault,
            clock=clock,
            ids=resolve_ids(rule, protocol),
            close_inner=close_inner if n == 0 else True,
            observe=observe if n == 0 else None,
        )
    return wrapped


# --------------------------------------------------------------------------- rogue entries


@dataclass(frozen=True)
class RogueSpec:
    """One ``[faults] rogue`` entry: an attack by the rogue node, or a node's silence.

    The rogue node (:mod:`can_bridge.rogue`) is a separate node on the bus. It reads
    the plant time from the sensor frames it hears (their ``Cycle``), so its windows
    are in plant time like every other fault's. Kinds:

    ``insert``
        valid-looking frames of ``message``: the right ID and layout, but no valid E2E
        protection (the CRC is computed with data ID ``data_id``, not the message's; its
        own alive counter). With ``source_address`` set, the frames come from that
        address instead of the genuine sender's. One right after each genuine frame of
        the message (``rate_hz``: more or fewer).
    ``masquerade``
        copies of each genuine frame of ``message`` with the command changed
        (``signals``), the genuine sender's source address and a valid CRC (the data ID
        is in the DBC), but not the sender's E2E counter state: ``counter = "copy"``
        re-uses the counter of the frame it has just heard, ``"own"`` counts on its own
        from 0, ``"next"`` predicts the sender's next counter and cycle (the full
        protocol: what plain E2E cannot tell from the genuine sender).
    ``replay``
        genuine frames of ``message`` sent back unchanged, each right after the genuine
        frame that came ``start_s - replay_from_s`` later (the bus played back with a
        fixed delay: it records from ``replay_from_s`` on).
    ``flood``
        a babbling idiot: frames with arbitration ID ``id`` (default 0, the highest
        priority) and ``dlc`` zero bytes, ``rate_hz`` frames per second of plant time
        (default: as many as the bus's declared bitrate carries), or as fast as the
        rogue can send with ``rate_hz = "max"`` (wall clock).
    ``silence``
        ``node`` (``controller`` or ``bridge``) sends nothing in the window: its frames
        are dropped on its transmit path (:class:`SilentBus`), as if it had stopped.

    Attributes
    ----------
    kind : str
        One of :data:`ROGUE_KINDS`.
    start_s, stop_s : float, float or None
        Window of plant time; ``stop_s = None``: to the end of the run.
    rate_hz : float, "max" or None
        Frames per second of plant time (see the kinds); ``None``: the kind's default.
    message : str or None
        DBC message forged or replayed; ``None``: the plant's command message.
    source_address : int or None
        Source address of inserted frames; ``None``: the genuine sender's.
    signals : tuple of (str, float or str)
        Signal values of forged frames; by default the command signals at their DBC
        maximum (full stroke) and ``Mode`` ``ACTIVE``.
    counter : str
        Masquerade: one of :data:`COUNTER_POLICIES`.
    data_id : int or None
        Insert: the data ID its CRC is computed with; ``None``: the message's with
        every bit inverted.
    replay_from_s : float
        Replay: start of the recording, s; the frames sent are ``start_s -
        replay_from_s`` old.
    id : int
        Flood: the 29-bit arbitration ID.
    dlc : int
        Flood: data bytes per frame.
    node : str
        Silence: one of :data:`SILENT_NODES`.
    """

    kind: str
    start_s: float = 0.0
    stop_s: float | None = None
    rate_hz: float | str | None = None
    message: str | None = None
    source_address: int | None = None
    signals: tuple[tuple[str, float | str], ...] = ()
    counter: str = "copy"
    data_id: int | None = None
    replay_from_s: float = 0.0
    id: int = 0
    dlc: int = 8
    node: str = "controller"

    def active(self, t_s: float) -> bool:
        """Whether ``t_s`` is inside the window (with a tolerance of 1 ns)."""
        return t_s >= self.start_s - 1e-9 and (self.stop_s is None or t_s < self.stop_s - 1e-9)


def silences(rogue: Collection[RogueSpec], node: str) -> tuple[RogueSpec, ...]:
    """The ``silence`` entries of ``rogue`` that name ``node``."""
    return tuple(r for r in rogue if r.kind == "silence" and r.node == node)


class SilentBus(can.BusABC):
    """A bus that drops what its node sends inside the windows of ``silence`` entries.

    ``recv`` passes through: the node still hears the bus, it only goes quiet.
    Every frame not sent is reported as ``on_fault("silence", {"id", "data", "t_s"})``.

    Parameters
    ----------
    bus : can.BusABC
        The bus the node uses (possibly a :class:`FaultyBus`).
    specs : collection of RogueSpec
        The node's ``silence`` entries.
    on_fault : callable
        As for :class:`FaultyBus`.
    clock : callable
        The node's time, s.
    close_inner : bool
        Whether :meth:`shutdown` also shuts the wrapped bus down.
    observe : callable, optional
        Called with every frame received (a clock that reads the time from the
        frames, when no :class:`FaultyBus` below does it already).
    """

    def __init__(
        self,
        bus: can.BusABC,
        specs: Collection[RogueSpec],
        on_fault: FaultCallback,
        *,
        clock: Callable[[], float],
        close_inner: bool = True,
        observe: Callable[[can.Message], None] | None = None,
    ) -> None:
        self.inner = bus
        self.specs = tuple(specs)
        self.on_fault = on_fault
        self.clock = clock
        self.close_inner = close_inner
        self.observe = observe
        self.muted = 0
        self.channel_info = f"silent({getattr(bus, 'channel_info', '?')})"
        super().__init__(channel=getattr(bus, "channel", None))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send, unless the node is silent now."""
        t_s = self.clock()
        if any(s.active(t_s) for s in self.specs):
            self.muted += 1
            data = bytes(msg.data).hex()
            self.on_fault("silence", {"id": msg.arbitration_id, "data": data, "t_s": t_s})
            return
        self.inner.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """Receive from the wrapped bus, unchanged."""
        msg = self.inner.recv(timeout)
        if msg is not None and self.observe is not None:
            self.observe(msg)
        return msg

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True

    def shutdown(self) -> None:
        """Shut down (and the wrapped bus too, if ``close_inner``)."""
        if self.close_inner:
            self.inner.shutdown()
        super().shutdown()


def mute_tx(
    bus: can.BusABC,
    specs: Collection[RogueSpec],
    on_fault: FaultCallback,
    *,
    clock: Callable[[], float],
    close_inner: bool,
    observe: Callable[[can.Message], None] | None = None,
) -> can.BusABC:
    """``bus`` wrapped in a :class:`SilentBus` for ``specs``, or ``bus`` itself if none.

    ``close_inner`` says whether shutting the result down also shuts ``bus`` down;
    ``observe`` sees every frame received (see :class:`SilentBus`).
    """
    if not specs:
        return bus
    return SilentBus(bus, specs, on_fault, clock=clock, close_inner=close_inner, observe=observe)
