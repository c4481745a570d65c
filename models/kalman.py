"""Kalman filter and Rauch-Tung-Striebel smoother of a linear-Gaussian state-space model, batched over episodes.

The recursions behind :class:`~deconf.models.lgssm.LinearGaussianSSM` (which fits the parameters by EM), per
episode::

    z_1 ~ N(m0, V0),    z_t = A z_{t-1} (+ B x_{t-1} + b) + w_t,  w_t ~ N(0, Q),
    x_t = C z_t + d + v_t,  v_t ~ N(0, diag(r)).

Everything is exact, also with missing entries: the filtered and smoothed moments, the one-step predictive
densities (which sum to each episode's log-likelihood) and the covariance sums of the EM statistics.

Implementation
--------------
- **Information-form update.** With m_t the row's observed entries, the posterior precision is
  P_{t|t}^{-1} = P_{t|t-1}^{-1} + C^T diag(m_t / r) C and the gain K_t = P_{t|t} C^T diag(m_t / r), so missing
  entries are handled exactly with (k, k) algebra only, whatever p is (Roweis & Ghahramani 1999, eq. 7-8 in
  information form). The one-step predictive log-density follows from the determinant lemma and Woodbury:
  log det S = sum_obs log r + log det P_{t|t-1} + log det P_{t|t}^{-1}, and
  e^T S^{-1} e = sum_obs e^2 / r - b^T (m_{t|t} - m_{t|t-1}) with e = x - C m_{t|t-1} - d, b = C^T diag(m/r) e.
- **Covariance schedule.** Without missing entries the covariances and gains depend only on the time index,
  not on the data: :class:`_Schedule` computes them once per time step (shared by every episode and by the
  online filter) and stops at the steady state, when P_{t+1|t} stops changing (relative change below 1e-14;
  later steps reuse the last gain). Only the means are then batched over episodes: three small matrix
  products per time step. With missing entries the covariances are per row, batched over episodes.
- **One update for offline and online.** :func:`_innovation` and :func:`_correct` are the mean update of the
  offline filter and of :class:`KalmanFilter` (``LinearGaussianSSM.filter``), and both read the same schedule,
  so the two agree to rounding (a shared gain is one ``addmm``; envs at different time indices use a batched
  ``baddbmm``, which may differ in the last bit).
- **Episodes** are cells (T_max, B, ...) time-major, in order of decreasing length, so the episodes still
  running at time t are a prefix of the batch (no work on padding). When all episodes have the same length
  the cells are a strided view of the caller's rows (no copy in or out).
- **Inputs.** With ``B`` (``inputs="lagged"``) a missing input entry is integrated out exactly in the
  prediction step (:func:`_filter_inputs`).
- **Smoother.** Without a mask the smoothed covariances depend only on (t, episode length): one backward
  recursion per distinct length, which also reaches a steady state in the middle of long episodes. With a
  mask the per-row filtered and smoothed covariances (N, k, k) are kept in memory.
- **Missing entries, per row.** The covariance recursion does not depend on the data values, only on which
  entries are observed, but an i.i.d. random mask gives every row its own history of patterns, so the
  covariances are per row. :func:`_filter_masked` runs the information-form update above in square-root form
  (two Cholesky factorisations and one triangular solve per row and step, no inverse), and only what feeds
  the next step stays in the loop over time; the rest (P_{t|t}, log-determinants, gains, the RTS gains of
  :func:`_smooth_rows`) is done for all cells at once in time blocks of about a megabyte, and the (T, B, k, k)
  cells are reused across EM iterations (:meth:`_Batch.buffer`): a temporary of that size costs more to map
  than to fill. :func:`_filter_reference` is the step-at-a-time information form it replaced (the same
  numbers to rounding), kept for the tests and the benchmark.
- **Missing entries, one pattern per time index.** When every episode running at time t has the same observed
  entries (:attr:`_Batch.shared`, detected; the held-out check's time-aligned mask), the covariances depend
  only on t again: :class:`_PatternSchedule` runs the square-root recursion once per time step with the weights
  w_t = m_t / r, the means are batched as without a mask, and the smoother's covariances come from one
  backward recursion per distinct episode length (:func:`_smooth_cov_shared`), with the EM statistic s_all
  weighted by the pattern. Exact: the same numbers as the per-row routes to rounding (``_SHARED = False``
  turns this route off, for the tests).

References
----------
Rauch, H. E., Tung, F. & Striebel, C. T. (1965). Maximum likelihood estimates of linear dynamic systems.
AIAA Journal 3(8).
Roweis, S. & Ghahramani, Z. (1999). A unifying review of linear Gaussian models. Neural Computation 11(2).
Bishop, C. M. (2006). Pattern Recognition and Machine Learning, section 13.3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch

from .sequence import Episodes, step_controls

_LOG_2PI = math.log(2 * math.pi)
#: relative change of P_{t+1|t} below which the covariance schedule is taken as converged
_STEADY_TOL = 1e-14


class _Theta(NamedTuple):
    """Parameters as float64 tensors: A (k, k), C (p, k), d (p,), r (p,), Q (k, k), m0 (k,), V0 (k, k); with
    ``inputs="lagged"`` also B (k, p) and b (k,) of the input-driven transition (None otherwise)."""

    A: torch.Tensor
    C: torch.Tensor
    d: torch.Tensor
    r: torch.Tensor
    Q: torch.Tensor
    m0: torch.Tensor
    V0: torch.Tensor
    B: torch.Tensor | None = None
    b: torch.Tensor | None = None

    @property
    def names(self) -> tuple[str, ...]:
        """The fields that hold a tensor (the saved ones)."""
        return tuple(n for n in self._fields if getattr(self, n) is not None)



# ---------------------------------------------------------------------- the shared Kalman algebra
def _sym(m: torch.Tensor) -> torch.Tensor:
    return 0.5 * (m + m.mT)


def _logdet_chol(chol: torch.Tensor) -> torch.Tensor:
    return 2 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)


def _update_cov(pp: torch.Tensor, w: torch.Tensor, c: torch.Tensor, *, logdet: bool = True) -> tuple[torch.Tensor, ...]:
    """Information-form covariance update (batched over leading dims).

    Parameters
    ----------
    pp : (..., k, k)
        Predicted covariance P_{t|t-1}.
    w : (..., p)
        Observation weights m_t / r (0 for a missing entry).
    c : (p, k)

    Returns
    -------
    pf : (..., k, k)
        Filtered covariance P_{t|t} = (P_{t|t-1}^{-1} + C^T diag(w) C)^{-1}.
    gain : (..., k, p)
        K_t = P_{t|t} C^T diag(w).
    logdet : (...), only when ``logdet``
        log det P_{t|t-1} + log det P_{t|t}^{-1} (= log det S_t - sum_obs log r).
    """
    # Cholesky reads one triangle and cholesky_inverse returns a symmetric matrix: no symmetrising needed
    lp = torch.linalg.cholesky(pp)
    cw = c * w[..., :, None]  # (..., p, k)
    lj = torch.linalg.cholesky(torch.cholesky_inverse(lp) + cw.mT @ c)
    pf = torch.cholesky_inverse(lj)
    if not logdet:
        return pf, pf @ cw.mT
    return pf, pf @ cw.mT, _logdet_chol(lp) + _logdet_chol(lj)


def _predict_cov(pf: torch.Tensor, th: _Theta) -> torch.Tensor:
    """P_{t+1|t} = A P_{t|t} A^T + Q."""
    return _sym(th.A @ pf @ th.A.T + th.Q)


def _correct(mp: torch.Tensor, e: torch.Tensor, gain: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Mean update m_{t|t} = m_{t|t-1} + K_t e_t: mp (n, k), e (n, p), gain (k, p) shared or (n, k, p) per row."""
    if gain.ndim == 2:
        return torch.addmm(mp, e, gain.T, out=out)
    res = torch.baddbmm(mp[:, :, None], gain, e[:, :, None])[:, :, 0]
    if out is None:
        return res
    return out.copy_(res)


