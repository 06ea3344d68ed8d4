"""Traces to other data: CSV/Parquet tables, comparisons of two runs, re-decoding of frames.

- :func:`export` writes one table per topic (CSV always; Parquet when ``pyarrow`` is
  importable — it is not a dependency of hilcan).
- :func:`compare` gives the max and RMS difference of every numeric signal two traces share,
  time-aligned.
- :func:`redecode` decodes the raw frames again with another DBC, into a new MCAP or a table.
- :func:`iter_frames` picks the frames of one direction/node, so that each frame on the bus
  is seen once (a merged run holds it as the sender's ``tx`` and the receiver's ``rx``).
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TextIO

import numpy as np

from hilcan.errors import ConfigError, HilcanError, ProtocolError, TraceError

from ._schema import CLOCK_METADATA
from .reader import TraceReader
from .writer import DECODED_PREFIX, EVENTS_TOPIC, FRAMES_TOPIC, TraceWriter

Direction = Literal["auto", "tx", "rx", "any"]
ProgressFn = Callable[[int, int], None]


class ReadProgress:
    """Callable ``progress(done, total)`` over messages, on stderr: a live line on a
    terminal, a line per 10 % otherwise (like :class:`can_bridge.progress.Progress`)."""

    def __init__(self, label: str, stream: TextIO | None = None, interval_s: float = 0.25) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty()
        self.interval_s = interval_s
        self._next = 0.0
        self._decile = -1

    def __call__(self, done: int, total: int) -> None:
        frac = done / total if total else 1.0
        if self.tty:
            now = time.monotonic()
            if now < self._next and done < total:
                return
            self._next = now + self.interval_s
            self.stream.write(f"\r{self.label}: {done}/{total} messages ({frac:4.0%}) ")
            if done >= total:
                self.stream.write("\n")
        else:
            decile = int(frac * 10)
            if decile <= self._decile:
                return
            self._decile = decile
            self.stream.write(f"{self.label}: {frac:.0%} ({done}/{total} messages)\n")
        self.stream.flush()


def _ticker(progress: ProgressFn | None, total: int, every: int = 2000) -> Callable[[int], None]:
    def tick(done: int) -> None:
        if progress is not None and (done % every == 0 or done == total):
            progress(done, total)

    return tick


# -- export ------------------------------------------------------------------------------


def parquet_available() -> bool:
    """True when ``pyarrow`` can be imported (Parquet export needs it)."""
    return importlib.util.find_spec("pyarrow") is not None


def export(
    reader: TraceReader,
    out_dir: str | Path,
    fmt: Literal["csv", "parquet"] = "csv",
    topics: Sequence[str] | None = None,
    progress: ProgressFn | None = None,
) -> list[Path]:
    """Write one table per topic: a ``t_s`` column, then one column per (flattened) field.

    Nested fields are flattened with dots (``timestamp.sec``, ``detail.reason``) and lists
    with indexes (``data.0``), so every cell is a scalar. File names are the topic with
    ``/`` replaced by ``_`` (``/plant/truth`` → ``plant_truth.csv``).

    Parameters
    ----------
    reader
        The trace.
    out_dir
        Directory to write into (created).
    fmt
        ``"csv"`` or ``"parquet"``.
    topics
        Topics to export; all when None.
    progress
        Called as ``progress(done, total)`` while reading.

    Returns
    -------
    list of Path
        The files written, one per topic.

    Raises
    ------
    HilcanError
        Parquet without pyarrow, an unknown format or topic.
    """
    if fmt not in ("csv", "parquet"):
        raise ConfigError(f"unknown export format {fmt!r}; use csv or parquet")
    if fmt == "parquet" and not parquet_available():
        raise HilcanError("Parquet export needs pyarrow: `pip install pyarrow` (or use csv)")
    chosen = check_topics(reader, topics)
    counts = reader.topics()
    total = sum(counts[t] for t in chosen)
    tick = _ticker(progress, total)
    rows: dict[str, list[dict[str, Any]]] = {t: [] for t in chosen}
    columns: dict[str, dict[str, None]] = {t: {"t_s": None} for t in chosen}
    for done, (topic, t_ns, message) in enumerate(reader.messages(chosen), start=1):
        row = {"t_s": t_ns / 1e9}
        row.update(flatten(message))
        columns[topic].update(dict.fromkeys(row))
        rows[topic].append(row)
        tick(done)
    if progress is not None:
        progress(total, total)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for topic in chosen:
        path = out / f"{topic.strip('/').replace('/', '_') or 'root'}.{fmt}"
        names = list(columns[topic])
        if fmt == "csv":
            with open(path, "w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=names, restval="")
                writer.writeheader()
                writer.writerows(rows[topic])
        else:
            import pyarrow as pa
            import pyarrow.parquet as pq

            table = pa.table({n: [r.get(n) for r in rows[topic]] for n in names})
            pq.write_table(table, path)
        written.append(path)
    return written


def flatten(message: Any, prefix: str = "") -> dict[str, Any]:
    """Flatten nested dicts and lists into ``a.b`` / ``a.0`` keys with scalar values."""
    out: dict[str, Any] = {}
    if isinstance(message, dict):
        for k, v in message.items():
            out.update(flatten(v, f"{prefix}{k}."))
    elif isinstance(message, list):
        for i, v in enumerate(message):
            out.update(flatten(v, f"{prefix}{i}."))
    else:
        out[prefix[:-1]] = message
    return out


def check_topics(reader: TraceReader, topics: Sequence[str] | None) -> list[str]:
    """The topics asked for (all when None), each checked to be in the trace.

    Raises
    ------
    TraceError
        A topic is not in the trace; lists the topics there are.
    """
    known = reader.topics()
    if topics is None:
        return list(known)
    missing = [t for t in topics if t not in known]
    if missing:
        raise TraceError(
            f"{reader.path}: no topic {', '.join(map(repr, missing))}; topics: {sorted(known)}"
        )
    return list(dict.fromkeys(topics))


# -- compare -----------------------------------------------------------------------------


@dataclass(frozen=True)
class SignalDiff:
    """The difference of one signal between two traces, at aligned times."""

    topic: str
    field: str
    max_abs: float
    rms: float
    samples: int
    aligned: str
    """``"identical times"``, ``"common times"`` or ``"interpolated"``."""
    scale: float
    """Peak-to-peak range of the signal in the first trace (for relative tolerances)."""


def compare(
    a: TraceReader,
    b: TraceReader,
    topics: Sequence[str] | None = None,
    progress: ProgressFn | None = None,
) -> tuple[list[SignalDiff], list[str]]:
    """Per-signal max and RMS difference of every numeric field both traces have.

    Alignment (in plant time, so two runs compare whatever their wall-clock anchors): when
    both series have the same times, sample by sample; else at the times both have (a
    repeated time keeps its first sample) when those are at least 90 % of the first trace's;
    else the second trace is interpolated linearly at the first's times inside the span both
    cover. ``/can/frames`` and ``/events`` are not compared (their
    content is not a time series); compare their decoded topics instead.

    Returns
    -------
    diffs, notes
        One :class:`SignalDiff` per signal, and notes on what could not be compared
        (a topic or field in one trace only, a non-numeric field).
    """
    notes: list[str] = []
    ta, tb = a.topics(), b.topics()
    skip = (FRAMES_TOPIC, EVENTS_TOPIC)
    if topics is None:
        chosen = [t for t in ta if t in tb and t not in skip]
        notes += [f"{t}: only in {a.path.name}" for t in ta if t not in tb and t not in skip]
        notes += [f"{t}: only in {b.path.name}" for t in tb if t not in ta and t not in skip]
    else:
        chosen = check_topics(a, topics)
        check_topics(b, topics)
    diffs: list[SignalDiff] = []
    for index, topic in enumerate(chosen):
        cols_a, cols_b = _columns(a, topic), _columns(b, topic)
        for field in cols_a.keys() - cols_b.keys():
            notes.append(f"{topic}:{field}: only in {a.path.name}")
        for field in cols_b.keys() - cols_a.keys():
            notes.append(f"{topic}:{field}: only in {b.path.name}")
        for field in (f for f in cols_a if f in cols_b):
            (t1, v1), (t2, v2) = cols_a[field], cols_b[field]
            if v1 is None or v2 is None:
                notes.append(f"{topic}:{field}: not numeric, not compared")
                continue
            diffs.append(_diff(topic, field, t1, v1, t2, v2))
        if progress is not None:
            progress(index + 1, len(chosen))
    return diffs, notes


def _columns(reader: TraceReader, topic: str) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    """Field -> (t_ns, float values or None when not numeric) of one topic, one pass."""
    times: list[int] = []
    raw: dict[str, list[Any]] = {}
    for n, (_, t_ns, message) in enumerate(reader.messages([topic])):
        times.append(t_ns)
        for key, value in message.items():
            if key == "timestamp":
                continue
            raw.setdefault(key, [None] * n).append(value)
        for column in raw.values():
            if len(column) <= n:
                column.append(None)
    t = np.asarray(times, dtype=np.int64)
    out: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
    for key, values in raw.items():
        numeric = all(v is None or isinstance(v, bool | int | float) for v in values)
        out[key] = (
            t,
            np.array([math.nan if v is None else float(v) for v in values]) if numeric else None,
        )
    return out


def _diff(
    topic: str, field: str, t1: np.ndarray, v1: np.ndarray, t2: np.ndarray, v2: np.ndarray
) -> SignalDiff:
    finite = v1[np.isfinite(v1)]
    scale = float(np.ptp(finite)) if finite.size else 0.0
    if t1.shape == t2.shape and np.array_equal(t1, t2):
        x1, x2, how = v1, v2, "identical times"
    else:
        u1, i1 = np.unique(t1, return_index=True)
        u2, i2 = np.unique(t2, return_index=True)
        common, j1, j2 = np.intersect1d(u1, u2, assume_unique=True, return_indices=True)
        if common.size >= 0.9 * u1.size:
            x1, x2, how = v1[i1[j1]], v2[i2[j2]], "common times"
        else:
            w1, w2 = v1[i1], v2[i2]
            ok2 = np.isfinite(w2)
            inside = np.zeros(u1.size, dtype=bool)
            if ok2.any():
                inside = (u1 >= u2[ok2][0]) & (u1 <= u2[ok2][-1])
            x1 = w1[inside]
            x2 = np.interp(u1[inside], u2[ok2], w2[ok2]) if ok2.any() else x1 * np.nan
            how = "interpolated"
    n1, n2 = np.isnan(x1), np.isnan(x2)
    both = ~n1 & ~n2
    if not both.any():
        return SignalDiff(topic, field, 0.0, 0.0, 0, how, scale)
    d = np.abs(x1[both] - x2[both])
    # a value present in one trace and missing (NaN) in the other is an infinite difference
    max_abs = math.inf if bool(np.any(n1 != n2)) else float(d.max())
    rms = float(np.sqrt(np.mean(d**2)))
    return SignalDiff(topic, field, max_abs, rms, int(both.sum()), how, scale)


# -- frames ------------------------------------------------------------------------------


def iter_frames(
    reader: TraceReader, direction: Direction = "auto", node: str | None = None
) -> Iterator[tuple[int, dict[str, Any]]]:
    """The raw frames of a trace, ``(t_ns, frame)`` (plant time), filtered by direction and node.

    Parameters
    ----------
    direction
        ``"tx"``: frames as their senders sent them (in a run, every frame on the bus once);
        ``"rx"``: frames as their receivers got them; ``"any"``: both (a frame of a merged
        run twice). ``"auto"`` (default): ``"tx"`` when the trace has any sent frame, else
        ``"rx"`` (a trace of a passive recorder such as ``hilcan record`` or
        ``python -m can.logger`` holds received frames only).
    node
        Only frames recorded by this node (``"bridge"``, ``"controller"``, ``"recorder"``).
    """
    if direction not in ("auto", "tx", "rx", "any"):
        raise ConfigError(f"direction must be auto, tx, rx or any, not {direction!r}")
    if direction == "auto":
        direction = "rx"
        for _, _, frame in reader.messages([FRAMES_TOPIC]):
            if frame.get("direction") == "tx" and (node is None or frame.get("node") == node):
                direction = "tx"
                break
    for _, t_ns, frame in reader.messages([FRAMES_TOPIC]):
        if direction != "any" and frame.get("direction") != direction:
            continue
        if node is not None and frame.get("node") != node:
            continue
        yield t_ns, frame


def frame_nodes(reader: TraceReader) -> dict[tuple[str, str], int]:
    """Frame counts by (node, direction)."""
    counts: dict[tuple[str, str], int] = {}
    for _, _, frame in reader.messages([FRAMES_TOPIC]):
        key = (str(frame.get("node")), str(frame.get("direction")))
        counts[key] = counts.get(key, 0) + 1
    return counts


# -- re-decode ---------------------------------------------------------------------------


@dataclass
class Decoded:
    """One frame decoded again."""

    t_ns: int
    node: str
    direction: str
    arb_id: int
    message: str | None
    status: str
    signals: dict[str, float]


class FrameDecoder:
    """Decode frames with a DBC: hilcan's checked protocol (J1939 lookup by PGN, E2E CRC,
    ranges) when the DBC is one, else plain cantools by exact frame ID.

    Raises
    ------
    ConfigError
        The file cannot be read as a DBC at all.
    """

    def __init__(self, dbc: str | Path) -> None:
        from can_bridge.protocol import load_protocol

        self.path = Path(dbc)
        self.checked = True
        self.note = ""
        try:
            self._protocol: Any = load_protocol(self.path)
            self.database = self._protocol.database
        except (ConfigError, ProtocolError) as exc:
            import cantools

            self.checked = False
            self.note = f"not a hilcan protocol ({str(exc).splitlines()[0]}); plain cantools"
            try:
                self.database = cantools.database.load_file(str(self.path), strict=False)
            except (OSError, ValueError, cantools.database.UnsupportedDatabaseFormatError) as err:
                # the protocol loader's problems name the file and the line; cantools' do not
                problems = exc.problems if isinstance(exc, ConfigError) else [f"{self.path}: {err}"]
                raise ConfigError(f"{self.path}: cannot read the DBC", problems) from err
        self._by_id = {m.frame_id: m for m in self.database.messages}

    def decode(self, arb_id: int, data: bytes) -> tuple[str | None, str, dict[str, float]]:
        """``(message name or None, status, numeric signals)``; never raises."""
        if self.checked:
            result = self._protocol.decode(arb_id, data)
            return result.message, result.status.value, _numbers(result.signals)
        message = self._by_id.get(arb_id)
        if message is None:
            return None, "unknown_id", {}
        try:
            signals = message.decode(data, decode_choices=False)
        except Exception as exc:  # cantools raises several kinds
            return message.name, f"decode_error: {exc}", {}
        return message.name, "ok", _numbers(signals)

    def signal_names(self) -> list[str]:
        """Every signal name of the DBC, in DBC order, without repeats."""
        names: dict[str, None] = {}
        for m in self.database.messages:
            names.update(dict.fromkeys(s.name for s in m.signals))
        return list(names)


def _numbers(signals: Any) -> dict[str, float]:
    return {k: float(v) for k, v in dict(signals).items() if isinstance(v, int | float)}


def redecode(
    reader: TraceReader,
    decoder: FrameDecoder,
    direction: Direction = "auto",
    node: str | None = None,
    progress: ProgressFn | None = None,
) -> Iterator[Decoded]:
    """Decode the chosen frames of a trace with ``decoder``, in log-time order."""
    total = reader.topics().get(FRAMES_TOPIC, 0)
    tick = _ticker(progress, total)
    for done, (t_ns, frame) in enumerate(iter_frames(reader, direction, node), start=1):
        try:
            arb_id, data = int(frame["id"]), bytes(frame["data"])
            who, direction_ = str(frame["node"]), str(frame["direction"])
        except (KeyError, TypeError, ValueError) as exc:  # a damaged file's valid JSON
            raise TraceError(
                f"{reader.path}: {FRAMES_TOPIC}: frame at {t_ns} ns is malformed: {exc!r}"
            ) from exc
        name, status, signals = decoder.decode(arb_id, data)
        yield Decoded(t_ns, who, direction_, arb_id, name, status, signals)
        tick(done)


def redecode_to_mcap(
    reader: TraceReader,
    decoder: FrameDecoder,
    out: str | Path,
    direction: Direction = "auto",
    node: str | None = None,
    progress: ProgressFn | None = None,
) -> dict[str, int]:
    """A copy of the trace whose ``/can/decoded/*`` topics come from ``decoder``'s DBC.

    Every other topic, the metadata and the attachments are copied; the new DBC is attached
    and a ``decode`` metadata record names it and the frame selection.

    Returns
    -------
    dict
        Decoded message count per status (``ok``, ``unknown_id``, ``wrong_crc``, ...).
    """
    counts: dict[str, int] = {}
    decoded = iter(redecode(reader, decoder, direction, node, progress))
    pending = next(decoded, None)
    schemas = _record_fields(reader)
    fixed = _fixed_schemas(reader, schemas)
    clock = reader.clock  # the copy keeps the source's anchor (a "receive" clock becomes a
    # plant clock on the same anchor: the copy's log times are anchor + plant time)
    with TraceWriter(
        out,
        profile="hilcan",
        flush_interval_s=0,
        clock="absolute" if clock is None or clock.log_time == "absolute" else "plant",
        anchor_ns=clock.anchor_ns if clock is not None else None,
    ) as trace:
        for name, data in reader.metadata().items():
            if name != CLOCK_METADATA:
                trace.metadata(name, data)
        for attachment in reader.attachments().values():
            trace.attach(
                attachment.name,
                attachment.data,
                attachment.media_type,
                log_time_ns=attachment.log_time_ns,
            )
        trace.attach(decoder.path.name, decoder.path.read_bytes(), "text/plain")
        trace.metadata(
            "decode",
            {
                "dbc": str(decoder.path),
                "direction": direction,
                "node": node or "",
                "note": decoder.note,
            },
        )
        for topic, t_ns, message in reader.messages(
            t for t in reader.topics() if not t.startswith(DECODED_PREFIX)
        ):
            while pending is not None and pending.t_ns <= t_ns:
                _write_decoded(trace, pending, counts)
                pending = next(decoded, None)
            if topic == FRAMES_TOPIC:
                trace.frame(
                    t_ns,
                    int(message["id"]),
                    bytes(message["data"]),
                    message["direction"],
                    str(message["node"]),
                    bool(message.get("extended", True)),
                )
            elif topic == EVENTS_TOPIC:
                trace.event(t_ns, str(message.get("kind")), message.get("detail") or {})
            elif topic in fixed:  # not a flat record (/tf, /robot_description): as it is
                trace.message(t_ns, topic, fixed[topic], message)
            else:
                fields = schemas.get(topic)
                values = {k: v for k, v in message.items() if k != "timestamp"}
                if fields is not None:
                    values = {k: values.get(k, math.nan) for k in fields}
                trace.record(t_ns, topic, values, fields)
        while pending is not None:
            _write_decoded(trace, pending, counts)
            pending = next(decoded, None)
    return counts


def _write_decoded(trace: TraceWriter, d: Decoded, counts: dict[str, int]) -> None:
    counts[d.status] = counts.get(d.status, 0) + 1
    if d.status == "ok" and d.message is not None:
        trace.signals(d.t_ns, d.message, d.signals)


def _record_fields(reader: TraceReader) -> dict[str, Any]:
    """Field types of each record topic from its schema, JSON or protobuf (so a copy keeps
    the schema)."""
    from mcap.reader import make_reader

    out: dict[str, Any] = {}
    with open(reader.path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None:
        return out
    for channel in summary.channels.values():
        schema = summary.schemas.get(channel.schema_id)
        if schema is not None and schema.encoding == "protobuf":
            from . import _proto

            found = _proto.record_fields(schema.name, bytes(schema.data))
            if found is not None:
                out[channel.topic] = found
            continue
        if schema is None or schema.encoding != "jsonschema":
            continue
        try:
            props = json.loads(schema.data).get("properties", {})
        except ValueError:
            continue
        fields = {
            k: p.get("type")
            for k, p in props.items()
            if k != "timestamp" and p.get("type") in ("number", "integer", "boolean", "string")
        }
        if len(fields) == len(props) - 1:
            out[channel.topic] = fields
    return out


def _fixed_schemas(reader: TraceReader, records: Mapping[str, Any]) -> dict[str, Any]:
    """The JSON schema (titled with its name) of each topic that is neither a flat record
    nor frames or events: copied message for message."""
    from mcap.reader import make_reader

    out: dict[str, Any] = {}
    with open(reader.path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None:
        return out
    for channel in summary.channels.values():
        schema = summary.schemas.get(channel.schema_id)
        if (
            schema is None
            or schema.encoding != "jsonschema"
            or channel.topic in records
            or channel.topic in (FRAMES_TOPIC, EVENTS_TOPIC)
        ):
            continue
        try:
            data = json.loads(schema.data)
        except ValueError:
            continue
        if isinstance(data, dict):
            out[channel.topic] = {**data, "title": schema.name}
    return out


def write_table(rows: Iterable[Decoded], signal_names: Sequence[str], stream: TextIO) -> int:
    """Decoded frames as CSV: t_s, node, direction, id, message, status, then one column per
    signal (empty where the frame's message has no such signal). Returns the row count."""
    writer = csv.writer(stream)
    writer.writerow(["t_s", "node", "direction", "id", "message", "status", *signal_names])
    n = 0
    for d in rows:
        writer.writerow(
            [
                f"{d.t_ns / 1e9:.9f}",
                d.node,
                d.direction,
                f"0x{d.arb_id:08X}",
                d.message or "",
                d.status,
                *(_fmt(d.signals.get(s)) for s in signal_names),
            ]
        )
        n += 1
    return n


def _fmt(value: float | None) -> str:
    return "" if value is None else repr(value)
