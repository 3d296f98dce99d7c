"""The paper's Table I and Table II in one command: `python bench.py table` (see its --help).

Every (task, hand, policy, seed) is one ppo.py training run (its own training and evaluation) in
its own folder OUT/<task>_<hand>_<policy>_s<seed>, where it writes progress.csv, curve.csv,
checkpoint.pt and evaluation.json. This module plans the runs (finished ones are skipped,
interrupted ones continued), launches at most --jobs at once, evaluates the zero-shot variants
(--zero-shot; with --variant V also each task's variant V, e.g. tool_scale=0.8; with --sweep the graded
sweep of each task, tools/sweep.py), and aggregates the finished runs over seeds into OUT/table.md,
OUT/table.csv and the learning curves
OUT/curves_*.svg (per-task bootstrap intervals, IQM and probability of improvement from tools/stats.py).
"""
import csv
import dataclasses
import functools
import io
import json
import math
import os
import shlex
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from xml.sax.saxutils import escape as xml_escape

import env as envlib  # first: it chooses mujoco's OpenGL backend before mujoco is imported

import physgraph
import ppo
import tasks
import torch
from tools import evaluate, stats, sweep
from tools.draw import CHART_PALETTE, FLOOR_COLOR, svg_line_chart, svg_panels


# ---------------------------------------------------------------------------------------------
# The paper's Table I and Table II in one command: `python bench.py table`
#
# Every (task, hand, policy, seed) is one ppo.py training run (its own training and evaluation)
# in its own folder OUT/<task>_<hand>_<policy>_s<seed>, where it writes progress.csv,
# checkpoint.pt and evaluation.json. This section plans the runs (finished ones are skipped,
# interrupted ones continued), launches at most --jobs at once, and aggregates the finished
# ones over seeds into OUT/table.md, OUT/table.csv and the learning curves OUT/curves_*.svg.

PAPER_TASKS = {  # task -> its OakInk2 sequence in the paper's Table I, in the paper's order
    "cut_bread": "083f7@0", "scoop_bowl": "97055@0", "pour_mug": "1292e@0",
    "brush_whiteboard": "817fb@0", "shear_paper": "e1fa6@0", "spread_bread": "9b728@0"}
PAPER_METHODS = {"mlp": "ManipTrans", "nobias": "PhysGraph (No Bias)", "physgraph": "PhysGraph (full)"}
PAPER_METRICS = ("SR", "E_t", "E_j", "E_ft")   # SR in %, errors in cm; the paper gives no E_r
PAPER_RESULTS = {  # (task, hand) -> policy -> PAPER_METRICS, as printed in the paper's Table I / II
    ("cut_bread", "artimano"): {"mlp": (55.69, 1.31, 2.42, 2.01), "nobias": (82.84, 1.02, 2.26, 1.92),
                                "physgraph": (90.05, 0.69, 2.17, 1.42)},
    ("scoop_bowl", "artimano"): {"mlp": (74.99, 1.76, 3.10, 2.16), "nobias": (82.58, 1.58, 2.70, 2.48),
                                 "physgraph": (86.95, 1.40, 2.38, 2.24)},
    ("pour_mug", "artimano"): {"mlp": (45.60, 6.78, 3.50, 3.35), "nobias": (46.58, 6.21, 3.65, 4.07),
                               "physgraph": (49.77, 5.93, 3.07, 4.33)},
    ("brush_whiteboard", "artimano"): {"mlp": (50.05, 1.55, 2.17, 2.24), "nobias": (58.84, 1.60, 1.70, 1.94),
                                       "physgraph": (62.24, 1.33, 1.54, 1.86)},
    ("shear_paper", "artimano"): {"mlp": (15.16, 1.18, 3.31, 2.25), "nobias": (27.16, 1.43, 2.92, 1.97),
                                  "physgraph": (35.84, 1.35, 2.52, 1.83)},
    ("spread_bread", "artimano"): {"mlp": (47.22, 1.05, 3.08, 1.76), "nobias": (61.69, 1.01, 3.20, 1.86),
                                   "physgraph": (86.64, 0.98, 3.17, 1.52)},
    # Table II: robot hands, ManipTrans and PhysGraph only, on two tasks
    ("cut_bread", "inspire"): {"mlp": (45.07, 2.02, 3.83, 2.92), "physgraph": (62.14, 1.62, 2.67, 2.3)},
    ("cut_bread", "shadow"): {"mlp": (22.34, 1.58, 3.54, 2.67), "physgraph": (54.77, 1.25, 3.03, 2.26)},
    ("cut_bread", "allegro"): {"mlp": (19.67, 3.60, 4.56, 3.17), "physgraph": (29.34, 2.95, 4.30, 2.51)},
    ("scoop_bowl", "inspire"): {"mlp": (52.95, 2.16, 4.20, 2.91), "physgraph": (78.45, 1.17, 3.24, 1.97)},
    ("scoop_bowl", "shadow"): {"mlp": (18.37, 2.52, 3.29, 2.71), "physgraph": (32.44, 2.26, 2.04, 2.84)},
    ("scoop_bowl", "allegro"): {"mlp": (23.37, 3.51, 4.86, 3.25), "physgraph": (36.28, 2.85, 4.08, 2.41)},
}


TABLE_DEFAULTS = {"seeds": "0,1,2", "steps": 229376, "out": "runs/table"}   # steps: equal for every policy
QUICK = {"seeds": "0", "steps": 40960, "out": "runs/table_quick"}   # --quick: a first look, well under an hour
HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))   # the repository: ppo.py's folder
RUN_IDENTITY = ("task", "hand", "reference", "policy", "preset", "seed")   # in evaluation.json and checkpoint.pt
RUN_BUDGET = ("envs", "steps", "minutes")      # in checkpoint.pt: a run with another budget cannot go on
RUN_TRAINING = ("frame0_share", "tokens")    # in checkpoint.pt: how it trains (older: 0, current); the precision
# is compared only when given after `--` (a run keeps its own, as ppo.py --resume does; table.md lists them)
TABLE_SETS = ("task", "hand", "policy", "seed", "reference", "envs", "steps", "minutes", "eval_episodes", "out",
              "threads", "physics_threads", "resume", "eval", "play", "report", "list_tasks", "no_eval", "overwrite",
              "tokens")   # not after `--`
POLL_SECONDS = 1.0            # how often the launcher looks at its running trainings
LOG_TAIL_LINES = 15           # lines of a failed run's log that are printed


def paper_source(hand):
    """Where the paper's numbers for a hand stand: Table I (ArtiMANO) or Table II (robot hands)."""
    return "Table I" if hand == "artimano" else "Table II"


@dataclass(frozen=True)
class TableRun:
    """One training run of the table."""
    task: str
    hand: str
    policy: str
    seed: int

    @property
    def name(self):
        return f"{self.task}_{self.hand}_{self.policy}_s{self.seed}"


