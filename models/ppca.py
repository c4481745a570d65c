"""Probabilistic PCA: closed-form maximum likelihood and the exact Gaussian posterior.

Generative model (Tipping & Bishop 1999; Bishop, PRML 12.2)::

    z_i ~ N(0, I_k),    x_i | z_i ~ N(W z_i + mu, sigma^2 I_p)

so that x_i ~ N(mu, C) with C = W W^T + sigma^2 I_p, and the posterior is exact:
p(z_i | x_i) = N(M^{-1} W^T (x_i - mu), sigma^2 M^{-1}) with M = W^T W + sigma^2 I_k (PRML 12.42).
With missing entries the same formulas hold with W and x restricted to each row's observed entries.
"""

from __future__ import annotations

import functools
import itertools
import math
import weakref
from typing import Any

import numpy as np
import pyro
import pyro.distributions as dist
import torch

from .base import FactorModel, expect_shape
from .validation import as_data


@functools.lru_cache(maxsize=512)
def _einsum_path(equation: str, shapes: tuple[tuple[int, ...], ...]) -> list[int] | None:
    """The contraction path :func:`torch.einsum` would choose (opt_einsum's, with torch's strategy), flattened."""
    backend = torch.backends.opt_einsum
    if not (backend.enabled and backend.is_available()):
        return None
    path = backend.get_opt_einsum().contract_path(equation, *shapes, shapes=True, optimize=backend.strategy)[0]
    return [*itertools.chain.from_iterable(path)]


def _einsum(equation: str, *operands: torch.Tensor) -> torch.Tensor:
    """:func:`torch.einsum` of three or more operands with its contraction path cached per shapes: the same path,
    the same kernel call and so the same numbers, without searching the path again on every call (the search
    was about a third of a small masked-PPCA fit in the EM loop)."""
    path = _einsum_path(equation, tuple(tuple(o.shape) for o in operands))
    if path is None:
        return torch.einsum(equation, *operands)
    return torch._VF.einsum(equation, operands, path=path)  # type: ignore[attr-defined]

_LOG_2PI = math.log(2 * math.pi)
#: smallest noise variance, relative to the largest eigenvalue of the sample covariance
_S2_FLOOR = 1e-12

#: id(W) -> (weakref to W, mu, sigma^2, projection) of :meth:`PPCA._projection`; an entry dies with its W
_PROJECTIONS: dict[int, tuple] = {}


