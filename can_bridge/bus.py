"""Open CAN buses from python-can configuration only.

A bus is named by python-can's own configuration: ``interface``, ``channel``
and ``bitrate`` (from command-line flags), else the ``CAN_INTERFACE`` /
``CAN_CHANNEL`` / ``CAN_BITRATE`` environment, else a ``can.conf`` file and
its ``[context]`` sections — whatever ``can.util.load_config`` resolves. No
node knows whether a simulated or a real machine is on the other end.
"""

from __future__ import annotations

import argparse
import configparser
import logging
import os
import signal
import socket
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can

from hilcan.errors import BusError

if TYPE_CHECKING:
    from can_bridge.trace import TraceWriter

log = logging.getLogger(__name__)

#: The in-process bus of the embedded default (python-can ``virtual``).
EMBEDDED = {"interface": "virtual", "channel": "hilcan"}
#: What to do when python-can's configuration names no interface.
_NO_INTERFACE = (
    "pass --interface/--channel, set CAN_INTERFACE and CAN_CHANNEL, or write a "
    "~/can.conf (python-can configuration)"
)
#: IPv4 multicast group for ``udp_multicast`` (python-can's IPv4 default group).
UDP_MULTICAST_GROUP = "239.74.163.2"


@dataclass(frozen=True)
class BusConfig:
    """What to pass to ``can.Bus``; ``None`` fields are left to python-can's
    configuration (environment, can.conf, context)."""

    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    context: str | None = None

    def kwargs(self) -> dict[str, object]:
        kw: dict[str, object] = {}
        if self.interface:
            kw["interface"] = self.interface
        if self.channel:
            kw["channel"] = self.channel
        if self.bitrate:
            kw["bitrate"] = self.bitrate
        if self.context:
            kw["context"] = self.context
        return kw

    def resolved(self) -> dict[str, object]:
        """The configuration python-can will use, after env and config files."""
        try:
            cfg = can.util.load_config(config=self.kwargs(), context=self.context)
        except configparser.Error as exc:  # a malformed can.conf: name its file and line
            raise BusError(_config_file_problem(exc)) from exc
        except UnicodeDecodeError as exc:
            files = [f for f in map(os.path.expanduser, can.util.CONFIG_FILES) if os.path.isfile(f)]
            raise BusError(
                f"{', '.join(files) or 'can.conf'}: python-can configuration is not text: {exc}"
            ) from exc
        except (can.CanInterfaceNotImplementedError, ValueError) as exc:
            if not self.interface and str(exc).endswith('"None"'):
                section = f" (no [{self.context}] section names one)" if self.context else ""
                raise BusError(f"no CAN interface configured{section}: {_NO_INTERFACE}") from exc
            given = self.kwargs() or "from CAN_INTERFACE/CAN_CHANNEL or can.conf"
            raise BusError(f"bus configuration {given}: {exc}") from exc
        if cfg.get("interface") == "udp_multicast" and not cfg.get("channel"):
            cfg["channel"] = UDP_MULTICAST_GROUP
        return dict(cfg)

    def describe(self) -> str:
        try:
            cfg = self.resolved()
        except BusError:
            cfg = self.kwargs()
        return f"{cfg.get('interface', '?')}:{cfg.get('channel', '?')}"


def _config_file_problem(exc: configparser.Error) -> str:
    """``FILE:LINE: what`` for a can.conf that configparser cannot read."""
    source = getattr(exc, "source", None) or "can.conf"
    errors = getattr(exc, "errors", None)  # ParsingError: [(line, text), ...]
    if errors:
        return f"{source}:{errors[0][0]}: python-can configuration: cannot parse {errors[0][1]}"
    line = getattr(exc, "lineno", None)
    what = str(exc).splitlines()[0]
    return f"{source}:{line}: python-can configuration: {what}" if line else f"{source}: {what}"


def socketcan_interface_exists(name: str) -> bool:
    """Whether the kernel has a network interface ``name`` (e.g. vcan0)."""
    return Path("/sys/class/net", name).exists()


def default_config() -> BusConfig:
    """The bus ``hilcan run`` uses when none is configured: SocketCAN vcan0 when
    it exists, else the embedded in-process bus."""
    if os.environ.get("CAN_INTERFACE"):
        return BusConfig()
    if socketcan_interface_exists("vcan0"):
        return BusConfig(interface="socketcan", channel="vcan0")
    return BusConfig(**EMBEDDED)


#: Environment switch: ``0`` keeps python-can's own SocketCAN bus on the hot path.
RAW_SOCKETCAN_ENV = "HILCAN_RAW_SOCKETCAN"


def raw_socketcan_wanted(raw_socketcan: bool | None = None) -> bool:
    """Whether ``open_bus`` wraps a SocketCAN bus in :class:`~can_bridge.rawcan.RawSocketcanBus`:
    ``raw_socketcan`` when given, else unless ``HILCAN_RAW_SOCKETCAN`` is ``0``/``no``/``off``."""
    if raw_socketcan is not None:
        return raw_socketcan
    return os.environ.get(RAW_SOCKETCAN_ENV, "1").strip().lower() not in ("0", "no", "off", "false")


#: Environment switch: ``0`` keeps python-can's own udp_multicast bus on the hot path.
RAW_UDP_ENV = "HILCAN_RAW_UDP"


def raw_udp_wanted(raw_udp: bool | None = None) -> bool:
    """Whether ``open_bus`` wraps a udp_multicast bus in
    :class:`~can_bridge.rawudp.RawUdpMulticastBus`: ``raw_udp`` when given, else unless
    ``HILCAN_RAW_UDP`` is ``0``/``no``/``off``."""
    if raw_udp is not None:
        return raw_udp
    return os.environ.get(RAW_UDP_ENV, "1").strip().lower() not in ("0", "no", "off", "false")


