"""The trace's compiled encoders against their Python path, and the loop's row call.

The writer process encodes a JSON channel's records of a known shape with the compiled
codec's ``json_record`` (``hc_json.h``), and the loop's blocks with ``append_block``
(``hc_mcapblock.h``: protobuf frames and records, ``hc_proto.h``); they must give the bytes
the Python path gives, or leave the record to it where they are not certain to.
"""

from __future__ import annotations

import json
import random
import struct
from pathlib import Path
from types import MappingProxyType

import plain_mcap
import pytest
from mcap.reader import make_reader

from can_bridge.trace import TRUTH_TOPIC, TraceReader, TraceWriter, _sink
from can_bridge.trace._sink import (
    BINARY,
    FRAME,
    RECORD,
    REGISTER,
    Sink,
    compiled_shape,
    record_format,
)
from hilcan.errors import TraceError

COMPILED = _sink._COMPILED


def test_the_installed_build_has_the_compiled_encoder() -> None:
    # the install always builds the codec (plant_fmu/backend.py): no silent fallback there
    assert COMPILED is not None


def _float(rng: random.Random) -> float:
    pick = rng.random()
    if pick < 0.3:  # any bit pattern: subnormals, huge, NaN, inf
        return struct.unpack("<d", rng.getrandbits(64).to_bytes(8, "little"))[0]
    if pick < 0.5:
        return rng.choice(
            [0.0, -0.0, 1.0, -1.0, 0.1, 1e16, 1e-320, 5e-324, 1.7976931348623157e308,
             123456789.0, float("nan"), float("inf"), -float("inf")]
        )  # fmt: skip
    return rng.uniform(-1e6, 1e6)


def _text(rng: random.Random) -> str:
    """Strings over every plane: controls, quotes, backslashes, BMP, astral, lone surrogates."""
    ranges = [(0, 0x80), (0x80, 0x800), (0x800, 0x10000), (0x10000, 0x110000)]
    return "".join(chr(rng.randrange(*rng.choice(ranges))) for _ in range(rng.randrange(8)))


def _value(rng: random.Random, kind: type) -> object:
    if kind is float:
        return _float(rng)
    if kind is int:
        return rng.choice([0, -1, 2**70, -(2**63), rng.randrange(-(10**6), 10**6)])
    if kind is bool:
        return rng.random() < 0.5
    return _text(rng)


@pytest.mark.skipif(COMPILED is None, reason="the compiled codec is not built")
def test_compiled_records_are_the_python_paths_bytes() -> None:
    assert COMPILED is not None
    json_record = COMPILED
    rng = random.Random(20261224)
    checked = nones = 0
    for _ in range(5000):
        n = rng.randrange(7)
        names = tuple(dict.fromkeys(_text(rng) or f"k{i}" for i in range(n)))
        types = tuple(rng.choice([float, int, bool, str]) for _ in names)
        values = {name: _value(rng, kind) for name, kind in zip(names, types, strict=True)}
        sec, nsec = rng.randrange(2**33), rng.randrange(10**9)
        text = record_format(names, types)(sec, nsec, values)
        want = None if text is None else text.encode()
        shape = compiled_shape(names, types)
        assert json_record(*shape, sec, nsec, values) == want, values
        assert json_record(*shape, sec, nsec, tuple(values.values())) == want, values
        if want is None:
            nones += 1
        else:
            assert json.loads(want)["timestamp"] == {"sec": sec, "nsec": nsec}
        checked += 1
    assert nones > 100  # both outcomes were exercised
    assert checked - nones > 1000


@pytest.mark.skipif(COMPILED is None, reason="the compiled codec is not built")
def test_compiled_records_answer_none_where_the_shape_differs() -> None:
    assert COMPILED is not None
    json_record = COMPILED
    shape = compiled_shape(("a", "b"), (float, int))
    assert (
        json_record(*shape, 1, 2, {"a": 1.5, "b": 2})
        == b'{"timestamp":{"sec":1,"nsec":2},"a":1.5,"b":2}'
    )
    assert json_record(*shape, 1, 2, {"a": 1, "b": 2}) is None  # an int where a float was
    assert json_record(*shape, 1, 2, {"a": 1.5, "b": True}) is None  # a bool is no int here
    assert json_record(*shape, 1, 2, {"b": 2, "a": 1.5}) is None  # another key order
    assert json_record(*shape, 1, 2, {"a": 1.5, "c": 2}) is None  # another key
    assert json_record(*shape, 1, 2, {"a": 1.5}) is None  # a key missing
    assert json_record(*shape, 1, 2, (1.5, 2, 3)) is None  # a value too many
    assert json_record(*shape, 1, 2, {"a": float("nan"), "b": 2}) is None
    with pytest.raises(TypeError):
        json_record(*shape, 1.0, 2, {"a": 1.5, "b": 2})  # time stamps are integers


