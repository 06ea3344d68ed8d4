"""``hilcan bus-load``: worst-case CAN bus load of a machine protocol at its cycle times."""

from __future__ import annotations

import argparse

from can_bridge.protocol import DEFAULT_PROTOCOL, available_protocols, bus_load, load_protocol
from can_bridge.protocol.busload import BusLoad

#: Bitrates added by ``--standard-bitrates`` (bit/s).
STANDARD_BITRATES = (250_000, 500_000, 1_000_000)


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``bus-load`` and return its parser."""
    parser = subparsers.add_parser(
        "bus-load",
        help="worst-case bus load of a protocol at its cycle times",
        description=(
            "Print each message's worst-case frame length (29-bit ID, worst-case bit stuffing, "
            "Davis et al. 2007), frame rate, bit rate and share of the bus, and the total, "
            "at the DBC's declared bitrate and any others asked for."
        ),
    )
    source = parser.add_mutually_exclusive_group()
    source.add_argument(
        "--plant",
        metavar="NAME",
        help=f"plant whose protocol to use ({', '.join(available_protocols())}; "
        f"default {DEFAULT_PROTOCOL})",
    )
    source.add_argument("--dbc", metavar="FILE", help="a DBC file instead of a plant's")
    parser.add_argument(
        "--bitrate",
        metavar="B",
        type=_bitrate,
        action="append",
        default=None,
        help="bitrate in bit/s (repeatable; default the DBC's declared one)",
    )
    parser.add_argument(
        "--standard-bitrates",
        action="store_true",
        help="also show 250k, 500k and 1M bit/s",
    )
    parser.add_argument(
        "--secoc",
        action="store_true",
        help="with the plant's authenticated (SecOC-style) layout: signed commands and "
        "sensor sets (docs/secoc.md)",
    )
    return parser


def _bitrate(text: str) -> int:
    multiplier = 1
    lowered = text.strip().lower()
    for suffix, factor in (("k", 1_000), ("m", 1_000_000)):
        if lowered.endswith(suffix):
            lowered, multiplier = lowered[: -len(suffix)], factor
    try:
        value = round(float(lowered) * multiplier)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a bitrate: {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"bitrate must be positive: {text!r}")
    return value


def _kbit(bitrate: int) -> str:
    return f"{bitrate / 1e6:g}M" if bitrate >= 1_000_000 else f"{bitrate / 1e3:g}k"


def format_table(loads: list[BusLoad], title: str) -> str:
    """The table ``hilcan bus-load`` prints: one row per message, then the total."""
    first = loads[0]
    width = max(len("total"), *(len(m.name) for m in first.messages))
    rate_cols = [f"@{_kbit(b.bitrate)}" for b in loads]
    header = (
        f"{'message':<{width}}  {'id':>10}  {'dlc':>3}  {'period_us':>9}  {'frames/s':>9}  "
        f"{'bits/frame':>10}  {'bits/s':>10}" + "".join(f"  {c:>8}" for c in rate_cols)
    )
    lines = [title, header, "-" * len(header)]
    for i, m in enumerate(first.messages):
        shares = "".join(f"  {b.messages[i].load * 100:7.2f}%" for b in loads)
        lines.append(
            f"{m.name:<{width}}  {m.arbitration_id:#010x}  {m.dlc:>3}  {m.period_us:>9}  "
            f"{m.frames_per_s:>9.2f}  {m.bits_per_frame:>10}  {m.bits_per_s:>10.0f}{shares}"
        )
    lines.append("-" * len(header))
    shares = "".join(f"  {b.load * 100:7.2f}%" for b in loads)
    lines.append(
        f"{'total':<{width}}  {'':>10}  {'':>3}  {'':>9}  {first.frames_per_s:>9.2f}  "
        f"{'':>10}  {first.bits_per_s:>10.0f}{shares}"
    )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Print the bus-load table; exit status 0 (a high load is reported, not an error)."""
    protocol = load_protocol(args.dbc if args.dbc else args.plant or DEFAULT_PROTOCOL)
    secoc = ""
    if args.secoc:
        from can_bridge.protocol.secoc import overlay_path, secured_layout

        plain = bus_load(protocol)
        protocol = secured_layout(protocol)
        secured = bus_load(protocol)
        secoc = (
            f"\nauthenticated layout {overlay_path(protocol.name)}: "
            f"+{secured.bits_per_s - plain.bits_per_s:.0f} bit/s over the plain protocol's "
            f"{plain.bits_per_s:.0f} (+{(secured.load - plain.load) * 100:.2f} points "
            f"at {protocol.bitrate} bit/s)"
        )
    bitrates = list(args.bitrate or [protocol.bitrate])
    if args.standard_bitrates:
        bitrates += [b for b in STANDARD_BITRATES if b not in bitrates]
    loads = [bus_load(protocol, b) for b in bitrates]
    data_rate = getattr(protocol, "data_bitrate", None)
    fd = f", CAN FD data phase {data_rate} bit/s (bit-rate switch)" if data_rate else ""
    title = (
        f"protocol {protocol.name} ({protocol.path}); declared bitrate "
        f"{protocol.bitrate} bit/s{fd}; 29-bit data frames, worst-case bit stuffing, "
        f"exact cycle times"
    )
    print(format_table(loads, title) + secoc)
    return 0
