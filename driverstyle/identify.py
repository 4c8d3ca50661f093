"""``identify``: which known driver (and style) each episode of a table resembles.

With the policy frozen, every episode is scored under every known style vector by Eq. 6's
criterion (the Gaussian negative log-likelihood of its recorded accelerations, nats per row;
lower is better); the best-scoring driver is the match, its style the style.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from driverstyle.types import DriverstyleError

TOP = 5


def identify(model, table: pd.DataFrame) -> list[dict]:
    """One object per episode: ``episode_id, driver_id, style, score, top`` (DESIGN.md)."""
    if model.algo != "stylebc":
        raise DriverstyleError(f"identify needs a Style BC model (this one is {model.algo}); train with --algo stylebc")
    errors = model.episode_errors(table)  # (driver_id, episode_id) × rows of C
    rows = np.asarray(model.driver_rows)
    # Score every known driver by its own row of C; drivers sharing a row (--styles N) tie.
    per_driver = errors.to_numpy()[:, rows]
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
