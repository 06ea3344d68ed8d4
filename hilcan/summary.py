"""The summary of a run, computed from its merged trace (so it is the same for
an embedded run, a two-process run, or a trace someone sends you)."""

from __future__ import annotations

import collections
import importlib
import json
import math
from pathlib import Path

import numpy as np

from can_bridge.trace import EVENTS_TOPIC, TRUTH_TOPIC, TraceReader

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
    if meta.get("bridge", {}).get("mode") == "realtime":
        out["stale commands dropped"] = bridge.get("stale_commands", "?")
        out["cycles skipped (bridge)"] = bridge.get("cycles_skipped", "?")
        out["sensor sets skipped (controller)"] = controller.get("sets_skipped", "?")
        verdict = overload_verdict(bridge, controller, _dt(reader))
        if verdict:
            out["overload"] = verdict
    out.update(_plant_metrics(reader, meta))
    for key in ("lateness_p99_s", "latency_p50_s", "latency_p99_s", "latency_max_s"):
        value = bridge.get(key)
        if isinstance(value, float) and np.isfinite(value):
            out[key.replace("_s", " ms").replace("_", " ")] = round(value * 1e3, 3)
    return out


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


def _two_figures_down(x: float) -> float:
    """``x`` rounded down to two significant figures (1234 -> 1200)."""
    if x <= 0 or not math.isfinite(x):
        return 0.0
    unit = 10 ** (math.floor(math.log10(x)) - 1)
    return math.floor(x / unit) * unit


def _plant_metrics(reader: TraceReader, meta: dict[str, dict[str, str]]) -> dict[str, object]:
    """The figures of the plant's own control program (``run_metrics`` of
    ``controller/<plant>.py``), when the trace says which plant it ran."""
    from controller.app import APPS

    plant = meta.get("scenario", {}).get("run.plant", "stick_cylinder")
    if plant not in APPS or not reader.topics().get(TRUTH_TOPIC):
        return {}
    return importlib.import_module(APPS[plant]).run_metrics(reader)


def _dt(reader: TraceReader) -> float:
    try:
        return float(reader.metadata()["bridge"]["dt_s"])
    except (KeyError, ValueError):
        return float("nan")
