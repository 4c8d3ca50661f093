"""The lane-change columns of the trajectory table, computed one way for every source.

A lane-change decision weighs the lanes beside the ego: on each side whether the lane is there,
and the gap and relative speed to the vehicle that would lead it there and the one that would
follow it (:data:`~driverstyle.types.NEIGHBOUR_COLUMNS`). SUMO episodes (``generate --scenario
lane_changing``), SUMO FCD, NGSIM full files and levelX drone data all give positions of every
vehicle per time step, and :func:`neighbour_features` turns those into the columns, with the
conventions of docs/ARCHITECTURE.md:

- the leader on a side is the first vehicle there whose front bumper is at or ahead of the
  ego's, the follower the last at or behind it (the neighbours MOBIL weighs, found with the same
  :class:`~driverstyle.sim.base.LaneIndex`);
- gaps are bumper to bumper (m): leader rear − ego front, ego rear − follower front; negative
  when the two overlap along the road (the neighbour is alongside);
- relative speed = neighbour speed − ego speed (m/s);
- both NaN when the lane is not there or has no such vehicle within
  :data:`~driverstyle.types.GAP_RANGE` (the table's ``gap``/``leader_speed`` convention).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from driverstyle.sim.base import LaneIndex
from driverstyle.types import (
    GAP_RANGE, LANE_SIDES, lane_exists_column, neighbour_gap_column, neighbour_speed_column,
)


def neighbour_features(
    *,
    group: np.ndarray,
    lane: np.ndarray,
    position: np.ndarray,
    length: np.ndarray,
    speed: np.ndarray,
    rows: np.ndarray,
    left_exists: np.ndarray,
    right_exists: np.ndarray,
    left_step: int = 1,
    gap_range: float = GAP_RANGE,
) -> dict[str, np.ndarray]:
    """The lane-exists and neighbour columns of the vehicles ``rows``.

    ``group`` (one value per vehicle and instant, e.g. the frame or time step), ``lane`` (int),
    ``position`` (m, front bumper along the direction of travel), ``length`` (m) and ``speed``
    (m/s) describe every vehicle at every instant; neighbours are looked for among the vehicles of
    the same group. ``rows`` indexes the egos; ``left_exists``/``right_exists`` (bool, one per
    ego) say whether each side's lane is there at the ego's position, which only the source
    knows. ``left_step``: the lane-number step towards the left (+1 in the table's 0 = rightmost
    numbering; −1 where lanes count from the median, as NGSIM's do).
    """
    group = np.asarray(group)
    lane = np.asarray(lane, dtype=np.int64)
    position = np.asarray(position, dtype=float)
    length = np.asarray(length, dtype=float)
    speed = np.asarray(speed, dtype=float)
    rows = np.asarray(rows, dtype=np.int64)
    if left_step not in (1, -1):
        raise ValueError(f"left_step must be +1 or -1, got {left_step!r}")
    out: dict[str, np.ndarray] = {
        lane_exists_column("left"): np.asarray(left_exists, dtype=bool).copy(),
        lane_exists_column("right"): np.asarray(right_exists, dtype=bool).copy(),
    }
    if len(lane) == 0 or len(rows) == 0:
        for side in LANE_SIDES:
            for role in ("leader", "follower"):
                out[neighbour_gap_column(side, role)] = np.full(len(rows), np.nan)
                out[neighbour_speed_column(side, role)] = np.full(len(rows), np.nan)
        return out
    # One code per (group, lane), a free slot on either side of every group's lanes, so that the
    # lane beside the outermost one is an empty lane, never another group's.
    _, group_rank = np.unique(group, return_inverse=True)
    low, span = int(lane.min()), int(lane.max() - lane.min()) + 3
    code = group_rank.astype(np.int64) * span + (lane - low + 1)
    index = LaneIndex(SimpleNamespace(lane=code, position=position))
    ego_pos, ego_len, ego_speed = position[rows], length[rows], speed[rows]
    for side, step in (("left", left_step), ("right", -left_step)):
        exists = out[lane_exists_column(side)]
        leader, follower = index.neighbours(code[rows] + step, ego_pos, rows)
        lead, foll = np.maximum(leader, 0), np.maximum(follower, 0)
        for role, found, gap, other in (
            ("leader", leader >= 0, position[lead] - length[lead] - ego_pos, lead),
            ("follower", follower >= 0, ego_pos - ego_len - position[foll], foll),
        ):
            keep = exists & found & (gap <= gap_range)
            out[neighbour_gap_column(side, role)] = np.where(keep, gap, np.nan)
            out[neighbour_speed_column(side, role)] = np.where(keep, speed[other] - ego_speed, np.nan)
    return out


def road_neighbour_features(
    *, lane: np.ndarray, position: np.ndarray, length: np.ndarray, speed: np.ndarray, rows: np.ndarray,
    lanes: int, on_road: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """:func:`neighbour_features` of the vehicles ``rows`` on one straight road of ``lanes``
    parallel lanes (0 = rightmost, the table's numbering) at one instant: a side's lane exists
    where its index is within the road's lanes (and the ego is on the road, ``on_road``, one bool
    per row; default all). ``lane``, ``position`` (m, front bumper), ``length`` (m) and ``speed``
    (m/s): every vehicle on the road. What the SUMO and highway-env adapters report."""
    lane = np.asarray(lane, dtype=np.int64)
    rows = np.asarray(rows, dtype=np.int64)
    on_road = np.ones(len(rows), dtype=bool) if on_road is None else np.asarray(on_road, dtype=bool)
    own = lane[rows]
    return neighbour_features(
        group=np.zeros(len(lane), dtype=np.int64), lane=lane, position=position, length=length, speed=speed, rows=rows,
        left_exists=on_road & (own + 1 < lanes), right_exists=on_road & (own - 1 >= 0),
    )


def lane_change_direction(lane_now: np.ndarray, lane_next: np.ndarray, *, left_step: int = 1) -> np.ndarray:
    """The ``lane_change`` value (−1 right, 0 none, +1 left, int64) of a step from ``lane_now``
    to ``lane_next``; ``left_step`` as in :func:`neighbour_features`. A jump over several lanes
    in one step counts as one change in its direction."""
    delta = np.asarray(lane_next, dtype=np.int64) - np.asarray(lane_now, dtype=np.int64)
    return (np.sign(delta) * left_step).astype(np.int64)


def lane_change_rows(table):
    """Per row of ``table`` (with the lane-change columns; same index): ``episode``, ``metres``
    (m driven over the row's step, speed·dt, dt the episode's median step), ``decision`` (the
    ``lane_change`` value), ``lead`` and ``lag`` (m, the accepted gaps to the new leader and the
    new follower in the target lane on the rows a change starts, NaN on other rows and where the
    target lane had no such neighbour within 200 m), ``right`` (in lane 0, the rightmost) and
    ``collision``. What :func:`lane_change_stats` and ``identify`` weigh."""
    import pandas as pd

    from driverstyle.table import require_lane_change_columns
    from driverstyle.types import LANE_CHANGE_COLUMN

    require_lane_change_columns(table)
    dt = table.groupby("episode_id", sort=False)["t"].transform(lambda t: float(np.median(np.diff(t))) if len(t) > 1 else 0.0)
    decision = table[LANE_CHANGE_COLUMN].to_numpy()
    lead = np.where(decision > 0, table[neighbour_gap_column("left", "leader")], table[neighbour_gap_column("right", "leader")])
    lag = np.where(decision > 0, table[neighbour_gap_column("left", "follower")], table[neighbour_gap_column("right", "follower")])
    return pd.DataFrame({
        "episode": table["episode_id"].to_numpy(),
        "metres": (table["speed"] * dt).to_numpy(), "decision": decision,
        "lead": np.where(decision != 0, lead, np.nan), "lag": np.where(decision != 0, lag, np.nan),
        "right": (table["lane"] == 0).to_numpy(),
        "collision": table["collision"].to_numpy(dtype=bool) if "collision" in table else np.zeros(len(table), dtype=bool),
    }, index=table.index)


def lane_change_stats(table, by: str = "style") -> list[dict]:
    """Lane-change behaviour per group of a table with the lane-change columns: one dict per
    group (sorted by name) with ``group``, ``episodes``, ``km`` (distance driven, Σ speed·dt),
    ``lane_changes``, ``left``, ``right``, ``per_km`` (lane changes per km), ``lead_gap`` and
    ``lag_gap`` (median accepted gap, m, to the new leader and the new follower in the target
    lane on the rows a change starts, over the changes that had one within 200 m;
    NaN when none had), ``lead_gap_mean`` and ``lag_gap_mean`` (the same gaps' mean, m),
    ``right_lane_share`` (share of rows in lane 0, the rightmost in the table's numbering) and ``collisions`` (rows flagged). ``by``: ``style``, ``driver_id`` or any column.
    """
    frame = lane_change_rows(table)
    if by not in table.columns:
        raise KeyError(f"no column {by!r} to group by")
    frame["group"] = table[by].astype(str).to_numpy()
    out = []
    for name, g in frame.groupby("group", sort=True):
        km = float(g["metres"].sum()) / 1000.0
        changes = int((g["decision"] != 0).sum())
        out.append({
            "group": name, "episodes": int(g["episode"].nunique()), "km": km, "lane_changes": changes,
            "left": int((g["decision"] > 0).sum()), "right": int((g["decision"] < 0).sum()),
            "per_km": changes / km if km > 0 else float("nan"),
            "lead_gap": float(np.nanmedian(g["lead"])) if g["lead"].notna().any() else float("nan"),
            "lag_gap": float(np.nanmedian(g["lag"])) if g["lag"].notna().any() else float("nan"),
            "lead_gap_mean": float(np.nanmean(g["lead"])) if g["lead"].notna().any() else float("nan"),
            "lag_gap_mean": float(np.nanmean(g["lag"])) if g["lag"].notna().any() else float("nan"),
            "right_lane_share": float(g["right"].mean()), "collisions": int(g["collision"].sum()),
        })
    return out


def lane_change_params(table) -> dict:
    """Each driver's true MOBIL parameters (:class:`~driverstyle.types.LaneChangeParams`, None
    for a driver without discretionary lane changes) from the ``lc_*`` columns of a ``generate``
    table (their first values); empty when the table has none of them."""
    from driverstyle.types import LC_COLUMNS, LaneChangeParams

    if not all(c in table.columns for c in LC_COLUMNS):
        return {}
    first = table.assign(driver_id=table["driver_id"].astype(str)).groupby("driver_id")[list(LC_COLUMNS)].first()
    return {str(d): LaneChangeParams.from_columns(row) for d, row in first.iterrows()}
