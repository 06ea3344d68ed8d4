"""The raw SocketCAN hot path (can_bridge/rawcan.py) on a real vcan, run inside the VM by
tests/vm/guest_socketcan.sh. Prints ``metric NAME=VALUE`` lines; exits 1 saying what failed.

  which CHANNEL              open_bus on socketcan gives the raw bus (python-can's under it),
                             and python-can's own with HILCAN_RAW_SOCKETCAN=0; frames pass
                             both ways between the two, own messages come back marked as
                             python-can marks them
  pingpong CHANNEL --count N two processes ping-pong N round trips (bench/codec.py), first
                             python-can's SocketcanBus at both ends, then the raw bus at both
                             ends: p50/p99 of each and the ratio, printed as figures, not
                             judged (speed belongs in hilcan bench); no frame may be lost
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository, for bench

from bench.codec import socketcan_ping_pong
from can_bridge.bus import BusConfig, open_bus
from can_bridge.rawcan import RawSocketcanBus


def metric(name: str, value: float | int) -> None:
    print(f"metric {name}={value:.6g}" if isinstance(value, float) else f"metric {name}={value}")


def fail(why: str) -> int:
    print(f"FAILED: {why}")
    return 1


def which(channel: str) -> int:
    config = BusConfig(interface="socketcan", channel=channel)
    os.environ.pop("HILCAN_RAW_SOCKETCAN", None)
    raw = open_bus(config, receive_own_messages=True)
    os.environ["HILCAN_RAW_SOCKETCAN"] = "0"
    plain = open_bus(config)
    del os.environ["HILCAN_RAW_SOCKETCAN"]
    try:
        print(f"default: {type(raw).__name__} over {type(getattr(raw, 'inner', None)).__name__}")
        print(f"HILCAN_RAW_SOCKETCAN=0: {type(plain).__name__}")
        if not isinstance(raw, RawSocketcanBus):
            return fail("open_bus on socketcan did not give the raw bus")
        if isinstance(plain, RawSocketcanBus):
            return fail("HILCAN_RAW_SOCKETCAN=0 still gave the raw bus")
        sent = [
            can.Message(arbitration_id=0x18FF7A01, data=b"\x01\x02\x03", is_extended_id=True),
            can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False),
            can.Message(arbitration_id=0x18FF7A02, is_remote_frame=True, dlc=5),
        ]
        for msg in sent:
            raw.send(msg)
            echo, heard = raw.recv(2.0), plain.recv(2.0)
            if heard is None or echo is None:
                return fail(f"{msg} not received (echo {echo}, python-can {heard})")
            for name in ("arbitration_id", "is_extended_id", "is_remote_frame", "dlc", "data"):
                if getattr(echo, name) != getattr(heard, name) or getattr(heard, name) != getattr(
                    msg, name
                ):
                    return fail(f"{name}: sent {msg}, echo {echo}, python-can heard {heard}")
            if echo.is_rx or heard.is_rx or echo.channel != channel:
                return fail(f"vcan frames are made on this host (is_rx false): {echo}, {heard}")
            if abs(echo.timestamp - heard.timestamp) > 0.5:
                return fail(f"kernel time stamps: echo {echo.timestamp}, heard {heard.timestamp}")
            plain.send(can.Message(arbitration_id=0x18FF7A03, data=msg.data, is_extended_id=True))
            back = raw.recv(2.0)
            if back is None or back.arbitration_id != 0x18FF7A03 or back.data != heard.data:
                return fail(f"python-can -> raw: {back}")
        print(f"ok: {len(sent)} frames each way between the raw bus and python-can's")
        return 0
    finally:
        raw.shutdown()
        plain.shutdown()


def pingpong(channel: str, count: int) -> int:
    result = socketcan_ping_pong(count, channel)
    problems = []
    for kind in ("python_can", "raw"):
        r = result.get(kind)
        if not isinstance(r, dict) or "round_trip_p50_us" not in r:
            return fail(f"{kind}: {r}")
        print(f"{kind:10} {r['buses']}: {r['pings']} round trips, lost {r['lost']}")
        for key in ("round_trip_p50_us", "round_trip_p99_us", "round_trip_max_us", "lost"):
            metric(f"pingpong_{kind}_{key.removeprefix('round_trip_')}", r[key])
        if r["lost"] or r["pings"] != count:
            problems.append(f"{kind}: {r['lost']} lost, {r['pings']} of {count} round trips")
    for q in ("p50", "p99"):
        metric(f"pingpong_raw_over_python_can_{q}", result[f"raw_over_python_can_{q}"])
    for p in problems:
        print(f"FAILED: {p}")
    return 1 if problems else 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("action", choices=("which", "pingpong"))
    parser.add_argument("channel")
    parser.add_argument("--count", type=int, default=2000)
    args = parser.parse_args()
    return which(args.channel) if args.action == "which" else pingpong(args.channel, args.count)


if __name__ == "__main__":
    sys.exit(main())
