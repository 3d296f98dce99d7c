"""Tests of the PhysGraph reference implementation: pytest test_physgraph.py (2 cores, minutes);
pytest test_physgraph.py -m "not slow" is the quick loop, without the tests marked slow (trainings
of more than a few iterations or with their evaluation, the gloo spawn, the report, --help
subprocesses, the users of the tiny_run and report_run fixtures). The fixtures and helpers that
several sections share are in conftest.py.

1. physgraph.py: the graph buffers; each bias term against a hand computation of the paper's
   formula on a small hand-made graph, the terms sum to the bias, the priors shape attention at
   initialisation; the attention paths (SDPA against explicit softmax attention, the fused kernel
   against the plain formula, [POL]'s row alone in the last layer), batch independence, the
   no-bias ablation; gradients of every parameter; bf16; the running normaliser; parameter counts.
2. env.py, tasks/ and hands/: the graph derived from the MJCF, every task's reference against the
   5 mm penetration check and its zero-action replay for a second, the reference cache and the
   demonstration recipe, perturbed starts, task variants (scaled parts, recomputed motion, the task's
   demonstration errors, bad input), contacts against MuJoCo's own contact list and forces
   against mj_contactForce (an articulated tool too), reward, failure causes and metrics on known
   states, determinism, resets, bad actions, divergence, the rotation helpers against MuJoCo, the
   hand generators, Shadow, Allegro and Inspire (graphs, couplings, every task's scene, retargeted
   references), reference files (.npz round trip, resampling, malformed files).
3. ppo.py: the PPO maths on hand-computed examples (log-probability, GAE with a truncated and a
   terminated env, clipped surrogate and value loss, KL estimate and rule, budget, value
   normaliser, the bias parameters' learning rate), the bootstrap of truncated envs, two gloo
   ranks against one process, training runs (CSV and checkpoint, the first ratio of every update
   at 1 for every policy, the token layout, --layers, --prior-scale, --no-contact-bias, run
   folders), checkpoints and resume (every state exactly, the budget over the whole run, Ctrl-C,
   checkpoints of another run refused), every bad flag exits with code 2 in one line, the
   precision flags, the import graph, and half a minute of PhysGraph training that beats its
   untrained control (its initial weights, its trained normaliser) and the noisy replay.
4. The tooling: tools/evaluate.py (the evaluation table, the curve checks, a golden run),
   zero-shot evaluation, the replay tool, SVG and PNG drawing, the bench.py table runner and its
   statistics, the run report, --play, bench.py bias.
"""
import ast
import base64
import contextlib
import csv
import dataclasses
import io
import json
import math
import os
import re
import shutil
import socket
import struct
import subprocess
import sys
import xml.etree.ElementTree as ET
import zlib

import mujoco
import numpy as np
import pytest
import torch

import bench
import env as envlib
import hands
import hands.rotation
from hands import retarget
import physgraph as pg
import ppo
import tasks
from conftest import (A, BONES, CFG, INDEX1, INDEX2, INDEX3, N, OBJECT, PALM, PALM_LINK_TOKEN, STATE_TOKEN, T,
                      THUMB1, THUMB2, THUMB3, TINY, TOKEN_NODE, TOOL, make_obs, randomise_bias, report_of,
                      small_graph, token_of)
from tools import diagnostics, draw, stats
from tools import evaluate as evaltool
from tools import replay as replay_tool
from tools import report as report_tool
from tools import sweep as sweep_tool
from tools import table as table_tool

torch.set_num_threads(2)


# ==============================================================================================
# physgraph.py: the policy, its graph and its bias
# ==============================================================================================

def hop_by_bfs(u, v):
    frontier, seen, d = {u}, {u}, 0
    while frontier:
        if v in frontier:
            return d
        frontier = {b for a in frontier for e in BONES for b in e if a in e and b != a} - seen
        seen |= frontier
        d += 1
    return math.inf


def expected_bias(bias, cfg, contact, pos):
    """The paper's composite bias, one entry at a time."""
    p = {name: t.detach().tolist() for name, t in bias.named_parameters()}
    sigma = math.exp(p['log_sigma'])
    finger, level = small_graph()['node_finger'], small_graph()['node_level']
    bones = {frozenset(e) for e in BONES}
    B, H = contact.shape[0], cfg.n_heads
    out = torch.zeros(B, H, T + 1, T + 1, dtype=torch.float64)
    for b in range(B):
        for h in range(H):
            for i in range(T + 1):
                for j in range(T + 1):
                    if i == 0 or j == 0:
                        out[b, h, i, j] = p['pol_bias'][h]
                        continue
                    u, v = TOKEN_NODE[i - 1], TOKEN_NODE[j - 1]
                    d = hop_by_bfs(u, v)
                    tau = 3 if u == v else 2 if contact[b, u, v] else 1 if frozenset((u, v)) in bones else 0
                    kappa = math.exp(-float(((pos[b, u] - pos[b, v]) ** 2).sum()) / (2 * sigma ** 2))
                    value = (p['lambda_spatial'] * p['spatial_table'][h][min(d, cfg.d_max)]
                             + p['lambda_edge'] * p['edge_table'][h][tau]
                             + p['lambda_geometric'] * (d > cfg.d0) * p['geometric_weight'][h] * kappa)
                    if h < cfg.n_serial_heads:
                        value += p['lambda_anatomical'][h] * p['alpha_serial'] * (d <= 1)
                    elif h < cfg.n_serial_heads + cfg.n_synergy_heads:
                        synergy = u == v or (level[u] == level[v] >= 1 and finger[u] != finger[v])
                        value += p['lambda_anatomical'][h] * p['alpha_synergy'] * synergy
                    out[b, h, i, j] = value
    return out


# ---- graph buffers ----

def test_hop_distance_and_static_masks(policy):
    g = policy.graph
    hop = g.hop_distance
    assert hop[PALM, THUMB3] == 3 and hop[THUMB1, TOOL] == 2 and hop[THUMB2, OBJECT] == 3
    assert hop[TOOL, OBJECT] == 1 and hop[THUMB3, THUMB3] == 0
    assert hop[THUMB3, INDEX3] == CFG.d_max                  # 6 hops, clipped
    for u in range(N):
        for v in range(N):
            assert hop[u, v] == min(hop_by_bfs(u, v), CFG.d_max)
            assert g.geometric_gate[u, v] == (hop_by_bfs(u, v) > CFG.d0)
            assert g.serial_mask[u, v] == (hop_by_bfs(u, v) <= 1)
    assert g.edge_type[TOOL, PALM] == pg.EDGE_BONE and g.edge_type[THUMB3, TOOL] == pg.EDGE_NONE
    assert g.edge_type[INDEX2, INDEX2] == pg.EDGE_SELF
    synergy = {(THUMB1, INDEX1), (THUMB2, INDEX2), (THUMB3, INDEX3)}
    for u in range(N):
        for v in range(N):
            assert g.synergy_mask[u, v] == (u == v or (u, v) in synergy or (v, u) in synergy)


def test_unreachable_nodes_clip_at_d_max():
    graph = small_graph()
    graph['bone_edges'] = np.array(BONES[:6])                # tool and object cut off
    g = pg.PhysicalGraph(graph, d_max=5, d0=2)
    assert g.hop_distance[TOOL, OBJECT] == 5 and g.hop_distance[TOOL, PALM] == 5
    assert g.geometric_gate[TOOL, OBJECT] == 1


def test_synergy_stays_within_one_hand():
    names = ['rh_palm', 'rh_thumb1', 'rh_index1', 'lh_palm', 'lh_thumb1', 'lh_index1', 'tool', 'object']
    graph = dict(node_names=names, bone_edges=[(0, 1), (0, 2), (3, 4), (3, 5), (6, 0), (6, 3), (7, 0), (7, 3), (6, 7)],
                 node_finger=[-1, 0, 1, -1, 0, 1, -1, -1], node_level=[0, 1, 1, 0, 1, 1, -1, -1],
                 node_side=[0, 0, 0, 1, 1, 1, -1, -1], token_type=[0, 0, 0, 1, 1, 1, 2, 3],
                 token_type_names=['rh_link', 'lh_link', 'tool', 'object'], token_node=list(range(8)),
                 token_dim=[3, 3, 2, 2])
    g = pg.PhysicalGraph(graph, d_max=5, d0=2)
    want = torch.eye(8)
    want[1, 2] = want[2, 1] = want[4, 5] = want[5, 4] = 1      # thumb1-index1 within each hand only
    assert torch.equal(g.synergy_mask, want)
    assert g.hop_distance[1, 5] == 4                            # rh_thumb1 - rh_palm - tool - lh_palm - lh_index1


# ---- the bias terms against the paper's formulas ----

def test_composite_bias_equals_formula(policy):
    randomise_bias(policy.bias)
    obs = make_obs(3, contacts=[(0, THUMB3, TOOL), (1, PALM, TOOL), (2, INDEX3, OBJECT), (2, THUMB3, INDEX3)])
    got = policy.bias(obs['contact'], obs['pos'])
    want = expected_bias(policy.bias, CFG, obs['contact'], obs['pos'])
    assert got.shape == (3, CFG.n_heads, T + 1, T + 1)
    torch.testing.assert_close(got.double(), want, atol=1e-5, rtol=1e-5)
    # both palm tokens map to the palm node: identical rows and columns
    torch.testing.assert_close(got[:, :, STATE_TOKEN], got[:, :, PALM_LINK_TOKEN])
    torch.testing.assert_close(got[:, :, :, STATE_TOKEN], got[:, :, :, PALM_LINK_TOKEN])


def test_pol_row_and_column(policy):
    randomise_bias(policy.bias)
    obs = make_obs(2, contacts=[(0, THUMB3, TOOL)])
    bias = policy.bias(obs['contact'], obs['pos'])
    pol = policy.bias.pol_bias.detach()[None, :, None].expand(2, -1, T + 1)
    torch.testing.assert_close(bias[:, :, 0, :], pol)
    torch.testing.assert_close(bias[:, :, :, 0], pol)


def test_contact_edge_appears_and_disappears(policy):
    randomise_bias(policy.bias)
    bias = policy.bias
    obs = make_obs(1, contacts=[(0, THUMB3, TOOL), (0, PALM, OBJECT)])
    with_contact = bias(obs['contact'], obs['pos'])
    without = bias(torch.zeros_like(obs['contact']), obs['pos'])
    b_edge, lam = bias.edge_table.detach(), bias.lambda_edge.detach()
    tok = {node: [i + 1 for i, n in enumerate(TOKEN_NODE) if n == node] for node in range(N)}
    diff = with_contact - without
    expected = torch.zeros_like(diff)
    for u, v, static_tau in [(THUMB3, TOOL, 0), (PALM, OBJECT, 1)]:       # contact overrides the bone
        for i in tok[u]:
            for j in tok[v]:
                expected[0, :, i, j] = expected[0, :, j, i] = lam * (b_edge[:, 2] - b_edge[:, static_tau])
    torch.testing.assert_close(diff, expected)
    # the second call has no contact at all: back to the static edge types
    torch.testing.assert_close(without.double(), expected_bias(bias, CFG, torch.zeros(1, N, N, dtype=torch.bool), obs['pos']),
                               atol=1e-5, rtol=1e-5)


def test_self_contact_is_ignored(policy):
    bias = policy.bias
    obs = make_obs(1)
    diagonal = torch.eye(N, dtype=torch.bool)[None]
    torch.testing.assert_close(bias(diagonal, obs['pos']), bias(obs['contact'], obs['pos']))


def only(bias, keep):
    """Zero every bias parameter except those named in keep (lambdas of kept terms stay 1)."""
    with torch.no_grad():
        for name, p in bias.named_parameters():
            if name not in keep:
                p.zero_()


def test_geometric_term_is_gated(policy):
    bias = policy.bias
    only(bias, {'geometric_weight', 'lambda_geometric', 'log_sigma'})
    with torch.no_grad():
        bias.geometric_weight.copy_(torch.arange(1.0, CFG.n_heads + 1))
    obs = make_obs(2)
    got = bias(obs['contact'], obs['pos'])
    sigma = CFG.sigma_init
    for b in range(2):
        for i in range(1, T + 1):
            for j in range(1, T + 1):
                u, v = TOKEN_NODE[i - 1], TOKEN_NODE[j - 1]
                kappa = math.exp(-float(((obs['pos'][b, u] - obs['pos'][b, v]) ** 2).sum()) / (2 * sigma ** 2))
                want = torch.arange(1.0, CFG.n_heads + 1) * kappa * (hop_by_bfs(u, v) > CFG.d0)
                torch.testing.assert_close(got[b, :, i, j], want, atol=1e-6, rtol=1e-5)
    assert got[:, :, token_of(THUMB3), token_of(INDEX3)].abs().min() > 0     # far on the graph, near in space
    assert (got[:, :, token_of(THUMB1), token_of(TOOL)] == 0).all()          # hop 2 = d0: gated off


def test_anatomical_bonus_only_on_its_heads(policy):
    bias = policy.bias
    only(bias, {'lambda_anatomical', 'alpha_serial', 'alpha_synergy'})
    with torch.no_grad():
        bias.lambda_anatomical.fill_(1.0)
        bias.alpha_serial.fill_(2.0)
        bias.alpha_synergy.fill_(3.0)
    obs = make_obs(1)
    got = bias(obs['contact'], obs['pos'])[0]                    # (H, T', T')
    g = policy.graph
    serial = g.lift(torch.nn.functional.pad(g.serial_mask, (0, 1, 0, 1)))
    synergy = g.lift(torch.nn.functional.pad(g.synergy_mask, (0, 1, 0, 1)))
    n_ser, n_syn = CFG.n_serial_heads, CFG.n_synergy_heads
    for h in range(CFG.n_heads):
        if h < n_ser:
            torch.testing.assert_close(got[h], 2.0 * serial)
        elif h < n_ser + n_syn:
            torch.testing.assert_close(got[h], 3.0 * synergy)
        else:
            assert (got[h] == 0).all(), f'global head {h} got an anatomical bonus'
    assert got[n_ser, token_of(THUMB3), token_of(INDEX3)] == 3.0 and got[0, token_of(THUMB3), token_of(INDEX3)] == 0


def test_contacts_do_not_leak_between_samples(policy):
    randomise_bias(policy.bias)
    bias = policy.bias
    obs = make_obs(3)
    for b in range(3):                                           # contact in sample b only
        contact = torch.zeros(3, N, N, dtype=torch.bool)
        contact[b, THUMB3, TOOL] = contact[b, TOOL, THUMB3] = True
        got = bias(contact, obs['pos'])
        for other in range(3):
            alone = bias(contact[other:other + 1], obs['pos'][other:other + 1])[0]
            torch.testing.assert_close(got[other], alone)
            changed = not torch.equal(got[other], bias(torch.zeros_like(contact), obs['pos'])[other])
            assert changed == (other == b)


def test_bias_terms_sum_to_the_bias(policy):
    randomise_bias(policy.bias)
    obs = make_obs(2, contacts=[(0, THUMB3, TOOL)])
    terms = policy.bias.terms(obs['contact'], obs['pos'])
    assert set(terms) == {'spatial', 'edge', 'geometric', 'anatomical', 'pol'}
    torch.testing.assert_close(sum(terms.values()), policy.bias(obs['contact'], obs['pos']))
    assert (terms['geometric'][:, :, token_of(THUMB1), token_of(THUMB2)] == 0).all()   # hop 1 <= d0: gated
    n_special = CFG.n_serial_heads + CFG.n_synergy_heads
    assert (terms['anatomical'][:, n_special:] == 0).all()                           # global heads
    b, g = policy.bias, policy.graph
    spatial = b.lambda_spatial * b.spatial_table[:, g.hop_distance]                  # (H, N, N)
    torch.testing.assert_close(terms['spatial'][0, :, 1:, 1:], spatial[:, g.token_to_node[1:]][:, :, g.token_to_node[1:]])
    assert (terms['pol'][:, :, 1:, 1:] == 0).all() and (terms['spatial'][:, :, 0] == 0).all()
    contact_pair = terms['edge'][0, :, token_of(THUMB3), token_of(TOOL)] - terms['edge'][1, :, token_of(THUMB3), token_of(TOOL)]
    torch.testing.assert_close(contact_pair, b.lambda_edge * (b.edge_table[:, pg.EDGE_CONTACT] - b.edge_table[:, pg.EDGE_NONE]))


def test_bias_terms_of_positions_without_contacts(policy):
    """terms(None, pos): the edge term by the bones alone (as with no contact), the geometric term of pos."""
    randomise_bias(policy.bias)
    obs = make_obs(2, contacts=[(0, THUMB3, TOOL)])
    terms = policy.bias.terms(None, obs['pos'])
    assert set(terms) == {'spatial', 'edge', 'geometric', 'anatomical', 'pol'}
    assert all(term.shape == (2, CFG.n_heads, T + 1, T + 1) for term in terms.values())
    no_contact = policy.bias.terms(torch.zeros_like(obs['contact']), obs['pos'])
    for name in terms:
        torch.testing.assert_close(terms[name], no_contact[name], msg=name)
    torch.testing.assert_close(sum(terms.values()), policy.bias(torch.zeros_like(obs['contact']), obs['pos']))


def test_priors_shape_attention_from_the_first_forward(policy):
    """At initialisation (Q K^T ~ 0) the serial heads put most of their mass on hop <= 1 pairs,
    the synergy heads on synergy pairs, and a contact draws every head's attention to its pair."""
    obs = make_obs(2, contacts=[(1, THUMB3, TOOL)])
    policy.update_normalizer(obs)
    attention = policy(obs, return_attention=True)[3]['attention'][0]             # (B, H, T', T')
    g = policy.graph
    serial = g.lift(torch.nn.functional.pad(g.serial_mask, (0, 1, 0, 1)))[1:]     # (T, T'), token rows
    synergy = g.lift(torch.nn.functional.pad(g.synergy_mask, (0, 1, 0, 1)))[1:]
    n_ser, n_syn = CFG.n_serial_heads, CFG.n_synergy_heads
    share = lambda heads, mask: (attention[:, heads, 1:] * mask).sum(-1).mean().item()
    uniform = lambda mask: (mask.sum(-1) / (T + 1)).mean().item()
    assert share(slice(0, n_ser), serial) > uniform(serial) + 0.3
    assert share(slice(n_ser, n_ser + n_syn), synergy) > uniform(synergy) + 0.3
    u, v = token_of(THUMB3), token_of(TOOL)
    with_contact, without = attention[1, :, u, v], attention[0, :, u, v]            # (H,) each
    assert (with_contact > 3 * without).all(), 'a contact should draw attention to its pair'
    assert (with_contact[n_ser + n_syn:] > 1 / (T + 1)).all(), 'a global head should attend to a contact above uniform'


# ---- attention paths ----

def test_no_bias_ignores_contact_and_pos():
    torch.manual_seed(0)
    model = pg.PhysGraphPolicy(small_graph(), A, dataclasses.replace(CFG, use_bias=False))
    assert model.bias is None
    obs = make_obs(3, contacts=[(0, THUMB3, TOOL)])
    out = model(obs)
    moved = dict(obs, contact=~obs['contact'], pos=obs['pos'] + 1.0)
    bare = {'tokens': obs['tokens']}
    for other in (model(moved), model(bare)):
        for a, b in zip(out, other):
            assert torch.equal(a, b)
    # ... whereas the full model does use them
    full = pg.PhysGraphPolicy(small_graph(), A, CFG)
    assert not torch.equal(full(obs)[2], full(moved)[2])


