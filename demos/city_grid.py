"""Learned NGSIM drivers in a city grid with traffic lights, beside the same grid driven by IDM.

Builds a grid of streets with a traffic light at every inner junction (SUMO's netgenerate) and
random car trips (randomTrips.py), all of vType ``car`` with SUMO's IDM; learns a Style BC
profile per driver of the shared NGSIM I-80 extract (or takes --model); then runs the grid
twice with the same demand and seed: all IDM, and a third of the cars driven by learned
profiles (`driverstyle simulate --share 0.33`). Writes comparison.json and comparison.png
(travel times from SUMO's tripinfo, time headways from the trajectory table) and prints them.

    python demos/city_grid.py --out city                 # NGSIM profiles, a 4×4-block grid, ~2 min
    python demos/city_grid.py --out tiny --tiny          # built-in styles, a small grid, seconds
"""

import argparse
import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd

from driverstyle.generate import generate
from driverstyle.importers import import_ngsim
from driverstyle.learn.model import TrainConfig, load, save
from driverstyle.learn.train import train
from driverstyle.sim.network import build_city_grid
from driverstyle.simulate import assignment_from_flags, simulate

NGSIM = Path(__file__).resolve().parents[1] / "data/ngsim_i80_0400_0415_pairs.parquet"  # shipped in the repository
I80_LIMIT = 29.06  # m/s, 65 mph: the road the NGSIM drivers drove (the speed-limit transfer's reference)
BUILTIN_LIMIT = 30.0  # m/s, the built-in car_following highway


def travel_times(tripinfo: Path) -> pd.Series:
    """Trip durations (s) by vehicle id, from SUMO's tripinfo output."""
    trips = ET.parse(tripinfo).getroot().iter("tripinfo")
    return pd.Series({t.get("id"): float(t.get("duration")) for t in trips}, name="travel_time")


def headways(table: pd.DataFrame) -> pd.DataFrame:
    """Time headway (gap / speed, s) of every moving row with a leader, with the vehicle's kind."""
    moving = table[(table["speed"] > 2.0) & table["gap"].notna()]
    return pd.DataFrame({"vehicle_id": moving["vehicle_id"], "learned": moving["learned"], "headway": moving["gap"] / moving["speed"]})


def summary(run: dict, trips: pd.Series, heads: pd.DataFrame, learned_ids: set[str]) -> dict:
    is_learned = trips.index.isin(list(learned_ids))
    out = {k: run[k] for k in ("inserted", "arrived", "learned", "collisions", "teleports", "emergency_braking_warnings",
                               "envelope_interventions", "vehicle_updates_per_second")}
    out["all_trips_arrived"] = run["arrived"] == run["inserted"] and len(trips) == run["inserted"]
    out["travel_time_mean_s"] = float(trips.mean())
    out["travel_time_mean_learned_s"] = float(trips[is_learned].mean()) if is_learned.any() else None
    out["travel_time_mean_idm_s"] = float(trips[~is_learned].mean()) if (~is_learned).any() else None
    for kind, rows in (("learned", heads[heads["learned"]]), ("idm", heads[~heads["learned"]])):
        out[f"headway_median_{kind}_s"] = float(rows["headway"].median()) if len(rows) else None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--model", type=Path, default=None, help="a model.pt to use instead of learning one")
    ap.add_argument("--ngsim", type=Path, default=NGSIM, help="NGSIM extract the profiles are learned from")
    ap.add_argument("--share", type=float, default=1 / 3, help="share of the cars driven by learned profiles")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tiny", action="store_true", help="built-in styles, a 2×2-block grid and 60 s of trips")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    # 1. The profiles: Style BC, one style vector per NGSIM driver (or per generated driver).
    reference = I80_LIMIT
    if args.model is not None:
        model_path = args.model
    else:
        model_path = args.out / "model.pt"
        if args.tiny or not args.ngsim.is_file():
            table = generate(styles=["aggressive", "conservative", "keep_speed"], drivers_per_style=2, episodes=2,
                             duration=10.0, seed=args.seed, progress=False).table
            reference = BUILTIN_LIMIT
        else:
            table = import_ngsim(args.ngsim).table
        save(train(table, config=TrainConfig(epochs=3 if args.tiny else 10, seed=args.seed), progress=False), model_path)
    model = load(model_path)
    print(f"model: {model.algo}, {len(model.driver_ids)} drivers ({model_path})")

    # 2. The city: built by SUMO's own tools, at demo time.
    size = dict(blocks=2, block_length=150.0, trips_until=60.0, period=2.0) if args.tiny else dict(blocks=4, block_length=200.0, trips_until=600.0, period=1.5)
    cfg = build_city_grid(args.out / "grid", seed=args.seed, **size)
    print(f"city grid: {cfg}")

    # 3. The same demand twice: all IDM, then a share of the cars learned.
    results = {}
    for name, share in (("idm", 0.0), ("learned", args.share)):
        run = simulate(cfg, model, args.out / name, assignment=assignment_from_flags(share=share), record="all",
                       seed=args.seed, reference_speed=reference, model_path=str(model_path), progress=False)
        table = pd.read_parquet(args.out / name / "trajectories.parquet")
        learned_ids = set(table.loc[table["learned"], "vehicle_id"])
        heads = headways(table)
        results[name] = (summary(run, travel_times(args.out / name / "tripinfo.xml"), heads, learned_ids), heads,
                         travel_times(args.out / name / "tripinfo.xml"), learned_ids)

    comparison = {name: r[0] for name, r in results.items()}
    (args.out / "comparison.json").write_text(json.dumps(comparison, indent=2))
    keys = list(comparison["idm"])
    print(f"\n{'':34} {'all IDM':>12} {'learned ' + format(args.share, '.0%'):>14}")
    for k in keys:
        fmt = lambda v: "—" if v is None else (f"{v:.2f}" if isinstance(v, float) else str(v))  # noqa: E731
        print(f"{k:34} {fmt(comparison['idm'][k]):>12} {fmt(comparison['learned'][k]):>14}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    _, _, trips_idm, _ = results["idm"]
    _, heads_l, trips_l, ids_l = results["learned"]
    bins = np.linspace(0, max(trips_idm.max(), trips_l.max()), 30)
    ax1.hist(trips_idm, bins=bins, alpha=0.5, label="all IDM")
    ax1.hist(trips_l[trips_l.index.isin(list(ids_l))], bins=bins, alpha=0.5, label="learned cars (mixed run)")
    ax1.hist(trips_l[~trips_l.index.isin(list(ids_l))], bins=bins, histtype="step", label="IDM cars (mixed run)")
    ax1.set(xlabel="travel time (s)", ylabel="trips", title="Travel times")
    ax1.legend()
    hb = np.linspace(0, 6, 40)
    ax2.hist(results["idm"][1]["headway"], bins=hb, density=True, alpha=0.5, label="all IDM")
    ax2.hist(heads_l.loc[heads_l["learned"], "headway"], bins=hb, density=True, alpha=0.5, label="learned cars")
    ax2.set(xlabel="time headway gap/speed (s), moving with a leader", ylabel="density", title="Headways")
    ax2.legend()
    fig.tight_layout()
    fig.savefig(args.out / "comparison.png", dpi=110)
    print(f"\nwrote {args.out / 'comparison.json'} and {args.out / 'comparison.png'}")


if __name__ == "__main__":
    main()
