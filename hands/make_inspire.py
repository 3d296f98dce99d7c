"""Generate the Inspire RH56 hand MJCF files: inspire_right.xml and inspire_left.xml.

    python hands/make_inspire.py      # rewrites both files beside this script

An Inspire RH56-proportioned dexterous hand built from primitives only (a box palm, capsule
links), written from the kinematic facts in FACTS.md section 6: 12 joints driven by 6 linear
actuators. Each of the four fingers has two links, a proximal one on the actuated MCP hinge and
a distal one whose PIP hinge follows the MCP through a linkage; the thumb has three links, a
rotation and a bend at its base (both actuated) and two joints that follow the bend. Linkages
are MJCF joint equalities (follower = COEF * leader) and followers carry no actuator. The robot's
own mounting is replaced by the floating wrist used by every hand of the project. The right hand
is described once below; the left file is its mirror image through the wrist's x-z plane (y -> -y
for every position, every hinge axis a -> (-a_x, a_y, -a_z), the reflection of an axial vector,
and every quaternion (w, x, y, z) -> (w, -x, y, -z)), so the two files can never drift apart.

Hand frame (both hands): the wrist is the palm body's origin, fingers point along +x, the palmar
side faces -z; the right thumb is on +y, the left on -y. Positive flexion curls towards the palm
(-z); positive thumb rotation swings the thumb from beside the palm to under it (opposition).

Naming convention, from which env.py derives the graph without any table in Python:
  bodies   {side}_palm, {side}_{finger}{level} with finger in thumb/index/middle/ring/pinky and
           level 1..3 from proximal to distal (the fingers have levels 1 and 2 only, the thumb
           1..3): the body tree is the kinematic graph, depth below the palm == level.
  joints   {side}_wrist_{x,y,z,rx,ry,rz} (3 slides, then 3 hinges, on the palm), and
           {side}_{finger}_{mcp,pip} / {side}_thumb_{cmc_rot,cmc_flex,mcp,ip}
  sites    {side}_{finger}_tip at each fingertip (end of the last link, on its surface)
  actuators one position actuator per actuated joint, named as the joint, in tree order.
  equality one joint equality per follower joint (pip on mcp, thumb mcp and ip on cmc_flex).
"""
import math
import os
import xml.etree.ElementTree as ET

FINGERS = ("thumb", "index", "middle", "ring", "pinky")

# Knuckle (MCP) position in the palm frame (m) and the two link lengths (m), joint centre to
# joint centre and PIP to fingertip: index 4.5 + 4.0 = 8.5 cm MCP to tip (FACTS.md section 6),
# the middle finger a little longer, ring and pinky shorter. Finger pitch 1.9 cm across the palm.
FINGER_BASE = {
    "index": ((0.088, 0.0285, 0.0), (0.045, 0.040)),
    "middle": ((0.090, 0.0095, 0.0), (0.047, 0.043)),
    "ring": ((0.088, -0.0095, 0.0), (0.044, 0.038)),
    "pinky": ((0.085, -0.0285, 0.0), (0.040, 0.034)),
}
FINGER_RADIUS = (0.0080, 0.0075)  # capsule radius per level (m): fingers ~1.6 cm wide
# Thumb: base on the palm's +y edge near the wrist, slightly palmar; three links (m).
THUMB_BASE = (0.022, 0.036, -0.008)
THUMB_LENGTHS = (0.035, 0.030, 0.025)
THUMB_RADIUS = (0.0095, 0.0090, 0.0085)
# At zero the thumb lies in the palm plane, turned THUMB_YAW_DEG from +x towards +y.
THUMB_YAW_DEG = 45.0
# The thumb rotation turns about the palm's long axis; -x so that positive rotation swings the
# thumb to the palmar side (-z) of the right hand. Written in the palm frame, converted below.
THUMB_ROT_AXIS_PALM = (-1.0, 0.0, 0.0)

