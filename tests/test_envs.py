"""car_following as a gymnasium environment over SUMO."""

import re
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from driverstyle.envs import ENV_ID, CarFollowingEnv

README = Path(__file__).resolve().parents[1] / "README.md"


def test_passes_gymnasiums_env_checker_without_warnings():
    env = CarFollowingEnv(duration=3.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, skip_render_check=True)
    env.close()
    env.close()  # idempotent


def _readme_gymnasium_example() -> str:
    section = README.read_text().split("## A gymnasium environment over SUMO", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 1, "the README's gymnasium section has one python example"
    return blocks[0]


def test_the_readmes_gymnasium_lines_work_in_a_fresh_interpreter():
    # A fresh interpreter: nothing registered by this test process (or by another test) helps.
    code = _readme_gymnasium_example()
    assert 'gymnasium.make("driverstyle/CarFollowing-v0"' in code
    done = subprocess.run([sys.executable, "-c", code + "\nprint('speed', obs[0], 'reward', reward)"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("speed ")


def test_import_driverstyle_registers_cheaply_and_a_reimport_is_harmless():
    code = (
        "import sys, importlib, gymnasium, driverstyle\n"
        "assert driverstyle.ENV_ID in gymnasium.registry\n"
        "heavy = [m for m in ('torch', 'libsumo', 'pandas', 'driverstyle.envs') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
        "importlib.reload(driverstyle); driverstyle.register_envs()\n"
        "print(sorted(k for k in gymnasium.registry if k.startswith('driverstyle/')))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "['driverstyle/CarFollowing-v0']" and "already" not in done.stderr


def test_registered_id_and_seeded_resets_give_identical_episodes():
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
