"""python-can on a real SocketCAN interface, run inside the VM by tests/vm/guest_socketcan.sh.

Each action checks one thing across processes and prints ``metric NAME=VALUE`` lines that the
host test collects; it exits 0 when the check holds, else 1 with one line saying what failed.

  exchange CHANNEL --frames N   a sender (this process) and a receiver (a child) exchange N
                                frames as one burst; every frame must arrive, in order, intact
  roundtrip CHANNEL --count N   ping a child that echoes each frame; median/p99 round trip
  candump CHANNEL               `candump -L` sees a frame python-can sends, with its ID and data
  cansend CHANNEL               python-can receives the frame `cansend` sends, ID and data intact

The receive socket's buffer is sized (SO_RCVBUFFORCE as root, else SO_RCVBUF): vcan drops a
frame when a receiving socket's buffer is full, and the default (~212 KB) overflows in a burst.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import can

#: Linux ``SO_RCVBUFFORCE`` (asm-generic/socket.h); Python's socket module does not name it.
SO_RCVBUFFORCE = 33
#: Receive buffer asked for by default: room for ~20,000 frames (the kernel counts skb
#: overhead, so one classic frame uses far more than its 16 bytes).
DEFAULT_RCVBUF = 16 * 1024 * 1024

DATA_ID = 0x18FEF1A0  # extended IDs, J1939-like like the project's protocol
PING_ID = 0x18EF0102
PONG_ID = 0x18EF0201
PROBE_ID = 0x18FF5A17
CANSEND_ID = 0x0CFF2027
CANSEND_DATA = bytes.fromhex("1122334455667788")
READY = "ready"


def metric(name: str, value: float | int) -> None:
    print(f"metric {name}={value:.6g}" if isinstance(value, float) else f"metric {name}={value}")


def payload(index: int) -> bytes:
    """Frame ``index``'s 8 data bytes: the index, then a hash of it (catches corruption)."""
    return index.to_bytes(4, "big") + ((index * 2654435761) & 0xFFFFFFFF).to_bytes(4, "big")


def open_bus(channel: str, ids: tuple[int, ...] = (), rcvbuf: int = DEFAULT_RCVBUF) -> can.BusABC:
    """A socketcan bus on ``channel`` that receives only ``ids`` (all when empty)."""
    filters = [{"can_id": i, "can_mask": 0x1FFFFFFF, "extended": True} for i in ids]
    bus = can.Bus(interface="socketcan", channel=channel, can_filters=filters or None)
    if rcvbuf:
        size_receive_buffer(bus, rcvbuf)
    return bus


def size_receive_buffer(bus: can.BusABC, size: int) -> int:
    """Ask for a ``size``-byte receive buffer; return what the kernel granted."""
    sock: socket.socket = bus.socket  # type: ignore[attr-defined]
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, size)
    except PermissionError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


def start_child(*args: str) -> subprocess.Popen[str]:
    """Run this file's ``args`` action in a child process; return once it says it is ready."""
    child = subprocess.Popen(
        [sys.executable, str(Path(__file__).resolve()), *args],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert child.stdout is not None
    line = child.stdout.readline().strip()
    if line != READY:
        child.kill()
        child.wait()
        raise SystemExit(f"child {args[0]} did not start (said {line!r})")
    return child


def receive(args: argparse.Namespace) -> int:
    """Child of ``exchange``: receive frames until ``--frames`` arrived or the bus is idle."""
    with open_bus(args.channel, (DATA_ID,), args.rcvbuf) as bus:
        granted = bus.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)  # type: ignore[attr-defined]
        print(READY, flush=True)
        indices: list[int] = []
        corrupt = 0
        first = last = 0.0
        while len(indices) < args.frames:
            msg = bus.recv(timeout=args.idle_s)
            if msg is None:
                break
            last = time.monotonic()
            if not indices:
                first = last
            index = int.from_bytes(msg.data[:4], "big")
            if bytes(msg.data) != payload(index) or not msg.is_extended_id:
                corrupt += 1
            indices.append(index)
    result = {"indices": indices, "corrupt": corrupt, "first": first, "last": last}
    print(json.dumps({**result, "rcvbuf": granted}), flush=True)
    return 0


def exchange(args: argparse.Namespace) -> int:
    child = start_child(
        "receive", args.channel, "--frames", str(args.frames), "--rcvbuf", str(args.rcvbuf)
    )
    assert child.stdout is not None
    with open_bus(args.channel, (), 0) as bus:
        start = time.monotonic()
        for i in range(args.frames):
            msg = can.Message(arbitration_id=DATA_ID, data=payload(i), is_extended_id=True)
            while True:
                try:
                    bus.send(msg, timeout=1.0)
                    break
                except can.CanOperationError:  # ENOBUFS: the tx queue is full; retry
                    time.sleep(0.0005)
            if args.pace_us:
                time.sleep(args.pace_us / 1e6)
        sent = time.monotonic()
    out, _ = child.communicate(timeout=60)
    result = json.loads(out.strip().splitlines()[-1])
    indices: list[int] = result["indices"]
    lost = args.frames - len(indices)
    in_order = indices == list(range(len(indices)))
    metric("frames_sent", args.frames)
    metric("frames_received", len(indices))
    metric("frames_lost", lost)
    metric("frames_corrupt", result["corrupt"])
    metric("rcvbuf_bytes", result["rcvbuf"])
    metric("send_frames_per_s", args.frames / (sent - start))
    if indices:
        metric("frames_per_s", len(indices) / (result["last"] - start))
    if lost or result["corrupt"] or not in_order:
        print(
            f"FAIL: {lost} of {args.frames} frames lost, {result['corrupt']} corrupt, "
            f"{'in order' if in_order else 'out of order'} (receive buffer {result['rcvbuf']} B)"
        )
        return 1
    print(f"ok: {args.frames} frames, none lost, in order, intact")
    return 0


