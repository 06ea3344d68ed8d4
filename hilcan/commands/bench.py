"""``hilcan bench``: the benchmarks (same as ``python -m bench``)."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    import bench.__main__ as bench_main

    p = sub.add_parser(
        "bench",
        help="run the benchmarks; print a table and write JSON",
        description=bench_main.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    bench_main.add_arguments(p)
    return p


def run(args: argparse.Namespace) -> int:
    import bench.__main__ as bench_main

    return bench_main.run_args(args)
