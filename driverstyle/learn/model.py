"""The trained Style BC / BC model (:class:`StyleBCModel`): the networks and what they know of
the drivers, with ``act`` and the driver look-ups.

The pieces live in their own modules: :mod:`driverstyle.learn.config` (TrainConfig),
:mod:`driverstyle.learn.networks` (policies, IDM prior, losses, safety cap),
:mod:`driverstyle.learn.modelfile` (save/load) and :mod:`driverstyle.learn.inference`
(MeanPolicy). Their public names are re-exported here, where code has always imported them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
import torch

from driverstyle.learn.config import (  # noqa: F401 - re-exported
    ADVERSARIAL_ALGOS, ALGOS, IDM_PRIOR_INIT, PRIORS, STYLED_ALGOS, TABLE_ALGOS, TrainConfig,
)
from driverstyle.learn.networks import (  # noqa: F401 - re-exported
    IDM_PRIOR_DELTA, POPULATION, PRIOR_MIN_GAP, IDMPrior, LaneRows, StyleBCNet, StylePolicy, TargetPolicy, beta_nll,
    blended_policy, bounded, gaussian_nll, idm_prior_accel, lane_log_probs, lane_mask, mlp, row_state, safe_accel, style_errors,
)
from driverstyle.learn.observation import (
    FEATURE_NAMES, LANE_CLASSES, LANE_INPUT_COLUMNS, draw_lane_changes, episode_codes, features_from_table, lane_features_from_table, lane_labels_from_table,
    decision_due, decision_steps, open_lane_sides, per_decision_probs, since_lane_change,
)
from driverstyle.types import DriverstyleError, UnknownDriverError


@dataclass(frozen=True, kw_only=True, eq=False)
class StyleBCModel:
    """A trained Style BC or BC policy and what it knows about the drivers it learned from.

    ``driver_rows[i]`` is the row of C that drives ``driver_ids[i]``: the driver's own vector
    when driver ids were known, the vector most of its episodes chose (Eq. 6) with ``n_styles``.
    """

    algo: str  # one of ALGOS
    config: TrainConfig
    net: StyleBCNet
    driver_ids: list[str]
    driver_rows: np.ndarray  # int, one per driver id
    driver_styles: dict[str, str | None]  # majority of the table's ``style`` column per driver
    dt: float  # s, the table's time step
    idm_params: dict[str, dict[str, float]]  # driver id → its ``idm_*`` columns, when the table had them
    episode_rows: dict[tuple[str, str], int] = field(default_factory=dict)  # n_styles only: (driver_id, episode_id) → row of C
    # Per driver, how far its action moves from the population (target) policy's towards its own
    # style policy's: a = a_target + w·(a_style − a_target). 1 for a driver with plenty of data;
    # less for one with little (shrinkage, see train.py); a driver the model does not know is
    # driven by the population policy (w = 0). None: 1 for every driver.
    driver_weights: np.ndarray | None = None
    #: sha256 of the training table (driverstyle.table.table_sha256); None for files written before it was kept.
    table_sha256: str | None = None
    finetune_config: dict | None = None  # the closed-loop fine-tuning's settings, when it had one
    #: m/s, V_ref: the speed limit of the road the training table was recorded on (its
    #: ``reference_speed`` column, when one value for all rows), which simulate's speed-limit
    #: transfer is relative to (driverstyle.desired_speed). None: unknown (older files, tables without it).
    reference_speed: float | None = None

    def __post_init__(self) -> None:
        if self.driver_weights is None:
            object.__setattr__(self, "driver_weights", np.ones(len(self.driver_ids)))
        weights = np.asarray(self.driver_weights, dtype=np.float64)
        if weights.shape != (len(self.driver_ids),) or not np.all((weights >= 0) & (weights <= 1)):
            raise DriverstyleError(f"driver_weights must be one value in [0, 1] per driver ({len(self.driver_ids)}); got shape {weights.shape}")
        object.__setattr__(self, "driver_weights", weights)
        if self.reference_speed is not None and not (math.isfinite(self.reference_speed) and self.reference_speed > 0):
            raise DriverstyleError(f"reference_speed={self.reference_speed!r} must be a positive speed in m/s, or None")

    @property
    def uses_styles(self) -> bool:
        """Whether the policy takes a style vector (stylebc, infogail) or not (bc, gail)."""
        return self.algo in STYLED_ALGOS

    @property
    def n_features(self) -> int:
        return int(self.net.obs_mean.numel())

    @property
    def n_styles(self) -> int:
        """N, the rows of the style table (0 for bc)."""
        return 0 if self.net.style_table is None else int(self.net.style_table.num_embeddings)

    @property
    def style_vectors(self) -> np.ndarray:
        """The style table C, float32 N×d (0×d for bc)."""
        if self.net.style_table is None:
            return np.zeros((0, self.config.style_dim), dtype=np.float32)
        return self.net.style_table.weight.detach().cpu().numpy().copy()

    def driver_index(self, driver_id: str) -> int:
        """Position of ``driver_id`` in :attr:`driver_ids`."""
        try:
            return self.driver_ids.index(str(driver_id))
        except ValueError:
            shown = ", ".join(self.driver_ids[:20]) + (", …" if len(self.driver_ids) > 20 else "")
            raise UnknownDriverError(f"unknown driver {driver_id!r}; the model knows {len(self.driver_ids)}: {shown}") from None

    def knows(self, driver_id: str) -> bool:
        """Whether the model has a style vector of its own for ``driver_id``."""
        return str(driver_id) in self._positions

    @property
    def _positions(self) -> dict[str, int]:
        cached = self.__dict__.get("_position_cache")
        if cached is None or len(cached) != len(self.driver_ids):
            cached = {d: i for i, d in enumerate(self.driver_ids)}
            self.__dict__["_position_cache"] = cached
        return cached

    def lookup(self, driver_ids) -> np.ndarray:
        """Index of each id in :attr:`driver_ids`, :data:`POPULATION` (−1) for a driver the model
        does not know (driven by the population policy)."""
        positions = self._positions
        return np.array([positions.get(str(d), POPULATION) for d in driver_ids], dtype=np.int64)

    def checked_index(self, driver_index, n: int) -> np.ndarray:
        """``driver_index`` (per row, or one for all) as ``n`` driver indices; raises
        :class:`UnknownDriverError` for an index the model does not have."""
        index = np.broadcast_to(np.asarray(driver_index, dtype=np.int64), (n,))
        if len(index) and (index.min() < POPULATION or index.max() >= len(self.driver_ids)):
            outside = index[(index < POPULATION) | (index >= len(self.driver_ids))]
            raise UnknownDriverError(f"driver index {int(outside[0])} is outside 0..{len(self.driver_ids) - 1} (the model knows {len(self.driver_ids)} drivers; {POPULATION} is the population)")
        return index

    def blend(self, driver_index, n: int) -> tuple[torch.Tensor | None, np.ndarray]:
        """Rows of C and blend weights (see :attr:`driver_weights`) for ``n`` vehicles: ``(None,
        zeros)`` without styles; a :data:`POPULATION` index takes weight 0."""
        if driver_index is None or not self.uses_styles:
            return None, np.zeros(n)
        index = self.checked_index(driver_index, n)
        known = index >= 0
        safe = np.where(known, index, 0)
        return torch.as_tensor(self.driver_rows[safe]), np.where(known, self.driver_weights[safe], 0.0)

    def act(self, features: np.ndarray, driver_index: np.ndarray | int | None = None, sample: bool = False, rng: np.random.Generator | None = None) -> np.ndarray:
        """Accelerations (m/s², float64, one per row of ``features``) in one forward pass.

        ``driver_index`` (per row, or one for all) picks each vehicle's driver; None, a
        :data:`POPULATION` index or a model without styles (bc, gail) uses the style-free target
        policy (for infogail: its BC start). The mean action unless ``sample``, which draws
        from the policy's Gaussian with ``rng``; either way capped by :func:`safe_accel` when the
        model was trained with ``safety``.
        """
        obs = self.observations(features)
        rows, weights = self.blend(driver_index, len(obs))
        device = self.net.obs_mean.device
        with torch.no_grad():
            x = self.net.normalise_obs(torch.from_numpy(obs).to(device))
            mean, log_std = blended_policy(self.net, x, rows, torch.as_tensor(weights, dtype=x.dtype))
            if sample:
                rng = rng if rng is not None else np.random.default_rng()
                noise = torch.as_tensor(rng.standard_normal(len(obs)), dtype=mean.dtype, device=device)
                mean = mean + noise * log_std.exp()
            accel = (mean * self.net.act_std + self.net.act_mean).cpu().numpy().astype(np.float64)
        return self.cap(obs, accel)

    @property
    def has_lane_head(self) -> bool:
        """Whether the model decides lane changes too (trained on a table with lane changes)."""
        return self.net.has_lane_head

    def lane_change_probs(self, features: np.ndarray, lane_features: np.ndarray, driver_index: np.ndarray | int | None = None, *,
                          since_change: np.ndarray | None = None, since_decision: np.ndarray | None = None,
                          rule_inputs: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Probabilities (float64, (n, 3)) of keep / left / right (:data:`LANE_CLASSES`) at this
        step, one row per vehicle: ``features`` as for :meth:`act`, ``lane_features`` the
        :func:`~driverstyle.learn.observation.lane_features_from_arrays` of the same vehicles.
        Calibrated: the training's class weights are divided out, so they are per-step
        probabilities at the table's time step :attr:`dt`. A side whose lane does not exist has
        probability 0, and so has one the config's rules close: MOBIL's safety criterion
        (``lane_safety``) and, given ``since_change`` (s since each vehicle's last lane change;
        inf: none), the rest after a change (``lane_rest``). With the config's
        ``lane_decision_interval`` and ``since_decision`` (s since each vehicle's last decision;
        inf: none yet), they are a decision's where one is due (:meth:`lane_decision_due`; the
        controller then sets the vehicle's decision time) and keep between two
        (:func:`~driverstyle.learn.observation.per_decision_probs`). ``rule_inputs`` (lane features as
        ``lane_features``, and speeds, m/s): what the safety rule judges instead of the head's own
        inputs, where the two differ (``simulate``'s speed-limit transfer: the head sees the
        scaled world, the rule the real one, as the adapter's check after it does, so that the
        head offers only changes that can be made). ``driver_index`` as for
        :meth:`act`; a driver with a blend weight below 1 mixes its probabilities with the
        population's by that weight."""
        if not self.has_lane_head:
            raise DriverstyleError(f"this {self.algo} model has no lane-change head: train it on a table with lane changes "
                                   "(generate --scenario lane_changing, or an import with the lane-change columns)")
        obs = self.observations(features)
        raw = np.asarray(lane_features, dtype=np.float32)
        raw = raw[None, :] if raw.ndim == 1 else raw
        if raw.shape != (len(obs), len(LANE_INPUT_COLUMNS)):
            raise DriverstyleError(f"lane_features must have shape ({len(obs)}, {len(LANE_INPUT_COLUMNS)}) ({', '.join(LANE_INPUT_COLUMNS)}); got {np.shape(lane_features)}")
        rows, weights = self.blend(driver_index, len(obs))
        net = self.net
        with torch.no_grad():
            x = net.normalise_obs(torch.from_numpy(obs))
            lane_raw = torch.from_numpy(raw)
            sides = self._open_sides(raw, obs, since_change, rule_inputs)
            lane_x, mask = net.lane_x(raw, obs), lane_mask(lane_raw, sides=None if sides is None else torch.from_numpy(sides))
            probs = lane_log_probs(net.target.lane_logits(net.target.shared(x), lane_x, obs=x), mask, net.lane_log_weights).exp()
            if rows is not None and net.style is not None and (weights > 0).any():
                c = net.style_table(rows)
                style = lane_log_probs(net.style.lane_logits(net.style.shared(x), lane_x, c, obs=x), mask, net.lane_log_weights).exp()
                probs = probs + torch.as_tensor(weights, dtype=probs.dtype)[:, None] * (style - probs)
        probs = probs.numpy().astype(np.float64)
        if since_decision is not None and self.config.lane_decision_interval:
            since = np.atleast_1d(np.asarray(since_decision, dtype=np.float64))
            if since.shape != (len(obs),) or np.isnan(since).any():
                raise DriverstyleError(f"since_decision must be {len(obs)} times in s, none NaN (inf: no decision yet); "
                                       f"got shape {since.shape}, {int(np.isnan(since).sum())} NaN")
            steps = decision_steps(self.config.lane_decision_interval, self.dt)
            probs = per_decision_probs(probs, self.lane_decision_due(since), steps)
        return probs

    def lane_decision_due(self, since_decision: np.ndarray) -> np.ndarray:
        """bool per vehicle: whether it decides on its lane at this step, ``since_decision`` s
        after its last decision (inf: none yet); every step without a ``lane_decision_interval``
        (:func:`~driverstyle.learn.observation.decision_due`)."""
        return decision_due(np.atleast_1d(np.asarray(since_decision, dtype=np.float64)), self.config.lane_decision_interval)

    def decide_lane_changes(self, features: np.ndarray, lane_features: np.ndarray, driver_index: np.ndarray | int | None = None, *,
                            rng: np.random.Generator, since_change: np.ndarray | None = None,
                            since_decision: np.ndarray | None = None,
                            rule_inputs: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """One lane-change decision per vehicle for this step: −1 right, 0 keep, +1 left (int64),
        drawn from :meth:`lane_change_probs` with ``rng`` (seeded by the caller). A draw, not the
        argmax: a lane change is a rare event of a few per cent per step (or decision) at most, so
        the argmax would nearly always keep the lane, while the draw reproduces the learned rate
        (call it once per :attr:`dt` of simulated time, with ``since_decision`` where the config
        has a ``lane_decision_interval``); ``since_change``, ``since_decision`` and
        ``rule_inputs`` as there."""
        return draw_lane_changes(self.lane_change_probs(features, lane_features, driver_index, since_change=since_change,
                                                        since_decision=since_decision, rule_inputs=rule_inputs), rng)

    def _open_sides(self, lane_raw: np.ndarray, obs: np.ndarray, since_change: np.ndarray | None,
                    rule_inputs: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray | None:
        """The sides the head may choose by its config's rules (``lane_safety``, ``lane_rest``;
        :func:`open_lane_sides`), judged on ``rule_inputs`` where given, else on the head's own
        inputs (the current speed is the observation's first column); None: every side whose lane
        exists."""
        if rule_inputs is None:
            lanes, speed = lane_raw, obs[:, 0]
        else:  # one vehicle's may come as a row and a number, as its lane features may
            lanes, speed = np.asarray(rule_inputs[0], dtype=np.float32), np.atleast_1d(np.asarray(rule_inputs[1], dtype=float))
            lanes = lanes[None, :] if lanes.ndim == 1 else lanes
        if lanes.shape != lane_raw.shape or np.shape(speed) != (len(lane_raw),):
            raise DriverstyleError(f"rule_inputs must be lane features of shape {lane_raw.shape} and {len(lane_raw)} speeds; "
                                   f"got {lanes.shape} and {np.shape(speed)}")
        return open_lane_sides(lanes, speed, since_change, safety=self.config.lane_safety, rest=self.config.lane_rest)

    def observations(self, features) -> np.ndarray:
        """``features`` as the float32 (n, n_features) array the policy takes (one row: one vehicle)."""
        obs = np.asarray(features, dtype=np.float32)
        obs = obs[None, :] if obs.ndim == 1 else obs  # one vehicle
        if obs.ndim != 2 or obs.shape[1] != self.n_features:
            raise DriverstyleError(f"features must have {self.n_features} columns ({', '.join(FEATURE_NAMES)} × {self.config.history + 1} rows); got shape {np.shape(features)}")
        return obs

    def cap(self, features: np.ndarray, accel: np.ndarray) -> np.ndarray:
        """``accel`` capped by :func:`safe_accel` on the current rows of ``features`` (with ``safety``)."""
        if not self.config.safety:
            return accel
        bound = safe_accel(*row_state(np.asarray(features, dtype=np.float64)), dt=self.dt, decel=self.config.safe_decel, reaction=self.config.safe_reaction)
        return np.maximum(np.minimum(accel, bound), -self.config.max_decel)

    def act_rows(self, table: pd.DataFrame, driver_id: str | None) -> np.ndarray:
        """Open-loop accelerations (m/s²) on a table's rows, as driver ``driver_id`` (ignored by
        bc; a driver the model does not know takes the population policy)."""
        index = None if not self.uses_styles or driver_id is None else self.lookup([driver_id])[0]
        return self.act(features_from_table(table, history=self.config.history), index)

    def episode_errors(self, table: pd.DataFrame, *, metric: str = "nll") -> pd.DataFrame:
        """Mean error of every episode of ``table`` under every style vector (Eq. 6's criterion).

        Index: (driver_id, episode_id); columns: rows 0..N-1 of C. "nll": Gaussian negative
        log-likelihood of the recorded accel, nats per row; "mse": squared error of the mean
        action, (m/s²)². Lower is better.
        """
        if self.net.style is None:
            raise DriverstyleError(f"a {self.algo} model has no style vectors to compare episodes with; train with --algo stylebc")
        codes, keys = episode_codes(table)
        accel = table["accel"].to_numpy(dtype=np.float32)
        known = np.isfinite(accel)
        obs_raw = features_from_table(table, history=self.config.history)[known]
        obs = self.net.normalise_obs(torch.as_tensor(obs_raw))
        act = (torch.as_tensor(accel[known]) - self.net.act_mean) / self.net.act_std
        lane = None
        if self.has_lane_head:  # the joint likelihood, as in training (the table must carry the lane-change columns)
            raw = lane_features_from_table(table)[known]
            lane = LaneRows.of(self.net, raw, obs_raw, lane_labels_from_table(table)[known], self._open_sides(raw, obs_raw, since_lane_change(table)[known]))
        errors = style_errors(self.net.style, self.net.style_table.weight, obs, act, torch.as_tensor(codes[known]), len(keys), metric=metric, lane=lane)
        # Back to physical units: log-density gains log(act_std), squared error scales by act_std².
        errors = errors + torch.log(self.net.act_std) if metric == "nll" else errors * self.net.act_std**2
        return pd.DataFrame(errors.numpy(), index=pd.MultiIndex.from_frame(keys), columns=range(self.n_styles))

    def select_styles(self, table: pd.DataFrame) -> pd.Series:
        """Eq. 6: the row of C with the highest likelihood for each episode of ``table``."""
        errors = self.episode_errors(table)
        return pd.Series(errors.to_numpy().argmin(axis=1), index=errors.index, name="style_row")



# Re-exported last: the model file and the inference policy build on StyleBCModel.
from driverstyle.learn.inference import MeanPolicy  # noqa: E402,F401
from driverstyle.learn.modelfile import FORMAT_TAG, FORMAT_VERSION, load, save  # noqa: E402,F401
