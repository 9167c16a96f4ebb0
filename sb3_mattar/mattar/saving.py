"""How :meth:`MATTAR.save` stores this package's fields as plain data, and how :meth:`MATTAR.load` reads a
model file without unpickling anything.

SB3 stores a model's attributes as JSON and *pickles* (cloudpickle, base64 in the JSON) every value
that is not JSON: loading such a field runs whatever code the file's author put there. So:

- this package's fields are written as JSON: the task registry (layouts, z as lists of floats),
  the model layout (``EntityLayout.to_dict``), the adapted tasks' representations, the VecEnv class
  as ``"module:qualname"``, ``env_kwargs`` / ``explainer_kwargs`` with classes as names, the
  episode-info buffers as lists; the last observations are not saved at all;
- SB3's own non-JSON fields (``policy_class``, ``observation_space``, ``action_space``,
  ``lr_schedule``, and ``policy_kwargs`` / ``learning_rate`` when they hold classes or functions)
  are still written SB3's way, so SB3's generic tools can read the file, *plus* a plain twin under
  the ``"mattar"`` key. :meth:`MATTAR.load` rebuilds them from the twins (the policy class by alias
  or by name among already-imported ``PINPolicy`` subclasses, the spaces from their shapes and
  bounds, ``lr_schedule`` from ``learning_rate``) and hands them to SB3's loader as
  ``custom_objects``, so SB3 never unpickles them;
- any other pickled field (a crafted one, or a value this package cannot write plainly, like a
  ``learning_rate`` function) stops the load with an error that names it, unless the caller passes
  it in ``custom_objects`` or trusts the file (``allow_pickle=True``).

The network weights are ``.pth`` members read by ``torch.load(weights_only=True)``, torch's
restricted unpickler that only builds tensors and plain containers; a member it refuses stops the
load with :class:`UnsafeModelFileError` naming the member.

Classes named in a file (VecEnv class, optimizer and activation classes in ``policy_kwargs``) are
only looked up in modules that are already imported and must subclass the expected base
(:func:`~sb3_mattar.common.serialization.resolve_class`): a file cannot make the loader import a
module or call an arbitrary function.
"""

from __future__ import annotations

import json
import pathlib
import pickle
import zipfile
from collections import deque
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from stable_baselines3.common.vec_env import VecEnv

from sb3_mattar.common.layout import EntityLayout
from sb3_mattar.common.serialization import (
    class_path,
    from_plain,
    resolve_class,
    space_from_plain,
    space_to_plain,
    to_plain,
)
from sb3_mattar.mattar.task_registry import TaskInfo

if TYPE_CHECKING:
    from sb3_mattar.mattar.multitask import MultiTaskValueDecomposition as MATTAR

PLAIN_KEY = "mattar"
# the version of this package's plain-data layout in a model file; a file of another version is refused
SAVE_FORMAT = 2
# this package's fields that are not JSON values as attributes: saved through their plain forms
ENCODED_FIELDS = ("task_registry", "model_layout", "vec_env_cls", "env_kwargs", "explainer_kwargs")
# SB3 fields saved as lists instead of deques
EPISODE_INFO_FIELDS = ("ep_info_buffer", "ep_success_buffer")
# never saved: rebuilt when training starts
UNSAVED_FIELDS = ("_last_obs", "_last_episode_starts", "_last_original_obs")
_KWARG_CLASSES: tuple[type, ...] = (th.nn.Module, th.optim.Optimizer)


class UnsafeModelFileError(ValueError):
    """A model file holds pickled data that :meth:`MATTAR.load` will not unpickle."""


