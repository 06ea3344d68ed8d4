"""The bridge node: a plant FMU that looks, on the bus, like the machine's
sensor ECU and valve ECU.

Each cycle k (t_k = k * dt, an integer tick):

1. **sensor ECU** — sample the FMU outputs, quantize through the DBC, send the
   sensor messages carrying ``Cycle = k mod 256`` (E2E counter + CRC);
2. **valve ECU** — take the command answering cycle k (E2E, source address and
   echoed cycle checked). ``lockstep`` waits for it (or a wall-clock wait limit);
   ``realtime`` takes it if it arrives before the next period boundary. A machine
   whose command takes several frames (the mapping's command *set*) needs every frame
   of the set, each valid and echoing cycle k, before it applies any of it: a partial
   or mixed-cycle set is dropped and counted, never applied (the valve holds, then
   falls to neutral on the timeout, as without a command);
3. commands missing or invalid for ``command_timeout_s`` of plant time put the
   spools to neutral (CiA 408 ``FAULT_DISABLED``), reported in ``ValveStatus``
   and in the trace; valid commands bring it back to ``DEVICE_ACTIVE``;
4. step the FMU from t_k to t_{k+1}.

A bad frame is counted by reason and dropped, never a crash.

Overload (realtime): the bridge never queues. A cycle that starts more than a
period late is skipped: the FMU still steps through it on the wall clock (the
plant keeps moving), but no sensor set is sent for it; the next cycle run is the
one due now. The valve ECU applies only the command that answers the newest
sensor set it has sent; a valid command echoing any other cycle is stale,
dropped and counted, so sustained overload ends in the safe state after
``command_timeout_s``. Each cycle's own work (frame-in to frame-out, as thread
CPU time: waiting excluded) is measured, so a run that cannot hold its rate says
what rate it could.
"""

from __future__ import annotations

import collections
import enum
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import can

from can_bridge.mapping import Mapping
from can_bridge.protocol import Protocol, RxStatus
from can_bridge.protocol.frames import SENSORS_VALID, frame_sender, from_can_message
from can_bridge.protocol.secoc import set_senders
from can_bridge.rt import (
    CycleCost,
    UnknownFrames,
    realtime_section,
    sleep_until,
    tick_at,
    tick_ns,
)
from can_bridge.trace import TRUTH_TOPIC, TraceWriter
from plant_fmu.runtime import PlantInstance

if TYPE_CHECKING:
    from can_bridge.timedbus import TimedBus
    from can_bridge.wire import WireFrame

log = logging.getLogger(__name__)

#: ValveStatus is broadcast every this many cycles (and at once on a change).
STATUS_EVERY_S = 0.1
#: Realtime: at most this many frames are read in one cycle (a flood cannot hold a cycle).
MAX_DRAIN = 1024
#: Realtime: how long the bridge's wait for a command polls the bus before it sleeps, s,
#: where the bus can (:class:`~can_bridge.rawudp.RawUdpMulticastBus`'s ``spin_s``): the
#: command comes a few hundred µs after the sensor set, and a core woken from idle costs a
#: virtual machine 50–150 µs of it.
COMMAND_SPIN_S = 0.0003
#: Realtime: the valve record of each cycle run (which command was applied).
VALVE_TOPIC = "/bridge/valve"


class Mode(enum.StrEnum):
    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


class ValveState(enum.StrEnum):
    """CiA 408 device states the valve ECU reports (ValveStatus.State)."""

    NOT_READY = "NOT_READY"
    DEVICE_ACTIVE = "DEVICE_ACTIVE"
    FAULT_DISABLED = "FAULT_DISABLED"


#: Rejection reasons -> ValveStatus.FaultReason names.
_FAULT_REASON = {
    RxStatus.WRONG_CRC: "E2E_CRC",
    RxStatus.SHORT_DLC: "E2E_CRC",
    RxStatus.DECODE_ERROR: "E2E_CRC",
    RxStatus.REPEATED: "E2E_COUNTER",
    RxStatus.WRONG_SEQUENCE: "E2E_COUNTER",
    RxStatus.WRONG_SOURCE: "SOURCE_ADDRESS",
    RxStatus.INVALID_VALUE: "INVALID_VALUE",
    # authenticated profile: a frame whose MAC fails is treated as one that fails E2E
    # (the DBC's FaultReason table has no value of its own for it)
    RxStatus.AUTH_FAILED: "E2E_CRC",
}


