"""The same learned driver's lane changes in SUMO and in highway-env (issue 20 §3, "The same
driver in highway-env").

Learns Style BC with ``train``'s defaults from ``generate --scenario lane_changing`` (default: the
built-in styles, 4 drivers × 4 episodes × 60 s per style, seed 0; or ``--demos TABLE``, or an
already trained ``--model``), then runs ``crosscheck --scenario lane_changing`` driver by driver:
free episodes per driver and simulator (60 s each, seeds from ``--seed`` 1000, other seeds than
the demonstrations'): at least ``--episodes`` (8), and more, up to ``--max-episodes`` (48), for a
driver whose SUMO count is expected to stay below ``--min-changes`` (20): a count of 2–5 changes
cannot tell ±25 %, since one change more or less moves it by 20–50 %. The count is taken from a
SUMO pilot of ``--episodes`` on seeds of its own (``--seed`` + 7919), not from the episodes
compared, so that the choice does not bias the rates it checks; a driver with no change in the
pilot gets ``--episodes``. The episodes start from the same seeded initial conditions and the
same lane-change draws in SUMO and in highway-env (its LANE_LEFT / LANE_RIGHT meta-actions), each
decision first judged by MOBIL's safety criterion in the controller
(``driverstyle.lane_safety.safe_lane_requests``), then by each simulator's check of SUMO's learned
lane-change mode (``driverstyle.sim.highway.lane_change_is_safe`` in highway-env), native mode (highway-env's own traffic,
kinematics and neighbour search) and the matched control.

Prints per driver the lane changes per km (and how many changes that counts) in each simulator,
and the expected learned requests per km (the controller's draws' probabilities summed over the
steps where the simulator takes a request: a second estimate of the same rate, unbiased but with
no less spread over episodes than the count, since the path after a change moves it too), and
checks on the counted changes: every driver's highway-env (native) rate within ±25 % of its SUMO
rate (a driver with no change in SUMO must make none in highway-env either), the styles' order of
lane-change rate (aggressive > conservative > keep_speed) in both, 0 collisions; the same checks
on the expected requests are printed beside. Writes ``--out``/
``crosscheck.json`` after every driver (a run cut short keeps what it measured). Exits 1 when a
check fails.

    python benchmarks/lane_changes_highway.py [--demos lc.parquet | --model lc_model.pt]
                                              [--episodes 8] [--min-changes 20] [--max-episodes 48]
                                              [--duration 60] [--seed 1000] [--out DIR]
    python benchmarks/lane_changes_highway.py --from-json DIR/crosscheck.json   # the figures again, no run
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ORDER = ("aggressive", "conservative", "keep_speed")
TOLERANCE = 0.25  # relative, highway-env's rate against SUMO's (issue 20)
PILOT_SEED_OFFSET = 7919  # the pilot's seed is --seed + this: episodes of their own, never compared


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", default=None, help="lane_changing demonstrations to learn from (default: record them)")
    ap.add_argument("--model", default=None, help="a model trained on such demonstrations (skips learning)")
    ap.add_argument("--episodes", type=int, default=8, help="free episodes per driver and simulator, at least; also the pilot's")
    ap.add_argument("--min-changes", type=int, default=20,
                    help="more episodes for a driver whose SUMO pilot forecasts fewer changes than this (0: --episodes for all)")
    ap.add_argument("--max-episodes", type=int, default=48, help="free episodes per driver and simulator, at most")
    ap.add_argument("--duration", type=float, default=60.0, help="s per free episode")
    ap.add_argument("--seed", type=int, default=1000, help="seed of the free episodes")
    ap.add_argument("--out", default="lane-changes-highway", help="folder for crosscheck.json and episodes.parquet")
    ap.add_argument("--from-json", default=None, help="print the figures and checks of this crosscheck.json (a run's, even cut short)")
    args = ap.parse_args()
    if not 1 <= args.episodes <= args.max_episodes:
        ap.error(f"need 1 ≤ --episodes ≤ --max-episodes, got {args.episodes} and {args.max_episodes}")

    from driverstyle.crosscheck import crosscheck, format_crosscheck, write_crosscheck

    if args.from_json:
        return report(json.loads(Path(args.from_json).read_text()))

    model = _model(args)
    # Styles interleaved, so that a run cut short has measured every style.
    by_style = {s: [d for d in model.driver_ids if model.driver_styles.get(d) == s] for s in ORDER}
    drivers = [d for group in zip(*by_style.values()) for d in group]
    drivers += [d for d in model.driver_ids if d not in drivers]
    results, frames, out = [], [], Path(args.out)
    start = time.perf_counter()
    for i, driver in enumerate(drivers, 1):
        episodes, pilot = episodes_for(model, driver, args)
        r, rows = crosscheck(model, driver=driver, scenario="lane_changing", episodes=episodes, duration=args.duration,
                             seed=args.seed, progress=False)
        r[0]["episodes"], r[0]["pilot_lane_changes"] = episodes, pilot
        results += r
        frames.append(rows)
        write_crosscheck(results, _concat(frames), out)
        lc = r[0]["lane_changes"]
        print(f"[{time.perf_counter() - start:.0f} s] {i}/{len(drivers)} {driver} ({episodes} episodes, pilot {pilot} changes): "
              f"per km SUMO {_rate(lc['sumo'])}, "
              f"highway-env native {_rate(lc['native'])}, matched {_rate(lc['highway_env'])}", flush=True)
    code = report(results)
    print(f"wrote {out / 'crosscheck.json'}")
    return code


def report(results: list[dict]) -> int:
    """crosscheck's tables, the per-style sums and the checks; 1 when a check fails."""
    from driverstyle.crosscheck import format_crosscheck

    print()
    print(format_crosscheck(results))
    if results and "episodes" in results[0]:
        print("free episodes per driver and simulator (the SUMO pilot's changes): "
              + ", ".join(f"{r['driver_id']} {r['episodes']} ({r['pilot_lane_changes']})" for r in results))
    print()
    print(f"per style (all its drivers' changes / km): {'style':<13} {'SUMO':>20} {'native':>20} {'Δ':>6} {'matched':>20} {'Δ':>6}")
    for style in ORDER:
        rs = [r for r in results if r["style"] == style]
        if not rs:
            continue
        sums = {k: (sum(r["lane_changes"][k]["lane_changes"] for r in rs), sum(r["lane_changes"][k]["km"] for r in rs))
                for k in ("sumo", "native", "highway_env")}
        rate = {k: n / km for k, (n, km) in sums.items()}
        rel = {k: "—" if rate["sumo"] == 0 else f"{rate[k] / rate['sumo'] - 1:+.0%}" for k in rate}
        cell = {k: f"{rate[k]:.2f} ({sums[k][0]} in {sums[k][1]:.0f} km)" for k in rate}
        expected = {k: sum(r["lane_changes"][k]["expected_lane_changes"] for r in rs) / sums[k][1] for k in sums}
        print(f"{'':<43}{style:<13} {cell['sumo']:>20} {cell['native']:>20} {rel['native']:>6} {cell['highway_env']:>20} {rel['highway_env']:>6}"
              f"   ({len(rs)} drivers); expected per km {expected['sumo']:.3f} / {expected['native']:.3f} / {expected['highway_env']:.3f}")
    failures = checks(results)
    for f in failures:
        print(f"FAIL: {f}")
    print("control (matched mode):", "; ".join(checks(results, mode="highway_env")) or "every check passed")
    print("on the expected requests instead (a second estimate of the same rates, no less spread):",
          "; ".join(checks(results, rate="expected_per_km")) or "every check passed")
    if not failures:
        print("OK: every check passed")
    return 1 if failures else 0


