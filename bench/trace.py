"""What the trace costs the loop, and whether its memory stays flat over a recorded hour.

``hilcan bench --only trace`` (or ``python -m bench.trace``) measures, in one run:

1. **Per-record cost on the loop**: µs per :meth:`TraceWriter.frame` and per 16-field
   :meth:`TraceWriter.record` call, for (a) the writer as the nodes use it (the call appends
   to the compiled loop-side buffer; the writer thread, running at the same time, hands the
   blocks on), and the same writer with every call on the Python path (``compiled=False``),
   (b) the same writer without its thread (``flush_interval_s=0``: the call encodes and
   writes itself, i.e. the whole CPU cost of a record) and (c) the synchronous writer this
   work replaced, loaded from commit :data:`BASELINE_COMMIT` with ``git show`` (skipped when
   the checkout has no git history).
2. **Lockstep slowdown**: cycles per second of bridge + controller in one process over the
   ``virtual`` bus (``bench/loop.py``'s (b)), untraced, traced (writer process), traced with
   the writer on a thread, and traced with every call on the Python path (``compiled=False``:
   the baseline of the compiled loop-side buffer), alternated ``repeats``
   times (the order rotated each time); the median of each, the best run of each, and the
   CPU time of this process per cycle (the writer process's is not in it: on a machine with
   a free core it runs there), which other load disturbs less.

``hilcan bench --only trace-soak [--cycles N]`` records the equivalent of one hour at 300 Hz
(1.08 M cycles; as fast as the writer goes, not in real time) with two records per cycle (a
sensor frame and an 8-field ground-truth record: fewer than a bridge cycle makes, to keep the
run near a minute here; the writer's memory depends on its chunks, not on what they hold) on
a ``"receive"`` clock, closing a chunk every ~15 cycles (50 ms of plant time, so about as many
chunks as a real hour), and samples this process's resident memory at the start
(after the first 1 % of cycles), the middle and the end. Growth is ``end / start - 1``.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
import types
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from bench.common import per_call_us, write
from bench.soak import rss_kb
from can_bridge.trace import TraceWriter

#: The last commit whose writer encoded and wrote on the caller's thread (the "before").
BASELINE_COMMIT = "85882ded6ba4353e1c9e4974d87370aac718ad24"
#: An hour at 300 Hz.
HOUR_CYCLES = 1_080_000
#: Chunk size of the soak, bytes: the writer closes a chunk every 50 ms, 15 cycles at 300 Hz;
#: the soak, faster than real time, closes one per ~15 cycles' worth of records (about 400 B
#: a cycle), so it writes about as many chunks (72,000) and chunk indexes as a real hour.
SOAK_CHUNK_BYTES = 6000
#: Growth of the resident set over the soak that still counts as flat.
FLAT_GROWTH = 0.05

_FRAME_ID, _FRAME_DATA = 0x18FF0102, bytes(range(8))


def baseline_writer() -> type | None:
    """The ``TraceWriter`` class of :data:`BASELINE_COMMIT`, or None without git history."""
    repo = Path(__file__).resolve().parents[1]
    try:
        source = subprocess.run(
            ["git", "-C", str(repo), "show", f"{BASELINE_COMMIT}:can_bridge/trace/writer.py"],
            capture_output=True,
            text=True,
            check=True,
            timeout=30,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    name = "can_bridge.trace._baseline_writer"
    module = types.ModuleType(name)
    module.__package__ = "can_bridge.trace"  # its relative imports: today's _schema, _mcapfile
    sys.modules[name] = module
    exec(compile(source, f"{BASELINE_COMMIT[:7]}:writer.py", "exec"), module.__dict__)
    return module.TraceWriter  # type: ignore[no-any-return]


def _costs(make: Callable[[Path], Any], calls: int, repeats: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        writer = make(Path(tmp) / "t.mcap")
        t = [0]

        def frame() -> None:
            t[0] += 1000
            writer.frame(t[0], _FRAME_ID, _FRAME_DATA, "tx", "bench")

        truth = {f"x{k}": 0.1 * k + 1e-7 for k in range(16)}

        def record() -> None:
            t[0] += 1000
            writer.record(t[0], "/plant/truth", truth)

        out = {
            "frame": per_call_us(frame, calls, repeats),
            "16-field record": per_call_us(record, calls, repeats),
        }
        if hasattr(writer, "frames"):  # a set of frames in one call (not in the baseline)
            frame_set = [(_FRAME_ID + k, _FRAME_DATA) for k in range(_SET_FRAMES)]

            def one_call() -> None:
                t[0] += 1000
                writer.frames(t[0], frame_set, "tx", "bench")

            def call_each() -> None:
                t[0] += 1000
                for arb_id, data in frame_set:
                    writer.frame(t[0], arb_id, data, "tx", "bench")

            out[f"{_SET_FRAMES} frames, frames()"] = per_call_us(one_call, calls, repeats)
            out[f"{_SET_FRAMES} frames, frame() each"] = per_call_us(call_each, calls, repeats)
        t0 = time.perf_counter()
        writer.close()
        out["close_s"] = time.perf_counter() - t0
    return out


#: A frame set as the payload manipulator's bridge sends one on classic CAN.
_SET_FRAMES = 12
#: Records one round of :func:`_costs`' calls appends: a frame, a record, two frame sets.
_RECORDS_PER_CALL = 2 + 2 * _SET_FRAMES


def loop_cost(calls: int, repeats: int) -> dict[str, Any]:
    """µs per trace call on the caller's thread: threaded writer, synchronous, baseline."""
    room = _RECORDS_PER_CALL * calls * repeats + 16
    out: dict[str, Any] = {
        # the buffer holds every call, so the figure is the hand-over itself (with the writer
        # thread running beside it), never a drop or a wait
        "writer process (as the nodes use it)": _costs(
            lambda p: TraceWriter(p, writer="process", buffer_records=room),
            calls,
            repeats,
        ),
        "writer thread": _costs(lambda p: TraceWriter(p, buffer_records=room), calls, repeats),
        # the same writer with every call on the Python path (no compiled loop-side buffer)
        "writer process, Python path": _costs(
            lambda p: TraceWriter(p, writer="process", buffer_records=room, compiled=False),
            calls,
            repeats,
        ),
        "no thread (call encodes + writes)": _costs(
            lambda p: TraceWriter(p, flush_interval_s=0), calls, repeats
        ),
    }
    old = baseline_writer()
    if old is None:
        out["baseline"] = {"skipped": "no git history to load the baseline writer from"}
    else:
        out[f"baseline {BASELINE_COMMIT[:7]} (synchronous)"] = _costs(old, calls, repeats)
    return out


