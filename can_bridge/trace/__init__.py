"""MCAP traces of hilcan runs: write, read, recover after a crash, merge per run.

Topics (JSON messages on JSON-schema channels, every message with a Foxglove
``timestamp: {sec, nsec}`` equal to its log time):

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

from .reader import TraceAttachment, TraceReader
from .repair import MergedInput, MergeReport, RecoveryReport, merge, recover
from .writer import (
    DECODED_PREFIX,
    DEFAULT_FLUSH_INTERVAL_S,
    EVENTS_TOPIC,
    FRAMES_TOPIC,
    INTERNALS_TOPIC,
    TRUTH_TOPIC,
    TraceWriter,
)

__all__ = [
    "DECODED_PREFIX",
    "DEFAULT_FLUSH_INTERVAL_S",
    "EVENTS_TOPIC",
    "FRAMES_TOPIC",
    "INTERNALS_TOPIC",
    "TRUTH_TOPIC",
    "MergeReport",
    "MergedInput",
    "RecoveryReport",
    "TraceAttachment",
    "TraceReader",
    "TraceWriter",
    "merge",
    "recover",
]
