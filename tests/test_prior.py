"""The physics-informed policy (prior "idm"): IDM plus a bounded learned residual."""

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from driverstyle.generate import generate
from driverstyle.idm import idm_accel
from driverstyle.learn.model import IDM_PRIOR_INIT, MeanPolicy, TrainConfig, idm_prior_accel, load, save
from driverstyle.learn.observation import features_from_table
from driverstyle.learn.train import train
from driverstyle.types import DriverstyleError

SMALL = dict(epochs=2, shared_sizes=(32, 32), policy_sizes=(16,), seed=0, prior="idm", style_dim=5, history=2, shrink_rows=50)


@pytest.fixture(scope="module")
def table():
    return generate(styles=["aggressive", "conservative"], drivers_per_style=2, episodes=1, duration=10.0, seed=3, progress=False).table


@pytest.fixture(scope="module")
def model(table):
    return train(table, config=TrainConfig(**SMALL), progress=False)


def test_prior_is_the_idm_of_the_project():
    """The prior's formula is the IDM of driverstyle.idm (the same s* clipped at zero), in numpy and torch."""
    v0, tau, s0, a, b = IDM_PRIOR_INIT
    speed, gap, leader = np.array([0.0, 10.0, 25.0, 30.0]), np.array([5.0, 20.0, 15.0, 200.0]), np.array([2.0, 8.0, 20.0, 30.0])
    log_params = np.log(np.array(IDM_PRIOR_INIT))
    ours = idm_prior_accel(speed, gap, leader - speed, log_params, max_decel=9.0)
    reference = np.maximum(-9.0, idm_accel(speed, gap, leader, accel=a, decel=b, tau=tau, min_gap=s0, desired_speed=v0, delta=4.0))
    np.testing.assert_allclose(ours, reference, rtol=1e-6)
    torch_ours = idm_prior_accel(*(torch.as_tensor(x) for x in (speed, gap, leader - speed, log_params)), max_decel=9.0)
    np.testing.assert_allclose(torch_ours.numpy(), ours, rtol=1e-6)


def test_a_style_vector_is_the_drivers_idm_and_the_residual_is_bounded(model, table):
    prior = model.net.style.prior
    assert model.style_vectors.shape[1] == 5 and prior is not None
    zero = prior.driver_log_params(torch.zeros(1, 5))
    assert torch.equal(zero[0], prior.log_params)  # c = 0: the population's IDM
    far = prior.driver_log_params(torch.full((1, 5), 50.0))
    assert torch.all(far - prior.log_params <= model.config.prior_bound + 1e-6)
    # However wild ω's output, the policy stays within residual_bound of its IDM.
    obs = torch.as_tensor(features_from_table(table, history=model.config.history)[:64])
    x = model.net.normalise_obs(obs)
    with torch.no_grad():
        for layer in model.net.target.policy:
            if isinstance(layer, torch.nn.Linear):
                layer.bias.add_(100.0)
        try:
            mean, _ = model.net.target(x)
        finally:
            for layer in model.net.target.policy:
                if isinstance(layer, torch.nn.Linear):
                    layer.bias.sub_(100.0)
        accel = mean * model.net.act_std + model.net.act_mean
        idm = idm_prior_accel(obs[:, 0], obs[:, 1], obs[:, 2], model.net.target.prior.log_params, max_decel=9.0)
    assert torch.all((accel - idm).abs() <= model.config.residual_bound + 1e-4)
    assert (accel - idm).abs().max() > 0.5 * model.config.residual_bound  # the bias did push it


def test_numpy_policy_and_model_file_agree_with_the_prior(model, table, tmp_path):
    features = features_from_table(table, history=model.config.history)[:40]
    index = np.arange(40) % len(model.driver_ids)
    index[::5] = -1  # some drivers unknown: the population policy
    expected = model.act(features, index)
    assert 0 < model.driver_weights.min() < 1  # shrunk drivers: the two policies blended
    np.testing.assert_allclose(MeanPolicy(model, index)(features), expected, atol=1e-4)
    np.testing.assert_allclose(MeanPolicy(model)(features, index), expected, atol=1e-4)  # the index per call, as simulate gives it
    save(model, tmp_path / "m.pt")
    np.testing.assert_allclose(load(tmp_path / "m.pt").act(features, index), expected, atol=1e-6)


def test_prior_settings_are_checked():
    with pytest.raises(DriverstyleError, match="style_dim=4 with prior 'idm'"):
        TrainConfig(prior="idm", style_dim=4)
    with pytest.raises(DriverstyleError, match="prior='gipps'"):
        TrainConfig(prior="gipps")
    with pytest.raises(DriverstyleError, match="residual_bound"):
        TrainConfig(prior="idm", style_dim=5, residual_bound=0.0)


