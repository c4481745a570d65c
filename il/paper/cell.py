"""One experiment cell: demonstrations -> (substitute confounder) -> BC (+ mask intervention) -> returns.

A *cell* is one configuration (:class:`~deconf.il.paper.protocol.CellConfig`) trained with one seed under a
:class:`~deconf.il.paper.protocol.Profile`. Everything the paper's tables and the demo report is computed here,
so the demo, the experiment sweep and the tests run the same code.

Deconfounder choices
--------------------
``"none"``
    BC on the confounded input ``[x, prev_action]``.
``"ppca"``, ``"vae"``, ``"pf"``, ``"def"``
    Append z = E[Z | x] from that factor model (fitted on the kept state x).
``"lgssm"``, ``"dmm"``
    Append the filtered z_t = E[Z_t | x_{1:t}] of a sequence model (fitted on the episodes of the kept state;
    filtered online in the environment).
``"lgssmint"``
    The same with the integrator LGSSM, ``LinearGaussianSSM(k, inputs="integrators")`` (k = 16 plain states + one
    integrator per kept column; :data:`~deconf.il.paper.protocol.MODEL_VARIANTS`).
``"random"``
    Control: append k random projections of the standardized x instead of z.
``"history"``
    Control: append lagged frames of the kept state (:class:`~deconf.il.controls.HistoryStack`).
``"physics"``
    Control that knows the physics: append the integral of each hidden position's own velocity column
    (:class:`~deconf.il.controls.PhysicsControl`), the limit a learned z is measured against.
``"oracle"``
    BC on the full clean observation (nothing dropped, no previous action).
``"expert"``
    The task's bundled expert itself.

References
----------
de Haan, Jayaraman & Levine (2019). Causal confusion in imitation learning. NeurIPS.
Wang & Blei (2019). The blessings of multiple causes. JASA.
"""

from __future__ import annotations

import functools
import hashlib
import json
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from deconf.il.bc import BCConfig, load_policy, train_bc
from deconf.il.controls import HistoryStack, PhysicsControl, RandomProjection
from deconf.il.dagger import dagger
from deconf.il.demonstrations import Demonstrations
from deconf.il.envs import make_env
from deconf.il.input_layout import InputLayout
from deconf.il.evaluate import EvalResult, evaluate, heldout_r2
from deconf.il.mask_intervention import mask_intervention
from deconf.il.paper.protocol import (
    FACTOR_DECONFOUNDERS, CellConfig, Choices, Profile, eval_seed, task_models,
)

@dataclass
class CellResult:
    """What one (cell, seed) produced. Arrays: returns (e,), curve (T,), mask (d,)."""

    returns: np.ndarray
    episode_seeds: np.ndarray
    curve: np.ndarray
    mask: str = ""
    refit_mask: str = ""
    input_names: str = ""
    r2_z: float = float("nan")
    r2_x: float = float("nan")
    r2_xz: float = float("nan")
    pvalue: float = float("nan")
    calibration: float = float("nan")
    seconds: float = float("nan")
    refit_returns: np.ndarray | None = None
    expert_queries: int = 0
    episodes_used: int = 0

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))


