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

import re
from dataclasses import asdict, dataclass, field, fields, replace
from collections.abc import Sequence
from typing import Any

from deconf.il.bc import BCConfig
from deconf.il.hidden_dims import HiddenDims
from deconf.il.mask_intervention import MODES, MaskInterventionConfig
from deconf.models import MODELS

#: deconfounders that are a registry model with settings of their own: name -> (model, its settings). The name is
#: letters only, as a cell key's deconfounder is (``drop1-lgssmint26-mask``). ``"lgssmint"``, the integrator
#: LGSSM: ``LinearGaussianSSM(k, inputs="integrators")`` with k = :data:`INTEGRATOR_PLAIN_STATES` plain
#: states + one integrator per kept column (:func:`integrator_latent_dim`), the profile's LGSSM settings otherwise.
#: ``"lgssmctl"``: ``LinearGaussianSSM(k, inputs="controls")``, the action a_t as the transition's control input
#: (fitted with the demonstrations' actions, filtered online with each action taken), at the default LGSSM's k.
MODEL_VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {"lgssmint": ("lgssm", {"inputs": "integrators"}),
                                                         "lgssmctl": ("lgssm", {"inputs": "controls"})}

#: plain states of the integrator LGSSM (``"lgssmint"``): the default LGSSM's k of the study (compare's choice)
INTEGRATOR_PLAIN_STATES = 16

DECONFOUNDERS = ("none", *MODELS, *MODEL_VARIANTS, "random", "history", "physics", "oracle", "expert")

#: factor-model settings for real-valued Hopper states (PF needs counts; DEF a Normal observation layer)
HOPPER_MODEL_KWARGS: dict[str, dict[str, Any]] = {
    "ppca": {},
    "vae": {},
    "pf": {"encode": "quantile"},
    "def": {"likelihood": "normal"},
    "lgssm": {},
    "dmm": {},
}

#: every deconfounder that is a fitted factor model (its cells share a fit: :attr:`CellConfig.fit_key`)
FACTOR_DECONFOUNDERS = (*HOPPER_MODEL_KWARGS, *MODEL_VARIANTS)


def integrator_latent_dim(drop: Sequence[int], task: Any = "hopper") -> int:
    """k of the integrator LGSSM with ``drop`` hidden: :data:`INTEGRATOR_PLAIN_STATES` plain states + one
    integrator per kept column (Hopper, torso angle hidden: 16 + 10 = 26)."""
    from deconf.il.tasks import get_task

    return INTEGRATOR_PLAIN_STATES + len(get_task(task).obs_names) - len(HiddenDims(drop))


