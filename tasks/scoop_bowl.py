"""scoop_bowl (OakInk2 97055@0): the right hand scoops with a spoon inside a bowl that the left
hand steadies on the table, its palm resting on the far rim, thumb inside the wall and ring and
little finger hooked over the outside.

Motion (6.8 s): the spoon hovers 1.2 cm above the bowl's floor, comes down onto it (contact at
0.55 s) and makes three scoops. In each, the spoon's bowl presses 1 mm into the floor and sweeps
2.7 cm forward along a gently curved path while the spoon pitches from 10 deg tip-down to 15 deg
tip-up, as a real scoop digs in and then lifts its load; then it lifts out 3 cm, drifting back,
and returns tip-down for the next scoop. The bowl rests on the table and does not move. Speeds
stay under 2.5 mm per frame.

Variants (`variant(tool_scale, object_scale)`, tasks.get("scoop_bowl", "object_scale=0.8")): the
spoon and the bowl each scaled uniformly, masses with their volume (scale**3: the same materials),
and what follows from their sizes recomputed: the spoon's contact point on the floor (its bowl's
lowest point) and the floor's height, the ends of each sweep (each keeps its clearance to the wall,
the wall taken as a plane flaring out, `sweep_ends`), the handle's pose in the right palm and the
left palm's place on the rim. Hover and lift heights, press depth, pitches, the scoops' sideways
offsets and the timing stay. A spoon too long for the floor to sweep is a ValueError.
"""
from dataclasses import dataclass

import numpy as np

from tasks import Task, quat_axis_angle, quat_conj, quat_mul, quat_to_mat, rotate, smoothstep

IDENTITY = (1.0, 0.0, 0.0, 0.0)
X_AXIS, Z_AXIS = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)


def _fmt(values):
    return " ".join(f"{v:.6g}" for v in values)


# Spoon (a 25 cm serving spoon, 60 g), in its own frame: a flat wooden handle along +y (gripped
# around the origin; a box, so that its broad face lies flat against the palm and resists
# rolling), a neck bending down, and an ellipsoidal bowl, whose rounded underside rocks smoothly
# over the floor as the spoon pitches (a box bowl would tip from edge to edge). The spoon is
# held tipped down by HOLD_PITCH so that its handle and the right hand clear the bowl's rim; its
# bowl is tilted back up by the same angle in the spoon frame, so that it lies level at that
# pitch. The long reach keeps the right hand outside the bowl (8 mm from the rim at the closest).
HOLD_PITCH = np.deg2rad(30.0)
HANDLE_HALF = (0.011, 0.07, 0.006)  # 2.2 cm wide, 14 cm long, 1.2 cm thick
HANDLE_CENTRE = (0.0, 0.02, 0.0)  # from 5 cm behind the grip to 9 cm in front of it
SPOON_BOWL_CENTRE = np.array([0.0, 0.175, -0.04])
SPOON_BOWL_HALF = np.array([0.02, 0.03, 0.006])  # a soup spoon: 4 cm x 6 cm, 1.2 cm deep
SPOON_BOWL_QUAT = quat_axis_angle(X_AXIS, HOLD_PITCH)
# The neck meets the bowl near its back rim, on top, so that it stays off the floor when the
# spoon pitches tip-up and the bowl's back becomes its lowest part.
NECK_IN_SPOON_BOWL = np.array([0.0, -0.022, 0.004])  # in the spoon bowl's frame
NECK_RADIUS = 0.004
HANDLE_MASS, NECK_MASS, SPOON_BOWL_MASS = 0.035, 0.01, 0.015


@dataclass(frozen=True)
class Spoon:
    """The spoon at a scale: its MJCF and the sizes the motion and the grasp need (m, spoon frame)."""
    xml: str  # MJCF of the spoon body
    handle_half: tuple  # (3,) the handle box's half sizes
    bowl_centre: np.ndarray  # (3,) the spoon bowl's centre
    bowl_half: np.ndarray  # (3,) the spoon bowl's semi-axes


