"""What makes the multi-task learner resumable, as public API: its buffers and full checkpoints.

A mixin of :class:`~sb3_mattar.mattar.multitask.MultiTaskValueDecomposition`: what the run state holds and how
it goes back into the learner are here; the file formats and their checks are in :mod:`~sb3_mattar.mattar.checkpoint`.
"""

from __future__ import annotations

import io
import pathlib
import warnings
from collections import deque
from typing import Any, TypeVar

import numpy as np
import torch as th

from sb3_mattar.common.serialization import (
    generator_from_state,
    generator_state,
    global_rng_states,
    set_global_rng_states,
    with_suffix,
)
from sb3_mattar.mattar.buffers import EpisodeBuffer
from sb3_mattar.mattar.checkpoint import (
    CheckpointError,
    episode_infos,
    read_buffer_file,
    read_checkpoint,
    read_checkpoint_extra,
    rebuild_tasks,
    restore_buffer,
    restore_runner,
    runner_state,
    write_buffer_file,
    write_checkpoint_file,
)

SelfResumable = TypeVar("SelfResumable", bound="Resumable")


class Resumable:
    """Buffers (SB3's ``replay_buffer`` / ``save_replay_buffer`` / ``load_replay_buffer``) and checkpoints.

    Needs the host's ``_runners`` (task id -> :class:`~sb3_mattar.mattar.rollout.TaskRunner`).
    """

    _runners: dict[str, Any]

    @property
    def replay_buffer(self) -> dict[str, EpisodeBuffer] | None:
        """Training task id -> its episode buffer (None without training tasks); SB3's
        ``CheckpointCallback(save_replay_buffer=True)`` finds it and calls :meth:`save_replay_buffer`."""
        return {task_id: runner.buffer for task_id, runner in self._runners.items()} or None

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """Save every training task's finished episodes: one zip of JSON metadata and ``.npy`` arrays (no
        pickle), written atomically to a path (a temporary file in the same folder, then ``os.replace``)."""
        write_buffer_file(path, self._runners)

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """Load buffers saved by :meth:`save_replay_buffer` into the training tasks with the same ids.

        Nothing is unpickled and the metadata is checked first (layout, episode limit, shapes, dtypes,
        actions in range, finite values); a task id the model does not train on is skipped with a
        warning. With a different ``buffer_size`` the most recent episodes that fit are kept.

        :raise CheckpointError: (a ValueError) naming the task and field that does not fit.
        """
        for entry in read_buffer_file(path):
            task_id = entry["task_id"]
            if task_id not in self._runners:
                warnings.warn(f"replay buffer of task {task_id!r} skipped: it is not a training task here", stacklevel=2)
                continue
            restore_buffer(self._runners[task_id].buffer, entry["buffer"], task_id)

    def save_checkpoint(
        self, path: str | pathlib.Path, extra: dict[str, Any] | None = None, buffers: bool = True
    ) -> pathlib.Path:
        """Save a checkpoint that :meth:`load_checkpoint` resumes exactly: the model (as :meth:`save`), every
        training task's buffer and running episodes, the counters, episode statistics and random states.

        Written to a temporary name and moved into place atomically. Saved between rollouts (as
        :class:`~sb3_mattar.mattar.checkpoint.MATTARCheckpointCallback` does), resuming repeats the
        uninterrupted run step for step on our batched task families; envs that cannot save their
        state (DummyVecEnv of PettingZoo envs, SMAX) start new episodes.

        ``buffers=False`` writes a warm-start checkpoint: everything but the episode buffers and the running
        episodes (a few MB where the buffers take GBs, small enough to keep beside the results). Resuming from
        it starts new episodes and waits for each buffer to hold a batch again before updating it; the loaded
        model says so in :attr:`resumed_without_buffers`.

        :param path: the file (``.zip`` added when it has no suffix).
        :param extra: JSON-able data of the caller's, given back as ``model.checkpoint_extra`` on loading.
        :param buffers: also save the episode buffers and running episodes (an exact resume).
        :return: the path written.
        """
        return write_checkpoint_file(path, self.save, self._run_state(extra, buffers))

    def _run_state(self, extra: dict[str, Any] | None, buffers: bool = True) -> dict[str, Any]:
        """What a checkpoint holds besides the model: every task's runner, the episode statistics, the random states."""
        return {
            "buffers": buffers,
            "tasks": [runner_state(runner, with_buffer=buffers) for runner in self._runners.values()],
            "ep_info_buffer": episode_infos(self.ep_info_buffer),
            "ep_success_buffer": episode_infos(self.ep_success_buffer),
            "rng": {"model": generator_state(self._rng), **global_rng_states()},
            "extra": extra,
        }

    def _restore_run_state(self, tree: dict[str, Any], path: pathlib.Path) -> None:
        """Put :meth:`_run_state`'s ``tree`` back, task by task in the checkpoint's round-robin order."""
        task_ids = [entry["task_id"] for entry in tree["tasks"]]
        if sorted(self._runners) != sorted(task_ids):
            raise CheckpointError(
                f"checkpoint {path} trains on tasks {task_ids}, but env= gives {list(self._runners)}: pass the same tasks"
            )
        self._runners = {task_id: self._runners[task_id] for task_id in task_ids}
        for k, entry in enumerate(tree["tasks"]):
            # new episodes (if the envs cannot restore theirs) from a seed of their own: a resume replays no episode
            seed = int(np.random.SeedSequence([self.seed or 0, self.num_timesteps, k]).generate_state(1)[0])
            restore_runner(self._runners[entry["task_id"]], entry, self.policy.agent_net, self.device, seed)
        first = next(iter(self._runners.values()))
        self.env, self._last_obs = first.vec_env, first.last_obs
        self.ep_info_buffer = deque(tree["ep_info_buffer"], maxlen=self._stats_window_size)
        self.ep_success_buffer = deque(tree["ep_success_buffer"], maxlen=self._stats_window_size)
        self._rng = generator_from_state(tree["rng"]["model"])
        set_global_rng_states(tree["rng"])
        self.checkpoint_extra = tree.get("extra")
        self.resumed_without_buffers = not tree["buffers"]
        if self.resumed_without_buffers:
            warnings.warn(
                f"checkpoint {path} holds no episode buffers (a warm start): new episodes refill them, and each task's "
                "updates wait until its buffer holds a batch",
                stacklevel=3,
            )

    @staticmethod
    def read_checkpoint_extra(path: str | pathlib.Path) -> dict[str, Any] | None:
        """The ``extra`` that :meth:`save_checkpoint` stored in ``path``, without loading the model or buffers.

        Cheap on a checkpoint of GBs: e.g. to check which run a checkpoint belongs to before resuming it.

        :raise CheckpointError: (a ValueError) if ``path`` is not a checkpoint.
        """
        return read_checkpoint_extra(path)

    @classmethod
    def load_checkpoint(
        cls: type[SelfResumable], path: str | pathlib.Path, env: Any = None, device: th.device | str = "auto", **kwargs: Any
    ) -> SelfResumable:
        """Load a :meth:`save_checkpoint` file ready to go on training: continue a run of ``total`` steps
        with ``model.learn(total - model.num_timesteps, reset_num_timesteps=False)``.

        :param path: the checkpoint file (with buffers, or a warm start without them: ``save_checkpoint(buffers=False)``).
        :param env: the training tasks, in the checkpoint's order or any order (default: rebuilt from
            their ids, which works for ``mattar/`` and other registered gymnasium ids).
        :param device: torch device.
        :param kwargs: passed on to :meth:`load`.
        """
        path = with_suffix(path)
        tree = read_checkpoint(path)
        if env is None:
            env = rebuild_tasks([entry["task_id"] for entry in tree["tasks"]], path)
        model = cls.load(path, env=env, device=device, **kwargs)
        model._restore_run_state(tree, path)
        return model
