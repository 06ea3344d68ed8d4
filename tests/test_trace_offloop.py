"""The trace off the loop: bounded buffer, overflow counted, flat memory, wall-clock anchor."""

from __future__ import annotations

import subprocess
import sys
import time
import tracemalloc
from collections.abc import Iterator
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType

from can_bridge.bus import BusConfig
from can_bridge.trace import (
    CLOCK_METADATA,
    EVENTS_TOPIC,
    FRAMES_TOPIC,
    TRACE_METADATA,
    TRUTH_TOPIC,
    TraceReader,
    TraceWriter,
    merge,
)
from can_bridge.trace._mcapwrite import McapStream
from can_bridge.trace.export import compare
from hilcan import launcher
from hilcan.errors import TraceError
from hilcan.scenario import load_scenario, with_overrides


@pytest.fixture
def gil_held() -> Iterator[None]:
    """A switch interval of 10 s: a thread that never blocks keeps the GIL, so the writer
    thread cannot run while the test fills the buffer (the buffer's behaviour when the
    writer is slower than the loop, made deterministic)."""
    before = sys.getswitchinterval()
    sys.setswitchinterval(10.0)
    try:
        yield
    finally:
        sys.setswitchinterval(before)


def test_a_full_buffer_drops_counts_and_says_so_in_the_trace(tmp_path: Path, gil_held) -> None:
    path = tmp_path / "drop.mcap"
    n, capacity = 2000, 100
    with TraceWriter(path, buffer_records=capacity, overflow="drop") as trace:
        t0 = time.perf_counter()
        for k in range(n):
            trace.frame(k, 0x100, k.to_bytes(2, "little"), "tx", "bridge")
            trace.record(k, TRUTH_TOPIC, {"k": k})
        elapsed = time.perf_counter() - t0
        dropped = trace.dropped
        assert trace.dropped_total == sum(dropped.values())
        assert set(dropped) == {FRAMES_TOPIC, TRUTH_TOPIC}
        # the loop never waited: 2 n calls without the writer running at all
        assert trace.backlog <= capacity + 2  # + the two channel registrations
    reader = TraceReader(path)
    counts = reader.topics()
    assert counts[FRAMES_TOPIC] == n - dropped[FRAMES_TOPIC]
    assert counts[TRUTH_TOPIC] == n - dropped[TRUTH_TOPIC]
    assert counts[FRAMES_TOPIC] < n
    frames = [
        int.from_bytes(bytes(m["data"]), "little") for _, _, m in reader.messages([FRAMES_TOPIC])
    ]
    assert frames == sorted(frames), "what is kept stays in order"
    events = [m for _, _, m in reader.messages([EVENTS_TOPIC]) if m["kind"] == "trace_overflow"]
    assert sum(e["detail"]["dropped"].get(FRAMES_TOPIC, 0) for e in events) == dropped[FRAMES_TOPIC]
    assert events[-1]["detail"]["dropped_total"] == sum(dropped.values())
    notes = reader.metadata()[TRACE_METADATA]
    assert int(notes["dropped_total"]) == sum(dropped.values())
    assert int(notes[f"dropped {TRUTH_TOPIC}"]) == dropped[TRUTH_TOPIC]
    assert elapsed < 1.0, elapsed


def test_a_full_buffer_blocks_in_lockstep_and_keeps_every_record(tmp_path: Path, gil_held) -> None:
    path = tmp_path / "block.mcap"
    n = 3000
    with TraceWriter(path, buffer_records=50, overflow="block") as trace:
        for k in range(n):
            trace.record(k * 1000, TRUTH_TOPIC, {"k": k, "x": 0.5 * k})
        assert trace.dropped == {}
    _, ks = TraceReader(path).series(TRUTH_TOPIC, "k")
    assert list(ks) == list(range(n))
    assert TRACE_METADATA not in TraceReader(path).metadata()


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_a_full_disk_is_a_trace_error_naming_the_file() -> None:
    with pytest.raises(TraceError, match="/dev/full: cannot write trace file"):
        TraceWriter("/dev/full")