@contextmanager
def _runners_use(**options: Any) -> Iterator[None]:
    """Make the nodes open their traces with today's writer and ``options`` (e.g. a writer
    thread instead of a process, or every call on the Python path)."""
    import can_bridge.skeleton  # where every node opens its trace

    class Adapter:
        @classmethod
        def for_mode(cls, path: Path, mode: str, **kwargs: Any) -> Any:
            return TraceWriter.for_mode(path, mode, **{**kwargs, **options})

    saved = can_bridge.skeleton.TraceWriter
    can_bridge.skeleton.TraceWriter = Adapter  # type: ignore[misc,assignment]
    try:
        yield
    finally:
        can_bridge.skeleton.TraceWriter = saved  # type: ignore[misc]


#: The lockstep run's writers beside the untraced loop: as the nodes use it, on a thread,
#: and with every call on the Python path (no compiled loop-side buffer: the baseline).
_LOCKSTEP_KINDS: dict[str, dict[str, Any]] = {
    "traced": {},
    "traced_thread": {"writer": "thread"},
    "traced_python": {"compiled": False},
}


def lockstep_slowdown(duration_s: float, repeats: int) -> dict[str, Any]:
    """Two-thread lockstep cycles/s (the nodes' threads over the ``virtual`` bus, as
    :func:`bench.loop.one_process_rate`): untraced, traced, traced on a writer thread, traced
    on the Python path only; alternated ``repeats`` times, the order rotated each time."""
    from bench.loop import one_process_rate
    from hilcan.scenario import load_scenario, with_overrides

    scenario = with_overrides(load_scenario("pulsed"), duration_s=duration_s)
    kinds = ["untraced", *_LOCKSTEP_KINDS]
    rates: dict[str, list[float]] = {k: [] for k in kinds}
    cpu: dict[str, list[float]] = {k: [] for k in kinds}
    for i in range(repeats):
        for kind in kinds[i % len(kinds) :] + kinds[: i % len(kinds)]:  # rotate: no position bias
            c0 = time.process_time()
            if kind == "untraced":
                rates[kind].append(one_process_rate(scenario, traced=False))
            else:
                with _runners_use(**_LOCKSTEP_KINDS[kind]):
                    rates[kind].append(one_process_rate(scenario, traced=True))
            cpu[kind].append(1e6 * (time.process_time() - c0) / scenario.n_ticks)
    median = {k: statistics.median(v) for k, v in rates.items()}
    best = {k: max(v) for k, v in rates.items()}
    cpu_median = {k: statistics.median(v) for k, v in cpu.items()}
    out: dict[str, Any] = {
        "cycles": scenario.n_ticks,
        "repeats": repeats,
        "cycles_per_s": median,
        "samples": rates,
        # the best run of each: the least disturbed by other load on a shared machine
        "best_cycles_per_s": best,
        # CPU time of this process (both nodes' threads, the trace's thread; not the writer
        # process) per cycle: what the trace costs the loop's process whatever else runs
        "process_cpu_us_per_cycle": cpu_median,
    }
    for kind in _LOCKSTEP_KINDS:
        suffix = kind.removeprefix("traced")
        out[f"slowdown_traced{suffix}"] = median["untraced"] / median[kind] - 1.0
        out[f"slowdown_traced{suffix}_best"] = best["untraced"] / best[kind] - 1.0
        out[f"cpu_slowdown_traced{suffix}"] = cpu_median[kind] / cpu_median["untraced"] - 1.0
    out["trace_cost_us_per_cycle_best"] = 1e6 / best["traced"] - 1e6 / best["untraced"]
    return out


