"""Retargeting: fit one hand's fingertips to another hand's, by inverse kinematics on MuJoCo.

    pairs, rows = matched_fingertips(hj, "rh")         # which source fingertip each robot tip tracks
    q = fit_fingertips(model, data, hj, sites, targets, q)   # from q and from RETARGET_RESTARTS: the closest

Data flow: the source hand's fingertip positions (ArtiMANO's, rows of a reference's `tip_pos`)
become targets for this hand's `{side}_{finger}_tip` sites; damped least squares with MuJoCo's
site Jacobians moves the finger joints (coupled joints folded into their leaders, the wrist
where q puts it) until the tips reach them. tasks/_reference.py drives this per task: it places
the scene, calls the fit, then closes the grasp in simulation from the fitted angles.
"""
import mujoco
import numpy as np

from hands import FINGERS, SIDES

RETARGET_ITERATIONS = 60  # damped least-squares iterations of the fingertip fit
RETARGET_DAMPING = 1e-4  # lambda^2 of the damped least squares (m^2)
RETARGET_RESTARTS = (0.25, 0.5, 0.75)  # the fit also starts at these fractions of each finger joint's range
MERGED_FINGERS = {"ring": ("ring", "pinky")}  # without a little finger, the ring tip tracks both (ManipTrans)


def matched_fingertips(hj, side):
    """(robot finger, source finger) pairs to match, and each pair's row in a five-finger
    source's tip_pos frame (rh thumb..pinky, then lh thumb..pinky)."""
    merge = "pinky" not in hj.fingers
    pairs = [(f, s) for f in hj.fingers for s in (MERGED_FINGERS.get(f, (f,)) if merge else (f,))]
    return pairs, [SIDES.index(side) * len(FINGERS) + FINGERS.index(s) for _, s in pairs]


def fit_fingertips(model, data, hj, sites, targets, q):
    """Finger joints q (J,) (the wrist entries stay) whose tip sites (M site ids) come nearest the
    targets (M, 3) in the world frame: damped least squares from q and, as a fit from one start can
    stall in a local minimum (Shadow's thumb on scoop_bowl), from RETARGET_RESTARTS; the fit
    with the smallest summed tip distance. Uses data's other joints as they are (the scene)."""
    fits = []
    for start in [q] + [_at_range_fraction(hj, q, f) for f in RETARGET_RESTARTS]:
        fitted = _damped_least_squares(model, data, hj, sites, targets, start.copy())
        data.qpos[hj.qpos] = fitted
        hj.couple(data.qpos)
        mujoco.mj_kinematics(model, data)
        fits.append((float(np.linalg.norm(data.site_xpos[sites] - targets, axis=1).sum()), len(fits), fitted))
    return min(fits)[2]


def _at_range_fraction(hj, q, fraction):
    """q (J,) with every finger joint at `fraction` of its range (the wrist entries stay)."""
    q = q.copy()
    q[hj.finger] = hj.lower[hj.finger] + fraction * (hj.upper[hj.finger] - hj.lower[hj.finger])
    return q


def _damped_least_squares(model, data, hj, sites, targets, q, iterations=RETARGET_ITERATIONS):
    """RETARGET_ITERATIONS steps of damped least squares on q's finger joints towards the targets; returns q."""
    fold = [(int(np.nonzero(hj.dof[hj.finger] == lead)[0][0]), int(fol), c[1])
            for lead, fol, c in zip(hj.leader_dof, hj.follower_dof, hj.coupling)]
    jac_p = np.zeros((3, model.nv))
    for _ in range(iterations):
        data.qpos[hj.qpos] = q
        hj.couple(data.qpos)
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        residual, jac = [], []
        for site, target in zip(sites, targets):
            mujoco.mj_jacSite(model, data, jac_p, None, site)
            residual.append(target - data.site_xpos[site])
            jac.append(jac_p.copy())
        full = np.concatenate(jac)  # (3M, nv)
        jac_fingers = full[:, hj.dof[hj.finger]]
        for col, follower, coef in fold:  # a coupled joint moves with its leader
            jac_fingers[:, col] += coef * full[:, follower]
        r = np.concatenate(residual)
        step = jac_fingers.T @ np.linalg.solve(jac_fingers @ jac_fingers.T + RETARGET_DAMPING * np.eye(len(r)), r)
        q[hj.finger] = np.clip(q[hj.finger] + step, hj.lower[hj.finger], hj.upper[hj.finger])
    return q