# Ranges (rad, FACTS.md section 6) and the linkage couplings, follower = COEF * leader, chosen so
# that the follower's range holds the leader's full range: 1.12 * 1.62 = 1.814 <= 1.82.
FINGER_MCP_RANGE, FINGER_PIP_RANGE = (0.0, 1.62), (0.0, 1.82)
FINGER_PIP_COEF = 1.12
THUMB_ROT_RANGE, THUMB_FLEX_RANGE = (0.0, 1.30), (0.0, 0.68)
THUMB_MCP_COEF, THUMB_IP_COEF = 1.2, 1.0
THUMB_MCP_RANGE = (0.0, 0.82)  # 1.2 * 0.68 = 0.816
THUMB_IP_RANGE = (0.0, 0.70)  # 1.0 * 0.68 = 0.68
# Equality stiffness: stiffer than MuJoCo's default 0.02 s so followers keep up with the leader
# (solref must stay >= 2 * dt; the project runs dt = 1/240 s).
COUPLING_SOLREF = "0.01 1"

PALM_HALF = (0.045, 0.040, 0.0125)  # half extents of the 9 x 8 x 2.5 cm palm box; centre at x = 0.045
# Masses (kg): total 0.55 kg like the real hand, most of it (drives, electronics) in the palm.
PALM_MASS = 0.405
FINGER_LINK_MASS = (0.015, 0.010)
THUMB_LINK_MASS = (0.020, 0.015, 0.010)

# PD gains of the position actuators: wrist slides (N/m, N s/m), wrist hinges and fingers (N m/rad).
WRIST_SLIDE_KP, WRIST_SLIDE_KV = 3000.0, 120.0
WRIST_HINGE_KP, WRIST_HINGE_KV = 150.0, 4.0
# Each leader also drags its followers (their armature and damping reflected through the coupling,
# ~2.3x the leader's own), so ArtiMANO's kp 4 / kv 0.12 is scaled up: same damping ratio (~0.85),
# about 1.5x the bandwidth, and a ramp lag (kv + damping) * speed / kp of ~0.03 rad at 1 rad/s.
FINGER_KP, FINGER_KV = 20.0, 0.4
JOINT_DAMPING, JOINT_ARMATURE = 0.05, 0.002  # the slow geared linear drives: ArtiMANO's values
WRIST_RANGE_M, WRIST_RANGE_RAD = 1.0, 3.1


def _fmt(values):
    return " ".join(f"{v:.6g}" for v in values)


def _yaw_quat(deg):
    a = deg * math.pi / 180.0
    return (math.cos(a / 2), 0.0, 0.0, math.sin(a / 2))


def _to_body(q, v):
    """Express palm-frame vector v in the frame of a body whose quaternion (w, 0, 0, z) is a yaw."""
    yaw = 2.0 * math.atan2(q[3], q[0])
    c, s = math.cos(yaw), math.sin(yaw)
    return (c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2])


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


FLEX_AXIS = (0.0, 1.0, 0.0)  # flexion about the link's y: x (along the link) turns towards -z


def _thumb_joints():
    quat = _yaw_quat(THUMB_YAW_DEG)
    rot_axis = _to_body(quat, THUMB_ROT_AXIS_PALM)
    return quat, {
        1: (("cmc_rot", rot_axis, THUMB_ROT_RANGE), ("cmc_flex", FLEX_AXIS, THUMB_FLEX_RANGE)),
        2: (("mcp", FLEX_AXIS, THUMB_MCP_RANGE),),
        3: (("ip", FLEX_AXIS, THUMB_IP_RANGE),),
    }


FINGER_JOINTS = {1: (("mcp", FLEX_AXIS, FINGER_MCP_RANGE),), 2: (("pip", FLEX_AXIS, FINGER_PIP_RANGE),)}
# (follower suffix, leader suffix, coefficient) per finger kind.
FINGER_COUPLINGS = (("pip", "mcp", FINGER_PIP_COEF),)
THUMB_COUPLINGS = (("mcp", "cmc_flex", THUMB_MCP_COEF), ("ip", "cmc_flex", THUMB_IP_COEF))


