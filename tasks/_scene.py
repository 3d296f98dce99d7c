"""The scene of a task: a table, both hands, the tool and the object, as one MjSpec.

    spec = scene_spec(task, "artimano")        # env.py adds its contact sensors, then compiles
    data.qpos[:] = scene_qpos(model, hjs, task, ref, frame)
    kinematics_and_contacts(model, data)       # poses and contacts of that frame, no dynamics

Data flow: the hands' MJCF files (hands/) and the task's tool and object MJCF are merged into
one document; each hand's floating wrist is put at HAND_HOME (its slides' origin), the tool and
object get free joints and the contact settings of parts. On the compiled model, the functions
below place a reference frame (wrist actuator targets from palm poses, hands, parts, the tool's
joints) and measure how deep hand links sit inside the parts: what the grasp closing, the
reference synthesis and its penetration check need.
"""
import copy
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

import hands
from hands.rotation import (euler_xyz, euler_xyz_to_quat, quat_axis_angle, quat_conj, quat_mul, quat_to_mat, rotate,
                            rotvec_to_quat)

# Physics and control
PHYSICS_DT = 1.0 / 240.0  # s; finer than 1/120 so that contacts on 12 g links stay stiff
SUBSTEPS = 4  # physics steps per control step (60 Hz)
HAND_HOME = {"rh": (-0.10, -0.15, 0.20), "lh": (-0.10, 0.10, 0.20)}  # wrist slide origin (m)
# Start perturbations for evaluation from frame 0 (stds, clipped at 2 std), of the order of the
# demonstration errors (tasks/_demonstration.py); see `perturbed_start`
START_WRIST_POS = 0.003  # m: each hand, with its held part, moved along each axis
START_WRIST_ROT = 0.03  # rad: each hand, with its held part, turned about each palm axis
START_PART_SHIFT = 0.0003  # m: each part moved in its hand's grasp along each axis (on the table: x and y)
START_PART_TURN = 0.003  # rad: each part turned in its hand's grasp about each axis (on the table: the vertical)
START_FINGER = 0.0  # rad: finger joints bent (within range); off: 0.05 put clean cut_bread 9.9 mm inside
START_NEAR_TABLE = 0.02  # m: a part closer to the table than this moves only along it and about the vertical

SCENE_XML = f"""<mujoco model="physgraph_scene">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{PHYSICS_DT}" integrator="implicitfast" cone="elliptic"/>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1"/>
    <geom name="table" type="box" size="0.5 0.5 0.02" pos="0 0 -0.02" contype="2" conaffinity="3"
          rgba="0.55 0.45 0.35 1"/>
  </worldbody>
</mujoco>"""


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


def scene_spec(task, hand):
    """MjSpec of the whole scene without sensors: table, both hands, tool, object.

    Hand geoms have contype 1 / conaffinity 2 (the hands never touch themselves or each other);
    table, tool and object have contype 2 / conaffinity 3 (they touch the hands and each other).
    """
    scene = ET.fromstring(SCENE_XML)
    for side in hands.SIDES:
        with open(hands.hand_file(hand, side)) as f:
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
    return spec


def without_gravity(model):
    """A copy of model with gravity off (grasps are closed on parts pinned in the palm)."""
    weightless = copy.deepcopy(model)
    weightless.opt.gravity[:] = 0.0
    return weightless


# ---------------------------------------------------------------------------------------------
# Addresses and poses in the compiled scene

def part_qpos_adr(model, name):
    """qpos address of a part's free joint (position 3, then quaternion 4)."""
    return model.jnt_qposadr[model.body(name).jntadr[0]]


def tool_joint_adr(model, task):
    """qpos and dof addresses (R,) of the articulated tool's joints, in task.tool_joints order."""
    ids = [model.joint(n).id for n in task.tool_joints]
    return model.jnt_qposadr[ids].astype(np.int64), model.jnt_dofadr[ids].astype(np.int64)


