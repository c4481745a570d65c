"""Shared test settings (one torch thread: the suite runs beside other jobs on 2 cores; Pyro validation on) and the
fixtures several modules use."""

from __future__ import annotations

import os

import pyro
import pytest
import torch

os.environ.setdefault("RAY_AUTH_MODE", "disabled")
os.environ.setdefault("DECONF_SMOKE", "1")


#: the slowest files first (total seconds per file, measured with --junitxml), so that ``make test``'s
#: ``--dist loadfile --no-loadscope-reorder`` hands them out before the quick ones (longest-first scheduling): by
#: default xdist orders files by their number of tests, which left a few long files to run alone at the end
SLOWEST_FIRST = (
    "test_experiment_runs", "test_experiment", "test_sequence_hopper", "test_il_interventions",
    "test_il_sequence_cells", "test_hardening", "test_docs", "test_cli_il", "test_models_svi", "test_effects",
    "test_models_contract", "test_copycat_baselines", "test_dmm", "test_notebooks", "test_lgssm", "test_dmm_controls",
    "test_sequence_api", "test_lgssm_controls", "test_package", "test_il_copycat", "test_checks", "test_doctests",
    "test_positions_benchmark", "test_lgssm_inputs",
)


def pytest_collection_modifyitems(config, items):
    """Run :data:`SLOWEST_FIRST`'s files first, in that order (the sort is stable: order within a file is kept)."""
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.stem, len(rank)))


@pytest.fixture(autouse=True, scope="session")
def _one_thread_and_validation():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    pyro.enable_validation(True)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def copycat_demos(tmp_path_factory):
    """20 copycat demonstrations (reset seeds 0..19), generated once per module into a temporary Minari root."""
    from deconf.il.copycat import ENV_ID, CopycatExpert
    from deconf.il.demonstrations import generate_demonstrations

    return generate_demonstrations(CopycatExpert(), 20, seed=0, env_id=ENV_ID, dataset_id="test/copycat-v0",
                                   root=tmp_path_factory.mktemp("minari"), progress=False)  # fmt: skip


@pytest.fixture(scope="module")
def hopper_actor():
    """The bundled Hopper expert, or (without its weights) a seeded stand-in: the plumbing tests need a
    deterministic policy only."""
    from deconf.il.expert import EXPERT_PATH, ExpertActor, load_expert

    if EXPERT_PATH.exists():
        return load_expert()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return ExpertActor(11, 3).eval()


@pytest.fixture
def bc_fits(monkeypatch):
    """A list that gets one entry per BC fit trained through :func:`deconf.il.paper.cell.shared_bc` (a memo or store
    hit adds none); the memos are cleared before and after, as a fresh process would start."""
    from deconf.il.paper import cell as cellmod

    fits: list[int] = []
    orig = cellmod.train_bc
    monkeypatch.setattr(cellmod, "train_bc", lambda *a, **k: fits.append(1) or orig(*a, **k))
    for memo in (cellmod._BC_MEMO, cellmod._EVAL_MEMO, cellmod._MODE_CACHES):
        memo.clear()
    yield fits
    for memo in (cellmod._BC_MEMO, cellmod._EVAL_MEMO, cellmod._MODE_CACHES):
        memo.clear()


class Pendulum:
    """InvertedPendulum-v5 with its velocities (obs 2, 3) hidden and a PD expert on the full state: the cheap
    robot of the tests that check a controls model's online filter inside the env wrappers."""

    env_id, hide = "InvertedPendulum-v5", (2, 3)

    @staticmethod
    def expert(obs):
        import numpy as np

        obs = np.atleast_2d(obs)
        return np.clip(obs[:, :1] + 10 * obs[:, 1:2] + obs[:, 2:3] + 2 * obs[:, 3:4], -3, 3)

    def demos(self, n, root, dataset_id, max_episode_steps):
        from deconf.il.demonstrations import generate_demonstrations

        return generate_demonstrations(self.expert, n, seed=0, env_id=self.env_id, dataset_id=dataset_id, root=root,
                                       max_episode_steps=max_episode_steps, progress=False)

    def replay(self, sub, steps, seed=5):
        """z seen online through :class:`~deconf.il.envs.SubstituteObservation` over ``steps`` steps of the expert
        (acting on a full-state twin of the same episode), and ``sub.transform`` of the same positions with the
        actions taken as controls: (steps, k) each, plus the wrapped env."""
        import numpy as np

        from deconf.il.envs import SubstituteObservation, make_env

        env = SubstituteObservation(make_env(self.env_id, drop_dims=self.hide), sub)
        full = make_env(self.env_id)
        obs, _ = env.reset(seed=seed)
        state, _ = full.reset(seed=seed)
        rows, zs, acts = [], [], []
        for _ in range(steps):
            rows.append(obs[:2])
            zs.append(obs[2:])
            a = self.expert(state)[0].astype(np.float32)
            acts.append(a)
            obs, *_ = env.step(a)
            state, *_ = full.step(a)
        offline = sub.transform(np.array(rows, dtype=np.float64), controls=np.array(acts, dtype=np.float64))
        return np.array(zs), offline, env


@pytest.fixture
def pendulum():
    return Pendulum()
