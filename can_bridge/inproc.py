"""An in-process bus for lockstep in one thread: the bridge's wait for a command runs the
controller's reading of the frames it was sent.

In lockstep the bridge sends a cycle's sensor set and then waits for the command that
answers it; the controller, on the other side, waits for the set and answers it. With
both nodes in one process, python-can's ``virtual`` bus puts each on its own thread: every
cycle then pays two thread wake-ups, the hand-over of the GIL, and a deep copy of every
message sent. :func:`lockstep_pair` gives the two ends of a bus that does neither: a frame
sent on one end is queued (as it is, not copied) for the other, and the end that has a
*server* (the bridge's) runs it when it is asked for a frame it has not got: the server,
the controller node's :meth:`~controller.node.ControllerNode.serve`, reads what was
queued for it and answers on the same thread.

The frames are the same frames: the nodes encode, send, receive, check and record them
exactly as over any bus, through the same fault wrappers; only who runs when changes,
and lockstep's result does not depend on that (a test compares the traces). python-can
has no such bus (its ``virtual`` interface is thread-based by design), so it is written
here, as a :class:`can.BusABC`.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

import can

from can_bridge.protocol.frames import Frame

__all__ = ["InProcessBus", "lockstep_pair"]


class InProcessBus(can.BusABC):
    """One end of an in-process bus (made by :func:`lockstep_pair`).

    Frames sent here are queued for the other end, not for this one (no own echo), and
    are not copied: a message given to :meth:`send` is never changed once sent, and the
    nodes' own frames come through :meth:`send_frame` as light
    :class:`~can_bridge.protocol.frames.Frame` objects. A receive with nothing queued first
    runs this end's server (once), then, still with nothing, waits out its timeout (nobody
    else can send; with no timeout, ``None``, it returns ``None`` at once rather than block
    for ever).
    """

    def __init__(self, channel: str = "inproc", **kwargs: object) -> None:
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"in-process lockstep bus {channel}"
        self.queue: deque[can.Message | Frame] = deque()
        self.peer: InProcessBus | None = None
        #: Run when a receive finds nothing queued: the other node's turn (None: no server).
        self.server: Callable[[], None] | None = None
        self._open = True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            raise can.CanOperationError("the in-process bus is shut down")
        if self.peer is not None and self.peer._open:
            msg.timestamp = time.time()
            self.peer.queue.append(msg)

    def send_frame(self, arbitration_id: int, data: bytes) -> None:
        """:meth:`send` of a node's frame, as a :class:`~can_bridge.protocol.frames.Frame`
        (the node's encoder made it: no :class:`can.Message` to build and check)."""
        if not self._open:
            raise can.CanOperationError("the in-process bus is shut down")
        peer = self.peer
        if peer is not None and peer._open:
            peer.queue.append(Frame(arbitration_id, data, time.time()))

    def recv(self, timeout: float | None = None) -> can.Message | Frame | None:  # type: ignore[override]
        # python-can's BusABC.recv loops over _recv_internal with filters and clock reads;
        # this bus has no filters, and a frame is either queued now or after the server ran
        if self.queue:
            return self.queue.popleft()
        if self.server is not None:
            self.server()
            if self.queue:
                return self.queue.popleft()
        if timeout:
            time.sleep(timeout)  # nobody can send meanwhile: the timeout passes
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), False

    def shutdown(self) -> None:
        self._open = False
        self.queue.clear()
        self.server = None
        super().shutdown()


def lockstep_pair(channel: str = "inproc") -> tuple[InProcessBus, InProcessBus]:
    """The two ends of an in-process bus: ``(bridge_end, controller_end)``; set
    ``bridge_end.server`` to the controller's turn."""
    a, b = InProcessBus(channel), InProcessBus(channel)
    a.peer, b.peer = b, a
    return a, b