def _innovation(
    mp: torch.Tensor, x: torch.Tensor, d: torch.Tensor, neg_ct: torch.Tensor, out: torch.Tensor | None = None
) -> torch.Tensor:
    """e_t = x_t - C m_{t|t-1} - d: mp (n, k), x (n, p), neg_ct = -C^T (k, p)."""
    return torch.addmm(x, mp, neg_ct, out=out).sub_(d)


class _Schedule:
    """Covariances and gains of the filter without missing entries, per time index, up to the steady state
    (:class:`_PatternSchedule`: with one observed pattern per time index).

    Entry t holds P_{t|t-1} (``pp``), P_{t|t} (``pf``), the gain K_t (``gain``), the log-det term of
    :func:`_update_cov` (``logdet``) and the RTS gain J_t = P_{t|t} A^T P_{t+1|t}^{-1} (``rts``), stacked along
    the first axis. ``index(t)`` maps any time index to its entry (the last one once converged).
    """

    _names = ("pp", "pf", "gain", "logdet", "rts")

    def __init__(self, th: _Theta) -> None:
        self.th = th
        self.w = 1.0 / th.r
        self.converged = False
        self._lists: dict[str, list[torch.Tensor]] = {n: [] for n in self._names}
        self._stacked: dict[str, torch.Tensor] = {}
        self._next_pp = th.V0

    def __len__(self) -> int:
        return len(self._lists["pf"])

    def extend(self, t_max: int) -> None:
        """Compute the entries of time indices 0 .. t_max - 1 (or up to the steady state)."""
        th = self.th
        while not self.converged and len(self) < t_max:
            pp = self._next_pp
            pf, gain, logdet = _update_cov(pp, self.w, th.C)
            nxt = _predict_cov(pf, th)
            rts = torch.cholesky_solve(th.A @ pf, torch.linalg.cholesky(nxt)).T  # P_{t|t} A^T P_{t+1|t}^{-1}
            for name, v in zip(self._names, (pp, pf, gain, logdet, rts)):
                self._lists[name].append(v)
            self._stacked = {}
            self._next_pp = nxt
            self.converged = float((nxt - pp).abs().max()) <= _STEADY_TOL * float(pp.abs().max())

    def get(self, name: str) -> torch.Tensor:
        """The stacked entries of ``name`` (one of ``pp, pf, gain, logdet, rts``): (len, ...)."""
        if name not in self._stacked:
            self._stacked[name] = torch.stack(self._lists[name])
        return self._stacked[name]

    def index(self, t: Any) -> Any:
        """Entry of time index ``t`` (int or int array)."""
        return np.minimum(t, len(self) - 1)


def _pattern_recursion(th: _Theta, w: torch.Tensor) -> tuple[np.ndarray, ...]:
    """The covariance recursion of one observed pattern per time index, weights w (T, p) = m_t / r, in square-root
    form: with P_{t|t-1} = L L^T and G = diag(w_t)^{1/2} C L, R R^T = I + G^T G and X = R^{-1} L^T give
    P_{t|t} = X^T X, log det P_{t|t-1} + log det P_{t|t}^{-1} = log det (I + G^T G) and
    P_{t+1|t} = (X A^T)^T (X A^T) + Q: two Cholesky factorisations and a triangular solve per step.

    Returns L (T + 1, k, k), P_{t|t-1} (T + 1, k, k), R (T, k, k) and X (T, k, k). The loop runs on numpy
    arrays with LAPACK's ``dpotrf``/``dtrtrs`` called directly: on (k, k) matrices a step is then a few
    microseconds, where torch's per-call overhead made it several times that (measured at k = 16).
    """
    from scipy.linalg import lapack

    t_max = w.shape[0]
    a, c, q, v0 = (v.numpy() for v in (th.A, th.C, th.Q, th.V0))
    k = a.shape[0]
    cw = np.sqrt(w.numpy())[:, :, None] * c  # (T, p, k)
    lp, pp = np.empty((t_max + 1, k, k)), np.empty((t_max + 1, k, k))
    rf, xf = np.empty((t_max, k, k)), np.empty((t_max, k, k))
    eye, a_t = np.eye(k), np.ascontiguousarray(a.T)
    pp[0] = v0
    low, info = lapack.dpotrf(v0, lower=1, clean=1)
    failed = info != 0
    lp[0] = low
    for t in range(t_max):
        g = cw[t] @ low
        r, info = lapack.dpotrf(eye + g.T @ g, lower=1, clean=1)
        failed |= info != 0
        x, info = lapack.dtrtrs(r, low.T, lower=1)
        z = x @ a_t
        nxt = z.T @ z + q
        low, info2 = lapack.dpotrf(nxt, lower=1, clean=1)
        failed |= info2 != 0
        rf[t], xf[t], pp[t + 1], lp[t + 1] = r, x, nxt, low
    if failed:
        raise torch.linalg.LinAlgError("the filter's covariance lost positive definiteness")
    return lp, pp, rf, xf


class _PatternSchedule(_Schedule):
    """The :class:`_Schedule` of a mask with one observed pattern per time index (:attr:`_Batch.shared`, the
    held-out check's time-aligned mask): the same entries, with the weights w_t = m_t / r of time index t, for
    every t < T (no steady state: the pattern changes with t).

    The recursion is the square-root form of :func:`_filter_masked` on (k, k) matrices
    (:func:`_pattern_recursion`); P_{t|t}, the gains and the RTS gains (from the next step's factor) are then
    computed for all t at once. The same numbers as the information form of :func:`_update_cov` to rounding.
    """

    def __init__(self, th: _Theta, pattern: torch.Tensor) -> None:
        super().__init__(th)
        self.pattern = pattern  # (T, p) 0/1
        self.converged = False
        t_max = pattern.shape[0]
        w = pattern / th.r
        lp, pp, rf, xf = (torch.from_numpy(v) for v in _pattern_recursion(th, w))
        pf = _sym(xf.mT @ xf)
        self._stacked = {
            "pp": _sym(pp[:t_max]),
            "pf": pf,
            "gain": (pf @ th.C.T) * w[:, None, :],
            "logdet": _logdet_chol(rf),
            "rts": torch.cholesky_solve(th.A @ pf, lp[1:]).mT,  # P_{t|t} A^T P_{t+1|t}^{-1}
        }

    def __len__(self) -> int:
        return self.pattern.shape[0]

    def extend(self, t_max: int) -> None:
        if t_max > len(self):
            raise ValueError(f"the pattern schedule covers {len(self)} time indices; {t_max} asked for")

    def get(self, name: str) -> torch.Tensor:
        return self._stacked[name]

    def matches(self, th: _Theta, pattern: torch.Tensor) -> bool:
        """True when this schedule is that of parameters ``th`` (the same tensors of the covariance recursion, so
        also ``th`` without its input terms) and ``pattern``."""
        same = all(getattr(self.th, n) is getattr(th, n) for n in ("A", "C", "r", "Q", "V0"))
        return same and self.pattern.shape == pattern.shape and bool(torch.equal(self.pattern, pattern))


