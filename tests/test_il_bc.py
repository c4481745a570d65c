"""Behavioral cloning policy: standardization, masks, fitting a known map, save/load."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deconf.il.bc import BCPolicy, load_policy, train_bc


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, 3)) * [1.0, 10.0, 0.1] + [0.0, 50.0, -3.0]
    y = np.tanh(np.c_[x[:, 0] + 0.1 * (x[:, 1] - 50), 10 * (x[:, 2] + 3)])
    return x, y


def test_fits_a_known_map_and_standardizes(data):
    x, y = data
    pol = train_bc(x, y, epochs=20, hidden=(64, 64), seed=0, progress=False)
    np.testing.assert_allclose(pol.input_mean.numpy(), x.mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(pol.input_std.numpy(), x.std(0, ddof=1), rtol=1e-4)
    mse = np.mean((pol.predict(x) - y) ** 2)
    assert mse < 0.01 * y.var(0).sum()
    assert pol.predict(x[0]).shape == (2,)


def test_graph_conditioned_mask_hides_columns(data):
    x, y = data
    pol = train_bc(x, y, epochs=3, hidden=(32,), seed=0, graph_conditioned=True, progress=False)
    x2 = x[:50].copy()
    x2[:, 1] += 100.0
    mask = np.array([1.0, 0.0, 1.0])
    np.testing.assert_allclose(pol.predict(x[:50], mask=mask), pol.predict(x2, mask=mask), atol=1e-6)
    assert not np.allclose(pol.predict(x[:50]), pol.predict(x2))  # default mask: all ones
    np.testing.assert_allclose(pol.predict(x[:50]), pol.predict(x[:50], mask=np.ones(3)))
    rows = np.array([[1.0, 0.0, 1.0], [1.0, 1.0, 1.0]])  # one mask per row
    np.testing.assert_allclose(pol.predict(x[:2], mask=rows)[0], pol.predict(x[:1], mask=mask)[0], atol=1e-6)
    np.testing.assert_allclose(pol.predict(x[:2], mask=rows)[1], pol.predict(x[1:2])[0], atol=1e-6)
    with pytest.raises(ValueError):
        pol.predict(x[:5], mask=np.ones(2))


def test_plain_policy_rejects_mask_and_bad_shapes(data):
    x, y = data
    pol = BCPolicy(3, 2)
    with pytest.raises(ValueError):
        pol.predict(x[:3], mask=np.ones(3))
    with pytest.raises(ValueError):
        pol.predict(x[:3, :2])
    with pytest.raises(ValueError):
        train_bc(x, y[:10], epochs=1, progress=False)


def test_save_load_round_trip(tmp_path, data):
    x, y = data
    pol = train_bc(x, y, epochs=1, hidden=(16,), seed=1, graph_conditioned=True, progress=False)
    pol.save(tmp_path / "bc.safetensors")
    back = load_policy(tmp_path / "bc.safetensors")
    assert back.graph_conditioned and back.hidden == (16,)
    for (k, v), v2 in zip(pol.state_dict().items(), back.state_dict().values(), strict=True):
        assert torch.equal(v, v2), k
    (tmp_path / "junk.safetensors").write_bytes(b"not a file")
    with pytest.raises(Exception):
        load_policy(tmp_path / "junk.safetensors")
