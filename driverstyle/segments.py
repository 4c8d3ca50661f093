"""Stretches behind one leader, and how a leader replay of one is scored.

Pure numpy and pandas, so that every replay (SUMO's in :mod:`driverstyle.replay`, calibrate's
vectorised numpy replay, the torch replay of :mod:`driverstyle.learn.finetune`) cuts a table
into the same stretches and scores them by the same rule:

- Row 0 of a stretch is the recorded initial state the follower starts from: given, exact, not
  scored. Rows 1 … n−1 (the state after each simulated step) are all scored, the last included.
- A follower **collides** on the first row whose gap is negative (SUMO: the row after the step
  it reports a collision in). That row and every later row of the stretch count a spacing error
  of :data:`COLLISION_SPACING_ERROR` (200 m, the range within which a leader is seen: no
  follower that keeps its leader in view errs more) and a speed error equal to the recorded
  speed (as if the follower had stopped). A crash therefore never lowers a score: it scores at
  least as badly as any follower that stays behind its leader, and the earlier it happens, the
  worse.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from driverstyle.types import GAP_RANGE

LEADER_JUMP = 1.0  # m; a gap that moves this much more than the speeds explain in one step is a new leader
MIN_DURATION = 5.0  # s; shorter stretches with one leader are not replayed
#: Spacing error (m) of every row of a stretch from the follower's collision on.
COLLISION_SPACING_ERROR = GAP_RANGE


@dataclass(frozen=True)
class Segment:
    """A stretch of one episode behind one leader: the recorded rows, dt apart."""

    driver_id: str
    episode_id: str
    t0: float  # s, time of the first row in the episode
    dt: float  # s
    speed: np.ndarray  # m/s, follower
    gap: np.ndarray  # m
    leader_speed: np.ndarray  # m/s

    @property
    def key(self) -> str:
        return f"{self.episode_id}@{self.t0:g}"


def replay_segments(table: pd.DataFrame, *, min_duration: float = MIN_DURATION, jump: float = LEADER_JUMP) -> list[Segment]:
    """Every stretch of ``table`` (validated) behind one leader lasting at least ``min_duration`` s.

    A stretch ends where the leader is lost (NaN gap) or changes: the gap moves by more than
    ``jump`` m beyond what the two speeds explain over one step (a cut-in or a lane change).
    """
    segments = []
    for (driver, episode), ep in table.groupby(["driver_id", "episode_id"], sort=True):
        t = ep["t"].to_numpy(dtype=float)
        if len(t) < 2:
            continue
        dt = float(np.round(t[1] - t[0], 9))
        v, g, lv = (ep[c].to_numpy(dtype=float) for c in ("speed", "gap", "leader_speed"))
        explained = 0.5 * ((lv[1:] + lv[:-1]) - (v[1:] + v[:-1])) * dt
        broken = ~np.isfinite(g[1:]) | ~np.isfinite(g[:-1]) | (np.abs(np.diff(g) - explained) > jump)
        starts = np.r_[0, np.flatnonzero(broken) + 1]
        ends = np.r_[np.flatnonzero(broken) + 1, len(t)]
        for a, b in zip(starts, ends):
            if not np.isfinite(g[a]) or (b - a - 1) * dt < min_duration - 1e-9:
                continue
            segments.append(Segment(str(driver), str(episode), float(t[a]), dt, v[a:b], g[a:b], lv[a:b]))
    return segments


def row_errors(gap, speed, obs_gap, obs_speed, collided) -> tuple[np.ndarray, np.ndarray]:
    """Squared spacing (m²) and speed ((m/s)²) errors of replayed rows, the collision rule applied
    (``collided``: the row is at or after the follower's collision; simulated values there are
    ignored and may be NaN)."""
    collided = np.asarray(collided, dtype=bool)
    obs_speed = np.asarray(obs_speed, dtype=float)
    with np.errstate(invalid="ignore"):
        spacing = np.where(collided, COLLISION_SPACING_ERROR**2, (np.asarray(gap, dtype=float) - obs_gap) ** 2)
        speed_sq = np.where(collided, obs_speed**2, (np.asarray(speed, dtype=float) - obs_speed) ** 2)
    return spacing, speed_sq


def crashed(gap: np.ndarray) -> np.ndarray:
    """Per row (last axis is time): at or after the first negative gap."""
    return np.maximum.accumulate(np.asarray(gap) < 0, axis=-1)


def stretch_rmse(gap: np.ndarray, speed: np.ndarray, obs_gap: np.ndarray, obs_speed: np.ndarray) -> tuple[float, float, bool]:
    """Spacing RMSE (m), speed RMSE (m/s) and whether it collided, for one replayed stretch whose
    row 0 is the recorded initial state (scored: rows 1 …, by the rule of this module)."""
    hit = crashed(gap)[1:]
    spacing, speed_sq = row_errors(gap[1:], speed[1:], obs_gap[1:], obs_speed[1:], hit)
    return float(np.sqrt(spacing.mean())), float(np.sqrt(speed_sq.mean())), bool(hit.any())
