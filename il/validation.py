"""Argument checks of the imitation-learning layer: one clear error, naming the argument, for every value a
function of :mod:`deconf.il` cannot use (the IL counterpart of :mod:`deconf.models.validation`).

Every check returns the value it accepted unchanged in meaning (an ``int`` for a count, the array itself for
data), so a call with valid arguments computes exactly what it computed before the check. Wrong types raise
``TypeError``, values out of range ``ValueError``; each message starts with the argument's name.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from deconf.models.validation import check_seed, to_numpy

__all__ = ["check_seed", "check_int", "check_number", "check_flag", "check_choice", "check_callable",
           "check_policy", "check_array", "check_columns", "check_actions", "check_hidden"]


def check_int(value: Any, name: str, *, minimum: int | None = None, allow_none: bool = False) -> int | None:
    """An integer (not a bool, not a float) of at least ``minimum``; None only with ``allow_none``."""
    if value is None and allow_none:
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        kind = "an integer" + (" or None" if allow_none else "")
        raise TypeError(f"{name} must be {kind}; got {value!r} ({type(value).__name__})")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be at least {minimum}; got {value!r}")
    return int(value)


def check_number(value: Any, name: str, *, minimum: float | None = None, strict: bool = False,
                 maximum: float | None = None, strict_max: bool = False) -> float:
    """A finite real number in ``[minimum, maximum]`` (open at an end whose ``strict``/``strict_max`` is set)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a number; got {value!r} ({type(value).__name__})")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite; got {value!r}")
    if minimum is not None and (v < minimum or (strict and v == minimum)):
        raise ValueError(f"{name} must be {'>' if strict else '>='} {minimum}; got {value!r}")
    if maximum is not None and (v > maximum or (strict_max and v == maximum)):
        raise ValueError(f"{name} must be {'<' if strict_max else '<='} {maximum}; got {value!r}")
    return v


