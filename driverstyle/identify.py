"""``identify``: which known driver (and style) each episode of a table resembles.

With the policy frozen, every episode is scored under every known style vector; the best-scoring
driver is the match, its style the style. Two criteria (``method``):

- ``"nll"`` (default): Eq. 6's criterion, the Gaussian negative log-likelihood of the episode's
  recorded accelerations, nats per row (one-step, open loop);
- ``"replay"``: closed loop, the spacing RMSE (m) of a leader replay of the episode's stretches
  behind one leader with the driver's style vector (:func:`driverstyle.learn.finetune.replay_errors`,
  SUMO's kinematics in torch). An episode without such a stretch (5 s or more) falls back to
  the NLL.

Lower scores are better under both.

**Lane changes.** Given ``demos`` (the demonstrations of the known drivers, e.g. the table the
model was trained on) and a ``table`` that both carry the lane-change columns, the score adds
each episode's lane-change behaviour under each known driver's, as a likelihood beside the
accelerations' (so the score stays nats per row, of the joint likelihood, and no weight is
tuned): :func:`lane_change_nll`, the episode's number of lane changes under a Poisson process of
the driver's rate per km, and each accepted lead and lag gap under a log-normal of the driver's
accepted gaps. The share of time in the right lane is left out of the score: its rows are far
from independent, and a row-wise likelihood would drown the accelerations. Without ``demos``, or
when either table lacks the columns: as before.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from driverstyle.types import DriverstyleError
from driverstyle.table import validate_table

TOP = 5
METHODS: tuple[str, ...] = ("nll", "replay")
#: Lane changes added to every known driver's count (over its whole recorded distance) before its
#: rate is taken: a driver recorded without any change still has a small rate, so an episode with
#: changes is unlikely under it, not impossible.
RATE_PRIOR_CHANGES = 0.5
#: Accepted gaps of all known drivers together that each driver's own log-gap mean and variance
#: are shrunk towards, counted as this many of its own changes: a driver recorded with one or two
#: changes has a gap distribution close to everyone's, one with many its own.
GAP_PRIOR_CHANGES = 3.0
#: Floor of the spread (std of log gap) of accepted gaps.
MIN_LOG_GAP_STD = 0.1


def _log_gaps(values: np.ndarray) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    # A gap ≤ 0 m (alongside) is accepted as 0.5 m: log needs a positive value.
    return np.log(np.maximum(values[np.isfinite(values)], 0.5))


def lane_change_nll(demos: pd.DataFrame, table: pd.DataFrame, drivers: list[str]) -> pd.DataFrame:
    """Negative log-likelihood (nats, per episode, not per row) of each episode's lane-change
    behaviour in ``table`` under each of ``drivers``' behaviour in ``demos`` (both with the
    lane-change columns). Index: (driver_id, episode_id) of ``table``; columns: ``drivers``.

    - the episode's k changes over its d km: Poisson with mean λ·d, λ = (changes +
      :data:`RATE_PRIOR_CHANGES`) / km of the driver in ``demos``;
    - each accepted gap to the new leader, and to the new follower, of the episode: normal in
      log(gap) with the mean and variance of the driver's accepted log gaps, each shrunk towards
      those of all drivers in ``demos`` together (:data:`GAP_PRIOR_CHANGES` pseudo-changes; a
      driver with no such gap takes everyone's), std at least :data:`MIN_LOG_GAP_STD`.

    A driver of ``drivers`` absent from ``demos`` gets NaN (the caller leaves it unscored here).
    """
    from scipy.special import gammaln

    from driverstyle.lanes import lane_change_rows

    ref = lane_change_rows(demos)
    ref["driver"] = demos["driver_id"].astype(str).to_numpy()
    own = lane_change_rows(table)
    keys = pd.MultiIndex.from_arrays([table["driver_id"].astype(str).to_numpy(), table["episode_id"].astype(str).to_numpy()],
                                     names=["driver_id", "episode_id"])
    own.index = keys
    grouped = own.groupby(level=[0, 1], sort=False)
    km = grouped["metres"].sum().to_numpy() / 1000.0
    changes = grouped["decision"].apply(lambda d: int((d != 0).sum())).to_numpy()
    index = grouped["metres"].sum().index
    gaps = {side: [_log_gaps(g[side].to_numpy()) for _, g in grouped] for side in ("lead", "lag")}
    everyone = {side: _log_gaps(ref[side].to_numpy()) for side in ("lead", "lag")}
    out = np.full((len(index), len(drivers)), np.nan)
    by_driver = dict(tuple(ref.groupby("driver", sort=False)))
    for j, driver in enumerate(drivers):
        g = by_driver.get(str(driver))
        if g is None:
            continue
        rate = (float((g["decision"] != 0).sum()) + RATE_PRIOR_CHANGES) / max(float(g["metres"].sum()) / 1000.0, 1e-9)
        mean = rate * km
        nll = mean - changes * np.log(np.maximum(mean, 1e-300)) + gammaln(changes + 1)
        for side in ("lead", "lag"):
            logs, pop = _log_gaps(g[side].to_numpy()), everyone[side]
            if len(pop) == 0:
                continue
            n, n0 = len(logs), GAP_PRIOR_CHANGES
            mu = (n0 * float(pop.mean()) + float(logs.sum())) / (n0 + n)
            var = (n0 * float(pop.var()) + float(((logs - mu) ** 2).sum())) / (n0 + n)
            sd = max(float(np.sqrt(var)), MIN_LOG_GAP_STD)
            nll = nll + np.array([float(np.sum(0.5 * ((x - mu) / sd) ** 2 + np.log(sd) + 0.5 * np.log(2 * np.pi))) for x in gaps[side]])
        out[:, j] = nll
    return pd.DataFrame(out, index=index, columns=list(drivers))


def identify(model, table: pd.DataFrame, *, method: str = "nll", demos: pd.DataFrame | None = None) -> list[dict]:
    """One object per episode: ``episode_id, driver_id, style, score, top`` (docs/ARCHITECTURE.md);
    with ``demos`` and lane-change columns in both tables (see the module's text) also
    ``lane_change_nll``, the best driver's lane-change term (nats per row) inside ``score``."""
    table = validate_table(table, "the table given to identify()")  # the CLI's checks, for Python callers too
    if not model.uses_styles:  # Style BC's vectors, or InfoGAIL's codes
        raise DriverstyleError(f"identify needs a model with style vectors (this one is {model.algo}); train with --algo stylebc")
    if method not in METHODS:
        raise DriverstyleError(f"unknown identification method {method!r}; choose one of: {', '.join(METHODS)}")
    errors = model.episode_errors(table)  # (driver_id, episode_id) × rows of C
    rows = np.asarray(model.driver_rows)
    # Score every known driver by its own row of C; drivers sharing a row (--styles N) tie.
    per_driver = errors.to_numpy()[:, rows]
    if method == "replay":
        from driverstyle.learn.finetune import replay_errors

        spacing, _ = replay_errors(model, table)
        spacing = spacing.reindex(errors.index).to_numpy()
        replayed = np.isfinite(spacing).all(axis=1)
        per_driver = np.where(replayed[:, None], spacing, per_driver)
    lane_term = None
    if demos is not None:
        from driverstyle.metrics import has_lane_changes

        demos = validate_table(demos, "the demonstrations given to identify()")
        if has_lane_changes(table) and has_lane_changes(demos):
            if method == "replay":
                raise DriverstyleError("the lane-change likelihood adds to the nll score (nats per row), not to replay's "
                                       "spacing RMSE (m); identify with method 'nll' to weigh lane changes")
            nll = lane_change_nll(demos, table, list(model.driver_ids))
            idx = pd.MultiIndex.from_arrays([errors.index.get_level_values(0).astype(str),
                                             errors.index.get_level_values(1).astype(str)])
            nll = nll.reindex(idx).to_numpy()
            accel = table["accel"].to_numpy(dtype=float)
            rows_per = (pd.Series(np.isfinite(accel), index=pd.MultiIndex.from_arrays(
                [table["driver_id"].astype(str), table["episode_id"].astype(str)])).groupby(level=[0, 1]).sum())
            rows_per = rows_per.reindex(idx).to_numpy(dtype=float)
            # A driver missing from the demonstrations is scored by its accelerations alone.
            lane_term = np.where(np.isfinite(nll), nll, 0.0) / np.maximum(rows_per, 1.0)[:, None]
            per_driver = per_driver + lane_term
    order = np.argsort(per_driver, axis=1, kind="stable")
    out = []
    for i, (_, episode) in enumerate(errors.index):
        best = order[i, 0]
        driver = model.driver_ids[best]
        out.append({
            "episode_id": str(episode),
            "driver_id": driver,
            "style": model.driver_styles.get(driver),
            "score": float(per_driver[i, best]),
            "top": [model.driver_ids[j] for j in order[i, :TOP]],
        })
        if lane_term is not None:
            out[-1]["lane_change_nll"] = float(lane_term[i, best])
    return out
