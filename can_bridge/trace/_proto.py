"""The protobuf encoding of a trace's hot channels: ``/can/frames`` and the flat records.

A JSON message spends most of its writer's time turning floats into text (``repr``'s
shortest round trip); a protobuf message holds each double as its 8 bytes. Foxglove reads
both. A protobuf channel's schema (encoding ``protobuf``) is a ``FileDescriptorSet`` with
its message's file and ``google/protobuf/timestamp.proto``, named by the message's full
name (https://mcap.dev/spec/registry#protobuf).

A flat record ``hilcan.record.plant.truth`` with fields ``a`` (number), ``n`` (integer) is::

    syntax = "proto2";
    package hilcan.record.plant;
    message truth {
      optional google.protobuf.Timestamp timestamp = 1;
      optional double a = 2;
      optional int64 n = 3;
    }

one field per record field, numbered in the topic's order from 2 (number → ``double``,
integer → ``int64``, boolean → ``bool``, string → ``string``). proto2, so that every
field has presence: a number left out (a non-finite float, as in a JSON record) reads
back as missing, and a zero as a zero. ``/can/frames`` is ``hilcan.CanFrame``
(:data:`FRAME_FIELDS`), its ``data`` bytes; proto3, as a frame has every field (a zero
is not written, and reads back as a zero).

The writer process encodes blocks of the loop's records with the compiled codec
(``hc_mcapblock.h``); :class:`Codec` (the ``protobuf`` library) is the reference it is
tested against, and the path of everything else. A reader decodes either into the dict
the JSON message would give: ``{"timestamp": {"sec", "nsec"}, ...}``, a frame's data as
a list of byte values.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
from google.protobuf.descriptor import Descriptor, FieldDescriptor

from ._schema import FieldType

ENCODING = "protobuf"
"""MCAP schema and message encoding of a protobuf channel."""

FRAME_NAME = "hilcan.CanFrame"
#: ``hilcan.CanFrame``'s fields after its time stamp (numbered from 2), with their types.
FRAME_FIELDS: tuple[tuple[str, int], ...] = (
    ("id", FieldDescriptor.TYPE_UINT32),
    ("extended", FieldDescriptor.TYPE_BOOL),
    ("dlc", FieldDescriptor.TYPE_UINT32),
    ("data", FieldDescriptor.TYPE_BYTES),
    ("direction", FieldDescriptor.TYPE_STRING),
    ("node", FieldDescriptor.TYPE_STRING),
)

_TYPES: dict[FieldType, int] = {
    "number": FieldDescriptor.TYPE_DOUBLE,
    "integer": FieldDescriptor.TYPE_INT64,
    "boolean": FieldDescriptor.TYPE_BOOL,
    "string": FieldDescriptor.TYPE_STRING,
}
_FIELD_TYPES = {v: k for k, v in _TYPES.items()}
_TIMESTAMP = "google.protobuf.Timestamp"
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
#: Field numbers 19000-19999 are protobuf's own; a record with more fields stays JSON.
_MOST_FIELDS = 19000 - 2


def usable(schema_name: str, fields: Mapping[str, FieldType]) -> bool:
    """True when a record of these fields can be a protobuf message named ``schema_name``:
    a dotted name of identifiers, identifier field names, fewer than 18998 fields."""
    return (
        all(_NAME.fullmatch(part) for part in schema_name.split("."))
        and all(_NAME.fullmatch(name) for name in fields)
        and len(fields) <= _MOST_FIELDS
    )


def _file(
    full_name: str, fields: list[tuple[str, int]], syntax: str = "proto2"
) -> descriptor_pb2.FileDescriptorProto:
    package, _, name = full_name.rpartition(".")
    file = descriptor_pb2.FileDescriptorProto(
        name=f"{full_name.replace('.', '/')}.proto",
        package=package,
        syntax=syntax,
        dependency=["google/protobuf/timestamp.proto"],
    )
    message = file.message_type.add(name=name)
    optional = FieldDescriptor.LABEL_OPTIONAL
    message.field.add(
        name="timestamp",
        number=1,
        label=optional,
        type=FieldDescriptor.TYPE_MESSAGE,
        type_name=f".{_TIMESTAMP}",
    )
    for number, (field, kind) in enumerate(fields, start=2):
        message.field.add(name=field, number=number, label=optional, type=kind)
    return file


def _timestamp_file() -> descriptor_pb2.FileDescriptorProto:
    file = descriptor_pb2.FileDescriptorProto()
    timestamp_pb2.DESCRIPTOR.CopyToProto(file)
    return file


def record_schema(schema_name: str, fields: Mapping[str, FieldType]) -> bytes:
    """The schema data (a serialized ``FileDescriptorSet``) of a flat record's channel."""
    file = _file(schema_name, [(name, _TYPES[kind]) for name, kind in fields.items()])
    return _schema_set(file)


