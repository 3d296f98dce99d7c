"""Tasks: what is in the scene and how it should move.

A task is a small Python file in this folder that defines a `TASK = Task(...)`: the tool (held by
the right hand) and the object (held or steadied by the left hand) as MJCF snippets made of
primitives, how each hand holds its part (the part's pose in the palm frame), and the task motion:
tool and object world poses at 60 Hz.

    import tasks
    task = tasks.get("spread_bread")   # unknown names raise ValueError listing the valid ones
    ref = tasks.load_reference(task, "artimano")   # the demonstration reference, cached in .cache/
    ref = tasks.load_reference(task, "artimano", "clean")   # the clean one (recipe names: tasks.RECIPES)
    task = tasks.get("cut_bread", "tool_scale=0.8,object_scale=1.25")   # a variant: other geometry, same errors

The modules starting with `_` are not tasks. `_task.py` is the registry (`Task`, `FPS`, `names`,
`get`, `smoothstep`) and the variants (`variant_parameters`, `parse_variant`: a task file's
`variant(**scales)` and every task's ERROR_SEED; `sweep`: the graded sweep of them); the others
turn a task into a reference, in this order:
  _scene.py           the scene MJCF (table, both hands from hands/, tool, object), its qpos at a
                      reference frame (and perturbed, for evaluation starts), kinematic contact checks
  _grasp.py           closing a hand's fingers onto its part in simulation, backing off onto the surface
  _reference.py       the clean recipe: wrists from the grasp offsets, grasps, pre-load, per-frame
                      kinematics and the penetration check; retargeting to other hands; the cache
  _demonstration.py   the demonstration recipe (the default): the true grasp plus the errors of
                      motion capture and retargeting, with their sources; the penetration report
  _reference_file.py  the .npz file schema: saving, loading, resampling to 60 Hz
  _shape.py           a part's mass and BPS shape code, for the `shape` token layout
Dependencies: task files import only `tasks`; the modules above import `hands`, mujoco, numpy
and each other (`_task` first), never this file, so the package has no import cycle; env.py
builds on them.
The rotations (quat_mul, quat_to_mat, mat_to_quat, rotate, ...) are hands/rotation.py's, the one
rotation module of the project, imported here so that task files reach them through `tasks`.

Poses are (x, y, z, qw, qx, qy, qz) in metres, world frame, z up, table top at z = 0. Shape
letters: K reference frames, R the articulated tool's joints.
"""
from hands.rotation import (euler_xyz, euler_xyz_to_quat, mat_to_quat, norm3, quat_axis_angle,  # noqa: F401
                            quat_conj, quat_mul, quat_to_mat, rot6, rot_angle, rotate, rotvec, rotvec_to_mat,
                            rotvec_to_quat)

from tasks._task import (ERROR_SEED, FPS, SWEEP_SCALES, VARIANT_MARK, Task, geometry_name, get, names,  # noqa: F401
                         parse_variant, smoothstep, sweep, variant_name, variant_parameters)  # the registry
from tasks._scene import (HAND_HOME, PHYSICS_DT, SUBSTEPS, deepest_penetration, part_qpos_adr,  # noqa: F401
                          parts_near_table, perturbed_start, scene_qpos, scene_spec, tool_joint_adr)
from tasks._demonstration import (DEMONSTRATION_ERRORS, DemonstrationErrors, demonstration_errors,  # noqa: F401
                                  penetration_report)
from tasks._reference import (MAX_PENETRATION, RECIPES, SOURCE_HAND, Grasp, ReferenceBuildError,  # noqa: F401
                              demonstration_reference, load_reference, retarget_reference, synthesise_reference)
from tasks._reference_file import (REFERENCE_FILE_SCHEMA, ReferenceFileError, reference_from_file,  # noqa: F401
                                   save_reference_file, task_label)
from tasks._shape import SHAPE_DIM, shape_features  # noqa: F401


def table():
    """The task table: tool, object, duration, and which task a zero-shot variant is evaluated from."""
    lines = [f"{'task':18s} {'tool':10s} {'object':12s} {'duration':>8s}  {'zero-shot of':14s} description"]
    for name in names():
        t = get(name)
        lines.append(f"{name:18s} {t.tool_name:10s} {t.object_name:12s} {t.duration:7.1f}s  {t.zero_shot_of or '-':14s} "
                     f"{t.description}")
    return "\n".join(lines)
