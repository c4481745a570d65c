"""Arguments of deconf.il's newer public parts (issue 25, item 2): the observation-history baselines (History,
BC-SO/BC-OH, the encoder policy, FCA, PALR and its HSCIC helpers), the toy environments, the task registry, the
input layout, the hidden-dims value and the policy files. Every value below is one the function or config cannot
use, and each gets one clear error naming the argument, as in ``tests/test_il_arguments.py``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from deconf.il.bc import load_policy, train_bc
from deconf.il.benchmark import first_transitions, positions_only, scores
from deconf.il.demonstrations import Demonstrations
from deconf.il.fca import FCASettings, train_fca
from deconf.il.hidden_dims import HiddenDims
from deconf.il.history_bc import (EncoderBCSettings, EncoderPolicy, History, HistoryBCSettings, load_encoder_policy,
                                  train_encoder_policy, train_history_bc)
from deconf.il.input_layout import InputLayout
from deconf.il.palr import PALRSettings, gaussian_gram, hscic, hscic_weights, train_palr
from deconf.il.tasks import TASKS, Task, get_task, register_task
from deconf.il.toys import ActuatorLeakEnv, HiddenVelocityEnv, PDExpert, actuator_leak_expert

RNG = np.random.default_rng(0)
X = RNG.normal(size=(40, 4))
Y = np.tanh(X[:, :2])
PREV = np.vstack([np.zeros((1, 2)), Y[:-1]])
IDS = np.repeat(np.arange(4), 10)
DEMOS = Demonstrations(X, Y, np.ones(40), IDS, np.arange(4))
TINY = dict(epochs=1, batch_size=16, members=1, encoder_hidden=(4,), embedding_dim=2, head_hidden=())
T = torch.as_tensor(X[:8], dtype=torch.float32)
LAYOUT = InputLayout(obs_dim=4, action_dim=2, hidden=(1,), prev_action=True, latent_dim=1)
PENDULUM = dict(name="pendulum", env_id="InvertedPendulum-v5", obs_names=("x", "theta", "v_x", "v_theta"),
                positions=(0, 1), velocities=(2, 3), action_dim=1)


def _nan(a: np.ndarray) -> np.ndarray:
    a = a.copy()
    a[3, 0] = np.nan
    return a


def _tnan(t: torch.Tensor) -> torch.Tensor:
    t = t.clone()
    t[2, 1] = float("inf")
    return t


class _Sub:
    """A substitution with an integer latent_dim (z = the first kept column)."""

    latent_dim = 1

    def transform(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x)[:, :1]


class _NoLatentDim:
    def transform(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x)[:, :1]


def _training(train, settings):
    """The bad data and call arguments shared by train_fca and train_palr."""
    name = train.__name__
    good = dict(settings=settings, seed=0)
    return [
        (f"{name} inputs NaN", lambda: train(_nan(X), Y, PREV, **good), ValueError, "inputs contains NaN"),
        (f"{name} inputs inf", lambda: train(X * np.inf, Y, PREV, **good), ValueError, "inputs contains NaN or inf"),
        (f"{name} inputs 1 row", lambda: train(X[:1], Y[:1], PREV[:1], **good), ValueError, "inputs has 1 row"),
        (f"{name} inputs 1-d", lambda: train(X[:, 0], Y, PREV, **good), ValueError, "inputs must have shape (n, d)"),
        (f"{name} inputs strings", lambda: train(X.astype(str), Y, PREV, **good), TypeError,
         "inputs must hold real numbers"),
        (f"{name} inputs beyond float32", lambda: train(X * 1e39, Y, PREV, **good), ValueError,
         "inputs has values beyond float32's range"),
        (f"{name} actions NaN", lambda: train(X, _nan(Y), PREV, **good), ValueError, "actions contains NaN"),
        (f"{name} actions rows", lambda: train(X, Y[:-1], PREV, **good), ValueError,
         "inputs and actions must have the same number of rows"),
        (f"{name} prev_actions NaN", lambda: train(X, Y, _nan(PREV), **good), ValueError, "prev_actions contains NaN"),
        (f"{name} prev_actions rows", lambda: train(X, Y, PREV[:-1], **good), ValueError,
         "prev_actions must have one row per row of inputs (40)"),
        (f"{name} prev_actions None", lambda: train(X, Y, None, **good), TypeError, "prev_actions is required"),
        (f"{name} settings dict", lambda: train(X, Y, PREV, {"epochs": 1}, seed=0), TypeError,
         f"settings must be a{'n' if name == 'train_fca' else ''} {type(settings).__name__}"),
        (f"{name} settings of the other method", lambda: train(X, Y, PREV, EncoderBCSettings(), seed=0), TypeError,
         "settings must be"),
        (f"{name} seed -1", lambda: train(X, Y, PREV, settings, seed=-1), ValueError,
         "seed must be a non-negative integer"),
        (f"{name} seed 1.5", lambda: train(X, Y, PREV, settings, seed=1.5), TypeError,
         "seed must be a non-negative integer"),
        (f"{name} seed True", lambda: train(X, Y, PREV, settings, seed=True), TypeError,
         "seed must be a non-negative integer"),
        (f"{name} progress yes", lambda: train(X, Y, PREV, **good, progress="yes"), TypeError,
         "progress must be True or False"),
    ]


def _settings(cls):
    """The bad values of the settings every encoder method shares (EncoderBCSettings' fields)."""
    name = cls.__name__
    return [
        (f"{name} epochs 0", lambda: cls(epochs=0), ValueError, "epochs must be at least 1"),
        (f"{name} epochs 2.5", lambda: cls(epochs=2.5), TypeError, "epochs must be an integer"),
        (f"{name} epochs True", lambda: cls(epochs=True), TypeError, "epochs must be an integer"),
        (f"{name} batch_size 1", lambda: cls(batch_size=1), ValueError, "batch_size must be at least 2"),
        (f"{name} lr 0", lambda: cls(lr=0.0), ValueError, "lr must be > 0"),
        (f"{name} lr nan", lambda: cls(lr=float("nan")), ValueError, "lr must be finite"),
        (f"{name} lr text", lambda: cls(lr="1e-3"), TypeError, "lr must be a number"),
        (f"{name} weight_decay -1", lambda: cls(weight_decay=-1.0), ValueError, "weight_decay must be >= 0"),
        (f"{name} members 0", lambda: cls(members=0), ValueError, "members must be at least 1"),
        (f"{name} embedding_dim 0", lambda: cls(embedding_dim=0), ValueError, "embedding_dim must be at least 1"),
        (f"{name} encoder_hidden 0", lambda: cls(encoder_hidden=(0,)), ValueError,
         "encoder_hidden must hold positive integers"),
        (f"{name} encoder_hidden int", lambda: cls(encoder_hidden=128), TypeError, "encoder_hidden must be a tuple"),
        (f"{name} head_hidden 1.5", lambda: cls(head_hidden=(1.5,)), TypeError, "head_hidden must hold positive"),
    ]


def _write_text(tmp_path: Path) -> Path:
    path = tmp_path / "policy.safetensors"
    path.write_text("not a policy")
    return path


def _write_encoder(tmp_path: Path) -> Path:
    return EncoderPolicy(4, 2, encoder_hidden=(3,), embedding_dim=2, head_hidden=()).save(tmp_path / "enc.safetensors")


def _write_bc(tmp_path: Path) -> Path:
    return train_bc(X, Y, epochs=1, hidden=(3,), progress=False).save(tmp_path / "bc.safetensors")


#: (name, call, expected error, fragment of its message)
BAD = [
    # --------------------------------------------------------------------------------------- deconf.il.fca
    *_training(train_fca, FCASettings(**TINY)),
    *_settings(FCASettings),
    ("FCASettings adversary_weight -1", lambda: FCASettings(adversary_weight=-1.0), ValueError,
     "adversary_weight must be >= 0"),
    ("FCASettings adversary_weight nan", lambda: FCASettings(adversary_weight=float("nan")), ValueError,
     "adversary_weight must be finite"),
    ("FCASettings adversary_lr 0", lambda: FCASettings(adversary_lr=0.0), ValueError, "adversary_lr must be > 0"),
    ("FCASettings adversary_steps 0", lambda: FCASettings(adversary_steps=0), ValueError,
     "adversary_steps must be at least 1"),
    ("FCASettings adversary_steps True", lambda: FCASettings(adversary_steps=True), TypeError,
     "adversary_steps must be an integer"),
    ("FCASettings adversary_hidden text", lambda: FCASettings(adversary_hidden="300"), TypeError,
     "adversary_hidden must be a tuple"),
    ("FCASettings adversary_hidden 0", lambda: FCASettings(adversary_hidden=(0,)), ValueError,
     "adversary_hidden must hold positive integers"),
    ("FCASettings embedding_penalty -1", lambda: FCASettings(embedding_penalty=-0.1), ValueError,
     "embedding_penalty must be >= 0"),
    # -------------------------------------------------------------------------------------- deconf.il.palr
    *_training(train_palr, PALRSettings(**TINY)),
    *_settings(PALRSettings),
    ("PALRSettings penalty_weight -1", lambda: PALRSettings(penalty_weight=-1.0), ValueError,
     "penalty_weight must be >= 0"),
    ("PALRSettings bandwidth 0", lambda: PALRSettings(bandwidth=0.0), ValueError, "bandwidth must be > 0"),
    ("PALRSettings bandwidth inf", lambda: PALRSettings(bandwidth=float("inf")), ValueError,
     "bandwidth must be finite"),
    ("PALRSettings ridge 0", lambda: PALRSettings(ridge=0.0), ValueError, "ridge must be > 0"),
    ("PALRSettings regularize", lambda: PALRSettings(regularize="phi"), ValueError, "regularize must be one of"),
    ("gaussian_gram numpy", lambda: gaussian_gram(X, 1.0), TypeError, "u must be a torch.Tensor"),
    ("gaussian_gram 1-d", lambda: gaussian_gram(T[:, 0], 1.0), ValueError, "u must have shape (n, d)"),
    ("gaussian_gram inf", lambda: gaussian_gram(_tnan(T), 1.0), ValueError, "u contains NaN or inf"),
    ("gaussian_gram bandwidth 0", lambda: gaussian_gram(T, 0.0), ValueError, "bandwidth must be > 0"),
    ("gaussian_gram bandwidth tensor", lambda: gaussian_gram(T, torch.ones(2)), TypeError,
     "bandwidth must be a number"),
    ("hscic_weights ridge 0", lambda: hscic_weights(T, ridge=0.0), ValueError, "ridge must be > 0"),
    ("hscic_weights ridge -1", lambda: hscic_weights(T, ridge=-1e-5), ValueError, "ridge must be > 0"),
    ("hscic_weights z list", lambda: hscic_weights(X.tolist()), TypeError, "z must be a torch.Tensor"),
    ("hscic_weights bandwidth nan", lambda: hscic_weights(T, bandwidth=float("nan")), ValueError,
     "bandwidth must be finite"),
    ("hscic rows", lambda: hscic(T, T[:7], T), ValueError, "x, y and z must have the same number of rows"),
    ("hscic x NaN", lambda: hscic(_tnan(T), T, T), ValueError, "x contains NaN or inf"),
    ("hscic y 3-d", lambda: hscic(T, T[None], T), ValueError, "y must have shape (n, d)"),
    ("hscic z numpy", lambda: hscic(T, T, X[:8]), TypeError, "z must be a torch.Tensor"),
    ("hscic weights shape", lambda: hscic(T, T, T, weights=torch.eye(7)), ValueError,
     "weights must have shape (8, 8)"),
    ("hscic weights numpy", lambda: hscic(T, T, T, weights=np.eye(8)), TypeError, "weights must be a torch.Tensor"),
    # -------------------------------------------------------------------------------- deconf.il.history_bc
    ("History window 0", lambda: History(window=0), ValueError, "window must be at least 1"),
    ("History window 1.5", lambda: History(window=1.5), TypeError, "window must be an integer"),
    ("History window True", lambda: History(window=True), TypeError, "window must be an integer"),
    ("History columns text", lambda: History(columns="01"), TypeError, "columns must be a sequence"),
    ("History columns 1.5", lambda: History(columns=(1.5,)), TypeError, "columns must hold integer"),
    ("History columns unsorted", lambda: History(columns=(2, 1)), ValueError, "columns must be distinct"),
    ("History columns repeated", lambda: History(columns=(1, 1)), ValueError, "columns must be distinct"),
    ("History columns negative", lambda: History(columns=(-1, 2)), ValueError, "columns must be distinct non-negative"),
    ("History columns empty", lambda: History(columns=()), ValueError, "columns must be distinct"),
    ("History drop_dims obs_dim 0", lambda: History().drop_dims(0), ValueError, "obs_dim must be at least 1"),
    ("History drop_dims out of range", lambda: History(columns=(1, 5)).drop_dims(4), ValueError,
     "columns (1, 5) are out of range for an observation of width 4"),
    ("History width obs_dim 1.5", lambda: History().width(1.5), TypeError, "obs_dim must be an integer"),
    ("History stack num_features 0", lambda: History(window=2).stack(0), ValueError, "num_features must be"),
    ("History inputs demos", lambda: History().inputs(X), TypeError, "demos must be Demonstrations"),
    ("History inputs columns range", lambda: History(columns=(5,)).inputs(DEMOS), ValueError,
     "columns (5,) are out of range"),
    ("History env_fn env_id", lambda: History().env_fn(3), TypeError, "env_id must be a gymnasium id"),
    ("History make_env env_id", lambda: History().make_env(""), TypeError, "env_id must be a gymnasium id"),
    ("HistoryBCSettings epochs 0", lambda: HistoryBCSettings(epochs=0), ValueError, "epochs must be at least 1"),
    ("HistoryBCSettings batch_size 0", lambda: HistoryBCSettings(batch_size=0), ValueError,
     "batch_size must be at least 1"),
    ("HistoryBCSettings lr -1", lambda: HistoryBCSettings(lr=-1.0), ValueError, "lr must be > 0"),
    ("HistoryBCSettings hidden ()", lambda: HistoryBCSettings(hidden=()), ValueError,
     "hidden must hold at least one layer width"),
    ("HistoryBCSettings hidden int", lambda: HistoryBCSettings(hidden=256), TypeError, "hidden must be a tuple"),
    ("HistoryBCSettings robust yes", lambda: HistoryBCSettings(robust="yes"), TypeError,
     "robust must be True or False"),
    ("train_history_bc settings", lambda: train_history_bc(X, Y, FCASettings(), seed=0), TypeError,
     "settings must be a HistoryBCSettings"),
    ("train_history_bc seed", lambda: train_history_bc(X, Y, seed=-1), ValueError, "seed must be a non-negative"),
    ("train_history_bc inputs NaN", lambda: train_history_bc(_nan(X), Y, seed=0), ValueError, "inputs contains NaN"),
    ("train_history_bc progress", lambda: train_history_bc(X, Y, seed=0, progress=1), TypeError,
     "progress must be True or False"),
    ("EncoderPolicy input_dim 0", lambda: EncoderPolicy(0, 2), ValueError, "input_dim must be at least 1"),
    ("EncoderPolicy action_dim 1.0", lambda: EncoderPolicy(4, 1.0), TypeError, "action_dim must be an integer"),
    ("EncoderPolicy embedding_dim True", lambda: EncoderPolicy(4, 2, embedding_dim=True), TypeError,
     "embedding_dim must be an integer"),
    ("EncoderPolicy members 0", lambda: EncoderPolicy(4, 2, members=0), ValueError, "members must be at least 1"),
    ("EncoderPolicy encoder_hidden text", lambda: EncoderPolicy(4, 2, encoder_hidden="128"), TypeError,
     "encoder_hidden must be a tuple"),
    ("EncoderPolicy head_hidden -1", lambda: EncoderPolicy(4, 2, head_hidden=(-1,)), ValueError,
     "head_hidden must hold positive integers"),
    ("EncoderPolicy predict width", lambda: EncoderPolicy(4, 2).predict(X[:, :3]), ValueError,
     "inputs must have 4 columns"),
    ("EncoderPolicy predict 3-d", lambda: EncoderPolicy(4, 2).predict(X[None]), ValueError,
     "inputs must have 4 columns"),
    ("EncoderPolicy predict strings", lambda: EncoderPolicy(4, 2).predict(X.astype(str)), TypeError,
     "inputs must hold real numbers"),
    ("EncoderPolicy save path", lambda: EncoderPolicy(4, 2).save(3), TypeError, "path must be a file path"),
    ("load_encoder_policy int", lambda: load_encoder_policy(3), TypeError, "path must be a file path"),
    ("load_encoder_policy missing", lambda: load_encoder_policy("no/such.safetensors"), FileNotFoundError,
     "no such file"),
    ("train_encoder_policy settings", lambda: train_encoder_policy(X, Y, HistoryBCSettings(), seed=0), TypeError,
     "settings must be an EncoderBCSettings"),
    ("train_encoder_policy seed", lambda: train_encoder_policy(X, Y, EncoderBCSettings(), seed=-1), ValueError,
     "seed must be a non-negative"),
    ("train_encoder_policy regularizer", lambda: train_encoder_policy(X, Y, EncoderBCSettings(), seed=0,
     regularizer=3), TypeError, "regularizer must be callable"),
    ("train_encoder_policy progress", lambda: train_encoder_policy(X, Y, EncoderBCSettings(), seed=0,
     progress="no"), TypeError, "progress must be True or False"),
    ("train_encoder_policy desc", lambda: train_encoder_policy(X, Y, EncoderBCSettings(), seed=0, desc=3),
     TypeError, "desc must be a str"),
    ("train_encoder_policy actions NaN", lambda: train_encoder_policy(X, _nan(Y), EncoderBCSettings(), seed=0),
     ValueError, "actions contains NaN"),
    # ------------------------------------------------------------------------------------ deconf.il.toys
    ("HiddenVelocityEnv dt 0", lambda: HiddenVelocityEnv(dt=0.0), ValueError, "dt must be > 0"),
    ("HiddenVelocityEnv dt nan", lambda: HiddenVelocityEnv(dt=float("nan")), ValueError, "dt must be finite"),
    ("HiddenVelocityEnv dt text", lambda: HiddenVelocityEnv(dt="0.1"), TypeError, "dt must be a number"),
    ("HiddenVelocityEnv disturbance_std -1", lambda: HiddenVelocityEnv(disturbance_std=-1.0), ValueError,
     "disturbance_std must be >= 0"),
    ("HiddenVelocityEnv max_steps 0", lambda: HiddenVelocityEnv(max_steps=0), ValueError,
     "max_steps must be at least 1"),
    ("HiddenVelocityEnv max_steps 1.5", lambda: HiddenVelocityEnv(max_steps=1.5), TypeError,
     "max_steps must be an integer"),
    ("HiddenVelocityEnv max_steps True", lambda: HiddenVelocityEnv(max_steps=True), TypeError,
     "max_steps must be an integer"),
    ("HiddenVelocityEnv x_max 0", lambda: HiddenVelocityEnv(x_max=0.0), ValueError, "x_max must be > 0"),
    ("HiddenVelocityEnv x_max inf", lambda: HiddenVelocityEnv(x_max=float("inf")), ValueError,
     "x_max must be finite"),
    ("HiddenVelocityEnv action_bound -1", lambda: HiddenVelocityEnv(action_bound=-1.0), ValueError,
     "action_bound must be > 0"),
    ("PDExpert kp text", lambda: PDExpert(kp="16"), TypeError, "kp must be a number"),
    ("PDExpert kd nan", lambda: PDExpert(kd=float("nan")), ValueError, "kd must be finite"),
    ("PDExpert predict width", lambda: PDExpert().predict(X[:, :1]), ValueError,
     "obs must have 2 columns ([x, v], the full observation of HiddenVelocityEnv)"),
    ("PDExpert predict strings", lambda: PDExpert().predict(np.array([["a", "b"]])), TypeError,
     "obs must hold real numbers"),
    ("ActuatorLeakEnv effort_lag 1", lambda: ActuatorLeakEnv(effort_lag=1.0), ValueError, "effort_lag must be < 1"),
    ("ActuatorLeakEnv effort_lag -0.1", lambda: ActuatorLeakEnv(effort_lag=-0.1), ValueError,
     "effort_lag must be >= 0"),
    ("ActuatorLeakEnv effort_lag nan", lambda: ActuatorLeakEnv(effort_lag=float("nan")), ValueError,
     "effort_lag must be finite"),
    ("ActuatorLeakEnv effort_lag text", lambda: ActuatorLeakEnv(effort_lag="0.5"), TypeError,
     "effort_lag must be a number"),
    ("ActuatorLeakEnv effort_lag True", lambda: ActuatorLeakEnv(effort_lag=True), TypeError,
     "effort_lag must be a number"),
    ("ActuatorLeakEnv rho", lambda: ActuatorLeakEnv(rho=1.0), ValueError, "rho must be a number in [0, 1)"),
    ("ActuatorLeakEnv max_steps", lambda: ActuatorLeakEnv(max_steps=0), ValueError, "max_steps must be a positive"),
    ("actuator_leak_expert env_kwargs", lambda: actuator_leak_expert([("plant_gain", 2.0)]), TypeError,
     "env_kwargs must be a dict"),
    ("actuator_leak_expert plant_gain", lambda: actuator_leak_expert({"plant_gain": "2"}), TypeError,
     "env_kwargs['plant_gain'] must be a number"),
    ("actuator_leak_expert plant_gain 0", lambda: actuator_leak_expert({"plant_gain": 0.0}), ValueError,
     "env_kwargs['plant_gain'] must be > 0"),
    # ----------------------------------------------------------------------------------- deconf.il.tasks
    ("Task name upper case", lambda: Task(**{**PENDULUM, "name": "Pendulum"}), ValueError,
     "Task name must be a non-empty lower-case identifier"),
    ("Task name int", lambda: Task(**{**PENDULUM, "name": 3}), TypeError, "Task name must be a non-empty lower-case"),
    ("Task name empty", lambda: Task(**{**PENDULUM, "name": ""}), ValueError, "Task name must be a non-empty"),
    ("Task env_id int", lambda: Task(**{**PENDULUM, "env_id": 3}), TypeError,
     "Task 'pendulum': env_id must be a gymnasium id (str)"),
    ("Task obs_names text", lambda: Task(**{**PENDULUM, "obs_names": "xyzw"}), TypeError,
     "Task 'pendulum': obs_names must be a sequence of str"),
    ("Task obs_names ints", lambda: Task(**{**PENDULUM, "obs_names": (0, 1, 2, 3)}), TypeError,
     "Task 'pendulum': obs_names must be a sequence of str"),
    ("Task obs_names empty", lambda: Task(**{**PENDULUM, "obs_names": ()}), ValueError,
     "Task 'pendulum': obs_names is empty"),
    ("Task obs_names repeated", lambda: Task(**{**PENDULUM, "obs_names": ("x", "x", "v", "w")}), ValueError,
     "Task 'pendulum': obs_names repeats ['x']"),
    ("Task positions int", lambda: Task(**{**PENDULUM, "positions": 0}), TypeError,
     "Task 'pendulum': positions must be a sequence of integers"),
    ("Task positions range", lambda: Task(**{**PENDULUM, "positions": (0, 4)}), ValueError,
     "Task 'pendulum': positions must be distinct indices in [0, 4)"),
    ("Task positions bool", lambda: Task(**{**PENDULUM, "positions": (True,)}), TypeError,
     "Task 'pendulum': positions must hold integers"),
    ("Task positions repeated", lambda: Task(**{**PENDULUM, "positions": (0, 0)}), ValueError,
     "Task 'pendulum': positions must be distinct"),
    ("Task velocities overlap", lambda: Task(**{**PENDULUM, "velocities": (1, 2)}), ValueError,
     "a dim cannot be both a position and a velocity"),
    ("Task action_dim 0", lambda: Task(**{**PENDULUM, "action_dim": 0}), ValueError,
     "Task 'pendulum': action_dim must be a positive int"),
    ("Task action_dim True", lambda: Task(**{**PENDULUM, "action_dim": True}), TypeError,
     "Task 'pendulum': action_dim must be a positive int"),
    ("Task max_episode_steps 0", lambda: Task(**PENDULUM, max_episode_steps=0), ValueError,
     "Task 'pendulum': max_episode_steps must be a positive int"),
    ("Task max_episode_steps 1.5", lambda: Task(**PENDULUM, max_episode_steps=1.5), TypeError,
     "Task 'pendulum': max_episode_steps must be a positive int"),
    ("Task dt 0", lambda: Task(**PENDULUM, dt=0.0), ValueError, "Task 'pendulum': dt must be a finite number > 0"),
    ("Task dt nan", lambda: Task(**PENDULUM, dt=float("nan")), ValueError, "Task 'pendulum': dt must be a finite"),
    ("Task dt text", lambda: Task(**PENDULUM, dt="0.04"), TypeError, "Task 'pendulum': dt must be a finite number"),
    ("Task expert_path int", lambda: Task(**PENDULUM, expert_path=3), TypeError,
     "Task 'pendulum': expert_path must be a file path or None"),
    ("Task expert_recipe list", lambda: Task(**PENDULUM, expert_recipe=["sac"]), TypeError,
     "Task 'pendulum': expert_recipe must be a dict"),
    ("Task expert_return text", lambda: Task(**PENDULUM, expert_return="3380"), TypeError,
     "Task 'pendulum': expert_return must be a finite number or None"),
    ("Task expert_return nan", lambda: Task(**PENDULUM, expert_return=float("nan")), ValueError,
     "Task 'pendulum': expert_return must be a finite number or None"),
    ("Task hidden list", lambda: Task(**PENDULUM, hidden=[(1,)]), TypeError,
     "Task 'pendulum': hidden must be a dict of names to dims"),
    ("Task hidden label", lambda: Task(**PENDULUM, hidden={1: (1,)}), TypeError,
     "Task 'pendulum': hidden's names must be non-empty str"),
    ("Task hidden dims range", lambda: Task(**PENDULUM, hidden={"far": (4,)}), ValueError,
     "Task 'pendulum': hidden setting 'far' has dims (4,) outside [0, 4)"),
    ("Task hidden dims empty", lambda: Task(**PENDULUM, hidden={"none": ()}), ValueError,
     "Task 'pendulum': hidden setting 'none' has dims () outside [0, 4)"),
    ("Task hidden dims text", lambda: Task(**PENDULUM, hidden={"a": "1"}), TypeError,
     "Task 'pendulum': hidden setting 'a' must be a sequence of integers"),
    ("Task hidden dims repeated", lambda: Task(**PENDULUM, hidden={"a": (1, 1)}), ValueError,
     "Task 'pendulum': hidden setting 'a' repeats a dim: (1, 1)"),
    ("Task hidden dims all", lambda: Task(**PENDULUM, hidden={"all": (0, 1, 2, 3)}), ValueError,
     "Task 'pendulum': hidden setting 'all' hides every observation dim"),
    ("Task reference_returns one", lambda: Task(**PENDULUM, reference_returns=(1.0,)), ValueError,
     "Task 'pendulum': reference_returns must be (random, expert)"),
    ("Task reference_returns equal", lambda: Task(**PENDULUM, reference_returns=(5.0, 5.0)), ValueError,
     "Task 'pendulum': reference_returns must be (random, expert) with random < expert"),
    ("Task reference_returns text", lambda: Task(**PENDULUM, reference_returns=("0", "1")), TypeError,
     "Task 'pendulum': reference_returns must be (random, expert)"),
    ("Task dims_label range", lambda: get_task("hopper").dims_label((11,)), ValueError,
     "dims: 11 is out of range for 11 observation dims of hopper (0-based)"),
    ("Task dims_label int", lambda: get_task("hopper").dims_label(1), TypeError,
     "dims must be a sequence of integers; got 1"),
    ("Task dims_label repeated", lambda: get_task("hopper").dims_label((2, 2)), ValueError, "dims repeats [2]"),
    ("Task hidden dims 1.5", lambda: Task(**PENDULUM, hidden={"a": (1.5,)}), TypeError,
     "Task 'pendulum': hidden setting 'a' must hold integers"),
    ("Task velocity_of negative", lambda: get_task("hopper").velocity_of(-1), ValueError,
     "dim: -1 is out of range for 11 observation dims of hopper"),
    ("Task velocity_of text", lambda: get_task("hopper").velocity_of("rooty"), TypeError,
     "dim must be an integer"),
    ("Task velocity_of 1.0", lambda: get_task("hopper").velocity_of(1.0), TypeError, "dim must be an integer"),
    ("Task velocity_of range", lambda: get_task("hopper").velocity_of(11), ValueError,
     "dim: 11 is out of range for 11 observation dims of hopper (0-based)"),
    ("Task normalized_score text", lambda: get_task("hopper").normalized_score("3000"), TypeError,
     "ret must be a number or an array of numbers"),
    ("Task normalized_score bools", lambda: get_task("hopper").normalized_score(np.array([True])), TypeError,
     "ret must be a number or an array of numbers"),
    ("Task normalized_score no references", lambda: Task(**PENDULUM).normalized_score(1.0), ValueError,
     "has no reference returns"),
    ("register_task task", lambda: register_task("hopper"), TypeError, "task must be a Task"),
    ("register_task taken", lambda: register_task(Task(**{**PENDULUM, "name": "hopper"})), ValueError,
     "a task named 'hopper' (Hopper-v5) is already registered"),
    ("register_task overwrite", lambda: register_task(Task(**PENDULUM), overwrite="yes"), TypeError,
     "overwrite must be True or False"),
    ("get_task int", lambda: get_task(3), TypeError, "task must be a task name or a Task"),
    ("get_task unknown", lambda: get_task("ant"), ValueError, "unknown task 'ant'; choose from"),
    # ---------------------------------------------------------------------------- deconf.il.input_layout
    ("InputLayout obs_dim 0", lambda: InputLayout(0, 2), ValueError, "obs_dim must be at least 1"),
    ("InputLayout obs_dim True", lambda: InputLayout(True, 2), TypeError, "obs_dim must be an integer"),
    ("InputLayout action_dim -1", lambda: InputLayout(4, -1), ValueError, "action_dim must be at least 0"),
    ("InputLayout action_dim 1.5", lambda: InputLayout(4, 1.5), TypeError, "action_dim must be an integer"),
    ("InputLayout hidden text", lambda: InputLayout(4, 2, hidden="1"), TypeError,
     "hidden dims must be a sequence of integers"),
    ("InputLayout hidden range", lambda: InputLayout(4, 2, hidden=(4,)), ValueError,
     "dim 4 out of range for an observation of width 4"),
    ("InputLayout hidden all", lambda: InputLayout(4, 2, hidden=(0, 1, 2, 3)), ValueError,
     "cannot drop all 4 observation dims"),
    ("InputLayout prev_action yes", lambda: InputLayout(4, 2, prev_action="yes"), TypeError,
     "prev_action must be True or False"),
    ("InputLayout prev_action without width", lambda: InputLayout(4, 0, prev_action=True), ValueError,
     "prev_action needs the action's width"),
    ("InputLayout latent_dim -1", lambda: InputLayout(4, 2, latent_dim=-1), ValueError,
     "latent_dim must be at least 0"),
    ("InputLayout with_latent no latent_dim", lambda: LAYOUT.with_latent(_NoLatentDim()), TypeError,
     "substitution must have an integer latent_dim"),
    ("InputLayout with_latent array", lambda: LAYOUT.with_latent(np.eye(2)), TypeError,
     "substitution must have a transform method"),
    ("InputLayout wrap env", lambda: LAYOUT.wrap("Hopper-v5"), TypeError, "env must be a gymnasium environment"),
    ("InputLayout make_env env_id", lambda: LAYOUT.make_env(3), TypeError, "env_id must be a gymnasium id"),
    ("InputLayout wrap_vector", lambda: LAYOUT.wrap_vector(3), TypeError, "substitution must have a transform"),
    ("assemble states width", lambda: LAYOUT.assemble(X, PREV, X[:, :1]), ValueError,
     "states must have 3 columns (the kept dims); got shape (40, 4)"),
    ("assemble states 1-d", lambda: LAYOUT.assemble(X[:, 0], PREV, X[:, :1]), ValueError,
     "states must have shape (n, d)"),
    ("assemble states NaN", lambda: LAYOUT.assemble(_nan(X[:, :3]), PREV, X[:, :1]), ValueError,
     "states contains NaN"),
    ("assemble states strings", lambda: LAYOUT.assemble(X[:, :3].astype(str), PREV, X[:, :1]), TypeError,
     "states must hold real numbers"),
    ("assemble prev_actions missing", lambda: LAYOUT.assemble(X[:, :3], None, X[:, :1]), ValueError,
     "prev_actions must have 2 columns for this input layout; got none"),
    ("assemble prev_actions width", lambda: LAYOUT.assemble(X[:, :3], X[:, :1], X[:, :1]), ValueError,
     "prev_actions must have 2 columns for this input layout; got shape (40, 1)"),
    ("assemble prev_actions rows", lambda: LAYOUT.assemble(X[:, :3], PREV[:-1], X[:, :1]), ValueError,
     "prev_actions must have one row per row of states (40); got 39"),
    ("assemble z NaN", lambda: LAYOUT.assemble(X[:, :3], PREV, _nan(X[:, :1])), ValueError, "z contains NaN"),
    ("assemble z rows", lambda: LAYOUT.assemble(X[:, :3], PREV, X[:3, :1]), ValueError,
     "z must have one row per row of states (40); got 3"),
    ("assemble z not in the layout", lambda: InputLayout(4, 2).assemble(X, None, X[:, :1]), ValueError,
     "z was given but this input layout has no z columns (latent_dim=0)"),
    ("assemble prev_actions not in the layout", lambda: InputLayout(4, 2).assemble(X, PREV), ValueError,
     "prev_actions was given but this input layout has no prev_actions columns (prev_action=False)"),
    ("InputLayout inputs demos", lambda: LAYOUT.inputs(X), TypeError, "demos must be Demonstrations"),
    # ------------------------------------------------------------------------------ deconf.il.hidden_dims
    ("HiddenDims text", lambda: HiddenDims("23"), TypeError, "hidden dims must be a sequence of integers"),
    ("HiddenDims int", lambda: HiddenDims(2), TypeError, "hidden dims must be a sequence of integers"),
    ("HiddenDims 1.5", lambda: HiddenDims((1.5,)), TypeError, "hidden dims must be integers"),
    ("HiddenDims bool", lambda: HiddenDims((True,)), TypeError, "hidden dims must be integers"),
    ("HiddenDims negative", lambda: HiddenDims((-1,)), ValueError, "hidden dims are 0-based indices >= 0"),
    ("HiddenDims repeated", lambda: HiddenDims((2, 2)), ValueError, "hidden dims repeat an index"),
    ("HiddenDims.parse garbage", lambda: HiddenDims.parse("thigh"), ValueError,
     "text must be a hidden-dims string such as '2,3', 'drop2_3' or 'full'; got 'thigh'"),
    ("HiddenDims.parse None", lambda: HiddenDims.parse(None), ValueError, "text must be a hidden-dims string"),
    ("HiddenDims.parse 1.5", lambda: HiddenDims.parse("1.5"), ValueError, "text must be a hidden-dims string"),
    ("HiddenDims.parse negative", lambda: HiddenDims.parse("drop-1"), ValueError,
     "text must be a hidden-dims string"),
    ("HiddenDims kept obs_dim 0", lambda: HiddenDims(()).kept(0), ValueError, "obs_dim must be at least 1"),
    ("HiddenDims kept obs_dim text", lambda: HiddenDims((1,)).kept("11"), TypeError, "obs_dim must be an integer"),
    ("HiddenDims kept range", lambda: HiddenDims((11,)).kept(11), ValueError,
     "dim 11 out of range for an observation of width 11"),
    ("HiddenDims describe task", lambda: HiddenDims((1,)).describe("ant"), ValueError, "unknown task 'ant'"),
    # -------------------------------------------------------------------------------- deconf.il.benchmark
    ("positions_only selection", lambda: positions_only("hopper", "velocities"), ValueError,
     "selection must be one of"),
    ("positions_only task", lambda: positions_only(3), TypeError, "task must be a task name or a Task"),
    ("positions_only palr on a user's task", lambda: positions_only(Task(**PENDULUM)), ValueError,
     "selection='palr' covers"),
    ("first_transitions demos", lambda: first_transitions(X), TypeError, "demos must be Demonstrations"),
    ("first_transitions n 0", lambda: first_transitions(DEMOS, 0), ValueError, "n must be at least 1"),
    ("first_transitions n 1.5", lambda: first_transitions(DEMOS, 1.5), TypeError, "n must be an integer"),
    ("first_transitions n too many", lambda: first_transitions(DEMOS, 41), ValueError, "n=41 transitions asked"),
    ("first_transitions single-row cut", lambda: first_transitions(DEMOS, 11), ValueError,
     "n=11 cuts the last episode after its first row"),
    ("scores returns NaN", lambda: scores([1.0, np.nan], "hopper"), ValueError, "returns contains NaN"),
    ("scores returns empty", lambda: scores([], "hopper"), ValueError, "returns has 0 row"),
    ("scores expert_return text", lambda: scores([1.0], "hopper", "3000"), TypeError,
     "expert_return must be a number"),
    ("scores expert_return missing", lambda: scores([1.0], Task(**PENDULUM, reference_returns=(0, 1))), ValueError,
     "expert_return is needed"),
    # ------------------------------------------------------------------------------- deconf.il.bc files
    ("load_policy int", lambda: load_policy(3), TypeError,
     "path must be a file path (str or pathlib.Path); got 3 (int)"),
    ("load_policy None", lambda: load_policy(None), TypeError, "path must be a file path"),
    ("load_policy missing", lambda: load_policy("no/such/policy.safetensors"), FileNotFoundError, "no such file"),
    ("BCPolicy save path", lambda: train_bc(X, Y, epochs=1, hidden=(3,)).save(["a"]), TypeError,
     "path must be a file path"),
]

#: (name, write a file into a folder, load it, expected error, fragment): files the loaders cannot use
BAD_FILES = [
    ("load_policy text file", _write_text, load_policy, ValueError, "is not a readable deconf file"),
    ("load_policy encoder file", _write_encoder, load_policy, ValueError,
     "holds a deconf 'encoder_policy', not a bc_policy"),
    ("load_policy folder", lambda tmp: tmp, load_policy, FileNotFoundError, "no such file"),
    ("load_encoder_policy text file", _write_text, load_encoder_policy, ValueError, "is not a readable deconf file"),
    ("load_encoder_policy BC file", _write_bc, load_encoder_policy, ValueError,
     "holds a deconf 'bc_policy', not an encoder_policy"),
]


@pytest.mark.parametrize("call,exc,fragment", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_a_value_the_newer_il_parts_cannot_use_is_one_clear_error(call, exc, fragment):
    before = dict(TASKS)
    with pytest.raises(exc) as info:
        call()
    assert fragment in str(info.value), str(info.value)
    assert TASKS == before  # a refused registration leaves the registry as it was


@pytest.mark.parametrize("write,load,exc,fragment", [b[1:] for b in BAD_FILES], ids=[b[0] for b in BAD_FILES])
def test_a_file_the_loaders_cannot_use_is_one_clear_error(write, load, exc, fragment, tmp_path):
    with pytest.raises(exc) as info:
        load(write(tmp_path))
    assert fragment in str(info.value), str(info.value)


def test_good_arguments_of_every_kind_are_still_accepted(tmp_path):
    """numpy integers and floats, lists for tuples, paths as str: the checks refuse only what cannot be used."""
    tiny = {**TINY, "epochs": np.int64(1), "batch_size": np.int32(16), "encoder_hidden": [4], "lr": np.float32(1e-3)}
    fca = train_fca(X.tolist(), Y, PREV, FCASettings(**tiny, adversary_steps=np.int64(1), adversary_hidden=[3]),
                    seed=np.int64(0), progress=np.bool_(False))
    palr = train_palr(torch.as_tensor(X), Y, PREV, PALRSettings(**tiny, bandwidth=np.float64(2.0)), seed=0)
    for pol in (fca, palr):
        assert pol.predict(X).shape == (40, 2) and np.isfinite(pol.predict(X)).all()
    assert FCASettings(**tiny).encoder_hidden == (4,)
    # the HSCIC helpers on tensors, as in training; the result is the training loop's, unchanged
    w = hscic_weights(T[:, 2:], bandwidth=np.float32(1.0))
    assert torch.equal(hscic(T[:, :2], T[:, 1:3], T[:, 2:], weights=w), hscic(T[:, :2], T[:, 1:3], T[:, 2:]))
    assert gaussian_gram(T, 1).shape == (8, 8)
    # History and the BC-OH settings
    hist = History(window=np.int64(2), columns=np.array([0, 2]))
    assert hist.columns == (0, 2) and hist.width(np.int64(4)) == 4 and hist.inputs(DEMOS).shape == (40, 4)
    bcoh = train_history_bc(hist.inputs(DEMOS), Y, HistoryBCSettings(epochs=np.int64(1), hidden=[4], robust=False),
                            seed=np.int64(1))
    assert bcoh.predict(hist.inputs(DEMOS)).shape == (40, 2)
    # policy files: str and Path both load
    path = fca.save(str(tmp_path / "fca.safetensors"))
    assert load_encoder_policy(str(path)).predict(X).shape == (40, 2)
    assert load_policy(_write_bc(tmp_path)).predict(X).shape == (40, 2)
    # toys
    env = HiddenVelocityEnv(dt=np.float32(0.1), max_steps=np.int64(5), x_max=2)
    obs, _ = env.reset(seed=0)
    assert env.max_steps == 5 and obs.shape == (2,) and PDExpert(kp=np.float64(16), kd=8).predict(obs).shape == (1,)
    assert ActuatorLeakEnv(effort_lag=0).effort_lag == 0.0
    assert ActuatorLeakEnv(effort_lag=np.float32(0.5)).effort_lag == 0.5
    assert actuator_leak_expert().plant_gain == 2.0
    assert actuator_leak_expert({"plant_gain": np.float64(3)}).plant_gain == 3
    # tasks: numpy integers and lists are made tuples of int; the registry is left as it was
    task = Task("pendulum", "InvertedPendulum-v5", ["x", "theta", "v_x", "v_theta"], np.array([0, 1]), [2, 3],
                np.int64(1), max_episode_steps=np.int64(500), dt=np.float32(0.04), expert_path="a.safetensors",
                hidden={"pole angle hidden": [np.int64(1)]}, reference_returns=(np.float64(0), 1000))
    assert task.positions == (0, 1) and task.obs_names == ("x", "theta", "v_x", "v_theta")
    assert task.action_dim == 1 and type(task.action_dim) is int and task.expert_path == Path("a.safetensors")
    assert task.hidden == {"pole angle hidden": (1,)} and task.dims_label((1,)) == "pole angle hidden"
    assert task.normalized_score(500) == 50.0 and np.allclose(task.normalized_score(np.array([0.0, 1000.0])), [0, 100])
    assert np.allclose(task.normalized_score([0.0, np.nan]), [0.0, np.nan], equal_nan=True)  # a missing run: NaN
    hopper = get_task("HOPPER-v5")
    assert hopper.velocity_of(np.int64(1)) == 7 and hopper.velocity_of(7) is None
    assert hopper.dims_label(np.array([2, 3])) == "thigh and leg angles hidden"
    assert hopper.dims_label(()) == "nothing hidden"
    try:
        assert register_task(task, overwrite=np.bool_(False)) is get_task("pendulum")
        assert register_task(task, overwrite=True) is task
    finally:
        TASKS.pop("pendulum", None)
    # the input layout and hidden dims
    layout = InputLayout(np.int64(4), np.int64(2), hidden=[np.int64(1)], prev_action=np.bool_(True))
    assert layout.with_latent(_Sub()).latent_dim == 1 and layout.with_latent(None) == layout
    rows = LAYOUT.assemble(X[:, :3].tolist(), PREV, X[:, :1].astype(np.float32))
    assert rows.shape == (40, 6) and rows.dtype == np.float64
    assert LAYOUT.inputs(DEMOS, _Sub()).shape == (40, 6) and layout.inputs(DEMOS).shape == (40, 5)
    assert LAYOUT.assemble(X[:0, :3], PREV[:0], X[:0, :1]).shape == (0, 6)
    assert HiddenDims.parse("drop2_3") == HiddenDims.parse(" 2,3 ") == (2, 3) and HiddenDims.parse("full") == ()
    assert HiddenDims.parse("") == () and HiddenDims(np.array([3, 1])).kept(np.int64(4)) == (0, 2)
