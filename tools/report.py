"""The run report: RUN_DIR/report.html, one self-contained page (SVG and base64 PNG inline) with
the learning curves, the evaluation table, the acting layer's attention and the bias terms at two
frames of an evaluation episode, and that episode rendered beside the zero-action replay.

    python -m tools.report runs/spread_bread_artimano_physgraph_s0   # also run by ppo.py after training
"""
import copy
import dataclasses
import os
import sys
import time
from xml.sax.saxutils import escape as xml_escape

import env as envlib  # noqa: F401  first: it chooses mujoco's OpenGL backend before mujoco is imported
import mujoco
import numpy as np
import torch

import hands
import physgraph
import ppo
import tasks
from tools.diagnostics import acting_layer, head_groups, measure_biases
from tools.evaluate import ReplayPolicy, load_for_eval
from tools.draw import DIVERGING, MAP_CELL, SEQUENTIAL, heatmap_svg, png_bytes, png_uri, svg_line_chart
from tools.table import read_evaluation, read_progress, trained_steps


# ---------------------------------------------------------------------------------------------
# The run report (python ppo.py --report RUN_DIR): RUN_DIR/report.html, one self-contained page
# (SVG and base64 PNG inline) with the learning curves, the evaluation table, the acting layer's
# attention and the bias terms at two frames of an evaluation episode, and that episode rendered

REPORT_FILE = "report.html"
REPORT_CURVES = (  # progress.csv column, chart title, y label; each over env_steps
    ("env_reward", "env reward", "mean reward per step"), ("success_rate", "success rate", "SR, last 200 episodes"),
    ("episode_length", "episode length", "steps"), ("kl", "KL of the last epoch", "approx KL"),
    ("lr", "learning rate", "lr"))
REPORT_CHART_SIZE = (360, 240)       # px of each learning curve
REPORT_SEED = 1234                   # env seed of the episode: one perturbed frame-0 start for policy and replay
FRAME_HEIGHT, FRAME_WIDTH = 120, 160  # px of a rendered frame
FRAMES_PER_STRIP = 12                # rendered frames of an episode, at most
FRAMES_PER_BAND = 6                  # frames side by side in one band of the strip
FRAME_SPACING_S = 0.25               # seconds between them, at least
CAMERA_AZIMUTH, CAMERA_ELEVATION = 150.0, -30.0   # deg: both hands from the front, above the table
RENDER_SHADOWS = False               # off: software GL (no GPU, e.g. Mesa's llvmpipe) draws them slowly
CAMERA_FRAMING = 1.4                 # camera distance per metre of the nodes' extent at the start
REPORT_VIEW = (CAMERA_AZIMUTH, CAMERA_ELEVATION, CAMERA_FRAMING)   # scene_camera's view of the report
BIAS_TERMS = ("spatial", "edge", "geometric", "anatomical")   # CompositeBias.terms, the [POL] scalar aside


def token_labels(graph):
    """The name of every token, [POL] first: its node's name; a hand's state token by its type (rh_state)."""
    names, types = graph["node_names"], graph["token_type_names"]
    return ["[POL]"] + [types[t] if types[t].endswith("_state") else names[n]
                        for t, n in zip(graph["token_type"], graph["token_node"])]


def token_blocks(graph):
    """Token indices ([POL] first) where a new block starts: the right hand, the left hand, the parts."""
    side = ["pol"] + [graph["token_type_names"][t].split("_")[0] for t in graph["token_type"]]
    block = [s if s in ("pol", *hands.SIDES) else "parts" for s in side]
    return [i for i in range(1, len(block)) if block[i] != block[i - 1]]


