"""Generate a C++ header that builds a plant's ``pinocchio::Model`` from its URDF.

A plant that declares ``urdf = "<file>.urdf"`` in the ``[model]`` table of its ``plant.toml``
gets ``hc_urdf.h`` in its sources: ``hc_urdf::build_model()`` makes the model with
``addJoint`` / ``appendBodyToJoint`` / ``addFrame`` in the order and with the arithmetic of
pinocchio's own URDF parser (``pinocchio.buildModelFromUrdf``), so the FMU's model equals the one
the Python bindings read from the same file, and the binary needs no URDF parser at run time.

Standard library only (the install's build backend runs it before any dependency exists).
Supported: a tree of ``revolute`` and ``prismatic`` joints (any axis) and ``fixed`` joints
(merged into the moving parent, as pinocchio does), ``<inertial>``, ``<limit>``, ``<dynamics>``.
Anything else is reported as a problem with the file and the element.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

from hilcan.errors import BuildError

_MOVING = ("revolute", "prismatic")


@dataclass
class _Pose:
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)  # w, x, y, z


@dataclass
class _Inertial:
    mass: float
    origin: _Pose
    ixx: float
    ixy: float
    ixz: float
    iyy: float
    iyz: float
    izz: float


@dataclass
class _Joint:
    name: str
    type: str
    parent: str
    child: str
    origin: _Pose
    axis: tuple[float, float, float]
    lower: float = 0.0
    upper: float = 0.0
    effort: float = 0.0
    velocity: float = 0.0
    damping: float = 0.0
    friction: float = 0.0


@dataclass
class UrdfModel:
    """The parts of a URDF the generator uses."""

    name: str
    root: str
    inertials: dict[str, _Inertial | None]
    joints: list[_Joint] = field(default_factory=list)

    @property
    def moving_joints(self) -> list[_Joint]:
        """Moving joints in the depth-first order pinocchio numbers them."""
        return [j for j in self.ordered_joints() if j.type in _MOVING]

    def ordered_joints(self) -> list[_Joint]:
        children: dict[str, list[_Joint]] = {}
        for j in self.joints:
            children.setdefault(j.parent, []).append(j)
        order: list[_Joint] = []

        def visit(link: str) -> None:
            for j in children.get(link, []):
                order.append(j)
                visit(j.child)

        visit(self.root)
        return order


def _floats(text: str | None, n: int, where: str, default: tuple[float, ...]) -> tuple:
    if text is None:
        return default
    parts = text.split()
    if len(parts) != n:
        raise ValueError(f"{where}: expected {n} numbers, got {text!r}")
    return tuple(float(p) for p in parts)


def _quat_from_rpy(r: float, p: float, y: float) -> tuple[float, float, float, float]:
    """urdfdom's Rotation::setFromRPY (w, x, y, z)."""
    phi, the, psi = r / 2.0, p / 2.0, y / 2.0
    sp, cp = math.sin(phi), math.cos(phi)
    st, ct = math.sin(the), math.cos(the)
    ss, cs = math.sin(psi), math.cos(psi)
    x = sp * ct * cs - cp * st * ss
    yy = cp * st * cs + sp * ct * ss
    z = cp * ct * ss - sp * st * cs
    w = cp * ct * cs + sp * st * ss
    norm = math.sqrt(x * x + yy * yy + z * z + w * w)
    return (w / norm, x / norm, yy / norm, z / norm)


def _pose(el: ET.Element | None, where: str) -> _Pose:
    if el is None:
        return _Pose()
    xyz = _floats(el.get("xyz"), 3, f"{where} xyz", (0.0, 0.0, 0.0))
    rpy = _floats(el.get("rpy"), 3, f"{where} rpy", (0.0, 0.0, 0.0))
    return _Pose(xyz, _quat_from_rpy(*rpy))


