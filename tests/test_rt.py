"""Real-time hygiene (can_bridge/rt.py, `hilcan rt check`) and the counted flood of
unknown identifiers."""

from __future__ import annotations

import gc
import itertools
import json
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from can_bridge import rt
from can_bridge.bus import BusConfig
from can_bridge.trace import EVENTS_TOPIC, TraceReader
from hilcan import launcher
from hilcan.scenario import load_scenario, with_faults, with_overrides

ROOT = Path(__file__).parent.parent


def in_userns(code: str) -> subprocess.CompletedProcess[str]:
    """Run Python code inside a user namespace (unprivileged: SCHED_FIFO is refused)."""
    if shutil.which("unshare") is None:
        pytest.fail("unshare (util-linux) is needed; .ci/run installs it")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        ["unshare", "-rn", sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )


# ---- time is an integer tick -----------------------------------------------------------


@pytest.mark.parametrize("dt_s", [1 / 300, 1 / 5000, 0.004, 1e-3, 1 / 7])
def test_tick_at_inverts_tick_ns_exactly(dt_s: float) -> None:
    for k in [0, 1, 2, 299, 300, 301, 10**6 + 7, 3 * 10**7]:
        assert rt.tick_at(rt.tick_ns(k, dt_s), dt_s) == k
        assert rt.tick_at(rt.tick_ns(k + 1, dt_s) - 1, dt_s) == k
    assert rt.tick_ns(3 * 10**7, 1 / 300) == 100_000 * 10**9  # no accumulated float


class FakeClock:
    """A monotonic clock where each read costs 1 µs and each sleep overshoots 80 µs."""

    def __init__(self) -> None:
        self.now = 10**9
        self.sleeps: list[int] = []  # what was left to the deadline at each sleep, ns
        self.deadline = 0

    def monotonic_ns(self) -> int:
        self.now += 1_000
        return self.now

    def sleep(self, s: float) -> None:
        self.sleeps.append(self.deadline - self.now)
        self.now += round(s * 1e9) + 80_000


