"""``evaluate``: how well a model reproduces each driver of a table.

``accel_rmse`` is open loop (the model's action on every recorded row); ``spacing_rmse``,
``spacing_nrmse``, ``speed_rmse`` and ``collisions`` come from leader replay in SUMO. The model is
a learned policy (``model.pt``, each driver by its embedding) or calibrated IDMs
(``profiles.json``, each driver by its own), so both meet on the same footing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from driverstyle.calibrate import load_profiles
from driverstyle.drive import population_drivers
from driverstyle.idm import sumo_idm_next_speed
from driverstyle.metrics import episode_stats
from driverstyle.replay import leader_replay, replay_metrics, replay_segments
from driverstyle.types import IDM_COLUMNS, IDMParams, UnknownDriverError
from driverstyle.table import validate_table


def idm_accel_rmse(profiles: dict[str, IDMParams], table: pd.DataFrame) -> dict[str, float]:
    """Open-loop accel RMSE (m/s²) of each driver's calibrated IDM (as SUMO applies it)."""
    missing = sorted(set(table["driver_id"]) - set(profiles))
    if missing:
        raise UnknownDriverError(f"the profiles know no driver {missing[0]!r}; they know {len(profiles)}: {', '.join(sorted(profiles)[:20])}")
    drivers = table["driver_id"].to_numpy()
    p = {c[4:]: np.array([getattr(profiles[d], c[4:]) for d in drivers]) for c in IDM_COLUMNS}
    speed = table["speed"].to_numpy(dtype=float)
    dt = table.groupby("episode_id")["t"].diff().median()
    nxt = sumo_idm_next_speed(speed, table["gap"].to_numpy(dtype=float), table["leader_speed"].to_numpy(dtype=float), dt=dt, **p)
    error = ((nxt - speed) / dt - table["accel"].to_numpy(dtype=float)) ** 2
    return {str(d): float(np.sqrt(e.mean())) for d, e in pd.Series(error).groupby(drivers, sort=True)}


def evaluate(model_path: str | Path, table: pd.DataFrame, *, progress: bool = True) -> list[dict]:
    """One object per driver, as ``evaluate --json`` prints them (docs/ARCHITECTURE.md), plus
    ``population``: whether a style model drove the driver by its population policy (it does
    not know the driver; ``driverstyle profile`` fits it a vector)."""
    table = validate_table(table, "the table given to evaluate()")  # the CLI's checks, for Python callers too
    model_path = Path(model_path)
    if model_path.suffix.lower() == ".json":
        profiles = load_profiles(model_path)
        rmse = idm_accel_rmse(profiles, table)
        replayer = {"idm": profiles}
        population = set()
    else:
        from driverstyle.learn.model import load
        from driverstyle.learn.train import accel_rmse_per_driver

        model = load(model_path)
        rmse = accel_rmse_per_driver(model, table)
        replayer = {"model": model}
        population = set(population_drivers(model, list(rmse)))
    eps = episode_stats(table)
    replay = replay_metrics(leader_replay(table, progress=progress, **replayer)) if replay_segments(table) else None
    rows = []
    for d, value in rmse.items():
        closed = replay.loc[d] if replay is not None and d in replay.index else None
        rows.append({
            "driver_id": d,
            "episodes": int((eps["driver_id"] == d).sum()),
            "accel_rmse": value,
            "spacing_rmse": None if closed is None else float(closed["spacing_rmse"]),
            "spacing_nrmse": None if closed is None else float(closed["spacing_nrmse"]),
            "speed_rmse": None if closed is None else float(closed["speed_rmse"]),
            "collisions": None if closed is None else int(closed["collisions"]),
            "population": d in population,  # a driver the style model does not know: its population policy drove
        })
    return rows
