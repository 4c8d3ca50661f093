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
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from driverstyle.types import DriverstyleError
from driverstyle.table import validate_table

TOP = 5
METHODS: tuple[str, ...] = ("nll", "replay")


def identify(model, table: pd.DataFrame, *, method: str = "nll") -> list[dict]:
    """One object per episode: ``episode_id, driver_id, style, score, top`` (docs/ARCHITECTURE.md)."""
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
    return out