def read_urdf(path: Path) -> UrdfModel:
    """Parse and check ``path``; every problem is listed at once."""
    try:
        robot = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise BuildError(f"{path}: {exc}") from exc
    problems: list[str] = []
    if robot.tag != "robot":
        raise BuildError(f"{path}: the root element is <{robot.tag}>, not <robot>")
    inertials: dict[str, _Inertial | None] = {}
    for link in robot.findall("link"):
        name = link.get("name", "")
        where = f"{path}: link {name!r}"
        el = link.find("inertial")
        try:
            if el is None:
                inertials[name] = None
                continue
            mass_el, inertia_el = el.find("mass"), el.find("inertia")
            if mass_el is None or inertia_el is None:
                problems.append(f"{where}: <inertial> needs <mass> and <inertia>")
                continue
            inertials[name] = _Inertial(
                float(mass_el.get("value", "nan")),
                _pose(el.find("origin"), where),
                *(
                    float(inertia_el.get(k, "nan"))
                    for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
                ),
            )
        except ValueError as exc:
            problems.append(f"{where}: {exc}")
    model = UrdfModel(robot.get("name", path.stem), "", inertials)
    children: set[str] = set()
    for j in robot.findall("joint"):
        name, jtype = j.get("name", ""), j.get("type", "")
        where = f"{path}: joint {name!r}"
        parent, child = j.find("parent"), j.find("child")
        if parent is None or child is None:
            problems.append(f"{where}: needs <parent> and <child>")
            continue
        if jtype not in (*_MOVING, "fixed"):
            problems.append(
                f"{where}: type {jtype!r} is not supported (revolute, prismatic, fixed)"
            )
            continue
        try:
            axis = _floats(
                j.find("axis").get("xyz") if j.find("axis") is not None else None,
                3,
                f"{where} axis",
                (1.0, 0.0, 0.0),
            )
            joint = _Joint(
                name,
                jtype,
                parent.get("link", ""),
                child.get("link", ""),
                _pose(j.find("origin"), where),
                axis,
            )
            limit, dyn = j.find("limit"), j.find("dynamics")
            if jtype in _MOVING:
                if limit is None:
                    problems.append(f"{where}: a {jtype} joint needs <limit>")
                else:
                    joint.lower = float(limit.get("lower", "0"))
                    joint.upper = float(limit.get("upper", "0"))
                    joint.effort = float(limit.get("effort", "nan"))
                    joint.velocity = float(limit.get("velocity", "nan"))
                if dyn is not None:
                    joint.damping = float(dyn.get("damping", "0"))
                    joint.friction = float(dyn.get("friction", "0"))
        except ValueError as exc:
            problems.append(f"{where}: {exc}")
            continue
        for link in (joint.parent, joint.child):
            if link not in inertials:
                problems.append(f"{where}: link {link!r} is not declared")
        if joint.child in children:
            problems.append(f"{where}: link {joint.child!r} has two parent joints")
        children.add(joint.child)
        model.joints.append(joint)
    roots = [n for n in inertials if n not in children]
    if len(roots) != 1:
        problems.append(f"{path}: expected one root link, found {roots}")
    else:
        model.root = roots[0]
    if problems:
        raise BuildError(f"{path}: {len(problems)} problem(s)\n  " + "\n  ".join(problems))
    return model


def _num(x: float) -> str:
    return repr(float(x))


def _se3(p: _Pose) -> str:
    w, x, y, z = map(_num, p.quat)
    tx, ty, tz = map(_num, p.xyz)
    return (
        f"SE3(Eigen::Quaterniond({w}, {x}, {y}, {z}).matrix(), Eigen::Vector3d({tx}, {ty}, {tz}))"
    )


def _inertia(i: _Inertial) -> str:
    w, x, y, z = map(_num, i.origin.quat)
    c = ", ".join(map(_num, i.origin.xyz))
    m = ", ".join(map(_num, (i.ixx, i.ixy, i.ixz, i.ixy, i.iyy, i.iyz, i.ixz, i.iyz, i.izz)))
    return (
        f"inertia({_num(i.mass)}, Eigen::Vector3d({c}), "
        f"Eigen::Quaterniond({w}, {x}, {y}, {z}).matrix(), (Eigen::Matrix3d() << {m}).finished())"
    )


def _joint_model(j: _Joint) -> str:
    ax = j.axis
    letter = "R" if j.type == "revolute" else "P"
    for k, name in enumerate("XYZ"):
        unit = tuple(1.0 if n == k else 0.0 for n in range(3))
        if all(abs(a - u) <= 1e-12 for a, u in zip(ax, unit, strict=True)):
            return f"JointModel{letter}{name}()"
    norm = math.sqrt(sum(a * a for a in ax))
    kind = "RevoluteUnaligned" if j.type == "revolute" else "PrismaticUnaligned"
    return f"JointModel{kind}(Eigen::Vector3d({', '.join(_num(a / norm) for a in ax)}))"


