"""Read an MCAP trace as a tool other than hilcan would: the ``mcap`` library's reader with
``mcap-protobuf-support``'s decoder for the protobuf channels, ``json`` for the JSON ones.

Each message comes back as the dict hilcan's reader gives (a protobuf message through
:func:`can_bridge.trace._proto.as_dict`), so a test can compare the two.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap_protobuf.decoder import DecoderFactory

from can_bridge.trace._proto import as_dict


def messages(
    path: Path, topics: Iterable[str] | None = None, *, log_time_order: bool = True
) -> Iterator[tuple[Schema | None, Channel, Message, dict[str, Any]]]:
    """``(schema, channel, message, decoded)`` of every message (of ``topics``)."""
    factory = DecoderFactory()
    decoders: dict[int, Any] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        wanted = None if topics is None else list(topics)
        for schema, channel, message in reader.iter_messages(
            topics=wanted, log_time_order=log_time_order
        ):
            if channel.message_encoding == "json":
                decoded = json.loads(message.data)
            else:
                assert schema is not None, channel.topic
                if schema.id not in decoders:
                    decoders[schema.id] = factory.decoder_for(channel.message_encoding, schema)
                decode = decoders[schema.id]
                assert decode is not None, (channel.topic, channel.message_encoding)
                decoded = as_dict(decode(message.data))
            yield schema, channel, message, decoded