def scene_qpos(model, hjs, task, ref, frame):
    """qpos of the full scene at reference frame `frame`: hands at their PD targets, parts at their poses."""
    qpos = model.qpos0.copy()
    for hj in hjs:
        qpos[hj.qpos] = ref["ctrl"][frame][hj.ctrl]
        hj.couple(qpos)
    for name, key in ((task.tool_name, "tool_pose"), (task.object_name, "object_pose")):
        adr = part_qpos_adr(model, name)
        qpos[adr: adr + 7] = ref[key][frame]
    qpos[tool_joint_adr(model, task)[0]] = ref["tool_joint"][frame]
    return qpos


def parts_near_table(model, task, qpos):
    """(2,) bool: whether the tool and the object in the state qpos (nq,) are closer to the table
    than START_NEAR_TABLE (resting on it or steadied on it)."""
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    table = model.geom("table").id
    near = []
    for name in (task.tool_name, task.object_name):
        bodies = hands.subtree_bodies(model, name)
        near.append(min(mujoco.mj_geomDistance(model, data, g, table, START_NEAR_TABLE, None)
                        for g in range(model.ngeom) if model.geom_bodyid[g] in bodies) < START_NEAR_TABLE)
    return np.array(near)


def perturbed_start(qpos, hjs, part_qpos, rng, near_table=(False, False)):
    """Start states qpos (B, nq) perturbed by the START_* stds (each draw clipped at 2 std), from rng.
    hjs[k] holds the part whose free joint is at part_qpos[k] (the right hand the tool, the left the
    object). Each hand and its part move together, so the grasp is kept and the fingers do not run
    into the part: the palm is moved (START_WRIST_POS per axis) and turned (START_WRIST_ROT about
    each palm axis), and the same rigid motion is applied to the part; a part near the table
    (near_table[k], `parts_near_table`) moves with its hand only along the table plane and about
    the vertical through the palm, so it neither sinks into the table nor lifts off it. Then each
    part moves a little in its grasp (START_PART_SHIFT, START_PART_TURN; planar near the table)
    and finger joints are bent (START_FINGER, within range). PD targets stay the reference's."""
    qpos = qpos.copy()
    B = len(qpos)
    draw = lambda std, size: std * np.clip(rng.standard_normal((B, size)), -2, 2)  # noqa: E731
    planar = np.array([1.0, 1.0, 0.0])
    for hj, adr, near in zip(hjs, part_qpos, near_table):
        home = np.array(HAND_HOME["rh" if hj.names[0].startswith("rh_") else "lh"])
        slides, hinges = hj.qpos[hj.wrist[:3]], hj.qpos[hj.wrist[3:]]
        palm_pos, palm_quat = home + qpos[:, slides], euler_xyz_to_quat(qpos[:, hinges])
        if near:  # along the table and about the vertical: a rotation in the world frame
            new_pos = palm_pos + draw(START_WRIST_POS, 3) * planar
            turn = quat_axis_angle((0, 0, 1), draw(START_WRIST_ROT, 1)[:, 0])
        else:  # about the palm's own axes: turn = palm * d * palm^-1 in the world frame
            new_pos = palm_pos + draw(START_WRIST_POS, 3)
            turn = quat_mul(palm_quat, quat_mul(rotvec_to_quat(draw(START_WRIST_ROT, 3)), quat_conj(palm_quat)))
        old_angles = qpos[:, hinges]
        angles = euler_xyz(quat_to_mat(quat_mul(turn, palm_quat)))
        qpos[:, slides] = new_pos - home
        qpos[:, hinges] = old_angles + (angles - old_angles + np.pi) % (2 * np.pi) - np.pi  # the reference's branch
        part_pos, part_quat = qpos[:, adr: adr + 3], qpos[:, adr + 3: adr + 7]
        shift = draw(START_PART_SHIFT, 3) * (planar if near else 1.0)
        nudge = rotvec_to_quat(draw(START_PART_TURN, 3) * (np.array([0.0, 0.0, 1.0]) if near else 1.0))
        qpos[:, adr: adr + 3] = new_pos + rotate(turn, part_pos - palm_pos) + shift
        qpos[:, adr + 3: adr + 7] = quat_mul(nudge, quat_mul(turn, part_quat))
        if START_FINGER:
            fingers = qpos[:, hj.qpos[hj.finger]] + draw(START_FINGER, len(hj.finger))
            qpos[:, hj.qpos[hj.finger]] = np.clip(fingers, hj.lower[hj.finger], hj.upper[hj.finger])
        hj.couple(qpos)
    return qpos