def hour_soak(cycles: int = HOUR_CYCLES, say: Callable[[str], None] = lambda s: None) -> dict:
    """Record ``cycles`` bridge cycles as fast as the writer goes; RSS start/middle/end."""
    dt_ns = 1_000_000_000 // 300
    truth_fields = [f"q{k}" for k in range(8)]
    samples: dict[str, int] = {}
    backlogs: dict[str, int] = {}
    marks = {max(1, cycles // 100): "start", cycles // 2: "middle"}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "hour.mcap"
        samples["before_writer"] = rss_kb()
        t0 = time.perf_counter()
        with TraceWriter(
            path, clock="receive", overflow="block", chunk_size=SOAK_CHUNK_BYTES
        ) as trace:
            for k in range(cycles):
                t = k * dt_ns
                data = (k & 0xFFFF).to_bytes(2, "little") + _FRAME_DATA[:6]
                trace.frame(t, 0x18FF0102, data, "tx", "bridge")
                trace.record(t, "/plant/truth", dict.fromkeys(truth_fields, 1e-3 * (k % 1000)))
                mark = marks.get(k + 1)
                if mark is not None:
                    samples[mark] = rss_kb()
                    backlogs[mark] = trace.backlog
                    say(f"trace-soak: {k + 1} cycles, RSS {samples[mark] / 1024:.1f} MB")
            samples["end"] = rss_kb()
            backlog = trace.backlog
            dropped = trace.dropped_total
        wall_s = time.perf_counter() - t0
        size = path.stat().st_size
        from bench.soak import chunk_count

        chunks = chunk_count(path)
    growth = samples["end"] / samples["start"] - 1.0
    per_chunk = mcap_writer_bytes_per_chunk()
    return {
        "cycles": cycles,
        "records_per_cycle": 2,
        "equivalent_hours_at_300_hz": cycles / 300 / 3600,
        "wall_s": wall_s,
        "records_per_s": 2 * cycles / wall_s,
        "rss_kb": samples,
        "rss_growth": growth,
        "flat": growth <= FLAT_GROWTH,
        "flat_limit": FLAT_GROWTH,
        "backlog_records": {**backlogs, "end": backlog},
        "dropped": dropped,
        "file_mb": size / 1e6,
        "chunks": chunks,
        "mcap_writer_bytes_per_chunk": per_chunk,
        "mcap_writer_growth_mb_for_these_chunks": per_chunk * chunks / 1e6,
    }


def mcap_writer_bytes_per_chunk(chunks: int = 5000) -> float:
    """Memory mcap's own ``Writer`` keeps per chunk until ``finish()`` (tracemalloc), bytes:
    the growth this writer removed, measured beside it."""
    import io
    import tracemalloc

    from mcap.writer import CompressionType, Writer

    writer = Writer(io.BytesIO(), compression=CompressionType.NONE)
    writer.start()
    schema = writer.register_schema("s", "jsonschema", b"{}")
    channels = [writer.register_channel(f"/t{k}", "json", schema) for k in range(5)]
    out = io.BytesIO()
    tracemalloc.start()
    base, _ = tracemalloc.get_traced_memory()
    for k in range(chunks):
        for channel in channels:
            writer.add_message(channel, log_time=k, data=b"{}", publish_time=k)
        writer.flush()
        out.seek(0)  # the output's own growth is not the writer's
        out.truncate()
    grown, _ = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return (grown - base) / chunks


def run_trace(quick: bool) -> dict[str, Any]:
    """Sections 1 and 2 (``--only trace``)."""
    calls, repeats = (2000, 5) if quick else (10_000, 9)
    return {
        "loop_cost_us": loop_cost(calls, repeats),
        "lockstep": lockstep_slowdown(2.0 if quick else 6.0, 3 if quick else 5),
    }


def print_trace(r: dict[str, Any]) -> None:
    """The figures of :func:`run_trace` as a table."""
    print("trace cost on the loop (µs per call, median)")
    for name, costs in r["loop_cost_us"].items():
        if "skipped" in costs:
            print(f"  {name}: skipped ({costs['skipped']})")
            continue
        f, rec = costs["frame"]["median_us"], costs["16-field record"]["median_us"]
        line = f"  {name:<42} frame {f:7.2f}   16-field record {rec:7.2f}"
        one, each = (costs.get(f"{_SET_FRAMES} frames, {w}") for w in ("frames()", "frame() each"))
        if one is not None and each is not None:
            line += (
                f"   {_SET_FRAMES} frames: frames() {one['median_us']:6.2f}, "
                f"frame() each {each['median_us']:6.2f}"
            )
        print(line)
    ls = r["lockstep"]
    rates = ls["cycles_per_s"]
    print(f"lockstep, one process, two threads, {ls['cycles']} cycles, median of {ls['repeats']}:")
    for name, rate in rates.items():
        print(f"  {name:<16} {rate:8.0f} cycles/s")
    labels = {"": "trace", "_thread": "the writer on a thread", "_python": "the Python path only"}
    for suffix, label in labels.items():
        print(
            f"  slowdown with {label}: {100 * ls[f'slowdown_traced{suffix}']:.1f} % of medians, "
            f"{100 * ls[f'slowdown_traced{suffix}_best']:.1f} % of best runs, CPU of the "
            f"loop's process +{100 * ls[f'cpu_slowdown_traced{suffix}']:.1f} %"
        )
    print(f"  the trace's cost (best runs): {ls['trace_cost_us_per_cycle_best']:.0f} µs a cycle")
    cpu = ls["process_cpu_us_per_cycle"]
    print(
        "  CPU of the loop's process per cycle: "
        + ", ".join(f"{k} {v:.0f} µs" for k, v in cpu.items())
    )


def print_soak(r: dict[str, Any]) -> None:
    """The figures of :func:`hour_soak`."""
    rss = r["rss_kb"]
    print(
        f"trace soak: {r['cycles']} cycles x {r['records_per_cycle']} records "
        f"({r['equivalent_hours_at_300_hz']:.2f} h at 300 Hz) in {r['wall_s']:.1f} s "
        f"({r['records_per_s']:.0f} records/s), {r['chunks']} chunks, {r['file_mb']:.0f} MB"
    )
    print(
        f"  RSS start {rss['start'] / 1024:.1f} MB, middle {rss['middle'] / 1024:.1f} MB, "
        f"end {rss['end'] / 1024:.1f} MB: growth {100 * r['rss_growth']:+.2f} % "
        f"({'flat' if r['flat'] else 'NOT flat'}, limit {100 * r['flat_limit']:.0f} %)"
    )
    print(
        f"  mcap's own Writer keeps {r['mcap_writer_bytes_per_chunk']:.0f} B per chunk: "
        f"+{r['mcap_writer_growth_mb_for_these_chunks']:.0f} MB for these chunks"
    )


def main(argv: list[str] | None = None) -> int:
    """``python -m bench.trace [--soak] [--cycles N] [--quick]``."""
    parser = argparse.ArgumentParser(prog="python -m bench.trace", description=__doc__)
    parser.add_argument("--soak", action="store_true", help="the recorded-hour memory soak")
    parser.add_argument("--cycles", type=int, default=HOUR_CYCLES)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    say = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    if args.soak:
        r = hour_soak(args.cycles, say)
        print_soak(r)
        print(f"wrote {write('trace-soak', r, args.out)}")
        return 0 if r["flat"] else 1
    r = run_trace(args.quick)
    print_trace(r)
    print(f"wrote {write('trace', r, args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
