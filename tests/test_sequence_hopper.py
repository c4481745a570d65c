"""Sequence substitutes on the bundled expert's Hopper-v5 demonstrations: z_t carries what x_t lacks.

Held-out (by episode, the last 5 of 25) R² of a linear readout of a dropped dim from [x_t, z_t]; z_t filtered. The
full table (both models, k in {4, 8, 16}, both drops, seeds) is ``benchmarks/hopper_recovery.py``'s;
``results/sequence/RESULTS.md`` quotes it. These tests pin what was measured there (the LGSSM's defaults; the DMM in the setting that meets the
issue's 0.9 for the 2nd dim).
"""

from __future__ import annotations

import numpy as np
import pytest

import deconf
from deconf.il.demonstrations import generate_demonstrations
from deconf.il.evaluate import heldout_r2
from deconf.il.expert import EXPERT_PATH, load_expert

pytestmark = [pytest.mark.slow, pytest.mark.skipif(not EXPERT_PATH.exists(), reason="bundled expert weights missing")]


@pytest.fixture(scope="module")
def demos():
    return generate_demonstrations(load_expert(), 25, seed=0, progress=False)


def _r2(demos, drop, model, k, **kw):
    x = demos.states(drop)
    sub = deconf.substitute(x, model, k, episode_starts=demos.episode_starts, check=False, seed=0, **kw)
    y = demos.dropped_states(drop)
    return heldout_r2(x, y, demos.episode_ids), heldout_r2(np.c_[x, sub.z], y, demos.episode_ids)


@pytest.mark.parametrize("drop", [(2,), (1,)], ids=["3rd", "2nd"])
def test_lgssm_filtered_z_adds_what_x_lacks(demos, drop):
    """Measured: 0.605 -> 0.639 (3rd), 0.782 -> 0.822 (2nd) at k=8; a static z adds exactly nothing."""
    r2_x, r2_xz = _r2(demos, drop, "lgssm", 8)
    assert r2_xz > r2_x + 0.02, (r2_x, r2_xz)
    _, r2_static = _r2(demos, drop, "ppca", 4)
    assert abs(r2_static - r2_x) < 1e-6  # z = E[z | x_t] is linear in x_t


def test_dmm_short_run_recovers_most_of_the_dropped_torso_angle(demos):
    """The fast profile of the next test (in ``make test``): the same setting with 200 steps (annealed over all of
    them) measured 0.901 from x alone's 0.793 in 38 s (seed 0, this round's host)."""
    r2_x, r2_xz = _r2(demos, (1,), "dmm", 16, progress=False, warmup=1.0, max_steps=200)
    assert r2_x < 0.8 and r2_xz >= 0.85 and r2_xz > r2_x + 0.05, (r2_x, r2_xz)


@pytest.mark.long
def test_dmm_with_the_long_warmup_recovers_the_dropped_torso_angle(demos):
    """The issue's floor, 0.9, with the 2nd dim dropped, the harder one: the DMM annealed over all 2000 steps
    (``warmup=1``) measured 0.908 / 0.916 at k=16, seeds 0 / 1 (the defaults: 0.880 / 0.882); the same setting gives
    0.928 for the 3rd dim (seed 0), the defaults 0.923 (``benchmarks/hopper_recovery.py``). Six minutes here, so
    ``make test-long`` runs it, not ``make test``."""
    r2_x, r2_xz = _r2(demos, (1,), "dmm", 16, progress=False, warmup=1.0, max_steps=2000)
    assert r2_x < 0.8 and r2_xz >= 0.9, (r2_x, r2_xz)
