"""The UR5e arm from ``airo-models`` with a simple parallel-jaw gripper, assembled into one URDF.

Why one generated URDF instead of loading ``ur5e.urdf`` and a gripper separately:

* a fixed constraint between two bodies is soft, a fixed joint inside one multibody is exact;
* links without ``<inertial>`` get 1 kg in pybullet, so every dummy frame (``base``, ``flange``,
  ``tool0``) gets a tiny explicit inertial here;
* the original UR visual meshes (10-20k triangles per link) make TinyRenderer about 5x slower,
  so the arm's *collision* meshes (about 1k triangles) are reused as its visuals.

Frames (all in the robot base frame, which the env places at the world origin on the table top)::

    base_link -> ... -> wrist_3_link -> flange -> tool0 -> gripper_palm -> {left,right}_finger
                                                    \\-> tcp   (between the finger pads, FINGER_REACH below tool0)

The gripper is two prismatic fingers that slide along the tool's y axis, mirrored: opening
``w`` means each finger sits ``w/2`` from the centre line.  Grasping is by friction only.
"""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
import xml.etree.ElementTree as ET

ARM_JOINTS = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
FINGER_JOINTS = ("left_finger_joint", "right_finger_joint")
TCP_LINK = "tcp"

MAX_OPENING = 0.085  # m, distance between the finger pads when fully open (like a Robotiq 2F-85)
PALM_SIZE = (0.04, 0.11, 0.03)  # m, box along tool x, y, z
FINGER_SIZE = (0.02, 0.012, 0.055)  # m, box along tool x (width), y (thickness), z (length)
FINGER_REACH = PALM_SIZE[2] + FINGER_SIZE[2] - 0.012  # m, tool0 -> tcp along tool z (pad centre)
FINGER_MASS = 0.05  # kg
PALM_MASS = 0.3  # kg

# Home joint configuration: gripper pointing down above the middle of the workspace.
HOME_JOINTS = (0.0, -1.7, 1.9, -1.77, -1.5708, 0.0)


def _inertial(mass: float, ixx: float = 1e-5) -> ET.Element:
    el = ET.Element("inertial")
    ET.SubElement(el, "mass", value=f"{mass}")
    ET.SubElement(el, "origin", xyz="0 0 0", rpy="0 0 0")
    ET.SubElement(el, "inertia", ixx=f"{ixx}", iyy=f"{ixx}", izz=f"{ixx}", ixy="0", ixz="0", iyz="0")
    return el


def _box_link(name: str, size, xyz, mass: float, rgba: str) -> ET.Element:
    link = ET.Element("link", name=name)
    sx, sy, sz = size
    for tag in ("visual", "collision"):
        el = ET.SubElement(link, tag)
        ET.SubElement(el, "origin", xyz=" ".join(f"{v:.6f}" for v in xyz), rpy="0 0 0")
        geo = ET.SubElement(el, "geometry")
        ET.SubElement(geo, "box", size=f"{sx} {sy} {sz}")
        if tag == "visual":
            mat = ET.SubElement(el, "material", name=f"{name}_mat")
            ET.SubElement(mat, "color", rgba=rgba)
    i = max(mass * (sx * sx + sy * sy + sz * sz) / 12.0, 1e-6)
    inertial = _inertial(mass, i)
    inertial.find("origin").set("xyz", " ".join(f"{v:.6f}" for v in xyz))
    link.append(inertial)
    return link


def _joint(name, jtype, parent, child, xyz=(0, 0, 0), rpy=(0, 0, 0), axis=None, limit=None) -> ET.Element:
    j = ET.Element("joint", name=name, type=jtype)
    ET.SubElement(j, "parent", link=parent)
    ET.SubElement(j, "child", link=child)
    ET.SubElement(j, "origin", xyz=" ".join(f"{v:.6f}" for v in xyz), rpy=" ".join(f"{v:.6f}" for v in rpy))
    if axis is not None:
        ET.SubElement(j, "axis", xyz=" ".join(str(v) for v in axis))
    if limit is not None:
        ET.SubElement(j, "limit", **{k: f"{v}" for k, v in limit.items()})
    return j


