"""Demonstration references: a task's reference as motion capture retargeted to the hand gives it.

    ref = load_reference(task, "artimano")                  # recipe "demonstration", the default
    ref = load_reference(task, "artimano", "clean")         # the grasp closed in simulation, pre-loaded

Why: a reference closed in simulation and pre-loaded is nearly physically feasible, so its
zero-action replay already succeeds and a tracking policy has little to fix. The paper's references
are human motion capture (OakInk2) retargeted to the hand, and the policy's job is to turn their
errors into physically feasible motion. This recipe adds those errors to the true grasp.

Data flow (`demonstration_reference`), from the clean recipe's intermediate results:
1. the true grasp: the fingers closed onto the part until contact (tasks/_grasp.py), no pre-load
   (`contact_ctrl` of the clean reference; for a retargeted hand, with its fingers moved out of
   the parts they run into, as in the clean reference's own targets); for a hand whose grasp at
   contact alone does not hold the part even without errors, the task's `hand_preload_share` of
   the clean pre-load (the squeeze a real grip holds the part with);
2. smooth capture noise: white noise through a Gaussian low-pass filter (kernel sigma
   `smoothing` seconds), scaled so that each channel has exactly the documented std over the
   reference: on each wrist's position (world axes), on its rotation (a rotation vector in the palm
   frame) and on every actuated finger joint;
3. retargeting offsets: one constant offset per finger joint (std `finger_offset`), so that some
   links sit off the surface (contact gaps) and some inside it (interpenetration);
4. finger targets clipped to their joint ranges; tool and object poses (and an articulated tool's
   joints) stay exact: they are the task's ground truth, and E_t/E_r are measured against them;
5. the per-frame kinematics of the clean recipe, with the penetration measured and reported
   (`penetration_report`) instead of checked.
Deterministic from the task's name: the noise comes from numpy's legacy RandomState (its stream is
frozen across numpy versions) seeded by a CRC32 of the task name (wrists: the same capture for
every hand) and of task and hand (fingers: the hand's own joints). The name is `task.capture` where
set: a variant of a task (tasks/_task.py) keeps its task's errors, or another capture's with error_seed.

Where the magnitudes come from (facts; numbers are quoted only where a source gives them):
- Paper Table I (ArtiMANO): E_t 0.69-6.78 cm, E_j 1.54-3.65 cm, E_ft 1.42-4.33 cm across methods;
  the paper attributes fingertip-error anomalies to retargeting noise and interpenetration in the
  demonstrations (AnyTeleop retargeting of OakInk2, following ManipTrans).
- ManipTrans (Li et al., CVPR 2025, arXiv 2503.21860): retargeting methods struggle to transfer
  MoCap data to physically plausible motion. Its own pre-processing (`mano2dexhand`) optimises the
  hand pose against interpenetration and is used only to initialise rollouts (maintainer, issue
  ManipTrans/ManipTrans#7); users retargeting other data report the dexterous hand "shaking" from
  collisions (issue #60), raising the failure thresholds sixfold to train at all (issue #57), and
  323 of 583 OakInk2 sequences retargeted successfully to the Shadow hand (issue #78).
- Grasp-and-Lift (Choi et al., arXiv 2601.18121): DexYCB and HO3D, fitted for visual alignment,
  give penetration, missed contacts and unstable grasps when replayed in a simulator (their Fig. 1:
  visible gaps and interpenetration). CPF (Yang et al., arXiv 2012.00924): benchmark ground truth
  "exhibits severe interpenetration or disjointedness". DexFlow (arXiv 2505.01083): direct kinematic
  retargeting has severe penetration artefacts and unstable contact patterns.
- Hand pose accuracy for scale: video-based MANO estimators reach 9.1-11.4 mm PA-MPJPE on HO3D-v3
  (HMP, arXiv 2312.16737, supplementary Table 1); monocular estimators 11-35 mm on FreiHAND; optical
  MoCap (OakInk2, ARCTIC) is more accurate but fitted meshes still interpenetrate and miss contacts.
No source we could read gives a per-joint angle error or a penetration depth in mm for OakInk2, so
the magnitudes below are the smallest of a probe (FACTS.md section 9) that put the replay in the
paper's regime: tool errors about 1 cm before failing, 13-23 mm hand-part penetration, replays
that fail within seconds. Their joint-space size (0.08 rad std, 0.11 rad together) is a few mm at
a fingertip, well under the 9-35 mm of the estimators above.
"""
import dataclasses
import zlib
from dataclasses import dataclass

import numpy as np

import hands
from hands.rotation import rotvec_to_mat
from tasks._scene import wrist_ctrl
from tasks._task import FPS

PENETRATION_INSIDE = 0.001  # m: a frame whose deepest hand link is further inside a part counts as penetrating
CONTACT_GAP = 0.002  # m: a fingertip in contact in the true grasp and this far off the surface has lost contact


