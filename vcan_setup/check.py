"""Whether SocketCAN and a CAN interface are usable here, found without changing anything.

``check(name)`` tries an AF_CAN raw socket (and binds it to the interface, which changes
nothing), reads the kernel configuration when the kernel publishes it, and reads the
interface's link type, flags, MTU and queue length from sysfs. ``hilcan vcan check`` prints
the resulting ``Report``; ``vcan_setup/setup_vcan.sh`` is what creates interfaces.
"""

from __future__ import annotations

import errno
import gzip
import platform
import socket
from dataclasses import dataclass, field
from pathlib import Path

#: ``ARPHRD_CAN`` from <linux/if_arp.h>: the link type of every CAN interface (vcan or real).
ARPHRD_CAN = 280
#: ``CAN_MTU`` and ``CANFD_MTU`` from <linux/can.h>: the MTU of a classic / a CAN FD interface.
CAN_MTU = 16
CANFD_MTU = 72
#: ``IFF_UP`` from <linux/if.h>.
IFF_UP = 0x1

SYS_CLASS_NET = Path("/sys/class/net")
SETUP_SCRIPT = Path(__file__).parent / "setup_vcan.sh"

#: What to do on a host without SocketCAN; setup_vcan.sh prints the same lines (a test checks).
NO_SOCKETCAN_ADVICE = """\
instead, without SocketCAN:
  hilcan run                      (the embedded in-process bus; nodes in one process)
  or python-can's udp_multicast, only inside a private network namespace:
  unshare -rn sh -c 'ip link set lo up multicast on && ip route add 224.0.0.0/4 dev lo &&
    hilcan run --interface udp_multicast --channel 239.74.163.2'"""


def kernel_config_paths(release: str | None = None) -> tuple[Path, ...]:
    """Where a kernel publishes its configuration, in the order setup_vcan.sh reads them."""
    return (Path("/proc/config.gz"), Path(f"/boot/config-{release or platform.release()}"))


def read_kernel_config(paths: tuple[Path, ...] | None = None) -> tuple[dict[str, str], Path] | None:
    """The ``CONFIG_*`` options set (``y``/``m``/a value) and the file they came from, or
    ``None`` when the kernel publishes no readable configuration."""
    for path in paths if paths is not None else kernel_config_paths():
        try:
            raw = path.read_bytes()
        except OSError:
            continue
        text = gzip.decompress(raw).decode() if path.suffix == ".gz" else raw.decode()
        return parse_kernel_config(text), path
    return None


def parse_kernel_config(text: str) -> dict[str, str]:
    """``{"CONFIG_CAN": "m", ...}`` for each option set in a kernel .config text."""
    options: dict[str, str] = {}
    for line in text.splitlines():
        key, sep, value = line.strip().partition("=")
        if sep and key.startswith("CONFIG_"):
            options[key] = value
    return options


@dataclass(frozen=True)
class InterfaceState:
    """What sysfs says about one network interface."""

    name: str
    exists: bool
    link_type: int | None = None
    up: bool = False
    mtu: int | None = None
    txqueuelen: int | None = None

    @property
    def is_can(self) -> bool:
        return self.link_type == ARPHRD_CAN

    def describe(self) -> str:
        if not self.exists:
            return f"{self.name} does not exist"
        if not self.is_can:
            return f"{self.name} is not a CAN interface (link type {self.link_type}, CAN is 280)"
        kind = {CAN_MTU: "classic CAN", CANFD_MTU: "CAN FD"}.get(self.mtu or 0, "unexpected")
        state = "up" if self.up else "down"
        return f"{self.name}: {state}, mtu {self.mtu} ({kind}), txqueuelen {self.txqueuelen}"


def interface_state(name: str, sys_class_net: Path = SYS_CLASS_NET) -> InterfaceState:
    """Read ``name``'s link type, flags, MTU and queue length from ``sys_class_net/name``."""
    base = sys_class_net / name
    if not base.is_dir():
        return InterfaceState(name=name, exists=False)

    def number(attribute: str) -> int | None:
        try:
            return int((base / attribute).read_text().strip(), 0)
        except (OSError, ValueError):
            return None

    flags = number("flags")
    return InterfaceState(
        name=name,
        exists=True,
        link_type=number("type"),
        up=flags is not None and bool(flags & IFF_UP),
        mtu=number("mtu"),
        txqueuelen=number("tx_queue_len"),
    )