@dataclass(frozen=True)
class Profile:
    """Budget of a run. Every field is one setting; ``smoke`` is for tests, ``paper`` for the tables.

    Attributes
    ----------
    name : str
    demo_episodes : int
        Expert episodes in the demonstrations (de Haan et al. used 10; the study uses 25).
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
    check_seeds : int or None
        Run the held-out check only for training seeds below this (None: every seed). The check is a diagnostic
        of the model at its k on the demonstrations (its p-value and calibration columns); z, and so every
        return, is the same with or without it, so later seeds can skip its cost.
    model_kwargs : dict
        Extra hyperparameters per factor model (e.g. fewer SVI steps in the smoke profile).
    bc : dict
        Fields of the BC recipe that differ from the plain :class:`~deconf.il.bc.BCConfig` (e.g.
        ``{"robust": True}``: the robust recipe); :meth:`bc_config` builds the recipe every BC in the cell uses.
    mask_groups : bool
        Search (and train the graph-conditioned policy) over three input groups, kept state | previous action
        | z, instead of per input.
    refit : bool
        After a mask search, also refit a plain BC on exactly the chosen inputs and evaluate it
        (``CellResult.refit_returns``).
    mask_modes : dict
        Per-intervention overrides of ``mask`` (e.g. ``{"expert": {"iterations": 4}}``): each mode's search budget.
        DAgger cells use the expert-query budget.
    compare : dict
        How a sweep chooses k (:func:`deconf.compare`, seed 0, on the kept state of each dropped-dims setting):
        ``latent_dims`` (the k grid per model) and ``num_samples``. Empty: tables need explicit choices.
    demo_counts : tuple of int
        Demonstration counts of the demonstrations-count table.
    few_demos : int
        Demonstration count of the confusing regime (:data:`deconf.il.regimes.FEW_DEMOS`).
    task : str
        The robot (a name of :data:`deconf.il.tasks.TASKS`): its env, expert and tables (:func:`task_tables`).
    """

    name: str
    demo_episodes: int = 25
    max_episode_steps: int | None = None
    bc_epochs: int = 50
    eval_episodes: int = 20
    mask: MaskInterventionConfig = field(default_factory=lambda: MaskInterventionConfig(iterations=30, eval_episodes=3))
    check_samples: int = 100
    check_seeds: int | None = None
    model_kwargs: dict[str, dict[str, Any]] = field(default_factory=dict)
    bc: dict[str, Any] = field(default_factory=dict)
    mask_groups: bool = False
    refit: bool = False
    mask_modes: dict[str, dict[str, Any]] = field(default_factory=dict)
    compare: dict[str, Any] = field(default_factory=dict)
    demo_counts: tuple[int, ...] = (5, 10, 25)
    few_demos: int = 2
    task: str = "hopper"

    def __post_init__(self) -> None:
        from deconf.il.tasks import get_task

        object.__setattr__(self, "task", get_task(self.task).name)  # a clear error for an unknown task, one spelling

    @property
    def task_record(self):
        """The :class:`~deconf.il.tasks.Task` this profile runs."""
        from deconf.il.tasks import get_task

        return get_task(self.task)

    def __getstate__(self) -> dict[str, Any]:
        # a pickled profile carries its task record, so a worker process (spawned, or on a Ray node) knows a task
        # that was registered (or changed) only in the parent
        return {**{f.name: getattr(self, f.name) for f in fields(self)}, "_task_record": self.task_record}

    def __setstate__(self, state: dict[str, Any]) -> None:
        from deconf.il.tasks import TASKS, register_task

        state = dict(state)
        record = state.pop("_task_record", None)
        for k, v in state.items():
            object.__setattr__(self, k, v)
        if record is not None and TASKS.get(record.name) != record:
            register_task(record, overwrite=True)

    def mask_settings(self, mode: str) -> MaskInterventionConfig:
        """The mask-intervention settings of one mode ("policy" or "expert")."""
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}; got {mode!r}")
        return replace(self.mask, mode=mode, **self.mask_modes.get(mode, {}))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def bc_config(self) -> BCConfig:
        """The BC recipe of every BC in this profile's cells: ``bc_epochs`` and ``bc`` applied to the plain (or,
        with ``bc["robust"]``, the robust) :class:`~deconf.il.bc.BCConfig`."""
        return BCConfig.from_kwargs(**{"epochs": self.bc_epochs, **self.bc})

    def bc_settings(self) -> dict[str, Any]:
        """Every setting of this profile's BC recipe (:meth:`bc_config`) and whether it started from the robust
        one, as a dict (what a results file records)."""
        return {**self.bc_config().to_dict(), "robust": bool(self.bc.get("robust", False))}

    def model_settings(self, model: str) -> dict[str, Any]:
        """Keyword arguments of the factor model ``model`` in this profile (Hopper defaults + profile overrides);
        for a variant of :data:`MODEL_VARIANTS`, its model's settings and then its own (``"lgssmint"``: the
        profile's LGSSM settings with ``inputs="integrators"``)."""
        if model in MODEL_VARIANTS:
            base, own = MODEL_VARIANTS[model]
            return {**self.model_settings(base), **own}
        return {**HOPPER_MODEL_KWARGS.get(model, {}), **self.model_kwargs.get(model, {})}

    def factor_model(self, deconfounder: str) -> tuple[str, dict[str, Any]]:
        """The registry model (:data:`deconf.models.MODELS`) a factor-model deconfounder fits and its settings in
        this profile: ``("lgssm", {..., "inputs": "integrators"})`` for ``"lgssmint"``."""
        if deconfounder not in FACTOR_DECONFOUNDERS:
            raise ValueError(f"{deconfounder!r} is not a factor model; choose from {FACTOR_DECONFOUNDERS}")
        return MODEL_VARIANTS.get(deconfounder, (deconfounder, {}))[0], self.model_settings(deconfounder)


