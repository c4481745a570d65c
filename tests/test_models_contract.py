"""One suite over every factor model (PPCA, VAE, PF, DEF): the FactorModel contract, tiny settings."""

from __future__ import annotations

import json

import numpy as np
import pyro
import pytest
import torch

import deconf
from deconf.models import MODELS, PPCA, VAE, DeepExponentialFamily, NotFittedError, PoissonFactorization
from deconf.testing import poisson_factor_data, ppca_data

N, P, K = 120, 6, 2
FAST = dict(max_steps=150, progress=False, batch_size=64)

#: name -> (factory, kind of data)
CASES = {
    "ppca": (lambda: PPCA(K), "real"),
    "vae": (lambda: VAE(K, hidden=(16,), **FAST), "real"),
    "pf": (lambda: PoissonFactorization(K, hidden=(16,), **FAST), "counts"),
    "def": (lambda: DeepExponentialFamily(K, layers=(3,), hidden=(16,), **FAST), "counts"),
    "def_normal": (lambda: DeepExponentialFamily(K, layers=(3,), likelihood="normal", hidden=(16,), **FAST), "real"),
}
SVI = [c for c in CASES if c != "ppca"]


@pytest.fixture(autouse=True, scope="module")
def _one_thread_pyro_validation():
    """Small tensors: one thread is much faster on a shared machine; Pyro's validation is on in tests."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    pyro.enable_validation(True)
    yield
    torch.set_num_threads(threads)


def data(kind: str, seed: int = 0) -> np.ndarray:
    if kind == "counts":
        return poisson_factor_data(N, P, K, seed=seed, shape=1.0, rate=1.0).x
    return ppca_data(N, P, K, seed=seed).x


@pytest.fixture(scope="module")
def fitted():
    pyro.enable_validation(True)
    out = {}
    for name, (make, kind) in CASES.items():
        x = data(kind)
        out[name] = (make().fit(x, seed=0), x)
    return out


def test_registry_holds_every_model():
    assert {"ppca", "vae", "pf", "def"} <= set(MODELS)
    for kind, cls in MODELS.items():
        assert cls.kind == kind


@pytest.mark.parametrize("name", CASES)
def test_fit_returns_self_and_shapes(name, fitted):
    make, kind = CASES[name]
    m, x = fitted[name]
    s, n_new = 3, 7
    assert isinstance(m, type(make())) and m.is_fitted and m.n_features_in_ == P
    assert m.posterior_mean(x).shape == (N, K)
    assert m.transform(x[:n_new]).shape == (n_new, K)
    z = m.sample_latent(x[:n_new], s, seed=1)
    assert z.shape == (s, n_new, K) and z.dtype == np.float64
    assert m.log_prob_obs(x[:n_new], z).shape == (s, n_new, P)
    assert m.sample_obs(z, seed=2).shape == (s, n_new, P)
    assert m.sample_posterior_predictive(2, seed=0).shape == (2, N, P)
    ss = m.score_samples(x)
    assert ss.shape == (N,) and np.isfinite(ss).all()
    assert np.isfinite(m.score(x))
    if kind == "counts" or name == "pf":
        assert (m.posterior_mean(x) > 0).all()  # gamma factors are positive


@pytest.mark.parametrize("name", CASES)
def test_same_seed_same_numbers(name, fitted):
    make, kind = CASES[name]
    m, x = fitted[name]
    again = make().fit(x, seed=0)
    np.testing.assert_array_equal(m.posterior_mean(x), again.posterior_mean(x))
    np.testing.assert_array_equal(m.score_samples(x), again.score_samples(x))
    np.testing.assert_array_equal(m.sample_latent(x, 2, seed=5), again.sample_latent(x, 2, seed=5))
    z = m.sample_latent(x, 2, seed=5)
    np.testing.assert_array_equal(m.sample_obs(z, seed=3), m.sample_obs(z, seed=3))
    if name != "ppca":  # PPCA is exact; the SVI fits depend on the seed
        other = make().fit(x, seed=1)
        assert not np.array_equal(m.posterior_mean(x), other.posterior_mean(x))
        assert not np.array_equal(m.sample_latent(x, 2, seed=5), m.sample_latent(x, 2, seed=6))


@pytest.mark.parametrize("name", CASES)
def test_sampling_leaves_global_rng_alone(name, fitted):
    m, x = fitted[name]
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    m.sample_latent(x, 2, seed=0)
    m.sample_obs(m.sample_latent(x, 2, seed=0), seed=0)
    m.score_samples(x)
    torch.testing.assert_close(torch.rand(3), expected)


@pytest.mark.parametrize("name", CASES)
def test_error_before_fit(name):
    make, kind = CASES[name]
    m = make()
    x = data(kind)
    for call in (
        lambda: m.posterior_mean(x),
        lambda: m.sample_latent(x, 2),
        lambda: m.sample_obs(np.zeros((1, 3, K))),
        lambda: m.score_samples(x),
        lambda: m.sample_posterior_predictive(2),
        lambda: m.state(),
    ):
        with pytest.raises(NotFittedError):
            call()


@pytest.mark.parametrize("name", CASES)
def test_save_load_round_trip(name, fitted, tmp_path):
    m, x = fitted[name]
    path = deconf.save_model(m, tmp_path / f"{name}.deconf")
    back = deconf.load(path)
    assert type(back) is type(m) and back.get_params() == m.get_params()
    np.testing.assert_array_equal(back.posterior_mean(x), m.posterior_mean(x))
    np.testing.assert_array_equal(back.score_samples(x), m.score_samples(x))
    z = m.sample_latent(x[:5], 2, seed=0)
    np.testing.assert_array_equal(back.sample_latent(x[:5], 2, seed=0), z)
    np.testing.assert_array_equal(back.log_prob_obs(x[:5], z), m.log_prob_obs(x[:5], z))
    np.testing.assert_array_equal(back.sample_obs(z, seed=1), m.sample_obs(z, seed=1))
    json.dumps(m.get_params())  # hyperparameters are JSON-serialisable (tuples become lists and back)


@pytest.mark.parametrize("name", SVI)
def test_load_rejects_wrong_shapes(name, fitted):
    m, _ = fitted[name]
    tensors, meta = m.state()
    key = next(k for k in tensors if k.startswith("net.encoder"))
    bad = dict(tensors, **{key: torch.zeros(1, 1)})
    with pytest.raises(ValueError, match="shape"):
        type(m).from_state(bad, meta)
    missing = {k: v for k, v in tensors.items() if k != key}
    with pytest.raises(ValueError, match="lacks"):
        type(m).from_state(missing, meta)


@pytest.mark.parametrize("name", CASES)
def test_bad_inputs(name, fitted):
    make, kind = CASES[name]
    m, x = fitted[name]
    with pytest.raises(ValueError):
        make().fit(x[:, 0])  # 1-D
    with pytest.raises(ValueError):
        make().fit(x[:1])  # one row
    with pytest.raises(TypeError):
        make().fit(np.full((4, P), "a"))
    bad = x.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        make().fit(bad)
    with pytest.raises(ValueError):
        m.posterior_mean(x[:, :-1])  # wrong width
    with pytest.raises(ValueError):
        make().fit(x, mask=np.ones((N, P + 1), bool))
    with pytest.raises(ValueError):
        type(make())(0)
    if name != "ppca":
        with pytest.raises(ValueError):
            type(make())(K, lr=-1.0)
        with pytest.raises(ValueError):
            type(make())(K, batch_size=0)


@pytest.mark.parametrize("name", CASES)
def test_missing_entries(name):
    """fit(x, mask) then the held-out check's calls: posterior draws from each row's observed entries only."""
    make, kind = CASES[name]
    x = data(kind)
    rng = np.random.default_rng(0)
    mask = rng.random(x.shape) > 0.2
    mask[:, 0] = True
    xm = np.where(mask, x, np.nan)
    m = make().fit(xm, mask=mask, seed=0)
    z = m.sample_latent(xm, 4, mask=mask, seed=0)
    assert z.shape == (4, N, K) and np.isfinite(z).all()
    lp = m.log_prob_obs(x, z)
    assert lp.shape == (4, N, P) and np.isfinite(lp).all()
    assert np.isfinite(m.score_samples(xm, mask=mask)).all()
    # the held-out entries do not change the posterior
    x2 = np.where(mask, x, 1.0 if kind == "counts" else 123.0)
    np.testing.assert_allclose(m.posterior_mean(x2, mask=mask), m.posterior_mean(xm, mask=mask))


@pytest.mark.parametrize("name", SVI)
def test_fitted_models_do_not_share_parameters(name):
    make, kind = CASES[name]
    store = pyro.get_param_store()
    store.clear()
    a = make().fit(data(kind, 0), seed=0)
    x0 = data(kind, 0)
    before = a.posterior_mean(x0)
    b = make().fit(data(kind, 1), seed=0)
    np.testing.assert_array_equal(a.posterior_mean(x0), before)  # fitting b did not touch a
    assert not np.array_equal(b.posterior_mean(x0), before)
    pa, pb = dict(a.net_.named_parameters()), dict(b.net_.named_parameters())
    assert all(pa[k].data_ptr() != pb[k].data_ptr() for k in pa)
    assert len(store) == 0  # nothing leaks into Pyro's global parameter store


@pytest.mark.parametrize("name", CASES)
def test_pyro_model_and_guide_with_predictive(name, fitted):
    m, x = fitted[name]
    pred = pyro.infer.Predictive(m.model, guide=m.guide, num_samples=3)
    out = pred(num_rows=5)
    assert out["obs"].shape[-2:] == (5, P) and out["z"].shape[-2:] == (5, K)
    xt = torch.as_tensor(x[:5], dtype=m.dtype)
    tr = pyro.poutine.trace(m.guide).get_trace(xt)
    assert tr.nodes["z"]["value"].shape == (5, K)


@pytest.mark.parametrize("name", ["ppca", "vae", "pf", "def"])
def test_substitute_with_every_model(name):
    make, kind = CASES[name]
    x = data(kind)
    kw = {} if name == "ppca" else dict(max_steps=50, progress=False)
    sub = deconf.substitute(x, model=name, latent_dim=K, check=False, seed=0, **kw)
    assert sub.z.shape == (N, K) and sub.augmented.shape == (N, P + K)
    assert sub.transform(x[:3]).shape == (3, K)


@pytest.mark.parametrize("name", SVI)
def test_losses_and_progress(name, fitted, capsys):
    m, x = fitted[name]
    assert len(m.losses_) == m.n_iter_ <= 150 and np.isfinite(m.losses_).all()
    assert np.mean(m.losses_[-20:]) < np.mean(m.losses_[:20])  # the ELBO went up