def test_the_loop_side_copies_what_it_is_given(tmp_path: Path) -> None:
    """A caller may reuse its dict and bytearray after the call returns."""
    path = tmp_path / "copy.mcap"
    values = {"a": 1.0}
    data = bytearray(b"\x01")
    with TraceWriter(path, flush_interval_s=10.0) as trace:  # the writer runs at close
        for k in range(5):
            values["a"], data[0] = float(k), k
            trace.record(k, TRUTH_TOPIC, values)
            trace.frame(k, 0x1, data, "tx", "n")
    reader = TraceReader(path)
    assert list(reader.series(TRUTH_TOPIC, "a")[1]) == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert [m["data"] for _, _, m in reader.messages([FRAMES_TOPIC])] == [[k] for k in range(5)]


def test_clocks_anchor_receive_absolute(tmp_path: Path) -> None:
    anchor = 1_790_000_000_000_000_000
    with TraceWriter(tmp_path / "p.mcap", anchor_ns=anchor) as trace:
        trace.event(5_000, "tick")
    before = time.time_ns()
    with TraceWriter(tmp_path / "r.mcap", clock="receive") as trace:
        trace.event(7_000, "tick")
    after = time.time_ns()
    with TraceWriter(tmp_path / "a.mcap", clock="absolute") as trace:
        trace.event(9_000, "tick")
    times = {}
    for name in ("p", "r", "a"):
        with open(tmp_path / f"{name}.mcap", "rb") as f:
            ((_, _, message),) = make_reader(f).iter_messages()
            times[name] = (message.log_time, message.publish_time)
        ((_, t, _),) = TraceReader(tmp_path / f"{name}.mcap").messages()
        assert t == times[name][1], "the reader gives plant (publish) time"
    assert times["p"] == (anchor + 5_000, 5_000)
    assert before <= times["r"][0] <= after
    assert times["r"][1] == 7_000
    assert times["a"] == (9_000, 9_000)
    assert TraceReader(tmp_path / "r.mcap").metadata()[CLOCK_METADATA]["log_time"] == "receive"


def test_merge_puts_lockstep_inputs_on_one_anchor(tmp_path: Path) -> None:
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    with TraceWriter(a, anchor_ns=10**18) as trace:
        trace.event(100, "a")
    with TraceWriter(b, anchor_ns=10**18 + 5_000) as trace:
        trace.event(50, "b")
    merge([a, b], tmp_path / "m.mcap")
    with open(tmp_path / "m.mcap", "rb") as f:
        reader = make_reader(f)
        clocks = [m for m in reader.iter_metadata() if m.name == CLOCK_METADATA]
        assert len(clocks) == 1
        assert clocks[0].metadata["anchor_ns"] == str(10**18)
        got = [(m.log_time, m.publish_time) for _, _, m in reader.iter_messages()]
    assert got == [(10**18 + 50, 50), (10**18 + 100, 100)], "ordered by plant time"


def test_chunk_indexes_do_not_stay_in_memory(tmp_path: Path) -> None:
    """One chunk per message: the writer's memory after 9,000 more chunks grows by far less
    than the ~1 kB per chunk mcap's own Writer keeps."""
    path = tmp_path / "many.mcap"
    payload = b'{"x":1}'
    with open(path, "wb") as f:
        stream = McapStream(f, path, CompressionType.LZ4, 1 << 20)
        stream.start("", "test")
        stream.schema(1, "s", "jsonschema", b"{}")
        for channel in (1, 2, 3):
            stream.channel(channel, f"/t{channel}", "json", 1)

        def chunks(start: int, n: int) -> None:
            for k in range(start, start + n):
                for channel in (1, 2, 3):
                    stream.message(channel, k, k, payload)
                stream.close_chunk()

        chunks(0, 1000)
        tracemalloc.start()
        base, _ = tracemalloc.get_traced_memory()
        chunks(1000, 9000)
        grown, _ = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        stream.finish()
    assert grown - base < 64 * 1024, f"{(grown - base) / 1024:.0f} kB for 9,000 chunks"
    leftovers = [p.name for p in tmp_path.iterdir() if p.name != path.name]
    assert leftovers == [], "the spilled index file is gone"
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None
        assert len(summary.chunk_indexes) == 10_000
        assert summary.statistics.message_count == 30_000
        assert summary.statistics.channel_message_counts == {1: 10_000, 2: 10_000, 3: 10_000}
        assert sum(1 for _ in reader.iter_messages(topics=["/t2"])) == 10_000


