"""train → drive → evaluate through the command line, at tiny sizes, and their bad inputs."""

import json

import numpy as np
import pandas as pd
import pytest

from driverstyle.cli import main


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    folder = tmp_path_factory.mktemp("stylebc")
    demos = folder / "demos.parquet"
    assert main(["generate", "--drivers-per-style", "1", "--episodes", "2", "--duration", "6", "--out", str(demos), "--quiet"]) == 0
    model = folder / "model.pt"
    assert main(["train", str(demos), "--out", str(model), "--epochs", "3", "--quiet"]) == 0
    return folder, demos, model


def test_drive_all_drivers_writes_rollouts_with_their_labels(trained, capsys):
    folder, _, model = trained
    out = folder / "rollouts.parquet"
    assert main(["drive", str(model), "--all", "--episodes", "1", "--duration", "3", "--out", str(out), "--quiet"]) == 0
    rollouts = pd.read_parquet(out)
    assert sorted(rollouts["driver_id"].unique()) == ["aggressive_00", "conservative_00", "keep_speed_00"]
    assert set(rollouts["style"]) == {"aggressive", "conservative", "keep_speed"}
    assert (rollouts["source"] == "sumo").all()
    v, a = rollouts["speed"].to_numpy(), rollouts["accel"].to_numpy()
    same = rollouts["episode_id"].to_numpy()[1:] == rollouts["episode_id"].to_numpy()[:-1]
    assert abs((v[1:] - (v[:-1] + a[:-1] * 0.1).clip(0))[same]).max() < 1e-6


def test_drive_controls_several_vehicles_of_one_simulation(trained):
    folder, _, model = trained
    out = folder / "many.parquet"
    assert main(["drive", str(model), "--driver", "aggressive_00", "--episodes", "1", "--duration", "2",
                 "--controlled", "5", "--out", str(out), "--quiet"]) == 0
    assert pd.read_parquet(out)["episode_id"].nunique() == 5


