"""The policy's input ``[x, prev_action, z]`` as one object: its names, groups and base dims, and what is built
from them (the environment's wrappers and the demonstrations' input rows).

An :class:`InputLayout` says which observation dims are hidden, whether the previous action is appended and how
many z columns follow. The environment side (:meth:`InputLayout.wrap`, :meth:`InputLayout.make_env`,
:meth:`InputLayout.wrap_vector`) and the data side (:meth:`InputLayout.assemble`, :meth:`InputLayout.inputs`) are
both built from it, so a policy trained on the demonstrations' rows runs in the environment unchanged.

>>> from deconf.il.input_layout import InputLayout
>>> layout = InputLayout(obs_dim=11, action_dim=3, hidden=(2,), prev_action=True, latent_dim=2)
>>> layout.width, layout.base_dims[-1], layout.names[:2], layout.names[-3:]
(15, 9, ('x0', 'x1'), ('a_prev2', 'z0', 'z1'))
>>> [len(g) for g in layout.groups]  # kept state | previous action | z
[10, 3, 2]
>>> layout.make_env("Hopper-v5").observation_space.shape  # z is appended by wrap_vector / a substitution
(13,)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import gymnasium as gym
import numpy as np

from deconf.il.hidden_dims import HiddenDims
from deconf.il.validation import check_array, check_flag, check_int


@dataclass(frozen=True)
class InputLayout:
    """The columns of a policy input ``[x (p'), prev_action (a), z (k)]`` for an observation of width p.

    Parameters
    ----------
    obs_dim : int
        p, the width of the environment's full observation.
    action_dim : int
        a, the width of an action (the previous-action block, when appended; 0 only without it).
    hidden : HiddenDims
        Observation dims the learner does not see (any sequence of int is made one); x is the rest, (p',).
    prev_action : bool
        Append the previous action (zeros after reset).
    latent_dim : int
        k, the z columns a substitution (a factor model or a control) appends.

    Attributes
    ----------
    kept : tuple of int
        The observation dims x holds, (p',).
    width : int
        d = p' + a * prev_action + k.
    base_dims : tuple of int
        The input columns of x, (p',): what a substitution reads.
    names : tuple of str
        One name per input column, (d,): ``x<dim>`` for each kept dim, ``a_prev<j>``, ``z<j>``.
    groups : tuple of tuple of int
        The non-empty blocks kept state | previous action | z (a partition of the d columns; the mask search's
        default groups).

    Raises
    ------
    TypeError
        For a width or k that is not an integer, or a ``prev_action`` that is not True/False.
    ValueError
        For an observation width below 1, a negative width or k, ``prev_action`` with ``action_dim = 0``, or hidden
        dims out of range (or all of them).
    """

    obs_dim: int
    action_dim: int
    hidden: HiddenDims = HiddenDims(())
    prev_action: bool = False
    latent_dim: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "obs_dim", check_int(self.obs_dim, "obs_dim", minimum=1))
        object.__setattr__(self, "action_dim", check_int(self.action_dim, "action_dim", minimum=0))
        object.__setattr__(self, "hidden", HiddenDims(self.hidden))
        object.__setattr__(self, "prev_action", check_flag(self.prev_action, "prev_action"))
        object.__setattr__(self, "latent_dim", check_int(self.latent_dim, "latent_dim", minimum=0))
        if self.prev_action and self.action_dim == 0:
            raise ValueError("prev_action needs the action's width (action_dim >= 1)")
        object.__setattr__(self, "_kept", self.hidden.kept(self.obs_dim))  # checks the hidden dims' range

    @property
    def kept(self) -> tuple[int, ...]:
        return self._kept  # type: ignore[attr-defined]

    @property
    def state_dim(self) -> int:
        """p', the width of x."""
        return len(self.kept)

    @property
    def prev_dim(self) -> int:
        """The width of the previous-action block (a, or 0 without it)."""
        return self.action_dim if self.prev_action else 0

    @property
    def width(self) -> int:
        return self.state_dim + self.prev_dim + self.latent_dim

    @property
    def base_dims(self) -> tuple[int, ...]:
        return tuple(range(self.state_dim))

    @property
    def names(self) -> tuple[str, ...]:
        return (*(f"x{d}" for d in self.kept), *(f"a_prev{j}" for j in range(self.prev_dim)),
                *(f"z{j}" for j in range(self.latent_dim)))

    @property
    def groups(self) -> tuple[tuple[int, ...], ...]:
        bounds = [0, self.state_dim, self.state_dim + self.prev_dim, self.width]
        return tuple(tuple(range(lo, hi)) for lo, hi in zip(bounds, bounds[1:]) if hi > lo)

    def with_latent(self, substitution: Any) -> "InputLayout":
        """The same layout with k from ``substitution`` (its ``latent_dim``; 0 for None).

        Raises
        ------
        TypeError
            For a substitution without a ``transform`` method or without an integer ``latent_dim``.
        """
        if substitution is None:
            return replace(self, latent_dim=0)
        if not callable(getattr(substitution, "transform", None)):
            raise TypeError(f"substitution must have a transform method (a fitted factor model's substitution or a "
                            f"control); got {type(substitution).__name__}")
        k = getattr(substitution, "latent_dim", None)
        if isinstance(k, (bool, np.bool_)) or not isinstance(k, (int, np.integer)):
            raise TypeError(f"substitution must have an integer latent_dim (the width of its z); "
                            f"{type(substitution).__name__} has {k!r}")
        return replace(self, latent_dim=int(k))

    def wrap(self, env: gym.Env, substitution: Any = None) -> gym.Env:
        """``env`` (full observations (p,)) wrapped so its observation is this input: the hidden dims dropped
        (:class:`~deconf.il.envs.DropObservationDims`), the previous action appended
        (:class:`~deconf.il.envs.PreviousActionObservation`), and with ``substitution`` its z of x
        (:class:`~deconf.il.envs.SubstituteObservation`, reading :attr:`base_dims`)."""
        from deconf.il.envs import wrap_input

        if not isinstance(env, gym.Env):
            raise TypeError(f"env must be a gymnasium environment (gymnasium.Env); got {type(env).__name__}")
        return wrap_input(env, self.hidden, self.prev_action, substitution)

    def make_env(self, env_id: str, substitution: Any = None, **make_kwargs: Any) -> gym.Env:
        """:func:`gymnasium.make` ``(env_id, **make_kwargs)`` wrapped by :meth:`wrap` (observation (d,))."""
        if not isinstance(env_id, str) or not env_id:
            raise TypeError(f"env_id must be a gymnasium id (str); got {env_id!r}")
        return self.wrap(gym.make(env_id, **make_kwargs), substitution)

    def wrap_vector(self, substitution: Any) -> Callable[[Any], Any] | None:
        """z appended for all sub-envs of a vector env at once (:func:`~deconf.il.envs.append_z` over
        :attr:`base_dims`); None without a substitution."""
        from deconf.il.envs import append_z

        return append_z(substitution, self.base_dims)

    def assemble(self, states: np.ndarray, prev_actions: np.ndarray | None = None,
                 z: np.ndarray | None = None) -> np.ndarray:
        """The input rows (n, d) from their blocks: x (n, p'), the previous actions (n, a) and z (n, k), each cast to
        x's dtype (the blocks this layout does not have are left out).

        Raises
        ------
        TypeError
            For a block that does not hold numbers.
        ValueError
            If a block this layout has is missing, has the wrong width or another number of rows than ``states``,
            or holds NaN or inf; if a block this layout does not have is given; if ``states`` is not (n, p').
        """
        x = check_array(states, "states", min_rows=0)
        cols = [x]
        for name, block, width, flag in (("prev_actions", prev_actions, self.prev_dim, "prev_action=False"),
                                         ("z", z, self.latent_dim, "latent_dim=0")):
            if width == 0:
                if block is not None:
                    raise ValueError(f"{name} was given but this input layout has no {name} columns ({flag})")
                continue
            if block is None or np.shape(block)[-1:] != (width,):
                got = "none" if block is None else f"shape {np.shape(block)}"
                raise ValueError(f"{name} must have {width} columns for this input layout; got {got}")
            block = check_array(block, name, min_rows=0)
            if len(block) != len(x):
                raise ValueError(f"{name} must have one row per row of states ({len(x)}); got {len(block)}")
            cols.append(np.asarray(block, dtype=x.dtype))
        if x.shape[-1] != self.state_dim:
            raise ValueError(f"states must have {self.state_dim} columns (the kept dims); got shape {x.shape}")
        return np.concatenate(cols, axis=1)

    def inputs(self, demos: Any, substitution: Any = None) -> np.ndarray:
        """The demonstrations' input rows (N, d): their kept states, previous actions and z, as the environment
        built by :meth:`wrap` observes them (z of a sequential substitution filtered episode by episode; with
        ``latent_dim = 0``, k is z's width)."""
        if not callable(getattr(demos, "states", None)) or not callable(getattr(demos, "substitute", None)):
            raise TypeError(f"demos must be Demonstrations; got {type(demos).__name__}")
        z = None if substitution is None else np.asarray(demos.substitute(substitution, self.hidden))
        layout = self if z is None or self.latent_dim else replace(self, latent_dim=z.shape[-1])
        return layout.assemble(demos.states(self.hidden), demos.prev_actions if self.prev_action else None, z)
