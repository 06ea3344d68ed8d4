"""Bad input gets one clear error and a non-zero exit (issue 8 item 4).

For each input kind a user hands hilcan — a DBC, a scenario, a mapping, the python-can bus
configuration, an FMU, a trace — a malformed file is written to ``tmp_path`` and the real
command line is driven with it: in process through ``hilcan.cli.main`` (and
``controller.__main__.main``), and once per kind through the installed entry point
(``python -m hilcan`` / ``-m controller``) so that what a user sees on stderr is checked as a
whole. Each error names the file, and the line where the format has lines (DBC, TOML,
can.conf, modelDescription.xml) or the frame (trace). An FMU that fails mid-run leaves a
readable trace with every frame up to the failure and the failure itself.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import plain_mcap
import pytest
from mcap.reader import make_reader

import can_bridge.mapping
from can_bridge.mapping import mapping_path
from can_bridge.protocol.codec import protocol_path
from can_bridge.trace import FRAMES_TOPIC, TraceWriter
from controller import __main__ as controller_main
from hilcan import cli
from plant_fmu import fmu_path

DBC = protocol_path("stick_cylinder")
FMU = fmu_path("stick_cylinder")
MAPPING = mapping_path("stick_cylinder")
#: A SocketCAN interface no machine has (this kernel has no CAN at all: EAFNOSUPPORT; a
#: kernel with CAN answers ENODEV): the bus cannot be opened either way.
NO_SUCH_CHANNEL = "hilcanbad0"
#: Bytes no text decoder accepts (0x81, 0x8d are undefined in cp1252, 0xff is never UTF-8).
BINARY = b"\x81\x8d\xff\x00\x9d" * 40

#: A scenario whose plant blows up mid-run: explicit RK4 with 10 ms sub-steps against a rope
#: of 1e10 N/m the cylinder already touches (every value within plant.toml's min/max), so the
#: FMU's own check — a non-finite state — makes fmi2DoStep return fmi2Error after ~0.26 s.
BLOW_UP = """\
[run]
plant = "stick_cylinder"
duration_s = 1.0
[plant]
solver_max_step_s = 0.01
rope_contact_m = 0.1
rope_stiffness_N_m = 1.0e10
[trajectory]
kind = "constant"
value_m = 0.2
"""


# --------------------------------------------------------------------------- helpers


def one_error(rc: int, err: str) -> str:
    """Assert a non-zero exit with exactly one error and no traceback; return stderr."""
    assert rc != 0, err
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert sum(line.startswith("error:") for line in lines) == 1, err
    assert not [ln for ln in lines if ln.startswith(("ERROR", "CRITICAL", "WARNING"))], err
    return err.strip()


def hilcan(capsys: pytest.CaptureFixture[str], *argv: str | Path) -> str:
    """``hilcan ARGV`` in process; its one error."""
    rc = cli.main([str(a) for a in argv])
    return one_error(rc, capsys.readouterr().err)


def controller(capsys: pytest.CaptureFixture[str], *argv: str | Path) -> str:
    """``hilcan-controller ARGV`` in process; its one error."""
    rc = controller_main.main([str(a) for a in argv])
    return one_error(rc, capsys.readouterr().err)


def entry_point(
    module: str, *argv: str | Path, cwd: Path, home: Path | None = None
) -> subprocess.CompletedProcess[str]:
    """``python -m MODULE ARGV`` with no CAN_* environment (HOME moved when given)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    if home is not None:
        env["HOME"] = str(home)
    return subprocess.run(
        [sys.executable, "-m", module, *map(str, argv)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.fixture(autouse=True)
def no_can_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """No CAN_* variable and no ~/can.conf of the host leaks into a test."""
    for name in list(os.environ):
        if name.startswith("CAN_"):
            monkeypatch.delenv(name)
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))


def line_of(text: str, start: str) -> int:
    """1-based number of the first line of ``text`` that starts with ``start``."""
    return next(n for n, ln in enumerate(text.splitlines(), 1) if ln.startswith(start))


