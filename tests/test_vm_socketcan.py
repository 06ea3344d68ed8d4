"""Real SocketCAN, inside a small VM (tests/vm/harness.py): vcan setup, `hilcan vcan check`,
python-can across processes on vcan0, and can-utils interop.

The VM boots once for this module and runs tests/vm/guest_socketcan.sh; each of its `step`
lines is one test here. The guest's whole output and the measured figures are printed into
pytest's output (also when everything passes), so CI's log keeps them. Skipped, with the
reason, when this host cannot run the VM; `.ci/vm_deps.sh` installs what it needs.

``HILCAN_VM_STEPS="NAME ..."`` (the guest script's own option) runs only those steps, and
only their tests here count them: ``HILCAN_VM_STEPS="modprobe-vcan setup-vcan paced-vcan"
pytest tests/test_vm_socketcan.py -k "paced or guest_step"``.
"""

from __future__ import annotations

import os
import re
import shlex
from pathlib import Path

import pytest
from vm.harness import (
    VmResult,
    find_vm_host,
    metrics,
    run_in_vm,
    step_output,
    step_results,
)

GUEST_SCRIPT = Path(__file__).parent / "vm" / "guest_socketcan.sh"
STEPS = re.findall(r"^step (\S+) ", GUEST_SCRIPT.read_text(), flags=re.MULTILINE)
SELECTED = os.environ.get("HILCAN_VM_STEPS", "").split()
if SELECTED:
    STEPS = [name for name in STEPS if name in SELECTED]

pytestmark = pytest.mark.slow

_host = find_vm_host()
needs_vm = pytest.mark.skipif(isinstance(_host, str), reason=str(_host))


@pytest.fixture(scope="module")
def guest(request: pytest.FixtureRequest) -> VmResult:
    assert not isinstance(_host, str)
    # software emulation (no KVM here): the guest script takes 10-15 minutes on a quiet
    # 2-core machine, more on a loaded one
    result = run_in_vm(
        f"bash {shlex.quote(str(GUEST_SCRIPT))}",
        host=_host,
        env={"HILCAN_VM_STEPS": " ".join(SELECTED)} if SELECTED else None,
        timeout_s=1800.0,
    )
    capture = request.config.pluginmanager.getplugin("capturemanager")
    with capture.global_and_fixture_disabled():
        print(f"\n----- VM guest output ({GUEST_SCRIPT.name}, kernel {result.kernel}) -----")
        print(result.output)
        print(f"----- end of guest output: exit {result.exit_code} -----")
        found = metrics(result.output)
        print(
            f"VM: boot {result.boot_s:.1f} s, guest script {result.run_s:.1f} s, "
            f"total {result.total_s:.1f} s; "
            + ", ".join(f"{k}={v:g}" for k, v in sorted(found.items()))
        )
    return result


@needs_vm
@pytest.mark.parametrize("name", STEPS)
def test_guest_step(guest: VmResult, name: str) -> None:
    results = step_results(guest.output)
    assert name in results, f"step {name} never reported (guest exit {guest.exit_code})"
    assert results[name], f"step {name} failed:\n{step_output(guest.output, name)}"


@needs_vm
def test_guest_script_exits_zero(guest: VmResult) -> None:
    assert set(step_results(guest.output)) == set(STEPS)
    assert guest.exit_code == 0, guest.output[-2000:]


@needs_vm
def test_frames_exchanged_without_loss(guest: VmResult) -> None:
    for name, frames in (("exchange-1000-frames", 1000), ("burst-10000-frames", 10_000)):
        found = metrics(step_output(guest.output, name))
        assert found.get("frames_received") == frames, (name, found)
        assert found.get("frames_lost") == 0, (name, found)
        assert found.get("frames_corrupt") == 0, (name, found)


@needs_vm
def test_exit_status_and_output_come_back() -> None:
    """The harness carries any command's exit status and output (both streams) out; the
    command runs as root on the VM's kernel, and the VM has no network device but loopback."""
    assert not isinstance(_host, str)
    command = "echo out; echo err >&2; id -u; uname -r; ls /sys/class/net; printf tail; exit 7"
    result = run_in_vm(command, host=_host)
    release = result.kernel.name.removeprefix("vmlinuz-")
    assert result.exit_code == 7, result.console
    assert result.output.splitlines() == ["out", "err", "0", release, "lo", "tail"]


@needs_vm
def test_setup_makes_classic_can_interfaces(guest: VmResult) -> None:
    assert "vcan0: up, mtu 16, txqueuelen 1000" in step_output(guest.output, "setup-vcan")
    assert "vcan0: up, mtu 16 (classic CAN)" in step_output(guest.output, "vcan-check")


