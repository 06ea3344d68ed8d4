"""Realtime pacing on a real SocketCAN interface (issue 17, item 3), run inside the VM by
tests/vm/guest_socketcan.sh: :class:`can_bridge.pacedbus.PacedBus` releases frames onto
vcan0 at the times the wire model gives, and the kernel's receive timestamps show when they
arrived.

``python tests/vm/pace_probe.py CHANNEL --bitrate 20000 [--bitrate 10000 ...]`` prints the
figures (``metric NAME=VALUE`` lines, collected by the host test) and exits 0 when every
check holds, else 1 with one line per failed check.

The exercise, once per burst (every ``--period-ms``): the paced node sends A, B and C at
once, and another node (a plain socket on the same interface) sends D right after. A finds
the bus idle and takes it; while it is on the wire, B, C and D are pending (if the host
sends them faster than the bus carries A), and the model's arbitration gives the bus to D
(lowest identifier), then C, then B — not the order they were sent in. The low bitrates
(10 and 20 kbit/s, the lowest CiA 301 ones) are for the VM: under software emulation a
python-can send alone takes about a millisecond. The payloads change from burst to burst,
and so do the stuff bits the exact model counts.

- Model: each frame's end on the wire model (``PacedBus.t0_ns + WireFrame.end_ns``).
- Measured: A, B, C — the kernel's receive timestamp (SO_TIMESTAMPNS, CLOCK_REALTIME) of an
  observer socket, mapped onto CLOCK_MONOTONIC with an offset measured in this process; D —
  when ``PacedBus.recv`` handed it to its caller (a frame another node sends is already on
  vcan: the paced node receives it after its wire time).
- Error = measured - model: never negative (a frame is never released before its modelled
  end), late by the host's scheduling.

The floor, measured on the same host in the same run: the same wrapper, frames and bursts
at 1 Gbit/s, where the model's times are ~0 (a frame takes ~0.1 µs), in blocks of bursts
interleaved with the other bitrates' (so that both see the same load): what is left is the
wrapper's and the host's own lateness, and its p99 is the tolerance of the runs at real
bitrates (their error p50, their latency and spacing p50 against the model's). For the
record, its parts: vcan itself (the bursts written straight to the interface, unpaced: send
call to receive timestamp; their spacing is what vcan alone shows, whatever the bitrate)
and a thread's wake-up (how late a ``threading.Condition.wait`` of 1 ms returns).
"""

from __future__ import annotations

import argparse
import itertools
import math
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import can

from can_bridge.pacedbus import PacedBus
from can_bridge.wire import Wire, WireFrame

#: SO_RCVBUFFORCE (asm-generic/socket.h): the observer's buffer holds every frame of a run.
SO_RCVBUFFORCE = 33
#: The messages of a burst: identifier, payload bytes; A, B, C from the paced node in that
#: order, D from the other node (lowest identifier: it wins every arbitration it is in).
MESSAGES = {
    "A": (0x18FF0310, 8),
    "B": (0x18FF0210, 8),
    "C": (0x0CFF0110, 3),
    "D": (0x0CFF0020, 5),
}
PACED = ("A", "B", "C")
#: The paced run whose model times are ~0 (a 29-bit frame takes ~0.1 µs): what is left is
#: the wrapper's and the host's own lateness, the tolerance of the runs at real bitrates.
FLOOR_BITRATE = 1_000_000_000
BY_ID = {arb_id: name for name, (arb_id, _) in MESSAGES.items()}
#: The burst number of the warm-up frames (not counted).
WARM_UP = 0xFFFF


def metric(name: str, value: float | int) -> None:
    print(f"metric {name}={value:.6g}" if isinstance(value, float) else f"metric {name}={value}")


def percentile(values: Sequence[float], q: float) -> float:
    """Nearest-rank percentile ``q`` (0..100) of ``values``."""
    s = sorted(values)
    return s[max(0, min(len(s) - 1, math.ceil(q / 100 * len(s)) - 1))]


def payload(name: str, burst: int) -> bytes:
    """Message ``name``'s data in ``burst``: the burst number, then bits that vary."""
    n = MESSAGES[name][1]
    mixed = (burst * 2654435761 + ord(name) * 40503) & 0xFFFFFFFFFFFF
    return (burst.to_bytes(2, "big") + mixed.to_bytes(6, "big"))[:n]


def message(name: str, burst: int) -> can.Message:
    arb_id = MESSAGES[name][0]
    return can.Message(arbitration_id=arb_id, data=payload(name, burst), is_extended_id=True)


