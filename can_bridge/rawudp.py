"""python-can's ``udp_multicast`` bus, its frames sent and received on its socket directly.

python-can still opens the bus: it creates the UDP socket, sets its hop limit, reuse flags
and receive time stamps, binds it and joins the multicast group. :class:`RawUdpMulticastBus`
wraps that bus and takes over only the hot path on the same socket, made non-blocking, with
python-can's wire format unchanged (one datagram per frame: a msgpack map of the
:class:`can.Message` fields, as ``can.interfaces.udp_multicast.utils.pack_message`` writes
it), so a plain python-can peer on the same group reads and writes the same frames:

- :meth:`~RawUdpMulticastBus.send` packs the map and writes it with one ``sendto``; a node's
  own frame (:meth:`~RawUdpMulticastBus.send_frame`) is packed from its identifier and data,
  with no :class:`can.Message` built.
- :meth:`~RawUdpMulticastBus.recv` reads a datagram without waiting; when there is none it
  polls the socket for up to ``spin_s`` (0 unless set: the realtime bridge polls for its
  command, which then is read without a wake-up from idle, 50–150 µs on a virtual machine),
  then waits for the rest of ``timeout`` in one ``select``. A 29-bit data
  frame comes back as a light :class:`~can_bridge.protocol.frames.Frame`; anything else
  (standard identifiers, remote and error frames, malformed fields) as python-can's own
  ``unpack_message`` makes it, with its checks and its error. CAN FD frames on a bus opened
  without FD are skipped, as python-can skips them.

Receive time stamps are ``time.time()`` when read (python-can takes the kernel's): no node
uses them. Opt out with ``HILCAN_RAW_UDP=0`` (``can_bridge.bus.open_bus`` then returns
python-can's bus unchanged).
"""

from __future__ import annotations

import select
import time
from typing import Any

import can
import msgpack
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

from can_bridge.protocol.frames import Frame
from can_bridge.protocol.j1939 import MAX_EXTENDED_ID

#: Longest a receive polls the socket before it sleeps in ``select``, s, by default (the
#: realtime bridge sets its bus's ``spin_s`` for its wait for the command).
SPIN_S = 0.0
#: Largest datagram read (python-can's ``max_buffer``: a CAN FD frame's map fits).
MAX_DATAGRAM = 4096
#: The lengths a CAN FD frame's data can have.
_FD = frozenset((*range(9), 12, 16, 20, 24, 32, 48, 64))
#: The fields of python-can's datagram (``pack_message``'s map).
_FIELDS = frozenset(
    (
        "timestamp",
        "arbitration_id",
        "is_extended_id",
        "is_remote_frame",
        "is_error_frame",
        "channel",
        "dlc",
        "data",
        "is_fd",
        "bitrate_switch",
        "error_state_indicator",
    )
)
#: What a read without waiting gives when the socket holds no datagram.
_EMPTY = object()


def pack_frame(arbitration_id: int, data: bytes) -> bytes:
    """The datagram of a node's 29-bit data frame: the bytes python-can's ``pack_message``
    writes for :func:`~can_bridge.protocol.frames.to_can_message`'s message, without
    building that message."""
    fd = len(data) > 8
    return msgpack.packb(  # type: ignore[no-any-return]
        {
            "timestamp": 0.0,
            "arbitration_id": arbitration_id,
            "is_extended_id": True,
            "is_remote_frame": False,
            "is_error_frame": False,
            "channel": None,
            "dlc": len(data),
            "data": data,
            "is_fd": fd,
            "bitrate_switch": fd,
            "error_state_indicator": False,
        },
        use_bin_type=True,
    )


def read_datagram(packet: bytes, fd: bool) -> Frame | can.Message | None:
    """The frame in a datagram: a :class:`~can_bridge.protocol.frames.Frame` for a 29-bit
    data frame, else the :class:`can.Message` python-can's ``unpack_message`` makes (with
    its checks; what it cannot unpack raises ``can.CanOperationError``, as python-can's bus
    does); ``None`` for a CAN FD frame when ``fd`` is false (python-can skips those)."""
    try:
        fields = msgpack.unpackb(packet, raw=False)
        arbitration_id = fields["arbitration_id"]
        data = fields["data"]
        is_fd = fields.get("is_fd", False)
        n = len(data)
        plain = (
            fields.keys() <= _FIELDS
            and fields.get("is_extended_id", True) is True
            and fields.get("is_remote_frame", False) is False
            and fields.get("is_error_frame", False) is False
            and type(arbitration_id) is int
            and 0 <= arbitration_id <= MAX_EXTENDED_ID
            and type(data) is bytes
            and fields.get("dlc", n) == n
            and (n > 8 and n in _FD if is_fd is True else n <= 8 and is_fd is False)
            and fields.get("bitrate_switch", False) is is_fd
            and fields.get("error_state_indicator", False) is False
            and fields.get("channel") is None
        )
    except Exception:  # python-can's unpacking below says what is wrong
        plain = False
    if plain:
        return None if is_fd and not fd else Frame(arbitration_id, data, time.time())
    try:
        message = unpack_message(packet, replace={"timestamp": time.time()}, check=True)
    except Exception as exception:
        raise can.CanOperationError("could not unpack received message") from exception
    return None if message.is_fd and not fd else message


