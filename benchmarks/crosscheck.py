"""Cross-simulator consistency: the same learned drivers in SUMO and in highway-env.

Generates the three built-in styles (4 drivers × 5 episodes × 20 s, seed 0), trains Style BC
(seed 0), then runs ``crosscheck`` for every driver: a 60-s leader replay in both simulators
(learned driver and expert IDM) and 5 free car_following episodes in each. Prints per style the
SUMO and highway-env avg_speed and mean_gap and their relative differences (targets: ≤ 3 % and
≤ 10 %), the median replay gap RMSE over drivers (target ≤ 1.0 m; expert ≤ 0.5 m), the style order
in each simulator, collisions, and the wall time of a 3-driver crosscheck (target ≤ 2 minutes).

    python benchmarks/crosscheck.py
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd

from driverstyle.crosscheck import crosscheck, format_crosscheck, style_order
from driverstyle.generate import generate
from driverstyle.learn.model import TrainConfig
from driverstyle.learn.train import train
from driverstyle.metrics import episode_stats


def main() -> None:
    demos = generate(drivers_per_style=4, episodes=5, duration=20.0, seed=0, progress=False).table
    model = train(demos, config=TrainConfig(seed=0), progress=False)
    t0 = time.perf_counter()
    results, rows = crosscheck(model, episodes=5, seed=2, progress=False)
    elapsed = time.perf_counter() - t0
    print(format_crosscheck(results))
    per_style = []
    for style in sorted({r["style"] for r in results}):
        mine = [r for r in results if r["style"] == style]
        eps = rows[rows["style"] == style]
        stats = episode_stats(eps).groupby("source")[["avg_speed", "mean_gap"]].mean()
        s, h = stats.loc["sumo"], stats.loc["highway-env"]
        per_style.append({
            "style": style,
            "avg_speed sumo": s["avg_speed"], "avg_speed hw": h["avg_speed"], "Δ avg_speed": (h["avg_speed"] - s["avg_speed"]) / s["avg_speed"],
            "mean_gap sumo": s["mean_gap"], "mean_gap hw": h["mean_gap"], "Δ mean_gap": (h["mean_gap"] - s["mean_gap"]) / s["mean_gap"],
            "collisions": sum(r["sumo"]["collisions"] + r["highway_env"]["collisions"] for r in mine),
        })
    print("\nper style (free episodes, 4 drivers × 5 episodes in each simulator)")
    print(pd.DataFrame(per_style).set_index("style").to_string(float_format=lambda v: f"{v:.3f}"))
    replay = np.median([r["replay_gap_rmse"] for r in results])
    expert = np.median([r["expert_replay_gap_rmse"] for r in results])
    print(f"\nmedian replay gap RMSE SUMO vs highway-env: learned {replay:.2e} m (target <= 1.0 m), expert {expert:.2e} m (target <= 0.5 m)")
    for key in ("avg_speed", "mean_gap"):
        same = style_order(results, "sumo", key) == style_order(results, "highway_env", key)
        print(f"style order by {key} the same in both simulators: {same}")
    print(f"crosscheck of {len(results)} drivers × 5 episodes: {elapsed:.1f} s")
    t0 = time.perf_counter()
    for d in model.driver_ids[:3]:
        crosscheck(model, driver=d, episodes=5, seed=2, progress=False)
    print(f"crosscheck of 3 drivers × 5 episodes × 20 s: {time.perf_counter() - t0:.1f} s (target <= 120 s)")


if __name__ == "__main__":
    main()