def small_trace(path: Path, compression: str = "zstd") -> Path:
    """A complete trace of 100 frames at 1 ms; frame 50 carries bytes 0xAB."""
    with TraceWriter(path, profile="hilcan", compression=compression) as trace:
        for k in range(100):
            data = bytes([0xAB] * 8) if k == 50 else bytes([k, 0, 0, 0, 0, 0, 0, 0])
            trace.frame(k * 1_000_000, 0x0CFF1021, data, "tx", "bridge")
    return path


# --------------------------------------------------------------------------- DBC


def _broken_dbc(tmp_path: Path) -> tuple[Path, int]:
    text = DBC.read_text(encoding="cp1252")
    line = line_of(text, " SG_ Extension ")
    lines = text.splitlines()
    lines[line - 1] = lines[line - 1].replace("@1+", "@1?")  # not a byte order and sign
    path = tmp_path / "broken.dbc"
    path.write_text("\n".join(lines) + "\n", encoding="cp1252")
    return path, line


def test_dbc_syntax_error_names_file_and_line_in_every_command(tmp_path, capsys) -> None:
    path, line = _broken_dbc(tmp_path)
    trace = small_trace(tmp_path / "t.mcap")
    out = tmp_path / "rec.mcap"
    for argv in (
        ["bus-load", "--dbc", path],
        ["trace", "decode", trace, "--dbc", path, "--no-progress"],
        ["record", "-o", out, "--dbc", path, "-i", "virtual", "-c", "bad-dbc", "--duration", "1"],
    ):
        err = hilcan(capsys, *argv)
        assert f"{path}:{line}: DBC syntax error at column" in err, argv
        assert "SG_ Extension" in err  # the offending line, quoted
    assert not out.exists()  # no trace of a recording that never started


def test_dbc_syntax_error_through_the_entry_point(tmp_path) -> None:
    path, line = _broken_dbc(tmp_path)
    proc = entry_point("hilcan", "bus-load", "--dbc", path, cwd=tmp_path)
    assert proc.returncode == 1
    assert f"{path}:{line}: DBC syntax error" in one_error(proc.returncode, proc.stderr)


def test_dbc_semantic_problems_name_the_message_line(tmp_path, capsys) -> None:
    text = DBC.read_text(encoding="cp1252")
    line = line_of(text, "BO_ 2365526049 StickSensors")
    path = tmp_path / "eleven_bit.dbc"
    path.write_text(text.replace("BO_ 2365526049 StickSensors", "BO_ 100 StickSensors"), "cp1252")
    err = hilcan(capsys, "bus-load", "--dbc", path)
    assert f"{path}:{line}: StickSensors: standard 11-bit ID 0x64" in err


@pytest.mark.parametrize(
    ("content", "expect"),
    [
        (b"", "empty file, not a DBC"),
        (b"   \n\n", "empty file, not a DBC"),
        (BINARY, ":1: not a DBC text file (byte 0x81)"),
        (b'VERSION ""\nBO_ 1 X: 8 Y\n SG_ s : 0|8@1+ (1,0) [0|1 "" Z\n', ":3: DBC syntax error"),
        (None, "cannot read: No such file or directory"),
    ],
    ids=["empty", "blank", "binary", "truncated", "missing"],
)
def test_dbc_empty_binary_truncated_missing(tmp_path, capsys, content, expect) -> None:
    path = tmp_path / "x.dbc"
    if content is not None:
        path.write_bytes(content)
    for argv in (
        ["bus-load", "--dbc", path],
        ["trace", "decode", small_trace(tmp_path / "t.mcap"), "--dbc", path, "--no-progress"],
    ):
        err = hilcan(capsys, *argv)
        assert f"{path}{expect}" in err or f"{path}: {expect}" in err, err


# --------------------------------------------------------------------------- scenario


