"""The lane-change head (issue 20 §2): a keep/left/right head beside the accel head, learned by
Style BC, BC and the physics-informed policy on a real ``lane_changing`` recording, in the model
file, and refused on a table without the neighbour columns."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from driverstyle.learn.config import IDM_PRIOR_INIT, LANE_STYLE_DIM
from driverstyle.learn.model import TrainConfig, load, save
from driverstyle.learn.observation import (
    LANE_CLASSES, LANE_INCENTIVE_NAMES, LANE_INPUT_COLUMNS, features_from_arrays, features_from_table, has_lane_changes,
    lane_features_from_arrays, lane_features_from_table,
)
from driverstyle.learn.recipe import default_config
from driverstyle.learn.train import train
from driverstyle.types import DriverstyleError, TableError

DATA = Path(__file__).parent / "data"
SMALL = dict(shared_sizes=(32,), policy_sizes=(16,), epochs=40, batch_size=128, seed=0)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """One aggressive and one keep_speed driver, 2 × 30 s each, of generate --scenario lane_changing (SUMO)."""
    from driverstyle.generate import generate

    table = generate(scenario="lane_changing", styles=["aggressive", "keep_speed"], drivers_per_style=1, episodes=2,
                     duration=30.0, seed=0, progress=False).table
    assert has_lane_changes(table), "the recording must hold lane changes for these tests to mean anything"
    return table


@pytest.fixture(scope="module")
def stylebc(recording):
    return train(recording, config=TrainConfig(**SMALL), progress=False)


def _inputs(table):
    return features_from_table(table), lane_features_from_table(table)


def test_lane_features_read_absent_neighbours_as_200_m_and_keep_alongside_negative():
    raw = np.full((2, len(LANE_INPUT_COLUMNS)), np.nan)
    raw[:, -2:] = [[1, 0], [0, 1]]
    raw[1, 0:2] = [-1.5, 2.0]  # left leader alongside
    out = lane_features_from_arrays(raw)
    assert out[0, 0] == 200.0 and out[0, 1] == 0.0 and out[1, 0] == -1.5 and out[1, 1] == 2.0
    assert list(out[:, -2]) == [1.0, 0.0] and list(out[:, -1]) == [0.0, 1.0]


def test_stylebc_learns_the_head_and_the_style_vector_carries_the_rate(recording, stylebc):
    assert stylebc.has_lane_head
    features, lanes = _inputs(recording)
    index = stylebc.lookup(recording["driver_id"])
    probs = stylebc.lane_change_probs(features, lanes, index)
    assert probs.shape == (len(recording), 3) and np.allclose(probs.sum(axis=1), 1.0)
    # A side with no lane is never chosen.
    assert (probs[~recording["left_lane_exists"].to_numpy(), 1] == 0).all()
    assert (probs[~recording["right_lane_exists"].to_numpy(), 2] == 0).all()
    # The same rows, as each driver: the aggressive driver's vector changes lanes more often
    # than the keep_speed driver's, who never did.
    as_driver = {d: (1 - stylebc.lane_change_probs(features, lanes, stylebc.driver_index(d))[:, 0]).mean() for d in stylebc.driver_ids}
    aggressive = next(d for d in as_driver if d.startswith("aggressive"))
    keep = next(d for d in as_driver if d.startswith("keep_speed"))
    assert as_driver[aggressive] > 2 * as_driver[keep]
    # Eq. 6's criterion is the joint likelihood: it reads the lane-change columns too.
    errors = stylebc.episode_errors(recording)
    assert errors.shape == (4, 2) and np.isfinite(errors.to_numpy()).all()
    with pytest.raises(TableError, match="left_leader_gap"):
        stylebc.episode_errors(recording.drop(columns="left_leader_gap"))


def test_the_head_offers_only_changes_the_safety_rule_passes(recording, stylebc):
    """TrainConfig.lane_safety: the head learns and draws among the sides MOBIL's safety criterion
    leaves open (the rule every adapter applies after it), so none of its probability is spent on
    changes the rule would drop; off, it offers them. safe_lane_sides is that rule on the head's
    inputs: it keeps exactly the requests safe_lane_requests keeps on the table's own columns."""
    from driverstyle.learn.networks import labels_under_rule
    from driverstyle.learn.observation import safe_lane_sides
    from driverstyle.lane_safety import safe_lane_requests

    features, lanes = _inputs(recording)
    safe = safe_lane_sides(lanes, features[:, 0])
    columns = {c: recording[c].to_numpy(dtype=float) for c in LANE_INPUT_COLUMNS}
    for k, sign in ((0, 1), (1, -1)):
        asked = np.full(len(recording), sign)
        np.testing.assert_array_equal(safe_lane_requests(asked, columns, recording["speed"].to_numpy()) != 0, safe[:, k])
    assert 0.05 < safe[lanes[:, -2] > 0.5, 0].mean() < 0.95, "the recording must hold safe and unsafe moments on the left"
    index = stylebc.lookup(recording["driver_id"])
    assert stylebc.config.lane_safety
    probs = stylebc.lane_change_probs(features, lanes, index)
    assert (probs[~safe[:, 0], 1] == 0).all() and (probs[~safe[:, 1], 2] == 0).all()
    assert (probs[safe[:, 0], 1] > 0).all()
    off = train(recording, config=TrainConfig(**SMALL, lane_safety=False), progress=False)
    assert (off.lane_change_probs(features, lanes, index)[~safe[:, 0], 1] > 0).any()
    # A recorded change the rule refuses reads as keep in training: no controller under the rule can make it.
    labels = np.array([1, 2, 1, 0])
    rule = np.array([[True, False], [True, False], [False, True], [False, False]])
    assert labels_under_rule(labels, rule).tolist() == [1, 0, 0, 0] and labels_under_rule(labels, None) is labels


