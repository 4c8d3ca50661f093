"""MOBIL decisions on hand-built situations, and MOBIL over SUMO."""

import numpy as np
import pytest

from driverstyle.scenario import MobilParams, load_scenario
from driverstyle.sim.base import TrafficState, run_episode
from driverstyle.sim.mobil import mobil_decisions
from driverstyle.styles import BUILTIN_STYLES

IDM = dict(idm_accel=1.5, idm_decel=2.5, idm_tau=1.5, idm_min_gap=2.5, idm_delta=4.0)


def traffic(rows):
    """rows: (lane, front position m, speed m/s, desired speed m/s)."""
    lane, pos, speed, v0 = (np.array(c, dtype=float) for c in zip(*rows))
    n = len(rows)
    return TrafficState(
        lane=lane.astype(int), position=pos, speed=speed, length=np.full(n, 5.0),
        idm_desired_speed=v0, **{k: np.full(n, v) for k, v in IDM.items()},
    )


def test_blocked_vehicle_changes_to_a_free_lane_when_the_gain_exceeds_the_threshold():
    # Vehicle 0 (v0 30) is stuck 25 m behind a 20 m/s truck in lane 0; lane 1 is empty.
    state = traffic([(0, 100.0, 25.0, 30.0), (0, 130.0, 20.0, 20.0)])
    movers, lanes = mobil_decisions(state, np.array([0]), MobilParams(min_acc_gain=0.2), n_lanes=2)
    assert movers.tolist() == [0] and lanes.tolist() == [1]


def test_no_change_when_the_gain_is_below_the_threshold():
    state = traffic([(0, 100.0, 25.0, 30.0), (0, 130.0, 20.0, 20.0)])
    # The gain here is a few m/s²; a 20 m/s² threshold must stop it.
    movers, _ = mobil_decisions(state, np.array([0]), MobilParams(min_acc_gain=20.0), n_lanes=2)
    assert movers.size == 0


def test_no_change_in_front_of_a_follower_that_would_have_to_brake_hard():
    # Same as above, but a fast vehicle is 8 m behind in lane 1: it would brake far beyond b_safe.
    state = traffic([(0, 100.0, 25.0, 30.0), (0, 130.0, 20.0, 20.0), (1, 87.0, 30.0, 30.0)])
    movers, _ = mobil_decisions(state, np.array([0]), MobilParams(), n_lanes=2)
    assert movers.size == 0
    # Far behind, the same follower is no obstacle.
    state = traffic([(0, 100.0, 25.0, 30.0), (0, 130.0, 20.0, 20.0), (1, 20.0, 30.0, 30.0)])
    movers, _ = mobil_decisions(state, np.array([0]), MobilParams(), n_lanes=2)
    assert movers.tolist() == [0]


def test_two_vehicles_never_merge_into_the_same_gap_in_one_instant():
    # Vehicles 0 (lane 0) and 1 (lane 2) are both blocked and side by side; lane 1 is empty.
    state = traffic([
        (0, 100.0, 25.0, 30.0), (0, 125.0, 18.0, 18.0),
        (2, 101.0, 25.0, 30.0), (2, 126.0, 18.0, 18.0),
    ])
    movers, lanes = mobil_decisions(state, np.array([0, 2]), MobilParams(), n_lanes=3)
    assert len(movers) == 1 and lanes.tolist() == [1]


def test_no_change_off_the_road():
    state = traffic([(0, 100.0, 25.0, 30.0), (0, 130.0, 20.0, 20.0)])
    movers, _ = mobil_decisions(state, np.array([0]), MobilParams(), n_lanes=1)
    assert movers.size == 0


@pytest.fixture(scope="module")
def scenario():
    return load_scenario()


def test_background_changes_lanes_in_sumo_and_never_forces_hard_braking(scenario):
    from driverstyle.sim.sumo import SumoSim

    counts, follower_acc = [], []
    with SumoSim(scenario) as sim:
        for seed in range(4):
            spec = scenario.sample_episode(
                np.random.default_rng(seed), ego_idm=BUILTIN_STYLES["keep_speed"].prototype, duration=10.0, seed=seed
            )
            table = run_episode(sim, spec)
            counts.append(sim.lane_changes)
            follower_acc += [acc for *_, acc in sim.lane_change_log]
            assert (table["lane"] == scenario.raw["ego"]["lane"]).all()  # the ego never changes lanes
    assert sum(counts) > 0
    # Read from SUMO one step after each change; MOBIL checked the limit at decision time.
    assert min(follower_acc) >= -(scenario.mobil.max_braking_imposed + 0.3)


def test_sumo_itself_changes_no_lane_when_mobil_never_asks(scenario):
    import libsumo

    from driverstyle.sim.sumo import SumoSim

    spec = scenario.sample_episode(np.random.default_rng(3), ego_idm=BUILTIN_STYLES["keep_speed"].prototype, duration=10.0, seed=3)
    with SumoSim(scenario, mobil=MobilParams(min_acc_gain=1e6)) as sim:
        sim.reset(spec)
        start = {v.vehicle_id: v.lane for v in spec.vehicles}
        for _ in range(100):
            sim.step()
            for vid in libsumo.vehicle.getIDList():
                assert libsumo.vehicle.getLaneIndex(vid) == start[vid], vid
        assert sim.lane_changes == 0
