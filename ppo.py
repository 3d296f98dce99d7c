"""Compact PPO for PhysGraph and its baselines, and the command line: train, evaluate, play.

    python ppo.py --task spread_bread --envs 64     # train into runs/spread_bread_artimano_physgraph_s0
    python ppo.py --eval runs/spread_bread_artimano_physgraph_s0/checkpoint.pt   # [--task T | --variant V]
    python ppo.py --resume runs/spread_bread_artimano_physgraph_s0   # continue an interrupted run
    torchrun --nproc_per_node 2 ppo.py --task spread_bread --envs 32   # one policy, 2 processes
(--play, --report, --list-tasks, reference files and every flag: docs/training.md.)

One loop, top to bottom: collect_rollout -> rollout_advantages (GAE) -> ppo_update -> log and
checkpoint, the PPO maths small pure functions beside it; then the evaluation (tools/evaluate.py)
and the report (tools/report.py) in processes of their own. Why each stage is so: docs/training.md.
"""
import argparse
import contextlib
import csv
import dataclasses
import io
import math
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn

import env as envlib
import physgraph
import tasks

POLICIES = ("physgraph", "nobias", "mlp")
PRECISIONS = ("auto", "bf16", "fp32")   # auto: bf16 where the hardware runs it natively
CURVE_POINTS = 4                        # learning-curve checks at 1/4, 2/4, 3/4 and 4/4 of the budget


def flag(default, help, choices=None, low=None, high=None):
    """A field of Args: default, one line of help, valid choices or a range [low, high] (None: open)."""
    return field(default=default, metadata={"help": help, "choices": choices, "range": (low, high)})


@dataclass
class Args:
    task: str = flag("spread_bread", "task name (see --list-tasks) or a reference .npz (docs/tasks.md)")
    variant: str = flag("", "evaluation only: the task at other geometry or errors, e.g. tool_scale=0.8,error_seed=1")
    hand: str = flag("artimano", "hand model (see hands/)", envlib.HANDS)
    reference: str = flag("demonstration", "reference recipe: demonstration (capture-like errors) | clean", tasks.RECIPES)
    policy: str = flag("physgraph", "PhysGraph, PhysGraph without bias, or the ManipTrans-style MLP", POLICIES)
    preset: str = flag("cpu", "PhysGraph size preset", tuple(physgraph.PRESETS))
    layers: int = flag(0, "PhysGraph transformer layers (0: the preset's)", low=0)
    prior_scale: float = flag(1.0, "factor on PhysGraph's initial bias priors (serial, synergy, contact, geometric)", low=0.0)
    no_contact_bias: bool = flag(False, "ablation: PhysGraph's edge term never sees contacts")
    tokens: str = flag("release", "token layout: release (the authors') | current (+ link contact) | shape (+ part BPS)", envlib.TOKEN_LAYOUTS)
    precision: str = flag("auto", "PhysGraph matmuls: bf16 (CPU autocast) | fp32 | auto (bf16 if native)", PRECISIONS)
    envs: int = flag(64, "number of parallel environments", low=1)
    steps: int = flag(409600, "env steps of the whole run, the lr schedule's length (0: --minutes only)", low=0)
    minutes: float = flag(0.0, "optional cap on the training minutes of the whole run (0: none)", low=0.0)
    seed: int = flag(0, "random seed (env start frames, policy init, sampling)", low=0)
    device: str = flag("cpu", "where the policy and PPO update run", ("cpu", "cuda"))
    out: str = flag("", "run folder (default runs/<task>_<hand>_<policy>_s<seed>)")
    overwrite: bool = flag(False, "train into a run folder that already holds a checkpoint, replacing that run")
    resume: str = flag("", "run folder to continue from its checkpoint")
    eval: str = flag("", "checkpoint to evaluate (prints the table and exits)")
    play: str = flag("", "checkpoint to watch in the MuJoCo viewer")
    report: str = flag("", "run folder: write its report.html and exit")
    frame0_share: float = flag(0.5, "share of training episodes that start at perturbed frame 0", low=0.0, high=1.0)
    horizon: int = flag(32, "rollout steps per env per iteration", low=1)
    epochs: int = flag(4, "PPO epochs over each rollout", low=1)
    minibatch: int = flag(512, "samples per gradient step (at most envs x horizon)", low=2)
    lr: float = flag(5e-4, "initial learning rate (adapted by KL)", low=0.0)
    lr_max: float = flag(1e-3, "ceiling of the KL-adapted lr, annealed to 2 % of itself over the budget", low=0.0)
    bias_lr_scale: float = flag(1.0, "learning rate of the PhysGraph bias parameters, relative to the rest", low=0.0)
    kl_target: float = flag(0.002, "KL per action dimension per epoch that the learning rate aims at", low=1e-12)
    log_std_init: float = flag(-3.0, "initial log std of the Gaussian policy (all policies)", low=-20.0, high=2.0)
    gamma: float = flag(0.99, "discount", low=0.0, high=1.0)
    gae_lambda: float = flag(0.95, "GAE lambda", low=0.0, high=1.0)
    clip: float = flag(0.2, "PPO ratio and value clip", low=1e-6)
    value_coef: float = flag(2.0, "value loss weight", low=0.0)
    entropy_coef: float = flag(0.0, "entropy bonus weight", low=0.0)
    bounds_coef: float = flag(1e-3, "penalty on action means beyond +-1.1", low=0.0)
    max_grad_norm: float = flag(1.0, "gradient clipping norm", low=1e-12)
    checkpoint_every: int = flag(10, "iterations between checkpoints", low=1)
    eval_episodes: int = flag(64, "episodes per row of the evaluation table", low=1)
    curve_episodes: int = flag(32, "episodes of each learning-curve check (1/4 .. 4/4 of the budget; 0: none)", low=0)
    no_eval: bool = flag(False, "skip the evaluation, the curve checks and the report after training")
    no_report: bool = flag(False, "skip report.html after training")
    threads: int = flag(2, "torch CPU threads", low=1)
    physics_threads: int = flag(2, "MuJoCo batch threads", low=1)
    list_tasks: bool = flag(False, "print the tasks (tool, object, duration, zero-shot pairs) and exit")


