"""The contract of the sequence factor models: latents z_t that evolve over time within episodes.

Data are the rows of several episodes stacked, ``x`` (N, p), with ``episode_starts`` (N,) True on each episode's
first row (or a list of (T_i, p) arrays). The substitute confounder of row t is the *filtered* posterior mean
E[z_t | x_{1:t}] (causal: a policy can have it online); :meth:`SequenceFactorModel.smoothed_mean` gives
E[z_t | x_{1:T}] for analysis. :meth:`SequenceFactorModel.filter` returns an :class:`OnlineFilter` that yields the
same filtered means one step at a time, batched over the sub-environments of a vector env.

The emission methods (``log_prob_obs``, ``sample_obs``) are those of the static contract, p(x_t | z_t); the
posterior methods (``posterior_mean``, ``sample_latent``, ``score_samples``) take ``episode_starts``:

- ``sample_latent`` draws from each row's filtering marginal p(z_t | x_{1:t, obs}), so the held-out predictive
  check (:mod:`deconf.checks.heldout`) predicts a row's held-out entries from the past and its observed entries;
- ``score_samples`` is the one-step predictive log p(x_t,obs | x_{1:t-1, obs}); its sum over an episode is the
  episode's log-likelihood.
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
import torch

from .base import FactorModel, expect_shape
from .validation import check_seed, to_numpy


@runtime_checkable
class OnlineFilter(Protocol):
    """Filtered latent means, one time step at a time, for ``num_envs`` parallel episodes.

    ``reset(env_mask)`` starts new episodes in the envs where ``env_mask`` is True (all when omitted); the next
    ``step`` treats their row as the first of an episode. ``step(x)`` takes the current observations
    (num_envs, p) and returns E[z_t | x_{1:t}] (num_envs, k), the same numbers as
    ``model.posterior_mean(episode, episode_starts=...)`` row by row. ``step(x, env_mask)`` advances only the
    envs where ``env_mask`` is True (the others keep their state and return their current mean), which is what
    a vector env's partial reset needs.
    """

    num_envs: int

    def reset(self, env_mask: np.ndarray | None = None) -> None: ...

    def step(self, x: np.ndarray, env_mask: np.ndarray | None = None) -> np.ndarray: ...


@dataclass(frozen=True)
class Episodes:
    """Validated episodes: rows ``x`` (N, p) in the model's dtype, optional ``mask`` (N, p), ``starts`` (N,), and
    optional controls ``u`` (N, q): row t's u_t is applied after x_t and drives z_{t+1} (a model whose transition
    takes them; see :class:`~deconf.models.LinearGaussianSSM` ``inputs="controls"``).

    ``episode`` (N,) and ``time`` (N,) locate each row; ``lengths`` (B,) are the episodes' lengths.
    :meth:`pad` and :meth:`unpad` convert between rows and a (B, T_max, ...) batch whose padding is unobserved.
    """

    x: torch.Tensor
    mask: torch.Tensor | None
    starts: np.ndarray
    u: torch.Tensor | None = None

    @property
    def episode(self) -> np.ndarray:
        return np.cumsum(self.starts) - 1

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(np.append(np.flatnonzero(self.starts), self.starts.size))

    @property
    def time(self) -> np.ndarray:
        first = np.flatnonzero(self.starts)
        return np.arange(self.starts.size) - np.repeat(first, self.lengths)

    @property
    def num_episodes(self) -> int:
        return int(self.starts.sum())

    def pad(self, values: torch.Tensor | None = None, fill: float = 0.0) -> torch.Tensor:
        """Rows (N, ...) -> (B, T_max, ...) with ``fill`` after each episode's end (default: ``x``)."""
        v = self.x if values is None else values
        out = torch.full((self.num_episodes, int(self.lengths.max()), *v.shape[1:]), fill, dtype=v.dtype)
        out[torch.as_tensor(self.episode), torch.as_tensor(self.time)] = v
        return out

    def observed(self) -> torch.Tensor:
        """(B, T_max, p) bool: True where an entry is observed (False in the padding)."""
        m = torch.ones_like(self.x, dtype=torch.bool) if self.mask is None else self.mask
        return self.pad(m, fill=False)

    def unpad(self, values: torch.Tensor) -> torch.Tensor:
        """(B, T_max, ...) -> rows (N, ...)."""
        return values[torch.as_tensor(self.episode), torch.as_tensor(self.time)]


