"""The highway-env adapter: agreement with SUMO, the table's conventions, and its edges."""

from dataclasses import replace

import numpy as np
import pytest

from driverstyle.scenario import EpisodeSpec, VehicleSpec, load_scenario
from driverstyle.sim.base import run_episode
from driverstyle.sim.highway import ACCEL_RANGE, HighwaySim, NativeHighwaySim
from driverstyle.sim.sumo import SumoSim
from driverstyle.types import DriverstyleError, IDMParams, SimulationError

EXPERT = IDMParams(accel=1.5, decel=2.5, tau=1.5, min_gap=2.0, desired_speed=30.0)
DT = 0.1


@pytest.fixture(scope="module")
def replay():
    return load_scenario("leader_replay")


@pytest.fixture(scope="module")
def highway():
    return load_scenario("car_following")


def leader_profile(duration: float = 60.0) -> np.ndarray:
    """15–30 m/s sinusoid, a hard brake (−6 m/s²) at 40 s down to 2 m/s, then a 2 m/s² recovery."""
    t = np.arange(0.0, duration + DT / 2, DT)
    v = 22.5 + 7.5 * np.sin(2 * np.pi * t / 20)
    k = int(round(40 / DT))
    v[k:] = np.maximum(v[k] - 6.0 * (t[k:] - t[k]), 2.0)
    k2 = int(round(44 / DT))
    v[k2:] = np.minimum(v[k2] + 2.0 * (t[k2:] - t[k2]), 25.0)
    return v


def hand_spec(vehicles, *, duration=2.0, leader_speeds=None) -> EpisodeSpec:
    """vehicles: (id, lane, front position m, speed m/s, length m)."""
    specs = tuple(
        VehicleSpec(vid, vid if vid in ("ego", "leader") else "background", lane, pos, speed, length, EXPERT, False)
        for vid, lane, pos, speed, length in vehicles
    )
    return EpisodeSpec(seed=1, duration=duration, step_length=DT, vehicles=specs, leader_speeds=leader_speeds)


def test_expert_replay_gap_agrees_with_sumo(replay):
    profile = leader_profile()
    spec = replay.replay_episode(follower_idm=EXPERT, speed=22.0, gap=30.0, leader_speeds=profile)
    with SumoSim(replay) as sim:
        sumo = run_episode(sim, spec)
    with HighwaySim(replay) as sim:
        hw = run_episode(sim, spec, tracked=("ego", "leader"))
    ego, leader = hw[hw["vehicle"] == "ego"], hw[hw["vehicle"] == "leader"]
    np.testing.assert_allclose(leader["speed"], profile[: len(leader)], atol=1e-12)  # the record, exactly
    assert len(ego) == len(sumo) == 600 and not ego["collision"].any()
    assert ego["gap"].min() < 25.0 and ego["speed"].min() < 10.0  # the brake was felt
    rmse = float(np.sqrt(np.mean((ego["gap"].to_numpy() - sumo["gap"].to_numpy()) ** 2)))
    print(f"expert replay, 60 s: follower gap RMSE SUMO vs highway-env = {rmse:.3g} m")
    assert rmse <= 0.5
    assert rmse < 1e-6  # both integrate SUMO's IDM update in SUMO's order


