"""EpisodeBuffer: preallocated episode storage, terminal observations, sampling, memory figures."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import MockTeamEnv

from sb3_mattar.common.vec_env import get_layout, make_team_vec_env
from sb3_mattar.mattar.buffers import EpisodeBuffer

GIB = 2**30


def fill(buffer: EpisodeBuffer, env: MockTeamEnv, lengths: list[int], rng: np.random.Generator) -> list[dict]:
    """Write one episode per length through the staging API (one env); return what was written."""
    written = []
    for length in lengths:
        o, _ = env.reset(seed=int(rng.integers(1 << 30)))
        buffer.start(o["obs"][None], o["state"][None], o["action_mask"][None])
        episode = {"obs": [o["obs"]], "actions": [], "reward": []}
        for t in range(length):
            actions = np.zeros(env.n_agents, dtype=np.int64)
            o, *_ = env.step(actions)
            reward = float(t)
            buffer.add_step(actions[None], np.array([reward]), np.array([t == length - 1]), o["obs"][None], o["state"][None],
                            o["action_mask"][None])  # fmt: skip
            episode["obs"].append(o["obs"])
            episode["reward"].append(reward)
        buffer.finish(np.array([0]))
        written.append(episode)
    return written


def test_storage_dtypes_and_no_growth():
    env = MockTeamEnv(n_agents=3, n_enemies=2, episode_limit=8)
    buffer = EpisodeBuffer(env.layout, episode_limit=8, buffer_size=5, n_envs=1)
    arrays = {k: v.__array_interface__["data"][0] for k, v in buffer.data.items()}
    assert buffer.data["obs"].dtype == np.float32 and buffer.data["avail"].dtype == bool
    assert buffer.data["actions"].dtype == np.uint8 and buffer.data["terminated"].dtype == bool
    assert buffer.nbytes == 5 * buffer.bytes_per_episode
    fill(buffer, env, [3, 8, 5, 2, 7, 4, 6], np.random.default_rng(0))
    # same memory after writing more episodes than fit: a ring, never re-allocated
    assert {k: v.__array_interface__["data"][0] for k, v in buffer.data.items()} == arrays
    assert len(buffer) == 5 and buffer.full


def test_episodes_round_trip_and_batches_are_cut():
    env = MockTeamEnv(n_agents=2, episode_limit=10)
    buffer = EpisodeBuffer(env.layout, episode_limit=10, buffer_size=4, n_envs=1)
    written = fill(buffer, env, [3, 6, 2], np.random.default_rng(1))
    batch = buffer.get(np.array([0, 2]))
    assert batch.obs.shape == (2, 4, 2, env.layout.obs_dim)  # cut to the longest (3) + the last observation
    assert batch.filled.sum(1).tolist() == [3.0, 2.0]
    np.testing.assert_allclose(batch.obs[0].numpy(), np.array(written[0]["obs"]))
    assert batch.reward[0].tolist() == written[0]["reward"]
    assert batch.terminated[0].tolist() == [0.0, 0.0, 1.0]
    full = buffer.sample(3, np.random.default_rng(0))
    assert full.actions.shape[1] == 6
    with pytest.raises(ValueError, match="cannot sample 4 episodes"):
        buffer.sample(4, np.random.default_rng(0))


def test_parallel_envs_finish_at_different_times():
    env = MockTeamEnv(n_agents=2, episode_limit=10)
    buffer = EpisodeBuffer(env.layout, episode_limit=10, buffer_size=8, n_envs=2)
    o, _ = env.reset(seed=0)
    stack = {k: np.stack([v, v]) for k, v in o.items()}
    buffer.start(stack["obs"], stack["state"], stack["action_mask"])
    for t in range(4):
        done = np.array([t == 1, t == 3])
        buffer.add_step(np.zeros((2, 2)), np.array([1.0, 2.0]), done, stack["obs"], stack["state"], stack["action_mask"])
        finished = np.flatnonzero(done)
        if finished.size:
            buffer.finish(finished)
            buffer.start(stack["obs"], stack["state"], stack["action_mask"], finished)
    assert len(buffer) == 2
    batch = buffer.get(np.array([0, 1]))
    assert batch.filled.sum(1).tolist() == [2.0, 4.0]
    assert batch.reward.sum(1).tolist() == [2.0, 8.0]


def test_episode_longer_than_limit_is_an_error():
    env = MockTeamEnv(n_agents=2)
    buffer = EpisodeBuffer(env.layout, episode_limit=2, buffer_size=2)
    o, _ = env.reset(seed=0)
    buffer.start(o["obs"][None], o["state"][None], o["action_mask"][None])
    args = (np.zeros((1, 2)), np.zeros(1), np.zeros(1, bool), o["obs"][None], o["state"][None], o["action_mask"][None])
    buffer.add_step(*args)
    buffer.add_step(*args)
    with pytest.raises(RuntimeError, match="episode_limit=2"):
        buffer.add_step(*args)


def test_paper_spread_sources_fit_in_2_gib():
    """The four Spread sources of the paper (2, 4, 7, 9 agents) at 5000 episodes each."""
    total = 0
    for n in (2, 4, 7, 9):
        vec_env = make_team_vec_env(f"mattar/Spread-{n}-v0", n_envs=1)
        layout, limit = get_layout(vec_env), vec_env.get_attr("episode_limit")[0]
        per_episode = EpisodeBuffer.episode_bytes(layout, limit)
        small = EpisodeBuffer(layout, limit, buffer_size=3)
        assert small.nbytes == 3 * per_episode  # the formula is what gets allocated
        total += 5000 * per_episode
        print(f"Spread-{n}: {per_episode / 1024:.1f} KiB per episode, {5000 * per_episode / 2**20:.0f} MiB for 5000")
    print(f"four Spread sources: {total / GIB:.2f} GiB (float32)")
    assert total < 2 * GIB
    half = sum(
        5000 * EpisodeBuffer.episode_bytes(get_layout(make_team_vec_env(f"mattar/Spread-{n}-v0")), lim, np.float16)
        for n, lim in ((2, 50), (4, 50), (7, 70), (9, 70))
    )
    assert half < 0.55 * total


def test_buffers_larger_than_memory_warn_at_the_start(monkeypatch):
    """Rings are touched only as episodes arrive: a too large buffer_size must be said before the run, not
    found by the OOM killer hours later."""
    import warnings

    from sb3_mattar.mattar import buffers as buffers_module
    from sb3_mattar.mattar.multitask import MultiTaskValueDecomposition

    per_episode = EpisodeBuffer.episode_bytes(get_layout(make_team_vec_env("mattar/Spread-2-v0")), 50)
    ring = 100 * per_episode  # buffer_size=100 below
    monkeypatch.setattr(buffers_module, "physical_memory_bytes", lambda: 3 * ring)  # two rings > half of RAM
    with pytest.warns(UserWarning, match=r"episode buffers of 2 task\(s\) take .*buffer_size=100 .*obs_dtype='float16'"):
        MultiTaskValueDecomposition(
            "PINPolicy", ["mattar/Spread-2-v0"] * 1 + ["mattar/Spread-3-v0"], buffer_size=100, n_envs=1
        )
    monkeypatch.setattr(buffers_module, "physical_memory_bytes", lambda: 100 * ring)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        MultiTaskValueDecomposition("PINPolicy", ["mattar/Spread-2-v0"], buffer_size=100, n_envs=1)
