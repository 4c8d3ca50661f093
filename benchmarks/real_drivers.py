"""Real drivers: the NGSIM I-80 pairs shipped in data/, learned models (default `train`) against
calibrated IDM, by leader replay in SUMO, every model with its default settings.

Protocols (issue 13):

- **T**, known drivers, later time: the first 70 % of each pair trains (or fits), the last 30 %
  tests by leader replay from its recorded start. Per-driver IDM, pooled IDM, BC, Style BC.
- **N**, new drivers: 5 folds by driver; the model trains on 4, the 5th are new to it.
  (a) profiled (`driverstyle profile`) from the first 30 % of each new driver's pair, tested on
  the last 70 %, against per-driver IDM calibrated on the same 30 %; (b) not profiled, the
  population policy over the whole pair, against one pooled IDM calibrated on the training
  folds' whole pairs.
- **short**: the pairs cut to their first 20 s, protocol T.

Printed: median and mean spacing RMSE over drivers (m), collision-free drivers, the ratios the
issue's targets name, training and profiling times. Every replay is scored by the rule of
``driverstyle.segments`` (a collision never lowers a score).

    python benchmarks/real_drivers.py [--ngsim PATH] [--protocols T,N,short] [--folds 5] [--drivers N]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from driverstyle.calibrate import calibrate
from driverstyle.identify import identify
from driverstyle.importers import import_ngsim
from driverstyle.learn.profile import profile
from driverstyle.learn.recipe import learn
from driverstyle.replay import leader_replay, replay_metrics

DEFAULT_NGSIM = Path(__file__).resolve().parents[1] / "data/ngsim_i80_0400_0415_pairs.parquet"
PUBLISHED_POOLED_IDM = 3.18  # m, mean spacing RMSE over whole held-out I-80 pairs (one IDM, 100 pairs)


def time_split(table: pd.DataFrame, share: float = 0.7) -> tuple[pd.DataFrame, pd.DataFrame]:
    """First ``share`` of every episode's rows, and the rest (as separate episodes)."""
    rank = table.groupby("episode_id").cumcount()
    size = table.groupby("episode_id")["t"].transform("size")
    first = rank < np.floor(size * share)
    return table[first].reset_index(drop=True), table[~first].reset_index(drop=True)


def first_seconds(table: pd.DataFrame, seconds: float) -> pd.DataFrame:
    """Every episode cut to its first ``seconds``."""
    start = table.groupby("episode_id")["t"].transform("min")
    return table[table["t"] < start + seconds - 1e-9].reset_index(drop=True)


def replayed(table: pd.DataFrame, **how) -> pd.DataFrame:
    return replay_metrics(leader_replay(table, progress=False, **how))


def row(name: str, metrics: pd.DataFrame) -> dict:
    return {"model": name, "median m": float(metrics["spacing_rmse"].median()), "mean m": float(metrics["spacing_rmse"].mean()),
            "collision-free": float((metrics["collisions"] == 0).mean()), "drivers": len(metrics)}


def show(title: str, rows: list[dict]) -> pd.DataFrame:
    frame = pd.DataFrame(rows).set_index("model")
    print(f"\n{title}\n{frame.to_string(float_format=lambda v: f'{v:.3f}')}", flush=True)
    return frame


def ratio(frame: pd.DataFrame, a: str, b: str, target: float) -> None:
    r = frame.loc[a, "median m"] / frame.loc[b, "median m"]
    print(f"  {a} / {b} (median): {r:.2f}  (target <= {target}) {'ok' if r <= target else 'MISSED'}", flush=True)


def idm_per_driver(table: pd.DataFrame, **kw) -> dict:
    return {p.driver_id: p.idm for p in calibrate(table, workers=2, progress=False, **kw)}


