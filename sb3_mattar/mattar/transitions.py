"""Random-policy transitions of a task: the data of phase 1 and of transfer (paper Section 2.1).

:func:`collect_random_transitions` steps a task's VecEnv with uniformly random available actions and
keeps ``(s, o, a, r, s', o')`` of every live step in a :class:`TransitionData`.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from sb3_mattar.common.layout import EntityLayout
from sb3_mattar.common.progress import progress
from sb3_mattar.common.tasks import get_layout, task_id_of
from sb3_mattar.common.team_env import TaskContractError
from sb3_mattar.common.validation import (
    NonFiniteError,
    all_finite,
    check_finite_array,
    check_mask,
    first_bad,
    mask_values_ok,
)

TensorDict = dict[str, th.Tensor]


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

    def subset(self, n: int, seed: int | None) -> TransitionData:
        """A random subset of ``n`` transitions in their original order (all of them if there are fewer)."""
        if len(self) <= n:
            return self
        idx = np.sort(np.random.default_rng(seed).choice(len(self), size=n, replace=False))
        fields = {}
        for name, value in vars(self).items():
            is_rows = isinstance(value, np.ndarray) and value.shape[:1] == (len(self),)
            fields[name] = value[idx] if is_rows else value
        return type(self)(**fields)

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
    layout = get_layout(vec_env)
    task_id = task_id or task_id_of(vec_env, vec_env, default="task")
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
    bar = progress(n_iters * n_envs, progress_bar, f"random-policy steps on {task_id}")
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
