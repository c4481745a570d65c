"""The bundled Hopper-v5 expert: a SAC actor trained once with stable-baselines3.

The shipped file ``assets/hopper_sac_actor.safetensors`` holds only the actor's weights (an MLP
obs -> 256 -> 256 -> action mean, tanh-squashed), so running the expert needs torch alone. Actors are saved as
deconf files of type ``"expert_actor"`` (:mod:`deconf.io`); the shipped file predates that and is read as the
legacy ``format="deconf.expert"`` (version 1), tensor for tensor as stored.

References
----------
Haarnoja et al. 2018, "Soft Actor-Critic". Raffin et al. 2021, "Stable-Baselines3".
"""

from __future__ import annotations

import json
from pathlib import Path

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


def load_expert(path: str | Path = EXPERT_PATH) -> ExpertActor:
    """Load an expert actor from a safetensors file (no unpickling).

    Raises
    ------
    FileNotFoundError
        If the file is missing.
    ValueError
        If the file is corrupt (damaged bytes, a checksum mismatch, broken metadata or weights that do not fit
        it), not an expert actor, or from an unknown version.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"expert weights not found at {path}; run `deconf train-expert` to make them")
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
    """Copy the actor of a stable-baselines3 SAC model into an :class:`ExpertActor`."""
    pol = sac_model.policy.actor
    obs_dim = sac_model.observation_space.shape[0]
    act_dim = sac_model.action_space.shape[0]
    hidden = tuple(m.out_features for m in pol.latent_pi if isinstance(m, nn.Linear))
    actor = ExpertActor(obs_dim, act_dim, hidden)
    actor.latent_pi.load_state_dict(pol.latent_pi.state_dict())
    actor.mu.load_state_dict(pol.mu.state_dict())
    actor.eval()
    return actor


def train_expert(
    out: str | Path = EXPERT_PATH,
    *,
    total_timesteps: int = 150_000,
    seed: int = 0,
    checkpoint_dir: str | Path | None = None,
    checkpoint_every: int = 10_000,
    progress_bar: bool = True,
) -> ExpertActor:
    """Train SAC on Hopper-v5 with stable-baselines3 and export the actor to ``out``.

    Every ``checkpoint_every`` steps the actor is exported and the SB3 model and replay buffer are saved
    to ``checkpoint_dir``; calling again with the same ``checkpoint_dir`` resumes from the latest
    checkpoint, so an interrupted run loses at most ``checkpoint_every`` steps. Takes about 25-35
    minutes for 150k steps on 2 CPU cores. (The SB3 checkpoint is SB3's own zip format: resume only from
    checkpoints you wrote; the shipped artifact is the actor's safetensors file.)
    """
    import gymnasium as gym
    from stable_baselines3 import SAC
    from stable_baselines3.common.callbacks import BaseCallback

    out = Path(out)
    ckpt = Path(checkpoint_dir) if checkpoint_dir is not None else out.parent / "sac_checkpoints"
    ckpt.mkdir(parents=True, exist_ok=True)

    class _Checkpoint(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % checkpoint_every == 0:
                actor_from_sb3(self.model).save(ckpt / f"actor_{self.num_timesteps:07d}.safetensors")
                self.model.save(ckpt / "sac_latest.zip")
                self.model.save_replay_buffer(ckpt / "replay_latest.pkl")
            return True

    env = gym.make(ENV_ID)
    if (ckpt / "sac_latest.zip").exists() and (ckpt / "replay_latest.pkl").exists():
        model = SAC.load(ckpt / "sac_latest.zip", env=env, device="cpu")
        model.load_replay_buffer(ckpt / "replay_latest.pkl")
        remaining = max(0, total_timesteps - model.num_timesteps)
        reset = False
    else:
        model = SAC("MlpPolicy", env, seed=seed, learning_starts=10_000, verbose=0, device="cpu")
        remaining, reset = total_timesteps, True
    if remaining:
        model.learn(total_timesteps=remaining, callback=_Checkpoint(), progress_bar=progress_bar,
                    reset_num_timesteps=reset)
    actor = actor_from_sb3(model)
    actor.save(out)
    return actor