@torch.no_grad()
def attention_and_bias(policy, obs):
    """One sample's (obs: a batch of one) attention (H, T', T') in the last layer whose token rows
    reach the action (diagnostics.acting_layer), each row a softmax over the keys; with a bias,
    also the bias (H, T', T') and its terms {name: (H, T', T')}."""
    *_, info = policy(obs, return_attention=True)
    out = {"attention": info["attention"][acting_layer(policy.cfg)][0]}
    if policy.bias is not None:
        out["bias"] = info["bias"][0]
        out["terms"] = {k: v[0] for k, v in policy.bias.terms(obs["contact"], obs["pos"]).items()}
    return out


def gl_unavailable():
    """Why mujoco cannot render in this process, or None where it may. mujoco picks its OpenGL
    backend when it is imported (MUJOCO_GL; env.py sets egl where there is no display): without
    a display, only EGL and OSMesa render."""
    context = getattr(mujoco, "GLContext", None)
    backend = getattr(context, "__module__", "").rsplit(".", 1)[-1]                # egl, osmesa, glfw, ...
    if context is None:
        return "mujoco has no OpenGL context (MUJOCO_GL disables it)"
    if backend == "glfw" and sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
        return "no display, and mujoco was imported without MUJOCO_GL=egl or osmesa"
    return None


def offscreen_renderer(model, height=FRAME_HEIGHT, width=FRAME_WIDTH):
    """(mujoco.Renderer of height x width px, None), or (None, why there is none)."""
    reason = gl_unavailable()
    if reason:
        return None, reason
    try:
        return mujoco.Renderer(model, height, width), None
    except Exception as exc:  # no GL library, no device: the report keeps everything else
        return None, f"mujoco.Renderer failed: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"


def strip_steps(num_frames):
    """Control steps to render: evenly over the episode, FRAMES_PER_STRIP at most, FRAME_SPACING_S
    apart at least; the last is the last step whose state is seen (the end of the reference resets)."""
    last = num_frames - 2
    count = max(1, min(FRAMES_PER_STRIP, int(last / (FRAME_SPACING_S * tasks.FPS)) + 1))
    return sorted(set(np.linspace(0, last, count).round().astype(int).tolist()))


def scene_camera(env, data, view=REPORT_VIEW):
    """A free camera on the centre of the graph's nodes at the start, far enough to see them all;
    view: (azimuth deg, elevation deg, distance per metre of the nodes' extent)."""
    pos = data.xpos[env.node_body]                                                     # (N, 3)
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:] = pos.mean(0)
    camera.distance = view[2] * float((pos.max(0) - pos.min(0)).max())
    camera.azimuth, camera.elevation = view[:2]
    return camera


@torch.no_grad()
def mean_action_episode(policy, args, render=True, every=0, size=(FRAME_HEIGHT, FRAME_WIDTH), view=REPORT_VIEW):
    """One episode of `policy`'s mean actions from the evaluation table's perturbed frame 0 (env
    seed REPORT_SEED: the same start for every policy). Returns the observation at every step
    (a batch of one each; step k: after k control steps), frames {step: (h, w, 3) uint8} of `size`
    at strip_steps (with `every`: every that many steps) where `render` and a renderer exist
    ('renderer': None, or why there is none; `view`: scene_camera's), the env, and the
    end: {'step', 'cause'} (cause None: the reference's end), whose frame is the last state seen
    (the env resets at the step an episode ends)."""
    env = ppo.open_env(args, num_envs=1, seed=REPORT_SEED, random_start=False,
                       start_perturbation=True, nthread=1)
    renderer, reason = offscreen_renderer(env.model, *size) if render else (None, "not asked for")
    obs, device = env.reset(), torch.device(args.device)
    schedule = set(range(0, env.num_frames, every)) if every else strip_steps(env.num_frames)
    state = env.data(0) if renderer else None
    camera = scene_camera(env, state, view) if renderer else None
    observations, frames, end = [], {}, {"step": env.num_frames - 1, "cause": None}

    def render_state(step):
        renderer.update_scene(state, camera=camera)
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = RENDER_SHADOWS
        frames[step] = renderer.render().copy()

    for k in range(1, env.num_frames):
        observations.append(obs)
        if renderer and k - 1 in schedule:
            render_state(k - 1)
        obs, _, terminated, truncated, info = env.step(policy(ppo.to_device(obs, device))[0].clamp(-1, 1).cpu())
        if terminated[0] or truncated[0]:
            if terminated[0]:
                causes = [name for name, flags in info["failure_causes"].items() if flags[0]]
                end = {"step": k, "cause": "diverged" if info["diverged"] else ", ".join(causes)}
            if renderer and k - 1 not in frames:
                render_state(k - 1)
            break
        state = env.data(0) if renderer else None
    if renderer:
        renderer.close()
    return {"observations": observations, "frames": frames, "end": end, "env": env, "renderer": reason}


