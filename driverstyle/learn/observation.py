"""The policy's observation: a pure function of trajectory-table rows.

One row gives ``[speed, min(gap, 200), leader_speed − speed, has_leader]`` (m/s, m, m/s, 0/1).
With ``history = H`` the features of the H previous rows of the same episode follow, newest
first, the episode's first row standing in for rows before the episode began. Tables and
simulator controllers share :func:`features_from_arrays`, so the policy sees the same numbers
whichever simulator or dataset produced the rows.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from driverstyle.types import (
    GAP_RANGE, LANE_CHANGE_COLUMN, LANE_SIDES, NEIGHBOUR_ROLES, TableError, lane_exists_column, neighbour_gap_column,
    neighbour_speed_column,
)

#: Per-row feature names, in order; a history repeats them for each earlier row.
FEATURE_NAMES: tuple[str, ...] = ("speed", "gap", "relative_speed", "has_leader")
_ROW_COLUMNS = ("speed", "gap", "leader_speed")
_BLOCK_ROWS = 65536  # rows per block when building observations of a whole table


def n_features(history: int = 0) -> int:
    """Length of one observation with ``history`` previous rows."""
    return len(FEATURE_NAMES) * (history + 1)


def features_from_arrays(speed, gap, leader_speed) -> np.ndarray:
    """Observations of many vehicles at once, float32 of shape ``(n, n_features(H))``.

    Each argument is shape ``(n,)`` (no history) or ``(n, H + 1)`` where column ``j`` is ``j``
    steps back: speed m/s, gap m bumper to bumper, leader_speed m/s. A NaN gap or leader speed,
    or a gap beyond :data:`GAP_RANGE`, means no leader: the gap reads 200 m and the relative speed 0.
    """
    speed = np.asarray(speed, dtype=np.float64)
    gap = np.asarray(gap, dtype=np.float64)
    leader_speed = np.asarray(leader_speed, dtype=np.float64)
    if not speed.shape == gap.shape == leader_speed.shape or speed.ndim not in (1, 2):
        raise TableError(
            f"speed, gap and leader_speed must share a shape (n,) or (n, history+1); got {speed.shape}, {gap.shape}, {leader_speed.shape}"
        )
    with np.errstate(invalid="ignore"):  # NaN comparisons are the "no leader" case
        has_leader = np.isfinite(leader_speed) & (gap <= GAP_RANGE)
    per_row = np.stack(
        [
            speed,
            np.where(has_leader, gap, GAP_RANGE),
            np.where(has_leader, leader_speed - speed, 0.0),
            has_leader.astype(np.float64),
        ],
        axis=-1,
    )
    return per_row.reshape(len(speed), -1).astype(np.float32)


#: The lane-change head's classes, in the order of its outputs, as ``lane_change`` values:
#: keep (0), left (+1), right (−1).
LANE_CLASSES: tuple[int, ...] = (0, 1, -1)
#: The lane-change head's own inputs (besides the car-following observation), table columns in
#: order: per side and role the neighbour's gap (m) and relative speed (m/s), then whether each
#: side's lane exists.
LANE_INPUT_COLUMNS: tuple[str, ...] = (
    *(name for side in LANE_SIDES for role in NEIGHBOUR_ROLES
      for name in (neighbour_gap_column(side, role), neighbour_speed_column(side, role))),
    *(lane_exists_column(side) for side in LANE_SIDES),
)


def draw_lane_changes(probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One decision per row of ``probs`` (n × 3 over :data:`LANE_CLASSES`): −1 right, 0 keep,
    +1 left (int64), by one uniform draw of ``rng`` per row."""
    u = rng.random(len(probs))
    choice = (u[:, None] >= np.cumsum(probs, axis=1)).sum(axis=1).clip(max=len(LANE_CLASSES) - 1)
    return np.asarray(LANE_CLASSES, dtype=np.int64)[choice]


def per_decision_probs(probs: np.ndarray, due: np.ndarray, steps: float) -> np.ndarray:
    """Per-step probabilities ``probs`` (n × 3 over :data:`LANE_CLASSES`) as those of one
    decision every ``steps`` steps (:func:`decision_steps`), on the rows where a decision is
    ``due`` (elsewhere keep, 1). A driver who decides once per
    interval at a phase the table does not show starts a change at a given step with the
    probability of its decision falling there (1 / steps) times that of deciding to change: so
    the head's per-step change probabilities × steps, their sum capped at 1, are the decision's."""
    change = probs[:, 1:] * steps * np.asarray(due, dtype=bool)[:, None]
    total = change.sum(axis=1, keepdims=True)
    change = np.where(total > 1.0, change / np.maximum(total, 1e-300), change)
    return np.column_stack([1.0 - change.sum(axis=1), change])


