"""The composition root: start the bridge and the controller on one bus, stop
them cleanly, merge their traces into one MCAP per run, summarise.

- On a real bus (SocketCAN vcan0/can0, udp_multicast, ...) the two nodes are
  separate OS processes (``python -m can_bridge``, ``python -m controller``).
- With no bus configured and no vcan0, the same bridge and controller code runs
  in one process. A lockstep run without faults or the bus's timing runs both nodes
  in one thread over the in-process bus (:mod:`can_bridge.inproc`: the bridge's wait
  for a command is the controller's turn); any other runs them in two threads over
  python-can's ``virtual`` bus (a rogue node as a third thread).
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import can

from can_bridge.bus import EMBEDDED, BusConfig, default_config, open_bus
from can_bridge.faultspec import FaultSpec
from can_bridge.inproc import lockstep_pair
from can_bridge.progress import Progress
from can_bridge.rogue import RogueThread, needs_rogue
from can_bridge.runner import prepare, run_bridge
from can_bridge.scenario import Scenario
from can_bridge.trace import MergeReport, merge
from controller.node import ControllerNode
from controller.runner import controller_session, run_controller
from hilcan import __version__
from hilcan.errors import ConfigError, HilcanError

if TYPE_CHECKING:
    from plant_fmu.runtime import PlantInstance

#: How long the controller may take to open its bus and say "ready".
READY_TIMEOUT_S = 30.0


def notice(text: str) -> None:
    """Write a one-line notice on stderr, so that stdout carries a command's output alone.

    Parameters
    ----------
    text : str
        The notice, without its newline.
    """
    sys.stderr.write(text + "\n")
    sys.stderr.flush()


@dataclass
class RunResult:
    """What a run produced."""

    trace: Path
    embedded: bool
    bus: str
    wall_s: float
    bridge: dict[str, object] = field(default_factory=dict)
    controller: dict[str, object] = field(default_factory=dict)
    rogue: dict[str, object] = field(default_factory=dict)
    merge: MergeReport | None = None
    returncodes: dict[str, int] = field(default_factory=dict)


def default_trace_path(scenario: Scenario) -> Path:
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{scenario.name}-{stamp}.mcap"


def _run_metadata(scenario: Scenario, bus: str, embedded: bool) -> dict[str, dict[str, str]]:
    return {
        "run": {
            "hilcan": __version__,
            "python": sys.version.split()[0],
            "python-can": can.__version__,
            "bus": bus,
            "embedded": str(embedded).lower(),
            "started_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        },
        "scenario": scenario.to_metadata(),
    }


def run(
    scenario: Scenario,
    bus: BusConfig | None = None,
    out: Path | None = None,
    *,
    lockstep_wait_s: float = 1.0,
    show_progress: bool = True,
    say: Callable[[str], object] = notice,
    record: bool = True,
    rt_priority: int | None = None,
    open_plant: Callable[..., AbstractContextManager[PlantInstance]] | None = None,
    trace_writer: Literal["thread", "process"] = "process",
) -> RunResult:
    """Run one co-simulation; returns where the trace is and the node summaries.

    ``say`` reports the one-line notices (default :func:`notice`, on stderr);
    ``record=False`` runs without any trace (to measure what recording costs);
    ``rt_priority`` asks for SCHED_FIFO in realtime mode. Embedded runs only (the nodes
    in this process): ``open_plant`` makes the bridge's plant (see
    :func:`can_bridge.runner.run_bridge`; a sweep reuses one FMU instance) and
    ``trace_writer`` is the nodes' trace writer, ``"thread"`` or ``"process"``.
    """
    prepare(scenario)  # every FMU / DBC / mapping problem before any bus is opened
    config = bus if bus is not None and bus.kwargs() else default_config()
    embedded = config.resolved().get("interface") == "virtual"
    if not embedded and (open_plant is not None or trace_writer != "process"):
        raise ConfigError("open_plant and trace_writer are for embedded runs (the virtual bus)")
    if not embedded:  # a bus that cannot be opened: one error, before any process starts
        open_bus(config).shutdown()
    out = out or default_trace_path(scenario)
    out.parent.mkdir(parents=True, exist_ok=True)
    parts = Path(tempfile.mkdtemp(prefix=f".{out.stem}-", dir=out.parent))
    bridge_trace: Path | None = parts / "bridge.mcap" if record else None
    controller_trace: Path | None = parts / "controller.mcap" if record else None
    rogue_trace = parts / "rogue.mcap" if record and needs_rogue(scenario) else None
    t0 = time.monotonic()
    try:
        if embedded:
            how = (
                "in one thread on the in-process lockstep bus"
                if one_thread(scenario)
                else "on python-can's virtual bus"
            )
            say(f"no SocketCAN vcan0 here: running bridge and controller in one process {how}")
        result = (_run_embedded if embedded else _run_processes)(
            scenario,
            config,
            bridge_trace,
            controller_trace,
            lockstep_wait_s,
            show_progress,
            rt_priority,
            rogue_trace=rogue_trace,
            **({"open_plant": open_plant, "trace_writer": trace_writer} if embedded else {}),
        )
    except (HilcanError, KeyboardInterrupt) as exc:
        # a node failed mid-run (e.g. the FMU), or Ctrl-C: keep the trace up to there
        inputs = [p for p in (bridge_trace, controller_trace, rogue_trace) if p and p.exists()]
        meta = _run_metadata(scenario, config.describe(), embedded)
        why = "the interrupt" if isinstance(exc, KeyboardInterrupt) else "the failure"
        merged = False
        with contextlib.suppress(HilcanError):  # the run's own error is the one to report
            if inputs:
                merge(inputs, out, extra_metadata=meta)
                merged = True
                say(f"trace up to {why}: {out}")
        if merged or not inputs:
            shutil.rmtree(parts, ignore_errors=True)
        else:  # nothing is lost: the nodes' own files stay
            say(f"the nodes' traces are kept in {parts} (`hilcan trace recover` salvages one)")
        raise
    result.trace = out
    result.wall_s = time.monotonic() - t0
    inputs = [p for p in (bridge_trace, controller_trace, rogue_trace) if p and p.exists()]
    if not record:
        shutil.rmtree(parts, ignore_errors=True)
        return result
    try:
        result.merge = merge(
            inputs, out, extra_metadata=_run_metadata(scenario, result.bus, embedded)
        )
    finally:
        shutil.rmtree(parts, ignore_errors=True)
    return result


# ---- one process ------------------------------------------------------------


def one_thread(scenario: Scenario) -> bool:
    """Whether an embedded run of ``scenario`` runs its two nodes in one thread (see
    :func:`_run_one_thread`): lockstep, with no faults (their timeouts are wall-clock
    waits of one node for the other) and no model of the bus's timing."""
    return (
        scenario.run.mode.value == "lockstep"
        and scenario.faults == FaultSpec()
        and not scenario.bus.enabled
    )


