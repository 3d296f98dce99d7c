"""The reference of a task for a hand: PD targets and link poses at 60 Hz, synthesised and cached.

    ref = load_reference(task, "shadow")            # recipe "demonstration" (the default), from .cache/
    ref = load_reference(task, "shadow", "clean")   # the clean recipe: synthesised (ArtiMANO) or retargeted

A reference is a dict of arrays over K frames: `ctrl` (K, A) the PD targets of every actuator,
`tool_pose`, `object_pose` (K, 7), `tool_joint` (K, R), `link_pos` (K, L, 3) and `link_mat`
(K, L, 3, 3) of the hand links, `tip_pos` (K, 2D, 3) of the fingertip sites, `tip_dist` (K, 2D)
of each fingertip to its hand's part, `part_dist` (K,) tool to object, `penetration` (K,) of the
deepest hand link into tool or object, `max_penetration`, `preload` (2,); a clean reference also
has `contact_ctrl` (K, A), its targets without the pre-load, and when retargeted
`retarget_tip_error`; a demonstration has `clean_tip_dist` (K, 2D), the true grasp's.

Data flow, the recipe (`synthesise_reference`), for SOURCE_HAND (ArtiMANO):
1. the task motion gives tool and object poses per frame (and an articulated tool's joints);
2. each wrist follows from its part's pose and the part's pose in the palm (`Grasp.in_palm`);
3. each grasp is closed in simulation (tasks/_grasp.py), from open fingers or `Grasp.start`;
4. the pre-load: the largest squeeze past contact whose penetration stays in bounds;
5. forward kinematics of every frame, and the penetration check (`reference_kinematics`).
Other hands (`retarget_reference`) take ArtiMANO's reference as their source: their fingertips are
fitted to the source's (hands/retarget.py), which gives each Grasp its start and, where this hand's
palm would sit inside the part, a part moved out along the palm normal; then the same recipe, and
a pass moving fingers out of parts where a longer finger runs into one (on the targets with and
without the pre-load, so the demonstration's true grasp is the moved one). The demonstration recipe
(tasks/_demonstration.py, the default) takes a clean reference's true grasp (no pre-load) and adds
the errors of motion capture and retargeting; its penetration is reported, not checked. Every
reference is cached in .cache/ under a hash of its inputs (`_cache_path`).
"""
import hashlib
import os
import re
from dataclasses import dataclass, replace
from typing import Optional

import mujoco
import numpy as np

import hands
from hands.retarget import fit_fingertips, matched_fingertips
from tasks._demonstration import DEMONSTRATION_ERRORS, demonstration_targets
from tasks._grasp import SURFACE_TOLERANCE, back_off, close_grasp, grasp_per_frame, grasp_scene_at_home, held_part
from tasks._scene import (HAND_HOME, deepest_geom_pair, deepest_penetration, kinematics_and_contacts,
                          palm_pose_from_part, scene_qpos, scene_spec, tool_joint_adr, wrist_ctrl)
from tasks._task import FPS, geometry_name

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CACHE_DIR = os.path.join(ROOT, ".cache")
REFERENCE_VERSION = 13  # bump when the reference recipe changes in a way the hashed files do not show
SOURCE_HAND = "artimano"  # tasks synthesise their grasps for this hand; the others are retargeted
RECIPES = ("demonstration", "clean")  # the default first

PRELOAD_CHOICES = (0.15, 0.12, 0.09, 0.06, 0.03, 0.0)  # rad past contact, largest that fits
MAX_PENETRATION = 0.005  # m: no hand link deeper than this into tool or object at any frame
PRELOAD_PENETRATION = 0.004  # m: the pre-load keeps this margin under MAX_PENETRATION
PRELOAD_CHECK_EVERY = 10  # frames between the pre-load's penetration checks
RETARGET_CLEARANCE_TRIES = 4  # times the part may move out along the palm normal to fit the grasp
SOURCE_TOUCH = 0.0  # m: a source fingertip this near its part at frame 0 is in the grasp (its finger must close on it)
CLOSED_REACH = 0.001  # m: after closing, a finger in the grasp has a link at most this far from the part
RETARGET_SHIFT_TRIES = 3  # times the part may shift in the palm towards a finger of the grasp that misses it
REACH_SAMPLES = 400  # joint samples searched for a touching pose of a finger the fit leaves off the part