@dataclass
class BridgeStats:
    """What the bridge counted during a run."""

    cycles: int = 0
    wall_s: float = 0.0
    commands_accepted: int = 0
    commands_late: int = 0  # lockstep: waited out; realtime: deadline missed
    stale_commands: int = 0  # valid command frames, but echoing another cycle: dropped
    partial_command_sets: int = 0  # cycles with only part of the command set: not applied
    cycles_skipped: int = 0  # realtime: started over a period late, no sensor set sent
    drops: collections.Counter[str] = field(default_factory=collections.Counter)
    safe_state_entries: int = 0
    time_in_safe_state_s: float = 0.0
    sched_fifo: bool = False  # realtime: ran under SCHED_FIFO
    lateness_s: list[float] = field(default_factory=list)  # realtime: send time - t_k
    # realtime: command - sensors (wall); lockstep with the bus's timing: command arrival -
    # its sensor set's sample (plant time)
    latency_s: list[float] = field(default_factory=list)
    cost: CycleCost = field(default_factory=CycleCost)  # realtime: each cycle's work
    rt: dict[str, object] = field(default_factory=dict)  # realtime: what the section obtained

    def as_dict(self) -> dict[str, object]:
        def pct(xs: list[float], q: float) -> float:
            if not xs:
                return math.nan
            s = sorted(xs)
            return s[min(len(s) - 1, round(q * (len(s) - 1)))]

        return {
            "cycles": self.cycles,
            "wall_s": self.wall_s,
            "cycles_per_s": self.cycles / self.wall_s if self.wall_s > 0 else math.nan,
            "commands_accepted": self.commands_accepted,
            "commands_late": self.commands_late,
            "stale_commands": self.stale_commands,
            "partial_command_sets": self.partial_command_sets,
            "cycles_skipped": self.cycles_skipped,
            "frames_dropped": dict(self.drops),
            "safe_state_entries": self.safe_state_entries,
            "time_in_safe_state_s": self.time_in_safe_state_s,
            "sched_fifo": self.sched_fifo,
            "lateness_p50_s": pct(self.lateness_s, 0.5),
            "lateness_p99_s": pct(self.lateness_s, 0.99),
            "lateness_max_s": max(self.lateness_s, default=math.nan),
            "latency_p50_s": pct(self.latency_s, 0.5),
            "latency_p99_s": pct(self.latency_s, 0.99),
            "latency_max_s": max(self.latency_s, default=math.nan),
            "cycle_cost_p50_s": self.cost.quantile_s(0.5),
            "cycle_cost_p99_s": self.cost.quantile_s(0.99),
            "rt": dict(self.rt),
        }


