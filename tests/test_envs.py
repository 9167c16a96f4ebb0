"""Task families: PettingZoo API, registration, and the game rules on hand-built positions."""

from __future__ import annotations

import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

import sb3_mattar  # noqa: F401  (registers the ids)
from sb3_mattar.common.layout import EntityLayout
from sb3_mattar.common.team_env import TeamEnv
from sb3_mattar.envs import TASKS, GatherEnv, NavigationEnv, SpreadEnv, make_parallel_env
from sb3_mattar.envs.grid import GATHER_SIZES, SPREAD_SIZES
from sb3_mattar.envs.navigation import SOURCE_GOALS, START, UNSEEN_GOALS

NOOP, NORTH, SOUTH, WEST, EAST = range(5)
FAMILY_SAMPLES = [
    "mattar/Spread-2-v0",
    "mattar/Spread-5-v0",
    "mattar/Spread-15-v0",
    "mattar/Gather-3-v0",
    "mattar/Gather-12-v0",
    "mattar/Navigation-0-v0",
    "mattar/Navigation-unseen-3-v0",
    "mattar/MPESpread-2-v0",
    "mattar/MPESpread-4-v0",
    "mattar/MPE2Spread-3-v0",
]


def _step(env, actions):
    """Step a family ParallelEnv with a list of joint actions (one per agent)."""
    return env.step({agent: int(a) for agent, a in zip(env.possible_agents, actions, strict=True)})


# -- PettingZoo API -----------------------------------------------------------------------------
@pytest.mark.parametrize("task", FAMILY_SAMPLES)
def test_parallel_api(task):
    env = make_parallel_env(task)
    parallel_api_test(env, num_cycles=200)
    obs, infos = env.reset(seed=3)
    for agent in env.agents:
        assert obs[agent] in env.observation_space(agent)
    assert env.state().shape == env.state_space.shape


@pytest.mark.parametrize("task", FAMILY_SAMPLES)
def test_parallel_seed(task):
    parallel_seed_test(lambda: make_parallel_env(task), num_cycles=100)


def test_seed_changes_start():
    env = make_parallel_env("mattar/Spread-4-v0")
    starts = {tuple(env.reset(seed=s)[0]["agent_0"].tolist()) for s in range(5)}
    assert len(starts) > 1


# -- registration -------------------------------------------------------------------------------
def test_every_size_is_registered():
    for n in SPREAD_SIZES:
        assert f"mattar/Spread-{n}-v0" in gym.registry
    for n in GATHER_SIZES:
        assert f"mattar/Gather-{n}-v0" in gym.registry
    assert set(SPREAD_SIZES) == {*range(2, 13), 15}
    assert set(GATHER_SIZES) == set(range(2, 16))
    for k in range(8):
        assert f"mattar/Navigation-{k}-v0" in gym.registry
        assert f"mattar/Navigation-unseen-{k}-v0" in gym.registry
    for n in range(2, 11):
        assert f"mattar/MPESpread-{n}-v0" in gym.registry
        assert f"mattar/MPE2Spread-{n}-v0" in gym.registry


@pytest.mark.parametrize(
    "n, size, sight, limit",
    [
        (2, 6, 5, 50),
        (3, 8, 7, 50),
        (4, 10, 9, 50),
        (5, 12, 11, 50),
        (6, 15, 14, 50),
        (8, 15, 14, 70),
        (12, 18, 17, 70),
        (15, 20, 19, 80),
    ],
)
def test_spread_sizes_follow_the_paper(n, size, sight, limit):
    core = make_parallel_env(f"mattar/Spread-{n}-v0").core
    assert (core.grid_size, core.sight, core.episode_limit, core.n_landmarks) == (size, sight, limit, n)


@pytest.mark.parametrize("n, size, limit", [(4, 10, 50), (9, 15, 70), (10, 20, 80), (15, 20, 80)])
def test_gather_sizes_follow_the_paper(n, size, limit):
    core = make_parallel_env(f"mattar/Gather-{n}-v0").core
    assert (core.grid_size, core.episode_limit, core.n_landmarks) == (size, limit, 1)