def palm_pose_from_part(part_pose, in_palm):
    """World palm position (..., 3) and rotation (..., 3, 3) holding a part at part_pose (..., 7)
    when the part's pose in the palm frame is in_palm (7,)."""
    r_part, r_off = quat_to_mat(part_pose[..., 3:]), quat_to_mat(np.asarray(in_palm[3:]))
    r_palm = r_part @ r_off.T
    return part_pose[..., :3] - np.einsum("...ij,j->...i", r_palm, np.asarray(in_palm[:3])), r_palm


def wrist_ctrl(side, pos, mat):
    """Wrist actuator targets (K, 6) for palm world positions (K, 3) and rotations (K, 3, 3)."""
    return np.concatenate([pos - np.array(HAND_HOME[side]), np.unwrap(euler_xyz(mat), axis=0)], 1)


# ---------------------------------------------------------------------------------------------
# Kinematic contact checks

def kinematics_and_contacts(model, data):
    """Poses and contacts of the state in data, no dynamics: all that kinematic checks need."""
    mujoco.mj_kinematics(model, data)
    mujoco.mj_collision(model, data)


def body_mask(model, bodies):
    """(nbody,) bool: which bodies are in `bodies` (a set of body ids); a loop of penetration checks on
    the same bodies passes it instead of the set."""
    mask = np.zeros(model.nbody, bool)
    mask[list(bodies)] = True
    return mask


def colliding_only(model, bodies):
    """A copy of model in which only the geoms of `bodies` (a set of body ids) collide, each pair as in
    model: the same contacts among them, found without the rest of the scene's pairs."""
    masked = copy.copy(model)   # a full copy (mj_copyModel)
    off = ~body_mask(model, bodies)[model.geom_bodyid]
    masked.geom_contype[off], masked.geom_conaffinity[off] = 0, 0
    return masked


def _penetration_per_contact(model, data, hand_bodies, part_bodies):
    """(ncon,) depth (m, > 0 inside) of each contact between a hand body and a part body, else 0
    (hand_bodies, part_bodies: sets of body ids, or their body_mask)."""
    hand, part = (b if isinstance(b, np.ndarray) else body_mask(model, b) for b in (hand_bodies, part_bodies))
    geoms = data.contact.geom  # (ncon, 2)
    b1, b2 = model.geom_bodyid[geoms[:, 0]], model.geom_bodyid[geoms[:, 1]]
    return np.where((hand[b1] & part[b2]) | (hand[b2] & part[b1]), -data.contact.dist, 0.0)


def deepest_penetration(model, data, hand_bodies, part_bodies):
    """Deepest penetration (m, >= 0) between any hand body and any part body in data.contact."""
    if data.ncon == 0:
        return 0.0
    return max(float(np.max(_penetration_per_contact(model, data, hand_bodies, part_bodies))), 0.0)


def deepest_geom_pair(model, data, hand_bodies, part_bodies):
    """Names of the two geoms of the deepest hand-part contact in data.contact (for messages)."""
    if data.ncon == 0:
        return "", ""
    k = int(np.argmax(_penetration_per_contact(model, data, hand_bodies, part_bodies)))
    geoms = data.contact.geom
    return model.geom(geoms[k, 0]).name, model.geom(geoms[k, 1]).name