def contact_pairs(contact, names):
    """The node pairs in contact in an (N, N) bool matrix, as text grouped by the pair's later node
    (parts come last in the graph): 'spoon: rh_index1, rh_index2; bread: lh_palm'."""
    by_node = {}
    for i, j in zip(*np.nonzero(np.triu(contact, 1))):
        by_node.setdefault(names[j], []).append(names[i])
    return "; ".join(f"{node}: {', '.join(others)}" for node, others in by_node.items()) or "none"


def key_frames(episode):
    """The steps to look at: the one with the most node pairs in contact (the earliest of equals),
    and the one where the most pairs change from the step before (another step), if any. Returns
    a list of (step, title, the pairs in contact or changed)."""
    names = episode["env"].graph["node_names"]
    contact = torch.cat([o["contact"] for o in episode["observations"]]).numpy()        # (K, N, N)
    count = np.triu(contact, 1).sum((1, 2))                                           # (K,) pairs in contact
    rich = int(np.argmax(count))
    frames = [(rich, f"the most contacts, {count[rich]} pairs", "in contact: " + contact_pairs(contact[rich], names))]
    changes = np.triu(contact[1:] != contact[:-1], 1).sum((1, 2))                     # (K-1,) at steps 1..K-1
    if rich >= 1:
        changes[rich - 1] = 0
    if changes.size and changes.max() > 0:
        k = int(np.argmax(changes)) + 1
        made, lost = contact[k] & ~contact[k - 1], contact[k - 1] & ~contact[k]
        frames.append((k, f"{changes[k - 1]} contacts change from the step before",
                       f"made: {contact_pairs(made, names)}. Lost: {contact_pairs(lost, names)}."))
    return frames


def seconds(step):
    """A control step's time since the episode's start, as text."""
    return f"{step / tasks.FPS:.2f} s"


def report_curves(progress):
    """The learning curves of progress.csv (read_progress) over env steps, one SVG each."""
    if not progress["env_steps"]:
        return "<p>No progress.csv rows in the run folder.</p>"
    charts = [svg_line_chart(title, "env steps", y_label, [{"label": column, "x": progress["env_steps"],
                                                           "y": progress[column]}], *REPORT_CHART_SIZE)
              for column, title, y_label in REPORT_CURVES]
    return f'<div class="row">{"".join(charts)}</div>'


def report_evaluation(run_dir):
    """evaluation.md of the run (tools/evaluate.py) as an HTML table, with its settings."""
    md, evaluation = os.path.join(run_dir, "evaluation.md"), read_evaluation(run_dir)
    if not os.path.isfile(md):
        return "<p>No evaluation.md in the run folder (trained with --no-eval).</p>"
    with open(md) as f:
        rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in f if line.startswith("|")]
    head, body = rows[0], rows[2:]                                       # rows[1]: the |---| rule
    table = (f"<table><tr>{''.join(f'<th>{xml_escape(c)}</th>' for c in head)}</tr>"
             + "".join(f"<tr>{''.join(f'<td>{xml_escape(c)}</td>' for c in r)}</tr>" for r in body) + "</table>")
    if evaluation:
        table += (f"<p>{evaluation['eval_episodes']} episodes per row, one per env; frame 0 is perturbed "
                  f"(tasks.perturbed_start), random: random start frames.</p>")
        if evaluation.get("provenance"):
            table += f"<p><small>{xml_escape(ppo.provenance_line(evaluation['provenance']))}</small></p>"
    return table


