"""The zero-action replay report for task authors, and the same facts for a trained policy.

    python -m tools.replay TASK [--hand HAND] [--save F]    # a reference replayed with zero actions
    python -m tools.replay cut_bread --variant tool_scale=0.8,object_scale=1.25   # ... of a variant (docs/tasks.md)
    python -m tools.replay --checkpoint RUN/checkpoint.pt    # a policy beside the replay, same starts
    python -m tools.replay cut_apple --checkpoint RUN/checkpoint.pt   # ... on another task (zero-shot)
    python -m tools.replay --floors --hands shadow,allegro --tasks cut_bread   # is each hand x task a benchmark?
    python -m tools.replay --floors --hands artimano --tasks cut_bread --sweep  # ... each variant of the sweep

Builds a task's reference, replays it with zero actions from perturbed frame 0 and from random
start frames in the batched env, and prints what a task author checks: penetration, contact
timing, replay success, tool error and failure causes. With --checkpoint it rolls out the policy's
mean actions and the zero-action replay from the same perturbed frame-0 starts and prints how long
each holds on and why its episodes end. Tooling: it uses env.py, ppo.py and tasks/, and nothing
imports it.
"""

import argparse

import numpy as np
import torch

import ppo
import tasks
from tools import evaluate
from env import HANDS, SIDES, Env

# A hand x task is a benchmark when, from perturbed frame 0, the clean reference's zero-action replay
# follows the motion (the grasp holds the part), and the demonstration's fails, but not at once.
FLOOR_CLEAN_SR = 0.9  # the clean replay's SR at least this
FLOOR_DEMONSTRATION_SR = 0.10  # the demonstration replay's SR at most this
FLOOR_DEMONSTRATION_S = 0.3  # the demonstration replay's mean episode at least this long (s): not the first check
TIP_JUMP = 0.02  # m: a fingertip's reference moving more than this in one frame (1.2 m/s) is a jump no finger follows


@torch.no_grad()
def rollout_facts(env, act, observe=None):
    """First episode of each env from env.reset(), actions act(obs) -> (B, A): success, length,
    tool error, tool-object contact and the failure causes of the episodes that ended early.
    observe(obs, alive), if given, sees each observation acted on and which envs are in their first episode."""
    K, B = env.num_frames, env.num_envs
    tool, obj = env.num_links, env.num_links + 1
    touching = np.zeros((K, B), bool)  # tool-object contact per step, until the first reset
    part_err = np.full((K, B), np.nan)
    alive, succeeded, part_err_cm = np.ones(B, bool), np.zeros(B, bool), np.zeros(B)
    length, causes = np.full(B, K - 1), {}
    obs = env.reset()
    for k in range(1, K):
        if observe is not None:
            observe(obs, alive)
        obs, _, terminated, truncated, info = env.step(act(obs))
        final = info.get("final_obs", obs)  # the state before finished envs were reset
        touching[k] = final["contact"][:, tool, obj].numpy() & alive
        tool_pos = final["pos"][:, tool].numpy()
        part_err[k] = np.where(alive, np.linalg.norm(tool_pos - env.ref_part_pose[k, 0, :3], axis=-1), np.nan)
        succeeded |= truncated.numpy() & alive
        ended = (terminated | truncated).numpy() & alive
        for name, flags in info["failure_causes"].items():
            causes[name] = causes.get(name, 0) + int((flags & ended & terminated.numpy()).sum())
        if "episode" in info:  # E_t of each first episode: tool and object position error over its frames
            ids, first = info["episode"]["env_ids"], ended[info["episode"]["env_ids"]]
            part_err_cm[ids[first]] = info["episode"]["E_t"][first]
        length[ended] = k
        alive &= ~ended
        if not alive.any():
            break
    contact_frames = np.nonzero(touching.any(1))[0]
    return {
        "success_frame0_perturbed": float(succeeded.mean()),
        "mean_length_s": float(length.mean() / tasks.FPS), "E_t_cm": float(part_err_cm.mean()),
        "first_contact_s": float(contact_frames[0] / tasks.FPS) if len(contact_frames) else None,
        "contact_share": float(touching[1:].sum() / max(1, (~np.isnan(part_err[1:])).sum())),
        "tool_err_cm_at_1s_2s": [_mean_cm(part_err[min(int(s * tasks.FPS), K - 1)]) for s in (1, 2)],
        "failure_causes": {k: v for k, v in causes.items() if v}, "diverged": env.diverged_total,
    }