def test_evaluate_json(trained, capsys):
    _, demos, model = trained
    capsys.readouterr()
    assert main(["evaluate", str(model), str(demos), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["driver_id"] for r in rows] == ["aggressive_00", "conservative_00", "keep_speed_00"]
    assert all(r["episodes"] == 2 for r in rows)
    # References computed here by hand: open loop, the model's mean action on each driver's own
    # rows against the recorded accel; closed loop, each driver's demonstrations replayed in SUMO
    # behind their recorded leaders, the RMSE over the replayed rows.
    from driverstyle.learn.model import load
    from driverstyle.replay import leader_replay

    m, table = load(model), pd.read_parquet(demos)
    replayed = leader_replay(table, model=m, progress=False)
    for r in rows:
        own = table[table["driver_id"] == r["driver_id"]]
        err = m.act_rows(own, r["driver_id"]) - own["accel"].to_numpy()
        assert r["accel_rmse"] == pytest.approx(np.sqrt(np.nanmean(err**2)), rel=1e-6)
        rep = replayed[replayed["driver_id"] == r["driver_id"]]
        se = (rep["gap"] - rep["obs_gap"]).to_numpy() ** 2
        assert r["spacing_rmse"] == pytest.approx(np.sqrt(se.mean()), rel=1e-9)
        assert r["spacing_nrmse"] == pytest.approx(np.sqrt(se.sum() / (rep["obs_gap"] ** 2).sum()), rel=1e-9)
        assert r["collisions"] == rep.groupby("segment")["collision"].any().sum()


def test_bad_inputs_exit_2_with_one_line(trained, capsys, tmp_path):
    folder, demos, model = trained
    capsys.readouterr()
    assert main(["drive", str(model), "--style", "nobody", "--out", str(tmp_path / "r.parquet")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'nobody'" in err and "aggressive" in err
    foreign = tmp_path / "foreign.pt"
    foreign.write_bytes(b"\x80\x04 not a model")
    assert main(["evaluate", str(foreign), str(demos)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(foreign) in err
    bad = tmp_path / "bad.parquet"
    pd.read_parquet(demos).drop(columns="leader_speed").to_parquet(bad)
    assert main(["train", str(bad), "--out", str(tmp_path / "m.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert "leader_speed" in err and len(err.splitlines()) == 1
    assert list(tmp_path.glob("*.pt")) == [foreign] and not (tmp_path / "r.parquet").exists()


def test_identify_json(trained, capsys):
    _, demos, model = trained
    capsys.readouterr()
    assert main(["identify", str(model), str(demos), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == 6  # 3 drivers × 2 episodes
    # Each answer is the driver whose style vector gives the episode's recorded accelerations the
    # lowest NLL, the ranking that order (a 3-epoch model need not find the true driver: that is
    # tests/test_learn.py's identification test).
    from driverstyle.learn.model import load

    m = load(model)
    errors = m.episode_errors(pd.read_parquet(demos))
    for r in rows:
        (key,) = [k for k in errors.index if k[1] == r["episode_id"]]
        nll = {d: errors.loc[key, m.driver_rows[m.driver_index(d)]] for d in m.driver_ids}
        assert r["top"] == sorted(nll, key=nll.get) and r["driver_id"] == r["top"][0]
        assert r["score"] == pytest.approx(nll[r["driver_id"]], rel=1e-6)
        assert r["style"] == r["driver_id"].rsplit("_", 1)[0]


def test_crosscheck_writes_both_simulators_figures(trained, capsys):
    folder, _, model = trained
    out = folder / "cc"
    assert main(["crosscheck", str(model), "--driver", "conservative_00", "--episodes", "1", "--duration", "3",
                 "--out", str(out), "--quiet"]) == 0
    (row,) = json.loads((out / "crosscheck.json").read_text())
    assert row["driver_id"] == "conservative_00" and row["style"] == "conservative"
    for sim in ("sumo", "highway_env"):
        assert {"group", "episodes", "avg_speed", "mean_gap", "total_distance", "collisions"} <= set(row[sim])
    # Same policy, same leader, same integration: the two followers agree to well under a metre.
    assert row["replay_gap_rmse"] < 0.5 and row["expert_replay_gap_rmse"] < 0.5
    assert abs(row["sumo"]["avg_speed"] / row["highway_env"]["avg_speed"] - 1) < 0.03
    capsys.readouterr()
    # A driver the model does not know is crosschecked as its population policy drives (no expert).
    assert main(["crosscheck", str(model), "--driver", "nobody", "--episodes", "1", "--duration", "3", "--out", str(folder / "cc2"), "--quiet"]) == 0
    (row,) = json.loads((folder / "cc2" / "crosscheck.json").read_text())
    assert row["driver_id"] == "nobody" and row["expert_replay_gap_rmse"] is None and row["replay_gap_rmse"] < 0.5


def test_same_seed_same_model_bitwise_and_same_rollouts(trained, tmp_path):
    import torch

    folder, demos, model = trained
    again = tmp_path / "again.pt"
    assert main(["train", str(demos), "--out", str(again), "--epochs", "3", "--quiet"]) == 0
    a = torch.load(model, weights_only=True)
    b = torch.load(again, weights_only=True)

    def tensors(payload, prefix=""):
        for key, value in sorted(payload.items()):
            if isinstance(value, dict):
                yield from tensors(value, f"{prefix}{key}.")
            elif isinstance(value, torch.Tensor):
                yield f"{prefix}{key}", value

    ta, tb = dict(tensors(a)), dict(tensors(b))
    assert ta.keys() == tb.keys() and len(ta) > 5
    assert all(torch.equal(ta[k], tb[k]) for k in ta)
    other = tmp_path / "other.pt"
    assert main(["train", str(demos), "--out", str(other), "--epochs", "3", "--seed", "1", "--quiet"]) == 0
    tc = dict(tensors(torch.load(other, weights_only=True)))
    assert not all(torch.equal(ta[k], tc[k]) for k in ta)

    runs = []
    for name in ("r1.parquet", "r2.parquet"):
        assert main(["drive", str(model), "--all", "--episodes", "1", "--duration", "3", "--seed", "4",
                     "--out", str(tmp_path / name), "--quiet"]) == 0
        runs.append(pd.read_parquet(tmp_path / name))
    pd.testing.assert_frame_equal(runs[0], runs[1])


def test_a_model_whose_dt_cannot_be_matched_is_refused(trained, capsys, tmp_path):
    _, demos, _ = trained
    coarse = pd.read_parquet(demos)
    coarse = coarse[(coarse["t"] * 10).round().astype(int) % 2 == 0]  # every other row: dt 0.2 s
    table = tmp_path / "coarse.parquet"
    coarse.to_parquet(table)
    model = tmp_path / "coarse.pt"
    assert main(["train", str(table), "--out", str(model), "--epochs", "2", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["crosscheck", str(model), "--out", str(tmp_path / "cc")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "0.2" in err[0] and "0.1" in err[0]
    assert main(["drive", str(model), "--all", "--out", str(tmp_path / "r.parquet")]) == 2


def test_drive_gives_every_controlled_vehicle_of_every_simulation_its_own_episode(trained):
    # Three drivers, five vehicles per simulation: the drivers cycle, so each drives background
    # vehicles in the other drivers' simulations too, and none of those episodes may merge.
    folder, _, model = trained
    out = folder / "all_many.parquet"
    assert main(["drive", str(model), "--all", "--episodes", "1", "--duration", "2",
                 "--controlled", "5", "--out", str(out), "--quiet"]) == 0
    rollouts = pd.read_parquet(out)
    assert rollouts["episode_id"].nunique() == 3 * 5
    assert (rollouts.groupby("episode_id")["t"].apply(lambda t: t.is_unique)).all()
