"""The copycat benchmark's data: positions-only observations and the first 30,000 expert transitions.

The field's benchmark for behavioral cloning from observation histories (Wen et al. 2020; Seo et al. 2023, whose
protocol we follow) hides the velocities of a MuJoCo robot, trains on the first 30,000 transitions of expert data
with histories of W = 2 and 4 frames, and scores the return (20 evaluation episodes per training seed) as a
percentage of the expert's and D4RL-normalized (:meth:`deconf.il.tasks.Task.normalized_score`).

:func:`positions_only` gives the kept observation columns per robot, :func:`first_transitions` cuts the
demonstrations; :class:`~deconf.il.history_bc.History` turns both into policy inputs.

>>> from deconf.il.benchmark import positions_only
>>> positions_only("hopper")
(0, 1, 2, 3, 4)
>>> positions_only("halfcheetah")
(0, 1, 2, 3, 8, 9, 10, 11, 12)
>>> positions_only("halfcheetah", "positions")
(0, 1, 2, 3, 4, 5, 6, 7)

References
----------
Seo, Hwang, Yang & Kim 2023, "Regularized Behavior Cloning for Blocking the Leakage of Past Action Information",
NeurIPS (code: github.com/KAIST-AILab/palr, ``envs/pomujoco.py`` and ``core/preprocess.py``).
Wen, Lin, Darrell, Jayaraman & Gao 2020, "Fighting Copycat Agents in Behavioral Cloning from Observation
Histories", NeurIPS.
Fu, Kumar, Nachum, Tucker & Levine 2020, "D4RL: Datasets for Deep Data-Driven Reinforcement Learning".
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from deconf.il.tasks import Task, get_task
from deconf.il.validation import check_array, check_choice, check_int, check_number

#: the benchmark's training-set size (PALR's ``train_data_num``)
TRANSITIONS = 30_000
#: the history lengths of the benchmark
WINDOWS = (2, 4)
#: PALR's positions-only observation columns (``envs/pomujoco.py``): Hopper and Walker2d keep their positions;
#: HalfCheetah keeps rootz, rooty, bthigh, bshin and then five *velocities* (vx, vz, v_rooty, v_bthigh, v_bshin),
#: not its other four joint angles (the selection of the authors' code, kept for comparability)
PALR_COLUMNS = {"hopper": (0, 1, 2, 3, 4), "walker2d": (0, 1, 2, 3, 4, 5, 6, 7),
                "halfcheetah": (0, 1, 2, 3, 8, 9, 10, 11, 12)}
SELECTIONS = ("palr", "positions")


def positions_only(task: str | Task, selection: str = "palr") -> tuple[int, ...]:
    """The observation columns the learner keeps in the positions-only benchmark.

    Parameters
    ----------
    task : str or Task
        A task name or gymnasium id (``"hopper"``, ``"Walker2d-v5"``) or a :class:`~deconf.il.tasks.Task`.
    selection : {"palr", "positions"}
        ``"palr"``: the columns of PALR's code (:data:`PALR_COLUMNS`; HalfCheetah ``obs[0:4] + obs[8:13]``);
        ``"positions"``: the task's position columns (:attr:`Task.positions`; HalfCheetah ``obs[0:8]``, the clean
        positions-only variant). Tasks outside :data:`PALR_COLUMNS` (a user's robot) have ``"positions"`` only.

    Returns
    -------
    tuple of int
        0-based column indices in increasing order (for :class:`~deconf.il.history_bc.History`).

    Raises
    ------
    ValueError
        For an unknown task or selection, or ``"palr"`` on a task PALR's code does not cover.
    """
    check_choice(selection, "selection", SELECTIONS)
    t = get_task(task)
    if selection == "positions":
        if not t.positions:
            raise ValueError(f"task {t.name!r} names no position columns (Task.positions is empty)")
        return tuple(sorted(t.positions))
    if t.name not in PALR_COLUMNS:
        raise ValueError(f"selection='palr' covers {sorted(PALR_COLUMNS)}; task {t.name!r} has selection="
                         "'positions' only")
    return PALR_COLUMNS[t.name]


def first_transitions(demos: Any, n: int = TRANSITIONS) -> Any:
    """The first ``n`` transitions of the demonstrations, episodes in order (the last one cut where ``n`` ends).

    PALR's ``data_select_num_transitions`` takes the first ``n`` rows of the expert dataset the same way, so the
    last episode may be partial; its rows keep their episode, and a history never reaches past an episode start.

    Parameters
    ----------
    demos : Demonstrations
        Expert episodes (:func:`~deconf.il.demonstrations.generate_demonstrations`), N >= n rows.
    n : int
        Number of transitions (default 30,000).

    Returns
    -------
    Demonstrations
        ``n`` rows; ``episode_seeds`` of the episodes it touches only.

    Raises
    ------
    TypeError
        If ``demos`` is not :class:`~deconf.il.demonstrations.Demonstrations` or ``n`` is not an integer.
    ValueError
        If ``n < 1`` or the demonstrations hold fewer than ``n`` transitions (generate more episodes), or the
        cut leaves a last episode of a single row (a history needs two; take one transition fewer or more).
    """
    from deconf.il.demonstrations import Demonstrations

    if not isinstance(demos, Demonstrations):
        raise TypeError(f"demos must be Demonstrations; got {type(demos).__name__}")
    n = check_int(n, "n", minimum=1)
    if len(demos) < n:
        raise ValueError(f"n={n} transitions asked, but the demonstrations hold {len(demos)} in {demos.n_episodes} "
                         "episodes; generate more episodes")
    ids = demos.episode_ids[:n]
    if n < len(demos) and n >= 2 and ids[-1] != ids[-2] and demos.episode_ids[n] == ids[-1]:
        raise ValueError(f"n={n} cuts the last episode after its first row; take n={n - 1} or n={n + 1}")
    kept = int(ids.max()) + 1
    if not np.array_equal(np.unique(ids), np.arange(kept)):
        raise ValueError("demos.episode_ids must number the episodes 0, 1, ... in row order")
    return replace(demos, observations=demos.observations[:n], actions=demos.actions[:n], rewards=demos.rewards[:n],
                   episode_ids=ids, episode_seeds=demos.episode_seeds[:kept])


def scores(returns: Any, task: str | Task, expert_return: float | None = None) -> dict[str, float]:
    """Mean return as a percentage of the expert's and D4RL-normalized.

    Parameters
    ----------
    returns : array-like of shape (n,)
        Evaluation returns (e.g. all episodes of all training seeds).
    task : str or Task
        Gives the D4RL reference returns (:attr:`Task.reference_returns`) and, by default, the expert's return.
    expert_return : float, optional
        The expert's mean return on the same evaluation protocol (default :attr:`Task.expert_return`).

    Returns
    -------
    dict
        ``{"return": mean, "percent_of_expert": 100 mean / expert, "d4rl_normalized": ...}``.
    """
    r = check_array(returns, "returns", ndim=1)
    t = get_task(task)
    expert = t.expert_return if expert_return is None else check_number(expert_return, "expert_return")
    if expert is None or expert == 0:
        raise ValueError(f"expert_return is needed (task {t.name!r} records none, or it is 0)")
    mean = float(np.mean(r))
    return {"return": mean, "percent_of_expert": 100.0 * mean / float(expert),
            "d4rl_normalized": float(t.normalized_score(mean))}