def _items() -> list[tuple[object, ...]]:
    """A batch as the writer's buffer holds it: frames, dict records and rows, a record with
    a NaN, one whose shape changes, one that the schema rejects."""
    rng = random.Random(3)
    fields = {"x": "number", "n": "integer", "ok": "boolean", "s": "string"}
    items: list[tuple[object, ...]] = [
        (REGISTER, "/can/frames", 1, None, "hilcan.CanFrame", b"{}", 1),
        (REGISTER, TRUTH_TOPIC, 2, fields, "hilcan.record.plant.truth", b'{"a":1}', 2),
    ]
    for k in range(400):
        t = k * 3_333_333
        items.append((FRAME, 1, t, t, 0x18FF0102, True, rng.randbytes(8), "tx", "bridge"))
        x = float("nan") if k == 50 else rng.uniform(-10, 10)
        if k % 3:
            items.append((RECORD, 2, t, t, (x, k, k % 2 == 0, _text(rng))))
        else:
            items.append((RECORD, 2, t, t, {"x": x, "n": k, "ok": k % 2 == 0, "s": "é"}))
    items.append((RECORD, 2, 10**9, 10**9, {"x": 1, "n": 2, "ok": True, "s": "int x"}))
    items.append((RECORD, 2, 10**9, 10**9, {"s": "reordered", "x": 1.0, "n": 2, "ok": True}))
    items.append((RECORD, 2, 10**9, 10**9, {"x": 1.0, "n": 2, "ok": "no", "s": "rejected"}))
    return items


def test_a_sink_writes_the_same_file_with_and_without_the_compiled_encoder(
    tmp_path: Path,
) -> None:
    files = []
    for compiled in (True, False):
        path = tmp_path / f"{compiled}.mcap"
        with open(path, "wb") as f:
            sink = Sink(
                f, path, "zstd", 64 * 1024, profile="p", library="l", clock="plant",
                anchor_ns=0, on_flush=lambda _: None, compiled=compiled,
            )  # fmt: skip
            sink.write(_items())
            sink.finish()
            assert sink.rejected == {TRUTH_TOPIC: 1}
        files.append(path.read_bytes())
    assert files[0] == files[1]


@pytest.mark.parametrize(
    "fields",
    [
        {"x": "number", "n": "integer"},  # a protobuf channel
        {"x": "number", "n-th": "integer"},  # "n-th" is no protobuf field name: JSON
    ],
    ids=["protobuf", "json"],
)
def test_a_thread_writer_pauses_every_few_messages_whatever_the_encoding(
    tmp_path: Path, fields: dict[str, str]
) -> None:
    """``pause`` (where a thread writer lets go of the GIL) comes every 8 items whatever the
    channel's encoding: a protobuf record used to skip it, so a run of them never paused."""
    path = tmp_path / "p.mcap"
    at: list[int] = []
    x, n = fields
    with open(path, "wb") as f:
        sink = Sink(
            f, path, "zstd", 64 * 1024, profile="p", library="l", clock="plant",
            anchor_ns=0, on_flush=lambda _: None,
        )  # fmt: skip
        items = [(REGISTER, "/t", 1, fields, "hilcan.record.t", b"{}", 1)] + [
            (RECORD, 1, k, k, {x: 0.5 * k, n: k}) for k in range(200)
        ]
        sink.write(items, pause=lambda: at.append(sink.stream._message_count))
        sink.finish()
    assert len(at) == 201 // 8, at
    assert max(b - a for a, b in zip([0, *at], at, strict=False)) <= 8, at
    got = [decoded for _, _, _, decoded in plain_mcap.messages(path)]
    assert len(got) == 200
    assert got[7][n] == 7


