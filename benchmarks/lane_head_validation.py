"""Validation of the lane-change head's class weighting (``TrainConfig.lane_class_power``).

Splits a ``lane_changing`` table by episode (each driver's last episode validates, the others
train), trains Style BC (and BC) per setting, and prints on the validation episodes, open loop;
with ``--experts-seed N`` it trains on the whole table and validates instead on the experts
themselves driven in fresh traffic (``drive_experts`` with each driver's true IDM and MOBIL
parameters, ``--experts-rollouts`` × 60 s per driver from seed N), traffic the table never saw:

- ``nll``: the head's calibrated categorical NLL of the recorded keep/left/right per row (nats,
  ×1000), Style BC with each row's own driver;
- ``rate``: the expected lane changes per km, Σ_rows (1 − p_keep) over the km driven, per style,
  against the experts' recorded rate on the same episodes;
- ``lift``: the mean change probability on the rows where the expert started a change over the
  mean on the other rows (how well the head tells the moments apart; 1 is blind);
- ``after the rule``: the expected rate once MOBIL's safety criterion has dropped the changes it
  refuses (``lane_safety.safe_sides``, as every adapter does in closed loop): what a driver can
  keep of its learned rate, against the experts' changes that the rule passes. With
  ``TrainConfig.lane_safety`` the head never offers the others.

    python benchmarks/lane_head_validation.py TABLE.parquet [--powers 0 0.5 1] [--prior none|idm]
                                              [--epochs N] [--seed 0] [--algo stylebc|bc]
                                              [--lane-safety on off] [--experts-seed N [--experts-rollouts 10]]
                                              [--train-set FIELD=JSON ...]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import numpy as np
import pandas as pd

from driverstyle.lanes import lane_change_stats
from driverstyle.learn.networks import labels_under_rule
from driverstyle.learn.observation import (
    episode_codes, features_from_table, lane_features_from_table, lane_labels_from_table, open_lane_sides, safe_lane_sides,
    since_lane_change,
)
from driverstyle.learn.recipe import default_config
from driverstyle.learn.train import train
from driverstyle.table import read_table
from lane_changes import train_settings  # benchmarks/, the script's own folder


def split_by_episode(table: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Each driver's last episode (by episode id) validates; the others train."""
    _, keys = episode_codes(table)
    last = keys.groupby("driver_id")["episode_id"].max()
    is_val = table["episode_id"].astype(str).to_numpy() == last.reindex(table["driver_id"].astype(str)).to_numpy()
    return table[~is_val].reset_index(drop=True), table[is_val].reset_index(drop=True)


def head_figures(model, val: pd.DataFrame) -> dict:
    """Open-loop figures of the head on ``val`` (see the module docstring)."""
    index = model.lookup(val["driver_id"].astype(str)) if model.uses_styles else None
    features, lanes = features_from_table(val, history=model.config.history), lane_features_from_table(val)
    since = since_lane_change(val)
    probs = model.lane_change_probs(features, lanes, index, since_change=since)
    safe = safe_lane_sides(lanes, features[:, 0])
    kept = probs[:, 1] * safe[:, 0] + probs[:, 2] * safe[:, 1]  # left, right: what the rule lets through
    # A recorded change the model's rules refuse scores as keep, as in training (labels_under_rule).
    sides = open_lane_sides(lanes, features[:, 0], since, safety=model.config.lane_safety, rest=model.config.lane_rest)
    recorded = lane_labels_from_table(val)
    labels = labels_under_rule(recorded, sides)
    nll = float(-np.log(np.maximum(probs[np.arange(len(val)), labels], 1e-12)).mean())
    change = 1.0 - probs[:, 0]
    moved = labels != 0
    lift = float(change[moved].mean() / change[~moved].mean()) if moved.any() else float("nan")
    stats = {r["group"]: r for r in lane_change_stats(val, by="style")}
    passed = labels_under_rule(recorded, safe) != 0  # the recorded changes the rule passes
    rates = {}
    for style, r in stats.items():
        rows = (val["style"].astype(str) == style).to_numpy()
        rates[style] = (float(change[rows].sum()) / r["km"], r["per_km"], float(kept[rows].sum()) / r["km"], float(passed[rows].sum()) / r["km"])
    return {"nll": nll, "lift": lift, "rates": rates}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("table")
    ap.add_argument("--powers", type=float, nargs="+", default=[0.0, 0.5, 1.0])
    ap.add_argument("--prior", default=None)
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--algo", default="stylebc")
    ap.add_argument("--lane-safety", nargs="+", choices=["on", "off"], default=["on"], help="TrainConfig.lane_safety settings to compare")
    ap.add_argument("--experts-seed", type=int, default=None,
                    help="validate on the experts driven in fresh traffic from this seed, the model trained on the whole table")
    ap.add_argument("--experts-rollouts", type=int, default=10, help="rollouts of 60 s per driver with --experts-seed")
    ap.add_argument("--train-set", action="append", default=[], metavar="FIELD=JSON", help="a TrainConfig field changed (repeatable)")
    args = ap.parse_args()
    settings = train_settings(args.train_set, prior=args.prior)  # a bad one stops here, before any run
    table = read_table(args.table)
    fit, val = (table, None) if args.experts_seed is not None else split_by_episode(table)
    given = {k: v for k, v in (("prior", args.prior), ("epochs", args.epochs), ("seed", args.seed)) if v is not None}
    base = default_config(fit, algo=args.algo, **{**given, **settings})  # --train-set wins over --seed/--epochs/--prior
    print(f"{args.table}: {len(fit)} training rows, " + ("the experts in fresh traffic validating" if val is None else f"{len(val)} validation rows")
          + f"; {args.algo}, prior {base.prior}, {base.epochs} epochs, seed {args.seed}")
    for safety in args.lane_safety:
        for power in args.powers:
            start = time.perf_counter()
            config = replace(base, lane_class_power=power, lane_changes=True, lane_safety=safety == "on")
            model = train(fit, algo=args.algo, config=config, progress=False)
            if val is None:  # the experts in traffic the table never saw (the same for every setting)
                val = _experts(model, table, seed=args.experts_seed, rollouts=args.experts_rollouts)
            f = head_figures(model, val)
            rates = "  ".join(f"{s} {p:.2f}/{e:.2f} (after the rule {k:.2f}/{ek:.2f})" for s, (p, e, k, ek) in sorted(f["rates"].items()))
            print(f"lane_safety {safety}, power {power:g}: nll {1000 * f['nll']:.2f} mnats/row, lift {f['lift']:.1f}, "
                  f"per km learned/expert: {rates} ({time.perf_counter() - start:.0f} s)", flush=True)
    return 0


def _experts(model, table: pd.DataFrame, *, seed: int, rollouts: int) -> pd.DataFrame:
    """The table's drivers as their true IDM and MOBIL experts, ``rollouts`` × 60 s each in fresh
    lane_changing traffic from ``seed``."""
    from driverstyle.drive import drive_experts
    from driverstyle.lanes import lane_change_params

    return drive_experts(model, list(model.driver_ids), scenario="lane_changing", episodes=rollouts, duration=60.0, seed=seed,
                         lane_change=lane_change_params(table)).table


if __name__ == "__main__":
    sys.exit(main())
