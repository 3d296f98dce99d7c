"""The evaluation of a trained policy: SR, E_t, E_r, E_j, E_ft beside the zero-action replay, and
the learning curve of a run from its snapshot checkpoints.

    python -m tools.evaluate RUN_DIR [--device cpu]     # evaluation.json/.md and curve.csv (ppo.py runs it)
    python -m tools.evaluate --eval RUN/checkpoint.pt   # the table only (also `python ppo.py --eval ...`)

Flags are ppo.py's (--eval-episodes, --task for a zero-shot variant, --variant, --device, --threads). Every
evaluation steps envs of its own with a fixed seed: the policy's mean (or sampled) actions from
perturbed frame 0 and from random start frames, one episode per env.
"""
import csv
import dataclasses
import io
import json
import math
import os
import sys

import numpy as np
import torch
import torch.nn as nn

import physgraph
import ppo
import tasks

EVAL_SEED = 1234   # env seed of every evaluation: the same starts for every policy and for the replay
EVALUATION_ROWS = (  # (actions, policy, sample): the policy beside its floors
    ("mean", "policy", False), ("mean", "replay", False), ("sampled", "policy", True), ("sampled", "replay", True))
EVALUATION_STARTS = (("frame0", False), ("random", True))   # (start, random_start); frame 0 is perturbed
CURVE_COLUMNS = ["env_steps", "budget_share", "success", "E_t", "episodes"]


class ReplayPolicy(nn.Module):
    """Zero residual actions, i.e. the reference itself; with `log_std` and sampling, the reference
    plus the same action noise as a policy of that log_std."""

    def __init__(self, log_std):
        super().__init__()
        self.register_buffer("log_std", log_std.detach().clone())

    def forward(self, obs):
        batch = obs["tokens"].shape[0]
        return obs["tokens"].new_zeros(batch, len(self.log_std)), self.log_std, obs["tokens"].new_zeros(batch)


def load_for_eval(path, args, explicit=()):
    """The policy of a checkpoint with the run's own Args; flags given explicitly (task, hand,
    policy, ...) must match it, and args.variant picks a variant of the task to evaluate on.
    Returns (policy, its Args, a one-env Env)."""
    ckpt = ppo.load_checkpoint(path)
    overrides = {k: getattr(args, k) for k in ("task", "hand", "reference", "policy", "preset", "precision", "tokens")
                 if k in explicit}
    saved = ppo.Args(**{**ckpt["args"], **overrides, "eval": args.eval, "play": args.play, "device": args.device,
                        "eval_episodes": args.eval_episodes, "threads": args.threads, "variant": args.variant})
    ppo.validate(saved)
    check_variant(saved)
    saved = dataclasses.replace(saved, precision=ppo.resolve_precision(saved.precision, args.device)[0])
    env = ppo.open_env(saved, num_envs=1)
    ppo.check_compatible(ckpt, saved, env, path, other_task_ok="task" in explicit)
    trained_on = ckpt["meta"]["task"]
    if trained_on != saved.task:
        print(f"zero-shot: a policy trained on {trained_on}, evaluated on {saved.task}")
        if (tasks.get(saved.task).zero_shot_of if saved.task in tasks.names() else "") != trained_on:
            print(f"note: {saved.task} is not a zero-shot variant of {trained_on} (see --list-tasks); the node "
                  f"structure matches, the task may not")
    if saved.variant:
        print(f"variant: a policy trained on {trained_on}, evaluated on {env.task.name}")
    policy = ppo.make_policy(saved.policy, env, **ppo.policy_options(saved))
    policy.load_state_dict(ckpt["policy"])
    return policy.to(torch.device(args.device)).eval(), saved, env


def feature_names(env):
    """(T * F,) the name of each padded token slot, 'token_type.feature' by the env's named layouts
    ('' for a token's padding)."""
    g = env.graph
    names = np.full((len(g["token_type"]), env.token_dim), "", dtype=object)   # (T, F)
    for t, k in enumerate(g["token_type"]):
        kind = g["token_type_names"][k]
        layout = (env.state_slices if kind.endswith("state") else env.link_slices if kind.endswith("link")
                  else env.part_slices)
        for field, columns in layout.items():
            names[t, columns] = f"{kind}.{field}"
    return names.reshape(-1)