def report_attention_frame(policy, obs, labels, blocks):
    """At one observation: the acting layer's attention of every head, labelled by token, in its
    group; and, with a bias, its four terms and their sum for every head (rows: terms, columns:
    heads), each term on one colour scale for all heads."""
    maps = attention_and_bias(policy, obs)
    attention = maps["attention"].numpy()                                              # (H, T', T')
    groups, top = head_groups(policy.cfg), float(attention.max())
    boxes = "".join(f'<div><h4>{group} heads</h4><div class="row">'
                    + "".join(heatmap_svg(attention[h], (0.0, top), SEQUENTIAL, f"head {h}", labels, blocks, MAP_CELL)
                              for h in heads) + "</div></div>" for group, heads in groups.items() if heads)
    html = f'<div class="row">{boxes}</div>'
    if "terms" not in maps:
        return html
    terms = {name: maps["terms"][name].numpy() for name in BIAS_TERMS}
    terms["sum (with [POL])"] = maps["bias"].numpy()
    heads = [(group, h) for group, members in groups.items() for h in members]
    header = "".join(f"<th>head {h}<br>{group}</th>" for group, h in heads)
    rows = []
    for name, term in terms.items():
        limit = max(float(np.abs(term).max()), 1e-6)
        rows.append(f"<tr><th>{xml_escape(name)}</th>" + "".join(
            f"<td>{heatmap_svg(term[h], (-limit, limit), DIVERGING, '', None, blocks)}</td>" for _, h in heads) + "</tr>")
    return (html + f"<h4>bias terms (rows: query tokens, columns: key tokens, in the order above)</h4>"
            f'<table class="maps"><tr><th></th>{header}</tr>{"".join(rows)}</table>')


FACT_SHARES = (  # attention_statistics key: what it measures
    ("serial_on_serial_pairs", "the serial heads on pairs with hop distance <= 1"),
    ("synergy_on_synergy_pairs", "the synergy heads on same-level pairs of one hand"),
    ("serial_on_contact", "the serial heads on the pairs in contact"),
    ("synergy_on_contact", "the synergy heads on them"), ("global_on_contact", "the global heads on them"))
FACT_SENSITIVITIES = (  # action_sensitivity key: what was changed
    ("no_contacts", "every contact removed from the bias"),
    ("token_contacts_removed", "the contacts removed from the tokens instead"), ("all_contacts", "every pair set in contact"),
    ("positions_1cm", "every node moved 1 cm"), ("tokens_swapped", "for scale, the tokens swapped with another sample's"))
FACT_PARAMETERS = ("lambda_spatial", "lambda_edge", "lambda_geometric", "alpha_serial", "alpha_synergy", "sigma_m",
                   "edge_contact_minus_none_mean")   # bias_parameters keys


def percent(share):
    """A share as a percentage, two significant digits below 10 %: 110%, 23%, 0.53%, 0.0087%."""
    value = 100 * share
    return f"{value:.0f}%" if value >= 10 else f"{value:.2g}%"


