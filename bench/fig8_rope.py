"""Calibrate the stiffening rope (``rope_model = 1``) to the stick cylinder's Fig 8.

Salcudean et al. §5.4 (eq 42) read δl = 7.4 mm and δf = 1146.1 N for δl₀ = 20 mm in
the pulsed run (K_e = δf/δl = 1.55e5 N/m), against K_e = 2.5e5 N/m from least squares
on the environment-identification run (eq 37), and blamed the rope's nonlinearity. This
script searches the three parameters of the stiffening rope (stiffness at first contact
``rope_stiffness_min_N_m``, stiffness reached at ``rope_stretch_full_m``,
``rope_stiffness_N_m``) so that both runs give those numbers:

1. a grid scored by a quasi-static surrogate (the pulsed levels from the dc balance of
   eq 12 with the rope's force law; the least-squares slope of that law over the
   ``environment_id`` trajectory), then
2. the real lockstep co-simulation over CAN (the shipped ``pulsed`` and
   ``environment_id`` scenarios with the candidate rope), scored on the run summary's
   "Fig 8 dl mm" / "Fig 8 df N" and on ``hilcan identify environment``: first the
   surrogate's best, whose difference from the surrogate then corrects the surrogate's
   bias for a re-ranking, then the best of that re-ranking.

The score is the larger relative error of δl and δf, plus any excess of the least-squares
K_e beyond 10 % of 2.5e5 N/m. Note that in steady state ``δf ≈ K_D (δl₀ − δl)`` (eq 12-13:
``H`` has dc gain ``1/K_D``), so with K_D = 1e5 N/m the paper's δl = 7.4 mm gives δf near
1260 N, not 1146 N: δf ends up 5-10 % above the paper's whatever the rope.

Run: ``python -m bench.fig8_rope`` (about three minutes on a shared 2-core machine; prints
every candidate and the winner). The winner's values are those of
``hilcan/scenarios/pulsed_stiffening.toml``.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import tempfile
from pathlib import Path
from types import MappingProxyType

import numpy as np
from scipy.optimize import brentq

from can_bridge.bus import BusConfig
from can_bridge.trace import TraceReader
from hilcan import launcher
from hilcan.commands.identify import identify_environment
from hilcan.scenario import Scenario, load_scenario, with_overrides
from hilcan.summary import summarise

#: The paper's figures (eq 42 and eq 37): the oracle.
PAPER_DL_M = 0.0074
PAPER_DF_N = 1146.1
PAPER_KE_LS_N_M = 2.5e5

CONTACT_M = 0.45


def rope_force_n(stretch_m: np.ndarray, k0: float, k: float, full_m: float) -> np.ndarray:
    """The stiffening rope's spring force (plant_fmu/stick_cylinder/model.c, model 1), N."""
    s = np.maximum(np.asarray(stretch_m, dtype=float), 0.0)
    low = k0 * s + 0.5 * (k - k0) * s * s / full_m
    high = 0.5 * (k0 + k) * full_m + k * (s - full_m)
    return np.where(s <= full_m, low, high)


def rope_parameters(k0: float, k: float, full_m: float) -> dict[str, float | int]:
    """The ``[plant]`` keys of a candidate."""
    return {
        "rope_model": 1,
        "rope_stiffness_min_N_m": float(k0),
        "rope_stiffness_N_m": float(k),
        "rope_stretch_full_m": float(full_m),
    }


def surrogate(k0: float, k: float, full_m: float, k_d: float, l0_ls: np.ndarray) -> tuple:
    """Quasi-static (δl, δf, least-squares K_e) of a candidate rope.

    The pulsed levels solve ``K_D (l₀ − l) = F(l − l_c)`` (eq 12's balance with the rope's
    force law) for l₀ = 0.47 and 0.49 m; the least-squares K_e is the slope of ``F`` fitted
    with a free offset over the environment-id trajectory where ``F > 50 N``.
    """

    def level(l0: float) -> tuple[float, float]:
        s = brentq(lambda x: k_d * (l0 - CONTACT_M - x) - rope_force_n(x, k0, k, full_m), 0, 0.1)
        return s, float(rope_force_n(s, k0, k, full_m))

    (s1, f1), (s2, f2) = level(0.47), level(0.49)
    s = l0_ls - CONTACT_M
    f = rope_force_n(s, k0, k, full_m)
    sel = f > 50.0
    slope = float(np.polyfit(s[sel], f[sel], 1)[0])
    return s2 - s1, f2 - f1, slope


