"""Real drivers: the shared NGSIM I-80 pairs, calibrated IDM vs BC vs Style BC, and identification.

Each episode is split in time: its first 70 % fits (IDM) or trains (BC, Style BC), its last 30 %
tests. On the test part, leader replay in SUMO drives each driver's follower from the recorded
state behind the recorded leader with (a) its own calibrated IDM, (b) one pooled IDM, (c) BC,
(d) Style BC with its embedding, (e) Style BC with 1 s of observation history, fine-tuned in
closed loop by a differentiable leader replay of the first 70 % (``driverstyle.learn.finetune``).
Printed: median spacing RMSE and NRMSE over drivers, and the share of drivers whose replay is
collision-free. Then identification: Style BC trained on the first 70 %
ranks the known drivers on the last 30 % (top-1, top-5); and on synthetic demonstrations of 12
drivers, from one fresh 20-s episode each.

Targets: Style BC ≤ 0.8 × the per-driver IDM's median spacing RMSE; every model collision-free for
≥ 95 % of drivers; a published reference (one pooled IDM calibrated on 100 NGSIM I-80 pairs):
3.18 m mean spacing RMSE per pair on held-out pairs. Identification top-1 ≥ 60 %, top-5 ≥ 85 %
on NGSIM; top-1 ≥ 90 % on the synthetic drivers.

    python benchmarks/real_drivers.py [--ngsim PATH] [--drivers N]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from driverstyle.calibrate import calibrate
from driverstyle.learn.finetune import FinetuneConfig, finetune_replay
from driverstyle.generate import generate
from driverstyle.identify import identify
from driverstyle.importers import import_ngsim
from driverstyle.learn.model import TrainConfig
from driverstyle.learn.train import train
from driverstyle.replay import leader_replay, replay_metrics

FINETUNE_HISTORY = 10  # rows (1 s at 0.1 s) of observation history for the fine-tuned Style BC
DEFAULT_NGSIM = Path(__file__).resolve().parents[2] / "shared/data/ngsim_i80_0400_0415_pairs.parquet"


def time_split(table: pd.DataFrame, share: float = 0.7) -> tuple[pd.DataFrame, pd.DataFrame]:
    """First ``share`` of every episode's rows, and the rest (as separate episodes)."""
    rank = table.groupby("episode_id").cumcount()
    size = table.groupby("episode_id")["t"].transform("size")
    first = rank < np.floor(size * share)
    return table[first].reset_index(drop=True), table[~first].reset_index(drop=True)


def summarise(name: str, metrics: pd.DataFrame) -> dict:
    row = {
        "model": name,
        "median spacing RMSE m": float(metrics["spacing_rmse"].median()),
        "mean spacing RMSE m": float(metrics["spacing_rmse"].mean()),
        "median spacing NRMSE": float(metrics["spacing_nrmse"].median()),
        "collision-free drivers": float((metrics["collisions"] == 0).mean()),
    }
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ngsim", type=Path, default=DEFAULT_NGSIM)
    ap.add_argument("--drivers", type=int, default=None, help="only the first N drivers (default: all)")
    args = ap.parse_args()

    table = import_ngsim(args.ngsim).table
    if args.drivers:
        table = table[table["driver_id"].isin(sorted(table["driver_id"].unique())[: args.drivers])]
    fit, test = time_split(table)
    print(f"NGSIM: {table['driver_id'].nunique()} drivers, {len(fit)} rows to fit/train, {len(test)} to test")

    rows, timings = [], {}
    t0 = time.perf_counter()
    per_driver = {p.driver_id: p.idm for p in calibrate(fit, workers=2, progress=False)}
    timings["calibrate per driver"] = time.perf_counter() - t0
    rows.append(summarise("IDM per driver", replay_metrics(leader_replay(test, idm=per_driver, progress=False))))
    t0 = time.perf_counter()
    pooled = {p.driver_id: p.idm for p in calibrate(fit, pooled=True, workers=1, progress=False)}
    timings["calibrate pooled"] = time.perf_counter() - t0
    rows.append(summarise("IDM pooled", replay_metrics(leader_replay(test, idm=pooled, progress=False))))
    models = {}
    for algo, name in (("bc", "BC"), ("stylebc", "Style BC")):
        t0 = time.perf_counter()
        models[algo] = train(fit, algo=algo, config=TrainConfig(seed=0), progress=False)
        timings[f"train {name}"] = time.perf_counter() - t0
        rows.append(summarise(name, replay_metrics(leader_replay(test, model=models[algo], progress=False))))
    t0 = time.perf_counter()
    base = train(fit, algo="stylebc", config=TrainConfig(seed=0, history=FINETUNE_HISTORY), progress=False)
    models["finetuned"] = finetune_replay(base, fit, config=FinetuneConfig(seed=0))
    timings["train + fine-tune Style BC"] = time.perf_counter() - t0
    rows.append(summarise("Style BC + replay fine-tune", replay_metrics(leader_replay(test, model=models["finetuned"], progress=False))))
    result = pd.DataFrame(rows).set_index("model")
    print("\nleader replay on the last 30 % of every episode (SUMO)")
    print(result.to_string(float_format=lambda v: f"{v:.3f}"))
    for name in ("Style BC", "Style BC + replay fine-tune"):
        ratio = result.loc[name, "median spacing RMSE m"] / result.loc["IDM per driver", "median spacing RMSE m"]
        print(f"{name} / per-driver IDM median spacing RMSE: {ratio:.2f} (target <= 0.8)")
    print("reference: pooled IDM 3.18 m mean per pair on held-out pairs")
    print("timings: " + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items()))

    truth = test.groupby("episode_id")["driver_id"].first()
    print()
    for label, key, method in (("Style BC, NLL", "stylebc", "nll"), ("Style BC, replay", "stylebc", "replay"), ("fine-tuned, replay", "finetuned", "replay")):
        ranks = identify(models[key], test, method=method)
        top1 = np.mean([r["driver_id"] == truth[r["episode_id"]] for r in ranks])
        top5 = np.mean([truth[r["episode_id"]] in r["top"] for r in ranks])
        print(f"identification on NGSIM ({label}; last 30 %, {len(ranks)} episodes): top-1 {top1:.0%} (target >= 60%), "
              f"top-5 {top5:.0%} (target >= 85%)")

    demos = generate(drivers_per_style=4, episodes=5, duration=20.0, seed=0, progress=False).table
    # The same drivers (drawn from the seed) with a sixth, unseen episode each.
    fresh = generate(drivers_per_style=4, episodes=6, duration=20.0, seed=0, progress=False).table
    fresh = fresh[fresh["episode_id"].str.endswith("ep005")]
    model = train(demos, config=TrainConfig(seed=0), progress=False)
    ranks = identify(model, fresh)
    truth = fresh.groupby("episode_id")["driver_id"].first()
    top1 = np.mean([r["driver_id"] == truth[r["episode_id"]] for r in ranks])
    print(f"identification on 12 synthetic drivers (one unseen 20-s episode each): top-1 {top1:.0%} (target >= 90%)")


if __name__ == "__main__":
    main()
