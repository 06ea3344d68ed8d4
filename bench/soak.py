"""Soak: a long lockstep run with recording; resident memory and open files must stay flat.

The bridge and the controller run in one process on python-can's ``virtual`` bus, built by
the runners ``hilcan run`` uses, each recording its MCAP trace into a temporary folder (the
pulsed scenario, whose pulses repeat every 4 s, lengthened to ``n_cycles``). Every
``n_cycles / samples`` cycles the bridge's progress callback samples the process's resident
memory (``VmRSS`` of ``/proc/self/status``; both nodes are threads of this process), its open
file descriptors (``/proc/self/fd``), its live Python objects and threads, and the trace
sizes. After the loop the two traces are merged into one file as ``hilcan run`` does, and
the folder is deleted.

Growth is the least-squares slope over the samples after the first ``WARM_UP`` of the run
(allocator pools, caches and the first trace chunks settle there), per 10^5 cycles. Memory is
called flat when that slope, over 10^6 cycles, adds less than ``FLAT_RSS_FRACTION`` of the
starting RSS or ``FLAT_RSS_KB``, whichever is larger; file descriptors when the count after
the warm-up never changes.

``python -m bench.soak [--cycles N]`` or ``hilcan bench --only soak [--cycles N]``.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from bench.common import write
from bench.fuzz import lockstep_pair
from can_bridge.trace import merge
from hilcan.scenario import load_scenario, with_overrides

#: Share of the run before the growth fit starts.
WARM_UP = 0.1
#: Flat memory: the fitted growth over 10^6 cycles stays below this share of the start ...
FLAT_RSS_FRACTION = 0.02
#: ... or below this many kB, whichever is larger.
FLAT_RSS_KB = 2048


def rss_kb() -> int:
    """Resident set size of this process, kB (``VmRSS``)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return -1


def open_fds() -> int:
    """Open file descriptors of this process."""
    return len(os.listdir("/proc/self/fd"))


def slope(xs: Sequence[float], ys: Sequence[float]) -> float:
    """Least-squares slope of ``ys`` over ``xs`` (``nan`` for fewer than two points)."""
    n = len(xs)
    if n < 2:
        return math.nan
    mx, my = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mx) ** 2 for x in xs)
    if sxx == 0:
        return math.nan
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx


def chunk_count(path: Path) -> int:
    """Chunks in an MCAP file, from its summary section."""
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    return len(summary.chunk_indexes) if summary is not None else 0


def summarise(samples: list[dict[str, float]], key: str) -> dict[str, float]:
    """Start, end, max and the growth per 10^5 cycles (after the warm-up) of one figure."""
    last = samples[-1]["cycle"]
    fit = [s for s in samples if s["cycle"] >= WARM_UP * last] or samples
    return {
        "start": samples[0][key],
        "after_warm_up": fit[0][key],
        "end": samples[-1][key],
        "max": max(s[key] for s in samples),
        "min": min(s[key] for s in samples),
        "growth_per_1e5_cycles": 1e5 * slope([s["cycle"] for s in fit], [s[key] for s in fit]),
    }