def report_facts(policy, args, env):
    """A paragraph of measure_biases (bench.py bias) of the policy and of its initialisation."""
    m = measure_biases(policy, args, env)
    trained, init = m["trained"], m["init"]
    shares = "; ".join(f"{what}: {trained[key]:.2f} ({init[key]:.2f}; uniform {trained[key + '_uniform']:.2f})"
                       for key, what in FACT_SHARES if key in trained)
    changes = "; ".join(f"{what}: {percent(trained['sensitivity_' + key])} ({percent(init['sensitivity_' + key])})"
                        for key, what in FACT_SENSITIVITIES if 'sensitivity_' + key in trained)   # no-bias: tokens only
    text = (f"Measured over {m['samples']} observations of this policy's mean-action rollout from random start "
            f"frames (bench.py bias), after training and, in brackets, at initialisation (a fresh policy of seed "
            f"{args.seed} with the trained observation normaliser). Share of each token row's attention in the last "
            f"layer: {shares}. Change of the mean action, relative to the mean |action| ({trained['mean_abs_action']:.3g} "
            f"trained, {init['mean_abs_action']:.3g} at initialisation), with {changes}.")
    if policy.bias is not None:
        text += " Bias parameters: " + "; ".join(f"{key}: {trained[key]:.3g} ({init[key]:.3g})" for key in FACT_PARAMETERS) + "."
    return f'<p class="facts">{xml_escape(text)}</p>'


def report_rollout(episodes, reason):
    """The rendered episodes as frame strips side by side: bands of FRAMES_PER_BAND steps, one row
    per episode; the frame where an episode ends early is marked with its time and failure cause."""
    if reason:
        return f"<p>No rendered frames: {xml_escape(reason)}.</p>"
    steps = sorted({step for e in episodes.values() for step in e["frames"]})
    bands = []
    for start in range(0, len(steps), FRAMES_PER_BAND):
        rows = []
        for label, e in episodes.items():
            end, cells = e["end"], []
            for step in steps[start:start + FRAMES_PER_BAND]:
                ended = bool(end["cause"]) and step == end["step"] - 1
                caption = f"ended at {seconds(end['step'])}: {end['cause']}" if ended else seconds(step)
                frame = e["frames"].get(step)
                cells.append("<td></td>" if frame is None else
                             f'<td class="{"end" if ended else ""}"><img src="{png_uri(png_bytes(frame))}" width="{FRAME_WIDTH}" '
                             f'height="{FRAME_HEIGHT}"><br>{xml_escape(caption)}</td>')
            rows.append(f"<tr><th>{xml_escape(label)}</th>{''.join(cells)}</tr>")
        bands.append("".join(rows))
    ends = "; ".join(f"{label}: " + (f"failed at {seconds(e['end']['step'])} ({e['end']['cause']})" if e["end"]["cause"]
                                     else f"reached the end of the reference at {seconds(e['end']['step'])}")
                     for label, e in episodes.items())
    return (f"<p>{xml_escape(ends)}. Both start from the same perturbed frame 0; a red frame is the last state "
            f"seen before an early end.</p>"
            + "".join(f'<table class="strip">{band}</table>' for band in bands))


REPORT_STYLE = """
body { font-family: sans-serif; margin: 16px; max-width: 1180px; }
.row { display: flex; flex-wrap: wrap; gap: 10px; align-items: flex-start; }
h4 { margin: 6px 0 2px; }
table { border-collapse: collapse; font-size: 13px; margin-bottom: 8px; }
td, th { border: 1px solid #ddd; padding: 3px 6px; text-align: center; vertical-align: top; }
table.maps td, table.maps th, table.strip td, table.strip th { padding: 1px; font-size: 11px; }
table.strip td.end { outline: 3px solid #d62728; outline-offset: -3px; }
p.facts, p.pairs { max-width: 1100px; line-height: 1.4; }
p.pairs { font-size: 12px; color: #444; }
"""


def report_header(run_dir, progress, policy, args):
    """Title and one line of what was trained, how long."""
    trained = (f"{trained_steps(progress):,} env steps in {progress['seconds'][-1] / 60:.1f} min"
               if progress["env_steps"] else "not trained")
    size = "" if args.policy == "mlp" else f" ({args.preset})"
    return (f"<h1>{xml_escape(args.policy)} on {xml_escape(tasks.task_label(args.task))}</h1>"
            f"<p>{xml_escape(run_dir)}: hand {args.hand}, {args.reference} reference, policy {args.policy}{size}, "
            f"{physgraph.count_parameters(policy):,} parameters, seed {args.seed}; {trained}.</p>")