# ---------------------------------------------------------------------- episodes as a time-major batch
class _Batch:
    """Episodes as cells (T_max, B, ...), time-major, in order of decreasing length; the padding is zero.

    When all episodes have the same length the cells are a strided view of the rows themselves (no copy);
    otherwise rows are copied in and out through a flat index ``pos`` (row -> t * B + slot).
    """

    def __init__(self, ep: Episodes) -> None:
        lengths = ep.lengths
        t_max, nb = int(lengths.max()), len(lengths)
        self.ep = ep
        self.equal = bool((lengths == t_max).all())
        order = np.argsort(-lengths, kind="stable")
        self.lengths = lengths[order]  # (B,) decreasing
        if self.equal:
            self.pos = None
        else:
            slot_of = np.empty_like(order)
            slot_of[order] = np.arange(nb)
            self.pos = torch.as_tensor(ep.time * nb + slot_of[ep.episode])
        self._buffers: dict[str, torch.Tensor] = {}
        self.x = self.to_cells(ep.x)  # (T, B, p)
        self.u = None if ep.u is None else self.to_cells(ep.u)  # (T, B, q) controls: u_t drives z_{t+1}
        self.obs = None if ep.mask is None else self.to_cells(ep.mask.to(ep.x.dtype))  # (T, B, p) 0/1
        self.shared = self._shared_pattern()

    def _shared_pattern(self) -> torch.Tensor | None:
        """(T, p) 0/1: the observed pattern of each time index when every episode running at that index has the
        same one (a time-aligned mask, as the held-out check of a sequence model draws it); else None.
        The episode in slot 0 is the longest, so it runs at every time index."""
        if self.obs is None:
            return None
        t_max, nb = self.shape
        first = self.obs[:, :1]  # (T, 1, p)
        if nb == 1:
            return first[:, 0].contiguous()
        live = torch.as_tensor(self.lengths[None, :] > np.arange(t_max)[:, None])  # (T, B)
        same = (self.obs == first).all(-1) | ~live
        return first[:, 0].contiguous() if bool(same.all()) else None

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.lengths[0]), len(self.lengths)

    @property
    def active(self) -> np.ndarray:
        """(T,) number of episodes still running at each time index."""
        return (self.lengths[None, :] > np.arange(self.shape[0])[:, None]).sum(1)

    @property
    def time(self) -> torch.Tensor:
        """(N,) time index of each row."""
        return torch.as_tensor(self.ep.time)

    def empty(self, *tail: int) -> torch.Tensor:
        """Uninitialised cells (T, B, *tail) laid out like the rows (zero padding)."""
        t_max, nb = self.shape
        if self.equal:
            return torch.empty((nb, t_max, *tail), dtype=self.ep.x.dtype).transpose(0, 1)
        return torch.zeros((t_max, nb, *tail), dtype=self.ep.x.dtype)

    def buffer(self, name: str, *tail: int, eye: bool = False) -> torch.Tensor:
        """Zeroed cells (T, B, *tail), time-major and contiguous, allocated once per batch and handed out again
        on the next call with the same ``name`` (EM reuses the filter's and smoother's (T, B, k, k) cells
        every iteration; a fresh allocation of that size costs more than the arithmetic that fills it). The
        recursions write only the cells that hold a row, so the padding stays zero (``eye``: the identity, for
        (k, k) cells that blockwise work factorises or solves with)."""
        buf = self._buffers.get(name)
        if buf is None or buf.shape[2:] != tail:
            buf = torch.zeros((*self.shape, *tail), dtype=self.ep.x.dtype)
            if eye:
                buf.diagonal(dim1=-2, dim2=-1).fill_(1.0)
            self._buffers[name] = buf
        return buf

    def to_cells(self, values: torch.Tensor) -> torch.Tensor:
        """Rows (N, ...) -> cells (T, B, ...)."""
        t_max, nb = self.shape
        if self.equal:
            return values.reshape(nb, t_max, *values.shape[1:]).transpose(0, 1)
        out = torch.zeros((t_max * nb, *values.shape[1:]), dtype=values.dtype)
        out.index_copy_(0, self.pos, values)
        return out.reshape(t_max, nb, *values.shape[1:])

    def rows(self, values: torch.Tensor) -> torch.Tensor:
        """Cells (T, B, ...) -> rows (N, ...) in the caller's order (a view when the layout allows)."""
        if self.equal:
            return values.transpose(0, 1).reshape(-1, *values.shape[2:])
        return values.reshape(-1, *values.shape[2:]).index_select(0, self.pos)


# ---------------------------------------------------------------------- filter and smoother
@dataclass
class _Filtered:
    mf: torch.Tensor  # (T, B, k) filtered means
    e: torch.Tensor  # (T, B, p) innovations
    pf: torch.Tensor  # (T, B, k, k) per row (mask) or (T, 1, k, k) shared (no mask, or one pattern per time index)
    logdet: torch.Tensor  # (T, B) or (T, 1)
    sched: _Schedule | None
    # with inputs only: predicted means m_{t|t-1} (T, B, k); with inputs and a mask also the per-row effective
    # transitions A_t (T, B, k, k) and predicted covariances P_{t|t-1} (T, B, k, k) (entry 0 unused / V0)
    mp: torch.Tensor | None = None
    trans: torch.Tensor | None = None
    pp: torch.Tensor | None = None
    # with a mask (no inputs): P_{t|t-1} (``pp``) and its Cholesky factor (T, B, k, k), for the smoother
    lp: torch.Tensor | None = None


def _filter(th: _Theta, b: _Batch, sched: _Schedule | None = None, *, keep_e: bool = True,
            ctl: torch.Tensor | None = None) -> _Filtered:
    """Kalman filter over a batch of episodes (exact). Without a mask, or with one observed pattern per time index
    (:attr:`_Batch.shared`), the covariances come from a schedule shared by the episodes (``sched``: a
    :class:`_Schedule`, or a :class:`_PatternSchedule` reused when it matches the parameters and pattern);
    with any other mask, :func:`_filter_masked`.

    ``keep_e=False`` keeps only the last step's innovations (``e`` is then (B, p); the means need no more).
    ``ctl`` (T, B, k), for known controls (:func:`_filter_controls`): a term added to every predicted mean,
    m_{t|t-1} = A m_{t-1|t-1} + ctl_t (entry 0 unused); the predictions are then kept (``mp``).
    """
    if th.B is not None:
        if b.u is not None:
            return _filter_controls(th, b, sched, keep_e=keep_e)
        return _filter_inputs(th, b, sched)
    t_max, nb, p = b.x.shape
    k = th.A.shape[0]
    dt = b.x.dtype
    shared = b.shared is not None and _SHARED and not _REFERENCE
    if b.obs is not None and not shared:
        return _filter_reference(th, b, ctl) if _REFERENCE else _filter_masked(th, b, ctl)
    neg_ct, a_t, d = -th.C.T.contiguous(), th.A.T.contiguous(), th.d
    mf = b.empty(k)
    e = b.empty(p) if keep_e else torch.empty((nb, p), dtype=dt)
    mf_t, x_t = mf.unbind(0), b.x.unbind(0)  # per-step views: no indexing inside the loops
    e_t = e.unbind(0) if keep_e else [e] * t_max
    active = b.active
    m0 = th.m0.expand(nb, k)
    # no mask, or one observed pattern per time index: the covariances and gains are shared by the episodes
    if b.obs is not None:
        if not (isinstance(sched, _PatternSchedule) and sched.matches(th, b.shared)):
            sched = _PatternSchedule(th, b.shared)
        return _filter_pattern(th, b, sched, mf, e if keep_e else None, ctl)
    if sched is None or isinstance(sched, _PatternSchedule):
        sched = _Schedule(th)
    sched.extend(t_max)
    gain_l = sched.get("gain").unbind(0)
    gains = [gain_l[i] for i in sched.index(np.arange(t_max))]
    mp = m0
    mps = None if ctl is None else b.empty(k)  # the predictions, kept with controls
    for t in range(t_max):
        n = int(active[t])
        if n == nb:
            if t > 0:
                mp = torch.mm(mf_t[t - 1], a_t) if ctl is None else torch.addmm(ctl[t], mf_t[t - 1], a_t)
            _correct(mp, _innovation(mp, x_t[t], d, neg_ct, out=e_t[t]), gains[t], out=mf_t[t])
        else:
            mp = mf_t[t - 1][:n] @ a_t if ctl is None else torch.addmm(ctl[t][:n], mf_t[t - 1][:n], a_t)
            _correct(mp, _innovation(mp, x_t[t][:n], d, neg_ct, out=e_t[t][:n]), gains[t], out=mf_t[t][:n])
        if mps is not None:
            mps[t][:n] = mp[:n]
    idx = torch.as_tensor(sched.index(np.arange(t_max)))
    return _Filtered(mf, e, sched.get("pf")[idx][:, None], sched.get("logdet")[idx][:, None], sched, mp=mps)