def test_outputs_follow_a_batch_permutation(policy):
    randomise_bias(policy.bias)
    obs = make_obs(6, contacts=[(0, THUMB3, TOOL), (3, PALM, OBJECT), (5, INDEX3, TOOL)])
    policy.update_normalizer(obs)
    perm = torch.randperm(6)
    mean, log_std, value = policy(obs)
    p_mean, p_log_std, p_value = policy({k: v[perm] for k, v in obs.items()})
    torch.testing.assert_close(p_mean, mean[perm], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(p_value, value[perm], atol=1e-6, rtol=1e-5)
    assert mean.shape == (6, A) and log_std.shape == (A,) and value.shape == (6,)


@pytest.mark.parametrize('use_bias', [True, False])
def test_sdpa_equals_explicit_attention(use_bias):
    torch.manual_seed(0)
    model = pg.PhysGraphPolicy(small_graph(), A, dataclasses.replace(CFG, use_bias=use_bias))
    if use_bias:
        randomise_bias(model.bias)
    obs = make_obs(4, contacts=[(1, THUMB3, TOOL)])
    model.update_normalizer(obs)
    mean, _, value = model(obs)
    mean2, _, value2, info = model(obs, return_attention=True)
    torch.testing.assert_close(mean2, mean, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(value2, value, atol=1e-5, rtol=1e-5)
    assert len(info['attention']) == CFG.n_layers
    for attention in info['attention']:
        assert attention.shape == (4, CFG.n_heads, T + 1, T + 1)
        torch.testing.assert_close(attention.sum(-1), torch.ones(4, CFG.n_heads, T + 1))
    if use_bias:
        torch.testing.assert_close(info['bias'], model.bias(obs['contact'], obs['pos']))
    else:
        assert info['bias'] is None


def test_the_pol_query_row_of_the_bias_is_one_scalar_per_head():
    """[POL]'s row of the bias is the per-head [POL] scalar for every key, whatever the contacts
    and positions: a constant shift of that row's logits, so in the last layer (which computes
    [POL]'s row alone) the bias cannot change the attention; it shapes the layers before it.
    The fused kernel's parts hold the same bias, and that row in their static part alone."""
    torch.manual_seed(0)
    model = pg.PhysGraphPolicy(small_graph(), A, CFG)
    randomise_bias(model.bias)
    obs = make_obs(3, contacts=[(0, THUMB3, TOOL), (2, PALM, OBJECT)])
    bias = model.bias(obs['contact'], obs['pos'])                          # (B, H, T', T')
    row = bias[:, :, 0]                                                     # (B, H, T')
    torch.testing.assert_close(row, model.bias.pol_bias[None, :, None].expand_as(row).detach())
    parts = pg.BiasParts.of(model.bias, obs['contact'], obs['pos'])
    assert (parts.channels[:, :, 0] == 0).all() and (parts.channels[:, :, :, 0] == 0).all()
    torch.testing.assert_close(parts.static[:, 0], row[0])
    mixed = parts.static + torch.einsum('hc,bcij->bhij', parts.coef, parts.channels)   # what the kernel adds
    torch.testing.assert_close(mixed, bias)


@pytest.mark.parametrize('fused', [True, False])
@pytest.mark.parametrize('bf16', [False, True])
def test_last_layer_of_pol_alone_equals_the_whole_layer(bf16, fused, monkeypatch):
    """The last layer computes only [POL]'s row (Block.pol_query); run whole (Block.forward, with
    the fused or the plain attention), the policy's outputs are the same, in fp32 and under bf16
    autocast (that row is fp32 in both)."""
    torch.manual_seed(0)
    model = pg.PhysGraphPolicy(small_graph(), A, dataclasses.replace(CFG, bf16=bf16, fused_attention=fused))
    randomise_bias(model.bias)
    obs = make_obs(5, contacts=[(1, THUMB3, TOOL), (3, PALM, OBJECT)])
    model.update_normalizer(obs)
    mean, _, value = model(obs)
    bias = (pg.BiasParts.of if fused else pg.CompositeBias.forward)(model.bias, obs['contact'], obs['pos'])
    monkeypatch.setattr(pg.Block, 'pol_query', lambda self, x, pol_row: self(x, bias, fused)[0][:, :1])
    mean_whole, _, value_whole = model(obs)
    torch.testing.assert_close(mean, mean_whole, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(value, value_whole, atol=1e-6, rtol=1e-5)


def test_plain_attention_config_equals_the_fused_kernel():
    torch.manual_seed(0)
    fused = pg.PhysGraphPolicy(small_graph(), A, CFG)
    plain = pg.PhysGraphPolicy(small_graph(), A, dataclasses.replace(CFG, fused_attention=False))
    randomise_bias(fused.bias)
    plain.load_state_dict(fused.state_dict())
    obs = make_obs(4, contacts=[(1, THUMB3, TOOL), (2, PALM, OBJECT)])
    grads = []
    for model in (fused, plain):
        model.update_normalizer(obs)
        mean, log_std, value = model(obs)
        (mean.square().sum() + value.sum()).backward()
        grads.append({n: p.grad for n, p in model.named_parameters() if p.grad is not None})
    torch.testing.assert_close(fused(obs)[0], plain(obs)[0], atol=1e-6, rtol=1e-5)
    assert grads[0].keys() == grads[1].keys()
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], atol=1e-6, rtol=1e-4, msg=name)


# ---- gradients and precision ----

def backward_all(model, obs):
    mean, log_std, value = model(obs)
    weights = torch.randn(mean.shape)
    ((mean * weights).sum() + value.sum() + log_std.sum()).backward()
    return [name for name, p in model.named_parameters() if p.grad is None or p.grad.abs().max() == 0]


def test_every_parameter_gets_a_gradient(policy):
    obs = make_obs(4, contacts=[(0, THUMB3, TOOL), (2, PALM, OBJECT)])
    policy.update_normalizer(obs)
    assert backward_all(policy, obs) == []
    torch.manual_seed(0)
    mlp = pg.MLPPolicy(obs['flat'].shape[1], A)
    mlp.update_normalizer(obs)
    assert backward_all(mlp, obs) == []
    no_bias = pg.PhysGraphPolicy(small_graph(), A, dataclasses.replace(CFG, use_bias=False))
    assert backward_all(no_bias, obs) == []


def test_fused_attention_gradients_equal_the_plain_formula():
    # float64 finite differences through the chunked forward and hand-written backward
    g = torch.Generator().manual_seed(0)
    B, H, Tp, dh = 3, 2, 5, 2
    q, k, v = (torch.randn(B, H, Tp, dh, generator=g, dtype=torch.float64, requires_grad=True) for _ in range(3))
    static = torch.randn(H, Tp, Tp, generator=g, dtype=torch.float64, requires_grad=True)
    coef = torch.randn(H, 3, generator=g, dtype=torch.float64, requires_grad=True)
    channels = torch.randn(B, 3, Tp, Tp, generator=g, dtype=torch.float64, requires_grad=True)
    chunk, pg.ATTENTION_CHUNK = pg.ATTENTION_CHUNK, 2 * H * Tp * Tp      # chunks of 2 samples, a ragged last one
    try:
        assert torch.autograd.gradcheck(pg.BiasedAttention.apply, (q, k, v, static, coef, channels), fast_mode=True)
        assert torch.autograd.gradcheck(pg.BiasedAttention.apply, (q, k, v, None, None, None), fast_mode=True)
    finally:
        pg.ATTENTION_CHUNK = chunk
    # the whole policy: fused path and plain formula give the same parameter gradients
    torch.manual_seed(0)
    model = pg.PhysGraphPolicy(small_graph(), A, CFG)
    randomise_bias(model.bias)
    obs = make_obs(4, contacts=[(1, THUMB3, TOOL), (2, PALM, OBJECT)])
    model.update_normalizer(obs)
    grads = []
    for explicit in (False, True):
        model.zero_grad()
        mean, log_std, value = model(obs, return_attention=explicit)[:3]
        (mean.square().sum() + value.sum()).backward()
        grads.append({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys()
    for name in grads[0]:
        torch.testing.assert_close(grads[0][name], grads[1][name], atol=1e-6, rtol=1e-4, msg=name)


def test_bf16_stays_close_and_trains_every_parameter():
    torch.manual_seed(0)
    model = pg.PhysGraphPolicy(small_graph(), A, CFG)
    fast = pg.PhysGraphPolicy(small_graph(), A, dataclasses.replace(CFG, bf16=True))
    fast.load_state_dict(model.state_dict())
    obs = make_obs(4, contacts=[(0, THUMB3, TOOL), (2, PALM, OBJECT)])
    for m in (model, fast):
        m.update_normalizer(obs)
    mean, _, value = model(obs)
    mean16, log_std16, value16 = fast(obs)
    assert mean16.dtype == value16.dtype == torch.float32
    torch.testing.assert_close(mean16, mean, atol=2e-2, rtol=0)
    torch.testing.assert_close(value16, value, atol=2e-2, rtol=0)
    assert backward_all(fast, obs) == []


# ---- the normaliser and the parameter count ----

def test_running_norm_matches_numpy():
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, size=(n, 4, 3)) for n in (5, 17, 1, 40)]
    norm = pg.RunningNorm((4, 3))
    for x in batches:
        norm.update(torch.as_tensor(x, dtype=torch.float32))
    data = np.concatenate(batches).astype(np.float32).astype(np.float64)
    np.testing.assert_allclose(norm.mean.numpy(), data.mean(0), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(norm.var.numpy(), data.var(0), rtol=1e-10, atol=1e-10)
    assert norm.count.item() == len(data)
    x = torch.as_tensor(batches[0], dtype=torch.float32) * 10
    want = np.clip((x.numpy() - data.mean(0)) / np.sqrt(data.var(0) + pg.NORM_EPS), -pg.NORM_CLIP, pg.NORM_CLIP)
    np.testing.assert_allclose(norm(x).numpy(), want, rtol=1e-5, atol=1e-5)
    assert norm(x).dtype == torch.float32


def test_normaliser_is_in_the_checkpoint(policy):
    obs = make_obs(8)
    policy.update_normalizer(obs)
    state = policy.state_dict()
    assert 'token_norm.mean' in state and 'token_norm.count' in state
    assert not any(k.startswith('graph.') for k in state)       # graph buffers follow from the graph
    fresh = pg.PhysGraphPolicy(small_graph(), A, CFG)
    fresh.load_state_dict(state)
    for a, b in zip(policy(obs), fresh(obs)):
        assert torch.equal(a, b)


def test_parameter_count_and_presets():
    for name, cfg in pg.PRESETS.items():
        model = pg.PhysGraphPolicy(small_graph(), A, cfg)
        assert pg.count_parameters(model) > 0
        assert cfg.n_serial_heads + cfg.n_synergy_heads <= cfg.n_heads


# ==============================================================================================
# env.py, tasks/, hands/: the batched MuJoCo environment, its tasks and hands
# ==============================================================================================

# ---- the graph from the MJCF, every task's scene and replay ----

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


@pytest.mark.parametrize("name", tasks.names())
def test_every_task_builds_and_no_hand_link_is_5mm_inside_tool_or_object(name):
    """The reference's own check raises past 5 mm; this re-checks from scratch on every 5th frame,
    and checks that the grasps and the tool-object contact are real."""
    task = tasks.get(name)
    assert 4.0 <= task.duration <= 8.0
    ref = tasks.load_reference(task, "artimano", "clean")
    model = tasks.scene_spec(task, "artimano").compile()
    data = mujoco.MjData(model)
    hjs = [hands.hand_joints(model, s) for s in hands.SIDES]
    hand_bodies = {model.body(n).id for n in hands.hand_link_names(model)}
    tool, obj = hands.subtree_bodies(model, task.tool_name), hands.subtree_bodies(model, task.object_name)
    deepest = 0.0
    for frame in range(0, len(ref["ctrl"]), 5):
        data.qpos[:] = tasks.scene_qpos(model, hjs, task, ref, frame)
        mujoco.mj_forward(model, data)
        deepest = max(deepest, tasks.deepest_penetration(model, data, hand_bodies, tool | obj))
    assert deepest <= tasks.MAX_PENETRATION
    # At frame 0 the right hand touches the tool and the left hand the object.
    data.qpos[:] = tasks.scene_qpos(model, hjs, task, ref, 0)
    mujoco.mj_forward(model, data)
    pairs = [{int(model.geom_bodyid[g]) for g in c.geom} for c in data.contact[: data.ncon]]
    side_bodies = [{model.body(n).id for n in hands.hand_link_names(model) if n.startswith(s)} for s in hands.SIDES]
    assert any(p & side_bodies[0] and p & tool for p in pairs)
    assert any(p & side_bodies[1] and p & obj for p in pairs)
    assert ref["part_dist"].min() <= 0.0  # the reference brings tool and object into contact


@pytest.mark.parametrize("name", tasks.names())
def test_zero_action_replay_holds_the_tool_and_touches_the_object_within_a_second(name):
    """Every task's clean reference replayed with zero actions for a second: nothing ends or
    diverges, tool and object stay within 1 cm of the reference and the hand links within 5 mm on
    average, the tool makes the task's contact with the object, and both hands still hold their parts."""
    e = envlib.Env(name, "artimano", num_envs=2, random_start=False, reference="clean")
    e.reset()
    touched, part_err, link_err = False, [], []
    for _ in range(60):
        obs, _, terminated, truncated, info = e.step(torch.zeros(e.num_envs, e.num_actions))
        assert info["diverged"] == 0 and not terminated.any() and not truncated.any()
        touched |= bool(obs["contact"][:, e.num_links, e.num_links + 1].any())
        err = e.tracking_errors()
        assert err["part"].max() < envlib.FAIL_PART_POS  # tool and object stay with the reference
        part_err.append(err["part"].max())
        link_err.append(err["link"].mean())
    assert max(part_err) < 0.01  # tool and object within 1 cm of the reference
    assert np.mean(link_err) < 0.005  # hand links within 5 mm on average
    assert touched  # the tool made the task's contact with the object (knife on bread, ...)
    assert (e._force @ e.own_part_sensor.T > 0).all()  # both hands still hold their parts


# ---- references: the cache, the demonstration recipe, perturbed starts ----

def test_the_reference_cache_holds_what_the_recipe_makes():
    """A cached reference equals a fresh synthesis, array for array; a retargeted reference is
    made from the source reference it is given."""
    task = tasks.get("spread_bread")
    cached, fresh = tasks.load_reference(task, "artimano", "clean"), tasks.synthesise_reference(task)
    retargeted = tasks.retarget_reference(task, "inspire", cached)
    cached_inspire = tasks.load_reference(task, "inspire", "clean")
    for a, b in ((cached, fresh), (cached_inspire, retargeted)):
        assert set(a) == set(b)
        for key in b:
            assert np.array_equal(np.asarray(a[key]), np.asarray(b[key])), key


def test_demonstration_recipe_is_deterministic_and_keeps_the_task_motion():
    """The demonstration is the same from the cache and from scratch, depends on the task's name,
    keeps the clean reference's tool and object motion exactly and carries no pre-load."""
    task = tasks.get("cut_bread")
    clean = tasks.load_reference(task, "artimano", "clean")
    cached, fresh = tasks.load_reference(task, "artimano"), tasks.demonstration_reference(task, "artimano", clean)
    assert set(cached) == set(fresh)
    for key in fresh:
        assert np.array_equal(np.asarray(cached[key]), np.asarray(fresh[key])), key
    for key in ("tool_pose", "object_pose", "tool_joint"):
        assert np.array_equal(fresh[key], clean[key]), key
    assert (fresh["preload"] == 0).all() and not np.allclose(fresh["ctrl"], clean["ctrl"])
    model = tasks.scene_spec(task, "artimano").compile()
    ours, other = (tasks.demonstration_errors(model, tasks.get(n), "artimano", 100)["rh"][0]
                   for n in ("cut_bread", "cut_apple"))
    assert not np.allclose(ours, other)  # seeded by the task's name


def test_a_hands_preload_share_moves_the_true_grasp_that_far_towards_the_clean_grip():
    """hand_preload_share: without errors, the demonstration's finger targets sit that share of the way
    from the grasp at contact to the pre-loaded grip (wrists as clean), for that hand only; other hands
    keep the grasp at contact."""
    task = dataclasses.replace(tasks.get("cut_bread"), hand_preload_share={"artimano": 0.5, "shadow": 1.0})
    clean = tasks.load_reference(task, "artimano", "clean")
    model = tasks.scene_spec(task, "artimano").compile()
    no_errors = tasks.DEMONSTRATION_ERRORS.scaled(0.0)
    half = tasks._demonstration.demonstration_targets(model, task, "artimano", clean, no_errors)
    none = tasks._demonstration.demonstration_targets(model, tasks.get("cut_bread"), "artimano", clean, no_errors)
    for hj in (hands.hand_joints(model, side) for side in hands.SIDES):
        fingers = hj.ctrl[hj.finger]
        grip, contact = clean["ctrl"][:, fingers], clean["contact_ctrl"][:, fingers]
        np.testing.assert_allclose(half["ctrl"][:, fingers], contact + 0.5 * (grip - contact), atol=1e-12)
        np.testing.assert_array_equal(none["ctrl"][:, fingers], contact)
        np.testing.assert_allclose(half["ctrl"][:, hj.ctrl[hj.wrist]], clean["ctrl"][:, hj.ctrl[hj.wrist]], atol=1e-9)
    assert (none["preload"] == 0).all() and np.allclose(half["preload"], 0.5 * clean["preload"])


def test_demonstration_errors_have_the_documented_magnitudes():
    """Wrist noise of exactly the documented std per axis (position, rotation vector), smooth
    (frame-to-frame steps a small part of it), finger targets off the true grasp by noise and
    offsets of the documented stds, and a grasp with some fingertips inside the part and some off
    its surface. All measured on the references themselves (palm poses, PD targets)."""
    task, errors = tasks.get("cut_bread"), tasks.DEMONSTRATION_ERRORS   # a task at capture_error_scale 1
    assert task.capture_error_scale == 1.0
    clean, demo = tasks.load_reference(task, "artimano", "clean"), tasks.load_reference(task, "artimano")
    model = tasks.scene_spec(task, "artimano").compile()
    palm = hands.hand_link_names(model).index("rh_palm")
    d_pos = demo["link_pos"][:, palm] - clean["link_pos"][:, palm]  # (K, 3)
    np.testing.assert_allclose(d_pos.std(0), errors.wrist_pos, rtol=1e-6)
    half = tasks.get("spread_bread")                                   # a task's own scale applies
    assert half.capture_error_scale == 0.5
    d_half = (tasks.load_reference(half, "artimano")["link_pos"][:, palm]
              - tasks.load_reference(half, "artimano", "clean")["link_pos"][:, palm])
    np.testing.assert_allclose(d_half.std(0), 0.5 * errors.wrist_pos, rtol=1e-6)
    turn = tasks.rot_angle(demo["link_mat"][:, palm], clean["link_mat"][:, palm])  # (K,) |rotation vector|
    assert np.sqrt((turn ** 2).mean()) == pytest.approx(errors.wrist_rot * np.sqrt(3), rel=1e-4)
    assert np.diff(d_pos, axis=0).std() < 0.1 * errors.wrist_pos  # low-pass: no frame-to-frame jitter
    # Finger targets against the true grasp, both hands. The targets are clipped to the joint ranges
    # (here on 10-20 % of the entries), so: an entry strictly inside its range is off by the error
    # itself, an entry at a limit (within 1e-12 rad) by less, towards that limit; a joint never
    # clipped has exactly the documented noise std (rtol 1e-6: float rounding only, the noise is
    # scaled to its std); the offsets, read as each joint's median error (unmoved by clipping on
    # fewer than half its frames), have an RMS within 50 % of their std (about 40 joints drawn).
    offsets = []
    for side in hands.SIDES:
        hj = hands.hand_joints(model, side)
        target, grasp = demo["ctrl"][:, hj.ctrl[hj.finger]], clean["contact_ctrl"][:, hj.ctrl[hj.finger]]
        d = target - grasp  # (K, G)
        at_upper, at_lower = np.abs(target - hj.upper[hj.finger]) < 1e-12, np.abs(target - hj.lower[hj.finger]) < 1e-12
        assert (target <= hj.upper[hj.finger] + 1e-12).all() and (target >= hj.lower[hj.finger] - 1e-12).all()
        assert (d[at_upper] >= -1e-12).all() and (d[at_lower] <= 1e-12).all()
        clipped = at_upper | at_lower
        never = ~clipped.any(0)
        assert never.sum() >= 5
        np.testing.assert_allclose(d[:, never].std(0), errors.finger, rtol=1e-6)
        offsets.append(np.median(d[:, clipped.mean(0) < 0.5], 0))
    offsets = np.concatenate(offsets)
    assert len(offsets) >= 30 and 0.5 * errors.finger_offset < np.sqrt((offsets ** 2).mean()) < 1.5 * errors.finger_offset
    touching = clean["tip_dist"] <= 0.0  # fingertips on the part in the true grasp
    assert (demo["tip_dist"][touching] < -0.001).mean() > 0.1 and (demo["tip_dist"][touching] > 0.002).mean() > 0.1
    report = tasks.penetration_report(demo)
    assert report["max_penetration_mm"] > 1000 * tasks.MAX_PENETRATION and report["contact_gap_share"] > 0.1


def test_clean_check_refuses_the_demonstration_and_a_demonstration_file_loads(tmp_path):
    """The 5 mm check is real: run on the demonstration's targets it fails; a demonstration saved
    to a file loads as it is, its penetration measured."""
    task = tasks.get("cut_bread")
    model = tasks.scene_spec(task, "artimano").compile()
    targets = tasks._demonstration.demonstration_targets(model, task, "artimano",
                                                         tasks.load_reference(task, "artimano", "clean"))
    with pytest.raises(tasks.ReferenceBuildError, match="limit 5 mm"):
        tasks._reference.reference_kinematics(model, task, targets, "cut_bread/artimano")
    path = str(tmp_path / "demo.npz")
    tasks.save_reference_file(path, task, "artimano", tasks.load_reference(task, "artimano"))
    _, loaded = tasks.reference_from_file(path, "artimano")
    assert loaded["max_penetration"] > tasks.MAX_PENETRATION


def test_demonstration_replay_fails_early_from_perturbed_starts():
    """The zero-action replay of a demonstration (cut_bread, 5 s) turns or loses its tool within
    2 s from most perturbed frame-0 starts (`python -m tools.replay cut_bread`: all 32, after 0.5 s on
    average); perturbed starts differ, are repeatable from the seed, and are off by default."""
    def starts(**kwargs):
        e = envlib.Env("cut_bread", "artimano", num_envs=8, seed=3, random_start=False, nthread=1, **kwargs)
        return e, e.reset()["pos"].numpy()
    e, pos = starts(start_perturbation=True)
    assert np.array_equal(pos, starts(start_perturbation=True)[1])
    assert np.abs(pos[0] - pos[1]).max() > 1e-4
    unperturbed = starts()[1]
    np.testing.assert_allclose(unperturbed[0], unperturbed[1])
    assert np.abs(pos - unperturbed).max() < 0.03  # small: millimetres and hundredths of a radian
    failed = np.zeros(8, bool)
    for _ in range(int(2 * tasks.FPS)):
        _, _, terminated, truncated, _ = e.step(np.zeros((8, e.num_actions)))
        failed |= terminated.numpy()
    assert failed.sum() >= 6
    with pytest.raises(ValueError, match="valid references: demonstration, clean"):
        envlib.Env("cut_bread", reference="noisy")


def test_frame0_share_starts_that_share_of_training_episodes_at_perturbed_frame0():
    """With random starts, frame0_share of the resets start at frame 0 (perturbed, as the evaluation's
    headline start), the rest at random frames; 0 keeps the random starts as they were."""
    def reset(**kwargs):
        e = envlib.Env("cut_bread", "artimano", num_envs=64, seed=2, nthread=1, **kwargs)
        return e, e.reset()
    plain, _ = reset()
    same, _ = reset(start_perturbation=True)                              # share 0: the same random frames
    assert np.array_equal(plain.frame, same.frame) and (plain.frame > 0).mean() > 0.95
    e, obs = reset(start_perturbation=True, frame0_share=0.5)
    at0 = e.frame == 0
    assert 20 <= at0.sum() <= 44 and np.array_equal(e.frame[~at0], plain.frame[~at0])
    pos = obs["pos"].numpy()[at0]
    assert np.abs(pos[0] - pos[1]).max() > 1e-4                          # perturbed: no two starts alike
    all0, _ = reset(frame0_share=1.0)
    assert (all0.frame == 0).all()
    with pytest.raises(ValueError, match="frame0_share must be from 0 to 1"):
        envlib.Env("cut_bread", "artimano", num_envs=1, frame0_share=1.5)
    ppo_args, _ = ppo.parse_args(["--frame0-share", "0.25"])
    assert ppo_args.frame0_share == 0.25


def test_perturbed_starts_move_each_part_with_its_palm():
    """Frame-0 start perturbations (clean cut_bread, 16 envs) move each palm by millimetres and its
    held part with it: the part's pose in the palm changes only by the small START_PART_* offsets,
    the bread on the table stays on it (height and uprightness), and no hand link starts more than
    the clean reference's 5 mm inside a part."""
    e = envlib.Env("cut_bread", "artimano", num_envs=16, seed=5, random_start=False, nthread=1, reference="clean",
                   start_perturbation=True)
    e.reset()
    m, task = e.model, e.task
    assert list(tasks.parts_near_table(m, task, e._qpos[0])) == [False, True]  # the knife in the air, the bread down
    ref_qpos = tasks.scene_qpos(m, e.hjs, task, e.ref, 0)
    data = mujoco.MjData(m)
    data.qpos[:] = ref_qpos
    mujoco.mj_kinematics(m, data)
    ref_xpos, ref_xmat = data.xpos.copy(), data.xmat.reshape(-1, 3, 3).copy()
    xpos, xmat = e._xpos, e._xmat.reshape(16, -1, 3, 3)
    shift_bound = 2 * np.sqrt(3) * tasks._scene.START_PART_SHIFT + 1e-9  # each axis clipped at 2 std
    for side, part in zip(hands.SIDES, (task.tool_name, task.object_name)):
        palm, body = m.body(f"{side}_palm").id, m.body(part).id
        moved = np.linalg.norm(xpos[:, palm] - ref_xpos[palm], axis=-1)
        assert 1e-4 < moved.max() < 2 * np.sqrt(3) * tasks._scene.START_WRIST_POS + 1e-9
        in_palm = np.einsum("bji,bj->bi", xmat[:, palm], xpos[:, body] - xpos[:, palm])
        ref_in_palm = ref_xmat[palm].T @ (ref_xpos[body] - ref_xpos[palm])
        assert np.linalg.norm(in_palm - ref_in_palm, axis=-1).max() <= shift_bound
        turn = tasks.rot_angle(np.einsum("bji,bjk->bik", xmat[:, palm], xmat[:, body]),
                                np.broadcast_to(ref_xmat[palm].T @ ref_xmat[body], (16, 3, 3)))
        assert turn.max() <= 2 * np.sqrt(3) * tasks._scene.START_PART_TURN + 1e-9
    bread = m.body(task.object_name).id
    np.testing.assert_allclose(xpos[:, bread, 2], ref_xpos[bread, 2], atol=1e-12)
    np.testing.assert_allclose(xmat[:, bread, 2], np.broadcast_to(ref_xmat[bread][2], (16, 3)), atol=1e-9)  # tilt
    hand_bodies = {m.body(n).id for n in hands.hand_link_names(m)}
    parts = hands.subtree_bodies(m, task.tool_name) | hands.subtree_bodies(m, task.object_name)
    for i in range(16):
        data.qpos[:] = e._qpos[i]
        tasks._scene.kinematics_and_contacts(m, data)
        assert tasks.deepest_penetration(m, data, hand_bodies, parts) <= tasks.MAX_PENETRATION


# ---- task variants: other geometry, the same demonstration errors (tasks/_task.py) ----

def test_the_default_variant_is_the_task_itself():
    """With every parameter at its default (given or not), a variant is the task's own Task, so its
    references are the task's; a task file's variant() at its defaults makes the same scene and motion."""
    for name in ("cut_bread", "scoop_bowl"):
        task = tasks.get(name)
        for default in ("", "tool_scale=1,object_scale=1.0,error_seed=0", {"tool_scale": 1.0}, None):
            assert tasks.get(name, default) is task
        assert tasks.get(f"{name}@tool_scale=1") is task
        made = sys.modules[f"tasks.{name}"].variant()
        times = np.arange(int(round(task.duration * tasks.FPS)) + 1) / tasks.FPS
        assert (made.tool_xml, made.object_xml, made.tool_in_palm, made.object_in_palm) == \
            (task.tool_xml, task.object_xml, task.tool_in_palm, task.object_in_palm)
        for key, value in task.motion(times).items():
            assert np.array_equal(made.motion(times)[key], value), key
    task = tasks.get("cut_bread")
    for recipe in tasks.RECIPES:
        ours, default = tasks.load_reference(task, "artimano", recipe), tasks.load_reference(tasks.get("cut_bread", ""),
                                                                                            "artimano", recipe)
        assert all(np.array_equal(np.asarray(ours[k]), np.asarray(default[k])) for k in ours)


def _geoms(model, body):
    """{geom name: (size (3,), mass of its body)} of a body's geoms in a compiled model."""
    ids = [g for g in range(model.ngeom) if model.geom_bodyid[g] == model.body(body).id]
    return {model.geom(g).name: model.geom_size[g].copy() for g in ids}, float(model.body_mass[model.body(body).id])


def test_a_scaled_cut_bread_has_scaled_parts_and_its_edge_meets_the_new_crust():
    """cut_bread@tool_scale=0.8,object_scale=1.25, read from the compiled scene: every knife and loaf geom
    scaled by its factor, masses by its cube; during the strokes the knife origin sits at the new loaf
    top - press depth + the new edge depth, above the new cut, and the left hand keeps its reach."""
    from tasks import cut_bread
    base, variant = tasks.get("cut_bread"), tasks.get("cut_bread", "object_scale=1.25,tool_scale=0.8")
    assert variant.name == "cut_bread@tool_scale=0.8,object_scale=1.25" and tasks.get(variant.name).name == variant.name
    models = [tasks.scene_spec(t, "artimano").compile() for t in (base, variant)]
    for body, scale in (("knife", 0.8), ("bread", 1.25)):
        (sizes, mass), (scaled, scaled_mass) = (_geoms(m, body) for m in models)
        for geom, size in sizes.items():
            np.testing.assert_allclose(scaled[geom], scale * size, rtol=1e-12)
        assert scaled_mass == pytest.approx(scale ** 3 * mass, rel=1e-12)
    m = models[1]
    loaf_top = 2 * m.geom_size[m.geom("bread_loaf").id][2]
    blade = m.geom("knife_blade").id
    edge_depth = m.geom_size[blade][2] - m.geom_pos[blade][2]  # the blade's lowest face below the knife origin
    stroke = np.arange(int(cut_bread.STROKE_START * tasks.FPS), int(cut_bread.LIFT_START * tasks.FPS)) / tasks.FPS
    tool = variant.motion(stroke)["tool_pose"]
    np.testing.assert_allclose(tool[:, 2], loaf_top - cut_bread.PRESS_DEPTH + edge_depth, atol=1e-12)
    loaf_half_x = m.geom_size[m.geom("bread_loaf").id][0]
    np.testing.assert_allclose(tool[:, 0], cut_bread.LOAF_XY[0] + loaf_half_x - 1.25 * cut_bread.SLICE, atol=1e-12)
    np.testing.assert_allclose(variant.tool_in_palm[2], -(0.012 + 0.8 * cut_bread.KNIFE_HANDLE_HALF[2]) - 0.0002)
    reach = [t.object_in_palm[0] + t.motion(stroke[:1])["tool_pose"][0, 0] for t in (base, variant)]  # wrist to blade
    assert reach[0] == pytest.approx(reach[1], abs=1e-12)
    assert variant.object_in_palm[2] == pytest.approx(-(0.012 - 0.0005) - loaf_top / 2, abs=1e-12)


def _spoon_clearances(task):
    """Per reference frame: the spoon bowl's distance to the nearest bowl wall and to the floor (m)."""
    m = tasks.scene_spec(task, "artimano").compile()
    data = mujoco.MjData(m)
    times = np.arange(int(round(task.duration * tasks.FPS)) + 1) / tasks.FPS
    motion = task.motion(times)
    spoon, floor = m.geom("spoon_bowl").id, m.geom("bowl_floor").id
    walls = [g for g in range(m.ngeom) if m.geom(g).name.startswith("bowl_wall")]
    out = []
    for pose, bowl in zip(motion["tool_pose"], motion["object_pose"]):
        data.qpos[tasks.part_qpos_adr(m, "spoon"):][:7], data.qpos[tasks.part_qpos_adr(m, "bowl"):][:7] = pose, bowl
        mujoco.mj_kinematics(m, data)
        out.append((min(mujoco.mj_geomDistance(m, data, spoon, w, 0.1, None) for w in walls),
                    mujoco.mj_geomDistance(m, data, spoon, floor, 0.1, None)))
    return np.array(out).T


@pytest.mark.parametrize("variant", ["tool_scale=1.25", "object_scale=0.8"])
def test_a_scaled_scoop_bowl_keeps_its_press_depth_and_wall_clearance(variant):
    """scoop_bowl with a larger spoon or a smaller bowl: the spoon and bowl geoms scaled and their masses by
    the cube; the spoon's bowl still presses PRESS_DEPTH into the (moved) floor and keeps about the default's
    clearance to the walls (MuJoCo's distances); the sweeps are shorter, there being less room."""
    from tasks import scoop_bowl
    base, task = tasks.get("scoop_bowl"), tasks.get("scoop_bowl", variant)
    scale = float(variant.split("=")[1])
    body = "spoon" if variant.startswith("tool") else "bowl"
    models = [tasks.scene_spec(t, "artimano").compile() for t in (base, task)]
    (sizes, mass), (scaled, scaled_mass) = (_geoms(m, body) for m in models)
    for geom, size in sizes.items():
        np.testing.assert_allclose(scaled[geom], scale * size, rtol=1e-5)  # the MJCF's 6 significant digits
    assert scaled_mass == pytest.approx(scale ** 3 * mass, rel=1e-12)
    (wall, floor), (base_wall, base_floor) = _spoon_clearances(task), _spoon_clearances(base)
    assert floor.min() == pytest.approx(-scoop_bowl.PRESS_DEPTH, abs=1e-5) == base_floor.min()
    assert abs(wall.min() - base_wall.min()) < 0.0005 and wall.min() > 0.003
    sweeps = [scoop_bowl.sweep_ends(scoop_bowl.make_spoon(s), scoop_bowl.make_bowl(o)) for s, o in
              ((1.0, 1.0), (scale, 1.0) if body == "spoon" else (1.0, scale))]
    assert sweeps[0] == (scoop_bowl.SWEEP_START, scoop_bowl.SWEEP_END) and 0 < np.diff(sweeps[1]) < np.diff(sweeps[0])


def test_a_variant_keeps_its_tasks_demonstration_errors_and_error_seed_changes_them():
    """A geometry variant's demonstration errors are its task's, array for array (seeded by the task's
    name); error_seed gives another capture's errors at the same geometry; every variant has its own
    name and a file-safe cache file, and an error_seed variant shares its geometry's clean reference."""
    base = tasks.get("cut_bread")
    scaled, seeded = tasks.get("cut_bread", "tool_scale=0.8"), tasks.get("cut_bread", "tool_scale=0.8,error_seed=2")
    model = tasks.scene_spec(base, "artimano").compile()
    errors = [tasks.demonstration_errors(model, t, "artimano", 120) for t in (base, scaled, seeded)]
    for side in hands.SIDES:
        for ours, theirs, other in zip(*(e[side] for e in errors)):
            assert np.array_equal(ours, theirs) and not np.allclose(ours, other)
    assert (scaled.capture, seeded.capture) == ("cut_bread", "cut_bread/error_seed=2")
    paths = {t.name: [os.path.basename(tasks._reference._cache_path(t, "artimano", r)) for r in tasks.RECIPES]
             for t in (base, scaled, seeded, tasks.get("cut_bread", "error_seed=1"))}
    assert len({p[0] for p in paths.values()}) == 4 and len({p[1] for p in paths.values()}) == 2  # clean: 2 geometries
    assert paths["cut_bread@tool_scale=0.8,error_seed=2"][1] == paths["cut_bread@tool_scale=0.8"][1]
    assert paths["cut_bread@tool_scale=0.8"][0].startswith("cut_bread@tool_scale=0.8_artimano_demonstration_")
    assert all(re.fullmatch(r"[\w.,=@+-]+\.npz", p) for names in paths.values() for p in names)


def test_the_sweep_grades_each_scale_alone_and_together_then_other_captures():
    """tasks.sweep: the issue's grid, each variant a valid one of its task and none the task itself."""
    grid = [f"{s:g}" for s in (0.7, 0.8, 0.9, 1.1, 1.25, 1.4)]
    assert tasks.sweep("cut_bread") == ([f"tool_scale={s}" for s in grid] + [f"object_scale={s}" for s in grid]
                                        + [f"tool_scale={s},object_scale={s}" for s in grid]
                                        + ["error_seed=1", "error_seed=2", "error_seed=3"])
    assert tasks.sweep("spread_bread") == ["error_seed=1", "error_seed=2", "error_seed=3"]   # no geometry variants
    for variant in tasks.sweep("scoop_bowl")[:-3]:
        if variant in ("tool_scale=1.4", "object_scale=0.7"):   # made, but no room to sweep in the bowl
            with pytest.raises(ValueError, match="leaves no room to sweep"):
                tasks.get("scoop_bowl", variant)
        else:
            assert tasks.get("scoop_bowl", variant).name == f"scoop_bowl@{variant}"


@pytest.mark.parametrize("name, variant, message", [
    ("cut_bread", "blade_scale=2", "unknown variant parameter 'blade_scale' of cut_bread; valid parameters: "
                                   "tool_scale, object_scale, error_seed"),
    ("cut_bread", "tool_scale=big", "cut_bread variant: tool_scale must be a positive number (a scale); got 'big'"),
    ("cut_bread", "object_scale=0", "object_scale must be a positive number (a scale); got '0'"),
    ("cut_bread", "tool_scale=-1", "tool_scale must be a positive number"),
    ("cut_bread", "tool_scale=inf", "tool_scale must be a positive number"),
    ("cut_bread", "error_seed=1.5", "cut_bread variant: error_seed must be a whole number >= 0; got '1.5'"),
    ("cut_bread", "tool_scale", "cut_bread variant: 'tool_scale' is not parameter=value"),
    ("cut_bread", "tool_scale=1,tool_scale=2", "cut_bread variant: tool_scale is given twice"),
    ("cut_apple", "tool_scale=0.8", "unknown variant parameter 'tool_scale' of cut_apple (cut_apple has no geometry "
                                    "variants); valid parameters: error_seed"),
    ("scoop_bowl", "tool_scale=1.5", "scoop_bowl@tool_scale=1.5: the spoon's bowl (9.0 cm long) leaves no room"),
])
def test_bad_variants_are_one_line_errors_naming_them(name, variant, message):
    with pytest.raises(ValueError) as error:
        tasks.get(name, variant)
    assert message in str(error.value) and "\n" not in str(error.value)


def test_variant_flags_exit_2_with_one_line(capfd, monkeypatch, tmp_path):
    """ppo.py --eval, tools.replay and bench.py table --zero-shot: a bad variant (or --variant without
    evaluation) is one line and exit code 2, as is a variant whose reference fails its penetration check."""
    (tmp_path / "ref.npz").write_bytes(b"")
    for main, argv, message in (   # ppo.py --eval runs tools.evaluate with its flags
            (evaltool.main, ["--eval", "x.pt", "--task", "cut_bread", "--variant", "handle=2"],
             "unknown variant parameter 'handle'"),
            (ppo.main, ["--task", "cut_bread", "--variant", "tool_scale=0.8"], "--variant is for evaluation (--eval or --play)"),
            (evaltool.main, ["--eval", "x.pt", "--task", str(tmp_path / "ref.npz"), "--variant", "tool_scale=0.8"],
             "--variant needs a task name, not a reference file")):
        assert main(argv) == 2
        err = capfd.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1
    args, explicit = ppo.parse_args(["--eval", "x.pt", "--variant", "tool_scale=0.8"])   # the checkpoint's task decides
    evaltool.check_variant(args, task_known="task" in explicit)
    with pytest.raises(ppo.UsageError, match="unknown variant parameter 'tool_scale' of spread_bread"):
        evaltool.check_variant(args)                                                 # ... as when it is loaded
    for argv, message in ((["scoop_bowl", "--variant", "object_scale=-2"], "object_scale must be a positive number"),
                          (["cut_bread", "--variant", "tool_scale=0.8", "--variant", "tool_scale=0.9"],
                           "one --variant per report (repeat it only with --floors)"),
                          (["cut_bread", "--sweep"], "--sweep is a --floors option"),   # checked before any row:
                          (["--floors", "--tasks", "cut_bread,scoop_bowl", "--variant", "error_seed=1", "--variant",
                            "knife=2"], "unknown variant parameter 'knife' of cut_bread")):
        with pytest.raises(SystemExit) as exit_:
            replay_tool.main(argv)
        err = capfd.readouterr()
        assert exit_.value.code == 2 and message in err.err and err.out == ""
        assert len(err.err.strip().splitlines()) == 1
    table = ["table", "--tasks", "cut_bread,scoop_bowl", "--out", str(tmp_path), "--dry-run"]
    for extra, message in ((["--variant", "tool_scale=0.8"], "--variant is evaluation only: give it with --zero-shot"),
                           (["--zero-shot", "--variant", "spoon=1"], "unknown variant parameter 'spoon' of cut_bread"),
                           (["--zero-shot", "--variant", "error_seed=0"], "error_seed=0 is cut_bread itself")):
        assert bench.main(table + extra) == 2
        err = capfd.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1
    overlap = "reference of cut_bread@tool_scale=3.0/artimano: rh_index3 and knife_handle overlap by 9.0 mm at frame 0"

    def failing_check(task, hand, recipe="demonstration"):
        raise tasks.ReferenceBuildError(overlap)
    monkeypatch.setattr(tasks, "load_reference", failing_check)
    with pytest.raises(SystemExit) as exit_:
        replay_tool.main(["cut_bread", "--variant", "tool_scale=3"])
    err = capfd.readouterr().err
    assert exit_.value.code == 2 and err.strip() == f"error: {overlap}"
    with pytest.raises(ppo.UsageError, match=re.escape(overlap)):
        ppo.open_env(ppo.Args(task="cut_bread", variant="tool_scale=3", eval="x.pt"), num_envs=1)
    monkeypatch.undo()   # a robot hand's reference names the ArtiMANO one it is retargeted from when that fails
    monkeypatch.setattr(tasks._reference, "CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(tasks._reference, "synthesise_reference", lambda task, hand: failing_check(task, hand))
    retargeted = f"reference of cut_bread/shadow: retargeted from artimano's, which fails: {overlap}"
    with pytest.raises(tasks.ReferenceBuildError, match=re.escape(retargeted)):
        tasks.load_reference(tasks.get("cut_bread"), "shadow", "clean")


# ---- contacts and forces against MuJoCo ----

def _node_of_body(e):
    """Body id -> graph node: hand links are one body each, a part is its whole subtree."""
    node_of_body = {int(b): i for i, b in enumerate(e.node_body)}
    for k, part in enumerate((e.task.tool_name, e.task.object_name)):
        node_of_body.update({b: e.num_links + k for b in hands.subtree_bodies(e.model, part)})
    return node_of_body


def _contact_pairs_from_mujoco(e, data):
    names = e.graph["node_names"]
    node_of_body = _node_of_body(e)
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


def test_articulated_tool_contacts_count_for_the_tool_and_its_hinge_is_observed():
    """shear_paper: contacts of the scissors' jaw (a child body) are tool contacts, as MuJoCo's
    contact list says; the hinge angle and its reference delta are in the tool token."""
    e = envlib.Env("shear_paper", "artimano", num_envs=2, random_start=False, reference="clean")
    obs = e.reset()
    jaw = e.model.body("scissors_jaw").id
    jaw_contacts = 0
    for step in range(40):
        obs, *_ = e.step(torch.zeros(e.num_envs, e.num_actions))
        if step % 10 == 9:
            for i in range(e.num_envs):
                data = e.data(i)
                assert {frozenset(p) for p in torch.nonzero(obs["contact"][i]).tolist()} == _contact_pairs_from_mujoco(e, data)
                jaw_contacts += sum(jaw in {int(e.model.geom_bodyid[g]) for g in c.geom} for c in data.contact[: data.ncon])
    assert jaw_contacts > 0
    s = e.part_slices
    tool_token = obs["tokens"][:, -2]
    hinge = e._qpos[:, e.tool_joint_qpos[0]]
    np.testing.assert_allclose(tool_token[:, s["joint_pos"]].numpy()[:, 0], hinge, atol=1e-6)
    np.testing.assert_allclose(tool_token[:, s["ref_joint_delta"]].numpy()[:, 0],
                               e.ref["tool_joint"][e.frame + 1, 0] - hinge, atol=1e-5)
    assert (obs["tokens"][:, -1, s["joint_pos"]] == 0).all()  # the object is rigid


def _net_forces(e, data):
    """Net contact force (world) per monitored pair from MuJoCo's contact list and mj_contactForce."""
    node_of_body = _node_of_body(e)
    sensor_pairs = {(int(x), int(y)) for x, y in zip(e.pair_a, e.pair_b)}
    net = {}
    for j, c in enumerate(data.contact[: data.ncon]):
        a, b = node_of_body.get(int(e.model.geom_bodyid[c.geom[0]])), node_of_body.get(int(e.model.geom_bodyid[c.geom[1]]))
        if a is None or b is None:
            continue
        f = np.zeros(6)
        mujoco.mj_contactForce(e.model, data, j, f)
        world = c.frame.reshape(3, 3).T @ f[:3]  # contact frame -> world
        sign = 1.0 if (a, b) in sensor_pairs else -1.0
        key = (min(a, b), max(a, b))
        net[key] = net.get(key, 0) + sign * world
    return np.array([np.linalg.norm(net.get((min(a, b), max(a, b)), np.zeros(3))) for a, b in zip(e.pair_a, e.pair_b)])


def test_contact_force_matches_mj_contact_force(replay_env):
    """Forces are those the solver applied in the step's last substep: replay the step with
    plain mj_step on a copy and sum mj_contactForce over each pair's contacts there."""
    e = replay_env
    e.reset()
    for _ in range(20):
        e.step(torch.zeros(e.num_envs, e.num_actions))
    copy = e.data(0)
    e.step(torch.zeros(e.num_envs, e.num_actions))
    copy.ctrl[:] = e._ctrl[0]
    for _ in range(envlib.SUBSTEPS - 1):
        mujoco.mj_step(e.model, copy)
    mujoco.mj_forward(e.model, copy)  # the forward pass of the last substep
    expected = _net_forces(e, copy)
    assert expected.max() > 1.0  # the grasp squeezes the spoon
    np.testing.assert_allclose(e._force[0], expected, rtol=1e-3, atol=1e-3)


def _net_force_vectors(e, data):
    """(P, 3) net contact force (world) of each monitored pair, from MuJoCo's contact list and
    mj_contactForce, with the sign of the pair's own order (a on b)."""
    node_of_body = _node_of_body(e)
    index = {(int(x), int(y)): p for p, (x, y) in enumerate(zip(e.pair_a, e.pair_b))}
    net = np.zeros((len(index), 3))
    for j, c in enumerate(data.contact[: data.ncon]):
        a, b = node_of_body.get(int(e.model.geom_bodyid[c.geom[0]])), node_of_body.get(int(e.model.geom_bodyid[c.geom[1]]))
        if (a, b) in index or (b, a) in index:
            f = np.zeros(6)
            mujoco.mj_contactForce(e.model, data, j, f)
            world = c.frame.reshape(3, 3).T @ f[:3]  # contact frame -> world
            net[index[(a, b)] if (a, b) in index else index[(b, a)]] += world if (a, b) in index else -world
    return net


def test_release_tokens_carry_tip_forces_in_the_state_token_and_no_link_contact():
    """`release`: each hand's state token holds its fingertips' contact forces (world vector from the
    contact sensors, in the wrist frame, and its norm), checked against mj_contactForce; the link
    tokens hold no contact at all (a contact changed alone changes no link-token column), while in
    the `current` layout the same change moves the link's contact columns."""
    e = envlib.Env("spread_bread", "artimano", num_envs=4, seed=0, random_start=False, reference="clean",
                   tokens="release")
    current = envlib.Env("spread_bread", "artimano", num_envs=4, seed=0, random_start=False, reference="clean", tokens="current")
    e.reset()
    for _ in range(20):
        obs = e.step(torch.zeros(e.num_envs, e.num_actions))[0]
    assert "contact" not in e.link_slices and e.graph["token_dim"][1] == current.graph["token_dim"][1] - 2
    D = len(e.fingers)
    assert e.graph["token_dim"][0] == current.graph["token_dim"][0] + 4 * D
    # The tip forces against MuJoCo's own contact list, replayed on a copy (as the force test above)
    copy = e.data(0)
    obs = e.step(torch.zeros(e.num_envs, e.num_actions))[0]
    copy.ctrl[:] = e._ctrl[0]
    for _ in range(envlib.SUBSTEPS - 1):
        mujoco.mj_step(e.model, copy)
    mujoco.mj_forward(e.model, copy)
    net = _net_force_vectors(e, copy)                                          # (P, 3) world
    tips = obs["tokens"][0, e.state_token][:, e.state_slices["tip_force"]].reshape(2, D, 4).double().numpy()
    assert np.abs(tips[..., 3]).max() > 1.0                                    # the grasp squeezes the spoon
    for k in range(2):
        wrist = copy.xmat[e.node_body[e.palm_node[k]]].reshape(3, 3)
        for d in range(D):
            tip = e.tip_node[k * D + d]
            want = wrist.T @ net[e.pair_a == tip].sum(0)
            np.testing.assert_allclose(tips[k, d, :3], want, rtol=1e-3, atol=1e-3)
            np.testing.assert_allclose(tips[k, d, 3], np.linalg.norm(want), rtol=1e-3, atol=1e-3)
    # One link's contact changed alone: no link-token column moves in `release`, its own do in `current`
    for env, moves in ((e, False), (current, True)):
        env.reset()
        for _ in range(20):
            env.step(torch.zeros(env.num_envs, env.num_actions))
        state = env._read_sensors()
        state = dict(state, **env._relative_poses(state))
        link = env._link_tokens(state)
        p = int(np.nonzero(env.pair_a == env.tip_node[1])[0][0])               # the index tip with the tool
        changed = dict(state, found=state["found"].copy(), force=state["force"].copy(),
                       force_vec=state["force_vec"].copy())
        changed["found"][:, p] = ~changed["found"][:, p]
        changed["force"][:, p] += 5.0
        changed["force_vec"][:, p] += 5.0
        assert np.array_equal(env._link_tokens(changed), link) != moves
        if not moves:   # the change reaches the state token's tip forces instead
            assert not np.array_equal(env._state_tokens(changed), env._state_tokens(state))


# ---- the `shape` token layout: each part's mass and BPS code (tasks/_shape.py) ----

def _part_scene(*parts):
    """A MuJoCo model of free bodies, each (name, pos, quat, box half-sizes, density)."""
    bodies = "".join(f'<body name="{n}" pos="{" ".join(map(str, p))}" quat="{" ".join(map(str, q))}"><freejoint/>'
                     f'<geom type="box" size="{" ".join(map(str, s))}" density="{d}"/>'
                     f'<geom type="capsule" fromto="0 0 0 0 0 {2 * s[2]}" size="{s[0] / 2}" density="{d}"/></body>'
                     for n, p, q, s, d in parts)
    return mujoco.MjModel.from_xml_string(f"<mujoco><worldbody>{bodies}</worldbody></mujoco>")


def test_bps_of_a_part_follows_its_shape_not_its_pose():
    """Two identical parts at different world poses encode identically; a part scaled by 1.25 (sizes
    and so mass) encodes differently; the features are the mass over MASS_SCALE, then distances from
    the fixed basis points to the surface over BPS_RADIUS (a basis point inside the box: its distance
    to the nearest face)."""
    size = (0.02, 0.05, 0.01)
    model = _part_scene(("a", (0, 0, 0.1), (1, 0, 0, 0), size, 500),
                        ("b", (0.3, -0.2, 0.4), (0.7071068, 0.3, 0.6, 0.2), size, 500),
                        ("c", (0, 0, 0.1), (1, 0, 0, 0), tuple(1.25 * x for x in size), 500))
    a, b, c = (tasks.shape_features(model, n) for n in "abc")
    assert a.shape == (tasks.SHAPE_DIM,) and a.dtype == np.float32
    np.testing.assert_allclose(a, b, atol=1e-5)
    assert np.abs(a - c).mean() > 0.01 and c[0] > a[0]
    assert a[0] == pytest.approx(model.body_subtreemass[model.body("a").id] / tasks._shape.MASS_SCALE)
    basis, half = tasks._shape.basis_points(), np.array(size)
    inside = np.all(np.abs(basis) < half, axis=1)
    expected = (half - np.abs(basis[inside])).min(1)             # the capsule sits above z = 0: not nearer
    np.testing.assert_allclose(a[1:][inside] * tasks._shape.BPS_RADIUS, expected, atol=3e-3)


def test_shape_tokens_carry_each_parts_code_at_fixed_scale_past_the_normaliser():
    """With tokens="shape" the tool and object tokens end with their part's shape features, the same
    in every env and step; both policies' normalisers pass those features through as they are
    (a running normaliser would turn a feature constant in training into +-5 on a new part)."""
    e = envlib.Env("cut_bread", num_envs=3, seed=0, tokens="shape")
    shape = envlib.part_layout("shape")[0]["shape"]
    want = np.stack([tasks.shape_features(e.model, n) for n in ("knife", "bread")])
    obs = e.reset()
    for _ in range(2):
        torch.testing.assert_close(obs["tokens"][:, e.part_token, shape], torch.as_tensor(want).expand(3, 2, -1))
        obs = e.step(torch.zeros(3, e.num_actions))[0]
    assert e.flat_fixed.sum() == 2 * tasks.SHAPE_DIM and not envlib.Env("cut_bread", num_envs=1).flat_fixed.any()
    for name in ppo.POLICIES:
        policy = ppo.make_policy(name, e)
        policy.update_normalizer({**obs, "tokens": obs["tokens"] * 3 + 1, "flat": obs["flat"] * 3 + 1})
        if name == "mlp":
            out = policy.flat_norm(obs["flat"])
            torch.testing.assert_close(out[:, e.flat_fixed], obs["flat"][:, e.flat_fixed], rtol=0, atol=0)
            assert not torch.equal(out[:, ~e.flat_fixed], obs["flat"][:, ~e.flat_fixed])
        else:
            out = policy.token_norm(obs["tokens"])
            torch.testing.assert_close(out[:, e.part_token, shape], obs["tokens"][:, e.part_token, shape], rtol=0, atol=0)
            assert not torch.equal(out[:, e.part_token, :shape.start], obs["tokens"][:, e.part_token, :shape.start])


# ---- reward, failures and metrics ----

def test_reward_terms_on_known_states(replay_env):
    e = replay_env
    e.reset()  # exactly at reference frame 0
    e._vel = np.zeros((e.num_envs, len(e.node_body), 3))
    err = e.tracking_errors()
    terms, scales = e.reward_terms(err), e.reward_config
    assert np.allclose(err["link"], 0, atol=1e-9) and np.allclose(err["part"], 0, atol=1e-9)
    assert terms["wrist_pos"] == pytest.approx(2 * scales.wrist_pos[0])
    assert terms["fingertips"] == pytest.approx(2 * sum(w for w, _ in scales.fingertips.values()))
    assert terms["part_pos"] == pytest.approx(2 * scales.part_pos[0])
    assert not any(cause.any() for cause in e.failure_causes(err).values())
    # Move the spoon 1 cm along x: its position term falls to 5 exp(-80 * 0.01).
    adr = e.part_qpos[0]
    e._qpos[:, adr] += 0.01
    e.batch.forward()
    err = e.tracking_errors()
    terms = e.reward_terms(err)
    assert err["part"][:, 0] == pytest.approx(0.01, abs=1e-9)
    expected = scales.part_pos[0] * (np.exp(-scales.part_pos[1] * 0.01) + 1.0)
    assert terms["part_pos"] == pytest.approx(expected)
    # 3 cm is past the 2 cm failure threshold: the part_pos cause, and only that one.
    e._qpos[:, adr] += 0.02
    e.batch.forward()
    causes = e.failure_causes(e.tracking_errors())
    assert causes["part_pos"].all() and not any(v.any() for k, v in causes.items() if k != "part_pos")


def test_a_failure_reports_its_cause_in_info(replay_env):
    e = replay_env
    e.reset()
    for _ in range(envlib.FAIL_GRACE):
        _, _, terminated, _, info = e.step(torch.zeros(e.num_envs, e.num_actions))
        assert not terminated.any() and not any(v.any() for v in info["failure_causes"].values())
    e._qpos[1, e.part_qpos[0]] += 0.05  # the spoon of env 1 jumps 5 cm
    _, _, terminated, _, info = e.step(torch.zeros(e.num_envs, e.num_actions))
    assert terminated.tolist() == [False, True, False, False]
    assert info["failure_causes"]["part_pos"].tolist() == [False, True, False, False]
    assert list(info["episode"]["env_ids"]) == [1]


def test_episode_metrics_average_errors_over_frames(replay_env):
    e = replay_env
    e.reset()
    e._sums[:] = 0
    sums = np.zeros(4)
    for _ in range(5):
        e.step(torch.zeros(e.num_envs, e.num_actions))
        err = e.tracking_errors()
        sums += [err["part"][0].mean() * 100, np.rad2deg(err["part_rot"][0]).mean(), err["link"][0].mean() * 100,
                 err["tip"][0].mean() * 100]
    metrics = e._finish(np.array([0]), np.array([False]))
    for k, name in enumerate(("E_t", "E_r", "E_j", "E_ft")):
        assert metrics[name][0] == pytest.approx(sums[k] / 5)


# ---- determinism, resets, bad actions, divergence ----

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


def test_final_obs_holds_the_rows_before_the_reset():
    """At the end of the reference an env is reset; info['final_obs'] keeps its last observation,
    one step on from the previous one, while the returned observation is its new start."""
    e = envlib.Env("spread_bread", "artimano", num_envs=2, seed=0, random_start=False)
    obs, zeros = e.reset(), torch.zeros(2, e.num_actions)
    start_pos = obs["pos"].clone()
    for _ in range(e.num_frames):
        before = obs
        obs, _, terminated, truncated, info = e.step(zeros)
        if (terminated | truncated).any():
            break
    done = terminated | truncated
    assert done.all() and "final_obs" in info
    final = info["final_obs"]
    step = (final["pos"] - before["pos"]).norm(dim=-1).max().item()
    assert step < 0.02                                                     # one 60 Hz step from the last obs
    assert torch.allclose(obs["pos"], start_pos, atol=1e-6)                # the reset rows: frame 0 again
    assert (final["pos"] - obs["pos"]).norm(dim=-1).max().item() > 0.03   # far from the start


def test_a_step_where_some_envs_reset_returns_their_restart_and_keeps_the_others():
    """On a step where several but not all envs finish, the returned observation holds the finished envs'
    new start (the observation of their reset state) and every other env's stepped state, and
    final_obs holds every env's stepped state."""
    e = envlib.Env("spread_bread", "artimano", num_envs=8, seed=0, nthread=1)
    e.reset()
    rng = np.random.default_rng(0)
    for _ in range(200):
        actions = torch.as_tensor(rng.uniform(-1, 1, (8, e.num_actions)), dtype=torch.float32)
        obs, _, terminated, truncated, info = e.step(actions)
        done = (terminated | truncated).numpy()
        if 2 <= done.sum() < 8:
            break
    assert 2 <= done.sum() < 8, "no step where several but not all envs reset"
    ids = np.nonzero(done)[0]
    restart = e._tensors(e._observation(e._read_sensors(ids)))         # their reset state, observed again
    for k, v in obs.items():
        assert torch.equal(v[~done], info["final_obs"][k][~done]), k
        assert torch.equal(v[ids], restart[k]), k
        assert not torch.equal(v[ids], info["final_obs"][k][ids]) or k == "contact", k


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


# ---- rotation helpers: hands/rotation.py, one module for the project ----

def _mju_axis_angle_mat(axis, angle):
    """(3, 3) rotation matrix of `angle` about `axis`, made by MuJoCo alone."""
    q, m = np.zeros(4), np.zeros(9)
    mujoco.mju_axisAngle2Quat(q, np.asarray(axis, float) / np.linalg.norm(axis), angle)
    mujoco.mju_quat2Mat(m, q)
    return m.reshape(3, 3), q


@pytest.mark.parametrize("angle", [0.0, 1e-9, 0.5, np.pi / 2, np.pi - 1e-3, np.pi - 1e-6, np.pi - 1e-9, np.pi])
def test_mat_to_quat_at_and_near_180_degrees(angle):
    """mat_to_quat is MuJoCo's mju_mat2Quat, batched: bit for bit, on every axis, up to and at a
    half turn (where a formula through w = sqrt(1 + trace) / 2 alone divides by about zero), and
    quat_to_mat takes it back to the same matrix."""
    rot = hands.rotation
    axes = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 1), (1, -1, 0), (-0.3, 0.5, 0.8), (0.2, -0.9, -0.1)]
    mats, quats = zip(*(_mju_axis_angle_mat(a, angle) for a in axes))
    mats, quats = np.array(mats), np.array(quats)  # (7, 3, 3), (7, 4)
    q = rot.mat_to_quat(mats)  # (7, 4)
    for k, m in enumerate(mats):
        expected = np.zeros(4)
        mujoco.mju_mat2Quat(expected, m.reshape(-1))
        assert np.array_equal(q[k], expected)
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-15)
    assert np.allclose(rot.quat_to_mat(q), mats, atol=1e-12)  # round trip to the same rotation
    assert np.allclose(np.abs(np.sum(q * quats, -1)), 1.0, atol=1e-12)  # the same quaternion up to sign
    assert np.allclose(rot.rot_angle(rot.quat_to_mat(q), mats), 0.0, atol=1e-6)
    # Leading axes are kept: (2, 7, 3, 3) -> (2, 7, 4), one (3, 3) -> (4,).
    assert np.array_equal(rot.mat_to_quat(np.stack([mats, mats])), np.stack([q, q]))
    assert np.array_equal(rot.mat_to_quat(mats[3]), q[3])


