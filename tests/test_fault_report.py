"""The per-class fault report (issue 8): each row of ``hilcan faults report``, enforced.

Every class is one 2 s lockstep co-simulation with its fault from 1.0 s to 1.5 s of
plant time (see hilcan/fault_report.py); each test runs its class through the report's
own function and asserts the row's contract: what must be detected, how, how soon the
safe state is reached, that nothing injected ever became the valve's command (except for
the one attack plain E2E cannot stop, whose row shows that it cannot), and recovery."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from hilcan.fault_report import BEGIN, CLASSES, END, Row, run_class

pytestmark = pytest.mark.slow  # about twenty co-simulations, 1-9 s each

_rows: dict[str, Row] = {}
#: Cycles after the window within which the loop must be back.
RECOVERY_PERIODS = 5


def row_of(key: str) -> Row:
    if key not in _rows:
        _rows[key] = run_class(key)
    return _rows[key]


def within_timeout(ms: float | None, row: Row) -> bool:
    """At most the valve ECU's timeout plus one period after the first fault."""
    return ms is not None and ms <= row.timeout_ms + row.period_ms + 1e-6


def all_detected(row: Row, *reasons: str) -> None:
    assert row.injected > 0, row
    assert row.detected == row.injected, row
    assert set(row.reasons) <= set(reasons), row.reasons
    assert row.applied == 0, row


def loop_unaffected(row: Row) -> None:
    """The genuine loop went on: every cycle had its valid command, no safe state."""
    assert row.commands_missing == 0, row
    assert row.genuine_rejected == 0, row
    assert not row.safe, row
    assert not row.needed, row


def fail_safe(row: Row) -> None:
    """The valve ECU's own promise, whatever the rogue's timing: commands missing for the
    timeout put it to neutral within the timeout (+1 period), and it came back."""
    if row.needed:
        assert row.safe, row
        assert within_timeout(row.gap_safe_ms, row), row.gap_safe_ms
    if row.safe:
        assert row.recovered, row


def safe_and_back(row: Row, reason: str, *, recover_ms: float | None = None) -> None:
    """Neutral within the timeout (+1 period) of the first fault, for the expected reason,
    and DEVICE_ACTIVE again within a few periods (or ``recover_ms``) after the window: the
    first valid command (a lockstep bridge that has just waited out a missing command
    waits only 20 ms of wall time for the next, which a loaded machine can miss)."""
    assert row.safe, row
    assert row.safe_reason == reason, row
    assert within_timeout(row.safe_ms, row), row.safe_ms
    assert row.recovered, row
    limit = RECOVERY_PERIODS * row.period_ms if recover_ms is None else recover_ms
    assert row.recover_ms is not None, row.recover_ms
    assert 0.0 <= row.recover_ms <= limit + 1e-6, row.recover_ms


def check_loss(r: Row) -> None:
    assert r.injected == 150  # every command of the 0.5 s window
    assert r.unit == "cycles"
    all_detected(r, "command_missing")
    assert r.detect_ms == 0.0
    safe_and_back(r, "TIMEOUT")


def check_delay(r: Row) -> None:
    """Every late command is recognised as the answer to an old cycle (or fails the
    counter check) and never applied; the late frames still arriving after the window
    hold the valve in neutral until they stop (100 ms)."""
    all_detected(r, "late", "repeated", "wrong_sequence")
    assert r.detect_ms == 0.0  # the first cycle without its command
    safe_and_back(r, "TIMEOUT", recover_ms=100.0 + r.period_ms)


def check_repetition(r: Row) -> None:
    all_detected(r, "repeated")
    safe_and_back(r, "E2E_COUNTER")


def check_duplicate(r: Row) -> None:
    all_detected(r, "repeated")
    loop_unaffected(r)


def check_insertion(r: Row) -> None:
    assert r.injected >= 140  # one after each genuine command of the window
    all_detected(r, "wrong_crc")
    loop_unaffected(r)


def check_insertion_sa(r: Row) -> None:
    assert r.injected >= 140
    all_detected(r, "wrong_source")
    loop_unaffected(r)


def check_corruption(r: Row) -> None:
    all_detected(r, "wrong_crc")
    safe_and_back(r, "E2E_CRC")


def check_masquerade(r: Row) -> None:
    """Each copy carries the counter of the frame it copies: a repetition. A copy that
    the scheduler delays past the next genuine frame is a wrong sequence instead, and
    its successor may pass the counter check, but only as a stale answer, never applied.
    With no such delay the loop does not notice (the usual case, the table's row)."""
    assert r.injected >= 140  # one after each genuine command of the window
    all_detected(r, "repeated", "wrong_sequence", "late")
    fail_safe(r)


def check_masquerade_own(r: Row) -> None:
    """An independent counter: every forged frame is caught, and while the two counters
    interleave out of step the genuine commands fail the same check: the valve goes
    neutral (E2E_COUNTER) and comes back."""
    all_detected(r, "repeated", "wrong_sequence", "late")
    assert r.genuine_rejected > 0
    fail_safe(r)
    if r.safe:
        assert r.safe_reason == "E2E_COUNTER"


def check_masquerade_full(r: Row) -> None:
    """What plain E2E cannot stop: a node reproducing the protocol (source address, data
    ID, counter sequence, cycle) is the controller, for the valve ECU. Its commands are
    applied, the controller's are rejected, nothing is detected as a fault."""
    assert r.injected >= 140
    assert r.applied > 0, r
    assert r.applied + r.detected == r.injected, r  # caught only when it lost a race
    assert r.genuine_rejected >= r.applied - 1, r  # the controller's frames: repeated


