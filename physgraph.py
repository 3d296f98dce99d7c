"""PhysGraph: a graph-transformer policy for bimanual dexterous manipulation, plus its two
baselines. One file, torch only, so that it can be copied into another project on its own.

The policy sees one token per rigid body (each hand link, a state token per hand, the tool, the
object), embeds each token with an MLP shared by its token type, prepends a learned [POL] token
and runs a pre-LN transformer whose attention gets a head-specific composite bias B[h], Eq. (7):

    attention[l, h] = softmax(Q K^T / sqrt(d_h) + B[h]) V                     Eq. (6), the paper's numbering

    B[h](u, v) = lambda_sp   * b_sp[h, min(d(u, v), D_max)]                    spatial     Eq. (8)
               + lambda_edge * b_edge[h, tau(u, v)]                            edge        Eq. (9), (10)
               + lambda_geo  * 1[d(u, v) > d0] * w_geo[h] * kappa(u, v)        geometric   Eq. (11), (12)
               + lambda_anat[h] * alpha_ser * S(u, v)   for the serial heads   anatomical  Eq. (13)
               + lambda_anat[h] * alpha_syn * Y(u, v)   for the synergy heads  (global heads: 0)

    d(u, v)     hop distance on the kinematic graph (bones: parent-child links, tool and object
                linked to both palms and to each other)
    tau(u, v)   3 self, else 2 if in contact (per sample), else 1 bone, else 0 disconnected
    kappa(u, v) exp(-|p_u - p_v|^2 / (2 sigma^2)), sigma learnable
    S(u, v)     serial mask: d(u, v) <= 1
    Y(u, v)     synergy mask: same anatomical level (>= 1), same hand, different finger; diagonal

The bias lives on node pairs, is lifted to token pairs by a fixed token -> node index, gets one
learned per-head scalar on the [POL] row and column (Graphormer's virtual token), and is built
once per forward for all layers. The last layer computes [POL]'s query row only (the heads read
[POL] alone). Training runs the fused kernel of the last section (cfg.fused_attention), equal to
plain_attention up to rounding. Why the priors are what they are: docs/policy.md.

Shapes: B samples, N graph nodes, T tokens, T' = T + 1 with [POL] first, H heads, d token width, d_h = d / H
head width, A actions, F features per token row.

Usage:
    policy = PhysGraphPolicy(env.graph, num_actions, PRESETS['cpu'])   # env.graph: see PhysicalGraph
    mean, log_std, value = policy(obs)                  # obs: dict of batch-first tensors
    policy.update_normalizer(obs)                       # on rollout data, after the update that used it
    mean, log_std, value, info = policy(obs, return_attention=True)   # info['attention'], info['bias']
    PhysGraphPolicy(env.graph, num_actions, dataclasses.replace(cfg, use_bias=False))   # baseline: no bias
    MLPPolicy(flat_dim, num_actions)                    # baseline: ManipTrans-style MLP on obs['flat']
"""

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F


# -----------------------------------------------------------------------------
# configuration
@dataclass
class PhysGraphConfig:
    d_model: int = 64                         # token width d
    n_heads: int = 8                          # attention heads H
    n_layers: int = 4                         # transformer layers L
    d_ffn: int = 512                          # hidden width of each layer's feed-forward
    tokenizer_hidden: tuple = (256, 128)      # hidden widths of each token type's SiLU MLP
    action_hidden: tuple = (1024, 512)        # hidden widths of the action-mean MLP on [POL]
    value_hidden: tuple = (512, 256)          # hidden widths of the value MLP on [POL] (size not in the paper)
    d_max: int = 5                            # hop distances are clipped here (d_max + 1 table entries)
    d0: int = 2                               # geometric term only for pairs with hop distance > d0
    n_serial_heads: int = 2                   # heads 0 .. n_serial-1 get the serial bonus
    n_synergy_heads: int = 2                  # the next n_synergy heads get the synergy bonus; rest: global
    serial_prior: float = 3.0                 # initial alpha_ser (priors: docs/policy.md, "Biases that act")
    synergy_prior: float = 3.0                # initial alpha_syn
    contact_prior: float = 2.0                # initial b_edge[:, contact] above the other edge types
    geometric_prior: float = 1.0              # initial w_geo of every head
    sigma_init: float = 0.05                  # initial RBF bandwidth sigma (metres)
    spatial_decay: float = 0.3                # initial b_sp[h, d] = -spatial_decay * d (+ N(0, 0.02))
    use_bias: bool = True                     # False: no-bias ablation (no bias module, no contact/pos)
    contact_edges: bool = True                # False: ablation, the edge term never sees contacts (tau by the bones alone)
    block_init_std: float = 0.1               # std of the transformer layers' initial weights (docs/policy.md, "Biases that act")
    bf16: bool = False                        # tokenizer + transformer matmuls in bf16 on the CPU (autocast)
    log_std_init: float = -3.0                # initial state-independent log std of the actions (ppo's default)
    fused_attention: bool = True              # training attention by the fused kernel (last section); False: plain


