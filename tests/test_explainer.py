"""Tests of the representation explainer: data collection, forward-model loss, phase-1 training, inference."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_mattar.common.layout import EntityGroup, LayoutError
from sb3_mattar.common.utils import torch_threads
from sb3_mattar.mattar.explainer import RepresentationExplainer, _Attention, _tokens, prediction_error
from sb3_mattar.mattar.phase1 import ExplainerHistory, stack_batches, train_explainer
from sb3_mattar.mattar.task_rep import TaskRepresentation, orthonormal_representations
from sb3_mattar.mattar.transfer import fit_task_weights
from sb3_mattar.mattar.transitions import TransitionData, collect_random_transitions, sample_masked_actions
from tests._explainer_mocks import MockTargets


@pytest.fixture(autouse=True)
def one_thread():
    # two intra-op threads on a busy 2-core machine spin against each other (10x slower here)
    with torch_threads(1):
        yield


def _targets_data(n_agents: int = 3, n_steps: int = 400, seed: int = 0) -> TransitionData:
    vec_env = DummyVecEnv([lambda: MockTargets(n_agents=n_agents) for _ in range(4)])
    return collect_random_transitions(vec_env, n_steps, seed=seed, task_id=f"targets-{n_agents}")


# -- data ---------------------------------------------------------------------------------------------
def test_sample_masked_actions_uniform_over_available():
    rng = np.random.default_rng(0)
    mask = np.zeros((20000, 6), dtype=np.int8)
    mask[:, [1, 3, 4]] = 1
    mask[:10, :] = 0  # rows without an available action fall back to action 0
    actions = sample_masked_actions(mask, rng)
    counts = np.bincount(actions[10:], minlength=6) / len(actions[10:])
    assert set(np.unique(actions[10:])) == {1, 3, 4}
    np.testing.assert_allclose(counts[[1, 3, 4]], 1 / 3, atol=0.02)
    assert (actions[:10] == 0).all()


def test_collect_random_transitions_respects_masks_and_episode_ends():
    data = _targets_data(n_steps=403)  # not a multiple of n_envs
    lay = data.layout
    assert len(data) == 403 and data.task_id == "targets-3"
    assert data.obs.shape == (403, lay.n_agents, lay.obs_dim) and data.state.shape == (403, lay.state_dim)
    chosen = np.take_along_axis(data.action_mask, data.actions[..., None], axis=-1)[..., 0]
    assert (chosen == 1).all(), "a random action was not available"
    # within an episode next_obs is the following row's obs (4 envs interleaved); at an episode end it is
    # the terminal observation, which is not the following reset observation
    n_envs = 4
    same = np.all(data.next_obs[:-n_envs] == data.obs[n_envs:], axis=(1, 2))
    t_next = data.state[n_envs:, -1]  # state_global holds t / 8: 0 right after a reset
    assert same[t_next > 0].all()
    ends = t_next == 0
    assert ends.any() and not same[ends].any()


def test_collect_real_team_env_and_seed():
    from sb3_mattar.common.vec_env import make_team_vec_env

    a = collect_random_transitions(make_team_vec_env("mattar/Spread-3-v0", n_envs=4), 300, seed=3)
    b = collect_random_transitions(make_team_vec_env("mattar/Spread-3-v0", n_envs=4), 300, seed=3)
    assert a.task_id == "mattar/Spread-3-v0" and a.layout.n_agents == 3
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.actions, b.actions)


def test_transition_data_validation_and_save(tmp_path):
    data = _targets_data(n_steps=40)
    with pytest.raises(ValueError, match="next_state has shape"):
        TransitionData(**{**_fields(data), "next_state": data.next_state[:, :-1]})
    with pytest.raises(ValueError, match="actions must lie in"):
        TransitionData(**{**_fields(data), "actions": data.actions + 10})
    with pytest.raises(TypeError, match="EntityLayout"):
        TransitionData(**{**_fields(data), "layout": "spread"})
    with pytest.raises(TypeError, match="VecEnv"):
        collect_random_transitions(MockTargets(), 10)
    data.save(str(tmp_path / "d.npz"))
    loaded = TransitionData.load(str(tmp_path / "d.npz"))
    assert loaded.layout == data.layout and loaded.task_id == data.task_id
    np.testing.assert_array_equal(loaded.next_obs, data.next_obs)


def _fields(data: TransitionData) -> dict:
    return {f: getattr(data, f) for f in ("obs", "state", "actions", "next_obs", "next_state", "reward", "layout", "task_id")}


# -- model and loss -----------------------------------------------------------------------------------
def test_one_explainer_reads_every_team_size_and_rejects_other_widths():
    th.manual_seed(0)
    small, large = _targets_data(2, 64), _targets_data(5, 64)
    explainer = RepresentationExplainer(small.layout, task_rep_dim=8, embed_dim=16)
    z = orthonormal_representations(2, 8, seed=0)[0]
    for data in (small, large):
        batch = data.batch(np.arange(16))
        per_sample = explainer.loss(batch, z, reduce=False, layout=data.layout)
        assert per_sample.shape == (16,) and th.isfinite(per_sample).all()
        preds = explainer.predict(batch, data.layout, z)
        # calling the module gives its predictions (the loss is explainer.loss)
        called = explainer(batch, z, layout=data.layout)
        assert called.keys() == preds.keys() and all(th.equal(called[k], preds[k]) for k in preds)
        n = data.layout.n_agents
        assert preds["state:agent"].shape == (16, n, n, 2)
        assert preds["obs:enemy"].shape == (16, n, 2, 2)
        assert preds["own"].shape == (16, n, 3)  # own token + obs_global
        assert preds["reward"].shape == (16, n)
    lay3 = MockTargets(3).layout
    other = dataclasses.replace(lay3, obs_groups=(EntityGroup("ally", 2, 4), lay3.obs_groups[1]))
    with pytest.raises(LayoutError, match="'ally' has token width 4"):
        explainer.check_layout(other)


def test_loss_masks_dead_agents_and_absent_state_tokens():
    th.manual_seed(0)
    data = _targets_data(3, 400)
    explainer = RepresentationExplainer(data.layout, task_rep_dim=8, embed_dim=16)
    z = np.eye(8, dtype=np.float32)[0]
    batch = data.batch(np.arange(len(data)))
    dead = (batch["obs"].abs().sum(-1) == 0).any(-1)
    assert dead.any(), "the mock should produce dead agents"
    base = explainer.loss(batch, z, reduce=False)
    # the next observation of a dead agent is not a target
    changed = {**batch, "next_obs": batch["next_obs"].clone()}
    dead_rows = batch["obs"].abs().sum(-1) == 0
    changed["next_obs"][dead_rows] = 5.0
    th.testing.assert_close(explainer.loss(changed, z, reduce=False), base)
    # an absent state token (zero at t and t+1) is masked: its prediction error does not count
    preds = explainer.predict(batch, data.layout, z)
    enemies = batch["state"][:, 6:10].reshape(-1, 2, 2)
    next_enemies = batch["next_state"][:, 6:10].reshape(-1, 2, 2)
    absent = (enemies.abs().sum(-1) + next_enemies.abs().sum(-1)) == 0
    assert absent.any()
    assert (preds["state:enemy"][absent.unsqueeze(1).expand(-1, 3, -1)].abs() > 0).any(), "need nonzero predictions there"
    # a real target that differs does change the loss
    moved = {**batch, "next_state": batch["next_state"] + 1.0}
    some_alive = ~(batch["obs"].abs().sum(-1) == 0).all(-1)
    assert (explainer.loss(moved, z, reduce=False) > base)[some_alive].all()


def test_target_action_flags_the_targeted_token():
    th.manual_seed(0)
    data = _targets_data(3, 40)
    explainer = RepresentationExplainer(data.layout, task_rep_dim=8, embed_dim=16)
    batch = data.batch(np.arange(8))
    batch["actions"] = th.full_like(batch["actions"], 3)  # target enemy 1
    tokens = explainer._input_tokens(batch, data.layout)
    assert (tokens["obs:enemy"][..., 1, -1] == 1).all() and (tokens["obs:enemy"][..., 0, -1] == 0).all()
    assert (tokens["own"][..., -2:] == 0).all()  # no basic action one-hot for a target action


def test_task_batched_loss_equals_per_task_loss():
    th.manual_seed(0)
    a, b = _targets_data(3, 64, seed=0), _targets_data(3, 64, seed=1)
    explainer = RepresentationExplainer(a.layout, task_rep_dim=8, embed_dim=16)
    zs = orthonormal_representations(2, 8, seed=1)
    idx = np.arange(32)
    together = explainer.loss(stack_batches([a.batch(idx), b.batch(idx)]), zs, reduce=False)
    th.testing.assert_close(together[0], explainer.loss(a.batch(idx), zs[0], reduce=False))
    th.testing.assert_close(together[1], explainer.loss(b.batch(idx), zs[1], reduce=False))


def test_folded_attention_equals_the_plain_one():
    # keys and values folded into the query and the output: the same function and the same gradients
    th.manual_seed(0)
    attention = _Attention(16, 4)
    for layer in (attention.q, attention.k, attention.v):
        th.nn.init.normal_(layer.bias)  # the key bias must drop out of the softmax, the value bias pass through
    query = th.randn(5, 3, 16, requires_grad=True)
    tokens = th.randn(5, 3, 7, 16, requires_grad=True)
    outputs, grads = [], []
    for fold in (True, False):
        out = attention(query, tokens, fold=fold)
        weights = th.randn_like(out, generator=th.Generator().manual_seed(1))
        grads.append(th.autograd.grad((out * weights).sum(), [query, tokens, attention.q.weight, attention.v.weight]))
        outputs.append(out)
    th.testing.assert_close(outputs[0], outputs[1], rtol=1e-5, atol=1e-6)
    for folded, plain in zip(*grads, strict=True):
        th.testing.assert_close(folded, plain, rtol=1e-4, atol=1e-6)
    assert not th.allclose(outputs[0], attention(query, tokens[..., :3, :])), "the tokens must matter"


def test_loss_equals_the_plain_computation_from_predict():
    # the loss compares predicted changes with (target - current) formed outside the graph: the same value
    # as the paper's squared error of the absolute predictions, here where every token exists and every agent lives
    th.manual_seed(0)
    data = _targets_data(3, 64)
    explainer = RepresentationExplainer(data.layout, task_rep_dim=8, embed_dim=16)
    z = orthonormal_representations(1, 8, seed=2)[0]
    batch = {
        k: v + (1.0 if k in ("obs", "state", "next_obs", "next_state") else 0) for k, v in data.batch(np.arange(24)).items()
    }
    preds = explainer.predict(batch, data.layout, z)
    targets = _tokens(batch["next_obs"], batch["next_state"], data.layout)
    obs_types = [t for t in targets if t == "own" or t.startswith("obs:")]
    state_types = [t for t in targets if t.startswith("state:")]
    e_obs = sum((preds[t] - targets[t]).pow(2).sum(-1).reshape(24, 3, -1).sum(-1) for t in obs_types)
    e_obs = e_obs / sum(1 if t == "own" else targets[t].shape[-2] for t in obs_types)
    e_state = sum((preds[t] - targets[t]).pow(2).sum(-1).sum(-1) for t in state_types)
    e_state = e_state / sum(targets[t].shape[-2] for t in state_types)
    e_reward = (preds["reward"] - batch["reward"].unsqueeze(-1)).pow(2)
    plain = (e_state + 1.0 * e_obs + 10.0 * e_reward).mean(-1)
    th.testing.assert_close(explainer.loss(batch, z, reduce=False), plain, rtol=1e-5, atol=1e-6)


def test_own_state_flag_moves_only_each_agents_own_state_token():
    th.manual_seed(0)
    data = _targets_data(3, 16)
    explainer = RepresentationExplainer(data.layout, task_rep_dim=8, embed_dim=16)
    z = orthonormal_representations(1, 8, seed=0)[0]
    batch = data.batch(np.arange(16))
    with th.no_grad():
        before = explainer.predict(batch, data.layout, z)["state:agent"]  # [B, agent j, token k, w]
        explainer.own_state_flag.normal_()
        after = explainer.predict(batch, data.layout, z)["state:agent"]
    moved = (after - before).abs().sum(-1) > 0
    assert moved.any(dim=0).equal(th.eye(3, dtype=th.bool)), "the flag must reach token j of agent j, and nothing else"


def test_z_differs_and_gradient_reaches_mu():
    th.manual_seed(0)
    data = _targets_data(3, 64)
    explainer = RepresentationExplainer(data.layout, task_rep_dim=8, embed_dim=16)
    zs = th.as_tensor(orthonormal_representations(3, 8, seed=0))
    batch = data.batch(np.arange(32))
    assert not th.allclose(explainer.loss(batch, zs[0]), explainer.loss(batch, zs[1]))
    w = th.zeros(3, requires_grad=True)
    explainer.loss(batch, th.softmax(w, 0) @ zs).backward()
    assert w.grad is not None and w.grad.abs().sum() > 0


# -- training and inference ------------------------------------------------------------------------------
def test_train_explainer_learns_logs_and_is_deterministic(tmp_path):
    datasets = {"a": _targets_data(2, 400, seed=0), "b": _targets_data(4, 400, seed=1)}
    zs = dict(zip(datasets, orthonormal_representations(2, 8, seed=0), strict=True))
    curves = []
    for run in range(2):
        th.manual_seed(0)
        explainer = RepresentationExplainer(datasets["a"].layout, task_rep_dim=8, embed_dim=16)
        logger = Logger(str(tmp_path / f"run{run}"), output_formats=[])
        curves.append(
            train_explainer(explainer, datasets, zs, n_updates=60, batch_size=64, logger=logger, seed=0, log_interval=30)
        )
    assert curves[0] == curves[1], "training is not deterministic given the seeds"
    for k in datasets:
        assert len(curves[0][k]) == 60
        assert np.mean(curves[0][k][-10:]) < 0.5 * np.mean(curves[0][k][:5]), f"loss of {k} did not fall"
    with pytest.raises(KeyError, match="no task representation for source 'b'"):
        train_explainer(explainer, datasets, {"a": zs["a"]}, n_updates=1)
    with pytest.raises(ValueError, match="zs\\['a'\\] has shape"):
        train_explainer(explainer, datasets, {"a": np.zeros(3), "b": zs["b"]}, n_updates=1)


def test_early_stopping_on_a_converged_validation_loss(tmp_path):
    datasets = {"a": _targets_data(2, 400, seed=0), "b": _targets_data(4, 400, seed=1)}
    held_out = {"a": _targets_data(2, 200, seed=5), "b": _targets_data(4, 200, seed=6)}
    zs = dict(zip(datasets, orthonormal_representations(2, 8, seed=0), strict=True))
    runs = {}
    for name, patience, min_delta in (("never", None, 0.01), ("impatient", 1, 10.0)):
        th.manual_seed(0)
        explainer = RepresentationExplainer(datasets["a"].layout, task_rep_dim=8, embed_dim=16)
        logger = Logger(str(tmp_path / name), output_formats=[])
        runs[name] = train_explainer(
            explainer,
            datasets,
            zs,
            40,
            batch_size=32,
            seed=0,
            eval_data=held_out,
            eval_interval=10,
            patience=patience,
            min_delta=min_delta,
            logger=logger,
        )
    never, impatient = runs["never"], runs["impatient"]
    assert isinstance(never, ExplainerHistory) and dict(never) == never.train
    assert (never.n_updates, never.stopped_early) == (40, False)
    assert [update for update, _ in never.validation] == [10, 20, 30, 40]
    assert set(never.validation[0][1]) == {"a", "b"}
    # an improvement of 1000% is never seen: the second evaluation stops it
    assert (impatient.n_updates, impatient.stopped_early) == (20, True)
    assert impatient.train["a"] == never.train["a"][:20], "stopping must not change the updates done before it"
    assert never.best_validation is not None and never.best_validation[0] in (10, 20, 30, 40)
    with pytest.raises(ValueError, match="needs validation data"):
        train_explainer(explainer, datasets, zs, 5, patience=2)
    with pytest.raises(KeyError, match="no validation transitions for \\['b'\\]"):
        train_explainer(explainer, datasets, zs, 5, eval_data={"a": held_out["a"]})
    with pytest.raises(ValueError, match="n_updates must be an int >= 0"):
        train_explainer(explainer, datasets, zs, -1)
    with pytest.raises(ValueError, match="patience must be an int >= 1"):
        train_explainer(explainer, datasets, zs, 5, eval_data=held_out, patience=0)


def test_logger_receives_per_source_losses(tmp_path):
    datasets = {"a": _targets_data(2, 100, seed=0), "b": _targets_data(3, 100, seed=1)}
    zs = dict(zip(datasets, orthonormal_representations(2, 8, seed=0), strict=True))
    explainer = RepresentationExplainer(datasets["a"].layout, task_rep_dim=8, embed_dim=16)
    recorded = []

    class Recorder(Logger):
        def dump(self, step: int = 0) -> None:
            recorded.append((step, dict(self.name_to_value)))
            super().dump(step)

    train_explainer(explainer, datasets, zs, 4, batch_size=16, logger=Recorder(None, []), log_interval=2)
    assert [step for step, _ in recorded] == [2, 4]
    assert {"repr/loss_a", "repr/loss_b"} <= set(recorded[-1][1])


def test_infer_returns_convex_weights_and_source_errors():
    datasets = {"a": _targets_data(2, 200, seed=0), "b": _targets_data(4, 200, seed=1)}
    zs = dict(zip(datasets, orthonormal_representations(2, 8, seed=0), strict=True))
    th.manual_seed(0)
    explainer = RepresentationExplainer(datasets["a"].layout, task_rep_dim=8, embed_dim=16)
    before = [p.detach().clone() for p in explainer.parameters()]
    rep = fit_task_weights(explainer, _targets_data(3, 200, seed=2), zs, n_updates=20, source_data=datasets, seed=0)
    assert isinstance(rep, TaskRepresentation) and rep.task_id == "targets-3"
    assert set(rep.weights) == {"a", "b"} and abs(sum(rep.weights.values()) - 1) < 1e-5
    np.testing.assert_allclose(rep.z, sum(rep.weights[k] * zs[k] for k in zs), atol=1e-5)
    assert len(rep.loss_curve) == 20 and set(rep.source_errors) == {"a", "b"}
    assert rep.source_errors["a"] == pytest.approx(prediction_error(explainer, datasets["a"], rep.z, seed=0), rel=1e-5)
    assert all(th.equal(p, q) for p, q in zip(before, explainer.parameters(), strict=True)), "theta changed"
    assert all(p.requires_grad for p in explainer.parameters()), "theta left frozen"
    no_sources = fit_task_weights(explainer, datasets["a"], zs, n_updates=2)
    assert no_sources.source_errors == {}


def test_locality_term_charges_each_source_with_its_own_fit():
    zs = dict(zip("abc", orthonormal_representations(3, 8, seed=0), strict=True))
    th.manual_seed(0)
    new = _targets_data(3, 200, seed=2)
    explainer = RepresentationExplainer(new.layout, task_rep_dim=8, embed_dim=16)
    own_fit = {k: prediction_error(explainer, new, z, seed=0) for k, z in zs.items()}
    paper = fit_task_weights(explainer, new, zs, n_updates=1, lambda_loc=0.0, seed=0)
    local = fit_task_weights(explainer, new, zs, n_updates=1, lambda_loc=2.0, seed=0)
    # mu starts uniform: the first objective differs by lambda_loc times the mean own fit
    assert local.loss_curve[0] == pytest.approx(paper.loss_curve[0] + 2.0 * np.mean(list(own_fit.values())), rel=1e-5)
    # a dominant locality term moves the weight to the source that fits the data best on its own
    strong = fit_task_weights(explainer, new, zs, n_updates=100, lambda_h=0.0, lambda_loc=100.0, seed=0)
    assert strong.top(1)[0][0] == min(own_fit, key=own_fit.get) and strong.top(1)[0][1] > 0.6


# -- the Navigation case study (paper Section 3) -----------------------------------------------------
def _navigation_explainer(steps: int, updates: int, batch_size: int, seed: int = 0):
    from sb3_mattar.common.vec_env import make_team_vec_env

    ids = [f"mattar/Navigation-{k}-v0" for k in range(8)]
    data = {k: collect_random_transitions(make_team_vec_env(k, n_envs=8), steps, seed=8 * seed + i) for i, k in enumerate(ids)}
    zs = dict(zip(ids, orthonormal_representations(8, 32, seed=seed), strict=True))
    th.manual_seed(seed)
    explainer = RepresentationExplainer(data[ids[0]].layout)
    train_explainer(explainer, data, zs, n_updates=updates, batch_size=batch_size, seed=seed)
    return explainer, data, zs


def _unseen_rep(explainer, zs, k: int, steps: int, n_updates: int, source_data=None, **kwargs):
    from sb3_mattar.common.vec_env import make_team_vec_env

    new = collect_random_transitions(make_team_vec_env(f"mattar/Navigation-unseen-{k}-v0", n_envs=8), steps, seed=100 + k)
    # lambda_h=0.01 as in the case study: graded weights; 0.1 drives mu to (almost) one source on this task
    kwargs = {"lambda_h": 0.01, **kwargs}
    return fit_task_weights(explainer, new, zs, n_updates=n_updates, source_data=source_data, seed=0, **kwargs)


def _nearest_two(rep, k: int) -> bool:
    """Unseen goal k lies between source goals k (nearest) and k+1 (second nearest): mu's top two, >= 0.7 together."""
    top = rep.top(2)
    nearest = {f"mattar/Navigation-{k}-v0", f"mattar/Navigation-{(k + 1) % 8}-v0"}
    return {name for name, _ in top} == nearest and sum(w for _, w in top) >= 0.7