def test_gap_is_bumper_to_bumper_and_commands_arrive_unscaled(highway):
    # Ego 4 m long in the rightmost lane; its leader 12 m long; a closer car in the lane to its left.
    spec = hand_spec([("ego", 0, 100.0, 20.0, 4.0), ("leader", 0, 160.0, 20.0, 12.0), ("bg0", 1, 120.0, 20.0, 5.0),
                      ("bg1", 2, 300.0, 20.0, 5.0)])
    commands = [1.3, -2.7, 0.0, 4.9, -8.5, 2.2]
    with HighwaySim(highway) as sim:
        # Tracked out of the spec's order: accelerations follow ``tracked``.
        state = sim.reset(spec, tracked=("bg1", "ego"), controlled=True)
        assert state.lane.tolist() == [2, 0]
        # highway-env numbers lanes from the left: its rightmost lane has the highest index.
        assert sim._env.road.vehicles[0].lane_index[2] == highway.lanes - 1
        assert state.gap[1] == pytest.approx(160.0 - 12.0 - 100.0, abs=1e-9)
        assert np.isnan(state.gap[0])  # nobody ahead of bg1 within 200 m
        for a in commands:
            nxt = sim.step(np.array([0.0, a]))
            assert nxt.speed[1] == pytest.approx(max(0.0, state.speed[1] + a * DT), abs=1e-9)
            assert nxt.position[1] == pytest.approx(state.position[1] + nxt.speed[1] * DT, abs=1e-9)
            assert nxt.speed[0] == pytest.approx(20.0, abs=1e-9)
            state = nxt
        # The leader is IDM-driven (v0 30 m/s): compare with its own position, read directly.
        leader = sim._env.road.vehicles[1]
        front_bumper = leader.position[0] + leader.LENGTH / 2
        assert state.gap[1] == pytest.approx(front_bumper - 12.0 - (100.0 + state.position[1]), abs=1e-9)
        assert state.leader_speed[1] == pytest.approx(leader.speed)
        assert sim.clipped_commands == 0
        clipped = sim.step(np.array([0.0, ACCEL_RANGE[0] - 5.0]))  # highway-env saturates at the range
        assert clipped.speed[1] == pytest.approx(max(0.0, state.speed[1] + ACCEL_RANGE[0] * DT), abs=1e-9)
        assert sim.clipped_commands == 1


def test_vectorised_neighbours_equal_highway_envs_own(highway):
    from highway_env.road.road import Road

    spec = highway.sample_episode(np.random.default_rng(5), ego_idm=EXPERT, seed=5)
    changing = 0
    with HighwaySim(highway) as sim:
        sim.reset(spec)
        road = sim._env.road
        for step in range(120):
            sim.step()
            if step % 20:
                continue
            changing += sum(v.lane_index != v.target_lane_index for v in road.vehicles)
            for v in road.vehicles:
                for lane in road.network.all_side_lanes(v.lane_index):
                    assert road.neighbour_vehicles(v, lane) == Road.neighbour_vehicles(road, v, lane)
    assert changing > 0  # the comparison saw vehicles between two lanes


def test_free_car_following_episodes_agree_with_sumo(highway):
    # The ego is an IDM expert in both; the background's lane changes differ between the two
    # simulators (see the module docstring), so single episodes with a cut-in differ more.
    specs = [highway.sample_episode(np.random.default_rng(s), ego_idm=EXPERT, seed=s) for s in range(4)]
    runs = {}
    for name, cls in (("sumo", SumoSim), ("highway-env", HighwaySim)):
        with cls(highway) as sim:
            runs[name] = [run_episode(sim, spec) for spec in specs]
            assert sim.lane_changes > 0
    stats = {}
    for name, episodes in runs.items():
        assert [len(e) for e in episodes] == [200] * 4
        stats[name] = [(e["speed"].mean(), e["gap"].mean()) for e in episodes]
        print(f"{name}: avg speed / mean gap per episode", [f"{v:.2f} m/s {g:.1f} m" for v, g in stats[name]])
    (v_s, g_s), (v_h, g_h) = (np.mean(stats[k], axis=0) for k in ("sumo", "highway-env"))
    print(f"over 4 episodes: sumo {v_s:.2f} m/s {g_s:.2f} m; highway-env {v_h:.2f} m/s {g_h:.2f} m")
    assert v_h == pytest.approx(v_s, rel=0.05) and g_h == pytest.approx(g_s, rel=0.05)


def test_no_reversing(replay):
    # The leader stops at t = 3 s and stays; a commanded full brake and an IDM expert both stop.
    profile = np.r_[np.linspace(10.0, 0.0, 31), np.zeros(70)]
    spec = replay.replay_episode(follower_idm=EXPERT, speed=10.0, gap=20.0, leader_speeds=profile)
    with HighwaySim(replay) as sim:
        braked = run_episode(sim, spec, controller=lambda s: np.full(len(s.speed), ACCEL_RANGE[0]))
        expert = run_episode(sim, spec)
    for rows in (braked, expert):
        assert (rows["speed"] >= 0).all() and (np.diff(rows["position"]) >= 0).all()
    assert braked["speed"].iloc[-1] == 0.0 and expert["speed"].iloc[-1] < 0.05


