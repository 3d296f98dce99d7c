"""Generate the ArtiMANO hand MJCF files: artimano_right.xml and artimano_left.xml.

    python hands/make_artimano.py      # rewrites both files beside this script

A MANO-proportioned hand built from primitives only (a box palm, capsule phalanges). The right
hand is described once below; the left file is its mirror image through the wrist's x-z plane
(y -> -y for every position, and every hinge axis a -> (-a_x, a_y, -a_z), the reflection of an
axial vector), so the two files can never drift apart.

Hand frame (both hands): the wrist is the palm body's origin, fingers point along +x, the palmar
side faces -z; the right thumb is on +y, the left on -y. Positive flexion curls towards the palm
(-z), positive abduction spreads towards the thumb.

Naming convention, from which env.py derives the graph without any table in Python:
  bodies   {side}_palm, {side}_{finger}{level}  with finger in thumb/index/middle/ring/pinky and
           level 1..3 from proximal to distal: the body tree is the kinematic graph.
  joints   {side}_wrist_{x,y,z,rx,ry,rz} (3 slides, then 3 hinges, on the palm), and
           {side}_{finger}_{abd,mcp,pip,dip} / {side}_thumb_{cmc_flex,cmc_abd,cmc_rot,mcp_abd,mcp,ip}
  sites    {side}_{finger}_tip at each fingertip
  actuators one position actuator per joint, named as the joint.
Lengths are the MANO mean-shape segments (FACTS.md section 6); ranges are ArtiMANO's.
"""
import math
import os
import xml.etree.ElementTree as ET

FINGERS = ("thumb", "index", "middle", "ring", "pinky")

# Knuckle (MCP) position in the palm frame (m) and the three segment lengths (m), MANO mean shape.
FINGER_BASE = {
    "index": ((0.088, 0.025, 0.0), (0.0330, 0.0222, 0.0234)),
    "middle": ((0.094, 0.005, 0.0), (0.0317, 0.0233, 0.0230)),
    "ring": ((0.085, -0.015, 0.0), (0.0288, 0.0248, 0.0220)),
    "pinky": ((0.074, -0.033, 0.0), (0.0211, 0.0189, 0.0167)),
}
FINGER_RADIUS = (0.0095, 0.0085, 0.0075)  # capsule radius per level (m)
# Thumb: CMC at 3.86 cm from the wrist; metacarpal, proximal, distal segments.
THUMB_CMC = (0.025, 0.028, 0.0)
THUMB_LENGTHS = (0.0308, 0.0271, 0.0274)
THUMB_RADIUS = (0.0110, 0.0100, 0.0085)
# Thumb base frame: turned 50 deg towards +y about z, then rolled -40 deg about its x so that
# its flexion curls under the palm towards the fingers.
THUMB_EULER_DEG = (-40.0, 0.0, 50.0)  # applied as z then x (see _thumb_quat)

DEG = math.pi / 180.0
# (joint suffix, axis in the body frame, range in degrees); abduction is about z, flexion about y.
FINGER_JOINTS = {
    1: (("abd", (0, 0, 1), (-10, 10)), ("mcp", (0, 1, 0), (0, 90))),
    2: (("pip", (0, 1, 0), (0, 100)),),
    3: (("dip", (0, 1, 0), (0, 80)),),
}
THUMB_JOINTS = {
    1: (("cmc_flex", (0, 1, 0), (0, 60)), ("cmc_abd", (0, 0, 1), (-15, 60)),
        ("cmc_rot", (1, 0, 0), (-60, 60))),
    2: (("mcp_abd", (0, 0, 1), (-10, 10)), ("mcp", (0, 1, 0), (0, 90))),
    3: (("ip", (0, 1, 0), (0, 80)),),
}

PALM_HALF = (0.047, 0.042, 0.012)  # half extents of the palm box (m); box centre at x = 0.047
PALM_MASS, LINK_MASS = 0.35, 0.012  # kg
# PD gains of the position actuators: wrist slides (N/m, N s/m), wrist hinges and fingers (N m/rad).
WRIST_SLIDE_KP, WRIST_SLIDE_KV = 3000.0, 120.0
WRIST_HINGE_KP, WRIST_HINGE_KV = 150.0, 4.0
FINGER_KP, FINGER_KV = 4.0, 0.12
WRIST_RANGE_M, WRIST_RANGE_RAD = 1.0, 3.1


def _fmt(values):
    return " ".join(f"{v:.6g}" for v in values)


def _quat_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _thumb_quat():
    rx, _, rz = (a * DEG for a in THUMB_EULER_DEG)
    qz = (math.cos(rz / 2), 0.0, 0.0, math.sin(rz / 2))
    qx = (math.cos(rx / 2), math.sin(rx / 2), 0.0, 0.0)
    return _quat_mul(qz, qx)


class Mirror:
    """Maps right-hand quantities to the left hand (identity for the right)."""

    def __init__(self, left):
        self.s = -1.0 if left else 1.0

    def pos(self, p):
        return (p[0], self.s * p[1], p[2])

    def axis(self, a):
        return (self.s * a[0], a[1], self.s * a[2])

    def quat(self, q):
        return (q[0], self.s * q[1], q[2], self.s * q[3])


