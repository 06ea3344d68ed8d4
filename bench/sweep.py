"""``hilcan bench --only sweep``: how a sweep scales, and what each engine costs per run.

1. Speed-up of a 64-run sweep (short lockstep runs of the pulsed scenario over K_D) on the
   local pool with 1 and with 2 workers, each after a warm-up batch (so that both measure
   runs, not the workers' imports), in the order 1, 2, 2, 1 workers with half the runs each
   (a load that drifts weighs on both); the target is 0.9 x 2 on a 2-core machine. Beside
   it, how busy the pool kept its workers: the runs' own times over workers x wall time
   (below 1 when the engine leaves a worker idle; a machine loaded by others slows the runs
   themselves and shows in the run times instead), and how many cores the workers got (their
   CPU time over the wall time: 2 workers on a machine others load get less than 2).
2. The per-run overhead of each engine (local pool, Dask LocalCluster, local Ray; the last
   two when installed) against the run's own time: the same runs on 2 workers,
   ``overhead = wall * workers / runs - mean run time`` (the run time measured inside the
   worker), and the engine's start-up time apart.
3. What reusing the FMU instance saves: the same short run in this process, alternately on
   the reused instance (reset) and on a new one (extracted, loaded, instantiated, freed).

Beside each figure, the machine's load average (1 minute) at its start and end: these
machines are shared and noisy (a load above the 2 cores leaves the 2 workers less than two
cores); read the ratios, and run it again before believing one. ``--quick`` (12 runs, 6 per
engine, 6 pairs) is for CI: it took 31 s here at a load of 2-4, 66 s at 5-9 and 100 s at 11;
the full run (64, 16, 16) 82 s at a load of 4-7 and 137 s at 7-9. The quick figures are
too short to rest on: read the full run's.
"""

from __future__ import annotations

import importlib.util
import multiprocessing
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hilcan.sweep import ResultsTable, SweepSpec, load_spec, make_engine, run_one, run_sweep

#: Simulated time of each run, s: short, so that 64 runs on one worker take about 30 s here.
RUN_DURATION_S = 0.1
#: Speed-up on 2 workers that counts as scaling (0.9 x 2).
TARGET_SPEEDUP = 1.8


def _spec(folder: Path, runs: int) -> SweepSpec:
    values = ", ".join(repr(float(v)) for v in np.linspace(5e4, 2e5, runs))
    path = folder / "bench-sweep.toml"
    path.write_text(
        f'base = "pulsed"\nduration_s = {RUN_DURATION_S!r}\n'
        f'metrics = ["peak contact force N"]\n[axes]\n"controller.k_d_n_per_m" = [{values}]\n'
    )
    return load_spec(path)


def load_average() -> float:
    """The machine's 1-minute load average (others' work shows here)."""
    return os.getloadavg()[0]


