"""Descriptive statistics of trajectory tables (the paper's Table 2), per episode and per group."""

from __future__ import annotations

import numpy as np
import pandas as pd

from driverstyle.table import validate_table
from driverstyle.types import LANE_CHANGE_COLUMNS, TableError

STAT_KEYS = ("avg_speed", "mean_gap", "total_distance")
#: The lane-change keys of :func:`group_stats` (tables with the lane-change columns only), and
#: the key of :func:`driverstyle.lanes.lane_change_stats` each comes from.
LANE_CHANGE_KEYS: dict[str, str] = {
    "lane_changes": "lane_changes",  # changes started in the group
    "lane_changes_per_km": "per_km",  # changes per km driven (Σ speed·dt)
    "lead_gap_median": "lead_gap",  # m, accepted gap to the new leader in the target lane
    "lead_gap_mean": "lead_gap_mean",
    "lag_gap_median": "lag_gap",  # m, accepted gap to the new follower in the target lane
    "lag_gap_mean": "lag_gap_mean",
    "right_lane_share": "right_lane_share",  # share of rows in lane 0 (the rightmost)
}


def has_lane_changes(table: pd.DataFrame) -> bool:
    """Whether ``table`` carries every lane-change column (the decision, the lane-exists flags and
    the neighbours): the tables whose stats include lane-change behaviour."""
    return all(c in table.columns for c in LANE_CHANGE_COLUMNS)


def episode_stats(table: pd.DataFrame) -> pd.DataFrame:
    """One row per episode: driver_id, style, source, dt and

    - ``avg_speed`` (m/s): mean speed over the episode's rows;
    - ``mean_gap`` (m): mean gap over the rows that have a leader (NaN if none has);
    - ``total_distance`` (m): distance covered over the episode's n·dt seconds, i.e. from the
      first row to one step after the last (position[-1] − position[0] + speed[-1]·dt);
    - ``collision`` (bool): the episode ended in a collision (``collision`` column, or a zero
      gap when the table has no such column).
    """
    return _episode_stats(validate_table(table, "the table given to episode_stats()"))


def _episode_stats(table: pd.DataFrame) -> pd.DataFrame:
    grouped = table.groupby("episode_id", sort=False)
    first = grouped.first()
    last = grouped.last()
    n = grouped.size()
    dt = (last["t"] - first["t"]) / (n - 1).where(n > 1, np.nan)
    dt = dt.fillna(0.0)
    if "collision" in table.columns:
        collided = grouped["collision"].any()
    else:
        collided = grouped["gap"].apply(lambda g: bool((g <= 0).any()))
    out = pd.DataFrame(
        {
            "driver_id": first["driver_id"],
            "style": first["style"] if "style" in table.columns else None,
            "source": first["source"] if "source" in table.columns else None,
            "rows": n,
            "dt": dt,
            "avg_speed": grouped["speed"].mean(),
            "mean_gap": grouped["gap"].mean(),
            "total_distance": last["position"] - first["position"] + last["speed"] * dt,
            "collision": collided.astype(bool),
        }
    )
    out.index.name = "episode_id"
    return out.reset_index()


def group_stats(table: pd.DataFrame, by: str = "style") -> list[dict]:
    """Statistics per group (``by`` = ``style`` or ``driver``), as ``stats --json`` prints them.

    Each figure is the mean over the group's episodes of the per-episode figure; ``*_std`` keys
    (the standard deviation over episodes) are added for readers who want the spread.

    A table with the lane-change columns (:func:`has_lane_changes`) adds the group's lane-change
    behaviour, :data:`LANE_CHANGE_KEYS` (pooled over its rows, :func:`driverstyle.lanes.lane_change_stats`):
    changes and changes per km, the median and mean accepted lead and lag gaps (m, ``None`` when
    the group made no change with such a neighbour) and the share of time in the rightmost lane.
    Other tables get the keys of today only.
    """
    if by not in ("style", "driver"):
        raise TableError(f"cannot group by {by!r}; valid: style, driver")
    column = "driver_id" if by == "driver" else "style"
    table = validate_table(table, "the table given to group_stats()")
    eps = _episode_stats(table)
    if column == "style" and eps["style"].isna().all():
        raise TableError("the table has no 'style' column; use --by driver")
    lane_changes = {}
    if has_lane_changes(table):
        from driverstyle.lanes import lane_change_stats  # lanes builds on the simulator interface

        lane_changes = {r["group"]: r for r in lane_change_stats(table, by=column)}
    rows = []
    for group, g in eps.groupby(column, sort=True):
        row = {"group": str(group), "episodes": int(len(g))}
        for key in STAT_KEYS:
            values = g[key].dropna()
            row[key] = float(values.mean()) if len(values) else None
        row["collisions"] = int(g["collision"].sum())
        for key in STAT_KEYS:
            values = g[key].dropna()
            row[f"{key}_std"] = float(values.std(ddof=0)) if len(values) else None
        if lane_changes:
            own = lane_changes[str(group)]
            for key, source in LANE_CHANGE_KEYS.items():
                value = own[source]
                row[key] = None if isinstance(value, float) and not np.isfinite(value) else value
        rows.append(row)
    return rows


def format_stats(rows: list[dict], by: str) -> str:
    """A readable table of :func:`group_stats` output."""
    header = f"{by:<16} {'episodes':>8} {'avg speed m/s':>16} {'mean gap m':>16} {'total distance m':>18} {'collisions':>10}"
    lines = [header, "-" * len(header)]

    def cell(row, key, width):
        if row[key] is None:
            return f"{'—':>{width}}"
        return f"{row[key]:>{width - 7}.2f} ± {row[key + '_std']:<4.1f}"

    for row in rows:
        lines.append(
            f"{row['group']:<16} {row['episodes']:>8} {cell(row, 'avg_speed', 16)} "
            f"{cell(row, 'mean_gap', 16)} {cell(row, 'total_distance', 18)} {row['collisions']:>10}"
        )
    if rows and "lane_changes_per_km" in rows[0]:
        lines += ["", format_lane_change_stats(rows, by)]
    return "\n".join(lines)


def format_lane_change_stats(rows: list[dict], by: str) -> str:
    """The lane-change block of :func:`format_stats` (rows with :data:`LANE_CHANGE_KEYS`)."""
    header = (f"{by:<16} {'changes':>8} {'per km':>8} {'lead gap med/mean m':>20} {'lag gap med/mean m':>20} "
              f"{'right lane':>10}")
    lines = ["lane changes", header, "-" * len(header)]

    def gaps(row, key, width):
        med, mean = row[f"{key}_median"], row[f"{key}_mean"]
        text = "—" if med is None else f"{med:.1f} / {mean:.1f}"
        return f"{text:>{width}}"

    for row in rows:
        lines.append(f"{row['group']:<16} {row['lane_changes']:>8} {row['lane_changes_per_km']:>8.2f} "
                     f"{gaps(row, 'lead_gap', 20)} {gaps(row, 'lag_gap', 20)} {row['right_lane_share']:>10.0%}")
    return "\n".join(lines)