PRESETS = {
    # the paper's size (4 x d64, FFN 512, tokenizers 256-128, action 1024-512); value 512-256: its ~51% of ManipTrans
    'paper': PhysGraphConfig(),
    # the fastest 8-head size measured on 2 CPU cores (python bench.py policy; docs/speed.md)
    'cpu': PhysGraphConfig(d_model=32, n_layers=2, d_ffn=128, tokenizer_hidden=(64,),
                           action_hidden=(256, 128), value_hidden=(256, 128)),
}

TABLE_INIT_STD = 0.02       # learned bias tables, [POL] bias and embeddings (Graphormer / nanoGPT)
ACTION_OUT_GAIN = 0.01      # orthogonal gain of the action-mean output: near-zero actions at start
NORM_CLIP = 5.0             # normalised observations are clamped to +-NORM_CLIP
NORM_EPS = 1e-8             # variance floor of the running normaliser
HOP_UNREACHABLE = 1 << 30   # hop distance of disconnected nodes: above any path, d_max and d0
NUM_EDGE_TYPES = 4          # tau: 0 disconnected, 1 bone, 2 contact, 3 self
EDGE_NONE, EDGE_BONE, EDGE_CONTACT, EDGE_SELF = range(NUM_EDGE_TYPES)


def count_parameters(module):
    """Number of learnable scalars in a module."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


# -----------------------------------------------------------------------------
# observation normaliser
class RunningNorm(nn.Module):
    """Running mean / variance of a feature tensor of shape `shape` (float64, parallel Welford
    combine of whole batches); forward returns (x - mean) / std clamped to +-NORM_CLIP, but the
    features where `fixed` (bool, `shape`) is True as they are (the env scaled them). Buffers, so
    that checkpoints carry them. Before the first update it is the identity."""

    def __init__(self, shape, fixed=None):
        super().__init__()
        self.register_buffer('mean', torch.zeros(shape, dtype=torch.float64))
        self.register_buffer('var', torch.ones(shape, dtype=torch.float64))
        self.register_buffer('count', torch.zeros((), dtype=torch.float64))
        self.register_buffer('fixed', torch.zeros(shape, dtype=torch.bool) if fixed is None else
                             torch.as_tensor(fixed, dtype=torch.bool), persistent=False)

    @torch.no_grad()
    def update(self, x, all_reduce=None):
        """Fold a batch x (n, *shape) into the running statistics. `all_reduce`, if given, sums a
        tensor in place over processes (e.g. torch.distributed.all_reduce), so that every process
        folds in the pooled batch of all of them."""
        x = x.reshape(-1, *self.mean.shape).to(torch.float64)    # (n, *shape)
        moments = torch.stack([torch.full_like(self.mean, x.shape[0]), x.sum(0), x.square().sum(0)])
        if all_reduce is not None:
            all_reduce(moments)
        n, total_x, total_x2 = moments                            # each (*shape)
        if n.flatten()[0] == 0:
            return
        batch_mean = total_x / n
        batch_var = (total_x2 / n - batch_mean.square()).clamp_min(0.0)
        total = self.count + n
        delta = batch_mean - self.mean
        m2 = self.var * self.count + batch_var * n + delta.square() * self.count * n / total
        self.mean += delta * n / total
        self.var.copy_(m2 / total)
        self.count.copy_(total.flatten()[0])

    def forward(self, x, index=None):
        """x (..., *shape), or with `index` (..., len(index)): the features at those flat indices."""
        mean, var = (self.mean, self.var) if index is None else (self.mean.flatten()[index], self.var.flatten()[index])
        mean, std = mean.to(x.dtype), (var + NORM_EPS).sqrt().to(x.dtype)
        fixed = self.fixed if index is None else self.fixed.flatten()[index]
        return torch.where(fixed, x, ((x - mean) / std).clamp(-NORM_CLIP, NORM_CLIP))


# -----------------------------------------------------------------------------
# the physical graph: static buffers built once from the env's description
class PhysicalGraph(nn.Module):
    """Static node- and token-space buffers derived from the env's graph description (a dict of
    lists / numpy arrays): node_names (N), bone_edges (E, 2), node_finger (N,) 0..4 or -1,
    node_level (N,) 0 palm, 1..3 along a finger, -1 tool/object, node_side (N,) 0 right, 1 left,
    -1 tool/object, token_type (T,), token_type_names, token_node (T,), token_dim (per type), and
    optionally token_fixed (per type: the features the env gives at fixed scales, not normalised).

    Node space is extended by one virtual [POL] node at index N, so that one index gather lifts
    a node-space bias with its [POL] row and column to the token space (T + 1 tokens, [POL]
    first). Buffers are not persistent: they follow from the graph, not from training."""

    def __init__(self, graph, d_max, d0):
        super().__init__()
        def as_long(key):
            return torch.as_tensor(graph[key], dtype=torch.long)
        self.node_names = list(graph['node_names'])
        self.token_type_names = list(graph['token_type_names'])
        self.token_dim = [int(n) for n in graph['token_dim']]
        bone_edges = as_long('bone_edges').reshape(-1, 2)
        finger, level, side = as_long('node_finger'), as_long('node_level'), as_long('node_side')
        token_type, token_node = as_long('token_type'), as_long('token_node')
        N, T = len(self.node_names), len(token_type)
        assert finger.shape == level.shape == side.shape == (N,), 'one finger/level/side per node'
        assert token_node.shape == (T,) and 0 <= token_node.min() and token_node.max() < N
        assert 0 <= token_type.min() and token_type.max() < len(self.token_type_names) == len(self.token_dim)
        assert 0 <= bone_edges.min() and bone_edges.max() < N
        self.num_nodes, self.num_tokens = N, T
        F_max = max(self.token_dim)                                         # features per token row

        # hop distance by Floyd-Warshall over the undirected bones; unreachable pairs stay far
        hop = torch.full((N, N), HOP_UNREACHABLE, dtype=torch.long)
        hop[bone_edges[:, 0], bone_edges[:, 1]] = 1
        hop[bone_edges[:, 1], bone_edges[:, 0]] = 1
        hop.fill_diagonal_(0)
        for k in range(N):
            hop = torch.minimum(hop, hop[:, k:k + 1] + hop[k:k + 1, :])
        self_pair = torch.eye(N, dtype=torch.bool)
        edge_type = torch.full((N, N), EDGE_NONE, dtype=torch.long)       # static part of tau
        edge_type[hop == 1] = EDGE_BONE
        edge_type[self_pair] = EDGE_SELF
        same_level_other_finger = ((level[:, None] == level[None, :]) & (level[:, None] >= 1)
                                   & (side[:, None] == side[None, :]) & (side[:, None] >= 0)
                                   & (finger[:, None] != finger[None, :]))
        self.register_buffer('hop_distance', hop.clamp(max=d_max), persistent=False)  # (N, N) 0..d_max, Eq. (8)
        self.register_buffer('edge_type', edge_type, persistent=False)                # (N, N) 0, 1 or 3, Eq. (9)
        self.register_buffer('serial_mask', (hop <= 1).float(), persistent=False)     # (N, N) S, Eq. (13)
        self.register_buffer('synergy_mask', (same_level_other_finger | self_pair).float(),
                             persistent=False)                                         # (N, N) Y, Eq. (13)
        self.register_buffer('geometric_gate', (hop > d0).float(), persistent=False)  # (N, N), unclipped hop, Eq. (12)
        self.register_buffer('pol_mask', 1 - self.extend(torch.ones(N, N)), persistent=False)   # (N+1, N+1)
        # token index 0 is [POL] -> virtual node N; token t + 1 -> token_node[t]
        token_to_node = torch.cat([torch.tensor([N]), token_node])                    # (T',)
        self.register_buffer('token_to_node', token_to_node, persistent=False)
        pair_index = token_to_node[:, None] * (N + 1) + token_to_node[None, :]        # (T', T') into (N+1)^2
        self.register_buffer('token_pair_index', pair_index.flatten(), persistent=False)
        # tokens grouped by type, so that each type's tokenizer runs once over all its tokens
        order = torch.argsort(token_type, stable=True)
        self.register_buffer('type_order_inverse', torch.argsort(order), persistent=False)
        self.tokens_per_type = torch.bincount(token_type, minlength=len(self.token_dim)).tolist()
        # each token's own features (the first token_dim[type] of its row) in type order: one gather drops the padding
        feature_index = [t * F_max + f for t in order.tolist() for f in range(self.token_dim[token_type[t]])]
        self.register_buffer('feature_index', torch.tensor(feature_index), persistent=False)   # (n_features,)
        fixed = graph.get('token_fixed', [[]] * len(self.token_dim))     # per type: features at fixed scales
        self.token_fixed = torch.tensor([[f in fixed[k] for f in range(F_max)] for k in token_type.tolist()])  # (T, F)

    @staticmethod
    def extend(x):
        """(..., N, N) node pairs -> (..., N+1, N+1) extended node space, 0 on [POL]'s row and column."""
        return F.pad(x, (0, 1, 0, 1))

    def lift(self, x):
        """(..., N+1, N+1) extended node space -> (..., T', T') token space ([POL] first)."""
        Tp = len(self.token_to_node)
        return x.flatten(-2)[..., self.token_pair_index].unflatten(-1, (Tp, Tp))

    def lift_contact(self, contact):
        """(B, N, N) bool node contacts -> (B, T', T') float, 0 on the [POL] row and column."""
        return self.lift(self.extend(contact.float()))