def _filter_pattern(th: _Theta, b: _Batch, sched: "_PatternSchedule", mf: torch.Tensor,
                    e: torch.Tensor | None, ctl: torch.Tensor | None = None) -> _Filtered:  # fmt: skip
    """The means of :func:`_filter` with one observed pattern per time index (covariances from ``sched``): the
    recursion m_{t|t} = F_t m_{t-1|t-1} + u_t with F_t = (I - K_t C) A shared by the episodes and
    u_t = K_t (x_t - d) for all cells at once (one product per time step in the loop, as :func:`_filter_masked`);
    the innovations afterwards (``e`` None: only the last step's)."""
    t_max, nb, p = b.x.shape
    active = b.active
    gain = sched.get("gain")  # (T, k, p)
    fm = th.A - gain @ (th.C @ th.A)  # (T, k, k)
    fm_t = fm.mT.unbind(0)
    um = torch.matmul(b.x - th.d, gain.mT)  # (T, B, k)
    if ctl is not None:  # m_{t|t} = F_t m_{t-1|t-1} + K_t (x_t - d) + (I - K_t C) ctl_t
        um[1:] += ctl[1:] - torch.matmul(ctl[1:] @ th.C.T, gain[1:].mT)
    # t = 0 has no transition: m_{1|1} = m0 + K_1 (x_1 - C m0 - d) = u_1 + (I - K_1 C) m0
    mf[0] = um[0] + (th.m0 - gain[0] @ (th.C @ th.m0))
    mf_t, um_t = mf.unbind(0), um.unbind(0)
    for t in range(1, t_max):
        n = int(active[t])
        if n == nb:
            torch.addmm(um_t[t], mf_t[t - 1], fm_t[t], out=mf_t[t])
        else:
            torch.addmm(um_t[t][:n], mf_t[t - 1][:n], fm_t[t], out=mf_t[t][:n])
    a_t = th.A.T
    mp = None
    if e is None:  # the last step's innovations only
        mp_last = th.m0.expand(nb, -1) if t_max == 1 else mf[t_max - 2] @ a_t
        if ctl is not None and t_max > 1:
            mp_last = mp_last + ctl[t_max - 1]
        e = b.x[t_max - 1] - mp_last @ th.C.T - th.d
    else:
        mp = torch.empty_like(mf)
        mp[0] = th.m0
        mp[1:] = mf[:-1] @ a_t
        if ctl is not None:
            mp[1:] += ctl[1:]
        e.copy_(b.x - mp @ th.C.T - th.d)
        if not b.equal:  # the padding stays zero, as on the other routes (the means' padding is never written)
            e.masked_fill_(~torch.as_tensor(b.lengths[None, :] > np.arange(t_max)[:, None])[..., None], 0.0)
    return _Filtered(mf, e, sched.get("pf")[:, None], sched.get("logdet")[:, None], sched,
                     mp=None if ctl is None else mp)


#: True: the masked filter is :func:`_filter_reference` (and :func:`_smooth` follows it), the route before the
#: square-root one, for the tests and ``benchmarks/bench_lgssm.py`` to compare against; it also turns off the
#: shared-pattern route below (the reference is per row whatever the mask)
_REFERENCE = False

#: True: a mask with one observed pattern per time index (:attr:`_Batch.shared`) takes the shared-covariance
#: route (a :class:`_Schedule` with weights m_t / r); False: the per-row route, for the tests to compare against
_SHARED = True

#: bytes of (k, k) cells per time block of the masked route's all-cells-at-once work: blocks stay small enough for
#: the cache and for the allocator to reuse, where a (T, B, k, k) temporary is mapped (and zeroed) afresh each time
_CHUNK_BYTES = 1 << 20