def _run_embedded(
    scenario: Scenario,
    config: BusConfig,
    bridge_trace: Path | None,
    controller_trace: Path | None,
    lockstep_wait_s: float,
    show_progress: bool,
    rt_priority: int | None = None,
    rogue_trace: Path | None = None,
    open_plant: Callable[..., AbstractContextManager[PlantInstance]] | None = None,
    trace_writer: Literal["thread", "process"] = "process",
) -> RunResult:
    channel = f"{config.channel or EMBEDDED['channel']}-{os.getpid()}-{time.monotonic_ns()}"
    if one_thread(scenario):
        return _run_one_thread(
            scenario, channel, bridge_trace, controller_trace, lockstep_wait_s,
            show_progress, open_plant, trace_writer,
        )  # fmt: skip
    bridge_bus = can.Bus(interface="virtual", channel=channel)
    controller_bus = can.Bus(interface="virtual", channel=channel)
    result = RunResult(Path(), True, f"virtual:{channel}", 0.0)
    nodes: dict[str, object] = {}
    errors: list[BaseException] = []
    ready = threading.Event()
    kill_tick = _kill_tick(scenario)

    def on_controller_ready(node) -> None:
        nodes["controller"] = node
        ready.set()

    def controller_main() -> None:
        try:
            stats = run_controller(
                scenario,
                controller_bus,
                controller_trace,
                max_cycles=scenario.n_ticks,
                idle_exit_s=None,
                sensor_timeout_s=_sensor_timeout(scenario, lockstep_wait_s),
                on_ready=on_controller_ready,
                rt_priority=rt_priority,
                trace_writer=trace_writer,
            )
            result.controller = stats.as_dict()
        except BaseException as exc:  # reported by the main thread
            errors.append(exc)
            ready.set()

    progress = Progress("run", scenario.dt_s) if show_progress else None

    def on_progress(done: int, total: int) -> None:
        if progress is not None:
            progress(done, total)
        if kill_tick is not None and done >= kill_tick and "controller" in nodes:
            nodes.pop("controller").stop()  # the scenario's injected controller failure

    thread = threading.Thread(target=controller_main, name="controller", daemon=True)
    thread.start()
    ready.wait(READY_TIMEOUT_S)
    rogue: RogueThread | None = None
    try:
        if errors:
            raise errors[0]
        if needs_rogue(scenario):  # [faults] rogue: a third node on the bus, listening first
            rogue_bus = can.Bus(interface="virtual", channel=channel)
            rogue = RogueThread(scenario, rogue_bus, rogue_trace).start()
        stats = run_bridge(
            scenario,
            bridge_bus,
            bridge_trace,
            lockstep_wait_s=lockstep_wait_s,
            progress=on_progress,
            rt_priority=rt_priority,
            on_ready=lambda b: nodes.__setitem__("bridge", b),
            open_plant=open_plant,
            trace_writer=trace_writer,
        )
        result.bridge = stats.as_dict()
    except KeyboardInterrupt:
        if "bridge" in nodes:
            nodes["bridge"].stop()
        raise
    finally:
        if "controller" in nodes:
            nodes["controller"].stop()
        thread.join(5.0)
        if rogue is not None:
            rogue_stats = rogue.stop()
            result.rogue = rogue_stats.as_dict() if rogue_stats is not None else {}
        bridge_bus.shutdown()
        controller_bus.shutdown()
    if errors:
        raise errors[0]
    return result


