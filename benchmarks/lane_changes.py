"""Lane-change demonstrations per style and their learned clones (issue 20 §1–3).

Records ``generate --scenario lane_changing`` (default: the built-in styles, 4 drivers × 4
episodes per style) and prints, per style: lane changes per km (left / right), the median
accepted lead and lag gaps (to the new leader and follower in the target lane, on the step a
change starts), the share of time in the right lane and collisions. Checks the order of
lane-change rate aggressive > conservative > keep_speed, keep_speed making none, and 0
collisions.

Then (``--rollouts N``, default 10; 0 skips it) learns Style BC and BC from the table with
``train``'s defaults (both with the lane-change head) and drives every driver ``N`` times on
fresh traffic (``drive --scenario lane_changing``, other seeds than the demonstrations), the
learned decisions applied through libsumo under SUMO's safety check. The reference is the
experts themselves driven on the same episodes (``drive_experts`` with each driver's true IDM
and MOBIL parameters, the traffic identical to their clones'), not the demonstrations: the
experts' own rate moves with the traffic by about the tolerance (aggressive 1.01 / 1.16 / 1.16
per km on traffic seeds 0 / 500 / 1000), and the demonstrations hold few episodes per driver
(4 by default: 9 conservative changes to take a median gap from). Per style it prints the same figures and
checks Style BC's lane changes per km within ±20 % of those experts', its median accepted lead
and lag gaps within ±15 %, the order kept and 0 collisions, with its rate against the
demonstrations' beside; BC, which has no style vector, is shown beside it. Each prints too its
expected learned requests per km (the rollouts' draw probabilities summed: a second estimate of
its rate, ``DriveResult.expected_lane_changes``) and its error in the paper's three
car-following metrics (avg speed, mean gap, total distance) against the experts per style.
``--train-set FIELD=JSON`` trains both with a TrainConfig field changed, to compare settings on
validation rollouts (``--rollout-seed``). The same metrics where no lane change confounds them
(``--no-car-following`` skips it): Style BC with the head and Style BC trained on the same table
without it, each driver driven ``--rollouts`` times in ``car_following`` (one ego lane) against
the experts on the same episodes.

Then (``--simulate-vehicles N``, default 300; 0 skips it) Style BC's drivers of all three styles
mixed drive ``simulate`` on a 10 km 3-lane highway at the scenario's 30 m/s limit (N cars,
every one learned, drivers drawn uniformly) for ``--simulate-duration`` s, their discretionary
lane changes the head's: per style the executed changes per km (``run.json``'s
``lane_changes_by_style``), beside the same run with SUMO's LC2013 deciding
(``--no-lane-changes``); checks the order of rates and 0 collisions. Exits 1 when a check fails.

    python benchmarks/lane_changes.py [--drivers-per-style 4] [--episodes 4] [--duration 60]
                                      [--seed 0] [--style-file F.toml] [--table OUT.parquet]
                                      [--rollouts 10] [--rollout-seed N] [--demos IN.parquet] [--prior none|idm]
                                      [--train-set FIELD=JSON ...]
                                      [--simulate-vehicles 300] [--simulate-duration 240] [--no-car-following]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from driverstyle.generate import generate
from driverstyle.lanes import lane_change_stats
from driverstyle.table import read_table, write_table

ORDER = ("aggressive", "conservative", "keep_speed")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drivers-per-style", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--duration", type=float, default=60.0, help="s per episode (the road allows up to 96 s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--style-file", default=None, help="styles to use instead of the built-in ones")
    ap.add_argument("--table", default=None, help="also write the demonstrations here")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    ap.add_argument("--rollouts", type=int, default=10, help="rollouts per driver of the learned clones (0: none)")
    ap.add_argument("--rollout-seed", type=int, default=None,
                    help="seed of the first rollout (default --seed + 1000); another value (e.g. 500) gives validation rollouts to choose settings on")
    ap.add_argument("--demos", default=None, help="read the demonstrations from this table instead of recording them")
    ap.add_argument("--prior", choices=("none", "idm"), default=None, help="the learned policies' prior (default: train's for the table)")
    ap.add_argument("--train-set", action="append", default=[], metavar="FIELD=JSON",
                    help="a TrainConfig field for both learned models, e.g. lane_class_power=0.5 or lane_incentive=true "
                         "(repeatable; default: train's), to compare settings on validation rollouts")
    ap.add_argument("--simulate-vehicles", type=int, default=300, help="cars on simulate's mixed-style highway (0: skip it)")
    ap.add_argument("--no-car-following", dest="car_following", action="store_false",
                    help="skip the car-following check in car_following (Style BC with and without the head)")
    ap.add_argument("--simulate-duration", type=float, default=240.0, help="s of simulate's mixed-style highway")
    args = ap.parse_args()
    args.train_set = train_settings(args.train_set, prior=args.prior)  # a bad one stops here, before any run

    start = time.perf_counter()
    if args.demos:
        table = read_table(args.demos)
    else:
        table = generate(scenario="lane_changing", style_file=args.style_file, drivers_per_style=args.drivers_per_style,
                         episodes=args.episodes, duration=args.duration, seed=args.seed, progress=False).table
    elapsed = time.perf_counter() - start
    if args.table:
        write_table(table, args.table)
    rows = lane_change_stats(table, by="style")
    figures = {"experts": rows}
    if not args.json:
        print(f"generate --scenario lane_changing: {args.drivers_per_style} drivers x {args.episodes} episodes x "
              f"{args.duration:g} s per style, seed {args.seed} ({elapsed:.0f} s)" + (f", read from {args.demos}" if args.demos else ""))
        _print_rows(rows)
    by = {r["group"]: r for r in rows}
    failures = _expert_checks(rows, by)
    if args.rollouts:
        failures += _learned(table, by, args, figures)
    if args.json:
        print(json.dumps(figures, indent=2))
    for f in failures:
        print(f"FAIL: {f}")
    if not failures:
        print("OK: every check passed")
    return 1 if failures else 0


def _print_rows(rows: list[dict]) -> None:
    print(f"{'style':<14}{'km':>7}{'changes':>9}{'L/R':>8}{'per km':>8}{'lead gap':>10}{'lag gap':>9}{'right lane':>12}{'collisions':>12}")
    gap = lambda v, width: f"{'-' if v != v else f'{v:.1f}m':>{width}}"  # noqa: E731 - NaN: no such change
    for r in rows:
        print(f"{r['group']:<14}{r['km']:>7.1f}{r['lane_changes']:>9}{r['left']:>4}/{r['right']:<3}{r['per_km']:>8.2f}"
              f"{gap(r['lead_gap'], 10)}{gap(r['lag_gap'], 9)}{r['right_lane_share']:>12.0%}{r['collisions']:>12}")


def _learned(table, demonstrated: dict, args, figures: dict) -> list[str]:
    """Style BC and BC learned from ``table`` with train's defaults, each driver driven
    ``args.rollouts`` times on fresh traffic, and the experts themselves (their true IDM and
    MOBIL parameters) on the same episodes; the checks of the module docstring, against those
    experts."""
    from driverstyle.drive import drive, drive_experts
    from driverstyle.lanes import lane_change_params
    from driverstyle.learn.recipe import default_config, learn

    failures = []
    # Other seeds than the demonstrations' (generate's episode seeds come from --seed).
    rollout_seed = args.seed + 1000 if args.rollout_seed is None else args.rollout_seed
    matched = None
    for algo in ("stylebc", "bc"):
        start = time.perf_counter()
        given = {} if args.prior is None else {"prior": args.prior}
        given.update(args.train_set)
        model = learn(table, algo=algo, config=default_config(table, algo=algo, **given), progress=False)
        trained = time.perf_counter() - start
        result = drive(model, all_drivers=True, scenario="lane_changing", episodes=args.rollouts, duration=args.duration,
                       seed=rollout_seed, progress=False)
        if matched is None:
            # The reference: the experts in the very traffic their clones met (the episodes'
            # seeds follow the driver's place in the model, the same in both models).
            clock = time.perf_counter()
            matched = drive_experts(model, list(model.driver_ids), scenario="lane_changing", episodes=args.rollouts,
                                    duration=args.duration, seed=rollout_seed, lane_change=lane_change_params(table))
            expert_rows = lane_change_stats(matched.table, by="style")
            figures["experts_matched"] = expert_rows
            experts = {r["group"]: r for r in expert_rows}
            if not args.json:
                print(f"\nexperts on the clones' episodes ({args.rollouts} x {args.duration:g} s per driver, seeds from {rollout_seed}; "
                      f"{time.perf_counter() - clock:.0f} s), {matched.collisions} collisions:")
                _print_rows(expert_rows)
            if matched.collisions:
                failures.append(f"experts: {matched.collisions} collision(s) on the rollout episodes")
        rows = lane_change_stats(result.table, by="style")
        for r in rows:  # the draws' expected requests per km: the count's mean, without its counting spread
            drivers = [d for d in result.expected_lane_changes if (model.driver_styles.get(d) or "") == r["group"]]
            r["expected_per_km"] = sum(result.expected_lane_changes[d] for d in drivers) / r["km"] if drivers and r["km"] else None
        figures[algo] = rows
        following = _car_following_errors(matched.table, result.table)
        figures[f"{algo}_car_following"] = following
        figures[f"{algo}_car_following_vs_demonstrations"] = _car_following_errors(table, result.table)
        if not args.json:
            print(f"\n{algo} ({model.config.prior} prior, lane-change head {'on' if model.has_lane_head else 'off'}; trained in {trained:.0f} s), "
                  f"{args.rollouts} rollouts x {args.duration:g} s per driver on fresh traffic ({time.perf_counter() - start - trained:.0f} s), "
                  f"{result.collisions} collisions:")
            _print_rows(rows)
            print("  expected learned requests per km (the draws' probabilities summed; the count's mean): "
                  + "; ".join(f"{r['group']} {r['expected_per_km']:.2f}" for r in rows if r.get("expected_per_km") is not None))
            print("  the paper's car-following metrics (Table 2), learned against the experts on the same episodes, per style: "
                  + "; ".join(f"{r['group']} avg speed {r['avg_speed']:+.1%}, mean gap {r['mean_gap']:+.1%}, distance {r['total_distance']:+.1%}"
                              for r in following))
        if result.collisions:
            failures.append(f"{algo}: {result.collisions} collision(s)")
        if algo != "stylebc":
            continue
        if args.simulate_vehicles:
            failures += _simulate_mixed(model, args, figures)
        by = {r["group"]: r for r in rows}
        if not args.json:
            print("  against the demonstrations instead (other traffic, the demonstrated episodes): "
                  + "; ".join(f"{style} {by[style]['per_km'] / d['per_km'] - 1:+.0%} per km" for style, d in demonstrated.items()
                              if style in by and d["per_km"] > 0))
        for style, expert in experts.items():
            mine = by.get(style)
            if mine is None:
                failures.append(f"stylebc drove no {style} driver")
                continue
            if expert["per_km"] == 0:
                if mine["lane_changes"]:
                    failures.append(f"stylebc {style}: {mine['lane_changes']} lane change(s) where the experts made none")
            elif abs(mine["per_km"] / expert["per_km"] - 1) > 0.20:
                failures.append(f"stylebc {style}: {mine['per_km']:.2f} lane changes/km, not within 20 % of the experts' {expert['per_km']:.2f}")
            for key in ("lead_gap", "lag_gap"):
                if expert[key] == expert[key] and not abs(mine[key] / expert[key] - 1) <= 0.15:
                    failures.append(f"stylebc {style}: median accepted {key.replace('_', ' ')} {mine[key]:.1f} m, not within 15 % of the experts' {expert[key]:.1f} m")
        intervals = gap_ratio_intervals(matched.table, result.table)
        figures["stylebc_gap_ratio_intervals"] = intervals
        if not args.json:
            print("  median accepted gaps, Style BC / experts, with 95 % intervals (paired bootstrap over the episodes): "
                  + "; ".join(f"{style} {key.replace('_gap', '')} {r['ratio']:.2f} ({r['low']:.2f}–{r['high']:.2f})"
                              for style, keys in intervals.items() for key, r in keys.items()))
        present = [s for s in ORDER if s in by]
        for faster, slower in zip(present, present[1:]):
            if not by[faster]["per_km"] > by[slower]["per_km"]:
                failures.append(f"stylebc: lane-change rate {faster} {by[faster]['per_km']:.2f}/km is not above {slower} {by[slower]['per_km']:.2f}/km")
        if args.car_following:
            failures += _car_following_alone(table, model, given, rollout_seed, args, figures)
    return failures


def gap_ratio_intervals(experts, learned, *, resamples: int = 2000, seed: int = 0) -> dict:
    """Per style and gap (lead_gap, lag_gap): the ratio of the learned rollouts' median accepted gap
    to the experts' on the same episodes, and its 95 % interval by a paired bootstrap over the
    episodes (an episode's id is the same in both tables: the same driver, seed and traffic), so
    that a reader can tell a miss of the ±15 % check from the spread of a median of few changes."""
    import numpy as np

    from driverstyle.lanes import lane_change_rows

    def changes(table):
        rows = lane_change_rows(table)
        rows["style"] = table["style"].astype(str).to_numpy()
        return rows[rows["decision"] != 0]

    mine, theirs = changes(learned), changes(experts)
    rng = np.random.default_rng(seed)
    out = {}
    for style in ORDER:
        episodes = sorted(set(experts.loc[experts["style"].astype(str) == style, "episode_id"]))
        if not episodes:
            continue
        for key in ("lead", "lag"):
            per = [{e: g[key].dropna().to_numpy() for e, g in frame[frame["style"] == style].groupby("episode")} for frame in (mine, theirs)]

            def ratio(sample):
                a, b = (np.concatenate([d.get(e, np.empty(0)) for e in sample]) for d in per)
                return np.median(a) / np.median(b) if len(a) and len(b) else np.nan

            whole = ratio(episodes)
            if not np.isfinite(whole):
                continue
            draws = np.array([ratio(rng.choice(episodes, size=len(episodes))) for _ in range(resamples)])
            low, high = np.nanpercentile(draws, [2.5, 97.5])
            out.setdefault(style, {})[f"{key}_gap"] = {"ratio": float(whole), "low": float(low), "high": float(high)}
    return out


def train_settings(items: list[str], *, prior: str | None = None) -> dict:
    """``--train-set FIELD=JSON`` items as TrainConfig overrides; a bad one stops the run in one line.
    Checked with the policy's ``prior`` (None: ``default_config``'s for Style BC and BC, "idm"),
    since some settings hold only with one (``lane_own_gain="driver"`` needs the idm prior)."""
    from dataclasses import fields

    from driverstyle.learn.config import TrainConfig
    from driverstyle.types import DriverstyleError

    known = {f.name for f in fields(TrainConfig)}
    out = {}
    for item in items:
        field, sep, value = item.partition("=")
        try:
            out[field.strip()] = json.loads(value)
        except json.JSONDecodeError:
            sep = ""
        if not sep or field.strip() not in known:
            raise SystemExit(f"{sys.argv[0]}: --train-set {item!r}: expected FIELD=JSON with a TrainConfig field "
                             f"({', '.join(sorted(known))}), e.g. lane_class_power=0.5")
    try:  # a value TrainConfig refuses, before any run
        TrainConfig(**{"prior": prior or "idm", **out})
    except DriverstyleError as exc:
        raise SystemExit(f"{sys.argv[0]}: --train-set: {exc}") from None
    return out


def _car_following_errors(experts, learned) -> list[dict]:
    """Per style, the learned rollouts' relative error in the paper's three car-following metrics
    (``stats``' avg_speed, mean_gap, total_distance: means over episodes) against the experts'."""
    from driverstyle.metrics import group_stats

    mine = {r["group"]: r for r in group_stats(learned, by="style")}
    out = []
    for r in group_stats(experts, by="style"):
        if r["group"] in mine:
            out.append({"group": r["group"], **{k: mine[r["group"]][k] / r[k] - 1 for k in ("avg_speed", "mean_gap", "total_distance")}})
    return out


def _car_following_alone(table, model, given: dict, rollout_seed: int, args, figures: dict) -> list[str]:
    """The paper's three car-following metrics where no lane change confounds them: Style BC with
    the head (``model``) and Style BC trained on the same table without it (``lane_changes``
    False: what the drivers' car-following was before the head), each driver driven
    ``args.rollouts`` times in ``car_following`` (one ego lane), against the experts on the same
    episodes. In ``lane_changing`` a clone that changes lanes at another moment than its expert
    meets another leader, and the metrics there mix that with the car-following. The metrics are
    printed, not checked (the two trainings differ by more than the head: their losses share θ);
    a collision is a failure."""
    from driverstyle.drive import drive, drive_experts
    from driverstyle.learn.recipe import default_config, learn

    start = time.perf_counter()
    plain = learn(table, algo="stylebc", config=default_config(table, algo="stylebc", **{**given, "lane_changes": False}), progress=False)
    kwargs = dict(scenario="car_following", episodes=args.rollouts, duration=args.duration, seed=rollout_seed)
    experts = drive_experts(model, list(model.driver_ids), **kwargs)
    errors, failures = {}, []
    for name, m in (("with the head", model), ("without it", plain)):
        result = drive(m, all_drivers=True, progress=False, **kwargs)
        errors[name] = _car_following_errors(experts.table, result.table)
        if result.collisions:
            failures.append(f"stylebc {name} in car_following: {result.collisions} collision(s)")
    figures["stylebc_car_following_alone"] = errors
    if not args.json:
        print(f"\nthe paper's car-following metrics in car_following ({args.rollouts} x {args.duration:g} s per driver, seeds from "
              f"{rollout_seed}; {time.perf_counter() - start:.0f} s), Style BC against the experts on the same episodes, per style "
              "(avg speed / mean gap / distance):")
        for name, rows in errors.items():
            print(f"  {name:<14}" + "; ".join(f"{r['group']} {r['avg_speed']:+.1%} / {r['mean_gap']:+.1%} / {r['total_distance']:+.1%}"
                                            for r in rows))
    return failures


def _simulate_mixed(model, args, figures: dict) -> list[str]:
    """``simulate`` with the styles mixed on a 3-lane highway: the head's lane changes, and LC2013's
    for the same drivers; the order of rates and 0 collisions checked for the head's."""
    import tempfile
    from pathlib import Path

    from driverstyle.sim.network import build_highway
    from driverstyle.simulate import assignment_from_flags, simulate

    failures = []
    with tempfile.TemporaryDirectory() as work:
        cfg = build_highway(Path(work) / "highway", vehicles=args.simulate_vehicles, lanes=3, speed=30.0,
                            duration=args.simulate_duration, seed=args.seed)
        runs = {}
        for head in (True, False):
            start = time.perf_counter()
            info = simulate(cfg, model, Path(work) / f"run_{head}", assignment=assignment_from_flags(share=1.0), seed=args.seed,
                            record="none", lane_changes=head, progress=False)
            runs["head" if head else "lc2013"] = info
            if not args.json:
                print(f"\nsimulate, mixed styles, {args.simulate_vehicles} cars on a 10 km 3-lane highway for {args.simulate_duration:g} s, "
                      f"lane changes by {'the head' if head else 'LC2013'} ({time.perf_counter() - start:.0f} s): "
                      f"{info['collisions']} collisions, {info['teleports']} teleports, {info['emergency_braking_warnings']} emergency braking")
                print(f"{'style':<14}{'km':>8}{'changes':>9}{'asked':>7}{'per km':>8}")
                for style, r in info["lane_changes_by_style"].items():
                    print(f"{style:<14}{r['km']:>8.1f}{r['changes']:>9}{r['requests']:>7}{r['per_km']:>8.2f}")
    figures["simulate"] = {k: {"lane_changes_by_style": v["lane_changes_by_style"], "collisions": v["collisions"],
                               "teleports": v["teleports"]} for k, v in runs.items()}
    head = runs["head"]
    if head["collisions"]:
        failures.append(f"simulate (head's lane changes): {head['collisions']} collision(s)")
    by = head["lane_changes_by_style"]
    present = [s for s in ORDER if s in by]
    for faster, slower in zip(present, present[1:]):
        if not by[faster]["per_km"] > by[slower]["per_km"]:
            failures.append(f"simulate: lane-change rate {faster} {by[faster]['per_km']:.2f}/km is not above {slower} {by[slower]['per_km']:.2f}/km")
    return failures


def _expert_checks(rows: list[dict], by: dict) -> list[str]:
    failures = []
    if sum(r["collisions"] for r in rows):
        failures.append(f"{sum(r['collisions'] for r in rows)} collision row(s)")
    present = [s for s in ORDER if s in by]
    for faster, slower in zip(present, present[1:]):
        if not by[faster]["per_km"] > by[slower]["per_km"]:
            failures.append(f"lane-change rate {faster} {by[faster]['per_km']:.2f}/km is not above {slower} {by[slower]['per_km']:.2f}/km")
    if "keep_speed" in by and by["keep_speed"]["lane_changes"]:
        failures.append(f"keep_speed made {by['keep_speed']['lane_changes']} discretionary lane change(s)")
    return [f"experts: {f}" for f in failures]


if __name__ == "__main__":
    sys.exit(main())
