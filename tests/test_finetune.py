"""Closed-loop fine-tuning by differentiable leader replay, and identification by replay."""

import numpy as np
import pytest
import torch

from driverstyle.learn.finetune import FinetuneConfig, ReplayBatch, finetune_replay, replay_errors, replay_row_errors, unroll
from driverstyle.generate import generate
from driverstyle.identify import identify
from driverstyle.learn.model import TrainConfig
from driverstyle.learn.train import train
from driverstyle.replay import leader_replay, replay_segments
from driverstyle.types import DriverstyleError

SMALL = dict(epochs=3, shared_sizes=(32, 32), policy_sizes=(16,), style_dim=4, seed=0)


@pytest.fixture(scope="module")
def demos():
    return generate(drivers_per_style=1, episodes=2, duration=10.0, seed=11, progress=False).table


@pytest.fixture(scope="module")
def model(demos):
    return train(demos, config=TrainConfig(**SMALL, history=3), progress=False)


def _own_vectors(model, segments):
    rows = torch.as_tensor(model.driver_rows[[model.driver_index(s.driver_id) for s in segments]])
    return model.net.style_table(rows)


def test_the_torch_rollout_is_sumo_leader_replay(demos, model):
    """Same gaps and speeds as SUMO's leader replay, observation history included."""
    replayed = leader_replay(demos, model=model, progress=False)
    segments = replay_segments(demos)
    batch = ReplayBatch.from_arrays([(s.speed, s.gap, s.leader_speed) for s in segments])
    with torch.no_grad():
        speed, gap = unroll(model, _own_vectors(model, segments), batch)
    for i, seg in enumerate(segments):
        rows = replayed[replayed["segment"] == seg.key]
        assert len(rows) == len(seg.speed) - 1 == int(batch.mask[i].sum())  # every row but the given first
        ok = ~rows["collision"].to_numpy()
        np.testing.assert_allclose(gap[i, 1 : len(seg.speed)].numpy()[ok], rows["gap"].to_numpy()[ok], atol=1e-3)
        np.testing.assert_allclose(speed[i, 1 : len(seg.speed)].numpy()[ok], rows["speed"].to_numpy()[ok], atol=1e-3)


def test_fine_tuning_reduces_the_replay_spacing_error_and_keeps_the_original(demos, model):
    before = replay_errors(model, demos)[0]
    target_before = [p.detach().clone() for p in model.net.target.parameters()]
    table_before = model.net.style_table.weight.detach().clone()
    tuned = finetune_replay(model, demos, config=FinetuneConfig(steps=30, lr=3e-3, seed=0))
    after = replay_errors(tuned, demos)[0]
    own = lambda errors: np.nanmean([errors.loc[k, k[0]] for k in errors.index])  # noqa: E731
    assert own(after) < 0.8 * own(before), (own(before), own(after))
    # The input model is untouched; the tuned one keeps θ_target, its population policy's layers
    # ω_target learn in closed loop too (and drive the table better than before).
    assert torch.equal(model.net.style_table.weight, table_before)
    for p, r in zip(model.net.target.parameters(), target_before):
        assert torch.equal(p, r)
    for p, q in zip(model.net.target.shared.parameters(), tuned.net.target.shared.parameters()):
        assert torch.equal(p, q)
    population = lambda m: float(np.nanmean([ev for ev in _population_errors(m, demos)]))  # noqa: E731
    assert population(tuned) < population(model)
    frozen = finetune_replay(model, demos, config=FinetuneConfig(steps=3, tune_target=False, seed=0))
    for p, q in zip(model.net.target.parameters(), frozen.net.target.parameters()):
        assert torch.equal(p, q)
    # By default only the policy layers move; the style vectors stay as Style BC learned them.
    assert torch.equal(tuned.net.style_table.weight, table_before)
    assert not all(torch.equal(p, q) for p, q in zip(model.net.style.policy.parameters(), tuned.net.style.policy.parameters()))
    # Reproducible from the seed.
    again = finetune_replay(model, demos, config=FinetuneConfig(steps=30, lr=3e-3, seed=0))
    for p, q in zip(again.net.style.parameters(), tuned.net.style.parameters()):
        assert torch.equal(p, q)
    styled = finetune_replay(model, demos, config=FinetuneConfig(steps=5, tune_styles=True, seed=0))
    assert not torch.equal(styled.net.style_table.weight, table_before)


def _population_errors(model, demos):
    """Spacing RMSE (m) of every stretch of ``demos`` under the population (target) policy."""
    segments = replay_segments(demos)
    batch = ReplayBatch.from_arrays([(s.speed, s.gap, s.leader_speed) for s in segments])
    with torch.no_grad():
        speed, gap = unroll(model, None, batch)
    spacing, _ = replay_row_errors(speed, gap, batch)
    return torch.sqrt(spacing.sum(dim=1) / batch.mask.sum(dim=1)).numpy()