def _run_one_thread(
    scenario: Scenario,
    channel: str,
    bridge_trace: Path | None,
    controller_trace: Path | None,
    lockstep_wait_s: float,
    show_progress: bool,
    open_plant: Callable[..., AbstractContextManager[PlantInstance]] | None,
    trace_writer: Literal["thread", "process"],
) -> RunResult:
    """Lockstep in one thread: the bridge runs its loop; each time it waits for a command,
    the in-process bus hands the turn to the controller node, which reads the sensor set
    and answers it before the wait returns. No thread wake-up and no copy per frame; the
    frames, checks and traces are those of any bus (a test compares the traces)."""
    bridge_bus, controller_bus = lockstep_pair(channel)
    result = RunResult(Path(), True, f"inproc:{channel}", 0.0)
    try:
        with controller_session(
            scenario,
            controller_bus,
            controller_trace,
            max_cycles=scenario.n_ticks,
            sensor_timeout_s=_sensor_timeout(scenario, lockstep_wait_s),
            trace_writer=trace_writer,
            wait_for_writer=False,  # its writer process starts while the bridge sets up
        ) as controller:
            bridge_bus.server = controller.serve
            stats = run_bridge(
                scenario,
                bridge_bus,
                bridge_trace,
                lockstep_wait_s=lockstep_wait_s,
                progress=Progress("run", scenario.dt_s) if show_progress else None,
                open_plant=open_plant,
                trace_writer=trace_writer,
                on_ready=lambda _bridge: _writer_started(controller),
            )
        result.bridge = stats.as_dict()
        result.controller = controller.stats.as_dict()
    finally:
        bridge_bus.shutdown()
        controller_bus.shutdown()
    return result


def _writer_started(controller: ControllerNode) -> None:
    """Before the one-thread loop: wait for the controller's trace writer to have started
    (the bridge has waited for its own)."""
    if controller.trace is not None:
        controller.trace.wait_ready()


def _sensor_timeout(scenario: Scenario, lockstep_wait_s: float) -> float:
    """The controller's sensor timeout is wall-clock time: in lockstep, plant time
    is not wall time, so it waits as long as the bridge waits for a command, and as
    long again: a bridge that waited out one missing command and stepped on is alive
    (with equal waits the two raced, and the controller declared a sensor timeout,
    sending extra neutral commands, whenever the valve ECU missed one command)."""
    if scenario.run.mode.value == "lockstep":
        return 2 * max(0.05, lockstep_wait_s)
    return 0.05


def _kill_tick(scenario: Scenario) -> int | None:
    at = scenario.faults.kill_controller_at_s
    return None if at is None else round(at / scenario.dt_s)


# ---- two processes ------------------------------------------------------------


def _bus_flags(config: BusConfig) -> list[str]:
    flags = []
    for name, value in config.kwargs().items():
        flags += [f"--{name}", str(value)]
    return flags


def _bus_timing_flags(scenario: Scenario) -> list[str]:
    """The bridge process's ``--bus-timing``/``--bus-bitrate`` for the scenario's ``[bus]``."""
    spec = scenario.bus
    if not spec.enabled:
        return []
    return [
        "--bus-timing",
        spec.timing,
        *(["--bus-bitrate", str(spec.bitrate)] * bool(spec.bitrate)),
    ]