def test_closed_loop_of_the_prior_starts_each_driver_from_the_tuned_population(model, table):
    """With the idm prior the population policy is tuned first and the style policy starts from
    it with every c = 0 (the population); with steps 0 that start is what comes out."""
    from driverstyle.learn.finetune import FinetuneConfig, finetune_replay

    tuned = finetune_replay(model, table, config=FinetuneConfig(steps=0, train_shared=True))
    for name, value in tuned.net.target.state_dict().items():
        assert torch.equal(tuned.net.style.state_dict()[name], value), name
    assert not tuned.net.style_table.weight.any()
    kept = finetune_replay(model, table, config=FinetuneConfig(steps=0, style_from_target=False))
    assert torch.equal(kept.net.style_table.weight, model.net.style_table.weight)
    # A few steps: the drivers' IDM parameters move away from the population's, in closed loop.
    moved = finetune_replay(model, table, config=FinetuneConfig(steps=3, train_shared=True, style_lr=0.05))
    assert moved.net.style_table.weight.abs().max() > 0


def test_the_prior_denormalises_with_the_networks_own_statistics(model, table):
    """One copy of the normalisation: the prior reads the network's, so a change made to them
    (here in place, as any code editing ``obs_mean`` … ``act_std`` would) reaches the prior too.
    Its acceleration, back in m/s², stays the IDM of the raw observation."""
    net = copy.deepcopy(model.net)
    obs = torch.as_tensor(features_from_table(table, history=model.config.history)[:64])
    with torch.no_grad():
        net.obs_mean[:3] += torch.tensor([1.0, 5.0, 0.5], dtype=net.obs_mean.dtype)
        net.obs_std[:3] *= 1.3
        net.act_mean += 0.2
        net.act_std *= 1.1
        for policy in (net.target, net.style):
            accel = policy.prior(net.normalise_obs(obs), None) * net.act_std + net.act_mean
            idm = idm_prior_accel(obs[:, 0], obs[:, 1], obs[:, 2], policy.prior.log_params, max_decel=model.config.max_decel)
            np.testing.assert_allclose(accel.numpy(), idm.numpy(), rtol=1e-5, atol=1e-5)
    # ... and the model file keeps it once: no second copy among the policies' weights.
    assert not [k for k in (*net.target.state_dict(), *net.style.state_dict()) if k.endswith(("_mean", "_std"))]


def test_a_model_file_written_while_the_prior_kept_its_own_copy_still_loads():
    """``tests/data/model_prior_normalisation_copy.pt`` was saved by driverstyle 5d1b9b2, whose
    prior held its own copy of the normalisation; it loads (weights_only) and acts as it did then."""
    data = Path(__file__).parent / "data"
    expected = json.loads((data / "model_prior_normalisation_copy.json").read_text())
    old = load(data / "model_prior_normalisation_copy.pt")
    assert old.config.prior == "idm"
    got = old.act(np.array(expected["features"]), np.array(expected["driver_index"]))
    np.testing.assert_allclose(got, expected["accel"], atol=1e-6)
    np.testing.assert_allclose(MeanPolicy(old)(np.array(expected["features"]), np.array(expected["driver_index"])), expected["accel"], atol=1e-4)


def test_the_default_policy_keeps_each_styles_gap_order_at_speeds_never_demonstrated(table):
    """Simulated styles train with the idm prior by default (recipe.default_config), and the
    styles' equilibrium gaps keep their order behind a leader at 10 m/s, half the slowest speed of
    the demonstrations (aggressive T 0.6 s, conservative 1.5 s); the paper's network is asked
    for by name."""
    from driverstyle.learn.recipe import default_config, learn

    assert default_config(table).prior == "idm" and default_config(table, prior="none").prior == "none"
    model = learn(table, config=default_config(table, epochs=10, shared_sizes=(32, 32), policy_sizes=(16,)), progress=False)
    assert model.config.prior == "idm"
    gaps = np.linspace(2.0, 80.0, 400)
    speed = 10.0
    obs = np.stack([np.full_like(gaps, speed), gaps, np.zeros_like(gaps), np.ones_like(gaps)], axis=1)
    equilibrium = {}
    for style in ("aggressive", "conservative"):
        drivers = sorted(d for d, s in model.driver_styles.items() if s == style)
        index = model.lookup(drivers)
        # the gap at which each driver stops braking behind an equally fast leader
        found = [gaps[np.argmax(model.act(obs, np.full(len(gaps), i)) >= 0.0)] for i in index]
        equilibrium[style] = float(np.median(found))
    assert equilibrium["aggressive"] < 0.9 * equilibrium["conservative"], equilibrium
    # ... near each style's own IDM equilibrium gap at that speed, (s0 + vT) / √(1 − (v/v0)^δ): the
    # paper's network, trained alike, stops braking at 49 and 75 m (against 8 and 19 m)
    from driverstyle.styles import BUILTIN_STYLES

    for style, gap in equilibrium.items():
        p = BUILTIN_STYLES[style].prototype
        expected = (p.min_gap + speed * p.tau) / np.sqrt(1.0 - (speed / p.desired_speed) ** p.delta)
        assert expected / 2 < gap < 2 * expected, (style, gap, expected)
