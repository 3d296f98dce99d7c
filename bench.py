"""Benchmarks, printed as `key: value` lines. Ratios are measured in one run, so they survive a
noisy shared machine; each is the median of several repeats, with its spread.

    python bench.py env       # Env.step throughput vs raw mujoco.batch stepping of the same model
    python bench.py params    # PhysGraph (paper preset) vs ManipTrans parameter counts
    python bench.py policy    # forward+backward samples/s of PhysGraph, no-bias and MLP
    python bench.py train     # the training loop vs Env.step alone, and where an iteration's time goes
    python bench.py all       # the four above
    python bench.py bias runs/spread_bread_artimano_physgraph_s0/checkpoint.pt   # do the biases act? (vs init)
    python bench.py table     # the paper's Table I / II (tools/table.py): every task x policy x seed trained, aggregated
    python bench.py table --quick          # a first look: one seed, 40,960 env steps
    python bench.py table --hands shadow,allegro,inspire --tasks cut_bread,scoop_bowl   # Table II
The tooling these use lives in tools/ (diagnostics, table, report, draw, stats); nothing imports bench.py.
"""
import argparse
import dataclasses
import statistics
import sys
import time

import env as envlib  # first: it chooses mujoco's OpenGL backend before mujoco is imported
import mujoco
import mujoco.batch
import numpy as np
import torch

import physgraph
import ppo
from tools import evaluate, table
from tools.diagnostics import measure_biases


def _median_spread(values):
    return statistics.median(values), (max(values) - min(values))


def bench_env(num_envs=64, steps=60, repeats=5, reference=ppo.Args.reference):
    """Env.step (physics, contacts made current, observations, reward, resets) vs raw Batch.step
    of the same batch: the raw run restores the same starting state, replays the same controls
    with plain `step(nstep=SUBSTEPS)` and repeats the env's resets with the MuJoCo calls a reset
    needs (batch.reset of those rows, their recorded start state, batch.forward of those rows),
    so both simulate the same scenes and the ratio is the cost of the env's own code."""
    e = envlib.Env("spread_bread", "artimano", num_envs=num_envs, seed=0, reference=reference)
    e.reset()
    rng = np.random.default_rng(0)
    state_fields = [f for f in ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "time")]
    bound = {f: e.batch.bind(f) for f in state_fields}
    ratios, env_rates, raw_rates, reset_counts = [], [], [], []
    for _ in range(repeats):
        snapshot = {f: v.copy() for f, v in bound.items()}
        actions = torch.as_tensor(rng.uniform(-0.3, 0.3, (steps, num_envs, e.num_actions)), dtype=torch.float32)
        controls, resets = [], []     # per step: the controls applied; the rows reset and their start state
        t0 = time.perf_counter()
        for k in range(steps):
            info = e.step(actions[k])[4]
            controls.append(e._ctrl.copy())
            ids = info["episode"]["env_ids"] if "episode" in info else None
            resets.append(None if ids is None else (ids, bound["qpos"][ids].copy(), bound["qvel"][ids].copy()))
        env_rate = steps * num_envs / (time.perf_counter() - t0)
        after = {f: v.copy() for f, v in bound.items()}
        for f, v in snapshot.items():
            bound[f][:] = v
        e.batch.forward()
        t0 = time.perf_counter()
        for ctrl, reset in zip(controls, resets):
            bound["ctrl"][:] = ctrl
            e.batch.step(nstep=envlib.SUBSTEPS)
            if reset is not None:
                ids, qpos, qvel = reset
                e.batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
                bound["qpos"][ids], bound["qvel"][ids] = qpos, qvel
                e.batch.forward(ids)
        raw_rate = steps * num_envs / (time.perf_counter() - t0)
        for f, v in after.items():  # continue the env from where it was
            bound[f][:] = v
        e.batch.forward()
        ratios.append(env_rate / raw_rate)
        env_rates.append(env_rate)
        raw_rates.append(raw_rate)
        reset_counts.append(sum(len(r[0]) for r in resets if r is not None))
    ratio, spread = _median_spread(ratios)
    print(f"env_envs: {num_envs}")
    print(f"env_resets_per_step: {statistics.median(reset_counts) / steps:.2f}")
    print(f"env_steps_per_s: {statistics.median(env_rates):.0f}")
    print(f"raw_steps_per_s: {statistics.median(raw_rates):.0f}")
    print(f"env_vs_raw: {ratio:.3f}")
    print(f"env_vs_raw_spread: {spread:.3f}")


