"""What ``hilcan run`` does outside its loop, made cheaper, gives what it gave.

The merge reads indexed inputs chunk by chunk into plain tuples; a reader takes some
channels' messages through the chunks' message indexes and decodes JSON objects with the
decoder's scanner. Each is checked here against the slow path it replaces: the same
files read through ``mcap``'s own reader (an unindexed copy, which the fast paths do not
read) and ``json.loads``. The trace writer process and the command line exit at once
when done (no interpreter shutdown to wait for, no last collection over every object).
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

import hilcan.cli
from can_bridge.trace import EVENTS_TOPIC, FRAMES_TOPIC, TraceReader, TraceWriter, _mcapread, merge
from can_bridge.trace.reader import _loads
from hilcan.summary import summarise

ROOT = Path(__file__).resolve().parent.parent
DT_NS = 3_333_333


def unindexed_copy(src: Path, dst: Path) -> Path:
    """The records of ``src`` (messages in file order, metadata, attachments) rewritten by
    mcap's writer without chunks or indexes: readers and the merge then take mcap's
    reader's path, not the fast one."""
    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f)
        header = reader.get_header()
        writer = Writer(out, use_chunking=False)  # metadata and attachment indexes only
        writer.start(profile=header.profile, library=header.library)
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(
                    schema.name, schema.encoding, schema.data
                )
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic,
                    channel.message_encoding,
                    schemas.get(channel.schema_id, 0),
                    channel.metadata,
                )
            writer.add_message(
                channels[channel.id],
                message.log_time,
                message.data,
                message.publish_time,
                message.sequence,
            )
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, dict(record.metadata))
        for a in reader.iter_attachments():
            writer.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        writer.finish()
    with open(dst, "rb") as f:
        assert not _mcapread.readable(make_reader(f).get_summary())
    return dst


def write_node(path: Path, node: str, anchor_ns: int, n: int = 400) -> Path:
    """A lockstep trace of several topics over several chunks, with ties within the file
    (frames and a record at one plant time) and across files (both start at plant time 0)."""
    with TraceWriter(path, anchor_ns=anchor_ns, chunk_size=4096, flush_interval_s=0) as trace:
        trace.metadata(node, {"law": "impedance", "node": node})
        trace.attach(f"{node}.toml", f"[{node}]\n".encode(), "application/toml")
        for k in range(n):
            t = k * DT_NS
            trace.frame(t, 0x18FF0100 + k % 3, bytes([k % 256, 1, 2]), "tx", node)
            trace.record(t, f"/{node}/state", {"k": k, "x_m": k * 1e-3, "ok": k % 2 == 0})
            if k % 7 == 0:
                trace.signals(t, "Sensors", {"extension_m": 0.47 + k * 1e-4})
            if k % 50 == 0:
                trace.event(t, "tick", {"k": k, "node": node})
    return path


@pytest.fixture
def nodes(tmp_path: Path) -> list[Path]:
    return [
        write_node(tmp_path / "bridge.mcap", "bridge", 1_800_000_000_000_000_000),
        write_node(tmp_path / "controller.mcap", "controller", 1_800_000_000_000_400_000, 390),
    ]


def test_merge_writes_the_bytes_the_merge_through_mcaps_reader_writes(
    nodes: list[Path], tmp_path: Path
) -> None:
    slow = [unindexed_copy(p, tmp_path / f"slow-{p.name}") for p in nodes]
    extra = {"run": {"bus": "virtual", "embedded": "true"}}
    fast_out, slow_out = tmp_path / "fast.mcap", tmp_path / "slow.mcap"
    fast = merge(nodes, fast_out, extra_metadata=extra)
    reference = merge(slow, slow_out, extra_metadata=extra)
    written = sum(sum(TraceReader(p).topics().values()) for p in nodes)
    assert fast.messages == reference.messages == written > 2 * 790
    assert [i.messages for i in fast.inputs] == [i.messages for i in reference.inputs]
    assert fast_out.read_bytes() == slow_out.read_bytes()
    # the order is log time (both re-anchored on the earlier anchor), ties in input order
    times = [(t, m.get("node")) for topic, t, m in TraceReader(fast_out).messages([FRAMES_TOPIC])]
    assert [node for t, node in times[:4]] == ["bridge", "controller", "bridge", "controller"]
    assert [t for t, _ in times] == sorted(t for t, _ in times)


