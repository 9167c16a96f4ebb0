"""The mpe2 that the ``mpe`` and ``tests`` extras install is one the MPE2Spread tasks support.

mpe2 1.2.0 renamed ``simple_spread_v3`` to ``simple_spread_v4``: an open range in the extras let a
fresh install pick a release the wrapper could not import. These tests run against whatever mpe2
the extras installed (they do not skip: the ``tests`` extra always installs mpe2).
"""

from __future__ import annotations

import configparser
import importlib.metadata
import sys
import types
from pathlib import Path

import gymnasium as gym
import pytest
from packaging.requirements import Requirement

from sb3_mattar.envs import mpe
from sb3_mattar.envs.mpe import SUPPORTED_MPE2, _import_simple_spread

SETUP_CFG = Path(__file__).resolve().parents[1] / "setup.cfg"


def _extra_requirements(extra: str) -> list[Requirement]:
    cfg = configparser.ConfigParser()
    cfg.read(SETUP_CFG)
    lines = cfg["options.extras_require"][extra].strip().splitlines()
    return [Requirement(line.strip()) for line in lines if line.strip()]


@pytest.mark.parametrize("extra", ["mpe", "tests"])
def test_extras_pin_the_supported_range(extra):
    (req,) = [r for r in _extra_requirements(extra) if r.name == "mpe2"]
    assert str(req.specifier) == str(Requirement(f"mpe2{SUPPORTED_MPE2}").specifier)


def test_installed_mpe2_is_supported_and_runs():
    installed = importlib.metadata.version("mpe2")
    assert Requirement(f"mpe2{SUPPORTED_MPE2}").specifier.contains(installed), installed
    module = _import_simple_spread()
    assert module.__name__ in {f"mpe2.{name}" for name in mpe._SPREAD_MODULES}
    env = gym.make("mattar/MPE2Spread-3-v0")
    obs, _ = env.reset(seed=0)
    assert obs["obs"].shape == (3, 14)
    for _ in range(25):
        *_, terminated, truncated, info = env.step(env.action_space.sample())
    assert (terminated, truncated) == (False, True) and "is_success" in info


def test_missing_mpe2_says_it_is_not_installed(monkeypatch):
    monkeypatch.setitem(sys.modules, "mpe2", None)  # `import mpe2` raises ImportError
    with pytest.raises(ImportError, match=r"mpe2 is not installed.*sb3_mattar\[mpe\]"):
        _import_simple_spread()


def test_unknown_mpe2_names_its_version_and_the_supported_range(monkeypatch):
    fake = types.ModuleType("mpe2")
    fake.__version__ = "9.0.0"
    fake.__path__ = []  # a package without simple_spread submodules
    monkeypatch.setitem(sys.modules, "mpe2", fake)
    for name in mpe._SPREAD_MODULES:
        monkeypatch.delitem(sys.modules, f"mpe2.{name}", raising=False)
    with pytest.raises(ImportError, match=r"installed mpe2 9\.0\.0 has none of simple_spread_v4, simple_spread_v3") as info:
        _import_simple_spread()
    assert SUPPORTED_MPE2 in str(info.value)
