"""Figures of the held-out predictive check and of a model comparison (matplotlib, through ArviZ where it has the plot).

Each function draws into ``ax`` (or ``axes``) and returns the axes; none saves a file or changes matplotlib's
backend: the caller saves, ``ax.figure.savefig(path)``. ``ax`` may be

- axes of your own (the figure is yours),
- a :class:`matplotlib.figure.Figure`, e.g. ``Figure()``, in which the function lays out its own axes
  (no pyplot, so no backend is involved: what a script writing files wants; the command line does this), or
- None: a new pyplot figure (what a notebook shows).
"""

from __future__ import annotations

import warnings
from contextlib import contextmanager
from typing import Any, Iterator, Sequence

import numpy as np
import xarray as xr

from .heldout import CheckResult, import_arviz

__all__ = ["plot_row_pvalues", "plot_heldout_ppc", "plot_compare"]


@contextmanager
def _quiet() -> Iterator[None]:
    """Silence matplotlib's deprecation notices raised inside ArviZ 0.x (they are ArviZ's to fix)."""
    from matplotlib import MatplotlibDeprecationWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MatplotlibDeprecationWarning)
        yield


def _is_figure(obj: Any) -> bool:
    from matplotlib.figure import FigureBase

    return isinstance(obj, FigureBase)


def _grid(axes: Any, nrows: int, ncols: int, figsize: tuple[float, float]) -> Any:
    """``axes`` as given; for a Figure or None, a new (nrows, ncols) grid with constrained layout in it."""
    if axes is None:
        import matplotlib.pyplot as plt

        _, axes = plt.subplots(nrows, ncols, figsize=figsize, squeeze=False, layout="constrained")
    elif _is_figure(axes):
        fig = axes
        fig.set_size_inches(*figsize)
        fig.set_layout_engine("constrained")
        axes = fig.subplots(nrows, ncols, squeeze=False)
    return axes


def _title(result: CheckResult) -> str:
    return (
        f"{result.model.kind} k={result.model.latent_dim}: p-value {result.pvalue:.2f}, "
        f"KS {result.calibration:.3f} (p={result.calibration_pvalue:.2g})"
    )


def plot_row_pvalues(result: CheckResult, *, ax: Any = None, idata: Any = None) -> Any:
    """Calibration of the per-row p-values: their distribution against Uniform(0, 1).

    ``az.plot_bpv(kind="u_value")`` on the statistic ``T``: the curve is the density of the per-row p-values,
    the band is where a uniform sample of the same size falls (94%). A model that is right gives a flat curve
    inside the band; one piling up near 0 and 1 is misspecified even when the mean p-value is near 1/2.

    Parameters
    ----------
    result : CheckResult
    ax : matplotlib Axes or Figure, optional
        Axes to draw into, or a figure to add them to (None: a new pyplot figure).
    idata : arviz.InferenceData, optional
        ``result.to_inference_data()``, if already built.

    Returns
    -------
    matplotlib Axes

    Examples
    --------
    >>> from matplotlib.figure import Figure
    >>> from deconf.checks import plot_row_pvalues, predictive_check
    >>> from deconf.testing import ppca_data
    >>> res = predictive_check("ppca", ppca_data(100, 4, 1, seed=0).x, num_samples=20, seed=0)
    >>> ax = plot_row_pvalues(res, ax=Figure())  # a Figure: no pyplot, no backend
    >>> ax.get_xlabel()
    'per-row p-value  P(T(x_rep) < T(x))'
    """
    az = import_arviz()
    idata = result.to_inference_data() if idata is None else idata
    if _is_figure(ax):
        ax = ax.add_subplot()
    with _quiet():
        ax = az.plot_bpv(idata, kind="u_value", var_names=["T"], ax=ax)
    ax = np.ravel(ax)[0]
    ax.set_title(_title(result), fontsize=9)
    ax.set_xlabel("per-row p-value  P(T(x_rep) < T(x))")
    return ax


