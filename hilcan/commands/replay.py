"""``hilcan replay``: play the frames one side of a run sent back onto a bus.

``--side bridge`` replays what the bridge (the machine's sensor and valve ECUs) sent, so a
controller under test sees the recorded machine; ``--side controller`` replays the
controller's commands to a bridge or a real valve ECU.

Timing: by default each frame goes out at its original log time relative to the first
(``time.monotonic`` pacing; ``--speed`` scales). ``--lockstep`` instead sends the side's
frames in order, cycle by cycle (frames with one log time form a cycle), and after each
cycle waits — up to ``--timeout`` — for as many frames from the other side as the trace
recorded in that cycle (the answers), so a slow node under test is not overrun.
"""

from __future__ import annotations

import argparse
import collections
import time
from collections.abc import Callable
from dataclasses import dataclass
from itertools import groupby
from pathlib import Path
from typing import Any

import can

from can_bridge.bus import add_bus_arguments, config_from_args
from hilcan.errors import ConfigError


@dataclass
class ReplayStats:
    """What a replay did."""

    sent: int = 0
    cycles: int = 0
    received: int = 0
    expected_answers: int = 0
    timeouts: int = 0
    wall_s: float = 0.0

    def as_dict(self) -> dict[str, float | int]:
        return dict(self.__dict__)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "replay",
        help="play one side's frames of a trace back onto a bus",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("trace", type=Path)
    p.add_argument("--side", choices=["bridge", "controller"], required=True)
    p.add_argument("--lockstep", action="store_true", help="wait for the answers of each cycle")
    p.add_argument(
        "--timeout", type=float, default=1.0, metavar="S", help="lockstep: wait per cycle, s"
    )
    p.add_argument("--speed", type=float, default=1.0, help="timed replay: speed factor")
    add_bus_arguments(p)
    return p


def run(args: argparse.Namespace) -> int:
    from can_bridge.bus import open_bus
    from hilcan.commands.trace import open_trace

    reader = open_trace(args.trace)
    bus = open_bus(config_from_args(args))
    try:
        stats = replay(
            reader, bus, args.side, lockstep=args.lockstep, timeout_s=args.timeout, speed=args.speed
        )
    finally:
        bus.shutdown()
    print(
        f"replayed {stats.sent} {args.side} frames in {stats.cycles} cycles "
        f"({stats.wall_s:.2f} s); received {stats.received}"
        + (
            f" of {stats.expected_answers} expected answers, {stats.timeouts} timeouts"
            if args.lockstep
            else ""
        )
    )
    return 0


def load_side(reader: Any, side: str) -> tuple[list[tuple[int, int, bytes, bool]], list[int]]:
    """The frames ``side`` sent, ``(t_ns, id, data, extended)`` in order, and the log times of
    the frames the other nodes sent (the answers).

    Raises
    ------
    ConfigError
        The trace has no frames sent by ``side``.
    """
    from can_bridge.trace.export import frame_nodes, iter_frames

    frames: list[tuple[int, int, bytes, bool]] = []
    answers: list[tuple[int, int]] = []  # (log time, arbitration ID) of the other side
    for t_ns, frame in iter_frames(reader, "tx"):
        if frame.get("node") == side:
            frames.append(
                (t_ns, int(frame["id"]), bytes(frame["data"]), bool(frame.get("extended", True)))
            )
        else:
            answers.append((t_ns, int(frame["id"])))
    if not frames:
        nodes = ", ".join(f"{n} {d} {c}" for (n, d), c in sorted(frame_nodes(reader).items()))
        raise ConfigError(
            f"{reader.path}: no frames sent by {side!r}; frames by node: {nodes or 'none'}"
        )
    return frames, answers


def replay(
    reader: Any,
    bus: can.BusABC,
    side: str,
    *,
    lockstep: bool = False,
    timeout_s: float = 1.0,
    speed: float = 1.0,
    on_sent: Callable[[int], None] | None = None,
) -> ReplayStats:
    """Send the frames ``side`` sent in a trace onto ``bus`` (see the module docs).

    Parameters
    ----------
    reader
        The trace (:class:`~can_bridge.trace.TraceReader`).
    bus
        An open bus (not owned).
    side
        ``"bridge"`` or ``"controller"`` (a node name of the trace).
    lockstep
        Wait for each cycle's answers instead of keeping the original timing.
    timeout_s
        Lockstep: the longest wait for one cycle's answers, wall-clock s.
    speed
        Timed replay: 2.0 plays twice as fast.
    on_sent
        Called with the number of frames sent after each cycle (progress).
    """
    if speed <= 0:
        raise ConfigError(f"--speed {speed}: must be > 0")
    frames, answers = load_side(reader, side)
    stats = ReplayStats()
    t_first = frames[0][0]
    wall0 = time.monotonic()
    cycles = [list(group) for _, group in groupby(frames, key=lambda f: f[0])]
    a = 0  # index into answers
    for n, cycle in enumerate(cycles):
        t_ns = cycle[0][0]
        if not lockstep:
            delay = (t_ns - t_first) / 1e9 / speed - (time.monotonic() - wall0)
            if delay > 0:
                time.sleep(delay)
            stats.received += _drain(bus)
        for _, arb_id, data, extended in cycle:
            bus.send(
                can.Message(
                    arbitration_id=arb_id,
                    data=data,
                    is_extended_id=extended,
                    is_fd=len(data) > 8,
                    check=True,
                )
            )
            stats.sent += 1
        stats.cycles += 1
        if lockstep:
            t_next = cycles[n + 1][0][0] if n + 1 < len(cycles) else None
            while a < len(answers) and answers[a][0] < t_ns:
                a += 1
            start = a
            while a < len(answers) and (t_next is None or answers[a][0] < t_next):
                a += 1
            wanted = collections.Counter(arb_id for _, arb_id in answers[start:a])
            want = sum(wanted.values())
            stats.expected_answers += want
            got = _wait_for(bus, wanted, timeout_s)
            stats.received += got
            stats.timeouts += int(got < want)
        if on_sent is not None:
            on_sent(stats.sent)
    stats.received += _drain(bus)
    stats.wall_s = time.monotonic() - wall0
    return stats


def _drain(bus: can.BusABC) -> int:
    n = 0
    while bus.recv(timeout=0.0) is not None:
        n += 1
    return n


def _wait_for(bus: can.BusABC, wanted: collections.Counter[int], timeout_s: float) -> int:
    """Receive until the frames ``wanted`` (by arbitration ID, with counts) have come or
    ``timeout_s`` passed; other frames (our own echoes, extra status frames, the other
    side's repeats) do not count. Returns how many wanted frames came."""
    missing = collections.Counter(wanted)
    got = 0
    deadline = time.monotonic() + timeout_s
    while sum(missing.values()) > 0:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        msg = bus.recv(timeout=left)
        if msg is not None and missing[msg.arbitration_id] > 0:
            missing[msg.arbitration_id] -= 1
            got += 1
    return got
