"""Environment tests (merged into test_physgraph.py)."""
import mujoco
import numpy as np
import pytest
import torch

import env as envlib
import tasks

torch.set_num_threads(2)


@pytest.fixture(scope="module")
def replay_env():
    return envlib.Env("spread_bread", "artimano", num_envs=4, seed=0, random_start=False)


def test_graph_is_derived_from_the_mjcf_body_tree(replay_env):
    e, g = replay_env, replay_env.graph
    m = e.model
    names = g["node_names"]
    assert len(names) == 34 and names[-2:] == ["spoon", "bread"]
    assert names[0] == "rh_palm" and names[16] == "lh_palm"
    # Every parent-child pair of hand bodies in the compiled model is a bone edge, and nothing else
    # except the tool/object links to both palms and to each other.
    expected = set()
    for i, n in enumerate(names[:-2]):
        parent = m.body(int(m.body_parentid[m.body(n).id])).name
        if parent in names:
            expected.add(frozenset((names.index(parent), i)))
    palms = [names.index("rh_palm"), names.index("lh_palm")]
    expected |= {frozenset((p, 32)) for p in palms} | {frozenset((p, 33)) for p in palms} | {frozenset((32, 33))}
    assert {frozenset(e) for e in g["bone_edges"].tolist()} == expected
    assert len(expected) == 2 * 15 + 5
    levels = dict(zip(names, g["node_level"]))
    assert levels["rh_palm"] == 0 and levels["lh_index1"] == 1 and levels["rh_thumb2"] == 2 and levels["lh_pinky3"] == 3
    assert levels["spoon"] == -1 and levels["bread"] == -1
    fingers = dict(zip(names, g["node_finger"]))
    assert fingers["rh_thumb3"] == 0 and fingers["lh_pinky1"] == 4 and fingers["rh_palm"] == -1
    assert list(g["node_side"][:16]) == [0] * 16 and list(g["node_side"][16:32]) == [1] * 16
    # Tokens: state + 16 links per hand, then tool and object; state tokens map to their palm.
    assert len(g["token_type"]) == 36
    assert g["token_node"][0] == palms[0] and g["token_node"][17] == palms[1]
    assert g["token_type_names"][g["token_type"][0]] == "rh_state" and g["token_type_names"][g["token_type"][-1]] == "object"


def test_reference_never_puts_a_hand_link_5mm_inside_tool_or_object():
    task = tasks.get("spread_bread")
    ref = envlib.load_reference(task, "artimano")
    model = envlib.build_spec(task, "artimano", sensors=False).compile()
    data = mujoco.MjData(model)
    hjs = [envlib.hand_joints(model, s) for s in envlib.SIDES]
    hands = {model.body(n).id for n in envlib.hand_link_names(model)}
    parts = {model.body("spoon").id, model.body("bread").id}
    deepest = 0.0
    for frame in range(0, len(ref["ctrl"]), 5):
        data.qpos[:] = envlib._hand_state_qpos(model, hjs, ref, frame)
        mujoco.mj_forward(model, data)
        deepest = max(deepest, envlib._hand_part_penetration(model, data, hands, parts))
    assert deepest <= envlib.MAX_PENETRATION
    # The grasp is real: the right hand touches the spoon, the left the bread, and spoon meets bread.
    touching = {(model.body(model.geom_bodyid[c.geom[0]]).name, model.body(model.geom_bodyid[c.geom[1]]).name)
                for c in data.contact[: data.ncon]}
    assert any("spoon" in p and any(n.startswith("rh_") for n in p) for p in touching)
    assert any("bread" in p and any(n.startswith("lh_") for n in p) for p in touching)


def _contact_pairs_from_mujoco(e, data):
    names = e.graph["node_names"]
    node_of_body = {int(b): i for i, b in enumerate(e.node_body)}
    pairs = set()
    for c in data.contact[: data.ncon]:
        a, b = node_of_body.get(int(e.model.geom_bodyid[c.geom[0]])), node_of_body.get(int(e.model.geom_bodyid[c.geom[1]]))
        if a is None or b is None:
            continue
        if {names[a].startswith(("rh_", "lh_")), names[b].startswith(("rh_", "lh_"))} == {True}:
            continue  # hands never collide with themselves
        pairs.add(frozenset((a, b)))
    return pairs


def test_contact_matrix_matches_mujoco_contact_list(replay_env):
    e = replay_env
    obs = e.reset()
    checked = 0
    for step in range(70):
        obs, *_ = e.step(torch.zeros(e.num_envs, e.num_actions))
        if step % 10 != 9:
            continue
        for i in range(e.num_envs):
            contact = obs["contact"][i]
            assert torch.equal(contact, contact.T)
            ours = {frozenset(p) for p in torch.nonzero(contact).tolist()}
            theirs = _contact_pairs_from_mujoco(e, e.data(i))
            assert ours == theirs
            checked += len(theirs)
    assert checked > 0  # the replay does make contacts (grasp, bread under the left palm, spoon on bread)


