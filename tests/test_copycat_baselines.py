"""The field's copycat baselines (BC-SO, BC-OH, FCA, PALR) and the benchmark's data helpers.

Learning is tested on the two toys of :mod:`deconf.il.toys` with tiny settings (10 epochs, one member for the encoder
methods; the robust 3-member recipe for BC), 3 training seeds x 20 evaluation episodes. The margins are stated
against measurements on 5 seeds (the docstrings of :mod:`deconf.il.palr` and :mod:`deconf.il.toys`).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from deconf.il.benchmark import PALR_COLUMNS, first_transitions, positions_only, scores
from deconf.il.demonstrations import Demonstrations, generate_demonstrations
from deconf.il.evaluate import evaluate
from deconf.il.fca import FCASettings, train_fca
from deconf.il.history_bc import (EncoderPolicy, History, HistoryBCSettings, load_encoder_policy,
                                  train_history_bc)
from deconf.il.palr import PALRSettings, hscic, hscic_weights, gaussian_gram, train_palr
from deconf.il.tasks import get_task
from deconf.il.toys import (ACTUATOR_LEAK_COLUMNS, ACTUATOR_LEAK_ID, HIDDEN_VELOCITY_COLUMNS, HIDDEN_VELOCITY_ID,
                            ActuatorLeakEnv, HiddenVelocityEnv, PDExpert, actuator_leak_expert)

EVAL_SEED = 1000  # outside the demonstration seeds 0..39


@pytest.fixture(scope="module")
def leak_demos(tmp_path_factory):
    """40 expert episodes of the actuator-leak toy (4,000 rows)."""
    return generate_demonstrations(actuator_leak_expert(), 40, seed=0, env_id=ACTUATOR_LEAK_ID,
                                   dataset_id="test/actuator-leak-v0", root=tmp_path_factory.mktemp("minari"),
                                   progress=False)


@pytest.fixture(scope="module")
def velocity_demos(tmp_path_factory):
    """20 PD-expert episodes of the hidden-velocity toy (4,000 rows)."""
    return generate_demonstrations(PDExpert(), 20, seed=0, env_id=HIDDEN_VELOCITY_ID,
                                   dataset_id="test/hidden-velocity-v0", root=tmp_path_factory.mktemp("minari"),
                                   progress=False)


def _returns(fit, history: History, env_id: str, seeds=(0, 1, 2)) -> np.ndarray:
    """Mean return over 20 evaluation episodes for each training seed."""
    out = []
    for s in seeds:
        pol = fit(s)
        out.append(evaluate(pol, history.env_fn(env_id), 20, seed=EVAL_SEED, wrap_vector=history.wrap_vector()).mean)
    return np.asarray(out)


def _demos(observations: np.ndarray, actions: np.ndarray, lengths: list[int]) -> Demonstrations:
    ids = np.repeat(np.arange(len(lengths)), lengths)
    return Demonstrations(observations, actions, np.zeros(len(ids)), ids, np.arange(len(lengths)))


# ------------------------------------------------------------------------------------------------------ learning
def test_bc_oh_beats_bc_so_when_the_history_reveals_the_velocity(velocity_demos):
    """The expert acts on the velocity; one position frame cannot tell it, two give it exactly. Measured (20 epochs,
    2 x 64): BC-SO 81-86, BC-OH 199 of the expert's 199 on every seed."""
    settings = HistoryBCSettings(epochs=10, hidden=(64, 64))
    rets = {}
    for w in (1, 2):
        h = History(w, HIDDEN_VELOCITY_COLUMNS)
        x = h.inputs(velocity_demos)
        rets[w] = _returns(lambda s: train_history_bc(x, velocity_demos.actions, settings, seed=s), h,
                           HIDDEN_VELOCITY_ID)
    assert rets[2].min() > rets[1].max() + 50, rets
    assert rets[2].mean() > 0.9 * velocity_demos.episode_returns.mean(), rets


def test_fca_and_palr_action_penalty_beat_bc_oh_on_the_actuator_leak(leak_demos):
    """Two effort readings give the previous action, BC-OH copies it and loses the unstable plant. Measured over
    5 seeds at 10 epochs: BC-OH 20.6, FCA 51.3, PALR (action penalty, weight 1) 40.4 (of the expert's 96); on
    seeds 0-2 19.5, 48.1 and 41.0."""
    h = History(2, ACTUATOR_LEAK_COLUMNS)
    x, a, prev = h.inputs(leak_demos), leak_demos.actions, leak_demos.prev_actions
    oh = _returns(lambda s: train_history_bc(x, a, HistoryBCSettings(epochs=10), seed=s), h, ACTUATOR_LEAK_ID)
    fca = _returns(lambda s: train_fca(x, a, prev, FCASettings(epochs=10, members=1), seed=s), h, ACTUATOR_LEAK_ID)
    palr_settings = PALRSettings(epochs=10, members=1, regularize="action", penalty_weight=1.0)
    palr = _returns(lambda s: train_palr(x, a, prev, palr_settings, seed=s), h, ACTUATOR_LEAK_ID)
    assert fca.mean() > oh.mean() + 15, (oh, fca)
    assert palr.mean() > oh.mean() + 10, (oh, palr)
    assert fca.min() > oh.mean() and palr.min() > oh.mean(), (oh, fca, palr)


