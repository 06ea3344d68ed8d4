"""The rogue node: a separate node on the bus that attacks the loop (issue 8).

It knows what anyone holding the machine's DBC knows — identifiers, layouts,
E2E data IDs — and hears every frame on the bus. It reads the plant time from
the sensor frames it hears (their ``Cycle``), so the windows of its attacks are
in plant time like every other fault's (a window selects the genuine frames it
answers; each frame is stamped with the plant time it was sent at).
What each kind sends is described by :class:`~can_bridge.busfaults.RogueSpec`:

- ``insert``: valid-looking frames (right ID and layout) without valid E2E
  protection (CRC over the wrong data ID, its own counter), or from a foreign
  source address;
- ``masquerade``: the genuine sender's frames with the command changed, its
  source address and a valid CRC, but not its E2E counter state;
- ``replay``: genuine frames recorded earlier, sent back unchanged;
- ``flood``: a babbling idiot on the highest-priority ID.

Forged and replayed frames are sent right after the genuine frame of the
message they imitate (one per genuine frame by default; ``rate_hz`` sends more
or fewer), so they interleave with the genuine stream. That order is a race
between nodes, as on a real bus: a rogue thread that the scheduler holds back
answers late, after newer genuine frames. Every frame it sends is in its trace
(``/can/frames``, node ``rogue``) and recorded as a ``fault_injected`` event with
its plant time, ID and payload (a flood: one event per burst, with the number of
frames).

``silence`` entries are not the rogue's business: the silent node applies them
to its own transmit path (:func:`can_bridge.busfaults.mute_tx`).

Run it alone with ``python -m can_bridge.rogue --scenario FILE [bus flags]``
(the launcher does that for two-process runs).
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from can_bridge.bus import BusConfig, add_bus_arguments, config_from_args, stop_on_sigterm
from can_bridge.busfaults import RogueSpec
from can_bridge.node import tick_ns
from can_bridge.protocol import Protocol, RxResult
from can_bridge.protocol.busload import frame_bits_worst_case
from can_bridge.protocol.codec import MessageSpec, Sender
from can_bridge.protocol.frames import CycleUnwrap, from_can_message, to_can_message
from can_bridge.scenario import Scenario, add_scenario_arguments, scenario_from_args
from can_bridge.skeleton import NodeIO, node_main
from can_bridge.trace import TraceWriter
from hilcan.errors import ConfigError

__all__ = ["ATTACK_KINDS", "RogueNode", "RogueStats", "needs_rogue", "run_rogue"]

log = logging.getLogger(__name__)

#: The kinds the rogue node carries out (``silence`` is the silent node's own).
ATTACK_KINDS = ("insert", "masquerade", "replay", "flood")
#: Signals that carry the sensor cycle (sensors) or echo it (commands).
CYCLE_SIGNALS = ("Cycle", "CycleEcho")
#: A flood with ``rate_hz = "max"`` sends this many frames between two looks at the bus.
FLOOD_BURST = 32
#: How many of its own frames the rogue remembers, so that it never takes one it
#: hears back (a bus that echoes) for a genuine frame.
_OWN_MEMORY = 256
#: Cycles a replaying rogue keeps frames beyond its delay, for answers it owes late.
_REPLAY_SLACK = 256
#: Slack in counting frames due: the DBC's cycle times are whole µs (3333 µs for 300 Hz).
_ROUNDING = 1e-3


def needs_rogue(scenario: Scenario) -> bool:
    """Whether the scenario has an entry the rogue node carries out."""
    return any(r.kind in ATTACK_KINDS for r in scenario.faults.rogue)


@dataclass
class RogueStats:
    """What the rogue node sent."""

    sent: collections.Counter[str] = field(default_factory=collections.Counter)
    genuine_seen: int = 0
    last_tick: int | None = None
    wall_s: float = 0.0

    def as_dict(self) -> dict[str, object]:
        return {
            "frames_sent": dict(self.sent),
            "genuine_frames_seen": self.genuine_seen,
            "last_tick": self.last_tick,
            "wall_s": self.wall_s,
        }


@dataclass
class _Attack:
    """The running state of one rogue entry."""

    index: int
    spec: RogueSpec
    target: MessageSpec | None  # the message imitated (None for a flood)
    per_genuine: float = 1.0  # frames per genuine frame of the target
    per_tick: float = 0.0  # flood at a plant-time rate: frames per tick
    budget: float = 0.0
    overrides: dict[str, float | str] = field(default_factory=dict)
    own: Sender | None = None  # own alive counter (insert, masquerade "own")
    recording: dict[int, tuple[int, bytes]] = field(default_factory=dict)  # tick -> frame
    lag_ticks: int = 0  # replay: how old the frames it sends are
    # genuine frames heard and not answered yet: (ID, decoded, tick, frames owed)
    pending: list[tuple[int, RxResult, int, int]] = field(default_factory=list)


class RogueNode:
    """The rogue node around an open bus.

    Parameters
    ----------
    protocol : Protocol
        The machine's protocol (what the rogue knows).
    bus : can.BusABC
        An open bus (not owned).
    specs : sequence of RogueSpec
        The scenario's ``[faults] rogue`` entries; ``silence`` ones are ignored.
    sensor_messages : sequence of str
        The sensor messages whose ``Cycle`` gives the plant time.
    command_message : str
        The message a ``message``-less entry imitates.
    command_signals : sequence of str
        The command's actuator signals (forged at their DBC maximum by default).
    dt_s : float
        The plant's tick, s.
    trace : TraceWriter, optional
        Where to record what it sends.
    """

    def __init__(
        self,
        protocol: Protocol,
        bus: can.BusABC,
        specs: Sequence[RogueSpec],
        *,
        sensor_messages: Sequence[str],
        command_message: str,
        command_signals: Sequence[str],
        dt_s: float,
        trace: TraceWriter | None = None,
        node_name: str = "rogue",
        idle_exit_s: float | None = None,
    ) -> None:
        self.protocol = protocol
        self.bus = bus
        self.dt_s = dt_s
        self.trace = trace
        self.node = node_name
        self.idle_exit_s = idle_exit_s
        self.stats = RogueStats()
        self.sensor_messages = frozenset(sensor_messages)
        self._cycles = CycleUnwrap()  # plant time, from the sensors' Cycle
        self._sent: collections.deque[tuple[int, bytes]] = collections.deque(maxlen=_OWN_MEMORY)
        self._stop = threading.Event()
        self.attacks: list[_Attack] = []
        for index, spec in enumerate(specs):
            if spec.kind not in ATTACK_KINDS:
                continue
            self.attacks.append(
                self._attack(index, spec, command_message, tuple(command_signals), dt_s)
            )

    def _attack(
        self,
        index: int,
        spec: RogueSpec,
        command_message: str,
        command_signals: tuple[str, ...],
        dt_s: float,
    ) -> _Attack:
        if spec.kind == "flood":
            if spec.rate_hz == "max":
                return _Attack(index, spec, None)
            rate = spec.rate_hz
            if rate is None:  # what the bus carries at its declared bitrate
                rate = self.protocol.bitrate / frame_bits_worst_case(spec.dlc)
            return _Attack(index, spec, None, per_tick=float(rate) * dt_s)
        target = self.protocol.message(spec.message or command_message)
        genuine_hz = 1e6 / target.cycle_time_us
        per_genuine = 1.0 if spec.rate_hz is None else float(spec.rate_hz) / genuine_hz
        overrides: dict[str, float | str] = dict(spec.signals)
        if not overrides and target.name == command_message and spec.kind != "replay":
            for sig in command_signals:  # full stroke: the most a command can ask for
                overrides[sig] = target.signal_range(sig)[1]
            if "Mode" in _names(target) and "ACTIVE" in target.choices("Mode").values():
                overrides["Mode"] = "ACTIVE"
        own = Sender(target) if spec.kind == "insert" or spec.counter == "own" else None
        lag = round((spec.start_s - spec.replay_from_s) / dt_s)
        return _Attack(
            index, spec, target, per_genuine, overrides=overrides, own=own, lag_ticks=lag
        )

    # ---- the loop -------------------------------------------------------------------

    def stop(self) -> None:
        """Ask :meth:`run` to return (thread-safe)."""
        self._stop.set()

    def run(self) -> RogueStats:
        """Listen and attack until :meth:`stop` (or ``idle_exit_s`` of silence)."""
        t0 = time.monotonic()
        last_heard = t0
        max_floods = [a for a in self.attacks if a.spec.kind == "flood" and a.per_tick == 0.0]
        try:
            while not self._stop.is_set():
                flooding = [a for a in max_floods if self._active(a)]
                msg = self.bus.recv(timeout=0.0 if flooding else 0.01)
                now = time.monotonic()
                if msg is not None:
                    last_heard = now
                    # everything queued is heard first, then answered: a rogue that fell
                    # behind answers late, after newer genuine frames (its frames then fail
                    # the counter check as a wrong sequence, or arrive as stale answers)
                    while msg is not None:
                        self._on_frame(msg)
                        msg = self.bus.recv(timeout=0.0)
                    self._answer()
                for attack in flooding:
                    self._flood(attack, FLOOD_BURST)
                if (
                    msg is None
                    and self.idle_exit_s is not None
                    and self.tick is not None
                    and now - last_heard >= self.idle_exit_s
                ):
                    break
        finally:
            self.stats.wall_s = time.monotonic() - t0
            self.stats.last_tick = self.tick
        return self.stats

    def _active(self, attack: _Attack) -> bool:
        return self.tick is not None and attack.spec.active(self.t_s)

    @property
    def t_s(self) -> float:
        """The plant time the rogue has heard, s."""
        return (self.tick or 0) * self.dt_s

    # ---- what it hears ------------------------------------------------------------------

    def _on_frame(self, msg: can.Message) -> None:
        frame = from_can_message(msg)
        if frame is None:
            return
        arb_id, data = frame
        if (arb_id, data) in self._sent:
            return  # its own frame, heard back
        result = self.protocol.decode(arb_id, data)
        if not result.ok:
            return
        if result.message in self.sensor_messages and self._advance(result):
            for attack in self.attacks:
                if attack.per_tick > 0.0 and self._active(attack):
                    attack.budget += attack.per_tick
                    n = int(attack.budget + _ROUNDING)
                    attack.budget -= n
                    self._flood(attack, n)
        for attack in self.attacks:
            if attack.target is not None and attack.target.name == result.message:
                self.stats.genuine_seen += 1
                self._on_genuine(attack, arb_id, data, result)

    @property
    def tick(self) -> int | None:
        """The plant tick heard (the sensors' Cycle unwrapped), None before the first."""
        return self._cycles.tick

    def _advance(self, result: RxResult) -> bool:
        """Unwrap the sensors' Cycle into the plant tick; True on a new cycle."""
        cycle = result.signals.get("Cycle")
        if not isinstance(cycle, int | float):
            return False
        first = self._cycles.tick is None
        return self._cycles.update(int(cycle)) > 0 or first

    def _on_genuine(self, attack: _Attack, arb_id: int, data: bytes, result: RxResult) -> None:
        spec = attack.spec
        if spec.kind == "replay" and self.t_s >= spec.replay_from_s - 1e-9:
            attack.recording[self.tick or 0] = (arb_id, data)
            # older than any frame it may still owe an answer to (it can fall behind)
            attack.recording.pop((self.tick or 0) - attack.lag_ticks - _REPLAY_SLACK, None)
        if not self._active(attack):
            return
        attack.budget += attack.per_genuine
        n = int(attack.budget + _ROUNDING)
        attack.budget -= n
        if n:
            attack.pending.append((arb_id, result, self.tick or 0, n))

    def _answer(self) -> None:
        """Send what each attack owes for the genuine frames heard, in their order."""
        for attack in self.attacks:
            for arb_id, result, tick, n in attack.pending:
                for _ in range(n):
                    forged = self._forge(attack, arb_id, result, tick)
                    if forged is not None:
                        self._send(attack, *forged)
            attack.pending.clear()

    # ---- what it sends -------------------------------------------------------------

    def _forge(
        self, attack: _Attack, arb_id: int, genuine: RxResult, tick: int
    ) -> tuple[int, bytes] | None:
        """The frame answering ``genuine`` (heard at ``tick``), or None."""
        spec, target = attack.spec, attack.target
        assert target is not None
        if spec.kind == "replay":  # the frame heard lag_ticks before the one answered
            return attack.recording.get(tick - attack.lag_ticks)
        values: dict[str, Any] = {
            s: genuine.signals[s] for s in target.payload_signals if s in genuine.signals
        }
        values.update(attack.overrides)
        counter = genuine.counter or 0
        if spec.kind == "masquerade" and spec.counter == "next":
            counter = (counter + 1) % target.e2e.counter_modulus
            for sig in CYCLE_SIGNALS:
                if sig in values and sig not in attack.overrides:
                    values[sig] = (int(values[sig]) + 1) % 256
        sender = attack.own if attack.own is not None else Sender(target, counter)
        _, payload = sender.encode(values)
        if spec.kind == "insert":
            if spec.source_address is not None:
                arb_id = (arb_id & ~0xFF) | spec.source_address
            wrong = spec.data_id if spec.data_id is not None else target.data_id ^ 0xFFFF
            protected = bytearray(payload)
            target.e2e.protect(protected, wrong, target.dlc)  # the message's own profile
            payload = bytes(protected)
        return arb_id, payload

    def _flood(self, attack: _Attack, n: int) -> None:
        if n <= 0:
            return
        arb_id, data = attack.spec.id, bytes(attack.spec.dlc)
        t_ns = tick_ns(self.tick or 0, self.dt_s)
        for _ in range(n):
            self.bus.send(to_can_message(arb_id, data))
            if self.trace is not None:
                self.trace.frame(t_ns, arb_id, data, "tx", self.node)
        self.stats.sent["flood"] += n
        if self.trace is not None:
            self.trace.event(
                t_ns,
                "fault_injected",
                {
                    "fault": "flood",
                    "id": arb_id,
                    "frames": n,
                    "t_s": self.t_s,
                    "rogue": attack.index,
                },
            )

    def _send(self, attack: _Attack, arb_id: int, data: bytes) -> None:
        self._sent.append((arb_id, data))
        self.bus.send(to_can_message(arb_id, data))
        self.stats.sent[attack.spec.kind] += 1
        if self.trace is not None:
            t_ns = tick_ns(self.tick or 0, self.dt_s)
            self.trace.frame(t_ns, arb_id, data, "tx", self.node)
            self.trace.event(
                t_ns,
                "fault_injected",
                {
                    "fault": attack.spec.kind,
                    "id": arb_id,
                    "data": data.hex(),
                    "t_s": self.t_s,
                    "rogue": attack.index,
                },
            )


def _names(spec: MessageSpec) -> set[str]:
    return {s.name for s in spec.db_message.signals}


# --------------------------------------------------------------------------- assembly


def run_rogue(
    scenario: Scenario,
    bus: can.BusABC | BusConfig,
    trace_path: Path | None,
    *,
    idle_exit_s: float | None = None,
    on_ready: Callable[[RogueNode], None] | None = None,
) -> RogueStats:
    """Run the rogue node of the scenario until stopped (or idle for ``idle_exit_s``)."""
    from can_bridge.runner import prepare  # the bridge's assembly: FMU, DBC, mapping

    _, protocol, mapping = prepare(scenario)
    with NodeIO(bus, protocol, trace_path, node="rogue") as io:
        node = RogueNode(
            protocol,
            io.bus,
            scenario.faults.rogue,
            sensor_messages=[s.message for s in mapping.sensors],
            command_message=mapping.command,
            command_signals=[sig for sig, _ in mapping.command_signals],
            dt_s=scenario.dt_s,
            trace=io.trace,
            idle_exit_s=idle_exit_s,
        )
        io.metadata(
            "rogue",
            {"entries": json.dumps([a.spec.__dict__ for a in node.attacks], default=str)},
        )
        if on_ready is not None:
            on_ready(node)
        stats = node.run()
        io.summary("rogue_summary", stats.as_dict(), trace_dropped=False)
        return stats


class RogueThread:
    """The rogue node in a thread of this process (the launcher's embedded runs).

    Parameters
    ----------
    scenario : Scenario
        The scenario whose ``[faults] rogue`` entries to carry out.
    bus : can.BusABC
        Its own bus on the run's channel (owned: shut down by :meth:`stop`).
    trace_path : Path, optional
        Its trace file.
    """

    def __init__(self, scenario: Scenario, bus: can.BusABC, trace_path: Path | None) -> None:
        self.bus = bus
        self.stats: RogueStats | None = None
        self.error: BaseException | None = None
        self._node: RogueNode | None = None
        self._ready = threading.Event()

        def main() -> None:
            try:
                self.stats = run_rogue(scenario, bus, trace_path, on_ready=self._on_ready)
            except BaseException as exc:  # reported by stop()
                self.error = exc
                self._ready.set()

        self._thread = threading.Thread(target=main, name="rogue", daemon=True)

    def _on_ready(self, node: RogueNode) -> None:
        self._node = node
        self._ready.set()

    def start(self, timeout_s: float = 30.0) -> RogueThread:
        """Start it and wait until it listens."""
        self._thread.start()
        self._ready.wait(timeout_s)
        if self.error is not None:
            self._thread.join(5.0)
            self.bus.shutdown()
            raise self.error
        return self

    def stop(self) -> RogueStats | None:
        """Stop it, wait for it, shut its bus down; re-raise what it failed with."""
        if self._node is not None:
            self._node.stop()
        self._thread.join(10.0)
        self.bus.shutdown()
        if self.error is not None:
            raise self.error
        return self.stats


# --------------------------------------------------------------------------- python -m


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    add_scenario_arguments(parser)
    parser.add_argument(
        "--idle-exit",
        type=float,
        default=5.0,
        metavar="S",
        help="exit after S seconds without a frame, once the machine has been heard",
    )
    parser.add_argument("--ready", action="store_true", help="print 'ready' once listening")
    add_bus_arguments(parser)


def _run(args: argparse.Namespace) -> int:
    on_ready = stop_on_sigterm(say_ready=args.ready)
    scenario = scenario_from_args(args)
    if not needs_rogue(scenario):
        raise ConfigError(f"scenario {scenario.name!r} has no [faults] rogue attack")
    stats = run_rogue(
        scenario,
        config_from_args(args),
        args.trace,
        idle_exit_s=args.idle_exit,
        on_ready=on_ready,
    )
    print(f"rogue: {json.dumps(stats.as_dict()['frames_sent'])}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m can_bridge.rogue``: the scenario's rogue node alone on a bus."""
    parser = argparse.ArgumentParser(prog="python -m can_bridge.rogue", description=__doc__)
    _add_arguments(parser)
    return node_main(parser, _run, argv)


if __name__ == "__main__":
    sys.exit(main())
