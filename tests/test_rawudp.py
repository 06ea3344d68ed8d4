"""The udp_multicast hot path (can_bridge/rawudp.py).

python-can's own packing and unpacking (``can.interfaces.udp_multicast.utils``) are the
reference: a node's frame packed here is the datagram python-can would write for it, and a
datagram read here is the frame python-can would read. The socket's behaviour (timeouts,
a late frame, python-can on the far end) runs on UDP sockets bound to 127.0.0.1 (loopback
only, DESIGN); the multicast group itself is exercised by every two-process test, which
opens its buses through ``open_bus`` inside a private network namespace.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from types import SimpleNamespace

import can
import msgpack
import pytest
from can.interfaces.udp_multicast.utils import pack_message, unpack_message
from hypothesis import given, settings
from hypothesis import strategies as st

from can_bridge.bus import raw_udp_wanted
from can_bridge.protocol.frames import Frame, from_can_message, to_can_message
from can_bridge.rawudp import RawUdpMulticastBus, pack_frame, read_datagram

FD_LENGTHS = (12, 16, 20, 24, 32, 48, 64)
ids = st.integers(0, 0x1FFFFFFF)
payloads = st.one_of(
    st.binary(min_size=0, max_size=8),
    st.sampled_from(FD_LENGTHS).flatmap(lambda n: st.binary(min_size=n, max_size=n)),
)


def fields(msg: can.Message | Frame) -> tuple:
    """What a node and a trace read of a frame."""
    return (
        msg.arbitration_id,
        bytes(msg.data),
        msg.is_extended_id,
        msg.is_remote_frame,
        msg.is_error_frame,
        msg.is_fd,
        msg.bitrate_switch,
        msg.dlc,
    )


@settings(max_examples=300, deadline=None)
@given(ids, payloads)
def test_a_nodes_frame_packs_to_python_cans_datagram(arbitration_id: int, data: bytes) -> None:
    assert pack_frame(arbitration_id, data) == pack_message(to_can_message(arbitration_id, data))


@settings(max_examples=300, deadline=None)
@given(ids, payloads, st.booleans())
def test_a_datagram_reads_back_as_python_can_reads_it(
    arbitration_id: int, data: bytes, fd_bus: bool
) -> None:
    packet = pack_message(to_can_message(arbitration_id, data))
    got = read_datagram(packet, fd_bus)
    reference = unpack_message(packet, check=True)
    if reference.is_fd and not fd_bus:
        assert got is None  # python-can's bus skips it too
        return
    assert type(got) is Frame
    assert fields(got) == fields(reference)
    assert from_can_message(got) == from_can_message(reference)


@pytest.mark.parametrize(
    "msg",
    [
        can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False),
        can.Message(arbitration_id=0x0CFF2027, is_remote_frame=True, dlc=4),
        can.Message(arbitration_id=0x0CFF2027, is_error_frame=True),
        can.Message(arbitration_id=0x0CFF2027, data=bytes(16), is_fd=True, bitrate_switch=False),
    ],
    ids=["standard", "remote", "error", "fd-without-brs"],
)
def test_other_frames_are_python_cans_messages(msg: can.Message) -> None:
    got = read_datagram(pack_message(msg), True)
    assert type(got) is can.Message
    assert fields(got) == fields(unpack_message(pack_message(msg), check=True))
    if not msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
        assert from_can_message(got) is None  # the node counts and drops it


@pytest.mark.parametrize(
    "packet",
    [
        b"\xc1",  # not msgpack
        msgpack.packb({"arbitration_id": 1, "data": b"", "bogus": 1}),  # no such field
        msgpack.packb(  # a classic frame of 9 bytes
            {"arbitration_id": 0x0CFF2027, "is_extended_id": True, "data": bytes(9)}
        ),
    ],
    ids=["garbage", "unknown-field", "classic-too-long"],
)
def test_what_python_can_cannot_unpack_raises_its_error(packet: bytes) -> None:
    with pytest.raises(can.CanOperationError, match="could not unpack"):
        read_datagram(packet, True)


@pytest.fixture
def pair() -> Iterator[tuple[RawUdpMulticastBus, socket.socket]]:
    """(the raw bus, the far end): two UDP sockets on 127.0.0.1, each the other's
    destination, behind a stand-in for python-can's bus."""
    near = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    far = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    near.bind(("127.0.0.1", 0))
    far.bind(("127.0.0.1", 0))
    far.settimeout(2.0)
    inner = SimpleNamespace(
        _multicast=SimpleNamespace(_socket=near, _send_destination=far.getsockname()),
        protocol=can.CanProtocol.CAN_20,
        channel="239.74.163.2",
        channel_info="udp_multicast stand-in",
        filters=None,
        shutdown=near.close,
    )
    bus = RawUdpMulticastBus(inner)  # type: ignore[arg-type]
    bus.far_address = near.getsockname()  # type: ignore[attr-defined]
    yield bus, far
    bus.shutdown()
    far.close()


