"""Two tiny environments for the observation-history baselines (no MuJoCo: a step is a few microseconds).

* :class:`HiddenVelocityEnv` (``deconf/HiddenVelocity-v0``): a point mass whose expert acts on its velocity while
  the learner sees its position only. One frame cannot tell the velocity; two consecutive frames give it
  exactly, so BC on the history (BC-OH) must beat BC on the single observation (BC-SO).
* :class:`ActuatorLeakEnv` (``deconf/ActuatorLeak-v0``): the copycat plant of :mod:`deconf.il.copycat` with one
  more sensor, the actuator's measured effort, a first-order lag of the commanded action. Two consecutive
  effort readings give the previous action exactly, and along expert trajectories the previous action predicts
  the current one far better than the noisy state sensor does: BC-OH copies it, and in closed loop the copycat
  reacts too slowly for the unstable plant. This is the past-action leak that FCA and PALR are built to block.

The dynamics of the point mass (semi-implicit Euler, step ``dt``, white force disturbance ``w_t``):

.. math::

    v_{t+1} = v_t + dt\\,(a_t + w_t), \\qquad x_{t+1} = x_t + dt\\,v_{t+1}, \\qquad o_t = x_t

so ``v_t = (x_t - x_{t-1}) / dt`` exactly. The expert is the PD law ``a_t = -k_p x_t - k_d v_t`` on the full
observation ``[x_t, v_t]``; the learner keeps column 0. Reward ``1 - min(x_{t+1}^2 / x_{max}^2, 1)``; the episode
terminates when ``|x| > x_max``.

The actuator of :class:`ActuatorLeakEnv` is ``e_{t+1} = \\gamma e_t + (1 - \\gamma) a_t`` (``e_0 = 0``), so
``a_{t-1} = (e_t - \\gamma e_{t-1}) / (1 - \\gamma)``; its observation is ``[s_t, o_t, e_t]`` and the learner keeps
columns 1 and 2 (:data:`ACTUATOR_LEAK_COLUMNS`).

References
----------
Wen, Lin, Darrell, Jayaraman & Gao 2020, "Fighting Copycat Agents in Behavioral Cloning from Observation
Histories", NeurIPS.
Seo, Hwang, Yang & Kim 2023, "Regularized Behavior Cloning for Blocking the Leakage of Past Action
Information", NeurIPS.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from deconf.il.copycat import CopycatEnv, CopycatExpert
from deconf.il.validation import check_int, check_number

HIDDEN_VELOCITY_ID = "deconf/HiddenVelocity-v0"
ACTUATOR_LEAK_ID = "deconf/ActuatorLeak-v0"
#: the learner's columns of :class:`HiddenVelocityEnv`: the position only
HIDDEN_VELOCITY_COLUMNS = (0,)
#: the learner's columns of :class:`ActuatorLeakEnv`: the noisy state sensor and the actuator effort
ACTUATOR_LEAK_COLUMNS = (1, 2)


class HiddenVelocityEnv(gym.Env):
    """A point mass under a white force disturbance; observation ``[x_t, v_t]``, action (1,).

    Parameters
    ----------
    dt : float
        Time step.
    disturbance_std : float
        Std of the force disturbance ``w_t``.
    max_steps : int
        Episode length (truncation).
    x_max : float
        Termination threshold on ``|x|``.
    action_bound : float
        Actions are clipped to ``[-action_bound, action_bound]``.

    Raises
    ------
    TypeError
        For a setting that is not a number (``max_steps``: not an integer).
    ValueError
        For a ``dt``, ``x_max`` or ``action_bound`` that is not finite and > 0, a negative or non-finite
        ``disturbance_std``, or ``max_steps`` below 1.
    """

    metadata = {"render_modes": []}

    def __init__(self, dt: float = 0.1, disturbance_std: float = 3.0, max_steps: int = 200, x_max: float = 1.0,
                 action_bound: float = 10.0) -> None:
        self.dt = check_number(dt, "dt", minimum=0.0, strict=True)
        self.disturbance_std = check_number(disturbance_std, "disturbance_std", minimum=0.0)
        self.max_steps = check_int(max_steps, "max_steps", minimum=1)
        self.x_max = check_number(x_max, "x_max", minimum=0.0, strict=True)
        action_bound = check_number(action_bound, "action_bound", minimum=0.0, strict=True)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float64)
        self.action_space = spaces.Box(-action_bound, action_bound, shape=(1,), dtype=np.float32)
        self._x = self._v = 0.0
        self._t = 0

    def _obs(self) -> np.ndarray:
        return np.array([self._x, self._v], dtype=np.float64)

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._x = 0.3 * self.np_random.uniform(-1.0, 1.0)
        self._v = 0.5 * self.np_random.standard_normal()
        self._t = 0
        return self._obs(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0],
                          self.action_space.low[0], self.action_space.high[0]))
        w = self.disturbance_std * self.np_random.standard_normal()
        self._v += self.dt * (a + w)
        self._x += self.dt * self._v
        self._t += 1
        reward = 1.0 - min(self._x**2 / self.x_max**2, 1.0)
        return self._obs(), reward, bool(abs(self._x) > self.x_max), self._t >= self.max_steps, {}


class PDExpert:
    """The PD expert ``a = -k_p x - k_d v`` of :class:`HiddenVelocityEnv` (reads both observation columns).

    Parameters
    ----------
    kp, kd : float
        Gains; the defaults place both closed-loop poles of the continuous system at -4 (critical damping).
    """

    def __init__(self, kp: float = 16.0, kd: float = 8.0) -> None:
        self.kp, self.kd = check_number(kp, "kp"), check_number(kd, "kd")

    def predict(self, obs: np.ndarray) -> np.ndarray:
        """Actions for full observations, (n, 2) -> (n, 1) or (2,) -> (1,).

        Raises
        ------
        TypeError, ValueError
            For observations that are not numbers, or not ``[x, v]`` in their last dim.
        """
        obs = np.asarray(obs)
        if obs.dtype.kind not in "fiub":
            raise TypeError(f"obs must hold real numbers; got dtype {obs.dtype}")
        if obs.ndim == 0 or obs.shape[-1] != 2:
            raise ValueError(f"obs must have 2 columns ([x, v], the full observation of HiddenVelocityEnv); got "
                             f"shape {obs.shape}")
        obs = obs.astype(np.float64, copy=False)
        return (-self.kp * obs[..., :1] - self.kd * obs[..., 1:2]).astype(np.float32)


class ActuatorLeakEnv(CopycatEnv):
    """:class:`~deconf.il.copycat.CopycatEnv` plus the actuator's effort ``e_t``: observation ``[s_t, o_t, e_t]``.

    Parameters
    ----------
    effort_lag : float
        ``gamma`` in [0, 1), the actuator's first-order lag.
    plant_gain, rho, disturbance_std, sensor_std, max_steps, s_max
        As in :class:`~deconf.il.copycat.CopycatEnv`; the defaults here (a less persistent disturbance and a
        noisier sensor than the copycat env's) make the previous action the best single predictor of the
        expert's action on its own trajectories, while a policy that copies it cannot hold the plant.
    """

    def __init__(self, effort_lag: float = 0.5, plant_gain: float = 2.0, rho: float = 0.95,
                 disturbance_std: float = 0.2, sensor_std: float = 0.1, max_steps: int = 100,
                 s_max: float = 1.0) -> None:
        super().__init__(plant_gain=plant_gain, rho=rho, disturbance_std=disturbance_std, sensor_std=sensor_std,
                         max_steps=max_steps, s_max=s_max)
        self.effort_lag = check_number(effort_lag, "effort_lag", minimum=0.0, maximum=1.0, strict_max=True)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float64)
        self._e = 0.0

    def _obs(self) -> np.ndarray:
        return np.append(super()._obs(), self._e)

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        self._e = 0.0
        return super().reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0],
                          self.action_space.low[0], self.action_space.high[0]))
        self._e = self.effort_lag * self._e + (1.0 - self.effort_lag) * a  # read by the _obs() that step returns
        return super().step(action)


def actuator_leak_expert(env_kwargs: dict[str, Any] | None = None) -> CopycatExpert:
    """The dead-beat expert of :class:`ActuatorLeakEnv` (its ``plant_gain`` from ``env_kwargs`` or the default)."""
    if env_kwargs is not None and not isinstance(env_kwargs, dict):
        raise TypeError(f"env_kwargs must be a dict of ActuatorLeakEnv arguments or None; got "
                        f"{type(env_kwargs).__name__}")
    gain = (env_kwargs or {}).get("plant_gain", 2.0)
    return CopycatExpert(plant_gain=check_number(gain, "env_kwargs['plant_gain']", minimum=0.0, strict=True), obs_dim=3)


for _id, _entry in ((HIDDEN_VELOCITY_ID, "deconf.il.toys:HiddenVelocityEnv"),
                    (ACTUATOR_LEAK_ID, "deconf.il.toys:ActuatorLeakEnv")):
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_entry)