class UsageError(Exception):
    """Bad input from the command line: printed as one line, exit code 2."""


# ---- Policies -------------------------------------------------------------------------------------

PRIORS = ("serial_prior", "synergy_prior", "contact_prior", "geometric_prior")   # scaled by --prior-scale


def make_policy(name, env, preset="cpu", log_std_init=Args.log_std_init, precision="fp32", device="cpu", layers=0,
                prior_scale=1.0, contact_bias=True):
    """A module whose forward(obs) gives (mean, log_std, value) for env's observations."""
    check_choice("policy", name, POLICIES)
    if name == "mlp":
        return physgraph.MLPPolicy(env.flat_dim, env.num_actions, log_std_init=log_std_init, fixed=env.flat_fixed)
    check_choice("preset", preset, physgraph.PRESETS)
    check_choice("precision", precision, PRECISIONS)
    base = physgraph.PRESETS[preset]
    cfg = dataclasses.replace(base, use_bias=(name == "physgraph"), log_std_init=log_std_init,
                              bf16=(resolve_precision(precision, device)[0] == "bf16"),
                              n_layers=layers or base.n_layers, contact_edges=contact_bias,
                              **{k: prior_scale * getattr(base, k) for k in PRIORS})
    return physgraph.PhysGraphPolicy(env.graph, env.num_actions, cfg)


def policy_options(args):
    """make_policy's keyword arguments from a run's Args."""
    return {"preset": args.preset, "log_std_init": args.log_std_init, "precision": args.precision,
            "device": args.device, "layers": args.layers, "prior_scale": args.prior_scale,
            "contact_bias": not args.no_contact_bias}


def make_learner(args, env):
    """The policy, its value normaliser and Adam (the bias parameters at bias_lr_scale x the lr)."""
    policy = make_policy(args.policy, env, **policy_options(args)).to(torch.device(args.device))
    bias = list(policy.bias.parameters()) if getattr(policy, "bias", None) is not None else []
    others = [p for p in policy.parameters() if all(p is not b for b in bias)]
    scales = [1.0] + ([args.bias_lr_scale] if bias else [])
    groups = [{"params": ps, "lr_scale": k, "lr": args.lr * k} for ps, k in zip((others, bias), scales)]
    return policy, ValueNorm().to(torch.device(args.device)), torch.optim.Adam(groups, lr=args.lr, eps=1e-5)


class ValueNorm(physgraph.RunningNorm):
    """Running mean/std of returns: the value head predicts normalised returns (never clamped)."""

    def __init__(self):
        super().__init__(())

    def normalize(self, x):
        return ((x - self.mean) / self.var.sqrt().clamp_min(1e-4)).float()

    def denormalize(self, x):
        return (x * self.var.sqrt().clamp_min(1e-4) + self.mean).float()


# ---- PPO maths: small pure functions (tested on hand-computed examples) ---------------------------

