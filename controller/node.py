"""The controller node: closes the loop over CAN, read → update → write.

It knows only the machine's protocol (DBC) and a bus opened from python-can
configuration; nothing tells it whether the frames come from the hilcan bridge
or from the excavator's own ECUs.

- **read**: collect the sensor messages of one cycle (same ``Cycle`` value),
  each passing its E2E check;
- **update**: run the machine's control program (a
  :class:`~controller.app.ControlApp`) once on that complete set; time is the
  controller's own tick (counted from the sensors' cycle counter);
- **write**: answer with the app's command message echoing the cycle (or, for an app
  whose command takes several frames, every frame of its command set, each echoing the
  cycle; the valve ECU applies the set only whole).

Missing or invalid sensor frames give neutral commands and a fault state
(the app's status message); a complete, valid set brings it back.

Realtime overload: the node never queues. Each time it wakes it drains every
pending frame without blocking, checks them in order (so the E2E counters stay
in step), and acts only on the newest complete sensor set among them; older
sets are skipped and counted (skip-and-count, as ros2_control does). The work
of each cycle, from the first frame read to the command sent, is measured.
Lockstep handles frame by frame, as they come (a lockstep bridge never sends
ahead of the answer it waits for).
"""

from __future__ import annotations

import enum
import logging
import math
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import can

from can_bridge.protocol import Protocol, RxStatus
from can_bridge.protocol.frames import (
    SENSORS_VALID,
    CycleUnwrap,
    frame_sender,
    from_can_message,
)
from can_bridge.protocol.secoc import signed_sets
from can_bridge.rt import CycleCost, UnknownFrames, realtime_section, tick_ns
from can_bridge.trace import INTERNALS_TOPIC, TraceWriter
from controller.app import ControlApp

log = logging.getLogger(__name__)

STATUS_EVERY_S = 0.1
#: Realtime: the controller side of each cycle's timeline (``time.monotonic_ns()``,
#: one clock for every process on the host): the set read, the law done, the
#: command handed to the bus (its last frame); ``cycle`` is the sensors' cycle counter it echoes.
TIMELINE_TOPIC = "/controller/timeline"
_TIMELINE_SCHEMA = {
    "cycle": "integer",
    "sensors_rx_ns": "integer",
    "law_done_ns": "integer",
    "command_sent_ns": "integer",
}
#: Realtime: at most this many frames are drained at once (a flood cannot hold a cycle).
MAX_DRAIN = 1024
#: Realtime, where the bus can poll (:class:`~can_bridge.rawudp.RawUdpMulticastBus`'s
#: ``spin_s``): the controller sleeps until this long before its next sensor set is due (the
#: last set's arrival + one period), then polls the bus for it, so that the set is read by a
#: core already awake: a core woken from idle costs a virtual machine 50–150 µs, and more
#: after the longer idle of a slower rate.
SET_SPIN_BEFORE_S = 0.0002
#: ... polling until this long after the set was due; then it sleeps again.
SET_SPIN_AFTER_S = 0.0003


class Status(enum.StrEnum):
    """Result of one read → update → write cycle (ros2_control style)."""

    OK = "ok"
    FAULT = "fault"


@dataclass
class ControllerStats:
    cycles: int = 0
    neutral_commands: int = 0
    faults: int = 0
    drops: Counter[str] = field(default_factory=Counter)
    lost_cycles: int = 0
    sets_skipped: int = 0  # realtime: complete sets a newer one overtook before the law ran
    cost: CycleCost = field(default_factory=CycleCost)  # realtime: each cycle's work
    rt: dict[str, object] = field(default_factory=dict)  # realtime: what the section obtained

    def as_dict(self) -> dict[str, object]:
        return {
            "cycles": self.cycles,
            "neutral_commands": self.neutral_commands,
            "fault_entries": self.faults,
            "frames_dropped": dict(self.drops),
            "lost_cycles": self.lost_cycles,
            "sets_skipped": self.sets_skipped,
            "cycle_cost_p50_s": self.cost.quantile_s(0.5),
            "cycle_cost_p99_s": self.cost.quantile_s(0.99),
            "rt": dict(self.rt),
        }