class ClipShare:
    """observe(obs, running) for evaluate(): counts the policy's normalised inputs at the running
    normaliser's clip (+-NORM_CLIP), over the features it normalises (not the fixed-scale ones, not a
    token's padding) of the envs still in their first episode (all envs if running is None), per feature.
    A feature nearly constant in training (a grasp offset, a part's size) saturates there on a new part:
    a failure of the input, not the physics. `most()` names the features most often at the clip. env:
    the policy's Env (its layouts name the features); None only for an MLP, whose flat vector holds only real ones."""

    def __init__(self, policy, env):
        tokens = hasattr(policy, "token_norm")
        if tokens:
            self.norm, self.key = policy.token_norm, "tokens"
            real = torch.zeros(self.norm.fixed.numel(), dtype=torch.bool)
            real[torch.as_tensor(env.flat_index)] = True                                # the env's real features
            real = real.view_as(self.norm.fixed)                                         # (T, F)
        else:
            self.norm, self.key = policy.flat_norm, "flat"
            real = torch.ones_like(self.norm.fixed)                                      # (D,): flat holds only those
        self.scaled = real & ~self.norm.fixed
        slots = feature_names(env) if env is not None else None                          # (T * F,)
        self.names = None if slots is None else slots.reshape(real.shape) if tokens else slots[env.flat_index]
        self.clipped, self.rows = torch.zeros(self.scaled.shape, dtype=torch.int64), 0   # per feature; samples

    def __call__(self, obs, running=None):
        x = obs[self.key] if running is None else obs[self.key][torch.as_tensor(running)]   # (b, T, F) or (b, D)
        self.clipped += ((self.norm(x).abs() >= physgraph.NORM_CLIP) & self.scaled).sum(0)
        self.rows += x.shape[0]

    @property
    def at_clip(self):
        return int(self.clipped.sum())

    @property
    def seen(self):
        return int(self.scaled.sum()) * self.rows

    def share(self):
        return self.at_clip / self.seen if self.seen else math.nan

    def most(self, n=3):
        """The n named features most often at the clip: {name: share of its normalised inputs there}
        ({} without an env to name them)."""
        if self.names is None:
            return {}
        counts = {}
        for name, c, scaled in zip(self.names.reshape(-1), self.clipped.reshape(-1).tolist(), self.scaled.reshape(-1).tolist()):
            if scaled:
                at, seen = counts.get(name, (0, 0))
                counts[name] = (at + c, seen + self.rows)
        ranked = sorted(((at / seen, name) for name, (at, seen) in counts.items() if seen and at), reverse=True)
        return {name: share for share, name in ranked[:n]}


@torch.no_grad()
def evaluate(policy, args, episodes, random_start, seed=EVAL_SEED, sample=False, observe=None):
    """Mean metrics over `episodes` episodes (the first of every env): success, E_t, E_r, E_j, E_ft
    and return (the sum of the env's rewards over the episode), with the policy's mean actions or,
    with `sample`, actions drawn from it as in training. observe(obs, running), if given, sees every
    observation the policy acts on and which envs are still in their first episode."""
    env = ppo.open_env(args, num_envs=episodes, seed=seed, random_start=random_start,
                       start_perturbation=not random_start)  # frame 0: perturbed starts, so SR is a rate
    obs, device = env.reset(), torch.device(args.device)
    generator = torch.Generator(device).manual_seed(seed)
    keys = ("success", "E_t", "E_r", "E_j", "E_ft")
    metrics, episode_return = {k: np.zeros(episodes) for k in keys}, np.zeros(episodes)
    running = np.ones(episodes, dtype=bool)                                 # still in its first episode
    for _ in range(env.num_frames + 1):
        if observe is not None:
            observe(obs, running)
        mean, log_std, _ = policy(ppo.to_device(obs, device))
        if sample:
            mean = mean + log_std.exp() * torch.randn(mean.shape, generator=generator, device=device)
        obs, reward, _, _, info = env.step(mean.clamp(-1, 1).cpu())
        episode_return += reward.numpy() * running
        if "episode" in info:
            ids = np.asarray(info["episode"]["env_ids"])
            first = running[ids]                                            # later episodes do not count
            for k in keys:
                metrics[k][ids[first]] = np.asarray(info["episode"][k], dtype=np.float64)[first]
            running[ids] = False
        if not running.any():
            break
    done = ~running
    return {**{k: float(v[done].mean()) for k, v in metrics.items()}, "return": float(episode_return[done].mean())}


def evaluation_rows(policy, args):
    """The policy with mean and with sampled actions beside the zero-action replay without and with
    the same action noise (the fair floor for sampled actions: noise alone can steady a grasp), from
    perturbed frame 0 and from random start frames: a list of dicts (actions, policy, start, metrics)."""
    policy = policy.to(torch.device(args.device)).eval()
    replay = ReplayPolicy(policy.log_std).to(torch.device(args.device))
    rows = []
    for actions, who, sample in EVALUATION_ROWS:
        for start, random_start in EVALUATION_STARTS:
            m = evaluate(policy if who == "policy" else replay, args, args.eval_episodes, random_start, sample=sample)
            rows.append({"actions": actions, "policy": who, "start": start, **m})
    return rows


def evaluation_markdown(rows, label):
    """evaluation_rows() as a Markdown table."""
    names = {("mean", "policy"): f"{label}, mean", ("mean", "replay"): "zero-action replay",
             ("sampled", "policy"): f"{label}, sampled", ("sampled", "replay"): "replay + the same noise"}
    starts = {"frame0": "frame 0 (perturbed)", "random": "random"}
    lines = ["| actions | start | SR | E_t (cm) | E_r (deg) | E_j (cm) | E_ft (cm) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {names[r['actions'], r['policy']]} | {starts[r['start']]} | {r['success']:.2f} | "
                     f"{r['E_t']:.2f} | {r['E_r']:.1f} | {r['E_j']:.2f} | {r['E_ft']:.2f} |")
    return "\n".join(lines)