def run_soak(
    n_cycles: int = 1_000_000,
    *,
    samples: int = 100,
    scenario: str = "pulsed",
    record: bool = True,
    merge_traces: bool = True,
    say: Callable[[str], object] | None = None,
) -> dict[str, Any]:
    """Run ``n_cycles`` lockstep cycles with recording (``record=False``: without, the
    control run), sampling memory and descriptors ``samples`` times; returns the figures
    (see the module docstring)."""
    base = load_scenario(scenario)
    sc = with_overrides(base, duration_s=n_cycles / base.run.rate_hz)
    every = max(1, n_cycles // samples)
    taken: list[dict[str, float]] = []
    t0 = time.monotonic()

    with tempfile.TemporaryDirectory(prefix="hilcan-soak-") as tmp:
        folder = Path(tmp)

        def sample(done: int) -> None:
            traces = sum(p.stat().st_size for p in folder.glob("*.mcap"))
            taken.append(
                {
                    "cycle": done,
                    "wall_s": time.monotonic() - t0,
                    "rss_kb": rss_kb(),
                    "open_fds": open_fds(),
                    "python_objects": len(gc.get_objects()),
                    "threads": threading.active_count(),
                    "trace_bytes": traces,
                }
            )
            if say is not None and len(taken) % 10 == 1:
                s = taken[-1]
                say(
                    f"  soak: cycle {done} of {n_cycles}, RSS {s['rss_kb'] / 1024:.1f} MiB, "
                    f"{s['open_fds']} fds, trace {traces / 1e6:.0f} MB"
                )

        def progress(done: int, total: int) -> None:
            if done == 1 or done % every == 0 or done == total:
                sample(done)

        channel = f"soak-{time.monotonic_ns()}"
        pair = lockstep_pair(sc, folder if record else None, channel, progress=progress)
        loop_s = pair.wall_s
        chunks = sum(chunk_count(p) for p in folder.glob("*.mcap"))
        merged: dict[str, Any] = {}
        if record and merge_traces and not pair.errors:
            inputs = [folder / "bridge.mcap", folder / "controller.mcap"]
            t1 = time.monotonic()
            report = merge(inputs, folder / "run.mcap")
            merged = {
                "bytes": (folder / "run.mcap").stat().st_size,
                "messages": report.messages,
                "merge_s": time.monotonic() - t1,
                "rss_kb_after": rss_kb(),
            }
    cycles = int(pair.bridge.get("cycles", 0))
    rss = summarise(taken, "rss_kb") if taken else {}
    fds = summarise(taken, "open_fds") if taken else {}
    objects = summarise(taken, "python_objects") if taken else {}
    fitted = [s for s in taken if s["cycle"] >= WARM_UP * (taken[-1]["cycle"] if taken else 0)]
    limit_kb = max(FLAT_RSS_KB, FLAT_RSS_FRACTION * rss.get("start", 0))
    return {
        "cycles_requested": n_cycles,
        "cycles": cycles,
        "scenario": scenario,
        "recorded": record,
        "rate_hz": sc.run.rate_hz,
        "loop_wall_s": loop_s,
        "cycles_per_s": cycles / loop_s if loop_s > 0 else math.nan,
        "errors": pair.errors,
        "trace_bytes": pair.trace_bytes,
        "trace_bytes_per_cycle": sum(pair.trace_bytes.values()) / cycles if cycles else math.nan,
        # the MCAP writer keeps one chunk index per written chunk until the file is closed
        "trace_chunks": chunks,
        "rss_growth_per_chunk_b": (
            1024 * (rss["end"] - rss["after_warm_up"]) / (chunks * (1 - WARM_UP))
            if chunks and rss
            else math.nan
        ),
        "merged": merged,
        "rss_kb": rss,
        "open_fds": fds,
        "python_objects": objects,
        "rss_growth_per_1e6_cycles_kb": 10 * rss.get("growth_per_1e5_cycles", math.nan),
        "rss_flat_limit_kb": limit_kb,
        "rss_flat": bool(10 * abs(rss.get("growth_per_1e5_cycles", math.inf)) < limit_kb),
        "fds_flat": bool(fitted) and len({s["open_fds"] for s in fitted}) == 1,
        "bridge": pair.bridge,
        "controller": pair.controller,
        "samples": taken,
    }


def print_report(r: dict[str, Any]) -> None:
    how = "with recording" if r["recorded"] else "without recording"
    print(f"\n== soak: {r['cycles']} lockstep cycles {how} ({r['scenario']})")
    print(
        f"  loop {r['loop_wall_s']:.0f} s wall, {r['cycles_per_s']:.0f} cycles/s; "
        f"errors {len(r['errors'])}"
    )
    traces = ", ".join(f"{k} {v / 1e6:.1f} MB" for k, v in r["trace_bytes"].items())
    if traces:
        print(
            f"  traces: {traces} ({r['trace_bytes_per_cycle']:.0f} B/cycle, "
            f"{r['trace_chunks']} chunks; RSS growth {r['rss_growth_per_chunk_b']:.0f} B/chunk)"
        )
    if r["merged"]:
        m = r["merged"]
        print(
            f"  merged: {m['bytes'] / 1e6:.1f} MB, {m['messages']} messages, {m['merge_s']:.0f} s"
        )
    for key, unit, scale in (("rss_kb", "MiB", 1024), ("open_fds", "", 1)):
        s = r[key]
        if not s:
            continue
        print(
            f"  {key:9} start {s['start'] / scale:.1f}{unit}  after warm-up "
            f"{s['after_warm_up'] / scale:.1f}  end {s['end'] / scale:.1f}  max "
            f"{s['max'] / scale:.1f}  growth {s['growth_per_1e5_cycles'] / scale:+.3f}{unit} "
            f"per 1e5 cycles"
        )
    o = r["python_objects"]
    if o:
        print(
            f"  objects   start {o['start']:.0f}  end {o['end']:.0f}  growth "
            f"{o['growth_per_1e5_cycles']:+.0f} per 1e5 cycles"
        )
    print(
        f"  memory flat: {r['rss_flat']} (fitted growth {r['rss_growth_per_1e6_cycles_kb']:.0f}"
        f" kB per 1e6 cycles, limit {r['rss_flat_limit_kb']:.0f} kB); "
        f"descriptors flat: {r['fds_flat']}"
    )
    for e in r["errors"]:
        print(e, file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.soak", description=__doc__)
    parser.add_argument("--cycles", type=int, default=1_000_000, help="lockstep cycles")
    parser.add_argument("--samples", type=int, default=100, help="memory samples")
    parser.add_argument(
        "--no-record", action="store_true", help="the control run: no traces (soak_no_record.json)"
    )
    parser.add_argument("--out", type=Path, help="folder for soak.json (default bench/results)")
    args = parser.parse_args(argv)
    say = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    r = run_soak(args.cycles, samples=args.samples, record=not args.no_record, say=say)
    print_report(r)
    print(f"wrote {write('soak_no_record' if args.no_record else 'soak', r, args.out)}")
    return 0 if not r["errors"] else 1


if __name__ == "__main__":
    sys.exit(main())
