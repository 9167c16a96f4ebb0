"""The networks' fast paths compute the plain textbook functions (values and gradients of every parameter, in fp32), and
the bf16 autocast option stays close to fp32."""

from __future__ import annotations

import math

import pytest
import torch as th
from conftest import MockTeamEnv
from test_policies import make_policy, random_obs

from sb3_mattar.common.layout import EntityGroup
from sb3_mattar.mattar import networks
from sb3_mattar.mattar.buffers import EpisodeBatch
from sb3_mattar.mattar.losses import team_td_loss
from sb3_mattar.mattar.networks import EntityEmbedding, _state_tokens


def _textbook_attention(attention, query_in: th.Tensor, emb: th.Tensor, present: th.Tensor) -> th.Tensor:
    """Multi-head attention token by token: keys and values of every embedding, one softmax per head and query."""
    h, d = attention.n_heads, attention.head_dim
    q = attention.query(query_in).unflatten(-1, (h, d))  # [..., Q, H, d]
    k = attention.key(emb).unflatten(-1, (h, d))  # [..., N, H, d]
    v = attention.value(emb).unflatten(-1, (h, -1))  # [..., N, H, d_v]
    scores = th.einsum("...qhd,...nhd->...hqn", q, k) / math.sqrt(d)
    weights = th.nan_to_num(th.softmax(scores.masked_fill(~present[..., None, None, :], -math.inf), dim=-1))
    return th.einsum("...hqn,...nhv->...qhv", weights, v).flatten(-2)


def _embed(embedding: EntityEmbedding, tokens: dict[str, th.Tensor], groups) -> tuple[th.Tensor, th.Tensor]:
    """Each type's own layer and ReLU, concatenated; present = any non-zero feature."""
    emb = th.cat([th.relu(embedding.embed[g.name](tokens[g.name])) for g in groups], -2)
    return emb, th.cat([(tokens[g.name] != 0).any(-1) for g in groups], -1)


def _textbook_agent_net(net, obs: th.Tensor, layout, z: th.Tensor | None, prev: th.Tensor | None) -> th.Tensor:
    """The agent network with every input concatenated and every product formed in full."""
    b, t, n, _ = obs.shape
    own, groups, glob = layout.split_obs(obs)
    own_in = [own] + ([glob] if layout.obs_global else [])
    if net.agent_id_bits:
        bits = th.tensor([[(i >> k) & 1 for k in range(net.agent_id_bits)] for i in range(n)], dtype=obs.dtype)
        own_in.append(bits.expand(b, t, n, -1))
    pre = net.own[0](th.cat(own_in, -1))
    if net.last_action:
        # code 0 (no previous action) reads nothing: the look-up's padding row
        one_hot = th.nn.functional.one_hot(prev.clamp(max=net.n_basic_actions + 1), net.n_basic_actions + 2).to(obs.dtype)
        pre = pre + one_hot[..., 1:] @ net.last_action_embed.weight[1:]
    e_own = th.relu(pre)
    emb, present = _embed(net.entities, groups, layout.obs_groups)
    h = _textbook_attention(net.attention, e_own.unsqueeze(-2), emb, present).squeeze(-2)
    z_rows = [z[:, None, None, :].expand(b, t, n, -1)] if z is not None else []
    w_in = th.cat([p.weight for p in net.gru_in.parts if isinstance(p, th.nn.Linear)], 1)
    x = th.relu(th.cat([e_own, h, *z_rows], -1) @ w_in.T + net.gru_in.parts[0].bias)
    # the GRU step by step, written out (PyTorch's gate order r, z, n)
    w_ir, w_iz, w_in_ = net.gru.weight_ih_l0.chunk(3)
    w_hr, w_hz, w_hn = net.gru.weight_hh_l0.chunk(3)
    b_ir, b_iz, b_in = net.gru.bias_ih_l0.chunk(3)
    b_hr, b_hz, b_hn = net.gru.bias_hh_l0.chunk(3)
    hidden, outs = th.zeros(b, n, net.hidden_dim), []
    for step in range(t):
        x_t = x[:, step]
        r = th.sigmoid(x_t @ w_ir.T + b_ir + hidden @ w_hr.T + b_hr)
        u = th.sigmoid(x_t @ w_iz.T + b_iz + hidden @ w_hz.T + b_hz)
        c = th.tanh(x_t @ w_in_.T + b_in + r * (hidden @ w_hn.T + b_hn))
        hidden = (1 - u) * c + u * hidden
        outs.append(hidden)
    g = th.stack(outs, 1)

    def mlp(module, parts: list[th.Tensor]) -> th.Tensor:
        w = th.cat([p.weight for p in module.inp.parts if isinstance(p, th.nn.Linear)], 1)
        return module.out(th.relu(th.cat(parts, -1) @ w.T + module.inp.parts[0].bias))

    q = mlp(net.basic_head, [g, *z_rows])
    if layout.target_group is not None:
        e_tgt = emb[..., -layout.n_targets :, :]
        rows = [g.unsqueeze(-2).expand(*e_tgt.shape[:-1], -1)] + [
            r.unsqueeze(-2).expand(*e_tgt.shape[:-1], -1) for r in z_rows
        ]
        q = th.cat([q, mlp(net.target_head, [e_tgt, *rows]).squeeze(-1)], -1)
    return q


