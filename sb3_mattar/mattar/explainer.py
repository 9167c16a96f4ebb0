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
import json
import math
import time
import warnings
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecEnv
from torch import nn

from sb3_mattar.common.layout import OWN, EntityLayout
from sb3_mattar.common.team_env import TaskContractError
from sb3_mattar.common.validation import (
    NonFiniteError,
    all_finite,
    check_finite_array,
    check_finite_loss,
    check_int,
    check_mask,
    check_number,
    first_bad,
    mask_values_ok,
)
from sb3_mattar.mattar.task_rep import TaskRepresentation

TensorDict = dict[str, th.Tensor]


# ------------------------------------------------------------------------------------------------
# Data
# ------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class TransitionData:
    """Transitions ``(s, o, a, r, s', o')`` of one task, as numpy arrays of ``M`` joint steps.

    :param obs: ``[M, n_agents, obs_dim]`` observations.
    :param state: ``[M, state_dim]`` states.
    :param actions: ``[M, n_agents]`` integer actions.
    :param next_obs: ``[M, n_agents, obs_dim]`` next observations (the terminal observation at an episode end).
    :param next_state: ``[M, state_dim]`` next states.
    :param reward: ``[M]`` team rewards.
    :param layout: the task's entity layout.
    :param task_id: the task the data comes from.
    :param action_mask: optional ``[M, n_agents, n_actions]`` available actions at ``obs``.
    """

    obs: np.ndarray
    state: np.ndarray
    actions: np.ndarray
    next_obs: np.ndarray
    next_state: np.ndarray
    reward: np.ndarray
    layout: EntityLayout
    task_id: str = "task"
    action_mask: np.ndarray | None = None

    _FIELDS = ("obs", "state", "actions", "next_obs", "next_state", "reward")

    def __post_init__(self) -> None:
        if not isinstance(self.layout, EntityLayout):
            raise TypeError(f"TransitionData.layout must be an EntityLayout, got {type(self.layout).__name__}")
        lay, m = self.layout, len(self.obs)
        expected = {
            "obs": (m, lay.n_agents, lay.obs_dim),
            "state": (m, lay.state_dim),
            "actions": (m, lay.n_agents),
            "next_obs": (m, lay.n_agents, lay.obs_dim),
            "next_state": (m, lay.state_dim),
            "reward": (m,),
        }
        if self.action_mask is not None:
            expected["action_mask"] = (m, lay.n_agents, lay.n_actions)
        for name, shape in expected.items():
            value = np.asarray(getattr(self, name))
            if value.shape != shape:
                raise ValueError(
                    f"TransitionData({self.task_id!r}).{name} has shape {value.shape}, expected {shape} from the entity layout"
                )
        if m > 0 and (self.actions.min() < 0 or self.actions.max() >= lay.n_actions):
            raise ValueError(
                f"TransitionData({self.task_id!r}).actions must lie in [0, {lay.n_actions}), "
                f"found [{self.actions.min()}, {self.actions.max()}]"
            )
        for name in ("obs", "state", "next_obs", "next_state", "reward"):
            agent_axis = 1 if name in ("obs", "next_obs") else None
            check_finite_array(getattr(self, name), f"TransitionData({self.task_id!r}).{name}", agent_axis)

    def __len__(self) -> int:
        return len(self.obs)

    def batch(self, indices: np.ndarray, device: th.device | str = "cpu") -> TensorDict:
        """The transitions at ``indices`` as a dict of tensors (the input of :meth:`RepresentationExplainer.loss`)."""
        out = {name: th.as_tensor(getattr(self, name)[indices], device=device) for name in self._FIELDS}
        out["actions"] = out["actions"].long()
        for name in ("obs", "state", "next_obs", "next_state", "reward"):
            out[name] = out[name].float()
        return out

    def sample(self, batch_size: int, rng: np.random.Generator, device: th.device | str = "cpu") -> TensorDict:
        """A minibatch of ``batch_size`` transitions drawn uniformly with replacement."""
        if len(self) == 0:
            raise ValueError(f"cannot sample from an empty TransitionData ({self.task_id!r})")
        return self.batch(rng.integers(0, len(self), size=batch_size), device=device)

    def save(self, path: str) -> None:
        """Save to a ``.npz`` file (the layout is stored as JSON)."""
        arrays = {name: getattr(self, name) for name in self._FIELDS}
        if self.action_mask is not None:
            arrays["action_mask"] = self.action_mask
        np.savez_compressed(path, layout=json.dumps(self.layout.to_dict()), task_id=self.task_id, **arrays)

    @classmethod
    def load(cls, path: str) -> TransitionData:
        with np.load(path) as data:
            arrays = {name: data[name] for name in cls._FIELDS}
            mask = data.get("action_mask")
            layout = EntityLayout.from_dict(json.loads(str(data["layout"])))
            return cls(**arrays, layout=layout, task_id=str(data["task_id"]), action_mask=mask)


