"""The controller node: closes the loop over CAN, read → update → write.

It knows only the machine's protocol (DBC) and a bus opened from python-can
configuration; nothing tells it whether the frames come from the hilcan bridge
or from the excavator's own ECUs.

- **read**: collect the sensor messages of one cycle (same ``Cycle`` value),
  each passing its E2E check;
- **update**: run the machine's control program (a
  :class:`~controller.app.ControlApp`) once on that complete set; time is the
  controller's own tick (counted from the sensors' cycle counter);
- **write**: answer with the app's command message echoing the cycle.

Missing or invalid sensor frames give neutral commands and a fault state
(the app's status message); a complete, valid set brings it back.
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

from can_bridge.node import tick_ns
from can_bridge.protocol import Protocol
from can_bridge.protocol.frames import SENSORS_VALID, from_can_message, to_can_message
from can_bridge.trace import INTERNALS_TOPIC, TraceWriter
from controller.app import ControlApp

log = logging.getLogger(__name__)

STATUS_EVERY_S = 0.1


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

    def as_dict(self) -> dict[str, object]:
        return {
            "cycles": self.cycles,
            "neutral_commands": self.neutral_commands,
            "fault_entries": self.faults,
            "frames_dropped": dict(self.drops),
            "lost_cycles": self.lost_cycles,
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
    ) -> None:
        self.protocol = protocol
        self.bus = bus
        self.app = app
        self._sensor_messages = tuple(app.sensor_messages)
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
        self._consumed = (*self._sensor_messages, app.actuator_status_message)
        self._receivers = protocol.receivers(list(self._consumed))
        self._command = protocol.sender(app.command_message)
        self._command_signals = [
            s for s in self._command.spec.payload_signals if s not in ("Mode", "CycleEcho")
        ]
        self._command_ranges = {
            s: self._command.spec.signal_range(s) for s in self._command_signals
        }
        self._status_sender = protocol.sender(app.status_message)
        self._pending: dict[int, dict[str, dict[str, float]]] = {}
        self._bad_since_set = False
        self._stop = threading.Event()
        self._last_set_wall = time.monotonic()
        self._last_neutral_wall = 0.0
        self._status_every = max(1, round(STATUS_EVERY_S / dt_s))

    def stop(self) -> None:
        self._stop.set()

    def _t_ns(self) -> int:
        return tick_ns(max(self.tick, 0), self.dt_s)

    # ---- write --------------------------------------------------------------

    def _send(self, arb_id: int, data: bytes) -> None:
        self.bus.send(to_can_message(arb_id, data))
        if self.trace is not None:
            self.trace.frame(self._t_ns(), arb_id, data, "tx", self.node)

    def _send_command(self, cycle: int, command: dict[str, float] | None) -> None:
        """The command answering ``cycle``: the app's values clamped to their DBC
        ranges, or NEUTRAL (zeros) when there are none or one is not finite."""
        values: dict[str, float | int | str]
        if command is None or not all(math.isfinite(command[s]) for s in self._command_signals):
            values = {"Mode": "NEUTRAL", "CycleEcho": cycle}
            values.update({s: 0.0 for s in self._command_signals})
            self.stats.neutral_commands += 1
        else:
            values = {"Mode": "ACTIVE", "CycleEcho": cycle}
            for s in self._command_signals:
                lo, hi, _ = self._command_ranges[s]
                values[s] = min(max(command[s], lo), hi)
        self._send(*self._command.encode(values))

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
                self._t_ns(),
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
            self.trace.frame(self._t_ns(), arb_id, data, "rx", self.node)
        if match.spec is not None and match.spec.name not in self._consumed:
            return  # another node's frame we do not consume
        result = self._receivers.check(arb_id, data)
        if not result.ok:
            self.stats.drops[result.status.value] += 1
            if result.message in self._sensor_messages:
                self._on_bad_sensor_frame()
            if self.trace is not None:
                self.trace.event(
                    self._t_ns(),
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
            self.trace.signals(
                self._t_ns(), result.message, {k: float(v) for k, v in result.signals.items()}
            )
        if result.message not in self._sensor_messages:
            return  # the actuator's status: recorded above, not acted on
        cycle = int(result.signals["Cycle"])
        if cycle == self._last_cycle:
            return  # a late sibling of the set already answered (e.g. after a corrupt frame)
        status_ok = int(result.signals["SensorStatus"]) & SENSORS_VALID == SENSORS_VALID
        parts = self._pending.setdefault(cycle, {})
        parts[result.message] = dict(result.signals) if status_ok else {}
        if all(m in parts for m in self._sensor_messages):
            del self._pending[cycle]
            if self._bad_since_set or not all(parts.values()):
                self._bad_since_set = False
                self._step_invalid(cycle)
            else:
                self._step(cycle, parts)
        elif self._bad_since_set:
            # the sibling of this frame was corrupt: this cycle cannot complete
            del self._pending[cycle]
            self._bad_since_set = False
            self._step_invalid(cycle)
        # cycles older than this one that never completed are lost
        for old in [c for c in self._pending if 0 < (cycle - c) % 256 < 128]:
            del self._pending[old]
            self.stats.lost_cycles += 1

    def _on_bad_sensor_frame(self) -> None:
        if self._pending:
            cycle = next(iter(self._pending))
            del self._pending[cycle]
            self._step_invalid(cycle)
        else:
            self._bad_since_set = True

    # ---- update + write ---------------------------------------------------------

    def _advance_tick(self, cycle: int) -> None:
        if self._last_cycle is None:
            self.tick = 0
        else:
            self.tick += (cycle - self._last_cycle) % 256 or 256
        self._last_cycle = cycle

    def _step(self, cycle: int, parts: dict[str, dict[str, float]]) -> None:
        self._advance_tick(cycle)
        self._last_set_wall = time.monotonic()
        out = self.app.step(self.tick, parts)
        self._send_command(cycle, out.command if out.ok else None)
        self._set_status(
            Status.OK if out.ok else Status.FAULT, "NONE" if out.ok else "SENSOR_INVALID"
        )
        self.stats.cycles += 1
        if self.trace is not None:
            self.trace.record(
                self._t_ns(),
                INTERNALS_TOPIC,
                {**out.internals, "fault": self.status is Status.FAULT, "cycle": cycle},
            )
        # on a fixed tick grid (plus at once on a change), so the pattern of frames
        # on the bus depends on the plant time alone
        if self.tick % self._status_every == 0:
            self._send_status()

    def _step_invalid(self, cycle: int) -> None:
        self._advance_tick(cycle)
        self._send_command(cycle, None)
        self._set_status(Status.FAULT, "SENSOR_INVALID")
        self.stats.cycles += 1

    # ---- the loop ------------------------------------------------------------------

    def run(self) -> ControllerStats:
        """Serve cycles until ``max_cycles``, :meth:`stop`, or ``idle_exit_s`` of silence."""
        self._last_set_wall = time.monotonic()
        while not self._stop.is_set():
            if self.max_cycles is not None and self.stats.cycles >= self.max_cycles:
                break
            msg = self.bus.recv(timeout=min(self.sensor_timeout_s, 0.05))
            now = time.monotonic()
            if msg is not None:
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
        return self.stats
