"""``hilcan record``: passively record a live CAN bus into an MCAP trace.

Every frame received goes to ``/can/frames`` (direction ``rx``, node ``recorder``, stamped
with the bus's receive time in integer nanoseconds); every frame the DBC decodes (hilcan's
checked decoding for a hilcan protocol: PGN, source address, E2E CRC, ranges) also to
``/can/decoded/<Message>``. The DBC is attached. The recorder never sends. The trace reads
with every ``hilcan trace`` verb and ``hilcan identify environment`` just as a simulated
run's does.
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import can

from can_bridge.bus import add_bus_arguments, config_from_args
from hilcan import __version__
from hilcan.errors import TraceError


@dataclass
class RecordStats:
    """What a recording holds."""

    frames: int = 0
    decoded: int = 0
    skipped: int = 0
    """Error and remote frames (not recorded)."""
    rejected: dict[str, int] = field(default_factory=dict)
    """Frames the DBC did not accept, by reason (``unknown_id``, ``wrong_crc``, ...)."""
    wall_s: float = 0.0


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "record",
        help="passively record a live CAN bus (raw frames + decoded signals) to MCAP",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("-o", "--out", type=Path, required=True, help="trace file (.mcap)")
    p.add_argument("--dbc", type=Path, help="DBC to decode with (default: the stick_cylinder one)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--max-frames", type=int, metavar="N", help="stop after N frames")
    add_bus_arguments(p)
    return p


def run(args: argparse.Namespace) -> int:
    from can_bridge.bus import open_bus

    bus = open_bus(config_from_args(args))
    stop = threading.Event()
    # SIGTERM stops the recording like Ctrl-C: the trace is closed and complete
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: stop.set())
    print(f"recording {config_from_args(args).describe()} to {args.out} (Ctrl-C stops)", flush=True)
    try:
        stats = record(
            bus,
            args.out,
            dbc=args.dbc,
            duration_s=args.duration,
            max_frames=args.max_frames,
            stop=stop,
            bus_name=config_from_args(args).describe(),
        )
    finally:
        signal.signal(signal.SIGTERM, previous)
        bus.shutdown()
    rejected = ", ".join(f"{k} {v}" for k, v in sorted(stats.rejected.items()))
    print(
        f"wrote {args.out}: {stats.frames} frames, {stats.decoded} decoded"
        + (f", not decoded: {rejected}" if rejected else "")
        + f" ({stats.wall_s:.1f} s)"
    )
    return 0


def record(
    bus: can.BusABC,
    out: str | Path,
    *,
    dbc: str | Path | None = None,
    duration_s: float | None = None,
    max_frames: int | None = None,
    stop: threading.Event | None = None,
    bus_name: str = "",
) -> RecordStats:
    """Record ``bus`` into ``out`` until ``duration_s``, ``max_frames``, ``stop`` or Ctrl-C.

    Parameters
    ----------
    bus
        An open bus (not owned).
    out
        Trace file to write.
    dbc
        DBC file to decode with; the default protocol's DBC when None.
    duration_s
        Wall-clock recording time, s.
    max_frames
        Stop after this many frames.
    stop
        Set it (from another thread) to stop.
    bus_name
        Recorded in the ``record`` metadata.
    """
    from can_bridge.protocol import DEFAULT_PROTOCOL
    from can_bridge.protocol.codec import protocol_path
    from can_bridge.trace import TraceWriter
    from can_bridge.trace.export import FrameDecoder

    dbc_path = Path(dbc) if dbc is not None else protocol_path(DEFAULT_PROTOCOL)
    decoder = FrameDecoder(dbc_path)
    stats = RecordStats()
    t0 = time.monotonic()
    with TraceWriter(out, profile="hilcan", clock="absolute") as trace:  # Unix time stamps
        trace.attach(dbc_path.name, dbc_path.read_bytes(), "text/plain")
        trace.metadata(
            "record",
            {
                "hilcan": __version__,
                "python-can": can.__version__,
                "bus": bus_name,
                "dbc": str(dbc_path),
                "decoding": "hilcan protocol" if decoder.checked else decoder.note,
                "started_utc": datetime.now(UTC).isoformat(timespec="seconds"),
            },
        )
        try:
            while not (stop is not None and stop.is_set()):
                if duration_s is not None and time.monotonic() - t0 >= duration_s:
                    break
                if max_frames is not None and stats.frames >= max_frames:
                    break
                msg = bus.recv(timeout=0.1)
                if msg is None:
                    continue
                if msg.is_error_frame or msg.is_remote_frame:
                    stats.skipped += 1
                    continue
                t_ns = max(0, round(msg.timestamp * 1e9))
                data = bytes(msg.data)
                try:
                    trace.frame(
                        t_ns, msg.arbitration_id, data, "rx", "recorder", msg.is_extended_id
                    )
                except TraceError:  # not a CAN frame (an ID or length out of range): count it
                    stats.skipped += 1
                    continue
                stats.frames += 1
                name, status, signals = decoder.decode(msg.arbitration_id, data)
                if status == "ok" and name is not None:
                    trace.signals(t_ns, name, signals)
                    stats.decoded += 1
                else:
                    stats.rejected[status] = stats.rejected.get(status, 0) + 1
        except KeyboardInterrupt:
            pass
        stats.wall_s = time.monotonic() - t0
        trace.metadata("record_summary", {"json": json.dumps(stats.__dict__)})
    return stats
