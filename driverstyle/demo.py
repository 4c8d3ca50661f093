"""``driverstyle demo``: the pipeline on the built-in scenario at a small size.

For now: generate demonstrations of the three built-in styles and write their Table-2 statistics.
Later stages (train, drive, evaluate, calibrate, crosscheck, report) join as they land.
"""

from __future__ import annotations

import json
from pathlib import Path

from driverstyle.generate import generate_to_file
from driverstyle.metrics import format_stats, group_stats
from driverstyle.table import atomic_write
from driverstyle.types import DriverstyleError


def run_demo(out: Path, *, seed: int = 0, progress: bool = True) -> Path:
    """Run the demo into folder ``out`` and return the path of its summary."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DriverstyleError(f"{out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    demos = out / "demos.parquet"
    result = generate_to_file(demos, drivers_per_style=2, episodes=3, duration=20.0, seed=seed, progress=progress)
    rows = group_stats(result.table, by="style")
    atomic_write(out / "stats.json", lambda tmp: tmp.write_text(json.dumps(rows, indent=2)))
    summary = out / "stats.txt"
    atomic_write(summary, lambda tmp: tmp.write_text(format_stats(rows, "style") + "\n"))
    print(format_stats(rows, "style"))
    return summary
