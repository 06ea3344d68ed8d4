"""Where the time of a lockstep cycle goes, and where ``hilcan run``'s wall time goes.

``hilcan bench --only profile`` (or ``python -m bench.profile_ops``) measures, in one run:

1. **The one-process lockstep loop, per operation**: bridge and controller in one process,
   each on its own thread, over python-can's ``virtual`` bus (the embedded run with faults;
   the default ``hilcan run`` now runs both in one thread, ``bench/loop.py``), the pulsed
   scenario, untraced and traced (the writer processes the nodes use). Each operation of a
   cycle is timed where it runs, on its node's thread, wall time and thread CPU time:
   encode, decode + E2E check, the protocol's identifier lookup, ``can.Message``
   construction / parsing, bus send, bus receive (its wall time includes waiting for the
   other node), the trace calls (frame, record, signals, event), the FMU (set inputs,
   step, outputs) and the control app's step (trajectory + law). "other" is the rest of
   the node's loop. The loop's own rate (the bridge's cycles over its loop's wall time)
   is printed beside the rate of the same loop untimed, so the timers' own cost shows.
   Also the CPU time per cycle of everything else: the trace's writer threads (this
   process, less the nodes' threads) and the writer processes (children).
2. **The default ``hilcan run``** (no bus given: the embedded one-process run, the default
   scenario, its full duration), as a user runs it, in a child process: its wall time
   split into interpreter start and imports, the set-up before the loop (scenario, FMU,
   DBC, mapping, the trace writers started), the bridge's loop, the teardown (traces
   finished, threads joined), the merge of the nodes' traces, and the summary read from
   the merged trace. ``outside_loop_share`` is ``1 - loop / wall``. The child inherits the
environment as it is: with ``PYTHONDONTWRITEBYTECODE`` set (as on these machines), every
module the run imports is compiled again at each run, which an installed hilcan (its
bytecode compiled at install) does not do; ``--bytecode-cache`` measures that case too:
a private bytecode cache (``PYTHONPYCACHEPREFIX``), warmed by one run that is not counted.

The figures are medians over ``repeats`` runs. These machines are shared: read the ratios,
and the load average printed with them.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from bench.common import write

ROOT = Path(__file__).resolve().parents[1]

#: The operations timed on the loop, in print order.
OPERATIONS = (
    "encode",
    "decode + E2E check",
    "identifier lookup",
    "can.Message build / parse",
    "bus send",
    "bus recv (incl. waiting)",
    "trace calls",
    "FMU set + step + get",
    "control app step (law)",
)


class OpTimer:
    """Wall and thread-CPU time per (thread, operation), from wrapped functions.

    A call made while another timed call runs on the same thread counts to the outer one.
    """

    def __init__(self) -> None:
        self.wall: dict[tuple[str, str], int] = defaultdict(int)
        self.cpu: dict[tuple[str, str], int] = defaultdict(int)
        self.calls: dict[tuple[str, str], int] = defaultdict(int)
        self._local = threading.local()
        self._undo: list[tuple[object, str, object]] = []

    def wrap(self, owner: object, attr: str, op: str, *, cpu_too: bool = False) -> None:
        """Replace ``owner.attr`` with a timed wrapper (undone by :meth:`restore`).

        ``cpu_too``: also the thread's CPU time (a system call per read, so only for the
        operations that can wait: the bus's)."""
        inner = getattr(owner, attr)
        local, wall, cpu, calls = self._local, self.wall, self.cpu, self.calls
        perf = time.perf_counter_ns
        thread_time = time.thread_time_ns if cpu_too else (lambda: 0)

        @functools.wraps(inner)
        def timed(*args: Any, **kwargs: Any) -> Any:
            if getattr(local, "busy", False):
                return inner(*args, **kwargs)
            local.busy = True
            c0, t0 = thread_time(), perf()
            try:
                return inner(*args, **kwargs)
            finally:
                t1 = perf()
                key = (threading.current_thread().name, op)
                wall[key] += t1 - t0
                cpu[key] += thread_time() - c0 if cpu_too else t1 - t0
                calls[key] += 1
                local.busy = False

        self.patch(owner, attr, timed)

    def patch(self, owner: object, attr: str, value: object) -> None:
        """Set ``owner.attr`` to ``value`` until :meth:`restore`."""
        self._undo.append((owner, attr, owner.__dict__.get(attr, _MISSING)))  # type: ignore[attr-defined]
        setattr(owner, attr, value)

    def restore(self) -> None:
        for owner, attr, saved in reversed(self._undo):
            if saved is _MISSING:
                delattr(owner, attr)
            else:
                setattr(owner, attr, saved)
        self._undo.clear()


