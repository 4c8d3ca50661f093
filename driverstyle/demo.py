"""``driverstyle demo``: the whole pipeline on the built-in scenario at a small size.

generate (3 styles × 2 drivers × 3 episodes × 20 s) → train Style BC (and the BC baseline) →
drive every learned driver in SUMO → evaluate (learned and calibrated) → calibrate IDM →
crosscheck in highway-env → report. Everything lands in one folder:

- ``demos.parquet``, ``stats.json``, ``stats.txt``: the demonstrations and their Table-2 statistics;
- ``model.pt`` (Style BC), ``bc.pt`` (plain BC);
- ``rollouts.parquet``: the learned drivers driven in SUMO;
- ``evaluate.json`` (Style BC), ``evaluate_profiles.json`` (calibrated IDM): errors per driver;
- ``profiles.xml``, ``profiles.json``: calibrated SUMO vTypes;
- ``crosscheck/``: ``crosscheck.json`` and the free episodes of both simulators;
- ``report/index.html`` (+ ``report.json`` and figures): the page, whose path ``run_demo`` returns.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from driverstyle.generate import generate_to_file
from driverstyle.metrics import format_stats, group_stats
from driverstyle.table import atomic_write
from driverstyle.types import DriverstyleError

DRIVERS_PER_STYLE = 2
EPISODES = 3
DURATION = 20.0  # s
EPOCHS = 40
ROLLOUT_EPISODES = 2  # per driver, for drive and the report
CROSSCHECK_EPISODES = 2  # per driver and simulator


def _log(progress: bool, message: str) -> None:
    if progress:
        print(f"demo: {message}", flush=True)


def _write_json(path: Path, rows) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(json.dumps(rows, indent=2)))


def run_demo(out: Path, *, seed: int = 0, progress: bool = True) -> Path:
    """Run the demo into folder ``out`` and return the path of its report (``out/report/index.html``)."""
    from dataclasses import replace

    from driverstyle.calibrate import calibrate, write_profiles
    from driverstyle.crosscheck import crosscheck, format_crosscheck, write_crosscheck
    from driverstyle.drive import drive
    from driverstyle.evaluate import evaluate
    from driverstyle.learn.model import TrainConfig, save
    from driverstyle.learn.train import train
    from driverstyle.report import build_report
    from driverstyle.table import write_table

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DriverstyleError(f"{out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    workers = max(1, min(2, os.cpu_count() or 1))

    demos = out / "demos.parquet"
    _log(progress, f"generate {DRIVERS_PER_STYLE} drivers per style × {EPISODES} episodes × {DURATION:g} s")
    result = generate_to_file(demos, drivers_per_style=DRIVERS_PER_STYLE, episodes=EPISODES, duration=DURATION, seed=seed, progress=progress)
    table = result.table
    rows = group_stats(table, by="style")
    _write_json(out / "stats.json", rows)
    atomic_write(out / "stats.txt", lambda tmp: tmp.write_text(format_stats(rows, "style") + "\n"))
    print(format_stats(rows, "style"))

    _log(progress, "train Style BC and BC")
    config = replace(TrainConfig(), epochs=EPOCHS, seed=seed)
    model = train(table, algo="stylebc", config=config, progress=progress)
    save(model, out / "model.pt")
    save(train(table, algo="bc", config=config, progress=progress), out / "bc.pt")

    _log(progress, "drive the learned drivers in SUMO")
    rollouts = drive(model, all_drivers=True, episodes=ROLLOUT_EPISODES, duration=DURATION, seed=seed + 1, progress=progress)
    write_table(rollouts.table, out / "rollouts.parquet")

    _log(progress, "calibrate IDM per driver")
    profiles = calibrate(table, workers=workers, seed=seed, progress=progress)
    write_profiles(profiles, out / "profiles.xml")

    _log(progress, "evaluate Style BC and the calibrated IDM by leader replay")
    _write_json(out / "evaluate.json", evaluate(out / "model.pt", table, progress=progress))
    _write_json(out / "evaluate_profiles.json", evaluate(out / "profiles.json", table, progress=progress))

    _log(progress, "crosscheck in highway-env")
    results, cross_rows = crosscheck(model, episodes=CROSSCHECK_EPISODES, duration=DURATION, seed=seed + 2, progress=progress)
    write_crosscheck(results, cross_rows, out / "crosscheck")
    if progress:
        print(format_crosscheck(results))

    _log(progress, "report")
    return build_report(demos=demos, model=out / "model.pt", bc_model=out / "bc.pt", profiles=out / "profiles.json",
                        crosscheck=out / "crosscheck", out=out / "report", seed=seed + 1, rollout_episodes=ROLLOUT_EPISODES,
                        command=f"driverstyle demo --out {out} --seed {seed}")
