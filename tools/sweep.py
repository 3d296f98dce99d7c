"""The graded zero-shot sweep: every finished run of a table, frozen, on each variant of its task's
sweep (tasks.sweep: tool scale, object scale and both at 0.7 to 1.4, other captures' errors), beside
each variant's floors. `python bench.py table --zero-shot --sweep` runs it after training and writes

    OUT/sweep_floors_<task>_<hand>.json   per variant: the zero-action replay's SR of the clean reference
                                          and of the runs' own, or why the variant is left out
    RUN/sweep_<variant>.json              the run's SR from perturbed frame 0 (mean actions) and the share
                                          of its normalised inputs at the normaliser's clip
    OUT/sweep_<task>_<hand>.svg           SR against scale, one line and band per policy, the floor dashed

and the sweep's tables in OUT/table.md. A variant is left out when its reference cannot be built or
its clean replay cannot follow the motion (SR below tools/replay.py's FLOOR_CLEAN_SR). Every
evaluation is tools/evaluate.py's (the same seed and perturbed starts); the task itself is the
sweep's point at scale 1.0 (error seed 0).
"""
import contextlib
import dataclasses
import io
import json
import math
import os
import time

import numpy as np
import torch

import ppo
import tasks
from tools import evaluate, stats
from tools.draw import CHART_PALETTE, FLOOR_COLOR, svg_line_chart, svg_panels
from tools.replay import FLOOR_CLEAN_SR

BASE = ""                    # the variant text of the task itself: scale 1.0, error seed 0
SWEEP_CHART = (360, 300)     # px of one panel (one scale axis)


def sweep_axes(task):
    """The sweep of `task` by axis, each through the task itself: {axis: [(x, variant)]} sorted by x.
    Axes: each scale parameter, all of them together ('tool_scale+object_scale'), ERROR_SEED (x the seed)."""
    scales = [p for p in tasks.variant_parameters(task) if p != tasks.ERROR_SEED]
    axes = {}
    for variant in tasks.sweep(task):
        values = dict(piece.split("=") for piece in variant.split(","))   # {parameter: value text}
        axis = next(iter(values)) if len(values) == 1 else "+".join(scales)
        axes.setdefault(axis, []).append((float(next(iter(values.values()))), variant))
    return {axis: sorted(points + [(0.0 if axis == tasks.ERROR_SEED else 1.0, BASE)]) for axis, points in axes.items()}


def floor_of(task, variant, hand, reference, episodes):
    """One variant's floors, the zero-action replay's SR from perturbed frame 0 of the clean reference
    and of `reference`, and why it is left out ('' when it is in): {"clean", reference, "left_out"}."""
    out, zero = {}, None
    try:
        for recipe in dict.fromkeys(("clean", reference)):
            args = ppo.Args(task=task, variant=variant, hand=hand, reference=recipe)
            if zero is None:   # zero residual actions: as many as the hand has (one small env tells)
                zero = evaluate.ReplayPolicy(torch.zeros(ppo.open_env(args, num_envs=1).num_actions))
            out[recipe] = evaluate.evaluate(zero, args, episodes, random_start=False)["success"]
    except (ValueError, ppo.UsageError) as exc:   # no room to sweep; a reference that fails its checks
        return {"left_out": f"not built: {exc}"}
    low = out["clean"] < FLOOR_CLEAN_SR
    return {**out, "left_out": f"the clean replay's SR {out['clean']:.2f} < {FLOOR_CLEAN_SR}" if low else ""}