def test_mat_to_quat_round_trips_random_rotations():
    """Quaternion -> matrix -> quaternion over random rotations, half turns and sign flips: the same
    rotation back (up to the quaternion's sign) and a unit quaternion."""
    rot, rng = hands.rotation, np.random.default_rng(0)
    q = rng.standard_normal((500, 4))
    q[:50, 0] = 0.0  # half turns about random axes
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    back = rot.mat_to_quat(rot.quat_to_mat(q))
    assert np.allclose(np.abs(np.sum(back * q, -1)), 1.0, atol=1e-12)
    assert np.allclose(rot.quat_to_mat(back), rot.quat_to_mat(q), atol=1e-12)
    assert np.allclose(rot.quat_to_mat(-q), rot.quat_to_mat(q))  # q and -q are one rotation


def test_rotation_helpers_against_mujoco():
    """Each batched numpy helper of hands/rotation.py against MuJoCo's mju_* function, one
    rotation at a time: product, conjugate, matrix, rotating a vector, axis-angle, rotation
    vector, intrinsic x-y-z Euler angles, and the rotation vector and geodesic angle of matrices."""
    rot, rng = hands.rotation, np.random.default_rng(1)
    K = 64
    a, b = rng.standard_normal((2, K, 4))
    a, b = a / np.linalg.norm(a, axis=-1, keepdims=True), b / np.linalg.norm(b, axis=-1, keepdims=True)
    v = rng.standard_normal((K, 3))
    rotvecs = rng.uniform(-1.0, 1.0, (K, 3))  # |angle| < 1.8 rad < pi
    euler = rng.uniform(-1.2, 1.2, (K, 3))  # |middle angle| < pi / 2: the decomposition is unique
    mul, conj, mat, turned, from_vec = rot.quat_mul(a, b), rot.quat_conj(a), rot.quat_to_mat(a), rot.rotate(a, v), \
        rot.rotvec_to_quat(rotvecs)
    for k in range(K):
        expected = np.zeros(4)
        mujoco.mju_mulQuat(expected, a[k], b[k])
        assert np.allclose(mul[k], expected, atol=1e-15)
        mujoco.mju_negQuat(expected, a[k])
        assert np.allclose(conj[k], expected, atol=0)
        m = np.zeros(9)
        mujoco.mju_quat2Mat(m, a[k])
        assert np.allclose(mat[k], m.reshape(3, 3), atol=1e-15)
        r = np.zeros(3)
        mujoco.mju_rotVecQuat(r, v[k], a[k])
        assert np.allclose(turned[k], r, atol=1e-14)
        angle = np.linalg.norm(rotvecs[k])
        mujoco.mju_axisAngle2Quat(expected, rotvecs[k] / angle, angle)
        assert np.allclose(from_vec[k], expected, atol=1e-15)
        assert np.allclose(rot.quat_axis_angle(rotvecs[k], np.array([angle]))[0], expected, atol=1e-15)
        mujoco.mju_euler2Quat(expected, euler[k], "xyz")  # lower case: intrinsic, Rx Ry Rz
        assert np.allclose(rot.euler_xyz_to_quat(euler[k: k + 1])[0], expected, atol=1e-15)
        vel = np.zeros(3)
        mujoco.mju_quat2Vel(vel, from_vec[k], 1.0)  # axis * angle
        assert np.allclose(rot.rotvec(rot.quat_to_mat(from_vec[k])), vel, atol=1e-9)
    assert np.allclose(rot.rotvec_to_mat(rotvecs), rot.quat_to_mat(from_vec), atol=1e-15)
    assert np.allclose(rot.euler_xyz(rot.quat_to_mat(rot.euler_xyz_to_quat(euler))), euler, atol=1e-12)
    # The geodesic angle between two rotations is |rotation vector| of their difference.
    sub = np.zeros(3)
    mujoco.mju_subQuat(sub, a[0], b[0])
    assert rot.rot_angle(rot.quat_to_mat(a[:1]), rot.quat_to_mat(b[:1]))[0] == pytest.approx(np.linalg.norm(sub), abs=1e-9)
    assert np.array_equal(rot.rot6(mat), np.concatenate([mat[..., :, 0], mat[..., :, 1]], -1))
    assert np.allclose(rot.norm3(v), np.linalg.norm(v, axis=-1), atol=1e-15)
    # One module: tasks/ and env.py hand out hands/rotation.py's own functions.
    for name in ("quat_axis_angle", "quat_mul", "quat_conj", "quat_to_mat", "mat_to_quat", "rotate", "rot6",
                 "rotvec", "rot_angle", "norm3"):
        assert getattr(tasks, name) is getattr(rot, name)
    for name in ("norm3", "quat_to_mat", "rot6", "rot_angle", "rotvec"):
        assert getattr(envlib, name) is getattr(rot, name)


