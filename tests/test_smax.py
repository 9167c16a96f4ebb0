"""SMAX family (JaxMARL): layout, PettingZoo API, masks, win detection, batched VecEnv."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from sb3_mattar.common.team_env import TeamEnv
from sb3_mattar.common.vec_env import TeamVecEnv, make_team_vec_env
from sb3_mattar.envs.smax import (
    N_BASIC_ACTIONS,
    SMAX_MAPS,
    SMAX_MARINE_MAPS,
    SMAX_MARINE_SOURCES,
    SMAX_MARINE_UNSEEN,
    SMAX_SZ_MAPS,
    SMAX_SZ_SOURCES,
    SMAX_SZ_UNSEEN,
    STOP_ACTION,
    SMAXParallelEnv,
    get_simulator,
    parse_map,
    smax_env_id,
    smax_layout,
)
from sb3_mattar.envs.smax_vec_env import SMAXVecEnv

MOVE_RIGHT = 1  # SMAX's move towards +x, where the enemies start
# the tests below the layout ones run JaxMARL (CI installs the smax extra)
needs_jaxmarl = pytest.mark.skipif(importlib.util.find_spec("jaxmarl") is None, reason="needs pip install 'sb3_mattar[smax]'")


# -- no JAX needed ---------------------------------------------------------------------------------
def test_parse_map():
    assert parse_map("3m") == ((0, 0, 0), (0, 0, 0))
    assert parse_map("5m_vs_6m") == ((0,) * 5, (0,) * 6)
    assert parse_map("2s3z") == ((2, 2, 3, 3, 3), (2, 2, 3, 3, 3))
    allies, enemies = parse_map("3s5z_vs_3s6z")
    assert (allies.count(2), allies.count(3), enemies.count(2), enemies.count(3)) == (3, 5, 3, 6)
    with pytest.raises(ValueError, match="medivac"):
        parse_map("MMM2")
    with pytest.raises(ValueError, match="unknown SMAX map"):
        parse_map("3x")
    with pytest.raises(TypeError, match="str"):
        parse_map(3)  # type: ignore[arg-type]


@pytest.mark.parametrize("series", [SMAX_MARINE_MAPS, SMAX_SZ_MAPS])
def test_layout_widths_equal_across_series(series):
    layouts = {name: smax_layout(name) for name in series}
    first = layouts[series[0]]
    for name, layout in layouts.items():
        layout.check_compatible(first, name, series[0])  # raises on any width difference
        allies, enemies = parse_map(name)
        assert layout.n_agents == len(allies)
        assert layout.obs_group("ally").count == len(allies) - 1
        assert layout.obs_group("enemy").count == len(enemies)
        assert layout.target_group == "enemy"
        assert layout.n_actions == N_BASIC_ACTIONS + len(enemies)
    # both series share one set of widths (the unit-type one-hot runs over all SMAX types)
    smax_layout(SMAX_MARINE_MAPS[0]).check_compatible(smax_layout(SMAX_SZ_MAPS[0]))


def test_transfer_profiles_are_registered_maps():
    for name in SMAX_MARINE_SOURCES + SMAX_MARINE_UNSEEN + SMAX_SZ_SOURCES + SMAX_SZ_UNSEEN:
        assert name in SMAX_MAPS
        assert smax_env_id(name) in gym.registry
    assert not set(SMAX_MARINE_SOURCES) & set(SMAX_MARINE_UNSEEN)
    assert not set(SMAX_SZ_SOURCES) & set(SMAX_SZ_UNSEEN)


def test_registration_needs_no_jax_and_making_says_what_to_install():
    # a Python without JaxMARL: the ids are still registered, JAX is never imported, and making
    # an env says which extra to install
    code = (
        "import sys; sys.modules['jaxmarl'] = None\n"
        "import gymnasium, sb3_mattar\n"
        "assert 'mattar/SMAX-3m-v0' in gymnasium.registry\n"
        "print(any(m.split('.')[0] in ('jax', 'jaxmarl') for m in sys.modules if sys.modules[m] is not None))\n"
        "try:\n"
        "    gymnasium.make('mattar/SMAX-3m-v0')\n"
        "except ImportError as err:\n"
        "    print(err)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    lines = out.stdout.strip().splitlines()
    assert lines[0] == "False"
    assert "pip install 'sb3_mattar[smax]'" in lines[1]


def test_mmm_ids_raise_why():
    with pytest.raises(ValueError, match="no medivac"):
        gym.make("mattar/SMAX-MMM-v0")


# -- with JaxMARL ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def env3m() -> SMAXParallelEnv:
    # one env for the module: JAX compiles 3m (one copy) once
    return SMAXParallelEnv("3m")


def scripted(mask: np.ndarray) -> np.ndarray:
    """Focus fire: attack the first enemy in range, else walk right; dead agents stop."""
    attack = mask[..., N_BASIC_ACTIONS:]
    actions = np.where(attack.any(-1), N_BASIC_ACTIONS + attack.argmax(-1), MOVE_RIGHT)
    alive = mask[..., MOVE_RIGHT] == 1
    return np.where(alive, actions, STOP_ACTION)


def random_actions(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    scores = rng.random(mask.shape) * mask  # uniform over available actions
    return scores.argmax(-1)


@needs_jaxmarl
def test_parallel_api(env3m):
    parallel_api_test(env3m, num_cycles=200)


@needs_jaxmarl
def test_obs_state_widths_match_layout(env3m):
    obs, infos = env3m.reset(seed=0)
    layout = env3m.layout
    assert all(o.shape == (layout.obs_dim,) for o in obs.values())
    assert env3m.state().shape == (layout.state_dim,)
    own, groups, _ = layout.split_obs(np.stack(list(obs.values())))
    assert np.all(own[:, 0] == 1)  # everyone alive at the start
    # the enemies start out of sight (SMAX places the teams 16 apart, sight range 9): zero tokens
    assert np.all(groups["enemy"] == 0)
    assert np.all(groups["ally"][..., 0] == 1)  # allies start together: visible


@needs_jaxmarl
def test_action_mask_matches_smax(env3m):
    rng = np.random.default_rng(0)
    obs, infos = env3m.reset(seed=1)
    sim = get_simulator("3m")
    seen_attack = False
    for _ in range(60):
        mask = np.stack([infos[a]["action_mask"] for a in env3m.possible_agents])
        assert np.array_equal(mask, np.stack([env3m.action_mask(a) for a in env3m.possible_agents]))
        # SMAX's own availability on the same (first and only copy's) JAX state
        theirs = sim.env.get_avail_actions(sim._jax.tree.map(lambda x: x[0], env3m.core._states))
        assert np.array_equal(mask, np.stack([np.asarray(theirs[a]) for a in sim.env.agents]))
        seen_attack |= bool(mask[:, N_BASIC_ACTIONS:].any())
        actions = dict(zip(env3m.possible_agents, random_actions(mask, rng), strict=True))
        obs, rewards, terms, truncs, infos = env3m.step(actions)
        if not env3m.agents:
            obs, infos = env3m.reset()
    assert seen_attack, "no attack became available in 60 steps"


@needs_jaxmarl
def test_dead_agents_stay_with_zero_obs_and_stop_only(env3m):
    obs, infos = env3m.reset(seed=2)
    saw_dead = False
    while env3m.agents:
        obs, rewards, terms, truncs, infos = env3m.step(dict.fromkeys(env3m.agents, STOP_ACTION))
        assert len(set(rewards.values())) == 1  # one team reward
        assert env3m.agents == [] or env3m.agents == env3m.possible_agents
        for agent in obs:
            own_alive = obs[agent][0]
            if own_alive == 0:
                saw_dead = True
                assert np.all(obs[agent] == 0)
                assert np.flatnonzero(infos[agent]["action_mask"]).tolist() == [STOP_ACTION]
    # standing still loses to the heuristic enemy: every ally dies, no win
    assert saw_dead and all(terms.values())
    assert not any(info["is_success"] for info in infos.values())


@needs_jaxmarl
def test_win_detection(env3m):
    team = TeamEnv(env3m)
    outcomes = []
    for episode in range(6):
        obs, _ = team.reset(seed=100 + episode)
        terminated = truncated = False
        while not (terminated or truncated):
            obs, reward, terminated, truncated, info = team.step(scripted(obs["action_mask"]))
        groups, _ = team.layout.split_state(obs["state"])
        enemies_dead = not groups["enemy"][:, 0].any()
        allies_alive = bool(groups["agent"][:, 0].any())
        assert info["is_success"] == (enemies_dead and allies_alive)
        if info["is_success"]:
            assert terminated and reward > 1.0  # SMAX's won-battle bonus of 1 on the last step
        outcomes.append(info["is_success"])
    assert any(outcomes), "focus fire never won 3m in 6 episodes"


@needs_jaxmarl
def test_vec_env_contract_and_seeding(env3m):
    n = 8  # the copies MATTAR uses below: one compiled batch shape
    vec_env = make_team_vec_env("mattar/SMAX-3m-v0", n_envs=n, seed=7)
    assert isinstance(vec_env, TeamVecEnv)
    assert vec_env.get_attr("layout")[0] == env3m.layout
    assert vec_env.get_attr("episode_limit") == [100] * n
    assert vec_env.get_attr("task_id") == ["mattar/SMAX-3m-v0"] * n
    obs = vec_env.reset()
    assert obs["obs"].shape == (n, 3, env3m.layout.obs_dim)
    # copy 2 (seed 7 + 2) follows a single env reset with seed 9 under the same actions
    team = TeamEnv(env3m)
    single, _ = team.reset(seed=9)
    assert np.array_equal(single["obs"], obs["obs"][2])
    ended = 0
    for _ in range(40):
        actions = scripted(obs["action_mask"])
        obs, rewards, dones, infos = vec_env.step(actions)
        if ended == 0:
            single, reward, term, trunc, _ = team.step(actions[2])
            assert np.isclose(reward, rewards[2])
            if not dones[2]:
                assert np.array_equal(single["obs"], obs["obs"][2])
        for i in np.flatnonzero(dones):
            ended += 1
            info = infos[i]
            assert set(info) >= {"terminal_observation", "TimeLimit.truncated", "is_success", "episode"}
            assert info["terminal_observation"]["obs"].shape == (3, env3m.layout.obs_dim)
            assert info["episode"]["l"] >= 1
            assert obs["action_mask"][i, :, :N_BASIC_ACTIONS].all()  # the copy restarted: everyone alive
    assert ended > 0
    obs = vec_env.reset()  # the enemies start out of range: attacking is masked
    assert not obs["action_mask"][..., N_BASIC_ACTIONS:].any()
    with pytest.raises(ValueError, match="outside its action mask"):
        vec_env.step(np.full((n, 3), N_BASIC_ACTIONS))


@needs_jaxmarl
def test_smax_vec_env_is_a_team_vec_env():
    vec_env = SMAXVecEnv("3m", n_envs=4)
    assert isinstance(vec_env, TeamVecEnv) and vec_env.map_name == "3m"
    with pytest.raises(TypeError, match="map name"):
        SMAXVecEnv(3)  # type: ignore[arg-type]


@needs_jaxmarl
def test_stalker_zealot_map_matches_its_layout():
    env = gym.make("mattar/SMAX-2s3z-v0")
    obs, _ = env.reset(seed=0)
    layout = env.unwrapped.layout
    assert obs["obs"].shape == (5, layout.obs_dim) and obs["state"].shape == (layout.state_dim,)
    own, _, _ = layout.split_obs(obs["obs"])
    stalker, zealot = 5 + 2, 5 + 3  # own token: 5 features, then the unit-type one-hot
    assert own[:2, stalker].all() and own[2:, zealot].all()


@needs_jaxmarl
def test_bad_input_errors(env3m):
    with pytest.raises(ValueError, match="medivac"):
        SMAXParallelEnv("MMM")
    env3m.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions must lie in \[0, 8\)"):
        env3m.core.step(np.full((1, 3), 8))
    with pytest.raises(ValueError, match="shape"):
        env3m.core.step(np.zeros((2, 3), dtype=np.int64))


def random_policy_result(env_id: str, n_episodes: int, seed: int) -> dict[str, float]:
    """Success rate and mean return of the uniform random policy over available actions."""
    vec_env = make_team_vec_env(env_id, n_envs=8, seed=seed)
    rng = np.random.default_rng(seed)
    obs = vec_env.reset()
    returns, successes = [], []
    while len(returns) < n_episodes:
        obs, _, dones, infos = vec_env.step(random_actions(obs["action_mask"], rng))
        for i in np.flatnonzero(dones):
            returns.append(infos[i]["episode"]["r"])
            successes.append(float(infos[i]["is_success"]))
    return {"success_rate": float(np.mean(successes[:n_episodes])), "mean_return": float(np.mean(returns[:n_episodes]))}


@pytest.mark.slow
@needs_jaxmarl
def test_short_learning_run_on_3m_beats_random():
    from sb3_mattar import MATTAR

    env_id = "mattar/SMAX-3m-v0"
    model = MATTAR(
        "PINPolicy",
        env_id,
        n_envs=8,
        use_task_rep=False,
        exploration_steps=2000,
        gradient_steps=1.0,
        batch_size=16,
        target_update_interval=50,
        buffer_size=500,
        seed=0,
    )
    model.learn(4000)  # ~1 min on one core; won 25-66% of 32 games on seeds 0-4 (2500 steps: 0% on seed 1)
    learned = model.evaluate(env_id, n_episodes=32, seed=1)
    random = random_policy_result(env_id, n_episodes=32, seed=1)
    assert learned["success_rate"] > random["success_rate"], (learned, random)
    assert learned["mean_return"] > random["mean_return"], (learned, random)
