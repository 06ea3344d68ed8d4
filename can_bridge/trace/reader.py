"""Read hilcan MCAP traces (or any MCAP file with JSON or protobuf messages).

A message reads as a dict either way: a protobuf message as its JSON form would read
(:meth:`can_bridge.trace._proto.Codec.decode`).

Times: a hilcan trace says in its ``hilcan.clock`` metadata record what its log time is (a
wall-clock anchor plus plant time, or the receive time); its publish time is plant time. The
reader gives plant time (the publish time) for such a file, and the log time for any other
MCAP file (older hilcan traces, whose log time was plant time, included), so that two runs
of one scenario compare equal whatever their anchors.
"""

from __future__ import annotations

import contextlib
import json
import json.scanner
import re
import struct
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Schema

from hilcan.errors import TraceError

from . import _mcapread
from ._mcapfile import inspect
from ._schema import CLOCK_METADATA

#: What damaged bytes surface as while mcap reads: its own errors, a failed decompression
#: (lz4 raises RuntimeError, zstandard ZstdError), bad UTF-8 in a record, an unknown channel
#: or schema id, a huge length, a seek to a negative offset (OSError).
_DAMAGED: tuple[type[Exception], ...] = (
    McapError,
    struct.error,
    ValueError,
    KeyError,
    MemoryError,
    RuntimeError,
    OSError,
)
with contextlib.suppress(ImportError):  # zstandard is optional
    from zstandard import ZstdError

    _DAMAGED += (ZstdError,)

_PATH = re.compile(r"[^.\[\]]+(?:\.[^.\[\]]+|\[\d+\])*")
_PATH_PART = re.compile(r"([^.\[\]]+)|\[(\d+)\]")


#: Uncompressed chunk bytes a reader keeps unpacked between calls (a ten-second run's trace
#: is a few MB; an hour's is read anew each time).
CHUNK_CACHE_BYTES = 64 * 1024 * 1024
#: :meth:`TraceReader.series` keeps the decoded messages of its last topic up to this many.
SERIES_CACHE_MESSAGES = 100_000


@dataclass(frozen=True)
class TraceClock:
    """What the times of a trace mean (its ``hilcan.clock`` metadata record)."""

    log_time: str
    """``"plant"`` (anchor + plant time), ``"receive"`` (wall clock) or ``"absolute"``."""
    anchor_ns: int
    """Wall-clock anchor, Unix ns."""


@dataclass(frozen=True)
class TraceAttachment:
    """One attached file."""

    name: str
    media_type: str
    data: bytes
    log_time_ns: int