def _die_with_parent() -> None:
    """In the child: get SIGTERM if the launcher dies, so no node is orphaned."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _run_processes(
    scenario: Scenario,
    config: BusConfig,
    bridge_trace: Path | None,
    controller_trace: Path | None,
    lockstep_wait_s: float,
    show_progress: bool,
    rt_priority: int | None = None,
    rogue_trace: Path | None = None,
) -> RunResult:
    common = [
        "--scenario",
        str(scenario.path),
        "--duration",
        repr(scenario.run.duration_s),
        "--rate",
        repr(scenario.run.rate_hz),
        *(["--app", scenario.run.app] if scenario.run.app else []),
        *(["--machine", str(scenario.run.machine)] if scenario.run.machine else []),
        *[flag for line in scenario.fault_args for flag in ("--fault", line)],
    ]
    flags = _bus_flags(config)
    controller_cmd = [
        sys.executable,
        "-m",
        "controller",
        *common,
        *(["--trace", str(controller_trace)] if controller_trace else []),
        "--max-cycles",
        str(scenario.n_ticks),
        "--idle-exit",
        "5",
        "--ready",
        "--sensor-timeout",
        repr(_sensor_timeout(scenario, lockstep_wait_s)),
        "--mode",
        scenario.run.mode.value,
        "--rt-priority",
        str(rt_priority or 0),  # 0: none asked for (the nodes' own default is 80)
        *flags,
    ]
    bridge_cmd = [
        sys.executable,
        "-m",
        "can_bridge",
        *common,
        "--mode",
        scenario.run.mode.value,
        *(["--trace", str(bridge_trace)] if bridge_trace else []),
        "--lockstep-wait",
        repr(lockstep_wait_s),
        "--progress",
        "machine",
        *_bus_timing_flags(scenario),
        "--rt-priority",
        str(rt_priority or 0),  # 0: none asked for (the nodes' own default is 80)
        *flags,
    ]
    result = RunResult(Path(), False, config.describe(), 0.0)
    progress = Progress("run", scenario.dt_s) if show_progress else None
    kill_tick = _kill_tick(scenario)
    procs: dict[str, subprocess.Popen[str]] = {}
    try:
        procs["controller"] = subprocess.Popen(
            controller_cmd, stdout=subprocess.PIPE, text=True, preexec_fn=_die_with_parent
        )
        _wait_ready(procs["controller"], "controller")
        if needs_rogue(scenario):  # [faults] rogue: a third node on the bus, listening first
            rogue_cmd = [sys.executable, "-m", "can_bridge.rogue", *common, "--ready", *flags]
            rogue_cmd += ["--trace", str(rogue_trace)] if rogue_trace else []
            procs["rogue"] = subprocess.Popen(
                rogue_cmd, stdout=subprocess.PIPE, text=True, preexec_fn=_die_with_parent
            )
            _wait_ready(procs["rogue"], "rogue")
        procs["bridge"] = subprocess.Popen(
            bridge_cmd, stdout=subprocess.PIPE, text=True, preexec_fn=_die_with_parent
        )
        assert procs["bridge"].stdout is not None
        for line in procs["bridge"].stdout:
            if line.startswith("summary "):
                result.bridge = json.loads(line[len("summary ") :])
                continue
            parts = line.split()
            if len(parts) == 3 and parts[0] == "progress":
                done, total = int(parts[1]), int(parts[2])
                if progress is not None:
                    progress(done, total)
                if (
                    kill_tick is not None
                    and done >= kill_tick
                    and procs["controller"].poll() is None
                ):
                    procs["controller"].kill()  # the scenario's injected controller crash
        result.returncodes["bridge"] = procs["bridge"].wait()
        try:
            result.returncodes["controller"] = procs["controller"].wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            procs["controller"].terminate()
            result.returncodes["controller"] = procs["controller"].wait(timeout=5.0)
    except KeyboardInterrupt:
        _stop_all(procs)
        raise
    finally:
        _stop_all(procs)
    if result.returncodes.get("bridge", 0) != 0:
        raise HilcanError(f"the bridge process failed (exit {result.returncodes['bridge']})")
    return result


def _wait_ready(proc: subprocess.Popen[str], name: str) -> None:
    assert proc.stdout is not None
    deadline = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if line.strip() == "ready":
            threading.Thread(target=proc.stdout.read, daemon=True).start()  # drain
            return
        if not line and proc.poll() is not None:
            raise HilcanError(
                f"the {name} process exited (code {proc.returncode}) before it was ready"
            )
    proc.kill()
    raise HilcanError(f"the {name} process did not open its bus within {READY_TIMEOUT_S:.0f} s")


def _stop_all(procs: dict[str, subprocess.Popen[str]]) -> None:
    """SIGTERM, then SIGKILL: no node outlives the launcher."""
    for p in procs.values():
        if p.poll() is None:
            p.terminate()
    for p in procs.values():
        try:
            p.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def summary_lines(result: RunResult) -> list[str]:
    """The run summary printed after a run."""
    from hilcan.summary import summarise

    s = summarise(result.trace)
    lines = [
        f"trace: {result.trace} ({result.merge.messages if result.merge else '?'} messages)",
        f"bus: {result.bus}{' (embedded, one process)' if result.embedded else ''}; "
        f"wall time {result.wall_s:.1f} s",
    ]
    lines += [f"{k}: {v}" for k, v in s.items()]
    return lines


def dump_json(result: RunResult) -> str:
    from hilcan.summary import summarise

    return json.dumps(
        {"trace": str(result.trace), **summarise(result.trace)}, indent=2, default=str
    )