def run_cell(
    cell: CellConfig,
    demos: Demonstrations,
    profile: Profile,
    *,
    seed: int,
    expert: Any = None,
    substitution: Any = None,
    progress: bool = False,
    bc_store: str | Path | None = None,
) -> CellResult:
    """Train and evaluate one configuration with one seed.

    Parameters
    ----------
    cell : CellConfig
    demos : Demonstrations
        Expert demonstrations with full clean observations.
    profile : Profile
    seed : int
        Seeds the factor model, BC, mask search and evaluation episodes (evaluation episodes start at
        ``10_000 * (seed + 1)`` so they never coincide with the demonstrations' reset seeds).
    expert : policy, optional
        Needed for ``deconfounder="expert"``.
    substitution : Substitution, optional
        An already fitted (and checked) substitution for this cell's factor model, reused instead of refitting.
    bc_store : path, optional
        A folder where plain BC fits are saved and looked up (:func:`shared_bc`'s ``store``): a DAgger cell's
        first round is the plain BC of its inputs, which a BC cell in another process may have trained.
    """
    import time

    t0 = time.perf_counter()
    torch.manual_seed(seed)
    ep_seed = eval_seed(seed)
    steps = {} if profile.max_episode_steps is None else {"max_episode_steps": profile.max_episode_steps}
    env_id = profile.task_record.env_id
    if cell.deconfounder == "expert":
        res = evaluate(expert, lambda: make_env(env_id, **steps), profile.eval_episodes, seed=ep_seed)
        return CellResult(res.returns, res.seeds, np.full(profile.mask.iterations, np.nan), seconds=time.perf_counter() - t0)

    sub, extra = fit_substitute(cell, demos, profile, seed=seed, substitution=substitution)
    if sub is not None and cell.hidden:
        extra.update(substitute_r2(sub, demos, cell.hidden))
    layout = cell_layout(cell, demos).with_latent(sub)
    inputs = layout.inputs(demos, sub)

    def env_fn():  # z is appended for all sub-envs at once by evaluate (layout.wrap_vector)
        return layout.make_env(env_id, **steps)

    wrap = layout.wrap_vector(sub)
    where = _EvalSetting(layout, sub, env_id, tuple(sorted(steps.items())), env_fn, wrap)
    policy, mask, trained = _train(cell, profile, inputs, demos.actions, where, layout=layout, seed=seed,
                                   expert=expert, progress=progress, bc_store=bc_store)
    extra.update(trained)
    res = shared_evaluate(policy, where, profile.eval_episodes, seed=ep_seed, mask=mask)
    return CellResult(res.returns, res.seeds, input_names=",".join(layout.names), seconds=time.perf_counter() - t0,
                      **extra)


def cell_layout(cell: CellConfig, demos: Demonstrations) -> InputLayout:
    """The policy input of a cell before z: its hidden dims and, except for the oracle, the previous action."""
    prev = cell.prev_action and cell.deconfounder != "oracle"
    return InputLayout(demos.observations.shape[1], demos.actions.shape[1], cell.hidden, prev)


def fit_substitute(cell: CellConfig, demos: Demonstrations, profile: Profile, *, seed: int,
                   substitution: Any = None) -> tuple[Any, dict[str, float]]:
    """The cell's substitute (a checked factor-model substitution, a control, or None) and its check numbers.

    ``substitution``, when given, is reused instead of fitting the cell's factor model.
    """
    drop = cell.hidden
    x = demos.states(drop)
    if cell.deconfounder in FACTOR_DECONFOUNDERS:
        import deconf

        sub = substitution
        if sub is None:
            check = profile.check_samples > 0 and (profile.check_seeds is None or seed < profile.check_seeds)
            model, settings = profile.factor_model(cell.deconfounder)  # "lgssmint": "lgssm", inputs="integrators"
            if settings.get("inputs") == "controls":  # "lgssmctl": the actions drive the state
                settings = {**settings, "controls": demos.actions}
            sub = deconf.substitute(
                x, model, cell.latent_dim, episode_starts=demos.episode_starts, check=check, seed=seed,
                check_kwargs={"num_samples": profile.check_samples} if check else None, **settings,
            )
        if sub.check is None:
            return sub, {}
        return sub, {"pvalue": float(sub.check.pvalue), "calibration": float(sub.check.calibration)}
    if cell.deconfounder == "random":
        return RandomProjection(x, cell.latent_dim, seed=seed), {}
    if cell.deconfounder == "history":
        return HistoryStack(x.shape[1]), {}
    if cell.deconfounder == "physics":
        return PhysicsControl(profile.task, drop), {}
    return None, {}


