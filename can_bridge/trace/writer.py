"""Write one node's part of a run as an MCAP trace, off the loop that produces it.

The loop and the file
---------------------
A call such as :meth:`TraceWriter.frame` checks its arguments, puts a tuple of the raw values
(numbers, bytes, strings) on a bounded buffer (a ``collections.deque``: an append is O(1) and
takes no lock) and returns. A writer thread takes the tuples off the buffer, builds the JSON
messages, packs them into chunks, compresses and writes them: the loop never waits on the
file, on the compressor or on a lock either of them holds.

When the buffer is full (``buffer_records`` records), ``overflow`` decides:

``"drop"`` (realtime)
    the record is dropped and counted per topic (:attr:`TraceWriter.dropped`); when the
    writer has caught up it writes a ``trace_overflow`` event on ``/events`` with the counts,
    and :meth:`close` adds a ``hilcan.trace`` metadata record with the totals.
``"block"`` (lockstep, the default)
    the call waits until the writer has made room. A lockstep trace is the run's
    deterministic record, so it must never lose a record; a lockstep loop has no deadline,
    so waiting costs throughput only, and only when the writer is slower than the loop.

Values are checked against their topic's schema on the writer thread; a record that does
not fit (a string in a number field, ...) is rejected and counted (:attr:`rejected`), never
raised into the loop; :meth:`flush` raises the first such error. The checks that need
nothing but the call's arguments (time stamps, identifiers, field names) still raise at the
call. With ``flush_interval_s=0`` there is no thread: each call encodes and writes before it
returns (the synchronous path, for tools that convert files and for comparison).

Time
----
Each message carries plant time (the ``t_ns`` the caller passes: ``k * dt`` in lockstep) in its
publish time and its ``timestamp`` field. Its log time depends on ``clock``:

``"plant"``
    a wall-clock anchor (``time.time_ns()`` when the writer opens, or ``anchor_ns``) plus plant
    time: viewers show the run's real date, and the offsets between messages are plant time.
``"receive"``
    the wall clock when the record was handed to the writer (realtime runs).
``"absolute"``
    ``t_ns`` itself (callers that pass Unix time already, e.g. a passive bus recorder).

A ``hilcan.clock`` metadata record, written first, says which, with the anchor.
:class:`~can_bridge.trace.TraceReader` reads plant time from such a file.

Crash safety
------------
Every ``flush_interval_s`` (50 ms by default) the writer thread closes the open chunk, writes
it with its message indexes and flushes the file to the kernel, so a SIGKILL loses at most the
last ``flush_interval_s`` of records plus what was still in the buffer (it sits in the page
cache: surviving power loss would take an ``fsync``, which this writer does not do).
:func:`~can_bridge.trace.recover` turns the file a killed process left into a complete one.
Memory does not grow with the recording: see :mod:`can_bridge.trace._mcapwrite`.
"""

from __future__ import annotations

import contextlib
import logging
import operator
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

from mcap.well_known import MessageEncoding, SchemaEncoding

from hilcan import __version__
from hilcan.errors import TraceError

from . import _schema
from ._mcapfile import Compression, compression_type
from ._mcapwrite import McapStream
from ._schema import CLOCK_METADATA, Clock, FieldType, clock_metadata

log = logging.getLogger(__name__)

FRAMES_TOPIC = "/can/frames"
DECODED_PREFIX = "/can/decoded/"
TRUTH_TOPIC = "/plant/truth"
INTERNALS_TOPIC = "/controller/internals"
EVENTS_TOPIC = "/events"

TRACE_METADATA = "hilcan.trace"
"""Name of the metadata record with the records a writer dropped or rejected (when any)."""

DEFAULT_FLUSH_INTERVAL_S = 0.05
DEFAULT_CHUNK_SIZE = 256 * 1024
DEFAULT_BUFFER_RECORDS = 8192

Overflow = Literal["block", "drop"]

