"""The protobuf channels of a trace (``/can/frames`` and the flat records).

The writer process writes the loop's blocks with the compiled codec (``hc_proto.h``); the
``protobuf`` library is the reference: on random records and frames, the compiled path
must write the library's bytes, and what the file holds must read back (through
``mcap-protobuf-support``, as another tool reads it, and through hilcan's reader) as the
values written.
"""

from __future__ import annotations

import math
import random
import struct
from pathlib import Path

import plain_mcap
import pytest
from google.protobuf import descriptor_pb2
from google.protobuf.descriptor import FieldDescriptor
from mcap.reader import make_reader

from can_bridge.trace import FRAMES_TOPIC, TraceReader, TraceWriter, _proto, _sink
from can_bridge.trace._mcapwrite import McapStream
from hilcan.errors import TraceError

needs_compiled = pytest.mark.skipif(
    _sink.TRACE_BUFFER is None, reason="the compiled codec is not built"
)

KINDS = ("number", "integer", "boolean", "string")


def _float(rng: random.Random) -> float:
    pick = rng.random()
    if pick < 0.3:  # any bit pattern: subnormals, huge, NaN, inf
        return struct.unpack("<d", rng.getrandbits(64).to_bytes(8, "little"))[0]
    if pick < 0.45:
        return rng.choice([0.0, -0.0, 5e-324, 1.7976931348623157e308, float("nan")])
    return rng.uniform(-1e6, 1e6)


def _text(rng: random.Random) -> str:
    """Strings over every plane, a lone surrogate now and then (no UTF-8: U+FFFD)."""
    ranges = [(0x20, 0x80), (0x80, 0x800), (0x800, 0xD800), (0x10000, 0x110000)]
    text = "".join(chr(rng.randrange(*rng.choice(ranges))) for _ in range(rng.randrange(6)))
    return text + "\udc80" if rng.random() < 0.05 else text


def _value(rng: random.Random, kind: str) -> object:
    if kind == "number":
        # an int in a number field is written as its double
        return rng.randrange(-(2**63), 2**63) if rng.random() < 0.1 else _float(rng)
    if kind == "integer":
        return rng.choice([0, -1, 2**63 - 1, -(2**63), rng.randrange(-(10**9), 10**9)])
    if kind == "boolean":
        return rng.random() < 0.5
    return _text(rng)


def _fields(rng: random.Random) -> dict[str, str]:
    n = rng.randrange(1, 12)
    return {f"f{i}_{rng.choice('abcxyz')}": rng.choice(KINDS) for i in range(n)}


def _records(rng: random.Random) -> list[tuple[str, dict[str, str], list[dict[str, object]]]]:
    topics = []
    for k in range(12):
        fields = _fields(rng)
        rows = [{name: _value(rng, kind) for name, kind in fields.items()} for _ in range(40)]
        topics.append((f"/random/t{k}", fields, rows))
    return topics


def _write(path: Path, compiled: bool, seed: int) -> None:
    rng = random.Random(seed)
    records = _records(rng)
    with TraceWriter(path, writer="thread", anchor_ns=0, compiled=compiled) as trace:
        for i in range(40):
            t = i * 1_000_003 + rng.randrange(1000)
            for topic, fields, rows in records:
                trace.record(t, topic, rows[i], fields)
            for _ in range(3):
                extended = rng.random() < 0.5
                arb_id = rng.randrange(2**29 if extended else 2**11)
                data = rng.randbytes(rng.randrange(65))
                node = rng.choice(["bridge", "контроллер", "🙂"])
                trace.frame(t, arb_id, data, rng.choice(["rx", "tx"]), node, extended=extended)


def _raw(path: Path) -> list[tuple[str, int, bytes]]:
    with open(path, "rb") as f:
        return [
            (c.topic, m.publish_time, bytes(m.data))
            for _, c, m in make_reader(f).iter_messages(log_time_order=False)
        ]


@needs_compiled
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_compiled_protobuf_is_the_librarys_bytes(tmp_path: Path, seed: int) -> None:
    files = {}
    for compiled in (True, False):
        path = tmp_path / f"{compiled}.mcap"
        _write(path, compiled, seed)
        files[compiled] = _raw(path)
    assert len(files[True]) == 40 * (12 + 3)
    assert files[True] == files[False]


def _expected(value: object, kind: str) -> object:
    """A value as it reads back: a number as a double (none when not finite), a string
    with U+FFFD for a lone surrogate."""
    if kind == "number":
        x = float(value)  # type: ignore[arg-type]
        return x if math.isfinite(x) else None
    if kind == "string":
        return _proto.utf8_safe(value)  # type: ignore[arg-type]
    return value


