"""Deep Markov model: a nonlinear state-space model with a causal (filtering) amortized guide.

Generative model (Krishnan, Shalit & Sontag 2017; Pyro's ``examples/dmm.py``), per episode of length T::

    z_1 ~ N(m_0, diag(s_0^2))                                     (m_0, s_0 learned)
    z_t | z_{t-1} ~ N(mu(z_{t-1}), diag(sigma(z_{t-1})^2))          (gated transition, t >= 2)
    x_t | z_t ~ N(f(z_t), diag(r^2))                               (MLP emission, learned noise r)

in the scale of x standardised by the training mean and standard deviation (stored; every public number is in
the original scale). The gated transition is Pyro's: ``mu(z) = (1 - g(z)) * (A z + a) + g(z) * h(z)`` with an
identity-initialised linear part ``A z + a``, MLPs ``g`` (sigmoid gate) and ``h``, and
``sigma(z) = softplus(W relu(h(z)) + w)``.
With ``inputs="controls"`` a known control u_{t-1} (e.g. the action) enters the transition, ``g`` and ``h`` read
[z, u] and the linear part is ``A z + B u + a`` (B starts at 0), and the guide's GRU reads u_{t-1} beside x_t
(:class:`DeepMarkovModel`).

Guide: a *causal* amortized filter. A forward GRU reads u_t = [x_t * m_t, m_t] (standardised x with unobserved
entries zeroed, and the observed-entries mask m_t), so its state h_t summarises x_{1:t, obs} only, and

    q(z_t | x_{1:t}) = N(loc(h_t), diag(scale(h_t)^2)),   independently over t given x.

We use q(z_t | h_t) rather than Pyro's combiner q(z_t | z_{t-1}, h_t) on purpose: (i) the guide's marginals are
then exact and explicit, so the filtered mean E_q[z_t] (``posterior_mean``) and the filtering draws
(``sample_latent``) need no deterministic propagation of the previous mean, and the online filter is just the
GRU cell plus a linear head; (ii) every z_t is sampled in one vectorised operation after the GRU, while a
combiner needs a Python loop over time steps inside the ELBO (1000-step Hopper episodes); (iii) z_t cannot see
x_{t+1:} by construction (tested). The price is a guide that is mean-field over time given x; the true filtering
distribution p(z_t | x_{1:t}) is a function of x_{1:t} alone, which is what q(z_t | h_t) is asked to match.

Fitting: windows, with the GRU run from the episode start
---------------------------------------------------------
Episodes are cut into windows of ``window_len`` steps (the last one of an episode padded and masked). Each SVI step
takes a minibatch of windows; for a window starting at step s > 1 the GRU state h_{s-1} is computed exactly from
the episode start with the current parameters but without gradient (truncated backpropagation through time), and
z_{s-1} ~ q(z_{s-1} | h_{s-1}) enters the window's first transition term. Because q factorises over time, the sum
of the windows' ELBOs is exactly the ELBO of the whole episodes, so each step's objective is an unbiased
estimate of the full-data ELBO; only the GRU's gradient is truncated at window starts. In Pyro terms z_{s-1} is
the site ``"z_prev"``, drawn by the guide, read by the model, and masked out of both log-densities.
Windows are what makes a step cheap: a full-episode step is bound by the GRU's per-time-step overhead in its
backward pass, which does not shrink with the batch, while a step over short windows pays it only for the window
(plus the no-gradient prefix). Fitted with :func:`deconf.models.svi.run_svi` and Pyro's uncompiled
``Trace_ELBO`` (prefix lengths vary from step to step, so the structure is not static; the few Pyro sites cost
little next to the GRU).

Warm-up: observation overshooting, then the ELBO
------------------------------------------------
The ELBO alone lets z_t be little more than a code of x_t: on expert Hopper demonstrations with a joint angle
dropped, the GRU state h_t linearly predicts the hidden angle well but z_t = loc(h_t) keeps much less of it
(and what it keeps swings from step to step while the ELBO improves). A hidden integrator of observed rates is
what a latent needs to predict *several* steps ahead, so the first ``warmup * max_steps`` SVI steps maximise the
ELBO plus w times an observation-overshooting term (the multi-step prediction terms of Hafner et al. 2019, with
the transition's mean as the rollout)::

    (1 / D) sum_{d=1..D} sum_t log p(x_{t+d} | z_t rolled forward d steps by the mean of the transition),

z_t ~ q(z_t | h_t) the guide's draw, D = ``overshoot``, w falling linearly from 1 to 0 over the warm-up. This
is only an optimisation schedule: the remaining steps maximise the ELBO itself (a
fresh :func:`run_svi` call, so Adam restarts and the convergence rule applies there only), and the fitted model
and guide are the plain ones above. ``overshoot=0`` fits the ELBO from the first step. Annealing over *all* the
steps (``warmup=1``: no ELBO-only phase) recovers a hidden Hopper angle best, but it is not the default because
it costs likelihood, so ``compare`` would rank it lower: recovery and likelihood pull apart here. The measured
R^2 of each variant (``benchmarks/hopper_recovery.py``) is in ``results/sequence/RESULTS.md``.

Sites: ``"z"`` (b, L, k) with event shape (L, k) under ``plate("data")`` over episodes (or windows);
``"obs"`` (b, L, p) with event shape (L, p); ``"z_prev"`` (b, k), z_{s-1} before each window, in both model and
guide with masked (zero) log-density, only while fitting on windows.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pyro
import pyro.distributions as dist
import torch
from pyro.distributions import constraints
from pyro.distributions.torch_distribution import TorchDistribution
from pyro.infer import ELBO, Trace_ELBO
from torch import nn

from .nets import column_moments, loc_scale, masked_input, mlp, positive, softplus_inv
from .sequence import Episodes, SequenceFactorModel, saved_controls_width, step_controls
from .svi import SVIFactorModel, default_progress, run_svi, take
from .validation import check_widths

_LOG_2PI = math.log(2 * math.pi)


def _normal_logpdf(x: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Entry-wise log N(x; loc, scale^2) (broadcasting)."""
    return -0.5 * ((x - loc) / scale) ** 2 - scale.log() - 0.5 * _LOG_2PI


