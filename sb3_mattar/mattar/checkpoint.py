"""Checkpoints of a MATTAR run: the model plus everything ``learn()`` needs to go on as if never stopped.

A checkpoint is one zip file: the model as :meth:`MATTAR.save` writes it (SB3's format, so
``MATTAR.load`` reads it as a model), plus, under ``mattar/``, the run's state as JSON and
``.npy`` arrays (nothing pickled):

- every training task's episode buffer (the ring and the running episodes' staging rows),
- the running episodes themselves: last observations, GRU states and, for our batched families
  (:class:`~sb3_mattar.common.vec_env.TeamVecEnv` over a core with ``state_arrays``), the
  envs' own state and random generators,
- per-task episode counts and statistics, SB3's ``ep_info_buffer`` / ``ep_success_buffer``,
- the random states: the model's numpy Generator (exploration, buffer sampling), torch's,
  numpy's global and Python's,
- the phase-1 source samples kept for the per-source errors of ``adapt``.

The counters (``num_timesteps``, ``_n_updates``, ``_episode_num``, ``_episodes_since_target_update``,
``_gradient_step_debt``, ``_rollout_index``, epsilon) are model attributes and travel in the model
part. Envs whose state cannot be saved (a DummyVecEnv of PettingZoo envs, SMAX) start new episodes
on resume, from a seed derived from the model's seed and step count: the run is then a valid
continuation but not the same steps as an uninterrupted run.

Files are written to a temporary name in the same folder and moved into place with
``os.replace``, so a process killed mid-write leaves the previous checkpoint intact.
"""

from __future__ import annotations

import json
import pathlib
import time
import warnings
import zipfile
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_mattar.common.layout import EntityLayout
from sb3_mattar.common.serialization import (
    atomic_path,
    is_zip,
    read_tree,
    remove_stale_temps,
    with_suffix,
    write_tree,
)
from sb3_mattar.common.validation import check_array, check_mask, check_recurrent_state
from sb3_mattar.mattar.buffers import EpisodeBuffer
from sb3_mattar.mattar.transitions import TransitionData

if TYPE_CHECKING:
    from sb3_mattar.mattar.rollout import TaskRunner

CHECKPOINT_FORMAT = "sb3_mattar-checkpoint"
BUFFERS_FORMAT = "sb3_mattar-episode-buffers"
FORMAT_VERSION = 1
_CHECKPOINT_PREFIX = "mattar/checkpoint"
_BUFFERS_PREFIX = "buffers"


class CheckpointError(ValueError):
    """A checkpoint or buffer file is malformed or does not fit the model."""


# -- episode buffers ------------------------------------------------------------------------------
def buffer_state(buffer: EpisodeBuffer, with_staging: bool) -> dict[str, Any]:
    """One buffer as plain data: its stored episodes (ring slots ``0 .. len-1``) and, optionally, the running ones."""
    n = len(buffer)
    state: dict[str, Any] = {
        "layout": buffer.layout.to_dict(),
        "episode_limit": buffer.episode_limit,
        "buffer_size": buffer.buffer_size,
        "n_envs": buffer.n_envs,
        "pos": buffer.pos,
        "full": buffer.full,
        "data": {key: arr[:n] for key, arr in buffer.data.items()},
    }
    if with_staging:
        state["staging"] = dict(buffer.staging)
        state["step_in_episode"] = buffer.step_in_episode
    return state