class Bridge:
    """Sensor ECU + valve ECU around one plant instance.

    Parameters
    ----------
    plant:
        The FMU instance, created with ``outputs`` = every output to record and
        ``inputs`` = the mapping's command inputs (in mapping order).
    protocol, mapping:
        The machine's DBC protocol and the checked FMU <-> DBC binding.
    bus:
        An open python-can bus (the bridge does not own it).
    mode:
        ``lockstep`` or ``realtime``.
    dt_s:
        Cycle period (the FMU's communication step).
    command_timeout_s:
        Valve ECU timeout in plant time (default 50 ms).
    lockstep_wait_s:
        Lockstep only: wall-clock time to wait for the answer to one cycle
        before counting it missing and stepping on. Generous by default, so a
        scheduling hiccup of either process does not change the result.
    rt_priority:
        Realtime only: run the loop under SCHED_FIFO at this priority when the
        process may (root or CAP_SYS_NICE); ``None`` keeps the default scheduler.
    lockstep_retry_s:
        Lockstep only: the wait once a cycle has gone unanswered (the
        controller is presumably gone), so the valve timeout of
        ``command_timeout_s`` plant time passes quickly in wall time too.
    trace:
        Where to record frames, ground truth and events (optional).
    """

    def __init__(
        self,
        plant: PlantInstance,
        protocol: Protocol,
        mapping: Mapping,
        bus: can.BusABC,
        *,
        mode: Mode | str = Mode.LOCKSTEP,
        dt_s: float,
        command_timeout_s: float = 0.05,
        lockstep_wait_s: float = 1.0,
        lockstep_retry_s: float = 0.02,
        rt_priority: int | None = None,
        trace: TraceWriter | None = None,
        node_name: str = "bridge",
    ) -> None:
        self.plant = plant
        self.protocol = protocol
        self.mapping = mapping
        self.bus = bus
        self._send_frame = frame_sender(bus)
        self.mode = Mode(mode)
        self.dt_s = dt_s
        self.timeout_ticks = max(1, math.ceil(command_timeout_s / dt_s - 1e-9))
        self.lockstep_wait_s = lockstep_wait_s
        self.lockstep_retry_s = lockstep_retry_s
        self.rt_priority = rt_priority
        self._missed_last = False
        self.trace = trace
        self.node = node_name
        self.stats = BridgeStats()
        self.tick = 0  # the cycle being run
        self.state = ValveState.NOT_READY
        self.fault_reason = "NONE"
        self.status_every = max(1, round(STATUS_EVERY_S / dt_s))
        self._senders = [(s, protocol.sender(s.message)) for s in mapping.sensors]
        # SecOC profile: the authenticator frame sent after each sensor set (none when plain)
        self._set_senders = set_senders(protocol, [s.message for s in mapping.sensors])
        self._status_sender = protocol.sender(mapping.status)
        # the command set (one message for most machines): a receiver, the Mode value
        # table and the mapped signals of each of its messages
        self._command_rx = {name: protocol.receiver(name) for name in mapping.commands}
        self._command_modes = {n: rx.spec.choices("Mode") for n, rx in self._command_rx.items()}
        self._command_parts = {
            name: tuple(sig for sig, _ in mapping.command_signals if sig in rx.spec.payload_signals)
            for name, rx in self._command_rx.items()
        }
        # the frames of this cycle's command set taken so far: message -> (values, ACTIVE)
        self._set_parts: dict[str, tuple[dict[str, float], bool]] = {}
        self._plant_tick, self._plant_val = -1, 0  # _plant_ns's last tick and its time
        self._one_command = len(self._command_rx) == 1  # a set of one frame: complete at once
        self._cmd_index = {sig: n for n, (sig, _) in enumerate(mapping.command_signals)}
        self._neutral = [mapping.neutral[var] for _, var in mapping.command_signals]
        self._applied = list(self._neutral)
        inputs = [var for _, var in mapping.command_signals]
        self._applied_pos = [(sig, inputs.index(var)) for sig, var in mapping.applied]
        self._last_valid_tick: int | None = None
        self._last_reject: RxStatus | None = None
        # per sensor message: (signal, the plant output's position, its DBC range)
        self._sensor_fields = [
            [
                (sig, plant.output_names.index(var), *sender.spec.signal_range(sig)[:2])
                for sig, var in binding.signals
            ]
            for binding, sender in self._senders
        ]
        #: The ground truth's record schema: every plant output, a number.
        self._truth = dict.fromkeys(plant.output_names, "number")
        self._t0_wall = 0
        self._sent_ns = 0  # realtime: when this cycle's sensor set went out, ns
        self._stale_in_cycle = 0
        self._command_rx_ns = -1  # realtime: when this cycle's applied command was read, ns
        self._unknown = UnknownFrames(
            (lambda t, d: trace.event(t, "unknown_frames", d)) if trace is not None else None
        )
        self._stop = threading.Event()
        #: The wire model (:class:`~can_bridge.timedbus.TimedBus`), when lockstep runs with
        #: the bus's timing; set by the runner. ``None``: frames arrive the instant they are sent.
        self.timed: TimedBus | None = None
        self._command_msg: can.Message | None = None  # the command taken this cycle
        # timed: inputs to apply at a plant time (ns) or a command frame's arrival, and the
        # cycle start (ns) they answer
        self._inputs_due: list[tuple[int | WireFrame, list[float], int]] = []

    # ---- helpers ------------------------------------------------------------

    def stop(self) -> None:
        """Ask the run loop to end after the current cycle (thread-safe)."""
        self._stop.set()

    def now_ns(self) -> int:
        """Trace time of the current cycle (see :meth:`_log_ns`)."""
        return self._log_ns(self.tick)

    def _log_ns(self, tick: int) -> int:
        """Trace time of an event in cycle ``tick``: plant time in lockstep (so
        traces are deterministic), wall time since start in realtime."""
        if self.mode is Mode.LOCKSTEP:
            return self._plant_ns(tick)
        return time.monotonic_ns() - self._t0_wall

    def _plant_ns(self, tick: int) -> int:
        """Plant time of cycle ``tick`` in ns (computed once per tick: every frame asks)."""
        if tick != self._plant_tick:
            self._plant_tick, self._plant_val = tick, tick_ns(tick, self.dt_s)
        return self._plant_val

    def _send(self, arb_id: int, data: bytes, t_ns: int) -> None:
        self._send_frame(arb_id, data)
        if self.trace is not None:
            self.trace.frame(t_ns, arb_id, data, "tx", self.node)

    def _send_sensors(self, tick: int, outputs: list[float]) -> None:
        """The cycle's sensor set: every frame encoded first, then sent back to back, then
        recorded, so the set leaves as one burst (the controller wakes once for it, and no
        trace call sits between the sample and the last frame on the bus)."""
        cycle = tick % 256
        sent: dict[str, bytes] = {}
        frames: list[tuple[int, bytes]] = []
        isfinite = math.isfinite
        for (binding, sender), fields in zip(self._senders, self._sensor_fields, strict=True):
            values: dict[str, float | int] = {"SensorStatus": SENSORS_VALID, "Cycle": cycle}
            for sig, pos, lo, hi in fields:
                # A sensor saturates at its range; it never sends a non-finite value.
                x = outputs[pos]
                values[sig] = (lo if x < lo else hi if x > hi else x) if isfinite(x) else lo
            frame = sender.encode(values)
            frames.append(frame)
            sent[binding.message] = frame[1]
        for set_sender in self._set_senders:
            frames.append(set_sender.encode(cycle, sent))
        sent_n = 0
        send_frame = self._send_frame
        try:
            for arb_id, data in frames:
                send_frame(arb_id, data)
                sent_n += 1
        finally:  # what went out is recorded, even if a send failed
            if self.trace is not None:
                sent_frames = frames if sent_n == len(frames) else frames[:sent_n]
                self.trace.frames(self._log_ns(tick), sent_frames, "tx", self.node)

    def _send_status(self, tick: int) -> None:
        values: dict[str, float | str] = {
            "State": self.state.value,
            "FaultReason": self.fault_reason,
            "DroppedFrames": min(sum(self.stats.drops.values()), 65535),
        }
        for sig, pos in self._applied_pos:
            lo, hi, _ = self._status_sender.spec.signal_range(sig)
            values[sig] = min(max(self._applied[pos], lo), hi)
        arb_id, data = self._status_sender.encode(values)
        self._send(arb_id, data, self._log_ns(tick))

    def _on_frame(
        self, msg: can.Message, tick: int, t_ns: int | None = None
    ) -> tuple[str, dict[str, float], bool, int] | None:
        """Check one received frame (recorded at trace time ``t_ns``, default now);
        returns (message, its command values, Mode ACTIVE, echoed cycle) for a valid frame
        of the command set, else None (counted)."""
        frame = from_can_message(msg)
        if frame is None:
            self.stats.drops["not_a_29bit_data_frame"] += 1
            return None
        if t_ns is None:  # (cached per tick in lockstep; read once per frame in realtime)
            t_ns = self._log_ns(tick)
        arb_id, data = frame
        if self.trace is not None:
            self.trace.frame(t_ns, arb_id, data, "rx", self.node)
        match = self.protocol.lookup(arb_id)
        if match.spec is None:  # counted per identifier; a flood is no event per frame
            self.stats.drops[RxStatus.UNKNOWN_ID.value] += 1
            self._unknown.count(arb_id, t_ns)
            return None
        receiver = self._command_rx.get(match.spec.name)
        if receiver is None:
            return None  # another node's broadcast (e.g. ControllerStatus): not ours to act on
        result = receiver.check(arb_id, data)
        if not result.ok:
            self.stats.drops[result.status.value] += 1
            self._last_reject = result.status
            if self.trace is not None:
                self.trace.event(
                    t_ns,
                    "frame_dropped",
                    {
                        "message": result.message,
                        "reason": result.status.value,
                        "detail": result.detail,
                        "frame": f"{arb_id:08X}#{data.hex().upper()}",  # candump notation
                    },
                )
            return None
        if self.trace is not None:
            self.trace.decoded(t_ns, result.message, result.signals)
        name = match.spec.name
        values = {sig: float(result.signals[sig]) for sig in self._command_parts[name]}
        active = self._command_modes[name].get(int(result.signals.get("Mode", -1))) == "ACTIVE"
        return name, values, active, int(result.signals["CycleEcho"])

    def _take_part(
        self, name: str, values: dict[str, float], active: bool
    ) -> dict[str, float] | None:
        """One valid frame of the command set answering this cycle; returns the whole
        command once every frame of the set is in (neutral unless every frame says
        ACTIVE), else None."""
        if self._one_command:
            return values if active else self._neutral_command()
        self._set_parts[name] = (values, active)
        if len(self._set_parts) < len(self._command_rx):
            return None
        parts, self._set_parts = self._set_parts, {}
        if not all(active for _, active in parts.values()):
            return self._neutral_command()
        command: dict[str, float] = {}
        for part, _ in parts.values():
            command.update(part)
        return command

    def _neutral_command(self) -> dict[str, float]:
        return {sig: self._neutral[n] for sig, n in self._cmd_index.items()}

    def _drop_partial_set(self, tick: int) -> None:
        """The cycle ends with only part of its command set: dropped, counted, recorded."""
        if not self._set_parts:
            return
        arrived = [n for n in self._command_rx if n in self._set_parts]
        self._set_parts = {}
        self.stats.partial_command_sets += 1
        if self.trace is not None:
            missing = [n for n in self._command_rx if n not in arrived]
            self.trace.event(
                self._log_ns(tick),
                "command_set_partial",
                {"cycle": tick, "arrived": arrived, "missing": missing},
            )

    # ---- the valve ECU ---------------------------------------------------------

    def _valve_update(self, tick: int, command: dict[str, float] | None) -> None:
        """Apply a valid command, or hold / fall to neutral on timeout."""
        previous = self.state
        if command is not None:
            self._last_valid_tick = tick
            self._last_reject = None
            self._applied = [command[sig] for sig, _ in self.mapping.command_signals]
            self.state = ValveState.DEVICE_ACTIVE
            self.fault_reason = "NONE"
        elif self._last_valid_tick is None or tick - self._last_valid_tick >= self.timeout_ticks:
            self._applied = list(self._neutral)
            if self._last_valid_tick is not None:
                self.state = ValveState.FAULT_DISABLED
                self.fault_reason = _FAULT_REASON.get(self._last_reject, "TIMEOUT")
        if self.state is ValveState.FAULT_DISABLED:
            self.stats.time_in_safe_state_s += self.dt_s
        if self.state is not previous:
            if self.state is ValveState.FAULT_DISABLED:
                self.stats.safe_state_entries += 1
            log.info(
                "valve ECU %s -> %s (%s) at t=%.4f s",
                previous,
                self.state,
                self.fault_reason,
                tick * self.dt_s,
            )
            if self.trace is not None:
                kind = (
                    "safe_state_entered"
                    if self.state is ValveState.FAULT_DISABLED
                    else "valve_state"
                )
                self.trace.event(
                    self._log_ns(tick),
                    kind,
                    {
                        "state": self.state.value,
                        "previous": previous.value,
                        "reason": self.fault_reason,
                        "t_s": tick * self.dt_s,
                    },
                )
            self._send_status(tick)

    # ---- the loop ---------------------------------------------------------------

    def run(self, n_cycles: int, progress: Callable[[int, int], None] | None = None) -> BridgeStats:
        """Run ``n_cycles`` cycles (or until :meth:`stop`); returns the statistics."""
        if self.mode is Mode.REALTIME:
            if hasattr(self.bus, "spin_s"):
                self.bus.spin_s = COMMAND_SPIN_S
            with realtime_section(
                "bridge", self.rt_priority, [self.trace.thread_id] if self.trace is not None else []
            ) as rt:
                self.stats.sched_fifo = rt.sched_fifo
                self.stats.rt = rt.as_dict()
                return self._run(n_cycles, progress)
        return self._run(n_cycles, progress)

    def _run(self, n_cycles: int, progress: Callable[[int, int], None] | None) -> BridgeStats:
        self._t0_wall = time.monotonic_ns()  # after the set-up: tick 0 is now
        tick = 0
        stopped, realtime = self._stop.is_set, self.mode is Mode.REALTIME
        try:
            while tick < n_cycles and not stopped():
                if realtime:
                    due = tick_at(time.monotonic_ns() - self._t0_wall, self.dt_s)
                    if due > tick:  # over a period late: skip to the cycle due now
                        tick = self._skip(tick, min(due, n_cycles))
                        if tick >= n_cycles:
                            break
                self.tick = tick
                self._cycle(tick)
                tick += 1
                self.stats.cycles = tick
                if progress is not None:
                    progress(tick, n_cycles)
        finally:
            self.stats.wall_s = (time.monotonic_ns() - self._t0_wall) / 1e9
            if self.trace is not None:
                self._unknown.flush(self._log_ns(self.tick))
        return self.stats

    def _skip(self, first: int, due: int) -> int:
        """Realtime, behind: step the plant through ticks ``first .. due-1`` with no
        sensor set sent and no command taken (the valve holds, its timeout runs on);
        returns ``due``. Counted, and one ``cycles_skipped`` event per run of skips."""
        for tick in range(first, due):
            self.tick = tick
            self._valve_update(tick, None)
            self.plant.set_inputs(self._applied)
            self.plant.step()
        n = due - first
        self.stats.cycles_skipped += n
        self.stats.cycles = due
        if self.trace is not None:
            self.trace.event(self._log_ns(due), "cycles_skipped", {"first": first, "count": n})
        return due

    def _cycle(self, tick: int) -> None:
        outputs = self.plant.outputs()
        cpu_start = 0
        if self.mode is Mode.REALTIME:
            deadline_ns = self._t0_wall + tick_ns(tick, self.dt_s)
            sleep_until(deadline_ns)
            start = time.monotonic_ns()
            cpu_start = time.thread_time_ns()  # the cycle's work: CPU time, waits excluded
            self.stats.lateness_s.append((start - deadline_ns) / 1e9)
            self._sent_ns = start
        self._send_sensors(tick, outputs)
        if self.trace is not None:
            self.trace.row(self._plant_ns(tick), TRUTH_TOPIC, tuple(outputs), self._truth)
        if tick % self.status_every == 0:
            self._send_status(tick)
        if self.mode is Mode.LOCKSTEP and self.timed is not None:
            self._step_timed(tick, self._wait_command(tick))
            return
        if self.mode is Mode.LOCKSTEP:
            self._valve_update(tick, self._wait_command(tick))
            self.plant.set_inputs(self._applied)
            self.plant.step()
            return
        command, answered, latency_s = self._wait_command_realtime(tick)
        self._valve_update(tick, command)
        if self.trace is not None:
            self.trace.record(
                self._log_ns(tick),
                VALVE_TOPIC,
                {
                    "cycle": tick,
                    "applied_cycle": answered,
                    "latency_s": latency_s,
                    "stale": self._stale_in_cycle,
                    "state": self.state.value,
                    "sensor_sent_ns": self._sent_ns,
                    "command_rx_ns": self._command_rx_ns,
                },
                _VALVE_SCHEMA,
            )
        self.plant.set_inputs(self._applied)
        self.plant.step()
        self.stats.cost.add(time.thread_time_ns() - cpu_start)
        if self.trace is not None:
            self.trace.cycle_done()  # the writer's turn: until the next deadline we sleep

    def _wait_command(self, tick: int) -> dict[str, float] | None:
        """Lockstep: wait for the command answering ``tick`` (or the wait limit)."""
        cycle = tick % 256
        wait = self.lockstep_retry_s if self._missed_last else self.lockstep_wait_s
        end = time.monotonic() + wait
        self._set_parts = {}
        while True:
            remaining = end - time.monotonic()
            msg = self.bus.recv(timeout=max(remaining, 0.0))
            if msg is None:
                if remaining <= 0.0:
                    self._drop_partial_set(tick)
                    self.stats.commands_late += 1
                    self._missed_last = True
                    if self.trace is not None:
                        self.trace.event(
                            self._log_ns(tick),
                            "command_missing",
                            {"cycle": tick, "waited_s": wait},
                        )
                    return None
                continue
            got = self._on_frame(msg, tick)
            if got is None:
                continue
            name, values, active, echo = got
            if echo != cycle:
                self.stats.stale_commands += 1
                continue
            command = self._take_part(name, values, active)
            if command is not None:
                self.stats.commands_accepted += 1
                self._missed_last = False
                self._command_msg = msg  # the frame that completed the set
                return command

    def _step_timed(self, tick: int, command: dict[str, float] | None) -> None:
        """Lockstep with the bus's timing: the valve takes the command at its arrival on the
        modelled bus, so the step from t_k to t_{k+1} is split there (doStep to the arrival,
        the new inputs, doStep the rest). A command that has not arrived by t_{k+1} is
        applied in the step it arrives in (the next sensor set is sampled before it and
        competes with it for the bus); the valve's own decisions (timeout: neutral) apply
        at t_k."""
        assert self.timed is not None
        t0, t1 = tick_ns(tick, self.dt_s), tick_ns(tick + 1, self.dt_s)
        before = list(self._applied)
        self._valve_update(tick, command)
        frame = self.timed.arrival(self._command_msg) if self._command_msg else None
        if command is not None and frame is not None:
            self._inputs_due.append((frame, list(self._applied), t0))
        elif self._applied != before:
            self._inputs_due.append((t0, list(self._applied), t0))
        self._command_msg = None
        self.timed.wire.play_until(t1)  # every frame that starts before the next sample
        changes: list[tuple[float, list[float]]] = []
        while self._inputs_due:
            due, values, sampled = self._inputs_due[0]
            at = due if isinstance(due, int) else due.end_ns if due.done else None
            if at is None or at >= t1:
                break  # not arrived in this step (and what follows it waits behind it)
            self._inputs_due.pop(0)
            changes.append((max(at - t0, 0) / 1e9, values))
            if not isinstance(due, int):  # a command: its sensor set's sample to its arrival
                self.stats.latency_s.append((at - sampled) / 1e9)
        self.plant.step_with_changes(changes)

    def _wait_command_realtime(self, tick: int) -> tuple[dict[str, float] | None, int, float]:
        """Realtime: the command answering ``tick`` if it is read before the next
        period boundary, the cycle it answers (its echo unwrapped; -1 when none)
        and its latency from the sensor send (s; -1 when none).

        A valid command echoing another cycle answers older sensor data than the
        newest set sent (``tick``'s): it is stale, dropped and counted, never
        applied; so is a command set of which only part answers ``tick``. A cycle
        that starts past its boundary still drains what has arrived (without
        blocking, so nothing queues), but takes none of it.
        """
        cycle = tick % 256
        self._stale_in_cycle = 0
        self._command_rx_ns = -1
        self._set_parts = {}
        boundary = self._t0_wall + tick_ns(tick + 1, self.dt_s)
        for _ in range(MAX_DRAIN):
            now = time.monotonic_ns()
            msg = self.bus.recv(timeout=max(boundary - now, 0) / 1e9)
            if msg is None:
                if time.monotonic_ns() >= boundary:
                    break
                continue
            t_in = time.monotonic_ns()
            got = self._on_frame(msg, tick, t_in - self._t0_wall)  # recorded as read
            if got is None:
                continue
            name, values, active, echo = got
            if echo != cycle or t_in >= boundary:
                self.stats.stale_commands += 1
                self._stale_in_cycle += 1
                continue
            command = self._take_part(name, values, active)
            if command is not None:
                self.stats.commands_accepted += 1
                latency_s = (t_in - self._sent_ns) / 1e9
                self.stats.latency_s.append(latency_s)
                self._command_rx_ns = t_in
                return command, tick - (cycle - echo) % 256, latency_s
        self._drop_partial_set(tick)
        self.stats.commands_late += 1
        if self.trace is not None:
            self.trace.event(self._log_ns(tick), "deadline_miss", {"cycle": tick})
        return None, -1, -1.0


#: The fields of :data:`VALVE_TOPIC`: the cycle run, the cycle whose command the
#: valve applied (-1: none taken, the valve holds or is neutral), that command's
#: latency (s, -1 when none), the stale commands dropped in the cycle, the state, and
#: the per-cycle timeline's bridge side: when the sensor set went out and when the
#: applied command was read (``time.monotonic_ns()``, one clock for every process
#: on the host; -1: none).
_VALVE_SCHEMA = {
    "cycle": "integer",
    "applied_cycle": "integer",
    "latency_s": "number",
    "stale": "integer",
    "state": "string",
    "sensor_sent_ns": "integer",
    "command_rx_ns": "integer",
}
