"""The held-out check's test statistic: the emission gathered at the held-out entries once (what
``predictive_check`` does for the data and each of its R replicates) against evaluating log p(x | z) at every
entry and masking (the direct formula, the baseline), on Hopper-sized data: 25 episodes x 1000 steps, p = 11,
20% of the entries held out, S = 20 evaluation draws.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from timing import compare  # noqa: E402

from deconf.checks.heldout import _statistic, heldout_mask  # noqa: E402
from deconf.models import make  # noqa: E402


def run() -> dict:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _run()
    finally:
        torch.set_num_threads(threads)


def _run() -> dict:
    rng = np.random.default_rng(0)
    n, p, s = 25_000, 11, 20
    x = rng.normal(size=(n, p)) @ rng.normal(size=(p, p))
    starts = np.zeros(n, bool)
    starts[::1000] = True
    held = heldout_mask((n, p), 0.2, seed=1)
    rows = np.flatnonzero(held.any(1))
    out = {}
    for kind, kw in (("lgssm", {"max_iter": 3}), ("vae", {"max_steps": 5, "progress": False})):
        m = make(kind, latent_dim=8, **kw)
        seq = {"episode_starts": starts} if m.sequential else {}
        m.fit(x, mask=~held, seed=0, **seq)
        z = m.sample_latent(x, s, mask=~held, seed=0, **seq)
        stat = _statistic(m, z, held)  # prepared once per check, as predictive_check does
        hm = held[rows].astype(np.float64)
        t = compare({"full": lambda: (m.log_prob_obs(x, z)[:, rows] * hm).sum(-1).mean(0), "gathered": lambda: stat(x)})
        np.testing.assert_allclose(stat(x), (m.log_prob_obs(x, z)[:, rows] * hm).sum(-1).mean(0), rtol=1e-9)
        out[f"check_statistic_{kind}_vs_full"] = {
            "ratio": t["gathered"] / t["full"], "target": 0.5, "better": "lower",
            "detail": {"seconds_gathered": t["gathered"], "seconds_full": t["full"], "n": n, "p": p, "draws": s,
                       "heldout_frac": 0.2, "latent_dim": 8},
        }
    return out