def substitute_r2(sub: Any, demos: Demonstrations, drop: tuple[int, ...]) -> dict[str, float]:
    """Held-out R^2 with which z, x and [x, z] linearly predict the dropped dims (:func:`heldout_r2`)."""
    x, z = demos.states(drop), demos.substitute(sub, drop)
    target = demos.dropped_states(drop)
    return {"r2_z": heldout_r2(z, target, demos.episode_ids), "r2_x": heldout_r2(x, target, demos.episode_ids),
            "r2_xz": heldout_r2(np.c_[x, z], target, demos.episode_ids)}


def _train(cell: CellConfig, profile: Profile, inputs: np.ndarray, actions: np.ndarray, where: "_EvalSetting", *,
           layout: InputLayout, seed: int, expert: Any, progress: bool,
           bc_store: str | Path | None = None) -> tuple[Any, np.ndarray | None, dict[str, Any]]:
    """Train the cell's policy (BC, DAgger, or a graph-conditioned BC and its mask search); returns the policy, the
    mask it runs under (None: a plain policy) and what the training recorded (curve, mask, budgets, refit
    returns)."""
    env_fn, wrap = where.env_fn, where.wrap
    config = profile.bc_config()
    bc = {"seed": seed, "progress": progress}
    # curves of every cell have the profile's iteration count (NaN-padded), so cells stack in one results file
    T = max([profile.mask.iterations] + [profile.mask_settings(m).iterations for m in profile.mask_modes])
    out: dict[str, Any] = {"curve": np.full(T, np.nan), "mask": ""}
    if cell.dagger:
        if expert is None:
            raise ValueError("a DAgger cell needs the expert (expert=)")
        budget = profile.mask_settings("expert")  # DAgger at the expert-query budget (the guard's labels too)
        guard_labels = 2 * budget.guard_labels if budget.guard_episodes > 0 and profile.refit else 0
        dag = dagger(expert, env_fn, inputs, actions, iterations=budget.iterations,
                     episodes_per_iteration=budget.episodes_per_iteration,
                     expert_labels=budget.expert_labels + guard_labels, seed=seed, config=config, wrap_vector=wrap,
                     fit=lambda x, y, **kw: shared_bc(x, y, store=bc_store if x is inputs else None, **kw))
        # (round 0 is given ``inputs`` itself: the plain BC fit of this cell's inputs, from the store if a BC cell
        # of another job saved it)
        out.update(expert_queries=int(dag.expert_queries), episodes_used=int(dag.episodes))
        return dag.policy, None, out
    if not cell.mask_learning:
        return shared_bc(inputs, actions, config, store=bc_store, **bc), None, out
    groups = layout.groups if profile.mask_groups else None
    policy = shared_bc(inputs, actions, config, graph_conditioned=True, groups=groups, **bc)
    if cell.mask_mode == "expert" and expert is None:
        raise ValueError("an expert-query mask search needs the expert (expert=)")

    def refit(graph: np.ndarray) -> Any:
        if graph.any():  # refit_bc's plain BC on the kept columns (through the memo: all columns = plain BC)
            return shared_bc(inputs, actions, config, columns=np.flatnonzero(graph).tolist(), **bc).predict
        mean_action = actions.mean(0)  # a graph that keeps no input: the best such policy is the mean action
        return lambda obs: np.broadcast_to(mean_action, (len(obs), len(mean_action)))

    search = mask_intervention(policy, env_fn, profile.mask_settings(cell.mask_mode), seed=seed,
                               progress=progress, expert=expert if cell.mask_mode == "expert" else None,
                               groups=groups, wrap_vector=wrap, refit=refit if profile.refit else None,
                               mode_cache=_mode_cache(policy, where, profile.mask_settings(cell.mask_mode)))
    mask = search.mask.astype(np.float32)
    curve = np.asarray(search.mode_returns, dtype=np.float64)
    out["curve"][: len(curve)] = curve
    out.update(mask="".join(str(int(b)) for b in search.mask),
               expert_queries=int(search.expert_queries), episodes_used=int(search.episodes))
    if profile.refit:
        out["refit_mask"] = "".join(str(int(b)) for b in search.refit_mask)
        out["refit_returns"] = shared_evaluate(search.refit_policy, where, profile.eval_episodes,
                                               seed=eval_seed(seed)).returns
    return policy, mask, out