def restore_buffer(buffer: EpisodeBuffer, state: dict[str, Any], task_id: str, exact: bool = False) -> None:
    """Load ``state`` (from :func:`buffer_state`) into ``buffer`` after checking its metadata and arrays.

    With the same ``buffer_size`` the ring is restored slot for slot (the same future samples);
    otherwise the most recent episodes that fit are kept, oldest first. ``exact`` (checkpoints)
    also restores the running episodes and requires the same ``buffer_size`` and ``n_envs``.

    :raise CheckpointError: on anything that does not fit, naming the task and the field.
    """
    where = f"episode buffer of task {task_id!r}"
    layout = EntityLayout.from_dict(state["layout"])
    if layout.n_agents != buffer.layout.n_agents or layout.obs_dim != buffer.layout.obs_dim:
        raise CheckpointError(
            f"{where}: saved for {layout.n_agents} agents x obs width {layout.obs_dim}, "
            f"this model's task has {buffer.layout.n_agents} x {buffer.layout.obs_dim}"
        )
    saved_size, pos, full = state["buffer_size"], state["pos"], state["full"]
    if not isinstance(full, bool) or not isinstance(saved_size, int) or saved_size < 1:
        raise CheckpointError(f"{where}: 'full' must be a bool and 'buffer_size' an int >= 1, got {full!r}, {saved_size!r}")
    if not isinstance(pos, int) or not 0 <= pos < saved_size:
        raise CheckpointError(f"{where}: position {pos!r} is outside [0, {saved_size}) (the saved buffer_size)")
    if state["episode_limit"] != buffer.episode_limit:
        raise CheckpointError(
            f"{where}: episodes of up to {state['episode_limit']} steps, this model's task has episode_limit "
            f"{buffer.episode_limit}"
        )
    n = saved_size if full else pos
    data = state["data"]
    _check_arrays(data, buffer.data, n, where)
    if exact and (saved_size != buffer.buffer_size or state["n_envs"] != buffer.n_envs):
        raise CheckpointError(
            f"{where}: saved with buffer_size={saved_size} and n_envs={state['n_envs']}, this model has "
            f"{buffer.buffer_size} and {buffer.n_envs}: resume a checkpoint with the settings it was made with"
        )
    if saved_size == buffer.buffer_size:
        for key, arr in buffer.data.items():
            arr[:n] = data[key]
        buffer.pos, buffer.full = pos, full
    else:
        # oldest first, then keep the most recent episodes that fit
        order = np.r_[pos:saved_size, 0:pos] if full else np.arange(pos)
        keep = order[-buffer.buffer_size :]
        for key, arr in buffer.data.items():
            arr[: len(keep)] = data[key][keep]
        buffer.pos, buffer.full = len(keep) % buffer.buffer_size, len(keep) == buffer.buffer_size
    if exact and "staging" in state:
        _check_arrays(state["staging"], buffer.staging, buffer.n_envs, f"{where} (running episodes)")
        for key, arr in buffer.staging.items():
            arr[...] = state["staging"][key]
        steps = np.asarray(state["step_in_episode"])
        if steps.shape != (buffer.n_envs,) or steps.min(initial=0) < 0 or steps.max(initial=0) > buffer.episode_limit:
            raise CheckpointError(f"{where}: running episode lengths {steps.tolist()} are outside [0, {buffer.episode_limit}]")
        buffer.step_in_episode[:] = steps


def _check_arrays(saved: dict[str, Any], target: dict[str, np.ndarray], n: int, where: str) -> None:
    if sorted(saved) != sorted(target):
        raise CheckpointError(f"{where}: saved arrays {sorted(saved)}, expected {sorted(target)}")
    for key, ref in target.items():
        arr = saved[key]
        if not isinstance(arr, np.ndarray):
            raise CheckpointError(f"{where}: {key} is not an array")
        if arr.shape != (n, *ref.shape[1:]):
            raise CheckpointError(f"{where}: {key} has shape {arr.shape}, expected {(n, *ref.shape[1:])}")
        if arr.dtype.kind != ref.dtype.kind:
            raise CheckpointError(f"{where}: {key} has dtype {arr.dtype}, expected {ref.dtype}")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise CheckpointError(f"{where}: {key} holds NaN or infinite values")
    actions, n_actions = saved["actions"], int(target["avail"].shape[-1])
    if actions.size and (actions.min() < 0 or actions.max() >= n_actions):
        raise CheckpointError(f"{where}: actions must lie in [0, {n_actions}), found [{actions.min()}, {actions.max()}]")


def write_buffers(archive: zipfile.ZipFile, prefix: str, runners: dict[str, TaskRunner], with_staging: bool) -> None:
    tree = {
        "format": BUFFERS_FORMAT,
        "version": FORMAT_VERSION,
        "tasks": [{"task_id": k, "buffer": buffer_state(r.buffer, with_staging)} for k, r in runners.items()],
    }
    write_tree(archive, prefix, tree)


def read_buffers(archive: zipfile.ZipFile, prefix: str, what: str) -> list[dict[str, Any]]:
    if f"{prefix}.json" not in archive.namelist():
        raise CheckpointError(f"{what} holds no episode buffers ({prefix}.json is missing)")
    tree = read_tree(archive, prefix)
    _check_format(tree, BUFFERS_FORMAT, what)
    return tree["tasks"]


