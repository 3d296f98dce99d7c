"""Watch a checkpoint's policy in the MuJoCo viewer (mean actions, from perturbed frame 0 of env 0):

    python ppo.py --play runs/spread_bread_artimano_physgraph_s0/checkpoint.pt   # runs this module
    python -m tools.play --play runs/spread_bread_artimano_physgraph_s0/checkpoint.pt

Needs a display. Its flags are ppo.py's (--task for a zero-shot variant, --device, --threads); it
prints one line and exits 2 on bad input, as ppo.py does.
"""
import os
import sys
import time

import mujoco
import mujoco.viewer
import torch

import ppo
import tasks
from tools.evaluate import checkpoint_flags, load_for_eval


def play(path, args, explicit=()):
    if not os.environ.get("DISPLAY") and sys.platform.startswith("linux"):
        raise ppo.UsageError("--play needs a display (no DISPLAY is set); use --eval for numbers instead")
    policy, saved, _ = load_for_eval(path, args, explicit)
    env = ppo.open_env(saved, num_envs=1, random_start=False)
    obs = env.reset()
    shown = env.data(0)  # the viewer's copy of env 0
    with mujoco.viewer.launch_passive(env.model, shown) as viewer:
        while viewer.is_running():
            with torch.no_grad():
                action = policy(obs)[0].clamp(-1, 1)
            obs = env.step(action)[0]
            shown.qpos[:] = env.data(0).qpos
            mujoco.mj_forward(env.model, shown)
            viewer.sync()
            time.sleep(1 / tasks.FPS)


def main(argv=None):
    try:
        args, explicit = checkpoint_flags(argv, "play", "usage: python -m tools.play --play CHECKPOINT [ppo.py flags]")
        play(args.play, args, explicit)
    except ppo.UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