def test_sleep_until_sleeps_to_absolute_deadlines_and_spins_only_the_last_50_us(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    clock = FakeClock()
    monkeypatch.setattr(rt, "time", clock)
    t0, dt_s = clock.now, 1 / 300
    lateness = []
    for k in range(1, 301):
        clock.deadline = t0 + rt.tick_ns(k, dt_s)
        rt.sleep_until(clock.deadline)
        assert clock.now >= clock.deadline  # never early
        lateness.append(clock.now - clock.deadline)
        clock.now += 400_000  # the cycle's work
    assert all(left > rt.SPIN_NS for left in clock.sleeps)  # no sleep inside the last 50 µs
    # each wake-up is late by one sleep's overshoot at most: nothing accumulates over
    # 300 cycles, as it would with relative sleeps
    assert max(lateness) <= 80_000
    assert clock.now - t0 < rt.tick_ns(300, dt_s) + 400_000 + 80_000


# ---- the realtime section ---------------------------------------------------------------


def test_realtime_section_sets_up_and_undoes_everything() -> None:
    affinity = os.sched_getaffinity(0)
    policy = os.sched_getscheduler(0)
    assert gc.isenabled()
    with rt.realtime_section("controller") as report:
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0
        assert report.gc_frozen
        if len(affinity) >= 2:
            assert report.cpu == sorted(affinity)[1]
            assert os.sched_getaffinity(0) == {report.cpu}
        assert not report.sched_fifo  # not asked for
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0
    assert os.sched_getaffinity(0) == affinity
    assert os.sched_getscheduler(0) == policy


def test_two_sections_in_one_process_share_gc_until_the_last_ends() -> None:
    """The embedded mode: bridge and controller threads each open a section."""
    allowed = os.sched_getaffinity(0)
    inside, leave = threading.Event(), threading.Event()
    seen: dict[str, object] = {}

    def controller() -> None:
        with rt.realtime_section("controller") as report:
            seen["cpu"] = report.cpu
            inside.set()
            leave.wait(10)
        seen["affinity_after"] = os.sched_getaffinity(0)

    thread = threading.Thread(target=controller)
    thread.start()
    assert inside.wait(10)
    with rt.realtime_section("bridge") as report:
        if len(allowed) >= 2:
            assert report.cpu is not None
            assert report.cpu != seen["cpu"]  # one core per node
    assert not gc.isenabled()  # the controller's section is still open
    leave.set()
    thread.join(10)
    assert gc.isenabled()
    assert gc.get_freeze_count() == 0


def test_a_node_thread_started_inside_a_pinned_one_gets_its_own_core() -> None:
    allowed = os.sched_getaffinity(0)
    cores: dict[str, int | None] = {}

    def controller() -> None:
        with rt.realtime_section("controller") as report:
            cores["controller"] = report.cpu

    with rt.realtime_section("bridge") as report:
        cores["bridge"] = report.cpu
        thread = threading.Thread(target=controller)  # inherits the bridge's one core
        thread.start()
        thread.join(10)
    if len(allowed) >= 2:
        assert cores == {"bridge": sorted(allowed)[0], "controller": sorted(allowed)[1]}
    else:
        assert cores == {"bridge": None, "controller": None}
    assert os.sched_getaffinity(0) == allowed


def test_the_trace_writer_thread_runs_just_below_its_node_under_sched_fifo() -> None:
    """The writer thread takes the GIL beside the loop: under the default scheduler it could
    be preempted holding it and stall the loop (a priority inversion), so a section that
    took SCHED_FIFO gives it SCHED_FIFO one priority below, and gives it back after."""
    if os.geteuid() != 0:
        pytest.fail("runs as root (CI does): SCHED_FIFO needs it")
    stop = threading.Event()
    companion = threading.Thread(target=stop.wait, args=(10,))
    companion.start()
    tid = companion.native_id
    assert tid is not None
    try:
        switch = sys.getswitchinterval()
        with rt.realtime_section("bridge", 20, [tid, None]) as report:
            assert report.sched_fifo
            assert report.companions == 1
            assert os.sched_getscheduler(tid) == os.SCHED_FIFO
            assert os.sched_getparam(tid).sched_priority == 19
            assert sys.getswitchinterval() <= rt.SWITCH_INTERVAL_S
        assert os.sched_getscheduler(tid) == os.SCHED_OTHER
        assert sys.getswitchinterval() == switch
        with rt.realtime_section("bridge", None, [tid]) as report:  # no FIFO asked: left as is
            assert report.companions == 0
            assert os.sched_getscheduler(tid) == os.SCHED_OTHER
    finally:
        stop.set()
        companion.join(10)


def test_refused_sched_fifo_and_mlockall_are_one_warning_line_each() -> None:
    """Inside a user namespace SCHED_FIFO is refused (DESIGN); the loop runs on."""
    proc = in_userns(
        "import logging, json\n"
        "logging.basicConfig(level=logging.WARNING, format='%(levelname)s %(message)s')\n"
        "from can_bridge import rt\n"
        "with rt.realtime_section('bridge', 80) as r:\n"
        "    print(json.dumps(r.as_dict()))\n"
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["sched_fifo"] is False
    warnings = [line for line in proc.stderr.splitlines() if line.startswith("WARNING")]
    fifo = [w for w in warnings if "SCHED_FIFO" in w]
    assert len(fifo) == 1, proc.stderr
    assert "priority 80 not permitted" in fifo[0]
    if not report["mlockall"]:
        assert sum("mlockall" in w for w in warnings) == 1, proc.stderr


def test_hilcan_rt_check_says_what_the_machine_permits() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "hilcan", "rt", "check"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    for head in ("cores:", "SCHED_FIFO:", "mlockall:", "CPU affinity:", "cyclictest:"):
        assert any(line.startswith(head) for line in lines), proc.stdout
    assert f"cores: {os.cpu_count()}" in proc.stdout
    cyclictest = shutil.which("cyclictest")
    assert (cyclictest or "not installed") in proc.stdout
    # unprivileged, --strict fails and says why
    strict = in_userns(
        "import sys\nfrom hilcan.cli import main\nsys.exit(main(['rt', 'check', '--strict']))"
    )
    assert strict.returncode == 1, strict.stdout + strict.stderr
    assert "SCHED_FIFO: refused" in strict.stdout


# ---- a flood of unknown identifiers is counted, not one event per frame -----------------


def test_unknown_frames_counter_rate_limits_its_events() -> None:
    events: list[tuple[int, dict[str, object]]] = []
    counter = rt.UnknownFrames(lambda t, d: events.append((t, d)))
    for k in range(2500):  # 1 kHz of trace time for 2.5 s, two identifiers
        counter.count(0x0, k * 1_000_000)
        if k % 10 == 0:
            counter.count(0x1234, k * 1_000_000)
    counter.flush(2_500_000_000)
    by_id: dict[str, list[dict[str, object]]] = {}
    for _, d in events:
        by_id.setdefault(str(d["id"]), []).append(d)
    assert sum(int(d["frames"]) for d in by_id["00000000"]) == 2500
    assert sum(int(d["frames"]) for d in by_id["00001234"]) == 250
    assert len(by_id["00000000"]) == 4  # at 0, 1 and 2 s, and what was left at the end
    times = [t for t, d in events if d["id"] == "00000000"]
    assert all(b - a >= rt.UNKNOWN_EVENT_EVERY_NS for a, b in itertools.pairwise(times[:-1]))


def test_a_flood_in_a_run_is_counted_per_identifier(tmp_path: Path) -> None:
    scenario = with_overrides(load_scenario("pulsed"), duration_s=1.5)
    scenario = with_faults(
        scenario, ['rogue = [{ kind = "flood", start_s = 0.3, stop_s = 1.2, rate_hz = 2000 }]']
    )
    out = tmp_path / "flood.mcap"
    result = launcher.run(
        scenario, BusConfig(interface="virtual"), out, show_progress=False, say=lambda *a: None
    )
    injected = int(result.rogue["frames_sent"]["flood"])
    assert injected > 1000
    events = [d for _, _, d in TraceReader(out).messages([EVENTS_TOPIC])]
    unknown = [e for e in events if e["kind"] == "unknown_frames"]
    assert not [
        e for e in events if e["kind"] == "frame_dropped" and e["detail"]["reason"] == "unknown_id"
    ]
    meta = TraceReader(out).metadata()
    for node in ("bridge", "controller"):
        summary = json.loads(meta[f"{node}_summary"]["json"])
        counted = summary["frames_dropped"]["unknown_id"]
        assert counted == injected, (node, counted, injected)
    # both nodes: one event at once, at most one a second after, one at the end
    assert 2 <= len(unknown) <= 6, unknown
    assert sum(int(e["detail"]["frames"]) for e in unknown) == 2 * injected


def test_realtime_command_lines_ask_for_sched_fifo_unless_told_not_to() -> None:
    import argparse

    from can_bridge.__main__ import add_arguments as bridge_arguments
    from controller.__main__ import add_arguments as controller_arguments

    parsers = []
    for add in (bridge_arguments, controller_arguments):
        parsers.append(argparse.ArgumentParser())
        add(parsers[-1])
    for parser in parsers:
        assert parser.parse_args([]).rt_priority == rt.DEFAULT_RT_PRIORITY == 80
        assert parser.parse_args(["--rt-priority", "0"]).rt_priority is None
        assert parser.parse_args(["--rt-priority", "50"]).rt_priority == 50
        with pytest.raises(SystemExit):
            parser.parse_args(["--rt-priority", "100"])
