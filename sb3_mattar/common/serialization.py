"""Plain-data persistence: JSON plus numpy arrays in zip archives, atomic writes, random generator states.

Nothing here unpickles. Arrays are stored as ``.npy`` members written and read with
``allow_pickle=False`` (an object array is refused), everything else as JSON. A nested structure
of dicts, lists, numbers, strings and arrays is split into a JSON tree, in which every array is
replaced by ``{"__array__": i}``, and the list of arrays (:func:`split_arrays`,
:func:`join_arrays`).
"""

from __future__ import annotations

import contextlib
import glob
import json
import os
import pathlib
import random
import warnings
import zipfile
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import torch as th

ARRAY_KEY = "__array__"

# bit generators a saved state may name (the numpy defaults and the legacy Mersenne Twister)
_BIT_GENERATORS = ("PCG64", "PCG64DXSM", "Philox", "SFC64", "MT19937")


# -- JSON trees with arrays ----------------------------------------------------------------------
def split_arrays(tree: Any, arrays: list[np.ndarray], where: str = "value") -> Any:
    """``tree`` as plain JSON data, every numpy array (or tensor) moved to ``arrays``.

    :param tree: dicts with string keys, lists, tuples, None, bools, numbers, strings, numpy arrays and scalars, tensors.
    :param arrays: receives the arrays; the tree refers to them by index.
    :param where: name of ``tree`` in error messages.
    :raise TypeError: for anything else (this format never falls back to pickling).
    """
    if isinstance(tree, th.Tensor):
        tree = tree.detach().cpu().numpy()
    if isinstance(tree, np.ndarray):
        if tree.dtype.hasobject:
            raise TypeError(f"{where} is an object array: only numeric and bool arrays are saved")
        arrays.append(np.ascontiguousarray(tree))
        return {ARRAY_KEY: len(arrays) - 1}
    if isinstance(tree, np.generic):
        return tree.item()
    if tree is None or isinstance(tree, (bool, int, float, str)):
        return tree
    if isinstance(tree, dict):
        out = {}
        for key, value in tree.items():
            if not isinstance(key, str):
                raise TypeError(f"{where} has a key {key!r} of type {type(key).__name__}: keys must be strings")
            if key == ARRAY_KEY:
                raise TypeError(f"{where} uses the reserved key {ARRAY_KEY!r}")
            out[key] = split_arrays(value, arrays, f"{where}[{key!r}]")
        return out
    if isinstance(tree, (list, tuple)):
        return [split_arrays(value, arrays, f"{where}[{i}]") for i, value in enumerate(tree)]
    raise TypeError(f"{where} is a {type(tree).__name__}: only plain data (JSON values and numpy arrays) is saved")


def join_arrays(tree: Any, array: Callable[[int], np.ndarray]) -> Any:
    """The inverse of :func:`split_arrays`: ``array(i)`` gives the i-th array."""
    if isinstance(tree, dict):
        if set(tree) == {ARRAY_KEY}:
            return array(int(tree[ARRAY_KEY]))
        return {key: join_arrays(value, array) for key, value in tree.items()}
    if isinstance(tree, list):
        return [join_arrays(value, array) for value in tree]
    return tree


def write_tree(archive: zipfile.ZipFile, prefix: str, tree: Any) -> None:
    """Write ``tree`` into ``archive`` as ``<prefix>.json`` and ``<prefix>/<i>.npy`` members."""
    arrays: list[np.ndarray] = []
    plain = split_arrays(tree, arrays, where=prefix)
    archive.writestr(f"{prefix}.json", json.dumps(plain))
    for i, arr in enumerate(arrays):
        with archive.open(f"{prefix}/{i}.npy", "w", force_zip64=True) as f:
            np.lib.format.write_array(f, arr, allow_pickle=False)


def read_tree(archive: zipfile.ZipFile, prefix: str) -> Any:
    """Read what :func:`write_tree` wrote (arrays read with ``allow_pickle=False``)."""
    plain = json.loads(archive.read(f"{prefix}.json"))
    names = set(archive.namelist())

    def array(i: int) -> np.ndarray:
        name = f"{prefix}/{i}.npy"
        if name not in names:
            raise ValueError(f"the archive lacks {name!r}, which {prefix}.json refers to")
        with archive.open(name) as f:
            try:
                return np.lib.format.read_array(f, allow_pickle=False)
            except ValueError as e:  # an object array (a pickle inside), a bad header
                raise ValueError(f"{name} is not a plain numeric array: {e}") from e

    return join_arrays(plain, array)


# -- atomic files ---------------------------------------------------------------------------------
def with_suffix(path: str | pathlib.Path, suffix: str = ".zip") -> pathlib.Path:
    """``path`` with ``suffix`` appended when it has none (as SB3 does for ``save``)."""
    path = pathlib.Path(path)
    return path if path.suffix else path.with_suffix(suffix)


