"""The held-out posterior predictive check of a factor model (Wang & Blei 2019, section 3.2 and their code).

A random subset H of the entries of x is held out, the model is refitted on the rest, and each row's held-out
entries are compared with replicates drawn from the posterior predictive given the row's observed entries.

The estimator, exactly. Let O_i and H_i be row i's observed and held-out entries. Draw two independent sets
of posterior draws given the observed entries, z^(1..S) ("evaluation") and z^(1..R) ("replication"), both from
``model.sample_latent(x, ., mask=observed)`` (exact Gaussian conditionals for PPCA; the fitted variational
posterior for the SVI models). Replicate the held-out entries, ``x_rep^r ~ p(x | z^r)``. The test statistic is the
expected held-out log-likelihood under the posterior, estimated with the evaluation draws::

    T_i(x) = 1/S sum_s sum_{j in H_i} log p(x_ij | z_i^s)

and is evaluated on the observed held-out entries and on each replicate with the *same* evaluation draws. The
per-row p-value is the paper's ``P(T_i(x_rep) < T_i(x))`` computed as the randomized rank of the observed
statistic among the R replicates, ``p_i = (L_i + U_i (E_i + 1)) / (R + 1)`` with L_i and E_i the replicates below
and equal to it and ``U_i ~ Uniform(0, 1)``: exactly uniform under the model for any R, also with the ties of
discrete data (where the plain fraction L_i / R piles up below 1/2), and the overall p-value of Wang & Blei is the mean of ``p_i`` over
the rows that have held-out entries.

Because the evaluation draws are independent of the replication draws, the observed and the replicated held-out
entries are exchangeable given the observed entries and the evaluation draws when the model is true; the
p-values are then uniform whatever S is (the Monte Carlo error of T only costs power). Wang & Blei's code
(``deconfounder_tutorial``) also uses separate replication and evaluation draws; it averages over all columns
with the observed ones zeroed, which changes T only by a row constant, and draws the held-out entries with
replacement, where :func:`heldout_mask` holds out an exact fraction.

The mask of a sequence model is time-aligned by default (``mask_design="aligned"``): entry (episode e, step t,
column j) is held out iff M[t, j] for one random pattern M shared by the episodes. The argument above needs only
that the mask be random and independent of the data, which it is, so the check is as valid as with the i.i.d.
mask; but now every episode running at time t has the same observed entries, so the filter's covariances (and
the smoother's, the EM statistics', the exact held-out density's) depend only on the time index and the
episode's length, not on the row: the LGSSM computes them once per time step for all episodes (exact, the same
numbers as the per-row route to rounding) instead of once per row, which makes its check several times faster.
``mask_design="iid"`` gives the i.i.d. mask of static models, the one sequence models had before: check results
computed with it hold out other entries, so their check columns (p-values, calibration, held-out
log-likelihood) differ from the aligned ones in the Monte Carlo sense, while fits on all rows and z do not
depend on the check at all.

The mean p-value is a weak test: a misspecified model can give p-values piling up at both 0 and 1 with a mean
near 1/2. So the result also reports their calibration, the Kolmogorov-Smirnov distance of the ``p_i`` from
Uniform(0, 1), and its p-value.

The held-out log-likelihood is the log posterior predictive density of each row's held-out entries given its
observed ones, estimated with all S + R draws, ``l_i = log 1/(S+R) sum_s exp(sum_{j in H_i} log p(x_ij | z_i^s))``,
reported per held-out entry, ``sum_i l_i / |H|``, with the delta-method standard error of that ratio over rows.
A model that can integrate z out exactly gives ``l_i`` itself (``heldout_log_density``; the LGSSM): the Monte
Carlo average is biased low, and useless when p(x | z) is far narrower than the predictive (a fitted observation
variance near zero, as EM can give the LGSSM on real data, puts almost every draw's weight at zero).

References
----------
Wang, Y. & Blei, D. M. (2019). The blessings of multiple causes. JASA 114(528), section 3.2.
Gelman, A., Meng, X.-L. & Stern, H. (1996). Posterior predictive assessment of model fitness via realized
discrepancies. Statistica Sinica 6(4).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple

import numpy as np
from scipy import stats

from deconf.models import FactorModel, make
from deconf.models.validation import as_data, check_seed

__all__ = ["CheckResult", "CheckSummary", "HeldoutLogPredictive", "discrepancy", "heldout_log_predictive",
           "heldout_mask", "predictive_check"]


def import_arviz() -> Any:
    """Import ArviZ without its import-time notice about the 1.x refactor (it cannot be acted on here)."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="\\s*ArviZ is undergoing a major refactor", category=FutureWarning)
        import arviz

    return arviz