def open_bus(
    config: BusConfig,
    *,
    receive_own_messages: bool = False,
    fd: bool = False,
    raw_socketcan: bool | None = None,
    raw_udp: bool | None = None,
) -> can.BusABC:
    """Open a bus; any failure is a BusError that says which bus and what to try.

    ``fd=True`` (a CAN FD protocol) opens ``socketcan`` and ``udp_multicast`` with CAN FD
    frames enabled (python-can's ``fd``); python-can's ``virtual`` bus carries them anyway.

    python-can opens and configures every bus. A ``socketcan`` bus then comes back wrapped
    in :class:`~can_bridge.rawcan.RawSocketcanBus`, which sends and receives on python-can's
    socket directly (non-blocking, batched receive, no select per send), unless
    ``raw_socketcan=False`` or ``HILCAN_RAW_SOCKETCAN=0`` (see :func:`raw_socketcan_wanted`).
    A ``udp_multicast`` bus likewise comes back in
    :class:`~can_bridge.rawudp.RawUdpMulticastBus` (python-can's wire format on its socket,
    a short poll before each wait), unless ``raw_udp=False`` or ``HILCAN_RAW_UDP=0``.
    """
    cfg = config.resolved()
    if not cfg.get("interface"):
        raise BusError(f"no CAN interface configured: {_NO_INTERFACE}")
    kwargs = dict(cfg)
    if kwargs.get("interface") in ("udp_multicast", "socketcan") and fd:
        kwargs["fd"] = True
    if kwargs.get("interface") == "udp_multicast":
        kwargs.setdefault("fd", False)
    if receive_own_messages:
        kwargs["receive_own_messages"] = True
    try:
        bus = can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        hint = ""
        if kwargs.get("interface") == "socketcan":
            hint = (
                " (is the interface up? see vcan_setup/setup_vcan.sh, or run on the embedded bus)"
            )
        raise BusError(
            f"cannot open CAN bus {kwargs.get('interface')}:{kwargs.get('channel')}: {exc}{hint}"
        ) from exc
    raw = False
    if kwargs.get("interface") == "socketcan":
        _size_receive_buffer(bus)
        if raw_socketcan_wanted(raw_socketcan) and hasattr(bus, "socket"):
            from can_bridge.rawcan import RawSocketcanBus

            bus, raw = RawSocketcanBus(bus), True
    wrap_udp = kwargs.get("interface") == "udp_multicast" and raw_udp_wanted(raw_udp)
    if wrap_udp and hasattr(bus, "_multicast"):
        from can_bridge.rawudp import RawUdpMulticastBus

        bus, raw = RawUdpMulticastBus(bus), True
    log.info(
        "opened CAN bus %s:%s%s",
        kwargs.get("interface"),
        kwargs.get("channel"),
        " (raw socket on the hot path)" if raw else "",
    )
    return bus


#: Receive buffer asked for on SocketCAN: vcan drops frames when a socket's buffer
#: fills (the default ~212 KB overflowed in a 10,000-frame burst, DESIGN).
RECEIVE_BUFFER_BYTES = 16 * 1024 * 1024
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)


def _size_receive_buffer(bus: can.BusABC, size: int = RECEIVE_BUFFER_BYTES) -> int:
    """Enlarge the socket's receive buffer: SO_RCVBUFFORCE as root (beyond
    rmem_max), else SO_RCVBUF up to the kernel's limit. Returns the size granted."""
    sock = getattr(bus, "socket", None)
    if sock is None:
        return 0
    for option in (_SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, size)
            break
        except OSError:
            continue
    granted = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    log.info("SocketCAN receive buffer: %d bytes", granted)
    return granted


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The python-can bus flags every node and ``hilcan run`` take."""
    g = parser.add_argument_group(
        "CAN bus (python-can configuration; else CAN_INTERFACE/CAN_CHANNEL or can.conf)"
    )
    g.add_argument(
        "-i", "--interface", help="python-can interface: socketcan, virtual, udp_multicast, ..."
    )
    g.add_argument("-c", "--channel", help="channel, e.g. vcan0, can0")
    g.add_argument("-b", "--bitrate", type=int, help="bitrate in bit/s (real buses)")
    g.add_argument("--context", help="section of can.conf to use")


def config_from_args(args: argparse.Namespace) -> BusConfig:
    return BusConfig(
        interface=args.interface, channel=args.channel, bitrate=args.bitrate, context=args.context
    )


def stop_on_sigterm(say_ready: bool) -> Callable[[Any], None]:
    """A node CLI's ``on_ready`` callback: it keeps the node it is given, prints
    ``ready`` when ``say_ready`` (the launcher waits for that line), and from then
    on SIGTERM stops the node, which finishes its trace."""
    nodes: list[Any] = []

    def on_signal(signum: int, frame: object) -> None:
        for node in nodes:
            node.stop()

    def on_ready(node: Any) -> None:
        nodes.append(node)
        if say_ready:
            print("ready", flush=True)

    signal.signal(signal.SIGTERM, on_signal)
    return on_ready


def close_node_io(
    trace: TraceWriter | None, node_bus: can.BusABC, bus: can.BusABC, owns_bus: bool
) -> None:
    """A node's teardown: close its trace, then shut down the bus it used (a fault
    wrapper closes the bus it wraps when that one is owned)."""
    if trace is not None:
        trace.close()
    if node_bus is not bus:
        node_bus.shutdown()
    elif owns_bus:
        bus.shutdown()