# -- saving ------------------------------------------------------------------------------------------
def encode_save_data(model: MATTAR, data: dict[str, Any]) -> dict[str, Any]:
    """SB3's ``data`` dict with this package's fields as plain data and the plain twins of SB3's pickled fields."""
    data = dict(data)
    for name in UNSAVED_FIELDS:
        data.pop(name, None)
    if "task_registry" in data:
        data["task_registry"] = {task_id: info.to_dict() for task_id, info in model.task_registry.items()}
    if "model_layout" in data:
        data["model_layout"] = None if model.model_layout is None else model.model_layout.to_dict()
    if "vec_env_cls" in data:
        data["vec_env_cls"] = None if model.vec_env_cls is None else class_path(model.vec_env_cls)
    for name in ("env_kwargs", "explainer_kwargs"):
        if name in data:
            data[name] = to_plain(data[name], name)
    for name in EPISODE_INFO_FIELDS:
        if data.get(name) is not None:
            data[name] = [_plain_info(item) for item in data[name]]
    twins: dict[str, Any] = {"format": SAVE_FORMAT}
    aliases = {cls: alias for alias, cls in model.policy_aliases.items()}
    twins["policy_class"] = aliases.get(model.policy_class) or class_path(model.policy_class)
    for name in ("observation_space", "action_space"):
        space = getattr(model, name, None)
        twins[name] = None if space is None else space_to_plain(space)
    twins["policy_kwargs"] = to_plain(model.policy_kwargs, "policy_kwargs")
    learning_rate = schedule_to_plain(model.learning_rate)
    if learning_rate is not None:
        twins["learning_rate"] = learning_rate
    data[PLAIN_KEY] = twins
    return data


# SB3's schedule classes (rl-zoo wraps a constant learning rate in ConstantSchedule): saved by their fields
_SCHEDULES = {
    "ConstantSchedule": ("val",),
    "LinearSchedule": ("start", "end", "end_fraction"),
    "FloatSchedule": ("value_schedule",),
}


def schedule_to_plain(value: Any) -> Any:
    """A number, or one of SB3's schedule classes as ``{"schedule": name, field: value}``; None for anything else
    (a function: it can only be pickled)."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    name = type(value).__name__
    if name in _SCHEDULES and type(value).__module__ == "stable_baselines3.common.utils":
        fields = {field: schedule_to_plain(getattr(value, field)) for field in _SCHEDULES[name]}
        if all(v is not None for v in fields.values()):
            return {"schedule": name, **fields}
    return None


def schedule_from_plain(data: Any, where: str) -> Any:
    """The inverse of :func:`schedule_to_plain`; a ValueError names ``where`` for anything else."""
    if isinstance(data, (int, float)) and not isinstance(data, bool):
        return float(data)
    if not isinstance(data, dict) or data.get("schedule") not in _SCHEDULES:
        raise ValueError(f"{where} must be a number or one of SB3's schedules {sorted(_SCHEDULES)}, got {data!r:.200}")
    from stable_baselines3.common import utils as sb3_utils

    fields = _SCHEDULES[data["schedule"]]
    if set(data) != {"schedule", *fields}:
        raise ValueError(f"{where}: {data['schedule']} needs the fields {list(fields)}, got {sorted(data)}")
    return getattr(sb3_utils, data["schedule"])(*(schedule_from_plain(data[f], where) for f in fields))


def _plain_info(item: Any) -> Any:
    if isinstance(item, dict):
        return {k: v.item() if isinstance(v, np.generic) else v for k, v in item.items()}
    return item.item() if isinstance(item, np.generic) else item


# -- loading -----------------------------------------------------------------------------------------
def read_raw_data(path: str | pathlib.Path | Any) -> dict[str, Any]:
    """The ``data`` JSON of an SB3 model zip, parsed as JSON only."""
    if isinstance(path, (str, pathlib.Path)):
        path = pathlib.Path(path)
        if not path.exists() and not path.suffix:
            path = path.with_suffix(".zip")
    try:
        with zipfile.ZipFile(path) as archive:
            if "data" not in archive.namelist():
                raise ValueError(f"{path} holds no 'data' member: it is not an SB3 model file")
            raw = json.loads(archive.read("data"))
    except zipfile.BadZipFile as e:
        raise ValueError(f"{path} is not a zip file (an SB3 model file is one)") from e
    finally:
        if hasattr(path, "seek"):
            path.seek(0)
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: 'data' is not a JSON object")
    return raw


def unsafe_weights_error(path: Any, error: Exception) -> UnsafeModelFileError:
    """The error for a model file whose ``.pth`` member ``torch.load(weights_only=True)`` refused (``error``):
    it names the member and what torch found, without torch's advice to unpickle the file."""
    member = "a .pth member"
    if isinstance(path, (str, pathlib.Path)) and not pathlib.Path(path).exists():
        path = pathlib.Path(f"{path}.zip")
    if hasattr(path, "seek"):
        path.seek(0)
    with zipfile.ZipFile(path) as archive:
        for name in (n for n in archive.namelist() if n.endswith(".pth")):
            try:
                with archive.open(name) as f:
                    th.load(f, map_location="cpu", weights_only=True)
            except pickle.UnpicklingError:
                member = repr(name)
                break
    # what torch found, without its paragraphs of advice (weights_only=False, allow-listing the global, the docs)
    found = ""
    for paragraph in str(error).split("\n\n"):
        paragraph = paragraph.replace("WeightsUnpickler error:", "").strip()
        if paragraph and "weights_only" not in paragraph and not paragraph.startswith("Check the documentation"):
            found = f" ({paragraph.split('. ')[0].rstrip('.')[:200]})"
            break
    return UnsafeModelFileError(
        f"{path}: {member} is not plain network weights: torch.load(weights_only=True) refused it{found}. MATTAR.save "
        "writes only tensors there, so the file is damaged or was altered, and it is not loaded. Use a copy of the "
        "model from a source you trust, or save the model again"
    )


