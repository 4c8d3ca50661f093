"""Leader replay in SUMO: the record drives the leader, a model drives the follower."""

import numpy as np
import pandas as pd
import pytest

from driverstyle.generate import generate
from driverstyle.replay import leader_replay, replay_metrics, replay_segments
from driverstyle.scenario import load_scenario
from driverstyle.sim.base import run_episode
from driverstyle.types import DriverstyleError, IDMParams


@pytest.fixture(scope="module")
def demos():
    return generate(drivers_per_style=1, episodes=2, duration=10.0, seed=11, progress=False).table


def test_the_leader_replays_its_record_exactly():
    from driverstyle.sim.sumo import SumoSim

    sc = load_scenario("leader_replay")
    t = np.arange(0, 20.01, 0.1)
    profile = 20 + 5 * np.sin(t / 3)
    spec = sc.replay_episode(follower_idm=IDMParams(1.5, 2.5, 1.5, 2.0, 30.0), speed=20, gap=30, leader_speeds=profile)
    with SumoSim(sc) as sim:
        rows = run_episode(sim, spec, tracked=("ego", "leader"))
    leader = rows[rows["vehicle"] == "leader"]["speed"].to_numpy()
    np.testing.assert_allclose(leader, profile[: len(leader)], atol=1e-9)


def test_the_true_idm_reproduces_sumo_demonstrations_and_a_wrong_one_does_not(demos):
    truth = {d: IDMParams.from_columns(g.iloc[0]) for d, g in demos.groupby("driver_id")}
    exact = replay_metrics(leader_replay(demos, idm=truth, progress=False))
    assert (exact["spacing_rmse"] < 0.05).all(), exact
    wrong = {d: IDMParams(accel=p.accel, decel=p.decel, tau=p.tau * 1.5, min_gap=p.min_gap, desired_speed=p.desired_speed) for d, p in truth.items()}
    off = replay_metrics(leader_replay(demos, idm=wrong, progress=False))
    assert (off["spacing_rmse"] > 10 * exact["spacing_rmse"] + 0.3).all(), off


def test_a_cut_in_splits_the_episode_and_short_stretches_are_dropped():
    n = 200
    t = np.arange(n) * 0.1
    gap = 40.0 + np.zeros(n)
    gap[120:] = 15.0  # somebody cut in at t = 12 s
    table = pd.DataFrame({"driver_id": "d", "episode_id": "e", "t": t, "position": t * 20, "lane": 0,
                          "speed": 20.0, "accel": 0.0, "gap": gap, "leader_speed": 20.0})
    segments = replay_segments(table)
    assert [(s.t0, len(s.gap)) for s in segments] == [(0.0, 120), (12.0, 80)]
    assert [len(s.gap) for s in replay_segments(table, min_duration=10.0)] == [120]


def test_replay_needs_one_model_and_a_leader(demos):
    with pytest.raises(DriverstyleError, match="either a model or IDM"):
        leader_replay(demos)
    with pytest.raises(DriverstyleError, match="nothing to replay"):
        leader_replay(demos.assign(gap=np.nan, leader_speed=np.nan), idm={})
