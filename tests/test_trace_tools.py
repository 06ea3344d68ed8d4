"""`hilcan trace|identify|replay|record` on traces made by real `hilcan run`s in this module."""

from __future__ import annotations

import csv
import json
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from mcap.reader import make_reader

from can_bridge.bus import BusConfig
from can_bridge.trace import FRAMES_TOPIC, INTERNALS_TOPIC, TRUTH_TOPIC, TraceReader, plots
from can_bridge.trace.export import parquet_available
from controller.runner import run_controller
from hilcan import cli, launcher
from hilcan.commands.record import record
from hilcan.commands.replay import replay
from hilcan.errors import TraceError
from hilcan.figures import draw
from hilcan.scenario import load_scenario, scenario_path, with_overrides

A_PAPER = 4.55  # eq 35 of Salcudean et al.: the position loop's pole, 1/s
RUNS = {  # name -> (scenario, duration s)
    "position": ("position_noise", 10.0),
    "environment": ("environment_id", 4.0),
    "sinusoid": ("sinusoid_contact", 4.0),
    "pulsed": ("pulsed", 3.0),
}


def _run(scenario: str | Path, duration_s: float, out: Path) -> Path:
    sc = with_overrides(load_scenario(scenario), duration_s=duration_s)
    launcher.run(sc, BusConfig(interface="virtual"), out, show_progress=False, say=lambda *a: None)
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("runs")
    out = {key: _run(name, dur, d / f"{key}.mcap") for key, (name, dur) in RUNS.items()}
    # the sinusoid again with another position-loop gain (for compare)
    text = scenario_path("sinusoid_contact").read_text()
    other = d / "sinusoid_kp60.toml"
    other.write_text(text.replace("[controller]\n", "[controller]\nkp_v_per_m = 60.0\n", 1))
    out["sinusoid_kp60"] = _run(other, RUNS["sinusoid"][1], d / "sinusoid_kp60.mcap")
    # the longest run cut in the middle of its last chunk: what a killed writer leaves
    truncated = d / "truncated.mcap"
    with open(out["position"], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert len(summary.chunk_indexes) >= 2
    last = summary.chunk_indexes[-1]
    data = out["position"].read_bytes()
    truncated.write_bytes(data[: last.chunk_start_offset + last.chunk_length // 2])
    out["truncated"] = truncated
    return out


def hilcan(*argv: str | Path) -> int:
    return cli.main([str(a) for a in argv])


# -- info, errors ------------------------------------------------------------------------


def test_info_lists_channels_rates_events_and_metadata(runs, capsys) -> None:
    assert hilcan("trace", "info", runs["pulsed"], "--json") == 0
    info = json.loads(capsys.readouterr().out)
    reader = TraceReader(runs["pulsed"])
    assert info["duration_s"] == pytest.approx(3.0, abs=0.01)
    assert {t: c["messages"] for t, c in info["channels"].items()} == reader.topics()
    assert info["channels"][TRUTH_TOPIC]["rate_hz"] == pytest.approx(300.0, rel=1e-3)
    assert info["safe_state_entries"] == 0
    assert info["deadline_misses"] == 0
    assert info["metadata"]["scenario"]["name"] == "pulsed"
    assert "stick_cylinder.dbc" in info["attachments"]
    assert hilcan("trace", "info", runs["pulsed"]) == 0
    text = capsys.readouterr().out
    assert "safe-state entries: 0" in text
    assert "/plant/truth" in text


def test_errors_are_one_line_and_say_what_exists(runs, tmp_path, capsys) -> None:
    def error(*argv: str | Path) -> str:
        assert hilcan(*argv) == 1
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ")
        assert "\n" not in err
        return err

    assert "no such trace file" in error("trace", "info", tmp_path / "missing.mcap")
    (tmp_path / "x.mcap").write_text("not mcap")
    assert "not an MCAP file" in error("trace", "info", tmp_path / "x.mcap")
    msg = error("trace", "info", runs["truncated"])
    assert "truncated" in msg
    assert "hilcan trace recover" in msg
    msg = error("trace", "plot", runs["pulsed"], "--signal", "/plant/truth:nope")
    assert "extension_m" in msg
    assert "load_pin_force_N" in msg
    msg = error("trace", "plot", runs["pulsed"], "--signal", "/plant/tru:extension_m")
    assert "/plant/truth" in msg  # the topics there are
    assert "fig3" in error("trace", "plot", runs["pulsed"], "--preset", "fig4")
    assert "TOPIC:FIELD" in error("trace", "plot", runs["pulsed"], "--signal", "extension_m")


def test_recover_salvages_the_truncated_run(runs, tmp_path, capsys) -> None:
    out = tmp_path / "recovered.mcap"
    assert hilcan("trace", "recover", runs["truncated"], out) == 0
    recovered = TraceReader(out).topics()
    full = TraceReader(runs["position"]).topics()
    assert 0 < recovered[TRUTH_TOPIC] < full[TRUTH_TOPIC]
    assert hilcan("trace", "info", out) == 0


# -- plot --------------------------------------------------------------------------------


def _lines(fig) -> list[tuple[np.ndarray, np.ndarray]]:
    return [(ln.get_xdata(), ln.get_ydata()) for ax in fig.axes for ln in ax.get_lines()]


def test_presets_plot_the_trace_series(runs) -> None:
    def series(key: str, topic: str, field: str) -> tuple[np.ndarray, np.ndarray]:
        return TraceReader(runs[key]).series(topic, field)

    fig = draw("fig3", TraceReader(runs["position"]))
    (x0, y0), (_x1, y1) = _lines(fig)
    t, ld = series("position", INTERNALS_TOPIC, "l_d_m")
    _, l = series("position", INTERNALS_TOPIC, "l_m")
    np.testing.assert_array_equal(x0, t)
    np.testing.assert_array_equal(y0, ld)
    np.testing.assert_array_equal(y1, l)
    assert fig.axes[0].get_ylabel() == "extension (m)"
    assert fig.axes[0].get_xlabel() == "time (s)"

    ((x, y),) = _lines(draw("fig5", TraceReader(runs["environment"])))
    _, ext = series("environment", TRUTH_TOPIC, "extension_m")
    _, f = series("environment", TRUTH_TOPIC, "load_pin_force_N")
    _, c = series("environment", TRUTH_TOPIC, "contact")
    np.testing.assert_array_equal(x, ext[c > 0.5])
    np.testing.assert_array_equal(y, f[c > 0.5])
    assert x.size > 100

    lines = _lines(draw("fig6", TraceReader(runs["sinusoid"])))
    for (_, y), field in zip(lines, ("l0_m", "l_d_m", "l_m"), strict=True):
        np.testing.assert_array_equal(y, series("sinusoid", INTERNALS_TOPIC, field)[1])

    (_, diff), (_, hf) = _lines(draw("fig7", TraceReader(runs["sinusoid"])))
    l0 = series("sinusoid", INTERNALS_TOPIC, "l0_m")[1]
    np.testing.assert_array_equal(diff, l0 - series("sinusoid", INTERNALS_TOPIC, "l_m")[1])
    np.testing.assert_array_equal(hf, series("sinusoid", INTERNALS_TOPIC, "hf_m")[1])

    fig = draw("fig8", TraceReader(runs["pulsed"]))
    *_, (_, force) = _lines(fig)
    np.testing.assert_array_equal(force, series("pulsed", TRUTH_TOPIC, "load_pin_force_N")[1])
    assert fig.axes[1].get_ylabel() == "force (N)"


def test_plot_with_no_option_draws_the_scenarios_own_presets(runs, tmp_path, capsys) -> None:
    for key in ("sinusoid", "pulsed"):
        trace = tmp_path / f"{key}.mcap"
        trace.write_bytes(Path(runs[key]).read_bytes())
        assert hilcan("trace", "plot", trace) == 0
        wrote = sorted(p.name for p in tmp_path.glob(f"{key}-*.png"))
        want = [f"{key}-{p}.png" for p in load_scenario(RUNS[key][0]).presets]
        assert wrote == sorted(want)
        assert all((tmp_path / w).stat().st_size > 1000 for w in want)
    # a preset of another plant is refused, naming this plant's
    capsys.readouterr()
    assert hilcan("trace", "plot", runs["pulsed"], "--preset", "lanzon_fig7") == 1
    assert "fig8" in capsys.readouterr().err


def test_plot_command_writes_pngs(runs, tmp_path) -> None:
    for key, (scenario, _) in RUNS.items():
        for preset in load_scenario(scenario).presets:
            out = tmp_path / f"{preset}.png"
            assert hilcan("trace", "plot", runs[key], "--preset", preset, "-o", out) == 0
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert out.stat().st_size > 10_000
    out = tmp_path / "signals.png"
    argv = [
        "--signal",
        "/plant/truth:extension_m",
        "--signal",
        "/can/decoded/StickSensors:Extension",
    ]
    assert hilcan("trace", "plot", runs["pulsed"], *argv, "-o", out) == 0
    assert out.stat().st_size > 10_000


def test_signal_units_come_from_names_and_the_dbc(runs) -> None:
    reader = TraceReader(runs["pulsed"])
    fig = plots.plot_signals(
        reader,
        [
            plots.Signal.parse("/plant/truth:p_A_Pa"),
            plots.Signal.parse("/can/decoded/StickSensors:LoadPinForce"),
        ],
    )
    assert [ax.get_ylabel() for ax in fig.axes] == ["p_A_Pa (Pa)", "LoadPinForce (N)"]


# -- export, compare, decode -------------------------------------------------------------


def test_export_csv_equals_the_trace(runs, tmp_path, capsys) -> None:
    out = tmp_path / "csv"
    topics = [TRUTH_TOPIC, FRAMES_TOPIC]
    assert hilcan("trace", "export", runs["pulsed"], "--topics", *topics, "-o", out) == 0
    assert "100%" in capsys.readouterr().err  # progress on stderr
    with open(out / "plant_truth.csv") as f:
        rows = list(csv.DictReader(f))
    t, ext = TraceReader(runs["pulsed"]).series(TRUTH_TOPIC, "extension_m")
    assert len(rows) == t.size
    np.testing.assert_array_equal([float(r["extension_m"]) for r in rows], ext)
    np.testing.assert_allclose([float(r["t_s"]) for r in rows], t)
    with open(out / "can_frames.csv") as f:
        first = next(csv.DictReader(f))
    assert {"id", "direction", "node", "data.0"} <= first.keys()


def test_parquet_needs_pyarrow(runs, tmp_path, capsys) -> None:
    code = hilcan("trace", "export", runs["pulsed"], "--format", "parquet", "-o", tmp_path / "pq")
    if parquet_available():
        assert code == 0
    else:
        assert code == 1
        assert "pip install pyarrow" in capsys.readouterr().err


def test_compare_same_run_is_zero_and_other_gains_differ(runs, capsys) -> None:
    assert hilcan("trace", "compare", runs["sinusoid"], runs["sinusoid"]) == 0
    assert "0 of" in capsys.readouterr().out
    assert hilcan("trace", "compare", runs["sinusoid"], runs["sinusoid_kp60"], "--json") == 1
    report = json.loads(capsys.readouterr().out)
    by_name = {f"{s['topic']}:{s['field']}": s for s in report["signals"]}
    ext = by_name["/plant/truth:extension_m"]
    assert ext["past"]
    assert ext["max_abs"] > 1e-4
    assert ext["aligned"] == "identical times"
    # a loose tolerance lets them pass
    assert (
        hilcan(
            "trace",
            "compare",
            runs["sinusoid"],
            runs["sinusoid_kp60"],
            "--topics",
            TRUTH_TOPIC,
            "--tolerance",
            "1",
            "--relative",
        )
        == 0
    )


def test_compare_aligns_runs_of_other_lengths_on_common_times(runs) -> None:
    from can_bridge.trace.export import compare

    a, b = TraceReader(runs["sinusoid"]), TraceReader(runs["position"])
    diffs, _ = compare(a, b, [TRUTH_TOPIC])
    assert diffs
    assert all(d.aligned in ("identical times", "common times") for d in diffs)


def test_decode_with_another_dbc_to_mcap_and_table(runs, tmp_path, capsys) -> None:
    reader = TraceReader(runs["pulsed"])
    dbc_text = reader.attachments()["stick_cylinder.dbc"].data.decode()
    # another DBC: the extension scaled in mm instead of m (a revision of the database)
    other = tmp_path / "other.dbc"
    other.write_text(
        dbc_text.replace(
            'SG_ Extension : 24|20@1+ (1e-06,0) [0|1] "m"',
            'SG_ Extension : 24|20@1+ (0.001,0) [0|1000] "mm"',
        )
    )
    out = tmp_path / "redecoded.mcap"
    assert hilcan("trace", "decode", runs["pulsed"], "--dbc", other, "-o", out) == 0
    new = TraceReader(out)
    _, mm = new.series("/can/decoded/StickSensors", "Extension")
    _, m = reader.series("/can/decoded/StickSensors", "Extension")
    assert mm.size == m.size  # each StickSensors frame once (as the bridge sent it)
    np.testing.assert_allclose(mm, 1e3 * m, rtol=1e-9)
    assert new.topics()[TRUTH_TOPIC] == reader.topics()[TRUTH_TOPIC]
    assert "other.dbc" in new.attachments()
    table = tmp_path / "t.csv"
    assert hilcan("trace", "decode", runs["pulsed"], "--dbc", other, "-o", table) == 0
    with open(table) as f:
        rows = [r for r in csv.DictReader(f) if r["message"] == "StickSensors"]
    np.testing.assert_allclose([float(r["Extension"]) for r in rows], mm)


# -- identify ----------------------------------------------------------------------------


def test_identify_position_recovers_the_paper_pole(runs, capsys) -> None:
    assert hilcan("identify", "position", runs["position"], "--json") == 0
    result = json.loads(capsys.readouterr().out)
    assert result["a_per_s"] == pytest.approx(A_PAPER, rel=0.10)
    assert result["fit"] > 0.8  # the first-order model predicts the response (Fig 4)


def test_identify_environment_recovers_the_fmu_rope(runs, capsys) -> None:
    params = TraceReader(runs["environment"]).metadata()["plant_parameters"]
    k_true = float(params["rope_stiffness_N_m"])
    b_true = float(params["rope_damping_Ns_m"])
    for source in ("sensors", "truth"):
        assert (
            hilcan("identify", "environment", runs["environment"], "--source", source, "--json")
            == 0
        )
        result = json.loads(capsys.readouterr().out)
        assert result["K_e_N_per_m"] == pytest.approx(k_true, rel=0.05)
        assert result["B_e_Ns_per_m"] == pytest.approx(b_true, rel=0.05)
        assert result["contact_point_m"] == pytest.approx(float(params["rope_contact_m"]), abs=1e-3)


# -- replay, record ----------------------------------------------------------------------


def test_replayed_bridge_side_is_answered_by_a_controller(runs) -> None:
    reader = TraceReader(runs["pulsed"])
    scenario = with_overrides(load_scenario("pulsed"), duration_s=RUNS["pulsed"][1])
    channel = f"replay-{id(reader)}"
    controller_bus = can.Bus(interface="virtual", channel=channel)
    player_bus = can.Bus(interface="virtual", channel=channel)
    stats: dict[str, object] = {}

    def controller() -> None:
        stats["c"] = run_controller(
            scenario,
            controller_bus,
            None,
            max_cycles=scenario.n_ticks,
            sensor_timeout_s=2.0,
            idle_exit_s=3.0,
        )

    thread = threading.Thread(target=controller, daemon=True)
    thread.start()
    try:
        result = replay(reader, player_bus, "bridge", lockstep=True, timeout_s=2.0)
        thread.join(10.0)
    finally:
        controller_bus.shutdown()
        player_bus.shutdown()
    assert not thread.is_alive()
    assert result.timeouts == 0
    assert result.received >= scenario.n_ticks  # a ValveCommand for every sensor cycle
    assert stats["c"].cycles == scenario.n_ticks


def test_record_a_live_bus_and_identify_from_it(runs, tmp_path) -> None:
    """A passive recording of the replayed bridge side is a trace like a run's."""
    source = TraceReader(runs["environment"])
    channel = f"record-{id(source)}"
    recorder_bus = can.Bus(interface="virtual", channel=channel)
    player_bus = can.Bus(interface="virtual", channel=channel)
    out = tmp_path / "recorded.mcap"
    stop = threading.Event()
    result: dict[str, object] = {}
    thread = threading.Thread(
        target=lambda: result.update(r=record(recorder_bus, out, stop=stop)), daemon=True
    )
    thread.start()
    try:
        sent = replay(source, player_bus, "bridge", speed=4.0)
        time.sleep(0.5)  # let the recorder take the last frames off its queue
        stop.set()
        thread.join(5.0)
    finally:
        recorder_bus.shutdown()
        player_bus.shutdown()
    rec = TraceReader(out)
    assert result["r"].frames == sent.sent
    assert rec.topics()[FRAMES_TOPIC] == sent.sent
    assert "stick_cylinder.dbc" in rec.attachments()
    _, ext = rec.series("/can/decoded/StickSensors", "Extension")
    np.testing.assert_array_equal(
        ext, source.series("/can/decoded/StickSensors", "Extension")[1][-ext.size :]
    )
    # identification works on it (wall-clock stamps: K_e is robust, B_e is not checked here)
    from hilcan.commands.identify import identify_environment

    est = identify_environment(rec, "sensors", 50.0, None)
    assert est["K_e_N_per_m"] == pytest.approx(2.5e5, rel=0.05)


def test_trace_errors_are_hilcan_errors() -> None:
    assert issubclass(TraceError, ValueError)
    with pytest.raises(plots.PlotError):
        plots.Signal.parse("no-colon")
