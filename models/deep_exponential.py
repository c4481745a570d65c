"""Sparse gamma deep exponential family (DEF) with an amortized log-normal encoder.

Generative model (Ranganath, Tang, Charlin & Blei 2015, the sparse gamma DEF; Pyro's ``sparse_gamma_def``
example follows the same model). Layer widths bottom to top are K_0 = ``latent_dim``, K_1, ..., K_{L-1} =
``layers``::

    w_l      ~ Gamma(a_w, b_w)                   (K_l, K_{l-1}),  l = 1 .. L-1
    z_{L-1}  ~ Gamma(a_z, b_z)                   top layer, (n, K_{L-1})
    z_l      ~ Gamma(a_z, a_z / (z_{l+1} w_{l+1}))  so E[z_l | z_{l+1}] = z_{l+1} w_{l+1}
    x | z_0  ~ Poisson(z_0 w_0),    w_0 ~ Gamma(a_w, b_w)          (likelihood="poisson", counts)
    x | z_0  ~ N(mu + s * (z_0 w_0), s^2 sigma^2),  w_0 ~ N(0, 1)  (likelihood="normal", real data; mu, s the
                                                                     training mean and scale, sigma learned)

Pyro sites: ``"z"`` = z_0, ``"z_1"``, ..., ``"w"`` = w_0, ``"w_1"``, ..., ``"obs"``. The substitute confounder
is the bottom layer z_0, the one that generates x directly (so ``latent_dim`` is its width and
``posterior_mean`` returns E_q[z_0 | x]); the upper layers only shape its prior.

The guide is mean-field: log-normal q(w_l) (normal q(w_0) for the normal likelihood) with global variational
parameters, and one amortized encoder giving log-normal q(z_l | x_obs) for every layer from
u = [t(x) * mask, mask] (t = log1p for counts, standardisation for real data), so new and partially observed
rows get z without refitting. Fitted by :func:`deconf.models.svi.run_svi` with ``TraceMeanField_ELBO``.
"""

from __future__ import annotations

import math
from typing import Any

import pyro
import pyro.distributions as dist
import torch
from pyro.infer import ELBO, TraceMeanField_ELBO
from torch import nn

from .nets import MaskedEncoder, column_moments, positive, softplus_inv
from .svi import SVIFactorModel, lognormal_draws, take
from .validation import check_counts, check_widths

_SOFTPLUS_INV_01 = softplus_inv(0.1)


