"""Compact PPO for PhysGraph and its baselines, and the command line: train, evaluate, play.

    python ppo.py --task spread_bread --envs 64     # train: --steps env steps, into runs/spread_bread_artimano_physgraph_s0
    python ppo.py --eval runs/spread_bread_artimano_physgraph_s0/checkpoint.pt
    python ppo.py --resume runs/spread_bread_artimano_physgraph_s0   # continue an interrupted run
    python ppo.py --play runs/spread_bread_artimano_physgraph_s0/checkpoint.pt
    python ppo.py --report runs/spread_bread_artimano_physgraph_s0   # runs/.../report.html (also after training)
    python ppo.py --list-tasks                      # tasks, tools, objects, zero-shot pairs
    python ppo.py --eval runs/cut_bread_artimano_physgraph_s0/checkpoint.pt --task cut_apple   # zero-shot
    python ppo.py --task my_reference.npz                       # train on a reference file (README)
    torchrun --nproc_per_node 2 ppo.py --task spread_bread --envs 32   # one policy, 2 processes

One loop, top to bottom, one small function per stage: collect_rollout -> compute_gae ->
ppo_update -> log / checkpoint; the PPO maths are small pure functions beside it, each tested on
hand-computed numbers. How each stage works and why: docs/training.md ("The loop").
"""
import argparse
import csv
import dataclasses
import io
import json
import math
import os
import platform
import signal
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


def flag(default, help, low=None, high=None, what=""):
    """One command-line flag of Args: its default, one line of help and, for a number, its valid
    range [low, high] (None: unbounded on that side) and what it is, for the error message."""
    return field(default=default, metadata={"help": help, "range": (low, high, what)})


@dataclass
class Args:
    task: str = flag("spread_bread", "task name (see --list-tasks) or a reference .npz (see docs/tasks.md)")
    hand: str = flag("artimano", "hand model: artimano, shadow, allegro or inspire (see hands/)")
    reference: str = flag("demonstration", "reference recipe: demonstration (capture-like errors) | clean")
    policy: str = flag("physgraph", "physgraph | nobias | mlp")
    preset: str = flag("cpu", "PhysGraph size preset: cpu | paper")
    layers: int = flag(0, "PhysGraph transformer layers (0: the preset's)", 0, None, "a number of layers (0: the preset's)")
    prior_scale: float = flag(1.0, "factor on PhysGraph's initial bias priors (serial, synergy, contact, geometric)", 0.0, None, "a factor")
    no_contact_bias: bool = flag(False, "ablation: PhysGraph's edge term never sees contacts (its other bias terms as usual)")
    tokens: str = flag("release", "token layout: release (as the authors' code: fingertip forces in the hand's state token, per-link contact only through the bias) | current (also contact in each link token)")
    precision: str = flag("auto", "PhysGraph tokenizer and transformer matmuls: bf16 (autocast) | fp32 | auto (bf16 where the CPU or GPU runs it natively, else fp32)")
    envs: int = flag(64, "number of parallel environments", 1, None, "a number of environments")
    steps: int = flag(409600, "env steps of the whole run, the learning-rate schedule's length (0: limited by --minutes only)", 0, None, "a number of env steps (0: no step limit)")
    minutes: float = flag(0.0, "optional cap on the training minutes of the whole run, before the final evaluation (0: none)", 0.0, None, "a number of minutes (0: no time limit)")
    seed: int = flag(0, "random seed (env start frames, policy init, sampling)", 0, None, "a seed")
    device: str = flag("cpu", "cpu | cuda: where the policy and PPO update run")
    out: str = flag("", "run folder (default runs/<task>_<hand>_<policy>_s<seed>)")
    overwrite: bool = flag(False, "train into a run folder that already holds a checkpoint, replacing that run")
    resume: str = flag("", "run folder to continue from its checkpoint")
    eval: str = flag("", "checkpoint to evaluate (prints the table and exits)")
    play: str = flag("", "checkpoint to watch in the MuJoCo viewer")
    report: str = flag("", "run folder: write its report.html (curves, table, attention, rendered episode) and exit")
    frame0_share: float = flag(0.5, "share of training episodes that start at perturbed frame 0 (the evaluation's headline start), the rest at random frames", 0.0, 1.0, "a share")
    horizon: int = flag(32, "rollout steps per env per iteration", 1, None, "a number of rollout steps")
    epochs: int = flag(4, "PPO epochs over each rollout", 1, None, "a number of epochs")
    minibatch: int = flag(512, "samples per gradient step (at most envs x horizon)", 2, None, "a number of samples")
    lr: float = flag(5e-4, "initial learning rate (adapted by KL)", 0.0, None, "a learning rate")
    lr_max: float = flag(1e-3, "ceiling of the KL-adapted learning rate, annealed to 2 % of itself over the budget", 0.0, None, "a learning rate")
    bias_lr_scale: float = flag(1.0, "learning rate of the PhysGraph bias parameters, relative to the rest", 0.0, None, "a learning-rate factor")
    kl_target: float = flag(0.002, "KL per action dimension per epoch that the learning rate aims at", 1e-12, None, "a KL")
    log_std_init: float = flag(-3.0, "initial log std of the Gaussian policy (all policies)", -20.0, 2.0, "a log std")
    gamma: float = flag(0.99, "discount", 0.0, 1.0, "a discount")
    gae_lambda: float = flag(0.95, "GAE lambda", 0.0, 1.0, "a GAE lambda")
    clip: float = flag(0.2, "PPO ratio and value clip", 1e-6, None, "a clip range")
    value_coef: float = flag(2.0, "value loss weight", 0.0, None, "a loss weight")
    entropy_coef: float = flag(0.0, "entropy bonus weight", 0.0, None, "a loss weight")
    bounds_coef: float = flag(1e-3, "penalty on action means beyond +-1.1", 0.0, None, "a loss weight")
    max_grad_norm: float = flag(1.0, "gradient clipping norm", 1e-12, None, "a gradient norm")
    checkpoint_every: int = flag(10, "iterations between checkpoints", 1, None, "a number of iterations")
    eval_episodes: int = flag(64, "episodes per row of the evaluation table", 1, None, "a number of episodes")
    curve_episodes: int = flag(32, "episodes of the learning-curve checks (SR from perturbed frame 0, mean actions) at 1/4, 1/2, 3/4 and all of the budget, in curve.csv (0: none)", 0, None, "a number of episodes (0: no curve checks)")
    no_eval: bool = flag(False, "skip every evaluation: the curve checks, and the table and the report at the end of training")
    no_report: bool = flag(False, "skip report.html at the end of training (written after the evaluation table)")
    threads: int = flag(2, "torch CPU threads", 1, None, "a number of threads")
    physics_threads: int = flag(2, "MuJoCo batch threads", 1, None, "a number of threads")
    list_tasks: bool = flag(False, "print the tasks (tool, object, duration, zero-shot pairs) and exit")


