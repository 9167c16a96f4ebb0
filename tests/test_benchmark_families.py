"""Every benchmark family names registered tasks (SMAX ids register without JAX)."""

import gymnasium as gym
import pytest

import sb3_mattar  # noqa: F401  (registers the ids)
from sb3_mattar.benchmark.profiles import FAMILIES


@pytest.mark.parametrize("name", sorted(FAMILIES))
def test_family_tasks_are_registered(name):
    family = FAMILIES[name]
    ids = [family.env_id(t) for t in (*family.sources, *family.unseen)]
    missing = [i for i in ids if i not in gym.registry]
    assert not missing, f"{name}: unregistered {missing}"
    assert not set(family.sources) & set(family.unseen), f"{name}: a task is both source and unseen"


def test_smax_families_follow_the_paper():
    assert FAMILIES["smax-marines"].sources == ("5m", "5m_vs_6m", "8m_vs_9m", "10m_vs_11m")
    assert FAMILIES["smax-sz"].sources == ("2s3z", "3s5z", "3s5z_vs_3s6z")
    assert "10m_vs_12m" in FAMILIES["smax-marines"].unseen and "1s8z" in FAMILIES["smax-sz"].unseen
