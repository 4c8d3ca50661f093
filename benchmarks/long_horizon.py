"""Long horizons (issue 21 §5): do learned drivers hold their gap over minutes behind one leader?

The built-in styles' experts driven for ``--duration`` s per episode (one episode per driver,
``generate``, on the ``car_following`` scenario with its road lengthened to ``--road`` m, as its
5 km hold 97 s), split by time as protocol T of benchmarks/real_drivers.py: every model is
fitted on each episode's first 70 % (per-driver IDM, pooled IDM, BC, Style BC, each with its
default settings) and scored by leader replay in SUMO over the last 30 % (3 min of a 600-s
episode), by horizon: the median over drivers of the spacing RMSE over each stretch's first
20 s, 60 s and whole. Printed: the table, the ratios of protocol T, and how each model's error
grows from the first 20 s to the whole stretch (target: Style BC's growth no faster than the
per-driver IDM's).

    python benchmarks/long_horizon.py [--duration 600] [--drivers-per-style 2] [--road 25000] [--seed 0]
"""

from __future__ import annotations

import argparse
import re
import shutil
import tempfile
import time
from pathlib import Path

from driverstyle.generate import generate
from driverstyle.sim.network import run_tool
from driverstyle.sim.sumo import sumo_binary

from real_drivers import protocol_t


BUILTIN = Path(__file__).resolve().parents[1] / "sumo_scenarios/car_following"


def long_scenario(folder: Path, road: float) -> Path:
    """The built-in ``car_following`` scenario copied to ``folder`` with its highway ``road`` m long
    (nodes, edge_length and the net rebuilt by netconvert); everything else as built in."""
    shutil.copytree(BUILTIN, folder)
    nodes = folder / "highway.nod.xml"
    nodes.write_text(re.sub(r'(<node id="end" x=")[0-9.]+', rf"\g<1>{road:.1f}", nodes.read_text()))
    toml = folder / "scenario.toml"
    toml.write_text(re.sub(r"edge_length = [0-9.]+", f"edge_length = {road:.1f}", toml.read_text()))
    run_tool([sumo_binary("netconvert"), "-n", str(nodes), "-e", str(folder / "highway.edg.xml"), "-o", str(folder / "highway.net.xml")],
             "netconvert")
    return folder


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=600.0, help="s per episode (one per driver)")
    ap.add_argument("--drivers-per-style", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--road", type=float, default=25_000.0, help="m of highway (30 m/s × duration, plus the scenario's 2.1 km)")
    args = ap.parse_args()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="long_horizon-") as tmp:
        scenario = long_scenario(Path(tmp) / "car_following_long", args.road)
        table = generate(scenario=str(scenario), drivers_per_style=args.drivers_per_style, episodes=1, duration=args.duration,
                         seed=args.seed, progress=False).table
    timings = {"generate": time.perf_counter() - t0}
    print(f"generated {len(table):,} rows: {table['driver_id'].nunique()} drivers, one {args.duration:.0f}-s episode each", flush=True)
    protocol_t(table, f"long ({args.duration:.0f} s)", timings)
    print("\ntimings: " + ", ".join(f"{k} {v:.0f} s" for k, v in timings.items()))


if __name__ == "__main__":
    main()
