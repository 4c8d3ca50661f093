"""Learned lane changes in highway-env (issue 20 §3): the meta-action is executed into a free
lane and refused where SUMO's safe-gap rule refuses it, in both highway-env modes; crosscheck
compares the lane-change rates of SUMO and highway-env and writes them into crosscheck.json."""

from __future__ import annotations

import json

import numpy as np
import pytest

from driverstyle.idm import idm_desired_gap
from driverstyle.scenario import EpisodeSpec, VehicleSpec, load_scenario
from driverstyle.sim.base import run_episode
from driverstyle.sim.highway import SUMO_CHECKS_SAFE_GAPS, HighwaySim, NativeHighwaySim, lane_change_is_safe
from driverstyle.types import POLICY_VTYPE_IDM, SimulationError
from test_lane_head import _Requests  # SUMO's test's controller: holds its speed, requests on a script

P = POLICY_VTYPE_IDM


@pytest.fixture(scope="module")
def lane_changing():
    return load_scenario("lane_changing")


def _spec(sc, *others, duration=6.0):
    """The ego in the middle lane at 25 m/s, its leader 145 m ahead, and ``others``:
    (id, lane, front bumper m, speed m/s)."""
    car = dict(length=5.0, idm=P, lane_changes=False)
    vehicles = [VehicleSpec(vehicle_id="ego", role="ego", lane=1, position=200.0, speed=25.0, **{**car, "lane_changes": True}),
                VehicleSpec(vehicle_id="leader", role="leader", lane=1, position=350.0, speed=25.0, **car)]
    vehicles += [VehicleSpec(vehicle_id=vid, role="background", lane=lane, position=pos, speed=v, **car) for vid, lane, pos, v in others]
    return EpisodeSpec(0, duration, sc.step_length, tuple(vehicles))


def test_the_safety_rule_is_sumos_check():
    """lane_change_is_safe, SUMO's safe gaps: the new leader's gap ≥ the changer's IDM s*, the new
    follower's gap ≥ the follower's s* behind the changer; SUMO's no-immediate-collision check:
    both gaps positive. Nobody there is safe, a car alongside never is."""
    lead_need = float(idm_desired_gap(25.0, 20.0, accel=P.accel, decel=P.decel, tau=P.tau, min_gap=P.min_gap))
    lag_need = float(idm_desired_gap(30.0, 25.0, accel=P.accel, decel=P.decel, tau=P.tau, min_gap=P.min_gap))
    assert lead_need > P.min_gap + 25.0 * P.tau and lag_need > P.min_gap + 30.0 * P.tau  # both closing: more than T·v + s0
    gaps = dict(safe_gaps=True)
    assert lane_change_is_safe(speed=25.0, idm=P, lead=None, lag=None, **gaps)
    assert lane_change_is_safe(speed=25.0, idm=P, lead=(lead_need, 20.0), lag=(lag_need, 30.0, P), **gaps)
    assert not lane_change_is_safe(speed=25.0, idm=P, lead=(lead_need - 0.1, 20.0), lag=None, **gaps)
    assert not lane_change_is_safe(speed=25.0, idm=P, lead=None, lag=(lag_need - 0.1, 30.0, P), **gaps)
    assert not lane_change_is_safe(speed=25.0, idm=P, lead=(-3.0, 25.0), lag=None, **gaps)
    room = dict(safe_gaps=False)
    assert lane_change_is_safe(speed=25.0, idm=P, lead=(0.5, 20.0), lag=(0.5, 30.0, P), **room)
    assert not lane_change_is_safe(speed=25.0, idm=P, lead=(-3.0, 25.0), lag=None, **room)
    assert not lane_change_is_safe(speed=25.0, idm=P, lead=None, lag=(0.0, 25.0, P), **room)


@pytest.mark.parametrize("sim_class", [HighwaySim, NativeHighwaySim])
def test_a_request_into_a_free_lane_is_steered_there_by_the_meta_action(lane_changing, sim_class):
    ready = []

    class Watching(_Requests):
        def lane_changes(self, state):
            ready.append(bool(state.lane_change_ready[0]))
            return super().lane_changes(state)

    with sim_class(lane_changing) as sim:
        rows = run_episode(sim, _spec(lane_changing), controller=Watching(lambda t: 1 if t < 0.5 else 0))
        # Requested on every step before 0.5 s, taken once: the others came while the change was under way.
        assert (sim.lane_change_requests, sim.learned_lane_changes, sim.refused_lane_changes) == (1, 1, 0)
    # The state says so (FollowerState.lane_change_ready): not ready from the step after the
    # request until the lane number changes, ready again from then on.
    flip = int(np.flatnonzero(rows["lane_change"].to_numpy() == 1)[0])
    assert ready[0] and not any(ready[1:flip + 1]) and all(ready[flip + 1:])
    # One change, to the left (lane 2), recorded on the step the lane number changes; the
    # steering controller takes several steps to get there (highway-env's lateral dynamics).
    assert rows["lane_change"].tolist().count(1) == 1 and not (rows["lane_change"] == -1).any()
    assert rows["lane"].iloc[0] == 1 and rows["lane"].iloc[-1] == 2
    assert rows.loc[rows["lane_change"] == 1, "t"].iloc[0] >= 0.3
    assert not rows["collision"].any()
    # The neighbour columns come from highway-env's state: in the middle lane both sides exist.
    first = rows.iloc[0]
    assert first["left_lane_exists"] and first["right_lane_exists"] and np.isnan(first["left_leader_gap"])


