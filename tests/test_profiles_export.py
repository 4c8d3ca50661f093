"""``profiles.xml`` reproduces the calibrated driver in another network: plain ``sumo`` (the
binary), a network built with netconvert whose limit differs from the replay road's 40 m/s."""

import subprocess
import xml.etree.ElementTree as ET

import numpy as np
import pandas as pd
import pytest

from driverstyle.calibrate import Profile, calibrate, write_profiles
from driverstyle.generate import generate
from driverstyle.idm import sumo_idm_next_speed
from driverstyle.replay import replay_metrics, replay_segments
from driverstyle.sim.sumo import sumo_binary

LIMIT = 15.0  # m/s, the test network's speed limit
ROAD = 3000.0  # m
DT = 0.1  # s
START = 200.0  # m, where the follower starts (as on the replay road)
LEADER_LENGTH = 5.0  # m


def build_network(folder) -> str:
    """A one-lane straight road (``ROAD`` m at ``LIMIT`` m/s) built by netconvert."""
    (folder / "n.nod.xml").write_text(f'<nodes><node id="a" x="0" y="0"/><node id="b" x="{ROAD}" y="0"/></nodes>')
    (folder / "n.edg.xml").write_text(f'<edges><edge id="road" from="a" to="b" numLanes="1" speed="{LIMIT}"/></edges>')
    net = folder / "n.net.xml"
    subprocess.run([sumo_binary("netconvert"), "-n", str(folder / "n.nod.xml"), "-e", str(folder / "n.edg.xml"),
                    "-o", str(net), "--no-turnarounds"], check=True, capture_output=True)
    return str(net)


def profile(driver_id: str, v0: float) -> Profile:
    return Profile(driver_id, None, 1.5, 2.0, 1.2, 2.0, v0, 4.0, 0.0, 0.0, 0.0, 1)


def test_a_profile_reaches_its_v0_above_and_below_the_networks_limit(tmp_path):
    net = build_network(tmp_path)
    v0 = {"slow": 0.6 * LIMIT, "fast": 2.0 * LIMIT}  # 9 and 30 m/s on a 15 m/s road
    xml, _ = write_profiles([profile(d, v) for d, v in v0.items()], tmp_path / "profiles.xml")
    for d, v in v0.items():
        routes = tmp_path / f"{d}.rou.xml"
        routes.write_text(f'<routes><route id="r" edges="road"/><vehicle id="{d}" type="driver_{d}" route="r" '
                          f'depart="0" departPos="{START}" departSpeed="0"/></routes>')
        fcd = tmp_path / f"{d}.fcd.xml"
        done = subprocess.run([sumo_binary("sumo"), "-n", net, "-a", str(xml), "-r", str(routes), "--step-length", f"{DT}",
                               "--end", "80", "--fcd-output", str(fcd), "--precision", "9", "--no-step-log"],
                              capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        s = np.array([float(veh.get("speed")) for step in ET.parse(fcd).getroot() for veh in step])
        # IDM nears v0 from below: 80 s bring a = 1.5 m/s², δ = 4 within 1 % of it, never beyond.
        assert s.max() <= v + 1e-9 and s[-1] >= 0.99 * v, (d, v, s[-1], s.max())
        # ... and along the very trajectory the in-process IDM predicts on a free road.
        p = profile(d, v).idm
        ours = sumo_idm_next_speed(s[:-1], np.inf, np.nan, accel=p.accel, decel=p.decel, tau=p.tau, min_gap=p.min_gap,
                                   desired_speed=p.desired_speed, delta=p.delta, dt=DT)
        np.testing.assert_allclose(ours, s[1:], atol=1e-6)


def replay_in_sumo_binary(net: str, xml, seg, p: Profile, tmp_path) -> pd.DataFrame:
    """One recorded stretch replayed in the ``sumo`` binary with the driver's vType from
    profiles.xml: the leader replays its recorded speeds (TraCI, speed mode 0, as driverstyle's
    own replay does), the follower is SUMO's IDM. Rows as :func:`driverstyle.replay.leader_replay`
    returns them (every row after the given first)."""
    import traci

    lead = seg.leader_speed
    # SUMO inserts no vehicle above its desired speed: one recorded faster than its v0 departs
    # with a speed factor that admits it and gets the vType's back after insertion.
    depart_factor = float(100 * max(1.0, (seg.speed[0] + 1e-4) / p.desired_speed))
    routes = tmp_path / "replay.rou.xml"
    routes.write_text(
        f'<routes><vType id="lead" length="{LEADER_LENGTH}" desiredMaxSpeed="{(lead.max() + 1) / 100}" speedFactor="100" speedDev="0"/>'
        '<route id="r" edges="road"/>'
        f'<vehicle id="ego" type="driver_{p.driver_id}" route="r" depart="0" departPos="{START:.4f}" departSpeed="{seg.speed[0]:.4f}" '
        f'speedFactor="{depart_factor!r}" insertionChecks="none"/>'
        f'<vehicle id="leader" type="lead" route="r" depart="0" departPos="{START + seg.gap[0] + LEADER_LENGTH:.4f}" '
        f'departSpeed="{lead[0]:.4f}" insertionChecks="none"/></routes>')
    traci.start([sumo_binary("sumo"), "-n", net, "-a", str(xml), "-r", str(routes), "--step-length", f"{DT}",
                 "--no-step-log", "--collision.action", "warn", "--collision.mingap-factor", "0"])
    try:
        traci.simulationStep()  # inserts both at their recorded state
        traci.vehicle.setSpeedMode("leader", 0)
        traci.vehicle.setSpeedFactor("ego", traci.vehicletype.getSpeedFactor(f"driver_{p.driver_id}"))
        rows = []
        for k in range(len(lead) - 1):
            traci.vehicle.setSpeed("leader", float(lead[k + 1]))
            traci.simulationStep()
            # The state after each step is a scored row (driverstyle.segments: rows 1 … n−1).
            gap = traci.vehicle.getLanePosition("leader") - LEADER_LENGTH - traci.vehicle.getLanePosition("ego")
            collided = "ego" in traci.simulation.getCollidingVehiclesIDList()
            rows.append(((k + 1) * DT, gap, traci.vehicle.getSpeed("ego"), collided))
            if collided:
                break
    finally:
        traci.close()
    t, gap, speed, collision = (np.array(c) for c in zip(*rows))
    n = len(seg.gap) - 1
    assert len(t) == n, "a collision in this check's stretch: the rule's penalty rows are not built here"
    return pd.DataFrame({"driver_id": seg.driver_id, "segment": seg.key, "t": t + seg.t0, "gap": gap, "speed": speed,
                         "obs_gap": seg.gap[1:], "obs_speed": seg.speed[1:], "collision": collision})


def test_profiles_xml_replays_its_calibration_stretch_in_plain_sumo_to_the_reported_rmse(tmp_path):
    demos = generate(drivers_per_style=1, episodes=1, duration=12.0, seed=21, progress=False).table
    profiles = calibrate(demos, workers=1, maxiter=3, popsize=4, progress=False)
    xml, _ = write_profiles(profiles, tmp_path / "profiles.xml")
    net = build_network(tmp_path)
    segments = replay_segments(demos)
    assert any(p.desired_speed > LIMIT for p in profiles)  # the network's limit would cap them
    for p in profiles:
        frames = [replay_in_sumo_binary(net, xml, s, p, tmp_path) for s in segments if s.driver_id == p.driver_id]
        rmse = replay_metrics(pd.concat(frames, ignore_index=True)).loc[p.driver_id, "spacing_rmse"]
        assert rmse == pytest.approx(p.spacing_rmse, abs=1e-6), p
