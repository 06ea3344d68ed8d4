"""``hilcan sweep``: the spec's checks, each run's scenario text, the same table on every
engine (local pool, Dask LocalCluster, local Ray), a failing row, resume after Ctrl-C,
a sweep row against ``hilcan run``, the stability classes and map."""

from __future__ import annotations

import dataclasses
import io
import json
import multiprocessing
import os
import re
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from can_bridge.trace import TraceReader
from can_bridge.trace.export import compare, iter_frames
from hilcan import cli
from hilcan.errors import ConfigError
from hilcan.scenario import SCENARIO_DIR, load_scenario, scenario_from_text
from hilcan.sweep import (
    STABILITY_COLOURS,
    WORKER_PLANTS,
    Engine,
    ResultsTable,
    RunTask,
    SweepProgress,
    classify_oscillation,
    draw_stability_map,
    load_spec,
    make_engine,
    read_table,
    run_one,
    run_sweep,
    save_stability_map,
    scenario_text,
    stability_boundary,
)

ROOT = Path(__file__).parent.parent
PULSED = SCENARIO_DIR / "pulsed.toml"

#: Four short runs; the fourth gain is one the scenario refuses (a failing row).
SPEC = """\
base = "pulsed"
duration_s = 0.5
metrics = ["peak contact force N", "time in contact s", "cycles", "stability"]
[axes]
"controller.k_d_n_per_m" = [5e4, 1e5, 2e5, -1e5]
"""


def write_spec(folder: Path, text: str = SPEC, name: str = "spec.toml") -> Path:
    path = folder / name
    path.write_text(text)
    return path


def env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


# ---------------------------------------------------------------------------- the spec


def test_spec_problems_are_listed_with_their_lines(tmp_path: Path) -> None:
    spec = write_spec(
        tmp_path,
        """\
base = "pulsed"
keep_trace = true
[axes]
"controller.k_d_n_per_m" = [1e5, 1e5]
"gain" = [1.0]
"controller.k_x" = [1.0, 2.0]
[sample]
kind = "sobol"
n = 4
"plant.rope_stiffness_N_m" = [4e5, 1e5]
""",
    )
    with pytest.raises(ConfigError) as info:
        load_spec(spec)
    problems = info.value.problems
    text = "\n".join(problems)
    assert f"{spec}:2: keep_trace: unknown key of a sweep" in text
    assert f"{spec}:4: [axes] controller.k_d_n_per_m: lists 100000.0 more than once" in text
    assert f"{spec}:5: [axes] gain: must be a scenario key written 'section.key'" in text
    assert f"{spec}:8: [sample] kind: must be one of random, latin_hypercube" in text
    assert f"{spec}:10: [sample] plant.rope_stiffness_N_m: low must be below high" in text
    assert len(problems) == 5  # the unknown scenario key is checked once the rest is right

    write_spec(tmp_path, 'base = "pulsed"\n[axes]\n"controller.k_d_n_per_mm" = [1.0]\n')
    with pytest.raises(ConfigError) as info:
        load_spec(spec)
    (problem,) = info.value.problems
    assert problem.startswith(
        f"{spec}:3: [axes] controller.k_d_n_per_mm: not a key of the base scenario pulsed.toml"
    )
    assert "did you mean 'k_d_n_per_m'?" in problem


def test_grid_and_samples(tmp_path: Path) -> None:
    spec = load_spec(
        write_spec(
            tmp_path,
            """\
base = "pulsed"
[axes]
"controller.mode" = ["position", "impedance"]
[sample]
kind = "latin_hypercube"
n = 5
seed = 1
"plant.rope_stiffness_N_m" = [1e5, 4e5]
""",
        )
    )
    runs = spec.parameters()
    assert len(runs) == 10
    assert [r["controller.mode"] for r in runs] == ["position"] * 5 + ["impedance"] * 5
    k = np.array([r["plant.rope_stiffness_N_m"] for r in runs[:5]])
    # a Latin hypercube: one sample in each fifth of the range
    assert sorted(((k - 1e5) / 3e5 * 5).astype(int)) == [0, 1, 2, 3, 4]
    assert load_spec(spec.path).parameters() == runs  # the seed makes it reproducible