def test_replay_errors_cover_every_episode_and_driver(demos, model):
    table = demos.assign(gap=np.where(demos["episode_id"] == demos["episode_id"].iloc[0], np.nan, demos["gap"]))
    spacing, speed = replay_errors(model, table)
    assert spacing.shape == (demos.groupby(["driver_id", "episode_id"]).ngroups, len(model.driver_ids))
    assert list(spacing.columns) == model.driver_ids and speed.shape == spacing.shape
    assert spacing.iloc[0].isna().all()  # no leader: nothing replayed
    assert np.isfinite(spacing.iloc[1:].to_numpy()).all()
    # Reference: each episode under its own driver's vector, the RMSE computed by hand in numpy
    # from one rollout of its stretches (the rollout test above shows it is SUMO's replay).
    segments = replay_segments(table)
    batch = ReplayBatch.from_arrays([(s.speed, s.gap, s.leader_speed) for s in segments])
    with torch.no_grad():
        v, g = (x.numpy() for x in unroll(model, _own_vectors(model, segments), batch))
    mask = batch.mask.numpy()
    for key in spacing.index[1:]:
        mine = [i for i, s in enumerate(segments) if (s.driver_id, s.episode_id) == key]
        for sim, obs, result in ((g, batch.gap.numpy(), spacing), (v, batch.speed.numpy(), speed)):
            se = np.concatenate([((sim[i] - obs[i]) ** 2)[mask[i]] for i in mine])
            assert result.loc[key, key[0]] == pytest.approx(np.sqrt(se.mean()), rel=1e-5), key


def test_identify_by_replay_keeps_the_output_format(demos, model):
    ranks = identify(model, demos, method="replay")
    assert len(ranks) == demos.groupby(["driver_id", "episode_id"]).ngroups
    spacing, _ = replay_errors(model, demos)
    for r in ranks:
        assert set(r) == {"episode_id", "driver_id", "style", "score", "top"}
        # The answer is the driver whose style vector replays the episode with the smallest
        # spacing RMSE, its score that RMSE, the ranking that order.
        (key,) = [k for k in spacing.index if k[1] == r["episode_id"]]
        rmse = spacing.loc[key]
        assert r["top"] == list(rmse.sort_values(kind="stable").index[:5]) and r["driver_id"] == r["top"][0]
        assert r["score"] == pytest.approx(rmse.min(), rel=1e-9)
    with pytest.raises(DriverstyleError, match="unknown identification method"):
        identify(model, demos, method="psychic")


def test_bad_input_is_refused(demos, model):
    with pytest.raises(DriverstyleError, match="fine-tuning configuration"):
        FinetuneConfig(window=-1.0)
    bc = train(demos, algo="bc", config=TrainConfig(**SMALL), progress=False)
    with pytest.raises(DriverstyleError, match="needs a model with style vectors"):
        identify(bc, demos)
    with pytest.raises(DriverstyleError, match="does not know"):
        finetune_replay(model, demos.assign(driver_id="stranger"))


def test_cli_fine_tunes_and_identifies_by_replay(demos, tmp_path, capsys):
    import json

    from driverstyle.cli import main
    from driverstyle.learn.model import load
    from driverstyle.table import write_table

    table, out = tmp_path / "demos.parquet", tmp_path / "m.pt"
    write_table(demos, table)
    small = ["--epochs", "3", "--shared-sizes", "32", "32", "--policy-sizes", "16", "--prior", "none", "--style-dim", "4", "--history", "3", "--quiet"]
    assert main(["train", str(table), "--algo", "gail", "--finetune-replay", "--out", str(out), *small]) == 2
    assert "does not go with --algo gail" in capsys.readouterr().err and not out.exists()
    assert main(["train", str(table), "--finetune-replay", "--finetune-steps", "5", "--out", str(out), *small]) == 0
    assert "fine-tuned by leader replay (5 steps)" in capsys.readouterr().out
    plain = train(demos, config=TrainConfig(**SMALL, history=3), progress=False)
    tuned = load(out)
    assert not all(torch.equal(p, q) for p, q in zip(plain.net.style.policy.parameters(), tuned.net.style.policy.parameters()))
    assert main(["identify", str(out), str(table), "--method", "replay", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == demos.groupby(["driver_id", "episode_id"]).ngroups and all(len(r["top"]) == 3 for r in rows)


@pytest.mark.parametrize("window_rmse", [True, False])
def test_windows_unrolled_in_chunks_give_the_full_batch_step(demos, model, window_rmse):
    """Chunked backpropagation is the same objective: the model moves as with one batch of every window."""
    whole = finetune_replay(model, demos, config=FinetuneConfig(steps=4, lr=3e-3, window_rmse=window_rmse, chunk_windows=1024, seed=0))
    chunked = finetune_replay(model, demos, config=FinetuneConfig(steps=4, lr=3e-3, window_rmse=window_rmse, chunk_windows=3, seed=0))
    moved = False
    for p, q, r in zip(whole.net.parameters(), chunked.net.parameters(), model.net.parameters()):
        torch.testing.assert_close(p, q, atol=1e-5, rtol=1e-4)
        moved |= not torch.equal(p, r)
    assert moved


def test_sampled_windows_are_seeded_and_differ_from_the_full_batch(demos, model):
    sampled = lambda seed: finetune_replay(model, demos, config=FinetuneConfig(steps=4, lr=3e-3, windows_per_step=2, seed=seed))  # noqa: E731
    whole = finetune_replay(model, demos, config=FinetuneConfig(steps=4, lr=3e-3, seed=0))
    a, b = sampled(0), sampled(0)
    assert all(torch.equal(p, q) for p, q in zip(a.net.parameters(), b.net.parameters()))
    assert not all(torch.equal(p, q) for p, q in zip(a.net.parameters(), whole.net.parameters()))
    with pytest.raises(DriverstyleError, match="windows_per_step=0"):
        FinetuneConfig(windows_per_step=0)