def lane_features_from_arrays(neighbours: np.ndarray) -> np.ndarray:
    """The lane-change head's inputs, float32 ``(n, 10)``, from ``neighbours`` ``(n, 10)``: the
    table's values in :data:`LANE_INPUT_COLUMNS` order (gap m, relative speed m/s, NaN where the
    lane or the neighbour is absent; then the lane-exists flags). A NaN or beyond-GAP_RANGE gap
    reads 200 m with relative speed 0 (no neighbour), as the car-following ``gap`` does; a
    negative gap (the neighbour alongside) is kept: it says the lane is blocked there."""
    raw = np.asarray(neighbours, dtype=np.float64)
    if raw.ndim != 2 or raw.shape[1] != len(LANE_INPUT_COLUMNS):
        raise TableError(f"lane-change inputs must have shape (n, {len(LANE_INPUT_COLUMNS)}) ({', '.join(LANE_INPUT_COLUMNS)}); got {raw.shape}")
    out = np.empty_like(raw)
    n_pairs = (len(LANE_INPUT_COLUMNS) - len(LANE_SIDES)) // 2
    for k in range(n_pairs):
        gap, speed = raw[:, 2 * k], raw[:, 2 * k + 1]
        with np.errstate(invalid="ignore"):
            present = np.isfinite(gap) & np.isfinite(speed) & (gap <= GAP_RANGE)
        out[:, 2 * k] = np.where(present, gap, GAP_RANGE)
        out[:, 2 * k + 1] = np.where(present, speed, 0.0)
    flags = raw[:, 2 * n_pairs:]
    out[:, 2 * n_pairs:] = np.where(np.isfinite(flags), flags, 0.0) != 0
    return out.astype(np.float32)


def no_neighbour(gap: np.ndarray) -> np.ndarray:
    """``gap`` (m) with the head's "no neighbour" (a gap of GAP_RANGE or more) as NaN."""
    return np.where(gap >= GAP_RANGE, np.nan, gap)


