"""LinearGaussianSSM: the Kalman filter over 10^6 rows against a bare torch loop of the same recursion, EM, and
the held-out check with missing entries against the route it replaced.

The floor is what any implementation must do: the covariance recursion once per time step (it does not depend
on the data when nothing is missing) and the batched mean recursion, on data already laid out time-major.
Ours adds input validation, the row <-> (time, episode) layout and returns numpy.

The held-out check refits the model on the observed entries. The check as a user runs it now (the default,
``mask_design="aligned"``: one held-out pattern per time index, shared by the episodes, so the covariances are
computed once per time step, ``kalman._PatternSchedule``) is timed against the check as it was before (an
i.i.d. mask, every row with its own covariances, through the step-at-a-time information form,
``kalman._REFERENCE = True``), in the same process, on the study's shape (25 episodes of 1000 steps, k = 16,
20% of the entries held out). The exactness of the shared route is measured on the same aligned mask against
the reference (one EM iteration and the held-out density: ``max_rel_diff_vs_reference``).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from timing import compare  # noqa: E402

from deconf.checks import predictive_check  # noqa: E402
from deconf.models import LinearGaussianSSM, kalman  # noqa: E402


def _random_ssm(k: int, p: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(k, k))
    a = 0.95 * a / np.abs(np.linalg.eigvals(a)).max()
    lq = rng.normal(size=(k, k))
    return dict(A=a, C=rng.normal(size=(p, k)), d=rng.normal(size=p), r=rng.uniform(0.2, 1.0, p),
                Q=lq @ lq.T / k + 0.1 * np.eye(k), m0=np.zeros(k), V0=np.eye(k))  # fmt: skip


def _simulate(prm: dict[str, np.ndarray], episodes: int, steps: int, seed: int) -> np.ndarray:
    """(episodes * steps, p) rows, episodes stacked, simulated batched over episodes."""
    rng = np.random.default_rng(seed)
    k, p = prm["C"].shape[1], prm["C"].shape[0]
    lq = np.linalg.cholesky(prm["Q"])
    z = rng.normal(size=(episodes, k))
    x = np.empty((episodes, steps, p))
    for t in range(steps):
        if t:
            z = z @ prm["A"].T + rng.normal(size=(episodes, k)) @ lq.T
        x[:, t] = z @ prm["C"].T + prm["d"] + np.sqrt(prm["r"]) * rng.normal(size=(episodes, p))
    return x.reshape(-1, p)


def _model(prm: dict[str, np.ndarray]) -> LinearGaussianSSM:
    import json

    k, p = prm["C"].shape[1], prm["C"].shape[0]
    t = {n + "_": torch.as_tensor(v) for n, v in prm.items()}
    t.update(loglik_=torch.zeros(1, dtype=torch.float64), n_iter_=torch.ones(1, dtype=torch.int64))
    return LinearGaussianSSM.from_state(t, {"params": json.dumps({"latent_dim": k}), "n_features": str(p)})


def _bare_filter(x_tm: torch.Tensor, prm: dict[str, torch.Tensor]) -> torch.Tensor:
    """Textbook Kalman filter, batched over episodes: x (T, B, p) -> filtered means (T, B, k)."""
    a, c, d, r, q, m0, v0 = (prm[n] for n in ("A", "C", "d", "r", "Q", "m0", "V0"))
    t_max, nb, _ = x_tm.shape
    out = torch.empty((t_max, nb, a.shape[0]), dtype=x_tm.dtype)
    rmat = torch.diag(r)
    m, v = m0.expand(nb, -1), v0
    for t in range(t_max):
        if t:
            m, v = m @ a.T, a @ v @ a.T + q
        s = c @ v @ c.T + rmat
        gain = torch.linalg.solve(s, c @ v).T  # V C^T S^-1
        v = v - gain @ c @ v
        m = m + (x_tm[t] - d - m @ c.T) @ gain.T
        out[t] = m
    return out


def run() -> dict:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # per-step products of (B, k) by (k, k): threads only add overhead and noise
    try:
        return _run()
    finally:
        torch.set_num_threads(threads)


def _run() -> dict:
    results = {}
    # (1) filtered means of 10^6 rows: 1000 episodes x 1000 steps, p = 10
    episodes, steps, p = 1000, 1000, 10
    starts = np.zeros(episodes * steps, dtype=bool)
    starts[::steps] = True
    for k in (4, 16):
        prm = _random_ssm(k, p, seed=k)
        x = _simulate(prm, episodes, steps, seed=1)
        model = _model(prm)
        x_tm = torch.from_numpy(x.reshape(episodes, steps, p).transpose(1, 0, 2).copy())
        prm_t = {n: torch.as_tensor(v) for n, v in prm.items()}
        ours = model.posterior_mean(x, episode_starts=starts)
        floor = _bare_filter(x_tm, prm_t).transpose(0, 1).reshape(-1, k).numpy()
        err = float(np.abs(ours - floor).max())

        def ours_fn():
            model._sched = type(model._sched)(model._theta)  # no cached covariances between repeats
            return model.posterior_mean(x, episode_starts=starts)

        def online_fn():
            model._sched = type(model._sched)(model._theta)
            f = model.filter(episodes)
            xs = x.reshape(episodes, steps, p)
            for t in range(steps):
                f.step(xs[:, t])

        tm = compare({"floor": lambda: _bare_filter(x_tm, prm_t), "ours": ours_fn, "online": online_fn}, repeats=5)
        detail = {"rows": episodes * steps, "episodes": episodes, "steps": steps, "p": p, "k": k,
                  "ours_s": tm["ours"], "floor_s": tm["floor"], "online_s": tm["online"],
                  "max_abs_diff_vs_floor": err, "torch_threads": torch.get_num_threads(),
                  "floor": "bare torch loop: shared covariance recursion + batched mean update, data time-major"}  # fmt: skip
        results[f"lgssm_filter_1e6_k{k}_vs_bare_loop"] = {
            "ratio": tm["ours"] / tm["floor"], "target": 1.5, "better": "lower", "detail": detail,
        }
        results[f"lgssm_online_filter_1e6_k{k}_vs_bare_loop"] = {
            "ratio": tm["online"] / tm["floor"], "target": 1.5, "better": "lower", "detail": detail,
        }
    # (2) EM: 25 episodes x 1000 steps, p = 10, k = 16 (data from a k = 6 model)
    prm = _random_ssm(6, p, seed=0)
    x = _simulate(prm, 25, 1000, seed=2)
    starts = np.zeros(len(x), dtype=bool)
    starts[::1000] = True
    t0 = time.perf_counter()
    fit = LinearGaussianSSM(16, progress=False).fit(x, episode_starts=starts)
    wall = time.perf_counter() - t0
    results["lgssm_em_25x1000_p10_k16_seconds"] = {
        "ratio": wall, "target": 60.0, "better": "lower",
        "detail": {"n_iter": fit.n_iter_, "max_iter": fit.max_iter, "tol": fit.tol, "s_per_iter": wall / fit.n_iter_,
                   "loglik_per_row": float(fit.loglik_[-1] / len(x)), "true_loglik_per_row": _model(prm).score(x, episode_starts=starts),
                   "torch_threads": torch.get_num_threads()},
    }  # fmt: skip
    results.update(_masked_check())
    return results


def _masked_check(episodes: int = 25, steps: int = 1000, p: int = 10, k: int = 16, iters: int = 5) -> dict:
    """The held-out check (refit on 80% of the entries, the draws, the exact held-out density) and one masked
    EM iteration: "new" is the default check now (time-aligned mask, shared covariances), "reference" the check
    before (i.i.d. mask, per-row covariances in the information form); EM runs a fixed ``iters`` iterations."""
    prm = _random_ssm(6, p, seed=0)
    x = _simulate(prm, episodes, steps, seed=2)
    starts = np.zeros(len(x), dtype=bool)
    starts[::steps] = True
    out: dict[str, dict] = {}

    def routed(fn, reference: bool):
        def run():
            kalman._REFERENCE = reference
            try:
                return fn()
            finally:
                kalman._REFERENCE = False
        return run

    def check(design: str | None = None):
        return lambda: predictive_check(LinearGaussianSSM(k, max_iter=iters, tol=0.0, progress=False), x,
                                        num_samples=20, seed=0, episode_starts=starts, mask_design=design)

    new = routed(check(), False)()
    assert new.mask_design == "aligned"
    tm = compare({"reference": routed(check("iid"), True), "new": routed(check(), False)}, repeats=3, warmup=0)
    out[f"lgssm_masked_check_{episodes}x{steps}_k{k}_speedup"] = {
        "ratio": tm["reference"] / tm["new"], "target": 5.0, "better": "higher",
        "detail": {"reference_s": tm["reference"], "new_s": tm["new"], "repeats": 3, "em_iterations": iters,
                   "num_samples": 20, "heldout_frac": 0.2, "torch_threads": torch.get_num_threads(),
                   "new": "predictive_check's default: time-aligned mask, covariances shared per time step",
                   "reference": "the check before: i.i.d. mask; kalman._REFERENCE: information form per row, "
                                "step at a time, (T, B, k, k) temporaries"},
    }  # fmt: skip
    # one EM iteration (filter, log-likelihood, smoother, M-step) on the check's masked rows: the aligned mask
    # through the shared route against the i.i.d. mask through the reference
    from deconf.checks import heldout_mask
    from deconf.models import lgssm

    model = new.model
    th = model._theta
    aligned = kalman._Batch(model._episodes(x, starts, ~new.mask))
    iid = kalman._Batch(model._episodes(x, starts, ~heldout_mask(x.shape, 0.2, seed=0)))
    assert aligned.shared is not None and iid.shared is None

    def em_step(b):
        def run():
            f = kalman._filter(th, b)
            ll = kalman._loglik(th, b, f)
            return b, f, ll, lgssm._m_step(th, b, f, kalman._smooth(th, b, f))
        return run

    tm = compare({"reference": routed(em_step(iid), True), "new": routed(em_step(aligned), False)}, repeats=3)
    # exactness of the shared route: the same aligned mask through the reference, and the exact held-out density
    (_, fn, lln, thn), (_, fr, llr, thr) = routed(em_step(aligned), False)(), routed(em_step(aligned), True)()

    def rel(a, b):
        return float((a - b).abs().max() / b.abs().max().clamp_min(1e-300))

    agree = {"mf": rel(fn.mf, fr.mf), "loglik": rel(lln, llr)}
    agree.update({f"m_step_{n}": rel(getattr(thn, n), getattr(thr, n)) for n in thn.names})
    dens = [routed(lambda: model.heldout_log_density(x, new.mask, episode_starts=starts), r)() for r in (False, True)]
    agree["heldout_log_density"] = float(np.abs(dens[0] - dens[1]).max() / np.abs(dens[1]).max())
    out[f"lgssm_masked_em_iteration_{episodes}x{steps}_k{k}_speedup"] = {
        "ratio": tm["reference"] / tm["new"], "target": 5.0, "better": "higher",
        "detail": {"reference_s": tm["reference"], "new_s": tm["new"], "torch_threads": torch.get_num_threads(),
                   "max_rel_diff_vs_reference": agree,
                   "new": "aligned mask, covariances shared per time step (kalman._PatternSchedule)",
                   "reference": "i.i.d. mask, kalman._REFERENCE (per-row information form)"},
    }
    return out


if __name__ == "__main__":
    for name, e in run().items():
        print(name, round(e["ratio"], 3), e["detail"])
