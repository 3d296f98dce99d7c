"""Batched MuJoCo environment for bimanual hand-tool-object reference tracking.

    from env import Env
    env = Env(task="spread_bread", hand="artimano", num_envs=64)   # or task="my_reference.npz"
    obs = env.reset()                                   # dict of batch-first torch tensors
    obs, reward, terminated, truncated, info = env.step(torch.zeros(64, env.num_actions))

Data flow, top to bottom:
0. The reference from tasks/ (`tasks.load_reference`: demonstration or clean recipe, cached; or
   `tasks.reference_from_file`): per 60 Hz frame, PD targets and hand link, tip, tool, object poses.
1. The scene (`tasks.scene_spec`: table, both hands from hands/, tool and object) gets two contact
   sensors, found and net force, per monitored pair: each hand link with each part, tool with object.
2. The physical graph, derived from the hands' MJCF body tree: bodies are nodes, parent-child
   pairs are bone edges, depth below the palm is the anatomical level; tool and object nodes are
   linked to both palms and to each other. `derive_graph` returns the whole contract the policy
   reads (`env.graph`: plain arrays, token types and their feature sizes).
3. Stepping: all envs in MuJoCo's native threads (`mujoco.batch.Batch`), SUBSTEPS physics steps
   per 60 Hz control step. Actions are residuals on the reference PD targets: zeros replay it.
4. Observations per token type from the state (named feature layouts), node positions, contact
   matrix and a flat vector for the MLP; the reward as named terms scaled by RewardConfig
   (`Env.reward_terms`); failure causes in `info`; failure and end-of-reference resets (frame-0
   starts perturbed by `tasks.perturbed_start`), divergence handling, metrics E_t, E_r, E_j, E_ft, SR.
The zero-action replay report for task authors: `python -m tools.replay TASK [--hand H] [--save F]`.
No Python loop runs over envs or links in `reset`/`step`.

Shape letters (one meaning across the project): B envs, K reference frames, N graph nodes (L hand
links, then tool and object), T tokens, F features, A actions, P monitored contact pairs, D a
hand's fingers (2D fingertips), J a hand's actuated joints, R an articulated tool's joints.
"""
import os
import sys
from dataclasses import dataclass, field

# mujoco picks its OpenGL backend on import: without a display, render offscreen with EGL (or osmesa)
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import mujoco.batch
import numpy as np
import torch

import hands
import tasks
from hands import FINGERS, LINK_NAME, SIDES
from hands.rotation import norm3, quat_to_mat, rot6, rot_angle, rotvec

HANDS = hands.HANDS
SUBSTEPS = tasks.SUBSTEPS  # physics steps of tasks.PHYSICS_DT per 60 Hz control step
ACTION_SCALE_WRIST_POS = 0.02  # m per unit action
ACTION_SCALE_WRIST_ROT = 0.10  # rad per unit action
ACTION_SCALE_FINGER = 0.15  # rad per unit action

# Failure thresholds at the ManipTrans scale s = 0.7 (m, rad); checked after FAIL_GRACE steps
FAIL_GRACE = 8
FAIL_PART_POS = 0.02
FAIL_PART_ROT = np.deg2rad(30.0)
FAIL_TIP = {"thumb": 0.04, "index": 0.045, "middle": 0.05, "ring": 0.06, "pinky": 0.06}
FAIL_PROXIMAL = 0.07  # level-1 links
FAIL_OTHER = 0.08  # palm and level-2 links
FAIL_NO_CONTACT_STEPS = 3  # a hand whose reference touches its part feels no force on it this long
FAIL_REF_TOUCH = -0.0005  # m: reference tip at least this deep in its part counts as touching
EPISODE_METRICS = ("E_t", "E_r", "E_j", "E_ft")  # an episode's mean errors (cm, deg): parts, part rotations, links, tips
EPISODE_SUMS = EPISODE_METRICS + ("frames",)  # the columns of Env._sums: their running sums and the frame count
TOOL_JOINT_SLOTS = 1  # joint features per part token: tools with up to this many joints share a policy
TOKEN_LAYOUTS = ("release", "current", "shape")  # the first is the default: see link_layout and part_layout
MAX_QVEL = 1e3  # a state with |qvel| beyond this (or non-finite) has diverged
UNSTABLE_WARNINGS = [int(mujoco.mjtWarning.mjWARN_BADQPOS), int(mujoco.mjtWarning.mjWARN_BADQVEL),
                     int(mujoco.mjtWarning.mjWARN_BADQACC)]


@dataclass
class RewardConfig:
    """Scales of the reward terms (ManipTrans; distances in m, angles in rad). A term
    weight * exp(-sharpness * error) is given as (weight, sharpness); the contact term
    exp(-1 / force) has weight 1, with each fingertip's force weighted by how near its reference
    tip is to the part: clamp((contact_ref_near - distance) / contact_ref_ramp, 0, 1)."""
    wrist_pos: tuple = (0.1, 40)
    wrist_rot: tuple = (0.6, 1)
    wrist_vel: tuple = (0.1, 5)
    fingertips: dict = field(default_factory=lambda: {
        "thumb": (0.9, 100), "index": (0.8, 90), "middle": (0.75, 80), "ring": (0.6, 60), "pinky": (0.6, 60)})
    proximal: tuple = (0.5, 50)  # level-1 links, mean error per hand
    other_links: tuple = (0.3, 40)  # palm and level-2 links, mean error per hand
    part_pos: tuple = (5.0, 80)
    part_rot: tuple = (1.0, 3)
    part_vel: tuple = (0.1, 5)
    tool_joint: tuple = (1.0, 5)  # articulated tools only (not in ManipTrans): mean joint angle error
    contact_ref_near: float = 0.03
    contact_ref_ramp: float = 0.01


