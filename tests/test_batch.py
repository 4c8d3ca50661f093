"""batch: grids, a process per run, retries, resume after SIGKILL, identical tables."""

import os
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest

from driverstyle import batch
from driverstyle.cli import main

GRID = """
job = "{job}"
scenario = "car_following"
[fixed]
styles = ["keep_speed"]
drivers_per_style = 1
episodes = 1
duration = 2.0
[axes]
seed = {seeds}
{extra}
"""


def grid(tmp_path, *, job="generate", seeds="[0, 1, 2, 3]", extra="", name="grid.toml"):
    path = tmp_path / name
    path.write_text(GRID.format(job=job, seeds=seeds, extra=extra))
    return path


def flaky(params, scenario):
    """A job that dies on seed 1 and raises on seed 2 (every attempt), else generates."""
    if params["seed"] == 1:
        os._exit(3)
    if params["seed"] == 2:
        raise RuntimeError("boom on seed 2")
    return batch._job_generate(params, scenario)


def test_faults_are_retried_once_then_recorded_and_the_rest_completes(tmp_path, monkeypatch):
    monkeypatch.setitem(batch.JOBS, "flaky", flaky)
    summary = batch.run_batch(grid(tmp_path, job="flaky"), tmp_path / "out", workers=2, progress=False)
    by_seed = summary.set_index("param_seed")
    assert by_seed.loc[0, "status"] == by_seed.loc[3, "status"] == "complete"
    assert by_seed.loc[1, "status"] == "failed" and "died (exit code 3)" in by_seed.loc[1, "error"]
    assert by_seed.loc[2, "status"] == "failed" and "boom on seed 2" in by_seed.loc[2, "error"]
    assert by_seed.loc[1, "attempts"] == by_seed.loc[2, "attempts"] == 2
    for run_id in by_seed.loc[[0, 3], "run_id"]:
        assert len(pd.read_parquet(tmp_path / "out" / "runs" / run_id / "table.parquet")) == 20


def test_a_run_over_its_timeout_is_killed_and_failed(tmp_path, monkeypatch):
    monkeypatch.setitem(batch.JOBS, "slow", lambda params, scenario: time.sleep(60))
    summary = batch.run_batch(grid(tmp_path, job="slow", seeds="[0]"), tmp_path / "out", timeout=0.5, progress=False)
    assert summary.loc[0, "status"] == "failed" and "timed out" in summary.loc[0, "error"]


def test_one_worker_two_workers_same_tables_and_resume_skips_complete_runs(tmp_path):
    path = grid(tmp_path, extra="background_count = [20, 30]")
    one = batch.run_batch(path, tmp_path / "one", workers=1, progress=False)
    two = batch.run_batch(path, tmp_path / "two", workers=2, progress=False)
    assert len(one) == 8 and (one["status"] == "complete").all()
    assert list(one["run_id"]) == list(two["run_id"])
    for run_id in one["run_id"]:
        a = pd.read_parquet(tmp_path / "one" / "runs" / run_id / "table.parquet")
        b = pd.read_parquet(tmp_path / "two" / "runs" / run_id / "table.parquet")
        pd.testing.assert_frame_equal(a, b)
    again = batch.run_batch(path, tmp_path / "one", workers=2, progress=False)
    assert again["resumed"].all() and list(again["run_id"]) == list(one["run_id"])


def test_sigkill_midway_then_resume_gives_every_run_exactly_once(tmp_path):
    path = grid(tmp_path, seeds=str(list(range(12))))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "driverstyle.cli", "batch", str(path), "--out", str(out), "--workers", "2", "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 60
    while time.time() < deadline and len(list(out.glob("runs/*/metrics.json"))) < 3:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the batch and its run processes
    proc.wait()
    done_before = len(list(out.glob("runs/*/metrics.json")))
    assert 3 <= done_before < 12 and not (out / "summary.parquet").exists()
    summary = batch.run_batch(path, out, workers=2, progress=False)
    assert len(summary) == 12 and summary["run_id"].is_unique and (summary["status"] == "complete").all()
    assert int(summary["resumed"].sum()) == done_before
    for run_id in summary["run_id"]:
        assert len(pd.read_parquet(out / "runs" / run_id / "table.parquet")) == 20


@pytest.mark.parametrize(
    "extra, seeds, words",
    [
        ("speed_of_light = [1]", "[0]", "unknown axis 'speed_of_light'"),
        ("", "[]", "axis 'seed' must be a non-empty list"),
    ],
)
def test_bad_grids_exit_2_and_start_nothing(tmp_path, capsys, extra, seeds, words):
    path = grid(tmp_path, seeds=seeds, extra=extra)
    assert main(["batch", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0]
    assert not (tmp_path / "out").exists()


def test_unknown_scenario_or_model_is_refused_before_anything_starts(tmp_path, capsys):
    path = tmp_path / "g.toml"
    path.write_text('job = "generate"\nscenario = "moon"\n[axes]\nseed = [0]\n')
    assert main(["batch", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "'moon'" in capsys.readouterr().err
    path.write_text('job = "drive"\nmodel = "missing.pt"\n[axes]\nseed = [0]\n')
    assert main(["batch", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "missing.pt" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_the_shipped_example_grid_loads():
    from pathlib import Path

    job, runs = batch.load_grid(Path(__file__).resolve().parents[1] / "demos" / "grid_example.toml")
    assert job == "generate" and len(runs) == 8 and len({r.run_id for r in runs}) == 8


@pytest.mark.slow
def test_ray_backend_on_a_local_instance_gives_the_local_tables(tmp_path):
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'driverstyle[ray]')")
    # seed 0 runs; a 999-s episode does not fit the road: an exception inside the Ray task.
    path = grid(tmp_path, seeds="[0, 1]", extra="duration = [2.0, 999.0]")
    local = batch.run_batch(path, tmp_path / "local", workers=2, progress=False)
    ray_runs = batch.run_batch(path, tmp_path / "ray", workers=2, backend="ray", progress=False)
    pd.testing.assert_frame_equal(local[["run_id", "status"]], ray_runs[["run_id", "status"]])
    failed = ray_runs[ray_runs["status"] == "failed"]
    assert len(failed) == 2 and failed["error"].str.contains("exceeds the road").all() and (failed["attempts"] == 2).all()
    for run_id in local.loc[local["status"] == "complete", "run_id"]:
        a = pd.read_parquet(tmp_path / "local" / "runs" / run_id / "table.parquet")
        b = pd.read_parquet(tmp_path / "ray" / "runs" / run_id / "table.parquet")
        pd.testing.assert_frame_equal(a, b)
