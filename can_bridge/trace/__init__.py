"""MCAP traces of hilcan runs: write, read, recover after a crash, merge per run.

Topics (protobuf messages on ``/can/frames`` and the flat records, JSON on JSON-schema
channels for the others: :mod:`can_bridge.trace._proto`; every message with a Foxglove
``timestamp`` equal to its publish time, which is plant time; the log time is a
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
``/robot_description``, ``/tf``
    a machine with a 3-D view: its URDF (``std_msgs/String``) and every link's
    ``foxglove.FrameTransform``, whose ``timestamp`` is the log time
    (:mod:`can_bridge.trace.view3d`).
"""

import importlib
from typing import TYPE_CHECKING, Any

#: Where each public name lives. They are imported on first use (PEP 562), so that the
#: trace's writer process (``python -m can_bridge.trace._child``) loads only what it uses,
#: not the reader's numpy nor the merge's mcap reader.
_LOCATIONS = {
    "CLOCK_METADATA": "_schema",
    "TRACE_METADATA": "_sink",
    "TraceAttachment": "reader",
    "TraceClock": "reader",
    "TraceReader": "reader",
    "MergedInput": "repair",
    "MergeReport": "repair",
    "RecoveryReport": "repair",
    "merge": "repair",
    "recover": "repair",
    "DECODED_PREFIX": "writer",
    "DEFAULT_BUFFER_RECORDS": "writer",
    "DEFAULT_FLUSH_INTERVAL_S": "writer",
    "EVENTS_TOPIC": "writer",
    "FRAMES_TOPIC": "writer",
    "INTERNALS_TOPIC": "writer",
    "TRUTH_TOPIC": "writer",
    "TraceWriter": "writer",
}

if TYPE_CHECKING:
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


def __getattr__(name: str) -> Any:
    module = _LOCATIONS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LOCATIONS})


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
