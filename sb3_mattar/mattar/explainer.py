"""The representation explainer: a hypernetwork that turns a task representation into a forward model.

Phase 1 (paper Section 2.1): every source task i has a fixed representation z_i. The explainer
f_theta maps z_i to the parameters eta_i of the last layers of a forward model that, for every
agent j, predicts the next state s', agent j's next observation o'_j and the team reward r from
(s, o_j, a_j). theta is trained on random-policy data of all source tasks at once.

Transfer: theta is frozen and an unseen task's z = sum_i mu_i z_i is fitted by minimising the
same prediction loss on that task's random-policy data (plus an entropy term on mu).

The forward model reads entity tokens (:class:`~sb3_mattar.common.layout.EntityLayout`) and
predicts the next value of every token with a head per entity *type*, so one explainer serves
every team size of a task family. There are no per-task heads: the only thing that tells two
tasks apart is z.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import numpy as np
import torch as th
import torch.nn.functional as F
from torch import nn

from sb3_mattar.common.layout import OWN, EntityLayout
from sb3_mattar.mattar.networks import module_key
from sb3_mattar.mattar.transitions import TensorDict, TransitionData


def _mlp(in_dim: int, out_dim: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, out_dim), nn.ReLU())


class _Attention(nn.Module):
    """Multi-head attention of query tokens over a set of key/value tokens.

    :param dim: token embedding size.
    :param n_heads: attention heads (must divide ``dim``).
    """

    def __init__(self, dim: int, n_heads: int) -> None:
        super().__init__()
        if dim % n_heads:
            raise ValueError(f"embed_dim={dim} must be divisible by n_heads={n_heads}")
        self.n_heads = n_heads
        self.q, self.k, self.v = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)

    def forward(self, query: th.Tensor, tokens: th.Tensor, fold: bool = True) -> th.Tensor:
        """Attend from ``query [..., N, D]`` to ``tokens``, zeros when there are no tokens.

        ``tokens [..., N, K, D]``: every query has its own tokens (agent j's observation);
        ``tokens [..., K, D]``: all N queries share them (the state), computed once per sample.

        :param fold: with per-query tokens, fold the key and value maps into the query and the
            output (:meth:`_folded`, the same function); False computes them token by token.
        """
        if tokens.shape[-2] == 0:
            return th.zeros_like(query)
        shared = tokens.dim() == query.dim()
        if fold and not shared:
            return self._folded(query, tokens)
        h, d = self.n_heads, query.shape[-1]
        # [batch, heads, queries, d / h]: a shared set has N queries, an own set one query each
        q = self.q(query).reshape(-1, query.shape[-2] if shared else 1, h, d // h).transpose(1, 2)
        k, v = (f(tokens).reshape(-1, tokens.shape[-2], h, d // h).transpose(1, 2) for f in (self.k, self.v))
        return F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(query.shape)

    def _folded(self, query: th.Tensor, tokens: th.Tensor) -> th.Tensor:
        """Attention over per-query tokens with no key or value map applied to the tokens.

        Head h scores token e_k with ``q_h . (W_kh e_k + b_kh) = (W_kh^T q_h) . e_k + q_h . b_kh``;
        the last term is the same for every k, so the softmax drops it. Its output is
        ``sum_k a_k (W_vh e_k + b_vh) = W_vh (sum_k a_k e_k) + b_vh``, as the a_k sum to 1. Both
        maps then act once per query instead of once per token: with 17 tokens per query (Spread-9)
        that is 8x fewer multiply-adds in this attention.
        """
        h, d = self.n_heads, query.shape[-1]
        dh = d // h
        keys = tokens.reshape(-1, 1, tokens.shape[-2], d)  # [M, 1, K, D], M = all queries
        q = self.q(query).reshape(-1, h, dh).transpose(0, 1)  # [H, M, dh]
        qk = (q @ self.k.weight.view(h, dh, d)).transpose(0, 1)  # [M, H, D]: W_kh^T q_h
        # the H heads as H queries of one D-wide head over the raw tokens (keys = values = e_k)
        pooled = F.scaled_dot_product_attention(qk.unsqueeze(1), keys, keys, scale=dh**-0.5)  # [M, 1, H, D]
        out = pooled.squeeze(1).transpose(0, 1) @ self.v.weight.view(h, dh, d).transpose(1, 2)  # [H, M, dh]
        out = out + self.v.bias.view(h, 1, dh)
        return out.transpose(0, 1).reshape(query.shape)


@dataclasses.dataclass(frozen=True)
class _HeadSpec:
    name: str
    in_dim: int
    hidden: int
    out_dim: int

    @property
    def shapes(self) -> list[tuple[int, ...]]:
        return [(self.in_dim, self.hidden), (self.hidden,), (self.hidden, self.out_dim), (self.out_dim,)]


class _HyperHeads(nn.Module):
    """The hypernetwork f_theta: z -> eta, the parameters of one two-layer head per output type.

    The final layer's bias holds a standard initialisation of every generated layer and its weight
    starts small, so at initialisation every z gives a sensibly scaled forward model and training
    grows the z-dependent part.
    """

    def __init__(self, specs: list[_HeadSpec], z_dim: int, hidden: int) -> None:
        super().__init__()
        self.specs = specs
        self.sizes = [math.prod(s) for spec in specs for s in spec.shapes]
        # hidden=0: an affine map, so a convex mix of source z's generates the same mix of their parameters
        self.body = nn.Sequential(nn.Linear(z_dim, hidden), nn.ReLU()) if hidden else nn.Identity()
        self.out = nn.Linear(hidden or z_dim, sum(self.sizes))
        with th.no_grad():
            self.out.weight.mul_(0.1)
            self.out.bias.copy_(th.cat([_default_init(spec) for spec in specs]))

    def forward(self, z: th.Tensor) -> dict[str, list[th.Tensor]]:
        """``z [..., z_dim]`` -> ``{head: [W1, b1, W2, b2]}``, each with z's leading dimensions."""
        flat = self.out(self.body(z)).split(self.sizes, dim=-1)
        params, i = {}, 0
        for spec in self.specs:
            params[spec.name] = [flat[i + k].reshape(*z.shape[:-1], *shape) for k, shape in enumerate(spec.shapes)]
            i += len(spec.shapes)
        return params


def _default_init(spec: _HeadSpec) -> th.Tensor:
    first, second = nn.Linear(spec.in_dim, spec.hidden), nn.Linear(spec.hidden, spec.out_dim)
    # small last layer: a residual forward model starts near "nothing changes"
    second.weight.data.mul_(0.1)
    second.bias.data.zero_()
    return th.cat([first.weight.T.flatten(), first.bias, second.weight.T.flatten(), second.bias])


def _apply_head(x: th.Tensor, params: list[th.Tensor]) -> th.Tensor:
    """A generated two-layer head on ``x [..., in_dim]``: one batched matmul per layer for the whole batch.

    With one parameter set per task (a leading ``T`` dimension on the parameters and on ``x``),
    each task's samples use their own set through ``th.baddbmm``.
    """
    w1, b1, w2, b2 = params
    if w1.dim() == 2:
        # one matmul with its bias per layer (a separate bias add would be one more pass over the hidden units)
        hidden = F.relu(th.addmm(b1, x.reshape(-1, x.shape[-1]), w1), inplace=True)
        return th.addmm(b2, hidden, w2).reshape(*x.shape[:-1], w2.shape[-1])
    # fold every sample of a task into one matrix: a broadcast matmul would copy the weights per sample
    flat = x.reshape(w1.shape[0], -1, x.shape[-1])
    hidden = F.relu(th.baddbmm(b1.unsqueeze(1), flat, w1), inplace=True)
    return th.baddbmm(b2.unsqueeze(1), hidden, w2).reshape(*x.shape[:-1], w2.shape[-1])


class RepresentationExplainer(nn.Module):
    """The representation explainer f_theta and the forward model f_eta it parameterises.

    For every agent j the forward model embeds its own token (with the observation's global
    features and the one-hot of its basic action) and every other entity token of o_j (tokens of
    the target group get a "targeted by a_j" flag) with an MLP per entity type; state tokens are
    embedded once per sample. Attention of the own embedding over o_j's tokens and over the state
    tokens gives a context c_j. Every next token k is predicted from ``relu(W_t e_k + U_t c_j)``
    (plus a learned flag on agent j's own state token) by a *generated* head per entity type
    (residual: the head predicts the change of the token); the reward from c_j by a generated
    head. Only the generated heads depend on z.

    :param layout: an entity layout of the task family (counts may differ between tasks; widths may not).
    :param task_rep_dim: m, the dimension of z.
    :param embed_dim: token embedding and context size.
    :param head_hidden: hidden units of each generated head.
    :param hyper_hidden: hidden units of the hypernetwork; 0 (default) makes it affine, eta = eta_0 + U z.
        An affine map loses nothing on the sources (orthonormal z_i are linearly independent, so
        any eta_i can be reached) and makes the mixture z = sum mu_i z_i generate the mixture
        sum mu_i eta_i of the source forward models, which keeps the transfer objective smooth in
        mu. On Navigation a ReLU hypernetwork (64 hidden) put 0.997 of mu on the wrong source when
        inferring on source 5 itself; the affine one recovers all eight sources (>= 0.99).
    :param n_heads: attention heads.
    """

    def __init__(
        self,
        layout: EntityLayout,
        task_rep_dim: int = 32,
        embed_dim: int = 64,
        head_hidden: int = 32,
        hyper_hidden: int = 0,
        n_heads: int = 4,
    ) -> None:
        super().__init__()
        if not isinstance(layout, EntityLayout):
            raise TypeError(f"RepresentationExplainer expects an EntityLayout, got {type(layout).__name__}")
        self.layout = layout
        self.task_rep_dim = task_rep_dim
        d = embed_dim
        # constructor arguments besides the layout, to rebuild the explainer when loading a model
        self.hparams = {
            "task_rep_dim": task_rep_dim,
            "embed_dim": d,
            "head_hidden": head_hidden,
            "hyper_hidden": hyper_hidden,
            "n_heads": n_heads,
        }
        # token types and their input/output widths; a target token carries one extra "targeted" flag
        out_widths = {OWN: layout.own_width + layout.obs_global}
        in_widths = {OWN: out_widths[OWN] + layout.n_basic_actions}
        for g in layout.obs_groups:
            out_widths[f"obs:{g.name}"] = g.width
            in_widths[f"obs:{g.name}"] = g.width + int(g.name == layout.target_group)
        for g in layout.state_groups:
            out_widths[f"state:{g.name}"] = in_widths[f"state:{g.name}"] = g.width
        if layout.state_global:
            out_widths["state:global"] = in_widths["state:global"] = layout.state_global
        self.out_widths = out_widths
        self.embed = nn.ModuleDict({module_key(t): _mlp(w, d, d) for t, w in in_widths.items()})
        self.obs_attention, self.state_attention = _Attention(d, n_heads), _Attention(d, n_heads)
        self.context = _mlp(3 * d, d, d)
        # trunk of each output type: relu(W_t e_k + U_t c_j); split so the state tokens' part is
        # computed once per sample and only the sum is formed per (agent, token)
        self.trunk = nn.ModuleDict({module_key(t): nn.Linear(d, d) for t in out_widths})
        self.trunk_ctx = nn.ModuleDict({module_key(t): nn.Linear(d, d, bias=False) for t in out_widths})
        # added to agent j's own state token: the one its action moves
        self.own_state_flag = nn.Parameter(th.zeros(d))
        specs = [_HeadSpec(module_key(t), d, head_hidden, w) for t, w in out_widths.items()]
        specs.append(_HeadSpec("reward", d, head_hidden, 1))
        self.hyper = _HyperHeads(specs, task_rep_dim, hyper_hidden)

    # -- layout -------------------------------------------------------------------------------------
    def check_layout(self, layout: EntityLayout, name: str = "task") -> None:
        """Raise :class:`LayoutError` if ``layout`` cannot be read by this explainer."""
        if not isinstance(layout, EntityLayout):
            raise TypeError(f"expected an EntityLayout for {name}, got {type(layout).__name__}")
        layout.check_compatible(self.layout, name=name, other_name="the representation explainer")

    # -- forward model ------------------------------------------------------------------------------
    def generate(self, z: th.Tensor | np.ndarray) -> dict[str, list[th.Tensor]]:
        """eta = f_theta(z); ``z`` may be a differentiable function of other parameters (e.g. mu).

        :param z: ``[task_rep_dim]``, or ``[T, task_rep_dim]`` for T tasks at once.
        :return: per head ``[W1, b1, W2, b2]``, each with a leading ``T`` dimension when z has one.
        """
        z = th.as_tensor(z, dtype=th.float32, device=self.own_state_flag.device)
        if z.dim() not in (1, 2) or z.shape[-1] != self.task_rep_dim:
            raise ValueError(f"z must have shape ({self.task_rep_dim},) or (T, {self.task_rep_dim}), got {tuple(z.shape)}")
        return self.hyper(z)

    def predict(self, batch: Mapping[str, th.Tensor], layout: EntityLayout, z: th.Tensor | np.ndarray) -> TensorDict:
        """Predictions of the forward model driven by ``z``, for every agent j of every sample.

        :param batch: dict with ``obs [B, N, obs_dim]``, ``state [B, S]`` and ``actions [B, N]`` tensors;
            with ``z [T, m]`` (T tasks of this layout at once) every tensor has a leading ``T`` dimension.
        :param layout: the batch's entity layout.
        :param z: ``[m]`` or ``[T, m]``.
        :return: ``{"own": [B, N, w], "obs:<g>": [B, N, K, w], "state:<g>": [B, N, L, w],
            "state:global": [B, N, 1, w], "reward": [B, N]}`` (absolute next values, not changes;
            with a leading ``T`` where z has one).
        """
        changes = self._changes(batch, layout, z)
        current = _tokens(batch["obs"], batch["state"], layout)
        return {t: current[t] + change if t != "reward" else change for t, change in changes.items()}

    def _changes(self, batch: Mapping[str, th.Tensor], layout: EntityLayout, z: th.Tensor | np.ndarray) -> TensorDict:
        """The forward model's outputs: the predicted *change* of every token, and the reward (see :meth:`predict`)."""
        eta = self.generate(z)
        emb = {t: self.embed[module_key(t)](x) for t, x in self._input_tokens(batch, layout).items()}
        own = emb[OWN]
        obs_types = [t for t in emb if t.startswith("obs:")]
        state_types = [t for t in emb if t.startswith("state:")]
        h_obs = self.obs_attention(own, _cat([emb[t] for t in obs_types], own))
        h_state = self.state_attention(own, _cat([emb[t] for t in state_types], own[..., 0, :]))
        ctx = self.context(th.cat([own, h_obs, h_state], dim=-1))  # c_j [..., N, D]
        preds = {}
        for t, e in emb.items():
            u = self.trunk_ctx[module_key(t)](ctx)
            if t == OWN:
                feat = self.trunk[module_key(t)](e) + u
            elif t in obs_types:
                feat = self.trunk[module_key(t)](e) + u.unsqueeze(-2)
            else:  # state tokens [..., L, D] -> one prediction per agent j [..., N, L, D]
                feat = self.trunk[module_key(t)](e).unsqueeze(-3) + u.unsqueeze(-2)
                if t == f"state:{layout.agent_state_group}":
                    # agent j's own state token is token j of the group: only the diagonal (j, j) gets the flag
                    diagonal = feat.diagonal(dim1=-3, dim2=-2)  # a view [..., D, N]
                    diagonal += self.own_state_flag.unsqueeze(-1)
            # feat is a fresh sum that nothing else reads: the ReLU may overwrite it
            preds[t] = _apply_head(F.relu(feat, inplace=True), eta[module_key(t)])
        preds["reward"] = _apply_head(ctx, eta["reward"]).squeeze(-1)
        return preds

    def _input_tokens(self, batch: Mapping[str, th.Tensor], layout: EntityLayout) -> TensorDict:
        obs, state, actions = batch["obs"], batch["state"], batch["actions"].long()
        own, groups, obs_global = layout.split_obs(obs)
        basic = F.one_hot(actions.clamp(max=layout.n_basic_actions), layout.n_basic_actions + 1)[..., :-1]
        out = {OWN: th.cat([own, obs_global, basic.to(own.dtype)], dim=-1)}
        for name, tok in groups.items():
            if name == layout.target_group:
                # action n_basic + k targets token k; basic actions target nothing
                k = th.arange(tok.shape[-2], device=tok.device)
                flag = (actions.unsqueeze(-1) - layout.n_basic_actions == k).to(tok.dtype)
                tok = th.cat([tok, flag.unsqueeze(-1)], dim=-1)
            out[f"obs:{name}"] = tok
        state_groups, state_global = layout.split_state(state)
        out.update({f"state:{name}": tok for name, tok in state_groups.items()})
        if layout.state_global:
            out["state:global"] = state_global.unsqueeze(-2)  # one global token
        return out

    # -- loss -----------------------------------------------------------------------------------------
    def loss(
        self,
        batch: Mapping[str, th.Tensor],
        z: th.Tensor | np.ndarray,
        lambda1: float = 1.0,
        lambda2: float = 10.0,
        reduce: bool = True,
        layout: EntityLayout | None = None,
    ) -> th.Tensor:
        """The forward-model prediction loss J (paper Section 2.1) of a batch driven by ``z``.

        Per sample, over the agents j alive at time t (agent j's observation not all zero):
        ``mean_j [ e_s + lambda1 * e_o + lambda2 * (r_hat - r)^2 ]``, where ``e_s`` is the squared
        error summed over a state token's features and averaged over the state tokens that exist,
        and ``e_o`` likewise over agent j's observation tokens (own token included).

        Normalisation: the paper sums over agents and over features. We average over agents and
        over tokens, so that tasks of different team sizes weigh alike in the phase-1 sum and the
        transfer objective has the same scale (hence the same sensible ``lambda_h``) for any team.

        Absent entities: a *state* token that is all zero at t and t+1 is masked: a unit that is
        dead or padding (or, in Navigation, the goal while no agent sees it); a token that
        appears (zero -> nonzero, e.g. the goal coming into sight) or vanishes is a real target.
        *Observation* tokens all count, including an unseen entity that stays unseen: for agent
        j, "zero stays zero" vs "becomes visible" is part of the dynamics that tells tasks apart.
        An agent whose whole observation is zero (dead) is left out.

        :param batch: dict with ``obs, state, actions, next_obs, next_state, reward`` tensors
            (:meth:`TransitionData.batch`).
        :param z: the task representation ``[task_rep_dim]`` (tensor or array), or ``[T, task_rep_dim]``
            for T tasks of one layout at once, the batch tensors then having a leading ``T`` dimension.
        :param lambda1: weight of the observation error.
        :param lambda2: weight of the reward error.
        :param reduce: return the mean over all samples instead of the per-sample losses.
        :param layout: the batch's entity layout (default: the explainer's own).
        :return: scalar loss, or per-sample losses ``[B]`` (``[T, B]``).
        """
        layout = layout or self.layout
        changes = self._changes(batch, layout, z)
        targets = _tokens(batch["next_obs"], batch["next_state"], layout, expand_state=True)
        current = _tokens(batch["obs"], batch["state"], layout, expand_state=True)
        e_obs, n_obs, e_state, n_state = 0.0, 0, 0.0, 0
        for t, target in targets.items():
            # (current + change - target)^2 with the data's part formed once, outside the graph
            sq = (changes[t] - (target - current[t])).pow(2).sum(-1)
            if t == OWN:
                e_obs, n_obs = e_obs + sq, n_obs + 1
            elif t.startswith("obs:"):
                e_obs, n_obs = e_obs + sq.sum(-1), n_obs + sq.shape[-1]
            else:
                exists = (current[t].abs().sum(-1) + target.abs().sum(-1)) > 0
                e_state, n_state = e_state + (sq * exists).sum(-1), n_state + exists.sum(-1)
        e_obs = e_obs / max(n_obs, 1)
        if isinstance(n_state, th.Tensor):
            e_state = e_state / n_state.clamp(min=1)
        e_reward = (changes["reward"] - batch["reward"].unsqueeze(-1)).pow(2)
        per_agent = e_state + lambda1 * e_obs + lambda2 * e_reward
        alive = (batch["obs"].abs().sum(-1) > 0).to(per_agent.dtype)
        per_sample = (per_agent * alive).sum(-1) / alive.sum(-1).clamp(min=1)
        return per_sample.mean() if reduce else per_sample

    def forward(
        self, batch: Mapping[str, th.Tensor], z: th.Tensor | np.ndarray, layout: EntityLayout | None = None
    ) -> TensorDict:
        """The forward model's predictions (:meth:`predict`, on the explainer's own layout by default); the
        loss is :meth:`loss`."""
        return self.predict(batch, layout or self.layout, z)


def _cat(tokens: list[th.Tensor], like: th.Tensor) -> th.Tensor:
    if not tokens:
        return like.new_zeros(*like.shape[:-1], 0, like.shape[-1])
    return th.cat(tokens, dim=-2)


def _tokens(obs: th.Tensor, state: th.Tensor, layout: EntityLayout, expand_state: bool = True) -> TensorDict:
    """Split ``obs [B, N, obs_dim]`` and ``state [B, S]`` into the token dict of :meth:`RepresentationExplainer.predict`."""
    own, groups, obs_global = layout.split_obs(obs)
    out = {OWN: th.cat([own, obs_global], dim=-1)}
    out.update({f"obs:{name}": tok for name, tok in groups.items()})
    state_groups, state_global = layout.split_state(state)
    n = layout.n_agents
    for name, tok in state_groups.items():
        out[f"state:{name}"] = _per_agent(tok, n) if expand_state else tok
    if layout.state_global:
        g = state_global.unsqueeze(-2)
        out["state:global"] = _per_agent(g, n) if expand_state else g
    return out


def _per_agent(tokens: th.Tensor, n_agents: int) -> th.Tensor:
    """State tokens ``[..., L, w]`` -> ``[..., n_agents, L, w]`` (the same state for every agent j)."""
    return tokens.unsqueeze(-3).expand(*tokens.shape[:-2], n_agents, *tokens.shape[-2:])


@th.no_grad()
def prediction_error(
    explainer: RepresentationExplainer,
    data: TransitionData,
    z: th.Tensor | np.ndarray,
    lambda1: float = 1.0,
    lambda2: float = 10.0,
    max_samples: int = 4096,
    seed: int | None = None,
    batch_size: int = 4096,
) -> float:
    """The forward model's mean prediction loss on (a fixed random subset of) ``data`` when driven by ``z``."""
    explainer.check_layout(data.layout, name=f"task {data.task_id!r}")
    rng = np.random.default_rng(seed)
    n = min(len(data), max_samples)
    indices = rng.choice(len(data), size=n, replace=False) if n < len(data) else np.arange(n)
    device = explainer.own_state_flag.device
    total = 0.0
    for start in range(0, n, batch_size):
        batch = data.batch(indices[start : start + batch_size], device)
        total += explainer.loss(batch, z, lambda1, lambda2, reduce=False, layout=data.layout).sum().item()
    return total / max(n, 1)
