"""Compact PPO for PhysGraph and its baselines, and the command line: train, evaluate, play.

    python ppo.py --task spread_bread --envs 64                 # train (about 15 min on 2 cores)
    python ppo.py --eval runs/spread_bread_physgraph/checkpoint.pt
    python ppo.py --resume runs/spread_bread_physgraph          # continue an interrupted run
    python ppo.py --play runs/spread_bread_physgraph/checkpoint.pt
    python ppo.py --list-tasks                                  # tasks, tools, objects, zero-shot pairs
    python ppo.py --eval runs/cut_bread_physgraph/checkpoint.pt --task cut_apple   # zero-shot
    python ppo.py --task my_reference.npz                       # train on a reference file (README)

One loop, top to bottom: collect a rollout of `horizon` steps from every env, fold the value of
the true final observation into the reward of truncated episodes, compute GAE, run clipped PPO
updates (clipped value loss on normalised returns, bounds loss, gradient clipping, KL-adaptive
learning rate), log one line per iteration (and a CSV row), checkpoint atomically. Training ends
with the evaluation table: the policy beside the zero-action replay of the reference, from frame 0
and from random start frames.
"""
import argparse
import csv
import dataclasses
import math
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn as nn

import env as envlib
import physgraph
import tasks

POLICIES = ("physgraph", "nobias", "mlp")


@dataclass
class Args:
    task: str = field(default="spread_bread", metadata={"help": "task name (see --list-tasks) or a reference .npz (see README)"})
    hand: str = field(default="artimano", metadata={"help": "hand model: artimano, shadow, allegro or inspire (see hands/)"})
    policy: str = field(default="physgraph", metadata={"help": "physgraph | nobias | mlp"})
    preset: str = field(default="cpu", metadata={"help": "PhysGraph size preset: cpu | paper"})
    envs: int = field(default=64, metadata={"help": "number of parallel environments"})
    steps: int = field(default=0, metadata={"help": "total env steps to train (0: limited by --minutes only)"})
    minutes: float = field(default=12.0, metadata={"help": "wall-clock training budget before the final evaluation"})
    seed: int = field(default=0, metadata={"help": "random seed (env start frames, policy init, sampling)"})
    device: str = field(default="cpu", metadata={"help": "cpu | cuda: where the policy and PPO update run"})
    out: str = field(default="", metadata={"help": "run folder (default runs/<task>_<policy>)"})
    resume: str = field(default="", metadata={"help": "run folder to continue from its checkpoint"})
    eval: str = field(default="", metadata={"help": "checkpoint to evaluate (prints the table and exits)"})
    play: str = field(default="", metadata={"help": "checkpoint to watch in the MuJoCo viewer"})
    horizon: int = field(default=32, metadata={"help": "rollout steps per env per iteration"})
    epochs: int = field(default=4, metadata={"help": "PPO epochs over each rollout"})
    minibatch: int = field(default=512, metadata={"help": "samples per gradient step"})
    lr: float = field(default=5e-4, metadata={"help": "initial learning rate (adapted by KL)"})
    lr_max: float = field(default=1e-3, metadata={"help": "ceiling of the KL-adapted learning rate, annealed to 0 over the budget"})
    kl_target: float = field(default=0.002, metadata={"help": "KL per action dimension per epoch that the learning rate aims at"})
    log_std_init: float = field(default=-3.0, metadata={"help": "initial log std of the Gaussian policy (all policies)"})
    gamma: float = field(default=0.99, metadata={"help": "discount"})
    gae_lambda: float = field(default=0.95, metadata={"help": "GAE lambda"})
    clip: float = field(default=0.2, metadata={"help": "PPO ratio and value clip"})
    value_coef: float = field(default=2.0, metadata={"help": "value loss weight"})
    entropy_coef: float = field(default=0.0, metadata={"help": "entropy bonus weight"})
    bounds_coef: float = field(default=1e-3, metadata={"help": "penalty on action means beyond +-1.1"})
    max_grad_norm: float = field(default=1.0, metadata={"help": "gradient clipping norm"})
    checkpoint_every: int = field(default=10, metadata={"help": "iterations between checkpoints"})
    eval_episodes: int = field(default=64, metadata={"help": "episodes per row of the evaluation table"})
    threads: int = field(default=2, metadata={"help": "torch CPU threads"})
    physics_threads: int = field(default=2, metadata={"help": "MuJoCo batch threads"})
    list_tasks: bool = field(default=False, metadata={"help": "print the tasks (tool, object, duration, zero-shot pairs) and exit"})


