"""One stochastic-variational-inference engine for every SVI factor model (VAE, PF, DEF).

:func:`run_svi` fits a Pyro ``model``/``guide`` pair by maximising an ELBO with Adam. Every learnable tensor
lives in the fitted model's own ``torch.nn.Module`` (``net_``), and the model/guide read those tensors
directly; Adam updates ``net_.parameters()``. Two fitted models therefore never share parameters, and fitting
one model cannot change another (tested in ``tests/test_models_contract.py``).

Speed
-----
A Pyro step pays a fixed Python cost (effect handlers, traces, plates, distribution objects) that is a large
share of a small model's step. VAE and PF therefore use :class:`CompiledTrace_ELBO`, Pyro's
``JitTrace_ELBO`` (same single-sample estimator as ``Trace_ELBO``, same numbers for the same random draws):
the model and guide are traced once per fit by ``torch.jit.trace`` and every later step runs the traced
graph, with no Python-level Pyro work. To make that possible, :func:`run_svi`

- registers ``net_`` with ``pyro.module`` inside a *fresh* parameter store for the duration of the fit
  (``ParamStoreDict.scope``), so the compiler sees the parameters as inputs; the caller's store is restored
  afterwards and nothing leaks into it (the stored tensors *are* ``net_``'s parameters, nothing is copied);
- passes the data, mask and minibatch indices as positional tensors (inputs of the compiled graph) and
  draws one ``randperm`` per epoch rather than two per step inside the plates;
- runs the graph unoptimised (``torch.jit.optimized_execution(False)``): the profiling executor's passes
  cost more per fit than they gain for these small CPU graphs; tracing is paid once per fit.

DEF keeps the uncompiled ``TraceMeanField_ELBO``: with ``JitTraceMeanField_ELBO`` it failed the DEF recovery
test of ``tests/test_models_svi.py`` (a different random stream; not investigated further).
``benchmarks/bench_svi.py`` times the VAE step against a plain torch loop of the same networks (``make bench``;
the measured ratios are in ``benchmarks/results.json``).

:class:`SVIFactorModel` is the shared base of the three SVI models: it builds the module, runs the engine,
saves/loads the module's ``state_dict`` as plain tensors, and estimates ``score_samples`` by importance
sampling with the amortized encoder as proposal.

Convergence rule
----------------
(:class:`Convergence`; the minibatches come from :func:`minibatches`.) The per-step loss (negative ELBO, full-data scale) is averaged over consecutive windows of ``window`` steps.
After each window the relative improvement ``(prev - cur) / |cur|`` of the window means is compared with
``tol``; fitting stops after ``patience`` consecutive windows that improve by less than ``tol`` (or after
``max_steps``). All per-step losses are kept in ``losses_``.
"""

from __future__ import annotations

import math
import sys
import warnings
from abc import abstractmethod
from typing import Any, Callable, Iterator

import pyro
import torch
from pyro.infer import ELBO, JitTrace_ELBO, JitTraceEnum_ELBO, JitTraceGraph_ELBO, JitTraceMeanField_ELBO
from tqdm.auto import tqdm

from .base import FactorModel, NotFittedError, expect_shape


class CompiledTrace_ELBO(JitTrace_ELBO):
    """``JitTrace_ELBO`` whose ``differentiable_loss`` carries the gradient of the ELBO.

    Pyro's ``JitTrace_ELBO.differentiable_loss`` returns ``loss + (surrogate - surrogate.detach())`` with a
    ``loss`` that is not detached inside the compiled function, so reparameterised sites get twice the
    gradient (checked against ``Trace_ELBO``); here ``loss`` is detached, as in ``Trace_ELBO``.
    """

    def __init__(self, **kwargs: Any) -> None:
        kwargs.setdefault("ignore_jit_warnings", True)  # shape checks turned constants; shapes are fixed
        super().__init__(**kwargs)

    def differentiable_loss(
        self, model: Callable[..., Any], guide: Callable[..., Any], *args: Any, **kwargs: Any
    ) -> torch.Tensor:
        loss, surrogate = self.loss_and_surrogate_loss(model, guide, *args, **kwargs)
        return loss.detach() + (surrogate - surrogate.detach())


