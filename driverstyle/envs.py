"""``car_following`` as a gymnasium environment over SUMO (libsumo), for RL experts and baselines.

``gymnasium.make("driverstyle/CarFollowing-v0")`` after ``import driverstyle`` (which registers
the id, :func:`driverstyle.register_envs`).

- observation: the policy's features of the ego's current row (:mod:`driverstyle.learn.observation`):
  speed m/s, gap m (200 without a leader), leader speed − speed m/s, has_leader 0/1;
- action: the ego's acceleration, normalised to [−1, 1] as gymnasium recommends (−1 ↦
  ``accel_range[0]``, +1 ↦ ``accel_range[1]`` m/s², linear; :meth:`CarFollowingEnv.to_accel`
  and :meth:`~CarFollowingEnv.to_action` convert); SUMO's speed checks are off, so a collision is
  the agent's own and ends the episode (``terminated``);
- reward (a simple default for RL experts; pass ``reward_fn`` for style shaping as the paper's
  PPO experts had): speed / speed limit per step, −10 on a collision;
- episodes: the scenario's traffic drawn from the reset seed; ``truncated`` after ``duration`` s.

libsumo runs one simulation per process: use one environment per process (gymnasium's
``AsyncVectorEnv`` for several).
"""

from __future__ import annotations

from typing import Callable

import gymnasium
import numpy as np
from gymnasium import spaces

from driverstyle import ENV_ID  # noqa: F401 - the id's home is the package, kept here for importers
from driverstyle.learn.observation import FEATURE_NAMES, features_from_arrays
from driverstyle.scenario import DEFAULT_SCENARIO, load_scenario
from driverstyle.sim.base import FollowerState
from driverstyle.sim.sumo import SumoSim
from driverstyle.types import GAP_RANGE, POLICY_VTYPE_IDM

ACCEL_RANGE = (-9.0, 5.0)  # m/s²: SUMO's emergency deceleration to well above any style's a
COLLISION_REWARD = -10.0


class CarFollowingEnv(gymnasium.Env):
    """The ego of a ``car_following``-type scenario, driven by the agent's accelerations."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        *,
        scenario: str = DEFAULT_SCENARIO,
        duration: float = 20.0,
        accel_range: tuple[float, float] = ACCEL_RANGE,
        reward_fn: Callable[[FollowerState, float], float] | None = None,
    ) -> None:
        self.scenario = load_scenario(scenario)
        self.duration = self.scenario.check_duration(duration)
        self.reward_fn = reward_fn
        self.accel_range = (float(accel_range[0]), float(accel_range[1]))
        self.action_space = spaces.Box(low=-1.0, high=1.0, shape=(1,), dtype=np.float32)
        # speed m/s, gap m, relative speed m/s, has_leader
        self.observation_space = spaces.Box(
            low=np.array([0.0, 0.0, -80.0, 0.0], dtype=np.float32),
            high=np.array([80.0, GAP_RANGE, 80.0, 1.0], dtype=np.float32),
            dtype=np.float32,
        )
        self.feature_names = FEATURE_NAMES
        self._sim: SumoSim | None = None
        self._state: FollowerState | None = None

    def to_accel(self, action) -> float:
        """The acceleration (m/s²) of a normalised action (clipped to [−1, 1])."""
        a = float(np.clip(np.asarray(action, dtype=np.float64).reshape(-1)[0], -1.0, 1.0))
        low, high = self.accel_range
        return low + (a + 1.0) * 0.5 * (high - low)

    def to_action(self, accel: float) -> np.ndarray:
        """The normalised action of an acceleration (m/s²); the inverse of :meth:`to_accel`."""
        low, high = self.accel_range
        return np.array([np.clip(2.0 * (accel - low) / (high - low) - 1.0, -1.0, 1.0)], dtype=np.float32)

    def _obs(self, state: FollowerState) -> np.ndarray:
        obs = features_from_arrays(np.nan_to_num(state.speed), state.gap, state.leader_speed)[0]
        return np.clip(obs, self.observation_space.low, self.observation_space.high)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if self._sim is None:
            self._sim = SumoSim(self.scenario)
        # The episode's traffic (and SUMO's --seed) come from the env's seeded generator.
        episode_seed = int(self.np_random.integers(2**31))
        spec = self.scenario.sample_episode(np.random.default_rng(episode_seed), ego_idm=POLICY_VTYPE_IDM,
                                            duration=self.duration, seed=episode_seed)
        self._state = self._sim.reset(spec, controlled=True)
        self._steps = 0
        return self._obs(self._state), {"t": self._state.t, "seed": episode_seed}

    def step(self, action):
        if self._sim is None or self._state is None:
            raise RuntimeError("call reset() before step()")
        accel = self.to_accel(action)
        state = self._sim.step(np.array([accel]))
        self._steps += 1
        collided = bool(state.collided[0])
        if self.reward_fn is not None:
            reward = float(self.reward_fn(state, accel))
        else:
            reward = COLLISION_REWARD if collided else float(state.speed[0] / self.scenario.speed_limit)
        truncated = self._steps >= int(round(self.duration / self.scenario.step_length))
        self._state = state
        info = {"t": state.t, "accel": accel, "collision": collided}
        return self._obs(state), reward, collided, truncated and not collided, info

    def close(self) -> None:
        if self._sim is not None:
            self._sim.close()
            self._sim = None
        self._state = None
