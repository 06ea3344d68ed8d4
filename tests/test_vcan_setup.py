"""vcan_setup on this host: setup_vcan.sh and `hilcan vcan check` say why SocketCAN is not
usable and what to do instead; the sysfs and kernel-config readers on made-up trees.

Where SocketCAN is usable, the no-CAN tests are skipped; tests/test_vm_socketcan.py runs both
tools on a kernel that has CAN.
"""

from __future__ import annotations

import gzip
import os
import subprocess
import sys
from pathlib import Path

import pytest

import vcan_setup.check as vcan_check
from vcan_setup.check import (
    NO_SOCKETCAN_ADVICE,
    InterfaceState,
    check,
    interface_state,
    parse_kernel_config,
    read_kernel_config,
    try_can_socket,
)

SETUP = Path(__file__).parent.parent / "vcan_setup" / "setup_vcan.sh"
no_can_here = pytest.mark.skipif(
    try_can_socket() is None, reason="this kernel has SocketCAN (the VM test covers it)"
)


def run_setup(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(SETUP), *args], capture_output=True, text=True, timeout=60)


def run_check(*args: str) -> subprocess.CompletedProcess[str]:
    command = [sys.executable, "-m", "hilcan", "vcan", "check", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=60)


def test_setup_script_is_valid_bash() -> None:
    assert subprocess.run(["bash", "-n", str(SETUP)]).returncode == 0
    assert os.access(SETUP, os.X_OK)


@no_can_here
def test_setup_says_no_can_in_this_kernel_and_what_to_do() -> None:
    result = run_setup("vcan0")
    assert result.returncode in (3, 4), result.stderr
    assert "setup_vcan: no CAN in this kernel" in result.stderr
    assert NO_SOCKETCAN_ADVICE in result.stderr  # the same advice as `hilcan vcan check`
    assert result.stdout == ""


@no_can_here
def test_setup_names_the_kernel_option_when_the_kernel_publishes_its_config() -> None:
    config = read_kernel_config()
    if config is None:
        pytest.skip("this kernel publishes no configuration")
    result = run_setup()
    assert f"CONFIG_CAN is not set ({config[1]}" in result.stderr


def test_setup_rejects_bad_arguments() -> None:
    result = run_setup("not an interface")
    assert result.returncode == 2
    assert "not an interface name" in result.stderr
    result = run_setup("-q", "many")
    assert result.returncode == 2
    assert "txqueuelen must be a number" in result.stderr


@no_can_here
def test_vcan_check_says_no_can_and_exits_nonzero() -> None:
    result = run_check()
    assert result.returncode == 1
    lines = result.stdout.splitlines()
    assert lines[0].startswith("AF_CAN socket: fails (")
    assert "no CAN in this kernel" in lines[1]
    assert "vcan0: NOT usable" in lines
    assert result.stdout.rstrip("\n").endswith(NO_SOCKETCAN_ADVICE)


@no_can_here
def test_vcan_check_names_the_interface_asked_for() -> None:
    result = run_check("can0")
    assert result.returncode == 1
    assert "can0: NOT usable" in result.stdout.splitlines()


def fake_interface(root: Path, name: str, *, link_type: int, flags: int, mtu: int) -> None:
    base = root / name
    base.mkdir(parents=True)
    for attribute, value in (("type", link_type), ("flags", hex(flags)), ("mtu", mtu)):
        (base / attribute).write_text(f"{value}\n")
    (base / "tx_queue_len").write_text("1000\n")


def test_interface_state_reads_sysfs(tmp_path: Path) -> None:
    fake_interface(tmp_path, "vcan0", link_type=280, flags=0x41, mtu=16)
    fake_interface(tmp_path, "vcan1", link_type=280, flags=0x40, mtu=72)
    fake_interface(tmp_path, "eth0", link_type=1, flags=0x1003, mtu=1500)

    up = interface_state("vcan0", tmp_path)
    assert up == InterfaceState("vcan0", True, 280, True, 16, 1000)
    assert up.describe() == "vcan0: up, mtu 16 (classic CAN), txqueuelen 1000"
    assert interface_state("vcan1", tmp_path).describe() == (
        "vcan1: down, mtu 72 (CAN FD), txqueuelen 1000"
    )
    eth = interface_state("eth0", tmp_path)
    assert not eth.is_can
    assert eth.describe() == "eth0 is not a CAN interface (link type 1, CAN is 280)"
    assert interface_state("vcan9", tmp_path).describe() == "vcan9 does not exist"


def test_kernel_config_parsing(tmp_path: Path) -> None:
    text = "CONFIG_NET=y\n# CONFIG_CAN is not set\nCONFIG_CAN_VCAN=m\nCONFIG_HZ=250\n"
    assert parse_kernel_config(text) == {
        "CONFIG_NET": "y",
        "CONFIG_CAN_VCAN": "m",
        "CONFIG_HZ": "250",
    }
    gz = tmp_path / "config.gz"
    gz.write_bytes(gzip.compress(b"CONFIG_CAN=m\n"))
    plain = tmp_path / "config-6.1.0"
    plain.write_text("CONFIG_CAN=y\n")
    assert read_kernel_config((tmp_path / "absent", gz, plain)) == ({"CONFIG_CAN": "m"}, gz)
    assert read_kernel_config((plain,)) == ({"CONFIG_CAN": "y"}, plain)
    assert read_kernel_config((tmp_path / "absent",)) is None


@no_can_here
def test_check_changes_nothing_and_reports_every_finding() -> None:
    before = sorted(os.listdir("/sys/class/net"))
    report = check("vcan0")
    assert not report.usable
    assert report.advice == NO_SOCKETCAN_ADVICE
    assert sorted(os.listdir("/sys/class/net")) == before


def test_check_fd_needs_mtu_72(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``hilcan vcan check --fd``: an up CAN interface at MTU 16 carries classic frames only
    and is refused with the command that makes it CAN FD; at MTU 72 it is usable. (The
    sockets are the VM test's part: this host has no AF_CAN, so here they are taken as
    working and only the sysfs reading and the verdict are tested.)"""
    fake_interface(tmp_path, "vcan0", link_type=280, flags=0x41, mtu=16)
    fake_interface(tmp_path, "vcan1", link_type=280, flags=0x41, mtu=72)
    opened: list[tuple[str | None, bool]] = []

    def works(bind_to: str | None = None, *, fd: bool = False) -> None:
        opened.append((bind_to, fd))

    monkeypatch.setattr(vcan_check, "try_can_socket", works)
    classic = vcan_check.check("vcan0", tmp_path, fd=True)
    assert not classic.usable
    assert f"sudo {vcan_check.SETUP_SCRIPT} --fd vcan0" in classic.text()
    assert vcan_check.check("vcan0", tmp_path).usable  # classic frames: fine
    fd = vcan_check.check("vcan1", tmp_path, fd=True)
    assert fd.usable, fd.text()
    assert "CAN FD frames on vcan1: work (mtu 72)" in fd.text()
    assert ("vcan1", True) in opened