class ReferenceBuildError(RuntimeError):
    """A task's reference cannot be built for a hand (a grasp that does not close, links inside a part):
    one line naming the task, the hand and what failed; the command lines print it and exit 2."""


@dataclass
class Grasp:
    """How one hand's grasp is made: the part's pose in its palm frame and where closing starts."""
    in_palm: np.ndarray  # (7,) the part's pose in the palm frame while held
    start: Optional[np.ndarray] = None  # (G,) finger angles of a retargeting fit; None: close from open
    hold: Optional[np.ndarray] = None  # (G,) bool: joints the closing keeps at start (fingers placed onto the part)


def task_grasps(task):
    """The task's own grasps (for SOURCE_HAND): its parts' poses in the palms, closing from open."""
    return {side: Grasp(np.array(held_part(task, side)[1], float)) for side in hands.SIDES}


def _motion(task):
    """The task motion at 60 Hz: a reference dict with tool_pose, object_pose (K, 7), tool_joint (K, R)."""
    times = np.arange(int(round(task.duration * FPS)) + 1) / FPS
    K = len(times)
    motion = task.motion(times)
    tool_joint = np.asarray(motion.get("tool_joint", np.zeros((K, 0))), float).reshape(K, len(task.tool_joints))
    return {"tool_pose": motion["tool_pose"], "object_pose": motion["object_pose"], "tool_joint": tool_joint,
            "tool_name": task.tool_name, "object_name": task.object_name}


def synthesise_targets(model, task, grasps):
    """Steps 1-4 of the recipe: the motion, each hand's wrist targets, grasp and pre-load; a
    reference with poses and PD targets (ctrl, preload) only. grasps: {side: Grasp}."""
    hjs = [hands.hand_joints(model, s) for s in hands.SIDES]
    ref = _motion(task)
    ctrl = np.zeros((len(ref["tool_joint"]), model.nu))
    contact_ctrl, preload = ctrl.copy(), []
    for hj, side in zip(hjs, hands.SIDES):  # the right hand first: its pre-load check sees the left at rest
        grasp, key = grasps[side], held_part(task, side)[2]
        ctrl[:, hj.ctrl[hj.wrist]] = wrist_ctrl(side, *palm_pose_from_part(ref[key], grasp.in_palm))
        grip, squeezes = grasp_per_frame(model, task, side, grasp.in_palm, ref["tool_joint"], grasp.start,
                                         from_fit=grasp.start is not None, hold=grasp.hold)
        contact_ctrl[:, hj.ctrl[hj.wrist]] = ctrl[:, hj.ctrl[hj.wrist]]
        contact_ctrl[:, hj.ctrl[hj.finger]] = np.clip(grip, hj.lower[hj.finger], hj.upper[hj.finger])
        add_preload = _add_preload if grasp.start is None else _add_preload_per_finger  # retargeted: per finger
        preload.append(add_preload(model, hjs, task, {**ref, "ctrl": ctrl}, side, grip, squeezes))
    ref["ctrl"], ref["contact_ctrl"] = ctrl, contact_ctrl  # with and without the pre-load
    ref["preload"] = np.array(preload)
    return ref


def _add_preload(model, hjs, task, ref, side, grip, squeezes):
    """Set side's finger targets in ref["ctrl"] (K, A), in place, to the grip (K, G) plus the
    largest squeeze of PRELOAD_CHOICES on the squeezing joints whose kinematic penetration stays
    within PRELOAD_PENETRATION on every PRELOAD_CHECK_EVERY-th frame; returns the squeeze (rad)."""
    hj = hjs[hands.SIDES.index(side)]
    data = mujoco.MjData(model)
    hand_bodies = {model.body(n).id for n in hands.hand_link_names(model) if n.startswith(side)}
    part_bodies = hands.subtree_bodies(model, held_part(task, side)[0])
    for squeeze in PRELOAD_CHOICES:
        ref["ctrl"][:, hj.ctrl[hj.finger]] = np.clip(grip + squeeze * squeezes, hj.lower[hj.finger], hj.upper[hj.finger])
        if _deepest_every_few_frames(model, data, hjs, task, ref, hand_bodies, part_bodies) <= PRELOAD_PENETRATION:
            break
    return squeeze