def test_scenario_text_edits_the_base_text() -> None:
    text = PULSED.read_text()
    edited = scenario_text(
        text,
        {
            "plant.rope_contact_m": 0.44,  # a key the base sets: its line replaced
            "controller.k_d_n_per_m": 2e5,  # a key the base does not set: added
            "faults.kill_controller_at_s": 0.25,  # a section the base does not have
        },
    )
    data = tomllib.loads(edited)
    assert data["plant"]["rope_contact_m"] == 0.44
    assert data["controller"]["k_d_n_per_m"] == 2e5
    assert data["faults"]["kill_controller_at_s"] == 0.25
    assert data["trajectory"] == tomllib.loads(text)["trajectory"]
    assert "# Reproduces Fig 8" in edited  # comments kept
    scenario = scenario_from_text(edited, PULSED)
    assert scenario.controller.impedance.k_d_n_per_m == 2e5
    assert scenario.source_text == edited  # the trace's attached scenario is the run's own
    multi = 'name = "x"\n[plant]\nrope_contact_m = [\n  0.4,\n  0.5,\n]\nl_init_m = 0.45\n'
    assert tomllib.loads(scenario_text(multi, {"plant.rope_contact_m": 0.46}))["plant"] == {
        "rope_contact_m": 0.46,
        "l_init_m": 0.45,
    }


# ---------------------------------------------------------------------------- engines


def comparable(rows: list[dict]) -> list[dict]:
    """The rows without the runs' wall times (the one column that is not deterministic)."""
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


@pytest.fixture(scope="module")
def pool_table(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict]]:
    """The 4-run sweep on the local pool (2 workers), traces kept, as CSV."""
    folder = tmp_path_factory.mktemp("pool")
    spec = load_spec(
        write_spec(folder, SPEC.replace("duration_s", "keep_traces = true\nduration_s"))
    )
    assert spec.keep_traces
    with make_engine("pool", 2, recycle_after=2) as engine:
        report = run_sweep(spec, engine, ResultsTable(folder / "out", spec.parameter_names, "csv"))
    assert (report.ok, report.failed) == (3, 1)
    assert report.table == folder / "out" / "results.csv"
    return folder, read_table(report.table)


def test_pool_rows_and_failing_row(pool_table: tuple[Path, list[dict]]) -> None:
    _, rows = pool_table
    assert [r["run"] for r in rows] == [0, 1, 2, 3]
    assert [r["controller.k_d_n_per_m"] for r in rows] == [5e4, 1e5, 2e5, -1e5]
    ok, failed = rows[:3], rows[3]
    assert all(r["status"] == "ok" and r["error"] == "" for r in ok)
    assert all(r["cycles"] == 150 for r in ok)  # 0.5 s at 300 Hz
    # a stiffer K_D pushes harder into the rope (eq 12): the peak force grows with it
    forces = [r["peak contact force N"] for r in ok]
    assert forces == sorted(forces)
    assert forces[0] < forces[-1]
    assert failed["status"] == "error"
    assert "[controller] k_d_n_per_m: must be > 0, got -100000.0" in failed["error"]
    assert failed["peak contact force N"] is None
    assert failed["trace"] == ""
    assert all(Path(r["trace"]).is_file() for r in ok)