class ControllerNode:
    """The CAN side of the controller around a pure control law.

    Parameters
    ----------
    protocol:
        The machine protocol.
    bus:
        An open python-can bus (not owned).
    app:
        The machine's control program: its messages and one step per cycle.
    dt_s:
        Cycle period (must match the sensors' cycle time).
    sensor_timeout_s:
        Wall-clock time without a complete valid sensor set before the
        controller declares a fault and sends neutral commands.
    max_cycles:
        Stop after this many control cycles (``None``: until :meth:`stop`).
    realtime:
        The bridge paces to the wall clock: drain, act on the newest set, skip
        and count the older ones, and run under :func:`~can_bridge.rt.realtime_section`.
    rt_priority:
        Realtime only: SCHED_FIFO priority to ask for (``None``: default scheduler).
    """

    def __init__(
        self,
        protocol: Protocol,
        bus: can.BusABC,
        app: ControlApp,
        *,
        dt_s: float,
        sensor_timeout_s: float = 0.05,
        max_cycles: int | None = None,
        trace: TraceWriter | None = None,
        node_name: str = "controller",
        idle_exit_s: float | None = None,
        realtime: bool = False,
        rt_priority: int | None = None,
    ) -> None:
        self.protocol = protocol
        self.bus = bus
        self._send_frame = frame_sender(bus)
        self.app = app
        self._app_messages = tuple(app.sensor_messages)
        # SecOC profile: a set is complete only with its authenticator (none when plain)
        self._set_auth = signed_sets(protocol, self._app_messages)
        self._sensor_messages = (*self._app_messages, *self._set_auth)
        self.dt_s = dt_s
        self.sensor_timeout_s = sensor_timeout_s
        self.max_cycles = max_cycles
        self.trace = trace
        self.node = node_name
        self.idle_exit_s = idle_exit_s
        self.stats = ControllerStats()
        self.status = Status.OK
        self.fault_reason = "NONE"
        self.tick = -1  # controller time: ticks of dt since the first complete set
        self._last_cycle: int | None = None
        self._cycles = CycleUnwrap(first_tick=0, repeat_is_wrap=True)
        self._consumed = (*self._sensor_messages, app.actuator_status_message)
        self._receivers = protocol.receivers(list(self._consumed))
        # the command set: the app's command message, or its command_messages (several
        # frames per cycle), each with its own signals
        # per command frame: its sender and (signal, DBC minimum, maximum) of its signals
        names = tuple(getattr(app, "command_messages", None) or (app.command_message,))
        self._command_fields = [
            (
                sender,
                [
                    (s, *sender.spec.signal_range(s)[:2])
                    for s in sender.spec.payload_signals
                    if s not in ("Mode", "CycleEcho")
                ],
            )
            for sender in (protocol.sender(name) for name in names)
        ]
        self._command_signals = [s for _, fields in self._command_fields for s, _, _ in fields]
        self._status_sender = protocol.sender(app.status_message)
        self._pending: dict[int, dict[str, dict[str, float]]] = {}
        self._bad_since_set = False
        self._stop = threading.Event()
        self._last_set_wall = time.monotonic()
        self._last_neutral_wall = 0.0
        self._status_every = max(1, round(STATUS_EVERY_S / dt_s))
        self.realtime = realtime
        self.rt_priority = rt_priority
        self._timeline = realtime and trace is not None  # the per-cycle timeline is recorded
        self._polls = realtime and hasattr(bus, "spin_s")  # polls for its sets (_recv_set)
        self._period_ns = round(dt_s * 1e9)
        self._next_set_ns = 0  # realtime: when the next sensor set is due (monotonic; 0: unknown)
        self._sensor_ids = {protocol.message(m).arbitration_id for m in self._sensor_messages}
        self._later: Counter[int] = Counter()  # sensor frames still waiting in this batch
        # a complete set held back to the end of its batch: (cycle, parts, read at ns)
        self._deferred: tuple[int, dict[str, dict[str, float]] | None, int] | None = None
        # realtime cycle cost: thread CPU time spent on each cycle's frames so far, the
        # cycle of the sensor frame being handled, and the cycle acted on while handling it
        self._set_cpu: dict[int, int] = {}
        self._frame_cycle: int | None = None
        self._acted: int | None = None
        self._sent_ns = 0  # when the last frame sent was handed to the bus (monotonic)
        self._frame_rx_ns = 0  # realtime: when the frame being handled was read (monotonic)
        self._set_rx_ns = 0  # realtime: when the frame completing the set acted on was read
        self._t_ns = 0  # trace time: the controller's tick's (set where the tick advances)
        # realtime: the received frames' trace records (a frame's id and data, or a set's
        # decoded signals), held until the batch's command is out (_flush_rx_trace), so the
        # trace calls are not in the command's latency; None: written at once (lockstep)
        self._rx_log: list[tuple[str, int, object, object]] | None = (
            [] if realtime and trace is not None else None
        )
        # our own frames, echoed back by buses that loop them (udp_multicast): skipped first
        self._own_ids = {
            spec.arbitration_id for spec in protocol.messages if spec.sender == "CONTROLLER"
        }
        self._unknown = UnknownFrames(
            (lambda t, d: trace.event(t, "unknown_frames", d)) if trace is not None else None
        )

    def stop(self) -> None:
        self._stop.set()

    # ---- write --------------------------------------------------------------

    def _send(self, arb_id: int, data: bytes) -> None:
        self._sent_ns = time.monotonic_ns()  # handed to the bus: before the peer can read it
        self._send_frame(arb_id, data)
        if self.trace is not None:
            self.trace.frame(self._t_ns, arb_id, data, "tx", self.node)

    def _send_command(self, cycle: int, command: dict[str, float] | None) -> None:
        """The command answering ``cycle`` (every frame of the command set): the app's
        values clamped to their DBC ranges, or NEUTRAL (zeros) when there are none or
        one is not finite."""
        neutral = command is None
        if command is not None:
            isfinite = math.isfinite
            for s in self._command_signals:
                if not isfinite(command[s]):
                    neutral = True
                    break
        if neutral:
            self.stats.neutral_commands += 1
        for sender, fields in self._command_fields:
            values: dict[str, float | int | str]
            if neutral:
                values = {"Mode": "NEUTRAL", "CycleEcho": cycle}
                values.update({s: 0.0 for s, _, _ in fields})
            else:
                assert command is not None
                values = {"Mode": "ACTIVE", "CycleEcho": cycle}
                for s, lo, hi in fields:
                    x = command[s]
                    values[s] = lo if x < lo else hi if x > hi else x
            self._send(*sender.encode(values))

    def _send_status(self) -> None:
        self._send(
            *self._status_sender.encode(
                {
                    "State": "OK" if self.status is Status.OK else "FAULT",
                    "FaultReason": self.fault_reason,
                    "Mode": self.app.mode,
                }
            )
        )

    def _set_status(self, status: Status, reason: str) -> None:
        if status is self.status and reason == self.fault_reason:
            return
        if status is Status.FAULT:
            self.stats.faults += 1
        log.info("controller %s -> %s (%s)", self.status, status, reason)
        self.status, self.fault_reason = status, reason
        if self.trace is not None:
            self.trace.event(
                self._t_ns,
                "controller_fault" if status is Status.FAULT else "controller_recovered",
                {"reason": reason, "tick": self.tick},
            )
        self._send_status()

    # ---- read ------------------------------------------------------------------

    def _on_frame(self, msg: can.Message) -> None:
        frame = from_can_message(msg)
        if frame is None:
            self.stats.drops["not_a_29bit_data_frame"] += 1
            return
        arb_id, data = frame
        match = self.protocol.lookup(arb_id)
        if match.spec is not None and match.spec.sender == "CONTROLLER" and match.source_ok:
            return  # our own frames echoed back (receive_own_messages buses)
        if self.trace is not None:
            if self._rx_log is None:
                self.trace.frame(self._t_ns, arb_id, data, "rx", self.node)
            else:
                self._rx_log.append(("frame", self._t_ns, arb_id, data))
        if match.spec is None:  # counted per identifier; a flood is no event per frame
            self.stats.drops[RxStatus.UNKNOWN_ID.value] += 1
            self._unknown.count(arb_id, self._t_ns)
            return
        if match.spec.name not in self._consumed:
            return  # another node's frame we do not consume
        result = self._receivers.check(arb_id, data)
        if not result.ok:
            self.stats.drops[result.status.value] += 1
            if result.message in self._sensor_messages:
                self._on_bad_sensor_frame()
            if self.trace is not None:
                self.trace.event(
                    self._t_ns,
                    "frame_dropped",
                    {
                        "message": result.message,
                        "reason": result.status.value,
                        "detail": result.detail,
                        "frame": f"{arb_id:08X}#{data.hex().upper()}",  # candump notation
                    },
                )
            return
        if self.trace is not None:
            if self._rx_log is None:
                self.trace.decoded(self._t_ns, result.message, result.signals)
            else:
                self._rx_log.append(("signals", self._t_ns, result.message, result.signals))
        if result.message not in self._sensor_messages:
            return  # the actuator's status: recorded above, not acted on
        cycle = int(result.signals["Cycle"])
        self._frame_cycle = cycle
        if cycle == self._last_cycle or (self._deferred and cycle == self._deferred[0]):
            return  # a late sibling of the set already answered (e.g. after a corrupt frame)
        status_ok = (
            result.message in self._set_auth
            or int(result.signals["SensorStatus"]) & SENSORS_VALID == SENSORS_VALID
        )
        parts = self._pending.setdefault(cycle, {})
        # a copy of the read-only view, for the app (the view's own copy: a dict's, fast)
        parts[result.message] = result.signals.copy() if status_ok else {}
        if len(parts) == len(self._sensor_messages):  # its keys are sensor messages: all in
            del self._pending[cycle]
            if self._bad_since_set or not all(parts.values()):
                self._bad_since_set = False
                self._complete(cycle, None)
            else:
                self._complete(cycle, parts)
        elif self._bad_since_set:
            # the sibling of this frame was corrupt: this cycle cannot complete
            del self._pending[cycle]
            self._bad_since_set = False
            self._complete(cycle, None)
        # cycles older than this one that never completed are lost
        if self._pending and (len(self._pending) > 1 or cycle not in self._pending):
            for old in [c for c in self._pending if 0 < (cycle - c) % 256 < 128]:
                del self._pending[old]
                self.stats.lost_cycles += 1

    def _write_rx(self, kind: str, t_ns: int, a: object, b: object) -> None:
        assert self.trace is not None
        if kind == "frame":
            self.trace.frame(t_ns, a, b, "rx", self.node)  # type: ignore[arg-type]
        else:
            self.trace.decoded(t_ns, a, b)  # type: ignore[arg-type]

    def _flush_rx_trace(self) -> None:
        if self._rx_log:
            log_, self._rx_log = self._rx_log, []
            for entry in log_:
                self._write_rx(*entry)

    def _on_bad_sensor_frame(self) -> None:
        if self._pending:
            cycle = next(iter(self._pending))
            del self._pending[cycle]
            self._complete(cycle, None)
        else:
            self._bad_since_set = True

    def _complete(self, cycle: int, parts: dict[str, dict[str, float]] | None) -> None:
        """A complete set (``None``: invalid). Realtime, with a newer sensor frame
        already waiting in this batch, it is held back: the batch's newest set is
        the one acted on, and an overtaken one is skipped and counted."""
        if self._deferred is not None:
            self.stats.sets_skipped += 1  # overtaken by this newer set
            self._deferred = None
        if self.realtime and any(n > 0 for n in self._later.values()):
            self._deferred = (cycle, parts, self._frame_rx_ns)
            return
        self._act(cycle, parts, self._frame_rx_ns)

    def _act(self, cycle: int, parts: dict[str, dict[str, float]] | None, rx_ns: int = 0) -> None:
        self._set_rx_ns = rx_ns
        if rx_ns:
            self._next_set_ns = rx_ns + self._period_ns
        if parts is None:
            self._step_invalid(cycle)
        else:
            self._step(cycle, parts)
        self._acted = cycle

    def _add_cost(self, cycle: int) -> None:
        """Realtime: the cost of the cycle just acted on (the CPU time of its own frames,
        law and command; the checks of the sets it overtook are not its cost)."""
        self.stats.cost.add(self._set_cpu.pop(cycle, 0))
        for old in [c for c in self._set_cpu if 0 < (cycle - c) % 256 < 128]:
            del self._set_cpu[old]  # skipped or lost: no cycle to charge

    # ---- update + write ---------------------------------------------------------

    def _advance_tick(self, cycle: int) -> None:
        self._cycles.update(cycle)  # one cycle acted on per set: the same value again is a wrap
        self.tick = self._cycles.tick or 0
        self._t_ns = tick_ns(self.tick, self.dt_s)
        self._last_cycle = cycle

    def _step(self, cycle: int, parts: dict[str, dict[str, float]]) -> None:
        self._advance_tick(cycle)
        self._last_set_wall = time.monotonic()
        if self._set_auth:  # the app gets its own messages only
            parts = {m: parts[m] for m in self._app_messages}
        out = self.app.step(self.tick, parts)
        law_done_ns = time.monotonic_ns()
        self._send_command(cycle, out.command if out.ok else None)
        self._record_timeline(cycle, law_done_ns)
        self._set_status(
            Status.OK if out.ok else Status.FAULT, "NONE" if out.ok else "SENSOR_INVALID"
        )
        self.stats.cycles += 1
        if self.trace is not None:
            self.trace.record(
                self._t_ns,
                INTERNALS_TOPIC,
                {**out.internals, "fault": self.status is Status.FAULT, "cycle": cycle},
            )
        # on a fixed tick grid (plus at once on a change), so the pattern of frames
        # on the bus depends on the plant time alone
        if self.tick % self._status_every == 0:
            self._send_status()

    def _step_invalid(self, cycle: int) -> None:
        self._advance_tick(cycle)
        law_done_ns = time.monotonic_ns()  # no law: neutral at once
        self._send_command(cycle, None)
        self._record_timeline(cycle, law_done_ns)
        self._set_status(Status.FAULT, "SENSOR_INVALID")
        self.stats.cycles += 1

    def _record_timeline(self, cycle: int, law_done_ns: int) -> None:
        """Realtime: this cycle's controller side of the timeline (see :data:`TIMELINE_TOPIC`)."""
        if self._timeline:
            assert self.trace is not None
            self.trace.record(
                self._t_ns,
                TIMELINE_TOPIC,
                {
                    "cycle": cycle,
                    "sensors_rx_ns": self._set_rx_ns,
                    "law_done_ns": law_done_ns,
                    "command_sent_ns": self._sent_ns,
                },
                _TIMELINE_SCHEMA,
            )

    # ---- the loop ------------------------------------------------------------------

    def run(self) -> ControllerStats:
        """Serve cycles until ``max_cycles``, :meth:`stop`, or ``idle_exit_s`` of silence."""
        if not self.realtime:
            return self._run()
        with realtime_section(
            "controller", self.rt_priority, [self.trace.thread_id] if self.trace is not None else []
        ) as rt:
            self.stats.rt = rt.as_dict()
            return self._run()

    def _run(self) -> ControllerStats:
        self._last_set_wall = time.monotonic()
        try:
            while not self._stop.is_set():
                if self.max_cycles is not None and self.stats.cycles >= self.max_cycles:
                    break
                timeout = min(self.sensor_timeout_s, 0.05)
                msg = self._recv_set(timeout) if self._polls else self.bus.recv(timeout=timeout)
                now = time.monotonic()
                if msg is not None:
                    if self.realtime:
                        self._on_batch(msg)
                    else:
                        self._on_frame(msg)
                silent = now - self._last_set_wall
                if silent >= self.sensor_timeout_s:
                    # idle exit counts only once a machine has answered: a slow-starting
                    # bridge is waited for
                    connected = self._last_cycle is not None
                    if connected and self.idle_exit_s is not None and silent >= self.idle_exit_s:
                        break
                    if self._last_cycle is not None and self.status is Status.OK:
                        self._set_status(Status.FAULT, "SENSOR_TIMEOUT")
                    if self._last_cycle is not None and now - self._last_neutral_wall >= self.dt_s:
                        # No complete set: keep the valves neutral, as the safe state asks.
                        # The echo is the last cycle answered, never a future one, so a
                        # lockstep bridge does not take it for the next cycle's answer.
                        self._send_command(self._last_cycle, None)
                        self._last_neutral_wall = now
        finally:
            self.finish()
        return self.stats

    def _recv_set(self, timeout: float) -> can.Message | None:
        """Realtime, on a bus that can poll: the next frame, slept for until
        :data:`SET_SPIN_BEFORE_S` before the next sensor set is due and polled for from then
        (until :data:`SET_SPIN_AFTER_S` after); a frame that comes earlier is read at once,
        and with no set due (none yet, or overdue) it is waited for as on any bus."""
        bus = self.bus
        due, now = self._next_set_ns, time.monotonic_ns()
        until = due + round(SET_SPIN_AFTER_S * 1e9)
        if due == 0 or now >= until:
            bus.spin_s = 0.0  # type: ignore[attr-defined]
            return bus.recv(timeout=timeout)
        asleep_ns = due - round(SET_SPIN_BEFORE_S * 1e9) - now
        if asleep_ns > 0:
            bus.spin_s = 0.0  # type: ignore[attr-defined]
            if asleep_ns >= timeout * 1e9:  # the loop's own checks first; back here after
                return bus.recv(timeout=timeout)
            msg = bus.recv(timeout=asleep_ns / 1e9)
            if msg is not None:
                return msg
            now = time.monotonic_ns()
        window = SET_SPIN_BEFORE_S + SET_SPIN_AFTER_S  # (a receive that woke early polls no longer)
        bus.spin_s = min(max(until - now, 0) / 1e9, window)  # type: ignore[attr-defined]
        return bus.recv(timeout=timeout)

    def serve(self) -> None:
        """Lockstep in the bridge's thread: handle every frame received so far, at once.

        The in-process bus (:mod:`can_bridge.inproc`) calls this when the bridge waits for
        a command: each frame is read and acted on as :meth:`run` would, and the command
        goes out before this returns. After :meth:`stop` (or ``max_cycles`` cycles) it
        reads nothing, as a stopped node would not. Call :meth:`finish` at the end.
        """
        while not self._stop.is_set():
            if self.max_cycles is not None and self.stats.cycles >= self.max_cycles:
                return
            msg = self.bus.recv(timeout=0.0)
            if msg is None:
                return
            self._on_frame(msg)

    def finish(self) -> None:
        """End of the run: report the unknown frames not yet reported (once)."""
        if self.trace is not None:
            self._unknown.flush(self._t_ns)

    def _on_batch(self, first: can.Message) -> None:
        """Realtime: ``first`` and every frame already pending behind it, in order;
        only the newest complete set among them is acted on."""
        batch = [(first, time.monotonic_ns())]
        while len(batch) < MAX_DRAIN:
            msg = self.bus.recv(timeout=0.0)
            if msg is None:
                break
            batch.append((msg, time.monotonic_ns()))
        ids, own = self._sensor_ids, self._own_ids
        self._later = Counter(m.arbitration_id for m, _ in batch if m.arbitration_id in ids)
        for msg, read_ns in batch:
            if msg.arbitration_id in own and msg.is_extended_id:
                continue  # our own frame, echoed back
            if msg.arbitration_id in ids:
                self._later[msg.arbitration_id] -= 1
            self._frame_rx_ns = read_ns
            self._frame_cycle = self._acted = None
            cpu = time.thread_time_ns()  # the work: CPU time, GIL and waits excluded
            self._on_frame(msg)
            self._charge(time.thread_time_ns() - cpu)
        self._later.clear()
        if self._deferred is not None:
            cycle, parts, rx_ns = self._deferred
            self._deferred = None
            self._frame_cycle = cycle
            cpu = time.thread_time_ns()
            self._act(cycle, parts, rx_ns)
            self._charge(time.thread_time_ns() - cpu)
        self._flush_rx_trace()
        if self.trace is not None:
            self.trace.cycle_done()  # the writer's turn: until the next sensor set we wait

    def _charge(self, cpu_ns: int) -> None:
        """Add CPU time to the cycle of the frame just handled; close an acted cycle's cost."""
        if self._frame_cycle is not None:
            self._set_cpu[self._frame_cycle] = self._set_cpu.get(self._frame_cycle, 0) + cpu_ns
        if self._acted is not None:
            self._add_cost(self._acted)
            self._acted = None
