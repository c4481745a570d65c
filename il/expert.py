"""The bundled experts: SAC / TQC actors trained once with stable-baselines3, one per task.

Each task of :mod:`deconf.il.tasks` names its expert file (``Task.expert_path``): Hopper-v5's
``assets/hopper_sac_actor.safetensors`` (SAC), Walker2d-v5's and HalfCheetah-v5's TQC actors. A file holds only
the actor's weights (an MLP obs -> 256 -> 256 -> action mean, tanh-squashed), so running an expert needs torch
alone. Actors are saved as
deconf files of type ``"expert_actor"`` (:mod:`deconf.io`); the shipped file predates that and is read as the
legacy ``format="deconf.expert"`` (version 1), tensor for tensor as stored.

References
----------
Haarnoja et al. 2018, "Soft Actor-Critic". Raffin et al. 2021, "Stable-Baselines3".
"""

from __future__ import annotations

import contextlib
import json
import signal
import sys
import threading
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from deconf import io

EXPERT_PATH = Path(__file__).parent / "assets" / "hopper_sac_actor.safetensors"
ENV_ID = "Hopper-v5"


class ExpertActor(nn.Module):
    """Deterministic SAC actor: ``a = tanh(mu(obs))``.

    Parameters
    ----------
    obs_dim, act_dim : int
        Observation and action widths (11 and 3 for Hopper).
    hidden : tuple of int
        Hidden layer widths (SB3's default ``(256, 256)``).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...] = (256, 256)) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        d = obs_dim
        for h in hidden:
            layers += [nn.Linear(d, h), nn.ReLU()]
            d = h
        self.latent_pi = nn.Sequential(*layers)
        self.mu = nn.Linear(d, act_dim)
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, tuple(hidden)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.mu(self.latent_pi(obs)))

    @torch.inference_mode()
    def predict(self, obs: np.ndarray) -> np.ndarray:
        """Actions for observations, (n, obs_dim) or (obs_dim,) -> (n, act_dim) or (act_dim,)."""
        x = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
        return self(x).numpy()

    def save(self, path: str | Path) -> Path:
        """Write the weights to a deconf file (type ``"expert_actor"``); :func:`load_expert` reads it."""
        meta = {"version": "1", "obs_dim": str(self.obs_dim), "act_dim": str(self.act_dim),
                "hidden": json.dumps(list(self.hidden))}
        return io.write(path, self.state_dict(), meta, type="expert_actor")


def load_expert(path: str | Path | None = None, *, task: Any = "hopper") -> ExpertActor:
    """Load an expert actor from a safetensors file (no unpickling): ``path``, or the bundled expert of ``task``.

    Parameters
    ----------
    path : str or Path, optional
        An actor file written by :meth:`ExpertActor.save` or :func:`train_expert`.
    task : str or Task
        Used when ``path`` is None: the task (:func:`deconf.il.tasks.get_task`) whose bundled expert to load.

    Raises
    ------
    FileNotFoundError
        If the file is missing.
    ValueError
        If the file is corrupt (damaged bytes, a checksum mismatch, broken metadata or weights that do not fit
        it), not an expert actor, or from an unknown version.
    """
    if path is None:
        from deconf.il.tasks import get_task

        t = get_task(task)
        if t.expert_path is None:
            raise ValueError(f"task {t.name!r} has no bundled expert; pass path= or use your own expert callable")
        path = t.expert_path
        hint = f"run `deconf train-expert --task {t.name}` to make them"
    else:
        hint = "run `deconf train-expert` to make them"
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"expert weights not found at {path}; {hint}")
    tensors, meta = io.read(path, type="expert_actor")
    if meta.get("version") != "1":
        raise ValueError(f"{path}: unsupported deconf expert actor version {meta.get('version')!r}; this deconf reads 1")
    try:
        actor = ExpertActor(int(meta["obs_dim"]), int(meta["act_dim"]), tuple(json.loads(meta["hidden"])))
        actor.load_state_dict(tensors)
    except (KeyError, TypeError, ValueError, RuntimeError) as e:  # RuntimeError: load_state_dict's mismatches
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ValueError(f"{path} is a corrupt expert actor file: {type(e).__name__}: {first}") from None
    actor.eval()
    return actor


def actor_from_sb3(sac_model) -> ExpertActor:
    """Copy the actor of a stable-baselines3 SAC model into an :class:`ExpertActor`.

    Raises ``TypeError`` if ``sac_model`` is not a SAC-style model (an SB3 SAC or TQC: ``policy.actor`` with
    ``latent_pi`` and ``mu``, and flat ``Box`` observation and action spaces)."""
    pol = getattr(getattr(sac_model, "policy", None), "actor", None)
    obs_shape = getattr(getattr(sac_model, "observation_space", None), "shape", None)
    act_shape = getattr(getattr(sac_model, "action_space", None), "shape", None)
    if (not isinstance(getattr(pol, "latent_pi", None), nn.Module)
            or not isinstance(getattr(pol, "mu", None), nn.Module)
            or obs_shape is None or len(obs_shape) != 1 or act_shape is None or len(act_shape) != 1):
        raise TypeError(f"sac_model must be a stable-baselines3 SAC or TQC model (policy.actor with latent_pi and "
                        f"mu, flat Box observation and action spaces); got {type(sac_model).__name__}")
    obs_dim, act_dim = obs_shape[0], act_shape[0]
    hidden = tuple(m.out_features for m in pol.latent_pi if isinstance(m, nn.Linear))
    actor = ExpertActor(obs_dim, act_dim, hidden)
    actor.latent_pi.load_state_dict(pol.latent_pi.state_dict())
    actor.mu.load_state_dict(pol.mu.state_dict())
    actor.eval()
    return actor


@contextlib.contextmanager
def _stop_on_signals(stop: list[int]) -> Iterator[None]:
    """While inside, SIGINT and SIGTERM append their number to ``stop`` instead of interrupting (main thread only;
    elsewhere signals cannot be caught and nothing changes); the previous handlers come back on exit."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signums = (signal.SIGINT, signal.SIGTERM)
    previous = [signal.signal(s, lambda signum, frame: stop.append(signum)) for s in signums]
    try:
        yield
    finally:
        for s, h in zip(signums, previous):
            signal.signal(s, signal.SIG_DFL if h is None else h)  # None: a handler not set from Python


