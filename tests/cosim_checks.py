"""Checks of a co-simulation trace shared by the host tests (tests/test_cosim.py) and
the SocketCAN VM test (tests/vm/guest_checks.py): the same oracle either way."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from can_bridge.trace import EVENTS_TOPIC, INTERNALS_TOPIC, TRUTH_TOPIC, TraceReader


def pulse_ratio(trace: TraceReader) -> tuple[float, float, float]:
    """Measured dl/dl0 at the pulse edges, and K_e, K_D from the run's parameters."""
    meta = trace.metadata()
    k_e = float(meta["plant_parameters"]["rope_stiffness_N_m"])
    k_d = float(json.loads(meta["scenario"]["controller.k_d_n_per_m"]))
    assert float(meta["plant_parameters"]["rope_model"]) == 0  # the linear rope
    t, l = trace.series(TRUTH_TOPIC, "extension_m")
    ti, l0 = trace.series(INTERNALS_TOPIC, "l0_m")
    # settled levels: the last 0.2 s before each edge of l0 (edges every 2 s from 1.5 s)
    levels, nominal = [], []
    for t_edge in np.arange(1.5, t[-1], 2.0):
        window = (t > t_edge - 0.2) & (t < t_edge - 0.01)
        levels.append(float(np.mean(l[window])))
        nominal.append(float(np.interp(t_edge - 0.05, ti, l0)))
    dl = np.abs(np.diff(levels))
    dl0 = np.abs(np.diff(nominal))
    assert len(dl) >= 2
    assert np.all(dl0 > 0.019)
    return float(np.mean(dl / dl0)), k_e, k_d


def safe_state_after_kill(trace: TraceReader, kill_at_s: float, timeout_s: float) -> float:
    """Time from the last command applied to the spools reaching neutral."""
    events = [d for _, _, d in trace.messages([EVENTS_TOPIC])]
    entered = [e for e in events if e["kind"] == "safe_state_entered"]
    assert entered, events
    assert entered[0]["detail"]["reason"] == "TIMEOUT"
    t_cmd, _ = trace.series("/can/decoded/ValveCommand", "SpoolCommand")
    last_cmd = float(t_cmd[t_cmd <= kill_at_s + 0.1].max())
    t_safe = entered[0]["detail"]["t_s"]
    delay = t_safe - last_cmd
    assert 0 < delay <= timeout_s + 1e-6, delay  # trace times are whole ns
    # neutral really reaches the FMU: the spool goes to zero and stays there
    t, spool_in = trace.series(TRUTH_TOPIC, "spool_position")
    after = t > t_safe + 0.3
    assert np.all(np.abs(spool_in[after]) < 0.02)
    return delay


def run_lockstep(name: str | Path, tmp_path: Path) -> Path:
    """One shipped (or given) scenario in lockstep on its own virtual bus; its trace."""
    from can_bridge.bus import BusConfig
    from hilcan import launcher
    from hilcan.scenario import load_scenario

    scenario = load_scenario(name)
    out = tmp_path / f"{scenario.name}.mcap"
    config = BusConfig(interface="virtual", channel=f"hilcan-test-{scenario.name}")
    return launcher.run(scenario, config, out, show_progress=False, say=lambda _: None).trace