#: The paper profile's mask budgets: policy execution 8 x 4 = 32 episodes over the groups kept state | previous
#: action | z; expert query 4 x 4 episodes and at most 2000 expert labels. Figure 3's curve: the current mode
#: graph's return over 5 fixed-seed episodes at each iteration (a graph is evaluated once and cached, so this costs
#: 5 episodes per distinct graph, at most 8 for the three groups). Policy execution keeps a group only when its
#: energy weight exceeds one posterior standard deviation (``parsimony=1``): a search whose energy cannot tell a
#: harmless input from a useful one then drops it rather than keeping it on a coin flip. The guard ("never worse
#: than plain BC"): the refit at the search's graph is compared with the refit on all inputs, by 8 paired episodes
#: (policy execution) or by the imitation loss on 1000 expert-labeled states each refit visits (expert query,
#: 2 episodes), and the better one is kept; DAgger gets the same label budget (4000). These rules were chosen on
#: Hopper-v5 and are applied unchanged on every other robot.
PAPER_MASK = MaskInterventionConfig(iterations=8, episodes_per_iteration=4, expert_labels=2000, eval_episodes=5,
                                    parsimony=1.0, guard_episodes=8)

PROFILES: dict[str, Profile] = {
    "smoke": Profile(
        "smoke", demo_episodes=3, max_episode_steps=100, bc_epochs=2, eval_episodes=2,
        mask=MaskInterventionConfig(iterations=3, eval_episodes=1, guard_episodes=1, guard_labels=50),
        check_samples=20,
        model_kwargs={"vae": {"max_steps": 50}, "pf": {"max_steps": 50}, "def": {"max_steps": 50},
                      "dmm": {"max_steps": 50}, "lgssm": {"max_iter": 20}},
        bc={"robust": True}, mask_groups=True, refit=True, mask_modes={"expert": {"expert_labels": 100}},
        compare={"latent_dims": {"ppca": (1, 2), "vae": (1, 2), "pf": (1, 2), "def": (1,), "lgssm": (2,), "dmm": (2,)},
                 "num_samples": 20},
        demo_counts=(2, 3), few_demos=2,
    ),
    "demo": Profile(
        "demo", demo_episodes=25, bc_epochs=30, eval_episodes=20, check_samples=50,
        # the paper profile's expert-query guard; its refit on all inputs is the demo's plain BC row (a shared fit)
        mask=MaskInterventionConfig(iterations=4, episodes_per_iteration=4, expert_labels=2000, eval_episodes=2,
                                    guard_episodes=2, guard_labels=1000),
        model_kwargs={"lgssm": {"max_iter": 30}}, bc={"robust": True}, mask_groups=True, refit=True,
    ),
    # the study: robust BC everywhere, grouped mask search with refit, k chosen by compare, 20 episodes per cell
    "paper": Profile(
        "paper", demo_episodes=25, bc_epochs=50, eval_episodes=20, check_samples=100, check_seeds=3, mask=PAPER_MASK,
        bc={"robust": True}, mask_groups=True, refit=True,
        mask_modes={"expert": {"iterations": 4, "guard_episodes": 2, "guard_labels": 1000}},
        compare={"latent_dims": {"ppca": (1, 2, 4), "vae": (1, 2, 4), "pf": (1, 2, 4), "def": (1, 2, 4),
                                 "lgssm": (4, 8, 16), "dmm": (8, 16)}, "num_samples": 100},
    ),
    # the first round's protocol (plain BC, per-input mask search over 30 iterations): results/paper/results.nc
    "paper-v1": Profile("paper-v1"),
}


