"""Grasps from physics: close a hand's fingers onto its part in simulation, then back off.

    q, squeezes = close_grasp(model, task, "rh", in_palm)          # one grip (G,) and which joints squeeze
    grip, squeezes = grasp_per_frame(model, task, "rh", in_palm, tool_joint)   # (K, G), every frame

Data flow: the scene is put at the wrist's home pose (palm axes = world axes) with the part at its
pose in the palm, pinned there, and the other part parked out of the way; gravity is off. The
finger position actuators close each joint towards its closing target until its own link touches
the part or it stalls behind its command (a link further out touches); the fingers relax onto the
surface, and each link is then backed off, distal first, until it rests on the surface (soft
contacts under load sink in by millimetres). An articulated tool is grasped at several angles of
its first joint (task.grasp_at) and the grips are interpolated over the reference, each frame
backed off again. tasks/_reference.py adds the pre-load on top.
"""
from dataclasses import dataclass
from functools import partial

import mujoco
import numpy as np

import hands
from tasks._scene import (HAND_HOME, SUBSTEPS, body_mask, colliding_only, deepest_penetration, kinematics_and_contacts,
                          part_qpos_adr, tool_joint_adr, without_gravity)
from tasks._task import FPS

CLOSE_SPEED = 0.02  # rad per frame while closing the fingers onto a part
CLOSE_SECONDS = 3.0  # the closing gives up after this long
PARKED = (5.0, 5.0, 5.0)  # m: where the other part waits while one hand's grasp is closed
RELAX_FRAMES = 30  # frames of relaxing onto the surface after closing
BACK_OFF_STEP = 0.005  # rad per back-off step onto the surface
SURFACE_TOLERANCE = 0.0005  # m: a link this deep counts as resting on the surface
STALL = 0.05  # rad: a closing joint this far behind its command is held back by a contact
ABDUCTION_CLOSED = 0.6  # rad: the thumb's CMC abduction when the hand closes


def held_part(task, side):
    """(body name, pose in the palm frame (7,), reference key) of the part that side holds."""
    if side == "rh":
        return task.tool_name, task.tool_in_palm, "tool_pose"
    return task.object_name, task.object_in_palm, "object_pose"


def _closing_target(joint_name, upper, task):
    """Where a finger joint is driven while closing: the task's override, else the joint's
    flexion limit, the thumb's abduction, or 0 (abduction and rotation stay neutral)."""
    for suffix, value in task.close.items():
        if joint_name.endswith(suffix):
            return value
    if joint_name.endswith(hands.FLEXION_SUFFIXES):
        return upper
    if joint_name.endswith("_cmc_abd"):
        return ABDUCTION_CLOSED
    return 0.0


@dataclass
class _PinnedPart:
    """A part held fixed in the grasp scene: its free joint's pose and its own joints' angles."""
    qpos_adr: int
    pose: np.ndarray  # (7,)
    dof_adr: int
    joint_qpos: np.ndarray  # (R,) qpos addresses of the tool joints held (empty for none)
    joint_dof: np.ndarray
    joints: np.ndarray  # (R,) their angles

    def hold(self, data):
        data.qpos[self.qpos_adr: self.qpos_adr + 7] = self.pose
        data.qvel[self.dof_adr: self.dof_adr + 6] = 0.0
        data.qpos[self.joint_qpos] = self.joints
        data.qvel[self.joint_dof] = 0.0


def grasp_scene_at_home(model, data, task, side, in_palm):
    """Put data in the grasp scene at the wrist's home pose: side's part at its pose in the palm
    in_palm (7,), the other part parked out of the way; returns the part's qpos (7,)."""
    part = held_part(task, side)[0]
    other = task.object_name if part == task.tool_name else task.tool_name
    data.qpos[part_qpos_adr(model, other): part_qpos_adr(model, other) + 3] = PARKED
    part_q = np.concatenate([np.array(HAND_HOME[side]) + in_palm[:3], in_palm[3:]])
    data.qpos[part_qpos_adr(model, part): part_qpos_adr(model, part) + 7] = part_q
    return part_q


