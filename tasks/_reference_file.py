"""References from files: a documented .npz schema, for demonstrations brought from elsewhere.

    save_reference_file("ref.npz", task, "artimano", tasks.load_reference(task, "artimano"))
    task, ref = reference_from_file("ref.npz", "artimano")

Data flow: a file holds, per frame at its own rate, each palm's world pose, the hand's finger
joint angles by name, and the tool's and object's poses (and an articulated tool's joints), for
the scene of a task in tasks/. Loading checks every key against REFERENCE_FILE_SCHEMA (one
ReferenceFileError, a ValueError, naming the key and its expected shape per problem), resamples
to 60 Hz, turns palm poses into wrist actuator targets and finger angles into finger targets, and
runs the same per-frame kinematics as a synthesised reference (tasks/_reference.py). A file is a
demonstration: its penetration is measured (`penetration`, see tasks.penetration_report), not refused.
"""
import os

import numpy as np

import hands
from hands.rotation import mat_to_quat, quat_to_mat
from tasks._reference import reference_kinematics
from tasks._scene import scene_spec, wrist_ctrl
from tasks._task import FPS, get


class ReferenceFileError(ValueError):
    """A reference file that cannot be read or does not follow REFERENCE_FILE_SCHEMA: one line naming the file."""


def task_label(task):
    """A task name, or a reference file's name without folder and extension."""
    return os.path.splitext(os.path.basename(task))[0] if task.endswith(".npz") else task

# key -> (shape, meaning); K frames, G finger joints of the hand, R tool joints; {side} is rh / lh.
REFERENCE_FILE_SCHEMA = {
    "fps": ((), "frame rate of the file (Hz); resampled to 60 Hz on loading"),
    "task": ((), "the task in tasks/ whose tool and object (geometry, names) the file is for"),
    "tool": ((), "tool body name, as in that task"),
    "object": ((), "object body name, as in that task"),
    "hand": ((), "hand model of the joint angles, e.g. artimano"),
    "{side}_wrist_pos": (("K", 3), "palm (wrist) origin in the world frame (m)"),
    "{side}_wrist_quat": (("K", 4), "palm orientation in the world frame, quaternion w x y z"),
    "{side}_finger_names": (("G",), "finger joint names of the columns of {side}_finger_qpos"),
    "{side}_finger_qpos": (("K", "G"), "finger joint angles (rad), the PD targets of the replay"),
    "tool_pose": (("K", 7), "tool root pose: position (m) and quaternion w x y z"),
    "object_pose": (("K", 7), "object root pose, as tool_pose"),
    "tool_joint": (("K", "R"), "joint angles of an articulated tool (rad); R = 0 for a rigid tool"),
}
TEXT_KEYS = ("task", "tool", "object", "hand")
MIN_QUAT_NORM = 1e-6  # a quaternion shorter than this has no direction
RANGE_SLACK = 1e-3  # rad: finger angles in a file may exceed the joint range by this much


def _shape_text(shape):
    return "(" + ", ".join(map(str, shape)) + ("," if len(shape) == 1 else "") + ")"


def _schema_keys():
    return [k.format(side=s) for k in REFERENCE_FILE_SCHEMA for s in (hands.SIDES if "{side}" in k else ("",))]


def _schema_entry(key):
    """(shape, meaning) of a key with its side filled in (rh_wrist_pos -> {side}_wrist_pos)."""
    return REFERENCE_FILE_SCHEMA[key.replace("rh_", "{side}_").replace("lh_", "{side}_")]


