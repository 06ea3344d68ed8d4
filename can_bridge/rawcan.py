"""SocketCAN frames in and out through the raw socket, without python-can's per-frame steps.

python-can still opens every SocketCAN bus: it creates the ``CAN_RAW`` socket, binds it to
the channel, sets the filters, CAN FD frames, own-message reception, error frames and
nanosecond receive time stamps. :class:`RawSocketcanBus` wraps that bus and takes over only
the hot path on the same socket, made non-blocking:

- :meth:`~RawSocketcanBus.send` packs the frame into a ``struct can_frame`` (16 bytes) or
  ``struct canfd_frame`` (72 bytes) and writes it with one ``send``: no ``select`` while the
  socket can take it. A full queue (``EAGAIN``, or ``ENOBUFS`` from the device queue) is
  waited on for the ``timeout`` given and then raised as ``can.CanOperationError``, as
  python-can's ``SocketcanBus.send`` does when its transmit buffer stays full.
- :meth:`~RawSocketcanBus.recv` hands out frames from a small local queue. When the queue is
  empty it waits for the socket with one ``select`` (a ``poll`` when ``timeout`` is 0), then
  reads every frame the socket holds (up to :data:`BATCH` at a time) with ``recvmsg_into`` a
  preallocated buffer, a ``poll`` after each saying whether another is there.

Each received :class:`can.Message` carries what python-can's ``SocketcanBus`` gives: the
identifier and its flags, CAN FD flags, ``dlc`` (``len8_dlc`` of a classic frame too),
``data`` (a bytearray), ``channel``, the kernel's receive time stamp (``SO_TIMESTAMPNS``,
seconds since the epoch) and ``is_rx`` (false for frames made on this host, the kernel's
``MSG_DONTROUTE``: on a vcan every frame, as with python-can). Own messages come back when
the bus was opened with ``receive_own_messages``, exactly as the kernel delivers them.

Layouts, from the kernel's ``include/uapi/linux/can.h``::

    struct can_frame   { canid_t can_id; __u8 len; __u8 __pad; __u8 __res0; __u8 len8_dlc;
                         __u8 data[8]; };                                   /* 16 bytes */
    struct canfd_frame { canid_t can_id; __u8 len; __u8 flags; __u8 __res0; __u8 __res1;
                         __u8 data[64]; };                                  /* 72 bytes */

``canid_t`` is a host-order ``__u32`` whose top bits are ``CAN_EFF_FLAG`` (29-bit identifier),
``CAN_RTR_FLAG`` (remote frame) and ``CAN_ERR_FLAG`` (error frame); an FD frame's ``flags``
hold ``CANFD_BRS``, ``CANFD_ESI`` and ``CANFD_FDF``. The socket tells a classic frame from an
FD one by its size (``CAN_MTU`` 16, ``CANFD_MTU`` 72).

Opt out with ``HILCAN_RAW_SOCKETCAN=0`` (``can_bridge.bus.open_bus`` then returns python-can's
bus unchanged).
"""

from __future__ import annotations

import collections
import errno
import select
import socket
import struct
import time
from typing import Any

import can

#: ``canid_t`` flag bits and identifier masks (linux/can.h).
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_SFF_MASK = 0x000007FF
CAN_EFF_MASK = 0x1FFFFFFF
#: ``canfd_frame.flags`` bits (linux/can.h).
CANFD_BRS = 0x01
CANFD_ESI = 0x02
CANFD_FDF = 0x04
#: Frame sizes on the socket (linux/can.h ``CAN_MTU``, ``CANFD_MTU``).
CAN_MTU = 16
CANFD_MTU = 72
CAN_MAX_DLEN = 8
CANFD_MAX_DLEN = 64
#: ``SO_TIMESTAMPNS`` (asm-generic/socket.h), which python-can switches on.
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)