def _textbook_mixer(mixer, agent_qs: th.Tensor, state: th.Tensor, layout, z: th.Tensor | None) -> th.Tensor:
    """QMIX with attention-pooled hypernetwork inputs, every concatenation and every attention output formed."""
    b, t, n = agent_qs.shape
    tokens, _ = layout.split_state(state)
    types = _state_tokens(layout)
    emb, present = _embed(mixer.entities, tokens, types)
    outs = _textbook_attention(mixer.attention, emb, emb, present)  # every token queries
    row = present.float() / present.float().sum(-1, keepdim=True)
    h_state = (row.unsqueeze(-1) * outs).sum(-2)  # [B, T, d]
    cond = [h_state] + ([z[:, None, :].expand(b, t, -1)] if z is not None else [])

    def linear(module, parts: list[th.Tensor]) -> th.Tensor:
        w = th.cat([p.weight for p in module.parts if isinstance(p, th.nn.Linear)], 1)
        return th.cat(parts, -1) @ w.T + module.parts[0].bias

    def mlp(module, parts: list[th.Tensor]) -> th.Tensor:
        return module.out(th.relu(linear(module.inp, parts)))

    e_agents = emb[..., :n, :]
    w1 = mlp(mixer.hyper_w1, [c.unsqueeze(-2).expand(b, t, n, -1) for c in cond] + [e_agents]).abs()
    hidden = th.nn.functional.elu(th.einsum("btn,btne->bte", agent_qs, w1) + linear(mixer.hyper_b1, cond))
    return (hidden * mlp(mixer.hyper_w2, cond).abs()).sum(-1) + mlp(mixer.hyper_v, cond).squeeze(-1)


def _grads(policy, loss: th.Tensor) -> dict[str, th.Tensor]:
    policy.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    return {k: p.grad.clone() for k, p in [*policy.agent_net.named_parameters(), *policy.mixer.named_parameters()]}


def _assert_close(ours: th.Tensor, reference: th.Tensor, what: str) -> None:
    error = (ours - reference).norm() / reference.norm().clamp(min=1e-12)
    assert error < 1e-5, f"{what}: relative error {error:.2e}"