def test_gym_make_returns_a_team_env_without_time_limit():
    env = gym.make("mattar/Spread-4-v0")
    assert isinstance(env, TeamEnv)
    assert env.task_id == "mattar/Spread-4-v0"
    assert env.episode_limit == 50
    assert env.spec.max_episode_steps is None


def test_registration_tolerates_a_second_import():
    import importlib

    import sb3_mattar.envs as envs

    importlib.reload(envs)
    assert isinstance(gym.make("mattar/Gather-2-v0"), TeamEnv)


def test_registering_does_not_import_mpe2():
    code = (
        "import sys, gymnasium, sb3_mattar; "
        "assert 'mattar/MPE2Spread-3-v0' in gymnasium.registry; print('mpe2' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_mpe_without_mpe2_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "mpe2", None)  # makes `import mpe2` raise ImportError
    with pytest.raises(ImportError, match=r"mpe2 is not installed.*pip install 'sb3_mattar\[mpe\]'"):
        make_parallel_env("mattar/MPE2Spread-3-v0")


def test_unknown_task():
    with pytest.raises(KeyError, match="unknown task"):
        make_parallel_env("mattar/Nope-3-v0")


# -- layouts ------------------------------------------------------------------------------------
@pytest.mark.parametrize("family", ["Spread", "Gather", "Navigation", "MPESpread", "MPE2Spread"])
def test_widths_equal_across_a_family(family):
    ids = [t for t in TASKS if t.startswith(f"mattar/{family}-") and t != "mattar/Navigation-v0"]
    assert len(ids) >= 8
    layouts = [make_parallel_env(t).layout for t in ids]
    first = layouts[0]
    for task, layout in zip(ids, layouts, strict=True):
        assert layout.widths() == first.widths(), task
        layout.check_compatible(first, task, ids[0])


@pytest.mark.parametrize("task, other", [("mattar/Spread-7-v0", "landmark"), ("mattar/Navigation-2-v0", "goal")])
def test_grid_layout_groups(task, other):
    layout = make_parallel_env(task).layout
    n = layout.n_agents
    assert layout.obs_group_names == ["ally", other]
    assert layout.obs_group("ally").count == n - 1
    assert [g.name for g in layout.state_groups] == ["agent", other]
    assert layout.state_group("agent").count == n
    assert layout.n_basic_actions == 5 and layout.target_group is None
    assert EntityLayout.from_dict(json.loads(json.dumps(layout.to_dict()))) == layout  # serialisable


def test_mpe_layout_matches_the_observation():
    env = make_parallel_env("mattar/MPE2Spread-3-v0")
    obs, _ = env.reset(seed=0)
    layout = env.layout
    assert layout.own_width == 4 and layout.obs_group("landmark").count == 3 and layout.obs_group("ally").count == 2
    assert obs["agent_0"].shape == (layout.obs_dim,) == (4 + 6 + 4,)
    world = env._world
    own, groups, _ = layout.split_obs(obs["agent_0"])
    np.testing.assert_allclose(own[2:], world.agents[0].state.p_pos, atol=1e-6)
    np.testing.assert_allclose(groups["landmark"][1], world.landmarks[1].state.p_pos - world.agents[0].state.p_pos, atol=1e-6)
    np.testing.assert_allclose(groups["ally"][0], world.agents[1].state.p_pos - world.agents[0].state.p_pos, atol=1e-6)
    state_groups, _ = layout.split_state(env.state())
    np.testing.assert_allclose(state_groups["agent"][2, :2], world.agents[2].state.p_pos, atol=1e-6)
    _, rewards, _, _, _ = env.step(dict.fromkeys(env.agents, 1))
    assert len(set(rewards.values())) == 1


# -- grid rules ---------------------------------------------------------------------------------
def test_tokens_are_relative_and_scaled():
    env = SpreadEnv(2)
    env.reset(seed=0, options={"agents": [[1, 1], [4, 0]], "landmarks": [[3, 2], [5, 5]]})
    obs = env.core.obs()[0]
    layout = env.layout
    own, groups, _ = layout.split_obs(obs[0])
    np.testing.assert_allclose(own, [1, 1 / 20, 1 / 20])
    np.testing.assert_allclose(groups["ally"][0], [1, 3 / 20, -1 / 20])
    np.testing.assert_allclose(groups["landmark"], [[1, 2 / 20, 1 / 20], [1, 4 / 20, 4 / 20]])
    state, _ = layout.split_state(env.state())
    np.testing.assert_allclose(state["agent"][1], [1, 4 / 20, 0])
    np.testing.assert_allclose(state["landmark"][0], [1, 3 / 20, 2 / 20])


def test_sight_hides_far_entities_and_flags_near_ones():
    env = GatherEnv(3, grid_size=10, sight=2, episode_limit=10)
    # agent 1 two cells away (seen), agent 2 three away (unseen), the landmark on agent 0's cell (seen)
    env.reset(options={"agents": [[5, 5], [3, 4], [5, 8]], "landmarks": [[5, 5]]})
    _, groups, _ = env.layout.split_obs(env.core.obs()[0, 0])
    np.testing.assert_allclose(groups["ally"][0], [1, -2 / 20, -1 / 20])
    assert np.all(groups["ally"][1] == 0)
    np.testing.assert_allclose(groups["landmark"][0], [1, 0, 0])  # visible at (0, 0): not all zero


def test_masks_at_borders():
    env = SpreadEnv(3, grid_size=6, sight=5, episode_limit=10)
    env.reset(options={"agents": [[0, 0], [5, 5], [2, 3]], "landmarks": [[5, 0], [0, 5], [3, 3]]})
    mask = np.stack([env.action_mask(a) for a in env.possible_agents])
    np.testing.assert_array_equal(mask, [[1, 0, 1, 0, 1], [1, 1, 0, 1, 0], [1, 1, 1, 1, 1]])
    _, _, _, _, infos = _step(env, [NORTH, EAST, NOOP])  # off the grid: no-ops in the lenient PettingZoo env
    np.testing.assert_array_equal(env.core.pos[0], [[0, 0], [5, 5], [2, 3]])
    np.testing.assert_array_equal(infos["agent_0"]["action_mask"], [1, 0, 1, 0, 1])


def _spread_after(agents, actions, grid=8):
    env = SpreadEnv(len(agents), grid_size=grid, sight=grid - 1, episode_limit=10)
    far = [[grid - 1, grid - 1 - i] for i in range(len(agents))]
    env.reset(options={"agents": agents, "landmarks": far})
    _step(env, actions)
    return env.core.pos[0].tolist()


def _authors_moves(agents, actions, grid):
    """Spread's moves, the rule in its own words, one agent at a time: every agent names a target cell
    (its own cell when it stays or its move is off the grid); all agents that name the same cell stay
    put; every other agent moves."""
    offsets = {NOOP: (0, 0), NORTH: (-1, 0), SOUTH: (1, 0), WEST: (0, -1), EAST: (0, 1)}
    named = []
    for (row, col), action in zip(agents, actions, strict=True):
        d_row, d_col = offsets[int(action)]
        cell = (row + d_row, col + d_col)
        named.append(cell if 0 <= cell[0] < grid and 0 <= cell[1] < grid else (row, col))
    return [list(agents[i]) if named.count(named[i]) > 1 else list(named[i]) for i in range(len(agents))]


SPREAD_MOVES = {
    # name: (agents, actions, where they end)
    "swap": ([[2, 2], [2, 3]], [EAST, WEST], [[2, 3], [2, 2]]),
    "two into one cell": ([[2, 2], [2, 4]], [EAST, WEST], [[2, 2], [2, 4]]),
    "three into one cell": ([[2, 2], [1, 3], [2, 4]], [EAST, SOUTH, WEST], [[2, 2], [1, 3], [2, 4]]),
    "into a staying agent": ([[2, 2], [2, 3]], [EAST, NOOP], [[2, 2], [2, 3]]),
    "follow into a vacated cell": ([[2, 2], [2, 3]], [EAST, EAST], [[2, 3], [2, 4]]),
    "chain": ([[2, 1], [2, 2], [2, 3], [2, 4]], [EAST] * 4, [[2, 2], [2, 3], [2, 4], [2, 5]]),
    "rotation": ([[2, 2], [2, 3], [3, 3], [3, 2]], [EAST, SOUTH, WEST, NORTH], [[2, 3], [3, 3], [3, 2], [2, 2]]),
    # agents 1 and 2 name (2, 4) and stay; agent 0 alone names agent 1's cell and enters it (one pass)
    "into a blocked agent's cell": ([[2, 2], [2, 3], [2, 5]], [EAST, EAST, WEST], [[2, 3], [2, 3], [2, 5]]),
    # the stopped head of a chain does not stop the rest: each follower enters a cell that stays occupied
    "behind a blocked head": (
        [[2, 1], [2, 2], [2, 3], [2, 5]],
        [EAST, EAST, EAST, WEST],
        [[2, 2], [2, 3], [2, 3], [2, 5]],
    ),
    # off the grid names the agent's own cell: alone it stays, and a move into that cell is stopped
    "off the grid": ([[0, 0], [1, 0], [7, 7]], [NORTH, NORTH, EAST], [[0, 0], [1, 0], [7, 7]]),
    "off the grid into a vacated cell": ([[0, 1], [0, 0]], [WEST, WEST], [[0, 1], [0, 0]]),
    # two agents on one cell name it when they stay, so a third cannot enter; leaving it is free
    "a shared cell stays shared": ([[2, 3], [2, 3], [2, 2]], [NOOP, NOOP, EAST], [[2, 3], [2, 3], [2, 2]]),
    "leaving a shared cell": ([[2, 3], [2, 3]], [NORTH, SOUTH], [[1, 3], [3, 3]]),
    "both leave a shared cell the same way": ([[2, 3], [2, 3]], [EAST, EAST], [[2, 3], [2, 3]]),
}


@pytest.mark.parametrize("case", list(SPREAD_MOVES))
def test_spread_moves_follow_the_authors_rule(case):
    agents, actions, expected = SPREAD_MOVES[case]
    assert _authors_moves(agents, actions, grid=8) == expected  # the reference reads the rule as intended
    assert _spread_after(agents, actions) == expected


@pytest.mark.parametrize("n_agents, grid", [(2, 2), (3, 3), (4, 4), (6, 4), (9, 15), (15, 5)])
def test_spread_moves_equal_the_authors_rule_step_for_step(n_agents, grid):
    """Random joint actions (off-grid ones included) from random states with shared cells, for many
    steps: the core's cells equal the reference's after every step, in every copy."""
    n_envs, steps = 16, 150
    rng = np.random.default_rng(n_agents * 100 + grid)
    core = SpreadEnv(n_agents, grid_size=grid, sight=grid - 1, episode_limit=10**6).core.spawn(n_envs)
    ref = [rng.integers(0, grid, (n_agents, 2)).tolist() for _ in range(n_envs)]  # cells may repeat
    core.reset(options=[{"agents": agents} for agents in ref])
    moved = stopped = shared = 0
    for _ in range(steps):
        actions = rng.integers(0, 5, (n_envs, n_agents))
        before = core.pos
        core.step(actions)
        ref = [_authors_moves(ref[i], actions[i], grid) for i in range(n_envs)]
        pos = core.pos
        np.testing.assert_array_equal(pos, ref)
        wanted = (actions != NOOP) & (_targets_on_grid(before, actions, grid))
        changed = (pos != before).any(-1)
        moved, stopped = moved + int((wanted & changed).sum()), stopped + int((wanted & ~changed).sum())
        shared += sum(len({tuple(c) for c in copy}) < n_agents for copy in pos.tolist())
    # the comparison covered both outcomes of a move and states with shared cells
    assert moved > 0 and stopped > 0 and (shared > 0 or n_agents == 1)


def _targets_on_grid(pos, actions, grid):
    offsets = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]])
    target = pos + offsets[actions]
    return ((target >= 0) & (target < grid)).all(-1)


