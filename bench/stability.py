"""The stability analysis (eq 10, ``hilcan analyze stability``) against the co-simulation.

For each parameter set of the stick cylinder (environment stiffness K_e, target inertia
M_D and damping B_D), the Nyquist verdict of the sampled loop
(:func:`controller.stability.analyse`; the ``pd`` model of the position loop, the ``eq35``
model beside it) is set beside a lockstep co-simulation over CAN
(embedded virtual bus): the rod rests in contact with the rope (l₀ = 0.47 m, 20 mm into
it), a 5 mm step of l₀ at 0.5 s excites the loop, and the run is classified from the
load-pin force: *settles* if its peak-to-peak in the last second is below
:data:`SETTLED_RATIO` times that in the second after the step, else *oscillates*
(growing, or a sustained oscillation where an unstable loop met the valve's saturation
or lost contact).

The backhoe (``--plant backhoe``): the multivariable criterion of eq 30
(:func:`controller.stability.analyse_task`, the hydraulic model of the cylinders, the ``pd``
model beside it) at two poses, against the lockstep co-simulation: the tip approaches a base
2 cm below the ground line, rests there, and a 5 mm step of z₀ at :data:`BACKHOE_STEP_S`
excites the loop; the run is classified from the ground's normal force as for the stick
cylinder, and as *diverges* when the tip ends more than :data:`DRIFT_M` from where the
analysis linearised.

Run: ``python -m bench.stability`` (17 stick-cylinder sets, about a minute and a half;
``--plant backhoe`` the 15 backhoe sets, about as long; ``--plant all`` both; ``--json PATH``
writes the table). docs/stability.md carries the tables.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from can_bridge.bus import BusConfig
from can_bridge.trace import INTERNALS_TOPIC, TRUTH_TOPIC, TraceReader
from controller.stability import analyse, oscillation_ratio
from hilcan import launcher
from hilcan.commands.analyze import loop_parameters
from hilcan.scenario import load_scenario

#: Late/early peak-to-peak ratio of the force below which a run counts as settled.
SETTLED_RATIO = 0.3

STEP_S = 0.5
#: The stick cylinder's l₀ steps 5 mm up at STEP_S and back down at DOWN_S (s): a limit cycle
#: that coexists with a stable rest (a disturbance beyond an unstable cycle's amplitude
#: reaches it) may be reached from one side only.
DOWN_S = 2.5
#: The step of l₀, m: each set is run twice, stepping up first and stepping down first.
STEP_M = 0.005
#: Run length of a stick-cylinder set, s.
DURATION_S = 5.0
#: The pulse's period, s: longer than the run (one step up, one down).
PERIOD_S = 100.0


def classify(
    t_s: np.ndarray, x: np.ndarray, steps: tuple[float, ...], end_s: float
) -> tuple[str, float]:
    """The co-simulation's class, the same code for every set of both plants (a stick
    cylinder set is run twice, stepping up first and down first, and takes the worse).

    After each step of the trajectory (at ``steps``, the run ending at ``end_s``) the
    peak-to-peak of ``x`` (the contact force) in the 0.9 s before the next step (or the end)
    is set against that in the 0.9 s from 0.1 s after the step: **settles** when every ratio
    is below :data:`SETTLED_RATIO`, else **oscillates** (growing, or sustained: a limit
    cycle, or an unstable loop held by the valve's saturation or by loss of contact).

    Returns
    -------
    tuple
        The class and the largest ratio.
    """
    bounds = (*steps, end_s)
    ratios = [
        oscillation_ratio(t_s, x, (a + 0.1, a + 1.0), (b - 0.9, b))
        for a, b in itertools.pairwise(bounds)
    ]
    worst = max(ratios)
    return ("settles" if worst < SETTLED_RATIO else "oscillates"), worst


def dominant_hz(t_s: np.ndarray, x: np.ndarray, window: tuple[float, float]) -> float:
    """The strongest frequency of ``x`` in ``window`` (Hann-windowed FFT), Hz."""
    sel = (t_s >= window[0]) & (t_s < window[1])
    v = x[sel] - x[sel].mean()
    spectrum = np.abs(np.fft.rfft(v * np.hanning(len(v))))
    return float(np.fft.rfftfreq(len(v), float(np.median(np.diff(t_s[sel]))))[np.argmax(spectrum)])


TEMPLATE = """\
name = "{name}"
description = "stability check: K_e = {k_e:g} N/m, M_D = {m_d:g} kg, B_D = {b_d:g} N s/m"

[run]
plant = "stick_cylinder"
duration_s = {duration:g}
rate_hz = {rate:g}
mode = "lockstep"

[plant]
rope_contact_m = 0.45
rope_model = 0
rope_stiffness_N_m = {k_e:g}
l_init_m = 0.45

[controller]
mode = "impedance"
m_d_kg = {m_d:g}
b_d_n_s_per_m = {b_d:g}
k_d_n_per_m = {k_d:g}

[trajectory]
kind = "pulse"
base_m = 0.47
amplitude_m = {amplitude:g}
period_s = {period:g}
duty = {duty:g}
rise_s = 0.01
start_s = {step:g}
"""


@dataclass(frozen=True)
class ParameterSet:
    """One row: environment stiffness and target impedance (SI)."""

    name: str
    k_e_n_per_m: float
    m_d_kg: float
    b_d_n_s_per_m: float
    k_d_n_per_m: float = 1.0e5

    def scenario_text(
        self, duration_s: float, rate_hz: float = 300.0, step_m: float = STEP_M
    ) -> str:
        """The scenario file of this set (l₀ steps by ``step_m`` and back, m)."""
        return TEMPLATE.format(
            name=self.name,
            k_e=self.k_e_n_per_m,
            m_d=self.m_d_kg,
            b_d=self.b_d_n_s_per_m,
            k_d=self.k_d_n_per_m,
            duration=duration_s,
            rate=rate_hz,
            step=STEP_S,
            period=PERIOD_S,
            duty=(DOWN_S - STEP_S) / PERIOD_S,
            amplitude=step_m,
        )


#: Three families around the boundaries the analysis finds at 300 Hz: K_e* ≈ 3.48e6 N/m
#: with the paper's M_D, B_D; M_D* ≈ 110 kg at K_e = 1e6 N/m, B_D = 3000 N·s/m (a light,
#: lightly damped target is unstable: below M_D*); M_D* ≈ 2.0 kg at K_e = 2.5e5 N/m,
#: B_D = 1000 N·s/m.
SETS: tuple[ParameterSet, ...] = (
    ParameterSet("paper", 2.5e5, 388.9, 1.61e4),
    ParameterSet("stiff-2.5e6", 2.5e6, 388.9, 1.61e4),
    ParameterSet("stiff-3.1e6", 3.1e6, 388.9, 1.61e4),
    ParameterSet("stiff-3.9e6", 3.9e6, 388.9, 1.61e4),
    ParameterSet("stiff-6e6", 6.0e6, 388.9, 1.61e4),
    ParameterSet("md-60", 1.0e6, 60.0, 3000.0),
    ParameterSet("md-95", 1.0e6, 95.0, 3000.0),
    ParameterSet("md-130", 1.0e6, 130.0, 3000.0),
    ParameterSet("md-250", 1.0e6, 250.0, 3000.0),
    ParameterSet("light-1.0", 2.5e5, 1.0, 1000.0),
    ParameterSet("light-1.7", 2.5e5, 1.7, 1000.0),
    ParameterSet("light-2.5", 2.5e5, 2.5, 1000.0),
    ParameterSet("light-5", 2.5e5, 5.0, 1000.0),
    # sets where the eq35 model of the position loop is the one that misjudges
    ParameterSet("stiff-1.9e6", 1.9e6, 388.9, 1.61e4),
    ParameterSet("b3000-310", 2.5e5, 310.0, 3000.0),
    ParameterSet("b3000-500", 2.5e5, 500.0, 3000.0),
    ParameterSet("light-1.5-1e6", 1.0e6, 1.5, 1000.0),
)


def check(ps: ParameterSet, work: Path, duration_s: float = DURATION_S) -> dict[str, object]:
    """Analysis and co-simulation of one set.

    Returns
    -------
    dict
        The set, the linear analysis (verdict, largest closed-loop pole modulus, its
        frequency, margins), the describing-function analysis (verdict, limit cycle), the
        orbits of the sampled loop (checked on every set; the extended verdict takes them
        where the other two disagree), the co-simulation (force ratio, class, frequency) and
        whether they agree.
    """
    from controller.describing import rest_stretch, sampled_orbits
    from controller.stability import law_z
    from hilcan.commands.analyze import _plant_defaults, nonlinear

    runs = []
    for sign, label in ((1.0, "up"), (-1.0, "down")):
        path = work / f"{ps.name}-{label}.toml"
        path.write_text(ps.scenario_text(duration_s, step_m=sign * STEP_M))
        scenario = load_scenario(path)
        trace = work / f"{ps.name}-{label}.mcap"
        launcher.run(
            scenario,
            BusConfig(interface="virtual"),
            trace,
            show_progress=False,
            say=lambda *a: None,
        )
        t, f = TraceReader(trace).series(TRUTH_TOPIC, "load_pin_force_N")
        runs.append((*classify(t, f, (STEP_S, DOWN_S), duration_s), t, f))
    verdict, ratio, t, f = max(runs, key=lambda r: r[1])  # the run farthest from settling
    p = loop_parameters(scenario)
    result = analyse(p)
    df = nonlinear(scenario, p, result.stable)
    # the third stage's check on every set, for the table (the verdict takes it only where
    # the linear verdict and the harmonic balance disagree)
    orbits = df.orbits or sampled_orbits(
        df.chain,
        df.rod,
        law_z(p),
        p.k_e_n_per_m,
        p.b_e_n_s_per_m,
        rest_stretch(
            p,
            float(
                scenario.plant_parameters.get(
                    "rope_contact_m", _plant_defaults("stick_cylinder")["rope_contact_m"]
                )
            ),
            scenario.make_trajectory().value_m(0),
        ),
    )
    settles = verdict == "settles"
    late = max(
        ((STEP_S, DOWN_S), (DOWN_S, duration_s)),
        key=lambda w: np.ptp(f[(t >= w[1] - 0.9) & (t < w[1])]),
    )
    cycle = df.cycle
    return {
        "set": ps.name,
        "K_e N/m": ps.k_e_n_per_m,
        "M_D kg": ps.m_d_kg,
        "B_D N s/m": ps.b_d_n_s_per_m,
        "linear": "stable" if result.stable else "unstable",
        "max |z|": round(abs(result.dominant_pole), 4),
        "pole Hz": round(result.dominant_hz, 1),
        "gain margin dB": round(result.margins.gain_db, 1),
        "phase margin deg": round(result.margins.phase_deg, 1),
        "analysis": df.verdict,
        "r max": round(float(df.balance.crossover_gain.max()), 2),
        "cycle Hz": round(cycle.hz, 1) if cycle is not None else math.nan,
        "cycle e mm": round(1e3 * cycle.amplitude_m, 2) if cycle is not None else math.nan,
        "cycle f N": round(cycle.force_amplitude_n) if cycle is not None else math.nan,
        "orbits": "settle" if orbits.settles else "sustained",
        "orbit decay max": round(float(orbits.decay.max()), 3),
        "orbit f Hz": math.nan if orbits.settles else round(orbits.force_hz, 2),
        "orbit u Hz": math.nan if orbits.settles else round(orbits.command_hz),
        "third stage": df.orbits is not None,
        "extended": df.final_verdict,
        "force ptp ratio late/early": round(ratio, 3),
        "co-simulation": verdict,
        "co-sim Hz": round(dominant_hz(t, f, (late[1] - 0.9, late[1])), 1)
        if not settles
        else math.nan,
        "agree": settles == (df.final_verdict == "stable"),
        "orbits agree": settles == orbits.settles,
        "linear agrees": settles == result.stable,
    }


def table(sets: tuple[ParameterSet, ...] = SETS, duration_s: float = DURATION_S) -> list[dict]:
    """Every set of ``sets`` (see :func:`check`)."""
    with tempfile.TemporaryDirectory() as tmp:
        return [check(ps, Path(tmp), duration_s) for ps in sets]


# --------------------------------------------------------------------------- the backhoe

BACKHOE_STEP_S = 1.8
#: Run length of a backhoe set, s: a stiff-ground oscillation excited by the step can take
#: 3 s to die out (near-kn-1.2e7), so the last second is 6 s after the step.
BACKHOE_DURATION_S = 8.0
#: A tip that ends farther than this from the analysed pose has run away (m).
DRIFT_M = 0.02

BACKHOE_TEMPLATE = """\
name = "{name}"
description = "backhoe stability check: pose {pose}, K_n = {k_n:g} N/m"

[run]
plant = "backhoe"
duration_s = {duration:g}
rate_hz = {rate:g}
mode = "lockstep"

[plant]
ground_K_n_N_m = {k_n:g}

[controller]
nominal_urdf = "plant_fmu:backhoe/backhoe.urdf"
{controller}
[trajectory]
kind = "pulse"
base_x_m = {x:g}
base_z_m = {z:g}
base_phi_rad = {phi:g}
amplitude_z_m = -0.005
approach_s = 1.0
start_s = {step:g}
period_s = 1000.0
duty = 0.5
rise_s = 0.01
"""

#: The two poses (tip x, z, bucket angle): reaching out, and close in.
POSES: dict[str, tuple[float, float, float]] = {
    "far": (3.0, -0.02, -2.1),
    "near": (2.5, -0.02, -2.1),
}


@dataclass(frozen=True)
class BackhoeSet:
    """One row: a pose, the ground's normal stiffness and [controller] overrides (SI)."""

    name: str
    pose: str
    k_n_n_per_m: float = 2.5e5
    controller: tuple[tuple[str, float], ...] = ()

    def scenario_text(self, duration_s: float, rate_hz: float = 300.0) -> str:
        """The scenario file of this set."""
        x, z, phi = POSES[self.pose]
        return BACKHOE_TEMPLATE.format(
            name=self.name,
            pose=self.pose,
            k_n=self.k_n_n_per_m,
            controller="".join(f"{k} = {v!r}\n" for k, v in self.controller),
            duration=duration_s,
            rate=rate_hz,
            x=x,
            z=z,
            phi=phi,
            step=BACKHOE_STEP_S,
        )


_LIGHT = (("m_d_x_kg", 194.0), ("m_d_z_kg", 194.0), ("m_d_phi_kg_m2", 75.0))


def _damping(b_d: float) -> tuple[tuple[str, float], ...]:
    return (("b_d_x_n_s_per_m", b_d), ("b_d_z_n_s_per_m", b_d))


#: Per pose: the default design on soft and stiff ground either side of the boundary the
#: analysis finds (K_n* ≈ 7e6 N/m far, 7.5e6 N/m near), and a target lighter than the arm
#: (M_D halved: M_D > J_R⁻ᵀ D J_R⁻¹ fails, A₁⁻¹ is unstable).
BACKHOE_SETS: tuple[BackhoeSet, ...] = tuple(
    BackhoeSet(f"{pose}-{label}", pose, k_n, controller)
    for pose in POSES
    for label, k_n, controller in (
        ("default", 2.5e5, ()),
        ("kn-4e6", 4.0e6, ()),
        ("kn-6e6", 6.0e6, ()),
        ("kn-8e6", 8.0e6, ()),
        ("kn-1.2e7", 1.2e7, ()),
        ("light", 2.5e5, _LIGHT),
    )
) + tuple(
    # a lightly damped target on stiff ground (the stick cylinder's md-* family): the
    # extended verdict's boundary, which the sets above do not come near
    BackhoeSet(f"{pose}-bd{b_d:g}-kn4e6", pose, 4.0e6, _damping(b_d))
    for pose, b_d in (("near", 1500.0), ("near", 3000.0), ("far", 1500.0))
)


def check_backhoe(
    ps: BackhoeSet, work: Path, duration_s: float = BACKHOE_DURATION_S
) -> dict[str, object]:
    """Analysis (eq 30) and co-simulation of one backhoe set (see the module's docstring)."""
    from controller.stability import analyse_task
    from hilcan.commands.analyze import _plant_defaults

    path = work / f"{ps.name}.toml"
    path.write_text(ps.scenario_text(duration_s))
    scenario = load_scenario(path)
    program = scenario.program
    plant = _plant_defaults("backhoe") | dict(scenario.plant_parameters)
    p, _ = program.loop_parameters(scenario, plant)
    result = analyse_task(p)
    df_verdict, cycle, r_max = program.nonlinear_verdict(scenario, plant, p, result)
    trace = work / f"{ps.name}.mcap"
    launcher.run(
        scenario, BusConfig(interface="virtual"), trace, show_progress=False, say=lambda *a: None
    )
    reader = TraceReader(trace)
    t, f = reader.series(TRUTH_TOPIC, "ground_force_z_N")
    settled, ratio = classify(t, f, (BACKHOE_STEP_S,), duration_s)
    # where eq 12 puts the settled tip (x_e where it entered the ground), against the run
    from controller.plants.backhoe import _aligned, _run_numbers, dc_check

    data, numbers = _aligned(reader), _run_numbers(reader)
    window = data["t"] > duration_s - 0.3 if data is not None else None
    if data is None or numbers is None or not (data["contact"][window] > 0.5).all():
        drift = math.inf  # out of the ground at the end: it ran away
    else:
        dc = dc_check(data, *numbers, window)
        drift = float(np.max(np.abs(dc["measured"][:2] - dc["predicted"][:2])))
    verdict = "diverges" if drift > DRIFT_M else settled
    m = result.margins
    settles = verdict == "settles"
    return {
        "set": ps.name,
        "pose (x, z, phi)": "(" + ", ".join(f"{v:g}" for v in POSES[ps.pose]) + ")",
        "K_n N/m": ps.k_n_n_per_m,
        "M_D (x, z, phi)": "/".join(f"{v:g}" for v in np.diag(p.m_d)),
        "B_D (x, z)": "/".join(f"{v:g}" for v in np.diag(p.b_d)[:2]),
        "condition": "holds" if result.condition_holds else "violated",
        "linear": "stable" if result.stable else "unstable",
        "max |z|": round(abs(result.dominant_pole or 0.0), 4),
        "pole Hz": round(result.dominant_hz, 1),
        "gain margin dB": round(m.gain_db, 1),
        "phase margin deg": round(m.phase_deg, 1),
        "analysis": df_verdict,
        "r max": round(r_max, 2),
        "cycle Hz": round(cycle.hz, 1) if cycle is not None else math.nan,
        "force ptp ratio late/early": round(ratio, 3),
        "tip drift mm": round(1e3 * drift, 1),
        "co-simulation": verdict,
        "agree": settles == (df_verdict == "stable"),
        "linear agrees": settles == result.stable,
    }


IDENTIFY_TEXT = """\
name = "backhoe_identify"
description = "position mode, tip pulses in the air: each cylinder's P = a/(s + a) (§5.1)"

[run]
plant = "backhoe"
duration_s = 7.5
rate_hz = 300.0
mode = "lockstep"

[controller]
mode = "position"
nominal_urdf = "plant_fmu:backhoe/backhoe.urdf"

[trajectory]
kind = "pulse"
base_x_m = 2.9
base_z_m = 0.25
base_phi_rad = -2.0
amplitude_x_m = -0.15
amplitude_z_m = -0.15
amplitude_phi_rad = -0.2
approach_s = 1.0
start_s = 1.5
period_s = 2.0
rise_s = 0.2
"""


def identify_poles(work: Path) -> dict[str, float]:
    """Each backhoe cylinder's position-loop pole a (1/s), by least squares as §5.1 does
    (:func:`controller.identify.first_order_pole`) on the law's l_d and the measured l of a
    position-mode lockstep run (the tip pulsed in the air: every cylinder moves)."""
    from controller.identify import first_order_pole

    path = work / "backhoe_identify.toml"
    path.write_text(IDENTIFY_TEXT)
    scenario = load_scenario(path)
    trace = work / "backhoe_identify.mcap"
    launcher.run(
        scenario, BusConfig(interface="virtual"), trace, show_progress=False, say=lambda *a: None
    )
    reader = TraceReader(trace)
    out = {}
    for c in ("boom", "stick", "bucket"):
        t, l_d = reader.series(INTERNALS_TOPIC, f"l_d_{c}_m")
        _, l = reader.series(INTERNALS_TOPIC, f"l_{c}_m")
        keep = t > 1.0
        out[c] = first_order_pole(l_d[keep], l[keep], scenario.dt_s)
    return out


def backhoe_table(
    sets: tuple[BackhoeSet, ...] = BACKHOE_SETS, duration_s: float = BACKHOE_DURATION_S
) -> list[dict]:
    """Every set of ``sets`` (see :func:`check_backhoe`)."""
    with tempfile.TemporaryDirectory() as tmp:
        return [check_backhoe(ps, Path(tmp), duration_s) for ps in sets]


def markdown(rows: list[dict]) -> str:
    """The table as Markdown."""
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in rows:
        cells = [f"{r[k]:g}" if isinstance(r[k], float) else str(r[k]) for k in keys]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--duration",
        type=float,
        default=BACKHOE_DURATION_S,
        help=f"run length of a backhoe set, s (default {BACKHOE_DURATION_S:g})",
    )
    parser.add_argument("--json", type=Path, metavar="PATH", help="write the rows as JSON")
    parser.add_argument(
        "--plant",
        choices=["stick_cylinder", "backhoe", "all"],
        default="stick_cylinder",
        help="whose sets to run (default stick_cylinder)",
    )
    parser.add_argument(
        "--identify",
        action="store_true",
        help="identify each backhoe cylinder's position-loop pole (position mode) and stop",
    )
    args = parser.parse_args(argv)
    if args.identify:
        with tempfile.TemporaryDirectory() as tmp:
            poles = identify_poles(Path(tmp))
        for c, a in poles.items():
            print(f"pole_{c}_per_s = {a:.3f}   # P = a/(s + a), least squares (§5.1)")
        return 0
    out: dict[str, list[dict]] = {}
    ok = True
    if args.plant in ("stick_cylinder", "all"):
        rows = out["stick_cylinder"] = table()
        print(markdown(rows))
        agree = sum(bool(r["agree"]) for r in rows)
        agree_lin = sum(bool(r["linear agrees"]) for r in rows)
        agree_orbits = sum(bool(r["orbits agree"]) for r in rows)
        print(
            f"\nthe extended verdict (the harmonic balance; the sampled loop's orbits where it "
            f"and eq 10 disagree) and the co-simulation agree on {agree} of {len(rows)} sets"
        )
        print(f"the linear eq 10 (pd model) alone: {agree_lin} of {len(rows)}")
        print(f"the sampled loop's orbits alone: {agree_orbits} of {len(rows)}")
        ok &= agree == len(rows)
    if args.plant in ("backhoe", "all"):
        rows = out["backhoe"] = backhoe_table(duration_s=args.duration)
        print(markdown(rows))
        agree = sum(bool(r["agree"]) for r in rows)
        agree_lin = sum(bool(r["linear agrees"]) for r in rows)
        print(
            f"\nbackhoe: eq 30 with the valves' describing functions and the co-simulation "
            f"agree on {agree} of {len(rows)}"
        )
        print(f"the linear eq 30 (hydraulic model) alone: {agree_lin} of {len(rows)}")
        ok &= agree == len(rows)
    if args.json:
        args.json.write_text(json.dumps(out if args.plant == "all" else rows, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