def _chunks(b: _Batch, k: int) -> list[slice]:
    """Time blocks of :data:`_CHUNK_BYTES` worth of (k, k) cells."""
    t_max, nb = b.shape
    step = max(1, _CHUNK_BYTES // (nb * k * k * 8))
    return [slice(t0, min(t0 + step, t_max)) for t0 in range(0, t_max, step)]


def _filter_masked(th: _Theta, b: _Batch, ctl: torch.Tensor | None = None) -> _Filtered:
    """:func:`_filter` with missing entries (no inputs): per-row covariances in square-root form.

    With P_{t|t-1} = L L^T and G = diag(m_t / r)^{1/2} C L, the update is P_{t|t} = L (I + G^T G)^{-1} L^T
    = X^T X with X = R^{-1} L^T and R R^T = I + G^T G; log det P_{t|t-1} + log det P_{t|t}^{-1} =
    log det (I + G^T G), and P_{t+1|t} = (X A^T)^T (X A^T) + Q. So the loop over time carries only L, R and X
    (two Cholesky factorisations and one triangular solve per row, no inverse). What does not feed the next
    step is done afterwards for all cells at once, in time blocks: P_{t|t}, the log-determinants, the gains
    K_t = P_{t|t} C^T diag(m_t / r), and the mean recursion's m_{t|t} = F_t m_{t-1|t-1} + u_t with
    F_t = (I - K_t C) A and u_t = K_t (x_t - d), one batched product per time step. The numbers are those of
    the information form (:func:`_filter_reference`) to rounding.
    """
    t_max, nb, p = b.x.shape
    k = th.A.shape[0]
    dt = b.x.dtype
    active = b.active
    w = b.obs / th.r  # (T, B, p)
    sw = w.sqrt()
    a_t = th.A.T.contiguous()
    lp, rf, xf = b.buffer("lp", k, k, eye=True), b.buffer("rf", k, k, eye=True), b.buffer("xf", k, k, eye=True)
    cw = b.buffer("cw", p, k)  # diag(m_t / r)^{1/2} C per row
    for c in _chunks(b, k):
        torch.mul(sw[c, :, :, None], th.C, out=cw[c])
    lp[0] = torch.linalg.cholesky(th.V0)
    info = torch.zeros((2, t_max, nb), dtype=torch.int32)  # Cholesky failures, checked once at the end
    q, eye = th.Q, torch.eye(k, dtype=dt)
    # per-step views (no indexing inside the loop); the episodes still running at t are a prefix
    lp_s, rf_s, xf_s, cw_s, ip_s, ir_s = (v.unbind(0) for v in (lp, rf, xf, cw, info[0], info[1]))
    for t in range(t_max):
        n = int(active[t])
        cut = (lambda v: v) if n == nb else (lambda v: v[:n])
        lp_t, rf_t, xf_t = cut(lp_s[t]), cut(rf_s[t]), cut(xf_s[t])
        if t > 0:
            z = cut(xf_s[t - 1]) @ a_t  # X A^T
            torch.linalg.cholesky_ex(torch.baddbmm(q, z.mT, z), out=(lp_t, cut(ip_s[t])))
        g = torch.bmm(cut(cw_s[t]), lp_t)  # (n, p, k)
        torch.linalg.cholesky_ex(torch.baddbmm(eye, g.mT, g), out=(rf_t, cut(ir_s[t])))
        torch.linalg.solve_triangular(rf_t, lp_t.mT, upper=False, out=xf_t)
    if bool(info.any()):
        raise torch.linalg.LinAlgError("the filter's covariance lost positive definiteness")
    # all cells at once: P_{t|t}, log-determinants, and the mean recursion's F_t, u_t
    pf, fm = b.buffer("pf", k, k, eye=True), b.buffer("fm", k, k)
    logdet = torch.empty((t_max, nb), dtype=dt)
    um = torch.empty((t_max, nb, k), dtype=dt)
    ca = th.C @ th.A
    for c in _chunks(b, k):
        torch.matmul(xf[c].mT, xf[c], out=pf[c])
        logdet[c] = _logdet_chol(rf[c])
        gain = (pf[c] @ th.C.T).mul_(w[c, :, None, :])  # (chunk, B, k, p)
        torch.sub(th.A, gain @ ca, out=fm[c])
        um[c] = (gain @ (b.x[c] - th.d)[..., None])[..., 0]
        if ctl is not None:  # + (I - K_t C) ctl_t (entry 0 is overwritten below)
            um[c] += ctl[c] - (gain @ (ctl[c] @ th.C.T)[..., None])[..., 0]
    mf = b.empty(k)
    # t = 0 has no transition: m_{1|1} = m0 + K_1 (x_1 - C m0 - d) = u_1 + (I - K_1 C) m0
    mf[0] = um[0] + th.m0 - ((pf[0] @ th.C.T).mul_(w[0, :, None, :]) @ (th.C @ th.m0))
    mf_t = mf.unbind(0)
    for t in range(1, t_max):
        n = int(active[t])
        mf_t[t][:n] = torch.baddbmm(um[t, :n, :, None], fm[t, :n], mf_t[t - 1][:n, :, None])[:, :, 0]
    mp = torch.empty_like(mf)
    mp[0] = th.m0
    mp[1:] = mf[:-1] @ a_t
    if ctl is not None:
        mp[1:] += ctl[1:]
    e = b.x - mp @ th.C.T - th.d
    return _Filtered(mf, e, pf, logdet, None, mp=mp, lp=lp)


def _filter_reference(th: _Theta, b: _Batch, ctl: torch.Tensor | None = None) -> _Filtered:
    """The masked filter as it was before the square-root update: information form one step at a time, the
    log-determinants and (in :func:`_smooth`) the predictions and RTS gains recomputed over all cells at once.
    The same numbers to rounding, several times slower; kept as the reference of the tests and of
    ``benchmarks/bench_lgssm.py``. Needs a mask and no inputs."""
    t_max, nb, p = b.x.shape
    k = th.A.shape[0]
    dt = b.x.dtype
    neg_ct, a_t, d = -th.C.T.contiguous(), th.A.T.contiguous(), th.d
    mf, e = b.empty(k), b.empty(p)
    mf_t, x_t, e_t = mf.unbind(0), b.x.unbind(0), e.unbind(0)
    active = b.active
    m0 = th.m0.expand(nb, k)
    w = b.obs / th.r
    pf = torch.eye(k, dtype=dt).repeat(t_max, nb, 1, 1)  # the padding stays PD
    mps = None if ctl is None else b.empty(k)
    for t in range(t_max):
        n = int(active[t])
        if t == 0:
            mp, pp = m0[:n], th.V0.expand(n, k, k)
        else:
            mp, pp = mf_t[t - 1][:n] @ a_t, _predict_cov(pf[t - 1, :n], th)
            if ctl is not None:
                mp = mp + ctl[t][:n]
        if mps is not None:
            mps[t][:n] = mp
        pf[t, :n], gain = _update_cov(pp, w[t, :n], th.C, logdet=False)
        _correct(mp, _innovation(mp, x_t[t][:n], d, neg_ct, out=e_t[t][:n]), gain, out=mf_t[t][:n])
    # log det P_{t|t-1} - log det P_{t|t} for all cells at once (padding cells are dropped by _loglik)
    pp = torch.cat([th.V0.expand(1, nb, k, k), _predict_cov(pf[:-1], th)])
    logdet = _logdet_chol(torch.linalg.cholesky(pp)) - _logdet_chol(torch.linalg.cholesky(pf))
    return _Filtered(mf, e, pf, logdet, None, mp=mps)


def _predict_mean(th: _Theta, mf: torch.Tensor, x_prev: torch.Tensor, a_t: torch.Tensor, b_t: torch.Tensor,
                  out: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
    """m_{t|t-1} = A m_{t-1|t-1} + B x_{t-1} + b (inputs, no missing entries): mf (n, k), x_prev (n, p)."""
    return torch.addmm(th.b, mf, a_t, out=out).addmm_(x_prev, b_t)


def _filter_inputs(th: _Theta, b: _Batch, sched: _Schedule | None = None) -> _Filtered:
    """Kalman filter of the input-driven model z_t = A z_{t-1} + B x_{t-1} + b + w_t (exact, also with a mask).

    Without a mask the inputs only shift the means: the covariance schedule is that of (A, C, r, Q, V0). With
    a mask a missing input entry x_{t-1,j} = (C z_{t-1} + d)_j + v_{t-1,j} is integrated out exactly: v_{t-1,j}
    is independent of z_{t-1} and of every observed entry, so the prediction step uses the per-row transition
    A_t = A + B diag(1 - m_{t-1}) C, the input B (m_{t-1} x_{t-1} + (1 - m_{t-1}) d) + b and the noise
    Q + B diag((1 - m_{t-1}) r) B^T.
    """
    t_max, nb, p = b.x.shape
    k = th.A.shape[0]
    dt = b.x.dtype
    neg_ct, d = -th.C.T.contiguous(), th.d
    a_t, b_t = th.A.T.contiguous(), th.B.T.contiguous()
    mf, mp, e = b.empty(k), b.empty(k), b.empty(p)
    active = b.active
    mp[0] = th.m0
    if b.obs is None:
        if sched is None:
            sched = _Schedule(th)
        sched.extend(t_max)
        gain_l = sched.get("gain").unbind(0)
        gains = [gain_l[i] for i in sched.index(np.arange(t_max))]
        for t in range(t_max):
            n = int(active[t])
            if t > 0:
                _predict_mean(th, mf[t - 1, :n], b.x[t - 1, :n], a_t, b_t, out=mp[t, :n])
            _correct(mp[t, :n], _innovation(mp[t, :n], b.x[t, :n], d, neg_ct, out=e[t, :n]), gains[t], out=mf[t, :n])
        idx = torch.as_tensor(sched.index(np.arange(t_max)))
        return _Filtered(mf, e, sched.get("pf")[idx][:, None], sched.get("logdet")[idx][:, None], sched, mp=mp)
    w = b.obs / th.r
    eye = torch.eye(k, dtype=dt)
    pf = eye.repeat(t_max, nb, 1, 1)  # the padding stays PD
    pp = eye.repeat(t_max, nb, 1, 1)
    trans = th.A.expand(t_max, nb, k, k).clone()
    pp[0] = th.V0
    for t in range(t_max):
        n = int(active[t])
        if t > 0:
            miss = 1.0 - b.obs[t - 1, :n]  # (n, p)
            bm = th.B * miss[:, None, :]  # B diag(1 - m) (n, k, p)
            trans[t, :n] = th.A + bm @ th.C
            u = b.obs[t - 1, :n] * b.x[t - 1, :n] + miss * d
            mp[t, :n] = (trans[t, :n] @ mf[t - 1, :n, :, None])[..., 0] + u @ th.B.T + th.b
            pp[t, :n] = _sym(trans[t, :n] @ pf[t - 1, :n] @ trans[t, :n].mT + th.Q + (bm * th.r) @ th.B.T)
        pf[t, :n], gain = _update_cov(pp[t, :n], w[t, :n], th.C, logdet=False)
        _correct(mp[t, :n], _innovation(mp[t, :n], b.x[t, :n], d, neg_ct, out=e[t, :n]), gain, out=mf[t, :n])
    logdet = _logdet_chol(torch.linalg.cholesky(pp)) - _logdet_chol(torch.linalg.cholesky(pf))
    return _Filtered(mf, e, pf, logdet, None, mp=mp, trans=trans, pp=pp)


def _control_terms(th: _Theta, b: _Batch) -> torch.Tensor:
    """(T, B, k) the controls' term of each predicted mean, ctl_t = B u_{t-1} + b (entry 0 and the padding zero)."""
    t_max, nb = b.shape
    ctl = torch.zeros((t_max, nb, th.A.shape[0]), dtype=b.x.dtype)
    if t_max > 1:
        ctl[1:] = torch.addmm(th.b, b.u[:-1].reshape(-1, b.u.shape[-1]), th.B.T).view(t_max - 1, nb, -1)
        if not b.equal:
            live = torch.as_tensor(b.lengths[None, :] > np.arange(1, t_max)[:, None], dtype=ctl.dtype)
            ctl[1:] *= live[..., None]
    return ctl


def _filter_controls(th: _Theta, b: _Batch, sched: _Schedule | None = None, *, keep_e: bool = True) -> _Filtered:
    """Kalman filter of the controlled model z_t = A z_{t-1} + B u_{t-1} + b + w_t with known controls (exact,
    also with a mask). The controls are known, so they only add ctl_t = B u_{t-1} + b to each predicted mean: the
    covariances and gains are the plain model's, on every route of :func:`_filter`, and each route's closed-loop
    mean recursion takes the term (an open-loop offset, filtered on x minus it, would grow like A^t when A has an
    eigenvalue beyond the unit circle and lose every digit). The predicted means are kept (``mp``), so the
    likelihood and the smoother read the controlled ones."""
    return _filter(th._replace(B=None, b=None), b, sched, keep_e=keep_e, ctl=_control_terms(th, b))


def _loglik(th: _Theta, b: _Batch, f: _Filtered) -> torch.Tensor:
    """One-step predictive log N(x_t,obs; C m_{t|t-1} + d, S_t) per (t, slot): (T, B); padding is 0."""
    t_max, nb, p = b.x.shape
    if f.mp is not None:
        mp = f.mp
    else:
        mp = torch.empty_like(f.mf)
        mp[0] = th.m0
        mp[1:] = f.mf[:-1] @ th.A.T
    obs = torch.ones_like(b.x) if b.obs is None else b.obs
    we = obs * f.e / th.r
    quad = (we * f.e).sum(-1) - ((we @ th.C) * (f.mf - mp)).sum(-1)
    n_obs = obs.sum(-1)
    ll = -0.5 * (n_obs * _LOG_2PI + obs @ th.r.log() + f.logdet + quad)
    live = torch.as_tensor(b.lengths[None, :] > np.arange(t_max)[:, None])
    return torch.where(live, ll, torch.zeros((), dtype=ll.dtype))


@dataclass
class _Smoothed:
    ms: torch.Tensor  # (T, B, k) smoothed means
    # covariance sums over rows (the mean parts are added from ms by the caller)
    s_all: torch.Tensor  # (p, k, k) sum_t m_tj Ps_t (per feature; every feature alike without a mask)
    s_prev: torch.Tensor  # (k, k) sum over rows with a successor of Ps_t
    s_next: torch.Tensor  # (k, k) sum over rows t >= 1 of Ps_t
    s_cross: torch.Tensor  # (k, k) sum over rows t >= 1 of Cov(z_t, z_{t-1})
    s_first: torch.Tensor  # (k, k) sum over episodes of Ps_1
    ps: torch.Tensor | None  # (T, B, k, k) per-row smoothed covariances, when asked for


def _smooth(th: _Theta, b: _Batch, f: _Filtered, *, keep_cov: bool = False) -> _Smoothed:
    """Rauch-Tung-Striebel smoother (PRML 13.100-13.102) and the covariance sums of the EM statistics.

    The means are batched over episodes. Without a mask (or with one pattern per time index) the covariances do
    not depend on the data: the smoothed ones depend only on (t, episode length), so they are computed once per
    distinct length (:func:`_smooth_cov_shared`) and weighted by its count. With another mask they are batched
    per episode.
    """
    if f.lp is not None:
        return _smooth_rows(th, b, f, keep_cov=keep_cov)
    t_max, nb, p = b.x.shape
    k = th.A.shape[0]
    dt = b.x.dtype
    active = b.active
    if f.sched is not None:  # covariances shared per time index (no mask, or one pattern per time index)
        sched = f.sched
        idx = sched.index(np.arange(t_max))
        rts_l = sched.get("rts").unbind(0)
        rts_at = [rts_l[i] for i in idx]
    elif f.trans is not None:  # inputs and a mask: per-row transitions A_{t+1} and predictions P_{t+1|t}
        pp_next = f.pp[1:]
        rts = torch.cholesky_solve(f.trans[1:] @ f.pf[:-1], torch.linalg.cholesky(pp_next)).mT
        rts_at = rts.unbind(0)
    else:
        pp_next = _predict_cov(f.pf[:-1], th)  # P_{t+1|t} of every row with a successor (padding stays PD)
        rts = torch.cholesky_solve(th.A @ f.pf[:-1], torch.linalg.cholesky(pp_next)).mT  # (T-1, B, k, k)
        rts_at = rts.unbind(0)
    # means: m_{t|T} = m_{t|t} + J_t (m_{t+1|T} - m_{t+1|t}), for the episodes that go on after t
    ms = f.mf.clone()
    mp_next = f.mf @ th.A.T if f.mp is None else torch.cat([f.mp[1:], f.mp[:1]])  # entry t: m_{t+1|t}
    ms_t, mp_t = ms.unbind(0), mp_next.unbind(0)
    for t in range(t_max - 2, -1, -1):
        n = int(active[t + 1])
        full = n == nb
        dm = ms_t[t + 1] - mp_t[t] if full else ms_t[t + 1][:n] - mp_t[t][:n]
        out = ms_t[t] if full else ms_t[t][:n]
        j = rts_at[t]
        if j.ndim == 2:
            out.addmm_(dm, j.T)
        else:
            out += (j[:n] @ dm[:, :, None])[:, :, 0]
    zero = torch.zeros((k, k), dtype=dt)
    s_prev, s_next, s_cross, s_first = zero.clone(), zero.clone(), zero.clone(), zero.clone()
    keep = torch.zeros((t_max, nb, k, k), dtype=dt) if keep_cov else None
    if f.sched is not None:
        pattern = None if b.obs is None else b.shared  # (T, p): which features each time index observes
        s_all = zero.clone() if pattern is None else torch.zeros((p, k, k), dtype=dt)
        lengths, counts = np.unique(b.lengths, return_counts=True)
        for length, count in zip(lengths, counts):
            ps, cross = _smooth_cov_shared(f.sched, int(length))
            if pattern is None:
                s_all += count * ps.sum(0)
            else:
                s_all += count * (pattern[:length].T @ ps.reshape(length, k * k)).view(p, k, k)
            s_prev += count * ps[:-1].sum(0)
            s_next += count * ps[1:].sum(0)
            s_cross += count * cross.sum(0)
            s_first += count * ps[0]
            if keep is not None:
                keep[:length, torch.as_tensor(b.lengths == length)] = ps[:, None]
        s_all = s_all.expand(p, k, k) if pattern is None else s_all
        return _Smoothed(ms, s_all, s_prev, s_next, s_cross, s_first, keep)
    ps = f.pf.clone()  # becomes P_{t|T}; an episode's last row keeps P_{t|t}
    cross = torch.zeros((t_max - 1, nb, k, k), dtype=dt)  # Cov(z_{t+1}, z_t | all)
    for t in range(t_max - 2, -1, -1):
        n = int(active[t + 1])
        j, nxt = rts_at[t][:n], ps[t + 1, :n]
        cross[t, :n] = nxt @ j.mT
        ps[t, :n] = _sym(f.pf[t, :n] + j @ (nxt - pp_next[t, :n]) @ j.mT)
    return _row_sums(b, ms, ps, cross, keep_cov=keep_cov)


def _smooth_rows(th: _Theta, b: _Batch, f: _Filtered, *, keep_cov: bool = False) -> _Smoothed:
    """:func:`_smooth` after :func:`_filter_masked`. For all cells at once (in time blocks): the RTS gain
    J_t = P_{t|t} A^T P_{t+1|t}^{-1} from the filter's Cholesky factor of P_{t+1|t}, F_t = P_{t|t} - J_t A P_{t|t}
    and h_t = m_{t|t} - J_t m_{t+1|t}; then the backward loop is m_{t|T} = h_t + J_t m_{t+1|T} and
    P_{t|T} = F_t + J_t P_{t+1|T} J_t^T with Cov(z_{t+1}, z_t | all) = P_{t+1|T} J_t^T on the way (three batched
    products per time step). The covariance sums are symmetrised once at the end."""
    t_max, nb, p = b.x.shape
    active = b.active
    pf, lp = f.pf, f.lp
    k = pf.shape[-1]
    a_t = th.A.T.contiguous()
    jt, y = b.buffer("jt", k, k), b.buffer("y", k, k)  # entry t: J_t^T and P_{t|t} A^T (t < T - 1)
    ms = f.mf.clone()  # an episode's last row keeps m_{t|t} and P_{t|t}
    hs = torch.empty((t_max, nb, k), dtype=ms.dtype)
    for c in _chunks(b, k):
        c = slice(c.start, min(c.stop, t_max - 1))
        if c.start >= c.stop:
            continue
        nxt = slice(c.start + 1, c.stop + 1)
        torch.matmul(pf[c], a_t, out=y[c])  # P_{t|t} A^T = (A P_{t|t})^T
        half = torch.linalg.solve_triangular(lp[nxt], y[c].mT, upper=False)
        torch.linalg.solve_triangular(lp[nxt].mT, half, upper=True, out=jt[c])  # P_{t+1|t}^{-1} A P_{t|t}
        hs[c] = f.mf[c] - (jt[c].mT @ f.mp[nxt][..., None])[..., 0]
    ps, cross = b.buffer("ps", k, k), b.buffer("cross", k, k)  # cross entry t: Cov(z_{t+1}, z_t | all)
    ps[t_max - 1] = pf[t_max - 1]
    ms_s, hs_s, ps_s, pf_s, cr_s, jt_s, y_s = (v.unbind(0) for v in (ms, hs, ps, pf, cross, jt, y))
    for t in range(t_max - 2, -1, -1):
        n, here = int(active[t + 1]), int(active[t])
        if here > n:  # episodes whose last row is t
            ps_s[t][n:here] = pf_s[t][n:here]
        cut = (lambda v: v) if n == nb else (lambda v: v[:n])
        j, cr = cut(jt_s[t]), cut(cr_s[t])
        cut(ms_s[t]).copy_(torch.baddbmm(cut(hs_s[t])[:, :, None], j.mT, cut(ms_s[t + 1])[:, :, None])[:, :, 0])
        torch.matmul(cut(ps_s[t + 1]), j, out=cr)
        # P_{t|T} = P_{t|t} + J_t (P_{t+1|T} - P_{t+1|t}) J_t^T = P_{t|t} + J_t (Cov(z_{t+1}, z_t) - A P_{t|t})
        torch.baddbmm(cut(pf_s[t]), j.mT, cr - cut(y_s[t]).mT, out=cut(ps_s[t]))
    # sums over the cells that hold a row (with a successor, from t >= 1), each symmetrised
    tt = np.arange(t_max)[:, None]
    dt = ps.dtype
    row = torch.as_tensor(b.lengths[None, :] > tt, dtype=dt)  # (T, B)
    cont = torch.as_tensor(b.lengths[None, :] > tt + 1, dtype=dt)
    flat = ps.view(t_max * nb, k * k)
    s_all = (b.obs.reshape(t_max * nb, p).T @ flat).view(p, k, k)
    s_prev = (cont.reshape(-1) @ flat).view(k, k)
    s_next = (row[1:].reshape(-1) @ flat[nb:]).view(k, k)
    s_cross = (cont[:-1].reshape(-1) @ cross[:-1].reshape(-1, k * k)).view(k, k)
    s_first = ps[0].sum(0)
    keep = _sym(ps * row[:, :, None, None]) if keep_cov else None
    return _Smoothed(ms, _sym(s_all), _sym(s_prev), _sym(s_next), s_cross, _sym(s_first), keep)


def _row_sums(b: _Batch, ms: torch.Tensor, ps: torch.Tensor, cross: torch.Tensor, *, keep_cov: bool) -> _Smoothed:
    """The EM statistics' covariance sums from per-row smoothed covariances ps (T, B, k, k) and cross-covariances
    cross (T - 1, B, k, k) (cells without a row or a successor are ignored)."""
    t_max = ps.shape[0]
    dt = ps.dtype
    tt = np.arange(t_max)[:, None]
    row = torch.as_tensor(b.lengths[None, :] > tt, dtype=dt)  # (T, B): cell holds a row
    cont = torch.as_tensor(b.lengths[None, :] > tt + 1, dtype=dt)  # ... that has a successor
    s_all = torch.einsum("tbp,tbkl->pkl", b.obs, ps)
    s_prev = torch.einsum("tb,tbkl->kl", cont, ps)
    s_next = torch.einsum("tb,tbkl->kl", row[1:], ps[1:])
    s_cross = torch.einsum("tb,tbkl->kl", cont[:-1], cross)
    s_first = ps[0].sum(0)
    keep = ps * row[:, :, None, None] if keep_cov else None
    return _Smoothed(ms, s_all, s_prev, s_next, s_cross, s_first, keep)


def _smooth_cov_shared(sched: _Schedule, length: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Smoothed covariances P_{t|T} (T, k, k) and Cov(z_{t+1}, z_t | all) (T-1, k, k) of an episode of length T
    without missing entries (they depend only on T).

    Where the schedule is at its steady state the backward recursion converges too; once two consecutive
    P_{t|T} agree to ``_STEADY_TOL`` the rest of the steady stretch is filled with that value.
    """
    k = sched.th.A.shape[0]
    dt = sched.th.A.dtype
    idx = sched.index(np.arange(length + 1))
    pf_l, pp_l, rts_l = (sched.get(n).unbind(0) for n in ("pf", "pp", "rts"))
    last = len(sched) - 1 if sched.converged else length  # time indices >= last share one schedule entry
    ps = torch.empty((length, k, k), dtype=dt)
    cross = torch.empty((max(length - 1, 0), k, k), dtype=dt)
    ps_t, cross_t = ps.unbind(0), cross.unbind(0)
    ps_t[length - 1].copy_(pf_l[idx[length - 1]])
    t = length - 2
    while t >= 0:
        j, nxt = rts_l[idx[t]], ps_t[t + 1]
        torch.mm(nxt, j.T, out=cross_t[t])
        torch.addmm(pf_l[idx[t]], j, (nxt - pp_l[idx[t + 1]]) @ j.T, out=ps_t[t])
        if t > last and (t - length) % 8 == 0 and float((ps_t[t] - nxt).abs().max()) <= _STEADY_TOL * float(nxt.abs().max()):
            ps[last:t] = ps_t[t]
            cross[last:t] = cross_t[t]
            t = last
        t -= 1
    ps = _sym(ps)
    return ps, cross


class KalmanFilter:
    """Online Kalman filter over ``num_envs`` parallel episodes (an :class:`~deconf.models.sequence.OnlineFilter`).

    Each env keeps its filtered mean and its time index; its covariance is the model's covariance schedule at
    that index (without missing entries the covariance does not depend on the data), so a step is a few
    batched (num_envs, k) products. After ``reset`` an env is at the prior: ``mean`` m0, ``cov`` V0.
    The numbers equal ``model.posterior_mean`` row by row (same update function, same schedule).

    Parameters
    ----------
    model : LinearGaussianSSM
        A fitted model.
    num_envs : int
        Number of parallel episodes.
    """

    def __init__(self, model: Any, num_envs: int = 1) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer; got {num_envs!r}")
        self.num_envs = int(num_envs)
        self._th = model._theta
        self._sched = model._sched
        self._p = model.n_features_in_
        self._neg_ct = -self._th.C.T.contiguous()
        self._a_t = self._th.A.T.contiguous()
        self._mf = self._th.m0.expand(self.num_envs, -1).clone()
        self._t = np.zeros(self.num_envs, dtype=np.int64)  # steps taken in the current episode
        # inputs="controls": each step is given the control applied since the previous one
        self._q = getattr(model, "n_controls_", None) if getattr(model, "uses_controls", False) else None
        # inputs="lagged": the previous row of each env, the input of the next prediction
        lagged = self._th.B is not None and self._q is None
        self._x_prev = torch.zeros((self.num_envs, self._p), dtype=self._th.A.dtype) if lagged else None

    def reset(self, env_mask: np.ndarray | None = None) -> None:
        """Start new episodes in the envs where ``env_mask`` (num_envs,) is True (all when omitted)."""
        if env_mask is None:
            self._t[:] = 0
            return
        m = np.asarray(env_mask)
        if m.shape != (self.num_envs,):
            raise ValueError(f"env_mask must have shape ({self.num_envs},); got {m.shape}")
        self._t[m.astype(bool)] = 0

    def _check_step_controls(self, controls: Any) -> torch.Tensor | None:
        u = step_controls(controls, self.num_envs, self._q, self._t == 0)
        return None if u is None else torch.as_tensor(u)

    @property
    def mean(self) -> np.ndarray:
        """Current E[z_t | x_{1:t}] per env, (num_envs, k); m0 right after a reset."""
        first = torch.as_tensor(self._t == 0)
        return torch.where(first[:, None], self._th.m0, self._mf).numpy().copy()

    @property
    def cov(self) -> np.ndarray:
        """Current covariance per env, (num_envs, k, k); V0 right after a reset."""
        out = self._th.V0.expand(self.num_envs, *self._th.V0.shape).clone()
        live = self._t > 0
        if live.any():
            self._sched.extend(int(self._t.max()))
            out[torch.as_tensor(live)] = self._sched.get("pf")[torch.as_tensor(self._sched.index(self._t[live] - 1))]
        return out.numpy()

    def step(self, x: np.ndarray, env_mask: np.ndarray | None = None, controls: np.ndarray | None = None) -> np.ndarray:
        """Observe x_t (num_envs, p), fully observed; return E[z_t | x_{1:t}] (num_envs, k).

        With ``env_mask`` (num_envs,) only those envs advance (their rows of ``x`` are read); the others keep
        their state and return their current mean. A model with ``inputs="controls"`` needs ``controls``
        (num_envs, q): the control u_{t-1} applied since each env's previous step (e.g. the last action), which
        drives z_t; it is not read for an env's first step after a reset.
        """
        xt = torch.as_tensor(np.asarray(x, dtype=np.float64))
        if xt.shape != (self.num_envs, self._p):
            raise ValueError(f"x must have shape ({self.num_envs}, {self._p}); got {tuple(xt.shape)}")
        ut = self._check_step_controls(controls)
        if env_mask is not None:
            go = np.asarray(env_mask)
            if go.shape != (self.num_envs,) or go.dtype != bool:
                raise ValueError(f"env_mask must be a bool array of shape ({self.num_envs},); got {go.dtype} {go.shape}")
            if not go.all():
                keep, t_keep = self._mf.clone(), self._t.copy()
                x_keep = None if self._x_prev is None else self._x_prev.clone()
                self.step(torch.where(torch.as_tensor(go)[:, None], xt, torch.zeros(())).numpy(),
                          controls=None if ut is None else ut.numpy())
                self._mf[~go], self._t[~go] = keep[~go], t_keep[~go]
                if x_keep is not None:
                    self._x_prev[~go] = x_keep[~go]
                return self._mf.numpy().copy()
        if not math.isfinite(float(xt.sum())) and not bool(torch.isfinite(xt).all()):
            raise ValueError("x contains NaN or inf; the online filter needs complete observations.")
        th, t, sched = self._th, self._t, self._sched
        t_min, t_max = int(t.min()), int(t.max())
        if not sched.converged:
            sched.extend(t_max + 1)
        if ut is not None:
            mp = _predict_mean(th, self._mf, ut, self._a_t, th.B.T.contiguous())
        elif self._x_prev is None:
            mp = self._mf @ self._a_t
        else:
            mp = _predict_mean(th, self._mf, self._x_prev, self._a_t, th.B.T.contiguous())
            self._x_prev = xt.clone()
        if t_min == 0:
            mp[torch.as_tensor(t == 0)] = th.m0
        last = len(sched) - 1
        if t_min >= last or t_min == t_max:  # every env at one schedule entry: one shared gain
            gain = sched.get("gain")[min(t_min, last)]
        else:
            gain = sched.get("gain")[torch.as_tensor(sched.index(t))]
        self._mf = _correct(mp, _innovation(mp, xt, th.d, self._neg_ct), gain)
        t += 1
        return self._mf.numpy().copy()
