"""``hilcan bench``: the benchmarks (same as ``python -m bench``)."""

from __future__ import annotations

import argparse

from bench.args import add_arguments


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "bench",
        help="run the benchmarks; print a table and write JSON",
        description="FMU step cost, closed-loop throughput and where the time goes, recording "
        "overhead, realtime timing, bus load, growth with frames per cycle. "
        "Writes bench/results/bench.json.",
    )
    add_arguments(p)
    return p


def run(args: argparse.Namespace) -> int:
    import bench.__main__ as bench_main  # the benchmarks load only when asked for

    return bench_main.run_args(args)
