"""Linear-Gaussian state-space model: exact Kalman filter and RTS smoother, fitted by EM.

Generative model (Shumway & Stoffer 1982; Ghahramani & Hinton 1996; Bishop, PRML 13.3), per episode::

    z_1 ~ N(m0, V0),    z_t = A z_{t-1} + w_t,  w_t ~ N(0, Q),
    x_t = C z_t + d + v_t,  v_t ~ N(0, diag(r)).

With ``inputs="lagged"`` the previous row drives the state, z_t = A z_{t-1} + B x_{t-1} + b + w_t (t >= 2), and
a missing input entry is integrated out exactly in the filter (:func:`deconf.models.kalman._filter_inputs`); EM
starts from a plain fit plus one unit-root integrator per observed column (:func:`_with_integrators`), which
``inputs="integrators"`` keeps fixed (only their noise is learned; Q block-diagonal).

Everything is exact. The substitute confounder of row t is the filtered mean E[z_t | x_{1:t, obs}]; its
covariance, the smoothed moments, the one-step predictive densities (which sum to each episode's
log-likelihood) and the EM statistics all come from one Kalman recursion batched over episodes.

Implementation
--------------
- **Kalman recursions.** The filter, the smoother, the one-step predictive densities and the covariance sums of
  the EM statistics are :mod:`deconf.models.kalman`'s (information-form update for missing entries, a shared
  covariance schedule without them, episodes as a time-major batch); this module fits their parameters.
- **Start.** Canonical variate analysis of past and future windows (:func:`_initialise`), not PPCA: a PPCA
  start sees one row at a time, and EM from it stalls on a hidden integrator (a state that sums an observed
  velocity) that the past-future correlations of CVA expose (the measurement is in the sequence-models guide).
- **Positive definiteness.** Q and V0 are symmetrised after each M-step; an eigenvalue floor of
  1e-10 x the largest eigenvalue applies only if the M-step makes one (numerically) singular, and r has a
  floor of 1e-12 x the feature's variance; both are for degenerate fits only. While they are inactive EM is
  exact and the log-likelihood cannot decrease.
- **Cost.** EM is slow to converge near the optimum (hundreds of iterations are common); each iteration is
  one filter and one smoother pass, a Python loop over time with batched work inside.

References
----------
Shumway, R. H. & Stoffer, D. S. (1982). An approach to time series smoothing and forecasting using the EM
algorithm. Journal of Time Series Analysis 3(4).
Ghahramani, Z. & Hinton, G. E. (1996). Parameter estimation for linear dynamical systems. Technical report
CRG-TR-96-2, University of Toronto.
Roweis, S. & Ghahramani, Z. (1999). A unifying review of linear Gaussian models. Neural Computation 11(2).
Bishop, C. M. (2006). Pattern Recognition and Machine Learning, section 13.3.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pyro
import pyro.distributions as dist
import torch
from tqdm.auto import tqdm

from .base import expect_shape
from .kalman import (KalmanFilter, _Batch, _filter, _Filtered, _loglik, _PatternSchedule, _Schedule, _smooth, _Smoothed,
                     _sym, _Theta)
from .sequence import Episodes, SequenceFactorModel, as_starts, saved_controls_width, stack_episodes
from .svi import default_progress

#: eigenvalue floor (relative to the largest) applied to Q and V0 only if an M-step makes them singular
_EIG_FLOOR = 1e-10
#: smallest window length of the subspace start (see :func:`_initialise`)
_INIT_LAGS = 5
#: ``inputs="lagged"``: step of the integrator states per unit of a standardized column, and their noise
_INTEGRATOR_SCALE = 0.01
_INTEGRATOR_NOISE = 1e-8
#: the values of ``LinearGaussianSSM(inputs=...)``
_INPUTS = (None, "lagged", "integrators", "controls")


# ---------------------------------------------------------------------- the estimator
class LinearGaussianSSM(SequenceFactorModel):
    """Linear-Gaussian state-space model (Kalman filter/smoother), fitted by exact EM.

    Parameters
    ----------
    latent_dim : int
        State dimension k (any k >= 1; k >= p is allowed, unlike the static models).
    max_iter : int
        Largest number of EM iterations (E-steps).
    tol : float
        Stop when the relative change of the training log-likelihood falls below ``tol``.
    progress : bool or None
        tqdm bar showing the log-likelihood; None shows it only when stderr is a terminal.
    inputs : None, "lagged" or "integrators"
        None (default): the model above. ``"lagged"``: the previous row drives the state,
        z_t = A z_{t-1} + B x_{t-1} + b + w_t (t >= 2; z_1 ~ N(m0, V0)), emission unchanged. Every observed
        column is an input; the model is not told which one matters. Needs ``latent_dim > p``: EM first fits
        the plain model with ``latent_dim - p`` states (its CVA start, up to ``max_iter`` iterations), then
        adds p unit-root integrator states, one per observed column (s_t = s_{t-1} + 0.01 (x_{t-1} - mean) / sd,
        from 0 at each episode's start, no weight in C yet: the likelihood is unchanged), and runs up to
        ``max_iter`` more EM iterations of the input-driven model, which may keep, mix or drop them. Filtering
        stays online (x_{t-1} is known at time t; :class:`KalmanFilter` remembers it). Without a mask EM is
        exact; with a mask the filter, smoother and likelihood are exact (a missing input is integrated out),
        while the M-step replaces a missing input by its smoothed prediction (approximate). On Hopper with
        the torso or the thigh angle hidden, this is what carries the angle (the integral of its observed
        velocity) into z_t; see ``results/sequence/RECOVERY.md``.
        ``"integrators"``: the same model, start and plain stage, but the integrators are kept: in the
        input-driven stage the integrator states' rows of A stay the identity on themselves (zero on the plain
        states), their rows of B and b stay those of the start (every column integrated alike; the model is
        still not told which column matters), and Q is block-diagonal between the plain states and the
        integrators; EM updates the plain states' rows of A, B, b, the integrators' block of Q and C, d, r, Q's
        plain block, m0, V0. The M-step stays exact (the transition term separates by block; see
        :func:`_m_step`), so the log-likelihood still never decreases. EM under ``"lagged"`` leaks the
        integrators into other uses that the likelihood pays more for; this keeps them.
        ``"controls"``: a control input that is not emitted, z_t = A z_{t-1} + B u_{t-1} + b + w_t, where u_t
        (N, q) is given to every method as ``controls=`` (row t: the control applied after x_t, e.g. the action
        a_t; the online filter's ``step(x, controls=u_prev)``). So z can be the state a_t acts on rather than a
        memory of past actions. EM starts from the plain CVA start with B = 0, b = 0 and is exact (the controls
        are known: they add B u_{t-1} + b to each predicted mean, and the covariances are the plain model's).

    Attributes
    ----------
    A_ : ndarray (k, k)
        Transition matrix.
    C_ : ndarray (p, k)
        Emission matrix.
    d_ : ndarray (p,)
        Emission offset.
    Q_ : ndarray (k, k)
        Process-noise covariance (symmetric positive definite).
    r_ : ndarray (p,)
        Observation-noise variances.
    m0_, V0_ : ndarray (k,), (k, k)
        Mean and covariance of z_1.
    B_, b_ : ndarray (k, p) (or (k, q) with controls), (k,)
        Input matrix and offset of the transition (``inputs`` not None; None otherwise).
    n_controls_ : int
        q, the width of the controls (``inputs="controls"`` only).
    loglik_ : ndarray (``n_iter_``,)
        Training log-likelihood (sum over all rows) before each M-step; the last entry is that of the fitted
        parameters. EM never decreases it.
    n_iter_ : int
        Number of E-steps run.

    Notes
    -----
    The parameters are identified only up to an invertible change of latent basis z -> S z (A -> S A S^-1,
    C -> C S^-1, Q -> S Q S^T, ...); the eigenvalues of A, the distribution of x and the likelihood are
    invariant. EM starts from a subspace estimate of the states (canonical variate analysis of
    past and future windows), then least squares for C, d, r and for A, Q; see :func:`_initialise`.

    References
    ----------
    Shumway, R. H. & Stoffer, D. S. (1982). J. Time Series Analysis 3(4).
    Ghahramani, Z. & Hinton, G. E. (1996). Parameter estimation for linear dynamical systems. CRG-TR-96-2.
    Roweis, S. & Ghahramani, Z. (1999). A unifying review of linear Gaussian models. Neural Computation 11(2).
    Bishop, C. M. (2006). Pattern Recognition and Machine Learning, section 13.3.

    Examples
    --------
    Six episodes of a 2-state model seen through 4 noisy features:

    >>> import numpy as np
    >>> from deconf.models import LinearGaussianSSM
    >>> from deconf.testing import lgssm_data
    >>> data = lgssm_data(6, 40, p=4, k=2, seed=0)
    >>> m = LinearGaussianSSM(latent_dim=2, max_iter=50, progress=False)
    >>> m = m.fit(data.x, episode_starts=data.episode_starts)
    >>> m.A_.shape, m.C_.shape, m.Q_.shape, m.r_.shape
    ((2, 2), (4, 2), (2, 2), (4,))
    >>> bool(np.all(np.diff(m.loglik_) > -1e-6 * np.abs(m.loglik_[1:])))  # EM never lowers the likelihood
    True
    >>> z = m.posterior_mean(data.x, episode_starts=data.episode_starts)  # filtered: E[z_t | x_1..x_t]
    >>> z.shape, m.smoothed_mean(data.x, episode_starts=data.episode_starts).shape
    ((240, 2), (240, 2))

    The online filter gives the same numbers one step at a time:

    >>> f = m.filter(num_envs=1)
    >>> f.reset()
    >>> np.allclose(np.concatenate([f.step(row[None]) for row in data.x[:40]]), z[:40])
    True
    """

    kind = "lgssm"
    dtype = torch.float64

    def __init__(
        self, latent_dim: int = 1, *, max_iter: int = 300, tol: float = 1e-6, progress: bool | None = None,
        inputs: str | None = None,
    ) -> None:  # fmt: skip
        super().__init__(latent_dim)
        self.max_iter = max_iter
        self.tol = tol
        self.progress = progress
        self.inputs = inputs

    def _ordered_params(self) -> dict[str, Any]:
        """As the base class, without ``inputs`` while it is None: the default model's repr and saved metadata
        stay those of the model before the option existed."""
        params = super()._ordered_params()
        if params.get("inputs") is None:
            params.pop("inputs", None)
        return params

    def _check_params(self) -> None:
        super()._check_params()
        if int(self.max_iter) < 1:
            raise ValueError(f"max_iter must be at least 1; got {self.max_iter!r}")
        float(self.tol)  # a number (raises TypeError/ValueError otherwise)
        if self.inputs not in _INPUTS:
            raise ValueError(f"inputs must be one of {_INPUTS}; got {self.inputs!r}")

    @property
    def uses_controls(self) -> bool:
        """Whether the transition takes controls (``inputs="controls"``): every method then needs ``controls=``."""
        return self.inputs == "controls"

    def fit_uses_seed(self, X: Any, *, episode_starts: Any = None) -> bool:
        """Whether :meth:`fit` on these episodes depends on its ``seed``: only if the subspace start needs more
        states (the plain states, with ``inputs``) than its canonical directions span (window length x p; see
        :func:`_initialise`). Otherwise the start and EM are deterministic and every seed gives the same fit, bit
        for bit, so one fit can serve every seed."""
        rows, starts = stack_episodes(X, episode_starts)  # validation only (the controls do not enter the start)
        t, _ = self._prepare(rows, None, fitting=True)
        ep = Episodes(t, None, as_starts(starts, t.shape[0]))
        p = ep.x.shape[1]
        k = int(self.latent_dim) - (p if self.inputs in ("lagged", "integrators") else 0)
        return k > _cva_windows(ep, k)[0] * p

    # ------------------------------------------------------------------ fitting
    def _fit(self, ep: Episodes, *, seed: int) -> None:  # type: ignore[override]
        b = _Batch(ep)
        history: list[float] = []
        if self.inputs is None:
            th = self._em(_initialise(ep, self.latent_dim, seed), b, history)
        elif self.inputs == "controls":
            k, q = int(self.latent_dim), ep.u.shape[1]
            start = _initialise(ep, k, seed)._replace(B=torch.zeros((k, q), dtype=self.dtype),
                                                      b=torch.zeros(k, dtype=self.dtype))
            th = self._em(start, b, history)
        else:
            p = ep.x.shape[1]
            if int(self.latent_dim) <= p:
                raise ValueError(
                    f"inputs={self.inputs!r} needs latent_dim > p = {p} (latent_dim - p plain states plus one "
                    f"integrator per observed column); got latent_dim={self.latent_dim}"
                )
            plain = self._em(_initialise(ep, int(self.latent_dim) - p, seed), b, history)
            fixed = p if self.inputs == "integrators" else 0  # the integrators' dynamics stay those of the start
            th = self._em(_with_integrators(plain, ep, _INTEGRATOR_SCALE), b, history, fixed=fixed)
        self._theta = th
        self._sched = _Schedule(th)
        self._pattern_sched = self.__dict__.pop("_last_pattern_sched", None)  # the last E-step's, of ``th``
        self.loglik_ = np.asarray(history)
        self.n_iter_ = len(history)

    def _em(self, th: _Theta, b: _Batch, history: list[float], *, fixed: int = 0) -> _Theta:
        """Up to ``max_iter`` EM iterations from ``th``; appends each E-step's log-likelihood to ``history``.
        ``fixed``: the last ``fixed`` states are integrators whose dynamics the M-step keeps (:func:`_m_step`)."""
        progress = default_progress() if self.progress is None else bool(self.progress)
        max_iter, tol = int(self.max_iter), float(self.tol)
        start = len(history)
        self._last_pattern_sched = None
        with tqdm(total=max_iter, desc=type(self).__name__, disable=not progress, leave=False) as bar:
            for it in range(1, max_iter + 1):
                f = _filter(th, b)
                ll = float(_loglik(th, b, f).sum())
                history.append(ll)
                bar.update(1)
                bar.set_postfix(loglik=f"{ll:.6g}")
                if it > 1 and abs(ll - history[start + it - 2]) <= tol * abs(ll):
                    break
                if it == max_iter:
                    break
                th = _m_step(th, b, f, _smooth(th, b, f), fixed=fixed)
        if isinstance(f.sched, _PatternSchedule):  # the covariances of a time-aligned mask under the returned th
            self._last_pattern_sched = f.sched
        return th

    # ------------------------------------------------------------------ fitted values
    def _param(self, name: str) -> np.ndarray:
        self._check_fitted()
        return getattr(self._theta, name).numpy().copy()

    A_ = property(lambda self: self._param("A"), doc="Transition matrix (k, k).")
    C_ = property(lambda self: self._param("C"), doc="Emission matrix (p, k).")
    d_ = property(lambda self: self._param("d"), doc="Emission offset (p,).")
    r_ = property(lambda self: self._param("r"), doc="Observation-noise variances (p,).")
    Q_ = property(lambda self: self._param("Q"), doc="Process-noise covariance (k, k).")
    m0_ = property(lambda self: self._param("m0"), doc="Mean of z_1 (k,).")
    V0_ = property(lambda self: self._param("V0"), doc="Covariance of z_1 (k, k).")
    B_ = property(lambda self: None if self._theta.B is None else self._param("B"),
                  doc='Input matrix (k, p) of the transition ((k, q) with controls; None without inputs).')  # fmt: skip
    b_ = property(lambda self: None if self._theta.b is None else self._param("b"),
                  doc='Offset (k,) of the transition (None without inputs).')  # fmt: skip

    # ------------------------------------------------------------------ posterior
    def _run(self, ep: Episodes, *, keep_e: bool = True) -> tuple[_Batch, _Filtered]:
        """The filter over episodes. A time-aligned mask's covariances (:class:`~deconf.models.kalman._PatternSchedule`)
        are kept for the next call with the same mask (the held-out check filters three times with it)."""
        b = _Batch(ep)
        sched = self._sched if ep.mask is None else getattr(self, "_pattern_sched", None)
        f = _filter(self._theta, b, sched, keep_e=keep_e)
        if isinstance(f.sched, _PatternSchedule):
            self._pattern_sched = f.sched
        return b, f

    def _posterior_mean(self, ep: Episodes) -> torch.Tensor:  # type: ignore[override]
        b, f = self._run(ep, keep_e=False)
        return b.rows(f.mf)

    def _filtered_cov(self, b: _Batch, f: _Filtered) -> torch.Tensor:
        if f.pf.shape[1] == 1:  # shared per time index
            return f.pf[:, 0].index_select(0, b.time)
        return b.rows(f.pf)

    def posterior_cov(self, x: Any, *, episode_starts: Any = None, mask: Any = None,
                      controls: Any = None) -> np.ndarray:  # fmt: skip
        """Filtered covariances Cov[z_t | x_{1:t, obs}]: (N, p) -> (N, k, k).

        References
        ----------
        Bishop, C. M. (2006). PRML, eq. 13.84-13.89.
        """
        ep = self._episodes(x, episode_starts, mask, controls=controls)
        with torch.no_grad():
            b, f = self._run(ep)
            return self._filtered_cov(b, f).numpy()

    def _smoothed_mean(self, ep: Episodes) -> torch.Tensor:
        b, f = self._run(ep)
        return b.rows(_smooth(self._theta, b, f).ms)

    def smoothed_cov(self, x: Any, *, episode_starts: Any = None, mask: Any = None,
                     controls: Any = None) -> np.ndarray:  # fmt: skip
        """Smoothed covariances Cov[z_t | x_{1:T, obs}] (RTS, PRML 13.100-13.102): (N, p) -> (N, k, k)."""
        ep = self._episodes(x, episode_starts, mask, controls=controls)
        with torch.no_grad():
            b, f = self._run(ep)
            return b.rows(_smooth(self._theta, b, f, keep_cov=True).ps).numpy()

    def _sample_latent(self, ep: Episodes, s: int, gen: torch.Generator) -> torch.Tensor:  # type: ignore[override]
        b, f = self._run(ep, keep_e=False)
        mean = b.rows(f.mf)
        if f.pf.shape[1] == 1 and b.shared is not None and b.equal:  # a time-aligned mask, episodes of one length
            chol = torch.linalg.cholesky(f.pf[:, 0])  # (T, k, k); rows are episode-major, (B, T) in order
            t_max, nb = b.shape
            eps = torch.randn((s, *mean.shape), generator=gen, dtype=mean.dtype)
            draws = torch.einsum("tkl,sbtl->sbtk", chol, eps.view(s, nb, t_max, -1)).reshape(eps.shape)
            return draws.add_(mean)
        if f.pf.shape[1] == 1:  # one Cholesky factor per time index
            chol = torch.linalg.cholesky(f.pf[:, 0]).index_select(0, b.time)
        else:
            chol = torch.linalg.cholesky(self._filtered_cov(b, f))
        eps = torch.randn((s, *mean.shape), generator=gen, dtype=mean.dtype)
        return mean + torch.einsum("nkl,snl->snk", chol, eps)

    def _score_samples(self, ep: Episodes) -> torch.Tensor:  # type: ignore[override]
        b, f = self._run(ep)
        return b.rows(_loglik(self._theta, b, f))

    def heldout_log_density(self, x: Any, heldout: Any, *, episode_starts: Any = None,
                            controls: Any = None) -> np.ndarray:  # fmt: skip
        """Exact ``log p(x_{t,H} | x_{1:t-1, obs}, x_{t,O})`` of each row's held-out entries H given the observed
        entries of the past and of the row: (N, p), bool (N, p) -> (m,) for the m rows with held-out entries.

        The filtering posterior N(m_t, P_t) integrates out analytically: x_{t,H} ~ N(C_H m_t + d_H,
        C_H P_t C_H' + diag(r_H)). The held-out check uses this instead of its Monte Carlo average over z draws,
        which collapses when a fitted observation variance r_j is tiny (p(x | z) far narrower than the predictive).
        """
        self._check_fitted()
        held = np.asarray(heldout, dtype=bool)
        xn = np.asarray(x, dtype=np.float64)
        if held.shape != xn.shape:
            raise ValueError(f"heldout must have the shape of x {xn.shape}; got {held.shape}")
        rows = np.flatnonzero(held.any(1))
        with torch.no_grad():
            b, f = self._run(self._episodes(xn, episode_starts, ~held, controls=controls))  # one filter pass
            sel = torch.as_tensor(rows)
            mean = b.rows(f.mf)[sel]
            th = self._theta
            h = torch.as_tensor(held[rows])
            e = torch.where(h, torch.as_tensor(xn[rows]) - mean @ th.C.T - th.d, 0.0)  # (m, p)
            if f.pf.shape[1] == 1 and b.shared is not None:  # covariances and patterns per time index
                chol = self._predictive_chol(f.pf[:, 0], b.shared == 0).index_select(0, b.time[sel])
            else:
                chol = self._predictive_chol(self._filtered_cov(b, f)[sel], h)
        quad = torch.linalg.solve_triangular(chol, e[..., None], upper=False)[..., 0].square().sum(-1)
        logdet = 2 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
        return (-0.5 * (quad + logdet + h.sum(-1).to(chol.dtype) * np.log(2 * np.pi))).numpy()

    def _predictive_chol(self, cov: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """Cholesky factors of the held-out entries' predictive covariance C P C^T + diag(r) restricted to the
        held-out entries ``h`` (..., p), with an identity block at the observed ones (density 1): cov (..., k, k)."""
        th = self._theta
        s = th.C @ cov @ th.C.T + torch.diag(th.r)  # (..., p, p)
        both = h[..., :, None] & h[..., None, :]
        eye = torch.eye(s.shape[-1], dtype=s.dtype).expand_as(s)
        return torch.linalg.cholesky(torch.where(both, s, eye))

    # ------------------------------------------------------------------ emission p(x_t | z_t)
    def _obs_dist(self, z: torch.Tensor) -> dist.Normal:
        th = self._theta
        return dist.Normal(z @ th.C.T + th.d, th.r.sqrt())

    def _sample_obs(self, z: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        th = self._theta
        loc = z @ th.C.T + th.d
        return loc + th.r.sqrt() * torch.randn(loc.shape, generator=gen, dtype=loc.dtype)

    # ------------------------------------------------------------------ online
    def filter(self, num_envs: int = 1) -> "KalmanFilter":
        """An online filter over ``num_envs`` parallel episodes giving :meth:`posterior_mean`'s numbers."""
        self._check_fitted()
        return KalmanFilter(self, num_envs)

    # ------------------------------------------------------------------ Pyro
    def _hmm(self, b: _Batch) -> dist.GaussianHMM:
        """GaussianHMM over the padded episodes (batch (B,), event (T_max, p)); missing entries have density 1.

        Pyro's first transition acts on ``initial_dist``: a zero transition matrix with noise N(m0, V0) at
        t = 1 makes z_1 ~ N(m0, V0), then A^T and N(0, Q). A missing entry (and all of the padding) gets a
        zero emission column and the noise N(0, 1 / (2 pi)), whose density at the value 0 is exactly 1.
        """
        th = self._theta
        t_max, nb, p = b.x.shape
        k = th.A.shape[0]
        live = torch.as_tensor(b.lengths[None, :] > np.arange(t_max)[:, None], dtype=self.dtype)[..., None]
        obs = live if b.obs is None else b.obs  # (T, B, p)
        obs = obs.expand(t_max, nb, p).transpose(0, 1)  # (B, T, p)
        if th.B is not None and b.u is not None:  # known controls: u_{t-1} shifts z_t
            trans = th.A.T.expand(t_max, k, k).clone()
            trans[0] = 0.0
            loc = torch.empty((nb, t_max, k), dtype=self.dtype)
            loc[:, 0] = th.m0
            loc[:, 1:] = b.u.transpose(0, 1)[:, :-1] @ th.B.T + th.b
            cov = th.Q.expand(t_max, k, k).clone()
            cov[0] = th.V0
        elif th.B is None:
            trans = th.A.T.expand(t_max, k, k).clone()
            trans[0] = 0.0
            loc = torch.zeros((t_max, k), dtype=self.dtype)
            loc[0] = th.m0
            cov = th.Q.expand(t_max, k, k).clone()
            cov[0] = th.V0
        else:  # inputs: x_{t-1} (its missing entries integrated out, as in :func:`_filter_inputs`) shifts z_t
            x = b.x.transpose(0, 1)  # (B, T, p)
            miss = 1.0 - obs[:, :-1]
            bm = th.B * miss[..., None, :]  # (B, T-1, k, p)
            trans = torch.zeros((nb, t_max, k, k), dtype=self.dtype)
            trans[:, 1:] = (th.A + bm @ th.C).mT
            loc = torch.empty((nb, t_max, k), dtype=self.dtype)
            loc[:, 0] = th.m0
            loc[:, 1:] = (obs[:, :-1] * x[:, :-1] + miss * th.d) @ th.B.T + th.b
            cov = torch.empty((nb, t_max, k, k), dtype=self.dtype)
            cov[:, 0] = th.V0
            cov[:, 1:] = _sym(th.Q + (bm * th.r) @ th.B.T)
        unit = torch.full((), 1 / math.sqrt(2 * math.pi), dtype=self.dtype)
        return dist.GaussianHMM(
            dist.MultivariateNormal(torch.zeros(k, dtype=self.dtype), torch.eye(k, dtype=self.dtype)),
            trans,
            dist.MultivariateNormal(loc, covariance_matrix=cov),
            th.C.T[None, None] * obs[:, :, None, :],
            dist.Normal(th.d * obs, torch.where(obs > 0, th.r.sqrt(), unit)).to_event(1),
        )

    def model(
        self, obs: torch.Tensor | None = None, *, mask: torch.Tensor | None = None, num_rows: int | None = None,
        episode_starts: Any = None, controls: Any = None,
    ) -> torch.Tensor:  # fmt: skip
        """The LGSSM as a Pyro model: one site ``"obs"`` ~ ``GaussianHMM`` with z integrated out exactly.

        Parameters
        ----------
        obs : tensor of shape (N, p), optional
            Rows of the episodes; None samples ``num_rows`` rows.
        mask : bool tensor of shape (N, p), optional
            Observed entries of ``obs``.
        num_rows : int, optional
            Rows to sample when ``obs`` is None (default 2).
        episode_starts : bool array-like of shape (N,), optional
            Episode boundaries (default: one episode).
        controls : array-like of shape (N, q), optional
            The controls of the rows (``inputs="controls"`` only, and then required).

        Returns
        -------
        tensor of shape (N, p)
            The rows (observed or sampled). The site ``"obs"`` itself holds the padded (B, T_max, p) episodes,
            in order of decreasing length, under ``pyro.plate("episodes", B)``; its log-density is the exact
            log-likelihood of each episode.
        """
        self._check_fitted()
        if obs is None:
            n = int(num_rows or 2) if controls is None else len(controls)
            ep = Episodes(torch.zeros((n, self.n_features_in_), dtype=self.dtype), None, as_starts(episode_starts, n),
                          self._controls(controls, n, False))
            if self._theta.B is not None and ep.u is None:  # lagged inputs: each row drives the next, one at a time
                b = _Batch(ep)
                with pyro.plate("episodes", b.x.shape[1]):
                    value = pyro.sample("obs", dist.Delta(self._simulate(b), event_dim=2))
                return b.rows(value.transpose(0, 1))
        else:
            ep = self._episodes(obs, episode_starts, mask, controls=controls)
        b = _Batch(ep)
        hmm = self._hmm(b)
        with pyro.plate("episodes", b.x.shape[1]):
            value = pyro.sample("obs", hmm, obs=None if obs is None else b.x.transpose(0, 1))
        return b.rows(value.transpose(0, 1))

    def _simulate(self, b: _Batch) -> torch.Tensor:
        """Ancestral draw of padded episodes (B, T_max, p) from the input-driven model (torch's global RNG,
        which Pyro seeds); the padding is 0."""
        th = self._theta
        t_max, nb, p = b.x.shape
        k = th.A.shape[0]
        qc, vc = torch.linalg.cholesky(th.Q), torch.linalg.cholesky(th.V0)
        out = torch.zeros((nb, t_max, p), dtype=self.dtype)
        z = th.m0 + torch.randn((nb, k), dtype=self.dtype) @ vc.T
        for t in range(t_max):
            if t > 0:
                z = z @ th.A.T + out[:, t - 1] @ th.B.T + th.b + torch.randn((nb, k), dtype=self.dtype) @ qc.T
            out[:, t] = z @ th.C.T + th.d + th.r.sqrt() * torch.randn((nb, p), dtype=self.dtype)
        live = torch.as_tensor(b.lengths[:, None] > np.arange(t_max)[None, :], dtype=self.dtype)
        return out * live[..., None]

    def guide(
        self, obs: torch.Tensor | None = None, *, mask: torch.Tensor | None = None, num_rows: int | None = None,
        episode_starts: Any = None, controls: Any = None,
    ) -> None:  # fmt: skip
        """Empty: the model has no latent sample site (GaussianHMM integrates z out), so with this guide the
        ELBO is the exact log-likelihood. The filtering posterior of z is :meth:`sample_latent`."""
        return None

    # ------------------------------------------------------------------ state
    def __getstate__(self) -> dict[str, Any]:
        """Pickle without the cached covariances of a time-aligned mask (recomputed when needed)."""
        state = self.__dict__.copy()
        state.pop("_pattern_sched", None)
        return state

    def _get_state(self) -> dict[str, torch.Tensor]:
        th = self._theta
        state = {f"{n}_": getattr(th, n) for n in th.names}
        state["loglik_"] = torch.as_tensor(self.loglik_, dtype=torch.float64)
        state["n_iter_"] = torch.tensor([self.n_iter_], dtype=torch.int64)
        if self.uses_controls:
            state["n_controls_"] = torch.tensor([self.n_controls_], dtype=torch.int64)
        return state

    def _set_state(self, tensors: dict[str, torch.Tensor], n_features: int) -> None:
        p, k = n_features, self.latent_dim
        shapes = {"A": (k, k), "C": (p, k), "d": (p,), "r": (p,), "Q": (k, k), "m0": (k,), "V0": (k, k)}
        if self.uses_controls:
            q = saved_controls_width(tensors)
            shapes.update(B=(k, q), b=(k,))
            self.n_controls_ = q
        elif self.inputs is not None:
            shapes.update(B=(k, p), b=(k,))
        th = _Theta(**{n: expect_shape(tensors, f"{n}_", s).to(self.dtype).clone() for n, s in shapes.items()})
        if not bool((th.r > 0).all()):
            raise ValueError("saved r_ must be positive")
        for n in ("Q", "V0"):
            m = getattr(th, n)
            if not torch.equal(m, m.T) or torch.linalg.cholesky_ex(m).info != 0:
                raise ValueError(f"saved {n}_ must be symmetric positive definite")
        self.n_iter_ = int(expect_shape(tensors, "n_iter_", (1,))[0])
        self.loglik_ = expect_shape(tensors, "loglik_", (self.n_iter_,)).double().numpy().copy()
        self._theta = th
        self._sched = _Schedule(th)
        self._pattern_sched = None


# ---------------------------------------------------------------------- EM
def _m_step(th: _Theta, b: _Batch, f: _Filtered, s: _Smoothed, *, fixed: int = 0) -> _Theta:
    """Closed-form M-step (Ghahramani & Hinton 1996, section 3; PRML 13.110-13.116).

    ``fixed`` (inputs only): the last ``fixed`` states s are integrators whose transition rows stay those of
    ``th`` (A: zero on the plain states a, the identity on s; B, b as in ``th``), and Q is block-diagonal
    between a and s. The transition's expected complete-data log-likelihood then separates,
    sum_t log N(z_{a,t}; W_a g_{t-1}, Q_aa) + log N(e_t; 0, Q_ss) with g = [z, u, 1] and
    e_t = s_t - s_{t-1} - B_s u_{t-1} - b_s, so the maximum over the free parameters is exact: W_a and Q_aa by
    the usual regression of z_{a,t} on g_{t-1} (rows a only), Q_ss = (1/n) sum E[e e^T], computed from e's own
    smoothed mean and covariance (no cancellation of the large integrator moments); C, d, r, m0, V0 as always.
    """
    dt = b.x.dtype
    t_max, nb, p = b.x.shape
    k = th.A.shape[0]
    ms = b.rows(s.ms)  # (N, k)
    x = b.ep.x
    obs = torch.ones_like(x) if b.ep.mask is None else b.ep.mask.to(dt)
    time = b.time
    n_rows = x.shape[0]
    # initial state
    first = s.ms[0]  # (B, k) every episode has a row at t = 0
    m0 = first.mean(0)
    dev = first - m0
    v0 = (s.s_first + dev.T @ dev) / nb
    # dynamics: pairs (t-1, t) within episodes are consecutive rows with time >= 1
    cur = torch.nonzero(time >= 1)[:, 0]
    z1, z0 = ms[cur], ms[cur - 1]
    s10 = s.s_cross + z1.T @ z0
    s00 = s.s_prev + z0.T @ z0
    s11 = s.s_next + z1.T @ z1
    a = torch.linalg.solve(s00, s10.T).T  # S10 S00^{-1}
    q = (s11 - a @ s10.T) / len(cur)
    # emission, per feature over its observed rows: [c_j, d_j] = (sum m x E[u]) (sum m E[u u^T])^{-1}
    u = torch.cat([ms, torch.ones(n_rows, 1, dtype=dt)], 1)
    if b.obs is None:
        suu = (u.T @ u).expand(p, k + 1, k + 1).clone()
    elif b.shared is not None:  # one pattern per time index: sum_t m_tj sum_(episodes at t) u u^T
        live = torch.as_tensor(b.lengths[None, :] > np.arange(t_max)[:, None], dtype=dt)[..., None]  # (T, B, 1)
        uc = torch.cat([s.ms, torch.ones((t_max, nb, 1), dtype=dt)], 2) * live  # (T, B, k + 1), padding 0
        per_t = torch.bmm(uc.mT, uc).reshape(t_max, -1)  # (T, (k + 1)^2)
        suu = (b.shared.T @ per_t).view(p, k + 1, k + 1)
    else:
        suu = torch.stack([u.T @ (u * obs[:, j, None]) for j in range(p)])
    suu[:, :k, :k] += s.s_all
    sxu = (obs * x).T @ u
    theta = torch.linalg.solve(suu, sxu)  # (p, k+1)
    n_obs = obs.sum(0)
    resid = ((obs * x * x).sum(0) - (theta * sxu).sum(1)) / n_obs
    scale = ((obs * x * x).sum(0) / n_obs - ((obs * x).sum(0) / n_obs) ** 2).clamp_min(1e-300)
    r = torch.maximum(resid, 1e-12 * scale)
    c, d = theta[:, :k].contiguous(), theta[:, k].contiguous()
    if th.B is None:
        return _Theta(a, c, d, r, _pd(q), m0, _pd(v0))
    # input-driven dynamics: regress z_t on g_{t-1} = [z_{t-1}, u_{t-1}, 1], u the previous row (its missing
    # entries replaced by the smoothed prediction C m_{t-1|T} + d: with a mask this step is approximate)
    if b.ep.u is not None:  # known controls (``inputs="controls"``): exact
        u0 = b.ep.u[cur - 1]
    else:
        u0 = x[cur - 1]
        if b.ep.mask is not None:
            o0 = obs[cur - 1]
            u0 = o0 * u0 + (1 - o0) * (z0 @ th.C.T + th.d)
    nu = u0.shape[1]  # input width: p (lagged rows) or q (controls)
    g = torch.cat([z0, u0, torch.ones(len(cur), 1, dtype=dt)], 1)
    sgg = g.T @ g
    sgg[:k, :k] += s.s_prev
    szg = z1.T @ g
    szg[:, :k] += s.s_cross
    if not fixed:
        coef = torch.linalg.solve(sgg, szg.T).T  # (k, k + nu + 1)
        q = (s11 - coef @ szg.T) / len(cur)
        a, bmat, bvec = coef[:, :k].contiguous(), coef[:, k : k + nu].contiguous(), coef[:, k + nu].contiguous()
        return _Theta(a, c, d, r, _pd(q), m0, _pd(v0), bmat, bvec)
    k1 = k - fixed
    coef = torch.linalg.solve(sgg, szg[:k1].T).T  # (k1, k + p + 1): the plain rows
    q_aa = (s11[:k1, :k1] - coef @ szg[:k1].T) / len(cur)
    b_s, c_s = th.B[k1:], th.b[k1:]
    e = z1[:, k1:] - z0[:, k1:] - u0 @ b_s.T - c_s  # (n, fixed) smoothed mean of the integrators' noise
    cross = s.s_cross[k1:, k1:]
    q_ss = (e.T @ e + s.s_next[k1:, k1:] + s.s_prev[k1:, k1:] - cross - cross.T) / len(cur)
    a = torch.zeros((k, k), dtype=dt)
    a[:k1] = coef[:, :k]
    a[k1:, k1:] = torch.eye(fixed, dtype=dt)
    bmat = torch.cat([coef[:, k : k + p], b_s], 0)
    bvec = torch.cat([coef[:, k + p], c_s])
    return _Theta(a, c, d, r, torch.block_diag(_pd(q_aa), _pd(q_ss)), m0, _pd(v0), bmat, bvec)


def _with_integrators(th: _Theta, ep: Episodes, scale: float) -> _Theta:
    """The input-driven model equal in distribution to the plain one ``th`` (k1 states), plus p integrators.

    State k1 + j sums the previous rows' standardized column j, s_t = s_{t-1} + scale (x_{t-1,j} - mu_j) / sd_j
    (a unit root driven by the input, starting at 0), with no weight in C yet and noise 1e-8, so the
    likelihood is that of ``th``; EM then decides what to keep. Every column is integrated alike.
    """
    x, mask = ep.x, ep.mask
    dt = x.dtype
    k1, p = th.A.shape[0], x.shape[1]
    obs = torch.ones_like(x) if mask is None else mask.to(dt)
    cnt = obs.sum(0)
    mu = (obs * x).sum(0) / cnt
    sd = ((obs * (x - mu) ** 2).sum(0) / cnt).sqrt().clamp_min(1e-12)
    gain = scale / sd
    k = k1 + p
    a = torch.zeros((k, k), dtype=dt)
    a[:k1, :k1] = th.A
    a[k1:, k1:] = torch.eye(p, dtype=dt)
    bmat = torch.zeros((k, p), dtype=dt)
    bmat[k1:] = torch.diag(gain)
    bvec = torch.zeros(k, dtype=dt)
    bvec[k1:] = -gain * mu
    tiny = _INTEGRATOR_NOISE * torch.eye(p, dtype=dt)
    q, v0 = torch.block_diag(th.Q, tiny), torch.block_diag(th.V0, tiny)
    c = torch.cat([th.C, torch.zeros((p, p), dtype=dt)], 1)
    m0 = torch.cat([th.m0, torch.zeros(p, dtype=dt)])
    return _Theta(a, c, th.d, th.r, q, m0, v0, bmat, bvec)


def _pd(m: torch.Tensor) -> torch.Tensor:
    """Symmetrise; floor the eigenvalues at ``_EIG_FLOOR`` x the largest only if the matrix is (near) singular."""
    m = _sym(m)
    evals, evecs = torch.linalg.eigh(m)
    floor = _EIG_FLOOR * float(evals.abs().max().clamp_min(1e-300))
    if float(evals.min()) >= floor:
        return m
    return _sym((evecs * evals.clamp_min(floor)) @ evecs.T)


def _cva_windows(ep: Episodes, k: int) -> tuple[int, torch.Tensor]:
    """Window length L of the subspace start for k states, and the rows (indices) whose windows fit their episode;
    the start's canonical directions span at most L p states, the rest are seeded noise."""
    p = ep.x.shape[1]
    time, lengths = ep.time, ep.lengths
    length = np.repeat(lengths, lengths)  # each row's episode length
    lags = max(math.ceil(k / p) + 1, _INIT_LAGS)
    while lags > 1 and ((time >= lags) & (time + lags <= length)).sum() < 4 * lags * p:
        lags -= 1  # short episodes: shorter windows
    rows = torch.nonzero(torch.as_tensor((time >= lags) & (time + lags <= length)))[:, 0]
    if len(rows) < 2:
        return 1, torch.nonzero(torch.as_tensor(time >= 1))[:, 0]
    return lags, rows


def _initialise(ep: Episodes, k: int, seed: int) -> _Theta:
    """Subspace start for EM: canonical variate analysis (CVA) of past and future windows, then least squares.

    On standardized rows (missing entries set to the mean, for the start only), the state estimate of row t
    is the top-k canonical variates of the past window [x_{t-1}, ..., x_{t-L}] with respect to the future
    window [x_t, ..., x_{t+L-1}] (Larimore 1990; Van Overschee & De Moor 1996, ch. 3): the directions of the
    past that best predict the future, which is what a state is. C, d, r then come from regressing x_t on
    z_t, and A, Q from regressing z_t on z_{t-1}. Canonical directions beyond the rank L p, if k needs them,
    are filled with seeded Gaussian noise. A static start (PPCA on the rows, then least squares for A, Q) left
    EM near a poor fixed point on a damped oscillator with a hidden position like the one in
    ``tests/test_lgssm.py`` (held-out log-likelihood 0.09 per row below the true model's, R^2 of the hidden
    coordinate 0.01 after 300 iterations).
    """
    x, mask = ep.x, ep.mask
    n, p = x.shape
    dt = x.dtype
    obs = torch.ones_like(x) if mask is None else mask.to(dt)
    cnt = obs.sum(0)
    mu = (obs * x).sum(0) / cnt
    sd = ((obs * (x - mu) ** 2).sum(0) / cnt).sqrt().clamp_min(1e-12)
    xs = (x - mu) / sd * obs
    lags, rows = _cva_windows(ep, k)
    past = torch.cat([xs[rows - j] for j in range(1, lags + 1)], 1)
    fut = torch.cat([xs[rows + j] for j in range(lags)], 1)
    m = len(rows)
    spp = past.T @ past / m + 1e-8 * torch.eye(past.shape[1], dtype=dt)
    sff = fut.T @ fut / m + 1e-8 * torch.eye(fut.shape[1], dtype=dt)
    wp, wf = _inv_sqrt(spp), _inv_sqrt(sff)
    _, _, vt = torch.linalg.svd(wf @ (fut.T @ past / m) @ wp)
    kk = min(k, vt.shape[0])
    proj = wp @ vt[:kk].T  # (L p, kk): canonical variates of the past
    z = torch.zeros((n, k), dtype=dt)
    gen = torch.Generator().manual_seed(int(seed))
    z[:, kk:] = torch.randn((n, k - kk), generator=gen, dtype=dt)
    z[rows, :kk] = past @ proj
    z = z / z[rows].std(0).clamp_min(1e-12)
    zr, xr, orr = z[rows], xs[rows], obs[rows]
    # emission: x_t ~ C z_t + d on the standardized features, then back to the data's units
    u = torch.cat([zr, torch.ones(m, 1, dtype=dt)], 1)
    theta = _least_squares(u, xr).T  # (p, k+1)
    resid = ((orr * (xr - u @ theta.T) ** 2).sum(0) / orr.sum(0).clamp_min(1)).clamp_min(1e-2)
    c, d, r = theta[:, :k] * sd[:, None], mu + theta[:, k] * sd, resid * sd**2
    # dynamics: z_t ~ A z_{t-1} over consecutive rows that both have a state estimate
    has = torch.zeros(n + 1, dtype=torch.bool)
    has[rows] = True
    cur = rows[has[rows - 1]]
    z1, z0 = z[cur], z[cur - 1]
    a = _least_squares(z0, z1).T
    res = z1 - z0 @ a.T
    q = _pd(res.T @ res / len(cur) + 1e-6 * torch.eye(k, dtype=dt))
    return _Theta(a, c.contiguous(), d, r, q, zr.mean(0), _pd(torch.cov(zr.T).reshape(k, k)))


def _least_squares(u: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """argmin_b ||u b - y||^2 by the normal equations with a tiny ridge (``torch.linalg.lstsq`` is not
    bit-reproducible on CPU, measured)."""
    g = u.T @ u
    ridge = 1e-10 * float(g.diagonal().mean()) * torch.eye(g.shape[0], dtype=g.dtype)
    return torch.linalg.solve(g + ridge, u.T @ y)


def _inv_sqrt(s: torch.Tensor) -> torch.Tensor:
    evals, evecs = torch.linalg.eigh(s)
    return (evecs * evals.clamp_min(1e-12 * float(evals.max())).rsqrt()) @ evecs.T
