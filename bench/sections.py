"""The benchmark sections of ``hilcan bench`` beyond FMU step cost and loop
throughput (``bench/fmu_step.py``, ``bench/loop.py``): where a cycle's time goes,
what recording costs, realtime timing, bus load, and growth with frames/cycle.
Every figure comes with the baseline it is compared to, measured in the same run.
"""

from __future__ import annotations

import json
import math
import shutil
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
from cantools.database.conversion import LinearConversion

from bench.common import netns_prefix, per_call_us
from can_bridge.bus import BusConfig
from can_bridge.protocol import available_protocols, bus_load, load_protocol
from can_bridge.protocol.frames import to_can_message
from can_bridge.trace import TraceReader, TraceWriter
from controller.plants.stick_cylinder import make_law
from hilcan import launcher
from hilcan.scenario import load_scenario, with_overrides
from plant_fmu import fmu_path
from plant_fmu.runtime import PlantInstance


def cross_process_available() -> tuple[bool, str]:
    """udp_multicast may run only inside a private network namespace (DESIGN)."""
    if shutil.which("unshare") is None:
        return False, "no unshare (util-linux) for a private network namespace"
    return True, ""


def _run_in_netns(out: Path, overrides: str, run_kwargs: str, timeout_s: float) -> dict:
    """One ``launcher.run`` of the pulsed scenario (``with_overrides(..., overrides)``)
    over udp_multicast in a private network namespace; a child process, since the
    namespace belongs to the process. Returns the bridge's statistics, or ``{"error"}``."""
    code = (
        "import json; from pathlib import Path;"
        "from can_bridge.bus import BusConfig;"
        "from hilcan.scenario import load_scenario, with_overrides;"
        "from hilcan import launcher;"
        f"sc = with_overrides(load_scenario('pulsed'), {overrides});"
        "r = launcher.run(sc, BusConfig(interface='udp_multicast'), "
        f"Path({str(out)!r}), show_progress=False, say=lambda *a: None, {run_kwargs});"
        "print(json.dumps(r.bridge))"
    )
    proc = subprocess.run(
        [*netns_prefix(), sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    if proc.returncode != 0:
        return {"error": proc.stderr[-2000:]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ---- 2. where the time of a cycle goes ----------------------------------------------


def hot_path(calls: int, repeats: int) -> dict[str, dict[str, float]]:
    """µs per operation of one cycle, each in isolation; the codec's operations both
    through cantools (the reference) and through the compiled codec the nodes use."""
    import e2e.p01

    proto = load_protocol("stick_cylinder", compiled=False)  # cantools, the reference
    fast = load_protocol("stick_cylinder")  # the compiled codec, as the nodes use it
    sensors = proto.sender("StickSensors")
    command = proto.sender("ValveCommand")
    rx = proto.receiver("StickSensors", max_delta_counter_init=14)
    fast_sensors = fast.sender("StickSensors")
    fast_command = fast.sender("ValveCommand")
    fast_rx = fast.receiver("StickSensors", max_delta_counter_init=14)
    values = {"SensorStatus": 3, "Cycle": 1, "Extension": 0.3, "LoadPinForce": 1500.0}
    arb, data = sensors.encode(values)
    frames = [sensors.encode(values) for _ in range(15)]
    idx = [0]

    def decode_check() -> None:
        a, d = frames[idx[0] % 15]
        idx[0] += 1
        rx.check(a, d)

    def fast_decode_check() -> None:
        a, d = frames[idx[0] % 15]
        idx[0] += 1
        fast_rx.check(a, d)

    buf = bytearray(data)
    spec = proto.message("StickSensors")
    law = make_law(load_scenario("pulsed"))
    bus_a = can.Bus(interface="virtual", channel="hot-path")
    bus_b = can.Bus(interface="virtual", channel="hot-path")
    msg = to_can_message(arb, data)
    fmu = PlantInstance(fmu_path("stick_cylinder"), 1 / 300, ["u_V"], ["extension_m"])
    out = {}
    try:
        out["encode (cantools strict + E2E protect)"] = per_call_us(
            lambda: sensors.encode(values), calls, repeats
        )
        out["cantools encode alone"] = per_call_us(
            lambda: spec.db_message.encode({**values, "CRC": 0, "Counter": 0}, strict=True),
            calls,
            repeats,
        )
        out["E2E P01 protect alone"] = per_call_us(
            lambda: e2e.p01.e2e_p01_protect(buf, spec.data_id, length=spec.dlc), calls, repeats
        )
        out["decode + E2E check + ranges"] = per_call_us(decode_check, calls, repeats)
        out["encode, compiled codec (+ E2E protect)"] = per_call_us(
            lambda: fast_sensors.encode(values), calls, repeats
        )
        out["decode + E2E check + ranges, compiled codec"] = per_call_us(
            fast_decode_check, calls, repeats
        )
        out["can.Message construction"] = per_call_us(
            lambda: to_can_message(arb, data), calls, repeats
        )

        def send_recv() -> None:
            bus_a.send(msg)
            bus_b.recv(0.0)

        out["virtual bus send + recv"] = per_call_us(send_recv, calls, repeats)
        out["control law update"] = per_call_us(
            lambda: law.update(0.47, 0.46, 1500.0), calls, repeats
        )
        out["command encode"] = per_call_us(
            lambda: command.encode({"Mode": "ACTIVE", "CycleEcho": 1, "SpoolCommand": 1.0}),
            calls,
            repeats,
        )
        out["command encode, compiled codec"] = per_call_us(
            lambda: fast_command.encode({"Mode": "ACTIVE", "CycleEcho": 1, "SpoolCommand": 1.0}),
            calls,
            repeats,
        )

        def fmu_step() -> None:
            fmu.set_inputs([0.5])
            fmu.step()
            fmu.outputs()

        out["FMU setReal + doStep + getReal"] = per_call_us(fmu_step, calls, repeats)
        # The loop's side of the trace: the call hands a tuple to the writer thread's buffer
        # (sized here to hold every call, so the figure is the hand-over, never a wait);
        # `hilcan bench --only trace` sets it beside the synchronous writer it replaced.
        with (
            tempfile.TemporaryDirectory() as tmp,
            TraceWriter(Path(tmp) / "t.mcap", buffer_records=2 * calls * repeats + 16) as w,
        ):
            t = [0]

            def trace_frame() -> None:
                t[0] += 1
                w.frame(t[0], arb, data, "tx", "bench")

            out["trace one frame"] = per_call_us(trace_frame, calls, repeats)
            truth = {f"x{k}": float(k) for k in range(16)}

            def trace_truth() -> None:
                t[0] += 1
                w.record(t[0], "/plant/truth", truth)

            out["trace one 16-field record"] = per_call_us(trace_truth, calls, repeats)
    finally:
        fmu.close()
        bus_a.shutdown()
        bus_b.shutdown()
    return out


# ---- 3. what recording costs ---------------------------------------------------------


def recording_overhead(duration_s: float, rounds: int = 3) -> dict[str, object]:
    """What the MCAP trace costs the lockstep loop: in one thread (as the default ``hilcan
    run``) and in two processes over udp_multicast (where a private network namespace can be
    made), each with and without the trace, alternated ``rounds`` times with the order
    swapped each round (a shared machine's speed drifts; one pair of runs here differed by
    up to 1.6× from the next). Per setting: every sample, the median and the best (the run
    least disturbed), and the slowdown of the medians and of the bests."""
    from bench.loop import one_thread_rate

    scenario = with_overrides(load_scenario("pulsed"), duration_s=duration_s)
    ok, why = cross_process_available()

    def two_processes(traced: bool) -> float:
        with tempfile.TemporaryDirectory() as tmp:
            stats = _run_in_netns(
                Path(tmp) / "r.mcap", f"duration_s={duration_s!r}", f"record={traced}", 600
            )
        if "error" in stats:
            raise RuntimeError(stats["error"])
        return float(stats["cycles_per_s"])

    settings: dict[str, Callable[[bool], float]] = {
        "one_thread": lambda traced: one_thread_rate(scenario, traced),
    }
    if ok:
        settings["two_processes_udp_multicast"] = two_processes
    out: dict[str, object] = {"rounds": rounds, "duration_s": duration_s}
    for name, rate in settings.items():
        samples: dict[str, list[float]] = {"traced": [], "untraced": []}
        try:
            for i in range(rounds):
                for traced in (True, False) if i % 2 == 0 else (False, True):
                    samples["traced" if traced else "untraced"].append(rate(traced))
        except RuntimeError as exc:
            out[name] = {"error": str(exc)[-2000:]}
            continue
        median = {k: statistics.median(v) for k, v in samples.items()}
        best = {k: max(v) for k, v in samples.items()}
        out[name] = {
            "cycles_per_s": samples,
            "median_cycles_per_s": median,
            "best_cycles_per_s": best,
            "trace_slowdown_median": median["untraced"] / median["traced"],
            "trace_slowdown_best": best["untraced"] / best["traced"],
        }
    if not ok:
        out["two_processes_udp_multicast"] = {"skipped": why}
    return out


def print_recording(r: dict[str, Any]) -> None:
    """The lines of :func:`recording_overhead`'s result."""
    print(f"\n== MCAP recording (lockstep; {r['rounds']} alternated rounds of each)")
    for name in ("one_thread", "two_processes_udp_multicast"):
        x = r.get(name, {})
        if "trace_slowdown_median" not in x:
            print(f"  {name:28} {x.get('skipped') or x.get('error', 'n/a')}")
            continue
        m = x["median_cycles_per_s"]
        print(
            f"  {name:28} untraced {m['untraced']:7.0f}  traced {m['traced']:7.0f} cycles/s "
            f"(median): the trace slows the loop by {x['trace_slowdown_median'] - 1:+.1%} "
            f"(best runs: {x['trace_slowdown_best'] - 1:+.1%})"
        )


# ---- 4. realtime mode ------------------------------------------------------------------


def realtime(rate_hz: float, duration_s: float, rt_priority: int | None) -> dict[str, object]:
    """Lateness of sensor broadcasts and command latency, as fractions of the period."""
    ok, _ = cross_process_available()
    period = 1.0 / rate_hz
    scenario = with_overrides(
        load_scenario("pulsed"), mode="realtime", duration_s=duration_s, rate_hz=rate_hz
    )
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "rt.mcap"
        if ok:
            overrides = f"mode='realtime', duration_s={duration_s!r}, rate_hz={rate_hz!r}"
            stats = _run_in_netns(out, overrides, f"rt_priority={rt_priority!r}", 900)
            if "error" in stats:
                return stats
            where = "two processes, udp_multicast"
        else:
            r = launcher.run(
                scenario,
                BusConfig(interface="virtual"),
                out,
                show_progress=False,
                say=lambda *a: None,
                rt_priority=rt_priority,
            )
            stats = r.bridge
            where = "one process, virtual bus"

    def frac(key: str) -> float:
        v = stats.get(key)
        return v / period if isinstance(v, float) and math.isfinite(v) else math.nan

    return {
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "where": where,
        "cycles": stats["cycles"],
        "deadline_misses": stats["commands_late"] + stats.get("cycles_skipped", 0),
        "safe_state_entries": stats["safe_state_entries"],
        "sched_fifo": stats["sched_fifo"],
        "lateness_p50": frac("lateness_p50_s"),
        "lateness_p99": frac("lateness_p99_s"),
        "lateness_max": frac("lateness_max_s"),
        "latency_p50": frac("latency_p50_s"),
        "latency_p99": frac("latency_p99_s"),
        "latency_max": frac("latency_max_s"),
    }


# ---- 5. bus load -------------------------------------------------------------------------


def bus_loads(duration_s: float) -> dict[str, object]:
    """Each shipped DBC at 250k/500k/1M (worst-case stuffing), and the frame rate a
    realtime run really put on the bus against what the DBC promises."""
    table: dict[str, object] = {}
    for name in available_protocols():
        proto = load_protocol(name)
        table[name] = {
            f"{b // 1000}k": bus_load(proto, b).load for b in (250_000, 500_000, 1_000_000)
        }
    proto = load_protocol("stick_cylinder")
    scenario = with_overrides(load_scenario("pulsed"), mode="realtime", duration_s=duration_s)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "rate.mcap"
        launcher.run(
            scenario, BusConfig(interface="virtual"), out, show_progress=False, say=lambda *a: None
        )
        counts: dict[int, int] = {}
        for _, _, d in TraceReader(out).messages(["/can/frames"]):
            if d["direction"] == "tx":
                counts[d["id"]] = counts.get(d["id"], 0) + 1
    measured = {}
    for spec in proto.messages:
        promised = 1e6 / spec.cycle_time_us
        seen = counts.get(spec.arbitration_id, 0) / duration_s
        measured[spec.name] = {"promised_per_s": promised, "measured_per_s": seen}
    return {"load": table, "recorded_run_frame_rates": measured}


# ---- 6. growth with the number of frames per cycle ------------------------------------


def _growth_protocol(n: int) -> cantools.database.Database:
    messages = []
    for k in range(n):
        signals = [
            cantools.database.can.Signal(
                "value",
                start=0,
                length=32,
                is_signed=True,
                conversion=LinearConversion(scale=1e-6, offset=0.0, is_float=False),
                minimum=-2000,
                maximum=2000,
            )
        ]
        messages.append(
            cantools.database.can.Message(
                frame_id=0x0CFF4000 | (k << 8) | 0x21,
                name=f"S{k}",
                length=8,
                signals=signals,
                is_extended_frame=True,
            )
        )
    return cantools.database.Database(messages)


def growth(cycles: int, repeats: int) -> dict[str, object]:
    """Cycle cost (encode N frames, send, receive and decode them, answer one
    command) with N = 1, 2, 4, 8, 16 sensor messages, over the virtual bus in one
    thread; the slope of a line fit is the cost of one frame."""
    rows = {}
    for n in (1, 2, 4, 8, 16):
        db = _growth_protocol(n)
        msgs = list(db.messages)
        a = can.Bus(interface="virtual", channel=f"growth-{n}")
        b = can.Bus(interface="virtual", channel=f"growth-{n}")
        cmd = to_can_message(0x0CFF2027, bytes(5))

        def cycle() -> None:
            for m in msgs:  # noqa: B023 - bound for this n
                a.send(to_can_message(m.frame_id, m.encode({"value": 0.25}, strict=True)))  # noqa: B023
            for _ in msgs:  # noqa: B023
                r = b.recv(0.0)  # noqa: B023
                db.decode_message(r.arbitration_id, r.data)  # noqa: B023
            b.send(cmd)  # noqa: B023
            a.recv(0.0)  # noqa: B023

        rows[n] = per_call_us(cycle, cycles, repeats)["median_us"]
        a.shutdown()
        b.shutdown()
    ns = np.array(list(rows))
    us = np.array([rows[n] for n in ns])
    slope, intercept = np.polyfit(ns, us, 1)
    resid = us - (slope * ns + intercept)
    r2 = 1.0 - float(np.sum(resid**2) / np.sum((us - us.mean()) ** 2))
    return {
        "median_us_per_cycle": {str(k): v for k, v in rows.items()},
        "us_per_frame": float(slope),
        "us_fixed_per_cycle": float(intercept),
        "max_relative_residual": float(np.max(np.abs(resid) / us)),
        "r_squared": r2,
        "linear": r2 > 0.98,  # a straight line explains the growth
    }