# -----------------------------------------------------------------------------
# the composite bias (its own module, as in Graphormer; attention only adds it)
class CompositeBias(nn.Module):
    """The paper's composite attention bias, Eq. (7) (section IV), the formula at the top of the file."""

    def __init__(self, graph: PhysicalGraph, cfg: PhysGraphConfig):
        super().__init__()
        H = cfg.n_heads
        n_special = cfg.n_serial_heads + cfg.n_synergy_heads
        assert n_special <= H, 'serial + synergy heads must fit in n_heads'
        self.graph = graph
        self.n_heads, self.n_serial, self.n_synergy = H, cfg.n_serial_heads, cfg.n_synergy_heads
        hops = torch.arange(cfg.d_max + 1, dtype=torch.float32)
        self.spatial_table = nn.Parameter(-cfg.spatial_decay * hops
                                          + torch.randn(H, cfg.d_max + 1) * TABLE_INIT_STD)  # b_sp
        edge_prior = torch.zeros(NUM_EDGE_TYPES)
        edge_prior[EDGE_CONTACT] = cfg.contact_prior
        self.edge_table = nn.Parameter(edge_prior + torch.randn(H, NUM_EDGE_TYPES) * TABLE_INIT_STD)  # b_edge
        self.pol_bias = nn.Parameter(torch.randn(H) * TABLE_INIT_STD)                       # [POL] row/col
        self.geometric_weight = nn.Parameter(torch.full((H,), cfg.geometric_prior))         # w_geo
        self.log_sigma = nn.Parameter(torch.tensor(math.log(cfg.sigma_init)))               # sigma > 0
        self.lambda_spatial = nn.Parameter(torch.tensor(1.0))
        self.lambda_edge = nn.Parameter(torch.tensor(1.0))
        self.lambda_geometric = nn.Parameter(torch.tensor(1.0))
        # only specialised heads have a lambda_anat: a global head's would never get a gradient
        self.lambda_anatomical = nn.Parameter(torch.ones(n_special))
        self.alpha_serial = nn.Parameter(torch.tensor(cfg.serial_prior))
        self.alpha_synergy = nn.Parameter(torch.tensor(cfg.synergy_prior))

    def forward(self, contact, pos):
        """Eq. (7), the sum of the terms: contact (B, N, N) bool, pos (B, N, 3) metres -> bias (B, H, T', T')."""
        t = self.terms(contact, pos)
        return t['spatial'] + t['edge'] + t['geometric'] + t['anatomical'] + t['pol']

    def terms(self, contact=None, pos=None):
        """The bias term by term, {name: (B, H, T', T')}: the four terms on node pairs lifted to token
        pairs (0 on [POL]'s row and column), and [POL]'s scalar there. Without contact: the edge term
        by the static tau (bones, self); without pos: no geometric term; without either: each (H, T', T')."""
        g, H, zeros = self.graph, self.n_heads, self.lambda_anatomical.new_zeros
        batch = pos if pos is not None else contact                         # (B, N, ..) or None
        B, N = (None, g.num_nodes) if batch is None else batch.shape[:2]
        assert N == g.num_nodes and (contact is None or contact.shape == (B, N, N)), 'contact/pos do not match the graph'
        tau = g.edge_type                                                   # Eq. (9): (N, N) bones and self
        if contact is not None:                                             # Eq. (9) with contact: (B, N, N)
            tau = tau.masked_fill(contact & (tau != EDGE_SELF), EDGE_CONTACT)
        serial = torch.cat([self.lambda_anatomical[:self.n_serial] * self.alpha_serial, zeros(H - self.n_serial)])
        synergy = torch.cat([zeros(self.n_serial), self.lambda_anatomical[self.n_serial:] * self.alpha_synergy,
                             zeros(H - self.n_serial - self.n_synergy)])   # (H,) each, 0 on the global heads
        on_nodes = {'spatial': self.lambda_spatial * self.spatial_table[:, g.hop_distance],   # Eq. (8): (H, N, N)
                    'edge': self.lambda_edge * self.edge_table[:, tau].movedim(0, -3)}    # Eq. (10): ([B,] H, N, N)
        if pos is not None:                                                 # Eq. (12): (B, H, N, N)
            gated_kernel = g.geometric_gate * self.rbf(pos)                 # (B, N, N)
            on_nodes['geometric'] = self.lambda_geometric * self.geometric_weight[:, None, None] * gated_kernel[:, None]
        on_nodes['anatomical'] = (serial[:, None, None] * g.serial_mask                # Eq. (13): (H, N, N)
                                  + synergy[:, None, None] * g.synergy_mask)
        out = {name: g.lift(g.extend(term)) for name, term in on_nodes.items()}
        out['pol'] = g.lift(self.pol_bias[:, None, None] * g.pol_mask)      # (H, T', T')
        return out if batch is None else {k: v.expand(B, H, -1, -1) for k, v in out.items()}

    def rbf(self, pos):
        """Eq. (11), kappa: positions (B, P, 3) of P points (nodes or tokens) -> (B, P, P) exp(-|p_u - p_v|^2 / (2 sigma^2))."""
        pos = pos.to(self.log_sigma.dtype)
        # exact pairwise distances (not the |a|^2 + |b|^2 - 2ab shortcut)
        sq_dist = torch.cdist(pos, pos, compute_mode='donot_use_mm_for_euclid_dist').square()
        return torch.exp(sq_dist * (-0.5 / self.log_sigma.exp() ** 2))