class _DMMNet(nn.Module):
    """GRU filter and head (guide), gated transition, emission and standardisation constants of one fitted DMM."""

    def __init__(self, p: int, k: int, hidden: tuple[int, ...], rnn_dim: int, q: int = 0) -> None:
        super().__init__()
        self.rnn = nn.GRU(2 * p + q, rnn_dim, batch_first=True)
        self.head = nn.Linear(rnn_dim, 2 * k)
        self.gate = mlp([k + q, *hidden, k])
        self.proposal = mlp([k + q, *hidden, k])
        self.lin = nn.Linear(k, k)
        self.trans_scale = nn.Linear(k, k)
        self.emitter = mlp([k, *reversed(hidden), p])
        self.noise_raw = nn.Parameter(torch.full((p,), softplus_inv(0.5)))
        self.z1_loc = nn.Parameter(torch.zeros(k))
        self.z1_raw = nn.Parameter(torch.full((k,), softplus_inv(1.0)))
        self.register_buffer("x_mean", torch.zeros(p))
        self.register_buffer("x_scale", torch.ones(p))
        with torch.no_grad():
            self.lin.weight.copy_(torch.eye(k))
            self.lin.bias.zero_()
        self.n_u = q
        if q:  # controls: a linear input B u in the transition's linear part (zero at the start), standardised u
            self.ctl = nn.Linear(q, k, bias=False)
            nn.init.zeros_(self.ctl.weight)
            self.register_buffer("u_mean", torch.zeros(q))
            self.register_buffer("u_scale", torch.ones(q))

    # ---------------------------------------------------------------- guide
    def inputs(self, x: torch.Tensor, mask: torch.Tensor | None, u: torch.Tensor | None = None) -> torch.Tensor:
        """GRU inputs [standardised x * m, m] (and the standardised previous control u_{t-1} with controls):
        (..., p) -> (..., 2p (+ q))."""
        out = masked_input((x - self.x_mean) / self.x_scale, mask)
        return out if not self.n_u else torch.cat([out, self._need_u(u)], -1)

    def _need_u(self, u: torch.Tensor | None) -> torch.Tensor:
        """The standardised controls (..., q); a DMM with controls refuses None."""
        if u is None:
            raise ValueError("this DMM's transition takes controls: pass controls=")
        return (u - self.u_mean) / self.u_scale

    def run(self, x: torch.Tensor, mask: torch.Tensor | None, h0: torch.Tensor | None = None,
            u: torch.Tensor | None = None) -> torch.Tensor:
        """GRU states h_t for (b, L, p) inputs (and (b, L, q) previous controls u_{t-1}) from the states h0 (b, H)
        before them (zeros: episode start): (b, L, H)."""
        out, _ = self.rnn(self.inputs(x, mask, u), None if h0 is None else h0[None].contiguous())
        return out

    def q(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Guide loc and scale of z_t from the GRU state h_t: (..., H) -> (..., k), (..., k)."""
        return loc_scale(self.head(h))

    # ---------------------------------------------------------------- model
    def z1(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.z1_loc, positive(self.z1_raw)

    def transition(self, z: torch.Tensor, u: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Gated transition: loc and scale of z_t given z_{t-1} (and the control u_{t-1}, (..., q), broadcast
        against z's leading dims): (..., k) -> (..., k), (..., k)."""
        us = self._need_u(u).expand(*z.shape[:-1], self.n_u) if self.n_u else None
        zu = z if us is None else torch.cat([z, us], -1)
        g = torch.sigmoid(self.gate(zu))
        prop = self.proposal(zu)  # (the plain DMM's operations in their original order: its fits stay bit for bit)
        lin = self.lin(z) if us is None else self.lin(z) + self.ctl(us)
        loc = (1 - g) * lin + g * prop
        return loc, positive(self.trans_scale(torch.relu(prop)))

    def emit(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Emission loc and scale of x_t in the original data scale: (..., k) -> (..., p), (p,)."""
        return self.x_mean + self.x_scale * self.emitter(z), self.x_scale * positive(self.noise_raw)

    def overshoot(self, z: torch.Tensor, x: torch.Tensor, m: torch.Tensor | None, depth: int,
                  u: torch.Tensor | None = None) -> torch.Tensor:
        """Mean over d = 1..depth of sum_t log p(x_{t+d} | mean rollout of z_t by d transitions), per row: (b,).

        ``z`` (b, L, k) are the guide's draws of a window, ``x`` (b, L, p) its observations, ``m`` its mask, ``u``
        (b, L, q) its previous controls (with controls: the rollout is given the known controls); the rollout
        applies the transition's mean d times, and the emission density is that of the model.
        """
        zz, total = z, z.new_zeros(z.shape[0])
        for d in range(1, min(depth, z.shape[1] - 1) + 1):
            zz = self.transition(zz[:, :-1], None if u is None else u[:, d:])[0]
            lp = _normal_logpdf(x[:, d:], *self.emit(zz))
            total = total + (lp if m is None else lp * m[:, d:]).sum((-2, -1))
        return total / depth


class _MarkovChain(TorchDistribution):
    """p(z_{1:L} | z_0) of one window per batch row, event shape (L, k).

    ``first`` (b,) True where the window starts its episode: z_1 ~ N(m_0, s_0) there, z_1 ~ p(. | z_prev) elsewhere.
    ``steps`` (b, L) True on real (not padded) steps; padded steps add nothing to ``log_prob``. ``u`` (b, L, q):
    the previous controls u_{t-1} of each step, for a DMM whose transition takes them (None otherwise).
    """

    arg_constraints: dict = {}
    support = constraints.independent(constraints.real, 2)
    has_rsample = False

    def __init__(
        self, net: _DMMNet, first: torch.Tensor, z_prev: torch.Tensor | None, steps: torch.Tensor,
        u: torch.Tensor | None = None, validate_args: Any = None,
    ) -> None:
        self.net, self.first, self.z_prev, self.steps, self.u = net, first, z_prev, steps, u
        b, length = steps.shape
        super().__init__(torch.Size([b]), torch.Size([length, net.z1_loc.shape[0]]), validate_args=validate_args)

    def expand(self, batch_shape: Any, _instance: Any = None) -> "_MarkovChain":
        if tuple(batch_shape) != tuple(self.batch_shape):
            raise NotImplementedError("_MarkovChain cannot be expanded")
        return self

    def log_prob(self, z: torch.Tensor) -> torch.Tensor:
        loc0, scale0 = self.net.z1()
        lp_first = _normal_logpdf(z[..., 0, :], loc0, scale0).sum(-1)
        u = self.u
        if self.z_prev is not None:
            tl, ts = self.net.transition(self.z_prev, None if u is None else u[:, 0])
            lp_first = torch.where(self.first, lp_first, _normal_logpdf(z[..., 0, :], tl, ts).sum(-1))
        tl, ts = self.net.transition(z[..., :-1, :], None if u is None else u[:, 1:])
        lp = torch.cat([lp_first[..., None], _normal_logpdf(z[..., 1:, :], tl, ts).sum(-1)], -1)
        return (lp * self.steps).sum(-1)

    def sample(self, sample_shape: torch.Size = torch.Size()) -> torch.Tensor:
        with torch.no_grad():
            shape = torch.Size(sample_shape) + self.batch_shape
            loc0, scale0 = self.net.z1()
            z = loc0 + scale0 * torch.randn((*shape, loc0.shape[0]), dtype=loc0.dtype)
            u = self.u
            if self.z_prev is not None:
                tl, ts = self.net.transition(self.z_prev, None if u is None else u[:, 0])
                z = torch.where(self.first[:, None], z, tl + ts * torch.randn(z.shape, dtype=z.dtype))
            out = [z]
            for t in range(1, self.event_shape[0]):
                tl, ts = self.net.transition(out[-1], None if u is None else u[:, t])
                out.append(tl + ts * torch.randn(tl.shape, dtype=tl.dtype))
            return torch.stack(out, -2)


class _Warmup:
    """The warm-up's overshooting weight, 1 - n / steps at the n-th model call (one call per SVI step)."""

    def __init__(self, depth: int, steps: int) -> None:
        self.depth, self.steps, self.n = depth, steps, 0

    def weight(self) -> float:
        w = max(0.0, 1.0 - self.n / self.steps)
        self.n += 1
        return w


class DMMFilter:
    """The DMM's :class:`~deconf.models.sequence.OnlineFilter`: one GRU state per environment.

    ``step`` computes the guide's GRU cell and head (the equations of ``torch.nn.GRUCell``) in numpy on the
    fitted weights, with the input standardisation folded into the first product: a vector env calls it once
    per step, and at 8 envs numpy is about 4x faster than torch's per-call dispatch. Its numbers are
    :meth:`DeepMarkovModel.posterior_mean`'s to float rounding (tested).

    Parameters
    ----------
    net : the fitted DMM's module
    num_envs : int
        Number of parallel episodes.
    """

    def __init__(self, net: _DMMNet, num_envs: int = 1) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer; got {num_envs!r}")
        self.num_envs = int(num_envs)
        rnn = net.rnn
        w_ih, w_hh, b_ih, b_hh = (getattr(rnn, f"{n}_l0").detach().numpy() for n in
                                  ("weight_ih", "weight_hh", "bias_ih", "bias_hh"))
        mean, scale = net.x_mean.numpy(), net.x_scale.numpy()
        p, q = mean.shape[0], net.n_u
        self._p, self._q, self._hidden = p, q, rnn.hidden_size
        # the GRU input is [(x - mean) / scale, observed indicators (all 1 online)] (and (u_prev - u_mean) / u_scale)
        self._w_x = np.ascontiguousarray(w_ih[:, :p].T / scale[:, None])  # (p, 3H)
        self._b_x = b_ih + w_ih[:, p : 2 * p].sum(1) - (mean / scale) @ w_ih[:, :p].T  # (3H,)
        if q:
            u_mean, u_scale = net.u_mean.numpy(), net.u_scale.numpy()
            self._w_u = np.ascontiguousarray(w_ih[:, 2 * p :].T / u_scale[:, None])  # (q, 3H)
            self._b_x = self._b_x - (u_mean / u_scale) @ w_ih[:, 2 * p :].T
        self._u_mean = net.u_mean.numpy().astype(np.float64) if q else None  # the fill of a first step's control
        self._first = np.ones(self.num_envs, dtype=bool)  # the next step starts an episode (it has no u_prev)
        self._w_h, self._b_h = np.ascontiguousarray(w_hh.T), b_hh  # (H, 3H), (3H,)
        self._k = int(net.z1_loc.shape[0])
        self._w_z = np.ascontiguousarray(net.head.weight.detach().numpy()[: self._k].T)  # (H, k): the loc half
        self._b_z = net.head.bias.detach().numpy()[: self._k].copy()
        self._dtype = w_ih.dtype
        self._z1 = net.z1()[0].detach().numpy().astype(np.float64)
        self.h = np.zeros((self.num_envs, self._hidden), dtype=self._dtype)
        self.z = np.tile(self._z1, (self.num_envs, 1))

    def _env_mask(self, env_mask: Any) -> np.ndarray:
        if env_mask is None:
            return np.ones(self.num_envs, dtype=bool)
        m = np.asarray(env_mask)
        if m.shape != (self.num_envs,):
            raise ValueError(f"env_mask must have shape ({self.num_envs},); got {m.shape}")
        return m.astype(bool)

    def _cell(self, x: np.ndarray, h: np.ndarray, u: np.ndarray | None = None) -> np.ndarray:
        """One GRU step (PyTorch's gate order r, z, n): x (b, p), h (b, H) (and u_prev (b, q)) -> h' (b, H)."""
        H = self._hidden
        gi = x.astype(self._dtype) @ self._w_x + self._b_x
        if u is not None:
            gi = gi + u.astype(self._dtype) @ self._w_u
        gh = h @ self._w_h + self._b_h
        rz = 1.0 / (1.0 + np.exp(-(gi[:, : 2 * H] + gh[:, : 2 * H])))
        n = np.tanh(gi[:, 2 * H :] + rz[:, :H] * gh[:, 2 * H :])
        return n + rz[:, H:] * (h - n)

    def reset(self, env_mask: np.ndarray | None = None) -> None:
        """Start new episodes where ``env_mask`` (num_envs,) is True (all when omitted); their mean is the prior's."""
        m = self._env_mask(env_mask)
        self.h[m] = 0.0
        self.z[m] = self._z1
        self._first[m] = True

    def step(self, x: np.ndarray, env_mask: np.ndarray | None = None, controls: np.ndarray | None = None) -> np.ndarray:
        """Advance the envs where ``env_mask`` is True with observations ``x`` (num_envs, p); return z (num_envs, k).

        Envs outside ``env_mask`` keep their state and return their current mean (their rows of ``x`` are ignored).
        A model with ``inputs="controls"`` needs ``controls`` (num_envs, q): the control u_{t-1} applied since each
        env's previous step (e.g. the last action); it is not read for an env's first step after a reset.
        """
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (self.num_envs, self._p):
            raise ValueError(f"x must have shape ({self.num_envs}, {self._p}); got {x.shape}")
        # an episode's first step has no previous control: the training mean, 0 once standardised
        u = step_controls(controls, self.num_envs, self._q, self._first, self._u_mean)
        if env_mask is None:  # every env advances: no masked copies
            if not np.isfinite(x.sum()):
                raise ValueError("x contains NaN or inf in an advanced env")
            self.h = self._cell(x, self.h, u)
            self.z = (self.h @ self._w_z + self._b_z).astype(np.float64)
            self._first[:] = False
            return self.z.copy()
        m = self._env_mask(env_mask)
        if not np.isfinite(x[m]).all():
            raise ValueError("x contains NaN or inf in an advanced env")
        if m.any():
            self.h[m] = self._cell(x[m], self.h[m], None if u is None else u[m])
            self.z[m] = self.h[m] @ self._w_z + self._b_z
            self._first[m] = False
        return self.z.copy()


class DeepMarkovModel(SequenceFactorModel, SVIFactorModel):
    """Deep Markov model with Gaussian emissions and a causal GRU filter as guide (see the module docstring).

    Parameters
    ----------
    latent_dim : int
        k, the width of z_t; unlike the static models it may exceed p (a state can be wider than an observation).
    hidden : tuple of int
        Hidden widths of the transition MLPs (gate and proposal) and of the emission MLP (mirrored).
    rnn_dim : int
        Width H of the guide's GRU state.
    window_len : int or None
        Steps per training window (the GRU state at a window's start is computed from the episode start);
        None trains on whole episodes.
    lr : float
        Adam learning rate.
    batch_size : int or None
        Windows per SVI step; None or >= the number of windows is full batch.
    max_steps, tol : int, float
        Step cap and the relative-ELBO-change rule of :mod:`deconf.models.svi`.
    overshoot : int
        Depth D of the warm-up's observation-overshooting term (module docstring); 0: no warm-up.
    warmup : float
        Fraction of ``max_steps`` spent in the warm-up; the overshooting weight falls linearly from 1 to 0 over it.
    progress : bool or None
        tqdm bar showing the ELBO; None shows it only when stderr is a terminal.
    inputs : None or "controls"
        ``"controls"``: the transition also takes a control input that is not emitted,
        z_t | z_{t-1}, u_{t-1} ~ N(mu(z_{t-1}, u_{t-1}), diag(sigma(z_{t-1}, u_{t-1})^2)), with
        ``mu = (1 - g) * (A z + B u + a) + g * h`` (g and h read [z, u]; B starts at 0), and the guide's GRU reads
        u_{t-1} beside x_t. u_t (N, q) is given to every method as ``controls=`` (row t: the control applied after
        x_t, e.g. the action a_t; the online filter's ``step(x, controls=u_prev)``), standardised by its training
        moments. So z can be the state the actions drive rather than a memory of past actions.

    Attributes
    ----------
    net_ : torch.nn.Module
        ``rnn``, ``head`` (guide), ``gate``, ``proposal``, ``lin``, ``trans_scale`` (transition), ``emitter``,
        ``noise_raw`` (emission), ``z1_loc``, ``z1_raw`` (initial state) and the training ``x_mean``, ``x_scale``;
        with controls also ``ctl`` (B) and ``u_mean``, ``u_scale``.
    n_controls_ : int
        q, the width of the controls (``inputs="controls"`` only).
    losses_ : list of float
        Loss (full-data scale) at every SVI step: during the warm-up the negative ELBO minus the weighted
        overshooting term, after it the negative ELBO.
    warmup_steps_ : int
        Warm-up steps taken (``round(warmup * max_steps)``, 0 when ``overshoot`` is 0).
    n_iter_ : int
        SVI steps taken.

    Notes
    -----
    ``posterior_mean`` is the guide's mean E_q[z_t | x_{1:t}] (a filter); ``smoothed_mean`` returns the same
    numbers (the guide never sees the future); ``sample_latent`` draws from q(z_t | x_{1:t}) per row;
    ``score_samples`` is the marginal-particle-filter estimate of :meth:`_score_samples`.

    References
    ----------
    Krishnan, R. G., Shalit, U. & Sontag, D. (2017). Structured inference networks for nonlinear state space
    models. AAAI.
    Kingma, D. P. & Welling, M. (2014). Auto-encoding variational Bayes. ICLR.
    Bica, I., Alaa, A. M. & van der Schaar, M. (2020). Time series deconfounder: estimating treatment effects over
    time in the presence of hidden confounders. ICML.
    Hafner, D., Lillicrap, T., Fischer, I., Villegas, R., Ha, D., Lee, H. & Davidson, J. (2019). Learning latent
    dynamics for planning from pixels. ICML.
    Klaas, M., de Freitas, N. & Doucet, A. (2005). Toward practical N^2 Monte Carlo: the marginal particle
    filter. UAI.

    Examples
    --------
    A very short fit (10 SVI steps, half of them warm-up) of a small DMM on four episodes:

    >>> import numpy as np
    >>> from deconf.models import DeepMarkovModel
    >>> from deconf.testing import lgssm_data
    >>> data = lgssm_data(4, 30, p=3, k=2, seed=0)
    >>> dmm = DeepMarkovModel(latent_dim=2, hidden=(8,), rnn_dim=8, window_len=10, max_steps=10, progress=False)
    >>> dmm = dmm.fit(data.x, episode_starts=data.episode_starts, seed=0)
    >>> dmm.n_iter_, len(dmm.losses_), dmm.warmup_steps_
    (10, 10, 5)
    >>> z = dmm.posterior_mean(data.x, episode_starts=data.episode_starts)
    >>> z.shape, np.allclose(dmm.smoothed_mean(data.x, episode_starts=data.episode_starts), z)  # a filter
    ((120, 2), True)

    The guide is causal: changing the second half of the first episode leaves its first half's z unchanged:

    >>> x = data.x.copy()
    >>> x[15:30] += 5.0
    >>> np.array_equal(dmm.posterior_mean(x, episode_starts=data.episode_starts)[:15], z[:15])
    True
    """

    kind = "dmm"

    def __init__(
        self,
        latent_dim: int = 1,
        *,
        hidden: tuple[int, ...] = (64,),
        rnn_dim: int = 64,
        window_len: int | None = 100,
        lr: float = 3e-3,
        batch_size: int | None = 32,
        max_steps: int = 1000,
        tol: float = 1e-4,
        overshoot: int = 10,
        warmup: float = 0.5,
        progress: bool | None = None,
        inputs: str | None = None,
    ) -> None:
        super().__init__(latent_dim)
        self.inputs = inputs
        self.hidden = hidden
        self.rnn_dim = rnn_dim
        self.window_len = window_len
        self.overshoot = overshoot
        self.warmup = warmup
        self._init_svi(lr=lr, batch_size=batch_size, max_steps=max_steps, tol=tol, progress=progress)

    def _check_params(self) -> None:
        super()._check_params()
        check_widths(self.hidden, "hidden", allow_empty=True)
        rnn_dim, window_len, overshoot, warmup = self.rnn_dim, self.window_len, self.overshoot, self.warmup
        if isinstance(rnn_dim, bool) or not isinstance(rnn_dim, int) or rnn_dim < 1:
            raise ValueError(f"rnn_dim must be a positive integer; got {rnn_dim!r}")
        if window_len is not None and (isinstance(window_len, bool) or not isinstance(window_len, int) or window_len < 2):
            raise ValueError(f"window_len must be an integer >= 2 or None (whole episodes); got {window_len!r}")
        if isinstance(overshoot, bool) or not isinstance(overshoot, int) or overshoot < 0:
            raise ValueError(f"overshoot must be a non-negative integer; got {overshoot!r}")
        if isinstance(warmup, bool) or not isinstance(warmup, (int, float)) or not 0 <= warmup <= 1:
            raise ValueError(f"warmup must be a fraction of max_steps in [0, 1]; got {warmup!r}")
        if self.inputs not in (None, "controls"):
            raise ValueError(f"inputs must be None or 'controls'; got {self.inputs!r}")

    @property
    def uses_controls(self) -> bool:
        """Whether the transition takes controls (``inputs="controls"``): every method then needs ``controls=``."""
        return self.inputs == "controls"

    def _lagged(self, ep: Episodes) -> torch.Tensor | None:
        """(B, T_max, q) the control u_{t-1} before each padded step, or None. An episode's first step has none: it
        gets the training mean, 0 once standardised (so the guide's first input carries no made-up control)."""
        if ep.u is None:
            return None
        u = ep.pad(ep.u)
        first = self.net_.u_mean.to(u.dtype).expand(u.shape[0], 1, u.shape[2])
        return torch.cat([first, u[:, :-1]], 1)

    # ------------------------------------------------------------------ engine hooks
    def _build(self, n_features: int) -> nn.Module:
        q = int(self.n_controls_) if self.uses_controls else 0
        return _DMMNet(n_features, self.latent_dim, tuple(self.hidden), self.rnn_dim, q)

    def _elbo(self) -> ELBO:
        return Trace_ELBO()

    def _log_weights(self, x: Any, mask: Any, s: int, gen: torch.Generator) -> torch.Tensor:  # pragma: no cover
        raise NotImplementedError("the DMM scores episodes with a particle filter (_score_samples)")

    def _fit(self, ep: Episodes, *, seed: int) -> None:  # type: ignore[override]
        pyro.set_rng_seed(seed)
        if ep.u is not None:
            self.n_controls_ = int(ep.u.shape[1])
        self.net_ = net = self._build(int(ep.x.shape[1]))
        mean, scale = column_moments(ep.x, ep.mask)
        net.x_mean.copy_(mean)
        net.x_scale.copy_(scale)
        if ep.u is not None:
            u_mean, u_scale = column_moments(ep.u, None)
            net.u_mean.copy_(u_mean)
            net.u_scale.copy_(torch.where(u_scale > 1e-6, u_scale, torch.ones_like(u_scale)))  # constant: unscaled
        controls = self._lagged(ep)
        lengths = ep.lengths
        t_max = int(lengths.max())
        length = t_max if self.window_len is None else min(int(self.window_len), t_max)
        n_win = -(-t_max // length)
        obs, obs_mask = ep.pad(), ep.observed()
        pad = n_win * length - t_max
        if pad:
            obs = torch.cat([obs, obs.new_zeros(obs.shape[0], pad, obs.shape[2])], 1)
            obs_mask = torch.cat([obs_mask, obs_mask.new_zeros(obs.shape[0], pad, obs.shape[2])], 1)
            if controls is not None:
                controls = torch.cat([controls, controls.new_zeros(obs.shape[0], pad, controls.shape[2])], 1)
        e, w = np.nonzero(np.arange(n_win)[None] * length < lengths[:, None])  # windows holding real steps
        windows = torch.as_tensor(np.stack([e, w * length], 1), dtype=torch.long)
        n = int(windows.shape[0])
        b = None if self.batch_size is None or self.batch_size >= n else self.batch_size
        progress = default_progress() if self.progress is None else bool(self.progress)
        net.train()
        common: dict[str, Any] = dict(
            elbo=self._elbo(), lr=float(self.lr), tol=float(self.tol), window=self.window, progress=progress,
            desc=type(self).__name__, num_rows=n, batch_size=b,
            obs=obs, mask=obs_mask, windows=windows, length=length,
            **({} if controls is None else {"prev_controls": controls}),
        )  # fmt: skip
        warm = int(round(float(self.warmup) * self.max_steps)) if self.overshoot else 0
        losses: list[float] = []
        if warm:  # warm-up: ELBO + decaying overshooting term, no early stop
            sched = _Warmup(self.overshoot, warm)
            losses += run_svi(self.model, self.guide, net, max_steps=warm, patience=warm, seed=seed, overshoot=sched, **common)
        if self.max_steps > warm:  # the ELBO itself, with the convergence rule
            losses += run_svi(
                self.model, self.guide, net, max_steps=self.max_steps - warm, patience=self.patience, seed=seed + warm, **common
            )
        self.warmup_steps_ = warm
        self.losses_ = losses
        self.n_iter_ = len(self.losses_)
        for prm in net.parameters():
            prm.requires_grad_(False)
        net.eval()

    # ------------------------------------------------------------------ Pyro
    @staticmethod
    def _select(
        obs: torch.Tensor,
        mask: torch.Tensor | None,
        windows: torch.Tensor | None,
        length: int | None,
        subsample: torch.Tensor | None,
        controls: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor, torch.Tensor, int, torch.Tensor | None]:
        """The minibatch's window data: x (b, L, p), mask (b, L, p), episode (b,), start (b,), the number of rows,
        and the previous controls (b, L, q) (None without)."""
        if windows is None:  # whole episodes
            rows = int(obs.shape[0])
            idx = torch.arange(rows) if subsample is None else subsample
            return (take(obs, subsample), take(mask, subsample), idx, torch.zeros(len(idx), dtype=torch.long), rows,
                    take(controls, subsample))
        sel = windows if subsample is None else windows[subsample]
        ep, start = sel[:, 0], sel[:, 1]
        t = start[:, None] + torch.arange(int(length or obs.shape[1]))
        return (obs[ep[:, None], t], None if mask is None else mask[ep[:, None], t], ep, start, int(windows.shape[0]),
                None if controls is None else controls[ep[:, None], t])

    def model(
        self,
        obs: torch.Tensor | None = None,
        *,
        mask: torch.Tensor | None = None,
        windows: torch.Tensor | None = None,
        length: int | None = None,
        num_rows: int | None = None,
        num_steps: int | None = None,
        subsample: torch.Tensor | None = None,
        overshoot: _Warmup | None = None,
        prev_controls: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The generative model over padded episodes.

        Parameters
        ----------
        obs : tensor of shape (B, T, p), optional
            Padded episodes (``Episodes.pad()``); None samples ``num_rows`` episodes of ``num_steps`` steps.
        mask : bool tensor of shape (B, T, p), optional
            Observed entries, False in the padding (``Episodes.observed()``).
        windows : long tensor of shape (W, 2), optional
            (episode, start) of the training windows of ``length`` steps; the plate then runs over windows, and
            windows not starting their episode condition on the guide's auxiliary ``"z_prev"``.
        subsample : long tensor, optional
            Minibatch indices into the plate (episodes, or windows).
        overshoot : optional
            During the warm-up only: adds the factor ``"overshoot"``, w times the observation-overshooting term
            (:meth:`_DMMNet.overshoot`), w from the schedule (module docstring). None: the plain model.
        prev_controls : tensor of shape (B, T, q), optional
            With ``inputs="controls"`` (and then required): the *previous* control u_{t-1} at each padded step t
            (already lagged, unlike the public methods' ``controls``; at an episode's first step it is not read by
            the model, and the guide is given the training mean there). When sampling: (num_rows, num_steps, q),
            which also gives the sizes when ``num_rows``/``num_steps`` are omitted.

        Returns
        -------
        tensor of shape (b, L, p): the ``"obs"`` site's value.
        """
        net = self._net()
        if obs is None:
            b, length, u = self._sampling_sizes(prev_controls, num_rows, num_steps)
            with pyro.plate("data", b):
                first = torch.ones(b, dtype=torch.bool)
                z = pyro.sample("z", _MarkovChain(net, first, None, torch.ones(b, length), u))
                return pyro.sample("obs", dist.Normal(*net.emit(z)).to_event(2))
        x, m, _, start, rows, u = self._select(obs, mask, windows, length, subsample, self._given_controls(prev_controls))
        steps = torch.ones(x.shape[:2]) if m is None else m.any(-1).to(x.dtype)
        first = start == 0
        with pyro.plate("data", rows, subsample=subsample):
            z_prev = None
            if windows is not None:  # read the guide's draw of z_{s-1}; it adds nothing to log p or log q
                k = self.latent_dim
                z_prev = pyro.sample("z_prev", dist.Normal(torch.zeros(k), 1.0).to_event(1).mask(False))
            z = pyro.sample("z", _MarkovChain(net, first, z_prev, steps, u))
            if overshoot is not None:
                w = overshoot.weight()
                if w > 0:
                    mf = None if m is None else m.to(x.dtype)
                    pyro.factor("overshoot", w * net.overshoot(z, x, mf, overshoot.depth, u))
            fx = dist.Normal(*net.emit(z))
            if m is not None:
                fx = fx.mask(m)
            return pyro.sample("obs", fx.to_event(2), obs=x)

    def guide(
        self,
        obs: torch.Tensor | None = None,
        *,
        mask: torch.Tensor | None = None,
        windows: torch.Tensor | None = None,
        length: int | None = None,
        num_rows: int | None = None,
        num_steps: int | None = None,
        subsample: torch.Tensor | None = None,
        overshoot: _Warmup | None = None,
        prev_controls: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The causal filter q(z_t | x_{1:t}) = N(loc(h_t), scale(h_t)^2) over ``"z"`` (the prior when ``obs`` is None;
        with controls the GRU also reads u_{t-1}, so q(z_t | x_{1:t}, u_{1:t-1})).

        With ``windows``, the GRU state before each window is computed from the episode start without gradient
        (truncated backpropagation), and z_{s-1} ~ q(z_{s-1} | x_{1:s-1}) is drawn as the auxiliary ``"z_prev"``.
        """
        net = self._net()
        if obs is None:
            b, length, u = self._sampling_sizes(prev_controls, num_rows, num_steps)
            with pyro.plate("data", b):
                first = torch.ones(b, dtype=torch.bool)
                return pyro.sample("z", _MarkovChain(net, first, None, torch.ones(b, length), u))
        controls = self._given_controls(prev_controls)
        x, m, ep, start, rows, u = self._select(obs, mask, windows, length, subsample, controls)
        steps = torch.ones(x.shape[:2], dtype=torch.bool) if m is None else m.any(-1)
        h0 = torch.zeros(x.shape[0], net.rnn.hidden_size)
        if windows is not None and bool((start > 0).any()):
            with torch.no_grad():  # the state before each window, from the episode start
                eps, inv = torch.unique(ep, return_inverse=True)
                end = int(start.max())
                hs = net.run(obs[eps, :end], None if mask is None else mask[eps, :end],
                             u=None if controls is None else controls[eps, :end])
                h0 = torch.where((start > 0)[:, None], hs[inv, (start - 1).clamp_min(0)], h0)
        with pyro.plate("data", rows, subsample=subsample):
            if windows is not None:
                loc, scale = net.q(h0)
                pyro.sample("z_prev", dist.Normal(loc, scale).to_event(1).mask(False))
            loc, scale = net.q(net.run(x, m, h0, u))
            qz = dist.Normal(loc, scale).to_event(1).mask(steps).to_event(1)
            return pyro.sample("z", qz)

    def _given_controls(self, controls: torch.Tensor | None) -> torch.Tensor | None:
        if self.uses_controls and controls is None:
            raise ValueError("this DMM's transition takes controls: pass prev_controls= (B, T, q), the previous "
                             "control at each step")
        if not self.uses_controls and controls is not None:
            raise ValueError("controls are for a DMM with inputs='controls'; this one takes none")
        return controls

    def _sampling_sizes(self, controls: torch.Tensor | None, num_rows: int | None, num_steps: int | None
                        ) -> tuple[int, int, torch.Tensor | None]:
        """(episodes, steps, previous controls) of a draw from the prior: sizes from the controls when given."""
        u = self._given_controls(controls)
        if u is None:
            return num_rows or 1, num_steps or 2, None
        b, length = num_rows or u.shape[0], num_steps or (u.shape[1] if u.ndim == 3 else 2)
        if tuple(u.shape) != (b, length, int(self.n_controls_)):
            raise ValueError(f"prev_controls must have shape ({b}, {length}, {self.n_controls_}) when sampling; got "
                             f"{tuple(u.shape)}")
        return b, length, u

    # ------------------------------------------------------------------ posterior
    def _filter(self, ep: Episodes) -> tuple[torch.Tensor, torch.Tensor]:
        """Guide loc and scale of every row, (N, k) each: the GRU over each padded episode from a zero state."""
        loc, scale = self.net_.q(self.net_.run(ep.pad(), ep.observed() if ep.mask is not None else None,
                                               u=self._lagged(ep)))
        return ep.unpad(loc), ep.unpad(scale)

    def _posterior_mean(self, ep: Episodes) -> torch.Tensor:  # type: ignore[override]
        return self._filter(ep)[0]

    def _smoothed_mean(self, ep: Episodes) -> torch.Tensor:
        """The filtered means: the guide is a filter and never sees x_{t+1:}."""
        return self._filter(ep)[0]

    def _sample_latent(self, ep: Episodes, s: int, gen: torch.Generator) -> torch.Tensor:  # type: ignore[override]
        loc, scale = self._filter(ep)
        return loc + scale * torch.randn((s, *loc.shape), generator=gen, dtype=loc.dtype)

    def _obs_dist(self, z: torch.Tensor) -> dist.Normal:
        return dist.Normal(*self.net_.emit(z))

    def _sample_obs(self, z: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        loc, scale = self.net_.emit(z)
        return loc + scale * torch.randn(loc.shape, generator=gen, dtype=loc.dtype)

    def filter(self, num_envs: int = 1) -> DMMFilter:
        """An online filter over ``num_envs`` parallel episodes: the GRU state per env (see :class:`DMMFilter`)."""
        self._check_fitted()
        return DMMFilter(self.net_, num_envs)

    # ------------------------------------------------------------------ state
    def _extra_state(self) -> dict[str, torch.Tensor]:
        return {"n_controls_": torch.tensor([self.n_controls_], dtype=torch.int64)} if self.uses_controls else {}

    def _set_state(self, tensors: dict[str, torch.Tensor], n_features: int) -> None:
        if self.uses_controls:  # the width of the controls, before the net is built
            self.n_controls_ = saved_controls_width(tensors)
            ctl = tensors.get("net.ctl.weight")
            if ctl is None or ctl.ndim != 2 or ctl.shape[1] != self.n_controls_:
                raise ValueError(f"saved n_controls_ ({self.n_controls_}) does not match the saved net.ctl.weight")
        elif "n_controls_" in tensors:
            raise ValueError("saved DMM has n_controls_ but its inputs are not 'controls'")
        super()._set_state(tensors, n_features)
        for name in ("x_scale", "u_scale") if self.uses_controls else ("x_scale",):
            v = getattr(self.net_, name)
            if not bool(torch.isfinite(v).all() and (v > 0).all()):
                raise ValueError(f"saved net.{name} must be finite and positive")

    # ------------------------------------------------------------------ score
    def _score_samples(self, ep: Episodes) -> torch.Tensor:  # type: ignore[override]
        """One-step predictive log p(x_t,obs | x_{1:t-1,obs}) per row, by a marginal particle filter.

        With S = ``num_score_samples`` (64) draws z_t^(s) ~ q(z_t | x_{1:t}) (the guide as proposal) and the
        previous step's weighted draws (z_{t-1}^(r), W_{t-1}^(r)),

            w_t^(s) = p(x_t,obs | z_t^(s)) * sum_r W_{t-1}^(r) p(z_t^(s) | z_{t-1}^(r)) / q(z_t^(s) | x_{1:t}),
            score_t = log (1/S) sum_s w_t^(s),    W_t^(s) = w_t^(s) / sum_s' w_t^(s'),

        with p(z_1) in place of the mixture at t = 1 (Klaas et al. 2005: the proposal does not depend on the
        ancestor, so the transition density is averaged over all of them, O(S^2) per step). exp(score_t) estimates
        the fitted model's one-step predictive density (consistent as S grows; the product over an episode is
        an unbiased estimate of its likelihood); at a fixed S it is biased low in expectation (Jensen), most
        where q is narrower than the true filtering distribution. A fixed internal seed makes it deterministic.
        """
        net = self.net_
        s = self.num_score_samples
        gen = torch.Generator().manual_seed(0)
        x, m, u = ep.pad(), ep.observed(), self._lagged(ep)
        loc, scale = net.q(net.run(x, m if ep.mask is not None else None, u=u))  # (B, T, k)
        out = torch.zeros(x.shape[:2], dtype=x.dtype)
        logw_prev = z_prev = None
        for t in range(x.shape[1]):
            eps = torch.randn((s, *loc[:, t].shape), generator=gen, dtype=x.dtype)
            z = loc[:, t] + scale[:, t] * eps  # (S, B, k)
            logq = (-0.5 * eps**2 - scale[:, t].log() - 0.5 * _LOG_2PI).sum(-1)
            el, es = net.emit(z)
            lx = (_normal_logpdf(x[:, t], el, es) * m[:, t]).sum(-1)
            if z_prev is None:
                lz = _normal_logpdf(z, *net.z1()).sum(-1)
            else:
                tl, ts = net.transition(z_prev, None if u is None else u[:, t])  # (S_r, B, k)
                lzz = _normal_logpdf(z[:, None], tl[None], ts[None]).sum(-1)  # (S, S_r, B)
                lz = torch.logsumexp(lzz + logw_prev[None], 1)
            logw = lx + lz - logq
            out[:, t] = torch.logsumexp(logw, 0) - math.log(s)
            logw_prev, z_prev = logw - torch.logsumexp(logw, 0, keepdim=True), z
        return ep.unpad(out)
