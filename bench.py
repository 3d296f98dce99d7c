"""Benchmarks, printed as `key: value` lines. Ratios are measured in one run, so they survive a
noisy shared machine; each is the median of several repeats, with its spread.

    python bench.py env       # Env.step throughput vs raw mujoco.batch stepping of the same model
    python bench.py params    # PhysGraph (paper preset) vs ManipTrans parameter counts
    python bench.py policy    # forward+backward samples/s of PhysGraph, no-bias and MLP
    python bench.py train     # the training loop vs Env.step alone, and where an iteration's time goes
    python bench.py bias runs/spread_bread_physgraph/checkpoint.pt   # do the biases act? (vs init)
    python bench.py all
"""
import argparse
import dataclasses
import statistics
import time

import mujoco
import mujoco.batch
import numpy as np
import torch

import env as envlib
import physgraph
import ppo


def _median_spread(values):
    return statistics.median(values), (max(values) - min(values))


def bench_env(num_envs=64, steps=60, repeats=5, reference=ppo.Args.reference):
    """Env.step (physics, contacts made current, observations, reward, resets) vs raw Batch.step
    of the same batch: the raw run restores the same starting state and replays the same
    controls with plain `step(nstep=SUBSTEPS)`, so both simulate the same scenes."""
    e = envlib.Env("spread_bread", "artimano", num_envs=num_envs, seed=0, reference=reference)
    e.reset()
    rng = np.random.default_rng(0)
    state_fields = [f for f in ("qpos", "qvel", "act", "ctrl", "qacc_warmstart", "time")]
    bound = {f: e.batch.bind(f) for f in state_fields}
    ratios, env_rates, raw_rates = [], [], []
    for _ in range(repeats):
        snapshot = {f: v.copy() for f, v in bound.items()}
        actions = torch.as_tensor(rng.uniform(-0.3, 0.3, (steps, num_envs, e.num_actions)), dtype=torch.float32)
        controls = []
        t0 = time.perf_counter()
        for k in range(steps):
            e.step(actions[k])
            controls.append(e._ctrl.copy())
        env_rate = steps * num_envs / (time.perf_counter() - t0)
        after = {f: v.copy() for f, v in bound.items()}
        for f, v in snapshot.items():
            bound[f][:] = v
        e.batch.forward()
        t0 = time.perf_counter()
        for ctrl in controls:
            bound["ctrl"][:] = ctrl
            e.batch.step(nstep=envlib.SUBSTEPS)
        raw_rate = steps * num_envs / (time.perf_counter() - t0)
        for f, v in after.items():  # continue the env from where it was
            bound[f][:] = v
        e.batch.forward()
        ratios.append(env_rate / raw_rate)
        env_rates.append(env_rate)
        raw_rates.append(raw_rate)
    ratio, spread = _median_spread(ratios)
    print(f"env_envs: {num_envs}")
    print(f"env_steps_per_s: {statistics.median(env_rates):.0f}")
    print(f"raw_steps_per_s: {statistics.median(raw_rates):.0f}")
    print(f"env_vs_raw: {ratio:.3f}")
    print(f"env_vs_raw_spread: {spread:.3f}")