def test_the_head_rests_after_a_lane_change(recording, stylebc):
    """TrainConfig.lane_rest: after a change a driver starts no other for lane_rest s. The time
    since the last change is read from the table in training (its shortest interval is the
    default) and counted per vehicle by the controllers; within it the head offers no change."""
    from driverstyle.drive import drive
    from driverstyle.learn.observation import DEFAULT_LANE_REST, shortest_lane_change_interval, since_lane_change

    hand = pd.DataFrame({"driver_id": "d", "episode_id": ["a"] * 6 + ["b"] * 3, "t": [0, 1, 2, 3, 4, 5, 0, 1, 2],
                         "lane_change": [0, 1, 0, 0, -1, 0, 0, 1, 0]})
    since = since_lane_change(hand)
    assert since[:6].tolist() == [np.inf, np.inf, 1, 2, 3, 1] and since[6:].tolist() == [np.inf, np.inf, 1]
    assert shortest_lane_change_interval(hand) == 3 and shortest_lane_change_interval(hand.iloc[6:]) is None
    expected = shortest_lane_change_interval(recording)
    assert stylebc.config.lane_rest == (DEFAULT_LANE_REST if expected is None else expected)

    features, lanes = _inputs(recording)
    index = stylebc.lookup(recording["driver_id"])
    free = stylebc.lane_change_probs(features, lanes, index)
    np.testing.assert_array_equal(stylebc.lane_change_probs(features, lanes, index, since_change=np.full(len(lanes), np.inf)), free)
    resting = stylebc.lane_change_probs(features, lanes, index, since_change=np.full(len(lanes), 0.5 * stylebc.config.lane_rest))
    assert (free[:, 1:] > 0).any() and (resting[:, 1:] == 0).all() and np.allclose(resting[:, 0], 1.0)

    # In closed loop: drive counts each vehicle's time since its last change (the same seeds: the same draws).
    # The head without the mobil prior, which turns straight back without a rest (the prior's
    # incentive to turn back is negative: it rarely does).
    mlp = train(recording, config=TrainConfig(**SMALL, lane_prior="none"), progress=False)
    aggressive = next(d for d in mlp.driver_ids if d.startswith("aggressive"))
    intervals = {}
    for rest in (0.0, 5.0):
        model = replace(mlp, config=replace(mlp.config, lane_rest=rest))
        result = drive(model, driver=aggressive, scenario="lane_changing", episodes=3, duration=40.0, seed=1000, progress=False)
        table = result.table
        gaps = since_lane_change(table)[table["lane_change"].fillna(0).to_numpy() != 0]
        intervals[rest] = gaps[np.isfinite(gaps)]
        # The controllers' expected requests: the count's mean (a Poisson-like count within a few
        # standard deviations of it), per ego driver.
        (expected,) = result.expected_lane_changes.values()
        assert list(result.expected_lane_changes) == [aggressive] and expected > 0
        assert abs(int((table["lane_change"].fillna(0) != 0).sum()) - expected) <= 4 * np.sqrt(expected) + 2
    assert (intervals[0.0] < 5.0).any(), "without a rest the driver must change twice within 5 s for this test to mean anything"
    assert not (intervals[5.0] < 5.0).any()


def test_decisions_due_once_per_interval_with_the_per_step_probabilities_scaled_by_hand():
    """TrainConfig.lane_decision_interval: a vehicle decides where interval s have passed since
    its last decision (none yet: due), with the per-step change probabilities × interval / dt,
    their sum capped at 1 (the per-step table of a driver who decides once per interval)."""
    from driverstyle.learn.observation import decision_due, per_decision_probs

    since = np.array([np.inf, 0.5, 1.0 - 1e-9, 1.0, 1.4])
    assert decision_due(since, 1.0).tolist() == [True, False, True, True, True]
    assert decision_due(since, None).tolist() == [True] * 5
    probs = np.array([[0.9, 0.05, 0.05], [0.9, 0.1, 0.0], [0.97, 0.01, 0.02], [0.5, 0.3, 0.2]])
    out = per_decision_probs(probs, np.array([True, False, True, True]), 10.0)
    np.testing.assert_allclose(out, [[0.0, 0.5, 0.5], [1.0, 0.0, 0.0], [0.7, 0.1, 0.2], [0.0, 0.6, 0.4]])
    np.testing.assert_allclose(per_decision_probs(probs, np.ones(4, dtype=bool), 1.0), probs)


def test_a_head_with_a_decision_interval_decides_once_per_interval(recording, stylebc, tmp_path):
    """1 s by default. The interval changes no training (the same seed: the same head) and no
    score of a table; with decision times the head offers nothing between two decisions and
    interval / dt times the per-step probabilities at one; the model file keeps it, and drive's
    controller decides once per interval per vehicle: every learned change starts on the ego's
    1-s grid."""
    from driverstyle.drive import drive

    assert TrainConfig().lane_decision_interval == 1.0 and stylebc.config.lane_decision_interval == 1.0
    model = train(recording, config=TrainConfig(**SMALL, lane_decision_interval=0.5), progress=False)
    features, lanes = _inputs(recording)
    index = model.lookup(recording["driver_id"])
    # Without decision times (a table's rows), the per-step probabilities, as without an interval.
    per_step = stylebc.lane_change_probs(features, lanes, index)
    np.testing.assert_array_equal(model.lane_change_probs(features, lanes, index), per_step)
    model, stepwise = (replace(stylebc, config=replace(stylebc.config, lane_decision_interval=v)) for v in (1.0, None))
    due = model.lane_change_probs(features, lanes, index, since_decision=np.full(len(lanes), np.inf))
    steps = round(1.0 / model.dt)
    scaled = per_step[:, 1:] * steps
    total = scaled.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(due[:, 1:], np.where(total > 1.0, scaled / np.maximum(total, 1e-300), scaled), rtol=1e-12)
    assert (due[:, 1:] > per_step[:, 1:]).any()
    between = model.lane_change_probs(features, lanes, index, since_decision=np.full(len(lanes), 0.5))
    assert (between[:, 1:] == 0).all() and (between[:, 0] == 1.0).all()
    # A head without an interval ignores the decision times.
    np.testing.assert_array_equal(stepwise.lane_change_probs(features, lanes, index, since_decision=np.full(len(lanes), 0.5)), per_step)
    # An interval that is no multiple of dt scales by the steps decision_due counts (0.25 s: every 3rd step).
    quarter = replace(stylebc, config=replace(stylebc.config, lane_decision_interval=0.25))
    assert quarter.lane_decision_due(np.array([0.2, 0.3])).tolist() == [False, True]
    tiny = per_step[:, 1:].sum(axis=1) < 0.3
    np.testing.assert_allclose(quarter.lane_change_probs(features, lanes, index, since_decision=np.full(len(lanes), np.inf))[tiny, 1:],
                               3 * per_step[tiny, 1:], rtol=1e-12)
    # Decision times must be one per vehicle, none NaN (a NaN would decide every step at the scaled probability).
    for bad in (np.full(len(lanes), np.nan), np.full(1, np.inf)):
        with pytest.raises(DriverstyleError, match="since_decision"):
            model.lane_change_probs(features, lanes, index, since_decision=bad)

    path = tmp_path / "interval.pt"
    save(quarter, path)
    assert load(path).config.lane_decision_interval == 0.25
    # A file written before the interval decided once per step, whatever the default.
    import torch

    payload = torch.load(path, weights_only=True)
    del payload["config"]["lane_decision_interval"]
    torch.save(payload, path)
    assert load(path).config.lane_decision_interval is None

    aggressive = next(d for d in model.driver_ids if d.startswith("aggressive"))
    result = drive(model, driver=aggressive, scenario="lane_changing", episodes=3, duration=40.0, seed=1000, progress=False)
    table = result.table
    starts = table.loc[table["lane_change"].fillna(0).to_numpy() != 0, "t"].to_numpy(dtype=float)
    assert len(starts) >= 2, "the learned driver must change lanes for this test to mean anything"
    # drive's ego is controlled from t 0: its decisions fall on whole seconds.
    np.testing.assert_allclose(starts, np.round(starts), atol=1e-6)


