"""Names of version 0.1 keep working for one release, each with a DeprecationWarning that says where it went."""

from __future__ import annotations

import importlib
import json
import sys
import zipfile

import pytest
from _settings import FAST

from sb3_mattar import MATTAR

TASK = "mattar/Spread-2-v0"
NO_PHASE1 = {k: v for k, v in FAST.items() if k != "phase1_kwargs"}


def test_flat_phase1_and_transfer_names_go_into_their_groups():
    with pytest.warns(DeprecationWarning, match=r"repr_steps= is deprecated: pass phase1_kwargs=dict\(steps=...\)"):
        model = MATTAR("PINPolicy", TASK, repr_steps=321, lambda_loc=0.0, **NO_PHASE1)
    assert model.phase1_kwargs["steps"] == 321 and model.transfer_kwargs["lambda_loc"] == 0.0
    with pytest.warns(DeprecationWarning, match=r"MATTAR.repr_steps is deprecated: use MATTAR.phase1_kwargs\['steps'\]"):
        assert model.repr_steps == 321
    with pytest.warns(DeprecationWarning):
        model.lambda_h = 0.5
    assert model.transfer_kwargs["lambda_h"] == 0.5
    both = r"repr_steps= and phase1_kwargs\['steps'\] were both given"
    with pytest.raises(ValueError, match=both), pytest.warns(DeprecationWarning):
        MATTAR("PINPolicy", TASK, repr_steps=5, phase1_kwargs={"steps": 6}, **NO_PHASE1)
    with pytest.raises(TypeError, match="unexpected keyword argument 'repr_stepz'"):
        MATTAR("PINPolicy", TASK, repr_stepz=5, **NO_PHASE1)


def test_a_file_with_the_flat_names_loads_into_the_groups(tmp_path):
    model = MATTAR(
        "PINPolicy", TASK, phase1_kwargs={"steps": 222, "updates": 3}, transfer_kwargs={"lambda_h": 0.3}, **NO_PHASE1
    )
    path = tmp_path / "model.zip"
    model.save(path)
    # rewrite the saved data as version 0.1 wrote it: flat names, no groups
    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(members["data"])
    phase1, transfer = data.pop("phase1_kwargs"), data.pop("transfer_kwargs")
    data.update({"repr_steps": phase1["steps"], "repr_updates": phase1["updates"], "lambda_h": transfer["lambda_h"]})
    members["data"] = json.dumps(data).encode()
    old = tmp_path / "old.zip"
    with zipfile.ZipFile(old, "w") as archive:
        for name, content in members.items():
            archive.writestr(name, content)
    loaded = MATTAR.load(old)
    assert loaded.phase1_kwargs["steps"] == 222 and loaded.phase1_kwargs["updates"] == 3
    assert loaded.transfer_kwargs["lambda_h"] == 0.3 and "repr_steps" not in vars(loaded)


@pytest.mark.parametrize(
    ("old", "name", "new"),
    [
        ("sb3_mattar.mattar.explainer", "collect_random_transitions", "sb3_mattar.mattar.transitions"),
        ("sb3_mattar.mattar.explainer", "train_explainer", "sb3_mattar.mattar.phase1"),
        ("sb3_mattar.mattar.explainer", "infer_task_representation", "sb3_mattar.mattar.transfer"),
        ("sb3_mattar.common.utils", "make_task_vec_env", "sb3_mattar.common.tasks"),
        ("sb3_mattar.mattar.mattar", "TaskInfo", "sb3_mattar.mattar.task_registry"),
    ],
)
def test_moved_names_warn_and_are_the_same_objects(old, name, new):
    with pytest.warns(DeprecationWarning, match=f"{old}.{name} moved to {new}"):
        value = getattr(importlib.import_module(old), name)
    assert value is getattr(importlib.import_module(new), name)


def test_old_module_paths_still_import():
    from sb3_mattar.common.batched import BatchedTaskCore
    from sb3_mattar.envs.base import BatchedTaskCore as old

    assert old is BatchedTaskCore
    sys.modules.pop("sb3_mattar.mattar.representation", None)
    with pytest.warns(DeprecationWarning, match="sb3_mattar.mattar.representation is deprecated"):
        from sb3_mattar.mattar.representation import infer_task_representation
    import sb3_mattar

    assert infer_task_representation is sb3_mattar.infer_task_representation