def variant_floors(cfg, task, hand):
    """floor_of every variant of the sweep of task on hand, {variant: floors}, kept in
    OUT/sweep_floors_<task>_<hand>.json (measured once, resumable; remeasured for other episodes)."""
    path = os.path.join(cfg.out, f"sweep_floors_{task}_{hand}.json")
    saved = {}
    if os.path.isfile(path):
        with open(path) as f:
            saved = json.load(f)
    same = (saved.get("episodes"), saved.get("reference")) == (cfg.eval_episodes, cfg.reference)
    floors = saved.get("variants", {}) if same else {}
    for variant in [BASE] + tasks.sweep(task):
        if variant not in floors:
            t0 = time.time()
            floors[variant] = floor_of(task, variant, hand, cfg.reference, cfg.eval_episodes)
            ppo.write_atomic(path, json.dumps({"task": task, "hand": hand, "reference": cfg.reference,
                                               "episodes": cfg.eval_episodes, "variants": floors}, indent=1))
            f = floors[variant]
            print(f"sweep floors {tasks.variant_name(task, variant)} ({hand}): "
                  + (f"left out, {f['left_out']}" if f["left_out"] else
                     f"clean {f['clean']:.2f}, {cfg.reference} {f[cfg.reference]:.2f}")
                  + f" ({time.time() - t0:.0f} s)", flush=True)
    return floors


def evaluate_sweep(cfg, results):
    """Every finished run on every variant of its task's sweep that is in, into RUN/sweep_<variant>.json
    (the task itself: sweep_task.json); files with the table's episodes are kept."""
    for task, hand in sorted({(run.task, run.hand) for run in results}):
        floors = variant_floors(cfg, task, hand)
        for run in [r for r in results if (r.task, r.hand) == (task, hand)]:
            checkpoint = os.path.join(cfg.run_dir(run), "checkpoint.pt")
            for variant in [v for v in [BASE] + tasks.sweep(task) if not floors[v]["left_out"]]:
                path = os.path.join(cfg.run_dir(run), f"sweep_{variant or 'task'}.json")
                if os.path.isfile(path):
                    with open(path) as f:
                        if json.load(f).get("episodes") == cfg.eval_episodes:
                            continue
                want = dataclasses.replace(ppo.Args(), task=task, variant=variant, eval=checkpoint,
                                           eval_episodes=cfg.eval_episodes)
                with contextlib.redirect_stdout(io.StringIO()):   # its "variant: ..." line, once per variant
                    policy, saved, env = evaluate.load_for_eval(checkpoint, want, {"task"})
                clip = evaluate.ClipShare(policy, env)
                m = evaluate.evaluate(policy, saved, cfg.eval_episodes, random_start=False, observe=clip)
                record = {"task": task, "variant": variant, "hand": hand, "policy": run.policy, "seed": run.seed,
                          "episodes": cfg.eval_episodes, "success": m["success"], "E_t": m["E_t"],
                          "clip_share": clip.share()}
                ppo.write_atomic(path, json.dumps(record, indent=1))
                print(f"sweep {run.name} -> {tasks.variant_name(task, variant)}: SR {m['success']:.2f}, inputs at the clip "
                      f"{clip.share() * 100:.2f} %", flush=True)


def read_sweep(cfg, results, task, hand):
    """{policy: {variant: {seed: its sweep file}}} of the finished runs of task on hand."""
    found = {}
    for run in sorted(results, key=lambda r: r.seed):
        if (run.task, run.hand) != (task, hand):
            continue
        for variant in [BASE] + tasks.sweep(task):
            path = os.path.join(cfg.run_dir(run), f"sweep_{variant or 'task'}.json")
            if os.path.isfile(path):
                with open(path) as f:
                    found.setdefault(run.policy, {}).setdefault(variant, {})[run.seed] = json.load(f)
    return found


def swept(cfg, results):
    """(task, hand, read_sweep's {policy: {variant: {seed: file}}}, the variant floors) of every task and
    hand of the table with sweep files and floors."""
    for task, hand in cfg.cells():
        path = os.path.join(cfg.out, f"sweep_floors_{task}_{hand}.json")
        found = read_sweep(cfg, results, task, hand)
        if found and os.path.isfile(path):
            with open(path) as f:
                yield task, hand, found, json.load(f)["variants"]


def robustness(points, relative=True):
    """points [(scale, SR)] along one axis, the task itself (1.0) among them: the area under SR against
    log(scale), over the log range, relative to the SR at 1.0 (1: as good everywhere as at home; NaN
    where the SR at 1.0 is 0); with relative=False the area alone (the mean SR over the log range)."""
    x, y = np.log([p[0] for p in points]), np.array([p[1] for p in points])
    home = dict(points).get(1.0, 0.0) if relative else 1.0
    return float(np.trapezoid(y, x) / (x[-1] - x[0]) / home) if home > 0 and len(points) > 1 else math.nan