def _is_pickle(value: Any) -> bool:
    return isinstance(value, dict) and ":serialized:" in value


def safe_load_arguments(
    cls: type[MATTAR],
    path: Any,
    custom_objects: dict[str, Any] | None,
    allow_pickle: bool,
    kwargs: dict[str, Any],
) -> dict[str, Any]:
    """``custom_objects`` for SB3's loader: every pickled field replaced by its rebuilt value.

    :raise UnsafeModelFileError: if a pickled field cannot be rebuilt, the caller did not pass it
        and ``allow_pickle`` is False.
    """
    raw = read_raw_data(path)
    user = dict(custom_objects or {})
    rebuilt: dict[str, Any] = {}
    twins = raw.get(PLAIN_KEY)
    if isinstance(twins, dict):
        if twins.get("format") != SAVE_FORMAT:
            raise ValueError(f"{path}: model format {twins.get('format')!r}, this sb3_mattar reads {SAVE_FORMAT}")
        rebuilt[PLAIN_KEY] = None
        rebuilt.update(_decode_twins(cls, twins, raw, path))
        rebuilt.update(_decode_fields(raw, path))
    elif not allow_pickle:
        pickled = sorted(k for k, v in raw.items() if _is_pickle(v))
        raise UnsafeModelFileError(
            f"{path} was saved by an earlier version of sb3_mattar, which pickled these fields: {pickled}. Loading "
            "them would unpickle the file, which can run arbitrary code. If you trust the file, load it with "
            "MATTAR.load(path, allow_pickle=True) and save it again: the current format needs no unpickling"
        )
    substitutes = dict(rebuilt)
    # a pickled field the caller gives as a keyword argument is replaced before SB3 could unpickle it
    substitutes.update({k: v for k, v in kwargs.items() if _is_pickle(raw.get(k)) and k not in rebuilt})
    substitutes.update(user)
    unsafe = [k for k, v in raw.items() if _is_pickle(v) and k not in substitutes]
    if unsafe and not allow_pickle:
        found = {k: raw[k].get(":type:", "?") for k in unsafe}
        raise UnsafeModelFileError(
            f"{path} holds pickled fields {found}, which MATTAR.load does not unpickle (that can run arbitrary code). "
            "Pass their values, e.g. MATTAR.load(path, custom_objects={'learning_rate': 5e-4}), or, if you trust "
            "the file, allow_pickle=True"
        )
    return substitutes


