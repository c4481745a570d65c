"""``deconf.estimate_effects``: the deconfounder's second half, causal effects of multiple causes.

The first half (:func:`deconf.substitute`) fits a factor model to the causes A (n, m) and checks it; this module
fits an outcome model of y on the causes and the substitute confounder Ẑ = E[Z | A] and reports, per cause, the
naive effect (y on A alone), the deconfounded effect (y on A and Ẑ) and a 95% interval. A design in which Ẑ is a
linear function of the causes is refused with :class:`CollinearDesignError` instead of returning numbers.

:func:`simulate_effects` draws data with known effects for checking the estimator (``benchmarks/effects_simulation.py``
runs the 20-dataset study; ``results/effects/`` holds its table).

References
----------
Wang, Y. & Blei, D. M. (2019). The blessings of multiple causes. JASA 114(528), section 3, and the rejoinder
(Wang & Blei 2019, JASA 114(528), 1597-1601).
D'Amour, A. (2019). On multi-cause approaches to causal inference with unobserved counfounding: two cautionary
failure cases and a promising alternative. AISTATS.
Ogburn, E. L., Shpitser, I. & Tchetgen Tchetgen, E. J. (2019). Comment on "Blessings of multiple causes". JASA
114(528), 1611-1615.
Rubin, D. B. (1987). Multiple Imputation for Nonresponse in Surveys. Wiley (the combination of draws).
White, H. (1980). A heteroskedasticity-consistent covariance matrix estimator. Econometrica 48(4) (HC1).
"""

from __future__ import annotations

import json
import statistics
import warnings
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Sequence

import numpy as np

__all__ = [
    "estimate_effects", "EffectEstimates", "CollinearDesignError", "NearCollinearWarning", "simulate_effects",
    "EffectSimulation", "exact_posterior_mean", "simulation_study", "study_table", "OUTCOME_MODELS", "COLLINEAR_TOL",
    "NEAR_COLLINEAR_R2", "CAUSE_KINDS", "STUDY_SETTINGS", "STUDY_OUTCOMES",
]  # fmt: skip

#: the outcome models known by name (any scikit-learn estimator with ``coef_`` is accepted too)
OUTCOME_MODELS = ("linear", "logistic")

#: a column of [causes, Ẑ] whose 1 - R² on the other columns (and an intercept) is below this makes the design
#: collinear: its variance inflation factor exceeds 1e6, so its effect is not identified (only rounding separates it)
COLLINEAR_TOL = 1e-6

#: a latent of Ẑ whose R² on the causes exceeds this (but is not collinear) draws a :class:`NearCollinearWarning`
NEAR_COLLINEAR_R2 = 0.99

#: the kinds of causes :func:`simulate_effects` draws
CAUSE_KINDS = ("binomial", "counts", "binary", "gaussian")

#: the smallest eigenvalue of the logistic information per row (standardized columns) below which the outcome
#: counts as separated: a direction along which the fitted probabilities are all 0 or 1
_SEPARATION_INFO = 1e-7


class NearCollinearWarning(UserWarning):
    """Ẑ is almost (not exactly) a linear function of the causes: the effects rest on its small nonlinear part."""


class CollinearDesignError(ValueError):
    """The design [causes, Ẑ] (or the causes alone) of the outcome model is collinear: effects not identified.

    Attributes
    ----------
    causes : tuple of str
        The causes whose effects are not identified (they enter an exact linear dependence).
    latents : tuple of int
        The latent dimensions of Ẑ in that dependence (empty when the causes alone are collinear).
    """

    def __init__(self, message: str, causes: Sequence[str] = (), latents: Sequence[int] = ()) -> None:
        super().__init__(message)
        self.causes = tuple(causes)
        self.latents = tuple(int(l) for l in latents)


class _SeparatedOutcomeError(ValueError):
    """A separated binary outcome (the logistic MLE does not exist): ``reason`` and the Python API's ``advice``,
    which the command line replaces with its own options."""

    def __init__(self, reason: str, advice: str) -> None:
        super().__init__(f"{reason}; {advice}")
        self.reason = reason