# ---- CAN FD: the payload arm on an FD vcan0 (the guest's cosim-payload-fd block) -----------


@needs_vm
def test_payload_arm_runs_on_an_fd_vcan0_and_candump_shows_fd_frames(guest: VmResult) -> None:
    """setup_vcan.sh --fd gives MTU 72, `hilcan vcan check --fd` accepts it, and the payload
    static hold runs as two processes with every frame candump saw a CAN FD one (``##``)."""
    out = step_output(guest.output, "cosim-payload-fd")
    assert "vcan0: up, mtu 72," in out
    assert "CAN FD frames on vcan0: work (mtu 72)" in out
    found = metrics(out)
    cycles = found.get("payload_fd_cycles", 0)
    assert cycles >= 150, found
    assert found.get("payload_fd_frames", 0) >= 3 * cycles, found  # sensors + command each cycle
    assert "vcan0: up, mtu 16," in out  # and back to classic for the steps after


# ---- realtime pacing: can_bridge.pacedbus on vcan0 against the wire model (issue 17) --------


@needs_vm
def test_paced_frames_on_vcan0_arrive_at_the_wire_models_times(guest: VmResult) -> None:
    """tests/vm/pace_probe.py at 20 and 10 kbit/s on the guest's vcan0: every frame arrives
    (kernel receive timestamp) no earlier than its end on the wire model, so vcan0 shows
    the declared bitrate's timing; at the median later only by the floor measured in the
    same run (the same wrapper at 1 Gbit/s, where the model's times are ~0: its p99);
    consecutive frames spaced as the model spaces them; on the wire the model's
    arbitration order, the lower identifier first in every pair that was pending at once.
    The model's frame times are the host's, for the same payloads."""
    from vm.pace_probe import MESSAGES, payload

    from can_bridge.wire import Wire

    found = metrics(step_output(guest.output, "paced-vcan"))
    tolerance = found["pace_tolerance_us"]
    bursts = 40
    contested = 0
    for bitrate in (20_000, 10_000):
        tag = f"pace{bitrate // 1000}k"
        assert found[f"{tag}_missing"] == 0, found
        assert found[f"{tag}_wire_mismatches"] == 0, found
        assert found[f"{tag}_won_on_wire"] == found[f"{tag}_contested_on_wire"], found
        contested += found[f"{tag}_contested_on_wire"]
        wire = Wire(bitrate)
        for name, (arb_id, _) in MESSAGES.items():
            times = sorted(
                wire.duration_ns(wire.bits(arb_id, payload(name, k))) for k in range(bursts)
            )
            assert found[f"{tag}_{name}_wire_p50_us"] == pytest.approx(
                times[(bursts - 1) // 2] / 1e3, abs=0.01
            ), name
            assert found[f"{tag}_{name}_error_min_us"] >= -20.0, (name, found)  # never early
            assert found[f"{tag}_{name}_error_p50_us"] <= tolerance, (name, found)
            model = found[f"{tag}_{name}_model_latency_p50_us"]
            assert abs(found[f"{tag}_{name}_latency_p50_us"] - model) <= tolerance, name
            assert model >= times[0] / 1e3  # at least its own frame time after it was sent
        spacings = [  # the paced node's consecutive frames, in a quarter of the bursts or more
            k.removesuffix("_model_us")
            for k in found
            if k.startswith(f"{tag}_spacing_") and k.endswith("_model_us")
        ]
        assert spacings, found
        for key in spacings:
            assert abs(found[f"{key}_us"] - found[f"{key}_model_us"]) <= tolerance, key
    assert contested >= 1, "no two of the paced node's frames were ever pending at once"


# ---- the raw SocketCAN hot path (can_bridge/rawcan.py; issue 12 item 2) ----------------------


@needs_vm
def test_the_raw_socketcan_bus_loses_nothing_in_a_two_process_ping_pong(
    guest: VmResult,
) -> None:
    """tests/vm/rawcan_probe.py pingpong: 2,000 round trips between two processes on the
    guest's vcan0, python-can's SocketcanBus at both ends, then the raw bus at both ends.
    The ratio of their medians is a figure (``hilcan bench`` measures it where vcan0 exists),
    not a test: under qemu's software emulation one CI run gave ×1.86 where earlier runs gave
    ×0.63 and ×0.73."""
    found = metrics(step_output(guest.output, "raw-socket-ping-pong"))
    for kind in ("python_can", "raw"):
        assert found[f"pingpong_{kind}_lost"] == 0, found
        assert found[f"pingpong_{kind}_p50_us"] > 0, found
    assert found["pingpong_raw_over_python_can_p50"] > 0, found
    assert "hilcan run did not open the raw bus" not in step_output(
        guest.output, "raw-socket-lockstep"
    )