class Convergence:
    """The convergence rule of this module's docstring, decided from the loss history.

    Call :meth:`update` after every step with all per-step losses so far. At the end of each window of
    ``window`` steps it returns the window's mean loss (None between window ends) and updates
    :attr:`converged`: True once ``patience`` consecutive windows improved on the previous window's mean by less
    than ``tol`` relative to the current one, ``(prev - cur) < tol * |cur|``.

    Parameters
    ----------
    tol : float
        Relative improvement of the window means below which a window is stale.
    window : int
        Steps per window.
    patience : int
        Consecutive stale windows before stopping.
    """

    def __init__(self, tol: float = 1e-4, window: int = 100, patience: int = 2) -> None:
        if window < 1 or patience < 1:
            raise ValueError("max_steps, window and patience must be positive")
        self.tol, self.window, self.patience = tol, window, patience
        self.prev = math.inf
        self.stale = 0

    @property
    def converged(self) -> bool:
        return self.stale >= self.patience

    def update(self, losses: list[float]) -> float | None:
        """The mean loss of the window that ``losses`` just completed (None if it completed none)."""
        if len(losses) % self.window:
            return None
        cur = sum(losses[-self.window :]) / self.window
        self.stale = self.stale + 1 if (self.prev - cur) < self.tol * abs(cur) else 0
        self.prev = cur
        return cur


def minibatches(num_rows: int, batch_size: int) -> Iterator[torch.Tensor]:
    """Minibatch row indices for SVI, without end: each epoch shuffles the rows once (one ``torch.randperm``)
    and yields consecutive ``batch_size`` slices of it, dropping a short last slice (constant batch size).

    The permutation of an epoch is drawn when its first batch is requested, so the generator consumes torch's
    global random stream exactly between the SVI steps that need it.
    """
    while True:
        batches = torch.randperm(num_rows).split(batch_size)
        if len(batches) > 1 and len(batches[-1]) < batch_size:
            batches = batches[:-1]
        yield from batches


