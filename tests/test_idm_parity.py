"""The numpy IDM update (``sumo_idm_next_speed``) is SUMO's, step by step, over calibrate's whole
parameter range: drivers drawn uniformly from ``calibrate.BOUNDS`` (b below SUMO's 1.5 m/s²
braking floor, δ from 1 to 8), states from free driving to emergency braking, in libsumo itself."""

from dataclasses import replace

import numpy as np
import pytest

from driverstyle.calibrate import BOUNDS
from driverstyle.idm import sumo_idm_next_speed
from driverstyle.scenario import load_scenario
from driverstyle.types import IDMParams, SimulationError

PARAMS = ("accel", "decel", "tau", "min_gap", "desired_speed", "delta")
STEPS = 30  # per episode
MAX_SPEED = 45.0  # m/s, calibrate's top v0


def sumo_steps(dt: float, episodes: int, seed: int) -> dict[str, np.ndarray]:
    """One row per SUMO step of leader replays at step ``dt`` s: the follower's state, the
    leader's speed, the distance left to the end of the road (m), SUMO's next speed and the
    follower's IDM parameters (rounded as the routes file writes them)."""
    import libsumo

    from driverstyle.sim.sumo import SumoSim

    sc = load_scenario("leader_replay")
    extra = ()
    if dt != sc.step_length:
        sc, extra = replace(sc, step_length=dt), ("--step-length", f"{dt:g}")
    rng = np.random.default_rng(seed)
    rows = []
    with SumoSim(sc, extra_args=extra) as sim:
        for _ in range(episodes):
            p = {k: float(f"{rng.uniform(*BOUNDS[k]):.6g}") for k in PARAMS}
            speed, gap, lead0 = rng.uniform(0, MAX_SPEED), rng.uniform(0.5, 120.0), rng.uniform(0, MAX_SPEED)
            k = np.arange(STEPS + 1)
            if rng.random() < 0.3:  # the leader brakes at 8 m/s² to a stop
                lead = np.maximum(0.0, lead0 - 8.0 * dt * k)
            else:
                lead = np.clip(lead0 + np.cumsum(np.r_[0.0, rng.normal(0.0, 6.0 * dt, STEPS)]), 0.0, MAX_SPEED)
            spec = sc.replay_episode(follower_idm=IDMParams(**p), speed=speed, gap=gap, leader_speeds=lead)
            state = sim.reset(spec)
            for _ in range(STEPS):
                left = sc.edge_length - libsumo.vehicle.getLanePosition("ego")
                nxt = sim.step()
                if nxt.collided.any() or not state.gap[0] > 0:
                    break  # overlapping vehicles are no car following
                rows.append((state.speed[0], state.gap[0], state.leader_speed[0], left, nxt.speed[0], *p.values()))
                state = nxt
    a = np.array(rows)
    out = dict(zip(("speed", "gap", "leader_speed", "road_left", "sumo_next"), a[:, :5].T))
    out.update(zip(PARAMS, a[:, 5:].T))
    return out


@pytest.mark.parametrize("dt", [0.1, 0.5])  # one IDM iteration per step, two (SUMO's stepping 0.25 s)
def test_numpy_idm_is_sumos_over_the_whole_calibration_range(dt):
    s = sumo_steps(dt, episodes=120 if dt == 0.1 else 60, seed=7)
    p = {k: s[k] for k in PARAMS}
    braking = (s["speed"] - s["sumo_next"]) / dt  # m/s²
    # The draw covers what differs from a plain Euler IDM: braking harder than a b < 1.5 m/s²
    # (SUMO's floor), emergency braking (9 m/s²), and drivers above their v0.
    covered = {
        "floor": int(((p["decel"] < 1.5) & (braking > p["decel"] + 0.01) & (braking < 1.5 + 1e-9)).sum()),
        "emergency": int((np.abs(braking - 9.0) < 1e-6).sum()),
        "above v0": int((s["speed"] > p["desired_speed"] + 0.1).sum()),
    }
    assert min(covered.values()) >= 10, covered

    ours = sumo_idm_next_speed(s["speed"], s["gap"], s["leader_speed"], dt=dt, road_left=s["road_left"], **p)
    np.testing.assert_allclose(ours, s["sumo_next"], rtol=0, atol=1e-9)
    # Without the road's end (the default, an endless road) only drivers above v0 can differ,
    # through IDM's braking for the route's end 20 km ahead: far below the 1e-4 m/s asked.
    endless = sumo_idm_next_speed(s["speed"], s["gap"], s["leader_speed"], dt=dt, **p)
    np.testing.assert_allclose(endless, s["sumo_next"], rtol=0, atol=1e-4)


@pytest.mark.parametrize("dt", [0.0, -0.1, float("nan"), float("inf"), 0.1234])
def test_a_step_sumo_cannot_take_is_refused_naming_dt(dt):
    with pytest.raises(SimulationError, match=r"dt=.*valid|dt=.*SUMO needs dt > 0"):
        sumo_idm_next_speed(20.0, 30.0, 20.0, accel=1.5, decel=2.0, tau=1.5, min_gap=2.0, desired_speed=30.0, delta=4.0, dt=dt)