def write_buffer_file(path: Any, runners: dict[str, TaskRunner]) -> None:
    """Every training task's episode buffer in one zip of JSON metadata and ``.npy`` arrays (atomically to a path)."""
    if isinstance(path, (str, pathlib.Path)):
        with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w") as archive:
            write_buffers(archive, _BUFFERS_PREFIX, runners, with_staging=False)
    else:
        with zipfile.ZipFile(path, "w") as archive:
            write_buffers(archive, _BUFFERS_PREFIX, runners, with_staging=False)


def read_buffer_file(path: Any) -> list[dict[str, Any]]:
    """The task entries of a :func:`write_buffer_file` archive (checked, never unpickled)."""
    what = f"replay buffer file {path}" if isinstance(path, (str, pathlib.Path)) else "replay buffer file"
    if isinstance(path, (str, pathlib.Path)):
        remove_stale_temps(path)
    if isinstance(path, (str, pathlib.Path)) and not is_zip(path):
        raise CheckpointError(
            f"{what} is not a MATTAR buffer archive (a zip of JSON and .npy arrays). Buffers written by earlier versions "
            "were pickles, which are not loaded because unpickling a file can run arbitrary code"
        )
    try:
        archive = zipfile.ZipFile(path)
    except zipfile.BadZipFile as e:
        raise CheckpointError(f"{what} is not a zip archive: {e}") from e
    with archive:
        return read_buffers(archive, _BUFFERS_PREFIX, what)


def _check_format(tree: Any, expected: str, what: str) -> None:
    if not isinstance(tree, dict) or tree.get("format") != expected:
        raise CheckpointError(f"{what} is not a {expected} file")
    if tree.get("version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{what} has format version {tree.get('version')!r}; this sb3_mattar reads version {FORMAT_VERSION}"
        )


# -- checkpoints ----------------------------------------------------------------------------------
def runner_state(runner: TaskRunner, with_buffer: bool = True) -> dict[str, Any]:
    """A task's counters and statistics, and (``with_buffer``) its buffer and running episodes."""
    running = None
    get_state = getattr(runner.vec_env, "get_state", None)
    # the running episodes live in the buffer's staging rows: without the buffer they cannot go on
    env_state = get_state() if with_buffer and runner.last_obs is not None and callable(get_state) else None
    if env_state is not None:
        running = {"last_obs": dict(runner.last_obs), "hidden": runner.hidden, "env": env_state}
    return {
        "task_id": runner.info.task_id,
        "n_envs": runner.vec_env.num_envs,
        # every number the runner counts (n_episodes, n_steps, ...): a new counter is saved without code here
        "counters": {k: v for k, v in vars(runner).items() if isinstance(v, (int, float)) and not isinstance(v, bool)},
        "ep_rewards": [float(x) for x in runner.ep_rewards],
        "ep_successes": [float(x) for x in runner.ep_successes],
        "buffer": buffer_state(runner.buffer, with_staging=running is not None) if with_buffer else None,
        "running": running,
    }


def episode_infos(buffer: deque | None) -> list[Any]:
    plain = []
    for item in buffer or ():
        if isinstance(item, dict):
            plain.append({k: v.item() if isinstance(v, np.generic) else v for k, v in item.items()})
        else:
            plain.append(item.item() if isinstance(item, np.generic) else item)
    return plain


def write_checkpoint_file(path: str | pathlib.Path, save_model: Callable[[Any], None], tree: dict[str, Any]) -> pathlib.Path:
    """Write a checkpoint atomically: the model as ``save_model(file)`` writes it, then the run state ``tree``.

    :param path: the file (``.zip`` added when it has no suffix).
    :param save_model: writes the model into an open binary file (the model's ``save``).
    :param tree: the run state (JSON and arrays), without ``format`` and ``version``.
    :return: the path written.
    """
    path = with_suffix(path)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as file:  # a file object: the model is written directly, not through a second temp file
            save_model(file)
        with zipfile.ZipFile(tmp, "a") as archive:
            write_tree(archive, _CHECKPOINT_PREFIX, {"format": CHECKPOINT_FORMAT, "version": FORMAT_VERSION, **tree})
    return path


def _open_checkpoint(path: pathlib.Path) -> zipfile.ZipFile:
    try:
        archive = zipfile.ZipFile(path)
    except zipfile.BadZipFile as e:
        raise CheckpointError(f"{path} is not a zip archive: {e}") from e
    if f"{_CHECKPOINT_PREFIX}.json" not in archive.namelist():
        archive.close()
        raise CheckpointError(
            f"{path} is a saved model without run state (saved with model.save, not model.save_checkpoint): "
            "load it with MATTAR.load"
        )
    return archive


