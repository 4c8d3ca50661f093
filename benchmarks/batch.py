"""Batch scaling: 200 car_following runs with 2 workers against 1, and on Ray, in one run.

Each run is one `generate` episode (1 keep_speed driver, 20 s). Targets: the 2-worker batch
≥ 1.7× faster than the 1-worker one; the Ray backend on a local 2-CPU instance (its start-up
included) within 25 % of the local 2-worker wall time.

    python benchmarks/batch.py [--runs 200]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from driverstyle.batch import run_batch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=200)
    args = ap.parse_args()
    folder = Path(tempfile.mkdtemp(prefix="bench-batch-"))
    grid = folder / "grid.toml"
    grid.write_text(
        'job = "generate"\nscenario = "car_following"\n[fixed]\nstyles = ["keep_speed"]\n'
        f"drivers_per_style = 1\nepisodes = 1\nduration = 20.0\n[axes]\nseed = {list(range(args.runs))}\n"
    )
    times = {}
    for name, workers, backend in (("local, 1 worker", 1, "local"), ("local, 2 workers", 2, "local"), ("ray, 2 CPUs", 2, "ray")):
        t0 = time.perf_counter()
        summary = run_batch(grid, folder / name.replace(", ", "_").replace(" ", ""), workers=workers, backend=backend, progress=False)
        times[name] = time.perf_counter() - t0
        failed = int((summary["status"] != "complete").sum())
        print(f"{name}: {times[name]:.1f} s for {len(summary)} runs ({failed} failed)")
    print(f"speed-up 2 workers / 1: {times['local, 1 worker'] / times['local, 2 workers']:.2f}x (target >= 1.7x)")
    print(f"ray / local (2 each): {times['ray, 2 CPUs'] / times['local, 2 workers']:.2f} (target <= 1.25)")


if __name__ == "__main__":
    main()
