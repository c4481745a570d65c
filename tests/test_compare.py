"""Model comparison: the Dataset, the documented selection rule, and the choice on data with a known answer."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr

from deconf.checks import compare, plot_compare, select
from deconf.models import MODELS, PPCA
from deconf.testing import nonlinear_data, ppca_data


def _table(ll, se, calp, models=("a", "b"), dims=(1, 2, 3)):
    shape = (len(models), len(dims))
    return xr.Dataset(
        {
            "heldout_loglik": (("model", "latent_dim"), np.asarray(ll, float).reshape(shape)),
            "heldout_loglik_se": (("model", "latent_dim"), np.broadcast_to(np.asarray(se, float), shape).copy()),
            "calibration_pvalue": (("model", "latent_dim"), np.asarray(calp, float).reshape(shape)),
        },
        coords={"model": list(models), "latent_dim": list(dims)},
    )


def test_rule_simplest_within_one_se_of_the_best():
    ds = select(_table([[-2.0, -1.05, -1.0], [-3, -3, -3]], 0.1, [[1, 1, 1], [1, 1, 1]]))
    assert (ds.attrs["chosen_model"], ds.attrs["chosen_latent_dim"]) == ("a", 2)
    assert int(ds["chosen"].sum()) == 1 and int(ds["chosen"].sel(model="a", latent_dim=2)) == 1


def test_rule_skips_rejected_calibration():
    ds = select(_table([[-2.0, -1.0, -1.0], [-3, -3, -3]], 0.1, [[1, 0.001, 0.5], [1, 1, 1]]))
    assert (ds.attrs["chosen_model"], ds.attrs["chosen_latent_dim"]) == ("a", 3)


def test_rule_breaks_ties_by_model_order_and_prefers_small_k():
    ds = select(_table([[-1.0, -0.5, -0.5], [-1.0, -0.5, -0.45]], 0.1, np.ones(6)))
    assert (ds.attrs["chosen_model"], ds.attrs["chosen_latent_dim"]) == ("a", 2)
    ds = select(_table([[-1.0, -0.5, -0.5], [-1.0, -0.5, -0.45]], 0.1, np.ones(6), models=("b", "a")))
    assert ds.attrs["chosen_model"] == "b"


def test_rule_falls_back_when_every_fit_is_rejected():
    ds = select(_table([[-2.0, -1.0, -1.5], [-3, -3, -3]], 0.01, np.zeros(6)))
    assert (ds.attrs["chosen_model"], ds.attrs["chosen_latent_dim"]) == ("a", 2)
    assert "every fit" in ds.attrs["selection_note"]


def test_compare_picks_the_true_latent_dim_and_writes_netcdf(tmp_path):
    x = ppca_data(600, 10, 3, seed=0).x
    ds = compare(x, models=["ppca"], latent_dims=[1, 2, 3, 4, 5], seed=0, num_samples=100)
    assert ds.sizes == {"model": 1, "latent_dim": 5}
    for v in ("pvalue", "calibration", "calibration_pvalue", "heldout_loglik", "heldout_loglik_se", "fit_seconds"):
        assert v in ds and np.isfinite(ds[v]).all() and "description" in ds[v].attrs
    assert ds.attrs["chosen_model"] == "ppca" and ds.attrs["chosen_latent_dim"] == 3
    assert float(ds["calibration_pvalue"].sel(model="ppca", latent_dim=1)) < 0.05
    path = tmp_path / "compare.nc"
    ds.to_netcdf(path)
    back = xr.load_dataset(path)
    assert back.attrs["chosen_model"] == "ppca" and int(back.attrs["chosen_latent_dim"]) == 3
    xr.testing.assert_allclose(back[list(ds.data_vars)], ds)
    axes = plot_compare(ds)
    axes[0].figure.savefig(tmp_path / "compare.png")
    assert (tmp_path / "compare.png").stat().st_size > 1000


def test_compare_accepts_instances_and_validates():
    x = ppca_data(80, 5, 1, seed=0).x
    ds = compare(x, models=[PPCA(1, tol=1e-6)], latent_dims=[1, 2], num_samples=20)
    assert list(ds["model"].values) == ["ppca"] and list(ds["latent_dim"].values) == [1, 2]
    with pytest.raises(ValueError, match="latent_dims"):
        compare(x, latent_dims=[1, 5])
    with pytest.raises(ValueError, match="models"):
        compare(x, models=["nope"])
    with pytest.raises(ValueError, match="distinct"):
        compare(x, models=["ppca", "ppca"])
    with pytest.raises(ValueError, match="model_kwargs"):
        compare(x, models=["ppca"], model_kwargs={"vae": {}})


@pytest.mark.skipif("vae" not in MODELS, reason="the VAE is not registered yet")
def test_compare_prefers_the_vae_on_nonlinear_data():
    x = nonlinear_data(500, 10, 1, seed=0).x
    ds = compare(
        x, models=["ppca", "vae"], latent_dims=[1], seed=0, num_samples=100, model_kwargs={"vae": {"progress": False}}
    )
    ll = ds["heldout_loglik"].sel(latent_dim=1)
    assert float(ll.sel(model="vae") - ll.sel(model="ppca")) > 5 * float(ds["heldout_loglik_se"].max())
    assert ds.attrs["chosen_model"] == "vae" and ds.attrs["chosen_latent_dim"] == 1