class _DEFNet(nn.Module):
    """Global variational parameters, the observation-layer parameters and the encoder of one fitted DEF."""

    def __init__(self, p: int, widths: tuple[int, ...], hidden: tuple[int, ...], likelihood: str) -> None:
        super().__init__()
        self.widths = widths
        self.encoder = MaskedEncoder(p, hidden, sum(widths))
        shapes = [(widths[0], p)] + [(widths[l], widths[l - 1]) for l in range(1, len(widths))]
        self.w_loc = nn.ParameterList([nn.Parameter(torch.zeros(s)) for s in shapes])
        self.w_scale_raw = nn.ParameterList([nn.Parameter(torch.full(s, _SOFTPLUS_INV_01)) for s in shapes])
        self.normal = likelihood == "normal"
        if self.normal:
            self.bias = nn.Parameter(torch.zeros(p))
            self.noise_raw = nn.Parameter(torch.full((p,), softplus_inv(0.5)))
            self.register_buffer("x_mean", torch.zeros(p))
            self.register_buffer("x_scale", torch.ones(p))

    def w_scale(self, l: int) -> torch.Tensor:
        return positive(self.w_scale_raw[l])

    def w_mean(self, l: int) -> torch.Tensor:
        """E_q[w_l]: exp(loc + scale^2 / 2), or loc for the normal observation weights."""
        if l == 0 and self.normal:
            return self.w_loc[0]
        return (self.w_loc[l] + 0.5 * self.w_scale(l) ** 2).exp()

    def encode(self, x: torch.Tensor, mask: torch.Tensor | None) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(loc, scale) of the log-normal q(z_l | x) for each layer, bottom first."""
        u = (x - self.x_mean) / self.x_scale if self.normal else x.log1p()
        loc, scale = self.encoder(u, mask)
        return list(zip(loc.split(self.widths, -1), scale.split(self.widths, -1)))

    def obs_dist(self, z0: torch.Tensor, w0: torch.Tensor) -> dist.Distribution:
        if self.normal:
            loc = self.x_mean + self.x_scale * (z0 @ w0 + self.bias)
            return dist.Normal(loc, self.x_scale * positive(self.noise_raw))
        return dist.Poisson(z0 @ w0)


class DeepExponentialFamily(SVIFactorModel):
    """The sparse gamma deep exponential family, fitted by amortized mean-field SVI.

    Parameters
    ----------
    latent_dim : int
        K_0, the width of the bottom layer z_0 (the substitute confounder).
    layers : tuple of int
        Widths of the layers above z_0, from the one just above it to the top; ``()`` gives Poisson
        factorization (one layer).
    likelihood : {"poisson", "normal"}
        Observation layer: Poisson for non-negative integer counts, Normal for real-valued data.
    z_shape, z_rate : float
        a_z (shape of every layer) and b_z (rate of the top layer).
    w_shape, w_rate : float
        Gamma(a_w, b_w) prior of the gamma weights.
    hidden : tuple of int
        Hidden widths of the encoder.
    lr, batch_size, max_steps, tol, progress
        SVI settings, as for :class:`~deconf.models.VAE`.

    Attributes
    ----------
    net_ : torch.nn.Module
        ``encoder``, ``w_loc``/``w_scale_raw`` (one per layer, bottom first) and, for ``likelihood="normal"``,
        ``bias``, ``noise_raw``, ``x_mean``, ``x_scale``.
    losses_, n_iter_
        Per-step negative ELBO and the number of steps.

    Notes
    -----
    ``posterior_mean`` is E_q[z_0 | x]; ``sample_latent`` draws z_0; ``log_prob_obs`` and ``sample_obs`` use
    the weights at their posterior mean E_q[w_0]; ``score_samples`` is the importance-weighted estimate of
    :meth:`SVIFactorModel._score_samples` over all local layers (64 encoder draws, weights at E_q[w]).

    References
    ----------
    Ranganath, R., Tang, L., Charlin, L. & Blei, D. M. (2015). Deep exponential families. AISTATS.

    Examples
    --------
    Two layers on counts, and the Normal observation layer for real-valued data (short fits; the default
    ``max_steps`` is larger):

    >>> from deconf.models import DeepExponentialFamily
    >>> from deconf.testing import poisson_factor_data, ppca_data
    >>> counts = poisson_factor_data(200, 6, 2, seed=0).x
    >>> deep = DeepExponentialFamily(2, layers=(1,), max_steps=30, progress=False).fit(counts, seed=0)
    >>> deep.widths, deep.transform(counts).shape
    ((2, 1), (200, 2))
    >>> x = ppca_data(200, 6, 2, seed=0).x
    >>> real = DeepExponentialFamily(2, likelihood="normal", max_steps=30, progress=False).fit(x, seed=0)
    >>> real.posterior_mean(x).shape
    (200, 2)
    """

    kind = "def"

    def __init__(
        self,
        latent_dim: int = 1,
        *,
        layers: tuple[int, ...] = (8,),
        likelihood: str = "poisson",
        z_shape: float = 0.3,
        z_rate: float = 0.3,
        w_shape: float = 0.3,
        w_rate: float = 0.3,
        hidden: tuple[int, ...] = (64,),
        lr: float = 1e-2,
        batch_size: int | None = 256,
        max_steps: int = 3000,
        tol: float = 1e-4,
        progress: bool | None = None,
    ) -> None:
        super().__init__(latent_dim)
        self.layers = layers
        self.likelihood = likelihood
        self.z_shape, self.z_rate, self.w_shape, self.w_rate = z_shape, z_rate, w_shape, w_rate
        self.hidden = hidden
        self._init_svi(lr=lr, batch_size=batch_size, max_steps=max_steps, tol=tol, progress=progress)

    def _check_params(self) -> None:
        super()._check_params()
        check_widths(self.layers, "layers", allow_empty=True)
        if self.likelihood not in ("poisson", "normal"):
            raise ValueError(f"likelihood must be 'poisson' (counts) or 'normal' (real data); got {self.likelihood!r}")
        for name in ("z_shape", "z_rate", "w_shape", "w_rate"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0):
                raise ValueError(f"{name} must be positive; got {v!r}")
        check_widths(self.hidden, "hidden", allow_empty=True)

    def __sklearn_tags__(self) -> Any:
        tags = super().__sklearn_tags__()
        tags.input_tags.positive_only = self.likelihood == "poisson"  # counts (non-negative integers)
        return tags

    @property
    def widths(self) -> tuple[int, ...]:
        """Layer widths bottom to top, ``(latent_dim, *layers)``."""
        return (int(self.latent_dim), *self.layers)

    @property
    def _shapes(self) -> tuple[float, float, float, float]:
        """(a_z, b_z, a_w, b_w) as floats."""
        return float(self.z_shape), float(self.z_rate), float(self.w_shape), float(self.w_rate)

    # ------------------------------------------------------------------ data
    def _check(self, x: torch.Tensor, mask: torch.Tensor | None) -> None:
        if self.likelihood == "poisson":
            check_counts(
                x, mask, who="DeepExponentialFamily(likelihood='poisson')",
                hint="Use likelihood='normal' for real-valued data, or encode it as counts with "
                "deconf.models.poisson.quantile_counts.",
            )  # fmt: skip

    # ------------------------------------------------------------------ engine hooks
    def _build(self, n_features: int) -> nn.Module:
        return _DEFNet(n_features, self.widths, tuple(self.hidden), self.likelihood)

    def _elbo(self) -> ELBO:
        return TraceMeanField_ELBO(max_plate_nesting=1)

    def _fit(self, x: torch.Tensor, mask: torch.Tensor | None, *, seed: int) -> None:
        self._check(x, mask)
        super()._fit(x, mask, seed=seed)

    def _init_from_data(self, x: torch.Tensor, mask: torch.Tensor | None) -> None:
        net = self.net_
        mean, scale = column_moments(x, mask)
        widths = self.widths
        a_z, b_z, a_w, b_w = self._shapes
        # prior mean of z_0 under the upper layers: E[z_top] = a_z / b_z, E[w] = a_w / b_w per link
        ez = a_z / b_z
        for l in range(len(widths) - 1, 0, -1):
            ez = ez * widths[l] * a_w / b_w
        with torch.no_grad():
            for l in range(1, len(widths)):
                net.w_loc[l].copy_(math.log(a_w / b_w) + 0.3 * torch.randn(net.w_loc[l].shape))
            if net.normal:
                net.x_mean.copy_(mean)
                net.x_scale.copy_(scale)
                net.w_loc[0].copy_(0.1 * torch.randn(net.w_loc[0].shape) / ez)
            else:
                k = widths[0]
                net.w_loc[0].copy_((mean / (k * ez)).clamp_min(1e-3).log() + 0.3 * torch.randn(k, x.shape[1]))
        net.encoder.init_output(0.0, 0.5)
        with torch.no_grad():  # start every layer's q(z_l) at its prior mean
            last = net.encoder[-1]
            off, ez_l = 0, a_z / b_z
            locs = []
            for l in range(len(widths) - 1, -1, -1):
                locs.append((l, math.log(ez_l)))
                if l > 0:
                    ez_l = ez_l * widths[l] * a_w / b_w
            for l, v in sorted(locs):
                last.bias[off : off + widths[l]] = v
                off += widths[l]

    # ------------------------------------------------------------------ Pyro
    def _site(self, name: str, l: int) -> str:
        return name if l == 0 else f"{name}_{l}"

    def _prior_layers(self, ws: list[torch.Tensor]) -> torch.Tensor:
        """Sample z_{L-1}, ..., z_0 from the prior given weights ``ws`` (inside the data plate); returns z_0."""
        widths = self.widths
        top = len(widths) - 1
        kt = widths[top]
        a_z, b_z, _, _ = self._shapes
        z = pyro.sample(self._site("z", top), dist.Gamma(torch.full((kt,), a_z), torch.full((kt,), b_z)).to_event(1))
        for l in range(top - 1, -1, -1):
            z = pyro.sample(self._site("z", l), dist.Gamma(a_z, a_z / (z @ ws[l + 1])).to_event(1))
        return z

    def _prior_z(self, ws: list[torch.Tensor], n: int) -> torch.Tensor:
        with pyro.plate("data", n):
            return self._prior_layers(ws)

    def model(
        self,
        obs: torch.Tensor | None = None,
        *,
        mask: torch.Tensor | None = None,
        num_rows: int | None = None,
        subsample: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The sparse gamma DEF of the module docstring; masked entries of ``obs`` are ignored."""
        net = self._net()
        _, _, a_w, b_w = self._shapes
        ws = []
        for l, loc in enumerate(net.w_loc):
            if l == 0 and net.normal:
                prior = dist.Normal(torch.zeros(loc.shape), 1.0)
            else:
                prior = dist.Gamma(torch.full(loc.shape, a_w), torch.full(loc.shape, b_w))
            ws.append(pyro.sample(self._site("w", l), prior.to_event(2)))
        n = obs.shape[0] if obs is not None else (num_rows or 1)
        with pyro.plate("data", n, subsample=subsample):
            z = self._prior_layers(ws)
            fx = net.obs_dist(z, ws[0])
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
        """Mean-field q(w) and the amortized log-normal q(z_l | x) of every layer (the prior without ``obs``)."""
        net = self._net()
        ws = []
        for l in range(len(net.w_loc)):
            q = dist.Normal if (l == 0 and net.normal) else dist.LogNormal
            ws.append(pyro.sample(self._site("w", l), q(net.w_loc[l], net.w_scale(l)).to_event(2)))
        if obs is None:
            return self._prior_z(ws, num_rows or 1)
        with pyro.plate("data", obs.shape[0], subsample=subsample):
            params = net.encode(take(obs, subsample), take(mask, subsample))
            zs = [pyro.sample(self._site("z", l), dist.LogNormal(loc, scale).to_event(1)) for l, (loc, scale) in
                  reversed(list(enumerate(params)))]  # fmt: skip
            return zs[-1]

    # ------------------------------------------------------------------ posterior
    def _posterior_mean(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        self._check(x, mask)
        loc, scale = self.net_.encode(x, mask)[0]
        return (loc + 0.5 * scale**2).exp()

    def _sample_latent(self, x: torch.Tensor, mask: torch.Tensor | None, s: int, gen: torch.Generator) -> torch.Tensor:
        self._check(x, mask)
        loc, scale = self.net_.encode(x, mask)[0]
        return lognormal_draws(loc, scale, s, gen, positive=True)[0]

    def _obs_dist(self, z: torch.Tensor) -> dist.Distribution:
        return self.net_.obs_dist(z, self.net_.w_mean(0))

    def _obs_value(self, x: torch.Tensor) -> torch.Tensor:
        self._check(x, None)
        return x

    def _sample_obs(self, z: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        fx = self.net_.obs_dist(z, self.net_.w_mean(0))
        if isinstance(fx, dist.Poisson):
            return torch.poisson(fx.rate, generator=gen)
        return fx.loc + fx.scale * torch.randn(fx.loc.shape, generator=gen, dtype=fx.loc.dtype)

    def _log_weights(self, x: torch.Tensor, mask: torch.Tensor | None, s: int, gen: torch.Generator) -> torch.Tensor:
        self._check(x, mask)
        net = self.net_
        draws = [lognormal_draws(loc, scale, s, gen, positive=True) for loc, scale in net.encode(x, mask)]
        zs = [d[0] for d in draws]
        logw = -sum(d[1] for d in draws)
        lp = net.obs_dist(zs[0], net.w_mean(0)).log_prob(x)
        if mask is not None:
            lp = lp * mask
        logw = logw + lp.sum(-1)
        top = len(zs) - 1
        a_z, b_z, _, _ = self._shapes
        logw = logw + dist.Gamma(a_z, b_z).log_prob(zs[top]).sum(-1)
        for l in range(top):
            mean = zs[l + 1] @ net.w_mean(l + 1)
            logw = logw + dist.Gamma(a_z, a_z / mean).log_prob(zs[l]).sum(-1)
        return logw