@dataclass(frozen=True)
class _EvalSetting:
    """Where a cell's policies are evaluated: its input layout, substitution and env (with the builders made from
    them); :func:`shared_evaluate` keys on everything but the builders."""

    layout: InputLayout
    substitution: Any
    env_id: str
    make_kwargs: tuple[tuple[str, Any], ...]
    env_fn: Any
    wrap: Any


#: evaluations of this process: key -> (the objects the key names by id, kept alive; the result)
_EVAL_MEMO: OrderedDict[tuple, tuple[tuple, Any]] = OrderedDict()
EVAL_MEMO_SIZE = 32


def shared_evaluate(policy: Any, where: _EvalSetting, n_episodes: int, *, seed: int,
                    mask: np.ndarray | None = None) -> EvalResult:
    """:func:`~deconf.il.evaluate.evaluate` of ``policy`` (under ``mask``, for a graph-conditioned policy) in a
    cell's setting, memoized in this process.

    A policy and a substitution are read-only once trained and the episodes are seeded, so an evaluation is a
    function of (the policy object, the mask, the layout, the substitution object, the env, the episodes, the seed):
    the cells of one job that evaluate the same policy share one rollout (a mask search's refit on all inputs is the
    plain BC cell's policy; both mask modes often settle on the same graph). Objects are keyed by identity and kept
    alive by the memo, so an id is never reused while its entry lives. A bound method (``policy.predict``) is keyed
    by its object. Keeps the last :data:`EVAL_MEMO_SIZE` results.
    """
    if hasattr(policy, "predict"):  # a BCPolicy (a torch module, whose __call__ takes tensors)
        owner, act = policy, policy.predict
    elif getattr(policy, "__name__", "") == "predict" and hasattr(policy, "__self__"):
        owner, act = policy.__self__, policy  # a bound predict is keyed by its policy
    else:
        owner, act = policy, policy
    bits = None
    if mask is not None:
        m = np.asarray(mask, dtype=np.float32)
        bits = tuple(m.tolist())
        act = lambda obs: owner.predict(obs, mask=m)  # noqa: E731
    key = (id(owner), bits, where.layout, id(where.substitution), where.env_id, where.make_kwargs, int(n_episodes),
           int(seed))
    if key in _EVAL_MEMO:
        _EVAL_MEMO.move_to_end(key)
        return _EVAL_MEMO[key][1]
    res = evaluate(act, where.env_fn, n_episodes, seed=seed, wrap_vector=where.wrap)
    _EVAL_MEMO[key] = ((owner, where.substitution), res)
    while len(_EVAL_MEMO) > EVAL_MEMO_SIZE:
        _EVAL_MEMO.popitem(last=False)
    return res


#: the mask searches' mode evaluations of this process: (policy, setting, episodes, seed) -> (policy, cache)
_MODE_CACHES: OrderedDict[tuple, tuple[Any, dict]] = OrderedDict()


def _mode_cache(policy: Any, where: _EvalSetting, config: Any) -> dict[tuple[int, ...], float]:
    """The mode-evaluation cache that mask searches of ``policy`` in ``where`` with ``config``'s ``eval_episodes``
    and ``eval_seed`` share (both modes of a cell's inputs; :func:`~deconf.il.mask_intervention.mask_intervention`'s
    ``mode_cache``). Keyed and kept alive as :func:`shared_evaluate`'s memo."""
    key = (id(policy), where.layout, id(where.substitution), where.env_id, where.make_kwargs, config.eval_episodes,
           config.eval_seed)
    if key not in _MODE_CACHES:
        _MODE_CACHES[key] = ((policy, where.substitution), {})
    _MODE_CACHES.move_to_end(key)
    while len(_MODE_CACHES) > EVAL_MEMO_SIZE:
        _MODE_CACHES.popitem(last=False)
    return _MODE_CACHES[key][1]


