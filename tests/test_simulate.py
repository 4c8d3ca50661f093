"""simulate: learned drivers in a SUMO scenario of the user's, on a tiny city grid with traffic
lights built by SUMO's own tools, with a model trained for one epoch on a tiny generated table."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from driverstyle import simulate as sim_module
from driverstyle.cli import main
from driverstyle.learn.model import MeanPolicy, TrainConfig, load, save
from driverstyle.learn.train import train
from driverstyle.generate import generate
from driverstyle.sim.network import build_city_grid, parse_sumocfg
from driverstyle.simulate import (AssignmentError, Rule, assignment_from_flags, load_assignment, next_speed, simulate,
                                  transfer_scale)
from driverstyle.table import read_table
from driverstyle.types import ScenarioError, UnknownDriverError

END = 40.0  # s of simulated time per run


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("simulate")
    table = generate(styles=["aggressive", "keep_speed"], drivers_per_style=1, episodes=1, duration=5.0, seed=0, progress=False).table
    model = train(table, config=TrainConfig(epochs=2, seed=0), progress=False)
    save(model, root / "model.pt")
    history = train(table, config=TrainConfig(epochs=1, seed=0, history=2), progress=False)
    save(history, root / "model_h2.pt")
    cfg = build_city_grid(root / "grid", blocks=2, block_length=120.0, trips_until=20.0, period=1.0, seed=3)
    return {"root": root, "model": root / "model.pt", "model_h2": root / "model_h2.pt", "cfg": cfg}


def run(world, out, **kwargs):
    kwargs.setdefault("end", END)
    kwargs.setdefault("progress", False)
    return simulate(world["cfg"], load(kwargs.pop("model", world["model"])), out, **kwargs)


def test_a_run_writes_run_json_the_table_and_sumos_outputs(world, tmp_path):
    info = run(world, tmp_path / "out", assignment=assignment_from_flags(share=0.5))
    out = tmp_path / "out"
    assert json.loads((out / "run.json").read_text()) == info
    assert (out / "tripinfo.xml").is_file()  # the config's tripinfo-output, redirected into DIR
    assert 0 < info["learned"] < info["inserted"] and info["collisions"] == 0 and info["teleports"] == 0
    assert info["vehicle_updates_per_second"] > 0 and info["versions"]["sumo"].startswith("SUMO")
    table = read_table(out / "trajectories.parquet")  # the trajectory-table contract holds
    assert table["learned"].all() and table["vehicle_id"].nunique() == info["learned"]
    assert set(table["driver_id"]) <= set(load(world["model"]).driver_ids)
    # accel is the executed one: speed[t+dt] = speed[t] + accel·dt within every episode
    for _, ep in table.groupby("episode_id"):
        v = ep["speed"].to_numpy()
        np.testing.assert_allclose(v[1:], v[:-1] + ep["accel"].to_numpy()[:-1] * 0.1, atol=1e-6)
    # nobody is left behind in a partial folder
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_one_batched_forward_per_step_for_all_learned_vehicles(world, tmp_path, monkeypatch):
    model = load(world["model"])
    calls = []
    real_forward = MeanPolicy.__call__

    def counting_forward(self, features, driver_index=None):
        calls.append((len(features), np.asarray(driver_index).copy()))
        return real_forward(self, features, driver_index)

    monkeypatch.setattr(MeanPolicy, "__call__", counting_forward)
    info = simulate(world["cfg"], model, tmp_path / "out", assignment=assignment_from_flags(share=1.0), end=END, progress=False)
    assert len(calls) <= info["steps"] and max(n for n, _ in calls) > 3  # several vehicles in one forward
    drivers = {int(i) for _, idx in calls for i in idx}
    assert drivers == set(range(len(model.driver_ids)))  # each row its own driver
    # every learned vehicle-step is one row of one forward: the table has them all but each
    # vehicle's last (its accel needs the step after)
    table = pd.read_parquet(tmp_path / "out" / "trajectories.parquet")
    assert sum(n for n, _ in calls) == len(table) + table["vehicle_id"].nunique()


def test_same_seed_same_run_other_seed_other_drivers(world, tmp_path):
    a = run(world, tmp_path / "a", assignment=assignment_from_flags(share=0.5), seed=4)
    b = run(world, tmp_path / "b", assignment=assignment_from_flags(share=0.5), seed=4)
    c = run(world, tmp_path / "c", assignment=assignment_from_flags(share=0.5), seed=5)
    ta, tb, tc = (pd.read_parquet(tmp_path / x / "trajectories.parquet") for x in "abc")
    pd.testing.assert_frame_equal(ta, tb)
    assert a["learned"] == b["learned"]
    learned = lambda t: set(zip(t["vehicle_id"], t["driver_id"]))  # noqa: E731
    assert learned(ta) != learned(tc)


def test_vtype_rules_styles_and_weights(world, tmp_path):
    path = tmp_path / "a.toml"
    path.write_text('[vtype.car]\nshare = 1.0\ndrivers = "style:keep_speed"\n')
    info = run(world, tmp_path / "out", assignment=load_assignment(path))
    table = pd.read_parquet(tmp_path / "out" / "trajectories.parquet")
    assert info["learned"] == info["inserted"] and set(table["style"]) == {"keep_speed"}
    model = load(world["model"])
    one = model.driver_ids[0]
    index, p = Rule(drivers=((one, 3.0), (model.driver_ids[1], 1.0))).resolve(model)
    assert list(index) == [0, 1] and np.allclose(p, [0.75, 0.25])


def test_record_all_and_decimation_keep_the_contract(world, tmp_path):
    info = run(world, tmp_path / "out", assignment=assignment_from_flags(share=0.3), record="all", record_every=5)
    table = read_table(tmp_path / "out" / "trajectories.parquet")
    assert table["vehicle_id"].nunique() > info["learned"] and (~table["learned"]).any()
    dts = table.groupby("episode_id")["t"].diff().dropna()
    np.testing.assert_allclose(dts, 0.5, atol=1e-6)
    for _, ep in table.groupby("episode_id"):
        v = ep["speed"].to_numpy()
        np.testing.assert_allclose(v[1:], v[:-1] + ep["accel"].to_numpy()[:-1] * 0.5, atol=1e-6)
    none = run(world, tmp_path / "none", record="none")
    assert none["trajectory_rows"] == 0 and not (tmp_path / "none" / "trajectories.parquet").exists()


def test_the_table_streams_to_disk_in_row_groups(world, tmp_path, monkeypatch):
    whole = run(world, tmp_path / "whole", assignment=assignment_from_flags(share=1.0))
    monkeypatch.setattr(sim_module, "_FLUSH_ROWS", 500)
    run(world, tmp_path / "streamed", assignment=assignment_from_flags(share=1.0))
    streamed = pq.ParquetFile(tmp_path / "streamed" / "trajectories.parquet")
    assert streamed.metadata.num_row_groups >= whole["trajectory_rows"] // 500
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "whole" / "trajectories.parquet"), streamed.read().to_pandas())


def test_a_model_with_history_drives(world, tmp_path):
    info = run(world, tmp_path / "out", model=world["model_h2"], assignment=assignment_from_flags(share=1.0))
    assert info["learned"] > 0 and info["collisions"] == 0


def test_speed_limit_transfer():
    # k = V_ref / V_lane on slower lanes, 1 on lanes as fast as the reference or faster
    np.testing.assert_allclose(transfer_scale(np.array([15.0, 30.0, 40.0]), 30.0), [2.0, 1.0, 1.0])
    # scaled inputs: a policy's 2 m/s² at k = 2 is 1 m/s²; never accelerating past the cap
    v = next_speed(np.array([10.0, 14.0, 14.0]), np.array([2.0, 5.0, -1.0]), np.array([2.0, 2.0, 2.0]),
                   cap=np.array([15.0, 14.5, 14.5]), decel=np.array([4.5] * 3), dt=0.1)
    np.testing.assert_allclose(v, [10.1, 14.25, 13.95])
    # above the cap (a slower lane began), it brakes off at its comfortable deceleration
    np.testing.assert_allclose(next_speed(np.array([10.0]), np.array([0.0]), np.array([1.0]), np.array([5.0]), np.array([4.5]), 0.1), [9.55])
    # a policy asking for 9 m/s² (a cut-in well inside its desired gap) brakes at its vType's
    # comfortable 4.5 m/s²: harder is SUMO's safe speed's, when a collision would follow; without
    # SUMO's safety it is the policy's own
    hard = dict(k=np.ones(2), cap=np.array([30.0, 30.0]), decel=np.array([4.5, 3.0]), dt=0.1)
    np.testing.assert_allclose(next_speed(np.array([27.0, 27.0]), np.array([-9.0, -9.0]), **hard), [26.55, 26.7])
    np.testing.assert_allclose(next_speed(np.array([27.0, 27.0]), np.array([-9.0, -2.0]), **hard, comfortable=False), [26.1, 26.8])


def test_learned_vehicles_never_exceed_the_limit_on_the_grid(world, tmp_path):
    import xml.etree.ElementTree as ET

    # A reference far above the streets' 13.89 m/s: the policy wants to go fast.
    info = run(world, tmp_path / "out", assignment=assignment_from_flags(share=1.0), reference_speed=60.0, end=None)
    table = pd.read_parquet(tmp_path / "out" / "trajectories.parquet")
    factor = {t.get("id"): float(t.get("speedFactor")) for t in ET.parse(tmp_path / "out" / "tripinfo.xml").getroot().iter("tripinfo")}
    assert info["arrived"] == info["inserted"] == len(factor)
    top = table.groupby("vehicle_id")["speed"].max()
    limit = pd.Series(factor).reindex(top.index) * 13.89
    assert (top <= limit + 1e-6).all(), (top - limit).max()
    assert (top > 0.9 * limit).mean() > 0.5  # and they do drive up to it


def test_a_builtin_scenario_by_name(world, tmp_path):
    info = simulate("city_grid", load(world["model"]), tmp_path / "out", end=10.0, progress=False)
    assert info["learned"] > 0 and info["scenario"].endswith("city_grid.sumocfg")


def bad(argv, capsys):
    try:
        code = main(["simulate", *map(str, argv)])
    except SystemExit as exc:  # a flag out of its range is refused as argparse reads it
        code = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    return code, err


@pytest.mark.parametrize("case", ["missing", "broken", "vtype", "driver", "style", "share", "dt"])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(world, tmp_path, capsys, case):
    cfg, model, extra = world["cfg"], world["model"], []
    if case == "missing":
        cfg = tmp_path / "nothere.sumocfg"
    elif case == "broken":
        cfg = tmp_path / "broken.sumocfg"
        cfg.write_text("<configuration><input>")
    elif case == "vtype":
        (tmp_path / "a.toml").write_text('[vtype.truck]\ndrivers = "all"\n')
        extra = ["--assign", tmp_path / "a.toml"]
    elif case == "driver":
        extra = ["--drivers", "nobody_00"]
    elif case == "style":
        extra = ["--drivers", "style:timid"]
    elif case == "share":
        extra = ["--share", "1.5"]
    elif case == "dt":
        cfg = tmp_path / "slow.sumocfg"
        cfg.write_text(Path(world["cfg"]).read_text().replace('"0.1"', '"0.2"').replace('value="grid', f'value="{Path(world["cfg"]).parent}/grid'))
    code, err = bad([cfg, "--model", model, "--out", tmp_path / "out", *extra, "--end", "5"], capsys)
    named = {"missing": "nothere.sumocfg", "broken": "broken.sumocfg", "vtype": "'truck'", "driver": "'nobody_00'",
             "style": "'timid'", "share": "1.5", "dt": "0.2"}[case]
    assert code == 2 and len(err) == 1 and named in err[0], err
    assert not (tmp_path / "out").exists() and not any(p.name.startswith(".out") for p in tmp_path.iterdir())


def test_assignment_files_are_checked():
    with pytest.raises(AssignmentError, match="share=-0.1"):
        Rule(share=-0.1)
    with pytest.raises(AssignmentError, match="weight"):
        Rule(drivers=(("a", 0.0),))


def test_the_cli_runs_a_builtin_path_and_prints_a_summary(world, tmp_path):
    done = subprocess.run([sys.executable, "-m", "driverstyle.cli", "simulate", str(world["cfg"]), "--model", str(world["model"]),
                           "--out", str(tmp_path / "out"), "--share", "0.5", "--end", "10", "--quiet"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "vehicle updates/s" in done.stdout and (tmp_path / "out" / "run.json").is_file()


def test_batch_simulate_job_local(world, tmp_path):
    from driverstyle.batch import run_batch

    grid = tmp_path / "grid.toml"
    rel = Path(world["cfg"]).relative_to(world["root"])
    (world["root"] / "grid.toml").write_text(
        f'job = "simulate"\nmodel = "model.pt"\nscenario = "{rel}"\n[fixed]\nend = 10.0\n[axes]\nseed = [0, 1]\nshare = [0.5, 1.0]\n')
    grid = world["root"] / "grid.toml"
    summary = run_batch(grid, tmp_path / "batch", workers=2, progress=False)
    assert len(summary) == 4 and (summary["status"] == "complete").all(), summary["error"].tolist()
    assert (summary["learned"] > 0).all() and (summary["collisions"] == 0).all()
    for run_id in summary["run_id"]:
        assert (tmp_path / "batch" / "runs" / run_id / "run.json").is_file()
    again = run_batch(grid, tmp_path / "batch", workers=2, progress=False)
    assert again["resumed"].all()


@pytest.mark.slow
def test_city_grid_demo_tiny(tmp_path):
    demo = Path(__file__).resolve().parents[1] / "demos" / "city_grid.py"
    done = subprocess.run([sys.executable, str(demo), "--out", str(tmp_path), "--tiny"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    comparison = json.loads((tmp_path / "comparison.json").read_text())
    assert comparison["learned"]["learned"] > 0 and comparison["idm"]["learned"] == 0
    for run in comparison.values():
        assert run["all_trips_arrived"] and run["collisions"] == 0 and run["teleports"] == 0
    assert (tmp_path / "comparison.png").stat().st_size > 10_000


def test_without_sumo_safety_the_speeds_are_the_policys(world, tmp_path):
    info = run(world, tmp_path / "out", assignment=assignment_from_flags(share=1.0), sumo_safety=False)
    assert info["sumo_safety"] is False and info["envelope_interventions"] == 0 and info["learned"] > 0
    safe = run(world, tmp_path / "safe", assignment=assignment_from_flags(share=1.0))
    assert safe["envelope_interventions"] > 0  # the grid's lights and junctions: SUMO's safe speed binds


@pytest.mark.slow
@pytest.mark.ray
def test_batch_simulate_job_on_ray(world, tmp_path):
    import ray  # noqa: F401 - the README's test command installs the ray extra: no skip
    from driverstyle.batch import run_batch

    grid = tmp_path / "grid.toml"
    grid.write_text(f'job = "simulate"\nmodel = "{world["model"]}"\nscenario = "{world["cfg"]}"\n[fixed]\nend = 10.0\n[axes]\nseed = [0, 1]\n')
    summary = run_batch(grid, tmp_path / "batch", workers=2, backend="ray", progress=False)
    assert (summary["status"] == "complete").all(), summary["error"].tolist()
    assert (summary["learned"] > 0).all()


def test_a_simulate_grid_with_a_bad_assignment_is_refused_before_any_run(world, tmp_path):
    from driverstyle.batch import GridError, load_grid

    (tmp_path / "a.toml").write_text('[vtype.truck]\ndrivers = "all"\n')
    grid = tmp_path / "grid.toml"
    grid.write_text(f'job = "simulate"\nmodel = "{world["model"]}"\nscenario = "{world["cfg"]}"\n[axes]\nassignment = ["a.toml"]\n')
    with pytest.raises(GridError, match="truck"):
        load_grid(grid)


def test_network_neighbours_match_sumos_own_search(tmp_path):
    """NetworkSim.neighbours (lanes' sorted lists, SUMO's getNeighbors only across edge ends)
    against libsumo's getNeighbors for every vehicle on a 2-edge 3-lane road: the same vehicles,
    gaps SUMO's distance + minGap, NaN beyond 200 m."""
    import libsumo

    from driverstyle.sim.network import NetworkSim, _sumocfg, run_tool, sumo_binary
    from driverstyle.types import GAP_RANGE, neighbour_gap_column

    (tmp_path / "n.nod.xml").write_text('<nodes><node id="a" x="0" y="0"/><node id="b" x="500" y="0"/><node id="c" x="1000" y="0"/></nodes>')
    (tmp_path / "n.edg.xml").write_text('<edges><edge id="ab" from="a" to="b" numLanes="3" speed="30"/>'
                                        '<edge id="bc" from="b" to="c" numLanes="3" speed="30"/></edges>')
    run_tool([sumo_binary("netconvert"), "-n", str(tmp_path / "n.nod.xml"), "-e", str(tmp_path / "n.edg.xml"),
              "-o", str(tmp_path / "n.net.xml"), "--no-turnarounds", "true"], "netconvert")
    (tmp_path / "n.rou.xml").write_text('<routes><vType id="car" minGap="2.5" length="5"/><route id="r" edges="ab bc"/>'
                                        '<flow id="f" type="car" route="r" begin="0" end="60" vehsPerHour="3600" departLane="random" departSpeed="max"/></routes>')
    cfg = parse_sumocfg(_sumocfg(tmp_path / "n.sumocfg", net="n.net.xml", routes="n.rou.xml", step_length=0.1, end=60, outputs={}))
    with NetworkSim(cfg, tmp_path, seed=0) as sim:
        ids: list[str] = []
        while sim.time < 45.0:
            departed, arrived = sim.step()
            for v in departed:
                sim.subscribe(v, "car", odometer=False)
            ids = [v for v in ids if v not in arrived] + departed
            sim.read()
        state = sim.state(ids, np.full(len(ids), 2.5))
        mine = sim.neighbours(ids, state.row)
        compared = across = 0
        for side, right in (("left", 0), ("right", 1)):
            for role, leaders in (("leader", 2), ("follower", 0)):
                gaps = mine[neighbour_gap_column(side, role)]
                for i, vid in enumerate(ids):
                    hits = libsumo.vehicle.getNeighbors(vid, leaders | right)
                    want = hits[0][1] + 2.5 if hits and hits[0][1] + 2.5 <= GAP_RANGE else np.nan
                    assert (np.isnan(want) and np.isnan(gaps[i])) or abs(gaps[i] - want) < 1e-6, (vid, side, role, gaps[i], hits)
                    compared += not np.isnan(want)
                    if hits and libsumo.vehicle.getRoadID(vid) != libsumo.vehicle.getRoadID(hits[0][0]) and not np.isnan(want):
                        across += 1
    assert compared > 50 and across >= 1, (compared, across)