def close_grasp(model, task, side, in_palm, tool_joint=(), start=None, from_fit=False, hold=None):
    """Close side's fingers onto its part held at in_palm (7,) (the tool's joints at tool_joint,
    right hand only), from open fingers or from finger angles start (G,). from_fit: start is a
    retargeting fit, which may reach into the part: each link is first moved out of it, closing
    only flexes (abduction and rotation keep the fit), and backing off may turn a joint either
    way. hold (G,) bool: joints kept at start (a finger placed onto the part, which flexing would
    take off it). Returns the finger angles (G,) and which of them squeeze the part (flexion
    joints, not held, whose link touched, or a coupled joint's)."""
    model = without_gravity(model)
    data = mujoco.MjData(model)
    hj = hands.hand_joints(model, side)
    flexion = np.array([n.endswith(hands.FLEXION_SUFFIXES) for n in hj.finger_names])
    target = np.array([_closing_target(n, hj.upper[k], task) for n, k in zip(hj.finger_names, hj.finger)])
    if from_fit:
        target = np.where(flexion, target, start)
    hold = np.zeros(len(target), bool) if hold is None else np.asarray(hold, bool)
    target = np.where(hold, start if start is not None else 0.0, target)
    part = held_part(task, side)[0]
    joint_qpos, joint_dof = tool_joint_adr(model, task) if side == "rh" and len(tool_joint) else ([], [])
    pin = _PinnedPart(part_qpos_adr(model, part), grasp_scene_at_home(model, data, task, side, in_palm),
                      model.body(part).dofadr[0], joint_qpos, joint_dof, tool_joint)
    part_bodies = hands.subtree_bodies(model, part)
    ctrl = np.zeros(len(hj.finger)) if start is None else np.array(start, float)
    hj.set_fingers(data.qpos, ctrl)
    if from_fit:
        pin.hold(data)
        ctrl = back_off(model, data, hj, ctrl, part_bodies, either_way=True)
        hj.set_fingers(data.qpos, ctrl)
    touched = _close_fingers(model, data, hj, pin, ctrl, target, part_bodies)
    for _ in range(RELAX_FRAMES * SUBSTEPS):  # command the angles reached: contacts push the links out
        data.ctrl[hj.ctrl[hj.finger]] = data.qpos[hj.qpos[hj.finger]]
        _pinned_step(model, data, pin)
    data.qvel[:] = 0.0
    q = back_off(model, data, hj, data.qpos[hj.qpos[hj.finger]].copy(), part_bodies, either_way=from_fit)
    return q, touched & flexion & ~hold


def _pinned_step(model, data, pin):
    pin.hold(data)
    mujoco.mj_step(model, data)


def _close_fingers(model, data, hj, pin, ctrl, target, part_bodies):
    """Drive the finger commands ctrl (G,) towards target at CLOSE_SPEED; joint k stops when its
    own link touches the part, or when it stalls behind its command. Returns (G,) which joints squeeze
    the part: those that stopped so, and those whose closing ends with a link of a joint coupled to
    them on the part (a coupled finger may close to its limit, its distal link pressing into the part,
    without its first link touching or stalling)."""
    joint_body = model.jnt_bodyid[[model.joint(n).id for n in hj.finger_names]]
    body_at_qpos = dict(zip(model.jnt_qposadr.tolist(), model.jnt_bodyid.tolist()))
    coupled = list(zip(hj.follower_qpos.tolist(), hj.leader_qpos.tolist()))   # (follower, leader) qpos addresses
    follower_links = [{body_at_qpos[f] for f, lead in coupled if lead == adr} for adr in hj.qpos[hj.finger].tolist()]
    moving = np.ones(len(ctrl), bool)
    touched = np.zeros(len(ctrl), bool)
    for _ in range(int(CLOSE_SECONDS * FPS)):
        ctrl = np.where(moving, ctrl + np.clip(target - ctrl, -CLOSE_SPEED, CLOSE_SPEED), ctrl)
        data.ctrl[hj.ctrl[hj.finger]] = ctrl
        for _ in range(SUBSTEPS):
            _pinned_step(model, data, pin)
        contact_bodies = {int(model.geom_bodyid[g]) for c in data.contact[: data.ncon] for g in c.geom
                          if {int(model.geom_bodyid[c.geom[0]]), int(model.geom_bodyid[c.geom[1]])} & part_bodies}
        hit = np.array([int(b) in contact_bodies for b in joint_body])  # the joint's own link touches
        stalled = np.abs(ctrl - data.qpos[hj.qpos[hj.finger]]) > STALL  # a link further out holds it back
        touched |= (hit | stalled) & moving
        moving &= ~hit & ~stalled & (np.abs(target - ctrl) > 1e-9)
        if not moving.any():
            break
    return touched | np.array([bool(links & contact_bodies) for links in follower_links])


# ---------------------------------------------------------------------------------------------
# Backing off onto the surface

def _links_penetration(model, data, hj, q, links, part_bodies):
    """Deepest penetration (m) of the bodies `links` into the part with the fingers at q (G,) (sets of
    body ids or their body_mask)."""
    hj.set_fingers(data.qpos, q)
    kinematics_and_contacts(model, data)
    return deepest_penetration(model, data, links, part_bodies)


