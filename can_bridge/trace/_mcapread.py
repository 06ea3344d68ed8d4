"""Read the messages of an indexed MCAP file chunk by chunk, without building record objects.

``mcap``'s :class:`~mcap.reader.SeekingReader` parses every record of a chunk into a
dataclass through a byte stream and orders them through a heap of Python objects; a
summary or a merge of a ten-second run spends seconds there. :func:`iter_messages` reads
the same chunks (found through the summary's chunk indexes), unpacks each message record
with one ``struct`` call, and yields plain tuples in the order the seeking reader gives
with ``log_time_order=True``: by log time, then by the offset of the chunk in the file,
then by the position in the chunk. Chunks that do not overlap in time (what a hilcan
writer makes) pass straight through; overlapping ones go through a heap.

A file without chunk indexes is not read here (:func:`readable` says so): the caller
falls back to ``mcap``'s reader.
"""

from __future__ import annotations

import heapq
import operator
import struct
from collections.abc import Collection, Iterator
from typing import BinaryIO

from mcap.reader import Summary
from mcap.records import ChunkIndex

_RECORD_HEAD = struct.Struct("<BQ")
#: Chunk record after its opcode and length: start, end, uncompressed size, CRC.
_CHUNK_HEAD = struct.Struct("<QQQI")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
#: Message record body up to its data: channel id, sequence, log time, publish time.
_MESSAGE_HEAD = struct.Struct("<HIQQ")
_OP_MESSAGE = 0x05
_OP_MESSAGE_INDEX = 0x07
#: Message index record body up to its entries: channel id, entries' length in bytes.
_INDEX_HEAD = struct.Struct("<HI")
#: One message index entry: log time, offset of the record in the uncompressed chunk.
_INDEX_ENTRY = struct.Struct("<QQ")

#: ``(log_time, publish_time, channel_id, sequence, data)``
RawMessage = tuple[int, int, int, int, bytes]


def readable(summary: Summary | None) -> bool:
    """True when the file has the chunk indexes :func:`iter_messages` reads by."""
    return summary is not None and bool(summary.chunk_indexes)


class ChunkCache:
    """The chunks read so far, unpacked, up to ``budget_bytes`` of uncompressed records.

    A reader that reads a file several times over (a summary takes one topic after another)
    then decompresses each chunk once. A read of some channels takes their records through
    the chunk's message indexes (the records of the other channels are not unpacked); a read
    of all keeps the chunk's messages unpacked too.
    """

    def __init__(self, budget_bytes: int) -> None:
        self.budget_bytes = budget_bytes
        self.chunks: dict[int, _Chunk] = {}
        self._used = 0

    def get(
        self, stream: BinaryIO, chunk: ChunkIndex, wanted: frozenset[int] | None = None
    ) -> list[RawMessage]:
        """The messages of ``chunk`` (of the channels ``wanted``, all when None) in file
        order, from the cache or read (and kept while room is left)."""
        kept = self.chunks.get(chunk.chunk_start_offset)
        if kept is None:
            kept = _Chunk(stream, chunk)
            if self._used + chunk.uncompressed_size <= self.budget_bytes:
                self.chunks[chunk.chunk_start_offset] = kept
                self._used += chunk.uncompressed_size
        if wanted is None:
            if kept.messages is None:
                kept.messages = _records(kept.raw, chunk, None)
            return list(kept.messages)
        if kept.messages is not None:
            return [m for m in kept.messages if m[2] in wanted]
        return kept.select(stream, wanted)