def _deepest_every_few_frames(model, data, hjs, task, ref, links, part_bodies):
    """The deepest penetration (m) of the bodies `links` into part_bodies with ref's targets on every
    PRELOAD_CHECK_EVERY-th frame (the pre-load's check)."""
    deepest = 0.0
    for frame in range(0, len(ref["ctrl"]), PRELOAD_CHECK_EVERY):
        data.qpos[:] = scene_qpos(model, hjs, task, ref, frame)
        kinematics_and_contacts(model, data)
        deepest = max(deepest, deepest_penetration(model, data, links, part_bodies))
    return deepest


def _add_preload_per_finger(model, hjs, task, ref, side, grip, squeezes):
    """_add_preload finger by finger, for a retargeted grasp: each finger's squeezing joints get the
    largest squeeze of PRELOAD_CHOICES that keeps that finger's own links within PRELOAD_PENETRATION
    (one long finger on a blade, Inspire's thumb on cut_bread, would otherwise leave the whole hand
    without any); returns the mean squeeze (rad) the fingers that squeeze get past contact, within
    their joint range (a finger at its limit at contact gets none)."""
    hj = hjs[hands.SIDES.index(side)]
    data = mujoco.MjData(model)
    part_bodies = hands.subtree_bodies(model, held_part(task, side)[0])
    ref["ctrl"][:, hj.ctrl[hj.finger]] = np.clip(grip, hj.lower[hj.finger], hj.upper[hj.finger])
    chosen = []
    for finger in hj.fingers:
        joints = np.array([n.startswith(f"{side}_{finger}_") for n in hj.finger_names]) & squeezes
        if not joints.any():
            continue
        links = {model.body(n).id for n in hands.hand_link_names(model) if n.startswith(f"{side}_{finger}")}
        for squeeze in PRELOAD_CHOICES:
            ref["ctrl"][:, hj.ctrl[hj.finger][joints]] = np.clip(grip[:, joints] + squeeze, hj.lower[hj.finger][joints],
                                                                  hj.upper[hj.finger][joints])
            if _deepest_every_few_frames(model, data, hjs, task, ref, links, part_bodies) <= PRELOAD_PENETRATION:
                break
        contact = np.clip(grip[:, joints], hj.lower[hj.finger][joints], hj.upper[hj.finger][joints])
        chosen.append(float(np.mean(ref["ctrl"][:, hj.ctrl[hj.finger][joints]] - contact)))
    return float(np.mean(chosen)) if chosen else 0.0


def reference_kinematics(model, task, ref, label, check=True):
    """Step 5: forward kinematics of every frame (link and fingertip poses, fingertip-part and
    tool-object distances, the deepest hand link's penetration into tool or object) added to ref;
    with check, ReferenceBuildError naming label if a hand link is more than MAX_PENETRATION inside the
    tool or object at some frame."""
    hjs = [hands.hand_joints(model, s) for s in hands.SIDES]
    data = mujoco.MjData(model)
    links = hands.hand_link_names(model)
    node_ids = [model.body(n).id for n in links]
    tip_sites = [model.site(f"{s}_{f}_tip").id for s, hj in zip(hands.SIDES, hjs) for f in hj.fingers]
    hand_all = {model.body(n).id for n in links}
    parts = hands.subtree_bodies(model, task.tool_name), hands.subtree_bodies(model, task.object_name)
    tip_geoms = [[model.body(b).geomadr[0] for b in hj.tip_body] for hj in hjs]
    part_geoms = [[g for g in range(model.ngeom) if model.geom_bodyid[g] in bodies] for bodies in parts]
    link_pos, link_mat, tip_pos, tip_dist, part_dist, deepest = [], [], [], [], [], []
    for frame in range(len(ref["ctrl"])):
        data.qpos[:] = scene_qpos(model, hjs, task, ref, frame)
        kinematics_and_contacts(model, data)
        link_pos.append(data.xpos[node_ids].copy())
        link_mat.append(data.xmat[node_ids].reshape(-1, 3, 3).copy())
        tip_pos.append(data.site_xpos[tip_sites].copy())
        deepest.append(deepest_penetration(model, data, hand_all, parts[0] | parts[1]))
        dist = [[min(mujoco.mj_geomDistance(model, data, tg, pg, 0.1, None) for pg in part_geoms[k])
                 for tg in tip_geoms[k]] for k in range(2)]
        tip_dist.append(np.array(dist).reshape(-1))
        part_dist.append(min(mujoco.mj_geomDistance(model, data, tg, og, 0.1, None)
                             for tg in part_geoms[0] for og in part_geoms[1]))
    deepest = np.array(deepest)
    if check and deepest.max() > MAX_PENETRATION:
        worst = int(deepest.argmax())
        data.qpos[:] = scene_qpos(model, hjs, task, ref, worst)
        kinematics_and_contacts(model, data)
        pair = deepest_geom_pair(model, data, hand_all, parts[0] | parts[1])
        raise ReferenceBuildError(f"reference of {label}: {pair[0]} and {pair[1]} overlap by {1000 * deepest.max():.1f} mm "
                           f"at frame {worst} (limit {1000 * MAX_PENETRATION:.0f} mm)")
    ref.update(link_pos=np.array(link_pos), link_mat=np.array(link_mat), tip_pos=np.array(tip_pos),
               tip_dist=np.array(tip_dist), part_dist=np.array(part_dist), penetration=deepest,
               max_penetration=deepest.max())
    return ref


