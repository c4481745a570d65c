"""Online filtering inside a vector-env rollout: a sequence model's filter against no substitution at all.

Both rollouts step the same 8 Hopper-v5 sub-envs with batched BC inference for the same episodes; the one with
z runs :class:`~deconf.il.envs.VectorSubstituteObservation` and one ``OnlineFilter.step`` per vector step.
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
    plain = train_bc(demos.inputs(drop, prev_action=True), demos.actions, epochs=5, seed=0, progress=False)
    policies = {name: train_bc(demos.inputs(drop, prev_action=True, substitution=s), demos.actions, epochs=5,
                               seed=0, progress=False) for name, s in subs.items()}

    def rollout(name: str | None) -> float:
        t0 = time.perf_counter()
        res = evaluate(plain if name is None else policies[name], lambda: make_env(drop_dims=drop, prev_action=True),
                       16, seed=10_000, num_envs=8, wrap_vector=append_z(None if name is None else subs[name], range(x.shape[1])))
        return float(res.lengths.sum()) / (time.perf_counter() - t0)

    rates: dict[str, list[float]] = {"none": [], **{n: [] for n in subs}}
    for _ in range(3):  # interleaved repeats
        for name in rates:
            rates[name].append(rollout(None if name == "none" else name))
    med = {k: float(np.median(v)) for k, v in rates.items()}
    return {
        f"online_filter_{name}_rollout_overhead": {
            "ratio": med["none"] / med[name], "target": 1.1, "better": "lower",
            "detail": {"steps_per_s_without_z": med["none"], "steps_per_s_with_filter": med[name], "num_envs": 8,
                       "episodes": 16, "latent_dim": 8,
                       "pipeline": "SyncVectorEnv(8) Hopper-v5, 3rd dim dropped, previous action; "
                                   f"VectorSubstituteObservation with the {name} online filter"},
        }
        for name in subs
    }