def test_decisions_are_seeded_draws_of_the_probabilities(recording, stylebc):
    features, lanes = _inputs(recording)
    index = stylebc.lookup(recording["driver_id"])
    first = stylebc.decide_lane_changes(features, lanes, index, rng=np.random.default_rng(7))
    again = stylebc.decide_lane_changes(features, lanes, index, rng=np.random.default_rng(7))
    assert set(np.unique(first)) <= set(LANE_CLASSES) and (first == again).all()
    # Draws follow the probabilities: over many draws of every row, the share of changes is
    # the mean change probability.
    probs = stylebc.lane_change_probs(features, lanes, index)
    many = np.concatenate([stylebc.decide_lane_changes(features, lanes, index, rng=np.random.default_rng(s)) for s in range(20)])
    assert (many != 0).mean() == pytest.approx((1 - probs[:, 0]).mean(), rel=0.5, abs=2e-3)


def test_the_model_file_keeps_the_head(recording, stylebc, tmp_path):
    path = tmp_path / "lc.pt"
    save(stylebc, path)
    again = load(path)
    features, lanes = _inputs(recording)
    index = stylebc.lookup(recording["driver_id"])
    assert again.has_lane_head
    np.testing.assert_allclose(again.lane_change_probs(features, lanes, index), stylebc.lane_change_probs(features, lanes, index), atol=1e-6)
    np.testing.assert_allclose(again.act(features, index), stylebc.act(features, index), atol=1e-6)


def test_heads_written_before_the_safety_rule_load_without_it(recording, stylebc, tmp_path):
    """A model file whose config has no lane_safety (written before the rule entered training)
    loads with lane_safety False: its head was trained without the rule. A missing lane_rest
    reads None: no rest."""
    import torch

    path = tmp_path / "old.pt"
    save(stylebc, path)
    payload = torch.load(path, weights_only=True)
    del payload["config"]["lane_safety"], payload["config"]["lane_rest"]
    torch.save(payload, path)
    old = load(path)
    assert old.config.lane_safety is False and old.config.lane_rest is None
    assert load(tmp_path / "old.pt").has_lane_head


def test_heads_written_before_the_mobil_inputs_load_with_the_neighbour_features_alone(recording, tmp_path):
    """A head trained without the MOBIL inputs (a config with no lane_incentive: written before
    them) loads with lane_incentive False, reads 10 inputs and gives back its probabilities; a
    head with them reads 14, and keeps them through the model file."""
    import torch

    plain = train(recording, config=TrainConfig(**{**SMALL, "epochs": 2}, lane_incentive=False, lane_prior="none"), progress=False)
    path = tmp_path / "plain.pt"
    save(plain, path)
    payload = torch.load(path, weights_only=True)
    del payload["config"]["lane_incentive"]
    torch.save(payload, path)
    old = load(path)
    features, lanes = _inputs(recording)
    assert old.config.lane_incentive is False and old.net.lane_mean.shape == (len(LANE_INPUT_COLUMNS),)
    np.testing.assert_allclose(old.lane_change_probs(features, lanes), plain.lane_change_probs(features, lanes), atol=1e-6)
    with_inputs = train(recording, config=TrainConfig(**{**SMALL, "epochs": 2}, lane_incentive=True, lane_prior="none"), progress=False)
    assert with_inputs.config.lane_incentive and with_inputs.net.lane_mean.shape == (len(LANE_INPUT_COLUMNS) + len(LANE_INCENTIVE_NAMES),)
    save(with_inputs, tmp_path / "inputs.pt")
    again = load(tmp_path / "inputs.pt")
    assert again.config.lane_incentive
    np.testing.assert_allclose(again.lane_change_probs(features, lanes), with_inputs.lane_change_probs(features, lanes), atol=1e-6)
    assert not np.allclose(with_inputs.lane_change_probs(features, lanes), plain.lane_change_probs(features, lanes), atol=1e-4)


def test_mobil_inputs_are_the_changes_gains_by_the_rules_idm():
    """lane_incentive_features: the gain in the driver's own acceleration (leaving a slow close
    leader for an empty lane: the whole braking it had) and its new follower's (a car 10 m behind
    at the same speed: the braking the change imposes on it, beyond what its own leader asked),
    bounded for a neighbour alongside, 0 where the lane does not exist."""
    from driverstyle.lane_safety import interaction_braking
    from driverstyle.learn.observation import CHANGER_LENGTH, INCENTIVE_BOUND, lane_incentive_features

    at = {c: i for i, c in enumerate(LANE_INPUT_COLUMNS)}
    raw = np.full((3, len(LANE_INPUT_COLUMNS)), np.nan)
    raw[:, at["left_lane_exists"]], raw[:, at["right_lane_exists"]] = 1, [1, 1, 0]
    raw[1, at["left_follower_gap"]], raw[1, at["left_follower_rel_speed"]] = 10.0, 0.0
    raw[1, at["left_leader_gap"]], raw[1, at["left_leader_rel_speed"]] = 40.0, 0.0
    raw[2, at["left_leader_gap"]], raw[2, at["left_leader_rel_speed"]] = -2.0, 0.0  # alongside
    lanes = lane_features_from_arrays(raw)
    obs = features_from_arrays(np.full(3, 25.0), np.full(3, 30.0), np.full(3, 22.0))  # 30 m behind a car 3 m/s slower
    gains = lane_incentive_features(lanes, obs)
    own_now = interaction_braking(np.array([25.0]), np.array([30.0]), np.array([22.0]))[0]
    assert 2.0 < own_now < INCENTIVE_BOUND
    np.testing.assert_allclose(gains[0], [own_now, 0.0, own_now, 0.0], rtol=1e-5)  # both lanes empty
    lag_before = interaction_braking(np.array([25.0]), np.array([10.0 + CHANGER_LENGTH + 40.0]), np.array([25.0]))[0]
    lag_after = interaction_braking(np.array([25.0]), np.array([10.0]), np.array([25.0]))[0]
    own_after = interaction_braking(np.array([25.0]), np.array([40.0]), np.array([25.0]))[0]
    np.testing.assert_allclose(gains[1, :2], [own_now - own_after, lag_before - min(lag_after, INCENTIVE_BOUND)], rtol=1e-5)
    assert gains[1, 1] < -2.0  # the new follower would brake hard: MOBIL's polite drivers weigh it
    np.testing.assert_allclose(gains[2], [own_now - INCENTIVE_BOUND, 0.0, 0.0, 0.0], rtol=1e-5)  # no right lane