#: trained policies of this process, by :func:`_bc_key` (most recent last)
_BC_MEMO: OrderedDict[str, Any] = OrderedDict()
BC_MEMO_SIZE = 6


def _bc_key(inputs: Any, actions: Any, kwargs: dict[str, Any]) -> str | None:
    """A digest of everything :func:`train_bc` reads: the data (bytes, shapes, dtypes), the resolved recipe
    (:class:`~deconf.il.bc.BCConfig`), the per-call settings with their defaults filled in, and torch's thread
    count and default dtype. None when a setting is not plain data (then the fit is not shared)."""
    def digest(a: Any) -> str:
        a = np.ascontiguousarray(a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else a)
        if a.dtype.kind not in "biuf":
            raise TypeError(f"cannot key an array of dtype {a.dtype}")
        return hashlib.sha256(repr((a.shape, a.dtype.str)).encode() + a.tobytes()).hexdigest()

    def plain(o: Any) -> Any:
        if isinstance(o, (np.ndarray, torch.Tensor)):
            return digest(o)
        if isinstance(o, np.generic):
            return o.item()
        raise TypeError(f"cannot key a {type(o).__name__}")

    kw = dict(kwargs)
    per_call = {"seed": 0, "graph_conditioned": False, "episode_ids": None, "groups": None, "columns": None}
    call = {k: kw.pop(k, default) for k, default in per_call.items()}
    kw.pop("progress", None)
    try:
        recipe = BCConfig.from_kwargs(kw.pop("config", None), robust=kw.pop("robust", None), **kw)
    except (TypeError, ValueError):
        return None  # train_bc will raise its own error
    cols = call["columns"]
    if cols is not None and list(np.asarray(cols).tolist()) == list(range(np.shape(inputs)[1])):
        call["columns"] = None  # a refit on all columns is plain BC bit for bit (tested)
    try:
        text = json.dumps([digest(np.asarray(inputs)), digest(np.asarray(actions)), recipe.to_dict(), call,
                           torch.get_num_threads(), str(torch.get_default_dtype())], sort_keys=True, default=plain)
    except (TypeError, ValueError):
        return None
    return hashlib.sha256(text.encode()).hexdigest()


@functools.cache
def _store_salt() -> str:
    """What a stored fit depends on beyond :func:`_bc_key`: the machine and libraries (the CPU model, its vector
    extensions, numpy, torch, mujoco: :func:`~deconf.il.paper.machine.machine_id`) and the BC code
    itself (a digest of ``deconf/il/bc.py``), so a shared folder never hands one host's or one version's fit to
    another."""
    from deconf.il import bc as bc_module
    from deconf.il.paper.machine import machine_id

    code = hashlib.sha256(Path(bc_module.__file__).read_bytes()).hexdigest()[:16]
    return f"{machine_id()}; bc {code}"


def _store_path(store: str | Path, key: str) -> Path:
    return Path(store) / f"{hashlib.sha256(f'{key}; {_store_salt()}'.encode()).hexdigest()}.safetensors"


def _save_to_store(policy: Any, path: Path | None) -> None:
    if path is None:
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        policy.save(path)
    except OSError:  # the store is a cache: another process writing the same fit, or a full disk
        pass


