"""What makes the multi-task learner resumable, as public API: its buffers and full checkpoints.

A mixin of :class:`~sb3_mattar.mattar.multitask.MultiTaskValueDecomposition`; the file formats and
their checks are in :mod:`~sb3_mattar.mattar.checkpoint`.
"""

from __future__ import annotations

import io
import pathlib
from typing import Any, TypeVar

import torch as th

from sb3_mattar.mattar.buffers import EpisodeBuffer
from sb3_mattar.mattar.checkpoint import load_buffers, load_checkpoint, read_checkpoint_extra, save_buffers, save_checkpoint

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
        save_buffers(self, path)

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """Load buffers saved by :meth:`save_replay_buffer` into the training tasks with the same ids.

        Nothing is unpickled and the metadata is checked first (layout, episode limit, shapes, dtypes,
        actions in range, finite values); a task id the model does not train on is skipped with a
        warning. With a different ``buffer_size`` the most recent episodes that fit are kept.

        :raise CheckpointError: (a ValueError) naming the task and field that does not fit.
        """
        load_buffers(self, path)

    def save_checkpoint(self, path: str | pathlib.Path, extra: dict[str, Any] | None = None) -> pathlib.Path:
        """Save a checkpoint that :meth:`load_checkpoint` resumes exactly: the model (as :meth:`save`), every
        training task's buffer and running episodes, the counters, episode statistics and random states.

        Written to a temporary name and moved into place atomically. Saved between rollouts (as
        :class:`~sb3_mattar.mattar.checkpoint.MATTARCheckpointCallback` does), resuming repeats the
        uninterrupted run step for step on our batched task families; envs that cannot save their
        state (DummyVecEnv of PettingZoo envs, SMAX) start new episodes.

        :param path: the file (``.zip`` added when it has no suffix).
        :param extra: JSON-able data of the caller's, given back as ``model.checkpoint_extra`` on loading.
        :return: the path written.
        """
        return save_checkpoint(self, path, extra)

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

        :param path: the checkpoint file.
        :param env: the training tasks, in the checkpoint's order or any order (default: rebuilt from
            their ids, which works for ``mattar/`` and other registered gymnasium ids).
        :param device: torch device.
        :param kwargs: passed on to :meth:`load`.
        """
        return load_checkpoint(cls, path, env=env, device=device, **kwargs)