# ------------------------------------------------------------------------------------------------------- HSCIC
def test_hscic_matches_its_definition_and_orders_dependence():
    """The vectorized estimator equals the per-row sum of Park & Muandet's estimator, and it is larger when x copies
    y than for an x of the same distribution that is independent of y given z."""
    gen = torch.Generator().manual_seed(0)
    n = 200
    z = torch.randn(n, 2, generator=gen)
    y = z[:, :1] + 0.5 * torch.randn(n, 1, generator=gen)
    x = torch.randn(n, 3, generator=gen)
    ridge = 1e-3
    kx, ky, kz = (gaussian_gram(u.double(), 1.0) for u in (x, y, z))
    inv = torch.linalg.inv(kz + ridge * n * torch.eye(n, dtype=kz.dtype))
    total = 0.0
    for i in range(n):
        w = inv @ kz[:, i]
        total += w @ (kx * ky) @ w - 2 * w @ ((kx @ w) * (ky @ w)) + (w @ kx @ w) * (w @ ky @ w)
    assert float(hscic(x.double(), y.double(), z.double(), ridge=ridge)) == pytest.approx(float(total) / n, rel=1e-8)
    twin = z[:, :1] + 0.5 * torch.randn(n, 1, generator=gen)  # y's distribution, independent of y given z
    independent = float(hscic(twin, y, z, ridge=ridge))
    copy = float(hscic(y, y, z, ridge=ridge))
    assert copy > 2 * independent > 0, (copy, independent)  # 3.3-4.2x on seeds 0-5
    w = hscic_weights(z, ridge=ridge)
    assert float(hscic(y, y, z, ridge=ridge, weights=w)) == pytest.approx(copy, rel=1e-6)


# -------------------------------------------------------------------------------------------- history plumbing
def test_history_inputs_stack_frames_within_episodes_and_repeat_the_first():
    obs = np.arange(1.0, 8.0)[:, None] * np.array([[1.0, 10.0, 100.0]])  # 7 rows, 3 columns
    demos = _demos(obs, np.zeros((7, 1)), [4, 3])
    x = History(3, (0, 2)).inputs(demos)
    assert x.shape == (7, 6)
    kept = obs[:, [0, 2]]
    expect = [np.r_[kept[t], kept[max(t - 1, s)], kept[max(t - 2, s)]] for s, t in
              [(0, 0), (0, 1), (0, 2), (0, 3), (4, 4), (4, 5), (4, 6)]]
    np.testing.assert_array_equal(x, np.stack(expect))
    np.testing.assert_array_equal(History(1, (1,)).inputs(demos), obs[:, [1]])


def test_online_history_matches_the_demonstration_inputs():
    """Frames stacked online by History.make_env (a single env) and by History.wrap_vector (evaluate's vector env)
    are the frames History.inputs builds from the recorded full observations."""
    h = History(3, (0,))
    raw, env = gym.make(HIDDEN_VELOCITY_ID), h.make_env(HIDDEN_VELOCITY_ID)
    full, online, acts, lengths = [], [], [], []
    rng = np.random.default_rng(0)
    for ep in range(2):
        o_raw, _ = raw.reset(seed=ep)
        o_env, _ = env.reset(seed=ep)
        for _ in range(5):
            a = rng.uniform(-1, 1, size=1).astype(np.float32)
            full.append(o_raw)
            online.append(o_env)
            acts.append(a)
            o_raw, *_ = raw.step(a)
            o_env, *_ = env.step(a)
        lengths.append(5)
    assert env.observation_space.shape == (3,)
    offline = h.inputs(_demos(np.asarray(full), np.asarray(acts), lengths))
    np.testing.assert_allclose(np.asarray(online), offline, rtol=0, atol=1e-12)

    class Linear:  # a deterministic history policy
        def predict(self, x):
            return -(x @ np.array([[20.0], [-8.0], [-4.0]])).astype(np.float32)

    res = evaluate(Linear(), h.env_fn(HIDDEN_VELOCITY_ID), 3, seed=7, num_envs=2, wrap_vector=h.wrap_vector())
    single = []
    for j in range(3):
        o, _ = env.reset(seed=7 + j)
        total, done = 0.0, False
        while not done:
            o, r, term, trunc, _ = env.step(Linear().predict(o[None])[0])
            total, done = total + r, term or trunc
        single.append(total)
    np.testing.assert_allclose(res.returns, single)


