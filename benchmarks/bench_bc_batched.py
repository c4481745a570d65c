"""Robust BC ensembles: a 3-member fit (members stacked into one batched network where that is exact, the default)
against one member's fit and against the same 3 members trained one by one, all in this process, on Hopper-v5
demonstration inputs. One thread; CPU seconds (process time) and wall seconds, interleaved repeats, medians."""

from __future__ import annotations

import statistics
import time

import torch


def run() -> dict:
    from deconf.il.bc import batched_is_exact, train_bc
    from deconf.il.demonstrations import generate_demonstrations
    from deconf.il.expert import load_expert

    torch.set_num_threads(1)
    demos = generate_demonstrations(load_expert(), 5, seed=0, progress=False)
    x, y = demos.inputs((2,), prev_action=True), demos.actions
    kw = {"epochs": 3, "robust": True, "seed": 0, "progress": False}
    fits = {"one_member": lambda: train_bc(x, y, members=1, **kw),
            "three_batched": lambda: train_bc(x, y, **kw),
            "three_one_by_one": lambda: train_bc(x, y, batched=False, **kw)}
    policies = {k: f() for k, f in fits.items()}  # warm-up, and the fits compared below
    a, b = policies["three_batched"].state_dict(), policies["three_one_by_one"].state_dict()
    identical = all(torch.equal(a[k], b[k]) for k in a)
    exact = batched_is_exact(policies["three_batched"], [256, len(x) % 256], "adamw", 1e-3, 1e-4)
    cpu: dict[str, list[float]] = {k: [] for k in fits}
    wall: dict[str, list[float]] = {k: [] for k in fits}
    for _ in range(3):
        for k, f in fits.items():
            c0, t0 = time.process_time(), time.perf_counter()
            f()
            cpu[k].append(time.process_time() - c0)
            wall[k].append(time.perf_counter() - t0)
    c = {k: statistics.median(v) for k, v in cpu.items()}
    w = {k: statistics.median(v) for k, v in wall.items()}
    return {
        "bc_ensemble3_vs_one_member": {
            "ratio": c["three_batched"] / c["one_member"], "target": 1.5, "better": "lower",
            "detail": {"cpu_seconds": c, "wall_seconds": w,
                       "one_by_one_ratio": c["three_one_by_one"] / c["one_member"],
                       "batched_used": exact, "batched_equals_one_by_one_bit_for_bit": identical,
                       "n": len(x), "epochs": kw["epochs"], "batch_size": 256, "hidden": [256, 256],
                       "note": "the matrix products are most of a member's step and are the same per member "
                               "batched or not, so about 2x is the floor of this ratio on a CPU"},
        },
    }