@pytest.mark.parametrize(
    ("given", "written"),
    [
        (CompressionType.ZSTD, "zstd"),
        ("zstd", "zstd"),
        ("ZSTD", "zstd"),
        ("lz4", "lz4"),
        (CompressionType.LZ4, "lz4"),
        ("none", ""),
        (CompressionType.NONE, ""),
    ],
)
def test_the_chunk_compression_is_named_in_either_case(
    tmp_path: Path, given: object, written: str
) -> None:
    """mcap's CompressionType or its name, upper or lower case, is the compression the chunks
    get (a lowercase "zstd" used to write them uncompressed)."""
    path = tmp_path / "c.mcap"
    with open(path, "wb") as f:
        stream = McapStream(f, path, given, 1 << 20)  # type: ignore[arg-type]
        stream.start("", "test")
        stream.schema(1, "s", "jsonschema", b"{}")
        stream.channel(1, "/t", "json", 1)
        for k in range(50):
            stream.message(1, k, k, b'{"x":1}' * 20)
        stream.finish()
    with open(path, "rb") as f:
        summary = make_reader(f, validate_crcs=True).get_summary()
    assert summary is not None
    assert {index.compression for index in summary.chunk_indexes} == {written}


def test_an_unknown_chunk_compression_is_an_error_naming_the_file(tmp_path: Path) -> None:
    path = tmp_path / "c.mcap"
    with open(path, "wb") as f, pytest.raises(ValueError, match=r"c\.mcap.*'brotli'"):
        McapStream(f, path, "brotli", 1 << 20)


def short(name: str, duration_s: float) -> object:
    return with_overrides(load_scenario(name), duration_s=duration_s)