#: tags the mask's random stream, so it is independent of data drawn with ``np.random.default_rng(seed)``
#: for the same seed (such as :mod:`deconf.testing`): held-out positions must not depend on the values
_MASK_STREAM = 0x6D61736B


#: the values of ``predictive_check(mask_design=...)``
MASK_DESIGNS = ("aligned", "iid")


def heldout_mask(
    shape: tuple[int, int], heldout_frac: float = 0.2, *, seed: int = 0, episode_starts: Any = None
) -> np.ndarray:
    """A random set of held-out entries: ``round(heldout_frac * n * p)`` of them, none emptying a row.

    Without ``episode_starts`` (the "iid" design, for static models): each row first keeps one entry chosen at
    random; the held-out entries are then drawn uniformly without replacement from the other n (p - 1) entries,
    exactly ``round(heldout_frac * n * p)`` of them.

    With ``episode_starts`` (the "aligned" design, for sequence models): the entries are held out per (time
    index within the episode, column) and the pattern is shared by the episodes, so entry (episode e, step t,
    column j) is held out iff ``M[t, j]`` for one random (T_max, p) matrix M. Each time index first keeps one
    column at random; the other cells of M are visited in a random order and each is held out if its weight
    (the number of episodes running at that time index) still fits in ``round(heldout_frac * n * p)``. The
    count over the actual rows is then that number, or short of it by fewer entries than there are episodes
    (when no remaining cell fits; with B episodes of one length the count is a multiple of B, the largest one
    not above the target). M is random and independent of the data, as the check needs; every episode
    running at time t has the same observed pattern, so the filter's covariances are shared by the episodes
    (one recursion per time step, not per row) and the check is exact at a fraction of the cost.

    Parameters
    ----------
    shape : (n, p)
        Shape of the data.
    heldout_frac : float
        Fraction of all entries to hold out, in (0, (p - 1) / p].
    seed : int
        Seed; the same seed gives the same mask. The stream is tagged, so it is independent of
        ``np.random.default_rng(seed)`` (data simulated with the same seed).
    episode_starts : bool array-like of shape (n,), optional
        True on each episode's first row: the time-aligned design above. Omitted: the i.i.d. design.

    Returns
    -------
    ndarray of bool, shape (n, p)
        True where an entry is held out (the model's ``mask=`` argument, True = observed, is its negation).

    Examples
    --------
    >>> import numpy as np
    >>> from deconf.checks import heldout_mask
    >>> held = heldout_mask((10, 5), 0.2, seed=0)
    >>> held.shape, int(held.sum()), bool(held.all(1).any())  # 20% of 50 entries; no row is held out whole
    ((10, 5), 10, False)
    >>> np.array_equal(held, heldout_mask((10, 5), 0.2, seed=0))
    True

    Time-aligned: four episodes of 25 steps share one pattern per time index (20% of 500 entries is 100, a
    multiple of 4, so the count is exact).

    >>> starts = np.zeros(100, dtype=bool)
    >>> starts[::25] = True
    >>> held = heldout_mask((100, 5), 0.2, seed=0, episode_starts=starts)
    >>> int(held.sum()), bool(held.all(1).any())
    (100, False)
    >>> all(np.array_equal(held[:25], held[e * 25:(e + 1) * 25]) for e in range(4))
    True
    """
    n, p = (int(v) for v in shape)
    if n < 1 or p < 2:
        raise ValueError(f"a held-out mask needs at least 1 row and 2 columns; got shape {(n, p)}")
    if not 0 < heldout_frac <= (p - 1) / p:
        raise ValueError(
            f"heldout_frac must be in (0, {(p - 1) / p:.3g}] so that every row keeps an observed entry; got {heldout_frac!r}"
        )
    count = int(round(heldout_frac * n * p))
    if count < 1:
        raise ValueError(f"heldout_frac={heldout_frac} holds out no entry of a {n} x {p} matrix; increase it")
    rng = np.random.default_rng([_MASK_STREAM, int(seed)])
    if episode_starts is not None:
        return _aligned_mask(n, p, count, episode_starts, rng)
    keep = rng.integers(p, size=n)
    candidates = np.flatnonzero(np.arange(p)[None, :] != keep[:, None])  # flat indices, n (p - 1) of them
    mask = np.zeros(n * p, dtype=bool)
    mask[rng.choice(candidates, size=count, replace=False)] = True
    return mask.reshape(n, p)