def gaussian_log_prob(mean, log_std, action):
    """log N(action; mean, exp(log_std)^2), summed over action dimensions: (..., A) -> (...)."""
    log_std = log_std.expand_as(mean)
    return (-0.5 * ((action - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def bootstrap_truncated(reward, truncated, final_value, gamma):
    """A truncated episode (end of the reference) goes on in the value of its true final
    observation: reward + gamma V(final); a terminated one (a failure) gets nothing."""
    return reward + gamma * final_value * truncated.to(reward.dtype)


def compute_gae(rewards, values, dones, last_value, gamma, lam):
    """GAE. rewards, values, dones (S, B); last_value (B,) the value after the last step; done[s]
    cuts the recursion after step s. Returns advantages (S, B) and returns = advantages + values."""
    S = rewards.shape[0]
    next_values = torch.cat([values[1:], last_value[None]])                  # (S, B)
    not_done = 1.0 - dones
    deltas = rewards + gamma * next_values * not_done - values               # (S, B)
    advantages = torch.zeros_like(rewards)
    gae = torch.zeros_like(last_value)
    for s in reversed(range(S)):
        gae = deltas[s] + gamma * lam * not_done[s] * gae
        advantages[s] = gae
    return advantages, advantages + values


def normalize_advantages(adv):
    """(adv - mean) / (std + 1e-8), the statistics over this minibatch of every rank."""
    moments = all_sum_(torch.stack([adv.new_tensor(float(adv.numel())), adv.sum(), adv.square().sum()]))
    n, mean = moments[0], moments[1] / moments[0]
    std = ((moments[2] - n * mean ** 2) / (n - 1)).clamp_min(0.0).sqrt()       # unbiased, as Tensor.std
    return (adv - mean) / (std + 1e-8)


def ppo_losses(logp, old_logp, adv, value, old_value, target, clip):
    """Clipped surrogate and clipped value loss (values normalised; old_value the critic's output in
    the rollout). Returns policy_loss, value_loss, approx_kl (k3: E[(r - 1) - log r]), clipfrac, ratio."""
    log_ratio = logp - old_logp
    ratio = log_ratio.exp()
    policy_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - clip, 1 + clip)).mean()
    value_clipped = old_value + (value - old_value).clamp(-clip, clip)
    value_loss = 0.5 * torch.max((value - target) ** 2, (value_clipped - target) ** 2).mean()
    with torch.no_grad():
        approx_kl = ((ratio - 1) - log_ratio).mean()
        clipfrac = ((ratio - 1).abs() > clip).float().mean()
    return {"policy_loss": policy_loss, "value_loss": value_loss, "approx_kl": approx_kl, "clipfrac": clipfrac,
            "ratio": ratio}


def kl_adapted_lr(lr, kl_per_dim, kl_target, ceiling, floor=1e-6):
    """The KL rule (rl_games): above 2x the target lr / 1.5 (not below floor), below half of it
    lr x 1.5; never above the ceiling."""
    if kl_per_dim > 2 * kl_target:
        lr = max(lr / 1.5, floor)
    elif kl_per_dim < 0.5 * kl_target:
        lr = lr * 1.5
    return min(lr, ceiling)


def budget_used(state, args):
    """Share of the run's budget used: training minutes or env steps, whichever is further."""
    shares = [state["seconds"] / (60 * args.minutes)] if args.minutes > 0 else []
    shares += [state["env_steps"] / args.steps] if args.steps > 0 else []
    return max(shares)


def lr_ceiling(lr_max, used):
    """The KL rule's ceiling anneals linearly to 2 % of lr_max over the budget."""
    return lr_max * max(1.0 - used, 0.02)


def explained_variance(prediction, target):
    """1 - Var(target - prediction) / Var(target): 1 a perfect critic, 0 a constant one."""
    var = target.var()
    return float("nan") if var == 0 else float(1 - (target - prediction).var() / var)


# ---- Training: rollout -> advantages -> update -> log ---------------------------------------------

class Rollout:
    """Preallocated storage of one rollout, S steps x B envs: obs {key: (S, B, ...)}, action (S, B, A),
    logp, value (the critic's normalised output), reward (with bootstrap), env_reward, done (S, B)."""

    def __init__(self, obs, S, A, device):
        B = next(iter(obs.values())).shape[0]
        self.obs = {k: torch.zeros((S, *v.shape), dtype=v.dtype, device=device) for k, v in obs.items()}
        self.action = torch.zeros(S, B, A, device=device)
        self.logp, self.value, self.reward, self.env_reward, self.done = (
            torch.zeros(S, B, device=device) for _ in range(5))

    def flat(self):
        """The observations as one batch of S * B samples."""
        return {k: v.flatten(0, 1) for k, v in self.obs.items()}


def to_device(obs, device):
    return {k: v.to(device) for k, v in obs.items()}


@torch.no_grad()
def collect_rollout(env, policy, value_norm, obs, rollout, gamma, episodes):
    """S steps of every env with sampled actions into `rollout`, finished episodes into `episodes`;
    returns the observation after the last step."""
    device = rollout.action.device
    finals = []   # (step, truncated (B,), final observations of those envs)
    for s in range(rollout.action.shape[0]):
        mean, log_std, value = policy(obs)
        action = mean + log_std.exp() * torch.randn_like(mean)
        next_obs, reward, terminated, truncated, info = env.step(action.clamp(-1, 1))
        reward, truncated = reward.to(device), truncated.to(device)
        if truncated.any():  # the true final observation, not the reset one
            finals.append((s, truncated, {k: v[truncated] for k, v in to_device(info["final_obs"], device).items()}))
        for key, v in obs.items():
            rollout.obs[key][s] = v
        rollout.action[s], rollout.logp[s], rollout.value[s] = action, gaussian_log_prob(mean, log_std, action), value
        rollout.reward[s] = rollout.env_reward[s] = reward
        rollout.done[s] = (terminated.to(device) | truncated).float()
        if "episode" in info:
            episodes["length"] += list(info["episode"]["length"])
            episodes["success"] += list(info["episode"]["success"])
        obs = to_device(next_obs, device)
    if finals:   # the policy is fixed during the rollout: the final values in one forward at its end
        final_obs = {k: torch.cat([f[2][k] for f in finals]) for k in finals[0][2]}
        values = value_norm.denormalize(policy(final_obs)[2]).split([int(f[1].sum()) for f in finals])
        for (s, truncated, _), value in zip(finals, values):
            final_value = torch.zeros_like(rollout.reward[s])
            final_value[truncated] = value
            rollout.reward[s] = bootstrap_truncated(rollout.env_reward[s], truncated, final_value, gamma)
    return obs


def rollout_advantages(policy, value_norm, rollout, obs, args):
    """GAE in reward units (values denormalised with the statistics they were predicted under);
    obs is the observation after the last step. Returns advantages, returns (S, B)."""
    with torch.no_grad():
        last_value = value_norm.denormalize(policy(obs)[2])
    values = value_norm.denormalize(rollout.value)
    return compute_gae(rollout.reward, values, rollout.done, last_value, args.gamma, args.gae_lambda)


def set_lr(optimizer, state, lr):
    state["lr"] = lr
    for group in optimizer.param_groups:   # the bias parameters' group at lr_scale times the rest
        group["lr"] = lr * group.get("lr_scale", 1.0)


def ppo_update(policy, optimizer, value_norm, rollout, advantages, returns, args, state):
    """Clipped PPO epochs over full minibatches of the rollout; the KL rule sets the learning rate
    after each epoch. Returns the logged numbers. Why the normalisers update where they do, and
    what the value clip is around: docs/training.md."""
    obs, n, A = rollout.flat(), advantages.numel(), rollout.action.shape[-1]
    b_action, b_logp, b_adv = rollout.action.flatten(0, 1), rollout.logp.flatten(), advantages.flatten()
    explained = explained_variance(value_norm.denormalize(rollout.value), returns)   # before this update
    value_norm.update(returns, all_sum_)
    b_target, b_value = value_norm.normalize(returns.flatten()), rollout.value.flatten()
    ceiling = lr_ceiling(args.lr_max, budget_used(state, args))
    set_lr(optimizer, state, min(state["lr"], ceiling))                  # the first epoch obeys the ceiling too
    log = {"kl_per_epoch": [], "policy_loss": [], "value_loss": [], "clipfrac": []}
    for _ in range(args.epochs):
        perm, epoch_kls = torch.randperm(n, device=b_adv.device), []
        for i in range(0, n - args.minibatch + 1, args.minibatch):   # full minibatches only
            idx = perm[i: i + args.minibatch]
            mean, log_std, value = policy({k: v[idx] for k, v in obs.items()})
            out = ppo_losses(gaussian_log_prob(mean, log_std, b_action[idx]), b_logp[idx],
                             normalize_advantages(b_adv[idx]), value, b_value[idx], b_target[idx], args.clip)
            if "first_ratio_dev" not in log:  # before any gradient step: must be 0 (float noise)
                log["first_ratio_dev"] = (out["ratio"] - 1).abs().max().item()
            bounds = (torch.relu(mean - 1.1) ** 2 + torch.relu(-1.1 - mean) ** 2).sum(-1).mean()
            entropy = (log_std.expand_as(mean) + 0.5 * math.log(2 * math.pi * math.e)).sum(-1).mean()
            loss = (out["policy_loss"] + args.value_coef * out["value_loss"] + args.bounds_coef * bounds
                    - args.entropy_coef * entropy)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            average_gradients(policy)
            nn.utils.clip_grad_norm_(policy.parameters(), args.max_grad_norm)
            optimizer.step()
            epoch_kls.append(out["approx_kl"].item())
            for key in ("policy_loss", "value_loss", "clipfrac"):
                log[key].append(out[key].item())
        kl = all_reduce_float(np.mean(epoch_kls)) / world_size()   # the same on every rank: one lr
        log["kl_per_epoch"].append(kl)
        # per action dimension: a threshold on the summed KL would shrink with the action count
        set_lr(optimizer, state, kl_adapted_lr(state["lr"], kl / A, args.kl_target, ceiling))
    policy.update_normalizer(obs, all_sum_)
    log["explained_variance"] = explained
    return {k: (float(np.mean(v)) if isinstance(v, list) and k != "kl_per_epoch" else v) for k, v in log.items()}


COLUMNS = ["iteration", "env_steps", "steps_per_s", "env_reward", "episode_length", "success_rate", "kl",
           "kl_per_epoch", "lr", "first_ratio_dev", "clipfrac", "explained_variance", "policy_loss", "value_loss",
           "seconds"]


def seconds_left(state, args):
    """Training seconds until the budget is used, at the run's mean rate so far."""
    used = budget_used(state, args)
    return state["seconds"] * max(1.0 - used, 0.0) / used if used > 0 else float("nan")


def write_log(csv_path, state, log, rollout, episodes, seconds, left_s=float("nan")):
    """One printed line and one progress.csv row per iteration (rank 0's envs; steps/s of all ranks)."""
    recent = {k: v[-200:] for k, v in episodes.items()}
    row = {"iteration": state["iteration"], "env_steps": state["env_steps"],
           "steps_per_s": rollout.reward.numel() * world_size() / seconds,
           "env_reward": rollout.env_reward.mean().item(),
           "episode_length": float(np.mean(recent["length"])) if recent["length"] else float("nan"),
           "success_rate": float(np.mean(recent["success"])) if recent["success"] else float("nan"),
           "kl": log["kl_per_epoch"][-1], "kl_per_epoch": " ".join(f"{k:.4g}" for k in log["kl_per_epoch"]),
           "lr": state["lr"], "seconds": state["seconds"],
           **{k: log[k] for k in ("first_ratio_dev", "clipfrac", "explained_variance", "policy_loss", "value_loss")}}
    print(f"it {row['iteration']:4d}  steps {row['env_steps']:8d}  {row['steps_per_s']:6.0f} steps/s  "
          f"reward {row['env_reward']:6.3f}  ep_len {row['episode_length']:6.1f}  success {row['success_rate']:.2f}  "
          f"kl {row['kl']:.4f}  lr {state['lr']:.1e}  clipfrac {row['clipfrac']:.3f}  "
          f"ev {row['explained_variance']:.2f}  left {left_s / 60:5.1f} min", flush=True)
    with open(csv_path, "a", newline="") as f:
        csv.writer(f).writerow([row[c] for c in COLUMNS])


def fresh_state(args):
    """Counters, budget used, the KL rule's lr and the budget quarters whose snapshot is saved."""
    return {"iteration": 0, "env_steps": 0, "seconds": 0.0, "lr": args.lr, "curve_points": 0}


def setup_run(args):
    """A run's env, learner, counters and folder, fresh or from its checkpoint (--resume); a folder that
    holds a checkpoint only with --overwrite."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        dist.init_process_group("cpu:gloo,cuda:nccl" if args.device == "cuda" else "gloo")   # scalars stay on the CPU
    precision, precision_why = resolve_precision(args.precision, args.device)
    rank = get_rank()
    device = torch.device(f"cuda:{os.environ.get('LOCAL_RANK', '0')}" if args.device == "cuda" else args.device)
    args = dataclasses.replace(args, precision=precision)        # the checkpoint keeps what ran
    torch.manual_seed(args.seed)                       # the same initial weights on every rank
    run_dir = args.resume or args.out or os.path.join(   # the name bench.py table gives the run
        "runs", f"{tasks.task_label(args.task)}_{args.hand}_{args.policy}_s{args.seed}")
    if not args.resume and not args.overwrite and os.path.isfile(os.path.join(run_dir, "checkpoint.pt")):
        raise UsageError(f"{run_dir} already holds a trained run: continue it with --resume {run_dir}, train "
                         f"elsewhere with --out DIR, or replace it with --overwrite")
    resume = load_checkpoint(os.path.join(run_dir, "checkpoint.pt")) if args.resume else None
    env = open_env(args, num_envs=args.envs, seed=args.seed + rank, nthread=args.physics_threads,
                   start_perturbation=args.frame0_share > 0, frame0_share=args.frame0_share)
    if rank == 0:
        os.makedirs(run_dir, exist_ok=True)  # after the env, so that a bad reference file leaves no folder
    policy, value_norm, optimizer = make_learner(dataclasses.replace(args, device=str(device)), env)
    state = fresh_state(args)
    if resume is not None:
        check_compatible(resume, args, env, run_dir)
        restore(resume, policy, value_norm, optimizer, env)
        state = {**state, **resume["state"]}
    if rank > 0:  # own action noise and start frames, also when resuming with another world size
        torch.manual_seed(args.seed + 1000 * rank + state["iteration"])
        env.rng, env.start_rng, env.frame0_rng = (np.random.default_rng([args.seed, rank, state["iteration"], k])
                                                  for k in range(3))
    for t in policy.state_dict().values() if dist.is_initialized() else ():
        dist.broadcast(t, 0)                            # rank 0's weights and buffers on every rank
    prov = provenance(dataclasses.replace(args, device=str(device)), precision_why)
    if rank == 0:
        budget = " and ".join(([f"{args.steps:,} env steps"] if args.steps else [])
                              + ([f"{args.minutes:g} min"] if args.minutes else []))
        print(f"run {run_dir}: task {args.task}, hand {args.hand}, policy {args.policy}"
              f"{'' if args.policy == 'mlp' else ' (' + args.preset + ')'}, {physgraph.count_parameters(policy):,} "
              f"parameters, {args.envs} envs x {world_size()} ranks, {env.num_actions} actions, "
              f"{len(env.graph['token_type'])} tokens, budget {budget}, precision {precision} ({precision_why})\n"
              f"  {provenance_line(prov)}", flush=True)
    return args, device, run_dir, env, policy, value_norm, optimizer, state, prov, resume is not None


def train(args):
    """Train args.policy on args.task (under torchrun: this rank's share); Ctrl-C writes the checkpoint.
    Returns {checkpoint (None if interrupted), policy, state}."""
    args, device, run_dir, env, policy, value_norm, optimizer, state, prov, resumed = setup_run(args)
    main_rank, path = get_rank() == 0, lambda name: os.path.join(run_dir, name)
    if main_rank:
        keep_logged(run_dir, state, fresh=not resumed)
    save = (lambda name="checkpoint.pt": save_checkpoint(path(name), policy, value_norm, optimizer, state, args,
                                                         env, prov)) if main_rank else (lambda name=None: None)
    episodes = {"length": [], "success": []}
    try:
        if budget_used(state, args) < 1.0:
            obs = to_device(env.reset(), device)
            if not resumed:  # statistics of the start states, so that the first update is not on raw inputs
                policy.update_normalizer(obs, all_sum_)
            rollout = Rollout(obs, args.horizon, env.num_actions, device)
        while budget_used(state, args) < 1.0:
            t_start = time.time()
            obs = collect_rollout(env, policy, value_norm, obs, rollout, args.gamma, episodes)
            advantages, returns = rollout_advantages(policy, value_norm, rollout, obs, args)
            log = ppo_update(policy, optimizer, value_norm, rollout, advantages, returns, args, state)
            seconds = all_reduce_float(time.time() - t_start, dist.ReduceOp.MAX)   # the slowest rank's
            state["iteration"] += 1
            state["env_steps"] += rollout.reward.numel() * world_size()
            state["seconds"] += seconds
            if main_rank:
                write_log(path("progress.csv"), state, log, rollout, episodes, seconds, seconds_left(state, args))
            episodes = {k: v[-200:] for k, v in episodes.items()}
            while (args.curve_episodes and not args.no_eval and state["curve_points"] < CURVE_POINTS - 1
                   and budget_used(state, args) >= (state["curve_points"] + 1) / CURVE_POINTS):
                save(snapshot_name(state["curve_points"] + 1))   # the weights at this quarter, for the curve
                state["curve_points"] += 1
            if state["iteration"] % args.checkpoint_every == 0:
                save()
    except KeyboardInterrupt:   # an iteration cut short in its rollout or update is not counted
        save()
        if main_rank:
            print(f"interrupted: checkpoint written to {path('checkpoint.pt')}; continue with --resume {run_dir}")
        return {"checkpoint": None, "policy": policy, "state": state}
    save()
    if world_size() > 1:
        dist.barrier()                                 # the checkpoint is written: the other ranks are done
    if main_rank:
        print(f"trained {state['env_steps']} env steps in {state['seconds'] / 60:.1f} min; checkpoint "
              f"{path('checkpoint.pt')}", flush=True)
        if not args.no_eval:   # in processes of their own: a finished run never fails on its report
            if run_tool("tools.evaluate", run_dir) != 0:
                print(f"evaluation failed; retry with python -m tools.evaluate {run_dir}", flush=True)
            elif not args.no_report and run_tool("tools.report", os.path.abspath(run_dir)) != 0:
                print(f"report not written; retry with --report {run_dir}", flush=True)
    return {"checkpoint": path("checkpoint.pt"), "policy": policy, "state": state}


def keep_logged(run_dir, state, fresh):
    """Only the checkpoint's iterations in progress.csv and its snapshots (a resumed run logs each once);
    a fresh run (also --overwrite) starts without the former run's checkpoint and outputs."""
    progress, text = os.path.join(run_dir, "progress.csv"), io.StringIO()
    with open(progress, "a+", newline="") as f:
        f.seek(0)
        csv.writer(text).writerows([COLUMNS] + [row for row in list(csv.reader(f))[1:] if int(row[0]) <= state["iteration"]])
    write_atomic(progress, text.getvalue())
    stale = [snapshot_name(k) for k in range(state["curve_points"] + 1, CURVE_POINTS)]
    outputs = ["checkpoint.pt", "curve.csv", "evaluation.json", "evaluation.md", "report.html"]  # --overwrite
    for name in stale + (outputs if fresh else []):
        if os.path.exists(os.path.join(run_dir, name)):
            os.remove(os.path.join(run_dir, name))


def snapshot_name(k):
    """The checkpoint file of the weights at k/4 of the budget (4/4: checkpoint.pt)."""
    return f"snapshot_{k}of{CURVE_POINTS}.pt" if k < CURVE_POINTS else "checkpoint.pt"


def write_atomic(path, text):
    """A text file written through a temporary file and a rename: readers never see half of it."""
    with open(path + ".tmp", "w", newline="") as f:   # newline="": text (and CSV) lines as given
        f.write(text)
    os.replace(path + ".tmp", path)


# ---- Checkpoints ----------------------------------------------------------------------------------

ENV_RNGS = (("rng", "env"), ("start_rng", "env_start"), ("frame0_rng", "env_frame0"))   # (Env attribute, key)


def run_meta(args, env):
    return {"task": args.task, "hand": args.hand, "reference": args.reference, "policy": args.policy,
            "preset": args.preset, "tokens": args.tokens, "num_actions": env.num_actions,
            "node_names": list(env.graph["node_names"]), "token_dim": list(env.graph["token_dim"]),
            "flat_dim": env.flat_dim}


def save_checkpoint(path, policy, value_norm, optimizer, state, args, env, prov):
    """Weights, normalisers, optimiser, counters, settings and RNG states, written atomically."""
    rng = {key: getattr(env, name).bit_generator.state for name, key in ENV_RNGS}
    torch.save({"policy": policy.state_dict(), "value_norm": value_norm.state_dict(), "provenance": prov,
                "optimizer": optimizer.state_dict(), "state": dict(state), "args": dataclasses.asdict(args),
                "meta": run_meta(args, env), "rng": {"torch": torch.get_rng_state(), **rng}}, f"{path}.tmp")
    os.replace(f"{path}.tmp", path)  # atomic: a crash never leaves a half-written checkpoint


def restore(ckpt, policy, value_norm, optimizer, env):
    """Weights, normalisers, optimiser and RNG states of a checkpoint, in place."""
    policy.load_state_dict(ckpt["policy"])
    value_norm.load_state_dict(ckpt["value_norm"])
    optimizer.load_state_dict(ckpt["optimizer"])
    torch.set_rng_state(ckpt["rng"]["torch"])
    for name, key in ENV_RNGS:
        getattr(env, name).bit_generator.state = ckpt["rng"][key]


def load_checkpoint(path):
    """A checkpoint of this ppo.py (with provenance and a token layout); anything else in one line."""
    if not os.path.isfile(path):
        raise UsageError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # a truncated or foreign file
        raise UsageError(f"cannot read checkpoint {path}: {exc}") from None
    if not (isinstance(ckpt, dict) and "provenance" in ckpt and "tokens" in ckpt.get("args", {})):
        raise UsageError(f"{path} is not a checkpoint of this version of ppo.py (older ones are not read): train again")
    return ckpt


def check_compatible(ckpt, args, env, path, other_task_ok=False):
    """The checkpoint's hand, reference, policy, preset, tokens and node structure are the run's (its task
    too unless other_task_ok: zero-shot evaluation)."""
    meta, want = ckpt["meta"], run_meta(args, env)
    for key in ("hand", "reference", "policy", "preset", "tokens") + (() if other_task_ok else ("task",)):
        if meta[key] != want[key] and not (key == "preset" and meta["policy"] == "mlp"):
            raise UsageError(f"checkpoint {path} is for {key} '{meta[key]}', not '{want[key]}'")
    structure = lambda m: (m["node_names"][:-2], len(m["node_names"]), m["token_dim"], m["num_actions"], m["flat_dim"])
    if structure(meta) != structure(want):   # what the weights depend on: hand links, sizes (not the parts' names)
        raise UsageError(f"checkpoint {path} (task {meta['task']}) has another node structure (hand links, token "
                         f"or action sizes) than task {want['task']}")


# ---- Many processes (torchrun) -------------------------------------------------------------------
# gradients averaged, normaliser statistics pooled, the KL and the clock shared; one process skips it

def get_rank():
    return dist.get_rank() if dist.is_initialized() else 0


def world_size():
    return dist.get_world_size() if dist.is_initialized() else 1


def all_sum_(tensor):
    """In place: the sum of `tensor` over ranks."""
    if dist.is_initialized():
        dist.all_reduce(tensor)
    return tensor


def all_reduce_float(value, op=dist.ReduceOp.SUM):
    """A number summed (or with op=MAX: the largest) over ranks."""
    t = torch.tensor([float(value)], dtype=torch.float64)
    if dist.is_initialized():
        dist.all_reduce(t, op=op)
    return float(t[0])


def average_gradients(module):
    """One flattened all-reduce: every rank then holds the gradient of the pooled minibatch."""
    if dist.is_initialized():
        params = [p for p in module.parameters() if p.requires_grad]
        flat = all_sum_(torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).flatten()
                                   for p in params])).div_(world_size())
        for p, g in zip(params, flat.split([p.numel() for p in params])):
            p.grad = g.view_as(p).clone()


