"""``hilcan sweep``: many lockstep runs of one base scenario, one results table."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    from hilcan.sweep import ENGINES, RECYCLE_AFTER, list_sweeps

    p = sub.add_parser(
        "sweep",
        help="many lockstep runs over scenario keys: a process pool, Dask or Ray",
        description="Run a base scenario over a grid or samples of its keys (a sweep spec in "
        "TOML), each run a lockstep run on python-can's virtual bus as `hilcan run` makes it; "
        "one row per run in a results table (Parquet with pyarrow, else CSV). Shipped specs: "
        f"{', '.join(list_sweeps())}.",
    )
    p.add_argument("spec", nargs="?", help="sweep spec (TOML file, or a shipped spec's name)")
    p.add_argument(
        "--study",
        choices=list_sweeps(),
        help="a built-in study (a shipped spec), e.g. stability-map: K_e x K_D, drawn as a PNG "
        "with the Nyquist boundary of `hilcan analyze stability`",
    )
    p.add_argument("--engine", choices=ENGINES, default="pool", help="where runs execute")
    p.add_argument(
        "--address",
        help="an existing cluster: a Dask scheduler (tcp://host:8786) or a Ray cluster "
        "(ray://host:10001, or auto)",
    )
    p.add_argument(
        "--workers", type=int, metavar="N", help="local workers (default: the CPU count)"
    )
    p.add_argument(
        "--recycle",
        "--recycle-after",
        dest="recycle_after",
        type=int,
        default=RECYCLE_AFTER,
        metavar="N",
        help="pool: replace a worker process (and its FMU instance) after N runs "
        f"(default {RECYCLE_AFTER})",
    )
    p.add_argument(
        "--no-fmu-reuse",
        action="store_true",
        help="a new FMU instance for every run (default: one per worker, reset between runs)",
    )
    p.add_argument("--out", type=Path, help="the sweep's folder (default sweeps/<name>)")
    p.add_argument(
        "--format",
        choices=("parquet", "csv"),
        help="table format (default: Parquet when pyarrow is installed, else CSV)",
    )
    p.add_argument("--resume", action="store_true", help="skip the runs already in the table")
    p.add_argument(
        "--retry-failed", action="store_true", help="with --resume: run the failed runs again"
    )
    p.add_argument("--force", action="store_true", help="start over: drop an existing table")
    p.add_argument("--check", action="store_true", help="check the spec and list the runs only")
    p.add_argument("--no-progress", action="store_true", help="do not show progress")
    return p


def run(args: argparse.Namespace) -> int:
    from hilcan import launcher
    from hilcan.errors import ConfigError
    from hilcan.sweep import (
        ResultsTable,
        SweepProgress,
        load_spec,
        make_engine,
        run_sweep,
        save_stability_map,
    )

    if args.retry_failed and not args.resume:
        raise ConfigError("--retry-failed goes with --resume")
    if bool(args.spec) == bool(args.study):
        raise ConfigError("give a sweep spec, or --study NAME (not both)")
    spec = load_spec(args.spec or args.study)
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers {args.workers}: must be at least 1")
    if args.recycle_after < 1:
        raise ConfigError(f"--recycle {args.recycle_after}: must be at least 1")
    runs = spec.parameters()
    if args.check:
        print(
            f"{spec.path}: {len(runs)} runs of {spec.base} over {', '.join(spec.parameter_names)}"
        )
        return 0
    folder = args.out or Path("sweeps") / spec.name
    table = ResultsTable(folder, spec.parameter_names, args.format)
    if table.exists() and not (args.resume or args.force):
        raise ConfigError(
            f"{folder} already has results: --resume to skip its runs, --force to start over"
        )
    with make_engine(args.engine, args.workers, args.address, args.recycle_after) as engine:
        launcher.notice(f"sweep {spec.name}: {len(runs)} runs on {engine.describe()}")
        progress = None if args.no_progress else SweepProgress()  # ETA from here
        report = run_sweep(
            spec,
            engine,
            table,
            resume=args.resume,
            retry_failed=args.retry_failed,
            progress=progress,
            say=launcher.notice,
            reuse_fmu=not args.no_fmu_reuse,
        )
    print("\n".join(report.lines()))
    if spec.plot == "stability-map" and len(spec.parameter_names) >= 2 and report.rows:
        png = save_stability_map(spec, report.rows, folder, say=launcher.notice)
        print(f"figure: {png}")
    if report.interrupted:
        return 130
    return 0  # every run has its row; a failed run's row is a result of the sweep
