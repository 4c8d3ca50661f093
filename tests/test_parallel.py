"""Per-driver jobs on the local pool and on Ray (driverstyle.parallel): calibrate and profile give
the same results on either, a dead worker is retried, a failing driver is named and the others
kept, calibrate resumes from its store; leader replay of stretches longer than its road; no
traceback from any command."""

import json
import os
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from driverstyle import parallel
from driverstyle.calibrate import calibrate, store_path, write_profiles
from driverstyle.cli import main
from driverstyle.generate import generate
from driverstyle.learn.model import TrainConfig
from driverstyle.learn.profile import profile
from driverstyle.learn.train import train
from driverstyle.replay import replay_stretches
from driverstyle.scenario import load_scenario
from driverstyle.segments import replay_segments
from driverstyle.sim.base import run_episode
from driverstyle.sim.sumo import SumoSim
from driverstyle.table import write_table
from driverstyle.types import DriversFailedError, IDMParams

FAST = dict(maxiter=3, popsize=4, progress=False)  # a few optimiser generations: the tests check plumbing, not fits


def stretch(driver: str, seconds: float, *, lead: float = 25.0, gap0: float = 30.0, seed: int = 0) -> pd.DataFrame:
    """A synthetic follower behind one leader, 10 Hz: both speeds random walks around ``lead``."""
    rng = np.random.default_rng(seed)
    n = int(round(seconds / 0.1)) + 1
    lv = np.clip(lead + np.cumsum(rng.normal(0, 0.03, n)), 0, None)
    v = np.clip(lead + np.cumsum(rng.normal(0, 0.03, n)), 0, None)
    gap = gap0 + np.r_[0.0, np.cumsum((lv[1:] - v[1:]) * 0.1)]
    return pd.DataFrame({"driver_id": driver, "episode_id": f"{driver}_e", "t": np.round(np.arange(n) * 0.1, 9),
                         "position": np.cumsum(v * 0.1), "lane": 0, "speed": v, "accel": np.r_[np.diff(v) / 0.1, 0.0],
                         "gap": gap, "leader_speed": lv, "reference_speed": 30.0})  # recorded on a 30 m/s road


@pytest.fixture(scope="module")
def ray_instance(ray_exclusive):
    import ray  # the README's test command installs the ray extra

    with ray_exclusive():  # one local Ray instance on the machine at a time (tests/conftest.py)
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
        ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the test's own tasks go by value
        yield "local"
        ray.shutdown()


def _die_once(marks: str, key: int) -> int:
    """Kill this worker process the first time key 1 is run (a SIGKILL: nothing of Python runs)."""
    mark = Path(marks) / f"{key}.started"
    if key == 1 and not mark.exists():
        mark.touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return key * 10


def _always_die(_shared, key: int) -> int:
    if key == 2:
        os.kill(os.getpid(), signal.SIGKILL)
    return key


@pytest.mark.parametrize("backend", ["local", "ray"])
def test_a_killed_worker_is_retried_and_one_that_always_dies_is_named(backend, tmp_path, request):
    ray = request.getfixturevalue("ray_instance") if backend == "ray" else None
    results, errors = parallel.map_keys(_die_once, range(4), shared=str(tmp_path), workers=2, ray=ray, progress=False)
    assert results == {0: 0, 1: 10, 2: 20, 3: 30} and errors == {}
    results, errors = parallel.map_keys(_always_die, range(4), workers=2, ray=ray, progress=False)
    assert list(errors) == [2] and "died" in errors[2] and sorted(results) == [0, 1, 3]


