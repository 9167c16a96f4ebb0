"""The numpy simple_spread core (MPESpread) against mpe2 itself (MPE2Spread), and its batching."""

from __future__ import annotations

import sys

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_mattar  # noqa: F401  (registers the ids)
from sb3_mattar.common.vec_env import TeamVecEnv, make_team_vec_env
from sb3_mattar.envs import make_batched_core, make_parallel_env
from sb3_mattar.envs.mpe_core import BatchedMPESpreadEnv, MPESpreadCore

ATOL = 1e-5


def _mpe2_envs(n: int, count: int) -> list:
    pytest.importorskip("mpe2")
    from sb3_mattar.envs.mpe import MPESpreadEnv

    return [MPESpreadEnv(n) for _ in range(count)]


def _close(actual, expected) -> None:
    np.testing.assert_allclose(actual, expected, rtol=0, atol=ATOL)


def _step_both(core: MPESpreadCore, envs: list, actions: np.ndarray) -> None:
    """Step the core and every mpe2 env (copy b of the core = envs[b]) once; compare everything."""
    reward, terminated, truncated, success = core.step(actions)
    obs, state = core.obs(), core.state()
    for b, env in enumerate(envs):
        ref_obs, ref_rew, ref_term, ref_trunc, ref_infos = env.step(
            {agent: int(actions[b, i]) for i, agent in enumerate(env.possible_agents)}
        )
        _close(obs[b], np.stack([ref_obs[a] for a in env.possible_agents]))
        _close(state[b], env.state())
        for agent in env.possible_agents:
            assert reward[b] == pytest.approx(ref_rew[agent], abs=ATOL)
            assert (bool(terminated[b]), bool(truncated[b])) == (ref_term[agent], ref_trunc[agent])
        assert bool(truncated[b]) == (not env.agents)
        if not env.agents:
            assert bool(success[b]) == ref_infos[env.possible_agents[0]]["is_success"]


# -- equivalence with mpe2 ----------------------------------------------------------------------
@pytest.mark.parametrize("n", [3, 5])
def test_matches_mpe2_step_for_step(n):
    """Three seeded copies over three full episodes (the later resets continue each copy's generator)."""
    seeds = [0, 7, 123]
    envs = _mpe2_envs(n, len(seeds))
    core = MPESpreadCore(n_agents=n, n_envs=len(seeds))
    rng = np.random.default_rng(n)
    for episode in range(3):
        core.reset(seeds=seeds if episode == 0 else None)
        first = [env.reset(seed=s if episode == 0 else None)[0] for env, s in zip(envs, seeds, strict=True)]
        obs = core.obs()
        for b, env in enumerate(envs):
            _close(obs[b], np.stack([first[b][a] for a in env.possible_agents]))
            _close(core.state()[b], env.state())
        for t in range(core.episode_limit):
            assert all(env.agents for env in envs), t
            _step_both(core, envs, rng.integers(0, 5, (len(seeds), n)))
        assert not any(env.agents for env in envs)  # mpe2 truncated at max_cycles too


def test_reset_draws_mpe2_start_positions():
    pytest.importorskip("mpe2")
    from sb3_mattar.envs.mpe import _import_simple_spread

    raw = _import_simple_spread().parallel_env(N=4, continuous_actions=False, local_ratio=0.0, max_cycles=25)
    core = MPESpreadCore(n_agents=4, n_envs=2)
    core.reset(seeds=[3, 42])
    for b, seed in enumerate((3, 42)):
        raw.reset(seed=seed)
        world = raw.unwrapped.world
        np.testing.assert_array_equal(core.pos[b], [a.state.p_pos for a in world.agents])
        np.testing.assert_array_equal(core.landmarks[b], [lm.state.p_pos for lm in world.landmarks])
        np.testing.assert_array_equal(core.vel[b], 0.0)


