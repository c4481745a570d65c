"""Tasks: one frozen record per robot, looked up by name everywhere a Hopper default used to stand.

A :class:`Task` names a gymnasium environment and what the study needs to know about it: the observation's
names and which of them are positions and which velocities, the action width, the episode length, the bundled
expert (its file, how it was trained and its measured return) and the named hidden-dim settings a study hides.
:data:`TASKS` holds the bundled ones (``"hopper"``, ``"walker2d"``, ``"halfcheetah"``); :func:`get_task` looks one
up by name or gymnasium id, and :func:`register_task` adds a user's own.

>>> from deconf.il.tasks import get_task
>>> hopper = get_task("hopper")
>>> hopper.env_id, hopper.obs_dim, hopper.action_dim
('Hopper-v5', 11, 3)
>>> hopper.obs_names[1], hopper.hidden["torso angle hidden"]
('rooty', (1,))
>>> get_task("Walker2d-v5").name
'walker2d'
>>> hopper.velocity_of(1)  # the observed column holding the torso angle's velocity (for physics controls)
7
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from deconf.il.validation import check_columns, check_flag, check_int

ASSETS = Path(__file__).parent / "assets"


@dataclass(frozen=True)
class Task:
    """One robot: a gymnasium id and what the study needs to know about its observation and expert.

    Attributes
    ----------
    name : str
        Short lower-case name (``"hopper"``), used on the command line and in results folders.
    env_id : str
        Gymnasium id (``"Hopper-v5"``).
    obs_names : tuple of str
        Name of each observation dim, (p,).
    positions, velocities : tuple of int
        0-based indices of the position (joint angle, height) and velocity dims of the observation.
    action_dim : int
    max_episode_steps : int
        Gymnasium's episode cap for the id (1000 for the MuJoCo locomotion tasks).
    dt : float
        Seconds per environment step (MuJoCo timestep x frame skip), for physics controls.
    expert_path : Path or None
        The bundled expert's actor weights (:func:`deconf.il.expert.load_expert`); None when not bundled.
    expert_recipe : dict
        How the bundled expert was trained (``algo``, ``steps``, ``seed``: the arguments of
        :func:`deconf.il.expert.train_expert`).
    expert_return : float or None
        The bundled expert's measured deterministic return (mean over 20 episodes), or None.
    hidden : dict of str to tuple of int
        Named hidden-dim settings of the study (``"torso angle hidden": (1,)``), 0-based indices.
    reference_returns : tuple of float or None
        D4RL's (random, expert) returns for normalized scores, or None.

    Raises
    ------
    TypeError, ValueError
        For a field it cannot use (the message names the task and the field): a name that is not a lower-case
        identifier, an env_id that is not a str, obs_names that are not distinct str, positions or velocities that
        are not distinct indices of the observation (or overlap), an action_dim or max_episode_steps that is not a
        positive int, a dt that is not a finite number > 0, a hidden setting out of range or hiding every dim,
        reference returns that are not two finite numbers with random < expert. Sequences of numpy integers are
        stored as tuples of int and an expert_path str as a Path.

    Examples
    --------
    >>> from deconf.il.tasks import Task
    >>> pendulum = Task("pendulum", "InvertedPendulum-v5", ("x", "theta", "v_x", "v_theta"), positions=(0, 1),
    ...                 velocities=(2, 3), action_dim=1, dt=0.04, hidden={"pole angle hidden": (1,)})
    >>> pendulum.obs_dim, pendulum.dims_label((1,)), pendulum.dims_label((0, 1))
    (4, 'pole angle hidden', 'x + theta hidden')
    >>> Task("Pendulum", "InvertedPendulum-v5", ("x",), (0,), (), 1)
    Traceback (most recent call last):
        ...
    ValueError: Task name must be a non-empty lower-case identifier, got 'Pendulum'
    """

    name: str
    env_id: str
    obs_names: tuple[str, ...]
    positions: tuple[int, ...]
    velocities: tuple[int, ...]
    action_dim: int
    max_episode_steps: int = 1000
    dt: float = 0.008
    expert_path: Path | None = None
    expert_recipe: dict[str, Any] = field(default_factory=dict)
    expert_return: float | None = None
    hidden: dict[str, tuple[int, ...]] = field(default_factory=dict)
    reference_returns: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str):
            raise TypeError(f"Task name must be a non-empty lower-case identifier (str), got {self.name!r}")
        if not self.name or self.name != self.name.lower() or not self.name.replace("_", "").isalnum():
            raise ValueError(f"Task name must be a non-empty lower-case identifier, got {self.name!r}")
        where = f"Task {self.name!r}"
        if not isinstance(self.env_id, str) or not self.env_id:
            raise TypeError(f"{where}: env_id must be a gymnasium id (str), got {self.env_id!r}")
        names = self.obs_names
        if isinstance(names, (str, bytes)) or not hasattr(names, "__iter__") or \
                not all(isinstance(n, str) for n in names):
            raise TypeError(f"{where}: obs_names must be a sequence of str (one name per observation dim), got "
                            f"{names!r}")
        names = tuple(names)
        if not names:
            raise ValueError(f"{where}: obs_names is empty; give one name per observation dim")
        if len(set(names)) != len(names):
            raise ValueError(f"{where}: obs_names repeats {sorted({n for n in names if names.count(n) > 1})}")
        object.__setattr__(self, "obs_names", names)
        p = len(names)
        for what in ("positions", "velocities"):
            idx = getattr(self, what)
            if isinstance(idx, (str, bytes)) or not hasattr(idx, "__iter__"):
                raise TypeError(f"{where}: {what} must be a sequence of integers, got {idx!r}")
            idx = tuple(idx)
            if any(isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)) for i in idx):
                raise TypeError(f"{where}: {what} must hold integers, got {idx!r}")
            idx = tuple(int(i) for i in idx)
            if any(not 0 <= i < p for i in idx) or len(set(idx)) != len(idx):
                raise ValueError(f"{where}: {what} must be distinct indices in [0, {p}), got {idx}")
            object.__setattr__(self, what, idx)
        if set(self.positions) & set(self.velocities):
            raise ValueError(f"{where}: a dim cannot be both a position and a velocity")
        for what in ("action_dim", "max_episode_steps"):
            v = getattr(self, what)
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
                raise TypeError(f"{where}: {what} must be a positive int, got {v!r}")
            if v < 1:
                raise ValueError(f"{where}: {what} must be a positive int, got {v!r}")
            object.__setattr__(self, what, int(v))
        object.__setattr__(self, "dt", _finite(self.dt, f"{where}: dt must be a finite number > 0", positive=True))
        if self.expert_path is not None:
            if isinstance(self.expert_path, bytes) or not isinstance(self.expert_path, (str, os.PathLike)):
                raise TypeError(f"{where}: expert_path must be a file path or None, got {self.expert_path!r}")
            object.__setattr__(self, "expert_path", Path(self.expert_path))
        if not isinstance(self.expert_recipe, dict):
            raise TypeError(f"{where}: expert_recipe must be a dict (train_expert's arguments), got "
                            f"{type(self.expert_recipe).__name__}")
        if self.expert_return is not None:
            object.__setattr__(self, "expert_return",
                               _finite(self.expert_return, f"{where}: expert_return must be a finite number or None"))
        if not isinstance(self.hidden, dict):
            raise TypeError(f"{where}: hidden must be a dict of names to dims, got {type(self.hidden).__name__}")
        hidden = {}
        for label, dims in self.hidden.items():
            if not isinstance(label, str) or not label:
                raise TypeError(f"{where}: hidden's names must be non-empty str, got {label!r}")
            if isinstance(dims, (str, bytes)) or not hasattr(dims, "__iter__"):
                raise TypeError(f"{where}: hidden setting {label!r} must be a sequence of integers, got {dims!r}")
            dims = tuple(dims)
            if any(isinstance(d, (bool, np.bool_)) or not isinstance(d, (int, np.integer)) for d in dims):
                raise TypeError(f"{where}: hidden setting {label!r} must hold integers, got {dims!r}")
            dims = tuple(int(d) for d in dims)
            if len(set(dims)) != len(dims):
                raise ValueError(f"{where}: hidden setting {label!r} repeats a dim: {dims}")
            if not dims or any(not 0 <= d < p for d in dims):
                raise ValueError(f"{where}: hidden setting {label!r} has dims {dims} outside [0, {p})")
            if len(dims) == p:
                raise ValueError(f"{where}: hidden setting {label!r} hides every observation dim")
            hidden[label] = dims
        object.__setattr__(self, "hidden", hidden)
        if self.reference_returns is not None:
            ref = self.reference_returns
            msg = f"{where}: reference_returns must be (random, expert) with random < expert, or None; got {ref!r}"
            if isinstance(ref, (str, bytes)) or not hasattr(ref, "__len__") or len(ref) != 2:
                raise ValueError(msg)
            lo, hi = (_finite(r, msg) for r in ref)
            if not lo < hi:
                raise ValueError(msg)
            object.__setattr__(self, "reference_returns", (lo, hi))

    @property
    def obs_dim(self) -> int:
        return len(self.obs_names)

    def dims_label(self, dims: tuple[int, ...]) -> str:
        """A reader's name for a hidden-dims setting: the named setting if there is one, else the dims' names."""
        dims = self._dims(dims, "dims")
        for label, d in self.hidden.items():
            if d == dims:
                return label
        if not dims:
            return "nothing hidden"
        return " + ".join(self.obs_names[d] for d in dims) + " hidden"

    def _dims(self, dims: Any, name: str) -> tuple[int, ...]:
        """``dims`` as a tuple of observation indices of this task (a ``ValueError`` naming ``name`` if out of
        range)."""
        return check_columns(dims, name, self.obs_dim, allow_empty=True, what=f"observation dims of {self.name}")

    def velocity_of(self, dim: int) -> int | None:
        """The observed column holding the velocity of position ``dim``, or None.

        MuJoCo's locomotion observations list the positions (without the x position) and then the velocities of
        all joints, x velocity first, so position ``positions[i]`` has velocity ``velocities[i + 1]``.
        """
        (dim,) = self._dims((check_int(dim, "dim"),), "dim")
        if dim not in self.positions or len(self.velocities) != len(self.positions) + 1:
            return None
        return self.velocities[self.positions.index(dim) + 1]

    def normalized_score(self, ret: Any) -> Any:
        """D4RL-normalized score ``100 (ret - random) / (expert - random)`` (needs ``reference_returns``).

        ``ret`` is a number or an array of numbers (a list is made an array); a NaN return (a missing run) gives a
        NaN score. Anything else is a ``TypeError``.

        Examples
        --------
        >>> from deconf.il.tasks import get_task
        >>> hopper = get_task("hopper")
        >>> lo, hi = hopper.reference_returns
        >>> hopper.normalized_score(lo), hopper.normalized_score(hi)
        (0.0, 100.0)
        """
        if self.reference_returns is None:
            raise ValueError(f"task {self.name!r} has no reference returns for normalized scores")
        arr = np.asarray(ret) if not isinstance(ret, (str, bytes)) else np.asarray(object())
        if arr.dtype.kind not in "fiu":
            raise TypeError(f"ret must be a number or an array of numbers (returns); got {type(ret).__name__}")
        lo, hi = self.reference_returns
        ret = arr if isinstance(ret, (list, tuple)) else ret
        return 100.0 * (ret - lo) / (hi - lo)


def _finite(value: Any, message: str, *, positive: bool = False) -> float:
    """``value`` as a float: a ``TypeError`` with ``message`` if it is not a real number, a ``ValueError`` if it is
    not finite (or, with ``positive``, not > 0)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(message)
    v = float(value)
    if not math.isfinite(v) or (positive and v <= 0):
        raise ValueError(message)
    return v