def evaluation_table(policy, args, label, prov, run_dir=None):
    """Evaluate; the Markdown table with its provenance line under it. With run_dir also
    evaluation.json and evaluation.md there."""
    rows = evaluation_rows(policy, args)
    table = evaluation_markdown(rows, label) + "\n\n" + ppo.provenance_line(prov)
    if run_dir:
        meta = {k: getattr(args, k) for k in ("task", "hand", "reference", "policy", "preset", "seed", "eval_episodes")}
        ppo.write_atomic(os.path.join(run_dir, "evaluation.json"),
                         json.dumps({**meta, "rows": rows, "provenance": prov}, indent=1))
        ppo.write_atomic(os.path.join(run_dir, "evaluation.md"), table + "\n")
    return table


def write_curve(run_dir, args):
    """RUN_DIR/curve.csv: SR and E_t from perturbed frame 0 (mean actions, args.curve_episodes
    episodes) of the weights at each quarter of the budget that the run saved (ppo.snapshot_name)."""
    rows = []
    for k in range(1, ppo.CURVE_POINTS + 1):
        path = os.path.join(run_dir, ppo.snapshot_name(k))
        if not os.path.isfile(path):
            continue
        policy, saved, _ = load_for_eval(path, args)
        m = evaluate(policy, saved, args.curve_episodes, random_start=False)
        state = ppo.load_checkpoint(path)["state"]
        share = k / ppo.CURVE_POINTS if k < ppo.CURVE_POINTS else min(1.0, ppo.budget_used(state, args))   # < 1: interrupted
        rows.append([state["env_steps"], share, m["success"], m["E_t"], args.curve_episodes])
        print(f"curve check {k}/{ppo.CURVE_POINTS} at {state['env_steps']} env steps: SR from perturbed frame 0 "
              f"(mean actions, {args.curve_episodes} episodes) {m['success']:.2f}", flush=True)
    text = io.StringIO()
    csv.writer(text).writerows([CURVE_COLUMNS] + rows)
    ppo.write_atomic(os.path.join(run_dir, "curve.csv"), text.getvalue())


def evaluate_run(run_dir, argv=()):
    """What ppo.py runs after training: the evaluation table (printed, and evaluation.json/.md in
    RUN_DIR) and the learning curve, in the run's own settings, threads and provenance (but the
    device, threads and episode counts given in argv)."""
    path = os.path.join(run_dir, "checkpoint.pt")
    ckpt = ppo.load_checkpoint(path)
    given, explicit = ppo.parse_args(argv)
    keep = {k: getattr(given, k) for k in ("device", "threads", "eval_episodes", "curve_episodes") if k in explicit}
    args = ppo.Args(**{**ckpt["args"], **keep})
    ppo.validate(args)
    torch.set_num_threads(args.threads)
    policy, saved, _ = load_for_eval(path, args)
    print(evaluation_table(policy, saved, saved.policy, ckpt["provenance"], run_dir), flush=True)
    if args.curve_episodes:
        write_curve(run_dir, args)


def check_variant(args, task_known=True):
    """--variant of a named task: its parameters and values valid for that task (one line each). Without
    task_known (--eval CKPT without --task) the checkpoint's task is checked in load_for_eval."""
    if not args.variant:
        return
    if args.task.endswith(".npz"):
        raise ppo.UsageError(f"--variant needs a task name, not a reference file ({args.task})")
    if task_known:
        try:
            tasks.get(args.task, args.variant)
        except ValueError as exc:
            raise ppo.UsageError(str(exc)) from None


def checkpoint_flags(argv, flag, usage):
    """ppo.py's flags of a tool that acts on the checkpoint named by --FLAG, checked as ppo.py checks
    them, the torch threads set. Returns (Args, the names of the flags given)."""
    args, explicit = ppo.parse_args(argv)
    if not getattr(args, flag):
        raise ppo.UsageError(usage)
    ppo.validate(args)
    check_variant(args, task_known="task" in explicit)
    torch.set_num_threads(args.threads)
    return args, explicit


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        if argv and not argv[0].startswith("-"):
            evaluate_run(argv[0], argv[1:])
            return 0
        args, explicit = checkpoint_flags(argv, "eval", "usage: python -m tools.evaluate RUN_DIR | --eval CHECKPOINT "
                                                        "[ppo.py flags]")
        policy, saved, _ = load_for_eval(args.eval, args, explicit)
        why = ppo.resolve_precision(args.precision, args.device)[1] if "precision" in explicit else "the checkpoint's"
        print(evaluation_table(policy, saved, saved.policy, ppo.provenance(saved, why)))
    except ppo.UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
