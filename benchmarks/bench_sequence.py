"""Online filtering inside a vector-env rollout: a sequence model's filter against no substitution at all.

Both rollouts step the same 8 Hopper-v5 sub-envs with the same BC policy (trained without z) from the same seeds,
so they run the same episodes with the same actions; the one with z also runs
:class:`~deconf.il.envs.VectorSubstituteObservation` (one ``OnlineFilter.step`` per vector step and the appended
columns), which the policy does not read. The ratio is therefore the filter's cost per rollout step and nothing
else (an earlier version compared two different policies, whose episode lengths differed).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))


def run() -> dict:
    import deconf
    from deconf.il.bc import train_bc
    from deconf.il.demonstrations import generate_demonstrations
    from deconf.il.envs import append_z, make_env
    from deconf.il.evaluate import evaluate
    from deconf.il.expert import load_expert

    torch.set_num_threads(1)
    demos = generate_demonstrations(load_expert(), 5, seed=0, progress=False)
    drop = (2,)
    x = demos.states(drop)
    subs = {
        "lgssm": deconf.substitute(x, "lgssm", 8, episode_starts=demos.episode_starts, check=False, seed=0),
        "dmm": deconf.substitute(x, "dmm", 8, episode_starts=demos.episode_starts, check=False, seed=0,
                                 max_steps=100, progress=False),
    }
    inputs = demos.inputs(drop, prev_action=True)
    q = inputs.shape[1]
    plain = train_bc(inputs, demos.actions, epochs=5, seed=0, progress=False)

    def act(obs: np.ndarray) -> np.ndarray:  # the same policy in both arms; it reads the first q columns only
        return plain.predict(obs[:, :q])

    lengths: dict[str, np.ndarray] = {}

    def rollout(name: str) -> float:
        t0 = time.perf_counter()
        res = evaluate(act, lambda: make_env(drop_dims=drop, prev_action=True), 16, seed=10_000, num_envs=8,
                       wrap_vector=append_z(subs.get(name), range(x.shape[1])))
        lengths[name] = res.lengths
        return float(res.lengths.sum()) / (time.perf_counter() - t0)

    rates: dict[str, list[float]] = {"none": [], **{n: [] for n in subs}}
    for _ in range(5):  # interleaved repeats
        for name in rates:
            rates[name].append(rollout(name))
    med = {k: float(np.median(v)) for k, v in rates.items()}
    for name in subs:  # same policy, same seeds: the episodes must be the same ones
        if not np.array_equal(lengths[name], lengths["none"]):
            raise RuntimeError(f"the {name} arm ran different episodes: {lengths[name]} vs {lengths['none']}")
    return {
        f"online_filter_{name}_rollout_overhead": {
            "ratio": med["none"] / med[name], "target": 1.1, "better": "lower",
            "detail": {"steps_per_s_without_z": med["none"], "steps_per_s_with_filter": med[name], "num_envs": 8,
                       "episodes": 16, "latent_dim": 8, "policy": "the same BC (without z) in both arms",
                       "pipeline": "SyncVectorEnv(8) Hopper-v5, 3rd dim dropped, previous action; "
                                   f"VectorSubstituteObservation with the {name} online filter"},
        }
        for name in subs
    }
