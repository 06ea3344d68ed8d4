"""``python -m bench`` / ``hilcan bench``: every benchmark, one table, one JSON file.

1. FMU step cost: hilcan's wrapper vs FMPy's API vs direct ctypes, per plant.
2. Closed-loop lockstep throughput: direct calls vs one process vs two processes,
   and where one cycle's time goes (each operation alone).
3. What the MCAP trace costs (two processes, with and without).
4. Realtime mode at 300 Hz and 1 kHz: lateness, latency, deadline misses, each beside
   the machine's floor (cyclictest, when rt-tests is installed) measured in the same run,
   and our lateness p99 as a ratio to cyclictest's p99.
5. Bus load of each shipped DBC, and the frame rate of a recorded run.
6. Growth of the cycle cost with the number of frames per cycle.
7. The codec per frame, cantools against the compiled codec, every shipped message; and
   the transport floor, a bare python-can ping-pong on the loop's buses, with the
   realtime runs' command latency as a ratio to it (``bench/codec.py``).

Figures are medians over repeats with the baseline measured in the same run;
these machines are shared and noisy, so read ratios first.

Not in the default run, each alone with ``--only``: ``fuzz`` (10^6 random frames into a
running bridge and controller, every bad frame counted; ``bench/fuzz.py``), ``soak``
(10^6 lockstep cycles with recording, memory and file descriptors; ``bench/soak.py``),
``trace`` and ``trace-soak`` (what the trace costs the loop, and a recorded hour's memory;
``bench/trace.py``), ``profile`` (the lockstep loop per operation and ``hilcan run``'s wall
time by phase; ``bench/profile_ops.py``), ``sweep`` (a 64-run sweep on 1 vs 2 workers,
and each engine's per-run overhead; ``bench/sweep.py``) and ``bitrate`` (the stick
cylinder's impedance loop at 250, 125 and 50 kbit/s with the bus's own timing: delay,
response, stability margin; ``bench/bitrate.py``) and ``realtime`` (the realtime runs alone,
10 minutes per rate by default, ``--rt-duration``; as root the private namespace keeps
SCHED_FIFO available to ``--rt-priority``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from bench import codec, floor, fmu_step, loop, sections
from bench.args import add_arguments
from bench.common import write
from hilcan.scenario import load_scenario, with_overrides


def _fmt(x: object) -> str:
    if isinstance(x, float):
        return "nan" if math.isnan(x) else f"{x:.4g}"
    return str(x)


def run(quick: bool, rt_priority: int | None = None) -> dict[str, object]:
    t0 = time.monotonic()
    calls, repeats = (300, 5) if quick else (3000, 15)
    duration = 2.0 if quick else 10.0
    rt_duration = 5.0 if quick else 60.0
    say = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731
    results: dict[str, object] = {"quick": quick}
    say("1/7 FMU step cost ...")
    results["fmu_step"] = {p: fmu_step.bench_plant(p, calls, repeats) for p in fmu_step.PLANTS}
    say("2/7 closed-loop throughput and hot path ...")
    scenario = with_overrides(load_scenario("pulsed"), duration_s=duration)
    rates = {
        "a_direct_calls": loop.direct(scenario),
        "b_one_process_one_thread": loop.one_thread_rate(scenario, traced=True),
        "b_one_process_one_thread_untraced": loop.one_thread_rate(scenario, traced=False),
        "b_one_process_two_threads_virtual": loop.one_process_rate(scenario, traced=True),
    }
    ok, why = sections.cross_process_available()
    rates["c_two_processes_udp_multicast"] = loop.two_processes(duration) if ok else None
    results["loop_cycles_per_s"] = rates
    base = rates["a_direct_calls"]
    results["loop_ratios_to_direct"] = {
        k: (None if v is None else base / v) for k, v in rates.items()
    }
    results["hot_path_us"] = sections.hot_path(calls, repeats)
    say("3/7 recording overhead ...")
    results["recording"] = sections.recording_overhead(duration, 2 if quick else 5)
    say("4/7 realtime at 300 Hz and 1 kHz, each beside the machine's floor (cyclictest) ...")
    results["realtime"] = realtime_beside_floor(RT_RATES_HZ, rt_duration, rt_priority)
    say("5/7 bus load ...")
    results["bus_load"] = sections.bus_loads(2.0 if quick else 10.0)
    say("6/7 growth with frames per cycle ...")
    results["growth"] = sections.growth(calls // 3, repeats)
    say("7/7 codec per frame and transport floor ...")
    results["codec"] = codec.codec_costs(calls, repeats)
    transport = codec.transport_floor(500 if quick else 5000, ok)
    transport["loop_latency_over_floor"] = codec.latency_ratios(results["realtime"], transport)
    results["transport_floor"] = transport
    results["two_processes_over_transport"] = over_transport(rates, transport)
    results["wall_s"] = time.monotonic() - t0
    if not ok:
        results["cross_process_skipped"] = why
    return results


def over_transport(
    rates: dict[str, float | None], transport: dict[str, object]
) -> dict[str, float] | None:
    """Lockstep in two processes beside its transport's floor: a cycle waits for one round
    trip over the bus (sensor set out, command back), so the direct loop's cycle plus a bare
    python-can ping-pong's round trip (p50) is the fastest two processes could be. ``None``
    where either was not measured."""
    two, direct = rates.get("c_two_processes_udp_multicast"), rates.get("a_direct_calls")
    ping = transport.get("udp_multicast_two_processes")
    rtt = ping.get("round_trip_p50_us") if isinstance(ping, dict) else None
    if not two or not direct or not isinstance(rtt, float):
        return None
    cycle_us, direct_us = 1e6 / two, 1e6 / direct
    return {
        "cycle_us": cycle_us,
        "direct_cycle_us": direct_us,
        "transport_round_trip_p50_us": rtt,
        "floor_ratio_to_direct": (direct_us + rtt) / direct_us,
        "ratio_to_floor": cycle_us / (direct_us + rtt),
    }


#: The realtime sections' loop rates, Hz.
RT_RATES_HZ = (300.0, 1000.0)


def realtime_beside_floor(
    rates_hz: tuple[float, ...], duration_s: float, rt_priority: int | None
) -> list[dict[str, object]]:
    """A realtime run per rate, each followed by cyclictest at the same interval and for
    the same time, and the run's lateness p99 as a ratio to cyclictest's p99.

    The floor's own misses beside ours: cyclictest's wake-ups later than a cycle's slack
    (the period less the run's command latency p50: a wake-up of the loop that late
    misses the deadline) and later than the period. One such wake-up is one miss at
    least; a loop has three wake-ups a cycle (the bridge's deadline, the controller's
    sensor set, the bridge's command), so the floor's count is a lower bound of what
    the machine alone makes a loop miss."""
    out = []
    for rate in rates_hz:
        rt = sections.realtime(rate, duration_s, rt_priority)
        period_us = round(1e6 / rate)
        latency = rt.get("latency_p50")
        share = latency if isinstance(latency, float) and 0 <= latency < 1 else 0.0
        slack_us = round(period_us * (1 - share))
        rt["cyclictest"] = base_floor = floor.cyclictest(
            period_us, duration_s, late_after_us=(slack_us, period_us)
        )
        p99 = rt.get("lateness_p99")
        if "p99_us" in base_floor and isinstance(p99, float) and math.isfinite(p99):
            floor_p99_s = base_floor["p99_us"] / 1e6  # type: ignore[operator]
            rt["lateness_p99_to_cyclictest_p99"] = p99 / rate / max(floor_p99_s, 1e-6)
        late = base_floor.get("late")
        if isinstance(late, dict):
            rt["cyclictest_slack_us"] = slack_us
            rt["cyclictest_later_than_slack"] = late[str(slack_us)]
            rt["cyclictest_later_than_period"] = late[str(period_us)]
        out.append(rt)
    return out


def print_realtime(runs: list[dict]) -> None:
    print("\n== realtime (fractions of the period)")
    for rt in runs:
        base = rt.get("cyclictest", {})
        print("  " + ", ".join(f"{k} {_fmt(v)}" for k, v in rt.items() if k != "cyclictest"))
        if "p99_us" in base:
            print(
                f"    floor (cyclictest {base['command']}): p50 {base['p50_us']} µs, "
                f"p99 {base['p99_us']} µs, p99.9 {base['p999_us']} µs, max {base['max_us']} µs"
            )
            if "cyclictest_later_than_slack" in rt:
                samples = base["samples"]
                slack = rt["cyclictest_later_than_slack"]
                print(
                    f"    the floor's own misses: {slack} of {samples} wake-ups "
                    f"({100 * slack / samples:.4f} %) later than a cycle's slack "
                    f"({rt['cyclictest_slack_us']} µs: the period less our latency p50), "
                    f"{rt['cyclictest_later_than_period']} later than the period; ours: "
                    f"{rt.get('deadline_misses')} of {rt.get('cycles')} cycles"
                )
        else:
            print(f"    floor: {base.get('skipped', 'not measured')}")


def print_table(r: dict) -> None:
    print("\n== FMU step cost (µs per setReal+doStep+getReal)")
    for plant, rows in r["fmu_step"].items():
        for way, s in rows.items():
            print(
                f"  {plant:16} {way:16} median {s['median_us']:8.2f}  p99 {s['p99_us']:8.2f}  "
                f"× direct {s['ratio_to_direct']:5.2f}"
            )
    print("\n== lockstep closed loop (cycles/s; slowdown vs direct calls)")
    for k, v in r["loop_cycles_per_s"].items():
        ratio = r["loop_ratios_to_direct"][k]
        shown = "n/a" if v is None else f"{v:9.0f}"
        print(f"  {k:34} {shown:>9}  {'' if ratio is None else f'{ratio:6.2f}×'}")
    o = r.get("two_processes_over_transport")
    if o:
        print(
            f"  two processes: {o['cycle_us']:.0f} µs a cycle; the direct cycle "
            f"({o['direct_cycle_us']:.0f} µs) + the transport's round trip (p50 "
            f"{o['transport_round_trip_p50_us']:.0f} µs) is {o['floor_ratio_to_direct']:.2f}× "
            f"the direct loop, the fastest two processes can be here; the loop is "
            f"{o['ratio_to_floor']:.2f}× that"
        )
    print("\n== where a cycle's time goes (µs per operation, median)")
    for k, v in r["hot_path_us"].items():
        print(f"  {k:40} {v['median_us']:8.2f}")
    sections.print_recording(r["recording"])
    print_realtime(r["realtime"])
    print("\n== bus load (worst-case stuffing)")
    for name, loads in r["bus_load"]["load"].items():
        print(f"  {name:16} " + "  ".join(f"{b} {v:6.1%}" for b, v in loads.items()))
    for name, m in r["bus_load"]["recorded_run_frame_rates"].items():
        print(
            f"  {name:18} promised {m['promised_per_s']:7.1f}/s  recorded "
            f"{m['measured_per_s']:7.1f}/s"
        )
    g = r["growth"]
    print("\n== growth (µs per cycle by sensor frames per cycle)")
    print("  " + "  ".join(f"{n}: {v:.1f}" for n, v in g["median_us_per_cycle"].items()))
    print(
        f"  {g['us_per_frame']:.1f} µs per frame + {g['us_fixed_per_cycle']:.1f} µs fixed; "
        f"linear: {g['linear']} (R² {g['r_squared']:.4f}, max residual "
        f"{g['max_relative_residual']:.1%})"
    )
    codec.print_report(r["codec"], r["transport_floor"])
    print(f"\nwall time {r['wall_s']:.0f} s")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(parser)
    return run_args(parser.parse_args(argv))


def run_only(args: argparse.Namespace) -> int:
    """One of :data:`ONLY`: its report, ``<name>.json``; non-zero when it failed."""
    say = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    size = 10_000 if args.quick else 1_000_000
    if args.only == "profile":
        from bench import profile_ops

        r = profile_ops.run_all(args.quick)
        profile_ops.print_report(r)
        ok = "error" not in r["hilcan_run"]
    elif args.only in ("trace", "trace-soak"):
        from bench import trace

        if args.only == "trace":
            r = trace.run_trace(args.quick)
            trace.print_trace(r)
            ok = True
        else:
            r = trace.hour_soak(args.cycles or trace.HOUR_CYCLES, say=say)
            trace.print_soak(r)
            ok = r["flat"]
    elif args.only == "fuzz":
        from bench import fuzz

        r = fuzz.run_fuzz(args.frames or size, say=say)
        fuzz.print_report(r)
        ok = r["counting_holds"]
    elif args.only == "bitrate":
        from bench import bitrate

        r, _, png = bitrate.run_bench(args.out, say=say)
        bitrate.print_report(r)
        print(f"wrote {png}")
        r = {k: v for k, v in r.items() if not k.startswith("_")}
        ok = True
    elif args.only == "realtime":
        duration = args.rt_duration or (30.0 if args.quick else 600.0)
        say(f"realtime: {len(RT_RATES_HZ)} rates of {duration:g} s, each beside cyclictest ...")
        runs = realtime_beside_floor(RT_RATES_HZ, duration, args.rt_priority)
        print_realtime(runs)
        r = {"duration_s": duration, "rt_priority": args.rt_priority, "runs": runs}
        ok = all("error" not in rt for rt in runs)
    elif args.only == "sweep":
        from bench import sweep

        r = sweep.run_bench(
            12 if args.quick else 64,
            6 if args.quick else 16,
            say=say,
            reuse_pairs=6 if args.quick else 16,
        )
        sweep.print_report(r)
        ok = r["speedup"]["1_worker"]["failed"] == 0 and r["speedup"]["2_workers"]["failed"] == 0
    else:
        from bench import soak

        r = soak.run_soak(args.cycles or size, say=say)
        soak.print_report(r)
        ok = not r["errors"]
    path = write(args.only, r, args.out)
    json.loads(path.read_text())
    print(f"wrote {path}")
    return 0 if ok else 1


def run_args(args: argparse.Namespace) -> int:
    if getattr(args, "only", None):
        return run_only(args)
    results = run(args.quick, args.rt_priority)
    print_table(results)
    path = write("bench", results, args.out)
    json.loads(path.read_text())  # what we wrote is valid JSON
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