class _Chunk:
    """One chunk's uncompressed records, and its message indexes once read."""

    def __init__(self, stream: BinaryIO, chunk: ChunkIndex) -> None:
        self.index = chunk
        self.raw = _chunk_records(stream, chunk)
        self.messages: list[RawMessage] | None = None
        self._offsets: dict[int, bytes] | None = None
        self._scan = False

    def select(self, stream: BinaryIO, wanted: frozenset[int]) -> list[RawMessage]:
        """The messages of the channels ``wanted``, in file order: through the message
        indexes when the chunk has them (and they are sound), else by scanning its records."""
        chunk = self.index
        if chunk.message_index_offsets and not self._scan:
            try:
                return self._indexed(stream, wanted)
            except (ValueError, struct.error):
                self._scan = True  # damaged indexes: this chunk is scanned from now on
        return _records(self.raw, chunk, wanted)

    def _indexed(self, stream: BinaryIO, wanted: frozenset[int]) -> list[RawMessage]:
        """:meth:`select` through the message indexes; ValueError when they are unsound."""
        chunk = self.index
        if self._offsets is None:
            self._offsets = _message_indexes(stream, chunk)
        offsets: set[int] = set()
        for channel in wanted:
            entries = self._offsets.get(channel)
            if entries is not None:
                offsets.update(offset for _, offset in _INDEX_ENTRY.iter_unpack(entries))
        raw, end = self.raw, len(self.raw)
        head, unpack_head, unpack = (
            _RECORD_HEAD.size,
            _RECORD_HEAD.unpack_from,
            _MESSAGE_HEAD.unpack_from,
        )
        body = _MESSAGE_HEAD.size
        out: list[RawMessage] = []
        for offset in sorted(offsets):
            if offset + head + body > end:
                raise ValueError(f"chunk at byte {chunk.chunk_start_offset}: an index overruns it")
            opcode, length = unpack_head(raw, offset)
            start = offset + head
            stop = start + length
            channel, sequence, log_time, publish = unpack(raw, start)
            if opcode != _OP_MESSAGE or stop > end or channel not in wanted:
                raise ValueError(
                    f"chunk at byte {chunk.chunk_start_offset}: its message index does not "
                    f"point at a message of channel {sorted(wanted)} (byte {offset})"
                )
            out.append((log_time, publish, channel, sequence, raw[start + body : stop]))
        return out


def iter_messages(
    stream: BinaryIO,
    summary: Summary,
    channel_ids: Collection[int] | None = None,
    cache: ChunkCache | None = None,
) -> Iterator[RawMessage]:
    """The messages of an indexed file in log-time order (ties: file order).

    Parameters
    ----------
    stream
        The file, opened for binary reading (seekable).
    summary
        Its summary (``readable(summary)`` must hold).
    channel_ids
        Only messages of these channels; all when None.
    cache
        Chunks already read, and where to keep those read now.

    Raises
    ------
    ValueError, struct.error
        A chunk is damaged or uses a compression not available here.
    """
    chunks = [
        c
        for c in summary.chunk_indexes
        if channel_ids is None
        or not c.message_index_offsets
        or any(i in c.message_index_offsets for i in channel_ids)
    ]
    chunks.sort(key=lambda c: (c.message_start_time, c.chunk_start_offset))
    wanted = None if channel_ids is None else frozenset(channel_ids)
    pending: list[tuple[int, int, int, int, int, int, bytes]] = []
    for n, chunk in enumerate(chunks):
        bound = (chunk.message_start_time, chunk.chunk_start_offset)
        while pending and pending[0][:2] < bound:
            log_time, _, _, publish, channel, sequence, data = heapq.heappop(pending)
            yield log_time, publish, channel, sequence, data
        if cache is None:
            messages = _chunk_messages(stream, chunk, wanted)
        else:
            messages = cache.get(stream, chunk, wanted)
        following = chunks[n + 1] if n + 1 < len(chunks) else None
        apart = following is None or (chunk.message_end_time, chunk.chunk_start_offset) < (
            following.message_start_time,
            following.chunk_start_offset,
        )
        if not pending and apart:
            # nothing else can come between: the chunk's own order (stable by log time)
            messages.sort(key=_log_time)
            yield from messages
            continue
        offset = chunk.chunk_start_offset
        for index, (log_time, publish, channel, sequence, data) in enumerate(messages):
            heapq.heappush(pending, (log_time, offset, index, publish, channel, sequence, data))
    while pending:
        log_time, _, _, publish, channel, sequence, data = heapq.heappop(pending)
        yield log_time, publish, channel, sequence, data