def frame_schema() -> bytes:
    """The schema data of ``/can/frames`` (``hilcan.CanFrame``)."""
    return _schema_set(_file(FRAME_NAME, list(FRAME_FIELDS), "proto3"))


def _schema_set(file: descriptor_pb2.FileDescriptorProto) -> bytes:
    files = descriptor_pb2.FileDescriptorSet(file=[_timestamp_file(), file])
    return files.SerializeToString(deterministic=True)


def _message(schema_name: str, data: bytes) -> Descriptor:
    """The descriptor of ``schema_name`` in the schema data ``data`` (its own pool).

    Raises
    ------
    ValueError
        The data is not a ``FileDescriptorSet``, or has no such message.
    """
    try:
        files = descriptor_pb2.FileDescriptorSet.FromString(data)
        pool = descriptor_pool.DescriptorPool()
        for file in files.file:
            pool.Add(file)
        return pool.FindMessageTypeByName(schema_name)
    except Exception as exc:  # protobuf raises DecodeError, TypeError, KeyError
        raise ValueError(f"protobuf schema {schema_name!r}: {type(exc).__name__}: {exc}") from exc


class Codec:
    """Encode and decode the messages of one protobuf schema with the ``protobuf`` library.

    Parameters
    ----------
    schema_name
        The message's full name (the MCAP schema's name).
    data
        The schema data: a serialized ``FileDescriptorSet``.

    Raises
    ------
    ValueError
        The schema data does not describe that message.
    """

    def __init__(self, schema_name: str, data: bytes) -> None:
        descriptor = _message(schema_name, data)
        self._cls = message_factory.GetMessageClass(descriptor)
        self._read = _reader(descriptor)
        stamp = descriptor.fields_by_name.get("timestamp")
        self._stamp = (
            message_factory.GetMessageClass(stamp.message_type)
            if stamp is not None
            and stamp.message_type is not None
            and stamp.message_type.full_name == _TIMESTAMP
            else None
        )
        self.fields: dict[str, FieldType] | None = _flat_fields(descriptor)
        """A flat record's fields (name to type), or None for another message."""

    def encode(self, sec: int, nsec: int, values: Mapping[str, Any]) -> bytes:
        """A message of the time stamp and ``values`` (field name to value; a field left
        out is not set).

        Raises
        ------
        TypeError, ValueError
            A value the field cannot hold (protobuf's message says which).
        """
        if self._stamp is None:
            raise TypeError("the schema has no google.protobuf.Timestamp field 'timestamp'")
        return self._cls(
            timestamp=self._stamp(seconds=sec, nanos=nsec), **values
        ).SerializeToString()

    def encode_frame(
        self,
        sec: int,
        nsec: int,
        arb_id: int,
        extended: bool,
        data: bytes,
        direction: str,
        node: str,
    ) -> bytes:
        """A ``hilcan.CanFrame`` message."""
        return self.encode(
            sec,
            nsec,
            {
                "id": arb_id,
                "extended": extended,
                "dlc": len(data),
                "data": data,
                "direction": direction,
                "node": node,
            },
        )

    def decode(self, data: bytes) -> dict[str, Any]:
        """The message as the JSON message would read: set fields only, in field order;
        a time stamp as ``{"sec", "nsec"}``, bytes as a list of byte values, a message as
        a dict, a repeated field as a list.

        Raises
        ------
        ValueError
            The bytes are not a message of this schema.
        """
        try:
            message = self._cls.FromString(data)
        except Exception as exc:  # google.protobuf.message.DecodeError
            raise ValueError(f"{type(exc).__name__}: {exc}") from exc
        return self._read(message)