def make_spoon(scale=1.0):
    """The spoon scaled uniformly by `scale`, its masses by scale**3."""
    handle_half = tuple(scale * v for v in HANDLE_HALF)
    handle_centre = tuple(scale * v for v in HANDLE_CENTRE)
    handle_end = handle_centre[1] + handle_half[1]
    bowl_centre, bowl_half = scale * SPOON_BOWL_CENTRE, scale * SPOON_BOWL_HALF
    neck_end = bowl_centre + rotate(SPOON_BOWL_QUAT, scale * NECK_IN_SPOON_BOWL)
    handle_mass, neck_mass, bowl_mass = (mass * scale ** 3 for mass in (HANDLE_MASS, NECK_MASS, SPOON_BOWL_MASS))
    xml = f"""
<mujoco><worldbody><body name="spoon">
  <geom name="spoon_handle" type="box" pos="{_fmt(handle_centre)}" size="{_fmt(handle_half)}" mass="{handle_mass}"/>
  <geom name="spoon_neck" type="capsule" fromto="0 {handle_end:.6g} 0 {_fmt(neck_end)}"
        size="{scale * NECK_RADIUS}" mass="{neck_mass}"/>
  <geom name="spoon_bowl" type="ellipsoid" pos="{_fmt(bowl_centre)}" quat="{_fmt(SPOON_BOWL_QUAT)}"
        size="{_fmt(bowl_half)}" mass="{bowl_mass}"/>
</body></worldbody></mujoco>"""
    return Spoon(xml, handle_half, bowl_centre, bowl_half)


# Bowl, in its own frame (origin at the centre of its foot, on the table): a flat cylindrical
# floor and a ring of WALL_COUNT boxes that flare outward by WALL_FLARE, like a serving bowl
# 19 cm across the rim and 6 cm tall (12 cm floor, so that the 6 cm spoon can sweep without
# meeting the walls). Each wall box's lowest edge rests on the table beside the floor, as a
# bowl's foot ring does.
FLOOR_RADIUS, FLOOR_HALF_HEIGHT = 0.06, 0.004
WALL_COUNT = 14
WALL_FLARE = np.deg2rad(30.0)  # walls lean outward by this much from vertical
WALL_BASE_RADIUS = 0.06  # wall mid-thickness meets the table at this radius (m)
WALL_HALF_THICKNESS, WALL_HALF_LENGTH = 0.003, 0.033  # slanted length 6.6 cm: 5.8 cm tall
WALL_OVERLAP = 1.1  # wall boxes this much wider than the ring's sides at the top, so that neighbours overlap
FLOOR_MASS, WALL_MASS = 0.12, 0.012  # 0.29 kg in all, a light ceramic bowl


def _wall(k, base_radius, half_length, half_thickness):
    """Centre and orientation of wall box k (local x radial, y tangential, z up the wall)."""
    angle = 2 * np.pi * k / WALL_COUNT
    quat = quat_mul(quat_axis_angle(Z_AXIS, angle), quat_axis_angle((0.0, 1.0, 0.0), WALL_FLARE))
    radial = np.array([np.cos(angle), np.sin(angle), 0.0])
    up = rotate(quat, np.array([0.0, 0.0, 1.0]))
    # The box starts at the table and is lifted so that its lowest (outer) edge is on the table.
    centre = base_radius * radial + half_length * up
    centre[2] += half_thickness * np.sin(WALL_FLARE)
    return centre, quat


@dataclass(frozen=True)
class Bowl:
    """The bowl at a scale: its MJCF and the heights and radii the motion and the left hand need (m)."""
    xml: str  # MJCF of the bowl body
    floor_top: float  # height of the floor's top above the table
    wall_top: float  # height of the rim's highest line
    rim_inner_radius: float  # radius of the rim's inner top edge, where a palm laid on the rim rests
    wall_inner_radius: float  # radius of the walls' inner face at the table (it flares out by WALL_FLARE)


