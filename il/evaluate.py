"""Evaluate a policy: n seeded episodes on a lean synchronous vector env, mean return and a 95% interval.

Episode ``j`` (0-based) always starts from ``reset(seed=seed + j)``, whichever sub-environment runs
it, so a deterministic policy gets the same per-episode returns for any ``num_envs``. (The vector
env, :class:`~deconf.il.vector_env.LeanVectorEnv`, runs without autoreset and resets finished sub-envs
explicitly with ``reset(seed=[...], options={"reset_mask": done})``; the
gymnasium 1.x default next-step autoreset would reseed nothing and insert a dummy step.)
:func:`deconf.il.demonstrations.generate_demonstrations` uses the same convention, so evaluate
with a ``seed`` outside the demonstration seeds to avoid re-using their initial states.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import VectorEnv
from scipy import stats

from deconf.il.validation import check_actions, check_array, check_callable, check_int, check_policy, check_seed
from deconf.il.vector_env import LeanVectorEnv

PolicyFn = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class EvalResult:
    """Per-episode returns and their summary.

    Attributes
    ----------
    returns : numpy.ndarray of shape (n,)
        Undiscounted return of episode j.
    lengths : numpy.ndarray of shape (n,)
        Steps in episode j.
    seeds : numpy.ndarray of shape (n,)
        Reset seed of episode j (``seed + j``).
    mean : float
        Mean return.
    ci_low, ci_high : float
        95% Student-t interval for the mean, ``mean -+ t_{0.975, n-1} * sd / sqrt(n)``
        (both equal ``mean`` when n == 1).
    """

    returns: np.ndarray
    lengths: np.ndarray
    seeds: np.ndarray
    mean: float
    ci_low: float
    ci_high: float

    @classmethod
    def from_returns(cls, returns: np.ndarray, lengths: np.ndarray, seeds: np.ndarray) -> EvalResult:
        """Summarize per-episode returns (n,) with a 95% t interval (``lengths`` and ``seeds`` also (n,))."""
        check_array(returns, "returns", ndim=1)
        for name, v in (("lengths", lengths), ("seeds", seeds)):
            if len(check_array(v, name, ndim=1, min_rows=0)) != len(returns):
                raise ValueError(f"{name} must have one entry per return ({len(returns)}); got {len(v)}")
        r = np.asarray(returns, dtype=np.float64)
        mean = float(r.mean())
        half = 0.0
        if len(r) > 1:
            half = float(stats.t.ppf(0.975, len(r) - 1) * r.std(ddof=1) / np.sqrt(len(r)))
        return cls(r, np.asarray(lengths, dtype=np.int64), np.asarray(seeds, dtype=np.int64),
                   mean, mean - half, mean + half)

    def __str__(self) -> str:
        return f"{self.mean:.1f} [{self.ci_low:.1f}, {self.ci_high:.1f}] (n={len(self.returns)})"


def _as_policy_fn(policy: PolicyFn | object, name: str = "policy_fn") -> PolicyFn:
    """The policy's ``predict`` if it has one, else the policy itself (a ``TypeError`` naming ``name`` if neither
    is callable)."""
    return check_policy(policy, name)


def evaluate(
    policy_fn: PolicyFn | object,
    make_env_fn: Callable[[], gym.Env],
    n_episodes: int = 20,
    *,
    seed: int = 0,
    num_envs: int | None = None,
    wrap_vector: Callable[[VectorEnv], VectorEnv] | None = None,
) -> EvalResult:
    """Roll out a policy for ``n_episodes`` episodes and summarize the returns.

    Parameters
    ----------
    policy_fn : callable or object with ``predict``
        Maps a batch of observations (num_envs, d) to actions (num_envs, a); called under
        ``torch.inference_mode()``.
    make_env_fn : callable
        Builds one environment (e.g. ``lambda: make_env(drop_dims=(2,), prev_action=True)``).
    n_episodes : int
        Number of episodes n.
    seed : int
        Episode j starts from ``reset(seed=seed + j)``.
    num_envs : int, optional
        Sub-environments stepped in lock-step; default ``min(n_episodes, 8)``.
    wrap_vector : callable, optional
        Wraps the vector env before the rollout, e.g. ``append_z(substitution, base_dims)`` from
        :mod:`deconf.il.envs` appends z for all sub-envs at once: the same observations as
        ``make_env(..., substitution=...)`` with one batched ``transform`` per step.

    Returns
    -------
    EvalResult

    Raises
    ------
    TypeError
        If ``policy_fn``, ``make_env_fn`` or ``wrap_vector`` is not callable, or a count or seed is not an integer.
    ValueError
        For ``n_episodes`` or ``num_envs`` below 1, a negative ``seed``, or actions of the wrong width or with NaN.

    Examples
    --------
    The expert of the copycat env (:mod:`deconf.il.copycat`, no MuJoCo) on four seeded episodes:

    >>> from deconf.il.copycat import ENV_ID, LEAK_DROP_DIMS, CopycatExpert
    >>> from deconf.il.envs import make_env
    >>> from deconf.il.evaluate import evaluate
    >>> result = evaluate(CopycatExpert(), lambda: make_env(ENV_ID), 4, seed=100)
    >>> result.returns.shape, result.lengths.tolist(), result.seeds.tolist()
    ((4,), [200, 200, 200, 200], [100, 101, 102, 103])
    >>> bool(result.ci_low <= result.mean <= result.ci_high)
    True

    A plain callable on the learner's view (the noisy sensor alone) works too, and episode j's return does not
    depend on how many sub-environments run side by side:

    >>> sensor_env = lambda: make_env(ENV_ID, drop_dims=LEAK_DROP_DIMS)
    >>> one = evaluate(lambda obs: -2.0 * obs, sensor_env, 4, seed=100, num_envs=1)
    >>> four = evaluate(lambda obs: -2.0 * obs, sensor_env, 4, seed=100, num_envs=4)
    >>> bool((one.returns == four.returns).all())
    True
    """
    act = _as_policy_fn(policy_fn)
    check_callable(make_env_fn, "make_env_fn")
    n_episodes = check_int(n_episodes, "n_episodes", minimum=1)
    seed = check_seed(seed)  # a Python int: gymnasium's seeding takes no numpy integers
    check_int(num_envs, "num_envs", minimum=1, allow_none=True)
    check_callable(wrap_vector, "wrap_vector", allow_none=True)
    num_envs = min(n_episodes, 8) if num_envs is None else min(int(num_envs), n_episodes)
    envs = LeanVectorEnv([make_env_fn for _ in range(num_envs)])
    if wrap_vector is not None:
        envs = wrap_vector(envs)
    returns, lengths = np.zeros(n_episodes), np.zeros(n_episodes, dtype=np.int64)
    episode = np.arange(num_envs)  # which episode each sub-env runs (>= n_episodes: idle)
    next_episode = num_envs
    ep_return, ep_len = np.zeros(num_envs), np.zeros(num_envs, dtype=np.int64)
    try:
        obs, _ = envs.reset(seed=[seed + int(j) for j in episode])
        with torch.inference_mode():
            while np.any(episode < n_episodes):
                actions = check_actions(act(obs), num_envs, envs.single_action_space.shape, "policy_fn")
                obs, rew, term, trunc, _ = envs.step(actions.reshape((num_envs, *envs.single_action_space.shape)))
                ep_return += rew
                ep_len += 1
                done = np.logical_or(term, trunc)
                if not np.any(done):
                    continue
                reset_seeds: list[int | None] = [None] * num_envs
                for i in np.flatnonzero(done):
                    if episode[i] < n_episodes:
                        returns[episode[i]], lengths[episode[i]] = ep_return[i], ep_len[i]
                    episode[i] = next_episode
                    next_episode += 1
                    reset_seeds[i] = seed + int(episode[i]) if episode[i] < n_episodes else None
                    ep_return[i], ep_len[i] = 0.0, 0
                obs, _ = envs.reset(seed=reset_seeds, options={"reset_mask": done})
    finally:
        envs.close()
    return EvalResult.from_returns(returns, lengths, seed + np.arange(n_episodes))


def heldout_r2(features: np.ndarray, target: np.ndarray, episode_ids: np.ndarray) -> float:
    """R^2 of a least-squares fit of ``target`` (n, d) on ``features`` (n, f), held out by episode (last 20%).

    ``episode_ids`` (n,) gives each row's episode; the rows of the last 20% of the episodes are held out (with a
    single episode, the fit is scored on its own rows).
    """
    features = check_array(features, "features", min_rows=2)
    target = check_array(target, "target", ndim=(1, 2), min_rows=2)
    episode_ids = check_array(episode_ids, "episode_ids", ndim=1, integer=True)
    if not len(features) == len(target) == len(episode_ids):
        raise ValueError(f"features, target and episode_ids must have the same number of rows; got "
                         f"{len(features)}, {len(target)} and {len(episode_ids)}")
    cut = np.quantile(np.unique(episode_ids), 0.8)
    tr, te = episode_ids <= cut, episode_ids > cut
    if not te.any():
        tr = te = np.ones_like(tr)
    a = np.c_[features, np.ones(len(features))]
    coef, *_ = np.linalg.lstsq(a[tr], target[tr], rcond=None)
    resid = target[te] - a[te] @ coef
    if not ((target[te] - target[te].mean(0)) ** 2).sum() > 0:
        raise ValueError("target is constant on the held-out rows: R^2 is undefined")
    return float(1 - (resid**2).sum() / ((target[te] - target[te].mean(0)) ** 2).sum())
