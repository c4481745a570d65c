"""The positions-only copycat benchmark: deconf beside BC-SO, BC-OH, FCA and PALR on the same expert data.

The field's test for behavioral cloning from observation histories (Wen et al. 2020; Seo et al. 2023, whose
protocol this follows on our own data): a MuJoCo robot with its velocities hidden, the first 30,000 transitions of
the bundled expert's episodes (:func:`deconf.il.benchmark.first_transitions`), histories of W = 2 and 4 frames,
and the return of 20 evaluation episodes per training seed, as a percentage of the expert's and D4RL-normalized.
The hidden velocities are the confounders a sequential deconfounder should recover from the position history.

Rows (:func:`benchmark_rows`; the key in brackets):

* references: the expert on the full observation [``expert``], robust BC on the full observation [``oracle``],
  DAgger on the W-frame history at the expert-query budget of the study's profile [``dagger-W2``];
* baselines: BC-SO, robust BC on the current positions [``bc-W1``]; BC-OH on W frames [``bc-W2``]; FCA
  [``fca-W2``] and PALR (the paper's penalty on the embedding) [``palr-W2``] on W frames
  (:mod:`deconf.il.history_bc`, :mod:`deconf.il.fca`, :mod:`deconf.il.palr`);
* deconf: BC on the positions and z_t, filtered online from the position history by the LGSSM or the DMM at the
  k :func:`deconf.compare` chooses on the training positions [``lgssm``, ``dmm``]; the LGSSM at its k with the
  action as its transition's control input, so that z is the state the action moves rather than a memory of past
  actions (``inputs="controls"``; the online filter is given the action taken) [``lgssmc``]; the integrator LGSSM
  (``inputs="integrators"``, the study's Table 6 model) at that k plus one integrator per position [``lgssmint``];
  the DMM at its k with the action in its transition and its guide (``inputs="controls"``) [``dmmc``];
  the study's history control,
  12 lagged frames spanning 48 steps [``history``]; the best sequence model refitted on the demonstrations and the
  positions of the learner's own rollouts (BC + its z, rolled out once; no expert labels), so the filter has seen
  the states the learner visits [``rollouts``]; and the guarded combination, the expert-query mask search over
  the groups current positions | z | the past W - 1 frames with the best sequence model's z, scored by its refit
  (plain BC on the inputs the search kept; the graph-conditioned policy's own returns are kept beside it)
  [``mask-W2``].

Every row trains on the same rows and is evaluated on the same reset seeds per training seed (so differences pair
by episode); each (row, seed) is one file under ``cells/``, fits are saved under ``fits/``, and the choice of k
under ``choices.json``, so an interrupted run resumes where it stopped. :func:`run_benchmark` runs it locally or
on Ray; :func:`write_report` writes ``RESULTS.md`` and ``returns.png`` beside ``results.nc``.

References
----------
Wen, Lin, Darrell, Jayaraman & Gao 2020, "Fighting Copycat Agents in Behavioral Cloning from Observation
Histories", NeurIPS. Seo, Hwang, Yang & Kim 2023, "Regularized Behavior Cloning for Blocking the Leakage of Past
Action Information", NeurIPS. Fu et al. 2020, "D4RL" (the normalization's reference returns).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import xarray as xr

from deconf.il.benchmark import PALR_COLUMNS, TRANSITIONS, WINDOWS, first_transitions, positions_only
from deconf.il.fca import FCASettings
from deconf.il.history_bc import History
from deconf.il.palr import PALRSettings
from deconf.il.paper.protocol import PROFILES, SEQUENCE_MODELS, Profile, eval_seed
from deconf.il.tasks import Task, get_task

#: rows that do not depend on W (one per seed); the others have one row per window
#: the LGSSM with the action as its transition's control input (``inputs="controls"``), at the LGSSM's k
CONTROLS_ROW = "lgssmc"
#: the integrator LGSSM (``inputs="integrators"``, the study's Table 6 model): the LGSSM's k plain states plus one
#: integrator per kept column
INTEGRATORS_ROW = "lgssmint"
#: the DMM with the action in its transition and its guide (``inputs="controls"``), at the DMM's k
DMM_CONTROLS_ROW = "dmmc"
#: the sequence-model variants with a row of their own: row -> (the registry model, its ``inputs``)
VARIANTS = {CONTROLS_ROW: ("lgssm", "controls"), INTEGRATORS_ROW: ("lgssm", "integrators"),
            DMM_CONTROLS_ROW: ("dmm", "controls")}
SINGLE = ("expert", "oracle", "history", *SEQUENCE_MODELS, *VARIANTS, "rollouts")
LABELS = {"expert": "expert (full observation)", "oracle": "oracle BC (full observation)", "bc": "BC-OH",
          "fca": "FCA", "palr": "PALR", "dagger": "DAgger (expert-query budget)", "history": "BC + history control",
          "lgssm": "BC + LGSSM z", "dmm": "BC + DMM z", "mask": "deconf: guarded mask search (refit)",
          CONTROLS_ROW: "BC + LGSSM z, the action as control input",
          INTEGRATORS_ROW: "BC + integrator LGSSM z",
          DMM_CONTROLS_ROW: "BC + DMM z, the action in its transition",
          "rollouts": "BC + best sequence z, refitted on learner rollouts"}
DECONF_ROWS = ("lgssm", "dmm", *VARIANTS, "rollouts", "mask")
#: the learner's rollouts of the ``rollouts`` row start from these reset seeds (+ 1000 * training seed + j), away
#: from the demonstrations' (0, 1, ...) and the evaluation's (:func:`~deconf.il.paper.protocol.eval_seed`)
ROLLOUT_SEED = 2_000_000
BASELINE_ROWS = ("bc", "fca", "palr")


@dataclass(frozen=True)
class BenchmarkProfile:
    """The budget of a benchmark run.

    Attributes
    ----------
    name : str
    study : str
        The study profile (:data:`deconf.il.paper.protocol.PROFILES`) that gives the BC recipe, the factor
        models' settings, the compare grids and the expert-query budget of the mask search and DAgger.
    transitions : int
        Training transitions, the first of the expert's episodes in order (30,000).
    windows : tuple of int
        History lengths W of the history methods (2, 4).
    eval_episodes : int
        Evaluation episodes per row and training seed (20).
    max_episode_steps : int or None
        Episode cap for data and evaluation (None: the task's).
    encoder_epochs : int or None
        Epochs of FCA's and PALR's training loop (None: their settings' default).
    columns : {"palr", "positions"}
        The observation columns the learner keeps (:func:`deconf.il.benchmark.positions_only`): ``"palr"``, the
        selection of PALR's code (HalfCheetah ``obs[0:4] + obs[8:13]``, which keeps some velocities), or
        ``"positions"``, the task's position columns (HalfCheetah's clean ``obs[0:8]``; the same as ``"palr"`` on
        Hopper and Walker2d).
    """

    name: str
    study: str = "paper"
    transitions: int = TRANSITIONS
    windows: tuple[int, ...] = WINDOWS
    eval_episodes: int = 20
    max_episode_steps: int | None = None
    encoder_epochs: int | None = None
    columns: str = "palr"

    def __post_init__(self) -> None:
        from deconf.il.benchmark import SELECTIONS
        from deconf.il.validation import check_choice

        check_choice(self.columns, "columns", SELECTIONS)

    def kept(self, task: str | Task) -> tuple[int, ...]:
        """The observation columns the learner keeps on ``task``, in increasing order."""
        return positions_only(task, self.columns)

    def study_profile(self, task: str | Task) -> Profile:
        """The study profile for ``task`` (its episode cap overridden by this one's)."""
        return replace(PROFILES[self.study], task=get_task(task).name, max_episode_steps=self.max_episode_steps,
                       eval_episodes=self.eval_episodes)

    def settings(self) -> dict[str, Any]:
        """Every method's settings, as stored in the results file."""
        bc = PROFILES[self.study].bc_config()
        enc = {} if self.encoder_epochs is None else {"epochs": self.encoder_epochs}
        return {"profile": asdict(self), "bc": asdict(bc),
                "fca": asdict(FCASettings(**enc)), "palr": asdict(PALRSettings(**enc)),
                "mask": asdict(PROFILES[self.study].mask_settings("expert"))}


BENCHMARK_PROFILES: dict[str, BenchmarkProfile] = {
    "paper": BenchmarkProfile("paper"),
    "smoke": BenchmarkProfile("smoke", study="smoke", transitions=300, windows=(2,), eval_episodes=2,
                              max_episode_steps=100, encoder_epochs=2),
}


@dataclass(frozen=True, order=True)
class Row:
    """One method of the benchmark at one history length (``window`` 1 for rows that take no history)."""

    method: str
    window: int = 1

    @property
    def key(self) -> str:
        return self.method if self.method in SINGLE else f"{self.method}-W{self.window}"

    @property
    def label(self) -> str:
        if self.method == "bc" and self.window == 1:
            return "BC-SO"
        return LABELS[self.method] + ("" if self.method in SINGLE else f", W={self.window}")

    @property
    def fit(self) -> str | None:
        """The sequence model whose fit the row needs ("best": the one compare ranks first)."""
        if self.method in (*SEQUENCE_MODELS, *VARIANTS):
            return self.method
        return "best" if self.method in ("mask", "rollouts") else None

    @classmethod
    def from_key(cls, key: str) -> "Row":
        if "-W" in key:
            m, w = key.rsplit("-W", 1)
            return cls(m, int(w))
        return cls(key)


def benchmark_rows(windows: Sequence[int] = WINDOWS) -> list[Row]:
    """The benchmark's rows in report order (references, baselines, deconf)."""
    ws = tuple(windows)
    return ([Row("expert"), Row("oracle")] + [Row("dagger", w) for w in ws] + [Row("bc", 1)]
            + [Row(m, w) for m in BASELINE_ROWS for w in ws] + [Row("history"), Row("lgssm"), Row("dmm"),
                                                                *map(Row, VARIANTS), Row("rollouts")]
            + [Row("mask", w) for w in ws])


def select_rows(rows: Sequence[Row], only: str | None) -> list[Row]:
    """The rows whose key contains one of the comma-separated substrings of ``only`` (all when None)."""
    if not only:
        return list(rows)
    subs = [s.strip() for s in only.split(",") if s.strip()]
    chosen = [r for r in rows if any(s in r.key for s in subs)]
    if not chosen:
        raise ValueError(f"--only {only!r} matches no row; rows are {[r.key for r in rows]}")
    return chosen


# ------------------------------------------------------------------------------------------------- data, fits
def _demos(task: Task, profile: BenchmarkProfile, root: str | None) -> tuple[Any, Any]:
    """The first ``profile.transitions`` transitions of the expert's episodes (reset seeds 0, 1, ...) and the
    expert; episodes are generated (and cached) until they hold enough transitions."""
    from deconf.il.demonstrations import generate_demonstrations
    from deconf.il.expert import load_expert

    expert = load_expert(task=task)
    cap = profile.max_episode_steps or task.max_episode_steps
    n = math.ceil(profile.transitions / cap) + 1
    while True:
        demos = generate_demonstrations(expert, n, seed=0, root=root, progress=False, env_id=task.env_id,
                                        max_episode_steps=profile.max_episode_steps)
        if len(demos) > profile.transitions:
            break
        n = math.ceil(n * 1.25 * profile.transitions / max(len(demos), 1)) + 1  # early falls: more episodes
    try:
        return first_transitions(demos, profile.transitions), expert
    except ValueError:  # the cut leaves a one-row episode: one transition more
        return first_transitions(demos, profile.transitions + 1), expert


def _fit_path(out: Path, model: str, k: int, seed: int) -> Path:
    return out / "fits" / f"{model}-k{k}__seed{seed}.safetensors"


def choose(task: Task, profile: BenchmarkProfile, out: Path, root: str | None, progress: bool = False
           ) -> dict[str, Any]:
    """k per sequence model and the best of them, by :func:`deconf.compare` on the training positions (held-out
    log-likelihood, one-standard-error rule); cached in ``out/choices.json``."""
    path = out / "choices.json"
    if path.exists():
        return json.loads(path.read_text())
    import deconf
    from deconf.checks import select

    study = profile.study_profile(task)
    demos, _ = _demos(task, profile, root)
    x = demos.states(History(1, profile.kept(task)).drop_dims(demos.observations.shape[1]))
    kw = {"seed": 0, "num_samples": int(study.compare.get("num_samples", 100)), "progress": progress}
    t0 = time.perf_counter()
    per = [deconf.compare(x, [m], tuple(study.compare["latent_dims"][m]), episode_starts=demos.episode_starts,
                          model_kwargs={m: study.model_settings(m)}, **kw) for m in SEQUENCE_MODELS]
    merged = xr.concat([ds.drop_vars("chosen") for ds in per], dim="model", join="outer",
                       combine_attrs="drop_conflicts")
    ch = {"latent_dim": {m: int(ds.attrs["chosen_latent_dim"]) for m, ds in zip(SEQUENCE_MODELS, per)},
          "best_sequence": str(select(merged).attrs["chosen_model"]), "seconds": time.perf_counter() - t0}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(ch, indent=1))
    tmp.replace(path)
    return ch


def _latent_dim(model: str, choices: dict[str, Any], columns: Sequence[int] = ()) -> int:
    """compare's k for a sequence model; a variant row uses its model's, the integrator LGSSM's has one
    integrator per kept column (``columns``) more."""
    if model not in VARIANTS:
        return int(choices["latent_dim"][model])
    k = int(choices["latent_dim"][VARIANTS[model][0]])
    return k + len(columns) if model == INTEGRATORS_ROW else k


def _substitute(model: str, k: int, x: np.ndarray, demos: Any, study: Profile, seed: int, out: Path
                ) -> tuple[Any, float]:
    """The fitted sequence model's substitution (loaded when an earlier run saved it) and its fit seconds."""
    import deconf

    fp = _fit_path(out, model, k, seed)
    if fp.exists():
        return deconf.load(fp), 0.0
    t0 = time.perf_counter()
    if model in VARIANTS:  # the model's settings with its inputs (with controls: the actions)
        base, inputs = VARIANTS[model]
        extra = {"controls": demos.actions} if inputs == "controls" else {}
        sub = deconf.substitute(x, base, k, episode_starts=demos.episode_starts, check=False, seed=seed, **extra,
                                **{**study.model_settings(base), "inputs": inputs})
    else:
        sub = deconf.substitute(x, model, k, episode_starts=demos.episode_starts, check=False, seed=seed,
                                **study.model_settings(model))
    seconds = time.perf_counter() - t0
    fp.parent.mkdir(parents=True, exist_ok=True)
    sub.save(fp)
    return sub, seconds


# ------------------------------------------------------------------------------------------------------ rows
def _stack_wrappers(*wraps: Callable | None) -> Callable | None:
    """``wrap_vector`` applying the given wrappers in order (None entries skipped)."""
    ws = [w for w in wraps if w is not None]
    if not ws:
        return None

    def wrap(venv: Any) -> Any:
        for w in ws:
            venv = w(venv)
        return venv
    return wrap


def run_row(row: Row, demos: Any, expert: Any, task: Task, profile: BenchmarkProfile, *, seed: int,
            sub: Any = None, bc_store: str | Path | None = None) -> dict[str, Any]:
    """Train and evaluate one row with one training seed; returns ``returns`` (episodes,), ``episode_seed`` and,
    for a mask row, the graph-conditioned policy's ``conditioned_returns``, its mask and budget.

    Parameters
    ----------
    row : Row
    demos : Demonstrations
        The benchmark's training transitions (full observations).
    expert : policy
        The bundled expert (the expert row, DAgger's and the mask search's labels).
    task : Task
    profile : BenchmarkProfile
    seed : int
        Seeds training and the evaluation episodes (reset seeds from ``eval_seed(seed)``, the same for every row).
    sub : Substitution, optional
        The sequence model's fit for ``lgssm``, ``dmm`` and ``mask`` rows; for ``rollouts`` the refit on the
        demonstrations and the learner's rollouts (:func:`rollout_substitute`).
    bc_store : path, optional
        Where BC-OH's fits are saved (:func:`deconf.il.paper.cell.shared_bc`'s ``store``): DAgger's first round on
        the same W-frame inputs loads them instead of training again (the same fit bit for bit).
    """
    import torch

    from deconf.il.bc import train_bc
    from deconf.il.controls import HistoryStack
    from deconf.il.dagger import dagger
    from deconf.il.envs import make_env
    from deconf.il.evaluate import evaluate
    from deconf.il.fca import train_fca
    from deconf.il.mask_intervention import mask_intervention
    from deconf.il.palr import train_palr
    from deconf.il.paper.cell import shared_bc

    torch.manual_seed(seed)
    study = profile.study_profile(task)
    config = study.bc_config()
    steps = {} if profile.max_episode_steps is None else {"max_episode_steps": profile.max_episode_steps}
    n_ep, ep_seed = profile.eval_episodes, eval_seed(seed)
    q = demos.observations.shape[1]
    cols = profile.kept(task)
    hist = History(row.window, cols)
    out: dict[str, Any] = {}
    if row.method == "expert":
        res = evaluate(expert, lambda: make_env(task.env_id, **steps), n_ep, seed=ep_seed)
    elif row.method == "oracle":
        pol = train_bc(demos.observations, demos.actions, config, seed=seed, progress=False)
        res = evaluate(pol.predict, lambda: make_env(task.env_id, **steps), n_ep, seed=ep_seed)
    elif row.method in ("bc", "fca", "palr", "dagger"):
        x = hist.inputs(demos)
        env_fn, wrap = hist.env_fn(task.env_id, **steps), hist.wrap_vector()
        enc = {} if profile.encoder_epochs is None else {"epochs": profile.encoder_epochs}
        if row.method == "bc":  # BC-SO / BC-OH: the study's BC recipe on the history inputs
            pol = shared_bc(x, demos.actions, config, seed=seed, progress=False, store=bc_store)
        elif row.method == "fca":
            pol = train_fca(x, demos.actions, demos.prev_actions, FCASettings(**enc), seed=seed)
        elif row.method == "palr":
            pol = train_palr(x, demos.actions, demos.prev_actions, PALRSettings(**enc), seed=seed)
        else:
            budget = study.mask_settings("expert")
            guard = 2 * budget.guard_labels if budget.guard_episodes > 0 and study.refit else 0
            dag = dagger(expert, env_fn, x, demos.actions, iterations=budget.iterations,
                         episodes_per_iteration=budget.episodes_per_iteration,
                         expert_labels=budget.expert_labels + guard, seed=seed, config=config, wrap_vector=wrap,
                         fit=lambda xs, ys, **kw: shared_bc(xs, ys, store=bc_store if xs is x else None, **kw))
            pol = dag.policy  # (its first round is BC-OH's fit on the same inputs, from the store)
            out["expert_queries"] = int(dag.expert_queries)
        res = evaluate(pol.predict, env_fn, n_ep, seed=ep_seed, wrap_vector=wrap)
    else:  # the positions with a substitute z (and, for a mask row, the past frames)
        if row.method == "history":
            sub = HistoryStack(len(cols))
        elif sub is None:
            raise ValueError(f"row {row.key!r} needs the sequence model's fit (sub=)")
        x, env_fn, wrap = substitute_inputs(row, demos, task, sub, columns=cols, **steps)
        if row.method != "mask":  # (through the job's memo: the rollouts row's first policy is the lgssm row's)
            pol = shared_bc(x, demos.actions, config, seed=seed, progress=False)
            res = evaluate(pol.predict, env_fn, n_ep, seed=ep_seed, wrap_vector=wrap)
        else:
            p = len(cols)
            k = sub.latent_dim
            groups = [list(range(p)), list(range(p, p + k)), list(range(p + k, x.shape[1]))]
            policy = train_bc(x, demos.actions, config, graph_conditioned=True, groups=groups, seed=seed,
                              progress=False)

            def refit(graph: np.ndarray) -> Any:
                if graph.any():
                    return train_bc(x, demos.actions, config, columns=np.flatnonzero(graph).tolist(), seed=seed,
                                    progress=False).predict
                mean = demos.actions.mean(0)
                return lambda obs: np.broadcast_to(mean, (len(obs), len(mean)))

            search = mask_intervention(policy, env_fn, study.mask_settings("expert"), seed=seed, progress=False,
                                       expert=expert, groups=groups, wrap_vector=wrap, refit=refit)
            mask = search.mask.astype(np.float32)
            cond = evaluate(lambda o: policy.predict(o, mask=mask), env_fn, n_ep, seed=ep_seed, wrap_vector=wrap)
            res = evaluate(search.refit_policy, env_fn, n_ep, seed=ep_seed, wrap_vector=wrap)
            out.update(conditioned_returns=cond.returns, mask="".join(str(int(b)) for b in search.group_mask),
                       refit_mask="".join(str(int(b)) for b in _group_bits(search.refit_mask, groups)),
                       expert_queries=int(search.expert_queries))
    out.update(returns=np.asarray(res.returns, dtype=np.float64), episode_seed=np.asarray(res.seeds))
    return out


def substitute_inputs(row: Row, demos: Any, task: Task, sub: Any, *, columns: Sequence[int] | None = None,
                      **make_kwargs: Any) -> tuple[np.ndarray, Callable[[], Any], Callable[[Any], Any]]:
    """The inputs of a row on the positions and z: ``[o_t, z_t]`` (N, p + k), for a mask row
    ``[o_t, z_t, o_{t-1}, ..., o_{t-W+1}]`` (N, p + k + (W - 1) p), with the env and the ``wrap_vector`` that
    build the same input online (z filtered, frames stacked, per sub-env). ``columns``: the kept observation
    columns (default PALR's selection, :func:`~deconf.il.benchmark.positions_only`).

    Returns
    -------
    inputs : numpy.ndarray
    make_env_fn : callable
        The env with the positions only.
    wrap_vector : callable
    """
    from deconf.il.envs import VectorSubstituteObservation, make_env

    q = demos.observations.shape[1]
    cols = tuple(positions_only(task) if columns is None else columns)
    drop = History(1, cols).drop_dims(q)
    p = q - len(drop)
    env_fn = lambda: make_env(task.env_id, drop_dims=drop, **make_kwargs)  # noqa: E731
    z_wrap = lambda venv: VectorSubstituteObservation(venv, sub, base_dims=range(p))  # noqa: E731
    x = demos.inputs(drop, substitution=sub)
    if row.method != "mask":
        return x, env_fn, z_wrap
    frames = History(row.window, cols).stack(p)
    past = frames.transform(demos.states(drop), episode_starts=demos.episode_starts)
    wrap = _stack_wrappers(z_wrap, lambda venv: VectorSubstituteObservation(venv, frames, base_dims=range(p)))
    return np.concatenate([x, past.astype(x.dtype)], axis=1), env_fn, wrap


class _FirstEpisode(gym.Wrapper):
    """Keeps the observations of the first episode its env runs, each one an action was taken at, (T, p)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.rows: list[np.ndarray] = []
        self.finished = False

    def reset(self, **kwargs: Any) -> tuple[Any, dict]:
        obs, info = self.env.reset(**kwargs)
        if not self.finished and not self.rows:
            self.rows.append(np.array(obs, dtype=np.float64))
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        obs, reward, term, trunc, info = self.env.step(action)
        if not self.finished:
            if term or trunc:
                self.finished = True
            else:
                self.rows.append(np.array(obs, dtype=np.float64))
        return obs, reward, term, trunc, info


def learner_positions(policy: Any, env_fn: Callable[[], Any], wrap: Callable[[Any], Any] | None, episodes: int, *,
                      seed: int) -> list[np.ndarray]:
    """The observations (T_j, p) of ``episodes`` rollouts of ``policy`` (episode j from ``reset(seed=seed + j)``,
    all side by side), as ``env_fn`` gives them before ``wrap`` appends z: unlabeled data the sequence model can
    be refitted on."""
    from deconf.il.evaluate import evaluate

    recorders: list[_FirstEpisode] = []

    def recorded() -> Any:
        recorders.append(_FirstEpisode(env_fn()))
        return recorders[-1]

    evaluate(policy, recorded, episodes, seed=seed, num_envs=episodes, wrap_vector=wrap)
    return [np.stack(r.rows) for r in recorders]


def rollout_substitute(model: str, k: int, demos: Any, task: Task, profile: BenchmarkProfile, sub: Any, *,
                       seed: int, out: Path) -> tuple[Any, float]:
    """The ``rollouts`` row's substitute: BC on the positions and ``sub``'s z (the ``lgssm``/``dmm`` row's policy,
    shared through the job's memo) is rolled out for as many episodes as the demonstrations hold, and ``model``
    at k is fitted again, from scratch with the same settings, on the demonstrations' positions and those
    rollouts' (loaded from ``fits/`` when an earlier run saved it). Returns it and the seconds it took."""
    import deconf
    from deconf.il.paper.cell import shared_bc

    fp = out / "fits" / f"{model}-k{k}-rollouts__seed{seed}.safetensors"
    if fp.exists():
        return deconf.load(fp), 0.0
    t0 = time.perf_counter()
    study = profile.study_profile(task)
    steps = {} if profile.max_episode_steps is None else {"max_episode_steps": profile.max_episode_steps}
    x, env_fn, wrap = substitute_inputs(Row(model), demos, task, sub, columns=profile.kept(task), **steps)
    policy = shared_bc(x, demos.actions, study.bc_config(), seed=seed, progress=False)
    pos = demos.states(History(1, profile.kept(task)).drop_dims(demos.observations.shape[1]))
    episodes = np.split(pos, np.flatnonzero(demos.episode_starts)[1:])
    own = learner_positions(policy, env_fn, wrap, len(episodes), seed=ROLLOUT_SEED + 1000 * seed)
    episodes += own
    refit = deconf.substitute(episodes, model, k, check=False, seed=seed, **study.model_settings(model))
    fp.parent.mkdir(parents=True, exist_ok=True)
    refit.save(fp)
    return refit, time.perf_counter() - t0


def _group_bits(mask: np.ndarray, groups: Sequence[Sequence[int]]) -> list[int]:
    """A per-input mask as one bit per group (1 when the group's inputs are kept)."""
    m = np.asarray(mask).astype(bool)
    return [int(m[list(g)].all()) for g in groups]


# ---------------------------------------------------------------------------------------------- cells, runs
def cell_path(out: Path, row: Row, seed: int) -> Path:
    return Path(out) / "cells" / f"{row.key}__seed{seed}.nc"


def _cell_dataset(row: Row, seed: int, res: dict[str, Any], seconds: float, fit_seconds: float, task: Task
                  ) -> xr.Dataset:
    from deconf.il.paper.storage import host_id

    n = len(res["returns"])
    cond = res.get("conditioned_returns")
    return xr.Dataset(
        {"returns": ("episode", res["returns"]), "episode_seed": ("episode", res["episode_seed"].astype(np.int64)),
         "conditioned_returns": ("episode", np.full(n, np.nan) if cond is None else np.asarray(cond, np.float64)),
         "seconds": ((), float(seconds)), "fit_seconds": ((), float(fit_seconds)),
         "expert_queries": ((), int(res.get("expert_queries", 0))),
         "mask": ((), res.get("mask", "")), "refit_mask": ((), res.get("refit_mask", "")),
         "host": ((), host_id(task.name))},
        attrs={"row": row.key, "seed": seed, "task": task.name})


def run_seed(task_name: str, keys: Sequence[str], seed: int, profile: BenchmarkProfile, out: str,
             root: str | None, choices: dict[str, Any]) -> str:
    """Worker entry point: the rows ``keys`` with one training seed, each file written when it is done (rows
    already on disk are skipped); the rows share one load of the data and one fit of a sequence model."""
    import torch

    from deconf.il.paper.storage import write_atomic as _write_atomic

    torch.set_num_threads(1)
    task = get_task(task_name)
    outp = Path(out)
    rows = [r for r in map(Row.from_key, keys) if not cell_path(outp, r, seed).exists()]
    if not rows:
        return ""
    demos, expert = _demos(task, profile, root)
    study = profile.study_profile(task)
    x = demos.states(History(1, profile.kept(task)).drop_dims(demos.observations.shape[1]))
    fits: dict[str, Any] = {}
    lines = []
    for row in rows:
        sub, fit_seconds = None, 0.0
        if row.fit is not None:
            model = choices["best_sequence"] if row.fit == "best" else row.fit
            if model in fits:
                sub = fits[model]  # the fit's cost is counted in the first row that used it
            else:
                sub, fit_seconds = _substitute(model, _latent_dim(model, choices, profile.kept(task)), x, demos, study, seed, outp)
                fits[model] = sub
            if row.method == "rollouts":
                sub, more = rollout_substitute(model, choices["latent_dim"][model], demos, task, profile, sub,
                                               seed=seed, out=outp)
                fit_seconds += more
        t0 = time.perf_counter()
        res = run_row(row, demos, expert, task, profile, seed=seed, sub=sub, bc_store=outp / "fits" / "bc")
        _write_atomic(_cell_dataset(row, seed, res, time.perf_counter() - t0, fit_seconds, task),
                      cell_path(outp, row, seed))
        lines.append(f"{row.key} seed {seed}: return {np.mean(res['returns']):.0f} over {len(res['returns'])} "
                     f"episodes ({time.perf_counter() - t0 + fit_seconds:.0f} s)")
    return "\n".join(lines)


def _groups(rows: Sequence[Row], seeds: Sequence[int], out: Path, choices: dict[str, Any]
            ) -> list[tuple[list[str], int]]:
    """Work units: per seed, the rows of each sequence model's fit together, and every other row alone."""
    units = []
    for s in seeds:
        todo = [r for r in rows if not cell_path(out, r, s).exists()]
        by_fit: dict[str, list[str]] = {}
        for r in todo:
            if r.fit is None:
                units.append(([r.key], s))
            else:
                by_fit.setdefault(choices["best_sequence"] if r.fit == "best" else r.fit, []).append(r.key)
        units += [(keys, s) for keys in by_fit.values()]
    return units


def run_benchmark(task: str | Task = "hopper", *, seeds: int = 10, out: str | Path | None = None,
                  profile: str | BenchmarkProfile = "paper", only: str | None = None, workers: int | None = 1,
                  executor: str = "local", address: str | None = None, root: str | None = None,
                  progress: bool = True, echo: Callable[[str], Any] = print) -> Path:
    """Run (or resume) the positions-only benchmark and assemble ``results.nc``.

    Parameters
    ----------
    task : str or Task
        The robot (default Hopper).
    seeds : int
        Training seeds 0 .. seeds-1 (each row: ``profile.eval_episodes`` episodes per seed).
    out : path, optional
        Results folder (default ``results/positions/<task>``); rows already there are not rerun.
    profile : str or BenchmarkProfile
        ``"paper"`` (30,000 transitions, W = 2 and 4, 20 episodes) or ``"smoke"`` (tests).
    only : str, optional
        Comma-separated substrings of the row keys to run (e.g. ``"bc,palr"``).
    workers, executor, address
        Local processes (``executor="local"``, ``workers`` of them) or a Ray cluster (``"ray"``; ``address`` of a
        running cluster, a local instance when None), as for ``deconf experiment``.
    root : str, optional
        Where the demonstrations are cached.
    progress : bool
        A bar over the work units, with one line per finished row.

    Returns
    -------
    Path
        ``out/results.nc``.
    """
    from deconf.il.paper.sweep import _execute
    from deconf.il.validation import check_choice, check_int

    t = get_task(task)
    prof = BENCHMARK_PROFILES[profile] if isinstance(profile, str) else profile
    if not isinstance(prof, BenchmarkProfile):
        raise TypeError(f"profile must be one of {sorted(BENCHMARK_PROFILES)} or a BenchmarkProfile")
    check_int(seeds, "seeds", minimum=1)
    check_choice(executor, "executor", ("local", "ray"))
    if t.expert_return is None or not Path(t.expert_path).exists():
        raise ValueError(f"task {t.name!r} has no bundled expert yet ({t.expert_path}); train and ship it first "
                         "(deconf train-expert)")
    outp = Path(out) if out is not None else Path("results") / "positions" / default_folder(t, prof)
    outp.mkdir(parents=True, exist_ok=True)
    _check_folder(outp, t, prof)
    rows = select_rows(benchmark_rows(prof.windows), only)
    if any(r.fit is not None for r in rows):
        if not (outp / "choices.json").exists():
            echo("choosing k of the sequence models (compare on the training positions)")
        choices = choose(t, prof, outp, root, progress=False)
    else:
        choices = {"latent_dim": {}, "best_sequence": ""}
    units = _groups(rows, range(seeds), outp, choices)
    done = len(rows) * seeds - sum(len(k) for k, _ in units)
    echo(f"positions-only benchmark on {t.env_id}: {len(rows)} rows x {seeds} seeds, {done} done, "
         f"{len(rows) * seeds - done} to run in {len(units)} units")
    args = [(t.name, keys, s, prof, str(outp), root, choices) for keys, s in units]
    _execute(run_seed, args, executor=executor, workers=workers, address=address, progress=progress,
             desc="benchmark", echo=echo, weights=[len(k) for k, _ in units])
    return assemble(outp, benchmark_rows(prof.windows), seeds, t, prof, choices)


def default_folder(task: Task, prof: BenchmarkProfile) -> str:
    """The results folder's name under ``results/positions``: the task's, with ``-positions`` for the clean
    positions-only columns where they differ from PALR's (HalfCheetah)."""
    same = task.name in PALR_COLUMNS and positions_only(task) == positions_only(task, "positions")
    return task.name if prof.columns == "palr" or same else f"{task.name}-positions"


def _check_folder(out: Path, task: Task, prof: BenchmarkProfile) -> None:
    """Refuse a folder written for another task or profile (its cells would mix)."""
    stamp = out / "benchmark.json"
    want = {"benchmark": "positions-only", "task": task.name, "profile": asdict(prof)}
    if stamp.exists():
        have = json.loads(stamp.read_text())
        have.get("profile", {}).setdefault("columns", "palr")  # a stamp from before the setting existed
        if have != json.loads(json.dumps(want)):
            raise ValueError(f"{out} holds a benchmark run of {have['task']!r} with profile "
                             f"{have['profile']['name']!r}; give another --out")
    else:
        stamp.write_text(json.dumps(want, indent=1))


def assemble(out: Path, rows: Sequence[Row], seeds: int, task: Task, prof: BenchmarkProfile,
             choices: dict[str, Any]) -> Path:
    """Stack the cell files into ``out/results.nc`` (dims row, seed, episode; NaN where a cell is missing)."""
    from deconf.il.paper.storage import write_atomic as _write_atomic

    n = prof.eval_episodes
    shape = (len(rows), seeds)
    returns, cond, ep_seed = (np.full(shape + (n,), np.nan) for _ in range(3))
    seconds, fit_seconds, queries = (np.full(shape, np.nan) for _ in range(3))
    masks, refit_masks = np.full(shape, "", dtype=object), np.full(shape, "", dtype=object)
    hosts = set()
    for i, r in enumerate(rows):
        for s in range(seeds):
            p = cell_path(out, r, s)
            if not p.exists():
                continue
            with xr.open_dataset(p, engine="h5netcdf") as ds:
                ds = ds.load()
            returns[i, s], cond[i, s], ep_seed[i, s] = ds["returns"], ds["conditioned_returns"], ds["episode_seed"]
            seconds[i, s], fit_seconds[i, s] = float(ds["seconds"]), float(ds["fit_seconds"])
            queries[i, s] = float(ds["expert_queries"])
            masks[i, s], refit_masks[i, s] = str(ds["mask"].values), str(ds["refit_mask"].values)
            hosts.add(str(ds["host"].values))
    res = xr.Dataset(
        {"returns": (("row", "seed", "episode"), returns), "conditioned_returns": (("row", "seed", "episode"), cond),
         "episode_seed": (("row", "seed", "episode"), ep_seed), "seconds": (("row", "seed"), seconds),
         "fit_seconds": (("row", "seed"), fit_seconds), "expert_queries": (("row", "seed"), queries),
         "mask": (("row", "seed"), masks.astype(str)), "refit_mask": (("row", "seed"), refit_masks.astype(str))},
        coords={"row": [r.key for r in rows], "seed": np.arange(seeds), "episode": np.arange(n),
                "label": ("row", [r.label for r in rows]), "method": ("row", [r.method for r in rows]),
                "window": ("row", [r.window for r in rows])},
        attrs={"benchmark": "positions-only", "task": task.name, "env_id": task.env_id,
               "columns": json.dumps(list(prof.kept(task))), "settings": json.dumps(prof.settings()),
               "choices": json.dumps(choices), "hosts": json.dumps(sorted(hosts)),
               "reference_returns": json.dumps(list(task.reference_returns or ()))})
    path = out / "results.nc"
    _write_atomic(res, path)
    return path


def assemble_only(out: str | Path) -> Path:
    """Assemble ``results.nc`` from the cells finished so far in ``out`` (a folder :func:`run_benchmark` wrote)."""
    outp = Path(out)
    stamp = outp / "benchmark.json"
    if not stamp.exists():
        raise ValueError(f"{outp} holds no positions-only benchmark run (no benchmark.json)")
    meta = json.loads(stamp.read_text())
    prof = BenchmarkProfile(**{**meta["profile"], "windows": tuple(meta["profile"]["windows"])})
    seeds = [int(p.stem.rsplit("__seed", 1)[1]) for p in (outp / "cells").glob("*__seed*.nc")]
    if not seeds:
        raise ValueError(f"{outp} has no finished cells yet")
    ch = outp / "choices.json"
    choices = json.loads(ch.read_text()) if ch.exists() else {"latent_dim": {}, "best_sequence": ""}
    return assemble(outp, benchmark_rows(prof.windows), max(seeds) + 1, get_task(meta["task"]), prof, choices)


# --------------------------------------------------------------------------------------------------- report
def summarize(res: xr.Dataset) -> list[dict[str, Any]]:
    """Per row: mean return, 95% bootstrap interval over seeds, % of the expert row and D4RL-normalized score."""
    from deconf.il.paper.report import bootstrap_ci

    task = get_task(str(res.attrs["task"]))
    seed_means = res["returns"].mean("episode", skipna=False)
    expert = float(seed_means.sel(row="expert").mean()) if "expert" in res["row"] else float("nan")
    if not np.isfinite(expert):
        expert = float(task.expert_return)
    out = []
    for key in res["row"].values:
        v = seed_means.sel(row=key).values
        ok = np.isfinite(v)
        mean = float(v[ok].mean()) if ok.any() else float("nan")
        lo, hi = bootstrap_ci(v)
        cost = res["seconds"].sel(row=key).values + res["fit_seconds"].sel(row=key).values
        out.append({"row": str(key), "label": str(res["label"].sel(row=key).values), "seeds": int(ok.sum()),
                    "return": mean, "lo": lo, "hi": hi, "percent": 100 * mean / expert,
                    "d4rl": task.normalized_score(mean), "d4rl_lo": task.normalized_score(lo),
                    "d4rl_hi": task.normalized_score(hi),
                    "seconds": float(np.nanmean(cost)) if np.isfinite(cost).any() else float("nan")})
    return out


def paired(res: xr.Dataset, a: str, b: str, seeds: Sequence[int] | None = None) -> dict[str, Any]:
    """Mean over shared seeds of row ``a``'s seed mean minus row ``b``'s (the same reset seeds), with a 95%
    bootstrap interval over seeds, in return and in D4RL-normalized points; ``seeds``: only these training seeds
    (positions along ``seed``)."""
    from deconf.il.paper.report import bootstrap_ci

    task = get_task(str(res.attrs["task"]))
    m = res["returns"].mean("episode", skipna=False)
    d = (m.sel(row=a) - m.sel(row=b)).values
    if seeds is not None:
        d = d[np.asarray(list(seeds), dtype=np.int64)]
    d = d[np.isfinite(d)]
    if not len(d):
        return {"a": a, "b": b, "n": 0, "diff": float("nan"), "lo": float("nan"), "hi": float("nan")}
    lo, hi = bootstrap_ci(d)
    lo_r, hi_r = task.reference_returns
    scale = 100.0 / (hi_r - lo_r)
    return {"a": a, "b": b, "n": len(d), "diff": float(d.mean()), "lo": lo, "hi": hi,
            "d4rl_diff": float(d.mean()) * scale, "d4rl_lo": lo * scale, "d4rl_hi": hi * scale}


#: the fewest training seeds for which the best deconf row is chosen on half of them and tested on the others
MIN_SPLIT_SEEDS = 4


def selection_split(res: xr.Dataset) -> tuple[list[int], list[int]]:
    """The training seeds (positions along ``seed``) that choose deconf's best row and those its paired differences
    are measured on: the first half and the second half of the seeds that ran, so the comparison is not biased
    upwards by the choice (a row picked as the best of several on the same seeds looks better than it is). With
    fewer than :data:`MIN_SPLIT_SEEDS` seeds, both are all of them (reported as biased)."""
    ran = np.isfinite(res["returns"].mean("episode", skipna=False)).any("row").values
    seeds = [int(i) for i in np.flatnonzero(ran)]
    if len(seeds) < MIN_SPLIT_SEEDS:
        return seeds, seeds
    half = len(seeds) // 2
    return seeds[:half], seeds[half:]


def best_deconf_row(res: xr.Dataset, seeds: Sequence[int] | None = None) -> str | None:
    """The deconf row with the highest mean return over ``seeds`` (positions along ``seed``; default all), None
    when none has run on them."""
    m = res["returns"].mean("episode", skipna=False)
    if seeds is not None:
        m = m.isel(seed=np.asarray(list(seeds), dtype=np.int64))
    best, top = None, -np.inf
    for key in map(str, res["row"].values):
        v = m.sel(row=key).values
        if key.split("-W")[0] in DECONF_ROWS and np.isfinite(v).any() and np.nanmean(v) > top:
            best, top = key, float(np.nanmean(v))
    return best


def markdown(res: xr.Dataset) -> str:
    """RESULTS.md: the table of rows and the paired differences of deconf's best row against the baselines."""
    task = get_task(str(res.attrs["task"]))
    prof = json.loads(res.attrs["settings"])["profile"]
    ch = json.loads(res.attrs["choices"])
    lines = [f"# Positions-only benchmark: {task.env_id}", "",
             f"Observation: columns {res.attrs['columns']} of {task.env_id} (velocities hidden); "
             f"{prof['transitions']} expert transitions; {prof['eval_episodes']} evaluation episodes per training "
             f"seed, the same reset seeds for every row. Intervals: 95% bootstrap over training seeds. "
             f"D4RL-normalized with random / expert references {task.reference_returns}.",
             f"Sequence models' k chosen by compare: {ch.get('latent_dim')}, best: {ch.get('best_sequence')}.", "",
             "| row | return | 95% interval | % of expert | D4RL-normalized [95%] | seeds | s per seed |",
             "|---|---:|---|---:|---|---:|---:|"]
    for r in summarize(res):
        lines.append(f"| {r['label']} | {r['return']:.1f} | [{r['lo']:.1f}, {r['hi']:.1f}] | {r['percent']:.1f} | "
                     f"{r['d4rl']:.1f} [{r['d4rl_lo']:.1f}, {r['d4rl_hi']:.1f}] | {r['seeds']} | "
                     f"{r['seconds']:.0f} |")
    choose_on, test_on = selection_split(res)
    best = best_deconf_row(res, choose_on)
    if best is not None:
        def names(seeds: Sequence[int]) -> str:
            return ", ".join(str(int(res["seed"].values[i]) if "seed" in res.coords else i) for i in seeds)

        if choose_on == test_on:
            how = (f"chosen as the best deconf row on the same seeds ({names(test_on)}): with fewer than "
                   f"{MIN_SPLIT_SEEDS} seeds there is no held-out half, so these differences favour deconf")
        else:
            how = (f"chosen as the best deconf row on seeds {names(choose_on)}; the differences are measured on the "
                   f"other seeds ({names(test_on)}), so the choice does not flatter them")
        lines += ["", f"## Paired differences: {best} (deconf's best row) minus each baseline", "",
                  f"{best} was {how}.", "",
                  "| baseline | seeds | return difference [95%] | D4RL points [95%] |", "|---|---:|---|---|"]
        for b in [k for k in map(str, res["row"].values) if k.split("-W")[0] in BASELINE_ROWS]:
            d = paired(res, best, b, test_on)
            if d["n"]:
                lines.append(f"| {b} | {d['n']} | {d['diff']:+.1f} [{d['lo']:+.1f}, {d['hi']:+.1f}] | "
                             f"{d['d4rl_diff']:+.1f} [{d['d4rl_lo']:+.1f}, {d['d4rl_hi']:+.1f}] |")
    lines += ["", f"Hosts: {', '.join(json.loads(res.attrs['hosts']))}. Settings of every method: the "
              "`settings` attribute of results.nc."]
    return "\n".join(lines) + "\n"


def _run_label(res: xr.Dataset) -> str:
    """A results file's robot, with its kept columns where they are not PALR's selection (HalfCheetah obs[0:8])."""
    env_id, task = str(res.attrs["env_id"]), str(res.attrs["task"])
    cols = tuple(json.loads(res.attrs["columns"]))
    if task in PALR_COLUMNS and cols != positions_only(task):
        return f"{env_id} obs[{cols[0]}:{cols[-1] + 1}]" if cols == tuple(range(cols[0], cols[-1] + 1)) else \
            f"{env_id} columns {list(cols)}"
    return env_id


def summary_table(results: Sequence[str | Path | xr.Dataset]) -> str:
    """The README's table over robots: a row per method, a column per (robot, W), each cell the D4RL-normalized
    score with its 95% interval and the seeds it has (rows that take no history, BC-SO among them, show the same
    number under every W of their robot). ``results``: results files (or Datasets) of :func:`run_benchmark`, one
    per robot."""
    runs = []
    for r in results:
        if isinstance(r, xr.Dataset):
            runs.append(r)
        else:
            with xr.open_dataset(r, engine="h5netcdf") as ds:
                runs.append(ds.load())
    if not runs:
        raise ValueError("summary_table needs at least one results file")
    cols = [(i, w) for i, res in enumerate(runs)
            for w in sorted({int(w) for w in res["window"].values if int(w) > 1}) or [1]]
    lines_of: list[tuple[str, Callable[[int], str]]] = []  # (label, W -> row key)
    for m in dict.fromkeys(str(m) for res in runs for m in res["method"].values):
        if m == "bc":
            lines_of += [("BC-SO", lambda w: "bc-W1"), ("BC-OH", lambda w: f"bc-W{w}")]
        else:
            lines_of.append((LABELS.get(m, m), (lambda w, m=m: m) if m in SINGLE else (lambda w, m=m: f"{m}-W{w}")))
    summaries = [{r["row"]: r for r in summarize(res)} for res in runs]
    head = ["method"] + [f"{_run_label(runs[i])}, W={w}" for i, w in cols]
    out = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * len(cols)]
    for label, key in lines_of:
        cells = []
        for i, w in cols:
            r = summaries[i].get(key(w))
            cells.append("" if r is None or not r["seeds"] else
                         f"{r['d4rl']:.1f} [{r['d4rl_lo']:.1f}, {r['d4rl_hi']:.1f}] ({r['seeds']})")
        out.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def plot(res: xr.Dataset, ax: Any = None) -> Any:
    """D4RL-normalized score per row with its 95% interval (horizontal bars)."""
    import matplotlib.pyplot as plt

    rows = [r for r in summarize(res) if r["seeds"] > 0]
    if ax is None:
        _, ax = plt.subplots(figsize=(7, 0.35 * len(rows) + 1.2))
    y = np.arange(len(rows))[::-1]
    colors = ["tab:green" if r["row"].split("-W")[0] in DECONF_ROWS else
              "tab:blue" if r["row"].split("-W")[0] in BASELINE_ROWS else "tab:gray" for r in rows]
    ax.barh(y, [r["d4rl"] for r in rows], color=colors,
            xerr=np.array([[r["d4rl"] - r["d4rl_lo"] for r in rows], [r["d4rl_hi"] - r["d4rl"] for r in rows]]),
            capsize=2)
    ax.set_yticks(y, [r["label"] for r in rows], fontsize=8)
    ax.set_xlabel("D4RL-normalized score (95% interval over seeds)")
    ax.set_title(f"{res.attrs['env_id']}, positions only")
    ax.figure.tight_layout()
    return ax


def write_report(results: str | Path) -> dict[str, Path]:
    """Write ``RESULTS.md`` and ``returns.png`` beside ``results.nc``."""
    import matplotlib

    matplotlib.use("Agg")
    path = Path(results)
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        res = ds.load()
    md = path.with_name("RESULTS.md")
    md.write_text(markdown(res))
    ax = plot(res)
    png = path.with_name("returns.png")
    ax.figure.savefig(png, dpi=120)
    import matplotlib.pyplot as plt

    plt.close(ax.figure)
    return {"markdown": md, "figure": png}


__all__ = ["BENCHMARK_PROFILES", "BenchmarkProfile", "Row", "assemble", "assemble_only", "benchmark_rows", "choose", "markdown",
           "learner_positions", "paired", "plot", "rollout_substitute", "run_benchmark", "run_row", "selection_split",
           "summarize", "summary_table", "write_report"]
