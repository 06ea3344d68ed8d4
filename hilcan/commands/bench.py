"""``hilcan bench``: the benchmarks (same as ``python -m bench``)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "bench",
        help="run the benchmarks; print a table and write JSON",
        description="FMU step cost, closed-loop throughput and where the time goes, recording "
        "overhead, realtime timing, bus load, growth with frames per cycle. "
        "Writes bench/results/bench.json.",
    )
    p.add_argument("--quick", action="store_true", help="short runs (under 2 minutes)")
    p.add_argument("--out", type=Path, help="folder for bench.json (default bench/results)")
    p.add_argument(
        "--rt-priority",
        type=int,
        metavar="N",
        help="realtime runs under SCHED_FIFO priority N when permitted",
    )
    p.add_argument(
        "--only",
        choices=("fuzz", "soak", "trace", "trace-soak", "sweep", "profile", "bitrate"),
        help="run one benchmark not in the default set: fuzz (random frames into a running "
        "loop), soak (lockstep cycles with recording; memory and descriptors), trace (trace "
        "cost on the loop, before/after; lockstep slowdown), trace-soak (a recorded hour), "
        "sweep (a sweep's speed-up on 1 vs 2 workers, each engine's per-run overhead), profile "
        "(the lockstep loop per operation, and `hilcan run`'s wall time by phase), bitrate "
        "(the impedance loop at 250/125/50 kbit/s on the wire model)",
    )
    p.add_argument("--frames", type=int, metavar="N", help="--only fuzz: random frames (10^6)")
    p.add_argument("--cycles", type=int, metavar="N", help="--only soak: lockstep cycles (10^6)")
    return p


def run(args: argparse.Namespace) -> int:
    import bench.__main__ as bench_main  # the benchmarks load only when asked for

    return bench_main.run_args(args)