# -----------------------------------------------------------------------------
# attention, tokenizer and transformer
def plain_attention(q, k, v, bias=None):
    """softmax(q k^T / sqrt(d_h) + bias) v per head, in fp32 (also under autocast): q (B, H, T_q,
    d_h) of T_q query tokens, k and v (B, H, T', d_h), bias broadcastable to (B, H, T_q, T') or
    None -> y (B, H, T_q, d_h) fp32, attention (B, H, T_q, T')."""
    with torch.autocast('cpu', enabled=False):
        q, k, v = q.float(), k.float(), v.float()
        logits = q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1])          # (B, H, T_q, T')
        if bias is not None:
            logits = logits + bias
        attention = logits.softmax(-1)
        return attention @ v, attention


def layer_init(layer, gain=math.sqrt(2)):
    """CleanRL's init: orthogonal weight with this gain, zero bias."""
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def mlp(sizes, activation, out_gain=1.0):
    """Linear layers of the given sizes with `activation` between them (none after the last),
    orthogonally initialised: gain sqrt(2) on hidden layers, `out_gain` on the output."""
    layers = []
    for i in range(len(sizes) - 1):
        last = i == len(sizes) - 2
        layers.append(layer_init(nn.Linear(sizes[i], sizes[i + 1]), out_gain if last else math.sqrt(2)))
        if not last:
            layers.append(activation())
    return nn.Sequential(*layers)


