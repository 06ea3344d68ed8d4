"""``hilcan trace``: inspect MCAP traces — info, plot, export, compare, decode, recover."""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
from pathlib import Path
from typing import Any

from hilcan.errors import ConfigError, TraceError

SUBCOMMANDS = ("info", "plot", "export", "compare", "decode", "recover")


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "trace",
        help="inspect MCAP traces: info, plot, export, compare, decode, recover",
        description="Inspect hilcan MCAP traces (or a trace `hilcan record` made of a real bus).",
    )
    verbs = p.add_subparsers(dest="trace_command", metavar="VERB", required=True)

    info = verbs.add_parser("info", help="duration, channels, faults, events, metadata")
    info.add_argument("trace", type=Path)
    info.add_argument("--json", action="store_true", help="print as JSON")

    plot = verbs.add_parser(
        "plot",
        help="plot signals or a paper-figure preset as PNG",
        description="Plot signals against time, or a preset redrawing a figure of Salcudean "
        "et al.: fig3 (position tracking l_d, l), fig5 (force vs extension in contact), fig6 "
        "(l0, l_d, l), fig7 (l0 - l and H(s)f), fig8 (pulsed: position and force).",
    )
    plot.add_argument("trace", type=Path)
    plot.add_argument(
        "--signal",
        action="append",
        default=[],
        metavar="TOPIC:FIELD",
        help="signal to plot, e.g. /plant/truth:extension_m (repeatable)",
    )
    plot.add_argument(
        "--preset",
        help="a figure of the plant's paper (stick cylinder: fig3 fig5 fig6 fig7 fig8; two-link "
        "arm: lanzon_fig7 lanzon_fig24); default: the presets the trace's scenario names",
    )
    plot.add_argument(
        "--with",
        dest="others",
        action="append",
        type=Path,
        default=[],
        metavar="TRACE",
        help="another run drawn on the same preset, for presets that compare runs (payload "
        "arm: aghili_fig4, e.g. the conventional law's run beside the proposed one's)",
    )
    plot.add_argument("-o", "--out", type=Path, help="PNG file (default: TRACE-<preset>.png)")
    plot.add_argument("--dpi", type=int, default=120)

    export = verbs.add_parser("export", help="one CSV (or Parquet) table per topic")
    export.add_argument("trace", type=Path)
    export.add_argument("--format", choices=["csv", "parquet"], default="csv")
    export.add_argument("--topics", nargs="+", metavar="TOPIC", help="only these topics")
    export.add_argument("-o", "--out", type=Path, help="directory (default: TRACE stem + _csv)")
    export.add_argument("--no-progress", action="store_true")

    compare = verbs.add_parser(
        "compare",
        help="max and RMS difference per signal; exit 1 past the tolerance",
        description="Compare the numeric signals two traces share, time-aligned (same log "
        "times, else common log times, else linear interpolation of B at A's times). Exits 1 "
        "when any signal's max difference exceeds the tolerance.",
    )
    compare.add_argument("a", type=Path)
    compare.add_argument("b", type=Path)
    compare.add_argument("--topics", nargs="+", metavar="TOPIC", help="only these topics")
    compare.add_argument(
        "--tolerance", type=float, default=0.0, help="allowed max |A - B| (default 0)"
    )
    compare.add_argument(
        "--relative",
        action="store_true",
        help="tolerance as a fraction of each signal's peak-to-peak range in A",
    )
    compare.add_argument(
        "--all", action="store_true", help="list every signal, not only those past"
    )
    compare.add_argument("--json", action="store_true")

    decode = verbs.add_parser(
        "decode",
        help="re-decode the raw frames with another DBC",
        description="Decode /can/frames again with DBC FILE. -o X.mcap writes a copy of the "
        "trace with new /can/decoded/* topics; -o X.csv or no -o writes a table (CSV).",
    )
    decode.add_argument("trace", type=Path)
    decode.add_argument("--dbc", type=Path, required=True)
    decode.add_argument("-o", "--out", type=Path, help=".mcap or .csv (default: CSV on stdout)")
    decode.add_argument(
        "--direction",
        choices=["auto", "tx", "rx", "any"],
        default="auto",
        help="which frames: auto = sent frames (each bus frame once), or received ones for a "
        "passive recording",
    )
    decode.add_argument("--node", help="only frames recorded by this node")
    decode.add_argument("--no-progress", action="store_true")

    recover = verbs.add_parser("recover", help="salvage a truncated trace into a complete one")
    recover.add_argument("trace", type=Path)
    recover.add_argument("out", type=Path)
    return p


