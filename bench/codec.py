"""The codec's cost per frame, cantools against the compiled codec, and the transport floor.

``codec_costs``: for every message of every shipped protocol, µs per encode
(physical values -> frame bytes with E2E) and per receive check (frame bytes ->
PGN, source, length, E2E CRC and counter, ranges -> decoded values), through the
same :class:`~can_bridge.protocol.Sender` / :class:`~can_bridge.protocol.Receiver`
the nodes use, once with ``load_protocol(..., compiled=False)`` (cantools and
autosar-e2e) and once with the compiled codec, in the same run.

``transport_floor``: a bare python-can ping-pong, no codec and no node, on the
buses the loop sections use: the virtual bus in one process, and udp_multicast
between two processes in a private network namespace. The loop's command
latency is then reported as a ratio to it (``bench/__main__.py``). Where a
SocketCAN interface ``vcan0`` exists, also two processes on it, once with
python-can's ``SocketcanBus`` at both ends and once with the raw hot path
(``can_bridge.rawcan``) at both ends, and the ratio of the two; elsewhere the
result says why it was skipped (this host has no CAN; the VM test runs it).

``python -m bench.codec [--quick]`` runs both alone.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path

import can

from bench.common import netns_prefix, per_call_us, write
from can_bridge.bus import BusConfig, open_bus, socketcan_interface_exists
from can_bridge.protocol import MessageSpec, Receiver, Sender, available_protocols, load_protocol
from can_bridge.protocol import compiled as compiled_codec

#: The private network namespace udp_multicast may run in (DESIGN), as bench/sections.py.
_PING_ID = 0x18FF7021
_PONG_ID = 0x18FF7122


def typical_values(spec: MessageSpec) -> dict[str, object]:
    """Mid-range physical values of every payload signal; value-table names where there are."""
    out: dict[str, object] = {}
    for name in spec.payload_signals:
        sig = spec.db_message.get_signal_by_name(name)
        if sig.choices:
            out[name] = str(next(iter(sig.choices.values())))
        elif sig.scale == 1 and sig.offset == 0:
            out[name] = int((sig.minimum + sig.maximum) // 2)
        else:
            out[name] = (sig.minimum + sig.maximum) / 2 + 0.37 * sig.scale
    return out


def _encode_and_check_us(spec: MessageSpec, calls: int, repeats: int) -> tuple[float, float]:
    values = typical_values(spec)
    sender = Sender(spec)
    # one counter cycle (Profile 1: 15 frames), or, for a long counter (Profile 4: 65536),
    # as many frames as the checks take, so that the counter never jumps back
    modulus = spec.e2e.counter_modulus
    n_frames = modulus if modulus <= 16 else calls * repeats
    frames = [sender.encode(values) for _ in range(n_frames)]
    receiver = Receiver(spec, max_delta_counter_init=14)
    k = [0]

    def check() -> None:
        arb, data = frames[k[0] % n_frames]
        k[0] += 1
        receiver.check(arb, data)

    encode_us = per_call_us(lambda: sender.encode(values), calls, repeats)["median_us"]
    check_us = per_call_us(check, calls, repeats)["median_us"]
    assert receiver.accepted == k[0], receiver.drops  # every frame checked was accepted
    return encode_us, check_us


def codec_costs(calls: int, repeats: int) -> dict[str, object]:
    """µs per encode and per receive check of every shipped message, both codecs."""
    rows: dict[str, dict[str, float]] = {}
    for plant in available_protocols():
        fast, ref = load_protocol(plant), load_protocol(plant, compiled=False)
        for spec, ref_spec in zip(fast.messages, ref.messages, strict=True):
            enc_ref, chk_ref = _encode_and_check_us(ref_spec, calls, repeats)
            enc, chk = (
                _encode_and_check_us(spec, calls, repeats)
                if spec.codec is not None
                else (math.nan, math.nan)
            )
            rows[f"{plant}:{spec.name}"] = {
                "encode_cantools_us": enc_ref,
                "encode_compiled_us": enc,
                "check_cantools_us": chk_ref,
                "check_compiled_us": chk,
                "encode_speedup": enc_ref / enc,
                "check_speedup": chk_ref / chk,
            }
    medians = {
        key: statistics.median(r[key] for r in rows.values()) for key in next(iter(rows.values()))
    }
    return {
        "compiled_available": compiled_codec.available(),
        "messages": rows,
        "median": medians,
        "secoc": secoc_costs(calls, repeats),
    }


def secoc_costs(calls: int, repeats: int) -> dict[str, dict[str, float]]:
    """µs per encode + MAC and per check + MAC verification of every authenticated frame
    (docs/secoc.md): a secured command, and a sensor set's authenticator (its check with
    the set's frames already accepted)."""
    from can_bridge.protocol.secoc import CommandKey, SecuredProtocol, secured_plants, signed_sets

    out = {}
    n = calls * repeats
    for plant in secured_plants():
        proto = SecuredProtocol(
            load_protocol(plant), CommandKey(bytes(16), source="bench"), freshness_window=300
        )
        names_all = [m.name for m in proto.plain.messages]
        for name in proto.secured_messages:
            if name not in signed_sets(proto, names_all):  # a secured message, same values
                tx, values = proto.sender(name), typical_values(proto.message(name))
                frames = iter([tx.encode(values) for _ in range(n)])
                encode = lambda tx=tx, values=values: tx.encode(values)  # noqa: E731
                rx = proto.receivers([name])
            else:  # a set authenticator over one fixed set of its messages' frames
                tx = proto.set_sender(name)
                names = [m.name for m in tx.layout.covers]
                covered = {
                    m: proto.sender(m).encode(typical_values(proto.message(m))) for m in names
                }
                sent = {m: d for m, (_, d) in covered.items()}
                frames = iter([tx.encode(7, sent) for _ in range(n)])
                encode = lambda tx=tx, sent=sent: tx.encode(7, sent)  # noqa: E731
                rx = proto.receivers([*names, name])
                for m in names:
                    rx.by_name[m].frames.put(m, 7, sent[m])
            check = lambda rx=rx, frames=frames: rx.check(*next(frames))  # noqa: E731
            out[f"{plant}:{name}"] = {
                "encode_mac_us": per_call_us(encode, calls, repeats)["median_us"],
                "check_verify_us": per_call_us(check, calls, repeats)["median_us"],
            }
            assert rx.by_name[name].accepted == n, rx.drops  # every frame checked verified
    return out