def test_gather_agents_may_share_cells():
    env = GatherEnv(2, grid_size=8, sight=7, episode_limit=10)
    env.reset(options={"agents": [[2, 2], [2, 4]], "landmarks": [[7, 7]]})
    _step(env, [EAST, WEST])
    assert env.core.pos[0].tolist() == [[2, 3], [2, 3]]


def _spread_success(agents, landmarks):
    env = SpreadEnv(len(agents), grid_size=8, sight=7, episode_limit=10)
    env.reset(options={"agents": agents, "landmarks": landmarks})
    _, rewards, terms, truncs, infos = _step(env, [NOOP] * len(agents))
    return rewards["agent_0"], terms["agent_0"], truncs["agent_0"], infos["agent_0"].get("is_success")


def test_spread_needs_a_perfect_matching():
    landmarks = [[4, 4], [0, 0], [0, 4]]
    # every agent is within reach of a landmark and every landmark of an agent, but agents 1 and 2
    # can only use landmark 0: no perfect matching
    assert _spread_success([[2, 2], [6, 6], [6, 2]], landmarks) == (0.0, False, False, None)
    # agent 1 moved next to landmark 1: agent 0 takes landmark 2, agent 2 landmark 0
    assert _spread_success([[2, 2], [0, 1], [6, 2]], landmarks) == (1.0, True, False, True)


