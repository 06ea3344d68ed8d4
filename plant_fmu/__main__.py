"""``python -m plant_fmu list | build [--plant NAME]``."""

from __future__ import annotations

import argparse
import sys
import time

from hilcan import __version__
from hilcan.errors import BuildError
from plant_fmu.build import BUILD_DIR, PLANTS, build_fmu, load_plant


def _list(_: argparse.Namespace) -> int:
    for name in PLANTS:
        plant = load_plant(name)
        print(f"{name}: {plant.description}")
        for causality in ("input", "output", "parameter"):
            print(f"  {causality}s:")
            for v in plant.by_causality(causality):
                unit = f" [{v.unit}]" if v.unit else f" ({v.type})"
                default = "" if v.start is None else f" = {v.start:g}"
                print(f"    {v.name}{unit}{default}  {v.description}")
    return 0


def _build(args: argparse.Namespace) -> int:
    names = args.plant or list(PLANTS)
    for n, name in enumerate(names, start=1):
        print(f"[{n}/{len(names)}] building {name} ...", flush=True)
        t0 = time.monotonic()
        path = build_fmu(name, version=__version__, force=args.force)
        print(f"        {path} ({time.monotonic() - t0:.1f} s)")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m plant_fmu", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="print every plant with its inputs, outputs and parameters")
    b = sub.add_parser("build", help=f"build FMUs into {BUILD_DIR}")
    b.add_argument(
        "--plant", action="append", choices=PLANTS, help="build only this plant (repeatable)"
    )
    b.add_argument(
        "--force", action="store_true", help="rebuild even an FMU whose sources are unchanged"
    )
    args = parser.parse_args(argv)
    try:
        return {"list": _list, "build": _build}[args.command](args)
    except BuildError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