def episodes_for(model, driver: str, args) -> tuple[int, int]:
    """(free episodes to compare, the pilot's count): --episodes, or as many as bring the SUMO
    count the pilot forecasts to --min-changes, at most --max-episodes."""
    import math

    from driverstyle.drive import drive
    from driverstyle.lanes import lane_change_stats

    if args.min_changes <= 0:
        return args.episodes, -1
    pilot = drive(model, driver=driver, scenario="lane_changing", episodes=args.episodes, duration=args.duration,
                  seed=args.seed + PILOT_SEED_OFFSET, progress=False)
    (stats,) = lane_change_stats(pilot.table, by="driver_id")
    n = int(stats["lane_changes"])
    if n == 0:
        return args.episodes, 0
    return min(args.max_episodes, max(args.episodes, math.ceil(args.episodes * args.min_changes / n))), n


def _model(args):
    from driverstyle.learn.model import load

    if args.model:
        return load(args.model)
    from driverstyle.generate import generate
    from driverstyle.learn.recipe import default_config, learn
    from driverstyle.table import read_table

    table = read_table(args.demos) if args.demos else generate(
        scenario="lane_changing", drivers_per_style=4, episodes=4, duration=60.0, seed=0, progress=False).table
    start = time.perf_counter()
    model = learn(table, algo="stylebc", config=default_config(table, algo="stylebc"), progress=False)
    print(f"learned Style BC ({model.config.prior} prior, lane-change head {'on' if model.has_lane_head else 'off'}) "
          f"in {time.perf_counter() - start:.0f} s", flush=True)
    return model


