"""Recover traces that a killed process left behind, and merge the traces of one run."""

from __future__ import annotations

import contextlib
import heapq
import itertools
import json
import os
import struct
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from mcap.exceptions import McapError
from mcap.reader import McapReader, make_reader
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema

from hilcan import __version__
from hilcan.errors import TraceError

from . import _mcapread
from ._mcapfile import Compression, Scanner, compression_type, inspect
from ._mcapwrite import McapStream
from ._schema import CLOCK_METADATA, clock_metadata, schema_bytes
from .view3d import FRAME_TRANSFORM_SCHEMA, TF_TOPIC, VIEW_METADATA

#: Uncompressed bytes per chunk of a merged or recovered file (mcap's writer's default).
_CHUNK_SIZE = 1024 * 1024


@dataclass(frozen=True)
class RecoveryReport:
    """What :func:`recover` kept of a trace file, and where it stopped."""

    source: Path
    output: Path
    complete: bool
    """True when the source was a complete data section: nothing was lost."""
    messages_kept: int
    metadata_kept: int
    attachments_kept: int
    stopped_at: int
    """Byte offset of the first byte of the source not kept (its size when all was kept)."""
    file_size: int
    reason: str
    """Why the scan stopped, e.g. ``"truncated CHUNK record at byte 81920 (...)"``."""
    last_log_time_ns: int | None
    """Latest log time among the kept messages; None when none was kept."""
    messages_skipped: int = 0
    """Messages on a channel whose definition was lost (normally 0)."""
    last_publish_time_ns: int | None = None
    """Publish time (plant time in a hilcan trace) of the message with the latest log time."""

    def __str__(self) -> str:
        kept = f"kept {self.messages_kept} messages"
        if self.complete:
            return f"{self.source}: complete, {kept}"
        return (
            f"{self.source}: {kept} (up to byte {self.stopped_at} of {self.file_size}); "
            f"stopped: {self.reason}"
        )


@dataclass(frozen=True)
class MergedInput:
    """One input of :func:`merge`."""

    path: Path
    messages: int
    recovery: RecoveryReport | None
    """None when the input was complete; else what recovering it kept."""


@dataclass(frozen=True)
class MergeReport:
    """The result of :func:`merge`."""

    output: Path
    messages: int
    inputs: tuple[MergedInput, ...]
    warnings: tuple[str, ...]

    @property
    def recovered(self) -> tuple[MergedInput, ...]:
        """Inputs that were truncated and merged only as far as they could be recovered."""
        return tuple(i for i in self.inputs if i.recovery is not None)


class _Copy:
    """Write records from other MCAP files into one, deduplicating schemas and channels."""

    def __init__(
        self, stream: BinaryIO, header: Header, compression: Compression, path: Path
    ) -> None:
        # the trace writer's own file writer: a struct.pack per message, memory flat
        self.writer = McapStream(stream, path, compression_type(compression, path), _CHUNK_SIZE)
        self.writer.start(profile=header.profile, library=header.library)
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[tuple[str, str, int, tuple[tuple[str, str], ...]], int] = {}
        self._topic_keys: dict[str, tuple[Any, ...]] = {}
        self._metadata: set[tuple[str, tuple[tuple[str, str], ...]]] = set()
        self._attachments: set[tuple[str, str, bytes]] = set()
        self.warnings: list[str] = []
        self.messages = 0
        self.metadata_count = 0
        self.attachment_count = 0

    def schema(self, schema: Schema | None) -> int:
        if schema is None:
            return 0
        key = (schema.name, schema.encoding, bytes(schema.data))
        if key not in self._schemas:
            schema_id = self._schemas[key] = len(self._schemas) + 1
            self.writer.schema(schema_id, schema.name, schema.encoding, bytes(schema.data))
        return self._schemas[key]

    def channel(self, channel: Channel, schema_id: int, origin: str) -> int:
        meta = tuple(sorted(channel.metadata.items()))
        key = (channel.topic, channel.message_encoding, schema_id, meta)
        if key not in self._channels:
            seen = self._topic_keys.setdefault(channel.topic, key)
            if seen != key:
                self.warnings.append(
                    f"topic {channel.topic!r} in {origin} has another schema or encoding than "
                    "in an earlier input; both channels kept"
                )
            channel_id = self._channels[key] = len(self._channels) + 1
            self.writer.channel(
                channel_id,
                channel.topic,
                channel.message_encoding,
                schema_id,
                channel.metadata,
            )
        return self._channels[key]

    def message(self, channel_id: int, message: Message, log_time: int | None = None) -> None:
        self.writer.message(
            channel_id,
            message.log_time if log_time is None else log_time,
            message.publish_time,
            bytes(message.data),
            message.sequence,
        )
        self.messages += 1

    def raw(self, channel_id: int, log_time: int, publish_time: int, data: bytes) -> None:
        """A message made here (not copied from an input)."""
        self.writer.message(channel_id, log_time, publish_time, data, 0)
        self.messages += 1

    def finish(self) -> None:
        """Summary, indexes and footer; the index spill is dropped whatever happens."""
        try:
            self.writer.finish()
        finally:
            self.writer.discard()

    def metadata(self, name: str, data: Mapping[str, str]) -> None:
        key = (name, tuple(sorted(data.items())))
        if key not in self._metadata:
            self._metadata.add(key)
            self.writer.metadata(name, dict(data))
            self.metadata_count += 1

    def attachment(self, attachment: Attachment) -> None:
        key = (attachment.name, attachment.media_type, bytes(attachment.data))
        if key not in self._attachments:
            self._attachments.add(key)
            self.writer.attachment(
                attachment.name,
                attachment.media_type,
                bytes(attachment.data),
                attachment.log_time,
                attachment.create_time,
            )
            self.attachment_count += 1