# ---- hands: the generators, ArtiMANO, Shadow, Allegro, Inspire (one flag away), retargeting ----

def test_hand_generators_reproduce_the_hand_files(tmp_path):
    """Every hands/make_<hand>.py, run as documented (its folder on sys.path, so it imports
    mjcf_common and rotation from there), writes its two MJCF files byte for byte as committed."""
    here = os.path.dirname(os.path.abspath(hands.__file__))
    for name in os.listdir(here):
        if name.endswith(".py"):
            shutil.copy(os.path.join(here, name), tmp_path / name)
    for hand in hands.HANDS:
        done = subprocess.run([sys.executable, f"make_{hand}.py"], cwd=tmp_path, capture_output=True, text=True,
                              timeout=120)
        assert done.returncode == 0, done.stderr
        for side in ("right", "left"):
            with open(os.path.join(here, f"{hand}_{side}.xml")) as committed:
                assert (tmp_path / f"{hand}_{side}.xml").read_text() == committed.read(), f"{hand}_{side}.xml"


FIVE = ["thumb", "index", "middle", "ring", "pinky"]

HAND_FACTS = {  # links per hand, finger joints, finger actuators, coupled joints, fingers (FACTS.md 6)
    "artimano": (16, 22, 22, 0, FIVE),
    "shadow": (16, 22, 18, 4, FIVE),  # the two distal joints of each finger share an actuator
    "allegro": (13, 16, 16, 0, ["thumb", "index", "middle", "ring"]),
    "inspire": (12, 12, 6, 6, FIVE),  # each distal joint follows its proximal one
}


@pytest.mark.parametrize("hand", envlib.HANDS)
def test_hand_graph_nodes_and_levels_come_from_its_mjcf(hand):
    links_per_hand, joints, actuators, coupled, fingers = HAND_FACTS[hand]
    task = tasks.get("cut_bread")
    model = envlib.build_model(task, hand)
    g = envlib.derive_graph(model, task)
    names, level = g["node_names"], dict(zip(g["node_names"], g["node_level"]))
    assert len(names) == 2 * links_per_hand + 2 and len(g["token_type"]) == 2 * (links_per_hand + 1) + 2
    assert len(g["bone_edges"]) == 2 * (links_per_hand - 1) + 5
    assert len(g["token_dim"]) == len(g["token_type_names"])  # one feature size per token type
    for side in hands.SIDES:
        hj = hands.hand_joints(model, side)
        assert hj.fingers == fingers and len(hj.finger) == actuators and len(hj.follower_qpos) == coupled
        finger_joints = [model.joint(j).name for j in range(model.njnt)
                         if model.joint(j).name.startswith(side) and "_wrist_" not in model.joint(j).name]
        assert len(finger_joints) == joints
        assert level[f"{side}_palm"] == 0
        for f in fingers:  # levels run 1, 2, (3) from the palm out, and the tip link is the deepest
            chain = [n for n in names if n.startswith(f"{side}_{f}")]
            assert [level[n] for n in chain] == list(range(1, len(chain) + 1)) and hj.tip_body[fingers.index(f)] == chain[-1]
    assert [n[3:] for n in names[:links_per_hand]] == [n[3:] for n in names[links_per_hand: 2 * links_per_hand]]


@pytest.mark.parametrize("hand", ["shadow", "inspire"])
def test_coupled_joints_follow_their_leaders_in_simulation(hand):
    model = envlib.build_model(tasks.get("cut_bread"), hand)
    data = mujoco.MjData(model)
    hj = hands.hand_joints(model, "rh")
    data.ctrl[hj.ctrl[hj.wrist]] = 0.0
    data.ctrl[hj.ctrl[hj.finger]] = 0.5 * hj.upper[hj.finger]
    for _ in range(240):
        mujoco.mj_step(model, data)
    expected = hj.coupling[:, 0] + hj.coupling[:, 1] * data.qpos[hj.leader_qpos]
    np.testing.assert_allclose(data.qpos[hj.follower_qpos], expected, atol=0.01)
    assert (data.qpos[hj.leader_qpos] > 0.1).all()


@pytest.mark.parametrize("hand", envlib.HANDS[1:])
def test_every_task_builds_its_scene_and_graph_for_every_hand(hand):
    links_per_hand = HAND_FACTS[hand][0]
    for name in tasks.names():
        task = tasks.get(name)
        model = envlib.build_model(task, hand)
        g = envlib.derive_graph(model, task)
        assert g["node_names"][-2:] == [task.tool_name, task.object_name] and len(g["node_names"]) == 2 * links_per_hand + 2
        assert model.nsensor == 2 * (2 * 2 * links_per_hand + 1)  # found + force per monitored pair


RETARGET_TIP_TOLERANCE = 0.04  # m: mean fingertip distance to ArtiMANO's over the reference
BENCHMARK_CELLS = [("shadow", "cut_bread"), ("shadow", "scoop_bowl"), ("allegro", "cut_bread"),  # docs/hands.md:
                   ("allegro", "scoop_bowl"), ("inspire", "cut_bread"), ("inspire", "scoop_bowl")]   # Table II's


def test_retargeted_true_grasp_has_its_fingers_moved_out_of_the_parts():
    """The demonstration of a retargeted hand starts from the clean reference's targets without the
    pre-load, moved out of the parts like the pre-loaded ones: on spread_bread, Shadow's longer
    fingers would otherwise sit 9.9 mm inside a part; they pass the clean 5 mm check."""
    task = tasks.get("spread_bread")
    clean, model = tasks.load_reference(task, "shadow", "clean"), tasks.scene_spec(task, "shadow").compile()
    grasp = {**{k: clean[k] for k in ("tool_pose", "object_pose", "tool_joint")}, "ctrl": clean["contact_ctrl"]}
    assert tasks._reference.reference_kinematics(model, task, grasp, "spread_bread/shadow")["max_penetration"] \
        <= tasks.MAX_PENETRATION


@pytest.mark.parametrize("hand", envlib.HANDS[1:])
def test_retargeted_reference_fits_the_fingertips_and_replays_a_second(hand):
    task = tasks.get("cut_bread")
    ref, source = tasks.load_reference(task, hand, "clean"), tasks.load_reference(task, "artimano", "clean")
    assert ref["max_penetration"] <= tasks.MAX_PENETRATION
    assert ref["retarget_tip_error"].mean() < RETARGET_TIP_TOLERANCE
    np.testing.assert_allclose(ref["tool_pose"], source["tool_pose"])  # the same task motion
    e = envlib.Env(task, hand, num_envs=2, random_start=False, reference="clean")
    e.reset()
    np.testing.assert_allclose(e.data(0).site_xpos[e.tip_site], e.ref["tip_pos"][0], atol=1e-6)  # reset = frame 0
    for _ in range(60):
        obs, reward, _, _, info = e.step(torch.zeros(e.num_envs, e.num_actions))
        assert info["diverged"] == 0 and torch.isfinite(obs["tokens"]).all() and torch.isfinite(reward).all()
    assert obs["tokens"].shape == (2, 2 * (HAND_FACTS[hand][0] + 1) + 2, e.token_dim)


def test_the_fingertip_fit_restarts_and_keeps_the_closest():
    """fit_fingertips from open fingers is at least as close to the targets as one damped least-squares
    fit from there (it keeps the best of that and RETARGET_RESTARTS); on scoop_bowl Shadow's thumb fitted
    from open fingers alone stalls 46 mm (summed) from ArtiMANO's fingertips, 13 mm with the restarts."""
    task = tasks.get("cut_bread")
    model = tasks.scene_spec(task, "shadow").compile()
    data, hj = mujoco.MjData(model), hands.hand_joints(model, "rh")
    sites = [model.site(f"rh_{f}_tip").id for f in hj.fingers]
    start = np.clip(np.zeros(len(hj.names)), hj.lower, hj.upper)
    hj.set_fingers(data.qpos, 0.6 * hj.upper[hj.finger])
    mujoco.mj_kinematics(model, data)
    targets = data.site_xpos[sites].copy()   # reachable: the tips of a half-closed hand
    data.qpos[:] = model.qpos0

    def tip_distance(q):
        data.qpos[hj.qpos] = q
        hj.couple(data.qpos)
        mujoco.mj_kinematics(model, data)
        return np.linalg.norm(data.site_xpos[sites] - targets, axis=1).sum()
    single = tip_distance(retarget._damped_least_squares(model, data, hj, sites, targets, start.copy()))
    best = tip_distance(retarget.fit_fingertips(model, data, hj, sites, targets, start.copy()))
    assert best <= single + 1e-9 and best < 0.005


def test_a_grasp_whose_finger_never_reaches_the_part_fails_at_build_time():
    """check_grasp_closes: with the fingers open, a finger of the source grasp (its fingertip on the
    part) is off the part: ReferenceBuildError naming task/hand, side, finger and its nearest link; at the
    closed grasp of the clean reference it passes. The command line says it in one line, exit 2."""
    task = tasks.get("cut_bread")
    model, clean = tasks.scene_spec(task, "artimano").compile(), tasks.load_reference(task, "artimano", "clean")
    data, hj = mujoco.MjData(model), hands.hand_joints(model, "rh")
    in_palm = np.array(task.tool_in_palm)
    tasks._grasp.grasp_scene_at_home(model, data, task, "rh", in_palm)
    touching = np.zeros(len(hj.fingers))   # every source fingertip on the part
    hj.set_fingers(data.qpos, np.zeros(len(hj.finger)))   # open
    tasks._scene.kinematics_and_contacts(model, data)
    with pytest.raises(tasks.ReferenceBuildError, match=r"grasp of cut_bread/artimano, rh: closing never brings rh_thumb "
                                                          r"onto the knife \(its nearest link rh_thumb\d stays [\d.]+ mm off"):
        tasks._reference.check_grasp_closes(model, data, "cut_bread/artimano", "rh", "knife", touching)
    hj.set_fingers(data.qpos, clean["contact_ctrl"][0, hj.ctrl[hj.finger]])
    tasks._scene.kinematics_and_contacts(model, data)
    tasks._reference.check_grasp_closes(model, data, "cut_bread/artimano", "rh", "knife", clean["tip_dist"][0, :5])


def test_a_finger_out_of_the_fits_reach_is_placed_onto_the_part():
    """On spread_bread the fingertip fit leaves Inspire's thumb 16 mm off the spoon (ArtiMANO's thumb
    tip is out of its reach); the retargeting places it onto the spoon and holds it there while the
    other fingers close: in the true grasp (targets without the pre-load) at frame 0 every finger of
    ArtiMANO's grasp touches its part, on both hands."""
    task = tasks.get("spread_bread")
    ref, source = tasks.load_reference(task, "inspire", "clean"), tasks.load_reference(task, "artimano", "clean")
    model = tasks.scene_spec(task, "inspire").compile()
    data, hjs = mujoco.MjData(model), [hands.hand_joints(model, s) for s in hands.SIDES]
    data.qpos[:] = tasks.scene_qpos(model, hjs, task, {**ref, "ctrl": ref["contact_ctrl"]}, 0)
    mujoco.mj_kinematics(model, data)
    for side, part in zip(hands.SIDES, (task.tool_name, task.object_name)):
        rows = retarget.matched_fingertips(hjs[hands.SIDES.index(side)], side)[1]
        assert tasks._reference.fingers_off_part(model, data, side, part, source["tip_dist"][0, rows]) == []


@pytest.mark.parametrize("hand, name", BENCHMARK_CELLS)
def test_the_benchmark_hands_hold_their_floors(hand, name):
    """On each hand x task of docs/hands.md's benchmark table, from perturbed frame 0 (16 episodes): the
    clean reference's replay follows the motion, the demonstration's fails but not at the first check
    (stepped on 2 threads: the same facts as on 1, sooner)."""
    f = replay_tool.floors(name, hand, episodes=16, nthread=2)
    assert f["clean"]["success_frame0_perturbed"] >= replay_tool.FLOOR_CLEAN_SR
    assert f["demonstration"]["success_frame0_perturbed"] <= replay_tool.FLOOR_DEMONSTRATION_SR
    assert f["demonstration"]["mean_length_s"] >= replay_tool.FLOOR_DEMONSTRATION_S and f["benchmark"]


def test_the_back_offs_collision_model_finds_the_same_contacts_among_its_bodies():
    """colliding_only (the back-off's faster penetration checks): in Shadow's cut_bread clean reference at
    frame 0, the model in which only the right hand and the knife collide finds exactly the full model's
    contacts among them (the same geom pairs and depths, so the same deepest penetration), and nothing else."""
    from tasks._scene import colliding_only, kinematics_and_contacts
    task = tasks.get("cut_bread")
    ref = tasks.load_reference(task, "shadow", "clean")
    model = tasks.scene_spec(task, "shadow").compile()
    data, hjs = mujoco.MjData(model), [hands.hand_joints(model, s) for s in hands.SIDES]
    data.qpos[:] = tasks.scene_qpos(model, hjs, task, ref, 0)
    bodies = hands.subtree_bodies(model, "rh_palm") | hands.subtree_bodies(model, task.tool_name)
    contacts = []
    for m in (model, colliding_only(model, bodies)):
        kinematics_and_contacts(m, data)
        contacts.append(sorted((tuple(sorted(int(g) for g in c.geom)), float(c.dist)) for c in data.contact[: data.ncon]))
    among = [c for c in contacts[0] if all(model.geom_bodyid[g] in bodies for g in c[0])]
    assert among and contacts[1] == among and len(contacts[0]) > len(among)
    assert tasks.deepest_penetration(model, data, hands.subtree_bodies(model, "rh_palm"),
                                     hands.subtree_bodies(model, task.tool_name)) > 0


def test_a_coupled_finger_closed_to_its_limit_with_its_tip_on_the_part_squeezes_it():
    """Inspire's fingers are coupled (the distal joint follows the proximal one): on scoop_bowl its four right
    fingers close to about their 1.62 rad limit with only their tips on the spoon's handle, their first links
    neither touching nor stalling. They count as squeezing it: the clean reference's targets pass the true
    grasp's on each of them with room left below its limit (the middle finger's contact is at it), never
    past the joint range, and in the true grasp each tip rests on the handle."""
    task = tasks.get("scoop_bowl")
    ref = tasks.load_reference(task, "inspire", "clean")
    model = tasks.scene_spec(task, "inspire").compile()
    hj = hands.hand_joints(model, "rh")
    four = np.array([n.endswith("_mcp") and "thumb" not in n for n in hj.finger_names])
    ctrl, contact = ref["ctrl"][:, hj.ctrl[hj.finger][four]], ref["contact_ctrl"][:, hj.ctrl[hj.finger][four]]
    upper = hj.upper[hj.finger][four]
    room = (contact < upper - 1e-3).all(0)
    assert four.sum() == 4 and room.sum() >= 3 and (ctrl[:, room] > contact[:, room] + 1e-3).all()
    assert (ctrl >= contact).all() and (ctrl <= upper + 1e-9).all()
    tips = [hj.fingers.index(f) for f in ("index", "middle", "ring", "pinky")]
    demonstration = tasks.load_reference(task, "inspire", "demonstration")   # its clean_tip_dist: the true grasp's
    assert (demonstration["clean_tip_dist"][0, tips] <= 0.0005).all()


@pytest.mark.parametrize("name, shifted", [("cut_bread", [("inspire", "rh")]),
                                           ("scoop_bowl", [("allegro", "lh"), ("allegro", "rh"), ("inspire", "rh")])])
def test_a_hands_grip_shift_moves_the_part_in_its_palm_and_keeps_the_parts_motion(name, shifted):
    """hand_grip_shift (cut_bread: Inspire's right hand; scoop_bowl: Inspire's right hand, Allegro's both): at
    every frame of that hand's clean reference the part sits at its pose in the palm + the shift in that palm's
    frame (along the palm normal it may move out further, as for every retargeted grasp), and the parts'
    motion is ArtiMANO's."""
    task, source = tasks.get(name), tasks.load_reference(tasks.get(name), "artimano", "clean")
    assert sorted((hand, side) for hand in task.hand_grip_shift for side in task.hand_grip_shift[hand]) == shifted
    for hand, side in shifted:
        ref, names = tasks.load_reference(task, hand, "clean"), hands.hand_link_names(tasks.scene_spec(task, hand).compile())
        part, in_palm = ("tool_pose", task.tool_in_palm) if side == "rh" else ("object_pose", task.object_in_palm)
        palm, want = names.index(f"{side}_palm"), np.add(in_palm[:3], task.hand_grip_shift[hand][side])
        held = np.einsum("kji,kj->ki", ref["link_mat"][:, palm], ref[part][:, :3] - ref["link_pos"][:, palm])  # (K, 3)
        np.testing.assert_allclose(held[:, :2], np.broadcast_to(want[:2], held[:, :2].shape), atol=1e-9)
        assert (held[:, 2] <= want[2] + 1e-9).all()                       # the palm normal is -z: out is down
        np.testing.assert_array_equal(ref[part], source[part])


def test_a_reference_that_cannot_be_built_is_one_line_and_exit_2(monkeypatch, capfd, tmp_path):
    """ppo.py and tools.replay print the ReferenceBuildError in one line and exit 2, writing nothing."""
    line = "grasp of scoop_bowl/inspire, rh: closing never brings rh_thumb onto the spoon"

    def refuse(task, hand, recipe="demonstration"):
        raise tasks.ReferenceBuildError(line)
    monkeypatch.setattr(tasks, "load_reference", refuse)
    out = tmp_path / "run"
    assert ppo.main(["--task", "scoop_bowl", "--hand", "inspire", "--steps", "64", "--out", str(out)]) == 2
    assert capfd.readouterr().err == f"error: {line}\n" and not out.exists()
    with pytest.raises(SystemExit) as exit_:
        replay_tool.main(["scoop_bowl", "--hand", "inspire", "--episodes", "2"])
    assert exit_.value.code == 2 and capfd.readouterr().err == f"error: {line}\n"


# ---- reference files ----

@pytest.mark.parametrize("name", ["spread_bread", "shear_paper"])
def test_reference_file_round_trip(name, tmp_path):
    task = tasks.get(name)
    ref = tasks.load_reference(task, "artimano")
    path = str(tmp_path / f"{name}.npz")
    tasks.save_reference_file(path, task, "artimano", ref)
    loaded_task, loaded = tasks.reference_from_file(path, "artimano")
    assert loaded_task.name == name and loaded["tool_joint"].shape == (len(ref["ctrl"]), len(task.tool_joints))
    for key in ("ctrl", "tool_pose", "object_pose", "tool_joint", "link_pos", "link_mat", "tip_pos", "tip_dist"):
        np.testing.assert_allclose(loaded[key], ref[key], atol=1e-9, err_msg=key)


def test_reference_file_at_30_hz_is_resampled_to_60(reference_file, tmp_path):
    data = dict(np.load(reference_file))
    frames = len(data["tool_pose"])
    half = {k: (v[::2] if v.dtype.kind == "f" and v.ndim and len(v) == frames else v) for k, v in data.items()}
    half["fps"] = np.array(30.0)
    np.savez(tmp_path / "half.npz", **half)
    _, ref = tasks.reference_from_file(str(tmp_path / "half.npz"), "artimano")
    _, full = tasks.reference_from_file(reference_file, "artimano")
    assert len(ref["ctrl"]) == frames  # 301 frames at 60 Hz from 151 at 30 Hz
    np.testing.assert_allclose(ref["ctrl"][::2], full["ctrl"][::2], atol=1e-9)  # the kept frames
    assert np.abs(ref["ctrl"] - full["ctrl"]).max() < 1e-3  # the others, interpolated


def _edited(path, tmp_path, **changes):
    data = dict(np.load(path))
    for key, value in changes.items():
        if value is None:
            del data[key]
        else:
            data[key] = value
    np.savez(tmp_path / "edited.npz", **data)
    return str(tmp_path / "edited.npz")