def cxx_header(model: UrdfModel, source_name: str) -> str:
    """The text of ``hc_urdf.h`` for ``model``."""
    moving = model.moving_joints
    nv = len(moving)
    guard = "HC_URDF_H"

    def table(attr: str) -> str:
        return "{" + ", ".join(_num(getattr(j, attr)) for j in moving) + "}"

    out = [
        f"/* Generated from {source_name} by plant_fmu.urdf_cxx: do not edit. */",
        f"#ifndef {guard}",
        f"#define {guard}",
        "#include <pinocchio/multibody.hpp>",
        "",
        "namespace hc_urdf {",
        f'inline constexpr const char *robot_name = "{model.name}";',
        f"inline constexpr int nv = {nv};",
        "inline constexpr const char *joint_names[] = {"
        + ", ".join(f'"{j.name}"' for j in moving)
        + "};",
        f"inline constexpr double lower_limit[] = {table('lower')};",
        f"inline constexpr double upper_limit[] = {table('upper')};",
        f"inline constexpr double effort_limit[] = {table('effort')};",
        f"inline constexpr double velocity_limit[] = {table('velocity')};",
        f"inline constexpr double damping[] = {table('damping')};",
        f"inline constexpr double friction[] = {table('friction')};",
        "",
        "/* pinocchio's convertFromUrdf(Inertial): the rotational inertia turned into the link",
        " * frame, the centre of mass at the inertial origin. */",
        "inline pinocchio::Inertia inertia(double mass, const Eigen::Vector3d &com,",
        "                                  const Eigen::Matrix3d &rot, const Eigen::Matrix3d &I) {",
        "    return pinocchio::Inertia(mass, com, rot * I * rot.transpose());",
        "}",
        "",
        "/* The model as pinocchio::urdf::buildModel makes it (fixed joints merged). */",
        "inline pinocchio::Model build_model() {",
        "    using namespace pinocchio;",
        "    Model model;",
        f'    model.name = "{model.name}";',
        "    const Eigen::VectorXd one = Eigen::VectorXd::Ones(1);",
    ]
    # Each link lives in a frame; one FrameIndex variable per link, declared up front.
    order = model.ordered_joints()
    frame_of = {model.root: f"f_{_ident(model.root)}"}
    frame_of |= {j.child: f"f_{_ident(j.child)}" for j in order}
    root_in = model.inertials[model.root]
    out.append(
        f"    const FrameIndex {frame_of[model.root]} = model.addFrame(Frame("
        f'"{model.root}", 0, 0, SE3::Identity(), BODY));'
    )
    if root_in is not None and root_in.mass > 0.0:
        out.append(f"    model.appendBodyToJoint(0, {_inertia(root_in)}, SE3::Identity());")
    out += [f"    FrameIndex {frame_of[j.child]} = 0;" for j in order]
    for j in order:
        pf, cf = frame_of[j.parent], frame_of[j.child]
        child_in = model.inertials[j.child]
        y = _inertia(child_in) if child_in is not None else "Inertia::Zero()"
        out += [
            f"    {{ /* joint {j.name} ({j.type}): {j.parent} -> {j.child} */",
            f"        const Frame parent = model.frames[{pf}];",
            f"        const SE3 origin = {_se3(j.origin)};",
            f"        const Inertia Y = {y};",
        ]
        if j.type in _MOVING:
            lim = ", ".join(
                f"{_num(v)} * one"
                for v in (j.effort, j.velocity, j.lower, j.upper, j.friction, j.damping)
            )
            out += [
                "        const JointIndex j = model.addJoint(parent.parentJoint, "
                f"{_joint_model(j)},",
                f'            parent.placement * origin, "{j.name}", {lim});',
                f"        const FrameIndex jf = model.addJointFrame(j, (int){pf});",
                "        if (!Y.isZero(0.0)) model.appendBodyToJoint(j, Y, SE3::Identity());",
                f'        {cf} = model.addBodyFrame("{j.child}", j, SE3::Identity(), (int)jf);',
            ]
        else:
            out += [
                "        const SE3 placement = parent.placement * origin;",
                f'        const FrameIndex jf = model.addFrame(Frame("{j.name}", '
                f"parent.parentJoint, {pf}, placement, FIXED_JOINT, Y));",
                f'        {cf} = model.addBodyFrame("{j.child}", parent.parentJoint, placement, '
                "(int)jf);",
            ]
        out.append("    }")
    out += [
        "    (void)" + "; (void)".join(frame_of.values()) + ";",
        "    return model;",
        "}",
        "}  // namespace hc_urdf",
        "#endif",
        "",
    ]
    return "\n".join(out)


def _ident(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name)


def generate(urdf: Path, out: Path) -> Path:
    """Write ``hc_urdf.h`` for ``urdf`` into the folder ``out``; returns its path."""
    header = out / "hc_urdf.h"
    header.write_text(cxx_header(read_urdf(urdf), urdf.name))
    return header