def test_controllers_count_the_rest_from_the_step_a_change_started(stylebc):
    """drive's controller stamps a lane change at the step before the one that shows the new lane
    (the table's lane_change row, from which training counts the rest)."""
    from driverstyle.drive import PolicyController
    from driverstyle.sim.base import FollowerState

    controller = PolicyController(stylebc, np.array([0]), lane_rng=np.random.default_rng(0))
    columns = {c: np.array([np.nan]) for c in LANE_INPUT_COLUMNS}
    columns["left_lane_exists"] = columns["right_lane_exists"] = np.array([True])
    for t, lane in ((0.0, 0), (0.1, 0), (0.2, 1), (0.3, 1)):
        state = FollowerState(t=t, vehicle_ids=("ego",), position=np.array([10.0 * t]), lane=np.array([lane]), speed=np.array([25.0]),
                              gap=np.array([50.0]), leader_speed=np.array([25.0]), collided=np.array([False]), neighbours=columns)
        controller(state)
        controller.lane_changes(state)
    assert controller._changed_at.tolist() == [0.1]


def test_old_model_files_load_without_a_head():
    old = load(DATA / "model_prior_normalisation_copy.pt")
    assert not old.has_lane_head
    with pytest.raises(DriverstyleError, match="no lane-change head"):
        old.lane_change_probs(np.zeros((1, old.n_features)), np.zeros((1, len(LANE_INPUT_COLUMNS))))


@pytest.mark.parametrize("algo, prior", [("bc", "none"), ("stylebc", "idm")])
def test_bc_and_the_physics_informed_policy_learn_the_head_too(recording, algo, prior):
    config = default_config(recording, algo=algo, prior=prior, **SMALL)
    assert config.style_dim == (len(IDM_PRIOR_INIT) + LANE_STYLE_DIM if algo == "stylebc" else TrainConfig().style_dim)
    model = train(recording, algo=algo, config=config, progress=False)
    features, lanes = _inputs(recording)
    index = model.lookup(recording["driver_id"]) if model.uses_styles else None
    probs = model.lane_change_probs(features, lanes, index)
    labels = recording["lane_change"].to_numpy()
    # Told apart: the rows where the expert started a change get a higher change probability.
    assert (1 - probs[labels != 0, 0]).mean() > 2 * (1 - probs[labels == 0, 0]).mean()
    if prior == "idm":
        # The closed loop copies the population policy into the style policy (idm prior): the
        # two lane-change heads differ in width, each keeps its own, and the head is not trained there.
        import torch

        from driverstyle.learn.finetune import FinetuneConfig, finetune_replay

        tuned = finetune_replay(model, recording, config=FinetuneConfig(steps=2, seed=0, style_l2=1.0), progress=False)
        assert tuned.has_lane_head
        # It tunes c's IDM entries and keeps the head's own (neither zeroed nor shrunk).
        n = len(IDM_PRIOR_INIT)
        np.testing.assert_array_equal(tuned.style_vectors[:, n:], model.style_vectors[:, n:])
        assert not np.array_equal(tuned.style_vectors[:, :n], model.style_vectors[:, :n])
        # The head's own weights are left as they were (its probabilities may still move: the
        # MLP reads c's tuned IDM entries, and with lane_own_gain "driver" so does the prior).
        for name, value in model.net.state_dict().items():
            if ".lane" in name or name.startswith("lane_"):
                torch.testing.assert_close(tuned.net.state_dict()[name], value, rtol=0, atol=0, msg=name)


def test_a_physics_informed_style_vectors_lane_entries_move_the_lane_change_head_alone(recording, tmp_path):
    """With the idm prior and the head, c is the IDM's 5 log-ratios then LANE_STYLE_DIM entries
    for the head: changing those entries changes a driver's lane-change probabilities and
    leaves its accelerations exactly as they were, and the head's loss trains them alone.
    Without a head such entries are refused."""
    import copy

    import torch

    model = train(recording, config=default_config(recording, **{**SMALL, "epochs": 3}), progress=False)
    assert model.style_vectors.shape[1] == len(IDM_PRIOR_INIT) + LANE_STYLE_DIM
    features, lanes = _inputs(recording)
    index = model.lookup(recording["driver_id"])
    moved = copy.deepcopy(model)
    with torch.no_grad():
        moved.net.style_table.weight[:, len(IDM_PRIOR_INIT):] += 1.0
    np.testing.assert_array_equal(moved.act(features, index), model.act(features, index))
    assert np.abs(moved.lane_change_probs(features, lanes, index) - model.lane_change_probs(features, lanes, index)).max() > 1e-4
    # The head reads the IDM entries but its loss does not move them: they stay the car-following's.
    net = model.net
    c = net.style_table.weight[:1].detach().clone().requires_grad_(True)
    x = net.normalise_obs(torch.as_tensor(features[:64]))
    net.style.lane_logits(net.style.shared(x), net.lane_x(lanes[:64], features[:64]), c, obs=x).sum().backward()
    assert torch.all(c.grad[:, :len(IDM_PRIOR_INIT)] == 0) and c.grad[:, len(IDM_PRIOR_INIT):].abs().sum() > 0
    save(model, tmp_path / "m.pt")
    np.testing.assert_array_equal(load(tmp_path / "m.pt").style_vectors, model.style_vectors)
    with pytest.raises(DriverstyleError, match="read by the lane-change head alone"):
        train(recording.assign(lane_change=0), config=TrainConfig(**{**SMALL, "epochs": 1}, prior="idm"), progress=False)


def test_a_table_without_lane_changes_gets_no_head(recording):
    kept = recording.assign(lane_change=0)
    assert not train(kept, config=TrainConfig(**{**SMALL, "epochs": 1}), progress=False).has_lane_head


