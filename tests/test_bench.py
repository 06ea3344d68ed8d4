"""`hilcan bench --quick` runs and writes valid JSON (figures are for bench/, not tests)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.slow
def test_bench_quick_runs_and_writes_json(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "hilcan", "bench", "--quick", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = json.loads((tmp_path / "bench.json").read_text())
    assert data["quick"] is True
    for key in (
        "fmu_step",
        "loop_cycles_per_s",
        "hot_path_us",
        "recording",
        "realtime",
        "bus_load",
        "growth",
        "machine",
    ):
        assert key in data, key
    assert data["loop_cycles_per_s"]["a_direct_calls"] > 0
    one = data["recording"]["one_thread"]  # each setting alternated, traced and untraced
    assert len(one["cycles_per_s"]["traced"]) == len(one["cycles_per_s"]["untraced"]) == 2
    assert 0.5 < one["trace_slowdown_median"] < 5.0
    assert "== MCAP recording (lockstep; 2 alternated rounds of each)" in proc.stdout
    assert "== lockstep closed loop" in proc.stdout


def test_two_processes_are_set_beside_the_direct_cycle_plus_a_round_trip() -> None:
    from bench.__main__ import over_transport

    rates = {"a_direct_calls": 50_000.0, "c_two_processes_udp_multicast": 5_000.0}
    ping = {"udp_multicast_two_processes": {"round_trip_p50_us": 80.0}}
    o = over_transport(rates, ping)
    assert o is not None
    # 20 µs of work + 80 µs of transport: 5× the direct loop at best; 200 µs is twice that
    assert math.isclose(o["floor_ratio_to_direct"], 5.0)
    assert math.isclose(o["ratio_to_floor"], 2.0)
    assert over_transport(rates, {"udp_multicast_two_processes": {"error": "no netns"}}) is None
    assert over_transport({**rates, "c_two_processes_udp_multicast": None}, ping) is None


def test_bench_only_fuzz_counts_every_injected_bad_frame(tmp_path: Path) -> None:
    """`hilcan bench --only fuzz`: 10^4 random frames into a running loop, no crash, and each
    node's counted drops equal the bad frames injected, reason by reason."""
    cmd = ["bench", "--only", "fuzz", "--frames", "10000", "--out", str(tmp_path)]
    proc = subprocess.run(
        [sys.executable, "-m", "hilcan", *cmd],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads((tmp_path / "fuzz.json").read_text())
    assert r["crashes"] == 0
    assert r["frames_injected"] == 10000
    assert set(r["by_kind"]) == {"noise", "protocol_id", "corrupted_live", "corrupted_valid"}
    for node in ("bridge", "controller"):
        n = r["nodes"][node]
        assert n["bad_frames_injected"] > 0
        assert n["drops_counted"] == n["bad_frames_injected"]
        assert n["counted_by_reason"] == n["injected_by_reason"]
        assert n["bad_frames_injected"] + n["not_ours_injected"] == 10000
    assert r["nodes"]["bridge"]["stats"]["commands_late"] == 0  # the loop kept going
    assert r["counting_holds"] is True
    assert "== fuzz" in proc.stdout
    assert not (tmp_path / "bench.json").exists()  # the default sections did not run


def test_soak_figures_are_produced_and_finite() -> None:
    from bench.soak import run_soak

    r = run_soak(1500, samples=10)
    assert r["errors"] == []
    assert r["cycles"] == 1500
    assert len(r["samples"]) >= 10
    for key in ("rss_kb", "open_fds", "python_objects"):
        for figure in ("start", "end", "max", "growth_per_1e5_cycles"):
            assert math.isfinite(r[key][figure]), (key, figure)
    assert r["rss_kb"]["start"] > 0
    assert r["open_fds"]["start"] > 0
    assert r["trace_bytes"]["bridge"] > 0
    assert r["trace_bytes"]["controller"] > 0
    assert r["merged"]["bytes"] > 0
    assert isinstance(r["rss_flat"], bool)
    assert isinstance(r["fds_flat"], bool)


def test_cyclictest_histogram_percentiles_are_read_from_its_output() -> None:
    from bench.floor import HIST_MAX_US, parse_histogram

    # 90 samples at 10 µs, 9 at 50 µs, 1 overflow past the histogram (max 30 ms)
    lines = ["# Histogram", "000010 000090", "000050 000009", "# Total: 000000099"]
    text = "\n".join([*lines, "# Max Latencies: 30000", "# Histogram Overflows: 00001"])
    r = parse_histogram(text)
    assert r["samples"] == 100
    assert r["p50_us"] == 10
    assert r["p99_us"] == 50
    assert r["p999_us"] == HIST_MAX_US  # the overflow: above the histogram's range
    assert r["max_us"] == 30000
    assert r["overflows"] == 1
    assert "late" not in r
    late = parse_histogram(text, (9, 10, 49, 50))["late"]
    assert late == {"9": 100, "10": 10, "49": 10, "50": 1}  # later than: the overflow too
    with pytest.raises(ValueError, match="no histogram"):
        parse_histogram("T: 0 ( 1) P:80 I:1000 C: 0")


def test_the_realtime_section_counts_the_floors_own_misses_beside_ours(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Beside each rate's run, cyclictest's wake-ups later than a cycle's slack (the period
    less the run's latency p50) and than the period: the misses the machine makes alone."""
    import bench.__main__ as bench_main
    from bench import floor, sections

    histogram = "000020 000990\n000800 000007\n001500 000002\n# Histogram Overflows: 00001"
    asked: list[tuple[int, tuple[int, ...]]] = []

    def fake_cyclictest(
        interval_us: int, duration_s: float, priority: int = 80, late_after_us: tuple = ()
    ) -> dict[str, object]:
        asked.append((interval_us, tuple(late_after_us)))
        return floor.parse_histogram(histogram, late_after_us) | {"command": "-i 1000"}

    def fake_realtime(rate_hz: float, duration_s: float, rt_priority: int | None) -> dict:
        return {"latency_p50": 0.25, "lateness_p99": 0.02, "deadline_misses": 5, "cycles": 1000}

    monkeypatch.setattr(floor, "cyclictest", fake_cyclictest)
    monkeypatch.setattr(sections, "realtime", fake_realtime)
    (rt,) = bench_main.realtime_beside_floor((1000.0,), 1.0, None)
    assert asked == [(1000, (750, 1000))]
    assert rt["cyclictest_slack_us"] == 750
    assert rt["cyclictest_later_than_slack"] == 10  # 7 at 800 µs, 2 at 1.5 ms, 1 overflow
    assert rt["cyclictest_later_than_period"] == 3
    bench_main.print_realtime([rt])
    shown = capsys.readouterr().out
    assert "the floor's own misses: 10 of 1000 wake-ups (1.0000 %)" in shown
    assert "ours: 5 of 1000 cycles" in shown
    assert "not measured" not in shown
    del rt["cyclictest_later_than_slack"]  # a floor without the counts: its figures alone
    bench_main.print_realtime([rt, {"cyclictest": {"skipped": "cyclictest not installed"}}])
    shown = capsys.readouterr().out
    assert "floor (cyclictest -i 1000)" in shown
    assert "own misses" not in shown
    assert "not measured" not in shown
    assert "floor: cyclictest not installed" in shown


def test_cyclictest_floor_runs_here_or_says_why() -> None:
    import shutil

    from bench.floor import cyclictest

    r = cyclictest(1000, 0.5)
    if shutil.which("cyclictest") is None:
        assert "rt-tests" in r["skipped"]
        return
    if "skipped" in r:  # installed but refused (e.g. no SCHED_FIFO): the reason is given
        assert r["skipped"].startswith("cyclictest")
        return
    assert r["samples"] == 500
    assert 0 <= r["p50_us"] <= r["p99_us"] <= r["p999_us"] <= max(r["max_us"], r["p999_us"])


def test_profile_times_each_operation_where_it_runs_and_unwraps_after() -> None:
    """`hilcan bench --only profile`'s loop section: both nodes' operations are timed on their
    own threads, the trace's calls only when traced, and every wrapper is gone afterwards."""
    from bench.profile_ops import loop_profile
    from can_bridge.protocol import codec
    from can_bridge.trace import TraceWriter

    before = (codec.Sender.encode, codec.Receiver.check, TraceWriter.frame, TraceWriter.__init__)
    r = loop_profile(0.3, 1)
    after = (codec.Sender.encode, codec.Receiver.check, TraceWriter.frame, TraceWriter.__init__)
    assert after == before
    for kind in ("untraced", "traced"):
        ops = r[kind]["us_per_cycle"]
        for node in ("bridge", "controller"):
            assert ops[node]["encode wall"] > 0
            assert ops[node]["bus recv (incl. waiting) wall"] > 0
            assert ("trace calls wall" in ops[node]) == (kind == "traced")
        assert ops["bridge"]["FMU set + step + get wall"] > 0
        if kind == "traced":  # the compiled writer's calls too (bound on the instance)
            calls = r[kind]["calls_per_cycle"]
            assert calls["bridge"]["trace calls"] >= 4  # sensor set, truth, command, decoded
            assert calls["controller"]["trace calls"] >= 6  # 2 frames, 2 decoded, command, law
        assert ops["controller"]["control app step (law) wall"] > 0
        assert r[kind]["loop_cycles_per_s"] > 0
    assert r["traced"]["cpu_us_per_cycle"]["trace writer processes"] > 0
    assert r["untraced"]["cpu_us_per_cycle"]["trace writer processes"] == 0