def make_bowl(scale=1.0):
    """The bowl scaled uniformly by `scale` about its foot, its masses by scale**3."""
    floor_radius, floor_half_height = scale * FLOOR_RADIUS, scale * FLOOR_HALF_HEIGHT
    base_radius, half_thickness = scale * WALL_BASE_RADIUS, scale * WALL_HALF_THICKNESS
    half_length = scale * WALL_HALF_LENGTH
    top_radius = base_radius + 2 * half_length * np.sin(WALL_FLARE)
    # Wide enough that neighbouring boxes overlap even at the top, where the ring is widest.
    half_width = WALL_OVERLAP * (top_radius + half_thickness) * np.tan(np.pi / WALL_COUNT)
    walls = "\n".join(
        f'  <geom name="bowl_wall{k}" type="box" pos="{_fmt(c)}" quat="{_fmt(q)}" '
        f'size="{_fmt((half_thickness, half_width, half_length))}" mass="{WALL_MASS * scale ** 3}"/>'
        for k, (c, q) in ((k, _wall(k, base_radius, half_length, half_thickness)) for k in range(WALL_COUNT)))
    xml = f"""
<mujoco><worldbody><body name="bowl">
  <geom name="bowl_floor" type="cylinder" pos="0 0 {floor_half_height}" size="{floor_radius} {floor_half_height}"
        mass="{FLOOR_MASS * scale ** 3}"/>
{walls}
</body></worldbody></mujoco>"""
    wall_top = (_wall(0, base_radius, half_length, half_thickness)[0][2] + half_length * np.cos(WALL_FLARE)
                + half_thickness * np.sin(WALL_FLARE))
    return Bowl(xml, 2 * floor_half_height, wall_top, top_radius - half_thickness * np.cos(WALL_FLARE),
                base_radius - half_thickness / np.cos(WALL_FLARE))


BOWL_POS = np.array([0.0, -0.02, 0.0])  # resting on the table between the hands

# The handle lies across the right palm, touching it under the knuckles, so that the closed
# fingers squeeze its flat face against the palm.
PALM_HALF_THICKNESS = 0.012
# The left palm lies flat on the bowl's far (+y) rim, fingers pointing away from the bowl (world
# +y), the rim under the middle of the palm (palm x RIM_IN_PALM_X) so that the closing fingers
# hook down over the outside of the wall while the thumb closes on the inside; 0.5 mm of contact
# so that it presses. The palm reaches RIM_IN_PALM_X over the bowl: further and the spoon,
# lifting out tip-up, runs into it.
RIM_IN_PALM_X = 0.045
LEFT_PALM_QUAT = quat_axis_angle(Z_AXIS, np.pi / 2)  # palm x (fingers) -> world +y


def bowl_in_left_palm(bowl):
    """The bowl's pose in the left palm frame (7,), the palm lying on the far rim as described above."""
    palm_pos = BOWL_POS + np.array([0.0, bowl.rim_inner_radius - RIM_IN_PALM_X,
                                    bowl.wall_top + PALM_HALF_THICKNESS - 0.0005])
    conj = quat_conj(LEFT_PALM_QUAT)
    return tuple(rotate(conj, BOWL_POS - palm_pos)) + tuple(conj)


# The right thumb stays straight and lies along the handle (only its base closes). Curled, its
# tip met the handle's edge first and sank in fastest under the pre-load, which left the other
# fingers no pre-load at all: the spoon then slid 1 cm back through the grip under the floor's
# push. Straight, the fingers get 0.03 rad of pre-load and hold it to about 4 mm.
RIGHT_THUMB_CLOSE = {"rh_thumb_mcp": 0.0, "rh_thumb_ip": 0.0}

DURATION = 6.8
PRESS_DEPTH = 0.001  # the spoon's lowest point this far into the floor while scooping (m)
HOVER = 0.012  # lowest point above the floor before coming down for a scoop (m)
LIFT = 0.032  # lowest point above the floor when lifted out after a scoop (m)
TIP_DOWN, TIP_UP = np.deg2rad(-10.0), np.deg2rad(15.0)  # scoop pitch at the start and end of a sweep
# y of the floor contact along a sweep, from the bowl centre (m): the spoon's bowl keeps 3 mm
# off the walls at both ends (the default spoon and bowl; `sweep_ends` moves them for a variant).
SWEEP_START, SWEEP_END = -0.014, 0.013
SWEEP_BOW = 0.008  # the sweep curves sideways (x) by this much in its middle (m)
LIFT_BACK = 0.032  # the spoon drifts back (-y) while lifting out, away from the left palm (m)
SCOOP_X = (-0.008, 0.004, -0.002)  # x of each scoop's path, from the bowl centre (m)
# Key frames of each scoop, relative to its start: lowered, swept, lifted; then moved back
# (next start). Segments between key frames are eased in and out.
LOWER_S, SWEEP_S, LIFT_S, RETURN_S = 0.35, 0.85, 0.6, 0.5
FIRST_LOWER_AT = 0.25  # hold still a moment, then come down: contact at 0.55 s (before 0.8 s)