def test_a_row_is_the_record_of_its_dict(tmp_path: Path) -> None:
    schema = {"x": "number", "n": "integer", "ok": "boolean"}
    for name, call in (
        ("row", lambda w, k, v: w.row(k, TRUTH_TOPIC, v, schema)),
        (
            "record",
            lambda w, k, v: w.record(k, TRUTH_TOPIC, dict(zip(schema, v, strict=True)), schema),
        ),
    ):
        with TraceWriter(tmp_path / f"{name}.mcap", writer="process", anchor_ns=0) as trace:
            for k in range(100):
                call(trace, k, (0.5 * k, k, k % 2 == 1))
            call(trace, 100, (float("inf"), 100, True))  # left out, as a record's is
    rows, records = (
        list(TraceReader(tmp_path / f"{name}.mcap").messages([TRUTH_TOPIC]))
        for name in ("row", "record")
    )
    assert rows == records
    assert rows[3][2] == {"timestamp": {"sec": 0, "nsec": 3}, "x": 1.5, "n": 3, "ok": True}
    assert "x" not in rows[-1][2]


def test_a_row_that_does_not_fit_is_a_trace_error_naming_the_topic(tmp_path: Path) -> None:
    schema = {"x": "number", "y": "number"}
    with TraceWriter(tmp_path / "t.mcap") as trace:
        trace.row(0, TRUTH_TOPIC, (1.0, 2.0), schema, schema_name="my.Truth")
        with pytest.raises(TraceError, match=r"/plant/truth: a row of 3 values; .* 2 fields"):
            trace.row(1, TRUTH_TOPIC, (1.0, 2.0, 3.0), schema)
        with pytest.raises(TraceError, match="must be a tuple: list"):
            trace.row(1, TRUTH_TOPIC, [1.0, 2.0], schema)  # type: ignore[arg-type]
        with pytest.raises(TraceError, match="differs from"):
            trace.row(1, TRUTH_TOPIC, (1.0,), {"x": "number"})
        with pytest.raises(TraceError, match="reserved"):
            trace.row(1, "/can/frames", (1.0,), {"x": "number"})
        trace.row(2, TRUTH_TOPIC, (3.0, "four"), schema)  # a wrong type: the writer's to reject
        with pytest.raises(TraceError, match="y"):
            trace.flush()
    reader = TraceReader(tmp_path / "t.mcap")
    assert [m for _, _, m in reader.messages()] == [
        {"timestamp": {"sec": 0, "nsec": 0}, "x": 1.0, "y": 2.0}
    ]


def test_decoded_signals_are_floats_in_any_order(tmp_path: Path) -> None:
    from cantools.database.namedsignalvalue import NamedSignalValue

    with TraceWriter(tmp_path / "d.mcap", writer="process", anchor_ns=0) as trace:
        trace.decoded(0, "Status", {"Mode": NamedSignalValue(2, "ACTIVE"), "Cycle": 7, "x": 0.5})
        trace.decoded(1, "Status", {"Cycle": 8, "Mode": 1, "x": 1.5})  # another order
        trace.decoded(2, "Status", {"Mode": "?", "Cycle": 9, "x": 2.5})  # no number: NaN
    messages = [m for _, _, m in TraceReader(tmp_path / "d.mcap").messages()]
    stamp = [{"timestamp": {"sec": 0, "nsec": k}} for k in range(3)]
    assert messages == [
        {**stamp[0], "Mode": 2.0, "Cycle": 7.0, "x": 0.5},
        {**stamp[1], "Mode": 1.0, "Cycle": 8.0, "x": 1.5},
        {**stamp[2], "Cycle": 9.0, "x": 2.5},
    ]
    assert all(type(v) is float for m in messages for k, v in m.items() if k != "timestamp")


#: Strings a record's field takes in :func:`_calls`.
TEXTS = (
    "ACTIVE",
    "",
    'quote " backslash \\ newline \n tab \t bell \x07',
    "café 日本 🙂",
    "\ud800 lone surrogate",
    "x" * 70_000,
)


