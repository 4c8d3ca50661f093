"""The paper's car-following experiment end to end (Style BC, Sec. 4.3, Table 2, Figure 8).

Records aggressive, conservative and keep-speed drivers in SUMO, learns one style embedding per
driver, drives every learned driver in SUMO again and compares it with its expert, then writes
the HTML report. Copy it and change the sizes, styles or seeds.

    python demos/three_styles.py --out three-styles            # a few minutes
    python demos/three_styles.py --out tiny --tiny             # seconds (what the tests run)
"""

import argparse
from pathlib import Path

from driverstyle.drive import drive, drive_experts
from driverstyle.generate import generate
from driverstyle.learn.model import TrainConfig, save
from driverstyle.learn.train import train
from driverstyle.metrics import format_stats, group_stats
from driverstyle.report import build_report
from driverstyle.table import write_table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--tiny", action="store_true", help="tiny sizes, for a smoke test")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    drivers, episodes, duration, epochs = (1, 2, 6.0, 3) if args.tiny else (4, 5, 20.0, 40)

    # 1. Demonstrations: each driver draws its IDM parameters around its style (seed 0).
    demos = generate(drivers_per_style=drivers, episodes=episodes, duration=duration, seed=0, progress=False).table
    write_table(demos, args.out / "demos.parquet")
    print("demonstrations (the paper's Table 2 for the built-in styles):")
    print(format_stats(group_stats(demos, by="style"), "style"))

    # 2. Style BC: one embedding per driver id (Algorithm 1).
    model = train(demos, config=TrainConfig(epochs=epochs, seed=0), progress=False)
    save(model, args.out / "model.pt")

    # 3. Every learned driver and its own expert on the same fresh seeds.
    clones = drive(model, all_drivers=True, episodes=2, duration=duration, seed=1000, progress=False).table
    experts = drive_experts(model, model.driver_ids, episodes=2, duration=duration, seed=1000).table
    print("\nlearned drivers (Style BC):")
    print(format_stats(group_stats(clones, by="style"), "style"))
    print("\ntheir experts on the same seeds:")
    print(format_stats(group_stats(experts, by="style"), "style"))

    # 4. The report: reproduction tables, Figure-8-style time series, the embedding map.
    page = build_report(demos=args.out / "demos.parquet", model=args.out / "model.pt", out=args.out / "report",
                        rollout_episodes=1 if args.tiny else 3)
    print(f"\nreport: {page}")


if __name__ == "__main__":
    main()