def run(args: argparse.Namespace) -> int:
    handler = {
        "info": _info,
        "plot": _plot,
        "export": _export,
        "compare": _compare,
        "decode": _decode,
        "recover": _recover,
    }[args.trace_command]
    return handler(args)


def open_trace(path: Path) -> Any:
    """A TraceReader; a truncated file's error tells the user how to recover it."""
    from can_bridge.trace import TraceReader

    try:
        return TraceReader(path)
    except TraceError as exc:
        if "file is truncated" in str(exc).removeprefix(str(path)):  # not a word of the path
            fixed = path.with_name(f"{path.stem}-recovered{path.suffix}")
            raise TraceError(
                f"{path}: the MCAP file is truncated (its writer did not finish it); salvage "
                f"what it holds with: hilcan trace recover {path} {fixed}"
            ) from exc
        raise


# -- info --------------------------------------------------------------------------------


def trace_info(path: Path) -> dict[str, Any]:
    """What ``hilcan trace info`` prints, as data."""
    from mcap.reader import make_reader

    from can_bridge.trace import EVENTS_TOPIC, FRAMES_TOPIC
    from can_bridge.trace.export import frame_nodes
    from can_bridge.wire import WIRE_TOPIC
    from hilcan.summary import latency_breakdown

    reader = open_trace(path)
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    stats = summary.statistics if summary is not None else None
    counts = reader.topics()
    start = stats.message_start_time if stats is not None else 0
    end = stats.message_end_time if stats is not None else 0
    duration_s = (end - start) / 1e9
    clock = reader.clock
    if clock is not None and clock.log_time == "plant":
        start -= clock.anchor_ns  # log time = anchor + plant time: report plant time
    channels: dict[str, dict[str, Any]] = {}
    for topic, count in counts.items():
        rate = (count - 1) / duration_s if duration_s > 0 and count > 1 else 0.0
        channels[topic] = {"messages": count, "rate_hz": round(rate, 3)}
    schemas = {}
    if summary is not None:
        for channel in summary.channels.values():
            schema = summary.schemas.get(channel.schema_id)
            schemas[channel.topic] = schema.name if schema is not None else ""
    for topic, entry in channels.items():
        entry["schema"] = schemas.get(topic, "")
    events: collections.Counter[str] = collections.Counter()
    faults: list[dict[str, Any]] = []
    for _, t_ns, message in reader.messages([EVENTS_TOPIC]) if EVENTS_TOPIC in counts else ():
        kind = str(message.get("kind"))
        events[kind] += 1
        if kind in ("safe_state_entered", "controller_fault") and len(faults) < 20:
            faults.append({"t_s": t_ns / 1e9, "kind": kind, "detail": message.get("detail")})
    nodes = frame_nodes(reader) if FRAMES_TOPIC in counts else {}
    metadata = reader.metadata()
    return {
        "file": str(path),
        "start_s": start / 1e9,
        "duration_s": duration_s,
        "messages": sum(counts.values()),
        "channels": channels,
        "frames_by_node": {f"{n} {d}": c for (n, d), c in sorted(nodes.items())},
        "events": dict(events),
        "safe_state_entries": events.get("safe_state_entered", 0),
        "controller_faults": events.get("controller_fault", 0),
        "deadline_misses": events.get("deadline_miss", 0),
        "faults": faults,
        "latency_us": latency_breakdown(reader),
        "bus": wire_info(reader, duration_s) if WIRE_TOPIC in counts else {},
        "metadata": {name: _short(data) for name, data in metadata.items()},
        "attachments": sorted(reader.attachments()),
    }


def wire_info(reader: Any, duration_s: float) -> dict[str, Any]:
    """The wire model's channel of a trace: per-message latency, measured load (the bus
    time its frames took over the run's duration) and the longest queue."""
    from can_bridge.wire import WIRE_TOPIC, latency_table

    rows = [d for _, _, d in reader.messages([WIRE_TOPIC])]
    busy_s = sum(float(d["wire_s"]) for d in rows)
    return {
        "frames": len(rows),
        "load": busy_s / duration_s if duration_s > 0 else 0.0,
        "max_backlog": max((int(d["backlog"]) for d in rows), default=0),
        "latency_us": latency_table(rows),
    }