class TraceReader:
    """Read an MCAP trace.

    The file is checked when the reader is made; every method then opens it anew, so a
    reader holds no file handle between calls.

    Parameters
    ----------
    path
        The trace file.

    Raises
    ------
    TraceError
        The file is missing, is not an MCAP file, or is truncated (a writer that was killed
        leaves such a file: :func:`~can_bridge.trace.recover` makes a readable copy).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if inspect(self.path) == "truncated":
            raise TraceError(
                f"{self.path}: the MCAP file is truncated (its writer did not finish it, e.g. "
                "the process was killed); run can_bridge.trace.recover(src, dst) to salvage "
                "what it holds"
            )
        with self._open() as reader:
            self._summary = reader.get_summary()
            self.clock = _clock(reader) if self._has_clock() else None
        self._publish = self.clock is not None
        # the chunks read so far (a summary reads the file topic by topic), within a budget
        self._chunks = _mcapread.ChunkCache(CHUNK_CACHE_BYTES)
        # series(): the decoded messages of the topic it read last, when they are few (a
        # summary takes one topic field after field)
        self._series_topic: tuple[str, list[tuple[str, int, dict[str, Any]]]] | None = None
        # each channel's decode function and what it reads ("JSON", "a hilcan.CanFrame
        # protobuf message"), made on first read
        self._decoders: dict[int, tuple[Callable[[bytes], Any], str]] = {}

    def topics(self) -> dict[str, int]:
        """Message count per topic, sorted by topic."""
        counts: dict[str, int] = {}
        stats = self._summary.statistics if self._summary is not None else None
        if stats is not None and self._summary is not None:
            for channel_id, channel in self._summary.channels.items():
                count = stats.channel_message_counts.get(channel_id, 0)
                counts[channel.topic] = counts.get(channel.topic, 0) + count
        else:
            for topic, _, _, _ in self._raw_messages(None):
                counts[topic] = counts.get(topic, 0) + 1
        return dict(sorted(counts.items()))

    def messages(
        self, topics: Iterable[str] | None = None
    ) -> Iterator[tuple[str, int, dict[str, Any]]]:
        """Messages in log-time order, decoded (from JSON or protobuf), with their plant time.

        Parameters
        ----------
        topics
            Only these topics; all when None.

        Yields
        ------
        tuple
            ``(topic, t_ns, message)``: ``t_ns`` is plant time (the publish time) in a trace
            with a ``hilcan.clock`` record, else the log time.
        """
        decoders = self._decoders
        for topic, log_time, data, channel in self._raw_messages(topics):
            decoder = decoders.get(channel)
            if decoder is None:
                decoder = decoders[channel] = self._decoder(channel, topic)
            try:
                message = decoder[0](data)
            except ValueError as exc:
                raise TraceError(
                    f"{self.path}: {topic}: message at {log_time} ns is not {decoder[1]}: {exc}"
                ) from exc
            yield topic, log_time, message

    def series(self, topic: str, field: str) -> tuple[np.ndarray, np.ndarray]:
        """One field of one topic as arrays, ready to plot.

        Parameters
        ----------
        topic
            e.g. ``"/plant/truth"``.
        field
            Field name, or a path into nested fields: ``"timestamp.sec"``, ``"data[3]"``,
            ``"detail.latency_s"``.

        Returns
        -------
        t_s : numpy.ndarray
            Time of each message (as :meth:`messages` gives it) in seconds (float64,
            computed from integer ns).
        values : numpy.ndarray
            float64 (booleans as 0/1, missing or null as NaN) when the field is numeric,
            else the values as numpy makes them (e.g. strings).

        Raises
        ------
        TraceError
            The topic is not in the trace, or no message has the field.
        """
        parts = _parse_path(field, f"{self.path}: {topic}")
        times: list[int] = []
        values: list[Any] = []
        found = False
        first: dict[str, Any] | None = None
        if len(parts) == 1 and isinstance(parts[0], str):  # a top-level field: no path walk
            name = parts[0]
            for _, log_time, message in self._series_messages(topic):
                first = first if first is not None else message
                times.append(log_time)
                values.append(message.get(name) if isinstance(message, dict) else None)
            found = any(v is not None for v in values)
        else:
            for _, log_time, message in self._series_messages(topic):
                first = first if first is not None else message
                value = _lookup(message, parts)
                found = found or value is not None
                times.append(log_time)
                values.append(value)
        if first is None:
            raise TraceError(
                f"{self.path}: no messages on topic {topic!r}; topics: {sorted(self.topics())}"
            )
        if not found and not self._declared(topic, parts[0]):
            raise TraceError(f"{self.path}: {topic}: no field {field!r}; fields: {sorted(first)}")
        t_s = np.asarray(times, dtype=np.int64) / 1e9
        if all(v is None or isinstance(v, bool | int | float) for v in values):
            array = np.array([np.nan if v is None else float(v) for v in values])
        else:
            array = np.array(values)
        return t_s, array

    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata records by name; a repeated name with other content gets ``#2``, ``#3``."""
        with self._open() as reader:
            return _unique((m.name, dict(m.metadata)) for m in reader.iter_metadata())

    def attachments(self) -> dict[str, TraceAttachment]:
        """Attachments by name; a repeated name with other content gets ``#2``, ``#3``."""
        with self._open() as reader:
            return _unique(
                (a.name, TraceAttachment(a.name, a.media_type, bytes(a.data), a.log_time))
                for a in reader.iter_attachments()
            )

    # -- internals -------------------------------------------------------------------------

    def _series_messages(self, topic: str) -> Iterable[tuple[str, int, dict[str, Any]]]:
        """:meth:`messages` of one topic, kept for the next call when they are few."""
        if self._series_topic is not None and self._series_topic[0] == topic:
            return self._series_topic[1]
        if self.topics().get(topic, 0) > SERIES_CACHE_MESSAGES:
            return self.messages([topic])
        messages = list(self.messages([topic]))
        self._series_topic = (topic, messages)
        return messages

    def _has_clock(self) -> bool:
        if self._summary is None:
            return False
        return any(i.name == CLOCK_METADATA for i in self._summary.metadata_indexes)

    def _decoder(self, channel_id: int, topic: str) -> tuple[Callable[[bytes], Any], str]:
        """The decode function of a summary's channel (JSON when the file has no summary),
        and what it reads."""
        summary = self._summary
        channel = summary.channels.get(channel_id) if summary is not None else None
        if channel is None or summary is None:
            return _loads, "JSON"
        return self._make_decoder(
            channel.message_encoding, summary.schemas.get(channel.schema_id), topic
        )

    def _make_decoder(
        self, encoding: str, schema: Schema | None, topic: str
    ) -> tuple[Callable[[bytes], Any], str]:
        """The decode function of messages of ``encoding`` and ``schema``, and what it reads."""
        if encoding == "json":
            return _loads, "JSON"
        if encoding == "protobuf" and schema is not None:
            from . import _proto  # protobuf: imported when a trace has such a channel

            try:
                decode = _proto.decoder(schema.name, bytes(schema.data))
                return decode, f"a {schema.name} protobuf message"
            except ValueError as exc:
                raise TraceError(f"{self.path}: {topic}: {exc}") from exc
        raise TraceError(
            f"{self.path}: {topic}: message encoding {encoding!r} is not read here "
            "(JSON and protobuf are)"
        )

    def _declared(self, topic: str, name: str | int) -> bool:
        """True when a schema of ``topic`` declares the top-level field ``name``."""
        if self._summary is None:
            return False
        for channel in self._summary.channels.values():
            schema = self._summary.schemas.get(channel.schema_id)
            if channel.topic != topic or schema is None:
                continue
            if schema.encoding == "protobuf":
                from . import _proto

                fields = _proto.record_fields(schema.name, bytes(schema.data))
                if fields is not None and (name in fields or name == "timestamp"):
                    return True
                continue
            if schema.encoding != "jsonschema":
                continue
            try:
                properties = json.loads(schema.data).get("properties", {})
            except (ValueError, AttributeError):
                continue
            if name in properties:
                return True
        return False

    def _raw_messages(self, topics: Iterable[str] | None) -> Iterator[tuple[str, int, bytes, int]]:
        """``(topic, time, data, channel id)`` in log-time order."""
        wanted = None if topics is None else list(topics)
        publish = self._publish
        summary = self._summary
        if summary is not None and _mcapread.readable(summary):
            # the chunks through their indexes, records unpacked with struct (same order)
            names = {i: c.topic for i, c in summary.channels.items()}
            ids = None if wanted is None else [i for i, t in names.items() if t in wanted]
            with open(self.path, "rb") as stream:
                try:
                    for log_time, publish_time, channel, _, data in _mcapread.iter_messages(
                        stream, summary, ids, self._chunks
                    ):
                        yield names[channel], publish_time if publish else log_time, data, channel
                except _DAMAGED as exc:
                    raise TraceError(
                        f"{self.path}: damaged MCAP file: {type(exc).__name__}: {exc}"
                    ) from exc
            return
        with self._open() as reader:
            decoders = self._decoders
            for schema, channel, message in reader.iter_messages(
                topics=wanted, log_time_order=True
            ):
                if channel.id not in decoders:
                    decoders[channel.id] = self._make_decoder(
                        channel.message_encoding, schema, channel.topic
                    )
                t = message.publish_time if publish else message.log_time
                yield channel.topic, t, message.data, channel.id

    def _open(self) -> contextlib.AbstractContextManager[SeekingReader]:
        return _open(self.path)


