"""Posterior predictive checks and model comparison for factor models (Wang & Blei 2019).

>>> from deconf.checks import predictive_check, compare                          # doctest: +SKIP
>>> res = predictive_check(PPCA(latent_dim=3), x, seed=0)                        # doctest: +SKIP
>>> res.pvalue, res.calibration, res.heldout_loglik                              # doctest: +SKIP
>>> table = compare(x, models=["ppca", "vae"], latent_dims=[1, 2, 3], seed=0)   # doctest: +SKIP
"""

from __future__ import annotations

from .compare import compare, select
from .heldout import CheckResult, CheckSummary, heldout_mask, predictive_check
from .plots import plot_compare, plot_heldout_ppc, plot_row_pvalues

__all__ = [
    "CheckResult",
    "CheckSummary",
    "heldout_mask",
    "predictive_check",
    "compare",
    "select",
    "plot_row_pvalues",
    "plot_heldout_ppc",
    "plot_compare",
]