def plot_heldout_ppc(
    result: CheckResult,
    *,
    features: Sequence[int] | None = None,
    num_pp_samples: int = 50,
    ncols: int = 4,
    seed: int = 0,
    axes: Any = None,
    idata: Any = None,
) -> np.ndarray:
    """Replicated vs observed held-out densities, one panel per feature (``az.plot_ppc``).

    Parameters
    ----------
    result : CheckResult
    features : sequence of int, optional
        Features to show (all by default).
    num_pp_samples : int
        Replicates drawn as thin curves.
    ncols : int
        Panels per row of the grid.
    seed : int
        Seed choosing the replicates shown.
    axes : array of matplotlib Axes, or a Figure, optional
        At least as many axes as features, or a figure to lay out the grid in (None: a new pyplot figure).
    idata : arviz.InferenceData, optional
        ``result.to_inference_data()``, if already built.

    Returns
    -------
    ndarray of matplotlib Axes

    Examples
    --------
    >>> from matplotlib.figure import Figure
    >>> from deconf.checks import plot_heldout_ppc, predictive_check
    >>> from deconf.testing import ppca_data
    >>> res = predictive_check("ppca", ppca_data(100, 4, 1, seed=0).x, num_samples=20, seed=0)
    >>> axes = plot_heldout_ppc(res, features=[0, 1], num_pp_samples=5, axes=Figure())
    >>> [ax.get_title().split(" (")[0] for ax in axes.ravel()]  # titles also count the held-out entries
    ['feature 0', 'feature 1']
    """
    az = import_arviz()
    idata = result.to_inference_data() if idata is None else idata
    feature_of = idata.observed_data["heldout_feature"].values
    feats = list(range(result.mask.shape[1])) if features is None else [int(f) for f in features]
    feats = [f for f in feats if (feature_of == f).sum() > 1]  # a density needs two points
    if not feats:
        raise ValueError("no feature has at least two held-out entries to plot")
    nrows, width = -(-len(feats) // ncols), min(ncols, len(feats))
    axes = _grid(axes, nrows, width, (3 * width, 2.4 * nrows))
    flat = np.ravel(axes)
    num = min(int(num_pp_samples), result.num_samples)
    for ax, f in zip(flat, feats):
        idx = np.flatnonzero(feature_of == f)
        with _quiet():
            az.plot_ppc(idata, var_names=["x"], coords={"heldout": idx}, num_pp_samples=num, random_seed=seed,
                        ax=ax, legend=ax is flat[0], textsize=8)
        ax.set_title(f"feature {f} ({idx.size} held out)", fontsize=8)
        ax.set_xlabel("")
    for ax in flat[len(feats):]:
        ax.set_visible(False)
    flat[0].figure.suptitle(_title(result), fontsize=9)
    return np.asarray(axes)


def plot_compare(ds: xr.Dataset, *, axes: Any = None) -> np.ndarray:
    """A comparison at a glance: held-out log-likelihood (± 1 SE) and calibration against k, one line per model.

    The chosen fit (``attrs["chosen_model"]``, ``attrs["chosen_latent_dim"]``) is circled.

    Parameters
    ----------
    ds : xarray.Dataset
        Output of :func:`deconf.checks.compare`.
    axes : pair of matplotlib Axes, or a Figure, optional
        Two axes to draw into, or a figure to lay them out in (None: a new pyplot figure).

    Returns
    -------
    ndarray of 2 matplotlib Axes

    Examples
    --------
    >>> from matplotlib.figure import Figure
    >>> from deconf.checks import compare, plot_compare
    >>> from deconf.testing import ppca_data
    >>> ds = compare(ppca_data(100, 4, 1, seed=0).x, latent_dims=[1, 2], num_samples=20, seed=0)
    >>> fig = Figure()
    >>> axes = plot_compare(ds, axes=fig)
    >>> len(axes), axes[0].get_xlabel()
    (2, 'latent dimension k')
    """
    axes = _grid(axes, 1, 2, (9, 3.2))
    ax_ll, ax_ks = np.ravel(axes)[:2]
    ks = ds["latent_dim"].values
    for name in ds["model"].values:
        row = ds.sel(model=name)
        ax_ll.errorbar(ks, row["heldout_loglik"], yerr=row["heldout_loglik_se"], marker="o", capsize=3, label=str(name))
        ax_ks.plot(ks, row["calibration"], marker="o", label=str(name))
    chosen = (str(ds.attrs.get("chosen_model", "")), ds.attrs.get("chosen_latent_dim"))
    if chosen[0] in ds["model"].values and chosen[1] in ks:
        c = ds.sel(model=chosen[0], latent_dim=chosen[1])
        for ax, v in ((ax_ll, "heldout_loglik"), (ax_ks, "calibration")):
            ax.plot([chosen[1]], [float(c[v])], "o", ms=14, mfc="none", mec="k", label="chosen" if ax is ax_ll else None)
    ax_ll.set(xlabel="latent dimension k", ylabel="held-out log-lik per entry", xticks=ks)
    ax_ks.set(xlabel="latent dimension k", ylabel="KS distance of row p-values", xticks=ks, ylim=(0, None))
    ax_ll.legend(fontsize=8)
    return np.asarray([ax_ll, ax_ks])
