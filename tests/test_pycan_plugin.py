"""python-can reads and writes hilcan MCAP traces: can.Logger/LogReader, can.logger, can.player."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import can
import pytest

from can_bridge.bus import BusConfig
from can_bridge.trace import FRAMES_TOPIC, TraceReader
from can_bridge.trace.pycan import McapReader, McapWriter
from hilcan import launcher
from hilcan.scenario import load_scenario, with_overrides

FRAMES = [
    can.Message(timestamp=1.0 + 0.001 * k, arbitration_id=0x18FF0100 + k, data=bytes([k, 1, 2]))
    for k in range(20)
]


@pytest.fixture(scope="module")
def run_trace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pycan") / "pulsed.mcap"
    sc = with_overrides(load_scenario("pulsed"), duration_s=1.0)
    launcher.run(sc, BusConfig(interface="virtual"), out, show_progress=False, say=lambda *a: None)
    return out


def test_entry_points_register_mcap() -> None:
    from can.io import logger, player

    logger._update_writer_plugins()
    player._update_reader_plugins()
    assert logger.MESSAGE_WRITERS[".mcap"] is McapWriter
    assert player.MESSAGE_READERS[".mcap"] is McapReader


def test_logger_and_logreader_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    with can.Logger(path) as writer:
        assert isinstance(writer, McapWriter)
        for msg in FRAMES:
            writer(msg)
    back = list(can.LogReader(path))
    assert len(back) == len(FRAMES)
    for a, b in zip(FRAMES, back, strict=True):
        assert a.equals(b, timestamp_delta=1e-9, check_channel=False, check_direction=False)
    assert TraceReader(path).topics() == {FRAMES_TOPIC: len(FRAMES)}


def test_reader_yields_each_bus_frame_of_a_run_once(run_trace: Path) -> None:
    frames = list(can.LogReader(run_trace))
    nodes = {(m.channel, m.is_rx) for m in frames}
    assert nodes == {("bridge", False), ("controller", False)}  # the senders' tx frames
    bridge = list(McapReader(run_trace, node="bridge"))
    rx = list(McapReader(run_trace, direction="rx", node="controller"))
    assert [m.data for m in bridge] == [m.data for m in rx]  # what the controller received
    assert len(frames) == len(bridge) + len(list(McapReader(run_trace, node="controller")))


_LOGGER = """
import os, signal, sys, threading, time, runpy
import can
# a shell that starts a job in the background without job control ignores SIGINT in it,
# and Python then leaves SIGINT ignored: put back the handler that raises KeyboardInterrupt
signal.signal(signal.SIGINT, signal.default_int_handler)
path, channel = sys.argv[1], sys.argv[2]
def feed():
    # can.logger opens the bus, then the writer (our plugin, imported then), then loops:
    # wait for the writer's file, so that the SIGINT cannot land while it is being set up
    from can.interfaces import virtual
    def ready():
        return channel in virtual.channels and os.path.exists(path) and os.path.getsize(path) > 0
    while not ready():
        time.sleep(0.01)
    time.sleep(0.2)
    with can.Bus(interface="virtual", channel=channel) as bus:
        for k in range(25):
            bus.send(can.Message(arbitration_id=0x18FF0100 + k, data=bytes([k, 7])))
    time.sleep(1.0)
    os.kill(os.getpid(), signal.SIGINT)
threading.Thread(target=feed, daemon=True).start()
sys.argv = ["can.logger", "-i", "virtual", "-c", channel, "-f", path]
runpy.run_module("can.logger", run_name="__main__")
"""

_PLAYER = """
import json, sys, threading, runpy
import can
path, channel = sys.argv[1], sys.argv[2]
got = []
bus = can.Bus(interface="virtual", channel=channel)
sys.argv = ["can.player", "-i", "virtual", "-c", channel, *sys.argv[3:], path]
try:
    runpy.run_module("can.player", run_name="__main__")
finally:
    while (m := bus.recv(0.1)) is not None:
        got.append([m.arbitration_id, list(m.data)])
    bus.shutdown()
print("FRAMES=" + json.dumps(got))
"""


def _script(code: str, *argv: str | Path) -> str:
    done = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code), *map(str, argv)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_can_logger_then_can_player_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "logged.mcap"
    _script(_LOGGER, path, "pycan-logger")
    frames = list(can.LogReader(path))
    assert [m.arbitration_id for m in frames] == [0x18FF0100 + k for k in range(25)]
    out = _script(_PLAYER, path, "pycan-player")
    got = json.loads(out.split("FRAMES=", 1)[1])
    assert got == [[0x18FF0100 + k, [k, 7]] for k in range(25)]


def test_can_player_plays_one_side_of_a_run(run_trace: Path) -> None:
    out = _script(_PLAYER, run_trace, "pycan-run", "--node=bridge", "--direction=tx")
    got = json.loads(out.split("FRAMES=", 1)[1])
    want = [[m.arbitration_id, list(m.data)] for m in McapReader(run_trace, node="bridge")]
    assert got == want
    done = subprocess.run(
        [sys.executable, "-m", "can.player", "-i", "virtual", str(run_trace)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
