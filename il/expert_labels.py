"""Expert labels for the states a policy visits (the data of expert-query interventions and DAgger).

The learner's observation lacks what the expert needs (dropped dims, and it carries a previous action and
z the expert never saw), so the label of a visited state comes from the environment's *true* full
observation, read from the unwrapped sub-env after every reset and step:

* MuJoCo envs (Hopper-v5): ``env.unwrapped._get_obs()`` (deterministic: no RNG is consumed);
* any env with a ``true_observation()`` method (e.g. :class:`deconf.il.copycat.CopycatEnv`).

Pass ``state_fn`` to read it differently. The expert is queried once per step for all active sub-envs
(one batched forward), and every query is counted.

References
----------
Ross, Gordon & Bagnell 2011, "A Reduction of Imitation Learning and Structured Prediction to No-Regret
Online Learning" (DAgger).
de Haan, Jayaraman & Levine 2019, "Causal Confusion in Imitation Learning", Sec. 4.2 (expert query).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import VectorEnv

from deconf.il.validation import check_actions, check_callable, check_int, check_policy, check_seed
from deconf.il.vector_env import LeanVectorEnv


def true_state(env: gym.Env) -> np.ndarray:
    """The full clean observation of a (wrapped) env's current state, for the expert."""
    if not hasattr(env, "unwrapped"):
        raise TypeError(f"env must be a gymnasium environment (gymnasium.Env); got {type(env).__name__}")
    base = env.unwrapped
    if hasattr(base, "true_observation"):
        return np.asarray(base.true_observation())
    if hasattr(base, "_get_obs"):
        return np.asarray(base._get_obs())
    raise TypeError(f"cannot read the true state of {base!r}: give it a true_observation() method or pass state_fn")


@dataclass(frozen=True)
class LabeledStates:
    """Visited states with expert labels (N labeled rows, E episodes).

    Attributes
    ----------
    inputs : numpy.ndarray of shape (N, d)
        The learner's observations (policy inputs) at the visited states.
    states : numpy.ndarray of shape (N, p)
        The true full observations the expert saw.
    expert_actions : numpy.ndarray of shape (N, a)
        The expert's actions there (the labels).
    episode_of_row : numpy.ndarray of shape (N,)
        Episode (0..E-1) of each row.
    returns, lengths : numpy.ndarray of shape (E,)
        Return and steps of each episode (cut short when the label budget ran out).
    seeds : numpy.ndarray of shape (E,)
        Reset seed of each episode.
    expert_queries : int
        Expert labels spent (= N).
    """

    inputs: np.ndarray
    states: np.ndarray
    expert_actions: np.ndarray
    episode_of_row: np.ndarray
    returns: np.ndarray
    lengths: np.ndarray
    seeds: np.ndarray

    @property
    def expert_queries(self) -> int:
        return len(self.inputs)


def collect_expert_labels(
    policy_fn: Callable[[np.ndarray], np.ndarray] | object,
    make_env_fn: Callable[[], gym.Env],
    expert: Callable[[np.ndarray], np.ndarray] | object,
    n_episodes: int,
    *,
    seed: int = 0,
    max_labels: int | None = None,
    wrap_vector: Callable[[VectorEnv], VectorEnv] | None = None,
    state_fn: Callable[[gym.Env], np.ndarray] = true_state,
) -> LabeledStates:
    """Run ``n_episodes`` episodes side by side (one sub-env each) and label every visited state.

    Parameters
    ----------
    policy_fn : callable or object with ``predict``
        Maps observations (E, d) to actions (E, a); row e is sub-env e, which runs episode e (so a
        per-episode graph can be a per-row mask).
    make_env_fn : callable
        Builds one learner environment (observations are the policy inputs, before z).
    expert : callable or object with ``predict``
        Maps true full observations (m, p) to actions (m, a).
    n_episodes : int
        E, episodes (and sub-envs).
    seed : int
        Episode e starts from ``reset(seed=seed + e)``.
    max_labels : int, optional
        Stop all episodes once this many states are labeled (the last step may label fewer rows).
    wrap_vector : callable, optional
        Wraps the vector env (e.g. appends z for all sub-envs in one batch), as in :func:`~deconf.il.evaluate.evaluate`.
    state_fn : callable
        Reads the true full observation of a sub-env (default :func:`true_state`).

    Returns
    -------
    LabeledStates

    Raises
    ------
    TypeError
        If ``policy_fn``, ``expert``, ``make_env_fn``, ``wrap_vector`` or ``state_fn`` is not callable, or a count or
        seed is not an integer.
    ValueError
        For ``n_episodes`` or ``max_labels`` below 1, a negative ``seed``, or actions of the wrong width or with NaN.
    """
    act, label = check_policy(policy_fn, "policy_fn"), check_policy(expert, "expert")
    check_callable(make_env_fn, "make_env_fn")
    E = check_int(n_episodes, "n_episodes", minimum=1)
    seed = check_seed(seed)  # a Python int: gymnasium's seeding takes no numpy integers
    check_int(max_labels, "max_labels", minimum=1, allow_none=True)
    check_callable(wrap_vector, "wrap_vector", allow_none=True)
    check_callable(state_fn, "state_fn")
    budget = np.inf if max_labels is None else int(max_labels)
    base = LeanVectorEnv([make_env_fn for _ in range(E)])
    envs = base if wrap_vector is None else wrap_vector(base)
    # true_state reads the unwrapped env: resolve the wrapper chains once, not per step and sub-env
    sources = [e.unwrapped for e in base.envs] if state_fn is true_state else base.envs
    inputs, states, labels, rows = [], [], [], []
    returns, lengths = np.zeros(E), np.zeros(E, dtype=np.int64)
    active = np.ones(E, dtype=bool)
    n = 0
    try:
        obs, _ = envs.reset(seed=[seed + e for e in range(E)])
        with torch.inference_mode():
            while active.any() and n < budget:
                idx = np.flatnonzero(active)[: int(min(budget - n, active.sum()))]
                s = np.stack([state_fn(sources[i]) for i in idx])
                inputs.append(np.asarray(obs)[idx].copy())
                states.append(s)
                lab = np.asarray(label(s))
                if lab.size == 0 or lab.size % len(idx):
                    raise ValueError(f"expert returned actions of shape {lab.shape} for {len(idx)} state(s); it must "
                                     f"return one action per state, e.g. shape ({len(idx)}, a)")
                labels.append(lab.reshape(len(idx), -1))
                rows.append(idx)
                n += len(idx)
                shape = envs.single_action_space.shape
                actions = check_actions(act(obs), E, shape, "policy_fn").reshape((E, *shape))
                obs, rew, term, trunc, _ = envs.step(actions)
                returns[active] += rew[active]
                lengths[active] += 1
                done = np.logical_or(term, trunc)
                if done.any():  # finished sub-envs idle from a fresh state (never step a terminated env)
                    active &= ~done
                    obs, _ = envs.reset(options={"reset_mask": done})
    finally:
        envs.close()
    cat = (lambda xs: np.concatenate(xs)) if inputs else (lambda xs: np.zeros((0, 0)))
    return LabeledStates(cat(inputs), cat(states), cat(labels), cat(rows).astype(np.int64) if rows else
                         np.zeros(0, dtype=np.int64), returns, lengths, seed + np.arange(E))
