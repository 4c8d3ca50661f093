"""Exported LC2013 (issue 20 §4): bare ``sumo`` with ``profiles.xml`` reproduces the styles' lane changes.

1. Records ``generate --scenario lane_changing`` (default: the built-in styles, 4 drivers × 4
   episodes × 60 s per style; or ``--table``), the experts' lane changes decided by MOBIL.
2. ``calibrate``s it: IDM per driver by leader replay, then LC2013 (lcSpeedGain, lcCooperative,
   lcAssertive, lcKeepRight) per driver fitted to its recorded lane-change rate, accepted gaps
   and right-lane share by SUMO runs on the probe road (:mod:`driverstyle.lane_calibrate`).
3. Runs the ``sumo`` binary itself on the probe road (the lane_changing highway, traffic like the
   scenario's), on fresh traffic (``--check-seed``, not one the fit saw), with the drivers' vTypes
   loaded from ``profiles.xml`` as it is written (``-a profiles.xml``), no driverstyle at run time:
   one run per style, its drivers' probes taken in turn (10 % of the traffic), so that each drives
   in the scenario's background traffic as the recorded egos did (the check); and one run with
   every style's probes on the same road (reported, not checked: slow keep_speed probes that
   never change lanes are obstacles the recorded egos never met).

Prints per style the recorded and the bare-sumo lane changes per km (and per driver), the
median accepted lead and lag gaps and the right-lane share, and checks: each style's bare-sumo
rate within ±25 % of its recorded rate (a style recorded without changes: below one change per
100 km in SUMO), and
the order aggressive > conservative > keep_speed; exits 1 when one fails.

    python benchmarks/lane_change_export.py [--drivers-per-style 4] [--episodes 4] [--duration 60]
        [--seed 0] [--check-seed 1000] [--check-seconds 7200] [--workers 2] [--table T.parquet] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import xml.etree.ElementTree as ET

from driverstyle.calibrate import calibrate, write_profiles
from driverstyle.generate import generate
from driverstyle.lanes import lane_change_stats
from driverstyle.scenario import load_scenario
from driverstyle.sim.lc2013 import ProbeRoad, pool_figures, run_probe_road
from driverstyle.table import read_table, write_table

ORDER = ("aggressive", "conservative", "keep_speed")
TOLERANCE = 0.25
#: changes per km below which a style recorded without any lane change counts as making none in
#: SUMO (one in 100 km: a change forced on a vType without discretionary ones, e.g. to get by).
NONE_RATE = 0.01


def _pooled(figures: list) -> dict:
    return pool_figures(figures).summary()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drivers-per-style", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--duration", type=float, default=60.0, help="s per episode")
    ap.add_argument("--seed", type=int, default=0, help="generate's and calibrate's seed")
    ap.add_argument("--check-seed", type=int, default=1000, help="the bare-sumo run's traffic (not one the fit saw)")
    ap.add_argument("--check-seconds", type=float, default=7200.0, help="s vehicles enter the road for in the bare-sumo run")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--table", default=None, help="calibrate this lane_changing table instead of generating one")
    ap.add_argument("--out", default=None, help="keep the table, profiles.xml/json and results.json here")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="lane-change-export-"))
    out.mkdir(parents=True, exist_ok=True)
    timings = {}
    start = time.perf_counter()
    if args.table:
        table = read_table(args.table)
    else:
        table = generate(scenario="lane_changing", drivers_per_style=args.drivers_per_style, episodes=args.episodes,
                         duration=args.duration, seed=args.seed, progress=False).table
        write_table(table, out / "demos.parquet")
    timings["generate_s"] = time.perf_counter() - start

    start = time.perf_counter()
    profiles = calibrate(table, workers=args.workers, seed=args.seed, progress=False, store=out / "profiles.calibration")
    xml_path, _ = write_profiles(profiles, out / "profiles.xml")
    timings["calibrate_s"] = time.perf_counter() - start

    # Bare sumo: every driver's vType exactly as profiles.xml holds it.
    road = replace(ProbeRoad.from_scenario(load_scenario("lane_changing")), inflow_duration=args.check_seconds)
    ids = [v.get("id") for v in ET.parse(xml_path).getroot().iter("vType")]  # one per profile, in order
    start = time.perf_counter()
    figures = {}
    for k, style in enumerate(sorted({p.style for p in profiles})):
        own = [vid for p, vid in zip(profiles, ids) if p.style == style]
        figures.update(run_probe_road(road, xml_path.read_text(), own, seed=args.check_seed + k))
    mixed = run_probe_road(road, xml_path.read_text(), ids, seed=args.check_seed + 100)
    timings["bare_sumo_s"] = time.perf_counter() - start

    recorded_style = {r["group"]: r for r in lane_change_stats(table, by="style")}
    recorded_driver = {r["group"]: r for r in lane_change_stats(table, by="driver_id")}
    styles = sorted({p.style for p in profiles}, key=lambda s: (ORDER.index(s) if s in ORDER else len(ORDER), s))
    result = {"settings": vars(args), "timings": timings, "styles": {}, "drivers": {}}
    for p, vid in zip(profiles, ids):
        f = figures[vid]
        result["drivers"][p.driver_id] = {"style": p.style, "lc2013": p.lane_change, "recorded": recorded_driver[p.driver_id],
                                          "bare_sumo": _pooled([f]), "probes": f.probes,
                                          "fit_simulated": (p.lane_change_fit or {}).get("simulated")}
    failures = []
    for s in styles:
        sim = _pooled([figures[vid] for p, vid in zip(profiles, ids) if p.style == s])
        rec = recorded_style[s]
        if rec["lane_changes"] == 0:
            ok = sim["per_km"] < NONE_RATE
            error = None
        else:
            error = sim["per_km"] / rec["per_km"] - 1.0
            ok = abs(error) <= TOLERANCE
        result["styles"][s] = {"recorded": rec, "bare_sumo": sim, "rate_error": error, "within": ok,
                               "bare_sumo_mixed": _pooled([mixed[vid] for p, vid in zip(profiles, ids) if p.style == s])}
        if not ok:
            failures.append(f"{s}: bare sumo {sim['per_km']:.2f}/km vs recorded {rec['per_km']:.2f}/km"
                            + (f" ({error:+.0%}, beyond ±{TOLERANCE:.0%})" if error is not None else " (recorded none)"))
    present = [s for s in ORDER if s in result["styles"]]
    for a, b in zip(present, present[1:]):
        ra, rb = result["styles"][a]["bare_sumo"]["per_km"], result["styles"][b]["bare_sumo"]["per_km"]
        if not ra > rb:
            failures.append(f"order: bare-sumo rate {a} {ra:.2f}/km is not above {b} {rb:.2f}/km")
    result["failures"] = failures
    (out / "results.json").write_text(json.dumps(result, indent=2, default=float))

    if args.json:
        print(json.dumps(result, indent=2, default=float))
    else:
        print(f"lane_changing: {len(table['driver_id'].unique())} drivers, {table['episode_id'].nunique()} episodes; "
              f"generate {timings['generate_s']:.0f} s, calibrate {timings['calibrate_s']:.0f} s, bare sumo {timings['bare_sumo_s']:.0f} s "
              f"(seeds {args.check_seed}+, {args.check_seconds:g} s inflow per run); files in {out}")
        gap = lambda v: "-" if v != v else f"{v:.0f}"  # noqa: E731 - NaN: no such change
        print(f"{'style':<14}{'rec /km':>9}{'sumo /km':>10}{'error':>8}{'rec lead/lag m':>16}{'sumo lead/lag m':>17}"
              f"{'rec right':>10}{'sumo right':>11}{'sumo km':>9}{'mixed /km':>11}")
        for s, r in result["styles"].items():
            rec, sim = r["recorded"], r["bare_sumo"]
            err = "-" if r["rate_error"] is None else f"{r['rate_error']:+.0%}"
            print(f"{s:<14}{rec['per_km']:>9.2f}{sim['per_km']:>10.3f}{err:>8}{gap(rec['lead_gap']) + '/' + gap(rec['lag_gap']):>16}"
                  f"{gap(sim['lead_gap']) + '/' + gap(sim['lag_gap']):>17}{rec['right_lane_share']:>10.0%}{sim['right_lane_share']:>11.0%}{sim['km']:>9.0f}"
                  f"{r['bare_sumo_mixed']['per_km']:>11.2f}")
        print("per driver (recorded /km -> bare sumo /km; LC2013 lcSpeedGain/lcCooperative/lcAssertive/lcKeepRight):")
        for d, r in result["drivers"].items():
            lc = r["lc2013"] or {}
            print(f"  {d:<18}{r['recorded']['per_km']:>6.2f} -> {r['bare_sumo']['per_km']:<6.2f}"
                  f"  {lc.get('lcSpeedGain', float('nan')):.3g}/{lc.get('lcCooperative', float('nan')):.3g}/"
                  f"{lc.get('lcAssertive', float('nan')):.3g}/{lc.get('lcKeepRight', float('nan')):.3g}")
        for f in failures:
            print(f"FAIL: {f}")
        if not failures:
            print(f"OK: every style within ±{TOLERANCE:.0%} of its recorded rate, order {' > '.join(present)} kept")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
