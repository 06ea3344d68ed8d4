"""The machine's own real-time floor: cyclictest (rt-tests), measured in the same run.

A realtime figure of hilcan's loop means something only beside what the machine itself can
do: :func:`cyclictest` runs ``cyclictest -m -p PRIO -i INTERVAL -l LOOPS`` with a latency
histogram and gives its percentiles, so the bench can print our lateness as a ratio to the
floor's. Not installed (apt ``rt-tests``) or refused: the result says why, nothing fails.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from collections.abc import Sequence

import numpy as np

#: Histogram range, µs: latencies above it count as overflows (their maximum is still known).
HIST_MAX_US = 20_000

_MAX_RE = re.compile(r"Max Latencies:\s+(\d+)")
_OVERFLOW_RE = re.compile(r"Histogram Overflows:\s+(\d+)")


def parse_histogram(text: str, late_after_us: Sequence[int] = ()) -> dict[str, object]:
    """Percentiles of a cyclictest ``-h`` histogram (``µs count`` lines) and its summary.

    Parameters
    ----------
    text : str
        cyclictest's standard output with ``-q -h N``.
    late_after_us : sequence of int
        Thresholds: how many wake-ups came more than each of them late.

    Returns
    -------
    dict
        ``samples``, ``p50_us``, ``p99_us``, ``p999_us``, ``max_us``, ``overflows``; an
        overflow counts as the histogram's top bucket for the percentiles (and as later
        than every threshold). With thresholds, ``late``: ``{str(us): wake-ups later}``.
    """
    latencies: list[int] = []
    counts: list[int] = []
    for line in text.splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[0].isdigit() and parts[1].isdigit():
            latencies.append(int(parts[0]))
            counts.append(int(parts[1]))
    overflow = _OVERFLOW_RE.search(text)
    n_over = int(overflow.group(1)) if overflow else 0
    top = _MAX_RE.search(text)
    max_us = int(top.group(1)) if top else (max(latencies) if latencies else 0)
    if n_over:
        latencies.append(HIST_MAX_US)
        counts.append(n_over)
    c = np.cumsum(counts)
    if not len(c) or c[-1] == 0:
        raise ValueError("cyclictest printed no histogram")

    def pct(q: float) -> int:
        return int(latencies[int(np.searchsorted(c, q * c[-1]))])

    out: dict[str, object] = {
        "samples": int(c[-1]),
        "p50_us": pct(0.50),
        "p99_us": pct(0.99),
        "p999_us": pct(0.999),
        "max_us": max_us,
        "overflows": n_over,
    }
    if late_after_us:
        lat = np.asarray(latencies)
        weights = np.asarray(counts)
        out["late"] = {str(int(us)): int(weights[lat > us].sum()) for us in late_after_us}
    return out


def cyclictest(
    interval_us: int, duration_s: float, priority: int = 80, late_after_us: Sequence[int] = ()
) -> dict[str, object]:
    """Run cyclictest for ``duration_s`` at ``interval_us``; percentiles, or why not.

    Returns
    -------
    dict
        :func:`parse_histogram`'s figures (with ``late`` for ``late_after_us``) plus
        ``interval_us``, ``priority`` and the command; or ``{"skipped": reason}``.
    """
    exe = shutil.which("cyclictest")
    if exe is None:
        return {"skipped": "cyclictest not installed (apt-get install rt-tests)"}
    loops = max(1, round(duration_s * 1e6 / interval_us))
    cmd = [exe, "-m", "-p", str(priority), "-i", str(interval_us), "-l", str(loops)]
    cmd += ["-q", "-h", str(HIST_MAX_US)]
    try:
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=duration_s * 2 + 30, check=False
        )
    except subprocess.TimeoutExpired:
        return {"skipped": f"cyclictest did not finish in {duration_s * 2 + 30:.0f} s"}
    if proc.returncode != 0:
        return {"skipped": f"cyclictest failed: {proc.stderr.strip()[-300:]}"}
    try:
        out = parse_histogram(proc.stdout, late_after_us)
    except ValueError as exc:
        return {"skipped": str(exc)}
    out |= {"interval_us": interval_us, "priority": priority, "command": " ".join(cmd[1:])}
    return out
