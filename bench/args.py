"""The benchmarks' command-line options, shared by ``python -m bench`` and ``hilcan bench``.

Kept apart from the benchmarks themselves, which load only when one is run.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from can_bridge.rt import add_rt_priority_argument

__all__ = ["ONLY", "add_arguments"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true", help="short runs (under 2 minutes)")
    parser.add_argument("--out", type=Path, help="folder for bench.json (default bench/results)")
    add_rt_priority_argument(parser, "the realtime sections")
    add_only_arguments(parser)


def add_only_arguments(parser: argparse.ArgumentParser) -> None:
    """``--only fuzz|soak`` and their sizes (also used by ``hilcan bench``)."""
    parser.add_argument(
        "--only",
        choices=ONLY,
        help="run one long benchmark not in the default set: fuzz (random frames into a "
        "running loop), soak (lockstep cycles with recording; memory and descriptors), trace "
        "(trace cost per call on the loop, before/after, and lockstep slowdown), trace-soak "
        "(one recorded hour at 300 Hz; memory), sweep (a sweep's speed-up on 1 vs 2 "
        "workers, each engine's per-run overhead), profile (the one-process lockstep loop "
        "per operation, traced and untraced, and the default `hilcan run`'s wall time by phase) "
        "bitrate (the stick cylinder's impedance loop at 250, 125 and 50 kbit/s on the wire "
        "model) or realtime (300 Hz and 1 kHz for --rt-duration each, two processes, beside "
        "cyclictest; with --rt-priority for SCHED_FIFO)",
    )
    parser.add_argument(
        "--frames", type=int, metavar="N", help="--only fuzz: random frames (default 10^6)"
    )
    parser.add_argument(
        "--rt-duration",
        type=float,
        metavar="S",
        help="--only realtime: seconds per rate (default 600, --quick 30)",
    )
    parser.add_argument(
        "--cycles",
        type=int,
        metavar="N",
        help="--only soak: lockstep cycles (default 10^6); --only trace-soak: recorded cycles "
        "(default 1.08 M, an hour at 300 Hz)",
    )


#: The benchmarks ``--only`` runs, none of them part of the default run.
ONLY = ("fuzz", "soak", "trace", "trace-soak", "sweep", "profile", "bitrate", "realtime")