_MAX_STANDARD_ID = 0x7FF
_MAX_EXTENDED_ID = 0x1FFF_FFFF
_T_MAX = 2**64

#: The writer thread sleeps this long when the buffer is empty (s).
_POLL_S = 0.005
#: A blocked caller re-checks for room this often (s).
_BLOCK_POLL_S = 0.0002
#: In "drop" mode the writer thread lets go of the GIL after this many records, so that the
#: realtime loop, when it wakes, does not wait for a long batch.
_YIELD_EVERY = 8
_YIELD_S = 1e-5

#: Value types a record's fast path accepts as they are (numpy scalars take the full check).
_PLAIN = frozenset((float, int, bool, str))

# Kinds of buffer items (the first element of each tuple).
_FRAME, _RECORD, _EVENT, _REGISTER, _METADATA, _ATTACH, _FLUSH = range(7)


@dataclass
class _Topic:
    topic: str
    channel_id: int
    fields: dict[str, FieldType] | None  # None: a fixed schema (frames, events)
    shape: tuple[tuple[str, ...], tuple[type, ...]] | None = None
    """Field names and value types of the last record that passed the full check: a record
    of the same shape needs no per-field check (the writer thread's fast path)."""


class TraceWriter:
    """Write an MCAP trace from a loop that must not wait: chunked, indexed, JSON messages.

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
        How often the writer thread closes a chunk and flushes the file, which bounds what a
        SIGKILL loses (see module docs). ``0``: no thread; every call writes synchronously
        and :meth:`flush` is the caller's job.
    chunk_size
        Uncompressed bytes after which a chunk is closed regardless of time.
    compression
        ``"auto"`` (zstd if installed, else lz4, else none), ``"zstd"``, ``"lz4"`` or ``"none"``.
    clock
        What log time is: ``"plant"`` (anchor + plant time), ``"receive"`` (wall clock at the
        call) or ``"absolute"`` (the time stamp passed). See module docs.
    anchor_ns
        Wall-clock anchor of a ``"plant"`` clock, Unix ns; default: now.
    buffer_records
        Capacity of the buffer between the caller and the writer thread, records.
    overflow
        ``"block"`` (wait for room; lockstep) or ``"drop"`` (drop and count; realtime).

    Raises
    ------
    TraceError
        The file cannot be created, the compression is not available, or a parameter is out
        of range.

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
        clock: Clock = "plant",
        anchor_ns: int | None = None,
        buffer_records: int = DEFAULT_BUFFER_RECORDS,
        overflow: Overflow = "block",
    ) -> None:
        self.path = Path(path)
        if flush_interval_s < 0:
            raise TraceError(f"{self.path}: flush_interval_s must be >= 0, got {flush_interval_s}")
        if clock not in ("plant", "receive", "absolute"):
            raise TraceError(f"{self.path}: clock must be plant, receive or absolute: {clock!r}")
        if overflow not in ("block", "drop"):
            raise TraceError(f"{self.path}: overflow must be 'block' or 'drop', got {overflow!r}")
        if buffer_records < 1:
            raise TraceError(f"{self.path}: buffer_records must be >= 1, got {buffer_records}")
        kind = compression_type(compression, self.path)
        anchor = time.time_ns() if anchor_ns is None else _check_time(anchor_ns, str(self.path))
        try:
            self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise TraceError(f"{self.path}: cannot create trace file: {exc.strerror}") from exc
        self.clock: Clock = clock
        self.anchor_ns = anchor
        self._offset = anchor if clock == "plant" else 0
        self._receive = clock == "receive"
        self._stream = McapStream(self._file, self.path, kind, chunk_size)
        try:
            self._stream.start(profile=profile, library=library)
            self._stream.metadata(CLOCK_METADATA, clock_metadata(clock, anchor))
            self._file.flush()
        except OSError as exc:
            self._stream.discard()
            with contextlib.suppress(OSError):  # closing flushes the same bytes again
                self._file.close()
            raise TraceError(f"{self.path}: cannot write trace file: {exc.strerror}") from exc
        # Caller side: topics (registered on first use), the buffer, drop counts.
        self._topics: dict[str, _Topic] = {}
        self._schemas: dict[bytes, int] = {}
        self._register_lock = threading.Lock()
        self._frames: _Topic | None = None
        self._events: _Topic | None = None
        self._queue: deque[tuple[Any, ...]] = deque()
        self._capacity = buffer_records
        self._drop = overflow == "drop"
        self.overflow: Overflow = overflow
        self._dropped: dict[str, int] = {}
        self._closed = False
        # Writer side.
        self._rejected: dict[str, int] = {}
        self._errors: list[TraceError] = []
        self._failure: BaseException | None = None
        self._reported_drops: dict[str, int] = {}
        self._last_times = (0, self._offset)
        self._dirty = False
        self._node_json: dict[str, str] = {}
        self.flush_interval_s = flush_interval_s
        # Realtime ("drop"): the writer wakes every 5 ms and lets go of the GIL every few
        # records, so a waking loop thread never waits long for it. Lockstep ("block"): it
        # wakes once per flush interval and drains in one burst: fewer hand-overs of the GIL
        # between the loop's threads and the writer, which is what costs throughput.
        self._poll_s = _POLL_S if self._drop else max(flush_interval_s, _POLL_S)
        self._sync_lock = threading.Lock()  # the synchronous path's writer (no thread)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if flush_interval_s > 0:
            self._thread = threading.Thread(
                target=self._run, name=f"trace-writer {self.path.name}", daemon=True
            )
            self._thread.start()

    @classmethod
    def for_mode(cls, path: str | Path, mode: str, **kwargs: Any) -> TraceWriter:
        """A writer set up for a run in ``mode``.

        ``"lockstep"``: log time = anchor + plant time, a full buffer blocks (the trace is the
        run's deterministic record and must not lose a record). ``"realtime"``: log time = the
        wall clock when a record is handed over, a full buffer drops and counts (the loop never
        waits on the trace).

        Parameters
        ----------
        path
            File to create.
        mode
            ``"lockstep"`` or ``"realtime"`` (a scenario's ``run.mode``).
        **kwargs
            Other :class:`TraceWriter` parameters.

        Raises
        ------
        TraceError
            An unknown mode, or what :class:`TraceWriter` raises.
        """
        if mode == "lockstep":
            return cls(path, clock="plant", overflow="block", **kwargs)
        if mode == "realtime":
            return cls(path, clock="receive", overflow="drop", **kwargs)
        raise TraceError(f"{path}: unknown run mode {mode!r}; use lockstep or realtime")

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

    @property
    def dropped(self) -> dict[str, int]:
        """Records dropped because the buffer was full, per topic (``overflow="drop"``)."""
        return dict(self._dropped)

    @property
    def dropped_total(self) -> int:
        """All records dropped so far."""
        return sum(self._dropped.values())

    @property
    def rejected(self) -> dict[str, int]:
        """Records the writer refused (values that do not fit the topic's schema), per topic."""
        return dict(self._rejected)

    @property
    def backlog(self) -> int:
        """Records in the buffer, not yet written."""
        return len(self._queue)

    def close(self) -> None:
        """Write what is buffered, finish the file (summary, indexes, footer), close it.

        Idempotent.

        Raises
        ------
        TraceError
            Writing failed on the writer thread (e.g. the disk is full); the file is closed
            all the same, as complete as it could be made.
        """
        with self._register_lock:
            if self._closed:
                return
            self._closed = True
        if self._thread is not None:
            self._stop.set()
            self._wake.set()
            self._thread.join()
            self._thread = None
        try:
            with self._sync_lock:
                if self._failure is None:
                    self._drain()  # anything appended while the thread was stopping
                    self._report_drops()
                    self._drain()
                    notes = self._trace_notes()
                    if notes:
                        self._stream.metadata(TRACE_METADATA, notes)
                    self._stream.finish()
        except (OSError, ValueError) as exc:
            self._failure = exc
        finally:
            self._stream.discard()
            self._file.close()
        for topic, count in self._rejected.items():
            log.warning(
                "%s: %s: %d records did not fit the topic's schema", self.path, topic, count
            )
        if self._failure is not None:
            raise TraceError(
                f"{self.path}: writing the trace failed: {self._failure}"
            ) from self._failure

    def flush(self) -> None:
        """Write everything handed over so far, close the open chunk, flush to the kernel.

        Raises
        ------
        TraceError
            The writer is closed, writing failed, or a record handed over since the last
            flush did not fit its topic's schema (the first such error).
        """
        self._check_open()
        if self._thread is not None:
            done = threading.Event()
            self._queue.append((_FLUSH, done))
            self._wake.set()
            while not done.wait(0.1):
                if self._thread is None or not self._thread.is_alive():
                    break
        else:
            with self._sync_lock:
                self._drain()
                self._stream.flush()
        if self._failure is not None:
            raise TraceError(f"{self.path}: writing the trace failed: {self._failure}")
        if self._errors:
            error, self._errors = self._errors[0], []
            raise error

    # -- messages (the loop's side: check, hand over, return) ------------------------------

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
            Plant time in integer nanoseconds (publish time; log time per ``clock``).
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
        if type(t_ns) is not int or not 0 <= t_ns < _T_MAX:
            t_ns = _check_time(t_ns, f"{self.path}: {FRAMES_TOPIC}")
        if type(data) is not bytes:
            data = bytes(data)
        limit = _MAX_EXTENDED_ID if extended else _MAX_STANDARD_ID
        if type(arb_id) is not int or not 0 <= arb_id <= limit or len(data) > 64:
            self._bad_frame(arb_id, data, limit)
        if direction != "rx" and direction != "tx":
            raise TraceError(
                f"{self.path}: {FRAMES_TOPIC}: direction must be 'rx' or 'tx', got {direction!r}"
            )
        entry = self._frames or self._fixed(FRAMES_TOPIC)
        log_t = time.time_ns() if self._receive else t_ns + self._offset
        self._put(
            entry, (_FRAME, entry, t_ns, log_t, arb_id, bool(extended), data, direction, node)
        )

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
            Plant time in integer nanoseconds.
        message_name
            DBC message name.
        values
            Signal name to physical value.
        topic_prefix
            Topic prefix.
        """
        topic = f"{topic_prefix}{message_name}"
        entry = self._topics.get(topic)
        if entry is None:
            entry = self._new_record_topic(
                topic, dict.fromkeys(values, "number"), f"hilcan.decoded.{message_name}"
            )
        self._put_record(entry, t_ns, values)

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
            Plant time in integer nanoseconds.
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
            Fields that differ from the topic's schema, a schema that differs from the one
            the topic was registered with, a first record whose values cannot be typed, or a
            topic reserved for frames or events. (A value of the wrong type in a later record
            is rejected on the writer thread: see :attr:`rejected` and :meth:`flush`.)
        """
        entry = self._topics.get(topic)
        if entry is None or schema is not None:
            where = f"{self.path}: {topic}"
            if topic in (FRAMES_TOPIC, EVENTS_TOPIC):
                raise TraceError(f"{where}: topic is reserved; use frame() or event()")
            if entry is None:
                fields = (
                    _schema.infer_fields(values, where)
                    if schema is None
                    else _schema.check_fields(schema, where)
                )
                _schema.conform(values, fields, where)  # the first record is checked here
                entry = self._new_record_topic(
                    topic, fields, "hilcan.record" + topic.replace("/", ".")
                )
            elif dict(schema) != entry.fields:
                raise TraceError(f"{where}: schema {dict(schema)} differs from {entry.fields}")
        self._put_record(entry, t_ns, values)

    def event(self, t_ns: int, kind: str, detail: Mapping[str, Any] | None = None) -> None:
        """Record a discrete event on ``/events`` (fault, safe-state entry, deadline miss).

        Parameters
        ----------
        t_ns
            Plant time in integer nanoseconds.
        kind
            Short machine-readable kind, e.g. ``"safe_state"``, ``"deadline_miss"``.
        detail
            Free-form JSON-able detail (non-finite floats become null); copied at the call.
        """
        if type(t_ns) is not int or not 0 <= t_ns < _T_MAX:
            t_ns = _check_time(t_ns, f"{self.path}: {EVENTS_TOPIC}")
        if not isinstance(kind, str) or not kind:
            raise TraceError(f"{self.path}: {EVENTS_TOPIC}: kind must be a non-empty string")
        entry = self._events or self._fixed(EVENTS_TOPIC)
        log_t = time.time_ns() if self._receive else t_ns + self._offset
        self._put(entry, (_EVENT, entry, t_ns, log_t, kind, _schema.jsonable(detail or {})))

    # -- file-level records ----------------------------------------------------------------

    def metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Add an MCAP Metadata record (run configuration, versions, FMU GUID, ...).

        Raises
        ------
        TraceError
            A key or value is not a string, or the writer is closed.
        """
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in data.items()):
            raise TraceError(f"{self.path}: metadata {name!r} must map strings to strings")
        self._put_always((_METADATA, str(name), dict(data)))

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
            Time stamp of the attachment in integer nanoseconds (as given: no anchor added).
        """
        t = _check_time(log_time_ns, f"{self.path}: attachment {name!r}")
        self._put_always((_ATTACH, str(name), str(media_type), bytes(data), t))

    # -- internals: the caller's side -------------------------------------------------------

    def _put(self, entry: _Topic, item: tuple[Any, ...]) -> None:
        queue = self._queue
        if len(queue) >= self._capacity and (self._drop or not self._wait_for_room()):
            self._dropped[entry.topic] = self._dropped.get(entry.topic, 0) + 1
            return
        if self._closed:
            raise TraceError(f"{self.path}: trace writer is closed")
        queue.append(item)
        if self._thread is None:
            self._drain_sync()

    def _put_record(self, entry: _Topic, t_ns: int, values: Mapping[str, Any]) -> None:
        if type(t_ns) is not int or not 0 <= t_ns < _T_MAX:
            t_ns = _check_time(t_ns, f"{self.path}: {entry.topic}")
        fields = entry.fields
        assert fields is not None
        if values.keys() != fields.keys():
            missing = sorted(fields.keys() - values.keys())
            extra = sorted(values.keys() - fields.keys())
            raise TraceError(
                f"{self.path}: {entry.topic}: record fields differ from the topic's schema "
                f"(missing {missing}, unexpected {extra})"
            )
        log_t = time.time_ns() if self._receive else t_ns + self._offset
        self._put(entry, (_RECORD, entry, t_ns, log_t, dict(values)))

    def _put_always(self, item: tuple[Any, ...]) -> None:
        """File-level and registration records: never dropped, never blocked."""
        self._check_open()
        self._queue.append(item)
        if self._thread is None:
            self._drain_sync()

    def _wait_for_room(self) -> bool:
        """Block until the buffer has room; False when the writer has stopped (failed or
        closing), so nothing will make room: the record is then dropped and counted."""
        while len(self._queue) >= self._capacity:
            thread = self._thread
            if thread is None or not thread.is_alive() or self._failure is not None:
                return False
            time.sleep(_BLOCK_POLL_S)
        return True

    def _bad_frame(self, arb_id: object, data: bytes, limit: int) -> None:
        where = f"{self.path}: {FRAMES_TOPIC}"
        if len(data) > 64:
            raise TraceError(f"{where}: {len(data)} data bytes; a CAN frame holds at most 64")
        raise TraceError(f"{where}: arbitration ID {arb_id!r} out of range 0..0x{limit:X}")

    def _fixed(self, topic: str, *, check: bool = True) -> _Topic:
        """Register ``/can/frames`` or ``/events`` on first use."""
        name, schema = (
            ("hilcan.CanFrame", _schema.FRAME_SCHEMA)
            if topic == FRAMES_TOPIC
            else ("hilcan.Event", _schema.EVENT_SCHEMA)
        )
        entry = self._register(topic, name, schema, None, check=check)
        if topic == FRAMES_TOPIC:
            self._frames = entry
        else:
            self._events = entry
        return entry

    def _new_record_topic(
        self, topic: str, fields: dict[str, FieldType], schema_name: str
    ) -> _Topic:
        return self._register(
            topic, schema_name, _schema.record_schema(schema_name, fields), fields
        )

    def _register(
        self,
        topic: str,
        schema_name: str,
        schema: Mapping[str, Any],
        fields: dict[str, FieldType] | None,
        *,
        check: bool = True,
    ) -> _Topic:
        data = _schema.schema_bytes(schema)
        with self._register_lock:
            if check:
                self._check_open()
            known = self._topics.get(topic)
            if known is not None:  # another thread was first
                if known.fields != fields:
                    raise TraceError(f"{self.path}: {topic}: written with two different schemas")
                return known
            schema_id = self._schemas.get(data)
            new_schema = schema_id is None
            if schema_id is None:
                schema_id = self._schemas[data] = len(self._schemas) + 1
            entry = _Topic(topic, len(self._topics) + 1, fields)
            self._queue.append(
                (_REGISTER, entry, schema_name, data if new_schema else None, schema_id)
            )
            self._topics[topic] = entry
        return entry

    def _check_open(self) -> None:
        if self._closed:
            raise TraceError(f"{self.path}: trace writer is closed")

    # -- internals: the writer's side -------------------------------------------------------

    def _run(self) -> None:
        """The writer thread: drain the buffer, close a chunk every flush interval."""
        interval = self.flush_interval_s
        next_flush = time.monotonic() + interval
        try:
            while True:
                stopping = self._stop.is_set()
                wrote = self._drain()
                if self._dropped != self._reported_drops and not self._queue:
                    self._report_drops()  # caught up after an overflow: say so
                now = time.monotonic()
                if now >= next_flush:
                    if self._dirty:
                        self._stream.flush()
                        self._dirty = False
                    next_flush = now + interval
                if stopping and not self._queue:
                    return
                if not wrote:
                    self._wake.wait(min(self._poll_s, max(next_flush - now, 0.0)))
                    self._wake.clear()
        except (OSError, ValueError) as exc:  # disk full, file closed under us, ...
            self._failure = exc
            log.error("%s: trace writer stopped: %s", self.path, exc)

    def _drain_sync(self) -> None:
        with self._sync_lock:
            if self._failure is None:
                try:
                    self._drain()
                except (OSError, ValueError) as exc:
                    self._failure = exc
                    raise TraceError(f"{self.path}: writing the trace failed: {exc}") from exc
        if self._errors:
            error, self._errors = self._errors[0], []
            raise error

    def _drain(self) -> int:
        """Write every buffered item; returns how many."""
        queue = self._queue
        stream = self._stream
        dumps = _schema.encode
        nodes = self._node_json
        count = 0
        pause = _YIELD_EVERY if self._drop and self._thread is not None else 0
        while queue:
            item = queue.popleft()
            count += 1
            kind = item[0]
            if kind == _FRAME:
                _, entry, t, log_t, arb_id, extended, data, direction, node = item
                sec, nsec = divmod(t, 1_000_000_000)
                name = nodes.get(node)
                if name is None:
                    name = nodes[node] = dumps(str(node)).decode()
                payload = (
                    f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"id":{arb_id},'
                    f'"extended":{"true" if extended else "false"},"dlc":{len(data)},'
                    f'"data":[{",".join(map(str, data))}],"direction":"{direction}",'
                    f'"node":{name}}}'
                ).encode()
            elif kind == _RECORD:
                _, entry, t, log_t, values = item
                sec, nsec = divmod(t, 1_000_000_000)
                message: dict[str, Any] = {"timestamp": {"sec": sec, "nsec": nsec}}
                shape = (tuple(values), tuple(map(type, values.values())))
                payload = b""
                if shape == entry.shape:
                    message.update(values)
                    try:
                        payload = dumps(message)
                    except ValueError:  # a NaN: the full check below leaves it out
                        message = {"timestamp": message["timestamp"]}
                if not payload:
                    try:
                        message.update(
                            _schema.conform(values, entry.fields, f"{self.path}: {entry.topic}")
                        )
                    except TraceError as exc:
                        self._reject(entry.topic, exc)
                        continue
                    if all(kind in _PLAIN for kind in shape[1]):
                        entry.shape = shape
                    payload = dumps(message)
            elif kind == _EVENT:
                _, entry, t, log_t, event_kind, detail = item
                sec, nsec = divmod(t, 1_000_000_000)
                payload = dumps(
                    {"timestamp": {"sec": sec, "nsec": nsec}, "kind": event_kind, "detail": detail}
                )
            else:
                self._file_record(item)
                continue
            stream.message(entry.channel_id, log_t, t, payload)
            self._last_times = (t, log_t)
            self._dirty = True
            if pause and count % pause == 0:
                time.sleep(_YIELD_S)  # let a waiting loop thread take the GIL
        return count

    def _reject(self, topic: str, exc: TraceError) -> None:
        self._rejected[topic] = self._rejected.get(topic, 0) + 1
        if self._rejected[topic] == 1:
            log.warning("%s", exc)
        if not self._errors:  # the first unreported one (bounded)
            self._errors.append(exc)

    def _file_record(self, item: tuple[Any, ...]) -> None:
        kind = item[0]
        if kind == _REGISTER:
            _, entry, schema_name, data, schema_id = item
            if data is not None:
                self._stream.schema(schema_id, schema_name, SchemaEncoding.JSONSchema, data)
            self._stream.channel(entry.channel_id, entry.topic, MessageEncoding.JSON, schema_id)
        elif kind == _METADATA:
            self._stream.metadata(item[1], item[2])
        elif kind == _ATTACH:
            _, name, media_type, data, t = item
            self._stream.attachment(name, media_type, data, t)
        elif kind == _FLUSH:
            self._stream.flush()
            self._dirty = False
            item[1].set()
            return
        self._dirty = True

    def _report_drops(self) -> None:
        """Queue a ``trace_overflow`` event with the drops since the last report."""
        dropped = dict(self._dropped)
        new = {k: v - self._reported_drops.get(k, 0) for k, v in dropped.items()}
        new = {k: v for k, v in new.items() if v}
        self._reported_drops = dropped
        if not new:
            return
        entry = self._events or self._fixed(EVENTS_TOPIC, check=False)
        t, log_t = self._last_times
        detail = {"dropped": new, "dropped_total": sum(dropped.values())}
        self._queue.append((_EVENT, entry, t, log_t, "trace_overflow", detail))
        log.warning("%s: trace buffer overflowed: dropped %s", self.path, new)

    def _trace_notes(self) -> dict[str, str]:
        notes: dict[str, str] = {}
        if self._dropped:
            notes["dropped_total"] = str(sum(self._dropped.values()))
            notes.update({f"dropped {k}": str(v) for k, v in sorted(self._dropped.items())})
        if self._rejected:
            notes.update({f"rejected {k}": str(v) for k, v in sorted(self._rejected.items())})
        if notes:
            notes["buffer_records"] = str(self._capacity)
            notes["overflow"] = self.overflow
        return notes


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
    if not 0 <= t < _T_MAX:
        raise TraceError(f"{where}: time stamp {t} ns out of range 0..2**64-1")
    return t
