"""Write one node's part of a run as an MCAP trace (JSON messages with JSON-schema channels).

Crash safety
------------
``mcap.writer.Writer`` keeps the open chunk in memory until it exceeds ``chunk_size`` (1 MiB by
mcap's default, 256 KiB here) and never flushes the file on its own, so a SIGKILL would lose up
to a megabyte of recent data, and Python's file buffer holds the rest. :class:`TraceWriter`
adds a flusher thread that, every ``flush_interval_s`` (50 ms by default), closes the open
chunk, writes it with its message index and flushes the file to the kernel. Data written before
the last flush survives a SIGKILL of the process (it sits in the page cache; surviving power
loss would take an ``fsync``, which this writer does not do). What a kill loses is therefore at
most the messages written in the last ``flush_interval_s`` plus thread scheduling jitter, and
independently never more than one chunk (``chunk_size`` bytes of uncompressed records).
:func:`~can_bridge.trace.recover` turns the file the killed process left into a complete one.
"""

from __future__ import annotations

import operator
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import Writer

from hilcan import __version__
from hilcan.errors import TraceError

from . import _schema
from ._mcapfile import Compression, compression_type
from ._schema import FieldType

FRAMES_TOPIC = "/can/frames"
DECODED_PREFIX = "/can/decoded/"
TRUTH_TOPIC = "/plant/truth"
INTERNALS_TOPIC = "/controller/internals"
EVENTS_TOPIC = "/events"

DEFAULT_FLUSH_INTERVAL_S = 0.05
DEFAULT_CHUNK_SIZE = 256 * 1024

_MAX_STANDARD_ID = 0x7FF
_MAX_EXTENDED_ID = 0x1FFF_FFFF


@dataclass
class _Topic:
    channel_id: int
    fields: dict[str, FieldType] | None  # None: a fixed schema checked by its own method


