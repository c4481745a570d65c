"""Seeded synthetic data with known truth, for tests, notebooks and demos (like ``arviz_base.testing``).

Every generator takes ``seed`` (keyword-only), returns a :class:`SyntheticData` ``(x, z, params)`` and is
deterministic: the same arguments give the same arrays on every platform (numpy's PCG64 generator).

>>> from deconf.testing import ppca_data
>>> x, z, params = ppca_data(500, 10, 3, seed=0)
>>> x.shape, z.shape, params["W"].shape
((500, 10), (500, 3), (10, 3))
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["SyntheticData", "ppca_data", "nonlinear_data", "poisson_factor_data"]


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