def scale_points_in(axes, floors):
    """{scale axis: [(scale, variant)]} of the variants that are in (the error-seed axis has no scale);
    the task itself (1.0) is always in. The points robustness integrates over and scales_in names."""
    return {axis: [(x, v) for x, v in points if not floors[v]["left_out"]]
            for axis, points in axes.items() if axis != tasks.ERROR_SEED}


def seed_robustness(per_variant, axes, floors, relative=True):
    """{seed: robustness averaged over the scale axes}, on the variants that are in and that the seed was
    evaluated on; NaN for a seed whose SR at 1.0 is 0 (relative=False: the mean SR over the scales)."""
    out = {}
    for seed in per_variant.get(BASE, {}):
        values = [robustness([(x, per_variant[v][seed]["success"]) for x, v in points
                              if seed in per_variant.get(v, {})], relative)
                  for points in scale_points_in(axes, floors).values()]
        values = [v for v in values if math.isfinite(v)]   # an axis with no variant in besides the task: none
        out[seed] = float(np.mean(values)) if values else math.nan
    return out


def scales_in(task, floors):
    """The scales each axis's area spans on the variants that are in: 'tool_scale 0.9-1.4; ...'. The
    area is over that span, so robustness compares policies on one task and hand, not hands."""
    spans = []
    for axis, points in scale_points_in(sweep_axes(task), floors).items():
        xs = [x for x, _ in points]
        spans.append(f"{axis} {min(xs):g}-{max(xs):g}" if len(xs) > 1 else f"{axis}: none")
    return "; ".join(spans)


def seeds_cell(values):
    """Per-seed fractions as 'mean [95 %] (seed / seed / ...)' in %; a NaN seed (no number: SR 0 at home, or
    no scale variant evaluated yet) shows '-' and is left out of the mean."""
    kept = [v for v in values if math.isfinite(v)]
    mean = stats.format_interval(*stats.mean_interval(kept), digits=0) if kept else "-"
    return f"{mean} ({' / '.join('-' if math.isnan(v) else f'{v * 100:.0f}' for v in values)})"


