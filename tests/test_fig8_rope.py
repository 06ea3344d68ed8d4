"""Fig 8 of Salcudean et al. in numbers (eq 42) with the stiffening rope of the shipped
``pulsed_stiffening`` scenario: the pulsed run gives the paper's δl and δf, while least
squares on the environment-identification run with the same rope still gives K_e of
about 2.5e5 N/m (eq 37). The two paper numbers are the oracle; the simulation gives the
figures."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import MappingProxyType

import pytest

from can_bridge.bus import BusConfig
from can_bridge.trace import TraceReader
from hilcan import launcher
from hilcan.commands.identify import identify_environment
from hilcan.scenario import load_scenario
from hilcan.summary import summarise

PAPER_DL_M = 0.0074  # eq 42
PAPER_DF_N = 1146.1  # eq 42
PAPER_KE_LS_N_M = 2.5e5  # eq 37

ROPE_KEYS = ("rope_model", "rope_stiffness_min_N_m", "rope_stiffness_N_m", "rope_stretch_full_m")


def run(scenario, out: Path) -> Path:
    launcher.run(
        scenario, BusConfig(interface="virtual"), out, show_progress=False, say=lambda *a: None
    )
    return out


@pytest.fixture(scope="module")
def shipped():
    return load_scenario("pulsed_stiffening")


def test_the_scenario_is_the_pulsed_run_with_the_stiffening_rope(shipped) -> None:
    linear = load_scenario("pulsed")
    assert shipped.presets == ("fig8",)
    assert shipped.plant_parameters["rope_model"] == 1
    assert shipped.trajectory == linear.trajectory  # the same pulses: only the rope differs
    assert shipped.controller == linear.controller
    changed = {
        k
        for k in shipped.plant_parameters
        if shipped.plant_parameters[k] != linear.plant_parameters.get(k)
    }
    assert changed <= set(ROPE_KEYS)


def test_the_pulsed_run_gives_the_papers_dl_and_df(shipped, tmp_path: Path) -> None:
    summary = summarise(run(shipped, tmp_path / "pulsed.mcap"))
    dl_m = summary["Fig 8 dl mm"] / 1e3
    df_n = summary["Fig 8 df N"]
    assert dl_m == pytest.approx(PAPER_DL_M, rel=0.10), summary
    assert df_n == pytest.approx(PAPER_DF_N, rel=0.10), summary
    # so K_e = df/dl is the paper's pulsed value, well below the least-squares one
    assert summary["Fig 8 K_e = df/dl N/m"] == pytest.approx(1.55e5, rel=0.15)
    assert summary["Fig 8 dl0 mm"] == pytest.approx(20.0, rel=0.01)


def test_least_squares_on_the_identification_run_still_gives_eq37(shipped, tmp_path: Path) -> None:
    env = load_scenario("environment_id")
    rope = {k: shipped.plant_parameters[k] for k in ROPE_KEYS}
    env = dataclasses.replace(
        env, plant_parameters=MappingProxyType(dict(env.plant_parameters) | rope)
    )
    trace = run(env, tmp_path / "env.mcap")
    est = identify_environment(TraceReader(trace), "sensors", 50.0, None)
    assert est["K_e_N_per_m"] == pytest.approx(PAPER_KE_LS_N_M, rel=0.15)