#: ``struct can_frame``: can_id, len, __pad, __res0, len8_dlc, data[8] (native order).
CLASSIC_FRAME = struct.Struct("=IBBBB8s")
#: ``struct canfd_frame``: can_id, len, flags, __res0, __res1, data[64].
FD_FRAME = struct.Struct("=IBBBB64s")
#: The 8-byte header the two share.
FRAME_HEADER = struct.Struct("=IBBBB")
#: ``struct timespec`` of the receive time stamp (``tv_sec``, ``tv_nsec``: two C longs).
TIMESPEC = struct.Struct("@ll")
_ANCILLARY_BYTES = socket.CMSG_SPACE(TIMESPEC.size)

#: Most frames read from the socket at once into the local queue (the rest wait in the
#: socket's own buffer, which ``open_bus`` sizes).
BATCH = 64
#: Pause between tries while the device queue is full (``ENOBUFS``, which select does not
#: report), s.
_NOBUFS_PAUSE_S = 0.0002

#: Payload lengths a CAN FD frame can have (``len`` is rounded up to one of these).
_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
#: ``len`` on the socket for each payload length 0..64.
_WIRE_LENGTH = tuple(next(n for n in _FD_LENGTHS if n >= k) for k in range(CANFD_MAX_DLEN + 1))

_new_message = can.Message.__new__


def pack_frame(msg: can.Message) -> bytes:
    """``msg`` as the kernel's ``struct can_frame`` (16 bytes) or, for a CAN FD message,
    ``struct canfd_frame`` (72 bytes), its payload zero-padded.

    ``len`` is the payload length (an FD length rounds up to the next FD DLC length; a
    remote frame's is its ``dlc``); a classic frame with 8 bytes and ``dlc`` 9..15 carries
    the ``dlc`` in ``len8_dlc``.
    """
    can_id = msg.arbitration_id
    if msg.is_extended_id:
        can_id |= CAN_EFF_FLAG
    if msg.is_remote_frame:
        can_id |= CAN_RTR_FLAG
    if msg.is_error_frame:
        can_id |= CAN_ERR_FLAG
    data = msg.data
    length = msg.dlc if msg.is_remote_frame else _WIRE_LENGTH[len(data)]
    if msg.is_fd:
        flags = CANFD_FDF
        if msg.bitrate_switch:
            flags |= CANFD_BRS
        if msg.error_state_indicator:
            flags |= CANFD_ESI
        return FD_FRAME.pack(can_id, length, flags, 0, 0, bytes(data))
    len8_dlc = msg.dlc if length == CAN_MAX_DLEN and CAN_MAX_DLEN < msg.dlc <= 15 else 0
    return CLASSIC_FRAME.pack(can_id, length, 0, 0, len8_dlc, bytes(data))


def unpack_frame(
    frame: bytes | bytearray | memoryview,
    size: int,
    timestamp: float = 0.0,
    is_rx: bool = True,
    channel: Any = None,
) -> can.Message:
    """The :class:`can.Message` of the first ``size`` bytes of ``frame`` (16: classic,
    72: CAN FD), with python-can's ``SocketcanBus`` conventions for every field."""
    can_id, length, flags, _, len8_dlc = FRAME_HEADER.unpack_from(frame)
    is_fd = size == CANFD_MTU
    length = _WIRE_LENGTH[length] if length <= CANFD_MAX_DLEN else CANFD_MAX_DLEN
    dlc = length
    if not is_fd:
        flags = 0
        if length == CAN_MAX_DLEN and CAN_MAX_DLEN < len8_dlc <= 15:
            dlc = len8_dlc
    extended = can_id & CAN_EFF_FLAG != 0
    remote = can_id & CAN_RTR_FLAG != 0
    if remote:
        data = bytearray()  # can.Message keeps no payload for a remote frame
    else:
        data = frame[8 : 8 + length if 8 + length < size else size]
        if type(data) is not bytearray:
            data = bytearray(data)
    msg = _new_message(can.Message)
    # Every slot of can.Message, set directly (its __init__ checks and converts: the cost
    # this module avoids). tests/test_rawcan.py holds this list against can.Message.__slots__.
    msg.timestamp = timestamp
    msg.arbitration_id = can_id & (CAN_EFF_MASK if extended else CAN_SFF_MASK)
    msg.is_extended_id = extended
    msg.is_remote_frame = remote
    msg.is_error_frame = can_id & CAN_ERR_FLAG != 0
    msg.channel = channel
    msg.dlc = dlc
    msg.data = data
    msg.is_fd = is_fd
    msg.is_rx = is_rx
    msg.bitrate_switch = flags & CANFD_BRS != 0
    msg.error_state_indicator = flags & CANFD_ESI != 0
    return msg