def _decode_twins(cls: type[MATTAR], twins: dict[str, Any], raw: dict[str, Any], path: Any) -> dict[str, Any]:
    from sb3_mattar.mattar.policies import PINPolicy

    out: dict[str, Any] = {}
    name = twins.get("policy_class")
    if name in cls.policy_aliases:
        out["policy_class"] = cls.policy_aliases[name]
    else:
        out["policy_class"] = resolve_class(str(name), (PINPolicy,), f"{path}: policy_class")
    for key in ("observation_space", "action_space"):
        if twins.get(key) is not None:
            out[key] = space_from_plain(twins[key], f"{path}: {key}")
    out["policy_kwargs"] = from_plain(twins.get("policy_kwargs", {}), f"{path}: policy_kwargs", _KWARG_CLASSES)
    if not isinstance(out["policy_kwargs"], dict):
        raise ValueError(f"{path}: policy_kwargs must be a dict, got {type(out['policy_kwargs']).__name__}")
    if "learning_rate" in twins:
        out["learning_rate"] = schedule_from_plain(twins["learning_rate"], f"{path}: learning_rate")
    # rebuilt from learning_rate by _setup_model
    out["lr_schedule"] = None
    return {k: v for k, v in out.items() if k in raw}


def _decode_fields(raw: dict[str, Any], path: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in ENCODED_FIELDS + EPISODE_INFO_FIELDS + ("task_representations", "repr_loss"):
        if name in raw and _is_pickle(raw[name]):
            raise UnsafeModelFileError(
                f"{path}: field {name!r} holds a pickle; this package saves it as plain data, so the file was altered "
                "and is not loaded"
            )
    where = f"{path}: task_registry"
    registry = raw.get("task_registry", {})
    if not isinstance(registry, dict):
        raise ValueError(f"{where} must be a JSON object, got {type(registry).__name__}")
    out["task_registry"] = {str(k): TaskInfo.from_dict(v, f"{where}[{k!r}]") for k, v in registry.items()}
    layout = raw.get("model_layout")
    out["model_layout"] = None if layout is None else _layout(layout, f"{path}: model_layout")
    vec_env_cls = raw.get("vec_env_cls")
    out["vec_env_cls"] = None if vec_env_cls is None else resolve_class(str(vec_env_cls), (VecEnv,), f"{path}: vec_env_cls")
    out["env_kwargs"] = from_plain(raw.get("env_kwargs"), f"{path}: env_kwargs")
    out["explainer_kwargs"] = from_plain(raw.get("explainer_kwargs", {}), f"{path}: explainer_kwargs", _KWARG_CLASSES)
    for name in ("env_kwargs", "explainer_kwargs"):
        if out[name] is not None and not isinstance(out[name], dict):
            raise ValueError(f"{path}: {name} must be a dict or null, got {type(out[name]).__name__}")
    for name in EPISODE_INFO_FIELDS:
        items = raw.get(name)
        if items is not None:
            if not isinstance(items, list):
                raise ValueError(f"{path}: {name} must be a list, got {type(items).__name__}")
            window = raw.get("_stats_window_size", 100)
            out[name] = deque(items, maxlen=window if isinstance(window, int) and window > 0 else None)
    return {k: v for k, v in out.items() if k in raw}


def _layout(data: Any, where: str) -> EntityLayout:
    if not isinstance(data, dict):
        raise ValueError(f"{where} must be a JSON object, got {type(data).__name__}")
    try:
        return EntityLayout.from_dict(data)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where} is not a valid entity layout: {e}") from e
