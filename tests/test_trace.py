"""MCAP traces: round trip, third-party readability, crash recovery, merge, errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import plain_mcap
import pytest
from mcap.reader import make_reader

from can_bridge.trace import (
    CLOCK_METADATA,
    DEFAULT_FLUSH_INTERVAL_S,
    EVENTS_TOPIC,
    FRAMES_TOPIC,
    INTERNALS_TOPIC,
    TRUTH_TOPIC,
    TraceReader,
    TraceWriter,
    merge,
    recover,
)
from hilcan.errors import HilcanError, TraceError

DT_NS = 1_000_000  # 1 ms tick
N = 200
DBC_TEXT = b'VERSION ""\nBO_ 2365587970 Sensors: 8 Bridge\n'
SCENARIO_TEXT = b'[scenario]\nname = "dig"\n'

# A SIGKILL loses at most one flush interval of data plus scheduling jitter; the slack keeps
# the test honest on a loaded machine without hiding a writer that never flushes (1 MiB chunks).
LOSS_BOUND_NS = int(DEFAULT_FLUSH_INTERVAL_S * 1e9) + 100_000_000


def write_sample(path: Path, *, t0_ns: int = 0, node: str = "bridge", flush_every: int = 0) -> None:
    """A trace with every kind of record; values are functions of the tick k.

    ``flush_every`` > 0 closes a chunk every that many ticks (and turns the timer off).
    """
    with TraceWriter(path, flush_interval_s=0 if flush_every else 0.05) as trace:
        trace.metadata("run", {"scenario": "dig", "fmu_guid": "{1234}"})
        trace.attach("excavator.dbc", DBC_TEXT, "text/plain")
        trace.attach("dig.toml", SCENARIO_TEXT, "application/toml")
        for k in range(N):
            t = t0_ns + k * DT_NS
            trace.frame(t, 0x18FF0102, bytes([k % 256, 0xAB, 0, 255]), "tx", node)
            trace.frame(t + 1, 0x123, b"", "rx", node, extended=False)
            trace.signals(t, "Sensors", {"boom_angle_rad": 0.001 * k, "counter": k % 16})
            trace.record(t, TRUTH_TOPIC, {"q_boom_rad": 0.5 * k, "contact": k % 2 == 0})
            trace.record(t, INTERNALS_TOPIC, {"u": -k, "state": "ok" if k < 150 else "fault"})
            if k == 150:
                trace.event(t, "safe_state", {"reason": "timeout", "missed": 3})
            if flush_every and k % flush_every == flush_every - 1:
                trace.flush()


def check_schema(value: Any, schema: dict[str, Any], where: str = "$") -> None:
    """A small JSON Schema check: type, required, properties, items, enum, min/max."""
    kind = schema.get("type")
    types = {
        "object": dict,
        "array": list,
        "string": str,
        "boolean": bool,
        "integer": int,
        "number": (int, float),
    }
    if kind is not None:
        assert isinstance(value, types[kind]), f"{where}: {value!r} is not {kind}"
        if kind in ("integer", "number"):
            assert not isinstance(value, bool), f"{where}: boolean where {kind} expected"
    if "enum" in schema:
        assert value in schema["enum"], f"{where}: {value!r} not in {schema['enum']}"
    if "minimum" in schema:
        assert value >= schema["minimum"], where
    if "maximum" in schema:
        assert value <= schema["maximum"], where
    if kind == "object":
        for name in schema.get("required", []):
            assert name in value, f"{where}: required field {name!r} missing"
        for name, sub in schema.get("properties", {}).items():
            if name in value:
                check_schema(value[name], sub, f"{where}.{name}")
    if kind == "array":
        assert len(value) <= schema.get("maxItems", len(value)), where
        for i, item in enumerate(value):
            check_schema(item, schema.get("items", {}), f"{where}[{i}]")


@pytest.fixture
def sample(tmp_path: Path) -> Path:
    path = tmp_path / "run.mcap"
    write_sample(path)
    return path


def test_round_trip_through_trace_reader(sample: Path) -> None:
    trace = TraceReader(sample)
    assert trace.topics() == {
        "/can/decoded/Sensors": N,
        FRAMES_TOPIC: 2 * N,
        INTERNALS_TOPIC: N,
        TRUTH_TOPIC: N,
        EVENTS_TOPIC: 1,
    }
    frames = list(trace.messages([FRAMES_TOPIC]))
    topic, t, first = frames[0]
    assert (topic, t) == (FRAMES_TOPIC, 0)
    assert first["id"] == 0x18FF0102
    assert first["extended"] is True
    assert first["data"] == [0, 0xAB, 0, 255]
    assert first["dlc"] == 4
    assert (first["direction"], first["node"]) == ("tx", "bridge")
    assert frames[1][2] == {
        "timestamp": {"sec": 0, "nsec": 1},
        "id": 0x123,
        "extended": False,
        "dlc": 0,
        "data": [],
        "direction": "rx",
        "node": "bridge",
    }
    times = [t for _, t, _ in trace.messages()]
    assert times == sorted(times)

    t_s, angle = trace.series("/can/decoded/Sensors", "boom_angle_rad")
    np.testing.assert_array_equal(t_s, np.arange(N) * DT_NS / 1e9)
    np.testing.assert_allclose(angle, 0.001 * np.arange(N))
    _, byte0 = trace.series(FRAMES_TOPIC, "data[0]")
    np.testing.assert_array_equal(byte0[::2], np.arange(N) % 256)
    _, contact = trace.series(TRUTH_TOPIC, "contact")
    np.testing.assert_array_equal(contact, (np.arange(N) % 2 == 0).astype(float))
    _, state = trace.series(INTERNALS_TOPIC, "state")
    assert list(state[148:152]) == ["ok", "ok", "fault", "fault"]

    ((_, t_event, event),) = trace.messages([EVENTS_TOPIC])
    assert t_event == 150 * DT_NS
    assert event["kind"] == "safe_state"
    assert event["detail"] == {"reason": "timeout", "missed": 3}

    metadata = trace.metadata()
    clock = metadata.pop(CLOCK_METADATA)
    assert metadata == {"run": {"scenario": "dig", "fmu_guid": "{1234}"}}
    assert clock["log_time"] == "plant"
    assert clock["publish_time"] == "plant"
    assert trace.clock is not None
    assert trace.clock.anchor_ns == int(clock["anchor_ns"])
    assert clock["anchor_utc"].startswith(str(time.gmtime(trace.clock.anchor_ns / 1e9).tm_year))
    attachments = trace.attachments()
    assert attachments["excavator.dbc"].data == DBC_TEXT
    assert attachments["dig.toml"].media_type == "application/toml"


def test_plain_mcap_reader_decodes_every_message_by_its_schema(sample: Path) -> None:
    """The mcap library (with mcap-protobuf-support for the protobuf channels, as Foxglove
    reads them) decodes every message; each matches the JSON schema of its topic's JSON
    form (for a protobuf channel: the schema hilcan would write for it in JSON)."""
    from google.protobuf import descriptor_pb2

    from can_bridge.trace import _proto, _schema

    try:
        import jsonschema  # not a dependency; used when present
    except ImportError:
        jsonschema = None
    with open(sample, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None
        assert summary.statistics is not None
        assert summary.statistics.message_count == 5 * N + 1
        assert summary.chunk_indexes, "no chunk index"
        assert all(index.message_index_offsets for index in summary.chunk_indexes)
        assert {index.compression for index in summary.chunk_indexes} <= {"zstd", "lz4"}
        encodings = {c.topic: c.message_encoding for c in summary.channels.values()}
        # the hot channels are protobuf; the events' free-form detail stays JSON
        assert encodings == {
            FRAMES_TOPIC: "protobuf",
            TRUTH_TOPIC: "protobuf",
            INTERNALS_TOPIC: "protobuf",
            "/can/decoded/Sensors": "protobuf",
            EVENTS_TOPIC: "json",
        }
        assert len(summary.attachment_indexes) == 2
        assert len(summary.metadata_indexes) == 2  # "run" and the clock
        assert reader.get_header().library.startswith("hilcan ")
        (clock,) = (m for m in reader.iter_metadata() if m.name == CLOCK_METADATA)
        anchor = int(clock.metadata["anchor_ns"])
        assert abs(anchor - time.time_ns()) < 600e9, "the anchor is the wall clock at start"
    schemas: dict[int, dict[str, Any]] = {}
    count = 0
    for schema, channel, message, decoded in plain_mcap.messages(sample):
        assert schema is not None, channel.topic
        if schema.id not in schemas:
            if schema.encoding == "protobuf":
                files = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
                names = [f.name for f in files.file]
                assert "google/protobuf/timestamp.proto" in names, names
                fields = _proto.record_fields(schema.name, schema.data)
                schemas[schema.id] = (
                    _schema.FRAME_SCHEMA
                    if schema.name == "hilcan.CanFrame"
                    else _schema.record_schema(schema.name, fields or {})
                )
            else:
                assert schema.encoding == "jsonschema"
                schemas[schema.id] = json.loads(schema.data)
        json_schema = schemas[schema.id]
        check_schema(decoded, json_schema, channel.topic)
        if jsonschema is not None:
            jsonschema.validators.validator_for(json_schema)(json_schema).validate(decoded)
        stamp = decoded["timestamp"]
        # plant time in the payload and the publish time; log time = anchor + plant time
        assert stamp["sec"] * 1_000_000_000 + stamp["nsec"] == message.publish_time
        assert message.log_time == anchor + message.publish_time
        count += 1
    assert count == 5 * N + 1
    with open(sample, "rb") as f:
        reader = make_reader(f)
        assert {m.name for m in reader.iter_metadata()} == {"run", CLOCK_METADATA}
        assert {a.name for a in reader.iter_attachments()} == {"excavator.dbc", "dig.toml"}


def test_time_stamps_are_exact_integer_nanoseconds(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    t_ns = 1_700_000_000_123_456_789  # a Unix time: a float would lose the last digits
    with TraceWriter(path) as trace:
        trace.event(t_ns, "start")
        with pytest.raises(TraceError, match="integer nanoseconds"):
            trace.event(1.5e9, "float time")  # type: ignore[arg-type]
        with pytest.raises(TraceError, match="out of range"):
            trace.event(-1, "before the epoch")
    ((_, t, message),) = TraceReader(path).messages()
    assert t == t_ns
    assert message["timestamp"] == {"sec": 1_700_000_000, "nsec": 123_456_789}


def test_records_keep_their_schema_and_drop_non_finite(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    with TraceWriter(path) as trace:
        trace.record(0, TRUTH_TOPIC, {"x": 1.0, "n": 2}, schema={"x": "number", "n": "integer"})
        trace.record(1, TRUTH_TOPIC, {"x": float("nan"), "n": np.int64(3)})
        with pytest.raises(TraceError, match="missing"):
            trace.record(2, TRUTH_TOPIC, {"x": 1.0})
        # A value of the wrong type is rejected on the writer thread, never raised into the
        # loop; flush() reports it.
        trace.record(3, TRUTH_TOPIC, {"x": 1.0, "n": 2.5})
        with pytest.raises(TraceError, match="declared integer"):
            trace.flush()
        assert trace.rejected == {TRUTH_TOPIC: 1}
        with pytest.raises(TraceError, match="list"):
            trace.record(4, "/other", {"q": [1.0, 2.0]})
        with pytest.raises(TraceError, match="reserved"):
            trace.record(5, FRAMES_TOPIC, {"x": 1.0})
        with pytest.raises(TraceError, match="range"):
            trace.frame(6, 0x800, b"", "tx", "bridge", extended=False)
        with pytest.raises(TraceError, match="direction"):
            trace.frame(7, 0x100, b"", "up", "bridge")  # type: ignore[arg-type]
    trace_r = TraceReader(path)
    _, x = trace_r.series(TRUTH_TOPIC, "x")
    np.testing.assert_array_equal(x, [1.0, np.nan])
    _, n = trace_r.series(TRUTH_TOPIC, "n")
    np.testing.assert_array_equal(n, [2, 3])
    assert trace_r.topics() == {TRUTH_TOPIC: 2}
    with pytest.raises(TraceError, match="no field 'y'"):
        trace_r.series(TRUTH_TOPIC, "y")
    with pytest.raises(TraceError, match="no messages on topic"):
        trace_r.series("/nowhere", "x")


CHILD = textwrap.dedent(
    """
    import sys, time
    from can_bridge.trace import TraceWriter
    trace = TraceWriter(sys.argv[1])
    trace.metadata("run", {"node": "child"})
    print("ready", flush=True)
    k = 0
    while True:
        trace.frame(time.monotonic_ns(), 0x100, k.to_bytes(4, "little"), "tx", "child")
        k += 1
        time.sleep(0.0002)
    """
)


def test_sigkilled_writer_leaves_a_recoverable_file(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "ready"
        time.sleep(0.5)
        t_kill = time.monotonic_ns()
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.kill()
        child.wait(timeout=10)
        if child.stdout is not None:
            child.stdout.close()
    assert child.returncode == -signal.SIGKILL

    with pytest.raises(TraceError, match="truncated") as info:
        TraceReader(path)
    assert str(path) in str(info.value)
    assert "recover" in str(info.value)

    report = recover(path, tmp_path / "recovered.mcap")
    assert not report.complete
    assert report.output.exists()
    assert report.metadata_kept == 2  # "run" and the clock
    trace = TraceReader(report.output)
    frames = list(trace.messages([FRAMES_TOPIC]))
    assert len(frames) == report.messages_kept
    assert report.messages_kept > 100, report
    counters = [int.from_bytes(bytes(m["data"]), "little") for _, _, m in frames]
    assert counters == list(range(len(counters))), "the kept messages are not a prefix"
    loss_ns = t_kill - frames[-1][1]
    assert loss_ns < LOSS_BOUND_NS, f"lost the last {loss_ns / 1e6:.1f} ms: {report}"
    assert report.last_publish_time_ns == frames[-1][1]
    assert trace.clock is not None
    assert report.last_log_time_ns == trace.clock.anchor_ns + frames[-1][1]
    assert {k: v for k, v in trace.metadata().items() if k != CLOCK_METADATA} == {
        "run": {"node": "child"}
    }


def test_recover_at_every_cut_keeps_every_complete_chunk(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    with TraceWriter(path, flush_interval_s=0) as trace:
        trace.metadata("run", {"k": "v"})
        for k in range(60):
            trace.record(k * DT_NS, TRUTH_TOPIC, {"k": k})
            if k % 10 == 9:
                trace.flush()  # one chunk per ten messages
    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    chunk_ends = sorted(c.chunk_start_offset + c.chunk_length for c in summary.chunk_indexes)
    assert len(chunk_ends) == 6
    cut_path, out_path = tmp_path / "cut.mcap", tmp_path / "out.mcap"
    kept_before = 0
    cuts = sorted({*range(0, len(data), max(1, len(data) // 120)), *chunk_ends, len(data)})
    for cut in cuts:
        cut_path.write_bytes(data[:cut])
        report = recover(cut_path, out_path)
        expected_at_least = 10 * sum(end <= cut for end in chunk_ends)
        assert report.messages_kept >= expected_at_least, (cut, report)
        assert report.messages_kept >= kept_before, (cut, report)
        kept_before = report.messages_kept
        _, values = TraceReader(out_path).series(TRUTH_TOPIC, "k") if kept_before else (0, [])
        assert list(values) == list(range(report.messages_kept))
    assert report.complete
    assert report.messages_kept == 60


def test_merge_interleaves_by_time_and_deduplicates(tmp_path: Path) -> None:
    bridge, controller = tmp_path / "bridge.mcap", tmp_path / "controller.mcap"
    write_sample(bridge, node="bridge")
    write_sample(controller, t0_ns=DT_NS // 2, node="controller")
    with TraceWriter(tmp_path / "ties.mcap") as ties:
        ties.event(0, "tie")  # same log time as the bridge's first messages
    with TraceWriter(controller.with_name("extra.mcap")) as extra:
        extra.metadata("controller", {"law": "impedance"})
    out = tmp_path / "merged.mcap"
    report = merge(
        [bridge, controller, tmp_path / "ties.mcap", controller.with_name("extra.mcap")],
        out,
        extra_metadata={"launcher": {"version": "0.1.0"}},
    )
    assert report.messages == 2 * (5 * N + 1) + 1
    assert [i.messages for i in report.inputs] == [5 * N + 1, 5 * N + 1, 1, 0]
    assert report.recovered == ()
    assert report.warnings == ()
    trace = TraceReader(out)
    frames = [m for _, _, m in trace.messages([FRAMES_TOPIC]) if m["extended"]]
    assert [f["node"] for f in frames[:4]] == ["bridge", "controller", "bridge", "controller"]
    times = [t for _, t, _ in trace.messages()]
    assert times == sorted(times)
    at_zero = [(topic, m.get("node")) for topic, t, m in trace.messages() if t == 0]
    assert at_zero[-1] == (EVENTS_TOPIC, None), "a tie must keep input order"
    assert at_zero[0] == (FRAMES_TOPIC, "bridge")
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    topics = [c.topic for c in summary.channels.values()]
    assert sorted(topics) == sorted(set(topics)), "one channel per topic"
    assert len(summary.schemas) == len({s.data for s in summary.schemas.values()})
    assert set(trace.metadata()) == {"run", "controller", "launcher", CLOCK_METADATA}
    assert set(trace.attachments()) == {"excavator.dbc", "dig.toml"}


def test_merge_recovers_a_truncated_input(tmp_path: Path) -> None:
    good, cut = tmp_path / "good.mcap", tmp_path / "cut.mcap"
    write_sample(good)
    write_sample(cut, flush_every=20)
    data = cut.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    report = merge([good, cut, empty], tmp_path / "merged.mcap")
    assert [i.path for i in report.recovered] == [cut, empty]
    assert report.inputs[0].recovery is None
    partial = report.inputs[1]
    assert partial.recovery is not None
    assert 0 < partial.messages == partial.recovery.messages_kept < 5 * N + 1
    assert report.inputs[2].messages == 0
    assert TraceReader(report.output).topics()[FRAMES_TOPIC] > 2 * N


def test_errors_name_the_file(tmp_path: Path) -> None:
    missing = tmp_path / "missing.mcap"
    not_mcap = tmp_path / "notes.mcap"
    not_mcap.write_text("this is not an MCAP file\n" * 10)
    for call in (TraceReader, lambda p: recover(p, tmp_path / "o.mcap")):
        with pytest.raises(TraceError, match="no such trace file") as info:
            call(missing)
        assert str(missing) in str(info.value)
        with pytest.raises(TraceError, match="not an MCAP file") as info:
            call(not_mcap)
        assert str(not_mcap) in str(info.value)
    with pytest.raises(TraceError, match=str(not_mcap)):
        merge([not_mcap], tmp_path / "merged.mcap")
    assert not (tmp_path / "merged.mcap").exists()
    assert issubclass(TraceError, HilcanError)
    assert issubclass(TraceError, ValueError)
    with pytest.raises(TraceError, match="cannot create"):
        TraceWriter(tmp_path / "no" / "such" / "dir.mcap")


def test_writer_survives_an_exception_and_refuses_writes_after_close(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"

    def failing_run() -> TraceWriter:
        with TraceWriter(path) as trace:
            trace.event(1, "start")
            raise RuntimeError(trace)

    with pytest.raises(RuntimeError) as info:
        failing_run()
    trace = info.value.args[0]
    assert trace.closed
    assert TraceReader(path).topics() == {EVENTS_TOPIC: 1}
    with pytest.raises(TraceError, match="closed"):
        trace.event(2, "late")
