"""MCAP at the record level: compression choice, file checks and a tolerant scanner.

The scanner walks a file record by record and stops, without raising, at the first
record that is incomplete or damaged. It is what :func:`recover` and :func:`merge` use to
salvage a file whose writer was killed.
"""

from __future__ import annotations

import importlib.util
import io
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO, Literal

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    Header,
    Message,
    Metadata,
    Schema,
)

from hilcan.errors import TraceError

if TYPE_CHECKING:  # imported where used: the trace's writer process never needs it
    from mcap.writer import CompressionType

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")
_FOOTER_BODY = 8 + 8 + 4
_FOOTER_SIZE = _RECORD_HEAD.size + _FOOTER_BODY
_KNOWN_OPCODES = frozenset(int(op) for op in Opcode)

Compression = Literal["auto", "zstd", "lz4", "none"]


def compression_type(choice: Compression, path: Path) -> CompressionType:
    """The mcap compression for ``choice``; ``"auto"`` takes zstd, else lz4, else none.

    lz4 is a dependency of the ``mcap`` package, zstandard is optional, so ``"auto"``
    normally gives lz4. Foxglove and the ``mcap`` CLI read all three.
    """
    available = {
        "zstd": importlib.util.find_spec("zstandard") is not None,
        "lz4": importlib.util.find_spec("lz4") is not None,
        "none": True,
    }
    if choice == "auto":
        choice = next(name for name in ("zstd", "lz4", "none") if available[name])  # type: ignore[assignment]
    if choice not in available:
        raise TraceError(f"{path}: unknown compression {choice!r}; use auto, zstd, lz4 or none")
    if not available[choice]:
        package = "zstandard" if choice == "zstd" else choice
        raise TraceError(f"{path}: compression {choice!r} needs `pip install {package}`")
    from mcap.writer import CompressionType

    return {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}.get(
        choice, CompressionType.NONE
    )