def synthesise_reference(task, hand=SOURCE_HAND, grasps=None):
    """The recipe, steps 1-5: the full reference of a task for a hand (grasps: {side: Grasp},
    by default the task's own)."""
    model = scene_spec(task, hand).compile()
    ref = synthesise_targets(model, task, task_grasps(task) if grasps is None else grasps)
    return reference_kinematics(model, task, ref, f"{task.name}/{hand}")


def demonstration_reference(task, hand, clean, errors=DEMONSTRATION_ERRORS):
    """The demonstration recipe (tasks/_demonstration.py) on the clean reference `clean` of this
    task and hand: its true grasp plus capture and retargeting errors, penetration reported."""
    model = scene_spec(task, hand).compile()
    ref = demonstration_targets(model, task, hand, clean, errors)
    return reference_kinematics(model, task, ref, f"{task.name}/{hand}", check=False)


# ---------------------------------------------------------------------------------------------
# Retargeting: the source hand's reference of a task mapped onto another hand

def _finger_gap(model, data, side, finger, part_geoms):
    """(m, link name, (3,) m): the nearest link of side's finger to the part's geoms in data, its
    distance, and the vector from the part's nearest point to the link's (world frame)."""
    fromto, best = np.zeros(6), (np.inf, "", np.zeros(3))
    for name in [n for n in hands.hand_link_names(model) if n.startswith(f"{side}_{finger}")]:
        first = model.body(name).geomadr[0]
        for g in range(first, first + model.body(name).geomnum[0]):
            for pg in part_geoms:
                gap = mujoco.mj_geomDistance(model, data, g, pg, 0.1, fromto)
                if gap < best[0]:
                    best = (gap, name, fromto[:3] - fromto[3:])
    return best


def _part_geoms(model, part):
    return [g for g in range(model.ngeom) if model.geom_bodyid[g] in hands.subtree_bodies(model, part)]


def fingers_off_part(model, data, side, part, source_tip_dist):
    """[(finger, source finger, gap m, nearest link, (3,) part-to-link vector)] of side's fingers whose
    source fingertip touches the part (source_tip_dist (F,) of this hand's matched fingers, m) but
    which have no link within CLOSED_REACH of it in data (at a closed grasp)."""
    part_geoms = _part_geoms(model, part)
    off = []
    pairs = matched_fingertips(hands.hand_joints(model, side), side)[0]
    for (finger, source_finger), dist in zip(pairs, source_tip_dist):
        gap, link, towards = _finger_gap(model, data, side, finger, part_geoms)
        if dist <= SOURCE_TOUCH and gap > CLOSED_REACH:
            off.append((finger, source_finger, gap, link, towards))
    return off


def check_grasp_closes(model, data, label, side, part, source_tip_dist):
    """ReferenceBuildError naming label (task/hand), side, finger and its nearest link if fingers_off_part
    finds a finger of the source's grasp off the part with data at the closed grasp."""
    for finger, source_finger, gap, link, _ in fingers_off_part(model, data, side, part, source_tip_dist)[:1]:
        raise ReferenceBuildError(f"grasp of {label}, {side}: closing never brings {side}_{finger} onto the {part} "
                                  f"(its nearest link {link} stays {1000 * gap:.1f} mm off; {SOURCE_HAND}'s "
                                  f"{source_finger} fingertip touches it)")