def test_the_head_forced_on_a_table_without_neighbour_columns_is_refused(recording, tmp_path, capsys):
    from driverstyle.cli import main

    bare = recording.drop(columns=["left_leader_gap", "right_follower_rel_speed"])
    with pytest.raises(TableError, match="left_leader_gap, right_follower_rel_speed"):
        train(bare, config=TrainConfig(**SMALL, lane_changes=True), progress=False)
    path = tmp_path / "bare.parquet"
    bare.to_parquet(path)
    assert main(["train", str(path), "--out", str(tmp_path / "m.pt"), "--lane-changes", "--epochs", "1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "left_leader_gap" in err and "right_follower_rel_speed" in err and "\n" not in err
    assert not (tmp_path / "m.pt").exists()


class _Requests:
    """A controller that holds its speed and asks for lane changes on a script: ``plan(t)`` → direction."""

    def __init__(self, plan):
        self.plan = plan

    def __call__(self, state):
        return np.zeros(len(state.speed))

    def lane_changes(self, state):
        return np.full(len(state.speed), self.plan(state.t))


def test_sumo_applies_a_requested_lane_change_only_where_it_is_safe():
    """A learned decision through libsumo: into a lane blocked alongside it is refused; into a
    free lane it is executed; 0 collisions."""
    from driverstyle.scenario import EpisodeSpec, VehicleSpec, load_scenario
    from driverstyle.sim.base import run_episode
    from driverstyle.sim.sumo import SumoSim
    from driverstyle.types import POLICY_VTYPE_IDM

    sc = load_scenario("lane_changing")
    car = dict(speed=25.0, length=5.0, idm=POLICY_VTYPE_IDM)
    vehicles = (
        VehicleSpec(vehicle_id="ego", role="ego", lane=1, position=200.0, lane_changes=True, **car),
        VehicleSpec(vehicle_id="leader", role="leader", lane=1, position=350.0, lane_changes=False, **car),
        # Alongside on the left, at the ego's speed: the left lane stays blocked.
        VehicleSpec(vehicle_id="blocker", role="background", lane=2, position=201.0, lane_changes=False, **car),
    )
    spec = EpisodeSpec(0, 4.0, sc.step_length, vehicles)
    with SumoSim(sc) as sim:
        rows = run_episode(sim, spec, controller=_Requests(lambda t: 1 if t < 2.0 else -1))
    left_phase, right_phase = rows[rows["t"] < 2.0], rows[rows["t"] >= 2.5]
    assert (left_phase["lane"] == 1).all() and not (rows["lane"] == 2).any()  # refused: a car alongside
    assert (right_phase["lane"] == 0).any()  # the free lane: taken
    assert not rows["collision"].any()


def test_safe_lane_requests_keep_safe_gaps_and_refuse_short_ones():
    """MOBIL's safety criterion on the lane-change columns: a change in front of a fast close
    follower, behind a close slower leader, alongside a car or into a missing lane is dropped; one
    into open room is kept."""
    from driverstyle.lane_safety import MAX_BRAKING_IMPOSED, REFERENCE_IDM, safe_lane_requests
    from driverstyle.types import lane_exists_column, neighbour_gap_column, neighbour_speed_column

    n = 6
    cols = {lane_exists_column("left"): np.array([1, 1, 1, 1, 0, 1], bool), lane_exists_column("right"): np.ones(n, bool)}
    for side in ("left", "right"):
        for role in ("leader", "follower"):
            cols[neighbour_gap_column(side, role)] = np.full(n, np.nan)
            cols[neighbour_speed_column(side, role)] = np.full(n, np.nan)
    lag, lag_v = cols[neighbour_gap_column("left", "follower")], cols[neighbour_speed_column("left", "follower")]
    lead, lead_v = cols[neighbour_gap_column("left", "leader")], cols[neighbour_speed_column("left", "leader")]
    lag[1], lag_v[1] = 8.0, 3.0  # a faster car 8 m behind on the left
    lead[2], lead_v[2] = 10.0, -8.0  # a much slower car 10 m ahead on the left
    lag[3], lag_v[3] = -1.0, 0.0  # alongside
    lag[5], lag_v[5], lead[5], lead_v[5] = 120.0, 0.0, 150.0, 0.0  # open room
    speed = np.full(n, 25.0)
    kept = safe_lane_requests(np.ones(n, dtype=np.int64), cols, speed)
    assert kept.tolist() == [1, 0, 0, 0, 0, 1]
    # The bound is the criterion's: at 8 m the imposed braking exceeds it by far, and a looser bound keeps the change.
    assert safe_lane_requests(np.ones(n, dtype=np.int64), cols, speed, max_braking_imposed=1e6).tolist() == [1, 1, 1, 0, 0, 1]
    assert REFERENCE_IDM["decel"] > 0 and MAX_BRAKING_IMPOSED == 2.0
    # A right request is judged on the right lane's columns (empty: kept); keep stays keep.
    assert safe_lane_requests(np.array([-1, 0, -1, 0, -1, 0]), cols, speed).tolist() == [-1, 0, -1, 0, -1, 0]
    # A gap without its neighbour's speed is no room the rule can judge: refused, not waved through.
    lag_v[5] = np.nan
    assert safe_lane_requests(np.ones(n, dtype=np.int64), cols, speed).tolist() == [1, 0, 0, 0, 0, 0]


def test_interaction_braking_in_numpy_and_torch():
    """a·(s*/s)² of the rule's IDM by default or of any IDM given; no neighbour (NaN gap) brakes
    0, a faster leader never less than s0's term; the torch form gives the numpy numbers and, with
    a missing neighbour (NaN gap and speed) among the rows, finite gradients in all four IDM
    parameters."""
    import torch

    from driverstyle.lane_safety import REFERENCE_IDM, interaction_braking

    speed, gap, leader = np.array([25.0, 25.0, 25.0]), np.array([30.0, np.nan, 30.0]), np.array([22.0, 20.0, 40.0])
    p = REFERENCE_IDM
    closing = p["min_gap"] + 25.0 * p["tau"] + 25.0 * 3.0 / (2.0 * np.sqrt(p["accel"] * p["decel"]))  # s* 3 m/s faster than the leader
    # 15 m/s slower than the leader the dynamic part is negative: s* is s0 alone.
    expected = [p["accel"] * (closing / 30.0) ** 2, 0.0, p["accel"] * (p["min_gap"] / 30.0) ** 2]
    np.testing.assert_allclose(interaction_braking(speed, gap, leader), expected)
    own = {name: torch.tensor(value, dtype=torch.float64, requires_grad=True) for name, value in dict(accel=2.5, decel=3.0, tau=0.6, min_gap=2.0).items()}
    # The table's "no neighbour" is a NaN gap and a NaN speed.
    nan_leader = np.where(np.isnan(gap), np.nan, leader)
    braking = interaction_braking(*(torch.as_tensor(a) for a in (speed, gap, nan_leader)), **own)
    np.testing.assert_allclose(braking.detach().numpy(), interaction_braking(speed, gap, leader, accel=2.5, decel=3.0, tau=0.6, min_gap=2.0))
    braking.sum().backward()
    assert all(torch.isfinite(v.grad) for v in own.values()) and own["accel"].grad > 0 and own["tau"].grad > 0


def test_simulate_applies_the_heads_lane_changes_with_no_collision(stylebc, tmp_path):
    """simulate with a lane-head model: the head's decisions are asked of SUMO and executed,
    counted per style in run.json, 0 collisions; --no-lane-changes leaves them to LC2013."""
    from driverstyle.sim.network import build_highway
    from driverstyle.simulate import assignment_from_flags, simulate

    cfg = build_highway(tmp_path / "hw", vehicles=90, length=3000.0, lanes=3, speed=30.0, duration=60.0, seed=0)
    runs = {}
    for head in (True, False):
        runs[head] = simulate(cfg, stylebc, tmp_path / f"run_{head}", assignment=assignment_from_flags(share=1.0), record="none",
                              lane_changes=head, progress=False)
    on, off = runs[True], runs[False]
    assert on["learned_lane_changes"] and not off["learned_lane_changes"]
    asked = sum(r["requests"] for r in on["lane_changes_by_style"].values())
    done = sum(r["changes"] for r in on["lane_changes_by_style"].values())
    assert asked >= 1 and done >= 1, on["lane_changes_by_style"]
    assert sum(r["requests"] for r in off["lane_changes_by_style"].values()) == 0
    assert set(on["lane_changes_by_style"]) == {"aggressive", "keep_speed"}
    assert on["collisions"] == 0 and on["teleports"] == 0


def test_simulate_decides_once_per_interval_per_vehicle(stylebc, tmp_path, monkeypatch):
    """simulate with a head that decides every lane_decision_interval s: each learned vehicle's
    decision falls exactly one interval after its last (its first at its first controlled step),
    whatever vehicles come and go, and the drivers still change lanes without a collision."""
    from driverstyle.sim.network import build_highway
    from driverstyle.simulate import assignment_from_flags, simulate

    model = replace(stylebc, config=replace(stylebc.config, lane_decision_interval=1.0))
    seen = []
    decide = type(model).decide_lane_changes

    def recording_decide(self, *args, since_decision=None, **kwargs):
        seen.append(np.array(since_decision, dtype=float))
        return decide(self, *args, since_decision=since_decision, **kwargs)

    monkeypatch.setattr(type(model), "decide_lane_changes", recording_decide)
    cfg = build_highway(tmp_path / "hw", vehicles=90, length=3000.0, lanes=3, speed=30.0, duration=60.0, seed=0)
    run = simulate(cfg, model, tmp_path / "run", assignment=assignment_from_flags(share=1.0), record="none", progress=False)
    since = np.concatenate(seen)
    finite = since[np.isfinite(since)]
    assert np.isinf(since).any() and len(finite) > 10 * np.isinf(since).sum()
    # Between two decisions less than 1 s passes; at one, exactly 1 s (on the 0.1-s grid).
    due = finite[finite >= 1.0 - 1e-6]
    assert len(due) and np.allclose(due, 1.0, atol=1e-6) and (finite > 0).all()
    assert sum(r["changes"] for r in run["lane_changes_by_style"].values()) >= 1 and run["collisions"] == 0


@pytest.mark.parametrize("field, value", [("lane_rest", -1.0), ("lane_rest", True), ("lane_rest", 61.0), ("lane_safety", "yes"), ("lane_incentive", 1),
                                         ("lane_decision_interval", -0.5), ("lane_decision_interval", True), ("lane_decision_interval", 11.0),
                                         ("lane_decision_interval", float("nan")),
                                         ("lane_class_power", 3.0), ("lane_weight_decay", -0.1), ("lane_weight_decay", True),
                                         ("lane_weight_decay", float("nan")), ("lane_prior", "idm"), ("lane_residual_bound", 0.0),
                                         ("lane_residual_bound", float("nan"))])
def test_bad_lane_head_settings_are_refused_by_name(field, value):
    with pytest.raises(DriverstyleError, match=f"{field}={value!r}"):
        TrainConfig(**{field: value})


def test_weight_decay_shrinks_the_lane_change_heads_alone(recording):
    """lane_weight_decay decays ω_lane of both policies (smaller weights than without it, from the
    same seed) and leaves every other parameter undecayed: with a decay and no lane-change head
    (the head turned off), training is the same to the last bit."""
    import torch

    def weights(model, part):
        return torch.cat([p.detach().flatten() for policy in (model.net.target, model.net.style) for p in getattr(policy, part).parameters()])

    config = TrainConfig(**{**SMALL, "epochs": 4})
    plain = train(recording, config=replace(config, lane_weight_decay=0.0), progress=False)
    decayed = train(recording, config=replace(config, lane_weight_decay=5.0), progress=False)
    assert weights(decayed, "lane").norm() < 0.8 * weights(plain, "lane").norm()
    off = [train(recording, config=replace(config, lane_changes=False, lane_weight_decay=w), progress=False) for w in (0.0, 5.0)]
    assert torch.equal(weights(off[0], "policy"), weights(off[1], "policy"))


def test_experts_on_the_clones_episodes_are_the_demonstrations_own_drivers(recording, stylebc):
    """drive_experts with the table's MOBIL parameters re-drives the experts: on the
    demonstrations' own seeds it gives back their lane changes step for step; without the
    parameters the same experts keep their lane (the benchmark's matched reference)."""
    from driverstyle.drive import drive_experts
    from driverstyle.lanes import lane_change_params

    truth = lane_change_params(recording)
    assert truth["keep_speed_00"] is None and truth["aggressive_00"].politeness < 0.2
    again = drive_experts(stylebc, ["aggressive_00"], scenario="lane_changing", episodes=2, duration=30.0, seed=0, lane_change=truth).table
    demo = recording[recording["driver_id"] == "aggressive_00"]
    assert len(again) == len(demo) and np.flatnonzero(again["lane_change"]).tolist() == np.flatnonzero(demo["lane_change"]).tolist()
    assert np.abs(demo["lane_change"]).sum() > 0
    np.testing.assert_allclose(again["speed"].to_numpy(), demo["speed"].to_numpy())
    kept = drive_experts(stylebc, ["aggressive_00"], scenario="lane_changing", episodes=2, duration=30.0, seed=0).table
    assert not kept["lane_change"].any()


def test_under_a_speed_limit_transfer_the_head_draws_among_the_sides_the_real_check_passes(stylebc):
    """simulate's head sees the scaled world (gaps and speeds × k) while the adapter's safety
    check judges real units; given ``rule_inputs`` the head opens exactly the sides the real
    check passes. On a 13.9 m/s road (k = 2.16, to the 30 m/s the model learned on) the scaled
    rule and the real one disagree both ways: a follower 15 m behind at the same speed is
    refused in real units but passes scaled; one 40 m behind closing at 4 m/s passes in real
    units but is refused scaled."""
    from driverstyle.learn.observation import features_from_arrays, safe_lane_sides

    k, speed = 2.16, np.array([10.0, 10.0])
    real = np.full((2, len(LANE_INPUT_COLUMNS)), np.nan)
    at = {c: i for i, c in enumerate(LANE_INPUT_COLUMNS)}
    real[:, at["left_follower_gap"]] = [15.0, 40.0]
    real[:, at["left_follower_rel_speed"]] = [0.0, 4.0]
    real[:, at["left_lane_exists"]], real[:, at["right_lane_exists"]] = 1.0, 0.0
    scaled = real.copy()
    scaled[:, :-2] *= k
    real, scaled = lane_features_from_arrays(real), lane_features_from_arrays(scaled)
    assert safe_lane_sides(real, speed)[:, 0].tolist() == [False, True]
    assert safe_lane_sides(scaled, speed * k)[:, 0].tolist() == [True, False]
    features = features_from_arrays(speed * k, np.full(2, np.nan), np.full(2, np.nan))
    driver = stylebc.lookup(["aggressive_00"])[0]
    own = stylebc.lane_change_probs(features, scaled, driver)
    judged = stylebc.lane_change_probs(features, scaled, driver, rule_inputs=(real, speed))
    assert own[0, 1] > 0 and own[1, 1] == 0
    assert judged[0, 1] == 0 and judged[1, 1] > 0
    np.testing.assert_allclose(judged.sum(axis=1), 1.0)
    # One vehicle's inputs as a row and a number, as its features and lane features may come.
    np.testing.assert_allclose(stylebc.lane_change_probs(features[1], scaled[1], driver, rule_inputs=(real[1], speed[1])), judged[1:], rtol=1e-5)
    with pytest.raises(DriverstyleError, match="rule_inputs"):
        stylebc.lane_change_probs(features, scaled, driver, rule_inputs=(real[:1], speed[:1]))


def test_on_a_slow_road_simulate_asks_only_for_changes_the_real_check_passes(stylebc, tmp_path, monkeypatch):
    """simulate's wiring of ``rule_inputs``: on a 13.9 m/s highway (the model learned at 30 m/s,
    so its inputs are scaled by 2.16) every change the head draws already passes the safety check
    that simulate then applies in real units (none is dropped there), and the head does draw some.
    Without the real-unit rule the head draws among the scaled world's safe sides, some of which
    the real check refuses."""
    import driverstyle.lane_safety as lane_safety
    from driverstyle.sim.network import build_highway
    from driverstyle.simulate import assignment_from_flags, simulate

    checked, real_check = [], lane_safety.safe_lane_requests

    def spy(directions, neighbours, speed, **kwargs):
        out = real_check(directions, neighbours, speed, **kwargs)
        checked.append((np.asarray(directions).copy(), out.copy()))
        return out

    monkeypatch.setattr(lane_safety, "safe_lane_requests", spy)
    cfg = build_highway(tmp_path / "hw", vehicles=120, length=3000.0, lanes=3, speed=13.9, depart_speed=12.0, duration=60.0, seed=1)
    run = simulate(cfg, stylebc, tmp_path / "run", assignment=assignment_from_flags(share=1.0), record="none", progress=False)
    drawn = np.concatenate([d for d, _ in checked])
    kept = np.concatenate([o for _, o in checked])
    assert run["learned_lane_changes"] and np.count_nonzero(drawn) >= 5, np.count_nonzero(drawn)
    np.testing.assert_array_equal(kept, drawn)
    assert run["collisions"] == 0


def _mobil_prior(styled=True):
    """A MobilPrior whose inputs are the four incentive gains themselves (m/s²), no class weights."""
    import torch

    from driverstyle.learn.networks import MobilPrior

    prior = MobilPrior(styled=styled, offset=len(IDM_PRIOR_INIT))
    k = len(LANE_INCENTIVE_NAMES)
    prior.use_normalisation(lambda: (torch.zeros(k), torch.ones(k), torch.zeros(len(LANE_CLASSES))))
    return prior


def test_the_mobil_prior_is_mobils_incentive_criterion_in_a_drivers_own_parameters():
    """Each side's logit against keep is log_odds + log σ(κ·(g_own + p·g_follower − Δa_th ∓ Δa_bias)):
    more own gain, more likely; a driver whose c raises its politeness weighs a new follower's
    loss more and no gain without one; a higher threshold lowers both sides; a larger keep-right
    bias favours the right and holds back the left."""
    import torch

    prior = _mobil_prior()
    gains = torch.tensor([[0.5, 0.0, 0.5, 0.0], [1.5, 0.0, 0.5, 0.0], [0.5, -1.0, 0.5, 0.0]])
    with torch.no_grad():
        logits = prior(gains, None)
        p, th, bias = (float(v) for v in prior.driver_params(None))
        kappa, log_odds = float(prior.log_sharpness.exp()), float(prior.log_odds)
        expected = log_odds + torch.nn.functional.logsigmoid(kappa * torch.tensor(0.5 + p * 0.0 - th - bias))
        assert logits.shape == (3, 3) and torch.all(logits[:, 0] == 0)
        assert torch.isclose(logits[0, 1], expected)
        assert logits[1, 1] > logits[0, 1]  # more own gain to the left
        assert logits[2, 1] < logits[0, 1]  # the new follower loses: the population's politeness weighs it
        assert logits[0, 2] > logits[0, 1]  # the same gain each side: the keep-right bias favours the right

        def moved(entry, by):
            c = torch.zeros(1, len(IDM_PRIOR_INIT) + LANE_STYLE_DIM)
            c[0, len(IDM_PRIOR_INIT) + entry] = by
            return prior(gains, c)

        polite = moved(0, 2.0)
        assert polite[2, 1] < logits[2, 1] and torch.isclose(polite[0, 1], logits[0, 1])
        strict = moved(1, 1.0)
        assert torch.all(strict[:, 1:] < logits[:, 1:])
        keep_right = moved(2, 1.0)
        assert torch.all(keep_right[:, 2] > logits[:, 2]) and torch.all(keep_right[:, 1] < logits[:, 1])
        # The IDM entries are not the prior's: moving them changes nothing.
        c = torch.zeros(1, len(IDM_PRIOR_INIT) + LANE_STYLE_DIM)
        c[0, :len(IDM_PRIOR_INIT)] = 1.0
        assert torch.equal(prior(gains, c), logits)
        assert torch.equal(_mobil_prior(styled=False)(gains, c), logits)  # a target policy's: the population


def test_the_mobil_prior_weighs_a_drivers_own_gain_by_its_own_idm(recording, tmp_path):
    """lane_own_gain "driver": the own gain is the driver's IDM acceleration behind the side's
    leader less that behind its present one (idm.idm_accel, the experts' MOBIL's; the free-road
    term cancels), 0 where the lane does not exist, the rule's IDM giving the incentive inputs'
    own gain back. In a trained model the prior's logits follow a driver's IDM entries (not with
    "reference"), yet the head's loss moves neither those entries nor the population's IDM; the
    model file keeps the option, a file written before it reads "reference"."""
    import torch

    from driverstyle.idm import idm_accel
    from driverstyle.lane_safety import REFERENCE_IDM
    from driverstyle.learn.networks import driver_own_gains
    from driverstyle.learn.observation import lane_features_from_arrays, lane_incentive_features

    aggressive = dict(desired_speed=32.0, tau=0.6, min_gap=2.0, accel=2.5, decel=3.0)
    log_params = torch.log(torch.tensor([aggressive[k] for k in ("desired_speed", "tau", "min_gap", "accel", "decel")]))
    # Left leader 60 m ahead at 27 m/s; right: no leader; then a row without a left lane.
    raw = np.full((2, len(LANE_INPUT_COLUMNS)), np.nan)
    column = {name: k for k, name in enumerate(LANE_INPUT_COLUMNS)}
    raw[:, column["left_leader_gap"]], raw[:, column["left_leader_rel_speed"]] = 60.0, 2.0
    raw[:, column["left_lane_exists"]], raw[:, column["right_lane_exists"]] = [1, 0], 1
    lane_raw = lane_features_from_arrays(raw)
    row = torch.tensor([[25.0, 20.0, -1.0, 1.0]] * 2)  # 25 m/s, 20 m behind a leader at 24 m/s
    left, right = (g.numpy() for g in driver_own_gains(torch.as_tensor(lane_raw), row, log_params))
    now = idm_accel(25.0, 20.0, 24.0, **aggressive, delta=4.0)
    assert left[0] == pytest.approx(idm_accel(25.0, 60.0, 27.0, **aggressive, delta=4.0) - now, rel=1e-4) and left[1] == 0
    assert right[0] == pytest.approx(idm_accel(25.0, np.inf, np.nan, **aggressive, delta=4.0) - now, rel=1e-4)
    reference = torch.log(torch.tensor([30.0, REFERENCE_IDM["tau"], REFERENCE_IDM["min_gap"], REFERENCE_IDM["accel"], REFERENCE_IDM["decel"]]))
    inputs = lane_incentive_features(lane_raw, row.numpy())
    own = np.column_stack([g.numpy() for g in driver_own_gains(torch.as_tensor(lane_raw), row, reference)])
    np.testing.assert_allclose(own, inputs[:, [0, 2]], rtol=1e-5)
    assert not np.allclose(np.column_stack([left, right]), own)  # the aggressive IDM is not the rule's

    model = train(recording, config=default_config(recording, **{**SMALL, "epochs": 3}, lane_own_gain="driver"), progress=False)
    features, lanes = _inputs(recording)
    index = model.lookup(recording["driver_id"])
    net = model.net
    with torch.no_grad():
        x, lane_x = net.normalise_obs(torch.as_tensor(features)), net.lane_x(lanes, features)
        c = net.style_table(torch.as_tensor(index))
        longer = c.clone()
        longer[:, 1] += 0.5  # a longer headway T: the same gaps weigh more
        # The prior's logits follow the driver's IDM entries with the driver's own gain, and not with the rule's.
        assert (net.style.lane_prior_logits(lane_x, longer, obs=x) - net.style.lane_prior_logits(lane_x, c, obs=x)).abs().max() > 1e-3
        net.style.lane_own_gain = "reference"
        assert torch.equal(net.style.lane_prior_logits(lane_x, longer, obs=x), net.style.lane_prior_logits(lane_x, c, obs=x))
        net.style.lane_own_gain = "driver"
    for logits in (lambda c: net.style.lane_logits(net.style.shared(x[:64]), lane_x[:64], c, obs=x[:64]),
                   lambda c: net.style.lane_prior_logits(lane_x[:64], c, obs=x[:64])):
        moved_c = c[:64].clone().requires_grad_(True)
        net.zero_grad(set_to_none=True)
        logits(moved_c).sum().backward()
        assert torch.all(moved_c.grad[:, :len(IDM_PRIOR_INIT)] == 0) and moved_c.grad[:, len(IDM_PRIOR_INIT):].abs().sum() > 0
        assert net.style.prior.log_params.grad is None
    save(model, tmp_path / "m.pt")
    payload = torch.load(tmp_path / "m.pt", weights_only=True)
    del payload["config"]["lane_own_gain"]
    torch.save(payload, tmp_path / "old.pt")
    assert load(tmp_path / "old.pt").config.lane_own_gain == "reference" and load(tmp_path / "m.pt").config.lane_own_gain == "driver"
    with pytest.raises(DriverstyleError, match="lane_own_gain='own'"):
        TrainConfig(lane_own_gain="own")
    with pytest.raises(DriverstyleError, match="lane_own_gain='driver' with prior='none'"):
        TrainConfig(lane_own_gain="driver", prior="none")


def test_the_mobil_prior_learns_each_drivers_lane_change_parameters_and_keeps_them_in_the_model_file(recording, tmp_path):
    """Trained with lane_prior "mobil": the head's logits are the prior's plus the MLP within
    ±lane_residual_bound; the keep_speed driver, who never changes lanes, gets a higher threshold
    than the aggressive one (with the rule's IDM for the own gain, the default), whose changes the
    head expects far more often; the model file gives back the same probabilities, and a file
    written before the prior loads as the MLP alone."""
    import torch

    model = train(recording, config=default_config(recording, **SMALL, lane_prior="mobil"), progress=False)
    net = model.net
    assert net.style.lane_prior is not None and net.lane_incentive
    features, lanes = _inputs(recording)
    index = model.lookup(recording["driver_id"])
    with torch.no_grad():
        x = net.normalise_obs(torch.as_tensor(features))
        lane_x = net.lane_x(lanes, features)
        c = net.style_table(torch.as_tensor(index))
        residual = net.style.lane_logits(net.style.shared(x), lane_x, c, obs=x) - net.style.lane_prior_logits(lane_x, c, obs=x)
        _, threshold, _ = net.style.lane_prior.driver_params(net.style_table.weight)
    assert residual.abs().max() <= model.config.lane_residual_bound + 1e-5
    aggressive, keep = (model.lookup([d])[0] for d in sorted(recording["driver_id"].unique()))
    assert threshold[keep] > threshold[aggressive]
    probs = model.lane_change_probs(features, lanes, index)
    style = recording["style"].to_numpy()
    assert (1 - probs[style == "aggressive", 0]).sum() > 3 * (1 - probs[style == "keep_speed", 0]).sum()
    save(model, tmp_path / "mobil.pt")
    again = load(tmp_path / "mobil.pt")
    assert again.config.lane_prior == "mobil"
    np.testing.assert_allclose(again.lane_change_probs(features, lanes, index), probs, atol=1e-6)
    plain = train(recording, config=TrainConfig(**{**SMALL, "epochs": 2}, lane_prior="none"), progress=False)
    save(plain, tmp_path / "plain.pt")
    payload = torch.load(tmp_path / "plain.pt", weights_only=True)
    del payload["config"]["lane_prior"]
    torch.save(payload, tmp_path / "plain.pt")
    old = load(tmp_path / "plain.pt")
    assert old.config.lane_prior == "none" and old.net.target.lane_prior is None
    np.testing.assert_allclose(old.lane_change_probs(features, lanes), plain.lane_change_probs(features, lanes), atol=1e-6)
    with pytest.raises(DriverstyleError, match="style_dim must be 5 or at least 8"):
        train(recording, config=TrainConfig(**{**SMALL, "epochs": 1}, prior="idm", style_dim=6, lane_prior="mobil"), progress=False)


def test_train_lane_prior_flag_sets_the_heads_prior(recording, tmp_path, capsys):
    """``train --lane-prior none`` writes a head without the mobil prior (the default has it); an
    unknown prior is refused in one line with exit 2, nothing written."""
    from driverstyle.cli import main

    path = tmp_path / "lc.parquet"
    recording.to_parquet(path)
    for prior in ("none", None):
        out = tmp_path / f"{prior}.pt"
        assert main(["train", str(path), "--out", str(out), "--epochs", "1", "--quiet"] + (["--lane-prior", prior] if prior else [])) == 0
        model = load(out)
        assert model.config.lane_prior == (prior or "mobil") and (model.net.style.lane_prior is None) == (prior == "none")
    with pytest.raises(SystemExit) as exc:
        main(["train", str(path), "--out", str(tmp_path / "x.pt"), "--lane-prior", "idm", "--quiet"])
    assert exc.value.code == 2 and "--lane-prior" in capsys.readouterr().err and not (tmp_path / "x.pt").exists()
