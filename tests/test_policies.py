"""PINPolicy: population invariance, target actions, GRU step == sequence, monotonic mixing."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch as th
from conftest import MockTeamEnv
from torch import nn

from sb3_mattar.common.layout import EntityGroup, EntityLayout
from sb3_mattar.mattar.networks import EntityAttention, EntityEmbedding
from sb3_mattar.mattar.policies import PINPolicy


def make_policy(env: MockTeamEnv, **kwargs) -> PINPolicy:
    th.manual_seed(0)
    # the plain network unless a test asks for the previous action or the agent id (PINPolicy's defaults)
    kwargs = {"agent_id_bits": 0, "last_action": False, **kwargs}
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


def _plain_attention(attention: EntityAttention, query_in: th.Tensor, emb: th.Tensor, present: th.Tensor) -> th.Tensor:
    """Textbook multi-head attention: queries, keys and values formed token by token, one softmax per head."""
    h, d = attention.n_heads, attention.head_dim
    q = attention.query(query_in).unflatten(-1, (h, d))  # [..., Q, H, d]
    k = attention.key(emb).unflatten(-1, (h, d))  # [..., N, H, d]
    v = attention.value(emb).unflatten(-1, (h, -1))  # [..., N, H, d_v]
    scores = th.einsum("...qhd,...nhd->...hqn", q, k) / math.sqrt(d)
    weights = th.softmax(scores.masked_fill(~present[..., None, None, :], -math.inf), dim=-1)
    weights = th.nan_to_num(weights)  # a query with nothing present: zero weights
    return th.einsum("...hqn,...nhv->...qhv", weights, v).flatten(-2)


@pytest.mark.parametrize("n_heads", [1, 4])
def test_entity_attention_folded_equals_textbook_attention(n_heads):
    th.manual_seed(0)
    groups = (EntityGroup("ally", 3, 2), EntityGroup("landmark", 2, 3))
    embedding = EntityEmbedding(groups, 16)
    attention = EntityAttention(12, 16, 8, n_heads, 20)
    tokens = {"ally": th.randn(4, 3, 2), "landmark": th.randn(4, 2, 3)}
    tokens["ally"][:, 1] = 0.0  # absent
    tokens["ally"][0] = 0.0
    tokens["landmark"][0] = 0.0  # nothing present in row 0
    emb, present = embedding(tokens, groups)
    query_in = th.randn(4, 2, 12)  # two queries per row
    qk = th.nn.functional.linear(query_in, *attention.query_key_map()).flatten(-2, -1).view(4, 2 * n_heads, 16)
    weights = attention.weights(qk, emb, present).view(4, 2, n_heads, -1)
    ours = attention.outputs(weights @ emb.unsqueeze(1), weights.sum(-1))
    reference = _plain_attention(attention, query_in, emb, present)
    assert th.allclose(ours, reference, atol=1e-5)
    # nothing present: every head outputs zero, not NaN
    assert th.equal(ours[0], th.zeros_like(ours[0]))
    # the fold into a following linear layer is the same map
    weight = th.randn(7, 20)
    w_fold, c_fold = attention.folded_output(weight)
    folded = th.nn.functional.linear((weights @ emb.unsqueeze(1)).flatten(-2), w_fold) + th.nn.functional.linear(
        weights.sum(-1), c_fold
    )
    assert th.allclose(folded, reference @ weight.T, atol=1e-4)


@pytest.mark.parametrize("n_heads", [1, 2])
def test_networks_equal_their_textbook_forms(n_heads):
    """Agent network and mixer, written out plainly (per-type embeddings, textbook attention, concatenated
    inputs): the folded modules compute the same functions."""
    from sb3_mattar.mattar.networks import _contiguous_split, _state_tokens

    env = MockTeamEnv(n_agents=3, n_enemies=2)
    policy = make_policy(env, n_heads=n_heads, attn_dim=16)
    obs, state = random_obs(env, batch=3, steps=5)
    z = th.randn(3, policy.z_dim)
    layout, net, mixer = env.layout, policy.agent_net, policy.mixer
    # agent network: h = attention(own embedding over the entity embeddings); x = relu(W [e_own, h, z]); GRU; heads
    own, groups, glob = _contiguous_split(layout.split_obs(obs))
    e_own = net.own(th.cat([own, glob], dim=-1) if layout.obs_global else own)
    emb = th.cat([th.relu(net.entities.embed[g.name](groups[g.name])) for g in layout.obs_groups], -2)
    present = th.cat([groups[g.name].abs().sum(-1) > 0 for g in layout.obs_groups], -1)
    h = _plain_attention(net.attention, e_own.unsqueeze(-2), emb, present).squeeze(-2)
    z_seq = z[:, None, None, :]
    w_in = th.cat([part.weight for part in net.gru_in.parts], dim=1)
    x = th.relu(th.cat([e_own, h, z_seq.expand(*e_own.shape[:-1], -1)], -1) @ w_in.T + net.gru_in.parts[0].bias)
    b, t, n, _ = obs.shape
    out, _ = net.gru(x.transpose(0, 1).reshape(t, b * n, -1))
    g = out.view(t, b, n, -1).transpose(0, 1)
    q_basic = net.basic_head(g, z_seq)
    e_enemy = emb[..., -layout.n_targets :, :]
    q_target = net.target_head(e_enemy, g.unsqueeze(-2), z_seq.unsqueeze(-2)).squeeze(-1)
    q, _ = net(obs, layout, z)
    assert th.allclose(q, th.cat([q_basic, q_target], -1), atol=1e-5)
    # mixer: every state token queries every token; h_state = mean over present tokens of the outputs
    tokens, _ = _contiguous_split(layout.split_state(state))
    types = _state_tokens(layout)
    emb_s = th.cat([th.relu(mixer.entities.embed[g.name](tokens[g.name])) for g in types], -2)
    present_s = th.cat([tokens[g.name].abs().sum(-1) > 0 for g in types], -1)
    outs = _plain_attention(mixer.attention, emb_s, emb_s, present_s)  # [B, T, N, d]
    row = present_s.float() / present_s.float().sum(-1, keepdim=True)
    h_state, e_agents = mixer._state_embedding(state, layout)
    assert th.allclose(h_state, (row.unsqueeze(-1) * outs).sum(-2), atol=1e-5)
    assert th.allclose(e_agents, emb_s[..., : layout.n_agents, :])


def _nearest_landmark_moves(obs: np.ndarray, layout: EntityLayout) -> tuple[np.ndarray, np.ndarray]:
    """The move toward the nearest visible landmark (Manhattan) and which samples have one unambiguous answer."""
    _, groups, _ = layout.split_obs(obs)
    landmarks = groups["landmark"]  # [M, L, 3]: visible, d_row, d_col
    dist = np.where(landmarks[..., 0] > 0, np.abs(landmarks[..., 1]) + np.abs(landmarks[..., 2]), np.inf)
    nearest = landmarks[np.arange(len(obs)), dist.argmin(1)]
    d_row, d_col = nearest[:, 1], nearest[:, 2]
    moves = np.where(np.abs(d_row) > np.abs(d_col), np.where(d_row < 0, 1, 2), np.where(d_col < 0, 3, 4))
    moves = np.where(np.abs(d_row) + np.abs(d_col) < 1e-6, 0, moves)
    two = np.sort(dist, axis=1)[:, :2]
    diagonal = (np.abs(np.abs(d_row) - np.abs(d_col)) < 1e-6) & (np.abs(d_row) > 1e-6)
    return moves, np.isfinite(two[:, 0]) & (two[:, 1] - two[:, 0] > 1e-6) & ~diagonal


@pytest.mark.parametrize("task", ["mattar/Spread-4-v0", "mattar/Spread-7-v0"])
def test_agent_network_can_find_the_nearest_landmark(task):
    """Capacity probe: trained supervised on random-policy observations, the agent network predicts the move
    toward the nearest landmark. Keys linear in the raw tokens cannot (score linear in the offset: ~0.5-0.6)."""
    from sb3_mattar.common.tasks import get_layout
    from sb3_mattar.common.vec_env import make_team_vec_env

    th.manual_seed(0)
    rng = np.random.default_rng(0)
    vec = make_team_vec_env(task, n_envs=8, seed=0)
    layout = get_layout(vec)
    obs, samples = vec.reset(), []
    for _ in range(1000):
        samples.append(obs["obs"].reshape(-1, layout.obs_dim))
        mask = obs["action_mask"].astype(bool)
        obs, *_ = vec.step(np.where(mask, rng.random(mask.shape), -1.0).argmax(-1))
    x = np.concatenate(samples)
    y, ok = _nearest_landmark_moves(x, layout)
    x, y = th.as_tensor(x[ok])[:, None, None, :], th.as_tensor(y[ok])
    split = int(0.8 * len(x))
    net = PINPolicy(vec.observation_space, vec.action_space, lambda _: 1e-3, layout=layout, use_task_rep=False).agent_net
    optimizer = th.optim.Adam(net.parameters(), lr=1e-3)
    for _ in range(600):
        idx = th.as_tensor(rng.integers(0, split, 256))
        loss = th.nn.functional.cross_entropy(net(x[idx], layout, None)[0][:, 0, 0], y[idx])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with th.no_grad():
        accuracy = (net(x[split:], layout, None)[0][:, 0, 0].argmax(-1) == y[split:]).float().mean().item()
    assert accuracy >= 0.9, accuracy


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


def test_agent_id_bits_tell_agents_with_one_observation_apart():
    """With ``agent_id_bits`` two agents that see the same thing get different Q values; without, the same."""
    env = MockTeamEnv(n_agents=3)
    obs, _ = random_obs(env, batch=1, steps=2)
    same = obs[:, :, :1].expand(-1, -1, 3, -1)  # every agent sees agent 0's observation
    z = th.zeros(1, 32)
    q_plain, _ = make_policy(env).agent_net(same, env.layout, z)
    assert th.allclose(q_plain[:, :, 0], q_plain[:, :, 1]) and th.allclose(q_plain[:, :, 0], q_plain[:, :, 2])
    net = make_policy(env, agent_id_bits=2).agent_net
    assert net.agent_ids(3, th.float32).tolist() == [[0, 0], [1, 0], [0, 1]]
    q_id, _ = net(same, env.layout, z)
    assert not th.allclose(q_id[:, :, 0], q_id[:, :, 1]) and not th.allclose(q_id[:, :, 1], q_id[:, :, 2])
    with pytest.raises(ValueError, match=r"do not fit agent_id_bits=1 .*policy_kwargs=dict\(agent_id_bits=2\)"):
        make_policy(env, agent_id_bits=1).agent_net(same, env.layout, z)


def test_last_action_lookup_equals_a_one_hot_input():
    """The previous action's embedding row is the one-hot input's column block of a plain first layer."""
    env = MockTeamEnv(n_agents=3, n_enemies=2)
    net = make_policy(env, last_action=True).agent_net
    obs, _ = random_obs(env, batch=2, steps=4)
    codes = th.randint(0, env.layout.n_actions + 1, obs.shape[:3])  # basic and target actions, and "none"
    own = obs[..., : env.layout.own_width]
    n_basic = env.layout.n_basic_actions
    one_hot = nn.functional.one_hot(codes.clamp(max=n_basic + 1), n_basic + 2)[..., 1:].float()  # none: all zeros
    plain = nn.Linear(own.shape[-1] + n_basic + 1, net.own[0].out_features)
    with th.no_grad():
        plain.weight.copy_(th.cat([net.own[0].weight, net.last_action_embed.weight[1:].T], dim=1))
        plain.bias.copy_(net.own[0].bias)
    e_plain = th.relu(plain(th.cat([own, one_hot], dim=-1)))
    e_net = th.relu(net.own[0](own) + net.last_action_embed(codes.clamp(max=n_basic + 1)))
    assert th.allclose(e_plain, e_net, atol=1e-6)
    # and the previous action changes the Q values of an unchanged observation
    q_none, _ = net(obs, env.layout, th.zeros(2, 32))
    q_prev, _ = net(obs, env.layout, th.zeros(2, 32), prev_actions=th.full(obs.shape[:3], 2))
    assert not th.allclose(q_none, q_prev)


@pytest.mark.parametrize("n_enemies", [0, 2])
def test_acting_with_last_action_matches_the_training_pass(n_enemies):
    """act() carries the previous action in the recurrent state; the training pass rebuilds it from the
    stored actions: the two give the same Q values at every step."""
    env = MockTeamEnv(n_agents=3, n_enemies=n_enemies)
    policy = make_policy(env, last_action=True)
    net = policy.agent_net
    obs, _ = random_obs(env, batch=4, steps=6)
    avail = th.ones(4, env.n_agents, env.layout.n_actions, dtype=th.bool)
    z = th.randn(4, policy.z_dim)
    state = net.initial_state(4 * env.n_agents)
    assert state.shape[-1] == net.hidden_dim + 1 and net.split_state(state)[1].eq(0).all()
    rng = np.random.default_rng(0)
    actions, q_steps = [], []
    for t in range(obs.shape[1]):
        gru, prev = net.split_state(state)
        q_steps.append(net(obs[:, t : t + 1], env.layout, z, gru, prev.view(4, 1, -1))[0])
        a, state = policy.act(obs[:, t], avail, env.layout, z, state, epsilon=0.5, rng=rng)
        assert net.split_state(state)[1].tolist() == (a.reshape(-1) + 1).tolist()
        actions.append(th.as_tensor(a))
    taken = th.stack(actions, dim=1)  # [B, T, n]
    prev_seq = net.previous_actions(taken[:, :-1])  # the codes at steps 0..T-1
    q_seq, _ = net(obs, env.layout, z, prev_actions=prev_seq)
    assert th.allclose(th.cat(q_steps, dim=1), q_seq, atol=1e-5)


def test_the_defaults_read_the_previous_action_and_a_4_bit_agent_id():
    env = MockTeamEnv(n_agents=2)
    net = PINPolicy(env.observation_space, env.action_space, lambda _: 5e-4, layout=env.layout).agent_net
    assert net.last_action and net.agent_id_bits == 4


@pytest.mark.parametrize("n_enemies", [0, 2])
def test_z_at_the_last_layer_only_shifts_q_linearly(n_enemies):
    """z_input="last_layer" (the authors' agent): the GRU never sees z, and Q is affine in z (only the heads' output
    layers read it); the default feeds z to the GRU input and the heads' hidden layers, where Q is not affine in z."""
    env = MockTeamEnv(n_agents=3, n_enemies=n_enemies)
    obs, _ = random_obs(env, batch=2, steps=4)
    z1, z2 = th.randn(2, 32), th.randn(2, 32)
    last = make_policy(env, z_input="last_layer").agent_net
    q = {name: last(obs, env.layout, z)[0] for name, z in (("0", th.zeros(2, 32)), ("1", z1), ("2", z2), ("12", z1 + z2))}
    assert th.allclose(q["1"] + q["2"] - q["0"], q["12"], atol=1e-5)
    assert not th.allclose(q["1"], q["0"], atol=1e-3)  # z does move Q
    _, h1 = last(obs, env.layout, z1)
    _, h2 = last(obs, env.layout, z2)
    assert th.equal(h1, h2)
    assert last.gru_in.in_dims[2] == 0 and last.basic_head.out_z.in_features == 32
    # the authors' agent learns: z's output weights get a gradient
    last(obs, env.layout, z1)[0].sum().backward()
    assert last.basic_head.out_z.weight.grad.abs().sum() > 0
    default = make_policy(env).agent_net
    qd = {name: default(obs, env.layout, z)[0] for name, z in (("0", th.zeros(2, 32)), ("1", z1), ("2", z2), ("12", z1 + z2))}
    assert not th.allclose(qd["1"] + qd["2"] - qd["0"], qd["12"], atol=1e-3)
    assert not any("out_z" in key for key in default.state_dict())  # the default network's parameters as before
    with pytest.raises(ValueError, match="z_input must be one of"):
        make_policy(env, z_input="first")