@dataclass(frozen=True)
class CellKey:
    """The identity of a results row, typed; ``str(key)`` is its stable name (``drop2_3-ppca2-maskexp-noprev-n5``),
    the ``config`` coordinate of the results files and the name of the cell files, and :meth:`parse` reads it back.

    Attributes
    ----------
    deconfounder : str
        One of :data:`DECONFOUNDERS` (``"expert"`` and ``"oracle"`` name rows without hidden dims).
    hidden : HiddenDims
        The hidden dims (named by :attr:`HiddenDims.key <deconf.il.hidden_dims.HiddenDims.key>`).
    latent_dim : int
        k, written after the deconfounder when > 0.
    how : {"", "mask", "maskexp", "dagger"}
        No mask search, a mask search by policy execution or by expert query, or DAgger.
    prev_action : bool
        False adds ``-noprev``.
    demos : int
        Demonstration episodes (0: the profile's), ``-n<demos>`` when > 0.

    Examples
    --------
    >>> from deconf.il.paper.protocol import CellKey
    >>> key = CellKey.parse("drop2_3-ppca2-maskexp-noprev-n5")
    >>> key.hidden.label, key.deconfounder, key.latent_dim, key.how, key.prev_action, key.demos
    ('3rd+4th', 'ppca', 2, 'maskexp', False, 5)
    >>> str(key), str(CellKey("oracle", demos=5)), str(CellKey("none", (), how="dagger"))
    ('drop2_3-ppca2-maskexp-noprev-n5', 'oracle-n5', 'full-none-dagger')
    """

    deconfounder: str
    hidden: HiddenDims = HiddenDims(())
    latent_dim: int = 0
    how: str = ""
    prev_action: bool = True
    demos: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", HiddenDims(self.hidden))
        if self.how not in ("", "mask", "maskexp", "dagger"):
            raise ValueError(f"how must be '', 'mask', 'maskexp' or 'dagger'; got {self.how!r}")

    def __str__(self) -> str:
        n = f"-n{self.demos}" if self.demos else ""
        if self.deconfounder == "expert":
            return "expert"
        if self.deconfounder == "oracle":
            return "oracle" + n
        dec = self.deconfounder + (str(self.latent_dim) if self.latent_dim else "")
        how = f"-{self.how}" if self.how else ""
        return f"{self.hidden.key}-{dec}{how}{'' if self.prev_action else '-noprev'}{n}"

    @classmethod
    def parse(cls, text: str) -> "CellKey":
        """The key named ``text`` (a results file's ``config`` value).

        Raises
        ------
        ValueError
            If ``text`` is not a key's name.
        """
        parts = str(text).split("-")
        demos = int(parts.pop()[1:]) if len(parts) > 1 and re.fullmatch(r"n\d+", parts[-1]) else 0
        if parts in (["expert"], ["oracle"]):
            return cls(parts[0], demos=demos)
        m = re.fullmatch(r"([a-z]+)(\d*)", parts[1]) if len(parts) >= 2 else None
        if m is None or not (parts[0] == "full" or parts[0].startswith("drop")):
            raise ValueError(f"{text!r} is not a cell key (e.g. 'drop2-ppca1-mask')")
        flags = parts[2:]
        prev = "noprev" not in flags
        flags = [f for f in flags if f != "noprev"]
        if len(flags) > 1 or (flags and flags[0] not in ("mask", "maskexp", "dagger")):
            raise ValueError(f"{text!r} is not a cell key (e.g. 'drop2-ppca1-mask')")
        return cls(m.group(1), HiddenDims.parse(parts[0]), int(m.group(2) or 0), flags[0] if flags else "", prev, demos)


@dataclass(frozen=True)
class CellConfig:
    """One row of a results table.

    Attributes
    ----------
    drop_dims : HiddenDims
        0-based state dims hidden from the learner ((2,) = the paper's "3rd"); any sequence of int is made one.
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
    demos : int
        Demonstration episodes (0: the profile's ``demo_episodes``).
    """

    drop_dims: HiddenDims = HiddenDims((2,))
    deconfounder: str = "none"
    latent_dim: int = 0
    mask_learning: bool = False
    prev_action: bool = True
    mask_mode: str = "policy"
    dagger: bool = False
    demos: int = 0

    def __post_init__(self) -> None:
        if self.deconfounder not in DECONFOUNDERS:
            raise ValueError(f"deconfounder must be one of {DECONFOUNDERS}; got {self.deconfounder!r}")
        if self.mask_mode not in MODES:
            raise ValueError(f"mask_mode must be one of {MODES}; got {self.mask_mode!r}")
        if self.dagger and self.mask_learning:
            raise ValueError("a cell is trained by DAgger or by a mask search, not both")
        if self.deconfounder in (*FACTOR_DECONFOUNDERS, "random") and self.latent_dim < 1:
            raise ValueError(f"deconfounder {self.deconfounder!r} needs latent_dim >= 1")
        if self.demos < 0:
            raise ValueError(f"demos must be >= 0 (0: the profile's count); got {self.demos}")
        object.__setattr__(self, "drop_dims", HiddenDims(self.drop_dims))

    @property
    def hidden(self) -> HiddenDims:
        """The dims this cell's learner does not see: ``drop_dims``, or none for the oracle and the expert."""
        return HiddenDims(()) if self.deconfounder in ("oracle", "expert") else self.drop_dims

    @property
    def cell_key(self) -> "CellKey":
        """The typed :class:`CellKey` of this row (``str`` of it is :attr:`key`)."""
        if self.deconfounder in ("expert", "oracle"):
            return CellKey(self.deconfounder, demos=self.demos if self.deconfounder == "oracle" else 0)
        how = ("mask" + ("exp" if self.mask_mode == "expert" else "")) if self.mask_learning else ""
        return CellKey(self.deconfounder, self.drop_dims, self.latent_dim, how or ("dagger" if self.dagger else ""),
                       self.prev_action, self.demos)

    @property
    def key(self) -> str:
        """A short unique name, e.g. ``drop2-ppca1-mask`` (the results files' ``config`` coordinate)."""
        return str(self.cell_key)

    @property
    def fit_key(self) -> str | None:
        """Name of the factor-model fit this cell uses (cells with the same fit_key and seed share one), or None."""
        if self.deconfounder not in FACTOR_DECONFOUNDERS:
            return None
        return str(replace(self.cell_key, how="", prev_action=True))

    @property
    def label(self) -> str:
        """Row label for tables."""
        n = f", {self.demos} demos" if self.demos else ""
        if self.deconfounder in ("expert", "oracle"):
            return {"expert": "expert (SAC)", "oracle": "BC, full clean observation (oracle)" + n}[self.deconfounder]
        dec = {"none": "no deconfounder", "random": f"random projections (k={self.latent_dim})",
               "history": "history control (frame stack)",
               "lgssmint": f"integrator LGSSM (k={self.latent_dim})",
               "lgssmctl": f"LGSSM with the action as control input (k={self.latent_dim})",
               "physics": "physics control (integral of the hidden dim's velocity; knows the physics)"}.get(
            self.deconfounder, f"{self.deconfounder.upper()} (k={self.latent_dim})"
        )
        how = "DAgger" if self.dagger else "no mask"
        if self.mask_learning:
            how = "mask learning" + (" (expert query)" if self.mask_mode == "expert" else "")
        state = "" if self.drop_dims else "full state, "
        return f"{state}{dec}, {how}{'' if self.prev_action else ', no previous action'}{n}"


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


