"""JSON schemas of the trace topics and the conversion of values to schema-valid JSON.

Every channel carries a JSON Schema (``jsonschema`` encoding) whose ``type`` keywords are
single strings (``"number"``, not ``["number", "null"]``), so that any schema parser,
Foxglove's included, accepts it. JSON has no NaN or infinity: a non-finite number field is
left out of its message (the fields are declared but not required), and a reader sees it
as missing (:meth:`TraceReader.series` gives NaN there).
"""

from __future__ import annotations

import datetime
import json
import math
import sys
from collections.abc import Mapping
from typing import Any, Literal

from hilcan.errors import TraceError

CLOCK_METADATA = "hilcan.clock"
"""Name of the metadata record that says what log time means in a trace."""

Clock = Literal["plant", "receive", "absolute"]
"""What a trace's log time is (see :class:`~can_bridge.trace.TraceWriter`)."""

FieldType = Literal["number", "integer", "boolean", "string"]
"""The JSON type of one field of a flat record."""

FIELD_TYPES: tuple[FieldType, ...] = ("number", "integer", "boolean", "string")

TIME_SCHEMA: dict[str, Any] = {
    "type": "object",
    "title": "time",
    "description": "Foxglove time: seconds and nanoseconds since the trace's epoch",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
    "required": ["sec", "nsec"],
}

FRAME_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "hilcan.CanFrame",
    "description": "One raw CAN frame as seen by one node",
    "type": "object",
    "properties": {
        "timestamp": TIME_SCHEMA,
        "id": {"type": "integer", "minimum": 0, "maximum": 0x1FFF_FFFF},
        "extended": {"type": "boolean"},
        "dlc": {"type": "integer", "minimum": 0, "maximum": 64},
        "data": {
            "type": "array",
            "items": {"type": "integer", "minimum": 0, "maximum": 255},
            "maxItems": 64,
        },
        "direction": {"type": "string", "enum": ["rx", "tx"]},
        "node": {"type": "string"},
    },
    "required": ["timestamp", "id", "extended", "dlc", "data", "direction", "node"],
}

EVENT_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "hilcan.Event",
    "description": "A fault, safe-state entry, deadline miss or other discrete event",
    "type": "object",
    "properties": {
        "timestamp": TIME_SCHEMA,
        "kind": {"type": "string"},
        "detail": {"type": "object"},
    },
    "required": ["timestamp", "kind", "detail"],
}


def timestamp(t_ns: int) -> dict[str, int]:
    """Split integer nanoseconds into Foxglove's ``{"sec", "nsec"}`` time."""
    sec, nsec = divmod(t_ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def record_schema(title: str, fields: Mapping[str, FieldType]) -> dict[str, Any]:
    """The JSON Schema of a flat record with a ``timestamp`` and the given fields.

    Parameters
    ----------
    title
        Schema name, e.g. ``"hilcan.record.plant.truth"``.
    fields
        Field name to JSON type.

    Returns
    -------
    dict
        A JSON Schema object.
    """
    properties: dict[str, Any] = {"timestamp": TIME_SCHEMA}
    properties.update({name: {"type": kind} for name, kind in fields.items()})
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": properties,
        "required": ["timestamp"] + [name for name, kind in fields.items() if kind != "number"],
    }


def schema_bytes(schema: Mapping[str, Any]) -> bytes:
    """Canonical bytes of a schema (sorted keys), so equal schemas compare equal."""
    return json.dumps(schema, sort_keys=True, separators=(",", ":")).encode()


def infer_fields(values: Mapping[str, Any], where: str) -> dict[str, FieldType]:
    """Infer field types from a first record: bool → boolean, int/float → number, str → string.

    Parameters
    ----------
    values
        The first record written on a topic.
    where
        Topic name, for error messages.

    Returns
    -------
    dict
        Field name to JSON type.

    Raises
    ------
    TraceError
        A value is not a scalar of those kinds, or a field is named ``timestamp``.
    """
    fields: dict[str, FieldType] = {}
    for name, value in values.items():
        _check_name(name, where)
        if isinstance(value, _numpy_types()):
            value = value.item()
        if isinstance(value, bool):
            fields[name] = "boolean"
        elif isinstance(value, int | float):
            fields[name] = "number"
        elif isinstance(value, str):
            fields[name] = "string"
        else:
            raise TraceError(
                f"{where}: field {name!r} is a {type(value).__name__}; a trace record holds "
                "numbers, booleans and strings only (flatten arrays into q_0, q_1, ...)"
            )
    return fields