def test_contact_force_matches_mj_contact_force(replay_env):
    e = replay_env
    e.reset()
    for _ in range(20):
        e.step(torch.zeros(e.num_envs, e.num_actions))
    data = e.data(0)
    node_of_body = {int(b): i for i, b in enumerate(e.node_body)}
    net = {}
    for j, c in enumerate(data.contact[: data.ncon]):
        a, b = node_of_body.get(int(e.model.geom_bodyid[c.geom[0]])), node_of_body.get(int(e.model.geom_bodyid[c.geom[1]]))
        if a is None or b is None:
            continue
        f = np.zeros(6)
        mujoco.mj_contactForce(e.model, data, j, f)
        world = c.frame.reshape(3, 3).T @ f[:3]  # contact frame -> world
        sign = 1.0 if (a, b) in {(int(x), int(y)) for x, y in zip(e.pair_a, e.pair_b)} else -1.0
        key = (min(a, b), max(a, b))
        net[key] = net.get(key, 0) + sign * world
    for k, (a, b) in enumerate(zip(e.pair_a, e.pair_b)):
        expected = np.linalg.norm(net.get((min(a, b), max(a, b)), np.zeros(3)))
        assert e._force[0, k] == pytest.approx(expected, rel=1e-4, abs=1e-4)


def test_zero_actions_replay_the_reference_for_a_second(replay_env):
    e = replay_env
    e.reset()
    part_err, link_err = [], []
    for _ in range(60):
        _, reward, terminated, truncated, info = e.step(torch.zeros(e.num_envs, e.num_actions))
        assert not terminated.any() and not truncated.any()
        _, _, err = e._reward_and_errors()
        part_err.append(err["part"].max())
        link_err.append(err["link"].mean())
    assert max(part_err) < 0.01  # tool and object within 1 cm of the reference
    assert np.mean(link_err) < 0.005  # hand links within 5 mm on average
    assert (e._force @ e.own_part_sensor.T > 0).all()  # both hands still hold their parts


def test_reward_terms_on_known_states(replay_env):
    e = replay_env
    e.reset()  # exactly at reference frame 0
    e._vel = np.zeros((e.num_envs, len(e.node_body), 3))
    reward, terms, err = e._reward_and_errors()
    assert np.allclose(err["link"], 0, atol=1e-9) and np.allclose(err["part"], 0, atol=1e-9)
    assert terms["wrist_pos"] == pytest.approx(2 * envlib.REWARD_WRIST_POS[0])
    assert terms["fingertips"] == pytest.approx(2 * sum(w for w, _ in envlib.REWARD_TIP.values()))
    assert terms["part_pos"] == pytest.approx(2 * envlib.REWARD_PART_POS[0])
    # Move the spoon 1 cm along x: its position term falls to 5 exp(-80 * 0.01).
    adr = e.part_qpos[0]
    e._qpos[:, adr] += 0.01
    e.batch.forward()
    _, terms, err = e._reward_and_errors()
    assert err["part"][:, 0] == pytest.approx(0.01, abs=1e-9)
    expected = envlib.REWARD_PART_POS[0] * (np.exp(-envlib.REWARD_PART_POS[1] * 0.01) + 1.0)
    assert terms["part_pos"] == pytest.approx(expected)


def test_episode_metrics_average_errors_over_frames(replay_env):
    e = replay_env
    e.reset()
    e._sums[:] = 0
    sums = np.zeros(4)
    for _ in range(5):
        e.step(torch.zeros(e.num_envs, e.num_actions))
        _, _, err = e._reward_and_errors()
        sums += [err["part"][0].mean() * 100, np.rad2deg(err["part_rot"][0]).mean(), err["link"][0].mean() * 100,
                 err["tip"][0].mean() * 100]
    metrics = e._finish(np.array([0]), np.array([False]))
    for k, name in enumerate(("E_t", "E_r", "E_j", "E_ft")):
        assert metrics[name][0] == pytest.approx(sums[k] / 5)


def test_fixed_seed_gives_identical_observations():
    a = envlib.Env(num_envs=3, seed=7)
    b = envlib.Env(num_envs=3, seed=7)
    oa, ob = a.reset(), b.reset()
    assert (a.frame == b.frame).all()
    for _ in range(3):
        act = torch.full((3, a.num_actions), 0.3)
        oa, ra, *_ = a.step(act)
        ob, rb, *_ = b.step(act)
    for k in oa:
        assert torch.equal(oa[k], ob[k])
    assert torch.equal(ra, rb)


def test_bad_actions_raise_and_step_nothing(replay_env):
    e = replay_env
    e.reset()
    qpos, frame = e._qpos.copy(), e.frame.copy()
    with pytest.raises(ValueError, match="shape"):
        e.step(torch.zeros(e.num_envs, e.num_actions + 1))
    bad = torch.zeros(e.num_envs, e.num_actions)
    bad[1, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        e.step(bad)
    bad[1, 3] = float("inf")
    with pytest.raises(ValueError):
        e.step(bad)
    assert np.array_equal(e._qpos, qpos) and np.array_equal(e.frame, frame)


def test_diverging_env_is_reset_and_the_others_carry_on(replay_env):
    e = replay_env
    e.reset()
    for _ in range(3):
        e.step(torch.zeros(e.num_envs, e.num_actions))
    e._qvel[2, :] = 1e9  # blow up env 2
    obs, reward, terminated, truncated, info = e.step(torch.zeros(e.num_envs, e.num_actions))
    assert info["diverged"] == 1
    assert terminated[2] and not terminated[[0, 1, 3]].any()
    assert e.steps[2] == 0 and (e.steps[[0, 1, 3]] == 4).all()
    assert all(torch.isfinite(v.float()).all() for v in obs.values())
    assert torch.isfinite(reward).all()