_MISSING = object()

#: The trace's calls a node makes (a compiled writer binds some of them on the instance).
_TRACE_CALLS = ("frame", "frames", "row", "decoded", "record", "signals", "event")


@contextmanager
def _timed_loop(timer: OpTimer) -> Iterator[None]:
    """Wrap every operation of the loop (classes and the node modules' imported names)."""
    import can
    from can.interfaces.virtual import VirtualBus

    import can_bridge.node
    import controller.node
    from can_bridge.protocol import codec, frames
    from can_bridge.trace import TraceWriter
    from plant_fmu.runtime import PlantInstance

    wraps = [
        (codec.Sender, "encode", "encode"),
        (codec.Receiver, "check", "decode + E2E check"),
        (codec.ReceiverSet, "check", "decode + E2E check"),
        (codec.Protocol, "lookup", "identifier lookup"),
        # the nodes' sends build their message in frame_sender's closure, which looks
        # to_can_message up in its module at each call
        (frames, "to_can_message", "can.Message build / parse"),
        (can_bridge.node, "from_can_message", "can.Message build / parse"),
        (controller.node, "from_can_message", "can.Message build / parse"),
        (VirtualBus, "send", "bus send"),
        (can.BusABC, "recv", "bus recv (incl. waiting)"),
        *((TraceWriter, m, "trace calls") for m in _TRACE_CALLS),
        *((PlantInstance, m, "FMU set + step + get") for m in ("set_inputs", "step", "outputs")),
    ]
    for owner, attr, op in wraps:
        timer.wrap(owner, attr, op, cpu_too=op.startswith("bus"))
    init = TraceWriter.__init__

    def timed_init(self: TraceWriter, *args: Any, **kwargs: Any) -> None:
        init(self, *args, **kwargs)
        for name in _TRACE_CALLS:  # the compiled buffer's methods, bound on the instance
            if name in self.__dict__:
                timer.wrap(self, name, "trace calls")

    timer.patch(TraceWriter, "__init__", timed_init)
    try:
        yield
    finally:
        timer.restore()


def one_process(duration_s: float, traced: bool, timer: OpTimer | None) -> dict[str, Any]:
    """One lockstep run of the pulsed scenario, bridge and controller in one process."""
    import can

    from can_bridge.runner import run_bridge
    from controller.runner import run_controller
    from hilcan.scenario import load_scenario, with_overrides

    scenario = with_overrides(load_scenario("pulsed"), duration_s=duration_s)
    channel = f"profile-{os.getpid()}-{time.monotonic_ns()}"
    bridge_bus = can.Bus(interface="virtual", channel=channel)
    controller_bus = can.Bus(interface="virtual", channel=channel)
    ready = threading.Event()
    cpu: dict[str, int] = {}

    def on_ready(node: Any) -> None:
        if timer is not None:
            timer.wrap(node.app, "step", "control app step (law)")
        run = node._run

        def measured() -> Any:
            c0 = time.thread_time_ns()
            try:
                return run()
            finally:
                cpu["controller"] = time.thread_time_ns() - c0

        node._run = measured
        ready.set()

    def controller_main() -> None:
        run_controller(
            scenario,
            controller_bus,
            tmp / "c.mcap" if traced else None,
            max_cycles=scenario.n_ticks,
            on_ready=on_ready,
            sensor_timeout_s=1.0,
        )

    def on_bridge(bridge: Any) -> None:
        run = bridge._run

        def measured(*args: Any) -> Any:
            c0 = time.thread_time_ns()
            try:
                return run(*args)
            finally:
                cpu["bridge"] = time.thread_time_ns() - c0

        bridge._run = measured

    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        thread = threading.Thread(target=controller_main, name="controller")
        children0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        process0 = time.process_time_ns()
        thread.start()
        ready.wait(30)
        threading.current_thread().name = "bridge"
        try:
            t0 = time.perf_counter()
            stats = run_bridge(
                scenario, bridge_bus, tmp / "b.mcap" if traced else None, on_ready=on_bridge
            )
            end_to_end_s = time.perf_counter() - t0
        finally:
            threading.current_thread().name = "MainThread"
            thread.join(30)
            bridge_bus.shutdown()
            controller_bus.shutdown()
        process_ns = time.process_time_ns() - process0
        children1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    children_s = (children1.ru_utime + children1.ru_stime) - (
        children0.ru_utime + children0.ru_stime
    )
    n = stats.cycles
    return {
        "cycles": n,
        "loop_wall_s": stats.wall_s,
        "loop_cycles_per_s": n / stats.wall_s,
        "end_to_end_cycles_per_s": n / end_to_end_s,
        "cpu_us_per_cycle": {
            "bridge thread": cpu.get("bridge", 0) / 1e3 / n,
            "controller thread": cpu.get("controller", 0) / 1e3 / n,
            # this process less the two nodes' loops: set-up, the trace's writer threads
            "rest of the process (set-up, writer threads)": (
                process_ns - cpu.get("bridge", 0) - cpu.get("controller", 0)
            )
            / 1e3
            / n,
            "trace writer processes": 1e6 * children_s / n,
        },
    }