def report_attention(policy, args, episode):
    """The attention section: two key frames of the episode (mean_action_episode), then the
    measured facts."""
    if args.policy == "mlp":
        return "<p>The MLP baseline has no attention and no bias: it reads the flat observation only.</p>"
    labels, blocks = token_labels(episode["env"].graph), token_blocks(episode["env"].graph)
    legend = ("<p>In every map a row is a query token (the one that attends), a column a key token; white lines "
              "part the right hand, the left hand and the parts. Attention rows sum to 1, on one colour scale for all "
              "heads of a step; each bias term has one scale for all heads, red above 0, blue below.</p>")
    if policy.bias is None:
        legend += "<p>No bias (the no-bias ablation): the attention comes from the tokens alone.</p>"
    frames = legend + "".join(f"<h3>step {step} ({seconds(step)}): {xml_escape(title)}</h3>"
                     f'<p class="pairs">{xml_escape(pairs)}</p>'
                     + report_attention_frame(policy, episode["observations"][step], labels, blocks)
                     for step, title, pairs in key_frames(episode))
    return frames + report_facts(policy, args, episode["env"])


def write_report(run_dir, policy, args):
    """RUN_DIR/report.html of `policy` (the run's own) and the run's Args; returns its path. It
    runs on the CPU, on a copy of the policy."""
    t0 = time.perf_counter()
    policy, args = copy.deepcopy(policy).cpu().eval(), dataclasses.replace(args, device="cpu")
    label, reason, episodes = f"{args.policy}, mean actions", gl_unavailable(), {}
    if args.policy != "mlp" or not reason:     # the attention maps need the episode, rendered or not
        episodes[label] = mean_action_episode(policy, args, render=not reason)
        reason = reason or episodes[label]["renderer"]
    if not reason:
        episodes["zero-action replay"] = mean_action_episode(ReplayPolicy(policy.log_std), args)
    progress = read_progress(run_dir)
    sections = (("curves", "Learning curves", report_curves(progress)),
                ("evaluation", "Evaluation", report_evaluation(run_dir)),
                ("attention", "Attention (the last layer whose token rows reach the action) and bias, at two steps of the mean-action episode",
                 report_attention(policy, args, episodes.get(label))),
                ("rollout", "The episode, rendered: the policy beside the zero-action replay",
                 report_rollout(episodes, reason)))
    body = "".join(f'<section id="{key}"><h2>{title}</h2>{html}</section>' for key, title, html in sections)
    page = (f'<!doctype html><html><head><meta charset="utf-8"><title>PhysGraph report: {xml_escape(run_dir)}</title>'
            f"<style>{REPORT_STYLE}</style></head><body>{report_header(run_dir, progress, policy, args)}{body}"
            f"<p><small>Written by tools/report.py in {time.perf_counter() - t0:.1f} s.</small></p></body></html>")
    path = os.path.join(run_dir, REPORT_FILE)
    ppo.write_atomic(path, page)
    return path


def main(argv=None):
    """python -m tools.report RUN_DIR: the report of the run's checkpoint. Exit code 2 with one
    line on bad input, 1 when the report could not be written."""
    argv = sys.argv[1:] if argv is None else argv
    usage = "usage: python -m tools.report RUN_DIR   (writes RUN_DIR/report.html)"
    if argv in (["-h"], ["--help"]):
        print(usage)
        return 0
    if len(argv) != 1:
        print(usage, file=sys.stderr)
        return 2
    try:
        policy, args, _ = load_for_eval(os.path.join(argv[0], "checkpoint.pt"), ppo.Args())
        print(f"report {write_report(argv[0], policy, args)}", flush=True)
    except ppo.UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:   # a finished, evaluated run never fails on its report
        print(f"report not written ({type(exc).__name__}: {exc})", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
