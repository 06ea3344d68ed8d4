"""The trace's writer process: pickled batches of items on stdin, an MCAP file out.

Started by :class:`~can_bridge.trace.TraceWriter` (``writer="process"``) with the trace file
already created (its descriptor passed in) and its settings as one JSON argument. Its input
is a sequence of frames, each a 4-byte little-endian length and a pickled list of items (see
:mod:`can_bridge.trace._sink`); it says when it has started, answers each FLUSH item, and
says when it ends, each with one JSON line on stdout. It finishes the file when its input
ends, whether the writer closed it or the process that owned the writer died (a killed node
leaves a complete trace, less what was still in its buffer). It ignores SIGINT and SIGTERM,
and runs in a session of its own, so that a signal meant for the node does not cut the file
short.
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import select
import signal
import struct
import sys
import time
from pathlib import Path
from typing import Any

# the protobuf encoder, imported before "ready" (the nodes' loops start after it): a first
# channel's registration mid-run does not wait ~30 ms for the protobuf library
from . import _proto  # noqa: F401
from ._sink import FLUSH, Sink

_LENGTH = struct.Struct("<I")


def main(argv: list[str]) -> int:
    """Run the writer process; ``argv[0]`` is the JSON settings."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    cfg = json.loads(argv[0])
    out = sys.stdout

    def say(message: dict[str, Any]) -> None:
        out.write(json.dumps(message) + "\n")
        out.flush()

    def status(sink: Sink | None, failure: str | None, **extra: Any) -> dict[str, Any]:
        error = sink.take_error() if sink is not None else None
        return {
            **extra,
            "rejected": sink.rejected if sink is not None else {},
            "error": str(error) if error is not None else None,
            "failure": failure,
        }

    path = Path(cfg["path"])
    stream = os.fdopen(cfg["fd"], "wb")
    sink: Sink | None = None
    failure: str | None = None
    try:
        sink = Sink(
            stream,
            path,
            cfg["compression"],  # the name: mcap's writer module is not loaded here
            cfg["chunk_size"],
            profile=cfg["profile"],
            library=cfg["library"],
            clock=cfg["clock"],
            anchor_ns=cfg["anchor_ns"],
            on_flush=lambda token: say(status(sink, None, flush=token)),
        )
    except OSError as exc:
        failure = f"{exc.strerror or exc}"
    say(status(sink, failure, ready=True))  # started: TraceWriter.wait_ready() waits for this
    interval = cfg["flush_interval_s"]
    pending = bytearray()
    next_flush = time.monotonic() + interval
    stdin = sys.stdin.fileno()
    while True:
        ready, _, _ = select.select([stdin], [], [], max(0.0, next_flush - time.monotonic()))
        if ready:
            data = os.read(stdin, 1 << 20)
            if not data:
                break  # the writer closed its end, or its process died
            pending += data
            while len(pending) >= _LENGTH.size:
                (size,) = _LENGTH.unpack_from(pending)
                if len(pending) < _LENGTH.size + size:
                    break
                batch = pickle.loads(pending[_LENGTH.size : _LENGTH.size + size])
                del pending[: _LENGTH.size + size]
                if sink is not None and failure is None:
                    try:
                        sink.write(batch)
                    except (OSError, ValueError) as exc:
                        failure = f"{exc}"
                if sink is None or failure is not None:  # still answer every flush
                    for item in batch:
                        if item[0] == FLUSH:
                            say(status(sink, failure, flush=item[1]))
        if time.monotonic() >= next_flush:
            if sink is not None and failure is None:
                try:
                    sink.flush()
                except (OSError, ValueError) as exc:
                    failure = f"{exc}"
            next_flush = time.monotonic() + interval
    if sink is not None:
        try:
            if failure is None:
                sink.finish()
        except (OSError, ValueError) as exc:
            failure = f"{exc}"
        finally:
            sink.discard()
    try:
        stream.close()
    except OSError as exc:
        failure = failure or f"{exc.strerror or exc}"
    with contextlib.suppress(OSError, ValueError):  # nobody listens if the node died
        say(status(sink, failure, final=True))
    return 0 if failure is None else 1


if __name__ == "__main__":
    code = main(sys.argv[1:])
    # The file is closed and the final status said: the node waits for this process's exit
    # (its teardown), which the interpreter's own shutdown would delay by tens of ms.
    with contextlib.suppress(OSError, ValueError):
        sys.stdout.flush()
        sys.stderr.flush()
    os._exit(code)
