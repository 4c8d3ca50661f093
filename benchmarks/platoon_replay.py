"""Platoon replay of the real I-80 chains: learned drivers against their calibrated IDM.

The shared NGSIM I-80 pairs (data/) hold chains of cars following each other
(:func:`driverstyle.platoon.find_chains`, ≥ 10 s of common time). The model is the default
`train` of the shared drivers on the first 70 % of every pair, the IDM their per-driver
calibration on the same 70 % (benchmarks/real_drivers.py's ``time_split``); the chains are
replayed in SUMO over the last 30 % of the pairs, head recorded, every other car driven by the
model (or its IDM) behind the simulated car ahead. The chains of the last 30 % are short (2–4 cars
behind the head), so the whole chains (up to 12 cars) are replayed too, and said to be: over them
both models have seen the first 70 % of each car's stretch.

Printed per chain position: spacing RMSE learned vs IDM and their ratio (target ≤ 0.85 at every
position), collision-free share of chains (target 100 %), and the speed standard deviation
recorded vs simulated at each chain's last car (target: within a factor of 1.25 either way).
Every replay is scored by the rule of ``driverstyle.segments`` (a collision never lowers an error).

``--validation`` runs the same on the validation split (the first 70 % of every pair split again
in time: fit on its first 70 %, replay the rest), where settings are chosen; never on the test.

    python benchmarks/platoon_replay.py [--model M.pt] [--profiles P.json] [--min-overlap 10] [--no-whole] [--validation]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from driverstyle.calibrate import calibrate, load_profiles
from driverstyle.importers import import_ngsim
from driverstyle.learn.model import load
from driverstyle.learn.recipe import learn
from driverstyle.platoon import MIN_OVERLAP, find_chains, platoon_replay

from real_drivers import DEFAULT_NGSIM, time_split

MIN_CHAINS = 10  # fewer chains than this in the last 30 %: the whole chains are the figure
TARGET_RATIO = 0.85  # learned / IDM spacing RMSE at every position
TARGET_STD = 1.25  # simulated / recorded speed std at the last position, either way


def _compare(test, model, idm: dict, min_overlap: float) -> dict:
    learned = platoon_replay(test, model=model, min_overlap=min_overlap, progress=False)
    calibrated = platoon_replay(test, idm=idm, min_overlap=min_overlap, progress=False)
    positions = []
    for a, b in zip(learned.by_position(), calibrated.by_position()):
        ratio = None if a["spacing_rmse"] is None else a["spacing_rmse"] / b["spacing_rmse"]
        positions.append({"position": a["position"], "chains": a["chains"], "learned": a, "idm": b, "spacing_ratio": ratio})
    last = positions[-1]
    std = last["learned"]["speed_std_ratio"]
    last["learned"]["speed_std_ratio_interval"] = last_std_interval(learned)
    return {
        "chains": len(learned.chains),
        "cars": sorted({len(c.segments) for c in learned.chains}),
        "seconds": sum(c.duration for c in learned.chains),
        "positions": positions,
        "collision_free": {"learned": learned.collision_free(), "idm": calibrated.collision_free()},
        "population": list(learned.population),
        "checks": {
            "spacing_ratio_every_position": all(p["spacing_ratio"] is not None and p["spacing_ratio"] <= TARGET_RATIO for p in positions[1:]),
            "collision_free_100": learned.collision_free() == 1.0,
            "last_speed_std_within": std is not None and 1 / TARGET_STD <= std <= TARGET_STD,
        },
    }


def last_std_interval(replay, *, resamples: int = 2000, seed: int = 0) -> list[float] | None:
    """95 % interval of the last cars' speed std ratio (mean simulated / mean recorded over the
    chains, as ``by_position``'s) by a bootstrap over the chains; None when a last car collided
    (the ratio has no figure then)."""
    import numpy as np

    cars = replay.cars()
    last = cars[cars["last"]]
    sim, obs = last["speed_std_sim"].to_numpy(), last["speed_std_obs"].to_numpy()
    if np.isnan(sim).any() or not len(sim):
        return None
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, len(sim), size=(resamples, len(sim)))
    ratios = sim[draws].mean(axis=1) / obs[draws].mean(axis=1)
    return [float(v) for v in np.percentile(ratios, [2.5, 97.5])]


def run(*, ngsim: Path = DEFAULT_NGSIM, model: Path | None = None, profiles: Path | None = None,
        min_overlap: float = MIN_OVERLAP, whole: bool = True, validation: bool = False) -> dict:
    """The figures above as a dict: ``split`` (chains of the last 30 %), ``whole`` (whole chains;
    with ``whole``, or when the split leaves fewer than :data:`MIN_CHAINS` chains), timings.
    ``model``/``profiles``: a trained model and profiles.json of the first 70 % (else trained and
    calibrated here). ``validation``: the same on the first 70 % alone (its first 70 % fits, the
    rest is replayed; ``model``/``profiles`` then of that first 49 %), the split to choose
    settings on."""
    table = import_ngsim(ngsim).table
    fit, test = time_split(table, 0.7)
    if validation:
        # Settings are chosen here, never on the test part: the first 70 % split again in time.
        table = fit
        fit, test = time_split(fit, 0.7)
    timings = {}
    t0 = time.perf_counter()
    learned = load(model) if model else learn(fit, progress=False)
    timings["model"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    idm = load_profiles(profiles) if profiles else {p.driver_id: p.idm for p in calibrate(fit, workers=2, progress=False)}
    timings["idm"] = time.perf_counter() - t0
    out = {"min_overlap": min_overlap, "drivers": int(table["driver_id"].nunique()),
           "model": str(model) if model else f"default train on the first {'49' if validation else '70'} %",
           "profiles": str(profiles) if profiles else f"default calibrate on the first {'49' if validation else '70'} %",
           "validation": validation}
    split_chains = len(find_chains(test, min_overlap=min_overlap))
    if split_chains >= MIN_CHAINS:
        t0 = time.perf_counter()
        out["split"] = _compare(test, learned, idm, min_overlap)
        timings["split replay"] = time.perf_counter() - t0
    else:
        part = "the validation stretch" if validation else "the last 30 %"
        out["split"] = {"chains": split_chains, "note": f"fewer than {MIN_CHAINS} chains in {part}: whole chains replayed instead"}
        whole = True
    if whole:
        t0 = time.perf_counter()
        out["whole"] = _compare(table, learned, idm, min_overlap)
        out["whole"]["note"] = ("whole chains: the first 70 % of every car's stretch" + (" of the first 70 %" if validation else "")
                                + " was training data for both models")
        timings["whole replay"] = time.perf_counter() - t0
    out["timings"] = timings
    return out


def _fmt(v, spec=".2f") -> str:
    return "—" if v is None else format(v, spec)


def show(name: str, part: dict) -> None:
    if "positions" not in part:
        print(f"\n{name}: {part['chains']} chain(s); {part['note']}")
        return
    print(f"\n{name}: {part['chains']} chains of {min(part['cars'])}–{max(part['cars'])} cars behind a replayed head, "
          f"{part['seconds']:.0f} s in all{'; ' + part['note'] if 'note' in part else ''}")
    print(f"{'position':>8} {'chains':>6} {'learned m':>10} {'IDM m':>8} {'ratio':>6} {'std sim L':>10} {'std sim IDM':>12} {'std rec':>8} {'coll L':>7} {'coll IDM':>9}")
    for p in part["positions"]:
        a, b = p["learned"], p["idm"]
        label = "head" if p["position"] == 0 else str(p["position"])
        print(f"{label:>8} {p['chains']:>6} {_fmt(a['spacing_rmse']):>10} {_fmt(b['spacing_rmse']):>8} {_fmt(p['spacing_ratio']):>6} "
              f"{_fmt(a['speed_std_sim']):>10} {_fmt(b['speed_std_sim']):>12} {a['speed_std_obs']:>8.2f} {a['collisions']:>7} {b['collisions']:>9}")
    cf, checks = part["collision_free"], part["checks"]
    last = part["positions"][-1]["learned"]
    print(f"  collision-free chains: learned {cf['learned']:.0%}, IDM {cf['idm']:.0%} (target 100 %) "
          f"{'ok' if checks['collision_free_100'] else 'MISSED'}")
    print(f"  learned / IDM spacing RMSE <= {TARGET_RATIO} at every position: {'ok' if checks['spacing_ratio_every_position'] else 'MISSED'}")
    interval = last.get("speed_std_ratio_interval")
    print(f"  last car's speed std, simulated / recorded (learned): {_fmt(last['speed_std_ratio'])} "
          + (f"(95 % over the chains {interval[0]:.2f}–{interval[1]:.2f}) " if interval else "")
          + f"(target {1 / TARGET_STD:.2f}–{TARGET_STD}) {'ok' if checks['last_speed_std_within'] else 'MISSED'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ngsim", type=Path, default=DEFAULT_NGSIM)
    ap.add_argument("--model", type=Path, default=None, help="model.pt trained on the first 70 %% (of the first 70 %% with --validation; default: train one)")
    ap.add_argument("--profiles", type=Path, default=None, help="profiles.json calibrated on the first 70 %% (of the first 70 %% with --validation; default: calibrate)")
    ap.add_argument("--min-overlap", type=float, default=MIN_OVERLAP)
    ap.add_argument("--no-whole", action="store_true", help="only the replayed part, the last 30 %% or the validation stretch (unless it has too few chains)")
    ap.add_argument("--validation", action="store_true",
                    help="the validation split instead: fit on the first 70 %% of the first 70 %% of every pair, replay the rest of the first 70 %%")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()
    out = run(ngsim=args.ngsim, model=args.model, profiles=args.profiles, min_overlap=args.min_overlap, whole=not args.no_whole,
              validation=args.validation)
    print(f"NGSIM I-80: {out['drivers']} drivers; model: {out['model']}; IDM: {out['profiles']}")
    show("Platoon replay over the validation stretch (49–70 % of every pair)" if args.validation else
         "Platoon replay over the last 30 % of every pair", out["split"])
    if "whole" in out:
        show("Platoon replay of the whole chains", out["whole"])
    print("\ntimings: " + ", ".join(f"{k} {v:.0f} s" for k, v in out["timings"].items()))
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