class UsageError(Exception):
    """Bad input from the command line: printed as one line, exit code 2."""


# ---------------------------------------------------------------------------------------------
# Policies

def make_policy(name, env, preset=None, log_std_init=Args.log_std_init, precision="fp32", device="cpu", layers=0,
                prior_scale=1.0, contact_bias=True):
    """A module whose forward(obs) gives (mean, log_std, value) for env's observations
    (precision 'auto' is resolved for `device`; layers 0: the preset's; prior_scale multiplies
    the preset's initial bias priors; contact_bias False: the edge term never sees contacts)."""
    check_choice("policy", name, POLICIES)
    if name == "mlp":
        return physgraph.MLPPolicy(env.flat_dim, env.num_actions, log_std_init=log_std_init)
    preset = preset or "cpu"
    check_choice("preset", preset, physgraph.PRESETS)
    check_choice("precision", precision, PRECISIONS)
    base = physgraph.PRESETS[preset]
    cfg = dataclasses.replace(base, use_bias=(name == "physgraph"), log_std_init=log_std_init,
                              bf16=(resolve_precision(precision, device)[0] == "bf16"), n_layers=layers or base.n_layers,
                              contact_edges=contact_bias,
                              **{k: prior_scale * getattr(base, k) for k in PRIORS})
    return physgraph.PhysGraphPolicy(env.graph, env.num_actions, cfg)


PRIORS = ("serial_prior", "synergy_prior", "contact_prior", "geometric_prior")   # scaled by --prior-scale


def policy_options(args):
    """make_policy's keyword arguments from a run's Args."""
    return {"preset": args.preset, "log_std_init": args.log_std_init, "precision": args.precision,
            "device": args.device, "layers": args.layers, "prior_scale": args.prior_scale,
            "contact_bias": not args.no_contact_bias}


def make_learner(args, env):
    """The policy of args, its value normaliser and its optimiser, on args.device."""
    device = torch.device(args.device)
    policy = make_policy(args.policy, env, **policy_options(args)).to(device)
    bias = list(policy.bias.parameters()) if getattr(policy, "bias", None) is not None else []
    bias_ids = {id(p) for p in bias}
    others = [p for p in policy.parameters() if id(p) not in bias_ids]
    scales = [1.0] + ([args.bias_lr_scale] if bias else [])            # the bias parameters' own group
    groups = [{"params": ps, "lr_scale": k, "lr": args.lr * k} for ps, k in zip((others, bias), scales)]
    return policy, ValueNorm().to(device), torch.optim.Adam(groups, lr=args.lr, eps=1e-5)


class ValueNorm(physgraph.RunningNorm):
    """Running mean/std of returns (the observation normaliser's statistics, on a scalar): the
    value head predicts normalised returns. Unlike observations, returns are not clamped."""

    def __init__(self):
        super().__init__(())

    def normalize(self, x):
        return ((x - self.mean) / self.var.sqrt().clamp_min(1e-4)).float()

    def denormalize(self, x):
        return (x * self.var.sqrt().clamp_min(1e-4) + self.mean).float()


# ---------------------------------------------------------------------------------------------
# PPO maths: small pure functions (tested on hand-computed examples)