SCENARIO_CASES = {
    "syntax": ('[run\nplant = "stick_cylinder"\n', [":1: TOML syntax error"]),
    "types and unknown keys": (
        '[run]\nplant = "stick_cylinder"\nduration_s = "ten"\nrte_hz = 3\n'
        '[trajectory]\nkind = "constant"\nvalue_m = 0.4\n[bogus]\nx = 1\n',
        [
            ":3: [run] duration_s: must be a number, got a string 'ten'",
            ":4: [run] rte_hz: unknown key",
            "did you mean 'rate_hz'?",
            ":8: [bogus]: unknown section or key",
        ],
    ),
    "out of range": (
        '[run]\nrate_hz = -3.0\n[plant]\nbore_diameter_m = 5.0\n[trajectory]\nkind = "sine"\n',
        [":2: [run] rate_hz: must be > 0", ":4: [plant] bore_diameter_m: 5.0 is above the maximum"],
    ),
    "empty": ("", [":1: [trajectory]: missing"]),
}


@pytest.mark.parametrize("case", list(SCENARIO_CASES))
def test_scenario_problems_name_file_and_line_in_every_command(tmp_path, capsys, case) -> None:
    text, expected = SCENARIO_CASES[case]
    path = tmp_path / "bad.toml"
    path.write_text(text)
    bus = ["-i", "virtual", "-c", "bad-scenario"]
    out = tmp_path / "r.mcap"
    for err, reads_plant in (
        (hilcan(capsys, "run", "--scenario", path, "--no-progress", "--out", out), True),
        (hilcan(capsys, "bridge", "--scenario", path, *bus), True),
        # the controller reads its own sections only: [plant] is the simulated machine's
        (controller(capsys, "--scenario", path, *bus), False),
    ):
        for part in expected:
            if "[plant]" in part and not reads_plant:
                assert "[plant]" not in err, err
                continue
            assert (f"{path}{part}" if part.startswith(":") else part) in err, err
        assert all(f"{path}:" in ln for ln in err.splitlines()[1:]), err  # each problem
    assert not (tmp_path / "r.mcap").exists()


@pytest.mark.parametrize(
    ("content", "expect"),
    [
        (BINARY, "cannot read the scenario: 'utf-8' codec can't decode"),
        (None, "cannot read the scenario: [Errno 2] No such file or directory"),
    ],
    ids=["binary", "missing"],
)
def test_scenario_binary_or_missing(tmp_path, capsys, content, expect) -> None:
    path = tmp_path / "bad.toml"
    if content is not None:
        path.write_bytes(content)
    assert f"{path}: {expect}" in hilcan(capsys, "run", "--scenario", path, "--no-progress")
    (tmp_path / "dir.toml").mkdir()
    assert "dir.toml: cannot read the scenario" in hilcan(
        capsys, "run", "--scenario", tmp_path / "dir.toml"
    )
    assert "shipped scenarios: " in hilcan(capsys, "run", "--scenario", "no_such_scenario")