def _decay(scale, error):
    """A reward term weight * exp(-sharpness * error), scale = (weight, sharpness)."""
    return scale[0] * np.exp(-scale[1] * error)


def _layout(*fields):
    """Named feature layout: [(name, size)] -> ({name: slice}, total size)."""
    ends = np.cumsum([0] + [size for _, size in fields]).tolist()
    return {name: slice(a, b) for (name, _), a, b in zip(fields, ends, ends[1:])}, ends[-1]


def link_layout(tokens=TOKEN_LAYOUTS[0]):
    """Per-link token features, in the link's own wrist frame. `release` (the default, as the authors'
    code) and `shape`: no contact (it reaches attention through the edge bias); `current`: + contact."""
    contact = (("contact", 1), ("contact_force", 1)) if tokens == "current" else ()
    return _layout(("pos_in_wrist", 3), ("rot_in_wrist", 6), ("lin_vel", 3), ("ref_pos_delta", 3), *contact)


def state_layout(num_joints, num_fingers, tokens=TOKEN_LAYOUTS[0]):
    """Per-hand state token: wrist pose, velocity (world), joints, reference deltas; with `release` and
    `shape` tokens also each fingertip's contact force (N) in the wrist frame and its norm."""
    tips = (("tip_force", 4 * num_fingers),) if tokens != "current" else ()
    return _layout(("wrist_pos", 3), ("wrist_rot", 6), ("wrist_lin_vel", 3), ("wrist_ang_vel", 3),
                   ("joint_pos", num_joints), ("joint_cos", num_joints), ("joint_sin", num_joints),
                   ("joint_vel", num_joints), ("ref_wrist_pos_delta", 3), ("ref_wrist_rot_delta", 3),
                   ("ref_joint_delta", num_joints), *tips)


def part_layout(tokens=TOKEN_LAYOUTS[0]):
    """Tool, object: wrist-frame poses, velocity, reference deltas, tool joints; `shape` adds mass and BPS."""
    shape = (("shape", tasks.SHAPE_DIM),) if tokens == "shape" else ()
    return _layout(("pos_in_right_wrist", 3), ("rot_in_right_wrist", 6), ("pos_in_left_wrist", 3),
                   ("rot_in_left_wrist", 6), ("lin_vel", 3), ("ang_vel", 3), ("ref_pos_delta", 3),
                   ("ref_rot_delta", 3), ("joint_pos", TOOL_JOINT_SLOTS), ("ref_joint_delta", TOOL_JOINT_SLOTS), *shape)


# ---------------------------------------------------------------------------------------------
# 1. Contact sensors on the task's scene

CONTACT_DATA_FOUND = 1  # data="found": the number of contacts of the pair
CONTACT_DATA_FOUND_FORCE = 3  # data="found force": count + 3 force values
CONTACT_REDUCE_MINDIST = 1  # reduce="mindist": computed at the position stage, so always current
CONTACT_REDUCE_NETFORCE = 3  # reduce="netforce": the net force over all contacts of the pair
CONTACT_FORCE_DIM = 4


def monitored_pairs(spec_or_model, task):
    """(P,) pairs of body names: every hand link with the tool and with the object, then tool-object."""
    links = hands.hand_link_names(spec_or_model)
    return [(l, p) for p in (task.tool_name, task.object_name) for l in links] + [(task.tool_name, task.object_name)]


def build_model(task, hand):
    """The compiled scene with two contact sensors per monitored pair: contact found (position
    stage) and net force (acceleration stage), named found_A_B and force_A_B."""
    spec = tasks.scene_spec(task, hand)
    parts = (task.tool_name, task.object_name)
    for a, b in monitored_pairs(spec, task):
        # A hand link is one body; a part is its whole subtree (an articulated tool's bodies).
        kind_a = mujoco.mjtObj.mjOBJ_XBODY if a in parts else mujoco.mjtObj.mjOBJ_BODY
        for name, data, reduce in (("found", CONTACT_DATA_FOUND, CONTACT_REDUCE_MINDIST),
                                   ("force", CONTACT_DATA_FOUND_FORCE, CONTACT_REDUCE_NETFORCE)):
            spec.add_sensor(name=f"{name}_{a}_{b}", type=mujoco.mjtSensor.mjSENS_CONTACT,
                            objtype=kind_a, objname=a, reftype=mujoco.mjtObj.mjOBJ_XBODY, refname=b,
                            intprm=[data, reduce, 1])
    return spec.compile()


# ---------------------------------------------------------------------------------------------
# 2. The physical graph, from the MJCF body tree

def _hand_nodes(model, links, body_ids):
    """Bone edges between hand links, and each link's anatomical level, finger and side."""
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
    return edges, level, finger, side