# ---------------------------------------------------------------------------------------------- the record
@dataclass(frozen=True)
class EffectEstimates:
    """Effects of m causes on an outcome: naive, deconfounded, and the deconfounded effects' intervals.

    Every effect is a coefficient of the outcome model in the causes' own units: the change in E[y] (linear)
    or in the log-odds of y = 1 (logistic) per unit of the cause, the other causes (and Ẑ) held fixed.

    Attributes
    ----------
    naive : ndarray (m,)
        Outcome model on the causes alone.
    deconfounded : ndarray (m,)
        Outcome model on the causes and Ẑ = E[Z | causes] (the substitution's posterior means).
    interval : ndarray (m, 2)
        ``level`` interval of ``deconfounded``: ``deconfounded ± q * std_error`` (q the normal quantile).
    std_error : ndarray (m,)
        Total standard error, ``sqrt(outcome_se**2 + latent_se**2)``.
    outcome_se : ndarray (m,)
        The outcome model's own standard error at Ẑ (sandwich for "linear"/"logistic", bootstrap otherwise).
    latent_se : ndarray (m,)
        The part due to the uncertainty of Z: ``sqrt((1 + 1/s) * B)``, B the variance over s posterior draws of Z
        of the coefficients fitted with each draw in place of Ẑ (Rubin 1987); 0 when ``n_draws`` is 0.
    draws_mean : ndarray (m,)
        The mean of those per-draw coefficients: Wang & Blei's average over posterior draws, kept for comparison
        (biased toward ``naive`` when Ẑ is close to linear in the causes; see :func:`estimate_effects`).
    naive_se : ndarray (m,)
        Standard error of ``naive``.
    naive_interval : ndarray (m, 2)
        ``level`` interval of ``naive``.
    latent_r2 : ndarray (k,)
        R² of each column of Ẑ regressed (linearly, with an intercept) on the causes: how close the design is to
        the collinear one. 1 is refused; values near 1 mean the effects rest on Ẑ's small nonlinear part.
    cause_names : tuple of str
        Names of the m causes.
    substitution : deconf.Substitution
        The substitution used; ``substitution.check`` is its predictive check (None if it was not run).
    outcome_model : str
        "linear", "logistic" or the estimator's repr.
    scale : str
        What an effect changes: "outcome" (E[y]) or "log-odds" (logistic models and binary classifiers).
    level : float
        Coverage of the intervals.
    n_draws : int
        Posterior draws of Z used for ``latent_se``.
    seed : int
        The seed of the draws (and bootstrap).
    selection : xarray.Dataset or None
        The :func:`deconf.compare` table that chose k, when ``latent_dim`` was None.
    """

    naive: np.ndarray
    deconfounded: np.ndarray
    interval: np.ndarray
    std_error: np.ndarray
    outcome_se: np.ndarray
    latent_se: np.ndarray
    draws_mean: np.ndarray
    naive_se: np.ndarray
    naive_interval: np.ndarray
    latent_r2: np.ndarray
    cause_names: tuple[str, ...]
    substitution: Any = field(repr=False)
    outcome_model: str = "linear"
    scale: str = "outcome"
    level: float = 0.95
    n_draws: int = 0
    seed: int = 0
    selection: Any = field(default=None, repr=False)

    @property
    def check(self) -> Any:
        """The substitution's predictive-check summary (:class:`deconf.checks.CheckSummary`) or None."""
        return self.substitution.check

    @property
    def passed_check(self) -> bool | None:
        """Whether the factor model's check does not reject it: the calibration KS test's p-value >= 0.05 (the
        rule :func:`deconf.compare` selects by); None when no check was run."""
        c = self.check
        return None if c is None else bool(c.calibration_pvalue >= 0.05)

    @property
    def latent_dim(self) -> int:
        return int(self.substitution.latent_dim)

    def to_dataset(self) -> Any:
        """The estimates as an :class:`xarray.Dataset` over ``cause`` (and ``bound``, ``latent``); netCDF-safe attrs
        (the model, k, outcome model, level, draws, seed and the check's scalars as ``check_*``)."""
        import xarray as xr

        desc = {
            "naive": "outcome model on the causes alone",
            "naive_se": "standard error of naive",
            "naive_interval": f"{self.level:.0%} interval of naive",
            "deconfounded": "outcome model on the causes and the substitute confounder E[Z | causes]",
            "std_error": "total standard error of deconfounded (outcome model and Z)",
            "outcome_se": "outcome model's standard error at E[Z | causes]",
            "latent_se": "standard error due to the uncertainty of Z (posterior draws, Rubin's between variance)",
            "draws_mean": "mean over posterior draws of Z of the coefficients fitted with each draw (Wang & Blei)",
            "interval": f"{self.level:.0%} interval of deconfounded",
        }
        data = {k: (("cause", "bound") if k.endswith("interval") else ("cause",), getattr(self, k), {"description": d})
                for k, d in desc.items()}
        data["latent_r2"] = ("latent", self.latent_r2,
                             {"description": "R^2 of each latent of E[Z | causes] on the causes"})
        attrs: dict[str, Any] = {
            "model": str(self.substitution.model.kind), "latent_dim": self.latent_dim,
            "outcome_model": self.outcome_model, "scale": self.scale, "level": float(self.level),
            "n_draws": int(self.n_draws),
            "seed": int(self.seed), "n_rows": int(self.substitution.z_values.shape[0]),
        }
        if self.check is not None:
            for key, value in self.check.to_dict().items():
                attrs[f"check_{key}"] = value
            attrs["check_passed"] = int(bool(self.passed_check))
        return xr.Dataset(data, coords={"cause": list(self.cause_names), "bound": ["lower", "upper"],
                                        "latent": np.arange(self.latent_r2.shape[0])}, attrs=attrs)

    def to_frame(self) -> Any:
        """A pandas DataFrame, one row per cause: naive, deconfounded, lower, upper, std_error."""
        import pandas as pd

        return pd.DataFrame(
            {"naive": self.naive, "deconfounded": self.deconfounded, "lower": self.interval[:, 0],
             "upper": self.interval[:, 1], "std_error": self.std_error},
            index=pd.Index(list(self.cause_names), name="cause"),
        )

    def plot(self, ax: Any = None, *, truth: Any = None) -> Any:
        """Naive and deconfounded effects per cause with their intervals (a forest plot); returns the axes.

        Parameters
        ----------
        ax : matplotlib Axes, Figure or None
            Axes to draw into; a Figure (no pyplot: for files) gets one new axes; None makes a pyplot figure.
        truth : array-like of shape (m,), optional
            Known effects (simulations), drawn as crosses.
        """
        m = len(self.cause_names)
        size = (6.5, max(2.5, 0.22 * m + 1.2))
        if ax is None:
            import matplotlib.pyplot as plt

            _, ax = plt.subplots(figsize=size, layout="constrained")
        elif _is_figure(ax):
            fig = ax
            fig.set_size_inches(*size)
            fig.set_layout_engine("constrained")
            ax = fig.add_subplot()
        pos = np.arange(m)[::-1]
        ax.errorbar(self.naive, pos + 0.18, xerr=np.abs(self.naive_interval.T - self.naive), fmt="o", mfc="white",
                    color="0.5", ms=4, lw=1, label="naive (causes only)")
        ax.errorbar(self.deconfounded, pos - 0.18, xerr=np.abs(self.interval.T - self.deconfounded), fmt="o",
                    color="C0", ms=4, lw=1.2, label=f"deconfounded ({self.level:.0%} interval)")
        if truth is not None:
            ax.plot(np.asarray(truth, dtype=float).ravel(), pos, "x", color="C3", ms=6, label="true effect")
        ax.axvline(0.0, color="0.8", lw=0.8, zorder=0)
        ax.set_yticks(pos, list(self.cause_names), fontsize=7 if m > 20 else 9)
        ax.set_ylim(-0.8, m - 0.2)
        ax.set_xlabel(f"effect per unit of the cause ({self.scale})")
        title = f"{self.substitution.model.kind} k={self.latent_dim}"
        if self.check is not None:
            title += (f": check p-value {self.check.pvalue:.2f}, KS p {self.check.calibration_pvalue:.2g}"
                      f" ({'passed' if self.passed_check else 'rejected'})")
        title += f"; max R²(Ẑ | causes) {float(np.max(self.latent_r2)):.3f}"
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=8, loc="best")
        return ax


def _sigmoid(x: np.ndarray) -> np.ndarray:
    from scipy.special import expit

    return expit(x)


def _is_figure(obj: Any) -> bool:
    from matplotlib.figure import FigureBase

    return isinstance(obj, FigureBase)


# ---------------------------------------------------------------------------------------------- inputs
def _cause_matrix(causes: Any, cause_names: Sequence[str] | None) -> tuple[np.ndarray, tuple[str, ...]]:
    """causes (n, m) as float64 (booleans as 0/1) and their names (DataFrame columns, DataArray coords, given, or
    ``cause_0 ...``); shape, dtype and finiteness errors name ``causes``."""
    from deconf.models.validation import as_data, to_numpy

    names = None
    columns = getattr(causes, "columns", None)  # pandas
    if columns is not None:
        names = [str(c) for c in columns]
    dims = getattr(causes, "dims", None)  # xarray
    if names is None and isinstance(dims, tuple) and len(dims) == 2 and dims[1] in getattr(causes, "coords", {}):
        names = [str(c) for c in np.asarray(causes.coords[dims[1]].values)]
    arr = to_numpy(causes, "causes")
    if arr.dtype == bool:
        arr = arr.astype(np.float64)
    try:
        a = as_data(arr, "causes", mask_hint=False).numpy()
    except ValueError as e:
        raise ValueError(str(e).replace("a factor model needs", "the deconfounder needs multiple causes:")) from None
    m = a.shape[1]
    if cause_names is not None:
        if isinstance(cause_names, str) or len(cause_names) != m:
            raise ValueError(f"cause_names must be a sequence of {m} names (one per column of causes); "
                             f"got {cause_names!r}")
        names = [str(c) for c in cause_names]
    if names is None:
        names = [f"cause_{j}" for j in range(m)]
    if len(set(names)) != m:
        twice = sorted({c for c in names if names.count(c) > 1})
        raise ValueError(f"cause names must be distinct; got duplicates {twice}")
    return a, tuple(names)


def _outcome_vector(outcome: Any, n: int, binary: bool) -> np.ndarray:
    """outcome (n,) as float64; ``ValueError`` naming ``outcome`` for a wrong length, NaN/inf, a constant outcome,
    or (``binary``) values other than 0/1."""
    from deconf.models.validation import to_numpy

    y = to_numpy(outcome, "outcome")
    if y.ndim == 2 and y.shape[1] == 1:
        y = y[:, 0]
    if y.ndim != 1:
        raise ValueError(f"outcome must be 1-D of shape (n,) (one value per row of causes); got shape {y.shape}")
    if y.shape[0] != n:
        raise ValueError(f"outcome has {y.shape[0]} values but causes has {n} rows; pass one outcome per row")
    if y.dtype == bool:
        y = y.astype(np.float64)
    if y.dtype.kind not in "fiu":
        raise TypeError(f"outcome must hold real numbers (or booleans); got dtype {y.dtype}")
    y = y.astype(np.float64)
    bad = ~np.isfinite(y)
    if bad.any():
        raise ValueError(f"outcome has {int(bad.sum())} NaN or inf value(s) (first at row {int(np.argmax(bad))}); "
                         "drop those rows from causes and outcome")
    values = np.unique(y)
    if values.size < 2:
        raise ValueError(f"outcome is constant ({values[0]:g}); there is no effect to estimate")
    if binary and not np.isin(values, (0.0, 1.0)).all():
        shown = ", ".join(f"{v:g}" for v in values[:5]) + (", ..." if values.size > 5 else "")
        raise ValueError(f"outcome_model='logistic' needs a binary outcome of 0/1 (or booleans); got {values.size} "
                         f"distinct values ({shown}). Use outcome_model='linear' for a real-valued outcome")
    return y


