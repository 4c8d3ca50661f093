"""Validation splits of the real-driver defaults: how ``driverstyle.learn.recipe`` chose its
settings, on the NGSIM I-80 file in data/, never on a test split of ``real_drivers.py``.

Every split lies inside that benchmark's training part (the first 70 % of each pair):

- **time** (protocol T's horizon): the first 57 % of the training part (40 % of the pair) trains,
  the rest (40–70 % of the pair) is replayed;
- **short** (little data): the training part cut to its first 20 s; its first 14 s train, the
  last 6 s are replayed;
- **drivers** (protocol N): 5 folds by driver of the training part; the model trains on 4, the
  drivers of ``--fold`` are new to it and replayed by the population policy over their whole
  training part.

Printed: median and mean spacing RMSE over drivers (m) and the collision-free share, by leader
replay in SUMO scored by the rule of ``driverstyle.segments``, for per-driver and pooled IDM
calibrated on the same rows (per-driver IDM only where the drivers are known), the model with
each driver's own vector, and its population policy. ``--set`` and ``--finetune`` override
TrainConfig and FinetuneConfig fields (JSON values) on top of the defaults, e.g.
``--set epochs=15 --finetune steps=150``. ``--fit-styles`` also fits each driver's style vector
(with the idm prior: its five IDM parameters) by differential evolution on its whole training
rows in closed loop, every network weight fixed, as ``calibrate`` fits IDM: what per-driver
parameters on top of the population are worth at this horizon.

    python benchmarks/real_drivers_validation.py [--split time|short|drivers] [--fold 0] [--algo stylebc|bc]
        [--seed 0] [--set KEY=VALUE ...] [--finetune KEY=VALUE ...] [--fit-styles] [--drivers N]
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from dataclasses import replace

import numpy as np
import pandas as pd
import torch

from real_drivers import DEFAULT_NGSIM, first_seconds, idm_per_driver, replayed, row, show, time_split
from driverstyle.importers import import_ngsim
from driverstyle.learn.finetune import ReplayBatch, replay_row_errors, unroll
from driverstyle.learn.model import StyleBCModel
from driverstyle.learn.recipe import default_config, default_finetune_config, learn
from driverstyle.segments import replay_segments

SPLITS = ("time", "short", "drivers")
FOLDS = 5


def split(table: pd.DataFrame, how: str, fold: int) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(train, validate) inside the first 70 % of every pair."""
    fit, _ = time_split(table, 0.7)
    if how == "time":
        return time_split(fit, 0.5714)
    if how == "short":
        return time_split(first_seconds(fit, 20.0), 0.7)
    drivers = np.array(sorted(fit["driver_id"].unique()))
    # Another permutation than real_drivers.py's folds (seed 0), so validation folds are not test folds.
    fold_of = dict(zip(drivers, np.random.default_rng(1).permutation(len(drivers)) % FOLDS))
    held = fit["driver_id"].map(fold_of) == fold
    return fit[~held].reset_index(drop=True), fit[held].reset_index(drop=True)


