"""Loading model, buffer and checkpoint files never unpickles: a crafted file cannot run code."""

from __future__ import annotations

import base64
import io
import json
import os
import pickle
import zipfile

import cloudpickle
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_mattar import MATTAR
from sb3_mattar.mattar.checkpoint import CheckpointError
from sb3_mattar.mattar.saving import UnsafeModelFileError
from tests._settings import FAST

TASK = "mattar/Spread-2-v0"


class Payload:
    """Unpickling this runs ``touch <marker>``."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def pickled(marker) -> dict:
    return {":type:": "<class 'dict'>", ":serialized:": base64.b64encode(cloudpickle.dumps(Payload(str(marker)))).decode()}


def rewrite_data(src, dst, **changes) -> None:
    """Copy a model zip, with some fields of its ``data`` JSON replaced (None: removed)."""
    with zipfile.ZipFile(src) as a, zipfile.ZipFile(dst, "w") as b:
        for name in a.namelist():
            content = a.read(name)
            if name == "data":
                data = json.loads(content)
                for key, value in changes.items():
                    if value is None:
                        data.pop(key, None)
                    else:
                        data[key] = value
                content = json.dumps(data).encode()
            b.writestr(name, content)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    model = MATTAR("PINPolicy", TASK, **FAST)
    model.learn(150)
    path = tmp_path_factory.mktemp("m") / "model.zip"
    model.save(path)
    return model, path


def test_payload_runs_when_unpickled(tmp_path):
    # the control: the crafted value does run code when something unpickles it
    marker = tmp_path / "ran"
    cloudpickle.loads(base64.b64decode(pickled(marker)[":serialized:"]))
    assert marker.exists()


def test_saved_model_holds_no_pickle_of_ours(saved):
    _, path = saved
    data = json.loads(zipfile.ZipFile(path).read("data"))
    ours = ["task_registry", "model_layout", "task_representations", "vec_env_cls", "env_kwargs", "explainer_kwargs"]
    assert all(":serialized:" not in json.dumps(data[k]) for k in ours)
    # what is still pickled is SB3's, for SB3's own tools; each has a plain twin
    pickled_keys = sorted(k for k, v in data.items() if isinstance(v, dict) and ":serialized:" in v)
    assert pickled_keys == ["action_space", "lr_schedule", "observation_space", "policy_class"]
    assert {"policy_class", "observation_space", "action_space"} <= set(data["mattar"])


def test_pickled_package_field_is_refused(saved, tmp_path):
    _, path = saved
    marker, crafted = tmp_path / "ran", tmp_path / "crafted.zip"
    rewrite_data(path, crafted, task_registry=pickled(marker))
    with pytest.raises(UnsafeModelFileError, match="field 'task_registry' holds a pickle"):
        MATTAR.load(crafted)
    assert not marker.exists()


def rewrite_member(src, dst, member: str, content: bytes) -> None:
    """Copy a model zip with one member's bytes replaced."""
    with zipfile.ZipFile(src) as a, zipfile.ZipFile(dst, "w") as b:
        for name in a.namelist():
            b.writestr(name, content if name == member else a.read(name))


@pytest.mark.parametrize(
    ("member", "content", "found"),
    [
        ("policy.pth", b"not a torch file", r"\w"),
        ("policy.optimizer.pth", pickle.dumps(Payload("MARKER"), protocol=2), r"[^)]*GLOBAL posix.system"),
    ],
)
def test_weights_that_torch_refuses_give_our_error_without_advice_to_unpickle(saved, tmp_path, member, content, found):
    """torch's own error suggests weights_only=False, which would run a crafted file's code."""
    import traceback

    from sb3_mattar import UnsafeModelFileError as exported

    _, path = saved
    marker, crafted = tmp_path / "ran", tmp_path / "crafted.zip"
    rewrite_member(path, crafted, member, content.replace(b"MARKER", str(marker).encode()))
    with pytest.raises(exported, match=rf"{crafted}: '{member}' is not plain network weights: .*\({found}") as error:
        MATTAR.load(crafted)
    shown = "".join(traceback.format_exception(error.value))
    assert "weights_only=False" not in shown and "weights_only` set to `False" not in shown
    assert "trust" in str(error.value) and not marker.exists()
    # a file object names the same member
    with open(crafted, "rb") as file, pytest.raises(UnsafeModelFileError, match=f"'{member}' is not plain network weights"):
        MATTAR.load(file)


