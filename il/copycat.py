"""A tiny synthetic environment where the previous action leaks the expert's action (causal confusion).

Dynamics (scalar, unstable plant, persistent disturbance):

.. math::

    d_t = \\rho d_{t-1} + \\sigma_d \\xi_t, \\qquad s_{t+1} = \\lambda s_t + a_t + d_t, \\qquad
    o_t = s_t + \\sigma_o \\eta_t

The observation is ``[s_t, o_t]``: index 0 is the true state (seen by the expert, dropped for the
learner with :class:`~deconf.il.envs.DropObservationDims` ``(0,)``), index 1 a noisy sensor.
The expert is dead-beat, ``a_t = -lambda s_t``, so along expert trajectories ``a_t = -lambda d_{t-1}``
and ``a_{t-1}`` predicts ``a_t`` with correlation ``rho``: far better than the noisy sensor does.
BC on ``[o_t, a_{t-1}]`` therefore leans on ``a_{t-1}``; run in closed loop, that copycat policy
reacts too slowly for the unstable plant (``lambda > 1``), ``|s|`` blows up and the episode ends early.
BC on ``[o_t]`` alone is noisier on the demonstrations but stabilizes the plant.

Reward ``r_t = 1 - min(s_{t+1}^2, 1)``; the episode terminates when ``|s| > s_max`` and is truncated
after ``max_steps``. No MuJoCo: one step is a few microseconds, so the tests of the mask searches run here.
The expert keeps the plant near 0 for the whole episode; BC on ``[o_t]`` stays up most of the time, and BC on
``[o_t, a_{t-1}]`` falls early.

>>> import gymnasium as gym
>>> from deconf.il.copycat import ENV_ID, LEAK_DROP_DIMS, CopycatExpert
>>> from deconf.il.envs import make_env
>>> from deconf.il.evaluate import evaluate
>>> expert = evaluate(CopycatExpert(), lambda: gym.make(ENV_ID), 3, seed=0)
>>> expert.lengths.tolist()  # the expert is never terminated
[200, 200, 200]
>>> make_env(ENV_ID, drop_dims=LEAK_DROP_DIMS, prev_action=True).observation_space.shape  # [o_t, a_{t-1}]
(2,)

References
----------
de Haan, Jayaraman & Levine 2019, "Causal Confusion in Imitation Learning".
Wen et al. 2020, "Fighting Copycat Agents in Behavioral Cloning from Observation Histories".
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

ENV_ID = "deconf/Copycat-v0"
#: The learner's view of :data:`ENV_ID`: drop the true state (index 0), keep the noisy sensor.
LEAK_DROP_DIMS = (0,)


class CopycatEnv(gym.Env):
    """Unstable scalar plant with a persistent disturbance; observation ``[s_t, o_t]``, action (1,).

    Parameters
    ----------
    plant_gain : float
        ``lambda`` (> 1: unstable without feedback).
    rho : float
        Disturbance autocorrelation.
    disturbance_std : float
        Stationary std of ``d``.
    sensor_std : float
        ``sigma_o``, noise of the sensor ``o_t``.
    max_steps : int
        Episode length (truncation).
    s_max : float
        Termination threshold on ``|s|``.
    """

    metadata = {"render_modes": []}

    def __init__(self, plant_gain: float = 2.0, rho: float = 0.995, disturbance_std: float = 0.2,
                 sensor_std: float = 0.1, max_steps: int = 200, s_max: float = 1.0) -> None:
        for name, v, lo, lo_open in (("plant_gain", plant_gain, 0.0, True), ("disturbance_std", disturbance_std, 0.0, False),
                                     ("sensor_std", sensor_std, 0.0, False), ("s_max", s_max, 0.0, True)):
            if isinstance(v, bool) or not isinstance(v, (int, float, np.number)) or not np.isfinite(v) or (
                    v <= lo if lo_open else v < lo):
                raise ValueError(f"{name} must be a finite number {'>' if lo_open else '>='} {lo}; got {v!r}")
        if isinstance(rho, bool) or not isinstance(rho, (int, float, np.number)) or not 0 <= rho < 1:
            raise ValueError(f"rho must be a number in [0, 1); got {rho!r}")
        if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
            raise ValueError(f"max_steps must be a positive integer; got {max_steps!r}")
        self.plant_gain, self.rho = float(plant_gain), float(rho)
        self.disturbance_std, self.sensor_std = float(disturbance_std), float(sensor_std)
        self.max_steps, self.s_max = int(max_steps), float(s_max)
        self._innov_std = self.disturbance_std * np.sqrt(1.0 - self.rho**2)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)
        bound = self.plant_gain * self.s_max
        self.action_space = spaces.Box(-bound, bound, shape=(1,), dtype=np.float32)
        self._s = self._d = 0.0
        self._t = 0

    def _obs(self) -> np.ndarray:
        o = self._s + self.sensor_std * self.np_random.standard_normal()
        return np.array([self._s, o], dtype=np.float64)

    def true_observation(self) -> np.ndarray:
        """The noise-free observation ``[s_t, s_t]`` (what the expert reads; consumes no randomness)."""
        return np.array([self._s, self._s], dtype=np.float64)

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._s = self.disturbance_std * self.np_random.standard_normal()
        self._d = self.disturbance_std * self.np_random.standard_normal()
        self._t = 0
        return self._obs(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0],
                          self.action_space.low[0], self.action_space.high[0]))
        self._d = self.rho * self._d + self._innov_std * self.np_random.standard_normal()
        self._s = self.plant_gain * self._s + a + self._d
        self._t += 1
        reward = 1.0 - min(self._s**2, 1.0)
        terminated = bool(abs(self._s) > self.s_max)
        truncated = self._t >= self.max_steps
        return self._obs(), reward, terminated, truncated, {}


class CopycatExpert:
    """The dead-beat expert ``a = -lambda * s`` (reads the true state, observation column 0).

    Parameters
    ----------
    plant_gain : float
        Must match the environment's ``plant_gain``.
    obs_dim : int
        Width of the full observations it is given: 2 for the copycat env ``[s_t, o_t]``, 3 for
        :class:`deconf.il.toys.ActuatorLeakEnv`; another width is refused (e.g. the learner's view by mistake).

    Examples
    --------
    >>> import numpy as np
    >>> from deconf.il.copycat import CopycatExpert
    >>> actions = CopycatExpert(plant_gain=2.0).predict(np.array([[0.1, 0.3], [-0.2, 0.0]]))
    >>> actions.shape, np.allclose(actions, [[-0.2], [0.4]])  # -lambda * s_t, whatever the sensor says
    ((2, 1), True)
    """

    def __init__(self, plant_gain: float = 2.0, *, obs_dim: int = 2) -> None:
        from deconf.il.validation import check_int

        self.plant_gain = float(plant_gain)
        self.obs_dim = check_int(obs_dim, "obs_dim", minimum=1)

    def predict(self, obs: np.ndarray) -> np.ndarray:
        """Actions for full observations, (n, obs_dim) -> (n, 1) or (obs_dim,) -> (1,).

        Raises ``ValueError`` for observations of another width (e.g. the learner's view); ``TypeError`` for
        non-numeric ones."""
        from deconf.il.validation import check_array

        arr = check_array(obs, "obs", ndim=(1, 2), min_rows=0, finite=False)
        if arr.shape[-1] != self.obs_dim:
            raise ValueError(f"obs must be full observations of shape (n, {self.obs_dim}) or ({self.obs_dim},) "
                             f"(the true state s_t in column 0); got shape {arr.shape}")
        obs = arr.astype(np.float64, copy=False)
        return (-self.plant_gain * obs[..., :1]).astype(np.float32)


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="deconf.il.copycat:CopycatEnv")