def fit_styles(model: StyleBCModel, table: pd.DataFrame, *, population: int = 30, generations: int = 40, seed: int = 0) -> StyleBCModel:
    """``model`` with each driver's style vector fitted by differential evolution (rand/1/bin,
    F 0.6, CR 0.9) on the spacing RMSE of the torch leader replay of its rows of ``table``, the
    population's vector (c = 0) among the first candidates; shrinkage off (every weight 1)."""
    segments = [s for s in replay_segments(table) if abs(s.dt - model.dt) < 1e-9]
    drivers = sorted({s.driver_id for s in segments})
    where = np.array([drivers.index(s.driver_id) for s in segments])
    batch = ReplayBatch.from_arrays([(s.speed, s.gap, s.leader_speed) for s in segments])
    rows = np.bincount(where, weights=batch.mask.sum(dim=1).numpy(), minlength=len(drivers))
    rng = np.random.default_rng(seed)
    n, p, d = len(drivers), population, model.config.style_dim
    # Candidates u in (−1, 1)^d; c = atanh(u) (times prior_bound with the idm prior, whose tanh
    # bound then maps u back to a log-ratio of u·prior_bound).
    scale = model.config.prior_bound if model.config.prior == "idm" else 1.0
    vector = lambda u: scale * np.arctanh(u)  # noqa: E731

    # Every segment under every candidate, as one replay batch (the same rows each generation).
    seg, cand = np.repeat(np.arange(len(segments)), p), np.tile(np.arange(p), len(segments))
    sub = batch.take(torch.as_tensor(seg))

    def rmse(u: np.ndarray) -> np.ndarray:  # (n, p, d) → (n, p)
        with torch.no_grad():
            v = torch.as_tensor(vector(u)[where[seg], cand], dtype=torch.float32)
            spacing, _ = replay_row_errors(*unroll(model, v, sub), sub)
        total = np.zeros((n, p))
        np.add.at(total, (where[seg], cand), spacing.sum(dim=1).numpy())
        return np.sqrt(total / rows[:, None])

    pop = rng.uniform(-0.5, 0.5, (n, p, d))
    pop[:, 0] = 0.0
    score = rmse(pop)
    at_zero = np.median(score[:, 0])
    for _ in range(generations):
        pick = np.array([rng.choice(np.delete(np.arange(p), i), 3, replace=False) for i in range(p)])
        mutant = np.clip(pop[:, pick[:, 0]] + 0.6 * (pop[:, pick[:, 1]] - pop[:, pick[:, 2]]), -0.95, 0.95)
        cross = rng.random((n, p, d)) < 0.9
        cross[np.arange(n)[:, None], np.arange(p)[None, :], rng.integers(d, size=(n, p))] = True
        trial = np.where(cross, mutant, pop)
        trial_score = rmse(trial)
        better = trial_score < score
        pop[better], score[better] = trial[better], trial_score[better]
    best = vector(pop[np.arange(n), score.argmin(axis=1)])
    fitted = replace(model, net=copy.deepcopy(model.net), driver_weights=np.ones(len(model.driver_ids)))
    net = fitted.net
    with torch.no_grad():
        for i, driver in enumerate(drivers):
            if model.knows(driver):
                net.style_table.weight[int(model.driver_rows[model.driver_index(driver)])] = torch.as_tensor(best[i])
    print(f"  fitted styles: median training RMSE {at_zero:.3f} m at c = 0 → {np.median(score.min(axis=1)):.3f} m", flush=True)
    return fitted


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ngsim", default=DEFAULT_NGSIM)
    ap.add_argument("--split", choices=SPLITS, default="time")
    ap.add_argument("--fold", type=int, choices=range(FOLDS), default=0, help="drivers split: the held-out fold")
    ap.add_argument("--algo", choices=("stylebc", "bc"), default="stylebc")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="TrainConfig overrides (JSON values)")
    ap.add_argument("--finetune", nargs="*", default=[], metavar="KEY=VALUE", help="FinetuneConfig overrides (JSON values)")
    ap.add_argument("--fit-styles", action="store_true")
    ap.add_argument("--drivers", type=int, default=None, help="only the first N drivers (default: all)")
    args = ap.parse_args()
    overrides = lambda pairs: {k: json.loads(v) for k, v in (p.split("=", 1) for p in pairs)}  # noqa: E731

    table = import_ngsim(args.ngsim).table
    if args.drivers:
        table = table[table["driver_id"].isin(sorted(table["driver_id"].unique())[: args.drivers])]
    train_part, held = split(table, args.split, args.fold)
    known = args.split != "drivers"
    print(f"split {args.split}: {train_part['driver_id'].nunique()} drivers train on {len(train_part)} rows, "
          f"{held['driver_id'].nunique()} replayed on {len(held)}", flush=True)
    config = default_config(train_part, algo=args.algo, seed=args.seed, **overrides(args.set))
    t0 = time.perf_counter()
    model = learn(train_part, algo=args.algo, config=config,
                  finetune_config=default_finetune_config(train_part, config, **overrides(args.finetune)), progress=False)
    print(f"  trained in {time.perf_counter() - t0:.0f} s", flush=True)

    rows = []
    if known:
        rows.append(row("IDM per driver", replayed(held, idm=idm_per_driver(train_part))))
    pooled = next(iter(idm_per_driver(train_part, pooled=True).values()))
    rows.append(row("IDM pooled", replayed(held, idm={d: pooled for d in held["driver_id"].unique()})))
    if known and model.uses_styles:
        rows.append(row(f"{args.algo}, own vectors", replayed(held, model=model)))
        if args.fit_styles:
            rows.append(row(f"{args.algo}, vectors fitted in closed loop", replayed(held, model=fit_styles(model, train_part, seed=args.seed))))
    # Every driver's weight 0: the population (target) policy drives them all.
    population = replace(model, driver_weights=np.zeros(len(model.driver_ids)))
    rows.append(row(f"{args.algo}, population policy", replayed(held, model=population)))
    show(f"validation split {args.split} (seed {args.seed}): leader replay of the held-out rows (SUMO)", rows)


if __name__ == "__main__":
    main()