def test_contacts_and_success_match_mpe2():
    """Hand-placed starts: overlapping agents (strong contact forces) and agents parked on landmarks."""
    n = 3
    landmarks = [[-0.6, -0.6], [0.0, 0.5], [0.7, -0.2]]
    starts = [
        [[0.0, 0.0], [0.1, 0.05], [-0.05, 0.1]],  # all three overlapping
        [[-0.58, -0.61], [0.02, 0.49], [0.69, -0.17]],  # each within 0.1 of a landmark
    ]
    envs = _mpe2_envs(n, len(starts))
    core = MPESpreadCore(n_agents=n, n_envs=len(starts))
    core.reset(seeds=[0, 1], options=[{"agents": s, "landmarks": landmarks} for s in starts])
    for env, agents in zip(envs, starts, strict=True):
        env.reset(seed=0)
        world = env._world
        for entity, p in zip(world.agents + world.landmarks, agents + landmarks, strict=True):
            entity.state.p_pos = np.array(p, dtype=np.float64)
            entity.state.p_vel = np.zeros(2)
    rng = np.random.default_rng(0)
    successes = []
    for _ in range(core.episode_limit):
        # copy 0 pushes around, copy 1 stays parked
        actions = np.stack([rng.integers(0, 5, n), np.zeros(n, dtype=np.int64)])
        _step_both(core, envs, actions)
        successes.append(core.success().copy())
    successes = np.array(successes)
    assert successes[:, 1].all() and not successes[0, 0]
    assert env.is_success()  # the parked copy succeeds in mpe2 too


# -- hand-computed physics (no mpe2 needed) -----------------------------------------------------
def test_action_force_damping_and_reward_by_hand():
    core = MPESpreadCore(n_agents=2, n_envs=1)
    core.reset(options=[{"agents": [[0.0, 0.0], [1.0, 1.0]], "landmarks": [[0.3, 0.4], [1.0, 1.0]]}])
    east, north = 2, 4
    core.step(np.array([[east, 0]]))
    np.testing.assert_allclose(core.pos[0, 0], [0.0, 0.0])  # position moves with the old velocity
    np.testing.assert_allclose(core.vel[0, 0], [0.5, 0.0])  # force 5 * dt 0.1
    reward, _, truncated, success = core.step(np.array([[north, 0]]))
    np.testing.assert_allclose(core.pos[0, 0], [0.05, 0.0])
    np.testing.assert_allclose(core.vel[0, 0], [0.5 * 0.75, 0.5])  # damped, then pushed north
    np.testing.assert_allclose(core.pos[0, 1], [1.0, 1.0])  # far apart: no contact force
    assert reward[0] == pytest.approx(-np.hypot(0.25, 0.4))  # landmark 1 is covered: distance 0
    assert not truncated[0] and not success[0]


def test_contact_pushes_overlapping_agents_apart():
    core = MPESpreadCore(n_agents=2, n_envs=1)
    core.reset(options=[{"agents": [[0.0, 0.0], [0.2, 0.0]], "landmarks": [[1.0, 1.0], [-1.0, -1.0]]}])
    core.step(np.zeros((1, 2), dtype=np.int64))
    # penetration 0.1 (sizes 0.15 + 0.15): force about 100 * 0.1 = 10 along x, so dv = 1
    np.testing.assert_allclose(core.vel[0], [[-1.0, 0.0], [1.0, 0.0]], atol=1e-3)


def test_truncates_at_max_cycles_and_obs_layout():
    core = MPESpreadCore(n_agents=3, max_cycles=4, n_envs=2)
    core.reset(seeds=[0, 1])
    ends = [bool(core.step(np.zeros((2, 3), dtype=np.int64))[2].all()) for _ in range(4)]
    assert ends == [False, False, False, True]
    obs, state = core.obs(), core.state()
    layout = core.layout
    assert obs.shape == (2, 3, layout.obs_dim) and state.shape == (2, layout.state_dim)
    own, groups, _ = layout.split_obs(obs[1, 2])
    np.testing.assert_allclose(own, np.r_[core.vel[1, 2], core.pos[1, 2]], atol=1e-6)
    np.testing.assert_allclose(groups["landmark"], core.landmarks[1] - core.pos[1, 2], atol=1e-6)
    np.testing.assert_allclose(groups["ally"], core.pos[1, :2] - core.pos[1, 2], atol=1e-6)
    state_groups, _ = layout.split_state(state[1])
    np.testing.assert_allclose(state_groups["agent"][:, :2], core.pos[1], atol=1e-6)
    np.testing.assert_allclose(state_groups["landmark"], core.landmarks[1], atol=1e-6)
    assert core.action_mask().all()


