"""A physics control for hidden positions: the integral of the hidden dim's own velocity column.

**A control that knows the physics, never the method.** When a MuJoCo locomotion task hides a position (a joint
angle, the torso angle), its velocity is usually still observed, so the hidden position is, up to its value at
reset, the time integral of one observed column. This module computes that integral per episode with the
trapezoid rule, ``z_0 = 0`` at each episode's first row and

    z_t = z_{t-1} + dt (v_t + v_{t-1}) / 2,

from the column the task record says holds the velocity (:meth:`deconf.il.tasks.Task.velocity_of`). It is the
limit a substitute confounder learned without physics can be compared with: on Hopper [x_t, integral] predicts
a hidden angle almost exactly (the held-out R^2 is in ``results/sequence/RECOVERY.md``). Tables must label it as
a control.

:func:`velocity_integral` is the offline version over stacked episodes; :class:`VelocityIntegralFilter` gives the
same numbers one step at a time over ``num_envs`` parallel episodes (the ``OnlineFilter`` protocol of
:mod:`deconf.models.sequence`: ``reset(env_mask)``, ``step(x, env_mask)``); :func:`velocity_columns` maps hidden
dims to the columns of the *kept* observation that hold their velocities.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

__all__ = ["velocity_columns", "velocity_integral", "VelocityIntegralFilter"]


def velocity_columns(task: Any, hidden: Sequence[int]) -> tuple[int, ...]:
    """Columns of the kept observation (the full one without ``hidden``) holding each hidden dim's velocity.

    Parameters
    ----------
    task : str or Task
        A task name or record (:func:`deconf.il.tasks.get_task`).
    hidden : sequence of int
        0-based hidden dims of the full observation.

    Returns
    -------
    tuple of int
        One column of the kept observation per hidden dim.

    Raises
    ------
    ValueError
        If a hidden dim has no velocity in the observation, or its velocity is hidden too.
    """
    from .tasks import get_task
    from .validation import check_columns

    t = get_task(task) if isinstance(task, str) else task
    hidden = check_columns(hidden, "hidden", t.obs_dim, what=f"observation dims of {t.name}")
    kept = [j for j in range(t.obs_dim) if j not in hidden]
    cols = []
    for h in hidden:
        v = t.velocity_of(h)
        if v is None:
            raise ValueError(f"dim {h} ({t.obs_names[h]}) of {t.name} has no velocity column")
        if v in hidden:
            raise ValueError(f"the velocity of dim {h} (column {v}) is hidden too; the integral needs it observed")
        cols.append(kept.index(v))
    return tuple(cols)


def _starts(episode_starts: Any, n: int) -> np.ndarray:
    if episode_starts is None:
        s = np.zeros(n, dtype=bool)
        s[:1] = True
        return s
    s = np.asarray(episode_starts)
    if s.shape != (n,):
        raise ValueError(f"episode_starts must have shape ({n},); got {s.shape}")
    s = s.astype(bool)
    if n and not s[0]:
        raise ValueError("episode_starts[0] must be True: the first row starts an episode")
    return s


def velocity_integral(x: Any, columns: Sequence[int], *, episode_starts: Any = None, dt: float = 0.008) -> np.ndarray:
    """Trapezoid integral of ``x[:, columns]`` within each episode, 0 on each episode's first row.

    Parameters
    ----------
    x : array-like of shape (N, p)
        Rows of all episodes, stacked in time order.
    columns : sequence of int
        Columns to integrate (the hidden dims' velocities: :func:`velocity_columns`).
    episode_starts : bool array-like of shape (N,), optional
        True on each episode's first row; omitted: one episode.
    dt : float
        Seconds per step (Hopper-v5: 0.008).

    Returns
    -------
    ndarray of shape (N, len(columns))

    Raises
    ------
    TypeError
        If ``x`` is not numeric, ``columns`` holds something other than integers, or ``dt`` is not a number.
    ValueError
        If ``x`` is not 2-D or holds NaN / inf, ``columns`` is empty, repeats a column or is out of range, or
        ``dt`` is not a finite number > 0.
    """
    from .validation import check_array, check_columns, check_number

    xn = check_array(x, "x", min_rows=0).astype(np.float64, copy=False)
    cols = list(check_columns(columns, "columns", xn.shape[1], what="columns of x"))
    dt = check_number(dt, "dt", minimum=0.0, strict=True)
    starts = _starts(episode_starts, xn.shape[0])
    v = xn[:, cols]
    inc = np.zeros_like(v)
    inc[1:] = 0.5 * dt * (v[1:] + v[:-1])
    inc[starts] = 0.0
    out = np.cumsum(inc, axis=0)
    first = np.flatnonzero(starts)
    lengths = np.diff(np.append(first, len(starts)))
    return out - np.repeat(out[first], lengths, axis=0)  # restart at 0 on each episode's first row


class VelocityIntegralFilter:
    """Online :func:`velocity_integral` over ``num_envs`` parallel episodes (the ``OnlineFilter`` protocol).

    ``step(x)`` takes the current rows (num_envs, p) and returns the integrals (num_envs, len(columns)), the same
    numbers as :func:`velocity_integral` row by row; after ``reset`` an env's next row is its episode's first
    (integral 0). ``step(x, env_mask)`` advances only the envs where ``env_mask`` is True.

    Parameters
    ----------
    columns : sequence of int
        Columns of x to integrate (distinct, 0-based).
    num_envs : int
    dt : float
        Seconds per step, > 0.

    Raises
    ------
    TypeError
        If ``columns`` holds something other than integers, ``num_envs`` is not an integer or ``dt`` not a number.
    ValueError
        If ``columns`` is empty, repeats a column or has a negative one, ``num_envs`` < 1, or ``dt`` is not a
        finite number > 0; :meth:`step` if ``x`` has the wrong shape or NaN / inf in a row it advances.
    """

    def __init__(self, columns: Sequence[int], num_envs: int = 1, *, dt: float = 0.008) -> None:
        from .validation import check_columns, check_int, check_number

        self.num_envs = check_int(num_envs, "num_envs", minimum=1)
        self.columns = check_columns(columns, "columns", None, what="columns of x")
        self.dt = check_number(dt, "dt", minimum=0.0, strict=True)
        self._z = np.zeros((self.num_envs, len(self.columns)))
        self._v = np.zeros((self.num_envs, len(self.columns)))
        self._first = np.ones(self.num_envs, dtype=bool)

    def reset(self, env_mask: np.ndarray | None = None) -> None:
        """Start new episodes in the envs where ``env_mask`` (num_envs,) is True (all when omitted)."""
        m = np.ones(self.num_envs, dtype=bool) if env_mask is None else np.asarray(env_mask, dtype=bool)
        if m.shape != (self.num_envs,):
            raise ValueError(f"env_mask must have shape ({self.num_envs},); got {m.shape}")
        self._first[m] = True

    def step(self, x: np.ndarray, env_mask: np.ndarray | None = None) -> np.ndarray:
        """Observe x_t (num_envs, p); return the integrals up to t (num_envs, len(columns))."""
        if not (isinstance(x, np.ndarray) and x.dtype.kind == "f"):  # (a float array, as envs give, needs no more)
            from .validation import check_array

            x = check_array(x, "x", min_rows=0, finite=False)
        xn = x.astype(np.float64, copy=False)
        if xn.ndim != 2 or xn.shape[0] != self.num_envs or xn.shape[1] <= max(self.columns):
            raise ValueError(f"x must have shape ({self.num_envs}, p) with p > {max(self.columns)} (one row per env, "
                             f"the integrated columns {list(self.columns)} among them); got shape {xn.shape}")
        go = np.ones(self.num_envs, dtype=bool) if env_mask is None else np.asarray(env_mask)
        if go.shape != (self.num_envs,) or go.dtype != bool:
            raise ValueError(f"env_mask must be a bool array of shape ({self.num_envs},); got {go.dtype} {go.shape}")
        if not np.isfinite(xn).all():
            bad = go & ~np.isfinite(xn).all(axis=1)
            if bad.any():
                raise ValueError(f"x contains NaN or inf in the row(s) of env(s) {np.flatnonzero(bad).tolist()}, "
                                 f"which this step advances; the online filter needs finite observations")
        v = xn[:, list(self.columns)]
        inc = np.where(self._first[:, None], 0.0, 0.5 * self.dt * (v + self._v))
        z = np.where(self._first[:, None], 0.0, self._z + inc)
        self._z[go], self._v[go], self._first[go] = z[go], v[go], False
        return self._z.copy()
