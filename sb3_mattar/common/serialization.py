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
            return np.lib.format.read_array(f, allow_pickle=False)

    return join_arrays(plain, array)


# -- atomic files ---------------------------------------------------------------------------------
def with_suffix(path: str | pathlib.Path, suffix: str = ".zip") -> pathlib.Path:
    """``path`` with ``suffix`` appended when it has none (as SB3 does for ``save``)."""
    path = pathlib.Path(path)
    return path if path.suffix else path.with_suffix(suffix)


@contextlib.contextmanager
def atomic_path(path: str | pathlib.Path) -> Iterator[pathlib.Path]:
    """Yield a temporary path next to ``path``; when the block succeeds, the file replaces ``path`` at once.

    The temporary file is in the same folder (``os.replace`` is atomic within one file system)
    and is flushed to disk first, so ``path`` always holds either the old file or the complete
    new one, even if the process is killed mid-write. Temporary files of earlier, killed writes
    to the same path are removed.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    for stale in glob.glob(glob.escape(str(path.with_name(f".{path.name}.tmp-"))) + "*"):
        with contextlib.suppress(FileNotFoundError):
            os.unlink(stale)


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