def test_close_is_idempotent_and_a_closed_sim_refuses(replay):
    spec = replay.replay_episode(follower_idm=EXPERT, speed=20.0, gap=30.0, leader_speeds=np.full(11, 20.0))
    with HighwaySim(replay) as sim:
        assert len(run_episode(sim, spec)) == 10
    sim.close()
    sim.close()
    with pytest.raises(DriverstyleError, match="closed"):
        sim.reset(spec)


def test_a_step_highway_env_cannot_run_is_refused(replay):
    with pytest.raises(SimulationError) as err:
        HighwaySim(replace(replay, step_length=0.3))
    assert "0.3 s" in str(err.value) and "\n" not in str(err.value)
    spec = replay.replay_episode(follower_idm=EXPERT, speed=20.0, gap=30.0, leader_speeds=np.full(11, 20.0))
    with HighwaySim(replay) as sim, pytest.raises(SimulationError, match="0.3 s"):
        sim.reset(replace(spec, step_length=0.3, duration=3.0, leader_speeds=None))


# --------------------------------------------------------------------------------------------
# Native mode: highway-env as highway-env drives it
# --------------------------------------------------------------------------------------------


def test_native_mode_is_highway_envs_own_traffic_kinematics_and_neighbours(highway):
    from highway_env.road.road import Road
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.kinematics import Vehicle

    spec = highway.sample_episode(np.random.default_rng(3), ego_idm=EXPERT, seed=3)
    commands = [1.3, -2.7, 0.0, 4.9]
    with NativeHighwaySim(highway) as sim:
        state = sim.reset(spec, controlled=True)
        road = sim._env.road
        ego, others = road.vehicles[0], road.vehicles[1:]
        assert sim.simulation_hz == 20 and sim._env.config["simulation_frequency"] == 20
        assert type(road).neighbour_vehicles is Road.neighbour_vehicles  # nothing swapped in
        assert type(ego).step is Vehicle.step and not isinstance(ego, IDMVehicle)
        for v, vs in zip(others, spec.vehicles[1:]):
            assert isinstance(v, IDMVehicle) and type(v).act is IDMVehicle.act and type(v).acceleration is IDMVehicle.acceleration
            # highway-env's class-level IDM, not the spec's (a 1.5, b 2.5, T 1.5, s0 2.5 m)
            assert (v.COMFORT_ACC_MAX, v.COMFORT_ACC_MIN, v.DISTANCE_WANTED) == (3.0, -5.0, 10.0)
            assert 3.5 <= v.DELTA <= 4.5 and v.target_speed == vs.idm.desired_speed
        for a in commands:
            nxt = sim.step(np.array([a]))
            # highway-env's forward Euler over two 0.05-s sub-steps (move with the old speed, then
            # speed += a·h): x += v·dt + a·dt²/4; SUMO's order would give v·dt + a·dt².
            assert nxt.speed[0] == pytest.approx(state.speed[0] + a * DT, abs=1e-9)
            assert nxt.position[0] - state.position[0] == pytest.approx(state.speed[0] * DT + a * DT**2 / 4, abs=1e-9)
            front, _ = Road.neighbour_vehicles(road, ego)
            assert nxt.gap[0] == pytest.approx(front.position[0] - ego.position[0] - (front.LENGTH + ego.LENGTH) / 2, abs=1e-9)
            state = nxt
        assert sim.clipped_commands == sim.floored_commands == 0
        nxt = sim.step(np.array([ACCEL_RANGE[1] + 2.0]))  # ContinuousAction saturates at the range
        assert nxt.speed[0] == pytest.approx(state.speed[0] + ACCEL_RANGE[1] * DT, abs=1e-9) and sim.clipped_commands == 1
        while nxt.speed[0] > 0.5:
            nxt = sim.step(np.array([-8.0]))
        nxt = sim.step(np.array([-8.0]))  # a brake that would reverse (highway-env's MIN_SPEED is −40 m/s)
        assert nxt.speed[0] == 0.0 and sim.floored_commands == 1


