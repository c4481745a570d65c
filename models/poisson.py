"""Poisson factorization (PF) with an amortized log-normal encoder, and quantile binning of real data to counts.

Generative model (Gopalan, Hofman & Blei 2015, without the hierarchical rates; the PF of Wang & Blei 2019)::

    w_kj ~ Gamma(a, b),    z_ik ~ Gamma(a, b),    x_ij | z_i, w ~ Poisson(sum_k z_ik w_kj)

with a = ``prior_shape``, b = ``prior_rate`` (0.3, 0.3 as in Gopalan et al.). The guide is mean-field
log-normal: q(w) = prod LogNormal (global variational parameters) and the amortized encoder
q(z_i | x_i,obs) = LogNormal(m(u_i), s(u_i)^2) with u_i = [log1p(x_i) * mask_i, mask_i], which gives z for new and
partially observed rows without refitting. Log-normal factors keep every draw positive and reparameterisable
(Gamma draws have high-variance implicit gradients). Fitted by :func:`deconf.models.svi.run_svi` with
the compiled ``Trace_ELBO`` (``CompiledTrace_ELBO``).

PF needs non-negative integer data. Real-valued data (e.g. Hopper observations) is first encoded as counts by
:func:`quantile_counts` (each feature binned at its training quantiles); ``PoissonFactorization(k,
encode="quantile")`` does this inside the model: the bin edges are learned on the training rows, stored with the
model, and applied to every new row; ``sample_obs`` maps counts back to real values (the mean training value of
each bin), so replicated data lives in the data's own space.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pyro
import pyro.distributions as dist
import torch
from pyro.infer import ELBO
from torch import nn

from .nets import MaskedEncoder, positive, softplus_inv
from .svi import CompiledTrace_ELBO, SVIFactorModel, lognormal_draws, take
from .validation import as_data, as_mask, check_counts, check_widths

_SOFTPLUS_INV_01 = softplus_inv(0.1)


# ---------------------------------------------------------------------- counts and quantile binning
def quantile_edges(x: torch.Tensor, mask: torch.Tensor | None, n_bins: int) -> torch.Tensor:
    """Per-feature quantile bin edges at levels 1/B, ..., (B-1)/B of the observed entries: (n, p) -> (p, B - 1)."""
    xs = x if mask is None else torch.where(mask, x, torch.full((), math.nan, dtype=x.dtype))
    levels = torch.arange(1, n_bins, dtype=torch.float64) / n_bins
    return torch.nanquantile(xs.double(), levels, dim=0).T.contiguous().to(x.dtype)


def bin_counts(x: torch.Tensor, edges: torch.Tensor) -> torch.Tensor:
    """Bin index of each entry, 0 .. B-1 (``searchsorted(edges_j, x_ij, right=True)``): (n, p) -> (n, p) float."""
    return torch.searchsorted(edges, x.T.contiguous().to(edges.dtype), right=True).T.to(x.dtype)


def bin_values(x: torch.Tensor, mask: torch.Tensor | None, edges: torch.Tensor) -> torch.Tensor:
    """The mean observed value in each bin (an empty bin gets its left edge): (p, B); binning it returns the bin."""
    p, nb = edges.shape[0], edges.shape[1] + 1
    c = bin_counts(x, edges).long()
    w = torch.ones_like(x) if mask is None else mask.to(x.dtype)
    sums = torch.zeros(p, nb, dtype=x.dtype).scatter_add_(1, c.T, (x * w).T)
    cnt = torch.zeros(p, nb, dtype=x.dtype).scatter_add_(1, c.T, w.T)
    left = torch.cat([edges[:, :1], edges], 1)
    return torch.where(cnt > 0, sums / cnt.clamp_min(1.0), left)


def quantile_counts(
    x: Any, n_bins: int = 10, *, edges: Any = None, mask: Any = None
) -> tuple[np.ndarray, np.ndarray]:
    """Encode real-valued data as counts for Poisson models: bin each feature at its quantiles.

    Entry x_ij becomes the index of its bin, 0 .. n_bins - 1, where feature j's bins are cut at the
    1/B, ..., (B-1)/B quantiles of its (observed) training values, so every count is roughly equally frequent and
    the order of values is kept. Fit the edges on training rows, then pass them to encode new rows.

    Parameters
    ----------
    x : array-like of shape (n, p)
        Real-valued data.
    n_bins : int
        B, the number of bins (counts 0 .. B-1).
    edges : array-like of shape (p, B - 1), optional
        Edges from an earlier call (to encode new rows the same way); computed from ``x`` when omitted.
    mask : bool array-like of shape (n, p), optional
        Observed entries (only they are used for the quantiles).

    Returns
    -------
    counts : ndarray of shape (n, p)
        Non-negative integers stored as float64.
    edges : ndarray of shape (p, B - 1)

    Examples
    --------
    >>> import numpy as np
    >>> from deconf.models import quantile_counts
    >>> x = np.random.default_rng(0).normal(size=(100, 3))
    >>> counts, edges = quantile_counts(x[:80], n_bins=4)      # edges learned on the training rows
    >>> counts.shape, edges.shape, np.unique(counts).tolist()
    ((80, 3), (3, 3), [0.0, 1.0, 2.0, 3.0])
    >>> new_counts, _ = quantile_counts(x[80:], edges=edges)   # new rows binned the same way
    >>> new_counts.shape
    (20, 3)
    """
    n_bins = _check_bins(n_bins)
    m = None if mask is None else as_mask(mask, tuple(np.shape(x)))
    t = as_data(x, min_rows=1, mask=m)
    if edges is None:
        e = quantile_edges(t, m, n_bins)
    else:
        e = torch.as_tensor(np.asarray(edges), dtype=t.dtype)
        if e.ndim != 2 or e.shape[0] != t.shape[1]:
            raise ValueError(f"edges must have shape (p, n_bins - 1) = ({t.shape[1]}, ...); got {tuple(e.shape)}")
    return bin_counts(t, e).numpy(), e.numpy()


def _check_bins(n_bins: Any) -> int:
    if isinstance(n_bins, bool) or not isinstance(n_bins, (int, np.integer)) or n_bins < 2:
        raise ValueError(f"n_bins must be an integer >= 2; got {n_bins!r}")
    return int(n_bins)


# ---------------------------------------------------------------------- the model
class _PFNet(nn.Module):
    """Variational parameters of q(w), the encoder of q(z | x) and the quantile encoding of one fitted PF."""

    def __init__(self, p: int, k: int, hidden: tuple[int, ...], n_bins: int | None) -> None:
        super().__init__()
        self.encoder = MaskedEncoder(p, hidden, k)
        self.w_loc = nn.Parameter(torch.zeros(k, p))
        self.w_scale_raw = nn.Parameter(torch.full((k, p), _SOFTPLUS_INV_01))
        if n_bins is not None:
            self.register_buffer("edges", torch.zeros(p, n_bins - 1))
            self.register_buffer("bin_values", torch.zeros(p, n_bins))

    def encode(self, counts: torch.Tensor, mask: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        return self.encoder(counts.log1p(), mask)

    def w_scale(self) -> torch.Tensor:
        return positive(self.w_scale_raw)

    def w_mean(self) -> torch.Tensor:
        """E_q[w] = exp(loc + scale^2 / 2), (k, p)."""
        return (self.w_loc + 0.5 * self.w_scale() ** 2).exp()


class PoissonFactorization(SVIFactorModel):
    """Poisson factorization with Gamma priors, a mean-field log-normal q(w) and an amortized encoder for z.

    Parameters
    ----------
    latent_dim : int
        k, the number of non-negative factors.
    prior_shape, prior_rate : float
        Gamma(a, b) prior of both the factors z and the loadings w (Gopalan et al. use 0.3, 0.3).
    encode : {None, "quantile"}
        None: the data must be non-negative integer counts (anything else raises ValueError).
        "quantile": real-valued data is binned to counts 0 .. ``n_bins``-1 at each feature's training quantiles
        (:func:`quantile_counts`); the edges are stored in the model and applied to every new row.
    n_bins : int
        Number of bins for ``encode="quantile"``.
    hidden : tuple of int
        Hidden widths of the encoder.
    lr, batch_size, max_steps, tol, progress
        SVI settings, as for :class:`~deconf.models.VAE`.

    Attributes
    ----------
    net_ : torch.nn.Module
        ``encoder``, ``w_loc``, ``w_scale_raw`` (q(w) = LogNormal(w_loc, softplus(w_scale_raw))) and, with
        ``encode="quantile"``, the bin ``edges`` (p, B-1) and ``bin_values`` (p, B).
    losses_, n_iter_
        Per-step negative ELBO and the number of steps.

    Notes
    -----
    z for substitution is the posterior mean E_q[z_i] = exp(m + s^2 / 2) of the encoder. ``log_prob_obs`` and
    ``sample_obs`` use the loadings at their posterior mean E_q[w]; ``score_samples`` is the importance-weighted
    estimate of :meth:`SVIFactorModel._score_samples` (64 encoder draws, w at E_q[w]); with
    ``encode="quantile"`` all of them refer to the binned counts.

    References
    ----------
    Gopalan, P., Hofman, J. M. & Blei, D. M. (2015). Scalable recommendation with hierarchical Poisson
    factorization. UAI.
    Wang, Y. & Blei, D. M. (2019). The blessings of multiple causes. JASA 114(528).

    Examples
    --------
    Counts, and real-valued data through the quantile encoding (short fits; the default ``max_steps`` is 3000):

    >>> import numpy as np
    >>> from deconf.models import PoissonFactorization
    >>> from deconf.testing import poisson_factor_data, ppca_data
    >>> counts = poisson_factor_data(200, 6, 2, seed=0).x
    >>> pf = PoissonFactorization(2, max_steps=30, progress=False).fit(counts, seed=0)
    >>> z = pf.transform(counts)
    >>> z.shape, bool((z > 0).all())  # non-negative factors
    ((200, 2), True)
    >>> x = ppca_data(200, 6, 2, seed=0).x
    >>> pfq = PoissonFactorization(2, encode="quantile", n_bins=5, max_steps=30, progress=False).fit(x, seed=0)
    >>> pfq.net_.edges.shape, pfq.sample_obs(pfq.sample_latent(x, 2), seed=0).shape
    (torch.Size([6, 4]), (2, 200, 6))
    """

    kind = "pf"

    def __init__(
        self,
        latent_dim: int = 1,
        *,
        prior_shape: float = 0.3,
        prior_rate: float = 0.3,
        encode: str | None = None,
        n_bins: int = 10,
        hidden: tuple[int, ...] = (64,),
        lr: float = 1e-2,
        batch_size: int | None = 256,
        max_steps: int = 3000,
        tol: float = 1e-4,
        progress: bool | None = None,
    ) -> None:
        super().__init__(latent_dim)
        self.prior_shape = prior_shape
        self.prior_rate = prior_rate
        self.encode = encode
        self.n_bins = n_bins
        self.hidden = hidden
        self._init_svi(lr=lr, batch_size=batch_size, max_steps=max_steps, tol=tol, progress=progress)

    def _check_params(self) -> None:
        super()._check_params()
        prior_shape, prior_rate = self.prior_shape, self.prior_rate
        if not (
            isinstance(prior_shape, (int, float)) and isinstance(prior_rate, (int, float)) and prior_shape > 0 and prior_rate > 0
        ):
            raise ValueError(f"prior_shape and prior_rate must be positive; got {prior_shape!r}, {prior_rate!r}")
        if self.encode not in (None, "quantile"):
            raise ValueError(f"encode must be None (count data) or 'quantile'; got {self.encode!r}")
        _check_bins(self.n_bins)
        check_widths(self.hidden, "hidden", allow_empty=True)

    def __sklearn_tags__(self) -> Any:
        tags = super().__sklearn_tags__()
        tags.input_tags.positive_only = self.encode is None  # counts (non-negative integers) unless binned here
        return tags

    @property
    def _prior(self) -> tuple[float, float]:
        """(a, b) of the Gamma priors as floats."""
        return float(self.prior_shape), float(self.prior_rate)

    # ------------------------------------------------------------------ counts
    def _counts(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """The data as counts: binned with the stored edges, or checked to be counts already."""
        if self.encode == "quantile":
            return bin_counts(x, self.net_.edges)
        check_counts(
            x, mask, who="PoissonFactorization",
            hint="Encode real-valued data as counts with PoissonFactorization(latent_dim, encode='quantile') "
            "(bins each feature at its training quantiles; see deconf.models.poisson.quantile_counts).",
        )  # fmt: skip
        return x

    # ------------------------------------------------------------------ engine hooks
    def _build(self, n_features: int) -> nn.Module:
        return _PFNet(n_features, self.latent_dim, tuple(self.hidden), int(self.n_bins) if self.encode else None)

    def _elbo(self) -> ELBO:
        return CompiledTrace_ELBO(max_plate_nesting=1)

    def _fit(self, x: torch.Tensor, mask: torch.Tensor | None, *, seed: int) -> None:
        if self.encode is None:
            self._counts(x, mask)  # fail before building anything
        super()._fit(x, mask, seed=seed)

    def _init_from_data(self, x: torch.Tensor, mask: torch.Tensor | None) -> None:
        net = self.net_
        with torch.no_grad():
            if self.encode == "quantile":
                net.edges.copy_(quantile_edges(x, mask, int(self.n_bins)))
                net.bin_values.copy_(bin_values(x, mask, net.edges))
            counts = self._counts(x, mask)
            m = torch.ones_like(counts) if mask is None else mask.to(counts.dtype)
            rate = (counts * m).sum(0) / m.sum(0).clamp_min(1.0)
            k = self.latent_dim
            net.w_loc.copy_((rate / k).clamp_min(1e-2).log() + 0.3 * torch.randn(k, x.shape[1]))
        net.encoder.init_output(0.0, 0.5)

    def _fit_data(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        return self._counts(x, mask)

    # ------------------------------------------------------------------ Pyro
    def model(
        self,
        obs: torch.Tensor | None = None,
        *,
        mask: torch.Tensor | None = None,
        num_rows: int | None = None,
        subsample: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``w ~ Gamma(a, b)``, ``z ~ Gamma(a, b)`` under ``plate("data")``, ``obs ~ Poisson(z w)`` (counts).

        ``obs`` are counts (binned already when ``encode="quantile"``); masked entries are ignored.
        """
        net = self._net()
        k, p = net.w_loc.shape
        a, b = self._prior
        w = pyro.sample("w", dist.Gamma(torch.full((k, p), a), torch.full((k, p), b)).to_event(2))
        n = obs.shape[0] if obs is not None else (num_rows or 1)
        with pyro.plate("data", n, subsample=subsample):
            z = pyro.sample("z", dist.Gamma(torch.full((k,), a), torch.full((k,), b)).to_event(1))
            fx = dist.Poisson(z @ w)
            if mask is not None:
                fx = fx.mask(take(mask, subsample))
            return pyro.sample("obs", fx.to_event(1), obs=take(obs, subsample))

    def guide(
        self,
        obs: torch.Tensor | None = None,
        *,
        mask: torch.Tensor | None = None,
        num_rows: int | None = None,
        subsample: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``w ~ LogNormal(w_loc, w_scale)`` and the amortized ``z ~ LogNormal(m(u), s(u)^2)`` (prior without obs)."""
        net = self._net()
        pyro.sample("w", dist.LogNormal(net.w_loc, net.w_scale()).to_event(2))
        if obs is None:
            k = self.latent_dim
            a, b = self._prior
            with pyro.plate("data", num_rows or 1):
                return pyro.sample("z", dist.Gamma(torch.full((k,), a), torch.full((k,), b)).to_event(1))
        with pyro.plate("data", obs.shape[0], subsample=subsample):
            loc, scale = net.encode(take(obs, subsample), take(mask, subsample))
            return pyro.sample("z", dist.LogNormal(loc, scale).to_event(1))

    # ------------------------------------------------------------------ posterior
    def _posterior_mean(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        loc, scale = self.net_.encode(self._counts(x, mask), mask)
        return (loc + 0.5 * scale**2).exp()

    def _sample_latent(self, x: torch.Tensor, mask: torch.Tensor | None, s: int, gen: torch.Generator) -> torch.Tensor:
        loc, scale = self.net_.encode(self._counts(x, mask), mask)
        return lognormal_draws(loc, scale, s, gen, positive=True)[0]

    def _obs_dist(self, z: torch.Tensor) -> dist.Poisson:
        return dist.Poisson(z @ self.net_.w_mean())

    def _obs_value(self, x: torch.Tensor) -> torch.Tensor:
        return self._counts(x, None)

    def _sample_obs(self, z: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        counts = torch.poisson(z @ self.net_.w_mean(), generator=gen)
        if self.encode != "quantile":
            return counts
        idx = counts.long().clamp_max(int(self.n_bins) - 1)  # counts above the top bin map to the top bin
        vals = self.net_.bin_values  # (p, B)
        return vals.T.gather(0, idx.reshape(-1, idx.shape[-1])).reshape(idx.shape)

    def _log_weights(self, x: torch.Tensor, mask: torch.Tensor | None, s: int, gen: torch.Generator) -> torch.Tensor:
        counts = self._counts(x, mask)
        loc, scale = self.net_.encode(counts, mask)
        z, logq = lognormal_draws(loc, scale, s, gen, positive=True)
        lp = dist.Poisson(z @ self.net_.w_mean()).log_prob(counts)
        if mask is not None:
            lp = lp * mask
        prior = dist.Gamma(*self._prior).log_prob(z).sum(-1)
        return lp.sum(-1) + prior - logq