def _calls(trace: TraceWriter) -> None:
    """Frames, rows, decoded signals, records and events, interleaved, with everything the
    compiled buffer leaves to the Python path: a new node mid-way, a standard identifier by
    keyword, a non-float row, a NaN, a named signal value, a flush."""
    from cantools.database.namedsignalvalue import NamedSignalValue

    schema = {"x": "number", "y": "number"}
    for k in range(300):
        trace.frame(k, 0x18FF0102, bytes([k % 256, 1, 2]), "tx", "bridge")
        trace.frame(k, 0x123, bytes([k % 7]), "rx", "controller", extended=False)
        if k >= 100:
            trace.frame(k, 0x18FF0203, b"", "rx", "late")
        # a set of frames in one call: a node new at k = 200, a tuple as well as a list
        trace.frames(k, [(0x18FF0301, bytes([k % 256] * 8)), (0x18FF0302, b"\x01")], "tx",
                     "bridge" if k < 200 else "set")  # fmt: skip
        if k % 10 == 0:
            trace.frames(k, ((0x7FF, b"\x02"),), "rx", "controller", False)
        trace.row(k, TRUTH_TOPIC, (0.5 * k, float("nan") if k == 7 else -1.0 * k), schema)
        if k % 50 == 0:
            trace.row(k, TRUTH_TOPIC, (k, 2.0), schema)  # an int: the Python path
        mode = NamedSignalValue(2, "ACTIVE") if k % 3 == 0 else 1
        trace.decoded(k, "ValveCommand", {"Mode": mode, "Cycle": k % 256, "u": 0.25 * k})
        e = float("nan") if k == 9 else 1.0 / (k + 1)
        trace.record(k, "/controller/internals", {"e": e, "fault": k % 2 == 0, "n": k - 150})
        trace.record(
            k, "/valve", {"cycle": k, "state": "ACTIVE"}, {"cycle": "integer", "state": "string"}
        )
        if k % 60 == 0:
            trace.record(k, "/controller/internals", {"e": 2**70, "fault": True, "n": 0})
        # strings in the compiled records: escapes, non-ASCII, astral, empty, two in one
        # record; a lone surrogate (no UTF-8) and a long text take the Python path
        text = TEXTS[k % len(TEXTS)]
        trace.record(k, "/text", {"a": text, "k": k, "b": text[::-1]})
        # a receiver's signals are a read-only view of a dict (RxResult), sometimes with a
        # named value (the Python path)
        signals = {"Cycle": k % 256, "Extension": 0.001 * k}
        if k % 7 == 0:
            signals["Cycle"] = NamedSignalValue(k % 256, "C")
        trace.decoded(k, "StickSensors", MappingProxyType(signals))
        if k % 100 == 0:
            trace.event(k, "marker", {"k": k})
            trace.flush()


