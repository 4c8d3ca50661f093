"""Learned vehicles in SUMO's lane changing (issue 19 §4), and simulate's per-vehicle reads
(issue 21 §3), on tiny networks built by SUMO's own tools."""

import numpy as np
import pytest

from driverstyle.generate import generate
from driverstyle.learn.model import TrainConfig, load, save
from driverstyle.learn.train import train
from driverstyle.sim.network import LEADER_LOOKAHEAD, NetworkSim, build_city_grid, build_on_ramp, parse_sumocfg
from driverstyle.simulate import assignment_from_flags, lane_change_yield, simulate


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    root = tmp_path_factory.mktemp("cooperation")
    table = generate(styles=["aggressive", "keep_speed"], drivers_per_style=1, episodes=1, duration=5.0, seed=0, progress=False).table
    save(train(table, config=TrainConfig(epochs=2, seed=0), progress=False), root / "model.pt")
    return root / "model.pt"


def test_a_lane_change_wish_lowers_the_command_at_most_at_comfortable_braking():
    dt = 0.1
    target = np.array([20.0, 20.0, 20.0, 20.0, 20.0])
    speed = np.full(5, 20.0)
    # SUMO wanted: far less (brake, but only at decel), a little less, more, less than the command
    # only because the policy accelerates harder than the vType (no wish), and no wish at all.
    sumo = np.array([10.0, 19.8, 25.0, 20.1, np.nan])
    commanded = np.array([20.0, 20.0, 20.0, 20.3, 20.0])
    free = np.array([20.26, 20.26, 20.26, 20.1, 20.26])
    out, yielding = lane_change_yield(target, speed, sumo, commanded, free, np.full(5, 4.5), dt)
    assert yielding.tolist() == [True, True, False, False, False]
    np.testing.assert_allclose(out, [20.0 - 4.5 * dt, 19.8, 20.0, 20.0, 20.0])
    # a policy that brakes harder than the wish keeps its own speed
    out, _ = lane_change_yield(np.array([15.0]), np.array([20.0]), np.array([19.0]), np.array([20.0]), np.array([20.3]), np.array([4.5]), dt)
    assert out.tolist() == [15.0]


def test_the_reads_give_the_leaders_sumo_finds(tmp_path):
    """Next on the lane's list = SUMO's own leader search, with the same gap and speed."""
    import libsumo

    cfg = build_city_grid(tmp_path / "grid", blocks=2, block_length=120.0, lanes=2, trips_until=30.0, period=0.5, seed=2)
    compared = 0
    with NetworkSim(parse_sumocfg(cfg), tmp_path, seed=0, end=60.0) as sim:
        tracked: list[str] = []
        while sim.running():
            departed, arrived = sim.step()
            for vid in departed:
                sim.subscribe(vid, sim.vehicle_type(vid), odometer=True)
            tracked = [v for v in tracked if v not in arrived] + list(departed)
            sim.read()
            if not tracked:
                continue
            min_gap = np.array([sim.type_value(sim.vehicle_type(v), "MinGap") for v in tracked])
            state = sim.state(tracked, min_gap)
            for i, vid in enumerate(tracked):
                if not state.present[i]:
                    continue
                assert state.speed[i] == libsumo.vehicle.getSpeed(vid)
                assert state.distance[i] == libsumo.vehicle.getDistance(vid)
                found = libsumo.vehicle.getLeader(vid, LEADER_LOOKAHEAD)
                if found and found[0] and found[1] + min_gap[i] <= LEADER_LOOKAHEAD:
                    assert state.gap[i] == pytest.approx(found[1] + min_gap[i], abs=1e-6)
                    assert state.leader_speed[i] == libsumo.vehicle.getSpeed(found[0])
                    compared += 1
    assert compared > 500