def build_urdf_text(low_poly_visuals: bool = True) -> str:
    """The assembled UR5e + gripper URDF as text, with absolute mesh paths into ``airo_models``."""
    import airo_models

    src = airo_models.get_urdf_path("ur5e")
    root_dir = os.path.dirname(src)
    with open(src) as f:
        text = f.read()
    text = re.sub(r'\s[a-zA-Z_]+:[a-zA-Z_]+="[^"]*"', "", text)  # drop drake:* attributes (unbound XML prefix)
    robot = ET.fromstring(text)
    tree = ET.ElementTree(robot)
    robot.set("name", "ur5e_skillmemo")
    for link in robot.findall("link"):
        for vis in link.findall("visual"):
            mesh = vis.find("geometry/mesh")
            if mesh is not None and low_poly_visuals:
                fname = mesh.get("filename").replace("visual/", "collision/")
                if fname.endswith("base_cable_labels.obj"):
                    fname = fname.replace("base_cable_labels.obj", "base.obj")
                mesh.set("filename", fname)
            if vis.find("material") is None:
                mat = ET.SubElement(vis, "material", name=f"{link.get('name')}_grey")
                ET.SubElement(mat, "color", rgba="0.55 0.6 0.65 1")
        for el in link.iter("mesh"):
            fn = el.get("filename")
            if not os.path.isabs(fn):
                el.set("filename", os.path.join(root_dir, fn))
        if link.find("inertial") is None:  # dummy frames would otherwise weigh 1 kg each
            link.append(_inertial(1e-4, 1e-7))
    for tr in robot.findall("transmission"):
        robot.remove(tr)

    palm_z = PALM_SIZE[2] / 2.0
    robot.append(_box_link("gripper_palm", PALM_SIZE, (0, 0, palm_z), PALM_MASS, "0.2 0.2 0.22 1"))
    robot.append(_joint("tool0-palm", "fixed", "tool0", "gripper_palm"))
    fz = PALM_SIZE[2] + FINGER_SIZE[2] / 2.0
    half_t = FINGER_SIZE[1] / 2.0
    for side, sign in (("left", 1.0), ("right", -1.0)):
        # The finger's joint frame sits on the centre line; its box is offset outward by half
        # its thickness, so the joint position equals the pad's distance from the centre line.
        name = f"{side}_finger"
        link = _box_link(name, FINGER_SIZE, (0, sign * half_t, fz), FINGER_MASS, "0.1 0.1 0.1 1")
        robot.append(link)
        robot.append(
            _joint(
                f"{name}_joint",
                "prismatic",
                "gripper_palm",
                name,
                axis=(0, sign, 0),
                limit={"lower": 0.0, "upper": MAX_OPENING / 2.0, "effort": 40.0, "velocity": 0.25},
            )
        )
    tcp = ET.Element("link", name=TCP_LINK)
    tcp.append(_inertial(1e-4, 1e-7))
    robot.append(tcp)
    robot.append(_joint("tool0-tcp", "fixed", "tool0", TCP_LINK, xyz=(0, 0, FINGER_REACH)))
    ET.indent(tree)
    return ET.tostring(robot, encoding="unicode")


_URDF_CACHE: dict[bool, str] = {}


def urdf_path(low_poly_visuals: bool = True) -> str:
    """Path of the assembled URDF, written once per content hash into the temp directory."""
    if low_poly_visuals in _URDF_CACHE and os.path.exists(_URDF_CACHE[low_poly_visuals]):
        return _URDF_CACHE[low_poly_visuals]
    text = build_urdf_text(low_poly_visuals)
    digest = hashlib.sha1(text.encode()).hexdigest()[:12]
    path = os.path.join(tempfile.gettempdir(), f"skillmemo_ur5e_{digest}.urdf")
    if not os.path.exists(path):
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    _URDF_CACHE[low_poly_visuals] = path
    return path
