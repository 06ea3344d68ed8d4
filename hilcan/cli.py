"""The ``hilcan`` command line: one module per verb under ``hilcan.commands``.

Each command module provides ``add_parser(subparsers)`` (which returns its
parser) and ``run(args) -> int``. Logging is configured here only. Errors of
the ``HilcanError`` tree print as one line and exit 1; ``--debug`` re-raises.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from hilcan import __version__
from hilcan.errors import ConfigError, HilcanError

#: The verbs, in help order; each is ``hilcan.commands.<module>``.
COMMANDS: tuple[str, ...] = (
    "run",
    "bridge",
    "bus_load",
    "bench",
    "vcan",
    "trace",
    "identify",
    "replay",
    "record",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hilcan",
        description="Hardware-in-the-loop co-simulation over CAN.",
    )
    parser.add_argument("--version", action="version", version=f"hilcan {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks, log at DEBUG")
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        module = importlib.import_module(f"hilcan.commands.{name}")
        p = module.add_parser(sub)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.DEBUG if args.debug else logging.INFO if args.verbose else logging.WARNING
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except HilcanError as exc:
        if args.debug:
            raise
        if isinstance(exc, ConfigError) and len(exc.problems) > 1:
            print(f"error: {len(exc.problems)} problems:", file=sys.stderr)
            for p in exc.problems:
                print(f"  {p}", file=sys.stderr)
        else:
            print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
