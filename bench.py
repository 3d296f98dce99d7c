"""Benchmarks, printed as `key: value` lines. Ratios are measured in one run, so they survive a
noisy shared machine; each is the median of several repeats, with its spread.

    python bench.py env       # Env.step throughput vs raw mujoco.batch stepping of the same model
    python bench.py params    # PhysGraph (paper preset) vs ManipTrans parameter counts
    python bench.py policy    # forward+backward samples/s of PhysGraph, no-bias and MLP
    python bench.py train     # the training loop vs Env.step alone, and where an iteration's time goes
    python bench.py all
"""
import argparse
import dataclasses
import math
import statistics
import time
from xml.sax.saxutils import escape as xml_escape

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
# SVG line charts, written as text (no plotting dependency): learning curves of `bench.py table`

CHART_MARGIN = {"left": 64, "right": 20, "top": 34, "bottom": 50}   # px around the plot area (legend aside)
CHART_TICKS = 5                    # about this many ticks per axis
CHART_FONT = 12                    # px, tick labels and legend; the title is 2 px larger
CHART_LEGEND_ROW = 18              # px per legend row, under the x label
CHART_BAND_OPACITY = 0.18          # fill opacity of a series' band
CHART_PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")


def nice_ticks(low, high, count=CHART_TICKS):
    """About `count` round tick values (1, 2 or 5 times a power of ten apart) from at or below
    `low` to at or above `high`; an empty range is widened by one unit each side."""
    if not high > low:
        low, high = low - 1.0, high + 1.0
    raw = (high - low) / count
    power = 10.0 ** math.floor(math.log10(raw))
    step = next(m * power for m in (1, 2, 5, 10) if m * power >= raw)
    first, last = math.floor(low / step + 1e-9), math.ceil(high / step - 1e-9)
    return [round(k * step, 12) for k in range(first, last + 1)]


def tick_label(value):
    """A tick value as short text: 0.25, 40, 12k, 1.5k."""
    return f"{value / 1000:g}k" if abs(value) >= 1000 else f"{value:g}"


def _finite_rows(*columns):
    """Rows of floats of equal-length columns, a row with any non-finite entry left out."""
    rows = [tuple(float(v) for v in row) for row in zip(*columns)]
    return [row for row in rows if all(math.isfinite(v) for v in row)]


def _legend_layout(labels, left, right):
    """(x, row) of each legend entry: left to right, wrapped to a new row at `right`."""
    x, row, places = left, 0, []
    for label in labels:
        entry = (3 + 0.6 * len(label)) * CHART_FONT       # swatch, gap, text at ~0.6 em per character
        if x + entry > right and x > left:
            x, row = left, row + 1
        places.append((x, row))
        x += entry
    return places


