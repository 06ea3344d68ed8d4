"""What the 3-D view (``/robot_description``, ``/tf``: :mod:`can_bridge.trace.view3d`) costs.

``python -m bench.view3d [--repeats N]`` runs the payload arm's ``payload_impulse`` for 2 s of
plant time (1,000 cycles at 500 Hz) in lockstep, one process over the ``virtual`` bus, with
its view and without it (the bridge told there is none), alternated ``N`` times (4), and
reports per variant:

- the bridge's cycles per second and this process's CPU time per cycle over the run,
  without the merge (the loop, its set-up, the writer threads; the writer processes' CPU is
  theirs): the view adds no work there, so the two differ only by noise;
- the merge's CPU time: with the view it computes ``/tf`` (pinocchio's forward kinematics
  and the JSON of 11 transforms per view cycle, 200 view cycles here).

Figures printed and written as JSON (``bench/results/view3d.json``).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.common import write

SCENARIO = "payload_impulse"
DURATION_S = 2.0


def measure(repeats: int) -> dict[str, Any]:
    """Alternated runs with and without the view; medians and bests."""
    import can_bridge.runner as runner
    from can_bridge.bus import BusConfig
    from can_bridge.sections import with_overrides
    from hilcan import launcher
    from hilcan.scenario import load_scenario

    real_view, real_merge = runner.machine_view, launcher.merge
    merge_cpu: list[float] = []

    def timed_merge(*args: Any, **kwargs: Any) -> Any:
        t0 = time.process_time()
        try:
            return real_merge(*args, **kwargs)
        finally:
            merge_cpu.append(time.process_time() - t0)

    scenario = with_overrides(load_scenario(SCENARIO), duration_s=DURATION_S)
    runs: dict[str, list[tuple[float, float, float]]] = {"view": [], "no view": []}
    launcher.merge = timed_merge
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for rep in range(repeats):
                order = ("view", "no view") if rep % 2 == 0 else ("no view", "view")
                for variant in order:
                    runner.machine_view = real_view if variant == "view" else _no_view
                    t0 = time.process_time()
                    result = launcher.run(
                        scenario,
                        BusConfig(interface="virtual", channel=f"bench-view3d-{rep}-{variant}"),
                        Path(tmp) / f"{variant}.mcap",
                        show_progress=False,
                        say=lambda _: None,
                    )
                    merged = merge_cpu[-1]
                    cpu = (time.process_time() - t0 - merged) / scenario.n_ticks
                    runs[variant].append((float(result.bridge["cycles_per_s"]), cpu, merged))
    finally:
        runner.machine_view, launcher.merge = real_view, real_merge
    out: dict[str, Any] = {"scenario": SCENARIO, "cycles": scenario.n_ticks, "repeats": repeats}
    for variant, values in runs.items():
        out[variant] = {
            "cycles_per_s_median": statistics.median(v[0] for v in values),
            "cpu_per_cycle_us_median": 1e6 * statistics.median(v[1] for v in values),
            "cpu_per_cycle_us_best": 1e6 * min(v[1] for v in values),
            "merge_cpu_ms_median": 1e3 * statistics.median(v[2] for v in values),
        }
    return out


def _no_view(*args: Any, **kwargs: Any) -> None:
    return None


def main(argv: list[str] | None = None) -> int:
    """Run, print and write the figures."""
    parser = argparse.ArgumentParser(prog="python -m bench.view3d", description=__doc__)
    parser.add_argument("--repeats", type=int, default=4, help="alternations (4)")
    args = parser.parse_args(argv)
    result = measure(args.repeats)
    print(
        f"{result['scenario']}, {result['cycles']} lockstep cycles, {result['repeats']} runs each"
    )
    for variant in ("view", "no view"):
        r = result[variant]
        print(
            f"  {variant:8s} {r['cycles_per_s_median']:7.0f} cycles/s  CPU/cycle "
            f"{r['cpu_per_cycle_us_median']:6.0f} us (best {r['cpu_per_cycle_us_best']:.0f})  "
            f"merge CPU {r['merge_cpu_ms_median']:.0f} ms"
        )
    print(f"wrote {write('view3d', result)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