def _list_names(names: Sequence[str], total: int, limit: int = 8) -> str:
    shown = ", ".join(repr(c) for c in names[:limit])
    more = f" and {len(names) - limit} more" if len(names) > limit else ""
    return f"{shown}{more} ({len(names)} of {total} causes)"


def _standardize(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x - mean) / sd per column, the means and the sds (sd 0 stays 0; the callers reject those columns)."""
    mean = x.mean(0)
    xc = x - mean
    sd = np.sqrt((xc**2).mean(0))
    return xc / np.where(sd > 0, sd, 1.0), mean, sd


def _one_minus_r2(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For standardized columns d (n, q): 1 - R² of each column on the others and an intercept (1 / VIF), and the
    eigen-decomposition (eigenvalues ascending, eigenvectors) of their correlation matrix."""
    c = d.T @ d / d.shape[0]
    lam, vec = np.linalg.eigh((c + c.T) / 2)
    vif = (vec**2 / np.maximum(lam, 1e-300)).sum(1)
    return 1.0 / vif, lam, vec


def _dependent_columns(lam: np.ndarray, vec: np.ndarray, tol: float) -> np.ndarray:
    """Columns taking part in the near-exact linear dependencies (eigenvalues below ``tol``): indices, sorted."""
    small = np.flatnonzero(lam < tol)
    keep = np.zeros(vec.shape[0], dtype=bool)
    for i in small:
        v = np.abs(vec[:, i])
        keep |= v >= 1e-3 * v.max()
    return np.flatnonzero(keep)


def _check_causes(a: np.ndarray, names: tuple[str, ...]) -> None:
    """Refuse constant or collinear causes (the naive effects would not be identified either)."""
    m = a.shape[1]
    scale = np.abs(a).max(0)
    sd = a.std(0)
    constant = [names[j] for j in range(m) if not sd[j] > 1e-12 * max(scale[j], 1e-300)]
    if constant:
        raise CollinearDesignError(f"causes {_list_names(constant, m)} are constant: their effects are not identified; "
                                   "drop them", causes=constant)
    d, _, _ = _standardize(a)
    resid, lam, vec = _one_minus_r2(d)
    if resid.min() < COLLINEAR_TOL:
        involved = [names[j] for j in _dependent_columns(lam, vec, COLLINEAR_TOL)] or [names[int(np.argmin(resid))]]
        raise CollinearDesignError(
            f"the causes are collinear: {_list_names(involved, m)} are (almost) exact linear combinations of each "
            "other "
            f"(smallest 1 - R² {resid.min():.2g}); their effects are not identified: drop or combine them",
            causes=involved)


def _latent_r2(a_std: np.ndarray, z: np.ndarray) -> np.ndarray:
    """R² of each column of z (n, k) regressed on [1, causes] (a_std: standardized causes)."""
    d = np.column_stack([np.ones(a_std.shape[0]), a_std])
    coef, *_ = np.linalg.lstsq(d, z, rcond=None)
    res = z - d @ coef
    var = z.var(0)
    return np.where(var > 0, 1.0 - res.var(0) / np.where(var > 0, var, 1.0), 1.0)


def _check_design(a_std: np.ndarray, z: np.ndarray, names: tuple[str, ...], kind: str) -> np.ndarray:
    """Refuse a collinear [causes, Ẑ]; return the R² of each latent on the causes."""
    m, k = a_std.shape[1], z.shape[1]
    zsd = z.std(0)
    dead = [l for l in range(k) if not zsd[l] > 1e-9 * max(np.abs(z[:, l]).max(), 1e-300)]
    if dead:
        raise CollinearDesignError(
            f"latent dimension(s) {dead} of the substitute confounder are constant (unused factors of the {kind} fit): "
            "the design is collinear with the intercept; use a smaller latent_dim", latents=dead)
    r2 = _latent_r2(a_std, z)
    d = np.column_stack([a_std, _standardize(z)[0]])
    resid, lam, vec = _one_minus_r2(d)
    if resid.min() < COLLINEAR_TOL:
        cols = _dependent_columns(lam, vec, COLLINEAR_TOL)
        latents = [int(c - m) for c in cols if c >= m]
        causes = [names[c] for c in cols if c < m]
        if not latents:  # cannot happen after _check_causes, but name what is dependent
            raise CollinearDesignError(f"the causes are collinear: {_list_names(causes, m)}", causes=causes)
        linear = " (exact PPCA's E[Z | causes] is always affine in the causes)" if kind == "ppca" else ""
        raise CollinearDesignError(
            f"the design [causes, Ẑ] is collinear: Ẑ (latent {', '.join(map(str, latents))}) is a linear function of "
            f"the causes (R² {max(r2[latents]):.8f}){linear}, so the deconfounded effects of "
            f"{_list_names(causes, m)} are not identified (D'Amour 2019). Use a nonlinear factor model whose check "
            "passes (vae, pf, def), or report only the naive effects", causes=causes, latents=latents)
    return r2


# ---------------------------------------------------------------------------------------------- outcome models
class _Fit(NamedTuple):
    coef: np.ndarray  # (q,) without the intercept, in the columns' units
    cov: np.ndarray | None  # (q, q) or None (estimator without standard errors: bootstrap)


def _ols(x: np.ndarray, y: np.ndarray) -> _Fit:
    """Least squares of y on [1, x] with the HC1 sandwich covariance (White 1980), computed on standardized columns."""
    d, _, sd = _standardize(x)
    n, q = d.shape
    dd = np.column_stack([np.ones(n), d])
    # normal equations on standardized columns: well conditioned once the design passed the collinearity check
    bread = np.linalg.inv(dd.T @ dd)
    beta = bread @ (dd.T @ y)
    e = y - dd @ beta
    meat = dd.T @ (dd * (e**2)[:, None])
    cov = bread @ meat @ bread * n / max(n - q - 1, 1)
    return _Fit(beta[1:] / sd, cov[1:, 1:] / np.outer(sd, sd))


def _logistic(x: np.ndarray, y: np.ndarray, *, max_iter: int = 100) -> _Fit:
    """Maximum-likelihood logistic regression of y on [1, x] (Newton with step halving) and its sandwich covariance.

    ``ValueError`` when the outcome is (quasi-)separated: then the MLE does not exist.
    """
    from scipy.special import expit

    d, _, sd = _standardize(x)
    n, q = d.shape
    dd = np.column_stack([np.ones(n), d])
    beta = np.zeros(q + 1)
    ybar = y.mean()
    beta[0] = np.log(ybar / (1 - ybar))

    def loglik(b: np.ndarray) -> float:
        eta = dd @ b
        return float(np.sum(y * eta - np.logaddexp(0.0, eta)))

    ll = loglik(beta)
    converged = False
    for _ in range(max_iter):
        eta = dd @ beta
        p = expit(eta)
        w = p * (1 - p)
        hess = dd.T @ (dd * w[:, None])
        grad = dd.T @ (y - p)
        try:
            step = np.linalg.solve(hess, grad)
        except np.linalg.LinAlgError:
            step = np.linalg.lstsq(hess, grad, rcond=None)[0]
        t = 1.0
        while True:
            new = beta + t * step
            new_ll = loglik(new)
            if new_ll >= ll - 1e-12 * abs(ll) or t < 1e-8:
                break
            t /= 2
        beta, ll_old, ll = new, ll, new_ll
        if np.max(np.abs(t * step)) < 1e-9 * (1 + np.max(np.abs(beta))) or abs(ll - ll_old) < 1e-13 * (1 + abs(ll)):
            converged = True
            break
    eta = dd @ beta
    p = expit(eta)
    hess = dd.T @ (dd * (p * (1 - p))[:, None])
    # (quasi-)separation: the likelihood keeps rising along a direction in which every row is fitted with
    # probability 0 or 1, so Newton does not settle, or the information along it vanishes
    info = np.linalg.eigvalsh(hess / n)[0]
    if not converged or not info > _SEPARATION_INFO:
        raise _SeparatedOutcomeError(
            "the binary outcome is (almost) perfectly separated by the columns of the outcome model (smallest "
            f"information per row {info:.2g}; fitted log-odds reach {np.max(np.abs(eta)):.3g}): the logistic "
            "maximum-likelihood effects do not exist",
            "use fewer causes or a penalized model, e.g. outcome_model=sklearn.linear_model.LogisticRegression(C=1.0)")
    hinv = np.linalg.inv(hess)
    meat = dd.T @ (dd * ((y - p) ** 2)[:, None])
    cov = hinv @ meat @ hinv * n / max(n - q - 1, 1)
    return _Fit(beta[1:] / sd, cov[1:, 1:] / np.outer(sd, sd))


