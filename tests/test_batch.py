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


def a_job(run):
    """A grid job running ``run`` that takes generate's settings."""
    return batch.Job(run, batch.JOBS["generate"].settings)


def tiny_table(params, scenario):
    """A valid three-row table without a simulator: for tests of the batch machinery itself."""
    return pd.DataFrame({"driver_id": "d", "episode_id": f"e{params['seed']}", "t": [0.0, 0.1, 0.2], "position": [0.0, 2.0, 4.0],
                         "lane": 1, "speed": 20.0, "accel": 0.0, "gap": 30.0, "leader_speed": 20.0})


def test_faults_are_retried_once_then_recorded_and_the_rest_completes(tmp_path, monkeypatch):
    monkeypatch.setitem(batch.JOBS, "flaky", a_job(flaky))
    summary = batch.run_batch(grid(tmp_path, job="flaky"), tmp_path / "out", workers=2, progress=False)
    by_seed = summary.set_index("param_seed")
    assert by_seed.loc[0, "status"] == by_seed.loc[3, "status"] == "complete"
    assert by_seed.loc[1, "status"] == "failed" and "died (exit code 3)" in by_seed.loc[1, "error"]
    assert by_seed.loc[2, "status"] == "failed" and "boom on seed 2" in by_seed.loc[2, "error"]
    assert by_seed.loc[1, "attempts"] == by_seed.loc[2, "attempts"] == 2
    for run_id in by_seed.loc[[0, 3], "run_id"]:
        assert len(pd.read_parquet(tmp_path / "out" / "runs" / run_id / "table.parquet")) == 20


def test_a_run_over_its_timeout_is_killed_and_failed(tmp_path, monkeypatch):
    monkeypatch.setitem(batch.JOBS, "slow", a_job(lambda params, scenario: time.sleep(60)))
    summary = batch.run_batch(grid(tmp_path, job="slow", seeds="[0]"), tmp_path / "out", timeout=0.5, progress=False)
    assert summary.loc[0, "status"] == "failed" and "timed out" in summary.loc[0, "error"]


def torch_table(params, scenario):
    """tiny_table after a matmul large enough for torch to run it on several threads."""
    import torch

    a = torch.ones(256, 256)
    assert float((a @ a)[0, 0]) == 256.0
    return tiny_table(params, scenario)


def test_a_run_process_can_use_torch_after_the_parent_did_on_two_threads(tmp_path, monkeypatch):
    # A forked child inherits GNU OpenMP's state without its threads; its first parallel matmul
    # used to wait forever (the local backend forks every run).
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        a = torch.ones(256, 256)
        for _ in range(5):
            a @ a
        monkeypatch.setitem(batch.JOBS, "generate", a_job(torch_table))
        out = batch.run_batch(grid(tmp_path, seeds="[0, 1]"), tmp_path / "out", workers=2, timeout=60.0, progress=False)
    finally:
        torch.set_num_threads(threads)
    assert (out["status"] == "complete").all(), out["error"].tolist()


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