def step_controls(controls: Any, num_envs: int, q: int | None, first: np.ndarray, fill: Any = 0.0) -> np.ndarray | None:
    """An online filter's controls for one step, validated: (num_envs, q) float64 with ``fill`` where ``first``
    (num_envs,) marks an episode's first step (which has no previous control), or None for a model without
    controls (``q`` None or 0)."""
    if not q:
        if controls is not None:
            raise ValueError("controls are for a model with inputs='controls'; this filter's model takes none")
        return None
    if controls is None:
        raise ValueError(f"this model's transition takes controls: pass controls= of shape ({num_envs}, {q}), the "
                         "control applied since each env's previous step")
    u = np.asarray(controls, dtype=np.float64)
    if u.shape != (num_envs, q):
        raise ValueError(f"controls must have shape ({num_envs}, {q}); got {u.shape}")
    u = np.where(first[:, None], fill, u)  # not read at an episode's first step
    if not np.isfinite(u).all():
        raise ValueError("controls contain NaN or inf")
    return u


def saved_controls_width(tensors: dict[str, torch.Tensor]) -> int:
    """q from a saved model's ``n_controls_`` tensor (shape (1,), an integer of at least 1), else ValueError."""
    saved = expect_shape(tensors, "n_controls_", (1,))
    if saved.dtype.is_floating_point or saved.dtype.is_complex or saved.dtype == torch.bool or int(saved[0]) < 1:
        raise ValueError("saved n_controls_ must be an integer of at least 1")
    return int(saved[0])


def as_starts(episode_starts: Any, n: int, name: str = "episode_starts") -> np.ndarray:
    """Validate episode starts: bool (n,), True on row 0; every episode has at least 2 rows. None: one episode."""
    if episode_starts is None:
        starts = np.zeros(n, dtype=bool)
        starts[0] = True
    else:
        s = to_numpy(episode_starts, name)
        if s.ndim != 1 or s.shape[0] != n:
            raise ValueError(f"{name} must have shape ({n},), one flag per row of x; got shape {s.shape}.")
        if s.dtype != bool:
            if s.dtype.kind not in "iuf" or not np.isin(s, (0, 1)).all():
                raise TypeError(f"{name} must be boolean (True on each episode's first row); got dtype {s.dtype}.")
            s = s.astype(bool)
        if not s[0]:
            raise ValueError(f"{name}[0] must be True: the first row starts an episode.")
        starts = s.copy()
    lengths = np.diff(np.append(np.flatnonzero(starts), n))
    if (lengths < 2).any():
        bad = int(np.flatnonzero(starts)[np.argmax(lengths < 2)])
        raise ValueError(
            f"{name} marks an episode of length 1 (starting at row {bad}); every episode needs at least 2 rows."
        )
    return starts


def stack_episodes(episodes: Any, episode_starts: Any = None, name: str = "x") -> tuple[Any, Any]:
    """A list of (T_i, p) arrays -> (rows (N, p), starts (N,)); anything else passes through unchanged."""
    if isinstance(episodes, (list, tuple)) and len(episodes) > 0 and all(np.ndim(e) == 2 for e in episodes):
        if episode_starts is not None:
            raise ValueError(f"pass either a list of episodes as {name} or episode_starts, not both.")
        arrays = [to_numpy(e, name) for e in episodes]
        widths = {a.shape[1] for a in arrays}
        if len(widths) != 1:
            raise ValueError(f"every episode in {name} must have the same number of columns; got {sorted(widths)}.")
        starts = np.concatenate([np.arange(a.shape[0]) == 0 for a in arrays])
        return np.concatenate(arrays, 0), starts
    return episodes, episode_starts


