"""Targeted interventions: search for the causal graph (input mask) of a graph-conditioned policy.

The graph is searched over K *groups* of policy inputs (default: the groups the policy was trained with,
:attr:`BCPolicy.groups`, else one group per input column); a group mask ``G`` (K,) switches its
columns on or off together. Both modes of de Haan et al. 2019 (Sec. 4.2) keep a linear energy model
``w`` (K,) and sample ``G ~ prod_k Bernoulli(sigmoid(w_k / tau))``:

**Policy execution** (``mode="policy"``, Algorithm 2): each iteration rolls out E episodes side by side
(one vector sub-env per episode, each with its own sampled ``G``), records their returns ``R``, and
refits ``w`` by ridge regression of the returns on ``G`` over all (G, R) pairs so far (both centered, i.e.
an unpenalized intercept; returns optionally standardized so ``tau`` is in units of their standard
deviation). The graph is the mode ``G_k = [w_k > 0]``, or with ``parsimony = c > 0`` the *sparse* mode
``G_k = [w_k > c * sd_k]``: the ridge fit is the posterior mean of a Bayesian linear regression (prior
``w ~ N(0, s^2 / alpha)``), ``sd_k`` its posterior standard deviation, and a group is kept only when the
returns say it helps (its posterior probability that ``w_k > 0`` exceeds ``Phi(c)``, ``Phi`` the standard
normal CDF); a group the returns cannot tell apart is dropped rather than kept on a coin flip (causal minimality).
Budget: ``iterations * episodes_per_iteration`` episodes.

**Expert query** (``mode="expert"``): each iteration rolls out E episodes under sampled graphs, and the
expert labels every visited state (from the env's true state, :mod:`deconf.il.expert_labels`; the label
budget ``expert_labels`` is split evenly over the iterations). Each graph is scored by the imitation
loss ``L(G) = mean ||pi(x * G, G) - a_expert||^2`` on all labeled states so far. With few groups
(``K <= exact_max_groups``) every one of the ``2^K`` graphs is scored and the graph is the exact
minimizer; otherwise ``score_graphs`` sampled graphs per iteration are scored and ``w`` is the ridge fit
of ``-L`` on ``G`` (its mode is the graph). In both cases ``w`` (the ridge fit over the scored graphs)
drives the sampling. Budget: expert labels and episodes, both recorded.

**Refit and guard** (``refit=``, ``guard_episodes > 0``): the search scores graphs through the
graph-conditioned policy, which may not need an input that a plain policy on that graph does (with a state
dim hidden, the previous action carries it). Given ``refit`` (a per-input mask -> a plain policy on exactly
those inputs), the result holds the refit at the chosen graph; with the guard, the refit at the search's
graph is compared with the refit on *all* inputs by the same intervention (policy: mean return of
``guard_episodes`` paired episodes; expert: imitation loss on the ``guard_labels`` states each refit visits,
labeled by the expert), and the better one is the final graph (:func:`guard_choice`). Its episodes and labels
count in the budget.

References
----------
de Haan, Jayaraman & Levine 2019, "Causal Confusion in Imitation Learning", Sec. 4.2.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorEnv
from tqdm.auto import tqdm

from deconf.il.bc import Groups, group_masks, validate_groups
from deconf.il.evaluate import evaluate
from deconf.il.validation import (check_array, check_callable, check_choice, check_flag, check_int, check_number,
                                  check_policy, check_seed)

MODES = ("policy", "expert")


@dataclass(frozen=True)
class MaskInterventionConfig:
    """Settings of :func:`mask_intervention`.

    Attributes
    ----------
    iterations : int
        Number of sample-rollout-refit rounds.
    tau : float
        Temperature of ``P(G_k = 1) = sigmoid(w_k / tau)``; smaller is greedier.
    episodes_per_iteration : int
        Episodes (each with its own sampled graph, run side by side in one vector env) per round.
    ridge_alpha : float
        L2 penalty of the ridge regression of returns (or negative losses) on graphs.
    standardize_returns : bool
        Divide centered returns (or losses) by their standard deviation before the fit (``tau`` becomes
        scale-free).
    eval_episodes : int
        If > 0, evaluate the current mode mask with this many episodes after every iteration (for the
        paper's Figure 3); results are cached per distinct mask, so this is cheap once the mode settles.
    eval_seed : int
        Seed of those evaluation episodes (the same episodes for every mask).
    seed : int
        Default seed when :func:`mask_intervention` is called without one.
    mode : {"policy", "expert"}
        Policy execution (returns) or expert query (imitation loss on expert-labeled visited states).
    expert_labels : int
        Expert-query budget: at most this many labeled states in total (split evenly over iterations).
    exact_max_groups : int
        Expert query scores all ``2^K`` graphs exactly when ``K <= exact_max_groups``.
    score_graphs : int
        Otherwise, graphs sampled (from the current distribution) and scored per iteration.
    parsimony : float
        Policy execution: keep group k only when ``w_k`` exceeds this many posterior standard deviations
        (:func:`energy_posterior_sd`); 0 is de Haan et al.'s mode ``[w_k > 0]``.
    guard_episodes : int
        With ``refit`` given and > 0: episodes per candidate of the guard (:func:`guard_choice`; 0: no guard).
    guard_labels : int
        Expert mode: expert labels per candidate of the guard (``guard_episodes`` episodes side by side).

    Raises
    ------
    ValueError
        For any field it cannot use, naming the field: a count below its minimum (``iterations``,
        ``episodes_per_iteration``, ``expert_labels``, ``score_graphs`` >= 1; ``eval_episodes``,
        ``exact_max_groups``, ``guard_episodes``, ``guard_labels`` >= 0) or not an integer, a negative seed, a
        ``tau`` or ``ridge_alpha`` that is not positive and finite, a negative ``parsimony``, an unknown ``mode``,
        and in expert mode fewer ``expert_labels`` than ``iterations``.
    """

    iterations: int = 30
    tau: float = 0.5
    episodes_per_iteration: int = 1
    ridge_alpha: float = 1.0
    standardize_returns: bool = True
    eval_episodes: int = 0
    eval_seed: int = 1_000_000
    seed: int = 0
    mode: str = "policy"
    expert_labels: int = 2000
    exact_max_groups: int = 6
    score_graphs: int = 64
    parsimony: float = 0.0
    guard_episodes: int = 0
    guard_labels: int = 1000

    def __post_init__(self) -> None:
        # every field: one ValueError naming it, whether its type or its value is wrong
        for name, minimum in (("iterations", 1), ("episodes_per_iteration", 1), ("eval_episodes", 0),
                              ("expert_labels", 1), ("exact_max_groups", 0), ("score_graphs", 1),
                              ("guard_episodes", 0), ("guard_labels", 0), ("seed", 0), ("eval_seed", 0)):
            _config_int(getattr(self, name), name, minimum)
        _config_number(self.tau, "tau", "a positive number", strict=True)
        _config_number(self.ridge_alpha, "ridge_alpha", "a positive number (the ridge penalty)", strict=True)
        _config_number(self.parsimony, "parsimony", "a finite number >= 0 (posterior standard deviations)")
        if not isinstance(self.standardize_returns, (bool, np.bool_)):
            raise ValueError(f"standardize_returns must be True or False; got {self.standardize_returns!r}")
        check_choice(self.mode, "mode", MODES)
        if self.mode == "expert" and self.expert_labels < self.iterations:
            raise ValueError(f"expert_labels ({self.expert_labels}) must be at least iterations ({self.iterations}): "
                             "the label budget is split over the iterations, and each needs one label")


def _config_int(value: object, name: str, minimum: int) -> None:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}; got {value!r}")


def _config_number(value: object, name: str, what: str, *, strict: bool = False) -> None:
    if (isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating))
            or not np.isfinite(value) or value < 0 or (strict and value == 0)):
        raise ValueError(f"{name} must be {what}; got {value!r}")


@dataclass(frozen=True)
class MaskResult:
    """Trace of a mask search (T iterations, E episodes per iteration, d inputs, K groups).

    Attributes
    ----------
    mask : numpy.ndarray of shape (d,)
        Final graph as a per-input mask (int 0/1).
    weights : numpy.ndarray of shape (K,)
        Final energy-model weights ``w`` (K = d when searching per input).
    sampled_masks : numpy.ndarray of shape (T, E, d)
        The per-input masks that were rolled out.
    returns : numpy.ndarray of shape (T, E)
        Their episode returns (expert mode: up to where the label budget stopped the episode).
    episode_seeds : numpy.ndarray of shape (T, E)
        Reset seeds of those episodes.
    mode_masks : numpy.ndarray of shape (T, d)
        Chosen graph (per input) after each iteration.
    weights_history : numpy.ndarray of shape (T, K)
        ``w`` after each iteration.
    mode_returns : numpy.ndarray of shape (T,)
        Mean return of the mode mask after each iteration (NaN when ``eval_episodes == 0``).
    mode : str
        ``"policy"`` or ``"expert"``.
    groups : tuple of tuple of int
        The K searched groups of input columns.
    group_mask : numpy.ndarray of shape (K,)
        Final graph over groups.
    episodes : int
        Episodes rolled out by the search (``T * E``; not counting ``eval_episodes``).
    expert_queries : int
        Expert labels spent (0 in policy mode).
    graphs, graph_losses : numpy.ndarray of shape (m, K) and (m,)
        Expert mode: the scored graphs and their final imitation losses (all ``2^K`` when exact).
    refit_mask : numpy.ndarray of shape (d,) or None
        With ``refit``: the graph of the final refit policy (``mask``, or all inputs when the guard chose them).
    refit_policy : callable or None
        With ``refit``: the plain policy refitted at ``refit_mask``.
    guard_scores : numpy.ndarray of shape (2,) or None
        When the guard ran: its score of [refit at ``mask``, refit on all inputs] (mean return, or imitation
        loss in expert mode).
    """

    mask: np.ndarray
    weights: np.ndarray
    sampled_masks: np.ndarray
    returns: np.ndarray
    episode_seeds: np.ndarray
    mode_masks: np.ndarray
    weights_history: np.ndarray
    mode_returns: np.ndarray
    mode: str = "policy"
    groups: Groups = ()
    group_mask: np.ndarray | None = None
    episodes: int = 0
    expert_queries: int = 0
    graphs: np.ndarray | None = None
    graph_losses: np.ndarray | None = None
    refit_mask: np.ndarray | None = None
    refit_policy: object = None
    guard_scores: np.ndarray | None = None


@dataclass(frozen=True)
class GuardResult:
    """What :func:`guard_choice` measured for m candidate policies.

    Attributes
    ----------
    best : int
        Index of the chosen candidate (highest mean return, or lowest imitation loss in expert mode).
    scores : numpy.ndarray of shape (m,)
    episodes : int
        Episodes rolled out (``m * episodes``).
    expert_queries : int
        Expert labels spent (0 in policy mode).
    """

    best: int
    scores: np.ndarray
    episodes: int
    expert_queries: int


def guard_choice(candidates: Sequence[Callable[[np.ndarray], np.ndarray]], make_env_fn: Callable[[], gym.Env],
                 *, mode: str = "policy", episodes: int = 8, expert_labels: int = 1000, seed: int = 0,
                 expert: object = None, wrap_vector: Callable[[VectorEnv], VectorEnv] | None = None,
                 state_fn: Callable[[gym.Env], np.ndarray] | None = None) -> GuardResult:
    """Choose among plain policies by the intervention itself, every candidate on the same episodes.

    Policy mode: the mean return over ``episodes`` episodes (reset seeds ``seed .. seed + episodes - 1``).
    Expert mode: each candidate is rolled out on those episodes until ``expert_labels`` of its states are
    labeled by the expert, and scored by its imitation loss ``mean ||pi(x) - a_expert||^2`` on them (the
    on-policy loss: where a copycat drifts, it is wrong). Ties go to the earlier candidate.

    Parameters
    ----------
    candidates : sequence of policies
        Each a callable, obs (n, d) -> actions (n, a), or an object with such a ``predict`` (e.g. a
        :class:`~deconf.il.bc.BCPolicy`; its ``predict`` is used).
    make_env_fn : callable
        Builds one environment whose observations are the policies' inputs (before ``wrap_vector``).

    Returns
    -------
    GuardResult
    """
    check_choice(mode, "mode", MODES)
    if mode == "expert" and expert is None:
        raise ValueError("mode='expert' needs an expert")
    if isinstance(candidates, (str, bytes)) or not hasattr(candidates, "__len__") or not candidates:
        raise ValueError("guard_choice needs at least one candidate policy (candidates)")
    # a policy's predict if it has one: a BCPolicy is a torch module, whose __call__ takes tensors
    acts = [check_policy(c, f"candidates[{i}]") for i, c in enumerate(candidates)]
    check_callable(make_env_fn, "make_env_fn")
    for name, v in (("episodes", episodes), ("expert_labels", expert_labels)):
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
            raise TypeError(f"{name} must be an integer; got {v!r}")
    if episodes < 1 or (mode == "expert" and expert_labels < 1):
        raise ValueError(f"the guard needs episodes >= 1 (and expert_labels >= 1 in expert mode); "
                         f"got {episodes}, {expert_labels}")
    seed = check_seed(seed)
    if mode == "expert":
        check_policy(expert, "expert")
    check_callable(wrap_vector, "wrap_vector", allow_none=True)
    check_callable(state_fn, "state_fn", allow_none=True)
    scores = np.empty(len(candidates))
    queries = 0
    for i, act in enumerate(acts):
        if mode == "policy":
            scores[i] = evaluate(act, make_env_fn, episodes, seed=seed, num_envs=episodes,
                                 wrap_vector=wrap_vector).mean
        else:
            from deconf.il.expert_labels import collect_expert_labels, true_state

            lab = collect_expert_labels(act, make_env_fn, expert, episodes, seed=seed, max_labels=expert_labels,
                                        state_fn=state_fn or true_state, wrap_vector=wrap_vector)
            queries += lab.expert_queries
            pred = np.asarray(act(lab.inputs), dtype=np.float64)
            scores[i] = float(((pred - lab.expert_actions) ** 2).mean())
    best = int(np.argmax(scores) if mode == "policy" else np.argmin(scores))
    return GuardResult(best, scores, len(candidates) * episodes, queries)


def fit_energy(masks: np.ndarray, returns: np.ndarray, *, ridge_alpha: float = 1.0,
               standardize: bool = True) -> np.ndarray:
    """Ridge regression of returns on masks with an unpenalized intercept.

    Parameters
    ----------
    masks : array-like of shape (n, d)
    returns : array-like of shape (n,)

    Returns
    -------
    numpy.ndarray of shape (d,)
        ``w = (Gc^T Gc + alpha I)^{-1} Gc^T Rc`` with centered ``Gc``, ``Rc`` (``Rc`` also scaled to
        unit std if ``standardize`` and the std is positive).
    """
    gc, rc = _centered(masks, returns, standardize, ridge_alpha)
    d = gc.shape[1]
    try:
        return np.linalg.solve(gc.T @ gc + ridge_alpha * np.eye(d), gc.T @ rc)
    except np.linalg.LinAlgError:
        raise ValueError(f"the energy fit is singular for these {len(gc)} masks with ridge_alpha={ridge_alpha}; "
                         "use ridge_alpha > 0") from None


def _centered(masks: np.ndarray, returns: np.ndarray, standardize: bool,
              ridge_alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """Centered masks (n, d) and centered (optionally unit-std) returns (n,) of the energy fit (arguments checked)."""
    masks = check_array(masks, "masks")
    returns = check_array(returns, "returns", ndim=1)
    if len(masks) != len(returns):
        raise ValueError(f"masks and returns must have the same number of rows; got {len(masks)} and {len(returns)}")
    check_number(ridge_alpha, "ridge_alpha", minimum=0.0)
    check_flag(standardize, "standardize")
    g = np.asarray(masks, dtype=np.float64)
    r = np.asarray(returns, dtype=np.float64)
    gc, rc = g - g.mean(0), r - r.mean()
    if standardize and rc.std() > 0:
        rc = rc / rc.std()
    return gc, rc


def energy_posterior_sd(masks: np.ndarray, returns: np.ndarray, weights: np.ndarray, *,
                        ridge_alpha: float = 1.0, standardize: bool = True) -> np.ndarray:
    """Posterior standard deviations of :func:`fit_energy`'s weights under the Bayesian reading of the ridge.

    With centered (and scaled) ``Gc``, ``Rc`` and noise variance ``s^2`` estimated from the residuals
    (``n - d - 1`` degrees of freedom), ``w | data ~ N(w_ridge, s^2 (Gc^T Gc + alpha I)^{-1})``.

    Parameters
    ----------
    masks : array-like of shape (n, d)
    returns : array-like of shape (n,)
    weights : array-like of shape (d,)
        :func:`fit_energy` of the same data and settings.

    Returns
    -------
    numpy.ndarray of shape (d,)
        ``inf`` where there are too few rows (n <= d + 1) to estimate ``s^2``.
    """
    gc, rc = _centered(masks, returns, standardize, ridge_alpha)
    n, d = gc.shape
    weights = check_array(weights, "weights", ndim=1)
    if len(weights) != d:
        raise ValueError(f"weights must have one entry per mask column ({d}); got {len(weights)}")
    if n <= d + 1:
        return np.full(d, np.inf)
    res = rc - gc @ np.asarray(weights, dtype=np.float64)
    s2 = float(res @ res) / (n - d - 1)
    try:
        return np.sqrt(s2 * np.diag(np.linalg.inv(gc.T @ gc + ridge_alpha * np.eye(d))))
    except np.linalg.LinAlgError:
        raise ValueError(f"the energy fit is singular for these {n} masks with ridge_alpha={ridge_alpha}; "
                         "use ridge_alpha > 0") from None


def imitation_losses(policy: object, inputs: np.ndarray, expert_actions: np.ndarray, graphs: np.ndarray,
                     groups: Groups, *, batch_rows: int = 65_536) -> np.ndarray:
    """Mean squared error to the expert's actions of the policy under each graph.

    Parameters
    ----------
    policy : graph-conditioned policy with ``predict(inputs (n, d), mask=(n, d'))``
    inputs : array-like of shape (N, d)
    expert_actions : array-like of shape (N, a)
    graphs : array-like of shape (m, K)
        Group masks.
    groups : tuple of tuple of int
        The K groups of the d' mask columns.

    Returns
    -------
    numpy.ndarray of shape (m,)
    """
    if not callable(getattr(policy, "predict", None)):
        raise TypeError(f"policy must have predict(inputs, mask=...) (a graph-conditioned policy); got "
                        f"{type(policy).__name__}")
    check_array(inputs, "inputs")
    check_array(expert_actions, "expert_actions")
    if len(inputs) != len(expert_actions):
        raise ValueError(f"inputs and expert_actions must have the same number of rows; got {len(inputs)} and "
                         f"{len(expert_actions)}")
    groups = validate_groups(groups, _mask_dim(policy))
    check_array(graphs, "graphs", width=len(groups))
    x, y = np.asarray(inputs, dtype=np.float32), np.asarray(expert_actions, dtype=np.float32)
    cols = group_masks(np.asarray(graphs, dtype=np.float32), groups, _mask_dim(policy))
    out = np.empty(len(cols))
    per = max(1, batch_rows // max(1, len(x)))
    for start in range(0, len(cols), per):
        block = cols[start:start + per]  # (b, d')
        xb = np.broadcast_to(x, (len(block), *x.shape)).reshape(-1, x.shape[1])
        mb = np.repeat(block, len(x), axis=0)
        pred = np.asarray(policy.predict(xb, mask=mb)).reshape(len(block), len(x), -1)  # type: ignore[attr-defined]
        out[start:start + len(block)] = ((pred - y) ** 2).mean(axis=(1, 2))
    return out


def _input_dim(make_env_fn: Callable[[], gym.Env], wrap_vector: Callable[[VectorEnv], VectorEnv] | None) -> int:
    """Width of the policy input: the (wrapped) vector env's single observation."""
    from deconf.il.vector_env import LeanVectorEnv

    envs = LeanVectorEnv([make_env_fn])
    envs = envs if wrap_vector is None else wrap_vector(envs)
    try:
        return int(envs.single_observation_space.shape[0])
    finally:
        envs.close()


def _check_graph_policy(policy: object) -> None:
    """``policy`` must be graph-conditioned: a ``predict(obs, mask=...)`` that takes a mask."""
    if not callable(getattr(policy, "predict", None)):
        raise TypeError(f"policy must be a graph-conditioned policy with predict(obs, mask=...) (e.g. "
                        f"train_bc(..., graph_conditioned=True)); got {type(policy).__name__}")
    if getattr(policy, "graph_conditioned", True) is False:
        raise ValueError("policy is not graph-conditioned, so it cannot be run under a graph; train it with "
                         "train_bc(..., graph_conditioned=True)")


def _mask_dim(policy: object) -> int:
    return int(getattr(policy, "mask_dim", getattr(policy, "input_dim")))


def _masked(policy: object, mask: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    return lambda obs: policy.predict(obs, mask=mask)  # type: ignore[attr-defined]


def evaluate_masks(policy: object, make_env_fn: Callable[[], gym.Env], masks: np.ndarray,
                   n_episodes: int = 10, *, seed: int = 0) -> np.ndarray:
    """Mean return of each mask (e.g. ``MaskResult.mode_masks``), evaluating each distinct mask once.

    Parameters
    ----------
    masks : array-like of shape (T, d)

    Returns
    -------
    numpy.ndarray of shape (T,)
    """
    _check_graph_policy(policy)
    width = _mask_dim(policy) if hasattr(policy, "mask_dim") or hasattr(policy, "input_dim") else None
    masks = check_array(masks, "masks", width=width)
    if not np.isin(masks, (0, 1)).all():
        raise ValueError("masks must hold 0/1 entries")
    cache: dict[tuple[int, ...], float] = {}
    out = np.empty(len(masks))
    for t, m in enumerate(np.asarray(masks, dtype=np.int64)):
        key = tuple(m.tolist())
        if key not in cache:
            cache[key] = evaluate(_masked(policy, m.astype(np.float32)), make_env_fn, n_episodes, seed=seed).mean
        out[t] = cache[key]
    return out


def _refit_policy(refit: Callable[[np.ndarray], object], mask: np.ndarray) -> object:
    """``refit(mask)``, which must be a policy: a callable (obs -> actions) or an object with ``predict``."""
    policy = refit(mask)
    try:
        check_policy(policy, "refit(mask)")
    except TypeError:
        raise TypeError(f"refit must return a policy (a callable obs -> actions, or an object with predict, e.g. "
                        f"refit_bc(...)); refit(mask) returned {type(policy).__name__}") from None
    return policy


class PolicyExecution:
    """Scoring by policy execution (de Haan et al. 2019, Algorithm 2): graphs are scored by their episodes' returns.

    Each round's E episodes run side by side (sub-env e runs episode e with graph ``g[e]`` and reset seed
    ``seed + e``); ``w`` (K,) is the ridge fit of every return so far on its graph (:func:`fit_energy`), and the
    graph is the mode ``[w_k > 0]`` or, with ``config.parsimony = c > 0``, the sparse mode
    ``[w_k > c * sd_k]`` (:func:`energy_posterior_sd`).

    Parameters
    ----------
    config : MaskInterventionConfig
    n_groups : int
        K, the number of searched groups.
    make_env_fn : callable
        Builds one environment whose observations are the policy inputs.
    wrap_vector : callable, optional
        Wraps the vector env (e.g. appends z), as in :func:`~deconf.il.evaluate.evaluate`.

    Attributes
    ----------
    mode : str
        ``"policy"``.
    weights : numpy.ndarray of shape (K,)
        The current energy weights ``w``.
    group_mode : numpy.ndarray of shape (K,)
        The current graph over groups (int 0/1).
    expert_queries : int
        Always 0.
    """

    mode = "policy"

    def __init__(self, config: MaskInterventionConfig, n_groups: int, make_env_fn: Callable[[], gym.Env],
                 wrap_vector: Callable[[VectorEnv], VectorEnv] | None = None) -> None:
        self.config, self.make_env_fn, self.wrap_vector = config, make_env_fn, wrap_vector
        self.weights = np.zeros(n_groups)
        self.group_mode = np.zeros(n_groups, dtype=np.int64)
        self.expert_queries = 0
        self._graphs: list[np.ndarray] = []
        self._returns: list[np.ndarray] = []

    def rollout(self, act: Callable[[np.ndarray], np.ndarray], episodes: int,
                seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Run ``episodes`` episodes of ``act`` side by side; returns their returns (E,) and reset seeds (E,)."""
        res = evaluate(act, self.make_env_fn, episodes, seed=seed, num_envs=episodes, wrap_vector=self.wrap_vector)
        self._returns.append(np.asarray(res.returns, dtype=np.float64))
        return res.returns, res.seeds

    def update(self, graphs: np.ndarray, probs: np.ndarray, rng: np.random.Generator) -> None:
        """Refit ``w`` on every (graph, return) pair so far, with the round's graphs (E, K) just rolled out."""
        self._graphs.append(graphs)
        g_seen, r_seen = np.concatenate(self._graphs), np.concatenate(self._returns)
        cfg = self.config
        self.weights = fit_energy(g_seen, r_seen, ridge_alpha=cfg.ridge_alpha, standardize=cfg.standardize_returns)
        threshold = 0.0
        if cfg.parsimony > 0:
            threshold = cfg.parsimony * energy_posterior_sd(g_seen, r_seen, self.weights, ridge_alpha=cfg.ridge_alpha,
                                                            standardize=cfg.standardize_returns)
        self.group_mode = (self.weights > threshold).astype(np.int64)

    def scored(self) -> dict[str, np.ndarray | None]:
        """The scored graphs and their losses for :class:`MaskResult` (none: returns score the rolled-out graphs)."""
        return {"graphs": None, "graph_losses": None}


class ExpertQuery:
    """Scoring by expert query: graphs are scored by their imitation loss on expert-labeled visited states.

    Each round's E episodes run under the sampled graphs until ``config.expert_labels // T`` states are labeled
    by the expert (:func:`~deconf.il.expert_labels.collect_expert_labels`); every scored graph's loss
    ``L(G) = mean ||pi(x * G, G) - a_expert||^2`` over all labeled states so far (:func:`imitation_losses`) is
    recomputed. With ``K <= config.exact_max_groups`` all ``2^K`` graphs are scored and the graph is the exact
    minimizer; otherwise ``config.score_graphs`` graphs sampled per round join the scored set and the graph is the
    mode of ``w``. ``w`` (K,) is the ridge fit of ``-L`` on the scored graphs.

    Parameters
    ----------
    config : MaskInterventionConfig
    groups : tuple of tuple of int
        The K searched groups of the d' mask columns.
    policy : graph-conditioned policy
        Scored under each graph (``predict(inputs, mask=...)``).
    make_env_fn : callable
        Builds one environment whose observations are the policy inputs.
    expert : policy
        Maps true full observations (m, p) to actions (m, a).
    iterations : int
        T, the rounds the label budget is split over.
    wrap_vector : callable, optional
        Wraps the vector env, as in :func:`~deconf.il.evaluate.evaluate`.
    state_fn : callable, optional
        Reads a sub-env's true full observation (default :func:`~deconf.il.expert_labels.true_state`).

    Attributes
    ----------
    mode : str
        ``"expert"``.
    weights : numpy.ndarray of shape (K,)
        The current energy weights ``w`` (zeros until the first label).
    group_mode : numpy.ndarray of shape (K,)
        The current graph over groups (int 0/1).
    expert_queries : int
        Expert labels spent so far.
    graphs, losses : numpy.ndarray of shape (m, K) and (m,)
        The scored graphs and their current imitation losses.
    """

    mode = "expert"

    def __init__(self, config: MaskInterventionConfig, groups: Groups, policy: object,
                 make_env_fn: Callable[[], gym.Env], expert: object, iterations: int,
                 wrap_vector: Callable[[VectorEnv], VectorEnv] | None = None,
                 state_fn: Callable[[gym.Env], np.ndarray] | None = None) -> None:
        from deconf.il.expert_labels import true_state

        K = len(groups)
        self.config, self.groups, self.policy, self.expert = config, groups, policy, expert
        self.make_env_fn, self.wrap_vector, self.state_fn = make_env_fn, wrap_vector, state_fn or true_state
        self.weights = np.zeros(K)
        self.group_mode = np.zeros(K, dtype=np.int64)
        self.expert_queries = 0
        self.exact = K <= config.exact_max_groups
        self._all = np.array(list(itertools.product([0, 1], repeat=K)), dtype=np.int64) if self.exact else None
        self.graphs = np.zeros((0, K), dtype=np.int64)
        self.losses = np.zeros(0)
        self._per_round = config.expert_labels // max(iterations, 1)
        self._inputs: list[np.ndarray] = []
        self._actions: list[np.ndarray] = []

    def rollout(self, act: Callable[[np.ndarray], np.ndarray], episodes: int,
                seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Roll out ``act`` and label the visited states; returns the episodes' returns (E,) (up to where the label
        budget stopped them) and reset seeds (E,)."""
        from deconf.il.expert_labels import collect_expert_labels

        lab = collect_expert_labels(act, self.make_env_fn, self.expert, episodes, seed=seed,
                                    max_labels=self._per_round, state_fn=self.state_fn, wrap_vector=self.wrap_vector)
        self.expert_queries += lab.expert_queries
        self._inputs.append(lab.inputs)
        self._actions.append(lab.expert_actions)
        return lab.returns, lab.seeds

    def update(self, graphs: np.ndarray, probs: np.ndarray, rng: np.random.Generator) -> None:
        """Rescore the graphs on every label so far, with the round's graphs (E, K) and sampling probabilities (K,)."""
        cfg = self.config
        x_all, y_all = np.concatenate(self._inputs), np.concatenate(self._actions)
        if self.exact:
            self.graphs = self._all
        else:
            new = (rng.random((cfg.score_graphs, len(probs))) < probs).astype(np.int64)
            self.graphs = np.unique(np.concatenate([self.graphs, graphs, new]), axis=0)
        if len(x_all):
            self.losses = imitation_losses(self.policy, x_all, y_all, self.graphs, self.groups)
            self.weights = fit_energy(self.graphs, -self.losses, ridge_alpha=cfg.ridge_alpha,
                                      standardize=cfg.standardize_returns)
            self.group_mode = (self.graphs[int(np.argmin(self.losses))] if self.exact
                               else (self.weights > 0).astype(np.int64))

    def scored(self) -> dict[str, np.ndarray | None]:
        """The scored graphs and their final imitation losses for :class:`MaskResult`."""
        return {"graphs": self.graphs, "graph_losses": self.losses}


def mask_intervention(
    policy: object,
    make_env_fn: Callable[[], gym.Env],
    config: MaskInterventionConfig = MaskInterventionConfig(),
    *,
    seed: int | None = None,
    progress: bool = True,
    wrap_vector: Callable[[VectorEnv], VectorEnv] | None = None,
    mode: str | None = None,
    expert: object = None,
    groups: Sequence[Sequence[int]] | None = None,
    state_fn: Callable[[gym.Env], np.ndarray] | None = None,
    refit: Callable[[np.ndarray], Callable[[np.ndarray], np.ndarray]] | None = None,
    mode_cache: dict[tuple[int, ...], float] | None = None,
) -> MaskResult:
    """Learn which policy inputs to use by policy execution or expert query (see module doc).

    Parameters
    ----------
    policy : graph-conditioned policy
        With ``predict(obs (n, d), mask=(n, d')) -> (n, a)`` (a graph-conditioned :class:`BCPolicy`).
    make_env_fn : callable
        Builds one environment whose observations are the policy inputs (before z).
    config : MaskInterventionConfig
    seed : int, optional
        Seeds the graph sampling and the episode reset seeds; ``config.seed`` if None.
    progress : bool
        tqdm bar over iterations.
    wrap_vector : callable, optional
        Passed to :func:`~deconf.il.evaluate.evaluate` (e.g. z appended for all sub-envs in one batch).
    mode : {"policy", "expert"}, optional
        Overrides ``config.mode``.
    expert : policy, optional
        Expert mode: maps true full observations (m, p) to actions (e.g. :func:`~deconf.il.expert.load_expert`).
    groups : sequence of sequence of int, optional
        Partition of the d' mask columns to search over; default ``policy.groups``, else one per column.
    state_fn : callable, optional
        Expert mode: reads a sub-env's true full observation (default
        :func:`~deconf.il.expert_labels.true_state`).
    refit : callable, optional
        Per-input mask (d,) -> a plain policy (obs -> actions) on exactly those inputs; the result then holds
        the refit at the final graph, and with ``config.guard_episodes > 0`` the guard chooses between the
        refit at the search's graph and the refit on all inputs (module doc).
    mode_cache : dict, optional
        The mean returns of the per-iteration mode evaluations (``config.eval_episodes`` > 0), by per-input mask;
        read and filled, so searches of the same policy in the same environment with the same ``eval_episodes``
        and ``eval_seed`` (e.g. both modes) evaluate each graph once. The caller keeps one dict per such setting.

    Returns
    -------
    MaskResult

    Raises
    ------
    TypeError
        If ``policy`` has no ``predict``, ``config`` is not a :class:`MaskInterventionConfig`, a function argument
        (``make_env_fn``, ``wrap_vector``, ``state_fn``, ``refit``, ``expert``) is not callable, or ``refit``
        returns something that is not a policy.
    ValueError
        If ``policy`` is not graph-conditioned, ``mode`` is unknown, expert mode lacks an ``expert`` or has fewer
        labels than iterations, ``seed`` is negative, or ``groups`` do not partition the mask columns.

    Examples
    --------
    On the copycat env (:mod:`deconf.il.copycat`) the learner sees ``[o_t, a_{t-1}]`` and the right graph keeps
    the sensor and drops the previous action. A graph-conditioned BC on 20 demonstrations:

    >>> import tempfile
    >>> from deconf.il.bc import train_bc
    >>> from deconf.il.copycat import ENV_ID, LEAK_DROP_DIMS, CopycatExpert
    >>> from deconf.il.demonstrations import generate_demonstrations
    >>> from deconf.il.envs import make_env
    >>> from deconf.il.mask_intervention import MaskInterventionConfig, mask_intervention
    >>> with tempfile.TemporaryDirectory() as root:
    ...     demos = generate_demonstrations(CopycatExpert(), 20, seed=0, env_id=ENV_ID, dataset_id="doc/copycat-v0",
    ...                                     root=root, progress=False)
    >>> x = demos.inputs(LEAK_DROP_DIMS, prev_action=True)
    >>> policy = train_bc(x, demos.actions, epochs=20, hidden=(64, 64), members=1, graph_conditioned=True, seed=0,
    ...                   progress=False)
    >>> env_fn = lambda: make_env(ENV_ID, drop_dims=LEAK_DROP_DIMS, prev_action=True)

    Policy execution: 4 rounds of 4 episodes under sampled graphs, the returns fitted on the graphs:

    >>> out = mask_intervention(policy, env_fn, MaskInterventionConfig(iterations=4, episodes_per_iteration=4),
    ...                         seed=0, progress=False)
    >>> out.mask.tolist(), out.groups, out.episodes, out.expert_queries, out.returns.shape
    ([1, 0], ((0,), (1,)), 16, 0, (4, 4))

    Expert query: the expert labels the visited states and all 4 graphs are scored by their imitation loss:

    >>> cfg = MaskInterventionConfig(mode="expert", iterations=3, episodes_per_iteration=4, expert_labels=600)
    >>> out = mask_intervention(policy, env_fn, cfg, expert=CopycatExpert(), seed=0, progress=False)
    >>> out.mask.tolist(), out.graphs.shape, 0 < out.expert_queries <= 600
    ([1, 0], (4, 2), True)
    """
    _check_graph_policy(policy)
    check_callable(make_env_fn, "make_env_fn")
    if not isinstance(config, MaskInterventionConfig):
        raise TypeError(f"config must be a MaskInterventionConfig; got {type(config).__name__}")
    if seed is not None:
        seed = check_seed(seed)
    check_flag(progress, "progress")
    check_callable(wrap_vector, "wrap_vector", allow_none=True)
    mode = config.mode if mode is None else check_choice(mode, "mode", MODES)
    if mode == "expert":
        if expert is None:
            raise ValueError("mode='expert' needs an expert")
        check_policy(expert, "expert")
        if config.expert_labels < config.iterations:
            raise ValueError(f"config.expert_labels ({config.expert_labels}) must be at least config.iterations "
                             f"({config.iterations}) in expert mode: each iteration needs one label")
    check_callable(state_fn, "state_fn", allow_none=True)
    check_callable(refit, "refit", allow_none=True)
    seed = config.seed if seed is None else seed
    rng = np.random.default_rng(seed)
    venv = {"wrap_vector": wrap_vector}
    d = _mask_dim(policy) if hasattr(policy, "input_dim") else _input_dim(make_env_fn, wrap_vector)
    if groups is None:
        groups = getattr(policy, "groups", None) or [[i] for i in range(d)]
    groups = validate_groups(groups, d)
    K = len(groups)
    T, E = config.iterations, config.episodes_per_iteration
    scoring: PolicyExecution | ExpertQuery = (
        PolicyExecution(config, K, make_env_fn, wrap_vector) if mode == "policy"
        else ExpertQuery(config, groups, policy, make_env_fn, expert, T, wrap_vector, state_fn))
    sampled = np.zeros((T, E, d), dtype=np.int64)
    returns = np.zeros((T, E))
    seeds = np.zeros((T, E), dtype=np.int64)
    modes = np.zeros((T, d), dtype=np.int64)
    w_hist = np.zeros((T, K))
    mode_returns = np.full(T, np.nan)
    if mode_cache is not None and not isinstance(mode_cache, dict):
        raise TypeError(f"mode_cache must be a dict (mask tuple -> mean return) or None; got {type(mode_cache).__name__}")
    eval_cache: dict[tuple[int, ...], float] = {} if mode_cache is None else mode_cache
    bar = tqdm(range(T), desc=f"mask intervention ({mode})", disable=not progress, leave=False)
    for t in bar:
        p = 1.0 / (1.0 + np.exp(-scoring.weights / config.tau))
        g = (rng.random((E, K)) < p).astype(np.int64)
        cols = group_masks(g, groups, d)
        s = int(rng.integers(2**31 - E))
        sampled[t] = cols
        returns[t], seeds[t] = scoring.rollout(_masked(policy, cols.astype(np.float32)), E, s)
        scoring.update(g, p, rng)
        w_hist[t], modes[t] = scoring.weights, group_masks(scoring.group_mode, groups, d)
        if config.eval_episodes > 0:
            key = tuple(modes[t].tolist())
            if key not in eval_cache:
                eval_cache[key] = evaluate(_masked(policy, modes[t].astype(np.float32)), make_env_fn,
                                           config.eval_episodes, seed=config.eval_seed, **venv).mean
            mode_returns[t] = eval_cache[key]
        bar.set_postfix(mode="".join(map(str, scoring.group_mode)))
    w, g_mode, queries = scoring.weights, scoring.group_mode, scoring.expert_queries
    mask = modes[-1].copy() if T else np.zeros(d, dtype=np.int64)
    episodes, refit_mask, refit_policy, guard_scores = T * E, None, None, None
    if refit is not None:
        refit_mask, refit_policy = mask, _refit_policy(refit, mask)
        full = np.ones(d, dtype=np.int64)
        if config.guard_episodes > 0 and not np.array_equal(mask, full):
            candidates = [refit_policy, _refit_policy(refit, full)]
            guard = guard_choice(candidates, make_env_fn, mode=mode, episodes=config.guard_episodes,
                                 expert_labels=config.guard_labels,
                                 seed=int(rng.integers(2**31 - 1 - config.guard_episodes)),
                                 expert=expert, wrap_vector=wrap_vector, state_fn=state_fn)
            refit_policy, guard_scores = candidates[guard.best], guard.scores
            refit_mask = full if guard.best == 1 else mask
            episodes, queries = episodes + guard.episodes, queries + guard.expert_queries
    return MaskResult(mask=mask, weights=w,
                      sampled_masks=sampled, returns=returns, episode_seeds=seeds, mode_masks=modes,
                      weights_history=w_hist, mode_returns=mode_returns, mode=mode, groups=groups,
                      group_mask=g_mode.copy(), episodes=episodes, expert_queries=queries, **scoring.scored(),
                      refit_mask=refit_mask, refit_policy=refit_policy, guard_scores=guard_scores)