def test_a_failed_run_makes_batch_exit_1_and_the_summary_is_still_written(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(batch.JOBS, "flaky", a_job(flaky))  # seed 2 raises; seed 3 generates
    out = tmp_path / "out"
    assert main(["batch", str(grid(tmp_path, job="flaky", seeds="[2, 3]")), "--out", str(out), "--workers", "2", "--quiet"]) == 1
    captured = capsys.readouterr()
    assert "2 runs, 1 complete, 1 failed" in captured.out and "1 of 2 runs failed" in captured.err
    assert sorted(pd.read_parquet(out / "summary.parquet")["status"]) == ["complete", "failed"]


@pytest.mark.parametrize(
    "extra, seeds, words",
    [
        ("speed_of_light = [1]", "[0]", ["unknown axis 'speed_of_light'"]),
        ("", "[]", ["axis 'seed' must be a non-empty list"]),
        ("", "[0, -1]", ["axis 'seed'", "seed = -1", "whole number in [0, 4294967295]"]),
        ("[[runs]]\nseed = 5", "[0]", ["mode = 'product' does not use [[runs]]"]),
    ],
)
def test_bad_grids_exit_2_and_start_nothing(tmp_path, capsys, extra, seeds, words):
    path = grid(tmp_path, seeds=seeds, extra=extra)
    assert main(["batch", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and all(w in err[0] for w in words), err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "old, new, words",
    [
        ("episodes = 1", "episodes = -1", ["[fixed]", "episodes = -1", "valid: a whole number ≥ 1"]),
        ("episodes = 1", "episodes = 1.5", ["episodes = 1.5", "valid: a whole number ≥ 1"]),
        ("episodes = 1", "episodez = 1", ["[fixed] has unknown key 'episodez'", "drivers_per_style", "episodes"]),
        ("drivers_per_style = 1", "drivers_per_style = 0", ["drivers_per_style = 0", "≥ 1"]),
        ("duration = 2.0", "duration = 0.0", ["duration = 0.0", "valid: a number > 0"]),
        ("duration = 2.0", "duration = 999.0", ["duration = 999.0", "valid: a number in (0, ", "car_following"]),
        ('styles = ["keep_speed"]', 'styles = ["sleepy"]', ["unknown style 'sleepy'", "keep_speed"]),
        ('styles = ["keep_speed"]', 'styles = "keep_speed"', ["styles = 'keep_speed' must be a list"]),
        ("[axes]\nseed = [0, 1, 2, 3]", 'mode = "list"\n[[runs]]\nseed = 0\n[[runs]]\nepisodes = 0', ["[[runs]] #2", "episodes = 0", "≥ 1"]),
        ("[axes]\nseed = [0, 1, 2, 3]", 'mode = "list"\n[axes]\nseed = [0]\n[[runs]]\nseed = 1', ["mode = 'list' does not use [axes]"]),
        ("[axes]\nseed = [0, 1, 2, 3]", "[axes]\nbackground_count = [20, -5]", ["background_count = -5", "whole number ≥ 0"]),
    ],
)
def test_a_grids_values_are_checked_before_anything_starts(tmp_path, capsys, old, new, words):
    path = grid(tmp_path)
    text = path.read_text()
    assert old in text
    body = text.replace(old, new)
    if 'mode = "list"' in body:  # a top-level key: it goes before the first table
        body = 'mode = "list"\n' + body.replace('mode = "list"\n', "")
    path.write_text(body)
    assert main(["batch", str(path), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0] and all(w in err[0] for w in words), err
    assert not (tmp_path / "out").exists()


def test_workers_and_timeout_are_checked_by_the_cli_and_the_library(tmp_path, capsys):
    path = grid(tmp_path, seeds="[0]")
    for flag, value, words in (("--timeout", "0", "a number > 0"), ("--timeout", "-5", "a number > 0"), ("--workers", "0", "a whole number ≥ 1")):
        with pytest.raises(SystemExit) as exit_:
            main(["batch", str(path), "--out", str(tmp_path / "out"), flag, value])
        assert exit_.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"argument {flag}: must be {words}, got '{value}'" in err[0], err
    with pytest.raises(batch.GridError, match="timeout must be a number > 0"):
        batch.run_batch(path, tmp_path / "out", timeout=0.0, progress=False)
    assert not (tmp_path / "out").exists()


def test_run_ids_follow_the_content_of_the_model_file(tmp_path, monkeypatch):
    """Retraining model.pt in place must not resume the runs of the old model."""
    monkeypatch.setitem(batch.JOBS, "tiny", a_job(tiny_table))
    model = tmp_path / "model.pt"
    path = tmp_path / "g.toml"
    path.write_text('job = "tiny"\nmodel = "model.pt"\n[axes]\nseed = [0, 1]\n')
    model.write_bytes(b"first model")
    first = batch.run_batch(path, tmp_path / "out", progress=False)
    assert (first["status"] == "complete").all() and not first["resumed"].any()
    assert (first["param_model_sha256"] == batch.file_sha256(model)).all()
    model.write_bytes(b"retrained model")  # same name, new content
    second = batch.run_batch(path, tmp_path / "out", progress=False)
    assert not second["resumed"].any() and not set(second["run_id"]) & set(first["run_id"])
    model.write_bytes(b"first model")  # the old content again: its runs are there
    third = batch.run_batch(path, tmp_path / "out", progress=False)
    assert third["resumed"].all() and list(third["run_id"]) == list(first["run_id"])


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
@pytest.mark.ray
def test_ray_backend_on_a_local_instance_gives_the_local_tables(tmp_path, monkeypatch):
    import ray  # noqa: F401 - the README's test command installs the ray extra: no skip without it

    # Defined here, not at module level: Ray's workers import driverstyle but not this test file,
    # so the job travels by value with its task.
    def raises_on_seed_1(params, scenario):
        if params["seed"] == 1:
            raise RuntimeError("boom on seed 1")
        return batch._job_generate(params, scenario)

    monkeypatch.setitem(batch.JOBS, "seed1fails", a_job(raises_on_seed_1))
    path = grid(tmp_path, job="seed1fails", seeds="[0, 1]", extra="duration = [2.0, 3.0]")
    local = batch.run_batch(path, tmp_path / "local", workers=2, progress=False)
    ray_runs = batch.run_batch(path, tmp_path / "ray", workers=2, backend="ray", progress=False)
    pd.testing.assert_frame_equal(local[["run_id", "status"]], ray_runs[["run_id", "status"]])
    failed = ray_runs[ray_runs["status"] == "failed"]
    assert len(failed) == 2 and failed["error"].str.contains("boom on seed 1").all() and (failed["attempts"] == 2).all()
    for run_id in local.loc[local["status"] == "complete", "run_id"]:
        a = pd.read_parquet(tmp_path / "local" / "runs" / run_id / "table.parquet")
        b = pd.read_parquet(tmp_path / "ray" / "runs" / run_id / "table.parquet")
        pd.testing.assert_frame_equal(a, b)


@pytest.mark.slow
@pytest.mark.ray
def test_ray_timeout_counts_from_a_runs_start_not_its_submission(tmp_path, monkeypatch):
    """Three 1.5-s runs on one Ray CPU wait in Ray's queue; a 3-s timeout must not kill them,
    and still kills a run that overruns it once started."""
    import ray  # the README's test command installs the ray extra

    def sleepy(params, scenario):  # by value to the Ray worker (see above)
        import time as clock

        import pandas

        clock.sleep(60.0 if params["seed"] == 3 else 1.5)
        return pandas.DataFrame({"driver_id": "d", "episode_id": "e", "t": [0.0, 0.1], "position": [0.0, 2.0], "lane": 1,
                                 "speed": 20.0, "accel": 0.0, "gap": 30.0, "leader_speed": 20.0})

    monkeypatch.setitem(batch.JOBS, "sleepy", a_job(sleepy))
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        # workers=4 submits all four at once; the one CPU runs them one after another.
        summary = batch.run_batch(grid(tmp_path, job="sleepy"), tmp_path / "out", workers=4, timeout=3.0, backend="ray", progress=False)
    finally:
        ray.shutdown()
    by_seed = summary.set_index("param_seed")
    assert list(by_seed.loc[[0, 1, 2], "status"]) == ["complete"] * 3, by_seed[["status", "error"]]
    assert by_seed.loc[3, "status"] == "failed" and "timed out after 3 s" in by_seed.loc[3, "error"]
