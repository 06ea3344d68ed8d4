"""An MCAP file writer whose memory does not grow with the length of the recording.

``mcap.writer.Writer`` keeps one :class:`~mcap.records.ChunkIndex` object per chunk until
``finish()``; a trace closed into a chunk every 50 ms holds 72,000 of them after an hour
(about 130 MB). :class:`McapStream` writes the same file layout (schemas and channels in the
data section, chunks each followed by their message indexes, metadata and attachments, then a
summary with repeated schemas and channels, statistics, chunk/attachment/metadata indexes and
summary offsets) but spills each chunk index, serialised, to an anonymous temporary file next
to the trace and copies them into the summary at :meth:`finish`. What stays in memory is the
open chunk, the schemas and channels, one counter per channel, and the (few) metadata and
attachment indexes.

The temporary file is unlinked while open (``tempfile.TemporaryFile``), so a killed process
leaves nothing behind but the trace, which :func:`~can_bridge.trace.recover` reads without
any index.

Not thread-safe: one thread (the trace's writer thread) owns it.
"""

from __future__ import annotations

import struct
import tempfile
import zlib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from ._mcapfile import MAGIC

if TYPE_CHECKING:  # not imported at run time: the writer process starts faster without it
    from mcap.writer import CompressionType

#: Message record: opcode, length, channel id, sequence, log time, publish time (then data).
_MESSAGE = struct.Struct("<BQHIQQ")
_MESSAGE_BODY = _MESSAGE.size - 9
_INDEX_ENTRY = struct.Struct("<QQ")
_RECORD_HEAD = struct.Struct("<BQ")
#: zstd level of the chunks: on a run's chunks here, level 1 compressed 21 % faster than the
#: default 3 (one compressor reused), and as small (ratio 3.99 against 3.91).
ZSTD_LEVEL = 1


