"""Batched MuJoCo environment for bimanual hand-tool-object reference tracking.

    from env import Env
    env = Env(task="spread_bread", hand="artimano", num_envs=64)   # or task="my_reference.npz"
    obs = env.reset()                                   # dict of batch-first torch tensors
    obs, reward, terminated, truncated, info = env.step(torch.zeros(64, env.num_actions))

    python env.py cut_bread --hand shadow      # build a reference, replay it with zero actions, report
    python env.py cut_bread --save ref.npz     # also write the reference in the .npz file schema

What happens here, top to bottom:
1. Scene assembly (MjSpec): a table, the right and left hand MJCF from hands/, the task's tool
   (right hand) and object (left hand) with free joints, and one contact sensor per monitored
   pair (every hand link with the tool and with the object, and tool with object; a part is its
   whole body subtree, so an articulated tool's jaw counts) for contact, and one for its net force.
2. The physical graph, derived from the hands' MJCF body tree: bodies are nodes, parent-child
   pairs are bone edges, depth below the palm is the anatomical level; tool and object nodes are
   linked to both palms and to each other. Handed to the policy as plain arrays (`env.graph`).
   Fingers, fingertip links and joint couplings are read from the model too, so Shadow, Allegro
   and Inspire load through the same code as ArtiMANO.
3. The reference: the task gives tool and object poses at 60 Hz (and an articulated tool's joint
   angles) and how each hand holds its part; for ArtiMANO the wrists follow from the grasp
   offsets and the finger angles from closing the fingers onto the part in simulation, plus a
   small pre-load; other hands are retargeted from that by their fingertip and wrist keypoints
   (3c); a reference may also come from an .npz file (3b). Every frame is checked for penetration
   and the result is cached in .cache/.
4. Stepping: all envs in MuJoCo's native threads (`mujoco.batch.Batch`), 4 substeps of 1/240 s
   per 60 Hz control step. Actions are residuals on the reference PD targets: zeros replay it.
5. Observations (per-token features with named layouts, node positions, contact matrix, a flat
   vector for the MLP), the ManipTrans-style reward with every term in `info`, failure and
   end-of-reference resets, divergence handling, and per-episode metrics E_t, E_r, E_j, E_ft, SR.
No Python loop runs over envs or links in `reset`/`step`.
"""
import copy
import hashlib
import os
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import mujoco
import mujoco.batch
import numpy as np
import torch

import tasks

HERE = os.path.dirname(os.path.abspath(__file__))
HANDS = ("artimano", "shadow", "allegro", "inspire")
SIDES = ("rh", "lh")  # right hand holds the tool, left hand the object
FINGERS = ("thumb", "index", "middle", "ring", "pinky")
CACHE_DIR = os.path.join(HERE, ".cache")
REFERENCE_VERSION = 13  # bump when the reference recipe changes: invalidates the cache

# Physics and control
PHYSICS_DT = 1.0 / 240.0  # s; finer than 1/120 so that contacts on 12 g links stay stiff
SUBSTEPS = 4  # physics steps per control step (60 Hz)
HAND_HOME = {"rh": (-0.10, -0.15, 0.20), "lh": (-0.10, 0.10, 0.20)}  # wrist slide origin (m)
ACTION_SCALE_WRIST_POS = 0.02  # m per unit action
ACTION_SCALE_WRIST_ROT = 0.10  # rad per unit action
ACTION_SCALE_FINGER = 0.15  # rad per unit action

# Reference synthesis
CLOSE_SPEED = 0.02  # rad per frame while closing the fingers onto a part
PARKED = (5.0, 5.0, 5.0)  # m: where the other part waits while one hand's grasp is closed
RELAX_FRAMES = 30  # frames of relaxing onto the surface after closing
BACK_OFF_STEP = 0.005  # rad per back-off step onto the surface
SURFACE_TOLERANCE = 0.0005  # m: a link this deep counts as resting on the surface
STALL = 0.05  # rad: a closing joint this far behind its command is held back by a contact
PRELOAD_CHOICES = (0.15, 0.12, 0.09, 0.06, 0.03, 0.0)  # rad past contact, largest that fits
MAX_PENETRATION = 0.005  # m: no hand link deeper than this into tool or object at any frame
PRELOAD_PENETRATION = 0.004  # m: the pre-load keeps this margin under MAX_PENETRATION
PRELOAD_CHECK_EVERY = 10  # frames between the pre-load's penetration checks

# Failure thresholds at the ManipTrans scale s = 0.7 (m, rad); checked after FAIL_GRACE steps
FAIL_GRACE = 8
FAIL_PART_POS = 0.02
FAIL_PART_ROT = np.deg2rad(30.0)
FAIL_TIP = {"thumb": 0.04, "index": 0.045, "middle": 0.05, "ring": 0.06, "pinky": 0.06}
FAIL_PROXIMAL = 0.07  # level-1 links
FAIL_OTHER = 0.08  # palm and level-2 links
FAIL_NO_CONTACT_STEPS = 3  # a hand whose reference touches its part feels no force on it this long
FAIL_REF_TOUCH = -0.0005  # m: reference tip at least this deep in its part counts as touching
TOOL_JOINT_SLOTS = 1  # joint features per part token: tools with up to this many joints share a policy
MAX_QVEL = 1e3  # a state with |qvel| beyond this (or non-finite) has diverged
UNSTABLE_WARNINGS = [int(mujoco.mjtWarning.mjWARN_BADQPOS), int(mujoco.mjtWarning.mjWARN_BADQVEL),
                     int(mujoco.mjtWarning.mjWARN_BADQACC)]

# Reward weights and sharpness (ManipTrans, distances in m, angles in rad)
REWARD_TIP = {"thumb": (0.9, 100), "index": (0.8, 90), "middle": (0.75, 80), "ring": (0.6, 60), "pinky": (0.6, 60)}
REWARD_WRIST_POS, REWARD_WRIST_ROT = (0.1, 40), (0.6, 1)
REWARD_PROXIMAL, REWARD_OTHER = (0.5, 50), (0.3, 40)
REWARD_WRIST_VEL = (0.1, 5)
REWARD_PART_POS, REWARD_PART_ROT, REWARD_PART_VEL = (5.0, 80), (1.0, 3), (0.1, 5)
REWARD_TOOL_JOINT = (1.0, 5)  # articulated tools only (not in ManipTrans): mean joint angle error, rad
CONTACT_REF_NEAR, CONTACT_REF_RAMP = 0.03, 0.01  # w_f = clamp((0.03 - d_ref) / 0.01, 0, 1)


def _layout(*fields):
    """Named feature layout: [(name, size)] -> ({name: slice}, total size)."""
    slices, start = {}, 0
    for name, size in fields:
        slices[name] = slice(start, start + size)
        start += size
    return slices, start


# ---------------------------------------------------------------------------------------------
# Rotation helpers (numpy, batched over leading axes; quaternions are w, x, y, z)

def quat_to_mat(q):
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).reshape(q.shape[:-1] + (3, 3))


def rot6(m):
    """(..., 3, 3) -> (..., 6): the first two columns, a continuous rotation feature."""
    return np.concatenate([m[..., :, 0], m[..., :, 1]], -1)