def _add_link(parent, side, finger, level, last, pos, quat, length, radius, mass, joints, m):
    body = ET.SubElement(parent, "body", name=f"{side}_{finger}{level}", pos=_fmt(m.pos(pos)))
    if quat is not None:
        body.set("quat", _fmt(m.quat(quat)))
    for suffix, axis, (lo, hi) in joints[level]:
        ET.SubElement(body, "joint", name=f"{side}_{finger}_{suffix}", axis=_fmt(m.axis(axis)),
                      range=f"{lo:.5f} {hi:.5f}")
    # The last link's length runs to the fingertip, so its capsule ends one radius short of it.
    end = length - radius if last else length
    ET.SubElement(body, "geom", name=f"{side}_{finger}{level}_geom", type="capsule",
                  fromto=_fmt((0, 0, 0) + m.pos((end, 0, 0))), size=f"{radius:.4f}",
                  mass=f"{mass}")
    if last:
        ET.SubElement(body, "site", name=f"{side}_{finger}_tip", pos=_fmt(m.pos((length, 0, 0))),
                      size="0.004")
    return body


def build(left):
    side = "lh" if left else "rh"
    m = Mirror(left)
    root = ET.Element("mujoco", model=f"inspire_{'left' if left else 'right'}")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    default = ET.SubElement(root, "default")
    hand = ET.SubElement(default, "default", attrib={"class": f"{side}_hand"})
    # Hand geoms: contype 1 / conaffinity 2, so the hands never collide with themselves or each
    # other but do collide with the table, tool and object (contype 2, conaffinity 3).
    ET.SubElement(hand, "geom", contype="1", conaffinity="2", condim="4", friction="3.0 0.02 0.001",
                  solref="0.008 1", rgba="0.75 0.75 0.78 1")
    ET.SubElement(hand, "joint", damping=f"{JOINT_DAMPING}", armature=f"{JOINT_ARMATURE}", limited="true")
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
    couplings = []
    for finger in FINGERS:
        if finger == "thumb":
            quat, joints = _thumb_joints()
            pos, lengths, radii, masses = THUMB_BASE, THUMB_LENGTHS, THUMB_RADIUS, THUMB_LINK_MASS
            couplings += [(finger, c) for c in THUMB_COUPLINGS]
        else:
            (pos, lengths), quat, joints = FINGER_BASE[finger], None, FINGER_JOINTS
            radii, masses = FINGER_RADIUS, FINGER_LINK_MASS
            couplings += [(finger, c) for c in FINGER_COUPLINGS]
        parent, levels = palm, len(lengths)
        for level in range(1, levels + 1):
            link_pos = pos if level == 1 else (lengths[level - 2], 0.0, 0.0)
            parent = _add_link(parent, side, finger, level, level == levels, link_pos,
                               quat if level == 1 else None, lengths[level - 1], radii[level - 1],
                               masses[level - 1], joints, m)
    # Every body of the hand is gravity compensated: the actuators only track the reference.
    for body in palm.iter("body"):
        body.set("gravcomp", "1")
    followers = set()
    equality = ET.SubElement(root, "equality")
    for finger, (follower, leader, coef) in couplings:
        follower, leader = f"{side}_{finger}_{follower}", f"{side}_{finger}_{leader}"
        followers.add(follower)
        ET.SubElement(equality, "joint", name=f"{follower}_coupling", joint1=follower, joint2=leader,
                      polycoef=f"0 {coef} 0 0 0", solref=COUPLING_SOLREF)
    actuator = ET.SubElement(root, "actuator")
    for joint in palm.iter("joint"):
        name = joint.get("name")
        if name in followers:
            continue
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
    for left, name in ((False, "inspire_right.xml"), (True, "inspire_left.xml")):
        header = "<!-- Generated by hands/make_inspire.py; edit that script, not this file. -->\n"
        with open(os.path.join(here, name), "w") as f:
            f.write(header + build(left))
        print("wrote", name)