def bench_params():
    e = envlib.Env("spread_bread", "artimano", num_envs=1)
    n = physgraph.count_parameters(ppo.make_policy("physgraph", e, "paper"))
    m, residual = table.maniptrans_parameters(e)
    print(f"params_physgraph: {n}")
    print(f"params_physgraph_cpu: {physgraph.count_parameters(ppo.make_policy('physgraph', e, 'cpu'))}")
    print(f"params_maniptrans: {m}")
    print(f"params_maniptrans_residual: {residual}")
    print(f"params_ratio: {n / m:.3f}")
    for hand in envlib.HANDS[1:]:   # the paper's 51 % claim per robot hand, on Table II's cut_bread
        e = envlib.Env("cut_bread", hand, num_envs=1)
        n, (m, _) = physgraph.count_parameters(ppo.make_policy("physgraph", e, "paper")), table.maniptrans_parameters(e)
        print(f"params_physgraph_{hand}: {n}")
        print(f"params_maniptrans_{hand}: {m}")
        print(f"params_ratio_{hand}: {n / m:.3f}")


def _samples_per_s(policy, obs, repeats, train=True):
    """Samples/s of forward+backward (train) or of a forward under inference_mode; the first
    call warms up."""
    rates = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        if train:
            mean, log_std, value = policy(obs)
            (mean.square().mean() + value.square().mean() + log_std.sum()).backward()
        else:
            with torch.inference_mode():
                value = policy(obs)[2]
        rates.append(len(value) / (time.perf_counter() - t0))
    return rates[1:]