class TraceWriter:
    """Write an MCAP trace: chunked, indexed, JSON messages on JSON-schema channels.

    Use it as a context manager (or call :meth:`close`); leaving the block through an
    exception still finishes the file. All methods are thread-safe.

    Parameters
    ----------
    path
        File to create (overwritten if it exists).
    profile
        MCAP header profile; empty for none.
    library
        MCAP header library string.
    flush_interval_s
        Period of the flusher thread, which bounds what a SIGKILL loses (see module docs).
        ``0`` disables the thread; :meth:`flush` then is the caller's job.
    chunk_size
        Uncompressed bytes after which a chunk is closed regardless of time.
    compression
        ``"auto"`` (zstd if installed, else lz4, else none), ``"zstd"``, ``"lz4"`` or ``"none"``.

    Raises
    ------
    TraceError
        The file cannot be created, or the compression is not available.

    Examples
    --------
    >>> with TraceWriter(tmp_path / "run.mcap") as trace:  # doctest: +SKIP
    ...     trace.frame(k * dt_ns, 0x18FF0102, b"\\x01\\x02", "tx", "bridge")
    """

    def __init__(
        self,
        path: str | Path,
        *,
        profile: str = "",
        library: str = f"hilcan {__version__}",
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: Compression = "auto",
    ) -> None:
        self.path = Path(path)
        if flush_interval_s < 0:
            raise TraceError(f"{self.path}: flush_interval_s must be >= 0, got {flush_interval_s}")
        kind = compression_type(compression, self.path)
        try:
            self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise TraceError(f"{self.path}: cannot create trace file: {exc.strerror}") from exc
        self._lock = threading.Lock()
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=kind)
        self._writer.start(profile=profile, library=library)
        self._file.flush()
        self._topics: dict[str, _Topic] = {}
        self._schemas: dict[bytes, int] = {}
        self._dirty = False
        self._closed = False
        self._stop = threading.Event()
        self._flusher: threading.Thread | None = None
        self.flush_interval_s = flush_interval_s
        if flush_interval_s > 0:
            self._flusher = threading.Thread(
                target=self._flush_loop, name=f"trace-flush {self.path.name}", daemon=True
            )
            self._flusher.start()

    # -- context manager -------------------------------------------------------------------

    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._closed

    def close(self) -> None:
        """Finish the file (summary, indexes, footer) and close it. Idempotent."""
        if self._flusher is not None:
            self._stop.set()
            self._flusher.join()
            self._flusher = None
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
            finally:
                self._file.close()

    def flush(self) -> None:
        """Close the open chunk and hand everything written so far to the kernel."""
        with self._lock:
            self._check_open()
            self._flush_locked()

    # -- messages --------------------------------------------------------------------------

    def frame(
        self,
        t_ns: int,
        arb_id: int,
        data: bytes,
        direction: Literal["rx", "tx"],
        node: str,
        extended: bool = True,
    ) -> None:
        """Record one raw CAN frame on ``/can/frames``.

        Parameters
        ----------
        t_ns
            Time stamp in integer nanoseconds (log time = publish time).
        arb_id
            Arbitration ID (29-bit when ``extended``, else 11-bit).
        data
            Payload, 0 to 64 bytes (CAN FD included).
        direction
            ``"rx"`` (received by ``node``) or ``"tx"`` (sent by it).
        node
            Name of the recording node, e.g. ``"bridge"``.
        extended
            29-bit identifier.

        Notes
        -----
        ``data`` is stored as a list of byte values, not a hex string: Foxglove's plot and
        state-transition panels and its message-path filters work on numbers, so
        ``/can/frames{id==419365122}.data[3]`` plots byte 3 of one frame; a hex string could
        only be read, not plotted.
        """
        where = f"{self.path}: {FRAMES_TOPIC}"
        limit = _MAX_EXTENDED_ID if extended else _MAX_STANDARD_ID
        if not isinstance(arb_id, int) or not 0 <= arb_id <= limit:
            raise TraceError(f"{where}: arbitration ID {arb_id!r} out of range 0..0x{limit:X}")
        payload = bytes(data)
        if len(payload) > 64:
            raise TraceError(f"{where}: {len(payload)} data bytes; a CAN frame holds at most 64")
        if direction not in ("rx", "tx"):
            raise TraceError(f"{where}: direction must be 'rx' or 'tx', got {direction!r}")
        message = {
            "timestamp": None,
            "id": arb_id,
            "extended": bool(extended),
            "dlc": len(payload),
            "data": list(payload),
            "direction": direction,
            "node": str(node),
        }
        self._write(FRAMES_TOPIC, "hilcan.CanFrame", _schema.FRAME_SCHEMA, t_ns, message)

    def signals(
        self,
        t_ns: int,
        message_name: str,
        values: Mapping[str, float | int],
        topic_prefix: str = DECODED_PREFIX,
    ) -> None:
        """Record the decoded signals of one CAN message on ``/can/decoded/<message_name>``.

        The topic's schema is inferred from the first call (every signal a number); later
        calls must carry the same signal names.

        Parameters
        ----------
        t_ns
            Time stamp in integer nanoseconds.
        message_name
            DBC message name.
        values
            Signal name to physical value.
        topic_prefix
            Topic prefix.
        """
        topic = f"{topic_prefix}{message_name}"
        self._record(
            t_ns,
            topic,
            values,
            lambda: dict.fromkeys(values, "number"),
            f"hilcan.decoded.{message_name}",
        )

    def record(
        self,
        t_ns: int,
        topic: str,
        values: Mapping[str, Any],
        schema: Mapping[str, FieldType] | None = None,
    ) -> None:
        """Record a flat dict on ``topic``: plant ground truth, controller internals, ...

        Parameters
        ----------
        t_ns
            Time stamp in integer nanoseconds.
        topic
            e.g. :data:`TRUTH_TOPIC` (``/plant/truth``) or :data:`INTERNALS_TOPIC`
            (``/controller/internals``).
        values
            Field name to a number, boolean or string. A non-finite number is left out
            of the message (JSON has no NaN).
        schema
            Field name to ``"number"``, ``"integer"``, ``"boolean"`` or ``"string"``.
            By default the first call on a topic infers it from its values (bool → boolean,
            int/float → number, str → string); every later call must match it.

        Raises
        ------
        TraceError
            A value of another kind, fields that differ from the topic's schema, a schema
            that differs from the one the topic was registered with, or a topic reserved
            for frames or events.
        """
        where = f"{self.path}: {topic}"
        if topic in (FRAMES_TOPIC, EVENTS_TOPIC):
            raise TraceError(f"{where}: topic is reserved; use frame() or event()")
        known = self._topics.get(topic)
        if schema is not None and known is not None and dict(schema) != known.fields:
            raise TraceError(f"{where}: schema {dict(schema)} differs from {known.fields}")
        self._record(
            t_ns,
            topic,
            values,
            lambda: (
                _schema.infer_fields(values, where)
                if schema is None
                else _schema.check_fields(schema, where)
            ),
            "hilcan.record" + topic.replace("/", "."),
        )

    def event(self, t_ns: int, kind: str, detail: Mapping[str, Any] | None = None) -> None:
        """Record a discrete event on ``/events`` (fault, safe-state entry, deadline miss).

        Parameters
        ----------
        t_ns
            Time stamp in integer nanoseconds.
        kind
            Short machine-readable kind, e.g. ``"safe_state"``, ``"deadline_miss"``.
        detail
            Free-form JSON-able detail (non-finite floats become null).
        """
        if not isinstance(kind, str) or not kind:
            raise TraceError(f"{self.path}: {EVENTS_TOPIC}: kind must be a non-empty string")
        message = {"timestamp": None, "kind": kind, "detail": _schema.jsonable(detail or {})}
        self._write(EVENTS_TOPIC, "hilcan.Event", _schema.EVENT_SCHEMA, t_ns, message)

    # -- file-level records ----------------------------------------------------------------

    def metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Add an MCAP Metadata record (run configuration, versions, FMU GUID, ...).

        Raises
        ------
        TraceError
            A key or value is not a string.
        """
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
            raise TraceError(f"{self.path}: metadata {name!r} must map strings to strings")
        with self._lock:
            self._check_open()
            self._writer.add_metadata(name, dict(data))
            self._dirty = True

    def attach(self, name: str, data: bytes, media_type: str, *, log_time_ns: int = 0) -> None:
        """Attach a file (the DBC, the scenario) as an MCAP Attachment record.

        Parameters
        ----------
        name
            File name, e.g. ``"excavator.dbc"``.
        data
            File content.
        media_type
            e.g. ``"text/plain"``, ``"application/toml"``.
        log_time_ns
            Time stamp of the attachment in integer nanoseconds.
        """
        t = _check_time(log_time_ns, f"{self.path}: attachment {name!r}")
        with self._lock:
            self._check_open()
            self._writer.add_attachment(
                create_time=t, log_time=t, name=name, media_type=media_type, data=bytes(data)
            )
            self._dirty = True

    # -- internals -------------------------------------------------------------------------

    def _record(
        self,
        t_ns: int,
        topic: str,
        values: Mapping[str, Any],
        fields_of: Callable[[], dict[str, FieldType]],
        schema_name: str,
    ) -> None:
        where = f"{self.path}: {topic}"
        known = self._topics.get(topic)
        if known is not None and known.fields is not None:
            fields = known.fields
            schema = None  # registered already
        else:
            fields = fields_of()
            schema = _schema.record_schema(schema_name, fields)
        message: dict[str, Any] = {"timestamp": None}
        message.update(_schema.conform(values, fields, where))
        self._write(topic, schema_name, schema, t_ns, message, fields)

    def _write(
        self,
        topic: str,
        schema_name: str,
        schema: Mapping[str, Any] | None,
        t_ns: int,
        message: dict[str, Any],
        fields: dict[str, FieldType] | None = None,
    ) -> None:
        t = _check_time(t_ns, f"{self.path}: {topic}")
        message["timestamp"] = _schema.timestamp(t)
        payload = _schema.encode(message)
        with self._lock:
            self._check_open()
            entry = self._topics.get(topic)
            if entry is None:
                if schema is None:  # cannot happen: a topic is never unregistered
                    raise TraceError(f"{self.path}: {topic}: channel lost")
                entry = self._register(topic, schema_name, schema, fields)
            elif entry.fields != fields:
                raise TraceError(f"{self.path}: {topic}: written with two different schemas")
            self._writer.add_message(entry.channel_id, log_time=t, data=payload, publish_time=t)
            self._dirty = True

    def _register(
        self,
        topic: str,
        schema_name: str,
        schema: Mapping[str, Any],
        fields: dict[str, FieldType] | None,
    ) -> _Topic:
        data = _schema.schema_bytes(schema)
        schema_id = self._schemas.get(data)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=schema_name, encoding=SchemaEncoding.JSONSchema, data=data
            )
            self._schemas[data] = schema_id
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding=MessageEncoding.JSON, schema_id=schema_id
        )
        entry = _Topic(channel_id, fields)
        self._topics[topic] = entry
        return entry

    def _check_open(self) -> None:
        if self._closed:
            raise TraceError(f"{self.path}: trace writer is closed")

    def _flush_locked(self) -> None:
        if self._dirty:
            self._writer.flush()  # closes the open chunk and flushes the file object
            self._dirty = False

    def _flush_loop(self) -> None:
        while not self._stop.wait(self.flush_interval_s):
            with self._lock:
                if self._closed:
                    return
                self._flush_locked()


def _check_time(t_ns: int, where: str) -> int:
    """Integer nanoseconds >= 0 (a float is refused: time is an integer tick)."""
    if isinstance(t_ns, bool):
        raise TraceError(f"{where}: time stamp must be integer nanoseconds, got {t_ns!r}")
    try:
        t = operator.index(t_ns)
    except TypeError:
        raise TraceError(
            f"{where}: time stamp must be integer nanoseconds, got {type(t_ns).__name__} {t_ns!r}"
        ) from None
    if not 0 <= t < 2**64:
        raise TraceError(f"{where}: time stamp {t} ns out of range 0..2**64-1")
    return t
