"""The compiled codec: which DBC messages have one, and finding it.

The install builds ``can_bridge.protocol._ccodec`` from every shipped DBC (see
:mod:`can_bridge.protocol.cgen` and ``plant_fmu.build.build_codec``). A message
uses it when a compiled message has the same layout key; any other message (a
user's own DBC, a DBC edited since the install) is encoded and decoded by
cantools, the reference. Both give the same bytes and values
(``tests/test_fastcodec.py``).
"""

from __future__ import annotations

import logging
import typing
from typing import TYPE_CHECKING, Any

from cantools.database.can import Message

from can_bridge.protocol.cgen import message_key

if TYPE_CHECKING:
    from collections.abc import Mapping

log = logging.getLogger(__name__)

try:
    from can_bridge.protocol import _ccodec
except ImportError as exc:  # a source checkout that was never installed
    _ccodec = None
    _IMPORT_PROBLEM = str(exc)
else:
    _IMPORT_PROBLEM = ""

#: How to build the module in a checkout.
REBUILD_HINT = (
    "pip install -e . (or python -c 'from plant_fmu.build import build_codec; build_codec()')"
)

_warned = False


class CompiledCodec(typing.Protocol):
    """The compiled codec of one message, as :func:`codec_for` returns it.

    Attributes
    ----------
    name : str
        DBC message name.
    key : str
        Layout key (:func:`~can_bridge.protocol.cgen.message_key`).
    dlc : int
        Data length, bytes.
    data_id : int
        E2E Profile 1 data ID.
    """

    name: str
    key: str
    dlc: int
    data_id: int

    def encode(self, signals: Mapping[str, Any], counter: int, /) -> bytes | None:
        """Frame bytes with E2E, or ``None`` when the reference path must answer."""
        ...

    def check(self, arbitration_id: int, data: Any, /) -> tuple[dict, int, bool] | None:
        """``(signals, counter, in_range)`` of a frame passing the stateless checks."""
        ...

    def unpack(self, data: Any, /) -> dict | None:
        """Decoded values of ``data`` without checks (``None`` for a wrong length)."""
        ...


def available() -> bool:
    """Whether the compiled module is built (imports)."""
    return _ccodec is not None


def compiled_messages() -> tuple[tuple[str, str], ...]:
    """``(message name, layout key)`` of every compiled message (empty if not built)."""
    return () if _ccodec is None else _ccodec.messages()


def codec_for(message: Message) -> CompiledCodec | None:
    """The compiled codec of a cantools message, or ``None`` if it has none.

    Warns once per process when the module is not built at all.
    """
    global _warned
    if _ccodec is None:
        if not _warned:
            _warned = True
            log.warning(
                "compiled codec not built (%s): every frame goes through cantools; "
                "build it with %s",
                _IMPORT_PROBLEM,
                REBUILD_HINT,
            )
        return None
    codec = _ccodec.lookup(message_key(message))
    if codec is None:
        log.debug("message %s has no compiled codec (not in the install's DBCs)", message.name)
    return codec


def p01_protect(frame: bytearray, data_id: int) -> bool:
    """Write the Profile 1 CRC of the whole ``frame`` into byte 0 with the compiled code.

    Returns
    -------
    bool
        ``False`` (frame untouched) when the module is not built.
    """
    if _ccodec is None:
        return False
    _ccodec.p01_protect(frame, data_id)
    return True
