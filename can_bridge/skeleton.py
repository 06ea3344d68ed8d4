"""The one node skeleton: everything a node on the bus does around its own loop.

Each node (the bridge, the controller, the rogue node) supplies its loop: an object
with ``run()`` and a thread-safe ``stop()``, whose per-cycle work is its own. The
skeleton is written once (ros2_control's controller manager owns the loop; each
controller supplies ``update``):

- :class:`NodeIO` opens the node's bus from python-can configuration (CAN FD when its
  protocol is), wraps the receive path in the scenario's fault rules and the
  transmit path in its silences (:mod:`can_bridge.busfaults`), each injected fault
  recorded as a ``fault_injected`` event at the node's plant time, opens its trace,
  records metadata and, at the end, its summary, and tears it all down in order;
- :class:`LateClock` and :class:`SensorCycleClock` are the fault clocks: the plant
  time of a node built after its bus, or read from the sensor frames on the wire;
- :func:`node_main` is each node's command-line ``main``: ``--debug``, logging, one
  ``error:`` line (or the traceback with ``--debug``), exit 130 on Ctrl-C; a node's
  ``run`` takes :func:`~can_bridge.bus.stop_on_sigterm`'s ``on_ready``, so SIGTERM stops
  it and it still finishes its trace.

It imports neither node, so both sides use it.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable, Collection, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, Literal, Protocol

import can

from can_bridge.bus import BusConfig, close_node_io, open_bus
from can_bridge.busfaults import RogueSpec, RxFaults, mute_tx, wrap_rx
from can_bridge.protocol.frames import CycleUnwrap, from_can_message
from can_bridge.rt import tick_ns
from can_bridge.trace import TraceWriter
from hilcan.errors import HilcanError

if TYPE_CHECKING:
    from can_bridge.protocol import Protocol as BusProtocol

__all__ = ["FaultClock", "LateClock", "NodeIO", "SensorCycleClock", "node_main"]

log = logging.getLogger(__name__)


class FaultClock(Protocol):
    """The plant time a node's fault wrappers work in."""

    def __call__(self) -> float:
        """Plant time now, s (fault windows)."""
        ...

    def now_ns(self) -> int | None:
        """Trace time of a ``fault_injected`` event now (None: not recorded)."""
        ...


class LateClock:
    """The plant time of a node that is built after its bus (the bridge: its FMU opens
    inside the run): 0 s, and no event time, until :meth:`attach`.

    Parameters
    ----------
    dt_s : float
        The node's tick, s.
    """

    observe = None  # it reads the node, not the wire

    def __init__(self, dt_s: float) -> None:
        self.dt_s = dt_s
        self.node: Any = None

    def attach(self, node: Any) -> None:
        """From now on, the time of ``node`` (its ``tick`` and ``now_ns()``)."""
        self.node = node

    def __call__(self) -> float:
        """The node's plant time, s."""
        return self.node.tick * self.dt_s if self.node is not None else 0.0

    def now_ns(self) -> int | None:
        """The node's trace time, or None before it is built."""
        return None if self.node is None else int(self.node.now_ns())


class SensorCycleClock:
    """Plant time read from the sensor frames on the wire, before any injected fault.

    The ``Cycle`` of each valid sensor frame is unwrapped (:class:`CycleUnwrap`)
    into a tick counted from the first one seen. It is the controller side's clock
    for fault windows and ``fault_injected`` time stamps: the controller's own tick
    stops while its sensor frames are lost, this one does not.

    Parameters
    ----------
    protocol : Protocol
        The machine's protocol (to decode the frames).
    dt_s : float
        The tick, s.
    sensor_messages : tuple of str
        The messages that carry the sensors' ``Cycle``.
    """

    def __init__(self, protocol: BusProtocol, dt_s: float, sensor_messages: Sequence[str]) -> None:
        self.protocol = protocol
        self.dt_s = dt_s
        self.sensor_messages = tuple(sensor_messages)
        self._cycles = CycleUnwrap()

    @property
    def tick(self) -> int:
        """The newest sensor cycle's tick (0 before the first)."""
        return self._cycles.tick or 0

    def observe(self, msg: can.Message) -> None:
        """Advance on a valid sensor frame of a new cycle."""
        frame = from_can_message(msg)
        if frame is None:
            return
        result = self.protocol.decode(*frame)
        if not result.ok or result.message not in self.sensor_messages:
            return
        self._cycles.update(int(result.signals["Cycle"]))

    def __call__(self) -> float:
        """The time of the newest sensor cycle, s."""
        return self.tick * self.dt_s

    def now_ns(self) -> int:
        """The trace time of the newest sensor cycle."""
        return tick_ns(self.tick, self.dt_s)