class SequenceFactorModel(FactorModel):
    """Base class of the sequence factor models (:class:`~deconf.models.LinearGaussianSSM`, DMM).

    Subclasses implement ``_fit(ep, seed=)``, ``_posterior_mean(ep)`` (filtered means), ``_smoothed_mean(ep)``,
    ``_sample_latent(ep, s, gen)`` (draws from the filtering marginals), ``_score_samples(ep)`` (one-step
    predictive log-densities), the emission hooks ``_log_prob_obs``/``_sample_obs`` of the static contract,
    ``filter(num_envs)``, ``model``/``guide`` and the state hooks. ``ep`` is an :class:`Episodes`.

    Shapes: N rows (all episodes stacked), B episodes, p features, k latent dimensions, s draws.
    """

    #: tells the checks, :func:`deconf.substitute` and the IL wrappers to pass ``episode_starts``
    sequential: ClassVar[bool] = True

    @property
    def uses_controls(self) -> bool:
        """Whether the transition takes controls u_t (then every method needs ``controls=``)."""
        return False

    def __init__(self, latent_dim: int = 1) -> None:
        self.latent_dim = latent_dim

    # ------------------------------------------------------------------ validation
    def _episodes(self, x: Any, episode_starts: Any, mask: Any, *, fitting: bool = False,
                  controls: Any = None) -> Episodes:  # fmt: skip
        """Validate rows (or a list of episodes), mask and starts as the static models do (``_prepare``), and
        the controls (N, q) of a model whose transition takes them (:attr:`uses_controls`)."""
        rows, episode_starts = stack_episodes(x, episode_starts)
        t, m = self._prepare(rows, mask, fitting=fitting)
        return Episodes(t, m, as_starts(episode_starts, t.shape[0]), self._controls(controls, t.shape[0], fitting))

    def _controls(self, controls: Any, n: int, fitting: bool) -> torch.Tensor | None:
        """Validated controls (n, q) in the model's dtype, or None for a model without them."""
        if not self.uses_controls:
            if controls is not None:
                raise ValueError(f"controls are for a model whose transition takes them (LinearGaussianSSM or "
                                 f"DeepMarkovModel with inputs='controls'); this {type(self).__name__} does not")
            return None
        if controls is None:
            raise ValueError(f"this {type(self).__name__}'s transition takes controls: pass controls= of shape "
                             f"({n}, q), row t the control applied after x_t")
        u = to_numpy(stack_episodes(controls, None, "controls")[0] if isinstance(controls, (list, tuple))
                     else controls, "controls")
        if u.ndim == 1:
            u = u[:, None]
        if u.ndim != 2 or u.shape[0] != n:
            raise ValueError(f"controls must have shape ({n}, q), one row per row of x; got shape {u.shape}")
        if u.dtype.kind not in "biuf":
            raise TypeError(f"controls must hold real numbers; got dtype {u.dtype}")
        if not np.isfinite(u).all():
            raise ValueError(f"controls contain NaN or inf in {int((~np.isfinite(u)).any(1).sum())} row(s); the "
                             "controls must be complete")
        q = getattr(self, "n_controls_", None)
        if not fitting and q is not None and u.shape[1] != q:
            raise ValueError(f"controls must have {q} column(s), as in fit; got {u.shape[1]}")
        return torch.as_tensor(np.ascontiguousarray(u, dtype=np.float64)).to(self.dtype)

    # ------------------------------------------------------------------ public methods
    def fit(  # type: ignore[override]
        self, X: Any, y: Any = None, *, episode_starts: Any = None, mask: Any = None, seed: int = 0,
        controls: Any = None,
    ) -> "SequenceFactorModel":
        """Fit the model to episodes.

        Parameters
        ----------
        X : array-like of shape (N, p), or a list of (T_i, p) arrays
            The rows of all episodes, stacked in time order.
        y : None
            Ignored (scikit-learn's unsupervised convention).
        episode_starts : bool array-like of shape (N,), optional
            True on each episode's first row; omitted: ``x`` is one episode.
        mask : bool array-like of shape (N, p), optional
            True where an entry is observed.
        seed : int
            Seed for every random choice made while fitting.
        controls : array-like of shape (N, q), optional
            Only for a model whose transition takes controls (:attr:`uses_controls`), and then required: row t
            holds the control u_t applied after x_t (e.g. the action a_t), which drives z_{t+1}.

        Returns
        -------
        self
        """
        seed = check_seed(seed)
        ep = self._episodes(X, episode_starts, mask, fitting=True, controls=controls)
        self._fit(ep, seed=seed)
        self.n_features_in_ = int(ep.x.shape[1])
        if ep.u is not None:
            self.n_controls_ = int(ep.u.shape[1])
        self._x_train = ep
        return self

    def posterior_mean(self, x: Any, *, episode_starts: Any = None, mask: Any = None,
                       controls: Any = None) -> np.ndarray:  # fmt: skip
        """Filtered means E[z_t | x_{1:t, obs}] (and u_{1:t-1}, with controls): (N, p) -> (N, k)."""
        ep = self._episodes(x, episode_starts, mask, controls=controls)
        with torch.no_grad():
            return self._posterior_mean(ep).double().numpy()

    def transform(self, X: Any, *, episode_starts: Any = None,
                  controls: Any = None) -> np.ndarray:  # type: ignore[override]
        """Alias of :meth:`posterior_mean` (filtered means): (N, p) -> (N, k)."""
        return self.posterior_mean(X, episode_starts=episode_starts, controls=controls)

    def smoothed_mean(self, x: Any, *, episode_starts: Any = None, mask: Any = None,
                      controls: Any = None) -> np.ndarray:  # fmt: skip
        """Smoothed means E[z_t | x_{1:T, obs}] (uses the future; for analysis): (N, p) -> (N, k)."""
        ep = self._episodes(x, episode_starts, mask, controls=controls)
        with torch.no_grad():
            return self._smoothed_mean(ep).double().numpy()

    def sample_latent(
        self, x: Any, num_samples: int, *, episode_starts: Any = None, mask: Any = None, seed: int = 0,
        controls: Any = None,
    ) -> np.ndarray:
        """Draws from each row's filtering marginal p(z_t | x_{1:t, obs}): (N, p) -> (s, N, k)."""
        ep = self._episodes(x, episode_starts, mask, controls=controls)
        gen = torch.Generator().manual_seed(int(seed))
        with torch.no_grad():
            return self._sample_latent(ep, int(num_samples), gen).double().numpy()

    def score_samples(self, x: Any, *, episode_starts: Any = None, mask: Any = None,
                      controls: Any = None) -> np.ndarray:  # fmt: skip
        """One-step predictive log p(x_t,obs | x_{1:t-1, obs}) per row (sums to each episode's log-likelihood)."""
        ep = self._episodes(x, episode_starts, mask, controls=controls)
        with torch.no_grad():
            return self._score_samples(ep).double().numpy()

    def score(  # type: ignore[override]
        self, X: Any, y: Any = None, *, episode_starts: Any = None, mask: Any = None, controls: Any = None
    ) -> float:
        """Mean per-row log-likelihood (the sequence log-likelihood divided by N; ``y`` is ignored)."""
        return float(np.mean(self.score_samples(X, episode_starts=episode_starts, mask=mask, controls=controls)))

    def sample_posterior_predictive(
        self, num_samples: int, *, x: Any = None, episode_starts: Any = None, mask: Any = None, seed: int = 0,
        controls: Any = None,
    ) -> np.ndarray:
        """x_rep_t ~ p(x | z_t), z_t ~ p(z_t | x_{1:t, obs}): (s, N, p); the training episodes when ``x`` is omitted."""
        self._check_fitted()
        if x is None:
            ep = getattr(self, "_x_train", None)
            if ep is None:
                raise ValueError("this model was loaded from a file and holds no training data; pass x=.")
            x, episode_starts, mask, controls = ep.x, ep.starts, ep.mask, ep.u
        z = self.sample_latent(x, num_samples, episode_starts=episode_starts, mask=mask, seed=seed, controls=controls)
        return self.sample_obs(z, seed=seed + 1)

    @abstractmethod
    def filter(self, num_envs: int = 1) -> OnlineFilter:
        """An :class:`OnlineFilter` over ``num_envs`` parallel episodes (all reset)."""

    # ------------------------------------------------------------------ subclass hooks (ep: Episodes)
    @abstractmethod
    def _fit(self, ep: Episodes, *, seed: int) -> None: ...  # type: ignore[override]

    @abstractmethod
    def _posterior_mean(self, ep: Episodes) -> torch.Tensor: ...  # type: ignore[override]

    @abstractmethod
    def _smoothed_mean(self, ep: Episodes) -> torch.Tensor: ...

    @abstractmethod
    def _sample_latent(self, ep: Episodes, s: int, gen: torch.Generator) -> torch.Tensor: ...  # type: ignore[override]

    @abstractmethod
    def _score_samples(self, ep: Episodes) -> torch.Tensor: ...  # type: ignore[override]
