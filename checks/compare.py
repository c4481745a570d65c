"""Compare factor models and latent dimensions with the held-out predictive check, and pick one.

Every (model, k) pair is checked on the same held-out entries (one mask per seed: time-aligned, as
:func:`~deconf.checks.heldout_mask` draws it with ``episode_starts``, when a sequence model is among them, else
i.i.d.), so their held-out log-likelihoods are comparable, as long as the models are models of the same data. A
Poisson factorization with ``encode="quantile"`` is a model of the data's quantile bins (counts 0 .. B-1), not
of x: its held-out log-likelihood is a probability of a bin, PPCA's a density of a real value, and the two
numbers do not compare.
Each model's data is the coordinate ``data`` along ``model`` (``"x"``, or ``"quantile counts (B bins)"``).

Selection rule (:func:`select`)
-------------------------------
0. Rank only models of one data: those of x itself when there are any, else those of the first model's data.
   The others are reported, not ranked (``attrs["unranked_models"]``, and the note below).
1. Keep the fits whose calibration is not rejected: the KS test of uniform per-row p-values has
   ``calibration_pvalue >= alpha`` (0.05 by default). If every fit is rejected, keep them all and say so in
   ``attrs["selection_note"]``.
2. Among those, find the best held-out log-likelihood per entry, ``best``, and its standard error ``se``.
3. Choose the simplest fit whose held-out log-likelihood is at least ``best - se`` (the one-standard-error
   rule): the smallest latent dimension k, ties broken by the order of the ``models`` list.

When the chosen k is the largest of the chosen model's grid (and the model could take a larger one),
:func:`compare` says so in ``attrs["grid_note"]``: a larger k may fit better, so extend the grid.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import xarray as xr

from deconf.models import MODELS, FactorModel, make
from deconf.models.validation import as_data, check_latent_dim, check_seed

from .heldout import predictive_check

__all__ = ["compare", "select", "VARIABLES"]

#: per-fit variables of the comparison Dataset and their descriptions
VARIABLES: dict[str, str] = {
    "pvalue": "overall held-out predictive p-value (mean of the per-row p-values; Wang & Blei 2019)",
    "calibration": "Kolmogorov-Smirnov distance of the per-row p-values from Uniform(0, 1)",
    "calibration_pvalue": "p-value of the KS test of uniform per-row p-values",
    "heldout_loglik": "log posterior predictive density per held-out entry",
    "heldout_loglik_se": "standard error of heldout_loglik (over rows)",
    "fit_seconds": "wall time of fitting on the observed entries, in seconds",
}

SELECTION_RULE = (
    "among the fits of one data (x itself if any model has it) with calibration_pvalue >= alpha (all of them if "
    "none), the smallest latent_dim, then the earliest model in the list, whose heldout_loglik is within one "
    "standard error of the best"
)

#: the ``data`` label of a model of the data as given
DATA_X = "x"


def _data_of(model: FactorModel) -> str:
    """What a model's likelihood is a distribution of: ``"x"``, or the quantile bins of a model that encodes x as
    counts itself (``encode="quantile"``, :class:`~deconf.models.PoissonFactorization`)."""
    if getattr(model, "encode", None) == "quantile":
        return f"quantile counts ({int(model.n_bins)} bins)"
    return DATA_X


def _check_alpha(alpha: Any) -> float:
    """A significance level: a real number strictly between 0 and 1."""
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float, np.integer, np.floating)):
        raise TypeError(f"alpha must be a number between 0 and 1, e.g. 0.05; got {alpha!r} ({type(alpha).__name__})")
    if not 0 < float(alpha) < 1:
        raise ValueError(f"alpha must be between 0 and 1 (exclusive), e.g. 0.05; got {alpha!r}")
    return float(alpha)


def _model_name(model: str | FactorModel) -> str:
    if isinstance(model, FactorModel):
        return model.kind
    if isinstance(model, str) and model.lower() in MODELS:
        return model.lower()
    raise ValueError(f"models must be names in {sorted(MODELS)} or FactorModel instances; got {model!r}")


def compare(
    x: Any,
    models: Sequence[str | FactorModel] = ("ppca",),
    latent_dims: Sequence[int] = (1, 2, 3),
    *,
    seed: int = 0,
    heldout_frac: float = 0.2,
    num_samples: int = 200,
    num_eval: int = 20,
    alpha: float = 0.05,
    model_kwargs: dict[str, dict[str, Any]] | None = None,
    progress: bool = False,
    episode_starts: Any = None,
) -> xr.Dataset:
    """Run the held-out predictive check for every (model, latent dimension) and choose one.

    Parameters
    ----------
    x : array-like of shape (n, p)
        Complete rows (no NaN): drop or impute the others first; the check holds out entries itself.
    models : sequence of str or FactorModel
        Registry names ("ppca", "vae", "pf", "def") or instances (their hyperparameters are used, with each k).
        Their order breaks ties in the selection rule.
    latent_dims : sequence of int
        Latent dimensions k to try (each 1 <= k < p; sequence models may take k >= p, where static models are
        skipped: their fits are NaN and listed in ``attrs["skipped"]``).
    seed : int
        Seed of the held-out mask (shared by all fits), the fits and the draws.
    heldout_frac, num_samples, num_eval
        Passed to :func:`deconf.checks.predictive_check`.
    alpha : float
        Level at which a fit's calibration is rejected, in (0, 1); checked before any fit.
    model_kwargs : dict, optional
        Hyperparameters per model name, e.g. ``{"vae": {"hidden": (64,)}}``; they also apply to an instance of
        that kind (each fit is :func:`deconf.models.make` of the model with ``latent_dim`` and these).
    progress : bool
        Show a progress bar over the fits.
    episode_starts : bool array-like of shape (n,), optional
        Episode boundaries for sequence models ("lgssm", "dmm"), which may be ranked with static ones: every
        model predicts the same held-out entries, a static one from the row's observed entries, a sequence
        model also from the episode's past (its filtering posterior), so the held-out log-likelihoods compare
        what each model can predict without the future.

    Returns
    -------
    xarray.Dataset
        Dimensions ``model`` (names) and ``latent_dim``; variables in :data:`VARIABLES`; the coordinate ``data``
        (model,): what each model's held-out log-likelihood is of (``"x"`` or ``"quantile counts (B bins)"``);
        the coordinate ``mask_design`` (model,): how the checks held out entries, the same for every model
        (``"aligned"`` when a sequence model is compared, else ``"iid"``: see :func:`~deconf.checks.heldout_mask`);
        ``attrs`` with ``chosen_model`` (str), ``chosen_latent_dim`` (int), ``selection_rule``, ``alpha``,
        ``seed``, ``heldout_frac``, ``num_samples``, ``selection_note``, ``ranked_data`` and ``unranked_models``
        (only models of one data are ranked: see the module docstring), ``grid_note`` ("" unless the chosen k is
        the largest tried: then extend ``latent_dims``), all netCDF-safe.

    References
    ----------
    Wang, Y. & Blei, D. M. (2019). The blessings of multiple causes. JASA 114(528), section 3.2.
    Hastie, T., Tibshirani, R. & Friedman, J. (2009). The Elements of Statistical Learning, 7.10 (one-SE rule).

    Examples
    --------
    >>> from deconf.checks import compare
    >>> from deconf.testing import ppca_data
    >>> x = ppca_data(300, 8, 3, seed=0).x
    >>> ds = compare(x, models=["ppca"], latent_dims=[1, 2, 3, 4], num_samples=50, seed=0)
    >>> dict(ds.sizes), ds.attrs["chosen_model"], ds.attrs["chosen_latent_dim"]
    ({'model': 1, 'latent_dim': 4}, 'ppca', 3)
    >>> ds["chosen"].sel(model="ppca").values.tolist()
    [0, 0, 1, 0]
    """
    seed = check_seed(seed)
    alpha = _check_alpha(alpha)
    xt = as_data(x, "x", mask_hint=False)
    p = xt.shape[1]
    models = [models] if isinstance(models, (str, FactorModel)) else list(models)  # one model, not its letters
    if not models:
        raise ValueError("models is empty; pass at least one model name")
    names = [_model_name(m) for m in models]
    if len(set(names)) != len(names):
        raise ValueError(f"models must be distinct; got {names}")
    if isinstance(latent_dims, str):
        raise TypeError(f"latent_dims must be a sequence of integers like [1, 2, 3]; got the string {latent_dims!r}")
    if isinstance(latent_dims, (int, np.integer)) and not isinstance(latent_dims, bool):
        latent_dims = [latent_dims]
    dims = [check_latent_dim(k, name="latent_dims") for k in latent_dims]
    if not dims or len(set(dims)) != len(dims):
        raise ValueError(f"latent_dims must be distinct and non-empty; got {list(latent_dims)}")
    sequential = {n for n, m in zip(names, models) if (MODELS[n] if isinstance(m, str) else type(m)).sequential}
    bad = [k for k in dims if not 1 <= k < p]
    if bad and not sequential:
        raise ValueError(f"latent_dims {bad} are out of range: each k must satisfy 1 <= k < p = {p}")
    kwargs = model_kwargs or {}
    unknown = set(kwargs) - set(names)
    if unknown:
        raise ValueError(f"model_kwargs names models not compared: {sorted(unknown)}")
    # one unfitted model per name, before any fit: bad hyperparameters fail now, and each model's data is known
    data = [_data_of(make(m, **kwargs.get(n, {}))) for n, m in zip(names, models)]

    # one mask for every fit: time-aligned when a sequence model is compared (its default), else i.i.d.
    design = "aligned" if sequential else None
    values = {v: np.full((len(names), len(dims)), np.nan) for v in VARIABLES}
    jobs = [(i, j) for i in range(len(names)) for j in range(len(dims))]
    iterator: Any = jobs
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(jobs, desc="compare", unit="fit", disable=None)
    skipped = []
    for i, j in iterator:
        if dims[j] >= p and names[i] not in sequential:  # a static model needs k < p; a state may be wider
            skipped.append(f"{names[i]} k={dims[j]}")
            continue
        fm = make(models[i], latent_dim=dims[j], **kwargs.get(names[i], {}))
        if progress:
            iterator.set_postfix_str(f"{names[i]} k={dims[j]}")
        res = predictive_check(
            fm, xt, heldout_frac=heldout_frac, num_samples=num_samples, num_eval=num_eval, seed=seed,
            episode_starts=episode_starts, mask_design=design,
        )
        summary = res.summary()
        for v in VARIABLES:
            values[v][i, j] = summary[v]

    ds = xr.Dataset(
        {v: (("model", "latent_dim"), a, {"description": VARIABLES[v]}) for v, a in values.items()},
        coords={"model": names, "latent_dim": dims},
    )
    ds = ds.assign_coords(data=("model", data, {"description": "what the model's held-out log-likelihood is of; "
                                                               "only models of one data are ranked"}))
    designs = [design or "iid"] * len(names)
    ds = ds.assign_coords(mask_design=("model", designs, {"description": "how the check held out entries "
                                                                         "(see deconf.checks.heldout_mask)"}))
    ds.attrs.update(
        {"alpha": float(alpha), "seed": int(seed), "heldout_frac": float(heldout_frac), "num_samples": int(num_samples),
         "skipped": ", ".join(skipped)}  # static fits with k >= p (left NaN)
    )
    ds = select(ds, alpha=alpha)
    ds.attrs["grid_note"] = _grid_note(ds, p, sequential)
    return ds


def _grid_note(ds: xr.Dataset, p: int, sequential: set[str]) -> str:
    """A note when the chosen k is the largest of the chosen model's fitted grid and the model could take more."""
    name, k = ds.attrs["chosen_model"], int(ds.attrs["chosen_latent_dim"])
    fitted = ds["latent_dim"].values[np.isfinite(ds["heldout_loglik"].sel(model=name).values)]
    if fitted.size < 2 or k < fitted.max() or (name not in sequential and k + 1 >= p):
        return ""
    return (f"the chosen k={k} is the largest latent dimension tried for {name}, so a larger k may fit better: "
            f"extend the grid (e.g. up to k={2 * k}) and compare again")