def read_checkpoint(path: str | pathlib.Path) -> dict[str, Any]:
    """The run state of a checkpoint file (without the model); raises :class:`CheckpointError` if there is none."""
    path = with_suffix(path)
    with _open_checkpoint(path) as archive:
        tree = read_tree(archive, _CHECKPOINT_PREFIX)
    _check_format(tree, CHECKPOINT_FORMAT, str(path))
    return tree


def read_checkpoint_extra(path: str | pathlib.Path) -> dict[str, Any] | None:
    """The ``extra`` data of a checkpoint, read from its JSON member alone (no arrays, no model: cheap on a GB file).

    :raise CheckpointError: if ``path`` is not a checkpoint.
    """
    path = with_suffix(path)
    with _open_checkpoint(path) as archive:
        tree = json.loads(archive.read(f"{_CHECKPOINT_PREFIX}.json"))
    _check_format(tree, CHECKPOINT_FORMAT, str(path))
    return tree.get("extra")


def restore_runner(runner: TaskRunner, entry: dict[str, Any], agent_net: Any, device: th.device, seed: int) -> None:
    """Put a task's saved counters, statistics, buffer and running episodes back into ``runner``.

    :param runner: the task's runner, with its VecEnv and an empty buffer.
    :param entry: the task's entry of the checkpoint (:func:`runner_state`).
    :param agent_net: the policy's agent network (the GRU state's shape and value range).
    :param device: where the GRU state goes.
    :param seed: seeds new episodes when the envs cannot restore their running ones.
    """
    task_id = entry["task_id"]
    for name, value in entry["counters"].items():
        current = getattr(runner, name, None)
        if not isinstance(current, (int, float)) or isinstance(current, bool) or not isinstance(value, (int, float)):
            raise CheckpointError(f"task {task_id!r}: saved counter {name!r}={value!r} does not fit this version's runner")
        setattr(runner, name, type(current)(value))
    runner.ep_rewards.extend(entry["ep_rewards"])
    runner.ep_successes.extend(entry["ep_successes"])
    running = entry["running"]
    set_state = getattr(runner.vec_env, "set_state", None)
    can_continue = running is not None and callable(set_state) and entry["n_envs"] == runner.vec_env.num_envs
    if entry["buffer"] is not None:  # a checkpoint without buffers: they refill from new episodes
        restore_buffer(runner.buffer, entry["buffer"], task_id, exact=True)
    if can_continue:
        # every field is checked before the env or the runner changes
        last_obs = _checked_obs(running["last_obs"], runner, task_id)
        net, layout = agent_net, runner.info.layout
        expected = tuple(net.initial_state(runner.vec_env.num_envs * layout.n_agents).shape)
        hidden = check_recurrent_state(
            running["hidden"],
            f"task {task_id!r}: saved GRU state",
            expected,
            net.hidden_dim,
            layout.n_actions if net.last_action else None,
            CheckpointError,
        )
        try:
            set_state(running["env"])
        except ValueError as e:
            raise CheckpointError(f"task {task_id!r}: {e}") from e
        except (KeyError, TypeError) as e:
            raise CheckpointError(f"task {task_id!r}: the saved env state is malformed ({type(e).__name__}: {e})") from e
        runner.last_obs = last_obs
        runner.hidden = th.as_tensor(hidden, device=device)
        return
    if running is not None:
        warnings.warn(
            f"task {task_id!r}: its envs cannot restore their running episodes here "
            f"({type(runner.vec_env).__name__}); new episodes start",
            stacklevel=3,
        )
    runner.vec_env.seed(seed)
    runner.last_obs = None


def _checked_obs(obs: dict[str, Any], runner: TaskRunner, task_id: str) -> dict[str, np.ndarray]:
    space = runner.vec_env.observation_space
    out = {}
    for key, kinds in (("obs", "f"), ("state", "f"), ("action_mask", "biu")):
        expected = (runner.vec_env.num_envs, *space[key].shape)
        out[key] = check_array(obs.get(key), f"task {task_id!r}: saved observation {key!r}", expected, kinds, CheckpointError)
    check_mask(out["action_mask"], f"task {task_id!r}: saved observation 'action_mask'", exc=CheckpointError)
    return out


