"""pour_cup (zero-shot variant of pour_mug, paper section V-C): the same pour into the same target
mug, steadied by the left hand, with a taller and narrower cup in the right hand.

The cup is 6.4 cm across and 13 cm tall (pour_mug's mug: 8 cm and 11.5 cm) and carries the same
handle, so the right fist holds it the same way; its lip, and so the point that rests on the
target's rim, sits higher above the fist and nearer the cup's axis. The motion is pour_mug's,
built for the cup's radius and height by the same builder so that the two stay in step: hover
2 cm off the rim, touch it at 0.55 s, pivot on it from 40 to 85 deg and back, back off (6 s).
A policy trained on pour_mug is evaluated here without further training.
"""
from tasks import Task
from tasks.pour_mug import (DURATION, MUG_BAR_FACING, MUG_HANDLE_AZIMUTH, OBJECT_IN_PALM, OBJECT_XML,
                            grasp_in_palm, make_pour_motion, mug_xml)

# Cup: narrower and taller than pour_mug's mug, about as heavy (walls 55 g, bottom 12 g, handle
# 15 g), handle at the same azimuth so that the fist grasp and the pouring side match.
CUP_RADIUS, CUP_HEIGHT = 0.032, 0.13
CUP_WALL_MASS, CUP_BOTTOM_MASS, CUP_HANDLE_MASS = 0.055, 0.012, 0.015
TOOL_XML = mug_xml("cup", CUP_RADIUS, CUP_HEIGHT, CUP_WALL_MASS, CUP_BOTTOM_MASS, CUP_HANDLE_MASS,
                   MUG_HANDLE_AZIMUTH, MUG_BAR_FACING)

TASK = Task(
    name="pour_cup",
    description="zero-shot pour_mug: right hand pours from a tall narrow cup into a mug steadied by the left hand",
    tool_xml=TOOL_XML, object_xml=OBJECT_XML, tool_name="cup", object_name="target_mug",
    duration=DURATION, tool_in_palm=grasp_in_palm(CUP_RADIUS), object_in_palm=OBJECT_IN_PALM,
    motion=make_pour_motion(CUP_RADIUS, CUP_HEIGHT), zero_shot_of="pour_mug",
)
