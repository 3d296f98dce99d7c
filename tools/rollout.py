"""A rollout a person can watch: an animated PNG of a trained policy (mean actions) beside the
zero-action replay, both from the evaluation's perturbed frame 0 (the report's episode, env seed
1234), side by side; an episode that ends early holds its last frame, framed in red.

    MUJOCO_GL=egl python -m tools.rollout runs/spread_bread_artimano_physgraph_s0/checkpoint.pt --out docs/rollout.png
"""
import argparse
import sys

import env as envlib  # noqa: F401  first: it chooses mujoco's OpenGL backend before mujoco is imported
import numpy as np

import ppo
import tasks
from tools.draw import apng_bytes
from tools.evaluate import ReplayPolicy, load_for_eval
from tools.report import gl_unavailable, mean_action_episode

ROLLOUT_SIZE = (150, 200)      # px (height, width) of each of the two pictures
ROLLOUT_EVERY = 5              # control steps per animation frame (60 Hz control: 12 frames per second)
ROLLOUT_VIEW = (210.0, -25.0, 1.1)   # azimuth, elevation (deg), framing: the right hand's grasp and the part it moves
ROLLOUT_GAP = 6                # px of white between the two pictures
ROLLOUT_TOLERANCE = 8          # per-channel change below which a pixel is kept from the frame before (APNG size)
ENDED_BORDER = 4               # px of the red frame around an episode that ended early
ENDED_RGB = (214, 39, 40)


def hold_and_mark(episode, steps):
    """The episode's frames at `steps`, (F, h, w, 3): after an early end its last frame, in red."""
    frames, end = episode["frames"], episode["end"]
    last, out = max(frames), []
    for step in steps:
        if step in frames:
            out.append(frames[step])
            continue
        held = frames[last].copy()
        if end["cause"]:
            b = ENDED_BORDER
            held[:b], held[-b:], held[:, :b], held[:, -b:] = ENDED_RGB, ENDED_RGB, ENDED_RGB, ENDED_RGB
        out.append(held)
    return np.stack(out)


def rollout_png(checkpoint, every=ROLLOUT_EVERY, size=ROLLOUT_SIZE):
    """The APNG bytes, and one line on how each episode ended."""
    policy, args, _ = load_for_eval(checkpoint, ppo.Args())
    episodes = {who: mean_action_episode(acting, args, every=every, size=size, view=ROLLOUT_VIEW)
                for who, acting in ((args.policy, policy), ("zero-action replay", ReplayPolicy(policy.log_std)))}
    reason = next((e["renderer"] for e in episodes.values() if e["renderer"]), None)
    if reason:
        raise ppo.UsageError(f"no frames: {reason}")
    steps = sorted({s for e in episodes.values() for s in e["frames"]})
    left, right = (hold_and_mark(e, steps) for e in episodes.values())
    gap = np.full((len(steps), size[0], ROLLOUT_GAP, 3), 255, np.uint8)
    ends = "; ".join(f"{label}: " + (f"failed at {e['end']['step'] / tasks.FPS:.2f} s ({e['end']['cause']})"
                                     if e["end"]["cause"] else "reached the end of the reference")
                     for label, e in episodes.items())
    return apng_bytes(np.concatenate([left, gap, right], 2), 1000 * every / tasks.FPS, ROLLOUT_TOLERANCE), f"{args.task}: {ends}"


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m tools.rollout", description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", help="a run's checkpoint.pt")
    parser.add_argument("--out", default="rollout.png", help="the animated PNG to write")
    parser.add_argument("--every", type=int, default=ROLLOUT_EVERY, help="control steps per animation frame")
    args = parser.parse_args(argv)
    reason = gl_unavailable()
    if reason or args.every < 1:
        print(f"error: {reason or '--every must be 1 or more'}", file=sys.stderr)
        return 2
    try:
        png, ends = rollout_png(args.checkpoint, args.every)
    except ppo.UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    with open(args.out, "wb") as f:
        f.write(png)
    print(f"{args.out}: {len(png) / 1e6:.1f} MB; {ends}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