def _batch_of(obs64, batch):
    return {k: v.repeat((batch // 64,) + (1,) * (v.dim() - 1)) for k, v in obs64.items()}


def bench_policy(batches=(64, 1024), repeats=5, preset="cpu", dtypes=("fp32", "bf16")):
    """Forward+backward samples/s of the three policies; then PhysGraph's PPO minibatch (512,
    forward+backward) and rollout batch (64, inference) in each dtype, interleaved, as ratios."""
    e = envlib.Env("spread_bread", "artimano", num_envs=64, seed=0)
    obs64 = e.reset()
    for _ in range(5):
        obs64, *_ = e.step(torch.zeros(64, e.num_actions))
    for batch in batches:
        obs = _batch_of(obs64, batch)
        times = {}
        for name in ("physgraph", "nobias", "mlp"):
            policy = ppo.make_policy(name, e, preset)
            rates = _samples_per_s(policy, obs, repeats)
            times[name] = [batch / r for r in rates]
            print(f"samples_per_s_{name}_{preset}_b{batch}: {statistics.median(rates):.0f}")
        overhead = [f / n for f, n in zip(times["physgraph"], times["nobias"])]  # repeat by repeat
        med, spread = _median_spread(overhead)
        print(f"bias_overhead_b{batch}: {med:.3f}")
        print(f"bias_overhead_b{batch}_spread: {spread:.3f}")
        if batch == max(batches):
            print(f"bias_overhead: {med:.3f}")
    policies = {}
    for dtype in dtypes:
        policies[dtype] = ppo.make_policy("physgraph", e, preset)
        policies[dtype].cfg = dataclasses.replace(policies[dtype].cfg, bf16=(dtype == "bf16"))
        policies[dtype].update_normalizer(_batch_of(obs64, 512))
    for batch, train, label in ((512, True, "update"), (64, False, "rollout")):
        obs = _batch_of(obs64, batch)
        rates = {dtype: [] for dtype in dtypes}
        for _ in range(repeats):  # interleaved, so that both dtypes see the same machine load
            for dtype, policy in policies.items():
                rates[dtype] += _samples_per_s(policy, obs, 1 if train else 5, train)
        for dtype in dtypes:
            print(f"{label}_samples_per_s_{dtype}_{preset}_b{batch}: {statistics.median(rates[dtype]):.0f}")
        if len(dtypes) == 2:
            ratio, spread = _median_spread([b / f for f, b in zip(rates[dtypes[0]], rates[dtypes[1]])])
            print(f"{label}_{dtypes[1]}_vs_{dtypes[0]}_b{batch}: {ratio:.3f}")
            print(f"{label}_{dtypes[1]}_vs_{dtypes[0]}_b{batch}_spread: {spread:.3f}")


class TimedEnv:
    """An Env whose step() time is summed in `seconds`: the rollout's physics (with the env's
    observation and reward code), apart from the policy's inference."""

    def __init__(self, env):
        self.env, self.seconds = env, 0.0

    def step(self, actions):
        t0 = time.perf_counter()
        out = self.env.step(actions)
        self.seconds += time.perf_counter() - t0
        return out


def bench_train(policy_name, preset="cpu", iterations=3, task="spread_bread", reference=ppo.Args.reference,
                precision=ppo.Args.precision, epochs=ppo.Args.epochs):
    """A few iterations of ppo.py's own training loop at its default flags (after one warm-up
    iteration), split into rollout physics, rollout inference, advantages and update; then, on
    the same env, Env.step alone for as many steps."""
    args = ppo.Args(task=task, policy=policy_name, preset=preset, reference=reference, precision=precision,
                    epochs=epochs)
    e = envlib.Env(args.task, args.hand, num_envs=args.envs, seed=0, nthread=args.physics_threads,
                   reference=reference, start_perturbation=args.frame0_share > 0, frame0_share=args.frame0_share)
    timed = TimedEnv(e)
    policy, value_norm, optimizer = ppo.make_learner(args, e)
    state, episodes = ppo.fresh_state(args), {"length": [], "success": []}
    obs = e.reset()
    policy.update_normalizer(obs)
    rollout = ppo.Rollout(obs, args.horizon, e.num_actions, torch.device(args.device))
    split = {"physics": [], "inference": [], "advantages": [], "update": []}
    for it in range(iterations + 1):
        timed.seconds = 0.0
        t0 = time.perf_counter()
        obs = ppo.collect_rollout(timed, policy, value_norm, obs, rollout, args.gamma, episodes)
        t1 = time.perf_counter()
        advantages, returns = ppo.rollout_advantages(policy, value_norm, rollout, obs, args)
        t2 = time.perf_counter()
        ppo.ppo_update(policy, optimizer, value_norm, rollout, advantages, returns, args, state)
        t3 = time.perf_counter()
        if it > 0:  # the first iteration warms up
            for key, value in zip(split, (timed.seconds, t1 - t0 - timed.seconds, t2 - t1, t3 - t2)):
                split[key].append(value)
    steps = args.envs * args.horizon
    iteration_s = [sum(parts) for parts in zip(*split.values())]
    train_rate = statistics.median(steps / s for s in iteration_s)
    noise = torch.Generator().manual_seed(0)
    env_seconds = []
    for _ in range(iterations):
        t0 = time.perf_counter()
        for _ in range(args.horizon):
            e.step(0.05 * torch.randn(args.envs, e.num_actions, generator=noise))
        env_seconds.append(time.perf_counter() - t0)
    env_rate = statistics.median(steps / s for s in env_seconds)
    label = f"{policy_name}_{preset}" if policy_name != "mlp" else "mlp"
    print(f"train_steps_per_s_{label}: {train_rate:.0f}")
    print(f"env_steps_per_s_{label}: {env_rate:.0f}")
    print(f"train_vs_env_{label}: {train_rate / env_rate:.3f}")
    for key, values in split.items():
        print(f"iteration_{key}_s_{label}: {statistics.median(values):.3f}")


def bench_bias(checkpoint, envs=16, steps=96):
    """measure_biases of a checkpoint's policy, printed."""
    trained, args, e = evaluate.load_for_eval(checkpoint, ppo.Args())
    if args.policy == "mlp":
        raise ppo.UsageError("the MLP has no bias or attention to measure")
    measured = measure_biases(trained, args, e, envs, steps)
    print(f"bias_checkpoint: {checkpoint}")
    print(f"bias_samples: {measured['samples']}")
    for label in ("init", "trained"):
        for key, value in measured[label].items():
            print(f"{label}_{key}: {value:.4g}")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["table"]:
        return table.main(argv[1:])
    parser = argparse.ArgumentParser(description="PhysGraph benchmarks (`bench.py table --help`: the paper's tables)")
    parser.add_argument("what", choices=["env", "params", "policy", "train", "bias", "all", "table"])
    parser.add_argument("checkpoint", nargs="?", help="checkpoint for `bias`")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--preset", default="cpu", help="PhysGraph preset for `policy`")
    parser.add_argument("--reference", default=ppo.Args.reference, help="reference recipe for `env` and `train`")
    parser.add_argument("--precision", default=ppo.Args.precision, choices=ppo.PRECISIONS, help="PhysGraph precision for `train`")
    parser.add_argument("--epochs", type=int, default=ppo.Args.epochs, help="PPO epochs for `train`")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.what in ("env", "all"):
        bench_env(reference=args.reference)
    if args.what in ("params", "all"):
        bench_params()
    if args.what in ("policy", "all"):
        bench_policy(preset=args.preset)
    if args.what in ("train", "all"):
        print(f"train_precision: {ppo.resolve_precision(args.precision)[0]} ({ppo.resolve_precision(args.precision)[1]})")
        print(f"train_epochs: {args.epochs}")
        for name, preset in (("physgraph", "cpu"), ("nobias", "cpu"), ("mlp", "cpu"), ("physgraph", "paper")):
            bench_train(name, preset, reference=args.reference, precision=args.precision, epochs=args.epochs)
    if args.what == "bias":
        if not args.checkpoint:
            parser.error("bias needs a checkpoint: python bench.py bias runs/RUN/checkpoint.pt")
        try:
            bench_bias(args.checkpoint)
        except ppo.UsageError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2


if __name__ == "__main__":
    sys.exit(main())
