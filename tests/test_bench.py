"""`hilcan bench --quick` runs and writes valid JSON (figures are for bench/, not tests)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.slow
def test_bench_quick_runs_and_writes_json(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "hilcan", "bench", "--quick", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    data = json.loads((tmp_path / "bench.json").read_text())
    assert data["quick"] is True
    for key in (
        "fmu_step",
        "loop_cycles_per_s",
        "hot_path_us",
        "recording",
        "realtime",
        "bus_load",
        "growth",
        "machine",
    ):
        assert key in data, key
    assert data["loop_cycles_per_s"]["a_direct_calls"] > 0
    assert "== lockstep closed loop" in proc.stdout
