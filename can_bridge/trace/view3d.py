"""The machine in 3-D in its trace, as Foxglove's 3-D panel shows it.

A machine folder that holds a ``view3d.toml`` (see :func:`load_view`) gets, in the trace of
every run:

- its URDF as an attachment (the file itself, byte for byte);
- ``/robot_description``: one message ``{"data": <URDF text>}`` (schema ``std_msgs/String``,
  the name Foxglove's 3-D panel takes a URDF topic by) at the start of the run. Foxglove's
  panel loads the URDF published on that topic. Its text is the URDF with primitive
  ``<visual>`` shapes added, drawn from the URDF's own numbers (:func:`display_urdf`): a
  cylinder from each link's origin to each of its child joints, a disc on each moving
  joint's axis, and the links named in ``boxes`` as the uniform box of their inertia. A
  plant URDF carries inertias and frames only, no meshes;
- ``/tf``: one ``foxglove.FrameTransform`` per URDF joint (its child link in its parent
  link) per view cycle, from pinocchio's forward kinematics of the joint positions the plant
  reports (``/plant/truth``: the plant's true state, not the quantised sensor frames).
  :func:`~can_bridge.trace.merge` computes them when it merges the run's traces, from the
  ``hilcan.view3d`` metadata record and the URDF the bridge attached: the loop, the writer
  thread and the writer process do no work for the view.

Time: the 3-D panel looks a transform up at the playback time by the transform's
``timestamp`` field, and plays a file by log time. A ``/tf`` message's ``timestamp`` is
therefore its log time (anchor + plant time in lockstep, the receive time in realtime), not
plant time as on hilcan's other topics; its publish time is plant time, as everywhere.

View rate: every ``every``-th cycle (``k % every == 0``; in a realtime run that skipped
cycles, the first recorded ``every`` cycles after the last), at most :data:`VIEW_RATE_HZ` and
at most :data:`MAX_SAMPLES` per link in a run (Foxglove keeps 10,000 transforms per frame;
between two it interpolates).
"""

from __future__ import annotations

import json
import math
import tomllib
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hilcan.errors import ConfigError

from ._schema import TIME_SCHEMA

if TYPE_CHECKING:
    from .writer import TraceWriter

#: Topic of the transforms.
TF_TOPIC = "/tf"
#: Topic of the URDF, where Foxglove's 3-D panel looks for one.
ROBOT_DESCRIPTION_TOPIC = "/robot_description"
#: Metadata record that asks :func:`~can_bridge.trace.merge` for the transforms.
VIEW_METADATA = "hilcan.view3d"
#: Name of a machine folder's view declaration.
VIEW_FILE = "view3d.toml"

#: Highest rate of the transforms, Hz (Foxglove draws at 60 Hz at most).
VIEW_RATE_HZ = 100.0
#: Most transforms per link in one run (Foxglove's transform history per frame is 10,000).
MAX_SAMPLES = 10_000

FRAME_TRANSFORM_SCHEMA: dict[str, Any] = {
    "title": "foxglove.FrameTransform",
    "description": "The pose of a child frame in its parent frame",
    "type": "object",
    "properties": {
        "timestamp": TIME_SCHEMA,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": {
            "title": "foxglove.Vector3",
            "description": "Origin of the child frame in the parent frame, m",
            "type": "object",
            "properties": {c: {"type": "number"} for c in "xyz"},
            "required": list("xyz"),
        },
        "rotation": {
            "title": "foxglove.Quaternion",
            "description": "Orientation of the child frame in the parent frame",
            "type": "object",
            "properties": {c: {"type": "number"} for c in "xyzw"},
            "required": list("xyzw"),
        },
    },
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
}

ROBOT_DESCRIPTION_SCHEMA: dict[str, Any] = {
    "title": "std_msgs/String",
    "description": "A URDF, as ROS's robot_description topic carries it",
    "type": "object",
    "properties": {"data": {"type": "string"}},
    "required": ["data"],
}