# ---- The command line: flags checked before anything is written -----------------------------------

class OneLineParser(argparse.ArgumentParser):
    """argparse, with its errors raised as one-line UsageErrors instead of a usage block."""

    def error(self, message):
        raise UsageError(message)


def parse_args(argv=None):
    """Args from the command line, and the names of the flags the user gave."""
    parser = OneLineParser(description=__doc__.split("\n")[0])
    for f in dataclasses.fields(Args):
        option, meta = f"--{f.name.replace('_', '-')}", f.metadata
        text = f"{meta['help']} (default: {f.default!r})".replace("%", "%%")   # argparse %-formats help
        if isinstance(f.default, bool):
            parser.add_argument(option, action="store_const", const=True, default=None, help=text)
        else:
            parser.add_argument(option, type=type(f.default), choices=meta["choices"], default=None, help=text)
    given = {k: v for k, v in vars(parser.parse_args(argv)).items() if v is not None}
    return Args(**given), set(given)


def check_choice(kind, value, valid):
    if value not in valid:
        plural = kind[:-1] + "ies" if kind.endswith("y") else kind + "s"
        raise UsageError(f"unknown {kind} '{value}'; valid {plural}: {', '.join(valid)}")


def validate(args):
    """What argparse cannot check alone, one line each (exit code 2), before anything is written."""
    if args.task.endswith(".npz") and not os.path.isfile(args.task):
        raise UsageError(f"reference file not found: {args.task}")
    if not args.task.endswith(".npz") and args.task not in tasks.names():
        raise UsageError(f"unknown task '{args.task}'; valid tasks: {', '.join(tasks.names())} (or a reference .npz)")
    for f in dataclasses.fields(Args):   # choices and ranges again: Args may come from a checkpoint, not argparse
        value, (low, high) = getattr(args, f.name), f.metadata["range"]
        if f.metadata["choices"]:
            check_choice({"tokens": "token layout"}.get(f.name, f.name), value, f.metadata["choices"])
        if low is not None and not (math.isfinite(value) and low <= value and (high is None or value <= high)):
            bound = f"from {low} to {high}" if high is not None else f"{low} or more"
            raise UsageError(f"argument --{f.name.replace('_', '-')}: must be {bound}; got {value}")
    if args.steps == 0 and args.minutes == 0:
        raise UsageError("--steps and --minutes are both 0: give at least one budget")
    if args.lr > args.lr_max:
        raise UsageError(f"--lr must be at most --lr-max = {args.lr_max}; got {args.lr}")
    if args.minibatch > args.envs * args.horizon:
        raise UsageError(f"--minibatch must be at most --envs x --horizon = {args.envs * args.horizon}; got {args.minibatch}")
    if args.device == "cuda" and args.precision == "bf16":
        raise UsageError("--precision bf16 is PhysGraph's CPU autocast path; with --device cuda use fp32 or auto")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda, but torch sees no CUDA device here; use --device cpu")
    if args.variant and not (args.eval or args.play):   # checked against its task in tools/evaluate.py
        raise UsageError("--variant is for evaluation (--eval or --play): a run trains on its task itself")


