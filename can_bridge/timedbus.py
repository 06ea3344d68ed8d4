"""Lockstep with the bus's own timing: the wire model in plant time, on the bridge's side.

In lockstep the controller is event-driven: it answers a complete sensor set as soon as
it has read it, and keeps no clock of its own (its time is the sensors' cycle counter).
Plant time belongs to the bridge alone, so the bridge is where the bus is played:
:class:`TimedBus` wraps the bridge's bus and puts every frame on a :class:`~can_bridge.wire.Wire`
at the plant time it would be handed to a CAN controller —

- a frame the bridge sends in cycle k is ready at ``t_k``;
- the controller's command answering cycle k is ready when the last sensor frame of that
  cycle has arrived (the controller's computation takes no plant time, as in lockstep
  without timing); the controller's other frames, which it sends right after a command,
  are ready at the same instant.

The bridge then applies the command at its arrival, mid-step (see
:meth:`can_bridge.node.Bridge`'s timed step). Nothing depends on the wall clock: the frames
are the same and come in the same order in every run, so two runs give the same trace.
Frames are passed on to and from the wrapped bus at once; only their plant times are
modelled. Frames the bridge's receive faults drop or corrupt are followed on the wire by an
error frame (:meth:`TimedBus.fault`), as a receiver's error frame would.

This works the same across two processes: the controller is unchanged. Every frame the
bridge receives is taken as a frame of the controller's (a rogue node's too, ready with the
controller's reaction).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from collections import Counter, deque
from collections.abc import Callable, Collection

import can

from can_bridge.protocol import Protocol
from can_bridge.protocol.frames import from_can_message
from can_bridge.trace import TraceWriter
from can_bridge.wire import (
    WIRE_SCHEMA,
    WIRE_TOPIC,
    Timing,
    Traffic,
    Wire,
    WireFrame,
    latency_table,
    unstuffed_load,
    wire_record,
    worst_case_load,
)

log = logging.getLogger(__name__)

#: Received frames kept for :meth:`TimedBus.arrival` (a fault may hold one a while).
_KEEP_RECEIVED = 64
#: Frames sent that are remembered to recognise their echo (a bus echoes within a cycle).
_KEEP_OWN = 256


@dataclasses.dataclass(frozen=True)
class BusTiming:
    """``[bus]`` of a scenario: the wire model in lockstep (off by default).

    Attributes
    ----------
    timing : str
        ``off`` (a frame arrives the instant it is sent: the ideal bus of the papers),
        ``exact`` (each frame's stuffed bit stream) or ``worst`` (worst-case stuffing).
    bitrate : int or None
        Nominal bit/s; ``None``: the DBC's declared ``Baudrate``.
    data_bitrate : int or None
        CAN FD data-phase bit/s; ``None``: the DBC's.
    """

    timing: str = "off"
    bitrate: int | None = None
    data_bitrate: int | None = None

    @property
    def enabled(self) -> bool:
        """Whether the wire model runs."""
        return self.timing != "off"


#: The values ``[bus] timing`` takes.
TIMINGS = ("off", *(t.value for t in Timing))


def parse_bus_timing(table: dict[str, object]) -> tuple[BusTiming, list[tuple[str, str]]]:
    """Check a scenario's ``[bus]`` table.

    Parameters
    ----------
    table : dict
        The TOML table.

    Returns
    -------
    tuple
        The spec (defaults where a key is wrong) and ``[(key, problem), ...]``.
    """
    problems: list[tuple[str, str]] = []
    values: dict[str, object] = {}
    for key, value in table.items():
        if key == "timing":
            if value not in TIMINGS:
                problems.append((key, f"{value!r}: one of {', '.join(TIMINGS)}"))
            else:
                values[key] = value
        elif key in ("bitrate", "data_bitrate"):
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                problems.append((key, f"{value!r}: a positive whole number of bit/s"))
            else:
                values[key] = value
        else:
            problems.append((key, "unknown key (known: timing, bitrate, data_bitrate)"))
    return BusTiming(**values), problems  # type: ignore[arg-type]


def add_bus_timing_arguments(parser: argparse.ArgumentParser) -> None:
    """``--bus-timing`` and ``--bus-bitrate``: the wire model in lockstep (``[bus]``)."""
    parser.add_argument(
        "--bus-timing",
        nargs="?",
        const="exact",
        choices=TIMINGS,
        help="frames take their bit time at the bitrate and arbitration decides their order: "
        "in plant time (lockstep) or paced on the wall clock (realtime); exact stuffing by "
        "default, or worst; off: the ideal bus",
    )
    parser.add_argument(
        "--bus-bitrate", type=int, metavar="BIT_S", help="the wire model's bitrate (default DBC)"
    )


def bitrates(spec: BusTiming, protocol: Protocol) -> tuple[int, int | None]:
    """The nominal and data bitrates the wire runs at: the scenario's, else the DBC's."""
    data = getattr(protocol, "data_bitrate", None)
    return spec.bitrate or protocol.bitrate, spec.data_bitrate or data


def run_traffic(
    protocol: Protocol,
    dt_s: float,
    sensors: Collection[str],
    command: str,
    periodic: dict[str, float],
) -> list[Traffic]:
    """The messages of a run on the bus: the sensor set and the command every tick, and
    the status messages at their own periods.

    Parameters
    ----------
    protocol : Protocol
        The machine's protocol.
    dt_s : float
        The tick, s.
    sensors : collection of str
        The sensor messages (one each per tick).
    command : str
        The command message (one per tick).
    periodic : dict
        Other messages and their periods, s.
    """
    out = []
    for name, period in [*((s, dt_s) for s in sensors), (command, dt_s), *periodic.items()]:
        spec = protocol.message(name)
        out.append(
            Traffic(name, spec.arbitration_id, spec.dlc, period, bool(spec.db_message.is_fd))
        )
    return out


def fit_problem(
    traffic: Collection[Traffic], bitrate: int, data_bitrate: int | None, rate_hz: float
) -> str | None:
    """A sentence when the traffic cannot fit the bitrate (worst-case load above 100 %).

    Returns
    -------
    str or None
        What does not fit and what bitrate would, or ``None`` when it fits.
    """
    load = worst_case_load(traffic, bitrate, data_bitrate)
    if load <= 1.0:
        return None
    need = next(
        (r for r in (125_000, 250_000, 500_000, 1_000_000) if worst_case_load(traffic, r) <= 1),
        None,
    )
    hint = f"; {need / 1000:g} kbit/s would carry it" if need else ""
    best = unstuffed_load(traffic, bitrate, data_bitrate)
    if best > 1.0:
        verdict = "cannot carry this run"
        outcome = "the queue of frames will grow for the whole run"
    else:
        verdict = "may not carry this run"
        outcome = (
            f"without stuff bits they need {best:.0%}: whether the queue grows depends on "
            "the frames' own stuffing"
        )
    return (
        f"the bus {verdict}: its {len(traffic)} messages (the loop's at {rate_hz:g} Hz) need "
        f"{load:.0%} of {bitrate / 1000:g} kbit/s (worst case){hint}; {outcome}"
    )


class TimedBus(can.BusABC):
    """The bridge's bus with the frames' plant times played on a wire model.

    Parameters
    ----------
    bus : can.BusABC
        The bus to wrap (frames pass to and from it unchanged, at once).
    wire : Wire
        The wire model.
    clock_ns : callable
        The bridge's plant time, ns (the start of the cycle being run).
    sensor_ids : collection of int
        The bridge's sensor frames: a set of them, complete, is what the controller answers.
    command_id : int
        The command frame (its arrival starts the controller's reaction in this cycle).
    close_inner : bool
        Whether :meth:`shutdown` shuts the wrapped bus down too.
    """

    def __init__(
        self,
        bus: can.BusABC,
        wire: Wire,
        clock_ns: Callable[[], int],
        sensor_ids: Collection[int],
        command_id: int,
        *,
        close_inner: bool = False,
    ) -> None:
        self.inner = bus
        self.wire = wire
        self.clock_ns = clock_ns
        self.sensor_ids = frozenset(sensor_ids)
        self.command_id = command_id
        self.close_inner = close_inner
        self._sets: dict[int, list[WireFrame]] = {}  # cycle start ns -> its sensor frames
        self._reaction_to: list[WireFrame] = []  # the sensor set the controller answers
        self._received: deque[tuple[int, bytes, WireFrame]] = deque(maxlen=_KEEP_RECEIVED)
        # frames sent and not yet seen again: a bus that echoes them returns each once
        self._own: Counter[tuple[int, bytes]] = Counter()
        self._own_order: deque[tuple[int, bytes]] = deque()
        self.channel_info = f"timed({getattr(bus, 'channel_info', '?')})"
        super().__init__(channel=getattr(bus, "channel", None))

    # ---- the bus interface

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send through the wrapped bus; queue the frame on the wire at the cycle's start."""
        self.inner.send(msg, timeout)
        key = (msg.arbitration_id, bytes(msg.data))
        self._own[key] += 1
        self._own_order.append(key)
        if len(self._own_order) > _KEEP_OWN:  # a bus that does not echo: forget the oldest
            old = self._own_order.popleft()
            if self._own[old] > 0:
                self._own[old] -= 1
            if self._own[old] <= 0:
                del self._own[old]
        t_ns = self.clock_ns()
        frame = self.wire.queue(
            t_ns, msg.arbitration_id, bytes(msg.data), node="bridge", fd=msg.is_fd
        )
        if msg.arbitration_id in self.sensor_ids:
            self._sets.setdefault(t_ns, []).append(frame)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame from the wrapped bus, queued on the wire when it was ready."""
        msg = self.inner.recv(timeout)
        if msg is None or from_can_message(msg) is None:
            return msg
        key = (msg.arbitration_id, bytes(msg.data))
        if self._own.get(key, 0) > 0:  # our own frame, echoed (udp_multicast loops back)
            self._own[key] -= 1
            return msg
        if msg.arbitration_id == self.command_id:
            self._reaction_to = self._sets.get(self.clock_ns(), [])
            for old in [t for t in self._sets if t < self.clock_ns()]:
                del self._sets[old]
        frame = self.wire.queue(
            self.clock_ns(),
            msg.arbitration_id,
            bytes(msg.data),
            node="controller",
            fd=msg.is_fd,
            after=self._reaction_to,
        )
        self._received.append((msg.arbitration_id, bytes(msg.data), frame))
        return msg

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True

    def shutdown(self) -> None:
        """Shut down (and the wrapped bus too, if ``close_inner``)."""
        if self.close_inner:
            self.inner.shutdown()
        super().shutdown()

    # ---- plant times

    def arrival(self, msg: can.Message) -> WireFrame | None:
        """The modelled frame of a received message (matched by identifier and payload;
        the latest such), or ``None``: its arrival is ``end_ns`` once the bus carried it.

        Parameters
        ----------
        msg : can.Message
            A frame :meth:`recv` returned.
        """
        key = (msg.arbitration_id, bytes(msg.data))
        for arb_id, data, frame in reversed(self._received):
            if (arb_id, data) == key:
                return frame
        return None

    def fault(self, kind: str, arb_id: int) -> None:
        """A receive fault hit the last frame of ``arb_id``: a lost or corrupted frame is
        one a receiver signalled with an error frame, which takes its bits on the bus."""
        if kind not in ("drop", "burst", "bitflip"):
            return
        for frame_id, _, frame in reversed(self._received):
            if frame_id == arb_id:
                self.wire.corrupt(frame)
                return

    def finish(self) -> None:
        """Carry every frame still queued (at the end of a run)."""
        self.wire.drain()


class WireLog:
    """What the wire carried in a run: each frame to the trace (:data:`~can_bridge.wire.WIRE_TOPIC`)
    and the run's per-message latency and measured load for its summary.

    Parameters
    ----------
    protocol : Protocol
        Names the frames.
    trace : TraceWriter or None
        Where each frame's record goes (at its arrival, plant time).
    """

    def __init__(self, protocol: Protocol, trace: TraceWriter | None) -> None:
        self.protocol = protocol
        self.trace = trace
        self.records: list[dict[str, object]] = []
        self._names: dict[int, str] = {}

    def name(self, arb_id: int) -> str:
        """The DBC name of a frame (its identifier in hex when it is not in the DBC)."""
        name = self._names.get(arb_id)
        if name is None:
            spec = self.protocol.lookup(arb_id).spec
            name = spec.name if spec is not None else f"0x{arb_id:08X}"
            self._names[arb_id] = name
        return name

    def __call__(self, frame: WireFrame) -> None:
        record = wire_record(frame, self.name(frame.arb_id))
        self.records.append(record)
        if self.trace is not None:
            self.trace.record(frame.end_ns, WIRE_TOPIC, record, WIRE_SCHEMA)

    def summary(self, wire: Wire, duration_ns: int) -> dict[str, object]:
        """Per-message latency (queueing + wire, µs), measured load, largest backlog."""
        return {
            "timing": str(wire.timing),
            "bitrate": wire.bitrate,
            "data_bitrate": wire.data_bitrate,
            "frames": len(self.records),
            "load": wire.busy_ns / duration_ns if duration_ns > 0 else 0.0,
            "max_backlog": max((int(r["backlog"]) for r in self.records), default=0),  # type: ignore[call-overload]
            "latency_us": latency_table(self.records),
        }


def timed_bus(
    bus: can.BusABC,
    spec: BusTiming,
    protocol: Protocol,
    sensors: Collection[str],
    command: str,
    clock_ns: Callable[[], int],
    trace: TraceWriter | None,
) -> tuple[TimedBus, WireLog]:
    """The bridge's bus with the wire model of ``spec`` (see :class:`TimedBus`).

    Parameters
    ----------
    bus : can.BusABC
        The bridge's open bus (not shut down by the wrapper).
    spec : BusTiming
        The scenario's ``[bus]``.
    protocol : Protocol
        The machine's protocol (bitrates when ``spec`` gives none, frame names).
    sensors : collection of str
        The bridge's sensor messages.
    command : str
        The command message.
    clock_ns : callable
        The bridge's plant time, ns.
    trace : TraceWriter or None
        Where the wire's records go.
    """
    nominal, data = bitrates(spec, protocol)
    log_ = WireLog(protocol, trace)
    wire = Wire(nominal, data, spec.timing, on_done=log_)
    timed = TimedBus(
        bus,
        wire,
        clock_ns,
        [protocol.message(s).arbitration_id for s in sensors],
        protocol.message(command).arbitration_id,
    )
    return timed, log_