class PPCA(FactorModel):
    """Probabilistic PCA fitted by maximum likelihood.

    Parameters
    ----------
    latent_dim : int
        Number of latent factors k (1 <= k < p).
    ddof : int
        Degrees of freedom removed from n in the sample covariance: 0 gives the maximum-likelihood
        estimate of Tipping & Bishop (1999); 1 gives scikit-learn's ``PCA`` convention (n - 1).
    solver : {"auto", "em"}
        "auto" uses the closed form when nothing is missing and EM otherwise; "em" always runs EM.
    init : {"pca", "random"}
        EM start: the closed form on mean-imputed data, or random loadings drawn with ``fit``'s seed.
    max_iter, tol : int, float
        EM settings used only when ``fit`` gets a ``mask`` with missing entries (stops when the relative
        change of the observed-data log-likelihood falls below ``tol``).

    Attributes
    ----------
    mean_ : ndarray (p,)
    components_ : ndarray (k, p)
        The loadings W^T, columns of W orthogonal and ordered by decreasing norm.
    noise_variance_ : float
        sigma^2.
    explained_variance_ : ndarray (k,)
        Top-k eigenvalues of the sample covariance (closed-form fit only).
    n_iter_ : int
        EM iterations used (0 for the closed-form fit).

    References
    ----------
    Tipping, M. E. & Bishop, C. M. (1999). Probabilistic principal component analysis. JRSS B 61(3).
    Bishop, C. M. (2006). Pattern Recognition and Machine Learning, section 12.2.
    Ilin, A. & Raiko, T. (2010). Practical approaches to principal component analysis in the presence of
    missing values. JMLR 11.

    Examples
    --------
    >>> import numpy as np
    >>> from deconf.models import PPCA
    >>> from deconf.testing import ppca_data
    >>> x, z_true, params = ppca_data(500, 6, 2, seed=0)
    >>> m = PPCA(latent_dim=2).fit(x)
    >>> m.components_.shape, m.mean_.shape, m.n_iter_
    ((2, 6), (6,), 0)
    >>> m.posterior_mean(x).shape, m.posterior_cov().shape  # the exact posterior: one covariance for all rows
    ((500, 2), (2, 2))
    >>> np.allclose(m.get_covariance(), m.components_.T @ m.components_ + m.noise_variance_ * np.eye(6))
    True

    With ``ddof=1`` the eigenvalues are scikit-learn's ``PCA``'s:

    >>> from sklearn.decomposition import PCA
    >>> np.allclose(PPCA(2, ddof=1).fit(x).explained_variance_, PCA(2).fit(x).explained_variance_)
    True

    Missing entries are fitted by EM, and each row's posterior uses its observed entries only:

    >>> mask = np.random.default_rng(0).random(x.shape) > 0.2
    >>> em = PPCA(2).fit(np.where(mask, x, np.nan), mask=mask)
    >>> em.n_iter_ > 0, em.posterior_cov(x, mask=mask).shape
    (True, (500, 2, 2))
    """

    kind = "ppca"
    dtype = torch.float64

    def __init__(
        self, latent_dim: int = 1, *, ddof: int = 0, solver: str = "auto", init: str = "pca", max_iter: int = 2000, tol: float = 1e-10
    ) -> None:
        super().__init__(latent_dim)
        self.ddof = ddof
        self.solver = solver
        self.init = init
        self.max_iter = max_iter
        self.tol = tol

    def _check_params(self) -> None:
        super()._check_params()
        if self.solver not in ("auto", "em"):
            raise ValueError(f"solver must be 'auto' or 'em'; got {self.solver!r}")
        if self.init not in ("pca", "random"):
            raise ValueError(f"init must be 'pca' or 'random'; got {self.init!r}")
        if self.ddof not in (0, 1):
            raise ValueError(f"ddof must be 0 (maximum likelihood) or 1 (scikit-learn's convention); got {self.ddof!r}")
        int(self.max_iter), float(self.tol)  # numbers (raise TypeError/ValueError otherwise)

    # ------------------------------------------------------------------ fitting
    def _fit(self, x: torch.Tensor, mask: torch.Tensor | None, *, seed: int) -> None:
        # The closed form is deterministic; ``seed`` only matters for EM with init="random".
        if mask is None and self.solver == "auto":
            self._fit_closed_form(x)
            self.n_iter_ = 0
        else:
            if int(self.ddof) != 0:
                raise ValueError("EM gives the maximum-likelihood fit; use ddof=0 with missing entries or solver='em'")
            self._fit_em(x, torch.ones(x.shape, dtype=torch.bool) if mask is None else mask, seed=seed)

    def _fit_closed_form(self, x: torch.Tensor) -> None:
        n, p = x.shape
        k = self.latent_dim
        mu = torch.ones(n, dtype=x.dtype) @ x / n  # a BLAS gemv: far faster than a column reduction
        cov = torch.zeros((p, p), dtype=x.dtype)
        for rows in _chunks(n):  # centre block by block: stable, and no second copy of x
            xc = x[rows] - mu
            cov.addmm_(xc.T, xc)
        cov /= n - int(self.ddof)
        evals, evecs = torch.linalg.eigh(cov)
        evals, evecs = evals.flip(0).clamp_min(0.0), evecs.flip(1)
        # floor: eigenvalues are only accurate to ~p * eps * the largest, so data of rank <= k (or columns on wildly
        # different scales) would otherwise give sigma^2 = 0 and a singular posterior
        self._s2_floor = (evals[0] * _S2_FLOOR).clamp_min(torch.finfo(x.dtype).tiny)
        sigma2 = torch.maximum(evals[k:].mean(), self._s2_floor)
        u = _flip_signs(evecs[:, :k])
        self._mu = mu
        self._W = (u * (evals[:k] - sigma2).clamp_min(0.0).sqrt()).contiguous()
        self._s2 = sigma2
        self._explained = evals[:k].clone()

    def _fit_em(self, x: torch.Tensor, mask: torch.Tensor, *, seed: int) -> None:
        """EM with missing entries; the E-step is exact per row (Ilin & Raiko 2010, section 3.2)."""
        m = mask.to(x.dtype)
        n, p = x.shape
        k = self.latent_dim
        counts = m.sum(0).clamp_min(1.0)
        mu0 = (x * m).sum(0) / counts
        self._fit_closed_form(torch.where(mask, x, mu0))  # initialise from the mean-imputed closed form
        if self.init == "random":
            gen = torch.Generator().manual_seed(int(seed))
            self._W = torch.randn((p, k), generator=gen, dtype=x.dtype) * self._W.norm() / math.sqrt(p * k)
            self._s2 = x[mask].var()
        n_obs = m.sum()
        prev = -math.inf
        eye = torch.eye(k + 1, dtype=x.dtype)
        for it in range(1, int(self.max_iter) + 1):
            ez, cov_z = self._posterior(x, mask)  # (n, k), (n, k, k)
            eu = torch.cat([ez, torch.ones(n, 1, dtype=x.dtype)], 1)  # u = [z; 1]
            euu = eu[:, :, None] * eu[:, None, :]
            euu[:, :k, :k] += cov_z
            a = torch.einsum("np,nab->pab", m, euu)  # per-feature normal equations
            b = torch.einsum("np,na->pa", m * x, eu)
            theta = torch.linalg.solve(a + 1e-12 * eye, b)  # (p, k+1) = [w_j, mu_j]
            resid = (m * x * x).sum() - 2 * (theta * b).sum() + _einsum("pa,pab,pb->", theta, a, theta)
            self._W, self._mu = theta[:, :k], theta[:, k].clone()
            self._s2 = torch.maximum(resid / n_obs, self._s2_floor)
            ll = float(self._score_samples(x, mask).sum())
            if abs(ll - prev) <= float(self.tol) * abs(ll):
                break
            prev = ll
        self.n_iter_ = it
        # canonical basis: orthogonal columns ordered by norm, signs fixed (WW^T is unchanged)
        u, s, _ = torch.linalg.svd(self._W, full_matrices=False)
        self._W = (_flip_signs(u) * s).contiguous()
        self._explained = s**2 + self._s2

    # ------------------------------------------------------------------ public fitted values
    @property
    def mean_(self) -> np.ndarray:
        self._check_fitted()
        return self._mu.numpy().copy()

    @property
    def explained_variance_(self) -> np.ndarray:
        self._check_fitted()
        return self._explained.numpy().copy()

    @property
    def components_(self) -> np.ndarray:
        self._check_fitted()
        return self._W.T.numpy().copy()

    @property
    def noise_variance_(self) -> float:
        self._check_fitted()
        return float(self._s2)

    def get_covariance(self) -> np.ndarray:
        """Model covariance C = W W^T + sigma^2 I, (p, p)."""
        self._check_fitted()
        w = self._W
        return (w @ w.T + self._s2 * torch.eye(w.shape[0], dtype=w.dtype)).numpy()

    # ------------------------------------------------------------------ exact posterior
    def _posterior(self, x: torch.Tensor, mask: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior mean (n, k) and covariance, (k, k) shared or (n, k, k) per row with a mask (PRML 12.42)."""
        w, mu, s2 = self._W, self._mu, self._s2
        k = w.shape[1]
        eye = torch.eye(k, dtype=w.dtype)
        if mask is None:
            a, offset, cov = self._projection()
            # one BLAS call with the offset folded in: measured faster than blocked mm + subtract (1 or 2 threads)
            return torch.addmm(offset, x, a), cov
        m = mask.to(w.dtype)
        mi = _einsum("np,pk,pl->nkl", m, w, w) + s2 * eye
        rhs = ((x - mu) * m) @ w  # (n, k)
        chol = torch.linalg.cholesky(mi)
        mean = torch.cholesky_solve(rhs[:, :, None], chol)[:, :, 0]
        return mean, s2 * torch.cholesky_inverse(chol)

    def _projection(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """W M^{-1} (p, k), -mu W M^{-1} (k,) and sigma^2 M^{-1} (k, k), cached for the current parameters (a
        vector env transforms a few rows per step, where recomputing M^{-1} cost more than the product)."""
        w, mu, s2 = self._W, self._mu, self._s2
        cached = _PROJECTIONS.get(id(w))  # keyed by the W tensor, so the estimator's __dict__ is untouched
        if cached is not None and cached[0]() is w and cached[1] is mu and cached[2] is s2:
            return cached[3]
        minv = torch.linalg.inv(w.T @ w + s2 * torch.eye(w.shape[1], dtype=w.dtype))
        a = w @ minv
        out = (a, -(mu @ a), s2 * minv)
        if id(w) not in _PROJECTIONS:
            weakref.finalize(w, _PROJECTIONS.pop, id(w), None)
        _PROJECTIONS[id(w)] = (weakref.ref(w), mu, s2, out)
        return out

    def posterior_cov(self, x: Any = None, *, mask: Any = None) -> np.ndarray:
        """Exact posterior covariance sigma^2 M^{-1}: (k, k) without a mask, (n, k, k) with one."""
        self._check_fitted()
        if x is None:
            if mask is not None:
                raise ValueError("posterior_cov with a mask needs the data x it refers to")
            return self._posterior(torch.zeros(1, self.n_features_in_, dtype=self.dtype), None)[1].numpy()
        t, m = self._prepare(x, mask)
        return self._posterior(t, m)[1].numpy()

    def posterior_mean(self, x: Any, *, mask: Any = None) -> np.ndarray:
        """Exact posterior mean M^{-1} W^T (x - mu): (n, p) -> (n, k)."""
        return super().posterior_mean(x, mask=mask)

    def _posterior_mean_of(self, x: Any, mask: Any, name: str) -> np.ndarray:
        if mask is not None or not self.is_fitted:
            return super()._posterior_mean_of(x, mask, name)
        # Fast path: a NaN/inf entry of x makes its row of x @ A non-finite (inf * 0 = NaN), so checking
        # the small output replaces a pass over x. Exact zeros in W could hide one, so then check x too.
        kw = {"min_rows": 1, "n_features": self.n_features_in_, "owner": type(self).__name__}
        t = as_data(x, name, dtype=self.dtype, check_finite=False, **kw)
        z = self._posterior(t, None)[0]
        if not bool(torch.isfinite(z.sum())) or bool((self._W == 0).any()):
            as_data(t, name, **kw)
        return z.numpy()

    def _posterior_mean(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        return self._posterior(x, mask)[0]

    def _sample_latent(self, x: torch.Tensor, mask: torch.Tensor | None, s: int, gen: torch.Generator) -> torch.Tensor:
        mean, cov = self._posterior(x, mask)
        chol = torch.linalg.cholesky(cov)
        eps = torch.randn((s, *mean.shape), generator=gen, dtype=mean.dtype)
        return mean + torch.einsum("...kl,s...l->s...k", chol, eps)  # chol (k, k) or per row (n, k, k)

    def _obs_dist(self, z: torch.Tensor) -> dist.Normal:
        return dist.Normal(z @ self._W.T + self._mu, self._s2.sqrt())

    def _sample_obs(self, z: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        loc = z @ self._W.T + self._mu
        return loc + self._s2.sqrt() * torch.randn(loc.shape, generator=gen, dtype=loc.dtype)

    def _score_samples(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """Exact log N(x_obs | mu_obs, C_obs) via the Woodbury identity: det C = sigma^{2(p-k)} det M."""
        w, mu, s2 = self._W, self._mu, self._s2
        k = w.shape[1]
        if mask is None:
            p = float(x.shape[1])
            mmat = w.T @ w + s2 * torch.eye(k, dtype=w.dtype)
            chol = torch.linalg.cholesky(mmat)
            logdet_m = 2 * chol.diagonal().log().sum()
            b = torch.linalg.solve_triangular(chol, w.T, upper=False).T  # (p, k): W L^{-T}
            quad = torch.empty(x.shape[0], dtype=x.dtype)
            ones_p, ones_k = torch.ones(x.shape[1], dtype=x.dtype), torch.ones(k, dtype=x.dtype)
            for rows in _chunks(x.shape[0]):
                d = x[rows] - mu
                proj = d @ b  # L^{-1} W^T d
                d.mul_(d)
                proj.mul_(proj)
                quad[rows] = d @ ones_p - proj @ ones_k  # row sums as gemv (short rows reduce slowly otherwise)
            quad /= s2
        else:
            m = mask.to(x.dtype)
            d = (x - mu) * m
            p = m.sum(1)
            mmat = _einsum("np,pk,pl->nkl", m, w, w) + s2 * torch.eye(k, dtype=w.dtype)
            chol = torch.linalg.cholesky(mmat)
            logdet_m = 2 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
            proj = torch.linalg.solve_triangular(chol, (d @ w)[:, :, None], upper=False)[:, :, 0]
            quad = ((d * d).sum(1) - (proj * proj).sum(1)) / s2
        return -0.5 * (p * _LOG_2PI + (p - k) * s2.log() + logdet_m + quad)

    # ------------------------------------------------------------------ Pyro
    def model(self, obs: torch.Tensor | None = None, *, mask: torch.Tensor | None = None, num_rows: int | None = None) -> torch.Tensor:
        """``z ~ N(0, I)``, ``obs ~ N(W z + mu, sigma^2 I)`` at the fitted (point) parameters."""
        self._check_fitted()
        w, mu, sigma = self._W, self._mu, self._s2.sqrt()
        n = obs.shape[0] if obs is not None else (num_rows or 1)
        with pyro.plate("data", n):
            z = pyro.sample("z", dist.Normal(torch.zeros(w.shape[1], dtype=w.dtype), 1.0).to_event(1))
            fx = dist.Normal(z @ w.T + mu, sigma)
            if mask is not None:
                fx = fx.mask(mask)
            return pyro.sample("obs", fx.to_event(1), obs=obs)

    def guide(self, obs: torch.Tensor | None = None, *, mask: torch.Tensor | None = None, num_rows: int | None = None) -> torch.Tensor:
        """The exact posterior ``z ~ N(M^{-1} W^T (x - mu), sigma^2 M^{-1})`` (the prior when ``obs`` is None)."""
        self._check_fitted()
        k = self.latent_dim
        if obs is None:
            with pyro.plate("data", num_rows or 1):
                return pyro.sample("z", dist.Normal(torch.zeros(k, dtype=self.dtype), 1.0).to_event(1))
        x = torch.where(mask, obs, torch.zeros((), dtype=obs.dtype)) if mask is not None else obs
        mean, cov = self._posterior(x.to(self.dtype), mask)
        with pyro.plate("data", obs.shape[0]):
            return pyro.sample("z", dist.MultivariateNormal(mean, covariance_matrix=cov))

    # ------------------------------------------------------------------ state
    def _get_state(self) -> dict[str, torch.Tensor]:
        return {
            "mean_": self._mu,
            "W_": self._W,
            "noise_variance_": self._s2.reshape(1),
            "explained_variance_": self._explained,
            "n_iter_": torch.tensor([self.n_iter_], dtype=torch.int64),
        }

    def _set_state(self, tensors: dict[str, torch.Tensor], n_features: int) -> None:
        p, k = n_features, self.latent_dim
        self._mu = expect_shape(tensors, "mean_", (p,)).to(self.dtype).clone()
        w = expect_shape(tensors, "W_", (p, k)).to(self.dtype)
        # every fit leaves a one-column W with strides (1, p) (a column of a matrix); the BLAS rounds the matmuls
        # by the layout (1 ulp), so the loaded copy gets the same layout and reproduces the fit's numbers exactly
        self._W = torch.empty_strided((p, 1), (1, p), dtype=self.dtype).copy_(w) if k == 1 else w.clone()
        s2 = expect_shape(tensors, "noise_variance_", (1,)).to(self.dtype).clone()[0]
        if not bool(s2 > 0):
            raise ValueError("saved noise_variance_ must be positive")
        self._s2 = s2
        self._explained = expect_shape(tensors, "explained_variance_", (k,)).to(self.dtype).clone()
        self.n_iter_ = int(expect_shape(tensors, "n_iter_", (1,))[0])


def _chunks(n: int, size: int = 1 << 15) -> list[slice]:
    """Row blocks small enough to stay in cache."""
    return [slice(i, min(i + size, n)) for i in range(0, n, size)]


def _flip_signs(u: torch.Tensor) -> torch.Tensor:
    """Make each column's largest-magnitude entry positive (a deterministic sign convention)."""
    idx = u.abs().argmax(0)
    signs = torch.sign(u[idx, torch.arange(u.shape[1])])
    signs[signs == 0] = 1
    return u * signs