def _messages(path: Path) -> list[object]:
    """Every message in the file's order, and the summary's counts."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        assert summary.statistics is not None
        stats = summary.statistics
        # not the number of chunks: a writer also closes one when its flush interval passes
        counts = (stats.message_count, stats.channel_message_counts)
        return [
            counts,
            *(
                (c.id, m.log_time, m.publish_time, bytes(m.data))
                for _, c, m in reader.iter_messages(log_time_order=False)
            ),
        ]


@pytest.mark.skipif(COMPILED is None, reason="the compiled codec is not built")
@pytest.mark.parametrize("writer", ["thread", "process"])
def test_the_compiled_buffer_writes_what_the_python_path_writes(
    tmp_path: Path, writer: str
) -> None:
    files = {}
    for compiled in (True, False):
        path = tmp_path / f"{compiled}.mcap"
        with TraceWriter(path, writer=writer, anchor_ns=10**18, compiled=compiled) as trace:  # type: ignore[arg-type]
            assert (type(trace.frame).__name__ == "builtin_function_or_method") is compiled
            _calls(trace)
        files[compiled] = _messages(path)
    assert len(files[True]) == (
        1 + 300 * 2 + 200 + 300 * 2 + 30 + 300 + 6 + 300 + 300 + 5 + 300 + 3 + 600
    )
    assert files[True] == files[False]  # the same messages, in the same order


@pytest.mark.parametrize("compiled", [True, False])
def test_frames_is_frame_for_each_pair_and_refuses_what_is_not_a_pair(
    tmp_path: Path, compiled: bool
) -> None:
    """``frames(t, pairs, ...)`` writes what ``frame`` writes for each pair, in order; a bad
    pair is the same error on the compiled path and on the Python path, after the pairs
    before it (as a loop of ``frame`` calls would)."""
    if compiled and COMPILED is None:
        pytest.skip("the compiled codec is not built")
    pairs = [(0x18FF0000 + n, bytes(range(n))) for n in range(9)]
    files = []
    for way in ("frames", "frame"):
        path = tmp_path / f"{way}.mcap"
        with TraceWriter(path, writer="thread", anchor_ns=0, compiled=compiled) as trace:
            assert (type(trace.frames).__name__ == "builtin_function_or_method") is compiled
            for k in range(20):
                if way == "frames":
                    trace.frames(k, pairs, "rx", "controller")
                else:
                    for arb_id, data in pairs:
                        trace.frame(k, arb_id, data, "rx", "controller")
            if way == "frames":
                with pytest.raises(ValueError, match="each item is \\(arb_id, data\\), got 3"):
                    trace.frames(20, [(1, b""), (2, b"", 3)], "tx", "bridge")
                with pytest.raises(TypeError):
                    trace.frames(20, [7], "tx", "bridge")
                with pytest.raises(TraceError, match="direction"):
                    trace.frames(20, [(3, b"")], "up", "bridge")  # type: ignore[arg-type]
            else:
                trace.frame(20, 1, b"", "tx", "bridge")  # what frames() wrote before the error
        files.append(_messages(path))
    assert files[0] == files[1]
    assert len(files[0]) == 1 + 20 * 9 + 1


@pytest.mark.skipif(COMPILED is None, reason="the compiled codec is not built")
def test_the_compiled_buffer_takes_records_with_strings_and_read_only_signals(
    tmp_path: Path,
) -> None:
    """The controller's calls (its internals carry the law's mode as a string, a receiver's
    signals are a mappingproxy) stay in the compiled buffer after a topic's first call: one
    block item for the run, not one Python item per call."""
    handed: list[tuple[object, ...]] = []
    with TraceWriter(tmp_path / "s.mcap", writer="process", anchor_ns=0) as trace:
        write = trace._write  # what the writer thread sends to the writer process
        trace._write = lambda batch: (handed.extend(batch), write(batch))[1]  # type: ignore[method-assign]
        for k in range(50):
            trace.record(k, "/controller/internals", {"u": 0.5 * k, "mode": "IMPEDANCE"})
            trace.decoded(k, "StickSensors", MappingProxyType({"Cycle": k, "Extension": 0.1}))
    kinds = [item[0] for item in handed]
    assert kinds.count(RECORD) == 2  # each topic's first call, which registers it
    assert sum(item[5] for item in handed if item[0] == BINARY) == 98  # the rest: blocks
    messages = [m for _, _, m in TraceReader(tmp_path / "s.mcap").messages()]
    assert [m["mode"] for m in messages if "mode" in m] == ["IMPEDANCE"] * 50
    assert [m["Cycle"] for m in messages if "Cycle" in m] == [float(k) for k in range(50)]


def test_the_compiled_buffer_keeps_the_order_of_calls_across_threads(tmp_path: Path) -> None:
    """Two threads append frames and records to one writer while its writer thread drains:
    each thread's own messages keep their order (the blocks and the Python items interleave
    only as the calls did)."""
    import threading

    path = tmp_path / "t.mcap"
    with TraceWriter(path, writer="process", anchor_ns=0) as trace:

        def work(node: str) -> None:
            for k in range(3000):
                trace.frame(k, 0x100, k.to_bytes(2, "little"), "tx", node)
                if k % 10 == 0:
                    trace.record(k, f"/{node}", {"k": k})

        threads = [threading.Thread(target=work, args=(n,)) for n in ("a", "b")]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    seen: dict[str, list[int]] = {"a": [], "b": []}
    # in the file's order, not sorted by time
    for _, channel, message, decoded in plain_mcap.messages(path, log_time_order=False):
        if channel.topic == "/can/frames":
            seen[decoded["node"]].append(message.publish_time)
        else:
            seen[channel.topic[1:]].append(message.publish_time)
    for node in ("a", "b"):
        times = seen[node]
        assert len(times) == 3000 + 300
        assert times == sorted(times)  # a record of cycle k follows its frame, precedes k + 1's
