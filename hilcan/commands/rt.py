"""``hilcan rt check``: what this machine permits a realtime run.

Tries SCHED_FIFO, mlockall and CPU affinity on this process (and undoes each at
once), counts the cores, and says whether cyclictest (rt-tests) is installed to
measure the scheduling floor. Changes nothing.
"""

from __future__ import annotations

import argparse

from can_bridge.rt import CPU_INDEX, Capabilities, capabilities


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``rt`` (with its ``check`` action) and return its parser."""
    parser = subparsers.add_parser(
        "rt",
        help="what this machine permits a realtime run (SCHED_FIFO, mlockall, cores)",
        description=(
            "Try SCHED_FIFO, mlockall and CPU affinity here (each undone at once), count the "
            "cores, and say whether cyclictest is installed. Changes nothing."
        ),
    )
    actions = parser.add_subparsers(dest="rt_action", metavar="ACTION", required=True)
    check = actions.add_parser("check", help="report what realtime mode gets on this machine")
    check.add_argument(
        "--strict",
        action="store_true",
        help="exit 1 unless SCHED_FIFO, mlockall and one core per node are all available",
    )
    return parser


def report_lines(caps: Capabilities) -> list[str]:
    """The report, one fact a line."""
    yes = {True: "yes", False: "no"}
    cores = ", ".join(str(c) for c in caps.allowed_cores) or "?"
    if len(caps.allowed_cores) >= 2:
        pinning = ", ".join(
            f"{role} on core {caps.allowed_cores[i % len(caps.allowed_cores)]}"
            for role, i in CPU_INDEX.items()
        )
    else:
        pinning = "none (both nodes share the one core)"
    runtime = (
        "unlimited"
        if caps.rt_runtime_us == -1
        else f"{caps.rt_runtime_us} µs per s"
        if caps.rt_runtime_us is not None
        else "?"
    )
    lines = [
        f"cores: {caps.cores} (allowed here: {cores})",
        f"SCHED_FIFO: {caps.sched_fifo_detail} (max priority {caps.fifo_max_priority})",
        f"mlockall: {caps.mlockall_detail}",
        f"CPU affinity: {yes[caps.affinity]}; realtime pins {pinning}",
        f"real-time throttling: {runtime}",
        f"kernel preemption: {caps.preempt}",
        f"cyclictest: {caps.cyclictest or 'not installed (apt rt-tests)'}",
    ]
    lines += [f"note: {p}" for p in caps.problems]
    return lines


def run(args: argparse.Namespace) -> int:
    """Print the report; with ``--strict`` exit 1 when something is missing."""
    caps = capabilities()
    print("\n".join(report_lines(caps)))
    return 1 if args.strict and caps.problems else 0