def shared_bc(inputs: np.ndarray, actions: np.ndarray, config: BCConfig | None = None, *,
              store: str | Path | None = None, **kwargs: Any) -> Any:
    """:func:`~deconf.il.bc.train_bc`, memoized in this process (and, with ``store``, on disk).

    ``train_bc`` is a pure function of its arguments (it seeds its own generators and leaves the global RNG
    alone), so cells of one seed that train the same network share one fit: plain BC, the guard's refit on all
    inputs (in both mask modes), and the graph-conditioned policy of both mask modes. Fits are keyed by the
    resolved recipe, so a :class:`~deconf.il.bc.BCConfig` and the keywords that describe it share one. The
    policies are returned in eval mode and only ever read. Keeps the last :data:`BC_MEMO_SIZE` policies.

    ``store`` (a folder, e.g. a sweep's ``fits/bc``): a fit is also saved there as ``<key>.safetensors``
    (:meth:`~deconf.il.bc.BCPolicy.save`, which round-trips bit for bit) and loaded by any later process that asks
    for it, e.g. a DAgger job's first round, which is the plain BC of its cell's inputs, or a job resumed after an
    interruption. The file name also digests the machine, the libraries and the BC code (:func:`_store_salt`), so
    another host or version never loads it; a file that does not load is refitted and rewritten.
    """
    if config is not None:
        kwargs = {**kwargs, "config": config}
    key = _bc_key(inputs, actions, kwargs)
    if key is None:
        return train_bc(inputs, actions, **kwargs)
    if key in _BC_MEMO:
        _BC_MEMO.move_to_end(key)
        if store is not None and not _store_path(store, key).exists():  # trained here before the store was named
            _save_to_store(_BC_MEMO[key], _store_path(store, key))
        return _BC_MEMO[key]
    path = None if store is None else _store_path(store, key)
    policy = None
    if path is not None and path.exists():
        try:
            with torch.random.fork_rng(devices=[]):  # building the module draws its initial weights
                policy = load_policy(path)
        except (OSError, ValueError):  # gone, damaged or foreign: refit below and overwrite it
            policy = None
    if policy is None:
        policy = train_bc(inputs, actions, **kwargs)
        _save_to_store(policy, path)
    _BC_MEMO[key] = policy
    while len(_BC_MEMO) > BC_MEMO_SIZE:
        _BC_MEMO.popitem(last=False)
    return policy


def choose(drop: tuple[int, ...], demos: Demonstrations, profile: Profile, *, seed: int = 0,
           progress: bool = False) -> tuple[Choices, Any, Any]:
    """k per factor model and the best static and sequence model for one dropped-dims setting, chosen by
    :func:`deconf.compare` (held-out log-likelihood, one-standard-error rule) on the kept state's episodes.

    Returns the :class:`~deconf.il.paper.protocol.Choices` and the two comparison Datasets (static, sequence).
    """
    import deconf
    from deconf.checks import select

    if not profile.compare:
        raise ValueError(f"profile {profile.name!r} has no compare settings; give the choices explicitly")
    import xarray as xr

    x = demos.states(drop)
    grids = profile.compare["latent_dims"]
    kw = {"seed": seed, "num_samples": int(profile.compare.get("num_samples", 100)), "progress": progress}
    k, family = {}, []
    static_models, sequence_models = task_models(profile.task)
    for models, starts in ((static_models, None), (sequence_models, demos.episode_starts)):
        # one compare per model (each has its own k grid); one seed, so every fit predicts the same held-out entries
        per_model = [deconf.compare(x, [m], tuple(grids[m]), episode_starts=starts,
                                    model_kwargs={m: profile.model_settings(m)}, **kw) for m in models]
        for m, ds in zip(models, per_model):
            k[m] = int(ds.attrs["chosen_latent_dim"])
        merged = xr.concat([ds.drop_vars("chosen") for ds in per_model], dim="model", join="outer",
                           combine_attrs="drop_conflicts")
        family.append(select(merged))
    static, seq = family
    ch = Choices(k, str(static.attrs["chosen_model"]), str(seq.attrs["chosen_model"]))
    return ch, static, seq
