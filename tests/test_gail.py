"""GAIL and InfoGAIL: PPO's advantages, InfoGAIL's posterior, end-to-end training in SUMO, the CLI."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from torch import nn

from driverstyle.cli import main
from driverstyle.envs import CarFollowingEnv
from driverstyle.generate import generate
from driverstyle.learn.gail import AdversarialConfig, _Learner, train_adversarial
from driverstyle.learn.model import TrainConfig, load
from driverstyle.learn.ppo import PPOConfig, Rollout, advantages
from driverstyle.learn.train import train
from driverstyle.table import write_table
from driverstyle.types import DriverstyleError

TINY = TrainConfig(shared_sizes=(16,), policy_sizes=(16,), epochs=2, seed=0)


@pytest.fixture(scope="module")
def demos():
    return generate(styles=["aggressive", "keep_speed"], drivers_per_style=1, episodes=2, duration=5.0, seed=0, progress=False).table


def test_gae_matches_a_hand_computation():
    # Two episodes: [r=1, r=2] cut by time (bootstrap V=10 after it), [r=3] ended by a collision.
    rollout = Rollout(
        inputs=torch.zeros(3, 1), actions=torch.zeros(3), log_probs=torch.zeros(3),
        values=torch.tensor([1.0, 2.0, 3.0]), next_values=torch.tensor([2.0, 10.0, 0.0]),
        episode_end=torch.tensor([False, True, True]),
    )
    config = PPOConfig(gamma=0.5, gae_lambda=0.5)
    adv, returns = advantages(rollout, torch.tensor([1.0, 2.0, 3.0]), config)
    d1 = 2.0 + 0.5 * 10.0 - 2.0  # the time-cut step bootstraps
    d0 = 1.0 + 0.5 * 2.0 - 1.0
    np.testing.assert_allclose(adv.numpy(), [d0 + 0.25 * d1, d1, 3.0 - 3.0], rtol=1e-6)
    np.testing.assert_allclose(returns.numpy(), adv.numpy() + [1.0, 2.0, 3.0], rtol=1e-6)


class _TwoModes(nn.Module):
    """A constructed policy on [obs, one-hot code]: code 0 brakes, code 1 accelerates (or, with
    ``ignore_code``, both drive alike), in normalised accel units."""

    def __init__(self, n_features: int, *, ignore_code: bool):
        super().__init__()
        self.n_features, self.ignore_code = n_features, ignore_code

    def forward(self, inputs):
        code = inputs[:, self.n_features :].argmax(dim=1).float()
        mean = torch.zeros(len(inputs)) if self.ignore_code else 1.5 * code - 0.75
        return mean, torch.full((len(inputs),), -2.0)


@pytest.mark.parametrize("ignore_code", [False, True])
def test_infogail_posterior_recovers_the_code_of_a_two_mode_policy(demos, ignore_code):
    adv = AdversarialConfig(n_codes=2, rollout_steps=400, disc_epochs=5, disc_lr=3e-3, seed=3)
    env = CarFollowingEnv(duration=5.0)
    try:
        bc = train(demos, algo="bc", config=TINY, progress=False)
        with torch.random.fork_rng():
            torch.manual_seed(0)
            learner = _Learner(bc=bc, table=demos, algo="infogail", config=TINY, adv=adv, n_codes=2, env=env)
        learner.actor = _TwoModes(learner.n_features, ignore_code=ignore_code)
        for iteration in range(4):  # Q learns from rollouts of real SUMO episodes
            _, extra = learner.collect(adv.rollout_steps, adv.seed if iteration == 0 else None)
            learner.update_discriminator(learner._disc_inputs(extra["obs_raw"], extra["accel"]), extra["codes"])
        _, fresh = learner.collect(adv.rollout_steps, None)  # episodes Q has not seen
        _, stats = learner.rewards(learner._disc_inputs(fresh["obs_raw"], fresh["accel"]), fresh["codes"])
    finally:
        env.close()
    assert len(set(fresh["codes"].tolist())) == 2
    if ignore_code:
        assert stats["posterior_acc"] < 0.75  # nothing to recover: about chance
    else:
        assert stats["posterior_acc"] > 0.95


@pytest.mark.parametrize("algo", ["gail", "infogail"])
def test_a_few_hundred_steps_end_to_end_give_a_model_that_drives(demos, tmp_path, algo):
    adv = AdversarialConfig(env_steps=300, rollout_steps=150, n_codes=2, critic_warmup=1, seed=0)
    with CarFollowingEnv(duration=5.0) as env:
        result = train_adversarial(demos, algo=algo, env=env, config=TINY, adversarial=adv, progress=False)
    # Whole episodes of 50 steps (fewer after a collision) until each rollout has its 150.
    assert 300 <= result.env_steps < 350 and len(result.log) == 2
    bc = train(demos, algo="bc", config=TINY, progress=False)
    policy = result.model.net.target if algo == "gail" else result.model.net.style
    moved = [not torch.equal(a, b) for a, b in zip(policy.shared.parameters(), bc.net.target.shared.parameters())]
    assert any(moved)  # PPO updated the BC start after the critic's warm-up
    # The same model format: saved, loaded, driven by the same code as Style BC.
    from driverstyle.drive import drive
    from driverstyle.learn.model import save

    save(result.model, tmp_path / "m.pt")
    model = load(tmp_path / "m.pt")
    assert model.algo == algo and model.uses_styles == (algo == "infogail")
    if algo == "infogail":
        assert model.n_styles == 2 and set(model.driver_rows) <= {0, 1}
        np.testing.assert_array_equal(model.style_vectors, np.eye(2, dtype=np.float32))
        from driverstyle.identify import identify

        for method in ("nll", "replay"):  # InfoGAIL's codes identify as Style BC's vectors do
            ranks = identify(model, demos, method=method)
            assert len(ranks) == 4 and all(r["driver_id"] in model.driver_ids and len(r["top"]) == 2 for r in ranks)
    rollouts = drive(model, all_drivers=True, episodes=1, duration=3.0, seed=1, progress=False)
    assert rollouts.table["driver_id"].nunique() == 2 and np.isfinite(rollouts.table["accel"].dropna()).all()


def test_the_trainer_learns_in_the_environment_the_caller_gives(demos):
    # A wrapped environment of 3-s episodes: the trainer steps it through the wrapper (which
    # counts), reads what it needs from env.unwrapped, and leaves it open for its owner.
    from gymnasium.wrappers import RecordEpisodeStatistics

    adv = AdversarialConfig(env_steps=200, rollout_steps=100, critic_warmup=0, seed=4)
    with RecordEpisodeStatistics(CarFollowingEnv(duration=3.0)) as env:
        result = train_adversarial(demos, algo="gail", env=env, config=TINY, adversarial=adv, progress=False)
        lengths = list(env.length_queue)
        assert env.episode_count == int(result.log["episodes"].sum()) >= 200 // 30
        assert sum(lengths) == result.env_steps and max(lengths) <= 30  # 3 s of 0.1-s steps
        obs, _ = env.reset(seed=0)  # still the caller's to use
        assert np.isfinite(obs).all()


def test_same_seed_same_gail_model(demos):
    adv = AdversarialConfig(env_steps=200, rollout_steps=100, critic_warmup=0, seed=4)
    with CarFollowingEnv(duration=5.0) as env:
        a, b = (train_adversarial(demos, algo="gail", env=env, config=TINY, adversarial=adv, progress=False) for _ in range(2))
    for x, y in zip(a.model.net.parameters(), b.model.net.parameters()):
        torch.testing.assert_close(x, y, rtol=0, atol=0)


def test_bad_settings_raise_typed_errors(demos):
    with CarFollowingEnv(duration=5.0) as env:
        with pytest.raises(DriverstyleError, match="history 0"):
            train_adversarial(demos, algo="gail", env=env, config=TrainConfig(history=2), progress=False)
        with pytest.raises(DriverstyleError, match="choose one of: gail, infogail"):
            train_adversarial(demos, algo="ppo", env=env, progress=False)
        with pytest.raises(DriverstyleError, match="table steps 0.2 s but scenario car_following steps 0.1 s"):
            coarse = demos[(demos["t"] * 10).round().astype(int) % 2 == 0]
            train_adversarial(coarse, algo="gail", env=env, config=TINY, progress=False)
    with pytest.raises(DriverstyleError, match="env_steps=0"):
        AdversarialConfig(env_steps=0)
    with pytest.raises(DriverstyleError, match="train_adversarial"):
        train(demos, algo="gail")


def test_cli_trains_infogail_and_rejects_an_unknown_algo(demos, tmp_path, capsys):
    table = tmp_path / "demos.parquet"
    write_table(demos, table)
    out = tmp_path / "m.pt"
    assert main(["train", str(table), "--algo", "gail", "--styles", "2", "--out", str(out), "--quiet"]) == 2
    assert "not gail" in capsys.readouterr().err and not out.exists()
    with pytest.raises(SystemExit) as exit_info:
        main(["train", str(table), "--algo", "gial", "--out", str(out)])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and len(err.strip().splitlines()) == 1
    assert "'stylebc', 'bc', 'gail', 'infogail'" in err and not out.exists()
    for wrong, message in ((["--algo", "bc", "--env-steps", "5000"], "learns from the table alone"),
                           (["--algo", "gail", "--finetune-replay"], "does not go with --algo gail")):
        assert main(["train", str(table), *wrong, "--out", str(out), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1 and not out.exists()
    with pytest.raises(SystemExit) as exit_info:  # a budget that leaves no PPO update: refused as the flag is read
        main(["train", str(table), "--algo", "gail", "--env-steps", "1500", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "argument --env-steps: must be a whole number ≥ 2001, got '1500'" in err and not out.exists()
    args = ["train", str(table), "--algo", "infogail", "--env-steps", "2200", "--epochs", "2", "--shared-sizes", "16",
            "--policy-sizes", "16", "--out", str(out), "--quiet"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    # Codes default to the table's two styles; whole episodes (shorter after a collision) past the budget.
    steps = re.search(r"infogail, 2 drivers, 2 latent codes, (\d+) environment steps", printed)
    assert steps and 2200 <= int(steps.group(1)) < 2400
    assert load(out).n_styles == 2
