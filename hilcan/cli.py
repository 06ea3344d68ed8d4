"""The ``hilcan`` command line: one module per verb under ``hilcan.commands``.

Each command module provides ``add_parser(subparsers)`` (which returns its
parser) and ``run(args) -> int``. Logging is configured here only. Errors of
the ``HilcanError`` tree print as one line and exit 1; ``--debug`` re-raises.
"""

from __future__ import annotations

import argparse
import atexit
import gc
import importlib
import logging
import sys

from hilcan import __version__
from hilcan.errors import ConfigError, HilcanError

#: The verbs, in help order: the verb, its module under ``hilcan.commands`` and one
#: line of help. A command's module (and what it imports) loads only when it runs,
#: so ``hilcan --version`` and ``hilcan --help`` stay fast.
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("run", "run a co-simulation (bridge + controller) and record an MCAP trace"),
    "bridge": ("bridge", "run the plant FMU as the machine's ECUs on a bus"),
    "bus-load": ("bus_load", "worst-case bus load of a DBC at its cycle times"),
    "trace": ("trace", "inspect MCAP traces: info, plot, export, compare, decode, recover"),
    "identify": ("identify", "identify the position loop pole or the environment from a trace"),
    "analyze": ("analyze", "analyse a scenario's loop before running it: Nyquist stability"),
    "record": ("record", "record a live bus passively into an MCAP trace"),
    "replay": ("replay", "play one side of a recorded run back onto a bus"),
    "vcan": ("vcan", "check SocketCAN and a vcan/can interface"),
    "rt": ("rt", "what this machine permits a realtime run (SCHED_FIFO, mlockall, cores)"),
    "faults": ("faults", "fault classes: run each as a short lockstep run, report the table"),
    "sweep": ("sweep", "many lockstep runs over scenario keys: a process pool, Dask or Ray"),
    "bench": ("bench", "run the benchmarks; print a table and write JSON"),
    "export-fmu": ("export_fmu", "export a machine as an FMI 3.0 FMI-LS-BUS network FMU"),
}


def _top_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hilcan",
        description="Hardware-in-the-loop co-simulation over CAN.",
        epilog="commands:\n"
        + "\n".join(f"  {verb:10} {help_}" for verb, (_, help_) in COMMANDS.items())
        + "\n\n'hilcan COMMAND --help' tells more.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"hilcan {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks, log at DEBUG")
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO")
    parser.add_argument("command", metavar="COMMAND", choices=list(COMMANDS))
    parser.add_argument("args", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    return parser


def build_parser(verb: str) -> argparse.ArgumentParser:
    """The parser of one verb (imports that command's module only)."""
    module = importlib.import_module(f"hilcan.commands.{COMMANDS[verb][0]}")
    parser = argparse.ArgumentParser(prog="hilcan")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    module.add_parser(sub).set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    # At exit the interpreter's last garbage collections walk every object the command left
    # (numpy's, cantools', the FMU's model description...): 50-100 ms of a short command's
    # wall time. Frozen, they are left to the operating system, as any object still alive
    # at exit is; reference counting frees (and closes, flushes) what it frees as before.
    # Registered once, however many times main runs in a process.
    atexit.unregister(gc.freeze)
    atexit.register(gc.freeze)
    top = _top_parser().parse_args(argv)
    rest = list(top.args)
    # the global flags are welcome after the verb too (`hilcan run --debug`)
    for flag, attr in (("--debug", "debug"), ("-v", "verbose"), ("--verbose", "verbose")):
        cut = rest.index("--") if "--" in rest else len(rest)
        if flag in rest[:cut]:
            rest.remove(flag)
            setattr(top, attr, True)
    args = build_parser(top.command).parse_args([top.command, *rest])
    args.debug, args.verbose = top.debug, top.verbose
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