def _mean_cm(errors):
    """Mean (cm) of the errors (m) of the episodes still running; None when none is."""
    return float(np.nanmean(errors)) * 100 if np.isfinite(errors).any() else None


def zero_actions(env):
    """act(obs) of the zero-action replay: the reference itself, one (B, A) array for every step."""
    zeros = np.zeros((env.num_envs, env.num_actions))
    return lambda obs: zeros


def replay_report(task, hand="artimano", reference="demonstration", episodes=32):
    """Build the reference of task (a name, a tasks.Task such as a variant, or a reference .npz) and replay
    it with zero actions, one episode per env, from perturbed frame 0 (start_perturbation) and from random
    start frames; returns a dict of facts."""
    env = Env(task, hand, num_envs=episodes, random_start=False, nthread=1, reference=reference, start_perturbation=True)
    ref = env.ref
    in_contact = ref["part_dist"] <= 0
    facts = {"replay_" + k: v for k, v in rollout_facts(env, zero_actions(env)).items()}
    step_mm, tip, at_s, jumps, first_s = largest_tip_step(ref, [f"{s}_{f}" for s in SIDES for f in env.fingers])
    return {
        "task": env.task.name, "reference": env.reference, "frames": env.num_frames, **tasks.penetration_report(ref),
        "preload": ref["preload"],
        "reference_contact_s": float(in_contact.sum() / tasks.FPS),
        "reference_first_contact_s": float(np.argmax(in_contact) / tasks.FPS) if in_contact.any() else None,
        "reference_largest_tip_step": f"{step_mm:.1f} mm ({tip}, at {at_s:.2f} s)",
        "reference_tip_jumps": f"{jumps} frames move a fingertip over {1000 * TIP_JUMP:.0f} mm"
                               + (f", the first at {first_s:.2f} s" if jumps else ""),
        "replay_success_random_start": replay_success(task, hand, reference, episodes), **facts,
    }


def largest_tip_step(ref, tip_names):
    """The largest move of one fingertip's reference between two consecutive frames: (mm, the tip's name
    of tip_names (2D,), the time it ends at in s), and how many frames move a tip more than TIP_JUMP
    with the time the first of them ends at (None if none). A finger moved out of a part in a single
    frame (a retargeted hand's longer finger in the other part's path) moves it by centimetres, faster
    than the finger's PD can follow, and the zero-action replay then fails on that fingertip."""
    step = np.linalg.norm(np.diff(ref["tip_pos"], axis=0), axis=-1)   # (K - 1, 2D) m
    k, tip = np.unravel_index(np.argmax(step), step.shape)
    jumps = np.nonzero(step.max(1) > TIP_JUMP)[0]
    first = (jumps[0] + 1) / tasks.FPS if len(jumps) else None
    return 1000 * float(step[k, tip]), tip_names[tip], (k + 1) / tasks.FPS, len(jumps), first