def model_save_path(path: str | pathlib.Path) -> pathlib.Path:
    """The file SB3's ``save_to_zip_file`` writes for ``path``: ``.zip`` appended when it has no suffix,
    ``_2`` appended (with a warning) while it names a folder."""
    path = with_suffix(path)
    while path.is_dir():
        warnings.warn(f"Path '{path}' is a folder. Will save instead to {path}_2", stacklevel=3)
        path = pathlib.Path(f"{path}_2")
    return path


def _temp_name(path: pathlib.Path, pid: int | str) -> pathlib.Path:
    return path.with_name(f".{path.name}.tmp-{pid}")


@contextlib.contextmanager
def atomic_path(path: str | pathlib.Path) -> Iterator[pathlib.Path]:
    """Yield a temporary path next to ``path``; when the block succeeds, the file replaces ``path`` at once.

    The temporary file is in the same folder (``os.replace`` is atomic within one file system)
    and is flushed to disk first, so ``path`` always holds either the old file or the complete
    new one, even if the process is killed mid-write. Temporary files that killed processes left
    next to ``path`` are removed first (:func:`remove_stale_temps`).
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(path)
    tmp = _temp_name(path, os.getpid())
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def remove_stale_temps(path: str | pathlib.Path) -> None:
    """Delete the temporary files (``.<name>.tmp-<pid>``) of :func:`atomic_path` writes to ``path`` whose
    process no longer runs: a process killed mid-write leaves one behind.

    A file whose process is alive (another writer, or an unrelated process that got the same
    id) is kept; files that cannot be deleted (a read-only folder) are left alone.
    """
    path = pathlib.Path(path)
    prefix = _temp_name(path, "")
    for name in glob.glob(glob.escape(str(prefix)) + "*"):
        pid = name[len(str(prefix)) :]
        if pid.isdigit() and not _process_alive(int(pid)):
            with contextlib.suppress(OSError):
                os.unlink(name)


def _process_alive(pid: int) -> bool:
    if os.name == "nt":  # os.kill(pid, 0) would send CTRL_C_EVENT there: keep every file
        return True
    try:
        os.kill(pid, 0)  # signal 0: only checks that the process exists
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    except OverflowError:  # not a process id at all
        return False
    return True


def is_zip(path: str | pathlib.Path) -> bool:
    with open(path, "rb") as f:
        return f.read(4) == b"PK\x03\x04"


# -- random generators ----------------------------------------------------------------------------
def generator_state(generator: np.random.Generator) -> dict[str, Any]:
    """The state of a numpy Generator as plain data."""
    return generator.bit_generator.state


def generator_from_state(state: dict[str, Any]) -> np.random.Generator:
    """A numpy Generator in the saved ``state`` (only numpy's own bit generators are accepted)."""
    name = state.get("bit_generator") if isinstance(state, dict) else None
    if name not in _BIT_GENERATORS:
        raise ValueError(f"unknown random bit generator {name!r} (expected one of {_BIT_GENERATORS})")
    bit_generator = getattr(np.random, name)()
    bit_generator.state = state
    return np.random.Generator(bit_generator)


def global_rng_states() -> dict[str, Any]:
    """Python's, numpy's global and torch's random states (CUDA's too when it is initialised)."""
    version, internal, gauss = random.getstate()
    name, keys, pos, has_gauss, cached = np.random.get_state()
    states: dict[str, Any] = {
        "python": [version, list(internal), gauss],
        "numpy": [name, keys, int(pos), int(has_gauss), float(cached)],
        "torch": th.get_rng_state().numpy(),
    }
    if th.cuda.is_available() and th.cuda.is_initialized():
        states["torch_cuda"] = [s.numpy() for s in th.cuda.get_rng_state_all()]
    return states


def set_global_rng_states(states: dict[str, Any]) -> None:
    """Restore what :func:`global_rng_states` returned (CUDA only when the device count matches)."""
    version, internal, gauss = states["python"]
    random.setstate((int(version), tuple(int(x) for x in internal), gauss))
    name, keys, pos, has_gauss, cached = states["numpy"]
    np.random.set_state((str(name), np.asarray(keys, dtype=np.uint32), int(pos), int(has_gauss), float(cached)))
    th.set_rng_state(th.as_tensor(np.asarray(states["torch"], dtype=np.uint8)))
    cuda = states.get("torch_cuda")
    if cuda and th.cuda.is_available() and len(cuda) == th.cuda.device_count():
        th.cuda.set_rng_state_all([th.as_tensor(np.asarray(s, dtype=np.uint8)) for s in cuda])


# -- keyword arguments with classes (policy_kwargs, ...) ------------------------------------------
CLASS_KEY = "__class__"
TUPLE_KEY = "__tuple__"


def class_path(cls: type) -> str:
    """``"module:qualname"`` of a class."""
    return f"{cls.__module__}:{cls.__qualname__}"


def resolve_class(path: str, bases: tuple[type, ...], where: str) -> type:
    """The class ``"module:qualname"`` names, if its module is already imported and it subclasses one of ``bases``.

    Nothing is imported (importing a module a file names could run code), and only classes of the
    expected kinds are returned, so a crafted file cannot name an arbitrary callable.
    """
    import sys

    module_name, _, qualname = str(path).partition(":")
    module = sys.modules.get(module_name)
    obj: Any = module
    for part in qualname.split(".") if module is not None and qualname else ():
        obj = getattr(obj, part, None)
    if not (isinstance(obj, type) and issubclass(obj, bases)):
        kinds = " or ".join(b.__name__ for b in bases)
        why = "its module is not imported" if module is None else f"it is not a {kinds} subclass"
        raise ValueError(
            f"{where}: cannot use class {path!r} ({why}); import it before loading, or pass the object in "
            "custom_objects / as a keyword argument"
        )
    return obj


def to_plain(value: Any, where: str) -> Any:
    """Keyword arguments as JSON: classes as ``{"__class__": "module:qualname"}``, tuples kept as tuples.

    :raise TypeError: for values that are not plain data or classes (instances, functions, ...).
    """
    if isinstance(value, type):
        return {CLASS_KEY: class_path(value)}
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, tuple):
        return {TUPLE_KEY: [to_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [to_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict) and all(isinstance(k, str) for k in value):
        if {CLASS_KEY, TUPLE_KEY} & set(value):
            raise TypeError(f"{where} uses a reserved key ({CLASS_KEY!r} or {TUPLE_KEY!r})")
        return {k: to_plain(v, f"{where}[{k!r}]") for k, v in value.items()}
    raise TypeError(f"{where} is a {type(value).__name__}, which is not plain data (JSON values, tuples, classes)")


def from_plain(value: Any, where: str, bases: tuple[type, ...] = ()) -> Any:
    """The inverse of :func:`to_plain`; classes must subclass one of ``bases`` (see :func:`resolve_class`)."""
    if isinstance(value, list):
        return [from_plain(v, f"{where}[{i}]", bases) for i, v in enumerate(value)]
    if isinstance(value, dict):
        if set(value) == {CLASS_KEY}:
            if not bases:
                raise ValueError(f"{where} names a class ({value[CLASS_KEY]!r}), which is not allowed here")
            return resolve_class(value[CLASS_KEY], bases, where)
        if set(value) == {TUPLE_KEY}:
            return tuple(from_plain(v, f"{where}[{i}]", bases) for i, v in enumerate(value[TUPLE_KEY]))
        if ":serialized:" in value:
            raise ValueError(f"{where} holds a pickle, which is never loaded here")
        return {k: from_plain(v, f"{where}[{k!r}]", bases) for k, v in value.items()}
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise ValueError(f"{where}: unexpected value of type {type(value).__name__}")


# -- gymnasium spaces ------------------------------------------------------------------------------
def space_to_plain(space: Any) -> dict[str, Any]:
    """A Box / Discrete / MultiDiscrete / MultiBinary / Dict space as JSON data."""
    from gymnasium import spaces

    if isinstance(space, spaces.Dict):
        return {"type": "Dict", "spaces": {k: space_to_plain(s) for k, s in space.spaces.items()}}
    if isinstance(space, spaces.Box):
        return {
            "type": "Box",
            "low": space.low.tolist(),
            "high": space.high.tolist(),
            "shape": list(space.shape),
            "dtype": str(space.dtype),
        }
    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, spaces.MultiDiscrete):
        return {"type": "MultiDiscrete", "nvec": space.nvec.tolist(), "dtype": str(space.dtype)}
    if isinstance(space, spaces.MultiBinary):
        return {"type": "MultiBinary", "n": np.asarray(space.n).tolist()}
    raise TypeError(f"cannot save a {type(space).__name__} space as plain data")


_SPACE_DTYPES = ("float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "bool")


def space_from_plain(data: Any, where: str = "space") -> Any:
    """The inverse of :func:`space_to_plain` (numeric dtypes only)."""
    from gymnasium import spaces

    if not isinstance(data, dict) or "type" not in data:
        raise ValueError(f"{where}: expected a saved space, got {type(data).__name__}")
    kind = data["type"]
    dtype = data.get("dtype", "int64")
    if dtype not in _SPACE_DTYPES:
        raise ValueError(f"{where}: dtype {dtype!r} is not one of {_SPACE_DTYPES}")
    if kind == "Dict":
        return spaces.Dict({str(k): space_from_plain(v, f"{where}[{k!r}]") for k, v in data["spaces"].items()})
    if kind == "Box":
        shape = tuple(int(x) for x in data["shape"])
        low, high = np.asarray(data["low"], dtype=dtype), np.asarray(data["high"], dtype=dtype)
        return spaces.Box(low.reshape(shape), high.reshape(shape), shape, np.dtype(dtype))
    if kind == "Discrete":
        return spaces.Discrete(int(data["n"]), start=int(data.get("start", 0)))
    if kind == "MultiDiscrete":
        return spaces.MultiDiscrete(np.asarray(data["nvec"], dtype=np.int64), dtype=np.dtype(dtype))
    if kind == "MultiBinary":
        n = data["n"]
        return spaces.MultiBinary([int(x) for x in n] if isinstance(n, list) else int(n))
    raise ValueError(f"{where}: unknown space type {kind!r}")
