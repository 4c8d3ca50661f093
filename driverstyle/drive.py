"""``drive``: SUMO vehicles driven by a learned policy in a chosen driver's style, via libsumo.

Each step the controlled vehicles' accelerations come from one batched forward of the policy,
each row with its driver's embedding (the mean action, or a sample with ``sample``). SUMO's
speed checks are off for them (speed mode 0), so their collisions are the policy's own; a
vehicle that collides is recorded up to that row (``collision`` True) and counted.
"""

from __future__ import annotations

import hashlib
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from driverstyle.generate import episode_seed
from driverstyle.learn.inference import MeanPolicy, one_thread
from driverstyle.learn.observation import LANE_INPUT_COLUMNS, draw_lane_changes, features_from_arrays, lane_features_from_arrays
from driverstyle.scenario import DEFAULT_SCENARIO, EpisodeSpec, load_scenario
from driverstyle.sim.base import FollowerState, run_episode
from driverstyle.lane_safety import safe_lane_requests, safe_sides
from driverstyle.sim.sumo import SumoSim
from driverstyle.types import POLICY_VTYPE_IDM, DriverstyleError, IDMParams, LaneChangeParams, UnknownDriverError



class PolicyController:
    """A :data:`~driverstyle.sim.base.Controller` over a trained model, for many vehicles at once.

    Keeps the last ``history`` states so observations with history match the training table's.
    """

    def __init__(self, model, driver_index: np.ndarray, *, sample: bool = False, rng: np.random.Generator | None = None,
                 lane_rng: np.random.Generator | None = None) -> None:
        """``driver_index``: each vehicle's driver (:meth:`StyleBCModel.lookup`; −1 the population policy).
        ``lane_rng``: draws the learned lane-change decisions of a model with the lane-change head
        (:meth:`lane_changes`); None: the model's lane changes are not applied."""
        self.model = model
        self.lane_rng = lane_rng if getattr(model, "has_lane_head", False) else None
        self._features: np.ndarray | None = None  # the last observation, which lane_changes shares
        # Each vehicle's lane at the last lane_changes call and the time of its last change
        # (−inf: none seen), for the head's rest after a change (TrainConfig.lane_rest).
        self._lane_seen: np.ndarray | None = None
        self._t_seen = -np.inf
        self._changed_at: np.ndarray | None = None
        # Each vehicle's last lane-change decision (−inf: none yet), for a head that decides
        # every TrainConfig.lane_decision_interval s, at the vehicle's own phase from its first step.
        self._decided_at: np.ndarray | None = None
        # The expected number of learned lane-change requests so far, summed over the vehicles
        # and steps (each step's, or decision's, left and right probabilities where the safety rule passes the
        # side and the simulator takes a request, FollowerState.lane_change_ready): the count's
        # compensator, whose mean is the count's (a second estimate of the rate, not a more
        # precise one: the path after a change moves it as much as the count).
        self.expected_lane_changes = 0.0
        self.driver_index = np.asarray(driver_index, dtype=np.int64)
        self.sample = sample
        self.rng = rng
        self.history = int(model.config.history)
        self._past: deque[FollowerState] = deque(maxlen=self.history + 1)
        # The mean action runs on plain tensors with the weights copied once (the modules'
        # per-call overhead dominates a forward over a few dozen rows); sampling goes through act.
        self._mean_action = None if sample else MeanPolicy(model, self.driver_index if model.uses_styles else None)

    def __call__(self, state: FollowerState) -> np.ndarray:
        if not self._past:
            # Before the episode began, the first row stands in for earlier rows (as in training).
            self._past.extend([state] * (self.history + 1))
        else:
            self._past.appendleft(state)
        rows = list(self._past)
        if self.history:
            speed = np.stack([s.speed for s in rows], axis=1)
            gap = np.stack([s.gap for s in rows], axis=1)
            leader = np.stack([s.leader_speed for s in rows], axis=1)
        else:
            speed, gap, leader = state.speed, state.gap, state.leader_speed
        features = features_from_arrays(np.nan_to_num(speed), gap, leader)
        self._features = features
        if self._mean_action is not None:
            return self._mean_action(features)
        with one_thread():
            return self.model.act(features, self.driver_index, sample=self.sample, rng=self.rng)


    def lane_changes(self, state: FollowerState) -> np.ndarray | None:
        """The learned lane-change decisions (+1 left, −1 right, 0 keep) for ``state``, whose
        accelerations were just asked for (the same observation), drawn with ``lane_rng``
        (:meth:`StyleBCModel.decide_lane_changes`); None without the head or the neighbours."""
        if self.lane_rng is None or state.neighbours is None or self._features is None:
            return None
        lanes = lane_features_from_arrays(np.column_stack([state.neighbours[c] for c in LANE_INPUT_COLUMNS]))
        lane = np.asarray(state.lane)
        # New vehicles, or a controller driving a new episode (its clock restarts): no history.
        if self._lane_seen is None or len(lane) != len(self._lane_seen) or state.t < self._t_seen:
            self._changed_at = np.full(len(lane), -np.inf)
            self._decided_at = np.full(len(lane), -np.inf)
        else:
            # The change started at the step before the one that shows the new lane (the table's
            # lane_change row, from which training counts the rest).
            self._changed_at[lane != self._lane_seen] = self._t_seen
        self._lane_seen, self._t_seen = lane.copy(), state.t
        since_decision = state.t - self._decided_at
        with one_thread():
            probs = self.model.lane_change_probs(self._features, lanes, self.driver_index if self.model.uses_styles else None,
                                                 since_change=state.t - self._changed_at, since_decision=since_decision)
        self._decided_at[self.model.lane_decision_due(since_decision)] = state.t
        expected = probs[:, 1] + probs[:, 2]
        if not self.model.config.lane_safety:  # a head trained without the rule: its refused draws count nothing
            safe = safe_sides(state.neighbours, state.speed)
            expected = probs[:, 1] * safe["left"] + probs[:, 2] * safe["right"]
        if state.lane_change_ready is not None:  # a draw the simulator would not take counts nothing
            expected = expected * state.lane_change_ready
        self.expected_lane_changes += float(expected.sum())
        return safe_lane_requests(draw_lane_changes(probs, self.lane_rng), state.neighbours, state.speed)