@pytest.mark.parametrize("sim_class", [HighwaySim, NativeHighwaySim])
@pytest.mark.parametrize("blocker", [("alongside", 2, 201.0, 25.0), ("fast follower", 2, 170.0, 33.0)], ids=["alongside", "fast-follower"])
def test_a_request_into_a_blocked_lane_is_refused(lane_changing, sim_class, blocker):
    """A car alongside (negative gap), or one 25 m behind closing at 8 m/s (its IDM s* behind
    the ego is ~120 m):
    the ego keeps its lane and nobody collides; the free lane on the other side is taken
    afterwards. The car alongside is refused by the adapter (held 1 s, dropped); the fast follower,
    where the adapter checks only immediate collisions (SUMO's learned mode today), by MOBIL's
    safety criterion in the controller, before any request (as drive's controller does)."""
    from driverstyle.lane_safety import safe_lane_requests

    plan = _Requests(lambda t: 1 if t < 0.5 else (-1 if 2.0 <= t < 2.2 else 0))
    by_controller = blocker[0] == "fast follower" and not SUMO_CHECKS_SAFE_GAPS
    controller = plan
    if by_controller:
        class _Judged(_Requests):
            def lane_changes(self, state):
                return safe_lane_requests(plan.lane_changes(state), state.neighbours, state.speed)
        controller = _Judged(plan.plan)
    with sim_class(lane_changing) as sim:
        rows = run_episode(sim, _spec(lane_changing, ("blocker", *blocker[1:]), duration=4.0), controller=controller)
        assert sim.learned_lane_changes == 1 and sim.refused_lane_changes == (0 if by_controller else 1)
    assert not (rows["lane"] == 2).any() and (rows["lane"].iloc[-1] == 0)
    assert not rows["collision"].any()


def test_requests_need_a_controlled_episode(lane_changing):
    with HighwaySim(lane_changing) as sim:
        sim.reset(_spec(lane_changing))
        with pytest.raises(SimulationError, match="controlled episodes"):
            sim.request_lane_changes(np.array([1]))


def test_crosscheck_on_lane_changing_writes_the_lane_change_rates(tmp_path, capsys):
    """A model with the lane-change head (learned in the test from a small lane_changing
    recording) in all three simulators: crosscheck.json carries each one's rate, printed too."""
    from driverstyle.crosscheck import crosscheck, format_crosscheck, write_crosscheck
    from driverstyle.generate import generate
    from driverstyle.learn.model import TrainConfig, save
    from driverstyle.learn.train import train

    demos = generate(scenario="lane_changing", styles=["aggressive"], drivers_per_style=1, episodes=2, duration=30.0,
                     seed=0, progress=False).table
    model = train(demos, config=TrainConfig(shared_sizes=(16,), policy_sizes=(16,), epochs=3, seed=0), progress=False)
    assert model.has_lane_head
    results, rows = crosscheck(model, scenario="lane_changing", episodes=1, duration=30.0, progress=False)
    (r,) = json.loads(write_crosscheck(results, rows, tmp_path).read_text())
    lc = r["lane_changes"]
    assert set(lc) == {"sumo", "highway_env", "native"}
    for name, figures in lc.items():
        episodes = rows[rows["source"] == {"sumo": "sumo", "highway_env": "highway-env", "native": "highway-env-native"}[name]]
        assert figures["lane_changes"] == int((episodes["lane_change"] != 0).sum())
        assert figures["km"] > 0.25 and figures["per_km"] == pytest.approx(figures["lane_changes"] / figures["km"])
    for name in ("highway_env", "native"):
        assert lc[name]["learned_lane_changes"] <= lc[name]["lane_change_requests"]
    # The expected requests: the controller's left/right probabilities where the safety rule
    # passes the side, summed over the steps it drove; here recomputed from SUMO's rows.
    from driverstyle.lane_safety import safe_sides
    from driverstyle.learn.observation import features_from_table, lane_features_from_table, since_lane_change
    from driverstyle.types import LANE_CHANGE_COLUMNS

    sumo_rows = rows[rows["source"] == "sumo"].reset_index(drop=True)
    # The ego decides every lane_decision_interval s from its first step (t 0 of its episode).
    interval = model.config.lane_decision_interval
    phase = (sumo_rows["t"] - sumo_rows.groupby(["driver_id", "episode_id"])["t"].transform("min")).to_numpy() / interval
    since_decision = np.where(np.abs(phase - np.round(phase)) < 1e-6, np.inf, 0.5 * interval)
    probs = model.lane_change_probs(features_from_table(sumo_rows, history=model.config.history), lane_features_from_table(sumo_rows),
                                    model.lookup(sumo_rows["driver_id"]), since_change=since_lane_change(sumo_rows),
                                    since_decision=since_decision)
    safe = safe_sides({c: sumo_rows[c].to_numpy(dtype=float) for c in LANE_CHANGE_COLUMNS}, sumo_rows["speed"].to_numpy())
    assert lc["sumo"]["expected_lane_changes"] == pytest.approx(float((probs[:, 1] * safe["left"] + probs[:, 2] * safe["right"]).sum()), rel=1e-3)
    for figures in lc.values():
        assert figures["expected_lane_changes"] > 0 and figures["expected_per_km"] == pytest.approx(figures["expected_lane_changes"] / figures["km"])
    for stats in (r["sumo"], r["highway_env"], r["native"]["highway_env"]):
        assert stats["collisions"] == 0
    printed = format_crosscheck(results)
    assert "lane changes per km" in printed and f"{lc['sumo']['per_km']:.2f} ({lc['sumo']['lane_changes']})" in printed

    # The command line: a scenario that does not exist is one line, exit 2.
    from driverstyle.cli import main

    save(model, tmp_path / "m.pt")
    capsys.readouterr()
    code = main(["crosscheck", str(tmp_path / "m.pt"), "--scenario", "roundabout", "--out", str(tmp_path / "cc"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "'roundabout'" in err and "lane_changing" in err
    assert not (tmp_path / "cc").exists()
