"""The demonstration cache under concurrent writers: processes that generate the same dataset at once (two sweep
workers, two xdist workers) all get it whole, and no staging folder is left behind."""

from __future__ import annotations

import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor

import numpy as np


def _constant(obs: np.ndarray) -> np.ndarray:
    return np.full(3, 0.1)


def _generate(root: str) -> tuple[int, float]:
    from deconf.il.demonstrations import generate_demonstrations

    d = generate_demonstrations(_constant, 3, seed=0, root=root, progress=False, max_episode_steps=20)
    return len(d), float(d.observations.sum())


def test_concurrent_generations_of_one_dataset_agree(tmp_path):
    with ProcessPoolExecutor(3, mp_context=mp.get_context("spawn")) as pool:
        got = list(pool.map(_generate, [str(tmp_path)] * 3))
    assert len(set(got)) == 1 and got[0][0] == 60, got
    assert not list(tmp_path.glob(".staging-*"))
    assert got[0] == _generate(str(tmp_path))  # the cached copy loads as generated