def loop_profile(duration_s: float, repeats: int) -> dict[str, Any]:
    """Per-operation figures of the one-process loop, untraced and traced (medians)."""
    out: dict[str, Any] = {"duration_s": duration_s, "repeats": repeats}
    for traced in (False, True):
        plain, timed = [], []
        ops: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
        calls: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
        for _ in range(repeats):
            plain.append(one_process(duration_s, traced, None))
            timer = OpTimer()
            with _timed_loop(timer):
                run = one_process(duration_s, traced, timer)
            timed.append(run)
            n = run["cycles"]
            per_node: dict[str, float] = defaultdict(float)
            for (thread, op), ns in timer.wall.items():
                if thread not in ("bridge", "controller"):
                    continue
                ops[thread][f"{op} wall"].append(ns / 1e3 / n)
                ops[thread][f"{op} cpu"].append(timer.cpu[(thread, op)] / 1e3 / n)
                calls[thread][op].append(timer.calls[(thread, op)] / n)
                per_node[thread] += timer.cpu[(thread, op)] / 1e3 / n
            for thread in ("bridge", "controller"):
                cpu = run["cpu_us_per_cycle"][f"{thread} thread"]
                ops[thread]["other (loop cpu less the above) cpu"].append(cpu - per_node[thread])
        out["traced" if traced else "untraced"] = {
            "loop_cycles_per_s": statistics.median(r["loop_cycles_per_s"] for r in plain),
            "end_to_end_cycles_per_s": statistics.median(
                r["end_to_end_cycles_per_s"] for r in plain
            ),
            "loop_cycles_per_s_timed": statistics.median(r["loop_cycles_per_s"] for r in timed),
            "cpu_us_per_cycle": {
                k: statistics.median(r["cpu_us_per_cycle"][k] for r in plain)
                for k in plain[0]["cpu_us_per_cycle"]
            },
            "us_per_cycle": {
                node: {k: statistics.median(v) for k, v in rows.items()}
                for node, rows in ops.items()
            },
            "calls_per_cycle": {
                node: {k: statistics.median(v) for k, v in rows.items()}
                for node, rows in calls.items()
            },
        }
    out["trace_slowdown"] = (
        out["untraced"]["loop_cycles_per_s"] / out["traced"]["loop_cycles_per_s"] - 1.0
    )
    return out


# ---- 2. the default ``hilcan run`` ------------------------------------------------------

#: The phases of ``hilcan run`` (the child's timers), in order.
PHASES = ("imports", "set-up", "loop", "teardown", "merge", "summary")


def _child_run(out: Path) -> None:
    """In the child: ``hilcan run`` with its phases timed; one JSON line to the parent's pipe."""
    start_ns = int(os.environ["HILCAN_PROFILE_SPAWN_NS"])
    marks: dict[str, float] = {}
    import hilcan.cli
    import hilcan.commands.run
    import hilcan.launcher

    marks["imported"] = time.time_ns()
    cpu: dict[str, int] = {"imported": time.process_time_ns()}
    import can_bridge.node
    import hilcan.summary

    def timed(owner: object, attr: str, start: str, end: str) -> None:
        inner = getattr(owner, attr)

        @functools.wraps(inner)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            marks.setdefault(start, time.time_ns())
            cpu.setdefault(start, time.process_time_ns())
            try:
                return inner(*args, **kwargs)
            finally:
                marks[end] = time.time_ns()
                cpu[end] = time.process_time_ns()

        setattr(owner, attr, wrapper)

    timed(hilcan.launcher, "run", "run_start", "run_end")
    timed(can_bridge.node.Bridge, "_run", "loop_start", "loop_end")
    timed(hilcan.launcher, "merge", "merge_start", "merge_end")
    timed(hilcan.summary, "summarise", "summary_start", "summary_end")
    with open(os.devnull, "w") as quiet:
        saved, sys.stdout = sys.stdout, quiet
        try:
            code = hilcan.cli.main(["run", "--no-progress", "--out", str(out)])
        finally:
            sys.stdout = saved
    marks["exit"] = time.time_ns()
    cpu["exit"] = time.process_time_ns()
    with os.fdopen(int(os.environ["HILCAN_PROFILE_FD"]), "w") as report:
        report.write(json.dumps({"code": code, "spawn_ns": start_ns, **marks, "cpu": cpu}) + "\n")