def episode_controller(model, driver_index: np.ndarray, ep_seed: int, *, sample: bool = False,
                       replay: int | None = None) -> PolicyController:
    """The controller of one rollout with episode seed ``ep_seed``: its action draws (with
    ``sample``) and its lane-change draws each from a stream of that seed, so the same episode
    draws the same in every simulator (``drive``, ``crosscheck``). ``replay``: other lane-change
    draws for the same episode, one stream per number (None: the episode's own)."""
    lane_seed = [ep_seed, 2] if replay is None else [ep_seed, 2, replay]
    return PolicyController(model, driver_index, sample=sample, rng=np.random.default_rng([ep_seed, 1]),
                            lane_rng=np.random.default_rng(lane_seed))


def choose_drivers(model, *, driver: str | None = None, style: str | None = None, all_drivers: bool = False) -> list[str]:
    """The driver ids to drive: one driver, a style's drivers, or all."""
    if sum(x is not None and x is not False for x in (driver, style, all_drivers or None)) != 1:
        raise DriverstyleError("choose exactly one of --driver ID, --style NAME or --all")
    if driver is not None:
        # A driver the model does not know drives by the population policy (see StyleBCModel.lookup).
        return [str(driver)]
    if style is not None:
        chosen = [d for d in model.driver_ids if model.driver_styles.get(d) == style]
        if not chosen:
            known = sorted({s for s in model.driver_styles.values() if s})
            raise UnknownDriverError(f"the model knows no driver of style {style!r}; its styles: {', '.join(known) or 'none'}")
        return chosen
    return list(model.driver_ids)


