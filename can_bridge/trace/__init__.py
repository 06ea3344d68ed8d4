"""MCAP traces of hilcan runs: write, read, recover after a crash, merge per run.

Topics (JSON messages on JSON-schema channels, every message with a Foxglove
``timestamp: {sec, nsec}`` equal to its publish time, which is plant time; the log time is a
wall-clock anchor plus plant time in lockstep, the receive time in realtime, as the
``hilcan.clock`` metadata record says):

``/can/frames``
    raw frames: ``id``, ``extended``, ``dlc``, ``data`` (byte values), ``direction``
    (``rx``/``tx``), ``node``.
``/can/decoded/<Message>``
    one number field per DBC signal.
``/plant/truth``, ``/controller/internals``
    flat records of numbers, booleans and strings.
``/events``
    ``kind`` and free-form ``detail``.
"""

from ._schema import CLOCK_METADATA
from ._sink import TRACE_METADATA
from .reader import TraceAttachment, TraceClock, TraceReader
from .repair import MergedInput, MergeReport, RecoveryReport, merge, recover
from .writer import (
    DECODED_PREFIX,
    DEFAULT_BUFFER_RECORDS,
    DEFAULT_FLUSH_INTERVAL_S,
    EVENTS_TOPIC,
    FRAMES_TOPIC,
    INTERNALS_TOPIC,
    TRUTH_TOPIC,
    TraceWriter,
)

__all__ = [
    "CLOCK_METADATA",
    "DECODED_PREFIX",
    "DEFAULT_BUFFER_RECORDS",
    "DEFAULT_FLUSH_INTERVAL_S",
    "EVENTS_TOPIC",
    "FRAMES_TOPIC",
    "INTERNALS_TOPIC",
    "TRACE_METADATA",
    "TRUTH_TOPIC",
    "MergeReport",
    "MergedInput",
    "RecoveryReport",
    "TraceAttachment",
    "TraceClock",
    "TraceReader",
    "TraceWriter",
    "merge",
    "recover",
]