def _aligned_mask(n: int, p: int, count: int, episode_starts: Any, rng: np.random.Generator) -> np.ndarray:
    """:func:`heldout_mask`'s time-aligned design: (n, p) from one (T_max, p) pattern M with about ``count``
    held-out entries over the rows (see there)."""
    from deconf.models.sequence import as_starts

    starts = as_starts(episode_starts, n)
    first = np.flatnonzero(starts)
    time = np.arange(n) - np.repeat(first, np.diff(np.append(first, n)))  # each row's time index
    weight = np.bincount(time)  # (T_max,) episodes running at each time index
    t_max = weight.size
    keep = rng.integers(p, size=t_max)
    cells = rng.permutation(np.flatnonzero(np.arange(p)[None, :] != keep[:, None]))  # (t, j) flat, random order
    w = weight[cells // p]
    take = np.cumsum(w) <= count  # the prefix that fits (weights are positive)
    held = np.zeros(t_max * p, dtype=bool)
    held[cells[take]] = True
    left = count - int(w[take].sum())
    for cell, wc in zip(cells[~take], w[~take]):  # fill the rest with cells that still fit
        if left == 0:
            break
        if wc <= left:
            held[cell] = True
            left -= int(wc)
    return held.reshape(t_max, p)[time]


@dataclass(frozen=True)
class CheckSummary:
    """The scalars of a predictive check: what :meth:`CheckResult.summary` returns and what a saved
    :class:`deconf.Substitution` keeps (``sub.check``, the same type before and after save/load).

    Attributes are those of :class:`CheckResult` with the same names; ``model`` is the model's kind and
    ``fit_seconds`` the wall time of the check's refit on the observed entries (not of the user's fit).
    ``s["pvalue"]`` also works (the dict of earlier versions); :meth:`to_dict` gives a JSON-able dict.

    Examples
    --------
    >>> from deconf.checks import CheckSummary, predictive_check
    >>> from deconf.testing import ppca_data
    >>> summary = predictive_check("ppca", ppca_data(200, 5, 1, seed=0).x, num_samples=20, seed=0).summary()
    >>> summary.model, summary.latent_dim, summary.num_samples, summary["pvalue"] == summary.pvalue
    ('ppca', 1, 20, True)
    >>> CheckSummary.from_dict(summary.to_dict()) == summary
    True
    """

    model: str
    latent_dim: int
    pvalue: float
    calibration: float
    calibration_pvalue: float
    heldout_loglik: float
    heldout_loglik_se: float
    heldout_frac: float
    num_samples: int
    num_rows: int
    num_heldout: int
    fit_seconds: float
    seed: int
    #: how the entries were held out: "iid" (static models; every check before the aligned design) or "aligned"
    mask_design: str = "iid"

    def to_dict(self) -> dict[str, Any]:
        from dataclasses import asdict

        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CheckSummary":
        """Rebuild from :meth:`to_dict` (unknown keys ignored); ``ValueError`` if a field is missing. A summary
        saved before ``mask_design`` existed gets ``"iid"``, the only design then."""
        from dataclasses import MISSING, fields

        names = [f.name for f in fields(cls)]
        required = [f.name for f in fields(cls) if f.default is MISSING]
        if not isinstance(d, dict) or any(n not in d for n in required):
            missing = [n for n in required if not isinstance(d, dict) or n not in d]
            raise ValueError(f"a check summary needs the fields {missing}")
        return cls(**{n: d[n] for n in names if n in d})

    def __getitem__(self, key: str) -> Any:
        try:
            return getattr(self, key)
        except AttributeError:
            raise KeyError(key) from None

    def keys(self) -> list[str]:
        return list(self.to_dict())

    def rejected(self, alpha: float = 0.05) -> bool:
        """True when the calibration of the per-row p-values is rejected at level ``alpha``."""
        return bool(self.calibration_pvalue < alpha)


@dataclass(repr=False)
class CheckResult:
    """Result of :func:`predictive_check`.

    Shapes: n rows, p features, k latent, m rows with held-out entries, h held-out entries, R replicates.

    Attributes
    ----------
    pvalue : float
        Overall held-out predictive p-value, the mean of ``row_pvalues`` (Wang & Blei 2019).
    row_pvalues : ndarray (m,)
        Per-row p-values P(T(x_rep) < T(x)) (a randomized rank, see above), for the rows listed in ``rows``.
    calibration : float
        Kolmogorov-Smirnov distance of ``row_pvalues`` from Uniform(0, 1): near 0 for a well-specified model.
    calibration_pvalue : float
        p-value of the KS test of uniformity (small: reject the model).
    heldout_loglik, heldout_loglik_se : float
        Log posterior predictive density per held-out entry and its standard error.
    rows : ndarray of int (m,)
        Rows that have held-out entries.
    row_loglik : ndarray (m,)
        Per-row log predictive density l_i of the held-out entries (for paired comparisons).
    observed_stat, replicated_stat : ndarray (m,), (R, m)
        T_i(x) and T_i(x_rep^r).
    mask : ndarray of bool (n, p)
        True where an entry was held out.
    mask_design : str
        How: ``"aligned"`` (sequence models: one pattern per time index, shared by the episodes) or ``"iid"``
        (see :func:`heldout_mask`).
    model : FactorModel
        The model fitted on the observed entries (a copy; the model passed in is untouched).
    fit_seconds : float
        Wall time of that fit.

    Examples
    --------
    >>> from deconf.checks import predictive_check
    >>> from deconf.models import PPCA
    >>> from deconf.testing import ppca_data
    >>> res = predictive_check(PPCA(2), ppca_data(200, 5, 2, seed=0).x, num_samples=30, seed=0)
    >>> res.num_samples, res.replicated_stat.shape == (30, res.rows.size), res.mask.shape
    (30, True, (200, 5))
    >>> res.summary().rejected(alpha=0.05)
    False
    """

    pvalue: float
    row_pvalues: np.ndarray
    calibration: float
    calibration_pvalue: float
    heldout_loglik: float
    heldout_loglik_se: float
    rows: np.ndarray
    row_loglik: np.ndarray
    observed_stat: np.ndarray
    replicated_stat: np.ndarray
    mask: np.ndarray
    model: FactorModel
    fit_seconds: float
    heldout_frac: float
    seed: int
    # arrays behind to_inference_data
    z: np.ndarray = field(repr=False)  # (R, n, k) replication draws
    x_heldout: np.ndarray = field(repr=False)  # (h,)
    x_rep: np.ndarray = field(repr=False)  # (R, h)
    loglik: np.ndarray = field(repr=False)  # (R, h) log p(x_ij | z^r_i)
    mask_design: str = "iid"

    @property
    def num_samples(self) -> int:
        """R, the number of replicates."""
        return int(self.replicated_stat.shape[0])

    def summary(self) -> CheckSummary:
        """The scalars as a frozen :class:`CheckSummary` (what :meth:`deconf.Substitution.save` stores)."""
        return CheckSummary(**{
            "model": self.model.kind,
            "latent_dim": int(self.model.latent_dim),
            "pvalue": float(self.pvalue),
            "calibration": float(self.calibration),
            "calibration_pvalue": float(self.calibration_pvalue),
            "heldout_loglik": float(self.heldout_loglik),
            "heldout_loglik_se": float(self.heldout_loglik_se),
            "heldout_frac": float(self.heldout_frac),
            "num_samples": self.num_samples,
            "num_rows": int(self.rows.size),
            "num_heldout": int(self.x_heldout.size),
            "fit_seconds": float(self.fit_seconds),
            "seed": int(self.seed),
            "mask_design": str(self.mask_design),
        })

    def __repr__(self) -> str:
        s = self.summary()
        return (
            f"CheckResult(model={s['model']!r}, latent_dim={s['latent_dim']}, pvalue={s['pvalue']:.3f}, "
            f"calibration={s['calibration']:.3f} (p={s['calibration_pvalue']:.3g}), "
            f"heldout_loglik={s['heldout_loglik']:.4f} ± {s['heldout_loglik_se']:.4f})"
        )

    def to_inference_data(self) -> Any:
        """The check as an :class:`arviz.InferenceData` (one chain, R draws).

        Returns
        -------
        arviz.InferenceData
            With four groups:

            ``posterior``
                ``z`` (chain, draw, row, latent): the replication draws of p(z | observed entries).
            ``posterior_predictive``
                ``x`` (chain, draw, heldout): replicated held-out entries; ``T`` (chain, draw, checked_row): the
                statistic on each replicate.
            ``observed_data``
                ``x`` (heldout): the held-out entries; ``T`` (checked_row): the statistic on them.
            ``log_likelihood``
                ``x`` (chain, draw, heldout): log p(x_ij | z_i^r) of the held-out entries.

        Notes
        -----
        The ``heldout`` dimension carries the coordinates ``heldout_row`` and ``heldout_feature``; ``checked_row``
        (the dimension of ``T``) lists the rows with held-out entries. The check's scalars are the attributes of
        ``observed_data``. ``az.plot_bpv(idata, kind="u_value", var_names=["T"])`` plots the per-row p-values
        against the uniform, ``az.plot_ppc(idata, var_names=["x"])`` the held-out densities. ``az.loo`` runs on
        the log-likelihood, but the posterior never saw the held-out entries, so its importance weights are not
        needed there: the plain held-out estimate is :attr:`heldout_loglik`.

        Examples
        --------
        >>> from deconf.checks import predictive_check
        >>> from deconf.testing import ppca_data
        >>> res = predictive_check("ppca", ppca_data(100, 4, 1, seed=0).x, num_samples=20, seed=0)
        >>> idata = res.to_inference_data()
        >>> sorted(idata.groups())
        ['log_likelihood', 'observed_data', 'posterior', 'posterior_predictive']
        >>> dict(idata.posterior["z"].sizes)
        {'chain': 1, 'draw': 20, 'row': 100, 'latent': 1}
        """
        az = import_arviz()
        hr, hf = np.nonzero(self.mask)
        n, k = self.z.shape[1], self.z.shape[2]
        idata = az.from_dict(
            posterior={"z": self.z[None]},
            posterior_predictive={"x": self.x_rep[None], "T": self.replicated_stat[None]},
            observed_data={"x": self.x_heldout, "T": self.observed_stat},
            log_likelihood={"x": self.loglik[None]},
            coords={"row": np.arange(n), "latent": np.arange(k), "heldout": np.arange(hr.size), "checked_row": self.rows},
            dims={"z": ["row", "latent"], "x": ["heldout"], "T": ["checked_row"]},
        )
        entry = {"heldout_row": ("heldout", hr), "heldout_feature": ("heldout", hf)}
        for group in ("posterior_predictive", "observed_data", "log_likelihood"):
            setattr(idata, group, getattr(idata, group).assign_coords(entry))
        idata.observed_data.attrs.update(self.summary().to_dict())
        return idata


def _row_pvalues(observed: np.ndarray, replicated: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Randomized rank of T_obs among the replicates, ``(L + U (E + 1)) / (R + 1)``: (m,), (R, m) -> (m,).

    L and E count the replicates below and equal to the observed statistic and ``U ~ Uniform(0, 1)``. When the
    R replicates and the observation are exchangeable (the model is right) this is exactly Uniform(0, 1) for any
    R, with or without ties (discrete data), so the KS test of calibration is exact; as R grows it tends to
    Wang & Blei's P(T_rep < T_obs).
    """
    num = replicated.shape[0]
    less = (replicated < observed).sum(0)
    ties = (replicated == observed).sum(0)
    return (less + rng.uniform(size=observed.shape) * (ties + 1)) / (num + 1)


def _logmeanexp(a: np.ndarray, axis: int = 0) -> np.ndarray:
    top = a.max(axis, keepdims=True)
    return (top + np.log(np.exp(a - top).mean(axis, keepdims=True))).squeeze(axis)


def discrepancy(model: FactorModel, values: np.ndarray, z_eval: np.ndarray, heldout: np.ndarray) -> np.ndarray:
    """The test statistic T_i: the expected held-out log-likelihood under the evaluation draws.

    ``T_i(values) = 1/S sum_s sum_{j in H_i} log p(values_ij | z_i^s)`` for every row i with held-out entries.

    Parameters
    ----------
    model : FactorModel
        The model fitted on the observed entries.
    values : ndarray (n, p)
        The data, or a replicate (only its held-out entries matter).
    z_eval : ndarray (S, n, k)
        The evaluation draws of p(z | observed entries).
    heldout : ndarray of bool (n, p)
        True where an entry is held out.

    Returns
    -------
    ndarray (m,)
        T_i for the m rows with held-out entries, in row order.

    Examples
    --------
    >>> import numpy as np
    >>> from deconf.checks import heldout_mask
    >>> from deconf.checks.heldout import discrepancy
    >>> from deconf.models import PPCA
    >>> from deconf.testing import ppca_data
    >>> x = ppca_data(100, 4, 1, seed=0).x
    >>> held = heldout_mask(x.shape, 0.25, seed=0)
    >>> model = PPCA(1).fit(np.where(held, np.nan, x), mask=~held)
    >>> z_eval = model.sample_latent(x, 10, mask=~held, seed=0)
    >>> discrepancy(model, x, z_eval, held).shape == (int(held.any(1).sum()),)
    True
    """
    return _statistic(model, z_eval, heldout)(values)


def _statistic(model: FactorModel, z_eval: np.ndarray, heldout: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """:func:`discrepancy` as a function of the values, with the emission gathered at the held-out entries once
    (:meth:`FactorModel.entry_log_prob`): the check evaluates it for the data and every replicate."""
    hr, hc = np.nonzero(heldout)
    lp_at = model.entry_log_prob(z_eval, hr, hc)
    rows = np.flatnonzero(heldout.any(1))
    at = (slice(None), np.searchsorted(rows, hr), hc)
    cells = np.zeros((z_eval.shape[0], rows.size, heldout.shape[1]))  # :func:`_by_row`'s layout, filled once per call

    def statistic(values: np.ndarray) -> np.ndarray:
        cells[at] = lp_at(values)  # the held-out entries are rewritten; the others stay zero
        return cells.sum(-1).mean(0)

    return statistic


def _by_row(lp: np.ndarray, heldout: np.ndarray) -> np.ndarray:
    """Log-probs at the held-out entries (D, |H|), in ``np.nonzero(heldout)`` order -> (D, m, p) over the m rows
    with held-out entries, zero elsewhere (the layout the sums over a row's held-out entries run on)."""
    rows = np.flatnonzero(heldout.any(1))
    hr, hc = np.nonzero(heldout)
    out = np.zeros((lp.shape[0], rows.size, heldout.shape[1]))
    out[:, np.searchsorted(rows, hr), hc] = lp
    return out


class HeldoutLogPredictive(NamedTuple):
    """The held-out log predictive density: per row (m,), per held-out entry, and the latter's standard error."""

    row_loglik: np.ndarray
    per_entry: float
    se: float


def heldout_log_predictive(log_probs: np.ndarray, heldout: np.ndarray) -> HeldoutLogPredictive:
    """The log posterior predictive density of each row's held-out entries, and its mean per entry.

    ``l_i = log 1/D sum_d exp(sum_{j in H_i} log p(x_ij | z_i^d))`` over the D posterior draws, reported per
    held-out entry as ``sum_i l_i / |H|``, with the delta-method standard error of that ratio over rows.

    Parameters
    ----------
    log_probs : ndarray (D, n, p)
        ``log p(x_ij | z_i^d)`` of the data under each posterior draw (given the observed entries).
    heldout : ndarray of bool (n, p)
        True where an entry is held out.

    Returns
    -------
    HeldoutLogPredictive
        ``row_loglik`` (m,) for the rows with held-out entries, ``per_entry`` and its ``se`` (NaN for one row).

    Examples
    --------
    One draw that gives every entry the log density -1: each row's density is the sum over its held-out entries.

    >>> import numpy as np
    >>> from deconf.checks.heldout import heldout_log_predictive
    >>> held = np.array([[True, False], [True, True], [False, False]])
    >>> out = heldout_log_predictive(np.full((1, 3, 2), -1.0), held)
    >>> out.row_loglik.tolist(), out.per_entry, out.se
    ([-1.0, -2.0], -1.0, 0.0)
    """
    rows = np.flatnonzero(heldout.any(1))
    hm = heldout[rows].astype(np.float64)  # (m, p)
    return _per_entry(_logmeanexp((log_probs[:, rows] * hm).sum(-1), 0), hm.sum(1))


def _per_entry(row_loglik: np.ndarray, counts: np.ndarray) -> HeldoutLogPredictive:
    """Per-row held-out log densities (m,) with their held-out counts (m,) -> the per-entry mean and its SE."""
    per_entry = row_loglik.sum() / counts.sum()
    m = row_loglik.size
    resid = row_loglik - per_entry * counts
    scale = float(np.abs(resid).max()) if m > 1 else 0.0  # scaled, so astronomically bad fits do not overflow
    se = float("nan") if m < 2 else (
        0.0 if scale == 0 else scale * float(np.sqrt(((resid / scale) ** 2).sum() / (m * (m - 1)))) / counts.mean()
    )
    return HeldoutLogPredictive(row_loglik, float(per_entry), se)


def predictive_check(
    model: FactorModel | str,
    x: Any,
    heldout_frac: float = 0.2,
    num_samples: int = 200,
    *,
    seed: int = 0,
    num_eval: int = 20,
    latent_dim: int | None = None,
    progress: bool = False,
    episode_starts: Any = None,
    mask_design: str | None = None,
    controls: Any = None,
) -> CheckResult:
    """Held-out posterior predictive check of a factor model (Wang & Blei 2019).

    Parameters
    ----------
    model : FactorModel or str
        The model to check; a fresh copy with its hyperparameters is fitted on the observed entries
        (the instance given is not modified). A registry name ("ppca", "vae", ...) builds a default model.
    x : array-like of shape (n, p)
        The data.
    heldout_frac : float
        Fraction of the entries held out (see :func:`heldout_mask`).
    num_samples : int
        R, the number of posterior predictive replicates (the p-values' resolution is 1 / R).
    seed : int
        Seed of the mask, the fit and every draw.
    num_eval : int
        S, the number of posterior draws averaged in the test statistic (independent of the replicates).
    latent_dim : int, optional
        Override the model's latent dimension k.
    progress : bool
        Show a progress bar over the replicates.
    episode_starts : bool array-like of shape (n,), optional
        Sequence models: True on each episode's first row (omitted: one episode). A row's held-out entries are
        then predicted from the filtering posterior p(z_t | x_{1:t, obs}): the observed entries of the past
        and of the row itself (never the future). Static models use it only for ``mask_design="aligned"``.
    mask_design : {"aligned", "iid"}, optional
        How the entries are held out (:func:`heldout_mask`). ``"aligned"``, the default of sequence models:
        entry (episode, step t, column j) is held out iff M[t, j] for one random pattern M shared by the
        episodes. ``"iid"``, the default of static models: entries drawn uniformly over the rows. A static
        model may take ``"aligned"`` too (with ``episode_starts``; :func:`deconf.checks.compare` does so when
        it ranks static and sequence models, so that all are checked on the same entries). Both masks are
        random and independent of the data, so the p-values are uniform under the model either way; the
        aligned one gives every episode running at time t the same observed pattern, so a sequence model's
        filter and smoother covariances are computed once per time step rather than per row (the LGSSM's
        check is exact and several times faster). Checks of sequence models computed before this option
        (always i.i.d.) hold out other entries: their check columns (p-values, calibration, held-out
        log-likelihood) differ from today's, while the fits on all rows and z do not depend on the check.
    controls : array-like of shape (n, q), optional
        A sequence model whose transition takes controls (``inputs="controls"``, LGSSM or DMM): the
        controls of the rows, always observed (only entries of ``x`` are held out).

    Returns
    -------
    CheckResult
        ``pvalue``, ``row_pvalues``, ``calibration``, ``calibration_pvalue``, ``heldout_loglik`` (and ``_se``),
        ``summary()``, ``to_inference_data()``. The estimator is described in :mod:`deconf.checks.heldout`.

    References
    ----------
    Wang, Y. & Blei, D. M. (2019). The blessings of multiple causes. JASA 114(528), section 3.2.

    Examples
    --------
    Too few latent dimensions predict the held-out entries worse:

    >>> from deconf.checks import predictive_check
    >>> from deconf.models import PPCA
    >>> from deconf.testing import ppca_data
    >>> x = ppca_data(300, 8, 3, seed=0).x
    >>> small = predictive_check(PPCA(1), x, num_samples=50, seed=0)
    >>> right = predictive_check(PPCA(3), x, num_samples=50, seed=0)
    >>> right.heldout_loglik > small.heldout_loglik
    True
    >>> int(right.mask.sum()) == round(0.2 * x.size), right.model.latent_dim
    (True, 3)
    """
    seed = check_seed(seed)
    for name, v in (("num_samples", num_samples), ("num_eval", num_eval)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be a positive integer; got {v!r}")
    # a fresh, unfitted model with ``model``'s hyperparameters (the caller's instance is never refitted)
    fm = make(model, **({} if latent_dim is None else {"latent_dim": latent_dim}))
    xt = as_data(x, "x", dtype=fm.dtype)
    xn = xt.double().numpy()
    n, p = xn.shape
    design = _mask_design(mask_design, fm)
    starts = None
    if fm.sequential or design == "aligned":  # (a static model with the aligned mask, as compare asks for)
        from deconf.models.sequence import as_starts

        starts = as_starts(episode_starts, n)
    seq: dict[str, Any] = {"episode_starts": starts} if fm.sequential else {}
    if controls is not None or getattr(fm, "uses_controls", False):
        if not fm.sequential:
            raise ValueError(f"controls are for a sequence model whose transition takes them; {fm.kind} is static")
        seq["controls"] = controls  # (the model refuses controls it does not take, and asks for missing ones)
    held = heldout_mask((n, p), heldout_frac, seed=seed, episode_starts=starts if design == "aligned" else None)
    observed = ~held
    s_mask, s_fit, s_eval, s_rep, s_obs, s_ties = (int(v) for v in np.random.SeedSequence(seed).generate_state(6))
    del s_mask  # the mask uses ``seed`` itself, so heldout_mask(shape, frac, seed=seed) reproduces it
    start = time.perf_counter()
    fm.fit(xt, mask=observed, seed=s_fit, **seq)
    fit_seconds = time.perf_counter() - start

    z_eval = fm.sample_latent(xt, num_eval, mask=observed, seed=s_eval, **seq)  # (S, n, k)
    z_rep = fm.sample_latent(xt, num_samples, mask=observed, seed=s_rep, **seq)  # (R, n, k)
    x_rep = fm.sample_obs(z_rep, seed=s_obs)  # (R, n, p)

    rows = np.flatnonzero(held.any(1))
    statistic = _statistic(fm, z_eval, held)
    observed_stat = statistic(xn)
    replicated_stat = np.empty((num_samples, rows.size))
    iterator = range(num_samples)
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, desc=f"check {fm.kind} k={fm.latent_dim}", leave=False, disable=None)
    for r in iterator:
        replicated_stat[r] = statistic(np.where(held, x_rep[r], xn))

    row_pvalues = _row_pvalues(observed_stat, replicated_stat, np.random.default_rng(s_ties))
    ks = stats.kstest(row_pvalues, "uniform")

    # held-out log predictive density: exact where the model integrates z out (LGSSM), else with all S + R draws
    hr, hf = np.nonzero(held)
    lp_rep = fm.entry_log_prob(z_rep, hr, hf)(xn)  # (R, |H|): log p(x_ij | z_i^r) at the held-out entries
    exact = getattr(fm, "heldout_log_density", None)
    if exact is not None:
        row_loglik, per_entry, se = _per_entry(exact(xn, held, **seq), held[rows].sum(1).astype(np.float64))
    else:
        draws = np.concatenate([fm.entry_log_prob(z_eval, hr, hf)(xn), lp_rep])  # (S + R, |H|)
        row_loglik, per_entry, se = heldout_log_predictive(_by_row(draws, held), held[rows])
    return CheckResult(
        pvalue=float(row_pvalues.mean()),
        row_pvalues=row_pvalues,
        calibration=float(ks.statistic),
        calibration_pvalue=float(ks.pvalue),
        heldout_loglik=float(per_entry),
        heldout_loglik_se=se,
        rows=rows,
        row_loglik=row_loglik,
        observed_stat=observed_stat,
        replicated_stat=replicated_stat,
        mask=held,
        model=fm,
        fit_seconds=float(fit_seconds),
        heldout_frac=float(heldout_frac),
        seed=int(seed),
        z=z_rep,
        x_heldout=xn[hr, hf],
        x_rep=x_rep[:, hr, hf],
        loglik=lp_rep,
        mask_design=design,
    )


def _mask_design(mask_design: Any, fm: FactorModel) -> str:
    """The check's mask design: the default ("aligned" for sequence models, "iid" for static ones) or the one
    asked for, validated."""
    if mask_design is None:
        return "aligned" if fm.sequential else "iid"
    if not isinstance(mask_design, str) or mask_design not in MASK_DESIGNS:
        raise ValueError(
            f"mask_design must be one of {MASK_DESIGNS} (or None for the model's default); got {mask_design!r}"
        )
    return mask_design
