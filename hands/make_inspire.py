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
import xml.etree.ElementTree as ET

from mjcf_common import Mirror, add_couplings, add_palm, finish, fmt, new_hand, side_of, write_hands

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

# PD gains of the finger position actuators (N m/rad; the wrist's are in mjcf_common).
# Each leader also drags its followers (their armature and damping reflected through the coupling,
# ~2.3x the leader's own), so ArtiMANO's kp 4 / kv 0.12 is scaled up: same damping ratio (~0.85),
# about 1.5x the bandwidth, and a ramp lag (kv + damping) * speed / kp of ~0.03 rad at 1 rad/s.
FINGER_KP, FINGER_KV = 20.0, 0.4
JOINT_DAMPING, JOINT_ARMATURE = 0.05, 0.002  # the slow geared linear drives: ArtiMANO's values


def _fmt(values):
    """This hand's number format: it keeps "-0" in the mirrored file."""
    return fmt(values, minus_zero=True)


def _yaw_quat(deg):
    a = deg * math.pi / 180.0
    return (math.cos(a / 2), 0.0, 0.0, math.sin(a / 2))


def _to_body(q, v):
    """Express palm-frame vector v in the frame of a body whose quaternion (w, 0, 0, z) is a yaw."""
    yaw = 2.0 * math.atan2(q[3], q[0])
    c, s = math.cos(yaw), math.sin(yaw)
    return (c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2])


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
    side, m = side_of(left), Mirror(left)
    root, world = new_hand(f"inspire_{'left' if left else 'right'}", side, rgba="0.75 0.75 0.78 1",
                           damping=f"{JOINT_DAMPING}", armature=f"{JOINT_ARMATURE}",
                           kp=f"{FINGER_KP}", kv=f"{FINGER_KV}")
    palm = add_palm(world, side, m, PALM_HALF, PALM_MASS, minus_zero=True)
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
    pairs = [(f"{side}_{finger}_{follower}", f"{side}_{finger}_{leader}", f"0 {coef} 0 0 0")
             for finger, (follower, leader, coef) in couplings]
    followers = add_couplings(root, pairs, solref=COUPLING_SOLREF)
    return finish(root, palm, side, followers)


if __name__ == "__main__":
    write_hands(__file__, "inspire", build)
