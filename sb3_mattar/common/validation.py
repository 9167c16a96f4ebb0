"""Checks of what enters the learner: non-finite data and losses, action masks, hyperparameters.

Every check raises before anything is stored or any parameter is updated, with a message that
names what is wrong, where (task, field, agent, step) and what is allowed. The fast paths are one
numpy reduction per array, so they cost nothing measurable next to a policy step.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np


class NonFiniteError(ValueError):
    """NaN or infinity in data entering the learner, or in a loss about to be back-propagated."""


# -- non-finite data -------------------------------------------------------------------------------
def all_finite(x: np.ndarray) -> bool:
    """True if no element is NaN or infinite (integer and bool arrays always are)."""
    x = np.asarray(x)
    return x.dtype.kind not in "fc" or bool(np.isfinite(x).all())


def first_bad(x: np.ndarray) -> tuple[tuple[int, ...], float]:
    """Index and value of the first NaN / infinite element of ``x``."""
    index = tuple(int(i) for i in np.argwhere(~np.isfinite(x))[0])
    return index, float(x[index])


def mask_values_ok(mask: np.ndarray) -> bool:
    """True if every action-mask value is 0 or 1."""
    mask = np.asarray(mask)
    if mask.dtype == bool:
        return True
    if mask.dtype.kind in "iu" and mask.dtype.itemsize == 1:
        # int8 -1 views as 255: one pass catches negative values and values above 1
        return mask.size == 0 or int(mask.view(np.uint8).max()) <= 1
    return bool(((mask == 0) | (mask == 1)).all())


def agent_name(agents: Sequence[str] | None, index: int) -> str:
    return repr(agents[index]) if agents is not None and index < len(agents) else str(index)


def check_mask(
    mask: np.ndarray, where: str, agents: Sequence[str] | None = None, batched: bool = True, exc: type = ValueError
) -> None:
    """Raise ``exc`` unless ``mask [..., n_agents, n_actions]`` holds only 0 / 1 and every agent has an action.

    An absent (dead) agent is given the no-op only, so a row without any available action is a
    bug of the env, not a state the policy could act in.

    :param where: e.g. ``"task 'x': action_mask"``.
    :param agents: agent names for the message (default: indices).
    :param batched: the leading axis is the env copy.
    """
    mask = np.asarray(mask)
    if not mask_values_ok(mask):
        index = tuple(int(i) for i in np.argwhere((mask != 0) & (mask != 1))[0])
        raise exc(
            f"{where} of agent {agent_name(agents, index[-2])}{_copy(index, batched)} holds {mask[index].item()!r} for action "
            f"{index[-1]}: action masks must be 0 (unavailable) or 1 (available)"
        )
    if mask.size and not mask.any(-1).all():
        index = tuple(int(i) for i in np.argwhere(~mask.any(-1))[0])
        raise exc(
            f"{where} of agent {agent_name(agents, index[-1])}{_copy(index, batched, 1)} has no available action: "
            "every agent needs at least one (an absent agent gets the no-op only)"
        )


def _copy(index: tuple[int, ...], batched: bool, tail: int = 2) -> str:
    return f" (env copy {index[0]})" if batched and len(index) > tail else ""


def check_finite_array(x: np.ndarray, where: str, agent_axis: int | None = None, agents: Sequence[str] | None = None) -> None:
    """Raise :class:`NonFiniteError` naming the first NaN / infinite element of ``x``."""
    if all_finite(x):
        return
    index, value = first_bad(x)
    who = f" of agent {agent_name(agents, index[agent_axis])}" if agent_axis is not None else ""
    raise NonFiniteError(f"{where}{who} is {value} (at index {index}): data must be finite")


def check_array(value: Any, where: str, shape: tuple[int, ...], kinds: str, exc: type = ValueError) -> np.ndarray:
    """``value`` if it is a numpy array of ``shape``, with a dtype of one of the ``kinds`` (numpy's
    ``dtype.kind`` letters: ``"f"`` float, ``"iu"`` integer, ``"b"`` bool) and finite values.

    :param where: the field, e.g. ``"task 'x': saved env state 't'"``.
    :raise exc: naming ``where`` and what was expected.
    """
    if not isinstance(value, np.ndarray):
        raise exc(f"{where} is a {type(value).__name__}, expected an array of shape {shape}")
    if value.shape != shape:
        raise exc(f"{where} has shape {value.shape}, expected {shape}")
    if value.dtype.kind not in kinds:
        names = " or ".join(_KIND_NAMES[k] for k in kinds)
        raise exc(f"{where} has dtype {value.dtype}, expected {names} values")
    if not all_finite(value):
        index, bad = first_bad(value)
        raise exc(f"{where} is {bad} at index {index}: values must be finite")
    return value


_KIND_NAMES = {"f": "float", "i": "integer", "u": "unsigned integer", "b": "bool"}


def check_recurrent_state(
    state: Any, where: str, shape: tuple[int, ...], hidden_dim: int, n_actions: int | None, exc: type = ValueError
) -> np.ndarray:
    """``state`` as a float32 array of ``shape`` if it is a recurrent state the agent network can have produced.

    The last axis holds the GRU state (``hidden_dim`` values) and, with the previous-action input
    (``n_actions`` not None), the previous action's code: 0 at an episode's start, else the action + 1.
    A GRU state starts at zeros and each step mixes it with a tanh output, so every value lies in
    [-1, 1]; a value outside (1e30, say) was not produced by the network and would be read as
    garbage, and a code outside ``[0, n_actions]`` would index past the action embedding.

    :param where: what the state is, e.g. ``"predict's state"``.
    :raise exc: naming ``where``, the expected shape and the values allowed.
    """
    width = f"{hidden_dim} GRU values" + ("" if n_actions is None else " then the previous action code")
    expected = f"shape {shape} ([..., agents, state_dim]: {width})"
    try:
        array = np.asarray(state) if isinstance(state, (np.ndarray, list, tuple)) else None
    except ValueError:  # a ragged list
        array = None
    if array is None or array.dtype.kind not in "fiu":
        raise exc(f"{where} is a {type(state).__name__}, expected a float array of {expected}")
    if array.shape != shape:
        raise exc(f"{where} has shape {array.shape}, expected {expected}")
    array = array.astype(np.float32, copy=True)
    if not all_finite(array):
        index, bad = first_bad(array)
        raise exc(f"{where} is {bad} at index {index}: a recurrent state is finite")
    gru = array[..., :hidden_dim]
    # float32 rounding of the GRU's convex combination can push a value past 1 by about one ulp (1e-7) a step;
    # 1e-3 leaves room for thousands of steps and still refuses anything the network cannot have produced
    if gru.size and np.abs(gru).max() > 1.0 + 1e-3:
        index = tuple(int(i) for i in np.unravel_index(np.abs(gru).argmax(), gru.shape))
        raise exc(f"{where} holds {float(gru[index]):g} at index {index}: GRU state values lie in [-1, 1]")
    if n_actions is not None:
        codes = array[..., hidden_dim]
        bad = (codes < 0) | (codes > n_actions) | (codes != np.round(codes))
        if bad.any():
            index = tuple(int(i) for i in np.argwhere(bad)[0])
            raise exc(
                f"{where} holds previous action code {float(codes[index]):g} at index {(*index, hidden_dim)}: "
                f"codes are whole numbers in [0, {n_actions}] (0 at an episode's start, else the action + 1)"
            )
    return array


def scalar_value(value: Any) -> float | None:
    """``value`` as a float if it is a real number (bools included) or a numpy array of one such number, else None."""
    if isinstance(value, (bool, int, float, np.bool_, np.integer, np.floating)):
        return float(value)
    if isinstance(value, np.ndarray) and value.size == 1 and value.dtype.kind in "biuf":
        return float(value.reshape(()))
    return None


def check_scalar(value: Any, where: str, exc: type = ValueError) -> float:
    """``value`` as a float (see :func:`scalar_value`); otherwise raise ``exc`` naming ``where`` and what was found."""
    x = scalar_value(value)
    if x is not None:
        return x
    if isinstance(value, np.ndarray):
        found = f"an array of shape {value.shape} and dtype {value.dtype}"
    elif isinstance(value, str):
        found = f"the string {value!r}"
    else:
        found = repr(value) if value is None else f"a {type(value).__name__}"
    raise exc(f"{where} is {found}: expected a real number (an int, a float, or a numpy array holding one number)")


def check_finite_loss(value: float, what: str, where: str) -> None:
    """Raise :class:`NonFiniteError` if a loss is NaN / infinite, before it is back-propagated."""
    if math.isfinite(value):
        return
    raise NonFiniteError(
        f"{what} is {value} {where}; the parameters were left as they were before this update. Common causes: a "
        "learning rate that is too large, rewards or observations of huge magnitude, a NaN hyperparameter"
    )


def episode_error(
    task: str,
    field: str,
    step: int,
    agent: str | None,
    value: Any,
    n_steps: int,
    env_copy: int | None = None,
) -> NonFiniteError:
    """The error for a non-finite value found in a finished episode.

    :param step: 1-based step of the episode that returned the value (0: the reset observation).
    """
    who = f" of agent {agent}" if agent is not None else ""
    if field == "reward":
        what = f"the reward of step {step}"
    elif step == 0:
        what = f"{field}{who} at reset"
    else:
        terminal = " (the terminal observation)" if step == n_steps else ""
        what = f"{field}{who} returned by step {step}{terminal}"
    copy = f", env copy {env_copy}" if env_copy is not None else ""
    return NonFiniteError(
        f"task {task!r}: {what} is {value} (episode of {n_steps} steps{copy}); the env must return finite "
        "observations, states and rewards. The episode was not stored and no parameter was updated"
    )


# -- hyperparameters and arguments -----------------------------------------------------------------
def _shown(value: Any) -> str:
    return repr(value) if isinstance(value, str) else str(value)


def check_int(value: Any, name: str, low: int | None = None, high: int | None = None, what: str = "") -> int:
    """``value`` as an int in ``[low, high]`` (either bound optional); bools and floats are refused.

    :param what: what the value counts, for the message (e.g. ``"episodes kept per task"``).
    :raise ValueError: naming ``name``, the allowed range and the value.
    """
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if ok and (low is None or value >= low) and (high is None or value <= high):
        return int(value)
    raise ValueError(f"{name} must be an int {_int_range(low, high)}{f' ({what})' if what else ''}, got {_shown(value)}")


def _int_range(low: int | None, high: int | None) -> str:
    if low is not None and high is not None:
        return f"in [{low}, {high}]"
    if low is not None:
        return f">= {low}"
    return f"<= {high}" if high is not None else ""


def check_number(
    value: Any,
    name: str,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
    allow_inf: bool = False,
    what: str = "",
) -> float:
    """``value`` as a float in the interval given by ``low`` / ``high`` (open ends with ``*_open``).

    NaN is always refused; infinity only with ``allow_inf`` (and if the interval reaches it).

    :raise ValueError: naming ``name``, the allowed range and the value.
    """
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    if ok:
        x = float(value)
        ok = not math.isnan(x) and (allow_inf or math.isfinite(x))
        ok = ok and (low is None or (x > low if low_open else x >= low))
        ok = ok and (high is None or (x < high if high_open else x <= high))
        if ok:
            return x
    raise ValueError(
        f"{name} must be {_number_range(low, high, low_open, high_open, allow_inf)}{f' ({what})' if what else ''}, "
        f"got {_shown(value)}"
    )


def _number_range(low: float | None, high: float | None, low_open: bool, high_open: bool, allow_inf: bool) -> str:
    if low is not None and high is not None:
        return f"a number in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    if low is not None:
        bound = f"a number {'>' if low_open else '>='} {low:g}"
        return bound + (" (inf allowed)" if allow_inf else "")
    if high is not None:
        return f"a number {'<' if high_open else '<='} {high:g}"
    return "a finite number"


def check_choice(value: Any, name: str, choices: Sequence[Any]) -> Any:
    """``value`` if it is one of ``choices``."""
    if isinstance(value, (str, bool, int, float, type(None))) and value in choices:
        return value
    raise ValueError(f"{name} must be one of {tuple(choices)}, got {_shown(value)}")


def check_bool(value: Any, name: str) -> bool:
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise ValueError(f"{name} must be True or False, got {_shown(value)}")


def check_optional_dict(value: Any, name: str) -> None:
    if value is not None and not isinstance(value, dict):
        raise ValueError(f"{name} must be a dict or None, got {type(value).__name__}")


def check_schedule_or_number(value: Any, name: str) -> None:
    """A learning rate: a number >= 0 (0 freezes the weights, as rl-zoo's ``enjoy`` loads models), or a schedule."""
    if not callable(value):
        check_number(value, name, low=0.0, what="or a schedule: a function of the remaining progress")
