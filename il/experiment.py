"""One experiment cell: demonstrations -> (substitute confounder) -> BC (+ mask intervention) -> returns.

A *cell* is one configuration (dropped dims, deconfounder, latent dim, mask learning) trained with one seed.
Everything the paper's tables and the demo report is computed here, so the demo, the experiment sweep and
the tests run the same code.

Deconfounder choices
--------------------
``"none"``      BC on the confounded input ``[x, prev_action]``.
``"ppca" | "vae" | "pf" | "def"``  append z = E[Z | x] from that factor model (fitted on the kept state x).
``"lgssm" | "dmm"``  append the filtered z_t = E[Z_t | x_{1:t}] of a sequence model (fitted on the episodes of
                the kept state; filtered online in the environment).
``"random"``    control: append k random projections of the standardized x instead of z.
``"history"``   control: append lagged frames of the kept state (:class:`~deconf.il.controls.HistoryStack`).
``"oracle"``    BC on the full clean observation (nothing dropped, no previous action).
``"expert"``    the bundled expert itself.

References
----------
de Haan, Jayaraman & Levine (2019). Causal confusion in imitation learning. NeurIPS.
Wang & Blei (2019). The blessings of multiple causes. JASA.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch

from deconf.il.bc import refit_bc, train_bc
from deconf.il.dagger import dagger
from deconf.il.controls import HistoryStack, RandomProjection
from deconf.il.demonstrations import Demonstrations
from deconf.il.envs import make_env
from deconf.il.evaluate import evaluate
from deconf.il.mask_intervention import MODES, MaskInterventionConfig, mask_intervention

DECONFOUNDERS = ("none", "ppca", "vae", "pf", "def", "lgssm", "dmm", "random", "history", "oracle", "expert")

#: factor-model settings for real-valued Hopper states (PF needs counts; DEF a Normal observation layer)
HOPPER_MODEL_KWARGS: dict[str, dict[str, Any]] = {
    "ppca": {},
    "vae": {},
    "pf": {"encode": "quantile"},
    "def": {"likelihood": "normal"},
    "lgssm": {},
    "dmm": {},
}


@dataclass(frozen=True)
class Profile:
    """Budget of a run. Every field is one setting; ``smoke`` is for tests, ``paper`` for the tables.

    Attributes
    ----------
    name : str
    demo_episodes : int
        Expert episodes in the demonstrations (the paper used 10; DESIGN.md's anchors use 25).
    max_episode_steps : int or None
        Episode cap for training data and evaluation (None: Hopper's 1000).
    bc_epochs : int
        Epochs of BC training.
    eval_episodes : int
        Evaluation episodes per cell and seed.
    mask : MaskInterventionConfig
        Mask-intervention settings (iterations, tau, ...).
    check_samples : int
        Posterior-predictive draws in the factor model's held-out check (0: skip the check).
    model_kwargs : dict
        Extra hyperparameters per factor model (e.g. fewer SVI steps in the smoke profile).
    bc : dict
        Extra :func:`~deconf.il.bc.train_bc` settings for every BC in the cell (e.g. ``{"robust": True}``).
    mask_groups : bool
        Search (and train the graph-conditioned policy) over three input groups, kept state | previous action
        | z, instead of per input.
    refit : bool
        After a mask search, also refit a plain BC on exactly the chosen inputs and evaluate it
        (``CellResult.refit_returns``).
    """

    name: str
    demo_episodes: int = 25
    max_episode_steps: int | None = None
    bc_epochs: int = 50
    eval_episodes: int = 20
    mask: MaskInterventionConfig = field(default_factory=lambda: MaskInterventionConfig(iterations=30, eval_episodes=3))
    check_samples: int = 100
    model_kwargs: dict[str, dict[str, Any]] = field(default_factory=dict)
    bc: dict[str, Any] = field(default_factory=dict)
    mask_groups: bool = False
    refit: bool = False

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


PROFILES: dict[str, Profile] = {
    "smoke": Profile(
        "smoke", demo_episodes=3, max_episode_steps=100, bc_epochs=2, eval_episodes=2,
        mask=MaskInterventionConfig(iterations=3, eval_episodes=1), check_samples=20,
        model_kwargs={"vae": {"max_steps": 50}, "pf": {"max_steps": 50}, "def": {"max_steps": 50},
                      "dmm": {"max_steps": 50}, "lgssm": {"max_iter": 20}},
    ),
    "demo": Profile(
        "demo", demo_episodes=25, bc_epochs=30, eval_episodes=20, check_samples=50,
        mask=MaskInterventionConfig(iterations=4, episodes_per_iteration=4, expert_labels=2000, eval_episodes=2),
        model_kwargs={"lgssm": {"max_iter": 100}}, bc={"robust": True}, mask_groups=True, refit=True,
    ),
    "paper": Profile("paper"),
}


@dataclass(frozen=True)
class CellConfig:
    """One row of a results table.

    Attributes
    ----------
    drop_dims : tuple of int
        0-based Hopper state dims hidden from the learner ((2,) = the paper's "3rd").
    deconfounder : str
        One of :data:`DECONFOUNDERS`.
    latent_dim : int
        k for factor models and the random control (0 otherwise).
    mask_learning : bool
        Train a graph-conditioned policy and choose its input mask by mask intervention.
    prev_action : bool
        Append the previous action (the observed confounder).
    mask_mode : {"policy", "expert"}
        The intervention of a mask search: policy execution (returns) or expert query (imitation loss on
        expert-labeled visited states).
    dagger : bool
        Train by DAgger with the expert-query budget of the profile's mask settings (the upper reference of
        expert query) instead of plain BC.
    """

    drop_dims: tuple[int, ...] = (2,)
    deconfounder: str = "none"
    latent_dim: int = 0
    mask_learning: bool = False
    prev_action: bool = True
    mask_mode: str = "policy"
    dagger: bool = False

    def __post_init__(self) -> None:
        if self.deconfounder not in DECONFOUNDERS:
            raise ValueError(f"deconfounder must be one of {DECONFOUNDERS}; got {self.deconfounder!r}")
        if self.mask_mode not in MODES:
            raise ValueError(f"mask_mode must be one of {MODES}; got {self.mask_mode!r}")
        if self.dagger and self.mask_learning:
            raise ValueError("a cell is trained by DAgger or by a mask search, not both")
        if self.deconfounder in (*HOPPER_MODEL_KWARGS, "random") and self.latent_dim < 1:
            raise ValueError(f"deconfounder {self.deconfounder!r} needs latent_dim >= 1")
        object.__setattr__(self, "drop_dims", tuple(int(d) for d in self.drop_dims))

    @property
    def key(self) -> str:
        """A short unique name, e.g. ``drop2-ppca1-mask``."""
        if self.deconfounder == "expert":
            return "expert"
        if self.deconfounder == "oracle":
            return "oracle"
        drop = "drop" + "_".join(str(d) for d in self.drop_dims)
        dec = self.deconfounder + (str(self.latent_dim) if self.latent_dim else "")
        how = ("-mask" + ("exp" if self.mask_mode == "expert" else "")) if self.mask_learning else ""
        how += "-dagger" if self.dagger else ""
        return f"{drop}-{dec}{how}{'' if self.prev_action else '-noprev'}"

    @property
    def label(self) -> str:
        """Row label for tables."""
        if self.deconfounder in ("expert", "oracle"):
            return {"expert": "expert (SAC)", "oracle": "BC, full clean observation (oracle)"}[self.deconfounder]
        dec = {"none": "no deconfounder", "random": f"random projections (k={self.latent_dim})",
               "history": "history control (frame stack)"}.get(
            self.deconfounder, f"{self.deconfounder.upper()} (k={self.latent_dim})"
        )
        how = "DAgger" if self.dagger else "no mask"
        if self.mask_learning:
            how = "mask learning" + (" (expert query)" if self.mask_mode == "expert" else "")
        return f"{dec}, {how}{'' if self.prev_action else ', no previous action'}"


@dataclass
class CellResult:
    """What one (cell, seed) produced. Arrays: returns (e,), curve (T,), mask (d,)."""

    returns: np.ndarray
    episode_seeds: np.ndarray
    curve: np.ndarray
    mask: str = ""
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


def heldout_r2(features: np.ndarray, target: np.ndarray, episode_ids: np.ndarray) -> float:
    """R^2 of a least-squares fit of ``target`` (n, d) on ``features`` (n, f), held out by episode (last 20%)."""
    cut = np.quantile(np.unique(episode_ids), 0.8)
    tr, te = episode_ids <= cut, episode_ids > cut
    if not te.any():
        tr = te = np.ones_like(tr)
    a = np.c_[features, np.ones(len(features))]
    coef, *_ = np.linalg.lstsq(a[tr], target[tr], rcond=None)
    resid = target[te] - a[te] @ coef
    return float(1 - (resid**2).sum() / ((target[te] - target[te].mean(0)) ** 2).sum())


def _input_names(kept: tuple[int, ...], prev_action: bool, k: int, act_dim: int) -> list[str]:
    names = [f"x{d}" for d in kept]
    names += [f"a_prev{j}" for j in range(act_dim)] if prev_action else []
    return names + [f"z{j}" for j in range(k)]


def run_cell(
    cell: CellConfig,
    demos: Demonstrations,
    profile: Profile,
    *,
    seed: int,
    expert: Any = None,
    substitution: Any = None,
    progress: bool = False,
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
    """
    import time

    t0 = time.perf_counter()
    torch.manual_seed(seed)
    eval_seed = 10_000 * (seed + 1)
    steps = {} if profile.max_episode_steps is None else {"max_episode_steps": profile.max_episode_steps}
    if cell.deconfounder == "expert":
        res = evaluate(expert, lambda: make_env(**steps), profile.eval_episodes, seed=eval_seed)
        return CellResult(res.returns, res.seeds, np.full(profile.mask.iterations, np.nan), seconds=time.perf_counter() - t0)

    drop = () if cell.deconfounder == "oracle" else cell.drop_dims
    prev = cell.prev_action and cell.deconfounder != "oracle"
    x = demos.states(drop)
    sub, extra = None, {}
    if cell.deconfounder in HOPPER_MODEL_KWARGS:
        import deconf

        sub = substitution
        if sub is None:
            kwargs = {**HOPPER_MODEL_KWARGS[cell.deconfounder], **profile.model_kwargs.get(cell.deconfounder, {})}
            check = profile.check_samples > 0
            sub = deconf.substitute(
                x, cell.deconfounder, cell.latent_dim, episode_starts=demos.episode_starts, check=check, seed=seed,
                check_kwargs={"num_samples": profile.check_samples} if check else None, **kwargs,
            )
        if sub.check is not None:
            extra = {"pvalue": float(sub.check.pvalue), "calibration": float(sub.check.calibration)}
    elif cell.deconfounder == "random":
        sub = RandomProjection(x, cell.latent_dim, seed=seed)
    elif cell.deconfounder == "history":
        sub = HistoryStack(x.shape[1])
    if sub is not None and drop:
        z = demos.substitute(sub, drop)
        target = demos.dropped_states(drop)
        extra["r2_z"] = heldout_r2(z, target, demos.episode_ids)
        extra["r2_x"] = heldout_r2(x, target, demos.episode_ids)
        extra["r2_xz"] = heldout_r2(np.c_[x, z], target, demos.episode_ids)

    inputs = demos.inputs(drop, prev_action=prev, substitution=sub)
    names = _input_names(demos.kept_dims(drop), prev,
                         getattr(sub, "latent_dim", 0) if sub is not None else 0, demos.actions.shape[1])

    def env_fn():  # z is appended for all sub-envs at once by evaluate (VectorSubstituteObservation)
        return make_env(drop_dims=drop, prev_action=prev, **steps)

    venv = {"substitution": sub, "base_dims": range(x.shape[1])}
    bc = {"epochs": profile.bc_epochs, "seed": seed, "progress": progress, **profile.bc}
    curve = np.full(profile.mask.iterations, np.nan)
    mask_str = ""
    if cell.dagger:
        if expert is None:
            raise ValueError("a DAgger cell needs the expert (expert=)")
        dag = dagger(expert, env_fn, inputs, demos.actions, iterations=profile.mask.iterations,
                     episodes_per_iteration=profile.mask.episodes_per_iteration,
                     expert_labels=profile.mask.expert_labels, seed=seed,
                     train_kwargs={k: v for k, v in bc.items() if k not in ("seed", "progress")}, **venv)
        extra.update(expert_queries=int(dag.expert_queries), episodes_used=int(dag.episodes))
        act = dag.policy.predict
    elif cell.mask_learning:
        groups = _input_groups(x.shape[1], demos.actions.shape[1] if prev else 0, len(names)) if profile.mask_groups else None
        policy = train_bc(inputs, demos.actions, graph_conditioned=True, groups=groups, **bc)
        if cell.mask_mode == "expert" and expert is None:
            raise ValueError("an expert-query mask search needs the expert (expert=)")
        search = mask_intervention(policy, env_fn, replace(profile.mask, mode=cell.mask_mode), seed=seed,
                                   progress=progress, expert=expert if cell.mask_mode == "expert" else None,
                                   groups=groups, **venv)
        curve = np.asarray(search.mode_returns, dtype=np.float64)
        mask = search.mask.astype(np.float32)
        mask_str = "".join(str(int(b)) for b in search.mask)
        extra.update(expert_queries=int(search.expert_queries), episodes_used=int(search.episodes))
        act = lambda obs: policy.predict(obs, mask=mask)  # noqa: E731
        if profile.refit:
            refit = refit_bc(inputs, demos.actions, search.mask, **{"robust": False, **bc})
            extra["refit_returns"] = evaluate(refit, env_fn, profile.eval_episodes, seed=eval_seed, **venv).returns
    else:
        act = train_bc(inputs, demos.actions, **bc).predict
    res = evaluate(act, env_fn, profile.eval_episodes, seed=eval_seed, **venv)
    return CellResult(res.returns, res.seeds, curve, mask=mask_str, input_names=",".join(names),
                      seconds=time.perf_counter() - t0, **extra)


def _input_groups(p: int, a: int, d: int) -> list[list[int]]:
    """The default graph groups of an input ``[x (p), a_prev (a), z (d - p - a)]``: kept state | previous action | z."""
    bounds = [0, p, p + a, d]
    return [list(range(lo, hi)) for lo, hi in zip(bounds, bounds[1:]) if hi > lo]