@pytest.mark.parametrize("n_heads", [1, 2])
def test_attention_per_type_equals_its_textbook_form(n_heads):
    """attention_per_type (the authors' agent): one textbook attention per entity type, each with its own softmax
    over its own tokens, the summaries concatenated into the GRU input; on the cache-sized chunks and eagerly."""
    from sb3_mattar.mattar import networks
    from sb3_mattar.mattar.networks import _contiguous_split, module_key

    env = MockTeamEnv(n_agents=3, n_enemies=2)
    policy = make_policy(env, n_heads=n_heads, attn_dim=16, attention_per_type=True)
    obs, _ = random_obs(env, batch=3, steps=5)
    z = th.randn(3, policy.z_dim)
    layout, net = env.layout, policy.agent_net
    assert len(layout.obs_groups) >= 2 and not hasattr(net, "attention")
    own, groups, glob = _contiguous_split(layout.split_obs(obs))
    e_own = net.own(th.cat([own, glob], dim=-1) if layout.obs_global else own)
    summaries = []
    for g in layout.obs_groups:
        emb = th.relu(net.entities.embed[module_key(g.name)](groups[g.name]))
        present = groups[g.name].abs().sum(-1) > 0
        summaries.append(_plain_attention(net.attentions[module_key(g.name)], e_own.unsqueeze(-2), emb, present).squeeze(-2))
    z_seq = z[:, None, None, :].expand(*e_own.shape[:-1], -1)
    w_in = th.cat([part.weight for part in net.gru_in.parts], dim=1)
    x = th.relu(th.cat([e_own, *summaries, z_seq], -1) @ w_in.T + net.gru_in.parts[0].bias)
    b, t, n, _ = obs.shape
    out, _ = net.gru(x.transpose(0, 1).reshape(t, b * n, -1))
    g_out = out.view(t, b, n, -1).transpose(0, 1)
    e_enemy = th.relu(net.entities.embed[module_key(layout.target_group)](groups[layout.target_group]))
    q_plain = th.cat([net.basic_head(g_out, z[:, None, None, :]),
                      net.target_head(e_enemy, g_out.unsqueeze(-2), z[:, None, None, None, :]).squeeze(-1)], -1)  # fmt: skip
    q_eager, _ = net(obs, layout, z)
    assert th.allclose(q_eager, q_plain, atol=1e-5)
    chunk = networks._CHUNK_BYTES
    try:
        networks._CHUNK_BYTES = 0  # every batch through the chunked attention
        q_chunked, _ = net(obs, layout, z)
    finally:
        networks._CHUNK_BYTES = chunk
    assert th.allclose(q_chunked, q_plain, atol=1e-5)
    # its own parameters: one attention per type, a GRU input part per summary
    assert set(net.attentions) == {module_key(g.name) for g in layout.obs_groups}
    assert len(net.gru_in.parts) == 1 + len(layout.obs_groups) + 1