@needs_compiled
def test_records_and_frames_read_back_as_written(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    _write(path, True, 7)
    rng = random.Random(7)
    records = {topic: (fields, rows) for topic, fields, rows in _records(rng)}
    seen = dict.fromkeys(records, 0)
    ours = list(TraceReader(path).messages())
    theirs = list(plain_mcap.messages(path))
    assert [m for _, _, m in ours] == [d for _, _, _, d in theirs]
    for (topic, t_ns, message), (_, channel, _, _) in zip(ours, theirs, strict=True):
        assert channel.message_encoding == "protobuf"
        assert message["timestamp"] == {"sec": t_ns // 10**9, "nsec": t_ns % 10**9}
        if topic == FRAMES_TOPIC:
            assert message["dlc"] == len(message["data"])
            assert all(0 <= b <= 255 for b in message["data"])
            assert message["node"] in ("bridge", "контроллер", "🙂")
            continue
        fields, rows = records[topic]
        row = rows[seen[topic]]
        seen[topic] += 1
        want = {name: _expected(row[name], kind) for name, kind in fields.items()}
        got = {name: message.get(name) for name in fields}
        for name, kind in fields.items():
            if kind == "number" and got[name] is not None:
                assert type(got[name]) is float, name
        assert [str(v) for v in got.values()] == [str(v) for v in want.values()], topic
    assert all(n == 40 for n in seen.values())


def test_a_records_schema_is_its_fields_in_order_from_field_2(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    fields = {"x": "number", "n": "integer", "ok": "boolean", "mode": "string"}
    with TraceWriter(path, anchor_ns=0) as trace:
        trace.record(5, "/plant/truth", {"x": 0.5, "n": -3, "ok": True, "mode": "é"}, fields)
        trace.frame(5, 0x123, b"\x01\x02", "tx", "bridge", extended=False)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    by_topic = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    truth = by_topic["/plant/truth"]
    assert truth.encoding == "protobuf"
    files = descriptor_pb2.FileDescriptorSet.FromString(truth.data)
    (mine,) = (f for f in files.file if f.name != "google/protobuf/timestamp.proto")
    assert f"{mine.package}.{mine.message_type[0].name}" == truth.name
    got = [(f.name, f.number, f.type) for f in mine.message_type[0].field]
    assert got == [
        ("timestamp", 1, FieldDescriptor.TYPE_MESSAGE),
        ("x", 2, FieldDescriptor.TYPE_DOUBLE),
        ("n", 3, FieldDescriptor.TYPE_INT64),
        ("ok", 4, FieldDescriptor.TYPE_BOOL),
        ("mode", 5, FieldDescriptor.TYPE_STRING),
    ]
    assert _proto.record_fields(truth.name, truth.data) == fields
    assert by_topic[FRAMES_TOPIC].name == "hilcan.CanFrame"
    messages = {topic: m for topic, _, m in TraceReader(path).messages()}
    record, frame = messages["/plant/truth"], messages[FRAMES_TOPIC]
    assert record == {
        "timestamp": {"sec": 0, "nsec": 5},
        "x": 0.5,
        "n": -3,
        "ok": True,
        "mode": "é",
    }
    assert frame == {
        "timestamp": {"sec": 0, "nsec": 5},
        "id": 0x123,
        "extended": False,
        "dlc": 2,
        "data": [1, 2],
        "direction": "tx",
        "node": "bridge",
    }


def test_a_record_whose_names_protobuf_cannot_hold_stays_json(tmp_path: Path) -> None:
    path = tmp_path / "j.mcap"
    with TraceWriter(path, anchor_ns=0) as trace:
        trace.record(1, "/odd", {"a-b": 1.5, "ok": True})
        trace.record(1, "/fine", {"a_b": 1.5, "ok": True})
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    encodings = {c.topic: c.message_encoding for c in summary.channels.values()}
    assert encodings == {"/odd": "json", "/fine": "protobuf"}
    messages = {topic: m for topic, _, m in TraceReader(path).messages()}
    assert messages["/odd"] == {"timestamp": {"sec": 0, "nsec": 1}, "a-b": 1.5, "ok": True}
    assert messages["/fine"] == {"timestamp": {"sec": 0, "nsec": 1}, "a_b": 1.5, "ok": True}


def test_an_integer_beyond_int64_is_rejected_and_counted_not_a_crash(tmp_path: Path) -> None:
    path = tmp_path / "big.mcap"
    with TraceWriter(path, anchor_ns=0) as trace:
        for k, n in enumerate([1, 2**70, 3]):
            trace.record(k, "/big", {"n": n}, {"n": "integer"})
    reader = TraceReader(path)
    assert [m["n"] for _, _, m in reader.messages()] == [1, 3]
    notes = reader.metadata()["hilcan.trace"]
    assert notes["rejected /big"] == "1"


def test_a_damaged_protobuf_message_is_an_error_naming_the_file_and_topic(
    tmp_path: Path,
) -> None:
    path = tmp_path / "bad.mcap"
    data = _proto.record_schema("hilcan.record.x", {"v": "number"})
    with open(path, "wb") as f:
        stream = McapStream(f, path, "zstd", 1 << 16)
        stream.start(profile="hilcan", library="test")
        stream.schema(1, "hilcan.record.x", "protobuf", data)
        stream.channel(1, "/x", "protobuf", 1)
        stream.message(1, 0, 0, _proto.Codec("hilcan.record.x", data).encode(0, 0, {"v": 1.0}))
        stream.message(1, 1, 1, b"\x11\x00")  # field 2, a double cut short
        stream.finish()
    reader = TraceReader(path)
    messages = reader.messages()
    assert next(messages)[2] == {"timestamp": {"sec": 0, "nsec": 0}, "v": 1.0}
    with pytest.raises(
        TraceError,
        match=r"bad\.mcap: /x: message at 1 ns is not a hilcan\.record\.x protobuf message",
    ):
        list(messages)
