"""Lane-change behaviour in stats and identify (issue 20 §5), LC2013 in calibrate (§4)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from driverstyle.cli import main
from driverstyle.generate import generate
from driverstyle.metrics import LANE_CHANGE_KEYS, format_stats, group_stats


@pytest.fixture(scope="module")
def lane_table():
    """A small ``lane_changing`` table: 2 drivers × 2 episodes × 40 s per built-in style."""
    return generate(scenario="lane_changing", drivers_per_style=2, episodes=2, duration=40.0, seed=0, progress=False).table


def test_stats_gives_lane_change_behaviour_per_style_in_the_styles_order(lane_table, tmp_path, capsys):
    rows = {r["group"]: r for r in group_stats(lane_table, by="style")}
    assert set(LANE_CHANGE_KEYS) <= set(rows["aggressive"])
    assert rows["aggressive"]["lane_changes_per_km"] > rows["conservative"]["lane_changes_per_km"] > 0
    assert rows["keep_speed"]["lane_changes"] == 0 and rows["keep_speed"]["lead_gap_median"] is None
    for style in ("aggressive", "conservative"):
        r = rows[style]
        assert r["lead_gap_median"] is not None and 0 < r["lead_gap_median"] <= 200
        assert r["lag_gap_mean"] is not None and 0 < r["right_lane_share"] < 1
    # The conservative style keeps right more than the aggressive one (its right bias is larger).
    assert rows["conservative"]["right_lane_share"] > rows["aggressive"]["right_lane_share"]
    # Per driver: the drivers' changes add up to their style's.
    drivers = group_stats(lane_table, by="driver")
    assert sum(r["lane_changes"] for r in drivers if r["group"].startswith("aggressive")) == rows["aggressive"]["lane_changes"]
    assert "lane changes" in format_stats(list(rows.values()), "style")
    path = tmp_path / "lc.parquet"
    lane_table.to_parquet(path)
    assert main(["stats", str(path), "--json"]) == 0
    printed = {r["group"]: r for r in json.loads(capsys.readouterr().out)}
    assert printed["aggressive"]["lane_changes"] == rows["aggressive"]["lane_changes"]


def test_stats_of_a_table_without_lane_change_columns_has_the_keys_of_before():
    table = generate(styles=["aggressive"], drivers_per_style=1, episodes=1, duration=2.0, progress=False).table
    rows = group_stats(table, by="driver")
    assert not set(LANE_CHANGE_KEYS) & set(rows[0])
    assert "lane changes" not in format_stats(rows, "driver")


def test_lane_change_likelihood_prefers_a_driver_of_the_episodes_style(lane_table):
    from driverstyle.identify import lane_change_nll

    drivers = sorted(lane_table["driver_id"].unique())
    nll = lane_change_nll(lane_table, lane_table, drivers)
    assert nll.shape == (lane_table["episode_id"].nunique(), len(drivers)) and np.isfinite(nll.to_numpy()).all()
    changes = lane_table.groupby("episode_id")["lane_change"].apply(lambda d: int((d != 0).sum()))
    styles = np.array([d.rsplit("_", 1)[0] for d in drivers])
    episodes = nll.index.get_level_values("episode_id")
    own_style = np.array([e.split("/")[0].rsplit("_", 1)[0] for e in episodes])
    k = changes.reindex(episodes).to_numpy()
    values = nll.to_numpy()
    same = styles[None, :] == own_style[:, None]
    own = np.nanmean(np.where(same, values, np.nan), axis=1)
    other = np.nanmean(np.where(~same, values, np.nan), axis=1)
    # Over the table, episodes are more likely under drivers of their own style than of the others.
    assert own.sum() < other.sum()
    # An episode without changes is most likely under keep_speed (its rate is ~0) ...
    quiet = k == 0
    assert quiet.any() and (values[quiet][:, styles == "keep_speed"].max(axis=1) < values[quiet][:, styles != "keep_speed"].min(axis=1)).all()
    # ... and the episode with the most changes least likely under it.
    busiest = int(np.argmax(k))
    assert k[busiest] >= 2 and values[busiest, styles == "keep_speed"].min() > values[busiest, styles == "aggressive"].max()


def test_report_data_section_has_a_lane_change_block_only_for_tables_with_the_columns(lane_table):
    from driverstyle.report.data import LANE_CHANGE_STAT_KEYS, _data_section

    blocks = {b.get("title"): b for b in _data_section(lane_table, None)["blocks"]}
    per_style = blocks["Lane changes per style"]
    rows = {r[0]: r for r in per_style["rows"]}
    stats = {r["group"]: r for r in group_stats(lane_table, by="style")}
    assert rows["aggressive"][1:] == [stats["aggressive"][k] for k in LANE_CHANGE_STAT_KEYS]
    assert len(blocks["Lane changes per driver"]["rows"]) == lane_table["driver_id"].nunique()
    plain = generate(styles=["aggressive"], drivers_per_style=1, episodes=1, duration=2.0, progress=False).table
    assert not any("Lane changes" in str(b.get("title")) for b in _data_section(plain, None)["blocks"])


def test_probe_road_counts_an_eager_vtypes_changes_and_none_of_a_vtype_without_discretionary_ones(tmp_path):
    from driverstyle.scenario import load_scenario
    from driverstyle.sim.lc2013 import NO_LANE_CHANGES, ProbeRoad, lc2013_attributes, run_probe_road
    from driverstyle.sim.sumo import idm_vtype_attributes
    from driverstyle.types import IDMParams

    road = ProbeRoad.from_scenario(load_scenario("lane_changing"), inflow_duration=600.0)
    idm = IDMParams(accel=2.5, decel=3.0, tau=0.6, min_gap=2.0, desired_speed=32.0)
    eager = {"lcSpeedGain": 10.0, "lcCooperative": 1.0, "lcAssertive": 1.0, "lcKeepRight": 1.0}
    xml = ("<additional>\n" + "".join(f'<vType id="{name}" {idm_vtype_attributes(idm)} {lc2013_attributes(lc)}/>\n'
                                      for name, lc in (("eager", eager), ("never", NO_LANE_CHANGES))) + "</additional>\n")
    figures = run_probe_road(road, xml, ["eager", "never"], seed=3)
    assert figures["eager"].probes > 5 and figures["never"].probes > 5
    assert figures["eager"].km == pytest.approx(figures["eager"].probes * road.measured_length / 1000.0)
    assert figures["eager"].per_km > 0.5 and figures["never"].lane_changes == 0
    assert all(0 <= g <= 200 for g in figures["eager"].lead_gaps + figures["eager"].lag_gaps)
    assert 0 <= figures["eager"].right_lane_share <= 1
    # The same seed gives the same traffic, and so the same figures.
    assert run_probe_road(road, xml, ["eager", "never"], seed=3) == figures


def test_a_rate_that_swings_between_runs_loses_to_a_steady_one_of_the_same_mean():
    from driverstyle.lane_calibrate import LaneChangeTargets, lane_change_loss, rate_error
    from driverstyle.sim.lc2013 import ProbeFigures

    def run(changes, km=100.0):  # no gaps or lanes to match: the rate term alone
        return ProbeFigures(probes=20, km=km, lane_changes=changes, lead_gaps=(), lag_gaps=(), right_lane_share=float("nan"))

    target = LaneChangeTargets(lane_changes=40, km=100.0, per_km=0.4, lead_gap=float("nan"), lag_gap=float("nan"),
                               right_lane_share=float("nan"))
    steady, swinging = [run(38), run(42), run(40)], [run(10), run(40), run(70)]
    assert rate_error(steady) == pytest.approx(0.0115, abs=1e-4)  # sqrt(3/2 · (2² + 2²)) / 300 km
    assert rate_error(swinging) > 10 * rate_error(steady) and rate_error([run(40)]) == 0.0
    pooled = ProbeFigures(probes=60, km=300.0, lane_changes=120, lead_gaps=(), lag_gaps=(), right_lane_share=float("nan"))
    assert lane_change_loss(pooled, target) == 0.0
    assert lane_change_loss(pooled, target, rate_error=rate_error(swinging)) > lane_change_loss(pooled, target, rate_error=rate_error(steady)) > 0
    # Runs of unequal length are weighted by their km: the pooled rate is the ratio's centre.
    assert rate_error([run(20, km=50.0), run(80, km=200.0)]) == pytest.approx(0.0)
    # A run in which no probe drove the whole road adds nothing, and leaves the right-lane share as it was.
    from driverstyle.sim.lc2013 import pool_figures

    empty = ProbeFigures(probes=0, km=0.0, lane_changes=0, lead_gaps=(), lag_gaps=(), right_lane_share=float("nan"))
    one = ProbeFigures(probes=20, km=100.0, lane_changes=40, lead_gaps=(), lag_gaps=(), right_lane_share=0.4)
    assert pool_figures([one, empty]).right_lane_share == pool_figures([empty, one]).right_lane_share == pytest.approx(0.4)


def test_bad_lc2013_parameters_are_one_line():
    from driverstyle.sim.lc2013 import lc2013_attributes
    from driverstyle.types import DriverstyleError

    with pytest.raises(DriverstyleError, match=r"lcCooperative=1.5 is outside \[0, 1\]"):
        lc2013_attributes({"lcSpeedGain": 1.0, "lcCooperative": 1.5, "lcAssertive": 1.0, "lcKeepRight": 1.0})
    with pytest.raises(DriverstyleError, match="missing 'lcKeepRight'"):
        lc2013_attributes({"lcSpeedGain": 1.0, "lcCooperative": 0.5, "lcAssertive": 1.0})


def test_calibrate_writes_each_drivers_lc2013_into_the_vtypes_and_resumes(tmp_path, monkeypatch):
    import xml.etree.ElementTree as ET

    import driverstyle.lane_calibrate as lane_calibrate
    from driverstyle.calibrate import calibrate, read_profiles, store_path, write_profiles

    # Short probe-road runs: this test checks the plumbing, the benchmark the figures.
    monkeypatch.setattr(lane_calibrate, "INFLOW_SECONDS", 900.0)
    table = generate(scenario="lane_changing", styles=["aggressive", "keep_speed"], drivers_per_style=1, episodes=2,
                     duration=40.0, seed=0, progress=False).table
    assert (table.loc[table["style"] == "aggressive", "lane_change"] != 0).any()
    out = tmp_path / "profiles.xml"
    kwargs = dict(workers=1, maxiter=3, popsize=4, progress=False, store=store_path(out))
    profiles = {p.driver_id: p for p in calibrate(table, **kwargs)}
    aggressive, keep = profiles["aggressive_00"], profiles["keep_speed_00"]
    fit = aggressive.lane_change_fit
    assert aggressive.lane_change["lcSpeedGain"] > 0 and fit["sumo_runs"] == 3 * lane_calibrate.STAGE_RUNS
    # The chosen vType's figures pooled over its first stage's runs and the recheck's, with the rate's error over them.
    assert fit["simulated"]["km"] > 0 and fit["simulated"]["runs"] >= 2 * lane_calibrate.STAGE_RUNS
    assert 0 < fit["simulated"]["per_km_error"] < fit["simulated"]["per_km"]
    assert keep.lane_change == {"lcSpeedGain": 0.0, "lcCooperative": 0.0, "lcAssertive": 1.0, "lcKeepRight": 0.0}
    write_profiles(list(profiles.values()), out)
    vtypes = {v.get("id"): v for v in ET.parse(out).getroot().iter("vType")}
    assert vtypes["driver_aggressive_00"].get("laneChangeModel") == "LC2013"
    assert float(vtypes["driver_aggressive_00"].get("lcSpeedGain")) == pytest.approx(aggressive.lane_change["lcSpeedGain"])
    assert vtypes["driver_keep_speed_00"].get("lcSpeedGain") == "0"
    again = {p.driver_id: p for p in read_profiles(out.with_suffix(".json"))}
    assert again["aggressive_00"].lane_change == aggressive.lane_change
    # The report's calibration section shows them.
    from driverstyle.learn.model import TrainConfig
    from driverstyle.learn.train import train
    from driverstyle.report.data import _calibration_section, load_profile_rows

    model = train(table, config=TrainConfig(epochs=1, seed=0), progress=False)
    section = _calibration_section(load_profile_rows(out.with_suffix(".json")), model, table, tmp_path)
    lc_block = next(b for b in section["blocks"] if str(b.get("title")).startswith("Fitted LC2013"))
    rows = {r[0]: r for r in lc_block["rows"]}
    assert rows["aggressive_00"][2] == pytest.approx(aggressive.lane_change["lcSpeedGain"]) and rows["keep_speed_00"][2] == 0.0
    # Resume: the stored fits (IDM and LC2013) come back without any SUMO run.
    monkeypatch.setattr(lane_calibrate, "run_probe_road", None)  # a call would fail
    assert {p.driver_id: p for p in calibrate(table, **kwargs)} == profiles


def test_identify_with_demos_adds_the_lane_change_term_to_the_score(lane_table):
    from driverstyle.identify import identify
    from driverstyle.learn.model import TrainConfig
    from driverstyle.learn.train import train
    from driverstyle.types import DriverstyleError

    model = train(lane_table, config=TrainConfig(epochs=2, seed=0), progress=False)
    plain = {r["episode_id"]: r for r in identify(model, lane_table)}
    weighed = identify(model, lane_table, demos=lane_table)
    assert all("lane_change_nll" in r and np.isfinite(r["lane_change_nll"]) for r in weighed)
    assert not any("lane_change_nll" in r for r in plain.values())
    # Where the best driver is unchanged, its score gained exactly the lane-change term.
    same = [r for r in weighed if r["driver_id"] == plain[r["episode_id"]]["driver_id"]]
    assert same and all(r["score"] == pytest.approx(plain[r["episode_id"]]["score"] + r["lane_change_nll"]) for r in same)
    with pytest.raises(DriverstyleError, match="method 'nll'"):
        identify(model, lane_table, method="replay", demos=lane_table)