class _Outcome:
    """One outcome model: ``fit(x, y) -> _Fit`` and its name; estimators without standard errors are bootstrapped."""

    def __init__(self, spec: Any) -> None:
        self.spec = spec
        if isinstance(spec, str):
            if spec not in OUTCOME_MODELS:
                raise ValueError(f"outcome_model must be one of {OUTCOME_MODELS} or a scikit-learn estimator with "
                                 f"coef_; got {spec!r}")
            self.name, self.binary = spec, spec == "logistic"
            return
        if not (hasattr(spec, "fit") and hasattr(spec, "get_params")):
            raise ValueError(f"outcome_model must be one of {OUTCOME_MODELS} or a scikit-learn estimator with coef_ "
                             f"(e.g. LinearRegression(), LogisticRegression()); got {spec!r}")
        from sklearn.base import is_classifier

        self.name, self.binary = repr(spec), is_classifier(spec)

    def fit(self, x: np.ndarray, y: np.ndarray) -> _Fit:
        if self.spec == "linear":
            return _ols(x, y)
        if self.spec == "logistic":
            return _logistic(x, y)
        from sklearn.base import clone

        est = clone(self.spec).fit(x, y.astype(int) if self.binary else y)
        coef = getattr(est, "coef_", None)
        if coef is None:
            raise ValueError(f"outcome_model {self.name} has no coef_ after fitting; use a linear estimator such as "
                             "LinearRegression, Ridge or LogisticRegression")
        coef = np.asarray(coef, dtype=np.float64)
        if coef.size != x.shape[1]:
            raise ValueError(f"outcome_model {self.name} has coef_ of shape {coef.shape}; one coefficient per column "
                             f"({x.shape[1]}) is needed (a single outcome; binary for classifiers)")
        return _Fit(coef.ravel(), None)


def _bootstrap_cov(outcome: _Outcome, x: np.ndarray, y: np.ndarray, n_boot: int,
                   rng: np.random.Generator) -> np.ndarray:
    """Covariance of the coefficients over ``n_boot`` row resamples (x held as given)."""
    n = x.shape[0]
    coefs = []
    for _ in range(n_boot):
        rows = rng.integers(0, n, n)
        if outcome.binary and np.unique(y[rows]).size < 2:
            continue
        coefs.append(outcome.fit(x[rows], y[rows]).coef)
    if len(coefs) < 2:
        raise ValueError("the bootstrap of the outcome model failed: resamples held a single outcome class")
    return np.atleast_2d(np.cov(np.asarray(coefs), rowvar=False))