# ---- Precision and provenance: what a number depends on besides the flags -------------------------

def native_bf16(device="cpu"):
    """Whether this CPU runs bf16 natively (AVX512-BF16, AMX); on CUDA False (bf16 is CPU autocast)."""
    return not device.startswith("cuda") and bool(torch.cpu._is_avx512_bf16_supported()
                                                   or torch.cpu._is_amx_tile_supported())


def resolve_precision(precision, device="cpu"):
    """The precision a run uses ('bf16' | 'fp32') and why."""
    if precision != "auto":
        return precision, f"--precision {precision}"
    if device.startswith("cuda"):
        return "fp32", "auto: bf16 here is CPU autocast; on CUDA the policy runs fp32"
    return (("bf16", "auto: this CPU runs bf16 natively (AVX512-BF16 or AMX)") if native_bf16(device) else
            ("fp32", "auto: this CPU has no native bf16 (no AVX512-BF16 or AMX: it would be emulated)"))


def provenance(args, precision_why=""):
    """Code ('+dirty': tracked files differ from the commit), libraries, machine, threads, precision."""
    commit, cpu = "unknown", None
    with contextlib.suppress(OSError, subprocess.SubprocessError):   # --exclude=*: the commit, never a tag's name
        commit = subprocess.run(["git", "describe", "--always", "--abbrev=12", "--dirty=+dirty", "--exclude=*"],
                                cwd=os.path.dirname(os.path.abspath(__file__)), capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip() or "unknown"
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), None)
    return {"commit": commit, "python": platform.python_version(), "torch": torch.__version__,
            "mujoco": envlib.mujoco.__version__, "numpy": np.__version__,
            "cpu": cpu or platform.processor() or platform.machine() or "unknown",
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "native_bf16": native_bf16(args.device),
            "device": args.device, "threads": args.threads, "physics_threads": args.physics_threads,
            "precision": args.precision, "precision_why": precision_why or f"--precision {args.precision}"}