def checkpoint_report(path, episodes=64, seed=1234, task="", variant=""):
    """A checkpoint's policy (mean actions) and the zero-action replay, each from the same perturbed
    frame-0 starts (the env seed of tools.evaluate), on its own task or on `task` (zero-shot, as
    `ppo.py --eval CKPT --task T`), or on a variant of it; returns {"policy": facts, "replay": facts}.
    The policy's facts also say which of its normalised inputs sit at the normaliser's clip (the input,
    not the physics, failing on a new part or capture)."""
    cli = ppo.Args(eval=path, threads=1, task=task or ppo.Args.task, variant=variant)
    policy, args, _ = evaluate.load_for_eval(path, cli, explicit=("task",) if task else ())
    out = {}
    for who in ("policy", "replay"):
        env = ppo.open_env(args, num_envs=episodes, seed=seed, random_start=False, start_perturbation=True)
        if who == "policy":
            clip = evaluate.ClipShare(policy, env)
            out[who] = rollout_facts(env, lambda obs: policy(obs)[0].clamp(-1, 1), observe=clip)
            out[who].update(inputs_at_clip=clip.share(), most_at_clip=clip.most())
        else:
            out[who] = rollout_facts(env, zero_actions(env))
    return out


def replay_success(task, hand, reference, episodes, seed=1234):
    """Share of zero-action replay episodes, one per env from random start frames, that succeed."""
    env = Env(task, hand, num_envs=episodes, seed=seed, random_start=True, nthread=1, reference=reference)
    env.reset()
    success = {}
    while len(success) < episodes:
        episode = env.step(np.zeros((episodes, env.num_actions)))[4].get("episode", {"env_ids": []})
        for i, ok in zip(episode["env_ids"], episode.get("success", [])):
            success.setdefault(int(i), ok)
    return float(np.mean(list(success.values())))


def floors(task, hand, episodes=16, nthread=1):
    """Zero-action replay facts of the clean and the demonstration reference from perturbed frame 0,
    {recipe: facts}, and whether they make a benchmark; {"error": line} if a reference cannot be built.
    nthread: MuJoCo's stepping threads (the same facts with any number)."""
    out = {}
    try:
        for recipe in tasks.RECIPES:
            env = Env(task, hand, num_envs=episodes, random_start=False, nthread=nthread, reference=recipe,
                      start_perturbation=True)
            out[recipe] = rollout_facts(env, zero_actions(env))
    except tasks.ReferenceBuildError as e:
        return {"error": str(e)}
    clean, demo = out["clean"], out["demonstration"]
    out["benchmark"] = (clean["success_frame0_perturbed"] >= FLOOR_CLEAN_SR and demo["mean_length_s"] >= FLOOR_DEMONSTRATION_S
                        and demo["success_frame0_perturbed"] <= FLOOR_DEMONSTRATION_SR)
    return out


def floors_markdown(hand_names, task_names, episodes=16):
    """The floors table, Markdown lines yielded as each row is measured: per hand x task (a variant's
    name 'task@parameters' included) the clean and demonstration replays' SR and mean episode length
    from perturbed frame 0, their failure causes, and whether it is a benchmark."""
    yield (f"| hand | task | clean SR (>= {FLOOR_CLEAN_SR}) | demonstration SR (<= {FLOOR_DEMONSTRATION_SR}) | "
           f"demonstration mean length s (>= {FLOOR_DEMONSTRATION_S}) | clean / demonstration failures | benchmark |")
    yield "|---|---|---|---|---|---|---|"
    for hand in hand_names:
        for name in task_names:
            f = floors(name, hand, episodes)
            if "error" in f:
                yield f"| {hand} | {name} | - | - | - | does not build: {f['error']} | no |"
                continue
            clean, demo = f["clean"], f["demonstration"]
            causes = " / ".join(", ".join(f"{k} {v}" for k, v in r["failure_causes"].items()) or "-" for r in (clean, demo))
            yield (f"| {hand} | {name} | {clean['success_frame0_perturbed']:.2f} | {demo['success_frame0_perturbed']:.2f} | "
                   f"{demo['mean_length_s']:.2f} | {causes} | {'yes' if f['benchmark'] else 'no'} |")


