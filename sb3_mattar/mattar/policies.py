"""PINPolicy: MATTAR's population-invariant value-decomposition policy (docs/design.md).

The agent network and the attention mixer (:mod:`~sb3_mattar.mattar.networks`), their target
copies and the optimizer; :meth:`PINPolicy.act` is one epsilon-greedy step of ``n_envs`` teams.
"""

from __future__ import annotations

import contextlib
import copy
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import Schedule
from torch import nn

from sb3_mattar.common.layout import EntityLayout
from sb3_mattar.mattar.networks import MASKED_LOGIT, AgentNetwork, AttentionMixer
from sb3_mattar.mattar.transitions import sample_masked_actions

# the reduced precisions of ``PINPolicy(autocast_dtype=...)`` (None: fp32)
AUTOCAST_DTYPES = (None, "bfloat16")


class PINPolicy(BasePolicy):
    """MATTAR's population-invariant network: agent network + attention QMIX mixer, with target copies.

    The observation and action spaces are those of the first source task; the networks themselves
    only depend on the entity *types* of ``layout`` and serve every task of the family.

    :param observation_space: observation space of the first source task.
    :param action_space: action space of the first source task.
    :param lr_schedule: learning rate schedule.
    :param layout: entity layout of a task of the family (or its ``to_dict()``).
    :param task_rep_dim: size of the task representation z.
    :param use_task_rep: False removes z from both networks (the paper's "w/o task rep." ablation).
    :param embed_dim: entity embedding size of the agent network (the authors' ``entity_embed_dim``).
    :param hidden_dim: GRU hidden size.
    :param mixing_embed_dim: mixer hidden size.
    :param hypernet_dim: hidden size of the mixer's hypernetworks, state embeddings and state attention.
    :param attn_dim: query / key size of both attentions, over all heads.
    :param n_heads: heads of both attentions.
    :param agent_id_bits: width of the binary agent index in the agent network's input (0: none;
        the authors use 4). Lets agents break ties by index, e.g. who yields when two want one cell.
    :param last_action: the agent network also reads the agent's previous action.
    :param z_input: where the agent network reads z: ``"all"`` (GRU input and heads) or ``"last_layer"`` (the
        heads' output layers only, as the authors' agent).
    :param attention_per_type: one attention (and softmax) per entity type in the agent network, summaries
        concatenated, as the authors' agent; default one attention over every token.
    :param autocast_dtype: ``"bfloat16"`` runs the training forward passes (online and target networks) under
        CPU autocast: matrix products in bf16 (the GRU's too; its state stays fp32), the agent's entity attention
        and the TD loss in fp32. Faster on CPUs with bf16 instructions; its effect on learning is not measured yet.
        None (default): fp32 throughout. Acting is always fp32.
    :param optimizer_class: optimizer; Adam as EPyMARL's QMIX (pymarl's original uses
        ``th.optim.RMSprop``, which gets pymarl's ``alpha=0.99, eps=1e-5`` unless given other kwargs).
    :param optimizer_kwargs: optimizer arguments other than the learning rate.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        layout: EntityLayout | dict[str, Any] | None = None,
        task_rep_dim: int = 32,
        use_task_rep: bool = True,
        embed_dim: int = 64,
        hidden_dim: int = 64,
        mixing_embed_dim: int = 32,
        hypernet_dim: int = 64,
        attn_dim: int = 64,
        n_heads: int = 1,
        agent_id_bits: int = 4,
        last_action: bool = True,
        z_input: str = "all",
        attention_per_type: bool = False,
        autocast_dtype: str | None = None,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if optimizer_kwargs is None and optimizer_class is th.optim.RMSprop:
            optimizer_kwargs = {"alpha": 0.99, "eps": 1e-5}
        super().__init__(observation_space, action_space, optimizer_class=optimizer_class, optimizer_kwargs=optimizer_kwargs)
        if layout is None:
            raise ValueError("PINPolicy needs the entity layout of the task family (layout=...)")
        if autocast_dtype not in AUTOCAST_DTYPES:
            raise ValueError(f"autocast_dtype must be one of {sorted(AUTOCAST_DTYPES, key=str)}, got {autocast_dtype!r}")
        self.autocast_dtype = autocast_dtype
        self.layout = layout if isinstance(layout, EntityLayout) else EntityLayout.from_dict(layout)
        self.use_task_rep = use_task_rep
        self.task_rep_dim = task_rep_dim
        self.z_dim = task_rep_dim if use_task_rep else 0
        self.net_kwargs = {
            "embed_dim": embed_dim,
            "hidden_dim": hidden_dim,
            "mixing_embed_dim": mixing_embed_dim,
            "hypernet_dim": hypernet_dim,
            "attn_dim": attn_dim,
            "n_heads": n_heads,
            "agent_id_bits": agent_id_bits,
            "last_action": last_action,
            "z_input": z_input,
            "attention_per_type": attention_per_type,
        }
        attention = {"attn_dim": attn_dim, "n_heads": n_heads}
        inputs = {"agent_id_bits": agent_id_bits, "last_action": last_action, "z_input": z_input}
        inputs["attention_per_type"] = attention_per_type
        self.agent_net = AgentNetwork(self.layout, self.z_dim, embed_dim, hidden_dim, **attention, **inputs)
        self.mixer = AttentionMixer(self.layout, self.z_dim, mixing_embed_dim, hypernet_dim, **attention)
        self.agent_net_target = copy.deepcopy(self.agent_net)
        self.mixer_target = copy.deepcopy(self.mixer)
        for module in (self.agent_net_target, self.mixer_target):
            module.requires_grad_(False)
        self.optimizer = self.make_optimizer(lr_schedule(1))

    def make_optimizer(self, lr: float) -> th.optim.Optimizer:
        """A new optimizer (``optimizer_class``) over the online networks' parameters."""
        return self.optimizer_class(self.online_parameters(), lr=lr, **self._fast_optimizer_kwargs())

    def _fast_optimizer_kwargs(self) -> dict[str, Any]:
        """The optimizer arguments plus a multi-tensor implementation where torch has one for CPU and GPU.

        The per-parameter loop of Adam / RMSprop costs several ms per update on CPU (~50 small
        tensors); fused Adam and foreach RMSprop do the same maths in a few kernels. Not saved:
        ``optimizer_kwargs`` stays what the user gave, and a user's ``fused``/``foreach`` wins.
        """
        kwargs = dict(self.optimizer_kwargs)
        if "fused" in kwargs or "foreach" in kwargs:
            return kwargs
        if self.optimizer_class in (th.optim.Adam, th.optim.AdamW):
            kwargs["fused"] = True
        elif self.optimizer_class is th.optim.RMSprop:
            kwargs["foreach"] = True
        return kwargs

    def autocast(self) -> contextlib.AbstractContextManager:
        """The context of the training forward passes: CPU autocast to ``autocast_dtype``, or nothing when None."""
        if self.autocast_dtype is None:
            return contextlib.nullcontext()
        if self.device.type != "cpu":
            raise ValueError(f"autocast_dtype={self.autocast_dtype!r} is for CPU training, the networks are on {self.device}")
        return th.autocast("cpu", dtype=getattr(th, self.autocast_dtype))

    def online_parameters(self) -> list[nn.Parameter]:
        return [*self.agent_net.parameters(), *self.mixer.parameters()]

    def update_target(self) -> None:
        """Hard update of the target networks."""
        self.agent_net_target.load_state_dict(self.agent_net.state_dict())
        self.mixer_target.load_state_dict(self.mixer.state_dict())

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            layout=self.layout.to_dict(),
            task_rep_dim=self.task_rep_dim,
            use_task_rep=self.use_task_rep,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            autocast_dtype=self.autocast_dtype,
            **self.net_kwargs,
        )
        return data

    def obs_to_tensors(self, obs: dict[str, np.ndarray], device: th.device | str) -> tuple[th.Tensor, th.Tensor]:
        """A TeamEnv observation's ``obs`` (float32) and ``action_mask`` (bool) as tensors: :meth:`act`'s inputs."""
        return th.as_tensor(obs["obs"], dtype=th.float32, device=device), th.as_tensor(
            obs["action_mask"], device=device
        ).bool()

    @th.no_grad()
    def act(
        self,
        obs: th.Tensor,
        avail: th.Tensor,
        layout: EntityLayout,
        z: th.Tensor | None,
        hidden: th.Tensor,
        epsilon: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> tuple[np.ndarray, th.Tensor]:
        """One step of ``n_envs`` teams: masked greedy actions, epsilon-greedy over available actions.

        :param obs: ``[n_envs, n_agents, obs_dim]``.
        :param avail: ``[n_envs, n_agents, n_actions]`` bool.
        :param layout: the task's layout.
        :param z: ``[n_envs, z_dim]`` or None.
        :param hidden: recurrent state ``[1, n_envs * n_agents, state_dim]`` (zeros at an episode's start;
            :meth:`AgentNetwork.initial_state`).
        :param epsilon: probability of a uniformly random available action per agent.
        :param rng: random generator for exploration (needed when ``epsilon > 0``).
        :return: ``(actions [n_envs, n_agents] int64, next recurrent state)``
        """
        gru_state, prev = self.agent_net.split_state(hidden)
        prev = prev.view(obs.shape[0], 1, -1) if prev is not None else None
        q, gru_state = self.agent_net(obs.unsqueeze(1), layout, z, gru_state, prev_actions=prev)
        q = q.squeeze(1).masked_fill(~avail, MASKED_LOGIT)
        actions = q.argmax(dim=-1).cpu().numpy()
        if epsilon > 0.0:
            assert rng is not None, "epsilon-greedy needs a random generator"
            random_actions = sample_masked_actions(avail.cpu().numpy(), rng)
            explore = rng.random(actions.shape) < epsilon
            actions = np.where(explore, random_actions, actions)
        if self.agent_net.last_action:
            gru_state = self.agent_net.join_state(gru_state, th.as_tensor(actions.reshape(-1), device=gru_state.device))
        return actions, gru_state

    def forward(self, *args, **kwargs):  # pragma: no cover - acting goes through act() / MATTAR.predict
        raise NotImplementedError("use PINPolicy.act() or MATTAR.predict()")

    def _predict(self, observation: Any, deterministic: bool = False) -> th.Tensor:  # pragma: no cover
        raise NotImplementedError("use MATTAR.predict(): it knows the task layout and z")
