"""``hilcan vcan check [NAME]``: is SocketCAN usable here, and is NAME an up CAN interface?

Changes nothing: creating interfaces is ``vcan_setup/setup_vcan.sh``'s job (as root).
"""

from __future__ import annotations

import argparse

from vcan_setup.check import check


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``vcan`` (with its ``check`` action) and return its parser."""
    parser = subparsers.add_parser(
        "vcan",
        help="check SocketCAN and a vcan/can interface",
        description=(
            "Check whether AF_CAN sockets work in this kernel and whether an interface exists, "
            "is a CAN interface, is up and can be bound to; print its MTU (16 = classic CAN, "
            "72 = CAN FD). Changes nothing; vcan_setup/setup_vcan.sh creates interfaces."
        ),
    )
    actions = parser.add_subparsers(dest="vcan_action", metavar="ACTION", required=True)
    check_parser = actions.add_parser(
        "check",
        help="report whether SocketCAN and the interface are usable (exit 0 only when so)",
    )
    check_parser.add_argument(
        "name", nargs="?", default="vcan0", help="interface name (default vcan0)"
    )
    check_parser.add_argument(
        "--fd",
        action="store_true",
        help="also require CAN FD frames (mtu 72; setup_vcan.sh --fd makes one)",
    )
    return parser


def run(args: argparse.Namespace) -> int:
    """Print the report; exit 0 only when the interface is usable, else 1."""
    report = check(args.name, fd=args.fd)
    print(report.text())
    return 0 if report.usable else 1
