"""``hilcan analyze stability``: the Nyquist criterion on a scenario's contact loop.

For the stick cylinder (Salcudean et al. §3.3, eq 10): the loop of the position-based
impedance controller closed through the environment, built from the scenario — the
controller's M_D, B_D, K_D, tau of P^-1 and the position loop's K_p, K_v ([controller]),
the environment's K_e and B_e and the valve's spool lag ([plant]), and the position loop's
identified pole a of P(s) = a/(s + a) (eq 35: 4.55 1/s, which the stick cylinder's FMU
reproduces; or --pole, or --pole-from a position-mode trace, as `hilcan identify position`
does), which gives the valve's velocity gain G = a/K_p — sampled at the scenario's rate
(ZOH; the law's backward-Euler filter and differences). Prints the
verdict (encirclements of -1, unstable closed-loop poles), the gain and phase margins,
and the continuous-time eq 10 for comparison; draws the polar plot as a PNG.

With the stiffening rope (rope_model = 1) K_e is the largest stiffness it reaches,
rope_stiffness_N_m (the worst case for stability).

The linear verdict is followed by the extended one (controller/describing.py): harmonic
balance with the describing function of the valve's nonlinearities (the deadband
compensation u_s of eq 34, the command's saturation, the spool lag and overlap), the oil
column and the seal friction: "stable", "unstable" or "limit cycle predicted: ~X Hz,
amplitude Y". Where it and the linear verdict disagree, the orbits of the sampled loop on the
same reduced model (the rod displaced from its rest at the trajectory's first l0, 3 s) decide,
on a line of their own; the last line is the extended verdict.

A plant whose control program provides ``stability(scenario, plant_parameters, pose)``
(e.g. the multivariable criterion of eq 30 at a pose, --pose X,Z,PHI) is analysed
by it; the command prints its report and draws its figure.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from hilcan.errors import ConfigError

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from controller.describing import NonlinearResult
    from controller.stability import LoopParameters, StabilityResult
    from hilcan.scenario import Scenario

log = logging.getLogger(__name__)

#: The stick cylinder's identified position-loop pole, 1/s (eq 35).
PAPER_POLE_PER_S = 4.55

PLANTS = ("stick_cylinder",)


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "analyze",
        help="analyse a scenario's control loop before running it (stability)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    verbs = p.add_subparsers(dest="analyze_command", metavar="WHAT", required=True)
    st = verbs.add_parser("stability", help="Nyquist verdict and margins of eq 10 (PNG plot)")
    st.add_argument(
        "scenario", nargs="?", default="pulsed", help="file or shipped name (default pulsed)"
    )
    pole = st.add_mutually_exclusive_group()
    pole.add_argument(
        "--pole",
        type=float,
        metavar="A",
        help=f"position-loop pole a of P = a/(s+a), 1/s (default {PAPER_POLE_PER_S}, eq 35)",
    )
    pole.add_argument(
        "--pole-from",
        type=Path,
        metavar="TRACE",
        help="identify a from a position-mode trace (hilcan identify position)",
    )
    st.add_argument(
        "--valve-lag",
        type=float,
        metavar="S",
        help="spool time constant after P, s (default: the plant's spool_time_constant_s; "
        "0 gives eq 35 alone)",
    )
    st.add_argument(
        "--model",
        choices=["pd", "eq35"],
        default="pd",
        help="position loop P: pd = the scenario's eq 33 PD around the valve, its velocity "
        "gain G = a/K_p from the pole (default); eq35 = a/(s+a) and the spool lag",
    )
    st.add_argument(
        "--rate", type=float, metavar="HZ", help="control rate (default the scenario's)"
    )
    st.add_argument(
        "--pose",
        metavar="X,Z,PHI",
        help="task pose to linearise at (a plant whose program analyses at a pose: m, m, rad; "
        "default the steady state at the trajectory's target)",
    )
    st.add_argument("--png", type=Path, metavar="PATH", help="write the Nyquist plot here")
    st.add_argument("--json", action="store_true", help="print the result as JSON")
    return p


def _plant_defaults(plant: str) -> dict[str, float]:
    from plant_fmu import load_plant

    return {
        v.name: float(v.start)
        for v in load_plant(plant).variables
        if v.causality == "parameter" and isinstance(v.start, (int, float))
    }


def loop_parameters(
    scenario: Scenario,
    pole_per_s: float = PAPER_POLE_PER_S,
    valve_lag_s: float | None = None,
    position_model: str = "pd",
) -> LoopParameters:
    """The loop of eq 10 from a stick-cylinder scenario.

    Parameters
    ----------
    scenario : Scenario
        A scenario of the stick cylinder in impedance mode.
    pole_per_s : float, optional
        Identified pole ``a`` of the position loop, 1/s (eq 35 by default).
    valve_lag_s : float, optional
        Spool time constant, s; the scenario's ``spool_time_constant_s`` by default.
    position_model : str, optional
        ``"pd"`` (the scenario's eq 33 loop around the valve, default) or ``"eq35"``
        (``P = a/(s + a)`` as identified); see :mod:`controller.stability`.

    Returns
    -------
    LoopParameters
        The numbers :func:`controller.stability.analyse` takes.

    Raises
    ------
    ConfigError
        If the scenario is not one of the stick cylinder in impedance mode.
    """
    from controller.laws import ControlMode
    from controller.stability import LoopParameters

    if scenario.run.plant not in PLANTS:
        raise ConfigError(
            f"{scenario.path}: analyze stability knows the {', '.join(PLANTS)} plant, "
            f"not {scenario.run.plant!r}"
        )
    spec = scenario.controller
    if spec.mode is not ControlMode.IMPEDANCE:
        raise ConfigError(f"{scenario.path}: [controller] mode must be impedance to analyse it")
    plant = _plant_defaults(scenario.run.plant) | {
        k: float(v) for k, v in scenario.plant_parameters.items()
    }
    if plant.get("load_mass_kg", 0.0) != 0.0:
        raise ConfigError(
            f"{scenario.path}: load_mass_kg = {plant['load_mass_kg']:g} kg: the analysis takes "
            "M_R = 0, as eq 38 and §5.3 do"
        )
    if not plant.get("rope_enabled", 1.0):
        raise ConfigError(f"{scenario.path}: the rope is disabled: no contact loop to analyse")
    imp = spec.impedance
    return LoopParameters(
        m_d_kg=imp.m_d_kg,
        b_d_n_s_per_m=imp.b_d_n_s_per_m,
        k_d_n_per_m=imp.k_d_n_per_m,
        tau_s=imp.tau_s,
        pole_per_s=pole_per_s,
        k_e_n_per_m=plant["rope_stiffness_N_m"],
        b_e_n_s_per_m=plant["rope_damping_Ns_m"],
        kp_v_per_m=spec.position.kp_v_per_m,
        kv_v_s_per_m=spec.position.kv_v_s_per_m,
        valve_lag_s=plant["spool_time_constant_s"] if valve_lag_s is None else valve_lag_s,
        dt_s=imp.dt_s,
        position_model=position_model,
        us_extend_v=spec.position.us_extend_v,
        us_retract_v=spec.position.us_retract_v,
        u_limit_v=spec.position.u_limit_v,
    )


def nonlinear(scenario: Scenario, p: LoopParameters, linear_stable: bool) -> NonlinearResult:
    """The extended verdict on the scenario's loop (controller.describing): the harmonic
    balance, and where it disagrees with the linear verdict ``linear_stable`` the orbits of
    the sampled loop, resting at the trajectory's first l0."""
    from controller.describing import analyse_nonlinear
    from controller.stability import law_z

    plant = _plant_defaults(scenario.run.plant) | {
        k: float(v) for k, v in scenario.plant_parameters.items()
    }
    rest_l0 = float(scenario.make_trajectory().value_m(0))
    return analyse_nonlinear(p, plant, law_z(p), linear_stable, rest_l0)


def _nonlinear_dict(result: NonlinearResult) -> dict[str, Any]:
    c = result.cycle
    o = result.orbits
    return {
        "verdict": result.verdict,
        "final_verdict": result.final_verdict,
        "text": result.text,
        "orbits": None
        if o is None
        else {
            "settles": o.settles,
            "text": o.text,
            "displacement_m": o.displacement_m.tolist(),
            "decay": o.decay.tolist(),
            "late_force_ptp_N": o.late_force_ptp_n.tolist(),
            "horizon_s": o.horizon_s,
            "force_Hz": o.force_hz,
            "command_Hz": o.command_hz,
            "saturated": o.saturated,
            "slack": o.slack,
        },
        "limit_cycle": None
        if c is None
        else {
            "stable": c.stable,
            "Hz": c.hz,
            "tracking_error_amplitude_m": c.amplitude_m,
            "force_amplitude_N": c.force_amplitude_n,
        },
        "largest_crossover_gain": float(result.balance.crossover_gain.max()),
        "oil_stiffness_N_m": result.rod.oil_stiffness_n_per_m,
        "velocity_gains_m_s_V": [
            result.chain.velocity_gain_m_per_s_per_v,
            result.chain.retract_gain,
        ],
    }


def _pole_from_trace(path: Path) -> float:
    from hilcan.commands.identify import identify_position
    from hilcan.commands.trace import open_trace

    result = identify_position(
        open_trace(path), "/controller/internals:l_d_m", "/controller/internals:l_m"
    )
    return float(result["a_per_s"])


def result_dict(p: LoopParameters, result: StabilityResult) -> dict[str, Any]:
    """The verdict as plain numbers (the ``--json`` output)."""
    m = result.margins
    z = result.dominant_pole
    return {
        "stable": result.stable,
        "encirclements_cw": result.encirclements,
        "open_loop_unstable_poles": result.open_loop_unstable,
        "closed_loop_unstable_poles": result.closed_loop_unstable,
        "gain_margin": m.gain,
        "gain_margin_dB": m.gain_db,
        "gain_margin_rad_s": m.gain_rad_s,
        "phase_margin_deg": m.phase_deg,
        "phase_margin_rad_s": m.phase_rad_s,
        "dominant_pole": [z.real, z.imag],
        "dominant_pole_abs": abs(z),
        "dominant_Hz": result.dominant_hz,
        "discrete": result.loop.discrete,
        "parameters": {k: getattr(p, k) for k in p.__dataclass_fields__},
    }


def nyquist_figure(results: dict[str, StabilityResult], title: str = "") -> Figure:
    """The polar plots of the loops, whole (left) and around −1 (right).

    Solid: positive frequencies; dashed: negative (the mirror image). No pyplot.

    Parameters
    ----------
    results : dict of str to StabilityResult
        Label → analysed loop.
    title : str, optional
        Figure title.
    """
    from matplotlib.figure import Figure

    from controller.stability import frequency_grid, frequency_response

    fig = Figure(figsize=(11.0, 5.4), layout="constrained")
    whole, near = fig.subplots(1, 2)
    reach = 2.0
    for (label, res), color in zip(results.items(), ("C0", "C1", "C2"), strict=False):
        L = frequency_response(res.loop, frequency_grid(res.loop, 8001))
        verdict = "stable" if res.stable else "UNSTABLE"
        for ax in (whole, near):
            ax.plot(
                L.real, L.imag, color=color, label=f"{label}: {verdict}, N = {res.encirclements}"
            )
            ax.plot(L.real, -L.imag, color=color, ls="--", lw=0.8)
        finite = np.abs(L) < 1e3
        if finite.any():
            reach = max(reach, float(np.max(np.abs(L[finite]))) * 1.05)
    for ax, r, what in ((whole, reach, "whole"), (near, 2.5, "around −1")):
        ax.plot([-1.0], [0.0], "r+", ms=14, mew=2, label="−1")
        ax.add_patch(_unit_circle())
        ax.set_xlim(-r, r)
        ax.set_ylim(-r, r)
        ax.set_aspect("equal")
        ax.axhline(0, color="0.7", lw=0.5)
        ax.axvline(0, color="0.7", lw=0.5)
        ax.grid(True, alpha=0.3)
        ax.set(xlabel="Re L", ylabel="Im L", title=what)
    near.legend(loc="lower left", fontsize=8)
    fig.suptitle(title or "Nyquist plot of eq 10")
    return fig


def _unit_circle() -> Any:
    from matplotlib.patches import Circle

    return Circle((0.0, 0.0), 1.0, fill=False, color="0.6", ls=":", lw=0.8)


def _fmt(x: float, unit: str = "", digits: int = 4) -> str:
    if math.isinf(x):
        return "none (inf)"
    return f"{x:.{digits}g}{unit}"


def run(args: argparse.Namespace) -> int:
    from can_bridge.trace.plots import save_png
    from controller.stability import analyse
    from hilcan.scenario import load_scenario, with_overrides

    scenario = load_scenario(args.scenario)
    if args.rate is not None:
        scenario = with_overrides(scenario, rate_hz=args.rate)
    own = getattr(scenario.program, "stability", None)
    if own is not None:  # the plant's control program analyses its own loop
        return _run_program(own, scenario, args)
    pole = (
        _pole_from_trace(args.pole_from)
        if args.pole_from is not None
        else (args.pole if args.pole is not None else PAPER_POLE_PER_S)
    )
    p = loop_parameters(scenario, pole, args.valve_lag, args.model)
    sampled = analyse(p)
    extended = nonlinear(scenario, p, sampled.stable)
    continuous = analyse(p, discrete=False)
    other = "eq35" if p.position_model == "pd" else "pd"
    alternative = analyse(dataclasses.replace(p, position_model=other))
    if not sampled.consistent:  # the two counts of Z = N + P disagree: the grid missed a turn
        log.warning(
            "Nyquist count N + P = %d but %d closed-loop poles are unstable",
            sampled.encirclements + sampled.open_loop_unstable,
            sampled.closed_loop_unstable,
        )
    if args.png is not None:
        rate = 1.0 / p.dt_s
        fig = nyquist_figure(
            {f"sampled at {rate:g} Hz": sampled, "continuous (eq 10 in s)": continuous},
            title=f"{scenario.name}: eq 10, K_e = {p.k_e_n_per_m:.3g} N/m, M_D = {p.m_d_kg:g} kg",
        )
        save_png(fig, args.png)
    if args.json:
        print(
            json.dumps(
                {
                    "scenario": str(scenario.path),
                    "sampled": result_dict(p, sampled),
                    "continuous": result_dict(p, continuous),
                    f"sampled_{other}": result_dict(
                        dataclasses.replace(p, position_model=other), alternative
                    ),
                    "describing_function": _nonlinear_dict(extended),
                    "png": str(args.png) if args.png else None,
                },
                indent=2,
            )
        )
        return 0
    m = sampled.margins
    print(f"scenario: {scenario.path}")
    print(
        f"loop (eq 10): M_D = {p.m_d_kg:g} kg, B_D = {p.b_d_n_s_per_m:g} N s/m, "
        f"K_D = {p.k_d_n_per_m:g} N/m, tau = {p.tau_s:g} s, a = {p.pole_per_s:.4g} 1/s, "
        f"position loop {p.position_model} (K_p = {p.kp_v_per_m:g} V/m, "
        f"K_v = {p.kv_v_s_per_m:g} V s/m), spool lag = {p.valve_lag_s:g} s, "
        f"K_e = {p.k_e_n_per_m:g} N/m, "
        f"B_e = {p.b_e_n_s_per_m:g} N s/m, sampled at {1.0 / p.dt_s:g} Hz (ZOH)"
    )
    verdict = "STABLE" if sampled.stable else "UNSTABLE"
    print(
        f"verdict: {verdict} (Nyquist: N = {sampled.encirclements} clockwise encirclements "
        f"of -1, P = {sampled.open_loop_unstable} unstable open-loop poles, "
        f"Z = N + P = {sampled.encirclements + sampled.open_loop_unstable}; "
        f"closed-loop poles outside the unit circle: {sampled.closed_loop_unstable})"
    )
    print(
        f"gain margin: {_fmt(m.gain)} ({_fmt(m.gain_db, ' dB', 3)}) at "
        f"{_fmt(m.gain_rad_s, ' rad/s')}; phase margin: {_fmt(m.phase_deg, ' deg', 3)} at "
        f"{_fmt(m.phase_rad_s, ' rad/s')}"
    )
    z = sampled.dominant_pole
    print(f"slowest-decaying closed-loop pole: |z| = {abs(z):.4f} at {sampled.dominant_hz:.3g} Hz")
    c = "stable" if continuous.stable else "unstable"
    print(
        f"continuous eq 10 (no sampling): {c}, N = {continuous.encirclements}, phase margin "
        f"{_fmt(continuous.margins.phase_deg, ' deg', 3)}"
    )
    a = "stable" if alternative.stable else "unstable"
    n_alt = alternative.encirclements
    print(f"sampled with the {other} model of the position loop: {a}, N = {n_alt}")
    hb = extended.balance
    print(
        f"with the valve's nonlinearities (describing function of u_s, saturation, spool lag "
        f"and overlap; oil column {extended.rod.oil_stiffness_n_per_m:.3g} N/m, seal "
        f"friction): {extended.text} (largest loop gain at a phase crossover "
        f"{float(hb.crossover_gain.max()):.3g}; > 1 grows)"
    )
    if extended.orbits is None:
        print("orbits of the sampled loop: not checked (the two verdicts above agree)")
    else:
        print(
            "orbits of the sampled loop (the verdicts above disagree; the reduced model run "
            f"from its rest, the rod displaced): {extended.orbits.text}"
        )
    print(f"extended verdict: {extended.final_verdict.upper()}")
    if args.png is not None:
        print(f"plot: {args.png}")
    return 0


def _run_program(own: Any, scenario: Scenario, args: argparse.Namespace) -> int:
    """The control program's own analysis: its report printed, its figure drawn."""
    from can_bridge.trace.plots import save_png

    pose = None
    if args.pose is not None:
        try:
            pose = tuple(float(v) for v in args.pose.split(","))
        except ValueError:
            pose = ()
        if len(pose) != 3:
            raise ConfigError(f"--pose {args.pose!r}: must be three numbers X,Z,PHI")
    plant = _plant_defaults(scenario.run.plant) | {
        k: float(v) for k, v in scenario.plant_parameters.items()
    }
    report = own(scenario, plant, pose)
    if args.png is not None:
        save_png(report.figure(), args.png)
    if args.json:
        print(json.dumps({**report.data, "png": str(args.png) if args.png else None}, indent=2))
    else:
        print(report.text)
        if args.png is not None:
            print(f"plot: {args.png}")
    return 0