def _open_onto_surface(q, k, lower, penetration):
    """Open joint k of q until its links rest on the surface (or its lower limit); q in place."""
    while q[k] > lower + BACK_OFF_STEP and penetration(q) > SURFACE_TOLERANCE:
        q[k] -= BACK_OFF_STEP
    return q


def _turn_onto_surface(q, k, lower, upper, penetration):
    """Turn joint k of q either way, whichever brings its links out of the part furthest."""
    best, best_depth = q.copy(), penetration(q)
    for direction in (-1.0, 1.0):
        trial, trial_depth = q.copy(), best_depth
        while trial_depth > SURFACE_TOLERANCE and lower <= trial[k] + direction * BACK_OFF_STEP <= upper:
            trial[k] += direction * BACK_OFF_STEP
            trial_depth = penetration(trial)
            if trial_depth < best_depth - 1e-6:
                best, best_depth = trial.copy(), trial_depth
    return best


def back_off(model, data, hj, q, part_bodies, either_way=False):
    """Open the finger joints q (G,), distal first, until each link rests on the part's surface;
    with either_way, a joint may also turn the other way, whichever brings its links out.
    Returns the new angles; data is left at them, poses and contacts current."""
    joint_body = model.jnt_bodyid[[model.joint(n).id for n in hj.finger_names]]
    lower, upper = hj.lower[hj.finger], hj.upper[hj.finger]
    moved = [hands.subtree_bodies(model, int(b)) for b in joint_body]  # the links each joint moves
    checked = colliding_only(model, set().union(*moved) | part_bodies)  # only their contacts are checked
    part_mask, q = body_mask(model, part_bodies), q.copy()
    for k in sorted(range(len(q)), key=lambda k: -hands.tree_level(model, joint_body[k])):
        penetration = partial(_links_penetration, checked, data, hj, links=body_mask(model, moved[k]),
                              part_bodies=part_mask)
        if either_way:
            q = _turn_onto_surface(q, k, lower[k], upper[k], penetration)
        else:
            q = _open_onto_surface(q, k, lower[k], penetration)
    hj.set_fingers(data.qpos, q)
    kinematics_and_contacts(model, data)
    return q


def _back_off_along_tool_joint(model, task, in_palm, tool_joint, grip):
    """Interpolated grips (K, G) on an articulated tool, each backed off onto the surface at its
    frame's joint angles (grips closed at neighbouring angles can overlap the part in between)."""
    data = mujoco.MjData(model)
    hj = hands.hand_joints(model, "rh")
    joint_qpos = tool_joint_adr(model, task)[0]
    grasp_scene_at_home(model, data, task, "rh", in_palm)
    part_bodies, hand_bodies = hands.subtree_bodies(model, task.tool_name), hands.subtree_bodies(model, "rh_palm")
    out, done = grip.copy(), {}
    for k in range(len(grip)):
        key = tuple(np.round(tool_joint[k], 5))
        if key not in done:  # frames at the same angles share the result (holds, repeats)
            data.qpos[joint_qpos] = tool_joint[k]
            hj.set_fingers(data.qpos, grip[k])
            kinematics_and_contacts(model, data)
            deep = deepest_penetration(model, data, hand_bodies, part_bodies) > SURFACE_TOLERANCE
            done[key] = back_off(model, data, hj, grip[k], part_bodies) if deep else grip[k]
        out[k] = done[key]
    return out


def grasp_per_frame(model, task, side, in_palm, tool_joint, start=None, from_fit=False, hold=None):
    """side's grip at every reference frame, (K, G), and which finger joints squeeze (G,).
    A rigid part is grasped once. The right hand on an articulated tool is grasped at each of
    task.grasp_at (angles of the tool's first joint) in turn, each closing from the grip before
    it, and the grips are interpolated over the reference's angle of that joint (tool_joint (K, R))."""
    K = len(tool_joint)
    if not (side == "rh" and task.grasp_at):
        q, squeezes = close_grasp(model, task, side, in_palm, start=start, from_fit=from_fit, hold=hold)
        return np.tile(q, (K, 1)), squeezes
    closed = []
    for angle in task.grasp_at:
        closed.append(close_grasp(model, task, side, in_palm, np.r_[angle, tool_joint[0, 1:]],
                                  start=closed[-1][0] if closed else start, from_fit=from_fit and not closed,
                                  hold=hold))
    angles = np.array(task.grasp_at)
    order = np.argsort(angles)
    grips = np.array([c[0] for c in closed])[order]  # (grasp_at, G)
    grip = np.stack([np.interp(tool_joint[:, 0], angles[order], grips[:, j]) for j in range(grips.shape[1])], 1)
    squeezes = np.any([c[1] for c in closed], 0)
    return _back_off_along_tool_joint(model, task, in_palm, tool_joint, grip), squeezes