def transition_state(data: TransitionData) -> dict[str, Any]:
    fields = {name: getattr(data, name) for name in TransitionData._FIELDS}
    return {**fields, "action_mask": data.action_mask, "layout": data.layout.to_dict(), "task_id": data.task_id}


def transition_from_state(state: dict[str, Any]) -> TransitionData:
    fields = {name: state[name] for name in TransitionData._FIELDS}
    layout = EntityLayout.from_dict(state["layout"])
    return TransitionData(**fields, layout=layout, task_id=str(state["task_id"]), action_mask=state["action_mask"])


def rebuild_tasks(task_ids: list[str], path: pathlib.Path) -> list[str]:
    import gymnasium as gym

    unknown = [t for t in task_ids if t not in gym.registry]
    if unknown:
        raise CheckpointError(
            f"checkpoint {path} trains on {task_ids}; {unknown} are not registered env ids, so the tasks cannot be "
            "rebuilt from their ids: pass env= with these tasks (in this order)"
        )
    return list(task_ids)


# -- the callback ---------------------------------------------------------------------------------
class MATTARCheckpointCallback(BaseCallback):
    """Save a full checkpoint (:meth:`MATTAR.save_checkpoint`) every ``save_freq`` env steps and/or
    every ``save_interval_s`` seconds, and at the end of training.

    The file is replaced atomically each time, so a killed run leaves the last complete
    checkpoint. A save that falls due mid-rollout is made at the start of the next rollout,
    when the previous rollout's updates are done: resuming from it
    (``MATTAR.load_checkpoint(path)``, then ``learn(total - model.num_timesteps,
    reset_num_timesteps=False)``) repeats what the uninterrupted run does.

    :param path: the checkpoint file (``.zip`` added when it has no suffix).
    :param save_freq: env steps (over all tasks) between checkpoints; None: no step schedule.
    :param save_interval_s: wall-clock seconds between checkpoints; None: no time schedule.
    :param save_on_training_end: also save when ``learn`` returns (or is interrupted).
    :param extra: called at every save; its JSON-able result is stored with the checkpoint
        (``model.checkpoint_extra`` after loading), e.g. the state of a learning-curve callback.
    :param buffers: save the episode buffers too (False: a warm-start checkpoint, see ``save_checkpoint``).
    :param verbose: 1 prints a line per checkpoint.
    """

    def __init__(
        self,
        path: str | pathlib.Path,
        save_freq: int | None = None,
        save_interval_s: float | None = None,
        save_on_training_end: bool = True,
        extra: Callable[[], dict[str, Any]] | None = None,
        buffers: bool = True,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if save_freq is not None and (isinstance(save_freq, bool) or not isinstance(save_freq, int) or save_freq < 1):
            raise ValueError(f"save_freq must be an int >= 1 (env steps) or None, got {save_freq!r}")
        if save_interval_s is not None and not save_interval_s > 0:
            raise ValueError(f"save_interval_s must be > 0 (seconds) or None, got {save_interval_s!r}")
        self.path = with_suffix(path)
        self.save_freq, self.save_interval_s = save_freq, save_interval_s
        self.save_on_training_end = save_on_training_end
        self.extra = extra
        self.buffers = buffers
        self.n_saves = 0
        self.last_save_timesteps: int | None = None
        self._due = False
        self._last_step = 0
        self._last_time = 0.0

    def _on_training_start(self) -> None:
        self._last_step, self._last_time = self.model.num_timesteps, time.monotonic()

    def _on_step(self) -> bool:
        steps_due = self.save_freq is not None and self.model.num_timesteps - self._last_step >= self.save_freq
        time_due = self.save_interval_s is not None and time.monotonic() - self._last_time >= self.save_interval_s
        self._due = self._due or steps_due or time_due
        return True

    def _on_rollout_start(self) -> None:
        if self._due:
            self.save()

    def _on_training_end(self) -> None:
        if self.save_on_training_end:
            self.save()

    def save(self) -> pathlib.Path:
        """Write the checkpoint now."""
        extra = self.extra() if self.extra is not None else None
        path = self.model.save_checkpoint(self.path, extra=extra, buffers=self.buffers)
        self._due = False
        self._last_step, self._last_time = self.model.num_timesteps, time.monotonic()
        self.n_saves += 1
        self.last_save_timesteps = self.model.num_timesteps
        if self.verbose >= 1:
            print(f"Saved checkpoint at {self.model.num_timesteps} steps to {path}")
        return path
