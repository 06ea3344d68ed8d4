"""The writing side of a trace: buffer items in, protobuf and JSON messages into an MCAP file out.

:class:`Sink` runs on the trace's writer thread, or in its writer process
(:mod:`can_bridge.trace._child`); :class:`~can_bridge.trace.TraceWriter` only builds the items.
An item is a plain tuple (picklable: numbers, bytes, strings, dicts), its first element its
kind:

``(FRAME, channel_id, t, log_t, arb_id, extended, data, direction, node)``
``(RECORD, channel_id, t, log_t, values)``: values a dict, or a tuple in the fields' order
``(EVENT, channel_id, t, log_t, kind, detail)``
``(MESSAGE, channel_id, t, log_t, payload)``: JSON bytes encoded by the caller
``(REGISTER, topic, channel_id, fields, schema_name, schema_data or None, schema_id)``
``(METADATA, name, data)``, ``(ATTACH, name, media_type, data, t)``
``(FLUSH, token)``: close the chunk, flush the file, then ``on_flush(token)``
``(NOTES, dropped, capacity, overflow)``: what :meth:`Sink.finish` records as metadata
``(BINARY, frames_channel_id, t, log_t, block, count, nodes)``: ``count`` frames and float
rows as the loop's compiled buffer appended them (``hc_trace.h``; ``t``, ``log_t``: the
last one's), expanded here into FRAME and RECORD items (``nodes``: the node names by index)

``/can/frames`` and every flat record whose names protobuf allows are protobuf channels
(:mod:`~can_bridge.trace._proto`); events, fixed-schema messages and the other records are
JSON.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import json
import logging
import math
import struct
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

from mcap.well_known import MessageEncoding, SchemaEncoding

from hilcan.errors import TraceError

from . import _schema
from ._mcapwrite import McapStream
from ._schema import CLOCK_METADATA, FieldType, clock_metadata

if TYPE_CHECKING:
    from mcap.writer import CompressionType

    from . import _proto

log = logging.getLogger("can_bridge.trace.writer")

FRAME, RECORD, EVENT, REGISTER, METADATA, ATTACH, FLUSH, NOTES, MESSAGE, BINARY = range(10)

TRACE_METADATA = "hilcan.trace"
"""Name of the metadata record with the records a writer dropped or rejected (when any)."""

#: Value types a record's fast path accepts as they are (numpy scalars take the full check).
_PLAIN = frozenset((float, int, bool, str))


def _compiled_module() -> Any:
    """The compiled codec's module (``can_bridge.protocol._ccodec``: ``hc_json.h``'s JSON
    encoders and ``hc_trace.h``'s loop-side buffer), or None when it is not built (the Python
    paths give the same bytes, slower).

    Loaded from its file: importing ``can_bridge.protocol`` would import cantools, which
    the writer process does not otherwise need (its start-up is on every run's wall time).
    """
    folder = Path(__file__).resolve().parent.parent / "protocol"
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = folder / f"_ccodec{suffix}"
        if not path.is_file():
            continue
        spec = importlib.util.spec_from_file_location("can_bridge.protocol._ccodec", path)
        if spec is None or spec.loader is None:
            return None
        module = importlib.util.module_from_spec(spec)
        try:
            spec.loader.exec_module(module)
        except ImportError:
            return None
        return module
    return None


_MODULE = _compiled_module()
#: ``json_record`` (a JSON channel's records), or None.
_COMPILED: Callable[..., bytes | None] | None = getattr(_MODULE, "json_record", None)
#: The loop-side buffer type (``hc_trace.h``), or None.
TRACE_BUFFER: Any = getattr(_MODULE, "TraceBuffer", None)


#: A protobuf record field's value type, as the compiled ``append_block`` checks it.
_PROTO_TYPES: dict[FieldType, type] = {
    "number": float,
    "integer": int,
    "boolean": bool,
    "string": str,
}


class _Channel:
    __slots__ = (
        "channel_id", "codec", "compiled", "fields", "format", "in_order", "shape", "topic"
    )  # fmt: skip

    def __init__(
        self,
        topic: str,
        channel_id: int,
        fields: dict[str, FieldType] | None,
        codec: _proto.Codec | None = None,
    ) -> None:
        self.topic = topic
        self.channel_id = channel_id
        self.fields = fields
        self.codec = codec  # a protobuf channel's
        # Field names and value types of the last record that passed the full check: a
        # record of the same shape needs no per-field check (the fast path), and is
        # formatted by the shape's template.
        self.shape: tuple[tuple[str, ...], tuple[type, ...]] | None = None
        self.format: Callable[[int, int, Mapping[str, Any]], str | None] | None = None
        # The same shape for the compiled encoder: names, b',"name":' fragments, types.
        self.compiled: tuple[tuple[str, ...], tuple[bytes, ...], tuple[type, ...]] | None = None
        self.in_order = False  # the compiled shape's names are the fields, in their order


def record_format(
    names: tuple[str, ...], types: tuple[type, ...]
) -> Callable[[int, int, Mapping[str, Any]], str | None]:
    """The JSON text of a record of one shape, from a %-template made once per shape.

    ``format(sec, nsec, values)`` gives the text the compact JSON encoder would give for
    ``{"timestamp": {"sec": sec, "nsec": nsec}, **values}`` (floats by their ``repr``, as
    the encoder does), or ``None`` when a float is not finite (the caller's full check
    then leaves it out). ``values`` must have the shape's keys, in order, and value types.
    """
    parts = ['{"timestamp":{"sec":%d,"nsec":%d}']
    floats, flags, texts = [], [], []
    for i, (name, kind) in enumerate(zip(names, types, strict=True)):
        key = json.dumps(name).replace("%", "%%")
        if kind is float:
            parts.append(f"{key}:%r")
            floats.append(i)
        elif kind is int:
            parts.append(f"{key}:%d")
        else:
            parts.append(f"{key}:%s")
            (flags if kind is bool else texts).append(i)
    template = ",".join(parts) + "}"
    isfinite = math.isfinite
    if len(floats) == len(names):

        def all_floats(sec: int, nsec: int, values: Mapping[str, Any]) -> str | None:
            v = tuple(values.values())
            if not all(map(isfinite, v)):
                return None
            return template % (sec, nsec, *v)

        return all_floats
    quote = json.dumps

    def mixed(sec: int, nsec: int, values: Mapping[str, Any]) -> str | None:
        v = list(values.values())
        for i in floats:
            if not isfinite(v[i]):
                return None
        for i in flags:
            v[i] = "true" if v[i] else "false"
        for i in texts:
            v[i] = quote(v[i])
        return template % (sec, nsec, *v)

    return mixed


#: A binary block's frame and row headers (``hc_trace.h``).
_FRAME_HEAD = struct.Struct("<BBBBIQQ")
_ROW_HEAD = struct.Struct("<BBHIQQ")
_BINARY_FRAME, _BINARY_ROW, _BINARY_RECORD = 1, 2, 3
#: append_block's answer: the record at its offset needs the Python path.
_BLOCK_PYTHON = 2
_TAGGED = struct.Struct("<Bq")
_DOUBLES = [struct.Struct(f"<{n}d") for n in range(256)]


def _tagged(block: bytes, offset: int, n: int) -> tuple[float | int | bool | str, ...]:
    """A binary record's ``n`` tagged values: ``d`` a double, ``q`` an int64, ``b`` a bool,
    ``s`` a string (its length; its UTF-8 follows the tagged values, in their order)."""
    values: list[float | int | bool | str] = []
    text = offset + 9 * n
    for k in range(offset, text, 9):
        tag, bits = _TAGGED.unpack_from(block, k)
        if tag == 0x64:  # "d"
            values.append(_DOUBLES[1].unpack_from(block, k + 1)[0])
        elif tag == 0x71:  # "q"
            values.append(bits)
        elif tag == 0x62:  # "b"
            values.append(bool(bits))
        elif tag == 0x73:  # "s"
            values.append(block[text : text + bits].decode())
            text += bits
        else:
            raise ValueError(f"trace block: no value tag {tag} at byte {k}")
    return tuple(values)


def record_at(
    block: bytes, offset: int, frames: int, nodes: tuple[str, ...]
) -> tuple[tuple[Any, ...], int]:
    """The FRAME or RECORD item of the block's record at ``offset`` (``frames``: the frames'
    channel id; ``nodes``: the node names by index), and where the next record starts.

    Raises
    ------
    ValueError
        No whole record there.
    """
    end = len(block)
    kind = block[offset] if offset < end else -1
    if kind == _BINARY_FRAME and offset + _FRAME_HEAD.size <= end:
        _, dlc, flags, node, arb_id, t, log_t = _FRAME_HEAD.unpack_from(block, offset)
        start = offset + _FRAME_HEAD.size
        if start + dlc <= end:
            direction = "tx" if flags & 2 else "rx"
            data = block[start : start + dlc]
            item = (FRAME, frames, t, log_t, arb_id, bool(flags & 1), data, direction, nodes[node])
            return item, start + dlc
    elif kind in (_BINARY_ROW, _BINARY_RECORD) and offset + _ROW_HEAD.size <= end:
        _, n, channel_id, text, t, log_t = _ROW_HEAD.unpack_from(block, offset)
        start = offset + _ROW_HEAD.size
        size = 8 * n if kind == _BINARY_ROW else 9 * n + text
        if start + size <= end:
            values = (
                _DOUBLES[n].unpack_from(block, start)
                if kind == _BINARY_ROW
                else _tagged(block, start, n)
            )
            return (RECORD, channel_id, t, log_t, values), start + size
    raise ValueError(f"trace block: no whole record at byte {offset} (kind {kind})")


def expand(items: Iterable[tuple[Any, ...]]) -> Iterator[tuple[Any, ...]]:
    """``items`` with every BINARY block replaced by the FRAME and RECORD items it holds
    (a row's values as a tuple of floats, in its topic's field order).

    Raises
    ------
    ValueError
        A block that is not a sequence of whole records.
    """
    for item in items:
        if item[0] != BINARY:
            yield item
            continue
        _, frames, _, _, block, count, nodes = item
        offset, n_records = 0, 0
        while offset < len(block):
            record, offset = record_at(block, offset, frames, nodes)
            yield record
            n_records += 1
        if n_records != count:
            raise ValueError(f"trace block: {n_records} records, {count} expected")


def compiled_shape(
    names: tuple[str, ...], types: tuple[type, ...]
) -> tuple[tuple[str, ...], tuple[bytes, ...], tuple[type, ...]]:
    """A record shape as the compiled ``json_record`` takes it: the names, each field's
    ``,"name":`` fragment (as :func:`record_format`'s template writes it), the types."""
    return names, tuple(f",{json.dumps(name)}:".encode() for name in names), types


class Sink:
    """Encode buffer items and write them into a chunked, indexed MCAP file.

    Parameters
    ----------
    stream
        The file, opened for writing at its start.
    path
        Its path (spill directory, error messages).
    compression
        Chunk compression.
    chunk_size
        Uncompressed bytes per chunk at most.
    profile, library
        MCAP header fields.
    clock, anchor_ns
        The ``hilcan.clock`` metadata record written after the header.
    on_flush
        Called with the token of each FLUSH item once the file is flushed.
    compiled
        Encode the loop's blocks, and the records of a JSON channel's known shape, with the
        compiled codec when it is built (the same bytes as the Python path: a test compares).
    """

    def __init__(
        self,
        stream: BinaryIO,
        path: Path,
        compression: CompressionType | str,
        chunk_size: int,
        *,
        profile: str,
        library: str,
        clock: _schema.Clock,
        anchor_ns: int,
        on_flush: Callable[[Any], None],
        compiled: bool = True,
    ) -> None:
        self.path = path
        self.stream = McapStream(stream, path, compression, chunk_size)
        self._file = stream
        self._on_flush = on_flush
        self._channels: dict[int, _Channel] = {}
        self._compiled = _COMPILED if compiled else None
        # append_block (hc_mcapblock.h): blocks straight into the chunk, with the shapes of
        # the channels it may write (channel -> (fragments, types) of a JSON channel, (types,)
        # of a protobuf one) and the node names in UTF-8
        self._append_block = getattr(_MODULE, "append_block", None) if self._compiled else None
        self._shapes: dict[int, tuple[tuple[Any, ...], ...]] = {}
        self._nodes_utf8: dict[tuple[str, ...], tuple[bytes, ...]] = {}
        self._written_in_blocks = 0
        # the protobuf codec of each schema written (a schema's data comes once)
        self._codecs: dict[int, _proto.Codec] = {}
        self.rejected: dict[str, int] = {}
        self.errors: list[TraceError] = []  # the first unreported one
        self.last_times = (0, 0)
        self.dirty = False
        self._notes: tuple[dict[str, int], int, str] | None = None
        try:
            self.stream.start(profile=profile, library=library)
            self.stream.metadata(CLOCK_METADATA, clock_metadata(clock, anchor_ns))
            self._file.flush()
        except OSError:
            self.stream.discard()
            raise

    def write(
        self, items: Iterable[tuple[Any, ...]], pause: Callable[[], None] | None = None
    ) -> int:
        """Encode and write ``items``; returns how many. ``pause``, when given, is called
        every few messages (the writer thread lets go of the GIL there)."""
        stream = self.stream
        channels = self._channels
        dumps = _schema.encode
        count = 0
        for item in self._blocks_written(items, pause) if self._append_block else expand(items):
            count += 1
            kind = item[0]
            if kind == FRAME:
                _, channel_id, t, log_t, arb_id, extended, data, direction, node = item
                sec, nsec = divmod(t, 1_000_000_000)
                codec = channels[channel_id].codec
                assert codec is not None
                payload = codec.encode_frame(
                    sec, nsec, arb_id, extended, data, direction, str(node)
                )
            elif kind == RECORD:
                # values: a dict, or a tuple in the topic's field order (TraceWriter.row)
                _, channel_id, t, log_t, values = item
                entry = channels[channel_id]
                sec, nsec = divmod(t, 1_000_000_000)
                if entry.codec is not None:
                    payload = self._proto_record(entry, sec, nsec, values)
                else:
                    payload = self._json_record(entry, sec, nsec, values)
                if payload is None:  # rejected, and counted
                    continue
            elif kind == EVENT:
                _, channel_id, t, log_t, event_kind, detail = item
                sec, nsec = divmod(t, 1_000_000_000)
                payload = dumps(
                    {"timestamp": {"sec": sec, "nsec": nsec}, "kind": event_kind, "detail": detail}
                )
            elif kind == MESSAGE:
                _, channel_id, t, log_t, payload = item
            else:
                self._file_record(item)
                continue
            stream.message(channel_id, log_t, t, payload)
            self.last_times = (t, log_t)
            self.dirty = True
            if pause is not None and count % 8 == 0:
                pause()
        count += self._written_in_blocks
        self._written_in_blocks = 0
        return count

    def _blocks_written(
        self, items: Iterable[tuple[Any, ...]], pause: Callable[[], None] | None
    ) -> Iterator[tuple[Any, ...]]:
        """``items``, each BINARY block appended to the chunk by the compiled
        ``append_block`` instead; what it leaves to the Python path (a record of a shape it
        does not know, a NaN) is yielded, in its place, for :meth:`write` to write."""
        append = self._append_block
        for item in items:
            if item[0] != BINARY:
                yield item
                continue
            _, frames, _, _, block, count, nodes = item
            names = self._nodes_utf8.get(nodes)
            if names is None:
                names = self._nodes_utf8[nodes] = tuple(str(n).encode() for n in nodes)
            offset, end, seen = 0, len(block), 0
            most = 8 if pause is not None else 1 << 30
            while offset < end:
                offset, n, last_t, last_log_t, why = self.stream.append_block(
                    append, block, offset, frames, names, self._shapes, most
                )
                seen += n
                self._written_in_blocks += n
                if n:
                    self.last_times = (last_t, last_log_t)
                    self.dirty = True
                if why == _BLOCK_PYTHON:
                    record, offset = record_at(block, offset, frames, nodes)
                    seen += 1
                    yield record
                if pause is not None:
                    pause()
            if seen != count:
                raise ValueError(f"trace block: {seen} records, {count} expected")

    def _json_record(
        self, entry: _Channel, sec: int, nsec: int, values: Mapping[str, Any] | tuple[Any, ...]
    ) -> bytes | None:
        """A JSON channel's record, or None when it is rejected (counted): the compiled
        writer for a shape it knows, the topic's format for a known shape without it, else
        the full check (which learns the shape for the next record)."""
        compiled_record = self._compiled
        compiled = entry.compiled
        payload = None
        if type(values) is tuple:
            if compiled is not None and entry.in_order:
                payload = compiled_record(*compiled, sec, nsec, values)
            if payload is not None:
                return payload
            assert entry.fields is not None
            values = dict(zip(entry.fields, values, strict=True))
        elif compiled is not None:
            payload = compiled_record(*compiled, sec, nsec, values)
            if payload is not None:
                return payload
        # here: another shape, or a NaN (the full check below leaves it out)
        shape = (tuple(values), tuple(map(type, values.values())))
        if compiled is None and shape == entry.shape:
            assert entry.format is not None
            text = entry.format(sec, nsec, values)
            if text is not None:  # else a NaN: as above
                return text.encode()
        assert entry.fields is not None
        message: dict[str, Any] = {"timestamp": {"sec": sec, "nsec": nsec}}
        try:
            message.update(_schema.conform(values, entry.fields, f"{self.path}: {entry.topic}"))
        except TraceError as exc:
            self._reject(entry.topic, exc)
            return None
        if all(type_ in _PLAIN for type_ in shape[1]):
            entry.shape = shape
            entry.format = record_format(*shape)
            if compiled_record is not None:
                entry.compiled = compiled_shape(*shape)
                entry.in_order = shape[0] == tuple(entry.fields)
                self._shape_changed(entry)
        return _schema.encode(message)

    def _proto_record(
        self, entry: _Channel, sec: int, nsec: int, values: Mapping[str, Any] | tuple[Any, ...]
    ) -> bytes | None:
        """A protobuf channel's record, or None when it is rejected (counted)."""
        assert entry.fields is not None
        assert entry.codec is not None
        where = f"{self.path}: {entry.topic}"
        if type(values) is tuple:
            values = dict(zip(entry.fields, values, strict=True))
        try:
            conformed = _schema.conform(values, entry.fields, where)
        except TraceError as exc:
            self._reject(entry.topic, exc)
            return None
        try:
            try:
                return entry.codec.encode(sec, nsec, conformed)
            except UnicodeEncodeError:  # a lone surrogate has no UTF-8: U+FFFD in its place
                from ._proto import utf8_safe

                safe = {k: utf8_safe(v) if type(v) is str else v for k, v in conformed.items()}
                return entry.codec.encode(sec, nsec, safe)
        except (TypeError, ValueError) as exc:  # e.g. an integer beyond int64
            self._reject(entry.topic, TraceError(f"{where}: record not encodable: {exc}"))
            return None

    def _shape_changed(self, entry: _Channel) -> None:
        """Keep ``append_block``'s shapes: a channel whose compiled shape is its fields' order."""
        if entry.in_order and entry.compiled is not None:
            self._shapes[entry.channel_id] = (entry.compiled[1], entry.compiled[2])
        else:
            self._shapes.pop(entry.channel_id, None)

    def flush(self) -> None:
        """Close the open chunk and flush the file (when anything was written since)."""
        if self.dirty:
            self.stream.flush()
            self.dirty = False

    def finish(self) -> None:
        """Write the ``hilcan.trace`` notes (when any), the summary and the footer."""
        notes = self.notes()
        if notes:
            self.stream.metadata(TRACE_METADATA, notes)
        self.stream.finish()

    def discard(self) -> None:
        """Drop the chunk-index spill without finishing."""
        self.stream.discard()

    def notes(self) -> dict[str, str]:
        """The ``hilcan.trace`` metadata: drops (as the last NOTES item said) and rejections."""
        notes: dict[str, str] = {}
        dropped, capacity, overflow = self._notes or ({}, 0, "")
        if dropped:
            notes["dropped_total"] = str(sum(dropped.values()))
            notes.update({f"dropped {k}": str(v) for k, v in sorted(dropped.items())})
        if self.rejected:
            notes.update({f"rejected {k}": str(v) for k, v in sorted(self.rejected.items())})
        if notes and capacity:
            notes["buffer_records"] = str(capacity)
            notes["overflow"] = overflow
        return notes

    def take_error(self) -> TraceError | None:
        """The first rejection not reported yet (then forgotten)."""
        if not self.errors:
            return None
        error, self.errors = self.errors[0], []
        return error

    def _reject(self, topic: str, exc: TraceError) -> None:
        self.rejected[topic] = self.rejected.get(topic, 0) + 1
        if self.rejected[topic] == 1:
            log.warning("%s", exc)
        if not self.errors:
            self.errors.append(exc)

    def _file_record(self, item: tuple[Any, ...]) -> None:
        kind = item[0]
        if kind == REGISTER:
            _, topic, channel_id, fields, schema_name, data, schema_id = item
            # protobuf: imported here, in the writer (not by every process that imports this)
            from . import _proto

            protobuf = (fields is None and schema_name == _proto.FRAME_NAME) or (
                fields is not None and _proto.usable(schema_name, fields)
            )
            if data is not None:
                if protobuf:
                    data = (
                        _proto.frame_schema()
                        if fields is None
                        else _proto.record_schema(schema_name, fields)
                    )
                    self._codecs[schema_id] = _proto.Codec(schema_name, data)
                    self.stream.schema(schema_id, schema_name, _proto.ENCODING, data)
                else:
                    self.stream.schema(schema_id, schema_name, SchemaEncoding.JSONSchema, data)
            codec = self._codecs.get(schema_id) if protobuf else None
            encoding = _proto.ENCODING if codec is not None else MessageEncoding.JSON
            self.stream.channel(channel_id, topic, encoding, schema_id)
            self._channels[channel_id] = _Channel(topic, channel_id, fields, codec)
            if codec is not None and fields is not None:
                self._shapes[channel_id] = (tuple(_PROTO_TYPES[k] for k in fields.values()),)
        elif kind == METADATA:
            self.stream.metadata(item[1], item[2])
        elif kind == ATTACH:
            _, name, media_type, data, t = item
            self.stream.attachment(name, media_type, data, t)
        elif kind == FLUSH:
            self.stream.flush()
            self.dirty = False
            self._on_flush(item[1])
            return
        elif kind == NOTES:
            self._notes = (dict(item[1]), int(item[2]), str(item[3]))
            return
        self.dirty = True