def utf8_safe(text: str) -> str:
    """``text`` with each lone surrogate (which has no UTF-8, so no protobuf string holds
    it) replaced by U+FFFD."""
    return text.encode("utf-16", "surrogatepass").decode("utf-16", "replace")


def as_dict(message: Any) -> dict[str, Any]:
    """A protobuf message as its JSON form would read (see :meth:`Codec.decode`)."""
    return _reader(message.DESCRIPTOR)(message)


_SCALAR, _STAMP, _BYTES, _MESSAGE = range(4)
_READERS: dict[Descriptor, Callable[[Any], dict[str, Any]]] = {}


def _reader(descriptor: Descriptor) -> Callable[[Any], dict[str, Any]]:
    """The function that turns a message of ``descriptor`` into a dict: a plan made once
    per message type (a field's ``HasField`` and ``getattr`` are far cheaper than
    ``ListFields``, which makes a descriptor object per set field)."""
    known = _READERS.get(descriptor)
    if known is not None:
        return known
    # (name, repeated, has presence, mode, message type)
    plan: list[tuple[str, bool, bool, int, Any]] = []
    for field in descriptor.fields:
        if field.type == FieldDescriptor.TYPE_MESSAGE:
            stamp = field.message_type.full_name == _TIMESTAMP
            mode, sub = (_STAMP, None) if stamp else (_MESSAGE, field.message_type)
        else:
            mode, sub = (_BYTES if field.type == FieldDescriptor.TYPE_BYTES else _SCALAR), None
        repeated = field.is_repeated
        plan.append((field.name, repeated, not repeated and field.has_presence, mode, sub))

    def read(message: Any) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for name, repeated, presence, mode, sub in plan:
            if presence and not message.HasField(name):
                continue
            value = getattr(message, name)
            if repeated:
                if value:
                    out[name] = [_convert(v, mode, sub) for v in value]
            else:
                out[name] = value if mode == _SCALAR else _convert(value, mode, sub)
        return out

    _READERS[descriptor] = read
    return read


def _convert(value: Any, mode: int, sub: Descriptor | None) -> Any:
    if mode == _STAMP:
        return {"sec": value.seconds, "nsec": value.nanos}
    if mode == _BYTES:
        return list(value)
    if mode == _MESSAGE:
        assert sub is not None
        return _reader(sub)(value)
    return value


def _flat_fields(descriptor: Descriptor) -> dict[str, FieldType] | None:
    fields: dict[str, FieldType] = {}
    for field in descriptor.fields:
        if field.name == "timestamp":
            continue
        kind = _FIELD_TYPES.get(field.type)
        if kind is None or field.is_repeated:
            return None
        fields[field.name] = kind
    return fields


def decoder(schema_name: str, data: bytes) -> Callable[[bytes], dict[str, Any]]:
    """The decode function of a protobuf schema (see :meth:`Codec.decode`).

    Raises
    ------
    ValueError
        The schema data does not describe that message.
    """
    return Codec(schema_name, data).decode


def record_fields(schema_name: str, data: bytes) -> dict[str, FieldType] | None:
    """The fields of a flat record's protobuf schema (name to type), None for another
    message or schema data that cannot be read."""
    try:
        return Codec(schema_name, data).fields
    except ValueError:
        return None