def safe_lane_sides(lane_raw: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """bool ``(n, 2)``, left then right: whether a change to that side passes MOBIL's safety
    criterion (:func:`driverstyle.lane_safety.safe_sides`, the rule every adapter applies to a
    learned decision) on the head's inputs ``lane_raw`` (:func:`lane_features_from_arrays`: a
    200-m gap is no neighbour) at ``speed`` (m/s)."""
    from driverstyle.lane_safety import safe_sides

    raw = np.asarray(lane_raw, dtype=np.float64)
    columns = {}
    for k, name in enumerate(LANE_INPUT_COLUMNS):
        values = raw[:, k]
        if name.endswith("_gap"):
            values = no_neighbour(values)
        columns[name] = values
    for side in LANE_SIDES:  # a neighbour's speed is NaN where it is absent
        for role in NEIGHBOUR_ROLES:
            gap = columns[neighbour_gap_column(side, role)]
            columns[neighbour_speed_column(side, role)] = np.where(np.isnan(gap), np.nan, columns[neighbour_speed_column(side, role)])
    safe = safe_sides(columns, speed)
    return np.column_stack([safe[side] for side in LANE_SIDES])


#: The head's MOBIL inputs (``TrainConfig.lane_incentive``), after its neighbour features: per
#: side, m/s², the change's gain in the vehicle's own acceleration and in its new follower's
#: (MOBIL's incentive terms, Kesting, Treiber & Helbing 2007), by the interaction term of the
#: rule's IDM (:data:`driverstyle.lane_safety.REFERENCE_IDM`; the free-road term is the same
#: before and after a change and cancels). The old follower's term is left out: the table has
#: no column for the follower in the vehicle's own lane.
LANE_INCENTIVE_NAMES: tuple[str, ...] = tuple(f"{side}_{who}_gain" for side in LANE_SIDES for who in ("own", "follower"))
#: m/s²: one interaction term counts at most this (a hard stop), so that a neighbour alongside
#: or at a near-zero gap gives a large but bounded input.
INCENTIVE_BOUND = 9.0
#: m: the changing vehicle's length, which the new follower's present gap to the new leader
#: spans besides the two gaps (unknown to the head: SUMO's default passenger car).
CHANGER_LENGTH = 5.0


def lane_incentive_features(lane_x: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """float32 ``(n, 4)`` in :data:`LANE_INCENTIVE_NAMES` order, from the head's neighbour inputs
    ``lane_x`` (:func:`lane_features_from_arrays`) and the car-following observations ``obs``
    (:func:`features_from_arrays`; its first row's speed, gap, relative speed, has_leader). 0 on a
    side whose lane does not exist."""
    from driverstyle.lane_safety import interaction_braking

    lane, obs = np.asarray(lane_x, dtype=np.float64), np.asarray(obs, dtype=np.float64)
    column = dict(zip(LANE_INPUT_COLUMNS, lane.T))
    speed = obs[:, 0]

    def braking(v, gap, leader_speed):
        return np.minimum(interaction_braking(v, no_neighbour(gap), leader_speed), INCENTIVE_BOUND)

    own = own_lane_gains(lane, speed, no_neighbour(np.where(obs[:, 3] > 0.5, obs[:, 1], GAP_RANGE)), speed + obs[:, 2], no_neighbour)
    out = []
    for side, own_gain in zip(LANE_SIDES, own):
        lead_gap, lag_gap = column[neighbour_gap_column(side, "leader")], column[neighbour_gap_column(side, "follower")]
        lead_speed = speed + column[neighbour_speed_column(side, "leader")]
        lag_speed = speed + column[neighbour_speed_column(side, "follower")]
        # The new follower now follows the new leader across the changer's length and both gaps.
        behind_leader = np.where((lead_gap >= GAP_RANGE) | (lag_gap >= GAP_RANGE), GAP_RANGE, lag_gap + CHANGER_LENGTH + lead_gap)
        follower_gain = np.where(lag_gap >= GAP_RANGE, 0.0,
                                 braking(lag_speed, behind_leader, lead_speed) - braking(lag_speed, lag_gap, speed))
        exists = column[lane_exists_column(side)] > 0.5
        out += [own_gain, np.where(exists, follower_gain, 0.0)]
    return np.column_stack(out).astype(np.float32)


def own_lane_gains(lane_x, speed, gap, leader_speed, none, **idm) -> list:
    """MOBIL's own-acceleration term per side (left, right; m/s², 0 where the lane does not
    exist) of a driver at ``speed`` (m/s): the interaction braking behind the present leader
    (``gap`` m, NaN none; at ``leader_speed`` m/s) less that behind the side's leader, each at
    most :data:`INCENTIVE_BOUND`.
    ``lane_x``: the head's raw neighbour inputs, (n, 10) in :data:`LANE_INPUT_COLUMNS` order;
    ``none`` maps their gaps to NaN where no neighbour is; ``idm``: the IDM's accel, decel,
    tau, min_gap (default the rule's, :data:`driverstyle.lane_safety.REFERENCE_IDM`). numpy
    arrays, or torch tensors for a driver's own IDM."""
    from driverstyle.lane_safety import array_module, interaction_braking

    xp = array_module(speed)
    index = {name: k for k, name in enumerate(LANE_INPUT_COLUMNS)}
    now = interaction_braking(speed, gap, leader_speed, **idm).clip(max=INCENTIVE_BOUND)
    gains = []
    for side in LANE_SIDES:
        lead_gap = lane_x[..., index[neighbour_gap_column(side, "leader")]]
        lead_speed = speed + lane_x[..., index[neighbour_speed_column(side, "leader")]]
        gain = now - interaction_braking(speed, none(lead_gap), lead_speed, **idm).clip(max=INCENTIVE_BOUND)
        gains.append(xp.where(lane_x[..., index[lane_exists_column(side)]] > 0.5, gain, 0.0))
    return gains


def lane_head_inputs(lane_x: np.ndarray, obs: np.ndarray, *, incentive: bool) -> np.ndarray:
    """The head's whole input besides the shared features, float32: the neighbour inputs
    ``lane_x`` and, with ``incentive``, :func:`lane_incentive_features` after them."""
    lane_x = np.asarray(lane_x, dtype=np.float32)
    return np.concatenate([lane_x, lane_incentive_features(lane_x, obs)], axis=1) if incentive else lane_x


def lane_features_from_table(table: pd.DataFrame) -> np.ndarray:
    """The lane-change head's inputs for every row of ``table`` (:func:`lane_features_from_arrays`);
    raises :class:`TableError` naming the missing columns."""
    missing = [c for c in LANE_INPUT_COLUMNS if c not in table.columns]
    if missing:
        raise TableError(f"the table lacks column(s) {', '.join(missing)} that the lane-change head reads; record it with "
                         "'generate --scenario lane_changing' or import it from FCD, NGSIM (--episodes vehicles) or levelX")
    return lane_features_from_arrays(np.column_stack([table[c].to_numpy(dtype=np.float64) for c in LANE_INPUT_COLUMNS]))


#: s: times closer than this to the rest count as at it (float noise of a table's clock).
REST_TOLERANCE = 1e-6
#: s: a driver's rest after a lane change where the training table shows none with two
#: (TrainConfig.lane_rest): SUMO's hold of a requested change (sim.base.LANE_CHANGE_HOLD).
DEFAULT_LANE_REST = 1.0


def decision_due(since_decision: np.ndarray, interval: float | None) -> np.ndarray:
    """bool per vehicle: whether it decides on its lane at this step, ``interval`` s
    (TrainConfig.lane_decision_interval) or more after its last decision (``since_decision``,
    s; inf: none yet). Every step without an interval."""
    if not interval:
        return np.ones(np.shape(since_decision), dtype=bool)
    # Times on a 0.1-s grid differ by float noise: a decision exactly ``interval`` after the last is due.
    return ~(np.asarray(since_decision, dtype=np.float64) < interval - REST_TOLERANCE)


def decision_steps(interval: float, dt: float) -> int:
    """Steps of ``dt`` s from one decision to the next as :func:`decision_due` counts them: the
    first step at or past ``interval`` s, within the same tolerance in seconds (at least 1)."""
    return max(1, math.ceil((interval - REST_TOLERANCE) / dt))


def open_lane_sides(lane_raw: np.ndarray, speed: np.ndarray, since_change: np.ndarray | None, *, safety: bool,
                    rest: float | None) -> np.ndarray | None:
    """bool ``(n, 2)``, left then right: the sides on which the lane-change head may start a
    change, by the rules of its TrainConfig: with ``safety`` where :func:`safe_lane_sides` passes
    it, and not within ``rest`` s of the vehicle's last change (``since_change``, s; None or inf:
    none known). None: no rule closes a side (the lane-exists flags still do)."""
    rested = None
    if rest and since_change is not None:
        # Times on a 0.1-s grid differ by float noise: a change exactly ``rest`` after the last is open.
        rested = ~(np.asarray(since_change, dtype=np.float64) < rest - REST_TOLERANCE)
    if not safety:
        return None if rested is None else np.repeat(rested[:, None], 2, axis=1)
    safe = safe_lane_sides(lane_raw, speed)
    return safe if rested is None else safe & rested[:, None]


def since_lane_change(table: pd.DataFrame) -> np.ndarray:
    """Seconds from each row back to the last lane change its episode started before it (the
    row's own change not counted; inf where the episode started none before), float64."""
    codes, _ = episode_codes(table)
    t = table["t"].to_numpy(dtype=np.float64)
    changed = np.nan_to_num(table[LANE_CHANGE_COLUMN].to_numpy(dtype=np.float64)) != 0
    order = np.lexsort((t, codes))
    c, tt, ch = codes[order], t[order], changed[order]
    # The time of the last change at or before each row (ffill within the episode), then taken
    # from the row before, so that a row's own change does not count.
    stamp = np.where(ch, tt, np.nan)
    last = pd.Series(stamp).groupby(c).ffill().to_numpy()
    before = np.full(len(tt), np.nan)
    same = np.r_[False, c[1:] == c[:-1]]
    before[1:] = np.where(same[1:], last[:-1], np.nan)
    out = np.empty(len(tt))
    out[order] = np.where(np.isnan(before), np.inf, tt - before)
    return out


def shortest_lane_change_interval(table: pd.DataFrame) -> float | None:
    """The shortest time (s) between two lane changes one episode of ``table`` started; None
    where no episode started two."""
    changed = np.nan_to_num(table[LANE_CHANGE_COLUMN].to_numpy(dtype=np.float64)) != 0
    return shortest_interval(since_lane_change(table), changed) if changed.any() else None


def shortest_interval(since: np.ndarray, changed: np.ndarray) -> float | None:
    """:func:`shortest_lane_change_interval` from rows' :func:`since_lane_change` and whether each
    started a change (any subset of a table's rows that keeps its change rows)."""
    gaps = since[changed]
    gaps = gaps[np.isfinite(gaps)]
    return round(float(gaps.min()), 6) if len(gaps) else None


def lane_labels_from_table(table: pd.DataFrame) -> np.ndarray:
    """Class of each row for the lane-change head (index into :data:`LANE_CLASSES`), int64."""
    if LANE_CHANGE_COLUMN not in table.columns:
        raise TableError(f"the table lacks column {LANE_CHANGE_COLUMN} that the lane-change head learns from")
    values = np.sign(np.nan_to_num(table[LANE_CHANGE_COLUMN].to_numpy(dtype=np.float64))).astype(np.int64)
    return np.select([values > 0, values < 0], [1, 2], 0).astype(np.int64)


def has_lane_changes(table: pd.DataFrame) -> bool:
    """Whether ``table`` has a non-trivial ``lane_change`` column (some row starts a lane change)."""
    return LANE_CHANGE_COLUMN in table.columns and bool((np.nan_to_num(table[LANE_CHANGE_COLUMN].to_numpy(dtype=np.float64)) != 0).any())


def episode_codes(table: pd.DataFrame) -> tuple[np.ndarray, pd.DataFrame]:
    """Episode of every row and the episodes' keys.

    An episode is a ``(driver_id, episode_id)`` pair, so two drivers may reuse an episode id.
    Returns ``codes`` (int64 per row, 0..E-1 in order of first appearance) and a DataFrame of E
    rows with columns ``driver_id``, ``episode_id``.
    """
    _require_columns(table, ("driver_id", "episode_id"))
    keys = pd.MultiIndex.from_arrays([table["driver_id"].astype(str), table["episode_id"].astype(str)], names=["driver_id", "episode_id"])
    codes, uniques = pd.factorize(keys)
    return codes.astype(np.int64), pd.DataFrame({"driver_id": uniques.get_level_values(0), "episode_id": uniques.get_level_values(1)})


def history_index(table: pd.DataFrame, history: int) -> np.ndarray:
    """Row positions ``(n, history + 1)``: column ``j`` is the row ``j`` steps back in the same
    episode (by ``t``), clamped to the episode's first row."""
    codes, _ = episode_codes(table)
    _require_columns(table, ("t",))
    n = len(table)
    order = np.lexsort((table["t"].to_numpy(dtype=np.float64), codes))  # episodes contiguous, t ascending
    sorted_codes = codes[order]
    steps = np.arange(n)
    is_first = np.r_[True, sorted_codes[1:] != sorted_codes[:-1]] if n else np.zeros(0, dtype=bool)
    first = np.maximum.accumulate(np.where(is_first, steps, 0))
    lags = np.arange(history + 1)[None, :]
    index = np.empty((n, history + 1), dtype=np.int64)
    # In blocks of rows, so that the (n, history + 1) temporaries stay one block's size.
    for lo in range(0, n, _BLOCK_ROWS):
        block = steps[lo : lo + _BLOCK_ROWS]
        back = block[:, None] - np.minimum(lags, (block - first[block])[:, None])
        index[order[block]] = order[back]
    return index


def features_from_table(table: pd.DataFrame, *, history: int = 0) -> np.ndarray:
    """Observations of every row of a trajectory table, in the table's row order."""
    _require_columns(table, _ROW_COLUMNS)
    columns = [table[c].to_numpy(dtype=np.float64) for c in _ROW_COLUMNS]
    if not history:
        return features_from_arrays(*columns)
    index = history_index(table, history)
    out = np.empty((len(table), n_features(history)), dtype=np.float32)
    # In blocks of rows: the float64 history of every row at once would take ~5× the output's memory.
    for lo in range(0, len(table), _BLOCK_ROWS):
        rows = index[lo : lo + _BLOCK_ROWS]
        out[lo : lo + len(rows)] = features_from_arrays(*(c[rows] for c in columns))
    return out


def _require_columns(table: pd.DataFrame, columns) -> None:
    missing = [c for c in columns if c not in table.columns]
    if missing:
        raise TableError(f"the table lacks column(s) {', '.join(missing)} needed for the policy's observation")
