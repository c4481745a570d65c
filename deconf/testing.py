"""Seeded synthetic data with known truth, and the model contract as a checker (like ``arviz_base.testing`` and
scikit-learn's ``check_estimator``).

Every generator takes ``seed`` (keyword-only), returns a :class:`SyntheticData` ``(x, z, params)`` (or, for
episodes, an :class:`EpisodeData`) and is deterministic: the same arguments give the same arrays on every platform
(numpy's PCG64 generator).

>>> from deconf.testing import ppca_data
>>> x, z, params = ppca_data(500, 10, 3, seed=0)
>>> x.shape, z.shape, params["W"].shape
((500, 10), (500, 3), (10, 3))

:func:`check_factor_model` runs the contract every factor model follows (shapes, seeds, masks, saving, errors,
the Pyro sites, and for sequence models episodes, the online filter and causality) and raises ``AssertionError``
naming the first check that fails; :func:`factor_model_checks` yields the same checks one by one. The checker
imports torch, Pyro and :mod:`deconf.models` only when called.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Iterator
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "SyntheticData", "EpisodeData", "ppca_data", "nonlinear_data", "poisson_factor_data", "lgssm_data",
    "check_factor_model", "factor_model_checks",
]  # fmt: skip


class SyntheticData(NamedTuple):
    """Data drawn from a known factor model.

    Attributes
    ----------
    x : ndarray of shape (n, p), float64
        The observations.
    z : ndarray of shape (n, k), float64
        The true local latents.
    params : dict of str to ndarray
        The true global parameters (documented by each generator).
    """

    x: np.ndarray
    z: np.ndarray
    params: dict[str, np.ndarray]


def _check_sizes(n: int, p: int, k: int) -> None:
    for name, v in (("n", n), ("p", p), ("k", k)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be a positive integer; got {v!r}")
    if p < 2:
        raise ValueError(f"p must be at least 2; got {p}")


def ppca_data(
    n: int = 500,
    p: int = 10,
    k: int = 2,
    *,
    seed: int = 0,
    noise: float = 0.5,
    heteroscedastic: bool = False,
) -> SyntheticData:
    """Draw from probabilistic PCA: ``z_i ~ N(0, I_k)``, ``x_i = W z_i + mu + eps_i``.

    Parameters
    ----------
    n, p, k : int
        Rows, features and latent factors.
    seed : int
        Seed of the generator.
    noise : float
        Noise standard deviation (the geometric mean across features when ``heteroscedastic``).
    heteroscedastic : bool
        False: ``eps_ij ~ N(0, noise^2)``, the PPCA model. True: feature j has its own standard deviation
        ``noise * exp(u_j)``, ``u_j`` evenly spaced on [-1.5, 1.5] in a random order (a factor of 20 between the
        noisiest and the quietest feature), the factor-analysis model that isotropic PPCA misspecifies.

    Returns
    -------
    SyntheticData
        ``x`` (n, p), ``z`` (n, k), ``params`` with ``"W"`` (p, k) with entries N(0, 1), ``"mean"`` (p,) and
        ``"noise_std"`` (p,).

    References
    ----------
    Tipping, M. E. & Bishop, C. M. (1999). Probabilistic principal component analysis. JRSS B 61(3).
    """
    _check_sizes(n, p, k)
    if not noise > 0:
        raise ValueError(f"noise must be positive; got {noise!r}")
    rng = np.random.default_rng(seed)
    w = rng.standard_normal((p, k))
    mu = rng.standard_normal(p)
    if heteroscedastic:
        std = noise * np.exp(rng.permutation(np.linspace(-1.5, 1.5, p)))
    else:
        std = np.full(p, float(noise))
    z = rng.standard_normal((n, k))
    x = z @ w.T + mu + rng.standard_normal((n, p)) * std
    return SyntheticData(x, z, {"W": w, "mean": mu, "noise_std": std})


def nonlinear_data(
    n: int = 500,
    p: int = 10,
    k: int = 1,
    *,
    seed: int = 0,
    noise: float = 0.1,
    hidden: int = 16,
    strength: float = 3.0,
) -> SyntheticData:
    """Draw from a random nonlinear decoder: ``z_i ~ N(0, I_k)``, ``x_i = B tanh(A z_i + a) + b + eps_i``.

    A one-hidden-layer tanh network with large input weights folds a k-dimensional manifold through the
    p-dimensional space, which a linear model (PPCA) with k factors cannot follow and a VAE with k latents can.

    Parameters
    ----------
    n, p, k : int
        Rows, features and latent factors.
    seed : int
        Seed of the generator.
    noise : float
        Standard deviation of the Gaussian noise ``eps_ij``.
    hidden : int
        Width of the decoder's hidden layer.
    strength : float
        Scale of the input weights ``A`` (entries N(0, strength^2 / k)): larger is more nonlinear.

    Returns
    -------
    SyntheticData
        ``x`` (n, p), ``z`` (n, k), ``params`` with ``"A"`` (hidden, k), ``"a"`` (hidden,), ``"B"`` (p, hidden)
        with entries N(0, 1 / hidden) (features of unit scale), ``"b"`` (p,) and ``"noise_std"`` (p,).
    """
    _check_sizes(n, p, k)
    if not noise > 0:
        raise ValueError(f"noise must be positive; got {noise!r}")
    rng = np.random.default_rng(seed)
    a_w = rng.standard_normal((hidden, k)) * strength / np.sqrt(k)
    a_b = rng.standard_normal(hidden)
    b_w = rng.standard_normal((p, hidden)) / np.sqrt(hidden)
    b_b = rng.standard_normal(p) * 0.5
    z = rng.standard_normal((n, k))
    x = np.tanh(z @ a_w.T + a_b) @ b_w.T + b_b + noise * rng.standard_normal((n, p))
    return SyntheticData(x, z, {"A": a_w, "a": a_b, "B": b_w, "b": b_b, "noise_std": np.full(p, float(noise))})


def poisson_factor_data(
    n: int = 500,
    p: int = 10,
    k: int = 2,
    *,
    seed: int = 0,
    shape: float = 0.3,
    rate: float = 0.3,
) -> SyntheticData:
    """Draw from Poisson factorization: ``theta_ik, beta_kj ~ Gamma(shape, rate)``, ``x_ij ~ Poisson(theta_i . beta_j)``.

    Parameters
    ----------
    n, p, k : int
        Rows (users), features (items) and latent factors.
    seed : int
        Seed of the generator.
    shape, rate : float
        Gamma prior of both the local weights theta and the global loadings beta (shape 0.3 and rate 0.3
        as in Gopalan et al. 2015: sparse, heavy-tailed weights).

    Returns
    -------
    SyntheticData
        ``x`` (n, p) of non-negative integer counts stored as float64, ``z`` = theta (n, k), ``params`` with
        ``"beta"`` (k, p) and ``"rate"`` (n, p), the Poisson means.

    References
    ----------
    Gopalan, P., Hofman, J. M. & Blei, D. M. (2015). Scalable recommendation with hierarchical Poisson
    factorization. UAI.

    Examples
    --------
    >>> import numpy as np
    >>> from deconf.testing import poisson_factor_data
    >>> x, theta, params = poisson_factor_data(100, 6, 2, seed=0)
    >>> x.shape, bool((x >= 0).all() and (x == np.round(x)).all()), params["beta"].shape
    ((100, 6), True, (2, 6))
    """
    _check_sizes(n, p, k)
    if not (shape > 0 and rate > 0):
        raise ValueError(f"shape and rate must be positive; got {shape!r}, {rate!r}")
    rng = np.random.default_rng(seed)
    beta = rng.gamma(shape, 1.0 / rate, size=(k, p))
    theta = rng.gamma(shape, 1.0 / rate, size=(n, k))
    lam = theta @ beta
    x = rng.poisson(lam).astype(np.float64)
    return SyntheticData(x, theta, {"beta": beta, "rate": lam})


# ---------------------------------------------------------------------------------------------- episodes
class EpisodeData(NamedTuple):
    """Episodes drawn from a known state-space model, stacked in time order.

    Attributes
    ----------
    x : ndarray of shape (N, p), float64
        The rows of every episode.
    z : ndarray of shape (N, k), float64
        The true latent states.
    episode_starts : ndarray of shape (N,), bool
        True on each episode's first row.
    params : dict of str to ndarray
        The true parameters (documented by each generator).
    """

    x: np.ndarray
    z: np.ndarray
    episode_starts: np.ndarray
    params: dict[str, np.ndarray]


def lgssm_data(num_episodes: int = 12, length: int = 60, p: int = 6, k: int = 2, *, seed: int = 0) -> EpisodeData:
    """Draw episodes of a stable linear-Gaussian state-space model: ``z_t = A z_{t-1} + w_t``, ``x_t = C z_t + 1 + e_t``.

    ``A`` is block diagonal with damped rotations (modulus 0.97, angles evenly spaced on [0.15, 0.4]), so the
    latent must be tracked over time; ``z_1 ~ N(0, I)``, ``w_t ~ N(0, 0.09 I)``, ``e_t ~ N(0, diag(r))``.

    Parameters
    ----------
    num_episodes, length : int
        Number of episodes and rows per episode.
    p, k : int
        Features and latent dimensions.
    seed : int
        Seed of the generator.

    Returns
    -------
    EpisodeData
        ``x`` (N, p), ``z`` (N, k), ``episode_starts`` (N,) with N = ``num_episodes * length``, ``params`` with
        ``"A"`` (k, k), ``"C"`` (p, k) with entries N(0, 1) and ``"r"`` (p,) uniform on [0.2, 0.5].

    Examples
    --------
    >>> from deconf.testing import lgssm_data
    >>> data = lgssm_data(3, 20, p=4, k=2, seed=0)
    >>> data.x.shape, data.z.shape, int(data.episode_starts.sum()), data.params["A"].shape
    ((60, 4), (60, 2), 3, (2, 2))
    """
    _check_sizes(num_episodes * length, p, k)
    if length < 2:
        raise ValueError(f"length must be at least 2; got {length}")
    rng = np.random.default_rng(seed)
    angles = np.linspace(0.15, 0.4, (k + 1) // 2)
    a = np.zeros((k, k))
    for i, th in enumerate(angles):
        blk = 0.97 * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        s = slice(2 * i, min(2 * i + 2, k))
        a[s, s] = blk[: s.stop - s.start, : s.stop - s.start]
    c = rng.normal(size=(p, k))
    r = rng.uniform(0.2, 0.5, size=p)
    rows, states, starts = [], [], []
    for _ in range(num_episodes):
        z = rng.normal(size=k)
        for t in range(length):
            if t:
                z = a @ z + 0.3 * rng.normal(size=k)
            rows.append(c @ z + 1.0 + np.sqrt(r) * rng.normal(size=p))
            states.append(z)
            starts.append(t == 0)
    return EpisodeData(np.asarray(rows), np.asarray(states), np.asarray(starts), {"A": a, "C": c, "r": r})


# ---------------------------------------------------------------------------------------------- the model contract
_Check = Callable[["_Subject"], None]
#: name -> (check, only for sequence models); in the order :func:`factor_model_checks` yields them
_CHECKS: dict[str, tuple[_Check, bool]] = {}


def _check(name: str, *, sequential: bool = False) -> Callable[[_Check], _Check]:
    def register(fn: _Check) -> _Check:
        _CHECKS[name] = (fn, sequential)
        return fn

    return register


def _factory(make: Any) -> Callable[[], Any]:
    """A zero-argument callable giving a fresh unfitted model, from a factory, a class or an instance."""
    from deconf.models import FactorModel

    if isinstance(make, FactorModel):
        cls, params = type(make), make.get_params()
        return lambda: cls(**params)
    if callable(make):
        return make
    raise TypeError(f"make must be a zero-argument callable, a FactorModel class or instance; got {make!r}")


def _raises(exc: type[BaseException] | tuple[type[BaseException], ...], call: Callable[[], Any], what: str,
            match: str | None = None) -> None:  # fmt: skip
    """Assert that ``call()`` raises ``exc`` (with ``match`` in its message, case-insensitive)."""
    names = exc.__name__ if isinstance(exc, type) else " or ".join(e.__name__ for e in exc)
    try:
        call()
    except exc as e:
        if match is not None and match.lower() not in str(e).lower():
            raise AssertionError(f"{what}: raised {type(e).__name__} without {match!r} in its message: {e}") from e
        return
    except Exception as e:
        raise AssertionError(f"{what}: expected {names}, got {type(e).__name__}: {e}") from e
    raise AssertionError(f"{what}: expected {names}, nothing was raised")


def _array(value: Any, shape: tuple[int, ...], what: str, *, finite: bool = True) -> np.ndarray:
    """Assert ``value`` is a float64 ndarray of ``shape`` (finite unless told)."""
    assert isinstance(value, np.ndarray), f"{what} returned {type(value).__name__}, not a numpy array"
    assert value.shape == shape, f"{what} returned shape {value.shape}, expected {shape}"
    assert value.dtype == np.float64, f"{what} returned dtype {value.dtype}, expected float64"
    if finite:
        assert np.isfinite(value).all(), f"{what} returned NaN or inf"
    return value


def _equal(a: Any, b: Any, what: str) -> None:
    np.testing.assert_array_equal(a, b, err_msg=what)


def _differ(a: Any, b: Any, what: str) -> None:
    assert not np.array_equal(a, b), what


class _Subject:
    """A model under check: its factory, the data, and a model fitted once with seed 0 (shared, read-only)."""

    def __init__(self, make: Any, data: Any, episode_starts: Any, fit_depends_on_seed: bool | None,
                 atol: float, missing: float) -> None:  # fmt: skip
        from deconf.models import FactorModel
        from deconf.models.svi import SVIFactorModel

        self.make = _factory(make)
        probe = self.make()
        if not isinstance(probe, FactorModel):
            raise TypeError(f"make() must give a deconf FactorModel; got {type(probe).__name__}")
        self.label = repr(probe)
        self.sequential = bool(getattr(type(probe), "sequential", False))
        x = np.array(data, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] < 4 or x.shape[1] < 2 or not np.isfinite(x).all():
            raise ValueError(f"data must be a finite 2-D array with at least 4 rows and 2 columns; got shape {x.shape}")
        self.x, (self.n, self.p), self.k = x, x.shape, int(probe.latent_dim)
        if self.sequential:
            from deconf.models.sequence import as_starts

            self.starts = as_starts(episode_starts, self.n)
        elif episode_starts is not None:
            raise ValueError(f"episode_starts is for sequence models; {type(probe).__name__} is static")
        else:
            self.starts = None
        self.kw: dict[str, Any] = {"episode_starts": self.starts} if self.sequential else {}
        self.stochastic = isinstance(probe, SVIFactorModel) if fit_depends_on_seed is None else bool(fit_depends_on_seed)
        self.atol, self.missing = float(atol), float(missing)
        self._fitted: Any = None

    # ------------------------------------------------------------------ helpers
    def fit(self, model: Any = None, x: Any = None, *, starts: Any = "data", mask: Any = None, seed: int = 0) -> Any:
        """``model.fit`` with keyword arguments only (``episode_starts=`` for sequence models)."""
        model = self.make() if model is None else model
        kw: dict[str, Any] = {"seed": seed}
        if self.sequential:
            kw["episode_starts"] = self.starts if isinstance(starts, str) else starts
        if mask is not None:
            kw["mask"] = mask
        return model.fit(self.x if x is None else x, **kw)

    @property
    def fitted(self) -> Any:
        if self._fitted is None:
            m = self.make()
            self.was_fitted_before = m.is_fitted
            self.fit_returned = self.fit(m)
            self._fitted = m
        return self._fitted

    @property
    def episodes(self) -> list[slice]:
        """Row ranges of the episodes (one, the whole data, for a static model)."""
        if self.starts is None:
            return [slice(0, self.n)]
        first = np.flatnonzero(self.starts).tolist()
        return [slice(a, b) for a, b in zip(first, first[1:] + [self.n])]

    def close(self, a: Any, b: Any, what: str) -> None:
        np.testing.assert_allclose(a, b, rtol=self.atol, atol=self.atol, err_msg=what)


def factor_model_checks(
    make: Any,
    data: Any,
    *,
    episode_starts: Any = None,
    fit_depends_on_seed: bool | None = None,
    atol: float = 1e-5,
    missing: float = 0.2,
) -> Iterator[tuple[str, Callable[[], None]]]:
    """The checks of :func:`check_factor_model`, one by one, as ``(name, check)`` pairs.

    Each ``check()`` takes no argument and raises ``AssertionError`` naming the check when the model breaks the
    contract. The checks share one model fitted with seed 0 (fitted by the first check that needs it), so a test
    suite can parametrize one test per check without refitting::

        CHECKS = dict(factor_model_checks(lambda: PPCA(2), x))

        @pytest.mark.parametrize("name", CHECKS)
        def test_contract(name):
            CHECKS[name]()

    For example:

    >>> from deconf.models import PPCA
    >>> from deconf.testing import factor_model_checks, ppca_data
    >>> checks = dict(factor_model_checks(lambda: PPCA(2), ppca_data(100, 5, 2, seed=0).x))
    >>> list(checks)[:3]
    ['init', 'fit_returns_self', 'shapes_and_dtypes']
    >>> checks["fit_returns_self"]()

    Parameters
    ----------
    make, data, episode_starts, fit_depends_on_seed, atol, missing
        As in :func:`check_factor_model`.

    Yields
    ------
    name : str
        The check's name (see :func:`check_factor_model` for the list).
    check : callable
        Runs the check.
    """
    subject = _Subject(make, data, episode_starts, fit_depends_on_seed, atol, missing)
    for name, (fn, sequential_only) in _CHECKS.items():
        if sequential_only and not subject.sequential:
            continue
        yield name, _bind(name, fn, subject)


def _bind(name: str, fn: _Check, subject: _Subject) -> Callable[[], None]:
    def run() -> None:
        try:
            fn(subject)
        except AssertionError as e:
            raise AssertionError(f"check {name!r} failed for {subject.label}: {e}") from e
        except Exception as e:
            raise AssertionError(f"check {name!r} failed for {subject.label}: {type(e).__name__}: {e}") from e

    run.__name__ = run.__qualname__ = f"check_{name}"
    return run


def check_factor_model(
    make: Any,
    data: Any,
    *,
    episode_starts: Any = None,
    checks: Iterable[str] | None = None,
    fit_depends_on_seed: bool | None = None,
    atol: float = 1e-5,
    missing: float = 0.2,
) -> None:
    """Check that a factor model follows deconf's model contract (like scikit-learn's ``check_estimator``).

    Fits the model a few times on ``data`` (keep it small: ~100 rows, a few columns, fast settings) and runs:

    - ``init``: ``make()`` gives a fresh unfitted model; ``get_params()`` is JSON-serialisable and rebuilds it;
    - ``fit_returns_self``: ``fit`` returns the model itself, fitted, with ``n_features_in_``;
    - ``shapes_and_dtypes``: every public method returns float64 arrays of the documented shapes, finite;
      ``transform`` is ``posterior_mean``, ``score`` the mean of ``score_samples``; for sequence models also
      ``smoothed_mean``, equal to the filtered mean on each episode's last row;
    - ``seeds_reproduce``: the same seed gives the same numbers bit for bit (fit, draws), different seeds
      different draws, and (for models whose fit is random, by default the SVI models) a different fit;
    - ``global_rng_untouched``: the fitted model's methods leave torch's and numpy's global generators alone;
    - ``not_fitted_error``: every method of an unfitted model raises ``NotFittedError``;
    - ``save_load_round_trip``: ``deconf.save_model`` then ``deconf.load`` give the same class, parameters and
      numbers exactly; so do ``state()`` and ``from_state``;
    - ``state_rejects_bad_tensors``: ``from_state`` raises ``ValueError`` for any tensor of a wrong shape or missing;
    - ``bad_inputs``: wrong shapes, too few rows, strings, NaN or inf, constant or overflowing data, a wrong mask,
      a non-integer seed, a zero ``latent_dim`` (and a negative ``lr``, zero ``batch_size`` where the model has
      them) raise ``ValueError`` or ``TypeError``;
    - ``mask_handling``: fitting and every posterior method with a ``mask`` (unobserved entries NaN) work, the
      values of unobserved entries do not change the posterior or the score, an all-True mask is no mask;
    - ``fits_are_independent``: fitting a second model leaves the first unchanged, shares no tensors with it and
      leaves Pyro's global parameter store empty;
    - ``pyro_model_and_guide``: ``model`` and ``guide`` run under ``pyro.infer.Predictive``, ``"obs"`` has the data's
      width, and every latent site of the model (``"z"``, width k) is drawn by the guide with the same shape;
    - ``training_history``: ``losses_`` (when the model has it) has ``n_iter_`` finite entries and falls;

    and for sequence models (``sequential = True``):

    - ``episode_starts``: bad starts raise, 0/1 starts and a list of episodes equal rows with starts, omitted
      starts mean one episode, and each episode's numbers are those of the episode alone;
    - ``online_filter``: ``filter(num_envs)`` gives the offline filtered means step by step, through partial
      steps (``env_mask``) and partial resets, and rejects bad input;
    - ``causality``: changing an episode's rows from time t on leaves the filtered means, draws and one-step
      scores before t, and every other episode, unchanged.

    Parameters
    ----------
    make : callable, class or FactorModel
        A zero-argument callable giving a fresh unfitted model (a class is called with no argument, an instance
        is copied through ``type(m)(**m.get_params())``).
    data : array-like of shape (n, p)
        Data the model can fit (counts for count models), finite, at least 4 rows.
    episode_starts : bool array-like of shape (n,), optional
        For sequence models: True on each episode's first row (omitted: ``data`` is one episode). Give at least
        two episodes so that the checks across episodes run.
    checks : iterable of str, optional
        Run only these checks (names above); all by default.
    fit_depends_on_seed : bool, optional
        Whether fits with different seeds must differ; default: True for the SVI models, False otherwise (an
        exact fit such as PPCA's or EM's need not use the seed).
    atol : float
        Absolute and relative tolerance where two computations of the same number may differ by rounding (the
        online filter, an episode alone against in a batch); everything else must match exactly.
    missing : float
        Fraction of entries hidden by the mask in ``mask_handling``.

    Raises
    ------
    AssertionError
        At the first failed check, naming it and the model.
    ValueError
        For an unknown check name or unusable ``data``.

    See Also
    --------
    factor_model_checks : the same checks one by one, to parametrize a test suite.

    Examples
    --------
    >>> from deconf.models import PPCA
    >>> from deconf.testing import check_factor_model, ppca_data
    >>> x = ppca_data(100, 5, 2, seed=0).x
    >>> check_factor_model(lambda: PPCA(2), x, checks=["fit_returns_self", "shapes_and_dtypes", "not_fitted_error"])

    A model that breaks the contract fails with the name of the check:

    >>> class Broken(PPCA):
    ...     def posterior_mean(self, x, *, mask=None):
    ...         return super().posterior_mean(x, mask=mask)[:, :1]  # one column short
    >>> check_factor_model(lambda: Broken(2), x, checks=["shapes_and_dtypes"])  # doctest: +ELLIPSIS
    Traceback (most recent call last):
        ...
    AssertionError: ...
    """
    wanted = None if checks is None else list(checks)
    unknown = sorted(set(wanted or ()) - set(_CHECKS))
    if unknown:
        raise ValueError(f"unknown checks {unknown}; the checks are {list(_CHECKS)}")
    kw = dict(episode_starts=episode_starts, fit_depends_on_seed=fit_depends_on_seed, atol=atol, missing=missing)
    for name, check in factor_model_checks(make, data, **kw):
        if wanted is None or name in wanted:
            check()


# ---------------------------------------------------------------------------------------------- the checks
@_check("init")
def _init(s: _Subject) -> None:
    a, b = s.make(), s.make()
    assert a is not b, "make() returned the same object twice; it must give a fresh model each call"
    assert not a.is_fitted, "make() gave a fitted model"
    params = a.get_params()
    json.dumps(params)  # hyperparameters are JSON-serialisable (saved files hold them)
    again = type(a)(**params)
    assert again.get_params() == params, f"type(m)(**m.get_params()) has parameters {again.get_params()}, not {params}"
    assert repr(a).startswith(type(a).__name__), f"repr {a!r} does not start with the class name"


@_check("fit_returns_self")
def _fit_returns_self(s: _Subject) -> None:
    m = s.fitted
    assert not s.was_fitted_before, "is_fitted was True before fit"
    assert s.fit_returned is m, f"fit returned {s.fit_returned!r}, not the model itself"
    assert m.is_fitted, "is_fitted is False after fit"
    assert m.n_features_in_ == s.p, f"n_features_in_ is {m.n_features_in_}, expected {s.p}"


@_check("shapes_and_dtypes")
def _shapes(s: _Subject) -> None:
    m, x, n, p, k, kw = s.fitted, s.x, s.n, s.p, s.k, s.kw
    num = 3
    pm = _array(m.posterior_mean(x, **kw), (n, k), "posterior_mean")
    _equal(_array(m.transform(x, **kw), (n, k), "transform"), pm, "transform differs from posterior_mean")
    if not s.sequential:
        few = min(7, n)
        _array(m.transform(x[:few]), (few, k), f"transform of {few} rows")
    z = _array(m.sample_latent(x, num, seed=1, **kw), (num, n, k), "sample_latent")
    lp = _array(m.log_prob_obs(x, z), (num, n, p), "log_prob_obs")
    rows, cols = np.random.default_rng(3).integers(0, n, 50), np.random.default_rng(4).integers(0, p, 50)
    at = _array(m.entry_log_prob(z, rows, cols)(x), (num, 50), "entry_log_prob")
    s.close(at, lp[:, rows, cols], "entry_log_prob differs from log_prob_obs at the same entries")
    _array(m.sample_obs(z, seed=2), (num, n, p), "sample_obs")
    _array(m.sample_posterior_predictive(2, seed=0), (2, n, p), "sample_posterior_predictive")
    _array(m.sample_posterior_predictive(2, x=x, seed=0, **kw), (2, n, p), "sample_posterior_predictive(x=)")
    ss = _array(m.score_samples(x, **kw), (n,), "score_samples")
    sc = m.score(x, **kw)
    assert isinstance(sc, float) and np.isfinite(sc), f"score returned {sc!r}, not a finite float"
    np.testing.assert_allclose(sc, ss.mean(), rtol=1e-12, err_msg="score is not the mean of score_samples")
    if s.sequential:
        sm = _array(m.smoothed_mean(x, **kw), (n, k), "smoothed_mean")
        last = [e.stop - 1 for e in s.episodes]
        s.close(sm[last], pm[last], "smoothed_mean differs from posterior_mean on the episodes' last rows")


@_check("seeds_reproduce")
def _seeds(s: _Subject) -> None:
    m, x, kw = s.fitted, s.x, s.kw
    again = s.fit(seed=0)
    _equal(again.posterior_mean(x, **kw), m.posterior_mean(x, **kw), "two fits with seed 0: posterior_mean differs")
    _equal(again.score_samples(x, **kw), m.score_samples(x, **kw), "two fits with seed 0: score_samples differs")
    z = m.sample_latent(x, 2, seed=5, **kw)
    _equal(again.sample_latent(x, 2, seed=5, **kw), z, "two fits with seed 0: sample_latent(seed=5) differs")
    _equal(m.sample_latent(x, 2, seed=5, **kw), z, "sample_latent(seed=5) twice gave different draws")
    _differ(m.sample_latent(x, 2, seed=6, **kw), z, "sample_latent ignores its seed (seeds 5 and 6 gave the same draws)")
    xo = m.sample_obs(z, seed=3)
    _equal(m.sample_obs(z, seed=3), xo, "sample_obs(seed=3) twice gave different draws")
    _differ(m.sample_obs(z, seed=4), xo, "sample_obs ignores its seed (seeds 3 and 4 gave the same draws)")
    rep = m.sample_posterior_predictive(2, seed=0)
    _equal(m.sample_posterior_predictive(2, seed=0), rep, "sample_posterior_predictive(seed=0) twice differs")
    _differ(m.sample_posterior_predictive(2, seed=1), rep, "sample_posterior_predictive ignores its seed")
    if s.stochastic:
        other = s.fit(seed=1)
        _differ(other.posterior_mean(x, **kw), m.posterior_mean(x, **kw),
                "fit ignores its seed (seeds 0 and 1 gave the same posterior_mean)")  # fmt: skip


@_check("global_rng_untouched")
def _global_rng(s: _Subject) -> None:
    import torch

    m, x, kw = s.fitted, s.x, s.kw
    torch_state, np_state = torch.get_rng_state(), np.random.get_state()
    z = m.sample_latent(x, 2, seed=0, **kw)
    m.sample_obs(z, seed=0)
    m.posterior_mean(x, **kw)
    m.score_samples(x, **kw)
    m.sample_posterior_predictive(2, seed=0)
    assert torch.equal(torch.get_rng_state(), torch_state), "a method changed torch's global random state"
    after = np.random.get_state()
    assert after[0] == np_state[0] and np.array_equal(after[1], np_state[1]) and after[2:] == np_state[2:], (
        "a method changed numpy's global random state"
    )


@_check("not_fitted_error")
def _not_fitted(s: _Subject) -> None:
    from deconf.models import NotFittedError

    m, x, kw = s.make(), s.x, s.kw
    calls: dict[str, Callable[[], Any]] = {
        "posterior_mean": lambda: m.posterior_mean(x, **kw),
        "transform": lambda: m.transform(x, **kw),
        "sample_latent": lambda: m.sample_latent(x, 2, **kw),
        "log_prob_obs": lambda: m.log_prob_obs(x, np.zeros((1, s.n, s.k))),
        "entry_log_prob": lambda: m.entry_log_prob(np.zeros((1, s.n, s.k)), [0], [0]),
        "sample_obs": lambda: m.sample_obs(np.zeros((1, 3, s.k))),
        "score_samples": lambda: m.score_samples(x, **kw),
        "score": lambda: m.score(x, **kw),
        "sample_posterior_predictive": lambda: m.sample_posterior_predictive(2),
        "state": lambda: m.state(),
    }
    if s.sequential:
        calls["smoothed_mean"] = lambda: m.smoothed_mean(x, **kw)
        calls["filter"] = lambda: m.filter(1)
    for name, call in calls.items():
        _raises(NotFittedError, call, f"{name} before fit")


@_check("save_load_round_trip")
def _save_load(s: _Subject) -> None:
    import tempfile
    from pathlib import Path

    import deconf

    m, x, kw = s.fitted, s.x, s.kw
    with tempfile.TemporaryDirectory() as d:
        path = deconf.save_model(m, Path(d) / "model.safetensors")
        back = deconf.load(path)
    rebuilt = type(m).from_state(*m.state())
    z = m.sample_latent(x, 2, seed=0, **kw)
    for label, other in (("from_state(*m.state())", rebuilt), ("deconf.load(deconf.save_model(m))", back)):
        assert type(other) is type(m), f"{label} is a {type(other).__name__}, not a {type(m).__name__}"
        assert other.get_params() == m.get_params(), f"{label} has parameters {other.get_params()}"
        assert other.is_fitted and other.n_features_in_ == s.p, f"{label} is not fitted on {s.p} features"
        for method in ("posterior_mean", "score_samples") + (("smoothed_mean",) if s.sequential else ()):
            _equal(getattr(other, method)(x, **kw), getattr(m, method)(x, **kw), f"{label}: {method} differs")
        _equal(other.sample_latent(x, 2, seed=0, **kw), z, f"{label}: sample_latent differs")
        _equal(other.log_prob_obs(x, z), m.log_prob_obs(x, z), f"{label}: log_prob_obs differs")
        _equal(other.sample_obs(z, seed=1), m.sample_obs(z, seed=1), f"{label}: sample_obs differs")
        if s.sequential:
            _equal(other.filter(1).step(x[:1]), m.filter(1).step(x[:1]), f"{label}: the online filter differs")
        _equal(other.sample_posterior_predictive(2, x=x, seed=0, **kw), m.sample_posterior_predictive(2, x=x, seed=0, **kw),
               f"{label}: sample_posterior_predictive(x=) differs")  # fmt: skip


@_check("state_rejects_bad_tensors")
def _bad_state(s: _Subject) -> None:
    import torch

    m = s.fitted
    tensors, meta = m.state()
    cls = type(m)
    for key, t in sorted(tensors.items()):
        wrong = torch.zeros(tuple(d + 1 for d in t.shape) + (2,), dtype=t.dtype)
        _raises(ValueError, lambda: cls.from_state({**tensors, key: wrong}, meta), f"from_state with {key!r} of a wrong shape")
        rest = {k: v for k, v in tensors.items() if k != key}
        _raises(ValueError, lambda: cls.from_state(rest, meta), f"from_state without {key!r}")
    _raises(ValueError, lambda: cls.from_state(tensors, {**meta, "params": "{not json"}), "from_state with bad metadata")


@_check("bad_inputs")
def _bad_inputs(s: _Subject) -> None:
    m, x, n, p = s.fitted, s.x, s.n, s.p
    fit = s.make().fit  # fit(x) alone: x is one episode for a sequence model
    _raises(ValueError, lambda: fit(x[:, 0]), "fit on 1-D data")
    _raises(ValueError, lambda: fit(x[:1]), "fit on one row")
    _raises(TypeError, lambda: fit(np.full((4, p), "a")), "fit on strings")
    for value in (np.nan, np.inf):
        bad = x.copy()
        bad[1, 0] = value
        _raises(ValueError, lambda: fit(bad), f"fit on data holding {value}", match="NaN")
        _raises(ValueError, lambda: m.posterior_mean(bad, **s.kw), f"posterior_mean of data holding {value}", match="NaN")
    _raises(ValueError, lambda: fit(np.ones((20, p))), "fit on constant data", match="no variation")
    huge = x.copy()
    huge[0, 0] = 1e300
    _raises(ValueError, lambda: fit(huge), "fit on data of magnitude 1e300", match="magnitude")
    _raises(TypeError, lambda: fit(x, seed=1.5), "fit with seed=1.5", match="seed")
    _raises(ValueError, lambda: fit(x, mask=np.ones((n, p + 1), bool)), "fit with a mask of the wrong shape")
    empty = np.ones((n, p), bool)
    empty[0] = False
    _raises(ValueError, lambda: fit(x, mask=empty), "fit with a mask leaving a row unobserved")
    for method in ("posterior_mean", "score_samples", "sample_latent"):
        args = (2,) if method == "sample_latent" else ()
        _raises(ValueError, lambda: getattr(m, method)(x[:, :-1], *args, **s.kw), f"{method} of data of the wrong width")
    _raises(ValueError, lambda: m.log_prob_obs(x[:, :-1], np.zeros((1, n, s.k))), "log_prob_obs of data of the wrong width")
    params = m.get_params()
    cls = type(m)
    bad_params: dict[str, Any] = {"latent_dim": 0, "lr": -1.0, "batch_size": 0}
    if not s.sequential:
        bad_params["latent_dim>p"] = p + 1
    for name, value in bad_params.items():
        key = name.split(">")[0]
        if key in params:  # raised by __init__ or by fit
            _raises(ValueError, lambda: cls(**{**params, key: value}).fit(x), f"{cls.__name__}({key}={value!r})")


@_check("mask_handling")
def _mask(s: _Subject) -> None:
    m, x, n, p, k, kw = s.fitted, s.x, s.n, s.p, s.k, s.kw
    rng = np.random.default_rng(0)
    mask = rng.random(x.shape) >= s.missing
    mask[:, 0] = True
    xm = np.where(mask, x, np.nan)
    fm = s.fit(x=xm, mask=mask, seed=0)
    z = _array(fm.sample_latent(xm, 4, mask=mask, seed=0, **kw), (4, n, k), "sample_latent with a mask")
    _array(fm.log_prob_obs(x, z), (4, n, p), "log_prob_obs after a fit with a mask")
    ss = _array(fm.score_samples(xm, mask=mask, **kw), (n,), "score_samples with a mask")
    pm = _array(fm.posterior_mean(xm, mask=mask, **kw), (n, k), "posterior_mean with a mask")
    _equal(fm.posterior_mean(xm, mask=mask.astype(int), **kw), pm, "a 0/1 mask differs from the bool mask")
    other = np.where(mask, x, np.roll(x, 1, axis=0))  # valid values (counts stay counts) in the unobserved entries
    s.close(fm.posterior_mean(other, mask=mask, **kw), pm, "the unobserved entries' values changed posterior_mean")
    s.close(fm.score_samples(other, mask=mask, **kw), ss, "the unobserved entries' values changed score_samples")
    z2 = fm.sample_latent(other, 4, mask=mask, seed=0, **kw)
    s.close(z2, z, "the unobserved entries' values changed sample_latent")
    full = np.ones((n, p), bool)
    _equal(m.posterior_mean(x, mask=full, **kw), m.posterior_mean(x, **kw), "an all-True mask differs from no mask")
    _equal(m.score_samples(x, mask=full, **kw), m.score_samples(x, **kw), "an all-True mask differs from no mask")


@_check("fits_are_independent")
def _independent(s: _Subject) -> None:
    import pyro

    a, x, kw = s.fitted, s.x, s.kw
    before = a.posterior_mean(x, **kw)
    first = s.episodes[0] if s.sequential else slice(0, max(2, s.n // 2))
    x2 = np.concatenate([x, x[first]])
    starts2 = None if s.starts is None else np.concatenate([s.starts, s.starts[first]])
    store = pyro.get_param_store()
    store.clear()
    b = s.fit(x=x2, starts=starts2, seed=0)
    _equal(a.posterior_mean(x, **kw), before, "fitting a second model changed the first")
    _differ(b.posterior_mean(x, **kw), before, "a model fitted on other data gave the first model's numbers")
    assert len(store) == 0, f"fit left {len(store)} parameter(s) in Pyro's global parameter store"
    net_a, net_b = getattr(a, "net_", None), getattr(b, "net_", None)
    if net_a is not None and net_b is not None:
        pa, pb = dict(net_a.named_parameters()), dict(net_b.named_parameters())
        shared = [n for n in pa if n in pb and pa[n].data_ptr() == pb[n].data_ptr()]
        assert not shared, f"two fitted models share the tensors {shared}"


@_check("pyro_model_and_guide")
def _pyro(s: _Subject) -> None:
    import pyro
    import pyro.poutine as poutine
    import torch
    from pyro.poutine.util import site_is_subsample

    m, x, p, k = s.fitted, s.x, s.p, s.k
    rows = 5
    with pyro.validation_enabled(True):
        out = pyro.infer.Predictive(m.model, guide=m.guide, num_samples=3)(num_rows=rows)
        assert "obs" in out, f"the model has no site 'obs' (sites: {sorted(out)})"
        assert out["obs"].shape[0] == 3 and out["obs"].shape[-1] == p, f"site 'obs' has shape {tuple(out['obs'].shape)}"
        guide_tr = poutine.trace(m.guide).get_trace(num_rows=rows)
        model_tr = poutine.trace(poutine.replay(m.model, trace=guide_tr)).get_trace(num_rows=rows)
        sites = {n: v for n, v in model_tr.nodes.items() if v["type"] == "sample" and not site_is_subsample(v)}
        assert "obs" in sites and sites["obs"]["value"].shape[-1] == p, "the model's 'obs' site lacks the data's width"
        latent = [n for n, v in sites.items() if not v["is_observed"] and n != "obs"]
        for name in latent:
            assert name in guide_tr.nodes, f"the model's latent site {name!r} is not drawn by the guide"
            gs, ms = tuple(guide_tr.nodes[name]["value"].shape), tuple(sites[name]["value"].shape)
            assert gs == ms, f"site {name!r} has shape {gs} in the guide and {ms} in the model"
        if "z" in sites:
            assert sites["z"]["value"].shape[-1] == k, f"site 'z' has shape {tuple(sites['z']['value'].shape)}"
        assert np.isfinite(float(model_tr.log_prob_sum())), "the model's log-density is not finite"
        if not s.sequential:  # conditioned on data
            assert out["obs"].shape[-2:] == (rows, p) and "z" in out and out["z"].shape[-2:] == (rows, k), (
                f"Predictive(num_rows={rows}) gave 'obs' {tuple(out['obs'].shape)}"
                f" and 'z' {tuple(out['z'].shape) if 'z' in out else None}"
            )
            xt = torch.as_tensor(x[:rows], dtype=m.dtype)
            tr = poutine.trace(m.guide).get_trace(xt)
            assert tr.nodes["z"]["value"].shape == (rows, k), f"the guide's 'z' on {rows} rows has shape {tuple(tr.nodes['z']['value'].shape)}"
            cond = poutine.trace(poutine.replay(m.model, trace=tr)).get_trace(xt)
            assert cond.nodes["obs"]["is_observed"], "the model's 'obs' site is not observed when given data"
            assert np.isfinite(float(cond.log_prob_sum())), "the model's log-density of the data is not finite"


@_check("training_history")
def _history(s: _Subject) -> None:
    m = s.fitted
    losses = getattr(m, "losses_", None)
    if losses is None:
        return
    values = np.asarray(losses, dtype=float)
    assert values.ndim == 1 and len(values) == m.n_iter_, f"losses_ has {len(values)} entries, n_iter_ is {m.n_iter_}"
    assert np.isfinite(values).all(), "losses_ holds NaN or inf"
    if "max_steps" in m.get_params():
        assert m.n_iter_ <= m.get_params()["max_steps"], f"n_iter_ {m.n_iter_} exceeds max_steps"
    if len(values) >= 40:
        assert values[-20:].mean() < values[:20].mean(), "the loss did not fall over the fit"


# ---------------------------------------------------------------------------------------------- sequence checks
@_check("episode_starts", sequential=True)
def _episode_starts(s: _Subject) -> None:
    m, x, n, starts = s.fitted, s.x, s.n, s.starts
    fit = s.make().fit
    _raises(ValueError, lambda: fit(x, episode_starts=starts[:-1]), "fit with starts of the wrong length", match="episode_starts")
    _raises(ValueError, lambda: m.posterior_mean(x, episode_starts=starts[:-1]), "posterior_mean with starts of the wrong length",
            match="episode_starts")  # fmt: skip
    late = starts.copy()
    late[0] = False
    _raises(ValueError, lambda: m.posterior_mean(x, episode_starts=late), "starts with row 0 not starting an episode")
    alone = starts.copy()
    alone[-1] = True
    _raises(ValueError, lambda: fit(x, episode_starts=alone), "fit with an episode of length 1", match="length 1")
    _raises(TypeError, lambda: m.posterior_mean(x, episode_starts=starts * 2), "starts holding 2")
    pm = m.posterior_mean(x, episode_starts=starts)
    _equal(m.posterior_mean(x, episode_starts=starts.astype(int)), pm, "0/1 starts differ from bool starts")
    episodes = [x[e] for e in s.episodes]
    _equal(m.posterior_mean(episodes), pm, "a list of episodes differs from rows with starts")
    _raises(ValueError, lambda: m.posterior_mean(episodes, episode_starts=starts), "a list of episodes and starts")
    one = np.zeros(n, bool)
    one[0] = True
    _equal(m.posterior_mean(x), m.posterior_mean(x, episode_starts=one), "omitted starts differ from one episode")
    ss = m.score_samples(x, episode_starts=starts)
    for i, e in enumerate(s.episodes):
        s.close(m.posterior_mean(x[e]), pm[e], f"episode {i} alone: posterior_mean differs from the batch's")
        if not s.stochastic:  # an SVI model's score is a Monte Carlo estimate whose draws depend on the batch
            s.close(m.score_samples(x[e]), ss[e], f"episode {i} alone: score_samples differs from the batch's")


@_check("online_filter", sequential=True)
def _online(s: _Subject) -> None:
    from deconf.models.sequence import OnlineFilter

    m, x, p, k = s.fitted, s.x, s.p, s.k
    eps = s.episodes
    a, b = eps[0], eps[1 % len(eps)]
    xa, xb = x[a], x[b]
    pm = m.posterior_mean(x, **s.kw)
    za, zb = pm[a], pm[b]
    f = m.filter(2)
    assert isinstance(f, OnlineFilter), f"filter() gave a {type(f).__name__}, not an OnlineFilter"
    assert f.num_envs == 2, f"filter(2).num_envs is {f.num_envs}"
    t0 = max(1, len(xa) // 3)
    for t in range(t0):  # env 0 runs alone, env 1 waits (its row is ignored)
        out = _array(f.step(np.stack([xa[t], np.full(p, np.nan)]), env_mask=np.array([True, False])), (2, k), "step")
        s.close(out[0], za[t], f"online filter, env 0 alone at step {t}: not the offline filtered mean")
    f.reset(np.array([False, True]))
    steps = min(len(xa) - t0, len(xb))
    for t in range(steps):  # both run, at different positions of their episodes
        out = _array(f.step(np.stack([xa[t0 + t], xb[t]])), (2, k), "step")
        s.close(out, np.stack([za[t0 + t], zb[t]]), f"online filter, both envs at step {t}: not the offline means")
    f.reset(np.array([True, False]))  # env 0 starts episode b again, env 1 continues b where it is
    for t in range(min(3, len(xb))):
        j = steps + t
        go = np.array([True, j < len(xb)])
        out = f.step(np.stack([xb[t], xb[j] if go[1] else np.full(p, np.nan)]), env_mask=go)
        s.close(out[0], zb[t], f"online filter after a partial reset, step {t}: not the offline mean")
        if go[1]:
            s.close(out[1], zb[j], f"online filter, the env not reset, step {j}: not the offline mean")
    f.reset()
    s.close(f.step(np.stack([xa[0], xb[0]])), np.stack([za[0], zb[0]]), "online filter after reset(): not the first means")
    _raises(ValueError, lambda: m.filter(0), "filter(0)")
    _raises(ValueError, lambda: f.step(np.zeros((3, p))), "step with the wrong number of envs")
    _raises(ValueError, lambda: f.step(np.zeros((2, p + 1))), "step with the wrong width")
    _raises(ValueError, lambda: f.step(np.full((2, p), np.nan)), "step with NaN", match="NaN")
    _raises(ValueError, lambda: f.reset(np.ones(3, bool)), "reset with an env_mask of the wrong shape")


@_check("causality", sequential=True)
def _causality(s: _Subject) -> None:
    m, x, kw = s.fitted, s.x, s.kw
    a = s.episodes[0]
    t0 = a.start + (a.stop - a.start) // 2
    x2 = x.copy()
    x2[t0 : a.stop] += 5.0 * x.std(0) + 1.0
    pm, pm2 = m.posterior_mean(x, **kw), m.posterior_mean(x2, **kw)
    _equal(pm2[:t0], pm[:t0], "posterior_mean before t changed when the episode's rows from t on changed")
    _equal(pm2[a.stop :], pm[a.stop :], "changing one episode changed another episode's posterior_mean")
    assert not np.allclose(pm2[t0 : a.stop], pm[t0 : a.stop]), "posterior_mean ignores the rows it filters"
    _equal(m.score_samples(x2, **kw)[:t0], m.score_samples(x, **kw)[:t0], "score_samples before t changed with the future")
    z, z2 = m.sample_latent(x, 2, seed=0, **kw), m.sample_latent(x2, 2, seed=0, **kw)
    _equal(z2[:, :t0], z[:, :t0], "sample_latent before t changed with the future")