def sample_masked_actions(action_mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Uniformly random available actions, vectorised over all leading dimensions.

    The arg-max of i.i.d. uniform scores restricted to the available actions is uniform over them.
    A row with no available action gets action 0.

    :param action_mask: ``[..., n_actions]`` 0/1 availability.
    :return: ``[...]`` int64 actions.
    """
    scores = rng.random(action_mask.shape)
    scores[np.asarray(action_mask) <= 0] = -1.0
    return scores.argmax(axis=-1)


def _layout_of(vec_env: VecEnv) -> EntityLayout:
    try:  # the TeamEnv adapter's helper, when it is there
        from sb3_mattar.common.vec_env import get_layout
    except ImportError:
        get_layout = None
    if get_layout is not None:
        return get_layout(vec_env)
    layout = vec_env.get_attr("layout", indices=[0])[0]
    if not isinstance(layout, EntityLayout):
        raise TypeError(f"the environment's `layout` attribute must be an EntityLayout, got {type(layout).__name__}")
    return layout


def collect_random_transitions(
    vec_env: VecEnv,
    n_steps: int,
    seed: int | None = None,
    progress_bar: bool = False,
    task_id: str | None = None,
) -> TransitionData:
    """Run the uniform random policy over available actions and record the transitions.

    :param vec_env: a team VecEnv (dict observations ``obs`` / ``state`` / ``action_mask``, MultiDiscrete actions).
    :param n_steps: number of transitions, counted over all ``n_envs`` copies.
    :param seed: seeds the environments and the action sampling.
    :param progress_bar: show a progress bar.
    :param task_id: the id stored with the data (default: the environment's spec id, if any).
    :return: the transitions; at an episode end ``next_obs`` / ``next_state`` hold the terminal observation.
    """
    if not isinstance(vec_env, VecEnv):
        raise TypeError(f"collect_random_transitions expects an SB3 VecEnv, got {type(vec_env).__name__}")
    if not isinstance(vec_env.observation_space, spaces.Dict) or not {"obs", "state", "action_mask"} <= set(
        vec_env.observation_space.spaces
    ):
        raise TypeError(
            "collect_random_transitions expects dict observations with keys obs/state/action_mask, "
            f"got {vec_env.observation_space}"
        )
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    layout = _layout_of(vec_env)
    task_id = task_id or _env_id(vec_env)
    n_envs = vec_env.num_envs
    n_iters = math.ceil(n_steps / n_envs)
    size = n_iters * n_envs
    n, obs_dim, state_dim, n_actions = layout.n_agents, layout.obs_dim, layout.state_dim, layout.n_actions
    buf = {
        "obs": np.zeros((size, n, obs_dim), np.float32),
        "state": np.zeros((size, state_dim), np.float32),
        "actions": np.zeros((size, n), np.int64),
        "next_obs": np.zeros((size, n, obs_dim), np.float32),
        "next_state": np.zeros((size, state_dim), np.float32),
        "reward": np.zeros(size, np.float32),
        "action_mask": np.zeros((size, n, n_actions), np.uint8),
    }
    rng = np.random.default_rng(seed)
    if seed is not None:
        vec_env.seed(seed)
    obs = vec_env.reset()
    bar = _progress(n_iters * n_envs, progress_bar, f"random-policy steps on {task_id}")
    for it in range(n_iters):
        rows = slice(it * n_envs, (it + 1) * n_envs)
        actions = sample_masked_actions(obs["action_mask"], rng)
        buf["obs"][rows], buf["state"][rows], buf["action_mask"][rows] = obs["obs"], obs["state"], obs["action_mask"]
        buf["actions"][rows] = actions
        obs, rewards, dones, infos = vec_env.step(actions)
        buf["reward"][rows] = rewards
        buf["next_obs"][rows], buf["next_state"][rows] = obs["obs"], obs["state"]
        for i in np.flatnonzero(dones):
            # SB3 auto-reset: the returned obs already belongs to the next episode
            final = infos[i]["terminal_observation"]
            buf["next_obs"][it * n_envs + i], buf["next_state"][it * n_envs + i] = final["obs"], final["state"]
        if bar is not None:
            bar.update(n_envs)
    if bar is not None:
        bar.close()
    _check_collected(buf, n_envs, task_id)
    return TransitionData(**{k: v[:n_steps] for k, v in buf.items()}, layout=layout, task_id=task_id)


def _check_collected(buf: dict[str, np.ndarray], n_envs: int, task_id: str) -> None:
    """Raise naming the field, agent, collection step and env copy of the first NaN / infinite value or bad mask."""
    # what a step returned comes first: a bad observation shows in next_obs before it shows in obs
    for name in ("next_obs", "next_state", "reward", "obs", "state"):
        if all_finite(buf[name]):
            continue
        index, value = first_bad(buf[name])
        agent = f" of agent {index[1]}" if name in ("obs", "next_obs") else ""
        step, copy = index[0] // n_envs + 1, index[0] % n_envs
        when = "at the reset before" if name in ("obs", "state") else "returned by"
        raise NonFiniteError(
            f"task {task_id!r}: {name}{agent} is {value} {when} random-policy collection step {step} (env copy {copy}); "
            "the env must return finite observations, states and rewards. Nothing was trained on this data"
        )
    mask = buf["action_mask"]
    if mask_values_ok(mask) and mask.any(-1).all():
        return
    bad = ((mask != 0) & (mask != 1)).any(-1) | ~mask.any(-1)
    row, agent = (int(i) for i in np.argwhere(bad)[0])
    where = f"task {task_id!r}: action_mask at random-policy collection step {row // n_envs + 1} (env copy {row % n_envs})"
    check_mask(mask[row], where, batched=False, exc=TaskContractError)


def _env_id(vec_env: VecEnv) -> str:
    for attr in ("task_id", "spec"):
        try:
            value = vec_env.get_attr(attr, indices=[0])[0]
        except AttributeError:
            continue
        value = getattr(value, "id", value)
        if isinstance(value, str):
            return value
    return "task"


def _progress(total: int, enabled: bool, desc: str) -> Any:
    """A progress bar as SB3's ``progress_bar=True`` draws it (tqdm with rich), or None when disabled."""
    if not enabled:
        return None
    try:
        from tqdm import TqdmExperimentalWarning
        from tqdm.rich import tqdm

        warnings.filterwarnings("ignore", category=TqdmExperimentalWarning)
    except ImportError:
        from tqdm import tqdm
    return tqdm(total=total, desc=desc)


# ------------------------------------------------------------------------------------------------
# Model
# ------------------------------------------------------------------------------------------------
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
        self.embed = nn.ModuleDict({_key(t): _mlp(w, d, d) for t, w in in_widths.items()})
        self.obs_attention, self.state_attention = _Attention(d, n_heads), _Attention(d, n_heads)
        self.context = _mlp(3 * d, d, d)
        # trunk of each output type: relu(W_t e_k + U_t c_j); split so the state tokens' part is
        # computed once per sample and only the sum is formed per (agent, token)
        self.trunk = nn.ModuleDict({_key(t): nn.Linear(d, d) for t in out_widths})
        self.trunk_ctx = nn.ModuleDict({_key(t): nn.Linear(d, d, bias=False) for t in out_widths})
        # added to agent j's own state token: the one its action moves
        self.own_state_flag = nn.Parameter(th.zeros(d))
        specs = [_HeadSpec(_key(t), d, head_hidden, w) for t, w in out_widths.items()]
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
        emb = {t: self.embed[_key(t)](x) for t, x in self._input_tokens(batch, layout).items()}
        own = emb[OWN]
        obs_types = [t for t in emb if t.startswith("obs:")]
        state_types = [t for t in emb if t.startswith("state:")]
        h_obs = self.obs_attention(own, _cat([emb[t] for t in obs_types], own))
        h_state = self.state_attention(own, _cat([emb[t] for t in state_types], own[..., 0, :]))
        ctx = self.context(th.cat([own, h_obs, h_state], dim=-1))  # c_j [..., N, D]
        preds = {}
        for t, e in emb.items():
            u = self.trunk_ctx[_key(t)](ctx)
            if t == OWN:
                feat = self.trunk[_key(t)](e) + u
            elif t in obs_types:
                feat = self.trunk[_key(t)](e) + u.unsqueeze(-2)
            else:  # state tokens [..., L, D] -> one prediction per agent j [..., N, L, D]
                feat = self.trunk[_key(t)](e).unsqueeze(-3) + u.unsqueeze(-2)
                if t == f"state:{layout.agent_state_group}":
                    # agent j's own state token is token j of the group: only the diagonal (j, j) gets the flag
                    diagonal = feat.diagonal(dim1=-3, dim2=-2)  # a view [..., D, N]
                    diagonal += self.own_state_flag.unsqueeze(-1)
            # feat is a fresh sum that nothing else reads: the ReLU may overwrite it
            preds[t] = _apply_head(F.relu(feat, inplace=True), eta[_key(t)])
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

    def forward(self, batch: Mapping[str, th.Tensor], z: th.Tensor | np.ndarray) -> th.Tensor:
        return self.loss(batch, z)


def _key(token_type: str) -> str:
    # nn.ModuleDict keys may not contain "."
    return token_type.replace(".", "_").replace(":", "__")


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


# ------------------------------------------------------------------------------------------------
# Phase 1: training the explainer on the source tasks
# ------------------------------------------------------------------------------------------------
@dataclasses.dataclass
class ExplainerHistory(Mapping):
    """What :func:`train_explainer` did; reads as ``source id -> training loss of every update``.

    :param train: source id -> the training loss of every update.
    :param validation: ``(update, {source id: validation loss})`` at every evaluation.
    :param stopped_early: whether training stopped on a converged validation loss before ``n_updates``.
    :param seconds: wall-clock time of the training loop.
    """

    train: dict[str, list[float]]
    validation: list[tuple[int, dict[str, float]]] = dataclasses.field(default_factory=list)
    stopped_early: bool = False
    seconds: float = dataclasses.field(default=0.0, compare=False)

    @property
    def n_updates(self) -> int:
        """Updates done."""
        return len(next(iter(self.train.values()), []))

    @property
    def best_validation(self) -> tuple[int, dict[str, float]] | None:
        """The evaluation with the lowest total validation loss, or None without validation data."""
        return min(self.validation, key=lambda entry: sum(entry[1].values()), default=None)

    def __getitem__(self, task_id: str) -> list[float]:
        return self.train[task_id]

    def __iter__(self) -> Iterator[str]:
        return iter(self.train)

    def __len__(self) -> int:
        return len(self.train)


def train_explainer(
    explainer: RepresentationExplainer,
    datasets: Mapping[str, TransitionData],
    zs: Mapping[str, np.ndarray],
    n_updates: int,
    batch_size: int = 256,
    lr: float = 1e-3,
    lambda1: float = 1.0,
    lambda2: float = 10.0,
    logger: Logger | None = None,
    progress_bar: bool = False,
    seed: int | None = None,
    max_grad_norm: float = 10.0,
    log_interval: int = 100,
    eval_data: Mapping[str, TransitionData] | None = None,
    eval_interval: int = 100,
    patience: int | None = None,
    min_delta: float = 0.01,
    verbose: int = 0,
) -> ExplainerHistory:
    """Train theta on all source tasks at once; each task's z stays fixed (paper Section 2.1).

    Every update draws ``batch_size`` transitions from each source task and minimises the sum of
    the per-task losses ``J(theta) = sum_i J_{S_i}(theta)``.

    Early stopping: with ``eval_data`` the loss on it (the same sum over sources) is measured every
    ``eval_interval`` updates, and with ``patience`` training stops once ``patience`` evaluations in
    a row have not improved on the best one by a fraction ``min_delta``; ``n_updates`` stays the
    upper bound.

    :param explainer: the explainer to train (in place).
    :param datasets: source id -> random-policy transitions.
    :param zs: source id -> fixed representation z_i ``[task_rep_dim]``.
    :param n_updates: gradient steps (at most, with early stopping).
    :param batch_size: transitions per task per update.
    :param lr: Adam learning rate.
    :param lambda1: weight of the observation error.
    :param lambda2: weight of the reward error.
    :param logger: SB3 logger: ``repr/loss`` and ``repr/loss_<task_id>`` (mean over the last
        ``log_interval`` updates) and ``repr/updates`` are dumped every ``log_interval`` updates,
        ``repr/val_loss`` and ``repr/val_loss_<task_id>`` at every evaluation.
    :param progress_bar: show a progress bar (with the latest losses).
    :param seed: seeds the minibatch sampling.
    :param max_grad_norm: gradient-norm clip.
    :param log_interval: updates between two logger dumps.
    :param eval_data: source id -> held-out transitions for the validation loss (None: no validation).
    :param eval_interval: updates between two validation losses.
    :param patience: evaluations without improvement before stopping (None: never stop early).
    :param min_delta: relative improvement of the total validation loss that counts as one.
    :param verbose: 1 prints how long the remaining updates will take, measured on the first ones.
    :return: the :class:`ExplainerHistory` (per-source training curves, validation losses).
    """
    _check_sources(explainer, datasets, zs)
    check_int(n_updates, "n_updates", low=0, what="explainer training steps")
    check_int(batch_size, "batch_size", low=1, what="transitions per task per step")
    check_int(eval_interval, "eval_interval", low=1, what="updates between two validation losses")
    check_number(lr, "lr", low=0.0, low_open=True)
    check_number(max_grad_norm, "max_grad_norm", low=0.0, low_open=True, allow_inf=True)
    if patience is not None:
        check_int(patience, "patience", low=1, what="evaluations without improvement before stopping; None: no early stop")
        if not eval_data:
            raise ValueError("early stopping (patience) needs validation data: pass eval_data")
    if eval_data:
        missing = set(datasets) - set(eval_data)
        if missing:
            raise KeyError(f"eval_data has no validation transitions for {sorted(missing)}")
    device = explainer.own_state_flag.device
    rng = np.random.default_rng(seed)
    # tasks with the same layout (e.g. the Navigation goals) go through the model in one pass
    by_layout: dict[EntityLayout, list[str]] = {}
    for k, data in datasets.items():
        by_layout.setdefault(data.layout, []).append(k)
    z_group = {lay: th.as_tensor(np.stack([zs[k] for k in ks]), device=device).float() for lay, ks in by_layout.items()}
    optimizer = th.optim.Adam(explainer.parameters(), lr=lr)
    history = ExplainerHistory(train={k: [] for k in datasets})
    curves = history.train
    best: float | None = None
    waited = 0
    explainer.train()
    bar = _progress(n_updates, progress_bar, "phase 1: explainer updates")
    start = time.perf_counter()
    try:
        for update in range(1, n_updates + 1):
            losses = {}
            for lay, names in by_layout.items():
                batch = stack_batches([datasets[k].sample(batch_size, rng, device) for k in names])
                per_task = explainer.loss(batch, z_group[lay], lambda1, lambda2, reduce=False, layout=lay).mean(-1)
                losses.update(zip(names, per_task, strict=True))
            total = th.stack(list(losses.values())).sum()
            if not bool(th.isfinite(total)):
                bad = {k: float(v) for k, v in losses.items() if not th.isfinite(v)}
                check_finite_loss(float(total), "the representation explainer's loss", f"at phase-1 update {update} ({bad})")
            optimizer.zero_grad()
            total.backward()
            th.nn.utils.clip_grad_norm_(explainer.parameters(), max_grad_norm)
            optimizer.step()
            for k, value in losses.items():
                curves[k].append(value.item())
            if verbose >= 1 and update == min(_TIMED_UPDATES, n_updates) < n_updates:
                per_update = (time.perf_counter() - start) / update
                rest = _duration(per_update * (n_updates - update))
                print(
                    f"Phase 1: {per_update:.2f} s per explainer update: at most {rest} more for {n_updates - update} updates"
                    + (f" (fewer once the validation loss stops improving by {min_delta:.0%})" if patience else "")
                )
            if logger is not None and (update % log_interval == 0 or update == n_updates):
                recent = {k: float(np.mean(curve[-log_interval:])) for k, curve in curves.items()}
                logger.record("repr/loss", sum(recent.values()))
                for k, value in recent.items():
                    logger.record(f"repr/loss_{k}", value)
                logger.record("repr/updates", update)
                logger.dump(step=update)
            if eval_data and (update % eval_interval == 0 or update == n_updates):
                val = {k: prediction_error(explainer, eval_data[k], zs[k], lambda1, lambda2, seed=seed) for k in datasets}
                explainer.train()
                history.validation.append((update, val))
                if logger is not None:
                    logger.record("repr/val_loss", sum(val.values()))
                    for k, value in val.items():
                        logger.record(f"repr/val_loss_{k}", value)
                    logger.dump(step=update)
                if best is None or sum(val.values()) < best * (1.0 - min_delta):
                    best, waited = sum(val.values()), 0
                else:
                    waited += 1
                if patience is not None and waited >= patience and update < n_updates:
                    history.stopped_early = True
                    if verbose >= 1:
                        window = patience * eval_interval
                        print(
                            f"Phase 1: validation loss converged (no {min_delta:.0%} improvement in {window} updates): "
                            f"stopped after {update} of {n_updates} updates"
                        )
                    break
            if bar is not None:
                bar.update(1)
                if update % 10 == 0:
                    last_val = f", val {sum(history.validation[-1][1].values()):.4g}" if history.validation else ""
                    bar.set_postfix_str(f"loss {total.item():.4g}{last_val}")
    finally:
        if bar is not None:
            bar.close()
        explainer.eval()
    history.seconds = time.perf_counter() - start
    return history


# updates timed before the estimate of the rest is printed
_TIMED_UPDATES = 10


def _duration(seconds: float) -> str:
    """``95`` -> ``'1.6 min'``; ``20`` -> ``'20 s'``."""
    return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.1f} min"


def stack_batches(batches: list[TensorDict]) -> TensorDict:
    """Stack per-task batches of one layout along a new leading task dimension."""
    return {k: th.stack([b[k] for b in batches]) for k in batches[0]}


def _check_sources(
    explainer: RepresentationExplainer, datasets: Mapping[str, TransitionData], zs: Mapping[str, np.ndarray]
) -> None:
    if not datasets:
        raise ValueError("need at least one source task's data")
    for k, data in datasets.items():
        if not isinstance(data, TransitionData):
            raise TypeError(f"datasets[{k!r}] must be a TransitionData, got {type(data).__name__}")
        if k not in zs:
            raise KeyError(f"no task representation for source {k!r} (representations given for {sorted(zs)})")
        if np.shape(zs[k]) != (explainer.task_rep_dim,):
            raise ValueError(f"zs[{k!r}] has shape {np.shape(zs[k])}, expected ({explainer.task_rep_dim},)")
        explainer.check_layout(data.layout, name=f"source task {k!r}")


# ------------------------------------------------------------------------------------------------
# Transfer: inferring an unseen task's representation
# ------------------------------------------------------------------------------------------------
def infer_task_representation(
    explainer: RepresentationExplainer,
    data: TransitionData,
    source_zs: Mapping[str, np.ndarray],
    n_updates: int = 300,
    lr: float = 0.05,
    lambda_h: float = 0.1,
    lambda1: float = 1.0,
    lambda2: float = 10.0,
    lambda_loc: float = 1.0,
    source_data: Mapping[str, TransitionData] | None = None,
    task_id: str | None = None,
    progress_bar: bool = False,
    seed: int | None = None,
    batch_size: int = 512,
    eval_size: int = 4096,
) -> TaskRepresentation:
    """Fit an unseen task's z as a convex combination of the source representations (paper Section 2.1).

    theta is frozen; ``mu = softmax(w)`` with ``w`` initialised equal (zeros, so mu starts
    uniform); ``z = sum_i mu_i z_i``; Adam minimises, on ``data``,

        ``J(z(mu)) + lambda_h * H(mu) + lambda_loc * sum_i mu_i J(z_i)``

    with ``H(mu) = -sum_i mu_i log mu_i`` the Shannon entropy and ``J(z_i)`` the prediction loss
    of source i's own forward model on the new data (computed once: theta is frozen).

    Sign of the entropy term: the paper adds ``lambda H(mu)`` "to make the learning more stable"
    without saying whether it is minimised or maximised. We *minimise* it (``+lambda_h * H``),
    which pushes mu towards few sources; use a negative ``lambda_h`` to spread mu instead.
    The uniform start is a stationary point of H, so the prediction loss breaks the tie.

    Locality term (``lambda_loc``, not in the paper; ``lambda_loc=0`` is the paper's objective):
    the explainer is affine in z, so ``z(mu)`` generates a blend of the sources' forward models,
    and on Navigation blends of *distant* sources fit the data as well as near ones or better
    (mostly through the reward error): with ``lambda_loc=0``, inferring on source 4 itself gave
    mu = 0.49 on source 3 and 0.50 on source 5, and unseen goal 3 = (12, 10) got 0.8 on (12, 12)
    and 0.2 on (12, 2), a better fit than 0.6 / 0.4 on the two nearest goals (12, 12) / (12, 7).
    The term charges each source's weight with that source's own loss on the new data, so a
    mixture must be made of sources that each explain the data; with ``lambda_loc=1`` the
    objective is the blend's loss plus the expected loss of a source drawn from mu. It is linear
    in mu (it prefers the best single source) and the blend's loss grades the weights between the
    good sources. Both terms are prediction losses on the same data, so ``lambda_loc`` has no units
    and keeps its meaning across task families and loss scales (unlike ``lambda_h``).

    Measured on the case study's quick phase-1 budget (6 seeds x 8 unseen goals; the acceptance
    rule: mu's two largest weights on the two nearest sources, >= 0.7 together), ``lambda_loc=1``
    met the rule 48/48 times with ``lambda_h`` = 0 or 0.01 (and 32/32 on 4 seeds with 0.1; the
    paper's objective: 41/48 at 0.01, 33/48 at 0.1) and kept >= 0.98 on the source itself when
    inferring on each source (paper's objective: down to 0). ``lambda_loc=0.5`` was not enough
    (one self-inference put 0.01 on the source).

    :param explainer: the trained explainer (left unchanged).
    :param data: random-policy transitions of the new task.
    :param source_zs: source id -> z_i.
    :param n_updates: Adam steps on w.
    :param lr: Adam learning rate of w.
    :param lambda_h: weight of the entropy term.
    :param lambda1: weight of the observation error.
    :param lambda2: weight of the reward error.
    :param lambda_loc: weight of the locality term ``sum_i mu_i J(z_i)``; 0 gives the paper's objective.
    :param source_data: source id -> transitions; if given, ``source_errors`` holds the
        forward-model loss (without the entropy term) on each source's data driven by the new z.
    :param task_id: id of the new task (default: ``data.task_id``).
    :param progress_bar: show a progress bar.
    :param seed: seeds the minibatch sampling.
    :param batch_size: transitions per step.
    :param eval_size: transitions (at most) used to measure each source error and each source's own fit.
    :return: the inferred :class:`TaskRepresentation`.
    """
    if not isinstance(data, TransitionData):
        raise TypeError(f"data must be a TransitionData, got {type(data).__name__}")
    if not source_zs:
        raise ValueError("need at least one source task representation")
    check_int(n_updates, "n_updates", low=1, what="optimisation steps on mu")
    check_int(batch_size, "batch_size", low=1)
    check_int(eval_size, "eval_size", low=1)
    check_number(lr, "lr", low=0.0, low_open=True)
    for name, value in (("lambda_h", lambda_h), ("lambda1", lambda1), ("lambda2", lambda2), ("lambda_loc", lambda_loc)):
        check_number(value, name)
    explainer.check_layout(data.layout, name=f"task {task_id or data.task_id!r}")
    device = explainer.own_state_flag.device
    names = list(source_zs)
    z_src = th.as_tensor(np.stack([np.asarray(source_zs[k], np.float32) for k in names]), device=device)
    if z_src.shape[1] != explainer.task_rep_dim:
        raise ValueError(f"source representations have dimension {z_src.shape[1]}, expected {explainer.task_rep_dim}")
    rng = np.random.default_rng(seed)
    w = th.zeros(len(names), device=device, requires_grad=True)
    optimizer = th.optim.Adam([w], lr=lr)
    requires_grad = [p.requires_grad for p in explainer.parameters()]
    explainer.requires_grad_(False)  # freeze theta
    explainer.eval()
    own_fit = _own_fits(explainer, data, z_src, lambda1, lambda2, eval_size, seed) if lambda_loc else th.zeros_like(w)
    curve = []
    bar = _progress(n_updates, progress_bar, "transfer: inferring mu")
    try:
        for _ in range(n_updates):
            mu = th.softmax(w, dim=0)
            entropy = -(mu * th.log(mu.clamp(min=1e-12))).sum()
            loss = explainer.loss(data.sample(batch_size, rng, device), mu @ z_src, lambda1, lambda2, layout=data.layout)
            objective = loss + lambda_h * entropy + lambda_loc * (mu @ own_fit)
            value = objective.item()
            check_finite_loss(
                value,
                "the task-representation objective",
                f"at inference step {len(curve) + 1} of task {task_id or data.task_id!r} (prediction loss {loss.item()}, "
                f"entropy {entropy.item()}, lambda_h {lambda_h}, lambda_loc {lambda_loc}); mu was not updated",
            )
            optimizer.zero_grad()
            objective.backward()
            optimizer.step()
            curve.append(value)
            if bar is not None:
                bar.update(1)
                if len(curve) % 10 == 0:
                    top = int(mu.argmax())
                    bar.set_postfix_str(f"objective {curve[-1]:.4g}, largest mu {mu[top].item():.2f} on {names[top]}")
    finally:
        for p, flag in zip(explainer.parameters(), requires_grad, strict=True):
            p.requires_grad_(flag)
        if bar is not None:
            bar.close()
    with th.no_grad():
        mu = th.softmax(w, dim=0)
        z = mu @ z_src
    errors = {}
    if source_data is not None:
        errors = {k: prediction_error(explainer, d, z, lambda1, lambda2, eval_size, seed) for k, d in source_data.items()}
    return TaskRepresentation(
        task_id=task_id or data.task_id,
        weights={k: float(m) for k, m in zip(names, mu.tolist(), strict=True)},
        z=z.cpu().numpy().astype(np.float32),
        loss_curve=curve,
        source_errors=errors,
    )


def _own_fits(
    explainer: RepresentationExplainer,
    data: TransitionData,
    z_src: th.Tensor,
    lambda1: float,
    lambda2: float,
    eval_size: int,
    seed: int | None,
) -> th.Tensor:
    """``J(z_i)`` of every source i on ``data``, on the fixed subset :func:`prediction_error` draws."""
    fits = [prediction_error(explainer, data, z_i, lambda1, lambda2, eval_size, seed) for z_i in z_src]
    return th.tensor(fits, dtype=th.float32, device=z_src.device)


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