# ---------------------------------------------------------------------------------------------- the estimator
def estimate_effects(
    causes: Any,
    outcome: Any,
    *,
    model: Any = "ppca",
    latent_dim: int | None = None,
    substitution: Any = None,
    outcome_model: Any = "linear",
    n_draws: int = 50,
    level: float = 0.95,
    standardize: bool = False,
    check: bool = True,
    latent_dims: Sequence[int] = (1, 2, 3),
    cause_names: Sequence[str] | None = None,
    n_bootstrap: int = 200,
    model_kwargs: dict[str, Any] | None = None,
    seed: int = 0,
) -> EffectEstimates:
    """Estimate the causal effects of m causes on an outcome with the deconfounder.

    Fits a factor model to the causes (or takes ``substitution``), then an outcome model of y on the causes alone
    (naive) and on the causes and Ẑ = E[Z | causes] (deconfounded).

    Parameters
    ----------
    causes : array-like of shape (n, m)
        The causes (numpy, torch, pandas DataFrame, xarray DataArray; booleans as 0/1), m >= 2.
    outcome : array-like of shape (n,)
        The outcome: real-valued for "linear", 0/1 (or booleans) for "logistic" and classifiers.
    model : str or FactorModel
        Static factor model for the causes: "ppca", "vae", "pf", "def" or an instance (see
        :func:`deconf.substitute`; an instance is refitted with ``latent_dim``, or with the k that ``deconf.compare``
        chooses when ``latent_dim`` is None). Ignored when ``substitution`` is given.
    latent_dim : int, optional
        k. None: chosen among ``latent_dims`` by :func:`deconf.compare`'s rule (calibration not rejected, then the
        smallest k within one standard error of the best held-out log-likelihood); the table is kept as
        ``selection``.
    substitution : deconf.Substitution, optional
        A fitted static substitution with one row per row of causes (fitted on the causes or on a transform of
        them, e.g. ``np.log1p(causes)``); its z is Ẑ and its model gives the posterior draws.
    outcome_model : {"linear", "logistic"} or scikit-learn estimator
        "linear": least squares, HC1 sandwich standard errors. "logistic": maximum likelihood (binary outcome),
        sandwich standard errors. An estimator with ``coef_`` after ``fit`` (regressor, or binary classifier):
        fitted on the raw columns [causes, Ẑ] (mind that a penalty depends on their scales), standard errors by
        a bootstrap of ``n_bootstrap`` row resamples.
    n_draws : int
        s, posterior draws of Z for ``latent_se`` (0 leaves the uncertainty of Z out).
    level : float
        Coverage of the intervals, in (0, 1).
    standardize : bool
        Fit the factor model on standardized causes (:func:`deconf.substitute`); the effects stay in the causes'
        own units.
    check : bool
        Run the factor model's held-out predictive check (shown in ``check``; not run when ``substitution`` is
        given: its own check is kept).
    latent_dims : sequence of int
        Candidates for k when ``latent_dim`` is None (those >= m are dropped).
    cause_names : sequence of str, optional
        Names of the causes (default: DataFrame columns, DataArray coordinates, or ``cause_0, cause_1, ...``).
    n_bootstrap : int
        Bootstrap resamples for an estimator without standard errors.
    model_kwargs : dict, optional
        Hyperparameters of the named factor model (e.g. ``{"max_steps": 2000}``).
    seed : int
        Seed of the factor model's fit and check, the posterior draws and the bootstrap: the same seed gives the
        same numbers.

    Returns
    -------
    EffectEstimates
        ``naive`` (m,), ``deconfounded`` (m,), ``interval`` (m, 2), the standard errors, ``substitution`` (with its
        ``check``), ``to_dataset()``, ``to_frame()`` and ``plot()``.

    Raises
    ------
    CollinearDesignError
        (a ``ValueError``) When the causes are constant or collinear, or [causes, Ẑ] is: the error names the causes
        whose effects are not identified. Exact PPCA always ends here: its E[Z | causes] is affine in the causes.
    ValueError, TypeError
        For bad causes (NaN/inf, not 2-D, fewer rows than coefficients), an outcome that does not fit the outcome
        model (wrong length, NaN, not binary for "logistic"), a separated binary outcome, or bad options.

    Notes
    -----
    **Estimator.** The deconfounded effects are the outcome model's coefficients of the causes in the regression
    of y on [causes, Ẑ] with the posterior *mean* Ẑ = E[Z | causes]. When the factor model is right and the
    outcome is linear in Z, E[y | A] = A b + E[Z | A] g, so this regression is unbiased whenever [A, Ẑ] is not
    collinear: Z - Ẑ is mean-independent of A and only adds noise (the identification argument of Wang & Blei 2019,
    section 3, and of their rejoinder). Wang & Blei fit the outcome model to posterior *draws* of Z and average;
    a draw is Ẑ plus noise independent of y given A, an error in a covariate, which attenuates Ẑ's coefficient and
    moves the causes' coefficients toward the naive ones, the more so the closer Ẑ is to linear in A (in the
    simulation study ``draws_mean`` has a larger error than ``deconfounded``). The draws are therefore used only
    for the interval: ``latent_se**2 = (1 + 1/s) B``, Rubin's between-draw variance of the per-draw coefficients,
    is added to the outcome model's own variance at Ẑ (sandwich, robust to the heteroscedastic residual that
    Z - Ẑ leaves, or bootstrap). The fit of the factor model itself is not repeated (a bootstrap of the SVI
    models would cost a refit per resample); its error is one reason the simulation's coverage is measured, not
    assumed.

    **Assumptions.** (1) No single-cause confounders: a confounder of one cause and the outcome leaves no trace in
    the other causes, so no factor model of the causes recovers it and that cause's effect stays biased (Wang &
    Blei's own assumption; tested). (2) The factor model fits the causes: check ``passed_check`` (Wang & Blei
    2019, section 3.2). (3) A non-degenerate design: Ẑ must not be a linear function of the causes. Exact PPCA's
    posterior mean is affine in A, so its design is always collinear (D'Amour 2019's counterexample, where the
    causes are linear-Gaussian and no method can identify the effects) and it is refused; with a nonlinear factor
    model the effects are identified by Ẑ's nonlinear part alone (``latent_r2`` near 1: wide intervals and a
    strong reliance on the factor model's form; Ogburn et al. 2019). (4) The outcome model's form: linear in the
    causes and Ẑ (on the log-odds scale for "logistic", where the left-out Z - Ẑ also attenuates the effects
    slightly).

    References
    ----------
    Wang, Y. & Blei, D. M. (2019). The blessings of multiple causes. JASA 114(528), section 3; and their rejoinder
    to the discussion, JASA 114(528), 1597-1601.
    D'Amour, A. (2019). On multi-cause approaches to causal inference with unobserved counfounding: two cautionary
    failure cases and a promising alternative. AISTATS.
    Ogburn, E. L., Shpitser, I. & Tchetgen Tchetgen, E. J. (2019). Comment on "Blessings of multiple causes".
    JASA 114(528), 1611-1615.
    Rubin, D. B. (1987). Multiple Imputation for Nonresponse in Surveys. Wiley.
    White, H. (1980). A heteroskedasticity-consistent covariance matrix estimator. Econometrica 48(4), 817-838.

    Examples
    --------
    Six binomial causes driven by one confounder (:func:`simulate_effects`), Ẑ from a small VAE:

    >>> import deconf
    >>> from deconf.effects import CollinearDesignError, simulate_effects
    >>> sim = simulate_effects(300, 6, 1, seed=0)
    >>> res = deconf.estimate_effects(sim.causes, sim.outcome, model="vae", latent_dim=1, check=False, n_draws=5,
    ...                               model_kwargs={"max_steps": 200}, seed=0)
    >>> res.naive.shape, res.deconfounded.shape, res.interval.shape, res.cause_names[:2], res.scale
    ((6,), (6,), (6, 2), ('cause_0', 'cause_1'), 'outcome')
    >>> bool(((res.interval[:, 0] < res.deconfounded) & (res.deconfounded < res.interval[:, 1])).all())
    True

    Exact PPCA's Ẑ is affine in the causes, so that design is refused rather than answered:

    >>> try:
    ...     deconf.estimate_effects(sim.causes, sim.outcome, model="ppca", latent_dim=1, check=False)
    ... except CollinearDesignError as err:
    ...     print(len(err.causes), err.latents)
    6 (0,)
    """
    from deconf.models.validation import check_seed

    seed = check_seed(seed)
    if isinstance(n_draws, bool) or not isinstance(n_draws, (int, np.integer)) or n_draws < 0 or n_draws == 1:
        raise ValueError(f"n_draws must be 0 (no draws) or an integer >= 2; got {n_draws!r}")
    if isinstance(n_bootstrap, bool) or not isinstance(n_bootstrap, (int, np.integer)) or n_bootstrap < 2:
        raise ValueError(f"n_bootstrap must be an integer >= 2; got {n_bootstrap!r}")
    if not (isinstance(level, (float, int)) and not isinstance(level, bool) and 0 < level < 1):
        raise ValueError(f"level must be a number in (0, 1), e.g. 0.95; got {level!r}")
    out = _Outcome(outcome_model)
    a, names = _cause_matrix(causes, cause_names)
    n, m = a.shape
    if n < m + 3:
        raise ValueError(f"causes has {n} rows for {m} causes; the deconfounded outcome model has at least m + 2 = "
                         f"{m + 2} coefficients, so at least {m + 3} rows are needed (far more for useful intervals)")
    y = _outcome_vector(outcome, n, out.binary)
    _check_causes(a, names)

    # the naive fit first: a separated (or otherwise unusable) outcome is refused before any factor-model fit, and
    # adding Ẑ's columns to a separated design leaves it separated
    naive_fit = out.fit(a, y)
    selection, fitted_here = None, substitution is None
    if substitution is None:
        substitution, selection = _fit_substitution(a, model, latent_dim, latent_dims, standardize,
                                                    model_kwargs or {}, seed)
    else:
        substitution = _given_substitution(substitution, n, latent_dim)
    z = np.asarray(substitution.z_values, dtype=np.float64)
    k = z.shape[1]
    if n < m + k + 2:
        raise ValueError(f"causes has {n} rows; the deconfounded outcome model has m + k + 1 = {m + k + 1} "
                         f"coefficients, so at least {m + k + 2} rows are needed")
    if not np.isfinite(z).all():
        raise ValueError("the substitution's z holds NaN or inf; refit it (e.g. with standardize=True)")
    a_std = _standardize(a)[0]
    r2 = _check_design(a_std, z, names, substitution.model.kind)
    if float(r2.max()) > NEAR_COLLINEAR_R2:
        warnings.warn(f"Ẑ is almost a linear function of the causes (largest R² of a latent {float(r2.max()):.4f} > "
                      f"{NEAR_COLLINEAR_R2}): the deconfounded effects rest on its small nonlinear part; expect wide "
                      "intervals and check the factor model (latent_r2)", NearCollinearWarning, stacklevel=2)
    if fitted_here and check:  # after the design is known to be identified: a refused design costs no check
        from deconf.checks import predictive_check

        substitution.check = predictive_check(substitution.model, _fit_rows(substitution), seed=seed)

    rng = np.random.default_rng(seed)
    deconf_fit = out.fit(np.column_stack([a, z]), y)
    naive_cov = naive_fit.cov if naive_fit.cov is not None else _bootstrap_cov(out, a, y, n_bootstrap, rng)
    deconf_cov = deconf_fit.cov if deconf_fit.cov is not None else _bootstrap_cov(
        out, np.column_stack([a, z]), y, n_bootstrap, rng)
    outcome_se = np.sqrt(np.maximum(np.diag(deconf_cov)[:m], 0.0))
    naive_se = np.sqrt(np.maximum(np.diag(naive_cov)[:m], 0.0))

    latent_var = np.zeros(m)
    draws_mean = np.full(m, np.nan)
    if n_draws:
        draws = substitution.model.sample_latent(_fit_rows(substitution), int(n_draws), seed=seed)  # (s, n, k)
        coefs = np.array([out.fit(np.column_stack([a, d]), y).coef[:m] for d in draws])
        draws_mean = coefs.mean(0)
        latent_var = (1 + 1 / n_draws) * coefs.var(0, ddof=1)

    q = statistics.NormalDist().inv_cdf(0.5 + level / 2)
    beta = deconf_fit.coef[:m]
    se = np.sqrt(outcome_se**2 + latent_var)
    naive = naive_fit.coef[:m]
    return EffectEstimates(
        naive=naive, deconfounded=beta, interval=np.column_stack([beta - q * se, beta + q * se]), std_error=se,
        outcome_se=outcome_se, latent_se=np.sqrt(latent_var), draws_mean=draws_mean, naive_se=naive_se,
        naive_interval=np.column_stack([naive - q * naive_se, naive + q * naive_se]), latent_r2=r2,
        cause_names=names, substitution=substitution, outcome_model=out.name,
        scale="log-odds" if out.binary else "outcome", level=float(level),
        n_draws=int(n_draws), seed=seed, selection=selection,
    )


