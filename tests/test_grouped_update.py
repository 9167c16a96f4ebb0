"""Tasks that share a layout are updated as one stacked batch: the loss must equal the sum of per-task losses."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_mattar import MATTAR
from sb3_mattar.mattar.buffers import concat_batches
from sb3_mattar.mattar.multitask import MultiTaskValueDecomposition


def test_stacked_loss_equals_sum_of_task_losses():
    sources = ["mattar/Navigation-0-v0", "mattar/Navigation-3-v0", "mattar/Navigation-5-v0"]
    model = MATTAR(
        "PINPolicy",
        sources,
        n_envs=4,
        batch_size=4,
        buffer_size=40,
        use_task_rep=True,
        phase1_kwargs={"steps": 200, "updates": 2},
        seed=0,
    )
    # fill the buffers with epsilon-greedy episodes, without updates
    model.gradient_steps = 0.0
    model.learn(600)
    runners = list(model._runners.values())
    assert all(r.buffer.can_sample(4) for r in runners)
    rng = np.random.default_rng(1)
    batches = [r.buffer.sample(4, rng) for r in runners]
    # a shorter batch (as when a task's sampled episodes all ended early): time is padded with unfilled steps
    short = batches[1]
    cut = short.filled.shape[1] - 7
    # obs, state, avail have T+1 steps
    batches[1] = type(short)(*(x[:, : cut + 1] if k < 3 else x[:, :cut] for k, x in enumerate(short)))
    assert batches[1].obs.shape[1] == cut + 1 and batches[1].filled.shape[1] == cut
    layout = runners[0].info.layout
    with th.no_grad():
        separate = sum(model._td_loss(b, layout, model._group_z([r], 4))[0] for b, r in zip(batches, runners, strict=True))
        stacked, _ = model._td_loss(concat_batches(batches), layout, model._group_z(runners, 4), n_tasks=len(runners))
    assert th.allclose(stacked, separate, rtol=1e-5, atol=1e-6), (stacked, separate)
    # and z really differs per task inside the stacked batch
    z = model._group_z(runners, 4)
    assert not th.equal(z[0], z[4])


def test_batch_agents_caps_each_tasks_batch():
    """``batch_agents`` sizes a task's batch by its team size; the updates sample exactly those sizes."""
    sources = ["mattar/Spread-2-v0", "mattar/Spread-4-v0"]
    model = MultiTaskValueDecomposition(
        "PINPolicy", sources, n_envs=4, batch_size=6, batch_agents=12, buffer_size=40, use_task_rep=False, seed=0
    )
    assert [model.task_batch_size(t) for t in sources] == [6, 3]  # min(6, 12 // 2), min(6, 12 // 4)
    model.gradient_steps = 1e-9  # fill the buffers without updates
    model.learn(1200)
    sampled: list[tuple[str, int]] = []
    for task_id in sources:
        buffer = model.get_task_buffer(task_id)
        original = buffer.sample

        def spy(n, rng, _task=task_id, _sample=original):
            sampled.append((_task, n))
            return _sample(n, rng)

        buffer.sample = spy
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.train(1, task_ids=[sources[1]])
    model.train(1)
    assert sampled == [(sources[1], 3), (sources[0], 6), (sources[1], 3)]
    assert any(not th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))
    # without it, every task samples batch_size episodes
    model.batch_agents = None
    assert [model.task_batch_size(t) for t in sources] == [6, 6]


def test_batch_agents_is_validated():
    with pytest.raises(ValueError, match="batch_agents"):
        MultiTaskValueDecomposition("PINPolicy", ["mattar/Spread-2-v0"], batch_agents=0, n_envs=2)


def test_train_before_any_batch_does_nothing():
    """``train()`` before a buffer holds a batch changes nothing (it used to raise inside autograd)."""
    model = MultiTaskValueDecomposition(
        "PINPolicy", ["mattar/Spread-2-v0"], n_envs=2, batch_size=40, buffer_size=100, use_task_rep=False, seed=0
    )
    model.learn(200)  # a few episodes: fewer than a batch
    assert 0 < len(model.get_task_buffer("mattar/Spread-2-v0")) < 40
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.train(3)
    assert model._n_updates == 0
    assert all(th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))