#: the study's factor models, from the registry (:data:`deconf.models.MODELS`, in its order)
STATIC_MODELS = tuple(m for m, cls in MODELS.items() if not cls.sequential)
SEQUENCE_MODELS = tuple(m for m, cls in MODELS.items() if cls.sequential)


@dataclass(frozen=True)
class Table:
    """One table: its dropped dims (None: several settings), title, the paper's numbers (by cell key) and a
    one-line question it answers.

    ``rows``: which rows (``"main"``: Tables 1-3's, ``"key"``: the robots' key table, ``"integrators"``: the
    integrator LGSSM's, :func:`integrator_rows`; ``"controls"``: the action-input LGSSM's, :func:`controls_rows`;
    Tables 4 and 5 are their own). ``default``: part of a sweep
    that names no tables (``deconf experiment`` without ``--tables``). ``reference`` and ``beside``: a committed
    results file, relative to the folder that holds the run's folder (``"v2/results.nc"``: ``results/v2``
    beside ``results/torso-integrators``), and the rows of it the report shows beside this table's."""

    drop_dims: HiddenDims | None
    title: str
    paper: dict[str, float] = field(default_factory=dict)
    question: str = ""
    rows: str = "main"
    default: bool = True
    reference: str = ""
    beside: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.drop_dims is not None:
            object.__setattr__(self, "drop_dims", HiddenDims(self.drop_dims))