class RawUdpMulticastBus(can.BusABC):
    """python-can's ``UdpMulticastBus`` with the hot path on its socket.

    Parameters
    ----------
    bus : can.BusABC
        The bus python-can opened (``can.Bus(interface="udp_multicast", ...)``); it keeps
        its socket and is shut down with this one.
    spin_s : float
        Longest a receive polls before it sleeps (0: never polls); may be changed.
    """

    def __init__(self, bus: can.BusABC, spin_s: float = SPIN_S) -> None:
        self.inner = bus
        multicast = bus._multicast  # type: ignore[attr-defined]
        self.socket = multicast._socket
        self.socket.setblocking(False)
        self._destination = multicast._send_destination
        self._fd = bus.protocol is can.CanProtocol.CAN_FD
        self._can_protocol = bus.protocol
        self.spin_s = spin_s
        self.channel = getattr(bus, "channel", None)
        self.channel_info = f"raw {getattr(bus, 'channel_info', 'udp_multicast')}"
        super().__init__(channel=self.channel, can_filters=getattr(bus, "filters", None))

    # ---- send

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Write ``msg`` as python-can does (a CAN FD frame needs a bus opened with FD)."""
        if msg.is_fd and not self._fd:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        self._write(pack_message(msg))

    def send_frame(self, arbitration_id: int, data: bytes) -> None:
        """Write a node's 29-bit data frame (see :func:`pack_frame`)."""
        if len(data) > 8 and not self._fd:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        self._write(pack_frame(arbitration_id, data))

    def _write(self, packet: bytes) -> None:
        try:
            sent = self.socket.sendto(packet, self._destination)
        except BlockingIOError:  # the socket's buffer is full: wait for room, once
            select.select([], [self.socket], [], 1.0)
            try:
                sent = self.socket.sendto(packet, self._destination)
            except OSError as error:
                raise can.CanOperationError("failed to send via socket") from error
        except OSError as error:
            raise can.CanOperationError("failed to send via socket") from error
        if sent < len(packet):
            raise can.CanTimeoutError()

    # ---- receive

    def recv(self, timeout: float | None = None) -> Any:  # can.Message | Frame | None
        """The next received frame; ``None`` when none came within ``timeout`` s
        (``None``: wait for one)."""
        clock = time.monotonic
        now = clock()
        deadline = None if timeout is None else now + max(timeout, 0.0)
        spin_end = now + self.spin_s if deadline is None else min(now + self.spin_s, deadline)
        while True:
            msg = self._read()
            if msg is _EMPTY:
                now = clock()
                if deadline is not None and now >= deadline:
                    return None
                if now < spin_end:
                    continue
                try:
                    select.select(
                        [self.socket], [], [], None if deadline is None else deadline - now
                    )
                except OSError as error:
                    raise can.CanOperationError(
                        f"Failed to wait for IP/UDP socket: {error}"
                    ) from error
            elif msg is not None:
                return msg

    def _read(self) -> Any:
        """The frame of one datagram read without waiting: :data:`_EMPTY` when the socket
        holds none, ``None`` for one skipped (CAN FD without FD, or filtered out)."""
        try:
            packet = self.socket.recv(MAX_DATAGRAM)
        except BlockingIOError:
            return _EMPTY
        except OSError as error:
            raise can.CanOperationError(f"Error receiving: {error}") from error
        msg = read_datagram(packet, self._fd)
        if msg is not None and self._filters is not None and not self._matches_filters(msg):
            return None
        return msg

    def _recv_internal(self, timeout: float | None) -> tuple[Any, bool]:
        return self.recv(timeout), False

    # ---- everything else is the wrapped bus's

    def fileno(self) -> int:
        return self.socket.fileno()

    def shutdown(self) -> None:
        """Shut down the wrapped bus (it closes the socket); and closes its socket."""
        if self._is_shutdown:
            return
        super().shutdown()
        self.inner.shutdown()
