"""generate: the accel and gap contracts, determinism, styles and the paper's Table 2."""

import numpy as np
import pandas as pd
import pytest

from driverstyle.generate import generate
from driverstyle.metrics import episode_stats, group_stats
from driverstyle.scenario import load_scenario
from driverstyle.styles import BUILTIN_STYLES

TABLE2 = {  # the paper's Table 2: avg speed m/s, mean gap m, total distance m
    "aggressive": (26.29, 35.05, 527.48),
    "conservative": (25.25, 65.83, 505.47),
    "keep_speed": (20.05, 106.58, 403.01),
}


@pytest.fixture(scope="module")
def small():
    return generate(drivers_per_style=1, episodes=2, duration=10.0, seed=3, progress=False).table


def test_accel_meets_the_contract(small):
    for _, ep in small.groupby("episode_id"):
        v = ep["speed"].to_numpy()
        a = ep["accel"].to_numpy()
        dt = np.diff(ep["t"].to_numpy())[0]
        assert dt == pytest.approx(0.1)
        np.testing.assert_allclose(v[1:], np.maximum(0.0, v[:-1] + a[:-1] * dt), atol=1e-6)


def test_table_carries_the_true_idm_parameters_and_labels(small):
    for col in ("idm_accel", "idm_decel", "idm_tau", "idm_min_gap", "idm_desired_speed", "idm_delta"):
        assert small.groupby("driver_id")[col].nunique().eq(1).all()
    assert set(small["style"]) == set(BUILTIN_STYLES)
    assert (small["source"] == "sumo").all()
    assert small["gap"].gt(0).all()


def test_gap_is_the_geometric_bumper_to_bumper_distance_in_sumo():
    import libsumo

    from driverstyle.sim.sumo import SumoSim

    sc = load_scenario()
    spec = sc.sample_episode(np.random.default_rng(5), ego_idm=BUILTIN_STYLES["aggressive"].prototype, duration=5.0, seed=5)
    with SumoSim(sc) as sim:
        state = sim.reset(spec)
        checked = 0
        for _ in range(50):
            leader, dist = libsumo.vehicle.getLeader("ego", 250.0) or ("", -1.0)
            if leader:
                geometric = (
                    libsumo.vehicle.getLanePosition(leader)
                    - libsumo.vehicle.getLength(leader)
                    - libsumo.vehicle.getLanePosition("ego")
                )
                assert state.gap[0] == pytest.approx(geometric, abs=1e-6)
                # SUMO's getLeader distance excludes the follower's minGap.
                assert state.gap[0] == pytest.approx(dist + libsumo.vehicle.getMinGap("ego"), abs=1e-6)
                assert state.leader_speed[0] == pytest.approx(libsumo.vehicle.getSpeed(leader), abs=1e-9)
                checked += 1
            state = sim.step()
    assert checked == 50


def test_same_seed_same_table_other_seed_other_table(small):
    again = generate(drivers_per_style=1, episodes=2, duration=10.0, seed=3, progress=False).table
    pd.testing.assert_frame_equal(small, again)
    other = generate(drivers_per_style=1, episodes=2, duration=10.0, seed=4, progress=False).table
    assert not np.allclose(small["speed"].to_numpy(), other["speed"].to_numpy())


def test_drivers_of_one_style_differ():
    result = generate(styles=["conservative"], drivers_per_style=3, episodes=1, duration=2.0, seed=0, progress=False)
    params = {d.params for d in result.drivers}
    assert len(params) == 3
    assert {d.style for d in result.drivers} == {"conservative"}


@pytest.mark.slow
def test_table2_styles_separation_and_driver_identity():
    """The foundation issue's acceptance: 3 styles × 4 drivers × 5 episodes × 20 s, seed 0."""
    table = generate(drivers_per_style=4, episodes=5, duration=20.0, seed=0, progress=False).table
    rows = {r["group"]: r for r in group_stats(table, by="style")}
    for style, (speed, gap, dist) in TABLE2.items():
        r = rows[style]
        assert abs(r["avg_speed"] / speed - 1) <= 0.07, (style, r)
        assert abs(r["total_distance"] / dist - 1) <= 0.07, (style, r)
        assert abs(r["mean_gap"] / gap - 1) <= 0.15, (style, r)
        assert r["collisions"] == 0
    names = list(TABLE2)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            separated = [
                abs(rows[a][k] - rows[b][k]) > 2 * max(rows[a][f"{k}_std"], rows[b][f"{k}_std"])
                for k in ("avg_speed", "mean_gap")
            ]
            assert any(separated), (a, b)
    # Each driver is nearer to its own style's mean than to any other (standardised features).
    eps = episode_stats(table)
    feats = ["avg_speed", "mean_gap"]
    scale = eps[feats].std()
    per_driver = eps.groupby(["driver_id", "style"])[feats].mean().reset_index()
    style_means = eps.groupby("style")[feats].mean()
    for _, d in per_driver.iterrows():
        dist = (((style_means - d[feats]) / scale) ** 2).sum(axis=1)
        assert dist.idxmin() == d["style"], d["driver_id"]
    assert per_driver.groupby("style")["avg_speed"].nunique().eq(4).all()
