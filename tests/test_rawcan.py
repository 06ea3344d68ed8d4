"""The raw SocketCAN hot path (can_bridge/rawcan.py), without a CAN kernel.

This host has no CAN (DESIGN): an ``AF_CAN`` socket cannot be bound here. The bus's
packing, batched non-blocking receive, full-queue handling, own-message flags and timeouts
run against a stand-in: a ``socketpair(AF_UNIX, SOCK_SEQPACKET)``, which keeps each 16- or
72-byte frame a record of its own and gives ``SO_TIMESTAMPNS`` receive time stamps as a CAN
socket does. python-can's own SocketCAN packing and reading
(``build_can_frame`` / ``dissect_can_frame`` / ``capture_message``) are the reference.
The real socket is exercised in the VM (tests/test_vm_socketcan.py, step raw-socket-*).
"""

from __future__ import annotations

import errno
import os
import socket
import time
from collections.abc import Iterator

import can
import pytest
from can.interfaces.socketcan import socketcan as pycan_socketcan
from hypothesis import given, settings
from hypothesis import strategies as st

from can_bridge import rawcan
from can_bridge.bus import BusConfig, open_bus, raw_socketcan_wanted
from can_bridge.rawcan import CAN_MTU, CANFD_MTU, RawSocketcanBus, pack_frame, unpack_frame

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


class FlagSocket(socket.socket):
    """A stand-in socket whose receive calls add ``msg_flags`` (the kernel's
    ``MSG_DONTROUTE``/``MSG_CONFIRM`` on a CAN socket) and can be made to fail."""

    flags = 0
    send_errors: list[int]

    def recvmsg_into(self, buffers, ancbufsize=0, flags=0):  # type: ignore[override]
        size, ancillary, msg_flags, address = super().recvmsg_into(buffers, ancbufsize, flags)
        return size, ancillary, msg_flags | self.flags, address

    def recvmsg(self, bufsize, ancbufsize=0, flags=0):  # type: ignore[override]
        data, ancillary, msg_flags, address = super().recvmsg(bufsize, ancbufsize, flags)
        return data, ancillary, msg_flags | self.flags, address

    def send(self, data, flags=0):  # type: ignore[override]
        if getattr(self, "send_errors", None):
            raise OSError(self.send_errors.pop(0), os.strerror(errno.ENOBUFS))
        return super().send(data, flags)


