"""SVI step cost: the VAE fitted by our Pyro engine against a plain torch loop of the same networks; PF and DEF steps/s.

Both VAE loops use the same ``_VAENet`` (encoder, decoder, noise), batch size, Adam, epoch-wise shuffled batches,
and the same single-sample ELBO estimator (Trace_ELBO: log p(x|z) + log p(z) - log q(z|x), scaled by n / b);
the plain loop just writes it out in torch. The engine compiles it (``CompiledTrace_ELBO``, a JitTrace_ELBO) once
per ``run_svi`` call, and every timed run is a fresh ``run_svi`` call, so the tracing cost is in the timing.
One thread, interleaved repeats (``timing.compare``), median.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pyro
from pyro.infer.util import is_validation_enabled
import torch

sys.path.insert(0, str(Path(__file__).parent))
from timing import compare  # noqa: E402

from deconf.models import VAE, DeepExponentialFamily, PoissonFactorization  # noqa: E402
from deconf.models.svi import run_svi  # noqa: E402
from deconf.testing import nonlinear_data, poisson_factor_data  # noqa: E402

N, P, K, HIDDEN, BATCH, STEPS = 20_000, 11, 2, (128, 128), 256, 200


def _engine_steps(fm, x: torch.Tensor, steps: int, batch: int):
    """``steps`` steps of :func:`run_svi` on a freshly built network of ``fm`` (one window: no early stop)."""
    fm.net_ = fm._build(x.shape[1])
    fm._init_from_data(x, None)

    def go():
        run_svi(fm.model, fm.guide, fm.net_, elbo=fm._elbo(), lr=1e-3, max_steps=steps,
                window=steps, patience=1, tol=0.0, num_rows=x.shape[0], batch_size=batch, obs=x, mask=None)  # fmt: skip

    return go


def _plain_steps(x: torch.Tensor, steps: int, batch: int):
    """The same VAE step written as a plain torch loop."""
    fm = VAE(K, hidden=HIDDEN)
    net = fm._build(x.shape[1])
    fm.net_ = net
    fm._init_from_data(x, None)
    optim = torch.optim.Adam(net.parameters(), lr=1e-3)
    n = x.shape[0]
    normal = torch.distributions.Normal

    batches: list[torch.Tensor] = []

    def go():
        nonlocal batches
        for _ in range(steps):
            if not batches:  # one shuffle per epoch, as in run_svi
                batches = list(torch.randperm(n).split(batch))[::-1][1:]
            xb = x[batches.pop()]
            qloc, qscale = net.encode(xb, None)
            z = qloc + qscale * torch.randn_like(qloc)
            loc, scale = net.decode(z)
            elbo = normal(loc, scale).log_prob(xb).sum() + normal(0.0, 1.0).log_prob(z).sum()
            elbo = elbo - normal(qloc, qscale).log_prob(z).sum()
            loss = -(n / batch) * elbo
            loss.backward()
            optim.step()
            optim.zero_grad(set_to_none=True)
            loss.item()

    return go


def run() -> dict:
    torch.set_num_threads(1)
    x = torch.as_tensor(nonlinear_data(N, P, K, seed=0).x, dtype=torch.float32)
    results = {}
    detail: dict = {"n": N, "p": P, "k": K, "hidden": list(HIDDEN), "batch_size": BATCH, "steps": STEPS,
                    "torch_threads": 1, "elbo": "CompiledTrace_ELBO (JitTrace_ELBO, 1 particle)", "repeats": 9}  # fmt: skip
    validation = is_validation_enabled()
    for val in (False, True):
        pyro.enable_validation(val)
        t = compare({"plain": _plain_steps(x, STEPS, BATCH), "pyro": _engine_steps(VAE(K, hidden=HIDDEN), x, STEPS, BATCH)},
                    repeats=9)  # fmt: skip
        tag = "validation_on" if val else "validation_off"
        detail[f"{tag}_ratio"] = t["pyro"] / t["plain"]
        detail[f"{tag}_pyro_steps_per_s"] = STEPS / t["pyro"]
        detail[f"{tag}_plain_steps_per_s"] = STEPS / t["plain"]
    pyro.enable_validation(False)
    results["vae_svi_step"] = {"ratio": detail["validation_off_ratio"], "target": 1.2, "better": "lower",
                               "detail": {**detail, "ratio_is": "validation_off_ratio (pyro.enable_validation(False)); fits run under the global Pyro setting"}}  # fmt: skip

    counts = torch.as_tensor(poisson_factor_data(N, P, K, seed=0).x, dtype=torch.float32)
    for name, fm in (("pf", PoissonFactorization(K)), ("def", DeepExponentialFamily(K, layers=(8,)))):
        go = _engine_steps(fm, counts, STEPS, BATCH)
        t = compare({"fm": go}, repeats=3)["fm"]
        results[f"{name}_svi_steps_per_s"] = {
            "ratio": STEPS / t, "target": 0.0, "better": "higher",
            "detail": {"n": N, "p": P, "k": K, "batch_size": BATCH, "steps": STEPS, "torch_threads": 1,
                       "model": repr(fm), "validation": False, "note": "informational: steps per second"},
        }  # fmt: skip
    pyro.enable_validation(validation)
    return results


if __name__ == "__main__":  # pragma: no cover
    print(run())
