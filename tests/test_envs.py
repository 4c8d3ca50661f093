"""car_following as a gymnasium environment over SUMO."""

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from driverstyle.envs import ENV_ID, CarFollowingEnv, register_envs


def test_passes_gymnasiums_env_checker_without_warnings():
    env = CarFollowingEnv(duration=3.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, skip_render_check=True)
    env.close()
    env.close()  # idempotent


def test_registered_id_and_seeded_resets_give_identical_episodes():
    register_envs()
    runs = []
    for _ in range(2):
        env = gymnasium.make(ENV_ID, duration=2.0)
        obs, _ = env.reset(seed=7)
        trace = [obs]
        for k in range(20):
            obs, reward, terminated, truncated, _ = env.step(np.array([0.5 if k < 10 else -0.5], dtype=np.float32))
            trace.append(obs)
        assert truncated and not terminated
        env.close()
        runs.append(np.array(trace))
    np.testing.assert_array_equal(runs[0], runs[1])
    env = gymnasium.make(ENV_ID, duration=2.0)
    _, seven = env.reset(seed=7)
    _, eight = env.reset(seed=8)
    assert seven["seed"] != eight["seed"]  # another reset seed, other traffic
    env.close()


def test_the_action_is_the_egos_acceleration():
    env = CarFollowingEnv(duration=2.0)
    obs, _ = env.reset(seed=1)
    speed = obs[0]
    action = env.to_action(2.0)
    assert env.to_accel(action) == pytest.approx(2.0, abs=1e-6)
    obs, *_ = env.step(action)
    assert obs[0] == pytest.approx(speed + 0.2, abs=1e-4)  # 2 m/s² for 0.1 s
    obs2, *_ = env.step(np.array([99.0], dtype=np.float32))  # clipped to +1: the range's top, 5 m/s²
    assert obs2[0] == pytest.approx(obs[0] + 0.5, abs=1e-4)
    env.close()
