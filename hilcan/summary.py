"""The summary of a run, computed from its merged trace (so it is the same for
an embedded run, a two-process run, or a trace someone sends you)."""

from __future__ import annotations

import collections
import json
from pathlib import Path

import numpy as np

from can_bridge.trace import EVENTS_TOPIC, INTERNALS_TOPIC, TRUTH_TOPIC, TraceReader


def summarise(path: Path) -> dict[str, object]:
    """Cycles, deadline misses, faults, peak contact force, tracking errors."""
    reader = TraceReader(path)
    meta = reader.metadata()
    bridge = json.loads(meta.get("bridge_summary", {}).get("json", "{}"))
    controller = json.loads(meta.get("controller_summary", {}).get("json", "{}"))
    events = collections.Counter(d.get("kind", "?") for _, _, d in reader.messages([EVENTS_TOPIC]))
    topics = reader.topics()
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
    if topics.get(TRUTH_TOPIC):
        _, force = reader.series(TRUTH_TOPIC, "load_pin_force_N")
        _, contact = reader.series(TRUTH_TOPIC, "contact")
        in_contact = contact > 0.5
        peak = float(np.max(np.abs(force[in_contact]))) if in_contact.any() else 0.0
        out["peak contact force N"] = round(peak, 1)
        out["time in contact s"] = round(float(in_contact.mean()) * len(force) * _dt(reader), 3)
    if topics.get(INTERNALS_TOPIC):
        _, l0 = reader.series(INTERNALS_TOPIC, "l0_m")
        _, ld = reader.series(INTERNALS_TOPIC, "l_d_m")
        _, l = reader.series(INTERNALS_TOPIC, "l_m")
        ok = np.isfinite(l0) & np.isfinite(l) & np.isfinite(ld)
        if ok.any():
            out["tracking RMS l0-l mm"] = round(1e3 * float(np.sqrt(np.mean((l0 - l)[ok] ** 2))), 3)
            out["tracking RMS l_d-l mm"] = round(
                1e3 * float(np.sqrt(np.mean((ld - l)[ok] ** 2))), 3
            )
            out["tracking max |l0-l| mm"] = round(1e3 * float(np.max(np.abs(l0 - l)[ok])), 3)
    for key in ("lateness_p99_s", "latency_p50_s", "latency_p99_s", "latency_max_s"):
        value = bridge.get(key)
        if isinstance(value, float) and np.isfinite(value):
            out[key.replace("_s", " ms").replace("_", " ")] = round(value * 1e3, 3)
    return out


def _dt(reader: TraceReader) -> float:
    try:
        return float(reader.metadata()["bridge"]["dt_s"])
    except (KeyError, ValueError):
        return float("nan")
