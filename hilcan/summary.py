"""The summary of a run, computed from its merged trace (so it is the same for
an embedded run, a two-process run, or a trace someone sends you)."""

from __future__ import annotations

import bisect
import collections
import json
import math
from pathlib import Path

import numpy as np

from can_bridge.node import VALVE_TOPIC
from can_bridge.trace import EVENTS_TOPIC, TRUTH_TOPIC, TraceReader
from controller.node import TIMELINE_TOPIC

#: The segments of a command's latency, in order, and how each is computed, from the
#: realtime timeline: the bridge's valve record and the controller's timeline.
SEGMENTS = (
    ("sensors to controller", "sensor_sent_ns", "sensors_rx_ns"),
    ("controller decode + law", "sensors_rx_ns", "law_done_ns"),
    ("controller encode + send", "law_done_ns", "command_sent_ns"),
    ("command to bridge", "command_sent_ns", "command_rx_ns"),
    ("total", "sensor_sent_ns", "command_rx_ns"),
)

#: Realtime: the summary says the rate cannot be held when more than this fraction
#: of the cycles missed their command or were skipped.
MISS_THRESHOLD = 0.01


def summarise(path: Path) -> dict[str, object]:
    """Cycles, deadline misses, faults, peak contact force, tracking errors."""
    reader = TraceReader(path)
    meta = reader.metadata()
    bridge = json.loads(meta.get("bridge_summary", {}).get("json", "{}"))
    controller = json.loads(meta.get("controller_summary", {}).get("json", "{}"))
    events = collections.Counter(d.get("kind", "?") for _, _, d in reader.messages([EVENTS_TOPIC]))
    out: dict[str, object] = {
        "cycles": bridge.get("cycles", "?"),
        "controller cycles": controller.get("cycles", "?"),
        "late or missing commands": bridge.get("commands_late", "?"),
        "deadline misses": events.get("deadline_miss", 0),
        "safe-state entries": events.get("safe_state_entered", 0),
        "controller faults": events.get("controller_fault", 0),
        "frames dropped (bridge)": bridge.get("frames_dropped", {}),
        "frames dropped (controller)": controller.get("frames_dropped", {}),
    }
    if bridge.get("partial_command_sets"):  # a machine whose command takes several frames
        out["partial command sets dropped"] = bridge["partial_command_sets"]
    if meta.get("bridge", {}).get("mode") == "realtime":
        out["stale commands dropped"] = bridge.get("stale_commands", "?")
        out["cycles skipped (bridge)"] = bridge.get("cycles_skipped", "?")
        out["sensor sets skipped (controller)"] = controller.get("sets_skipped", "?")
        verdict = overload_verdict(bridge, controller, _dt(reader))
        if verdict:
            out["overload"] = verdict
        breakdown = latency_breakdown(reader)
        if breakdown:
            out["latency p50 µs"] = " | ".join(
                f"{name} {v['p50_us']:.0f}" for name, v in breakdown.items()
            )
    out.update(_plant_metrics(reader, meta))
    out.update(bus_lines(bridge.get("bus")))
    for key in ("lateness_p99_s", "latency_p50_s", "latency_p99_s", "latency_max_s"):
        value = bridge.get(key)
        if isinstance(value, float) and np.isfinite(value):
            out[key.replace("_s", " ms").replace("_", " ")] = round(value * 1e3, 3)
    return out


def bus_lines(bus: object) -> dict[str, str]:
    """The wire model's figures of a run (lockstep with ``--bus-timing``), else nothing:
    its timing, bitrate, measured load and longest queue, and per message the latency
    (queueing + wire time) p50 / max."""
    if not isinstance(bus, dict) or not bus.get("latency_us"):
        return {}
    rate = f"{bus['bitrate'] / 1000:g} kbit/s"
    if bus.get("data_bitrate"):
        rate += f" / {bus['data_bitrate'] / 1000:g} kbit/s data"
    return {
        "bus (wire model)": f"{bus['timing']} timing at {rate}: measured load "
        f"{bus['load']:.1%}, longest queue {bus['max_backlog']} frames, "
        f"{bus.get('commands_applied', '?')} commands arrived within the run",
        "bus latency p50/max µs": " | ".join(
            f"{name} {v['latency_p50_us']:.0f}/{v['latency_max_us']:.0f}"
            for name, v in bus["latency_us"].items()
        ),
    }


