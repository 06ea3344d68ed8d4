"""Random frames against a running bridge and controller: zero crashes, every bad frame counted.

The bridge and the controller run in lockstep in one process on python-can's ``virtual`` bus,
built by the same runners ``hilcan run`` uses (:func:`can_bridge.runner.run_bridge`,
:func:`controller.runner.run_controller`, as :mod:`hilcan.launcher` composes them), and record
their traces. A third node on the same channel, the fuzzer, watches the loop and, each time
the bridge broadcasts a cycle's first sensor frame, sends ``per_cycle`` random frames, so they
interleave with the loop's own frames. The kinds (see :class:`FrameFactory`):

``noise``
    any identifier (11-bit, 29-bit, beyond 29 bits), remote, error and CAN FD frames, DLC 0..8;
``protocol_id``
    a protocol message's identifier (exact, or its PGN with any priority and source
    address) with a random payload of 0..8 bytes;
``corrupted_live``
    a copy of the loop's newest frame (live counter and CRC) with 1..3 payload bits flipped
    or its length cut or grown;
``corrupted_valid``
    a valid frame of any protocol message with 1..3 payload bits flipped or one identifier
    bit (not the priority) flipped.

Each frame is classified when made, for each node, by the counting contract of
``tests/test_fuzz.py``: *not ours* (a protocol message the node does not consume) or *bad*
(not a classic 29-bit data frame, an unknown PGN, or a consumed message failing the protocol's
stateless check, with its reason). A random frame that passes the E2E CRC of a consumed
message by chance (1 in 256 for one with that message's identifier and length) is not sent:
to the receiver it is a valid frame, and the counters, not the CRC, decide what it does to the
loop; it is counted as ``e2e_valid_by_chance_not_sent``. After the last injected frame the
loop runs a few more cycles, which (FIFO queues) drains every injected frame; then the bench
compares, per node and per reason, the drops the node counted with the bad frames injected.

``python -m bench.fuzz [--frames N]`` or ``hilcan bench --only fuzz [--frames N]``.
"""

from __future__ import annotations

import argparse
import collections
import math
import random
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from bench.common import write
from can_bridge.mapping import Mapping
from can_bridge.node import Bridge
from can_bridge.protocol import MessageSpec, Protocol, RxStatus
from can_bridge.protocol.frames import from_can_message
from can_bridge.protocol.j1939 import MAX_EXTENDED_ID, make_id, split_id
from can_bridge.runner import prepare, run_bridge
from controller.app import make_app
from controller.node import ControllerNode
from controller.runner import run_controller
from hilcan.scenario import Scenario, load_scenario, with_overrides

#: What a node's ``stats.drops`` calls a frame that is not a classic 29-bit data frame.
NOT_A_DATA_FRAME = "not_a_29bit_data_frame"
#: Loop cycles after the last injected frame: FIFO queues are drained after one.
DRAIN_CYCLES = 3
#: Share of each kind of random frame.
KIND_WEIGHTS = {"noise": 0.3, "protocol_id": 0.3, "corrupted_live": 0.25, "corrupted_valid": 0.15}


# --------------------------------------------------------------------------- the loop


@dataclass
class PairResult:
    """What one lockstep run of the bridge and controller produced."""

    bridge: dict[str, Any] = field(default_factory=dict)
    controller: dict[str, Any] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    trace_bytes: dict[str, int] = field(default_factory=dict)


def lockstep_pair(
    scenario: Scenario,
    trace_dir: Path | None,
    channel: str,
    *,
    progress: Callable[[int, int], None] | None = None,
    on_bridge: Callable[[Bridge], None] | None = None,
    on_controller: Callable[[ControllerNode], None] | None = None,
    lockstep_wait_s: float = 1.0,
) -> PairResult:
    """Run the scenario with the bridge in this thread and the controller in another, on
    the virtual channel ``channel``, as ``hilcan run`` does in one process; each node records
    into ``trace_dir`` (``None``: no trace). Exceptions of either node are returned as
    ``errors``, never raised: a bench counts crashes."""
    result = PairResult()
    bridge_bus = can.Bus(interface="virtual", channel=channel)
    controller_bus = can.Bus(interface="virtual", channel=channel)
    ready = threading.Event()
    nodes: list[ControllerNode] = []
    traces = {
        name: None if trace_dir is None else trace_dir / f"{name}.mcap"
        for name in ("bridge", "controller")
    }

    def controller_ready(node: ControllerNode) -> None:
        nodes.append(node)
        if on_controller is not None:
            on_controller(node)
        ready.set()

    def controller_main() -> None:
        try:
            stats = run_controller(
                scenario,
                controller_bus,
                traces["controller"],
                max_cycles=scenario.n_ticks,
                sensor_timeout_s=max(0.05, lockstep_wait_s),
                on_ready=controller_ready,
            )
            result.controller = stats.as_dict()
        except Exception:
            result.errors.append("controller: " + traceback.format_exc())
            ready.set()

    thread = threading.Thread(target=controller_main, name="controller", daemon=True)
    t0 = time.monotonic()
    thread.start()
    ready.wait(30.0)
    try:
        stats = run_bridge(
            scenario,
            bridge_bus,
            traces["bridge"],
            lockstep_wait_s=lockstep_wait_s,
            progress=progress,
            on_ready=on_bridge,
        )
        result.bridge = stats.as_dict()
    except Exception:
        result.errors.append("bridge: " + traceback.format_exc())
    finally:
        for node in nodes:
            node.stop()
        thread.join(10.0)
        bridge_bus.shutdown()
        controller_bus.shutdown()
    result.wall_s = time.monotonic() - t0
    result.trace_bytes = {k: p.stat().st_size for k, p in traces.items() if p and p.exists()}
    return result


