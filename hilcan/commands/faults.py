"""``hilcan faults report``: every fault class as a short lockstep run, and the table.

Each class (loss, delay, repetition, insertion, corruption, masquerade, wrong
sequence, replay, blocked channel, flood, node crash, and the controller's own
sensor faults) runs as a 2 s lockstep co-simulation in this process on python-can's
virtual bus, with the fault injected from 1.0 s to 1.5 s of plant time; the table
gives, per class: injected, detected (and how), the plant time from the first fault
to its detection and to the safe state, and whether the loop recovered.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "faults",
        help="fault classes: run each as a short lockstep run and report the table",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    actions = p.add_subparsers(dest="faults_action", metavar="ACTION", required=True)
    report = actions.add_parser(
        "report",
        help="run every fault class (about a minute) and print the per-class table",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    report.add_argument(
        "--out",
        type=Path,
        metavar="MD",
        help="write the table into this Markdown file (between its fault-table markers, "
        "or as a new page), e.g. docs/faults.md",
    )
    report.add_argument("--json", type=Path, metavar="FILE", help="write every row as JSON")
    report.add_argument(
        "--only",
        action="append",
        metavar="CLASS",
        help="run only this class (repeatable); classes: see --list",
    )
    report.add_argument("--list", action="store_true", help="list the classes and exit")
    report.add_argument(
        "--keep", type=Path, metavar="DIR", help="keep each run's trace in DIR (<class>.mcap)"
    )
    return p


def run(args: argparse.Namespace) -> int:
    from hilcan import fault_report
    from hilcan.errors import ConfigError

    if args.list:
        names = fault_report.message_names(fault_report.base_scenario())
        for c in fault_report.CLASSES:
            print(f"{c.key:18} {c.title}: {c.describe(names)}")
        return 0
    known = [c.key for c in fault_report.CLASSES]
    unknown = [k for k in args.only or [] if k not in known]
    if unknown:
        raise ConfigError(f"unknown fault class {unknown[0]!r}; classes: {', '.join(known)}")
    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)

    def progress(row: fault_report.Row) -> None:
        print(f"  {row.title}: {row.wall_s:.1f} s", file=sys.stderr, flush=True)

    rows = fault_report.run_report(args.only, args.keep, progress)
    print(fault_report.markdown_table(rows))
    command_line = "hilcan faults report" + "".join(
        f" {flag} {shlex.quote(str(value))}"
        for flag, value in (("--out", args.out), ("--json", args.json))
        if value is not None
    )
    command_line += "".join(f" --only {k}" for k in args.only or [])
    if args.out is not None:
        fault_report.write_markdown(rows, args.out, command_line)
        print(f"wrote {args.out}", file=sys.stderr)
    if args.json is not None:
        fault_report.write_json(rows, args.json)
        print(f"wrote {args.json}", file=sys.stderr)
    return 0
