"""The task registry and what task files are made of: `Task`, the frame rate, `names()`, `get()`,
`smoothstep`. A leaf module: it imports nothing from this package, so that the reference machinery
(`_scene`, `_grasp`, `_reference`, `_demonstration`, `_reference_file`) imports it without going
through `tasks/__init__.py` (no import cycle); `tasks` re-exports all of it."""
import importlib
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


def names():
    """Task names: every module of this folder that defines TASK."""
    here = os.path.dirname(os.path.abspath(__file__))
    return sorted(f[:-3] for f in os.listdir(here) if f.endswith(".py") and not f.startswith("_"))


def get(name: str) -> Task:
    valid = names()
    if name not in valid:
        raise ValueError(f"unknown task '{name}'; valid tasks: {', '.join(valid)}")
    return importlib.import_module(f"tasks.{name}").TASK


def smoothstep(x):
    """0 -> 1 with zero slope at both ends, for easing motions in and out."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)
