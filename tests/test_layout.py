import json

import numpy as np
import pytest
import torch as th

from sb3_mattar import EntityGroup, EntityLayout, LayoutError, TaskRepresentation, orthonormal_representations


def make_layout(n_agents: int = 3, n_landmarks: int = 3, landmark_width: int = 3) -> EntityLayout:
    return EntityLayout(
        n_agents=n_agents,
        own_width=2,
        obs_groups=(EntityGroup("ally", n_agents - 1, 3), EntityGroup("landmark", n_landmarks, landmark_width)),
        state_groups=(EntityGroup("agent", n_agents, 2), EntityGroup("landmark", n_landmarks, 2)),
        n_basic_actions=5,
        state_global=1,
    )


def test_sizes_and_split():
    layout = make_layout(4, 5)
    assert layout.obs_dim == 2 + 3 * 3 + 5 * 3
    assert layout.state_dim == 4 * 2 + 5 * 2 + 1
    assert layout.n_actions == 5
    obs = np.arange(2 * 4 * layout.obs_dim, dtype=np.float32).reshape(2, 4, layout.obs_dim)
    own, groups, glob = layout.split_obs(obs)
    assert own.shape == (2, 4, 2)
    assert groups["ally"].shape == (2, 4, 3, 3)
    assert groups["landmark"].shape == (2, 4, 5, 3)
    assert glob.shape == (2, 4, 0)
    # tokens are consecutive slices of the flat observation
    np.testing.assert_array_equal(groups["ally"][0, 0, 1], obs[0, 0, 5:8])
    np.testing.assert_array_equal(groups["landmark"][1, 3, 4], obs[1, 3, 23:26])
    state = th.arange(layout.state_dim, dtype=th.float32)
    sgroups, sglob = layout.split_state(state)
    assert sgroups["agent"].shape == (4, 2)
    assert th.equal(sgroups["landmark"][2], state[12:14])
    assert sglob.tolist() == [18.0]


def test_split_rejects_wrong_width():
    layout = make_layout()
    with pytest.raises(LayoutError, match="observation has width 7 but the entity layout declares 17"):
        layout.split_obs(np.zeros((3, 7)))


def test_target_group_counts_actions():
    layout = EntityLayout(
        n_agents=3,
        own_width=4,
        obs_groups=(EntityGroup("ally", 2, 5), EntityGroup("enemy", 4, 5)),
        state_groups=(EntityGroup("agent", 3, 4), EntityGroup("enemy", 4, 4)),
        n_basic_actions=6,
        target_group="enemy",
    )
    assert layout.n_targets == 4
    assert layout.n_actions == 10


def test_bad_layouts_are_rejected():
    with pytest.raises(LayoutError, match="target_group 'enemy' is not an observation group"):
        EntityLayout(3, 2, (EntityGroup("ally", 2, 3),), (EntityGroup("agent", 3, 2),), 5, target_group="enemy")
    with pytest.raises(LayoutError, match="state group 'agent' has 2 tokens but the task has 3 agents"):
        EntityLayout(3, 2, (), (EntityGroup("agent", 2, 2),), 5)
    with pytest.raises(LayoutError, match="duplicate group names"):
        EntityLayout(2, 2, (EntityGroup("a", 1, 1), EntityGroup("a", 1, 1)), (EntityGroup("agent", 2, 2),), 5)
    with pytest.raises(LayoutError, match="width >= 1"):
        EntityGroup("landmark", 3, 0)


def test_compatibility_counts_may_differ_widths_may_not():
    make_layout(2, 2).check_compatible(make_layout(9, 9))
    with pytest.raises(LayoutError, match="entity type 'landmark' has token width 4 in task but 3 in model"):
        make_layout(3, 3, landmark_width=4).check_compatible(make_layout(3, 3), "task", "model")


def test_layout_round_trips_through_json():
    layout = make_layout(7, 7)
    again = EntityLayout.from_dict(json.loads(json.dumps(layout.to_dict())))
    assert again == layout
    assert again.obs_groups[1] == EntityGroup("landmark", 7, 3)


def test_flat_layout():
    layout = EntityLayout.flat(n_agents=3, obs_dim=18, state_dim=54, n_actions=5)
    assert layout.obs_dim == 18 and layout.state_dim == 54 and layout.n_actions == 5
    assert layout.agent_state_group is None


@pytest.mark.parametrize("n_tasks,dim", [(1, 4), (4, 4), (8, 32)])
def test_orthonormal_representations(n_tasks, dim):
    z = orthonormal_representations(n_tasks, dim, seed=0)
    assert z.shape == (n_tasks, dim)
    np.testing.assert_allclose(z @ z.T, np.eye(n_tasks), atol=1e-5)
    np.testing.assert_array_equal(z, orthonormal_representations(n_tasks, dim, seed=0))
    assert not np.allclose(z, orthonormal_representations(n_tasks, dim, seed=1))


def test_more_sources_than_dimensions():
    with pytest.raises(ValueError, match="task_rep_dim=3 is smaller than the number of source tasks \\(4\\)"):
        orthonormal_representations(4, 3)


def test_task_representation_round_trip():
    rep = TaskRepresentation("mattar/Spread-5-v0", {"a": 0.7, "b": 0.3}, np.ones(4, np.float32), [1.0, 0.5], {"a": 0.1})
    again = TaskRepresentation.from_dict(json.loads(json.dumps(rep.to_dict())))
    assert again.weights == rep.weights and again.top(1) == [("a", 0.7)]
    np.testing.assert_array_equal(again.z, rep.z)
    assert "a: 0.70" in repr(again)