def test_reading_some_topics_through_the_indexes_gives_what_mcaps_reader_gives(
    nodes: list[Path], tmp_path: Path
) -> None:
    trace = nodes[0]
    with open(trace, "rb") as f:
        assert len(make_reader(f).get_summary().chunk_indexes) > 10  # several chunks
    fast, slow = TraceReader(trace), TraceReader(unindexed_copy(trace, tmp_path / "slow.mcap"))
    decoded = next(t for t in fast.topics() if t.startswith("/can/decoded"))
    selections = [
        ["/bridge/state"],
        [EVENTS_TOPIC],
        [FRAMES_TOPIC, decoded],
        None,  # all, after some (the chunks are cached unpacked by then)
        [decoded],  # some, after all
        ["/no/such/topic"],
    ]
    for topics in selections:
        got = list(fast.messages(topics))
        assert got == list(slow.messages(topics)), topics
        assert got == list(fast.messages(topics)), f"{topics}: read again from the cache"
    assert len(list(fast.messages([decoded]))) == 58
    assert fast.series("/bridge/state", "x_m")[1].tolist() == [k * 1e-3 for k in range(400)]
    for field in ("k", "ok", "x_m", "timestamp.nsec"):
        for got, want in zip(
            fast.series("/bridge/state", field), slow.series("/bridge/state", field), strict=True
        ):
            assert got.tolist() == want.tolist(), field


def test_a_damaged_message_index_is_scanned_past(nodes: list[Path], tmp_path: Path) -> None:
    trace = nodes[0]
    with open(trace, "rb") as f:
        summary = make_reader(f).get_summary()
    first = min(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    channel, at = next(iter(first.message_index_offsets.items()))
    topic = summary.channels[channel].topic
    data = bytearray(trace.read_bytes())
    assert data[at] == 0x07  # a message index record: its first entry's offset past the chunk
    data[at + 1 + 8 + 2 + 4 + 8 : at + 1 + 8 + 2 + 4 + 16] = (2**40).to_bytes(8, "little")
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    want = list(TraceReader(unindexed_copy(trace, tmp_path / "slow.mcap")).messages([topic]))
    reader = TraceReader(damaged)
    assert list(reader.messages([topic])) == want
    assert list(reader.messages([topic])) == want  # again, from the cache


@pytest.mark.parametrize(
    "data",
    [
        b'{"a": 1, "b": [1.5, -0.0, 1e400, null, true], "c": {"d": "\\u00e9"}}',
        b'{"x":NaN,"y":Infinity}',
        b"{}",
        b' {"a": 1}',  # white space around: json.loads's own path
        b'{"a": 1}\n',
        b'\xef\xbb\xbf{"a": 1}',  # a UTF-8 byte order mark
        b'{"a": "\\ud800"}',  # a lone surrogate, as json.loads gives it
        b"[1, 2]",
        b'"text"',
    ],
)
def test_loads_gives_json_loads_value(data: bytes) -> None:
    got, want = _loads(data), json.loads(data)
    assert json.dumps(got) == json.dumps(want)
    assert type(got) is type(want)


@pytest.mark.parametrize(
    "data",
    [b'{"a": 1', b'{"a": 1}x', b'{"a": 1}{"b": 2}', b'{"a": "\xff"}', b"{", b"", b"{'a': 1}"],
)
def test_loads_raises_json_loads_error(data: bytes) -> None:
    got, want = _error(_loads, data), _error(json.loads, data)
    assert type(got) is type(want)
    assert str(got) == str(want)


def _error(loads: Callable[[bytes], object], data: bytes) -> ValueError:
    try:
        loads(data)
    except ValueError as exc:
        return exc
    raise AssertionError(f"{data!r} decoded")


def test_a_short_default_run_summarises_as_its_trace_read_through_mcaps_reader(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run.mcap"
    code = hilcan.cli.main(["run", "--duration", "1.0", "--no-progress", "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    slow = unindexed_copy(out, tmp_path / "slow.mcap")
    summary = summarise(out)
    assert summary["cycles"] == 300
    assert summary == summarise(slow)
    for key, value in summary.items():
        assert f"{key}: {value}" in printed
    assert hilcan.cli.main(["trace", "compare", str(out), str(slow), "--tolerance", "0"]) == 0
    compared = capsys.readouterr().out
    assert compared.startswith("0 of ") or "\n0 of " in compared
    assert "signals differ" in compared


def test_the_command_line_freezes_the_collector_at_exit_once() -> None:
    # gc.freeze counted; the report registered before main() runs after main's handler
    # (atexit runs last in, first out)
    code = (
        "import atexit, gc\n"
        "calls, freeze = [], gc.freeze\n"
        "gc.freeze = lambda: (calls.append(1), freeze())\n"
        "atexit.register(lambda: print('frozen', len(calls), gc.get_freeze_count() > 0))\n"
        "import hilcan.cli\n"
        "for _ in range(3):\n"
        "    try:\n"
        "        hilcan.cli.main(['--version'])\n"
        "    except SystemExit:\n"
        "        pass\n"
        "print('before exit', len(calls))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[-2:] == ["before exit 0", "frozen 1 True"], "once, at exit, however often main ran"


def test_the_writer_process_exits_with_its_status_once_the_file_is_finished(
    tmp_path: Path,
) -> None:
    path = tmp_path / "w.mcap"
    writer = TraceWriter(path, writer="process")
    for k in range(100):
        writer.record(k * DT_NS, "/x", {"k": k})
    process = writer._process
    assert process is not None
    writer.close()
    assert process.returncode == 0
    assert [m["k"] for _, _, m in TraceReader(path).messages(["/x"])] == list(range(100))