def run_svi(
    model: Callable[..., Any],
    guide: Callable[..., Any],
    module: torch.nn.Module,
    *,
    elbo: ELBO,
    lr: float = 1e-2,
    max_steps: int = 2000,
    tol: float = 1e-4,
    window: int = 100,
    patience: int = 2,
    seed: int = 0,
    progress: bool = False,
    desc: str = "SVI",
    num_rows: int | None = None,
    batch_size: int | None = None,
    convergence: Convergence | None = None,
    **model_kwargs: Any,
) -> list[float]:
    """Maximise ``elbo`` of ``model``/``guide`` over ``params`` with Adam; return the per-step losses.

    Parameters
    ----------
    model, guide : callable
        A Pyro model and guide with the same signature; both get ``**model_kwargs``, and with minibatches
        also ``subsample=idx``, which they pass on as ``pyro.plate("data", n, subsample=idx)``.
    module : torch.nn.Module
        Holds every learnable tensor. With a Jit ELBO it is registered (``pyro.module``) in a parameter
        store private to this call, so the compiled function takes its parameters as inputs.
    elbo : pyro.infer.ELBO
        :class:`CompiledTrace_ELBO`, ``Trace_ELBO``, ``TraceMeanField_ELBO``, ...; its ``differentiable_loss`` is
        backpropagated into ``module.parameters()``. With a Jit ELBO the model and guide must have static
        structure; every tensor in ``model_kwargs`` (and the minibatch indices) is passed as an input of the
        compiled function, everything else is fixed for the whole fit.
    lr : float
        Adam learning rate.
    max_steps, tol, window, patience : int, float, int, int
        The step cap and the convergence rule (:class:`Convergence`) of this module's docstring.
    seed : int
        Seeds Pyro, torch, numpy and ``random`` (``pyro.set_rng_seed``) before the first step.
    progress : bool
        Show a tqdm bar with the current (window-mean) ELBO.
    num_rows, batch_size : int, optional
        Minibatch SVI when ``batch_size < num_rows``: the rows are shuffled once per epoch and each step gets
        the next ``batch_size`` indices (sampling without replacement within an epoch; :func:`minibatches`).
        This is ``pyro.plate(subsample_size=b)`` with the indices drawn here once per epoch rather than by the
        plate in the guide *and* the model at every step (two ``randperm(n)`` per step, measurable overhead);
        the plate scales the likelihood by n / b either way.
    convergence : Convergence, optional
        A stopping rule to use instead of ``Convergence(tol, window, patience)``.

    Returns
    -------
    list of float
        Loss (negative ELBO estimate) at every step taken.

    References
    ----------
    Hoffman, M. D., Blei, D. M., Wang, C. & Paisley, J. (2013). Stochastic variational inference. JMLR 14.
    Kingma, D. P. & Ba, J. (2015). Adam: a method for stochastic optimization. ICLR.
    """
    if max_steps < 1:
        raise ValueError("max_steps, window and patience must be positive")
    rule = Convergence(tol, window, patience) if convergence is None else convergence
    pyro.set_rng_seed(seed)
    optim = torch.optim.Adam(module.parameters(), lr=lr)
    losses: list[float] = []
    minibatch = batch_size is not None and num_rows is not None and batch_size < num_rows
    batches = minibatches(num_rows, batch_size) if minibatch else None  # type: ignore[arg-type]
    # Jit ELBOs compile per distinct *args and freeze **kwargs at the first call: tensors go positionally.
    tensors = {k: v for k, v in model_kwargs.items() if isinstance(v, torch.Tensor)}
    static = {k: v for k, v in model_kwargs.items() if k not in tensors}
    names = [*tensors, "subsample"] if minibatch else list(tensors)

    jit = isinstance(elbo, (JitTrace_ELBO, JitTraceMeanField_ELBO, JitTraceGraph_ELBO, JitTraceEnum_ELBO))

    def registered(fn: Callable[..., Any]) -> Callable[..., Any]:
        def call(*args: torch.Tensor) -> Any:
            if jit:  # the compiler finds its inputs through pyro.param; other ELBOs need no registration
                pyro.module("net", module)
            return fn(**static, **dict(zip(names, args)))

        return call

    fit_model, fit_guide = registered(model), registered(guide)
    with (
        pyro.get_param_store().scope(),  # a fresh, private store; the caller's store is restored afterwards
        torch.jit.optimized_execution(False),  # skip the profiling executor's passes (~0.15 s/fit, no gain on CPU)
        warnings.catch_warnings(),
        tqdm(total=max_steps, desc=desc, disable=not progress, leave=False) as bar,
    ):
        warnings.filterwarnings("ignore", r"`torch\.jit\.trace` is deprecated", DeprecationWarning)
        for step in range(1, max_steps + 1):
            args = list(tensors.values())
            if batches is not None:
                args.append(next(batches))
            loss = _svi_step(elbo, fit_model, fit_guide, optim, args)
            if not math.isfinite(loss):
                raise FloatingPointError(
                    f"{desc}: the ELBO became {loss} at step {step}; lower lr or standardise the data"
                )
            losses.append(float(loss))
            cur = rule.update(losses)
            if cur is not None:
                bar.set_postfix(elbo=f"{-cur:.4g}", refresh=False)
                bar.update(rule.window)
                if rule.converged:
                    break
        bar.update(len(losses) - bar.n)
    return losses