class Tokenizer(nn.Module):
    """Eq. (3): h_i = LN(f_type(i)(x_i) + e_i), one SiLU MLP per token type (shared by all tokens
    of that type, reading only that type's features) and a learned per-token embedding e_i."""

    def __init__(self, graph: PhysicalGraph, cfg: PhysGraphConfig):
        super().__init__()
        self.graph = graph
        # orthogonal (gain 1 out), so that token content starts O(1) beside the small embedding
        self.type_mlps = nn.ModuleList(mlp([dim, *cfg.tokenizer_hidden, cfg.d_model], nn.SiLU)
                                       for dim in graph.token_dim)
        self.token_embedding = nn.Parameter(torch.randn(graph.num_tokens, cfg.d_model) * TABLE_INIT_STD)
        self.ln = nn.LayerNorm(cfg.d_model)

    def forward(self, features):
        """features (B, n_features) normalised, the graph's feature_index layout -> (B, T, d)."""
        g = self.graph
        of_type = features.split([n * dim for n, dim in zip(g.tokens_per_type, g.token_dim)], 1)
        embedded = [f(x.unflatten(1, (n, dim)))                             # (B, T_type, dim) -> (B, T_type, d)
                    for f, x, n, dim in zip(self.type_mlps, of_type, g.tokens_per_type, g.token_dim) if n]
        h = torch.cat(embedded, 1).index_select(1, g.type_order_inverse)   # (B, T, d) token order
        return self.ln(h + self.token_embedding)


class SelfAttention(nn.Module):

    def __init__(self, cfg: PhysGraphConfig):
        super().__init__()
        assert cfg.d_model % cfg.n_heads == 0
        self.n_heads = cfg.n_heads
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model)

    def forward(self, x, bias, fused=False):
        """x (B, T', d), bias (B, H, T', T') or None -> (B, T', d), attention (B, H, T', T');
        fused: by the fused kernel (one matmul for q, k, v), bias BiasParts or None, attention None."""
        B, Tp, d = x.shape
        if fused:                                                           # the fused kernel (last section)
            q, k, v = self.qkv(x).view(B, Tp, 3, self.n_heads, -1).permute(2, 0, 3, 1, 4)   # each (B, H, T', d_h)
            y, attention = BiasedAttention.apply(q, k, v, *(bias or (None, None, None))), None
        else:                                                               # the plain formula
            y, attention = plain_attention(*self.heads(x, Tp), bias)
        return self.proj(y.to(x.dtype).transpose(1, 2).reshape(B, Tp, d)), attention

    def heads(self, x, n_queries):
        """x (B, T', d) -> q (B, H, n_queries, d_h) of the first n_queries tokens, k, v (B, H, T', d_h)."""
        B, Tp, d = x.shape
        H, dh = self.n_heads, d // self.n_heads
        w, b = self.qkv.weight, self.qkv.bias                               # rows: q, k, v
        q = F.linear(x[:, :n_queries], w[:d], b[:d]).view(B, n_queries, H, dh).transpose(1, 2)
        k, v = F.linear(x, w[d:], b[d:]).view(B, Tp, 2, H, dh).permute(2, 0, 3, 1, 4)
        return q, k, v


