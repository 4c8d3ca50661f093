"""Models applied to drivers they were not trained on: population policy, profile, safety, defaults."""

import json

import numpy as np
import pandas as pd
import pytest

from driverstyle.cli import main
from driverstyle.generate import generate
from driverstyle.learn.finetune import FinetuneConfig
from driverstyle.learn.model import TrainConfig, load, save
from driverstyle.learn.profile import profile
from driverstyle.learn.recipe import REAL_HISTORY, default_config, default_finetune_config, is_real, learn
from driverstyle.learn.train import train
from driverstyle.replay import leader_replay, replay_metrics
from driverstyle.table import write_table
from driverstyle.types import DriverstyleError

SMALL = dict(epochs=3, shared_sizes=(32, 32), policy_sizes=(16,), style_dim=4, seed=0)


@pytest.fixture(scope="module")
def demos():
    return generate(styles=["aggressive", "keep_speed"], drivers_per_style=2, episodes=2, duration=10.0, seed=5, progress=False).table


@pytest.fixture(scope="module")
def known(demos):
    return demos[demos["driver_id"].isin(sorted(demos["driver_id"].unique())[::2])]


@pytest.fixture(scope="module")
def strangers(demos, known):
    return demos[~demos["driver_id"].isin(known["driver_id"].unique())]


def test_a_style_model_drives_unknown_drivers_by_its_population_policy(known, strangers, tmp_path, capsys):
    model = train(known, config=TrainConfig(**SMALL), progress=False)
    assert (model.lookup(strangers["driver_id"].unique()) == -1).all()
    features = np.array([[25.0, 30.0, -1.0, 1.0]], dtype=np.float32)
    np.testing.assert_allclose(model.act(features, -1), model.act(features, None))
    path, table = tmp_path / "m.pt", tmp_path / "new.parquet"
    save(model, path)
    write_table(strangers, table)
    assert main(["evaluate", str(path), str(table), "--json"]) == 0
    out = capsys.readouterr()
    rows = json.loads(out.out)
    assert {r["driver_id"] for r in rows} == set(strangers["driver_id"]) and all(r["population"] for r in rows)
    assert all(np.isfinite(r["spacing_rmse"]) for r in rows) and "population policy" in out.err
    bc = train(known, algo="bc", config=TrainConfig(**SMALL), progress=False)
    save(bc, path)
    assert main(["evaluate", str(path), str(table), "--json"]) == 0
    assert not any(r["population"] for r in json.loads(capsys.readouterr().out))


def test_profile_fits_new_drivers_with_the_network_frozen(known, strangers, tmp_path, capsys):
    model = train(known, config=TrainConfig(**SMALL), progress=False)
    result = profile(model, strangers)
    grown = result.model
    assert result.profiled == sorted(strangers["driver_id"].unique()) and not result.skipped
    assert grown.driver_ids[: len(model.driver_ids)] == model.driver_ids and grown.n_styles == model.n_styles + len(result.profiled)
    np.testing.assert_array_equal(grown.style_vectors[: model.n_styles], model.style_vectors)
    for p, q in zip(model.net.style.policy.parameters(), grown.net.style.policy.parameters()):
        assert (p == q).all()
    # A fitted vector explains its driver's rows better than the population centre it started from.
    errors = grown.episode_errors(strangers)
    for (driver, _), row in errors.iterrows():
        own = row[grown.driver_rows[grown.driver_index(driver)]]
        assert own < row[list(range(model.n_styles))].mean()
    # CLI: writes a loadable model; bad input exits 2 with one line and writes nothing.
    path, table, out = tmp_path / "m.pt", tmp_path / "new.parquet", tmp_path / "grown.pt"
    save(model, path)
    write_table(strangers, table)
    assert main(["profile", str(path), str(table), "--out", str(out), "--quiet"]) == 0
    assert load(out).driver_ids == grown.driver_ids
    capsys.readouterr()
    bc_path = tmp_path / "bc.pt"
    save(train(known, algo="bc", config=TrainConfig(**SMALL), progress=False), bc_path)
    for bad in ([str(bc_path), str(table)], [str(path), str(tmp_path / "free.parquet")]):
        write_table(strangers.assign(gap=np.nan, leader_speed=np.nan), tmp_path / "free.parquet")
        target = tmp_path / "never.pt"
        assert main(["profile", *bad, "--out", str(target), "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and ("Style BC" in err or "leaders" in err) and not target.exists()


def test_the_safety_cap_keeps_a_follower_off_a_braking_leader(known):
    """A leader braking at 4 m/s² to a stop in front of a follower that keeps its speed."""
    t = np.round(np.arange(0, 12.01, 0.1), 9)
    lead = np.maximum(0.0, 25.0 - 4.0 * np.maximum(0.0, t - 2.0))
    table = pd.DataFrame({"driver_id": "d", "episode_id": "e", "t": t, "position": 0.0, "lane": 0, "speed": 25.0,
                          "accel": 0.0, "gap": 25.0 + np.cumsum(np.r_[0.0, (lead[1:] - 25.0) * 0.1]), "leader_speed": lead})
    table["gap"] = table["gap"].clip(lower=0.0)
    table = table[table["gap"] > 0]  # the recorded stretch ends where the record itself would touch
    safe = train(known, algo="bc", config=TrainConfig(**SMALL), progress=False)
    unsafe = train(known, algo="bc", config=TrainConfig(**SMALL, safety=False), progress=False)
    # A policy that never brakes: its mean action is made 0 by a huge output bias.
    for m in (safe, unsafe):
        m.net.act_mean.fill_(3.0)
        m.net.act_std.fill_(1e-6)
    assert replay_metrics(leader_replay(table, model=unsafe, progress=False))["collisions"].iloc[0] == 1
    assert replay_metrics(leader_replay(table, model=safe, progress=False))["collisions"].iloc[0] == 0


def test_real_tables_learn_with_history_and_closed_loop_by_default(known):
    real = known.assign(source="ngsim")
    assert is_real(real) and not is_real(known)
    small = {k: v for k, v in SMALL.items() if k != "style_dim"}
    config = default_config(real, **small)
    # Real drivers: the physics-informed policy (its style vector the 5 IDM log-ratios), history,
    # and the closed loop with θ_style; the given fields win. Simulated tables: the same policy
    # (it keeps a style's gap-speed relation at every speed), no history, the paper's epochs; the
    # paper's network for Eq. 6's discrete styles and when asked for.
    assert (config.prior, config.style_dim, config.history, config.epochs) == ("idm", 5, REAL_HISTORY, SMALL["epochs"])
    assert default_config(real, algo="stylebc", n_styles=2).prior == "none"
    simulated = default_config(known)
    assert (simulated.prior, simulated.style_dim, simulated.history, simulated.epochs) == ("idm", 5, 0, TrainConfig().epochs)
    assert default_config(known, n_styles=3).prior == "none" and default_config(known, prior="none").style_dim == TrainConfig().style_dim
    assert default_finetune_config(real, config).train_shared
    assert not default_finetune_config(known, default_config(known, prior="none")).train_shared
    model = learn(real, config=config, finetune_config=FinetuneConfig(steps=2), progress=False)
    assert model.config.history == REAL_HISTORY and model.finetune_config is not None
    assert learn(known, config=TrainConfig(**SMALL), progress=False).finetune_config is None
    with pytest.raises(DriverstyleError, match="safe_decel"):
        TrainConfig(safe_decel=0.0)
