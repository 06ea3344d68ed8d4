"""The reader's chunk-level path (can_bridge.trace._mcapread) gives the messages in the
order mcap's own seeking reader gives them, chunks overlapping in time or not."""

from __future__ import annotations

import json
import math
import random
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from can_bridge.trace import TraceReader, _mcapread, merge

TOPICS = ("/a", "/b", "/c")


def _write(path: Path, times: list[int], chunk_size: int) -> None:
    with open(path, "wb") as f:
        writer = Writer(f, chunk_size=chunk_size)
        writer.start(profile="", library="test")
        schema = writer.register_schema("s", "jsonschema", b"{}")
        channels = [writer.register_channel(t, "json", schema) for t in TOPICS]
        for n, t in enumerate(times):
            data = json.dumps({"n": n}).encode()
            writer.add_message(channels[n % 3], log_time=t, data=data, publish_time=t, sequence=n)
        writer.finish()


def _mcap_order(path: Path, topics: list[str] | None) -> list[tuple[str, int, dict]]:
    with open(path, "rb") as f:
        return [
            (c.topic, m.log_time, json.loads(m.data))
            for _, c, m in make_reader(f).iter_messages(topics=topics, log_time_order=True)
        ]


@pytest.mark.parametrize(
    ("kind", "chunk_size"),
    [("in order", 300), ("shuffled, with ties", 300), ("shuffled, one chunk", 1 << 20)],
)
def test_same_order_as_mcap(tmp_path: Path, kind: str, chunk_size: int) -> None:
    rng = random.Random(7)
    times = [1000 * k for k in range(400)]
    if kind != "in order":
        times = [rng.randrange(0, 50) * 1000 for _ in range(400)]  # many equal log times
    path = tmp_path / "t.mcap"
    _write(path, times, chunk_size)
    reader = TraceReader(path)
    summary = reader._summary
    assert _mcapread.readable(summary)
    if chunk_size < 1000:
        assert len(summary.chunk_indexes) > 10  # the chunk-by-chunk path, many chunks
    for topics in (None, ["/b"], ["/a", "/c"]):
        assert list(reader.messages(topics)) == _mcap_order(path, topics)
    assert len(list(reader.messages())) == 400
    _, values = reader.series("/b", "n")
    assert list(values) == [m["n"] for _, _, m in _mcap_order(path, ["/b"])]


def test_merge_of_overlapping_inputs_is_in_log_time_order(tmp_path: Path) -> None:
    rng = random.Random(3)
    for name in ("x", "y"):
        _write(tmp_path / f"{name}.mcap", [rng.randrange(0, 80) * 10 for _ in range(300)], 300)
    merge([tmp_path / "x.mcap", tmp_path / "y.mcap"], tmp_path / "m.mcap")
    merged = list(TraceReader(tmp_path / "m.mcap").messages())
    assert len(merged) == 600
    assert [t for _, t, _ in merged] == sorted(t for _, t, _ in merged)
    assert merged == _mcap_order(tmp_path / "m.mcap", None)  # mcap reads it back alike


def test_record_template_gives_the_json_encoders_bytes() -> None:
    """The writer's per-shape template writes what the compact JSON encoder writes, and
    gives up (None) on a non-finite float, which the full check then leaves out."""
    from can_bridge.trace._schema import encode
    from can_bridge.trace._sink import record_format

    rng = random.Random(11)
    values: dict[str, object] = {
        "x": 0.1,
        "tiny": 5e-324,
        "big": 1.7976931348623157e308,
        "neg_zero": -0.0,
        "k": -(2**70),
        "flag": True,
        "off": False,
        "text": 'a "quoted" \\ é %s %% \n',
        "50%": rng.random(),
    }
    fmt = record_format(tuple(values), tuple(map(type, values.values())))
    expected = encode({"timestamp": {"sec": 12, "nsec": 345}, **values}).decode()
    assert fmt(12, 345, values) == expected
    floats = {f"f{k}": rng.uniform(-1e9, 1e9) for k in range(16)}
    fmt = record_format(tuple(floats), (float,) * 16)
    assert fmt(0, 7, floats) == encode({"timestamp": {"sec": 0, "nsec": 7}, **floats}).decode()
    assert fmt(0, 7, {**floats, "f3": math.nan}) is None
    assert fmt(0, 7, {**floats, "f0": -math.inf}) is None