#: Tables 1-3 follow de Haan et al. (2019), Hopper with the previous action appended (the paper's numbers are
#: one evaluation episode each, as the paper reports them); 4 to 8 are this project's.
TABLES: dict[str, Table] = {
    "1": Table((2,), "Table 1: 3rd state dim dropped", {"drop2-vae1-mask": 1540.6},
               "does z (static or sequence) or mask learning recover BC when the thigh angle is hidden?"),
    "2": Table((1,), "Table 2: 2nd state dim dropped", {"drop1-vae1-mask": 1666.7},
               "the same with the torso angle hidden"),
    "3": Table((2, 3), "Table 3: 3rd and 4th state dims dropped", {"drop2_3-ppca2-mask": 1363.8},
               "the same with two dims hidden"),
    "4": Table(None, "Table 4: demonstrations count (previous action appended)", {},
               "where does the previous action start to confuse BC, and does the remedy hold with few demonstrations?"),
    "5": Table((), "Table 5: the confusing regime (full state, 2 demonstrations)", {},
               "does mask learning remove the previous action where it confuses BC?"),
    # Table 2's z and guarded-combination rows with the integrator LGSSM (k fixed, no compare); not run
    # unless named, beside the committed rows of results/v2
    "6": Table((1,), "Table 6: 2nd state dim dropped, the integrator LGSSM", {},
               "does BC reach the oracle with the torso angle hidden when z comes from the LGSSM that recovers it?",
               rows="integrators", default=False, reference="v2/results.nc",
               beside=("oracle", "drop1-none", "drop1-lgssm16", "drop1-lgssm16-mask", "drop1-lgssm16-maskexp")),
    # the same rows in Tables 1 and 3's settings: is the integrator LGSSM no worse where the plain one did well?
    "7": Table((2,), "Table 7: 3rd state dim dropped, the integrator LGSSM", {},
               "is BC with the integrator LGSSM's z no worse than with the plain LGSSM's when the thigh angle is hidden?",
               rows="integrators", default=False, reference="v2/results.nc",
               beside=("oracle", "drop2-none", "drop2-lgssm16", "drop2-lgssm16-mask", "drop2-lgssm16-maskexp")),
    "8": Table((2, 3), "Table 8: 3rd and 4th state dims dropped, the integrator LGSSM", {},
               "the same with two dims hidden",
               rows="integrators", default=False, reference="v2/results.nc",
               beside=("oracle", "drop2_3-none", "drop2_3-lgssm16", "drop2_3-lgssm16-mask",
                       "drop2_3-lgssm16-maskexp")),
    # Table 2's z and guarded-combination rows with the LGSSM whose transition takes the action
    "9": Table((1,), "Table 9: 2nd state dim dropped, the LGSSM with the action as control input", {},
               "does z from an LGSSM driven by the action recover BC with the torso angle hidden?",
               rows="controls", default=False, reference="v2/results.nc",
               beside=("oracle", "drop1-none", "drop1-lgssm16", "drop1-lgssm16-mask", "drop1-lgssm16-maskexp")),
}

#: the key table's settings on every other robot, fixed before any result: the torso angle hidden (index 1) and
#: the first thigh joint hidden (index 2), each with the previous action appended
ROBOT_DROPS: dict[str, tuple[int, ...]] = {"1": (2,), "2": (1,)}


def task_tables(task: Any = "hopper") -> dict[str, Table]:
    """The tables of a task: Hopper's five (:data:`TABLES`); on every other robot the key table (:func:`key_rows`)
    in two settings, ``"1"`` with the first thigh joint (index 2) and ``"2"`` with the torso angle (index 1) hidden."""
    from deconf.il.tasks import get_task

    t = get_task(task)
    if t.name == "hopper":
        return TABLES
    return {n: Table(d, f"Table {n}: {t.env_id}, {HiddenDims(d).describe(t)}",
                     question="does z or the guarded mask search recover BC with the rules tuned on Hopper?",
                     rows="key") for n, d in ROBOT_DROPS.items()}


TABLE_DROPS: dict[str, tuple[int, ...]] = {t: tab.drop_dims for t, tab in TABLES.items() if tab.drop_dims}
TITLES: dict[str, str] = {t: tab.title for t, tab in TABLES.items()}
PAPER: dict[tuple[str, str], float] = {(t, k): v for t, tab in TABLES.items() for k, v in tab.paper.items()}


@dataclass(frozen=True)
class Choices:
    """What :func:`deconf.compare` chose for one dropped-dims setting: k per model and the best of each family."""

    latent_dim: dict[str, int]
    best_static: str
    best_sequence: str

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Choices":
        return cls({str(k): int(v) for k, v in d["latent_dim"].items()}, str(d["best_static"]), str(d["best_sequence"]))


def tables_dims(tables: Sequence[str], task: Any = "hopper") -> list[tuple[int, ...]]:
    """The dropped-dims settings whose k choices the tables need (in order, unique)."""
    tabs = task_tables(task)
    need: list[tuple[int, ...]] = []
    for t in tables:
        if t not in tabs:
            raise ValueError(f"unknown table {t!r}; choose from {sorted(tabs)}")
        if tabs[t].rows in ("integrators", "controls"):
            continue  # k fixed (integrator_latent_dim, INTEGRATOR_PLAIN_STATES), no compare
        for d in [tabs[t].drop_dims] if tabs[t].drop_dims else ([HiddenDims((2,))] if t == "4" else []):
            if d not in need:
                need.append(d)
    return need


