"""Posterior predictive checks and model comparison for factor models (Wang & Blei 2019).

:func:`predictive_check` holds out entries, refits the model on the rest and asks whether the held-out entries
look like draws from the model's posterior predictive; :func:`compare` runs it for several models and latent
dimensions on the same held-out entries and chooses one by a documented rule (:func:`select`).

>>> from deconf.checks import compare, predictive_check
>>> from deconf.models import PPCA
>>> from deconf.testing import ppca_data
>>> x = ppca_data(300, 8, 3, seed=0).x
>>> res = predictive_check(PPCA(latent_dim=3), x, num_samples=50, seed=0)
>>> 0 <= res.pvalue <= 1, 0 <= res.calibration <= 1, res.row_pvalues.shape == res.rows.shape
(True, True, True)
>>> table = compare(x, models=["ppca"], latent_dims=[1, 2, 3, 4], num_samples=50, seed=0)
>>> table.attrs["chosen_model"], table.attrs["chosen_latent_dim"]
('ppca', 3)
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
