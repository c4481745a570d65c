"""The contract every factor model follows (a scikit-learn estimator and transformer, Pyro's model/guide pair).

A factor model explains data x (n, p) through local latents z (n, k) and global parameters:
``z_i ~ p(z)``, ``x_i | z_i ~ p(x | z_i)``. All models expose the same methods, so the predictive
checks (:mod:`deconf.checks`) and :func:`deconf.substitute` work with any of them.

The models are scikit-learn estimators (``BaseEstimator`` + ``TransformerMixin``): ``__init__`` only stores its
arguments (validated by :meth:`FactorModel._check_params` when fitting), ``get_params``/``set_params`` come from
``BaseEstimator``, ``fit(X, y=None, *, mask=None, seed=0)`` ignores ``y``, ``transform`` gives z and ``score``
the mean log-likelihood, so ``Pipeline``, ``clone``, ``GridSearchCV`` and ``check_estimator`` work with them.

>>> from sklearn.model_selection import GridSearchCV
>>> from sklearn.pipeline import make_pipeline
>>> from sklearn.preprocessing import StandardScaler
>>> from deconf.models import PPCA
>>> from deconf.testing import ppca_data
>>> x = ppca_data(200, 6, 2, seed=0).x
>>> make_pipeline(StandardScaler(), PPCA(2)).fit_transform(x).shape
(200, 2)
>>> GridSearchCV(PPCA(), {"latent_dim": [1, 2, 3]}, cv=3).fit(x).best_params_["latent_dim"] >= 2
True
"""

from __future__ import annotations

import inspect
import json
import math
from abc import ABC, abstractmethod
from typing import Any, Callable, ClassVar

import numpy as np
import sklearn.exceptions
import pyro.distributions as dist
import torch
from sklearn.base import BaseEstimator, ClassNamePrefixFeaturesOutMixin, TransformerMixin

from .validation import as_data, as_mask, check_fit_data, check_latent_dim, check_seed


class NotFittedError(sklearn.exceptions.NotFittedError, RuntimeError):
    """Raised when a model is used before :meth:`FactorModel.fit` (scikit-learn's ``NotFittedError``)."""