def _between(marks: dict[str, int], start: str, end: str) -> float:
    return (marks[end] - marks[start]) / 1e9


def bytecode_state(environ: dict[str, str] | os._Environ[str]) -> str:
    """What a child run with ``environ`` does with the bytecode of the modules it imports."""
    if environ.get("PYTHONPYCACHEPREFIX") and not environ.get("PYTHONDONTWRITEBYTECODE"):
        return f"cached in {environ['PYTHONPYCACHEPREFIX']}"
    if environ.get("PYTHONDONTWRITEBYTECODE"):
        return "compiled at each run (PYTHONDONTWRITEBYTECODE is set)"
    return "cached next to the sources (__pycache__)"


def run_profile(repeats: int, bytecode_cache: bool = False) -> dict[str, Any]:
    """Wall time of the default ``hilcan run`` by phase (medians over ``repeats``).

    ``bytecode_cache``: the child runs with a bytecode cache of its own in a temporary
    folder, written by one more run before the measured ones (what an installed hilcan
    does); else with the environment as it is."""
    with tempfile.TemporaryDirectory(prefix="hilcan-pycache-") as cache:
        base = dict(os.environ)
        if bytecode_cache:
            base.pop("PYTHONDONTWRITEBYTECODE", None)
            base["PYTHONPYCACHEPREFIX"] = cache
            _profile_runs(1, base)  # writes the cache
        out = _profile_runs(repeats, base)
        out["bytecode"] = bytecode_state(base)
        return out


def _profile_runs(repeats: int, base: dict[str, str]) -> dict[str, Any]:
    rows: dict[str, list[float]] = defaultdict(list)
    for _ in range(repeats):
        with tempfile.TemporaryDirectory() as tmp:
            read, write_end = os.pipe()
            env = {
                **base,
                "HILCAN_PROFILE_FD": str(write_end),
                # this checkout first, as the parent imports it (a relative PYTHONPATH too)
                "PYTHONPATH": os.pathsep.join(
                    [str(ROOT), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
                ),
                "HILCAN_PROFILE_SPAWN_NS": str(time.time_ns()),
            }
            t0 = time.perf_counter()
            proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "bench.profile_ops",
                    "--child-run",
                    str(Path(tmp) / "r.mcap"),
                ],
                pass_fds=(write_end,),
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
                cwd=tmp,
            )
            os.close(write_end)
            with os.fdopen(read) as pipe:
                line = pipe.read()
            _, err = proc.communicate(timeout=600)
            wall = time.perf_counter() - t0
        if proc.returncode != 0 or not line:
            return {"error": err[-2000:]}
        marks = json.loads(line)
        s = functools.partial(_between, marks)
        rows["wall"].append(wall)
        rows["imports"].append(s("spawn_ns", "imported"))
        rows["set-up"].append(s("imported", "loop_start"))
        rows["loop"].append(s("loop_start", "loop_end"))
        rows["teardown"].append(s("loop_end", "merge_start"))
        rows["merge"].append(s("merge_start", "merge_end"))
        rows["summary"].append(s("summary_start", "summary_end"))
        rows["exit"].append(wall - s("spawn_ns", "exit"))
        # the process's CPU time by phase (what other load on the machine disturbs less;
        # the trace's writer processes, running beside, are not in it)
        c = functools.partial(_between, {**marks["cpu"], "start": 0})
        rows["cpu imports"].append(c("start", "imported"))
        rows["cpu set-up"].append(c("imported", "loop_start"))
        rows["cpu loop"].append(c("loop_start", "loop_end"))
        rows["cpu teardown"].append(c("loop_end", "merge_start"))
        rows["cpu merge"].append(c("merge_start", "merge_end"))
        rows["cpu summary"].append(c("summary_start", "summary_end"))
        rows["cpu total"].append(c("start", "exit"))
    med = {k: statistics.median(v) for k, v in rows.items()}
    return {
        "repeats": repeats,
        "seconds": med,
        "samples": dict(rows),
        "outside_loop_s": med["wall"] - med["loop"],
        "outside_loop_share": 1.0 - med["loop"] / med["wall"],
        "outside_loop_cpu_share": 1.0 - med["cpu loop"] / med["cpu total"],
    }