class Block(nn.Module):
    """Pre-LN transformer layer: x + attn(LN(x)), then x + FFN(LN(x))."""

    def __init__(self, cfg: PhysGraphConfig):
        super().__init__()
        self.ln_attention = nn.LayerNorm(cfg.d_model)
        self.attention = SelfAttention(cfg)
        self.ln_ffn = nn.LayerNorm(cfg.d_model)
        self.ffn = mlp([cfg.d_model, cfg.d_ffn, cfg.d_model], nn.GELU)

    def forward(self, x, bias, fused=False):
        """x (B, T', d) -> (B, T', d), attention (B, H, T', T') or None (see SelfAttention)."""
        y, attention = self.attention(self.ln_attention(x), bias, fused)
        x = x + y
        return x + self.ffn(self.ln_ffn(x)), attention

    def pol_query(self, x, pol_bias_row):
        """The layer's output for [POL] alone, x (B, T', d) -> (B, 1, d): [POL]'s query row against
        every token's key and value, by plain_attention with pol_bias_row (.., H, 1, T') or None."""
        a, z = self.attention, self.ln_attention(x)
        y, _ = plain_attention(*a.heads(z, 1), pol_bias_row)                # (B, H, 1, d_h)
        x = x[:, :1] + a.proj(y.to(z.dtype).transpose(1, 2).flatten(2))
        return x + self.ffn(self.ln_ffn(x))


# -----------------------------------------------------------------------------
# policies
class PhysGraphPolicy(nn.Module):
    """Graph-transformer actor-critic. forward(obs) -> mean (B, A), log_std (A,), value (B,).
    obs: 'tokens' (B, T, F); with cfg.use_bias also 'contact' (B, N, N) bool and 'pos' (B, N, 3)."""

    def __init__(self, graph, num_actions, cfg: PhysGraphConfig = None):
        super().__init__()
        self.cfg = cfg = cfg or PhysGraphConfig()
        self.graph = PhysicalGraph(graph, cfg.d_max, cfg.d0)
        g = self.graph
        self.token_norm = RunningNorm((g.num_tokens, max(g.token_dim)), g.token_fixed)   # per token, per feature
        self.tokenizer = Tokenizer(g, cfg)
        self.pol_token = nn.Parameter(torch.randn(1, 1, cfg.d_model) * TABLE_INIT_STD)   # e_POL
        self.bias = CompositeBias(g, cfg) if cfg.use_bias else None
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.ln_final = nn.LayerNorm(cfg.d_model)
        self.action_mean = mlp([cfg.d_model, *cfg.action_hidden, num_actions], nn.SiLU, ACTION_OUT_GAIN)
        self.value = mlp([cfg.d_model, *cfg.value_hidden, 1], nn.SiLU)
        self.log_std = nn.Parameter(torch.full((num_actions,), cfg.log_std_init))
        self._init_transformer()

    def _init_transformer(self):
        # the transformer normal(block_init_std) (nanoGPT's layout, a larger std: attention acts from the start)
        for m in self.blocks.modules():
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, std=self.cfg.block_init_std)
                nn.init.zeros_(m.bias)
        for block in self.blocks:
            for proj in (block.attention.proj, block.ffn[-1]):
                nn.init.normal_(proj.weight, std=self.cfg.block_init_std / math.sqrt(2 * self.cfg.n_layers))

    @torch.no_grad()
    def update_normalizer(self, obs, all_reduce=None):
        self.token_norm.update(obs['tokens'], all_reduce)

    def forward(self, obs, return_attention=False):
        """return_attention: every layer whole by the plain formula, and a fourth output
        {'attention': per layer (B, H, T', T'), 'bias': (B, H, T', T') or None}."""
        B, *token_shape = obs['tokens'].shape
        assert tuple(token_shape) == self.token_norm.mean.shape, \
            f"obs['tokens'] is (B, {token_shape}), the graph wants (B, {list(self.token_norm.mean.shape)})"
        index = self.graph.feature_index
        features = self.token_norm(obs['tokens'].flatten(1)[:, index], index)   # (B, n_features)
        fused = self.cfg.fused_attention and not return_attention          # the maps need the plain formula
        bias = None                                                         # the no-bias baseline
        if self.bias is not None:                                           # Eq. (7), once for all layers
            assert 'contact' in obs and 'pos' in obs, "the full PhysGraph needs obs['contact'] and obs['pos']"
            contact, pos = obs['contact'], obs['pos']
            if not self.cfg.contact_edges:                                  # ablation: no contact edges
                contact = torch.zeros_like(contact)
            bias = BiasParts.of(self.bias, contact, pos) if fused else self.bias(contact, pos)   # (B, H, T', T')
        # tokenizer and transformer matmuls in bf16 where asked; normaliser, bias, softmax, LayerNorm, heads fp32
        with torch.autocast('cpu', torch.bfloat16, enabled=self.cfg.bf16 and features.device.type == 'cpu'):
            h = torch.cat([self.pol_token.expand(B, -1, -1), self.tokenizer(features)], 1)   # (B, T', d)
            if return_attention:                    # the plain formula, every layer whole, with its map
                attentions = []
                for block in self.blocks:
                    h, attention = block(h, bias)
                    attentions.append(attention)
            elif fused:                             # the fused kernel; [POL]'s row: static (channels are 0 there)
                for block in self.blocks[:-1]:
                    h = block(h, bias, fused=True)[0]
                h = self.blocks[-1].pol_query(h, None if bias is None else bias.static[:, :1])   # (B, 1, d)
            else:                                   # the plain formula
                for block in self.blocks[:-1]:
                    h = block(h, bias)[0]
                h = self.blocks[-1].pol_query(h, None if bias is None else bias[:, :, :1])       # (B, 1, d)
        pol = self.ln_final(h[:, 0].float())                                # (B, d)
        out = self.action_mean(pol), self.log_std, self.value(pol).squeeze(-1)
        return (*out, {'attention': attentions, 'bias': bias}) if return_attention else out