def test_set_positions_checks_shapes():
    core = MPESpreadCore(n_agents=3)
    with pytest.raises(ValueError, match=r"agents must have shape \(3, 2\)"):
        core.set_positions(agents=[[0.0, 0.0]])


# -- batching and dispatch ----------------------------------------------------------------------
def test_batched_copies_follow_single_envs_across_auto_resets():
    task, n_envs, seed = "mattar/MPESpread-3-v0", 3, 11
    vec = make_team_vec_env(task, n_envs=n_envs, seed=seed)
    assert isinstance(vec, TeamVecEnv)
    singles = [gym.make(task) for _ in range(n_envs)]
    single_obs = [env.reset(seed=seed + i)[0] for i, env in enumerate(singles)]
    obs, rng, n_done = vec.reset(), np.random.default_rng(0), 0
    for _ in range(60):
        for i in range(n_envs):
            for key in obs:
                np.testing.assert_array_equal(obs[key][i], single_obs[i][key])
        actions = rng.integers(0, 5, (n_envs, 3))
        obs, rewards, dones, infos = vec.step(actions)
        for i, env in enumerate(singles):
            o, r, terminated, truncated, info = env.step(actions[i])
            assert rewards[i] == pytest.approx(r) and dones[i] == (terminated or truncated)
            if dones[i]:
                n_done += 1
                assert infos[i]["TimeLimit.truncated"] and infos[i]["is_success"] == info["is_success"]
                for key in o:
                    np.testing.assert_array_equal(infos[i]["terminal_observation"][key], o[key])
                o, _ = env.reset()
            single_obs[i] = o
    assert n_done == 2 * n_envs  # episodes of 25 steps


def test_dispatch_and_shared_layout():
    core = make_batched_core("mattar/MPESpread-3-v0", 4)
    assert isinstance(core, MPESpreadCore) and core.n_envs == 4 and core.task_id == "mattar/MPESpread-3-v0"
    assert isinstance(make_parallel_env("mattar/MPESpread-5-v0"), BatchedMPESpreadEnv)
    pytest.importorskip("mpe2")
    assert make_batched_core("mattar/MPE2Spread-3-v0", 2) is None
    vec = make_team_vec_env("mattar/MPE2Spread-3-v0", n_envs=2, seed=0)
    assert isinstance(vec, DummyVecEnv) and vec.reset()["obs"].shape == (2, 3, 14)
    fast, slow = gym.make("mattar/MPESpread-3-v0"), gym.make("mattar/MPE2Spread-3-v0")
    assert fast.layout == slow.layout and fast.observation_space == slow.observation_space
    assert fast.task_id == "mattar/MPESpread-3-v0" and slow.task_id == "mattar/MPE2Spread-3-v0"


def test_runs_without_mpe2(monkeypatch):
    monkeypatch.setitem(sys.modules, "mpe2", None)  # makes `import mpe2` raise ImportError
    env = make_parallel_env("mattar/MPESpread-3-v0")
    obs, _ = env.reset(seed=0)
    assert obs["agent_0"] in env.observation_space("agent_0")
    vec = make_team_vec_env("mattar/MPESpread-3-v0", n_envs=2, seed=0)
    vec.reset()
    assert vec.step(np.zeros((2, 3), dtype=np.int64))[0]["obs"].shape == (2, 3, 14)