@contextlib.contextmanager
def _atomic_output(output: Path) -> Iterator[BinaryIO]:
    """Write ``output.partial`` and rename it to ``output`` only when all went well."""
    partial = output.with_name(output.name + ".partial")
    try:
        stream = open(partial, "wb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise TraceError(f"{output}: cannot create file: {exc.strerror}") from exc
    try:
        with stream:
            yield stream
        os.replace(partial, output)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise


def _same_file(a: Path, b: Path) -> bool:
    return a.resolve() == b.resolve()


def recover(
    src: str | Path, dst: str | Path, *, compression: Compression = "auto"
) -> RecoveryReport:
    """Copy what is valid of a truncated or unfinished MCAP file into a complete, indexed one.

    The source is read record by record from its start; the copy keeps every schema,
    channel, message, metadata and attachment record up to the first record that is cut
    off or damaged (a chunk counts whole: its messages are kept only if all of it is
    there and its CRC matches). A complete source is copied whole.

    Parameters
    ----------
    src
        The damaged (or any) MCAP file.
    dst
        The file to write; must differ from ``src``.
    compression
        Chunk compression of the copy (see :class:`TraceWriter`).

    Returns
    -------
    RecoveryReport
        How many messages were kept and where and why reading stopped.

    Raises
    ------
    TraceError
        ``src`` is missing or not an MCAP file, or ``dst`` is ``src`` or cannot be written.
    """
    source, output = Path(src), Path(dst)
    inspect(source)  # raises for a missing or non-MCAP file
    if output.exists() and _same_file(source, output):
        raise TraceError(f"{output}: recover() needs a destination other than its source")
    size = source.stat().st_size
    schemas: dict[int, Schema] = {}
    channels: dict[int, int] = {}
    skipped = 0
    last: int | None = None
    last_publish: int | None = None
    with open(source, "rb") as stream, _atomic_output(output) as out:
        scanner = Scanner(stream, size)
        items = iter(scanner)
        first = next(items, None)
        if isinstance(first, Header) or first is None:
            header = first or Header(profile="", library="")
        else:  # no header record (not written by an MCAP writer we know): keep going
            header, items = Header(profile="", library=""), itertools.chain([first], items)
        copy = _Copy(out, header, compression, output)
        for item in items:
            if isinstance(item, Schema):
                schemas[item.id] = item
            elif isinstance(item, Channel):
                if item.schema_id != 0 and item.schema_id not in schemas:
                    continue  # its schema was lost: its messages are skipped below
                schema = schemas.get(item.schema_id)
                channels[item.id] = copy.channel(item, copy.schema(schema), str(source))
            elif isinstance(item, Message):
                channel_id = channels.get(item.channel_id)
                if channel_id is None:
                    skipped += 1
                    continue
                copy.message(channel_id, item)
                if last is None or item.log_time >= last:
                    last, last_publish = item.log_time, item.publish_time
            elif isinstance(item, Metadata):
                copy.metadata(item.name, item.metadata)
            elif isinstance(item, Attachment):
                copy.attachment(item)
        copy.finish()
    end = scanner.end
    assert end is not None
    return RecoveryReport(
        source=source,
        output=output,
        complete=end.complete,
        messages_kept=copy.messages,
        metadata_kept=copy.metadata_count,
        attachments_kept=copy.attachment_count,
        stopped_at=end.offset,
        file_size=size,
        reason=end.reason,
        last_log_time_ns=last,
        messages_skipped=skipped,
        last_publish_time_ns=last_publish,
    )


def merge(
    inputs: Sequence[str | Path],
    output: str | Path,
    extra_metadata: Mapping[str, Mapping[str, str]] | None = None,
    *,
    compression: Compression = "auto",
) -> MergeReport:
    """Merge the traces the processes of one run recorded into one file.

    Messages come out in log-time order; messages with equal log times keep the order of
    ``inputs``, then their order within their file. Inputs whose ``hilcan.clock`` says log
    time = anchor + plant time (lockstep) are put on one anchor, the earliest of theirs, so
    that their messages interleave by plant time; the merged file has one ``hilcan.clock``
    record. Schemas and channels are deduplicated
    (one channel per topic when the inputs agree on its schema); metadata and attachments
    of all inputs are kept (identical ones once). A truncated input is merged as far as
    :func:`recover` can read it, and the report says so.

    An input with a ``hilcan.view3d`` metadata record (the bridge of a machine with a 3-D
    view) gets its ``/tf`` here: a ``foxglove.FrameTransform`` per URDF link per view cycle,
    from the joint positions of its ``/plant/truth`` records, stamped with their log time in
    the merged file (:mod:`can_bridge.trace.view3d`); not when an input has ``/tf`` already.

    Parameters
    ----------
    inputs
        Trace files, e.g. the bridge's and the controller's.
    output
        The merged file; must not be one of the inputs.
    extra_metadata
        More metadata records to add, name to key/value strings (e.g. the run config).
    compression
        Chunk compression of the merged file.

    Returns
    -------
    MergeReport
        Message counts, which inputs had to be recovered, and warnings.

    Raises
    ------
    TraceError
        An input is missing or is not an MCAP file (checked before anything is written),
        or the output is one of the inputs.
    """
    paths = [Path(p) for p in inputs]
    out_path = Path(output)
    states = [inspect(p) for p in paths]
    for p in paths:
        if out_path.exists() and _same_file(p, out_path):
            raise TraceError(f"{out_path}: merge() output must not be one of its inputs")
    with (
        tempfile.TemporaryDirectory(prefix="hilcan-merge-") as tmp,
        contextlib.ExitStack() as stack,
    ):
        sources: list[Path] = []
        recoveries: list[RecoveryReport | None] = []
        for index, (path, state) in enumerate(zip(paths, states, strict=True)):
            report = None
            if state == "complete" and not _summary_ok(path):
                state = "truncated"
            if state == "truncated":
                report = recover(path, Path(tmp) / f"{index}.mcap", compression="none")
            sources.append(report.output if report else path)
            recoveries.append(report)
        streams = [stack.enter_context(open(s, "rb")) for s in sources]
        readers = [make_reader(stream) for stream in streams]
        headers = [r.get_header() for r in readers]
        header = Header(
            profile=headers[0].profile if headers else "", library=f"hilcan {__version__} merge"
        )
        counts = [0] * len(paths)
        clocks = [_clock_of(reader) for reader in readers]
        anchors = [int(c["anchor_ns"]) for c in clocks if c and c.get("log_time") == "plant"]
        common = min(anchors) if anchors else 0
        rebase = [bool(c) and c.get("log_time") == "plant" for c in clocks]
        with _atomic_output(out_path) as out:
            copy = _Copy(out, header, compression, out_path)
            kinds = sorted({c.get("log_time", "") for c in clocks if c})
            if kinds:
                merged = dict(next(c for c in clocks if c))
                merged["log_time"] = kinds[0] if len(kinds) == 1 else "mixed: " + ", ".join(kinds)
                if anchors:
                    merged.update(_anchor_fields(common))
                copy.metadata(CLOCK_METADATA, merged)
            views: dict[int, _View] = {}
            # inputs that carry their transforms already (merged before) get no more
            derive = not any(_has_topic(reader, TF_TOPIC) for reader in readers)
            for index, reader in enumerate(readers):
                view_record: dict[str, str] | None = None
                for record in reader.iter_metadata():
                    if record.name != CLOCK_METADATA:
                        copy.metadata(record.name, record.metadata)
                    if record.name == VIEW_METADATA:
                        view_record = dict(record.metadata)
                attachments = {}
                for attachment in reader.iter_attachments():
                    copy.attachment(attachment)
                    attachments[attachment.name] = bytes(attachment.data)
                if view_record is not None and derive:
                    view = _View.make(view_record, attachments, str(paths[index]), copy)
                    if view is not None:
                        views[index] = view
            for name, data in (extra_metadata or {}).items():
                copy.metadata(name, data)
            channel_ids: dict[tuple[int, int], int] = {}
            known: list[dict[int, tuple[Channel, Schema | None]]] = [{} for _ in readers]
            tagged = [
                _tagged(index, reader, stream, common if rebase[index] else None, known[index])
                for index, (reader, stream) in enumerate(zip(readers, streams, strict=True))
            ]
            # the messages as tuples (t, input, publish, channel, sequence, data): the merge
            # orders by t, then by input (no two heads of one input meet in its heap), so
            # no key function and no record object per message
            write = copy.writer.message
            for t, index, publish, channel_id, sequence, data in heapq.merge(*tagged):
                out_id = channel_ids.get((index, channel_id))
                if out_id is None:
                    channel, schema = known[index][channel_id]
                    out_id = channel_ids[index, channel_id] = copy.channel(
                        channel, copy.schema(schema), str(paths[index])
                    )
                write(out_id, t, publish, data, sequence)
                counts[index] += 1
                if views:
                    view = views.get(index)
                    if view is not None and known[index][channel_id][0].topic == view.source:
                        view.derive(copy, publish, data, t, *known[index][channel_id])
            copy.messages += sum(counts)
            copy.finish()
    return MergeReport(
        output=out_path,
        messages=copy.messages,
        inputs=tuple(
            MergedInput(path, count, report)
            for path, count, report in zip(paths, counts, recoveries, strict=True)
        ),
        warnings=tuple(copy.warnings),
    )


def _tagged(
    index: int,
    reader: McapReader,
    stream: BinaryIO,
    anchor_ns: int | None,
    known: dict[int, tuple[Channel, Schema | None]],
) -> Iterator[tuple[int, int, int, int, int, bytes]]:
    """Messages of one input as ``(t, index, publish_time, channel_id, sequence, data)``, ``t``
    their log time in the merged file (re-anchored when ``anchor_ns`` is given: anchor +
    publish time, i.e. + plant time). ``known`` gets each channel id's channel and schema
    before its first message. An indexed input is read chunk by chunk (:mod:`._mcapread`,
    the same order as mcap's reader gives)."""
    summary = reader.get_summary()
    if summary is None or not _mcapread.readable(summary):
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            known.setdefault(channel.id, (channel, schema))
            publish = message.publish_time
            t = message.log_time if anchor_ns is None else anchor_ns + publish
            yield t, index, publish, channel.id, message.sequence, bytes(message.data)
        return
    schemas = summary.schemas
    for channel_id, channel in summary.channels.items():
        known[channel_id] = (channel, schemas.get(channel.schema_id))
    messages = _mcapread.iter_messages(stream, summary)
    if anchor_ns is None:
        for log_time, publish, channel_id, sequence, data in messages:
            yield log_time, index, publish, channel_id, sequence, data
    else:
        for _, publish, channel_id, sequence, data in messages:
            yield anchor_ns + publish, index, publish, channel_id, sequence, data


class _View:
    """The ``/tf`` transforms :func:`merge` makes from one input's joint positions (see
    :mod:`can_bridge.trace.view3d`): one ``foxglove.FrameTransform`` per URDF joint per view
    cycle, stamped with the merged file's log time of the record they come from."""

    def __init__(
        self, source: str, transforms: Any, dt_ns: int, every: int, channel_id: int
    ) -> None:
        self.source = source
        self.transforms = transforms
        self.dt_ns = dt_ns
        self.every = every
        self.channel_id = channel_id
        self.last: int | None = None  # the tick of the last view cycle
        self._decoders: dict[int, Callable[[bytes], Any] | None] = {}  # by source channel id

    @classmethod
    def make(
        cls, record: Mapping[str, str], attachments: Mapping[str, bytes], origin: str, copy: _Copy
    ) -> _View | None:
        """The view a ``hilcan.view3d`` record asks for, or None (with a warning) when it
        cannot be made."""
        from hilcan.errors import ConfigError

        from .view3d import LinkTransforms

        try:
            urdf = attachments[record["urdf"]].decode()
            transforms = LinkTransforms(urdf, json.loads(record["joints"]))
            dt_ns, every = int(record["dt_ns"]), int(record["every"])
            source = record["source"]
        except (KeyError, ValueError, UnicodeDecodeError, ConfigError, ImportError) as exc:
            copy.warnings.append(f"{origin}: no 3-D view ({VIEW_METADATA}): {exc!r}")
            return None
        schema = Schema(
            id=0,
            name=str(FRAME_TRANSFORM_SCHEMA["title"]),
            encoding="jsonschema",
            data=schema_bytes(FRAME_TRANSFORM_SCHEMA),
        )
        channel = Channel(id=0, topic=TF_TOPIC, message_encoding="json", schema_id=0, metadata={})
        channel_id = copy.channel(channel, copy.schema(schema), origin)
        return cls(source, transforms, max(dt_ns, 1), max(every, 1), channel_id)

    def derive(
        self,
        copy: _Copy,
        publish_time: int,
        data: bytes,
        log_time: int,
        channel: Channel,
        schema: Schema | None,
    ) -> None:
        """The transforms of one source record, when its cycle is a view cycle: the first,
        then each ``every`` cycles after the last (k % every == 0 when no cycle is missing;
        a realtime run that skipped one takes the next)."""
        tick = round(publish_time / self.dt_ns)
        if self.last is not None and tick < self.last + self.every:
            return
        self.last = tick
        decode = self._decoders.get(channel.id, _UNSET)
        if decode is _UNSET:
            decode = self._decoders[channel.id] = _decoder(channel, schema)
        if decode is None:
            return
        try:
            values = decode(data)
        except ValueError:
            return
        if not isinstance(values, dict):
            return
        for payload in self.transforms.messages(log_time, values):
            copy.raw(self.channel_id, log_time, publish_time, payload)


_UNSET: Any = object()


def _decoder(channel: Channel, schema: Schema | None) -> Callable[[bytes], Any] | None:
    """The decode function of a JSON or protobuf channel's messages, else None."""
    if channel.message_encoding == "json":
        return json.loads
    if channel.message_encoding == "protobuf" and schema is not None:
        from . import _proto  # protobuf: imported when a trace has such a channel

        try:
            return _proto.decoder(schema.name, bytes(schema.data))
        except ValueError:
            return None
    return None


def _has_topic(reader: McapReader, topic: str) -> bool:
    summary = reader.get_summary()
    return summary is not None and any(c.topic == topic for c in summary.channels.values())


def _clock_of(reader: McapReader) -> dict[str, str] | None:
    """The ``hilcan.clock`` metadata of a trace, if it has a usable one."""
    for record in reader.iter_metadata():
        if record.name == CLOCK_METADATA:
            data = dict(record.metadata)
            if data.get("log_time") != "plant":
                return data
            try:
                int(data.get("anchor_ns", ""))
            except ValueError:
                return None
            return data
    return None


def _anchor_fields(anchor_ns: int) -> dict[str, str]:
    fields = clock_metadata("plant", anchor_ns)
    return {"anchor_ns": fields["anchor_ns"], "anchor_utc": fields["anchor_utc"]}


def _summary_ok(path: Path) -> bool:
    """True when mcap can read the summary of a file that looks complete."""
    try:
        with open(path, "rb") as f:
            make_reader(f).get_summary()
    except (McapError, ValueError, OSError, struct.error):
        return False
    return True
