"""python-can plugin: read and write hilcan MCAP traces as python-can log files.

Registered through python-can's ``can.io.message_writer`` / ``can.io.message_reader`` entry
points for the suffix ``.mcap``, so ``can.Logger("x.mcap")``, ``can.LogReader("x.mcap")``,
``python -m can.logger -f x.mcap`` and ``python -m can.player x.mcap`` work with hilcan
traces.

Which frames the reader yields: a merged run holds every frame twice, as its sender's
``tx`` and its receiver's ``rx``. By default (``direction="auto"``) the reader yields the
``tx`` frames of every node — each frame on the bus once, in log-time order — or, for a
trace with no sent frames (a passive recording), the ``rx`` frames. ``direction`` (``tx``,
``rx``, ``any``) and ``node`` (``bridge``, ``controller``, ``recorder``, ...) choose
otherwise; with python-can's command-line tools pass them as extra arguments:
``python -m can.player run.mcap --node=bridge --direction=tx``.

The writer records frames on ``/can/frames`` (direction ``rx`` for a received message,
``tx`` for one the bus echoed back as sent, node ``"logger"`` unless ``node=`` is given),
stamped with the message time in integer nanoseconds. Error and remote frames have no place
in that schema and are counted, not written.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
from can.io.generic import MessageReader, MessageWriter

from .export import Direction, iter_frames
from .reader import TraceReader
from .writer import TraceWriter


class McapWriter(MessageWriter):
    """A python-can message writer that writes a hilcan MCAP trace.

    Parameters
    ----------
    file
        Path of the ``.mcap`` file (a file object is refused: MCAP needs to seek).
    node
        Name recorded as the frames' ``node``.
    append
        Not supported (an MCAP file is finished with a summary); must be False.
    """

    def __init__(self, file: Any, *, node: str = "logger", append: bool = False, **kwargs: Any):
        if append:
            raise ValueError("an MCAP trace cannot be appended to; write a new file")
        if not isinstance(file, str | Path):
            raise TypeError("McapWriter needs a file path, not a file object")
        self.path = Path(file)
        self.node = str(node)
        self.skipped = 0
        self._t0_ns: int | None = None
        self._trace = TraceWriter(
            self.path, profile="hilcan", library="hilcan python-can", clock="absolute"
        )
        self._trace.metadata("logger", {"writer": "can_bridge.trace.pycan.McapWriter"})

    def on_message_received(self, msg: can.Message) -> None:
        """Write one message (skip error and remote frames)."""
        if msg.is_error_frame or msg.is_remote_frame:
            self.skipped += 1
            return
        t_ns = max(0, round(msg.timestamp * 1e9))
        direction = "rx" if msg.is_rx else "tx"
        self._trace.frame(
            t_ns, msg.arbitration_id, bytes(msg.data), direction, self.node, msg.is_extended_id
        )

    def stop(self) -> None:
        """Finish the MCAP file."""
        self._trace.close()


class McapReader(MessageReader):
    """A python-can message reader that yields the frames of a hilcan MCAP trace.

    Parameters
    ----------
    file
        Path of the ``.mcap`` file.
    direction
        ``"auto"`` (default), ``"tx"``, ``"rx"`` or ``"any"`` (see the module docs).
    node
        Only frames recorded by this node.
    """

    def __init__(
        self, file: Any, *, direction: Direction = "auto", node: str | None = None, **kwargs: Any
    ) -> None:
        if not isinstance(file, str | Path):
            raise TypeError("McapReader needs a file path, not a file object")
        self.reader = TraceReader(file)
        self.direction: Direction = direction
        self.node = None if node in (None, "") else str(node)

    def __iter__(self) -> Iterator[can.Message]:
        for t_ns, frame in iter_frames(self.reader, self.direction, self.node):
            data = bytes(frame["data"])
            yield can.Message(
                timestamp=t_ns / 1e9,
                arbitration_id=int(frame["id"]),
                is_extended_id=bool(frame.get("extended", True)),
                dlc=len(data),
                data=data,
                is_fd=len(data) > 8,
                is_rx=frame.get("direction") == "rx",
                channel=frame.get("node"),
                check=True,
            )

    def stop(self) -> None:
        """Nothing to release: the trace reader holds no open file between reads."""


__all__ = ["McapReader", "McapWriter"]
