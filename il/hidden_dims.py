"""The hidden-dims setting of a study: which observation dims the learner does not see, as one typed value.

A :class:`HiddenDims` is made once (a table's setting, a cell's ``drop_dims``) and every form the study needs is
derived from it: the dims, the kept dims of an observation, the name in cell keys and file names (``"drop2_3"``),
the coordinate of a results file (``"2,3"``), the paper's ordinal name (``"3rd+4th"``) and a reader's name from the
task (:meth:`~deconf.il.tasks.Task.dims_label`).

>>> from deconf.il.hidden_dims import HiddenDims
>>> h = HiddenDims((2, 3))
>>> h.dims, h.key, h.coord, h.label
((2, 3), 'drop2_3', '2,3', '3rd+4th')
>>> h.kept(11)
(0, 1, 4, 5, 6, 7, 8, 9, 10)
>>> HiddenDims.parse("drop2_3") == HiddenDims.parse("2,3") == (2, 3)
True
>>> HiddenDims(()).key
'full'
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np


class HiddenDims(tuple):
    """0-based observation dims hidden from the learner, in the order given (a tuple of int, shape (h,)).

    A tuple, so it compares, hashes, pickles, prints and serializes exactly as the plain tuple of its dims (cell
    configurations, dictionaries keyed by dims and results files keep their form); the other forms are derived.

    Parameters
    ----------
    dims : iterable of int
        Distinct non-negative indices (numpy integers too); ``()`` hides nothing.

    Raises
    ------
    TypeError
        If ``dims`` is a string or holds something other than integers.
    ValueError
        For a negative or repeated index.
    """

    __slots__ = ()

    def __new__(cls, dims: Iterable[int] = ()) -> "HiddenDims":
        if isinstance(dims, HiddenDims):
            return dims
        if isinstance(dims, (str, bytes)) or not hasattr(dims, "__iter__"):
            raise TypeError(f"hidden dims must be a sequence of integers; got {dims!r}")
        out = []
        for d in dims:
            if isinstance(d, (bool, np.bool_)) or not isinstance(d, (int, np.integer)):
                raise TypeError(f"hidden dims must be integers; got {d!r} in {dims!r}")
            if d < 0:
                raise ValueError(f"hidden dims are 0-based indices >= 0; got {int(d)}")
            out.append(int(d))
        if len(set(out)) != len(out):
            raise ValueError(f"hidden dims repeat an index: {tuple(out)}")
        return super().__new__(cls, out)

    def __getnewargs__(self) -> tuple[tuple[int, ...]]:
        return (tuple(self),)

    @classmethod
    def parse(cls, text: Any) -> "HiddenDims":
        """From any of its string forms: ``"2,3"`` (a results file's coordinate), ``"drop2_3"`` (a key),
        ``"2_3"``, ``"full"`` or ``""`` (nothing hidden).

        Raises
        ------
        ValueError
            For text in none of these forms (``"thigh"``, ``"1.5"``, ``"drop-1"``, ``"2,2"``).
        """
        s = str(text).strip()
        s = "" if s == "full" else s.removeprefix("drop")
        try:
            return cls(int(d) for d in s.replace("_", ",").split(",") if d.strip())
        except ValueError:  # a part that is not a whole number, or a negative or repeated index
            raise ValueError(f"text must be a hidden-dims string such as '2,3', 'drop2_3' or 'full'; got {text!r}"
                             ) from None

    @property
    def dims(self) -> tuple[int, ...]:
        """The dims as a plain tuple (h,)."""
        return tuple(self)

    def kept(self, obs_dim: int) -> tuple[int, ...]:
        """The sorted dims an observation of width ``obs_dim`` keeps, (p - h,) (``new_obs = obs[kept]``).

        Raises
        ------
        TypeError
            If ``obs_dim`` is not an integer.
        ValueError
            If ``obs_dim`` is below 1, a hidden dim is out of range or every dim is hidden
            (:func:`validate_dims`).
        """
        from deconf.il.validation import check_int

        check_int(obs_dim, "obs_dim", minimum=1)
        hidden = validate_dims(self, obs_dim) if self else ()
        return tuple(i for i in range(obs_dim) if i not in hidden)

    @property
    def key(self) -> str:
        """The name in cell keys and file names: ``"drop2_3"``, or ``"full"`` when nothing is hidden."""
        return "drop" + "_".join(map(str, self)) if self else "full"

    @property
    def coord(self) -> str:
        """A results file's ``drop_dims`` coordinate: ``"2,3"`` (``""`` when nothing is hidden)."""
        return ",".join(map(str, self))

    @property
    def label(self) -> str:
        """The paper's 1-based ordinal name: ``"3rd"``, ``"3rd+4th"`` (``""`` when nothing is hidden)."""
        ordinal = {1: "st", 2: "nd", 3: "rd"}
        return "+".join(f"{d + 1}{ordinal.get(d + 1, 'th')}" for d in self)

    def describe(self, task: Any = "hopper") -> str:
        """A reader's name from the task (:meth:`~deconf.il.tasks.Task.dims_label`), e.g. ``"thigh angle hidden"``."""
        from deconf.il.tasks import get_task

        return get_task(task).dims_label(self.dims)


def validate_dims(dims: Sequence[int], n: int, name: str = "dims") -> tuple[int, ...]:
    """Check a collection of 0-based dim indices against a width ``n``; return them sorted.

    Raises
    ------
    ValueError
        If an index is not an integer, is out of ``range(n)``, is repeated, or all ``n`` dims are given.

    Examples
    --------
    >>> from deconf.il.hidden_dims import validate_dims
    >>> validate_dims([3, 2], 11)
    (2, 3)
    >>> validate_dims([11], 11)
    Traceback (most recent call last):
        ...
    ValueError: dim 11 out of range for an observation of width 11 (0-based indices)
    """
    if isinstance(dims, (str, bytes)) or not hasattr(dims, "__iter__"):
        raise ValueError(f"{name} must be a sequence of integers, got {dims!r}")
    out: list[int] = []
    for d in dims:
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)):
            raise ValueError(f"{name} must be integers, got {d!r}")
        if not 0 <= int(d) < n:
            raise ValueError(f"dim {d} out of range for an observation of width {n} (0-based indices)")
        out.append(int(d))
    if len(set(out)) != len(out):
        raise ValueError(f"duplicate {name} in {tuple(dims)}")
    if n > 0 and len(out) == n:
        raise ValueError(f"cannot drop all {n} observation dims")
    return tuple(sorted(out))