def _svi_step(
    elbo: ELBO, model: Callable[..., Any], guide: Callable[..., Any], optim: torch.optim.Optimizer, args: list[Any]
) -> float:
    """One Adam step on the ELBO's differentiable loss; returns the loss."""
    loss_t = elbo.differentiable_loss(model, guide, *args)
    loss_t.backward()
    optim.step()
    optim.zero_grad(set_to_none=True)
    return loss_t.item()


def default_progress() -> bool:
    """Progress bars are on by default only when stderr is a terminal."""
    return bool(getattr(sys.stderr, "isatty", lambda: False)())


class SVIFactorModel(FactorModel):
    """Shared machinery of the SVI factor models (fit, state, importance-weighted score).

    A subclass provides ``_build(p)`` (the ``torch.nn.Module`` holding every learnable tensor, including
    amortized encoders), ``_elbo()``, ``model``/``guide`` and ``_log_weights`` (importance weights of
    ``s`` draws from the encoder). Shared hyperparameters: ``lr``, ``batch_size``, ``max_steps``, ``tol``,
    ``progress``.
    """

    #: steps per convergence window (see the module docstring)
    window: int = 100
    #: windows without relative improvement > tol before stopping
    patience: int = 2
    #: importance samples used by :meth:`score_samples`
    num_score_samples: int = 64

    def _init_svi(self, *, lr: float, batch_size: int | None, max_steps: int, tol: float, progress: bool | None) -> None:
        """Store the shared SVI hyperparameters (validated by :meth:`_check_params` when fitting)."""
        self.lr = lr
        self.batch_size = batch_size
        self.max_steps = max_steps
        self.tol = tol
        self.progress = progress

    def _check_params(self) -> None:
        super()._check_params()
        lr, batch_size, max_steps, tol = self.lr, self.batch_size, self.max_steps, self.tol
        if not (isinstance(lr, (int, float)) and lr > 0):
            raise ValueError(f"lr must be a positive number; got {lr!r}")
        if batch_size is not None and (isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1):
            raise ValueError(f"batch_size must be a positive integer or None (full batch); got {batch_size!r}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be a positive integer; got {max_steps!r}")
        if not (isinstance(tol, (int, float)) and tol >= 0):
            raise ValueError(f"tol must be a non-negative number; got {tol!r}")

    def _net(self) -> torch.nn.Module:
        """The fitted module ``net_`` (a clear error before ``fit``; model/guide use it)."""
        if not hasattr(self, "net_"):
            raise NotFittedError(f"this {type(self).__name__} is not fitted yet; call .fit(x) first.")
        return self.net_

    # ------------------------------------------------------------------ subclass hooks
    @abstractmethod
    def _build(self, n_features: int) -> torch.nn.Module:
        """A freshly initialised module with every learnable tensor, for data with ``n_features`` columns."""

    @abstractmethod
    def _elbo(self) -> ELBO: ...

    def _init_from_data(self, x: torch.Tensor, mask: torch.Tensor | None) -> None:
        """Data-dependent initialisation of ``self.net_`` (standardisation constants, biases); optional."""

    def _fit_data(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """The ``obs`` the model and guide are fitted on (e.g. counts from binned data); ``x`` by default."""
        return x

    @abstractmethod
    def _log_weights(self, x: torch.Tensor, mask: torch.Tensor | None, s: int, gen: torch.Generator) -> torch.Tensor:
        """log p(x_obs, z) - log q(z | x_obs) for ``s`` encoder draws per row, globals at their posterior mean: (s, n)."""

    # ------------------------------------------------------------------ fitting
    def _fit(self, x: torch.Tensor, mask: torch.Tensor | None, *, seed: int) -> None:
        pyro.set_rng_seed(seed)
        self.net_ = self._build(int(x.shape[1]))
        self._init_from_data(x, mask)
        n = int(x.shape[0])
        b = None if self.batch_size is None or self.batch_size >= n else self.batch_size
        progress = default_progress() if self.progress is None else bool(self.progress)
        self.net_.train()
        self.losses_ = run_svi(
            self.model, self.guide, self.net_,
            elbo=self._elbo(), lr=float(self.lr), max_steps=self.max_steps, tol=float(self.tol),
            window=self.window, patience=self.patience, seed=seed, progress=progress,
            desc=type(self).__name__, num_rows=n, batch_size=b, obs=self._fit_data(x, mask), mask=mask,
        )  # fmt: skip
        self.n_iter_ = len(self.losses_)
        for prm in self.net_.parameters():
            prm.requires_grad_(False)
        self.net_.eval()

    # ------------------------------------------------------------------ score
    def _score_samples(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """Importance-weighted estimate of log p(x_i,obs) with the encoder q(z | x_i,obs) as proposal.

        ``log (1/S) sum_s p(x_i,obs, z_s) / q(z_s | x_i,obs)``, z_s ~ q, S = ``num_score_samples`` (64), global
        latents fixed at their variational posterior mean; a fixed internal seed makes it deterministic. It is a
        stochastic lower bound on log p(x_i,obs) in expectation (Burda et al. 2016), tighter than the ELBO.

        References
        ----------
        Burda, Y., Grosse, R. & Salakhutdinov, R. (2016). Importance weighted autoencoders. ICLR.
        """
        gen = torch.Generator().manual_seed(0)
        s = self.num_score_samples
        logw = self._log_weights(x, mask, s, gen)
        return torch.logsumexp(logw, 0) - math.log(s)

    # ------------------------------------------------------------------ state
    def _extra_state(self) -> dict[str, torch.Tensor]:
        """Fitted tensors outside ``net_`` (optional)."""
        return {}

    def _set_extra_state(self, tensors: dict[str, torch.Tensor], n_features: int) -> None:
        """Restore :meth:`_extra_state` (optional)."""

    def _get_state(self) -> dict[str, torch.Tensor]:
        state = {f"net.{k}": v for k, v in self.net_.state_dict().items()}
        state["losses_"] = torch.tensor(self.losses_, dtype=torch.float64)
        return {**state, **self._extra_state()}

    def _set_state(self, tensors: dict[str, torch.Tensor], n_features: int) -> None:
        net = self._build(n_features)
        sd = net.state_dict()
        unknown = sorted(k for k in tensors if k.startswith("net.") and k[4:] not in sd)
        if unknown:
            raise ValueError(f"saved {type(self).__name__} has unexpected tensors {unknown}")
        loaded = {k: expect_shape(tensors, f"net.{k}", tuple(v.shape)).to(v.dtype) for k, v in sd.items()}
        net.load_state_dict(loaded)
        for prm in net.parameters():
            prm.requires_grad_(False)
        net.eval()
        self.net_ = net
        losses = tensors.get("losses_")
        if losses is None or losses.ndim != 1:
            raise ValueError("saved model lacks a 1-D losses_ tensor")
        self.losses_ = [float(v) for v in losses]
        self.n_iter_ = len(self.losses_)
        self._set_extra_state(tensors, n_features)


def lognormal_draws(
    loc: torch.Tensor, scale: torch.Tensor, s: int, gen: torch.Generator, *, positive: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """``s`` reparameterised draws from Normal(loc, scale) (exp'd when ``positive``) and their log q: (s, n, k), (s, n)."""
    eps = torch.randn((s, *loc.shape), generator=gen, dtype=loc.dtype)
    u = loc + scale * eps
    logq = (-0.5 * eps**2 - scale.log() - 0.5 * math.log(2 * math.pi)).sum(-1)
    if positive:  # LogNormal: density picks up the Jacobian 1 / z
        return u.exp(), logq - u.sum(-1)
    return u, logq


def take(t: torch.Tensor | None, subsample: torch.Tensor | None) -> torch.Tensor | None:
    """Rows ``subsample`` of ``t`` (``t`` itself for full batches or when ``t`` is None)."""
    return t if t is None or subsample is None else t[subsample]
