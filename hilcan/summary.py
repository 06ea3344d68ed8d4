"""The summary of a run, computed from its merged trace (so it is the same for
an embedded run, a two-process run, or a trace someone sends you)."""

from __future__ import annotations

import collections
import json
from pathlib import Path

import numpy as np

from can_bridge.trace import EVENTS_TOPIC, TRUTH_TOPIC, TraceReader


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
    out.update(_plant_metrics(reader, meta))
    for key in ("lateness_p99_s", "latency_p50_s", "latency_p99_s", "latency_max_s"):
        value = bridge.get(key)
        if isinstance(value, float) and np.isfinite(value):
            out[key.replace("_s", " ms").replace("_", " ")] = round(value * 1e3, 3)
    return out


def _plant_metrics(reader: TraceReader, meta: dict[str, dict[str, str]]) -> dict[str, object]:
    """The figures of the plant's own control program (``run_metrics`` of
    ``controller/plants/<plant>.py``), when the trace says which plant it ran."""
    from controller.app import control_plants, plant_module

    plant = meta.get("scenario", {}).get("run.plant", "stick_cylinder")
    if plant not in control_plants() or not reader.topics().get(TRUTH_TOPIC):
        return {}
    return plant_module(plant).run_metrics(reader)


def _dt(reader: TraceReader) -> float:
    try:
        return float(reader.metadata()["bridge"]["dt_s"])
    except (KeyError, ValueError):
        return float("nan")
