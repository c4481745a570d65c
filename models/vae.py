"""Variational autoencoder: a nonlinear Gaussian factor model with an amortized Gaussian encoder.

Generative model (Kingma & Welling 2014)::

    z_i ~ N(0, I_k),    x_i | z_i ~ N(f(z_i), diag(sigma^2))

with f an MLP decoder and a learned per-feature noise scale sigma. The guide is the amortized encoder
q(z_i | x_i,obs) = N(m(u_i), diag(s(u_i)^2)) with input u_i = [x_i * mask_i, mask_i] (x standardised with the
training mean and scale), so it gives z for new and partially observed rows without refitting; it is trained
with the fitting mask, and missing entries drop out of the likelihood through ``Distribution.mask``.
Fitted by :func:`deconf.models.svi.run_svi` with the compiled ``Trace_ELBO`` (``CompiledTrace_ELBO``).
"""

from __future__ import annotations

import pyro
import pyro.distributions as dist
import torch
from pyro.infer import ELBO
from torch import nn

from .nets import MaskedEncoder, column_moments, mlp, positive, softplus_inv
from .svi import CompiledTrace_ELBO, SVIFactorModel, lognormal_draws, take
from .validation import check_widths


class _VAENet(nn.Module):
    """Encoder, decoder, noise scale and the standardisation constants of one fitted VAE."""

    def __init__(self, p: int, k: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.encoder = MaskedEncoder(p, hidden, k)
        self.decoder = mlp([k, *reversed(hidden), p])
        self.noise_raw = nn.Parameter(torch.full((p,), softplus_inv(0.5)))
        self.register_buffer("x_mean", torch.zeros(p))
        self.register_buffer("x_scale", torch.ones(p))
        self.zero_k = torch.zeros(k)  # prior location (not state)

    def encode(self, x: torch.Tensor, mask: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        return self.encoder((x - self.x_mean) / self.x_scale, mask)

    def decode(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc = self.x_mean + self.x_scale * self.decoder(z)
        return loc, self.x_scale * positive(self.noise_raw)


class VAE(SVIFactorModel):
    """Variational autoencoder with a Gaussian decoder (learned noise) and an amortized Gaussian encoder.

    Parameters
    ----------
    latent_dim : int
        k, the width of z.
    hidden : tuple of int
        Hidden widths of the encoder (the decoder mirrors them); ``()`` gives a linear encoder and a linear
        decoder, i.e. PPCA with a diagonal-noise likelihood fitted by amortized SVI.
    lr : float
        Adam learning rate.
    batch_size : int or None
        Minibatch size (``pyro.plate(subsample_size=...)``); None or >= n is full batch.
    max_steps, tol : int, float
        Step cap and the relative-ELBO-change rule of :mod:`deconf.models.svi`.
    progress : bool or None
        tqdm bar showing the ELBO; None shows it only when stderr is a terminal.

    Attributes
    ----------
    net_ : torch.nn.Module
        ``encoder``, ``decoder``, ``noise_raw`` and the training mean/scale ``x_mean``, ``x_scale``.
    losses_ : list of float
        Negative ELBO at every SVI step.
    n_iter_ : int
        SVI steps taken.

    Notes
    -----
    ``posterior_mean`` is the encoder mean, ``sample_latent`` draws from the encoder, ``score_samples`` is the
    importance-weighted estimate of :meth:`SVIFactorModel._score_samples` (64 encoder draws).

    References
    ----------
    Kingma, D. P. & Welling, M. (2014). Auto-encoding variational Bayes. ICLR.
    Rezende, D. J., Mohamed, S. & Wierstra, D. (2014). Stochastic backpropagation and approximate inference in
    deep generative models. ICML.

    Examples
    --------
    A short fit on nonlinear data (real fits take more steps; the default ``max_steps`` is 3000):

    >>> from deconf.models import VAE
    >>> from deconf.testing import nonlinear_data
    >>> x = nonlinear_data(200, 5, 1, seed=0).x
    >>> vae = VAE(latent_dim=1, hidden=(16,), max_steps=30, progress=False).fit(x, seed=0)
    >>> vae.transform(x).shape, vae.n_iter_, len(vae.losses_)
    ((200, 1), 30, 30)
    >>> vae.score_samples(x[:10]).shape  # importance-weighted estimates of log p(x_i)
    (10,)
    """

    kind = "vae"

    def __init__(
        self,
        latent_dim: int = 1,
        *,
        hidden: tuple[int, ...] = (64,),
        lr: float = 5e-3,
        batch_size: int | None = 256,
        max_steps: int = 3000,
        tol: float = 1e-4,
        progress: bool | None = None,
    ) -> None:
        super().__init__(latent_dim)
        self.hidden = hidden
        self._init_svi(lr=lr, batch_size=batch_size, max_steps=max_steps, tol=tol, progress=progress)

    def _check_params(self) -> None:
        super()._check_params()
        check_widths(self.hidden, "hidden", allow_empty=True)

    # ------------------------------------------------------------------ engine hooks
    def _build(self, n_features: int) -> nn.Module:
        return _VAENet(n_features, self.latent_dim, tuple(self.hidden))

    def _elbo(self) -> ELBO:
        return CompiledTrace_ELBO(max_plate_nesting=1)

    def _init_from_data(self, x: torch.Tensor, mask: torch.Tensor | None) -> None:
        mean, scale = column_moments(x, mask)
        self.net_.x_mean.copy_(mean)
        self.net_.x_scale.copy_(scale)

    # ------------------------------------------------------------------ Pyro
    def model(
        self,
        obs: torch.Tensor | None = None,
        *,
        mask: torch.Tensor | None = None,
        num_rows: int | None = None,
        subsample: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``z ~ N(0, I)`` and ``obs ~ N(f(z), sigma^2)`` (masked entries ignored) under ``plate("data")``."""
        net = self._net()
        n = obs.shape[0] if obs is not None else (num_rows or 1)
        with pyro.plate("data", n, subsample=subsample):
            z = pyro.sample("z", dist.Normal(net.zero_k, 1.0).to_event(1))
            loc, scale = net.decode(z)
            fx = dist.Normal(loc, scale)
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
        """The amortized encoder ``z ~ N(m(u), s(u)^2)``, u = [x * mask, mask] (the prior when ``obs`` is None)."""
        net = self._net()
        if obs is None:
            with pyro.plate("data", num_rows or 1):
                return pyro.sample("z", dist.Normal(net.zero_k, 1.0).to_event(1))
        with pyro.plate("data", obs.shape[0], subsample=subsample):
            loc, scale = net.encode(take(obs, subsample), take(mask, subsample))
            return pyro.sample("z", dist.Normal(loc, scale).to_event(1))

    # ------------------------------------------------------------------ posterior
    def _posterior_mean(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        return self.net_.encode(x, mask)[0]

    def _sample_latent(self, x: torch.Tensor, mask: torch.Tensor | None, s: int, gen: torch.Generator) -> torch.Tensor:
        loc, scale = self.net_.encode(x, mask)
        return lognormal_draws(loc, scale, s, gen, positive=False)[0]

    def _obs_dist(self, z: torch.Tensor) -> dist.Normal:
        return dist.Normal(*self.net_.decode(z))

    def _sample_obs(self, z: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        loc, scale = self.net_.decode(z)
        return loc + scale * torch.randn(loc.shape, generator=gen, dtype=loc.dtype)

    def _log_weights(self, x: torch.Tensor, mask: torch.Tensor | None, s: int, gen: torch.Generator) -> torch.Tensor:
        loc, scale = self.net_.encode(x, mask)
        z, logq = lognormal_draws(loc, scale, s, gen, positive=False)
        lp = dist.Normal(*self.net_.decode(z)).log_prob(x)
        if mask is not None:
            lp = lp * mask
        return lp.sum(-1) + dist.Normal(0.0, 1.0).log_prob(z).sum(-1) - logq