def maniptrans_parameters(e):
    """ManipTrans as the paper counts it: the residual MLP on the full observation plus two frozen
    imitators (the same MLP on one hand's own observation, one hand's actions)."""
    residual = physgraph.count_parameters(physgraph.MLPPolicy(e.flat_dim, e.num_actions))
    g = e.graph
    per_hand = sum(g["token_dim"][t] for t in g["token_type"] if g["token_type_names"][t].startswith("rh_"))
    imitator = physgraph.count_parameters(physgraph.MLPPolicy(per_hand, e.num_actions // 2))
    return residual + 2 * imitator, residual


def bench_params():
    e = envlib.Env("spread_bread", "artimano", num_envs=1)
    n = physgraph.count_parameters(ppo.make_policy("physgraph", e, "paper"))
    m, residual = maniptrans_parameters(e)
    print(f"params_physgraph: {n}")
    print(f"params_physgraph_cpu: {physgraph.count_parameters(ppo.make_policy('physgraph', e, 'cpu'))}")
    print(f"params_maniptrans: {m}")
    print(f"params_maniptrans_residual: {residual}")
    print(f"params_ratio: {n / m:.3f}")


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


def bench_train(policy_name, preset="cpu", iterations=3, task="spread_bread", reference=ppo.Args.reference):
    """A few iterations of ppo.py's own training loop at its default flags (after one warm-up
    iteration), split into rollout physics, rollout inference, advantages and update; then, on
    the same env, Env.step alone for as many steps."""
    args = ppo.Args(task=task, policy=policy_name, preset=preset, reference=reference)
    e = envlib.Env(args.task, args.hand, num_envs=args.envs, seed=0, nthread=args.physics_threads,
                   reference=reference)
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


# ---------------------------------------------------------------------------------------------
# Do the biases act? Measured on a policy over the observations of its own rollout

SENSITIVITY_SHIFT_M = 0.01   # node positions moved by 1 cm (random direction per node and sample)


@torch.no_grad()
def collect_observations(policy, args, envs=16, steps=96, every=8, seed=0):
    """Observations of a mean-action rollout of `policy` on args' task from random start frames,
    one batch every `every` steps: dict of (envs * steps // every, ...) tensors."""
    env = ppo.open_env(args.task, args.hand, args.reference, num_envs=envs, seed=seed, random_start=True)
    obs, kept = env.reset(), []
    for k in range(steps):
        if k % every == 0:
            kept.append({key: v.clone() for key, v in obs.items()})
        obs = env.step(policy(obs)[0].clamp(-1, 1))[0]
    return {key: torch.cat([o[key] for o in kept]) for key in kept[0]}


def _token_mask(graph, node_mask):
    """(N, N) node-pair mask -> (T', T') token-pair mask, 0 on the [POL] row and column."""
    return graph.lift(torch.nn.functional.pad(node_mask.float(), (0, 1, 0, 1)))


def head_groups(cfg):
    """Head indices of the serial, synergy and global groups."""
    serial, synergy = cfg.n_serial_heads, cfg.n_synergy_heads
    return {"serial": list(range(serial)), "synergy": list(range(serial, serial + synergy)),
            "global": list(range(serial + synergy, cfg.n_heads))}


@torch.no_grad()
def attention_statistics(policy, obs, layer=-1):
    """Where a layer's heads put their attention, over the token rows (not [POL]'s): the share of
    each row's mass on pairs with hop distance <= 1 (serial pairs), on synergy pairs (same level,
    same hand, other finger, or self) and, over rows with a contact, on the pairs in contact;
    each beside the share a uniform head would give the same rows. Means over heads of a group."""
    g = policy.graph
    attention = policy(obs, return_attention=True)[3]["attention"][layer][:, :, 1:]   # (B, H, T, T')
    B, H, T, Tp = attention.shape
    pairs = {"serial_pairs": _token_mask(g, g.serial_mask)[1:], "synergy_pairs": _token_mask(g, g.synergy_mask)[1:]}
    contact = g.lift_contact(obs["contact"])[:, 1:]                        # (B, T, T')
    out = {}
    for group, heads in head_groups(policy.cfg).items():
        if not heads:
            continue
        a = attention[:, heads]                                            # (B, h, T, T')
        for name, mask in pairs.items():
            out[f"{group}_on_{name}"] = (a * mask).sum(-1).mean().item()
            out[f"{group}_on_{name}_uniform"] = (mask.sum(-1) / Tp).mean().item()
        rows = contact.sum(-1) > 0                                         # (B, T) rows with a contact
        if rows.any():
            on_contact = (a * contact[:, None]).sum(-1)                    # (B, h, T)
            out[f"{group}_on_contact"] = on_contact.permute(0, 2, 1)[rows].mean().item()
            out[f"{group}_on_contact_uniform"] = (contact.sum(-1)[rows] / Tp).mean().item()
    return out


def token_contact_features(graph):
    """(T, F) bool: the link tokens' contact flag and contact force features (env.link_layout)."""
    slices, _ = envlib.link_layout()
    T, F = len(graph["token_type"]), max(graph["token_dim"])
    mask = torch.zeros(T, F, dtype=torch.bool)
    links = [i for i, t in enumerate(graph["token_type"]) if graph["token_type_names"][t].endswith("_link")]
    for name in ("contact", "contact_force"):
        mask[links, slices[name]] = True
    return mask


@torch.no_grad()
def action_sensitivity(policy, obs, seed=0, token_contact=None):
    """Mean |change of the mean action| when the bias inputs change, relative to the mean |action|:
    every contact removed, every pair set in contact, every node moved 1 cm; and, for scale, the
    tokens swapped with another sample's (contacts and positions kept). With `token_contact` (the
    (T, F) mask of token_contact_features) also the contacts removed from the tokens instead: the
    same information on the other path into the policy."""
    base = policy(obs)[0]                                                  # (B, A)
    scale = base.abs().mean().item()
    generator = torch.Generator().manual_seed(seed)
    direction = torch.randn(obs["pos"].shape, generator=generator)
    direction = direction / direction.norm(dim=-1, keepdim=True)           # (B, N, 3) unit vectors
    N = obs["contact"].shape[-1]
    changed = {
        "no_contacts": {**obs, "contact": torch.zeros_like(obs["contact"])},
        "all_contacts": {**obs, "contact": ~torch.eye(N, dtype=torch.bool).expand_as(obs["contact"])},
        "positions_1cm": {**obs, "pos": obs["pos"] + SENSITIVITY_SHIFT_M * direction},
        "tokens_swapped": {**obs, "tokens": obs["tokens"].roll(1, 0)},
    }
    if token_contact is not None:
        changed["token_contacts_removed"] = {**obs, "tokens": obs["tokens"].masked_fill(token_contact, 0.0)}
    out = {"mean_abs_action": scale}
    for name, o in changed.items():
        out[f"sensitivity_{name}"] = (policy(o)[0] - base).abs().mean().item() / scale
    return out


def bias_parameters(policy):
    """The trained value of every scalar bias parameter and the range of each table."""
    b = policy.bias
    out = {"lambda_spatial": b.lambda_spatial.item(), "lambda_edge": b.lambda_edge.item(),
           "lambda_geometric": b.lambda_geometric.item(), "alpha_serial": b.alpha_serial.item(),
           "alpha_synergy": b.alpha_synergy.item(), "sigma_m": b.log_sigma.exp().item()}
    for name in ("lambda_anatomical", "geometric_weight", "spatial_table", "edge_table", "pol_bias"):
        value = getattr(b, name)
        out[f"{name}_min"], out[f"{name}_max"] = value.min().item(), value.max().item()
    contact_minus_none = b.edge_table[:, physgraph.EDGE_CONTACT] - b.edge_table[:, physgraph.EDGE_NONE]
    out["edge_contact_minus_none_mean"] = contact_minus_none.mean().item()
    return out


def bench_bias(checkpoint, envs=16, steps=96):
    """The three measurements of a checkpoint's policy and, beside them, of a fresh policy with the
    same seed and config (the initialisation), both over the trained policy's rollout."""
    trained, args, e = ppo.load_for_eval(checkpoint, ppo.Args())
    if args.policy == "mlp":
        raise SystemExit("error: the MLP has no bias or attention to measure")
    torch.manual_seed(args.seed)
    fresh = ppo.make_policy(args.policy, e, args.preset).eval()
    fresh.token_norm.load_state_dict(trained.token_norm.state_dict())    # same input statistics
    obs = collect_observations(trained, args, envs, steps)
    print(f"bias_checkpoint: {checkpoint}")
    print(f"bias_samples: {len(obs['tokens'])}")
    for label, policy in (("init", fresh), ("trained", trained)):
        measured = {**action_sensitivity(policy, obs, token_contact=token_contact_features(e.graph)),
                    **attention_statistics(policy, obs)}
        if policy.bias is not None:
            measured.update(bias_parameters(policy))
        for key, value in measured.items():
            print(f"{label}_{key}: {value:.4g}")


def main():
    parser = argparse.ArgumentParser(description="PhysGraph benchmarks")
    parser.add_argument("what", choices=["env", "params", "policy", "train", "bias", "all"])
    parser.add_argument("checkpoint", nargs="?", help="checkpoint for `bias`")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    parser.add_argument("--preset", default="cpu", help="PhysGraph preset for `policy`")
    parser.add_argument("--reference", default=ppo.Args.reference, help="reference recipe for `env` and `train`")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.what in ("env", "all"):
        bench_env(reference=args.reference)
    if args.what in ("params", "all"):
        bench_params()
    if args.what in ("policy", "all"):
        bench_policy(preset=args.preset)
    if args.what in ("train", "all"):
        for name, preset in (("physgraph", "cpu"), ("nobias", "cpu"), ("mlp", "cpu"), ("physgraph", "paper")):
            bench_train(name, preset, reference=args.reference)
    if args.what == "bias":
        if not args.checkpoint:
            parser.error("bias needs a checkpoint: python bench.py bias runs/RUN/checkpoint.pt")
        bench_bias(args.checkpoint)


if __name__ == "__main__":
    main()
