"""Real drivers to SUMO vehicle types: the NGSIM I-80 pairs → profiles.xml → a SUMO run.

Imports the NGSIM extract shipped in the repository (data/ngsim_i80_0400_0415_pairs.parquet,
public-domain US DOT data; provenance in data/README.md), calibrates IDM per driver by leader replay (SUMO's IDM), writes one
vType per driver and one vTypeDistribution, then runs a plain `sumo` simulation of the
car_following network whose vehicles draw their types from that distribution.

    python demos/ngsim_profiles.py                             # all 142 drivers into ngsim-out/, a few minutes
    python demos/ngsim_profiles.py --out tiny --drivers 3      # seconds
"""

import argparse
import subprocess
from pathlib import Path

from driverstyle.calibrate import calibrate, write_profiles
from driverstyle.importers import import_ngsim
from driverstyle.scenario import load_scenario
from driverstyle.sim.sumo import sumo_binary
from driverstyle.table import write_table

#: The extract shipped in the repository (data/README.md).
NGSIM_I80 = Path(__file__).resolve().parents[1] / "data/ngsim_i80_0400_0415_pairs.parquet"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("ngsim-out"), help="output folder (default: ngsim-out)")
    ap.add_argument("--ngsim", type=Path, default=NGSIM_I80,
                    help="an NGSIM file, original or metric extract (default: the repository's data/ngsim_i80_0400_0415_pairs.parquet)")
    ap.add_argument("--drivers", type=int, default=None, help="only the first N drivers (default: all)")
    args = ap.parse_args()
    if args.drivers is not None and args.drivers < 1:
        ap.error(f"--drivers must be a positive number of drivers, got {args.drivers}")
    args.out.mkdir(parents=True, exist_ok=True)

    # 1. NGSIM → the trajectory table (metres, bumper-to-bumper gaps, one episode per pair).
    imported = import_ngsim(args.ngsim)
    print(imported.summary())
    table = imported.table
    if args.drivers:
        table = table[table["driver_id"].isin(sorted(table["driver_id"].unique())[: args.drivers])]
    write_table(table, args.out / "ngsim.parquet")

    # 2. IDM per driver by leader replay; the parameters are checked in SUMO itself.
    profiles = calibrate(table, workers=2, progress=False)
    xml, js = write_profiles(profiles, args.out / "profiles.xml")
    for p in profiles[:5]:
        print(f"{p.driver_id}: T {p.tau:.2f} s, s0 {p.min_gap:.2f} m, v0 {p.desired_speed:.1f} m/s, "
              f"a {p.accel:.2f}, b {p.decel:.2f} m/s²; spacing RMSE {p.spacing_rmse:.2f} m")

    # 3. Use them in another study: vehicles drawn from the calibrated distribution, plain sumo.
    sc = load_scenario("car_following")
    routes = args.out / "calibrated.rou.xml"
    routes.write_text(
        '<routes>\n    <route id="r" edges="highway"/>\n'
        '    <flow id="real_drivers" type="style_all" route="r" begin="0" end="120" period="3" departSpeed="max" departLane="best"/>\n'
        "</routes>\n"
    )
    # The scenario's own settings (0.1 s steps); 900 s lets every vehicle cover the 5 km road.
    done = subprocess.run([sumo_binary("sumo"), "-c", str(sc.sumocfg), "-a", str(xml), "-r", str(routes), "--end", "900",
                           "--duration-log.statistics", "true", "--duration-log.disable", "false"],
                          capture_output=True, text=True, check=True)
    print("\nSUMO with the calibrated drivers:")
    lines = done.stdout.splitlines()
    print("\n".join(line for line in lines if line.strip().startswith(("Inserted", "Statistics", "Speed", "Duration:", "TimeLoss"))))
    print(f"\nprofiles: {xml} and {js}")


if __name__ == "__main__":
    main()