class MLPPolicy(nn.Module):
    """ManipTrans-style baseline on obs['flat']: encoder 3 x 512 -> 256 (SiLU), trunk
    512-128-64 (ELU) shared by a linear action-mean head and a linear value head."""

    def __init__(self, flat_dim, num_actions, encoder=(512, 512, 512, 256), trunk=(512, 128, 64),
                 log_std_init=PhysGraphConfig.log_std_init, fixed=None):
        super().__init__()
        self.flat_norm = RunningNorm((flat_dim,), fixed)                   # fixed (flat_dim,): not normalised
        self.encoder = nn.Sequential(mlp([flat_dim, *encoder], nn.SiLU, math.sqrt(2)), nn.SiLU())
        self.trunk = nn.Sequential(mlp([encoder[-1], *trunk], nn.ELU, math.sqrt(2)), nn.ELU())
        self.action_mean = layer_init(nn.Linear(trunk[-1], num_actions), ACTION_OUT_GAIN)
        self.value = layer_init(nn.Linear(trunk[-1], 1), 1.0)
        self.log_std = nn.Parameter(torch.full((num_actions,), log_std_init))

    @torch.no_grad()
    def update_normalizer(self, obs, all_reduce=None):
        self.flat_norm.update(obs['flat'], all_reduce)

    def forward(self, obs, return_attention=False):
        assert not return_attention, 'the MLP has no attention'
        z = self.trunk(self.encoder(self.flat_norm(obs['flat'])))           # (B, 64)
        return self.action_mean(z), self.log_std, self.value(z).squeeze(-1)


# =============================================================================
# the fused attention kernel (cfg.fused_attention, training): plain_attention a batch chunk at a
# time, with a hand-written backward (the tests hold the two equal)
ATTENTION_CHUNK = 1 << 18   # logits per chunk (c * H * T'^2 floats): a chunk's ops stay in cache


class BiasParts(NamedTuple):
    """CompositeBias, Eq. (7), regrouped for the fused kernel: bias[b, h] = static[h] + sum_c coef[h, c] *
    channels[b, c]. A contact turns a pair's edge term lambda_edge * b_edge[h, tau] (Eq. (10), tau 0 or 1,
    in static) into lambda_edge * b_edge[h, 2], so it adds lambda_edge * (b_edge[h, 2] - b_edge[h, tau]);
    the geometric term, Eq. (12), is lambda_geo * w_geo[h] times one gated kernel map per sample."""
    static: torch.Tensor        # (H, T', T') spatial, static edge, anatomical and [POL] terms
    coef: torch.Tensor          # (H, 3) per-head weights of the per-sample channels
    channels: torch.Tensor      # (B, 3, T', T') contact on unconnected pairs, on bones, gated kernel

    @classmethod
    def of(cls, bias: CompositeBias, contact, pos):
        """contact (B, N, N) bool, pos (B, N, 3) metres -> the parts of bias(contact, pos), the
        channels built on token pairs (gathering the inputs is cheaper than gathering products)."""
        g, (B, N) = bias.graph, pos.shape[:2]
        assert N == g.num_nodes and contact.shape == (B, N, N), 'contact/pos do not match the graph'
        # the pairs where a contact turns tau 0 (resp. 1) into 2, never self pairs: (2, T', T')
        turned = g.lift(g.extend(torch.stack([g.edge_type == EDGE_NONE, g.edge_type == EDGE_BONE]).float()))
        kappa = bias.rbf(F.pad(pos, (0, 0, 0, 1))[:, g.token_to_node])     # (B, T', T'), [POL] at the origin
        channels = torch.cat([g.lift_contact(contact)[:, None] * turned,    # (B, 2, T', T')
                              (kappa * g.lift(g.extend(g.geometric_gate)))[:, None]], 1)   # (B, 3, T', T')
        b_edge = bias.edge_table
        coef = torch.stack([bias.lambda_edge * (b_edge[:, EDGE_CONTACT] - b_edge[:, EDGE_NONE]),
                            bias.lambda_edge * (b_edge[:, EDGE_CONTACT] - b_edge[:, EDGE_BONE]),
                            bias.lambda_geometric * bias.geometric_weight], 1)   # (H, 3)
        t = bias.terms()                                                    # the static ones, each (H, T', T')
        return cls(t['spatial'] + t['edge'] + t['anatomical'] + t['pol'], coef, channels)


