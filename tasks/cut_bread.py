"""cut_bread (OakInk2 083f7@0): the right hand saws with a kitchen knife on top of a bread loaf
that the left hand steadies from above on the table.

Motion (5 s): the knife hovers 2 cm above the crust with its blade across the loaf, 3 cm from the
loaf's far end, lowers its edge onto the crust (contact from about 0.6 s), makes two sawing
strokes back and forth along the blade while pressing 1.5 mm into the crust (rigid bodies:
nothing is actually cut), then lifts off. Speeds stay under 2.5 mm per frame.

The motion recipe is `sawing_motion`, parametrised by the knife and the cut geometry, so that the
zero-shot variant cut_apple reuses it with a fruit knife and an apple.

Variants (`variant(tool_scale, object_scale)`, tasks.get("cut_bread", "tool_scale=0.8")): the knife
and the loaf each scaled uniformly, masses with their volume (scale**3: the same materials), and
what follows from their sizes recomputed: the cut point (the slice scales with the loaf), the edge
depth, the blade point over the cut, each part's pose in its palm, and the left hand's reach (its
fingertips stay 3 cm short of the blade). Hover, press depth, stroke amplitude and timing stay.
"""
import numpy as np

from tasks import Task, smoothstep

IDENTITY = (1.0, 0.0, 0.0, 0.0)

# ---------------------------------------------------------------------------------------------
# The sawing recipe, shared with cut_apple

DURATION = 5.0
HOVER = 0.02  # edge height above the surface before and after the strokes (m)
PRESS_DEPTH = 0.0015  # edge pressed this far into the surface during the strokes (m)
LOWER_START, LOWER_END = 0.1, 0.7  # s: the edge reaches the surface at about 0.6 s
STROKE_START, STROKE_CYCLES, STROKE_HZ = 0.7, 2, 0.6  # whole cycles, so the strokes end centred
STROKE_AMPLITUDE = 0.03  # m along the blade: peak speed 2 pi f A = 1.9 mm per frame
STROKE_EASE = 0.5  # s over which the stroke amplitude grows in and dies out
STROKE_END = STROKE_START + STROKE_CYCLES / STROKE_HZ
LIFT_START, LIFT_END = STROKE_END + 0.05, STROKE_END + 0.65


def sawing_motion(edge_depth, blade_y_at_cut, cut, object_pose, press_depth=PRESS_DEPTH):
    """The sawing motion for a knife whose blade lies in its own y-z plane along +y.

    edge_depth: how far the blade edge lies below the knife origin (m); blade_y_at_cut: the
    knife-frame y of the blade point above the cut point in the middle of a stroke; cut: world
    (x, y, z) of the highest surface point under the edge (the knife origin stays at this x);
    object_pose: the object's resting pose (7). Returns motion(t) -> tool and object poses.
    """
    cut_x, cut_y, surface_z = cut

    def motion(t):
        """Times (K,) in seconds -> tool and object world poses (K, 7)."""
        lower = smoothstep((t - LOWER_START) / (LOWER_END - LOWER_START))
        lift = smoothstep((t - LIFT_START) / (LIFT_END - LIFT_START))
        # Strokes grow in and die out, so the knife starts and stops them at rest.
        envelope = smoothstep((t - STROKE_START) / STROKE_EASE) * smoothstep((STROKE_END - t) / STROKE_EASE)
        stroke = STROKE_AMPLITUDE * envelope * np.sin(2 * np.pi * STROKE_HZ * np.clip(t - STROKE_START, 0.0, None))
        edge_z = surface_z - press_depth + (HOVER + press_depth) * (1.0 - lower + lift)
        tool = np.zeros((len(t), 7))
        tool[:, 0] = cut_x
        tool[:, 1] = cut_y - blade_y_at_cut + stroke
        tool[:, 2] = edge_z + edge_depth
        tool[:, 3] = 1.0
        obj = np.tile(np.asarray(object_pose, float), (len(t), 1))
        return {"tool_pose": tool, "object_pose": obj}

    return motion


# ---------------------------------------------------------------------------------------------
# Kitchen knife, in its own frame: a flat box handle along y (gripped around the origin) and a
# thin blade in the y-z plane running on along +y, its edge KNIFE_EDGE_DEPTH below the handle
# axis. The edge's friction on the crust acts 3 cm below the handle, and the crust pushes up on
# the blade up to 20 cm beyond the grip: both turn the knife in the hand, so the replay holds the
# knife but lets it tilt, and a policy has to learn to grip and steer against it.
KNIFE_HANDLE_HALF = (0.01, 0.05, 0.012)  # 2 cm thick, 10 cm long, 2.4 cm tall
KNIFE_BLADE_Y = (0.048, 0.255)  # blade from the handle's end (overlapping it by 2 mm) to its tip
KNIFE_BLADE_HALF_X = 0.001  # 2 mm thick
KNIFE_SPINE, KNIFE_EDGE_DEPTH = 0.006, 0.030  # spine above, edge below the handle axis (m)