def main(argv=None):
    """The command line of `python -m tools.replay TASK`."""
    parser = argparse.ArgumentParser(description="Build a task's reference, replay it with zero actions, report.")
    parser.add_argument("task", nargs="?", default="", help=f"a task ({', '.join(tasks.names())}) or a reference .npz")
    parser.add_argument("--variant", action="append", default=[], help="the task at other geometry or with another "
                        "capture's errors, e.g. tool_scale=0.8,object_scale=1.25,error_seed=1 (docs/tasks.md); "
                        "with --floors repeat it for more rows")
    parser.add_argument("--hand", default="artimano", help=f"hand model ({', '.join(HANDS)})")
    parser.add_argument("--reference", default="demonstration", help=f"reference recipe ({', '.join(tasks.RECIPES)})")
    parser.add_argument("--episodes", type=int, default=32, help="replay episodes from each kind of start")
    parser.add_argument("--save", default="", help="also write the reference to this .npz (the file schema)")
    parser.add_argument("--checkpoint", default="", help="report this checkpoint's policy beside the replay instead (its hand and reference; on TASK if given)")
    parser.add_argument("--floors", action="store_true", help="the floors table of --hands x --tasks (is each a benchmark?)")
    parser.add_argument("--hands", default="shadow,allegro,inspire", help="hands of --floors, comma-separated")
    parser.add_argument("--tasks", default="cut_bread,scoop_bowl", help="tasks of --floors, comma-separated")
    parser.add_argument("--sweep", action="store_true", help="with --floors: also every variant of each task's "
                        "graded sweep (tasks.sweep: scales 0.7 to 1.4, error seeds 1 to 3)")
    cli = parser.parse_args(argv)
    if not cli.task and not cli.checkpoint and not cli.floors:
        parser.error("give a TASK, --checkpoint RUN/checkpoint.pt or --floors")
    if cli.variant and cli.task.endswith(".npz"):
        parser.exit(2, f"error: --variant needs a task name, not a reference file ({cli.task})\n")
    if len(cli.variant) > 1 and not cli.floors:
        parser.exit(2, "error: one --variant per report (repeat it only with --floors)\n")
    if cli.sweep and not cli.floors:
        parser.exit(2, "error: --sweep is a --floors option\n")
    variant = cli.variant[0] if cli.variant else ""
    try:
        if cli.floors:
            hand_names, task_names = cli.hands.split(","), cli.tasks.split(",")
            for value, valid, kind in [(h, HANDS, "hand") for h in hand_names] + [(t, tasks.names(), "task") for t in task_names]:
                if value not in valid:
                    parser.error(f"unknown {kind} '{value}'; valid: {', '.join(valid)}")
            rows = [tasks.variant_name(t, v) for t in task_names
                    for v in ["", *cli.variant, *(tasks.sweep(t) if cli.sweep else [])]]
            for name in rows:   # every variant checked (ValueError, one line) before the first row is measured
                tasks.get(name)
            for line in floors_markdown(hand_names, rows, cli.episodes):
                print(line, flush=True)
            return
        if cli.checkpoint:
            report = checkpoint_report(cli.checkpoint, cli.episodes, task=cli.task, variant=variant)
            shown = {"inputs_at_clip": lambda v: f"{v * 100:.2f} %",   # shares as percentages, named
                     "most_at_clip": lambda v: ", ".join(f"{k} {x * 100:.1f} %" for k, x in v.items()) or "none"}
            for key in report["policy"]:
                value = shown.get(key, lambda v: v)(report["policy"][key])
                print(f"{key:32s} policy {value}  |  replay {report['replay'].get(key, '-')}")
            return
        task = tasks.get(cli.task, variant) if variant else cli.task
        for key, value in replay_report(task, cli.hand, cli.reference, cli.episodes).items():
            print(f"{key:32s} {value}")
        if cli.save:
            task = tasks.get(task) if isinstance(task, str) else task
            tasks.save_reference_file(cli.save, task, cli.hand, tasks.load_reference(task, cli.hand, cli.reference))
            print(f"reference written to {cli.save}")
    except (ValueError, ppo.UsageError, tasks.ReferenceBuildError) as e:
        parser.exit(2, f"error: {e}\n")


if __name__ == "__main__":
    main()