def open_bus(interface: str, channel: str, ids: Sequence[int] = ()) -> can.BusABC:
    """A bus on ``channel`` receiving only ``ids`` (all when empty); a socketcan one has a
    receive buffer for a whole run (vcan drops frames when it fills)."""
    filters = [{"can_id": i, "can_mask": 0x1FFFFFFF, "extended": True} for i in ids]
    bus = can.Bus(interface=interface, channel=channel, can_filters=filters or None)
    sock = getattr(bus, "socket", None)
    if isinstance(sock, socket.socket):
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, 4 * 1024 * 1024)
        except PermissionError:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
    return bus


def clock_offset_ns() -> tuple[int, int]:
    """CLOCK_REALTIME - CLOCK_MONOTONIC in ns, and its uncertainty (half the tightest
    bracket of a monotonic read between two realtime reads)."""
    best = (0, 1 << 62)
    for _ in range(200):
        r1 = time.time_ns()
        m = time.monotonic_ns()
        r2 = time.time_ns()
        if (r2 - r1 + 1) // 2 < best[1]:
            best = ((r1 + r2) // 2 - m, (r2 - r1 + 1) // 2)
    return best


def wake_lateness_ns(count: int = 200, wait_s: float = 0.001) -> list[int]:
    """How late ``threading.Condition.wait(wait_s)`` returns, ``count`` times, ns."""
    cond = threading.Condition()
    late = []
    with cond:
        for _ in range(count):
            start = time.monotonic_ns()
            cond.wait(wait_s)
            late.append(time.monotonic_ns() - start - round(wait_s * 1e9))
    return late


def drain(bus: can.BusABC, offset_ns: int) -> dict[tuple[int, bytes], int]:
    """Every frame waiting on ``bus``: ``{(id, data): receive timestamp on the monotonic
    clock, ns}``."""
    seen = {}
    while (msg := bus.recv(timeout=0.3)) is not None:
        seen[(msg.arbitration_id, bytes(msg.data))] = round(msg.timestamp * 1e9) - offset_ns
    return seen


@dataclass
class Run:
    """One run's frames: per burst and message, when it was sent (or, paced, became ready
    on the model) and arrived, and (paced) its modelled start and end, monotonic ns."""

    sent: dict[tuple[int, str], int] = field(default_factory=dict)
    arrived: dict[tuple[int, str], int] = field(default_factory=dict)
    model_start: dict[tuple[int, str], int] = field(default_factory=dict)
    model_end: dict[tuple[int, str], int] = field(default_factory=dict)
    late_release_ns: list[int] = field(default_factory=list)


def _bursts(numbers: range, period_s: float, send: Callable[[int], None]) -> None:
    """Call ``send(k)`` for each burst number ``k``, the i-th at ``start + i * period``
    (integer ticks, no accumulated sleep)."""
    start = time.monotonic_ns() + 50_000_000
    period_ns = round(period_s * 1e9)
    for i, k in enumerate(numbers):
        delay = (start + i * period_ns - time.monotonic_ns()) / 1e9
        if delay > 0:
            time.sleep(delay)
        send(k)


def run_unpaced(interface: str, channel: str, bursts: int, period_s: float, offset_ns: int) -> Run:
    """The bursts written straight to the interface: vcan's own latency and spacing."""
    run = Run()
    ids = [arb_id for arb_id, _ in MESSAGES.values()]
    with (
        open_bus(interface, channel, ids) as observer,
        open_bus(interface, channel, [MESSAGES["D"][0]]) as node,
        open_bus(interface, channel, [MESSAGES["A"][0]]) as peer,
    ):

        def send(k: int) -> None:
            for name in PACED:
                run.sent[(k, name)] = time.monotonic_ns()
                node.send(message(name, k))
            run.sent[(k, "D")] = time.monotonic_ns()
            peer.send(message("D", k))

        _bursts(range(bursts), period_s, send)
        for (arb_id, data), t in drain(observer, offset_ns).items():
            run.arrived[(int.from_bytes(data[:2], "big"), BY_ID[arb_id])] = t
    return run


def run_paced(
    interface: str,
    channel: str,
    bitrate: int,
    numbers: range,
    period_s: float,
    offset_ns: int,
    run: Run,
) -> None:
    """Bursts ``numbers`` through :class:`PacedBus` at ``bitrate`` (exact stuffed frame
    times), into ``run``."""
    carried: list[WireFrame] = []
    ids = [arb_id for arb_id, _ in MESSAGES.values()]
    with (
        open_bus(interface, channel, ids) as observer,
        open_bus(interface, channel, [MESSAGES["A"][0]]) as peer,
    ):
        paced = PacedBus(
            open_bus(interface, channel, [MESSAGES["D"][0]]),
            Wire(bitrate),
            on_done=carried.append,
            close_inner=True,
        )
        # warm up both directions (first calls import and allocate): a frame each way
        paced.send(message("A", WARM_UP))
        peer.send(message("D", WARM_UP))
        paced.recv(timeout=10.0)
        time.sleep(0.1)
        stop = threading.Event()

        def take() -> None:  # the paced node's receiver: D, after its wire time
            while not stop.is_set():
                got = paced.recv(timeout=0.05)
                if got is not None and got.arbitration_id == MESSAGES["D"][0]:
                    run.arrived[(int.from_bytes(got.data[:2], "big"), "D")] = time.monotonic_ns()

        taker = threading.Thread(target=take, name="pace-probe-rx")
        taker.start()
        try:

            def send(k: int) -> None:
                for name in PACED:
                    paced.send(message(name, k))
                peer.send(message("D", k))

            _bursts(numbers, period_s, send)
            deadline = time.monotonic() + 10.0  # every frame released, and D taken
            while time.monotonic() < deadline and (
                len(carried) < len(MESSAGES) * len(numbers) + 2
                or any((k, "D") not in run.arrived for k in numbers)
            ):
                time.sleep(0.05)
        finally:
            stop.set()
            taker.join()
            paced.shutdown()
        for frame in carried:
            key = (int.from_bytes(frame.data[:2], "big"), BY_ID[frame.arb_id])
            if key[0] == WARM_UP:
                continue
            run.sent[key] = paced.t0_ns + frame.ready_ns
            run.model_start[key] = paced.t0_ns + frame.start_ns
            run.model_end[key] = paced.t0_ns + frame.end_ns
        run.late_release_ns += paced.release_late_ns
        for (arb_id, data), t in drain(observer, offset_ns).items():
            # D's own write is its send, not its arrival
            if arb_id != MESSAGES["D"][0] and int.from_bytes(data[:2], "big") != WARM_UP:
                run.arrived[(int.from_bytes(data[:2], "big"), BY_ID[arb_id])] = t


def _order(times: dict[tuple[int, str], int], k: int) -> list[str]:
    return sorted(MESSAGES, key=lambda name: times.get((k, name), 1 << 62))


@dataclass
class Figures:
    """A paced run against its model: per message, latencies and errors (ns); the checks."""

    rows: dict[str, dict[str, float]]
    errors: list[int]
    missing: int
    wire_mismatches: int
    contested: int  # pairs of frames both pending when the first of them took the bus
    contested_on_wire: int  # of those, pairs of the paced node's (seen on the wire)
    won_on_wire: int  # of those, the lower identifier arrived first
    spacing: dict[str, tuple[int, int, int]]  # "CB": (bursts, model p50, measured p50)


def figures(run: Run, bursts: int) -> Figures:
    """Compare a paced run's arrivals with its model."""
    keys = [k for k in run.model_end if k in run.arrived]
    rows = {}
    for name in MESSAGES:
        mine = [k for k in keys if k[1] == name]
        if not mine:
            continue
        model = [run.model_end[k] - run.sent[k] for k in mine]
        measured = [run.arrived[k] - run.sent[k] for k in mine]
        error = [run.arrived[k] - run.model_end[k] for k in mine]
        rows[name] = {
            "wire_p50": percentile([run.model_end[k] - run.model_start[k] for k in mine], 50),
            "model_latency_p50": percentile(model, 50),
            "latency_p50": percentile(measured, 50),
            "latency_p99": percentile(measured, 99),
            "error_p50": percentile(error, 50),
            "error_p99": percentile(error, 99),
            "error_min": min(error),
        }
    # on the wire: the paced node's frames, by the observer's kernel timestamps
    wire_mismatches = sum(
        [n for n in _order(run.arrived, k) if n in PACED]
        != [n for n in _order(run.model_end, k) if n in PACED]
        for k in range(bursts)
    )
    contested = on_wire = won = 0
    for k in range(bursts):
        for i, x in enumerate(MESSAGES):
            for y in list(MESSAGES)[i + 1 :]:
                if (k, x) not in run.model_start or (k, y) not in run.model_start:
                    continue
                first = min(run.model_start[(k, x)], run.model_start[(k, y)])
                if max(run.sent[(k, x)], run.sent[(k, y)]) > first:
                    continue  # not both pending when the bus went to one of them
                contested += 1
                low, high = sorted((x, y), key=lambda n: MESSAGES[n][0])
                if x in PACED and y in PACED:
                    on_wire += 1
                    won += run.arrived.get((k, low), 1 << 62) < run.arrived.get((k, high), 0)
    spacing = {}
    for k in range(bursts):
        order = _order(run.model_end, k)
        for a, b in itertools.pairwise(order):
            if all((k, n) in run.arrived and (k, n) in run.model_end for n in (a, b)):
                gaps = spacing.setdefault(a + b, ([], []))
                gaps[0].append(run.model_end[(k, b)] - run.model_end[(k, a)])
                gaps[1].append(run.arrived[(k, b)] - run.arrived[(k, a)])
    return Figures(
        rows=rows,
        errors=[run.arrived[k] - run.model_end[k] for k in keys],
        missing=bursts * len(MESSAGES) - len(keys),
        wire_mismatches=wire_mismatches,
        contested=contested,
        contested_on_wire=on_wire,
        won_on_wire=won,
        spacing={
            pair: (len(m), percentile(m, 50), percentile(g, 50))
            for pair, (m, g) in sorted(spacing.items())
        },
    )


def analyse(
    unpaced: Run,
    paced: dict[int, Run],
    wake_ns: Sequence[int],
    offset_uncertainty_ns: int,
    bursts: int,
) -> list[str]:
    """Print the figures (and ``metric`` lines); return the checks that failed."""
    problems = []
    us = 1e-3
    vcan_lat = [unpaced.arrived[k] - unpaced.sent[k] for k in unpaced.sent if k in unpaced.arrived]
    if len(vcan_lat) != len(unpaced.sent):
        problems.append(f"unpaced: {len(unpaced.sent) - len(vcan_lat)} frames never arrived")
    vcan_gap = percentile(
        [
            unpaced.arrived[(k, b)] - unpaced.arrived[(k, a)]
            for k in range(bursts)
            for a, b in zip(MESSAGES, list(MESSAGES)[1:], strict=False)
            if (k, a) in unpaced.arrived and (k, b) in unpaced.arrived
        ],
        50,
    )
    floor = figures(paced[FLOOR_BITRATE], bursts)
    tolerance = percentile(floor.errors, 99)
    eps = offset_uncertainty_ns + 2_000  # the clock mapping, the float timestamp's resolution
    print(
        f"vcan unpaced: latency p50 {percentile(vcan_lat, 50) * us:.0f} µs p99 "
        f"{percentile(vcan_lat, 99) * us:.0f} µs, spacing p50 {vcan_gap * us:.0f} µs, arrival "
        f"orders {sorted({''.join(_order(unpaced.arrived, k)) for k in range(bursts)})} (vcan "
        f"has no arbitration); Condition.wait(1 ms) late p50 "
        f"{percentile(wake_ns, 50) * us:.0f} µs p99 {percentile(wake_ns, 99) * us:.0f} µs"
    )
    print(
        f"floor: paced at {FLOOR_BITRATE // 1_000_000} Mbit/s (model times ~0), error p50 "
        f"{percentile(floor.errors, 50) * us:.0f} µs p99 {tolerance * us:.0f} µs: the tolerance; "
        f"clock offset ±{offset_uncertainty_ns * us:.1f} µs"
    )
    metric("vcan_floor_latency_p50_us", percentile(vcan_lat, 50) * us)
    metric("vcan_floor_latency_p99_us", percentile(vcan_lat, 99) * us)
    metric("vcan_floor_spacing_p50_us", vcan_gap * us)
    metric("wake_late_p50_us", percentile(wake_ns, 50) * us)
    metric("wake_late_p99_us", percentile(wake_ns, 99) * us)
    metric("pace_floor_error_p50_us", percentile(floor.errors, 50) * us)
    metric("pace_tolerance_us", tolerance * us)
    contested = 0
    for bitrate, run in paced.items():
        fig = floor if bitrate == FLOOR_BITRATE else figures(run, bursts)
        tag = "pacefloor" if bitrate == FLOOR_BITRATE else f"pace{bitrate // 1000}k"
        print(
            f"{tag}: {bitrate} bit/s, {bursts} bursts; model orders "
            f"{sorted({''.join(_order(run.model_end, k)) for k in range(bursts)})}; wire order "
            f"differs from the model's in {fig.wire_mismatches} bursts; {fig.contested} pairs "
            f"contested, {fig.contested_on_wire} of the paced node's, the lower identifier "
            f"first on the wire in {fig.won_on_wire}; missing {fig.missing}"
        )
        print(
            f"  {'msg':3} {'id':>8} {'B':>2} {'wire':>6} {'model latency p50':>17} "
            f"{'measured p50':>12} {'p99':>7} {'error p50':>9} {'p99':>7} {'min':>6} µs"
        )
        for name, row in fig.rows.items():
            arb_id, n = MESSAGES[name]
            print(
                f"  {name:3} {arb_id:08X} {n:2} {row['wire_p50'] * us:6.0f} "
                f"{row['model_latency_p50'] * us:17.0f} "
                f"{row['latency_p50'] * us:12.0f} {row['latency_p99'] * us:7.0f} "
                f"{row['error_p50'] * us:9.0f} {row['error_p99'] * us:7.0f} "
                f"{row['error_min'] * us:6.0f}"
            )
            for what, value in row.items():
                metric(f"{tag}_{name}_{what}_us", value * us)
            if row["error_min"] < -eps:
                problems.append(f"{tag} {name}: arrived {-row['error_min'] * us:.0f} µs early")
            if bitrate != FLOOR_BITRATE and row["error_p50"] > tolerance:
                problems.append(
                    f"{tag} {name}: error p50 {row['error_p50'] * us:.0f} µs > tolerance "
                    f"{tolerance * us:.0f} µs"
                )
        for pair, (count, model_gap, gap) in fig.spacing.items():
            print(
                f"  spacing {pair[0]}->{pair[1]} ({count} bursts): model p50 "
                f"{model_gap * us:.0f} µs, measured p50 {gap * us:.0f} µs"
            )
            if bitrate == FLOOR_BITRATE or count < bursts // 4 or "D" in pair:
                continue  # D's arrival is the paced node's hand-over, not a wire timestamp
            metric(f"{tag}_spacing_{pair}_model_us", model_gap * us)
            metric(f"{tag}_spacing_{pair}_us", gap * us)
            if abs(gap - model_gap) > tolerance:
                problems.append(
                    f"{tag} spacing {pair}: {gap * us:.0f} µs, model {model_gap * us:.0f} µs"
                )
            if vcan_gap > model_gap / 4:
                problems.append(f"{tag}: vcan's own spacing is not well below {pair}'s")
        for what in ("missing", "wire_mismatches", "contested", "contested_on_wire"):
            metric(f"{tag}_{what}", getattr(fig, what))
        metric(f"{tag}_won_on_wire", fig.won_on_wire)
        if fig.missing:
            problems.append(f"{tag}: {fig.missing} frames never arrived (or were never carried)")
        if fig.wire_mismatches:
            problems.append(f"{tag}: wire order differs from the model's: {fig.wire_mismatches}")
        if fig.won_on_wire != fig.contested_on_wire:
            problems.append(f"{tag}: a higher identifier won a contested pair on the wire")
        if bitrate != FLOOR_BITRATE:
            contested += fig.contested_on_wire
    if not contested:
        problems.append("no two frames of the paced node were ever both pending")
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("channel")
    parser.add_argument("--interface", default="socketcan")
    parser.add_argument("--bitrate", type=int, action="append", help="bit/s (repeatable)")
    parser.add_argument("--bursts", type=int, default=40)
    parser.add_argument("--period-ms", type=float, default=80.0)
    parser.add_argument("--blocks", type=int, default=4, help="interleaved blocks of bursts")
    args = parser.parse_args(argv)
    bitrates = [FLOOR_BITRATE, *(args.bitrate or [10_000])]
    period_s = args.period_ms / 1e3
    offset_ns, uncertainty_ns = clock_offset_ns()
    wake = wake_lateness_ns()
    unpaced = run_unpaced(args.interface, args.channel, args.bursts, period_s, offset_ns)
    # the runs in interleaved blocks, so that the floor and the bitrates sample the same
    # stretch of the host's load (on a shared machine it changes from second to second)
    paced = {bitrate: Run() for bitrate in bitrates}
    size = -(-args.bursts // args.blocks)
    for first in range(0, args.bursts, size):
        numbers = range(first, min(first + size, args.bursts))
        for bitrate in bitrates:
            run_paced(
                args.interface, args.channel, bitrate, numbers, period_s, offset_ns, paced[bitrate]
            )
    problems = analyse(unpaced, paced, wake, uncertainty_ns, args.bursts)
    for problem in problems:
        print(f"FAILED: {problem}")
    if not problems:
        print("ok: paced frames arrive at the wire model's times, in its arbitration order")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