class RawSocketcanBus(can.BusABC):
    """python-can's ``SocketcanBus``, its frames sent and received on its socket directly.

    Parameters
    ----------
    bus : can.BusABC
        The bus python-can opened (``can.Bus(interface="socketcan", ...)``); it keeps its
        socket (``bus.socket``, made non-blocking here), filters, periodic tasks and state,
        and is shut down with this one.
    """

    def __init__(self, bus: can.BusABC) -> None:
        self.inner = bus
        self.socket: socket.socket = bus.socket  # type: ignore[attr-defined]
        self.socket.setblocking(False)
        self._fd = self.socket.fileno()
        poller = select.poll()
        poller.register(self._fd, select.POLLIN)
        self._poll = poller.poll
        self._queue: collections.deque[can.Message] = collections.deque()
        self._buffer = bytearray(CANFD_MTU)
        self._buffers = [memoryview(self._buffer)]
        #: Bound to one interface: that is every frame's channel (python-can's rule); bound
        #: to all (``""``), each frame's own interface from its address.
        self._any_channel = getattr(bus, "channel", None) == ""
        self.channel = getattr(bus, "channel", None)
        self.channel_info = f"raw {getattr(bus, 'channel_info', 'socketcan')}"
        self._can_protocol = getattr(bus, "protocol", can.CanProtocol.CAN_20)
        super().__init__(channel=self.channel, can_filters=getattr(bus, "filters", None))

    # ---- the hot path

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Write ``msg``: one ``send`` of its frame; while the socket's or the device's
        queue is full, retry for up to ``timeout`` seconds, then raise
        ``can.CanOperationError`` (no ``timeout``: at once)."""
        self._send_packed(pack_frame(msg), msg.channel, timeout)

    def send_frame(self, arbitration_id: int, data: bytes) -> None:
        """:meth:`send` of a node's frame (a 29-bit data frame; CAN FD with bit-rate switch
        above 8 bytes, as :func:`~can_bridge.protocol.frames.to_can_message` makes it),
        packed from the identifier and payload: no ``can.Message`` on the way out."""
        n = len(data)
        if not 0 <= arbitration_id <= CAN_EFF_MASK or n > CANFD_MAX_DLEN:
            raise ValueError(f"not a frame: {arbitration_id:#x}#{bytes(data).hex()}")
        can_id = arbitration_id | CAN_EFF_FLAG
        if n > CAN_MAX_DLEN:  # len: the next FD length, the payload zero-padded
            frame = FD_FRAME.pack(can_id, _WIRE_LENGTH[n], CANFD_FDF | CANFD_BRS, 0, 0, data)
        else:
            frame = CLASSIC_FRAME.pack(can_id, n, 0, 0, 0, data)
        self._send_packed(frame, None, None)

    def _send_packed(self, frame: bytes, channel: object, timeout: float | None) -> None:
        try:
            sent = self._write(frame, channel)
        except OSError as error:
            sent = self._send_when_room(frame, channel, timeout, error)
        if sent != len(frame):
            raise can.CanOperationError(f"Failed to transmit: sent {sent} of {len(frame)} bytes")

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next received frame; ``None`` when none came within ``timeout`` s
        (``None``: wait for one)."""
        queue = self._queue
        if queue or self._fill(timeout):
            return queue.popleft()
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True

    def _write(self, frame: bytes, channel: object) -> int:
        if self._any_channel and channel:
            return self.socket.sendto(frame, (str(channel),))
        return self.socket.send(frame)

    def _send_when_room(
        self, frame: bytes, channel: object, timeout: float | None, error: OSError
    ) -> int:
        deadline = time.monotonic() + (timeout or 0.0)
        while True:
            if error.errno not in (errno.EAGAIN, errno.ENOBUFS):
                raise can.CanOperationError(
                    f"Failed to transmit: {error.strerror}", error.errno
                ) from error
            left = deadline - time.monotonic()
            if left <= 0:
                raise can.CanOperationError(
                    f"Transmit buffer full ({error.strerror})", error.errno
                ) from error
            if error.errno == errno.EAGAIN:
                select.select([], [self._fd], [], left)
            else:  # the device queue: select says writable all along
                time.sleep(min(_NOBUFS_PAUSE_S, left))
            try:
                return self._write(frame, channel)
            except OSError as again:
                error = again

    def _fill(self, timeout: float | None) -> bool:
        """Wait up to ``timeout`` for the socket to hold a frame, then read what it holds
        into the queue; whether the queue has a frame."""
        deadline = None if timeout is None else time.monotonic() + timeout
        left = timeout
        while True:
            try:  # poll for "now" (cheaper); select for a wait (µs, poll rounds up to ms)
                if left is not None and left <= 0:
                    ready = self._poll(0)
                else:
                    ready = select.select([self._fd], [], [], left)[0]
            except OSError as error:
                raise can.CanOperationError(
                    f"Failed to receive: {error.strerror}", error.errno
                ) from error
            if ready:
                self._drain()
                if self._queue:
                    return True
            if deadline is None:
                continue
            left = deadline - time.monotonic()
            if left <= 0:
                return False

    def _drain(self) -> None:
        """Move the frames the socket holds, up to :data:`BATCH`, to the queue, without
        waiting. After each frame a ``poll`` says whether another is there: cheaper than
        the ``EAGAIN`` exception for the one to three frames a cycle brings."""
        recvmsg_into, buffers, buffer = self.socket.recvmsg_into, self._buffers, self._buffer
        append, channel, poll = self._queue.append, self.channel, self._poll
        software_filter = self._filters is not None and not getattr(
            self.inner, "_is_filtered", False
        )
        for _ in range(BATCH):
            try:
                size, ancillary, flags, address = recvmsg_into(buffers, _ANCILLARY_BYTES)
            except BlockingIOError:
                return
            except OSError as error:
                raise can.CanOperationError(
                    f"Error receiving: {error.strerror}", error.errno
                ) from error
            if size in (CAN_MTU, CANFD_MTU):  # a CAN_RAW socket gives nothing else
                stamp = 0.0
                for level, kind, data in ancillary:
                    if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                        seconds, nanoseconds = TIMESPEC.unpack_from(data)
                        stamp = seconds + nanoseconds * 1e-9
                if self._any_channel:
                    channel = address[0] if isinstance(address, tuple) else address
                msg = unpack_frame(buffer, size, stamp, not flags & socket.MSG_DONTROUTE, channel)
                if not software_filter or self._matches_filters(msg):
                    append(msg)
            if not poll(0):
                return

    # ---- everything else is the wrapped bus's

    def set_filters(self, filters: can.typechecking.CanFilters | None = None) -> None:
        """Filters are the wrapped bus's (in the kernel where it could set them)."""
        self._filters = filters or None
        if getattr(self, "inner", None) is not None and filters != self.inner.filters:
            self.inner.set_filters(filters)

    def send_periodic(self, *args: Any, **kwargs: Any) -> can.broadcastmanager.CyclicSendTaskABC:
        """The wrapped bus's periodic sending (the kernel's broadcast manager)."""
        return self.inner.send_periodic(*args, **kwargs)

    def flush_tx_buffer(self) -> None:
        self.inner.flush_tx_buffer()

    @property
    def state(self) -> can.BusState:
        return self.inner.state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self.inner.state = new_state

    def fileno(self) -> int:
        return self._fd

    def shutdown(self) -> None:
        """Shut down the wrapped bus (it closes the socket); frames still queued are dropped."""
        if self._is_shutdown:
            return
        super().shutdown()
        self._queue.clear()
        self.inner.shutdown()