def test_scenario_problems_through_the_controller_entry_point(tmp_path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(SCENARIO_CASES["types and unknown keys"][0])
    proc = entry_point("controller", "--scenario", path, "-i", "virtual", "-c", "x", cwd=tmp_path)
    err = one_error(proc.returncode, proc.stderr)
    assert f"{path}:3: [run] duration_s" in err
    assert f"{path}:8: [bogus]" in err


# --------------------------------------------------------------------------- mapping


@pytest.fixture
def mapping_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A folder standing in for the machines' mappings (a plant's mapping is found by name)."""
    folder = tmp_path / "mappings"
    folder.mkdir()
    monkeypatch.setattr(can_bridge.mapping, "mapping_file", lambda name: folder / f"{name}.toml")
    return folder


def _mapping_cases() -> dict[str, tuple[str | bytes, list[str]]]:
    """Case -> (file content, what the error must say; ``{path}`` is the mapping file)."""
    good = MAPPING.read_text()
    spool = line_of(good, "SpoolCommand")
    neutral = line_of(good, "u_V = ")
    header = line_of(good, "[valve_ecu]")
    return {
        "syntax": (
            good.replace("[valve_ecu]", "[valve_ecu", 1),
            [f"{{path}}:{header}: TOML syntax error"],
        ),
        "unknown signal": (
            good.replace('SpoolCommand = "u_V"', 'SpoolComand = "u_V"'),
            [f"{{path}}:{spool}: message ValveCommand has no signal 'SpoolComand'"],
        ),
        "unknown FMU variable": (
            good.replace('SpoolCommand = "u_V"', 'SpoolCommand = "u_X"'),
            [f"{{path}}:{spool}: FMU stick_cylinder.fmu has no variable 'u_X'"],
        ),
        "wrong type": (
            good.replace("u_V = 0.0", 'u_V = "zero"'),
            [f"{{path}}:{neutral}: neutral value of 'u_V' must be a number"],
        ),
        "unknown keys": (
            "spare = 1\n" + good.replace("[valve_ecu]\n", "[valve_ecu]\nstatuss = 2\n", 1),
            [
                "{path}:1: unknown key 'spare' (known: plant, protocol, sensor_ecu, valve_ecu)",
                f"{{path}}:{header + 2}: [valve_ecu] unknown key 'statuss'",
            ],
        ),
        "not a table": (
            good.replace("[valve_ecu]\n", "[valve_ecu]\nsignals = 3\n", 1).replace(
                '[valve_ecu.signals]\nSpoolCommand = "u_V"\n', ""
            ),
            ["valve_ecu.signals must be a table, got 3"],
        ),
        "empty": ("", ["{path}: missing 'plant'", "{path}: missing 'valve_ecu'"]),
        "binary": (BINARY, ["{path}: cannot read mapping: not UTF-8 text"]),
    }


@pytest.mark.parametrize("case", list(_mapping_cases()))
def test_mapping_problems_stop_the_run_before_a_bus_opens(
    tmp_path, capsys, mapping_dir, case
) -> None:
    content, expected = _mapping_cases()[case]
    path = mapping_dir / "stick_cylinder.toml"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    # on a bus that cannot be opened: the mapping error must come first
    bus = ["-i", "socketcan", "-c", NO_SUCH_CHANNEL]
    for argv in (
        ["bridge", "--duration", "0.1", *bus],
        ["run", "--no-progress", "--out", tmp_path / "r.mcap", *bus],
    ):
        err = hilcan(capsys, *argv)
        assert "cannot open CAN bus" not in err
        for part in expected:
            assert part.format(path=path) in err, err
    assert not (tmp_path / "r.mcap").exists()


# --------------------------------------------------------------------------- bus configuration


@pytest.mark.parametrize(
    ("flags", "expect"),
    [
        (
            ["-i", "socketcan", "-c", NO_SUCH_CHANNEL],
            f"cannot open CAN bus socketcan:{NO_SUCH_CHANNEL}",
        ),
        (["-i", "no_such_interface", "-c", "x"], 'Unknown interface type "no_such_interface"'),
        (["--context", "nowhere"], "no CAN interface configured (no [nowhere] section names one)"),
    ],
    ids=["socketcan-missing-device", "unknown-interface", "unknown-context"],
)
def test_a_bus_that_cannot_be_opened_is_one_error_in_every_command(
    tmp_path, capsys, flags, expect
) -> None:
    trace = small_trace(tmp_path / "t.mcap")
    for argv in (
        ["bridge", "--duration", "0.1", "--progress", "none"],
        ["run", "--duration", "0.1", "--no-progress", "--out", tmp_path / "r.mcap"],
        ["record", "-o", tmp_path / "rec.mcap", "--duration", "0.1"],
        ["replay", trace, "--side", "bridge"],
    ):
        assert expect in hilcan(capsys, *argv, *flags), argv
    assert expect in controller(capsys, "--max-cycles", "1", *flags)
    assert not (tmp_path / "r.mcap").exists()
    assert not (tmp_path / "rec.mcap").exists()


def test_environment_names_an_unknown_interface(monkeypatch, capsys) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "no_such_interface")
    err = hilcan(capsys, "bridge", "--duration", "0.1", "--progress", "none")
    assert 'Unknown interface type "no_such_interface"' in err
    assert "CAN_INTERFACE" in err  # where the setting came from


@pytest.mark.parametrize(
    ("conf", "expect"),
    [
        ("interface = socketcan\n", ":1: python-can configuration: File contains no section"),
        ("[x]\ninterface = socketcan\n[x]\nchannel = can7\n", ":3: python-can configuration:"),
        ("[x]\ninterface = virtual\nnot a setting\n", ":3: python-can configuration: cannot parse"),
        (BINARY, ": python-can configuration is not text"),
    ],
    ids=["no-section", "duplicate-section", "bad-line", "binary"],
)
def test_a_malformed_can_conf_names_file_and_line(tmp_path, capsys, conf, expect) -> None:
    path = Path(os.environ["HOME"]) / "can.conf"  # python-can reads ~/can.conf
    path.write_bytes(conf if isinstance(conf, bytes) else conf.encode())
    err = hilcan(capsys, "bridge", "--context", "x", "--duration", "0.1", "--progress", "none")
    assert f"{path}{expect}" in err


def test_bus_errors_through_the_entry_points(tmp_path) -> None:
    home = tmp_path / "conf_home"
    home.mkdir()
    (home / "can.conf").write_text("[x]\ninterface = virtual\nnot a setting\n")
    proc = entry_point("hilcan", "bridge", "--context", "x", cwd=tmp_path, home=home)
    assert f"{home / 'can.conf'}:3:" in one_error(proc.returncode, proc.stderr)
    flags = ["-i", "socketcan", "-c", NO_SUCH_CHANNEL]
    out = tmp_path / "r.mcap"
    proc = entry_point("hilcan", "run", "--no-progress", "--out", out, *flags, cwd=tmp_path)
    # one error from the launcher, not one per node process
    assert f"cannot open CAN bus socketcan:{NO_SUCH_CHANNEL}" in one_error(
        proc.returncode, proc.stderr
    )
    assert not out.exists()
    proc = entry_point("controller", "--max-cycles", "1", *flags, cwd=tmp_path)
    assert "cannot open CAN bus" in one_error(proc.returncode, proc.stderr)


# --------------------------------------------------------------------------- FMU


def _fmu_with(tmp_path: Path, name: str, change) -> Path:
    """A copy of the stick-cylinder FMU with ``change(member, data)`` applied (None drops)."""
    path = tmp_path / name
    with zipfile.ZipFile(FMU) as src, zipfile.ZipFile(path, "w") as dst:
        for member in src.namelist():
            data = change(member, src.read(member))
            if data is not None:
                dst.writestr(member, data)
    return path


def _md_line(start: bytes) -> int:
    with zipfile.ZipFile(FMU) as z:
        text = z.read("modelDescription.xml").decode()
    return next(n for n, ln in enumerate(text.splitlines(), 1) if start.decode() in ln)


def _fmu_cases(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    def md(old: bytes, new: bytes):
        return lambda m, d: d.replace(old, new, 1) if m == "modelDescription.xml" else d

    u_v = b'<ScalarVariable name="u_V"'
    line = _md_line(u_v)
    empty, garbage, truncated = (tmp_path / n for n in ("empty.fmu", "garbage.fmu", "half.fmu"))
    empty.write_bytes(b"")
    garbage.write_bytes(BINARY)
    truncated.write_bytes(FMU.read_bytes()[: FMU.stat().st_size // 2])
    (tmp_path / "dir.fmu").mkdir()
    return {
        "missing": (tmp_path / "missing.fmu", "FMU file not found"),
        "directory": (tmp_path / "dir.fmu", "FMU file not found"),
        "empty": (empty, "not an FMU (not a zip archive"),
        "garbage": (garbage, "not an FMU (not a zip archive"),
        "truncated": (truncated, "not an FMU (not a zip archive"),
        "no model description": (
            _fmu_with(
                tmp_path, "nomd.fmu", lambda m, d: None if m == "modelDescription.xml" else d
            ),
            "not an FMU (no modelDescription.xml)",
        ),
        "broken XML": (
            _fmu_with(tmp_path, "xml.fmu", md(u_v, b"<ScalarVariable name=u_V")),
            f"modelDescription.xml:{line}: XML syntax error",
        ),
        "invalid XML": (
            _fmu_with(tmp_path, "schema.fmu", md(b'causality="input"', b'causality="sideways"')),
            f"modelDescription.xml is invalid: ERROR (line {line}",
        ),
        "FMI version": (
            _fmu_with(tmp_path, "fmi9.fmu", md(b'fmiVersion="2.0"', b'fmiVersion="9.9"')),
            "Unsupported FMI version: 9.9",
        ),
        "no binary": (
            _fmu_with(tmp_path, "nobin.fmu", lambda m, d: None if m.startswith("binaries/") else d),
            "cannot load its binary: Cannot find shared library binaries/",
        ),
        "variables": (
            _fmu_with(tmp_path, "vars.fmu", md(b'name="u_V"', b'name="u_W"')),
            "has no variable 'u_V'",
        ),
    }


def test_a_missing_or_corrupt_fmu_is_one_error_naming_it(tmp_path, capsys) -> None:
    bus = ["-i", "virtual", "-c", "bad-fmu", "--duration", "0.1", "--progress", "none"]
    for case, (path, expect) in _fmu_cases(tmp_path).items():
        err = hilcan(capsys, "bridge", "--fmu", path, *bus)
        assert path.name in err, case
        assert expect in err, (case, err)


def test_a_corrupt_fmu_through_the_entry_point(tmp_path) -> None:
    path, expect = _fmu_cases(tmp_path)["broken XML"]
    proc = entry_point("hilcan", "bridge", "--fmu", path, "-i", "virtual", "-c", "x", cwd=tmp_path)
    assert f"{path}: {expect}" in one_error(proc.returncode, proc.stderr)


@pytest.fixture(scope="module")
def failed_run(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[subprocess.CompletedProcess, Path]:
    """``hilcan run`` of a scenario whose FMU returns fmi2Error mid-run (real entry point)."""
    d = tmp_path_factory.mktemp("fmu_fails")
    (d / "blow_up.toml").write_text(BLOW_UP)
    out = d / "run.mcap"
    proc = entry_point("hilcan", "run", "--scenario", "blow_up.toml", "--out", out, cwd=d)
    return proc, out


def test_an_fmu_error_mid_run_is_one_error_naming_the_call(failed_run) -> None:
    proc, out = failed_run
    err = one_error(proc.returncode, proc.stderr)
    assert "stick_cylinder.fmu: fmi2DoStep returned Error" in err
    assert "became non-finite at t = 0.26" in err  # the FMU's own reason
    assert f"trace up to the failure: {out}" in proc.stderr  # a notice: stderr
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no parts left


def test_the_trace_of_a_failed_run_keeps_every_frame_up_to_the_failure(failed_run) -> None:
    _, out = failed_run
    with open(out, "rb") as f:  # the mcap library itself reads it, summary and all
        reader = make_reader(f)
        assert reader.get_summary() is not None
    frames = [d for _, _, _, d in plain_mcap.messages(out, [FRAMES_TOPIC])]
    events = [d for _, _, _, d in plain_mcap.messages(out, ["/events"])]
    sent = {(f["node"], f["direction"]): 0 for f in frames}
    for f in frames:
        sent[(f["node"], f["direction"])] += 1
    # every frame a node sent before the failure was received by the other
    assert sent[("bridge", "tx")] == sent[("controller", "rx")] > 100
    assert sent[("controller", "tx")] == sent[("bridge", "rx")] > 50
    failure = [e for e in events if e["kind"] == "fmu_error"]
    assert len(failure) == 1
    assert failure[0]["detail"]["function"] == "fmi2DoStep"
    assert failure[0]["detail"]["status"] == 3  # fmi2Error
    # `hilcan trace info` reads it too and shows the failure
    proc = entry_point("hilcan", "trace", "info", out, cwd=out.parent)
    assert proc.returncode == 0, proc.stderr
    assert "fmu_error 1" in proc.stdout


def test_the_bridge_alone_keeps_its_trace_when_the_fmu_fails(tmp_path, capsys) -> None:
    scenario = tmp_path / "blow_up.toml"
    scenario.write_text(BLOW_UP)
    trace = tmp_path / "bridge.mcap"
    flags = ["-i", "virtual", "-c", "fmu-fails", "--progress", "none", "--lockstep-wait", "0.001"]
    err = hilcan(capsys, "bridge", "--scenario", scenario, "--trace", trace, *flags)
    assert "fmi2DoStep returned Error" in err
    assert cli.main(["trace", "info", str(trace), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["events"].get("fmu_error") == 1, info
    assert info["channels"][FRAMES_TOPIC]["messages"] > 100


# --------------------------------------------------------------------------- trace


def _damaged_traces(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    good = small_trace(tmp_path / "good.mcap")
    data = good.read_bytes()
    plain = small_trace(tmp_path / "plain.mcap", compression="none").read_bytes()
    cases: dict[str, bytes | None] = {
        "truncated": data[: len(data) // 2],
        "empty": b"",
        "garbage": BINARY,
        "missing": None,
        # valid MCAP framing, one protobuf message broken (frame 50's data field, 5, given
        # wire type 7, which protobuf does not have): the error names that frame
        "bad frame": plain.replace(b"\x2a\x08" + b"\xab" * 8, b"\x2f\x08" + b"\xab" * 8, 1),
    }
    with open(good, "rb") as f:  # bytes flipped inside the compressed chunk
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    flipped = bytearray(data)
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    for i in range(middle, middle + 32):
        flipped[i] ^= 0x5A
    cases["damaged chunk"] = bytes(flipped)
    expect = {
        "truncated": "the MCAP file is truncated",
        "empty": "the MCAP file is truncated",
        "garbage": "not an MCAP file",
        "missing": "no such trace file",
        "bad frame": (
            f"{FRAMES_TOPIC}: message at 50000000 ns is not a hilcan.CanFrame protobuf message"
        ),
        "damaged chunk": "damaged MCAP file",
    }
    out = {}
    for name, content in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.mcap"
        if content is not None:
            path.write_bytes(content)
        out[name] = (path, expect[name])
    return out


def test_a_corrupt_or_truncated_trace_is_one_error_naming_it(tmp_path, capsys) -> None:
    for case, (path, expect) in _damaged_traces(tmp_path).items():
        for argv in (
            ["trace", "info", path],
            ["trace", "decode", path, "--dbc", DBC, "-o", tmp_path / "o.csv", "--no-progress"],
            ["trace", "export", path, "-o", tmp_path / "csv", "--no-progress"],
        ):
            err = hilcan(capsys, *argv)
            assert f"{path}: " in err, (case, argv, err)
            # a flip may leave valid zstd, and a message that does not parse
            if case != "damaged chunk" or "protobuf message" not in err:
                assert expect in err, (case, argv, err)
    truncated = _damaged_traces(tmp_path)["truncated"][0]
    assert "hilcan trace recover" in hilcan(capsys, "trace", "info", truncated)


def test_a_corrupt_trace_through_the_entry_point(tmp_path) -> None:
    path, expect = _damaged_traces(tmp_path)["bad frame"]
    proc = entry_point("hilcan", "trace", "decode", path, "--dbc", DBC, cwd=tmp_path)
    assert f"{path}: {expect}" in one_error(proc.returncode, proc.stderr)


def test_debug_shows_the_traceback(tmp_path) -> None:
    path, _ = _broken_dbc(tmp_path)
    proc = entry_point("hilcan", "--debug", "bus-load", "--dbc", path, cwd=tmp_path)
    assert proc.returncode != 0
    assert "Traceback" in proc.stderr
    assert "ConfigError" in proc.stderr
