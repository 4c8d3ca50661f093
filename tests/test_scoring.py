"""One scoring rule for every leader replay: all rows after the given first, a crash never helps."""

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
import torch

from driverstyle.calibrate import _Batch
from driverstyle.generate import generate
from driverstyle.learn.finetune import ReplayBatch, replay_errors, replay_row_errors
from driverstyle.learn.model import TrainConfig
from driverstyle.learn.train import train
from driverstyle.replay import leader_replay, replay_metrics
from driverstyle.segments import COLLISION_SPACING_ERROR, replay_segments, stretch_rmse
from driverstyle.types import IDMParams

DT = 0.1


def _stretch(*, gap0: float, brake_at: float = 5.0, brake: float = 50.0, duration: float = 10.0, driver: str = "d0") -> pd.DataFrame:
    """A recorded stretch: the leader at 20 m/s brakes at ``brake`` m/s² to a stop at ``brake_at``
    s; the recorded follower mirrors the leader's speed, so the recorded gap stays ``gap0``."""
    t = np.round(np.arange(0.0, duration + 1e-9, DT), 9)
    lead = np.maximum(0.0, 20.0 - brake * np.maximum(0.0, t - brake_at))
    gap = np.full(len(t), gap0)
    return pd.DataFrame({"driver_id": driver, "episode_id": f"{driver}-ep", "t": t, "position": 20.0 * t, "lane": 0,
                         "speed": lead, "accel": np.r_[np.diff(lead) / DT, 0.0], "gap": gap, "leader_speed": lead})


def test_a_crash_halfway_scores_worse_than_trailing_at_twice_the_gap():
    obs_gap = np.full(101, 30.0)
    obs_speed = np.full(101, 20.0)
    crash = np.r_[np.linspace(30.0, -1.0, 51), np.full(50, -5.0)]  # closes in and overlaps at the half
    trail = 2.0 * obs_gap
    trail[0] = obs_gap[0]  # both start from the recorded state
    crash_rmse, _, crash_hit = stretch_rmse(crash, obs_speed, obs_gap, obs_speed)
    trail_rmse, _, trail_hit = stretch_rmse(trail, obs_speed, obs_gap, obs_speed)
    assert crash_hit and not trail_hit
    assert crash_rmse > trail_rmse
    # The torch rule (fine-tuning, identify --method replay) is the same function of the rows.
    batch = ReplayBatch.from_arrays([(obs_speed, obs_gap, obs_speed)] * 2)
    sim_gap = torch.as_tensor(np.stack([crash, trail]), dtype=torch.float32)
    spacing, _ = replay_row_errors(batch.speed, sim_gap, batch)
    torch_rmse = torch.sqrt(spacing.sum(dim=1) / batch.mask.sum(dim=1)).numpy()
    np.testing.assert_allclose(torch_rmse, [crash_rmse, trail_rmse], rtol=1e-5)
    # A SUMO-style frame (rows 1 …, NaN after the crash, collision flag) scores the same.
    hit = np.maximum.accumulate(crash < 0)
    frame = pd.DataFrame({"driver_id": "d", "segment": "s", "t": np.arange(1, 101) * DT, "gap": np.where(hit, np.nan, crash)[1:],
                          "speed": obs_speed[1:], "obs_gap": obs_gap[1:], "obs_speed": obs_speed[1:], "collision": hit[1:]})
    assert replay_metrics(frame).loc["d", "spacing_rmse"] == pytest.approx(crash_rmse)


def test_the_first_row_is_not_scored_and_the_last_is():
    obs = np.full(11, 10.0)
    off_last = obs.copy()
    off_last[-1] = 13.0
    assert stretch_rmse(off_last, obs, obs, obs)[0] == pytest.approx(np.sqrt(9.0 / 10))
    off_first = obs.copy()
    off_first[0] = 13.0
    assert stretch_rmse(off_first, obs, obs, obs)[0] == 0.0


@pytest.mark.parametrize("gap0, brake, crashes", [(30.0, 2.0, False), (8.0, 50.0, True)])
def test_numpy_and_sumo_replays_give_one_score(gap0, brake, crashes):
    table = _stretch(gap0=gap0, brake=brake)
    idm = IDMParams(accel=1.5, decel=2.0, tau=0.3, min_gap=1.0, desired_speed=30.0)
    sumo = replay_metrics(leader_replay(table, idm={"d0": idm}, progress=False)).loc["d0"]
    assert bool(sumo["collisions"]) == crashes
    batch = _Batch(replay_segments(table))
    numpy_rmse = batch.rmse(np.array([[idm.accel], [idm.decel], [idm.tau], [idm.min_gap], [idm.desired_speed], [idm.delta]]))[0]
    assert numpy_rmse == pytest.approx(sumo["spacing_rmse"], rel=1e-3, abs=1e-3)
    if crashes:
        assert sumo["spacing_rmse"] > 0.5 * COLLISION_SPACING_ERROR  # crashed before the half: most rows count 200 m


def test_torch_and_sumo_replays_give_one_score_for_a_policy():
    demos = generate(drivers_per_style=1, episodes=1, duration=10.0, seed=3, progress=False).table
    model = train(demos, config=TrainConfig(epochs=2, shared_sizes=(16,), policy_sizes=(16,), style_dim=2, seed=0), progress=False)
    driver = model.driver_ids[0]
    table = pd.concat([_stretch(gap0=30.0, brake=2.0, driver=driver), _stretch(gap0=6.0, brake_at=2.0, driver=driver).assign(episode_id="crash")])
    sumo = leader_replay(table, model=model, progress=False)
    assert sumo.groupby("segment")["collision"].any().to_dict() == {"crash@0": True, f"{driver}-ep@0": False}
    spacing, _ = replay_errors(model, table)
    _same_scores(sumo, spacing, driver)
    # A driver shrunk towards the population policy is replayed alike in torch and in SUMO.
    shrunk = replace(model, driver_weights=np.full(len(model.driver_ids), 0.5))
    shrunk_spacing, _ = replay_errors(shrunk, table)
    assert not np.allclose(shrunk_spacing.to_numpy(), spacing.to_numpy())  # the weight does act
    _same_scores(leader_replay(table, model=shrunk, progress=False), shrunk_spacing, driver)


def _same_scores(sumo, spacing, driver):
    for episode, rows in sumo.assign(episode_id=sumo["segment"].str.split("@").str[0]).groupby("episode_id"):
        expected = replay_metrics(rows).loc[driver, "spacing_rmse"]
        assert spacing.loc[(driver, episode), driver] == pytest.approx(expected, rel=1e-3, abs=1e-2)