@pytest.mark.parametrize("changes, message", [
    ({"rh_wrist_quat": None}, "missing key 'rh_wrist_quat' (palm orientation in the world frame, quaternion w x y z; expected shape (K, 4))"),
    ({"object_pose": np.zeros((5, 7))}, "key 'object_pose' has shape (5, 7) and dtype float64; expected numbers of shape (301, 7) = (K, 7)"),
    ({"lh_finger_qpos": np.zeros((301, 3))}, "key 'lh_finger_qpos' has shape (301, 3) and dtype float64; expected numbers of shape (301, 22) = (K, G)"),
    ({"tool_pose": np.zeros((301, 6))}, "key 'tool_pose' has shape (301, 6); expected (K, 7)"),
    ({"tool": np.array("knife")}, "tool is 'knife', but task spread_bread with hand artimano needs 'spoon'"),
    ({"rh_wrist_pos": np.full((301, 3), np.nan)}, "key 'rh_wrist_pos' contains NaN or infinite values"),
    ({"task": np.array("juggle")}, "unknown task 'juggle'"),
    ({"rh_wrist_quat": np.zeros((301, 4))}, "key 'rh_wrist_quat' has a zero quaternion (w x y z) at frame 0"),
    ({"rh_finger_names": np.array("rh_index_mcp")}, "key 'rh_finger_names' must be a list of joint names of shape (G,)"),
    ({"fps": np.array(1e5)}, "301 frames at 100000 Hz last less than two frames at 60 Hz"),
    ({"lh_finger_qpos": np.full((301, 22), 50.0)}, "lh_finger_qpos of 'lh_thumb_cmc_flex' leaves its range"),
])
def test_malformed_reference_file_gives_one_line_naming_the_key(reference_file, tmp_path, capsys, changes, message):
    path = _edited(reference_file, tmp_path, **changes)
    assert ppo.main(["--task", path, "--minutes", "0.01"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_reference_file_finger_names_must_be_the_hands_actuated_joints(reference_file, tmp_path):
    names = np.load(reference_file)["rh_finger_names"]
    for edit, message in (({1: "rh_index_cmc"}, "'rh_index_cmc' is not an actuated finger joint of hand artimano"),
                          ({1: names[0]}, f"'{names[0]}' appears twice")):
        edited = names.copy()
        for k, v in edit.items():
            edited[k] = v
        with pytest.raises(ValueError, match=message):
            tasks.reference_from_file(_edited(reference_file, tmp_path, rh_finger_names=edited), "artimano")


# ==============================================================================================
# ppo.py: the PPO maths, training, checkpoints, command line
# ==============================================================================================

# ---- PPO maths ----

def test_gaussian_log_prob_by_hand():
    mean, log_std, action = torch.tensor([[0.0, 1.0]]), torch.tensor([0.0, math.log(2.0)]), torch.tensor([[1.0, 1.0]])
    # dim 0: -(1/1)^2 / 2 - 0 - log(2 pi) / 2; dim 1: -0 - log 2 - log(2 pi) / 2
    expected = -0.5 - math.log(2.0) - math.log(2 * math.pi)
    assert ppo.gaussian_log_prob(mean, log_std, action).item() == pytest.approx(expected, abs=1e-6)


def test_gae_of_a_three_step_rollout_with_a_truncated_and_a_terminated_env():
    """gamma = lambda = 0.5. Env 0 is truncated at step 1 (its true final observation is worth 4),
    env 1 terminates (fails) at step 2; neither may see the value after its episode's end."""
    gamma = lam = 0.5
    terminated = torch.tensor([[False, False], [False, False], [False, True]])
    truncated = torch.tensor([[False, False], [True, False], [False, False]])
    env_reward = torch.tensor([[1.0, 1.0], [2.0, 1.0], [3.0, 1.0]])
    final_value = torch.tensor([[0.0, 9.0], [4.0, 9.0], [0.0, 9.0]])   # only a truncated row may use it
    reward = ppo.bootstrap_truncated(env_reward, truncated, final_value, gamma)
    assert reward.tolist() == [[1.0, 1.0], [4.0, 1.0], [3.0, 1.0]]      # 2 + 0.5 * 4; the failure gets nothing
    values = torch.tensor([[0.5, 0.0], [1.0, 0.0], [1.5, 0.0]])
    last_value = torch.tensor([2.0, 10.0])
    adv, ret = ppo.compute_gae(reward, values, (terminated | truncated).float(), last_value, gamma, lam)
    # env 0: step 2 delta = 3 + 0.5 * 2 - 1.5 = 2.5; step 1 (done) delta = 4 - 1 = 3, cut there;
    #        step 0 delta = 1 + 0.5 * 1 - 0.5 = 1, gae = 1 + 0.25 * 3 = 1.75
    # env 1: step 2 (done) 1; step 1: 1 + 0.25 * 1 = 1.25; step 0: 1 + 0.25 * 1.25 = 1.3125
    assert adv.tolist() == [[1.75, 1.3125], [3.0, 1.25], [2.5, 1.0]]
    assert torch.equal(ret, adv + values)


def test_clipped_surrogate_and_clipped_value_loss_by_hand():
    clip = 0.2
    logp, old_logp = torch.tensor([math.log(1.5)]), torch.tensor([0.0])          # ratio 1.5, outside the clip
    value, old_value, target = torch.tensor([0.5]), torch.tensor([0.0]), torch.tensor([1.0])
    good = ppo.ppo_losses(logp, old_logp, torch.tensor([1.0]), value, old_value, target, clip)
    bad = ppo.ppo_losses(logp, old_logp, torch.tensor([-1.0]), value, old_value, target, clip)
    assert good["policy_loss"].item() == pytest.approx(-1.2)   # a good action's gain is clipped at 1 + clip
    assert bad["policy_loss"].item() == pytest.approx(1.5)     # a bad action's loss is not
    # the value moved 0.5 from its rollout value: clipped to 0.2, (0.2 - 1)^2 > (0.5 - 1)^2 wins
    assert good["value_loss"].item() == pytest.approx(0.5 * 0.64)
    assert good["approx_kl"].item() == pytest.approx(0.5 - math.log(1.5), abs=1e-6)
    assert good["clipfrac"].item() == 1.0
    inside = ppo.ppo_losses(torch.tensor([0.0]), torch.tensor([0.0]), torch.tensor([1.0]), torch.tensor([0.1]),
                            torch.tensor([0.0]), target, clip)
    assert inside["policy_loss"].item() == -1.0 and inside["approx_kl"].item() == 0.0
    assert inside["value_loss"].item() == pytest.approx(0.5 * 0.81)


def test_advantage_normalisation():
    adv = ppo.normalize_advantages(torch.tensor([1.0, 2.0, 3.0, 6.0]))
    assert adv.mean().item() == pytest.approx(0.0, abs=1e-6) and adv.std().item() == pytest.approx(1.0, abs=1e-5)


def test_kl_rule_and_annealed_ceiling():
    target = 0.002
    assert ppo.kl_adapted_lr(1e-3, 5 * target, target, 1.0) == pytest.approx(1e-3 / 1.5)     # above the band
    assert ppo.kl_adapted_lr(1e-3, 0.1 * target, target, 1.0) == pytest.approx(1.5e-3)       # below it
    assert ppo.kl_adapted_lr(1e-3, target, target, 1.0) == 1e-3                                # inside it
    assert ppo.kl_adapted_lr(1e-3, 0.1 * target, target, 1.2e-3) == 1.2e-3                    # the ceiling
    assert ppo.kl_adapted_lr(1e-6, 5 * target, target, 1.0) == 1e-6                           # the floor
    assert ppo.kl_adapted_lr(0.0, 0.0, target, 0.0) == 0.0                                      # lr 0 stays 0
    args = ppo.Args(minutes=10, steps=4000)
    assert ppo.budget_used({"seconds": 300.0, "env_steps": 1000}, args) == 0.5                 # minutes lead
    assert ppo.budget_used({"seconds": 60.0, "env_steps": 3000}, args) == 0.75                 # steps lead
    assert ppo.budget_used({"seconds": 1e9, "env_steps": 3000}, ppo.Args(minutes=0, steps=4000)) == 0.75
    assert ppo.lr_ceiling(1e-3, 0.25) == pytest.approx(7.5e-4) and ppo.lr_ceiling(1e-3, 1.5) == pytest.approx(2e-5)


def test_each_iteration_line_shows_the_time_left():
    """The left-time estimate is the mean rate so far applied to the budget not yet used."""
    assert ppo.seconds_left({"seconds": 30.0, "env_steps": 1000}, ppo.Args(steps=4000, minutes=0)) == pytest.approx(90.0)
    assert ppo.seconds_left({"seconds": 60.0, "env_steps": 10}, ppo.Args(steps=10 ** 6, minutes=2)) == pytest.approx(60.0)


def test_value_normaliser_equals_the_pooled_statistics():
    norm, rng = ppo.ValueNorm(), np.random.default_rng(0)
    chunks = [rng.normal(3.0, 2.0, n) for n in (64, 7, 300)]
    for c in chunks:
        norm.update(torch.tensor(c))
    pooled = np.concatenate(chunks)
    assert norm.mean.item() == pytest.approx(pooled.mean(), rel=1e-4)
    assert norm.var.item() == pytest.approx(pooled.var(), rel=1e-4)
    x = torch.tensor([1.0, 5.0])
    assert torch.allclose(norm.denormalize(norm.normalize(x)), x, atol=1e-5)


def test_bias_parameters_have_their_own_learning_rate():
    e = envlib.Env("spread_bread", "artimano", num_envs=1)
    args = ppo.Args(bias_lr_scale=10.0, lr=1e-4)
    policy, _, optimizer = ppo.make_learner(args, e)
    bias_group, rest = optimizer.param_groups[1], optimizer.param_groups[0]
    assert {id(p) for p in bias_group["params"]} == {id(p) for p in policy.bias.parameters()}
    assert len(rest["params"]) + len(bias_group["params"]) == len(list(policy.parameters()))
    ppo.set_lr(optimizer, {}, 3e-4)
    assert rest["lr"] == 3e-4 and bias_group["lr"] == pytest.approx(3e-3)
    mlp_opt = ppo.make_learner(dataclasses.replace(args, policy="mlp"), e)[2]
    assert len(mlp_opt.param_groups) == 1


# ---- rollout and bootstrap ----

class _TruncatingEnv:
    """A stand-in env of 3 envs and 2-feature 'flat' observations: env 0 is truncated at step 1
    and env 2 at steps 1 and 2 (their final observations differ from the reset ones), env 1
    terminates at step 2. Rewards are 1 + step."""
    truncated = torch.tensor([[False, False, False], [True, False, True], [False, False, True]])
    terminated = torch.tensor([[False, False, False], [False, False, False], [False, True, False]])

    def __init__(self):
        self.s = 0

    def step(self, actions):
        s, self.s = self.s, self.s + 1
        obs = {"flat": torch.full((3, 2), float(s + 1))}
        info = {"final_obs": {"flat": torch.arange(6.0).view(3, 2) + 10 * (s + 1)}}
        return obs, torch.full((3,), 1.0 + s), self.terminated[s], self.truncated[s], info


def test_rollout_bootstraps_each_truncated_env_on_the_value_of_its_own_final_observation():
    """collect_rollout values all final observations in one forward at the end of the rollout:
    each truncated row gets gamma * V(its final observation), every other row its env reward."""
    torch.manual_seed(0)
    gamma, env = 0.5, _TruncatingEnv()
    policy, value_norm = pg.MLPPolicy(2, 1), ppo.ValueNorm()
    value_norm.update(torch.tensor([3.0, -1.0, 5.0]))                   # denormalising is not the identity
    obs = {"flat": torch.zeros(3, 2)}
    rollout = ppo.Rollout(obs, 3, 1, torch.device("cpu"))
    ppo.collect_rollout(env, policy, value_norm, obs, rollout, gamma, {"length": [], "success": []})
    expected = torch.tensor([[1.0] * 3, [2.0] * 3, [3.0] * 3])
    with torch.no_grad():
        for s, e in env.truncated.nonzero().tolist():
            final = torch.arange(6.0).view(3, 2)[e:e + 1] + 10 * (s + 1)
            expected[s, e] += gamma * value_norm.denormalize(policy({"flat": final})[2])[0]
    torch.testing.assert_close(rollout.reward, expected)
    assert torch.equal(rollout.env_reward, torch.tensor([[1.0] * 3, [2.0] * 3, [3.0] * 3]))
    assert torch.equal(rollout.done, (env.truncated | env.terminated).float())


# ---- two gloo ranks ----

def _synthetic_rollout(env, S, seed):
    """A rollout of S steps of env's batch with random observations, actions and rewards."""
    g = torch.Generator().manual_seed(seed)
    obs = env.reset()
    rollout = ppo.Rollout(obs, S, env.num_actions, torch.device("cpu"))
    for k, v in rollout.obs.items():
        v.copy_(torch.rand(v.shape, generator=g) < 0.1 if v.dtype == torch.bool else torch.randn(v.shape, generator=g))
    for t in (rollout.action, rollout.reward, rollout.value, rollout.logp):
        t.copy_(torch.randn(t.shape, generator=g))
    rollout.action.mul_(0.05)
    rollout.done.copy_((torch.rand(rollout.done.shape, generator=g) < 0.05).float())
    return rollout


def _rows(rollout, rows):
    """The envs `rows` of a rollout (a rank's share)."""
    part = ppo.Rollout({k: v[0, rows] for k, v in rollout.obs.items()}, rollout.action.shape[0],
                       rollout.action.shape[-1], torch.device("cpu"))
    for name in ("action", "logp", "value", "reward", "env_reward", "done"):
        getattr(part, name).copy_(getattr(rollout, name)[:, rows])
    for k, v in part.obs.items():
        v.copy_(rollout.obs[k][:, rows])
    return part


def _updates(rows, envs, S, iterations, out):
    """PhysGraph updates on rows of one synthetic rollout (each rank its share); saves the result."""
    torch.set_num_threads(1)
    env = envlib.Env("spread_bread", "artimano", num_envs=envs, seed=0)
    rollout = _rows(_synthetic_rollout(env, S, seed=3), rows)
    n = rollout.reward.numel()
    args = ppo.Args(minibatch=n, epochs=2, steps=10 ** 6, minutes=0, precision="fp32")  # fp32: pooling to float tolerance
    torch.manual_seed(0)
    policy, value_norm, optimizer = ppo.make_learner(args, env)
    state = ppo.fresh_state(args)
    policy.update_normalizer(rollout.flat(), ppo.all_sum_)
    with torch.no_grad():  # the rollout as this policy would have collected it
        mean, log_std, value = policy(rollout.flat())
        rollout.action.copy_((mean + log_std.exp() * rollout.action.flatten(0, 1) / 0.05).view_as(rollout.action))
        rollout.logp.copy_(ppo.gaussian_log_prob(mean, log_std, rollout.action.flatten(0, 1)).view_as(rollout.logp))
        rollout.value.copy_(value.view_as(rollout.value))
    for _ in range(iterations):
        advantages, returns = ppo.compute_gae(rollout.reward, value_norm.denormalize(rollout.value), rollout.done,
                                              torch.zeros(rollout.reward.shape[1]), args.gamma, args.gae_lambda)
        ppo.ppo_update(policy, optimizer, value_norm, rollout, advantages, returns, args, state)
    torch.save({"policy": policy.state_dict(), "value_norm": value_norm.state_dict(), "lr": state["lr"]}, out)


def _rank_main(rank, world, port, envs, S, iterations, folder):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank),
                      LOCAL_RANK=str(rank))
    torch.distributed.init_process_group("gloo")
    share = envs // world
    _updates(slice(rank * share, (rank + 1) * share), envs, S, iterations, os.path.join(folder, f"rank{rank}.pt"))
    torch.distributed.destroy_process_group()


@pytest.mark.slow
def test_two_gloo_ranks_update_as_one_process_on_the_pooled_data(tmp_path):
    """One update from a rollout split across 2 ranks (gloo, CPU) gives the parameters and
    normaliser statistics of one process on all of it, to float tolerance; after three updates
    the two ranks hold identical parameters."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    envs, S = 8, 4
    _updates(slice(None), envs, S, 1, str(tmp_path / "single.pt"))
    torch.multiprocessing.spawn(_rank_main, args=(2, port, envs, S, 1, str(tmp_path)), nprocs=2)
    single, ranks = torch.load(tmp_path / "single.pt"), [torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1)]
    for key in ("policy", "value_norm"):
        for name, value in single[key].items():
            if value.is_floating_point():
                assert torch.allclose(ranks[0][key][name].to(value.dtype), value, atol=2e-5, rtol=1e-4), name
    assert ranks[0]["lr"] == single["lr"]
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    torch.multiprocessing.spawn(_rank_main, args=(2, port, envs, S, 3, str(tmp_path)), nprocs=2)
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1)]
    for name, value in ranks[0]["policy"].items():
        assert torch.equal(value, ranks[1]["policy"][name]), name


# ---- training runs ----

@pytest.mark.slow
def test_two_iterations_write_csv_and_checkpoint(tiny_run):
    with open(os.path.join(tiny_run, "progress.csv")) as f:
        rows = list(csv.DictReader(f))
    assert [int(r["env_steps"]) for r in rows] == [32, 64]
    assert all(float(r["steps_per_s"]) > 0 for r in rows)
    ckpt = torch.load(os.path.join(tiny_run, "checkpoint.pt"), weights_only=False)
    assert ckpt["state"]["env_steps"] == 64 and ckpt["state"]["iteration"] == 2 and ckpt["state"]["seconds"] > 0
    assert {"policy", "value_norm", "optimizer", "rng", "args", "meta"} <= set(ckpt)
    assert "flat_norm.mean" in ckpt["policy"] and ckpt["policy"]["flat_norm.count"] > 0  # normaliser saved
    assert not any(f.endswith(".tmp") for f in os.listdir(tiny_run))  # written atomically


@pytest.mark.parametrize("policy", ppo.POLICIES)
def test_every_policy_trains_on_release_tokens_its_first_ratios_are_one_and_the_layout_is_checked(tmp_path, policy, capfd):
    """One 3-iteration run per policy on the `release` layout (the MLP on the same features
    flattened). The update sees the observation statistics its rollout was collected under: before
    its first gradient step the new and old log-probabilities agree to float precision (with std
    0.05 the old bug, statistics updated in between, gave ratios off by far more). The layout is
    kept in the checkpoint, --eval reads it, and a checkpoint of one layout is refused for the
    other in one line."""
    out = str(tmp_path / policy)
    assert ppo.main(TINY + ["--policy", policy, "--tokens", "release", "--steps", "96", "--no-eval", "--out", out]) == 0
    with open(os.path.join(out, "progress.csv")) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 and all(float(r["first_ratio_dev"]) < 1e-4 for r in rows)
    ckpt = torch.load(os.path.join(out, "checkpoint.pt"), weights_only=False)
    assert ckpt["args"]["tokens"] == "release" and ckpt["meta"]["tokens"] == "release"
    policy_net, saved, env = evaltool.load_for_eval(os.path.join(out, "checkpoint.pt"), ppo.Args())
    assert saved.tokens == "release" and env.tokens == "release"
    mean, log_std, value = policy_net(env.reset())
    assert mean.shape == (1, env.num_actions) and torch.isfinite(mean).all() and torch.isfinite(value).all()
    if policy == "mlp":
        assert env.flat_dim == envlib.Env("spread_bread", num_envs=1, tokens="current").flat_dim - 2 * (env.num_links - 4 * len(env.fingers))
    capfd.readouterr()
    assert evaltool.main(["--eval", os.path.join(out, "checkpoint.pt"), "--tokens", "current", "--eval-episodes", "1"]) == 2
    assert "is for tokens 'release', not 'current'" in capfd.readouterr().err


def test_layers_and_prior_scale_reach_the_policy_and_its_checkpoint(tmp_path):
    """--layers sets the transformer depth, --prior-scale multiplies the four initial priors;
    both are kept in the run's args, so --eval rebuilds the same model."""
    e = envlib.Env("spread_bread", num_envs=1)
    torch.manual_seed(0)
    policy = ppo.make_policy("physgraph", e, "cpu", layers=3, prior_scale=0.1)
    assert len(policy.blocks) == 3 and len(ppo.make_policy("physgraph", e, "cpu").blocks) == 2
    b = policy.bias
    assert b.alpha_serial.item() == pytest.approx(0.3) and b.alpha_synergy.item() == pytest.approx(0.3)
    assert torch.allclose(b.geometric_weight, torch.full_like(b.geometric_weight, 0.1))
    torch.manual_seed(0)
    tenth = ppo.make_policy("physgraph", e, "cpu", prior_scale=0.1).bias.edge_table
    torch.manual_seed(0)
    full = ppo.make_policy("physgraph", e, "cpu").bias.edge_table             # the same noise, the prior 2.0
    expected = torch.zeros_like(full)
    expected[:, pg.EDGE_CONTACT] = 2.0 - 0.2
    torch.testing.assert_close(full - tenth, expected)
    out = str(tmp_path / "run")
    assert ppo.main(TINY + ["--policy", "physgraph", "--layers", "3", "--prior-scale", "0.1", "--steps", "32",
                            "--no-eval", "--out", out]) == 0
    reloaded, saved, _ = evaltool.load_for_eval(os.path.join(out, "checkpoint.pt"), ppo.Args())
    assert (saved.layers, saved.prior_scale, len(reloaded.blocks)) == (3, 0.1, 3)
    assert reloaded.cfg.contact_edges and not saved.no_contact_bias


def test_no_contact_bias_withholds_only_the_contacts_from_the_bias(tmp_path):
    """--no-contact-bias (the ablation of the contact edge): the policy's output is the same
    whatever obs['contact'] says, and equal to the full policy's with no contacts; the other bias
    inputs still act; the flag is kept in the run's args, so --eval rebuilds the same model."""
    e = envlib.Env("spread_bread", num_envs=4, seed=0)
    torch.manual_seed(0)
    full = ppo.make_policy("physgraph", e, "cpu").eval()
    torch.manual_seed(0)
    ablated = ppo.make_policy("physgraph", e, "cpu", contact_bias=False).eval()
    N, obs = full.graph.num_nodes, e.reset()
    contacts = {**obs, "contact": torch.rand(4, N, N) < 0.3}
    none = {**obs, "contact": torch.zeros(4, N, N, dtype=torch.bool)}
    with torch.no_grad():
        torch.testing.assert_close(ablated(contacts)[0], ablated(none)[0], rtol=0, atol=0)
        torch.testing.assert_close(ablated(contacts)[0], full(none)[0], rtol=0, atol=0)
        assert not torch.equal(full(contacts)[0], full(none)[0])                      # the full one reads them
        moved = {**none, "pos": none["pos"] + 0.05 * torch.randn(none["pos"].shape)}
        assert not torch.equal(ablated(moved)[0], ablated(none)[0])                   # positions still act
    out = str(tmp_path / "run")
    assert ppo.main(TINY + ["--policy", "physgraph", "--no-contact-bias", "--steps", "32", "--no-eval",
                            "--out", out]) == 0
    reloaded, saved, _ = evaltool.load_for_eval(os.path.join(out, "checkpoint.pt"), ppo.Args())
    assert saved.no_contact_bias and not reloaded.cfg.contact_edges


@pytest.mark.slow
@pytest.mark.parametrize("policy", ppo.POLICIES)
def test_every_policy_trains_on_the_shape_layout_and_physgraph_evaluates(policy, tmp_path, capfd):
    out, evaluated = str(tmp_path / policy), policy == "physgraph"   # the evaluation is the same code for all three
    assert ppo.main(TINY + ["--policy", policy, "--tokens", "shape", "--steps", "32", "--no-report", "--out", out]
                    + ([] if evaluated else ["--no-eval"])) == 0
    ckpt = torch.load(os.path.join(out, "checkpoint.pt"), weights_only=False)
    assert ckpt["meta"]["tokens"] == "shape" and ckpt["meta"]["token_dim"][-1] == envlib.part_layout("shape")[1]
    assert ("| zero-action replay | frame 0 (perturbed) |" in capfd.readouterr().out) == evaluated


@pytest.mark.slow
def test_training_and_evaluation_run_on_a_reference_file(reference_file, tmp_path, capfd):
    out = str(tmp_path / "from_file")
    assert ppo.main(TINY + ["--steps", "32", "--task", reference_file, "--no-report", "--out", out]) == 0
    ckpt = torch.load(os.path.join(out, "checkpoint.pt"), weights_only=False)
    assert ckpt["meta"]["task"] == reference_file and ckpt["meta"]["node_names"][-2:] == ["spoon", "bread"]
    assert "| zero-action replay | frame 0 (perturbed) |" in capfd.readouterr().out


def test_run_folder_is_named_by_the_run_and_never_written_over(tmp_path, monkeypatch, capsys):
    """runs/<task>_<hand>_<policy>_s<seed>: another seed trains beside the first; the same run
    again is refused in one line naming --resume and --out, exit 2, nothing touched; --overwrite
    replaces it on purpose."""
    monkeypatch.chdir(tmp_path)
    argv = TINY + ["--steps", "32", "--no-eval"]
    assert ppo.main(argv) == 0 and ppo.main(argv + ["--seed", "1"]) == 0
    first, second = tmp_path / "runs" / "spread_bread_artimano_mlp_s0", tmp_path / "runs" / "spread_bread_artimano_mlp_s1"
    assert (first / "checkpoint.pt").is_file() and (second / "checkpoint.pt").is_file()
    before = {f: (first / f).read_bytes() for f in ("checkpoint.pt", "progress.csv")}
    capsys.readouterr()
    assert ppo.main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and f"--resume {os.path.join('runs', first.name)}" in err and "--out" in err
    assert {f: (first / f).read_bytes() for f in before} == before            # nothing touched
    assert ppo.main(argv + ["--overwrite", "--steps", "64"]) == 0
    assert torch.load(first / "checkpoint.pt", weights_only=False)["state"]["env_steps"] == 64


# ---- checkpoints and resume ----

@pytest.mark.slow
def test_checkpoint_round_trip_gives_the_same_policy(tiny_run):
    args, _ = ppo.parse_args(["--eval", os.path.join(tiny_run, "checkpoint.pt")])
    policy, saved, env = evaltool.load_for_eval(args.eval, args)
    again, _, _ = evaltool.load_for_eval(args.eval, args)
    obs = env.reset()
    for a, b in zip(policy(obs), again(obs)):
        assert torch.equal(a, b)
    ckpt = torch.load(args.eval, weights_only=False)
    assert torch.equal(policy.flat_norm.mean, ckpt["policy"]["flat_norm.mean"])


@pytest.mark.parametrize("policy", ["physgraph", "mlp"])
def test_resume_with_no_steps_left_restores_every_state_exactly(policy, tmp_path):
    out = str(tmp_path / "run")
    args = TINY + ["--policy", policy, "--steps", "64", "--no-eval", "--out", out, "--checkpoint-every", "5"]
    assert ppo.main(args) == 0
    saved = torch.load(os.path.join(out, "checkpoint.pt"), weights_only=False)
    result = ppo.train(ppo.Args(**{**saved["args"], "resume": out, "steps": 64}))
    again = torch.load(result["checkpoint"], weights_only=False)
    for key in ("policy", "value_norm"):
        assert saved[key].keys() == again[key].keys()
        assert all(torch.equal(saved[key][k], again[key][k]) for k in saved[key])
    assert len(saved["optimizer"]["state"]) == len(again["optimizer"]["state"]) > 0
    for a, b in zip(saved["optimizer"]["state"].values(), again["optimizer"]["state"].values()):
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert saved["optimizer"]["param_groups"] == again["optimizer"]["param_groups"]
    assert torch.equal(saved["rng"]["torch"], again["rng"]["torch"])
    assert all(saved["rng"][k] == again["rng"][k] for k in ("env", "env_start", "env_frame0"))
    assert saved["state"] == again["state"] == result["state"]
    # the in-memory policy is the one reloaded from the checkpoint (eval uses the reloaded one)
    eval_args, _ = ppo.parse_args(["--eval", result["checkpoint"]])
    reloaded, _, env = evaltool.load_for_eval(eval_args.eval, eval_args)
    obs = env.reset()
    for a, b in zip(result["policy"].eval()(obs), reloaded(obs)):
        assert torch.equal(a, b)


@pytest.mark.slow
def test_resume_continues_the_count_budget_and_csv(tiny_run, tmp_path):
    """A resumed run goes on counting steps and seconds, and logs each iteration once: the rows
    written after its checkpoint (a run killed between checkpoints) are dropped and made again."""
    run = str(tmp_path / "copy")
    shutil.copytree(tiny_run, run)
    first = torch.load(os.path.join(run, "checkpoint.pt"), weights_only=False)["state"]
    with open(os.path.join(run, "progress.csv"), "a", newline="") as f:   # an iteration lost with a kill
        csv.DictWriter(f, ppo.COLUMNS).writerow({**{c: 0 for c in ppo.COLUMNS}, "iteration": 3, "env_steps": 96,
                                                 "seconds": -3})
    assert ppo.main(["--resume", run, "--steps", "96", "--no-eval"]) == 0
    state = torch.load(os.path.join(run, "checkpoint.pt"), weights_only=False)["state"]
    assert state["env_steps"] == 96 and state["iteration"] == 3 and state["seconds"] > first["seconds"]
    with open(os.path.join(run, "progress.csv")) as f:
        rows = list(csv.DictReader(f))
    assert [int(r["env_steps"]) for r in rows] == [32, 64, 96] and float(rows[2]["seconds"]) > 0   # made again
    assert float(rows[-1]["seconds"]) == pytest.approx(state["seconds"])   # minutes counted over the whole run


