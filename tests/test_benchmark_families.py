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


def test_paper_profile_stores_smax_episodes_as_float16_and_a_flag_overrides_it():
    from sb3_mattar.benchmark.profiles import PROFILES
    from sb3_mattar.benchmark.suite import resolve_config

    paper = resolve_config("smax-marines", "paper", command="x")["model_kwargs"]
    assert paper["obs_dtype"] == "float16" and paper["gradient_steps"] == PROFILES["paper"].model_kwargs["gradient_steps"]
    assert "obs_dtype" not in resolve_config("spread", "paper", command="x")["model_kwargs"]
    assert "obs_dtype" not in resolve_config("smax-sz", "quick", command="x")["model_kwargs"]
    flag = resolve_config("smax-sz", "paper", command="x", model_kwargs={"obs_dtype": "float32"})
    assert flag["model_kwargs"]["obs_dtype"] == "float32"