def test_toys_reveal_what_their_docstrings_say():
    """Hidden velocity: v_t = (x_t - x_{t-1}) / dt. Actuator leak: a_{t-1} = (e_t - gamma e_{t-1}) / (1 - gamma)."""
    env = HiddenVelocityEnv()
    o0, _ = env.reset(seed=3)
    o1, *_ = env.step(np.array([0.7], dtype=np.float32))
    assert o1[1] == pytest.approx((o1[0] - o0[0]) / env.dt, rel=1e-9)
    leak = ActuatorLeakEnv()
    o, _ = leak.reset(seed=3)
    assert o.shape == (3,) and o[2] == 0.0
    e_prev, a = o[2], 0.0
    for a in (0.3, -0.5, 0.2):
        o, *_ = leak.step(np.array([a], dtype=np.float32))
        assert (o[2] - leak.effort_lag * e_prev) / (1 - leak.effort_lag) == pytest.approx(a, abs=1e-6)
        e_prev = o[2]


# -------------------------------------------------------------------------------------------- benchmark helpers
def test_positions_only_selections():
    assert positions_only("hopper") == (0, 1, 2, 3, 4)
    assert positions_only("Walker2d-v5") == tuple(range(8))
    assert positions_only("halfcheetah") == (0, 1, 2, 3, 8, 9, 10, 11, 12)
    assert positions_only("halfcheetah", "positions") == tuple(range(8)) == get_task("halfcheetah").positions
    for name in PALR_COLUMNS:  # PALR's selection equals the task's positions except on HalfCheetah
        same = positions_only(name) == positions_only(name, "positions")
        assert same == (name != "halfcheetah")
    with pytest.raises(ValueError, match="selection"):
        positions_only("hopper", "velocities")
    with pytest.raises(ValueError, match="unknown task"):
        positions_only("ant")


def test_first_transitions_keeps_episodes_in_order():
    obs = np.arange(15.0)[:, None]
    demos = _demos(obs, obs.copy(), [5, 4, 6])
    cut = first_transitions(demos, 7)
    np.testing.assert_array_equal(cut.observations, obs[:7])
    np.testing.assert_array_equal(cut.episode_ids, [0] * 5 + [1] * 2)
    np.testing.assert_array_equal(cut.episode_seeds, [0, 1])
    assert len(first_transitions(demos, 15)) == 15
    assert first_transitions(demos, 9).n_episodes == 2
    with pytest.raises(ValueError, match="generate more episodes"):
        first_transitions(demos, 16)
    with pytest.raises(ValueError, match="first row"):
        first_transitions(demos, 6)  # episode 1 would keep one row
    with pytest.raises(ValueError, match="n must be at least 1"):
        first_transitions(demos, 0)
    with pytest.raises(TypeError, match="Demonstrations"):
        first_transitions(obs, 5)


def test_scores_follow_their_definitions():
    task = get_task("hopper")
    lo, hi = task.reference_returns
    out = scores(np.array([lo, hi]), task, expert_return=hi)
    assert out["d4rl_normalized"] == pytest.approx(50.0)
    assert out["percent_of_expert"] == pytest.approx(100 * (lo + hi) / 2 / hi)
    assert scores(np.array([task.expert_return]), "hopper")["percent_of_expert"] == pytest.approx(100.0)


# ------------------------------------------------------------------------------------- reproducibility and files
def _tiny(x_rows: int = 64, seed: int = 0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(x_rows, 4))
    a = np.tanh(x[:, :2] @ rng.normal(size=(2, 2)))
    prev = np.roll(a, 1, axis=0)
    return x, a, prev


@pytest.mark.parametrize("fit, settings", [
    (train_palr, PALRSettings(epochs=2, members=2, encoder_hidden=(16,), embedding_dim=8, head_hidden=(16,),
                              batch_size=32)),
    (train_fca, FCASettings(epochs=2, members=2, encoder_hidden=(16,), embedding_dim=8, head_hidden=(16,),
                            adversary_hidden=(16,), batch_size=32)),
])
def test_same_seed_same_policy(fit, settings):
    x, a, prev = _tiny()
    p1, p2, p3 = (fit(x, a, prev, settings, seed=s) for s in (5, 5, 6))
    assert np.array_equal(p1.predict(x), p2.predict(x))
    assert not np.array_equal(p1.predict(x), p3.predict(x))
    assert p1.predict(x).shape == a.shape and np.abs(p1.predict(x)).max() <= 1.0  # the tanh bound