def test_learned_drivers_yield_to_sumos_lane_change_wishes_at_a_merge(model_path, tmp_path):
    """Every car learned on an on-ramp whose auxiliary lane ends: the lane-change model's
    requests reach the learned vehicles and lower their commands (yield steps counted), with no
    collision. (Whether every trip then arrives needs a model that drives: the tiny one here
    does not, so that is benchmarks/traffic_cooperation.py's figure, with real models.)"""
    cfg = build_on_ramp(tmp_path / "ramp", main_flow=1800.0, trucks=0.0, ramp_flow=700.0, demand_until=60.0, end=150.0, seed=1)
    info = simulate(cfg, load(model_path), tmp_path / "out", assignment=assignment_from_flags(share=1.0), record="none", progress=False)
    assert info["learned"] == info["inserted"] > 30 and info["cooperate"]
    assert info["lane_change_yield_steps"] > 0
    assert info["collisions"] == 0


def _lane_end_road(folder):
    """A 2-lane street whose right lane ends at a junction (only the left one goes on), a dense
    stream on the left lane, and one car ("changer") starting on the right lane 100 m before its end."""
    from driverstyle.sim.network import _net, _sumocfg

    folder.mkdir(parents=True)
    _net(folder, "end", '    <node id="a" x="0" y="0"/>\n    <node id="b" x="300" y="0"/>\n    <node id="c" x="600" y="0"/>\n',
         '    <edge id="in" from="a" to="b" numLanes="2" speed="13.89"/>\n    <edge id="out" from="b" to="c" numLanes="1" speed="13.89"/>\n',
         '    <connection from="in" to="out" fromLane="1" toLane="0"/>\n')
    (folder / "end.rou.xml").write_text(
        '<routes>\n    <vType id="car" carFollowModel="IDM" accel="2.6" decel="4.5" tau="1.0" minGap="2.5" length="5" speedDev="0"/>\n'
        '    <route id="r" edges="in out"/>\n'
        '    <flow id="stream" type="car" route="r" begin="0" end="60" period="1.2" departLane="1" departSpeed="10" departPos="0"/>\n'
        '    <vehicle id="changer" type="car" route="r" depart="30" departLane="0" departSpeed="8" departPos="200"/>\n</routes>\n')
    return _sumocfg(folder / "end.sumocfg", net="end.net.xml", routes="end.rou.xml", step_length=0.1, end=120.0, outputs={})


def test_an_urgent_blocked_lane_change_takes_sumos_own_assertiveness_until_it_is_done(tmp_path):
    """Near its lane's end, a controlled car whose route needs the lane beside it and finds it
    blocked changes at lcAssertive 1 (the gaps SUMO's cooperation opens), and goes back to
    step / LANE_CHANGE_HEADWAY once it is not urgent any more; cars with nothing to change never do."""
    import libsumo

    from driverstyle.sim.network import LANE_CHANGE_HEADWAY

    cfg = _lane_end_road(tmp_path / "road")
    with NetworkSim(parse_sumocfg(cfg), tmp_path, seed=0) as sim:
        scaled = f"{sim.dt / LANE_CHANGE_HEADWAY:.6g}"
        ids: list[str] = []
        urgent_steps, lanes = 0, set()
        while sim.running():
            departed, arrived = sim.step()
            for vid in departed:
                sim.subscribe(vid, sim.vehicle_type(vid), odometer=False)
                sim.take_control(vid, sim.vehicle_type(vid))
            ids = [v for v in ids if v not in arrived] + list(departed)
            sim.read()
            if not ids:
                continue
            state = sim.state(ids, np.full(len(ids), 2.5))
            sim.command(ids, np.where(state.present, np.nan_to_num(state.sumo_speed, nan=0.0), 0.0))  # SUMO's own wishes
            now = sim.assert_urgent_changes(ids, state.row)
            urgent_steps += now
            for vid, present in zip(ids, state.present):
                if not present:
                    continue
                value = libsumo.vehicle.getParameter(vid, "laneChangeModel.lcAssertive")
                if vid != "changer":
                    assert float(value) == float(scaled), (vid, sim.time, value)
                else:
                    lane = libsumo.vehicle.getLaneID(vid)
                    lanes.add(lane)
                    if now:
                        assert float(value) == 1.0
                    if lane == "out_0":  # changed and gone on: back to the scaled gaps
                        assert float(value) == float(scaled)
        assert urgent_steps > 0
        assert "out_0" in lanes  # it got onto the lane that goes on
    assert sim.teleports == 0