# ---- transport floor ----------------------------------------------------------------------


def _summary(rtts_s: list[float]) -> dict[str, float]:
    rtts = sorted(rtts_s)
    return {
        "round_trip_p50_us": 1e6 * rtts[len(rtts) // 2],
        "round_trip_p99_us": 1e6 * rtts[min(len(rtts) - 1, round(0.99 * (len(rtts) - 1)))],
        "round_trip_max_us": 1e6 * rtts[-1],
        "pings": len(rtts),
    }


def virtual_ping_pong(pings: int) -> dict[str, float]:
    """Send, receive, answer, receive the answer: two virtual buses in one thread."""
    channel = f"floor-{time.monotonic_ns()}"
    a = can.Bus(interface="virtual", channel=channel)
    b = can.Bus(interface="virtual", channel=channel)
    ping = can.Message(arbitration_id=_PING_ID, data=bytes(8), is_extended_id=True)
    pong = can.Message(arbitration_id=_PONG_ID, data=bytes(8), is_extended_id=True)
    rtts = []
    try:
        for _ in range(pings):
            t0 = time.perf_counter()
            a.send(ping)
            b.recv(1.0)
            b.send(pong)
            a.recv(1.0)
            rtts.append(time.perf_counter() - t0)
    finally:
        a.shutdown()
        b.shutdown()
    return _summary(rtts)


def _echo(stop_after_s: float) -> None:
    """The far end: answer every ping with a pong until idle for ``stop_after_s``."""
    bus = open_bus(BusConfig(interface="udp_multicast"))
    pong = can.Message(arbitration_id=_PONG_ID, data=bytes(8), is_extended_id=True)
    try:
        print("ready", flush=True)
        while (msg := bus.recv(stop_after_s)) is not None:
            if msg.arbitration_id == _PING_ID:
                pong.data = msg.data
                bus.send(pong)
    finally:
        bus.shutdown()


def _ping(pings: int) -> dict[str, float]:
    """The near end (inside the namespace): start the echo process, then ping it."""
    echo = subprocess.Popen(
        [sys.executable, "-m", "bench.codec", "--echo"], stdout=subprocess.PIPE, text=True
    )
    bus = open_bus(BusConfig(interface="udp_multicast"))
    rtts = []
    try:
        assert echo.stdout is not None
        echo.stdout.readline()  # "ready"
        seq = 0
        for k in range(pings + 20):  # the first 20 warm up
            seq += 1
            ping = can.Message(
                arbitration_id=_PING_ID, data=seq.to_bytes(8, "little"), is_extended_id=True
            )
            t0 = time.perf_counter()
            bus.send(ping)
            while (msg := bus.recv(1.0)) is not None and not (
                msg.arbitration_id == _PONG_ID and bytes(msg.data) == ping.data
            ):
                pass  # our own ping looped back, or a late pong
            if msg is None:
                continue  # lost: no round trip to count
            if k >= 20:
                rtts.append(time.perf_counter() - t0)
    finally:
        bus.shutdown()
        echo.wait(10)
    return _summary(rtts)


def udp_multicast_ping_pong(pings: int, timeout_s: float = 120.0) -> dict[str, object]:
    """Two processes over udp_multicast in a private network namespace."""
    proc = subprocess.run(
        [*netns_prefix(), sys.executable, "-m", "bench.codec", "--ping", str(pings)],
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )
    if proc.returncode != 0:
        return {"error": proc.stderr[-2000:]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


#: The two ends of the SocketCAN ping-pong: python-can's own bus, or the raw hot path.
SOCKETCAN_KINDS = {"python_can": False, "raw": True}


def _socketcan_bus(channel: str, kind: str, receive: int) -> can.BusABC:
    """``open_bus`` on SocketCAN ``channel`` (raw or not), the kernel passing only ``receive``."""
    bus = open_bus(
        BusConfig(interface="socketcan", channel=channel), raw_socketcan=SOCKETCAN_KINDS[kind]
    )
    bus.set_filters([{"can_id": receive, "can_mask": 0x1FFFFFFF, "extended": True}])
    return bus


def _socketcan_echo(channel: str, kind: str, stop_after_s: float) -> None:
    """The far end on SocketCAN: answer every ping with a pong of its data."""
    bus = _socketcan_bus(channel, kind, _PING_ID)
    try:
        print(type(bus).__name__, flush=True)  # "ready", and which bus it is
        while (msg := bus.recv(stop_after_s)) is not None:
            bus.send(can.Message(arbitration_id=_PONG_ID, data=msg.data, is_extended_id=True))
    finally:
        bus.shutdown()


def _socketcan_pings(channel: str, kind: str, pings: int, warm_up: int = 20) -> dict[str, object]:
    """Ping an echo process on ``channel``, both ends of one ``kind``; a ping not
    answered in 1 s is lost."""
    echo = subprocess.Popen(
        [sys.executable, "-m", "bench.codec", "--echo-socketcan", channel, kind],
        stdout=subprocess.PIPE,
        text=True,
    )
    bus = _socketcan_bus(channel, kind, _PONG_ID)
    rtts, lost, stray = [], 0, 0
    try:
        assert echo.stdout is not None
        far = echo.stdout.readline().strip()
        for k in range(pings + warm_up):
            data = k.to_bytes(8, "little")
            ping = can.Message(arbitration_id=_PING_ID, data=data, is_extended_id=True)
            t0 = time.perf_counter()
            bus.send(ping)
            while (msg := bus.recv(1.0)) is not None and bytes(msg.data) != data:
                stray += 1  # a late pong of an earlier ping
            if msg is None:
                lost += 1
            elif k >= warm_up:
                rtts.append(time.perf_counter() - t0)
        near = type(bus).__name__
    finally:
        bus.shutdown()
        echo.wait(30)
    if not rtts:
        return {"error": f"no round trip on {channel} ({lost} pings lost)"}
    return {**_summary(rtts), "lost": lost, "stray": stray, "buses": f"{near} <-> {far}"}


def socketcan_ping_pong(pings: int, channel: str = "vcan0") -> dict[str, object]:
    """Two processes on SocketCAN ``channel``: python-can's bus at both ends, then the raw
    hot path at both ends, and the raw p50/p99 over python-can's; ``{"skipped": why}``
    where the interface does not exist."""
    if not socketcan_interface_exists(channel):
        return {
            "skipped": f"no SocketCAN interface {channel} on this host (a kernel without "
            "CAN_VCAN, or vcan_setup/setup_vcan.sh not run); tests/test_vm_socketcan.py "
            "measures it in a VM"
        }
    out: dict[str, object] = {
        kind: _socketcan_pings(channel, kind, pings) for kind in SOCKETCAN_KINDS
    }
    base, raw = out["python_can"], out["raw"]
    measured = [r for r in (base, raw) if isinstance(r, dict) and "round_trip_p50_us" in r]
    if len(measured) == 2:
        for q in ("p50", "p99"):
            key = f"round_trip_{q}_us"
            out[f"raw_over_python_can_{q}"] = float(raw[key]) / float(base[key])
    return out


def transport_floor(pings: int, cross_process: bool) -> dict[str, object]:
    """The bare python-can round trip on each bus the loop sections use (and SocketCAN's,
    python-can's and the raw hot path's, where a vcan0 exists)."""
    out: dict[str, object] = {"virtual_one_process": virtual_ping_pong(pings)}
    if cross_process:
        out["udp_multicast_two_processes"] = udp_multicast_ping_pong(pings)
    out["socketcan_two_processes"] = socketcan_ping_pong(pings)
    return out


def latency_ratios(
    realtime: list[Mapping[str, object]], floor: Mapping[str, object]
) -> dict[str, float]:
    """Command latency p50 of each realtime run over the round trip p50 of the bare
    ping-pong on the same bus (``where`` says which)."""
    out = {}
    for rt in realtime:
        where = str(rt.get("where", ""))
        key = "udp_multicast_two_processes" if "udp" in where else "virtual_one_process"
        base = floor.get(key)
        if "socketcan" in where or "vcan" in where:
            key = "socketcan_two_processes"
            base = dict(floor.get(key) or {}).get("raw")
        latency = rt.get("latency_p50")
        rate = rt.get("rate_hz")
        if not isinstance(base, Mapping) or "round_trip_p50_us" not in base:
            continue
        if not isinstance(latency, float) or not math.isfinite(latency) or not rate:
            continue
        latency_us = latency / float(rate) * 1e6
        out[f"{rate:g} Hz ({key})"] = latency_us / float(base["round_trip_p50_us"])
    return out


def print_report(codec: Mapping[str, object], floor: Mapping[str, object] | None) -> None:
    """The table of ``python -m bench`` / ``hilcan bench`` for these two sections."""
    print("\n== codec per frame (µs, median): cantools vs compiled, same run")
    print(f"  {'message':34} {'encode':>18} {'check':>18}")
    rows = codec["messages"]
    assert isinstance(rows, Mapping)
    for name, r in {**rows, "median over messages": codec["median"]}.items():
        print(
            f"  {name:34} {r['encode_cantools_us']:7.2f} -> {r['encode_compiled_us']:6.2f}"
            f"  {r['check_cantools_us']:7.2f} -> {r['check_compiled_us']:6.2f}"
            f"   ×{r['encode_speedup']:5.1f} ×{r['check_speedup']:5.1f}"
        )
    secoc = dict(codec.get("secoc") or {})
    if secoc:
        print(f"  {'SecOC-style profile (µs, median)':34} {'encode+MAC':>18} {'check+verify':>18}")
    for name, r in secoc.items():
        print(f"  {name:34} {r['encode_mac_us']:18.2f} {r['check_verify_us']:18.2f}")
    if floor is None:
        return
    print("\n== transport floor: bare python-can ping-pong (µs round trip)")
    for name, r in floor.items():
        if isinstance(r, Mapping) and "round_trip_p50_us" in r:
            print(
                f"  {name:34} p50 {r['round_trip_p50_us']:8.1f}  p99 "
                f"{r['round_trip_p99_us']:8.1f}  max {r['round_trip_max_us']:8.1f}"
            )
        elif isinstance(r, Mapping) and "error" in r:
            print(f"  {name:34} failed: {str(r['error']).strip().splitlines()[-1:]}")
        elif isinstance(r, Mapping) and "skipped" in r:
            print(f"  {name:34} skipped: {r['skipped']}")
        elif name == "socketcan_two_processes" and isinstance(r, Mapping):
            print_socketcan(r)
        elif name == "loop_latency_over_floor":
            for k, v in dict(r).items():
                print(f"  command latency p50 / floor p50, {k}: {v:.1f}×")


def print_socketcan(r: Mapping[str, object], name: str = "socketcan_two_processes") -> None:
    """The SocketCAN ping-pong's lines: each end's kind, then the raw/python-can ratios."""
    for kind in SOCKETCAN_KINDS:
        k = r.get(kind)
        label = f"{name} {kind}"
        if isinstance(k, Mapping) and "round_trip_p50_us" in k:
            print(
                f"  {label:34} p50 {k['round_trip_p50_us']:8.1f}  p99 "
                f"{k['round_trip_p99_us']:8.1f}  max {k['round_trip_max_us']:8.1f}"
                f"  lost {k['lost']}  ({k['buses']})"
            )
        elif isinstance(k, Mapping):
            print(f"  {label:34} failed: {k.get('error')}")
    if "raw_over_python_can_p50" in r:
        print(
            f"  {'raw / python-can':34} p50 ×{r['raw_over_python_can_p50']:.2f}"
            f"  p99 ×{r['raw_over_python_can_p99']:.2f}"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.codec", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer calls")
    parser.add_argument("--out", type=Path, help="folder for codec.json (default bench/results)")
    parser.add_argument("--ping", type=int, metavar="N", help=argparse.SUPPRESS)
    parser.add_argument("--echo", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument(
        "--echo-socketcan", nargs=2, metavar=("CHANNEL", "KIND"), help=argparse.SUPPRESS
    )
    parser.add_argument(
        "--socketcan",
        metavar="CHANNEL",
        help="only the SocketCAN ping-pong on CHANNEL (python-can vs raw), printed as JSON",
    )
    parser.add_argument("--pings", type=int, default=2000, help="round trips for --socketcan")
    args = parser.parse_args(argv)
    if args.echo:
        _echo(2.0)
        return 0
    if args.echo_socketcan:
        _socketcan_echo(*args.echo_socketcan, stop_after_s=3.0)
        return 0
    if args.socketcan:
        result = socketcan_ping_pong(args.pings, args.socketcan)
        print_socketcan(result, args.socketcan)
        print(json.dumps(result))
        return 0
    if args.ping:
        print(json.dumps(_ping(args.ping)))
        return 0
    calls, repeats = (300, 5) if args.quick else (3000, 15)
    codec = codec_costs(calls, repeats)
    from bench.sections import cross_process_available

    floor = transport_floor(500 if args.quick else 5000, cross_process_available()[0])
    print_report(codec, floor)
    print(f"wrote {write('codec', {'codec': codec, 'transport_floor': floor}, args.out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