def parse_args(argv=None):
    """Args from the command line; `explicit` holds the names of the flags the user gave."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    for f in dataclasses.fields(Args):
        flag, text = f"--{f.name.replace('_', '-')}", f"{f.metadata['help']} (default: {f.default!r})"
        if isinstance(f.default, bool):
            parser.add_argument(flag, action="store_const", const=True, default=None, help=text)
        else:
            parser.add_argument(flag, type=type(f.default), default=None, help=text)
    given = {k: v for k, v in vars(parser.parse_args(argv)).items() if v is not None}
    return Args(**given), set(given)


class UsageError(Exception):
    """Bad input from the command line: printed as one line, exit code 2."""


# ---------------------------------------------------------------------------------------------
# Policies

def make_policy(name, env, preset=None, log_std_init=Args.log_std_init):
    """A module whose forward(obs) gives (mean, log_std, value) for env's observations."""
    if name not in POLICIES:
        raise UsageError(f"unknown policy '{name}'; valid policies: {', '.join(POLICIES)}")
    if name == "mlp":
        return physgraph.MLPPolicy(env.flat_dim, env.num_actions, log_std_init=log_std_init)
    preset = preset or "cpu"
    if preset not in physgraph.PRESETS:
        raise UsageError(f"unknown preset '{preset}'; valid presets: {', '.join(physgraph.PRESETS)}")
    cfg = dataclasses.replace(physgraph.PRESETS[preset], use_bias=(name == "physgraph"), log_std_init=log_std_init)
    return physgraph.PhysGraphPolicy(env.graph, env.num_actions, cfg)


