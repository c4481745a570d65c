"""BC ensembles trained as one batched network (StackedMembers): the one-by-one numbers where the host allows it,
the same learning otherwise."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deconf.il.bc import BCPolicy, StackedMembers, batched_is_exact, train_bc


def _data(n: int = 1200, d: int = 13, a: int = 3, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d)).astype(np.float32)
    w = rng.normal(size=(d, a)) / np.sqrt(d)
    y = np.tanh(2 * x @ w + 0.05 * rng.normal(size=(n, a))).astype(np.float32)
    return x, y


def _equal(p: BCPolicy, q: BCPolicy) -> bool:
    a, b = p.state_dict(), q.state_dict()
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("settings", [
    {},
    {"graph_conditioned": True, "groups": [list(range(10)), [10, 11, 12]]},
    {"input_noise": 0.1, "batch_size": 100},
    {"columns": [0, 3, 12]},
], ids=["plain", "graph-groups", "noise", "columns"])
def test_the_default_ensemble_fit_is_the_one_by_one_fit_bit_for_bit(settings):
    """Whatever the host's kernels do, the default gives the members-one-by-one numbers (the study's results
    depend on it): batched where that is exact, one by one otherwise."""
    x, y = _data()
    kw = {"epochs": 2, "robust": True, "seed": 4, "progress": False, **settings}
    assert _equal(train_bc(x, y, **kw), train_bc(x, y, batched=False, **kw))


def test_where_the_check_passes_the_batched_fit_is_exact():
    x, y = _data()
    kw = {"epochs": 2, "robust": True, "seed": 1, "progress": False}
    policy = train_bc(x, y, batched=False, **kw)
    sizes = [256, len(x) % 256]
    if not batched_is_exact(policy, sizes, "adamw", 1e-3, 1e-4):
        pytest.skip("this host's batched matrix kernels round differently for these shapes")
    assert _equal(train_bc(x, y, batched=True, **kw), policy)


@pytest.mark.parametrize("a", [3, 6])
def test_each_member_learns_as_a_single_network_does(a):
    """Forced batching (also where it is not exact: 6 actions) gives each member the loss curve of a single
    network of the same recipe, within 0.1% (another seed is 5-12% off); member 0 follows the single network."""
    x, y = _data(a=a)
    kw = {"epochs": 6, "robust": True, "seed": 2, "progress": False}
    single = train_bc(x, y, members=1, **kw).train_losses_[:, 0]
    ensemble = train_bc(x, y, batched=True, **kw)
    one_by_one = train_bc(x, y, batched=False, **kw)
    assert ensemble.train_losses_.shape == (6, 3)
    np.testing.assert_allclose(ensemble.train_losses_[:, 0], single, rtol=1e-3)
    np.testing.assert_allclose(ensemble.train_losses_, one_by_one.train_losses_, rtol=1e-3)
    for m in range(3):  # every member learns: its last epoch is well below its first
        assert ensemble.train_losses_[-1, m] < 0.5 * ensemble.train_losses_[0, m]
    pred = ensemble.predict(x)
    assert np.mean((pred - y) ** 2) < 0.2 * y.var(0).sum()


def test_stacked_members_forward_and_write_back():
    torch.manual_seed(0)
    policy = BCPolicy(5, 2, (16, 8), output="tanh", members=3)
    stacked = StackedMembers(policy)
    x = torch.randn(7, 5)
    torch.testing.assert_close(stacked.members_forward(x), policy.members_forward(x))
    assert [tuple(t.shape) for t in stacked.parameters()] == [(3, 16, 5), (3, 16), (3, 8, 16), (3, 8), (3, 2, 8),
                                                              (3, 2)]
    with torch.no_grad():
        stacked.weights[1].add_(1.0)
    stacked.write_back()
    assert torch.equal(policy.nets[2][2].weight, stacked.weights[1][2])


def test_batched_must_be_a_flag():
    x, y = _data(n=50)
    with pytest.raises(TypeError, match="batched must be True or False"):
        train_bc(x, y, epochs=1, batched="yes", progress=False)


def test_dagger_fits_through_fit_and_round_zero_is_a_plain_bc_of_the_demonstrations(copycat_demos):
    """DAgger's round 0 is given the demonstrations as passed, so a train_bc memo can share it with plain BC; it is
    the fit of the float32 copies DAgger used to pass, bit for bit, and the result does not depend on ``fit``."""
    from deconf.il.copycat import ENV_ID, LEAK_DROP_DIMS, CopycatExpert
    from deconf.il.dagger import dagger
    from deconf.il.envs import make_env

    x, y = copycat_demos.inputs(LEAK_DROP_DIMS, prev_action=True), copycat_demos.actions
    seen = []

    def fit(inputs, actions, **kw):
        seen.append(inputs)
        return train_bc(inputs, actions, **kw)

    kw = {"epochs": 2, "hidden": (32, 32)}
    run = {"iterations": 1, "episodes_per_iteration": 2, "expert_labels": 60, "seed": 0, "train_kwargs": kw}
    env = lambda: make_env(ENV_ID, drop_dims=LEAK_DROP_DIMS, prev_action=True)  # noqa: E731
    ours = dagger(CopycatExpert(), env, x, y, fit=fit, **run)
    assert seen[0] is x and len(seen) == 2
    fit_kw = {"robust": True, "seed": 0, "progress": False, **kw}
    as_before = train_bc(np.concatenate([np.asarray(x, np.float32)]), np.concatenate([np.asarray(y, np.float32)]),
                         **fit_kw)
    assert _equal(train_bc(x, y, **fit_kw), as_before)
    assert _equal(ours.policy, dagger(CopycatExpert(), env, x, y, **run).policy)
    with pytest.raises(TypeError, match="fit must be callable"):
        dagger(CopycatExpert(), env, x, y, fit=None, **run)