def test_pickled_sb3_fields_are_rebuilt_not_unpickled(saved, tmp_path):
    model, path = saved
    marker, crafted = tmp_path / "ran", tmp_path / "crafted.zip"
    payloads = {k: pickled(marker) for k in ("policy_class", "observation_space", "action_space", "lr_schedule")}
    rewrite_data(path, crafted, **payloads)
    loaded = MATTAR.load(crafted)
    assert not marker.exists()
    assert loaded.observation_space == model.observation_space and loaded.action_space == model.action_space
    assert loaded.lr_schedule(1.0) == model.lr_schedule(1.0)
    obs = model.get_task_env(TASK).reset()
    np.testing.assert_array_equal(
        model.predict(obs, deterministic=True, task_id=TASK)[0], loaded.predict(obs, deterministic=True, task_id=TASK)[0]
    )


def test_unknown_pickled_field_is_refused_unless_replaced_or_trusted(saved, tmp_path):
    _, path = saved
    marker, crafted = tmp_path / "ran", tmp_path / "crafted.zip"
    rewrite_data(path, crafted, evil=pickled(marker))
    with pytest.raises(UnsafeModelFileError, match=r"pickled fields \{'evil'.*custom_objects"):
        MATTAR.load(crafted)
    assert not marker.exists()
    MATTAR.load(crafted, custom_objects={"evil": None})
    assert not marker.exists()
    MATTAR.load(crafted, allow_pickle=True)  # the caller trusts the file: SB3 unpickles it
    assert marker.exists()


def test_crafted_class_names_are_not_resolved(saved, tmp_path):
    _, path = saved
    crafted = tmp_path / "crafted.zip"
    rewrite_data(path, crafted, vec_env_cls="os:system")
    with pytest.raises(ValueError, match="vec_env_cls: cannot use class 'os:system'.*not a VecEnv subclass"):
        MATTAR.load(crafted)
    data = json.loads(zipfile.ZipFile(path).read("data"))
    twins = dict(data["mattar"], policy_class="subprocess:Popen")
    rewrite_data(path, crafted, mattar=twins)
    with pytest.raises(ValueError, match="policy_class: cannot use class 'subprocess:Popen'"):
        MATTAR.load(crafted)
    twins = dict(data["mattar"], policy_kwargs={"optimizer_class": {"__class__": "not_imported_module:Thing"}})
    rewrite_data(path, crafted, mattar=twins)
    with pytest.raises(ValueError, match="its module is not imported"):
        MATTAR.load(crafted)


def test_legacy_pickled_file_gives_a_clear_error(saved, tmp_path):
    model, _ = saved
    legacy = tmp_path / "legacy.zip"
    BaseAlgorithm.save(model, legacy)  # SB3's own save: what sb3_mattar wrote before the plain format
    with pytest.raises(UnsafeModelFileError, match="earlier version of sb3_mattar.*allow_pickle=True"):
        MATTAR.load(legacy)
    loaded = MATTAR.load(legacy, allow_pickle=True)
    assert loaded.task_ids == model.task_ids
    loaded.save(tmp_path / "converted.zip")
    assert MATTAR.load(tmp_path / "converted.zip").task_ids == model.task_ids


def test_class_valued_kwargs_round_trip_by_name(tmp_path):
    model = MATTAR(
        "PINPolicy",
        TASK,
        vec_env_cls=DummyVecEnv,
        policy_kwargs={"optimizer_class": th.optim.RMSprop, "optimizer_kwargs": {"alpha": 0.99, "eps": 1e-5}},
        use_task_rep=False,
        **{k: v for k, v in FAST.items() if not k.startswith("repr")},
    )
    model.save(tmp_path / "m.zip")
    data = json.loads(zipfile.ZipFile(tmp_path / "m.zip").read("data"))
    assert data["vec_env_cls"] == "stable_baselines3.common.vec_env.dummy_vec_env:DummyVecEnv"
    loaded = MATTAR.load(tmp_path / "m.zip")
    assert loaded.vec_env_cls is DummyVecEnv
    assert isinstance(loaded.policy.optimizer, th.optim.RMSprop)
    assert loaded.policy_kwargs["optimizer_kwargs"] == {"alpha": 0.99, "eps": 1e-5}


def test_function_learning_rate_needs_custom_objects(tmp_path):
    model = MATTAR("PINPolicy", TASK, learning_rate=lambda progress: 1e-3 * progress, use_task_rep=False, **FAST)
    model.save(tmp_path / "m.zip")
    with pytest.raises(UnsafeModelFileError, match="learning_rate"):
        MATTAR.load(tmp_path / "m.zip")
    assert MATTAR.load(tmp_path / "m.zip", custom_objects={"learning_rate": 5e-4}).learning_rate == 5e-4


