"""MATTAR learns: a tiny sparse-reward task in seconds (the default suite), Spread-2 with a short schedule and the
sparse-reward task at the library's defaults (slow)."""

from __future__ import annotations

import pytest

from sb3_mattar import MATTAR


@pytest.mark.slow
def test_spread_2_learns():
    # tuned for a short CI run (the defaults are the paper's): faster epsilon decay, lr 1e-3,
    # batches of 16 episodes, target update every 100 episodes
    model = MATTAR(
        "PINPolicy",
        "mattar/Spread-2-v0",
        n_envs=8,
        batch_size=16,
        learning_rate=1e-3,
        exploration_steps=8000,
        target_update_interval=100,
        phase1_kwargs={"steps": 2000, "updates": 50},
        seed=0,
    )
    untrained = model.evaluate("mattar/Spread-2-v0", n_episodes=64, seed=7)
    model.learn(12_000)
    result = model.evaluate("mattar/Spread-2-v0", n_episodes=64, seed=7)
    print(f"success {untrained['success_rate']:.2f} -> {result['success_rate']:.2f}, length {result['mean_length']:.1f}")
    assert result["success_rate"] >= 0.8
    assert result["mean_length"] < untrained["mean_length"]


def _rendezvous_envs(size: int, limit: int):
    import warnings

    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_mattar.common.team_env import TeamEnv
    from tests._rendezvous import Rendezvous

    def make() -> TeamEnv:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "declares no entity layout": the flat fallback is the point here
            return TeamEnv(Rendezvous(size=size, max_steps=limit), episode_limit=limit)

    return lambda: DummyVecEnv([make] * 8)


def test_a_tiny_sparse_reward_task_is_learned_in_seconds():
    """Two agents must meet on a corner of a 4x4 grid within 12 steps (reward 1 only then): a greedy success of
    at most a few percent before training, >= 0.9 after 6k env steps (about 900 updates, 15-25 s)."""
    envs = _rendezvous_envs(size=4, limit=12)
    model = MATTAR(
        "PINPolicy", envs(), use_task_rep=False, seed=0, batch_size=16, learning_rate=1e-3,
        exploration_steps=3000, target_update_interval=50, buffer_size=500,
    )  # fmt: skip
    untrained = model.evaluate(envs(), n_episodes=64, seed=123)
    model.learn(6000)
    result = model.evaluate(envs(), n_episodes=64, seed=123)
    assert untrained["success_rate"] <= 0.2
    assert result["success_rate"] >= 0.9


@pytest.mark.slow
def test_a_small_sparse_reward_task_of_our_own_is_learned_at_the_defaults():
    """A 2-agent PettingZoo task the library has never seen (flat observations through TeamEnv's fallback,
    reward 1 only when both agents meet on the goal, 30-step limit, random success ~2%): >= 0.9 greedy
    success within 40k env steps at the default hyperparameters (one task: no task representation)."""
    import warnings

    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_mattar.common.team_env import TeamEnv
    from tests._rendezvous import Rendezvous

    def make() -> TeamEnv:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "declares no entity layout": the flat fallback is the point here
            return TeamEnv(Rendezvous(), episode_limit=30)

    model = MATTAR("PINPolicy", DummyVecEnv([make] * 8), use_task_rep=False, seed=0)
    untrained = model.evaluate(DummyVecEnv([make] * 8), n_episodes=64, seed=123)
    model.learn(40_000)
    result = model.evaluate(DummyVecEnv([make] * 8), n_episodes=64, seed=123)
    print(f"success {untrained['success_rate']:.2f} -> {result['success_rate']:.2f}")
    assert result["success_rate"] >= 0.9