@dataclass
class TableConfig:
    """The table's settings, parsed and checked (see table_parser for what each means)."""
    tasks: list
    hands: list
    policies: list
    seeds: list
    steps: int
    jobs: int
    out: str
    reference: str
    envs: int
    eval_episodes: int
    tokens: str            # token layout of every run (ppo.py --tokens)
    ppo_flags: list        # extra ppo.py flags for every new run (after `--`)
    command: str           # the command line that made the table, for table.md
    dry_run: bool = False
    no_train: bool = False   # train nothing: the table of the runs already finished (a partial table)
    zero_shot: bool = False  # after training: every finished run evaluated on its task's zero-shot variants
    variants: tuple = ()     # with zero_shot, also on these variants of its task (tasks.get(task, variant))
    sweep: bool = False      # with zero_shot, also on every variant of its task's graded sweep (tools/sweep.py)
    skip: tuple = ()         # (task, hand) cells left out of the table (--skip)

    def cells(self):
        """Every (task, hand) of the table but those of --skip, in table order."""
        return [(t, h) for t in self.tasks for h in self.hands if (t, h) not in self.skip]

    def runs(self):
        """Every run, seed by seed, so that one seed of every task and policy finishes first."""
        return [TableRun(t, h, p, s) for s in self.seeds for t, h in self.cells() for p in self.policies]

    def run_dir(self, run):
        return os.path.join(self.out, run.name)

    def run_args(self, run):
        """The ppo.Args that a new training of `run` gets."""
        flags = ["--task", run.task, "--hand", run.hand, "--policy", run.policy, "--seed", str(run.seed),
                 "--reference", self.reference, "--envs", str(self.envs), "--steps", str(self.steps),
                 "--minutes", "0", "--eval-episodes", str(self.eval_episodes), "--tokens", self.tokens] + self.ppo_flags
        args = ppo.parse_args(flags)[0]
        return dataclasses.replace(args, precision=ppo.resolve_precision(args.precision, args.device)[0])


def table_parser():
    """The flags of `bench.py table` (everything after `--` goes to ppo.py instead)."""
    parser = ppo.OneLineParser(prog="bench.py table", description="The paper's Table I / II over seeds: every "
                               "(task, hand, policy, seed) trained and evaluated by ppo.py, then aggregated. "
                               "Flags after `--` go to every new ppo.py run (e.g. -- --lr 3e-4).")
    parser.add_argument("--tasks", default=",".join(PAPER_TASKS), help="comma-separated tasks (default: the paper's six)")
    parser.add_argument("--policies", default=",".join(ppo.POLICIES), help="comma-separated policies (default: all three)")
    parser.add_argument("--hands", default="artimano", help="comma-separated hands (Table II: shadow, allegro, inspire)")
    parser.add_argument("--skip", default="", help="comma-separated TASK/HAND cells left out (e.g. scoop_bowl/inspire)")
    parser.add_argument("--seeds", default=None, help="comma-separated seeds (default 0,1,2; --quick: 0)")
    parser.add_argument("--steps", type=int, default=None,
                        help=f"env steps of every run (default {TABLE_DEFAULTS['steps']}; --quick: {QUICK['steps']})")
    parser.add_argument("--jobs", type=int, default=2, help="training processes at once, each on 1 torch and 1 physics thread")
    parser.add_argument("--out", default=None, help="folder of the runs and the table (default runs/table; --quick: "
                        f"{QUICK['out']})")
    parser.add_argument("--quick", action="store_true", help=f"a first look: seed {QUICK['seeds']}, "
                        f"{QUICK['steps']} env steps (flags given explicitly win)")
    parser.add_argument("--reference", default=ppo.Args.reference, help="reference recipe of every run")
    parser.add_argument("--tokens", default=ppo.Args.tokens, help="token layout of every run: "
                        f"{' | '.join(envlib.TOKEN_LAYOUTS)} (ppo.py --tokens)")
    parser.add_argument("--envs", type=int, default=ppo.Args.envs, help="parallel environments of every run")
    parser.add_argument("--eval-episodes", type=int, default=ppo.Args.eval_episodes,
                        help="episodes per row of every run's evaluation")
    parser.add_argument("--dry-run", action="store_true", help="print what would run, run nothing")
    parser.add_argument("--no-train", action="store_true", help="train nothing: write the table of the runs that "
                        "have finished (those still to train or continue are left out and counted)")
    parser.add_argument("--zero-shot", action="store_true", help="then evaluate every finished run's checkpoint on its "
                        "task's zero-shot variants (--list-tasks), evaluation only, into zeroshot_<task>.json")
    parser.add_argument("--variant", action="append", default=[], help="with --zero-shot: also evaluate on this "
                        "variant of every task (e.g. tool_scale=0.8,object_scale=1.25; docs/tasks.md), into "
                        "zeroshot_<task>@<variant>.json; repeat the flag for a sweep")
    parser.add_argument("--sweep", action="store_true", help="with --zero-shot: also the graded sweep of every task "
                        "(tasks.sweep: scales 0.7 to 1.4, error seeds 1 to 3; SR from frame 0 beside each variant's "
                        "floors) into sweep_*.json, sweep_<task>_<hand>.svg and table.md")
    return parser


def parse_names(flag, kind, text, valid):
    """A comma-separated list of names of `kind`, each one of `valid`, none twice."""
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise ppo.UsageError(f"{flag} is empty")
    for name in names:
        ppo.check_choice(kind, name, valid)
    if len(set(names)) < len(names):
        raise ppo.UsageError(f"{flag} names something twice: {text}")
    return names


def parse_skip(text, task_names, hands):
    """--skip: comma-separated TASK/HAND pairs, each a cell of the table, as (task, hand) tuples."""
    cells = []
    for piece in [p.strip() for p in text.split(",") if p.strip()]:
        task, _, hand = piece.partition("/")
        if (task, hand) not in [(t, h) for t in task_names for h in hands]:
            raise ppo.UsageError(f"--skip takes TASK/HAND cells of this table (--tasks x --hands, e.g. "
                                 f"{task_names[0]}/{hands[0]}); got '{piece}'")
        cells.append((task, hand))
    cells = list(dict.fromkeys(cells))   # a cell named twice is skipped once
    if len(cells) == len(task_names) * len(hands):
        raise ppo.UsageError("--skip leaves no cell of the table")
    return tuple(cells)


def parse_seeds(text):
    """Comma-separated whole numbers >= 0, none twice."""
    try:
        seeds = [int(s) for s in text.split(",")]
    except ValueError:
        seeds = None
    if not seeds or any(s < 0 for s in seeds) or len(set(seeds)) < len(seeds):
        raise ppo.UsageError(f"--seeds must be different whole numbers >= 0, comma-separated (e.g. 0,1,2); got '{text}'")
    return seeds