class FactorModel(ClassNamePrefixFeaturesOutMixin, TransformerMixin, BaseEstimator, ABC):
    """Base class of the factor models: a scikit-learn estimator and transformer.

    Subclasses implement ``_fit``, ``_sample_latent``, ``_log_prob_obs`` (or ``_obs_dist``), ``_sample_obs``,
    ``_posterior_mean``, ``_score_samples``, ``model``, ``guide`` and the state hooks, and extend
    :meth:`_check_params` with their own hyperparameters. ``__init__`` stores its arguments unchanged (the
    scikit-learn convention); they are validated when fitting or loading.
    Public methods accept array-likes and return float64 numpy arrays.

    Shapes: n samples, p features, k latent dimensions, s posterior draws.

    Examples
    --------
    Every model has the same methods; PPCA is the quickest to fit:

    >>> import numpy as np
    >>> from deconf.models import PPCA
    >>> from deconf.testing import ppca_data
    >>> x = ppca_data(200, 5, 2, seed=0).x
    >>> m = PPCA(latent_dim=2).fit(x, seed=0)
    >>> m.posterior_mean(x).shape, m.sample_latent(x, 10, seed=0).shape
    ((200, 2), (10, 200, 2))
    >>> m.score_samples(x).shape, m.sample_posterior_predictive(3, seed=0).shape
    ((200,), (3, 200, 5))
    >>> z = m.sample_latent(x, 4, seed=0)
    >>> m.log_prob_obs(x, z).shape, m.sample_obs(z, seed=1).shape
    ((4, 200, 5), (4, 200, 5))
    >>> bool(np.isclose(m.score(x), m.score_samples(x).mean()))
    True

    Entries can be missing (``mask`` is True where an entry is observed):

    >>> mask = np.random.default_rng(0).random(x.shape) > 0.1
    >>> PPCA(2).fit(np.where(mask, x, np.nan), mask=mask).posterior_mean(x, mask=mask).shape
    (200, 2)

    A model used before ``fit`` says so:

    >>> PPCA(2).transform(x)
    Traceback (most recent call last):
        ...
    deconf.models.base.NotFittedError: this PPCA is not fitted yet; call .fit(x) first.
    """

    #: registry name used by :func:`deconf.substitute` and the saved-file format
    kind: ClassVar[str] = ""
    #: torch dtype the model computes in
    dtype: ClassVar[torch.dtype] = torch.float32
    #: True for sequence models (:class:`~deconf.models.sequence.SequenceFactorModel`), which take ``episode_starts``
    sequential: ClassVar[bool] = False

    def __init__(self, latent_dim: int = 1) -> None:
        self.latent_dim = latent_dim

    # ------------------------------------------------------------------ hyperparameters
    def _check_params(self) -> None:
        """Validate the hyperparameters (raise TypeError/ValueError); run by :meth:`fit` and :meth:`from_state`.

        Subclasses extend it (calling ``super()._check_params()`` first). It never changes an attribute.
        """
        check_latent_dim(self.latent_dim)

    def _ordered_params(self) -> dict[str, Any]:
        """``get_params(deep=False)`` in the order of ``__init__``'s signature (for repr and saved files)."""
        params = self.get_params(deep=False)
        names = [p for p in inspect.signature(type(self).__init__).parameters if p != "self"]
        return {n: params[n] for n in names}

    def __repr__(self, N_CHAR_MAX: int = 700) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self._ordered_params().items())
        return f"{type(self).__name__}({args})"

    def __sklearn_tags__(self) -> Any:
        tags = super().__sklearn_tags__()
        tags.target_tags.required = False  # unsupervised: y is accepted and ignored
        return tags

    def __sklearn_is_fitted__(self) -> bool:
        return self.is_fitted

    @property
    def _n_features_out(self) -> int:
        """Output width of :meth:`transform` (``get_feature_names_out`` gives ``"<kind>0"``, ...)."""
        return int(self.latent_dim)

    # ------------------------------------------------------------------ fitting
    @property
    def is_fitted(self) -> bool:
        return hasattr(self, "n_features_in_")

    def _check_fitted(self) -> None:
        if not self.is_fitted:
            raise NotFittedError(f"this {type(self).__name__} is not fitted yet; call .fit(x) first.")

    def _prepare(
        self, x: Any, mask: Any = None, *, fitting: bool = False, name: str = "x"
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Validate (x, mask) and return tensors in the model's dtype (and the hyperparameters when fitting).

        After fitting, ``x`` must have the ``n_features_in_`` columns the model was fitted on (scikit-learn's
        ``validate_data(reset=False)`` check, with its wording); ``name`` is the argument named in the errors."""
        if fitting:
            self._check_params()
        else:
            self._check_fitted()
        arr = np.asarray(x) if not isinstance(x, torch.Tensor) else x
        shape = tuple(arr.shape)
        m = None
        if mask is not None:
            if len(shape) != 2:
                raise ValueError(f"{name} must be 2-D of shape (n_samples, n_features); got shape {shape}")
            m = as_mask(mask, shape)
            if bool(m.all()):
                m = None
        t = as_data(
            x,
            name,
            dtype=self.dtype,
            mask=m,
            min_rows=2 if fitting else 1,
            n_features=None if fitting else self.n_features_in_,
            owner=type(self).__name__,
        )
        if fitting:  # a sequence model's state may be wider than an observation (k >= p)
            check_latent_dim(self.latent_dim, None if self.sequential else t.shape[1])
            check_fit_data(t, name, mask=m)
        return t, m

    def fit(self, X: Any, y: Any = None, *, mask: Any = None, seed: int = 0) -> "FactorModel":
        """Fit the model to ``X``.

        Parameters
        ----------
        X : array-like of shape (n, p)
        y : None
            Ignored (scikit-learn's unsupervised convention).
        mask : bool array-like of shape (n, p), optional
            True where an entry is observed; unobserved entries are ignored (they may be NaN).
        seed : int
            Seed for every random choice made while fitting.

        Returns
        -------
        self
        """
        seed = check_seed(seed)
        t, m = self._prepare(X, mask, fitting=True, name="X")
        self._fit(t, m, seed=seed)
        self.n_features_in_ = int(t.shape[1])
        self._x_train = (t, m)
        return self

    @abstractmethod
    def _fit(self, x: torch.Tensor, mask: torch.Tensor | None, *, seed: int) -> None: ...

    # ------------------------------------------------------------------ posterior
    def posterior_mean(self, x: Any, *, mask: Any = None) -> np.ndarray:
        """E[z | x_obs] for each row: array-like (n, p) -> (n, k)."""
        return self._posterior_mean_of(x, mask, "x")

    def transform(self, X: Any) -> np.ndarray:
        """Alias of :meth:`posterior_mean` (scikit-learn naming): (n, p) -> (n, k)."""
        return self._posterior_mean_of(X, None, "X")

    def _posterior_mean_of(self, x: Any, mask: Any, name: str) -> np.ndarray:
        t, m = self._prepare(x, mask, name=name)
        with torch.no_grad():
            return self._posterior_mean(t, m).double().numpy()

    def sample_latent(self, x: Any, num_samples: int, *, mask: Any = None, seed: int = 0) -> np.ndarray:
        """Draws from (an approximation of) p(z | x_obs): (n, p) -> (s, n, k)."""
        t, m = self._prepare(x, mask)
        gen = torch.Generator().manual_seed(int(seed))
        with torch.no_grad():
            return self._sample_latent(t, m, int(num_samples), gen).double().numpy()

    def log_prob_obs(self, x: Any, z: Any) -> np.ndarray:
        """Entry-wise log p(x_ij | z_i): x (n, p), z (s, n, k) -> (s, n, p)."""
        t, _ = self._prepare(x)
        zt = torch.as_tensor(np.asarray(z), dtype=self.dtype)
        if zt.ndim == 2:
            zt = zt[None]
        with torch.no_grad():
            return self._log_prob_obs(t, zt).double().numpy()

    def entry_log_prob(self, z: Any, rows: Any, cols: Any) -> Callable[[Any], np.ndarray]:
        """log p(x_ij | z_i) at the entries (rows[e], cols[e]) only, as a function of the data:
        z (s, n, k), rows and cols (E,) -> f(x (n, p)) -> (s, E), equal to ``log_prob_obs(x, z)[:, rows, cols]``.

        The emission's parameters are computed once and gathered at the entries (models with the ``_obs_dist``
        hook that do not override ``_log_prob_obs``, with a Normal or Poisson emission), so calling ``f`` for many
        x that differ only there (the replicates of a predictive check) is cheap; other models evaluate
        ``log_prob_obs`` in ``f``.
        """
        self._check_fitted()
        zt = torch.as_tensor(np.asarray(z), dtype=self.dtype)
        zt = zt[None] if zt.ndim == 2 else zt
        r = torch.as_tensor(np.asarray(rows, dtype=np.int64))
        c = torch.as_tensor(np.asarray(cols, dtype=np.int64))
        if r.shape != c.shape or r.ndim != 1:
            raise ValueError(f"rows and cols must be 1-D of one length; got shapes {tuple(r.shape)}, {tuple(c.shape)}")
        n, p = zt.shape[-2], self.n_features_in_
        if r.numel() and not (0 <= int(r.min()) and int(r.max()) < n and 0 <= int(c.min()) and int(c.max()) < p):
            raise ValueError(f"rows must lie in [0, {n}) (z's rows) and cols in [0, {p}) (the features)")
        gathered = None
        if type(self)._log_prob_obs is FactorModel._log_prob_obs:  # the emission is _obs_dist (not overridden)
            with torch.no_grad():
                d = self._obs_dist(zt)
            if type(d) in (dist.Normal, dist.Poisson, torch.distributions.Normal, torch.distributions.Poisson):
                names = ("loc", "scale") if isinstance(d, torch.distributions.Normal) else ("rate",)
                gathered = type(d)(*(getattr(d, k).expand(d.batch_shape)[:, r, c] for k in names))

        normal = None
        if isinstance(gathered, torch.distributions.Normal):
            # Normal.log_prob's own arithmetic with its value-free parts computed once (the same numbers, bit for
            # bit): -(v - loc)^2 / (2 scale^2) - log(scale) - log(sqrt(2 pi))
            with torch.no_grad():
                normal = (gathered.loc, 2 * gathered.scale**2, gathered.scale.log(), math.log(math.sqrt(2 * math.pi)))

        def log_prob(x: Any) -> np.ndarray:
            t, _ = self._prepare(x)
            if t.shape[0] != n:
                raise ValueError(f"x has {t.shape[0]} rows but z has {n}")
            with torch.no_grad():
                if gathered is None:
                    return self._log_prob_obs(t, zt)[:, r, c].double().numpy()
                if normal is not None:
                    loc, two_var, log_scale, const = normal
                    return (-((self._obs_value(t)[r, c] - loc) ** 2) / two_var - log_scale - const).double().numpy()
                return gathered.log_prob(self._obs_value(t)[r, c]).double().numpy()

        return log_prob

    def sample_obs(self, z: Any, *, seed: int = 0) -> np.ndarray:
        """Draw x ~ p(x | z): z (s, n, k) -> (s, n, p)."""
        self._check_fitted()
        zt = torch.as_tensor(np.asarray(z), dtype=self.dtype)
        gen = torch.Generator().manual_seed(int(seed))
        with torch.no_grad():
            return self._sample_obs(zt, gen).double().numpy()

    def sample_posterior_predictive(
        self, num_samples: int, *, x: Any = None, mask: Any = None, seed: int = 0
    ) -> np.ndarray:
        """Replicated data x_rep ~ p(x_rep | x): draw z ~ p(z | x_obs), then x_rep ~ p(x | z).

        Parameters
        ----------
        num_samples : int
            Number of replicates s.
        x : array-like of shape (n, p), optional
            Rows to condition on; the training data when omitted.
        mask : bool array-like of shape (n, p), optional
            Observed entries of ``x`` (defaults to the training mask when ``x`` is omitted).

        Returns
        -------
        ndarray of shape (s, n, p)
        """
        self._check_fitted()
        if x is None:
            if getattr(self, "_x_train", None) is None:
                raise ValueError("this model was loaded from a file and holds no training data; pass x=.")
            x, mask = self._x_train
        z = self.sample_latent(x, num_samples, mask=mask, seed=seed)
        return self.sample_obs(z, seed=seed + 1)

    def score_samples(self, x: Any, *, mask: Any = None) -> np.ndarray:
        """Per-row log p(x_i,obs): (n, p) -> (n,). Exact for PPCA; an estimate for the SVI models."""
        return self._score_samples_of(x, mask, "x")

    def score(self, X: Any, y: Any = None, *, mask: Any = None) -> float:
        """Mean per-row log-likelihood of ``X`` (``y`` is ignored); what ``GridSearchCV`` maximises by default."""
        return float(np.mean(self._score_samples_of(X, mask, "X")))

    def _score_samples_of(self, x: Any, mask: Any, name: str) -> np.ndarray:
        t, m = self._prepare(x, mask, name=name)
        with torch.no_grad():
            return self._score_samples(t, m).double().numpy()

    @abstractmethod
    def _posterior_mean(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor: ...

    @abstractmethod
    def _sample_latent(self, x: torch.Tensor, mask: torch.Tensor | None, s: int, gen: torch.Generator) -> torch.Tensor: ...

    def _log_prob_obs(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Entry-wise log p(x | z), (s, n, p). Implement it, or the ``_obs_dist`` hook (and ``_obs_value``)."""
        return self._obs_dist(z).log_prob(self._obs_value(x))

    def _obs_dist(self, z: torch.Tensor) -> torch.distributions.Distribution:
        """p(x | z) entry-wise: a distribution of batch shape (s, n, p). Optional: with it,
        :meth:`entry_log_prob` gathers the emission at a few entries once instead of evaluating all of them."""
        raise NotImplementedError(f"{type(self).__name__} implements neither _log_prob_obs nor _obs_dist")

    def _obs_value(self, x: torch.Tensor) -> torch.Tensor:
        """The data as ``_obs_dist`` scores it (e.g. binned counts); checks it where the model needs it."""
        return x

    @abstractmethod
    def _sample_obs(self, z: torch.Tensor, gen: torch.Generator) -> torch.Tensor: ...

    @abstractmethod
    def _score_samples(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor: ...

    # ------------------------------------------------------------------ Pyro
    @abstractmethod
    def model(self, obs: torch.Tensor | None = None, *, mask: torch.Tensor | None = None, num_rows: int | None = None) -> torch.Tensor:
        """The generative model as a Pyro callable; sites ``"z"`` (local) and ``"obs"``.

        Examples
        --------
        Prior predictive draws, and posterior ones through the guide, with Pyro's ``Predictive``:

        >>> import torch
        >>> from pyro.infer import Predictive
        >>> from deconf.models import PPCA
        >>> from deconf.testing import ppca_data
        >>> x = torch.as_tensor(ppca_data(100, 5, 2, seed=0).x)
        >>> m = PPCA(2).fit(x)
        >>> prior = Predictive(m.model, num_samples=3)(num_rows=100)
        >>> prior["z"].shape, prior["obs"].shape
        (torch.Size([3, 100, 2]), torch.Size([3, 100, 5]))
        >>> posterior = Predictive(m.model, guide=m.guide, num_samples=3, return_sites=["z"])(x)
        >>> posterior["z"].shape
        torch.Size([3, 100, 2])
        """

    @abstractmethod
    def guide(self, obs: torch.Tensor | None = None, *, mask: torch.Tensor | None = None, num_rows: int | None = None) -> torch.Tensor:
        """The (approximate) posterior over ``"z"`` as a Pyro callable with the model's signature."""

    # ------------------------------------------------------------------ state (safe save/load)
    @abstractmethod
    def _get_state(self) -> dict[str, torch.Tensor]:
        """Fitted tensors to save (learned values, all ending in ``_`` or module parameters)."""

    @abstractmethod
    def _set_state(self, tensors: dict[str, torch.Tensor], n_features: int) -> None:
        """Restore fitted tensors produced by :meth:`_get_state` (validate shapes; raise ValueError)."""

    def state(self) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
        """(tensors, metadata) describing this fitted model completely.

        Examples
        --------
        >>> import numpy as np
        >>> from deconf.models import PPCA
        >>> from deconf.testing import ppca_data
        >>> x = ppca_data(100, 5, 2, seed=0).x
        >>> m = PPCA(2).fit(x)
        >>> tensors, meta = m.state()
        >>> meta["kind"], meta["n_features"], sorted(tensors)[:2]
        ('ppca', '5', ['W_', 'explained_variance_'])
        >>> np.array_equal(PPCA.from_state(tensors, meta).transform(x), m.transform(x))
        True
        """
        self._check_fitted()
        meta = {
            "kind": self.kind,
            "params": json.dumps(self._ordered_params(), default=_json_scalar),
            "n_features": str(self.n_features_in_),
        }
        return {k: v.detach().contiguous().clone() for k, v in self._get_state().items()}, meta

    @classmethod
    def from_state(cls, tensors: dict[str, torch.Tensor], meta: dict[str, str]) -> "FactorModel":
        """Rebuild a fitted model from :meth:`state`; raises ValueError for inconsistent data."""
        try:
            params = json.loads(meta["params"])
            n_features = int(meta["n_features"])
            # JSON has no tuples: the list-valued hyperparameters (layer widths) were tuples
            obj = cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in params.items()})
            obj._check_params()
        except (KeyError, TypeError, ValueError, json.JSONDecodeError) as e:
            raise ValueError(f"saved {cls.__name__} has invalid metadata: {e}") from None
        obj._set_state(tensors, n_features)
        obj.n_features_in_ = n_features
        obj._x_train = None
        return obj


def _json_scalar(value: Any) -> Any:
    """numpy scalars (e.g. from a ``GridSearchCV`` grid built with ``np.arange``) as Python numbers."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"hyperparameter value {value!r} is not JSON-serialisable")


def expect_shape(tensors: dict[str, torch.Tensor], name: str, shape: tuple[int, ...]) -> torch.Tensor:
    """Fetch ``tensors[name]`` and check its shape (for loading saved files)."""
    if name not in tensors:
        raise ValueError(f"saved model lacks tensor {name!r}")
    t = tensors[name]
    if tuple(t.shape) != tuple(shape):
        raise ValueError(f"saved tensor {name!r} has shape {tuple(t.shape)}, expected {tuple(shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"saved tensor {name!r} contains NaN or inf")
    return t
