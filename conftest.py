"""Fixtures and helpers that several sections of test_physgraph.py share.

pytest finds the fixtures here by itself; the test file imports the plain helpers and constants
with `from conftest import ...`.

- A small hand-made physical graph for the policy tests: one right hand (palm, thumb 1-3,
  index 1-3), a tool and an object, with its token layout (a state token, 7 link tokens, tool,
  object): `small_graph()`, `make_obs()`, `token_of()`, `randomise_bias()`, the small policy
  config CFG and the `policy` fixture.
- Environments and runs, each made once per test module: `replay_env` (spread_bread, the clean
  reference, frame-0 starts), `tiny_run` (a 2-iteration MLP run at the TINY flags, with its
  evaluation and report), `reference_file` (spread_bread's clean reference saved as an .npz
  file) and `report_run` (a 2-iteration PhysGraph run and its report page).
- The `slow` marker (more than about 5 s on an idle 2-core machine: trainings of more than a
  few iterations or with their evaluation, the gloo spawn, the report, subprocess --help calls,
  and every test that needs `tiny_run` or `report_run`, whose trainings run once per module):
  `pytest test_physgraph.py` runs every test, `pytest test_physgraph.py -m "not slow"` is the
  quick loop.

Like physgraph.py, env.py and ppo.py, this file imports nothing from bench.py or tools/ (the
import-graph test reads every top-level .py file but the test_*.py ones).
"""
import dataclasses
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import env as envlib
import physgraph as pg
import ppo
import tasks


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: more than about 5 s on an idle 2-core machine (trainings, the gloo "
                                       "spawn, the report, --help subprocesses, the users of tiny_run and report_run); "
                                       "the quick loop is -m 'not slow'")


# ---- the small graph of the policy tests ----

# one right hand (palm, thumb 1-3, index 1-3), a tool and an object
NAMES = ['rh_palm', 'rh_thumb1', 'rh_thumb2', 'rh_thumb3', 'rh_index1', 'rh_index2', 'rh_index3', 'tool', 'object']
PALM, THUMB1, THUMB2, THUMB3, INDEX1, INDEX2, INDEX3, TOOL, OBJECT = range(len(NAMES))
BONES = [(PALM, THUMB1), (THUMB1, THUMB2), (THUMB2, THUMB3), (PALM, INDEX1), (INDEX1, INDEX2),
         (INDEX2, INDEX3), (TOOL, PALM), (OBJECT, PALM), (TOOL, OBJECT)]
N = len(NAMES)
TOKEN_NODE = [PALM] + list(range(INDEX3 + 1)) + [TOOL, OBJECT]      # state token, 7 link tokens, tool, object
TOKEN_TYPE = [0] + [1] * 7 + [2, 3]
T = len(TOKEN_NODE)
STATE_TOKEN, PALM_LINK_TOKEN = 1, 2                                   # token indices after [POL]
A = 5                                                                 # actions
CFG = dataclasses.replace(pg.PRESETS['cpu'], d_model=16, n_layers=2, d_ffn=32, tokenizer_hidden=(16,),
                          action_hidden=(32,), value_hidden=(32,))


def token_of(node):
    """Index (with [POL] at 0) of the last token that maps to `node` (its link token)."""
    return max(i for i, n in enumerate(TOKEN_NODE) if n == node) + 1


def small_graph():
    return dict(node_names=NAMES, bone_edges=np.array(BONES),
                node_finger=np.array([-1, 0, 0, 0, 1, 1, 1, -1, -1]),
                node_level=np.array([0, 1, 2, 3, 1, 2, 3, -1, -1]),
                node_side=np.array([0, 0, 0, 0, 0, 0, 0, -1, -1]),
                token_type=np.array(TOKEN_TYPE), token_type_names=['rh_state', 'rh_link', 'tool', 'object'],
                token_node=np.array(TOKEN_NODE), token_dim=[5, 4, 6, 3])


def make_obs(B, seed=0, contacts=()):
    """contacts: (batch index, node u, node v) triples, made symmetric."""
    g = torch.Generator().manual_seed(seed)
    dims = small_graph()['token_dim']
    tokens = torch.randn(B, T, max(dims), generator=g)
    for t, ty in enumerate(TOKEN_TYPE):
        tokens[:, t, dims[ty]:] = 0
    contact = torch.zeros(B, N, N, dtype=torch.bool)
    for b, u, v in contacts:
        contact[b, u, v] = contact[b, v, u] = True
    pos = torch.randn(B, N, 3, generator=g) * 0.05      # a few cm apart, so the RBF is not ~0
    return dict(tokens=tokens, contact=contact, pos=pos, flat=tokens.flatten(1))


def randomise_bias(bias, seed=1):
    """Give every bias parameter a distinct random value, so that each term shows."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in bias.named_parameters():
            p.copy_(torch.randn(p.shape, generator=g))
        bias.log_sigma.fill_(math.log(0.07))


@pytest.fixture
def policy():
    torch.manual_seed(0)
    return pg.PhysGraphPolicy(small_graph(), A, CFG)


# ---- environments and runs, made once per module ----

@pytest.fixture(scope="module")
def replay_env():
    return envlib.Env("spread_bread", "artimano", num_envs=4, seed=0, random_start=False, reference="clean")


TINY = ["--envs", "4", "--horizon", "8", "--minibatch", "16", "--epochs", "1", "--eval-episodes", "2",
        "--curve-episodes", "0", "--policy", "mlp", "--checkpoint-every", "1"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A 2-iteration MLP run; tests that change a run copy it first."""
    out = str(tmp_path_factory.mktemp("run"))
    assert ppo.main(TINY + ["--steps", "64", "--out", out]) == 0
    return out


@pytest.fixture(scope="module")
def reference_file(tmp_path_factory):
    task = tasks.get("spread_bread")
    path = str(tmp_path_factory.mktemp("ref") / "spread_bread.npz")
    tasks.save_reference_file(path, task, "artimano", tasks.load_reference(task, "artimano", "clean"))  # smooth: resampling is checked
    return path


def report_of(run):
    """The text of a run folder's report.html."""
    with open(os.path.join(run, "report.html")) as f:
        return f.read()


@pytest.fixture(scope="module")
def report_run(tmp_path_factory):
    """A 2-iteration PhysGraph run without its evaluation table (tiny_run's report has one), then
    its report by `python ppo.py --report` in a fresh process (ppo.py sets MUJOCO_GL before mujoco
    is imported; this test process imported it already)."""
    out = str(tmp_path_factory.mktemp("report"))
    assert ppo.main(TINY + ["--policy", "physgraph", "--steps", "64", "--no-eval", "--out", out]) == 0
    assert not os.path.exists(os.path.join(out, "report.html"))                      # --no-eval: no report either
    result = subprocess.run([sys.executable, "ppo.py", "--report", out, "--threads", "1"], capture_output=True,
                            text=True, cwd=os.path.dirname(os.path.abspath(ppo.__file__)))
    assert result.returncode == 0 and "report.html" in result.stdout, result.stderr
    return report_of(out)