def _fit_substitution(a: np.ndarray, model: Any, latent_dim: int | None, latent_dims: Sequence[int],
                      standardize: bool, model_kwargs: dict[str, Any], seed: int) -> tuple[Any, Any]:
    """deconf.substitute on the causes (unchecked: the caller checks once the design is known to be identified),
    with k chosen by deconf.compare when ``latent_dim`` is None."""
    from deconf.models import MODELS, FactorModel
    from deconf._substitute import Standardization, substitute

    kind = model.kind if isinstance(model, FactorModel) else model
    if not isinstance(kind, str) or kind not in MODELS:
        raise ValueError(f"model must be one of 'ppca', 'vae', 'pf', 'def' or a FactorModel instance; got {model!r}")
    if MODELS[kind].sequential:
        raise ValueError(f"model {kind!r} is a sequence model; the effects need a static factor model of the causes "
                         "(ppca, vae, pf, def)")
    selection = None
    if latent_dim is None:
        from deconf.checks import compare

        cands = [int(c) for c in latent_dims if 1 <= int(c) < a.shape[1]]
        if not cands:
            raise ValueError(f"latent_dims {list(latent_dims)} has no k with 1 <= k < m = {a.shape[1]}")
        x = Standardization.fit(a).apply(a, "causes") if standardize else a
        selection = compare(x, models=[model], latent_dims=cands, seed=seed,
                            model_kwargs={kind: model_kwargs} if model_kwargs else None)
        latent_dim = int(selection.attrs["chosen_latent_dim"])
    if isinstance(model, FactorModel):
        if model_kwargs:
            raise TypeError("model_kwargs are only used with a model name; configure the instance instead")
        model = type(model)(**{**model.get_params(), "latent_dim": latent_dim})
        return substitute(a, model=model, standardize=standardize, check=False, seed=seed), selection
    return substitute(a, model=model, latent_dim=latent_dim, standardize=standardize, check=False, seed=seed,
                      **model_kwargs), selection


def _fit_rows(sub: Any) -> np.ndarray:
    """The rows the substitution's model was fitted on (standardized when it was)."""
    return sub.obs if sub.standardization is None else sub.standardization.apply(sub.obs)


def _given_substitution(sub: Any, n: int, latent_dim: int | None) -> Any:
    from deconf._substitute import Substitution

    if not isinstance(sub, Substitution):
        raise TypeError("substitution must be a deconf.Substitution (from deconf.substitute); "
                        f"got {type(sub).__name__}")
    if sub.sequential:
        raise ValueError("substitution comes from a sequence model; the effects need a static factor model")
    if sub.z_values.shape[0] != n:
        raise ValueError(f"substitution has {sub.z_values.shape[0]} rows but causes has {n}; fit it on these rows")
    if latent_dim is not None and latent_dim != sub.latent_dim:
        raise ValueError(f"latent_dim={latent_dim} conflicts with the substitution's k={sub.latent_dim}; "
                         "omit latent_dim")
    return sub


# ---------------------------------------------------------------------------------------------- simulation
class EffectSimulation(NamedTuple):
    """Data with known causal effects (:func:`simulate_effects`).

    Attributes
    ----------
    causes : ndarray (n, m)
    outcome : ndarray (n,)
        Real-valued ("linear") or 0/1 ("binary").
    confounder : ndarray (n, k)
        The true multi-cause confounder Z (the oracle's covariate).
    effects : ndarray (m,)
        The true effects b (per unit of each cause; log-odds for a binary outcome).
    params : dict of str to ndarray
        ``"loadings"`` (k, m), ``"intercepts"`` (m,), ``"confounding"`` (k,) the effects of Z on the outcome, and
        ``"single_cause"`` (n,) the single-cause confounder U (zeros without one).
    """

    causes: np.ndarray
    outcome: np.ndarray
    confounder: np.ndarray
    effects: np.ndarray
    params: dict[str, np.ndarray]