def inspect(path: Path) -> Literal["complete", "truncated"]:
    """Tell a complete MCAP from an unfinished one without reading its data.

    Returns
    -------
    str
        ``"complete"`` when the file ends with a footer and the closing magic,
        ``"truncated"`` when it is empty or starts like an MCAP but does not end like one.

    Raises
    ------
    TraceError
        The file does not exist, cannot be read, or is not an MCAP file.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
            size = f.seek(0, io.SEEK_END)
            if size >= 2 * len(MAGIC) + _FOOTER_SIZE:
                f.seek(size - len(MAGIC) - _FOOTER_SIZE)
                tail = f.read(_FOOTER_SIZE + len(MAGIC))
            else:
                tail = b""
    except FileNotFoundError:
        raise TraceError(f"{path}: no such trace file") from None
    except IsADirectoryError:
        raise TraceError(f"{path}: is a directory, not an MCAP trace file") from None
    except OSError as exc:
        raise TraceError(f"{path}: cannot read trace file: {exc.strerror or exc}") from exc
    if not MAGIC.startswith(head):
        raise TraceError(f"{path}: not an MCAP file (it does not start with the MCAP magic)")
    if len(head) < len(MAGIC):
        return "truncated"
    if tail[-len(MAGIC) :] == MAGIC and tail[0] == Opcode.FOOTER:
        (length,) = struct.unpack_from("<Q", tail, 1)
        if length == _FOOTER_BODY:
            return "complete"
    return "truncated"


@dataclass(frozen=True)
class ScanEnd:
    """Where and why a scan stopped."""

    offset: int
    """Byte offset of the first byte not kept (the file size when everything was kept)."""
    reason: str
    """Plain-language reason, e.g. ``"truncated Chunk record at byte 1234"``."""
    complete: bool
    """True when the data section ended properly (DataEnd record seen)."""


ScanItem = Header | Schema | Channel | Message | Metadata | Attachment


class Scanner:
    """Iterate the header, schemas, channels, messages, metadata and attachments of an MCAP file.

    Chunks are taken whole or not at all: a chunk that is cut off, fails to decompress
    or fails its CRC ends the scan. After iteration, :attr:`end` says where it stopped.

    Parameters
    ----------
    stream
        Binary file positioned at the start of the file.
    size
        Size of the file in bytes.
    """

    def __init__(self, stream: BinaryIO, size: int) -> None:
        self._stream = stream
        self._size = size
        self.end: ScanEnd | None = None

    def __iter__(self) -> Iterator[ScanItem]:
        head = self._stream.read(len(MAGIC))
        if len(head) < len(MAGIC):
            self.end = ScanEnd(0, "the file is shorter than the MCAP magic", False)
            return
        offset = len(MAGIC)
        while True:
            start = offset
            raw = self._stream.read(_RECORD_HEAD.size)
            if not raw:
                self.end = ScanEnd(
                    start, f"the file ends after byte {start} without a footer", False
                )
                return
            if len(raw) < _RECORD_HEAD.size:
                self.end = ScanEnd(start, f"truncated record header at byte {start}", False)
                return
            opcode, length = _RECORD_HEAD.unpack(raw)
            name = Opcode(opcode).name if opcode in _KNOWN_OPCODES else f"0x{opcode:02x}"
            if opcode == 0:
                self.end = ScanEnd(start, f"invalid record (opcode 0x00) at byte {start}", False)
                return
            if length > self._size - start - _RECORD_HEAD.size:
                self.end = ScanEnd(
                    start,
                    f"truncated {name} record at byte {start} "
                    f"(needs {length} bytes, {self._size - start - _RECORD_HEAD.size} present)",
                    False,
                )
                return
            body = self._stream.read(length)
            offset = start + _RECORD_HEAD.size + length
            if opcode == Opcode.DATA_END:
                self.end = ScanEnd(offset, "complete data section", True)
                return
            if opcode == Opcode.FOOTER:
                self.end = ScanEnd(offset, "complete file (footer without DataEnd)", True)
                return
            try:
                items = list(_parse(opcode, body))
            except Exception as exc:
                self.end = ScanEnd(start, f"damaged {name} record at byte {start}: {exc}", False)
                return
            yield from items


def _parse(opcode: int, body: bytes) -> Iterator[ScanItem]:
    data = ReadDataStream(io.BytesIO(body))
    if opcode == Opcode.HEADER:
        yield Header.read(data)
    elif opcode == Opcode.SCHEMA:
        yield Schema.read(data)
    elif opcode == Opcode.CHANNEL:
        yield Channel.read(data)
    elif opcode == Opcode.MESSAGE:
        yield Message.read(data, len(body))
    elif opcode == Opcode.METADATA:
        yield Metadata.read(data)
    elif opcode == Opcode.ATTACHMENT:
        attachment = Attachment.read(data)
        (crc,) = struct.unpack_from("<I", body, len(body) - 4)
        if crc and crc != zlib.crc32(body[:-4]):
            raise ValueError("attachment CRC mismatch")
        yield attachment
    elif opcode == Opcode.CHUNK:
        yield from _chunk_records(Chunk.read(data))
    # Indexes and summary records are rebuilt by the writer; unknown opcodes are skipped.


def _chunk_records(chunk: Chunk) -> list[ScanItem]:
    if chunk.compression == "zstd":
        import zstandard

        raw = zstandard.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        import lz4.frame

        raw = lz4.frame.decompress(chunk.data)
    elif chunk.compression == "":
        raw = chunk.data
    else:
        raise ValueError(f"unsupported chunk compression {chunk.compression!r}")
    if len(raw) != chunk.uncompressed_size:
        raise ValueError("chunk size mismatch")
    if chunk.uncompressed_crc and zlib.crc32(raw) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch")
    records: list[ScanItem] = []
    pos = 0
    while pos < len(raw):
        opcode, length = _RECORD_HEAD.unpack_from(raw, pos)
        pos += _RECORD_HEAD.size
        if pos + length > len(raw):
            raise ValueError("record overruns its chunk")
        body = raw[pos : pos + length]
        pos += length
        if opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
            records.extend(_parse(opcode, body))
    return records