# --------------------------------------------------------------------------- random frames


class FrameFactory:
    """Random frames of the four kinds, each with its expected fate at each node.

    Parameters
    ----------
    protocol
        The machine protocol.
    consumers
        Node name -> the messages that node consumes (checks and counts).
    rng
        The random source (seeded by the caller: one seed, the same frames).
    """

    def __init__(
        self, protocol: Protocol, consumers: dict[str, tuple[str, ...]], rng: random.Random
    ) -> None:
        self.protocol = protocol
        self.consumers = consumers
        self.rng = rng
        self.specs = list(protocol.messages)
        self._by_pgn = {m.pgn: m for m in self.specs}
        self._senders = {m.name: protocol.sender(m.name) for m in self.specs}
        self._kinds = list(KIND_WEIGHTS)
        self._weights = list(KIND_WEIGHTS.values())
        self.live: can.Message | None = None  # the loop's newest frame, set by the fuzzer

    def make(self) -> tuple[str, can.Message]:
        kind = self.rng.choices(self._kinds, self._weights)[0]
        if kind == "corrupted_live" and self.live is None:
            kind = "corrupted_valid"
        return kind, getattr(self, f"_{kind}")()

    def fate(self, msg: can.Message) -> dict[str, str | None]:
        """Node -> the drop reason it must count, or ``None`` (not ours to count)."""
        frame = from_can_message(msg)
        if frame is None:
            return dict.fromkeys(self.consumers, NOT_A_DATA_FRAME)
        arb_id, data = frame
        spec = self._by_pgn.get(split_id(arb_id).pgn)
        if spec is None:
            return dict.fromkeys(self.consumers, RxStatus.UNKNOWN_ID.value)
        if not any(spec.name in c for c in self.consumers.values()):
            return dict.fromkeys(self.consumers)
        status = self.protocol.decode(arb_id, data).status.value
        return {node: status if spec.name in c else None for node, c in self.consumers.items()}

    def passes_crc(self, msg: can.Message) -> bool:
        """A consumed message whose E2E check passes: valid to a receiver, not sent."""
        frame = from_can_message(msg)
        if frame is None:
            return False
        result = self.protocol.decode(*frame)
        consumed = any(result.message in c for c in self.consumers.values())
        return consumed and result.status in (RxStatus.OK, RxStatus.INVALID_VALUE)

    # ---- the kinds

    def _noise(self) -> can.Message:
        r = self.rng
        extended = r.random() < 0.7
        arb_id = r.choice(
            [r.getrandbits(29), r.getrandbits(11), r.getrandbits(32), -r.getrandbits(8) - 1]
        )
        remote, error, fd = r.random() < 0.15, r.random() < 0.1, r.random() < 0.1
        n = r.randint(0, 64 if fd else 8)
        return can.Message(
            arbitration_id=arb_id,
            is_extended_id=extended,
            is_remote_frame=remote,
            is_error_frame=error,
            is_fd=fd,
            data=b"" if remote else r.randbytes(n),
            dlc=r.randint(0, 8) if remote else None,
            check=False,
        )

    def _protocol_id(self) -> can.Message:
        r = self.rng
        spec = r.choice(self.specs)
        arb_id = spec.arbitration_id
        if r.random() < 0.5:
            sa = spec.source_address if r.random() < 0.5 else r.getrandbits(8)
            arb_id = make_id(r.getrandbits(3), spec.pgn, sa)
        n = spec.dlc if r.random() < 0.5 else r.randint(0, 8)
        return _data_frame(arb_id, r.randbytes(n))

    def _corrupted_live(self) -> can.Message:
        assert self.live is not None
        data = bytearray(self.live.data)
        if self.rng.random() < 0.2 or not data:
            n = self.rng.choice([k for k in range(9) if k != len(data)])
            data = (data + bytearray(self.rng.randbytes(8)))[:n]
        else:
            data = self._flip_bits(data)
        return _data_frame(self.live.arbitration_id, bytes(data))

    def _corrupted_valid(self) -> can.Message:
        spec = self.rng.choice(self.specs)
        arb_id, data = self._senders[spec.name].encode(self._values(spec))
        if self.rng.random() < 0.3:
            arb_id ^= 1 << self.rng.randrange(26)  # PGN or source address, not priority
            return _data_frame(arb_id & MAX_EXTENDED_ID, data)
        return _data_frame(arb_id, bytes(self._flip_bits(bytearray(data))))

    def _flip_bits(self, data: bytearray) -> bytearray:
        nbits = 8 * len(data)
        for bit in self.rng.sample(range(nbits), min(nbits, self.rng.randint(1, 3))):
            data[bit // 8] ^= 1 << (bit % 8)
        return data

    def _values(self, spec: MessageSpec) -> dict[str, float]:
        values = {}
        for name in spec.payload_signals:
            lo, hi, _ = spec.signal_range(name)
            sig = spec.db_message.get_signal_by_name(name)
            x = self.rng.uniform(lo, hi)
            values[name] = float(round(x)) if sig.scale == 1 and sig.offset == 0 else x
        return values


def _data_frame(arb_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=arb_id, is_extended_id=True, data=data, check=False)


# --------------------------------------------------------------------------- the run


def consumers_of(mapping: Mapping, scenario: Scenario) -> dict[str, tuple[str, ...]]:
    """Node -> the messages it consumes: the bridge its command, the controller its
    program's sensor messages and the actuator's status."""
    app = make_app(scenario)
    return {
        "bridge": (mapping.command,),
        "controller": (*app.sensor_messages, app.actuator_status_message),
    }


def run_fuzz(
    n_frames: int = 1_000_000,
    *,
    per_cycle: int = 20,
    seed: int = 0,
    scenario: str = "pulsed",
    record: bool = True,
    say: Callable[[str], object] | None = None,
) -> dict[str, Any]:
    """Inject ``n_frames`` random frames, ``per_cycle`` per loop cycle, into a running
    lockstep bridge and controller; returns the figures (see the module docstring)."""
    base = load_scenario(scenario)
    cycles_needed = math.ceil(n_frames / per_cycle) + DRAIN_CYCLES + 1
    # Far more plant time than needed: the run is stopped once the frames are drained.
    sc = with_overrides(base, duration_s=10 * cycles_needed * base.dt_s + 10.0)
    _, protocol, mapping = prepare(sc)
    factory = FrameFactory(protocol, consumers_of(mapping, sc), random.Random(seed))
    trigger_id = protocol.message(mapping.sensors[0].message).arbitration_id
    channel = f"fuzz-{time.monotonic_ns()}"
    rogue = can.Bus(interface="virtual", channel=channel)  # before the nodes: sees them all
    kinds: collections.Counter[str] = collections.Counter()
    expected = {node: collections.Counter() for node in factory.consumers}
    not_ours = collections.Counter()
    skipped = 0
    bridges: list[Bridge] = []
    done = threading.Event()
    errors: list[str] = []

    def fuzzer() -> None:
        nonlocal skipped
        sent, stop_at = 0, None
        try:
            while not done.is_set():
                msg = rogue.recv(timeout=0.2)
                if msg is None:
                    continue
                factory.live = msg
                if msg.arbitration_id != trigger_id:
                    continue
                if sent >= n_frames:
                    if stop_at is None and bridges:
                        stop_at = bridges[0].stats.cycles + DRAIN_CYCLES
                    if bridges and bridges[0].stats.cycles >= (stop_at or 0):
                        bridges[0].stop()
                        return
                    continue
                for _ in range(min(per_cycle, n_frames - sent)):
                    kind, frame = factory.make()
                    while factory.passes_crc(frame):
                        skipped += 1
                        kind, frame = factory.make()
                    for node, reason in factory.fate(frame).items():
                        if reason is None:
                            not_ours[node] += 1
                        else:
                            expected[node][reason] += 1
                    kinds[kind] += 1
                    rogue.send(frame)
                    sent += 1
                if say is not None and sent % max(1, n_frames // 10) < per_cycle:
                    say(f"  fuzz: {sent} of {n_frames} frames injected")
        except Exception:
            errors.append("fuzzer: " + traceback.format_exc())
            if bridges:
                bridges[0].stop()

    thread = threading.Thread(target=fuzzer, name="fuzzer", daemon=True)
    thread.start()
    try:
        with tempfile.TemporaryDirectory(prefix="hilcan-fuzz-") as tmp:
            pair = lockstep_pair(
                sc, Path(tmp) if record else None, channel, on_bridge=bridges.append
            )
    finally:
        done.set()
        thread.join(10.0)
        rogue.shutdown()
    injected = sum(kinds.values())
    nodes: dict[str, Any] = {}
    for node, stats in (("bridge", pair.bridge), ("controller", pair.controller)):
        counted = collections.Counter(stats.get("frames_dropped", {}))
        want = expected[node]
        nodes[node] = {
            "bad_frames_injected": sum(want.values()),
            "drops_counted": sum(counted.values()),
            "difference": sum(counted.values()) - sum(want.values()),
            "not_ours_injected": not_ours[node],
            "injected_by_reason": dict(want),
            "counted_by_reason": dict(counted),
            "reasons_differing": {
                r: counted[r] - want[r] for r in set(want) | set(counted) if counted[r] != want[r]
            },
            "stats": stats,
        }
    crashes = pair.errors + errors
    return {
        "frames_requested": n_frames,
        "frames_injected": injected,
        "per_cycle": per_cycle,
        "seed": seed,
        "scenario": scenario,
        "recorded": record,
        "by_kind": dict(kinds),
        "e2e_valid_by_chance_not_sent": skipped,
        "loop_cycles": pair.bridge.get("cycles", 0),
        "wall_s": pair.wall_s,
        "injected_per_s": injected / pair.wall_s if pair.wall_s > 0 else math.nan,
        "trace_bytes": pair.trace_bytes,
        "crashes": len(crashes),
        "crash_tracebacks": crashes,
        "nodes": nodes,
        "counting_holds": not crashes
        and injected == n_frames
        and all(not n["reasons_differing"] for n in nodes.values()),
    }


def print_report(r: dict[str, Any]) -> None:
    print(f"\n== fuzz: {r['frames_injected']} random frames into a running lockstep loop")
    print(
        f"  {r['loop_cycles']} cycles, {r['wall_s']:.1f} s wall, "
        f"{r['injected_per_s']:.0f} frames/s; crashes {r['crashes']}"
    )
    print("  by kind: " + ", ".join(f"{k} {v}" for k, v in r["by_kind"].items()))
    print(f"  E2E-valid by chance (not sent): {r['e2e_valid_by_chance_not_sent']}")
    for node, n in r["nodes"].items():
        print(
            f"  {node:10} bad injected {n['bad_frames_injected']:8}  drops counted "
            f"{n['drops_counted']:8}  difference {n['difference']}  "
            f"(not ours {n['not_ours_injected']})"
        )
        print("    " + ", ".join(f"{k} {v}" for k, v in sorted(n["counted_by_reason"].items())))
        if n["reasons_differing"]:
            print(f"    differing: {n['reasons_differing']}")
    b, c = r["nodes"]["bridge"]["stats"], r["nodes"]["controller"]["stats"]
    print(
        f"  bridge: commands accepted {b.get('commands_accepted')}, late "
        f"{b.get('commands_late')}, stale {b.get('stale_commands')}, safe-state entries "
        f"{b.get('safe_state_entries')}"
    )
    print(
        f"  controller: cycles {c.get('cycles')}, neutral commands "
        f"{c.get('neutral_commands')}, fault entries {c.get('fault_entries')}, lost cycles "
        f"{c.get('lost_cycles')}"
    )
    print(f"  trace bytes {r['trace_bytes']}; counting holds: {r['counting_holds']}")
    for tb in r["crash_tracebacks"]:
        print(tb, file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.fuzz", description=__doc__)
    parser.add_argument("--frames", type=int, default=1_000_000, help="random frames to inject")
    parser.add_argument("--per-cycle", type=int, default=20, help="frames per loop cycle")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="folder for fuzz.json (default bench/results)")
    args = parser.parse_args(argv)
    say = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    r = run_fuzz(args.frames, per_cycle=args.per_cycle, seed=args.seed, say=say)
    print_report(r)
    print(f"wrote {write('fuzz', r, args.out)}")
    return 0 if r["counting_holds"] else 1


if __name__ == "__main__":
    sys.exit(main())
