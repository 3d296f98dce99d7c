"""Few-seed statistics for `bench.py table`, the way rliable reports them (Agarwal et al.,
NeurIPS 2021, "Deep RL at the edge of the statistical precipice"), in numpy alone.

bench.py collects one score per (task, policy, seed) and reports, per task and policy, the mean
over seeds with a percentile bootstrap interval (`mean_interval`); per policy over all tasks, the
interquartile mean with a stratified bootstrap interval (`stratified_iqm_interval`); and per pair
of policies the probability of improvement (`probability_of_improvement_interval`).
`format_interval` writes a Markdown cell. Scores are "higher is better": pass -error for errors.

Definitions, as in rliable (`rliable/metrics.py`, `rliable/library.py`):
- IQM: scipy.stats.trim_mean(x, 0.25): sort, drop floor(0.25 n) runs from each end, average the rest.
- Stratified bootstrap: the strata are the tasks; each replication resamples every task's seeds
  with replacement within that task (never across tasks) and recomputes the statistic.
- Interval: the percentile method, the (1 - level) / 2 and (1 + level) / 2 quantiles of the
  replications (linear interpolation, as np.percentile in arch.bootstrap). Like rliable's, it
  need not contain the point estimate, though it does for all but odd samples.
rliable draws from numpy's global RandomState; here a seed or Generator is passed in, so numbers
are reproducible but not identical to rliable's.
"""
from typing import NamedTuple, Optional

import numpy as np

TRIM_SHARE = 0.25        # IQM: share of the runs dropped from each end (interquartile)
TIE_CREDIT = 0.5         # probability of improvement: a tied pair counts one half
DEFAULT_REPS = 50_000    # bootstrap replications (rliable's get_interval_estimates default)
DEFAULT_LEVEL = 0.95     # interval coverage


class Interval(NamedTuple):
    """A point estimate and its bootstrap interval, in the scores' units."""
    point: float
    low: float
    high: float


def _seeds(values, name="values"):
    """values as a float (n_seeds,) array; ValueError if empty, not 1-D or not finite."""
    array = np.asarray(values, dtype=float)
    if array.ndim != 1 or array.size == 0:
        raise ValueError(f"{name}: expected a non-empty 1-D array of seed scores, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: scores must be finite, got {array.tolist()}")
    return array


def _tasks(scores, name="scores"):
    """{task: (n_seeds,) array} in sorted task order (so the draws do not depend on dict order)."""
    if not scores:
        raise ValueError(f"{name}: no tasks")
    return {task: _seeds(scores[task], f"{name}[{task!r}]") for task in sorted(scores)}


