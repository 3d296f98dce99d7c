"""The task registry and what task files are made of: `Task`, the frame rate, `names()`, `get()`,
`smoothstep`, and the tasks' variants. A leaf module: it imports nothing from this package, so that
the reference machinery (`_scene`, `_grasp`, `_reference`, `_demonstration`, `_reference_file`)
imports it without going through `tasks/__init__.py` (no import cycle); `tasks` re-exports all of it.

Variants: a task file may define `variant(**scales)`, its scene at other geometry (keyword
parameters that are scales, default 1.0, e.g. cut_bread's tool_scale and object_scale), returning
the Task with the motion recomputed from the new sizes. Every task also takes ERROR_SEED: the same
geometry with another capture's demonstration errors (0, the default: the task's own).

    task = get("cut_bread", "tool_scale=0.8,object_scale=1.25")   # or variant={"tool_scale": 0.8, ...}
    task.name   # 'cut_bread@tool_scale=0.8,object_scale=1.25': get(task.name) gives it back
    task.capture   # 'cut_bread': its demonstration errors are cut_bread's, so a sweep changes the geometry alone

A variant's name lists its parameters that differ from their defaults, in the order of
`variant_parameters`; with none, the variant is the task itself (the same Task object).
"""
import dataclasses
import importlib
import inspect
import math
import os
from dataclasses import dataclass, field
from typing import Callable, Dict, Tuple

import numpy as np

FPS = 60.0  # reference frame rate (Hz), also the control rate


@dataclass
class Task:
    name: str  # registry name, e.g. "spread_bread"
    description: str  # one line for listings
    tool_xml: str  # MJCF <mujoco> whose worldbody has one body named `tool_name` (the scene adds the free joint)
    object_xml: str  # the same for the object
    tool_name: str  # root body name of the tool: the tool node of the graph
    object_name: str  # root body name of the object: the object node of the graph
    duration: float  # seconds of reference motion
    tool_in_palm: Tuple[float, ...]  # tool pose in the right palm frame while held (7)
    object_in_palm: Tuple[float, ...]  # object pose in the left palm frame while held/steadied (7)
    motion: Callable[[np.ndarray], Dict[str, np.ndarray]]  # times (K,) -> tool_pose, object_pose (K, 7) [, tool_joint (K, R)]
    close: Dict[str, Tuple[float, ...]] = field(default_factory=dict)  # optional closing targets per joint suffix
    zero_shot_of: str = ""  # for a zero-shot variant: the task whose trained policy it evaluates
    tool_joints: Tuple[str, ...] = ()  # hinges inside an articulated tool (unactuated); motion adds tool_joint (K, R)
    grasp_at: Tuple[float, ...] = ()  # first tool joint's angles at which the right grasp is closed (interpolated)
    capture_error_scale: float = 1.0  # the demonstration recipe's error magnitudes x this (per task, chosen by measurement)
    hand_error_scale: Dict[str, float] = field(default_factory=dict)  # per hand, a further factor on them (by measurement)
    hand_preload_share: Dict[str, float] = field(default_factory=dict)  # per hand, share of the clean pre-load the
    # demonstration's true grasp keeps, for a hand whose grasp at contact alone does not hold the part (by measurement)
    hand_grip_shift: Dict[str, Dict[str, Tuple[float, float, float]]] = field(default_factory=dict)  # per hand and
    # side ('rh': the tool, 'lh': the object), the part's place in that palm moved by this (m, palm frame), for a
    # hand whose fingers do not hold it where ArtiMANO's do (by measurement); its motion stays, the wrist follows
    capture: str = ""  # the name that seeds the demonstration's errors ('': name); a variant keeps its task's


def names():
    """Task names: every module of this folder that defines TASK."""
    here = os.path.dirname(os.path.abspath(__file__))
    return sorted(f[:-3] for f in os.listdir(here) if f.endswith(".py") and not f.startswith("_"))


def _module(name):
    """The task file's module; ValueError naming the valid tasks for an unknown name."""
    valid = names()
    if name not in valid:
        raise ValueError(f"unknown task '{name}'; valid tasks: {', '.join(valid)}")
    return importlib.import_module(f"tasks.{name}")


def get(name: str, variant=None) -> Task:
    """The task `name` (a variant's name, 'task@parameters', included); with variant ({parameter: value}
    or 'parameter=value,...'), that variant of it. ValueError, one line, for an unknown task or bad variant."""
    name, _, text = name.partition(VARIANT_MARK)
    if not (text or variant):
        return _module(name).TASK
    if text and variant:
        raise ValueError(f"give the variant of {name} once: in its name ('{text}') or as variant ('{variant}')")
    return _make_variant(name, variant or text)


# ---------------------------------------------------------------------------------------------
# Variants

