"""The stick cylinder's impedance loop on a real bitrate: what the bus's own timing does.

``hilcan bench --only bitrate`` (``python -m bench.bitrate``): the paper's impedance loop
(eq 38, §5.3 parameters, 300 Hz) runs in lockstep with the wire model
(:mod:`can_bridge.wire`, exact stuffing) at 250, 125 and 50 kbit/s, beside the ideal bus of
the papers (a frame arrives the instant it is sent). For each bitrate:

- the worst-case load of the run's traffic, and whether it fits (checked before the run);
- the delay from the sensor sample to the valve taking the command answering it (the
  sensor frames' and the command's queueing and wire time), p50 and max, and the measured
  load;
- the response: Fig 8's steady-state jumps (pulsed scenario: dl, df, dl/dl0; eq 12) and
  the largest deviation of the load-pin force from the ideal-bus run; Fig 7's agreement
  (sinusoid_contact: NRMSE of l0 - l against H(s) f in contact);
- the stability margin of the sampled loop of eq 10 (:func:`controller.stability.analyse`,
  ``pd`` model) with the measured p50 delay added on the valve command
  (``LoopParameters.bus_delay_s``), and the delay at which the loop would go unstable.

The printed table, ``bitrate.json`` and ``bitrate.png`` (force of the pulsed run per
bitrate; margins against the delay with the measured delays marked). About a minute here.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import RESULTS, write
from can_bridge.bus import BusConfig
from can_bridge.protocol import load_protocol
from can_bridge.timedbus import run_traffic
from can_bridge.trace import TRUTH_TOPIC, TraceReader
from can_bridge.wire import WIRE_TOPIC, worst_case_load
from controller.stability import analyse
from hilcan import launcher
from hilcan.commands.analyze import loop_parameters
from hilcan.scenario import Scenario, load_scenario, with_bus_timing, with_overrides
from hilcan.summary import summarise

#: The bitrates of the study (``None``: the ideal bus), bit/s.
BITRATES: tuple[int | None, ...] = (None, 250_000, 125_000, 50_000)
#: Durations of the two runs, s (pulsed: a rising and a falling edge, each settled; sine:
#: one period).
PULSED_S, SINE_S = 5.0, 5.0


def _scenario(name: str, duration_s: float, bitrate: int | None) -> Scenario:
    scenario = with_overrides(load_scenario(name), duration_s=duration_s)
    return scenario if bitrate is None else with_bus_timing(scenario, "exact", bitrate)


def _run(scenario: Scenario, work: Path, tag: str) -> Path:
    config = BusConfig(interface="virtual", channel=f"hilcan-bitrate-{tag}")
    out = work / f"{tag}.mcap"
    return launcher.run(scenario, config, out, show_progress=False, say=lambda _: None).trace


def _truth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    rows = [(t, d["load_pin_force_N"]) for _, t, d in TraceReader(path).messages([TRUTH_TOPIC])]
    return np.array([t for t, _ in rows]) / 1e9, np.array([f for _, f in rows])


def _first_command_ms(path: Path) -> float | None:
    """When the first command arrived on the modelled bus, ms (``None``: ideal bus)."""
    ends = [
        d["end_ns"]
        for _, _, d in TraceReader(path).messages([WIRE_TOPIC])
        if d["message"] == "ValveCommand"
    ]
    return min(ends) / 1e6 if ends else None


def traffic_load(scenario: Scenario, bitrate: int) -> float:
    """Worst-case load of the run's frames at ``bitrate`` (sensor set and command every
    tick, the status messages at their DBC cycle times)."""
    protocol = load_protocol(scenario.run.plant)
    sensors = ["StickSensors", "StickPressures"]
    others = {m.name: m.cycle_time_us / 1e6 for m in protocol.messages}
    for name in [*sensors, "ValveCommand"]:
        others.pop(name)
    traffic = run_traffic(protocol, scenario.dt_s, sensors, "ValveCommand", others)
    return worst_case_load(traffic, bitrate)


def delay_limit_s(scenario: Scenario, tol_s: float = 1e-5, up_to_s: float = 0.05) -> float:
    """The smallest bus delay at which the sampled loop is unstable (scanned in 1 ms steps,
    then bisected to ``tol_s``); ``inf`` when it is stable up to ``up_to_s``."""
    base = loop_parameters(scenario)

    def stable(delay_s: float) -> bool:
        return analyse(dataclasses.replace(base, bus_delay_s=delay_s)).stable

    lo = 0.0
    for hi in np.arange(1e-3, up_to_s, 1e-3):
        if not stable(float(hi)):
            while hi - lo > tol_s:
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if stable(mid) else (lo, mid)
            return float(hi)
        lo = float(hi)
    return math.inf


def study(say: Any = None) -> dict[str, Any]:
    """Run the study; returns its rows and the margin curve."""
    rows = []
    forces: dict[str, tuple[list[float], list[float]]] = {}
    with tempfile.TemporaryDirectory(prefix="hilcan-bitrate-") as tmp:
        work = Path(tmp)
        ideal_force: np.ndarray | None = None
        for bitrate in BITRATES:
            label = "ideal" if bitrate is None else f"{bitrate // 1000} kbit/s"
            if say is not None:
                say(f"bitrate: {label} ...")
            pulsed = _scenario("pulsed", PULSED_S, bitrate)
            load = None if bitrate is None else traffic_load(pulsed, bitrate)
            trace = _run(pulsed, work, f"pulsed-{bitrate}")
            s = summarise(trace)
            t, f = _truth(trace)
            if ideal_force is None:
                ideal_force = f
            sine = summarise(
                _run(_scenario("sinusoid_contact", SINE_S, bitrate), work, f"sine-{bitrate}")
            )
            delay_p50 = s.get("latency p50 ms") if bitrate is not None else 0.0
            delay_max = s.get("latency max ms") if bitrate is not None else 0.0
            first_ms = _first_command_ms(trace)
            # a margin only for a delay that does not grow (the queue keeps up)
            steady = isinstance(delay_max, float) and delay_max < 3e3 * pulsed.dt_s
            margin: dict[str, Any] = {}
            if steady:
                p = dataclasses.replace(loop_parameters(pulsed), bus_delay_s=delay_p50 / 1e3)
                r = analyse(p)
                margin = {
                    "stable": r.stable,
                    "gain": r.margins.gain,
                    "phase_deg": r.margins.phase_deg,
                }
            bus = s.get("bus (wire model)", "")
            rows.append(
                {
                    "bitrate": bitrate,
                    "label": label,
                    "worst_case_load": load,
                    "fits": load is None or load <= 1.0,
                    "measured": bus,
                    "delay_p50_ms": delay_p50,
                    "delay_max_ms": delay_max,
                    "first_command_arrives_ms": first_ms,
                    "fig8_dl_mm": s.get("Fig 8 dl mm"),
                    "fig8_df_n": s.get("Fig 8 df N"),
                    "fig8_ratio": s.get("Fig 8 dl/dl0"),
                    "force_dev_max_n": float(np.max(np.abs(f - ideal_force))),
                    "fig7_nrmse_pct": sine.get("Fig 7 NRMSE of l0-l against H(s)f in contact %"),
                    "margin": margin,
                }
            )
            forces[label] = (t.tolist(), f.tolist())
    scenario = _scenario("pulsed", PULSED_S, None)
    base = loop_parameters(scenario)
    delays = np.linspace(0.0, 3 * scenario.dt_s, 25)
    curve = []
    for d in delays:
        r = analyse(dataclasses.replace(base, bus_delay_s=float(d)))
        curve.append(
            {
                "delay_ms": d * 1e3,
                "stable": r.stable,
                "gain": r.margins.gain,
                "phase_deg": r.margins.phase_deg,
            }
        )
    return {
        "rows": rows,
        "margin_curve": curve,
        "unstable_from_delay_ms": delay_limit_s(scenario) * 1e3,
        "period_ms": scenario.dt_s * 1e3,
        "duration_s": PULSED_S,
        "_forces": forces,
    }


def print_report(r: dict[str, Any]) -> None:
    """The study's table."""
    print("\n== the stick cylinder's impedance loop (300 Hz) on the bus's own timing")
    head = (
        f"  {'bus':<12} {'load wc':>8} {'delay p50':>10} {'max':>8} {'dl mm':>7} {'df N':>7} "
        f"{'dl/dl0':>7} {'|Δf| max N':>10} {'Fig7 %':>7} {'GM':>6} {'PM °':>6}"
    )
    print(head)
    for row in r["rows"]:
        load = "-" if row["worst_case_load"] is None else f"{row['worst_case_load']:.0%}"
        m = row["margin"]
        gm = f"{m['gain']:.2f}" if m else "n/a"
        pm = f"{m['phase_deg']:.1f}" if m else "n/a"
        print(
            f"  {row['label']:<12} {load:>8} {_num(row['delay_p50_ms'], 3):>8}ms "
            f"{_num(row['delay_max_ms'], 1):>6}ms {_num(row['fig8_dl_mm'], 2):>7} "
            f"{_num(row['fig8_df_n'], 0):>7} {_num(row['fig8_ratio'], 3):>7} "
            f"{row['force_dev_max_n']:>10.0f} {_num(row['fig7_nrmse_pct'], 2):>7} {gm:>6} {pm:>6}"
        )
    for row in r["rows"]:
        if row["bitrate"] is not None and row["delay_p50_ms"] is None:
            first = row["first_command_arrives_ms"]
            print(
                f"  {row['label']}: no command arrived within the {r['duration_s']:g} s run "
                f"(the first at {first / 1e3:.2f} s): the sensor frames, of higher priority, "
                "take the bus"
            )
    limit = r["unstable_from_delay_ms"]
    print(
        f"  the sampled loop goes unstable from a bus delay of {limit:.1f} ms "
        f"({limit / r['period_ms']:.1f} periods)"
    )