def sweep_markdown(cfg, results):
    """The sweep's tables in table.md: per task and hand, SR from perturbed frame 0 at each variant per
    policy (mean over seeds [95 % bootstrap interval], the inputs at the clip), beside the variant's
    floors; then each policy's robustness and P(policy > mlp) on it."""
    lines, robust, area, spans = [], {}, {}, {}
    for task, hand, found, floors in swept(cfg, results):
        policies = [p for p in cfg.policies if p in found]
        lines += [f"### {task}, {hand}", "", "| variant | replay SR (%) | clean replay SR (%) | "
                  + " | ".join(f"{p}: SR (%) [95 %] (at the clip, %)" for p in policies) + " |",
                  "|---|---|---|" + "---|" * len(policies)]
        for variant in [BASE] + tasks.sweep(task):
            f = floors.get(variant, {"left_out": "not measured"})
            if f["left_out"]:
                lines.append(f"| {tasks.variant_name(task, variant)} | left out: {f['left_out']} |" + " |" * (len(policies) + 1))
                continue
            cells = []
            for p in policies:
                runs = list(found[p].get(variant, {}).values())
                sr = [r["success"] for r in runs]
                clip = np.mean([r["clip_share"] for r in runs]) * 100 if runs else math.nan
                cells.append(f"{stats.format_interval(*stats.mean_interval(sr))} ({clip:.1f})" if sr else "-")
            lines.append(f"| {tasks.variant_name(task, variant)} | {f[cfg.reference] * 100:.0f} | {f['clean'] * 100:.0f} | "
                         + " | ".join(cells) + " |")
        lines.append("")
        spans[task, hand] = scales_in(task, floors)
        for p in policies:
            robust[task, hand, p] = seed_robustness(found[p], sweep_axes(task), floors)
            area[task, hand, p] = seed_robustness(found[p], sweep_axes(task), floors, relative=False)
    if not lines:
        return []
    head = ["## Zero-shot sweep (`bench.py table --zero-shot --sweep`)", "",
            "Frozen checkpoints on the graded variants of their own task (docs/tasks.md), SR with mean actions "
            f"from perturbed frame 0, {cfg.eval_episodes} episodes per variant and seed; the interval a bootstrap "
            "over seeds (with 3 seeds their min and max). Beside it, the share of the policy's normalised inputs at "
            "the running normaliser's clip: high where a feature nearly constant in training moves on the new part. "
            "Left out: a variant whose reference is not built, or whose clean replay does not follow the motion.", ""]
    tail = ["| task | hand | policy | seeds | scales in | robustness [95 %] (per seed) | P(policy > mlp) [95 %] | "
            "SR over the scales (%) [95 %] (per seed) |", "|---|---|---|---|---|---|---|---|"]
    for (task, hand, p), per_seed in robust.items():
        values = list(per_seed.values())
        kept = [v for v in values if math.isfinite(v)]
        versus = "-"
        mlp = [v for v in robust.get((task, hand, "mlp"), {}).values() if math.isfinite(v)]
        if p != "mlp" and kept and mlp:
            versus = stats.format_interval(*stats.probability_of_improvement_interval({task: kept}, {task: mlp}),
                                           digits=2, scale=1)
        tail.append(f"| {task} | {hand} | {p} | {len(kept)} of {len(values)} | {spans[task, hand]} | "
                    f"{seeds_cell(values)} | {versus} | "
                    f"{seeds_cell(list(area[task, hand, p].values()))} |")
    return head + lines + ["Robustness (%): per seed, the area under SR against log(scale) over each scale axis's "
                           "variants that are in, over the log range, relative to the seed's SR at 1.0, averaged "
                           "over the axes (100: as good on every variant as at home; a seed with SR 0 at 1.0 has "
                           "none; above 100: better on the variants than at home). SR over the scales: the same area "
                           "without dividing by the SR at 1.0, the mean SR over the log range. Scales in: the span "
                           "of each axis's area, which differs between hands where other variants are left out, so "
                           "these numbers compare the policies of one task and hand, not hands.", ""] + tail + [""]


def write_sweep_figures(cfg, results):
    """sweep_<task>_<hand>.svg: one panel per scale axis, SR against scale per policy (the mean over seeds,
    the bootstrap interval as a band) and the replay floor dashed. Returns the paths written."""
    paths = []
    for task, hand, found, floors in swept(cfg, results):
        charts = []
        for axis, points in sweep_axes(task).items():
            points = [(x, v) for x, v in points if not floors.get(v, {"left_out": "-"})["left_out"]]
            if axis == tasks.ERROR_SEED or not points:
                continue
            series = []
            for p in (q for q in cfg.policies if q in found):
                rows = [(x, stats.mean_interval([r["success"] for r in found[p][v].values()])) for x, v in points
                        if found[p].get(v)]
                n = len(found[p].get(BASE, []))
                series.append({"label": f"{p} ({n} seed{'s' if n != 1 else ''})",
                               "color": CHART_PALETTE[cfg.policies.index(p) % len(CHART_PALETTE)],
                               "x": [x for x, _ in rows], "y": [s[0] for _, s in rows],
                               "band_low": [s[1] for _, s in rows], "band_high": [s[2] for _, s in rows]})
            series.append({"label": "zero-action replay", "color": FLOOR_COLOR, "dashed": True,
                           "x": [x for x, _ in points], "y": [floors[v][cfg.reference] for _, v in points]})
            charts.append(svg_line_chart(f"{task} ({hand}): {axis}", "scale", "SR from perturbed frame 0",
                                         series, *SWEEP_CHART, y_range=(0.0, 1.0)))
        if charts:
            path = os.path.join(cfg.out, f"sweep_{task}_{hand}.svg")
            ppo.write_atomic(path, svg_panels(charts, *SWEEP_CHART))
            paths.append(path)
    return paths
