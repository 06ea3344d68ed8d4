"""Write one node's part of a run as an MCAP trace, off the loop that produces it.

The loop and the file
---------------------
A call such as :meth:`TraceWriter.frame` checks its arguments, puts a tuple of the raw values
(numbers, bytes, strings) on a bounded buffer (a ``collections.deque``: an append is O(1) and
takes no lock) and returns. A writer thread takes the tuples off the buffer and either encodes
the messages (protobuf on the hot channels, JSON on the others), packs them into chunks,
compresses and writes them itself (``writer="thread"``), or pickles them to a writer process
that does (``writer="process"``, what :meth:`TraceWriter.for_mode` gives the nodes: the
encoding then takes no CPU time and no GIL from the loop's process). The loop never waits on
the file, on the compressor or on a lock either of them holds.

When the buffer is full (``buffer_records`` records), ``overflow`` decides:

``"drop"`` (realtime)
    the record is dropped and counted per topic (:attr:`TraceWriter.dropped`); when the
    writer has caught up it writes a ``trace_overflow`` event on ``/events`` with the counts,
    and :meth:`close` adds a ``hilcan.trace`` metadata record with the totals.
``"block"`` (lockstep, the default)
    the call waits until the writer has made room. A lockstep trace is the run's
    deterministic record, so it must never lose a record; a lockstep loop has no deadline,
    so waiting costs throughput only, and only when the writer is slower than the loop.

Values are checked against their topic's schema by the writer (thread or process); a record
that does not fit (a string in a number field, ...) is rejected and counted
(:attr:`rejected`), never raised into the loop; :meth:`flush` raises the first such error.
The checks that need nothing but the call's arguments (time stamps, identifiers, field
names) still raise at the call. With ``flush_interval_s=0`` there is no thread: each call
encodes and writes before it returns (the synchronous path, for tools that convert files
and for comparison).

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
Every ``flush_interval_s`` (50 ms by default) the writer closes the open chunk, writes it
with its message indexes and flushes the file to the kernel, so a SIGKILL loses at most the
last ``flush_interval_s`` of records plus what was still in the buffer (with a writer
process, a SIGKILL of the node loses only what was in the buffer: the process sees its input
end and finishes the file; killing both leaves a file to recover) (it sits in the page
cache: surviving power loss would take an ``fsync``, which this writer does not do).
:func:`~can_bridge.trace.recover` turns the file a killed process left into a complete one.
Memory does not grow with the recording: see :mod:`can_bridge.trace._mcapwrite`.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import math
import operator
import os
import pickle
import select
import struct
import subprocess
import sys
import threading
import time
import types
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

from mcap.writer import CompressionType

from hilcan import __version__
from hilcan.errors import TraceError

from . import _schema
from ._mcapfile import Compression, compression_type
from ._schema import Clock, FieldType
from ._sink import (
    ATTACH,
    BINARY,
    EVENT,
    FLUSH,
    FRAME,
    MESSAGE,
    METADATA,
    NOTES,
    RECORD,
    REGISTER,
    TRACE_BUFFER,
    Sink,
)

log = logging.getLogger(__name__)

FRAMES_TOPIC = "/can/frames"
DECODED_PREFIX = "/can/decoded/"
TRUTH_TOPIC = "/plant/truth"
INTERNALS_TOPIC = "/controller/internals"
EVENTS_TOPIC = "/events"


DEFAULT_FLUSH_INTERVAL_S = 0.05
DEFAULT_CHUNK_SIZE = 256 * 1024
DEFAULT_BUFFER_RECORDS = 8192

Overflow = Literal["block", "drop"]

_MAX_STANDARD_ID = 0x7FF
_MAX_EXTENDED_ID = 0x1FFF_FFFF
_T_MAX = 2**64

#: The writer thread sleeps this long when the buffer is empty (s).
_POLL_S = 0.005
#: Realtime, once a loop says when its cycles end (:meth:`TraceWriter.cycle_done`): the
#: writer thread's longest sleep without such a call (s); those calls wake it otherwise.
_CYCLE_BACKSTOP_S = 0.05
#: A blocked caller re-checks for room this often (s).
_BLOCK_POLL_S = 0.0002
#: In "drop" mode the writer thread lets go of the GIL after this many records, so that the
#: realtime loop, when it wakes, does not wait for a long batch.
_YIELD_EVERY = 8
_YIELD_S = 1e-5

#: A record field's kind as the compiled buffer takes it.
_KIND_CODES = {"number": ord("n"), "integer": ord("i"), "boolean": ord("b"), "string": ord("s")}
#: Frame header of a pickled batch sent to the writer process.
_LENGTH = struct.Struct("<I")
#: The pipe to the writer process, bytes (Linux ``F_SETPIPE_SZ``; 1 MiB is the default
#: ``/proc/sys/fs/pipe-max-size``): a batch goes in one write that does not wait for the
#: reader. Each write releases the GIL and must take it back, and in a lockstep loop that
#: never releases it on its own that costs the loop a hand-over (tens of µs here) each time.
_PIPE_BYTES = 1 << 20
#: How long wait_ready() waits for the writer process to start (s).
_READY_S = 10.0
#: How long close() waits for the writer process to finish the file (s).
_PROCESS_EXIT_S = 120.0


def _child_env() -> dict[str, str]:
    """The writer process's environment: this one, with the folder this process's
    ``can_bridge`` package was imported from first on ``PYTHONPATH`` (the child then runs
    the same code, from whatever folder it starts in)."""
    root = str(Path(__file__).resolve().parents[2])
    env = dict(os.environ)
    rest = env.get("PYTHONPATH")
    env["PYTHONPATH"] = root if not rest else f"{root}{os.pathsep}{rest}"
    return env


def _write_all(fd: int, head: bytes, data: bytes) -> None:
    """Write ``head`` then ``data`` to ``fd`` (a blocking pipe): one ``writev`` while they fit."""
    sent = os.writev(fd, (head, data))
    total = len(head) + len(data)
    if sent < total:
        rest = memoryview(head + data)[sent:]
        while rest:
            rest = rest[os.write(fd, rest) :]


@dataclass
class _Topic:
    topic: str
    channel_id: int
    fields: dict[str, FieldType] | None  # None: a fixed schema (frames, events)


class TraceWriter:
    """Write an MCAP trace from a loop that must not wait: chunked, indexed, protobuf and JSON
    messages.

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
    writer
        ``"thread"``: a writer thread of this process encodes and writes. ``"process"``: the
        writer thread only pickles the buffered tuples and pipes them to a writer process
        (``python -m can_bridge.trace._child``) that encodes, compresses and writes, so the
        loop's process spends ~1 µs a record, and the encoding does not take the GIL from the
        loop as a thread's would. The
        process finishes the file when its input ends, even when this process is killed.
    compiled
        With a writer thread: :meth:`frame` and :meth:`row` append plain frames and float
        rows to the compiled codec's loop-side buffer (``hc_trace.h``: one C call, no Python
        object per record), whose blocks the writer expands into the same messages; the
        rest takes the Python path. False: every call takes the Python path (the same file).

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
        writer: Literal["thread", "process"] = "thread",
        compiled: bool = True,
    ) -> None:
        self.path = Path(path)
        if writer not in ("thread", "process"):
            raise TraceError(f"{self.path}: writer must be 'thread' or 'process', got {writer!r}")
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
        self.clock: Clock = clock
        self.anchor_ns = anchor
        self._offset = anchor if clock == "plant" else 0
        self._receive = clock == "receive"
        self.flush_interval_s = flush_interval_s
        self._process: subprocess.Popen[bytes] | None = None
        self._pipe = -1  # the writer process's stdin
        self._ready = False  # the writer process has said it started
        self._sink: Sink | None = None
        self._flushed: set[int] = set()
        self._flush_lock = threading.Lock()
        if writer == "process" and flush_interval_s > 0:
            self._start_process(kind, chunk_size, profile, library)
        else:
            self._sink = self._open_sink(kind, chunk_size, profile, library)
        # Caller side: topics (registered on first use), the buffer, drop counts.
        self._topics: dict[str, _Topic] = {}
        self._schemas: dict[bytes, int] = {}
        self._register_lock = threading.Lock()
        self._frames: _Topic | None = None
        # decoded(): per message, its signal names, topic and record schema
        self._decoded: dict[str, tuple[tuple[str, ...], str, dict[str, FieldType]]] = {}
        self._events: _Topic | None = None
        self._queue: deque[tuple[Any, ...]] = deque()
        self._capacity = buffer_records
        self._drop = overflow == "drop"
        self.overflow: Overflow = overflow
        self._dropped: dict[str, int] = {}
        self._closed = False
        # Writer side (or what the writer process last reported).
        self._rejected: dict[str, int] = {}
        self._failure: str | None = None
        self._reported_drops: dict[str, int] = {}
        self._last_times = (0, self._offset)
        # Realtime ("drop"): the writer wakes every 5 ms and lets go of the GIL every few
        # records, so a waking loop thread never waits long for it. Lockstep ("block"): it
        # wakes once per flush interval and drains in one burst: fewer hand-overs of the GIL
        # between the loop's threads and the writer, which is what costs throughput.
        self._poll_s = _POLL_S if self._drop else max(flush_interval_s, _POLL_S)
        self._sync_lock = threading.Lock()  # the synchronous path's writer (no thread)
        self._wake = threading.Event()
        self._next_kick = 0.0  # cycle_done(): when it may wake the writer thread next
        self._kicked = False  # a loop calls cycle_done(): the writer waits for it
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        # The compiled loop-side buffer (with a writer thread): the nodes it knows by index,
        # the row topics it takes (channel id, fields), both filled by the Python path.
        self._node_ids: dict[str, int] = {}
        self._row_topics: dict[str, tuple[int, int]] = {}
        self._decoded_ids: dict[str, tuple[int, tuple[str, ...]]] = {}  # message: channel, names
        # record(): topic -> channel, field names, kinds (b"n", b"i", b"b"), the schema passed
        self._record_topics: dict[str, tuple[int, tuple[str, ...], bytes, object]] = {}
        self._cbuf: Any = None
        if flush_interval_s > 0 and compiled and TRACE_BUFFER is not None:
            self._cbuf = TRACE_BUFFER(
                self._queue,
                buffer_records,
                types.MethodType(TraceWriter.frame, self),
                types.MethodType(TraceWriter.row, self),
                types.MethodType(TraceWriter.decoded, self),
                types.MethodType(TraceWriter.record, self),
                self._node_ids,
                self._row_topics,
                self._decoded_ids,
                self._record_topics,
                self._offset,
                self._receive,
                BINARY,
            )
            self.frame = self._cbuf.frame  # type: ignore[method-assign]
            self.frames = self._cbuf.frames  # type: ignore[method-assign]
            self.row = self._cbuf.row  # type: ignore[method-assign]
            self.decoded = self._cbuf.decoded  # type: ignore[method-assign]
            self.record = self._cbuf.record  # type: ignore[method-assign]
        if flush_interval_s > 0:
            self._thread = threading.Thread(
                target=self._run, name=f"trace-writer {self.path.name}", daemon=True
            )
            self._thread.start()

    def _open_sink(
        self, kind: CompressionType, chunk_size: int, profile: str, library: str
    ) -> Sink:
        try:
            file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise TraceError(f"{self.path}: cannot create trace file: {exc.strerror}") from exc
        self._file = file
        from . import _proto  # noqa: F401 - imported now, not by the first channel mid-run

        try:
            return Sink(
                file,
                self.path,
                kind,
                chunk_size,
                profile=profile,
                library=library,
                clock=self.clock,
                anchor_ns=self.anchor_ns,
                on_flush=lambda event: event.set(),
            )
        except OSError as exc:
            with contextlib.suppress(OSError):  # closing flushes the same bytes again
                file.close()
            raise TraceError(f"{self.path}: cannot write trace file: {exc.strerror}") from exc

    def _start_process(
        self, kind: CompressionType, chunk_size: int, profile: str, library: str
    ) -> None:
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
        except OSError as exc:
            raise TraceError(f"{self.path}: cannot create trace file: {exc.strerror}") from exc
        settings = {
            "fd": fd,
            "path": str(self.path),
            "compression": kind.name,
            "chunk_size": chunk_size,
            "profile": profile,
            "library": library,
            "clock": self.clock,
            "anchor_ns": self.anchor_ns,
            "flush_interval_s": self.flush_interval_s,
        }
        try:
            self._process = subprocess.Popen(
                # -P: not the working folder first on sys.path (a can_bridge/ there would be
                # imported instead); this process's package folder first instead
                [sys.executable, "-P", "-m", "can_bridge.trace._child", json.dumps(settings)],
                env=_child_env(),
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                pass_fds=(fd,),
                start_new_session=True,  # a signal meant for the node leaves the file whole
            )
        except OSError as exc:
            raise TraceError(f"{self.path}: cannot start the trace writer: {exc}") from exc
        finally:
            os.close(fd)
        assert self._process.stdin is not None
        self._pipe = self._process.stdin.fileno()
        with contextlib.suppress(OSError, AttributeError):  # Linux: a batch in one write
            fcntl.fcntl(self._pipe, fcntl.F_SETPIPE_SZ, _PIPE_BYTES)

    @classmethod
    def for_mode(cls, path: str | Path, mode: str, **kwargs: Any) -> TraceWriter:
        """A writer set up for a run in ``mode``.

        ``"lockstep"``: log time = anchor + plant time, a full buffer blocks (the trace is the
        run's deterministic record and must not lose a record). ``"realtime"``: log time = the
        wall clock when a record is handed over, a full buffer drops and counts (the loop never
        waits on the trace). Both encode and write in a writer process (``writer="process"``)
        unless ``writer`` says otherwise.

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
        kwargs.setdefault("writer", "process")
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
    def thread_id(self) -> int | None:
        """The native id of the writer thread (``None``: no thread, or not started), for
        :func:`~can_bridge.rt.realtime_section`'s companions: it takes the GIL beside the
        loop."""
        return self._thread.native_id if self._thread is not None else None

    @property
    def backlog(self) -> int:
        """Records in the buffer, not yet written."""
        return self._backlog()

    def close(self) -> None:
        """Write what is buffered, finish the file (summary, indexes, footer), close it.

        Idempotent.

        Raises
        ------
        TraceError
            Writing failed (e.g. the disk is full); the file is closed all the same, as
            complete as it could be made.
        """
        with self._register_lock:
            if self._closed:
                return
            self._closed = True
            if self._cbuf is not None:
                self._cbuf.close()  # every later call takes the Python path, which refuses it
        if self._thread is not None:
            self._stop.set()
            self._wake.set()
            self._thread.join()
            self._thread = None
        self._send_remaining()  # anything appended while the thread was stopping, the notes
        if self._process is not None:
            self._close_process()
        else:
            self._close_sink()
        for topic, count in self._rejected.items():
            log.warning(
                "%s: %s: %d records did not fit the topic's schema", self.path, topic, count
            )
        if self._failure is not None:
            raise TraceError(f"{self.path}: writing the trace failed: {self._failure}")

    def wait_ready(self, timeout_s: float = _READY_S) -> bool:
        """Wait until the writer process has started (its interpreter and imports: some
        100 ms of CPU time), so that a loop started next does not share the machine's cores
        with that start-up; True when it has (or there is no process). A node calls this at
        the end of its set-up. After ``timeout_s`` it logs a warning and returns False (the
        records are buffered meanwhile, nothing is lost).
        """
        process = self._process
        if process is None or self._ready:
            return True
        assert process.stdout is not None
        ready, _, _ = select.select([process.stdout], [], [], timeout_s)
        if not ready:
            log.warning(
                "%s: the trace's writer process has not started in %.0f s", self.path, timeout_s
            )
            return False
        self._ready = self._read_reply(lambda m: bool(m.get("ready"))) is not None
        return self._ready

    def flush(self) -> None:
        """Write everything handed over so far, close the open chunk, flush to the kernel.

        Raises
        ------
        TraceError
            The writer is closed, writing failed, or a record handed over since the last
            flush did not fit its topic's schema (the first such error).
        """
        self._check_open()
        error: str | None = None
        if self._process is not None:
            with self._flush_lock:
                token = len(self._flushed) + 1
                self._flushed.add(token)
                self._append((FLUSH, token))
                self._wake.set()
                reply = self._read_reply(lambda m: m.get("flush") == token)
                if reply is not None:
                    error = reply.get("error")
        elif self._thread is not None:
            done = threading.Event()
            self._append((FLUSH, done))
            self._wake.set()
            while not done.wait(0.1):
                if self._thread is None or not self._thread.is_alive():
                    break
        else:
            with self._sync_lock:
                self._write(self._take())
                if self._failure is None and self._sink is not None:
                    self._sink.flush()
        if self._sink is not None:
            self._rejected = dict(self._sink.rejected)
            taken = self._sink.take_error()
            error = str(taken) if taken is not None else None
        if self._failure is not None:
            raise TraceError(f"{self.path}: writing the trace failed: {self._failure}")
        if error is not None:
            raise TraceError(error)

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
            entry,
            (FRAME, entry.channel_id, t_ns, log_t, arb_id, bool(extended), data, direction, node),
        )
        ids = self._node_ids
        if self._cbuf is not None and node not in ids and type(node) is str and len(ids) < 256:
            ids[node] = len(ids)  # the compiled buffer takes this node's frames from now on

    def frames(
        self,
        t_ns: int,
        frames: Sequence[tuple[int, bytes]],
        direction: Literal["rx", "tx"],
        node: str,
        extended: bool = True,
    ) -> None:
        """Record several raw CAN frames of one time, in order: :meth:`frame` for each
        ``(arb_id, data)`` of ``frames``, in one call (a node's sensor set: one call a cycle
        where a call per frame cost the loop more than the recording itself)."""
        frame = self.frame
        for pair in frames:
            if len(pair) != 2:
                raise ValueError(f"frames: each item is (arb_id, data), got {len(pair)} values")
            frame(t_ns, pair[0], pair[1], direction, node, extended)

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

    def decoded(self, t_ns: int, message_name: str, signals: Mapping[str, Any]) -> None:
        """Record a received message's decoded signals on ``/can/decoded/<message_name>``,
        every value as a float: what :meth:`signals` writes for ``{name: float(value)}``
        (a cantools ``NamedSignalValue`` by its number, a value without one as NaN, which
        the message leaves out). The nodes' call: one tuple, no dict (:meth:`row`).

        Parameters
        ----------
        t_ns
            Plant time in integer nanoseconds.
        message_name
            DBC message name.
        signals
            Signal name to decoded value, in the message's signal order (a decode that gives
            another order is recorded all the same, through :meth:`signals`).
        """
        row = self._decoded.get(message_name)
        if row is None:
            topic = f"{DECODED_PREFIX}{message_name}"
            known = self._topics.get(topic)
            names = tuple(known.fields or ()) if known is not None else tuple(signals)
            schema: dict[str, FieldType] = dict.fromkeys(names, "number")
            row = self._decoded[message_name] = (names, topic, schema)
        names, topic, schema = row
        if tuple(signals) != names:
            self.signals(t_ns, message_name, {k: _number(v) for k, v in signals.items()})
            return
        try:
            values = tuple(map(float, signals.values()))
        except (TypeError, ValueError):
            values = tuple(map(_number, signals.values()))
        self.row(t_ns, topic, values, schema, f"hilcan.decoded.{message_name}")
        if self._cbuf is not None and message_name not in self._decoded_ids:
            entry = self._topics.get(topic)
            if entry is not None and tuple(entry.fields or ()) == names:
                self._decoded_ids[message_name] = (entry.channel_id, names)  # the compiled's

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
            of the message (as JSON, which has no NaN, must; the field reads as missing).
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
        if self._cbuf is not None and topic not in self._record_topics:
            kinds = bytes(_KIND_CODES.get(kind, 0) for kind in (entry.fields or {}).values())
            if entry.fields and 0 not in kinds:  # every kind known: the compiled buffer's from now
                names = tuple(entry.fields)
                self._record_topics[topic] = (entry.channel_id, names, kinds, schema)

    def row(
        self,
        t_ns: int,
        topic: str,
        values: tuple[Any, ...],
        schema: Mapping[str, FieldType],
        schema_name: str | None = None,
    ) -> None:
        """Record a flat record given as a tuple in ``schema``'s field order: what
        :meth:`record` writes for ``dict(zip(schema, values))``, without the dict (the loop's
        cheapest call, for a topic whose fields are known at set-up, e.g. ``/plant/truth``).

        Parameters
        ----------
        t_ns
            Plant time in integer nanoseconds.
        topic
            The topic; registered with ``schema`` on first use (also by :meth:`record`).
        values
            One value per field of ``schema``, in its order (a tuple: not copied).
        schema
            Field name to ``"number"``, ``"integer"``, ``"boolean"`` or ``"string"``: the
            topic's schema, read on the topic's first use only (pass the same mapping every
            time; it is compared only when a row does not fit).
        schema_name
            The schema's name when the topic is registered (default: as :meth:`record`
            names it; :meth:`signals`' topics are ``hilcan.decoded.<message>``).

        Raises
        ------
        TraceError
            A schema that differs from the topic's, a values tuple of another length, or a
            topic reserved for frames or events. (A value of the wrong type is rejected on the
            writer's side: see :attr:`rejected` and :meth:`flush`.)
        """
        entry = self._topics.get(topic)
        if entry is None:
            where = f"{self.path}: {topic}"
            if topic in (FRAMES_TOPIC, EVENTS_TOPIC):
                raise TraceError(f"{where}: topic is reserved; use frame() or event()")
            fields = _schema.check_fields(schema, where)
            _schema.conform(dict(zip(fields, values, strict=False)), fields, where)
            name = schema_name or "hilcan.record" + topic.replace("/", ".")
            entry = self._new_record_topic(topic, fields, name)
        fields = entry.fields
        if fields is None or type(values) is not tuple or len(values) != len(fields):
            self._bad_row(entry, values, schema)
        if type(t_ns) is not int or not 0 <= t_ns < _T_MAX:
            t_ns = _check_time(t_ns, f"{self.path}: {topic}")
        log_t = time.time_ns() if self._receive else t_ns + self._offset
        self._put(entry, (RECORD, entry.channel_id, t_ns, log_t, values))
        if (
            self._cbuf is not None
            and topic not in self._row_topics
            and all(kind == "number" for kind in fields.values())
        ):
            self._row_topics[topic] = (entry.channel_id, len(fields))  # the compiled buffer's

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
        self._put(
            entry, (EVENT, entry.channel_id, t_ns, log_t, kind, _schema.jsonable(detail or {}))
        )

    def cycle_done(self) -> None:
        """Say that the caller's cycle is over: a realtime node calls this once it has
        nothing to do until its next deadline or frame.

        With ``overflow="drop"`` (realtime) the writer thread then takes what is buffered, at
        most once per poll interval (5 ms), so that it holds the GIL while the loop waits,
        not at a moment of its own: a loop waking at its deadline while the writer holds the
        GIL waits for it, up to the interpreter's switch interval. A writer this is never
        called on wakes on its own every poll interval. Otherwise a no-op; never blocks.
        """
        if self._drop and self._thread is not None:
            now = time.monotonic()
            if now >= self._next_kick:
                self._next_kick = now + self._poll_s
                self._kicked = True
                self._wake.set()

    def message(
        self, t_ns: int, topic: str, schema: Mapping[str, Any], message: Mapping[str, Any]
    ) -> None:
        """Record one JSON message of a fixed schema (``/robot_description``, ...).

        Encoded at the call, on the caller's thread: for messages written once or rarely,
        not on a loop's hot path (use :meth:`record` there).

        Parameters
        ----------
        t_ns
            Plant time in integer nanoseconds (publish time; log time per ``clock``).
        topic
            The topic; its schema is registered on first use.
        schema
            A JSON Schema whose ``title`` is the schema's name (e.g. ``std_msgs/String``).
        message
            The message, JSON-able (non-finite floats are refused).

        Raises
        ------
        TraceError
            The topic is reserved or holds another schema, the schema has no title, or the
            message is not JSON.
        """
        if type(t_ns) is not int or not 0 <= t_ns < _T_MAX:
            t_ns = _check_time(t_ns, f"{self.path}: {topic}")
        where = f"{self.path}: {topic}"
        name = schema.get("title")
        if not isinstance(name, str) or not name:
            raise TraceError(f"{where}: the schema needs a title (its name)")
        if topic in (FRAMES_TOPIC, EVENTS_TOPIC):
            raise TraceError(f"{where}: topic is reserved; use frame() or event()")
        entry = self._topics.get(topic)
        if entry is None:
            entry = self._register(topic, name, schema, None)
        elif entry.fields is not None:
            raise TraceError(f"{where}: the topic holds flat records; use record()")
        try:
            payload = _schema.encode(message)
        except (TypeError, ValueError) as exc:
            raise TraceError(f"{where}: message is not JSON: {exc}") from exc
        log_t = time.time_ns() if self._receive else t_ns + self._offset
        self._put(entry, (MESSAGE, entry.channel_id, t_ns, log_t, payload))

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
        self._put_always((METADATA, str(name), dict(data)))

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
        self._put_always((ATTACH, str(name), str(media_type), bytes(data), t))

    # -- internals: the caller's side -------------------------------------------------------

    def _put(self, entry: _Topic, item: tuple[Any, ...]) -> None:
        if self._backlog() >= self._capacity and (self._drop or not self._wait_for_room()):
            self._dropped[entry.topic] = self._dropped.get(entry.topic, 0) + 1
            return
        if self._closed:
            raise TraceError(f"{self.path}: trace writer is closed")
        self._append(item)
        if self._thread is None:
            self._write_sync()

    def _append(self, item: tuple[Any, ...]) -> None:
        """Queue ``item`` after the records the compiled buffer holds (in one step)."""
        if self._cbuf is not None:
            self._cbuf.put(item)
        else:
            self._queue.append(item)

    def _backlog(self) -> int:
        """Records waiting for the writer (a compiled block counted by its records)."""
        return len(self._queue) if self._cbuf is None else self._cbuf.backlog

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
        self._put(entry, (RECORD, entry.channel_id, t_ns, log_t, dict(values)))

    def _put_always(self, item: tuple[Any, ...]) -> None:
        """File-level and registration records: never dropped, never blocked."""
        self._check_open()
        self._append(item)
        if self._thread is None:
            self._write_sync()

    def _wait_for_room(self) -> bool:
        """Block until the buffer has room; False when the writer has stopped (failed or
        closing), so nothing will make room: the record is then dropped and counted."""
        while self._backlog() >= self._capacity:
            thread = self._thread
            if thread is None or not thread.is_alive() or self._failure is not None:
                return False
            time.sleep(_BLOCK_POLL_S)
        return True

    def _bad_row(self, entry: _Topic, values: object, schema: Mapping[str, FieldType]) -> None:
        where = f"{self.path}: {entry.topic}"
        if entry.fields is None:
            raise TraceError(f"{where}: the topic holds fixed-schema messages, not records")
        if dict(schema) != entry.fields:
            raise TraceError(f"{where}: schema {dict(schema)} differs from {entry.fields}")
        if type(values) is not tuple:
            raise TraceError(f"{where}: a row's values must be a tuple: {type(values).__name__}")
        raise TraceError(
            f"{where}: a row of {len(values)} values; the topic has {len(entry.fields)} fields"
        )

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
            if self._cbuf is not None:
                self._cbuf.set_frames_channel(entry.channel_id)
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
            self._append(
                (
                    REGISTER,
                    topic,
                    entry.channel_id,
                    fields,
                    schema_name,
                    data if new_schema else None,
                    schema_id,
                )
            )
            self._topics[topic] = entry
        return entry

    def _check_open(self) -> None:
        if self._closed:
            raise TraceError(f"{self.path}: trace writer is closed")

    # -- internals: the writer's side -------------------------------------------------------

    def _run(self) -> None:
        """The writer thread: take what is buffered, write it (or send it to the writer
        process), close a chunk every flush interval."""
        interval = self.flush_interval_s
        next_flush = time.monotonic() + interval
        sink = self._sink
        while True:
            stopping = self._stop.is_set()
            batch = self._take()
            if batch:
                self._write(batch)
            if self._failure is not None:
                return
            if self._dropped != self._reported_drops and not self._backlog():
                self._report_drops()  # caught up after an overflow: say so
            now = time.monotonic()
            if now >= next_flush:
                if sink is not None:
                    try:
                        sink.flush()
                    except (OSError, ValueError) as exc:
                        self._fail(exc)
                        return
                next_flush = now + interval
            if stopping and not self._backlog():
                return
            if not batch:
                poll = _CYCLE_BACKSTOP_S if self._kicked else self._poll_s
                self._wake.wait(min(poll, max(next_flush - now, 0.0)))
                self._wake.clear()

    def _take(self) -> list[tuple[Any, ...]]:
        if self._cbuf is not None:
            return self._cbuf.drain()  # the queue, then the compiled buffer's records
        queue = self._queue
        popleft = queue.popleft
        return [popleft() for _ in range(len(queue))]

    def _write(self, batch: list[tuple[Any, ...]]) -> None:
        """Write a batch into the file (thread, synchronous) or send it to the process."""
        if self._failure is not None or not batch:
            return
        last = batch[-1]
        if last[0] in (FRAME, RECORD, EVENT, MESSAGE, BINARY):
            self._last_times = (last[2], last[3])
        try:
            if self._process is not None:
                data = pickle.dumps(batch, protocol=pickle.HIGHEST_PROTOCOL)
                _write_all(self._pipe, _LENGTH.pack(len(data)), data)
            else:
                assert self._sink is not None
                pause = _pause if self._drop and self._thread is not None else None
                self._sink.write(batch, pause)
        except (OSError, ValueError) as exc:  # disk full, the writer process gone, ...
            self._fail(exc)

    def _write_sync(self) -> None:
        with self._sync_lock:
            self._write(self._take())
        if self._failure is not None:
            raise TraceError(f"{self.path}: writing the trace failed: {self._failure}")
        assert self._sink is not None
        error = self._sink.take_error()
        if error is not None:
            self._rejected = dict(self._sink.rejected)
            raise error

    def _fail(self, exc: BaseException) -> None:
        self._failure = f"{exc}"
        log.error("%s: trace writer stopped: %s", self.path, exc)

    def _send_remaining(self) -> None:
        """At close: what is still buffered, a last overflow report, the notes."""
        self._write(self._take())
        self._report_drops()
        self._append((NOTES, dict(self._dropped), self._capacity, self.overflow))
        self._write(self._take())

    def _close_sink(self) -> None:
        sink = self._sink
        assert sink is not None
        try:
            if self._failure is None:
                sink.finish()
        except (OSError, ValueError) as exc:
            self._failure = f"{exc}"
        finally:
            sink.discard()
            try:
                self._file.close()
            except OSError as exc:
                self._failure = self._failure or f"{exc}"
        self._rejected = dict(sink.rejected)

    def _close_process(self) -> None:
        process = self._process
        assert process is not None
        assert process.stdin is not None
        with contextlib.suppress(OSError):
            process.stdin.close()  # the writer process finishes the file at end of input
        reply = self._read_reply(lambda m: bool(m.get("final")))
        try:
            process.wait(timeout=_PROCESS_EXIT_S)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
            self._failure = self._failure or "the writer process did not finish in time"
        if process.stdout is not None:
            process.stdout.close()
        if reply is None:
            self._failure = self._failure or f"the writer process ended ({process.returncode})"

    def _read_reply(self, wanted: Callable[[dict[str, Any]], bool]) -> dict[str, Any] | None:
        """Read the writer process's JSON lines until one is ``wanted`` (None at its end)."""
        process = self._process
        assert process is not None
        assert process.stdout is not None
        for line in process.stdout:
            message = json.loads(line)
            self._ready = self._ready or bool(message.get("ready"))
            self._rejected = dict(message.get("rejected") or {})
            if message.get("failure"):
                self._failure = self._failure or str(message["failure"])
            if wanted(message):
                return message
        return None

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
        self._append((EVENT, entry.channel_id, t, log_t, "trace_overflow", detail))
        log.warning("%s: trace buffer overflowed: dropped %s", self.path, new)


def _pause() -> None:
    time.sleep(_YIELD_S)  # let a waking loop thread take the GIL


def _number(value: Any) -> float:
    """A decoded signal as a float: a cantools ``NamedSignalValue`` by its number, anything
    without one NaN."""
    try:
        return float(getattr(value, "value", value))
    except (TypeError, ValueError):
        return math.nan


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
