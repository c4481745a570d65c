"""The study's protocol in one place: every setting of the paper's experiments, as frozen records.

* :class:`Profile` -- the budget and training settings of a run: demonstrations, BC (:meth:`Profile.bc_settings`
  resolves every :func:`~deconf.il.bc.train_bc` setting), factor-model settings (:meth:`Profile.model_settings`),
  the mask-intervention settings; :data:`PROFILES` holds the named ones.
* :class:`CellConfig` -- one row of a table (dropped dims, deconfounder, latent dim, mask learning, ...).
* :data:`SEED_RULES` and :func:`eval_seed` -- which seed drives what.
* :data:`TABLES` -- the tables with their dropped dims, titles and the paper's numbers; :func:`table_cells`
  gives a table's rows.

:func:`protocol_record` is what a results file stores (``results.nc``'s ``protocol`` attribute), so a file
says exactly how it was made.
"""

from __future__ import annotations

import inspect
from dataclasses import asdict, dataclass, field
from collections.abc import Sequence
from typing import Any

from deconf.il.bc import PLAIN_BC, ROBUST_BC, train_bc
from deconf.il.mask_intervention import MODES, MaskInterventionConfig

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

    def bc_settings(self) -> dict[str, Any]:
        """Every :func:`~deconf.il.bc.train_bc` setting of this profile's BC (the function's defaults with the
        profile's ``bc_epochs`` and ``bc`` applied); per-call arguments (data, seed, graph) excluded."""
        per_call = {"inputs", "actions", "seed", "progress", "graph_conditioned", "groups", "columns", "episode_ids"}
        sig = inspect.signature(train_bc).parameters
        out = {**{n: p.default for n, p in sig.items() if n not in per_call}, "epochs": self.bc_epochs, **self.bc}
        preset = ROBUST_BC if out["robust"] else PLAIN_BC  # what train_bc fills in for settings left at None
        return {**out, **{k: v for k, v in preset.items() if out.get(k) is None}}

    def model_settings(self, model: str) -> dict[str, Any]:
        """Keyword arguments of the factor model ``model`` in this profile (Hopper defaults + profile overrides)."""
        return {**HOPPER_MODEL_KWARGS.get(model, {}), **self.model_kwargs.get(model, {})}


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


#: which seed drives what (the training seed s of a cell is 0, 1, ...; stored in every results file)
SEED_RULES: dict[str, str] = {
    "demonstrations": "one set per profile: expert episodes with reset seeds 0 .. demo_episodes-1",
    "factor model": "fitted with seed s",
    "BC": "torch.manual_seed(s) at the start of the cell; train_bc(seed=s)",
    "mask search": "graph sampling and episode seeds from mask_intervention(seed=s)",
    "DAgger": "train_bc(seed=s); round t's episodes reset with 1_000_000 + 1000 s + 100 t + e",
    "evaluation": "episode j resets with eval_seed(s) + j = 10_000 (s + 1) + j (never a demonstration seed)",
}


def eval_seed(seed: int) -> int:
    """Reset seed of a cell's first evaluation episode (episode j uses ``eval_seed(seed) + j``)."""
    return 10_000 * (int(seed) + 1)


@dataclass(frozen=True)
class Table:
    """One table of the paper: its dropped dims, title and the paper's reported numbers (by cell key)."""

    drop_dims: tuple[int, ...]
    title: str
    paper: dict[str, float] = field(default_factory=dict)


#: de Haan et al. (2019), Hopper with the previous action appended; the paper's numbers are one evaluation
#: episode each, as the issue quotes them
TABLES: dict[str, Table] = {
    "1": Table((2,), "Table 1: 3rd state dim dropped", {"drop2-vae1-mask": 1540.6}),
    "2": Table((1,), "Table 2: 2nd state dim dropped", {"drop1-vae1-mask": 1666.7}),
    "3": Table((2, 3), "Table 3: 3rd and 4th state dims dropped, mask learning", {"drop2_3-ppca2-mask": 1363.8}),
}
TABLE_DROPS: dict[str, tuple[int, ...]] = {t: tab.drop_dims for t, tab in TABLES.items()}
TITLES: dict[str, str] = {t: tab.title for t, tab in TABLES.items()}
PAPER: dict[tuple[str, str], float] = {(t, k): v for t, tab in TABLES.items() for k, v in tab.paper.items()}


def table_cells(table: str) -> list[CellConfig]:
    """The rows of one table (in display order), extras included.

    Every table has the expert, BC on the full clean observation (oracle) and the random-projection control.
    Tables 1 and 2: mask learning x deconfounder (none, PPCA, VAE, PF, DEF, k=1). Table 3: mask learning on;
    none, PPCA and VAE with k in {1, 2}.
    """
    if table not in TABLES:
        raise ValueError(f"unknown table {table!r}; choose from {sorted(TABLES)}")
    drop = TABLES[table].drop_dims
    cells = [CellConfig(deconfounder="expert"), CellConfig(deconfounder="oracle")]
    if table in ("1", "2"):
        for mask in (False, True):
            cells.append(CellConfig(drop, "none", 0, mask))
            cells += [CellConfig(drop, m, 1, mask) for m in ("ppca", "vae", "pf", "def")]
            cells.append(CellConfig(drop, "random", 1, mask))
    else:
        cells.append(CellConfig(drop, "none", 0, True))
        cells += [CellConfig(drop, m, k, True) for m in ("ppca", "vae") for k in (1, 2)]
        cells += [CellConfig(drop, "random", k, True) for k in (1, 2)]
    return cells


def protocol_record(profile: Profile, tables: Sequence[str] = ()) -> dict[str, Any]:
    """Everything a results file needs to say how it was made (JSON-serialisable by ``default=str``)."""
    return {
        "profile": profile.to_dict(),
        "bc": profile.bc_settings(),
        "models": {m: profile.model_settings(m) for m in HOPPER_MODEL_KWARGS},
        "seed_rules": SEED_RULES,
        "tables": {t: {"drop_dims": list(TABLES[t].drop_dims), "title": TABLES[t].title,
                       "rows": [c.key for c in table_cells(t)], "paper": TABLES[t].paper} for t in tables},
    }
