"""Every shipped scenario runs across two processes (DESIGN, standing rule: "every plant and
every scenario runs across two processes in the tests, not only in one process").

``hilcan run --interface udp_multicast`` inside a private network namespace (no traffic
leaves it) starts the bridge and the controller as separate processes, each loading the
scenario itself with the launcher's ``--duration`` and ``--rate`` overrides: the path that
crashed the two-link arm (``with_overrides`` assumed the cylinder's controller).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from test_cosim import netns_prefix

from can_bridge.trace import FRAMES_TOPIC, INTERNALS_TOPIC, TRUTH_TOPIC, TraceReader
from hilcan.scenario import list_scenarios, load_scenario

#: Plant time each scenario runs here, s: short, but past its faults' windows.
SHORT_S = 2.0


@pytest.mark.slow
@pytest.mark.parametrize("name", list_scenarios())
def test_every_shipped_scenario_runs_across_two_processes(name: str, tmp_path: Path) -> None:
    scenario = load_scenario(name)
    duration = min(scenario.run.duration_s, SHORT_S)
    out = tmp_path / f"{name}.mcap"
    cmd = [
        *netns_prefix(),
        sys.executable,
        "-m",
        "hilcan",
        "run",
        "--scenario",
        name,
        "--interface",
        "udp_multicast",
        "--duration",
        repr(duration),
        "--no-progress",
        "--json",
        "--out",
        str(out),
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout)  # stdout carries the JSON alone
    assert summary["trace"] == str(out)
    trace = TraceReader(out)
    nodes = {d["node"] for _, _, d in trace.messages([FRAMES_TOPIC])}
    assert nodes == {"bridge", "controller"}  # two processes, each recorded its own frames
    n_ticks = round(duration * scenario.run.rate_hz)
    truth_t, _ = trace.series(TRUTH_TOPIC, next(iter(_first_fields(trace, TRUTH_TOPIC))))
    assert len(truth_t) >= n_ticks  # the bridge ran the whole run
    # the controller ran its law on the bus's sensor sets for (nearly) every cycle
    internals = sum(1 for _ in trace.messages([INTERNALS_TOPIC]))
    assert internals >= 0.9 * n_ticks, (internals, n_ticks)


def _first_fields(trace: TraceReader, topic: str) -> list[str]:
    for _, _, record in trace.messages([topic]):
        return [k for k, v in record.items() if isinstance(v, int | float) and k != "t_s"]
    return []
