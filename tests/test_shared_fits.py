"""One sequence-model fit serves every seed when the fit does not use the seed: the model says when
(``LinearGaussianSSM.fit_uses_seed``), and a sweep's seeds without a check then reuse another seed's saved fit."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from deconf.il.paper import sweep
from deconf.il.paper.cell import fit_substitute
from deconf.il.paper.protocol import PROFILES, CellConfig
from deconf.il.paper.storage import fit_path
from deconf.models import LinearGaussianSSM
from deconf.testing import lgssm_data


def _params(m: LinearGaussianSSM) -> list[np.ndarray]:
    return [m.A_, m.C_, m.d_, m.Q_, m.r_, m.m0_, m.V0_]


@pytest.mark.parametrize("inputs", [None, "integrators"])
def test_within_the_start_rank_every_seed_gives_the_same_fit_bit_for_bit(inputs):
    data = lgssm_data(6, 40, p=3, k=2, seed=0)
    k = 4 if inputs is None else 3 + 4  # 4 states (plain) within the rank 5 x 3 of the start's windows
    make = lambda: LinearGaussianSSM(k, max_iter=15, progress=False, inputs=inputs)
    assert not make().fit_uses_seed(data.x, episode_starts=data.episode_starts)
    a = make().fit(data.x, episode_starts=data.episode_starts, seed=0)
    b = make().fit(data.x, episode_starts=data.episode_starts, seed=7)
    assert all(np.array_equal(u, v) for u, v in zip(_params(a), _params(b)))


def test_beyond_the_start_rank_the_seed_changes_the_fit():
    data = lgssm_data(3, 12, p=2, k=2, seed=0)  # short episodes: windows shrink, 2 x 2 < 8 states
    make = lambda: LinearGaussianSSM(8, max_iter=5, progress=False)
    assert make().fit_uses_seed(data.x, episode_starts=data.episode_starts)
    a = make().fit(data.x, episode_starts=data.episode_starts, seed=0)
    b = make().fit(data.x, episode_starts=data.episode_starts, seed=7)
    assert not np.array_equal(a.A_, b.A_)


def test_a_seed_without_a_check_reuses_another_seeds_fit_without_its_check(tmp_path, smoke_hopper):
    demos, profile = smoke_hopper
    cell = CellConfig(drop_dims=(2,), deconfounder="lgssm", latent_dim=4)
    sub0, _ = fit_substitute(cell, demos, profile, seed=0)  # seed 0 runs the check (check_seeds=1)
    assert sub0.check is not None
    assert sweep._seed_free_fit(tmp_path, cell, demos, profile, 0) is None  # a seed with a check fits itself
    assert sweep._seed_free_fit(tmp_path, cell, demos, profile, 1) is None  # nothing saved yet
    fp = fit_path(tmp_path, cell, 0)
    fp.parent.mkdir(parents=True)
    sub0.save(fp)
    shared = sweep._seed_free_fit(tmp_path, cell, demos, profile, 1)
    fresh, _ = fit_substitute(cell, demos, profile, seed=1)
    assert shared is not None and shared.check is None and fresh.check is None
    assert np.array_equal(shared.z_values, fresh.z_values)
    x = demos.states((2,))
    assert np.array_equal(shared.transform(x[:50], episode_starts=demos.episode_starts[:50]),
                          fresh.transform(x[:50], episode_starts=demos.episode_starts[:50]))
    other = replace(cell, drop_dims=(3,))  # a fit saved under another setting's name but of other rows: not used
    fo = fit_path(tmp_path, other, 0)
    sub0.save(fo)
    assert sweep._seed_free_fit(tmp_path, other, demos, profile, 1) is None


@pytest.fixture(scope="module")
def smoke_hopper(hopper_actor, tmp_path_factory):
    """The smoke profile's Hopper demonstrations (checks on seed 0 only, 10 check samples)."""
    from deconf.il.demonstrations import generate_demonstrations

    profile = replace(PROFILES["smoke"], check_seeds=1, check_samples=10)
    demos = generate_demonstrations(hopper_actor, 3, seed=0, max_episode_steps=100, progress=False,
                                    root=tmp_path_factory.mktemp("minari"))
    return demos, profile


def test_a_sweeps_seeds_without_a_check_make_no_fit(tmp_path, monkeypatch):
    """run_group end to end: seed 0 fits and checks, seeds 1-2 copy its fit (one fit made, fit_seconds 0, the same
    R^2 of the hidden dim, no check columns)."""
    import xarray as xr

    calls: list[int] = []
    orig = sweep.fit_substitute
    monkeypatch.setattr(sweep, "fit_substitute", lambda *a, **k: calls.append(k["seed"]) or orig(*a, **k))
    profile = replace(PROFILES["smoke"], check_seeds=1, check_samples=10)
    cell = CellConfig(drop_dims=(2,), deconfounder="lgssm", latent_dim=4)
    fields = {k: getattr(cell, k) for k in cell.__dataclass_fields__}
    for seed in (0, 1, 2):
        sweep.run_group([fields], seed, profile, str(tmp_path / "out"), str(tmp_path / "minari"))
    assert calls == [0]
    cells = [xr.open_dataset(tmp_path / "out" / "cells" / f"{cell.key}__seed{s}.nc") for s in (0, 1, 2)]
    assert float(cells[0]["fit_seconds"]) > 0 and np.isfinite(float(cells[0]["pvalue"]))
    for c in cells[1:]:
        assert float(c["fit_seconds"]) == 0 and np.isnan(float(c["pvalue"]))
        assert float(c["r2_z"]) == float(cells[0]["r2_z"])