def test_spread_agents_sharing_a_cell_are_distinct_agents_for_the_matching():
    # agents 0 and 1 on one cell, each within reach of landmarks 0 and 1: they take one each
    landmarks = [[2, 4], [4, 2], [7, 7]]
    assert _spread_success([[2, 2], [2, 2], [6, 6]], landmarks)[:2] == (1.0, True)
    # the third landmark is out of everyone's reach: no success, sharing or not
    assert _spread_success([[2, 2], [2, 2], [0, 0]], landmarks)[:2] == (0.0, False)


def test_spread_success_needs_every_landmark_covered():
    # all agents near landmark 0 only
    assert _spread_success([[3, 3], [4, 4], [5, 5]], [[4, 3], [0, 7], [7, 0]])[1] is False


def test_gather_success():
    env = GatherEnv(3, grid_size=10, sight=9, episode_limit=10)
    env.reset(options={"agents": [[3, 3], [7, 7], [5, 2]], "landmarks": [[5, 5]]})
    _, rewards, terms, _, _ = _step(env, [NOOP] * 3)
    assert terms["agent_0"] is False and rewards["agent_0"] == 0.0
    env.reset(options={"agents": [[3, 3], [7, 7], [6, 2]], "landmarks": [[5, 5]]})
    _, rewards, terms, truncs, infos = _step(env, [NOOP, NOOP, EAST])  # (6, 3) is within reach
    outcome = (rewards["agent_0"], terms["agent_0"], truncs["agent_0"], infos["agent_0"]["is_success"])
    assert outcome == (1.0, True, False, True)
    assert env.agents == []