def load_average() -> str:
    """The 1, 5 and 15 minute load averages (``uptime``'s)."""
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def run_all(quick: bool, bytecode_cache: bool = False) -> dict[str, Any]:
    """Both sections (the second also with a warm bytecode cache when ``bytecode_cache``)."""
    repeats = 3 if quick else 5
    out = {
        "load_average_before": load_average(),
        "loop": loop_profile(4.0 if quick else 10.0, repeats),
        "hilcan_run": run_profile(repeats),
    }
    if bytecode_cache:
        out["hilcan_run_bytecode_cached"] = run_profile(repeats, bytecode_cache=True)
    out["load_average_after"] = load_average()
    return out


def print_report(r: dict[str, Any]) -> None:
    print(
        f"\n== one-process lockstep loop, per operation (load average {r['load_average_before']})"
    )
    loop = r["loop"]
    for kind in ("untraced", "traced"):
        x = loop[kind]
        print(
            f"  {kind}: loop {x['loop_cycles_per_s']:.0f} cycles/s "
            f"(timed {x['loop_cycles_per_s_timed']:.0f}); "
            f"end to end with set-up {x['end_to_end_cycles_per_s']:.0f}"
        )
        print(
            "    CPU µs/cycle: "
            + ", ".join(f"{k} {v:.1f}" for k, v in x["cpu_us_per_cycle"].items())
        )
        for node in ("bridge", "controller"):
            rows = x["us_per_cycle"].get(node, {})
            print(f"    {node:10} {'µs/cycle':>38} {'wall':>8} {'cpu':>8}")
            for op in (*OPERATIONS, "other (loop cpu less the above)"):
                w, c = rows.get(f"{op} wall"), rows.get(f"{op} cpu")
                if w is None and c is None:
                    continue
                shown_w = "" if w is None else f"{w:8.1f}"
                shown_c = f"{c:8.1f}" if op.startswith(("bus", "other")) else ""
                print(f"      {op:42} {shown_w:>8} {shown_c:>8}")
    print(f"  trace slowdown of the loop: {loop['trace_slowdown']:+.1%}")
    for key in ("hilcan_run", "hilcan_run_bytecode_cached"):
        if key in r:
            print_run(r[key])
    print(f"  load average after: {r['load_average_after']}")


def print_run(run: dict[str, Any]) -> None:
    """The phase table of :func:`run_profile`'s result."""
    print("\n== default `hilcan run` (embedded, default scenario), wall time by phase (s)")
    if "error" in run:
        print(f"  failed: {run['error']}")
        return
    print(f"  bytecode: {run['bytecode']}")
    s = run["seconds"]
    print("  " + ", ".join(f"{k} {s[k]:.2f}" for k in ("wall", *PHASES, "exit")))
    print(
        f"  outside the loop {run['outside_loop_s']:.2f} s = "
        f"{run['outside_loop_share']:.0%} of the wall time"
    )
    print(
        "  CPU time of the process (s): "
        + ", ".join(f"{k[4:]} {v:.2f}" for k, v in s.items() if k.startswith("cpu "))
        + f"; outside the loop {run['outside_loop_cpu_share']:.0%} of it"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.profile_ops", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="shorter runs, 3 repeats")
    parser.add_argument(
        "--bytecode-cache",
        action="store_true",
        help="also measure `hilcan run` with its bytecode cached (as installed)",
    )
    parser.add_argument(
        "--only-run", action="store_true", help="the second section only (`hilcan run`)"
    )
    parser.add_argument("--child-run", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child_run is not None:
        _child_run(args.child_run)
        return 0
    if args.only_run:
        repeats = 3 if args.quick else 5
        for cached in (False, True) if args.bytecode_cache else (False,):
            print_run(run_profile(repeats, bytecode_cache=cached))
        print(f"  load average after: {load_average()}")
        return 0
    r = run_all(args.quick, args.bytecode_cache)
    print_report(r)
    print(f"wrote {write('profile', r)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
