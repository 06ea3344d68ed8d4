"""The 3-D view in Foxglove (can_bridge/trace/view3d.py): a lockstep run of an arm plant
leaves a trace with the URDF attached and on ``/robot_description``, and ``/tf`` with one
``foxglove.FrameTransform`` per URDF link per view cycle whose chain is pinocchio's
placement of the recorded joint positions."""

from __future__ import annotations

import json
import math
from pathlib import Path

import jsonschema
import numpy as np
import pinocchio as pin
import pytest
from mcap.reader import make_reader

from can_bridge.bus import BusConfig
from can_bridge.sections import with_overrides
from can_bridge.trace import TRUTH_TOPIC, TraceReader, TraceWriter, merge
from can_bridge.trace.view3d import (
    FRAME_TRANSFORM_SCHEMA,
    ROBOT_DESCRIPTION_TOPIC,
    TF_TOPIC,
    VIEW_METADATA,
    load_view,
    view_every,
)
from hilcan import launcher
from hilcan.errors import ConfigError, TraceError
from hilcan.scenario import load_scenario

ROOT = Path(__file__).parent.parent
#: scenario, run length (s), its URDF, the frames the chains end in, the root link
CASES = {
    "payload_static_hold": (0.4, "payload_arm/payload_arm.urdf", ("tool0", "payload"), "world"),
    "arm_circle": (1.2, "two_link_arm/two_link_arm.urdf", ("end_effector",), "base_link"),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def run(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory):
    name = request.param
    duration, urdf, tips, root = CASES[name]
    scenario = with_overrides(load_scenario(name), duration_s=duration)
    out = tmp_path_factory.mktemp(name) / f"{name}.mcap"
    config = BusConfig(interface="virtual", channel=f"hilcan-test-3d-{name}")
    launcher.run(scenario, config, out, show_progress=False, say=lambda _: None)
    return name, scenario, out, ROOT / "plant_fmu" / urdf, tips, root


def _tf_by_time(path: Path) -> dict[int, dict[str, dict]]:
    """/tf messages by log time, then by child frame."""
    out: dict[int, dict[str, dict]] = {}
    with open(path, "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=[TF_TOPIC]):
            tf = json.loads(message.data)
            out.setdefault(message.log_time, {})[tf["child_frame_id"]] = tf
    return out


def _matrix(tf: dict) -> np.ndarray:
    """4x4 homogeneous transform of a FrameTransform (own quaternion algebra)."""
    x, y, z, w = (tf["rotation"][c] for c in "xyzw")
    assert math.isclose(x * x + y * y + z * z + w * w, 1.0, abs_tol=1e-12)
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = [tf["translation"][c] for c in "xyz"]
    return m


def _chain(cycle: dict[str, dict], tip: str, root: str) -> np.ndarray:
    """The tip frame's pose in the root frame, composed from one cycle's transforms."""
    m, frame = np.eye(4), tip
    while frame != root:
        tf = cycle[frame]
        m = _matrix(tf) @ m
        frame = tf["parent_frame_id"]
    return m


def test_mcap_reads_the_trace_and_its_3d_channels(run) -> None:
    _, _, out, _, _, _ = run
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        n = sum(1 for _ in reader.iter_messages())
    assert n == sum(summary.statistics.channel_message_counts.values())
    kinds = {
        c.topic: (c.message_encoding, summary.schemas[c.schema_id].name)
        for c in summary.channels.values()
    }
    assert kinds[TF_TOPIC] == ("json", "foxglove.FrameTransform")
    assert kinds[ROBOT_DESCRIPTION_TOPIC] == ("json", "std_msgs/String")


def test_the_urdf_is_attached_and_published_and_parses(run) -> None:
    name, _, out, urdf, _, _ = run
    reader = TraceReader(out)
    attached = reader.attachments()[urdf.name].data
    assert attached == urdf.read_bytes()  # the plant's file itself
    model = pin.buildModelFromXML(attached.decode())
    (description,) = [m for _, _, m in reader.messages([ROBOT_DESCRIPTION_TOPIC])]
    shown = pin.buildModelFromXML(description["data"])
    # the published URDF is the same machine (shapes added only): same joints and frames
    assert list(shown.names) == list(model.names)
    q = pin.randomConfiguration(model, -np.ones(model.nq), np.ones(model.nq))
    d1, d2 = model.createData(), shown.createData()
    pin.framesForwardKinematics(model, d1, q)
    pin.framesForwardKinematics(shown, d2, q)
    for frame in model.frames:
        j = shown.getFrameId(frame.name, frame.type)
        assert np.allclose(
            d1.oMf[model.getFrameId(frame.name, frame.type)].homogeneous, d2.oMf[j].homogeneous
        )
    assert description["data"].count("<visual>") > model.njoints
    if name == "payload_static_hold":  # the payload: the uniform box of its URDF inertia
        sizes = [
            line.split('"')[1] for line in description["data"].splitlines() if "<box size=" in line
        ]
        assert len(sizes) == 1
        assert np.allclose([float(v) for v in sizes[0].split()], [0.612, 0.397, 0.300], atol=5e-4)


def test_transforms_validate_and_come_once_per_link_per_view_cycle(run) -> None:
    name, scenario, out, urdf, _, root = run
    reader = TraceReader(out)
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    (channel,) = [c for c in summary.channels.values() if c.topic == TF_TOPIC]
    schema = json.loads(summary.schemas[channel.schema_id].data)
    assert schema == FRAME_TRANSFORM_SCHEMA
    validator = jsonschema.Draft202012Validator(schema)
    tfs = _tf_by_time(out)
    for cycle in tfs.values():
        for tf in cycle.values():
            validator.validate(tf)
    # every link but the root, in every view cycle
    model_links = {
        f.name for f in pin.buildModelFromUrdf(str(urdf)).frames if f.type == pin.FrameType.BODY
    }
    links = model_links - {root}
    assert all(set(cycle) == links for cycle in tfs.values())
    assert sum(len(c) for c in tfs.values()) == reader.topics()[TF_TOPIC]  # one each
    # the view cycles: k % every == 0, at most 100 Hz (500 Hz -> every 5th, 250 Hz -> 3rd)
    every = int(reader.metadata()[VIEW_METADATA]["every"])
    assert every == {"payload_static_hold": 5, "arm_circle": 3}[name]
    assert every == view_every(scenario.run.rate_hz, scenario.n_ticks)
    truth_t, _ = reader.series(TRUTH_TOPIC, "q_1_rad")
    ticks = np.rint(truth_t / scenario.dt_s).astype(int)
    assert len(tfs) == int(np.sum(ticks % every == 0)) == math.ceil(scenario.n_ticks / every)
    # stamped with their log time (Foxglove's playback clock): anchor + plant time
    anchor = int(reader.metadata()["hilcan.clock"]["anchor_ns"])
    with open(out, "rb") as f:
        for _, _, message in make_reader(f).iter_messages(topics=[TF_TOPIC]):
            stamp = json.loads(message.data)["timestamp"]
            assert stamp["sec"] * 1_000_000_000 + stamp["nsec"] == message.log_time
            assert message.log_time == anchor + message.publish_time
            assert message.publish_time % round(every * scenario.dt_s * 1e9) == 0


def test_the_chain_is_pinocchios_placement_of_the_recorded_joints(run) -> None:
    """Composed from one cycle's /tf messages, the tip's pose in the root frame equals
    pinocchio's placement computed here from the /plant/truth joint angles, within 1e-9."""
    _, _, out, urdf, tips, root = run
    model = pin.buildModelFromUrdf(str(urdf))
    data = model.createData()
    reader = TraceReader(out)
    anchor = int(reader.metadata()["hilcan.clock"]["anchor_ns"])
    truth = {t: m for _, t, m in reader.messages([TRUTH_TOPIC])}
    tfs = _tf_by_time(out)
    stamps = sorted(tfs)
    poses = []
    for stamp in (stamps[len(stamps) // 2], stamps[-1]):
        record = truth[stamp - anchor]
        q = np.array([record[f"q_{i}_rad"] for i in range(1, model.nq + 1)])
        pin.framesForwardKinematics(model, data, q)
        for frame in tips:
            expected = data.oMf[model.getFrameId(frame, pin.FrameType.BODY)].homogeneous
            got = _chain(tfs[stamp], frame, root)
            assert np.max(np.abs(got - expected)) < 1e-9, frame
        poses.append(got)
    if tips == ("end_effector",):  # the arm moves: the chain is not a constant
        assert np.linalg.norm(poses[0][:3, 3] - poses[1][:3, 3]) > 1e-3


def test_merging_a_merged_trace_adds_no_transforms(run, tmp_path: Path) -> None:
    _, _, out, _, _, _ = run
    again = merge([out], tmp_path / "again.mcap")
    assert again.messages == sum(TraceReader(out).topics().values())
    assert (
        TraceReader(tmp_path / "again.mcap").topics()[TF_TOPIC]
        == TraceReader(out).topics()[TF_TOPIC]
    )


def test_a_view_file_is_checked_whole(tmp_path: Path) -> None:
    urdf = ROOT / "plant_fmu" / "payload_arm" / "payload_arm.urdf"
    view = tmp_path / "view3d.toml"
    view.write_text(
        f'urdf = "{urdf}"\n'
        "[joints]\n"
        'shoulder_pan_joint = "q_1_rad"\n'
        'shoulder_lift_joint = "no_such_output"\n'
        'elbow = "q_3_rad"\n'
        'ee_fixed_joint = "q_4_rad"\n'
        "[look]\n"
        'boxes = ["base", "nowhere"]\n'
    )
    outputs = [f"q_{i}_rad" for i in range(1, 7)]
    with pytest.raises(ConfigError) as err:
        load_view(view, outputs)
    text = str(err.value)
    for part in (
        "no output 'no_such_output'",
        "[joints] elbow: the URDF has no such joint",
        "ee_fixed_joint: a fixed joint does not move",
        "the moving joint wrist_1_joint has no output",
        "link 'base' has no uniform box's inertia",
        "no link 'nowhere'",
    ):
        assert part in text, (part, text)


def test_a_fixed_schema_message_is_checked(tmp_path: Path) -> None:
    with TraceWriter(tmp_path / "t.mcap", flush_interval_s=0) as trace:
        with pytest.raises(TraceError, match="reserved"):
            trace.message(0, "/events", {"title": "x"}, {})
        with pytest.raises(TraceError, match="title"):
            trace.message(0, "/x", {"type": "object"}, {})
        with pytest.raises(TraceError, match="not JSON"):
            trace.message(0, "/x", {"title": "x"}, {"v": math.nan})
        trace.message(5, "/x", {"title": "x"}, {"v": 1})
    ((topic, t, message),) = list(TraceReader(tmp_path / "t.mcap").messages(["/x"]))
    assert (topic, t, message) == ("/x", 5, {"v": 1})


def test_a_redecoded_copy_keeps_the_3d_view(run, tmp_path: Path) -> None:
    """``hilcan trace decode --out x.mcap`` copies /tf and /robot_description as they are."""
    from can_bridge.trace.export import FrameDecoder, redecode_to_mcap

    name, scenario, out, _, _, _ = run
    dbc = ROOT / "can_bridge" / "machines" / scenario.run.plant / f"{scenario.run.plant}.dbc"
    copy = tmp_path / f"{name}-redecoded.mcap"
    redecode_to_mcap(TraceReader(out), FrameDecoder(dbc), copy)
    before, after = TraceReader(out), TraceReader(copy)
    for topic in (TF_TOPIC, ROBOT_DESCRIPTION_TOPIC):
        assert list(after.messages([topic])) == list(before.messages([topic]))
    assert _tf_by_time(copy) == _tf_by_time(out)  # log times (the stamps) kept too


def test_the_layout_shows_what_the_trace_holds(run) -> None:
    """The machine's layout: a 3-D panel on the URDF's root frame with /robot_description
    shown, and plots whose every path is a field of the run's trace."""
    _, scenario, out, _, _, root = run
    layout = json.loads(
        (ROOT / "can_bridge" / "machines" / scenario.run.plant / "foxglove_layout.json").read_text()
    )
    panels = layout["configById"]
    (three_d,) = [v for k, v in panels.items() if k.startswith("3D!")]
    assert three_d["followTf"] == root
    assert three_d["topics"][ROBOT_DESCRIPTION_TOPIC]["visible"] is True
    reader = TraceReader(out)
    fields = {t: set(next(m for _, _, m in reader.messages([t]))) for t in reader.topics()}
    paths = [p["value"] for k, v in panels.items() if k.startswith("Plot!") for p in v["paths"]]
    assert len(paths) >= 8
    for path in paths:
        topic, field = path.rsplit(".", 1)
        assert field in fields.get(topic, set()), path

    def leaves(node: object) -> list[str]:
        if isinstance(node, str):
            return [node]
        assert isinstance(node, dict)
        return leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)


def test_the_shapes_join_the_frames(run) -> None:
    """Each link cylinder of the published URDF runs from its link's origin to a child
    joint's origin (its pose through pinocchio's own rpy convention)."""
    import xml.etree.ElementTree as ET

    _, _, out, urdf, _, _ = run
    (description,) = [m for _, _, m in TraceReader(out).messages([ROBOT_DESCRIPTION_TOPIC])]
    shown = ET.fromstring(description["data"])
    origins: dict[str, list[np.ndarray]] = {}
    for joint in ET.fromstring(urdf.read_text()).findall("joint"):
        xyz = joint.find("origin").get("xyz")  # type: ignore[union-attr]
        origins.setdefault(joint.find("parent").get("link"), []).append(  # type: ignore[union-attr]
            np.array([float(v) for v in xyz.split()])
        )
    n = 0
    for link in shown.findall("link"):
        for visual in link.findall("visual"):
            if visual.find("material").get("name") != "hilcan_link":  # type: ignore[union-attr]
                continue
            origin = visual.find("origin")
            mid = np.array([float(v) for v in origin.get("xyz").split()])  # type: ignore[union-attr]
            rpy = np.array([float(v) for v in origin.get("rpy").split()])  # type: ignore[union-attr]
            length = float(visual.find("geometry/cylinder").get("length"))  # type: ignore[union-attr, arg-type]
            axis = pin.rpy.rpyToMatrix(*rpy)[:, 2]
            start, end = mid - axis * length / 2, mid + axis * length / 2
            assert np.allclose(start, 0.0, atol=1e-8)
            assert any(np.allclose(end, o, atol=1e-8) for o in origins[link.get("name")])
            n += 1
    assert n >= 2