def _names(prefix: tuple[str, ...], joints: tuple[str, ...]) -> tuple[str, ...]:
    """MuJoCo locomotion observation names: rootz, rooty, the joints' angles, then every velocity."""
    pos = ("rootz", "rooty", *joints)
    vel = ("vx", "vz", "v_rooty", *(f"v_{j}" for j in joints))
    return (*prefix, *pos, *vel)


def _locomotion(name: str, env_id: str, joints: tuple[str, ...], action_dim: int, dt: float, **kw: Any) -> Task:
    npos = 2 + len(joints)
    return Task(name, env_id, _names((), joints), tuple(range(npos)), tuple(range(npos, 2 * npos + 1)), action_dim,
                dt=dt, **kw)


#: the bundled tasks, by name
TASKS: dict[str, Task] = {}


def register_task(task: Task, *, overwrite: bool = False) -> Task:
    """Add a task to :data:`TASKS` (e.g. your own robot); its name and gymnasium id must be new unless ``overwrite``.

    Examples
    --------
    >>> from deconf.il.tasks import TASKS, Task, get_task, register_task
    >>> task = register_task(Task("pendulum", "InvertedPendulum-v5", ("x", "theta", "v_x", "v_theta"), (0, 1),
    ...                           (2, 3), 1, dt=0.04))
    >>> get_task("InvertedPendulum-v5") is task
    True
    >>> register_task(task)
    Traceback (most recent call last):
        ...
    ValueError: a task named 'pendulum' (InvertedPendulum-v5) is already registered; pass overwrite=True
    >>> del TASKS["pendulum"]  # leave the registry as it was
    """
    if not isinstance(task, Task):
        raise TypeError(f"task must be a Task, got {type(task).__name__}")
    if not check_flag(overwrite, "overwrite"):
        for t in TASKS.values():
            if t.name == task.name or t.env_id == task.env_id:
                raise ValueError(f"a task named {t.name!r} ({t.env_id}) is already registered; pass overwrite=True")
    TASKS[task.name] = task
    return task