def simulate_effects(
    n: int = 5000,
    m: int = 50,
    k: int = 2,
    *,
    causes: str = "binomial",
    outcome: str = "linear",
    loading_scale: float = 1.0,
    confounding: float = 1.0,
    effect_scale: float = 0.25,
    noise: float = 1.0,
    single_cause: float = 0.0,
    seed: int = 0,
) -> EffectSimulation:
    """Draw causes, an outcome and known effects from a multi-cause confounding model.

    ``Z_i ~ N(0, I_k)`` drives the m causes through ``eta_ij = c_j + Z_i . w_j`` (loadings ``w_kj ~ N(0,
    loading_scale^2)``, intercepts ``c_j ~ N(0, 0.5^2)``):

    - ``causes="binomial"``: ``A_ij ~ Binomial(2, sigmoid(eta_ij))`` (genotypes through a logit link, as in Wang &
      Blei's GWAS simulations; nonlinear in Z: the identified setting);
    - ``causes="counts"``: ``A_ij ~ Poisson(exp(eta_ij))`` (a log link);
    - ``causes="binary"``: ``A_ij ~ Bernoulli(sigmoid(eta_ij))`` (a logit link, as in Wang & Blei's GWAS);
    - ``causes="gaussian"``: ``A_ij = eta_ij + N(0, 1)`` (linear-Gaussian: D'Amour 2019's counterexample, where
      E[Z | A] is linear in A and the effects are not identified).

    The outcome is ``f_i = A_i . b + Z_i . g + s U_i`` with effects ``b_j ~ N(0, effect_scale^2)`` and
    ``g = confounding * (+-1)`` (random signs); ``outcome="linear"``: ``y_i = f_i + N(0, noise^2)``;
    ``outcome="binary"``: ``y_i ~ Bernoulli(sigmoid(f_i - mean(f)))``. With ``single_cause = s > 0`` a
    confounder ``U_i ~ N(0, 1)`` also enters cause 0 alone (``eta_i0 += s U_i``, or ``A_i0 += s U_i`` for
    Gaussian causes): no factor model of the causes can recover it.

    Parameters
    ----------
    n, m, k : int
        Rows, causes and confounder dimensions (k < m).
    causes : {"binomial", "counts", "binary", "gaussian"}
    outcome : {"linear", "binary"}
    loading_scale, confounding, effect_scale, noise, single_cause : float
        As above.
    seed : int
        The causes, Z and the effects come from one stream and the outcome's noise from another, so the same seed
        with ``outcome="linear"`` and ``"binary"`` gives the same causes (one factor fit serves both).

    Returns
    -------
    EffectSimulation
        ``causes`` (n, m), ``outcome`` (n,), ``confounder`` (n, k), ``effects`` (m,), ``params``.

    References
    ----------
    Wang, Y. & Blei, D. M. (2019). The blessings of multiple causes. JASA 114(528), section 4 (simulations).
    Zhang, L. et al. (2019). The medical deconfounder. Machine Learning for Healthcare.
    D'Amour, A. (2019). On multi-cause approaches to causal inference with unobserved counfounding. AISTATS.
    """
    from deconf.models.validation import check_seed

    seed = check_seed(seed)
    for name, v in (("n", n), ("m", m), ("k", k)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be a positive integer; got {v!r}")
    if not 1 <= k < m:
        raise ValueError(f"k must satisfy 1 <= k < m; got k={k}, m={m}")
    if causes not in CAUSE_KINDS:
        raise ValueError(f"causes must be one of {CAUSE_KINDS}; got {causes!r}")
    if outcome not in ("linear", "binary"):
        raise ValueError(f"outcome must be 'linear' or 'binary'; got {outcome!r}")
    for name, v in (("loading_scale", loading_scale), ("confounding", confounding), ("effect_scale", effect_scale),
                    ("noise", noise), ("single_cause", single_cause)):
        if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be a non-negative number; got {v!r}")
    design_ss, outcome_ss = np.random.SeedSequence(seed).spawn(2)
    rng = np.random.default_rng(design_ss)
    z = rng.standard_normal((n, k))
    w = rng.standard_normal((k, m)) * loading_scale
    c = rng.standard_normal(m) * 0.5
    u = rng.standard_normal(n) if single_cause > 0 else np.zeros(n)
    eta = c + z @ w
    eta[:, 0] += single_cause * u
    if causes == "binomial":
        a = rng.binomial(2, _sigmoid(eta)).astype(np.float64)
    elif causes == "counts":
        a = rng.poisson(np.exp(eta)).astype(np.float64)
    elif causes == "binary":
        a = (rng.random((n, m)) < _sigmoid(eta)).astype(np.float64)
    else:
        a = eta + rng.standard_normal((n, m))
    b = rng.standard_normal(m) * effect_scale
    g = confounding * rng.choice([-1.0, 1.0], size=k)
    f = a @ b + z @ g + single_cause * u
    orng = np.random.default_rng(outcome_ss)
    if outcome == "linear":
        y = f + noise * orng.standard_normal(n)
    else:
        y = (orng.random(n) < _sigmoid(f - f.mean())).astype(np.float64)
    return EffectSimulation(a, y, z, b, {"loadings": w, "intercepts": c, "confounding": g, "single_cause": u})


# ---------------------------------------------------------------------------------------------- simulation study
#: the settings of :func:`simulation_study`: keyword arguments of :func:`simulate_effects`
STUDY_SETTINGS: dict[str, dict[str, Any]] = {
    "identified": {"causes": "binomial"},
    "counterexample": {"causes": "gaussian"},
    "single_cause": {"causes": "binomial", "single_cause": 1.0},
}

#: the outcome kinds of the study and the outcome model each is estimated with
STUDY_OUTCOMES = {"linear": "linear", "binary": "logistic"}


def exact_posterior_mean(sim: EffectSimulation, causes: str, *, grid: int = 61) -> np.ndarray:
    """E[Z | causes] under the true factor model of :func:`simulate_effects` (its loadings and intercepts): what an
    exactly right factor model would give, (n, k).

    Gaussian causes: the closed form (linear in the causes); binomial or binary causes: quadrature on a ``grid``^k
    grid over [-5, 5]^k (k <= 2); counts: ``ValueError``. A single-cause confounder is ignored (as a factor model
    of the causes would).
    """
    w, c = sim.params["loadings"], sim.params["intercepts"]
    k = w.shape[0]
    a = sim.causes
    if causes == "gaussian":
        prec = np.eye(k) + w @ w.T
        return np.linalg.solve(prec, w @ (a - c).T).T
    if causes not in ("binomial", "binary") or k > 2:
        raise ValueError("exact_posterior_mean needs binomial or binary causes with k <= 2, or Gaussian causes")
    trials = 2.0 if causes == "binomial" else 1.0
    g = np.linspace(-5, 5, grid)
    nodes = np.stack(np.meshgrid(*([g] * k), indexing="ij"), -1).reshape(-1, k)
    eta = nodes @ w + c  # (q, m)
    log_p, log_q = -np.logaddexp(0.0, -eta), -np.logaddexp(0.0, eta)
    prior = -0.5 * (nodes**2).sum(1)
    out = np.empty((a.shape[0], k))
    for rows in np.array_split(np.arange(a.shape[0]), max(1, a.shape[0] // 1000)):
        ll = a[rows] @ log_p.T + (trials - a[rows]) @ log_q.T + prior
        ll -= ll.max(1, keepdims=True)
        wts = np.exp(ll)
        out[rows] = (wts @ nodes) / wts.sum(1, keepdims=True)
    return out


def simulation_study(
    settings: Sequence[str] = ("identified", "counterexample"),
    *,
    n_datasets: int = 20,
    n: int = 5000,
    m: int = 50,
    k: int = 2,
    datasets: Sequence[int] | None = None,
    substitutes: Sequence[str] = ("vae", "ppca"),
    model_kwargs: dict[str, dict[str, Any]] | None = None,
    n_checked: int | None = None,
    n_draws: int = 50,
    seed: int = 0,
    progress: bool = False,
) -> Any:
    """Estimate effects on simulated datasets with known truth and score every method.

    For each setting of :data:`STUDY_SETTINGS` and dataset d (``simulate_effects(..., seed=seed + d)``; the linear
    and the binary outcome share the causes), every method estimates the m effects: ``naive`` (causes only),
    ``oracle`` (the true Z as covariate), ``exact`` (Ẑ = E[Z | causes] under the true factor model,
    :func:`exact_posterior_mean`), each of ``substitutes`` (:func:`estimate_effects` with that factor model, k
    given) and ``<model> draws`` (its ``draws_mean``, Wang & Blei's average over posterior draws).

    Parameters
    ----------
    settings : sequence of str
        Keys of :data:`STUDY_SETTINGS`.
    n_datasets, n, m, k : int
        Datasets per setting and their size.
    datasets : sequence of int, optional
        Which datasets to run (their indices d; default ``range(n_datasets)``), so a study can be split into jobs.
    substitutes : sequence of str
        Factor models fitted to the causes of each dataset.
    model_kwargs : dict, optional
        Hyperparameters per factor model, e.g. ``{"vae": {"max_steps": 1000}}``.
    n_checked : int, optional
        Run the predictive check of the substitutes on the datasets d < ``n_checked`` (default: all; 0: none). A
        design refused as collinear is not checked.
    n_draws : int
        Posterior draws of Z per estimate.
    seed : int
        Seed of the first dataset (and of every fit).
    progress : bool
        Print one line per dataset.

    Returns
    -------
    xarray.Dataset
        Over ``setting``, ``outcome`` ("linear", "binary"), ``estimator`` and ``dataset``: ``rmse`` (over the m
        causes), ``coverage`` (fraction of the causes whose true effect is in the 95% interval; NaN without an
        interval), ``refused`` (1 when the design was refused as collinear), ``rmse_other`` (causes 1 .. m-1),
        ``cause0_error``, ``cause0_z`` (in standard errors) and ``cause0_covered`` (cause 0 is the single-cause
        confounder's), ``max_latent_r2``; over ``setting``, ``estimator`` and ``dataset``: ``check_pvalue``,
        ``check_calibration_pvalue``, ``fit_seconds``.
        :func:`study_table` turns it into a markdown table.

    References
    ----------
    Wang, Y. & Blei, D. M. (2019). The blessings of multiple causes. JASA 114(528), sections 3-4.
    D'Amour, A. (2019). On multi-cause approaches to causal inference with unobserved counfounding. AISTATS.
    """
    import time

    import xarray as xr

    from deconf.models.validation import check_seed
    from deconf._substitute import substitute

    seed = check_seed(seed)
    unknown = [s for s in settings if s not in STUDY_SETTINGS]
    if unknown:
        raise ValueError(f"settings {unknown} are unknown; known: {sorted(STUDY_SETTINGS)}")
    subs = list(substitutes)
    methods = ["naive", "oracle", "exact"] + subs + [f"{s} draws" for s in subs]
    outcomes = list(STUDY_OUTCOMES)
    index = list(range(n_datasets)) if datasets is None else [int(d) for d in datasets]
    shape = (len(settings), len(outcomes), len(methods), len(index))
    metric = {v: np.full(shape, np.nan) for v in ("rmse", "coverage", "refused", "rmse_other", "cause0_error",
                                                  "cause0_z", "cause0_covered", "max_latent_r2")}
    fit_shape = (len(settings), len(methods), len(index))
    fits = {v: np.full(fit_shape, np.nan) for v in ("check_pvalue", "check_calibration_pvalue", "fit_seconds")}
    checked = max(index) + 1 if n_checked is None else int(n_checked)
    kwargs = model_kwargs or {}

    def score(i: int, o: int, method: str, d: int, est: np.ndarray, lo: Any, hi: Any, se: Any, truth: np.ndarray,
              r2: float = np.nan) -> None:
        j = methods.index(method)
        metric["rmse"][i, o, j, d] = float(np.sqrt(np.mean((est - truth) ** 2)))
        metric["refused"][i, o, j, d] = 0.0
        metric["max_latent_r2"][i, o, j, d] = r2
        metric["rmse_other"][i, o, j, d] = float(np.sqrt(np.mean((est[1:] - truth[1:]) ** 2)))
        metric["cause0_error"][i, o, j, d] = float(est[0] - truth[0])
        if lo is not None:
            inside = (lo <= truth) & (truth <= hi)
            metric["coverage"][i, o, j, d] = float(np.mean(inside))
            metric["cause0_z"][i, o, j, d] = float((est[0] - truth[0]) / se[0])
            metric["cause0_covered"][i, o, j, d] = float(inside[0])

    q = statistics.NormalDist().inv_cdf(0.975)
    for i, setting in enumerate(settings):
        spec = STUDY_SETTINGS[setting]
        for d, data_index in enumerate(index):
            t0 = time.perf_counter()
            sims = {o: simulate_effects(n, m, k, outcome=o, seed=seed + data_index, **spec) for o in outcomes}
            a = sims["linear"].causes
            exact = exact_posterior_mean(sims["linear"], spec["causes"])
            fitted = {}
            for s in subs:
                t = time.perf_counter()
                fitted[s] = substitute(a, model=s, latent_dim=k, check=False, seed=seed + data_index,
                                       **kwargs.get(s, {}))
                fits["fit_seconds"][i, methods.index(s), d] = time.perf_counter() - t
            for o, (outcome, kind) in enumerate(STUDY_OUTCOMES.items()):
                sim = sims[outcome]
                fit = _Outcome(kind).fit
                for method, cols in (("naive", a), ("oracle", np.column_stack([a, sim.confounder]))):
                    f = fit(cols, sim.outcome)
                    se = np.sqrt(np.diag(f.cov)[:m])
                    score(i, o, method, d, f.coef[:m], f.coef[:m] - q * se, f.coef[:m] + q * se, se, sim.effects)
                try:
                    a_std = _standardize(a)[0]
                    r2 = float(_check_design(a_std, exact, tuple(f"cause_{j}" for j in range(m)), "exact").max())
                    f = fit(np.column_stack([a, exact]), sim.outcome)
                    se = np.sqrt(np.diag(f.cov)[:m])
                    score(i, o, "exact", d, f.coef[:m], f.coef[:m] - q * se, f.coef[:m] + q * se, se, sim.effects, r2)
                except CollinearDesignError:
                    metric["refused"][i, o, methods.index("exact"), d] = 1.0
                for s in subs:
                    j = methods.index(s)
                    try:
                        with warnings.catch_warnings():  # the study records max_latent_r2 itself
                            warnings.simplefilter("ignore", NearCollinearWarning)
                            r = estimate_effects(a, sim.outcome, substitution=fitted[s], outcome_model=kind,
                                                 n_draws=n_draws, seed=seed + data_index)
                    except CollinearDesignError:
                        metric["refused"][i, o, j, d] = metric["refused"][i, o, methods.index(f"{s} draws"), d] = 1.0
                        continue
                    r2 = float(r.latent_r2.max())
                    score(i, o, s, d, r.deconfounded, r.interval[:, 0], r.interval[:, 1], r.std_error, sim.effects, r2)
                    if n_draws:
                        score(i, o, f"{s} draws", d, r.draws_mean, None, None, None, sim.effects, r2)
            if data_index < checked:
                from deconf.checks import predictive_check

                for s in subs:
                    j = methods.index(s)
                    if metric["refused"][i, 0, j, d] == 1.0:
                        continue
                    c = predictive_check(fitted[s].model, a, seed=seed + data_index).summary()
                    fits["check_pvalue"][i, j, d] = c.pvalue
                    fits["check_calibration_pvalue"][i, j, d] = c.calibration_pvalue
            if progress:
                row = ", ".join(f"{meth} {metric['rmse'][i, 0, methods.index(meth), d]:.4f}" for meth in methods)
                print(f"{setting} dataset {data_index}: linear-outcome RMSE {row} ({time.perf_counter() - t0:.0f} s)",
                      flush=True)

    dims = ("setting", "outcome", "estimator", "dataset")
    desc = {
        "rmse": "root mean squared error of the m effect estimates",
        "coverage": "fraction of the m true effects inside the 95% interval",
        "refused": "1 when the design was refused as collinear (CollinearDesignError)",
        "rmse_other": "root mean squared error of the effects of causes 1 .. m-1",
        "cause0_error": "estimate - truth for cause 0 (the single-cause confounder's cause)",
        "cause0_z": "(estimate - truth) / standard error for cause 0",
        "cause0_covered": "1 when cause 0's true effect is inside its 95% interval",
        "max_latent_r2": "largest R^2 of a latent of Z-hat on the causes",
        "check_pvalue": "the substitute's held-out predictive p-value",
        "check_calibration_pvalue": "KS p-value of the calibration of its per-row p-values",
        "fit_seconds": "wall time of the factor model's fit",
    }
    data = {v: (dims, a_, {"description": desc[v]}) for v, a_ in metric.items()}
    data.update({v: (("setting", "estimator", "dataset"), a_, {"description": desc[v]}) for v, a_ in fits.items()})
    return xr.Dataset(
        data,
        coords={"setting": list(settings), "outcome": outcomes, "estimator": methods, "dataset": index},
        attrs={"n": n, "m": m, "k": k, "n_draws": n_draws, "seed": seed, "n_checked": checked,
               "substitutes": ", ".join(subs),
               "settings": json.dumps({s: STUDY_SETTINGS[s] for s in settings})},
    )


def study_table(ds: Any) -> str:
    """Markdown tables of :func:`simulation_study`'s result.

    Per setting, outcome and estimator: the mean RMSE over the datasets (± its standard error), the ratio to the
    naive RMSE (on the same datasets), the mean coverage of the 95% intervals, how many designs were refused as collinear, and how often
    the substitute's check passed (calibration p-value >= 0.05). For the ``single_cause`` setting also cause 0's
    mean error, how often its interval covered the truth, and the other causes' RMSE.
    """

    def mean_se(v: np.ndarray) -> str:
        v = v[np.isfinite(v)]
        if not v.size:
            return "—"
        se = np.std(v, ddof=1) / np.sqrt(v.size) if v.size > 1 else np.nan
        return f"{np.mean(v):.4f} ± {se:.4f}"

    lines = ["| setting | outcome | estimator | RMSE | / naive | coverage | refused | check passed |",
             "|---|---|---|---|---|---|---|---|"]
    single = ["| outcome | estimator | cause 0: error | cause 0: covered | other causes: RMSE |",
              "|---|---|---|---|---|"]
    for setting in ds["setting"].values:
        for outcome in ds["outcome"].values:
            cell = ds.sel(setting=setting, outcome=outcome)
            naive = cell["rmse"].sel(estimator="naive").values
            for est in ds["estimator"].values:
                c = cell.sel(estimator=est)
                rmse = c["rmse"].values
                if not np.isfinite(c["refused"].values).any():
                    continue  # not run in this setting
                ok = np.isfinite(rmse)  # the ratio over the datasets this estimator ran on
                ratio = f"{np.mean(rmse[ok]) / np.mean(naive[ok]):.2f}" if ok.any() else "—"
                cov = c["coverage"].values
                cov = f"{np.nanmean(cov):.1%}" if np.isfinite(cov).any() else "—"
                refused = f"{int(np.nansum(c['refused'].values))}/{int(np.isfinite(c['refused'].values).sum())}"
                chk = ds["check_calibration_pvalue"].sel(setting=setting, estimator=est).values
                chk = chk[np.isfinite(chk)]
                chk = f"{int((chk >= 0.05).sum())}/{chk.size}" if chk.size else "—"
                lines.append(f"| {setting} | {outcome} | {est} | {mean_se(rmse)} | {ratio} | {cov} | {refused} "
                             f"| {chk} |")
                if setting == "single_cause":
                    covered = c["cause0_covered"].values
                    covered = f"{np.nanmean(covered):.0%}" if np.isfinite(covered).any() else "—"
                    single.append(f"| {outcome} | {est} | {mean_se(c['cause0_error'].values)} | {covered} | "
                                  f"{mean_se(c['rmse_other'].values)} |")
    out = "\n".join(lines)
    if "single_cause" in ds["setting"].values:
        out += "\n\nSingle-cause confounder (it enters cause 0 and the outcome only):\n\n" + "\n".join(single)
    return out