def _atomic(save, path: Path) -> None:
    """Call ``save(tmp)`` then rename over ``path``, so a kill mid-write keeps the previous checkpoint."""
    tmp = path.with_name(path.name + ".tmp")
    save(tmp)
    # SB3 appends ".zip" to a model path that lacks it
    written = tmp if tmp.exists() else tmp.with_name(tmp.name + ".zip")
    written.replace(path)


def _refill(model: Any, steps: int) -> None:
    """Fill ``model``'s (empty) replay buffer with ``steps`` transitions of its own stochastic policy, as
    SB3 stores them (scaled actions, terminal observations), so training resumes on the loaded policy's data
    rather than on a few transitions or on uniform random actions (SB3's warm-up)."""
    model._last_obs = model.env.reset()
    for _ in range(steps):
        action, _ = model.predict(model._last_obs, deterministic=False)
        new_obs, rewards, dones, infos = model.env.step(action)
        model._store_transition(model.replay_buffer, model.policy.scale_action(action), new_obs, rewards, dones,
                                infos)


def train_expert(
    out: str | Path = EXPERT_PATH,
    *,
    env_id: str = ENV_ID,
    algo: str = "sac",
    total_timesteps: int = 150_000,
    seed: int = 0,
    checkpoint_dir: str | Path | None = None,
    checkpoint_every: int = 10_000,
    eval_episodes: int = 5,
    progress_bar: bool = True,
    refill_steps: int = 10_000,
) -> ExpertActor:
    """Train SAC (or TQC from sb3-contrib) on ``env_id`` with stable-baselines3 and export the actor to ``out``.

    Every ``checkpoint_every`` steps the actor is exported, evaluated deterministically on ``eval_episodes``
    episodes (appended to ``progress.jsonl``), and the SB3 model and replay buffer are saved to
    ``checkpoint_dir`` (written beside and renamed, so a kill mid-write keeps the previous checkpoint); calling
    again with the same ``checkpoint_dir`` resumes from the latest checkpoint, so an interrupted run loses at
    most ``checkpoint_every`` steps. SIGINT or SIGTERM (in the main thread) lose nothing: training stops after the
    current environment step, the model and buffer of that step are saved, and KeyboardInterrupt (SIGINT) or
    SystemExit(143) (SIGTERM) is raised; SIGKILL loses up to ``checkpoint_every`` steps. The end of training is
    saved too, so a later call with more steps goes on from it. The replay buffer is the large part of a
    checkpoint (hundreds of MB); a checkpoint folder holding only ``sac_latest.zip`` (a few MB, small enough to keep in version control) also
    resumes: the buffer is refilled with ``refill_steps`` steps of the loaded policy first (a warning says so). The SB3 checkpoint is SB3's own zip and pickle format: resume only from
    checkpoints you wrote; the shipped artifact is the actor's safetensors file.

    Parameters
    ----------
    algo : {"sac", "tqc"}
        SB3's SAC, or sb3-contrib's TQC (truncated quantile critics); both with their defaults and
        ``learning_starts=10_000``, as RL Zoo's MuJoCo recipes.
    """
    import gymnasium as gym
    from stable_baselines3.common.callbacks import BaseCallback

    if algo == "sac":
        from stable_baselines3 import SAC as Algo
    elif algo == "tqc":
        try:
            from sb3_contrib import TQC as Algo
        except ImportError as e:  # pragma: no cover - the il extra installs it
            raise ImportError("algo='tqc' needs sb3-contrib: pip install 'deconf[il]'") from e
    else:
        raise ValueError(f"algo must be 'sac' or 'tqc', got {algo!r}")
    for name, v in (("total_timesteps", total_timesteps), ("checkpoint_every", checkpoint_every),
                    ("refill_steps", refill_steps)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive int, got {v!r}")

    out = Path(out)
    ckpt = Path(checkpoint_dir) if checkpoint_dir is not None else out.parent / "sac_checkpoints"
    ckpt.mkdir(parents=True, exist_ok=True)

    def _evaluate(actor: ExpertActor) -> list[float]:
        env = gym.make(env_id)
        rets = []
        for ep in range(eval_episodes):
            obs, _ = env.reset(seed=10_000 + ep)
            done, total = False, 0.0
            while not done:
                obs, r, term, trunc, _ = env.step(actor.predict(obs))
                total += float(r)
                done = term or trunc
            rets.append(total)
        env.close()
        return rets

    stop: list[int] = []  # signals received; read between environment steps, never mid-update

    def _save(model) -> None:
        _atomic(model.save, ckpt / "sac_latest.zip")
        _atomic(model.save_replay_buffer, ckpt / "replay_latest.pkl")

    class _Checkpoint(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % checkpoint_every == 0:
                actor = actor_from_sb3(self.model)
                actor.save(ckpt / f"actor_{self.num_timesteps:07d}.safetensors")
                _save(self.model)
                if eval_episodes:
                    rets = _evaluate(actor)
                    with open(ckpt / "progress.jsonl", "a") as f:
                        f.write(json.dumps({"steps": self.num_timesteps, "returns": rets,
                                            "mean": float(np.mean(rets))}) + "\n")
            if stop:
                if self.num_timesteps % checkpoint_every:  # (a multiple was saved just above)
                    _save(self.model)
                return False  # ends model.learn
            return True

    env = gym.make(env_id)
    if (ckpt / "sac_latest.zip").exists():
        model = Algo.load(ckpt / "sac_latest.zip", env=env, device="cpu")
        remaining = max(0, total_timesteps - model.num_timesteps)
        if (ckpt / "replay_latest.pkl").exists():
            model.load_replay_buffer(ckpt / "replay_latest.pkl")
        elif remaining:
            warnings.warn(f"{ckpt}: a model checkpoint without its replay buffer; refilling the buffer with "
                          f"{refill_steps} steps of the loaded policy before training resumes", stacklevel=2)
            _refill(model, refill_steps)
        reset = False
    else:
        model = Algo("MlpPolicy", env, seed=seed, learning_starts=10_000, verbose=0, device="cpu")
        remaining, reset = total_timesteps, True
    if remaining:
        with _stop_on_signals(stop):
            model.learn(total_timesteps=remaining, callback=_Checkpoint(), progress_bar=progress_bar,
                        reset_num_timesteps=reset)
        if stop:
            print(f"interrupted at step {model.num_timesteps}: its model and replay buffer are saved in {ckpt}; "
                  "the same call resumes from there", file=sys.stderr)
            if stop[0] == signal.SIGINT:
                raise KeyboardInterrupt
            raise SystemExit(128 + int(stop[0]))
        if model.num_timesteps % checkpoint_every:  # the end, between multiples
            _save(model)
    actor = actor_from_sb3(model)
    actor.save(out)
    return actor