def _num(x: object, digits: int) -> str:
    return f"{x:.{digits}f}" if isinstance(x, (int, float)) else "n/a"


def figure(r: dict[str, Any]) -> Any:
    """Force of the pulsed run per bitrate; margins against the delay."""
    from can_bridge.trace.plots import new_figure

    fig, (ax_f, ax_m) = new_figure(2, sharex=False)
    for label, (t, f) in r["_forces"].items():
        ax_f.plot(t, np.array(f) / 1e3, label=label, lw=1.0)
    ax_f.set_xlabel("t [s]")
    ax_f.set_ylabel("load-pin force [kN]")
    ax_f.set_title("pulsed (Fig 8), impedance control at 300 Hz")
    ax_f.legend(loc="best", fontsize=8)
    curve = r["margin_curve"]
    d = [c["delay_ms"] for c in curve]
    ax_m.plot(d, [c["phase_deg"] for c in curve], label="phase margin [°]")
    ax_g = ax_m.twinx()
    ax_g.plot(d, [c["gain"] for c in curve], color="C1", label="gain margin")
    for row in r["rows"]:
        if row["margin"] and row["bitrate"] is not None and row["delay_p50_ms"] is not None:
            ax_m.axvline(row["delay_p50_ms"], color="0.6", ls=":")
            ax_m.annotate(row["label"], (row["delay_p50_ms"], ax_m.get_ylim()[0]), fontsize=7)
    lines = ax_m.get_lines()[:1] + ax_g.get_lines()[:1]
    ax_m.legend(lines, [line.get_label() for line in lines], loc="upper right", fontsize=8)
    ax_m.set_xlabel("bus delay, sample to valve [ms]")
    ax_m.set_ylabel("phase margin [°]")
    ax_g.set_ylabel("gain margin")
    ax_m.set_title("eq 10 sampled, with the bus delay on the valve command")
    return fig


def run_bench(out: Path | None = None, say: Any = None) -> tuple[dict[str, Any], Path, Path]:
    """The study, its JSON and its PNG; returns the results and both paths."""
    from can_bridge.trace.plots import save_png

    r = study(say)
    out_dir = RESULTS if out is None else out
    out_dir.mkdir(parents=True, exist_ok=True)
    png = save_png(figure(r), out_dir / "bitrate.png")
    payload = {k: v for k, v in r.items() if not k.startswith("_")}
    return r, write("bitrate", payload, out_dir), png


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.bitrate", description=__doc__)
    parser.add_argument("--out", type=Path, help="folder for bitrate.json/png (bench/results)")
    args = parser.parse_args(argv)
    r, path, png = run_bench(args.out, lambda s: print(s, file=sys.stderr, flush=True))
    print_report(r)
    print(f"wrote {path} and {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