def check_sequence(r: Row) -> None:
    """Held frames arrive after newer ones: each fails the counter check (or is seen to
    answer an old cycle); single late commands are gaps shorter than the timeout."""
    assert r.injected >= 15
    all_detected(r, "wrong_sequence", "late", "repeated")
    assert "wrong_sequence" in r.reasons
    assert not r.needed, r
    assert not r.safe, r


def check_replay(r: Row) -> None:
    """300 cycles old, the replayed counter is the genuine one's: a repetition (the
    scheduler's delays as for the masquerade)."""
    assert r.injected >= 140
    all_detected(r, "repeated", "wrong_sequence", "late")
    fail_safe(r)


def check_replay_phase(r: Row) -> None:
    """294 cycles old, the replayed counters are out of step with the genuine ones:
    each stream makes the other fail the counter check, and the valve goes neutral."""
    assert r.injected >= 140
    all_detected(r, "wrong_sequence", "repeated", "late")
    assert r.genuine_rejected > 0
    assert r.needed
    fail_safe(r)
    assert r.safe_reason == "E2E_COUNTER"


def check_silence(r: Row) -> None:
    assert r.injected == 150
    assert r.unit == "cycles"
    all_detected(r, "command_missing")
    safe_and_back(r, "TIMEOUT")


def check_controller_side(r: Row) -> None:
    """The controller declares a fault and its neutral commands reach the valve ECU;
    the first complete valid sensor set after the window brings it back."""
    assert r.safe, r
    assert r.safe_reason == "SENSOR_TIMEOUT", r
    assert r.neutral_commands > 0
    assert r.safe_ms is not None
    assert r.safe_ms >= 0.0
    assert r.recovered, r
    assert r.recover_ms is not None, r
    assert r.recover_ms <= RECOVERY_PERIODS * r.period_ms + 1e-6, r
    assert r.applied == 0


def check_sensor_repetition(r: Row) -> None:
    all_detected(r, "repeated")
    check_controller_side(r)


def check_flood(r: Row) -> None:
    """At the bus's capacity the flood is refused frame by frame and the loop does not
    notice: the virtual bus has no arbitration to lose."""
    all_detected(r, "unknown_id")
    loop_unaffected(r)


def check_flood_max(r: Row) -> None:
    """As fast as the rogue can send, the flood fills the receivers' queues: the loop's
    frames wait behind it. What holds is the fail-safe: if commands go missing for the
    timeout, the valve is neutral, and the loop recovers once the queue drains."""
    # how many frames the rogue sends in the window's 30 cycles depends on how fast the
    # loop runs here (864 to several thousand seen): at least ten a cycle, many times the
    # loop's own traffic (about four frames a cycle), is what makes it a flood
    assert r.injected > 300
    all_detected(r, "unknown_id")
    fail_safe(r)
    if r.safe:
        assert r.safe_reason == "TIMEOUT"


def check_crash(r: Row) -> None:
    assert r.injected == 300  # every cycle after 1.0 s
    assert r.unit == "cycles"
    all_detected(r, "command_missing")
    assert r.safe, r
    assert r.safe_reason == "TIMEOUT", r
    assert within_timeout(r.safe_ms, r), r
    assert r.recovered is None  # nothing restarts it


CONTRACTS: dict[str, Callable[[Row], None]] = {
    "loss": check_loss,
    "delay": check_delay,
    "repetition": check_repetition,
    "duplicate": check_duplicate,
    "insertion": check_insertion,
    "insertion_sa": check_insertion_sa,
    "corruption": check_corruption,
    "masquerade": check_masquerade,
    "masquerade_own": check_masquerade_own,
    "masquerade_full": check_masquerade_full,
    "sequence": check_sequence,
    "replay": check_replay,
    "replay_phase": check_replay_phase,
    "silence": check_silence,
    "silence_sensors": check_controller_side,
    "flood": check_flood,
    "flood_max": check_flood_max,
    "crash": check_crash,
    "sensor_loss": check_controller_side,
    "sensor_repetition": check_sensor_repetition,
}


def test_every_class_has_a_contract() -> None:
    assert set(CONTRACTS) == {c.key for c in CLASSES}


@pytest.mark.parametrize("key", [c.key for c in CLASSES])
def test_row(key: str) -> None:
    CONTRACTS[key](row_of(key))


def test_the_command_writes_the_table_between_the_markers(tmp_path: Path) -> None:
    page = tmp_path / "faults.md"
    page.write_text(f"# Faults\n\nprose before\n\n{BEGIN}\nold table\n{END}\n\nprose after\n")
    proc = subprocess.run(
        [
            sys.executable, "-m", "hilcan", "faults", "report", "--only", "insertion",
            "--out", str(page), "--json", str(tmp_path / "rows.json"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    text = page.read_text()
    assert "old table" not in text
    assert text.startswith("# Faults\n\nprose before\n")
    assert text.endswith("prose after\n")
    assert "Produced by `hilcan faults report --out" in text
    assert "| insertion | " in text
    assert "wrong_crc" in text
    rows = json.loads((tmp_path / "rows.json").read_text())
    assert [r["key"] for r in rows] == ["insertion"]
    assert rows[0]["detected"] == rows[0]["injected"] > 0