def try_can_socket(bind_to: str | None = None, *, fd: bool = False) -> OSError | None:
    """Open (and optionally bind) an AF_CAN raw socket, with CAN FD frames enabled
    (``CAN_RAW_FD_FRAMES``) when ``fd``; the error, or ``None`` when it works."""
    family = getattr(socket, "AF_CAN", None)
    if family is None:
        return OSError(errno.EAFNOSUPPORT, "this Python has no socket.AF_CAN (not Linux?)")
    try:
        with socket.socket(family, socket.SOCK_RAW, socket.CAN_RAW) as sock:
            if fd:
                sock.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FD_FRAMES, 1)
            if bind_to is not None:
                sock.bind((bind_to,))
    except OSError as exc:
        return exc
    return None


@dataclass
class Report:
    """The outcome of ``check``: each finding as a line, and whether the interface is usable."""

    name: str
    usable: bool = False
    lines: list[str] = field(default_factory=list)
    advice: str = ""

    def text(self) -> str:
        verdict = f"{self.name}: usable" if self.usable else f"{self.name}: NOT usable"
        parts = [*self.lines, verdict]
        if self.advice:
            parts.append(self.advice)
        return "\n".join(parts)


def check(name: str = "vcan0", sys_class_net: Path = SYS_CLASS_NET, *, fd: bool = False) -> Report:
    """Whether SocketCAN works here and ``name`` is an up CAN interface; changes nothing.

    With ``fd`` the interface must also carry CAN FD frames (up to 64 data bytes): MTU 72
    (``CANFD_MTU``), and a raw socket bound to it with ``CAN_RAW_FD_FRAMES`` enabled; an
    interface at MTU 16 carries classic frames only (a CAN FD protocol cannot run on it).
    """
    report = Report(name=name)
    config = read_kernel_config()
    socket_error = try_can_socket()
    if socket_error is not None:
        report.lines.append(f"AF_CAN socket: fails ({socket_error.strerror or socket_error})")
        if config is not None and "CONFIG_CAN" not in config[0]:
            report.lines.append(
                f"no CAN in this kernel: CONFIG_CAN is not set "
                f"({config[1]}, kernel {platform.release()})"
            )
        elif socket_error.errno == errno.EAFNOSUPPORT:
            report.lines.append(
                f"no CAN in this kernel: AF_CAN is not supported (kernel {platform.release()})"
            )
        report.advice = NO_SOCKETCAN_ADVICE
        return report
    report.lines.append("AF_CAN socket: works")

    state = interface_state(name, sys_class_net)
    report.lines.append(state.describe())
    if not state.exists:
        report.lines.append(f"create it: sudo {SETUP_SCRIPT} {name}")
        return report
    if not state.is_can:
        return report
    if not state.up:
        report.lines.append(
            f"raise it: sudo ip link set up {name}  (or sudo {SETUP_SCRIPT} {name})"
        )
        return report
    bind_error = try_can_socket(bind_to=name)
    if bind_error is not None:
        report.lines.append(f"bind to {name}: fails ({bind_error.strerror or bind_error})")
        return report
    report.lines.append(f"bind to {name}: works")
    if fd:
        if state.mtu != CANFD_MTU:
            report.lines.append(
                f"CAN FD: no, mtu {state.mtu} carries classic frames only; make it CAN FD: "
                f"sudo {SETUP_SCRIPT} --fd {name}"
            )
            return report
        fd_error = try_can_socket(bind_to=name, fd=True)
        if fd_error is not None:
            report.lines.append(f"CAN FD frames on {name}: fail ({fd_error.strerror or fd_error})")
            return report
        report.lines.append(f"CAN FD frames on {name}: work (mtu {CANFD_MTU})")
    report.usable = True
    return report