def test_calibrate_keeps_every_driver_but_the_failing_one_and_resumes(tmp_path, capsys):
    # Driver "a" was recorded behind a leader at 80 m/s, above SUMO's top speed for a car: its SUMO
    # check fails (SUMO refuses the vehicle); "b" and "c" are ordinary.
    table = pd.concat([stretch("a", 8, lead=80.0, seed=1), stretch("b", 8), stretch("c", 8, seed=2)])
    with pytest.raises(DriversFailedError, match="driver 'a' failed") as caught:
        calibrate(table, workers=2, store=tmp_path / "store", **FAST)
    assert [p.driver_id for p in caught.value.results] == ["b", "c"]
    stored = {json.loads(f.read_text())["key"]: json.loads(f.read_text()) for f in (tmp_path / "store").glob("*.json")}
    assert set(stored) == {"a", "b", "c"} and stored["a"]["check"] is None and stored["a"]["fit"]["params"]
    # CLI: the other drivers written, one line naming the driver, exit 1; a rerun resumes (same files).
    path, out = tmp_path / "t.parquet", tmp_path / "profiles.xml"
    write_table(table, path)
    assert main(["calibrate", str(path), "--out", str(out), "--workers", "2", "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "driver 'a'" in err and "rerun resumes" in err
    assert [r["driver_id"] for r in json.loads(out.with_suffix(".json").read_text())] == ["b", "c"]
    first = out.with_suffix(".json").read_bytes()
    stamps = {f.name: f.stat().st_mtime_ns for f in store_path(out).glob("*.json")}
    assert main(["calibrate", str(path), "--out", str(out), "--workers", "2", "--quiet"]) == 1
    assert out.with_suffix(".json").read_bytes() == first
    again = {f.name: f.stat().st_mtime_ns for f in store_path(out).glob("*.json")}
    assert [n for n in stamps if again[n] != stamps[n]] == [next(n for n in stamps if n.startswith("a-"))]  # only "a" was redone
    # Another table (b's rows changed) is not taken from the store: b is fitted again.
    changed = table.assign(gap=np.where(table["driver_id"] == "b", table["gap"] + 1.0, table["gap"]))
    write_table(changed[changed["driver_id"] != "a"], path)
    assert main(["calibrate", str(path), "--out", str(out), "--workers", "2", "--quiet"]) == 0
    rows = {r["driver_id"]: r for r in json.loads(out.with_suffix(".json").read_text())}
    assert rows["c"] == {r["driver_id"]: r for r in json.loads(first)}["c"] and rows["b"] != {r["driver_id"]: r for r in json.loads(first)}["b"]


def test_calibrate_on_ray_writes_the_local_files_byte_for_byte(tmp_path, ray_instance):
    table = pd.concat([stretch(d, 6, seed=i) for i, d in enumerate("abc")])
    local = write_profiles(calibrate(table, workers=2, **FAST), tmp_path / "local.xml")
    on_ray = write_profiles(calibrate(table, workers=2, ray=ray_instance, **FAST), tmp_path / "ray.xml")
    for a, b in zip(local, on_ray):
        assert a.read_bytes() == b.read_bytes()


def test_profile_is_per_driver_and_the_same_on_any_backend(ray_instance, monkeypatch):
    from driverstyle.learn import profile as profile_module

    demos = generate(styles=["aggressive", "keep_speed"], drivers_per_style=2, episodes=1, duration=8.0, seed=3, progress=False).table
    ids = sorted(demos["driver_id"].unique())
    model = train(demos[demos["driver_id"].isin(ids[::2])],
                  config=TrainConfig(epochs=2, shared_sizes=(16,), policy_sizes=(8,), style_dim=3, seed=0), progress=False)
    new = demos[~demos["driver_id"].isin(ids[::2])]
    one = profile(model, new, workers=1)
    on_ray = profile(model, new, workers=2, ray=ray_instance)
    assert one.profiled == on_ray.profiled == ids[1::2]
    np.testing.assert_array_equal(one.model.style_vectors, on_ray.model.style_vectors)
    # Per driver: a vector does not depend on the other drivers of its task (one driver a task,
    # on 2 local workers, gives the same vectors within float rounding), nor on the table's others.
    monkeypatch.setattr(profile_module, "CHUNK", 1)
    two = profile(model, new, workers=2)
    assert two.profiled == one.profiled
    np.testing.assert_allclose(two.model.style_vectors, one.model.style_vectors, rtol=1e-5, atol=1e-6)
    alone = profile(model, new[new["driver_id"] == ids[1]], workers=1)
    np.testing.assert_array_equal(alone.model.style_vectors[-1], two.model.style_vectors[-2])


def test_a_stretch_that_fits_replays_identically_on_a_lengthened_road():
    seg = replay_segments(stretch("a", 30))
    idm = {"a": IDMParams(1.2, 2.0, 1.3, 2.0, 30.0, 4.0)}
    scenario = load_scenario("leader_replay")
    shipped = replay_stretches(seg, idm=idm, progress=False)
    # The same stretch on a scenario that claims a 200 m road: the replay lengthens it (to 200 m × 2^k).
    spec = scenario.replay_episode(follower_idm=idm["a"], speed=seg[0].speed[0], gap=seg[0].gap[0],
                                   leader_speeds=np.r_[seg[0].leader_speed, seg[0].leader_speed[-1]])
    with SumoSim(replace(scenario, edge_length=200.0)) as sim:
        rows = run_episode(sim, spec)
        assert list(sim._roads) == [200.0 * 2**4]  # the leader from 235 m, 30 s at 25 m/s, 1 km margin: 1985 m → 3.2 km
    np.testing.assert_array_equal(rows["gap"].to_numpy()[1:], shipped["gap"].to_numpy())
    np.testing.assert_array_equal(rows["speed"].to_numpy()[1:], shipped["speed"].to_numpy())


def test_a_stretch_longer_than_the_replay_road_replays_to_its_end():
    # 760 s at 28 m/s: 21 km, more than the 20 km road (the leader left the network before).
    seg = replay_segments(stretch("a", 760, lead=28.0))
    rows = replay_stretches(seg, idm={"a": IDMParams(1.2, 2.0, 1.3, 2.0, 30.0, 4.0)}, progress=False)
    assert len(rows) == len(seg[0].gap) - 1 and np.isfinite(rows["gap"]).all() and not rows["collision"].any()


def test_an_unexpected_error_is_one_line_and_exit_1(tmp_path):
    """A command made to fail unexpectedly: calibrate's store folder name taken by a file."""
    path, out = tmp_path / "t.parquet", tmp_path / "profiles.xml"
    write_table(stretch("a", 6), path)
    store_path(out).write_text("not a folder")
    done = subprocess.run([sys.executable, "-m", "driverstyle.cli", "calibrate", str(path), "--out", str(out), "--quiet"],
                          capture_output=True, text=True, env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert done.returncode == 1, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr and "FileExistsError" in lines[0] and lines[0].startswith("driverstyle calibrate: failed:")
    assert not out.exists()