def check_flag(value: Any, name: str) -> bool:
    """True or False (numpy booleans too); strings such as ``"yes"`` and numbers are refused."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False; got {value!r} ({type(value).__name__})")
    return bool(value)


def check_hidden(value: Any, name: str = "hidden") -> tuple[int, ...]:
    """Hidden layer widths: a sequence of positive integers, returned as a tuple of ints."""
    if isinstance(value, (str, bytes, int, np.integer)) or not hasattr(value, "__iter__"):
        raise TypeError(f"{name} must be a tuple of positive integers (layer widths); got {value!r}")
    for h in value:
        if isinstance(h, (bool, np.bool_)) or not isinstance(h, (int, np.integer)):
            raise TypeError(f"{name} must hold positive integers (layer widths); got {value!r}")
        if h < 1:
            raise ValueError(f"{name} must hold positive integers (layer widths); got {value!r}")
    return tuple(int(h) for h in value)


def check_choice(value: Any, name: str, choices: Sequence[str]) -> str:
    """One of ``choices``."""
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}; got {value!r}")
    return value


def check_callable(value: Any, name: str, *, allow_none: bool = False) -> Any:
    """A callable (e.g. ``make_env_fn``); None only with ``allow_none``."""
    if value is None and allow_none:
        return None
    if not callable(value):
        raise TypeError(f"{name} must be callable; got {type(value).__name__}")
    return value


def check_policy(policy: Any, name: str = "policy") -> Callable[[np.ndarray], Any]:
    """The action function of a policy: its ``predict`` if it has a callable one, else the policy if callable.

    ``predict`` comes first, so a :class:`~deconf.il.bc.BCPolicy` (a torch module, whose ``__call__`` takes
    tensors) is called on numpy observations through ``predict``.
    """
    predict = getattr(policy, "predict", None)
    if callable(predict):
        return predict
    if callable(policy):
        return policy
    raise TypeError(f"{name} must be callable (observations -> actions) or have a predict method; "
                    f"got {type(policy).__name__}")


def check_array(x: Any, name: str, *, ndim: int | tuple[int, ...] = 2, min_rows: int = 1, width: int | None = None,
                finite: bool = True, integer: bool = False) -> np.ndarray:
    """A numeric array (numpy, torch, xarray, nested lists) with ``ndim`` dims, ``min_rows`` rows and, if given,
    ``width`` columns, all finite; returned as ``np.asarray(x)`` (no copy, no cast).

    Raises
    ------
    TypeError
        For non-numeric data (strings, objects) or, with ``integer``, non-integer data.
    ValueError
        For the wrong number of dims, too few rows, the wrong width, or NaN / inf.
    """
    arr = to_numpy(x, name)
    ndims = (ndim,) if isinstance(ndim, int) else tuple(ndim)
    if arr.dtype.kind not in ("iub" if integer else "fiub"):
        what = "integers" if integer else "real numbers"
        raise TypeError(f"{name} must hold {what}; got dtype {arr.dtype}")
    if arr.ndim not in ndims:
        shape = {1: "(n,)", 2: "(n, d)"}
        want = " or ".join(shape.get(k, f"{k}-d") for k in ndims)
        hint = " (one column: x.reshape(-1, 1))" if arr.ndim == 1 and 2 in ndims else ""
        raise ValueError(f"{name} must have shape {want}; got shape {arr.shape}{hint}")
    if len(arr) < min_rows:
        raise ValueError(f"{name} has {len(arr)} row(s); at least {min_rows} {'is' if min_rows == 1 else 'are'} needed")
    if width is not None and arr.ndim == 2 and arr.shape[1] != width:
        raise ValueError(f"{name} must have {width} columns; got shape {arr.shape}")
    if arr.ndim == 2 and arr.shape[1] == 0:
        raise ValueError(f"{name} has no columns (shape {arr.shape})")
    if finite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        rows = ~np.isfinite(arr.reshape(len(arr), -1)).all(1)
        raise ValueError(f"{name} contains NaN or inf in {int(rows.sum())} row(s) (the first is row "
                         f"{int(np.argmax(rows))}); drop or impute them")
    return arr


def check_columns(columns: Any, name: str, n: int | None, *, allow_empty: bool = False,
                  what: str = "input columns") -> tuple[int, ...]:
    """Distinct integer indices in ``range(n)`` (in the given order); ``what`` names the n things indexed.

    ``n=None`` when the width is not known yet (e.g. an online filter before its first row): the indices must
    then only be non-negative (0-based; a negative index would quietly count from the end)."""
    if isinstance(columns, (str, bytes)) or not hasattr(columns, "__iter__"):
        raise TypeError(f"{name} must be a sequence of integers; got {columns!r}")
    out = []
    for c in columns:
        if isinstance(c, (bool, np.bool_)) or not isinstance(c, (int, np.integer)):
            raise TypeError(f"{name} must hold integers; got {c!r} in {columns!r}")
        if n is None and c < 0:
            raise ValueError(f"{name}: {int(c)} is negative; {what} are 0-based indices >= 0")
        if n is not None and not 0 <= c < n:
            raise ValueError(f"{name}: {int(c)} is out of range for {n} {what} (0-based)")
        out.append(int(c))
    if len(set(out)) != len(out):
        dup = sorted({c for c in out if out.count(c) > 1})
        raise ValueError(f"{name} repeats {dup}; give each column once")
    if not out and not allow_empty:
        raise ValueError(f"{name} is empty; give at least one column")
    return tuple(out)


def check_actions(actions: Any, n: int, shape: tuple[int, ...], name: str = "policy") -> np.ndarray:
    """The actions a policy returned for ``n`` observations: numeric, ``n * prod(shape)`` entries, finite.

    Returns ``np.asarray(actions)`` unchanged (the caller reshapes it as before).
    """
    arr = np.asarray(actions)
    if arr.dtype.kind not in "fiub":
        raise TypeError(f"{name} returned actions of dtype {arr.dtype}; it must return numbers")
    size = n * int(np.prod(shape, dtype=np.int64))
    if arr.size != size:
        raise ValueError(f"{name} returned actions of shape {arr.shape} for {n} observation(s); the environment "
                         f"takes {n} action(s) of shape {tuple(shape)} (e.g. an array of shape {(n, *shape)})")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise ValueError(f"{name} returned NaN or inf actions; a policy must return finite actions")
    return arr