def children_cpu_s() -> float:
    """CPU time (user + system) used so far by this process's live child processes (the
    pool's workers), s, from ``/proc``; 0 where there is no ``/proc``."""
    ticks = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for child in multiprocessing.active_children():
        try:
            fields = Path(f"/proc/{child.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / ticks  # utime, stime
    return total


def _timed_sweep(engine: Any, spec: SweepSpec, folder: Path) -> dict[str, Any]:
    """One sweep on a warm engine: wall time, the runs' own times, failures, load, and the
    cores the pool's workers got (their CPU time over the wall time)."""
    warm = _spec(folder / "warm", engine.capacity()) if engine.capacity() else spec
    run_sweep(warm, engine, ResultsTable(folder / "warm", warm.parameter_names, "csv"))
    table = ResultsTable(folder / "timed", spec.parameter_names, "csv")
    load = [load_average()]
    cpu0 = children_cpu_s()
    t0 = time.monotonic()
    report = run_sweep(spec, engine, table)
    wall = time.monotonic() - t0
    cpu = children_cpu_s() - cpu0
    load.append(load_average())
    run_times = [r["wall_s"] for r in report.rows if isinstance(r.get("wall_s"), float)]
    figures = _figures(len(report.rows), report.failed, wall, run_times, engine.capacity(), load)
    return {**figures, "workers_cpu_s": cpu, "cores_used": cpu / wall}


def _figures(
    runs: int,
    failed: int,
    wall_s: float,
    run_times: list[float],
    workers: int,
    load: list[float],
) -> dict[str, Any]:
    return {
        "runs": runs,
        "failed": failed,
        "wall_s": wall_s,
        "runs_per_s": runs / wall_s,
        "run_time_median_s": statistics.median(run_times),
        "run_time_mean_s": statistics.fmean(run_times),
        "run_times_s": run_times,
        # how busy the engine kept its workers: the runs' own time over workers x wall
        "parallel_efficiency": sum(run_times) / (workers * wall_s),
        "load_average": load,
    }


def fmu_reuse(pairs: int) -> dict[str, Any]:
    """The run's own time on the reused FMU instance and on a new one, alternately, in
    this process (:func:`hilcan.sweep.run_one`); medians, and the saving per run."""
    from hilcan.sweep import WORKER_PLANTS, tasks_of

    with tempfile.TemporaryDirectory(prefix="bench-sweep-reuse-") as tmp:
        spec = _spec(Path(tmp), pairs)
        times: dict[bool, list[float]] = {True: [], False: []}
        load = [load_average()]
        for i, (reused, new) in enumerate(
            zip(tasks_of(spec, Path(tmp)), tasks_of(spec, Path(tmp), False), strict=True)
        ):
            if i == 0:  # warm: imports, and the instance to reuse
                run_one(reused)
                run_one(new)
            for task in (reused, new) if i % 2 else (new, reused):
                row = run_one(task)
                if row["status"] != "ok":
                    raise RuntimeError(f"bench run failed: {row['error']}")
                times[task.reuse_fmu].append(row["wall_s"])
        load.append(load_average())
        WORKER_PLANTS.close()
    on, off = statistics.median(times[True]), statistics.median(times[False])
    return {
        "pairs": pairs,
        "run_time_reused_median_s": on,
        "run_time_new_instance_median_s": off,
        "saving_per_run_s": off - on,
        "saving_to_run_time": (off - on) / off,
        "load_average": load,
    }


def _folder(root: Path, name: str) -> Path:
    path = root / name
    (path / "warm").mkdir(parents=True, exist_ok=True)
    return path


def run_bench(
    runs: int = 64,
    overhead_runs: int = 16,
    say: Callable[[str], object] = print,
    reuse_pairs: int = 16,
    engines: tuple[str, ...] = ("pool", "dask", "ray"),
) -> dict[str, Any]:
    """The three measurements; see the module's docstring.

    Parameters
    ----------
    runs : int
        Runs of the speed-up sweep.
    overhead_runs : int
        Runs per engine for the overhead.
    say : callable
        Progress notices.
    reuse_pairs : int
        Runs on the reused FMU instance, and as many on a new one.
    engines : tuple of str
        The engines whose overhead is measured (those not installed are skipped).

    Returns
    -------
    dict
        ``speedup`` (1 and 2 workers, their ratio), ``engines`` (per engine: start-up,
        wall, mean run time, overhead per run and its ratio to the run time),
        ``fmu_reuse`` (run times with and without), each with ``load_average`` (at the
        start and end of each part), and ``wall_s``.
    """
    t_start = time.monotonic()
    out: dict[str, Any] = {"run_duration_s": RUN_DURATION_S, "runs": runs}
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        root = Path(tmp)
        # 1, 2, 2, 1 workers, half the runs each: a load that drifts (these machines are
        # shared) weighs on both alike
        halves = [_spec(_folder(root, f"half{i}"), runs // 2) for i in range(2)]
        parts: dict[int, list[dict[str, Any]]] = {1: [], 2: []}
        for i, workers in enumerate((1, 2, 2, 1)):
            say(f"sweep: {runs // 2} runs on the pool, {workers} worker(s) ({i + 1}/4) ...")
            with make_engine("pool", workers) as engine:
                spec = halves[i % 2 if workers == 1 else (i + 1) % 2]
                parts[workers].append(_timed_sweep(engine, spec, _folder(root, f"w{i}")))
        per_workers = {
            w: _figures(
                sum(m["runs"] for m in ms),
                sum(m["failed"] for m in ms),
                sum(m["wall_s"] for m in ms),
                [t for m in ms for t in m["run_times_s"]],
                w,
                [x for m in ms for x in m["load_average"]],
            )
            | {
                "workers_cpu_s": sum(m["workers_cpu_s"] for m in ms),
                "cores_used": sum(m["workers_cpu_s"] for m in ms) / sum(m["wall_s"] for m in ms),
            }
            for w, ms in parts.items()
        }
        speedup = per_workers[1]["wall_s"] / per_workers[2]["wall_s"]
        out["speedup"] = {
            "1_worker": per_workers[1],
            "2_workers": per_workers[2],
            "speedup_2_over_1": speedup,
            "target": TARGET_SPEEDUP,
            "meets_target": speedup >= TARGET_SPEEDUP,
        }
        small = _spec(_folder(root, "small"), overhead_runs)
        measured: dict[str, Any] = {}
        for name, module in (("pool", None), ("dask", "distributed"), ("ray", "ray")):
            if name not in engines:
                continue
            if module is not None and importlib.util.find_spec(module) is None:
                measured[name] = {
                    "skipped": f"{module} is not installed (pip install hilcan[{name}])"
                }
                continue
            say(f"sweep: engine {name}, {overhead_runs} runs on 2 workers ...")
            t0 = time.monotonic()
            load = load_average()
            with make_engine(name, 2) as engine:
                started = time.monotonic() - t0
                m = _timed_sweep(engine, small, _folder(root, f"e-{name}"))
                workers = engine.capacity()
            overhead = m["wall_s"] * workers / m["runs"] - m["run_time_mean_s"]
            measured[name] = {
                **m,
                "workers": workers,
                "start_s": started,
                "load_average": [load, *m["load_average"]],
                "overhead_per_run_s": overhead,
                "overhead_to_run_time": overhead / m["run_time_mean_s"],
            }
        out["engines"] = measured
    say(f"sweep: FMU instance reused or new, {reuse_pairs} runs each ...")
    out["fmu_reuse"] = fmu_reuse(reuse_pairs)
    out["wall_s"] = time.monotonic() - t_start
    return out


def _load(m: dict[str, Any]) -> str:
    values = m.get("load_average") or []
    return f"load {min(values):.1f}-{max(values):.1f}" if values else "load ?"


def print_report(r: dict[str, Any]) -> None:
    s = r["speedup"]
    one, two = s["1_worker"], s["2_workers"]
    print(f"\n== sweep: {r['runs']} lockstep runs of {r['run_duration_s']} s (pulsed, K_D)")
    print("   (a shared machine: the 1-minute load average beside each figure)")
    for label, m in (("1 worker ", one), ("2 workers", two)):
        print(
            f"  pool, {label}: {m['wall_s']:6.1f} s, {m['runs_per_s']:5.2f} runs/s, "
            f"run time median {m['run_time_median_s'] * 1e3:6.0f} ms, workers busy "
            f"{m['parallel_efficiency']:.0%}, {m['failed']} failed; workers got "
            f"{m['cores_used']:.2f} cores; {_load(m)}"
        )
    verdict = "meets" if s["meets_target"] else "misses"
    both = {"load_average": [*one["load_average"], *two["load_average"]]}
    print(
        f"  speed-up 2 over 1 worker: {s['speedup_2_over_1']:.2f} "
        f"({verdict} the target {s['target']:.1f}); {_load(both)}"
    )
    print("\n== per-run overhead of each engine (2 workers; against the run's own time)")
    for name, e in r["engines"].items():
        if "skipped" in e:
            print(f"  {name:5} skipped: {e['skipped']}")
            continue
        print(
            f"  {name:5} start {e['start_s']:5.1f} s; {e['runs_per_s']:5.2f} runs/s; run time "
            f"{e['run_time_mean_s'] * 1e3:6.0f} ms; overhead {e['overhead_per_run_s'] * 1e3:6.1f}"
            f" ms per run ({e['overhead_to_run_time']:.1%} of it); {_load(e)}"
        )
    f = r["fmu_reuse"]
    print("\n== the FMU instance reused (reset) or new, run by run in one process")
    print(
        f"  run time median: reused {f['run_time_reused_median_s'] * 1e3:.0f} ms, new "
        f"{f['run_time_new_instance_median_s'] * 1e3:.0f} ms: {f['saving_per_run_s'] * 1e3:.1f}"
        f" ms saved per run ({f['saving_to_run_time']:.1%}); {_load(f)}"
    )
    print(f"\nwall time {r['wall_s']:.0f} s")
