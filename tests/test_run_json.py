"""``hilcan run --json`` prints the JSON alone on stdout (``hilcan run --json | jq`` works):
the notices (no SocketCAN here, the plot written, progress) go to stderr."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hilcan import launcher

ROOT = Path(__file__).parent.parent


def _hilcan(*argv: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    """``python -m hilcan ARGV`` from ``cwd``: this checkout's code, no CAN_* environment,
    HOME moved (so that no can.conf of the machine chooses a bus)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["HOME"] = str(cwd)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    return subprocess.run(
        [sys.executable, "-m", "hilcan", *argv],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_run_json_prints_the_json_alone_on_stdout(tmp_path: Path) -> None:
    proc = _hilcan("run", "--json", "--duration", "0.5", "--plot", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)  # the whole of stdout, nothing before or after
    assert isinstance(summary, dict)
    trace = Path(summary["trace"])
    if not trace.is_absolute():
        trace = tmp_path / trace
    assert trace.is_file()
    assert trace.with_name(f"{trace.stem}-fig8.png").is_file()  # the scenario's preset
    # the notices are still said, on stderr (the embedded one where there is no vcan0)
    if not Path("/sys/class/net/vcan0").exists():
        assert "no SocketCAN vcan0 here" in proc.stderr
    assert "plot:" in proc.stderr


def test_notices_go_to_stderr(capsys: pytest.CaptureFixture[str]) -> None:
    launcher.notice("a notice")
    out, err = capsys.readouterr()
    assert out == ""
    assert err == "a notice\n"