# -- buffers and checkpoints ---------------------------------------------------------------------
def test_pickled_replay_buffer_is_refused(saved, tmp_path):
    model, _ = saved
    marker, path = tmp_path / "ran", tmp_path / "buffers.pkl"
    path.write_bytes(pickle.dumps(Payload(str(marker))))
    with pytest.raises(CheckpointError, match="not a MATTAR buffer archive.*pickles"):
        model.load_replay_buffer(path)
    assert not marker.exists()


def test_object_array_in_buffer_is_refused(saved, tmp_path):
    model, _ = saved
    marker, good, crafted = tmp_path / "ran", tmp_path / "good.zip", tmp_path / "crafted.zip"
    model.save_replay_buffer(good)
    evil = io.BytesIO()
    np.save(evil, np.array([Payload(str(marker))], dtype=object), allow_pickle=True)
    with zipfile.ZipFile(good) as a, zipfile.ZipFile(crafted, "w") as b:
        for name in a.namelist():
            b.writestr(name, evil.getvalue() if name == "buffers/0.npy" else a.read(name))
    with pytest.raises(ValueError, match="allow_pickle"):
        model.load_replay_buffer(crafted)
    assert not marker.exists()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"pos": 999}, r"position 999 is outside \[0, 50\)"),
        ({"pos": -1}, r"position -1 is outside \[0, 50\)"),
        ({"full": "yes"}, "'full' must be a bool"),
        ({"episode_limit": 7}, "episodes of up to 7 steps"),
    ],
)
def test_buffer_metadata_is_checked(saved, tmp_path, change, message):
    model, _ = saved
    good, crafted = tmp_path / "good.zip", tmp_path / "crafted.zip"
    model.save_replay_buffer(good)
    with zipfile.ZipFile(good) as a, zipfile.ZipFile(crafted, "w") as b:
        for name in a.namelist():
            content = a.read(name)
            if name == "buffers.json":
                meta = json.loads(content)
                meta["tasks"][0]["buffer"].update(change)
                content = json.dumps(meta).encode()
            b.writestr(name, content)
    buffer = model.get_task_buffer(TASK)
    before = {k: v.copy() for k, v in buffer.data.items()}, buffer.pos
    with pytest.raises(CheckpointError, match=message):
        model.load_replay_buffer(crafted)
    assert buffer.pos == before[1] and all(np.array_equal(before[0][k], buffer.data[k]) for k in before[0])


def test_buffer_with_nan_is_refused(saved, tmp_path):
    model, _ = saved
    good, crafted = tmp_path / "good.zip", tmp_path / "crafted.zip"
    model.save_replay_buffer(good)
    with zipfile.ZipFile(good) as archive:
        meta = json.loads(archive.read("buffers.json"))
        index = meta["tasks"][0]["buffer"]["data"]["reward"]["__array__"]
        reward = np.load(io.BytesIO(archive.read(f"buffers/{index}.npy")))
    reward[0, 0] = np.nan
    out = io.BytesIO()
    np.save(out, reward)
    with zipfile.ZipFile(good) as a, zipfile.ZipFile(crafted, "w") as b:
        for name in a.namelist():
            b.writestr(name, out.getvalue() if name == f"buffers/{index}.npy" else a.read(name))
    with pytest.raises(CheckpointError, match="reward holds NaN"):
        model.load_replay_buffer(crafted)


def test_buffer_into_a_smaller_buffer_keeps_the_latest_episodes(saved, tmp_path):
    model, _ = saved
    model.save_replay_buffer(tmp_path / "b.zip")
    small = MATTAR("PINPolicy", TASK, **{**FAST, "buffer_size": 5})
    small.load_replay_buffer(tmp_path / "b.zip")
    src, dst = model.get_task_buffer(TASK), small.get_task_buffer(TASK)
    newest = [(src.pos - 5 + i) % src.buffer_size for i in range(5)]
    assert dst.full and dst.pos == 0
    np.testing.assert_array_equal(dst.data["obs"], src.data["obs"][newest])


def test_sb3_schedules_round_trip_without_pickle(tmp_path):
    # rl-zoo wraps a constant learning rate in SB3's ConstantSchedule: such a file loads without allow_pickle
    from stable_baselines3.common.utils import ConstantSchedule, LinearSchedule

    for lr in (ConstantSchedule(5e-4), LinearSchedule(1e-3, 1e-4, 0.5)):
        model = MATTAR("PINPolicy", "mattar/Spread-2-v0", learning_rate=lr, use_task_rep=False, n_envs=2, buffer_size=32)
        model.save(tmp_path / "lr.zip")
        loaded = MATTAR.load(tmp_path / "lr.zip")
        assert type(loaded.learning_rate) is type(lr)
        assert [loaded.lr_schedule(p) for p in (1.0, 0.5, 0.0)] == [lr(p) for p in (1.0, 0.5, 0.0)]
