"""deconf.substitute: array kinds, bad input, save/load round trip and damaged files."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import xarray as xr
from safetensors.torch import save_file

import deconf
from deconf.models import PPCA


@pytest.fixture
def x():
    rng = np.random.default_rng(0)
    return rng.normal(size=(200, 2)) @ rng.normal(size=(2, 6)) + 0.3 * rng.normal(size=(200, 6))


def test_substitute_numpy(x):
    sub = deconf.substitute(x, latent_dim=2, check=False, seed=0)
    assert isinstance(sub.z, np.ndarray) and sub.z.shape == (200, 2)
    assert sub.augmented.shape == (200, 8)
    np.testing.assert_array_equal(sub.augmented[:, :6], x)
    np.testing.assert_array_equal(sub.z, PPCA(2).fit(x).posterior_mean(x))
    np.testing.assert_array_equal(sub.transform(x[:5]), sub.z[:5])
    assert sub.transform(x[0][None]).shape == (1, 2)
    assert sub.check is None


def test_substitute_torch_and_xarray_return_their_kind(x):
    t = torch.as_tensor(x, dtype=torch.float32)
    sub = deconf.substitute(t, latent_dim=1, check=False)
    assert isinstance(sub.z, torch.Tensor) and sub.z.dtype == torch.float32 and sub.z.shape == (200, 1)
    assert isinstance(sub.transform(t[:3]), torch.Tensor)
    da = xr.DataArray(x, dims=("time", "feature"), coords={"time": np.arange(200) * 0.1})
    sub = deconf.substitute(da, latent_dim=2, check=False)
    assert isinstance(sub.z, xr.DataArray) and sub.z.dims == ("time", "latent")
    np.testing.assert_array_equal(sub.z["time"].values, da["time"].values)
    assert sub.augmented.shape == (200, 8)


def test_same_seed_same_numbers(x):
    a = deconf.substitute(x, latent_dim=2, check=False, seed=3).z
    b = deconf.substitute(x, latent_dim=2, check=False, seed=3).z
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    "bad,exc,match",
    [
        (np.full((10, 3), np.nan), ValueError, "NaN or inf"),
        (np.array([[1.0, np.inf, 0.0], [0.0, 1.0, 2.0], [1.0, 1.0, 1.0]]), ValueError, "NaN or inf"),
        (np.zeros(10), ValueError, "2-D"),
        (np.zeros((2, 3, 4)), ValueError, "2-D"),
        (np.zeros((1, 5)), ValueError, "at least 2"),
        (np.zeros((10, 1)), ValueError, "at least 2 columns"),
        (np.zeros((0, 4)), ValueError, "empty"),
        (np.array([["a", "b"], ["c", "d"]]), TypeError, "real numbers"),
        ([[1, 2], [3]], TypeError, "array-like"),
    ],
)
def test_bad_obs_raise_clear_errors(bad, exc, match):
    with pytest.raises(exc, match=match):
        deconf.substitute(bad, latent_dim=1, check=False)


def test_bad_latent_dim_and_transform_width(x):
    with pytest.raises(ValueError, match="latent_dim"):
        deconf.substitute(x, latent_dim=0, check=False)
    with pytest.raises(ValueError, match="smaller than the number of features"):
        deconf.substitute(x, latent_dim=6, check=False)
    with pytest.raises(ValueError, match="model must be one of"):
        deconf.substitute(x, model="nope", check=False)
    sub = deconf.substitute(x, latent_dim=1, check=False)
    with pytest.raises(ValueError, match="fitted on 6"):
        sub.transform(x[:, :5])
    with pytest.raises(ValueError, match="NaN"):
        sub.transform(np.full((2, 6), np.nan))


def test_save_load_round_trip_is_exact(x, tmp_path):
    sub = deconf.substitute(x, latent_dim=2, check=False, seed=0)
    path = sub.save(tmp_path / "sub.safetensors")
    back = deconf.load(path)
    np.testing.assert_array_equal(back.z, sub.z)
    np.testing.assert_array_equal(back.obs, sub.obs)
    np.testing.assert_array_equal(back.transform(x), sub.transform(x))
    np.testing.assert_array_equal(back.model.components_, sub.model.components_)
    assert back.model.get_params() == sub.model.get_params()
    model_path = deconf.save_model(sub.model, tmp_path / "m.safetensors")
    m = deconf.load(model_path)
    assert isinstance(m, PPCA)
    np.testing.assert_array_equal(m.score_samples(x), sub.model.score_samples(x))
    with pytest.raises(ValueError, match="training data"):
        m.sample_posterior_predictive(2)


def test_load_rejects_corrupt_foreign_and_future_files(x, tmp_path):
    sub = deconf.substitute(x, latent_dim=1, check=False)
    good = sub.save(tmp_path / "good.safetensors").read_bytes()
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="not a readable deconf file"):
        deconf.load(corrupt)
    garbage = tmp_path / "garbage.bin"
    garbage.write_bytes(b"\x80\x04K\x01.")  # a pickle
    with pytest.raises(ValueError, match="not a readable"):
        deconf.load(garbage)
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(3)}, str(foreign), metadata={"format": "pt"})
    with pytest.raises(ValueError, match="not a deconf file"):
        deconf.load(foreign)
    future = tmp_path / "future.safetensors"
    save_file({"w": torch.zeros(3)}, str(future), metadata={"format": "deconf", "format_version": "99"})
    with pytest.raises(ValueError, match="format version"):
        deconf.load(future)
    with pytest.raises(FileNotFoundError):
        deconf.load(tmp_path / "missing.safetensors")


def test_load_rejects_tampered_shapes(x, tmp_path):
    from deconf import io

    sub = deconf.substitute(x, latent_dim=2, check=False)
    tensors, meta = io.read(sub.save(tmp_path / "s.safetensors"))
    tensors["model.W_"] = tensors["model.W_"][:, :1].contiguous()
    io.write(tmp_path / "bad.safetensors", tensors, meta)
    with pytest.raises(ValueError, match="shape"):
        deconf.load(tmp_path / "bad.safetensors")
    meta2 = dict(meta, **{"model.kind": "mystery"})
    io.write(tmp_path / "bad2.safetensors", tensors, meta2)
    with pytest.raises(ValueError, match="unknown"):
        deconf.load(tmp_path / "bad2.safetensors")
    meta3 = dict(meta, **{"model.params": json.dumps({"latent_dim": 2, "bogus": 1})})
    io.write(tmp_path / "bad3.safetensors", tensors, meta3)
    with pytest.raises(ValueError, match="invalid metadata"):
        deconf.load(tmp_path / "bad3.safetensors")
