"""Realtime with the bus's own timing: frames released at the times the wire model gives.

A virtual CAN interface (vcan, python-can's ``virtual``, udp_multicast) delivers a frame the
instant it is written, whatever the bitrate. :class:`PacedBus` wraps the bridge's bus and
plays the same wire model as lockstep (:class:`~can_bridge.wire.Wire`) on the wall clock:

- a frame the bridge sends is ready when :meth:`PacedBus.send` is called and is written to
  the wrapped bus when the model says it has been carried (its end: SOF, arbitration, its
  stuffed bits and the intermission);
- a frame the bridge receives is ready when it was read from the wrapped bus (its sender
  wrote it then: another node on a virtual bus has no timing of its own) and is handed to
  the bridge when the model has carried it.

Both directions share one model, so the sensor frames and the command compete for the bus
and wait for each other as they would at the declared bitrate. The arbitration is decided
when the bus goes idle, among the frames ready by then, on a scheduler thread; a reader
thread keeps reading the wrapped bus. The other node itself is not paced: what it sends is
modelled when the bridge reads it (so on vcan a realtime run sees the declared bitrate's
timing between the bridge and everyone else, not among the other nodes).

Timing is as good as the host's sleeps (DESIGN: p99 135 µs at 1 kHz here, max 6.4 ms): a
frame is never released before its modelled end, and late by the host's scheduling latency.
"""

from __future__ import annotations

import collections
import queue
import threading
import time
from collections.abc import Callable

import can

from can_bridge.protocol.frames import from_can_message
from can_bridge.wire import Wire, WireFrame

#: Longest sleep of the scheduler between checks (new frames also wake it), s.
_POLL_S = 0.005
#: Sent frames remembered to recognise their echo (udp_multicast loops frames back).
_KEEP_OWN = 256


class PacedBus(can.BusABC):
    """A bus whose frames take their bit times at the declared bitrate, on the wall clock.

    Parameters
    ----------
    bus : can.BusABC
        The bus to wrap (vcan0, virtual, udp_multicast ...).
    wire : Wire
        The wire model (its times are ns since the wrapper was made; its ``on_done`` is
        the wrapper's own).
    on_done : callable, optional
        Called with each frame the model carried (on the scheduler thread).
    close_inner : bool
        Whether :meth:`shutdown` also shuts the wrapped bus down.
    """

    def __init__(
        self,
        bus: can.BusABC,
        wire: Wire,
        *,
        on_done: Callable[[WireFrame], None] | None = None,
        close_inner: bool = False,
    ) -> None:
        self.inner = bus
        self.wire = wire
        self.close_inner = close_inner
        self.on_done = on_done
        self.t0_ns = time.monotonic_ns()
        self._lock = threading.Condition()
        self._messages: dict[int, tuple[can.Message, bool]] = {}  # id(frame) -> (msg, is tx)
        self._carried: collections.deque[WireFrame] = collections.deque()
        wire.on_done = self._carried.append  # frames carried, until their release
        self._rx: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self._own: collections.Counter[tuple[int, bytes]] = collections.Counter()
        self._own_order: collections.deque[tuple[int, bytes]] = collections.deque()
        self._running = True
        #: Lateness of each release after its modelled end, ns (the host's scheduling).
        self.release_late_ns: list[int] = []
        self.channel_info = f"paced({getattr(bus, 'channel_info', '?')})"
        super().__init__(channel=getattr(bus, "channel", None))
        self._reader = threading.Thread(target=self._read, name="paced-rx", daemon=True)
        self._scheduler = threading.Thread(target=self._schedule, name="paced-bus", daemon=True)
        self._reader.start()
        self._scheduler.start()

    def _now_ns(self) -> int:
        return time.monotonic_ns() - self.t0_ns

    # ---- the bus interface

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Queue the frame on the model; it is written when the model has carried it."""
        key = (msg.arbitration_id, bytes(msg.data))
        with self._lock:
            self._own[key] += 1
            self._own_order.append(key)
            if len(self._own_order) > _KEEP_OWN:
                old = self._own_order.popleft()
                self._own[old] -= 1
                if self._own[old] <= 0:
                    del self._own[old]
            frame = self.wire.queue(
                self._now_ns(), msg.arbitration_id, key[1], node="bridge", fd=msg.is_fd
            )
            self._messages[id(frame)] = (msg, True)
            self._lock.notify()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next received frame, once the model has carried it (``None`` after ``timeout``)."""
        try:
            return self._rx.get(timeout=timeout) if timeout != 0 else self._rx.get_nowait()
        except queue.Empty:
            return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True

    def shutdown(self) -> None:
        """Stop the threads (frames still in the model are dropped) and shut down."""
        with self._lock:
            self._running = False
            self._lock.notify()
        self._scheduler.join(1.0)
        self._reader.join(1.0)
        if self.close_inner:
            self.inner.shutdown()
        super().shutdown()

    # ---- the threads

    def _read(self) -> None:
        while self._running:
            msg = self.inner.recv(timeout=_POLL_S)
            if msg is None:
                continue
            if from_can_message(msg) is None:
                self._rx.put(msg)  # nothing the model knows how to time: at once
                continue
            key = (msg.arbitration_id, bytes(msg.data))
            with self._lock:
                if self._own.get(key, 0) > 0:  # our own frame, echoed back
                    self._own[key] -= 1
                    continue
                frame = self.wire.queue(
                    self._now_ns(), msg.arbitration_id, key[1], node="other", fd=msg.is_fd
                )
                self._messages[id(frame)] = (msg, False)
                self._lock.notify()

    def _schedule(self) -> None:
        while True:
            with self._lock:
                if not self._running:
                    return
                now = self._now_ns()
                # the idle bus takes the winner among the frames ready by then
                while self.wire.pending and self.wire.next_start_ns() <= now:
                    self.wire.carry_next()  # its on_done appends it to self._carried
                due = [f for f in self._carried if f.end_ns <= now]
                for frame in due:
                    self._carried.remove(frame)
                wake = min(
                    [f.end_ns for f in self._carried]
                    + ([self.wire.next_start_ns()] if self.wire.pending else [])
                    + [now + round(_POLL_S * 1e9)]
                )
            for frame in due:
                self._release(frame, now)
            with self._lock:
                remaining = (wake - self._now_ns()) / 1e9
                if remaining > 0 and self._running:
                    self._lock.wait(remaining)

    def _release(self, frame: WireFrame, now_ns: int) -> None:
        msg, is_tx = self._messages.pop(id(frame))
        self.release_late_ns.append(now_ns - frame.end_ns)
        if is_tx:
            self.inner.send(msg)
        else:
            self._rx.put(msg)
        if self.on_done is not None:
            self.on_done(frame)