def svg_line_chart(title, x_label, y_label, series, width=480, height=320):
    """One line chart as an SVG document (text). `series`: a list of dicts with `label`, `x` and
    `y` (equal-length lists), optional `band_low` / `band_high` (a shaded band on the same x, e.g.
    the min and max over seeds) and `color` (default: the palette by position). Non-finite
    points are left out. Each series is one <polyline>, its band one <polygon>; axes get round
    ticks, and the legend sits under the x label (the plot area shrinks to make room)."""
    colors = [s.get("color") or CHART_PALETTE[i % len(CHART_PALETTE)] for i, s in enumerate(series)]
    lines = [_finite_rows(s["x"], s["y"]) for s in series]
    bands = [_finite_rows(s["x"], s["band_low"], s["band_high"]) if "band_low" in s else [] for s in series]
    xs = [row[0] for rows in lines + bands for row in rows]
    ys = [v for rows in lines + bands for row in rows for v in row[1:]]
    x_ticks = nice_ticks(min(xs, default=0.0), max(xs, default=1.0))
    y_ticks = nice_ticks(min(ys, default=0.0), max(ys, default=1.0))
    left, right, top = CHART_MARGIN["left"], width - CHART_MARGIN["right"], CHART_MARGIN["top"]
    legend = _legend_layout([s["label"] for s in series], left, right)
    legend_rows = 1 + max((row for _, row in legend), default=-1)
    bottom = height - CHART_MARGIN["bottom"] - legend_rows * CHART_LEGEND_ROW

    def px_x(x):
        return left + (x - x_ticks[0]) / (x_ticks[-1] - x_ticks[0]) * (right - left)

    def px_y(y):
        return bottom - (y - y_ticks[0]) / (y_ticks[-1] - y_ticks[0]) * (bottom - top)

    def points(rows):
        return " ".join(f"{px_x(x):.1f},{px_y(y):.1f}" for x, y in rows)

    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
           f'viewBox="0 0 {width} {height}" font-family="sans-serif" font-size="{CHART_FONT}">',
           f'<rect width="{width}" height="{height}" fill="white"/>',
           f'<text x="{width / 2:.1f}" y="{top - CHART_FONT}" text-anchor="middle" font-size="{CHART_FONT + 2}">'
           f'{xml_escape(title)}</text>']
    for t in x_ticks:
        out.append(f'<line x1="{px_x(t):.1f}" y1="{top}" x2="{px_x(t):.1f}" y2="{bottom}" stroke="#e5e5e5"/>')
        out.append(f'<text x="{px_x(t):.1f}" y="{bottom + CHART_FONT + 4}" text-anchor="middle">{tick_label(t)}</text>')
    for t in y_ticks:
        out.append(f'<line x1="{left}" y1="{px_y(t):.1f}" x2="{right}" y2="{px_y(t):.1f}" stroke="#e5e5e5"/>')
        out.append(f'<text x="{left - 6}" y="{px_y(t):.1f}" text-anchor="end" dominant-baseline="middle">'
                   f'{tick_label(t)}</text>')
    out.append(f'<rect x="{left}" y="{top}" width="{right - left}" height="{bottom - top}" fill="none" stroke="#444"/>')
    out.append(f'<text x="{(left + right) / 2:.1f}" y="{bottom + 2 * CHART_FONT + 10}" text-anchor="middle">'
               f'{xml_escape(x_label)}</text>')
    out.append(f'<text transform="translate({CHART_FONT + 2},{(top + bottom) / 2:.1f}) rotate(-90)" '
               f'text-anchor="middle">{xml_escape(y_label)}</text>')
    if not xs:
        out.append(f'<text x="{(left + right) / 2:.1f}" y="{(top + bottom) / 2:.1f}" text-anchor="middle" '
                   f'fill="#888">no data</text>')
    for band, color in zip(bands, colors):
        if band:
            outline = points([(x, hi) for x, _, hi in band]) + " " + points([(x, lo) for x, lo, _ in reversed(band)])
            out.append(f'<polygon points="{outline}" fill="{color}" fill-opacity="{CHART_BAND_OPACITY}" stroke="none"/>')
    for line, color in zip(lines, colors):
        out.append(f'<polyline points="{points(line)}" fill="none" stroke="{color}" stroke-width="2"/>')
        if len(line) == 1:  # a lone point draws no line
            out.append(f'<circle cx="{px_x(line[0][0]):.1f}" cy="{px_y(line[0][1]):.1f}" r="3" fill="{color}"/>')
    for s, color, (x, row) in zip(series, colors, legend):
        y = bottom + CHART_MARGIN["bottom"] + (row + 0.5) * CHART_LEGEND_ROW        # rows under the x label
        out.append(f'<line x1="{x:.1f}" y1="{y}" x2="{x + 1.5 * CHART_FONT:.1f}" y2="{y}" stroke="{color}" '
                   f'stroke-width="3"/>')
        out.append(f'<text x="{x + 2 * CHART_FONT:.1f}" y="{y}" dominant-baseline="middle">{xml_escape(s["label"])}</text>')
    out.append("</svg>")
    return "\n".join(out)


def svg_panels(charts, width, height):
    """SVG documents of one size (e.g. from svg_line_chart) side by side in one SVG document."""
    inner = "\n".join(f'<g transform="translate({i * width},0)">\n{chart}\n</g>' for i, chart in enumerate(charts))
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{width * len(charts)}" height="{height}" '
            f'viewBox="0 0 {width * len(charts)} {height}">\n{inner}\n</svg>\n')


def main():
    parser = argparse.ArgumentParser(description="PhysGraph benchmarks")
    parser.add_argument("what", choices=["env", "params", "policy", "train", "all"])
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


if __name__ == "__main__":
    main()