def with_rope(scenario: Scenario, rope: dict[str, float | int]) -> Scenario:
    """The scenario with the candidate rope in its ``[plant]`` parameters."""
    params = dict(scenario.plant_parameters) | rope
    return dataclasses.replace(scenario, plant_parameters=MappingProxyType(params))


def cosim(
    rope: dict[str, float | int], work: Path, pulsed_s: float | None = None
) -> dict[str, float]:
    """The candidate in the lockstep co-simulation: Fig 8 figures and least-squares K_e.

    ``pulsed_s`` shortens the pulsed run (default: the scenario's 12 s, as shipped).
    """
    out: dict[str, float] = {}
    pulsed = with_overrides(load_scenario("pulsed"), duration_s=pulsed_s)
    trace = work / "pulsed.mcap"
    quiet = {"show_progress": False, "say": lambda *a: None}
    launcher.run(with_rope(pulsed, rope), BusConfig(interface="virtual"), trace, **quiet)
    summary = summarise(trace)
    out["dl_mm"] = float(summary["Fig 8 dl mm"])
    out["df_n"] = float(summary["Fig 8 df N"])
    env = load_scenario("environment_id")
    trace = work / "env.mcap"
    launcher.run(with_rope(env, rope), BusConfig(interface="virtual"), trace, **quiet)
    est = identify_environment(TraceReader(trace), "sensors", 50.0, None)
    out["k_e_ls"] = float(est["K_e_N_per_m"])
    return out


def score(dl_m: float, df_n: float, k_ls: float) -> float:
    """The larger relative error of δl and δf, plus any excess of the least-squares K_e
    over a 10 % band around 2.5e5 N/m (the brief: δl, δf within 10 %, K_e "about" 2.5e5)."""
    e_dl = abs(dl_m - PAPER_DL_M) / PAPER_DL_M
    e_df = abs(df_n - PAPER_DF_N) / PAPER_DF_N
    e_k = abs(k_ls - PAPER_KE_LS_N_M) / PAPER_KE_LS_N_M
    return max(e_dl, e_df) + max(0.0, e_k - 0.10)


def search(top: int = 2) -> dict[str, object]:
    """Grid on the surrogate, then co-simulation with the surrogate's bias corrected.

    Stage 1 co-simulates the surrogate's best candidate and takes the difference of the
    co-simulated δl, δf and least-squares K_e from the surrogate's (the friction, valve
    and sampling the surrogate leaves out); stage 2 re-ranks the grid with that bias
    added and co-simulates the ``top`` best. The winner has the best co-simulated score.
    """
    env = load_scenario("environment_id")
    l0_ls = env.make_trajectory().values_m(np.arange(env.n_ticks))
    k_d = load_scenario("pulsed").controller.impedance.k_d_n_per_m
    grid = []
    for k0, k, full in itertools.product(
        np.linspace(0.0, 1.6e5, 17), np.linspace(1.6e5, 6.0e5, 23), [0.02, 0.03, 0.04, 0.05, 0.06]
    ):
        if k0 > k:
            continue
        grid.append((float(k0), float(k), float(full), *surrogate(k0, k, full, k_d, l0_ls)))

    def ranked(bias: tuple[float, float, float]) -> list[tuple]:
        return sorted(
            grid,
            key=lambda g: score(g[3] + bias[0], g[4] + bias[1], g[5] + bias[2]),
        )

    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:

        def co_simulate(g: tuple, stage: int) -> dict:
            rope = rope_parameters(*g[:3])
            got = cosim(rope, Path(tmp))
            row = {
                **rope,
                "stage": stage,
                "surrogate dl_mm": round(1e3 * g[3], 3),
                "surrogate df_n": round(g[4], 1),
                "surrogate k_e_ls": round(g[5], -2),
                **got,
                "score": score(got["dl_mm"] / 1e3, got["df_n"], got["k_e_ls"]),
            }
            print(json.dumps(row), flush=True)
            rows.append(row)
            return row

        first = ranked((0.0, 0.0, 0.0))[0]
        r = co_simulate(first, 1)
        bias = (r["dl_mm"] / 1e3 - first[3], r["df_n"] - first[4], r["k_e_ls"] - first[5])
        for g in ranked(bias)[:top]:
            if g[:3] != first[:3]:
                co_simulate(g, 2)
    best = min(rows, key=lambda r: r["score"])
    return {"candidates": rows, "bias": bias, "best": best}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--top", type=int, default=2, help="stage-2 candidates to co-simulate")
    args = parser.parse_args(argv)
    result = search(args.top)
    print("best:", json.dumps(result["best"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