def test_ctrl_c_writes_the_checkpoint_and_resume_continues(tmp_path, monkeypatch, capsys):
    """Ctrl-C in the middle of training (here: in the third rollout) writes the checkpoint of the
    iterations that finished; --resume goes on from it to the budget."""
    out = str(tmp_path / "run")
    calls = {"n": 0}
    real = ppo.collect_rollout

    def interrupted_in_the_third(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(*a, **k)
    monkeypatch.setattr(ppo, "collect_rollout", interrupted_in_the_third)
    args = ppo.parse_args(TINY + ["--steps", "128", "--checkpoint-every", "10", "--no-eval", "--out", out])[0]
    assert ppo.train(args)["checkpoint"] is None
    assert "interrupted: checkpoint written" in capsys.readouterr().out
    assert torch.load(os.path.join(out, "checkpoint.pt"), weights_only=False)["state"]["iteration"] == 2
    monkeypatch.setattr(ppo, "collect_rollout", real)
    assert ppo.main(["--resume", out]) == 0
    with open(os.path.join(out, "progress.csv")) as f:
        assert [int(r["iteration"]) for r in csv.DictReader(f)] == [1, 2, 3, 4]


@pytest.mark.slow
def test_checkpoint_for_another_policy_graph_or_hand_is_refused(tiny_run, tmp_path, capfd):
    """A checkpoint of another policy or node structure (--eval) or of another hand (--resume):
    exit code 2 and one line naming what differs, not a shape mismatch traceback."""
    path = os.path.join(tiny_run, "checkpoint.pt")
    assert evaltool.main(["--eval", path, "--policy", "physgraph"]) == 2
    err = capfd.readouterr().err.strip()
    assert "is for policy 'mlp', not 'physgraph'" in err and len(err.splitlines()) == 1
    ckpt = torch.load(path, weights_only=False)
    other_graph = dict(ckpt, meta={**ckpt["meta"], "node_names": ckpt["meta"]["node_names"][:-1]})
    torch.save(other_graph, tmp_path / "graph.pt")
    assert evaltool.main(["--eval", str(tmp_path / "graph.pt")]) == 2
    assert "has another node structure (hand links, token or action sizes) than task spread_bread" in capfd.readouterr().err
    run = tmp_path / "other_task"
    run.mkdir()
    torch.save(dict(ckpt, meta={**ckpt["meta"], "hand": "shadow"}), run / "checkpoint.pt")
    assert ppo.main(["--resume", str(run)]) == 2
    assert "is for hand 'shadow', not 'artimano'" in capfd.readouterr().err


# ---- command line and bad input ----

HELP_COMMANDS = ([["ppo.py"], ["bench.py"]] + [["bench.py", what] for what in ("env", "params", "policy", "train", "bias",
                                                                                 "all", "table")]
                 + [["-m", "tools.report"], ["-m", "tools.rollout"]])
HELP_SCRIPT = """
import contextlib, io, json, runpy, sys
for command in json.loads(sys.argv[1]):
    out, err, code = io.StringIO(), io.StringIO(), None
    module = command[1] if command[0] == "-m" else None
    sys.argv = [module or command[0], *command[2 if module else 1:], "--help"]
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            if module:
                runpy.run_module(module, run_name="__main__", alter_sys=True)
            else:
                runpy.run_path(command[0], run_name="__main__")
        except SystemExit as exc:
            code = exc.code
    print(json.dumps([command, code, out.getvalue()[:6], err.getvalue()]))
"""


@pytest.mark.slow
def test_help_prints_and_exits_0():
    """--help of ppo.py, bench.py, each bench.py subcommand and the tools: its usage on stdout, exit 0.
    Each runs as `python X --help` would (runpy, as __main__), all in one fresh process."""
    done = subprocess.run([sys.executable, "-c", HELP_SCRIPT, json.dumps(HELP_COMMANDS)], capture_output=True,
                          text=True, timeout=300, cwd=os.path.dirname(os.path.abspath(__file__)))
    assert done.returncode == 0, done.stderr
    results = [json.loads(line) for line in done.stdout.splitlines()]
    assert [r[0] for r in results] == HELP_COMMANDS
    for command, code, start, err in results:
        assert code == 0 and start == "usage:" and not err, (command, code, start, err)


def test_command_line_exit_code():
    result = subprocess.run([sys.executable, "ppo.py", "--task", "nope"], capture_output=True, text=True,
                            cwd=os.path.dirname(os.path.abspath(ppo.__file__)))
    assert result.returncode == 2 and "valid tasks" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize("argv, message", [
    (["--task", "juggle"], "unknown task 'juggle'; valid tasks: brush_whiteboard,"),
    (["--task", "/nonexistent/ref.npz"], "reference file not found: /nonexistent/ref.npz"),
    (["--hand", "robotiq"], "argument --hand: invalid choice: 'robotiq' (choose from 'artimano',"),
    (["--policy", "lstm"], "argument --policy: invalid choice: 'lstm' (choose from 'physgraph', 'nobias', 'mlp')"),
    (["--precision", "fp16"], "argument --precision: invalid choice: 'fp16' (choose from 'auto', 'bf16', 'fp32')"),
    (["--eval", "/nonexistent/checkpoint.pt"], "checkpoint not found: /nonexistent/checkpoint.pt"),
    (["--envs", "many"], "argument --envs: invalid int value: 'many'"),
    (["--bogus"], "unrecognized arguments: --bogus"),
    (["--steps", "0", "--minutes", "0"], "--steps and --minutes are both 0"),
    (["--envs", "4", "--horizon", "8", "--minibatch", "64"], "--minibatch must be at most --envs x --horizon = 32"),
    (["--lr", "0.01"], "--lr must be at most --lr-max = 0.001; got 0.01"),
    (["--device", "cuda", "--precision", "bf16"], "--precision bf16 is PhysGraph's CPU autocast path"),
])
def test_bad_input_exits_2_with_one_line(argv, message, capfd):
    assert ppo.main(argv) == 2
    err = capfd.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


NUMERIC_FLAGS = {f.name: f.metadata["range"] for f in dataclasses.fields(ppo.Args) if f.metadata["range"][0] is not None}


@pytest.mark.parametrize("flag", sorted(NUMERIC_FLAGS))
def test_every_numeric_flag_out_of_range_exits_2_and_writes_nothing(flag, tmp_path, capsys):
    low, high = NUMERIC_FLAGS[flag]
    bad = high * 2 + 1 if high is not None and flag != "minutes" else low - 1
    if flag == "log_std_init":
        bad = high + 1
    value = str(int(bad)) if isinstance(getattr(ppo.Args, flag), int) else str(float(bad))
    out = tmp_path / "run"
    option = "--" + flag.replace("_", "-")
    assert ppo.main([option, value, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: argument {option}: must be") and len(err.splitlines()) == 1
    assert not out.exists()
    assert ppo.main([option, "nan" if value.count(".") else "1.5", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    expected = f"argument {option}: must be" if value.count(".") else "invalid int value: '1.5'"
    assert expected in err and len(err.splitlines()) == 1
    assert not out.exists()


def test_readme_flag_table_lists_every_flag_with_its_default():
    """The README's command-line table and Args (the one description of each flag) agree."""
    readme = open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "docs", "training.md")).read()
    rows = {}
    for line in readme.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| `--") and len(cells) >= 3:
            names = [n.strip(" `").split(" ")[0] for n in cells[0].split(",")]
            defaults = [d.strip(" `") for d in cells[1].split(",")] if cells[1] else [""] * len(names)
            rows.update(zip(names, defaults if len(defaults) == len(names) else [cells[1]] * len(names)))
    for f in dataclasses.fields(ppo.Args):
        name = "--" + f.name.replace("_", "-")
        assert name in rows, f"{name} is missing from the README's flag table"
        if isinstance(f.default, bool) or f.default == "":
            continue
        assert type(f.default)(rows[name]) == f.default, f"README gives {name} the default {rows[name]}, Args {f.default}"


def test_task_listing_names_tools_objects_and_zero_shot_pairs(capsys):
    assert ppo.main(["--list-tasks"]) == 0
    out = capsys.readouterr().out
    for name in ("cut_bread", "scoop_bowl", "pour_mug", "brush_whiteboard", "shear_paper", "spread_bread",
                 "cut_apple", "shear_card", "pour_cup"):
        task = tasks.get(name)
        row = next(line for line in out.splitlines() if line.startswith(name + " "))
        assert task.tool_name in row and task.object_name in row and f"{task.duration:.1f}s" in row
    pairs = {n: tasks.get(n).zero_shot_of for n in tasks.names() if tasks.get(n).zero_shot_of}
    assert pairs == {"cut_apple": "cut_bread", "shear_card": "shear_paper", "pour_cup": "pour_mug"}


# ---- precision flags ----

def test_precision_flag_reaches_the_policy_and_its_evaluation(tmp_path, capfd):
    """--precision sets PhysGraph's autocast; the checkpoint's evaluation runs in the run's precision;
    a checkpoint of an older version is refused in one line."""
    for precision in ("bf16", "fp32"):
        out = str(tmp_path / precision)
        assert ppo.main(TINY + ["--policy", "nobias", "--precision", precision, "--steps", "32", "--no-eval",
                                "--out", out]) == 0
        args, _ = ppo.parse_args(["--eval", os.path.join(out, "checkpoint.pt")])
        policy, saved, env = evaltool.load_for_eval(args.eval, args)
        assert saved.precision == precision and policy.cfg.bf16 == (precision == "bf16")
        assert ppo.make_learner(saved, env)[0].cfg.bf16 == (precision == "bf16")   # what training builds
    # a checkpoint of an older version (no provenance, no token layout) is refused in one line
    path = os.path.join(out, "checkpoint.pt")
    ckpt = torch.load(path, weights_only=False)
    del ckpt["provenance"], ckpt["args"]["tokens"]
    torch.save(ckpt, path)
    capfd.readouterr()
    assert evaltool.main(["--eval", path]) == 2
    err = capfd.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "older ones are not read" in err


@pytest.mark.slow
@pytest.mark.parametrize("native", [False, True])
def test_precision_auto_follows_the_hardware_and_an_explicit_flag_wins(tmp_path, monkeypatch, native):
    """auto is bf16 where torch reports AVX512-BF16 or AMX, else fp32 (also on CUDA: the bf16 path is CPU
    autocast); the run's first
    line, its checkpoint and its evaluation.json say which ran and why; --precision X still wins over it."""
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: native)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False)
    assert ppo.Args().precision == "auto" and ppo.resolve_precision("auto")[0] == ("bf16" if native else "fp32")
    assert ppo.resolve_precision("auto", "cuda")[0] == "fp32"
    other = "fp32" if native else "bf16"   # the explicit flag that differs from auto's choice
    for flag, want in (("auto", "bf16" if native else "fp32"), (other, other)):
        out = str(tmp_path / flag)
        printed = io.StringIO()
        evaluated = flag == "auto"   # the evaluation's provenance once: it is the run's (prov passed through)
        with contextlib.redirect_stdout(printed):
            assert ppo.main(TINY + ["--policy", "nobias", "--precision", flag, "--steps", "32", "--eval-episodes",
                                    "1", "--no-report", "--out", out] + ([] if evaluated else ["--no-eval"])) == 0
        first = printed.getvalue().splitlines()[0]
        why = ("runs bf16 natively" if native else "has no native bf16") if flag == "auto" else f"--precision {flag}"
        assert f"precision {want} (" in first and why in first, first
        ckpt = torch.load(os.path.join(out, "checkpoint.pt"), weights_only=False)
        evaluation = json.loads(open(os.path.join(out, "evaluation.json")).read()) if evaluated else None
        for prov in (ckpt["provenance"], *([evaluation["provenance"]] if evaluated else [])):
            assert prov["precision"] == want and why in prov["precision_why"] and prov["native_bf16"] == native
            assert prov["torch"] == torch.__version__ and prov["mujoco"] == mujoco.__version__
            assert prov["numpy"] == np.__version__ and prov["cpu"] and prov["commit"]
        assert ckpt["args"]["precision"] == want          # what ran, not 'auto'
        assert evaltool.load_for_eval(os.path.join(out, "checkpoint.pt"), ppo.Args())[0].cfg.bf16 == (want == "bf16")
        if evaluated:
            assert ppo.provenance_line(evaluation["provenance"]) in open(os.path.join(out, "evaluation.md")).read()


# ---- the import graph and function lengths ----

def _project_imports():
    """{unit: set of units it imports}, read with ast from every .py file, imports inside functions
    included. Units: env, physgraph, ppo, bench, and every module of tasks/, hands/ and tools/
    (a package's __init__.py is the unit named by the package: `tasks`)."""
    root = os.path.dirname(os.path.abspath(__file__))
    packages = ("tasks", "hands", "tools")
    submodules = {f"{p}.{f[:-3]}" for p in packages for f in os.listdir(os.path.join(root, p))
                  if f.endswith(".py") and f != "__init__.py"}

    def unit(module):
        top, _, rest = module.partition(".")
        if top in packages:
            return f"{top}.{rest.split('.')[0]}" if f"{top}.{rest.split('.')[0]}" in submodules else top
        return top if top in ("env", "physgraph", "ppo", "bench") else None
    graph = {}
    for folder in ("", "tasks", "hands", "tools"):
        for name in sorted(os.listdir(os.path.join(root, folder))):
            if not name.endswith(".py") or name.startswith("test_"):
                continue
            module = ".".join(filter(None, [folder, name[:-3]])).replace(".__init__", "")
            me = module
            deps = graph.setdefault(me, set())
            for node in ast.walk(ast.parse(open(os.path.join(root, folder, name)).read())):
                if isinstance(node, ast.Import):
                    found = [unit(a.name) for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    found = [unit(node.module)] + ([unit(f"{node.module}.{a.name}") for a in node.names]
                                                   if node.module in packages else [])
                else:
                    continue
                deps.update(d for d in found if d and d != me)
    return graph


def test_the_three_modules_import_no_tooling_and_no_import_forms_a_cycle():
    """physgraph.py, env.py and ppo.py import nothing from bench.py or tools/; physgraph.py imports no
    other project file; and the project's imports form no cycle (DESIGN: dependencies run one way)."""
    graph = _project_imports()
    for core in ("physgraph", "env", "ppo"):
        assert not {d for d in graph[core] if d == "bench" or d.startswith("tools")}, (core, graph[core])
    assert graph["physgraph"] == set()
    tooling = {u for u in graph if u.startswith("tools") or u == "bench"}
    for u in set(graph) - tooling:
        assert not graph[u] & tooling, (u, graph[u] & tooling)
    state = {}

    def visit(u, path):
        state[u] = "open"
        for d in graph.get(u, ()):
            assert state.get(d) != "open", f"import cycle: {' -> '.join(path + [u, d])}"
            if d not in state:
                visit(d, path + [u])
        state[u] = "done"
    for u in graph:
        if u not in state:
            visit(u, [])


def test_no_function_of_the_three_modules_is_over_60_lines():
    """physgraph.py, env.py and ppo.py read top to bottom: every function and method fits a screen."""
    root = os.path.dirname(os.path.abspath(__file__))
    for name in ("physgraph.py", "env.py", "ppo.py"):
        for node in ast.walk(ast.parse(open(os.path.join(root, name)).read())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                assert node.end_lineno - node.lineno + 1 <= 60, f"{name}: {node.name} is {node.end_lineno - node.lineno + 1} lines"


# ---- training beats its controls ----

@pytest.mark.slow
def test_physgraph_training_beats_its_untrained_control_and_the_noisy_replay(tmp_path):
    """The default PhysGraph policy, 16,384 env steps of PPO (about half a minute) on cut_bread, whose
    reference replay holds the knife but loses it under the training's action noise. Against a
    control (the run's own initial weights with its trained observation normaliser: what the run
    learnt is in its weights, not in its input statistics) and the noisy replay, over 32 random
    starts with sampled actions, the trained policy's SR and episode return (the env's own reward,
    no bootstrapped values) are higher. Measured (seed 0, evaluation seed 1234): SR trained 0.69,
    control 0.09, noisy replay 0.09; return 1957 against 540 and 570. Margins: SR 0.25, return 1.3x."""
    args = ppo.parse_args(["--task", "cut_bread", "--reference", "clean", "--envs", "64", "--steps", "16384",
                           "--minutes", "0", "--no-eval", "--out", str(tmp_path / "trained")])[0]
    trained = ppo.train(args)
    assert trained["state"]["env_steps"] == 16384
    policy = trained["policy"].eval()
    torch.manual_seed(args.seed)   # as setup_run before make_learner: the run's initial weights
    control = ppo.make_policy(args.policy, ppo.open_env(args, num_envs=1), **ppo.policy_options(args))
    control.load_state_dict({**policy.state_dict(), **dict(control.named_parameters())})
    assert control.token_norm.count > 0 and torch.equal(control.token_norm.mean, policy.token_norm.mean)
    assert not torch.equal(control.log_std, policy.log_std)           # the weights are the untrained ones
    result = {name: evaltool.evaluate(p.eval(), ppo.Args(task="cut_bread", reference="clean"), episodes=32,
                                      random_start=True, sample=True)
              for name, p in (("trained", policy), ("control", control),
                              ("noisy replay", evaltool.ReplayPolicy(policy.log_std)))}
    for floor in ("control", "noisy replay"):
        assert result["trained"]["success"] >= result[floor]["success"] + 0.25, result
        assert result["trained"]["return"] >= 1.3 * result[floor]["return"], result
    with open(tmp_path / "trained" / "progress.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8 and all(float(r["first_ratio_dev"]) < 1e-4 for r in rows)


# ==============================================================================================
# The tooling: tools/ (evaluation, zero-shot, replay, drawing, table, stats, report, play) and bench.py
# ==============================================================================================

# ---- tools/evaluate.py: the evaluation table and the curve checks after training ----

@pytest.mark.slow
def test_eval_prints_the_table(tiny_run, capfd):
    """ppo.py --eval runs tools.evaluate in a process of its own (the other tests call tools.evaluate's main)."""
    assert ppo.main(["--eval", os.path.join(tiny_run, "checkpoint.pt"), "--eval-episodes", "2"]) == 0
    out = capfd.readouterr().out
    assert "| actions | start | SR |" in out
    for row in ("| mlp, mean | frame 0 (perturbed) |", "| mlp, mean | random |", "| zero-action replay | frame 0 (perturbed) |",
                "| zero-action replay | random |", "| mlp, sampled | random |", "| replay + the same noise | random |"):
        assert row in out


@pytest.mark.slow
def test_curve_checks_at_the_budget_quarters_leave_training_unchanged(tmp_path):
    """Training saves the weights at 1/4, 1/2, 3/4 of the budget; after training tools/evaluate.py
    writes curve.csv (SR from perturbed frame 0 of each, and of the final checkpoint); the same run
    without the checks writes the same progress.csv (but its clock) and weights. A resumed run drops
    the snapshots its checkpoint does not hold; a folder trained again on purpose drops the former run's."""
    runs = {}
    for episodes in ("0", "2"):   # with 2: the fixed-seed run of GOLDEN_CURVE_E_T and GOLDEN_EVALUATION (below)
        out = str(tmp_path / f"curve{episodes}")
        assert ppo.main(TINY + ["--policy", "nobias", "--task", "cut_bread", "--steps", "96", "--curve-episodes", episodes,
                                "--no-report", "--threads", "1", "--physics-threads", "1", "--out", out]) == 0
        with open(os.path.join(out, "progress.csv")) as f:
            rows = [{k: v for k, v in r.items() if k not in ("steps_per_s", "seconds")} for r in csv.DictReader(f)]
        runs[episodes] = (rows, torch.load(os.path.join(out, "checkpoint.pt"), weights_only=False)["policy"], out)
    assert runs["0"][0] == runs["2"][0] and len(runs["0"][0]) == 3
    assert all(torch.equal(runs["0"][1][k], runs["2"][1][k]) for k in runs["0"][1])
    assert not os.path.exists(os.path.join(runs["0"][2], "curve.csv"))
    assert not any(f.startswith("snapshot") for f in os.listdir(runs["0"][2]))
    run = runs["2"][2]
    assert sorted(f for f in os.listdir(run) if f.startswith("snapshot")) == [f"snapshot_{k}of4.pt" for k in (1, 2, 3)]
    with open(os.path.join(run, "curve.csv")) as f:
        curve = list(csv.DictReader(f))
    # 32 env steps per iteration: 1/4 (24 steps) is passed at 32, 2/4 (48) at 64, 3/4 and 4/4 at 96
    assert [(int(r["env_steps"]), float(r["budget_share"])) for r in curve] == [(32, 0.25), (64, 0.5), (96, 0.75), (96, 1.0)]
    assert all(0.0 <= float(r["success"]) <= 1.0 and r["episodes"] == "2" for r in curve)
    assert [float(r["E_t"]) for r in curve] == pytest.approx(GOLDEN_CURVE_E_T, rel=GOLDEN_REL)
    rows = json.load(open(os.path.join(run, "evaluation.json")))["rows"]
    assert [(r["actions"], r["policy"], r["start"], r["success"]) for r in rows] == [g[:4] for g in GOLDEN_EVALUATION]
    assert [e for r in rows for e in (r["E_t"], r["E_j"])] == pytest.approx([e for g in GOLDEN_EVALUATION for e in g[4:]],
                                                                           rel=GOLDEN_REL)
    ckpt = torch.load(os.path.join(run, "checkpoint.pt"), weights_only=False)
    ckpt["state"]["curve_points"] = 1                               # as if killed after the first quarter
    torch.save(ckpt, os.path.join(run, "checkpoint.pt"))
    assert ppo.main(["--resume", run, "--no-eval"]) == 0            # nothing left to train
    assert sorted(f for f in os.listdir(run) if f.startswith("snapshot")) == ["snapshot_1of4.pt"]
    assert ppo.main(TINY + ["--policy", "nobias", "--steps", "96", "--no-eval", "--overwrite", "--out", run]) == 0
    assert not any(os.path.exists(os.path.join(run, f)) for f in ("curve.csv", "evaluation.json", "snapshot_1of4.pt"))


# curve.csv and evaluation.json of a fixed-seed run as the in-loop checks of ppo.py at bec4df9 printed them
# (`ppo.py --envs 4 --horizon 8 --minibatch 16 --epochs 1 --eval-episodes 2 --checkpoint-every 1 --policy nobias
#  --task cut_bread --steps 96 --curve-episodes 2 --no-report --threads 1 --physics-threads 1`) on an
# AVX2 CPU. SR must be equal; E_t and E_j within GOLDEN_REL (relative), because torch's and numpy's
# kernels sum in another order elsewhere: on an AVX-512 EPYC the policy's errors differ by up to 6e-4
# relative after training, the replay's by 1e-14, while another training seed (`--seed 1`) moves the
# final policy's E_t by 1 to 25 %.
GOLDEN_REL = 3e-3
GOLDEN_CURVE_E_T = [0.4600997429372292, 0.45719545963620223, 0.4583331664311441, 0.4583331664311441]

GOLDEN_EVALUATION = [  # (actions, policy, start, SR, E_t, E_j)
    ("mean", "policy", "frame0", 0.0, 0.4583331664311441, 0.4369594488551676),
    ("mean", "policy", "random", 1.0, 0.2664214508768475, 0.1491587004096667),
    ("mean", "replay", "frame0", 0.0, 0.46563769781041586, 0.4380040946144781),
    ("mean", "replay", "random", 1.0, 0.2712650412488769, 0.1398920080979091),
    ("sampled", "policy", "frame0", 0.0, 0.5696481715956032, 0.45436445318255475),
    ("sampled", "policy", "random", 1.0, 0.3107483774293578, 0.164205818511927),
    ("sampled", "replay", "frame0", 0.5, 0.6872678912258636, 0.45503881319958045),
    ("sampled", "replay", "random", 1.0, 0.3114340886800884, 0.1559354000857805)]


# ---- zero-shot evaluation ----

@pytest.mark.parametrize("variant", ["cut_apple", "shear_card", "pour_cup"])
def test_zero_shot_variant_has_the_node_structure_of_its_training_task(variant):
    base = tasks.get(variant).zero_shot_of
    metas = [ppo.run_meta(ppo.Args(task=n), envlib.Env(n, "artimano", num_envs=1)) for n in (base, variant)]
    structure = [(m["node_names"][:-2], len(m["node_names"]), m["token_dim"], m["num_actions"], m["flat_dim"]) for m in metas]
    assert structure[0] == structure[1]
    assert tasks.get(base).tool_xml != tasks.get(variant).tool_xml  # another tool
    # The same motion: the tool's speed over the reference follows the training task's.
    times = np.arange(int(round(tasks.get(base).duration * tasks.FPS)) + 1) / tasks.FPS
    speed = [np.linalg.norm(np.diff(tasks.get(n).motion(times)["tool_pose"][:, :3], axis=0), axis=1) for n in (base, variant)]
    assert np.corrcoef(speed[0], speed[1])[0, 1] > 0.95


@pytest.mark.slow
def test_zero_shot_evaluation_of_a_checkpoint_on_another_task(tiny_run, capfd):
    path = os.path.join(tiny_run, "checkpoint.pt")
    assert evaltool.main(["--eval", path, "--task", "scoop_bowl", "--eval-episodes", "1"]) == 0
    out = capfd.readouterr().out
    assert "zero-shot: a policy trained on spread_bread, evaluated on scoop_bowl" in out
    assert "| zero-action replay | frame 0 (perturbed) |" in out
    # Without --task, the checkpoint's own task is used; with another hand's graph it is refused.
    args, explicit = ppo.parse_args(["--eval", path])
    ckpt = torch.load(path, weights_only=False)
    env = envlib.Env("scoop_bowl", "artimano", num_envs=1)
    with pytest.raises(ppo.UsageError, match="is for task 'spread_bread', not 'scoop_bowl'"):
        ppo.check_compatible(ckpt, ppo.Args(**{**ckpt["args"], "task": "scoop_bowl"}), env, path)
    fewer_links = dict(ckpt, meta={**ckpt["meta"], "node_names": ckpt["meta"]["node_names"][1:]})
    with pytest.raises(ppo.UsageError, match=r"has another node structure \(hand links, token or action sizes\) than task scoop_bowl"):
        ppo.check_compatible(fewer_links, ppo.Args(**{**ckpt["args"], "task": "scoop_bowl"}), env, path, other_task_ok=True)


# ---- the replay tool: tools/replay.py ----

def test_largest_tip_step_finds_the_one_frame_a_fingertip_jumps():
    """A reference whose second tip moves 3 mm per frame but 50 mm between frames 6 and 7 (a finger moved
    out of a part in one frame): that move, that tip, at frame 7's time; the jumps over TIP_JUMP counted,
    the first one's time."""
    K = 10
    tip_pos = np.zeros((K, 2, 3))
    tip_pos[:, 1, 0] = 0.003 * np.arange(K)
    tip_pos[7:, 1, 2] += 0.05
    steps = lambda frames: replay_tool.largest_tip_step({"tip_pos": frames}, ["rh_thumb", "lh_thumb"])
    step_mm, tip, at_s, jumps, first_s = steps(tip_pos)
    assert step_mm == pytest.approx(1000 * math.hypot(0.003, 0.05)) and tip == "lh_thumb"
    assert at_s == first_s == pytest.approx(7 / tasks.FPS) and jumps == 1
    tip_pos[2:, 0, 1] += 0.021                       # a smaller jump of the first tip, earlier
    assert steps(tip_pos)[1:] == ("lh_thumb", pytest.approx(7 / tasks.FPS), 2, pytest.approx(2 / tasks.FPS))
    assert steps(tip_pos[:7])[3:] == (1, pytest.approx(2 / tasks.FPS))
    assert steps(tip_pos[3:7])[3:] == (0, None)


@pytest.mark.slow
def test_replay_tool_reports_a_checkpoint_as_ppo_evaluates_it(tiny_run, capsys):
    """`python -m tools.replay --checkpoint`: the policy's and the replay's frame-0 success and E_t are
    those of ppo.evaluate on the same starts, on its own task and zero-shot on another; lengths are within
    the episode, causes only for ended ones."""
    path = os.path.join(tiny_run, "checkpoint.pt")
    report = replay_tool.checkpoint_report(path, episodes=4)
    policy, saved, env = evaltool.load_for_eval(path, ppo.Args(eval=path))
    for who, pol in (("policy", policy), ("replay", evaltool.ReplayPolicy(policy.log_std))):
        m = evaltool.evaluate(pol, saved, 4, random_start=False)
        assert report[who]["success_frame0_perturbed"] == m["success"]
        assert report[who]["E_t_cm"] == pytest.approx(m["E_t"], rel=1e-6)
        assert 0 < report[who]["mean_length_s"] <= env.num_frames / tasks.FPS
        assert sum(report[who]["failure_causes"].values()) >= round(4 * (1 - m["success"]))
    clip = evaltool.ClipShare(policy, env)                 # the inputs at the clip, over the same first episodes
    evaltool.evaluate(policy, saved, 4, random_start=False, observe=clip)
    assert report["policy"]["inputs_at_clip"] == pytest.approx(clip.share())
    assert report["policy"]["most_at_clip"] == clip.most() and "inputs_at_clip" not in report["replay"]
    assert replay_tool.main(["--checkpoint", path, "--episodes", "2"]) is None
    out = capsys.readouterr().out
    assert "success_frame0_perturbed" in out and re.search(r"inputs_at_clip +policy [0-9.]+ %  \|  replay -", out)
    zero_shot = replay_tool.checkpoint_report(path, episodes=2, task="scoop_bowl")  # a spread_bread policy
    _, scoop_args, _ = evaltool.load_for_eval(path, ppo.Args(eval=path, task="scoop_bowl"), ("task",))
    scoop = evaltool.evaluate(evaltool.ReplayPolicy(policy.log_std), scoop_args, 2, random_start=False)
    assert zero_shot["replay"]["E_t_cm"] == pytest.approx(scoop["E_t"], rel=1e-6)   # scoop_bowl's replay ...
    assert abs(zero_shot["replay"]["E_t_cm"] - report["replay"]["E_t_cm"]) > 1e-3      # ... not spread_bread's
    with pytest.raises(SystemExit) as exit_:
        replay_tool.main(["--checkpoint", os.path.join(tiny_run, "missing.pt")])
    assert exit_.value.code == 2 and "checkpoint not found" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        replay_tool.main([])
    assert exit_.value.code == 2 and "give a TASK, --checkpoint RUN/checkpoint.pt or --floors" in capsys.readouterr().err


# ---- drawing: tools/draw.py (SVG charts, PNG and APNG) ----

SVG = "{http://www.w3.org/2000/svg}"


def test_svg_line_chart_is_valid_xml_with_one_polyline_per_series():
    series = [{"label": "physgraph", "x": [0, 2048, 4096], "y": [0.1, float("nan"), 0.8],
               "band_low": [0.0, 0.2, 0.7], "band_high": [0.2, 0.4, 0.9]},
              {"label": "nobias & <mlp>", "x": [0, 2048, 4096], "y": [0.0, 0.2, 0.5], "color": "#123456"},
              {"label": "one point", "x": [1000], "y": [0.4]}]
    root = ET.fromstring(draw.svg_line_chart("success rate", "env steps", "SR", series, width=400, height=300))
    assert root.tag == SVG + "svg" and root.get("width") == "400" and root.get("height") == "300"
    lines = root.findall(f".//{SVG}polyline")
    assert len(lines) == 3 and len(root.findall(f".//{SVG}polygon")) == 1      # one band
    assert len(lines[0].get("points").split()) == 2                           # the NaN point left out
    assert lines[1].get("stroke") == "#123456"
    assert "nobias & <mlp>" in [t.text for t in root.iter(SVG + "text")]      # escaped, then read back
    for line in lines:                                                        # every point inside the chart
        for point in line.get("points").split():
            x, y = map(float, point.split(","))
            assert 0 <= x <= 400 and 0 <= y <= 300
    empty = ET.fromstring(draw.svg_line_chart("empty", "x", "y", []))
    assert not empty.findall(f".//{SVG}polyline")
    panels = ET.fromstring(draw.svg_panels([draw.svg_line_chart("a", "x", "y", series[:1])] * 2, 480, 320))
    assert panels.get("width") == "960" and len(panels.findall(f".//{SVG}polyline")) == 2


def test_nice_ticks_are_round_and_cover_the_range():
    assert draw.nice_ticks(0, 229376) == [0, 50000, 100000, 150000, 200000, 250000]
    assert draw.nice_ticks(0.0, 1.0) == [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    assert draw.nice_ticks(-0.013, 0.27) == [-0.1, 0.0, 0.1, 0.2, 0.3]
    assert draw.nice_ticks(3.0, 3.0)[0] < 3.0 < draw.nice_ticks(3.0, 3.0)[-1]   # an empty range is widened
    assert [draw.tick_label(v) for v in (0.25, 40, 12000, 1500)] == ["0.25", "40", "12k", "1.5k"]


def _png_pixels(png):
    """(h, w, 3) uint8 of a PNG as draw.png_bytes writes it (RGB, 'Up' filter on every row)."""
    pos, idat = len(draw.PNG_SIGNATURE), b""
    while pos < len(png):
        length, kind = struct.unpack(">I4s", png[pos:pos + 8])
        data, pos = png[pos + 8:pos + 8 + length], pos + 12 + length
        if kind == b"IHDR":
            width, height = struct.unpack(">II", data[:8])
        elif kind == b"IDAT":
            idat += data
    rows = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(height, 1 + 3 * width)
    assert (rows[:, 0] == draw.PNG_FILTER_UP).all()
    return (np.cumsum(rows[:, 1:], 0, dtype=np.int64) % 256).astype(np.uint8).reshape(height, width, 3)


def _apng_frames(png):
    """The frames (F, h, w, 3) a viewer shows for an APNG as draw.apng_bytes writes it: every
    chunk's CRC and every sequence number checked, each frame's rectangle decoded and blended
    (source for the first, alpha over the last for the others)."""
    assert png.startswith(draw.PNG_SIGNATURE)
    pos, chunks = len(draw.PNG_SIGNATURE), []
    while pos < len(png):
        length, kind = struct.unpack(">I4s", png[pos:pos + 8])
        data, crc = png[pos + 8:pos + 8 + length], struct.unpack(">I", png[pos + 8 + length:pos + 12 + length])[0]
        assert crc == zlib.crc32(kind + data), kind
        chunks.append((kind, data))
        pos += 12 + length
    width, height, depth, colour = struct.unpack(">IIBB", chunks[0][1][:10])
    assert chunks[0][0] == b"IHDR" and (depth, colour) == (8, draw.PNG_COLOUR_RGBA) and chunks[-1][0] == b"IEND"
    count, plays = struct.unpack(">II", chunks[1][1])
    assert chunks[1][0] == b"acTL" and plays == 0
    canvas, frames, sequence = np.zeros((height, width, 3), np.int64), [], 0
    for kind, data in chunks[2:-1]:
        if kind == b"fcTL":
            seq, w, h, x, y, _, _, dispose, blend = struct.unpack(">IIIIIHHBB", data)
            assert seq == sequence and dispose == 0 and blend == (len(frames) > 0)
            sequence += 1
            continue
        if kind == b"fdAT":
            assert struct.unpack(">I", data[:4])[0] == sequence
            data, sequence = data[4:], sequence + 1
        rows = np.frombuffer(zlib.decompress(data), np.uint8).reshape(h, 1 + 4 * w)
        assert (rows[:, 0] == draw.PNG_FILTER_UP).all()
        rgba = (np.cumsum(rows[:, 1:], 0, dtype=np.int64) % 256).reshape(h, w, 4)
        over = rgba[..., 3:] == 255
        assert ((rgba[..., 3] == 255) | (rgba[..., 3] == 0)).all()
        canvas[y:y + h, x:x + w] = np.where(over, rgba[..., :3], canvas[y:y + h, x:x + w])
        frames.append(canvas.copy())
    assert len(frames) == count
    return np.stack(frames)


@pytest.mark.parametrize("tolerance", [0, 8])
def test_animated_png_plays_back_the_frames_it_was_given(tolerance):
    """draw.apng_bytes: a valid APNG whose played frames equal the given ones (tolerance 0) or stay
    within the tolerance of them (only changed rectangles stored), held frames included."""
    rng = np.random.default_rng(0)
    frames = np.repeat(rng.integers(0, 256, (1, 20, 30, 3)), 6, 0).astype(np.uint8)   # a still background
    for i in range(1, 5):
        frames[i, 4:9, 3 * i:3 * i + 6] = (250, 10, 10)                       # a square moving right
        frames[i] = np.clip(frames[i].astype(int) + rng.integers(-3, 4, frames[i].shape), 0, 255)  # shading noise
    png = draw.apng_bytes(frames, 80, tolerance)
    played = _apng_frames(png)
    assert played.shape == frames.shape
    assert np.abs(played - frames).max() <= tolerance
    if tolerance:                                                           # the noise is not redrawn: smaller
        assert len(png) < 0.8 * len(draw.apng_bytes(frames, 80, 0))


# ---- the table runner: bench.py table (the paper's Table I / II over seeds, resumable, with learning curves) ----

def _table(tmp_path, *flags):
    """A TableConfig of one task (cut_bread) in tmp_path/table; more flags as `bench.py table` takes them."""
    return table_tool.parse_table_args(["--tasks", "cut_bread", "--out", str(tmp_path / "table"), "--steps", "4096",
                                   "--eval-episodes", "4", *flags])


def _fake_finished_run(cfg, run, sr, e_t, seconds=60.0, eval_episodes=None):
    """A run folder as ppo.py leaves it after training and evaluation, with hand-written numbers:
    every row's SR is `sr` (the replay's 0.25, with noise 0.5), E_t `e_t` (E_r, E_j, E_ft derived
    from it), and a progress.csv of two iterations ending at the table's steps after `seconds`."""
    run_dir, args = cfg.run_dir(run), cfg.run_args(run)
    os.makedirs(run_dir, exist_ok=True)
    rows = []
    for actions, who, _ in evaltool.EVALUATION_ROWS:
        for start, _ in evaltool.EVALUATION_STARTS:
            success = sr if who == "policy" else (0.25 if actions == "mean" else 0.5)
            rows.append({"actions": actions, "policy": who, "start": start, "success": success, "E_t": e_t,
                         "E_r": 10 * e_t, "E_j": 2 * e_t, "E_ft": 3 * e_t, "return": 100.0})
    meta = {k: getattr(args, k) for k in ("task", "hand", "reference", "policy", "preset", "seed")}
    with open(os.path.join(run_dir, "evaluation.json"), "w") as f:
        json.dump({**meta, "eval_episodes": eval_episodes or cfg.eval_episodes, "rows": rows}, f)
    _fake_progress(run_dir, [cfg.steps // 2, cfg.steps], [seconds / 2, seconds])


def _fake_progress(run_dir, env_steps, seconds):
    with open(os.path.join(run_dir, "progress.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, ppo.COLUMNS)
        writer.writeheader()
        for i, (n, s) in enumerate(zip(env_steps, seconds)):
            writer.writerow({**{c: 0.5 for c in ppo.COLUMNS}, "iteration": i + 1, "env_steps": n, "seconds": s,
                             "success_rate": 0.1 * (i + 1), "env_reward": 10.0 + i, "kl_per_epoch": "0.1 0.1"})


def test_table_takes_mean_and_sample_std_over_seeds_marks_the_best_and_shows_the_paper(tmp_path):
    cfg = _table(tmp_path, "--policies", "physgraph,mlp", "--seeds", "0,1,2")
    for seed, (sr, e_t) in enumerate([(1.0, 1.0), (0.5, 2.0), (0.75, 3.0)]):
        _fake_finished_run(cfg, table_tool.TableRun("cut_bread", "artimano", "physgraph", seed), sr, e_t, seconds=120.0)
    for seed in (0, 1):  # mlp: the same mean SR, a lower E_t (the tie-break), and seed 2 missing
        _fake_finished_run(cfg, table_tool.TableRun("cut_bread", "artimano", "mlp", seed), 0.75, 1.0 + seed)
    table_tool.write_table(cfg)
    with open(tmp_path / "table" / "table.csv") as f:
        rows = {r["row"]: r for r in csv.DictReader(f)}
    pg_row, mlp_row, replay = rows["physgraph"], rows["mlp"], rows["zero-action replay"]
    assert float(pg_row["SR_mean"]) == pytest.approx(0.75) and float(pg_row["SR_std"]) == pytest.approx(0.25)
    assert float(pg_row["E_t_mean"]) == pytest.approx(2.0) and float(pg_row["E_t_std"]) == pytest.approx(1.0)
    assert float(pg_row["E_ft_mean"]) == pytest.approx(6.0) and pg_row["runs"] == "3"
    assert float(mlp_row["E_t_mean"]) == pytest.approx(1.5) and mlp_row["runs"] == "2"
    assert (mlp_row["best"], pg_row["best"]) == ("True", "False")     # SR tied: the lower E_t wins
    assert float(pg_row["env_steps"]) == 4096 and float(pg_row["train_minutes"]) == pytest.approx(2.0)
    assert float(pg_row["steps_per_s"]) == pytest.approx(4096 / 120.0)
    assert float(pg_row["paper_SR"]) == 90.05 and float(mlp_row["paper_E_ft"]) == 2.01   # Table I, cut_bread
    assert replay["runs"] == "5" and float(replay["SR_mean"]) == 0.25 and float(replay["SR_std"]) == 0.0
    assert replay["SR_sampled_mean"] == ""                            # a floor stands for its own actions only
    noisy = rows["replay + physgraph's noise"]
    assert float(noisy["SR_sampled_mean"]) == 0.5 and noisy["SR_mean"] == "" and noisy["runs"] == "3"
    md = (tmp_path / "table" / "table.md").read_text()
    assert md.count("Made by `python bench.py table --tasks cut_bread") == 1
    assert "| **mlp** (best) | 2 | 75 ± 0 |" in md and "| physgraph | 3 | 75 ± 25 |" in md
    assert "90.05 / 0.69 / 2.17 / 1.42 (PhysGraph (full))" in md
    assert "Not finished (1 of 6 runs): cut_bread_artimano_mlp_s2" in md
    svg = ET.parse(tmp_path / "table" / "curves_cut_bread_artimano.svg").getroot()
    assert len(svg.findall(f".//{SVG}polyline")) == 4 and len(svg.findall(f".//{SVG}polygon")) == 4  # 2 panels x 2
    assert "curves_cut_bread_artimano.svg" in md and "<svg" in (tmp_path / "table" / "curves.html").read_text()


class _Exited:
    """A process that has already ended with `returncode`."""

    def __init__(self, returncode):
        self.returncode = returncode

    def poll(self):
        return self.returncode


class _FakeTraining:
    """Stands in for start_run: records each command and, unless the run is in `fail`, leaves
    the folder of a finished run (evaluation.json, progress.csv at the table's steps)."""

    def __init__(self, cfg, fail=()):
        self.cfg, self.fail, self.commands = cfg, fail, []

    def __call__(self, command, log_path):
        self.commands.append(command)
        run_dir = command[command.index("--out" if "--out" in command else "--resume") + 1]
        run = next(r for r in self.cfg.runs() if self.cfg.run_dir(r) == run_dir)
        with open(log_path, "a") as log:
            log.write("Traceback: boom\n" if run.name in self.fail else "trained\n")
        if run.name not in self.fail:
            _fake_finished_run(self.cfg, run, 0.5, 1.0)
        return _Exited(1 if run.name in self.fail else 0)


def test_table_skips_finished_runs_resumes_interrupted_ones_and_reports_failures(tmp_path, monkeypatch, capsys):
    cfg = _table(tmp_path, "--policies", "mlp", "--seeds", "0,1,2,3,4")
    finished, interrupted, stale, new, failing = cfg.runs()
    _fake_finished_run(cfg, finished, 1.0, 1.0)
    for run in (interrupted, stale):   # a checkpoint of the run's own settings, no up-to-date evaluation
        os.makedirs(cfg.run_dir(run))
        torch.save({"args": dataclasses.asdict(cfg.run_args(run)), "provenance": {}}, os.path.join(cfg.run_dir(run), "checkpoint.pt"))
    _fake_progress(cfg.run_dir(interrupted), [1024], [10.0])
    _fake_finished_run(cfg, stale, 1.0, 1.0, eval_episodes=cfg.eval_episodes + 1)
    fake = _FakeTraining(cfg, fail={failing.name})
    monkeypatch.setattr(table_tool, "start_run", fake)
    assert table_tool.run_table(cfg) == 1
    out = capsys.readouterr().out
    assert "5 runs" in out and "1 finished, 2 to continue, 2 to train" in out
    assert "FAILED cut_bread_artimano_mlp_s4 (exit code 1)" in out and "Traceback: boom" in out
    assert "[4/5 done, 1 failed]" in out and "left" in out
    by_dir = {c[c.index("--out" if "--out" in c else "--resume") + 1]: c for c in fake.commands}
    assert set(by_dir) == {cfg.run_dir(r) for r in (interrupted, stale, new, failing)}   # the finished one skipped
    tail = ["--steps", "4096", "--minutes", "0", "--eval-episodes", "4", "--threads", "1", "--physics-threads", "1"]
    for run in (interrupted, stale):
        assert by_dir[cfg.run_dir(run)][1:] == [os.path.join(table_tool.HERE, "ppo.py"), "--resume", cfg.run_dir(run)] + tail
    command = by_dir[cfg.run_dir(new)]
    assert command[0] == sys.executable and command[command.index("--seed") + 1] == "3"
    assert command[command.index("--policy") + 1] == "mlp" and command[-len(tail):] == tail
    assert command[command.index("--tokens") + 1] == cfg.tokens == "release"
    other = table_tool.parse_table_args(["--tasks", "cut_bread", "--out", cfg.out, "--tokens", "current"])
    assert other.run_args(other.runs()[0]).tokens == "current"
    assert "--tokens" in (c := table_tool.train_command(other.runs()[0], other, "new")) and c[c.index("--tokens") + 1] == "current"
    with open(tmp_path / "table" / "table.csv") as f:
        assert next(r for r in csv.DictReader(f) if r["row"] == "mlp")["runs"] == "4"   # from what finished
    fake.commands.clear()
    assert table_tool.run_table(cfg) == 1 and [c[c.index("--seed") + 1] for c in fake.commands] == ["4"]   # only the failed


def test_table_refuses_a_folder_that_holds_another_run(tmp_path, capsys):
    cfg = _table(tmp_path, "--policies", "mlp", "--seeds", "0")
    _fake_finished_run(cfg, cfg.runs()[0], 1.0, 1.0)
    argv = ["--tasks", "cut_bread", "--policies", "mlp", "--seeds", "0", "--out", cfg.out, "--reference", "clean"]
    assert table_tool.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "holds a run with reference 'demonstration', not 'clean'" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize("argv, message", [
    (["--tasks", "juggle"], "unknown task 'juggle'; valid tasks: brush_whiteboard,"),
    (["--policies", "mlp,lstm"], "unknown policy 'lstm'; valid policies: physgraph, nobias, mlp"),
    (["--hands", "robotiq"], "unknown hand 'robotiq'; valid hands: artimano"),
    (["--seeds", "0,x"], "--seeds must be different whole numbers >= 0"),
    (["--seeds", "1,1"], "--seeds must be different whole numbers >= 0"),
    (["--jobs", "0"], "--jobs must be 1 or more; got 0"),
    (["--envs", "8"], "--minibatch must be at most --envs x --horizon = 256"),
    (["--", "--seed", "3"], "--seed cannot follow `--`: bench.py table sets it for every run"),
    (["--", "--no-eval"], "--no-eval cannot follow `--`"),
    (["--", "--tokens", "release"], "--tokens cannot follow `--`"),
    (["--tokens", "mixed"], "unknown token layout 'mixed'; valid token layouts: release, current"),
    (["--skip", "cut_bread"], "--skip takes TASK/HAND cells of this table (--tasks x --hands, e.g. cut_bread/artimano); got 'cut_bread'"),
    (["--skip", "cut_bread/shadow"], "--skip takes TASK/HAND cells of this table"),
    (["--tasks", "cut_bread", "--skip", "cut_bread/artimano"], "--skip leaves no cell of the table"),
])
def test_table_bad_flags_exit_2_with_one_line(argv, message, capsys):
    assert bench.main(["table", "--dry-run"] + argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_table_skip_leaves_a_cell_out_of_the_runs_and_the_aggregate(tmp_path):
    cfg = _table(tmp_path, "--tasks", "cut_bread,scoop_bowl", "--hands", "shadow,inspire", "--policies", "mlp",
                 "--seeds", "0", "--skip", "scoop_bowl/inspire,scoop_bowl/inspire")
    assert cfg.skip == (("scoop_bowl", "inspire"),)
    assert cfg.cells() == [("cut_bread", "shadow"), ("cut_bread", "inspire"), ("scoop_bowl", "shadow")]
    assert [r.name for r in cfg.runs()] == ["cut_bread_shadow_mlp_s0", "cut_bread_inspire_mlp_s0", "scoop_bowl_shadow_mlp_s0"]
    for run in cfg.runs():
        _fake_finished_run(cfg, run, 1.0, 1.0)
    table_tool.write_table(cfg)
    md = (tmp_path / "table" / "table.md").read_text()
    assert "Left out (`--skip`): scoop_bowl (inspire)." in md and "Not finished" not in md
    assert "count: cut_bread (shadow), cut_bread (inspire), scoop_bowl (shadow)." in md and "until complete" not in md


def test_table_time_left_from_finished_runs_of_each_policy():
    finished = [("mlp", 60.0), ("mlp", 120.0), ("physgraph", 300.0)]
    # mlp 90 s, physgraph 300 s, nobias (none finished) the mean of all, 160 s; two at a time
    assert table_tool.estimate_seconds_left(finished, ["mlp", "physgraph", "nobias"], jobs=2) == pytest.approx(275.0)
    assert table_tool.estimate_seconds_left(finished, ["mlp"], jobs=2) == pytest.approx(90.0)
    assert table_tool.estimate_seconds_left([], ["mlp"], jobs=2) is None


@pytest.mark.slow
def test_table_end_to_end_two_policies_one_seed(tmp_path, monkeypatch, capsys):
    """Two real ppo.py runs (nobias, mlp) at the tiny-run flags of the tests above, launched in
    parallel; every number of table.csv is its run's own evaluation.json, and a second call
    trains nothing."""
    tiny = dict(zip(TINY[::2], TINY[1::2]))
    own = ["--envs", tiny["--envs"], "--eval-episodes", tiny["--eval-episodes"]]
    ppo_flags = [x for flag in ("--horizon", "--minibatch", "--epochs", "--curve-episodes") for x in (flag, tiny[flag])]
    argv = ["table", "--tasks", "cut_bread", "--policies", "nobias,mlp", "--seeds", "0", "--steps", "128",
            "--out", str(tmp_path / "table"), *own, "--", *ppo_flags, "--no-report"]   # the report: its own tests
    assert bench.main(argv) == 0
    out = capsys.readouterr().out
    assert "0 finished, 0 to continue, 2 to train" in out and "[2/2 done]" in out
    with open(tmp_path / "table" / "table.csv") as f:
        rows = {r["row"]: r for r in csv.DictReader(f)}
    for policy in ("nobias", "mlp"):
        run_dir = tmp_path / "table" / f"cut_bread_artimano_{policy}_s0"
        evaluation = json.loads((run_dir / "evaluation.json").read_text())
        assert (evaluation["policy"], evaluation["seed"], evaluation["eval_episodes"]) == (policy, 0, 2)
        got = {(r["actions"], r["policy"], r["start"]): r for r in evaluation["rows"]}
        for column, actions, start, metric in table_tool.TABLE_METRICS:
            assert float(rows[policy][f"{column}_mean"]) == got[actions or "mean", "policy", start][metric]
            if actions != "sampled":
                assert float(rows["zero-action replay"][f"{column}_mean"]) == pytest.approx(
                    got[actions or "mean", "replay", start][metric])
            if actions != "mean":
                assert float(rows[f"replay + {policy}'s noise"][f"{column}_mean"]) == \
                    got[actions or "sampled", "replay", start][metric]
        with open(run_dir / "progress.csv") as f:
            progress = list(csv.DictReader(f))
        assert float(rows[policy]["env_steps"]) == float(progress[-1]["env_steps"]) == 128
        assert "$ " in (run_dir / "train.log").read_text() and os.path.isfile(run_dir / "checkpoint.pt")
    assert "cut_bread (OakInk2 083f7@0), artimano" in (tmp_path / "table" / "table.md").read_text()
    ET.parse(tmp_path / "table" / "curves_cut_bread_artimano.svg")
    monkeypatch.setattr(table_tool, "start_run", lambda *a: pytest.fail("a finished run was started again"))
    assert bench.main(argv) == 0
    assert "2 finished, 0 to continue, 0 to train" in capsys.readouterr().out
    # --no-train with a seed not yet trained: the table of the two finished runs, nothing started
    (tmp_path / "table" / "table.csv").unlink()
    seeds, cut = argv.index("--seeds") + 1, argv.index("--")
    assert bench.main(argv[:seeds] + ["0,1"] + argv[seeds + 1:cut] + ["--no-train"] + argv[cut:]) == 0
    assert "2 of 4 runs finished (--no-train: nothing trained)" in capsys.readouterr().out
    with open(tmp_path / "table" / "table.csv") as f:
        assert {r["row"]: r["runs"] for r in csv.DictReader(f) if r["row"] in ("nobias", "mlp")} == {"nobias": "1", "mlp": "1"}
    # --zero-shot: the finished checkpoints evaluated on cut_apple (cut_bread's variant), nothing trained
    assert bench.main(argv[:cut] + ["--zero-shot"] + argv[cut:]) == 0
    md = (tmp_path / "table" / "table.md").read_text()
    for policy in ("nobias", "mlp"):
        zero = json.loads((tmp_path / "table" / f"cut_bread_artimano_{policy}_s0" / "zeroshot_cut_apple.json").read_text())
        assert (zero["source"], zero["task"], zero["eval_episodes"]) == ("cut_bread", "cut_apple", 2)
        sr = table_tool.metric_of(zero, "policy", "mean", "frame0", "success")
        assert f"| cut_bread -> cut_apple | artimano | {policy} | 1 | {sr * 100:.0f} [" in md
        # beside it, the SR from random starts and E_t from frame 0 of the policy and of the replay
        beside = [table_tool.metric_of(zero, who, "mean", start, metric) for start, metric in
                  (("random", "success"), ("frame0", "E_t")) for who in ("policy", "replay")]
        line = next(x for x in md.splitlines() if x.startswith(f"| cut_bread -> cut_apple | artimano | {policy} |"))
        assert line.endswith(f"| {beside[0] * 100:.0f} / {beside[1] * 100:.0f} | {beside[2]:.2f} / {beside[3]:.2f} |")
    # --zero-shot --variant: the same checkpoints on a variant of their own task too, cut_apple's kept
    assert bench.main(argv[:cut] + ["--zero-shot", "--variant", "tool_scale=0.8"] + argv[cut:]) == 0
    assert "zero-shot cut_bread_artimano_mlp_s0 -> cut_bread@tool_scale=0.8: SR" in capsys.readouterr().out
    md = (tmp_path / "table" / "table.md").read_text()
    for policy in ("nobias", "mlp"):
        run_dir = tmp_path / "table" / f"cut_bread_artimano_{policy}_s0"
        zero = json.loads((run_dir / "zeroshot_cut_bread@tool_scale=0.8.json").read_text())
        assert (zero["source"], zero["task"]) == ("cut_bread", "cut_bread@tool_scale=0.8")
        assert f"| cut_bread -> cut_bread@tool_scale=0.8 | artimano | {policy} | 1 |" in md
        assert f"| cut_bread -> cut_apple | artimano | {policy} | 1 |" in md
    # --zero-shot --sweep (a sweep of one variant here): the same evaluations as above, the floors beside them
    monkeypatch.setattr(tasks, "sweep", lambda task: ["tool_scale=0.8"])
    assert bench.main(argv[:cut] + ["--zero-shot", "--sweep"] + argv[cut:]) == 0
    assert "sweep cut_bread_artimano_mlp_s0 -> cut_bread@tool_scale=0.8: SR" in capsys.readouterr().out
    floors = json.loads((tmp_path / "table" / "sweep_floors_cut_bread_artimano.json").read_text())["variants"]
    md = (tmp_path / "table" / "table.md").read_text()
    for policy in ("nobias", "mlp"):
        run_dir = tmp_path / "table" / f"cut_bread_artimano_{policy}_s0"
        for variant, evaluation in (("task", "evaluation.json"), ("tool_scale=0.8", "zeroshot_cut_bread@tool_scale=0.8.json")):
            got = json.loads((run_dir / f"sweep_{variant}.json").read_text())
            own = json.loads((run_dir / evaluation).read_text())
            assert got["success"] == table_tool.metric_of(own, "policy", "mean", "frame0", "success")
            assert floors["" if variant == "task" else variant]["demonstration"] == pytest.approx(
                table_tool.metric_of(own, "replay", "mean", "frame0", "success"))
            assert 0.0 <= got["clip_share"] <= 1.0 and got["episodes"] == 2
    assert "## Zero-shot sweep (`bench.py table --zero-shot --sweep`)" in md and "| cut_bread@tool_scale=0.8 | " in md
    row = next(x for x in md.splitlines() if x.startswith("| cut_bread | artimano | nobias | "))   # the robustness table
    p_cell, over_cell = row.split(" | ")[-2:]         # P(nobias > mlp) as a probability, then the SR over the scales
    assert row.split(" | ")[4] == ("tool_scale: none" if floors["tool_scale=0.8"]["left_out"] else "tool_scale 0.8-1")
    assert re.fullmatch(r"-|\d\.\d\d \[\d\.\d\d, \d\.\d\d\]", p_cell), row
    assert re.fullmatch(r"(-|\d+ \[\d+, \d+\]) \((-|\d+)\) \|", over_cell), row
    figure = ET.parse(tmp_path / "table" / "sweep_cut_bread_artimano.svg")
    legend = {t.text for t in figure.iter(f"{SVG}text")}
    assert {"nobias (1 seed)", "mlp (1 seed)", "zero-action replay"} <= legend


def test_sweep_axes_robustness_and_left_out_variants():
    """tools/sweep.py: the axes through the task itself, the robustness number by hand, a variant that
    cannot be made is left out with its reason (no rollout)."""
    axes = sweep_tool.sweep_axes("cut_bread")
    assert list(axes) == ["tool_scale", "object_scale", "tool_scale+object_scale", "error_seed"]
    assert axes["tool_scale"][3] == (1.0, "") and [x for x, _ in axes["object_scale"]] == [0.7, 0.8, 0.9, 1.0, 1.1, 1.25, 1.4]
    assert axes["error_seed"] == [(0.0, ""), (1.0, "error_seed=1"), (2.0, "error_seed=2"), (3.0, "error_seed=3")]
    # SR 0.5 at 0.8 and 1.25 (log 0.8 = -log 1.25), 1 at 1.0: trapezoids 1.5 x log 1.25 over 2 log 1.25
    assert sweep_tool.robustness([(0.8, 0.5), (1.0, 1.0), (1.25, 0.5)]) == pytest.approx(0.75)
    assert sweep_tool.robustness([(0.8, 0.4), (1.0, 0.4), (1.25, 0.4)]) == pytest.approx(1.0)
    assert sweep_tool.robustness([(0.8, 0.4), (1.0, 0.4), (1.25, 0.4)], relative=False) == pytest.approx(0.4)
    assert sweep_tool.robustness([(0.8, 0.5), (1.0, 0.0)], relative=False) == pytest.approx(0.25)   # no home needed
    assert math.isnan(sweep_tool.robustness([(0.8, 0.5), (1.0, 0.0)]))   # nothing at home: no number
    out = {"tool_scale=0.7", "object_scale=1.4", "tool_scale=0.7,object_scale=0.7", "tool_scale=1.4,object_scale=1.4"}
    floors = {v: {"left_out": "x" if v in out else ""} for _, v in sum(axes.values(), [])}
    assert sweep_tool.scales_in("cut_bread", floors) == ("tool_scale 0.8-1.4; object_scale 0.7-1.25; "
                                                         "tool_scale+object_scale 0.8-1.25")   # the spans that are in
    floors.update({v: {"left_out": "x"} for _, v in axes["tool_scale"] if v})
    assert sweep_tool.scales_in("cut_bread", floors).startswith("tool_scale: none; ")   # the task itself alone
    f = sweep_tool.floor_of("scoop_bowl", "object_scale=0.7", "artimano", "demonstration", 2)
    assert f == {"left_out": "not built: scoop_bowl@object_scale=0.7: the spoon's bowl (6.0 cm long) leaves no room "
                              "to sweep on the bowl's floor (7.9 cm across at the foot)"}


def test_clip_share_counts_normalised_inputs_at_the_clip_but_not_padding_or_fixed_features_and_names_them():
    torch.manual_seed(0)
    mlp = pg.MLPPolicy(4, A, fixed=torch.tensor([False, False, False, True]))
    mlp.flat_norm.mean.zero_()                                                     # var 1: the input is z
    share = evaltool.ClipShare(mlp, None)                        # the flat vector holds real features only
    share({"flat": torch.tensor([[9.0, 0.0, -5.0, 100.0], [1.0, 2.0, 3.0, 100.0]])}, np.array([True, True]))
    share({"flat": torch.tensor([[9.0, 9.0, 9.0, 9.0]])}, np.array([False]))         # ended: not counted
    assert (share.at_clip, share.seen) == (2, 6)                   # 9 and -5 of 3 normalised features x 2 envs
    assert share.most() == {}                                      # no env: nothing to name them by
    e = envlib.Env("spread_bread", num_envs=1, tokens="shape")     # tokens padded per type; shape codes fixed
    share = evaltool.ClipShare(ppo.make_policy("physgraph", e), e)
    T_env, F_env = len(e.graph["token_type"]), max(e.graph["token_dim"])
    share({"tokens": torch.full((1, T_env, F_env), 50.0)}, np.array([True]))   # beyond a token's dim: padding
    normalised = int((~torch.as_tensor(e.flat_fixed)).sum())       # the env's real features, but the fixed ones
    assert share.at_clip == share.seen == normalised < len(e.flat_index) < T_env * F_env and share.share() == 1.0
    # named by the env's layouts: the one feature pushed past the clip, and only it
    policy = ppo.make_policy("physgraph", e)
    policy.token_norm.mean.zero_()
    share = evaltool.ClipShare(policy, e)
    tokens = torch.zeros(2, T_env, F_env)
    tokens[0, e.part_token[0], e.part_slices["pos_in_right_wrist"]] = 50.0    # the tool's grasp offset, env 0
    share({"tokens": tokens})                                                  # no running mask: every env
    assert share.most() == {"tool.pos_in_right_wrist": 0.5} and share.at_clip == 3


# ---- tools/stats.py: rliable-style few-seed statistics (IQM, stratified bootstrap, improvement) ----

def test_stats_iqm_by_hand():
    # n = 8: floor(8/4) = 2 dropped per end, mean(2, 3, 4, 5) = 3.5 (order of input irrelevant)
    assert stats.iqm([0, 1, 2, 3, 4, 5, 6, 7]) == 3.5
    assert stats.iqm([7, 0, 6, 1, 5, 2, 4, 3]) == 3.5
    # n = 4: drop 1 per end, mean(1, 2) = 1.5; n = 5: drop 1, mean(1, 2, 3) = 2
    assert stats.iqm([10, 0, 2, 1]) == 1.5
    assert stats.iqm([0, 1, 2, 3, 100]) == 2.0
    # n = 6: floor(1.5) = 1 per end, mean(1, 2, 3, 4) = 2.5; n = 3: floor(.75) = 0, plain mean 2
    assert stats.iqm([0, 1, 2, 3, 4, 100]) == 2.5
    assert stats.iqm([1, 2, 3]) == 2.0
    assert stats.iqm([5]) == 5.0
    # the sizes of a table, on squares (an arithmetic sequence keeps its mean under any symmetric cut):
    # n = 9 drops 2 per end, mean(4, 9, 16, 25, 36) = 18 (3 per end would give 16.67, none 22.67);
    # n = 12 drops 3, mean of 3**2..8**2 = 199 / 6; n = 18 drops 4, mean of 4**2..13**2 = 80.5
    assert [stats.iqm([i * i for i in range(n)]) for n in (9, 12, 18)] == [18.0, pytest.approx(199 / 6), 80.5]


def test_stats_iqm_matches_trim_mean_rule():
    # scipy.stats.trim_mean(x, 0.25), written out: sort, drop int(0.25 n) from each end, average
    rng = np.random.default_rng(0)
    for n in range(1, 21):
        x = rng.normal(size=n)
        cut = int(0.25 * n)
        assert stats.iqm(x) == pytest.approx(np.mean(sorted(x)[cut:n - cut]), abs=1e-12)


def test_stats_mean_interval_by_hand():
    # one seed: (v, v, v)
    assert stats.mean_interval([0.3]) == (0.3, 0.3, 0.3)
    # [0, 1]: resampled means are 0, .5, 1 with probabilities 1/4, 1/2, 1/4; both tails (2.5 %)
    # fall inside the 1/4 masses, so the 95 % interval is exactly (0, 1) around the mean 0.5
    assert stats.mean_interval([0.0, 1.0]) == (0.5, 0.0, 1.0)
    # three seeds: a resample of all-min (or all-max) has probability 1/27 = 3.7 % > 2.5 %, so the
    # 95 % interval is (min, max) (with 50,000 reps about 1,850 such draws are expected, 1,251 suffice)
    point, low, high = stats.mean_interval([0.2, 0.5, 0.9])
    assert point == pytest.approx(1.6 / 3) and (low, high) == pytest.approx((0.2, 0.9))
    # eight seeds: all-min has probability 8**-8, the interval lies strictly inside (min, max)
    point, low, high = stats.mean_interval([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 1.0])
    assert point == pytest.approx(0.3875) and 0.0 < low < point < high < 1.0


def test_stats_stratified_iqm_by_hand_and_stratified():
    # pooled [0, 1, 10, 11]: drop 1 per end, mean(1, 10) = 5.5
    scores = {"a": [0.0, 1.0], "b": [10.0, 11.0]}
    point, low, high = stats.stratified_iqm_interval(scores)
    assert point == 5.5
    # within-task resampling always pools two a-values and two b-values, so the IQM is
    # (max of a's resample + min of b's resample) / 2, in {5, 5.5, 6}: 5 and 6 each have
    # probability 1/4 * 1/4 = 1/16 > 2.5 %, so the interval is exactly (5, 6). Pooled (unstratified)
    # resampling could give [0, 0, 0, 1] -> 0 or [10, 10, 11, 11] -> 10.5.
    assert (low, high) == (5.0, 6.0)
    # unequal seeds: pooled [0, 10, 11, 12] -> mean(10, 11) = 10.5; task a always contributes its
    # 0, b three values in [10, 12], so every replication lies in [10, 12] (a mix could reach 0)
    point, low, high = stats.stratified_iqm_interval({"a": [0.0], "b": [10.0, 11.0, 12.0]})
    assert point == 10.5 and 10.0 <= low <= point <= high <= 12.0


def test_stats_intervals_collapse_when_seeds_are_equal():
    assert stats.mean_interval([0.5, 0.5, 0.5]) == (0.5, 0.5, 0.5)
    assert stats.stratified_iqm_interval({"a": [0.25] * 3, "b": [0.25] * 2}) == (0.25, 0.25, 0.25)
    assert stats.probability_of_improvement_interval({"a": [0.5, 0.5]}, {"a": [0.5]}) == (0.5, 0.5, 0.5)


def test_stats_probability_of_improvement_by_hand():
    # pairs (1>0, 1>0, 0=0 tie, 0=0 tie) = (1 + 1 + .5 + .5) / 4 = 0.75
    assert stats.probability_of_improvement({"a": [1, 0]}, {"a": [0, 0]}) == 0.75
    # task b: 0 < 1, so 0; average over tasks (0.75 + 0) / 2 = 0.375
    assert stats.probability_of_improvement({"a": [1, 0], "b": [0]}, {"a": [0, 0], "b": [1]}) == 0.375
    # x = [3, 1], y = [2]: (1 + 0) / 2 = 0.5; identical samples: 0.5; all of x above y: 1
    assert stats.probability_of_improvement({"a": [3, 1]}, {"a": [2]}) == 0.5
    assert stats.probability_of_improvement({"a": [1, 2, 2]}, {"a": [1, 2, 2]}) == 0.5
    assert stats.probability_of_improvement({"a": [2, 3]}, {"a": [0, 1]}) == 1.0
    # P(X > Y) + P(Y > X) = 1 with ties shared
    x, y = {"a": [0.1, 0.4, 0.4], "b": [1.0]}, {"a": [0.4, 0.2], "b": [0.5, 2.0]}
    assert stats.probability_of_improvement(x, y) + stats.probability_of_improvement(y, x) == pytest.approx(1.0)


def test_stats_probability_of_improvement_matches_pair_count():
    rng = np.random.default_rng(1)
    x = {t: rng.integers(0, 3, size=n).astype(float) for t, n in (("a", 3), ("b", 5))}
    y = {t: rng.integers(0, 3, size=n).astype(float) for t, n in (("a", 4), ("b", 2))}
    expected = np.mean([np.mean([1.0 if xi > yj else 0.5 if xi == yj else 0.0
                                 for xi in x[t] for yj in y[t]]) for t in ("a", "b")])
    assert stats.probability_of_improvement(x, y) == pytest.approx(expected)


def test_stats_probability_of_improvement_interval_by_hand():
    # y is always [0, 0]; x's resample is [1, 1] (1/4) -> 1, mixed (1/2) -> 0.75, [0, 0] (1/4) -> 0.5
    assert stats.probability_of_improvement_interval({"a": [1, 0]}, {"a": [0, 0]}) == (0.75, 0.5, 1.0)
    # x above y in every seed: every resample too
    assert stats.probability_of_improvement_interval({"a": [2, 3]}, {"a": [0, 1]}) == (1.0, 1.0, 1.0)


def test_stats_reproducible_with_seed():
    rng = np.random.default_rng(2)
    x = {f"task{i}": rng.random(3) for i in range(6)}
    y = {f"task{i}": rng.random(3) for i in range(6)}
    eight = rng.random(8)  # more seeds than 3, whose 95 % mean interval is (min, max) for any draw
    runs = (lambda s: stats.mean_interval(eight, seed=s),
            lambda s: stats.stratified_iqm_interval(x, seed=s),
            lambda s: stats.probability_of_improvement_interval(x, y, seed=s))
    for run in runs:
        assert run(7) == run(7) == run(np.random.default_rng(7))
        point, low, high = run(7)
        assert low <= point <= high
        assert run(7).point == run(8).point
    # another seed, other draws; not checked for the probability of improvement, whose 3 x 3
    # pairs put every replication on a grid of 1/54, so two seeds' quantiles can land on one point
    for run in runs[:2]:
        assert run(7) != run(8)
    # the task order of the dict does not change the draws
    reordered = dict(reversed(list(x.items())))
    assert stats.stratified_iqm_interval(reordered) == stats.stratified_iqm_interval(x)


@pytest.mark.parametrize("call", [
    lambda: stats.mean_interval([]),
    lambda: stats.iqm([]),
    lambda: stats.mean_interval([[1.0, 2.0]]),
    lambda: stats.mean_interval([1.0, float("nan")]),
    lambda: stats.mean_interval([1.0, 2.0], level=1.0),
    lambda: stats.mean_interval([1.0, 2.0], reps=0),
    lambda: stats.stratified_iqm_interval({}),
    lambda: stats.stratified_iqm_interval({"a": [1.0], "b": []}),
    lambda: stats.probability_of_improvement({"a": [1.0]}, {"b": [1.0]}),
    lambda: stats.probability_of_improvement({"a": [1.0]}, {"a": [1.0], "b": [0.0]}),
    lambda: stats.probability_of_improvement_interval({}, {}),
])
def test_stats_bad_input_raises(call):
    with pytest.raises(ValueError):
        call()


def test_stats_format_interval():
    assert stats.format_interval(2 / 3, 1 / 3, 1.0) == "67 [33, 100]"
    assert stats.format_interval(*stats.Interval(2 / 3, 1 / 3, 1.0), scale=1, digits=2) == "0.67 [0.33, 1.00]"
    assert stats.format_interval(0.5) == "50"
    assert stats.format_interval(None) == "-"


def test_table_reports_intervals_iqm_probability_of_improvement_and_curve_auc(tmp_path):
    """Made-up run folders, numbers by hand: 2 tasks x 2 policies x 3 seeds.
    physgraph SR: cut_bread 1, 0, 1; spread_bread 1, 1, 1. mlp: cut_bread 0, 0, 1; spread_bread 0, 1, 1.
    IQM over 6 runs (drop floor(6/4) = 1 per end): physgraph sorted 0 1 1 1 1 1 -> mean(1, 1, 1, 1) = 100 %;
    mlp sorted 0 0 0 1 1 1 -> mean(0, 0, 1, 1) = 50 %. P(physgraph > mlp), the 9 seed pairs per task,
    ties half: cut_bread, x = 1 against y = (0, 0, 1): 2 + 0.5 = 2.5, x = 0: 0 + 2 x 0.5 = 1, x = 1: 2.5,
    so 6 / 9; spread_bread, each x = 1 against (0, 1, 1): 1 + 2 x 0.5 = 2, so 6 / 9; mean 2/3 = 0.67.
    The per-task interval of a 3-seed mean is the seeds' [min, max]; curve
    AUC: the mean of the four checks, here (0 + 0.5 + 1 + 1) / 4 = 62.5 % for every physgraph run."""
    cfg = _table(tmp_path, "--tasks", "cut_bread,spread_bread,scoop_bowl,pour_mug", "--policies", "physgraph,mlp",
                 "--seeds", "0,1,2")
    # scoop_bowl: one physgraph seed only, pour_mug: no run, so both stay out of the aggregate over tasks
    _fake_finished_run(cfg, table_tool.TableRun("scoop_bowl", "artimano", "physgraph", 0), 0.0, 1.0)
    srs = {("cut_bread", "physgraph"): (1, 0, 1), ("spread_bread", "physgraph"): (1, 1, 1),
           ("cut_bread", "mlp"): (0, 0, 1), ("spread_bread", "mlp"): (0, 1, 1)}
    for (task, policy), values in srs.items():
        for seed, sr in enumerate(values):
            run = table_tool.TableRun(task, "artimano", policy, seed)
            _fake_finished_run(cfg, run, float(sr), 1.0)
            if policy == "physgraph":
                with open(os.path.join(cfg.run_dir(run), "curve.csv"), "w") as f:
                    f.write("env_steps,budget_share,success,E_t,episodes\n" + "".join(
                        f"{1024 * (k + 1)},{(k + 1) / 4},{v},1.0,32\n" for k, v in enumerate((0, 0.5, 1, 1))))
    table_tool.write_table(cfg)
    md = (tmp_path / "table" / "table.md").read_text()
    assert "| physgraph | 2 | 6 | 100 [" in md and "| mlp | 2 | 6 | 50 [" in md
    assert "| physgraph > mlp | 2 | 0.67 [" in md and "alone" not in md   # one hand: no per-hand aggregate
    assert "count: cut_bread (artimano), spread_bread (artimano). Left out until complete: scoop_bowl (artimano): 1 of 6 runs; pour_mug (artimano): 0 of 6 runs." in md
    with open(tmp_path / "table" / "table.csv") as f:
        rows = {(r["task"], r["row"]): r for r in csv.DictReader(f)}
    cut = rows[("cut_bread", "physgraph")]
    assert (float(cut["SR_low"]), float(cut["SR_high"]), cut["SR_seeds"]) == (0.0, 1.0, "100 / 0 / 100")
    assert float(cut["curve_auc"]) == pytest.approx(0.625) and rows[("cut_bread", "mlp")]["curve_auc"] == ""
    assert "SR (mean actions, curve checks)</text>" in (tmp_path / "table" / "curves_cut_bread_artimano.svg").read_text()
    assert "SR from perturbed frame 0</text>" in (tmp_path / "table" / "curves_cut_bread_artimano.svg").read_text()
    sr_panel = ET.parse(tmp_path / "table" / "curves_cut_bread_artimano.svg").getroot().find(f".//{SVG}svg")
    lines = sr_panel.findall(f".//{SVG}polyline")    # physgraph's curve, then the replay floor dashed
    assert len(lines) == 2 and lines[0].get("stroke-dasharray") is None and lines[1].get("stroke-dasharray")
    assert "zero-action replay (floor)" in ET.tostring(sr_panel, encoding="unicode")
    band = table_tool.curve_series([{"env_steps": [1, 2], "v": [0.0, 1.0]}, {"env_steps": [1, 2], "v": [1.0, 1.0]},
                                    {"env_steps": [1], "v": [0.5]}], "v", interval=True)   # 3 seeds at 1, 2 at 2
    assert band["y"] == [0.5, 1.0] and (band["band_low"], band["band_high"]) == ([0.0, 1.0], [1.0, 1.0])


def test_table_of_several_hands_aggregates_each_hand_alone_and_counts_each_hands_parameters(tmp_path):
    """Two hands of one task: PhysGraph succeeds on ArtiMANO (SR 1, 1, 1) and fails on Inspire (0, 0, 0), the
    MLP the other way round. Pooled, each policy's IQM over the 6 values {0, 0, 0, 1, 1, 1} (the middle four's
    mean) is 50 % and P(physgraph > mlp) = (1 + 0) / 2 = 0.5; per hand 100 % against 0 %, P 1 and 0. The
    parameter counts are those of the policies ppo.py builds for each hand's scene."""
    cfg = _table(tmp_path, "--hands", "artimano,inspire", "--policies", "physgraph,mlp", "--seeds", "0,1,2")
    for hand, policy, sr in [("artimano", "physgraph", 1.0), ("artimano", "mlp", 0.0),
                             ("inspire", "physgraph", 0.0), ("inspire", "mlp", 1.0)]:
        for seed in range(3):
            _fake_finished_run(cfg, table_tool.TableRun("cut_bread", hand, policy, seed), sr, 1.0)
    table_tool.write_table(cfg)
    md = (tmp_path / "table" / "table.md").read_text()
    pooled, artimano, inspire = md.split("## Over all tasks")[1].split("## Parameters")[0].split("alone")
    assert "| physgraph | 2 | 6 | 50 [" in pooled and "| mlp | 2 | 6 | 50 [" in pooled
    assert "| physgraph > mlp | 2 | 0.50 [" in pooled
    assert "| physgraph | 1 | 3 | 100 [" in artimano and "| mlp | 1 | 3 | 0 [" in artimano
    assert "| mlp | 1 | 3 | 100 [" in inspire and "| physgraph | 1 | 3 | 0 [" in inspire
    assert "| physgraph > mlp | 1 | 1.00 [" in artimano and "| physgraph > mlp | 1 | 0.00 [" in inspire
    for hand in ("artimano", "inspire"):
        e = envlib.Env("cut_bread", hand, num_envs=1)
        with torch.device("meta"):   # shapes only: an orthogonal init of the MLP's layers takes seconds
            mlp = pg.count_parameters(ppo.make_policy("mlp", e))
        graph = pg.count_parameters(ppo.make_policy("physgraph", e, "cpu"))
        assert f"| {hand} | cut_bread | {graph:,} | {mlp:,} |" in md

# ---- the run report: tools/report.py ----

REPORT_SECTIONS = ("curves", "evaluation", "attention", "rollout")

REPORT_MAX_BYTES = 2 << 20          # the page stays small enough to mail

BLANK_FRAME_STD = 10.0              # a blank (one-colour) frame has pixel std 0; a scene has far more


@pytest.mark.slow
def test_report_of_a_tiny_run_has_every_section(report_run):
    page = report_run
    assert len(page.encode()) < REPORT_MAX_BYTES
    for key in REPORT_SECTIONS:
        assert f'<section id="{key}">' in page
    assert page.count("<polyline") >= len(report_tool.REPORT_CURVES)                      # one curve per chart
    assert "No evaluation.md in the run folder" in page                              # trained with --no-eval
    for group in ("serial heads", "synergy heads", "global heads"):
        assert f"<h4>{group}</h4>" in page
    for name in (*report_tool.BIAS_TERMS, "[POL]", "rh_state", "rh_thumb3", "lh_pinky1", "spoon", "bread"):
        assert f">{name}<" in page, name                                            # terms and token names
    assert page.count("the most contacts") == 1 and '<p class="facts">Measured over' in page
    assert "No rendered frames:" in page or page.count("zero-action replay</th>") >= 1
    # self-contained: every image inline, nothing to fetch
    assert not re.findall(r'(?:src|href)="(?!data:)', page)


@pytest.mark.slow
def test_a_rendered_frame_is_not_blank(report_run):
    reason = re.search(r"No rendered frames: ([^<]*)", report_run)
    if reason:
        pytest.skip(f"no GL backend: {reason.group(1)}")
    strip = report_run[report_run.index('<section id="rollout">'):]
    frames = re.findall(r'<img src="data:image/png;base64,([^"]+)"', strip)
    assert len(frames) >= 2 * 2                                                     # policy and replay rows
    pixels = _png_pixels(base64.b64decode(frames[0]))
    assert pixels.shape == (report_tool.FRAME_HEIGHT, report_tool.FRAME_WIDTH, 3)
    assert pixels.std() > BLANK_FRAME_STD and len(np.unique(pixels.reshape(-1, 3), axis=0)) > 100


@pytest.mark.slow
def test_training_writes_the_report_and_the_mlp_has_no_attention(tiny_run, tmp_path, monkeypatch):
    page = report_of(tiny_run)                                                     # written by the training
    for key in REPORT_SECTIONS:
        assert f'<section id="{key}">' in page
    assert "<td>mlp, mean</td><td>frame 0 (perturbed)</td>" in page                 # the evaluation table
    assert "The MLP baseline has no attention" in page and "head 0" not in page
    run = str(tmp_path / "no_report")                                               # --no-report: the table only
    assert ppo.main(TINY + ["--steps", "32", "--no-report", "--out", run]) == 0
    assert os.path.exists(os.path.join(run, "evaluation.json")) and not os.path.exists(os.path.join(run, "report.html"))


def test_report_attention_rows_sum_to_one_and_show_the_bias_and_its_terms(policy):
    """The report's maps of one sample: attention rows that sum to one, the bias the attention used
    and its terms (whose sum is the bias: test_bias_terms_sum_to_the_bias); without a bias, no terms."""
    randomise_bias(policy.bias)
    obs = make_obs(1, contacts=[(0, THUMB3, TOOL)])
    maps = report_tool.attention_and_bias(policy, obs)
    torch.testing.assert_close(maps["attention"].sum(-1), torch.ones(CFG.n_heads, T + 1))
    *_, info = policy(obs, return_attention=True)
    torch.testing.assert_close(maps["bias"], info["bias"][0])                         # the bias the attention used
    terms = policy.bias.terms(obs["contact"], obs["pos"])
    assert maps["terms"].keys() == terms.keys()
    for name, term in terms.items():
        torch.testing.assert_close(maps["terms"][name], term[0], msg=name)
    no_bias = pg.PhysGraphPolicy(small_graph(), A, dataclasses.replace(CFG, use_bias=False))
    maps = report_tool.attention_and_bias(no_bias, obs)
    assert "terms" not in maps
    torch.testing.assert_close(maps["attention"].sum(-1), torch.ones(CFG.n_heads, T + 1))
    labels = report_tool.token_labels(small_graph())
    page = report_tool.report_attention_frame(no_bias, obs, labels, report_tool.token_blocks(small_graph()))
    assert "bias terms" not in page and page.count("<h4>") == 3 and ">rh_thumb3<" in page     # three head groups


def test_report_of_a_folder_without_a_checkpoint_exits_2(tmp_path, capfd):
    """--report runs python -m tools.report in a process of its own: its one line reaches stderr."""
    assert ppo.main(["--report", str(tmp_path)]) == 2
    err = capfd.readouterr().err.strip()
    assert f"checkpoint not found: {tmp_path}" in err and len(err.splitlines()) == 1
    assert not os.path.exists(tmp_path / "report.html")


# ---- play: tools/play.py ----

@pytest.mark.slow
def test_play_runs_tools_play_which_refuses_in_one_line_without_a_display(tiny_run, monkeypatch, capfd):
    """--play runs python -m tools.play in a process of its own, from the caller's folder: without a
    display it says so in one line, exit code 2."""
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.chdir(os.path.dirname(tiny_run))
    assert ppo.main(["--play", os.path.join(os.path.basename(tiny_run), "checkpoint.pt")]) == 2
    err = capfd.readouterr().err.strip()
    assert "--play needs a display" in err and len(err.splitlines()) == 1


# ---- bench.py bias: the bias measurements ----

def test_bias_measurements_see_what_the_bias_sees():
    """bench.py bias: contacts and positions move the full policy's actions and never the no-bias
    policy's; a uniform-attention baseline is what it says."""
    torch.manual_seed(0)
    full = pg.PhysGraphPolicy(small_graph(), A, CFG)
    no_bias = pg.PhysGraphPolicy(small_graph(), A, dataclasses.replace(CFG, use_bias=False))
    obs = make_obs(4, contacts=[(0, THUMB3, TOOL), (2, PALM, OBJECT)])
    for model in (full, no_bias):
        model.update_normalizer(obs)
    s_full, s_none = diagnostics.action_sensitivity(full, obs), diagnostics.action_sensitivity(no_bias, obs)
    for key in ("no_contacts", "all_contacts", "positions_1cm"):
        assert s_full[f"sensitivity_{key}"] > 0 and f"sensitivity_{key}" not in s_none   # not its inputs
    assert s_none["sensitivity_tokens_swapped"] > 0
    stats = diagnostics.attention_statistics(full, obs)
    serial = full.graph.lift(torch.nn.functional.pad(full.graph.serial_mask, (0, 1, 0, 1)))[1:]
    assert stats["serial_on_serial_pairs_uniform"] == pytest.approx((serial.sum(-1) / (T + 1)).mean().item())
    assert stats["serial_on_serial_pairs"] > stats["serial_on_serial_pairs_uniform"]


def test_bias_diagnostics_remove_contact_where_the_layout_puts_it():
    """bench.py bias's "contacts removed from the tokens": the link tokens' flag and force with
    `current` tokens, the state tokens' fingertip forces with `release` tokens, nothing else."""
    for tokens in envlib.TOKEN_LAYOUTS:
        e = envlib.Env("spread_bread", num_envs=1, tokens=tokens)
        mask = diagnostics.token_contact_features(e)                             # (T, F)
        kind, cols = (("_link", [e.link_slices["contact"], e.link_slices["contact_force"]]) if tokens == "current"
                      else ("_state", [e.state_slices["tip_force"]]))
        want = torch.zeros_like(mask)
        for t, type_id in enumerate(e.graph["token_type"]):
            if e.graph["token_type_names"][type_id].endswith(kind):
                for c in cols:
                    want[t, c] = True
        assert torch.equal(mask, want) and mask.any()
        assert (diagnostics.token_part_shapes(e) is None) == (tokens != "shape")


def test_bias_diagnostics_swap_the_tool_and_object_shape_codes_and_nothing_else():
    """bench.py bias's "part shapes swapped" (shape layout): the tool token's mass and BPS code become the
    object's and back; a policy that reads them changes its action, one whose weights on them are 0 does not."""
    e = envlib.Env("spread_bread", num_envs=2, tokens="shape")
    tool, part, features = diagnostics.token_part_shapes(e)
    names = e.graph["token_type_names"]
    assert (names[e.graph["token_type"][tool]], names[e.graph["token_type"][part]]) == ("tool", "object")
    obs = e.reset()
    seen = []

    class Spy(torch.nn.Module):   # the tokens each forward sees; the mean action: the tool's first shape feature
        bias = None

        def forward(self, o):
            seen.append(o["tokens"])
            return o["tokens"][:, tool, features][:, :1], None, None
    out = diagnostics.action_sensitivity(Spy(), obs, part_shapes=(tool, part, features))
    swapped = seen[-1]
    assert torch.equal(swapped[:, tool, features], obs["tokens"][:, part, features])
    assert torch.equal(swapped[:, part, features], obs["tokens"][:, tool, features])
    rest = torch.ones_like(swapped, dtype=torch.bool)
    rest[:, [tool, part], features] = False
    assert torch.equal(swapped[rest], obs["tokens"][rest])
    base = obs["tokens"][:, tool, features][:, 0]
    want = (obs["tokens"][:, part, features][:, 0] - base).abs().mean() / base.abs().mean()
    assert out["sensitivity_part_shapes_swapped"] == pytest.approx(want.item()) and want > 0


@pytest.mark.slow
def test_bench_bias_refuses_bad_checkpoints_in_one_line(tiny_run, capsys):
    assert bench.main(["bias", os.path.join(tiny_run, "missing.pt")]) == 2
    assert bench.main(["bias", os.path.join(tiny_run, "checkpoint.pt")]) == 2     # an MLP run
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "not found" in err[0] and "no bias" in err[1]