@pytest.mark.parametrize("chunk_bytes", [3000, 1 << 30])
@pytest.mark.parametrize(
    ("n_enemies", "n_heads", "use_z", "inputs"),
    [(0, 1, False, {}), (2, 2, True, {"last_action": True, "agent_id_bits": 3}), (2, 1, True, {})],
)
def test_update_equals_textbook_forward_and_backward(n_enemies, n_heads, use_z, inputs, chunk_bytes, monkeypatch):
    """Q values, Q_tot and the gradient of every online parameter, against the textbook networks; with the
    chunked attention (several chunks and a remainder) and with the eager one of small batches."""
    monkeypatch.setattr(networks, "_CHUNK_BYTES", chunk_bytes)
    env = MockTeamEnv(n_agents=4, n_enemies=n_enemies)
    policy = make_policy(env, n_heads=n_heads, attn_dim=16, use_task_rep=use_z, **inputs)
    obs, state = random_obs(env, batch=3, steps=6)
    obs[0, 2, 1] = 0.0  # an agent that sees nothing at one step
    layout, net = env.layout, policy.agent_net
    z = th.randn(3, policy.z_dim) if use_z else None
    actions = th.randint(0, env.n_actions, obs.shape[:3])
    prev = net.previous_actions(actions)[:, :-1] if net.last_action else None
    mix = th.randn(*obs.shape[:3])  # the loss's weights on each agent's Q values

    q, _ = net(obs, layout, z, prev_actions=prev)
    q_tot = policy.mixer(q.amax(-1) * mix, state, layout, z)
    ours = _grads(policy, q_tot.square().sum() + (q * th.linspace(-1, 1, q.shape[-1])).sum())
    prev_ref = prev if prev is not None else th.zeros(obs.shape[:3], dtype=th.long)
    q_ref = _textbook_agent_net(net, obs, layout, z, prev_ref)
    q_tot_ref = _textbook_mixer(policy.mixer, q_ref.amax(-1) * mix, state, layout, z)
    reference = _grads(policy, q_tot_ref.square().sum() + (q_ref * th.linspace(-1, 1, q.shape[-1])).sum())

    _assert_close(q, q_ref, "Q values")
    _assert_close(q_tot, q_tot_ref, "Q_tot")
    assert ours.keys() == reference.keys()
    for name in reference:
        _assert_close(ours[name], reference[name], f"gradient of {name}")


@pytest.mark.parametrize("chunk_bytes", [1 << 20, 700])
def test_pooled_attention_equals_eager(chunk_bytes, monkeypatch):
    """``EntityEmbedding.attend`` against embeddings formed in full: pooled values, mass and the gradients of the
    layers, the queries and the tokens, with absent tokens and a row where nothing is present."""
    monkeypatch.setattr(networks, "_CHUNK_BYTES", chunk_bytes)
    th.manual_seed(0)
    groups = (EntityGroup("ally", 3, 2), EntityGroup("landmark", 4, 3))
    embedding = EntityEmbedding(groups, 8)
    tokens = {"ally": th.randn(5, 7, 3, 2), "landmark": th.randn(5, 7, 4, 3)}
    tokens["ally"][:, :, 1] = 0.0
    tokens["ally"][2, 3] = 0.0
    tokens["landmark"][2, 3] = 0.0  # nothing present in row (2, 3)
    tokens = {k: v.requires_grad_() for k, v in tokens.items()}
    qk = th.randn(5, 7, 2, 8, requires_grad=True)
    pooled, mass = embedding.attend(tokens, groups, qk)
    emb, present = _embed(embedding, tokens, groups)
    scores = (qk @ emb.transpose(-1, -2)).masked_fill(~present.unsqueeze(-2), -math.inf)
    weights = th.nan_to_num(th.softmax(scores, -1))
    assert th.equal(pooled[2, 3], th.zeros_like(pooled[2, 3])) and th.equal(mass[2, 3], th.zeros(2))
    leaves = [*embedding.parameters(), qk, *tokens.values()]
    probe_p, probe_m = th.randn_like(pooled), th.randn_like(mass)
    ours = th.autograd.grad((pooled * probe_p).sum() + (mass * probe_m).sum(), leaves)
    reference_out = (weights @ emb, weights.sum(-1))
    reference = th.autograd.grad((reference_out[0] * probe_p).sum() + (reference_out[1] * probe_m).sum(), leaves)
    _assert_close(pooled, reference_out[0], "pooled")
    _assert_close(mass, reference_out[1], "mass")
    for i, (a, b) in enumerate(zip(ours, reference, strict=True)):
        _assert_close(a, b, f"gradient {i}")


