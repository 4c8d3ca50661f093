"""Cross-simulator consistency: the same learned drivers in SUMO and in highway-env.

Generates the three built-in styles (4 drivers × 5 episodes × 20 s, seed 0), trains Style BC
(seed 0), then runs ``crosscheck`` for every driver: a 60-s leader replay in each simulator
(learned driver and expert IDM) and 5 free car_following episodes in each, in SUMO and in
highway-env's two modes:

- native, the cross-simulator figure: highway-env's own IDMVehicle traffic, kinematics (20 Hz)
  and neighbour search, the learned driver through ContinuousAction;
- matched, the control: SUMO's IDM, update order and neighbour rule swapped into highway-env
  (agreement by construction: replay gap RMSE ~1e-14 m).

Prints per style and mode the SUMO and highway-env avg_speed and mean_gap and their relative
differences (targets: ≤ 3 % and ≤ 10 %), the median replay gap RMSE over drivers in each mode
(targets: learned ≤ 1.0 m, expert ≤ 0.5 m; the native expert is highway-env's IDM law with the
driver's parameters, not SUMO's update, so it is not expected to meet 0.5 m), the style order in
each simulator, collisions, and the wall time of a 3-driver crosscheck (target ≤ 2 minutes).

    python benchmarks/crosscheck.py [--drivers-per-style 4] [--episodes 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pandas as pd

from driverstyle.crosscheck import crosscheck, format_crosscheck, style_order
from driverstyle.generate import generate
from driverstyle.learn.model import TrainConfig
from driverstyle.learn.train import train
from driverstyle.metrics import episode_stats

#: (label, the rows' source, the key of style_order) of each highway-env mode, native first.
MODES = (("native", "highway-env-native", "native"), ("matched", "highway-env", "highway_env"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drivers-per-style", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=5, help="free episodes per driver and simulator")
    args = ap.parse_args()
    demos = generate(drivers_per_style=args.drivers_per_style, episodes=5, duration=20.0, seed=0, progress=False).table
    model = train(demos, config=TrainConfig(seed=0), progress=False)
    t0 = time.perf_counter()
    results, rows = crosscheck(model, episodes=args.episodes, seed=2, progress=False)
    elapsed = time.perf_counter() - t0
    print(format_crosscheck(results))
    per_style = []
    for style in sorted({r["style"] for r in results}):
        mine = [r for r in results if r["style"] == style]
        stats = episode_stats(rows[rows["style"] == style]).groupby("source")[["avg_speed", "mean_gap"]].mean()
        s = stats.loc["sumo"]
        for label, source, _ in MODES:
            h = stats.loc[source]
            hw = [r["native"]["highway_env"] if label == "native" else r["highway_env"] for r in mine]
            per_style.append({
                "style": style, "mode": label,
                "avg_speed sumo": s["avg_speed"], "avg_speed hw": h["avg_speed"], "Δ avg_speed": (h["avg_speed"] - s["avg_speed"]) / s["avg_speed"],
                "mean_gap sumo": s["mean_gap"], "mean_gap hw": h["mean_gap"], "Δ mean_gap": (h["mean_gap"] - s["mean_gap"]) / s["mean_gap"],
                "collisions sumo/hw": f"{sum(r['sumo']['collisions'] for r in mine)}/{sum(x['collisions'] for x in hw)}",
            })
    print(f"\nper style (free episodes, {args.drivers_per_style} drivers × {args.episodes} episodes in each simulator)")
    print(pd.DataFrame(per_style).set_index(["style", "mode"]).to_string(float_format=lambda v: f"{v:.3f}"))
    for label, _, key in MODES:
        view = [r["native"] if label == "native" else r for r in results]
        replay = np.median([v["replay_gap_rmse"] for v in view])
        expert = np.median([v["expert_replay_gap_rmse"] for v in view])
        targets = " (targets <= 1.0 m, <= 0.5 m)" if label == "native" else " (the control: agreement by construction)"
        print(f"\n{label}: median replay gap RMSE SUMO vs highway-env: learned {replay:.3g} m, expert {expert:.3g} m{targets}")
        for stat in ("avg_speed", "mean_gap"):
            same = style_order(results, "sumo", stat) == style_order(results, key, stat)
            print(f"{label}: style order by {stat} the same in both simulators: {same}")
    print(f"\ncrosscheck of {len(results)} drivers × {args.episodes} episodes (SUMO, native, matched): {elapsed:.1f} s")
    t0 = time.perf_counter()
    for d in model.driver_ids[:3]:
        crosscheck(model, driver=d, episodes=5, seed=2, progress=False)
    print(f"crosscheck of 3 drivers × 5 episodes × 20 s: {time.perf_counter() - t0:.1f} s (target <= 120 s)")


if __name__ == "__main__":
    main()