def save_reference_file(path, task, hand, ref):
    """Write a reference (as load_reference returns it) in the .npz schema above."""
    model = scene_spec(task, hand).compile()
    palms = [hands.hand_link_names(model).index(f"{s}_palm") for s in hands.SIDES]
    out = {"fps": np.array(FPS), "task": np.array(task.name), "tool": np.array(task.tool_name),
           "object": np.array(task.object_name), "hand": np.array(hand), "tool_pose": ref["tool_pose"],
           "object_pose": ref["object_pose"], "tool_joint": ref["tool_joint"]}
    for side, palm in zip(hands.SIDES, palms):
        hj = hands.hand_joints(model, side)
        out[f"{side}_wrist_pos"] = ref["link_pos"][:, palm]
        out[f"{side}_wrist_quat"] = mat_to_quat(ref["link_mat"][:, palm])
        out[f"{side}_finger_names"] = np.array(hj.finger_names)
        out[f"{side}_finger_qpos"] = ref["ctrl"][:, hj.ctrl[hj.finger]]
    np.savez(path, **out)


def _resample(x, fps, quat=False):
    """(K, D) frames at fps -> frames at 60 Hz, linearly; quaternion rows are sign-aligned with
    their neighbours (q and -q are one rotation) and normalised."""
    x = np.asarray(x, float).reshape(len(x), -1)
    if quat:
        x = x.copy()
        for k in range(1, len(x)):
            if np.dot(x[k], x[k - 1]) < 0:
                x[k] = -x[k]
    if fps != FPS:
        src = np.arange(len(x)) / fps
        dst = np.arange(int(np.floor(src[-1] * FPS + 1e-9)) + 1) / FPS
        x = np.stack([np.interp(dst, src, x[:, j]) for j in range(x.shape[1])], 1) if x.shape[1] else np.zeros((len(dst), 0))
    return x / np.linalg.norm(x, axis=1, keepdims=True) if quat else x


def _resample_pose(pose, fps):
    return np.concatenate([_resample(pose[:, :3], fps), _resample(pose[:, 3:], fps, quat=True)], 1)


# ---------------------------------------------------------------------------------------------
# Loading: read, check against the schema, resample, kinematics

def _read(path):
    """The file's arrays {key: array}; ReferenceFileError if it is not a readable .npz without pickles."""
    try:
        f = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ReferenceFileError(f"cannot read reference file {path}: {e}") from None
    try:
        with f:
            return {k: f[k] for k in f.files}
    except ValueError as e:  # e.g. object arrays, which need pickle
        raise ReferenceFileError(f"cannot read reference file {path}: {e}") from None


def _check_task(path, data, hand):
    """The task the file is for, after checking that every key is there and the names match."""
    missing = [k for k in _schema_keys() if k not in data]
    if missing:
        shape, meaning = _schema_entry(missing[0])
        raise ReferenceFileError(f"{path}: missing key '{missing[0]}' ({meaning}; expected shape {_shape_text(shape)})")
    text = {k: str(data[k]) for k in TEXT_KEYS}
    try:
        task = get(text["task"])
    except ValueError as e:   # a task this code does not have
        raise ReferenceFileError(f"{path}: {e}") from None
    for key, want in (("tool", task.tool_name), ("object", task.object_name), ("hand", hand)):
        if text[key] != want:
            raise ReferenceFileError(f"{path}: {key} is '{text[key]}', but task {task.name} with hand {hand} "
                                     f"needs '{want}'")
    return task


