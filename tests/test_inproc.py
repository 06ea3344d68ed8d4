"""Lockstep in one thread over the in-process bus (:mod:`can_bridge.inproc`): the bus's own
contract, and the same trace as the two-thread run on python-can's ``virtual`` bus for every
shipped scenario it runs; and Ctrl-C on either engine keeps the trace up to the interrupt."""

from __future__ import annotations

import dataclasses
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from can_bridge.inproc import lockstep_pair
from can_bridge.trace import TraceReader
from hilcan import launcher
from hilcan.scenario import list_scenarios, load_scenario, with_overrides

#: Plant time each scenario runs here, s.
SHORT_S = 1.0


def _msg(arb_id: int) -> can.Message:
    return can.Message(arbitration_id=arb_id, data=b"\x01\x02", is_extended_id=True)


def test_a_frame_goes_to_the_other_end_only_in_order() -> None:
    a, b = lockstep_pair()
    try:
        a.send(_msg(1))
        a.send(_msg(2))
        assert a.recv(0.0) is None  # no own echo
        assert [b.recv(0.0).arbitration_id, b.recv(0.0).arbitration_id] == [1, 2]
        assert b.recv(0.0) is None
    finally:
        a.shutdown()
        b.shutdown()


def test_a_receive_with_nothing_queued_runs_the_server_and_takes_its_answer() -> None:
    a, b = lockstep_pair()
    turns: list[int] = []

    def controller() -> None:  # reads what it was sent and answers each frame
        while (msg := b.recv(0.0)) is not None:
            turns.append(msg.arbitration_id)
            b.send(_msg(msg.arbitration_id + 100))

    a.server = controller
    try:
        a.send(_msg(7))
        got = a.recv(1.0)
        assert got is not None
        assert got.arbitration_id == 107
        assert turns == [7]
        # nothing sent: the server runs, has nothing to answer, and the timeout passes
        t0 = time.monotonic()
        assert a.recv(0.05) is None
        assert time.monotonic() - t0 >= 0.045
        assert turns == [7]
    finally:
        a.shutdown()
        b.shutdown()


def test_a_shut_down_end_refuses_to_send_and_its_peer_gets_nothing() -> None:
    a, b = lockstep_pair()
    b.shutdown()
    a.send(_msg(1))  # the peer is gone: dropped, as on a bus nobody listens to
    a.shutdown()
    with pytest.raises(can.CanOperationError):
        a.send(_msg(1))


def test_faults_realtime_and_the_bus_timing_run_in_two_threads() -> None:
    pulsed = load_scenario("pulsed")
    assert launcher.one_thread(pulsed)
    assert not launcher.one_thread(load_scenario("faults_command_loss"))
    assert not launcher.one_thread(with_overrides(pulsed, mode="realtime"))
    timed = dataclasses.replace(pulsed, bus=dataclasses.replace(pulsed.bus, timing="exact"))
    assert not launcher.one_thread(timed)


def _content(path: Path) -> dict[str, list[tuple[int, str]]]:
    """Every message per topic, in order of plant time; a transform's ``timestamp`` (the
    run's wall-clock anchor plus plant time) left out."""
    reader = TraceReader(path)
    out: dict[str, list[tuple[int, str]]] = {}
    for topic, t_ns, message in reader.messages():
        if topic == "/tf":
            message = {k: v for k, v in message.items() if k != "timestamp"}
        out.setdefault(topic, []).append((t_ns, repr(message)))
    return {topic: sorted(items) for topic, items in out.items()}


ONE_THREAD = [n for n in list_scenarios() if launcher.one_thread(load_scenario(n))]


@pytest.mark.slow
@pytest.mark.parametrize("name", ONE_THREAD)
def test_one_thread_records_the_two_thread_runs_trace(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    scenario = with_overrides(load_scenario(name), duration_s=SHORT_S)
    quiet = {"show_progress": False, "say": lambda *_: None}
    one = launcher.run(scenario, out=tmp_path / "one.mcap", **quiet)
    monkeypatch.setattr(launcher, "one_thread", lambda _: False)
    two = launcher.run(scenario, out=tmp_path / "two.mcap", **quiet)
    assert one.bus.startswith("inproc:")
    assert two.bus.startswith("virtual:")
    assert one.bridge["cycles"] == two.bridge["cycles"] == scenario.n_ticks
    assert one.bridge["commands_late"] == two.bridge["commands_late"] == 0
    a, b = _content(one.trace), _content(two.trace)
    assert sorted(a) == sorted(b)
    for topic in a:
        assert a[topic] == b[topic], topic


def _interrupt_run(tmp_path: Path, *flags: str) -> subprocess.CompletedProcess[str]:
    """``hilcan run`` (long) with Ctrl-C once its run has begun (the notice line is out)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "hilcan", "run", "--duration", "600", "--no-progress", *flags],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    assert proc.stderr is not None
    first = proc.stderr.readline()  # the embedded run's notice: the run has started
    time.sleep(1.5)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, first + err)


@pytest.mark.parametrize("flags", [(), ("--fault", "kill_controller_at_s = 500")])
def test_ctrl_c_keeps_the_trace_up_to_the_interrupt(tmp_path: Path, flags: tuple[str, ...]) -> None:
    done = _interrupt_run(tmp_path, *flags)
    assert done.returncode == 130, done.stderr
    assert "interrupted" in done.stderr
    engine = "in one thread" if not flags else "python-can's virtual bus"
    assert engine in done.stderr
    traces = list((tmp_path / "runs").glob("pulsed-*.mcap"))
    assert len(traces) == 1, done.stderr
    assert f"trace up to the interrupt: {traces[0].relative_to(tmp_path)}" in done.stderr
    assert [p.name for p in (tmp_path / "runs").iterdir()] == [traces[0].name]  # no parts left
    truth = TraceReader(traces[0]).topics()["/plant/truth"]
    assert 0 < truth < 600 * 300