def select(ds: xr.Dataset, *, alpha: float = 0.05) -> xr.Dataset:
    """Apply the selection rule (module docstring) to a comparison Dataset; returns a copy with the choice in attrs.

    Parameters
    ----------
    ds : xarray.Dataset
        Output of :func:`compare` (dimensions ``model`` and ``latent_dim``; the order of ``model`` breaks ties).
    alpha : float
        Level at which a fit's calibration is rejected.

    Returns
    -------
    xarray.Dataset
        ``ds`` with ``attrs["chosen_model"]``, ``attrs["chosen_latent_dim"]``, ``attrs["selection_rule"]``,
        ``attrs["selection_note"]``, ``attrs["ranked_data"]`` and ``attrs["unranked_models"]`` (models of other
        data than the ranked one, by the coordinate ``data``; without it every model is of x), and a variable
        ``chosen`` (1 for the chosen fit, else 0).

    Examples
    --------
    The rule on a hand-made table: k=2 is within one standard error of the best, so the simpler k=2 is chosen.

    >>> import xarray as xr
    >>> from deconf.checks import select
    >>> values = {"heldout_loglik": [[-2.0, -1.05, -1.0]], "heldout_loglik_se": [[0.1, 0.1, 0.1]],
    ...           "calibration_pvalue": [[0.5, 0.5, 0.5]]}
    >>> ds = xr.Dataset({k: (("model", "latent_dim"), v) for k, v in values.items()},
    ...                 coords={"model": ["ppca"], "latent_dim": [1, 2, 3]})
    >>> select(ds).attrs["chosen_latent_dim"]
    2
    """
    alpha = _check_alpha(alpha)
    ds = ds.transpose("model", "latent_dim").copy()
    ll = ds["heldout_loglik"].values
    se = ds["heldout_loglik_se"].values
    models = [str(m) for m in ds["model"].values]
    data = [str(d) for d in ds["data"].values] if "data" in ds.coords else [DATA_X] * len(models)
    ranked_data = DATA_X if DATA_X in data else data[0]
    ranked = np.array([d == ranked_data for d in data])[:, None]  # (model, 1): models of the ranked data
    ok = ranked & (ds["calibration_pvalue"].values >= alpha)
    note = "the chosen fit's calibration is not rejected"
    if not ok.any():
        ok = ranked & np.isfinite(ll)
        note = f"every fit's calibration is rejected at alpha={alpha}; the rule was applied to all fits"
    unranked = [m for m, d in zip(models, data) if d != ranked_data]
    if unranked:
        of = "; ".join(f"{m}'s is of {d}" for m, d in zip(models, data) if d != ranked_data)
        note += (f"; not ranked: {', '.join(unranked)} (held-out log-likelihoods of other data than {ranked_data}: "
                 f"{of}, so the numbers do not compare)")
    cand = ok & np.isfinite(ll)
    if not cand.any():
        raise ValueError("no fit has a finite held-out log-likelihood; nothing to choose")
    best = np.unravel_index(np.argmax(np.where(cand, ll, -np.inf)), ll.shape)
    threshold = ll[best] - (se[best] if np.isfinite(se[best]) else 0.0)
    good = cand & (ll >= threshold)
    order = np.argsort(ds["latent_dim"].values, kind="stable")
    chosen = next((i, j) for j in order for i in range(ll.shape[0]) if good[i, j])
    flag = np.zeros(ll.shape, dtype=np.int8)
    flag[chosen] = 1
    ds["chosen"] = (("model", "latent_dim"), flag, {"description": "1 for the fit chosen by the selection rule"})
    ds.attrs.update(
        {
            "chosen_model": str(ds["model"].values[chosen[0]]),
            "chosen_latent_dim": int(ds["latent_dim"].values[chosen[1]]),
            "selection_rule": SELECTION_RULE,
            "selection_note": note,
            "alpha": float(alpha),
            "ranked_data": ranked_data,
            "unranked_models": ", ".join(unranked),
        }
    )
    return ds