def echo(args: argparse.Namespace) -> int:
    """Child of ``roundtrip``: answer each ping with a pong carrying the same data."""
    with open_bus(args.channel, (PING_ID,)) as bus:
        print(READY, flush=True)
        for _ in range(args.count):
            msg = bus.recv(timeout=10.0)
            if msg is None:
                return 1
            bus.send(can.Message(arbitration_id=PONG_ID, data=msg.data, is_extended_id=True))
    return 0


def roundtrip(args: argparse.Namespace) -> int:
    child = start_child("echo", args.channel, "--count", str(args.count))
    times_s: list[float] = []
    with open_bus(args.channel, (PONG_ID,)) as bus:
        for i in range(args.count):
            data = payload(i)
            t0 = time.monotonic()
            bus.send(can.Message(arbitration_id=PING_ID, data=data, is_extended_id=True))
            msg = bus.recv(timeout=5.0)
            if msg is None or bytes(msg.data) != data:
                child.kill()
                child.wait()
                print(f"FAIL: ping {i} got {'no answer' if msg is None else 'a wrong answer'}")
                return 1
            times_s.append(time.monotonic() - t0)
    child.wait(timeout=10)
    times_s.sort()
    metric("roundtrips", len(times_s))
    metric("roundtrip_median_ms", statistics.median(times_s) * 1e3)
    metric("roundtrip_p99_ms", times_s[int(0.99 * (len(times_s) - 1))] * 1e3)
    metric("roundtrip_max_ms", times_s[-1] * 1e3)
    print(f"ok: {len(times_s)} round trips")
    return 0


def candump(args: argparse.Namespace) -> int:
    """`candump -L -n 1` filtered on PROBE_ID; resend until it has captured one frame (frames
    sent before candump listened are simply missed, so there is no start-up race)."""
    data = bytes.fromhex("DEADBEEF00C0FFEE")
    dump = subprocess.Popen(
        ["candump", "-L", "-n", "1", f"{args.channel},{PROBE_ID:08X}:1FFFFFFF"],
        stdout=subprocess.PIPE,
        text=True,
    )
    with open_bus(args.channel, (), 0) as bus:
        deadline = time.monotonic() + 10.0
        while dump.poll() is None and time.monotonic() < deadline:
            bus.send(can.Message(arbitration_id=PROBE_ID, data=data, is_extended_id=True))
            time.sleep(0.1)
    if dump.poll() is None:
        dump.kill()
    out, _ = dump.communicate(timeout=5)
    print(f"candump -L: {out.strip()}")
    fields = out.split()
    expected = f"{PROBE_ID:08X}#{data.hex().upper()}"
    if len(fields) != 3 or fields[1] != args.channel or fields[2] != expected:
        print(
            f"FAIL: candump captured {out.strip()!r}, expected '(time) {args.channel} {expected}'"
        )
        return 1
    print(f"ok: candump saw {expected}")
    return 0


def cansend(args: argparse.Namespace) -> int:
    frame = f"{CANSEND_ID:08X}#{CANSEND_DATA.hex().upper()}"
    with open_bus(args.channel, (CANSEND_ID,)) as bus:
        subprocess.run(["cansend", args.channel, frame], check=True)
        msg = bus.recv(timeout=5.0)
    if msg is None:
        print(f"FAIL: python-can received nothing after cansend {args.channel} {frame}")
        return 1
    got = f"{msg.arbitration_id:08X}#{bytes(msg.data).hex().upper()}"
    print(f"python-can received {got} (extended: {msg.is_extended_id}, dlc {msg.dlc})")
    if got != frame or not msg.is_extended_id:
        print(f"FAIL: expected {frame}")
        return 1
    print(f"ok: python-can saw {frame}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    actions = parser.add_subparsers(dest="action", required=True)
    for name, func in (
        ("exchange", exchange),
        ("receive", receive),
        ("roundtrip", roundtrip),
        ("echo", echo),
        ("candump", candump),
        ("cansend", cansend),
    ):
        p = actions.add_parser(name)
        p.add_argument("channel")
        p.set_defaults(func=func)
        if name in ("exchange", "receive"):
            p.add_argument("--frames", type=int, default=1000)
            p.add_argument(
                "--rcvbuf",
                type=int,
                default=DEFAULT_RCVBUF,
                help="receive buffer in bytes (0: the kernel default)",
            )
            p.add_argument("--pace-us", type=float, default=0.0, help="pause between sends")
            p.add_argument("--idle-s", type=float, default=10.0)
        if name in ("roundtrip", "echo"):
            p.add_argument("--count", type=int, default=200)
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
