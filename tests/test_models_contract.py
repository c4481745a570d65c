"""One suite over every factor model (PPCA, VAE, PF, DEF, LGSSM, DMM): the FactorModel contract through the public
checker :func:`deconf.testing.check_factor_model` (one test per check and model, tiny settings), and tests that the
checker catches broken models."""

from __future__ import annotations

import numpy as np
import pytest

import deconf
from deconf.models import (MODELS, PPCA, VAE, DeepExponentialFamily, DeepMarkovModel, LinearGaussianSSM,
                           PoissonFactorization)  # fmt: skip
from deconf.testing import check_factor_model, factor_model_checks, lgssm_data, poisson_factor_data, ppca_data

N, P, K = 120, 6, 2
FAST = dict(max_steps=150, progress=False, batch_size=64)
DMM_FAST = dict(hidden=(16,), rnn_dim=16, window_len=10, batch_size=8, max_steps=30, progress=False)

#: name -> (factory, kind of data)
CASES = {
    "ppca": (lambda: PPCA(K), "real"),
    "vae": (lambda: VAE(K, hidden=(16,), **FAST), "real"),
    "pf": (lambda: PoissonFactorization(K, hidden=(16,), **FAST), "counts"),
    "def": (lambda: DeepExponentialFamily(K, layers=(3,), hidden=(16,), **FAST), "counts"),
    "def_normal": (lambda: DeepExponentialFamily(K, layers=(3,), likelihood="normal", hidden=(16,), **FAST), "real"),
    "lgssm": (lambda: LinearGaussianSSM(K, max_iter=10, progress=False), "episodes"),
    "dmm": (lambda: DeepMarkovModel(K, **DMM_FAST), "episodes"),
}


