"""The swap to a real machine, on the cross-process bus of these machines (udp_multicast in
a private network namespace): the controller alone against a machine it did not start, and
passive recording of a live bus. The same checks run on SocketCAN vcan0 in the VM test."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from can_bridge.trace import EVENTS_TOPIC, INTERNALS_TOPIC, TraceReader

PY = sys.executable


def in_netns(script: str, cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.fail("unshare and ip (util-linux, iproute2) are needed; .ci/run installs them")
    prologue = "set -e\nip link set lo up multicast on\nip route add 224.0.0.0/4 dev lo\n"
    return subprocess.run(
        ["unshare", "-rn", "bash", "-c", prologue + textwrap.dedent(script)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
    )


@pytest.mark.slow
def test_controller_alone_against_a_replayed_machine(tmp_path: Path) -> None:
    """A run is recorded; then the unchanged controller, configured only by interface and
    channel, runs against the bridge side of that trace played back by another process
    tree (`hilcan replay --lockstep`): it locks on, commands exactly as in the original
    run, and falls to neutral with a fault when the machine goes silent."""
    proc = in_netns(
        f"""
        BUS="--interface udp_multicast"
        {PY} -m hilcan run $BUS --scenario pulsed --duration 4 --no-progress --out run.mcap
        setsid {PY} -m controller $BUS --scenario pulsed --duration 4 --trace ctl.mcap \\
            --sensor-timeout 0.3 --idle-exit 1.5 --ready > ctl.out &
        ctl=$!
        for i in $(seq 300); do grep -q ready ctl.out && break; sleep 0.1; done
        setsid {PY} -m hilcan replay run.mcap --side bridge --lockstep $BUS
        wait $ctl
        """,
        tmp_path,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    original, alone = TraceReader(tmp_path / "run.mcap"), TraceReader(tmp_path / "ctl.mcap")
    _, u_run = original.series(INTERNALS_TOPIC, "u_v")
    _, u_alone = alone.series(INTERNALS_TOPIC, "u_v")
    assert len(u_run) == 1200
    assert np.array_equal(u_alone, u_run)  # the same commands, to the bit
    faults = [
        d["detail"] for _, _, d in alone.messages([EVENTS_TOPIC]) if d["kind"] == "controller_fault"
    ]
    # the fault that matters: the silence after the machine's last cycle
    assert faults[-1] == {"reason": "SENSOR_TIMEOUT", "tick": len(u_run) - 1}, faults
    summary = json.loads(alone.metadata()["controller_summary"]["json"])
    assert summary["neutral_commands"] > 0  # it kept the valves neutral


@pytest.mark.slow
def test_record_a_live_run_passively(tmp_path: Path) -> None:
    """`hilcan record` next to a run: it never sends, decodes what the bridge sent, and
    leaves a complete, readable file when stopped with SIGTERM."""
    proc = in_netns(
        f"""
        BUS="--interface udp_multicast"
        {PY} -m hilcan record $BUS -o rec.mcap > rec.out &
        rec=$!
        for i in $(seq 300); do grep -q recording rec.out && break; sleep 0.1; done
        {PY} -m hilcan run $BUS --scenario pulsed --duration 2 --no-progress --out run.mcap
        sleep 0.5
        kill -TERM $rec
        wait $rec
        """,
        tmp_path,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rec, run = TraceReader(tmp_path / "rec.mcap"), TraceReader(tmp_path / "run.mcap")
    assert rec.metadata()["record_summary"]  # closed properly after SIGTERM
    nodes = {(d["node"], d["direction"]) for _, _, d in rec.messages(["/can/frames"])}
    assert nodes == {("recorder", "rx")}  # it only listened
    for message, signal in (("StickSensors", "Extension"), ("StickPressures", "PressureA")):
        _, sent = run.series(f"/can/decoded/{message}", signal)  # as the controller decoded it
        _, heard = rec.series(f"/can/decoded/{message}", signal)
        assert len(sent) == 600
        assert np.array_equal(heard, sent), message