def _bring_onto_part(model, data, hj, side, finger, part, q):
    """q (G,) with `finger`'s joints at the sample of REACH_SAMPLES (seeded, over their ranges) nearest
    q at which a link of the finger touches the part (data: the grasp scene); q itself if none does.
    For a finger that the fingertip fit leaves off the part (a target out of its reach)."""
    joints = [k for k, name in enumerate(hj.finger_names) if name.startswith(f"{side}_{finger}_")]
    lower, upper = hj.lower[hj.finger][joints], hj.upper[hj.finger][joints]
    samples = np.random.default_rng(0).uniform(lower, upper, (REACH_SAMPLES, len(joints)))
    part_geoms, best, best_move = _part_geoms(model, part), q, np.inf
    for sample in samples:
        trial = q.copy()
        trial[joints] = sample
        hj.set_fingers(data.qpos, trial)
        mujoco.mj_kinematics(model, data)
        move = np.abs(sample - q[joints]).sum()
        if move < best_move and _finger_gap(model, data, side, finger, part_geoms)[0] <= 0.0:
            best, best_move = trial, move
    return best


def _close_from_fit(model, data, task, side, in_palm, fit, tool_joint, source_tip_dist):
    """The grasp closed from the fingertip fit fit (G,) with the part at in_palm (7,): the part moved
    out along the palm normal while the closed grasp sits inside it, then the fingers of the source's
    grasp that it leaves off the part brought onto it and held, and closed again. Returns the closing's
    start (G,), hold (G,) bool, the part's pose in the palm and fingers_off_part of the result (data
    at it)."""
    hj = hands.hand_joints(model, side)
    part = held_part(task, side)[0]
    hand_bodies, part_bodies = hands.subtree_bodies(model, f"{side}_palm"), hands.subtree_bodies(model, part)
    start, hold, in_palm = fit.copy(), np.zeros(len(fit), bool), np.array(in_palm, float)
    for retry in (False, True):
        for _ in range(RETARGET_CLEARANCE_TRIES):
            closed = close_grasp(model, task, side, in_palm, tool_joint if side == "rh" else (), start=start,
                                 from_fit=True, hold=hold)[0]
            grasp_scene_at_home(model, data, task, side, in_palm)
            hj.set_fingers(data.qpos, closed)
            kinematics_and_contacts(model, data)
            depth = deepest_penetration(model, data, hand_bodies, part_bodies)
            if depth <= PRELOAD_PENETRATION:
                break
            in_palm[2] -= depth - SURFACE_TOLERANCE
        off = fingers_off_part(model, data, side, part, source_tip_dist)
        if retry or not off:
            return start, hold, in_palm, off
        for finger in dict.fromkeys(o[0] for o in off):  # each finger once, in the hand's order
            start = _bring_onto_part(model, data, hj, side, finger, part, start)
            hold |= np.array([name.startswith(f"{side}_{finger}_") for name in hj.finger_names])
        grasp_scene_at_home(model, data, task, side, in_palm)


def _fit_grasp(model, data, task, side, source, source_palm, label):
    """side's Grasp for this hand from the source reference at frame 0: the fingertips fitted to
    the source's in the palm frame, and the part moved out along the palm normal (-z) until the
    grasp closed from that fit no longer sits inside it (a thicker palm, a thumb base under it);
    a finger of the source's grasp that this closing leaves off the part is brought onto it
    (`_bring_onto_part`) and the grasp closed again (`_close_from_fit`); if one still misses it, the
    part shifts in the palm towards it, up to RETARGET_SHIFT_TRIES times. ReferenceBuildError if it
    still misses then."""
    hj = hands.hand_joints(model, side)
    part, in_palm, _ = held_part(task, side)
    pairs, source_rows = matched_fingertips(hj, side)
    # Everything at the wrist's home pose (palm axes = world axes): the part at its pose in the
    # palm, the other part out of the way, the source's fingertips in the same palm frame.
    home, in_palm = np.array(HAND_HOME[side]), np.array(in_palm, float)
    targets = home + (source["tip_pos"][0, source_rows] - source["link_pos"][0, source_palm]) @ \
        source["link_mat"][0, source_palm]  # (M, 3)
    data.qpos[:] = model.qpos0
    grasp_scene_at_home(model, data, task, side, in_palm)
    data.qpos[tool_joint_adr(model, task)[0]] = source["tool_joint"][0]
    q = np.clip(np.zeros(len(hj.names)), hj.lower, hj.upper)
    q = fit_fingertips(model, data, hj, [model.site(f"{side}_{f}_tip").id for f, _ in pairs], targets, q)
    tool_joint = source["tool_joint"][0]
    if task.grasp_at:
        tool_joint = np.r_[task.grasp_at[0], tool_joint[1:]]
    source_tip_dist, fit = source["tip_dist"][0, source_rows], q[hj.finger]
    for _ in range(RETARGET_SHIFT_TRIES + 1):
        start, hold, in_palm, off = _close_from_fit(model, data, task, side, in_palm, fit, tool_joint, source_tip_dist)
        if not off:
            break
        # The part towards the finger furthest off (in the grasp scene the palm axes are the world axes).
        in_palm[:3] += max(off, key=lambda o: o[2])[4]
    check_grasp_closes(model, data, label, side, part, source_tip_dist)
    return Grasp(in_palm, start, hold)