def test_sent_frames_are_what_python_can_reads(pair) -> None:
    bus, far = pair
    bus.send_frame(0x0CFF2127, b"\x01\x02\x03")
    bus.send(can.Message(arbitration_id=0x7FF, data=b"\xaa", is_extended_id=False))
    first = unpack_message(far.recv(4096), check=True)
    second = unpack_message(far.recv(4096), check=True)
    assert fields(first) == fields(to_can_message(0x0CFF2127, b"\x01\x02\x03"))
    assert (second.arbitration_id, second.is_extended_id, bytes(second.data)) == (
        0x7FF,
        False,
        b"\xaa",
    )


def test_an_fd_frame_is_refused_on_a_bus_without_fd(pair) -> None:
    bus, _ = pair
    with pytest.raises(can.CanOperationError, match="FD"):
        bus.send_frame(0x0CFF2127, bytes(12))
    with pytest.raises(can.CanOperationError, match="FD"):
        bus.send(to_can_message(0x0CFF2127, bytes(12)))


def test_received_frames_come_in_order_and_fd_ones_are_skipped(pair) -> None:
    bus, far = pair
    to = bus.far_address
    far.sendto(pack_message(to_can_message(0x0CFF2027, b"\x01")), to)
    far.sendto(pack_message(to_can_message(0x0CFF2027, bytes(12))), to)  # FD: skipped
    far.sendto(pack_message(to_can_message(0x0CFF2028, b"\x02")), to)
    time.sleep(0.05)
    got = [bus.recv(0.5), bus.recv(0.5)]
    assert [from_can_message(m) for m in got] == [(0x0CFF2027, b"\x01"), (0x0CFF2028, b"\x02")]
    assert bus.recv(0.0) is None


def test_recv_times_out_with_none_and_wakes_for_a_late_frame(pair) -> None:
    bus, far = pair
    t0 = time.monotonic()
    assert bus.recv(0.05) is None
    assert 0.045 <= time.monotonic() - t0 < 0.5
    timer = threading.Timer(0.05, far.sendto, (pack_frame(0x0CFF2027, b"\x07"), bus.far_address))
    timer.start()
    t0 = time.monotonic()
    msg = bus.recv(2.0)
    assert from_can_message(msg) == (0x0CFF2027, b"\x07")
    assert time.monotonic() - t0 < 1.0
    timer.join()


def test_filters_apply_to_received_frames(pair) -> None:
    bus, far = pair
    bus.set_filters([{"can_id": 0x0CFF2028, "can_mask": 0x1FFFFFFF, "extended": True}])
    far.sendto(pack_frame(0x0CFF2027, b"\x01"), bus.far_address)
    far.sendto(pack_frame(0x0CFF2028, b"\x02"), bus.far_address)
    assert from_can_message(bus.recv(0.5)) == (0x0CFF2028, b"\x02")


def test_the_switch(monkeypatch) -> None:
    monkeypatch.delenv("HILCAN_RAW_UDP", raising=False)
    assert raw_udp_wanted() is True
    monkeypatch.setenv("HILCAN_RAW_UDP", "0")
    assert raw_udp_wanted() is False
    assert raw_udp_wanted(True) is True


def test_a_frame_within_the_poll_is_read_without_sleeping_in_select(pair, monkeypatch) -> None:
    bus, far = pair
    bus.spin_s = 0.5
    timer = threading.Timer(0.02, far.sendto, (pack_frame(0x0CFF2027, b"\x09"), bus.far_address))

    def no_select(*args: object) -> None:
        raise AssertionError("select called within the poll")

    monkeypatch.setattr("can_bridge.rawudp.select.select", no_select)
    timer.start()
    assert from_can_message(bus.recv(2.0)) == (0x0CFF2027, b"\x09")
    timer.join()
    bus.spin_s = 0.0
    with pytest.raises(AssertionError, match="select"):
        bus.recv(0.05)  # no poll: it waits in select
