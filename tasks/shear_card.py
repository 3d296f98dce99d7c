"""shear_card (zero-shot variant of shear_paper, OakInk2 e1fa6@0): the same snips along the edge
of a sheet held flat by the left hand, with larger spring scissors (longer, taller blades and a
thicker handle) and a 1.6 mm card instead of 0.8 mm paper. The closed hinge angle follows from
the card's thickness (the upper blade stops on the card's top face).

It evaluates the policy trained on shear_paper (zero_shot_of); the motion and grasp recipe are
shear_paper's `make_task`.
"""
from tasks.shear_paper import make_task

HANDLE_HALF_THICKNESS = 0.009  # 1 mm thicker than shear_paper's handle
BLADE_HALF = (0.0009, 0.036, 0.0045)  # blades 12 mm longer and 1 mm taller
SCISSORS_MASS = 0.075  # kg, heavier with the size
CARD_HALF = (0.07, 0.10, 0.0008)  # 1.6 mm card
CARD_MASS = 0.012

TASK = make_task("shear_card", "larger spring scissors in the right hand snip along card held by the left hand",
                 handle_half_thickness=HANDLE_HALF_THICKNESS, blade_half=BLADE_HALF, scissors_mass=SCISSORS_MASS,
                 sheet_half=CARD_HALF, sheet_mass=CARD_MASS, zero_shot_of="shear_paper")