def _key_frames(sweep_start, sweep_end):
    """Rows (time, floor-contact x, y, lowest-point height above the floor, scoop pitch)."""
    rows = [(0.0, SCOOP_X[0], sweep_start, HOVER, TIP_DOWN)]
    t = FIRST_LOWER_AT
    rows.append((t, SCOOP_X[0], sweep_start, HOVER, TIP_DOWN))
    for k, x in enumerate(SCOOP_X):
        if k > 0:  # move back over the next start, tip down again
            t += RETURN_S
            rows.append((t, x, sweep_start, HOVER, TIP_DOWN))
        t += LOWER_S
        rows.append((t, x, sweep_start, -PRESS_DEPTH, TIP_DOWN))
        t += SWEEP_S
        rows.append((t, x, sweep_end, -PRESS_DEPTH, TIP_UP))
        t += LIFT_S
        rows.append((t, x, sweep_end - LIFT_BACK, LIFT, TIP_UP))
    rows.append((DURATION, *rows[-1][1:]))
    return np.array(rows)


def _lowest_point(pitch, bowl_half):
    """Offset (K, 3) from the spoon bowl's centre to its lowest point, for the bowl (semi-axes
    bowl_half) pitched by `pitch` about world x: the support point of the ellipsoid in direction -z."""
    down = np.stack([np.zeros_like(pitch), -np.sin(pitch), -np.cos(pitch)], -1)  # -z in the bowl frame
    a2 = bowl_half ** 2
    local = a2 * down / np.sqrt((a2 * down ** 2).sum(-1, keepdims=True))
    return rotate(quat_axis_angle(X_AXIS, pitch), local)


def _touching_wall_y(side, pitch, spoon, bowl):
    """The floor-contact y (from the bowl centre) at which the spoon's bowl, pressed into the floor at
    `pitch`, touches the wall on side (+1: +y, -1: -y), the wall a plane flaring out by WALL_FLARE."""
    normal = np.array([0.0, side * np.cos(WALL_FLARE), -np.sin(WALL_FLARE)])  # out through the wall
    pitched = quat_to_mat(quat_axis_angle(X_AXIS, pitch))
    reach = np.sqrt(normal @ pitched @ np.diag(spoon.bowl_half ** 2) @ pitched.T @ normal)  # ellipsoid support
    low = _lowest_point(np.array([pitch]), spoon.bowl_half)[0]
    centre_z = bowl.floor_top - PRESS_DEPTH - low[2]  # the spoon bowl's centre height, pressed into the floor
    # Touching: normal . (0, y - low_y, centre_z) + reach = the wall plane's distance along the normal.
    return low[1] + (bowl.wall_inner_radius * np.cos(WALL_FLARE) - reach - normal[2] * centre_z) / normal[1]


def sweep_ends(spoon, bowl):
    """Floor-contact y of a sweep's start and end (from the bowl centre, m): SWEEP_START and SWEEP_END
    moved as far as the y where the spoon's bowl touches each wall moves from the default spoon and
    bowl's, so that each end keeps its clearance. ValueError when no sweep is left."""
    ends = []
    for side, pitch, default_end in ((-1, TIP_DOWN, SWEEP_START), (1, TIP_UP, SWEEP_END)):
        ends.append(default_end + (_touching_wall_y(side, pitch, spoon, bowl)
                                   - _touching_wall_y(side, pitch, DEFAULT_SPOON, DEFAULT_BOWL)))
    if ends[1] <= ends[0]:
        raise ValueError(f"the spoon's bowl ({100 * 2 * spoon.bowl_half[1]:.1f} cm long) leaves no room to sweep "
                         f"on the bowl's floor ({100 * 2 * bowl.wall_inner_radius:.1f} cm across at the foot)")
    return tuple(ends)