def stand_in() -> tuple[FlagSocket, socket.socket]:
    """(the bus's end, the far end) of a SEQPACKET pair, the bus's end time-stamping."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    near = FlagSocket(a.family, a.type, fileno=a.detach())
    near.setsockopt(socket.SOL_SOCKET, rawcan.SO_TIMESTAMPNS, 1)
    return near, b


class StubSocketcan(can.BusABC):
    """What RawSocketcanBus needs of python-can's SocketcanBus: ``socket``, ``channel``,
    filters (``_is_filtered`` when the kernel applies them), ``shutdown`` closing the socket."""

    def __init__(self, sock: socket.socket, channel: str = "vcan0", kernel_filters=False):
        self.socket = sock
        self.channel = channel
        self.channel_info = f"stub socketcan channel '{channel}'"
        self._kernel_filters = kernel_filters
        self._is_filtered = False
        self.shut = 0
        super().__init__(channel=channel)

    def _apply_filters(self, filters) -> None:
        if not self._kernel_filters:
            raise NotImplementedError
        self._is_filtered = True

    def send(self, msg, timeout=None) -> None:  # pragma: no cover - never the hot path
        raise AssertionError("the raw bus must not send through python-can")

    def _recv_internal(self, timeout):  # pragma: no cover - never the hot path
        raise AssertionError("the raw bus must not receive through python-can")

    def shutdown(self) -> None:
        self.shut += 1
        super().shutdown()
        self.socket.close()


@pytest.fixture
def pair() -> Iterator[tuple[RawSocketcanBus, socket.socket, FlagSocket]]:
    near, far = stand_in()
    bus = RawSocketcanBus(StubSocketcan(near))
    try:
        yield bus, far, near
    finally:
        bus.shutdown()
        far.close()
    assert bus.inner.shut == 1


def message(**kw) -> can.Message:
    kw.setdefault("arbitration_id", 0x18FF1021)
    kw.setdefault("is_extended_id", True)
    return can.Message(**kw)


# ---- packing against python-can's own ------------------------------------------------------


@st.composite
def messages(draw) -> can.Message:
    fd = draw(st.booleans())
    extended = draw(st.booleans())
    remote = not fd and draw(st.booleans())
    arb_id = draw(st.integers(0, 0x1FFFFFFF if extended else 0x7FF))
    if remote:
        dlc = draw(st.integers(0, 8))
        return can.Message(
            arbitration_id=arb_id, is_extended_id=extended, is_remote_frame=True, dlc=dlc
        )
    length = draw(st.sampled_from(FD_LENGTHS if fd else FD_LENGTHS[:9]))
    data = draw(st.binary(min_size=length, max_size=length))
    if not fd and length == 8 and draw(st.booleans()):  # classic len8_dlc 9..15
        msg = can.Message(arbitration_id=arb_id, is_extended_id=extended, data=data)
        msg.dlc = draw(st.integers(9, 15))
        return msg
    return can.Message(
        arbitration_id=arb_id,
        is_extended_id=extended,
        is_error_frame=draw(st.booleans()),
        is_fd=fd,
        bitrate_switch=fd and draw(st.booleans()),
        error_state_indicator=fd and draw(st.booleans()),
        data=data,
    )


def fields(msg: can.Message) -> dict[str, object]:
    names = [s for s in can.Message.__slots__ if s != "__weakref__"]
    return {n: getattr(msg, n) for n in names}


@settings(max_examples=400, deadline=None)
@given(msg=messages())
def test_packed_frames_read_back_as_python_can_reads_its_own(msg: can.Message) -> None:
    ours = pack_frame(msg)
    theirs = pycan_socketcan.build_can_frame(msg)
    assert len(ours) == len(theirs) == (CANFD_MTU if msg.is_fd else CAN_MTU)
    # Same identifier word, length and payload; only the reserved bytes may differ
    # (python-can writes dlc into __res1 / the flags into __pad of a classic frame).
    assert pycan_socketcan.dissect_can_frame(ours) == pycan_socketcan.dissect_can_frame(theirs)
    assert ours[:5] == theirs[:5]
    assert ours[8:] == theirs[8:]
    # And our reading of either frame is python-can's reading of it.
    for frame in (ours, theirs):
        can_id, dlc, flags, data = pycan_socketcan.dissect_can_frame(frame)
        got = unpack_frame(frame, len(frame), 12.5, False, "vcan0")
        extended = bool(can_id & rawcan.CAN_EFF_FLAG)
        assert got.arbitration_id == can_id & (0x1FFFFFFF if extended else 0x7FF)
        assert got.is_extended_id == msg.is_extended_id
        assert got.is_remote_frame == msg.is_remote_frame
        assert got.is_error_frame == msg.is_error_frame
        assert got.is_fd == msg.is_fd
        assert got.bitrate_switch == bool(flags & rawcan.CANFD_BRS) == msg.bitrate_switch
        assert got.error_state_indicator == msg.error_state_indicator
        assert got.dlc == dlc
        # can.Message keeps no payload for a remote frame
        assert got.data == (bytearray() if msg.is_remote_frame else bytearray(data))
        assert isinstance(got.data, bytearray)
        assert (got.timestamp, got.is_rx, got.channel) == (12.5, False, "vcan0")


def test_every_slot_of_a_python_can_message_is_set() -> None:
    """unpack_frame builds can.Message without its __init__: every slot must be set, so
    a python-can that adds one fails here rather than in a node."""
    got = unpack_frame(pack_frame(message(data=b"\x01\x02")), CAN_MTU)
    assert set(fields(got)) == {s for s in can.Message.__slots__ if s != "__weakref__"}
    reference = message(data=b"\x01\x02", is_rx=True)
    assert fields(got) == fields(reference)
    assert got.equals(reference)


# ---- the bus on a stand-in socket ------------------------------------------------------


def test_send_writes_one_frame_per_message(pair) -> None:
    bus, far, _ = pair
    bus.send(message(data=b"\xaa\xbb\xcc"))
    bus.send(message(is_fd=True, bitrate_switch=True, data=bytes(range(20))))
    first, second = far.recv(128), far.recv(128)
    assert len(first) == CAN_MTU
    assert len(second) == CANFD_MTU
    assert pycan_socketcan.dissect_can_frame(first) == (0x98FF1021, 3, 0, b"\xaa\xbb\xcc")
    _can_id, dlc, flags, data = pycan_socketcan.dissect_can_frame(second)
    assert (dlc, data) == (20, bytes(range(20)))
    assert flags == rawcan.CANFD_FDF | rawcan.CANFD_BRS


@pytest.mark.parametrize("length", [*FD_LENGTHS, 9, 13, 63])
def test_send_frame_writes_what_send_writes_for_the_nodes_message(pair, length: int) -> None:
    """A node's frame (``frame_sender(bus)``: the bus's own ``send_frame``) is on the socket
    byte for byte what ``send(to_can_message(...))`` puts there: classic up to 8 bytes, CAN FD
    with bit-rate switch above."""
    from can_bridge.protocol.frames import frame_sender, to_can_message

    bus, far, _ = pair
    assert frame_sender(bus) == bus.send_frame
    data = bytes((7 * k + length) % 256 for k in range(length))
    for arb_id in (0, 0x18FF1021, 0x1FFFFFFF):
        bus.send_frame(arb_id, data)
        bus.send(to_can_message(arb_id, data))
        assert far.recv(128) == far.recv(128)


def test_send_frame_refuses_what_to_can_message_refuses(pair) -> None:
    from can_bridge.protocol.frames import to_can_message

    bus, _, _ = pair
    for arb_id, data in ((0x20000000, b""), (-1, b""), (1, bytes(65))):
        with pytest.raises(ValueError, match=r"(?i)arbitration|length|dlc|data|id"):
            to_can_message(arb_id, data)
        with pytest.raises(ValueError, match="not a frame"):
            bus.send_frame(arb_id, data)


def test_received_frames_carry_python_can_fields_and_the_kernel_time_stamp(pair) -> None:
    bus, far, _near = pair
    before = time.time()
    far.send(pack_frame(message(data=b"\x01\x02\x03\x04")))
    got = bus.recv(1.0)
    assert got is not None
    assert (got.arbitration_id, got.is_extended_id, bytes(got.data)) == (
        0x18FF1021,
        True,
        b"\x01\x02\x03\x04",
    )
    assert got.channel == "vcan0"
    assert got.is_rx
    assert not got.is_fd
    assert before - 0.001 <= got.timestamp <= time.time() + 0.001


def test_receive_is_python_cans_reading_of_the_same_stream(pair) -> None:
    """The same frames, flags and time stamps read by python-can's capture_message on one
    stand-in and by the raw bus on another: equal in every field."""
    bus, far, near = pair
    ref_near, ref_far = stand_in()
    try:
        sent = [
            message(data=b"\x10"),
            message(arbitration_id=0x123, is_extended_id=False, data=bytes(8)),
            message(is_fd=True, error_state_indicator=True, data=bytes(range(48))),
            message(is_remote_frame=True, dlc=4),
        ]
        for flags in (0, socket.MSG_DONTROUTE, socket.MSG_DONTROUTE | socket.MSG_CONFIRM):
            near.flags = ref_near.flags = flags
            for msg in sent:
                far.send(pack_frame(msg))
                ref_far.send(pack_frame(msg))
                ours = bus.recv(1.0)
                theirs = pycan_socketcan.capture_message(ref_near)
                assert ours is not None
                assert theirs is not None
                theirs.channel = "vcan0"  # SocketcanBus sets its channel on each frame
                ours.timestamp = theirs.timestamp = 0.0  # each stand-in stamps its own
                assert fields(ours) == fields(theirs)
                assert ours.is_rx == (not flags & socket.MSG_DONTROUTE)
    finally:
        ref_near.close()
        ref_far.close()


def test_own_messages_come_back_as_python_can_marks_them(pair) -> None:
    """With receive_own_messages the kernel hands a socket its own frames back with
    MSG_CONFIRM and MSG_DONTROUTE: is_rx is false, as with python-can; nothing is dropped."""
    bus, far, near = pair
    near.flags = socket.MSG_CONFIRM | socket.MSG_DONTROUTE
    sent = message(data=b"\x05")
    bus.send(sent)
    far.send(far.recv(128))  # the kernel's echo of it
    echo = bus.recv(1.0)
    assert echo is not None
    assert not echo.is_rx
    sent.channel, sent.is_rx = "vcan0", False
    assert echo.equals(sent, timestamp_delta=None)


def test_receive_drains_what_is_there_in_one_batch(pair, monkeypatch) -> None:
    bus, far, _near = pair
    for k in range(rawcan.BATCH + 10):
        far.send(pack_frame(message(data=k.to_bytes(2, "big"))))
    waits = []
    real_select = rawcan.select.select
    monkeypatch.setattr(rawcan.select, "select", lambda *a: waits.append(a) or real_select(*a))
    first = bus.recv(1.0)
    assert first is not None
    assert bytes(first.data) == b"\x00\x00"
    assert len(bus._queue) == rawcan.BATCH - 1  # one batch read, the rest still in the socket
    got = [first] + [bus.recv(1.0) for _ in range(rawcan.BATCH + 9)]
    assert [int.from_bytes(m.data, "big") for m in got] == list(range(rawcan.BATCH + 10))
    assert len(waits) == 2  # one select per batch, none per frame
    assert bus.recv(0.0) is None


def test_recv_times_out_with_none_and_wakes_for_a_late_frame(pair) -> None:
    bus, far, _ = pair
    t0 = time.monotonic()
    assert bus.recv(0.05) is None
    assert 0.045 <= time.monotonic() - t0 < 1.0
    t0 = time.monotonic()
    assert bus.recv(0.0) is None
    assert time.monotonic() - t0 < 0.02
    import threading

    timer = threading.Timer(0.05, lambda: far.send(pack_frame(message(data=b"\x07"))))
    timer.start()
    got = bus.recv(5.0)
    timer.join()
    assert got is not None
    assert bytes(got.data) == b"\x07"


def test_a_full_queue_is_waited_on_for_the_timeout_then_raises(pair) -> None:
    bus, far, near = pair
    near.send_errors = [errno.ENOBUFS, errno.ENOBUFS]
    bus.send(message(data=b"\x01"), timeout=0.5)  # room came back within the timeout
    assert pycan_socketcan.dissect_can_frame(far.recv(128))[3] == b"\x01"
    near.send_errors = [errno.ENOBUFS]
    with pytest.raises(can.CanOperationError, match="Transmit buffer full") as info:
        bus.send(message(data=b"\x02"))  # no timeout: at once, as python-can
    assert info.value.error_code == errno.ENOBUFS
    near.send_errors = [errno.ENOBUFS] * 10_000
    t0 = time.monotonic()
    with pytest.raises(can.CanOperationError, match="Transmit buffer full"):
        bus.send(message(data=b"\x03"), timeout=0.05)
    assert 0.045 <= time.monotonic() - t0 < 1.0
    near.send_errors = [errno.ENETDOWN]
    with pytest.raises(can.CanOperationError, match="Failed to transmit") as info:
        bus.send(message(data=b"\x04"), timeout=1.0)
    assert info.value.error_code == errno.ENETDOWN


def send_until_full(bus: can.BusABC) -> tuple[int, can.CanOperationError]:
    """Send frames without a timeout until one fails: (how many went, the error)."""
    for sent in range(1_000_000):
        try:
            bus.send(message(data=sent.to_bytes(4, "big")))
        except can.CanOperationError as error:
            return sent, error
    raise AssertionError("the send buffer never filled")


def test_a_full_socket_buffer_is_waited_on_with_select() -> None:
    """EAGAIN from a socket whose send buffer is full: the send waits until the far end
    reads, then goes through; without a timeout it raises at once."""
    near, far = stand_in()
    near.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
    bus = RawSocketcanBus(StubSocketcan(near))
    try:
        sent, error = send_until_full(bus)
        assert error.error_code == errno.EAGAIN
        assert "Transmit buffer full" in str(error)
        assert sent > 0
        import threading

        reader = threading.Timer(0.05, lambda: [far.recv(128) for _ in range(sent)])
        reader.start()
        bus.send(message(data=b"last"), timeout=5.0)
        reader.join()
        assert pycan_socketcan.dissect_can_frame(far.recv(128))[3] == b"last"
    finally:
        bus.shutdown()
        far.close()


def test_filters_are_the_wrapped_bus_s_and_apply_in_software_where_the_kernel_cannot() -> None:
    for kernel in (False, True):
        near, far = stand_in()
        inner = StubSocketcan(near, kernel_filters=kernel)
        inner.set_filters([{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}])
        bus = RawSocketcanBus(inner)
        try:
            assert bus.filters == inner.filters
            for arb_id in (0x100, 0x200, 0x100):
                far.send(pack_frame(message(arbitration_id=arb_id, is_extended_id=False)))
            got = [bus.recv(0.2) for _ in range(3)]
            ids = [m.arbitration_id for m in got if m is not None]
            # the kernel would have dropped 0x200 itself; a stand-in cannot, so it arrives
            assert ids == ([0x100, 0x200, 0x100] if kernel else [0x100, 0x100])
            bus.set_filters(None)
            assert inner.filters is None
        finally:
            bus.shutdown()
            far.close()


def test_shutdown_shuts_the_wrapped_bus_once(pair) -> None:
    bus, _, near = pair
    assert bus.fileno() == near.fileno()
    assert bus.state == can.BusState.ACTIVE
    bus.shutdown()
    bus.shutdown()
    assert near.fileno() == -1


# ---- open_bus --------------------------------------------------------------------------


def test_open_bus_wraps_socketcan_unless_told_not_to(monkeypatch) -> None:
    monkeypatch.delenv("HILCAN_RAW_SOCKETCAN", raising=False)
    assert raw_socketcan_wanted()
    assert not raw_socketcan_wanted(False)
    for off in ("0", "no", "off"):
        monkeypatch.setenv("HILCAN_RAW_SOCKETCAN", off)
        assert not raw_socketcan_wanted()
        assert raw_socketcan_wanted(True)
    monkeypatch.delenv("HILCAN_RAW_SOCKETCAN")
    virtual = open_bus(BusConfig(interface="virtual", channel="rawcan-test"))
    try:  # not socketcan: python-can's own bus
        assert not isinstance(virtual, RawSocketcanBus)
    finally:
        virtual.shutdown()
    opened = []

    def fake_bus(**kwargs):
        near, far = stand_in()
        opened.append(far)
        return StubSocketcan(near, channel=str(kwargs["channel"]))

    monkeypatch.setattr(can, "Bus", fake_bus)
    raw = open_bus(BusConfig(interface="socketcan", channel="vcan0"))
    plain = open_bus(BusConfig(interface="socketcan", channel="vcan0"), raw_socketcan=False)
    try:
        assert isinstance(raw, RawSocketcanBus)
        assert isinstance(raw.inner, StubSocketcan)
        assert isinstance(plain, StubSocketcan)
    finally:
        raw.shutdown()
        plain.shutdown()
        for far in opened:
            far.close()


# ---- the bench's SocketCAN ping-pong ---------------------------------------------------


def test_the_socketcan_ping_pong_says_why_it_is_skipped_and_prints_both_ends(capsys) -> None:
    from bench import codec

    skipped = codec.socketcan_ping_pong(10, "vcan-none")
    assert "no SocketCAN interface vcan-none" in str(skipped["skipped"])
    end = {"round_trip_p50_us": 100.0, "round_trip_p99_us": 300.0, "round_trip_max_us": 900.0}
    result = {
        "python_can": {**end, "lost": 0, "buses": "SocketcanBus <-> SocketcanBus"},
        "raw": {**end, "round_trip_p50_us": 60.0, "lost": 0, "buses": "raw <-> raw"},
        "raw_over_python_can_p50": 0.6,
        "raw_over_python_can_p99": 1.0,
    }
    codec.print_report(
        {"messages": {}, "median": _median_row()},
        {"socketcan_two_processes": result, "none": skipped},
    )
    out = capsys.readouterr().out
    assert "socketcan_two_processes python_can p50    100.0" in out
    assert "socketcan_two_processes raw        p50     60.0" in out
    assert "raw / python-can                   p50 ×0.60  p99 ×1.00" in out
    assert "none" in out
    assert "skipped: no SocketCAN interface vcan-none" in out
    ratios = codec.latency_ratios(
        [{"where": "two processes, socketcan vcan0", "latency_p50": 0.03, "rate_hz": 300.0}],
        {"socketcan_two_processes": result},
    )
    assert ratios == {"300 Hz (socketcan_two_processes)": pytest.approx(1e6 * 0.03 / 300 / 60)}


def _median_row() -> dict[str, float]:
    keys = ("encode_cantools_us", "encode_compiled_us", "check_cantools_us", "check_compiled_us")
    return {**dict.fromkeys(keys, 1.0), "encode_speedup": 1.0, "check_speedup": 1.0}
