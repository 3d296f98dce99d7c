"""Do the biases act? What a policy's biases do, measured over the observations of its own
rollout: attention shares per head group, the action's sensitivity to the bias inputs (contacts,
positions) and, for scale, to the tokens, and the bias parameters' values. `python bench.py bias
CHECKPOINT` prints them beside a fresh policy of the same seed; the run report shows them.
"""

import torch

import physgraph
import ppo


# ---------------------------------------------------------------------------------------------
# Do the biases act? Measured on a policy over the observations of its own rollout

SENSITIVITY_SHIFT_M = 0.01   # node positions moved by 1 cm (random direction per node and sample)


@torch.no_grad()
def collect_observations(policy, args, envs=16, steps=96, every=8, seed=0):
    """Observations of a mean-action rollout of `policy` on args' task from random start frames,
    one batch every `every` steps: dict of (envs * steps // every, ...) tensors."""
    env = ppo.open_env(args, num_envs=envs, seed=seed, random_start=True)
    obs, kept = env.reset(), []
    for k in range(steps):
        if k % every == 0:
            kept.append({key: v.clone() for key, v in obs.items()})
        obs = env.step(policy(obs)[0].clamp(-1, 1))[0]
    return {key: torch.cat([o[key] for o in kept]) for key in kept[0]}


def _token_mask(graph, node_mask):
    """(N, N) node-pair mask -> (T', T') token-pair mask, 0 on the [POL] row and column."""
    return graph.lift(torch.nn.functional.pad(node_mask.float(), (0, 1, 0, 1)))


def head_groups(cfg):
    """Head indices of the serial, synergy and global groups."""
    serial, synergy = cfg.n_serial_heads, cfg.n_synergy_heads
    return {"serial": list(range(serial)), "synergy": list(range(serial, serial + synergy)),
            "global": list(range(serial + synergy, cfg.n_heads))}


def acting_layer(cfg):
    """The last layer whose token rows reach the action: the one before the last, since the last
    layer computes [POL]'s query row only in the policy's forward (layer 0 with a single layer)."""
    return max(cfg.n_layers - 2, 0)


@torch.no_grad()
def attention_statistics(policy, obs, layer=None):
    """Where a layer's heads put their attention, over the token rows (not [POL]'s): the share of
    each row's mass on pairs with hop distance <= 1 (serial pairs), on synergy pairs (same level,
    same hand, other finger, or self) and, over rows with a contact, on the pairs in contact;
    each beside the share a uniform head would give the same rows. Means over heads of a group.
    layer None: acting_layer (the last layer's token rows are never computed in training)."""
    g = policy.graph
    if layer is None:
        layer = acting_layer(policy.cfg)
    attention = policy(obs, return_attention=True)[3]["attention"][layer][:, :, 1:]   # (B, H, T, T')
    B, H, T, Tp = attention.shape
    pairs = {"serial_pairs": _token_mask(g, g.serial_mask)[1:], "synergy_pairs": _token_mask(g, g.synergy_mask)[1:]}
    contact = g.lift_contact(obs["contact"])[:, 1:]                        # (B, T, T')
    out = {}
    for group, heads in head_groups(policy.cfg).items():
        if not heads:
            continue
        a = attention[:, heads]                                            # (B, h, T, T')
        for name, mask in pairs.items():
            out[f"{group}_on_{name}"] = (a * mask).sum(-1).mean().item()
            out[f"{group}_on_{name}_uniform"] = (mask.sum(-1) / Tp).mean().item()
        rows = contact.sum(-1) > 0                                         # (B, T) rows with a contact
        if rows.any():
            on_contact = (a * contact[:, None]).sum(-1)                    # (B, h, T)
            out[f"{group}_on_contact"] = on_contact.permute(0, 2, 1)[rows].mean().item()
            out[f"{group}_on_contact_uniform"] = (contact.sum(-1)[rows] / Tp).mean().item()
    return out


def token_contact_features(env):
    """(T, F) bool: where contact sits in env's tokens: the link tokens' contact flag and force
    (`current` layout), or the state tokens' fingertip forces (`release`; env.link_layout, state_layout)."""
    graph = env.graph
    T, F = len(graph["token_type"]), max(graph["token_dim"])
    mask = torch.zeros(T, F, dtype=torch.bool)
    kind, slices, names = (("_link", env.link_slices, ("contact", "contact_force")) if env.tokens == "current"
                           else ("_state", env.state_slices, ("tip_force",)))
    rows = [i for i, t in enumerate(graph["token_type"]) if graph["token_type_names"][t].endswith(kind)]
    for name in names:
        mask[rows, slices[name]] = True
    return mask