def check_fields(fields: Mapping[str, str], where: str) -> dict[str, FieldType]:
    """Check an explicitly given field-type mapping."""
    checked: dict[str, FieldType] = {}
    for name, kind in fields.items():
        _check_name(name, where)
        if kind not in FIELD_TYPES:
            raise TraceError(f"{where}: field {name!r} has type {kind!r}, not one of {FIELD_TYPES}")
        checked[name] = kind  # type: ignore[assignment]
    return checked


def _check_name(name: object, where: str) -> None:
    if not isinstance(name, str) or not name:
        raise TraceError(f"{where}: field names must be non-empty strings, got {name!r}")
    if name == "timestamp":
        raise TraceError(f"{where}: 'timestamp' is reserved for the message time stamp")


def conform(
    values: Mapping[str, Any], fields: Mapping[str, FieldType], where: str
) -> dict[str, Any]:
    """Check a record against its topic's fields and convert it to JSON-ready values.

    Non-finite numbers are dropped (JSON cannot hold them); numpy scalars become Python ones.

    Raises
    ------
    TraceError
        The record has other fields than the topic's schema, or a value of the wrong type.
    """
    if values.keys() != fields.keys():
        missing = sorted(fields.keys() - values.keys())
        extra = sorted(values.keys() - fields.keys())
        raise TraceError(
            f"{where}: record fields differ from the topic's schema "
            f"(missing {missing}, unexpected {extra})"
        )
    out: dict[str, Any] = {}
    numpy_types = _numpy_types()
    for name, value in values.items():
        kind = fields[name]
        if isinstance(value, numpy_types):
            value = value.item()
        if kind == "number":
            if isinstance(value, float):
                if math.isfinite(value):
                    out[name] = value
                continue
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif kind == "integer":
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif kind == "boolean":
            ok = isinstance(value, bool)
        else:
            ok = isinstance(value, str)
        if not ok:
            raise TraceError(
                f"{where}: field {name!r} is declared {kind} but got {type(value).__name__} "
                f"{value!r}"
            )
        out[name] = value
    return out


def _numpy_types(*, array: bool = False) -> tuple[type, ...]:
    """numpy's scalar type (and its array type), when numpy is loaded: no value can be one
    otherwise, and the trace's writer process starts faster without it."""
    np = sys.modules.get("numpy")
    if np is None:
        return ()
    return (np.generic, np.ndarray) if array else (np.generic,)


def jsonable(value: Any) -> Any:
    """Convert free-form event detail to JSON-ready data (non-finite floats → None)."""
    if isinstance(value, _numpy_types(array=True)):
        value = value.tolist()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, bytes):
        return value.hex()
    return str(value)


_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)


def encode(message: Mapping[str, Any]) -> bytes:
    """Compact JSON bytes of one message (raises on NaN rather than writing invalid JSON)."""
    return _ENCODER.encode(message).encode()


def clock_metadata(clock: Clock, anchor_ns: int) -> dict[str, str]:
    """The ``hilcan.clock`` metadata record of a trace.

    Parameters
    ----------
    clock
        ``"plant"``, ``"receive"`` or ``"absolute"``.
    anchor_ns
        Wall-clock anchor, Unix ns (log time = anchor + plant time for a plant clock).

    Returns
    -------
    dict
        ``log_time`` (the clock), ``publish_time`` (``"plant"``), ``anchor_ns`` and
        ``anchor_utc`` (ISO 8601).
    """
    utc = datetime.datetime.fromtimestamp(anchor_ns / 1e9, tz=datetime.UTC)
    return {
        "log_time": clock,
        "publish_time": "plant",
        "anchor_ns": str(anchor_ns),
        "anchor_utc": utc.isoformat(timespec="microseconds"),
    }
