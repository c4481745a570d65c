"""Sequence substitutes in the IL cells: smoke runs of the lgssm, dmm and history cells on short Hopper episodes."""

from __future__ import annotations

import numpy as np
import pytest

from deconf.il.demonstrations import generate_demonstrations
from deconf.il.paper.cell import run_cell
from deconf.il.paper.protocol import PROFILES, CellConfig
from deconf.il.expert import EXPERT_PATH, load_expert

pytestmark = pytest.mark.skipif(not EXPERT_PATH.exists(), reason="bundled expert weights missing")


@pytest.fixture(scope="module")
def smoke_demos(tmp_path_factory):
    prof = PROFILES["smoke"]
    return generate_demonstrations(load_expert(), prof.demo_episodes, seed=0, root=tmp_path_factory.mktemp("minari"),
                                   max_episode_steps=prof.max_episode_steps, progress=False)


@pytest.mark.parametrize("cell", [
    CellConfig(deconfounder="lgssm", latent_dim=2),
    CellConfig(deconfounder="dmm", latent_dim=2),
    CellConfig(deconfounder="history"),
    CellConfig(deconfounder="lgssm", latent_dim=2, mask_learning=True),
], ids=lambda c: c.key)
def test_sequence_cells_run_and_are_reproducible(cell, smoke_demos):
    prof = PROFILES["smoke"]
    res = run_cell(cell, smoke_demos, prof, seed=0)
    assert res.returns.shape == (prof.eval_episodes,) and np.isfinite(res.returns).all()
    assert np.isfinite([res.r2_z, res.r2_x, res.r2_xz]).all()
    k = 12 * 10 if cell.deconfounder == "history" else cell.latent_dim
    assert len(res.input_names.split(",")) == 10 + 3 + k
    again = run_cell(cell, smoke_demos, prof, seed=0)
    np.testing.assert_array_equal(again.returns, res.returns)


@pytest.mark.parametrize("cell", [
    CellConfig(deconfounder="lgssm", latent_dim=2, mask_learning=True, mask_mode="expert"),
    CellConfig(deconfounder="none", dagger=True),
], ids=lambda c: c.key)
def test_remedy_cells_run_with_groups_refit_and_budgets(cell, smoke_demos):
    from dataclasses import replace

    prof = replace(PROFILES["smoke"], bc={"robust": True}, mask_groups=True, refit=True,
                   mask=replace(PROFILES["smoke"].mask, episodes_per_iteration=2, expert_labels=60), mask_modes={})
    res = run_cell(cell, smoke_demos, prof, seed=0, expert=load_expert())
    # the search's 60 labels plus the guard's two candidates (DAgger gets the same total)
    budget = 60 + 2 * prof.mask.guard_labels
    assert prof.mask.guard_episodes > 0 and np.isfinite(res.returns).all() and 0 < res.expert_queries <= budget
    if cell.dagger:
        assert res.expert_queries > 60  # the guard's labels are DAgger's too
    if cell.mask_learning:
        assert res.refit_returns is not None and np.isfinite(res.refit_returns).all()
        assert len(res.mask) == 10 + 3 + 2 and res.mask in {m * 10 + n * 3 + o * 2 for m in "01" for n in "01" for o in "01"}
