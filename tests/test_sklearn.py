"""The factor models are scikit-learn estimators: Pipeline, clone, set_params, GridSearchCV and check_estimator."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.exceptions import NotFittedError as SklearnNotFittedError
from sklearn.model_selection import GridSearchCV
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler
from sklearn.utils import get_tags
from sklearn.utils.estimator_checks import parametrize_with_checks

from deconf.models import (
    MODELS, PPCA, VAE, DeepExponentialFamily, DeepMarkovModel, FactorModel, LinearGaussianSSM, NotFittedError,
    PoissonFactorization, make,
)  # fmt: skip

SMALL = {  # tiny fits: these tests are about the interface, not the quality of the fit
    "ppca": {},
    "vae": {"max_steps": 5, "hidden": (8,), "progress": False},
    "pf": {"max_steps": 5, "hidden": (8,), "progress": False},
    "def": {"max_steps": 5, "hidden": (8,), "layers": (2,), "progress": False},
    "lgssm": {"max_iter": 3, "progress": False},
    "dmm": {"max_steps": 5, "hidden": (8,), "rnn_dim": 8, "window_len": 10, "overshoot": 0, "progress": False},
}


def factor_data(n: int = 300, p: int = 8, k: int = 3, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, k)) @ rng.normal(size=(k, p)) * 2.0 + rng.normal(size=(n, p)) + 5.0


def fit_small(name: str, x: np.ndarray, **kw) -> FactorModel:
    m = make(name, latent_dim=2, **SMALL[name], **kw)
    data = np.round(np.abs(x)) if name in ("pf", "def") else x
    starts = np.arange(len(x)) % 50 == 0
    return m.fit(data, episode_starts=starts) if m.sequential else m.fit(data)


# ---------------------------------------------------------------------------------------------- make
def test_make_builds_from_a_name_and_clones_an_instance():
    m = make("PPCA", latent_dim=3, ddof=1)
    assert type(m) is PPCA and m.latent_dim == 3 and m.ddof == 1
    assert type(make("vae")) is VAE and make("vae").latent_dim == 1
    proto = VAE(2, hidden=(4,), lr=1e-3, max_steps=5, progress=False).fit(factor_data(60, 4, 1), seed=0)
    copy = make(proto, latent_dim=3)
    assert copy is not proto and not copy.is_fitted and proto.is_fitted and proto.latent_dim == 2
    assert copy.get_params() == {**proto.get_params(), "latent_dim": 3}
    with pytest.raises(ValueError, match="must be one of"):
        make("pca")
    with pytest.raises(TypeError, match="FactorModel instance"):
        make(3)
    with pytest.raises(TypeError, match="FactorModel instance"):
        make(StandardScaler())
    with pytest.raises(TypeError):
        make("ppca", no_such_parameter=1)  # the constructor's own error
    with pytest.raises(ValueError, match="no_such_parameter"):
        make(PPCA(), no_such_parameter=1)  # set_params' error
    # unlike the constructors (scikit-learn's rule), the factory validates at once: errors before any data
    with pytest.raises(ValueError, match="lr must be a positive number"):
        make("vae", lr=-1.0)
    with pytest.raises(ValueError, match="latent_dim must be at least 1"):
        make(PPCA(2), latent_dim=0)


# ---------------------------------------------------------------------------------------------- estimator API
def test_pipeline_fit_transform():
    x = factor_data()
    z = make_pipeline(StandardScaler(), PPCA(2)).fit_transform(x)
    assert z.shape == (300, 2)
    np.testing.assert_array_equal(z, PPCA(2).fit(StandardScaler().fit_transform(x)).transform(StandardScaler().fit_transform(x)))
    assert list(PPCA(2).fit(x).get_feature_names_out()) == ["ppca0", "ppca1"]


@pytest.mark.parametrize("name", sorted(MODELS))
def test_clone_and_set_params(name):
    x = factor_data(100, 5, 2)
    fitted = fit_small(name, x)
    copy = clone(fitted)
    assert type(copy) is type(fitted) and copy is not fitted and not copy.is_fitted
    assert copy.get_params() == fitted.get_params() == fitted.get_params(deep=True)
    refit = fit_small(name, x)  # the same hyperparameters and seed give the same numbers
    kw = {"episode_starts": np.arange(len(x)) % 50 == 0} if fitted.sequential else {}
    data = np.round(np.abs(x)) if name in ("pf", "def") else x
    np.testing.assert_array_equal(refit.posterior_mean(data, **kw), fitted.posterior_mean(data, **kw))
    assert copy.set_params(latent_dim=3) is copy and copy.latent_dim == 3 and fitted.latent_dim == 2
    with pytest.raises(ValueError, match="Invalid parameter"):
        copy.set_params(no_such_parameter=1)


def test_hyperparameters_are_validated_by_fit_not_by_the_constructor():
    x = factor_data(60, 4, 1)
    bad = VAE(2, lr=-1.0)  # scikit-learn's rule: the constructor only stores
    assert bad.get_params()["lr"] == -1.0
    with pytest.raises(ValueError, match="lr must be a positive number"):
        bad.fit(x)
    with pytest.raises(ValueError, match="ddof"):
        PPCA(1).set_params(ddof=3).fit(x)
    with pytest.raises(ValueError, match="hidden must hold positive integers"):
        DeepExponentialFamily(1, likelihood="normal", hidden=(0,)).fit(x)
    with pytest.raises(ValueError, match="window_len"):
        DeepMarkovModel(1, window_len=1).fit(x)
    with pytest.raises(ValueError, match="max_iter must be at least 1"):
        LinearGaussianSSM(1, max_iter=0).fit(x)


def test_unfitted_use_raises_scikit_learns_error():
    with pytest.raises(SklearnNotFittedError):
        PPCA(1).transform(np.zeros((3, 3)))
    assert issubclass(NotFittedError, RuntimeError)  # what it was before the models became estimators


def test_grid_search_picks_the_true_latent_dim_by_heldout_loglik():
    x = factor_data(600, 10, 3, seed=1)
    search = GridSearchCV(PPCA(), {"latent_dim": [1, 2, 3]}, cv=3).fit(x)
    assert search.best_params_ == {"latent_dim": 3}
    assert np.all(np.diff(search.cv_results_["mean_test_score"]) > 0)  # mean held-out log-likelihood rises to k=3
    # score is the mean log-likelihood of the rows
    best = search.best_estimator_
    assert best.score(x) == pytest.approx(float(np.mean(best.score_samples(x))))


def test_grid_values_still_save(tmp_path):
    """A numpy integer from a grid (np.arange) stays JSON-serialisable in the saved metadata."""
    m = PPCA(np.int64(2)).fit(factor_data(100, 5, 2))
    tensors, meta = m.state()
    assert json.loads(meta["params"])["latent_dim"] == 2
    back = PPCA.from_state(tensors, meta)
    np.testing.assert_array_equal(back.transform(factor_data(10, 5, 2)), m.transform(factor_data(10, 5, 2)))


def test_tags():
    assert get_tags(PoissonFactorization()).input_tags.positive_only  # counts
    assert not get_tags(PoissonFactorization(encode="quantile")).input_tags.positive_only
    assert get_tags(DeepExponentialFamily()).input_tags.positive_only
    assert not get_tags(DeepExponentialFamily(likelihood="normal")).input_tags.positive_only
    for m in (PPCA(), VAE()):
        tags = get_tags(m)
        assert not tags.target_tags.required and tags.transformer_tags is not None
        assert not tags.input_tags.positive_only and not tags.input_tags.allow_nan and not tags.input_tags.sparse


def test_input_errors_in_scikit_learns_words():
    """scikit-learn's wording (its checks match it) with deconf's advice; numbers stored as objects are numbers."""
    x = factor_data(50, 4, 1)
    m = PPCA(1).fit(x)
    cases = [
        (lambda: m.transform(x[:, :3]), ValueError, r"X has 3 features, but PPCA is expecting 4 features as input "
                                                    r"\(it was fitted on 4\); pass the same columns"),
        (lambda: m.posterior_mean(x[:, :3]), ValueError, "x has 3 features, but PPCA is expecting 4"),
        (lambda: m.score(x[:, :3]), ValueError, "X has 3 features, but PPCA"),
        (lambda: m.transform(x[0]), ValueError, r"Reshape your data: X.reshape\(-1, 1\)"),
        (lambda: PPCA(1).fit(np.empty((12, 0))), ValueError,
         r"X is empty: found array with 0 feature\(s\) \(shape=\(12, 0\)\) while a minimum of 2 is required"),
        (lambda: PPCA(1).fit(np.empty((0, 3))), ValueError, r"0 sample\(s\) \(shape=\(0, 3\)\)"),
        (lambda: PPCA(1).fit(x[:1]), ValueError, r"1 sample\(s\) .* at least 2 rows"),
        (lambda: PPCA(1).fit(x[:, :1]), ValueError, r"1 feature\(s\) .* at least 2 columns"),
        (lambda: PPCA(1).fit(x + 1j), ValueError, "Complex data not supported"),
        (lambda: PPCA(1).fit(np.array([["1.5", 2.0], [3.0, 4.0]], dtype=object)), TypeError, "holding str '1.5'"),
        (lambda: PPCA(1).fit(np.array([[True, 2.0], [3.0, 4.0]], dtype=object)), TypeError, "holding bool"),
        (lambda: PPCA(1).fit(np.array([[{}, 2.0], [3.0, 4.0]], dtype=object)), TypeError, "real numbers"),
        (lambda: PPCA(1).fit(np.where(np.eye(50, 4) > 0, np.nan, x)), ValueError, "NaN or inf in 4 row"),  # deconf's own
    ]
    for call, exc, match in cases:
        with pytest.raises(exc, match=match):
            call()
    np.testing.assert_array_equal(PPCA(1).fit(x.astype(object)).transform(x.astype(object)), m.transform(x))


# ---------------------------------------------------------------------------------------------- check_estimator
#: the checks that cannot apply, each with its reason; every other check passes (deconf's input errors use
#: scikit-learn's wording where its checks read them: test_input_errors_in_scikit_learns_words)
XFAIL = {
    # the closed-form fit (no missing entries) runs no EM iteration: n_iter_ == 0 by design (documented)
    PPCA: {"check_transformer_n_iter": "the closed-form fit takes 0 EM iterations (n_iter_ = 0, documented)"},
}
#: the SVI models' score_samples is an importance-sampling estimate whose draws come from one generator over
#: all rows (seeded 0), so a row's estimate depends on the other rows; and the DEF's float32 encoder output
#: differs by ~1 ulp with the batch's size (BLAS blocking), beyond the checks' rtol of 1e-7
SVI_XFAIL = {
    "check_methods_subset_invariance": "score_samples draws importance samples for all rows at once (and float32)",
    "check_methods_sample_order_invariance": "score_samples draws importance samples for all rows at once",
}


def expected_failed_checks(estimator: FactorModel) -> dict[str, str]:
    out = dict(XFAIL.get(type(estimator), {}))
    if not isinstance(estimator, PPCA):
        out.update(SVI_XFAIL)
    return out


# Every static model, in a configuration that takes real-valued data (scikit-learn's checks feed floats): PF
# bins them (encode="quantile"), DEF uses its normal likelihood. PF and DEF on raw counts need non-negative
# *integers*, which no input tag can request (positive_only gives non-negative floats), so those
# configurations are covered by the contract suite instead (tests/test_models_contract.py).
STATIC = [
    PPCA(),
    VAE(max_steps=3, hidden=(8,), progress=False),
    PoissonFactorization(encode="quantile", max_steps=3, hidden=(8,), progress=False),
    DeepExponentialFamily(likelihood="normal", layers=(2,), max_steps=3, hidden=(8,), progress=False),
]


@parametrize_with_checks(STATIC, expected_failed_checks=expected_failed_checks, xfail_strict=True)
def test_check_estimator(estimator, check):
    check(estimator)