def test_sweep_row_is_the_same_run_as_hilcan_run(
    pool_table: tuple[Path, list[dict]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Run 2 (K_D = 2e5) against `hilcan run` of a scenario file the user writes by hand."""
    _, rows = pool_table
    row = rows[2]
    own = tmp_path / "pulsed_kd2e5.toml"
    own.write_text(
        PULSED.read_text().replace("[controller]\n", "[controller]\nk_d_n_per_m = 2e5\n")
    )
    assert load_scenario(own).controller.impedance.k_d_n_per_m == 2e5
    out = tmp_path / "single.mcap"
    argv = ["run", "--scenario", str(own), "--duration", "0.5", "--interface", "virtual"]
    assert cli.main([*argv, "--out", str(out), "--no-progress", "--json"]) == 0
    single = json.loads(capsys.readouterr().out)
    assert single["peak contact force N"] == row["peak contact force N"]
    assert_same_run(Path(row["trace"]), out)


def assert_same_run(swept_trace: Path, single_trace: Path) -> None:
    """Two traces of one run: every frame byte for byte, every decoded signal, the plant's
    truth and the controller's internals identical (`hilcan trace compare`)."""
    swept, alone = TraceReader(swept_trace), TraceReader(single_trace)
    diffs, notes = compare(swept, alone)
    assert notes == ["/controller/internals:mode: not numeric, not compared"]
    assert np.array_equal(
        swept.series("/controller/internals", "mode")[1],
        alone.series("/controller/internals", "mode")[1],
    )
    assert list(iter_frames(swept)) == list(iter_frames(alone))  # every frame, byte for byte
    decoded = [d for d in diffs if d.topic.startswith("/can/decoded")]
    assert decoded
    assert len(diffs) > len(decoded)  # decoded signals, truth and internals
    assert all(d.max_abs == 0.0 and d.aligned == "identical times" for d in diffs)


def test_reused_fmu_instance_runs_as_a_new_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Two sweep runs in this process on one FMU instance, reset between them: the second,
    after a run with other plant parameters (a load mass and a rope stiffness that the
    second run does not set: back at the FMU's start values), gives the trace that
    `hilcan run` makes on a new instance. A run the FMU refuses is an error row that frees
    the instance; the next run makes a new one."""
    base = PULSED.read_text()

    def task(index: int, values: dict[str, float], trace: Path | None = None) -> RunTask:
        return RunTask(
            index=index,
            parameters=tuple(values.items()),
            base_path=str(PULSED),
            base_text=base,
            duration_s=0.5,
            metrics=("peak contact force N", "cycles"),
            trace=None if trace is None else str(trace),
        )

    WORKER_PLANTS.close()
    made, reused = WORKER_PLANTS.made, WORKER_PLANTS.reused
    try:
        other = {"plant.load_mass_kg": 900.0, "plant.rope_stiffness_N_m": 1e6}
        first = run_one(task(0, {**other, "controller.k_d_n_per_m": 5e4}))
        (plant,) = WORKER_PLANTS.idle()  # the one instance, kept between runs
        second = run_one(task(1, {"controller.k_d_n_per_m": 2e5}, tmp_path / "reused.mcap"))
        assert WORKER_PLANTS.idle() == [plant]
        assert (WORKER_PLANTS.made - made, WORKER_PLANTS.reused - reused) == (1, 1)
        # a run the FMU refuses at initialization: its error row; the instance is freed
        bad = {"plant.rod_diameter_m": 0.2, "plant.bore_diameter_m": 0.1}
        third = run_one(task(2, bad))
        assert third["status"] == "error"
        assert "rod_diameter_m = 0.2 must be smaller than bore_diameter_m = 0.1" in third["error"]
        assert not plant.alive
        assert WORKER_PLANTS.idle() == []
        fourth = run_one(task(3, {"controller.k_d_n_per_m": 2e5}))  # on a new instance
        assert WORKER_PLANTS.made - made == 2
    finally:
        WORKER_PLANTS.close()
    assert not WORKER_PLANTS.idle()
    assert fourth["peak contact force N"] == second["peak contact force N"]
    assert first["status"] == second["status"] == "ok", (first, second)
    assert first["cycles"] == second["cycles"] == 150
    assert first["peak contact force N"] != second["peak contact force N"]
    own = tmp_path / "pulsed_kd2e5.toml"
    own.write_text(base.replace("[controller]\n", "[controller]\nk_d_n_per_m = 2e5\n"))
    out = tmp_path / "single.mcap"
    argv = ["run", "--scenario", str(own), "--duration", "0.5", "--interface", "virtual"]
    assert cli.main([*argv, "--out", str(out), "--no-progress", "--json"]) == 0
    single = json.loads(capsys.readouterr().out)
    assert single["peak contact force N"] == second["peak contact force N"]
    assert_same_run(tmp_path / "reused.mcap", out)


def test_plant_reset_is_a_new_instance() -> None:
    """PlantInstance.reset: the same outputs, step by step, as a new instance with the
    new parameters and step; a failed instance is not reset."""
    from hilcan.errors import FmuError
    from plant_fmu import fmu_path
    from plant_fmu.runtime import PlantInstance

    fmu = fmu_path("stick_cylinder")
    inputs, outputs = ["u_V"], ["extension_m", "p_A_Pa", "p_B_Pa"]

    def trajectory(plant: PlantInstance) -> list[list[float]]:
        seen = []
        for k in range(200):
            plant.set_inputs([3.0 if k < 100 else -2.0])
            plant.step()
            seen.append(plant.outputs())
        return seen

    with PlantInstance(fmu, 1e-3, inputs, outputs, {"load_mass_kg": 900.0}) as reused:
        first = trajectory(reused)
        reused.reset(2e-3, {"rope_stiffness_N_m": 1e6})
        assert (reused.tick, reused.step_s) == (0, 2e-3)
        again = trajectory(reused)
        with PlantInstance(fmu, 2e-3, inputs, outputs, {"rope_stiffness_N_m": 1e6}) as new:
            assert again == trajectory(new)
        assert again != first
        with pytest.raises(FmuError, match="outside"):
            reused.reset(1e-3, {"load_mass_kg": -1.0})
        assert reused.failed
        with pytest.raises(FmuError, match="cannot reset an instance that failed earlier"):
            reused.reset(1e-3)


def test_dask_local_cluster_gives_the_same_table(
    pool_table: tuple[Path, list[dict]], tmp_path: Path
) -> None:
    pytest.importorskip("dask.distributed", reason="hilcan[dask] is not installed")
    pytest.importorskip("pyarrow", reason="the Parquet table needs pyarrow")
    folder, rows = pool_table
    spec = load_spec(folder / "spec.toml")
    spec = dataclasses.replace(spec, keep_traces=False)
    with make_engine("dask", 2) as engine:
        assert engine.capacity() == 2
        report = run_sweep(spec, engine, ResultsTable(tmp_path, spec.parameter_names, "parquet"))
    assert report.table.suffix == ".parquet"
    dask_rows = read_table(report.table)
    expected = [{**r, "trace": ""} for r in comparable(rows)]
    assert comparable(dask_rows) == expected


def test_local_ray_gives_the_same_table(
    pool_table: tuple[Path, list[dict]], tmp_path: Path
) -> None:
    pytest.importorskip("ray", reason="hilcan[ray] is not installed")
    folder, rows = pool_table
    spec = load_spec(folder / "spec.toml")
    spec = dataclasses.replace(spec, keep_traces=False)
    with make_engine("ray", 2) as engine:
        report = run_sweep(spec, engine, ResultsTable(tmp_path, spec.parameter_names, "csv"))
    expected = [{**r, "trace": ""} for r in comparable(rows)]
    assert comparable(read_table(report.table)) == expected


def test_missing_engine_package_says_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    with pytest.raises(ConfigError, match=r"pip install 'hilcan\[ray\]'"):
        make_engine("ray", 1)
    with pytest.raises(ConfigError, match="--address is for --engine dask or ray"):
        make_engine("pool", 1, "tcp://127.0.0.1:8786")


# ---------------------------------------------------------------------------- long sweeps


def test_ctrl_c_keeps_the_rows_and_resume_runs_the_rest(tmp_path: Path) -> None:
    spec = write_spec(tmp_path, SPEC)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "hilcan", "sweep", str(spec), "--workers", "1"]
    cmd += ["--out", str(out), "--format", "csv", "--no-progress"]
    proc = subprocess.Popen(
        cmd,
        env=env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        # a user's Ctrl-C: an ignored SIGINT inherited from the test process would leave it
        # ignored in the sweep too (Python installs its handler only over the default)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    journal = out / "rows.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        # at the first row: three runs left, so a slow poll on a loaded machine still
        # interrupts the sweep (at the second, one short run was left, and CI once saw the
        # sweep finish before the signal)
        if journal.is_file() and len(journal.read_text().splitlines()) >= 1:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the sweep ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr.decode()
    stopping = re.search(r"stopping: waiting for the ([01]) runs in progress", stderr.decode())
    assert stopping, stderr.decode()  # 0 when the signal fell between two runs
    first = read_table(out / "results.csv")
    assert 1 + int(stopping[1]) <= len(first) < 4  # the run in progress finished and was kept
    assert "(interrupted)" in stdout.decode()
    before = journal.read_text().splitlines()

    again = subprocess.run(cmd, env=env(), capture_output=True, timeout=120)
    assert again.returncode == 1
    assert b"already has results: --resume" in again.stderr
    resumed = subprocess.run([*cmd, "--resume"], env=env(), capture_output=True, timeout=120)
    assert resumed.returncode == 0, resumed.stderr.decode()
    assert f"({len(first)} already done, skipped)" in resumed.stdout.decode()
    rows = read_table(out / "results.csv")
    assert [r["run"] for r in rows] == [0, 1, 2, 3]
    after = journal.read_text().splitlines()
    assert after[: len(before)] == before  # each run ran once
    assert len(after) == 4
    assert [r["status"] for r in rows] == ["ok", "ok", "ok", "error"]


class CannedEngine(Engine):
    """Rows made at once from the task (no run): the scheduler's bookkeeping alone."""

    name = "canned"

    def __init__(self, fail: set[int]) -> None:
        self.fail = fail
        self.ran: list[int] = []

    def capacity(self) -> int:
        return 2

    def describe(self) -> str:
        return "canned rows"

    def submit(self, task: RunTask) -> RunTask:
        self.ran.append(task.index)
        return task

    def wait(self, handles: set, timeout_s: float) -> list:
        task = min(handles, key=lambda t: t.index)
        status = "error" if task.index in self.fail else "ok"
        row = {"run": task.index, **dict(task.parameters), "status": status, "error": ""}
        return [
            (task, {**row, "wall_s": 0.0, "trace": "", "peak contact force N": float(task.index)})
        ]

    def close(self) -> None:
        pass


def test_resume_matches_parameter_values_and_retries_failed_runs(tmp_path: Path) -> None:
    spec = load_spec(write_spec(tmp_path, SPEC))
    table = ResultsTable(tmp_path / "out", spec.parameter_names, "csv")
    first = CannedEngine(fail={1, 3})
    report = run_sweep(spec, first, table)
    assert (report.ok, report.failed, first.ran) == (2, 2, [0, 1, 2, 3])
    again = CannedEngine(fail=set())
    report = run_sweep(spec, again, table, resume=True)
    assert (again.ran, report.skipped) == ([], 4)
    retry = CannedEngine(fail={3})
    shown = io.StringIO()
    report = run_sweep(
        spec, retry, table, resume=True, retry_failed=True, progress=SweepProgress(shown)
    )
    assert retry.ran == [1, 3]
    assert shown.getvalue().splitlines()[-1].startswith("sweep: 2/2 runs (100%), 1 failed")
    rows = read_table(table.path)
    assert [(r["run"], r["status"]) for r in rows] == [
        (0, "ok"),
        (1, "ok"),
        (2, "ok"),
        (3, "error"),
    ]
    assert (
        "best peak contact force N: 0 (run 0: controller.k_d_n_per_m = 50000.0)" in report.lines()
    )


def test_no_worker_left_behind() -> None:
    assert not multiprocessing.active_children()


# ---------------------------------------------------------------------------- stability


def test_oscillation_classes() -> None:
    t = np.arange(0.0, 4.0, 1.0 / 300.0)
    wave = 0.01 * np.sin(2 * np.pi * 3.0 * t)
    assert classify_oscillation(t, 0.47 + wave * np.exp(-t))["stability"] == "settling"
    assert classify_oscillation(t, 0.47 + wave * np.exp(0.5 * t))["stability"] == "growing"
    assert classify_oscillation(t, 0.47 + wave)["stability"] == "sustained"
    step = np.where(t > 1.0, 0.49, 0.47) + 1e-7 * np.sin(2 * np.pi * 3.0 * t)
    result = classify_oscillation(t, step)  # chatter below a micrometre: at rest
    assert result["stability"] == "settling"
    assert result["oscillation rms m"] == pytest.approx(1e-7 / np.sqrt(2), rel=0.05)
    assert result["oscillation growth"] == pytest.approx(1.0, abs=0.05)


def test_stability_map_figure_and_the_shipped_study() -> None:
    rows = [
        {"status": "ok", "k_e": ke, "k_d": kd, "stability": s}
        for (ke, kd), s in zip(
            [(1e5, 1e4), (1e7, 1e4), (1e5, 1e5), (1e7, 1e5)],
            ["settling", "growing", "settling", "sustained"],
            strict=True,
        )
    ]
    rows[2] = {**rows[2], "status": "error"}
    boundary = np.array([[3e6, 1e4], [3e6, 1e5]])
    fig = draw_stability_map(rows, "k_e", "k_d", boundary=boundary)
    (ax,) = fig.axes
    mesh = ax.collections[0].get_array().reshape(2, 2)
    kinds = ["none", *STABILITY_COLOURS]
    assert [[kinds[int(v)] for v in line] for line in mesh] == [
        ["settling", "growing"],
        ["error", "sustained"],
    ]
    assert ax.get_xscale() == "log"
    assert np.array_equal(ax.lines[0].get_xydata(), boundary)

    study = load_spec("stability-map")
    assert study.plot == "stability-map"
    assert study.parameter_names[:2] == ("plant.rope_stiffness_N_m", "controller.k_d_n_per_m")
    assert "stability" in study.metrics


def test_nyquist_boundary_on_the_stability_map(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The boundary over K_e x M_D is where `hilcan analyze stability` turns from stable
    to unstable (its verdict just below and above a point, through the command line);
    the map's PNG has it overlaid and its points in a CSV."""
    spec = load_spec("stability-map-md")
    boundary = stability_boundary(spec, "controller.m_d_kg", (2.5e5, 3.2e7), (50.0, 3000.0), n=4)
    assert boundary.shape == (4, 2)
    assert list(boundary[:, 1]) == pytest.approx(
        [50.0, 50.0 * 60 ** (1 / 3), 50.0 * 60 ** (2 / 3), 3000.0]
    )
    # a heavier target mass (eq 39) moves the boundary to a stiffer environment
    assert np.all(np.diff(boundary[:, 0]) > 0)
    k_e, m_d = boundary[1]
    for factor, stable in ((0.99, True), (1.01, False)):
        own = tmp_path / f"md-{factor}.toml"
        own.write_text(
            scenario_text(
                PULSED.read_text(),
                {"plant.rope_stiffness_N_m": float(k_e * factor), "controller.m_d_kg": float(m_d)},
            )
        )
        assert cli.main(["analyze", "stability", str(own), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["sampled"]["stable"] is stable

    rows = [
        {"run": i, "status": "ok", "plant.rope_stiffness_N_m": ke, "controller.m_d_kg": md}
        | {"stability": "settling" if ke < 2e6 else "growing"}
        for i, (ke, md) in enumerate((ke, md) for md in (100.0, 1000.0) for ke in (1e6, 4e6))
    ]
    said: list[str] = []
    png = save_stability_map(spec, rows, tmp_path, say=said.append, boundary_points=3)
    assert png == tmp_path / "stability-map-md.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    csv_rows = (tmp_path / "nyquist-boundary.csv").read_text().splitlines()
    assert csv_rows[0] == "plant.rope_stiffness_N_m,controller.m_d_kg"
    # y over the map's edges, 31.6 to 3162 kg: the loop is stable up to 3.2e7 N/m at the top
    points = [tuple(map(float, line.split(","))) for line in csv_rows[1:]]
    assert [m for _, m in points] == pytest.approx([10**1.5, 10**2.5])
    assert said == []


def test_bench_sweep_figures() -> None:
    """The bench's parts on a few runs: each figure finite, with its load average."""
    from bench import sweep as bench_sweep

    said: list[str] = []
    r = bench_sweep.run_bench(4, 2, say=said.append, reuse_pairs=2, engines=("pool",))
    s = r["speedup"]
    assert s["1_worker"]["runs"] == s["2_workers"]["runs"] == 4
    assert s["1_worker"]["failed"] == s["2_workers"]["failed"] == 0
    assert s["speedup_2_over_1"] == s["1_worker"]["wall_s"] / s["2_workers"]["wall_s"] > 0
    assert len(s["1_worker"]["load_average"]) == 4  # start and end of both halves
    assert 0 < s["1_worker"]["cores_used"] <= 1.5  # one worker: GIL-bound, ctypes calls aside
    assert 0 < s["2_workers"]["cores_used"] <= 2.0 * 1.05  # a 2-core machine
    pool = r["engines"]["pool"]
    assert pool["runs"] == 2
    assert pool["workers"] == 2
    assert pool["overhead_per_run_s"] == pytest.approx(
        pool["wall_s"] * 2 / 2 - pool["run_time_mean_s"]
    )
    f = r["fmu_reuse"]
    assert f["pairs"] == 2
    assert 0 < f["run_time_reused_median_s"] < 30
    assert 0 < f["run_time_new_instance_median_s"] < 30
    assert all(x >= 0 for x in f["load_average"])
    assert not WORKER_PLANTS.idle()
    json.dumps(r)  # what the bench writes
    bench_sweep.print_report(r)


def test_bench_only_sweep_is_a_choice() -> None:
    from bench.args import ONLY

    assert "sweep" in ONLY
    args = cli.build_parser("bench").parse_args(["bench", "--only", "sweep", "--quick"])
    assert args.only == "sweep"
