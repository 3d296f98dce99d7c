"""PPO and command-line tests (merged into test_physgraph.py)."""
import csv
import os

import pytest
import torch

import ppo

TINY = ["--envs", "4", "--horizon", "8", "--minibatch", "16", "--epochs", "1", "--eval-episodes", "2",
        "--policy", "mlp", "--checkpoint-every", "1"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("run"))
    assert ppo.main(TINY + ["--steps", "64", "--out", out]) == 0
    return out


def test_two_iterations_write_csv_and_checkpoint(tiny_run, capsys):
    with open(os.path.join(tiny_run, "progress.csv")) as f:
        rows = list(csv.DictReader(f))
    assert [int(r["env_steps"]) for r in rows] == [32, 64]
    assert all(float(r["steps_per_s"]) > 0 for r in rows)
    ckpt = torch.load(os.path.join(tiny_run, "checkpoint.pt"), weights_only=False)
    assert ckpt["state"]["env_steps"] == 64 and ckpt["state"]["iteration"] == 2
    assert {"policy", "value_norm", "optimizer", "rng", "args", "meta"} <= set(ckpt)
    assert "flat_norm.mean" in ckpt["policy"] and ckpt["policy"]["flat_norm.count"] > 0  # normaliser saved
    assert not any(f.endswith(".tmp") for f in os.listdir(tiny_run))  # written atomically


def test_resume_continues_the_step_count(tiny_run):
    assert ppo.main(["--resume", tiny_run, "--steps", "96"]) == 0
    ckpt = torch.load(os.path.join(tiny_run, "checkpoint.pt"), weights_only=False)
    assert ckpt["state"]["env_steps"] == 96 and ckpt["state"]["iteration"] == 3
    with open(os.path.join(tiny_run, "progress.csv")) as f:
        assert [int(r["env_steps"]) for r in csv.DictReader(f)] == [32, 64, 96]


def test_checkpoint_round_trip_gives_the_same_policy(tiny_run):
    args, _ = ppo.parse_args(["--eval", os.path.join(tiny_run, "checkpoint.pt")])
    policy, saved, env = ppo.load_for_eval(args.eval, args)
    again, _, _ = ppo.load_for_eval(args.eval, args)
    obs = env.reset()
    for a, b in zip(policy(obs), again(obs)):
        assert torch.equal(a, b)
    ckpt = torch.load(args.eval, weights_only=False)
    assert torch.equal(policy.flat_norm.mean, ckpt["policy"]["flat_norm.mean"])


def test_eval_prints_the_table(tiny_run, capsys):
    assert ppo.main(["--eval", os.path.join(tiny_run, "checkpoint.pt"), "--eval-episodes", "2"]) == 0
    out = capsys.readouterr().out
    assert "| policy | start | SR |" in out
    for row in ("| mlp | frame 0 |", "| mlp | random |", "| zero-action replay | frame 0 |", "| zero-action replay | random |"):
        assert row in out


@pytest.mark.parametrize("argv, message", [
    (["--task", "juggle"], "unknown task 'juggle'; valid tasks: spread_bread"),
    (["--hand", "robotiq"], "unknown hand 'robotiq'; valid hands: artimano"),
    (["--policy", "lstm"], "unknown policy 'lstm'; valid policies: physgraph, nobias, mlp"),
    (["--envs", "0"], "--envs must be a positive number"),
    (["--envs", "-3"], "--envs must be a positive number"),
    (["--eval", "/nonexistent/checkpoint.pt"], "checkpoint not found: /nonexistent/checkpoint.pt"),
])
def test_bad_input_exits_2_with_one_line(argv, message, capsys):
    assert ppo.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_checkpoint_for_another_policy_is_refused(tiny_run, capsys):
    path = os.path.join(tiny_run, "checkpoint.pt")
    assert ppo.main(["--eval", path, "--policy", "physgraph"]) == 2
    err = capsys.readouterr().err.strip()
    assert "is for policy 'mlp', not 'physgraph'" in err and len(err.splitlines()) == 1


def test_command_line_exit_code(tmp_path):
    import subprocess
    import sys
    result = subprocess.run([sys.executable, "ppo.py", "--task", "nope"], capture_output=True, text=True,
                            cwd=os.path.dirname(os.path.abspath(ppo.__file__)))
    assert result.returncode == 2 and "valid tasks" in result.stderr and "Traceback" not in result.stderr


def test_checkpoint_for_another_graph_or_task_is_refused(tiny_run, tmp_path, capsys):
    ckpt = torch.load(os.path.join(tiny_run, "checkpoint.pt"), weights_only=False)
    other_graph = dict(ckpt, meta={**ckpt["meta"], "node_names": ckpt["meta"]["node_names"][:-1]})
    torch.save(other_graph, tmp_path / "graph.pt")
    assert ppo.main(["--eval", str(tmp_path / "graph.pt")]) == 2
    assert "trained on another graph" in capsys.readouterr().err
    run = tmp_path / "other_task"
    run.mkdir()
    torch.save(dict(ckpt, meta={**ckpt["meta"], "hand": "shadow"}), run / "checkpoint.pt")
    assert ppo.main(["--resume", str(run)]) == 2
    assert "is for hand 'shadow', not 'artimano'" in capsys.readouterr().err