def rotvec(m):
    """(..., 3, 3) rotation matrices -> (..., 3) axis * angle."""
    cos = np.clip((np.trace(m, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    skew = np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1)
    sin = np.sin(angle)[..., None]
    scale = np.where(sin > 1e-6, angle[..., None] / (2 * np.maximum(sin, 1e-6)), 0.5)
    return skew * scale


def rot_angle(a, b):
    """Geodesic angle between (..., 3, 3) rotations a and b."""
    cos = (np.einsum("...ij,...ij->...", a, b) - 1) / 2
    return np.arccos(np.clip(cos, -1.0, 1.0))


def euler_xyz(m):
    """(..., 3, 3) -> intrinsic x-y-z angles (..., 3): m = Rx(a) Ry(b) Rz(c), the wrist hinges."""
    a = np.arctan2(-m[..., 1, 2], m[..., 2, 2])
    b = np.arcsin(np.clip(m[..., 0, 2], -1.0, 1.0))
    c = np.arctan2(-m[..., 0, 1], m[..., 0, 0])
    return np.stack([a, b, c], -1)


def pose_inv_mul(pose, offset):
    """World pose of a frame F given the world pose of a part and the part's pose in F."""
    r_part, r_off = quat_to_mat(pose[..., 3:]), quat_to_mat(np.asarray(offset[3:]))
    r_frame = r_part @ r_off.T
    return pose[..., :3] - np.einsum("...ij,j->...i", r_frame, np.asarray(offset[:3])), r_frame


# ---------------------------------------------------------------------------------------------
# 1. Scene assembly

def hand_file(hand, side):
    if hand not in HANDS:
        raise ValueError(f"unknown hand '{hand}'; valid hands: {', '.join(HANDS)}")
    return os.path.join(HERE, "hands", f"{hand}_{'right' if side == 'rh' else 'left'}.xml")


def _merge_mjcf(scene, xml, pos):
    """Append an MJCF document's defaults, bodies (under a frame at pos) and actuators to scene."""
    part = ET.fromstring(xml)
    for section in part:
        if section.tag in ("compiler", "option", "size"):
            continue  # the scene's own settings win
        target = scene.find(section.tag)
        if target is None:
            target = ET.SubElement(scene, section.tag)
        if section.tag == "worldbody":
            target = ET.SubElement(target, "frame", pos=" ".join(map(str, pos)))
        target.extend(list(section))


SCENE_XML = f"""<mujoco model="physgraph_scene">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{PHYSICS_DT}" integrator="implicitfast" cone="elliptic"/>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1"/>
    <geom name="table" type="box" size="0.5 0.5 0.02" pos="0 0 -0.02" contype="2" conaffinity="3"
          rgba="0.55 0.45 0.35 1"/>
  </worldbody>
</mujoco>"""


def build_spec(task, hand, sensors=True):
    """MjSpec of the whole scene: table, both hands, tool, object, contact sensors.

    Hand geoms have contype 1 / conaffinity 2 (the hands never touch themselves or each other);
    table, tool and object have contype 2 / conaffinity 3 (they touch the hands and each other).
    """
    scene = ET.fromstring(SCENE_XML)
    for side in SIDES:
        with open(hand_file(hand, side)) as f:
            _merge_mjcf(scene, f.read(), HAND_HOME[side])
    for xml in (task.tool_xml, task.object_xml):
        _merge_mjcf(scene, xml, (0.0, 0.0, 0.0))
    spec = mujoco.MjSpec.from_string(ET.tostring(scene, encoding="unicode"))
    for name in (task.tool_name, task.object_name):
        body = spec.body(name)
        body.add_freejoint(name=f"{name}_free")
        for geom in body.find_all(mujoco.mjtObj.mjOBJ_GEOM):  # the whole part, blades of scissors too
            geom.contype, geom.conaffinity, geom.condim = 2, 3, 4
            geom.friction = [1.0, 0.01, 0.001]
    if sensors:  # two per pair: contact found (position stage) and net force (acceleration stage)
        parts = (task.tool_name, task.object_name)
        for a, b in monitored_pairs(spec, task):
            # A hand link is one body; a part is its whole subtree (an articulated tool's bodies).
            kind_a = mujoco.mjtObj.mjOBJ_XBODY if a in parts else mujoco.mjtObj.mjOBJ_BODY
            for name, data, reduce in (("found", CONTACT_DATA_FOUND, CONTACT_REDUCE_MINDIST),
                                       ("force", CONTACT_DATA_FOUND_FORCE, CONTACT_REDUCE_NETFORCE)):
                spec.add_sensor(name=f"{name}_{a}_{b}", type=mujoco.mjtSensor.mjSENS_CONTACT,
                                objtype=kind_a, objname=a, reftype=mujoco.mjtObj.mjOBJ_XBODY, refname=b,
                                intprm=[data, reduce, 1])
    return spec


CONTACT_DATA_FOUND = 1  # data="found": the number of contacts of the pair
CONTACT_DATA_FOUND_FORCE = 3  # data="found force": count + 3 force values
CONTACT_REDUCE_MINDIST = 1  # reduce="mindist": computed at the position stage, so always current
CONTACT_REDUCE_NETFORCE = 3  # reduce="netforce": the net force over all contacts of the pair
CONTACT_FORCE_DIM = 4
LINK_NAME = re.compile(r"^(rh|lh)_(palm|thumb|index|middle|ring|pinky)(\d?)$")


def hand_link_names(spec_or_model):
    bodies = [b.name for b in spec_or_model.bodies] if isinstance(spec_or_model, mujoco.MjSpec) else \
        [spec_or_model.body(i).name for i in range(spec_or_model.nbody)]
    return [n for side in SIDES for n in bodies if LINK_NAME.match(n) and n.startswith(side)]


def monitored_pairs(spec, task):
    links = hand_link_names(spec)
    return [(l, p) for p in (task.tool_name, task.object_name) for l in links] + [(task.tool_name, task.object_name)]


# ---------------------------------------------------------------------------------------------
# 2. The physical graph, from the MJCF body tree

def derive_graph(model, task):
    """Plain-array description of the graph and the tokens; see physgraph.py for its use."""
    links = hand_link_names(model)
    names = links + [task.tool_name, task.object_name]
    body_ids = np.array([model.body(n).id for n in names])
    node_of_body = {int(b): i for i, b in enumerate(body_ids)}
    edges, level, finger, side = [], [], [], []
    for i, name in enumerate(links):
        s, f, digit = LINK_NAME.match(name).groups()
        parent = int(model.body_parentid[body_ids[i]])
        depth, b = 0, int(body_ids[i])
        while model.body(b).name != f"{s}_palm":  # depth below the palm = anatomical level
            b, depth = int(model.body_parentid[b]), depth + 1
        assert depth == (int(digit) if digit else 0), f"{name}: level {depth} disagrees with its name"
        if parent in node_of_body:
            edges.append((node_of_body[parent], i))
        level.append(depth)
        finger.append(FINGERS.index(f) if f != "palm" else -1)
        side.append(SIDES.index(s))
    tool, obj = len(links), len(links) + 1
    palms = [names.index(f"{s}_palm") for s in SIDES]
    edges += [(p, tool) for p in palms] + [(p, obj) for p in palms] + [(tool, obj)]
    level += [-1, -1]
    finger += [-1, -1]
    side += [-1, -1]
    # Tokens: per hand a state token (mapped to its palm node) then one token per link.
    token_type_names = ["rh_state", "rh_link", "lh_state", "lh_link", "tool", "object"]
    token_type, token_node = [], []
    for k, s in enumerate(SIDES):
        token_type.append(2 * k)
        token_node.append(palms[k])
        for i, n in enumerate(links):
            if n.startswith(s):
                token_type.append(2 * k + 1)
                token_node.append(i)
    token_type += [4, 5]
    token_node += [tool, obj]
    return {
        "node_names": names, "bone_edges": np.array(edges, dtype=np.int64),
        "node_finger": np.array(finger), "node_level": np.array(level), "node_side": np.array(side),
        "token_type": np.array(token_type), "token_node": np.array(token_node),
        "token_type_names": token_type_names, "body_ids": body_ids,
    }


# ---------------------------------------------------------------------------------------------
# 3. The reference: grasps closed in simulation, wrists from the grasp offsets, cached

@dataclass
class HandJoints:
    """Indices into qpos / ctrl of one hand's joints (actuator i drives joint i of the hand)."""
    names: list  # joint names in actuator order
    qpos: np.ndarray  # (J,) qpos addresses
    dof: np.ndarray  # (J,) dof addresses
    ctrl: np.ndarray  # (J,) actuator ids
    wrist: np.ndarray  # (6,) positions within this hand's joints of the wrist x, y, z, rx, ry, rz
    finger: np.ndarray  # (F,) positions within this hand's joints of the finger joints
    lower: np.ndarray  # (J,) joint range
    upper: np.ndarray
    follower_qpos: np.ndarray  # (C,) qpos addresses of coupled, unactuated joints (Shadow, Inspire)
    leader_qpos: np.ndarray  # (C,) qpos addresses of the joints they follow
    leader_dof: np.ndarray  # (C,) and their dof addresses
    follower_dof: np.ndarray  # (C,)
    coupling: np.ndarray  # (C, 2): follower = coupling[:, 0] + coupling[:, 1] * leader
    fingers: list  # finger names of this hand, in FINGERS order (a four-finger hand has no pinky)
    tip_body: list  # per finger, its most distal link's body name

    def couple(self, qpos):
        """Set the coupled joints of qpos (..., nq) from their leaders, in place; returns qpos."""
        qpos[..., self.follower_qpos] = self.coupling[:, 0] + self.coupling[:, 1] * qpos[..., self.leader_qpos]
        return qpos


def hand_joints(model, side):
    acts = [i for i in range(model.nu) if model.actuator(i).name.startswith(side + "_")]
    joints = [int(model.actuator_trnid[i, 0]) for i in acts]
    names = [model.joint(j).name for j in joints]
    wrist = np.array([names.index(f"{side}_wrist_{a}") for a in ("x", "y", "z", "rx", "ry", "rz")])
    # Couplings are joint equality constraints of the MJCF: joint1 = c0 + c1 * joint2.
    pairs = [(int(model.eq_obj1id[e]), int(model.eq_obj2id[e]), model.eq_data[e, :2].copy()) for e in range(model.neq)
             if model.eq_type[e] == mujoco.mjtEq.mjEQ_JOINT and model.joint(int(model.eq_obj1id[e])).name.startswith(side + "_")]
    follower, leader = [p[0] for p in pairs], [p[1] for p in pairs]
    if any(np.any(model.eq_data[e, 2:5]) for e in range(model.neq) if model.eq_type[e] == mujoco.mjtEq.mjEQ_JOINT):
        raise ValueError(f"{side}: only linear joint couplings (polycoef c0 c1 0 0 0) are supported")
    if not set(leader) <= set(joints):
        raise ValueError(f"{side}: a coupled joint must follow an actuated joint")
    bodies = [model.body(b).name for b in range(model.nbody)]
    fingers = [f for f in FINGERS if f"{side}_{f}1" in bodies]
    tip_body = [max(n for n in bodies if re.fullmatch(f"{side}_{f}\\d", n)) for f in fingers]
    return HandJoints(names, model.jnt_qposadr[joints].copy(), model.jnt_dofadr[joints].copy(), np.array(acts),
                      wrist, np.array([k for k in range(len(names)) if k not in wrist]),
                      model.jnt_range[joints, 0].copy(), model.jnt_range[joints, 1].copy(),
                      model.jnt_qposadr[follower].astype(np.int64), model.jnt_qposadr[leader].astype(np.int64),
                      model.jnt_dofadr[leader].astype(np.int64), model.jnt_dofadr[follower].astype(np.int64),
                      np.array([p[2] for p in pairs]).reshape(-1, 2), fingers, tip_body)


FLEXION_SUFFIXES = ("_mcp", "_pip", "_dip", "_ip", "_cmc_flex")


def _closing_target(name, hj_lower, hj_upper, task):
    for suffix, value in task.close.items():
        if name.endswith(suffix):
            return value
    if name.endswith(FLEXION_SUFFIXES):
        return hj_upper
    if name.endswith("_cmc_abd"):
        return 0.6
    return 0.0


def _part_qpos(model, name):
    return model.jnt_qposadr[model.body(name).jntadr[0]]


def _subtree(model, root):
    """Body ids of a part: its root body and every body below it (an articulated tool)."""
    root = model.body(root).id
    return {b for b in range(model.nbody) if _is_below(model, b, root)}


def tool_joint_adr(model, task):
    """qpos and dof addresses (J,) of the articulated tool's joints, in task.tool_joints order."""
    ids = [model.joint(n).id for n in task.tool_joints]
    return model.jnt_qposadr[ids].astype(np.int64), model.jnt_dofadr[ids].astype(np.int64)


def _hand_part_penetration(model, data, hand_bodies, part_bodies, which=False):
    """Deepest penetration (m, >= 0) between any hand body and any part body in data.contact
    (and, with which=True, the names of the two geoms)."""
    if data.ncon == 0:
        return (0.0, ("", "")) if which else 0.0
    hand, part = np.zeros(model.nbody, bool), np.zeros(model.nbody, bool)
    hand[list(hand_bodies)], part[list(part_bodies)] = True, True
    geoms = data.contact.geom  # (ncon, 2)
    b1, b2 = model.geom_bodyid[geoms[:, 0]], model.geom_bodyid[geoms[:, 1]]
    depth = np.where((hand[b1] & part[b2]) | (hand[b2] & part[b1]), -data.contact.dist, 0.0)
    k = int(np.argmax(depth))
    deepest = max(float(depth[k]), 0.0)
    return (deepest, (model.geom(geoms[k, 0]).name, model.geom(geoms[k, 1]).name)) if which else deepest


def _place(model, data):
    """Poses and contacts of the state in data, no dynamics: all that kinematic checks need."""
    mujoco.mj_kinematics(model, data)
    mujoco.mj_collision(model, data)


def close_grasp(model, side, part, part_pose_in_palm, task, part_joints=(), start=None, clear_start=False):
    """Close one hand's fingers onto a part held fixed in its palm frame (an articulated tool
    with its joints at part_joints), from open fingers or from the finger angles `start` (first
    moved out of the part with clear_start, for a retargeting fit);
    returns finger angles, which of them squeeze the part, and the finger joint names."""
    model = _copy_without_gravity(model)
    data = mujoco.MjData(model)
    hj = hand_joints(model, side)
    finger_names = [hj.names[k] for k in hj.finger]
    target = np.array([_closing_target(n, hj.lower[k], hj.upper[k], task) for n, k in zip(finger_names, hj.finger)])
    if clear_start:  # a retargeting fit sets abduction and rotation; closing only flexes
        flexion = np.array([n.endswith(FLEXION_SUFFIXES) for n in finger_names])
        target = np.where(flexion, target, start)
    part_adr, part_q = _part_qpos(model, part), _home_scene(model, data, task, side, part, part_pose_in_palm)
    part_dof = model.body(part).dofadr[0]
    joint_qpos, joint_dof = tool_joint_adr(model, task) if part == task.tool_name and len(part_joints) else ([], [])

    def hold_step():  # one physics step with the part pinned in place
        data.qpos[part_adr: part_adr + 7] = part_q
        data.qvel[part_dof: part_dof + 6] = 0.0
        data.qpos[joint_qpos] = part_joints
        data.qvel[joint_dof] = 0.0
        mujoco.mj_step(model, data)

    # Joint k stops when its own link touches the part, or when it stalls behind its command.
    joint_body = model.jnt_bodyid[[model.joint(n).id for n in finger_names]]
    part_bodies = _subtree(model, part)
    ctrl = np.zeros(len(finger_names)) if start is None else np.array(start, float)
    data.qpos[hj.qpos[hj.finger]] = ctrl
    hj.couple(data.qpos)
    if clear_start:  # a retargeting fit may reach into the part: move each link out first
        data.qpos[part_adr: part_adr + 7] = part_q
        data.qpos[joint_qpos] = part_joints
        ctrl = _back_off(model, data, hj, ctrl, part_bodies, both_ways=True)
        data.qpos[hj.qpos[hj.finger]] = ctrl
        hj.couple(data.qpos)
    moving = np.ones(len(finger_names), bool)
    touched = np.zeros(len(finger_names), bool)
    for _ in range(int(3 * tasks.FPS)):
        ctrl = np.where(moving, ctrl + np.clip(target - ctrl, -CLOSE_SPEED, CLOSE_SPEED), ctrl)
        data.ctrl[hj.ctrl[hj.finger]] = ctrl
        for _ in range(SUBSTEPS):
            hold_step()
        contact_bodies = {int(model.geom_bodyid[g]) for c in data.contact[: data.ncon] for g in c.geom
                          if {int(model.geom_bodyid[c.geom[0]]), int(model.geom_bodyid[c.geom[1]])} & part_bodies}
        q = data.qpos[hj.qpos[hj.finger]]
        hit = np.array([int(b) in contact_bodies for b in joint_body])  # the joint's own link touches
        stalled = np.abs(ctrl - q) > STALL  # a link further out touches and holds the joint back
        touched |= (hit | stalled) & moving
        moving &= ~hit & ~stalled & (np.abs(target - ctrl) > 1e-9)
        if not moving.any():
            break
    # Relax: command the angles reached, so that contacts push the links out to the surface.
    for _ in range(RELAX_FRAMES * SUBSTEPS):
        data.ctrl[hj.ctrl[hj.finger]] = data.qpos[hj.qpos[hj.finger]]
        hold_step()
    data.qvel[:] = 0.0
    q = _back_off(model, data, hj, data.qpos[hj.qpos[hj.finger]].copy(), part_bodies, both_ways=clear_start)
    flexion = np.array([n.endswith(FLEXION_SUFFIXES) for n in finger_names])
    return q, touched & flexion, finger_names


def _home_scene(model, data, task, side, part, in_palm):
    """The grasp scene at the wrist's home pose: `part` at its pose in the palm, the other part
    parked out of the way; returns the part's qpos (7,), to pin it."""
    other = task.object_name if part == task.tool_name else task.tool_name
    data.qpos[_part_qpos(model, other): _part_qpos(model, other) + 3] = PARKED
    part_q = np.concatenate([np.array(HAND_HOME[side]) + in_palm[:3], in_palm[3:]])
    data.qpos[_part_qpos(model, part): _part_qpos(model, part) + 7] = part_q
    return part_q


def _back_off(model, data, hj, q, part_bodies, both_ways=False):
    """Open the finger joints q, distal first, until each link rests on the part's surface (soft
    contacts under load sink in by millimetres; the reference should start from the surface).
    With both_ways, a joint may also turn the other way, whichever brings its links out."""
    joint_body = model.jnt_bodyid[[model.joint(hj.names[k]).id for k in hj.finger]]
    lower, upper = hj.lower[hj.finger], hj.upper[hj.finger]
    q = q.copy()

    def depth(q, moved):
        data.qpos[hj.qpos[hj.finger]] = q
        hj.couple(data.qpos)
        _place(model, data)
        return _hand_part_penetration(model, data, moved, part_bodies)

    for k in sorted(range(len(q)), key=lambda k: -_depth(model, joint_body[k])):
        moved = {b for b in range(model.nbody) if _is_below(model, b, int(joint_body[k]))}
        if not both_ways:
            while q[k] > lower[k] + BACK_OFF_STEP and depth(q, moved) > SURFACE_TOLERANCE:
                q[k] -= BACK_OFF_STEP
            continue
        best, best_depth = q.copy(), depth(q, moved)
        for direction in (-1.0, 1.0):
            trial, trial_depth = q.copy(), best_depth
            while trial_depth > SURFACE_TOLERANCE and lower[k] <= trial[k] + direction * BACK_OFF_STEP <= upper[k]:
                trial[k] += direction * BACK_OFF_STEP
                trial_depth = depth(trial, moved)
                if trial_depth < best_depth - 1e-6:
                    best, best_depth = trial.copy(), trial_depth
        q = best
    data.qpos[hj.qpos[hj.finger]] = q
    hj.couple(data.qpos)
    _place(model, data)  # data describes the returned angles
    return q


def _back_off_frames(model, task, in_palm, tool_joint, q):
    """Interpolated grips (T, F) on an articulated tool, each backed off onto the surface at its
    frame's joint angles (grips closed at neighbouring angles can overlap the part in between)."""
    data = mujoco.MjData(model)
    hj = hand_joints(model, "rh")
    joint_qpos = tool_joint_adr(model, task)[0]
    _home_scene(model, data, task, "rh", task.tool_name, in_palm)
    part_bodies, hand_bodies = _subtree(model, task.tool_name), _subtree(model, "rh_palm")
    out, done = q.copy(), {}
    for t in range(len(q)):
        key = tuple(np.round(tool_joint[t], 5))
        if key not in done:  # frames at the same angles share the result (holds, repeats)
            data.qpos[joint_qpos] = tool_joint[t]
            data.qpos[hj.qpos[hj.finger]] = q[t]
            hj.couple(data.qpos)
            _place(model, data)
            deep = _hand_part_penetration(model, data, hand_bodies, part_bodies) > SURFACE_TOLERANCE
            done[key] = _back_off(model, data, hj, q[t], part_bodies) if deep else q[t]
        out[t] = done[key]
    return out


def _is_below(model, body, ancestor):
    while body > 0:
        if body == ancestor:
            return True
        body = int(model.body_parentid[body])
    return False


def _depth(model, body):
    depth = 0
    while body > 0:
        body, depth = int(model.body_parentid[body]), depth + 1
    return depth


def _copy_without_gravity(model):
    weightless = copy.deepcopy(model)
    weightless.opt.gravity[:] = 0.0
    return weightless


def _hand_state_qpos(model, hjs, task, ref, frame):
    """qpos of a full scene placed at reference frame `frame`."""
    qpos = model.qpos0.copy()
    for hj in hjs:
        qpos[hj.qpos] = ref["ctrl"][frame][hj.ctrl]
        hj.couple(qpos)
    for name, key in ((task.tool_name, "tool_pose"), (task.object_name, "object_pose")):
        adr = _part_qpos(model, name)
        qpos[adr: adr + 7] = ref[key][frame]
    qpos[tool_joint_adr(model, task)[0]] = ref["tool_joint"][frame]
    return qpos


def _wrist_ctrl(side, pos, mat):
    """Wrist actuator targets (T, 6) for palm world positions (T, 3) and rotations (T, 3, 3)."""
    return np.concatenate([pos - np.array(HAND_HOME[side]), np.unwrap(euler_xyz(mat), axis=0)], 1)


def synthesise_reference(task, hand):
    """The full reference of a task for a hand: a dict of arrays (see `load_reference`)."""
    model, ref = _synthesise_targets(task, hand)
    return _reference_kinematics(model, task, ref, f"{task.name}/{hand}")


def _synthesise_targets(task, hand, fit=None):
    """(model, reference with poses and PD targets only). `fit` (from retargeting) replaces each
    side's part pose in the palm and the fingers' starting angles: {side: (in_palm (7,), start (F,))}."""
    model = build_spec(task, hand, sensors=False).compile()
    hjs = [hand_joints(model, s) for s in SIDES]
    times = np.arange(int(round(task.duration * tasks.FPS)) + 1) / tasks.FPS
    T = len(times)
    motion = task.motion(times)
    tool_joint = np.asarray(motion.get("tool_joint", np.zeros((T, 0))), float).reshape(T, len(task.tool_joints))
    ref = {"tool_pose": motion["tool_pose"], "object_pose": motion["object_pose"], "tool_joint": tool_joint,
           "tool_name": task.tool_name, "object_name": task.object_name}
    ctrl = np.zeros((T, model.nu))
    data = mujoco.MjData(model)
    links = hand_link_names(model)
    part_of_side = {"rh": (task.tool_name, task.tool_in_palm, "tool_pose"),
                    "lh": (task.object_name, task.object_in_palm, "object_pose")}
    preload = []
    for hj, side in zip(hjs, SIDES):
        part, in_palm, key = part_of_side[side]
        in_palm, start = (np.array(in_palm, float), None) if fit is None else fit[side]
        ctrl[:, hj.ctrl[hj.wrist]] = _wrist_ctrl(side, *pose_inv_mul(ref[key], in_palm))
        # The grasp: closed once, or for an articulated tool at each of task.grasp_at (angles of its
        # first joint) in turn, each closing from the grip before it, then interpolated over the
        # reference's angle of that joint.
        if side == "rh" and task.grasp_at:
            closed = []
            for a in task.grasp_at:
                closed.append(close_grasp(model, side, part, in_palm, task, np.r_[a, tool_joint[0, 1:]],
                                          closed[-1][0] if closed else start, clear_start=not closed and start is not None))
            keys = np.array(task.grasp_at)
            order = np.argsort(keys)
            q_keys = np.array([c[0] for c in closed])[order]  # (K, F)
            q_contact = np.stack([np.interp(tool_joint[:, 0], keys[order], q_keys[:, j])
                                  for j in range(q_keys.shape[1])], 1)  # (T, F)
            squeezable = np.any([c[1] for c in closed], 0)
            q_contact = _back_off_frames(model, task, in_palm, tool_joint, q_contact)
        else:
            q, squeezable, _ = close_grasp(model, side, part, in_palm, task, start=start, clear_start=start is not None)
            q_contact = np.tile(q, (T, 1))
        # Pre-load: the largest squeeze past contact whose kinematic penetration stays in bounds.
        hand_bodies = {model.body(n).id for n in links if n.startswith(side)}
        part_bodies = _subtree(model, part)
        for squeeze in PRELOAD_CHOICES:
            ctrl[:, hj.ctrl[hj.finger]] = np.clip(q_contact + squeeze * squeezable, hj.lower[hj.finger], hj.upper[hj.finger])
            deepest = 0.0
            for frame in range(0, T, PRELOAD_CHECK_EVERY):
                data.qpos[:] = _hand_state_qpos(model, hjs, task, {**ref, "ctrl": ctrl}, frame)
                _place(model, data)
                deepest = max(deepest, _hand_part_penetration(model, data, hand_bodies, part_bodies))
            if deepest <= PRELOAD_PENETRATION:
                break
        preload.append(squeeze)
    ref["ctrl"] = ctrl
    ref["preload"] = np.array(preload)
    return model, ref


def _reference_kinematics(model, task, ref, label):
    """Forward kinematics of every frame: link and fingertip poses, distances, penetration check."""
    hjs = [hand_joints(model, s) for s in SIDES]
    data = mujoco.MjData(model)
    links = hand_link_names(model)
    node_ids = [model.body(n).id for n in links]
    tip_sites = [model.site(f"{s}_{f}_tip").id for s, hj in zip(SIDES, hjs) for f in hj.fingers]
    hand_all = {model.body(n).id for n in links}
    tool_bodies, object_bodies = _subtree(model, task.tool_name), _subtree(model, task.object_name)
    tip_geoms = [[model.body(b).geomadr[0] for b in hj.tip_body] for hj in hjs]
    part_geoms = [[g for g in range(model.ngeom) if model.geom_bodyid[g] in bodies] for bodies in (tool_bodies, object_bodies)]
    link_pos, link_mat, tip_pos, tip_dist, part_dist, deepest = [], [], [], [], [], []
    for frame in range(len(ref["ctrl"])):
        data.qpos[:] = _hand_state_qpos(model, hjs, task, ref, frame)
        _place(model, data)
        link_pos.append(data.xpos[node_ids].copy())
        link_mat.append(data.xmat[node_ids].reshape(-1, 3, 3).copy())
        tip_pos.append(data.site_xpos[tip_sites].copy())
        deepest.append(_hand_part_penetration(model, data, hand_all, tool_bodies | object_bodies))
        dist = [[min(mujoco.mj_geomDistance(model, data, tg, pg, 0.1, None) for pg in part_geoms[k])
                 for tg in tip_geoms[k]] for k in range(2)]
        tip_dist.append(np.array(dist).reshape(-1))
        part_dist.append(min(mujoco.mj_geomDistance(model, data, tg, og, 0.1, None)
                             for tg in part_geoms[0] for og in part_geoms[1]))
    deepest = np.array(deepest)
    if deepest.max() > MAX_PENETRATION:
        worst = int(deepest.argmax())
        data.qpos[:] = _hand_state_qpos(model, hjs, task, ref, worst)
        _place(model, data)
        pair = _hand_part_penetration(model, data, hand_all, tool_bodies | object_bodies, which=True)[1]
        raise RuntimeError(f"reference of {label}: {pair[0]} and {pair[1]} overlap by {1000 * deepest.max():.1f} mm "
                           f"at frame {worst} (limit {1000 * MAX_PENETRATION:.0f} mm)")
    ref.update(link_pos=np.array(link_pos), link_mat=np.array(link_mat), tip_pos=np.array(tip_pos),
               tip_dist=np.array(tip_dist), part_dist=np.array(part_dist), max_penetration=deepest.max())
    return ref


def load_reference(task, hand):
    """The cached reference (synthesised on first use; the cache key hashes its inputs)."""
    key = hashlib.sha1()
    task_files = sorted(os.path.join(HERE, "tasks", f) for f in os.listdir(os.path.join(HERE, "tasks")) if f.endswith(".py"))
    hands = [hand_file(h, s) for h in sorted({hand, SOURCE_HAND}) for s in SIDES]  # retargeting reads the source
    for path in task_files + hands:  # task files may import each other
        with open(path, "rb") as f:
            key.update(f.read())
    key.update(str(REFERENCE_VERSION).encode())
    path = os.path.join(CACHE_DIR, f"{task.name}_{hand}_{key.hexdigest()[:12]}.npz")
    if os.path.exists(path):
        with np.load(path) as f:
            return {k: (str(f[k]) if f[k].dtype.kind == "U" else f[k]) for k in f.files}
    ref = synthesise_reference(task, hand) if hand == SOURCE_HAND else retarget_reference(task, hand)
    os.makedirs(CACHE_DIR, exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp.npz"
    np.savez(tmp, **ref)
    os.replace(tmp, path)
    return ref


# ---------------------------------------------------------------------------------------------
# 3c. Retargeting: the ArtiMANO reference of a task mapped onto another hand by its keypoints

SOURCE_HAND = "artimano"  # tasks synthesise their grasps for this hand; the others are retargeted
RETARGET_ITERATIONS = 60  # damped least-squares iterations of the keypoint fit
RETARGET_DAMPING = 1e-4  # lambda^2 of the damped least squares (m^2)
RETARGET_CLEARANCE_TRIES = 4  # times the part may move out along the palm normal to fit the grasp
MERGED_FINGERS = {"ring": ("ring", "pinky")}  # without a little finger, the ring tip tracks both (ManipTrans)


def _fit_fingertips(model, data, hj, sites, targets, q, iterations):
    """Damped least squares on one hand's finger joints (coupled joints folded into their leaders;
    the wrist stays where q puts it) so that its tip sites reach targets (K, 3)."""
    fold = [(int(np.nonzero(hj.dof[hj.finger] == lead)[0][0]), int(fol), c[1])
            for lead, fol, c in zip(hj.leader_dof, hj.follower_dof, hj.coupling)]
    jac_p = np.zeros((3, model.nv))
    for _ in range(iterations):
        data.qpos[hj.qpos] = q
        hj.couple(data.qpos)
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        residual, jac = [], []
        for site, target in zip(sites, targets):
            mujoco.mj_jacSite(model, data, jac_p, None, site)
            residual.append(target - data.site_xpos[site])
            jac.append(jac_p.copy())
        full = np.concatenate(jac)  # (3K, nv)
        J = full[:, hj.dof[hj.finger]]
        for col, follower, coef in fold:
            J[:, col] += coef * full[:, follower]
        r = np.concatenate(residual)
        step = J.T @ np.linalg.solve(J @ J.T + RETARGET_DAMPING * np.eye(len(r)), r)
        q[hj.finger] = np.clip(q[hj.finger] + step, hj.lower[hj.finger], hj.upper[hj.finger])
    return q


def _clear_frames(model, task, ref, limit):
    """Per frame, a hand with a link more than `limit` inside the tool or the object (a longer
    finger in the other part's path) has its fingers moved out of it (either way), in place."""
    data = mujoco.MjData(model)
    hjs = [hand_joints(model, s) for s in SIDES]
    parts = _subtree(model, task.tool_name) | _subtree(model, task.object_name)
    links = [_subtree(model, f"{s}_palm") for s in SIDES]
    for t in range(len(ref["ctrl"])):
        data.qpos[:] = _hand_state_qpos(model, hjs, task, ref, t)
        _place(model, data)
        for hj, own in zip(hjs, links):
            if _hand_part_penetration(model, data, own, parts) <= limit:
                continue
            # From this frame's grasp, and from the previous frame's (cleared) fingers: the better.
            tries = [ref["ctrl"][t, hj.ctrl[hj.finger]]] + ([ref["ctrl"][t - 1, hj.ctrl[hj.finger]]] if t else [])
            results = []
            for q in tries:
                q = _back_off(model, data, hj, q, parts, both_ways=True)
                results.append((_hand_part_penetration(model, data, own, parts), q))
            ref["ctrl"][t, hj.ctrl[hj.finger]] = min(results, key=lambda r: r[0])[1]
            data.qpos[:] = _hand_state_qpos(model, hjs, task, ref, t)
            _place(model, data)


def _tip_rows(hj, side):
    """(robot finger, ArtiMANO finger) pairs to match, and each row's index in a tip_pos frame."""
    merge = "pinky" not in hj.fingers
    rows = [(f, s) for f in hj.fingers for s in (MERGED_FINGERS.get(f, (f,)) if merge else (f,))]
    return rows, [SIDES.index(side) * len(FINGERS) + FINGERS.index(s) for _, s in rows]


def retarget_reference(task, hand):
    """A task's reference for `hand`, from its ArtiMANO reference:
    1. the wrist keeps ArtiMANO's palm pose, so the part keeps its pose in the palm;
    2. damped least squares with MuJoCo Jacobians fits the finger joints so that the fingertips
       reach ArtiMANO's (at frame 0: the grasps are rigid in the palm or follow the tool's joint,
       so one fit per hand serves every frame);
    3. from that fit the grasp is closed in simulation onto the part's surface; where a link
       cannot leave the part (a thicker palm, a thumb base under it) the part moves out along
       the palm normal and the grasp is closed again;
    4. the pre-load, as for ArtiMANO, and at frames where a (longer) finger runs into a part,
       that hand's fingers are moved out of it.
    The fingertip error against ArtiMANO's, over all frames, is printed and kept in the reference."""
    src = load_reference(task, SOURCE_HAND)
    src_links = hand_link_names(build_spec(task, SOURCE_HAND, sensors=False).compile())
    model = build_spec(task, hand, sensors=False).compile()
    data = mujoco.MjData(model)
    fit = {}
    for side, part, in_palm in ((SIDES[0], task.tool_name, task.tool_in_palm), (SIDES[1], task.object_name, task.object_in_palm)):
        hj = hand_joints(model, side)
        rows, src_rows = _tip_rows(hj, side)
        # Everything at the wrist's home pose (palm axes = world axes): the part at its pose in the
        # palm, the other part out of the way, ArtiMANO's fingertips in the same palm frame.
        home, in_palm = np.array(HAND_HOME[side]), np.array(in_palm, float)
        palm = src_links.index(f"{side}_palm")
        tips = home + (src["tip_pos"][0, src_rows] - src["link_pos"][0, palm]) @ src["link_mat"][0, palm]  # (K, 3)
        data.qpos[:] = model.qpos0
        _home_scene(model, data, task, side, part, in_palm)
        data.qpos[tool_joint_adr(model, task)[0]] = src["tool_joint"][0]
        q = np.clip(np.zeros(len(hj.names)), hj.lower, hj.upper)
        q = _fit_fingertips(model, data, hj, [model.site(f"{side}_{f}_tip").id for f, _ in rows], tips, q, RETARGET_ITERATIONS)
        # A palm thicker than ArtiMANO's, or a link that cannot leave the part (a thumb base under
        # the palm): move the part out along the palm normal (-z) until the closed grasp fits.
        hand_bodies = _subtree(model, f"{side}_palm")
        joints = np.r_[task.grasp_at[0], src["tool_joint"][0, 1:]] if (part == task.tool_name and task.grasp_at) else src["tool_joint"][0]
        for _ in range(RETARGET_CLEARANCE_TRIES):
            closed = close_grasp(model, side, part, in_palm, task, joints if part == task.tool_name else (),
                                 start=q[hj.finger], clear_start=True)[0]
            _home_scene(model, data, task, side, part, in_palm)
            data.qpos[hj.qpos[hj.finger]] = closed
            hj.couple(data.qpos)
            _place(model, data)
            depth = _hand_part_penetration(model, data, hand_bodies, _subtree(model, part))
            if depth <= PRELOAD_PENETRATION:
                break
            in_palm[2] -= depth - SURFACE_TOLERANCE
        fit[side] = (in_palm, q[hj.finger])
    model, ref = _synthesise_targets(task, hand, fit)
    _clear_frames(model, task, ref, PRELOAD_PENETRATION)
    ref = _reference_kinematics(model, task, ref, f"{task.name}/{hand}")
    # Fingertips of the closed grasps against ArtiMANO's, every frame.
    hjs = [hand_joints(model, s) for s in SIDES]
    first = np.cumsum([0] + [len(hj.fingers) for hj in hjs])
    errors = []
    for k, (hj, side) in enumerate(zip(hjs, SIDES)):
        rows, src_rows = _tip_rows(hj, side)
        ours = first[k] + np.array([hj.fingers.index(f) for f, _ in rows])
        errors.append(np.linalg.norm(ref["tip_pos"][:, ours] - src["tip_pos"][:, src_rows], axis=-1))
    ref["retarget_tip_error"] = np.concatenate(errors, 1)  # (T, matched tips of both hands) m
    print(f"retargeted {task.name} from {SOURCE_HAND} to {hand}: fingertips {1000 * ref['retarget_tip_error'].mean():.1f} mm "
          f"from ArtiMANO's on average, {1000 * ref['retarget_tip_error'].max():.1f} mm at worst")
    return ref


# ---------------------------------------------------------------------------------------------
# 3b. References from files: a documented .npz schema, for demonstrations brought from elsewhere

# key -> (shape, meaning); T frames, F finger joints of the hand, J tool joints; {side} is rh / lh.
REFERENCE_FILE_SCHEMA = {
    "fps": ((), "frame rate of the file (Hz); resampled to 60 Hz on loading"),
    "task": ((), "the task in tasks/ whose tool and object (geometry, names) the file is for"),
    "tool": ((), "tool body name, as in that task"),
    "object": ((), "object body name, as in that task"),
    "hand": ((), "hand model of the joint angles, e.g. artimano"),
    "{side}_wrist_pos": (("T", 3), "palm (wrist) origin in the world frame (m)"),
    "{side}_wrist_quat": (("T", 4), "palm orientation in the world frame, quaternion w x y z"),
    "{side}_finger_names": (("F",), "finger joint names of the columns of {side}_finger_qpos"),
    "{side}_finger_qpos": (("T", "F"), "finger joint angles (rad), the PD targets of the replay"),
    "tool_pose": (("T", 7), "tool root pose: position (m) and quaternion w x y z"),
    "object_pose": (("T", 7), "object root pose, as tool_pose"),
    "tool_joint": (("T", "J"), "joint angles of an articulated tool (rad); J = 0 for a rigid tool"),
}


MIN_QUAT_NORM = 1e-6  # a quaternion shorter than this has no direction
RANGE_SLACK = 1e-3  # rad: finger angles in a file may exceed the joint range by this much


def _shape_text(shape):
    return "(" + ", ".join(map(str, shape)) + ("," if len(shape) == 1 else "") + ")"


def _schema_keys():
    return [k.format(side=s) for k in REFERENCE_FILE_SCHEMA for s in (SIDES if "{side}" in k else ("",))]


def _mat_to_quat(mats):
    """(T, 3, 3) -> (T, 4) w x y z."""
    out = np.zeros((len(mats), 4))
    for t, m in enumerate(mats):
        mujoco.mju_mat2Quat(out[t], m.reshape(-1))
    return out


def save_reference_file(path, task, hand, ref):
    """Write a reference (as load_reference returns it) in the .npz schema above."""
    model = build_spec(task, hand, sensors=False).compile()
    palms = [hand_link_names(model).index(f"{s}_palm") for s in SIDES]
    out = {"fps": np.array(tasks.FPS), "task": np.array(task.name), "tool": np.array(task.tool_name),
           "object": np.array(task.object_name), "hand": np.array(hand), "tool_pose": ref["tool_pose"],
           "object_pose": ref["object_pose"], "tool_joint": ref["tool_joint"]}
    for side, palm in zip(SIDES, palms):
        hj = hand_joints(model, side)
        out[f"{side}_wrist_pos"] = ref["link_pos"][:, palm]
        out[f"{side}_wrist_quat"] = _mat_to_quat(ref["link_mat"][:, palm])
        out[f"{side}_finger_names"] = np.array([hj.names[k] for k in hj.finger])
        out[f"{side}_finger_qpos"] = ref["ctrl"][:, hj.ctrl[hj.finger]]
    np.savez(path, **out)


def _resample(x, fps, quat=False):
    """(T, D) frames at fps -> frames at 60 Hz, linearly; quaternion rows are sign-aligned with
    their neighbours (q and -q are one rotation) and normalised."""
    x = np.asarray(x, float).reshape(len(x), -1)
    if quat:
        x = x.copy()
        for t in range(1, len(x)):
            if np.dot(x[t], x[t - 1]) < 0:
                x[t] = -x[t]
    if fps != tasks.FPS:
        src = np.arange(len(x)) / fps
        dst = np.arange(int(np.floor(src[-1] * tasks.FPS + 1e-9)) + 1) / tasks.FPS
        x = np.stack([np.interp(dst, src, x[:, j]) for j in range(x.shape[1])], 1) if x.shape[1] else np.zeros((len(dst), 0))
    return x / np.linalg.norm(x, axis=1, keepdims=True) if quat else x


def _resample_pose(pose, fps):
    return np.concatenate([_resample(pose[:, :3], fps), _resample(pose[:, 3:], fps, quat=True)], 1)


def reference_from_file(path, hand):
    """(task, reference) from an .npz in the schema above; one clear ValueError per problem."""
    try:
        f = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read reference file {path}: {e}") from None
    try:
        with f:
            data = {k: f[k] for k in f.files}
    except ValueError as e:  # e.g. object arrays, which need pickle
        raise ValueError(f"cannot read reference file {path}: {e}") from None
    missing = [k for k in _schema_keys() if k not in data]
    if missing:
        shape, meaning = REFERENCE_FILE_SCHEMA[missing[0].replace("rh_", "{side}_").replace("lh_", "{side}_")]
        raise ValueError(f"{path}: missing key '{missing[0]}' ({meaning}; expected shape {_shape_text(shape)})")
    text = {k: str(data[k]) for k in ("task", "tool", "object", "hand")}
    task = tasks.get(text["task"])
    for key, want in (("tool", task.tool_name), ("object", task.object_name), ("hand", hand)):
        if text[key] != want:
            raise ValueError(f"{path}: {key} is '{text[key]}', but task {task.name} with hand {hand} needs '{want}'")
    if data["tool_pose"].ndim != 2 or data["tool_pose"].shape[1] != 7 or len(data["tool_pose"]) < 2:
        raise ValueError(f"{path}: key 'tool_pose' has shape {data['tool_pose'].shape}; expected (T, 7) with T >= 2 frames")
    T = len(data["tool_pose"])  # the number of frames, which every other key must match
    sizes = {"T": T, "J": len(task.tool_joints)}
    for key in _schema_keys():
        shape, _ = REFERENCE_FILE_SCHEMA[key.replace("rh_", "{side}_").replace("lh_", "{side}_")]
        want = tuple(sizes.get(d, d) for d in shape)
        if key.endswith("finger_names") or key.endswith("finger_qpos"):  # F is the file's own
            names = data[key.replace("qpos", "names")]
            if names.ndim != 1 or names.dtype.kind != "U":
                raise ValueError(f"{path}: key '{key.replace('qpos', 'names')}' must be a list of joint names of shape (F,), "
                                 f"got {names.dtype} of shape {names.shape}")
            want = tuple(len(names) if d == "F" else w for d, w in zip(shape, want))
        value = data[key]
        if value.shape != want or (value.dtype.kind not in "fiu" and key not in text and not key.endswith("names")):
            raise ValueError(f"{path}: key '{key}' has shape {value.shape} and dtype {value.dtype}; expected "
                             f"{'names' if key.endswith('names') else 'numbers'} of shape {want} = {_shape_text(shape)} "
                             f"(T = {T} frames from tool_pose)")
        if value.dtype.kind in "fiu" and not np.isfinite(value).all():
            raise ValueError(f"{path}: key '{key}' contains NaN or infinite values")
    for key, columns in (("rh_wrist_quat", slice(None)), ("lh_wrist_quat", slice(None)),
                         ("tool_pose", slice(3, 7)), ("object_pose", slice(3, 7))):
        short = np.linalg.norm(data[key][:, columns], axis=1) < MIN_QUAT_NORM
        if short.any():
            raise ValueError(f"{path}: key '{key}' has a zero quaternion (w x y z) at frame {int(np.argmax(short))}")
    fps = float(data["fps"])
    if not fps > 0:
        raise ValueError(f"{path}: fps must be positive, got {fps}")
    if (T - 1) / fps * tasks.FPS < 1:
        raise ValueError(f"{path}: {T} frames at {fps:g} Hz last less than two frames at {tasks.FPS:g} Hz")
    model = build_spec(task, hand, sensors=False).compile()
    tool_pose, object_pose = _resample_pose(data["tool_pose"], fps), _resample_pose(data["object_pose"], fps)
    ref = {"tool_pose": tool_pose, "object_pose": object_pose, "tool_joint": _resample(data["tool_joint"], fps),
           "tool_name": task.tool_name, "object_name": task.object_name, "preload": np.zeros(2)}
    ctrl = np.zeros((len(tool_pose), model.nu))
    for side in SIDES:
        hj = hand_joints(model, side)
        wrist_mat = quat_to_mat(_resample(data[f"{side}_wrist_quat"], fps, quat=True))
        ctrl[:, hj.ctrl[hj.wrist]] = _wrist_ctrl(side, _resample(data[f"{side}_wrist_pos"], fps), wrist_mat)
        names = [str(n) for n in data[f"{side}_finger_names"]]
        actuated = [hj.names[k] for k in hj.finger]
        for name in names:
            if name not in actuated or names.count(name) > 1:
                why = "appears twice" if name in actuated else f"is not an actuated finger joint of hand {hand}"
                raise ValueError(f"{path}: {side}_finger_names: '{name}' {why}")
        q = _resample(data[f"{side}_finger_qpos"], fps)
        for k in hj.finger:
            if hj.names[k] not in names:
                raise ValueError(f"{path}: {side}_finger_names lacks joint '{hj.names[k]}' of hand {hand}")
            column = q[:, names.index(hj.names[k])]
            if (column < hj.lower[k] - RANGE_SLACK).any() or (column > hj.upper[k] + RANGE_SLACK).any():
                raise ValueError(f"{path}: {side}_finger_qpos of '{hj.names[k]}' leaves its range "
                                 f"[{hj.lower[k]:.2f}, {hj.upper[k]:.2f}] rad")
            ctrl[:, hj.ctrl[k]] = column
    ref["ctrl"] = ctrl
    try:
        return task, _reference_kinematics(model, task, ref, path)
    except RuntimeError as e:
        raise ValueError(str(e)) from None


# ---------------------------------------------------------------------------------------------
# 4. The batched environment

def link_layout():
    """Per-link token features (all in the link's own wrist frame unless noted)."""
    return _layout(("pos_in_wrist", 3), ("rot_in_wrist", 6), ("lin_vel", 3), ("ref_pos_delta", 3),
                   ("contact", 1), ("contact_force", 1))


def state_layout(num_joints):
    """Per-hand state token: wrist pose and velocity (world), joints, reference deltas."""
    return _layout(("wrist_pos", 3), ("wrist_rot", 6), ("wrist_lin_vel", 3), ("wrist_ang_vel", 3),
                   ("joint_pos", num_joints), ("joint_cos", num_joints), ("joint_sin", num_joints),
                   ("joint_vel", num_joints), ("ref_wrist_pos_delta", 3), ("ref_wrist_rot_delta", 3),
                   ("ref_joint_delta", num_joints))


def part_layout():
    """Tool and object tokens: pose in each wrist frame, velocity, reference pose delta (world),
    and an articulated tool's joint angles and their reference deltas (zeros otherwise)."""
    return _layout(("pos_in_right_wrist", 3), ("rot_in_right_wrist", 6), ("pos_in_left_wrist", 3),
                   ("rot_in_left_wrist", 6), ("lin_vel", 3), ("ang_vel", 3), ("ref_pos_delta", 3),
                   ("ref_rot_delta", 3), ("joint_pos", TOOL_JOINT_SLOTS), ("ref_joint_delta", TOOL_JOINT_SLOTS))


class Env:
    """num_envs copies of one task scene, stepped together; see the module docstring."""

    def __init__(self, task="spread_bread", hand="artimano", num_envs=64, seed=0, device="cpu",
                 random_start=True, nthread=None):
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        if isinstance(task, str) and task.endswith(".npz"):  # a reference from a file, on that file's task
            self.task, self.ref = reference_from_file(task, hand)
        else:
            self.task = tasks.get(task) if isinstance(task, str) else task
            self.ref = load_reference(self.task, hand)
        self.hand, self.num_envs, self.device = hand, num_envs, torch.device(device)
        self.random_start = random_start  # start episodes at random reference frames (else frame 0)
        self.rng = np.random.default_rng(seed)
        spec = build_spec(self.task, hand)
        self.model = spec.compile()
        self.graph = derive_graph(self.model, self.task)
        self.num_frames = len(self.ref["ctrl"])
        self.batch = mujoco.batch.Batch(self.model, num_envs, nthread=nthread or min(2, os.cpu_count()),
                                        persistent=True)
        self._qpos, self._qvel = self.batch.bind("qpos"), self.batch.bind("qvel")
        self._ctrl = self.batch.bind("ctrl")
        self._xpos, self._xmat = self.batch.bind("xpos"), self.batch.bind("xmat")
        self._sensordata, self._site_xpos = self.batch.bind("sensordata"), self.batch.bind("site_xpos")
        self._index_model()
        self.num_actions = self.model.nu
        self.frame = np.zeros(num_envs, dtype=np.int64)  # reference frame each env is at
        self.steps = np.zeros(num_envs, dtype=np.int64)  # control steps since its reset
        self.diverged_total = 0
        # Per-env running state, filled by _observe / step.
        N = len(self.node_body)
        self._prev_pos = np.zeros((num_envs, N, 3))  # node positions at the previous observation
        self._prev_pos_valid = np.zeros(num_envs, bool)  # False right after a reset: velocity 0
        self._vel = np.zeros((num_envs, N, 3))  # finite-difference node velocities (m/s)
        self._force = np.zeros((num_envs, len(self.pair_a)))  # contact force per sensor pair (N)
        self._no_contact = np.zeros((num_envs, 2), np.int64)  # steps each hand has felt no force
        self._sums = np.zeros((num_envs, 5))  # running E_t, E_r, E_j, E_ft sums and frame count

    # -- indices, computed once --------------------------------------------------------------
    def _index_model(self):
        m, g, task = self.model, self.graph, self.task
        self.hjs = [hand_joints(m, s) for s in SIDES]
        names = g["node_names"]
        self.node_body = g["body_ids"]  # (N,)
        self.num_links = len(names) - 2
        self.link_side = g["node_side"][: self.num_links]  # (L,)
        self.palm_node = np.array([names.index(f"{s}_palm") for s in SIDES])
        self.part_body = np.array([m.body(task.tool_name).id, m.body(task.object_name).id])
        self.part_qpos = np.array([_part_qpos(m, n) for n in (task.tool_name, task.object_name)])
        self.part_dof = np.array([m.body(n).dofadr[0] for n in (task.tool_name, task.object_name)])
        self.tool_joint_qpos = tool_joint_adr(m, task)[0]  # (J,)
        if len(task.tool_joints) > TOOL_JOINT_SLOTS:
            raise ValueError(f"{task.name}: {len(task.tool_joints)} tool joints, at most {TOOL_JOINT_SLOTS} supported")
        self.fingers = self.hjs[0].fingers  # this hand's fingers (both sides have the same)
        nf = self.num_fingers = len(self.fingers)
        self.tip_site = np.array([m.site(f"{s}_{f}_tip").id for s in SIDES for f in self.fingers])  # (2F,)
        self.tip_node = np.array([names.index(b) for hj in self.hjs for b in hj.tip_body])  # (2F,)
        level = g["node_level"][: self.num_links]
        self.proximal = level == 1
        is_tip = np.isin(np.arange(self.num_links), self.tip_node)
        self.other = (level == 0) | ((level == 2) & ~is_tip)  # palm and middle links (not a two-link finger's tip)
        # Contact sensors: sensor k watches nodes (pair_a[k], pair_b[k]).
        pairs = monitored_pairs(m, task)
        self.pair_a = np.array([names.index(a) for a, _ in pairs])
        self.pair_b = np.array([names.index(b) for _, b in pairs])
        self.found_adr = np.array([m.sensor_adr[m.sensor(f"found_{a}_{b}").id] for a, b in pairs])
        self.force_adr = np.array([m.sensor_adr[m.sensor(f"force_{a}_{b}").id] for a, b in pairs])
        # Sensor -> link incidence (K, L): contact flag and force per hand link.
        self.sensor_link = np.zeros((len(pairs), self.num_links))
        hand_pairs = self.pair_a < self.num_links
        self.sensor_link[np.nonzero(hand_pairs)[0], self.pair_a[hand_pairs]] = 1.0
        # Each fingertip's sensor with its own hand's part (right: tool, left: object).
        part_node = np.where(np.arange(2 * nf) < nf, self.num_links, self.num_links + 1)
        self.tip_sensor = np.array([np.nonzero((self.pair_a == n) & (self.pair_b == p))[0][0]
                                    for n, p in zip(self.tip_node, part_node)])
        self.action_scale = np.zeros(m.nu)
        for hj in self.hjs:
            self.action_scale[hj.ctrl[hj.wrist[:3]]] = ACTION_SCALE_WRIST_POS
            self.action_scale[hj.ctrl[hj.wrist[3:]]] = ACTION_SCALE_WRIST_ROT
            self.action_scale[hj.ctrl[hj.finger]] = ACTION_SCALE_FINGER
        self.link_slices, link_dim = link_layout()
        self.state_slices, state_dim = state_layout(len(self.hjs[0].names))
        self.part_slices, part_dim = part_layout()
        type_dim = {"rh_state": state_dim, "rh_link": link_dim, "lh_state": state_dim, "lh_link": link_dim,
                    "tool": part_dim, "object": part_dim}
        self.graph["token_dim"] = [type_dim[n] for n in g["token_type_names"]]
        self.token_dim = max(self.graph["token_dim"])
        self.flat_dim = sum(self.graph["token_dim"][t] for t in g["token_type"])
        ref = self.ref
        ref_palm = ref["link_pos"][:, self.palm_node]  # (T, 2, 3)
        self.ref_wrist_vel = np.gradient(ref_palm, 1 / tasks.FPS, axis=0)
        self.ref_part_pose = np.stack([ref["tool_pose"], ref["object_pose"]], 1)  # (T, 2, 7)
        self.ref_part_mat = quat_to_mat(self.ref_part_pose[..., 3:])  # (T, 2, 3, 3)
        self.ref_part_vel = np.gradient(self.ref_part_pose[..., :3], 1 / tasks.FPS, axis=0)
        self.ref_tip_weight = np.clip((CONTACT_REF_NEAR - ref["tip_dist"]) / CONTACT_REF_RAMP, 0, 1)  # (T, 2F)
        touch = (ref["tip_dist"] < FAIL_REF_TOUCH).reshape(-1, 2, self.num_fingers)  # (T, 2, F)
        self.ref_touch = touch.any(2)  # (T, 2) per hand
        link_side_of_pair = np.where(self.pair_a < self.num_links, self.link_side[np.minimum(self.pair_a, self.num_links - 1)], -1)
        self.own_part_sensor = np.stack([(link_side_of_pair == k) & (self.pair_b == self.num_links + k)
                                         for k in range(2)]).astype(float)  # (2, K): hand k with its own part
        self.fail_tip = np.array([FAIL_TIP[f] for _ in SIDES for f in self.fingers])
        self.reward_tip = np.array([REWARD_TIP[f] for _ in SIDES for f in self.fingers])  # (2F, 2) weight, sharpness

    # -- public API ------------------------------------------------------------------------------
    def reset(self):
        """Reset every env; returns the observation dict."""
        self._reset_ids(np.arange(self.num_envs))
        return self._observe()

    def data(self, i):
        """A fresh MjData holding env i's current state, after mj_forward."""
        data = self.batch.get_data(int(i), mujoco.MjData(self.model))
        mujoco.mj_forward(self.model, data)
        return data

    def step(self, actions):
        """actions (B, A) in [-1, 1] (clipped), residuals on the next reference frame's PD targets.
        Returns obs, reward (B,), terminated (B,) failure or divergence, truncated (B,) end of
        the reference, info: reward_terms {name: (B,)}, diverged (count), and when some env
        finished: episode (metrics of the finished envs, with their env_ids) and final_obs (the
        observation of every env before the finished ones were reset)."""
        actions = self._check_actions(actions)
        nxt = np.minimum(self.frame + 1, self.num_frames - 1)
        self._ctrl[:] = self.ref["ctrl"][nxt] + actions * self.action_scale
        # Position and velocity stages at the new state come free in a persistent batch: node
        # poses and contacts are current. Contact forces are those the solver applied in the last
        # substep; recomputing them at the new state (mjSTAGE_ACC) would cost a constraint solve
        # (15-20% of a step) for controls that are never applied.
        self.batch.step(nstep=SUBSTEPS, stage=mujoco.mjtStage.mjSTAGE_VEL)
        self.frame, self.steps = nxt, self.steps + 1
        # MuJoCo resets an unstable simulation itself and counts a warning: catch both cases.
        unstable = self.batch.warning[:, UNSTABLE_WARNINGS, 1].sum(1)
        diverged = (unstable > self._unstable_count) | ~np.isfinite(self._qpos).all(1) | \
            ~(np.abs(self._qvel) < MAX_QVEL).all(1)
        self._unstable_count = unstable
        obs = self._observe()
        reward, terms, errors = self._reward_and_errors()
        failed = self._failed(errors) | diverged
        truncated = (self.frame >= self.num_frames - 1) & ~failed
        done = failed | truncated
        reward = np.where(diverged, 0.0, reward)
        self._accumulate(errors)
        term_values = self._tensor(np.stack(list(terms.values())))  # one conversion for all terms
        info = {"reward_terms": dict(zip(terms, term_values)), "diverged": int(diverged.sum())}
        if done.any():
            ids = np.nonzero(done)[0]
            info["episode"] = self._finish(ids, truncated[ids])
            info["final_obs"] = obs  # true observation of the finished envs, for bootstrapping
            self.diverged_total += int(diverged.sum())
            self._reset_ids(ids)
            obs = {k: v.clone() for k, v in obs.items()}
            for k, v in self._observe(ids).items():
                obs[k][ids] = v
        return obs, self._tensor(reward), self._tensor(failed), self._tensor(truncated), info

    # -- resets ----------------------------------------------------------------------------------
    def _reset_ids(self, ids):
        n = len(ids)
        last = max(1, int(0.98 * (self.num_frames - 1)))
        start = self.rng.integers(0, last, n) if self.random_start else np.zeros(n, dtype=np.int64)
        self.batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
        qpos = np.tile(self.model.qpos0, (n, 1))
        for hj in self.hjs:
            qpos[:, hj.qpos] = self.ref["ctrl"][start][:, hj.ctrl]
            hj.couple(qpos)
        for k in range(2):  # tool and object
            qpos[:, self.part_qpos[k]: self.part_qpos[k] + 7] = self.ref_part_pose[start, k]
        qpos[:, self.tool_joint_qpos] = self.ref["tool_joint"][start]
        self._qpos[ids] = qpos
        self._qvel[ids] = 0.0
        self._ctrl[ids] = self.ref["ctrl"][start]
        self.batch.forward(ids)
        self._unstable_count = self.batch.warning[:, UNSTABLE_WARNINGS, 1].sum(1)
        self.frame[ids], self.steps[ids] = start, 0
        self._prev_pos_valid[ids] = False
        self._no_contact[ids] = 0
        self._sums[ids] = 0.0

    def _check_actions(self, actions):
        a = actions.detach().cpu().numpy() if isinstance(actions, torch.Tensor) else np.asarray(actions)
        if a.shape != (self.num_envs, self.num_actions):
            raise ValueError(f"actions must have shape ({self.num_envs}, {self.num_actions}), got {tuple(a.shape)}")
        if not np.isfinite(a).all():
            raise ValueError("actions contain NaN or infinite values; nothing was stepped")
        return np.clip(a.astype(np.float64), -1.0, 1.0)

    # -- observations ----------------------------------------------------------------------------
    def _observe(self, rows=slice(None)):
        """Observation dict of the envs `rows` (all by default), from the current state."""
        L = self.num_links
        qpos, qvel, frame = self._qpos[rows], self._qvel[rows], self.frame[rows]
        pos = self._xpos[rows][:, self.node_body]  # (B, N, 3) node world positions
        B = len(pos)
        mat = self._xmat[rows][:, self.node_body].reshape(B, -1, 3, 3)  # (B, N, 3, 3)
        prev = np.where(self._prev_pos_valid[rows, None, None], self._prev_pos[rows], pos)
        vel = (pos - prev) * tasks.FPS  # (B, N, 3) finite-difference velocity over the control step
        self._prev_pos[rows], self._prev_pos_valid[rows], self._vel[rows] = pos, True, vel
        sensordata = self._sensordata[rows]
        found = sensordata[:, self.found_adr] > 0  # (B, K) contacts of the current state
        force_sensor = sensordata[:, self.force_adr[:, None] + np.arange(1, CONTACT_FORCE_DIM)]  # (B, K, 3)
        force = np.linalg.norm(force_sensor, axis=-1)  # (B, K) newtons, applied in the last substep
        self._force[rows] = force
        contact = np.zeros((B, L + 2, L + 2), bool)
        contact[:, self.pair_a, self.pair_b] = found
        contact[:, self.pair_b, self.pair_a] = found
        nxt = np.minimum(frame + 1, self.num_frames - 1)
        palm_pos, palm_mat = pos[:, self.palm_node], mat[:, self.palm_node]  # (B, 2, 3), (B, 2, 3, 3)
        wrist_of_link = palm_mat[:, self.link_side]  # (B, L, 3, 3)
        # Link tokens.
        link = np.zeros((B, L, link_layout()[1]))
        s = self.link_slices
        rel = pos[:, :L] - palm_pos[:, self.link_side]
        wrist_t = np.swapaxes(wrist_of_link, -1, -2)  # world -> wrist frame
        link[..., s["pos_in_wrist"]] = (wrist_t @ rel[..., None])[..., 0]
        link[..., s["rot_in_wrist"]] = rot6(wrist_t @ mat[:, :L])
        link[..., s["lin_vel"]] = vel[:, :L]
        link[..., s["ref_pos_delta"]] = self.ref["link_pos"][nxt] - pos[:, :L]
        link[..., s["contact"]] = (found.astype(float) @ self.sensor_link)[..., None] > 0
        link[..., s["contact_force"]] = np.log1p(force @ self.sensor_link)[..., None]
        # Hand state tokens.
        states = []
        for k, hj in enumerate(self.hjs):
            st = np.zeros((B, self.state_slices["ref_joint_delta"].stop))
            s, q = self.state_slices, qpos[:, hj.qpos]
            st[:, s["wrist_pos"]] = palm_pos[:, k]
            st[:, s["wrist_rot"]] = rot6(palm_mat[:, k])
            st[:, s["wrist_lin_vel"]] = qvel[:, hj.dof[hj.wrist[:3]]]
            st[:, s["wrist_ang_vel"]] = qvel[:, hj.dof[hj.wrist[3:]]]
            st[:, s["joint_pos"]], st[:, s["joint_cos"]], st[:, s["joint_sin"]] = q, np.cos(q), np.sin(q)
            st[:, s["joint_vel"]] = qvel[:, hj.dof]
            ref_palm_mat = self.ref["link_mat"][nxt, self.palm_node[k]]
            st[:, s["ref_wrist_pos_delta"]] = self.ref["link_pos"][nxt, self.palm_node[k]] - palm_pos[:, k]
            st[:, s["ref_wrist_rot_delta"]] = rotvec(ref_palm_mat @ np.swapaxes(palm_mat[:, k], -1, -2))
            st[:, s["ref_joint_delta"]] = self.ref["ctrl"][nxt][:, hj.ctrl] - q
            states.append(st)
        # Tool and object tokens.
        parts = np.zeros((B, 2, part_layout()[1]))
        s = self.part_slices
        part_pos, part_mat = pos[:, L:], mat[:, L:]  # (B, 2, 3), (B, 2, 3, 3)
        for k, name in enumerate(("right", "left")):
            rel = part_pos - palm_pos[:, k: k + 1]
            wrist_t = np.swapaxes(palm_mat[:, k: k + 1], -1, -2)  # (B, 1, 3, 3)
            parts[..., s[f"pos_in_{name}_wrist"]] = (wrist_t @ rel[..., None])[..., 0]
            parts[..., s[f"rot_in_{name}_wrist"]] = rot6(wrist_t @ part_mat)
        parts[..., s["lin_vel"]] = qvel[:, self.part_dof[:, None] + np.arange(3)]
        parts[..., s["ang_vel"]] = qvel[:, self.part_dof[:, None] + 3 + np.arange(3)]
        parts[..., s["ref_pos_delta"]] = self.ref_part_pose[nxt, :, :3] - part_pos
        parts[..., s["ref_rot_delta"]] = rotvec(self.ref_part_mat[nxt] @ np.swapaxes(part_mat, -1, -2))
        J = len(self.tool_joint_qpos)  # tool token only; the object is rigid
        parts[:, 0, s["joint_pos"].start: s["joint_pos"].start + J] = qpos[:, self.tool_joint_qpos]
        parts[:, 0, s["ref_joint_delta"].start: s["ref_joint_delta"].start + J] = \
            self.ref["tool_joint"][nxt] - qpos[:, self.tool_joint_qpos]
        # Assemble tokens in graph token order: rh state, rh links, lh state, lh links, tool, object.
        tokens = np.zeros((B, len(self.graph["token_type"]), self.token_dim), np.float32)
        flat, t = [], 0
        for k in range(2):
            side_links = link[:, self.link_side == k]
            for block in (states[k][:, None], side_links):
                tokens[:, t: t + block.shape[1], : block.shape[2]] = block
                flat.append(block.reshape(B, -1))
                t += block.shape[1]
        tokens[:, t: t + 2, : parts.shape[2]] = parts
        flat.append(parts.reshape(B, -1))
        obs = {"tokens": tokens, "pos": pos.astype(np.float32), "contact": contact,
               "flat": np.concatenate(flat, 1, dtype=np.float32)}
        return {k: self._tensor(v) for k, v in obs.items()}

    def _tensor(self, x):
        """numpy -> torch without any torch compute (which would wake its thread pool)."""
        x = np.ascontiguousarray(x, dtype=np.float32 if x.dtype == np.float64 else None)
        return torch.from_numpy(x).to(self.device)

    # -- reward, failure, metrics ----------------------------------------------------------------
    def _reward_and_errors(self):
        B, L, f = self.num_envs, self.num_links, self.frame
        pos = self._xpos[:, self.node_body]
        mat = self._xmat[:, self.node_body].reshape(B, -1, 3, 3)
        link_err = np.linalg.norm(pos[:, :L] - self.ref["link_pos"][f], axis=-1)  # (B, L)
        tip_err = np.linalg.norm(self._site_xpos[:, self.tip_site] - self.ref["tip_pos"][f], axis=-1)  # (B, 2F)
        wrist_err = link_err[:, self.palm_node]  # (B, 2)
        wrist_rot_err = rot_angle(mat[:, self.palm_node], self.ref["link_mat"][f][:, self.palm_node])
        part_err = np.linalg.norm(pos[:, L:] - self.ref_part_pose[f, :, :3], axis=-1)  # (B, 2)
        part_rot_err = rot_angle(mat[:, L:], self.ref_part_mat[f])
        wrist_vel_err = np.linalg.norm(self._vel[:, self.palm_node] - self.ref_wrist_vel[f], axis=-1)
        part_vel_err = np.linalg.norm(self._vel[:, L:] - self.ref_part_vel[f], axis=-1)
        tool_joint_err = np.abs(self._qpos[:, self.tool_joint_qpos] - self.ref["tool_joint"][f])  # (B, J)
        side = self.link_side
        prox = [np.mean(link_err[:, self.proximal & (side == k)], 1) for k in range(2)]
        other = [np.mean(link_err[:, self.other & (side == k)], 1) for k in range(2)]
        tip_force = self._force[:, self.tip_sensor]  # (B, 2F)
        weighted = tip_force * self.ref_tip_weight[f]
        contact_sum = weighted.reshape(B, 2, -1).sum(2)  # (B, 2) per hand
        exp = lambda wk, e: wk[0] * np.exp(-wk[1] * e)  # noqa: E731
        terms = {
            "wrist_pos": exp(REWARD_WRIST_POS, wrist_err).sum(1),
            "wrist_rot": exp(REWARD_WRIST_ROT, wrist_rot_err).sum(1),
            "wrist_vel": exp(REWARD_WRIST_VEL, wrist_vel_err).sum(1),
            "fingertips": (self.reward_tip[:, 0] * np.exp(-self.reward_tip[:, 1] * tip_err)).sum(1),
            "proximal": exp(REWARD_PROXIMAL, prox[0]) + exp(REWARD_PROXIMAL, prox[1]),
            "other_links": exp(REWARD_OTHER, other[0]) + exp(REWARD_OTHER, other[1]),
            "part_pos": exp(REWARD_PART_POS, part_err).sum(1),
            "part_rot": exp(REWARD_PART_ROT, part_rot_err).sum(1),
            "part_vel": exp(REWARD_PART_VEL, part_vel_err).sum(1),
            "contact": np.exp(-1.0 / (contact_sum + 1e-5)).sum(1),
            "tool_joint": exp(REWARD_TOOL_JOINT, tool_joint_err.mean(1)) if tool_joint_err.size else np.zeros(B),
        }
        errors = {"link": link_err, "tip": tip_err, "part": part_err, "part_rot": part_rot_err, "tip_force": tip_force}
        reward = np.nan_to_num(sum(terms.values()), nan=0.0)
        return reward, terms, errors

    def _failed(self, e):
        # A hand has lost its part when its reference touches the part but no link feels a force.
        held = (self._force @ self.own_part_sensor.T) > 0  # (B, 2)
        lost = self.ref_touch[self.frame] & ~held
        self._no_contact = np.where(lost, self._no_contact + 1, 0)
        side = self.link_side
        self.fail_causes = {  # (B,) each; kept for reports (python env.py TASK)
            "part_pos": (e["part"] > FAIL_PART_POS).any(1),
            "part_rot": (e["part_rot"] > FAIL_PART_ROT).any(1),
            "fingertip": (e["tip"] > self.fail_tip).any(1),
            "proximal_link": (e["link"][:, self.proximal] > FAIL_PROXIMAL).any(1),
            "other_link": (e["link"][:, self.other & (side >= 0)] > FAIL_OTHER).any(1),
            "lost_contact": (self._no_contact >= FAIL_NO_CONTACT_STEPS).any(1),
        }
        return np.any(list(self.fail_causes.values()), 0) & (self.steps >= FAIL_GRACE)

    def _accumulate(self, e):
        self._sums += np.stack([e["part"].mean(1) * 100, np.rad2deg(e["part_rot"]).mean(1) * 1.0,
                                e["link"].mean(1) * 100, e["tip"].mean(1) * 100, np.ones(self.num_envs)], 1)

    def _finish(self, ids, success):
        sums = np.nan_to_num(self._sums[ids], nan=1e3)
        n = np.maximum(sums[:, 4], 1)
        return {"E_t": sums[:, 0] / n, "E_r": sums[:, 1] / n, "E_j": sums[:, 2] / n, "E_ft": sums[:, 3] / n,
                "success": success.astype(float), "length": self.steps[ids].copy(), "env_ids": ids.copy()}



# ---------------------------------------------------------------------------------------------
# 5. A report for task authors: python env.py TASK [HAND]

def replay_report(task, hand="artimano", num_envs=8):
    """Build the reference and replay it with zero actions from frame 0; returns a dict of facts."""
    env = Env(task, hand, num_envs=num_envs, random_start=False)
    ref, T = env.ref, env.num_frames
    tool, obj = env.num_links, env.num_links + 1
    touching = np.zeros((T, num_envs), bool)  # tool-object contact per step, until the first reset
    part_err = np.full((T, num_envs), np.nan)
    alive, succeeded = np.ones(num_envs, bool), np.zeros(num_envs, bool)
    length, causes = np.full(num_envs, T - 1), {}
    env.reset()
    zeros = np.zeros((num_envs, env.num_actions))
    for t in range(1, T):
        obs, _, terminated, truncated, info = env.step(zeros)
        final = info.get("final_obs", obs)  # the state before finished envs were reset
        touching[t] = final["contact"][:, tool, obj].numpy() & alive
        tool_pos = final["pos"][:, tool].numpy()
        part_err[t] = np.where(alive, np.linalg.norm(tool_pos - env.ref_part_pose[t, 0, :3], axis=-1), np.nan)
        succeeded |= truncated.numpy() & alive
        ended = (terminated | truncated).numpy() & alive
        for name, flags in env.fail_causes.items():
            causes[name] = causes.get(name, 0) + int((flags & ended & terminated.numpy()).sum())
        length[ended] = t
        alive &= ~ended
        if not alive.any():
            break
    contact_frames = np.nonzero(touching.any(1))[0]
    return {
        "frames": T, "max_penetration_mm": 1000 * float(ref["max_penetration"]), "preload": ref["preload"],
        "reference_contact_s": float((ref["part_dist"] <= 0).sum() / tasks.FPS),
        "reference_first_contact_s": float(np.argmax(ref["part_dist"] <= 0) / tasks.FPS) if (ref["part_dist"] <= 0).any() else None,
        "replay_success": float(succeeded.mean()), "replay_mean_length_s": float(length.mean() / tasks.FPS),
        "replay_first_contact_s": float(contact_frames[0] / tasks.FPS) if len(contact_frames) else None,
        "replay_contact_share": float(touching[1:].sum() / max(1, (~np.isnan(part_err[1:])).sum())),
        "replay_tool_err_cm_at_1s_2s": [float(np.nanmean(part_err[min(int(s * tasks.FPS), T - 1)]) * 100) for s in (1, 2)],
        "failure_causes": {k: v for k, v in causes.items() if v}, "diverged": env.diverged_total,
    }


if __name__ == "__main__":
    import argparse
    parser = argparse.ArgumentParser(description="Build a task's reference, replay it with zero actions, report.")
    parser.add_argument("task", help=f"a task ({', '.join(tasks.names())}) or a reference .npz")
    parser.add_argument("--hand", default="artimano", help=f"hand model ({', '.join(HANDS)})")
    parser.add_argument("--save", default="", help="also write the reference to this .npz (the file schema)")
    cli = parser.parse_args()
    try:
        for key, value in replay_report(cli.task, cli.hand).items():
            print(f"{key:32s} {value}")
        if cli.save:
            task = tasks.get(cli.task)
            save_reference_file(cli.save, task, cli.hand, load_reference(task, cli.hand))
            print(f"reference written to {cli.save}")
    except ValueError as e:
        parser.exit(2, f"error: {e}\n")