def _check_arrays(path, data, task):
    """Shapes, dtypes, finite values and non-zero quaternions of every key; returns fps."""
    if data["tool_pose"].ndim != 2 or data["tool_pose"].shape[1] != 7 or len(data["tool_pose"]) < 2:
        raise ReferenceFileError(f"{path}: key 'tool_pose' has shape {data['tool_pose'].shape}; "
                                 f"expected (K, 7) with K >= 2 frames")
    K = len(data["tool_pose"])  # the number of frames, which every other key must match
    sizes = {"K": K, "R": len(task.tool_joints)}
    for key in _schema_keys():
        shape, _ = _schema_entry(key)
        want = tuple(sizes.get(d, d) for d in shape)
        if key.endswith("finger_names") or key.endswith("finger_qpos"):  # G is the file's own
            names = data[key.replace("qpos", "names")]
            if names.ndim != 1 or names.dtype.kind != "U":
                raise ReferenceFileError(f"{path}: key '{key.replace('qpos', 'names')}' must be a list of joint names "
                                         f"of shape (G,), got {names.dtype} of shape {names.shape}")
            want = tuple(len(names) if d == "G" else w for d, w in zip(shape, want))
        value = data[key]
        if value.shape != want or (value.dtype.kind not in "fiu" and key not in TEXT_KEYS and not key.endswith("names")):
            raise ReferenceFileError(f"{path}: key '{key}' has shape {value.shape} and dtype {value.dtype}; expected "
                                     f"{'names' if key.endswith('names') else 'numbers'} of shape {want} = "
                                     f"{_shape_text(shape)} (K = {K} frames from tool_pose)")
        if value.dtype.kind in "fiu" and not np.isfinite(value).all():
            raise ReferenceFileError(f"{path}: key '{key}' contains NaN or infinite values")
    for key, columns in (("rh_wrist_quat", slice(None)), ("lh_wrist_quat", slice(None)),
                         ("tool_pose", slice(3, 7)), ("object_pose", slice(3, 7))):
        short = np.linalg.norm(data[key][:, columns], axis=1) < MIN_QUAT_NORM
        if short.any():
            raise ReferenceFileError(f"{path}: key '{key}' has a zero quaternion (w x y z) at frame {int(np.argmax(short))}")
    fps = float(data["fps"])
    if not fps > 0:
        raise ReferenceFileError(f"{path}: fps must be positive, got {fps}")
    if (K - 1) / fps * FPS < 1:
        raise ReferenceFileError(f"{path}: {K} frames at {fps:g} Hz last less than two frames at {FPS:g} Hz")
    return fps


def _finger_targets(path, data, hj, side, hand, fps):
    """{actuator id: finger angles (K,) at 60 Hz} of one hand, matched to the file's columns by name."""
    names = [str(n) for n in data[f"{side}_finger_names"]]
    for name in names:
        if name not in hj.finger_names or names.count(name) > 1:
            why = "appears twice" if name in hj.finger_names else f"is not an actuated finger joint of hand {hand}"
            raise ReferenceFileError(f"{path}: {side}_finger_names: '{name}' {why}")
    q = _resample(data[f"{side}_finger_qpos"], fps)
    targets = {}
    for k in hj.finger:
        if hj.names[k] not in names:
            raise ReferenceFileError(f"{path}: {side}_finger_names lacks joint '{hj.names[k]}' of hand {hand}")
        column = q[:, names.index(hj.names[k])]
        if (column < hj.lower[k] - RANGE_SLACK).any() or (column > hj.upper[k] + RANGE_SLACK).any():
            raise ReferenceFileError(f"{path}: {side}_finger_qpos of '{hj.names[k]}' leaves its range "
                                     f"[{hj.lower[k]:.2f}, {hj.upper[k]:.2f}] rad")
        targets[hj.ctrl[k]] = column
    return targets


def reference_from_file(path, hand):
    """(task, reference) from an .npz in the schema above; one clear ReferenceFileError per problem."""
    data = _read(path)
    task = _check_task(path, data, hand)
    fps = _check_arrays(path, data, task)
    model = scene_spec(task, hand).compile()
    tool_pose, object_pose = _resample_pose(data["tool_pose"], fps), _resample_pose(data["object_pose"], fps)
    ref = {"tool_pose": tool_pose, "object_pose": object_pose, "tool_joint": _resample(data["tool_joint"], fps),
           "tool_name": task.tool_name, "object_name": task.object_name, "preload": np.zeros(2)}
    ctrl = np.zeros((len(tool_pose), model.nu))
    for side in hands.SIDES:
        hj = hands.hand_joints(model, side)
        wrist_mat = quat_to_mat(_resample(data[f"{side}_wrist_quat"], fps, quat=True))
        ctrl[:, hj.ctrl[hj.wrist]] = wrist_ctrl(side, _resample(data[f"{side}_wrist_pos"], fps), wrist_mat)
        for actuator, column in _finger_targets(path, data, hj, side, hand, fps).items():
            ctrl[:, actuator] = column
    ref["ctrl"] = ctrl
    return task, reference_kinematics(model, task, ref, path, check=False)