class BiasedAttention(torch.autograd.Function):
    """y = softmax(q k^T / sqrt(d_h) + B) v per head: plain_attention's formula, with the bias given as
    BiasParts. Fused: the batch is cut into chunks whose logits fit in cache, the bias B = static + coef @
    channels is mixed per chunk and its gradient reduced per chunk to d static (sum over b of dL/dB), d coef
    (dL/dB against channels) and d channels (coef^T dL/dB), so the (B, H, T', T') bias and its gradient are
    never stored; only the softmax p is kept. q, k, v (B, H, T', d_h) -> y (B, H, T', d_h); fp32 under autocast."""

    @staticmethod
    @torch.amp.custom_fwd(device_type='cpu', cast_inputs=torch.float32)   # under autocast: fp32 inside
    def forward(ctx, q, k, v, static, coef, channels):
        B, H, Tp, dh = q.shape
        q, k, v = (x.reshape(B * H, Tp, dh) for x in (q, k, v))             # one copy each
        q = q * (1.0 / math.sqrt(dh))
        p = q.new_empty(B * H, Tp, Tp)                                     # softmax, kept for backward
        y = q.new_empty(B * H, Tp, dh)
        for s, n in _chunks(B, H, Tp):                                      # s: samples, n: (b, h) rows
            logits = torch.bmm(q[n], k[n].transpose(1, 2))                  # (c*H, T', T')
            if static is not None:                                          # + static[h] + coef[h] . channels[b]
                c = s.stop - s.start
                bias = torch.baddbmm(static.view(1, H, Tp * Tp), coef.expand(c, -1, -1),
                                     channels[s].reshape(c, 3, Tp * Tp))    # (c, H, T'^2)
                logits += bias.view(c * H, Tp, Tp)
            torch.softmax(logits, -1, out=p[n])
            torch.bmm(p[n], v[n], out=y[n])
        ctx.save_for_backward(q, k, v, p, coef, channels)
        ctx.has_bias = static is not None
        return y.view(B, H, Tp, dh)

    @staticmethod
    @torch.amp.custom_bwd(device_type='cpu')
    def backward(ctx, dy):
        q, k, v, p, coef, channels = ctx.saved_tensors
        B, H, Tp, dh = dy.shape
        dy = dy.to(q.dtype).reshape(B * H, Tp, dh)
        dq, dk, dv = torch.empty_like(q), torch.empty_like(k), torch.empty_like(v)
        dstatic = dcoef = dchannels = None
        if ctx.has_bias:
            dstatic, dcoef = q.new_zeros(H, Tp * Tp), torch.zeros_like(coef)
            dchannels = torch.empty_like(channels)
        for s, n in _chunks(B, H, Tp):
            dp = torch.bmm(dy[n], v[n].transpose(1, 2))                    # dL/dp
            dlogits = dp.sub_((dp * p[n]).sum(-1, keepdim=True)).mul_(p[n])   # p * (dp - sum_j p dp)
            torch.bmm(dlogits, k[n], out=dq[n])
            torch.bmm(dlogits.transpose(1, 2), q[n], out=dk[n])
            torch.bmm(p[n].transpose(1, 2), dy[n], out=dv[n])
            if ctx.has_bias:                                                # dL/dB = dlogits
                c = s.stop - s.start
                dbias = dlogits.view(c, H, Tp * Tp)
                dstatic += dbias.sum(0)
                dcoef += torch.bmm(dbias, channels[s].reshape(c, 3, Tp * Tp).transpose(1, 2)).sum(0)
                dchannels[s] = torch.bmm(coef.t().expand(c, -1, -1), dbias).view(c, 3, Tp, Tp)
        dq *= 1.0 / math.sqrt(dh)                                           # q was scaled in forward; dk already is
        shape = (B, H, Tp, dh)
        return (dq.view(shape), dk.view(shape), dv.view(shape),
                None if dstatic is None else dstatic.view(H, Tp, Tp), dcoef, dchannels)


def _chunks(B, H, Tp):
    """(samples, their (sample, head) rows) slices of at most ATTENTION_CHUNK logits each."""
    c = max(1, ATTENTION_CHUNK // (H * Tp * Tp))
    for b in range(0, B, c):
        e = min(b + c, B)
        yield slice(b, e), slice(b * H, e * H)
