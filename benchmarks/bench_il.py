"""IL throughput: policy rollouts against raw Hopper-v5 random-action steps; BC training against a plain loop;
expert query (rollouts whose every visited state the expert labels) against the same rollouts unlabeled."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from timing import compare  # noqa: E402


def _raw_steps_per_s(n_steps: int = 20_000) -> float:
    import gymnasium as gym

    env = gym.make("Hopper-v5")
    env.reset(seed=0)
    env.action_space.seed(0)
    t0 = time.perf_counter()
    for _ in range(n_steps):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            env.reset()
    return n_steps / (time.perf_counter() - t0)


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
    sub = deconf.substitute(demos.states(drop), "ppca", 1, check=False)
    inputs = demos.inputs(drop, prev_action=True, substitution=sub)
    policy = train_bc(inputs, demos.actions, epochs=20, seed=0, progress=False)
    policy_plain = train_bc(demos.inputs(drop, prev_action=True), demos.actions, epochs=20, seed=0, progress=False)

    def rollout(substitution):
        res = evaluate(policy if substitution is not None else policy_plain,
                       lambda: make_env(drop_dims=drop, prev_action=True), 16, seed=10_000,
                       wrap_vector=append_z(substitution, range(10)))
        return int(res.lengths.sum())

    raw, ours, ours_plain = [], [], []
    for _ in range(3):  # interleaved
        raw.append(_raw_steps_per_s())
        t0 = time.perf_counter()
        steps = rollout(sub)
        ours.append(steps / (time.perf_counter() - t0))
        t0 = time.perf_counter()
        steps_p = rollout(None)
        ours_plain.append(steps_p / (time.perf_counter() - t0))
    raw_m, ours_m, plain_m = float(np.median(raw)), float(np.median(ours)), float(np.median(ours_plain))

    # BC training: our train_bc against a bare torch loop of the same MLP, batch size and optimizer
    x = torch.as_tensor(inputs, dtype=torch.float32)
    y = torch.as_tensor(demos.actions, dtype=torch.float32)
    epochs, bs = 3, 256

    def bare():
        torch.manual_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 256),
                                  torch.nn.ReLU(), torch.nn.Linear(256, y.shape[1]))
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        xs = (x - x.mean(0)) / (x.std(0) + 1e-6)
        for _ in range(epochs):
            perm = torch.randperm(len(xs))
            for i in range(0, len(xs), bs):
                idx = perm[i:i + bs]
                loss = ((net(xs[idx]) - y[idx]) ** 2).mean()
                opt.zero_grad()
                loss.backward()
                opt.step()

    def ours_bc():
        train_bc(inputs, demos.actions, epochs=epochs, batch_size=bs, seed=0, progress=False)

    t = compare({"bare": bare, "ours": ours_bc}, repeats=3)

    # expert query: the same 8 parallel episodes with and without one batched expert forward per step
    from deconf.il.expert_labels import collect_expert_labels

    expert = load_expert()
    env_fn = lambda: make_env(drop_dims=drop, prev_action=True, max_episode_steps=300)  # noqa: E731
    lab_steps: list[int] = []

    def labeled():
        lab_steps.append(collect_expert_labels(policy_plain, env_fn, expert, 8, seed=10_000).expert_queries)

    def unlabeled():
        evaluate(policy_plain, env_fn, 8, seed=10_000, num_envs=8)

    tq = compare({"labeled": labeled, "unlabeled": unlabeled}, repeats=3)
    samples = epochs * len(x)
    return {
        "il_rollout_vs_raw_hopper": {
            "ratio": ours_m / raw_m, "target": 0.8, "better": "higher",
            "detail": {"raw_random_steps_per_s": raw_m, "policy_steps_per_s_with_ppca_z": ours_m,
                       "policy_steps_per_s_without_z": plain_m, "num_envs": 8, "episodes": 16,
                       "pipeline": "LeanVectorEnv(8) of Hopper-v5 + DropObservationDims + PreviousAction + "
                                   "VectorSubstituteObservation(PPCA k=1); batched BC inference under inference_mode"},
        },
        "il_expert_query_vs_rollout": {
            "ratio": tq["unlabeled"] / tq["labeled"], "target": 0.8, "better": "higher",
            "detail": {"expert_labels_per_s": lab_steps[-1] / tq["labeled"], "labels_per_run": lab_steps[-1],
                       "pipeline": "collect_expert_labels: 8 parallel Hopper-v5 episodes (<= 300 steps), true state "
                                   "from each sub-env, one batched expert forward per step"},
        },
        "bc_train_vs_bare_torch_loop": {
            "ratio": t["ours"] / t["bare"], "target": 1.2, "better": "lower",
            "detail": {"samples_per_s": samples / t["ours"], "bare_samples_per_s": samples / t["bare"],
                       "n": len(x), "epochs": epochs, "batch_size": bs, "hidden": [256, 256]},
        },
    }