def protocol_t(table: pd.DataFrame, title: str, timings: dict) -> pd.DataFrame:
    fit, test = time_split(table)
    rows = [row("IDM per driver", replayed(test, idm=idm_per_driver(fit)))]
    pooled = idm_per_driver(fit, pooled=True)
    rows.append(row("IDM pooled", replayed(test, idm=pooled)))
    for algo, name in (("bc", "BC"), ("stylebc", "Style BC")):
        t0 = time.perf_counter()
        model = learn(fit, algo=algo, progress=False)
        timings[f"{title}: train {name}"] = time.perf_counter() - t0
        rows.append(row(name, replayed(test, model=model)))
    truth = test.groupby("episode_id")["driver_id"].first()
    ranks = identify(model, test)
    top1 = np.mean([r["driver_id"] == truth[r["episode_id"]] for r in ranks])
    top5 = np.mean([truth[r["episode_id"]] in r["top"] for r in ranks])
    frame = show(f"{title}: leader replay of the last 30 % of every pair (SUMO)", rows)
    ratio(frame, "Style BC", "IDM per driver", 0.75 if title == "T" else 1.0)
    ratio(frame, "Style BC", "BC", 0.9 if title == "T" else 1.0)
    print(f"  identification of the test episodes (Style BC, Eq. 6 by NLL): top-1 {top1:.0%}, top-5 {top5:.0%}", flush=True)
    return frame


def protocol_n(table: pd.DataFrame, folds: int, timings: dict) -> None:
    drivers = np.array(sorted(table["driver_id"].unique()))
    fold_of = dict(zip(drivers, np.random.default_rng(0).permutation(len(drivers)) % folds))
    parts = {k: [] for k in ("idm30", "profiled", "pooled", "population")}
    profile_seconds = []
    for k in range(folds):
        train_part = table[table["driver_id"].map(fold_of) != k]
        new = table[table["driver_id"].map(fold_of) == k]
        first, rest = time_split(new, 0.3)
        t0 = time.perf_counter()
        model = learn(train_part, progress=False)
        timings[f"N fold {k}: train"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        profiled = profile(model, first).model
        profile_seconds.append((time.perf_counter() - t0) / new["driver_id"].nunique())
        parts["profiled"].append(replayed(rest, model=profiled))
        parts["idm30"].append(replayed(rest, idm=idm_per_driver(first)))
        parts["population"].append(replayed(new, model=model))
        pooled = next(iter(idm_per_driver(train_part, pooled=True).values()))
        parts["pooled"].append(replayed(new, idm={d: pooled for d in new["driver_id"].unique()}))
        print(f"fold {k + 1}/{folds} done", flush=True)
    merged = {k: pd.concat(v) for k, v in parts.items()}
    a = show("N (a): new drivers profiled from the first 30 % of their pair, tested on the last 70 %",
             [row("IDM per driver (30 %)", merged["idm30"]), row("Style BC profiled", merged["profiled"])])
    ratio(a, "Style BC profiled", "IDM per driver (30 %)", 0.8)
    b = show("N (b): new drivers, not profiled, whole pair",
             [row("IDM pooled (training folds)", merged["pooled"]), row("Style BC population policy", merged["population"])])
    ratio(b, "Style BC population policy", "IDM pooled (training folds)", 0.85)
    print(f"  published pooled IDM on held-out pairs: {PUBLISHED_POOLED_IDM} m mean; population policy mean "
          f"{b.loc['Style BC population policy', 'mean m']:.2f} m", flush=True)
    print(f"  profile: median {np.median(profile_seconds):.2f} s per driver (target <= 5 s)", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ngsim", type=Path, default=DEFAULT_NGSIM)
    ap.add_argument("--protocols", default="T,N,short")
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--drivers", type=int, default=None, help="only the first N drivers (default: all)")
    args = ap.parse_args()
    table = import_ngsim(args.ngsim).table
    if args.drivers:
        table = table[table["driver_id"].isin(sorted(table["driver_id"].unique())[: args.drivers])]
    print(f"NGSIM: {table['driver_id'].nunique()} drivers, {len(table)} rows", flush=True)
    timings: dict[str, float] = {}
    protocols = args.protocols.split(",")
    if "T" in protocols:
        protocol_t(table, "T", timings)
    if "short" in protocols:
        protocol_t(first_seconds(table, 20.0), "short (first 20 s)", timings)
    if "N" in protocols:
        protocol_n(table, args.folds, timings)
    t0 = time.perf_counter()
    learn(table, progress=False)
    timings["train Style BC on every driver, whole pairs"] = time.perf_counter() - t0
    print("\ntimings (2 cores; target: all drivers <= 600 s): " + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items()), flush=True)


if __name__ == "__main__":
    main()
