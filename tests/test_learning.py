"""MATTAR learns: Spread-2 reaches >= 0.8 evaluation success with a fixed seed (CI budget: a few minutes)."""

from __future__ import annotations

from sb3_mattar import MATTAR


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
        repr_steps=2000,
        repr_updates=50,
        seed=0,
    )
    untrained = model.evaluate("mattar/Spread-2-v0", n_episodes=64, seed=7)
    model.learn(12_000)
    result = model.evaluate("mattar/Spread-2-v0", n_episodes=64, seed=7)
    print(f"success {untrained['success_rate']:.2f} -> {result['success_rate']:.2f}, length {result['mean_length']:.1f}")
    assert result["success_rate"] >= 0.8
    assert result["mean_length"] < untrained["mean_length"]
