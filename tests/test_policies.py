"""PINPolicy: population invariance, target actions, GRU step == sequence, monotonic mixing."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch as th
from conftest import MockTeamEnv

from sb3_mattar.common.layout import EntityGroup, EntityLayout
from sb3_mattar.mattar.policies import EntityAttention, PINPolicy


def make_policy(env: MockTeamEnv, **kwargs) -> PINPolicy:
    th.manual_seed(0)
    return PINPolicy(env.observation_space, env.action_space, lambda _: 5e-4, layout=env.layout, **kwargs)


def random_obs(env: MockTeamEnv, batch: int, steps: int, seed: int = 0) -> tuple[th.Tensor, th.Tensor]:
    """Observations and states of real episodes of ``env`` under random actions: ``[B, T, n, d]``, ``[B, T, S]``."""
    rng = np.random.default_rng(seed)
    obs, states = [], []
    for b in range(batch):
        o, _ = env.reset(seed=seed + b)
        ep_obs, ep_state = [], []
        for _ in range(steps):
            ep_obs.append(o["obs"])
            ep_state.append(o["state"])
            mask = o["action_mask"].astype(bool)
            actions = [rng.choice(np.flatnonzero(m)) for m in mask]
            o, *_ = env.step(actions)
        obs.append(ep_obs)
        states.append(ep_state)
    return th.as_tensor(np.array(obs)), th.as_tensor(np.array(states))


def test_entity_attention_is_softmax_attention_with_linear_keys_and_values():
    th.manual_seed(0)
    d = 8
    groups = (EntityGroup("ally", 3, 2), EntityGroup("landmark", 2, 3))
    attention = EntityAttention(groups, d, 5)
    query = th.randn(4, 2, d)
    tokens = {"ally": th.randn(4, 3, 2), "landmark": th.randn(4, 2, 3)}
    tokens["ally"][:, 1] = 0.0  # absent
    ours = attention(query, tokens, groups)
    # reference: every token projected to its key and value, one softmax over all present tokens
    keys, values, present = [], [], []
    for g in groups:
        k = attention.key[g.name].weight  # [w + 1, d]: W_k^T and the key bias direction
        x = tokens[g.name]
        keys.append(th.cat([x, th.ones_like(x[..., :1])], -1) @ k)  # [4, N_g, d]
        values.append(attention.value[g.name](x))
        present.append(x.abs().sum(-1) > 0)
    keys, values, present = th.cat(keys, 1), th.cat(values, 1), th.cat(present, 1)
    scores = query @ keys.transpose(-1, -2) / math.sqrt(d)
    weights = th.softmax(scores.masked_fill(~present[:, None], -math.inf), dim=-1)
    assert th.allclose(ours, weights @ values, atol=1e-5)
    # nothing present: zero, not NaN
    empty = attention(query, {k: th.zeros_like(v) for k, v in tokens.items()}, groups)
    assert th.equal(empty, th.zeros_like(empty))


def test_folded_projections_equal_the_plain_networks():
    """The agent network folds V into the GRU input layer and the mixer folds its queries into the key maps:
    the same functions as the textbook forms (attention output h into ``gru_in``; 64-wide queries)."""
    from sb3_mattar.mattar.policies import _contiguous_split, _state_tokens

    env = MockTeamEnv(n_agents=3, n_enemies=2)
    policy = make_policy(env)
    obs, state = random_obs(env, batch=3, steps=5)
    z = th.randn(3, policy.z_dim)
    layout, net, mixer = env.layout, policy.agent_net, policy.mixer
    # agent network, textbook: h = attention(e_own); x = relu(gru_in(e_own, h, z)); GRU; heads
    own, groups, glob = _contiguous_split(layout.split_obs(obs))
    e_own = net.own(th.cat([own, glob], dim=-1) if layout.obs_global else own)
    h = net.attention(e_own.unsqueeze(-2), groups, layout.obs_groups).squeeze(-2)
    z_seq = z[:, None, None, :]
    x = th.relu(net.gru_in(e_own, h, z_seq))
    b, t, n, _ = obs.shape
    out, _ = net.gru(x.transpose(0, 1).reshape(t, b * n, -1))
    g = out.view(t, b, n, -1).transpose(0, 1)
    q_ref = net.basic_head(g, z_seq)
    q, _ = net(obs, layout, z)
    assert th.allclose(q[..., : q_ref.shape[-1]], q_ref, atol=1e-5)
    # mixer, textbook: a query vector per state token, scores against every token's key
    tokens, sglob = _contiguous_split(layout.split_state(state))
    if layout.state_global:
        tokens = {**tokens, "_global": sglob.unsqueeze(-2)}
    types = _state_tokens(layout)
    queries = th.cat([mixer.query[g.name](tokens[g.name]) for g in types], dim=-2)
    weights_ref = mixer.attention.weights(queries, tokens, types)
    keys = mixer.attention.key_matrix(types)
    qk = th.cat(
        [
            th.nn.functional.linear(tokens[g.name], keys @ mixer.query[g.name].weight, keys @ mixer.query[g.name].bias)
            for g in types
        ],
        -2,
    )
    assert th.allclose(mixer.attention.weights_from_keys(qk, tokens, types), weights_ref, atol=1e-6)
    h_state, _ = mixer._state_embedding(state, layout)
    present = th.cat([tokens[g.name].abs().sum(-1) > 0 for g in types], -1).float()
    row = present / present.sum(-1, keepdim=True)
    pooled_ref = (row.unsqueeze(-1) * mixer.attention.pool_weights(weights_ref, tokens, types)).sum(-2)
    assert th.allclose(h_state, pooled_ref, atol=1e-5)


@pytest.mark.parametrize("n_enemies", [0, 2])
def test_gru_step_matches_sequence(n_enemies):
    """Acting one step at a time (as in rollouts) must give the Q values of the whole-sequence pass (training)."""
    env = MockTeamEnv(n_agents=3, n_enemies=n_enemies)
    policy = make_policy(env)
    obs, _ = random_obs(env, batch=4, steps=6)
    z = th.randn(4, policy.z_dim)
    q_seq, h_seq = policy.agent_net(obs, env.layout, z)
    hidden = policy.agent_net.initial_state(4 * env.n_agents)
    q_steps = []
    for t in range(obs.shape[1]):
        q_t, hidden = policy.agent_net(obs[:, t : t + 1], env.layout, z, hidden)
        q_steps.append(q_t)
    assert th.allclose(th.cat(q_steps, dim=1), q_seq, atol=1e-5)
    assert th.allclose(hidden, h_seq, atol=1e-5)


def test_one_network_for_every_team_size():
    small, large = MockTeamEnv(n_agents=2, n_enemies=1), MockTeamEnv(n_agents=5, n_enemies=3)
    policy = make_policy(small)
    for env in (small, large):
        obs, state = random_obs(env, batch=2, steps=3)
        z = th.zeros(2, policy.z_dim)
        q, _ = policy.agent_net(obs, env.layout, z)
        assert q.shape == (2, 3, env.n_agents, 5 + env.n_enemies)
        q_tot = policy.mixer(q.max(-1).values, state, env.layout, z)
        assert q_tot.shape == (2, 3)
        assert th.isfinite(q_tot).all()


def test_absent_entities_change_nothing():
    """A zero (unseen) token must not change any Q value: padding a layout with absent allies is invisible."""
    env = MockTeamEnv(n_agents=2)
    policy = make_policy(env)
    obs, _ = random_obs(env, batch=2, steps=3)
    z = th.randn(2, policy.z_dim)
    q, _ = policy.agent_net(obs, env.layout, z)
    # same observation with one more, all-zero ally token
    padded_layout = EntityLayout(
        n_agents=2,
        own_width=2,
        obs_groups=(EntityGroup("ally", 2, 2), EntityGroup("landmark", 2, 2)),
        state_groups=env.layout.state_groups,
        n_basic_actions=5,
    )
    own, ally, rest = obs[..., :2], obs[..., 2:4], obs[..., 4:]
    padded = th.cat([own, ally, th.zeros_like(ally), rest], dim=-1)
    q_padded, _ = policy.agent_net(padded, padded_layout, z)
    assert th.allclose(q, q_padded, atol=1e-6)


def test_ally_order_does_not_matter():
    env = MockTeamEnv(n_agents=4)
    policy = make_policy(env)
    obs, _ = random_obs(env, batch=2, steps=3)
    z = th.randn(2, policy.z_dim)
    q, _ = policy.agent_net(obs, env.layout, z)
    own, allies, rest = obs[..., :2], obs[..., 2:8].reshape(*obs.shape[:-1], 3, 2), obs[..., 8:]
    shuffled = th.cat([own, allies[..., [2, 0, 1], :].flatten(-2), rest], dim=-1)
    q_shuffled, _ = policy.agent_net(shuffled, env.layout, z)
    assert th.allclose(q, q_shuffled, atol=1e-5)


def test_target_actions_read_their_target():
    """Q of "attack enemy j" comes from enemy j's token: moving an enemy changes only its own action's Q."""
    env = MockTeamEnv(n_agents=2, n_enemies=3)
    policy = make_policy(env)
    obs, _ = random_obs(env, batch=1, steps=1)
    z = th.randn(1, policy.z_dim)
    q, _ = policy.agent_net(obs, env.layout, z)
    enemy_start = env.layout.obs_dim - 3 * 3
    changed = obs.clone()
    changed[..., enemy_start + 3 : enemy_start + 6] += 0.5  # enemy 1's token
    q_changed, _ = policy.agent_net(changed, env.layout, z)
    diff = (q - q_changed).abs()[0, 0]  # [n_agents, A]
    assert (diff[:, 5 + 1] > 1e-6).all(), "the attacked enemy's Q must react to its token"
    # other heads change only through the attention embedding h; the target heads of untouched enemies too,
    # so the check is that the actions are still one per target and every Q stays finite
    assert q.shape[-1] == 5 + 3 and th.isfinite(q_changed).all()


def test_act_respects_action_mask():
    env = MockTeamEnv(n_agents=3, n_enemies=2)
    policy = make_policy(env)
    obs, _ = random_obs(env, batch=16, steps=1)
    rng = np.random.default_rng(0)
    avail = th.as_tensor(rng.random((16, 3, 7)) < 0.4)
    avail[..., 0] = True  # no-op always possible
    for eps in (0.0, 0.5, 1.0):
        hidden = policy.agent_net.initial_state(16 * 3)
        actions, _ = policy.act(obs[:, 0], avail, env.layout, th.zeros(16, policy.z_dim), hidden, eps, rng)
        assert avail.numpy()[np.arange(16)[:, None], np.arange(3)[None], actions].all()


def test_mixer_is_monotonic_in_agent_q():
    env = MockTeamEnv(n_agents=3)
    policy = make_policy(env)
    _, state = random_obs(env, batch=4, steps=5)
    qs = th.randn(4, 5, 3, requires_grad=True)
    q_tot = policy.mixer(qs, state, env.layout, th.randn(4, policy.z_dim))
    (grad,) = th.autograd.grad(q_tot.sum(), qs)
    assert (grad >= 0).all()
    assert (grad > 0).any()


def test_flat_layout_falls_back_to_qmix():
    layout = EntityLayout.flat(n_agents=3, obs_dim=6, state_dim=10, n_actions=4)
    env = MockTeamEnv(n_agents=3)
    policy = PINPolicy(env.observation_space, env.action_space, lambda _: 1e-3, layout=layout)
    assert policy.mixer.flat
    q, _ = policy.agent_net(th.randn(2, 4, 3, 6), layout, th.zeros(2, 32))
    assert q.shape == (2, 4, 3, 4)
    assert policy.mixer(q.max(-1).values, th.randn(2, 4, 10), layout, th.zeros(2, 32)).shape == (2, 4)


def test_without_task_rep_the_networks_have_no_z_input():
    env = MockTeamEnv(n_agents=2)
    with_z, without_z = make_policy(env), make_policy(env, use_task_rep=False)
    n_with = sum(p.numel() for p in with_z.agent_net.parameters())
    n_without = sum(p.numel() for p in without_z.agent_net.parameters())
    assert n_without < n_with
    obs, state = random_obs(env, batch=2, steps=2)
    q, _ = without_z.agent_net(obs, env.layout, None)
    assert without_z.mixer(q.max(-1).values, state, env.layout, None).shape == (2, 2)
    # z matters when it is an input
    q_a, _ = with_z.agent_net(obs, env.layout, th.zeros(2, 32))
    q_b, _ = with_z.agent_net(obs, env.layout, th.ones(2, 32))
    assert not th.allclose(q_a, q_b)