class McapStream:
    """Write a chunked, indexed MCAP file with a constant memory footprint.

    Parameters
    ----------
    stream
        Binary file opened for writing at its start.
    path
        The file's path: the directory of the spilled chunk indexes and error messages.
    compression
        Chunk compression.
    chunk_size
        Uncompressed bytes after which :meth:`message` closes the open chunk.
    """

    def __init__(
        self,
        stream: BinaryIO,
        path: Path,
        compression: CompressionType | str,
        chunk_size: int,
    ) -> None:
        self._out = stream
        # "ZSTD", "LZ4" or "NONE": mcap's CompressionType, or its name in either case
        self._compression: str = str(getattr(compression, "name", compression)).upper()
        if self._compression not in ("ZSTD", "LZ4", "NONE"):
            raise ValueError(f"{path}: unknown chunk compression {compression!r}")
        self._zstd: Any = None  # the compressor, made with the first chunk (one per stream)
        self._chunk_size = chunk_size
        self._offset = 0
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._counts: dict[int, int] = {}
        self._message_count = 0
        self._start_time = 0
        self._end_time = 0
        self._chunk_count = 0
        self._index_spill = tempfile.TemporaryFile(  # noqa: SIM115 - closed in finish()
            dir=path.parent, prefix=f".{path.name}.idx-"
        )
        self._index_bytes = 0
        self._reset_chunk()

    # -- data section ----------------------------------------------------------------------

    def start(self, profile: str, library: str) -> None:
        """Magic and Header record."""
        self._emit(MAGIC)
        self._emit_record(Header(profile=profile, library=library))

    def schema(self, schema_id: int, name: str, encoding: str, data: bytes) -> None:
        """Write a Schema record (outside chunks, so it precedes every chunk that uses it)."""
        schema = Schema(id=schema_id, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._emit_record(schema)

    def channel(
        self,
        channel_id: int,
        topic: str,
        message_encoding: str,
        schema_id: int,
        metadata: Mapping[str, str] | None = None,
    ) -> None:
        """Write a Channel record (outside chunks)."""
        channel = Channel(
            id=channel_id,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata or {}),
        )
        self._channels.append(channel)
        self._counts[channel_id] = 0
        self._emit_record(channel)

    def message(
        self, channel_id: int, log_time: int, publish_time: int, data: bytes, sequence: int = 0
    ) -> None:
        """Append one Message record to the open chunk (closing it past ``chunk_size``)."""
        chunk = self._chunk
        entries = self._chunk_index.get(channel_id)
        if entries is None:
            entries = self._chunk_index[channel_id] = bytearray()
        entries += _INDEX_ENTRY.pack(log_time, len(chunk))
        chunk += _MESSAGE.pack(
            Opcode.MESSAGE, _MESSAGE_BODY + len(data), channel_id, sequence, log_time, publish_time
        )
        chunk += data
        if self._chunk_messages == 0:
            self._chunk_start = self._chunk_end = log_time
        elif log_time < self._chunk_start:
            self._chunk_start = log_time
        elif log_time > self._chunk_end:
            self._chunk_end = log_time
        self._chunk_messages += 1
        self._counts[channel_id] += 1
        if len(chunk) >= self._chunk_size:
            self.close_chunk()

    def append_block(
        self,
        append: Callable[..., tuple[int, int, int, int, int, int, int]],
        block: bytes,
        offset: int,
        frames_channel: int,
        nodes_json: tuple[bytes, ...],
        shapes: dict[int, tuple[tuple[bytes, ...], tuple[type, ...]]],
        max_messages: int,
    ) -> tuple[int, int, int, int, int]:
        """Append a binary block's records from ``offset`` as Message records, with the
        compiled ``append`` (``hc_mcapblock.h``: the bytes :meth:`message` would append), closing
        the chunk when it is full; returns ``(offset, messages, last_t, last_log_t, why)``
        (``why`` 2: the record at ``offset`` is the caller's to write)."""
        offset, n, lo, hi, last_t, last_log_t, why = append(
            block,
            offset,
            frames_channel,
            nodes_json,
            shapes,
            self._chunk,
            self._chunk_index,
            self._counts,
            self._chunk_size,
            max_messages,
        )
        if n:
            if self._chunk_messages == 0:
                self._chunk_start, self._chunk_end = lo, hi
            else:
                self._chunk_start = min(self._chunk_start, lo)
                self._chunk_end = max(self._chunk_end, hi)
            self._chunk_messages += n
        if why == 1:  # the chunk is full
            self.close_chunk()
        return offset, n, last_t, last_log_t, why

    def metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Write a Metadata record."""
        offset = self._offset
        length = self._emit_record(Metadata(name=name, metadata=dict(data)))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def attachment(
        self,
        name: str,
        media_type: str,
        data: bytes,
        log_time: int,
        create_time: int | None = None,
    ) -> None:
        """Write an Attachment record (created at ``log_time`` unless ``create_time`` says)."""
        offset = self._offset
        create_time = log_time if create_time is None else create_time
        record = Attachment(
            create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data
        )
        length = self._emit_record(record)
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=offset,
                length=length,
                create_time=create_time,
                log_time=log_time,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )

    def close_chunk(self) -> None:
        """Compress and write the open chunk and its message indexes (no-op when empty)."""
        if self._chunk_messages == 0:
            return
        raw = bytes(self._chunk)
        if self._compression == "LZ4":
            import lz4.frame

            name, packed = "lz4", lz4.frame.compress(raw)
        elif self._compression == "ZSTD":
            if self._zstd is None:
                import zstandard

                self._zstd = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
            name, packed = "zstd", self._zstd.compress(raw)
        else:
            name, packed = "", raw
        chunk_start = self._offset
        encoded = name.encode()
        body = b"".join(
            (
                struct.pack("<QQQI", self._chunk_start, self._chunk_end, len(raw), zlib.crc32(raw)),
                struct.pack("<I", len(encoded)),
                encoded,
                struct.pack("<Q", len(packed)),
                packed,
            )
        )
        self._emit(_RECORD_HEAD.pack(Opcode.CHUNK, len(body)) + body)
        chunk_length = self._offset - chunk_start
        index_start = self._offset
        offsets: list[bytes] = []
        for channel_id, entries in self._chunk_index.items():
            offsets.append(struct.pack("<HQ", channel_id, self._offset))
            head = _RECORD_HEAD.pack(Opcode.MESSAGE_INDEX, 6 + len(entries))
            self._emit(head + struct.pack("<HI", channel_id, len(entries)) + entries)
        index_body = b"".join(
            (
                struct.pack(
                    "<QQQQI",
                    self._chunk_start,
                    self._chunk_end,
                    chunk_start,
                    chunk_length,
                    10 * len(offsets),
                ),
                *offsets,
                struct.pack("<QI", self._offset - index_start, len(encoded)),
                encoded,
                struct.pack("<QQ", len(packed), len(raw)),
            )
        )
        record = _RECORD_HEAD.pack(Opcode.CHUNK_INDEX, len(index_body)) + index_body
        self._index_spill.write(record)
        self._index_bytes += len(record)
        if self._message_count == 0:
            self._start_time, self._end_time = self._chunk_start, self._chunk_end
        else:
            self._start_time = min(self._start_time, self._chunk_start)
            self._end_time = max(self._end_time, self._chunk_end)
        self._message_count += self._chunk_messages
        self._chunk_count += 1
        self._reset_chunk()

    def flush(self) -> None:
        """Close the open chunk and hand the file's buffer to the kernel."""
        self.close_chunk()
        self._out.flush()

    # -- summary -------------------------------------------------------------------------------

    def finish(self) -> None:
        """Close the open chunk, then write DataEnd, the summary section, footer and magic."""
        self.close_chunk()
        self._emit_record(DataEnd(data_section_crc=0))
        summary_start = self._offset
        crc = 0
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: list[bytes]) -> None:
            nonlocal crc
            start = self._offset
            for data in records:
                crc = zlib.crc32(data, crc)
                self._emit(data)
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode, group_start=start, group_length=self._offset - start
                )
            )

        group(Opcode.SCHEMA, [_bytes(s) for s in self._schemas])
        group(Opcode.CHANNEL, [_bytes(c) for c in self._channels])
        statistics = Statistics(
            attachment_count=len(self._attachment_indexes),
            channel_count=len(self._channels),
            channel_message_counts=dict(self._counts),
            chunk_count=self._chunk_count,
            message_count=self._message_count,
            metadata_count=len(self._metadata_indexes),
            message_start_time=self._start_time,
            message_end_time=self._end_time,
            schema_count=len(self._schemas),
        )
        group(Opcode.STATISTICS, [_bytes(statistics)])
        # The chunk indexes, copied from the spill file in blocks (never all in memory).
        start = self._offset
        self._index_spill.seek(0)
        while block := self._index_spill.read(1 << 20):
            crc = zlib.crc32(block, crc)
            self._emit(block)
        offsets.append(
            SummaryOffset(
                group_opcode=Opcode.CHUNK_INDEX,
                group_start=start,
                group_length=self._offset - start,
            )
        )
        self._index_spill.close()
        group(Opcode.ATTACHMENT_INDEX, [_bytes(i) for i in self._attachment_indexes])
        group(Opcode.METADATA_INDEX, [_bytes(i) for i in self._metadata_indexes])
        summary_offset_start = self._offset
        for offset in offsets:
            data = _bytes(offset)
            crc = zlib.crc32(data, crc)
            self._emit(data)
        footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_head, crc)
        self._emit_record(
            Footer(
                summary_start=summary_start,
                summary_offset_start=summary_offset_start,
                summary_crc=crc,
            )
        )
        self._emit(MAGIC)
        self._out.flush()

    def discard(self) -> None:
        """Drop the spill file without finishing (the trace file stays as written)."""
        if not self._index_spill.closed:
            self._index_spill.close()

    @property
    def chunk_count(self) -> int:
        """Chunks written so far."""
        return self._chunk_count

    # -- internals -------------------------------------------------------------------------

    def _reset_chunk(self) -> None:
        self._chunk = bytearray()
        self._chunk_index: dict[int, bytearray] = {}
        self._chunk_messages = 0
        self._chunk_start = 0
        self._chunk_end = 0

    def _emit(self, data: bytes) -> None:
        self._out.write(data)
        self._offset += len(data)

    def _emit_record(self, record: object) -> int:
        data = _bytes(record)
        self._emit(data)
        return len(data)


def _bytes(record: object) -> bytes:
    """One mcap record serialised with mcap's own record classes."""
    builder = RecordBuilder()
    record.write(builder)  # type: ignore[attr-defined]
    return builder.end()