@dataclass(frozen=True)
class DemonstrationErrors:
    """Magnitudes of the capture and retargeting errors (stds; m, rad, s)."""
    wrist_pos: float = 0.004  # smooth noise on each wrist position axis (world frame)
    wrist_rot: float = 0.04  # smooth noise on each axis of the wrist rotation vector (palm frame)
    finger: float = 0.08  # smooth noise on every actuated finger joint
    finger_offset: float = 0.08  # constant offset per finger joint (retargeting)
    smoothing: float = 0.3  # sigma of the Gaussian low-pass kernel

    def scaled(self, scale):
        """The same errors with every magnitude (not the smoothing) times scale."""
        return dataclasses.replace(self, wrist_pos=self.wrist_pos * scale, wrist_rot=self.wrist_rot * scale,
                                   finger=self.finger * scale, finger_offset=self.finger_offset * scale)


DEMONSTRATION_ERRORS = DemonstrationErrors()


def _seed(*names):
    return zlib.crc32("/".join(names).encode())


def smooth_noise(rng, frames, channels, sigma_frames):
    """(frames, channels) Gaussian-filtered white noise, each channel with zero mean and unit std."""
    radius = int(np.ceil(3 * sigma_frames))
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma_frames) ** 2)
    white = rng.standard_normal((frames + 2 * radius, channels))
    smooth = np.stack([np.convolve(white[:, c], kernel / kernel.sum(), "valid") for c in range(channels)], 1)
    smooth -= smooth.mean(0)
    return smooth / smooth.std(0)


def demonstration_errors(model, task, hand, frames, errors=DEMONSTRATION_ERRORS):
    """The errors added to a clean reference: {side: (wrist position (K, 3), wrist rotation
    vector (K, 3), finger joints (K, G) noise plus offset)}, deterministic from the task's capture
    name (and hand), at `errors` times the task's capture_error_scale and its hand_error_scale for this hand."""
    errors = errors.scaled(task.capture_error_scale * task.hand_error_scale.get(hand, 1.0))
    sigma = errors.smoothing * FPS
    capture = task.capture or task.name
    out = {}
    for side in hands.SIDES:
        G = len(hands.hand_joints(model, side).finger)
        wrist_rng = np.random.RandomState(_seed(capture, side))
        finger_rng = np.random.RandomState(_seed(capture, hand, side))
        wrist = smooth_noise(wrist_rng, frames, 6, sigma)
        offset = errors.finger_offset * finger_rng.standard_normal(G)
        fingers = errors.finger * smooth_noise(finger_rng, frames, G, sigma) + offset
        out[side] = (errors.wrist_pos * wrist[:, :3], errors.wrist_rot * wrist[:, 3:], fingers)
    return out


def demonstration_targets(model, task, hand, clean, errors=DEMONSTRATION_ERRORS):
    """Steps 1-4: a reference with the clean one's poses and PD targets carrying the errors."""
    ref = {k: clean[k] for k in ("tool_pose", "object_pose", "tool_joint", "tool_name", "object_name")}
    ctrl = np.array(clean["contact_ctrl"], float)
    share = task.hand_preload_share.get(hand, 0.0)
    if share:   # finger targets a share of the way from contact to the pre-loaded grip (wrists: the same in both)
        ctrl += share * (np.asarray(clean["ctrl"], float) - ctrl)
    links = hands.hand_link_names(model)
    for side, (d_pos, d_rot, d_finger) in demonstration_errors(model, task, hand, len(ctrl), errors).items():
        hj, palm = hands.hand_joints(model, side), links.index(f"{side}_palm")
        pos, mat = clean["link_pos"][:, palm], clean["link_mat"][:, palm]
        ctrl[:, hj.ctrl[hj.wrist]] = wrist_ctrl(side, pos + d_pos, mat @ rotvec_to_mat(d_rot))
        fingers = ctrl[:, hj.ctrl[hj.finger]] + d_finger
        ctrl[:, hj.ctrl[hj.finger]] = np.clip(fingers, hj.lower[hj.finger], hj.upper[hj.finger])
    ref.update(ctrl=ctrl, preload=share * np.asarray(clean["preload"], float), clean_tip_dist=clean["tip_dist"])
    return ref


def penetration_report(ref):
    """Facts of a reference's penetration and contact (from its per-frame kinematics): deepest and
    mean (over frames) depth of the deepest hand link inside the tool or object, the share of frames
    with one more than PENETRATION_INSIDE inside, and, for a demonstration, the share of fingertip
    contacts of the true grasp that are more than CONTACT_GAP off the surface."""
    depth = np.asarray(ref["penetration"])
    report = {"max_penetration_mm": 1000 * float(depth.max()), "mean_penetration_mm": 1000 * float(depth.mean()),
              "frames_penetrating_share": float((depth > PENETRATION_INSIDE).mean())}
    if "clean_tip_dist" in ref:
        touching = ref["clean_tip_dist"] <= 0.0
        gaps = (ref["tip_dist"] > CONTACT_GAP) & touching
        report["contact_gap_share"] = float(gaps.sum() / max(1, touching.sum()))
    return report