def test_bc_same_seed_same_policy():
    x, a, _ = _tiny()
    s = HistoryBCSettings(epochs=2, hidden=(16,))
    assert np.array_equal(train_history_bc(x, a, s, seed=1).predict(x), train_history_bc(x, a, s, seed=1).predict(x))


def test_encoder_policy_round_trip(tmp_path):
    x, a, prev = _tiny()
    pol = train_palr(x, a, prev, PALRSettings(epochs=1, members=2, encoder_hidden=(8,), embedding_dim=4,
                                               head_hidden=()), seed=0)
    path = pol.save(tmp_path / "palr.safetensors")
    back = load_encoder_policy(path)
    assert np.array_equal(back.predict(x), pol.predict(x))
    assert back.predict(x[0]).shape == (2,)
    bc = train_history_bc(x, a, HistoryBCSettings(epochs=1, hidden=(8,), robust=False), seed=0)
    with pytest.raises(ValueError, match="encoder_policy"):
        load_encoder_policy(bc.save(tmp_path / "bc.safetensors"))


# ------------------------------------------------------------------------------------------- argument checks
@pytest.mark.parametrize("window, error", [(0, ValueError), (-2, ValueError), (1.5, TypeError), (True, TypeError)])
def test_bad_window(window, error):
    with pytest.raises(error, match="window"):
        History(window)


@pytest.mark.parametrize("columns", [(3, 1), (1, 1), (), (-1, 2)])
def test_bad_columns(columns):
    with pytest.raises(ValueError, match="columns"):
        History(2, columns)


def test_columns_out_of_range_for_the_observation():
    demos = _demos(np.zeros((4, 3)), np.zeros((4, 1)), [4])
    with pytest.raises(ValueError, match="out of range"):
        History(2, (0, 5)).inputs(demos)


@pytest.mark.parametrize("make, name", [
    (lambda: PALRSettings(penalty_weight=-1.0), "penalty_weight"),
    (lambda: PALRSettings(penalty_weight=float("nan")), "penalty_weight"),
    (lambda: PALRSettings(bandwidth=0.0), "bandwidth"),
    (lambda: PALRSettings(ridge=-1e-5), "ridge"),
    (lambda: PALRSettings(regularize="output"), "regularize"),
    (lambda: FCASettings(adversary_weight=-0.5), "adversary_weight"),
    (lambda: FCASettings(adversary_weight=float("inf")), "adversary_weight"),
    (lambda: FCASettings(adversary_steps=0), "adversary_steps"),
    (lambda: FCASettings(adversary_lr=0.0), "adversary_lr"),
    (lambda: FCASettings(epochs=0), "epochs"),
    (lambda: PALRSettings(batch_size=1), "batch_size"),
    (lambda: PALRSettings(encoder_hidden=(0,)), "encoder_hidden"),
    (lambda: HistoryBCSettings(lr=-1e-3), "lr"),
    (lambda: HistoryBCSettings(hidden=()), "hidden"),
])
def test_bad_settings(make, name):
    with pytest.raises(ValueError, match=name):
        make()


@pytest.mark.parametrize("make, name", [
    (lambda: PALRSettings(penalty_weight="10"), "penalty_weight"),
    (lambda: FCASettings(members=2.0), "members"),
    (lambda: HistoryBCSettings(robust="yes"), "robust"),
])
def test_settings_of_the_wrong_type(make, name):
    with pytest.raises(TypeError, match=name):
        make()


@pytest.mark.parametrize("fit", [train_palr, train_fca])
def test_bad_training_data(fit):
    x, a, prev = _tiny()
    bad = x.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="inputs contains NaN"):
        fit(bad, a, prev, seed=0)
    with pytest.raises(ValueError, match="inputs and actions"):
        fit(x[:-1], a, prev, seed=0)
    with pytest.raises(ValueError, match="prev_actions"):
        fit(x, a, prev[:-2], seed=0)
    with pytest.raises(ValueError, match="actions must have shape"):
        fit(x, a[:, 0], prev, seed=0)
    with pytest.raises(TypeError, match="settings"):
        fit(x, a, prev, HistoryBCSettings(), seed=0)
    with pytest.raises(TypeError):
        fit(x, a, prev)  # seed is keyword-only and required
    with pytest.raises(ValueError, match="seed"):
        fit(x, a, prev, seed=-1)


def test_bad_bc_inputs_and_policy_width():
    x, a, _ = _tiny()
    bad = x.copy()
    bad[0, 0] = np.inf
    with pytest.raises(ValueError, match="inputs contains NaN or inf"):
        train_history_bc(bad, a, seed=0)
    with pytest.raises(TypeError, match="settings"):
        train_history_bc(x, a, PALRSettings(), seed=0)
    pol = EncoderPolicy(4, 2)
    with pytest.raises(ValueError, match="4 columns"):
        pol.predict(np.zeros((3, 5)))