VARIANT_MARK = "@"  # a variant's name: <task>@<parameter>=<value>,...
ERROR_SEED = "error_seed"  # every task's variant parameter: another capture's demonstration errors (0: its own)


def variant_parameters(name):
    """{parameter: default} of a task's variants: its file's `variant` scales (1.0), then ERROR_SEED (0)."""
    module = _module(name)
    scales = inspect.signature(module.variant).parameters.values() if hasattr(module, "variant") else ()
    return {**{p.name: p.default for p in scales}, ERROR_SEED: 0}


SWEEP_SCALES = (0.7, 0.8, 0.9, 1.1, 1.25, 1.4)  # the graded sweep's scales (1.0: the task itself)


def sweep(name):
    """The graded sweep of a task's variants: each scale parameter alone, then all of them together, at
    SWEEP_SCALES; then ERROR_SEED 1, 2, 3 (the task's own geometry, other captures). Variant texts."""
    scales = [p for p in variant_parameters(name) if p != ERROR_SEED]
    together = [",".join(f"{p}={s:g}" for p in scales) for s in SWEEP_SCALES] if len(scales) > 1 else []
    return [f"{p}={s:g}" for p in scales for s in SWEEP_SCALES] + together + [f"{ERROR_SEED}={k}" for k in (1, 2, 3)]


def variant_name(name, variant):
    """The name of task `name`'s variant given as text, 'task@parameter=value,...' (''/None: `name`)."""
    return f"{name}{VARIANT_MARK}{variant}" if variant else name


def geometry_name(name):
    """A task's or variant's name without its ERROR_SEED: the name of the variant at the same geometry,
    whose clean reference it shares."""
    task, _, label = name.partition(VARIANT_MARK)
    kept = [p for p in label.split(",") if p and not p.startswith(f"{ERROR_SEED}=")]
    return variant_name(task, ",".join(kept))


def _variant_value(task, parameter, value):
    """A parameter's value checked: a scale is a positive number (float), ERROR_SEED a whole number >= 0."""
    text = str(value).strip()
    if parameter == ERROR_SEED:
        if not text.isdigit():
            raise ValueError(f"{task} variant: {ERROR_SEED} must be a whole number >= 0; got '{value}'")
        return int(text)
    try:
        number = float(text)
    except ValueError:
        number = math.nan
    if not math.isfinite(number) or number <= 0:
        raise ValueError(f"{task} variant: {parameter} must be a positive number (a scale); got '{value}'")
    return number


def _check_parameter(task, parameter, valid):
    """ValueError naming an unknown variant parameter of task and the valid ones."""
    if parameter not in valid:
        has = "" if len(valid) > 1 else f" ({task} has no geometry variants)"
        raise ValueError(f"unknown variant parameter '{parameter}' of {task}{has}; "
                         f"valid parameters: {', '.join(valid)}")


def parse_variant(name, text):
    """{parameter: value text} from 'parameter=value,...' for task `name`; ValueError naming a malformed
    piece, an unknown parameter (with the valid ones) or one given twice."""
    valid, given = variant_parameters(name), {}
    for piece in filter(None, (p.strip() for p in text.split(","))):
        parameter, equals, value = (s.strip() for s in piece.partition("="))
        if not equals or not parameter or not value:
            raise ValueError(f"{name} variant: '{piece}' is not parameter=value (e.g. {next(iter(valid))}=0.8)")
        _check_parameter(name, parameter, valid)
        if parameter in given:
            raise ValueError(f"{name} variant: {parameter} is given twice")
        given[parameter] = value
    return given


def _make_variant(name, variant):
    """Task `name` at the parameters of variant ({parameter: value} or 'parameter=value,...'): its file's
    `variant(**scales)` (geometry and motion), named by its non-default parameters, its capture seeded by
    the task's name (and ERROR_SEED). With every parameter at its default: the task itself."""
    module, defaults = _module(name), variant_parameters(name)
    given = parse_variant(name, variant) if isinstance(variant, str) else dict(variant or {})
    for parameter in given:
        _check_parameter(name, parameter, defaults)
    values = {k: _variant_value(name, k, given.get(k, default)) for k, default in defaults.items()}
    changed = [k for k in defaults if values[k] != defaults[k]]
    if not changed:
        return module.TASK
    label = ",".join(f"{k}={values[k]!r}" for k in changed)  # repr: the shortest text that reads back the same
    full_name, seed = variant_name(name, label), values.pop(ERROR_SEED)
    try:
        task = module.variant(**values) if values else module.TASK
    except ValueError as exc:  # a geometry the task cannot be made at
        raise ValueError(f"{full_name}: {exc}") from None
    return dataclasses.replace(task, name=full_name, capture=name if not seed else f"{name}/{ERROR_SEED}={seed}")


def smoothstep(x):
    """0 -> 1 with zero slope at both ends, for easing motions in and out."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)