def scoop_motion(spoon, bowl, sweep):
    """motion(t) for the spoon and the bowl, the sweeps from sweep[0] to sweep[1] (floor-contact y)."""
    keys = _key_frames(*sweep)

    def motion(t):
        """Times (K,) in seconds -> tool and object world poses (K, 7)."""
        seg = np.clip(np.searchsorted(keys[:, 0], t, side="right") - 1, 0, len(keys) - 2)
        u = smoothstep((t - keys[seg, 0]) / (keys[seg + 1, 0] - keys[seg, 0]))[:, None]
        x, y, height, pitch = (keys[seg, 1:] + u * (keys[seg + 1, 1:] - keys[seg, 1:])).T
        # The sweep bows sideways: an arc through the start and end points of each sweep.
        sweeping = (keys[seg, 3] < 0) & (keys[seg + 1, 3] < 0)
        x = x + np.where(sweeping, SWEEP_BOW * np.sin(np.pi * u[:, 0]), 0.0)
        # Place the spoon's bowl so that its lowest point is at the planned floor contact.
        contact = BOWL_POS + np.stack([x, y, bowl.floor_top + height], -1)
        bowl_centre = contact - _lowest_point(pitch, spoon.bowl_half)
        quat = quat_axis_angle(X_AXIS, pitch - HOLD_PITCH)
        tool = np.concatenate([bowl_centre - rotate(quat, np.broadcast_to(spoon.bowl_centre, bowl_centre.shape)),
                               quat], -1)
        bowl_pose = np.tile(np.concatenate([BOWL_POS, IDENTITY]), (len(t), 1))
        return {"tool_pose": tool, "object_pose": bowl_pose}

    return motion


DEFAULT_SPOON, DEFAULT_BOWL = make_spoon(), make_bowl()


def variant(tool_scale=1.0, object_scale=1.0):
    """scoop_bowl with the spoon scaled by tool_scale and the bowl by object_scale (see the module
    docstring); at 1, 1 the task itself."""
    spoon, bowl = make_spoon(tool_scale), make_bowl(object_scale)
    return Task(
        name="scoop_bowl",
        description="spoon in the right hand scoops inside a bowl steadied on the table by the left hand",
        tool_xml=spoon.xml, object_xml=bowl.xml, tool_name="spoon", object_name="bowl", duration=DURATION,
        tool_in_palm=(0.075, 0.0, -(PALM_HALF_THICKNESS + spoon.handle_half[2]) - 0.0002) + IDENTITY,
        object_in_palm=bowl_in_left_palm(bowl), motion=scoop_motion(spoon, bowl, sweep_ends(spoon, bowl)),
        # Shadow's MLP learns nothing from frame 0 at 1; at 0.75 its curve reaches 0.75 at half the budget
        # (the demonstration replay still fails, 1.7 s); at 0.5 the replay succeeds 0.44 (docs/hands.md).
        hand_error_scale={"shadow": 0.75},
        # Inspire's grasp at contact alone keeps the spoon in 10 of 16 replays without errors (lost contact);
        # with 0.5 of the clean pre-load in 16 of 16 (0.375: 15), and with the errors it fails after 0.80 s
        # (docs/hands.md).
        hand_preload_share={"inspire": 0.5},
        # Where the hand holds the parts, for hands whose grip at ArtiMANO's place does not follow the clean
        # motion (docs/hands.md, "Which hand x task is a benchmark"). Inspire: its coupled fingers touch the
        # handle with their first links only and the spoon turns out (clean replay 0.00); 2.15 cm nearer the
        # wrist and 5 mm off the palm their tips close on it (1.00; 1.00 from 2.1 to 2.25 cm). Allegro: its
        # right index runs into the bowl in the first sweep (0.00); 2.5 cm further back along the handle and
        # 5 mm off the palm the right hand keeps the spoon, and with its left palm 1 cm further along the rim
        # the perturbed starts keep the bowl (1.00; 1.00 from 2 to 3 cm and from 0.75 to 1.5 cm).
        hand_grip_shift={"inspire": {"rh": (-0.0215, 0.0, -0.005)},
                         "allegro": {"rh": (0.0, 0.025, -0.005), "lh": (-0.01, 0.0, 0.0)}},
        close=RIGHT_THUMB_CLOSE,
    )


TASK = variant()