@pytest.mark.parametrize("chunk_bytes", [3000, 1 << 30])
def test_bf16_autocast_loss_close_to_fp32(chunk_bytes, monkeypatch):
    """``autocast_dtype="bfloat16"`` runs (chunked and eager attention), changes the computation, and gives the fp32
    TD loss and gradients to within bf16 rounding; the loss itself is fp32."""
    monkeypatch.setattr(networks, "_CHUNK_BYTES", chunk_bytes)
    env = MockTeamEnv(n_agents=4, n_enemies=2)
    policy = make_policy(env, attn_dim=16, use_task_rep=True)
    obs, state = random_obs(env, batch=4, steps=7)
    gen = th.Generator().manual_seed(1)
    actions = th.randint(0, env.n_actions, (4, 6, 4), generator=gen)
    filled = th.ones(4, 6)
    filled[1, 4:] = 0.0
    batch = EpisodeBatch(
        obs,
        state,
        th.ones(4, 7, 4, env.n_actions, dtype=th.bool),
        actions,
        th.randn(4, 6, generator=gen),
        th.zeros(4, 6),
        filled,
    )
    z = th.randn(4, policy.z_dim, generator=gen)

    def loss_and_grad(dtype: str | None) -> tuple[th.Tensor, th.Tensor]:
        policy.autocast_dtype = dtype
        loss, _ = team_td_loss(policy, batch, env.layout, z, gamma=0.95, td_lambda=0.0)
        policy.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        return loss.detach(), th.cat([p.grad.flatten() for p in policy.online_parameters() if p.grad is not None])

    loss32, grad32 = loss_and_grad(None)
    loss16, grad16 = loss_and_grad("bfloat16")
    assert loss16.dtype == th.float32 and grad16.dtype == th.float32
    assert grad16.shape == grad32.shape
    assert loss16 != loss32  # the passes did run in bf16
    assert abs(loss16 - loss32) / loss32 < 1e-2
    assert th.nn.functional.cosine_similarity(grad16, grad32, dim=0) > 0.999
    assert (grad16 - grad32).norm() / grad32.norm() < 0.05


def test_autocast_dtype_is_checked():
    with pytest.raises(ValueError, match="autocast_dtype"):
        make_policy(MockTeamEnv(n_agents=2), autocast_dtype="float8")


@pytest.mark.parametrize("n_heads", [1, 2])
def test_mean_self_attention_equals_eager(n_heads):
    """The mixer's ``_MeanSelfAttention`` against softmax attention of every query, averaged over the present queries
    with autograd: pooled values, mass and the gradients of the queries and the embeddings, with absent tokens and a
    row where nothing is present."""
    th.manual_seed(0)
    rows, n_tokens, dim = 6, 5, 4
    emb = th.randn(rows, n_tokens, dim).relu_().requires_grad_()
    qk = th.randn(rows, n_tokens * n_heads, dim, requires_grad=True)
    present = th.rand(rows, n_tokens) > 0.3
    present[0] = True
    present[2] = False  # nothing present in row 2
    row = present.float() / present.float().sum(-1, keepdim=True).clamp(min=1.0)
    pooled, mass = networks._MeanSelfAttention.apply(qk, emb, present, row)
    scores = (qk.view(rows, n_tokens, n_heads, dim) @ emb.unsqueeze(1).transpose(-1, -2)).masked_fill(
        ~present[:, None, None, :], -math.inf
    )
    weights = th.nan_to_num(th.softmax(scores, -1))  # [R, N, H, N]
    mean = (weights * row[:, :, None, None]).sum(1)  # [R, H, N]
    reference_out = (mean @ emb, mean.sum(-1))
    assert th.equal(pooled[2], th.zeros_like(pooled[2])) and th.equal(mass[2], th.zeros(n_heads))
    probe_p, probe_m = th.randn_like(pooled), th.randn_like(mass)
    ours = th.autograd.grad((pooled * probe_p).sum() + (mass * probe_m).sum(), [qk, emb])
    reference = th.autograd.grad((reference_out[0] * probe_p).sum() + (reference_out[1] * probe_m).sum(), [qk, emb])
    _assert_close(pooled, reference_out[0], "pooled")
    _assert_close(mass, reference_out[1], "mass")
    for name, a, b in zip(["qk", "emb"], ours, reference, strict=True):
        _assert_close(a, b, f"gradient of {name}")