def parse_table_args(argv):
    """TableConfig from `bench.py table` flags; a UsageError (one line) for bad input."""
    ours, ppo_flags = (argv[:argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    a = table_parser().parse_args(ours)
    preset = QUICK if a.quick else TABLE_DEFAULTS
    steps = a.steps if a.steps is not None else preset["steps"]
    for flag, value in (("--jobs", a.jobs), ("--envs", a.envs), ("--eval-episodes", a.eval_episodes),
                        ("--steps", steps)):
        if value < 1:
            raise ppo.UsageError(f"{flag} must be 1 or more; got {value}")
    task_names = parse_names("--tasks", "task", a.tasks, tasks.names())
    hands = parse_names("--hands", "hand", a.hands, envlib.HANDS)
    cfg = TableConfig(
        tasks=task_names, hands=hands, skip=parse_skip(a.skip, task_names, hands),
        policies=parse_names("--policies", "policy", a.policies, ppo.POLICIES),
        seeds=parse_seeds(a.seeds if a.seeds is not None else preset["seeds"]), steps=steps, jobs=a.jobs,
        out=os.path.abspath(a.out or preset["out"]), reference=a.reference, envs=a.envs,
        eval_episodes=a.eval_episodes, tokens=a.tokens, ppo_flags=ppo_flags, dry_run=a.dry_run, no_train=a.no_train, zero_shot=a.zero_shot,
        variants=tuple(a.variant), sweep=a.sweep, command=shlex.join(["python", "bench.py", "table"] + list(argv)))
    check_variants(cfg)
    ppo.check_choice("reference", cfg.reference, tasks.RECIPES)
    ppo.check_choice("token layout", cfg.tokens, envlib.TOKEN_LAYOUTS)
    _, given = ppo.parse_args(ppo_flags)
    taken = sorted(given & set(TABLE_SETS))
    if taken:
        raise ppo.UsageError(f"--{taken[0].replace('_', '-')} cannot follow `--`: bench.py table sets it for every run")
    ppo.validate(cfg.run_args(cfg.runs()[0]))   # e.g. a --minibatch larger than --envs x --horizon
    return cfg


def check_variants(cfg):
    """--variant: only with --zero-shot, and every one a variant of every task of the table, not the task
    itself (a UsageError naming the task and the parameter otherwise)."""
    if cfg.variants and not cfg.zero_shot:
        raise ppo.UsageError("--variant is evaluation only: give it with --zero-shot")
    if cfg.sweep and not cfg.zero_shot:
        raise ppo.UsageError("--sweep is evaluation only: give it with --zero-shot")
    for variant in cfg.variants:
        for task in cfg.tasks:
            try:
                made = tasks.get(task, variant)
            except ValueError as exc:
                raise ppo.UsageError(str(exc)) from None
            if made is tasks.get(task):
                raise ppo.UsageError(f"--variant {variant} is {task} itself: every parameter at its default")


def build_variant_references(cfg):
    """The reference of every variant of the table for every hand, made before anything trains, so that one
    whose reference cannot be built (tasks.ReferenceBuildError) stops the table at once (a UsageError, one line)."""
    for variant in cfg.variants:
        for task, hand in cfg.cells():
            try:
                tasks.load_reference(tasks.get(task, variant), hand, cfg.reference)
            except tasks.ReferenceBuildError as exc:
                raise ppo.UsageError(str(exc)) from None


# Reading a run folder ------------------------------------------------------------------------

def read_evaluation(run_dir):
    """The run's evaluation.json as a dict, or None where there is none."""
    path = os.path.join(run_dir, "evaluation.json")
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        return json.load(f)


def read_progress(run_dir):
    """progress.csv as a dict of float columns (env_steps, success_rate, env_reward, seconds, ...);
    empty lists where the run has no rows yet."""
    path = os.path.join(run_dir, "progress.csv")
    columns = {c: [] for c in ppo.COLUMNS if c != "kl_per_epoch"}
    if os.path.isfile(path):
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        for row in rows:
            for c in columns:
                columns[c].append(float(row[c]) if row.get(c) not in (None, "") else math.nan)
    return columns


def read_curve(run_dir):
    """curve.csv (tools/evaluate.py, from the run's snapshots) as {"env_steps", "budget_share", "success", "E_t"} float
    lists, or None where the run has no curve checks."""
    path = os.path.join(run_dir, "curve.csv")
    if not os.path.isfile(path):
        return None
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {c: [float(r[c]) for r in rows] for c in ("env_steps", "budget_share", "success", "E_t")}


def curve_auc(curve):
    """Area under the SR curve over the budget, as a share of its maximum: the mean SR of the
    ppo.CURVE_POINTS checks (a Riemann sum over the budget's quarters); None without all of them."""
    if curve is None or len(curve["success"]) < ppo.CURVE_POINTS:
        return None
    return statistics.fmean(curve["success"][:ppo.CURVE_POINTS])


def trained_steps(progress):
    """Env steps of the run's last logged iteration (0 before its first)."""
    return int(progress["env_steps"][-1]) if progress["env_steps"] else 0


def is_finished(evaluation, progress, run, cfg):
    """A run is finished when its evaluation has the table's settings and it trained the table's steps."""
    want = {**{k: getattr(cfg.run_args(run), k) for k in RUN_IDENTITY}, "eval_episodes": cfg.eval_episodes}
    return (evaluation is not None and all(evaluation.get(k) == v for k, v in want.items())
            and trained_steps(progress) >= cfg.steps)


def check_same_run(run_dir, found, want, keys):
    """A UsageError unless the settings `found` in a run folder (a dict) equal the ppo.Args `want` on `keys`."""
    for key in keys:
        if found.get(key) != getattr(want, key):
            raise ppo.UsageError(f"{run_dir} holds a run with {key} {found.get(key)!r}, not {getattr(want, key)!r}: "
                                 f"give another --out or remove that folder")


def run_status(run, cfg):
    """What the run's folder needs: 'finished' (skipped), 'resume' (a checkpoint of this run whose
    evaluation is missing or stale: interrupted, or evaluated with another --eval-episodes) or
    'new'. A folder that holds another run (other settings or budget) is a UsageError: the
    table would mix them."""
    run_dir, want = cfg.run_dir(run), cfg.run_args(run)
    evaluation, ckpt_path = read_evaluation(run_dir), os.path.join(run_dir, "checkpoint.pt")
    if evaluation is not None:
        check_same_run(run_dir, evaluation, want, RUN_IDENTITY)
    if os.path.isfile(ckpt_path):
        extra = tuple(sorted(ppo.parse_args(cfg.ppo_flags)[1]))    # the extra ppo.py flags must match too
        check_same_run(run_dir, ppo.load_checkpoint(ckpt_path)["args"], want, RUN_IDENTITY + RUN_BUDGET + RUN_TRAINING + extra)
    if is_finished(evaluation, read_progress(run_dir), run, cfg):
        return "finished"
    return "resume" if os.path.isfile(ckpt_path) else "new"


def train_command(run, cfg, status):
    """The ppo.py command line of a run: a new training, or --resume of its checkpoint (which keeps
    the run's own settings; the budget, threads and evaluation episodes are given again)."""
    ppo_py = os.path.join(HERE, "ppo.py")
    tail = ["--steps", str(cfg.steps), "--minutes", "0", "--eval-episodes", str(cfg.eval_episodes),
            "--threads", "1", "--physics-threads", "1"]
    if status == "resume":
        return [sys.executable, ppo_py, "--resume", cfg.run_dir(run)] + tail
    return [sys.executable, ppo_py, "--task", run.task, "--hand", run.hand, "--policy", run.policy,
            "--seed", str(run.seed), "--reference", cfg.reference, "--envs", str(cfg.envs), "--tokens", cfg.tokens,
            "--out", cfg.run_dir(run)] + tail + cfg.ppo_flags


# Launching -----------------------------------------------------------------------------------

def start_run(command, log_path):
    """Start one training process, its stdout and stderr appended to log_path; returns the Popen."""
    with open(log_path, "a") as log:
        log.write(f"$ {shlex.join(command)}\n")
        log.flush()
        return subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, cwd=HERE,
                                env={**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"})


def log_tail(log_path, lines=LOG_TAIL_LINES):
    """The last lines of a run's log, to show why it failed."""
    if not os.path.isfile(log_path):
        return "(no log)"
    with open(log_path, errors="replace") as f:
        return "".join(f.readlines()[-lines:]).rstrip()


def estimate_seconds_left(finished, remaining, jobs):
    """Seconds until the remaining runs are done, `jobs` at a time: each is expected to take the
    mean time of the finished runs of its policy (of all finished runs where its policy has none
    yet). finished: [(policy, seconds)]; remaining: [policy]. None before any run finished."""
    if not finished:
        return None
    by_policy = {}
    for policy, seconds in finished:
        by_policy.setdefault(policy, []).append(seconds)
    overall = statistics.fmean(s for _, s in finished)
    total = sum(statistics.fmean(by_policy[p]) if p in by_policy else overall for p in remaining)
    return total / min(jobs, max(1, len(remaining)))


def duration_text(seconds):
    """Seconds as '4.2 min' or '1 h 05 min'; 'unknown' for None."""
    if seconds is None:
        return "unknown"
    minutes = int(round(seconds / 60))
    return f"{minutes // 60} h {minutes % 60:02d} min" if minutes >= 60 else f"{seconds / 60:.1f} min"


def why_unfinished(run, cfg, returncode):
    """None when a training process that ended left its run finished, else the reason it did not."""
    if returncode:
        return f"exit code {returncode}"
    run_dir = cfg.run_dir(run)
    if is_finished(read_evaluation(run_dir), read_progress(run_dir), run, cfg):
        return None
    if os.path.isfile(os.path.join(run_dir, "checkpoint.pt")):
        return "stopped before its evaluation, e.g. by Ctrl-C; the next call continues it from its checkpoint"
    return "ended without a checkpoint or an evaluation"


def run_table(cfg):
    """Plan, run and aggregate the table. Returns the exit code: 0 when every run finished, 1 when
    some failed (the table holds those that finished), 130 when interrupted by Ctrl-C."""
    plan = [(run, run_status(run, cfg)) for run in cfg.runs()]
    todo = [(run, status) for run, status in plan if status != "finished"]
    counts = {s: sum(1 for _, st in plan if st == s) for s in ("finished", "resume", "new")}
    cells = (f"{len(cfg.cells())} of {len(cfg.tasks) * len(cfg.hands)} task x hand cells" if cfg.skip
             else f"{len(cfg.tasks)} tasks x {len(cfg.hands)} hands")
    print(f"table: {len(plan)} runs ({cells} x {len(cfg.policies)} policies x {len(cfg.seeds)} seeds), {cfg.steps} env "
          f"steps each, {cfg.jobs} at a time: {counts['finished']} finished, {counts['resume']} to continue, "
          f"{counts['new']} to train; out {cfg.out}", flush=True)
    if cfg.dry_run:
        for run, status in todo:
            print(shlex.join(train_command(run, cfg, status)))
        return 0
    if cfg.no_train:
        print(f"table: {counts['finished']} of {len(plan)} runs finished (--no-train: nothing trained); "
              f"wrote {', '.join(write_table(cfg))}", flush=True)
        return 0
    build_variant_references(cfg)
    os.makedirs(cfg.out, exist_ok=True)
    finished = [(run.policy, read_progress(cfg.run_dir(run))["seconds"][-1]) for run, st in plan if st == "finished"]
    done, failed, running, t0 = counts["finished"], [], {}, time.time()
    pending = list(todo)
    try:
        while pending or running:
            while pending and len(running) < cfg.jobs:
                run, status = pending.pop(0)
                os.makedirs(cfg.run_dir(run), exist_ok=True)
                log_path = os.path.join(cfg.run_dir(run), "train.log")
                running[run] = (start_run(train_command(run, cfg, status), log_path), log_path, time.time())
            ended = [run for run, (proc, _, _) in running.items() if proc.poll() is not None]
            if not ended:
                time.sleep(POLL_SECONDS)
            for run in ended:
                proc, log_path, started = running.pop(run)
                seconds, why = time.time() - started, why_unfinished(run, cfg, proc.returncode)
                if why is None:
                    done += 1
                    finished.append((run.policy, seconds))
                    what = f"finished {run.name} in {duration_text(seconds)}"
                else:
                    failed.append(run)
                    what = (f"FAILED {run.name} ({why}); the end of {log_path}:\n"
                            + "\n".join("    " + line for line in log_tail(log_path).splitlines()))
                left = estimate_seconds_left(finished, [r.policy for r, _ in pending] + [r.policy for r in running],
                                             cfg.jobs)
                print(f"[{done}/{len(plan)} done{f', {len(failed)} failed' if failed else ''}] {what} | elapsed "
                      f"{duration_text(time.time() - t0)}, about {duration_text(left)} left", flush=True)
                write_table(cfg)
    except KeyboardInterrupt:   # the trainings got the Ctrl-C too: they stop after their iteration
        print("\ninterrupted: waiting for the running trainings to write their checkpoints (Ctrl-C again to quit "
              "now); run the same command again to continue", flush=True)
        for proc, _, _ in running.values():
            proc.wait()
        write_table(cfg)
        return 130
    if cfg.zero_shot:
        evaluate_zero_shot(cfg)
    if cfg.sweep:
        sweep.evaluate_sweep(cfg, collect_results(cfg))
    paths = write_table(cfg)
    print(f"table: {done} of {len(plan)} runs finished; wrote {', '.join(paths)}", flush=True)
    for run in failed:
        print(f"failed: {run.name} (log {os.path.join(cfg.run_dir(run), 'train.log')})")
    return 1 if failed else 0


def zero_shot_targets(task, variants=()):
    """What --zero-shot evaluates a run of `task` on, as (label, task, variant): its zero-shot variants
    (tasks whose zero_shot_of names it, e.g. cut_bread -> cut_apple), then its variants of --variant
    (labelled by the variant's name, e.g. cut_bread@tool_scale=0.8)."""
    return ([(t, t, "") for t in tasks.names() if tasks.get(t).zero_shot_of == task]
            + [(tasks.get(task, v).name, task, v) for v in variants])


def evaluate_zero_shot(cfg):
    """Every finished run of a task with zero-shot variants, evaluated (tools.evaluate.evaluation_rows: the
    policy beside the target's zero-action replay floors) on each variant into
    RUN_DIR/zeroshot_<target>.json; runs that have one are skipped."""
    for run, result in collect_results(cfg).items():
        for target, task, variant in zero_shot_targets(run.task, cfg.variants):
            path = os.path.join(cfg.run_dir(run), f"zeroshot_{target}.json")
            if os.path.isfile(path) and json.load(open(path)).get("eval_episodes") == cfg.eval_episodes:
                continue
            t0 = time.time()
            checkpoint = os.path.join(cfg.run_dir(run), "checkpoint.pt")
            want = dataclasses.replace(ppo.Args(), task=task, variant=variant, eval=checkpoint,
                                       eval_episodes=cfg.eval_episodes)
            policy, saved, _ = evaluate.load_for_eval(checkpoint, want, {"task"})
            rows = evaluate.evaluation_rows(policy, saved)
            ppo.write_atomic(path, json.dumps({"source": run.task, "task": target, "hand": run.hand, "policy": run.policy,
                                               "seed": run.seed, "eval_episodes": cfg.eval_episodes, "rows": rows,
                                               "provenance": ppo.provenance(saved, "the checkpoint's")}, indent=1))
            print(f"zero-shot {run.name} -> {target}: SR from perturbed frame 0 "
                  f"{metric_of({'rows': rows}, 'policy', 'mean', 'frame0', 'success'):.2f} "
                  f"({duration_text(time.time() - t0)})", flush=True)


def zero_shot_markdown(cfg, results):
    """The zero-shot table: per (source -> target, policy) the headline SR with its interval and
    per seed, beside the target's zero-action replay and noisy-replay floors; then the SR from random
    starts and E_t from frame 0, each beside the replay's (they tell apart a policy that does nothing
    from one that tracks worse than the replay when every SR from frame 0 is 0)."""
    lines = []
    for source in cfg.tasks:
        for target, _, _ in zero_shot_targets(source, cfg.variants):
            found = {}
            for run in sorted(results, key=lambda r: r.seed):
                path = os.path.join(cfg.run_dir(run), f"zeroshot_{target}.json")
                if run.task == source and os.path.isfile(path):
                    with open(path) as f:
                        found.setdefault((run.hand, run.policy), []).append(json.load(f))
            for (hand, policy), evaluations in found.items():
                sr = [metric_of(e, "policy", "mean", "frame0", "success") for e in evaluations]
                floors = [metric_of(e, "replay", "mean", "frame0", "success") for e in evaluations]
                noisy = [metric_of(e, "noisy replay", "sampled", "frame0", "success") for e in evaluations]
                beside = []
                for start, metric, scale, digits in (("random", "success", 100, 0), ("frame0", "E_t", 1, 2)):
                    values = [[metric_of(e, kind, "mean", start, metric) for e in evaluations] for kind in ("policy", "replay")]
                    beside.append(" / ".join(cell(statistics.fmean(v) if None not in v else None, None, scale, digits)
                                             for v in values))
                lines.append(f"| {source} -> {target} | {hand} | {policy} | {len(sr)} | "
                             f"{stats.format_interval(*stats.mean_interval(sr))} ({' / '.join(f'{v * 100:.0f}' for v in sr)}) | "
                             f"{cell(statistics.fmean(floors), None, 100, 0)} | {cell(statistics.fmean(noisy), None, 100, 0)} | "
                             + " | ".join(beside) + " |")
    if not lines:
        return []
    return ["## Zero-shot (evaluation only, `bench.py table --zero-shot`)", "",
            "| source -> target | hand | policy | runs | SR frame 0 (%) [95 %] (per seed) | replay SR (%) | noisy replay SR (%) "
            "| SR random starts (%): policy / replay | E_t frame 0 (cm): policy / replay |",
            "|---|---|---|---|---|---|---|---|---|"] + lines + [""]


# Aggregating ---------------------------------------------------------------------------------

TABLE_METRICS = (  # (column, actions, start, metric); actions None: the row's own actions
    ("SR", "mean", "frame0", "success"),                  # the headline: mean actions, perturbed frame 0
    ("SR_random", "mean", "random", "success"),
    ("SR_sampled", "sampled", "frame0", "success"),
    ("SR_sampled_random", "sampled", "random", "success"),
    ("E_t", None, "frame0", "E_t"), ("E_r", None, "frame0", "E_r"),
    ("E_j", None, "frame0", "E_j"), ("E_ft", None, "frame0", "E_ft"))
ROW_KINDS = {  # kind -> (evaluation rows' `policy`, the row's own actions)
    "policy": ("policy", "mean"),                          # the trained policy (E_* with mean actions)
    "replay": ("replay", "mean"),                          # zero-action replay: the floor of mean actions
    "noisy replay": ("replay", "sampled")}                 # replay + the policy's noise: the floor of sampled ones


def metric_of(evaluation, kind, actions, start, metric):
    """One number of a run's evaluation.json for a table row of `kind`; None where that row kind
    has no such entry (a replay floor has only its own actions)."""
    who, own = ROW_KINDS[kind]
    actions = actions or own
    if who == "replay" and actions != own:   # a floor stands for its own actions only
        return None
    for row in evaluation["rows"]:
        if (row["actions"], row["policy"], row["start"]) == (actions, who, start):
            return row[metric]
    return None


def mean_std(values):
    """Mean and sample standard deviation (n - 1) over seeds; the std is None for one value."""
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else None)


def collect_results(cfg):
    """The finished runs of the table: {run: {"evaluation", "progress", "curve"}}."""
    results = {}
    for run in cfg.runs():
        evaluation, progress = read_evaluation(cfg.run_dir(run)), read_progress(cfg.run_dir(run))
        if is_finished(evaluation, progress, run, cfg):
            results[run] = {"evaluation": evaluation, "progress": progress, "curve": read_curve(cfg.run_dir(run))}
    return results


def table_row_specs(policies):
    """(kind, label, the policies whose runs the row averages) of one task's rows, in table order."""
    return ([("policy", p, [p]) for p in policies] + [("replay", "zero-action replay", list(policies))]
            + [("noisy replay", f"replay + {p}'s noise", [p]) for p in policies])


def aggregate_rows(cfg, results):
    """The table's rows, per task and hand: each policy over its finished seeds (SR and errors as
    mean and sample std, training env steps, minutes and steps/s as means), the best policy
    marked (highest headline SR, then lowest E_t), then the floors: the zero-action replay (over
    every run of the task) and each policy's noisy replay. Returns a list of dicts."""
    rows = []
    for task, hand in cfg.cells():
        group = []
        for kind, label, owners in table_row_specs(cfg.policies):
            runs = [r for r in results if (r.task, r.hand) == (task, hand) and r.policy in owners]
            if not runs:
                continue
            row = {"task": task, "hand": hand, "row": label, "kind": kind,
                   "policy": "" if kind == "replay" else owners[0], "runs": len(runs), "best": False}
            for column, actions, start, metric in TABLE_METRICS:
                values = [metric_of(results[r]["evaluation"], kind, actions, start, metric) for r in runs]
                mean, std = mean_std(values) if None not in values else (None, None)
                row[f"{column}_mean"], row[f"{column}_std"] = mean, std
            if kind == "policy":
                runs = sorted(runs, key=lambda r: r.seed)
                headline = [metric_of(results[r]["evaluation"], kind, "mean", "frame0", "success") for r in runs]
                _, row["SR_low"], row["SR_high"] = stats.mean_interval(headline)
                row["SR_seeds"] = " / ".join(f"{v * 100:.0f}" for v in headline)
                row["SR_sampled_seeds"] = " / ".join(
                    f"{metric_of(results[r]['evaluation'], kind, 'sampled', 'frame0', 'success') * 100:.0f}" for r in runs)
                aucs = [curve_auc(results[r]["curve"]) for r in runs]
                row["curve_auc"] = statistics.fmean(aucs) if None not in aucs else None
                progress = [results[r]["progress"] for r in runs]
                steps = [p["env_steps"][-1] for p in progress]
                seconds = [p["seconds"][-1] for p in progress]
                row.update(env_steps=statistics.fmean(steps), train_minutes=statistics.fmean(seconds) / 60,
                           steps_per_s=statistics.fmean(n / s for n, s in zip(steps, seconds)))
                paper = PAPER_RESULTS.get((task, hand), {}).get(owners[0])
                for name, value in zip(PAPER_METRICS, paper or (None,) * len(PAPER_METRICS)):
                    row[f"paper_{name}"] = value
                row["paper_source"] = paper_source(hand) if paper else ""
            group.append(row)
        policies = [r for r in group if r["kind"] == "policy"]
        if policies:
            max(policies, key=lambda r: (r["SR_mean"], -r["E_t_mean"]))["best"] = True
        rows += group
    return rows


# Writing -------------------------------------------------------------------------------------

TABLE_CSV_COLUMNS = (["task", "hand", "row", "kind", "policy", "runs", "best"]
                     + [f"{c}_{s}" for c, *_ in TABLE_METRICS for s in ("mean", "std")]
                     + ["SR_low", "SR_high", "SR_seeds", "SR_sampled_seeds", "curve_auc"]
                     + ["env_steps", "train_minutes", "steps_per_s"]
                     + [f"paper_{m}" for m in PAPER_METRICS] + ["paper_source"])


def write_csv(path, rows):
    """table.csv: one line per table row; SR as a fraction of the evaluation episodes (the paper's
    SR in %), errors in cm and degrees, an empty cell where a value does not exist."""
    text = io.StringIO()
    csv.writer(text).writerows([TABLE_CSV_COLUMNS] + [["" if row.get(c) is None else row[c] for c in TABLE_CSV_COLUMNS]
                                                      for row in rows])
    ppo.write_atomic(path, text.getvalue())


def cell(mean, std, scale=1.0, digits=2):
    """'mean ± std' (std left out for one seed), '-' where the value does not exist."""
    if mean is None:
        return "-"
    text = f"{mean * scale:.{digits}f}"
    return text if std is None else f"{text} ± {std * scale:.{digits}f}"


def table_markdown(cfg, rows, results):
    """table.md: the command, how to read it, and one table per task and hand."""
    missing = [run.name for run in cfg.runs() if run not in results]
    lines = ["# PhysGraph: the paper's Table I and Table II, measured here", "",
             f"Made by `{cfg.command}` on {time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} CPU cores.", "",
             f"- Every run: `ppo.py` training on the `{cfg.reference}` reference, {cfg.envs} envs, {cfg.steps} env "
             f"steps, `{cfg.tokens}` tokens, 1 torch and 1 physics thread, {cfg.jobs} runs at a time; then its own evaluation, "
             f"{cfg.eval_episodes} episodes per row (`evaluation.json` in each run folder)" +
             (f"; extra ppo.py flags `{shlex.join(cfg.ppo_flags)}`" if cfg.ppo_flags else "") + ".",
             f"- Numbers are the mean ± sample standard deviation (n - 1) over the finished seeds "
             f"({', '.join(map(str, cfg.seeds))}); with one seed there is no ±. `runs`: the seeds a row "
             "averages (the zero-action replay: every run of the task, which all replay the same starts). "
             "`table.csv` holds these per-task numbers at full precision, SR as a fraction (the aggregate over "
             "tasks is in this file only).",
             "- SR (%): the share of evaluation episodes that reach the end of the reference. The headline is SR "
             "with mean actions from perturbed frame 0; also from random start frames, and with sampled actions "
             "(frame 0 / random). E_t, E_r, E_j, E_ft: the errors of the mean-action episodes from frame 0 "
             "(the floors: of their own episodes), averaged over each episode's frames until it ended. The headline's "
             "[95 % interval] is a bootstrap over seeds; with 3 seeds it is their min and max (an all-min "
             "resample has probability 1/27 > 2.5 %).",
             "- Floors: the zero-action replay (the reference itself) for mean actions, and the replay plus the "
             "same noise as each policy's final std for sampled actions.",
             "- **best**: the highest headline SR of the task, then the lowest E_t.",
             "- Minutes and steps/s: the training loop's own clock (`progress.csv`, without the evaluation).",
             "- The paper's numbers (ArtiMANO: Table I; Shadow, Allegro, Inspire: Table II, ManipTrans and "
             "PhysGraph on cut_bread and scoop_bowl only; no E_r) come from OakInk2 motion capture retargeted "
             "to the hand, Isaac Gym with 4096 envs and the best checkpoint within 8k epochs. Here the references "
             "are synthesised and the budget is small: the references differ, so compare the ordering of the "
             "policies, not the values. ManipTrans is the paper's MLP baseline, here `mlp`.",
             f"- This table written by: {ppo.provenance_line(ppo.provenance(table_process_args(cfg)))}.",
             f"- The finished runs' own provenance (`evaluation.json`): {run_provenance(results)}.", ""]
    if cfg.skip:
        lines += [f"Left out (`--skip`): {', '.join(stratum(t, h) for t, h in cfg.skip)}.", ""]
    if missing:
        lines += [f"Not finished ({len(missing)} of {len(cfg.runs())} runs): {', '.join(missing)}.", ""]
    lines += (aggregate_markdown(cfg, results) + parameters_markdown(cfg, results) + zero_shot_markdown(cfg, results)
              + (sweep.sweep_markdown(cfg, results) if cfg.sweep else []))
    for task, hand in cfg.cells():
        group = [r for r in rows if (r["task"], r["hand"]) == (task, hand)]
        if not group:
            continue
        oakink = f" (OakInk2 {PAPER_TASKS[task]})" if task in PAPER_TASKS else ""
        lines += [f"## {task}{oakink}, {hand}", "",
                  "| policy | runs | SR frame 0 (%) | [95 % interval] (per seed) | SR random (%) | SR sampled frame 0 "
                  "/ random (%) (per seed, frame 0) | curve AUC (%) | E_t (cm) "
                  "| E_r (deg) | E_j (cm) | E_ft (cm) | env steps | train min | steps/s | "
                  f"paper {paper_source(hand)}: SR (%) / E_t / E_j / E_ft |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in group:
            name = f"**{r['row']}** (best)" if r["best"] else (r["row"] if r["kind"] == "policy" else f"*{r['row']}*")
            sampled = " / ".join(cell(r[f"{c}_mean"], r[f"{c}_std"], 100, 0) for c in ("SR_sampled", "SR_sampled_random"))
            paper = (" / ".join(f"{r[f'paper_{m}']:.2f}" for m in PAPER_METRICS)
                     + f" ({PAPER_METHODS[r['policy']]})") if r.get("paper_SR") is not None else "-"
            training = (f"{r['env_steps']:.0f} | {r['train_minutes']:.1f} | {r['steps_per_s']:.0f}"
                        if r["kind"] == "policy" else "- | - | -")
            own = r["kind"] == "policy"
            interval = f"[{r['SR_low'] * 100:.0f}, {r['SR_high'] * 100:.0f}] ({r['SR_seeds']})" if own else "-"
            sampled += f" ({r['SR_sampled_seeds']})" if own else ""
            auc = cell(r["curve_auc"], None, 100, 0) if own else "-"
            lines.append(f"| {name} | {r['runs']} | {cell(r['SR_mean'], r['SR_std'], 100, 0)} | {interval} | "
                         f"{cell(r['SR_random_mean'], r['SR_random_std'], 100, 0)} | {sampled} | {auc} | "
                         f"{cell(r['E_t_mean'], r['E_t_std'])} | {cell(r['E_r_mean'], r['E_r_std'], digits=1)} | "
                         f"{cell(r['E_j_mean'], r['E_j_std'])} | {cell(r['E_ft_mean'], r['E_ft_std'])} | "
                         f"{training} | {paper} |")
        lines += ["", f"Learning curves: [curves_{task}_{hand}.svg](curves_{task}_{hand}.svg)", ""]
    return "\n".join(lines)


def stratum(task, hand):
    """The aggregate's name of one (task, hand) stratum, as its text prints it."""
    return f"{task} ({hand})"


def headline_scores(cfg, results, policy):
    """{task: SR from perturbed frame 0 with mean actions, per finished seed} of one policy (Artimano
    and every other hand of the table: each (task, hand) is one stratum)."""
    scores = {}
    for run, result in sorted(results.items(), key=lambda item: item[0].seed):
        if run.policy == policy:
            value = metric_of(result["evaluation"], "policy", "mean", "frame0", "success")
            scores.setdefault(stratum(run.task, run.hand), []).append(value)
    return scores


def aggregate_markdown(cfg, results):
    """Over all tasks (rliable): per policy the IQM of the headline SR over tasks x seeds with a
    stratified bootstrap interval, and the probability that PhysGraph beats each baseline; with
    several hands the same again per hand. Only the (task, hand) strata on which every policy with a
    finished run has finished every seed of the table count, so that every policy is aggregated over
    the same tasks, each with the same weight."""
    scores = {p: headline_scores(cfg, results, p) for p in cfg.policies}
    scores = {p: s for p, s in scores.items() if s}
    if not scores:
        return []
    strata = [stratum(task, hand) for task, hand in cfg.cells()]   # in table order
    complete = [t for t in strata if all(len(s.get(t, [])) == len(cfg.seeds) for s in scores.values())]
    absent = [p for p in cfg.policies if p not in scores]
    partial = [f"{t}: {sum(len(s.get(t, [])) for s in scores.values())} of {len(cfg.seeds) * len(scores)} runs"
               for t in strata if t not in complete]
    lines = ["## Over all tasks", "",
             "SR from perturbed frame 0 with mean actions. IQM: the interquartile mean over every task x seed "
             "(rliable); probability of improvement P(X > Y): per task the share of seed pairs where X is "
             "higher (ties half), averaged over the tasks; [95 % stratified bootstrap intervals, strata = task "
             f"x hand, seeds resampled within each, {stats.DEFAULT_REPS} replications]. Only the tasks on which "
             f"every policy here ({', '.join(scores)}) finished every seed ({', '.join(map(str, cfg.seeds))}) "
             "count: " + (", ".join(complete) or "none yet") + "." + (f" Left out until complete: {'; '.join(partial)}."
                                                                   if partial else "")
             + (f" No finished run yet, so not aggregated: {', '.join(absent)}." if absent else "")
             + (" With one seed there is nothing to resample: each interval is the point itself."
                if len(cfg.seeds) < 2 else ""), ""]
    if not complete:
        return lines
    lines += aggregate_tables(scores, complete)
    hands = [h for h in cfg.hands if any(t.endswith(f" ({h})") for t in complete)]
    for hand in hands if len(hands) > 1 else []:
        lines += [f"### {hand} alone", ""] + aggregate_tables(scores, [t for t in complete if t.endswith(f" ({hand})")])
    return lines


def aggregate_tables(scores, strata):
    """The IQM table and the P(PhysGraph > baseline) table over the given complete strata."""
    scores = {p: {t: s[t] for t in strata} for p, s in scores.items()}
    lines = ["| policy | tasks | runs | IQM SR (%) [95 %] |", "|---|---|---|---|"]
    for policy, by_task in scores.items():
        lines.append(f"| {policy} | {len(by_task)} | {sum(map(len, by_task.values()))} | "
                     f"{stats.format_interval(*stats.stratified_iqm_interval(by_task))} |")
    if "physgraph" in scores and len(scores) > 1:
        lines += ["", "| comparison | tasks | P(X > Y) [95 %] |", "|---|---|---|"]
        for other in [p for p in scores if p != "physgraph"]:
            interval = stats.probability_of_improvement_interval(scores["physgraph"], scores[other])
            lines.append(f"| physgraph > {other} | {len(strata)} | {stats.format_interval(*interval, digits=2, scale=1)} |")
    return lines + [""]


# Parameters per hand, beside the paper's counts ---------------------------------------------

PAPER_PARAMETERS = (1_950_792, 3_785_187)   # the paper's PhysGraph and ManipTrans (with its two frozen imitators)


def maniptrans_parameters(e):
    """ManipTrans as the paper counts it: the residual MLP on the full observation plus two frozen
    imitators (the same MLP on one hand's own observation, one hand's actions). Returns (that count,
    the residual's own: the `mlp` policy here). Built on the meta device: shapes only, no weights to
    initialise (an orthogonal init of these layers takes seconds)."""
    g = e.graph
    per_hand = sum(g["token_dim"][t] for t in g["token_type"] if g["token_type_names"][t].startswith("rh_"))
    with torch.device("meta"):
        residual = physgraph.count_parameters(physgraph.MLPPolicy(e.flat_dim, e.num_actions))
        imitator = physgraph.count_parameters(physgraph.MLPPolicy(per_hand, e.num_actions // 2))
    return residual + 2 * imitator, residual


def parameter_counts(cfg, task, hand):
    """(PhysGraph, the MLP, ManipTrans as the paper counts it) for one task's scene with one hand: the
    policies ppo.py builds for the table's runs (its preset, layers and other flags after `--`)."""
    args = cfg.run_args(TableRun(task, hand, "physgraph", cfg.seeds[0]))
    return _parameter_counts(task, hand, args.reference, args.tokens, tuple(sorted(ppo.policy_options(args).items())))


@functools.lru_cache(maxsize=None)
def _parameter_counts(task, hand, reference, tokens, options):
    e = envlib.Env(task, hand, num_envs=1, reference=reference, tokens=tokens)
    maniptrans, mlp = maniptrans_parameters(e)
    return physgraph.count_parameters(ppo.make_policy("physgraph", e, **dict(options))), mlp, maniptrans


def parameters_markdown(cfg, results):
    """Per hand of the finished runs (counted on its first task here): the parameters of PhysGraph
    and the MLP as trained, and ManipTrans as the paper counts it."""
    first = {}
    for hand in cfg.hands:
        for task in cfg.tasks:
            if any((r.task, r.hand) == (task, hand) for r in results):
                first.setdefault(hand, task)
    if not first:
        return []
    ours, theirs = PAPER_PARAMETERS
    preset = cfg.run_args(TableRun(cfg.tasks[0], cfg.hands[0], "physgraph", cfg.seeds[0])).preset
    lines = ["## Parameters", "",
             f"Learnable scalars of the policies as ppo.py builds them for each hand (`{cfg.tokens}` tokens), counted on "
             "the hand's first task here. ManipTrans as the paper counts it: the residual MLP (the `mlp` policy) plus two "
             f"frozen imitators on one hand's own observation. The paper: {ours:,} against {theirs:,} ({ours / theirs:.1%}), "
             "PhysGraph at its own size, which is `--preset paper` here (`python bench.py params` prints that count per hand).", "",
             f"| hand | task | PhysGraph (`{preset}` preset, the runs') | MLP | PhysGraph / MLP | ManipTrans as the paper counts it |",
             "|---|---|---|---|---|---|"]
    for hand, task in first.items():
        graph_policy, mlp, maniptrans = parameter_counts(cfg, task, hand)
        lines.append(f"| {hand} | {task} | {graph_policy:,} | {mlp:,} | {graph_policy / mlp:.1%} | {maniptrans:,} |")
    return lines + [""]


def table_process_args(cfg):
    """The Args that a new run of the table gets here (1 torch and 1 physics thread, its precision as
    resolved on this CPU), for the provenance line of table.md."""
    return dataclasses.replace(cfg.run_args(cfg.runs()[0]), threads=1, physics_threads=1)


def run_provenance(results):
    """The distinct (commit, CPU, precision) of the finished runs, with their counts."""
    found = {}
    for result in results.values():
        prov = result["evaluation"].get("provenance")
        key = (f"commit {prov['commit']}, {prov['cpu']} ({prov['cpu_capability']}), {prov['precision']}"
               if prov else "not recorded")
        found[key] = found.get(key, 0) + 1
    return "; ".join(f"{key}: {n} run(s)" for key, n in sorted(found.items())) or "none yet"


def curve_series(curves, key, interval=False):
    """One policy's curve of column `key` (progress.csv or curve.csv) over its seeds: at each env-step
    count, the mean of the seeds that have a value there, and as the band their min and max or, with
    interval, the mean's 95 % bootstrap interval (stats.mean_interval, the table's own: with three
    seeds the same min and max; for the few curve-check points, not every training iteration)."""
    by_step = {}
    for curve in curves:
        for step, value in zip(curve["env_steps"], curve[key]):
            if math.isfinite(value):
                by_step.setdefault(step, []).append(value)
    steps = sorted(by_step)
    bands = [stats.mean_interval(by_step[s]) if interval else
             (statistics.fmean(by_step[s]), min(by_step[s]), max(by_step[s])) for s in steps]
    return {"x": steps, "y": [b[0] for b in bands], "band_low": [b[1] for b in bands], "band_high": [b[2] for b in bands]}


def floor_series(cfg, results, task, hand):
    """The SR panel's dashed floor: the zero-action replay's SR from perturbed frame 0, the mean over
    the task's finished runs (they all replay the same starts), across the budget; None without runs."""
    floors = [metric_of(results[r]["evaluation"], "replay", "mean", "frame0", "success") for r in results
              if (r.task, r.hand) == (task, hand)]
    floors = [f for f in floors if f is not None]
    if not floors:
        return None
    return {"label": "zero-action replay (floor)", "color": FLOOR_COLOR, "dashed": True, "x": [0, cfg.steps],
            "y": [statistics.fmean(floors)] * 2}


CURVE_PANELS = (  # (file: progress.csv or curve.csv, its column, panel title, y label, y values the axis shows at least)
    ("curve", "success", "SR from perturbed frame 0", "SR (mean actions, curve checks)", (0.0, 1.0)),
    ("progress", "success_rate", "training success rate", "success rate", (0.0, 1.0)),
    ("progress", "env_reward", "training reward per step", "env reward", ()))
CURVE_SIZE = (480, 320)        # px of one panel


def write_curves(cfg, results):
    """curves_<task>_<hand>.svg (success rate and reward over env steps, one line per policy, a band over
    its seeds, the replay floor dashed under the curve checks) for every task and hand with a finished
    run, and curves.html showing them all. Returns the paths written."""
    paths, sections = [], []
    for task, hand in cfg.cells():
        charts = []
        for source, key, title, y_label, y_range in CURVE_PANELS:
            per_policy = [(p, [results[r][source] for r in results
                               if (r.task, r.hand, r.policy) == (task, hand, p) and results[r][source]])
                          for p in cfg.policies]
            per_policy = [(p, curves) for p, curves in per_policy if curves]
            if per_policy:
                series = [{"label": f"{p} ({len(c)} seed{'s' * (len(c) > 1)})",
                           "color": CHART_PALETTE[cfg.policies.index(p) % len(CHART_PALETTE)],
                           **curve_series(c, key, interval=source == "curve")}
                          for p, c in per_policy]
                floor = floor_series(cfg, results, task, hand) if source == "curve" else None
                charts.append(svg_line_chart(f"{task} ({hand}): {title}", "env steps", y_label,
                                             series + ([floor] if floor else []), *CURVE_SIZE,
                                             x_range=(0, cfg.steps), y_range=y_range))
        if not charts:
            continue
        svg = svg_panels(charts, *CURVE_SIZE)
        path = os.path.join(cfg.out, f"curves_{task}_{hand}.svg")
        ppo.write_atomic(path, svg)
        paths.append(path)
        sections.append(f"<h2>{xml_escape(task)}, {xml_escape(hand)}</h2>\n{svg}")
    html = ("<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>PhysGraph table: learning curves</title>"
            "</head><body>\n<h1>Learning curves</h1>\n<p>Made by <code>" + xml_escape(cfg.command) + "</code>; "
            "the table: <a href=\"table.md\">table.md</a>. Lines: the mean over seeds; bands: for the SR checks "
            "the mean's 95 % bootstrap interval (with three seeds their min and max), for the training curves "
            "the seeds' min and max; dashed: the zero-action replay's SR from perturbed frame 0."
            "</p>\n" + "\n".join(sections) + "\n</body></html>\n")
    ppo.write_atomic(os.path.join(cfg.out, "curves.html"), html)
    return paths + [os.path.join(cfg.out, "curves.html")]


def write_table(cfg):
    """table.md, table.csv and the curves from the runs finished so far; returns the paths."""
    results = collect_results(cfg)
    rows = aggregate_rows(cfg, results)
    os.makedirs(cfg.out, exist_ok=True)
    ppo.write_atomic(os.path.join(cfg.out, "table.md"), table_markdown(cfg, rows, results) + "\n")
    write_csv(os.path.join(cfg.out, "table.csv"), rows)
    return ([os.path.join(cfg.out, "table.md"), os.path.join(cfg.out, "table.csv")] + write_curves(cfg, results)
            + (sweep.write_sweep_figures(cfg, results) if cfg.sweep else []))


def main(argv):
    """`bench.py table ...`: exit code 0 all runs finished, 1 some failed, 2 bad flags, 130 interrupted."""
    try:
        cfg = parse_table_args(argv)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)   # its own evaluations (zero-shot, sweep) beside --jobs runs of 1 thread each:
        try:                       # with 2 threads on 2 shared cores they took 6-9 times as long
            return run_table(cfg)
        finally:
            torch.set_num_threads(threads)
    except ppo.UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