def _check_unseen_goal(explainer, data, zs, k: int, steps: int, n_updates: int):
    rep = _unseen_rep(explainer, zs, k, steps, n_updates, source_data=data)
    assert _nearest_two(rep, k), f"unseen goal {k}: mu {rep.weights}"
    nearest = {f"mattar/Navigation-{k}-v0", f"mattar/Navigation-{(k + 1) % 8}-v0"}
    # the two lowest errors are on the two nearest sources, up to a 5% tie for second place: with an
    # almost one-hot mu on an edge source (even k), its two neighbours are mirror images and tie
    errors = rep.source_errors
    first, second = sorted(errors, key=errors.get)[:2]
    other = (nearest - {first}).pop() if first in nearest else None
    assert other is not None and errors[other] <= 1.05 * errors[second], f"unseen goal {k}: source errors {errors}"
    return rep


@pytest.fixture(scope="module")
def small_navigation():
    with _one_thread():
        return _navigation_explainer(steps=8_000, updates=400, batch_size=128)


def _one_thread():
    return torch_threads(1)


def test_navigation_unseen_goal_weights_nearest_sources(small_navigation):
    explainer, data, zs = small_navigation
    _check_unseen_goal(explainer, data, zs, k=3, steps=8_000, n_updates=200)


@pytest.fixture(scope="module", params=[1, pytest.param(3, marks=pytest.mark.slow)])
def ci_navigation(request):
    with _one_thread():
        return _navigation_explainer(steps=4_000, updates=200, batch_size=128, seed=request.param)