def token_part_shapes(env):
    """(tool token, object token, the shape features' slice) of env's tokens (`shape` layout), else None."""
    if env.tokens != "shape":
        return None
    rows = [list(env.graph["token_type"]).index(env.graph["token_type_names"].index(n)) for n in ("tool", "object")]
    return rows[0], rows[1], env.part_slices["shape"]


@torch.no_grad()
def action_sensitivity(policy, obs, seed=0, token_contact=None, part_shapes=None):
    """Mean |change of the mean action| when the bias inputs change, relative to the mean |action|:
    every contact removed, every pair set in contact, every node moved 1 cm; and, for scale, the
    tokens swapped with another sample's (contacts and positions kept). With `token_contact` (the
    (T, F) mask of token_contact_features) also the contacts removed from the tokens instead: the
    same information on the other path into the policy. With `part_shapes` (token_part_shapes) also
    the tool's and the object's shape features (mass and BPS code) swapped: does the policy read them?"""
    base = policy(obs)[0]                                                  # (B, A)
    scale = base.abs().mean().item()
    generator = torch.Generator().manual_seed(seed)
    direction = torch.randn(obs["pos"].shape, generator=generator)
    direction = direction / direction.norm(dim=-1, keepdim=True)           # (B, N, 3) unit vectors
    N = obs["contact"].shape[-1]
    changed = {
        "no_contacts": {**obs, "contact": torch.zeros_like(obs["contact"])},
        "all_contacts": {**obs, "contact": ~torch.eye(N, dtype=torch.bool).expand_as(obs["contact"])},
        "positions_1cm": {**obs, "pos": obs["pos"] + SENSITIVITY_SHIFT_M * direction},
        "tokens_swapped": {**obs, "tokens": obs["tokens"].roll(1, 0)},
    }
    if token_contact is not None:
        changed["token_contacts_removed"] = {**obs, "tokens": obs["tokens"].masked_fill(token_contact, 0.0)}
    if part_shapes is not None:
        tool, part, features = part_shapes
        swapped = obs["tokens"].clone()                                    # (B, T, F)
        swapped[:, tool, features] = obs["tokens"][:, part, features]
        swapped[:, part, features] = obs["tokens"][:, tool, features]
        changed["part_shapes_swapped"] = {**obs, "tokens": swapped}
    if getattr(policy, "bias", None) is None:   # no-bias ablation: contacts and positions are not inputs
        changed = {k: v for k, v in changed.items() if k in ("tokens_swapped", "token_contacts_removed",
                                                                 "part_shapes_swapped")}
    out = {"mean_abs_action": scale}
    for name, o in changed.items():
        out[f"sensitivity_{name}"] = (policy(o)[0] - base).abs().mean().item() / scale
    return out


def bias_parameters(policy):
    """The trained value of every scalar bias parameter and the range of each table."""
    b = policy.bias
    out = {"lambda_spatial": b.lambda_spatial.item(), "lambda_edge": b.lambda_edge.item(),
           "lambda_geometric": b.lambda_geometric.item(), "alpha_serial": b.alpha_serial.item(),
           "alpha_synergy": b.alpha_synergy.item(), "sigma_m": b.log_sigma.exp().item()}
    for name in ("lambda_anatomical", "geometric_weight", "spatial_table", "edge_table", "pol_bias"):
        value = getattr(b, name)
        out[f"{name}_min"], out[f"{name}_max"] = value.min().item(), value.max().item()
    contact_minus_none = b.edge_table[:, physgraph.EDGE_CONTACT] - b.edge_table[:, physgraph.EDGE_NONE]
    out["edge_contact_minus_none_mean"] = contact_minus_none.mean().item()
    return out


def measure_biases(trained, args, env, envs=16, steps=96):
    """The three measurements of a trained policy and, beside them, of a fresh policy with the
    same seed and config (the initialisation, with the trained observation normaliser), both over
    the trained policy's rollout: {'samples': n, 'init': {...}, 'trained': {...}}."""
    torch.manual_seed(args.seed)
    fresh = ppo.make_policy(args.policy, env, **ppo.policy_options(args)).eval()
    fresh.token_norm.load_state_dict(trained.token_norm.state_dict())    # same input statistics
    obs = collect_observations(trained, args, envs, steps)
    out = {"samples": len(obs["tokens"])}
    for label, policy in (("init", fresh), ("trained", trained)):
        out[label] = {**action_sensitivity(policy, obs, token_contact=token_contact_features(env),
                                           part_shapes=token_part_shapes(env)),
                      **attention_statistics(policy, obs)}
        if policy.bias is not None:
            out[label].update(bias_parameters(policy))
    return out