def overload_verdict(
    bridge: dict[str, object], controller: dict[str, object], dt_s: float
) -> str | None:
    """``"cannot hold N Hz here: cycle cost p99 X µs (...; could hold about M Hz)"``
    when the misses (late, missing or skipped cycles) exceed :data:`MISS_THRESHOLD`,
    else ``None``.

    X is the loop's cycle cost: the bridge's p99 work per cycle plus the
    controller's (frame-in to frame-out each), since a command is in time only
    when both fit in one period; M is 1/X, rounded down to two figures.
    """
    cycles = bridge.get("cycles")
    late, skipped = bridge.get("commands_late", 0), bridge.get("cycles_skipped", 0)
    if not isinstance(cycles, int) or cycles <= 0 or not math.isfinite(dt_s) or dt_s <= 0:
        return None
    if not isinstance(late, int) or not isinstance(skipped, int):
        return None
    if (late + skipped) / cycles <= MISS_THRESHOLD:
        return None
    costs = {}
    for name, stats in (("bridge", bridge), ("controller", controller)):
        value = stats.get("cycle_cost_p99_s")
        if isinstance(value, float) and math.isfinite(value):
            costs[name] = value
    rate = f"{1 / dt_s:.0f} Hz"
    if not costs:
        return f"cannot hold {rate} here: {late + skipped} of {cycles} cycles missed"
    total = sum(costs.values())
    parts = " + ".join(f"{name} {v * 1e6:.0f}" for name, v in costs.items())
    return (
        f"cannot hold {rate} here: cycle cost p99 {total * 1e6:.0f} µs "
        f"({parts} µs; could hold about {_two_figures_down(1 / total):g} Hz)"
    )


def latency_breakdown(reader: TraceReader) -> dict[str, dict[str, float]]:
    """Each applied command's latency cut into its segments (see :data:`SEGMENTS`).

    The bridge's valve records (sensor set sent, applied command read) are joined
    with the controller's timeline (set read, law done, command sent) on the cycle
    the command echoes, within the bridge's window; both sides stamp with the one
    monotonic clock of the host. Returns ``{segment: {"p50_us", "p99_us", "n"}}``,
    empty when the trace has no realtime timeline.
    """
    topics = reader.topics()
    if not topics.get(VALVE_TOPIC) or not topics.get(TIMELINE_TOPIC):
        return {}
    by_echo: dict[int, list[tuple[int, dict[str, int]]]] = collections.defaultdict(list)
    for _, _, d in reader.messages([TIMELINE_TOPIC]):
        by_echo[int(d["cycle"]) % 256].append((int(d["command_sent_ns"]), d))
    for rows in by_echo.values():
        rows.sort(key=lambda row: row[0])
    samples: dict[str, list[float]] = {name: [] for name, _, _ in SEGMENTS}
    for _, _, v in reader.messages([VALVE_TOPIC]):
        if v.get("applied_cycle", -1) < 0 or v.get("command_rx_ns", -1) < 0:
            continue
        rows = by_echo.get(int(v["applied_cycle"]) % 256, [])
        i = bisect.bisect_right(rows, int(v["command_rx_ns"]), key=lambda row: row[0]) - 1
        if i < 0 or rows[i][1]["sensors_rx_ns"] < v["sensor_sent_ns"]:
            continue  # no controller cycle answered this set inside its window
        times = {
            **rows[i][1],
            "sensor_sent_ns": v["sensor_sent_ns"],
            "command_rx_ns": v["command_rx_ns"],
        }
        for name, start, end in SEGMENTS:
            samples[name].append((int(times[end]) - int(times[start])) / 1e3)
    if not samples["total"]:
        return {}
    return {
        name: {
            "p50_us": float(np.percentile(xs, 50)),
            "p99_us": float(np.percentile(xs, 99)),
            "n": float(len(xs)),
        }
        for name, xs in samples.items()
    }


def _two_figures_down(x: float) -> float:
    """``x`` rounded down to two significant figures (1234 -> 1200)."""
    if x <= 0 or not math.isfinite(x):
        return 0.0
    unit = 10 ** (math.floor(math.log10(x)) - 1)
    return math.floor(x / unit) * unit


def _plant_metrics(reader: TraceReader, meta: dict[str, dict[str, str]]) -> dict[str, object]:
    """The figures of the run's control program (``run_metrics`` of
    ``controller/plants/<plant>.py``, or of the user's ``[run] app``), when the trace says
    which it ran."""
    from hilcan.figures import program_of

    program = program_of(reader)
    if program is None or not reader.topics().get(TRUTH_TOPIC):
        return {}
    return dict(program.run_metrics(reader))


def _dt(reader: TraceReader) -> float:
    try:
        return float(reader.metadata()["bridge"]["dt_s"])
    except (KeyError, ValueError):
        return float("nan")