def provenance_line(prov):
    """provenance() in one line, for logs and Markdown."""
    return (f"commit {prov['commit']}; python {prov['python']}, torch {prov['torch']}, mujoco {prov['mujoco']}, "
            f"numpy {prov['numpy']}; {prov['cpu']} ({prov['cpu_capability']}); {prov['threads']} torch / "
            f"{prov['physics_threads']} physics threads; precision {prov['precision']} ({prov['precision_why']})")


# ---- Tools run in their own processes, folders, main ----------------------------------------------

def run_tool(module, *argv):
    """python -m MODULE ARGV in a process of its own (ppo.py imports nothing from tools/); its exit code."""
    here = os.path.dirname(os.path.abspath(__file__))
    path = os.pathsep.join([here] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))
    sys.stdout.flush()
    return subprocess.run([sys.executable, "-m", module, *argv], env={**os.environ, "PYTHONPATH": path}).returncode


def open_env(args, **kwargs):
    """envlib.Env of args' task (or its --variant), hand, reference recipe and token layout (a bad reference
    file, or a reference that cannot be built: UsageError)."""
    try:
        return envlib.Env(tasks.get(args.task, args.variant) if args.variant else args.task, args.hand,
                          reference=args.reference, tokens=args.tokens, **kwargs)
    except (tasks.ReferenceFileError, tasks.ReferenceBuildError) as exc:
        raise UsageError(str(exc)) from None


RESUME_OVERRIDES = ("resume", "steps", "minutes", "device", "threads", "physics_threads", "no_eval", "no_report",
                    "eval_episodes", "precision")   # what --resume may change; the rest is the run's own


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args, explicit = parse_args(argv)
        if args.list_tasks:
            print(tasks.table())
            return 0
        validate(args)
        torch.set_num_threads(args.threads)
        if args.eval or args.play:   # in tools/ (ppo.py imports nothing from tools/), with the same flags
            return run_tool("tools.evaluate" if args.eval else "tools.play", *argv)
        if args.report:
            return run_tool("tools.report", args.report)
        if args.resume:  # the run's own settings, except budget, device, threads and the evaluation
            ckpt = load_checkpoint(os.path.join(args.resume, "checkpoint.pt"))
            args = Args(**{**ckpt["args"], **{k: getattr(args, k) for k in RESUME_OVERRIDES
                                              if k in explicit or k == "resume"}})
            validate(args)
        train(args)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