def _move_fingers_out_of_parts(model, task, ref, limit):
    """Per frame, a hand with a link more than `limit` inside the tool or the object (a longer
    finger in the other part's path) has its fingers backed off (either way), in ref["ctrl"] (in
    place: pass {**ref, "ctrl": ref["contact_ctrl"]} to move the targets without the pre-load)."""
    data = mujoco.MjData(model)
    hjs = [hands.hand_joints(model, s) for s in hands.SIDES]
    parts = hands.subtree_bodies(model, task.tool_name) | hands.subtree_bodies(model, task.object_name)
    own_links = [hands.subtree_bodies(model, f"{s}_palm") for s in hands.SIDES]
    for k in range(len(ref["ctrl"])):
        data.qpos[:] = scene_qpos(model, hjs, task, ref, k)
        kinematics_and_contacts(model, data)
        for hj, own in zip(hjs, own_links):
            if deepest_penetration(model, data, own, parts) <= limit:
                continue
            # From this frame's grasp, and from the previous frame's (moved out) fingers: the better.
            starts = [ref["ctrl"][k, hj.ctrl[hj.finger]]] + ([ref["ctrl"][k - 1, hj.ctrl[hj.finger]]] if k else [])
            results = []
            for q in starts:
                q = back_off(model, data, hj, q, parts, either_way=True)
                results.append((deepest_penetration(model, data, own, parts), q))
            ref["ctrl"][k, hj.ctrl[hj.finger]] = min(results, key=lambda r: r[0])[1]
            data.qpos[:] = scene_qpos(model, hjs, task, ref, k)
            kinematics_and_contacts(model, data)


def _fingertip_error(model, ref, source):
    """(K, matched tips of both hands) distance (m) of ref's fingertips to the source's they track."""
    hjs = [hands.hand_joints(model, s) for s in hands.SIDES]
    first = np.cumsum([0] + [len(hj.fingers) for hj in hjs])
    errors = []
    for k, (hj, side) in enumerate(zip(hjs, hands.SIDES)):
        pairs, source_rows = matched_fingertips(hj, side)
        ours = first[k] + np.array([hj.fingers.index(f) for f, _ in pairs])
        errors.append(np.linalg.norm(ref["tip_pos"][:, ours] - source["tip_pos"][:, source_rows], axis=-1))
    return np.concatenate(errors, 1)


