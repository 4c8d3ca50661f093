"""Speed of ``generate`` against the plain ``sumo`` binary on the same scenario inputs.

Both run the same episodes (the routes files ``generate`` writes for its drivers, the same
seeds, the same simulated time); the figure is simulated vehicle-steps per second, and the
ratio generate / sumo (MOBIL decisions, subscriptions and recording included). Each side is
timed ``--repeats`` times in this one run, alternating; medians are printed. Target: ≥ 0.5×.

    python benchmarks/generate.py [--drivers-per-style 2] [--episodes 5] [--duration 20]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from driverstyle.generate import episode_seed, generate
from driverstyle.scenario import load_scenario
from driverstyle.sim.sumo import sumo_binary, write_routes
from driverstyle.styles import BUILTIN_STYLES, draw_drivers


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drivers-per-style", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    sc = load_scenario()
    styles = list(BUILTIN_STYLES.values())
    # The very drivers and episodes generate() draws (same seed streams).
    drivers = draw_drivers(styles, args.drivers_per_style, np.random.default_rng([args.seed, 0x5354594C]))
    tmp = Path(tempfile.mkdtemp(prefix="bench-generate-"))
    runs, vehicle_steps = [], 0
    steps = int(round(args.duration / sc.step_length))
    for d_index, driver in enumerate(drivers):
        for k in range(args.episodes):
            s = episode_seed(args.seed, d_index, k)
            spec = sc.sample_episode(np.random.default_rng(s), ego_idm=driver.params, duration=args.duration, seed=s)
            runs.append((write_routes(spec, sc, tmp / f"{d_index}_{k}.rou.xml"), s))
            vehicle_steps += len(spec.vehicles) * steps  # nobody leaves the 5 km road in 20 s
    sumo = sumo_binary("sumo")

    def plain_sumo() -> float:
        t0 = time.perf_counter()
        for routes, s in runs:
            # generate() simulates one insertion step plus `steps` steps: the same here.
            end = (steps + 1) * sc.step_length
            subprocess.run([sumo, "-c", str(sc.sumocfg), "-r", str(routes), "--seed", str(s), "--end", f"{end:.3f}"],
                           check=True, capture_output=True)
        return time.perf_counter() - t0

    def ours() -> float:
        t0 = time.perf_counter()
        generate(drivers_per_style=args.drivers_per_style, episodes=args.episodes, duration=args.duration,
                 seed=args.seed, progress=False)
        return time.perf_counter() - t0

    ours()  # warm-up: imports, first libsumo start
    t_sumo, t_ours = [], []
    for _ in range(args.repeats):
        t_sumo.append(plain_sumo())
        t_ours.append(ours())
    ms, mo = statistics.median(t_sumo), statistics.median(t_ours)
    print(f"episodes: {len(runs)} × {args.duration:g} s, vehicle-steps per run: {vehicle_steps}")
    print(f"sumo binary : {vehicle_steps / ms:12.0f} vehicle-steps/s  (median {ms:.2f} s of {t_sumo})")
    print(f"generate    : {vehicle_steps / mo:12.0f} vehicle-steps/s  (median {mo:.2f} s of {t_ours})")
    print(f"ratio generate / sumo: {ms / mo:.2f}x  (target >= 0.5x)")


if __name__ == "__main__":
    main()
