"""DAgger: the upper reference for expert query (the same expert, the same label budget, no causal graph).

Iteration t trains a BC policy on the demonstrations plus every expert label collected so far, rolls it
out for E episodes side by side, and has the expert label every visited state (from the env's true state,
:mod:`deconf.il.expert_labels`). The label budget is split evenly over the iterations; the returned policy
is trained on everything once more after the last round (so T rounds cost T + 1 BC fits).

References
----------
Ross, Gordon & Bagnell 2011, "A Reduction of Imitation Learning and Structured Prediction to No-Regret
Online Learning" (DAgger, with beta = 0: the learner always drives).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorEnv
from tqdm.auto import tqdm

from deconf.il.bc import BCConfig, BCPolicy, train_bc
from deconf.il.expert_labels import collect_expert_labels, true_state
from deconf.il.validation import check_array, check_callable, check_flag, check_int, check_policy, check_seed


@dataclass(frozen=True)
class DaggerResult:
    """Outcome of :func:`dagger` (T rounds, E episodes per round).

    Attributes
    ----------
    policy : BCPolicy
        Trained on the demonstrations and all labels.
    returns : numpy.ndarray of shape (T, E)
        Returns of the rollouts of round t's policy (cut short when the label budget ran out).
    labels_per_round : numpy.ndarray of shape (T,)
        Expert labels collected in each round.
    expert_queries : int
        Labels spent in total.
    episodes : int
        Episodes rolled out (``T * E``).
    """

    policy: BCPolicy
    returns: np.ndarray
    labels_per_round: np.ndarray
    expert_queries: int
    episodes: int


_RECIPE = {f.name for f in fields(BCConfig)}


def _check_dagger_args(expert: Any, make_env_fn: Any, inputs: Any, actions: Any, iterations: Any,
                       episodes_per_iteration: Any, expert_labels: Any, seed: Any, train_kwargs: Any,
                       wrap_vector: Any, state_fn: Any, progress: Any, fit: Any) -> None:
    """Every :func:`dagger` argument, checked before the first fit (the data again by :func:`train_bc`)."""
    import inspect

    check_policy(expert, "expert")
    check_callable(make_env_fn, "make_env_fn")
    x = check_array(inputs, "inputs", min_rows=2)
    y = check_array(actions, "actions", min_rows=2)
    if len(x) != len(y):
        raise ValueError(f"inputs and actions must have the same number of rows; got {len(x)} and {len(y)}")
    check_int(iterations, "iterations", minimum=1)
    check_int(episodes_per_iteration, "episodes_per_iteration", minimum=1)
    check_int(expert_labels, "expert_labels", minimum=1)
    if expert_labels < iterations:
        raise ValueError(f"expert_labels ({expert_labels}) must be at least iterations ({iterations}): the label "
                         "budget is split over the rounds, and each needs one label")
    check_seed(seed)
    if train_kwargs is not None:
        if not isinstance(train_kwargs, dict):
            raise TypeError(f"train_kwargs must be a dict of train_bc settings; got {type(train_kwargs).__name__}")
        known = set(inspect.signature(train_bc).parameters) - {"inputs", "actions"}
        unknown = sorted(set(train_kwargs) - known)
        if unknown:
            raise ValueError(f"train_kwargs has settings train_bc does not take: {', '.join(unknown)}")
        if "seed" in train_kwargs:
            raise ValueError("train_kwargs must not set seed: dagger's seed= seeds every fit")
    check_callable(wrap_vector, "wrap_vector", allow_none=True)
    check_callable(state_fn, "state_fn")
    check_flag(progress, "progress")
    check_callable(fit, "fit")


def dagger(
    expert: Any,
    make_env_fn: Callable[[], gym.Env],
    inputs: np.ndarray,
    actions: np.ndarray,
    *,
    iterations: int = 4,
    episodes_per_iteration: int = 4,
    expert_labels: int = 2000,
    seed: int = 0,
    train_kwargs: dict[str, Any] | None = None,
    config: BCConfig | None = None,
    wrap_vector: Callable[[VectorEnv], VectorEnv] | None = None,
    state_fn: Callable[[gym.Env], np.ndarray] = true_state,
    progress: bool = False,
    fit: Callable[..., BCPolicy] = train_bc,
) -> DaggerResult:
    """Dataset aggregation with the expert's labels on the learner's own states.

    Parameters
    ----------
    expert : policy
        Maps true full observations (m, p) to actions (m, a).
    make_env_fn : callable
        Builds one learner environment (observations = policy inputs before z).
    inputs : array-like of shape (n, d)
        Demonstration inputs, laid out as the environment's observations (plus z).
    actions : array-like of shape (n, a)
        Demonstration actions.
    iterations, episodes_per_iteration : int
        T rounds of E parallel episodes.
    expert_labels : int
        Total label budget (``expert_labels // T`` per round).
    seed : int
        Seeds BC and the episodes (round t's episodes start at ``reset(seed=seed * 1000 + 100 * t + e)``
        offset by 10**6, away from demonstration seeds).
    train_kwargs : dict, optional
        Passed to :func:`~deconf.il.bc.train_bc`; its recipe settings (``epochs``, ``robust``, ...) override
        ``config``'s fields.
    config : BCConfig, optional
        The recipe of every round's fit (default :meth:`BCConfig.robust() <deconf.il.bc.BCConfig.robust>`); each
        fit gets it whole, as ``config=``, with ``val_frac`` 0.
    wrap_vector : callable, optional
        Wraps the vector env (e.g. appends z for all sub-envs in one batch), as in :func:`~deconf.il.evaluate.evaluate`.
    state_fn : callable
        Reads a sub-env's true full observation.
    progress : bool
        tqdm bar over rounds.
    fit : callable
        Trains each round's policy, called as ``fit(inputs, actions, config=recipe, **rest, seed=seed,
        progress=False)`` (``rest``: the settings of ``train_kwargs`` that are not the recipe's);
        default :func:`~deconf.il.bc.train_bc`. Round 0 fits the demonstrations alone and is given ``inputs`` and
        ``actions`` as passed, so a memo of ``train_bc`` (:func:`deconf.il.paper.cell.shared_bc`) shares it with a
        plain BC of the same data and settings (the same fit bit for bit: train_bc reads its data as float32
        either way).

    Returns
    -------
    DaggerResult

    Raises
    ------
    TypeError
        If ``expert``, ``make_env_fn``, ``wrap_vector``, ``state_fn`` or ``fit`` is not callable, a count or seed is not an
        integer, or ``train_kwargs`` is not a dict.
    ValueError
        For data :func:`~deconf.il.bc.train_bc` cannot use, a count below 1, fewer ``expert_labels`` than
        ``iterations``, a negative ``seed``, or ``train_kwargs`` naming a setting train_bc does not take (or
        ``seed``). ``episode_ids`` and ``val_frac`` in ``train_kwargs`` are dropped (the expert's labels belong to
        no demonstration episode).

    Examples
    --------
    On the copycat env (:mod:`deconf.il.copycat`), BC on ``[o_t, a_{t-1}]`` copies the previous action and loses
    the unstable plant; two DAgger rounds of 4 episodes with the expert's labels on the learner's own states:

    >>> import tempfile
    >>> from deconf.il.bc import train_bc
    >>> from deconf.il.copycat import ENV_ID, LEAK_DROP_DIMS, CopycatExpert
    >>> from deconf.il.dagger import dagger
    >>> from deconf.il.demonstrations import generate_demonstrations
    >>> from deconf.il.envs import make_env
    >>> from deconf.il.evaluate import evaluate
    >>> with tempfile.TemporaryDirectory() as root:
    ...     demos = generate_demonstrations(CopycatExpert(), 20, seed=0, env_id=ENV_ID, dataset_id="doc/copycat-v0",
    ...                                     root=root, progress=False)
    >>> x = demos.inputs(LEAK_DROP_DIMS, prev_action=True)
    >>> env_fn = lambda: make_env(ENV_ID, drop_dims=LEAK_DROP_DIMS, prev_action=True)
    >>> recipe = {"epochs": 20, "hidden": (64, 64), "members": 1}
    >>> res = dagger(CopycatExpert(), env_fn, x, demos.actions, iterations=2, episodes_per_iteration=4,
    ...              expert_labels=600, seed=0, train_kwargs=recipe)
    >>> res.returns.shape, res.episodes, 0 < res.expert_queries <= 600
    ((2, 4), 8, True)
    >>> bc = train_bc(x, demos.actions, robust=True, seed=0, progress=False, **recipe)
    >>> bool(evaluate(res.policy, env_fn, 8, seed=100).mean > evaluate(bc, env_fn, 8, seed=100).mean)
    True
    """
    _check_dagger_args(expert, make_env_fn, inputs, actions, iterations, episodes_per_iteration, expert_labels, seed,
                       train_kwargs, wrap_vector, state_fn, progress, fit)
    rest = dict(train_kwargs or {})
    rest.pop("episode_ids", None)
    base, robust = rest.pop("config", config), rest.pop("robust", None)
    recipe = BCConfig.from_kwargs(base, robust=True if base is None and robust is None else robust,
                                  **{k: rest.pop(k) for k in list(rest) if k in _RECIPE})
    recipe = replace(recipe, val_frac=0.0)  # aggregated rows have no demonstration episode ids
    kw = {**rest, "config": recipe, "seed": seed, "progress": False}
    x, y = [np.asarray(inputs, dtype=np.float32)], [np.asarray(actions, dtype=np.float32)]
    T, E = int(iterations), int(episodes_per_iteration)
    returns, per_round = np.zeros((T, E)), np.zeros(T, dtype=np.int64)
    for t in tqdm(range(T), desc="DAgger", disable=not progress, leave=False):
        policy = fit(inputs, actions, **kw) if t == 0 else fit(np.concatenate(x), np.concatenate(y), **kw)
        lab = collect_expert_labels(policy, make_env_fn, expert, E, seed=1_000_000 + 1000 * seed + 100 * t,
                                    max_labels=expert_labels // max(T, 1), wrap_vector=wrap_vector,
                                    state_fn=state_fn)
        x.append(lab.inputs.astype(np.float32))
        y.append(lab.expert_actions.astype(np.float32))
        returns[t], per_round[t] = lab.returns, lab.expert_queries
    policy = fit(np.concatenate(x), np.concatenate(y), **kw)
    return DaggerResult(policy, returns, per_round, int(per_round.sum()), T * E)