def test_native_expert_replay_differs_from_sumo_visibly_and_the_matched_mode_does_not(replay):
    profile = leader_profile()
    spec = replay.replay_episode(follower_idm=EXPERT, speed=22.0, gap=30.0, leader_speeds=profile)
    with SumoSim(replay) as sim:
        sumo = run_episode(sim, spec)["gap"].to_numpy()
    gaps = {}
    for cls in (HighwaySim, NativeHighwaySim):
        with cls(replay) as sim:
            rows = run_episode(sim, spec, tracked=("ego", "leader"))
        ego, leader = rows[rows["vehicle"] == "ego"], rows[rows["vehicle"] == "leader"]
        assert len(ego) == 600 and not ego["collision"].any()
        # The leader replays the record in both modes (native: highway-env integrates it).
        np.testing.assert_allclose(leader["speed"], profile[:600], atol=1e-9)
        gaps[cls.name] = ego["gap"].to_numpy()
    rmse = {k: float(np.sqrt(np.mean((g - sumo) ** 2))) for k, g in gaps.items()}
    print(f"expert replay, 60 s, follower gap RMSE vs SUMO: matched {rmse['highway-env']:.3g} m, native {rmse['highway-env-native']:.3g} m")
    assert rmse["highway-env"] < 1e-9
    assert 0.2 < rmse["highway-env-native"] < 3.0  # highway-env's IDM law and Euler at 20 Hz: close, not equal


def test_native_free_episodes_are_sane(highway):
    specs = [highway.sample_episode(np.random.default_rng(s), ego_idm=EXPERT, seed=s) for s in range(2)]
    runs = {}
    for cls in (SumoSim, NativeHighwaySim):
        with cls(highway) as sim:
            runs[cls.name] = [run_episode(sim, spec) for spec in specs]
            assert sim.lane_changes > 0  # highway-env's own MOBIL changes lanes
    for sumo, native in zip(runs["sumo"], runs["highway-env-native"]):
        assert len(native) == 200 and not native["collision"].any()
        assert np.isfinite(native[["position", "speed", "gap", "accel"]].to_numpy()).all()
        assert (native["speed"] >= 0).all() and (np.diff(native["position"]) > 0).all()
        assert native["speed"].mean() == pytest.approx(sumo["speed"].mean(), rel=0.1)
        assert native["gap"].mean() == pytest.approx(sumo["gap"].mean(), rel=0.2)
    # Same initial traffic, different laws: the episodes are not the same.
    assert not np.allclose(runs["sumo"][0]["gap"], runs["highway-env-native"][0]["gap"], atol=0.1)


def test_crosscheck_reports_native_figures_beside_the_matched_control(tmp_path):
    import json

    from driverstyle.crosscheck import crosscheck, format_crosscheck, write_crosscheck
    from driverstyle.generate import generate
    from driverstyle.learn.model import TrainConfig
    from driverstyle.learn.train import train

    demos = generate(styles=["aggressive"], drivers_per_style=1, episodes=2, duration=5.0, seed=0, progress=False).table
    model = train(demos, config=TrainConfig(shared_sizes=(16,), policy_sizes=(16,), epochs=3, seed=0), progress=False)
    results, rows = crosscheck(model, episodes=1, duration=3.0, progress=False)
    (r,) = json.loads(write_crosscheck(results, rows, tmp_path).read_text())
    native = r["native"]
    assert set(rows["source"]) == {"sumo", "highway-env", "highway-env-native"}
    # The control agrees by construction; the native mode is a second simulator's opinion.
    assert r["replay_gap_rmse"] <= 1e-9
    assert np.isfinite(native["replay_gap_rmse"]) and 0.05 < native["replay_gap_rmse"] < 5.0
    assert native["expert_replay_gap_rmse"] > 100 * r["expert_replay_gap_rmse"]
    for stats in (r["sumo"], r["highway_env"], native["highway_env"]):
        assert stats["episodes"] == 1 and stats["collisions"] == 0
        assert 15.0 < stats["avg_speed"] < 35.0 and 0.0 < stats["mean_gap"] < 200.0
    assert native["highway_env"]["mean_gap"] != r["highway_env"]["mean_gap"]
    assert native["simulation_hz"] == 20 and native["clipped_commands"] >= 0
    printed = format_crosscheck(results)
    assert printed.index("native") < printed.index("control") and f"{native['replay_gap_rmse']:.3g}" in printed
