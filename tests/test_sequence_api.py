"""Sequence models through the public API: substitute, transform, filter, save/load, the check and compare."""

from __future__ import annotations

import numpy as np
import pytest

import deconf
from deconf.checks import heldout_mask, predictive_check
from deconf.testing import lgssm_data


def simulate_lgssm(num_episodes: int, length: int, p: int = 6, k: int = 2, *, seed: int = 0):
    """Rows (N, p) and starts (N,) of :func:`deconf.testing.lgssm_data`."""
    ep = lgssm_data(num_episodes, length, p, k, seed=seed)
    return ep.x, ep.episode_starts


@pytest.fixture(scope="module")
def episodes():
    return simulate_lgssm(12, 60, seed=0)


def test_substitute_sequence_filtered_z_transform_and_filter(episodes):
    x, starts = episodes
    sub = deconf.substitute(x, "lgssm", 2, episode_starts=starts, check=False, seed=0)
    assert sub.sequential and sub.z.shape == (len(x), 2)
    np.testing.assert_allclose(sub.transform(x, episode_starts=starts), sub.z, rtol=1e-10, atol=1e-12)
    # a list of episodes is the same as rows + starts
    cut = np.flatnonzero(starts)[1:]
    np.testing.assert_allclose(sub.transform(np.split(x, cut)), sub.z, rtol=1e-10, atol=1e-12)
    # filtered z never sees the future: the first episode's z is unchanged when later rows change
    first = np.flatnonzero(starts)[1]
    x2 = x.copy()
    x2[30:first] += 5.0
    z2 = sub.transform(x2, episode_starts=starts)
    np.testing.assert_array_equal(z2[:30], sub.z[:30])
    assert sub.smoothed_z.shape == sub.z.shape and not np.allclose(sub.smoothed_z[:-1], sub.z[:-1])
    # the online filter over two envs gives the offline numbers
    f = sub.filter(2)
    e0, e1 = np.split(x, cut)[:2]
    out = np.stack([f.step(np.stack([e0[t], e1[t]])) for t in range(len(e0))])
    np.testing.assert_allclose(out[:, 0], sub.z[: len(e0)], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(out[:, 1], sub.z[len(e0): 2 * len(e0)], rtol=1e-8, atol=1e-10)


def test_substitute_sequence_save_load_round_trip(episodes, tmp_path):
    x, starts = episodes
    sub = deconf.substitute(x, "lgssm", 2, episode_starts=starts, check=False, seed=0)
    back = deconf.load(sub.save(tmp_path / "seq.safetensors"))
    assert back.sequential
    np.testing.assert_array_equal(back.episode_starts, starts)
    np.testing.assert_array_equal(back.z, sub.z)
    np.testing.assert_array_equal(back.transform(x, episode_starts=starts), sub.transform(x, episode_starts=starts))


def test_substitute_sequence_bad_episode_starts(episodes):
    x, starts = episodes
    with pytest.raises(ValueError, match="episode_starts"):
        deconf.substitute(x, "lgssm", 2, episode_starts=starts[:-1], check=False)
    bad = starts.copy()
    bad[5] = True
    bad[6] = True
    with pytest.raises(ValueError, match="length 1"):
        deconf.substitute(x, "lgssm", 2, episode_starts=bad, check=False)
    with pytest.raises(TypeError, match="static"):
        deconf.substitute(x, "ppca", 2, check=False).filter(1)


def test_sequence_check_is_calibrated_for_the_true_model_and_not_for_a_wrong_one():
    """With the time-aligned mask (the default of sequence models), the per-row p-values are near uniform when
    the LGSSM has the true k (KS test not rejected at level 0.01), clearly not with k=1 on k=4 data (rejected at
    level 0.001)."""
    x, starts = simulate_lgssm(40, 100, p=8, k=4, seed=1)
    right = predictive_check(deconf.models.MODELS["lgssm"](4), x, num_samples=100, seed=0, episode_starts=starts)
    wrong = predictive_check(deconf.models.MODELS["lgssm"](1), x, num_samples=100, seed=0, episode_starts=starts)
    assert right.mask_design == wrong.mask_design == "aligned"
    np.testing.assert_array_equal(right.mask, heldout_mask(x.shape, 0.2, seed=0, episode_starts=starts))
    assert right.calibration < 0.05 and right.calibration_pvalue > 0.01, right
    assert wrong.calibration > right.calibration and wrong.calibration_pvalue < 1e-3, wrong
    assert right.heldout_loglik > wrong.heldout_loglik + 3 * right.heldout_loglik_se


def test_sequence_check_with_ragged_episodes_is_calibrated_for_the_true_model():
    """Episodes of different lengths (the aligned pattern of a time index is shared by the episodes still
    running): the true model's per-row p-values are near uniform (KS test not rejected at level 0.01), and
    the i.i.d. design is still available and calibrated too."""
    data = lgssm_data(40, 100, p=8, k=4, seed=2)
    lengths = np.random.default_rng(0).integers(40, 101, size=40)
    time = np.tile(np.arange(100), 40)
    keep = time < np.repeat(lengths, 100)
    x, starts = data.x[keep], data.episode_starts[keep]
    for design in ("aligned", "iid"):
        res = predictive_check(deconf.models.MODELS["lgssm"](4), x, num_samples=100, seed=0, episode_starts=starts,
                               mask_design=design)
        assert res.mask_design == design
        assert res.calibration_pvalue > 0.01, (design, res)


def test_compare_ranks_static_and_sequence_models_together():
    x, starts = simulate_lgssm(20, 60, p=6, k=2, seed=2)
    table = deconf.compare(x, models=["ppca", "lgssm"], latent_dims=[1, 2], num_samples=60, seed=0,
                           episode_starts=starts)
    ll = table["heldout_loglik"].sel(latent_dim=2)
    assert float(ll.sel(model="lgssm")) > float(ll.sel(model="ppca"))  # the past predicts the held-out entries
    assert table.attrs["chosen_model"] == "lgssm" and table.attrs["chosen_latent_dim"] == 2


def test_compare_skips_static_fits_wider_than_the_data_but_not_sequence_ones():
    x, starts = simulate_lgssm(6, 40, p=3, k=2, seed=3)
    table = deconf.compare(x, models=["ppca", "lgssm"], latent_dims=[2, 4], num_samples=20, seed=0,
                           episode_starts=starts, model_kwargs={"lgssm": {"max_iter": 20}})
    assert np.isnan(float(table["heldout_loglik"].sel(model="ppca", latent_dim=4)))
    assert np.isfinite(float(table["heldout_loglik"].sel(model="lgssm", latent_dim=4)))
    assert table.attrs["skipped"] == "ppca k=4"
    with pytest.raises(ValueError, match="out of range"):
        deconf.compare(x, models=["ppca"], latent_dims=[4])
