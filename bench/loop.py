"""Closed-loop throughput in lockstep, excavator stick cylinder, in one run:

(a) the direct function-call loop (FMU + law, no CAN, no processes): the baseline;
(b) bridge and controller in one process, as ``hilcan run`` runs them: in one thread over the
    in-process lockstep bus (:mod:`can_bridge.inproc`), and, for comparison, in two threads
    over python-can's ``virtual`` bus (as before the in-process bus, and as a run with faults);
(c) bridge and controller as two processes over ``udp_multicast`` inside a private
    network namespace (the cross-process bus these machines have; see DESIGN).

Each with the MCAP trace (as ``hilcan run`` records it); (b) also without. Each rate is
the loop's own, as (a)'s is: cycles over the wall time of the bridge's loop (for (c) the
bridge's summary ``wall_s``); (b) traced also end to end, set-up and teardown included.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import can

from bench.common import netns_prefix, write
from can_bridge.runner import run_bridge
from controller.plants.stick_cylinder import make_law
from controller.runner import run_controller
from hilcan.scenario import load_scenario, with_overrides
from plant_fmu import fmu_path
from plant_fmu.runtime import PlantInstance


def direct(scenario) -> float:
    law, traj = make_law(scenario), scenario.make_trajectory()
    with PlantInstance(
        fmu_path("stick_cylinder"),
        scenario.dt_s,
        ["u_V"],
        ["extension_m", "load_pin_force_N"],
        dict(scenario.plant_parameters),
    ) as p:
        t0 = time.perf_counter()
        for k in range(scenario.n_ticks):
            l_m, f_n = p.outputs()
            p.set_inputs([law.update(traj.value_m(k), l_m, f_n).u_v])
            p.step()
        return scenario.n_ticks / (time.perf_counter() - t0)


def one_process(scenario, traced: bool, tmp: Path) -> float:
    """Cycles per second of (b)'s loop: the bridge's cycles over its loop's wall time, as
    (a) times its loop alone (set-up and teardown, the FMU's extraction and the trace
    writers' start and finish, are in :func:`one_process_rates`' end-to-end figure)."""
    return one_process_rates(scenario, traced, tmp)["loop"]


def one_process_rates(scenario, traced: bool, tmp: Path) -> dict[str, float]:
    """(b)'s loop rate (``"loop"``) and its rate with set-up and teardown (``"end_to_end"``)."""
    channel = f"bench-{time.monotonic_ns()}"
    bb, cb = (
        can.Bus(interface="virtual", channel=channel),
        can.Bus(interface="virtual", channel=channel),
    )
    ready = threading.Event()
    ct = threading.Thread(
        target=run_controller,
        args=(scenario, cb, tmp / "c.mcap" if traced else None),
        kwargs={
            "max_cycles": scenario.n_ticks,
            "on_ready": lambda n: ready.set(),
            "sensor_timeout_s": 1.0,
        },
    )
    ct.start()
    ready.wait(10)
    t0 = time.perf_counter()
    stats = run_bridge(scenario, bb, tmp / "b.mcap" if traced else None)
    end_to_end = stats.cycles / (time.perf_counter() - t0)
    ct.join(10)
    bb.shutdown()
    cb.shutdown()
    return {"loop": stats.cycles / stats.wall_s, "end_to_end": end_to_end}


def one_thread_rates(scenario, traced: bool, tmp: Path) -> dict[str, float]:
    """(b) as ``hilcan run`` runs it (one thread, the in-process bus): the loop's rate
    (``"loop"``: the bridge's cycles over its loop's wall time) and the whole run's
    (``"end_to_end"``: set-up, teardown and the trace's merge included)."""
    from hilcan import launcher

    assert launcher.one_thread(scenario), scenario.name
    t0 = time.perf_counter()
    result = launcher.run(
        scenario, out=tmp / "one.mcap", show_progress=False, say=lambda *_: None, record=traced
    )
    cycles = result.bridge["cycles"]
    return {
        "loop": cycles / result.bridge["wall_s"],
        "end_to_end": cycles / (time.perf_counter() - t0),
    }


def one_thread_rate(scenario, traced: bool) -> float:
    """Cycles per second of (b) in one thread, in a temporary folder."""
    with tempfile.TemporaryDirectory() as tmp:
        return one_thread_rates(scenario, traced, Path(tmp))["loop"]


def one_process_rate(scenario, traced: bool) -> float:
    """Cycles per second of (b), in a temporary folder."""
    with tempfile.TemporaryDirectory() as tmp:
        return one_process(scenario, traced, Path(tmp))


def two_processes(duration_s: float, tmp: Path | None = None) -> float | None:
    """Cycles per second of (c); None where no private network namespace can be made."""
    if tmp is None:
        with tempfile.TemporaryDirectory() as t:
            return two_processes(duration_s, Path(t))
    if shutil.which("unshare") is None:
        return None
    cmd = [
        *netns_prefix(),
        sys.executable,
        "-m",
        "hilcan",
        "run",
        "--interface",
        "udp_multicast",
        "--no-progress",
        "--duration",
        repr(duration_s),
        "--out",
        str(tmp / "x.mcap"),
        "--json",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if proc.returncode != 0:
        print(proc.stderr, file=sys.stderr)
        return None
    import json

    from can_bridge.trace import TraceReader

    summary = json.loads(TraceReader(tmp / "x.mcap").metadata()["bridge_summary"]["json"])
    return summary["cycles"] / summary["wall_s"] if "wall_s" in summary else None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.loop", description=__doc__)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    duration = 2.0 if args.quick else 10.0
    scenario = with_overrides(load_scenario("pulsed"), duration_s=duration)
    with tempfile.TemporaryDirectory() as tmp:
        threads = one_process_rates(scenario, True, Path(tmp))
        one = one_thread_rates(scenario, True, Path(tmp))
        rows = {
            "a_direct_calls": direct(scenario),
            "b_one_process_one_thread_traced": one["loop"],
            "b_one_process_one_thread_traced_end_to_end": one["end_to_end"],
            "b_one_process_one_thread_untraced": one_thread_rates(scenario, False, Path(tmp))[
                "loop"
            ],
            "b_one_process_two_threads_virtual_traced": threads["loop"],
            "b_one_process_two_threads_virtual_traced_end_to_end": threads["end_to_end"],
            "b_one_process_two_threads_virtual_untraced": one_process(scenario, False, Path(tmp)),
            "c_two_processes_udp_multicast_traced": two_processes(duration, Path(tmp)),
        }
    base = rows["a_direct_calls"]
    print(f"{'loop':40} {'cycles/s':>10} {'× direct':>9}")
    for name, rate in rows.items():
        shown = "n/a" if rate is None else f"{rate:10.0f}"
        ratio = "" if rate is None else f"{base / rate:9.2f}"
        print(f"{name:40} {shown:>10} {ratio}")
    table = {
        k: {"cycles_per_s": v, "slowdown_vs_direct": None if v is None else base / v}
        for k, v in rows.items()
    }
    print(f"wrote {write('loop', {'duration_s': duration, 'rate_hz': 300, 'loops': table})}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
