"""Calibration speed: IDM per driver for every driver of the NGSIM I-80 file in data/.

Prints the wall time per driver fit, the simulated steps per fit (candidates the optimiser
evaluated × steps replayed), and the speed-up with 2 workers over 1 on the same drivers, both
measured in this run. Targets: all drivers within 10 minutes on 2 cores; speed-up ≥ 1.7×.

    python benchmarks/calibrate.py [--drivers 24] [--ngsim PATH]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from driverstyle.calibrate import calibrate
from driverstyle.importers import import_ngsim

DEFAULT_NGSIM = Path(__file__).resolve().parents[1] / "data/ngsim_i80_0400_0415_pairs.parquet"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ngsim", type=Path, default=DEFAULT_NGSIM)
    ap.add_argument("--drivers", type=int, default=24, help="drivers for the 1-vs-2-worker comparison")
    args = ap.parse_args()

    table = import_ngsim(args.ngsim).table
    drivers = sorted(table["driver_id"].unique())
    subset = table[table["driver_id"].isin(drivers[: args.drivers])]
    times = {}
    for workers in (1, 2):
        t0 = time.perf_counter()
        calibrate(subset, workers=workers, progress=False)
        times[workers] = time.perf_counter() - t0
    t0 = time.perf_counter()
    profiles = calibrate(table, workers=2, progress=False)
    total = time.perf_counter() - t0
    steps = np.array([p.replay_steps for p in profiles])
    rmse = np.array([p.spacing_rmse for p in profiles])
    print(f"{args.drivers} drivers: 1 worker {times[1]:.1f} s, 2 workers {times[2]:.1f} s: speed-up {times[1] / times[2]:.2f}x (target >= 1.7x)")
    print(f"all {len(profiles)} drivers, 2 workers: {total:.1f} s ({total / 60:.1f} min; target <= 10 min), "
          f"{times[1] / args.drivers:.2f} s per driver fit on one worker")
    print(f"simulated steps per fit: median {np.median(steps):.3g} (the optimiser's vectorised replay; "
          f"then one SUMO replay per driver checks the result)")
    print(f"in-sample leader-replay spacing RMSE in SUMO: median {np.median(rmse):.2f} m, mean {rmse.mean():.2f} m")


if __name__ == "__main__":
    main()