#: The sort key of a message: its log time (a C-level key: no Python call per message).
_log_time = operator.itemgetter(0)


def _chunk_messages(
    stream: BinaryIO, chunk: ChunkIndex, wanted: frozenset[int] | None
) -> list[RawMessage]:
    """The message records of one chunk, in file order."""
    return _records(_chunk_records(stream, chunk), chunk, wanted)


def _chunk_records(stream: BinaryIO, chunk: ChunkIndex) -> bytes:
    """The uncompressed records of one chunk."""
    stream.seek(chunk.chunk_start_offset)
    record = stream.read(chunk.chunk_length)
    if len(record) < chunk.chunk_length:
        raise ValueError(f"chunk at byte {chunk.chunk_start_offset} is cut off")
    pos = _RECORD_HEAD.size
    _, _, size, _ = _CHUNK_HEAD.unpack_from(record, pos)
    pos += _CHUNK_HEAD.size
    (name_length,) = _U32.unpack_from(record, pos)
    pos += _U32.size
    compression = record[pos : pos + name_length].decode()
    pos += name_length
    (records_length,) = _U64.unpack_from(record, pos)
    pos += _U64.size
    packed = record[pos : pos + records_length]
    if compression == "zstd":
        import zstandard

        raw = zstandard.decompress(packed, max_output_size=size)
    elif compression == "lz4":
        import lz4.frame

        raw = lz4.frame.decompress(packed)
    elif compression == "":
        raw = packed
    else:
        raise ValueError(f"unsupported chunk compression {compression!r}")
    if len(raw) != size:
        raise ValueError(f"chunk at byte {chunk.chunk_start_offset}: size mismatch")
    return raw


def _records(raw: bytes, chunk: ChunkIndex, wanted: frozenset[int] | None) -> list[RawMessage]:
    """The message records of a chunk's uncompressed records (``wanted`` channels, or all)."""
    out: list[RawMessage] = []
    head, unpack_head, unpack = (
        _RECORD_HEAD.size,
        _RECORD_HEAD.unpack_from,
        _MESSAGE_HEAD.unpack_from,
    )
    body = _MESSAGE_HEAD.size
    pos, end = 0, len(raw)
    while pos < end:
        opcode, length = unpack_head(raw, pos)
        start = pos + head
        pos = start + length
        if pos > end:
            raise ValueError(f"chunk at byte {chunk.chunk_start_offset}: a record overruns it")
        if opcode != _OP_MESSAGE:
            continue
        channel, sequence, log_time, publish = unpack(raw, start)
        if wanted is None or channel in wanted:
            out.append((log_time, publish, channel, sequence, raw[start + body : pos]))
    return out


def _message_indexes(stream: BinaryIO, chunk: ChunkIndex) -> dict[int, bytes]:
    """The entries (log time, offset: 16 bytes each) of a chunk's message index records,
    by channel id."""
    stream.seek(chunk.chunk_start_offset + chunk.chunk_length)
    block = stream.read(chunk.message_index_length)
    if len(block) < chunk.message_index_length:
        raise ValueError(f"message indexes of the chunk at byte {chunk.chunk_start_offset} cut off")
    out: dict[int, bytes] = {}
    pos, end = 0, len(block)
    while pos < end:
        opcode, length = _RECORD_HEAD.unpack_from(block, pos)
        start = pos + _RECORD_HEAD.size
        pos = start + length
        if pos > end:
            raise ValueError(f"message index after byte {chunk.chunk_start_offset} overruns")
        if opcode != _OP_MESSAGE_INDEX:
            continue
        channel, size = _INDEX_HEAD.unpack_from(block, start)
        entries = block[start + _INDEX_HEAD.size : start + _INDEX_HEAD.size + size]
        if len(entries) != size or size % _INDEX_ENTRY.size:
            raise ValueError(f"message index after byte {chunk.chunk_start_offset} is damaged")
        out[channel] = out.get(channel, b"") + entries
    return out