def _main_rows(drop: tuple[int, ...], ch: Choices) -> list[CellConfig]:
    k = ch.latent_dim
    rows = [CellConfig(deconfounder="expert"), CellConfig(deconfounder="oracle"),
            CellConfig(drop, "none"), CellConfig(drop, "none", prev_action=False), CellConfig(drop, "history"),
            CellConfig(drop, "physics")]
    for m in STATIC_MODELS:
        rows.append(CellConfig(drop, m, k[m]))
        if k[m] != 1:
            rows.append(CellConfig(drop, m, 1))  # k = 1 as in the paper
    rows += [CellConfig(drop, m, k[m]) for m in SEQUENCE_MODELS]
    k_seq = k[ch.best_sequence]
    rows += [CellConfig(drop, "random", 1)] + ([CellConfig(drop, "random", k_seq)] if k_seq != 1 else [])
    for dec, kk in (("none", 0), (ch.best_static, k[ch.best_static]), (ch.best_sequence, k_seq)):
        rows += [CellConfig(drop, dec, kk, True, mask_mode=mode) for mode in ("policy", "expert")]
    rows.append(CellConfig(drop, "none", dagger=True))
    return rows


#: the factor models of the key table (the robots): the two static models and both sequence models
KEY_STATIC_MODELS = ("ppca", "vae")


def task_models(task: Any = "hopper") -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The static and the sequence factor models whose k a task's tables need chosen."""
    rows = {tab.rows for tab in task_tables(task).values()}
    return (STATIC_MODELS if "main" in rows else KEY_STATIC_MODELS), SEQUENCE_MODELS


def key_rows(drop: tuple[int, ...], ch: Choices, task: Any = "hopper") -> list[CellConfig]:
    """The key table of a robot (previous action appended): expert; oracle BC; plain BC; plain BC without the
    previous action; the history control; the physics control (:class:`~deconf.il.controls.PhysicsControl`, a
    control that knows the physics); BC + PPCA z and BC + VAE z and BC + LGSSM z and BC + DMM z at compare's
    k; the random control at the best sequence model's k; the guarded mask search in both modes on plain inputs
    and on the best sequence z; the integrator LGSSM's rows (:func:`integrator_rows`: BC + its z and the guarded
    mask search on it in both modes, k fixed by the kept columns of ``task``); DAgger at the expert-query budget."""
    k = ch.latent_dim
    k_seq = k[ch.best_sequence]
    rows = [CellConfig(deconfounder="expert"), CellConfig(deconfounder="oracle"),
            CellConfig(drop, "none"), CellConfig(drop, "none", prev_action=False), CellConfig(drop, "history"),
            CellConfig(drop, "physics")]
    rows += [CellConfig(drop, m, k[m]) for m in (*KEY_STATIC_MODELS, *SEQUENCE_MODELS)]
    rows.append(CellConfig(drop, "random", k_seq))
    for dec, kk in (("none", 0), (ch.best_sequence, k_seq)):
        rows += [CellConfig(drop, dec, kk, True, mask_mode=mode) for mode in ("policy", "expert")]
    rows += integrator_rows(drop, task)
    rows.append(CellConfig(drop, "none", dagger=True))
    return rows


def integrator_rows(drop: tuple[int, ...], task: Any = "hopper") -> list[CellConfig]:
    """The integrator LGSSM's rows: the cell kinds of the main tables' sequence-model rows with
    ``"lgssmint"`` at k = :func:`integrator_latent_dim`: BC + its z, and the guarded mask search on it by policy
    execution and by expert query (each with its refit)."""
    k = integrator_latent_dim(drop, task)
    return [CellConfig(drop, "lgssmint", k)] + [CellConfig(drop, "lgssmint", k, True, mask_mode=mode)
                                                 for mode in ("policy", "expert")]


def controls_rows(drop: tuple[int, ...]) -> list[CellConfig]:
    """The rows of the LGSSM with the action as control input (``"lgssmctl"``, k = the default LGSSM's,
    :data:`INTEGRATOR_PLAIN_STATES`): BC + its z, and the guarded mask search on it in both modes."""
    k = INTEGRATOR_PLAIN_STATES
    return [CellConfig(drop, "lgssmctl", k)] + [CellConfig(drop, "lgssmctl", k, True, mask_mode=mode)
                                                 for mode in ("policy", "expert")]