def gaussian_log_prob(mean, log_std, action):
    """log N(action; mean, exp(log_std)^2), summed over action dimensions: (..., A) -> (...)."""
    log_std = log_std.expand_as(mean)
    return (-0.5 * ((action - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def bootstrap_truncated(reward, truncated, final_value, gamma):
    """An episode cut by the end of the reference (truncated) goes on in the value of its true
    final observation: reward + gamma V(final). A terminated one (a failure) gets nothing."""
    return reward + gamma * final_value * truncated.to(reward.dtype)


def compute_gae(rewards, values, dones, last_value, gamma, lam):
    """Generalised advantage estimation. rewards, values, dones (S, B); last_value (B,) the value
    of the observation after the last step. done[s] cuts the recursion after step s (its reward
    already holds any bootstrap). Returns advantages (S, B) and returns = advantages + values."""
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


def normalize_advantages(adv, all_reduce=None):
    """(adv - mean) / (std + 1e-8), the statistics over this minibatch (of every rank, with
    `all_reduce`: a sum over processes, in place)."""
    moments = torch.stack([adv.new_tensor(float(adv.numel())), adv.sum(), adv.square().sum()])
    if all_reduce is not None:
        all_reduce(moments)
    n, mean = moments[0], moments[1] / moments[0]
    std = ((moments[2] - n * mean ** 2) / (n - 1)).clamp_min(0.0).sqrt()       # unbiased, as Tensor.std
    return (adv - mean) / (std + 1e-8)


def ppo_losses(logp, old_logp, adv, value, old_value, target, clip):
    """Clipped surrogate and clipped value loss (values in normalised units; old_value is what
    the critic output during the rollout). Returns a dict of scalars: policy_loss, value_loss,
    approx_kl (the k3 estimate E[(r - 1) - log r], unbiased and >= 0), clipfrac."""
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
    """The KL rule (rl_games): above 2x the target the learning rate falls by 1.5x (not below
    `floor`), below half the target it rises by 1.5x; never above `ceiling`."""
    if kl_per_dim > 2 * kl_target:
        lr = max(lr / 1.5, floor)
    elif kl_per_dim < 0.5 * kl_target:
        lr = lr * 1.5
    return min(lr, ceiling)


def budget_used(state, args):
    """Share of the whole run's budget used: training minutes or env steps, whichever is further
    (both counted over the whole run, across resumes)."""
    shares = []
    if args.minutes > 0:
        shares.append(state["seconds"] / (60 * args.minutes))
    if args.steps > 0:
        shares.append(state["env_steps"] / args.steps)
    return max(shares)


def lr_ceiling(lr_max, used):
    """The ceiling of the KL rule anneals linearly to 2 % of lr_max over the budget, so that late
    updates settle instead of undoing what was learnt."""
    return lr_max * max(1.0 - used, 0.02)


def explained_variance(prediction, target):
    """1 - Var(target - prediction) / Var(target): 1 a perfect critic, 0 a constant one."""
    var = target.var()
    return float("nan") if var == 0 else float(1 - (target - prediction).var() / var)


# ---------------------------------------------------------------------------------------------
# Training: rollout -> advantages -> update -> log

class Rollout:
    """Preallocated storage of one rollout, S steps x B envs: obs {key: (S, B, ...)}, action
    (S, B, A), logp, value (the critic's normalised output), reward (with bootstrap), env_reward
    (the env's own reward), done (S, B)."""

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
    """S steps of every env with sampled actions; fills `rollout`, appends finished episodes'
    lengths and successes to `episodes` and returns the observation after the last step."""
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
    """GAE on the rollout in reward units (values denormalised with the statistics they were
    predicted under); obs is the observation after the last step. Returns advantages, returns (S, B)."""
    with torch.no_grad():
        last_value = value_norm.denormalize(policy(obs)[2])
    values = value_norm.denormalize(rollout.value)
    return compute_gae(rollout.reward, values, rollout.done, last_value, args.gamma, args.gae_lambda)


def set_lr(optimizer, state, lr):
    state["lr"] = lr
    for group in optimizer.param_groups:   # the bias parameters' group at lr_scale times the rest
        group["lr"] = lr * group.get("lr_scale", 1.0)


def ppo_update(policy, optimizer, value_norm, rollout, advantages, returns, args, state, comm=None):
    """Clipped PPO epochs over the rollout; the KL rule sets the learning rate after each epoch.
    The value normaliser takes this rollout's returns first (the critic learns the targets in the
    statistics it is read with next); the observation normaliser only after the update, so that
    the update sees the statistics its rollout was collected under (first ratio exactly 1).
    The value clip is a trust region around the critic's own output during the rollout (in the
    statistics it was read with), not around the old value re-expressed in the new statistics.
    Only full minibatches are used (a ragged remainder would weigh a few samples like many).
    With several ranks each passes its own rollout: minibatches, normalisers and the KL are pooled.
    Returns the logged numbers."""
    comm = comm or SINGLE
    obs, n, A = rollout.flat(), advantages.numel(), rollout.action.shape[-1]
    b_action, b_logp, b_adv = rollout.action.flatten(0, 1), rollout.logp.flatten(), advantages.flatten()
    explained = explained_variance(value_norm.denormalize(rollout.value), returns)   # the critic before this update
    value_norm.update(returns, comm.sum_)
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
                             normalize_advantages(b_adv[idx], comm.sum_), value, b_value[idx], b_target[idx],
                             args.clip)
            if "first_ratio_dev" not in log:  # before any gradient step: must be 0 (float noise)
                log["first_ratio_dev"] = (out["ratio"] - 1).abs().max().item()
            bounds = (torch.relu(mean - 1.1) ** 2 + torch.relu(-1.1 - mean) ** 2).sum(-1).mean()
            entropy = (log_std.expand_as(mean) + 0.5 * math.log(2 * math.pi * math.e)).sum(-1).mean()
            loss = (out["policy_loss"] + args.value_coef * out["value_loss"] + args.bounds_coef * bounds
                    - args.entropy_coef * entropy)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            comm.average_gradients(policy)
            nn.utils.clip_grad_norm_(policy.parameters(), args.max_grad_norm)
            optimizer.step()
            epoch_kls.append(out["approx_kl"].item())
            for key in ("policy_loss", "value_loss", "clipfrac"):
                log[key].append(out[key].item())
        kl = comm.mean(np.mean(epoch_kls))                     # the same on every rank: one learning rate
        log["kl_per_epoch"].append(kl)
        # per action dimension: a threshold on the summed KL would shrink with the action count
        set_lr(optimizer, state, kl_adapted_lr(state["lr"], kl / A, args.kl_target, ceiling))
    policy.update_normalizer(obs, comm.sum_)
    log["explained_variance"] = explained
    return {k: (float(np.mean(v)) if isinstance(v, list) and k != "kl_per_epoch" else v) for k, v in log.items()}


COLUMNS = ["iteration", "env_steps", "steps_per_s", "env_reward", "episode_length", "success_rate", "kl",
           "kl_per_epoch", "lr", "first_ratio_dev", "clipfrac", "explained_variance", "policy_loss", "value_loss",
           "seconds"]


def fresh_state(args):
    """What a run carries across resumes besides weights: counters, budget used, KL-rule lr."""
    return {"iteration": 0, "env_steps": 0, "seconds": 0.0, "lr": args.lr, "episodes": 0, "successes": 0,
            "curve_points": 0}


class StopOnCtrlC:
    """Ctrl-C asks the run to stop after the current iteration, so that the checkpoint never holds
    half an update; a second Ctrl-C quits at once (the last periodic checkpoint stays)."""

    def __enter__(self):
        self.asked, self.previous = False, None
        try:
            self.previous = signal.signal(signal.SIGINT, self._ask)
        except ValueError:  # not the main thread: Ctrl-C does not reach this run
            pass
        return self

    def _ask(self, *_):
        if self.asked:
            raise KeyboardInterrupt
        self.asked = True
        print("\nstopping after this iteration (Ctrl-C again to quit now)", flush=True)

    def __exit__(self, *exc):
        if self.previous is not None:
            signal.signal(signal.SIGINT, self.previous)


@dataclass
class Run:
    """What a training run is made of once set up (`setup_run`): its settings (precision resolved),
    processes, folder, env, learner, counters and provenance."""
    args: Args
    comm: "Comm"
    run_dir: str
    env: object
    device: torch.device
    policy: nn.Module
    value_norm: ValueNorm
    optimizer: torch.optim.Optimizer
    state: dict
    prov: dict
    resumed: bool


def setup_run(args):
    """The run of `args`, fresh or from its checkpoint (--resume); refuses to train into a folder
    that holds a checkpoint unless --overwrite. Prints the run's first line."""
    comm = Comm.from_env(args.device)
    precision, precision_why = resolve_precision(args.precision, args.device)
    args = dataclasses.replace(args, precision=precision)        # the checkpoint keeps what ran
    torch.manual_seed(args.seed)                       # the same initial weights on every rank
    run_dir = args.resume or args.out or default_run_dir(args)
    if not args.resume and not args.overwrite and os.path.isfile(os.path.join(run_dir, "checkpoint.pt")):
        raise UsageError(f"{run_dir} already holds a trained run: continue it with --resume {run_dir}, train "
                         f"elsewhere with --out DIR, or replace it with --overwrite")
    resume = load_checkpoint(os.path.join(run_dir, "checkpoint.pt")) if args.resume else None
    env = open_env(args, num_envs=args.envs, seed=args.seed + comm.rank, nthread=args.physics_threads,
                   start_perturbation=args.frame0_share > 0, frame0_share=args.frame0_share)
    if comm.main:
        os.makedirs(run_dir, exist_ok=True)  # after the env, so that a bad reference file leaves no folder
    device = torch.device(f"cuda:{comm.local_rank}" if args.device == "cuda" else args.device)
    policy, value_norm, optimizer = make_learner(dataclasses.replace(args, device=str(device)), env)
    state = fresh_state(args)
    if resume is not None:
        check_compatible(resume, args, env, run_dir)
        restore(resume, policy, value_norm, optimizer, env)
        state = {**state, **resume["state"]}
    if comm.rank > 0:  # own action noise and start frames, also when resuming with another world size
        torch.manual_seed(args.seed + 1000 * comm.rank + state["iteration"])
        env.rng, env.start_rng, env.frame0_rng = (np.random.default_rng([args.seed, comm.rank, state["iteration"], k])
                                                  for k in range(3))
    comm.broadcast_(policy)
    prov = provenance(dataclasses.replace(args, device=str(device)), precision_why)
    run = Run(args, comm, run_dir, env, device, policy, value_norm, optimizer, state, prov, resume is not None)
    if comm.main:
        print(run_header(run), flush=True)
    return run


def run_header(run):
    """The run's first line (what trains, on what, for how long, in which precision and why) and
    its provenance."""
    a = run.args
    budget = " and ".join(([f"{a.steps:,} env steps"] if a.steps else []) + ([f"{a.minutes:g} min"] if a.minutes else []))
    return (f"run {run.run_dir}: task {a.task}, hand {a.hand}, policy {a.policy}"
            f"{'' if a.policy == 'mlp' else ' (' + a.preset + ')'}, {physgraph.count_parameters(run.policy):,} "
            f"parameters, {a.envs} envs x {run.comm.world} ranks, {run.env.num_actions} actions, "
            f"{len(run.env.graph['token_type'])} tokens, budget {budget}, precision {a.precision} "
            f"({run.prov['precision_why']})\n  {provenance_line(run.prov)}")


def count_iteration(state, rollout, episodes, finished_before, seconds, world):
    """The run's counters after one iteration (steps of every rank, the slowest rank's seconds)."""
    state["iteration"] += 1
    state["env_steps"] += rollout.reward.numel() * world
    state["seconds"] += seconds
    state["episodes"] += len(episodes["length"]) - finished_before
    state["successes"] += int(np.sum(episodes["success"][finished_before:]))


def train(args):
    """Train `args.policy` on `args.task` (under torchrun: this rank's share of the run). Returns
    {checkpoint, policy, state} (the checkpoint None if interrupted)."""
    run = setup_run(args)
    args, comm, state, policy, env = run.args, run.comm, run.state, run.policy, run.env
    ckpt_path, csv_path = os.path.join(run.run_dir, "checkpoint.pt"), os.path.join(run.run_dir, "progress.csv")
    if comm.main:
        keep_logged(run.run_dir, state)

    def save():
        if comm.main:
            save_checkpoint(ckpt_path, policy, run.value_norm, run.optimizer, state, args, env, run.prov)

    episodes = {"length": [], "success": []}
    with StopOnCtrlC() as stop:
        if budget_used(state, args) < 1.0:
            obs = to_device(env.reset(), run.device)
            if not run.resumed:  # statistics of the start states, so that the first update is not on raw inputs
                policy.update_normalizer(obs, comm.sum_)
            rollout = Rollout(obs, args.horizon, env.num_actions, run.device)
        while budget_used(state, args) < 1.0 and not comm.max(stop.asked):   # every rank stops after one iteration
            t_start, finished_before = time.time(), len(episodes["length"])
            obs = collect_rollout(env, policy, run.value_norm, obs, rollout, args.gamma, episodes)
            advantages, returns = rollout_advantages(policy, run.value_norm, rollout, obs, args)
            log = ppo_update(policy, run.optimizer, run.value_norm, rollout, advantages, returns, args, state, comm)
            seconds = comm.max(time.time() - t_start)  # the slowest rank's: every rank sees one budget
            count_iteration(state, rollout, episodes, finished_before, seconds, comm.world)
            if comm.main:
                write_log(csv_path, state, log, rollout, episodes, seconds, comm.world, seconds_left(state, args))
            episodes = {k: v[-200:] for k, v in episodes.items()}
            if comm.main and not args.no_eval:   # outside the timed iteration; own env and seed: training unchanged
                curve_checks(policy, dataclasses.replace(args, device=str(run.device)), state, run.run_dir)
            if state["iteration"] % args.checkpoint_every == 0:
                save()
    save()
    if stop.asked:
        if comm.main:
            print(f"interrupted: checkpoint written to {ckpt_path}; continue with --resume {run.run_dir}")
        return {"checkpoint": None, "policy": policy, "state": state}
    finish_run(run, ckpt_path)
    return {"checkpoint": ckpt_path, "policy": policy, "state": state}


def finish_run(run, ckpt_path):
    """After the budget: the evaluation table (evaluation.json/.md) and the report, on rank 0."""
    args, state = run.args, run.state
    if run.comm.main:
        print(f"trained {state['env_steps']} env steps in {state['seconds'] / 60:.1f} min; checkpoint {ckpt_path}")
    if run.comm.main and not args.no_eval:
        print(evaluation_table(run.policy.eval(), dataclasses.replace(args, device=str(run.device)), args.policy,
                               run.run_dir, run.prov), flush=True)
        if not args.no_report and write_report(run.run_dir) != 0:   # a finished, evaluated run never fails on its report
            print(f"report not written; retry with --report {run.run_dir}", flush=True)
    if run.comm.world > 1:
        dist.barrier()                                 # the other ranks wait for rank 0's table


CURVE_POINTS = 4          # learning-curve checks at 1/4, 2/4, 3/4 and 4/4 of the budget
CURVE_COLUMNS = ["env_steps", "budget_share", "success", "E_t", "episodes"]


def curve_checks(policy, args, state, run_dir):
    """The learning-curve checks that the budget used so far has reached: SR and E_t from
    perturbed frame 0 with mean actions over args.curve_episodes episodes, one row each in
    RUN_DIR/curve.csv. evaluate() steps its own env with its own seed and draws no random
    numbers for mean actions, so the training run is the same with and without them."""
    path = os.path.join(run_dir, "curve.csv")
    while args.curve_episodes and state["curve_points"] < CURVE_POINTS and \
            budget_used(state, args) >= (state["curve_points"] + 1) / CURVE_POINTS:
        state["curve_points"] += 1
        m = evaluate(policy, args, args.curve_episodes, random_start=False)
        new = not os.path.exists(path)
        with open(path, "a", newline="") as f:
            if new:
                csv.writer(f).writerow(CURVE_COLUMNS)
            csv.writer(f).writerow([state["env_steps"], state["curve_points"] / CURVE_POINTS, m["success"], m["E_t"],
                                    args.curve_episodes])
        print(f"curve check {state['curve_points']}/{CURVE_POINTS} at {state['env_steps']} env steps: SR from "
              f"perturbed frame 0 (mean actions, {args.curve_episodes} episodes) {m['success']:.2f}", flush=True)


def kept_rows(rows, iteration=lambda row: int(row[0])):
    """The rows of a run's progress log that its training kept: a resumed run logs again from the
    iteration after its checkpoint, so a row logged again drops the earlier rows from its iteration on."""
    kept = []
    for row in rows:
        while kept and iteration(kept[-1]) >= iteration(row):
            kept.pop()
        kept.append(row)
    return kept


def keep_logged(run_dir, state):
    """progress.csv and curve.csv with the rows of the iterations and checks the checkpoint holds
    only (none for a fresh run: progress.csv a header, no curve.csv), so a resumed run logs each once."""
    progress, curve = os.path.join(run_dir, "progress.csv"), os.path.join(run_dir, "curve.csv")
    iterations = [row for row in kept_rows(csv_rows(progress)) if int(row[0]) <= state["iteration"]]
    write_atomic(progress, csv_text([COLUMNS] + iterations))
    checks = csv_rows(curve)[:state["curve_points"]]
    if checks:
        write_atomic(curve, csv_text([CURVE_COLUMNS] + checks))
    elif os.path.exists(curve):
        os.remove(curve)


def csv_rows(path):
    """A CSV file's rows after its header ([] without the file)."""
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return list(csv.reader(f))[1:]


def csv_text(rows):
    out = io.StringIO()
    csv.writer(out).writerows(rows)
    return out.getvalue()


def seconds_left(state, args):
    """Training seconds until the budget is used, at the run's mean rate so far."""
    used = budget_used(state, args)
    return state["seconds"] * max(1.0 - used, 0.0) / used if used > 0 else float("nan")


def write_log(csv_path, state, log, rollout, episodes, seconds, world=1, left_s=float("nan")):
    """One printed line and one CSV row per iteration (rank 0's). steps_per_s counts every rank;
    env_reward (the env's own mean reward per step, without the bootstrapped values) and success
    (the share of the last 200 finished episodes) are rank 0's envs."""
    recent = {k: v[-200:] for k, v in episodes.items()}
    row = {"iteration": state["iteration"], "env_steps": state["env_steps"],
           "steps_per_s": rollout.reward.numel() * world / seconds,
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


# ---------------------------------------------------------------------------------------------
# Checkpoints

def run_meta(args, env):
    return {"task": args.task, "hand": args.hand, "reference": args.reference, "policy": args.policy, "preset": args.preset,
            "tokens": args.tokens,
            "num_actions": env.num_actions, "node_names": list(env.graph["node_names"]),
            "token_dim": list(env.graph["token_dim"]), "flat_dim": env.flat_dim}


def save_checkpoint(path, policy, value_norm, optimizer, state, args, env, prov=None):
    payload = {"policy": policy.state_dict(), "value_norm": value_norm.state_dict(),
               "optimizer": optimizer.state_dict(), "state": state, "args": dataclasses.asdict(args),
               "meta": run_meta(args, env), "provenance": prov or provenance(args), "rng": {"torch": torch.get_rng_state(), "env": env.rng.bit_generator.state,
                       "env_start": env.start_rng.bit_generator.state, "env_frame0": env.frame0_rng.bit_generator.state}}
    tmp = f"{path}.tmp"
    torch.save(payload, tmp)
    os.replace(tmp, path)  # atomic: a crash never leaves a half-written checkpoint


def restore(ckpt, policy, value_norm, optimizer, env):
    """Weights, normalisers, optimiser and RNG states of a checkpoint, in place."""
    policy.load_state_dict(ckpt["policy"])
    value_norm.load_state_dict(ckpt["value_norm"])
    optimizer.load_state_dict(ckpt["optimizer"])
    torch.set_rng_state(ckpt["rng"]["torch"])
    env.rng.bit_generator.state = ckpt["rng"]["env"]
    env.start_rng.bit_generator.state = ckpt["rng"]["env_start"]
    env.frame0_rng.bit_generator.state = ckpt["rng"]["env_frame0"]


def load_checkpoint(path):
    """A checkpoint of this version of ppo.py (one with provenance and a token layout); an older
    one, a truncated one or another file is refused in one line."""
    if not os.path.isfile(path):
        raise UsageError(f"checkpoint not found: {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # a truncated or foreign file
        raise UsageError(f"cannot read checkpoint {path}: {exc}") from None
    if not (isinstance(ckpt, dict) and "provenance" in ckpt and "tokens" in ckpt.get("args", {})):
        raise UsageError(f"{path} is not a checkpoint of this version of ppo.py (older ones are not read): train again")
    return ckpt


def node_structure(meta):
    """What a policy's weights depend on: hand links, node count, token and action sizes (the
    tool's and object's names may differ, as between a task and its zero-shot variant)."""
    return {"hand links": meta["node_names"][:-2], "node count": len(meta["node_names"]),
            "token sizes": meta["token_dim"], "action size": meta["num_actions"], "flat size": meta["flat_dim"]}


def check_compatible(ckpt, args, env, path, other_task_ok=False):
    """A checkpoint fits this run: same hand, policy and preset, and the same node structure.
    Another task is allowed (zero-shot evaluation) only with other_task_ok."""
    meta, want = ckpt["meta"], run_meta(args, env)
    for key in ("hand", "reference", "policy", "preset", "tokens") + (() if other_task_ok else ("task",)):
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
    """Mean metrics over `episodes` episodes (one per env, its first episode): success, E_t, E_r,
    E_j, E_ft, and return (the sum of the env's own rewards over the episode). Actions are the
    policy's means, or with `sample` drawn from it as in training."""
    env = open_env(args, num_envs=episodes, seed=seed, random_start=random_start,
                   start_perturbation=not random_start)  # frame 0: perturbed starts, so SR is a rate
    obs, device = env.reset(), torch.device(args.device)
    generator = torch.Generator(device).manual_seed(seed)
    keys = ("success", "E_t", "E_r", "E_j", "E_ft")
    metrics, episode_return = {k: np.zeros(episodes) for k in keys}, np.zeros(episodes)
    running = np.ones(episodes, dtype=bool)                                 # still in its first episode
    for _ in range(env.num_frames + 1):
        mean, log_std, _ = policy(to_device(obs, device))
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


EVALUATION_ROWS = (  # (actions, policy, sample): the policy beside its floors
    ("mean", "policy", False), ("mean", "replay", False), ("sampled", "policy", True), ("sampled", "replay", True))
EVALUATION_STARTS = (("frame0", False), ("random", True))   # (start, random_start); frame 0 is perturbed


def evaluation_rows(policy, args):
    """The policy with mean and with sampled actions, beside the zero-action replay with and
    without the same action noise (noise alone can steady a grasp: the fair floor for sampled
    actions is the noisy replay), from perturbed frame 0 and from random start frames.
    Returns a list of dicts: actions, policy ('policy' | 'replay'), start, and evaluate()'s metrics."""
    policy = policy.to(torch.device(args.device)).eval()
    replay = ReplayPolicy(policy.log_std).to(torch.device(args.device))
    rows = []
    for actions, who, sample in EVALUATION_ROWS:
        for start, random_start in EVALUATION_STARTS:
            m = evaluate(policy if who == "policy" else replay, args, args.eval_episodes, random_start, sample=sample)
            rows.append({"actions": actions, "policy": who, "start": start, **m})
    return rows


def evaluation_markdown(rows, label):
    """evaluation_rows() as the Markdown table that training prints at its end."""
    names = {("mean", "policy"): f"{label}, mean", ("mean", "replay"): "zero-action replay",
             ("sampled", "policy"): f"{label}, sampled", ("sampled", "replay"): "replay + the same noise"}
    starts = {"frame0": "frame 0 (perturbed)", "random": "random"}
    lines = ["| actions | start | SR | E_t (cm) | E_r (deg) | E_j (cm) | E_ft (cm) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {names[r['actions'], r['policy']]} | {starts[r['start']]} | {r['success']:.2f} | "
                     f"{r['E_t']:.2f} | {r['E_r']:.1f} | {r['E_j']:.2f} | {r['E_ft']:.2f} |")
    return "\n".join(lines)


def evaluation_table(policy, args, label, run_dir=None, prov=None):
    """Evaluate, return the Markdown table with its provenance line under it; with run_dir also
    write evaluation.json and .md there."""
    prov = prov or provenance(args)
    rows = evaluation_rows(policy, args)
    table = evaluation_markdown(rows, label) + "\n\n" + provenance_line(prov)
    if run_dir:
        meta = {k: getattr(args, k) for k in ("task", "hand", "reference", "policy", "preset", "seed", "eval_episodes")}
        write_atomic(os.path.join(run_dir, "evaluation.json"),
                     json.dumps({**meta, "rows": rows, "provenance": prov}, indent=1))
        write_atomic(os.path.join(run_dir, "evaluation.md"), table + "\n")
    return table


def write_atomic(path, text):
    """Write a text file through a temporary file and a rename: readers never see half of it."""
    with open(path + ".tmp", "w", newline="") as f:   # newline="": text (and CSV) lines as given
        f.write(text)
    os.replace(path + ".tmp", path)


# ---------------------------------------------------------------------------------------------
# Many processes (torchrun): what the ranks share

class Comm:
    """The processes of one training run. Under torchrun (WORLD_SIZE > 1) every rank steps its own
    envs, and the ranks share, through torch.distributed: the gradients (averaged), the
    normalisers' batch statistics (pooled), the KL the learning-rate rule reads (averaged) and the
    budget's clock (the slowest rank's). A single process (world 1) skips all of it."""

    def __init__(self, rank=0, world=1, local_rank=0):
        self.rank, self.world, self.local_rank = rank, world, local_rank
        self.main = rank == 0                          # the rank that logs, checkpoints, evaluates

    @classmethod
    def from_env(cls, device):
        """torchrun's rank and world size from the environment; joins the process group (gloo on
        CPU, NCCL on CUDA) when there is more than one process."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        comm = cls(int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0")))
        if world > 1 and not dist.is_initialized():
            dist.init_process_group("nccl" if device == "cuda" else "gloo")
        return comm

    def sum_(self, tensor):
        """In place: the sum of `tensor` over ranks."""
        if self.world > 1:
            dist.all_reduce(tensor)
        return tensor

    def mean(self, value):
        return float(self.sum_(torch.tensor([float(value)], dtype=torch.float64))[0]) / self.world

    def max(self, value):
        if self.world == 1:
            return value
        t = torch.tensor([float(value)], dtype=torch.float64)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return float(t[0])

    def average_gradients(self, module):
        """One flattened all-reduce: every rank then holds the gradient of the pooled minibatch."""
        if self.world == 1:
            return
        params = [p for p in module.parameters() if p.requires_grad]
        flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).flatten() for p in params])
        self.sum_(flat).div_(self.world)
        for p, g in zip(params, flat.split([p.numel() for p in params])):
            p.grad = g.view_as(p).clone()

    def broadcast_(self, module):
        """Rank 0's parameters and buffers on every rank."""
        if self.world > 1:
            for t in module.state_dict().values():
                dist.broadcast(t, 0)


SINGLE = Comm()


# ---------------------------------------------------------------------------------------------
# The command line: flags checked before anything is written

class OneLineParser(argparse.ArgumentParser):
    """argparse, with its errors raised as one-line UsageErrors instead of a usage block."""

    def error(self, message):
        raise UsageError(message)


def parse_args(argv=None):
    """Args from the command line; `explicit` holds the names of the flags the user gave."""
    parser = OneLineParser(description=__doc__.split("\n")[0])
    for f in dataclasses.fields(Args):
        help_text = f.metadata["help"].replace("%", "%%")   # argparse %-formats help texts
        option, text = f"--{f.name.replace('_', '-')}", f"{help_text} (default: {f.default!r})"
        if isinstance(f.default, bool):
            parser.add_argument(option, action="store_const", const=True, default=None, help=text)
        else:
            parser.add_argument(option, type=type(f.default), default=None, help=text)
    given = {k: v for k, v in vars(parser.parse_args(argv)).items() if v is not None}
    return Args(**given), set(given)


def flag_ranges():
    """{field: (low, high, what)} of every numeric flag of Args."""
    return {f.name: f.metadata["range"] for f in dataclasses.fields(Args) if f.metadata["range"][2]}


def check_choice(kind, value, valid):
    if value not in valid:
        plural = kind[:-1] + "ies" if kind.endswith("y") else kind + "s"
        raise UsageError(f"unknown {kind} '{value}'; valid {plural}: {', '.join(valid)}")


def validate(args):
    """One line for each kind of bad input (UsageError -> exit code 2), before anything is written."""
    if args.task.endswith(".npz"):
        if not os.path.isfile(args.task):
            raise UsageError(f"reference file not found: {args.task}")
    elif args.task not in tasks.names():
        raise UsageError(f"unknown task '{args.task}'; valid tasks: {', '.join(tasks.names())} (or a reference .npz)")
    for kind, value, valid in (("hand", args.hand, envlib.HANDS), ("reference", args.reference, tasks.RECIPES),
                               ("policy", args.policy, POLICIES), ("preset", args.preset, physgraph.PRESETS),
                               ("precision", args.precision, PRECISIONS), ("device", args.device, ("cpu", "cuda")),
                               ("token layout", args.tokens, envlib.TOKEN_LAYOUTS)):
        check_choice(kind, value, valid)
    for name, (low, high, what) in flag_ranges().items():
        value, option = getattr(args, name), f"--{name.replace('_', '-')}"
        if not math.isfinite(value) or value < low or (high is not None and value > high):
            valid = f"from {low} to {high}" if high is not None else f"{low} or more"
            raise UsageError(f"{option} must be {what}, {valid}; got {value}")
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


# ---------------------------------------------------------------------------------------------
# Precision and provenance: what a number depends on besides the flags

def native_bf16(device="cpu"):
    """Whether this CPU runs bf16 matmuls natively: AVX512-BF16 or AMX, torch's own instruction
    checks (elsewhere, AVX-512 without BF16 or AVX2, bf16 is emulated, 2-4x slower than fp32).
    PhysGraph's bf16 path is CPU autocast, so on CUDA the answer is False: the GPU runs fp32."""
    if device.startswith("cuda"):
        return False
    return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())


def resolve_precision(precision, device="cpu"):
    """The precision a run uses ('bf16' | 'fp32') and why: an explicit one as given; 'auto'
    bf16 where the CPU runs it natively, fp32 elsewhere (and on CUDA)."""
    if precision != "auto":
        return precision, f"--precision {precision}"
    if device.startswith("cuda"):
        return "fp32", "auto: bf16 here is CPU autocast; on CUDA the policy runs fp32"
    if native_bf16(device):
        return "bf16", "auto: this CPU runs bf16 natively (AVX512-BF16 or AMX)"
    return "fp32", "auto: this CPU has no native bf16 (no AVX512-BF16 or AMX: it would be emulated)"


def git_commit():
    """The checkout's commit ('+dirty' when tracked files differ from it), or 'unknown'."""
    try:   # --exclude=*: the commit itself, never a tag's name
        done = subprocess.run(["git", "describe", "--always", "--abbrev=12", "--dirty=+dirty", "--exclude=*"],
                              cwd=os.path.dirname(os.path.abspath(__file__)), capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (done.returncode == 0 and done.stdout.strip()) or "unknown"


def cpu_model():
    """The CPU's model name (Linux: /proc/cpuinfo), else what platform reports."""
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
    except OSError:
        names = []
    return (names or [platform.processor() or platform.machine() or "unknown"])[0]


def provenance(args, precision_why=""):
    """What a number depends on besides the flags: code, libraries, machine, threads, precision."""
    return {"commit": git_commit(), "python": platform.python_version(), "torch": torch.__version__,
            "mujoco": envlib.mujoco.__version__, "numpy": np.__version__, "cpu": cpu_model(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "native_bf16": native_bf16(args.device),
            "device": args.device, "threads": args.threads, "physics_threads": args.physics_threads,
            "precision": args.precision, "precision_why": precision_why or f"--precision {args.precision}"}


def provenance_line(prov):
    """provenance() in one line, for logs and Markdown."""
    return (f"commit {prov['commit']}; python {prov['python']}, torch {prov['torch']}, mujoco {prov['mujoco']}, "
            f"numpy {prov['numpy']}; {prov['cpu']} ({prov['cpu_capability']}); {prov['threads']} torch / "
            f"{prov['physics_threads']} physics threads; precision {prov['precision']} ({prov['precision_why']})")


# ---------------------------------------------------------------------------------------------
# Evaluating, watching and reporting a checkpoint; main

def load_for_eval(path, args, explicit=()):
    """Policy of a checkpoint, with the run's own args; flags given explicitly (task, hand,
    policy, preset) must match the checkpoint."""
    ckpt = load_checkpoint(path)
    overrides = {k: getattr(args, k) for k in ("task", "hand", "reference", "policy", "preset", "precision", "tokens")
                 if k in explicit}
    saved = Args(**{**ckpt["args"], **overrides, "eval": args.eval, "play": args.play, "device": args.device,
                    "eval_episodes": args.eval_episodes, "threads": args.threads})
    validate(saved)
    saved = dataclasses.replace(saved, precision=resolve_precision(saved.precision, args.device)[0])
    env = open_env(saved, num_envs=1)
    check_compatible(ckpt, saved, env, path, other_task_ok="task" in explicit)
    policy = make_policy(saved.policy, env, **policy_options(saved))
    policy.load_state_dict(ckpt["policy"])
    return policy.to(torch.device(args.device)).eval(), saved, env


def run_tool(module, *argv):
    """python -m MODULE ARGV in a process of its own (ppo.py imports nothing from tools/), in the
    caller's folder with this file's on the import path. Returns its exit code."""
    here = os.path.dirname(os.path.abspath(__file__))
    path = os.pathsep.join([here] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))
    return subprocess.run([sys.executable, "-m", module, *argv], env={**os.environ, "PYTHONPATH": path}).returncode


def write_report(run_dir):
    """RUN_DIR/report.html of the run's checkpoint, written by tools/report.py. Returns its exit code."""
    return run_tool("tools.report", os.path.abspath(run_dir))


def open_env(args, **kwargs):
    """envlib.Env of args' task, hand, reference recipe and token layout, with a bad reference
    file reported as a usage error."""
    try:
        return envlib.Env(args.task, args.hand, reference=args.reference, tokens=args.tokens, **kwargs)
    except ValueError as exc:
        if args.task.endswith(".npz"):
            raise UsageError(str(exc)) from None
        raise


def default_run_dir(args):
    """runs/<task>_<hand>_<policy>_s<seed>: one folder per run, named as bench.py table names them."""
    return os.path.join("runs", f"{task_label(args.task)}_{args.hand}_{args.policy}_s{args.seed}")


def task_label(task):
    """A task name, or a reference file's name without folder and extension."""
    return os.path.splitext(os.path.basename(task))[0] if task.endswith(".npz") else task


def main(argv=None):
    try:
        args, explicit = parse_args(argv)
        if args.list_tasks:
            print(tasks.table())
            return 0
        validate(args)
        torch.set_num_threads(args.threads)
        if args.eval:
            policy, saved, _ = load_for_eval(args.eval, args, explicit)
            why = resolve_precision(args.precision, args.device)[1] if "precision" in explicit else "the checkpoint's"
            print(evaluation_table(policy, saved, saved.policy, prov=provenance(saved, why)))
        elif args.play:   # the viewer, in tools/ (ppo.py imports nothing from tools/)
            return run_tool("tools.play", *(sys.argv[1:] if argv is None else argv))
        elif args.report:
            return write_report(args.report)
        else:
            if args.resume:  # the run's own settings, except budget, device, threads and the final table
                ckpt = load_checkpoint(os.path.join(args.resume, "checkpoint.pt"))
                keep = {k: getattr(args, k) for k in RESUME_OVERRIDES if k in explicit or k == "resume"}
                args = Args(**{**ckpt["args"], **keep})
                validate(args)
            train(args)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


RESUME_OVERRIDES = ("resume", "steps", "minutes", "device", "threads", "physics_threads", "no_eval", "no_report",
                    "eval_episodes", "precision")


if __name__ == "__main__":
    sys.exit(main())