_MOVING = ("revolute", "continuous", "prismatic")
_LINK_RGBA = "0.62 0.66 0.72 1"
_JOINT_RGBA = "0.25 0.28 0.33 1"
_BOX_RGBA = "0.85 0.55 0.15 1"
#: A FrameTransform message's JSON text: head, frame names, tail (7 numbers: x y z qx qy qz qw).
_TF_HEAD = '{"timestamp":{"sec":%d,"nsec":%d},"parent_frame_id":'
_TF_TAIL = '"translation":{"x":%r,"y":%r,"z":%r},"rotation":{"x":%r,"y":%r,"z":%r,"w":%r}}'


@dataclass(frozen=True)
class UrdfJoint:
    """One ``<joint>`` of a URDF: what the view needs of it."""

    name: str
    kind: str
    parent: str
    child: str
    xyz: tuple[float, ...]
    """Origin of the child link in the parent link, m."""
    axis: tuple[float, ...]
    """Axis of motion in the child link."""


@dataclass(frozen=True)
class View3D:
    """A machine's 3-D view: its URDF and where the trace holds its joint positions.

    Attributes
    ----------
    urdf_path : Path
        The URDF file.
    urdf_text : str
        Its text.
    joints : dict
        URDF joint name to the plant output (a ``/plant/truth`` field) that is its position
        (rad, or m for a prismatic joint), every moving joint of the URDF.
    link_radius_m : float
        Radius of the cylinders drawn along the links, m.
    boxes : tuple of str
        Links drawn as the uniform box of their inertia.
    """

    urdf_path: Path
    urdf_text: str
    joints: dict[str, str]
    link_radius_m: float
    boxes: tuple[str, ...]


def _floats(text: str | None, default: tuple[float, ...]) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split()) if text else default


def urdf_joints(root: ET.Element) -> list[UrdfJoint]:
    """The joints of a parsed URDF, in file order."""
    out: list[UrdfJoint] = []
    for joint in root.findall("joint"):
        origin = joint.find("origin")
        axis = joint.find("axis")
        parent, child = joint.find("parent"), joint.find("child")
        out.append(
            UrdfJoint(
                name=joint.get("name", ""),
                kind=joint.get("type", ""),
                parent=parent.get("link", "") if parent is not None else "",
                child=child.get("link", "") if child is not None else "",
                xyz=_floats(origin.get("xyz") if origin is not None else None, (0.0,) * 3),
                axis=_floats(axis.get("xyz") if axis is not None else None, (1.0, 0.0, 0.0)),
            )
        )
    return out


def load_view(path: str | Path, outputs: Sequence[str]) -> View3D:
    """Read and check a machine's ``view3d.toml``.

    The file::

        urdf = "plant_fmu:my_arm/my_arm.urdf"   # package:path, or relative to it
        [joints]              # URDF joint = the plant output that is its position
        shoulder_pan_joint = "q_1_rad"
        [look]
        link_radius_m = 0.05  # cylinders along the links, m
        boxes = ["payload"]   # links drawn as the uniform box of their inertia

    Parameters
    ----------
    path
        The file.
    outputs
        The plant's output variables (the fields of ``/plant/truth``).

    Returns
    -------
    View3D
        The view.

    Raises
    ------
    ConfigError
        Every problem at once: an unreadable file or URDF, a joint the URDF does not have or
        that does not move, a moving joint with no output, an output the plant does not
        have, a box link without a box's inertia.
    """
    from can_bridge.tomlcheck import resolve_file

    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read the 3-D view: {exc}") from exc
    problems: list[str] = []
    unknown = set(data) - {"urdf", "joints", "look"}
    problems += [f"{path}: unknown key {k!r}" for k in sorted(unknown)]
    if not isinstance(data.get("urdf"), str) or not data["urdf"]:
        raise ConfigError(f'{path}: needs urdf = "<package:path or file>"')
    urdf_path = resolve_file(data["urdf"], path.parent)
    try:
        urdf_text = urdf_path.read_text(encoding="utf-8")
        root = ET.fromstring(urdf_text)
    except (OSError, ET.ParseError) as exc:
        raise ConfigError(f"{path}: urdf {data.get('urdf')!r}: {exc}") from exc
    joints = {str(k): str(v) for k, v in dict(data.get("joints", {})).items()}
    by_name = {j.name: j for j in urdf_joints(root)}
    for name, field in joints.items():
        joint = by_name.get(name)
        if joint is None:
            problems.append(f"{path}: [joints] {name}: the URDF has no such joint")
        elif joint.kind not in _MOVING:
            problems.append(f"{path}: [joints] {name}: a {joint.kind} joint does not move")
        if field not in outputs:
            problems.append(f"{path}: [joints] {name}: the plant has no output {field!r}")
    for joint in by_name.values():
        if joint.kind in ("floating", "planar"):
            problems.append(f"{path}: URDF joint {joint.name}: {joint.kind} joints not shown")
        elif joint.kind in _MOVING and joint.name not in joints:
            problems.append(f"{path}: [joints]: the moving joint {joint.name} has no output")
    look = dict(data.get("look", {}))
    radius = look.get("link_radius_m", 0.02)
    if not isinstance(radius, int | float) or not radius > 0:
        problems.append(f"{path}: [look] link_radius_m must be a positive number (m)")
        radius = 0.02
    boxes = tuple(str(b) for b in look.get("boxes", []))
    links = {link.get("name"): link for link in root.findall("link")}
    for name in boxes:
        if name not in links:
            problems.append(f"{path}: [look] boxes: the URDF has no link {name!r}")
        elif _box_size(links[name]) is None:
            problems.append(
                f"{path}: [look] boxes: link {name!r} has no uniform box's inertia "
                "(a mass, a diagonal inertia, and each moment less than the other two's sum)"
            )
    if problems:
        raise ConfigError("\n".join(problems))
    return View3D(urdf_path, urdf_text, joints, float(radius), boxes)