def data(kind: str, seed: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
    """(x, episode_starts): 120 rows of 6 columns, or 100 rows of 4 columns in episodes of 25, 25, 10, 15, 25 rows."""
    if kind == "counts":
        return poisson_factor_data(N, P, K, seed=seed, shape=1.0, rate=1.0).x, None
    if kind == "episodes":
        ep = lgssm_data(4, 25, 4, K, seed=seed)
        starts = ep.episode_starts.copy()
        starts[60] = True  # unequal lengths: the sequence models pad
        return ep.x, starts
    return ppca_data(N, P, K, seed=seed).x, None


def _checks(name: str) -> dict:
    make, kind = CASES[name]
    x, starts = data(kind)
    return dict(factor_model_checks(make, x, episode_starts=starts))


#: name -> check name -> check; each model is fitted once (lazily, by its first check) and shared by its checks
CHECKS = {name: _checks(name) for name in CASES}


@pytest.mark.parametrize("name,check", [(n, c) for n, checks in CHECKS.items() for c in checks])
def test_contract(name, check):
    CHECKS[name][check]()


def test_every_model_and_every_check_is_covered():
    assert set(MODELS) == {type(make()).kind for make, _ in CASES.values()}
    static, sequence = set(CHECKS["ppca"]), set(CHECKS["lgssm"])
    assert static < sequence and sequence - static == {"episode_starts", "online_filter", "causality"}
    assert all(set(c) == (sequence if CASES[n][1] == "episodes" else static) for n, c in CHECKS.items())


def test_registry_holds_every_model():
    assert {"ppca", "vae", "pf", "def", "lgssm", "dmm"} <= set(MODELS)
    for kind, cls in MODELS.items():
        assert cls.kind == kind
    assert LinearGaussianSSM.sequential and DeepMarkovModel.sequential and not PPCA.sequential


@pytest.mark.parametrize("name", ["pf", "def"])
def test_gamma_factors_are_positive(name):
    make, kind = CASES[name]
    x, _ = data(kind)
    m = type(make())(**{**make().get_params(), "max_steps": 50}).fit(x, seed=0)
    assert (m.posterior_mean(x) > 0).all()


@pytest.mark.parametrize("name", ["ppca", "vae", "pf", "def"])
def test_substitute_with_every_model(name):
    make, kind = CASES[name]
    x, _ = data(kind)
    kw = {} if name == "ppca" else dict(max_steps=50, progress=False)
    sub = deconf.substitute(x, model=name, latent_dim=K, check=False, seed=0, **kw)
    assert sub.z.shape == (N, K) and sub.augmented.shape == (N, P + K)
    assert sub.transform(x[:3]).shape == (3, K)


# ---------------------------------------------------------------------------------------------- the checker itself
def test_checker_takes_a_factory_a_class_or_an_instance():
    x, _ = data("real")
    check_factor_model(PPCA, x)  # PPCA() has latent_dim 1
    check_factor_model(PPCA(2), x, checks=["init", "shapes_and_dtypes", "save_load_round_trip"])
    check_factor_model(PPCA(2).fit(x), x, checks=["init", "fit_returns_self"])  # a fitted instance is copied unfitted


def test_ppca_with_one_factor_round_trips_exactly():
    # found by the checker: a loaded PPCA(1) held W_ in another memory layout than the fit, and its matmuls rounded
    # 1 ulp differently; loading now restores the fit's layout
    PPCA(1).fit(data("real")[0])  # the full checker, not a subset
    check_factor_model(PPCA(1), data("real")[0])


def test_checker_rejects_unknown_checks_and_unusable_arguments():
    x, starts = data("episodes")
    with pytest.raises(ValueError, match="unknown checks"):
        check_factor_model(PPCA, x, checks=["shapes"])
    with pytest.raises(TypeError, match="FactorModel"):
        check_factor_model(lambda: object(), x)
    with pytest.raises(ValueError, match="episode_starts is for sequence models"):
        check_factor_model(PPCA, x, episode_starts=starts)
    with pytest.raises(ValueError, match="2-D"):
        check_factor_model(PPCA, x[:, 0])


class WrongShape(PPCA):
    """posterior_mean drops a latent column."""

    def posterior_mean(self, x, **kw):
        return super().posterior_mean(x, **kw)[:, :-1]


class SeedIgnoredInFit(VAE):
    """Every fit uses seed 0."""

    def fit(self, x, *args, seed=0, **kw):
        return super().fit(x, *args, seed=0, **kw)


class SeedIgnoredInDraws(PPCA):
    def sample_latent(self, x, num_samples, *, seed=0, **kw):
        return super().sample_latent(x, num_samples, seed=0, **kw)


class MaskIgnored(PPCA):
    """posterior_mean forgets the mask (NaN read as 0): the unobserved entries' values then move the posterior."""

    def posterior_mean(self, x, *, mask=None):
        return super().posterior_mean(np.nan_to_num(np.asarray(x, dtype=float)))


class NoNotFittedError(PPCA):
    def posterior_mean(self, x, **kw):
        return np.zeros((len(x), self.latent_dim)) if not self.is_fitted else super().posterior_mean(x, **kw)


class LossySave(PPCA):
    """Saves its loadings in float16, so a loaded copy gives other numbers."""

    def state(self):
        tensors, meta = super().state()
        return {**tensors, "W_": tensors["W_"].half().to(tensors["W_"].dtype)}, meta


class Smoother(LinearGaussianSSM):
    """Returns the smoothed means as its 'filtered' ones: not causal, and not what the online filter gives."""

    def posterior_mean(self, x, **kw):
        return self.smoothed_mean(x, **kw)


@pytest.mark.parametrize(
    "make,kind,check,message",
    [
        (lambda: WrongShape(K), "real", "shapes_and_dtypes", "posterior_mean returned shape (120, 1), expected (120, 2)"),
        (lambda: SeedIgnoredInFit(K, hidden=(16,), max_steps=20, progress=False), "real", "seeds_reproduce", "fit ignores its seed"),
        (lambda: SeedIgnoredInDraws(K), "real", "seeds_reproduce", "sample_latent ignores its seed"),
        (lambda: MaskIgnored(K), "real", "mask_handling", "unobserved entries' values changed posterior_mean"),
        (lambda: NoNotFittedError(K), "real", "not_fitted_error", "posterior_mean before fit: expected NotFittedError"),
        (lambda: LossySave(K), "real", "save_load_round_trip", "from_state(*m.state()): posterior_mean differs"),
        (lambda: Smoother(K, max_iter=5, progress=False), "episodes", "causality", "before t changed"),
        (lambda: Smoother(K, max_iter=5, progress=False), "episodes", "online_filter", "not the offline filtered mean"),
    ],
    ids=["wrong-shape", "fit-seed-ignored", "draw-seed-ignored", "mask-ignored", "no-not-fitted-error", "lossy-save",
         "smoother-not-causal", "smoother-not-online"],
)  # fmt: skip
def test_checker_catches_a_broken_model(make, kind, check, message):
    x, starts = data(kind)
    model = make()
    with pytest.raises(AssertionError, match=f"check '{check}' failed for {type(model).__name__}") as info:
        check_factor_model(make, x, episode_starts=starts, checks=[check])
    assert message in str(info.value)
    with pytest.raises(AssertionError):  # the whole checker fails too (a subclass is not in the registry either)
        check_factor_model(make, x, episode_starts=starts)
    parent = type(model).__mro__[1]
    check_factor_model(lambda: parent(**model.get_params()), x, episode_starts=starts, checks=[check])  # it passes