def _with_controlled(spec: EpisodeSpec, idm: IDMParams, n_controlled: int) -> tuple[EpisodeSpec, tuple[str, ...]]:
    """The ego (with vType ``idm``) and the ``n_controlled - 1`` background vehicles nearest to it."""
    ego = spec.vehicles[0]
    vehicles = [replace(ego, idm=idm), *spec.vehicles[1:]]
    others = sorted(
        (v for v in vehicles if v.role == "background"), key=lambda v: abs(v.position - ego.position)
    )[: max(0, n_controlled - 1)]
    tracked = ("ego", *(v.vehicle_id for v in others))
    return EpisodeSpec(spec.seed, spec.duration, spec.step_length, tuple(vehicles)), tracked


@dataclass
class DriveResult:
    table: pd.DataFrame
    collisions: int  # controlled vehicles that collided
    # Per ego driver, the learned lane-change requests its episodes' controllers expected
    # (PolicyController.expected_lane_changes, over every vehicle an episode controlled); empty
    # for the experts and for a model without the lane-change head.
    expected_lane_changes: dict[str, float] = field(default_factory=dict)


def _label(rows: pd.DataFrame, who: dict[str, str], model, k: int, scenario, seed: int) -> pd.DataFrame:
    # A background vehicle's episode names the simulation's ego driver too: with more controlled
    # vehicles than drivers, a driver drives vehicles of several drivers' simulations, whose
    # vehicle ids can coincide.
    ego = who["ego"]
    rows.insert(0, "episode_id", [f"{who[v]}/ep{k:03d}/{v}" if v == "ego" else f"{who[v]}/ep{k:03d}/{ego}:{v}" for v in rows["vehicle"]])
    rows.insert(0, "driver_id", [who[v] for v in rows["vehicle"]])
    rows["style"] = [model.driver_styles.get(who[v]) or "" for v in rows["vehicle"]]
    rows["source"] = "sumo"
    rows["scenario"] = scenario.name
    rows["reference_speed"] = scenario.speed_limit  # m/s, the road's limit (driverstyle.desired_speed)
    rows["seed"] = seed
    return rows


def seed_index(model, driver_id: str) -> int:
    """The driver's place in the model, or for a driver it does not know a number drawn from its
    id (stable across runs and models), to derive its episodes' seeds from."""
    index = int(model.lookup([driver_id])[0])
    if index >= 0:
        return index
    return int.from_bytes(hashlib.sha256(str(driver_id).encode()).digest()[:4], "little") % 2**31


def population_drivers(model, drivers) -> list[str]:
    """Those of ``drivers`` that a style model does not know: it drives them by its population
    (target) policy. Empty for a model without per-driver input."""
    if not model.uses_styles:
        return []
    return [str(d) for d, i in zip(drivers, model.lookup(drivers)) if i < 0]


def rollout_episodes(model, drivers: list[str], sc, *, episodes: int, duration: float, seed: int,
                     lane_change: Mapping[str, LaneChangeParams | None] | None = None):
    """(driver id, episode number, seed, ego IDM, spec) of every rollout; the seeds depend on the
    driver's place in the model, so a driver meets the same traffic whoever else is driven.
    ``lane_change`` gives drivers MOBIL's parameters for a SUMO-driven ego (the traffic drawn is
    the same with or without them)."""
    lane_change = lane_change or {}
    for driver_id in drivers:
        d_index = seed_index(model, driver_id)
        truth = model.idm_params.get(driver_id)
        idm = IDMParams.from_columns(truth) if truth else POLICY_VTYPE_IDM
        for k in range(episodes):
            ep_seed = episode_seed(seed, d_index, k)
            spec = sc.sample_episode(np.random.default_rng(ep_seed), ego_idm=idm, duration=duration, seed=ep_seed,
                                     ego_lane_change=lane_change.get(driver_id))
            yield driver_id, k, ep_seed, idm, spec