def _box_size(link: ET.Element) -> tuple[float, float, float] | None:
    """The edges (m) of the uniform box with the link's mass and inertia, or None."""
    inertial = link.find("inertial")
    if inertial is None:
        return None
    mass_el, inertia = inertial.find("mass"), inertial.find("inertia")
    if mass_el is None or inertia is None:
        return None
    m = float(mass_el.get("value", "0"))
    i = {k: float(inertia.get(k, "0")) for k in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")}
    if m <= 0 or any(i[k] != 0 for k in ("ixy", "ixz", "iyz")):
        return None
    # I_xx = m (b^2 + c^2) / 12 and its two siblings, solved for the edges a, b, c
    squares = (
        6 * (i["iyy"] + i["izz"] - i["ixx"]) / m,
        6 * (i["ixx"] + i["izz"] - i["iyy"]) / m,
        6 * (i["ixx"] + i["iyy"] - i["izz"]) / m,
    )
    if min(squares) <= 0:
        return None
    return (math.sqrt(squares[0]), math.sqrt(squares[1]), math.sqrt(squares[2]))


def _rpy_of_z_onto(d: Sequence[float]) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw of a rotation that turns the z axis onto the direction ``d``
    (R = Rz(yaw) Ry(pitch): R z = (sin p cos y, sin p sin y, cos p))."""
    n = math.sqrt(sum(c * c for c in d))
    x, y, z = (c / n for c in d)
    return (0.0, math.acos(max(-1.0, min(1.0, z))), math.atan2(y, x))


def _num(*values: float) -> str:
    """Numbers as a URDF attribute (9 significant digits: far below what a viewer shows)."""
    return " ".join(f"{float(v):.9g}" for v in values)


def _visual(
    parent: ET.Element, xyz: Sequence[float], rpy: Sequence[float], shape: ET.Element, mat: str
) -> None:
    visual = ET.SubElement(parent, "visual")
    ET.SubElement(visual, "origin", xyz=_num(*xyz), rpy=_num(*rpy))
    ET.SubElement(visual, "geometry").append(shape)
    ET.SubElement(visual, "material", name=mat)


def display_urdf(view: View3D) -> str:
    """The view's URDF with primitive ``<visual>`` shapes added (frames and inertias as
    they are; existing visuals kept).

    Each link gets a cylinder of ``link_radius_m`` from its origin to the origin of each of
    its child joints (not into a box link), each moving joint a disc on its axis, each box
    link the uniform box of its inertia at its centre of mass.
    """
    root = ET.fromstring(view.urdf_text)
    r = view.link_radius_m
    for name, rgba in (
        ("hilcan_link", _LINK_RGBA),
        ("hilcan_joint", _JOINT_RGBA),
        ("hilcan_box", _BOX_RGBA),
    ):
        material = ET.Element("material", name=name)
        ET.SubElement(material, "color", rgba=rgba)
        root.insert(0, material)
    root.insert(
        0,
        ET.Comment(
            f" {view.urdf_path.name} with shapes drawn by hilcan (can_bridge/trace/view3d.py) "
        ),
    )
    links = {link.get("name"): link for link in root.findall("link")}
    drawn: set[tuple[str, tuple[float, ...]]] = set()
    for joint in urdf_joints(root):
        parent = links.get(joint.parent)
        length = math.sqrt(sum(c * c for c in joint.xyz))
        key = (joint.parent, joint.xyz)
        # (two frames at one place, tool0 and ee_link: one cylinder)
        if (
            parent is not None
            and length > 1e-9
            and joint.child not in view.boxes
            and key not in drawn
        ):
            drawn.add(key)
            shape = ET.Element("cylinder", radius=_num(r), length=_num(length))
            mid = [c / 2 for c in joint.xyz]
            _visual(parent, mid, _rpy_of_z_onto(joint.xyz), shape, "hilcan_link")
        child = links.get(joint.child)
        if child is not None and joint.kind in _MOVING:
            shape = ET.Element("cylinder", radius=_num(1.4 * r), length=_num(2.2 * r))
            _visual(child, (0.0, 0.0, 0.0), _rpy_of_z_onto(joint.axis), shape, "hilcan_joint")
    for name in view.boxes:
        link = links[name]
        size = _box_size(link)
        assert size is not None  # load_view checked it
        inertial = link.find("inertial")
        origin = inertial.find("origin") if inertial is not None else None
        xyz = _floats(origin.get("xyz") if origin is not None else None, (0.0,) * 3)
        rpy = _floats(origin.get("rpy") if origin is not None else None, (0.0,) * 3)
        shape = ET.Element("box", size=_num(*size))
        _visual(link, xyz, rpy, shape, "hilcan_box")
    ET.indent(root)
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def view_every(rate_hz: float, n_ticks: int) -> int:
    """Every how many cycles a view cycle comes: at most :data:`VIEW_RATE_HZ`, at most
    :data:`MAX_SAMPLES` in ``n_ticks`` cycles."""
    return max(1, math.ceil(rate_hz / VIEW_RATE_HZ - 1e-9), math.ceil(n_ticks / MAX_SAMPLES))


def record_view(
    trace: TraceWriter, view: View3D, dt_s: float, every: int, source: str = "/plant/truth"
) -> None:
    """Put a view into a node's trace: the URDF attached, ``/robot_description`` at t = 0,
    and the ``hilcan.view3d`` record that :func:`~can_bridge.trace.merge` makes ``/tf`` from.

    Parameters
    ----------
    trace
        The bridge's trace.
    view
        The machine's view.
    dt_s
        The run's step, s.
    every
        A view cycle every this many cycles (:func:`view_every`).
    source
        Topic whose records hold the joint positions.
    """
    trace.attach(view.urdf_path.name, view.urdf_text.encode(), "application/xml")
    trace.message(
        0,
        ROBOT_DESCRIPTION_TOPIC,
        ROBOT_DESCRIPTION_SCHEMA,
        {"data": display_urdf(view)},
    )
    trace.metadata(
        VIEW_METADATA,
        {
            "urdf": view.urdf_path.name,
            "source": source,
            "joints": json.dumps(view.joints),
            "dt_ns": str(round(dt_s * 1e9)),
            "every": str(every),
        },
    )


class LinkTransforms:
    """The pose of every URDF link in its parent link, from the joint positions, by
    pinocchio's forward kinematics.

    A fixed joint's pose does not depend on the positions: it is computed once (and its
    message text made once, but for the time stamp).

    Parameters
    ----------
    urdf_text
        The URDF.
    joints
        URDF joint name to the record field that holds its position (rad or m).

    Raises
    ------
    ConfigError
        The URDF does not parse, or a joint is missing from it.
    """

    def __init__(self, urdf_text: str, joints: Mapping[str, str]) -> None:
        import pinocchio as pin

        self._pin = pin
        try:
            self.model = pin.buildModelFromXML(urdf_text)
        except (RuntimeError, ValueError) as exc:
            raise ConfigError(f"the view's URDF does not parse: {exc}") from exc
        self.data = self.model.createData()
        self._q = pin.neutral(self.model)
        self._slots: list[tuple[str, int, int]] = []  # field, idx_q, nq
        for name, field in joints.items():
            if not self.model.existJointName(name):
                raise ConfigError(f"the view's URDF has no joint {name!r}")
            joint = self.model.joints[self.model.getJointId(name)]
            self._slots.append((field, joint.idx_q, joint.nq))
        body = pin.FrameType.BODY
        #: Per URDF joint, in file order: parent link, child link, their frame ids, moving.
        self.edges: list[tuple[str, str, int, int, bool]] = [
            (
                j.parent,
                j.child,
                self.model.getFrameId(j.parent, body),
                self.model.getFrameId(j.child, body),
                j.kind in _MOVING,
            )
            for j in urdf_joints(ET.fromstring(urdf_text))
        ]
        pin.framesForwardKinematics(self.model, self.data, self._q)
        self._fixed = {
            n: self._pose(p, c) for n, (_, _, p, c, moving) in enumerate(self.edges) if not moving
        }
        # per edge: the message's %-template (a fixed joint's pose in it already)
        self._formats: list[str] = []
        for n, (parent, child, _, _, moving) in enumerate(self.edges):
            names = f'{json.dumps(parent)},"child_frame_id":{json.dumps(child)},'
            tail = _TF_TAIL % self._fixed[n] if not moving else _TF_TAIL
            self._formats.append(_TF_HEAD + names.replace("%", "%%") + tail)

    def _pose(self, parent_frame: int, child_frame: int) -> tuple[float, ...]:
        oMf = self.data.oMf
        pose = self._pin.SE3ToXYZQUAT(oMf[parent_frame].actInv(oMf[child_frame]))
        return tuple(pose.tolist())

    def positions(self, values: Mapping[str, Any]) -> Any | None:
        """The configuration vector q of a record (a numpy array, reused), or None when a
        position is missing or not finite."""
        q = self._q
        for field, idx, nq in self._slots:
            value = values.get(field)
            if not isinstance(value, int | float) or not math.isfinite(value):
                return None
            if nq == 2:  # a continuous joint: (cos, sin)
                q[idx], q[idx + 1] = math.cos(value), math.sin(value)
            else:
                q[idx] = value
        return q

    def transforms(self, values: Mapping[str, Any]) -> list[tuple[float, ...]] | None:
        """Per URDF joint (in :attr:`edges` order): the child link's pose in the parent
        link as ``(x, y, z, qx, qy, qz, qw)`` (m); None when a position is missing."""
        q = self.positions(values)
        if q is None:
            return None
        self._pin.framesForwardKinematics(self.model, self.data, q)
        fixed = self._fixed
        return [
            fixed[n] if not moving else self._pose(p, c)
            for n, (_, _, p, c, moving) in enumerate(self.edges)
        ]

    def messages(self, stamp_ns: int, values: Mapping[str, Any]) -> list[bytes]:
        """The ``foxglove.FrameTransform`` JSON messages of one cycle, stamped ``stamp_ns``
        (the log time: see the module docs); none when a position is missing."""
        q = self.positions(values)
        if q is None:
            return []
        self._pin.framesForwardKinematics(self.model, self.data, q)
        sec, nsec = divmod(stamp_ns, 1_000_000_000)
        out = []
        for (_, _, p, c, moving), text in zip(self.edges, self._formats, strict=True):
            if moving:
                out.append((text % (sec, nsec, *self._pose(p, c))).encode())
            else:
                out.append((text % (sec, nsec)).encode())
        return out