def retarget_reference(task, hand, source):
    """A task's reference for `hand` from the source hand's reference `source` (SOURCE_HAND's):
    1. the wrist keeps the source's palm pose, so the part keeps its pose in the palm (but for the
       task's `hand_grip_shift` of this hand: the part moved in that palm, the wrist with it);
    2. the fingertips are fitted to the source's at frame 0 (the grasps are rigid in the palm or
       follow the tool's joint, so one fit per hand serves every frame), and the part moves out
       along the palm normal where the grasp closed from that fit cannot leave it (`_fit_grasp`);
    3. the recipe with those grasps: closed in simulation from the fit, with the pre-load;
    4. at frames where a (longer) finger runs into a part, that hand's fingers are moved out of it,
       in the targets with the pre-load (`ctrl`) and, separately, without it (`contact_ctrl`, the
       true grasp the demonstration recipe starts from).
    The fingertip error against the source's, over all frames, is printed and kept in the reference."""
    source_links = hands.hand_link_names(scene_spec(task, SOURCE_HAND).compile())
    shift = task.hand_grip_shift.get(hand, {})   # the parts elsewhere in this hand's palms; their motion stays
    moved = lambda pose, side: tuple(np.r_[np.add(pose[:3], shift.get(side, (0.0, 0.0, 0.0))), pose[3:]])
    task = replace(task, tool_in_palm=moved(task.tool_in_palm, "rh"), object_in_palm=moved(task.object_in_palm, "lh"))
    model = scene_spec(task, hand).compile()
    data = mujoco.MjData(model)
    grasps = {side: _fit_grasp(model, data, task, side, source, source_links.index(f"{side}_palm"), f"{task.name}/{hand}")
              for side in hands.SIDES}
    ref = synthesise_targets(model, task, grasps)
    _move_fingers_out_of_parts(model, task, ref, PRELOAD_PENETRATION)
    # The same pass on the targets without the pre-load: the demonstration recipe's true grasp.
    _move_fingers_out_of_parts(model, task, {**ref, "ctrl": ref["contact_ctrl"]}, PRELOAD_PENETRATION)
    ref = reference_kinematics(model, task, ref, f"{task.name}/{hand}")
    ref["retarget_tip_error"] = _fingertip_error(model, ref, source)  # (K, matched tips of both hands) m
    print(f"retargeted {task.name} from {SOURCE_HAND} to {hand}: fingertips {1000 * ref['retarget_tip_error'].mean():.1f} mm "
          f"from ArtiMANO's on average, {1000 * ref['retarget_tip_error'].max():.1f} mm at worst")
    return ref


# ---------------------------------------------------------------------------------------------
# The cache

def _cache_path(task, hand, recipe):
    """.cache/<task>_<hand>_<recipe>_<hash>.npz (<task>: a variant's name, e.g. cut_bread@tool_scale=0.8,
    without its error_seed for the clean recipe, which does not depend on it); the hash covers every
    input of the reference: the code of tasks/ and hands/ (the task, the recipes, the hand builders),
    the hand files of this hand and the source hand, the MuJoCo version (contacts and kinematics),
    REFERENCE_VERSION and the recipe's name."""
    key = hashlib.sha1()
    code = [os.path.join(ROOT, folder, f) for folder in ("tasks", "hands")
            for f in sorted(os.listdir(os.path.join(ROOT, folder))) if f.endswith(".py")]  # tasks import each other
    hand_files = [hands.hand_file(h, s) for h in sorted({hand, SOURCE_HAND}) for s in hands.SIDES]
    for path in code + hand_files:
        with open(path, "rb") as f:
            key.update(f.read())
    key.update(f"{REFERENCE_VERSION} mujoco {mujoco.__version__} {recipe}".encode())
    name = geometry_name(task.name) if recipe == "clean" else task.name
    return os.path.join(CACHE_DIR, f"{_file_safe(name)}_{hand}_{recipe}_{key.hexdigest()[:12]}.npz")


def _file_safe(name):
    """A task's name for a file name: a variant's '@', '=', ',' and '.' stay, anything else but letters,
    digits, '_', '+' and '-' (a '/', a space) becomes '_'."""
    return re.sub(r"[^A-Za-z0-9_.,=@+-]", "_", name)


def load_reference(task, hand, recipe="demonstration"):
    """The cached reference of a task for a hand by a recipe of RECIPES, made on first use: clean
    (synthesised, or retargeted from SOURCE_HAND's clean one) or demonstration (the clean one's
    true grasp plus capture errors)."""
    if recipe not in RECIPES:
        raise ValueError(f"unknown reference recipe '{recipe}'; valid recipes: {', '.join(RECIPES)}")
    path = _cache_path(task, hand, recipe)
    if os.path.exists(path):
        with np.load(path) as f:
            return {k: (str(f[k]) if f[k].dtype.kind == "U" else f[k]) for k in f.files}
    if recipe == "demonstration":
        ref = demonstration_reference(task, hand, load_reference(task, hand, "clean"))
    elif hand == SOURCE_HAND:
        ref = synthesise_reference(task, hand)
    else:
        try:
            source = load_reference(task, SOURCE_HAND, "clean")
        except ReferenceBuildError as exc:   # say whose reference failed: the label names SOURCE_HAND
            raise ReferenceBuildError(f"reference of {task.name}/{hand}: retargeted from {SOURCE_HAND}'s, "
                                      f"which fails: {exc}") from exc
        ref = retarget_reference(task, hand, source)
    os.makedirs(CACHE_DIR, exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp.npz"
    np.savez(tmp, **ref)
    os.replace(tmp, path)
    return ref