def _quantiles(replications, level):
    """The percentile interval (low, high) of the (reps,) bootstrap replications."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be strictly between 0 and 1, got {level}")
    tail = (1.0 - level) / 2
    low, high = np.quantile(replications, [tail, 1.0 - tail])
    return float(low), float(high)


def _resample(values, reps, rng):
    """(reps, n_seeds): `reps` draws of the seeds with replacement, within this array only."""
    if reps < 1:
        raise ValueError(f"reps must be at least 1, got {reps}")
    return values[rng.integers(0, values.size, size=(reps, values.size))]


def _iqm_rows(rows):
    """IQM of each row of (reps, n) -> (reps,): sort, keep [floor(n/4), n - floor(n/4))."""
    n = rows.shape[-1]
    cut = int(TRIM_SHARE * n)  # scipy.stats.trim_mean's rule: whole runs, rounded down
    return np.sort(rows, axis=-1)[..., cut:n - cut].mean(axis=-1)


def iqm(values):
    """Interquartile mean of a 1-D array: rliable's aggregate_iqm, i.e. scipy.stats.trim_mean(x,
    0.25): sort, drop floor(0.25 n) values from each end, average the rest. With n < 4 nothing is
    dropped (the plain mean); n = 8 keeps the middle 4; n = 18 drops 4 per end and keeps 10."""
    return float(_iqm_rows(_seeds(values)[None])[0])


def mean_interval(values, reps=DEFAULT_REPS, level=DEFAULT_LEVEL, seed=0):
    """Mean over the seeds of one (task, policy) and its percentile bootstrap interval (the seeds
    resampled with replacement). One seed gives (v, v, v); with three, an all-min or all-max
    resample has probability 1/27 > 2.5 %, so the 95 % interval is (min, max).
    seed: an int or a np.random.Generator."""
    values = _seeds(values)                                            # (n_seeds,)
    means = _resample(values, reps, np.random.default_rng(seed)).mean(axis=1)  # (reps,)
    return Interval(float(values.mean()), *_quantiles(means, level))


def stratified_iqm_interval(scores, reps=DEFAULT_REPS, level=DEFAULT_LEVEL, seed=0):
    """IQM of one policy over all tasks x seeds pooled, and its stratified bootstrap interval.
    scores: {task: (n_seeds,) array}. Each replication resamples every task's seeds within that
    task, pools the resamples and takes their IQM. Tasks with more seeds weigh more in the pool
    (rliable assumes the same runs on every task)."""
    tasks = _tasks(scores)
    rng = np.random.default_rng(seed)
    pooled = np.concatenate(list(tasks.values()))                      # (n_runs,)
    resampled = np.concatenate([_resample(v, reps, rng) for v in tasks.values()], axis=1)  # (reps, n_runs)
    return Interval(float(_iqm_rows(pooled[None])[0]), *_quantiles(_iqm_rows(resampled), level))


def _improvement_rows(x, y):
    """P(X > Y) per row: x (reps, n_x), y (reps, n_y) -> (reps,): the share of pairs (i, j) with
    x_i > y_j, a tie counting TIE_CREDIT (the Mann-Whitney U over n_x n_y, as rliable)."""
    pairs_x, pairs_y = x[:, :, None], y[:, None, :]                    # (reps, n_x, 1), (reps, 1, n_y)
    wins = (pairs_x > pairs_y) + TIE_CREDIT * (pairs_x == pairs_y)     # (reps, n_x, n_y)
    return wins.mean(axis=(1, 2))


def _paired_tasks(x, y):
    """x, y checked by _tasks, and over the same tasks; ValueError otherwise."""
    x, y = _tasks(x, "x"), _tasks(y, "y")
    if x.keys() != y.keys():
        raise ValueError(f"x and y must cover the same tasks, got {sorted(x)} and {sorted(y)}")
    return x, y


def probability_of_improvement(x, y):
    """Average over tasks of P(X > Y) on that task: the share of seed pairs (i, j) with
    x_i > y_j, ties counting one half. x, y: {task: (n_seeds,) array}, the same tasks."""
    x, y = _paired_tasks(x, y)
    return float(np.mean([_improvement_rows(x[t][None], y[t][None])[0] for t in x]))


def probability_of_improvement_interval(x, y, reps=DEFAULT_REPS, level=DEFAULT_LEVEL, seed=0):
    """probability_of_improvement(x, y) and its stratified bootstrap interval: in each
    replication each policy's seeds are resampled within each task, independently."""
    x, y = _paired_tasks(x, y)
    rng = np.random.default_rng(seed)
    per_task = [_improvement_rows(_resample(x[t], reps, rng), _resample(y[t], reps, rng)) for t in x]
    replications = np.mean(per_task, axis=0)                           # (reps,)
    return Interval(probability_of_improvement(x, y), *_quantiles(replications, level))


def format_interval(point: Optional[float], low=None, high=None, scale=100, digits=0):
    """A Markdown cell: "67 [33, 100]" for (0.667, 0.333, 1.0); "-" where there is no value;
    the point alone where there is no interval."""
    if point is None:
        return "-"
    text = f"{point * scale:.{digits}f}"
    if low is None or high is None:
        return text
    return f"{text} [{low * scale:.{digits}f}, {high * scale:.{digits}f}]"