def checked_scenario(model, scenario: str, duration: float, episodes: int, controlled: int):
    if episodes < 1 or controlled < 1:
        raise DriverstyleError(f"episodes and controlled must be ≥ 1, got {episodes} and {controlled}")
    sc = load_scenario(scenario)
    duration = sc.check_duration(duration)
    if abs(model.dt - sc.step_length) > 1e-9:
        raise DriverstyleError(f"the model was trained at dt = {model.dt} s but scenario {sc.name} steps {sc.step_length} s")
    return sc, duration


def drive(
    model,
    *,
    driver: str | None = None,
    style: str | None = None,
    all_drivers: bool = False,
    scenario: str = DEFAULT_SCENARIO,
    episodes: int = 5,
    duration: float = 20.0,
    seed: int = 1,
    controlled: int = 1,
    sample: bool = False,
    progress: bool = True,
) -> DriveResult:
    """Roll the chosen drivers out in ``scenario``: ``episodes`` each, seeds derived from ``seed``.

    With ``controlled > 1`` each simulation also hands the nearest background vehicles to the
    policy, the drivers cycling through the chosen ones; every controlled vehicle is an episode.
    """
    sc, duration = checked_scenario(model, scenario, duration, episodes, controlled)
    drivers = choose_drivers(model, driver=driver, style=style, all_drivers=all_drivers)
    frames, collisions, expected = [], 0, {}
    with SumoSim(sc) as sim, tqdm(total=len(drivers) * episodes, desc="drive", unit="episode", disable=None if progress else True) as bar:
        for driver_id, k, ep_seed, idm, spec in rollout_episodes(model, drivers, sc, episodes=episodes, duration=duration, seed=seed):
            spec, tracked = _with_controlled(spec, idm, controlled)
            # The ego is the chosen driver; further controlled vehicles cycle through the others.
            d_pos = drivers.index(driver_id)
            ids = [drivers[(d_pos + j) % len(drivers)] for j in range(len(tracked))]
            index = model.lookup(ids)
            controller = episode_controller(model, index, ep_seed, sample=sample)
            rows = run_episode(sim, spec, tracked=tracked, controller=controller)
            if controller.lane_rng is not None:
                expected[driver_id] = expected.get(driver_id, 0.0) + controller.expected_lane_changes
            collisions += int(rows.groupby("vehicle")["collision"].any().sum())
            frames.append(_label(rows, dict(zip(tracked, ids)), model, k, sc, ep_seed).drop(columns="vehicle"))
            bar.update()
    return DriveResult(pd.concat(frames, ignore_index=True), collisions, expected)


def drive_experts(
    model, drivers: list[str], *, scenario: str = DEFAULT_SCENARIO, episodes: int = 5, duration: float = 20.0, seed: int = 1,
    lane_change: Mapping[str, LaneChangeParams | None] | None = None,
) -> DriveResult:
    """The same episodes as :func:`drive`, the ego driven by SUMO's IDM with each driver's true
    parameters (those the model kept from its ``generate`` table): the reference a clone meets.
    In a scenario where the ego may change lanes, ``lane_change`` gives each driver's true MOBIL
    parameters (:func:`~driverstyle.lanes.lane_change_params` of the table; a driver without
    them keeps its lane), so the experts change lanes in the clones' traffic."""
    sc, duration = checked_scenario(model, scenario, duration, episodes, 1)
    missing = [d for d in drivers if d not in model.idm_params]
    if missing:
        raise DriverstyleError(f"the model does not know the true IDM parameters of {', '.join(missing[:5])}")
    frames, collisions = [], 0
    with SumoSim(sc) as sim:
        for driver_id, k, ep_seed, _, spec in rollout_episodes(model, drivers, sc, episodes=episodes, duration=duration, seed=seed,
                                                               lane_change=lane_change):
            rows = run_episode(sim, spec)
            collisions += int(rows["collision"].any())
            frames.append(_label(rows, {"ego": driver_id}, model, k, sc, ep_seed).drop(columns="vehicle"))
    return DriveResult(pd.concat(frames, ignore_index=True), collisions)
