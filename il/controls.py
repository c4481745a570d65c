"""Controls for a substitute confounder: what a learned z must beat.

* :class:`RandomProjection`: k random projections of the standardized x_t (does z help more than extra inputs?).
* :class:`HistoryStack`: lagged frames of the kept state, ``[x_{t-l_1}, ..., x_{t-l_H}]`` (frame stacking, no
  actions): the obvious alternative to a sequence model's filtered z_t, which summarises the same past.
* :class:`PhysicsControl`: the integral of each hidden position's own velocity column, a control that knows the
  physics (the limit a learned z is measured against).

Both follow the substitution interface of :mod:`deconf.il.envs` (``latent_dim``, ``transform``); the history
stack is *sequential* like a sequence model's substitution (``transform(x, episode_starts=...)`` and an online
``filter(num_envs)``), so :class:`~deconf.il.envs.SubstituteObservation` and the vector wrapper treat both alike.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from deconf.il.validation import check_array, check_columns, check_int, check_seed
from deconf.models.sequence import as_starts, stack_episodes


class RandomProjection:
    """The control for z: k random projections of the standardized x (same interface as a Substitution).

    Parameters
    ----------
    x : array-like of shape (n, p)
        The rows whose mean and std standardize x (n >= 2).
    k : int
        Number of projections (>= 1).
    seed : int
        Seeds the projection matrix (p, k), entries N(0, 1 / p).
    """

    def __init__(self, x: np.ndarray, k: int, *, seed: int) -> None:
        x = check_array(x, "x", min_rows=2)
        check_int(k, "k", minimum=1)
        check_seed(seed)
        rng = np.random.default_rng(seed)
        self.mean, self.std = x.mean(0), x.std(0) + 1e-8
        self.proj = rng.normal(size=(x.shape[1], k)) / np.sqrt(x.shape[1])
        self.latent_dim = k

    def transform(self, x: np.ndarray) -> np.ndarray:
        """z = standardized x @ projections, (m, p) -> (m, k)."""
        x = check_array(x, "x", width=len(self.mean), min_rows=0)
        return ((np.asarray(x) - self.mean) / self.std) @ self.proj


class HistoryStack:
    """Lagged copies of the kept state: z_t = [x_{t-l} for l in lags], (N, H p) for H lags and p features.

    Before an episode's first row the first row is repeated (gymnasium's ``FrameStackObservation`` with
    ``padding_type="reset"``), so z_1 = [x_1, ..., x_1].

    Parameters
    ----------
    num_features : int
        p, the width of x.
    lags : sequence of int, optional
        Positive lags l_1 < ... < l_H. Default ``4, 8, ..., 48``: 12 frames spanning 48 steps, because a hidden
        angle integrates its velocity over many steps: on expert Hopper data a linear readout of these frames
        predicts it far better than of the last 10 consecutive frames (``tests/test_il_controls.py`` checks it;
        the imitation guide gives the numbers).
    """

    sequential = True

    def __init__(self, num_features: int, lags: Sequence[int] | None = None) -> None:
        if lags is not None and (isinstance(lags, (str, bytes)) or not hasattr(lags, "__iter__") or any(
                isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) for v in lags)):
            raise ValueError(f"lags must be distinct positive integers; got {lags!r}")
        lags = tuple(range(4, 49, 4)) if lags is None else tuple(int(v) for v in lags)
        if not lags or any(v < 1 for v in lags) or len(set(lags)) != len(lags):
            raise ValueError(f"lags must be distinct positive integers; got {lags}")
        check_int(num_features, "num_features", minimum=1)
        self.num_features, self.lags = int(num_features), tuple(sorted(lags))
        self.latent_dim = len(self.lags) * self.num_features

    def transform(self, x: Any, *, episode_starts: Any = None) -> np.ndarray:
        """Lagged frames of whole episodes: (N, p) (+ ``episode_starts`` (N,)) -> (N, H p)."""
        x, episode_starts = stack_episodes(x, episode_starts)
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.num_features:
            raise ValueError(f"x must have shape (N, {self.num_features}); got {x.shape}")
        starts = as_starts(episode_starts, x.shape[0])
        first = np.flatnonzero(starts)
        t = np.arange(len(x)) - np.repeat(first, np.diff(np.append(first, len(x))))
        rows = np.arange(len(x))
        return np.concatenate([x[rows - np.minimum(t, lag)] for lag in self.lags], axis=1)

    def filter(self, num_envs: int = 1) -> "HistoryFilter":
        """The online version: a ring of the last ``max(lags)`` frames per env."""
        return HistoryFilter(self, num_envs)


class HistoryFilter:
    """Online :class:`HistoryStack` over ``num_envs`` episodes (the :class:`~deconf.models.sequence.OnlineFilter`
    interface): ``reset(env_mask)``, ``step(x (num_envs, p), env_mask) -> (num_envs, H p)``."""

    def __init__(self, stack: HistoryStack, num_envs: int) -> None:
        if not isinstance(stack, HistoryStack):
            raise TypeError(f"stack must be a HistoryStack; got {type(stack).__name__}")
        self.stack, self.num_envs = stack, check_int(num_envs, "num_envs", minimum=1)
        depth = max(stack.lags) + 1
        self._frames = np.zeros((self.num_envs, depth, stack.num_features))  # [:, 0] is x_t
        self._fresh = np.ones(self.num_envs, dtype=bool)
        self._lags = np.asarray(stack.lags)

    def reset(self, env_mask: np.ndarray | None = None) -> None:
        self._fresh[np.ones(self.num_envs, bool) if env_mask is None else np.asarray(env_mask, bool)] = True

    def step(self, x: np.ndarray, env_mask: np.ndarray | None = None) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (self.num_envs, self.stack.num_features):
            raise ValueError(f"x must have shape ({self.num_envs}, {self.stack.num_features}); got {x.shape}")
        go = np.ones(self.num_envs, bool) if env_mask is None else np.asarray(env_mask, bool)
        fresh, old = go & self._fresh, go & ~self._fresh
        self._frames[old] = np.roll(self._frames[old], 1, axis=1)
        self._frames[old, 0] = x[old]
        self._frames[fresh] = x[fresh][:, None]  # padding: the first frame repeated
        self._fresh[go] = False
        return self._frames[:, self._lags].reshape(self.num_envs, -1)


class PhysicsControl:
    """The physics control: z_t = the trapezoid integral of each hidden position's own velocity column.

    **A control that knows the physics, never the method**: it is told which observed column is the velocity of
    which hidden dim (:meth:`deconf.il.tasks.Task.velocity_of`), which no substitute confounder is. Tables show it
    to say how far a learned z is from the limit, and whether BC with a near-perfect z reaches the oracle. Sequential
    like a sequence model's substitution (``transform(x, episode_starts=...)`` and an online ``filter(num_envs)``;
    :mod:`deconf.il.physics_control` computes both).

    Parameters
    ----------
    task : str or Task
        The robot (:func:`deconf.il.tasks.get_task`): its observation layout and step length ``dt``.
    hidden : sequence of int
        The hidden dims (0-based, of the full observation); each needs its velocity observed.
    """

    sequential = True

    def __init__(self, task: Any, hidden: Sequence[int]) -> None:
        from deconf.il.physics_control import velocity_columns
        from deconf.il.tasks import get_task

        self.task = get_task(task)
        self.hidden = check_columns(hidden, "hidden", self.task.obs_dim,
                                    what=f"observation dims of {self.task.name}")
        self.columns = velocity_columns(self.task, self.hidden)
        self.latent_dim = len(self.columns)

    def transform(self, x: Any, *, episode_starts: Any = None) -> np.ndarray:
        """z for the rows of stacked episodes of the kept state, (n, p) -> (n, len(hidden))."""
        from deconf.il.physics_control import velocity_integral

        return velocity_integral(x, self.columns, episode_starts=episode_starts, dt=self.task.dt)

    def filter(self, num_envs: int = 1) -> Any:
        """The online version over ``num_envs`` parallel episodes (``reset(env_mask)``, ``step(x, env_mask)``)."""
        from deconf.il.physics_control import VelocityIntegralFilter

        return VelocityIntegralFilter(self.columns, num_envs, dt=self.task.dt)