def _concat(frames):
    import pandas as pd

    return pd.concat(frames, ignore_index=True)


def _rate(f: dict) -> str:
    return "—" if f["per_km"] is None else f"{f['per_km']:.2f} ({f['lane_changes']} in {f['km']:.1f} km)"


def checks(results: list[dict], *, mode: str = "native", rate: str = "per_km") -> list[str]:
    """The module docstring's checks of highway-env's ``mode`` ("native" or "highway_env", the
    matched control) against SUMO, on each driver's ``rate``: "expected_per_km" (the expected
    learned requests per km) or "per_km" (the changes counted)."""
    from driverstyle.crosscheck import lane_change_order

    failures, label = [], {"per_km": "counted", "expected_per_km": "expected"}[rate]
    for r in results:
        s, h = r["lane_changes"]["sumo"], r["lane_changes"][mode]
        counts = f"({h['lane_changes']} and {s['lane_changes']} changes)"
        if not s[rate]:
            if h[rate]:
                failures.append(f"{r['driver_id']}: {h[rate]:.3f} lane changes/km ({label}) in highway-env, none in SUMO {counts}")
        elif not abs(h[rate] / s[rate] - 1) <= TOLERANCE:
            failures.append(f"{r['driver_id']} ({r['style']}): {h[rate]:.2f} lane changes/km ({label}) in highway-env, "
                            f"not within {TOLERANCE:.0%} of its {s[rate]:.2f} in SUMO {counts}")
    for name in ("sumo", mode):
        means = {}
        for r in results:
            if r["style"]:
                means.setdefault(r["style"], []).append(r["lane_changes"][name][rate] or 0.0)
        present = [st for st in ORDER if st in means]
        for faster, slower in zip(present, present[1:]):
            if not np.mean(means[faster]) > np.mean(means[slower]):
                failures.append(f"{name}: lane-change rate {faster} {np.mean(means[faster]):.2f}/km is not above "
                                f"{slower} {np.mean(means[slower]):.2f}/km (order {' < '.join(lane_change_order(results, name))})")
    collisions = sum(r[k]["collisions"] for r in results for k in ("sumo", "highway_env")) + sum(r["native"]["highway_env"]["collisions"] for r in results)
    if collisions:
        failures.append(f"{collisions} episode(s) ended in a collision")
    return failures


if __name__ == "__main__":
    sys.exit(main())