class ValueNorm(nn.Module):
    """Running mean/std of returns: the value head predicts normalised returns."""

    def __init__(self):
        super().__init__()
        self.register_buffer("mean", torch.zeros((), dtype=torch.float64))
        self.register_buffer("var", torch.ones((), dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    def update(self, x):
        x = x.double().flatten()
        n, mean, var = x.numel(), x.mean(), x.var(unbiased=False)
        total = self.count + n
        delta = mean - self.mean
        self.var.copy_((self.var * self.count + var * n + delta ** 2 * self.count * n / total) / total)
        self.mean.copy_(self.mean + delta * n / total)
        self.count.copy_(total)

    def normalize(self, x):
        return ((x - self.mean) / self.var.sqrt().clamp_min(1e-4)).float()

    def denormalize(self, x):
        return (x * self.var.sqrt().clamp_min(1e-4) + self.mean).float()


def gaussian_log_prob(mean, log_std, action):
    log_std = log_std.expand_as(mean)
    return (-0.5 * ((action - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


# ---------------------------------------------------------------------------------------------
# Checkpoints

def run_meta(args, env):
    return {"task": args.task, "hand": args.hand, "policy": args.policy, "preset": args.preset,
            "num_actions": env.num_actions, "node_names": list(env.graph["node_names"]),
            "token_dim": list(env.graph["token_dim"]), "flat_dim": env.flat_dim}


def save_checkpoint(path, policy, value_norm, optimizer, state, args, env):
    payload = {"policy": policy.state_dict(), "value_norm": value_norm.state_dict(),
               "optimizer": optimizer.state_dict(), "state": state, "args": dataclasses.asdict(args),
               "meta": run_meta(args, env), "rng": {"torch": torch.get_rng_state(), "env": env.rng.bit_generator.state}}
    tmp = f"{path}.tmp"
    torch.save(payload, tmp)
    os.replace(tmp, path)  # atomic: a crash never leaves a half-written checkpoint


def load_checkpoint(path):
    if not os.path.isfile(path):
        raise UsageError(f"checkpoint not found: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # a truncated or foreign file
        raise UsageError(f"cannot read checkpoint {path}: {exc}") from None


def node_structure(meta):
    """What a policy's weights depend on: hand links, node count, token and action sizes (the
    tool's and object's names may differ, as between a task and its zero-shot variant)."""
    return {"hand links": meta["node_names"][:-2], "node count": len(meta["node_names"]),
            "token sizes": meta["token_dim"], "action size": meta["num_actions"], "flat size": meta["flat_dim"]}


def check_compatible(ckpt, args, env, path, other_task_ok=False):
    """A checkpoint fits this run: same hand, policy and preset, and the same node structure.
    Another task is allowed (zero-shot evaluation) only with other_task_ok."""
    meta, want = ckpt["meta"], run_meta(args, env)
    for key in ("hand", "policy", "preset") + (() if other_task_ok else ("task",)):
        if key == "preset" and meta["policy"] == "mlp":
            continue
        if meta[key] != want[key]:
            raise UsageError(f"checkpoint {path} is for {key} '{meta[key]}', not '{want[key]}'")
    have, need = node_structure(meta), node_structure(want)
    for key in have:
        if have[key] != need[key]:
            raise UsageError(f"checkpoint {path} (task {meta['task']}) has another node structure than task "
                             f"{want['task']}: {key} differ")
    if meta["task"] != want["task"]:
        print(f"zero-shot: a policy trained on {meta['task']}, evaluated on {want['task']}")
        variant_of = tasks.get(want["task"]).zero_shot_of if want["task"] in tasks.names() else ""
        if variant_of != meta["task"]:
            print(f"note: {want['task']} is not a zero-shot variant of {meta['task']} (see --list-tasks); the node "
                  f"structure matches, the task may not")


# ---------------------------------------------------------------------------------------------
# Evaluation: SR, E_t, E_r, E_j, E_ft over the first episode of every env

class ReplayPolicy(nn.Module):
    """Zero residual actions, i.e. the reference itself; with `log_std` and sampling, the
    reference plus the same action noise as a policy of that log_std."""

    def __init__(self, log_std):
        super().__init__()
        self.register_buffer("log_std", log_std.detach().clone())

    def forward(self, obs):
        batch = obs["tokens"].shape[0]
        return obs["tokens"].new_zeros(batch, len(self.log_std)), self.log_std, obs["tokens"].new_zeros(batch)


@torch.no_grad()
def evaluate(policy, args, episodes, random_start, seed=1234, sample=False):
    """Mean metrics over `episodes` episodes (one per env, its first episode). Actions are the
    policy's means, or with `sample` drawn from it as in training."""
    env = open_env(args.task, args.hand, num_envs=episodes, seed=seed, random_start=random_start)
    obs, finished = env.reset(), {}
    device = torch.device(args.device)
    generator = torch.Generator(device).manual_seed(seed)
    for _ in range(env.num_frames + 1):
        mean, log_std, _ = policy({k: v.to(device) for k, v in obs.items()})
        if sample:
            mean = mean + log_std.exp() * torch.randn(mean.shape, generator=generator, device=device)
        obs, _, _, _, info = env.step(mean.clamp(-1, 1).cpu())
        if "episode" in info:
            ep = info["episode"]
            for j, i in enumerate(ep["env_ids"]):
                finished.setdefault(int(i), {k: float(ep[k][j]) for k in ("E_t", "E_r", "E_j", "E_ft", "success")})
        if len(finished) == episodes:
            break
    rows = list(finished.values())
    return {k: float(np.mean([r[k] for r in rows])) for k in ("success", "E_t", "E_r", "E_j", "E_ft")}


def evaluation_table(policy, args, label):
    """The policy with mean and with sampled actions, beside the zero-action replay with and
    without the same action noise (noise alone can steady a grasp: the fair floor for sampled
    actions is the noisy replay)."""
    policy = policy.to(torch.device(args.device)).eval()
    replay = ReplayPolicy(policy.log_std).to(torch.device(args.device))
    lines = ["| actions | start | SR | E_t (cm) | E_r (deg) | E_j (cm) | E_ft (cm) |",
             "|---|---|---|---|---|---|---|"]
    rows = ((f"{label}, mean", policy, False), ("zero-action replay", replay, False),
            (f"{label}, sampled", policy, True), ("replay + the same noise", replay, True))
    for name, pol, sample in rows:
        for start, random_start in (("frame 0", False), ("random", True)):
            m = evaluate(pol, args, args.eval_episodes, random_start, sample=sample)
            lines.append(f"| {name} | {start} | {m['success']:.2f} | {m['E_t']:.2f} | {m['E_r']:.1f} | "
                         f"{m['E_j']:.2f} | {m['E_ft']:.2f} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Training

def train(args):
    torch.manual_seed(args.seed)
    run_dir = args.out or os.path.join("runs", f"{task_label(args.task)}_{args.policy}")
    resume = None
    if args.resume:
        run_dir = args.resume
        resume = load_checkpoint(os.path.join(run_dir, "checkpoint.pt"))
    env = open_env(args.task, args.hand, num_envs=args.envs, seed=args.seed, nthread=args.physics_threads)
    os.makedirs(run_dir, exist_ok=True)  # after the env, so that a bad reference file leaves no folder
    device = torch.device(args.device)
    policy = make_policy(args.policy, env, args.preset, args.log_std_init).to(device)
    value_norm = ValueNorm().to(device)
    optimizer = torch.optim.Adam(policy.parameters(), lr=args.lr, eps=1e-5)
    state = {"iteration": 0, "env_steps": 0, "lr": args.lr, "episodes": 0, "successes": 0}
    if resume is not None:
        check_compatible(resume, args, env, run_dir)
        policy.load_state_dict(resume["policy"])
        value_norm.load_state_dict(resume["value_norm"])
        optimizer.load_state_dict(resume["optimizer"])
        state = resume["state"]
        torch.set_rng_state(resume["rng"]["torch"])
        env.rng.bit_generator.state = resume["rng"]["env"]
    print(f"run {run_dir}: task {args.task}, hand {args.hand}, policy {args.policy}"
          f"{'' if args.policy == 'mlp' else ' (' + args.preset + ')'}, {physgraph.count_parameters(policy):,} parameters, "
          f"{args.envs} envs, {env.num_actions} actions, {len(env.graph['token_type'])} tokens", flush=True)
    ckpt_path, csv_path = os.path.join(run_dir, "checkpoint.pt"), os.path.join(run_dir, "progress.csv")
    columns = ["iteration", "env_steps", "steps_per_s", "mean_reward", "episode_length", "success_rate", "kl", "lr",
               "policy_loss", "value_loss", "seconds"]
    if resume is None or not os.path.exists(csv_path):
        with open(csv_path, "w", newline="") as f:
            csv.writer(f).writerow(columns)
    B, T, A = args.envs, args.horizon, env.num_actions
    start_steps = state["env_steps"]
    obs = env.reset()
    start, episode_lengths, recent_success = time.time(), [], []

    def progress():
        """Share of the budget (minutes or steps, whichever runs out first) used so far."""
        used = (time.time() - start) / (args.minutes * 60)
        if args.steps:
            used = max(used, (state["env_steps"] - start_steps) / max(args.steps - start_steps, 1))
        return used

    def budget_left():
        return progress() < 1.0 and not (args.steps and state["env_steps"] >= args.steps)

    try:
        while budget_left():
            t_iter = time.time()
            # -- rollout ------------------------------------------------------------------------
            buf = {"obs": [], "action": [], "logp": [], "value": [], "reward": [], "done": []}
            for _ in range(T):
                dev_obs = {k: v.to(device) for k, v in obs.items()}
                with torch.no_grad():
                    mean, log_std, value = policy(dev_obs)
                    action = mean + log_std.exp() * torch.randn_like(mean)
                    logp = gaussian_log_prob(mean, log_std, action)
                next_obs, reward, terminated, truncated, info = env.step(action.clamp(-1, 1))
                reward = reward.to(device)
                if truncated.any():  # bootstrap from the true final observation
                    final = {k: v[truncated].to(device) for k, v in info["final_obs"].items()}
                    with torch.no_grad():
                        reward[truncated.to(device)] += args.gamma * value_norm.denormalize(policy(final)[2])
                for k, v in (("obs", dev_obs), ("action", action), ("logp", logp), ("value", value),
                             ("reward", reward), ("done", (terminated | truncated).to(device).float())):
                    buf[k].append(v)
                if "episode" in info:
                    ep = info["episode"]
                    episode_lengths += list(ep["length"])
                    recent_success += list(ep["success"])
                    state["episodes"] += len(ep["length"])
                    state["successes"] += int(ep["success"].sum())
                obs = next_obs
            state["env_steps"] += B * T
            with torch.no_grad():
                last_value = policy({k: v.to(device) for k, v in obs.items()})[2]
            # -- advantages (GAE) on denormalised values ------------------------------------------
            values = value_norm.denormalize(torch.stack(buf["value"] + [last_value]))  # (T+1, B)
            rewards, dones = torch.stack(buf["reward"]), torch.stack(buf["done"])  # (T, B)
            advantages = torch.zeros(T, B, device=device)
            gae = torch.zeros(B, device=device)
            for t in reversed(range(T)):
                not_done = 1.0 - dones[t]
                delta = rewards[t] + args.gamma * values[t + 1] * not_done - values[t]
                gae = delta + args.gamma * args.gae_lambda * not_done * gae
                advantages[t] = gae
            returns = advantages + values[:-1]
            value_norm.update(returns)
            # -- PPO update -----------------------------------------------------------------------
            # The KL rule adapts the learning rate under a ceiling that anneals linearly to zero
            # over the budget (late updates settle instead of undoing what was learnt).
            lr_cap = args.lr_max * max(1.0 - progress(), 0.02)
            flat_obs = {k: torch.cat([o[k] for o in buf["obs"]]) for k in buf["obs"][0]}
            with torch.no_grad():
                policy.update_normalizer(flat_obs)
            b_action, b_logp = torch.cat(buf["action"]), torch.cat(buf["logp"])
            b_adv, b_ret = advantages.flatten(), value_norm.normalize(returns.flatten())
            b_value = value_norm.normalize(values[:-1].flatten())  # old values under the new statistics
            n = B * T
            kls, p_losses, v_losses = [], [], []
            for _ in range(args.epochs):
                perm = torch.randperm(n, device=device)
                for i in range(0, n, args.minibatch):
                    idx = perm[i: i + args.minibatch]
                    mean, log_std, value = policy({k: v[idx] for k, v in flat_obs.items()})
                    logp = gaussian_log_prob(mean, log_std, b_action[idx])
                    log_ratio = logp - b_logp[idx]
                    ratio = log_ratio.exp()
                    adv = b_adv[idx]
                    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                    p_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - args.clip, 1 + args.clip)).mean()
                    v_clipped = b_value[idx] + (value - b_value[idx]).clamp(-args.clip, args.clip)
                    v_loss = 0.5 * torch.max((value - b_ret[idx]) ** 2, (v_clipped - b_ret[idx]) ** 2).mean()
                    bounds = (torch.relu(mean - 1.1) ** 2 + torch.relu(-1.1 - mean) ** 2).sum(-1).mean()
                    entropy = (log_std.expand_as(mean) + 0.5 * math.log(2 * math.pi * math.e)).sum(-1).mean()
                    loss = p_loss + args.value_coef * v_loss + args.bounds_coef * bounds - args.entropy_coef * entropy
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    nn.utils.clip_grad_norm_(policy.parameters(), args.max_grad_norm)
                    optimizer.step()
                    with torch.no_grad():
                        kls.append(((ratio - 1) - log_ratio).mean().item())  # unbiased KL estimate
                    p_losses.append(p_loss.item())
                    v_losses.append(v_loss.item())
                kl = float(np.mean(kls[-max(1, n // args.minibatch):]))  # KL of this epoch
                kl_per_dim = kl / A  # a threshold on the summed KL would shrink with the action count
                if kl_per_dim > 2 * args.kl_target:
                    state["lr"] = max(state["lr"] / 1.5, 1e-6)
                elif kl_per_dim < 0.5 * args.kl_target:
                    state["lr"] = state["lr"] * 1.5
                state["lr"] = min(state["lr"], lr_cap)
                for group in optimizer.param_groups:
                    group["lr"] = state["lr"]
            state["iteration"] += 1
            # -- log and checkpoint ---------------------------------------------------------------
            seconds = time.time() - t_iter
            recent_success, episode_lengths = recent_success[-200:], episode_lengths[-200:]
            row = {"iteration": state["iteration"], "env_steps": state["env_steps"], "steps_per_s": B * T / seconds,
                   "mean_reward": rewards.mean().item(), "episode_length": float(np.mean(episode_lengths)) if episode_lengths else float("nan"),
                   "success_rate": float(np.mean(recent_success)) if recent_success else float("nan"),
                   "kl": kl, "lr": state["lr"], "policy_loss": float(np.mean(p_losses)),
                   "value_loss": float(np.mean(v_losses)), "seconds": time.time() - start}
            print(f"it {row['iteration']:4d}  steps {row['env_steps']:8d}  {row['steps_per_s']:6.0f} steps/s  "
                  f"reward {row['mean_reward']:6.2f}  ep_len {row['episode_length']:6.1f}  "
                  f"success {row['success_rate']:.2f}  kl {kl:.4f}  lr {state['lr']:.1e}", flush=True)
            with open(csv_path, "a", newline="") as f:
                csv.writer(f).writerow([row[c] for c in columns])
            if state["iteration"] % args.checkpoint_every == 0:
                save_checkpoint(ckpt_path, policy, value_norm, optimizer, state, args, env)
    except KeyboardInterrupt:
        save_checkpoint(ckpt_path, policy, value_norm, optimizer, state, args, env)
        print(f"\ninterrupted: checkpoint written to {ckpt_path}; continue with --resume {run_dir}")
        return None
    save_checkpoint(ckpt_path, policy, value_norm, optimizer, state, args, env)
    print(f"trained {state['env_steps']} env steps in {(time.time() - start) / 60:.1f} min; checkpoint {ckpt_path}")
    policy.eval()
    print(evaluation_table(policy, args, args.policy), flush=True)
    return ckpt_path


def load_for_eval(path, args, explicit=()):
    """Policy of a checkpoint, with the run's own args; flags given explicitly (task, hand,
    policy, preset) must match the checkpoint."""
    ckpt = load_checkpoint(path)
    overrides = {k: getattr(args, k) for k in ("task", "hand", "policy", "preset") if k in explicit}
    saved = Args(**{**ckpt["args"], **overrides, "eval": args.eval, "play": args.play, "device": args.device,
                    "eval_episodes": args.eval_episodes})
    validate(saved)
    env = open_env(saved.task, saved.hand, num_envs=1)
    check_compatible(ckpt, saved, env, path, other_task_ok="task" in explicit)
    policy = make_policy(saved.policy, env, saved.preset)
    policy.load_state_dict(ckpt["policy"])
    return policy.to(torch.device(args.device)).eval(), saved, env


def play(path, args, explicit=()):
    if not os.environ.get("DISPLAY") and sys.platform.startswith("linux"):
        raise UsageError("--play needs a display (no DISPLAY is set); use --eval for numbers instead")
    import mujoco.viewer
    policy, saved, _ = load_for_eval(path, args, explicit)
    env = open_env(saved.task, saved.hand, num_envs=1, random_start=False)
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


def open_env(task, hand, **kwargs):
    """envlib.Env, with a bad reference file reported as a usage error."""
    try:
        return envlib.Env(task, hand, **kwargs)
    except ValueError as exc:
        if task.endswith(".npz"):
            raise UsageError(str(exc)) from None
        raise


def task_label(task):
    """A task name, or a reference file's name without folder and extension."""
    return os.path.splitext(os.path.basename(task))[0] if task.endswith(".npz") else task


def list_tasks():
    """The task table: tool, object, duration, and which task a zero-shot variant is evaluated from."""
    lines = [f"{'task':18s} {'tool':10s} {'object':12s} {'duration':>8s}  {'zero-shot of':14s} description"]
    for name in tasks.names():
        t = tasks.get(name)
        lines.append(f"{name:18s} {t.tool_name:10s} {t.object_name:12s} {t.duration:7.1f}s  {t.zero_shot_of or '-':14s} "
                     f"{t.description}")
    return "\n".join(lines)


def validate(args):
    """One line for each kind of bad input (UsageError -> exit code 2)."""
    if args.task.endswith(".npz"):
        if not os.path.isfile(args.task):
            raise UsageError(f"reference file not found: {args.task}")
    elif args.task not in tasks.names():
        raise UsageError(f"unknown task '{args.task}'; valid tasks: {', '.join(tasks.names())} (or a reference .npz)")
    if args.hand not in envlib.HANDS:
        raise UsageError(f"unknown hand '{args.hand}'; valid hands: {', '.join(envlib.HANDS)}")
    if args.policy not in POLICIES:
        raise UsageError(f"unknown policy '{args.policy}'; valid policies: {', '.join(POLICIES)}")
    if args.preset not in physgraph.PRESETS:
        raise UsageError(f"unknown preset '{args.preset}'; valid presets: {', '.join(physgraph.PRESETS)}")
    if args.envs < 1:
        raise UsageError(f"--envs must be a positive number of environments, got {args.envs}")
    if args.device not in ("cpu", "cuda"):
        raise UsageError(f"unknown device '{args.device}'; valid devices: cpu, cuda")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda, but torch sees no CUDA device here; use --device cpu")


def main(argv=None):
    args, explicit = parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        if args.list_tasks:
            print(list_tasks())
            return 0
        validate(args)
        if args.eval:
            policy, saved, _ = load_for_eval(args.eval, args, explicit)
            print(evaluation_table(policy, saved, saved.policy))
        elif args.play:
            play(args.play, args, explicit)
        else:
            if args.resume:  # the run's own settings, except budget, device and threads
                ckpt = load_checkpoint(os.path.join(args.resume, "checkpoint.pt"))
                keep = {k: getattr(args, k) for k in ("resume", "minutes", "device", "threads", "steps")
                        if k in explicit or k == "resume"}
                args = Args(**{**ckpt["args"], **keep})
            train(args)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