@contextlib.contextmanager
def _open(path: Path) -> Iterator[SeekingReader]:
    """Open ``path`` with mcap's seeking reader; turn mcap's errors into TraceError."""
    with open(path, "rb") as stream:
        try:
            yield SeekingReader(stream)
        except _DAMAGED as exc:
            raise TraceError(f"{path}: damaged MCAP file: {type(exc).__name__}: {exc}") from exc


def _clock(reader: SeekingReader) -> TraceClock | None:
    for record in reader.iter_metadata():
        if record.name == CLOCK_METADATA:
            try:
                return TraceClock(
                    record.metadata.get("log_time", ""), int(record.metadata.get("anchor_ns", 0))
                )
            except ValueError:
                return None
    return None


_scan_object = json.scanner.make_scanner(json.JSONDecoder())


def _loads(data: bytes) -> Any:
    """``json.loads(data)``, the same value or error; a UTF-8 JSON object without
    surrounding white space (what a trace's messages are) goes straight to the decoder's
    scanner (json.loads first detects the encoding and strips white space, per message)."""
    if isinstance(data, bytes) and data[:1] == b"{":
        try:
            text = data.decode()
            value, end = _scan_object(text, 0)
        except (UnicodeDecodeError, StopIteration, ValueError):
            pass  # json.loads says why
        else:
            if end == len(text):
                return value
    return json.loads(data)


def _parse_path(field: str, where: str) -> list[str | int]:
    if not _PATH.fullmatch(field):
        raise TraceError(f"{where}: cannot parse field path {field!r} (use a.b or a[3])")
    return [name if name else int(index) for name, index in _PATH_PART.findall(field)]


def _lookup(message: Any, parts: list[str | int]) -> Any:
    value = message
    for part in parts:
        if isinstance(part, int):
            if not isinstance(value, list) or part >= len(value):
                return None
        elif not isinstance(value, dict):
            return None
        value = value[part] if isinstance(part, int) else value.get(part)
    return value


def _unique(items: Iterable[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, value in items:
        key, n = name, 1
        while key in out and out[key] != value:
            n += 1
            key = f"{name}#{n}"
        out[key] = value
    return out