class NodeIO:
    """A node's bus (fault wrappers around it) and trace, for the length of one run.

    A context manager: on exit the trace is closed, then the bus the node used is
    shut down (a wrapper shuts down the bus it wraps when that one is owned: opened
    here from a :class:`~can_bridge.bus.BusConfig`).

    Parameters
    ----------
    bus : can.BusABC or BusConfig
        An open bus (not owned), or the configuration to open one from.
    protocol : Protocol
        The machine's protocol: CAN FD or not, the message names of fault rules.
    trace_path : Path or None
        Where to write the node's MCAP trace (None: no trace).
    node : str
        The node's name (log lines).
    mode : str or None
        ``"lockstep"``/``"realtime"``: the trace is set up for that mode
        (:meth:`~can_bridge.trace.TraceWriter.for_mode`); None: a plain writer.
    rx_rules : collection of RxFaults
        Fault rules on the node's receive path, the first nearest the wire.
    silences : collection of RogueSpec
        The ``silence`` entries that mute this node's transmit path.
    clock : FaultClock or None
        The plant time of the fault windows and events (needed with rules or silences);
        its ``observe``, if any, sees every frame off the wire before a fault.
    timing : callable or None
        ``timing(bus, trace, owns_bus)`` returns the bus on the wire model (the bus's own
        timing, :mod:`can_bridge.timedbus`) that the fault wrappers then wrap, or ``bus``;
        it shuts ``bus`` down with itself when ``owns_bus``.
    fault_listener : callable or None
        ``fault_listener(kind, detail)`` hears every injected fault too (the wire model:
        a lost frame was signalled by an error frame).
    trace_writer : {"process", "thread"}
        The writer of a ``mode`` trace (:meth:`~can_bridge.trace.TraceWriter.for_mode`).
    """

    def __init__(
        self,
        bus: can.BusABC | BusConfig,
        protocol: BusProtocol,
        trace_path: Path | None,
        *,
        node: str,
        mode: str | None = None,
        rx_rules: Collection[RxFaults] = (),
        silences: Collection[RogueSpec] = (),
        clock: FaultClock | None = None,
        timing: Callable[[can.BusABC, TraceWriter | None, bool], can.BusABC] | None = None,
        fault_listener: Callable[[str, dict[str, object]], None] | None = None,
        trace_writer: Literal["thread", "process"] = "process",
    ) -> None:
        self.node = node
        self.owns_bus = isinstance(bus, BusConfig)
        fd = getattr(protocol, "data_bitrate", None) is not None
        self.raw_bus = open_bus(bus, fd=fd) if isinstance(bus, BusConfig) else bus
        self.trace: TraceWriter | None = None
        self.bus = self.raw_bus
        self._base = self.raw_bus  # what the fault wrappers wrap: the bus, or its wire model
        self._fault_listener = fault_listener
        try:
            if trace_path:
                self.trace = (
                    TraceWriter(trace_path, profile="hilcan")
                    if mode is None
                    else TraceWriter.for_mode(
                        trace_path, mode, profile="hilcan", writer=trace_writer
                    )
                )
            if timing is not None:
                self._base = self.bus = timing(self.raw_bus, self.trace, self.owns_bus)
            if rx_rules or silences:
                if clock is None:
                    raise ValueError("fault rules need a clock")
                self.bus = self._wrap(protocol, rx_rules, silences, clock)
        except BaseException:
            self.close()
            raise

    def _wrap(
        self,
        protocol: BusProtocol,
        rx_rules: Collection[RxFaults],
        silences: Collection[RogueSpec],
        clock: FaultClock,
    ) -> can.BusABC:
        observe = getattr(clock, "observe", None)
        base = self._base
        owned = self.owns_bus or base is not self.raw_bus
        node_bus = wrap_rx(
            base,
            rx_rules,
            protocol,
            self._on_fault(clock),
            clock=clock,
            close_inner=owned,
            observe=observe,
        )
        return mute_tx(  # [faults] rogue silence entries: this node sends nothing
            node_bus,
            silences,
            self._on_fault(clock),
            clock=clock,
            close_inner=owned or node_bus is not base,
            observe=observe if node_bus is base else None,  # else wrap_rx observes
        )

    def _on_fault(self, clock: FaultClock) -> Callable[[str, dict[str, object]], None]:
        def on_fault(kind: str, detail: dict[str, object]) -> None:
            log.debug("%s fault %s %s", self.node, kind, detail)
            if self._fault_listener is not None:
                self._fault_listener(kind, detail)
            t_ns = clock.now_ns()
            if self.trace is not None and t_ns is not None:
                self.trace.event(t_ns, "fault_injected", {"fault": kind, **detail})

        return on_fault

    # ---- records --------------------------------------------------------------------

    def metadata(self, name: str, values: Mapping[str, str]) -> None:
        """A metadata record in the node's trace (none without a trace)."""
        if self.trace is not None:
            self.trace.metadata(name, dict(values))

    def attach(self, name: str, data: bytes, media_type: str) -> None:
        """An attachment in the node's trace (none without a trace)."""
        if self.trace is not None:
            self.trace.attach(name, data, media_type)

    def summary(
        self, name: str, stats: Mapping[str, object], *, trace_dropped: bool = True
    ) -> None:
        """The node's statistics as its ``<name>`` metadata record, as JSON
        (``trace_dropped``: with the records the trace dropped)."""
        if self.trace is not None:
            values = {**stats, "trace_dropped": self.trace.dropped} if trace_dropped else stats
            self.trace.metadata(name, {"json": json.dumps(values)})

    # ---- teardown ---------------------------------------------------------------------

    def close(self) -> None:
        """Close the trace, then shut down the bus the node used."""
        close_node_io(self.trace, self.bus, self.raw_bus, self.owns_bus)

    def __enter__(self) -> NodeIO:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def node_main(
    parser: argparse.ArgumentParser,
    run: Callable[[argparse.Namespace], int],
    argv: list[str] | None = None,
) -> int:
    """A node's command-line ``main``: parse ``argv`` (``--debug`` added), configure
    logging, call ``run(args)``.

    Returns
    -------
    int
        ``run``'s exit code; 1 after one ``error:`` line on stderr for a
        :class:`~hilcan.errors.HilcanError` (re-raised with ``--debug``); 130 on Ctrl-C.
    """
    parser.add_argument("--debug", action="store_true", help="log debug lines; raise errors")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.debug else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return run(args)
    except KeyboardInterrupt:
        return 130
    except HilcanError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 1