def table_cells(table: str, choices: dict[tuple[int, ...], Choices] | None = None,
                profile: "Profile | None" = None) -> list[CellConfig]:
    """The rows of one table, in display order.

    Tables 1-3 (one dropped-dims setting each, previous action appended): expert; oracle BC; plain BC; plain BC
    without the previous action (what a mask search that drops it should match); the history control; the physics
    control (the integral of each hidden dim's own velocity: a control that knows the physics); z from PPCA, VAE, PF and DEF (k chosen by compare, and k=1); z from the LGSSM and DMM (k
    chosen); random projections (k=1 and the best sequence model's k); mask learning by policy execution and by
    expert query (each with a refit) on plain BC, the best static and the best sequence z; DAgger at the
    expert-query budget. Table 4: for each count of ``profile.demo_counts``, plain BC, the remedy (mask learning by
    expert query) and the oracle, on the full state and with the 3rd dim dropped (there on the best sequence z).
    Table 5: the confusing regime (``profile.few_demos`` demonstrations, full state). Tables 6, 7 and 8: the
    torso angle, the thigh angle, and the thigh and leg angles hidden: the physics control and the integrator
    LGSSM's rows (:func:`integrator_rows`; k fixed, so they need no choices).

    ``choices`` maps dropped dims to :class:`Choices` (needed by tables 1-4; :func:`tables_dims` lists them).
    """
    prof = profile if profile is not None else PROFILES["paper"]
    tabs = task_tables(prof.task)
    if table not in tabs:
        raise ValueError(f"unknown table {table!r}; choose from {sorted(tabs)}")
    need = tables_dims([table], prof.task)
    missing = [d for d in need if not choices or d not in choices]
    if missing:
        raise ValueError(f"table {table} needs the k choices (deconf.compare) for dropped dims {missing}")
    tab = tabs[table]
    if tab.rows == "integrators":  # with the physics control: how far the learned z is from the physics' limit
        return [CellConfig(tab.drop_dims, "physics")] + integrator_rows(tab.drop_dims, prof.task)
    if tab.rows == "controls":
        return controls_rows(tab.drop_dims)
    if tab.rows == "key":
        return key_rows(tab.drop_dims, choices[tab.drop_dims], prof.task)
    if table in ("1", "2", "3"):
        return _main_rows(TABLES[table].drop_dims, choices[TABLES[table].drop_dims])
    if table == "4":
        ch = choices[(2,)]
        rows = [CellConfig(deconfounder="expert")]
        for n in prof.demo_counts:
            d = 0 if n == prof.demo_episodes else n  # the profile's own count shares Table 1's cells
            rows += [CellConfig((), "none", demos=d), CellConfig((), "none", 0, True, mask_mode="expert", demos=d),
                     CellConfig((2,), "none", demos=d),
                     CellConfig((2,), ch.best_sequence, ch.latent_dim[ch.best_sequence], True, mask_mode="expert",
                                demos=d),
                     CellConfig(deconfounder="oracle", demos=d)]
        return rows
    n = prof.few_demos
    return [CellConfig(deconfounder="expert"), CellConfig((), "none", demos=n),
            CellConfig(deconfounder="oracle", demos=n),
            CellConfig((), "none", 0, True, mask_mode="policy", demos=n),
            CellConfig((), "none", 0, True, mask_mode="expert", demos=n),
            CellConfig((), "none", dagger=True, demos=n)]


def protocol_record(profile: Profile, tables: Sequence[str] = (),
                    choices: dict[tuple[int, ...], Choices] | None = None) -> dict[str, Any]:
    """Everything a results file needs to say how it was made (JSON-serialisable by ``default=str``)."""
    tabs, task = task_tables(profile.task), profile.task_record
    return {
        "task": {"name": task.name, "env_id": task.env_id, "obs_names": task.obs_names,
                 "expert_return": task.expert_return, "reference_returns": task.reference_returns},
        "profile": profile.to_dict(),
        "bc": profile.bc_settings(),
        "models": {m: profile.model_settings(m) for m in FACTOR_DECONFOUNDERS},
        "seed_rules": SEED_RULES,
        "choices": {HiddenDims(d).coord: c.to_dict() for d, c in (choices or {}).items()},
        "tables": {t: {"drop_dims": tabs[t].drop_dims, "title": tabs[t].title, "question": tabs[t].question,
                       "rows": [c.key for c in table_cells(t, choices, profile)], "paper": tabs[t].paper,
                       **({"reference": tabs[t].reference, "beside": list(tabs[t].beside)} if tabs[t].reference
                          else {})}
                   for t in tables},
    }