def derive_graph(model, task, tokens=TOKEN_LAYOUTS[0]):
    """Plain arrays, the whole contract physgraph.py reads: nodes (names, bone edges, finger, level, side),
    tokens (type, node, type names), each type's feature size and fixed-scale features (token_dim,
    token_fixed, of the `tokens` layout); body_ids maps nodes to MuJoCo bodies."""
    links = hands.hand_link_names(model)
    names = links + [task.tool_name, task.object_name]
    body_ids = np.array([model.body(n).id for n in names])
    edges, level, finger, side = _hand_nodes(model, links, body_ids)
    tool, obj = len(links), len(links) + 1
    palms = [names.index(f"{s}_palm") for s in SIDES]
    edges += [(p, tool) for p in palms] + [(p, obj) for p in palms] + [(tool, obj)]
    # Tokens: per hand a state token (mapped to its palm node) then one token per link.
    token_type_names = ["rh_state", "rh_link", "lh_state", "lh_link", "tool", "object"]
    token_type, token_node = [], []
    for k, s in enumerate(SIDES):
        token_type += [2 * k] + [2 * k + 1] * sum(n.startswith(s) for n in links)
        token_node += [palms[k]] + [i for i, n in enumerate(links) if n.startswith(s)]
    token_type, token_node = token_type + [4, 5], token_node + [tool, obj]
    right = hands.hand_joints(model, SIDES[0])
    link_dim, state_dim = link_layout(tokens)[1], state_layout(len(right.names), len(right.fingers), tokens)[1]
    type_dim = {"rh_state": state_dim, "rh_link": link_dim, "lh_state": state_dim, "lh_link": link_dim,
                "tool": part_layout(tokens)[1], "object": part_layout(tokens)[1]}
    shape = part_layout(tokens)[0].get("shape", slice(0, 0))   # features at fixed scales: no running normaliser
    fixed = {n: list(range(shape.start, shape.stop)) if n in ("tool", "object") else [] for n in token_type_names}
    return {
        "node_names": names, "bone_edges": np.array(edges, dtype=np.int64),
        "node_finger": np.array(finger + [-1, -1]), "node_level": np.array(level + [-1, -1]),
        "node_side": np.array(side + [-1, -1]), "token_type": np.array(token_type),
        "token_node": np.array(token_node), "token_type_names": token_type_names,
        "token_dim": [type_dim[n] for n in token_type_names], "body_ids": body_ids,
        "token_fixed": [fixed[n] for n in token_type_names],
    }


# ---------------------------------------------------------------------------------------------
# 3. The batched environment: stepping, then observations, reward, failure, metrics (4.)