def test_time_limit_truncates_and_is_not_terminal():
    env = SpreadEnv(2, grid_size=8, sight=7, episode_limit=3)
    env.reset(options={"agents": [[0, 0], [0, 1]], "landmarks": [[7, 7], [7, 6]]})
    for t in range(3):
        _, rewards, terms, truncs, infos = _step(env, [NOOP, NOOP])
        assert rewards["agent_0"] == 0.0 and not terms["agent_0"]
        assert truncs["agent_0"] == (t == 2)
    assert infos["agent_0"]["is_success"] is False
    assert env.agents == []


@pytest.mark.parametrize("task", ["mattar/Spread-2-v0", "mattar/Spread-9-v0", "mattar/Spread-15-v0", "mattar/Gather-15-v0"])
def test_landmarks_spawn_out_of_reach(task):
    core = make_parallel_env(task).core.spawn(16)
    for seed in range(4):
        core.reset(seeds=[seed * 16 + i for i in range(16)])
        assert not core._reach_matrix().any()
        if task.startswith("mattar/Spread"):
            assert all(len(set(cells.tolist())) == core.n_agents for cells in core.agent_cells)


# -- Navigation ---------------------------------------------------------------------------------
def test_navigation_goals():
    assert len(SOURCE_GOALS) == 8 and len(set(SOURCE_GOALS)) == 8
    assert all(max(abs(g[0] - START[0]), abs(g[1] - START[1])) == 5 for g in SOURCE_GOALS)
    for k, goal in enumerate(UNSEEN_GOALS):
        dists = [np.hypot(goal[0] - s[0], goal[1] - s[1]) for s in SOURCE_GOALS]
        assert np.argsort(dists)[:2].tolist() == [k, (k + 1) % 8]
        assert goal not in SOURCE_GOALS


