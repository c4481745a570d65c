"""Behavioral cloning policy: standardization, masks, fitting a known map, save/load."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deconf.il.bc import BCPolicy, load_policy, refit_bc, train_bc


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


def test_robust_preset_tanh_output_is_bounded(data):
    x, y = data
    pol = train_bc(x, 3 * y, epochs=2, hidden=(16,), seed=0, robust=True, progress=False)
    assert pol.output == "tanh" and pol.members == 3
    np.testing.assert_allclose(pol.action_scale.numpy(), np.abs(3 * y).max(0), rtol=1e-6)
    far = pol.predict(x[:20] * 1e3)
    assert np.all(np.abs(far) <= pol.action_scale.numpy() + 1e-6)
    lin = train_bc(x, y, epochs=2, hidden=(16,), seed=0, robust=True, output="linear", progress=False)
    assert lin.output == "linear"


def test_groups_sample_one_bit_per_group(data):
    x, y = data
    pol = train_bc(x, y, epochs=3, hidden=(32,), seed=0, graph_conditioned=True, groups=[[0, 2], [1]],
                   progress=False)
    assert pol.groups == ((0, 2), (1,))
    x2 = x[:20].copy()
    x2[:, [0, 2]] += 5.0
    np.testing.assert_allclose(pol.predict(x[:20], mask=[0, 1, 0]), pol.predict(x2, mask=[0, 1, 0]), atol=1e-6)
    with pytest.raises(ValueError):
        train_bc(x, y, epochs=1, graph_conditioned=True, groups=[[0], [1]], progress=False)  # not a partition


def test_refit_uses_only_the_chosen_columns(data):
    x, y = data
    pol = refit_bc(x, y, np.array([1, 0, 1]), epochs=2, hidden=(16,), seed=0, progress=False)
    assert pol.columns == (0, 2) and not pol.graph_conditioned and pol.input_dim == 3
    x2 = x[:30].copy()
    x2[:, 1] = 1e6
    np.testing.assert_array_equal(pol.predict(x[:30]), pol.predict(x2))


def test_checkpoint_selection_and_ensemble(data):
    x, y = data
    ep = np.repeat(np.arange(10), 200)
    pol = train_bc(x, y, epochs=4, hidden=(16,), seed=0, val_frac=0.2, episode_ids=ep, members=2,
                   input_noise=0.05, progress=False)
    assert pol.val_losses_.shape == (4,) and pol.members == 2
    ens = torch.stack([net((torch.as_tensor(x[:5], dtype=torch.float32) - pol.input_mean) / pol.input_std)
                       for net in pol.nets]).mean(0)
    np.testing.assert_allclose(pol.predict(x[:5]), ens.detach().numpy(), atol=1e-6)
    with pytest.raises(ValueError):
        train_bc(x, y, epochs=1, val_frac=0.2, progress=False)  # no episode ids


def test_save_load_v2_fields_and_v1_files(tmp_path, data):
    from safetensors.torch import save_file

    x, y = data
    pol = train_bc(x, y, epochs=1, hidden=(8,), seed=0, robust=True, members=2, columns=[0, 2],
                   graph_conditioned=True, groups=[[0], [1]], progress=False)
    pol.save(tmp_path / "v2.safetensors")
    back = load_policy(tmp_path / "v2.safetensors")
    assert (back.output, back.members, back.columns, back.groups) == ("tanh", 2, (0, 2), ((0,), (1,)))
    np.testing.assert_array_equal(back.predict(x[:7]), pol.predict(x[:7]))
    old = BCPolicy(3, 2, (8,))  # a version-1 file: one linear net stored as "net.*"
    state = {k.replace("nets.0.", "net."): v for k, v in old.state_dict().items() if k != "action_scale"}
    save_file(state, str(tmp_path / "v1.safetensors"),
              metadata={"format": "deconf.bc", "version": "1", "input_dim": "3", "action_dim": "2",
                        "hidden": "[8]", "graph_conditioned": "false"})
    v1 = load_policy(tmp_path / "v1.safetensors")
    np.testing.assert_array_equal(v1.predict(x[:4]), old.eval().predict(x[:4]))


def test_a_bc_config_passed_whole_is_the_keywords_bit_for_bit():
    """``train_bc(x, y, BCConfig.robust(...))`` trains the very policy the keywords describe; keywords override
    a config's fields; the fields are checked once, in BCConfig, with the keywords' messages."""
    from deconf.il.bc import ROBUST_BC, BCConfig

    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(120, 3)), rng.uniform(-1, 1, size=(120, 2))
    kw = {"epochs": 2, "hidden": (16,), "seed": 1, "progress": False}
    by_keywords = train_bc(x, y, robust=True, **kw)
    by_config = train_bc(x, y, BCConfig.robust(epochs=2, hidden=(16,)), seed=1, progress=False)
    np.testing.assert_array_equal(by_keywords.predict(x), by_config.predict(x))
    override = train_bc(x, y, config=BCConfig.robust(epochs=5, hidden=(16,)), epochs=2, seed=1, progress=False)
    np.testing.assert_array_equal(override.predict(x), by_config.predict(x))
    assert ROBUST_BC == BCConfig.robust() and (ROBUST_BC.members, ROBUST_BC.output) == (3, "tanh")
    assert BCConfig(hidden=[8, np.int64(4)]).hidden == (8, 4)
    with pytest.raises(ValueError, match="epochs must be at least 1"):
        BCConfig(epochs=0)
    with pytest.raises(ValueError, match="config or robust, not both"):
        train_bc(x, y, BCConfig(), robust=True)
    with pytest.raises(TypeError, match="no setting epoch"):
        BCConfig.from_kwargs(epoch=3)
