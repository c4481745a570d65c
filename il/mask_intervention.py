"""Policy-execution intervention: search for the causal graph (input mask) of a graph-conditioned policy.

de Haan et al. 2019, Algorithm 2 ("policy execution intervention") with a linear energy model:

1. ``w = 0`` (one weight per policy input, d).
2. Each iteration, per episode, sample a mask ``G ~ prod_i Bernoulli(sigmoid(w_i / tau))``, roll out
   ``policy.predict(obs, mask=G)`` for one episode and record its return ``R`` (the episodes of an
   iteration run side by side in one vector env, each with its own mask).
3. Refit ``w`` by ridge regression of the returns on ``G`` over all (G, R) pairs collected so far
   (both centered, i.e. an unpenalized intercept; returns optionally standardized so ``tau`` is in
   units of the return's standard deviation).
4. After the last iteration, the graph is the mode of the sampling distribution: ``G_i = [w_i > 0]``.

References
----------
de Haan, Jayaraman & Levine 2019, "Causal Confusion in Imitation Learning", Sec. 4.2.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from deconf.il.evaluate import evaluate


@dataclass(frozen=True)
class MaskInterventionConfig:
    """Settings of :func:`mask_intervention`.

    Attributes
    ----------
    iterations : int
        Number of sample-rollout-refit rounds.
    tau : float
        Temperature of ``P(G_i = 1) = sigmoid(w_i / tau)``; smaller is greedier.
    episodes_per_iteration : int
        Episodes (each with its own sampled mask) per round.
    ridge_alpha : float
        L2 penalty of the ridge regression of returns on masks.
    standardize_returns : bool
        Divide centered returns by their standard deviation before the fit (``tau`` becomes scale-free).
    eval_episodes : int
        If > 0, evaluate the current mode mask with this many episodes after every iteration (for the
        paper's Figure 3); results are cached per distinct mask, so this is cheap once the mode settles.
    eval_seed : int
        Seed of those evaluation episodes (the same episodes for every mask).
    seed : int
        Default seed when :func:`mask_intervention` is called without one.
    """

    iterations: int = 30
    tau: float = 0.5
    episodes_per_iteration: int = 1
    ridge_alpha: float = 1.0
    standardize_returns: bool = True
    eval_episodes: int = 0
    eval_seed: int = 1_000_000
    seed: int = 0


@dataclass(frozen=True)
class MaskResult:
    """Trace of a mask search (T iterations, E episodes per iteration, d inputs).

    Attributes
    ----------
    mask : numpy.ndarray of shape (d,)
        Final mode mask, ``w > 0`` (int 0/1).
    weights : numpy.ndarray of shape (d,)
        Final energy-model weights ``w``.
    sampled_masks : numpy.ndarray of shape (T, E, d)
        The masks that were rolled out.
    returns : numpy.ndarray of shape (T, E)
        Their episode returns.
    episode_seeds : numpy.ndarray of shape (T, E)
        Reset seeds of those episodes.
    mode_masks : numpy.ndarray of shape (T, d)
        Mode mask after each iteration's refit.
    weights_history : numpy.ndarray of shape (T, d)
        ``w`` after each iteration's refit.
    mode_returns : numpy.ndarray of shape (T,)
        Mean return of the mode mask after each iteration (NaN when ``eval_episodes == 0``).
    """

    mask: np.ndarray
    weights: np.ndarray
    sampled_masks: np.ndarray
    returns: np.ndarray
    episode_seeds: np.ndarray
    mode_masks: np.ndarray
    weights_history: np.ndarray
    mode_returns: np.ndarray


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
    g = np.asarray(masks, dtype=np.float64)
    r = np.asarray(returns, dtype=np.float64)
    gc, rc = g - g.mean(0), r - r.mean()
    if standardize and rc.std() > 0:
        rc = rc / rc.std()
    d = g.shape[1]
    return np.linalg.solve(gc.T @ gc + ridge_alpha * np.eye(d), gc.T @ rc)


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
    cache: dict[tuple[int, ...], float] = {}
    out = np.empty(len(masks))
    for t, m in enumerate(np.asarray(masks, dtype=np.int64)):
        key = tuple(m.tolist())
        if key not in cache:
            cache[key] = evaluate(_masked(policy, m.astype(np.float32)), make_env_fn, n_episodes, seed=seed).mean
        out[t] = cache[key]
    return out


def mask_intervention(
    policy: object,
    make_env_fn: Callable[[], gym.Env],
    config: MaskInterventionConfig = MaskInterventionConfig(),
    *,
    seed: int | None = None,
    progress: bool = True,
    substitution: object = None,
    base_dims: Sequence[int] | None = None,
) -> MaskResult:
    """Learn which policy inputs to use by executing the graph-conditioned policy (see module doc).

    Parameters
    ----------
    policy : graph-conditioned policy
        With ``predict(obs (n, d), mask=(n, d)) -> (n, a)`` (a graph-conditioned :class:`BCPolicy`).
    make_env_fn : callable
        Builds one environment whose observations are the policy inputs (d,).
    config : MaskInterventionConfig
    seed : int, optional
        Seeds the mask sampling and the episode reset seeds; ``config.seed`` if None.
    progress : bool
        tqdm bar over iterations.
    substitution, base_dims
        Passed to :func:`~deconf.il.evaluate.evaluate` (z appended for all sub-envs in one batch).

    Returns
    -------
    MaskResult
    """
    seed = config.seed if seed is None else seed
    rng = np.random.default_rng(seed)
    venv = {"substitution": substitution, "base_dims": base_dims}
    d = (int(policy.input_dim) if hasattr(policy, "input_dim")
         else int(make_env_fn().observation_space.shape[0]) + int(getattr(substitution, "latent_dim", 0) or 0))
    T, E = config.iterations, config.episodes_per_iteration
    w = np.zeros(d)
    sampled = np.zeros((T, E, d), dtype=np.int64)
    returns = np.zeros((T, E))
    seeds = np.zeros((T, E), dtype=np.int64)
    modes = np.zeros((T, d), dtype=np.int64)
    w_hist = np.zeros((T, d))
    mode_returns = np.full(T, np.nan)
    eval_cache: dict[tuple[int, ...], float] = {}
    bar = tqdm(range(T), desc="mask intervention", disable=not progress, leave=False)
    for t in bar:
        p = 1.0 / (1.0 + np.exp(-w / config.tau))
        g = (rng.random((E, d)) < p).astype(np.int64)
        s = int(rng.integers(2**31 - E))
        # one sub-env per episode, so env e always runs episode e with mask g[e] and seed s + e
        res = evaluate(_masked(policy, g.astype(np.float32)), make_env_fn, E, seed=s, num_envs=E, **venv)
        sampled[t], returns[t], seeds[t] = g, res.returns, res.seeds
        w = fit_energy(sampled[: t + 1].reshape(-1, d), returns[: t + 1].reshape(-1),
                       ridge_alpha=config.ridge_alpha, standardize=config.standardize_returns)
        w_hist[t], modes[t] = w, (w > 0).astype(np.int64)
        if config.eval_episodes > 0:
            key = tuple(modes[t].tolist())
            if key not in eval_cache:
                eval_cache[key] = evaluate(_masked(policy, modes[t].astype(np.float32)), make_env_fn,
                                           config.eval_episodes, seed=config.eval_seed, **venv).mean
            mode_returns[t] = eval_cache[key]
        bar.set_postfix(mode="".join(map(str, modes[t])))
    return MaskResult(mask=modes[-1].copy() if T else np.zeros(d, dtype=np.int64), weights=w,
                      sampled_masks=sampled, returns=returns, episode_seeds=seeds, mode_masks=modes,
                      weights_history=w_hist, mode_returns=mode_returns)
