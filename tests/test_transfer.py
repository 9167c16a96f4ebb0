"""MATTAR's transfer side: phase 1 inside learn(), adapt(), inferred tasks in predict/evaluate/save/load."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_mattar import MATTAR, EntityGroup, EntityLayout, LayoutError, TaskRepresentation
from sb3_mattar.mattar.transitions import TransitionData

SOURCES = ["mattar/Navigation-0-v0", "mattar/Navigation-2-v0"]
SMALL = {
    "n_envs": 4,
    "batch_size": 4,
    "buffer_size": 40,
    "target_update_interval": 20,
    "phase1_kwargs": {"steps": 3000, "updates": 300, "batch_size": 128},
    "transfer_kwargs": {"updates": 150},
    "seed": 0,
}


@pytest.fixture(scope="module")
def trained():
    model = MATTAR("PINPolicy", SOURCES, **SMALL)  # n_threads=1: one torch thread inside learn()
    model.learn(300)
    return model


def test_phase_1_runs_inside_learn(trained):
    assert trained.representation_ready
    assert set(trained.repr_loss) == set(SOURCES)
    assert all(np.isfinite(v) for v in trained.repr_loss.values())
    # the random-policy data is kept for the per-source errors, a subset per source
    assert set(trained._source_data) == set(SOURCES)


def test_adapt_registers_the_task(trained):
    rep = trained.adapt("mattar/Navigation-unseen-0-v0", steps=2000)
    assert isinstance(rep, TaskRepresentation)
    assert set(rep.weights) == set(SOURCES)
    assert sum(rep.weights.values()) == pytest.approx(1.0, abs=1e-5)
    assert all(w >= 0 for w in rep.weights.values())
    zs = np.stack([trained.get_task(s).z for s in SOURCES])
    np.testing.assert_allclose(rep.z, np.array([rep.weights[s] for s in SOURCES]) @ zs, atol=1e-5)
    assert set(rep.source_errors) == set(SOURCES)
    assert len(rep.loss_curve) == SMALL["transfer_kwargs"]["updates"]
    info = trained.get_task("mattar/Navigation-unseen-0-v0")
    assert not info.is_source
    np.testing.assert_array_equal(trained.task_z("mattar/Navigation-unseen-0-v0"), rep.z)
    # unseen goal 0 lies between sources 0 (nearest) and 1; of the two sources here, 0 is the nearer
    assert rep.weights["mattar/Navigation-0-v0"] > rep.weights["mattar/Navigation-2-v0"], rep.weights
    assert rep.source_errors["mattar/Navigation-0-v0"] < rep.source_errors["mattar/Navigation-2-v0"], rep.source_errors
    # evaluate() feeds the registered z: the same episodes as with that z given by hand
    result = trained.evaluate("mattar/Navigation-unseen-0-v0", n_episodes=4, seed=1)
    by_hand = trained.evaluate("mattar/Navigation-unseen-0-v0", n_episodes=4, seed=1, z=rep.z)
    assert result == by_hand and result["n_episodes"] == 4


def test_inferring_on_a_source_points_at_it(trained):
    for source in SOURCES:
        with pytest.warns(UserWarning, match="is a source task: its fixed z is kept"):
            rep = trained.adapt(source, steps=2000, seed=5)
        assert rep.weights[source] >= 0.8, rep.weights
        assert trained.get_task(source).is_source


def test_infer_from_data_does_not_register(trained):
    from sb3_mattar.common.vec_env import make_team_vec_env
    from sb3_mattar.mattar.transitions import collect_random_transitions

    data = collect_random_transitions(make_team_vec_env("mattar/Navigation-unseen-4-v0", n_envs=4), 800, seed=1)
    assert isinstance(data, TransitionData)
    rep = trained.infer_task_representation(data, n_updates=20)
    assert sum(rep.weights.values()) == pytest.approx(1.0, abs=1e-5)
    assert rep.task_id not in trained.task_representations


def test_lambda_loc_reaches_the_inference(trained):
    from sb3_mattar.common.vec_env import make_team_vec_env
    from sb3_mattar.mattar.transfer import fit_task_weights
    from sb3_mattar.mattar.transitions import collect_random_transitions

    data = collect_random_transitions(make_team_vec_env("mattar/Navigation-unseen-1-v0", n_envs=4), 800, seed=1)
    zs = {s: trained.get_task(s).z for s in SOURCES}
    kwargs = {
        "n_updates": 20,
        "lr": trained.transfer_kwargs["learning_rate"],
        "lambda_h": trained.transfer_kwargs["lambda_h"],
        "seed": 0,
    }
    assert trained.transfer_kwargs["lambda_loc"] == 1.0
    try:
        for lambda_loc in (1.0, 0.0):
            trained.transfer_kwargs["lambda_loc"] = lambda_loc
            rep = trained.infer_task_representation(data, n_updates=20, seed=0)
            expected = fit_task_weights(trained.explainer, data, zs, lambda_loc=lambda_loc, **kwargs)
            assert rep.loss_curve == pytest.approx(expected.loss_curve, rel=1e-6), lambda_loc
    finally:
        trained.transfer_kwargs["lambda_loc"] = 1.0


def test_transfer_kwargs_of_one_call_override_the_models(trained):
    data = trained.collect_transfer_data("mattar/Navigation-unseen-1-v0", steps=800, seed=1)
    assert isinstance(data, TransitionData) and len(data.obs) >= 800
    # the same samples again for the same seed, so objectives compare on one data set
    np.testing.assert_array_equal(trained.collect_transfer_data("mattar/Navigation-unseen-1-v0", 800, seed=1).obs, data.obs)
    try:
        trained.transfer_kwargs["lambda_loc"] = 0.0
        paper = trained.infer_task_representation(data, n_updates=20, seed=0)
    finally:
        trained.transfer_kwargs["lambda_loc"] = 1.0
    own = trained.infer_task_representation(data, n_updates=20, seed=0)
    override = trained.infer_task_representation(data, n_updates=20, seed=0, transfer_kwargs={"lambda_loc": 0.0})
    assert override.loss_curve == pytest.approx(paper.loss_curve, rel=1e-6)
    assert override.loss_curve != pytest.approx(own.loss_curve, rel=1e-6)
    assert trained.transfer_kwargs["lambda_loc"] == 1.0  # the call left the model's setting alone
    with pytest.raises(ValueError, match="transfer_kwargs has no setting"):
        trained.infer_task_representation(data, n_updates=2, transfer_kwargs={"lambda_locality": 0.0})
    with pytest.raises(ValueError, match="transfer_kwargs must be a dict"):
        trained.adapt(data, n_updates=2, transfer_kwargs=[("lambda_loc", 0.0)])


def test_save_load_keeps_adapted_tasks_exactly(trained, tmp_path):
    rep = trained.adapt("mattar/Navigation-unseen-3-v0", steps=1000)
    path = tmp_path / "adapted.zip"
    trained.save(path)
    loaded = MATTAR.load(path)
    again = loaded.get_task_representation("mattar/Navigation-unseen-3-v0")
    assert again.weights == rep.weights
    np.testing.assert_array_equal(again.z, rep.z)
    np.testing.assert_array_equal(loaded.task_z("mattar/Navigation-unseen-3-v0"), rep.z)
    for key, value in trained.explainer.state_dict().items():
        assert th.equal(value, loaded.explainer.state_dict()[key]), key
    assert loaded.representation_ready
    # deterministic actions on the adapted task are the same after loading
    obs = {
        "obs": np.random.default_rng(0).random((3, 2, loaded.get_task(SOURCES[0]).layout.obs_dim), dtype=np.float32),
        "state": np.zeros((3, loaded.get_task(SOURCES[0]).layout.state_dim), np.float32),
        "action_mask": np.ones((3, 2, 5), np.int8),
    }
    a1, _ = trained.predict(obs, deterministic=True, task_id="mattar/Navigation-unseen-3-v0")
    a2, _ = loaded.predict(obs, deterministic=True, task_id="mattar/Navigation-unseen-3-v0")
    np.testing.assert_array_equal(a1, a2)
    # the loaded model can adapt again: source errors are computed from re-collected source data
    rep2 = loaded.adapt("mattar/Navigation-unseen-1-v0", steps=500, n_updates=10)
    assert set(rep2.source_errors) == set(SOURCES)


def test_fine_tune_keeps_z(trained):
    rep = trained.adapt("mattar/Navigation-unseen-5-v0", steps=1000, n_updates=10)
    before = trained.num_timesteps
    trained.learn(120, env="mattar/Navigation-unseen-5-v0", reset_num_timesteps=False)
    assert trained.num_timesteps > before
    np.testing.assert_array_equal(trained.task_z("mattar/Navigation-unseen-5-v0"), rep.z)
    assert trained.training_task_ids == ["mattar/Navigation-unseen-5-v0"]


def test_adapt_errors():
    fresh = MATTAR("PINPolicy", SOURCES, **SMALL)
    with pytest.raises(ValueError, match="call learn\\(\\) on the source tasks before adapt"):
        fresh.adapt("mattar/Navigation-unseen-0-v0", steps=100)
    ablation = MATTAR("PINPolicy", SOURCES, use_task_rep=False, **SMALL)
    with pytest.raises(ValueError, match="use_task_rep=False"):
        ablation.adapt("mattar/Navigation-unseen-0-v0", steps=100)


def test_adapt_to_other_widths_is_a_clear_error(trained):
    # Spread tokens have the same widths as Navigation's, but other entity types
    with pytest.raises(LayoutError, match="entity types differ"):
        trained.adapt("mattar/Spread-3-v0", steps=100)
    wide = EntityLayout(
        n_agents=2,
        own_width=5,
        obs_groups=(EntityGroup("ally", 1, 3), EntityGroup("goal", 1, 3)),
        state_groups=(EntityGroup("agent", 2, 3), EntityGroup("goal", 1, 3)),
        n_basic_actions=5,
    )
    m = 4
    data = TransitionData(
        obs=np.zeros((m, 2, wide.obs_dim), np.float32),
        state=np.zeros((m, wide.state_dim), np.float32),
        actions=np.zeros((m, 2), np.int64),
        next_obs=np.zeros((m, 2, wide.obs_dim), np.float32),
        next_state=np.zeros((m, wide.state_dim), np.float32),
        reward=np.zeros(m, np.float32),
        layout=wide,
        task_id="wide",
    )
    with pytest.raises(LayoutError, match="entity type 'own' has token width 5"):
        trained.infer_task_representation(data)


def test_zero_task_rep_feeds_zero_to_adapted_tasks():
    model = MATTAR("PINPolicy", SOURCES, task_rep="zero", **{**SMALL, "phase1_kwargs": {"steps": 500, "updates": 5}})
    model.learn(100)
    rep = model.adapt("mattar/Navigation-unseen-0-v0", steps=300, n_updates=5)
    assert np.abs(rep.z).sum() > 0
    assert not model.task_z("mattar/Navigation-unseen-0-v0").any()


def test_without_task_rep_any_task_evaluates_unregistered():
    model = MATTAR("PINPolicy", SOURCES, use_task_rep=False, **SMALL)
    model.learn(100)
    result = model.evaluate("mattar/Navigation-unseen-2-v0", n_episodes=2)
    assert result["n_episodes"] == 2 and "mattar/Navigation-unseen-2-v0" not in model.task_ids
    with_rep = MATTAR("PINPolicy", SOURCES, **{**SMALL, "phase1_kwargs": {"steps": 200, "updates": 2}})
    with pytest.raises(KeyError, match="unknown task"):
        with_rep.evaluate("mattar/Navigation-unseen-2-v0", n_episodes=2)


class _Epsilons(BaseCallback):
    """Every exploration rate a rollout used."""

    def __init__(self) -> None:
        super().__init__()
        self.rates: list[float] = []

    def _on_step(self) -> bool:
        self.rates.append(self.model.exploration_rate)
        return True


def _explored(model: MATTAR, task: str, steps: int = 200) -> list[float]:
    rates = _Epsilons()
    model.learn(steps, env=task, callback=rates)
    return rates.rates


def test_fine_tuning_an_adapted_task_explores_from_finetune_initial_eps(tmp_path):
    """Fine-tuning keeps the transferred policy: an adapted task's decay starts at the final epsilon, not at 1."""
    tiny = {**SMALL, "phase1_kwargs": {"steps": 400, "updates": 5}, "transfer_kwargs": {"updates": 5}}
    model = MATTAR("PINPolicy", SOURCES, exploration_steps=400, **tiny)
    model.learn(100)
    unseen = "mattar/Navigation-unseen-0-v0"
    model.adapt(unseen, steps=400)
    assert set(_explored(model, unseen)) == {0.05}
    # a task given its z by hand learns from scratch: exploring from epsilon 1, as the sources did
    model.register_task("mattar/Navigation-unseen-1-v0", model.task_z(unseen), layout=model.model_layout)
    rates = _explored(model, "mattar/Navigation-unseen-1-v0")
    assert rates[0] == 1.0 and rates[-1] < 1.0
    # the option, saved with the model: a decay from 0.5 on the task's own steps
    model.finetune_initial_eps = 0.5
    model.save(tmp_path / "model.zip")
    loaded = MATTAR.load(tmp_path / "model.zip")
    assert loaded.finetune_initial_eps == 0.5
    rates = _explored(loaded, unseen, steps=400)
    assert rates[0] == 0.5 and rates[-1] == pytest.approx(0.05) and rates == sorted(rates, reverse=True)
    with pytest.raises(ValueError, match="finetune_initial_eps"):
        MATTAR("PINPolicy", SOURCES, finetune_initial_eps=1.5, **tiny)