def test_unseen_goals_weight_the_two_nearest_sources(ci_navigation):
    """The rule on all eight unseen goals, at a CI budget, for two phase-1 seeds (the second one slow).

    At this budget mu is often almost one-hot (0.99 on one of the two nearest sources), and then
    the runner-up is noise (0.00-0.01). So: on every goal the two nearest sources hold >= 0.7 of mu,
    and the strict rule (they are mu's top two) misses at most 2 goals of 8. Measured with 16-step
    episodes: the locality term meets the strict rule on 6/8 (seed 1) and 7/8 (seed 3) goals and the
    0.7 mass on 8/8 for both; the paper's objective (``lambda_loc=0``) on 5/8 and 4/8 (mass: 8/8, 7/8).
    """
    explainer, _, zs = ci_navigation
    kwargs = {"steps": 4_000, "n_updates": 150, "batch_size": 256, "eval_size": 2048}
    reps = {k: _unseen_rep(explainer, zs, k, **kwargs) for k in range(8)}
    for k, rep in reps.items():
        mass = rep.weights[f"mattar/Navigation-{k}-v0"] + rep.weights[f"mattar/Navigation-{(k + 1) % 8}-v0"]
        assert mass >= 0.7, f"unseen goal {k}: the two nearest sources hold {mass:.2f} of mu {rep.weights}"
    misses = {k: rep.top(2) for k, rep in reps.items() if not _nearest_two(rep, k)}
    assert len(misses) <= 2, f"the two nearest sources are not mu's top two for unseen goals {misses}"


def test_inferring_on_a_source_recovers_it(small_navigation):
    explainer, data, zs = small_navigation
    for source in ("mattar/Navigation-2-v0", "mattar/Navigation-5-v0"):
        rep = fit_task_weights(explainer, data[source], zs, n_updates=200, seed=0)
        assert rep.weights[source] >= 0.8, f"{source}: mu {rep.weights}"


@pytest.mark.slow
def test_navigation_case_study_full():
    with _one_thread():
        explainer, data, zs = _navigation_explainer(steps=20_000, updates=1000, batch_size=256)
    for k in (0, 3, 6):
        _check_unseen_goal(explainer, data, zs, k=k, steps=20_000, n_updates=300)
    for source in data:
        rep = fit_task_weights(explainer, data[source], zs, seed=0)
        assert rep.weights[source] >= 0.8, f"{source}: mu {rep.weights}"
