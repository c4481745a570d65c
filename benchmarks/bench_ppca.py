"""Exact PPCA at n = 1,000,000, p = 11, k = 2 against a bare torch floor and scikit-learn."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from timing import compare  # noqa: E402

from deconf.models import PPCA  # noqa: E402


def run() -> dict:
    from sklearn.decomposition import PCA

    n, p, k = 1_000_000, 11, 2
    rng = np.random.default_rng(0)
    x = rng.normal(size=(n, k)) @ rng.normal(size=(k, p)) + 0.5 * rng.normal(size=(n, p)) + rng.normal(size=p)
    xt = torch.from_numpy(x)

    def floor_fit():
        return torch.linalg.eigh(torch.cov(xt.T))

    def ours_fit():
        return PPCA(k).fit(x)

    fit_t = compare({"floor": floor_fit, "ours": ours_fit}, repeats=5)

    def ours_fit_score():
        return PPCA(k, ddof=1).fit(x).score_samples(x)

    def sklearn_fit_score():
        return PCA(n_components=k, svd_solver="full").fit(x).score_samples(x)

    sk_t = compare({"sklearn": sklearn_fit_score, "ours": ours_fit_score}, repeats=3)

    model = PPCA(k).fit(x)
    a = torch.from_numpy(np.ascontiguousarray(model.components_.T))  # any (p, k) matrix: the matmul floor

    def matmul():
        return (xt @ a).numpy()

    def ours_mean():
        return model.posterior_mean(x)

    pm_t = compare({"matmul": matmul, "ours": ours_mean}, repeats=7)
    common = {"n": n, "p": p, "k": k, "torch_threads": torch.get_num_threads()}
    return {
        "ppca_fit_vs_torch_floor": {
            "ratio": fit_t["ours"] / fit_t["floor"], "target": 1.2, "better": "lower",
            "detail": {**common, "ours_s": fit_t["ours"], "floor_s": fit_t["floor"], "floor": "torch.cov + eigh"},
        },
        "ppca_fit_score_speedup_vs_sklearn": {
            "ratio": sk_t["sklearn"] / sk_t["ours"], "target": 3.0, "better": "higher",
            "detail": {**common, "ours_s": sk_t["ours"], "sklearn_s": sk_t["sklearn"],
                       "baseline": "sklearn PCA(svd_solver='full').fit + score_samples"},
        },
        "ppca_posterior_mean_vs_matmul": {
            "ratio": pm_t["ours"] / pm_t["matmul"], "target": 1.5, "better": "lower",
            "detail": {**common, "ours_s": pm_t["ours"], "matmul_s": pm_t["matmul"]},
        },
    }