def _short(data: dict[str, str]) -> dict[str, Any]:
    if set(data) == {"json"}:
        try:
            return json.loads(data["json"])
        except ValueError:
            return data
    return dict(data)


def _info(args: argparse.Namespace) -> int:
    info = trace_info(args.trace)
    if args.json:
        print(json.dumps(info, indent=2, default=str))
        return 0
    out = [
        f"trace: {info['file']}",
        f"duration: {info['duration_s']:.3f} s ({info['messages']} messages, "
        f"from t = {info['start_s']:.3f} s)",
        "channels:",
    ]
    width = max((len(t) for t in info["channels"]), default=0)
    for topic, c in info["channels"].items():
        out.append(
            f"  {topic:<{width}}  {c['messages']:>8} msgs  {c['rate_hz']:>9.2f} Hz  {c['schema']}"
        )
    if info["frames_by_node"]:
        out.append(
            "frames by node: " + ", ".join(f"{k}: {v}" for k, v in info["frames_by_node"].items())
        )
    out.append(
        f"safe-state entries: {info['safe_state_entries']}, controller faults: "
        f"{info['controller_faults']}, deadline misses: {info['deadline_misses']}"
    )
    if info["events"]:
        out.append("events: " + ", ".join(f"{k} {v}" for k, v in sorted(info["events"].items())))
    for f in info["faults"]:
        out.append(f"  t = {f['t_s']:.3f} s  {f['kind']}  {json.dumps(f['detail'])}")
    if info["latency_us"]:
        n = int(info["latency_us"]["total"]["n"])
        out.append(f"command latency, {n} applied commands (p50 / p99 µs):")
        for name, v in info["latency_us"].items():
            out.append(f"  {name:<25} {v['p50_us']:>9.0f} {v['p99_us']:>9.0f}")
    if info["bus"]:
        bus = info["bus"]
        out.append(
            f"bus (wire model): {bus['frames']} frames, measured load {bus['load']:.1%}, "
            f"longest queue {bus['max_backlog']} frames; latency per message (µs):"
        )
        out.append(
            f"  {'message':<20} {'n':>7} {'queue p50':>10} {'wire p50':>9} {'p50':>9} {'max':>9}"
        )
        for name, v in bus["latency_us"].items():
            out.append(
                f"  {name:<20} {v['n']:>7} {v['queue_p50_us']:>10.0f} {v['wire_p50_us']:>9.0f} "
                f"{v['latency_p50_us']:>9.0f} {v['latency_max_us']:>9.0f}"
            )
    out.append("metadata:")
    for name, data in info["metadata"].items():
        text = json.dumps(data, default=str)
        out.append(f"  {name}: {text if len(text) <= 160 else text[:157] + '...'}")
    out.append("attachments: " + (", ".join(info["attachments"]) or "none"))
    print("\n".join(out))
    return 0


# -- plot --------------------------------------------------------------------------------


def _plot(args: argparse.Namespace) -> int:
    from can_bridge.trace import plots
    from hilcan import figures

    if args.signal and args.preset:
        raise ConfigError("give either --signal or --preset, not both")
    if args.others and not args.preset:
        raise ConfigError("--with draws other runs on a preset: give --preset too")
    signals = [plots.Signal.parse(s) for s in args.signal]
    reader = open_trace(args.trace)
    if signals:
        out = args.out or args.trace.with_name(f"{args.trace.stem}-signals.png")
        plots.save_png(plots.plot_signals(reader, signals), out, dpi=args.dpi)
        print(f"wrote {out}")
        return 0
    # no option: the presets the trace's own scenario names
    names = (args.preset,) if args.preset else figures.scenario_presets(reader)
    if not names:
        plant = figures.plant_of(reader)
        known = figures.presets_of(plant) if plant else figures.all_presets()
        raise ConfigError(
            f"{args.trace}: its scenario names no preset; give --signal TOPIC:FIELD or "
            f"--preset ({', '.join(known)})"
        )
    if args.out is not None and len(names) > 1:
        raise ConfigError(f"the scenario names {len(names)} presets; -o takes one: give --preset")
    for name in names:
        out = args.out or args.trace.with_name(f"{args.trace.stem}-{name}.png")
        others = [open_trace(p) for p in args.others]
        plots.save_png(figures.draw(name, reader, others), out, dpi=args.dpi)
        print(f"wrote {out}")
    return 0