def _add_link(parent, side, finger, level, pos, quat, length, radius, joints, m):
    body = ET.SubElement(parent, "body", name=f"{side}_{finger}{level}", pos=_fmt(m.pos(pos)))
    if quat is not None:
        body.set("quat", _fmt(m.quat(quat)))
    for suffix, axis, (lo, hi) in joints[level]:
        ET.SubElement(body, "joint", name=f"{side}_{finger}_{suffix}", axis=_fmt(m.axis(axis)),
                      range=f"{lo * DEG:.5f} {hi * DEG:.5f}")
    ET.SubElement(body, "geom", name=f"{side}_{finger}{level}_geom", type="capsule",
                  fromto=_fmt((0, 0, 0) + m.pos((length, 0, 0))), size=f"{radius:.4f}",
                  mass=f"{LINK_MASS}")
    if level == 3:
        ET.SubElement(body, "site", name=f"{side}_{finger}_tip", pos=_fmt(m.pos((length + radius, 0, 0))),
                      size="0.004")
    return body


def build(left):
    side = "lh" if left else "rh"
    m = Mirror(left)
    root = ET.Element("mujoco", model=f"artimano_{'left' if left else 'right'}")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    default = ET.SubElement(root, "default")
    hand = ET.SubElement(default, "default", attrib={"class": f"{side}_hand"})
    # Hand geoms: contype 1 / conaffinity 2, so the hands never collide with themselves or each
    # other but do collide with the table, tool and object (contype 2, conaffinity 3).
    ET.SubElement(hand, "geom", contype="1", conaffinity="2", condim="4", friction="3.0 0.02 0.001",
                  solref="0.008 1", rgba="0.85 0.7 0.6 1")
    ET.SubElement(hand, "joint", damping="0.05", armature="0.002", limited="true")
    ET.SubElement(hand, "position", kp=f"{FINGER_KP}", kv=f"{FINGER_KV}")
    world = ET.SubElement(root, "worldbody")
    palm = ET.SubElement(world, "body", name=f"{side}_palm", childclass=f"{side}_hand", gravcomp="1")
    for k, axis in enumerate(("x", "y", "z")):
        unit = tuple(1.0 if i == k else 0.0 for i in range(3))
        ET.SubElement(palm, "joint", name=f"{side}_wrist_{axis}", type="slide", axis=_fmt(unit),
                      range=f"{-WRIST_RANGE_M} {WRIST_RANGE_M}", damping="0", armature="0")
    for k, axis in enumerate(("rx", "ry", "rz")):
        unit = tuple(1.0 if i == k else 0.0 for i in range(3))
        ET.SubElement(palm, "joint", name=f"{side}_wrist_{axis}", axis=_fmt(unit),
                      range=f"{-WRIST_RANGE_RAD} {WRIST_RANGE_RAD}", damping="0", armature="0.01")
    ET.SubElement(palm, "geom", name=f"{side}_palm_geom", type="box", size=_fmt(PALM_HALF),
                  pos=_fmt(m.pos((PALM_HALF[0], 0.0, 0.0))), mass=f"{PALM_MASS}")
    for finger in FINGERS:
        if finger == "thumb":
            parent, pos, quat, lengths, radii, joints = palm, THUMB_CMC, _thumb_quat(), THUMB_LENGTHS, THUMB_RADIUS, THUMB_JOINTS
        else:
            (pos, lengths), quat, radii, joints = FINGER_BASE[finger], None, FINGER_RADIUS, FINGER_JOINTS
            parent = palm
        for level in (1, 2, 3):
            link_pos = pos if level == 1 else (lengths[level - 2], 0.0, 0.0)
            parent = _add_link(parent, side, finger, level, link_pos, quat if level == 1 else None,
                               lengths[level - 1], radii[level - 1], joints, m)
    # Every body of the hand is gravity compensated: the actuators only track the reference.
    for body in palm.iter("body"):
        body.set("gravcomp", "1")
    actuator = ET.SubElement(root, "actuator")
    for joint in palm.iter("joint"):
        name = joint.get("name")
        attrib = {"name": name, "joint": name, "class": f"{side}_hand"}
        if "_wrist_" in name:
            slide = joint.get("type") == "slide"
            attrib["kp"] = f"{WRIST_SLIDE_KP if slide else WRIST_HINGE_KP}"
            attrib["kv"] = f"{WRIST_SLIDE_KV if slide else WRIST_HINGE_KV}"
            attrib["forcerange"] = "-200 200" if slide else "-20 20"
        ET.SubElement(actuator, "position", attrib=attrib)
    ET.indent(root)
    return ET.tostring(root, encoding="unicode") + "\n"


if __name__ == "__main__":
    here = os.path.dirname(os.path.abspath(__file__))
    for left, name in ((False, "artimano_right.xml"), (True, "artimano_left.xml")):
        header = "<!-- Generated by hands/make_artimano.py; edit that script, not this file. -->\n"
        with open(os.path.join(here, name), "w") as f:
            f.write(header + build(left))
        print("wrote", name)