class Env:
    """num_envs copies of one task scene, stepped together; see the module docstring."""

    def __init__(self, task="spread_bread", hand="artimano", num_envs=64, seed=0, device="cpu",
                 random_start=True, nthread=None, reward_config=None, reference="demonstration",
                 start_perturbation=False, frame0_share=0.0, tokens=TOKEN_LAYOUTS[0]):
        """task: a tasks/ name, a tasks.Task, or a reference .npz file (a demonstration, taken as it is)
        hand: the hands/ name of both hands (HANDS)
        num_envs: how many copies of the scene step together (B)
        seed: seeds the random start frames, the frame-0 share's draws and the start perturbations
        device: torch device of the returned tensors
        random_start: episodes start at random reference frames (else at frame 0)
        nthread: MuJoCo's native stepping threads (default: min(2, CPU count))
        reward_config: the scales of the reward terms (default RewardConfig())
        reference: which reference of a named task (tasks.RECIPES): the demonstration, or the clean one
        start_perturbation: episodes starting at frame 0 start perturbed (tasks.perturbed_start)
        frame0_share: this share of random-start resets starts at frame 0 instead
        tokens: where contact enters the tokens (TOKEN_LAYOUTS, see link_layout)"""
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        if not 0.0 <= frame0_share <= 1.0:
            raise ValueError(f"frame0_share must be from 0 to 1, got {frame0_share}")
        if tokens not in TOKEN_LAYOUTS:
            raise ValueError(f"unknown token layout '{tokens}'; valid layouts: {', '.join(TOKEN_LAYOUTS)}")
        if reference not in tasks.RECIPES:
            raise ValueError(f"unknown reference '{reference}'; valid references: {', '.join(tasks.RECIPES)}")
        if isinstance(task, str) and task.endswith(".npz"):  # a file is a demonstration, taken as it is
            (self.task, self.ref), self.reference = tasks.reference_from_file(task, hand), "file"
        else:
            self.task = tasks.get(task) if isinstance(task, str) else task
            self.ref, self.reference = tasks.load_reference(self.task, hand, reference), reference
        self.hand, self.num_envs, self.device, self.tokens = hand, num_envs, torch.device(device), tokens
        self.random_start, self.start_perturbation, self.frame0_share = random_start, start_perturbation, frame0_share
        self.reward_config = reward_config or RewardConfig()
        self.rng = np.random.default_rng(seed)
        self.start_rng = np.random.default_rng((seed, 1))  # its own stream: random starts stay as without it
        self.frame0_rng = np.random.default_rng((seed, 2))  # the same for the frame-0 share
        self.model = build_model(self.task, hand)
        self.graph = derive_graph(self.model, self.task, tokens)
        self.token_dim = max(self.graph["token_dim"])
        self.flat_dim = sum(self.graph["token_dim"][t] for t in self.graph["token_type"])
        self.num_frames, self.num_actions = len(self.ref["ctrl"]), self.model.nu
        self.batch = mujoco.batch.Batch(self.model, num_envs, nthread=nthread or min(2, os.cpu_count()),
                                        persistent=True)
        self._qpos, self._qvel, self._ctrl, self._xpos, self._xmat, self._sensordata, self._site_xpos = (
            self.batch.bind(name) for name in ("qpos", "qvel", "ctrl", "xpos", "xmat", "sensordata", "site_xpos"))
        self._index_nodes_and_joints()
        self._index_sensors()
        self._index_reference()
        self._index_observations()
        if start_perturbation:  # parts on the table move with their hands only along it
            self._near_table = tasks.parts_near_table(self.model, self.task,
                                                      tasks.scene_qpos(self.model, self.hjs, self.task, self.ref, 0))
        self._init_running_state()

    def _init_running_state(self):
        """Per-env running state, kept by _read_sensors, step and _reset_ids."""
        B = self.num_envs
        self.frame = np.zeros(B, dtype=np.int64)  # reference frame each env is at
        self.steps = np.zeros(B, dtype=np.int64)  # control steps since its reset
        self.diverged_total = 0
        self._prev_pos = np.zeros((B, len(self.node_body), 3))  # node positions at the previous observation
        self._prev_pos_valid = np.zeros(B, bool)  # False right after a reset: velocity 0
        self._vel = np.zeros_like(self._prev_pos)  # finite-difference node velocities (m/s)
        self._force = np.zeros((B, len(self.pair_a)))  # contact force per sensor pair (N)
        self._no_contact = np.zeros((B, 2), np.int64)  # steps each hand has felt no force
        self._sums = np.zeros((B, len(EPISODE_SUMS)))  # columns EPISODE_SUMS: running metric sums, frame count

    # -- indices, computed once --------------------------------------------------------------
    def _index_nodes_and_joints(self):
        m, g, task = self.model, self.graph, self.task
        self.hjs = [hands.hand_joints(m, s) for s in SIDES]
        names = g["node_names"]
        self.node_body = g["body_ids"]  # (N,)
        self.num_links = len(names) - 2
        self.link_side = g["node_side"][: self.num_links]  # (L,)
        self.palm_node = np.array([names.index(f"{s}_palm") for s in SIDES])
        self.part_qpos = np.array([tasks.part_qpos_adr(m, n) for n in (task.tool_name, task.object_name)])
        self.part_dof = np.array([m.body(n).dofadr[0] for n in (task.tool_name, task.object_name)])
        self.tool_joint_qpos = tasks.tool_joint_adr(m, task)[0]  # (R,)
        if len(task.tool_joints) > TOOL_JOINT_SLOTS:
            raise ValueError(f"{task.name}: {len(task.tool_joints)} tool joints, at most {TOOL_JOINT_SLOTS} supported")
        self.fingers = self.hjs[0].fingers  # this hand's fingers (both sides have the same)
        self.tip_site = np.array([m.site(f"{s}_{f}_tip").id for s in SIDES for f in self.fingers])  # (2D,)
        self.tip_node = np.array([names.index(b) for hj in self.hjs for b in hj.tip_body])  # (2D,)
        level = g["node_level"][: self.num_links]
        self.proximal = level == 1
        is_tip = np.isin(np.arange(self.num_links), self.tip_node)
        self.other = (level == 0) | ((level == 2) & ~is_tip)  # palm and middle links (not a two-link finger's tip)
        self.action_scale = np.zeros(m.nu)
        for hj in self.hjs:
            self.action_scale[hj.ctrl[hj.wrist[:3]]] = ACTION_SCALE_WRIST_POS
            self.action_scale[hj.ctrl[hj.wrist[3:]]] = ACTION_SCALE_WRIST_ROT
            self.action_scale[hj.ctrl[hj.finger]] = ACTION_SCALE_FINGER
        self.link_slices, self.part_slices = link_layout(self.tokens)[0], part_layout(self.tokens)[0]
        self.state_slices = state_layout(len(self.hjs[0].names), len(self.fingers), self.tokens)[0]
        self.fail_tip = np.array([FAIL_TIP[f] for _ in SIDES for f in self.fingers])  # (2D,)
        self.reward_tip = np.array([self.reward_config.fingertips[f] for _ in SIDES for f in self.fingers])  # (2D, 2)

    def _index_sensors(self):
        """Contact sensors: sensor p watches nodes (pair_a[p], pair_b[p])."""
        m, names, L = self.model, self.graph["node_names"], self.num_links
        pairs = monitored_pairs(m, self.task)
        self.pair_a = np.array([names.index(a) for a, _ in pairs])
        self.pair_b = np.array([names.index(b) for _, b in pairs])
        self.found_adr = np.array([m.sensor_adr[m.sensor(f"found_{a}_{b}").id] for a, b in pairs])
        self.force_adr = np.array([m.sensor_adr[m.sensor(f"force_{a}_{b}").id] for a, b in pairs])
        # Sensor -> link incidence (P, L): contact flag and force per hand link.
        self.sensor_link = np.zeros((len(pairs), L))
        hand_pairs = self.pair_a < L
        self.sensor_link[np.nonzero(hand_pairs)[0], self.pair_a[hand_pairs]] = 1.0
        # Each fingertip's sensor with its own hand's part (right: tool, left: object).
        nf = len(self.fingers)
        part_node = np.where(np.arange(2 * nf) < nf, L, L + 1)
        self.tip_sensor = np.array([np.nonzero((self.pair_a == n) & (self.pair_b == p))[0][0]
                                    for n, p in zip(self.tip_node, part_node)])
        # Sensor -> fingertip incidence (P, 2D): a tip's contact force sums its pairs with tool and object.
        self.sensor_tip = (self.pair_a[:, None] == self.tip_node[None]).astype(float)
        link_side_of_pair = np.where(self.pair_a < L, self.link_side[np.minimum(self.pair_a, L - 1)], -1)
        self.own_part_sensor = np.stack([(link_side_of_pair == k) & (self.pair_b == L + k)
                                         for k in range(2)]).astype(float)  # (2, P): hand k with its own part

    def _index_observations(self):
        """What observations gather: token slots of the state, link and part blocks, the flat vector's
        columns in the padded tokens, per-hand joints, and which node each wrist-frame pose is of."""
        g, L = self.graph, self.num_links
        token_type, type_names = g["token_type"], g["token_type_names"]
        of_type = lambda *names: np.nonzero(np.isin(token_type, [type_names.index(n) for n in names]))[0]
        self.state_token, self.part_token = of_type("rh_state", "lh_state"), of_type("tool", "object")
        self.link_token = np.empty(L, np.int64)  # (L,) token of each hand link
        self.link_token[g["token_node"][of_type("rh_link", "lh_link")]] = of_type("rh_link", "lh_link")
        dims = np.array(g["token_dim"])[token_type]
        self.flat_index = np.concatenate([t * self.token_dim + np.arange(d) for t, d in enumerate(dims)])
        fixed = np.array([[f in g["token_fixed"][k] for f in range(self.token_dim)] for k in token_type])  # (T, F)
        self.flat_fixed = fixed.reshape(-1)[self.flat_index]             # (flat_dim,) at fixed scales
        if self.tokens == "shape":   # (2, SHAPE_DIM) tool, object: once per scene
            self.part_shape = np.stack([tasks.shape_features(self.model, n) for n in (self.task.tool_name,
                                                                                       self.task.object_name)])
        # (L + 4,) node of each wrist-frame pose, and its wrist (0 right, 1 left): see _relative_poses
        self.framed_node, self.framing_palm = np.r_[np.arange(L), L, L + 1, L, L + 1], np.r_[self.link_side, 0, 0, 1, 1]
        self.hand_qpos, self.hand_dof, self.hand_ctrl = (np.stack([getattr(hj, a) for hj in self.hjs])
                                                         for a in ("qpos", "dof", "ctrl"))  # (2, J) each
        self.hand_wrist_dof = np.stack([hj.dof[hj.wrist] for hj in self.hjs])  # (2, 6) linear then angular
        self.force_index = self.force_adr[:, None] + np.arange(1, CONTACT_FORCE_DIM)  # (P, 3) net force

    def _index_reference(self):
        """Reference quantities per frame that observations and reward read."""
        ref, rc = self.ref, self.reward_config
        ref_palm = ref["link_pos"][:, self.palm_node]  # (K, 2, 3)
        self.ref_wrist_vel = np.gradient(ref_palm, 1 / tasks.FPS, axis=0)
        self.ref_part_pose = np.stack([ref["tool_pose"], ref["object_pose"]], 1)  # (K, 2, 7)
        self.ref_part_mat = quat_to_mat(self.ref_part_pose[..., 3:])  # (K, 2, 3, 3)
        self.ref_part_vel = np.gradient(self.ref_part_pose[..., :3], 1 / tasks.FPS, axis=0)
        self.ref_tip_weight = np.clip((rc.contact_ref_near - ref["tip_dist"]) / rc.contact_ref_ramp, 0, 1)  # (K, 2D)
        self.ref_touch = (ref["tip_dist"] < FAIL_REF_TOUCH).reshape(-1, 2, len(self.fingers)).any(2)  # (K, 2) per hand

    # -- public API ------------------------------------------------------------------------------
    def reset(self):
        """Reset every env; returns the observation dict."""
        self._reset_ids(np.arange(self.num_envs))
        return self._tensors(self._observation(self._read_sensors()))

    def data(self, i):
        """A fresh MjData holding env i's current state, after mj_forward."""
        data = self.batch.get_data(int(i), mujoco.MjData(self.model))
        mujoco.mj_forward(self.model, data)
        return data

    def step(self, actions):
        """actions (B, A) in [-1, 1] (clipped), residuals on the next reference frame's PD targets.
        Returns obs, reward (B,), terminated (B,) failure or divergence, truncated (B,) end of the
        reference, info: reward_terms {name: (B,)}, failure_causes {name: (B,) bool, before the grace
        steps}, diverged (count), and when envs finished: episode (their metrics and env_ids) and
        final_obs (every env's observation before they were reset)."""
        actions = self._check_actions(actions)
        nxt = np.minimum(self.frame + 1, self.num_frames - 1)
        self._ctrl[:] = self.ref["ctrl"][nxt] + actions * self.action_scale
        # Position and velocity stages at the new state come free in a persistent batch: node
        # poses and contacts are current. Contact forces are those the solver applied in the last
        # substep; recomputing them at the new state (mjSTAGE_ACC) would cost a constraint solve
        # (15-20% of a step) for controls that are never applied.
        self.batch.step(nstep=SUBSTEPS, stage=mujoco.mjtStage.mjSTAGE_VEL)
        self.frame, self.steps = nxt, self.steps + 1
        diverged = self._diverged()
        s = self._read_sensors()
        e = self.tracking_errors((s["pos"], s["mat"]))
        terms = self.reward_terms(e)
        reward = np.where(diverged, 0.0, np.nan_to_num(sum(terms.values()), nan=0.0))
        held = (self._force @ self.own_part_sensor.T) > 0  # (B, 2) each hand feels force on its own part
        self._no_contact = np.where(self.ref_touch[self.frame] & ~held, self._no_contact + 1, 0)
        causes = self.failure_causes(e)
        failed = (np.any(list(causes.values()), 0) & (self.steps >= FAIL_GRACE)) | diverged
        truncated = (self.frame >= self.num_frames - 1) & ~failed
        done = failed | truncated
        frame_sums = {"E_t": e["part"].mean(1) * 100, "E_r": np.rad2deg(e["part_rot"]).mean(1),
                      "E_j": e["link"].mean(1) * 100, "E_ft": e["tip"].mean(1) * 100, "frames": np.ones(self.num_envs)}
        self._sums += np.stack([frame_sums[c] for c in EPISODE_SUMS], 1)  # (B, len(EPISODE_SUMS)), in its order
        term_values = self._tensor(np.stack(list(terms.values())))  # one conversion for all terms
        info = {"reward_terms": dict(zip(terms, term_values)), "failure_causes": causes,
                "diverged": int(diverged.sum())}
        if not done.any():
            obs = self._observation(s)
        else:
            ids, B = np.nonzero(done)[0], self.num_envs
            info["episode"] = self._finish(ids, truncated[ids])
            self.diverged_total += int(diverged.sum())
            s = {k: v.copy() if k in ("qpos", "qvel") else v for k, v in s.items()}  # views the reset rewrites
            self._reset_ids(ids)
            # one observation of all B envs as stepped and of the n reset ones as restarted: (B + n, ...)
            restarted = self._read_sensors(ids)
            both = self._observation({k: np.concatenate([v, restarted[k]]) for k, v in s.items()})
            info["final_obs"] = self._tensors({k: v[:B] for k, v in both.items()})  # true last obs, for bootstrapping
            rows = np.arange(B)
            rows[ids] = B + np.arange(len(ids))
            obs = {k: v[rows] for k, v in both.items()}  # the reset rows' new start in place of their last obs
        return self._tensors(obs), self._tensor(reward), self._tensor(failed), self._tensor(truncated), info

    def _diverged(self):
        """(B,) envs whose state is non-finite or too fast, or that MuJoCo reset itself (it counts a warning)."""
        unstable = self.batch.warning[:, UNSTABLE_WARNINGS, 1].sum(1)
        diverged = (unstable > self._unstable_count) | ~np.isfinite(self._qpos).all(1) | \
            ~(np.abs(self._qvel) < MAX_QVEL).all(1)
        self._unstable_count = unstable
        return diverged

    # -- resets ----------------------------------------------------------------------------------
    def _reset_ids(self, ids):
        n = len(ids)
        last = max(1, int(0.98 * (self.num_frames - 1)))
        start = self.rng.integers(0, last, n) if self.random_start else np.zeros(n, dtype=np.int64)
        start[self.frame0_rng.random(n) < self.frame0_share] = 0  # without random starts all are 0 already
        self.batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
        qpos = np.tile(self.model.qpos0, (n, 1))
        for hj in self.hjs:
            qpos[:, hj.qpos] = self.ref["ctrl"][start][:, hj.ctrl]
            hj.couple(qpos)
        for k in range(2):  # tool and object
            qpos[:, self.part_qpos[k]: self.part_qpos[k] + 7] = self.ref_part_pose[start, k]
        qpos[:, self.tool_joint_qpos] = self.ref["tool_joint"][start]
        if self.start_perturbation:
            rows = np.nonzero(start == 0)[0]
            qpos[rows] = tasks.perturbed_start(qpos[rows], self.hjs, self.part_qpos, self.start_rng,
                                                 self._near_table)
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
    def _node_frames(self, rows=slice(None)):
        """(B, N, 3) world positions and (B, N, 3, 3) rotations of the graph nodes."""
        pos = self._xpos[rows][:, self.node_body]
        return pos, self._xmat[rows][:, self.node_body].reshape(len(pos), -1, 3, 3)

    def _read_sensors(self, rows=slice(None)):
        """The state of the envs `rows` as observations need it. Records their node positions for
        the next finite-difference velocity and their contact forces for reward and failure."""
        pos, mat = self._node_frames(rows)  # (B, N, 3), (B, N, 3, 3)
        prev = np.where(self._prev_pos_valid[rows, None, None], self._prev_pos[rows], pos)
        vel = (pos - prev) * tasks.FPS  # (B, N, 3) finite-difference velocity over the control step
        self._prev_pos[rows], self._prev_pos_valid[rows], self._vel[rows] = pos, True, vel
        sensordata = self._sensordata[rows]
        found = sensordata[:, self.found_adr] > 0  # (B, P) contacts of the current state
        force_vec = sensordata[:, self.force_index]  # (B, P, 3) net force (world frame), newtons
        self._force[rows] = force = norm3(force_vec)  # (B, P), applied in the last substep
        nxt = np.minimum(self.frame[rows] + 1, self.num_frames - 1)
        return {"qpos": self._qpos[rows], "qvel": self._qvel[rows], "nxt": nxt, "pos": pos, "mat": mat,
                "vel": vel, "found": found, "force": force, "force_vec": force_vec,
                "palm_pos": pos[:, self.palm_node], "palm_mat": mat[:, self.palm_node]}  # (B, 2, 3), (B, 2, 3, 3)

    def _relative_poses(self, s):
        """Poses in a wrist frame, (B, L + 4, 3) and (B, L + 4, 6): each hand link in its own wrist's,
        then tool and object in the right wrist's, then in the left wrist's; and the rotation from
        the current to the next reference pose, (B, 4, 3): both wrists, then tool and object."""
        wrist_t = np.swapaxes(s["palm_mat"][:, self.framing_palm], -1, -2)  # world -> wrist frame
        rel = s["pos"][:, self.framed_node] - s["palm_pos"][:, self.framing_palm]
        # One 3x4 product per node for both: wrist_t @ [rotation | rel] = [wrist_t @ rotation | wrist_t @ rel]
        in_wrist = wrist_t @ np.concatenate([s["mat"][:, self.framed_node], rel[..., None]], -1)  # (B, L + 4, 3, 4)
        nxt, L = s["nxt"], self.num_links
        ref_mat = np.concatenate([self.ref["link_mat"][nxt[:, None], self.palm_node], self.ref_part_mat[nxt]], 1)
        now_mat = np.concatenate([s["palm_mat"], s["mat"][:, L:]], 1)  # (B, 4, 3, 3)
        return {"pos_in_wrist": in_wrist[..., 3], "rot_in_wrist": rot6(in_wrist),
                "ref_rot_delta": rotvec(ref_mat @ np.swapaxes(now_mat, -1, -2))}

    def _link_tokens(self, s):
        """(B, L, F_link) per hand link, in its own wrist frame (see link_layout)."""
        L, f = self.num_links, self.link_slices
        link = np.zeros((len(s["pos"]), L, link_layout(self.tokens)[1]), np.float32)
        link[..., f["pos_in_wrist"]] = s["pos_in_wrist"][:, :L]
        link[..., f["rot_in_wrist"]] = s["rot_in_wrist"][:, :L]
        link[..., f["lin_vel"]] = s["vel"][:, :L]
        link[..., f["ref_pos_delta"]] = self.ref["link_pos"][s["nxt"]] - s["pos"][:, :L]
        if "contact" in f:  # the `current` layout
            link[..., f["contact"]] = (s["found"].astype(float) @ self.sensor_link)[..., None] > 0
            link[..., f["contact_force"]] = np.log1p(s["force"] @ self.sensor_link)[..., None]
        return link

    def _state_tokens(self, s):
        """(B, 2, F_state) of both hands: wrist pose and velocity, joints, reference deltas (see state_layout)."""
        f, nxt, qvel = self.state_slices, s["nxt"], s["qvel"]
        q = s["qpos"][:, self.hand_qpos]  # (B, 2, J)
        st = np.zeros((len(q), 2, max(v.stop for v in f.values())), np.float32)
        st[..., f["wrist_pos"]] = s["palm_pos"]
        st[..., f["wrist_rot"]] = rot6(s["palm_mat"])
        st[..., f["wrist_lin_vel"]] = qvel[:, self.hand_wrist_dof[:, :3]]
        st[..., f["wrist_ang_vel"]] = qvel[:, self.hand_wrist_dof[:, 3:]]
        st[..., f["joint_pos"]], st[..., f["joint_cos"]], st[..., f["joint_sin"]] = q, np.cos(q), np.sin(q)
        st[..., f["joint_vel"]] = qvel[:, self.hand_dof]
        st[..., f["ref_wrist_pos_delta"]] = self.ref["link_pos"][nxt[:, None], self.palm_node] - s["palm_pos"]
        st[..., f["ref_wrist_rot_delta"]] = s["ref_rot_delta"][:, :2]
        st[..., f["ref_joint_delta"]] = self.ref["ctrl"][nxt][:, self.hand_ctrl] - q
        if "tip_force" in f:  # the `release` layout: per tip (x, y, z in the wrist frame, norm)
            D = len(self.fingers)
            tip_world = np.einsum("bpc,pt->btc", s["force_vec"], self.sensor_tip).reshape(len(q), 2, D, 3)
            tip = np.einsum("bkcw,bkdc->bkdw", s["palm_mat"], tip_world)  # (B, 2, D, 3): wrist^T @ force
            st[..., f["tip_force"]] = np.concatenate([tip, norm3(tip)[..., None]], -1).reshape(len(q), 2, 4 * D)
        return st

    def _part_tokens(self, s):
        """(B, 2, F_part) tool and object: pose in each wrist frame, velocity, reference deltas."""
        f, nxt, L, qpos, qvel = self.part_slices, s["nxt"], self.num_links, s["qpos"], s["qvel"]
        parts = np.zeros((len(qpos), 2, part_layout(self.tokens)[1]), np.float32)
        for k, name in enumerate(("right", "left")):
            parts[..., f[f"pos_in_{name}_wrist"]] = s["pos_in_wrist"][:, L + 2 * k: L + 2 * k + 2]
            parts[..., f[f"rot_in_{name}_wrist"]] = s["rot_in_wrist"][:, L + 2 * k: L + 2 * k + 2]
        parts[..., f["lin_vel"]] = qvel[:, self.part_dof[:, None] + np.arange(3)]
        parts[..., f["ang_vel"]] = qvel[:, self.part_dof[:, None] + 3 + np.arange(3)]
        parts[..., f["ref_pos_delta"]] = self.ref_part_pose[nxt, :, :3] - s["pos"][:, L:]
        parts[..., f["ref_rot_delta"]] = s["ref_rot_delta"][:, 2:]
        if "shape" in f:
            parts[..., f["shape"]] = self.part_shape
        R = len(self.tool_joint_qpos)  # tool token only; the object is rigid
        parts[:, 0, f["joint_pos"].start: f["joint_pos"].start + R] = qpos[:, self.tool_joint_qpos]
        parts[:, 0, f["ref_joint_delta"].start: f["ref_joint_delta"].start + R] = \
            self.ref["tool_joint"][nxt] - qpos[:, self.tool_joint_qpos]
        return parts

    def _observation(self, s):
        """Observation dict (numpy) from the state s of some envs (`_read_sensors`); numpy so that
        merging reset rows into a step's observation wakes no torch thread pool."""
        B, L = len(s["pos"]), self.num_links
        s = dict(s, **self._relative_poses(s))
        tokens = np.zeros((B, len(self.graph["token_type"]), self.token_dim), np.float32)  # (B, T, F)
        for slots, block in ((self.state_token, self._state_tokens(s)), (self.link_token, self._link_tokens(s)),
                             (self.part_token, self._part_tokens(s))):
            tokens[:, slots, : block.shape[-1]] = block
        contact = np.zeros((B, L + 2, L + 2), bool)  # (B, N, N) which node pairs touch
        contact[:, self.pair_a, self.pair_b] = contact[:, self.pair_b, self.pair_a] = s["found"]
        # flat: every token's features without the padding, in token order
        return {"tokens": tokens, "pos": s["pos"].astype(np.float32), "contact": contact,
                "flat": np.take(tokens.reshape(B, -1), self.flat_index, axis=1)}

    def _tensors(self, obs):
        return {k: self._tensor(v) for k, v in obs.items()}

    def _tensor(self, x):
        """numpy -> torch without any torch compute (which would wake its thread pool)."""
        x = np.ascontiguousarray(x, dtype=np.float32 if x.dtype == np.float64 else None)
        return torch.from_numpy(x).to(self.device)

    # -- tracking errors, reward, failure, metrics ----------------------------------------------
    def tracking_errors(self, node_frames=None):
        """Errors of every env against the reference at its current frame (m, rad, N);
        node_frames: `_node_frames()` of the current state, if already gathered."""
        B, L, k, side = self.num_envs, self.num_links, self.frame, self.link_side
        pos, mat = node_frames or self._node_frames()
        link = norm3(pos[:, :L] - self.ref["link_pos"][k])  # (B, L)
        tip_force = self._force[:, self.tip_sensor]  # (B, 2D)
        return {
            "link": link, "wrist": link[:, self.palm_node],  # (B, 2)
            "tip": norm3(self._site_xpos[:, self.tip_site] - self.ref["tip_pos"][k]),  # (B, 2D)
            "wrist_rot": rot_angle(mat[:, self.palm_node], self.ref["link_mat"][k[:, None], self.palm_node]),
            "part": norm3(pos[:, L:] - self.ref_part_pose[k, :, :3]),  # (B, 2)
            "part_rot": rot_angle(mat[:, L:], self.ref_part_mat[k]),
            "wrist_vel": norm3(self._vel[:, self.palm_node] - self.ref_wrist_vel[k]),
            "part_vel": norm3(self._vel[:, L:] - self.ref_part_vel[k]),
            "tool_joint": np.abs(self._qpos[:, self.tool_joint_qpos] - self.ref["tool_joint"][k]),  # (B, R)
            "proximal": [np.mean(link[:, self.proximal & (side == h)], 1) for h in range(2)],  # per hand (B,)
            "other_links": [np.mean(link[:, self.other & (side == h)], 1) for h in range(2)],
            "tip_force": tip_force,
            "contact_force": (tip_force * self.ref_tip_weight[k]).reshape(B, 2, -1).sum(2),  # (B, 2) per hand
        }

    def reward_terms(self, e):
        """{term: (B,)} from tracking errors e (`tracking_errors`), scaled by RewardConfig; the
        reward is their sum, in this order. Per-hand and per-part terms add both hands (parts)."""
        rc, tool_joint = self.reward_config, e["tool_joint"]  # (B, R)
        return {
            "wrist_pos": _decay(rc.wrist_pos, e["wrist"]).sum(1),
            "wrist_rot": _decay(rc.wrist_rot, e["wrist_rot"]).sum(1),
            "wrist_vel": _decay(rc.wrist_vel, e["wrist_vel"]).sum(1),
            "fingertips": (self.reward_tip[:, 0] * np.exp(-self.reward_tip[:, 1] * e["tip"])).sum(1),  # per finger
            "proximal": sum(_decay(rc.proximal, err) for err in e["proximal"]),  # of each hand's mean error
            "other_links": sum(_decay(rc.other_links, err) for err in e["other_links"]),
            "part_pos": _decay(rc.part_pos, e["part"]).sum(1),
            "part_rot": _decay(rc.part_rot, e["part_rot"]).sum(1),
            "part_vel": _decay(rc.part_vel, e["part_vel"]).sum(1),
            "contact": np.exp(-1.0 / (e["contact_force"] + 1e-5)).sum(1),
            "tool_joint": _decay(rc.tool_joint, tool_joint.mean(1)) if tool_joint.size else np.zeros(self.num_envs),
        }

    def failure_causes(self, e):
        """{cause: (B,) bool} from tracking errors e and the lost-contact count; any fails an env past FAIL_GRACE."""
        return {
            "part_pos": (e["part"] > FAIL_PART_POS).any(1),
            "part_rot": (e["part_rot"] > FAIL_PART_ROT).any(1),
            "fingertip": (e["tip"] > self.fail_tip).any(1),
            "proximal_link": (e["link"][:, self.proximal] > FAIL_PROXIMAL).any(1),
            "other_link": (e["link"][:, self.other & (self.link_side >= 0)] > FAIL_OTHER).any(1),
            "lost_contact": (self._no_contact >= FAIL_NO_CONTACT_STEPS).any(1),
        }

    def _finish(self, ids, success):
        """The episode metrics of the envs `ids` that just finished: EPISODE_METRICS averaged over their frames."""
        sums = dict(zip(EPISODE_SUMS, np.nan_to_num(self._sums[ids], nan=1e3).T))  # {column: (n,)}
        return {**{m: sums[m] / np.maximum(sums["frames"], 1) for m in EPISODE_METRICS},
                "success": success.astype(float), "length": self.steps[ids].copy(), "env_ids": ids.copy()}

