"""Shared pieces of the benchmarks: repeat-and-summarise, machine facts, JSON out."""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

from hilcan import __version__

RESULTS = Path(__file__).parent / "results"

#: Sets up loopback multicast inside the namespace, then runs the rest of the command line.
_NETNS_SETUP = 'ip link set lo up multicast on && ip route add 224.0.0.0/4 dev lo && exec "$@"'


def netns_prefix() -> list[str]:
    """The command prefix that runs a command in a private network namespace with
    multicast on loopback (python-can's udp_multicast stays inside it).

    As real root the namespace is made without a user namespace (``unshare -n``), so the
    nodes inside may still take SCHED_FIFO and mlockall; otherwise as a mapped root
    (``unshare -rn``), where the kernel refuses SCHED_FIFO.
    """
    flags = "-n" if os.geteuid() == 0 else "-rn"
    return ["unshare", flags, "sh", "-c", _NETNS_SETUP, "netns"]


def per_call_us(fn: Callable[[], None], calls: int, repeats: int) -> dict[str, float]:
    """Time ``calls`` calls of ``fn`` ``repeats`` times; µs per call statistics."""
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(calls):
            fn()
        samples.append((time.perf_counter_ns() - t0) / calls / 1e3)
    samples.sort()
    return {
        "median_us": statistics.median(samples),
        "p99_us": samples[min(len(samples) - 1, round(0.99 * (len(samples) - 1)))],
        "min_us": samples[0],
        "max_us": samples[-1],
        "repeats": repeats,
        "calls_per_repeat": calls,
    }


def machine() -> dict[str, str | int]:
    import fmpy
    import numpy

    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count() or 0,
        "hilcan": __version__,
        "fmpy": fmpy.__version__,
        "numpy": numpy.__version__,
    }


def write(name: str, payload: dict, out_dir: Path | None = None) -> Path:
    """Write ``payload`` with the machine facts as ``<out_dir>/<name>.json``."""
    out_dir = RESULTS if out_dir is None else out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}.json"
    path.write_text(json.dumps({"benchmark": name, "machine": machine(), **payload}, indent=2))
    return path