# -- export ------------------------------------------------------------------------------


def _export(args: argparse.Namespace) -> int:
    from can_bridge.trace.export import ReadProgress, export

    reader = open_trace(args.trace)
    out = args.out or args.trace.with_name(f"{args.trace.stem}_{args.format}")
    progress = None if args.no_progress else ReadProgress(f"export {args.trace.name}")
    files = export(reader, out, args.format, args.topics, progress)
    for f in files:
        print(f"wrote {f}")
    return 0


# -- compare -----------------------------------------------------------------------------


def _compare(args: argparse.Namespace) -> int:
    from can_bridge.trace.export import compare

    a, b = open_trace(args.a), open_trace(args.b)
    diffs, notes = compare(a, b, args.topics)
    if not diffs:
        raise TraceError(f"{args.a} and {args.b} share no numeric signal to compare")

    def limit(d: Any) -> float:
        return args.tolerance * d.scale if args.relative else args.tolerance

    past = [d for d in diffs if d.max_abs > limit(d)]
    if args.json:
        print(
            json.dumps(
                {
                    "a": str(args.a),
                    "b": str(args.b),
                    "tolerance": args.tolerance,
                    "relative": args.relative,
                    "signals": [d.__dict__ | {"past": d in past} for d in diffs],
                    "notes": notes,
                },
                indent=2,
                default=str,
            )
        )
    else:
        shown = diffs if args.all else past
        if shown:
            width = max(len(f"{d.topic}:{d.field}") for d in shown)
            print(f"{'signal':<{width}}  {'max |A-B|':>12}  {'RMS':>12}  samples  aligned")
            for d in shown:
                name = f"{d.topic}:{d.field}"
                row = f"{d.max_abs:12.6g}  {d.rms:12.6g}  {d.samples:7d}  {d.aligned}"
                print(f"{name:<{width}}  {row}")
        for note in notes:
            print(f"note: {note}", file=sys.stderr)
        kind = "relative " if args.relative else ""
        print(
            f"{len(past)} of {len(diffs)} signals differ by more than the {kind}tolerance "
            f"{args.tolerance:g}"
        )
    return 1 if past else 0


# -- decode ------------------------------------------------------------------------------


def _decode(args: argparse.Namespace) -> int:
    from can_bridge.trace.export import (
        FrameDecoder,
        ReadProgress,
        redecode,
        redecode_to_mcap,
        write_table,
    )

    reader = open_trace(args.trace)
    decoder = FrameDecoder(args.dbc)
    if decoder.note:
        print(f"{args.dbc}: {decoder.note}", file=sys.stderr)
    progress = None if args.no_progress else ReadProgress(f"decode {args.trace.name}")
    out: Path | None = args.out
    if out is not None and out.suffix.lower() == ".mcap":
        if out.exists() and out.resolve() == args.trace.resolve():
            raise ConfigError(f"{out}: decode needs an output other than its input")
        counts = redecode_to_mcap(reader, decoder, out, args.direction, args.node, progress)
        print(f"wrote {out}: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
        return 0
    if out is not None and out.suffix.lower() != ".csv":
        raise ConfigError(f"{out}: decode writes .mcap or .csv")
    rows = redecode(reader, decoder, args.direction, args.node, progress)
    if out is None:
        try:
            write_table(rows, decoder.signal_names(), sys.stdout)
            sys.stdout.flush()
        except BrokenPipeError:  # `| head`: the reader has gone, which is not an error
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    with open(out, "w", newline="") as f:
        n = write_table(rows, decoder.signal_names(), f)
    print(f"wrote {out}: {n} frames")
    return 0


# -- recover -----------------------------------------------------------------------------


def _recover(args: argparse.Namespace) -> int:
    from can_bridge.trace import recover

    report = recover(args.trace, args.out)
    print(report)
    print(f"wrote {args.out}")
    return 0