def test_navigation_any_goal_and_goal_attribute():
    env = gym.make("mattar/Navigation-v0", goal=(3, 4))
    assert env.goal == env.parallel_env.goal == (3, 4)
    assert env.task_id == "mattar/Navigation-v0?goal=3,4"
    assert gym.make("mattar/Navigation-5-v0").goal == SOURCE_GOALS[5]
    assert gym.make("mattar/Navigation-unseen-2-v0").goal == UNSEEN_GOALS[2]
    with pytest.raises(ValueError, match="needs a goal"):
        gym.make("mattar/Navigation-v0")
    with pytest.raises(ValueError, match="off the 15x15 grid"):
        NavigationEnv(goal=(3, 40))


def test_navigation_hides_the_goal_until_seen():
    env = NavigationEnv(goal=SOURCE_GOALS[0])
    obs, _ = env.reset(seed=0)
    layout = env.layout
    goal_state, _ = layout.split_state(env.state())
    assert np.all(goal_state["goal"] == 0)
    assert np.all(layout.split_obs(obs["agent_0"])[1]["goal"] == 0)
    # walk north: the goal (five cells north) comes into sight (3) after two steps
    for t in range(2):
        obs, rewards, *_ = _step(env, [NORTH, NORTH])
        assert rewards["agent_0"] == pytest.approx(-(4 - t) / 15)
    np.testing.assert_allclose(layout.split_obs(obs["agent_0"])[1]["goal"][0], [1, -3 / 15, 0], atol=1e-6)
    np.testing.assert_allclose(layout.split_state(env.state())[0]["goal"][0], [1, 2 / 15, 7 / 15], atol=1e-6)


def test_navigation_success_needs_both_agents():
    env = NavigationEnv(goal=(7, 12))
    env.reset(seed=0)
    env.set_positions([[7, 10], [7, 7]])
    _, rewards, terms, _, _ = _step(env, [EAST, NOOP])  # only agent 0 is within reach
    assert not terms["agent_0"] and rewards["agent_0"] == pytest.approx(-(1 + 5) / 2 / 15)
    env.set_positions([[7, 11], [7, 10]])
    _, rewards, terms, truncs, infos = _step(env, [NOOP, EAST])
    assert terms["agent_0"] and not truncs["agent_0"] and infos["agent_0"]["is_success"]
    assert rewards["agent_0"] == pytest.approx(1.0 - 1 / 15)


def test_navigation_allows_the_longest_direct_route_but_not_a_search():
    env = NavigationEnv(goal=SOURCE_GOALS[3])  # (12, 12): a corner goal, the longest route
    assert env.core.episode_limit == 16
    env.reset(seed=0)
    # the direct route: 4 moves south and 4 east put both agents within reach of (12, 12)
    for t, move in enumerate([SOUTH] * 4 + [EAST] * 4):
        _, _, terms, truncs, infos = _step(env, [move, move])
        assert terms["agent_0"] == (t == 7) and not truncs["agent_0"]
    assert infos["agent_0"]["is_success"]
    # standing still: truncated (not terminated) on step 16, not before
    env.reset(seed=0)
    for t in range(16):
        _, _, terms, truncs, _ = _step(env, [NOOP, NOOP])
        assert not terms["agent_0"] and truncs["agent_0"] == (t == 15)