def test_two_lockstep_runs_compare_identical_although_their_anchors_differ(
    tmp_path: Path,
) -> None:
    scenario = short("pulsed", 1.0)
    paths = []
    for name in ("a", "b"):
        paths.append(tmp_path / f"{name}.mcap")
        launcher.run(
            scenario,
            BusConfig(interface="virtual"),
            paths[-1],
            show_progress=False,
            say=lambda *a: None,
        )
    a, b = (TraceReader(p) for p in paths)
    assert a.clock is not None
    assert b.clock is not None
    assert a.clock.log_time == "plant"
    assert a.clock.anchor_ns != b.clock.anchor_ns
    year = time.gmtime(a.clock.anchor_ns / 1e9).tm_year
    assert year == time.gmtime().tm_year, "log time shows the run's date, not 1970"
    diffs, _ = compare(a, b)
    assert diffs
    assert all(d.max_abs == 0.0 for d in diffs), [d for d in diffs if d.max_abs]
    for topic in a.topics():
        assert list(a.messages([topic])) == list(b.messages([topic])), topic
    cli = subprocess.run(
        [sys.executable, "-m", "hilcan", "trace", "compare", str(paths[0]), str(paths[1])],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert cli.returncode == 0, cli.stdout + cli.stderr
    assert f"0 of {len(diffs)} signals differ" in cli.stdout
    with open(paths[0], "rb") as f:
        for _, _, message in make_reader(f).iter_messages():
            assert message.log_time == a.clock.anchor_ns + message.publish_time


KILLED_NODE = """
import sys, time
from can_bridge.trace import TraceWriter
trace = TraceWriter(sys.argv[1], writer="process")
trace.metadata("run", {"node": "child"})
for k in range(200):
    trace.frame(k * 1000, 0x100, k.to_bytes(4, "little"), "tx", "child")
trace.flush()
print("ready", flush=True)
k = 200
while True:
    trace.frame(k * 1000, 0x100, k.to_bytes(4, "little"), "tx", "child")
    k += 1
    time.sleep(0.0002)
"""


def test_a_killed_node_leaves_a_complete_trace_with_a_writer_process(tmp_path: Path) -> None:
    """The writer process sees its input end and finishes the file: nothing to recover."""
    path = tmp_path / "killed.mcap"
    child = subprocess.Popen(
        [sys.executable, "-c", KILLED_NODE, str(path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "ready"
        time.sleep(0.3)
        child.kill()
    finally:
        child.wait(timeout=10)
        if child.stdout is not None:
            child.stdout.close()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            reader = TraceReader(path)  # raises while the writer process is still finishing
            break
        except TraceError:
            time.sleep(0.1)
    else:
        pytest.fail("the writer process did not finish the file")
    frames = [int.from_bytes(bytes(m["data"]), "little") for _, _, m in reader.messages()]
    assert frames == list(range(len(frames)))
    assert len(frames) > 200
    assert reader.metadata()["run"] == {"node": "child"}


def test_the_writer_process_writes_what_the_thread_writes(tmp_path: Path) -> None:
    contents = []
    for writer in ("thread", "process"):
        path = tmp_path / f"{writer}.mcap"
        with TraceWriter(path, writer=writer, anchor_ns=10**18) as trace:
            trace.metadata("run", {"k": "v"})
            trace.attach("a.txt", b"attached", "text/plain")
            for k in range(500):
                trace.frame(k, 0x18FF0102, bytes([k % 256, 1]), "rx", "bridge")
                trace.record(k, TRUTH_TOPIC, {"x": 0.25 * k, "ok": k % 2 == 0, "s": "a"})
                trace.signals(k, "Sensors", {"a": float(k), "b": k})
                if k == 7:
                    trace.event(k, "safe_state", {"why": float("nan")})
            trace.record(600, TRUTH_TOPIC, {"x": 1.0, "ok": "no", "s": "a"})
            with pytest.raises(TraceError, match="declared boolean"):
                trace.flush()
            assert trace.rejected == {TRUTH_TOPIC: 1}
        reader = TraceReader(path)
        with open(path, "rb") as f:
            raw = [
                (m.log_time, m.publish_time, m.data) for _, _, m in make_reader(f).iter_messages()
            ]
        contents.append((reader.topics(), reader.metadata(), raw, reader.attachments()))
    assert contents[0] == contents[1]


def test_wait_ready_returns_once_the_writer_process_has_started(tmp_path: Path) -> None:
    with TraceWriter(tmp_path / "a.mcap", writer="process") as trace:
        assert trace.wait_ready()
        assert trace.wait_ready(timeout_s=0.0)  # said once: known from then on
    with TraceWriter(tmp_path / "b.mcap", writer="process") as trace:
        trace.flush()  # its reply comes after the start's: the flush reads past it
        assert trace.wait_ready(timeout_s=0.0)
    with TraceWriter(tmp_path / "c.mcap", writer="thread") as trace:
        assert trace.wait_ready(timeout_s=0.0)  # no process to wait for


def test_a_batch_larger_than_the_pipe_reaches_the_writer_process_whole() -> None:
    """The batch to the writer process goes in one writev; one larger than the pipe holds
    (here the default 64 KiB, the reader slow to start) still arrives whole and in order."""
    import os
    import threading

    from can_bridge.trace.writer import _write_all

    read_fd, write_fd = os.pipe()
    head, data = b"HEAD", bytes(range(256)) * 1024  # 256 KiB behind a 4-byte head
    got = bytearray()

    def reader() -> None:
        time.sleep(0.05)  # the writer fills the pipe and waits
        while chunk := os.read(read_fd, 1 << 16):
            got.extend(chunk)

    t = threading.Thread(target=reader)
    t.start()
    try:
        _write_all(write_fd, head, data)
    finally:
        os.close(write_fd)
        t.join(10)
        os.close(read_fd)
    assert bytes(got) == head + data


def test_the_writer_process_runs_this_code_from_any_working_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A folder named can_bridge where the run starts (another checkout, a user's own
    module) is not what the writer process imports: it runs the parent's package."""
    shadow = tmp_path / "can_bridge"
    shadow.mkdir()
    (shadow / "__init__.py").write_text("raise ImportError('the shadow package was imported')\n")
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "t.mcap"
    with TraceWriter(path, writer="process", anchor_ns=0) as trace:
        trace.record(1, "/x", {"v": 1.5})
    assert [m for _, _, m in TraceReader(path).messages()] == [
        {"timestamp": {"sec": 0, "nsec": 1}, "v": 1.5}
    ]