def get_task(task: str | Task) -> Task:
    """The task named ``task`` (its name or gymnasium id, any case); a :class:`Task` is returned as is."""
    if isinstance(task, Task):
        return task
    if not isinstance(task, str):
        raise TypeError(f"task must be a task name or a Task, got {type(task).__name__}")
    key = task.strip().lower()
    for t in TASKS.values():
        if key in (t.name, t.env_id.lower()):
            return t
    raise ValueError(f"unknown task {task!r}; choose from {sorted(TASKS)} (or register_task your own)")


register_task(_locomotion(
    "hopper", "Hopper-v5", ("thigh", "leg", "foot"), 3, 0.008,
    expert_path=ASSETS / "hopper_sac_actor.safetensors",
    expert_recipe={"algo": "sac", "steps": 160_000, "seed": 0}, expert_return=3380.0,
    hidden={"torso angle hidden": (1,), "thigh angle hidden": (2,), "thigh and leg angles hidden": (2, 3),
            "velocities hidden": tuple(range(5, 11))},
    reference_returns=(-20.272305, 3234.3),
))
register_task(_locomotion(
    "walker2d", "Walker2d-v5", ("thigh", "leg", "foot", "thigh_left", "leg_left", "foot_left"), 6, 0.008,
    expert_path=ASSETS / "walker2d_tqc_actor.safetensors",  # 480k of the recipe's steps, target met (results/experts)
    expert_recipe={"algo": "tqc", "steps": 1_000_000, "seed": 0}, expert_return=4069.9,
    hidden={"torso angle hidden": (1,), "thigh angle hidden": (2,), "velocities hidden": tuple(range(8, 17))},
    reference_returns=(1.629008, 4592.3),
))
register_task(_locomotion(
    "halfcheetah", "HalfCheetah-v5", ("bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot"), 6, 0.05,
    expert_path=ASSETS / "halfcheetah_tqc_actor.safetensors",  # the best at 190k of the recipe's steps (results/experts)
    expert_recipe={"algo": "tqc", "steps": 1_000_000, "seed": 0}, expert_return=7319.5,
    hidden={"torso angle hidden": (1,), "back thigh angle hidden": (2,), "velocities hidden": tuple(range(8, 17))},
    reference_returns=(-280.178953, 12135.0),
))