def knife_xml(name, handle_half, blade_y, blade_half_x, spine, edge_depth, handle_mass, blade_mass):
    """MJCF of a knife (handle and blade boxes) with its origin at the handle centre."""
    blade_centre = (0.0, 0.5 * (blade_y[0] + blade_y[1]), 0.5 * (spine - edge_depth))
    blade_half = (blade_half_x, 0.5 * (blade_y[1] - blade_y[0]), 0.5 * (spine + edge_depth))
    return f"""
<mujoco><worldbody><body name="{name}">
  <geom name="{name}_handle" type="box" size="{' '.join(map(str, handle_half))}" mass="{handle_mass}"/>
  <geom name="{name}_blade" type="box" pos="{' '.join(map(str, blade_centre))}"
        size="{' '.join(map(str, blade_half))}" mass="{blade_mass}"/>
</body></worldbody></mujoco>"""


# 80 g in all, light for a kitchen knife so that the weak fingers can hold it level.
KNIFE_HANDLE_MASS, KNIFE_BLADE_MASS = 0.04, 0.04


def handle_in_palm(handle_half):
    """The handle lies across the right palm, touching it under the knuckles, so that the closed
    fingers squeeze it against the palm (0.2 mm clear of the palm surface at z = -0.012)."""
    return (0.075, 0.0, -(0.012 + handle_half[2]) - 0.0002) + IDENTITY


# The loaf rests on the table, long side along x; the knife cuts a 3 cm slice off its +x end,
# the blade across the loaf (along y) so that the strokes run across it.
LOAF_HALF = (0.12, 0.06, 0.045)
LOAF_XY = (0.0, 0.04)  # where the loaf's centre stands on the table
LOAF_MASS = 0.25
SLICE = 0.03
# The blade's middle (knife y 0.15) is over the loaf's middle: over a whole stroke the blade
# spans the loaf's width, and the right hand stays 5 cm clear of the loaf's near side.
KNIFE_Y_AT_CUT = 0.15
# The left palm rests flat on the loaf's -x half, centred across it (0.5 mm of contact so that it
# presses); the fingertips, FINGERTIP_REACH ahead of the wrist, end BLADE_CLEARANCE short of the
# blade (the loaf centre 12 cm ahead of the wrist).
FINGERTIP_REACH, BLADE_CLEARANCE = 0.18, 0.03


def variant(tool_scale=1.0, object_scale=1.0):
    """cut_bread with the knife scaled by tool_scale and the loaf by object_scale (see the module
    docstring); at 1, 1 the task itself."""
    t, o = tool_scale, object_scale
    handle_half = tuple(t * v for v in KNIFE_HANDLE_HALF)
    edge_depth = t * KNIFE_EDGE_DEPTH
    tool_xml = knife_xml("knife", handle_half, tuple(t * v for v in KNIFE_BLADE_Y), t * KNIFE_BLADE_HALF_X,
                         t * KNIFE_SPINE, edge_depth, handle_mass=KNIFE_HANDLE_MASS * t ** 3,
                         blade_mass=KNIFE_BLADE_MASS * t ** 3)
    loaf_half = tuple(o * v for v in LOAF_HALF)
    loaf_centre = LOAF_XY + (loaf_half[2],)  # resting on the table
    cut = (loaf_centre[0] + loaf_half[0] - o * SLICE, loaf_centre[1], 2 * loaf_half[2])
    object_xml = f"""
<mujoco><worldbody><body name="bread">
  <geom name="bread_loaf" type="box" size="{' '.join(map(str, loaf_half))}" mass="{LOAF_MASS * o ** 3}"/>
</body></worldbody></mujoco>"""
    loaf_in_palm_x = FINGERTIP_REACH + BLADE_CLEARANCE - (cut[0] - loaf_centre[0])
    return Task(
        name="cut_bread",
        description="kitchen knife in the right hand saws on a bread loaf steadied by the left hand",
        tool_xml=tool_xml, object_xml=object_xml, tool_name="knife", object_name="bread",
        duration=DURATION, tool_in_palm=handle_in_palm(handle_half),
        object_in_palm=(loaf_in_palm_x, 0.0, -(0.012 - 0.0005) - loaf_half[2]) + IDENTITY,
        motion=sawing_motion(edge_depth, t * KNIFE_Y_AT_CUT, cut, loaf_centre + IDENTITY),
        # Allegro's stiff four-finger grip holds the knife through the errors at 1 (its replay succeeds
        # from frame 0 in 15 of 16 episodes); at 1.25 it fails from frame 0 after 0.5 s. Shadow's MLP
        # learns nothing from frame 0 at 1 and 0.77 at 0.75; at 0.5 its replay succeeds (docs/hands.md).
        hand_error_scale={"allegro": 1.25, "shadow": 0.75},
        # Inspire's grasp at contact alone let the knife turn out within 0.48 s even without errors; with
        # 0.75 of the clean pre-load it held (1.00 of 16), and with the errors failed after 0.44 s (docs/hands.md).
        hand_preload_share={"inspire": 0.75},
        # At ArtiMANO's place only Inspire's thumb tip touches the handle (the others 2.1-6.8 mm off) and the
        # knife turns out of its MLP's grip; 1.25 cm nearer the wrist all five close on it, and the
        # demonstration holds it 2.7 s instead of 0.44 (clean 1.00 from 0.75 to 2 cm; docs/hands.md).
        hand_grip_shift={"inspire": {"rh": (-0.0125, 0.0, 0.0)}},
    )


TASK = variant()
